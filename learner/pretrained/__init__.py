"""The policies shipped with the package: ``drl:pretrained`` (gp model) and ``drl:pretrained-legacy``.

Each is a policy file (``learner.checkpoint.save_policy``: the online network in float16) with, beside it,
the resolved config of the run that trained it (``<name>.toml``); how they were made and re-made:
docs/experiments/2026-12-24-shipped-policies.md. ``stale_reason`` says why a shipped policy no longer fits the code:
its lake or network settings differ from today's defaults of the same model, or its weights do not fit the
network those settings build. A test refuses a stale one, so they are re-made when the lake or the network
changes.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

HERE = Path(__file__).resolve().parent
PRETRAINED = {"pretrained": "gp", "pretrained-legacy": "legacy"}  # drl:<name> -> the model it was trained on
# env settings that do not change what the network sees or is paid for (evaluation switches RMSE tracking on)
IRRELEVANT_ENV = ("track_rmse",)


def pretrained_path(name: str) -> Path:
    """The policy file of ``drl:<name>``; ``ValueError`` when the package does not ship it."""
    if name not in PRETRAINED:
        raise ValueError(f"drl:{name}: no such shipped policy (known: {', '.join(PRETRAINED)})")
    path = HERE / f"{PRETRAINED[name]}.pt"
    if not path.is_file():
        raise ValueError(f"drl:{name}: {path} is missing from this installation")
    return path


def config_difference(trained: dict, model: str) -> str | None:
    """Why a run's resolved ``config`` (a dict) no longer matches today's defaults of ``model`` in the lake
    and network tables, or None when it does."""
    from common.config import TrainConfig, load_config, saved_network_values

    today = load_config(TrainConfig, overrides={"env.model": model})
    for table in ("env", "network"):
        now = dataclasses.asdict(getattr(today, table))
        then = dict(trained.get(table, {}))
        if table == "network":  # settings added since it was made read as the code then behaved
            then = saved_network_values(then)
        for key, value in now.items():
            if table == "env" and key in IRRELEVANT_ENV:
                continue
            if key not in then:
                return f"{table}.{key} did not exist when it was trained"
            if then[key] != value:
                return f"{table}.{key} was {then[key]!r} when it was trained, the default is now {value!r}"
    return None


def stale_reason(name: str) -> str | None:
    """None when the shipped ``drl:<name>`` matches today's defaults (lake of its model, network) and its
    weights fit the network they build; otherwise why not."""
    from common.config import TrainConfig, load_config
    from common.lake.env import lake_geometry
    from common.lake.obs import N_CHANNELS
    from common.network import build_network
    from learner.checkpoint import load_policy

    model = PRETRAINED[name]
    policy = load_policy(pretrained_path(name))
    trained = policy["extra"].get("config")
    if trained is None:
        return "it carries no config"
    reason = config_difference(trained, model)
    if reason is not None:
        return reason
    today = load_config(TrainConfig, overrides={"env.model": model})
    shape = (N_CHANNELS, *lake_geometry(today.env).shape)
    for key, tensor in build_network(today.network, shape).state_dict().items():
        if key not in policy["weights"] or tuple(policy["weights"][key].shape) != tuple(tensor.shape):
            return f"its weights do not fit today's {today.network.kind} network ({key})"
    return None


def export(run_dir: str | Path, model: str, source: str | Path | None = None) -> Path:
    """Make ``learner/pretrained/<model>.pt`` (and ``<model>.toml``) from a training run: its final checkpoint
    (or ``source``: a checkpoint or a kept policy file of it) as a float16 policy file carrying the run's
    config."""
    from common.config import TrainConfig, dump_toml, load_config
    from learner.checkpoint import latest_checkpoint, load_policy, write_policy

    run_dir = Path(run_dir)
    config = load_config(TrainConfig, run_dir / "config.toml")
    if config.env.model != model:
        raise ValueError(f"{run_dir}: trained on the {config.env.model} model, not {model}")
    source = Path(source) if source is not None else latest_checkpoint(run_dir / "checkpoints")
    if source is None:
        raise ValueError(f"{run_dir}: no checkpoint")
    policy = load_policy(source)
    if policy["network_config"] != dataclasses.asdict(config.network):
        raise ValueError(f"{source}: its network settings differ from {run_dir}/config.toml")
    origin = str(source.resolve().relative_to(run_dir.resolve())) if source.resolve().is_relative_to(
        run_dir.resolve()) else source.name
    extra = {"config": dataclasses.asdict(config), "source": f"{run_dir.name}/{origin}"}
    if "updates" in policy["extra"]:
        extra["updates"] = int(policy["extra"]["updates"])
    out = write_policy(HERE / f"{model}.pt", policy["network_config"], policy["obs_shape"], policy["n_actions"],
                       policy["weights"], extra)
    (HERE / f"{model}.toml").write_text(dump_toml(config))
    return out


def main(argv: list[str] | None = None) -> int:
    import argparse

    parser = argparse.ArgumentParser(prog="python -m learner.pretrained",
                                     description="make a shipped policy from a training run")
    parser.add_argument("run", help="the run directory (lakefleet up --out RUN)")
    parser.add_argument("model", choices=sorted(set(PRETRAINED.values())))
    parser.add_argument("--checkpoint", help="a checkpoint or kept policy of the run (default: its final checkpoint)")
    args = parser.parse_args(argv)
    print(f"wrote {export(args.run, args.model, args.checkpoint)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
