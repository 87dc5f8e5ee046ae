"""The adder on hand-made steps: n-step returns, gamma^k after a truncation, no bootstrap after a termination,
priorities |R + discount * max Q(s') - Q(s, a)|, the demonstration flag."""

from __future__ import annotations

import numpy as np
import pytest

from actors.adder import FleetState, NStepAdder

N_WATER, N_AGENTS = 5, 2


def state(t: int) -> FleetState:
    """A recognisable state: the map holds t / 100, boat cells are (t, t) and (t, t + 1)."""
    return FleetState(np.full(N_WATER, t / 100, dtype=np.float16),
                      np.array([[t, t], [t, t + 1]], dtype=np.int16), np.array([t % 256, 255], dtype=np.uint8))


def rewards(t: int) -> np.ndarray:
    return np.array([1.0 + t, 10.0 * (t + 1)])


def q_taken(t: int) -> np.ndarray:
    return np.array([0.5 * t, -0.25 * t])


def run(adder: NStepAdder, steps: int, end: str | None) -> list:
    """Feed ``steps`` steps of lake 0 (states 0..steps), ending the episode as ``end`` says; returns what came
    out, one (batch, priorities) per fleet step, with max Q(s_t) = 100 + t for both boats."""
    out = []
    for t in range(steps):
        adder.bootstrap(np.full((1, N_AGENTS), 100.0 + t))
        adder.add(0, state(t), np.array([t % 8, (t + 1) % 8]), rewards(t), q_taken(t))
        if t == steps - 1 and end is not None:
            adder.end_episode(0, state(steps), end == "terminated", np.full(N_AGENTS, 100.0 + steps))
        else:
            adder.advance(0, state(t + 1))
        out.append(adder.take())
    return out


def rows(out: list) -> list[dict]:
    found = []
    for batch, priorities in out:
        if batch is None:
            continue
        for k in range(len(batch)):
            found.append({"start": int(batch.cells[k, 0, 0]), "boat": int(batch.agent[k]),
                          "next": int(batch.next_cells[k, 0, 0]), "reward": float(batch.reward[k]),
                          "discount": float(batch.discount[k]), "priority": float(priorities[k]),
                          "action": int(batch.action[k]), "demo": int(batch.demo[k]),
                          "safe": int(batch.safe[k]), "next_safe": int(batch.next_safe[k])})
    return found


def expected(t: int, boat: int, horizon: int, gamma: float, terminated: bool) -> dict:
    ret = sum(gamma**k * rewards(t + k)[boat] for k in range(horizon))
    discount = 0.0 if terminated else gamma**horizon
    q_next = 100.0 + t + horizon
    return {"next": t + horizon, "reward": ret, "discount": discount,
            "priority": abs(ret + discount * q_next - q_taken(t)[boat])}


@pytest.mark.parametrize("end", ["truncated", "terminated"])
def test_three_step_returns_and_the_episode_end(end: str) -> None:
    gamma = 0.9
    adder = NStepAdder(1, N_AGENTS, gamma=gamma, n_step=3)
    found = rows(run(adder, 5, end))
    assert len(found) == 5 * N_AGENTS  # every step, every boat, once
    for row in found:
        t = row["start"]
        horizon = min(3, 5 - t)  # the last steps of the episode see fewer than 3 rewards
        want = expected(t, row["boat"], horizon, gamma, terminated=(end == "terminated" and t + horizon == 5))
        assert row["next"] == want["next"]
        assert row["reward"] == pytest.approx(want["reward"], rel=1e-6)
        assert row["discount"] == pytest.approx(want["discount"], rel=1e-6)
        assert row["priority"] == pytest.approx(want["priority"], rel=1e-6)
        assert row["action"] == (t + row["boat"]) % 8 and row["demo"] == 0
        assert row["safe"] == (t % 256 if row["boat"] == 0 else 255)
        assert row["next_safe"] == (row["next"] % 256 if row["boat"] == 0 else 255)
    discounts = sorted({round(r["discount"], 6) for r in found})
    if end == "truncated":  # bootstrap after the k = 3, 2, 1 steps that were left
        assert discounts == [round(gamma**k, 6) for k in (3, 2, 1)]
    else:  # the last three steps end in the termination: no bootstrap; the first two had 3 steps
        assert discounts == [0.0, round(gamma**3, 6)]


def test_a_transition_leaves_one_step_after_it_completes_with_the_next_forward_pass() -> None:
    adder = NStepAdder(1, N_AGENTS, gamma=0.5, n_step=2)
    out = run(adder, 4, None)
    assert out[0] == (None, None) and out[1] == (None, None)  # step 0 completes at step 1, leaves at step 2
    assert [rows([o])[0]["start"] for o in out[2:]] == [0, 1]
    # and its max Q(s') is the one given at step 2 (s' = state 2): 100 + 2
    row = rows([out[2]])[0]
    assert row["priority"] == pytest.approx(abs(row["reward"] + 0.25 * 102.0 - q_taken(0)[0]))


def test_one_step_adder_and_demonstrations() -> None:
    adder = NStepAdder(1, N_AGENTS, gamma=0.9, n_step=1, demo=True)
    found = rows(run(adder, 3, "truncated"))
    assert len(found) == 6 and all(r["demo"] == 1 for r in found)
    for row in found:
        want = expected(row["start"], row["boat"], 1, 0.9, terminated=False)
        assert row["reward"] == pytest.approx(want["reward"]) and row["discount"] == pytest.approx(0.9)


def test_lakes_fold_separately() -> None:
    adder = NStepAdder(2, N_AGENTS, gamma=0.9, n_step=2)
    for t in range(3):
        adder.bootstrap(np.zeros((2, N_AGENTS)))
        adder.add(0, state(t), np.zeros(2), rewards(t), np.zeros(2))
        adder.add(1, state(50 + t), np.zeros(2), -rewards(t), np.zeros(2))
        adder.advance(0, state(t + 1))
        adder.advance(1, state(51 + t))
    adder.bootstrap(np.zeros((2, N_AGENTS)))
    batch, _ = adder.take()
    starts = sorted({int(c) for c in batch.cells[:, 0, 0]})
    assert starts == [0, 1, 50, 51]
    for k in range(len(batch)):  # lake 1's returns are lake 0's negated: nothing crossed over
        t = int(batch.cells[k, 0, 0]) % 50
        sign = -1 if batch.cells[k, 0, 0] >= 50 else 1
        want = sign * (rewards(t)[batch.agent[k]] + 0.9 * rewards(t + 1)[batch.agent[k]])
        assert batch.reward[k] == pytest.approx(want, rel=1e-6)
