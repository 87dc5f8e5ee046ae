"""Settings: TOML written by ``dump_toml`` reads back to the same config; bad values name their field."""

from __future__ import annotations

import dataclasses

import pytest

from common.config import TrainConfig, dump_toml, load_config, parse_overrides


def test_dump_then_load_gives_back_every_field(tmp_path) -> None:
    changed = {"env.model": "legacy", "env.distance_weight": 0.0, "network.kind": "compact", "replay.alpha": 0.7,
               "learner.n_step": 5, "learner.loss": "huber", "distributed.actors": 3, "teacher_lakes": 0,
               "keep_every_minutes": 2.5}
    config = load_config(TrainConfig, overrides=changed)
    path = tmp_path / "config.toml"
    path.write_text(dump_toml(config))
    again = load_config(TrainConfig, path)
    assert dataclasses.asdict(again) == dataclasses.asdict(config)
    flat = {f"{table}.{key}": value for table, values in dataclasses.asdict(again).items()
            if isinstance(values, dict) for key, value in values.items()}
    for key, value in changed.items():  # the oracle: the values asked for, not the code's idea of them
        assert flat.get(key, getattr(again, key, None)) == value, key
    assert dataclasses.asdict(load_config(TrainConfig)) != dataclasses.asdict(again)  # positive control


@pytest.mark.parametrize(("pairs", "field"), [(["learner.gamma=1.5"], "gamma"), (["replay.shards=0"], "shards"),
                                               (["env.nosuch=1"], "nosuch"), (["network.kind=\"vit\""], "kind")])
def test_a_bad_value_names_its_field(pairs: list[str], field: str) -> None:
    with pytest.raises(ValueError, match=field):
        load_config(TrainConfig, overrides=parse_overrides(pairs))


def test_set_without_equals_is_refused() -> None:
    with pytest.raises(ValueError, match="expected key=value"):
        parse_overrides(["learner.gamma"])


def test_version_is_the_packages() -> None:
    import subprocess
    import sys
    import tomllib
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    declared = tomllib.loads((root / "pyproject.toml").read_text())["project"]["version"]
    shown = subprocess.run([sys.executable, "-m", "deploy.cli", "--version"], cwd=root, capture_output=True,
                           text=True, timeout=60)
    assert shown.returncode == 0 and shown.stdout.strip() == f"lakefleet {declared}"


def test_a_config_written_under_old_setting_names_reads_as_today(tmp_path) -> None:
    """``checkpoint_every`` meant episodes at the top and updates under ``[distributed]``; a run directory of
    then still loads, each value under the name that says its unit (and a new name given beside wins)."""
    from common.config import TrainConfig, load_config

    old = tmp_path / "old.toml"
    old.write_text("checkpoint_every = 7\n[distributed]\ncheckpoint_every = 9\n")
    config = load_config(TrainConfig, old)
    assert (config.checkpoint_every_episodes, config.distributed.checkpoint_every_updates) == (7, 9)
    both = load_config(TrainConfig, old, {"checkpoint_every_episodes": 3})
    assert both.checkpoint_every_episodes == 3
    fresh = load_config(TrainConfig)  # positive control: the defaults differ from the old file's values
    assert (fresh.checkpoint_every_episodes, fresh.distributed.checkpoint_every_updates) == (500, 2000)
    with pytest.raises(ValueError, match="checkpoint_everyy: unknown setting"):
        load_config(TrainConfig, overrides={"checkpoint_everyy": 1})
