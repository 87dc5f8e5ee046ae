"""Rerun logging (``common.view``), headless: what a file holds when read back with Rerun's own reader, the
episode sampling of an actor's lakes, the file layout of a run, the ``--rerun`` modes and ``off``."""

from __future__ import annotations

import argparse
import warnings
from collections import defaultdict
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from common import view as viz
from common.lake.env import LakeBatch, LakeEnv
from deploy import viewer


def read_recording(path: Path) -> dict[str, dict]:
    """Per entity: temporal ``rows``, ``timelines``, whether it has ``static`` data, and the values of the
    ``step`` / ``episode`` / ``update`` timelines in row order."""
    from rerun.chunk import RrdReader

    out: dict[str, dict] = defaultdict(lambda: {"rows": 0, "timelines": set(), "static": False, "step": [],
                                                "episode": [], "update": []})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a file without a footer is read by a whole-file scan
        chunks = list(RrdReader(path).stream())
    for chunk in chunks:
        entry = out[chunk.entity_path.lstrip("/")]
        if chunk.is_static:
            entry["static"] = True
            continue
        entry["rows"] += chunk.num_rows
        entry["timelines"] |= set(chunk.timeline_names)
        batch = chunk.to_record_batch()
        for name in ("step", "episode", "update"):
            if name in batch.schema.names:
                entry[name] += batch.column(name).cast(pa.int64()).to_pylist()
    for entry in out.values():
        order = np.argsort(entry["step"], kind="stable") if entry["step"] else None
        if order is not None:
            entry["episode"] = [entry["episode"][k] for k in order] if entry["episode"] else []
            entry["step"] = sorted(entry["step"])
    return dict(out)


def last_row(path: Path, entity: str, column: str):
    """The value of ``column`` in the row of ``entity`` with the largest ``step``."""
    from rerun.chunk import RrdReader

    best = (-1, None)
    for chunk in RrdReader(path).stream():
        if chunk.entity_path.lstrip("/") == entity and not chunk.is_static:
            batch = chunk.to_record_batch()
            steps = batch.column("step").to_pylist()
            k = int(np.argmax(steps))
            if steps[k] > best[0]:
                best = (steps[k], batch.column(column).to_pylist()[k])
    return best[1]


def safe_actions(env: LakeEnv, rng: np.random.Generator) -> np.ndarray:
    return np.array([rng.choice(np.flatnonzero(s)) if s.any() else 0 for s in env.safe_headings()])


def test_a_saved_episode_and_learner_updates_read_back_with_their_paths_timelines_and_frames(tmp_path):
    run = tmp_path / "run-a"
    recorder = viz.open_recording("save", run, "actor", 0)
    env = LakeEnv()
    env.reset(seed=3)
    episode = viz.EpisodeLogger(recorder, "actors/0/episode", flush_every=4)  # several flushes in 10 steps
    episode.begin(env.geometry.nav, env.ground_truth, episode_index=0)
    episode.step(0, env.uncertainty, env.positions)
    positions = [env.positions]
    rng = np.random.default_rng(0)
    for t in range(1, 11):
        _, _, _, _, info = env.step(safe_actions(env, rng))
        episode.step(t, env.uncertainty, env.positions, info["rewards"])
        positions.append(env.positions)
    episode.end({"return": 1.5, "collisions": 0})
    training = viz.TrainingLogger(recorder)
    for update in range(1, 6):
        training.log(update, 0.5 * update, {"loss": 1.0 / update, "mean_q": 0.1, "replay_fill/0": 0.2,
                                            "mean_abs_td": float("nan")})
    training.episode(5, {"reward": 2.0, "final_uncertainty": 0.3, "collisions": 1, "length": 101}, wall_s=2.5)
    recorder.close()

    assert recorder.path == run / "rerun" / "actor-0.rrd"
    entities = read_recording(recorder.path)
    prefix = "actors/0/episode"
    for name in ("nav", "ground_truth", "uncertainty", "boats", "paths", "mean_uncertainty", "reward/0",
                 "reward/3", "summary"):
        assert f"{prefix}/{name}" in entities, name
    assert entities[f"{prefix}/nav"]["static"] and entities[f"{prefix}/nav"]["rows"] == 0
    for name in ("uncertainty", "boats", "paths", "mean_uncertainty"):
        assert entities[f"{prefix}/{name}"]["rows"] == 11  # step 0 (after reset) and 10 steps
        assert entities[f"{prefix}/{name}"]["step"] == list(range(11))
        assert {"step", "episode", "log_time"} <= entities[f"{prefix}/{name}"]["timelines"]
    assert entities[f"{prefix}/reward/0"]["step"] == list(range(1, 11))  # no reward at step 0
    assert entities[f"{prefix}/ground_truth"]["rows"] == 1
    assert entities["learner/loss"]["update"] == [1, 2, 3, 4, 5]
    assert {"update", "elapsed", "log_time"} <= entities["learner/loss"]["timelines"]
    assert entities["learner/replay_fill/0"]["rows"] == 5
    assert "learner/mean_abs_td" not in entities  # NaN values are skipped
    for name in ("reward", "final_uncertainty", "collisions", "length"):
        assert entities[f"training/episodes/{name}"]["update"] == [5]
    assert "step" not in entities["learner/loss"]["timelines"]  # an episode's timelines never leak
    paths = np.array(last_row(recorder.path, f"{prefix}/paths", "LineStrips2D:strips"))  # (A, 11, 2)
    assert np.allclose(paths, viz.image_points(np.array(positions)).transpose(1, 0, 2))  # each boat's whole path
    boats = np.array(last_row(recorder.path, f"{prefix}/boats", "Points2D:positions"))
    assert np.allclose(boats, viz.image_points(positions[-1]))


def test_the_recording_is_the_run_s_and_the_uncertainty_frames_are_the_map(tmp_path):
    from rerun.chunk import RrdReader

    recorder = viz.open_recording("save", tmp_path / "run-b", "actor", 0)
    nav = np.ones((3, 4), dtype=np.uint8)
    nav[0, 0] = 0
    logger = viz.EpisodeLogger(recorder, "actors/0/episode")
    logger.begin(nav)
    uncertainty = np.linspace(0, 1, 12).reshape(3, 4) * nav
    logger.step(0, uncertainty, np.array([[1.7, 2.2]]))
    logger.end()
    recorder.close()
    (store,) = RrdReader(recorder.path).recordings()
    assert (store.application_id, store.recording_id) == ("lakefleet", "run-b")
    images, points = None, None
    for chunk in RrdReader(recorder.path).stream():
        batch = chunk.to_record_batch()
        if chunk.entity_path == "/actors/0/episode/uncertainty" and not chunk.is_static:
            images = np.array(batch.column("Image:buffer").to_pylist()[0], dtype=np.uint8)
        if chunk.entity_path == "/actors/0/episode/boats" and not chunk.is_static:
            points = np.array(batch.column("Points2D:positions").to_pylist()[0])
    assert np.array_equal(images.reshape(3, 4, 3), viz.uncertainty_rgb(uncertainty, nav.astype(bool)))
    assert np.array_equal(images.reshape(3, 4, 3)[0, 0], viz.LAND_UNDER_MAP_RGB)
    assert np.allclose(points, [[2.5, 1.5]])  # (row 1.7, col 2.2): cell (1, 2) -> x = col + 0.5, y = row + 0.5


def test_an_actor_logs_lake_0_one_episode_in_every_e_back_to_back_on_the_step_timeline(tmp_path):
    recorder = viz.open_recording("save", tmp_path / "run-c", "actor", 2)
    lakes = viz.record_episodes(LakeBatch(2, distance_budget=4.0), recorder, actor=2, every=2)
    assert isinstance(lakes, viz.RecordedLakes)
    lakes.reset(seed=0)
    assert lakes.n_lakes == 2 and lakes.geometry.n_water > 0  # the batch's own attributes pass through
    rng = np.random.default_rng(1)
    lengths, steps_in_current = [], 0
    for _ in range(40):
        _, _, terminated, truncated, info = lakes.step(rng.integers(0, 8, size=(2, lakes.n_agents)))
        steps_in_current += 1
        if terminated[0] or truncated[0]:
            lengths.append(int(info["final_info"]["episode_length"][0]))
            steps_in_current = 0
    recorder.close()
    assert len(lengths) >= 4
    sampled = [k for k in range(len(lengths) + 1) if k % 2 == 0]
    frames = sum(lengths[k] + 1 if k < len(lengths) else steps_in_current + 1 for k in sampled)
    entities = read_recording(recorder.path)
    unc = entities["actors/2/episode/uncertainty"]
    assert unc["rows"] == frames
    assert unc["step"] == list(range(frames))  # sampled episodes follow each other without gaps
    assert set(unc["episode"]) == set(sampled)
    assert entities["actors/2/episode/summary"]["rows"] == len([k for k in sampled if k < len(lengths)])


def test_every_process_writes_its_own_file_of_the_one_recording_and_a_restart_keeps_the_old_one(tmp_path):
    from rerun.chunk import RrdReader

    run = tmp_path / "up-1"
    recorders = [viz.open_recording("save", run, role, 0) for role in ("learner", "actor", "actor")]
    for recorder in recorders:
        recorder.log("x", __import__("rerun").Scalars(1.0), update=1)
        recorder.close()
    assert [r.path.name for r in recorders] == ["learner-0.rrd", "actor-0.rrd", "actor-0.1.rrd"]
    ids = {(s.application_id, s.recording_id) for r in recorders for s in RrdReader(r.path).recordings()}
    assert ids == {("lakefleet", "up-1")}
    assert viewer.recording_files(run) == sorted(r.path for r in recorders)


def test_off_logs_nothing_and_creates_no_file(tmp_path):
    recorder = viz.open_recording("off", tmp_path / "run", "actor", 0)
    assert not recorder
    lakes = LakeBatch(1)
    assert viz.record_episodes(lakes, recorder) is lakes
    logger = viz.EpisodeLogger(recorder)
    logger.begin(np.ones((2, 2)))
    logger.step(0, np.ones((2, 2)), np.zeros((1, 2)), np.zeros(1))
    logger.end({"return": 1.0})
    viz.TrainingLogger(recorder).log(1, 0.0, {"loss": 1.0})
    viz.log_summary_text(recorder, "# table")
    recorder.close()
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("mode", ["bogus", "connect=http://127.0.0.1:9876", "save=1", "serve=port", "serve=0",
                                  "connect"])
def test_a_bad_mode_is_a_value_error_naming_the_option(mode, tmp_path):
    with pytest.raises(ValueError, match="--rerun"):
        viz.open_recording(mode, tmp_path, "actor", 0)
    with pytest.raises(argparse.ArgumentTypeError):
        viz.mode_argument(mode)
    assert list(tmp_path.iterdir()) == []


def test_spawn_without_a_display_is_refused_before_anything_starts(tmp_path, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(viz.sys, "platform", "linux")
    for call in (lambda: viz.open_recording("spawn", tmp_path, "actor", 0), lambda: viewer.plan_stack("spawn")):
        with pytest.raises(ValueError, match="--rerun: spawn needs a display"):
            call()
    assert list(tmp_path.iterdir()) == []


def test_modes_parse_and_the_stack_gets_one_server_that_every_process_joins(monkeypatch):
    monkeypatch.setenv("DISPLAY", ":0")
    assert str(viz.parse_mode("SAVE")) == "save"
    assert viz.parse_mode("connect=rerun+http://10.0.0.2:9000/proxy").url == "rerun+http://10.0.0.2:9000/proxy"
    plan = viewer.plan_stack("serve=9911", python="/py")
    assert plan.child_mode == "connect=rerun+http://127.0.0.1:9911/proxy"
    assert plan.server_command.endswith(" --serve-grpc --bind 127.0.0.1 --port 9911 --server-memory-limit 1GiB")
    assert plan.server_command.split()[0] in (viewer.server_executable("/py"), "/py")
    spawn = viewer.plan_stack("spawn=9912")
    assert (spawn.child_mode, spawn.server_command, spawn.spawn_port) == (plan.child_mode.replace("9911", "9912"),
                                                                         None, 9912)
    assert viewer.plan_stack("save") == viewer.StackPlan("save")
    assert viewer.plan_stack("off").describe() == "rerun: off"


def test_an_evaluation_mission_and_the_summary_table_are_logged_under_evaluation(tmp_path):
    from rerun.chunk import RrdReader

    env = LakeEnv()
    env.reset(seed=1)
    maps, positions, rewards = [env.uncertainty], [env.positions], []
    rng = np.random.default_rng(2)
    for _ in range(5):
        _, _, _, _, info = env.step(safe_actions(env, rng))
        maps.append(env.uncertainty)
        positions.append(env.positions)
        rewards.append(info["rewards"])
    recorder = viz.open_recording("save", tmp_path / "eval", "evaluate", 0)
    viz.log_mission(recorder, "rh5", 3, env.geometry.nav, np.array(maps), np.array(positions),
                    np.array(rewards), env.ground_truth, {"aer": 1.0})
    viz.log_summary_text(recorder, "| policy | AER |\n|---|---|\n| rh5 | 1.0 |")
    recorder.send_layout(viz.layout(missions=[("rh5", 3)], training=False))
    recorder.close()
    entities = read_recording(recorder.path)
    prefix = "evaluation/rh5/3"
    assert entities[f"{prefix}/uncertainty"]["step"] == list(range(6))
    assert set(entities[f"{prefix}/uncertainty"]["episode"]) == {3}
    assert entities[f"{prefix}/reward/0"]["rows"] == 5
    assert entities[f"{prefix}/summary"]["rows"] == 1
    assert entities["evaluation/summary"]["static"]
    assert len(RrdReader(recorder.path).blueprints()) == 1


def test_view_opens_every_file_of_the_run_and_refuses_a_run_without_one(tmp_path, capsys):
    run = tmp_path / "run"
    with pytest.raises(ValueError, match="no Rerun recording"):
        viewer.view_command(run)
    for role in ("learner", "actor"):
        viz.open_recording("save", run, role, 0).close()
    command = viewer.view_command(run)
    assert command[-2:] == [str(run / "rerun" / "actor-0.rrd"), str(run / "rerun" / "learner-0.rrd")]
    assert viewer.view(run, dry_run=True) == 0
    assert "2 file(s) of recording 'run'" in capsys.readouterr().out
    assert "--serve-web" in viewer.view_command(run, web=True)


def test_path_rows_pad_each_row_with_its_last_point_and_thin_long_paths():
    path = np.arange(2 * 5 * 2, dtype=float).reshape(5, 2, 2)  # 5 steps, 2 boats
    rows = viz.path_rows(path, [2, 4])  # (rows * boats, 4, 2)
    assert rows.shape == (4, 4, 2)
    assert np.array_equal(rows[0], [path[0, 0], path[1, 0], path[1, 0], path[1, 0]])  # row 0, boat 0: padded
    assert np.array_equal(rows[3], path[:4, 1])  # row 1, boat 1
    long = viz.path_rows(np.zeros((1000, 1, 2)), [1000], limit=100)
    assert long.shape == (1, 100, 2)


def _names(container) -> list:
    """Every view's name under a blueprint container, depth first."""
    out = []
    for item in container.contents:
        out += _names(item) if hasattr(item, "kind") else [item.name]  # a container has a kind, a view not
    return out


def test_the_layout_leads_with_the_users_curves_and_shows_no_empty_panel():
    local = viz.layout(actors=[0], training=True, distributed=False)
    tabs = {tab.name: tab for tab in local.root_container.contents}
    assert list(tabs) == ["training", "diagnostics", "actor 0"]
    assert _names(tabs["training"]) == ["final uncertainty per episode", "episode reward", "collisions per episode",
                                        "loss"]
    assert _names(tabs["diagnostics"]) == ["mean Q", "mean |TD|"]  # a local run logs no stack rates
    stack = viz.layout(actors=[0, 1], training=True)
    tabs = {tab.name: tab for tab in stack.root_container.contents}
    assert "replay fill per shard" in _names(tabs["diagnostics"]) and "actor 1" in tabs
    # the colour bars and the boats' legend are drawn beside each map, in its own view, not in panels of their own
    assert _names(tabs["actor 0"]) == ["actor 0: uncertainty and paths", "actor 0: water-quality field and paths",
                                       "recorded episodes"]
    views = {view.name: view for view in tabs["actor 0"].contents}
    uncertainty = str(views["actor 0: uncertainty and paths"].contents)
    field = str(views["actor 0: water-quality field and paths"].contents)
    for contents, bar in ((uncertainty, "uncertainty"), (field, "ground_truth")):
        for entity in ("boats", "boat_outlines", "paths", "starts", "legend/boats/**", f"legend/{bar}/**"):
            assert f"$origin/{entity}" in contents, (bar, entity)
    assert "legend/ground_truth" not in uncertainty and "legend/uncertainty" not in field
    assert all(name for tab in tabs.values() for name in _names(tab))  # every panel says what it shows


def test_the_evaluation_layout_puts_every_policy_of_a_scenario_side_by_side():
    missions = [(policy, k) for policy in ("greedy", "drl", "rh5") for k in (0, 4)]
    tabs = {tab.name: tab for tab in viz.layout(missions=missions, training=False).root_container.contents}
    assert list(tabs) == ["scenario 0", "scenario 4"]
    assert _names(tabs["scenario 0"])[:3] == ["greedy", "drl", "rh5"]
    assert "evaluation summary" in _names(tabs["scenario 0"])  # the table beside the first scenario
    assert _names(tabs["scenario 4"]) == ["greedy", "drl", "rh5"]  # no panel of colour bars beside the maps


def test_recorded_frames_carry_the_update_of_the_weights_they_were_played_with(tmp_path):
    from common.lake.env import LakeBatch

    recorder = viz.open_recording("save", tmp_path / "run", "actor", 0)
    lakes = viz.record_episodes(LakeBatch(1, distance_budget=4), recorder, actor=0, every=1)
    lakes.reset(seed=0)
    lakes.set_update(120)
    rng = np.random.default_rng(0)
    for _ in range(3):
        lakes.step(rng.integers(0, 8, (1, lakes.n_agents)))
    lakes.flush()
    recorder.close()
    entities = read_recording(recorder.path)
    frames = entities["actors/0/episode/uncertainty"]
    assert frames["rows"] == 4 and frames["update"] == [120] * 4  # step 0 and three steps, sent at the flush


def static_columns(path: Path) -> dict[str, dict]:
    """Per entity, its static data: component column -> the first row's value."""
    from rerun.chunk import RrdReader

    out: dict[str, dict] = defaultdict(dict)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for chunk in RrdReader(path).stream():
            if chunk.is_static:
                batch = chunk.to_record_batch()
                for name in batch.schema.names:
                    if ":" in name:
                        out[chunk.entity_path.lstrip("/")][name] = batch.column(name).to_pylist()[0]
    return dict(out)


def temporal_rows(path: Path, entity: str, column: str) -> list[tuple[int, object]]:
    """``(step, value of column)`` of every temporal row of ``entity``, by step."""
    from rerun.chunk import RrdReader

    rows = []
    for chunk in RrdReader(path).stream():
        if chunk.entity_path.lstrip("/") == entity and not chunk.is_static:
            batch = chunk.to_record_batch()
            rows += zip(batch.column("step").to_pylist(), batch.column(column).to_pylist(), strict=True)
    return sorted(rows, key=lambda row: row[0])


def rgba(colours) -> list[int]:
    """Rerun's packed ``0xRRGGBBAA`` of RGB(A) colours."""
    colours = np.asarray(colours, dtype=np.int64)
    alpha = colours[:, 3] if colours.shape[1] == 4 else 255
    return list((colours[:, 0] << 24) | (colours[:, 1] << 16) | (colours[:, 2] << 8) | alpha)


def legend_problems(path: Path, prefix: str, n_boats: int) -> list[str]:
    """What a viewer of ``prefix``'s maps would miss: each boat's name and colour (the annotation context, the
    boats' class ids, the legend beside the map), a start square per boat at every episode's step 0, and
    the colour bars' tick labels."""
    static, problems = static_columns(path), []
    names, colours = [f"boat {k}" for k in range(n_boats)], rgba(viz.boat_colours(n_boats))
    context = (static.get(prefix, {}).get("AnnotationContext:context") or [[]])[0]  # one context: a class map
    classes = {c["class_id"]: c["class_description"]["info"] for c in context}
    if [(classes.get(k) or {}).get("label") for k in range(n_boats)] != names:
        problems.append("annotation context: no name per boat")
    elif [classes[k]["color"] for k in range(n_boats)] != colours:
        problems.append("annotation context: the names are not in the boats' colours")
    boats = static.get(f"{prefix}/boats", {})
    if boats.get("Points2D:class_ids") != list(range(n_boats)) or boats.get("Points2D:colors") != colours:
        problems.append("boats: no class id and colour per boat")
    legend = static.get(f"{prefix}/legend/boats", {})
    if legend.get("Points2D:labels") != names or legend.get("Points2D:colors") != colours \
            or legend.get("Points2D:show_labels") != [True]:
        problems.append("legend: no colour with its name shown per boat")
    if static.get(f"{prefix}/legend/boats/start", {}).get("Boxes2D:labels") != ["start cell"]:
        problems.append("legend: the start square is not explained")
    for bar in ("uncertainty", "ground_truth"):
        ticks = static.get(f"{prefix}/legend/{bar}/ticks", {}).get("Points2D:labels") or []
        if len(ticks) != 3 or f"{prefix}/legend/{bar}/bar" not in static:
            problems.append(f"legend: no {bar} colour bar with ticks")
    if static.get(f"{prefix}/starts", {}).get("Boxes2D:colors") != colours:
        problems.append("starts: not one square in each boat's colour")
    starts = dict(temporal_rows(path, f"{prefix}/starts", "Boxes2D:centers"))
    first_steps = {}  # each episode's step 0 (the `step` timeline's value) -> the boats there
    episodes = dict(zip(read_recording(path).get(f"{prefix}/boats", {}).get("step", []),
                        read_recording(path).get(f"{prefix}/boats", {}).get("episode", []), strict=True))
    boats_at = dict(temporal_rows(path, f"{prefix}/boats", "Points2D:positions"))
    for step in sorted(boats_at):
        if episodes[step] not in first_steps.values():
            first_steps[step] = episodes[step]
    for step in first_steps:
        if step not in starts:
            problems.append(f"starts: none at step {step}, an episode's first")
        elif not np.allclose(starts[step], boats_at[step]) or len(starts[step]) != n_boats:
            problems.append(f"starts: at step {step}, not every boat's start cell")
    if set(starts) - set(first_steps):
        problems.append("starts: logged at a step that starts no episode")
    return problems


def test_every_boat_is_named_in_its_colour_and_gets_a_start_square_every_episode(tmp_path):
    recorder = viz.open_recording("save", tmp_path / "run", "actor", 0)
    lakes = viz.record_episodes(LakeBatch(1, distance_budget=3.0), recorder, actor=0, every=1)
    lakes.reset(seed=4)
    rng = np.random.default_rng(3)
    finished = 0
    while finished < 2:  # two whole episodes and the start of a third
        _, _, terminated, truncated, _ = lakes.step(rng.integers(0, 8, (1, lakes.n_agents)))
        finished += bool(terminated[0] or truncated[0])
    recorder.close()
    assert legend_problems(recorder.path, "actors/0/episode", lakes.n_agents) == []
    starts = temporal_rows(recorder.path, "actors/0/episode/starts", "Boxes2D:centers")
    assert len(starts) == 3  # one row per episode, not per step

    # positive control: boats logged as before (colours only) fail every check but the start squares' count
    control = viz.open_recording("save", tmp_path / "control", "actor", 0)
    import rerun as rr

    control.log("actors/0/episode/boats", rr.Points2D([[1.5, 1.5], [2.5, 2.5]], colors=viz.boat_colours(2)),
                step=0, episode=0)
    control.close()
    problems = legend_problems(control.path, "actors/0/episode", 2)
    for expected in ("annotation context", "boats:", "legend: no colour", "legend: the start", "uncertainty colour",
                     "ground_truth colour", "starts: not one", "starts: none at step 0"):
        assert any(p.startswith(expected) or expected in p for p in problems), expected


def test_an_evaluation_mission_has_the_legend_and_its_boats_start_squares(tmp_path):
    env = LakeEnv()
    env.reset(seed=2)
    maps, positions = [env.uncertainty], [env.positions]
    rng = np.random.default_rng(5)
    for _ in range(4):
        env.step(safe_actions(env, rng))
        maps.append(env.uncertainty)
        positions.append(env.positions)
    recorder = viz.open_recording("save", tmp_path / "eval", "evaluate", 0)
    viz.log_mission(recorder, "greedy", 1, env.geometry.nav, np.array(maps), np.array(positions))
    recorder.close()
    assert legend_problems(recorder.path, "evaluation/greedy/1", len(positions[0])) == []
    (start,) = temporal_rows(recorder.path, "evaluation/greedy/1/starts", "Boxes2D:centers")
    assert start[0] == 0 and np.allclose(start[1], viz.image_points(positions[0]))


def contrast(colour, background) -> float:
    """WCAG contrast ratio of two sRGB colours (1 to 21)."""
    def luminance(c):
        c = np.asarray(c, dtype=np.float64)[:3] / 255
        return float(np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4) @ [0.2126, 0.7152, 0.0722])

    high, low = sorted((luminance(colour), luminance(background)), reverse=True)
    return (high + 0.05) / (low + 0.05)


def test_no_boat_is_dark_on_the_sampled_map_and_a_boat_covers_its_trail():
    sampled = viz.colour_lut("viridis")[0]  # a boat's own cell: just sampled, the map's darkest colour
    assert min(contrast(c, sampled) for c in viz.BOAT_COLOURS) >= 4.5
    tab10_blue = (31, 119, 180)  # positive control: the old first boat, which vanished there
    assert contrast(tab10_blue, sampled) < 4.5
    trails = viz.trail_colours(viz.BOAT_COLOURS)
    assert (trails[:, 3] < 255).all() and (trails[:, :3] >= viz.BOAT_COLOURS).all()  # translucent and paler
    assert viz.BOAT_RADIUS >= 4 * viz.TRAIL_RADIUS and viz.OUTLINE_RADIUS > viz.BOAT_RADIUS
