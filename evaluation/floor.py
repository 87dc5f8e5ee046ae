"""The floor: the best-known plan of every mission of a mission set, kept in the repository.

For the paper's metric U(t=T) (``info["mean_uncertainty"]`` of ``LakeEnv`` after the episode) what a plan
leaves depends only on the boats' start cells and the joint plan of headings, never on what the boats measure
(the ground truth), so the best policy for a mission is an offline plan. The floor is the lowest U any plan
found so far reaches on each mission; every evaluation table shows its gap to it.

Floor files
    One JSON file per (mission set, model) in the floor directory: ``evaluation/floors/`` (package data),
    or ``$LAKEFLEET_FLOORS``, or a command's ``--floors DIR``. Named ``<mission set>-<model>.json``
    (``default-legacy.json``, ``validation-gp.json``; ``<name>-<digest[:8]>-<model>.json`` when that name is
    taken by other missions). A file is found by its digest, not by its name::

        {"schema": 1, "kind": "lakefleet floor",
         "missions": "default",                  # the mission set's name (the scenario file's)
         "model": "legacy",
         "digest": "sha256:...",                 # mission_digest(settings, starts) below
         "settings": {...},                      # every EnvSettings field but track_rmse (map, n_agents, model, ...)
         "map_sha256": "...",                    # the navigation grid the digest covers
         "starts": [[[r, c], ...], ...],         # every mission's start cells, in the file's order
         "plans": [{"index": 0, "start": [[r, c], ...], "uncertainty": 0.0613,
                    "headings": [[h, ...], ...], # n_agents x n_steps ints (0-7, clockwise from north)
                    "found_by": "sa60",          # the policy spec that found it
                    "command": "lakefleet floor improve --policy sa60 ...", "date": "2025-01-01T00:00:00Z"}]}

    A floor may cover only some missions of its set (``plans`` lists those it has).

Digest
    SHA-256 of the canonical JSON of: the settings (``dataclasses.asdict(EnvSettings)`` minus ``track_rmse``
    and ``map``), the SHA-256 of the navigation grid (shape and cells, so a map given as a path is the same lake
    wherever it lies) and every mission's start cells. Not the ground-truth seeds: U does not depend on them.
    A floor whose digest does not match the run's missions is not used.

The judge
    ``replay(settings, start, headings)`` plays a plan in a real ``LakeEnv`` (the exact settings,
    ``track_rmse=False``) and returns ``(U, collisions)``. It judges every stored plan: ``read_floor`` replays
    each plan and refuses (``ValueError`` naming the file and mission) a file whose stored U differs from its
    replay by more than ``TOLERANCE``, whose plan collides, or whose digest does not match its contents.

Merging
    ``merge(candidates)``: a candidate (``Candidate``: mission set digest, index, start, headings, found_by,
    command) is replayed; it replaces the stored plan only when its replayed U is lower by more than
    ``IMPROVEMENT`` (1e-12) and it has 0 collisions; a candidate for missions no floor file has (digest), a
    start other than the mission's, a colliding or malformed plan is refused with the reason. Each changed
    file is rewritten atomically (a temporary file, then ``os.replace``). ``merge(..., create=MissionSet)``
    makes the floor file of that set when none exists (``lakefleet floor improve``).

Gap
    ``gap_pct = 100 * (U_mean_policy / U_mean_floor - 1)``: the ratio of the means over the same missions
    (those the policy played; nan when the floor lacks one of them). 0 is the floor; 5 is 5 % more uncertainty
    left than the best-known plans leave.

``better-plans.json`` (``lakefleet evaluate`` writes it where a played plan beats the floor; ``lakefleet floor
merge`` reads it)::

    {"schema": 1, "kind": "lakefleet better plans", "missions": "default", "model": "legacy",
     "digest": "sha256:...", "candidates": [{"digest": ..., "index": 3, "start": [[r, c], ...],
     "headings": [[...], ...], "found_by": "sa60", "command": "...", "uncertainty": 0.0601, "date": ...}]}
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import json
import math
import os
import shlex
import sys
import tempfile
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from common.config import EnvSettings, env_settings

SCHEMA_VERSION = 1
FLOOR_KIND = "lakefleet floor"
CANDIDATES_KIND = "lakefleet better plans"
FLOORS_DIR = Path(__file__).resolve().parent / "floors"
FLOORS_ENV = "LAKEFLEET_FLOORS"
IMPROVEMENT = 1e-12  # a candidate must beat the stored plan by more than this
TOLERANCE = 1e-9  # a stored U must agree with its replay within this


def floors_dir(override: str | Path | None = None) -> Path:
    """The floor directory: ``override``, else ``$LAKEFLEET_FLOORS``, else ``evaluation/floors/``."""
    if override:
        return Path(override)
    return Path(os.environ[FLOORS_ENV]) if os.environ.get(FLOORS_ENV) else FLOORS_DIR


def gap_pct(policy_mean: float, floor_mean: float) -> float:
    """``100 * (policy_mean / floor_mean - 1)`` (nan when either is missing or the floor is not > 0)."""
    if not (math.isfinite(policy_mean) and math.isfinite(floor_mean)) or floor_mean <= 0:
        return float("nan")
    return 100.0 * (policy_mean / floor_mean - 1.0)


def now() -> str:
    return datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def command_line(argv: Sequence[str] | None = None) -> str:
    """This process's command line as a user would type it (``lakefleet ...``)."""
    argv = list(sys.argv if argv is None else argv)
    program = Path(argv[0]).as_posix() if argv else "lakefleet"
    if program.endswith(("lakefleet", "deploy/cli.py")):
        head = ["lakefleet"]
    elif program.endswith("evaluation/harness.py"):
        head = ["python", "-m", "evaluation.harness"]
    else:
        head = [Path(program).name]
    return shlex.join(head + argv[1:])


# ----------------------------------------------------------------------------------------------------------
# Mission sets and their digest.


def _settings_dict(settings: EnvSettings | dict[str, Any]) -> dict[str, Any]:
    """Every EnvSettings field but ``track_rmse`` (checked: a bad value is a ``ValueError`` naming it)."""
    values = dataclasses.asdict(settings) if isinstance(settings, EnvSettings) else dict(settings)
    values.pop("track_rmse", None)
    values = dataclasses.asdict(env_settings(**values))
    values.pop("track_rmse")
    return values


def map_digest(map_name: str) -> str:
    from common.lake.maps import load_map

    nav = np.ascontiguousarray(load_map(map_name), dtype=np.uint8)
    return hashlib.sha256(f"{nav.shape}".encode() + nav.tobytes()).hexdigest()


def _starts(starts: Iterable[Any]) -> list[list[list[int]]]:
    return [[[int(r), int(c)] for r, c in start] for start in starts]


def mission_digest(settings: EnvSettings | dict[str, Any], starts: Iterable[Any]) -> str:
    """The digest of a mission set: its settings (but track_rmse), its lake and its missions' starts."""
    values = _settings_dict(settings)
    grid = map_digest(values.pop("map"))
    text = json.dumps({"settings": values, "map_sha256": grid, "starts": _starts(starts)}, sort_keys=True,
                      separators=(",", ":"))
    return "sha256:" + hashlib.sha256(text.encode()).hexdigest()


@dataclasses.dataclass(frozen=True)
class MissionSet:
    """What a floor is for: a name, the settings (a dict, track_rmse False) and every mission's start."""

    name: str
    settings: dict[str, Any]
    starts: tuple[tuple[tuple[int, int], ...], ...]
    digest: str

    @property
    def model(self) -> str:
        return str(self.settings["model"])


def set_name(scenarios: str | Path | None) -> str:
    """A mission set's name from a ``--scenarios`` value: ``default``, ``validation`` or the file's stem."""
    if scenarios is None:
        return "default"
    return Path(str(scenarios)).stem or "missions"


def mission_set(scenarios: Any = None, model: str | None = None, name: str | None = None) -> MissionSet:
    """The mission set of a ``ScenarioFile`` or of a ``--scenarios`` value (None, a shipped name, a path)."""
    from evaluation.scenarios import ScenarioFile, load_scenarios

    if isinstance(scenarios, ScenarioFile):
        scenario_file, label = scenarios, name or "missions"
    else:
        scenario_file, label = load_scenarios(scenarios), name or set_name(scenarios)
    settings = _settings_dict(scenario_file.settings(model=model, track_rmse=False))
    starts = tuple(tuple((int(r), int(c)) for r, c in s.start) for s in scenario_file.scenarios)
    return MissionSet(label, settings, starts, mission_digest(settings, starts))


# ----------------------------------------------------------------------------------------------------------
# The judge.


def replay(settings: EnvSettings | dict[str, Any], start: Any, headings: Any) -> tuple[float, int]:
    """Play ``headings`` (``n_agents x n_steps`` ints) from ``start`` in a ``LakeEnv`` with ``settings``
    (track_rmse off); return ``(U, collisions)``: the final mean uncertainty and the fleet's collisions (at
    the step the episode ended: a plan with more than ``max_collisions`` collisions ends there). ``ValueError``
    when the plan is not one heading per boat for every step of the episode (too few, or more than the
    distance budget allows)."""
    from common.lake.env import LakeEnv

    env = LakeEnv(settings=env_settings(**_settings_dict(settings), track_rmse=False))
    plan = np.asarray(headings)
    n_agents = env.settings.n_agents
    if plan.ndim != 2 or plan.shape[0] != n_agents or plan.dtype.kind not in "iu":
        raise ValueError(f"headings: expected {n_agents} rows (one per boat) of integer headings, "
                         f"got shape {plan.shape} of {plan.dtype}")
    _, info = env.reset(seed=0, options={"start": _starts([start])[0], "ground_truth_seed": 0})
    steps = plan.shape[1]
    for t in range(steps):
        _, _, terminated, truncated, info = env.step(plan[:, t].astype(np.int64))
        if terminated:  # more collisions than max_collisions: the episode ends here, whatever the plan says
            break
        if truncated and t + 1 < steps:
            raise ValueError(f"headings: the episode ended after {t + 1} steps, the plan has {steps}")
    if not env.done:
        raise ValueError(f"headings: the plan has {steps} steps, the episode has not ended")
    return float(info["mean_uncertainty"]), int(np.sum(info["collisions"]))


# ----------------------------------------------------------------------------------------------------------
# Floor files.


@dataclasses.dataclass
class Plan:
    index: int
    start: list[list[int]]
    uncertainty: float
    headings: list[list[int]]  # n_agents x n_steps
    found_by: str
    command: str
    date: str

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclasses.dataclass
class Floor:
    """A floor file, read and checked (``read_floor``)."""

    path: Path
    missions: str
    model: str
    digest: str
    settings: dict[str, Any]
    starts: list[list[list[int]]]
    plans: dict[int, Plan]

    def uncertainty(self, index: int) -> float:
        """The floor's U of mission ``index`` (nan when it has no plan for it)."""
        plan = self.plans.get(int(index))
        return plan.uncertainty if plan is not None else float("nan")

    def mean(self, indices: Iterable[int] | None = None) -> float:
        """Mean U over ``indices`` (default: every mission of the set); nan when one has no plan."""
        chosen = range(len(self.starts)) if indices is None else list(indices)
        values = [self.uncertainty(k) for k in chosen]
        return float(np.mean(values)) if values else float("nan")

    def to_dict(self) -> dict[str, Any]:
        return {"schema": SCHEMA_VERSION, "kind": FLOOR_KIND, "missions": self.missions, "model": self.model,
                "digest": self.digest, "settings": self.settings, "map_sha256": map_digest(self.settings["map"]),
                "starts": self.starts, "plans": [self.plans[k].to_dict() for k in sorted(self.plans)]}


def _dumps(data: Any, depth: int = 0) -> str:
    """JSON, indented, with every list of numbers on one line (a boat's headings), and a short list of them
    too (a mission's start cells)."""
    pad, inner = " " * depth, " " * (depth + 1)
    if isinstance(data, dict) and data:
        items = [f"{inner}{json.dumps(str(k))}: {_dumps(v, depth + 1)}" for k, v in data.items()]
        return "{\n" + ",\n".join(items) + f"\n{pad}}}"
    if isinstance(data, list | tuple) and data and not _numbers(data):
        flat = json.dumps(data)
        if len(flat) <= 80 and all(isinstance(v, list | tuple) and _numbers(v) for v in data):
            return flat
        return "[\n" + ",\n".join(f"{inner}{_dumps(v, depth + 1)}" for v in data) + f"\n{pad}]"
    return json.dumps(data)


def _numbers(values: Any) -> bool:
    return all(isinstance(x, int | float) and not isinstance(x, bool) for x in values)


def _write_atomic(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(handle, "w") as f:
            f.write(text)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # a repository file, not mkstemp's 0600
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _read_json(path: Path, kind: str) -> dict[str, Any]:
    try:
        raw = json.loads(Path(path).read_text())
    except OSError as err:
        raise ValueError(f"{path}: cannot read it ({err.strerror})") from None
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from None
    if not isinstance(raw, dict) or raw.get("kind") != kind:
        raise ValueError(f"{path}: not a {kind} file (its 'kind' must be {kind!r})")
    if raw.get("schema") != SCHEMA_VERSION:
        raise ValueError(f"{path}: schema {raw.get('schema')!r}, this code reads schema {SCHEMA_VERSION}")
    return raw


def read_floor(path: str | Path, verify: bool = True) -> Floor:
    """Read a floor file; with ``verify`` (the default) recompute its digest and replay every plan, refusing
    (``ValueError`` naming the file and the mission) a stored U its plan does not reach or a colliding plan."""
    path = Path(path)
    raw = _read_json(path, FLOOR_KIND)
    try:
        settings = _settings_dict(raw["settings"])
        starts = _starts(raw["starts"])
        plans = {}
        for entry in raw["plans"]:
            plan = Plan(index=int(entry["index"]), start=_starts([entry["start"]])[0],
                        uncertainty=float(entry["uncertainty"]), headings=[list(map(int, row)) for row in
                                                                           entry["headings"]],
                        found_by=str(entry["found_by"]), command=str(entry["command"]), date=str(entry["date"]))
            plans[plan.index] = plan
        floor = Floor(path, str(raw["missions"]), str(raw["model"]), str(raw["digest"]), settings, starts, plans)
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"{path}: malformed floor file ({type(err).__name__}: {err})") from None
    if not verify:
        return floor
    digest = mission_digest(settings, starts)
    if digest != floor.digest:
        raise ValueError(f"{path}: its digest {floor.digest} does not match its settings and starts ({digest})")
    for k, plan in sorted(plans.items()):
        where = f"{path}: mission {k}"
        if not 0 <= k < len(starts):
            raise ValueError(f"{where}: no such mission (the set has {len(starts)})")
        if plan.start != starts[k]:
            raise ValueError(f"{where}: start {plan.start} is not the mission's {starts[k]}")
        try:
            u, collisions = replay(settings, plan.start, plan.headings)
        except ValueError as err:
            raise ValueError(f"{where}: {err}") from None
        if collisions:
            raise ValueError(f"{where}: the plan collides {collisions} times")
        if abs(u - plan.uncertainty) > TOLERANCE:
            raise ValueError(f"{where}: the file claims U {plan.uncertainty!r}, its plan replays to {u!r}")
    return floor


def _floor_files(directory: Path) -> list[Path]:
    return sorted(directory.glob("*.json")) if directory.is_dir() else []


def find_floor_file(digest: str, floors: str | Path | None = None) -> Path | None:
    """The floor file whose digest is ``digest`` in the floor directory, or None."""
    for path in _floor_files(floors_dir(floors)):
        try:
            raw = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise ValueError(f"{path}: not a readable floor file ({err})") from None
        if isinstance(raw, dict) and raw.get("kind") == FLOOR_KIND and raw.get("digest") == digest:
            return path
    return None


def load_floor(scenarios: Any = None, model: str | None = None, floors: str | Path | None = None) -> Floor | None:
    """The checked floor of a mission set (a ``ScenarioFile``, a ``MissionSet`` or a ``--scenarios`` value:
    None, ``default``, ``validation``, a path) under ``model`` (default: the file's), or None when no floor
    file has its digest."""
    missions = scenarios if isinstance(scenarios, MissionSet) else mission_set(scenarios, model)
    path = find_floor_file(missions.digest, floors)
    return read_floor(path) if path is not None else None


def new_floor_path(missions: MissionSet, floors: str | Path | None = None) -> Path:
    directory = floors_dir(floors)
    path = directory / f"{missions.name}-{missions.model}.json"
    if path.exists():  # the name is another set's: keep both
        path = directory / f"{missions.name}-{missions.digest.split(':')[-1][:8]}-{missions.model}.json"
    return path


def write_floor(floor: Floor) -> None:
    _write_atomic(floor.path, _dumps(floor.to_dict()) + "\n")


# ----------------------------------------------------------------------------------------------------------
# Candidates and merging.


@dataclasses.dataclass
class Candidate:
    """A plan offered to the floor: for mission ``index`` of the set with digest ``digest``."""

    digest: str
    index: int
    start: list[list[int]]
    headings: list[list[int]]  # n_agents x n_steps
    found_by: str
    command: str
    uncertainty: float = float("nan")  # as its finder measured it (the replay decides)
    date: str = ""

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def write_candidates(path: str | Path, missions: MissionSet, candidates: list[Candidate]) -> None:
    data = {"schema": SCHEMA_VERSION, "kind": CANDIDATES_KIND, "missions": missions.name, "model": missions.model,
            "digest": missions.digest, "candidates": [c.to_dict() for c in candidates]}
    _write_atomic(Path(path), _dumps(data) + "\n")


def read_candidates(path: str | Path) -> list[Candidate]:
    """The candidates of a ``better-plans.json`` (``ValueError`` naming the file when it is not one)."""
    raw = _read_json(Path(path), CANDIDATES_KIND)
    try:
        return [Candidate(digest=str(c["digest"]), index=int(c["index"]), start=_starts([c["start"]])[0],
                          headings=[list(map(int, row)) for row in c["headings"]], found_by=str(c["found_by"]),
                          command=str(c["command"]), uncertainty=float(c.get("uncertainty", "nan")),
                          date=str(c.get("date", ""))) for c in raw["candidates"]]
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"{path}: malformed better-plans file ({type(err).__name__}: {err})") from None


@dataclasses.dataclass
class MergeReport:
    improved: list[dict[str, Any]] = dataclasses.field(default_factory=list)  # file, index, old, new, found_by
    kept: list[dict[str, Any]] = dataclasses.field(default_factory=list)  # not better than the stored plan
    refused: list[dict[str, Any]] = dataclasses.field(default_factory=list)  # index, digest, reason
    written: list[Path] = dataclasses.field(default_factory=list)

    def lines(self) -> list[str]:
        out = []
        for r in self.improved:
            old = "none" if math.isnan(r["old"]) else f"{r['old']:.6f}"
            out.append(f"{Path(r['file']).name} mission {r['index']}: {old} -> {r['new']:.6f} ({r['found_by']})")
        for r in self.refused:
            out.append(f"refused: mission {r['index']} ({r['found_by']}): {r['reason']}")
        out.append(f"{len(self.improved)} improved, {len(self.kept)} not better, {len(self.refused)} refused"
                   + (f"; wrote {', '.join(str(p) for p in self.written)}" if self.written else ""))
        return out


def merge(candidates: Iterable[Candidate], floors: str | Path | None = None,
          create: MissionSet | None = None) -> MergeReport:
    """Replay every candidate and keep it where it beats its mission's stored plan (by > ``IMPROVEMENT``,
    0 collisions); rewrite each changed floor file atomically. ``create``: the mission set whose floor file
    is made when none exists."""
    report = MergeReport()
    loaded: dict[str, Floor | None] = {}
    changed: set[str] = set()
    for c in candidates:
        if c.digest not in loaded:
            path = find_floor_file(c.digest, floors)
            if path is not None:
                loaded[c.digest] = read_floor(path)
            elif create is not None and create.digest == c.digest:
                loaded[c.digest] = Floor(new_floor_path(create, floors), create.name, create.model, create.digest,
                                         dict(create.settings), _starts(create.starts), {})
            else:
                loaded[c.digest] = None
        floor = loaded[c.digest]

        def refuse(reason: str, c: Candidate = c) -> None:
            report.refused.append({"index": c.index, "digest": c.digest, "found_by": c.found_by, "reason": reason})

        if floor is None:
            refuse(f"no floor file for missions {c.digest} in {floors_dir(floors)} (`lakefleet floor improve` "
                   f"makes one)")
            continue
        if not 0 <= c.index < len(floor.starts):
            refuse(f"no mission {c.index} in {floor.missions} ({len(floor.starts)} missions)")
            continue
        if _starts([c.start])[0] != floor.starts[c.index]:
            refuse(f"start {c.start} is not mission {c.index}'s {floor.starts[c.index]}")
            continue
        try:
            u, collisions = replay(floor.settings, c.start, c.headings)
        except ValueError as err:
            refuse(str(err))
            continue
        if collisions:
            refuse(f"the plan collides {collisions} times")
            continue
        old = floor.uncertainty(c.index)
        if not math.isnan(old) and not u < old - IMPROVEMENT:
            report.kept.append({"index": c.index, "stored": old, "offered": u, "found_by": c.found_by})
            continue
        floor.plans[c.index] = Plan(c.index, floor.starts[c.index], u, [list(map(int, r)) for r in c.headings],
                                    c.found_by, c.command, c.date or now())
        report.improved.append({"file": str(floor.path), "index": c.index, "old": old, "new": u,
                                "found_by": c.found_by})
        changed.add(c.digest)
    for digest in sorted(changed):
        floor = loaded[digest]
        assert floor is not None
        write_floor(floor)
        report.written.append(floor.path)
    return report


def candidates_from_results(results: Iterable[dict[str, Any]], missions: MissionSet, floor: Floor | None,
                            command: str) -> list[Candidate]:
    """From harness results (``run_mission``: ``index``, ``spec``, ``headings``, ``collisions``), the best plan
    of each mission that beats ``floor`` (every mission's best when ``floor`` is None), replayed, with 0
    collisions."""
    best: dict[int, tuple[float, dict[str, Any]]] = {}
    for r in results:
        if int(r["collisions"]) or "headings" not in r:
            continue
        k = int(r["index"])
        u = float(r["uncertainty"])
        if k not in best or u < best[k][0]:
            best[k] = (u, r)
    out = []
    for k, (_, r) in sorted(best.items()):
        try:
            u, collisions = replay(missions.settings, missions.starts[k], r["headings"])
        except ValueError:
            continue
        stored = floor.uncertainty(k) if floor is not None else float("nan")
        if collisions or not (math.isnan(stored) or u < stored - IMPROVEMENT):
            continue
        out.append(Candidate(missions.digest, k, _starts([missions.starts[k]])[0], r["headings"], r["spec"],
                             command, u, now()))
    return out
