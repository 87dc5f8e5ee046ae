"""The shipped policies: each is today's (lake and network settings), loads, and beats greedy on the first
three default scenarios of its model; a policy trained on other settings is refused by its config."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from evaluation.harness import run_mission
from evaluation.policies import DEFAULT_OFFLINE_GA, DEFAULT_RECEDING_GA, resolve_policy_path
from evaluation.scenarios import load_scenarios
from learner.checkpoint import load_policy
from learner.pretrained import PRETRAINED, config_difference, stale_reason


def final_uncertainty(spec: str, model: str, count: int = 3) -> np.ndarray:
    scenarios = load_scenarios(None)
    settings = dataclasses.asdict(scenarios.settings(model=model))
    return np.array([run_mission({"policy": spec, "index": k, "scenario": s.to_dict(), "settings": settings,
                                  "offline_ga": dataclasses.asdict(DEFAULT_OFFLINE_GA),
                                  "receding_ga": dataclasses.asdict(DEFAULT_RECEDING_GA)})["uncertainty"]
                     for k, s in enumerate(scenarios.scenarios[:count])])


@pytest.mark.parametrize("name", sorted(PRETRAINED))
def test_shipped_policy_is_current_and_beats_greedy_on_three_default_scenarios(name: str) -> None:
    reason = stale_reason(name)
    assert reason is None, f"drl:{name} is stale ({reason}): re-make it as the README's 'Pretrained policies' says"
    model = PRETRAINED[name]
    drl = final_uncertainty(f"drl:{name}", model)
    greedy = final_uncertainty("greedy", model)
    assert drl.mean() < greedy.mean(), f"drl:{name} {drl.round(4)} vs greedy {greedy.round(4)}"


@pytest.mark.parametrize("name", sorted(PRETRAINED))
def test_a_policy_trained_on_other_settings_is_refused_by_its_config(name: str) -> None:
    trained = load_policy(resolve_policy_path(name))["extra"]["config"]
    assert config_difference(trained, PRETRAINED[name]) is None  # positive control: as shipped, it fits
    changed = {**trained, "env": {**trained["env"], "lengthscale": trained["env"]["lengthscale"] * 2}}
    assert "env.lengthscale" in config_difference(changed, PRETRAINED[name])
    other_network = {**trained, "network": {**trained["network"], "kind": "compact"}}
    assert "network.kind" in config_difference(other_network, PRETRAINED[name])
