"""The shipped policies: each is today's (lake and network settings), loads, and beats greedy on the first
three default scenarios of its model (and, searched five steps ahead, itself on two); a policy trained on other
settings is refused by its config."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from common.policy_file import load_policy
from common.pretrained import DELIBERATE, PRETRAINED, stale_reason
from common.pretrained import config_difference as shipped_difference
from evaluation.harness import run_mission
from evaluation.policies import DEFAULT_OFFLINE_GA, DEFAULT_RECEDING_GA, resolve_policy_path
from evaluation.scenarios import load_scenarios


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
    assert reason is None, (f"drl:{name} is stale ({reason}): "
                            "re-make it as docs/experiments/2026-12-24-shipped-policies.md says")
    model = PRETRAINED[name]
    drl = final_uncertainty(f"drl:{name}", model)
    greedy = final_uncertainty("greedy", model)
    assert drl.mean() < greedy.mean(), f"drl:{name} {drl.round(4)} vs greedy {greedy.round(4)}"


@pytest.mark.parametrize("name", sorted(PRETRAINED))
def test_a_five_step_look_ahead_improves_the_shipped_policy(name: str) -> None:
    """``drl5:NAME`` (the network's headings searched five steps ahead) leaves less uncertainty than the network
    alone on the same two missions (as it does over the ten: docs/experiments/2026-12-25-network-search.md;
    two missions keep the test short)."""
    model = PRETRAINED[name]
    alone = final_uncertainty(f"drl:{name}", model, count=2)
    searched = final_uncertainty(f"drl5:{name}", model, count=2)
    assert searched.mean() < alone.mean(), f"drl5:{name} {searched.round(4)} vs drl:{name} {alone.round(4)}"


@pytest.mark.parametrize("name", sorted(PRETRAINED))
def test_a_policy_trained_on_other_settings_is_refused_by_its_config(name: str) -> None:
    trained = load_policy(resolve_policy_path(name))["extra"]["config"]

    def config_difference(config: dict) -> str | None:  # against its model's defaults and its deliberate settings
        return shipped_difference(config, PRETRAINED[name], DELIBERATE.get(name))

    assert config_difference(trained) is None  # positive control: as shipped, it fits
    for key in DELIBERATE.get(name, {}):  # a deliberate setting is one: against the plain defaults it differs
        assert key in shipped_difference(trained, PRETRAINED[name])
    changed = {**trained, "env": {**trained["env"], "lengthscale": trained["env"]["lengthscale"] * 2}}
    assert "env.lengthscale" in config_difference(changed)
    other_network = {**trained, "network": {**trained["network"], "kind": "compact"}}
    assert "network.kind" in config_difference(other_network)
    # a setting added since the policy was made: absent means the behaviour of then (quantiles 0, the
    # expected-value head); a policy that says otherwise, or lacks a setting it must have had, is refused
    without = {**trained, "network": {k: v for k, v in trained["network"].items() if k != "quantiles"}}
    assert config_difference(without) is None
    distributional = {**trained, "network": {**trained["network"], "quantiles": 32}}
    assert "network.quantiles" in config_difference(distributional)
    no_mask = {**trained, "network": {k: v for k, v in trained["network"].items() if k != "mask_unsafe"}}
    assert "network.mask_unsafe was False" in config_difference(no_mask)
    # a policy made before noise_in existed was noisy everywhere, not what today's default ("output") builds
    noisy_everywhere = {**trained, "network": {k: v for k, v in trained["network"].items() if k != "noise_in"}}
    assert "network.noise_in was 'all'" in config_difference(noisy_everywhere)
    unknown = {**trained, "network": {k: v for k, v in trained["network"].items() if k != "hidden"}}
    assert "network.hidden did not exist" in config_difference(unknown)


@pytest.mark.parametrize("kind", ["checkpoint", "kept policy"])
def test_export_writes_the_runs_weights_and_config(tmp_path, monkeypatch, kind: str) -> None:
    import torch

    import common.pretrained as pretrained
    from common.config import LearnerConfig, NetworkConfig, TrainConfig, dump_toml, load_config
    from learner.checkpoint import save_checkpoint, save_policy
    from learner.export import export
    from learner.update import DQNLearner

    monkeypatch.setattr(pretrained, "HERE", tmp_path / "shipped")
    (tmp_path / "shipped").mkdir()
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    config = load_config(TrainConfig, overrides={"network.hidden": 16, "env.map": "ypacarai_58x38"})
    (run / "config.toml").write_text(dump_toml(config))
    learner = DQNLearner(NetworkConfig(**dataclasses.asdict(config.network)), LearnerConfig(), (4, 38, 58), seed=3)
    source = None
    if kind == "checkpoint":
        save_checkpoint(run / "checkpoints" / "checkpoint_000000001.pt", learner)
    else:
        source = save_policy(run / "minute-5.0.pt", learner, {"minute": 5.0, "updates": 7})
    out = export(run, "gp", source)
    shipped = load_policy(out)
    assert shipped["extra"]["config"] == dataclasses.asdict(config)
    assert (tmp_path / "shipped" / "gp.toml").read_text() == dump_toml(config)
    expected = learner.online.state_dict()
    assert set(shipped["weights"]) == set(expected)
    for name, tensor in expected.items():  # the oracle: the learner's own weights, to float16 precision
        torch.testing.assert_close(shipped["weights"][name], tensor.half().float())
    with pytest.raises(ValueError, match="not legacy"):
        export(run, "legacy", source)


@pytest.mark.parametrize(("name", "model"), [("pretrained", "gp"), ("pretrained-legacy", "legacy")])
def test_demo_plays_a_shipped_policy_without_collisions(capsys, name: str, model: str) -> None:
    from deploy.cli import main

    assert main(["demo", "--policy", f"drl:{name}", "--model", model, "--episodes", "1", "--rerun", "off"]) == 0
    printed = capsys.readouterr().out
    assert f"drl:{name}: 4 boats" in printed and "steps 101" in printed and "collisions 0" in printed
    assert main(["demo", "--policy", "drl:no-such-policy-file.pt", "--episodes", "1", "--rerun", "off"]) == 2
    assert "no-such-policy-file.pt" in capsys.readouterr().err


def test_demo_records_the_shipped_policy_beside_greedy_on_the_same_mission(tmp_path, capsys) -> None:
    from deploy.cli import main
    from tests.test_viz import read_recording

    assert main(["demo", "--rerun", "save", "--out", str(tmp_path / "demo")]) == 0
    printed = capsys.readouterr().out
    assert "drl:pretrained: 4 boats" in printed and "greedy: 4 boats" in printed
    entities = read_recording(tmp_path / "demo" / "rerun" / "demo-0.rrd")
    for label in ("drl:pretrained", "greedy"):  # both on mission 0, the same starts
        import rerun as rr

        prefix = f"evaluation/{rr.escape_entity_path_part(label)}/0"
        assert entities[f"{prefix}/uncertainty"]["rows"] == 102, label  # step 0 and 101 steps
    assert entities["evaluation/summary"]["static"]
