"""The paper beside ours: ``lakefleet evaluate --paper``'s rows against the missions the same run played, and
``deploy/paper.toml`` loaded through the config loader against the paper's Table 2.

The oracles are the paper's own text (Yanes Luis et al., Table 2 and Table 3, copied here by hand) and the
run's per-step log (``steps.csv``), from which each mission's metrics and their mean and sample std are
recomputed here, independently of ``evaluation.tables.summarise`` and ``evaluation.paper``.
"""

from __future__ import annotations

import csv
import json
import math
import re
import statistics
from pathlib import Path

import numpy as np
import pytest

from common.config import LearnerConfig, TrainConfig, load_config
from deploy.cli import main as cli_main

REPO = Path(__file__).resolve().parents[1]

# Table 3 of the paper (10 scenarios, 4 boats): algorithm -> (AER, U(t=T), Distance, RMSE), each (mean, std)
PAPER_TABLE3 = {
    "RSS": ((41.039, 6.65), (0.23, 0.019), (18.64, 2.63), (0.152, 0.233)),
    "RW": ((70.970, 8.90), (0.13, 0.028), (18.13, 5.09), (0.027, 0.035)),
    "Offline-GA": ((92.112, 4.34), (0.062, 0.005), (19.71, 4.54), (0.0057, 0.005)),
    "RH H=5": ((77.688, 8.50), (0.117, 0.026), (17.46, 4.43), (0.0452, 0.062)),
    "RH H=10": ((80.114, 9.72), (0.109, 0.031), (18.25, 4.45), (0.0285, 0.034)),
    "DRL": ((97.013, 1.45), (0.053, 0.003), (18.94, 4.46), (0.0053, 0.003)),
}
METRIC_TITLES = ("AER", "U(t=T)", "Distance", "RMSE")


# ----------------------------------------------------------------------------------------------------------
# evaluate --paper


@pytest.fixture
def two_missions(tmp_path: Path) -> Path:
    """A scenario file of two 17-step missions of 2 boats on a 10 x 9 lake with an island."""
    grid = np.zeros((10, 9), dtype=np.uint8)
    grid[1:-1, 1:-1] = 1
    grid[4:6, 3:5] = 0  # an island, so that straight lines meet land inside the lake too
    np.save(tmp_path / "lake.npy", grid)
    raw = {"map": str(tmp_path / "lake.npy"), "model": "gp", "n_agents": 2, "env": {"distance_budget": 16.0},
           "scenarios": [{"start": [[2, 2], [7, 6]], "ground_truth_seed": 3},
                         {"start": [[6, 2], [2, 7]], "ground_truth_seed": 11}]}
    path = tmp_path / "two.json"
    path.write_text(json.dumps(raw))
    return path


def _missions_from_steps(path: Path) -> dict[str, list[dict[str, float]]]:
    """Policy -> each mission's AER (the return at its last step), U(t=T) (the last step's), distance (the
    mean over its steps after the reset) and RMSE (the last step's), from the per-step log."""
    steps: dict[tuple[str, int], list[dict[str, str]]] = {}
    with path.open() as f:
        for row in csv.DictReader(f):
            steps.setdefault((row["policy"], int(row["mission"])), []).append(row)
    out: dict[str, list[dict[str, float]]] = {}
    for (policy, _), rows in sorted(steps.items()):
        rows.sort(key=lambda r: int(r["step"]))
        assert [int(r["step"]) for r in rows] == list(range(len(rows)))
        last = rows[-1]
        out.setdefault(policy, []).append({
            "AER": float(last["cumulative_reward"]), "U(t=T)": float(last["uncertainty"]),
            "Distance": statistics.fmean(float(r["distance"]) for r in rows[1:]), "RMSE": float(last["rmse"])})
    return out


def _cell(text: str) -> tuple[float, float, int]:
    """``'12.34 ± 0.56'`` -> (12.34, 0.56, 2 decimals)."""
    match = re.fullmatch(r"(-?\d+\.(\d+)) ± (\d+\.\d+)", text.strip())
    assert match, f"not a 'mean ± std' cell: {text!r}"
    return float(match.group(1)), float(match.group(3)), len(match.group(2))


def _markdown_table(path: Path) -> tuple[list[str], list[list[str]]]:
    lines = [line for line in path.read_text().splitlines() if line.startswith("|")]
    split = [[cell.strip() for cell in line.strip().strip("|").split("|")] for line in lines]
    assert set("".join(split[1])) <= {"-"}, "the second line is the markdown separator"
    return split[0], split[2:]


def test_evaluate_paper_rows_are_the_missions_means_beside_table3(two_missions: Path, tmp_path: Path,
                                                                   capsys) -> None:
    out = tmp_path / "eval"
    code = cli_main(["evaluate", "--policies", "rss,rw,greedy", "--scenarios", str(two_missions), "--out",
                     str(out), "--paper", "--quiet", "--rerun", "off", "--floors", str(tmp_path / "no-floors")])
    assert code == 0
    assert "beside the paper's Table 3" in capsys.readouterr().out  # the printed table too
    header, rows = _markdown_table(out / "paper.md")
    expected_header = ["policy", "paper name"] + [f"{t} {side}" for t in METRIC_TITLES for side in ("ours", "paper")]
    assert header == expected_header  # no floor here: no "gap to floor" column
    missions = _missions_from_steps(out / "steps.csv")
    assert sorted(missions) == ["greedy", "rss", "rw"] and all(len(m) == 2 for m in missions.values())
    # the per-mission results the run wrote agree with its step log (so the oracle is this run's missions)
    played = json.loads((out / "missions.json").read_text())
    for mission in played:
        mine = missions[mission["policy"]][mission["index"]]
        assert mission["aer"] == pytest.approx(mine["AER"], rel=1e-12)
        assert mission["distance"] == pytest.approx(mine["Distance"], rel=1e-12)
    assert [row[0] for row in rows] == ["rss", "rw", "greedy"]  # in the order asked
    names = {"rss": "RSS", "rw": "RW", "greedy": "-"}
    distinct = set()
    for row in rows:
        policy = row[0]
        assert row[1] == names[policy]
        for k, title in enumerate(METRIC_TITLES):
            values = [m[title] for m in missions[policy]]
            mean, std = statistics.fmean(values), statistics.stdev(values)
            ours, ours_std, digits = _cell(row[2 + 2 * k])
            half = 0.51 * 10.0 ** -digits  # the cell is rounded to its printed decimals
            assert abs(ours - mean) <= half, (policy, title, row[2 + 2 * k], mean)
            assert abs(ours_std - std) <= half, (policy, title, row[2 + 2 * k], std)
            distinct.add(row[2 + 2 * k])
            paper = row[3 + 2 * k]
            if names[policy] == "-":
                assert paper == "-"
            else:
                p_mean, p_std, p_digits = _cell(paper)
                want_mean, want_std = PAPER_TABLE3[names[policy]][k]
                assert abs(p_mean - want_mean) <= 0.51 * 10.0 ** -p_digits, (policy, title, paper)
                assert abs(p_std - want_std) <= 0.51 * 10.0 ** -p_digits, (policy, title, paper)
    # positive control: the run's cells differ from one another (a table of one repeated column would not)
    assert len(distinct) >= 6
    # and the missions differ between the policies, so a row given another policy's numbers is seen
    assert len({round(statistics.fmean(m["AER"] for m in missions[p]), 6) for p in missions}) == 3


# ----------------------------------------------------------------------------------------------------------
# deploy/paper.toml against Table 2


def test_paper_toml_loads_and_holds_the_papers_table2() -> None:
    """Every value of Table 2 that is a setting here (the rest: Adam and the map's scale, below), from the
    paper's text: "Learning rate 1e-4, Batch Size 64, Memory replay size 1e6, Update frequency for target 1000
    epochs, Discount factor 0.99, Loss function Mean Squared Error, SGD optimizer Adam, epsilon [1, 0.05]
    (annealed, if applied), epsilon decay interval [0, 33] % of learning progress, Prioritizing exponent 0.4,
    Importance exponent [0.6, 1] (annealed), Number of episodes 50.000; Matern lengthscale 0.75, nu 1.5,
    Fleet size 4, Max. collisions per mission 5"; Fig. 9: noisy dense layers of 256 throughout; Eq. 15: the
    one-step target r + gamma max_a Q_target(s', a) (a plain max, not double DQN)."""
    config = load_config(TrainConfig, REPO / "deploy" / "paper.toml", {})
    learner, replay, env, network = config.learner, config.replay, config.env, config.network
    assert learner.lr == 1e-4
    assert learner.lr_decay == 0  # the one rate of Table 2 throughout: no schedule away from it
    assert learner.batch_size == 64
    assert replay.capacity == 1_000_000
    assert learner.target_update == 1000
    assert learner.gamma == 0.99
    assert learner.loss == "mse"
    assert (learner.epsilon_start, learner.epsilon_end, learner.epsilon_fraction) == (1.0, 0.05, 0.33)
    assert replay.alpha == 0.4
    assert (replay.beta_start, replay.beta_end) == (0.6, 1.0)
    assert config.episodes == 50_000
    assert env.lengthscale == 0.75 and env.nu == 1.5
    assert env.n_agents == 4
    assert env.max_collisions == 5
    assert env.reward == "decoupled"  # section 5.1 keeps the decoupled reward from then on
    assert network.kind == "paper" and network.hidden == 256
    assert network.noisy and network.noise_in == "all"  # Fig. 9: "three dense noisy layers"
    assert network.quantiles == 0  # a dueling Q head (Eq. 19), not a distributional one
    assert learner.n_step == 1 and not learner.double_dqn  # Eq. 15
    assert learner.munchausen == 0 and learner.average_horizon == 0
    assert config.teacher_lakes == 0  # no demonstrations in the paper
    assert not network.mask_unsafe  # collisions learned from their penalty
    # positive control: the file is what set these (the defaults differ), and an override still applies
    assert LearnerConfig().lr != 1e-4 and LearnerConfig().target_update != 1000 and LearnerConfig().gamma != 0.99
    changed = load_config(TrainConfig, REPO / "deploy" / "paper.toml", {"learner.lr": 3e-4})
    assert changed.learner.lr == 3e-4 and changed.learner.target_update == 1000


def test_paper_toml_builds_an_adam_learner_at_the_papers_rate() -> None:
    """Table 2's optimizer: the learner the file configures steps with Adam at lr 1e-4, and keeps it."""
    import torch

    from learner.update import DQNLearner

    config = load_config(TrainConfig, REPO / "deploy" / "paper.toml", {"network.hidden": 16})
    learner = DQNLearner(config.network, config.learner, (4, 12, 10), seed=0)
    assert type(learner.optimizer) is torch.optim.Adam
    rng = np.random.default_rng(0)
    n = 8
    for _ in range(2):
        learner.update(obs=rng.random((n, 4, 12, 10), dtype=np.float32), actions=rng.integers(0, 8, n),
                       rewards=rng.normal(size=n).astype(np.float32),
                       next_obs=rng.random((n, 4, 12, 10), dtype=np.float32),
                       discounts=np.full(n, 0.99, np.float32), weights=np.ones(n, np.float32))
    assert [group["lr"] for group in learner.optimizer.param_groups] == [1e-4]
    assert math.isfinite(float(learner.online.state_dict()[next(iter(learner.online.state_dict()))].sum()))
