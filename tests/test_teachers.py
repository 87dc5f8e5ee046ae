"""The teacher lakes' planners (``actors.teachers``): the receding-horizon teacher plays what the evaluation's
planner plays on a lake of its own, episode after episode; the clock keeps an expensive teacher within its
share of the actor's time; the settings are checked by name."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from actors.actor import FleetActor
from actors.teachers import GreedyTeacher, RecedingHorizonTeacher, TeacherClock, make_teacher
from common.config import NetworkConfig, TrainConfig, load_config
from common.lake.env import LakeBatch, LakeEnv
from common.network import build_network
from planners.baselines import RecedingHorizon
from tests.test_actor import GAMMA, LoggedLakes, lake_map, run_actor


def _replay_against_reference(tmp_path, spec: str, make_planner, steps: int, **extra):
    """Run an actor whose teacher lakes follow ``spec`` for ``steps`` fleet steps, and replay its lakes with the
    evaluation's planner as the evaluation harness runs it (the reference): on a ``LakeEnv`` of its own that it
    steps itself, reset at each episode's start, with the generator the teacher gives that lake. Returns the
    teacher, the actor's batch and the reference's finished episodes."""
    settings = {"map": lake_map(tmp_path), "n_agents": 2, "distance_budget": 6.0, **extra}
    lakes = LoggedLakes(2, **settings)
    teacher = make_teacher(spec, lakes, seed=5)
    net = build_network(NetworkConfig(kind="ego"), (4, 9, 8))
    actor = FleetActor(lakes, net, gamma=GAMMA, n_step=2, mask_unsafe=True, seed=3, teacher=teacher)
    envs = [LakeEnv(**settings) for _ in range(2)]
    for b, env in enumerate(envs):
        env.reset(seed=3 + b)  # what the actor's reset(seed=3) gives lake b
    planner_settings = dataclasses.replace(envs[0].settings, track_rmse=False)
    planners = [make_planner(planner_settings) for _ in range(2)]
    rngs = [np.random.default_rng([5, b]) for b in range(2)]
    batch, _ = run_actor(actor, steps)
    episodes = 0
    for record in lakes.log:
        for b, env in enumerate(envs):
            np.testing.assert_array_equal(env.cells, record["before"]["cells"][b])
            if env.steps == 0:
                planners[b].reset(env, rngs[b])
            headings = planners[b].act(env, None)
            np.testing.assert_array_equal(record["before"]["actions"][b], headings)
            env.step(headings)
            if env.done:
                episodes += 1
                env.reset()  # the lake's own generator goes on, as the batch's does
    return teacher, batch, envs, episodes


def test_receding_horizon_teacher_plays_what_the_evaluation_planner_plays(tmp_path):
    teacher, batch, _, episodes = _replay_against_reference(tmp_path, "rh3", lambda s: RecedingHorizon(s, 3), 30)
    assert isinstance(teacher, RecedingHorizonTeacher)
    assert episodes >= 4  # both lakes ran through episode ends: the planners restarted with them
    assert teacher.plan_searches == 30 * 2
    assert len(batch) > 0 and batch.demo.all()


def test_plan_teacher_plays_the_offline_optimisers_plan_episode_after_episode(tmp_path):
    """``sa1`` teacher lakes: each episode plays the plan the evaluation's optimiser makes for its starts."""
    from actors.teachers import PlanTeacher
    from planners.baselines import OfflineAnnealer

    teacher, batch, envs, episodes = _replay_against_reference(tmp_path, "sa1", lambda s: OfflineAnnealer(s, 1),
                                                               24, model="legacy")
    assert isinstance(teacher, PlanTeacher)
    assert episodes >= 4
    assert all(int(env.state.collisions[0].sum()) == 0 for env in envs)  # the optimiser's plans never hit land
    started = episodes + sum(env.steps > 0 for env in envs)  # one plan per episode begun
    assert teacher.plan_searches == started
    assert len(batch) > 0 and batch.demo.all()
    with pytest.raises(ValueError, match="teacher"):
        make_teacher("sa0", LakeBatch(1, n_agents=2))


def test_greedy_teacher_is_the_default_and_specs_are_checked():
    lakes = LakeBatch(1, n_agents=2)
    assert isinstance(make_teacher("greedy", lakes), GreedyTeacher)
    assert make_teacher("rh10", lakes).name == "rh10"
    for bad in ("rh0", "rh", "greedy2", "RH10", 10, None):
        with pytest.raises(ValueError, match="teacher"):
            make_teacher(bad, lakes)


def test_teacher_settings_are_checked_by_name():
    config = load_config(TrainConfig, overrides={"teacher": "rh5", "teacher_share": 0.5})
    assert (config.teacher, config.teacher_share) == ("rh5", 0.5)  # positive control
    assert load_config(TrainConfig).teacher == "greedy"
    for overrides, field in (({"teacher": "rh0"}, "teacher"), ({"teacher": "planner"}, "teacher"),
                             ({"teacher": 5}, "teacher"), ({"teacher_share": 1.0}, "teacher_share"),
                             ({"teacher_share": -0.1}, "teacher_share"), ({"teacher_share": "half"}, "teacher_share")):
        with pytest.raises(ValueError, match=field):
            load_config(TrainConfig, overrides=overrides)


@pytest.mark.parametrize("share", [0.1, 0.3, 0.6])
def test_teacher_clock_keeps_an_expensive_teacher_within_its_share(share):
    """A simulated actor: its own step takes 0.01 s, a teacher step 0.2 s; over 200 s the teacher's part of
    the time is ``share`` up to one teacher step."""
    clock = TeacherClock(share, now=0.0)
    now, teacher_time = 0.0, 0.0
    while now < 200.0:
        now += 0.01
        if clock.due(now):
            now += 0.2
            teacher_time += 0.2
            clock.add(0.2)
    assert abs(teacher_time / now - share) <= 0.2 / 200.0 + 1e-9


def test_teacher_clock_without_a_share_steps_the_teacher_every_time():
    clock = TeacherClock(0.0, now=0.0)
    clock.add(1e6)  # however long it took
    assert all(clock.due(float(t)) for t in range(100))


class _Enough(Exception):  # noqa: N818 - not an error: the end of the budget
    """Raised from inside the trainer's loop once the test has seen the plan searches it counts on."""


PLAN_SEARCHES = 8  # the run's budget, in the teacher's plan searches (a count, so a slow machine does as much)
HANG_S = 900.0  # bounds only a trainer that never steps its teacher (start-up compiles for minutes under load)


def test_in_process_trainer_steps_a_receding_horizon_teacher_within_its_share(tmp_path):
    """``lakefleet train --local`` with ``teacher="rh2"`` made expensive (each plan search sleeps 0.2 s, far
    more than the trainer's own work per step), run for ``PLAN_SEARCHES`` plan searches: demonstrations reach
    replay, and the teacher's stepping time is ``teacher_share`` of the run's, to within one teacher step plus
    one loop of the trainer's own work (both measured in this run, so a loaded machine widens the slack instead
    of failing). A trainer that skipped the clock would spend nearly all its time in the teacher (the upper
    bound fails), one that never stepped the teacher none (the lower bound fails)."""
    from deploy.local import LocalTrainer

    share, sleep_s = 0.3, 0.2
    overrides = {"env.map": lake_map(tmp_path), "env.n_agents": 2, "env.distance_budget": 6.0, "lakes": 2,
                 "teacher": "rh2", "teacher_share": share, "network.kind": "ego", "replay.min_fill": 50,
                 "checkpoint_every_episodes": 100_000, "keep_every_minutes": 0.0, "episodes": 10**6}
    config = load_config(TrainConfig, overrides=overrides)
    trainer = LocalTrainer(config, tmp_path / "run")
    inserted = {"demo": 0, "policy": 0}
    insert = trainer.table.insert

    def counting_insert(batch, td_abs, **kwargs):
        inserted["demo"] += int(batch.demo.sum())
        inserted["policy"] += int((batch.demo == 0).sum())
        return insert(batch, td_abs, **kwargs)

    planner = trainer.teacher.planner
    plan = planner.headings

    def slow_plan(lakes):
        time.sleep(sleep_s)
        return plan(lakes)

    loops = {"n": 0, "refused": 0, "longest": 0.0, "longest_step": 0.0, "last": None}
    step = trainer.teacher.step

    def timed_step():  # called once a loop of the trainer: the longest loop bounds the clock's lag
        at = time.perf_counter()
        if loops["last"] is not None:
            loops["longest"] = max(loops["longest"], at - loops["last"])
        loops["last"] = at
        loops["n"] += 1
        out = step()
        loops["longest_step"] = max(loops["longest_step"], time.perf_counter() - at)
        loops["refused"] += out is None
        if planner.plan_searches >= PLAN_SEARCHES and inserted["demo"] > 0:
            raise _Enough
        return out

    trainer.table.insert = counting_insert
    planner.headings = slow_plan
    trainer.teacher.step = timed_step
    with pytest.raises(_Enough):  # the run's own end (episodes, the hang bound) does not raise
        trainer.run(max_seconds=HANG_S, show_progress=False)
    clock = trainer.teacher.clock
    elapsed = loops["last"] - clock.start  # to the start of the last loop's teacher step
    assert inserted["demo"] > 0 and inserted["policy"] > inserted["demo"]
    assert planner.plan_searches >= PLAN_SEARCHES
    assert loops["refused"] > 0 and loops["n"] == loops["refused"] + planner.plan_searches
    slack = max(loops["longest"], loops["longest_step"]) + 0.1
    assert share * elapsed - slack <= clock.spent <= share * elapsed + slack, (clock.spent, elapsed, slack)
