"""``lakefleet bench replan``: a boat drops out at half the budget; the others re-plan the rest from where they are.

    lakefleet bench replan [--quick]

Per mission (``MISSIONS`` drawn on each lake of ``LAKES`` by ``evaluation.scenarios.draw_missions``, 4 boats,
the lake's default budget): the fleet plays the first half of the budget with ``FIRST_HALF``; then the last
boat stops (a failure), and the 3 others re-plan the second half from their positions, on the uncertainty map
of every cell sampled so far (``LakeEnv`` reset option ``samples``: the 4 boats' cells of the first half), with
each policy of ``POLICIES`` on the same state. Rows: lake, policy, mean U at the end of the mission, its gap to
the best row of the lake (percent), and the re-plan's seconds (CPU of one thread, the policy's own work from the
new state to the end: building its plan and every step's choice; loading the policy file is not counted).
The offline optimiser's objective starts from an empty map (``planners.annealing``: the samples taken before
are not in it), so it re-plans as if nothing had been sampled; the row shows what that costs.
``--quick``: one lake, one mission, no ``rh10``, ``sa`` nor ``drl10``.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

LAKES = ("ypacarai_58x38", "heldout-0", "heldout-2", "heldout-5")
GENERAL = "drl:pretrained-general"
POLICIES = ("greedy", "rh10", "sa", GENERAL, f"drl10:{GENERAL.split(':', 1)[1]}")
FIRST_HALF = "greedy"
MISSIONS = 2
SEED = 77
DROPPED = -1  # the boat that fails: the last one


def first_half(settings: Any, mission: Any) -> tuple[np.ndarray, np.ndarray, float]:
    """Play ``FIRST_HALF`` for half the budget: the boats' cells (a position's floor) at that point ``(n, 2)``,
    every cell they sampled ``(S, 2)`` (starts included) and the distance left (cells)."""
    import dataclasses

    from common.lake.env import LakeEnv
    from evaluation.policies import make_policy

    half = dataclasses.replace(settings, distance_budget=settings.distance_budget / 2)
    env = LakeEnv(settings=half)
    obs, _ = env.reset(seed=0, options=mission.reset_options())
    policy = make_policy(FIRST_HALF, half)
    policy.reset(env, np.random.default_rng(0))
    sampled = [np.floor(env.positions).astype(np.int64)]
    while True:
        obs, _, terminated, truncated, _ = env.step(policy.act(env, obs))
        sampled.append(np.floor(env.positions).astype(np.int64))
        if terminated or truncated:
            break
    cells = np.concatenate(sampled)
    travelled = float(env.state.moves[0].mean()) * settings.step_length
    return sampled[-1], cells, settings.distance_budget - travelled


def replan(settings: Any, spec: str, start: np.ndarray, samples: np.ndarray, seed: int) -> tuple[float, float]:
    """The final U and the re-plan's CPU seconds of ``spec`` for the boats at ``start`` with ``samples``."""
    from common.lake.env import LakeEnv
    from evaluation.policies import make_policy, one_thread

    env = LakeEnv(settings=settings)
    with one_thread():
        policy = make_policy(spec, settings)
        obs, info = env.reset(seed=seed, options={"start": start, "samples": samples, "ground_truth_seed": seed})
        started = time.thread_time()
        policy.reset(env, np.random.default_rng(seed))
        seconds = time.thread_time() - started
        while True:
            started = time.thread_time()
            headings = policy.act(env, obs)
            seconds += time.thread_time() - started
            obs, _, terminated, truncated, info = env.step(headings)
            if terminated or truncated:
                break
    return float(info["mean_uncertainty"]), seconds


def run(quick: bool = False) -> dict[str, list[dict[str, Any]]]:
    import dataclasses

    from evaluation.scenarios import draw_missions

    lakes = LAKES[1:2] if quick else LAKES
    policies = [p for p in POLICIES if not (quick and p in ("rh10", "sa") or quick and p.startswith("drl10"))]
    rows: list[dict[str, Any]] = []
    for lake in lakes:
        drawn = draw_missions(lake, 4, 1 if quick else MISSIONS, SEED)
        settings = drawn.settings(track_rmse=False)
        results: dict[str, list[tuple[float, float]]] = {p: [] for p in policies}
        for k, mission in enumerate(drawn.scenarios):
            positions, samples, left = first_half(settings, mission)
            rest = dataclasses.replace(settings, n_agents=settings.n_agents - 1, distance_budget=left)
            start = np.delete(positions, DROPPED % settings.n_agents, axis=0)
            if len({tuple(c) for c in start}) < len(start):  # two boats on one cell: the env refuses that start
                continue
            for spec in policies:
                results[spec].append(replan(rest, spec, start, samples, mission.ground_truth_seed + k))
        best = min(np.mean([u for u, _ in r]) for r in results.values() if r)
        for spec, r in results.items():
            if not r:
                continue
            u = float(np.mean([x for x, _ in r]))
            rows.append({"lake": lake, "policy": spec, "missions": len(r), "U_end": round(u, 4),
                         "gap_pct": round(100.0 * (u - best) / best, 1),
                         "replan_cpu_s": round(float(np.mean([s for _, s in r])), 3)})
    return {"re-plan after a boat drops out at half the budget (3 boats left)": rows}
