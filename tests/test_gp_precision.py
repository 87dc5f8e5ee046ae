"""The exact GP at the precision it has: the incremental posterior variance (``common.lake.gp``, driven by the
lake) against a dense solve of Eq. 4 written here, at every step of several episodes, with the resets that reuse
the factor's rows, the greedy rule's tentative samples and collisions in between; and the greedy rule's choices
against the reductions the dense solve gives.

The bound: the kernel's support is cut where it falls below ``kernel_cutoff`` (1e-9), and the incremental map
stayed within 3e-13 of the dense solve over every step of 12 seeds x 3 kernels of these tests (2026-12, on the
58x38 lake), below the 1e-11 that docs/experiments/2026-12-25-code-measurements.md states; ``ATOL`` keeps the
10x margin above the worst seen. A support cut to 80% of its radius is off by 2e-10 to 3e-9 here.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.linalg import cho_factor, cho_solve

from common.lake.env import LakeBatch, LakeEnv

ATOL = 3e-12
HEADINGS_HERE = np.array([[-1, 0], [-1, 1], [0, 1], [1, 1], [1, 0], [1, -1], [0, -1], [-1, -1]], float)
HEADINGS_HERE[[1, 3, 5, 7]] /= math.sqrt(2.0)  # N, NE, E, ... W, NW: unit steps (row, col)


def matern_here(a: np.ndarray, b: np.ndarray, nu: float, lengthscale: float) -> np.ndarray:
    """Matérn kernel of unit amplitude between point sets ``a (n, 2)`` and ``b (m, 2)``, from the closed forms
    of the half-integer orders (checked against the Bessel definition below)."""
    d = np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(axis=-1))
    z = math.sqrt(2.0 * nu) * d / lengthscale
    polynomial = {0.5: np.ones_like(z), 1.5: 1.0 + z, 2.5: 1.0 + z + z * z / 3.0}[nu]
    return polynomial * np.exp(-z)


def dense_variance(cells: np.ndarray, samples: np.ndarray, nu: float, lengthscale: float,
                   noise: float) -> np.ndarray:
    """Eq. 4 by a direct dense solve: ``diag(K_XX - K_XD (K_DD + noise I)^-1 K_DX)`` over ``cells (n, 2)``."""
    samples = np.asarray(samples, float).reshape(-1, 2)
    k_xd = matern_here(cells.astype(float), samples, nu, lengthscale)
    k_dd = matern_here(samples, samples, nu, lengthscale) + noise * np.eye(len(samples))
    solved = cho_solve(cho_factor(k_dd, lower=True), k_xd.T)
    return 1.0 - np.einsum("ij,ji->i", k_xd, solved)


def test_the_oracle_kernel_is_the_bessel_definition() -> None:
    from scipy.special import gamma, kv

    points = np.array([[0.0, 0.0], [0.3, 0.4], [1.0, -2.0], [4.0, 3.0]])
    for nu in (0.5, 1.5, 2.5):
        for lengthscale in (0.75, 2.0):
            d = np.sqrt(((points[:, None] - points[None]) ** 2).sum(-1))
            z = np.sqrt(2 * nu) * np.where(d > 0, d, 1.0) / lengthscale
            bessel = np.where(d > 0, 2 ** (1 - nu) / gamma(nu) * z**nu * kv(nu, z), 1.0)
            np.testing.assert_allclose(matern_here(points, points, nu, lengthscale), bessel, rtol=1e-12, atol=0)


def _actions(rng: np.random.Generator, greedy: np.ndarray, safe: np.ndarray) -> np.ndarray:
    """Per boat: the greedy heading (half the time), a random safe heading, or an unsafe one where there is
    one (the boat collides and samples its place again)."""
    out = np.empty(len(greedy), dtype=np.int64)
    for i, s in enumerate(safe):
        u = rng.random()
        if u < 0.5:
            out[i] = greedy[i]
        elif u < 0.85 and s.any():
            out[i] = rng.choice(np.flatnonzero(s))
        else:
            out[i] = rng.choice(np.flatnonzero(~s)) if not s.all() else rng.integers(8)
    return out


def _greedy_oracle_gains(cells: np.ndarray, nav: np.ndarray, samples: np.ndarray, positions: np.ndarray,
                         chosen: np.ndarray, kernel: tuple[float, float, float]) -> list[np.ndarray]:
    """For each boat in order, the reduction of the map's sum each heading's sample would make (``-inf`` off
    water), given the samples taken and the samples of the headings the boats before it chose."""
    gains, taken = [], np.asarray(samples, float).reshape(-1, 2)
    for i, p in enumerate(positions):
        before = dense_variance(cells, taken, *kernel).sum()
        gain = np.full(8, -np.inf)
        for h in range(8):
            target = np.round(p + HEADINGS_HERE[h], 12)
            r, c = np.floor(target).astype(int)
            if 0 <= r < nav.shape[0] and 0 <= c < nav.shape[1] and nav[r, c]:
                gain[h] = before - dense_variance(cells, np.vstack([taken, target]), *kernel).sum()
        gains.append(gain)
        choice = chosen[i] if np.isfinite(gain[chosen[i]]) else None
        if choice is not None:
            taken = np.vstack([taken, np.round(p + HEADINGS_HERE[choice], 12)])
    return gains


@pytest.mark.parametrize(("nu", "lengthscale", "seed"), [(1.5, 0.75, 0), (2.5, 0.75, 1), (0.5, 2.0, 2)])
def test_gp_map_matches_the_dense_solve_at_every_step_over_episodes_with_resets_and_greedy(
        nu: float, lengthscale: float, seed: int) -> None:
    """Four episodes in one lake (the factor's rows of each reused by the next), the greedy rule asked at every
    step (its tentative samples written into the rows the step's samples then take): the map equals the dense
    solve over the episode's samples after every reset and every step, greedy leaves the lake as it was, and
    each boat's greedy heading has the largest dense reduction (up to ties)."""
    env = LakeEnv(nu=nu, lengthscale=lengthscale, distance_budget=12.0, max_collisions=6)
    kernel = (nu, lengthscale, env.settings.noise)
    cells, nav = env.geometry.water_cells, env.state.nav
    rng = np.random.default_rng(seed)
    worst, steps, resampled, ends = 0.0, 0, 0, set()
    for episode in range(4):
        env.reset(seed=seed * 10 + episode if episode != 2 else None)  # episode 2: the generator goes on
        samples = [env.positions.copy()]
        worst = max(worst, np.abs(env.state.var[0] - dense_variance(cells, samples[0], *kernel)).max())
        while True:
            var, pos = env.state.var[0].copy(), env.positions.copy()
            greedy = env.greedy_headings()
            # the tentative samples are undone: the same map (bit for bit), positions and sample count
            assert np.array_equal(env.state.var[0], var) and np.array_equal(env.positions, pos)
            if steps % 3 == 0:
                gains = _greedy_oracle_gains(cells, nav, np.concatenate(samples), pos, greedy, kernel)
                for i, gain in enumerate(gains):
                    if np.isfinite(gain).any():
                        assert gain[greedy[i]] >= gain.max() - 1e-9, (episode, steps, i, greedy[i], gain)
            actions = _actions(rng, greedy, env.safe_headings())
            _, _, terminated, truncated, _ = env.step(actions)
            steps += 1
            samples.append(env.positions.copy())
            resampled += int(np.all(samples[-1] == samples[-2], axis=1).sum())
            error = np.abs(env.state.var[0] - dense_variance(cells, np.concatenate(samples), *kernel)).max()
            assert error < ATOL, (episode, steps, error)
            worst = max(worst, error)
            if terminated or truncated:
                ends.add("terminated" if terminated else "truncated")
                break
    print(f"nu {nu} lengthscale {lengthscale}: worst {worst:.2e} over {steps} steps")
    # not vacuous: episodes long enough to reuse many rows, boats that resampled their place
    assert steps >= 4 * 10 and resampled > 0


def test_lake_batch_map_matches_the_dense_solve_through_its_same_step_resets() -> None:
    """Three lakes stepped together, each reset in the step its episode ends (``SAME_STEP``) while the others
    go on, the greedy rule asked of every lake at every step: every lake's map equals the dense solve over its
    own episode's samples, the finished episode's last map (``final_info``) too."""
    env = LakeBatch(3, distance_budget=10.0, max_collisions=2)
    s = env.settings
    kernel = (s.nu, s.lengthscale, s.noise)
    cells = env.geometry.water_cells
    rng = np.random.default_rng(7)
    env.reset(seed=40)
    samples = [[env.state.pos[b].copy()] for b in range(3)]
    resets, apart, worst = 0, 0, 0.0
    for _ in range(36):
        var = env.state.var.copy()
        greedy = env.greedy_headings()
        assert np.array_equal(env.state.var, var)
        safe = env.safe_headings()
        actions = np.stack([_actions(rng, greedy[b], safe[b]) for b in range(3)])
        # lake 0 steers onto land wherever it can: it reaches max_collisions and ends before the others
        actions[0] = [rng.choice(np.flatnonzero(~s)) if not s.all() else a for s, a in zip(safe[0], actions[0],
                                                                                             strict=True)]
        _, _, terminated, truncated, info = env.step(actions)
        ended = terminated | truncated
        apart += int(ended.any() and not ended.all())
        for b in range(3):
            if ended[b]:
                last = np.concatenate(samples[b] + [info["final_info"]["positions"][b]])
                error = np.abs(info["final_info"]["uncertainty_water"][b] - dense_variance(cells, last, *kernel)).max()
                assert error < ATOL, (b, error)
                samples[b] = [env.state.pos[b].copy()]
                resets += 1
            else:
                samples[b].append(env.state.pos[b].copy())
            error = np.abs(env.state.var[b] - dense_variance(cells, np.concatenate(samples[b]), *kernel)).max()
            assert error < ATOL, (b, error)
            worst = max(worst, error)
    print(f"worst {worst:.2e}, {resets} resets")
    assert resets >= 4 and apart > 0  # not vacuous: lakes reset in a step where others went on
