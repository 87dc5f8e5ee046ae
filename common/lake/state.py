"""The state of ``B`` lakes, what ``LakeEnv`` and ``LakeBatch`` wrap (``common.lake.env`` states the rules):
the boats, the uncertainty model, the ground truth and the RMSE regression of every lake, stepped by the
compiled fleet code, with ``snapshot``/``restore`` for planners that roll copies forward. Also the lake's
geometry of a setting (``lake_geometry``) and the ground-truth field (``ground_truth``)."""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.linalg

from common.config import EnvSettings
from common.lake import fleet
from common.lake.fleet import HEADINGS, MODEL_GP, MODEL_LEGACY
from common.lake.gp import (
    Samples,
    Window,
    gp_commit,
    gp_conditional,
    kernel_radius,
    legacy_commit,
    legacy_normaliser,
    matern_matrix,
    single_sample_reduction,
    window,
)
from common.lake.maps import load_map
from common.lake.obs import N_CHANNELS, LakeGeometry, fill_observations

SHEKEL_C = 0.1


def lake_geometry(settings: EnvSettings | None = None) -> LakeGeometry:
    """The water cells of the lake ``settings`` name (default: the default lake), without building a lake:
    what the replay shards and the learner need to size their arrays."""
    return LakeGeometry.from_map(load_map((settings or EnvSettings()).map))


def ground_truth(nav: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A synthetic water-quality field ``(H, W)`` float64: z-scored over water, 0 on land."""
    height, width = nav.shape
    n_pos = int(rng.integers(1, 6))
    n_neg = int(rng.integers(1, 6))
    centres = rng.uniform(0.0, 1.0, size=(n_pos + n_neg, 2))
    rows = np.arange(height) / max(height - 1, 1)
    cols = np.arange(width) / max(width - 1, 1)
    d2 = ((rows[:, None] - centres[:, 0]) ** 2)[:, None, :] + ((cols[:, None] - centres[:, 1]) ** 2)[None, :, :]
    sign = np.where(np.arange(n_pos + n_neg) < n_pos, 1.0, -1.0)
    field = (sign / (SHEKEL_C + d2)).sum(-1)  # (H, W)
    water = nav.astype(bool)
    values = field[water]
    std = values.std()
    out = np.zeros_like(field)
    out[water] = (values - values.mean()) / (std if std > 0 else 1.0)
    return out


class _Regression:
    """GP regression of the field from the samples (for the RMSE metric), updated incrementally.

    Same Matérn family as the uncertainty model, unit amplitude, fixed lengthscale ``rmse_lengthscale``,
    noise variance ``noise``, zero prior mean; inputs are the sampled cells, targets the field there.
    """

    def __init__(self, cells: np.ndarray, truth: np.ndarray, max_samples: int, s: EnvSettings) -> None:
        self.cells = cells.astype(float)
        self.truth = truth
        self.nu, self.ls, self.noise = s.nu, s.rmse_lengthscale, s.noise
        self.L = np.zeros((max_samples, max_samples))
        self.k_xd = np.zeros((len(cells), max_samples))
        self.points = np.zeros((max_samples, 2))
        self.z = np.zeros(max_samples)
        self.m = 0

    def add(self, points: np.ndarray, values: np.ndarray) -> None:
        m, p = self.m, len(points)
        k_dp = matern_matrix(self.points[:m], points, self.nu, self.ls)
        v = scipy.linalg.solve_triangular(self.L[:m, :m], k_dp, lower=True) if m else np.zeros((0, p))
        block = matern_matrix(points, points, self.nu, self.ls) + self.noise * np.eye(p) - v.T @ v
        l_pp = np.linalg.cholesky(block)
        self.L[m : m + p, :m] = v.T
        self.L[m : m + p, m : m + p] = l_pp
        self.z[m : m + p] = scipy.linalg.solve_triangular(l_pp, values - v.T @ self.z[:m], lower=True)
        self.k_xd[:, m : m + p] = matern_matrix(self.cells, points, self.nu, self.ls)
        self.points[m : m + p] = points
        self.m = m + p

    def rmse(self) -> float:
        m = self.m
        alpha = scipy.linalg.solve_triangular(self.L[:m, :m].T, self.z[:m], lower=False)
        mean = self.k_xd[:, :m] @ alpha
        return float(np.sqrt(np.mean((mean - self.truth) ** 2)))


class LakeState:
    """The state of ``n_lakes`` lakes of one map and settings, stepped together; what ``LakeEnv`` (one lake)
    and ``LakeBatch`` wrap, and what planners, the recorder and tests read. Arrays carry a leading lake axis
    ``B``; ``A`` boats, ``n`` water cells, ``M`` = ``max_samples`` GP rows (more after prior samples):

    ``pos (B, A, 2)``          positions, continuous (row, col); ``cells()`` their floors
    ``moves, collisions (B, A)``  moves made and collisions so far; ``collided (B, A)`` this step's
    ``var (B, n)``             the uncertainty map on water cells (``uncertainty_map(b)`` on the grid)
    ``steps (B,)``, ``done (B,)``  steps taken in the episode, whether it ended (``LakeEnv``)
    ``truth (B, H, W)``        the episode's water-quality field
    ``gp_L (B, M, M)``, ``gp_W (B, M, n)``, ``gp_pos (B, M, 2)``, ``gp_m (B,)``  the GP's factor rows and sample
                               positions (``common.lake.gp``); only the first ``gp_m`` rows are in use
    ``nav``, ``geometry``, ``settings``, ``normaliser``, ``radius``  what does not change

    ``snapshot(b)`` copies what lake ``b`` is (the arrays above, the rows in use) and ``restore(b, snap)``
    puts it back into any lake of a state of the same map and settings (``copy_lake`` does both), so a
    planner can roll a copy forward without touching the live lake.
    """

    PER_LAKE = ("pos", "moves", "collisions", "collided", "var", "steps", "done", "truth", "gp_m")

    def __init__(self, n_lakes: int, settings: EnvSettings) -> None:
        self.settings = s = settings
        self.n_lakes = n_lakes
        self.nav = np.ascontiguousarray(load_map(s.map))
        self.geometry = LakeGeometry.from_map(self.nav)
        self.height, self.width = self.nav.shape
        self.n_agents = s.n_agents
        if self.geometry.n_water < s.n_agents:
            raise ValueError(f"n_agents: {s.n_agents} boats do not fit on {self.geometry.n_water} water cells")
        self.cell_index = np.full(self.nav.shape, -1, dtype=np.int64)
        self.cell_index.ravel()[self.geometry.water_flat] = np.arange(self.geometry.n_water)
        self.model = MODEL_GP if s.model == "gp" else MODEL_LEGACY
        # The legacy map adds every sample's dropped kernel tail to the error, so it cuts 1e4 times lower.
        cutoff = s.kernel_cutoff if self.model == MODEL_GP else s.kernel_cutoff * 1e-4
        self.radius = kernel_radius(s.nu, s.lengthscale, cutoff)
        if self.model == MODEL_GP:
            self.normaliser = single_sample_reduction(s.nu, s.lengthscale, s.noise, s.kernel_cutoff)
        else:
            self.normaliser = legacy_normaliser(s.nu, s.lengthscale, s.kernel_cutoff)
        self.max_steps = s.max_steps
        self.max_samples = s.n_agents * (self.max_steps + 1)
        B, A, n = n_lakes, s.n_agents, self.geometry.n_water
        self.pos = np.zeros((B, A, 2))
        self.moves = np.zeros((B, A), dtype=np.int64)
        self.collisions = np.zeros((B, A), dtype=np.int64)
        self.collided = np.zeros((B, A), dtype=np.bool_)
        self.var = np.ones((B, n))
        self.steps = np.zeros(B, dtype=np.int64)
        self.done = np.zeros(B, dtype=np.bool_)
        self.truth = np.zeros((B, self.height, self.width))
        if self.model == MODEL_GP:
            M = self.max_samples
            self.gp_L = np.zeros((B, M, M))
            self.gp_W = np.zeros((B, M, n))
            self.gp_pos = np.zeros((B, M, 2))
        else:  # unused by the legacy model; tiny placeholders keep the compiled signature
            self.gp_L = np.zeros((B, 1, 1))
            self.gp_W = np.zeros((B, 1, 1))
            self.gp_pos = np.zeros((B, 1, 2))
        self.gp_m = np.zeros(B, dtype=np.int64)
        self.regressions: list[_Regression | None] = [None] * B
        # scratch for the compiled kernels
        self._win_idx = np.zeros((A, n), dtype=np.int64)
        self._win_k = np.zeros((A, n))
        self._n_win = np.zeros(A, dtype=np.int64)
        self._cov = np.zeros((A, n))
        self._near = np.zeros((A, self.max_samples), dtype=np.int64)
        self._v = np.zeros((A, self.max_samples))
        self._alone = np.zeros(A)
        self._rewards = np.zeros((B, A))
        self._saved_var = np.zeros(n)
        # the compiled kernels' bundles, over the arrays above (which they update in place)
        self._lakes = fleet.Lakes(self.pos, self.moves, self.collisions, self.var, self.gp_L, self.gp_W, self.gp_pos,
                                  self.gp_m)
        self._rules = fleet.Rules(self.model, self.nav, self.cell_index, HEADINGS, float(s.step_length))
        self._kernel = fleet.Kernel(float(s.nu), float(s.lengthscale), float(s.noise), float(self.radius))
        self._payoff = fleet.Payoff(s.reward == "coupled", float(self.normaliser), float(s.distance_weight),
                                    float(s.d_min), float(s.d_max), float(s.collision_reward))
        self._scratch = fleet.Scratch(self._win_idx, self._win_k, self._n_win, self._cov, self._near, self._v)

    # -- checks ------------------------------------------------------------------------------------------
    def check_start(self, start: Any) -> np.ndarray:
        """Validate ``options["start"]``: ``n_agents`` distinct water cells ``[row, col]``."""
        field = "options['start']"
        try:
            cells = np.asarray(start)
        except Exception as err:  # noqa: BLE001 - anything unparsable is a bad value
            raise ValueError(f"{field}: not an array of [row, col] cells ({err})") from None
        if cells.ndim != 2 or cells.shape[1] != 2:
            raise ValueError(f"{field}: expected {self.n_agents} cells [row, col], got shape {cells.shape}")
        if cells.shape[0] != self.n_agents:
            raise ValueError(f"{field}: expected {self.n_agents} cells (one per boat), got {cells.shape[0]}")
        if cells.dtype.kind not in "iuf" or (cells.dtype.kind == "f" and not np.all(cells == np.round(cells))):
            raise ValueError(f"{field}: cells must be integers, got {cells.tolist()}")
        cells = cells.astype(np.int64)
        for r, c in cells:
            if not (0 <= r < self.height and 0 <= c < self.width):
                raise ValueError(f"{field}: cell {[int(r), int(c)]} is off the {self.height}x{self.width} map")
            if self.nav[r, c] == 0:
                raise ValueError(f"{field}: cell {[int(r), int(c)]} is on land")
        if len({(int(r), int(c)) for r, c in cells}) != len(cells):
            raise ValueError(f"{field}: cells must be distinct, got {cells.tolist()}")
        return cells

    def check_actions(self, actions: Any, shape: tuple[int, ...]) -> np.ndarray:
        a = np.asarray(actions)
        if a.dtype.kind not in "iu":
            raise ValueError(f"actions: expected integer heading indices, got dtype {a.dtype}")
        if a.shape != shape:
            raise ValueError(f"actions: expected shape {shape}, got {a.shape}")
        if a.size and (a.min() < 0 or a.max() >= len(HEADINGS)):
            bad = a[(a < 0) | (a >= len(HEADINGS))].ravel()[0]
            raise ValueError(f"actions: heading index must be in [0, {len(HEADINGS)}), got {int(bad)}")
        return a.astype(np.int64)

    def check_samples(self, samples: Any) -> np.ndarray:
        """Validate ``options["samples"]``: water cells ``[row, col]`` sampled before the episode (any number,
        repeats allowed) -> ``(P, 2)`` int64."""
        field = "options['samples']"
        try:
            cells = np.asarray(samples)
        except Exception as err:  # noqa: BLE001 - anything unparsable is a bad value
            raise ValueError(f"{field}: not an array of [row, col] cells ({err})") from None
        if cells.size == 0:
            return np.zeros((0, 2), dtype=np.int64)
        if cells.ndim != 2 or cells.shape[1] != 2:
            raise ValueError(f"{field}: expected a list of cells [row, col], got shape {cells.shape}")
        if cells.dtype.kind not in "iuf" or (cells.dtype.kind == "f" and not np.all(cells == np.round(cells))):
            raise ValueError(f"{field}: cells must be integers, got {cells.tolist()[:5]}")
        cells = cells.astype(np.int64)
        off = (cells[:, 0] < 0) | (cells[:, 0] >= self.height) | (cells[:, 1] < 0) | (cells[:, 1] >= self.width)
        if off.any():
            raise ValueError(f"{field}: cell {cells[off][0].tolist()} is off the {self.height}x{self.width} map")
        land = self.nav[cells[:, 0], cells[:, 1]] == 0
        if land.any():
            raise ValueError(f"{field}: cell {cells[land][0].tolist()} is on land")
        return cells

    @staticmethod
    def check_options(options: dict[str, Any] | None) -> dict[str, Any]:
        options = dict(options or {})
        unknown = sorted(set(options) - {"start", "ground_truth_seed", "samples"})
        if unknown:
            raise ValueError(f"options['{unknown[0]}']: unknown reset option (known: start, ground_truth_seed, "
                             "samples)")
        seed = options.get("ground_truth_seed")
        if seed is not None and (not isinstance(seed, int | np.integer) or isinstance(seed, bool) or seed < 0):
            raise ValueError(f"options['ground_truth_seed']: must be an integer >= 0, got {seed!r}")
        return options

    # -- episode -----------------------------------------------------------------------------------------
    def reset_lake(self, b: int, rng: np.random.Generator, options: dict[str, Any]) -> None:
        """Start a new episode in lake ``b`` (options already checked)."""
        if options.get("start") is not None:
            cells = self.check_start(options["start"])
        else:
            pick = rng.choice(self.geometry.n_water, size=self.n_agents, replace=False)
            cells = self.geometry.water_cells[pick]
        prior = self.check_samples(options["samples"]) if options.get("samples") is not None else None
        gt_seed = options.get("ground_truth_seed")
        self.truth[b] = ground_truth(self.nav, rng if gt_seed is None else np.random.default_rng(int(gt_seed)))
        self.pos[b] = cells
        self.moves[b] = 0
        self.collisions[b] = 0
        self.collided[b] = False
        self.var[b] = 1.0
        self.gp_m[b] = 0
        self.steps[b] = 0
        self.done[b] = False
        if prior is not None and len(prior):
            self._take_prior_samples(b, prior)
        fleet.sample_fleet(b, self._lakes, self._rules, self._kernel, self._alone, self._scratch)
        if self.settings.track_rmse:
            reg = _Regression(self.geometry.water_cells, self.truth[b].ravel()[self.geometry.water_flat],
                              self.max_samples, self.settings)
            self.regressions[b] = reg
            self._add_regression_samples(b)

    def _take_prior_samples(self, b: int, cells: np.ndarray) -> None:
        """Apply samples at ``cells (P, 2)`` to lake ``b``'s fresh map, one by one, with the model's own update
        (the GP: condition on each, as a boat's sample is; legacy: subtract its kernel, clipped at 0)."""
        if self.model == MODEL_GP:
            self._ensure_gp_rows(len(cells) + self.max_samples)
        win = Window(self._win_idx[0], self._win_k[0], self._cov[0], self._near[0], self._v[0])
        gp = Samples(self.gp_L[b], self.gp_W[b], self.gp_pos[b])
        var = self.var[b]
        for m, (r, c) in enumerate(cells.astype(np.float64)):
            n_win = window(r, c, self.cell_index, self._kernel, win)
            if self.model == MODEL_GP:
                n_near, s = gp_conditional(gp, m, r, c, self._kernel, win, n_win)
                gp_commit(var, gp, m, r, c, win, n_win, n_near, s)
            else:
                legacy_commit(var, win, n_win)
        if self.model == MODEL_GP:
            self.gp_m[b] = len(cells)

    def _ensure_gp_rows(self, rows: int) -> None:
        """Grow the GP's factor rows to ``rows`` (every lake's rows kept): an episode that starts from prior
        samples needs them on top of its own ``max_samples``. The kernels' bundles are rebuilt over the new
        arrays."""
        if self.model != MODEL_GP or rows <= self.gp_L.shape[1]:
            return
        B, M = self.gp_L.shape[:2]
        gp_L, gp_pos = np.zeros((B, rows, rows)), np.zeros((B, rows, 2))
        gp_W = np.zeros((B, rows, self.geometry.n_water))
        gp_L[:, :M, :M], gp_W[:, :M], gp_pos[:, :M] = self.gp_L, self.gp_W, self.gp_pos
        self.gp_L, self.gp_W, self.gp_pos = gp_L, gp_W, gp_pos
        self._near = np.zeros((self.n_agents, rows), dtype=np.int64)
        self._v = np.zeros((self.n_agents, rows))
        self._lakes = fleet.Lakes(self.pos, self.moves, self.collisions, self.var, self.gp_L, self.gp_W, self.gp_pos,
                                  self.gp_m)
        self._scratch = fleet.Scratch(self._win_idx, self._win_k, self._n_win, self._cov, self._near, self._v)

    def _add_regression_samples(self, b: int) -> None:
        cells = np.floor(self.pos[b]).astype(np.int64)
        self.regressions[b].add(cells.astype(float), self.truth[b][cells[:, 0], cells[:, 1]])

    def step(self, actions: np.ndarray, lakes: np.ndarray) -> np.ndarray:
        """Advance ``lakes``; return per-boat rewards ``(B, n_agents)`` (rows of other lakes untouched)."""
        s = self.settings
        fleet.fleet_step(lakes, actions, self._lakes, self._rules, self._kernel, self._payoff, self._rewards,
                         self.collided, self._scratch)
        self.steps[lakes] += 1
        if s.track_rmse:
            for b in lakes:
                self._add_regression_samples(int(b))
        return self._rewards

    def snapshot(self, b: int) -> dict[str, np.ndarray]:
        """Copies of lake ``b``'s state: the per-lake arrays and the GP rows in use."""
        snap = {name: np.copy(getattr(self, name)[b]) for name in self.PER_LAKE}
        m = int(self.gp_m[b])
        if self.model == MODEL_GP:
            snap.update(gp_L=self.gp_L[b, :m, :m].copy(), gp_W=self.gp_W[b, :m].copy(),
                        gp_pos=self.gp_pos[b, :m].copy())
        return snap

    def restore(self, b: int | np.ndarray, snap: dict[str, np.ndarray]) -> None:
        """Make lake ``b`` (an index or an array of them) what ``snap`` (from ``snapshot``) was. The regression
        of the RMSE metric is not part of it (rollouts run without ``track_rmse``)."""
        lakes = np.atleast_1d(np.asarray(b, dtype=np.int64))
        m = int(snap["gp_m"])
        if self.model == MODEL_GP:  # a lake that started from prior samples holds more rows than an episode
            self._ensure_gp_rows(m + self.n_agents * max(self.max_steps - int(snap["steps"]), 0))
        for name in self.PER_LAKE:
            getattr(self, name)[lakes] = snap[name]
        if self.model == MODEL_GP and m:
            for lake in lakes:  # per lake: a fancy-indexed block copy would build a temporary of all of them
                self.gp_L[lake, :m, :m] = snap["gp_L"]
                self.gp_W[lake, :m] = snap["gp_W"]
                self.gp_pos[lake, :m] = snap["gp_pos"]

    def compatible(self, other: LakeState) -> bool:
        """Whether lakes of ``other`` can be restored into this state (same map, fleet, model, GP rows)."""
        return (self.nav.shape == other.nav.shape and bool(np.array_equal(self.nav, other.nav))
                and self.n_agents == other.n_agents and self.model == other.model
                and self.max_samples == other.max_samples)

    def greedy(self, b: int) -> np.ndarray:
        """The greedy rule's headings ``(n_agents,)`` int64 for lake ``b`` (``fleet.greedy_headings``)."""
        out = np.zeros(self.n_agents, dtype=np.int64)
        fleet.greedy_headings(int(b), self._lakes, self._rules, self._kernel, self._scratch, self._saved_var, out)
        return out

    def safe_headings(self) -> np.ndarray:
        """``(B, n_agents, 8)`` bool: which headings keep each boat on water (``fleet.safe_headings``)."""
        return fleet.safe_headings(self.nav, self.pos, self.settings.step_length)

    def terminated(self) -> np.ndarray:
        return self.collisions.sum(axis=1) > self.settings.max_collisions

    def truncated(self) -> np.ndarray:
        return self.moves.mean(axis=1) * self.settings.step_length > self.settings.distance_budget

    # -- views -------------------------------------------------------------------------------------------
    def observations(self, lakes: np.ndarray) -> np.ndarray:
        """Every boat's observation of the listed lakes ``(len(lakes), n_agents, 4, H, W)`` float32, made by
        the one builder acting and learning share (``obs.build_observations``, from the compact form a
        transition stores: the lake's uncertainty, the boats' cells, which boat)."""
        lakes = np.asarray(lakes, dtype=np.int64)
        n, boats = len(lakes), self.n_agents
        uncertainty = np.repeat(self.var[lakes], boats, axis=0)  # (n * boats, n_water)
        cells = np.repeat(np.floor(self.pos[lakes]).astype(np.int64), boats, axis=0)  # (n * boats, boats, 2)
        out = np.empty((n, boats, N_CHANNELS, self.height, self.width), dtype=np.float32)
        # the builder's compiled core, without its checks: these arrays are made right here
        fill_observations(self.nav, self.geometry.water_flat, uncertainty, cells, np.tile(np.arange(boats), n),
                          out.reshape(n * boats, N_CHANNELS, self.height, self.width))
        return out

    def cells(self) -> np.ndarray:
        """Every boat's cell ``(B, n_agents, 2)`` int64."""
        return np.floor(self.pos).astype(np.int64)

    def metrics(self) -> dict[str, np.ndarray]:
        """Per-lake metrics after the last step (arrays with a leading lake axis)."""
        distance = np.zeros(self.n_lakes)
        fleet.mean_pairwise_distance(self.pos, distance)
        out = {
            "mean_uncertainty": self.var.sum(axis=1) / (self.height * self.width),
            "water_uncertainty": self.var.mean(axis=1),
            "positions": self.pos.copy(),
            "collisions": self.collisions.copy(),
            "distance": distance,
        }
        if self.settings.track_rmse:
            out["rmse"] = np.array([r.rmse() if r is not None else np.nan for r in self.regressions])
        return out

    def uncertainty_map(self, b: int) -> np.ndarray:
        """The uncertainty map ``(H, W)`` float64 of lake ``b`` (0 on land)."""
        out = np.zeros(self.height * self.width)
        out[self.geometry.water_flat] = self.var[b]
        return out.reshape(self.height, self.width)
