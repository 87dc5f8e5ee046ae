"""The floor (evaluation/floor.py): the best-known plan of every mission, its replay, merge, and the gap tables.

Every expected U here comes from stepping ``LakeEnv`` by hand in the test, never from the code under test.
The legacy model on a 14x12 lake keeps the whole file to seconds.
"""

from __future__ import annotations

import csv
import dataclasses
import json

import numpy as np
import pytest

from common.lake.env import LakeEnv
from deploy.cli import main as cli_main
from evaluation import floor as fl
from evaluation import harness
from evaluation.scenarios import load_scenarios

MISSIONS = [{"start": [[2, 2], [11, 9], [3, 9]], "ground_truth_seed": 3},
            {"start": [[10, 2], [2, 5], [9, 8]], "ground_truth_seed": 11},
            {"start": [[2, 8], [11, 3], [10, 9]], "ground_truth_seed": 5}]


def lake_with_island(height: int = 14, width: int = 12) -> np.ndarray:
    grid = np.zeros((height, width), dtype=np.uint8)
    grid[1:-1, 1:-1] = 1
    grid[5:8, 4:7] = 0
    return grid


@pytest.fixture
def small_file(tmp_path):
    """3 missions of 3 boats, 25 steps, legacy model, on a 14x12 lake with an island."""
    np.save(tmp_path / "island.npy", lake_with_island())
    raw = {"map": str(tmp_path / "island.npy"), "model": "legacy", "n_agents": 3,
           "env": {"distance_budget": 24.0}, "scenarios": MISSIONS}
    path = tmp_path / "small.json"
    path.write_text(json.dumps(raw))
    return path


def hand_play(scenario_file, index, choose):
    """Step a LakeEnv by hand: ``choose(env, t)`` gives the headings; returns (U, collisions, n_agents x T)."""
    env = LakeEnv(settings=scenario_file.settings(track_rmse=False))
    _, info = env.reset(seed=0, options=scenario_file.scenarios[index].reset_options())
    played = []
    while True:
        headings = np.asarray(choose(env, len(played)), dtype=np.int64)
        played.append(headings.tolist())
        _, _, terminated, truncated, info = env.step(headings)
        if terminated or truncated:
            return info["mean_uncertainty"], int(info["collisions"].sum()), np.array(played).T.tolist()


def greedy(env, t):
    return env.greedy_headings()


def random_safe(seed):
    rng = np.random.default_rng(seed)
    return lambda env, t: [int(rng.choice(np.flatnonzero(safe))) for safe in env.safe_headings()]


def candidate(missions, index, headings, found_by="test"):
    return fl.Candidate(missions.digest, index, [list(c) for c in missions.starts[index]], headings, found_by,
                        "pytest")


def read_csv(path):
    with path.open() as f:
        return {row["policy"]: row for row in csv.DictReader(f)}


def test_replay_agrees_with_a_hand_loop_over_the_env(small_file):
    scenario_file = load_scenarios(small_file)
    settings = scenario_file.settings(track_rmse=False)
    u, collisions, plan = hand_play(scenario_file, 0, random_safe(1))
    assert collisions == 0 and len(plan) == 3 and len(plan[0]) == settings.max_steps
    assert fl.replay(settings, MISSIONS[0]["start"], plan) == (u, 0)
    # a plan that drives boat 0 north into the shore: the hand loop counts its collisions, so must the replay
    north = hand_play(scenario_file, 0, lambda env, t: [0, 4, 4] if t < 4 else [2, 6, 6])
    assert north[1] > 0
    assert fl.replay(settings, MISSIONS[0]["start"], north[2]) == (north[0], north[1])
    # the gp model too (another uncertainty arithmetic, same judge)
    gp_file = dataclasses.replace(scenario_file, model="gp")
    u_gp, _, plan_gp = hand_play(gp_file, 1, greedy)
    assert fl.replay(gp_file.settings(track_rmse=False), MISSIONS[1]["start"], plan_gp) == (u_gp, 0)
    with pytest.raises(ValueError, match="steps"):  # a plan that stops before the episode ends is no plan
        fl.replay(settings, MISSIONS[0]["start"], [row[:-1] for row in plan])


def test_merge_keeps_the_better_plan_and_refuses_worse_colliding_and_foreign_ones(small_file, tmp_path):
    scenario_file = load_scenarios(small_file)
    missions = fl.mission_set(small_file)
    floors = tmp_path / "floors"
    u_rss, _, rss_plan = hand_play(scenario_file, 0, random_safe(2))
    u_greedy, _, greedy_plan = hand_play(scenario_file, 0, greedy)
    assert u_greedy < u_rss
    report = fl.merge([candidate(missions, 0, rss_plan, "rss")], floors=floors, create=missions)
    assert [r["new"] for r in report.improved] == [u_rss]
    path = floors / "small-legacy.json"
    assert fl.load_floor(small_file, floors=floors).uncertainty(0) == u_rss

    # colliding: a greedy plan with a collision still leaves less than the rss plan, and is refused
    bumped = [row[:] for row in greedy_plan]
    bumped[0][:3] = [0, 0, 0]  # boat 0 from (2, 2) north: (1, 2), then the shore twice
    u_bumped, bumps, _ = hand_play(scenario_file, 0, lambda env, t: [bumped[b][t] for b in range(3)])
    assert bumps > 0 and u_bumped < u_rss
    before = path.read_bytes()
    report = fl.merge([candidate(missions, 0, bumped)], floors=floors)
    assert not report.improved and "collides" in report.refused[0]["reason"] and path.read_bytes() == before

    # other missions: the same good plan under another mission set's digest (the gp model) is refused
    other = fl.mission_set(small_file, model="gp")
    assert other.digest != missions.digest
    report = fl.merge([dataclasses.replace(candidate(missions, 0, greedy_plan), digest=other.digest)],
                      floors=floors)
    assert not report.improved and "no floor file" in report.refused[0]["reason"] and path.read_bytes() == before
    wrong_start = dataclasses.replace(candidate(missions, 0, greedy_plan), start=MISSIONS[1]["start"])
    report = fl.merge([wrong_start], floors=floors)
    assert "start" in report.refused[0]["reason"] and path.read_bytes() == before

    # positive control of all three: the same plan, collision-free, right digest and start, replaces the stored one
    report = fl.merge([candidate(missions, 0, greedy_plan, "greedy")], floors=floors)
    assert [(r["old"], r["new"]) for r in report.improved] == [(u_rss, u_greedy)] and not report.refused
    stored = json.loads(path.read_text())["plans"][0]
    assert stored["uncertainty"] == u_greedy and stored["headings"] == greedy_plan and stored["found_by"] == "greedy"

    # worse: the rss plan again is not taken (nor the greedy one itself: not strictly lower)
    before = path.read_bytes()
    report = fl.merge([candidate(missions, 0, rss_plan), candidate(missions, 0, greedy_plan)], floors=floors)
    assert not report.improved and len(report.kept) == 2 and path.read_bytes() == before
    assert fl.load_floor(small_file, floors=floors).uncertainty(0) == u_greedy


def test_a_floor_claiming_less_than_its_plan_replays_to_is_refused_naming_the_mission(small_file, tmp_path):
    scenario_file = load_scenarios(small_file)
    missions = fl.mission_set(small_file)
    plans = [hand_play(scenario_file, k, greedy) for k in (0, 1)]
    fl.merge([candidate(missions, k, plan) for k, (_, _, plan) in enumerate(plans)], floors=tmp_path,
             create=missions)
    floor = fl.load_floor(small_file, floors=tmp_path)  # positive control: the file as written loads
    assert [floor.uncertainty(k) for k in (0, 1)] == [u for u, _, _ in plans]
    assert floor.mean([0, 1]) == pytest.approx(np.mean([u for u, _, _ in plans]), abs=1e-15)
    assert np.isnan(floor.uncertainty(2)) and np.isnan(floor.mean())  # mission 2 has no plan
    path = tmp_path / "small-legacy.json"
    raw = json.loads(path.read_text())
    raw["plans"][1]["uncertainty"] -= 0.01
    path.write_text(json.dumps(raw))
    with pytest.raises(ValueError, match=r"small-legacy.json: mission 1: the file claims U"):
        fl.load_floor(small_file, floors=tmp_path)
    # and a plan for other missions is not used at all: another model's floor of the same file is None
    assert fl.load_floor(small_file, model="gp", floors=tmp_path) is None


def evaluate(small_file, out, policies, floors):
    code = cli_main(["evaluate", "--policies", policies, "--scenarios", str(small_file), "--out", str(out),
                     "--limit", "2", "--quiet", "--rerun", "off", "--floors", str(floors)])
    assert code == 0


def test_evaluate_shows_the_gap_to_the_floor_and_writes_the_plans_that_beat_it(small_file, tmp_path, capsys):
    scenario_file = load_scenarios(small_file)
    missions = fl.mission_set(small_file)
    good, bad = tmp_path / "good", tmp_path / "bad"
    greedy_plans = [hand_play(scenario_file, k, greedy) for k in (0, 1)]
    rss_plans = [hand_play(scenario_file, k, random_safe(10 + k)) for k in (0, 1)]
    fl.merge([candidate(missions, k, p) for k, (_, _, p) in enumerate(greedy_plans)], floors=good, create=missions)
    fl.merge([candidate(missions, k, p) for k, (_, _, p) in enumerate(rss_plans)], floors=bad, create=missions)

    evaluate(small_file, tmp_path / "run-good", "greedy,rss", good)
    summary = read_csv(tmp_path / "run-good" / "summary.csv")
    floor_mean = np.mean([u for u, _, _ in greedy_plans])
    assert float(summary["greedy"]["floor_uncertainty_mean"]) == pytest.approx(floor_mean, abs=1e-15)
    assert abs(float(summary["greedy"]["gap_pct"])) < 1e-9
    rss_mean = float(summary["rss"]["uncertainty_mean"])
    assert float(summary["rss"]["gap_pct"]) == pytest.approx(100 * (rss_mean / floor_mean - 1), rel=1e-12)
    assert float(summary["rss"]["gap_pct"]) > 0
    markdown = (tmp_path / "run-good" / "summary.md").read_text()
    assert "gap to floor" in markdown and markdown.splitlines()[2].startswith("| floor |")
    assert not (tmp_path / "run-good" / "better-plans.json").exists()  # nobody beat the greedy floor

    capsys.readouterr()
    evaluate(small_file, tmp_path / "run-bad", "greedy,rss", bad)
    assert "lakefleet floor merge" in capsys.readouterr().out
    better = json.loads((tmp_path / "run-bad" / "better-plans.json").read_text())
    assert [(c["index"], c["found_by"]) for c in better["candidates"]] == [(0, "greedy"), (1, "greedy")]
    assert float(read_csv(tmp_path / "run-bad" / "summary.csv")["greedy"]["gap_pct"]) < 0
    # merged, they make the bad floor the greedy one
    assert cli_main(["floor", "merge", str(tmp_path / "run-bad" / "better-plans.json"), "--floors", str(bad)]) == 0
    floor = fl.load_floor(small_file, floors=bad)
    assert [floor.uncertainty(k) for k in (0, 1)] == [u for u, _, _ in greedy_plans]
    assert floor.plans[0].command.startswith("lakefleet evaluate --policies greedy,rss")
    # a table without a floor: no gap column, empty gap cells
    evaluate(small_file, tmp_path / "run-none", "rss", tmp_path / "empty")
    assert read_csv(tmp_path / "run-none" / "summary.csv")["rss"]["gap_pct"] == "nan"
    assert "gap to floor" not in (tmp_path / "run-none" / "summary.md").read_text()


def test_floor_improve_creates_then_never_worsens_a_floor(small_file, tmp_path, capsys):
    scenario_file = load_scenarios(small_file)
    floors = tmp_path / "floors"
    base = ["--scenarios", str(small_file), "--floors", str(floors)]
    assert cli_main(["floor", "show", *base]) == 0
    assert "no floor for small" in capsys.readouterr().out
    assert cli_main(["floor", "improve", "--policy", "greedy", "--limit", "2", "--quiet", *base]) == 0
    path = floors / "small-legacy.json"
    raw = json.loads(path.read_text())
    expected = [hand_play(scenario_file, k, greedy) for k in (0, 1)]
    assert [p["index"] for p in raw["plans"]] == [0, 1]
    assert [p["uncertainty"] for p in raw["plans"]] == [u for u, _, _ in expected]
    assert [p["headings"] for p in raw["plans"]] == [plan for _, _, plan in expected]
    assert raw["plans"][0]["command"].startswith("lakefleet floor improve --policy greedy --limit 2")
    before = path.read_bytes()
    for policy in ("greedy", "rss"):  # the same plans again, then worse ones: the file does not change
        assert cli_main(["floor", "improve", "--policy", policy, "--limit", "2", "--quiet", *base]) == 0
        assert path.read_bytes() == before
    assert "0 improved" in capsys.readouterr().out
    assert cli_main(["floor", "show", *base]) == 0
    shown = capsys.readouterr().out
    assert "greedy" in shown and f"{np.mean([u for u, _, _ in expected]):.6f}" in shown

    # bad input: exit 2, one line naming it, nothing written (positive control: the valid calls above)
    for argv, message in ((["improve", "--policy", "nosuch", *base], "nosuch"),
                          (["merge", str(tmp_path / "missing.json"), "--floors", str(floors)], "missing.json"),
                          (["merge", str(small_file), "--floors", str(floors)], "not a lakefleet better plans")):
        assert cli_main(["floor", *argv]) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1
        assert path.read_bytes() == before and sorted(p.name for p in floors.iterdir()) == ["small-legacy.json"]


def test_mission_cost_starts_the_long_planners_first():
    assert harness.mission_cost("sa120") == 120.0 and harness.mission_cost("sa") == 10.0  # sa is sa10
    assert harness.mission_cost("lawnmower") < harness.mission_cost("rss") < harness.mission_cost("ga")


def test_bench_learning_and_the_paper_table_show_the_floor(small_file, tmp_path, monkeypatch):
    from bench import learning
    from evaluation.paper import comparison_rows

    scenario_file = load_scenarios(small_file)
    missions = fl.mission_set(small_file)
    plans = [hand_play(scenario_file, k, greedy) for k in range(3)]
    fl.merge([candidate(missions, k, p) for k, (_, _, p) in enumerate(plans)], floors=tmp_path / "f",
             create=missions)
    level = np.mean([u for u, _, _ in plans])
    assert np.isnan(learning.floor_level(scenario_file))  # positive control below: the same call finds it
    monkeypatch.setenv(fl.FLOORS_ENV, str(tmp_path / "f"))
    assert learning.floor_level(scenario_file) == pytest.approx(level, abs=1e-15)
    rows = [{"minute": 5.0, "uncertainty_mean": 1.5 * level, "uncertainty_std": 0.0, "rmse_mean": 0.1,
             "aer_mean": 1.0, "collisions_mean": 0.0}]
    baselines = {"greedy": {"uncertainty_mean": level}}
    learning.write_csv(tmp_path / "curve.csv", rows, baselines, floor=level)
    with (tmp_path / "curve.csv").open() as f:
        written = list(csv.DictReader(f))
    assert [r["policy"] for r in written] == ["drl", "greedy", "floor"]
    assert float(written[0]["gap_pct"]) == pytest.approx(50.0) and float(written[1]["gap_pct"]) == pytest.approx(0)
    learning.write_curve(tmp_path / "curve.png", rows, baselines, "drl", "t", floor=level)
    assert (tmp_path / "curve.png").read_bytes()[:4] == b"\x89PNG"
    summary = {"policy": "rss", **{f"{m}_{s}": 0.1 for m in ("aer", "uncertainty", "distance", "rmse")
                                   for s in ("mean", "std")}}
    header, cells = comparison_rows([{**summary, "gap_pct": 12.5}])
    assert header[-1] == "gap to floor" and cells[0][-1] == "+12.50 %"
    assert "gap to floor" not in comparison_rows([summary])[0]
