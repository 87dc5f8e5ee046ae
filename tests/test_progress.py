"""What a run says about itself: the bottleneck line from the processes' wait shares, and the baselines."""

from __future__ import annotations

import time

import numpy as np

from deploy.progress import WaitHistory, bottleneck_line, progress_line, wait_shares
from evaluation.harness import baseline_levels
from tests.test_fuzz import tiny_lake


def _reports(actor_waits: list[float], learner_wait: float | None) -> dict:
    now = time.time()
    reports = {f"actor-{i}": {"time": now, "values": {"flow_wait_s_per_s": w}} for i, w in enumerate(actor_waits)}
    if learner_wait is not None:
        reports["learner-0"] = {"time": now, "values": {"batch_wait_s_per_s": learner_wait, "updates_per_s": 9.0}}
    return reports


def test_wait_shares_average_the_actors_and_read_the_learner():
    assert wait_shares(_reports([0.5, 0.7], 0.1)) == (0.6, 0.1)
    assert wait_shares(_reports([], 0.2)) == (None, 0.2)
    assert wait_shares(_reports([0.3], None)) == (0.3, None)
    assert wait_shares(_reports([1.4], 1.2)) == (1.0, 1.0)  # a rate over a late report can pass 1: capped


def test_the_bottleneck_line_names_the_side_that_keeps_the_other_waiting():
    assert bottleneck_line(0.61, 0.02, "the last minute").startswith(
        "learner-bound: actors waited 61% of the last minute on the flow signal, the learner 2% for batches")
    assert bottleneck_line(0.05, 0.40, "the last 60 s").startswith("actor-bound: actors waited 5%")
    assert bottleneck_line(0.10, 0.10, "the last report").startswith("balanced: ")
    assert bottleneck_line(None, 0.1, "x") == "bottleneck: not known yet (no actor report)"
    assert bottleneck_line(0.1, None, "x") == "bottleneck: not known yet (no learner report)"


def test_the_wait_history_averages_its_window_only():
    history = WaitHistory(window_s=60.0)
    history.observe(_reports([0.9], 0.0), now=0.0)  # falls out of the window below
    for t in (100.0, 110.0, 120.0):
        history.observe(_reports([0.2], 0.6), now=t)
    assert history.line().startswith("actor-bound: actors waited 20% of the last 20 s")


def test_the_progress_line_shows_the_baselines_of_the_run(tmp_path):
    (tmp_path / "status").mkdir()
    (tmp_path / "baselines.json").write_text('{"missions": 3, "greedy": 0.1845, "rss": 0.3043}')
    assert progress_line(tmp_path).endswith("(greedy 0.1845, rss 0.3043 on 3 missions)")
    (tmp_path / "baselines.json").unlink()
    assert "greedy" not in progress_line(tmp_path)  # not computed (yet): nothing shown


def test_baseline_levels_on_a_small_lake_rank_greedy_below_random_safe_search(tmp_path):
    lake = tiny_lake(tmp_path, (12, 11))
    from common.config import EnvSettings

    settings = EnvSettings(map=str(lake), n_agents=2, distance_budget=20)
    levels = baseline_levels(settings, missions=3)
    assert levels["missions"] == 3
    assert 0 < levels["greedy"] < levels["rss"] <= 1, levels
    assert np.isfinite([levels["greedy"], levels["rss"]]).all()


def _valid_png(path) -> tuple[int, int]:
    from PIL import Image

    with Image.open(path) as image:
        image.verify()  # a truncated or damaged file raises
    with Image.open(path) as image:
        return image.size


def test_the_run_curve_is_drawn_from_a_real_runs_metrics_and_follows_it(tmp_path, capsys):
    """A short real training run's metrics.csv (one process, ``LocalTrainer``, the columns ``up``'s learner
    writes): ``RUN/curve.png`` is a valid picture after each update, which reads only the rows appended since."""
    from common.config import TrainConfig, load_config, parse_overrides
    from deploy.local import LocalTrainer, configure_threads
    from deploy.progress import CURVE_FILE, CurveUpdates, RunCurve
    from learner.metrics import read_series
    from tests.test_fuzz import tiny_settings

    lake = tiny_lake(tmp_path, (9, 8))
    config = load_config(TrainConfig, None, parse_overrides([*tiny_settings(lake), "episodes=6", "teacher_lakes=0",
                                                             "checkpoint_every_episodes=100000"]))
    configure_threads(1)
    run = tmp_path / "run"
    LocalTrainer(config, run, rerun="off").run(max_seconds=120, show_progress=False)
    t, _ = read_series(run / "metrics.csv")
    assert len(t) >= 2
    curve = RunCurve(run)
    assert curve.update() == run / CURVE_FILE
    assert _valid_png(run / CURVE_FILE)[0] > 100 and len(curve.t) == len(t)
    (run / "baselines.json").write_text('{"missions": 3, "greedy": 0.1845, "rss": 0.3043, "floor": 0.15}')
    lines = (run / "metrics.csv").read_text().splitlines()
    with (run / "metrics.csv").open("a") as f:  # the run goes on: two more episodes, the second half written
        f.write(lines[-1] + "\n" + lines[-1][: len(lines[-1]) // 2])
    curve.update()
    assert len(curve.t) == len(t) + 1  # the row being written waits for its end
    assert _valid_png(run / CURVE_FILE)
    assert not list(run.glob(".*partial"))
    # a broken metrics file: one line, and the launcher goes on
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "metrics.csv").write_text("episode,reward\n1,0.5\n")
    updates = CurveUpdates(broken, every_s=0.0)
    updates.final()
    updates.final()
    said = [line for line in capsys.readouterr().out.splitlines() if CURVE_FILE in line]
    assert len(said) == 1 and "no wall_seconds or final_uncertainty column" in said[0], said
    assert not (broken / CURVE_FILE).exists()


def test_the_progress_line_shows_the_floor_and_counts_missions_right(tmp_path):
    (tmp_path / "status").mkdir()
    (tmp_path / "baselines.json").write_text('{"missions": 1, "greedy": 0.1845, "floor": 0.1544}')
    assert progress_line(tmp_path).endswith("(greedy 0.1845, floor 0.1544 on 1 mission)")


def test_the_floor_level_is_the_default_missions_floor_where_the_settings_are_the_defaults():
    from common.config import EnvSettings
    from evaluation.floor import load_floor
    from evaluation.harness import floor_level

    floor = load_floor(None, "gp")
    assert floor is not None  # shipped with the package
    assert floor_level(EnvSettings(model="gp"), missions=3) == floor.mean(range(3))
    assert floor_level(EnvSettings(model="gp", distance_budget=50.0)) is None  # other missions than the floor's
