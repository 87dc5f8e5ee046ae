"""Configuration: every setting is a field of a frozen dataclass, defined once here and imported everywhere.

``EnvSettings`` holds the lake's settings (``LakeEnv(settings=...)``, ``LakeBatch(n, settings)``; their
keyword form takes the same fields). Other parts of the system
add their own dataclasses in this module. Values are checked in ``__post_init__``; a bad value raises
``ValueError`` naming the field and the value.

Loading: ``load_config(cls, toml_path, overrides)`` reads a TOML table and ``key=value`` overrides (dotted keys
reach nested dataclasses, values parsed as TOML literals, so ``--set env.lengthscale=1.5`` works).
"""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib
import typing
from pathlib import Path
from typing import Any

SUPPORTED_NU = (0.5, 1.5, 2.5)
MODELS = ("gp", "legacy")
REWARDS = ("decoupled", "coupled")


class CommandError(RuntimeError):
    """A command used correctly that could not do its job (a training run that crashed, a stack that never
    started): ``lakefleet`` prints one line and exits with status 1. Bad settings and input raise
    ``ValueError`` and exit with 2."""


def _check(cond: bool, field: str, value: Any, why: str) -> None:
    if not cond:
        raise ValueError(f"{field}: {why} (got {value!r})")


@dataclasses.dataclass(frozen=True)
class EnvSettings:
    """Settings of the lake environment. Distances are in cells."""

    map: str = "ypacarai_58x38"  # a built-in map (common.lake.maps) or the path of a map file
    n_agents: int = 4  # boats in the fleet
    model: str = "gp"  # "gp": exact GP posterior variance (Eq. 4); "legacy": the public code's shortcut
    nu: float = 1.5  # Matérn smoothness, one of 0.5, 1.5, 2.5
    lengthscale: float = 0.75  # Matérn lengthscale, cells
    # Observation-noise variance of a sample. 1e-4 keeps repeated samples at one place well conditioned
    # (every Cholesky pivot >= 1e-2) while a sampled point's variance still drops to ~1e-4.
    noise: float = 1e-4
    step_length: float = 1.0  # cells per move
    distance_budget: float = 100.0  # the episode is truncated when the fleet's mean distance exceeds it
    max_collisions: int = 5  # terminated when the fleet's total collisions exceed it
    reward: str = "decoupled"  # or "coupled" (the paper's ablation)
    distance_weight: float = 0.25  # weight of the crowding penalty in a boat's reward
    d_min: float = 2.0  # crowding: the full penalty at this distance to another boat or closer ...
    d_max: float = 5.0  # ... and none from this distance on
    collision_reward: float = -1.0  # a boat's reward in a step where it collides
    track_rmse: bool = False  # also compute the RMSE metric every step (below; not part of the reward)
    # GP regression used for the RMSE metric: same Matérn family (nu above), unit amplitude (the field is
    # z-scored), this fixed lengthscale in cells, noise variance `noise`. Fixed, not fitted, so the metric
    # is deterministic and cheap; 5 cells is close to the width of a Shekel peak on the 58x38 lake.
    rmse_lengthscale: float = 5.0
    # Kernel values below this are treated as exact zeros by the incremental GP (its locality radius).
    kernel_cutoff: float = 1e-9

    def __post_init__(self) -> None:
        _check(isinstance(self.map, str) and len(self.map) > 0, "map", self.map, "must be a map name or path")
        _check(_is_int(self.n_agents) and self.n_agents >= 1, "n_agents", self.n_agents, "must be an integer >= 1")
        _check(self.model in MODELS, "model", self.model, f"must be one of {MODELS}")
        _check(_is_num(self.nu) and float(self.nu) in SUPPORTED_NU, "nu", self.nu, f"must be one of {SUPPORTED_NU}")
        _check(_is_pos(self.lengthscale), "lengthscale", self.lengthscale, "must be a finite number > 0")
        _check(_is_pos(self.noise), "noise", self.noise, "must be a finite number > 0")
        _check(_is_pos(self.step_length), "step_length", self.step_length, "must be a finite number > 0")
        _check(_is_pos(self.distance_budget), "distance_budget", self.distance_budget, "must be a finite number > 0")
        _check(_is_int(self.max_collisions) and self.max_collisions >= 0, "max_collisions", self.max_collisions,
               "must be an integer >= 0")
        _check(self.reward in REWARDS, "reward", self.reward, f"must be one of {REWARDS}")
        _check(_is_num(self.distance_weight) and self.distance_weight >= 0, "distance_weight",
               self.distance_weight, "must be a finite number >= 0")
        _check(_is_num(self.d_min) and self.d_min >= 0, "d_min", self.d_min, "must be a finite number >= 0")
        _check(_is_num(self.d_max) and self.d_max > self.d_min, "d_max", self.d_max, "must be a number > d_min")
        _check(_is_num(self.collision_reward), "collision_reward", self.collision_reward, "must be a finite number")
        _check(isinstance(self.track_rmse, bool), "track_rmse", self.track_rmse, "must be true or false")
        _check(_is_pos(self.rmse_lengthscale), "rmse_lengthscale", self.rmse_lengthscale, "must be a number > 0")
        _check(_is_pos(self.kernel_cutoff) and self.kernel_cutoff < 1e-6, "kernel_cutoff", self.kernel_cutoff,
               "must be a number in (0, 1e-6)")
        object.__setattr__(self, "nu", float(self.nu))
        for name in ("lengthscale", "noise", "step_length", "distance_budget", "distance_weight", "d_min",
                     "d_max", "collision_reward", "rmse_lengthscale", "kernel_cutoff"):
            object.__setattr__(self, name, float(getattr(self, name)))

    @property
    def max_steps(self) -> int:
        """Steps until truncation: the first step whose travelled distance exceeds the budget."""
        return int(math.floor(self.distance_budget / self.step_length + 1e-9)) + 1


def _is_num(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


def _is_pos(x: Any) -> bool:
    return _is_num(x) and x > 0


def _is_int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def env_settings(base: EnvSettings | None = None, /, **settings: Any) -> EnvSettings:
    """``base`` (default: ``EnvSettings()``) with ``settings`` changed, refusing unknown keys with a message
    naming them: what ``LakeEnv`` and ``LakeBatch`` take (``LakeBatch(4, config.env)``, or keywords as
    Gymnasium's ``make`` passes them)."""
    if base is not None and not isinstance(base, EnvSettings):
        raise ValueError(f"settings: expected EnvSettings, got {type(base).__name__}")
    known = {f.name for f in dataclasses.fields(EnvSettings)}
    unknown = sorted(set(settings) - known)
    if unknown:
        raise ValueError(f"{unknown[0]}: unknown environment setting (known: {', '.join(sorted(known))})")
    if base is None:
        return EnvSettings(**settings)
    return dataclasses.replace(base, **settings) if settings else base


# ----------------------------------------------------------------------------------------------------------
# Generic loading of nested dataclass configs from TOML and --set overrides.


def parse_value(text: str) -> Any:
    """Parse an override value as a TOML literal; bare words fall back to strings."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def parse_overrides(pairs: list[str] | None) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for pair in pairs or []:
        if "=" not in pair:
            raise ValueError(f"--set {pair!r}: expected key=value")
        key, value = pair.split("=", 1)
        out[key.strip()] = parse_value(value.strip())
    return out


# The command-line flags that are settings: ``--seed N`` is ``--set seed=N``, and so on. The one table of them
# (``lakefleet train`` and ``up``), so a flag means the same setting in every command.
FLAG_SETTINGS = {"seed": "seed", "network": "network.kind", "episodes": "episodes", "device": "learner.device",
                 "shards": "replay.shards", "actors": "distributed.actors"}


def flag_overrides(args: Any, only: tuple[str, ...] | None = None) -> dict[str, Any]:
    """The overrides of a command's ``--set KEY=VALUE`` and of its setting flags (``FLAG_SETTINGS``, or the
    ``only`` ones of them; a flag wins over a ``--set`` of the same key). A flag the command lacks or left out
    (None, or an empty string) overrides nothing; 0 does (``--shards 0`` is refused by the config, not
    ignored)."""
    overrides = parse_overrides(getattr(args, "set", None))
    for flag, key in FLAG_SETTINGS.items():
        if only is not None and flag not in only:
            continue
        value = getattr(args, flag, None)
        if value is not None and value != "":
            overrides[key] = value
    return overrides


def _nest(flat: dict[str, Any]) -> dict[str, Any]:
    nested: dict[str, Any] = {}
    for key, value in flat.items():
        parts = key.split(".")
        node = nested
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ValueError(f"{key}: {part} is not a table")
        node[parts[-1]] = value
    return nested


def build_dataclass(cls: type, values: dict[str, Any], prefix: str = "") -> Any:
    """Instantiate dataclass ``cls`` from a (nested) dict, naming the full dotted field on any error."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    hints = typing.get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    for key, value in values.items():
        path = f"{prefix}{key}"
        if key not in fields:
            raise ValueError(f"{path}: unknown setting (known: {', '.join(sorted(fields))})")
        hint = hints[key]
        if dataclasses.is_dataclass(hint):
            if not isinstance(value, dict):
                raise ValueError(f"{path}: expected a table of settings, got {value!r}")
            kwargs[key] = build_dataclass(hint, value, prefix=f"{path}.")
        else:
            if hint is float and isinstance(value, int) and not isinstance(value, bool):
                value = float(value)
            kwargs[key] = value
    try:
        return cls(**kwargs)
    except ValueError as err:
        raise ValueError(f"{prefix}{err}") from None
    except TypeError as err:
        raise ValueError(f"{prefix.rstrip('.') or cls.__name__}: {err}") from None


# Settings renamed since a run could have written them (old name -> new, dotted): a run directory's config.toml
# and a shipped policy's read as today's. ``checkpoint_every`` meant episodes at the top and updates in
# ``[distributed]``; each name now says its unit.
RENAMED = {"checkpoint_every": "checkpoint_every_episodes",
           "distributed.checkpoint_every": "distributed.checkpoint_every_updates"}


def _renamed(values: dict[str, Any]) -> dict[str, Any]:
    """``values`` (nested) with the ``RENAMED`` keys under their new names (a new name given too wins)."""
    out = {key: (dict(value) if isinstance(value, dict) else value) for key, value in values.items()}
    for old, new in RENAMED.items():
        *table, old_key = old.split(".")
        new_key = new.split(".")[-1]
        node = out.get(table[0]) if table else out
        if isinstance(node, dict) and old_key in node:
            value = node.pop(old_key)
            node.setdefault(new_key, value)
    return out


def load_config(cls: type, path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> Any:
    """Read ``cls`` from an optional TOML file, then apply dotted ``overrides`` (``RENAMED`` settings read
    under their new names in either)."""
    values: dict[str, Any] = {}
    if path is not None:
        try:
            values = tomllib.loads(Path(path).read_text())
        except (OSError, tomllib.TOMLDecodeError) as err:
            raise ValueError(f"config file {path}: {err}") from None
    merged = _merge(_renamed(values), _renamed(_nest(overrides or {})))
    return build_dataclass(cls, merged)


def _merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in extra.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def to_dict(config: Any) -> dict[str, Any]:
    return dataclasses.asdict(config)


def dump_toml(config: Any) -> str:
    """TOML text of a (nested) dataclass of scalars; ``load_config`` reads it back to the same value."""
    flat: list[str] = []
    tables: list[str] = []
    for key, value in dataclasses.asdict(config).items():
        if isinstance(value, dict):
            body = "\n".join(f"{k} = {_toml_scalar(v)}" for k, v in value.items())
            tables.append(f"[{key}]\n{body}\n")
        else:
            flat.append(f"{key} = {_toml_scalar(value)}")
    return "\n".join(flat) + "\n\n" + "\n".join(tables)


def _toml_scalar(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    raise ValueError(f"cannot write {value!r} as a TOML scalar")


# ----------------------------------------------------------------------------------------------------------
# The agent: network, replay, learner, and the in-process trainer that ties them to the lake.

NETWORKS = ("paper", "compact", "ego")
# the places of the dense layers (``common.network``) that each ``NetworkConfig.noise_in`` makes noisy
NOISY_PLACES = {"all": {"hidden", "stream", "output"}, "streams": {"stream", "output"}, "output": {"output"}}
NOISE_IN = tuple(NOISY_PLACES)
# network settings added after policy files and checkpoints were first written, each with the value that
# builds what the code did before it existed: a saved network config without the key means that value, not
# today's default (``saved_network_values``: ``common.policy_file.load_policy``, ``DQNLearner.from_state``,
# ``common.pretrained.config_difference``)
NETWORK_ADDED_SINCE = {"mask_unsafe": False, "quantiles": 0, "noise_in": "all", "ego_reach": 0}
LOSSES = ("mse", "huber")
# the planners a teacher lake can follow (``actors.teachers``): the greedy rule, receding horizon rhH, or the
# offline optimiser saN (a plan of N seconds' moves per episode, planners.annealing)
TEACHER_PATTERN = re.compile(r"greedy|rh([1-9][0-9]*)|sa([1-9][0-9]*)?")
TEACHER_RULE = "must be 'greedy', 'rhH' with a horizon H >= 1 (e.g. 'rh10') or 'sa'/'saN' with N >= 1 (e.g. 'sa2')"


@dataclasses.dataclass(frozen=True)
class NetworkConfig:
    """The Q-network (``common.network``): ``ego`` (the default: the lake as seen from the observing boat, near
    and coarse), ``paper`` (Fig. 9 of the paper), ``compact`` (strided convolutions over the whole map)."""

    kind: str = "ego"  # "ego", "paper" or "compact" (see above)
    noisy: bool = True  # noisy dense layers (Fortunato et al.); False: plain layers + epsilon-greedy
    sigma0: float = 0.5  # factorised-noise initial scale
    # which dense layers are noisy (with ``noisy``): "output" (the default: the two output layers only),
    # "streams" (the value and advantage streams; the views' and the trunk's layers plain) or "all" (every
    # one, the paper's). Under Adam the hidden layers' sigmas grow with their mus until they are as large, so
    # "all" acts and learns through hidden features about half noise; "output" halves the learned parameters
    # and learns at least as well per minute (docs/experiments/2026-12-24-noise-in-output.md)
    noise_in: str = "output"
    hidden: int = 256  # width of the dense layers
    # ego: side (odd, cells) of the full-resolution window around the observing boat, and of the blocks (odd,
    # cells) of its coarse whole-lake view (``common.network``)
    ego_window: int = 9
    ego_block: int = 5  # the coarse view's block side (odd, cells)
    # ego: blocks of the coarse view on each side of the boat. 0 (the default): as far as the map reaches from
    # anywhere (58x38: 12 x 8, a 25 x 17 view), so the layers fit that map's size only. R > 0: R blocks every
    # way, a (2R + 1)^2 view whatever the map, so one network acts on any lake (a lake wider than the view's
    # reach, 5 R + 2 cells from the boat, is seen up to there; what lies beyond reads as land)
    ego_reach: int = 0
    negative_slope: float = 0.01  # Leaky-ReLU
    # The policy picks only headings that keep the boat on water (acting, evaluation and the target's max);
    # False: every heading, collisions are learned from their penalty as in the paper.
    mask_unsafe: bool = True
    # 0: the head estimates Q (the expected return). N >= 2: a distributional head (QR-DQN, Dabney et al. 2018)
    # estimating N quantiles of the return per heading, Q being their mean (``learner.update``)
    quantiles: int = 0

    def __post_init__(self) -> None:
        _check(self.kind in NETWORKS, "kind", self.kind, f"must be one of {NETWORKS}")
        _check(_is_int(self.quantiles) and (self.quantiles == 0 or 2 <= self.quantiles <= 256), "quantiles",
               self.quantiles, "must be 0 (an expected-value head) or an integer in [2, 256]")
        _check(isinstance(self.mask_unsafe, bool), "mask_unsafe", self.mask_unsafe, "must be true or false")
        _check(isinstance(self.noisy, bool), "noisy", self.noisy, "must be true or false")
        _check(self.noise_in in NOISE_IN, "noise_in", self.noise_in, f"must be one of {NOISE_IN}")
        _check(_is_pos(self.sigma0), "sigma0", self.sigma0, "must be a number > 0")
        _check(_is_int(self.hidden) and self.hidden >= 1, "hidden", self.hidden, "must be an integer >= 1")
        _check(_is_int(self.ego_reach) and self.ego_reach >= 0, "ego_reach", self.ego_reach,
               "must be an integer >= 0 (0: the map's own reach)")
        for name in ("ego_window", "ego_block"):
            value = getattr(self, name)
            _check(_is_int(value) and value >= 1 and value % 2 == 1, name, value, "must be an odd integer >= 1")
        _check(_is_num(self.negative_slope) and 0 <= self.negative_slope < 1, "negative_slope",
               self.negative_slope, "must be in [0, 1)")


def saved_network_values(values: dict[str, Any]) -> dict[str, Any]:
    """A saved network config (a policy file's or a checkpoint's) with the settings it predates filled in as
    the code then behaved (``NETWORK_ADDED_SINCE``), ready for ``NetworkConfig(**...)``."""
    return {**NETWORK_ADDED_SINCE, **values}


@dataclasses.dataclass(frozen=True)
class ReplayConfig:
    """Proportional prioritized replay (Schaul et al.), the paper's values as defaults."""

    capacity: int = 1_000_000  # transitions (over all shards)
    alpha: float = 0.4  # priority exponent
    beta_start: float = 0.6  # importance-weight exponent, annealed linearly ...
    beta_end: float = 1.0  # ... to this value over the run
    eps: float = 1e-6  # added to |TD| so no transition gets priority 0
    min_fill: int = 1000  # transitions stored before learning starts
    samples_per_insert: float = 0.0  # rate limit (0 = off): sampled transitions per inserted transition
    shards: int = 2  # replay shard processes (distributed runs)
    # uncertainty-map rows a store keeps per transition slot (replay.store: each fleet step's maps are kept
    # once, shared by its boats). 0: what the actors' messages need at most, 2 / n_agents + 4 / message_size
    # (a lake-step's boats share its map and its next map; a message may cut two such groups): 0.5625 for the
    # defaults. A store whose senders share fewer maps holds fewer transitions than its capacity (its status
    # says size and rows); 2 never does
    rows_per_transition: float = 0.0

    def __post_init__(self) -> None:
        _check(_is_int(self.capacity) and self.capacity >= 1, "capacity", self.capacity, "must be an integer >= 1")
        _check(_is_num(self.alpha) and 0 <= self.alpha <= 1, "alpha", self.alpha, "must be in [0, 1]")
        _check(_is_num(self.beta_start) and 0 <= self.beta_start <= 1, "beta_start", self.beta_start,
               "must be in [0, 1]")
        _check(_is_num(self.beta_end) and 0 <= self.beta_end <= 1, "beta_end", self.beta_end, "must be in [0, 1]")
        _check(_is_pos(self.eps), "eps", self.eps, "must be a number > 0")
        _check(_is_int(self.min_fill) and self.min_fill >= 1, "min_fill", self.min_fill, "must be an integer >= 1")
        _check(_is_num(self.samples_per_insert) and self.samples_per_insert >= 0, "samples_per_insert",
               self.samples_per_insert, "must be a number >= 0")
        _check(_is_int(self.shards) and self.shards >= 1, "shards", self.shards, "must be an integer >= 1")
        _check(_is_num(self.rows_per_transition) and 0 <= self.rows_per_transition <= 2, "rows_per_transition",
               self.rows_per_transition, "must be in [0, 2] (0: derived)")


@dataclasses.dataclass(frozen=True)
class LearnerConfig:
    """The DQN update. Defaults: what learned fastest per minute of a CPU learner (docs/experiments/README.md);
    the paper's Table 2 values (lr 1e-4, gamma 0.99, 1-step, target copy every 1000) are in ``deploy/paper.toml``."""

    lr: float = 1e-3  # Adam's learning rate (the start of lr_decay's schedule)
    batch_size: int = 64  # transitions per update
    gamma: float = 0.9  # discount factor
    n_step: int = 3  # steps of the n-step return
    target_update: int = 250  # hard copy of the online net into the target net every this many updates
    double_dqn: bool = True  # False: the public code's plain max target
    loss: str = "mse"  # or "huber"
    grad_clip: float = 0.0  # max gradient norm; 0 = no clipping
    demo_weight: float = 1.0  # weight of the large-margin loss on demonstrations (DQfD's lambda_E; 0 = off)
    margin: float = 0.8  # the large margin: how far the demonstrated heading must lead the others (DQfD's l)
    # learner updates over which demo_weight falls linearly to 0 (0 = constant): a teacher the policy has
    # passed (greedy) stops pulling it back once the TD targets can speak for themselves
    demo_decay: int = 0
    # learner updates over which the learning rate falls linearly from lr to lr_end, then stays (0 = constant
    # lr): a constant step size leaves the weights in a noise ball around the fixed point; a falling one
    # shrinks it. 120,000 ends the fall within the first hour of a CPU learner
    # (docs/experiments/2026-12-22-falling-learning-rate.md); a CUDA learner gets there sooner, as the
    # schedule follows updates, not minutes
    lr_decay: int = 120_000
    lr_end: float = 1e-4  # the learning rate at the end of lr_decay
    # updates an exponential moving average of the online weights spans (step max(1/N, 1/updates); 0 = off):
    # the kept policies, the policy files and a checkpoint's acting weights are then that average, where
    # the online weights wander between checkpoints; the actors still act (explore) with the online weights.
    # 20,000 acted better than the online weights (docs/experiments/2026-12-22-averaged-weights.md)
    average_horizon: int = 20_000
    # Munchausen targets (Vieillard et al. 2020; 0 = off, the plain double-DQN target): the target network's
    # softmax policy pi = softmax(Q_target / munchausen_tau) over the safe headings replaces the max at s'
    # (its soft value) and adds munchausen * clip(tau * log pi(a|s), munchausen_clip, 0) to the reward: an
    # implicit KL penalty between successive policies, which widens the action gaps. The paper's values are
    # alpha 0.9, tau 0.03, clip -1 (learner.update)
    munchausen: float = 0.0
    munchausen_tau: float = 0.03  # the softmax temperature tau
    munchausen_clip: float = -1.0  # the lower clip of tau * log pi
    epsilon_start: float = 1.0  # epsilon-greedy (only when network.noisy is False) ...
    epsilon_end: float = 0.05  # ... to this value ...
    epsilon_fraction: float = 0.33  # ... annealed over this fraction of training
    device: str = "cpu"  # the learner's torch device: "cpu", "cuda" or "cuda:N"

    def __post_init__(self) -> None:
        _check(_is_pos(self.lr), "lr", self.lr, "must be a number > 0")
        _check(_is_int(self.batch_size) and self.batch_size >= 1, "batch_size", self.batch_size,
               "must be an integer >= 1")
        _check(_is_num(self.gamma) and 0 <= self.gamma <= 1, "gamma", self.gamma, "must be in [0, 1]")
        _check(_is_int(self.n_step) and self.n_step >= 1, "n_step", self.n_step, "must be an integer >= 1")
        _check(_is_int(self.target_update) and self.target_update >= 1, "target_update", self.target_update,
               "must be an integer >= 1")
        _check(isinstance(self.double_dqn, bool), "double_dqn", self.double_dqn, "must be true or false")
        _check(self.loss in LOSSES, "loss", self.loss, f"must be one of {LOSSES}")
        _check(_is_num(self.grad_clip) and self.grad_clip >= 0, "grad_clip", self.grad_clip, "must be >= 0")
        _check(_is_num(self.demo_weight) and self.demo_weight >= 0, "demo_weight", self.demo_weight, "must be >= 0")
        _check(_is_num(self.margin) and self.margin >= 0, "margin", self.margin, "must be >= 0")
        _check(_is_int(self.demo_decay) and self.demo_decay >= 0, "demo_decay", self.demo_decay,
               "must be an integer >= 0")
        _check(_is_int(self.lr_decay) and self.lr_decay >= 0, "lr_decay", self.lr_decay, "must be an integer >= 0")
        _check(_is_pos(self.lr_end), "lr_end", self.lr_end, "must be a number > 0")
        # with the schedule on by default, a smaller lr set alone would otherwise rise to lr_end unnoticed
        _check(self.lr_decay == 0 or self.lr_end <= self.lr, "lr_end", self.lr_end,
               f"must be <= lr ({self.lr}) while lr_decay > 0 (the rate falls; set lr_end too, or lr_decay=0 "
               "for a constant lr)")
        _check(_is_int(self.average_horizon) and self.average_horizon >= 0, "average_horizon",
               self.average_horizon, "must be an integer >= 0")
        _check(_is_num(self.munchausen) and 0 <= self.munchausen <= 1, "munchausen", self.munchausen,
               "must be in [0, 1]")
        _check(_is_pos(self.munchausen_tau), "munchausen_tau", self.munchausen_tau, "must be a number > 0")
        _check(_is_num(self.munchausen_clip) and self.munchausen_clip < 0, "munchausen_clip",
               self.munchausen_clip, "must be a number < 0")
        for name in ("epsilon_start", "epsilon_end", "epsilon_fraction"):
            value = getattr(self, name)
            _check(_is_num(value) and 0 <= value <= 1, name, value, "must be in [0, 1]")
        _check(isinstance(self.device, str) and (self.device == "cpu" or self.device.startswith("cuda")),
               "device", self.device, "must be 'cpu' or 'cuda[:N]'")


@dataclasses.dataclass(frozen=True)
class DistributedConfig:
    """The actor-learner system (``lakefleet up``): process counts, message sizes, periods."""

    actors: int = 0  # actor processes; 0 = one per spare core (cores - shards - 1, at least 1)
    message_size: int = 64  # transitions per insert message
    weights_every: int = 100  # learner updates between weight publications
    weights_check_every: int = 20  # actor steps between looks for newer weights (never blocks stepping)
    weights_dtype: str = "float16"  # on the wire
    prefetch: int = 4  # sampled batches the learner keeps ready
    status_period_s: float = 2.0  # every process reports its rates this often
    checkpoint_every_updates: int = 2000  # learner updates between checkpoints
    # seconds between replay-shard snapshots (0 = only on shutdown); a full 5e5-transition shard writes ~1.7 GB,
    # tens of seconds of a busy CPU, so the default trades a 5-minute loss bound for writing it less often
    shard_snapshot_s: float = 300.0
    port: int = 0  # the learner's (seed) port on 127.0.0.1; 0 = pick a free one at launch
    ape_x_epsilon: float = 0.4  # epsilon mode: actor i of N explores with 0.4 ** (1 + 7 i / (N - 1))
    learner_threads: int = 1  # torch threads of the learner process

    def __post_init__(self) -> None:
        _check(_is_int(self.actors) and self.actors >= 0, "actors", self.actors, "must be an integer >= 0")
        for name in ("message_size", "weights_every", "weights_check_every", "prefetch", "checkpoint_every_updates",
                     "learner_threads"):
            value = getattr(self, name)
            _check(_is_int(value) and value >= 1, name, value, "must be an integer >= 1")
        _check(self.weights_dtype in ("float16", "float32"), "weights_dtype", self.weights_dtype,
               "must be float16 or float32")
        _check(_is_pos(self.status_period_s), "status_period_s", self.status_period_s, "must be a number > 0")
        _check(_is_num(self.shard_snapshot_s) and self.shard_snapshot_s >= 0, "shard_snapshot_s",
               self.shard_snapshot_s, "must be a number >= 0")
        _check(_is_int(self.port) and 0 <= self.port < 65536, "port", self.port, "must be in [0, 65535]")
        _check(_is_num(self.ape_x_epsilon) and 0 <= self.ape_x_epsilon <= 1, "ape_x_epsilon",
               self.ape_x_epsilon, "must be in [0, 1]")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Everything a training run needs; written resolved into the run directory."""

    env: EnvSettings = dataclasses.field(default_factory=EnvSettings)
    network: NetworkConfig = dataclasses.field(default_factory=NetworkConfig)
    replay: ReplayConfig = dataclasses.field(default_factory=ReplayConfig)
    learner: LearnerConfig = dataclasses.field(default_factory=LearnerConfig)
    distributed: DistributedConfig = dataclasses.field(default_factory=DistributedConfig)
    # a run's length in episodes: the in-process trainer stops there, and the annealed values (replay's beta,
    # epsilon) reach their end there (`lakefleet up` itself runs until --duration or Ctrl-C)
    episodes: int = 50_000
    lakes: int = 4  # lakes each actor steps at once (one forward pass serves them all)
    # lakes each actor (and the in-process trainer) also steps with a planner as a teacher: their
    # transitions are demonstrations (the learner's large-margin loss); 0 = no teacher
    teacher_lakes: int = 1
    # the planner they follow (actors.teachers): "greedy" (the compiled greedy rule) or "rhH" (receding
    # horizon over H steps, e.g. "rh10": a GA plan search every fleet step, hundreds of times greedy's cost)
    teacher: str = "greedy"
    # share of an actor's stepping time the teacher lakes may take: 0 = they step with every step of its
    # own lakes (right for greedy); in (0, 1) they step only while their time stays within that share (an rhH
    # teacher; docs/experiments/2026-12-23-rh10-teacher.md)
    teacher_share: float = 0.0
    updates_per_step: float = 1.0  # learner updates per fleet step (in-process trainer)
    seed: int = 0  # seeds the networks, the lakes and the sampling (each process derives its own)
    checkpoint_every_episodes: int = 500  # episodes between checkpoints (in-process trainer)
    keep_checkpoints: int = 3  # the newest checkpoints kept; older ones are deleted
    # also keep the policy (online network, float16, ~3 MB) at every multiple of this many minutes of
    # training, never pruned: RUN/policies/minute-MMM.pt, a run's learning curve (0 = off)
    keep_every_minutes: float = 5.0

    def __post_init__(self) -> None:
        _check(_is_int(self.episodes) and self.episodes >= 1, "episodes", self.episodes, "must be an integer >= 1")
        _check(_is_int(self.lakes) and self.lakes >= 1, "lakes", self.lakes, "must be an integer >= 1")
        _check(isinstance(self.teacher, str) and TEACHER_PATTERN.fullmatch(self.teacher) is not None, "teacher",
               self.teacher, TEACHER_RULE)
        _check(_is_num(self.teacher_share) and 0 <= self.teacher_share < 1, "teacher_share", self.teacher_share,
               "must be in [0, 1)")
        _check(_is_int(self.teacher_lakes) and self.teacher_lakes >= 0, "teacher_lakes", self.teacher_lakes,
               "must be an integer >= 0")
        _check(_is_num(self.updates_per_step) and self.updates_per_step >= 0, "updates_per_step",
               self.updates_per_step, "must be a number >= 0")
        _check(_is_int(self.seed) and self.seed >= 0, "seed", self.seed, "must be an integer >= 0")
        _check(_is_int(self.checkpoint_every_episodes) and self.checkpoint_every_episodes >= 1,
               "checkpoint_every_episodes", self.checkpoint_every_episodes, "must be an integer >= 1")
        _check(_is_int(self.keep_checkpoints) and self.keep_checkpoints >= 1, "keep_checkpoints",
               self.keep_checkpoints, "must be an integer >= 1")
        _check(_is_num(self.keep_every_minutes) and self.keep_every_minutes >= 0, "keep_every_minutes",
               self.keep_every_minutes, "must be a number >= 0")
