"""Scenario files: the fixed missions every policy is evaluated on.

A scenario file is JSON::

    {
      "map": "ypacarai_58x38",          # a built-in map name or a path (optional, default ypacarai_58x38)
      "model": "gp",                    # "gp" or "legacy" (optional, default "gp")
      "n_agents": 4,                    # boats per mission (optional, default 4)
      "env": {"lengthscale": 0.75},     # optional overrides of any other EnvSettings field
      "scenarios": [                    # at least one mission
        {"start": [[r, c], [r, c], [r, c], [r, c]],   # one distinct water cell per boat
         "ground_truth_seed": 7,                     # integer >= 0: the water-quality field
         "name": "north"}                            # optional label
      ]
    }

``ScenarioFile`` and ``Scenario`` below are the schema (``SCHEMA`` is the same as a JSON schema, for editors).
``load_scenarios`` refuses a bad file with a ``ValueError`` naming the field, and for a mission its index:
``scenarios[3].start[1]: cell [0, 0] is on land``.

Ten default missions ship with the package (``common/scenarios/default.json``): fixed starts away from the
shore and fixed ground-truth seeds, in the spirit of the paper's ten test scenarios (section 5.3).
``default_scenarios()`` is the generator that wrote that file.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from common.config import EnvSettings, env_settings
from common.lake.maps import load_map

DEFAULT_SCENARIOS = Path(__file__).resolve().parent.parent / "common" / "scenarios" / "default.json"
DEFAULT_SEED = 2022  # the generator seed of the shipped file
TOP_LEVEL_FIELDS = ("map", "model", "n_agents", "env", "scenarios")
SCENARIO_FIELDS = ("start", "ground_truth_seed", "name")

SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "lakefleet scenario file",
    "type": "object",
    "additionalProperties": False,
    "required": ["scenarios"],
    "properties": {
        "map": {"type": "string", "default": "ypacarai_58x38"},
        "model": {"enum": ["gp", "legacy"], "default": "gp"},
        "n_agents": {"type": "integer", "minimum": 1, "default": 4},
        "env": {"type": "object", "description": "overrides of EnvSettings fields (common/config.py)"},
        "scenarios": {
            "type": "array",
            "minItems": 1,
            "items": {
                "type": "object",
                "additionalProperties": False,
                "required": ["start", "ground_truth_seed"],
                "properties": {
                    "start": {"type": "array", "items": {"type": "array", "items": {"type": "integer"},
                                                         "minItems": 2, "maxItems": 2}},
                    "ground_truth_seed": {"type": "integer", "minimum": 0},
                    "name": {"type": "string"},
                },
            },
        },
    },
}


@dataclasses.dataclass(frozen=True)
class Scenario:
    """One mission: where the boats start (``(n_agents, 2)`` cells) and which water-quality field."""

    start: tuple[tuple[int, int], ...]
    ground_truth_seed: int
    name: str = ""

    def reset_options(self) -> dict[str, Any]:
        """The ``LakeEnv.reset`` options of this mission."""
        return {"start": [list(cell) for cell in self.start], "ground_truth_seed": self.ground_truth_seed}

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"start": [list(cell) for cell in self.start],
                               "ground_truth_seed": self.ground_truth_seed}
        if self.name:
            out["name"] = self.name
        return out


@dataclasses.dataclass(frozen=True)
class ScenarioFile:
    """A checked scenario file: the environment every mission runs in, and the missions."""

    map: str
    model: str
    n_agents: int
    env: dict[str, Any]
    scenarios: tuple[Scenario, ...]

    def settings(self, model: str | None = None, track_rmse: bool = True) -> EnvSettings:
        """The environment settings of the missions (``model`` overrides the file's)."""
        values = {**self.env, "map": self.map, "model": model or self.model, "n_agents": self.n_agents,
                  "track_rmse": track_rmse}
        return env_settings(**values)

    def to_dict(self) -> dict[str, Any]:
        return {"map": self.map, "model": self.model, "n_agents": self.n_agents, "env": dict(self.env),
                "scenarios": [s.to_dict() for s in self.scenarios]}


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def parse_scenarios(raw: Any, source: str = "scenario file") -> ScenarioFile:
    """Check a decoded scenario file; raise ``ValueError`` naming the field (and the mission's index)."""
    if not isinstance(raw, dict):
        raise ValueError(f"{source}: expected a JSON object with a 'scenarios' list, "
                         f"got {type(raw).__name__}")
    unknown = sorted(set(raw) - set(TOP_LEVEL_FIELDS))
    if unknown:
        raise ValueError(f"{source}: {unknown[0]}: unknown field (known: {', '.join(TOP_LEVEL_FIELDS)})")
    map_name = raw.get("map", EnvSettings.map)
    model = raw.get("model", EnvSettings.model)
    n_agents = raw.get("n_agents", EnvSettings.n_agents)
    overrides = raw.get("env", {})
    if not isinstance(overrides, dict):
        raise ValueError(f"{source}: env: expected an object of environment settings, got {overrides!r}")
    for key in ("map", "model", "n_agents", "track_rmse"):
        if key in overrides:
            where = "set it at the top level" if key != "track_rmse" else "evaluation always tracks the RMSE"
            raise ValueError(f"{source}: env.{key}: not allowed here ({where})")
    try:
        settings = env_settings(**overrides, map=map_name, model=model, n_agents=n_agents)
    except ValueError as err:
        field = str(err).split(":", 1)[0]
        prefix = "" if field in ("map", "model", "n_agents") else "env."
        raise ValueError(f"{source}: {prefix}{err}") from None
    try:
        nav = load_map(settings.map)
    except ValueError as err:
        raise ValueError(f"{source}: {err}") from None
    missions = raw.get("scenarios")
    if not isinstance(missions, list) or not missions:
        raise ValueError(f"{source}: scenarios: expected a non-empty list of missions, got {missions!r}")
    checked = tuple(_parse_scenario(m, i, nav, settings.n_agents, source) for i, m in enumerate(missions))
    return ScenarioFile(map=settings.map, model=settings.model, n_agents=settings.n_agents,
                        env=dict(overrides), scenarios=checked)


def _parse_scenario(raw: Any, index: int, nav: np.ndarray, n_agents: int, source: str) -> Scenario:
    where = f"{source}: scenarios[{index}]"
    if not isinstance(raw, dict):
        raise ValueError(f"{where}: expected an object with 'start' and 'ground_truth_seed', got {raw!r}")
    unknown = sorted(set(raw) - set(SCENARIO_FIELDS))
    if unknown:
        raise ValueError(f"{where}.{unknown[0]}: unknown field (known: {', '.join(SCENARIO_FIELDS)})")
    for key in ("start", "ground_truth_seed"):
        if key not in raw:
            raise ValueError(f"{where}.{key}: missing")
    seed = raw["ground_truth_seed"]
    if not _is_int(seed) or seed < 0:
        raise ValueError(f"{where}.ground_truth_seed: must be an integer >= 0, got {seed!r}")
    name = raw.get("name", "")
    if not isinstance(name, str):
        raise ValueError(f"{where}.name: must be a string, got {name!r}")
    start = raw["start"]
    if not isinstance(start, list) or len(start) != n_agents:
        raise ValueError(f"{where}.start: expected {n_agents} cells [row, col] (one per boat), got {start!r}")
    height, width = nav.shape
    cells: list[tuple[int, int]] = []
    for b, cell in enumerate(start):
        if not (isinstance(cell, list) and len(cell) == 2 and all(_is_int(x) for x in cell)):
            raise ValueError(f"{where}.start[{b}]: expected [row, col] integers, got {cell!r}")
        r, c = cell
        if not (0 <= r < height and 0 <= c < width):
            raise ValueError(f"{where}.start[{b}]: cell {cell} is off the {height}x{width} map")
        if nav[r, c] == 0:
            raise ValueError(f"{where}.start[{b}]: cell {cell} is on land")
        if (r, c) in cells:
            raise ValueError(f"{where}.start[{b}]: cell {cell} is taken by another boat")
        cells.append((r, c))
    return Scenario(start=tuple(cells), ground_truth_seed=seed, name=name)


def load_scenarios(path: str | Path | None = None) -> ScenarioFile:
    """Read and check a scenario file (default: the ten shipped missions). A name without a file of that name
    is one of the shipped files: ``default``, ``validation`` (20 missions nothing was tuned on)."""
    if path is not None and not Path(path).exists() and (DEFAULT_SCENARIOS.parent / f"{path}.json").is_file():
        path = DEFAULT_SCENARIOS.parent / f"{path}.json"
    path = Path(path) if path is not None else DEFAULT_SCENARIOS
    try:
        raw = json.loads(path.read_text())
    except OSError as err:
        raise ValueError(f"{path}: cannot read the scenario file ({err.strerror})") from None
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from None
    return parse_scenarios(raw, source=str(path))


def default_scenarios(n: int = 10, seed: int = DEFAULT_SEED, map_name: str = EnvSettings.map,
                      n_agents: int = EnvSettings.n_agents) -> dict[str, Any]:
    """Missions with random starts on open water (every neighbour of a start cell is water, boats at least
    3 cells apart) and seeds; the generator of ``common/scenarios/default.json``."""
    nav = load_map(map_name)
    rng = np.random.default_rng(seed)
    height, width = nav.shape
    interior = [(r, c) for r in range(1, height - 1) for c in range(1, width - 1)
                if nav[r - 1 : r + 2, c - 1 : c + 2].all()]
    if len(interior) < n_agents:  # a lake of narrow arms only: any water cell
        interior = [(int(r), int(c)) for r, c in np.argwhere(nav == 1)]
    if len(interior) < n_agents:
        raise ValueError(f"n_agents: {n_agents} boats do not fit the {len(interior)} water cells of {map_name}")
    missions = []
    for k in range(n):
        cells: list[tuple[int, int]] = []
        tries = 0
        while len(cells) < n_agents:
            r, c = interior[int(rng.integers(len(interior)))]
            tries += 1
            apart = 3.0 if tries < 10_000 else 1.0  # a crowded small lake: distinct cells are enough
            if all(np.hypot(r - r2, c - c2) >= apart for r2, c2 in cells):
                cells.append((r, c))
        missions.append({"start": [list(cell) for cell in cells],
                         "ground_truth_seed": int(rng.integers(10_000)), "name": f"scenario-{k}"})
    return {"map": map_name, "model": "gp", "n_agents": n_agents, "env": {}, "scenarios": missions}


def draw_missions(map_name: str, n_agents: int, count: int, seed: int, budget: str | float | None = None,
                  model: str = "gp") -> ScenarioFile:
    """``count`` missions drawn on any map (``default_scenarios``: safe starts on open water, ground-truth
    seeds), checked as a scenario file is. ``budget``: each boat's distance budget in cells (a number), in
    metres (a string ending in ``m``, on a georeferenced map: ``common.lake.geo``), or None for
    ``common.lake.maps.default_budget`` of the map."""
    from common.lake.maps import default_budget

    if not _is_int(n_agents) or n_agents < 1:
        raise ValueError(f"agents: must be an integer >= 1 (got {n_agents!r})")
    if not _is_int(count) or count < 1:
        raise ValueError(f"missions: must be an integer >= 1 (got {count!r})")
    if not _is_int(seed) or seed < 0:
        raise ValueError(f"seed: must be an integer >= 0 (got {seed!r})")
    nav = load_map(map_name)
    cells = budget_cells(budget, map_name) if budget is not None else round(default_budget(nav), 1)
    raw = default_scenarios(count, seed, map_name, n_agents)
    raw.update(model=model, env={"distance_budget": cells})
    return parse_scenarios(raw, source=f"missions drawn on {map_name}")


def budget_cells(budget: str | float, map_name: str) -> float:
    """A budget given in cells (``120``) or metres (``"850m"``, the map's georeference converts) as cells."""
    text = str(budget).strip()
    try:
        if text.endswith("m"):
            from common.lake.geo import load_georeference

            ref = load_georeference(map_name)
            if ref is None:
                raise ValueError(f"budget: {text} is in metres, but {map_name} has no georeference (give cells)")
            value = float(text[:-1]) / ref.cell_size
        else:
            value = float(text)
    except ValueError as err:
        if str(err).startswith("budget:"):
            raise
        raise ValueError(f"budget: expected cells (120) or metres (850m), got {budget!r}") from None
    if not np.isfinite(value) or value <= 0:
        raise ValueError(f"budget: must be > 0 (got {budget!r})")
    return value


def missions_for(map_name: str, n_agents: int, count: int, first: int = 0) -> list[tuple[int, dict[str, Any]]]:
    """``(index, mission)`` of ``count`` missions from index ``first`` on, for a lake and fleet: on the default
    lake and fleet the shipped default missions (what ``lakefleet evaluate`` plays, with its seeds), an index
    past the last one counting from 0 again; on any other, missions made for them by ``default_scenarios``
    (the same generator and seed). ``ValueError`` when more default missions are asked for than are shipped (a
    mission played twice would give the same numbers twice). The one rule of ``demo`` and of ``up``'s
    baselines."""
    shipped = load_scenarios(None)
    if (map_name, n_agents) == (shipped.map, shipped.n_agents):
        missions = [m.to_dict() for m in shipped.scenarios]
        if count > len(missions):
            raise ValueError(f"the default lake and fleet have {len(missions)} missions, got {count}")
        return [(k % len(missions), missions[k % len(missions)]) for k in range(first, first + count)]
    made = default_scenarios(first + count, DEFAULT_SEED, map_name, n_agents)["scenarios"]
    return list(enumerate(made))[first:]


VALIDATION_SEED = 2027  # the generator seed of common/scenarios/validation.json (20 missions)


def write_default_scenarios(path: str | Path = DEFAULT_SCENARIOS, n: int = 10, seed: int = DEFAULT_SEED) -> Path:
    """(Re)write a shipped file from ``default_scenarios(n, seed)``: the defaults, or
    ``write_default_scenarios(<dir>/validation.json, 20, VALIDATION_SEED)``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    raw = default_scenarios(n, seed)
    head = {key: raw[key] for key in ("map", "model", "n_agents", "env")}
    lines = [json.dumps(head)[:-1] + ', "scenarios": [']
    lines += [f"  {json.dumps(m)}," for m in raw["scenarios"]]
    lines[-1] = lines[-1].rstrip(",")
    path.write_text("\n".join(lines) + "\n]}\n")
    return path
