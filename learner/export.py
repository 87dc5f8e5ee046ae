"""``python -m learner.export RUN STEM [--checkpoint FILE]``: make a shipped policy (``common.pretrained``) from
a training run: its final checkpoint, or a checkpoint or kept policy of it, as a float16 policy file carrying
the run's config, with the config beside it as ``<stem>.toml``. ``STEM`` is a shipped file's: ``gp``
(``drl:pretrained``), ``legacy`` (``drl:pretrained-legacy``), ``general`` (``drl:pretrained-general``)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from common import pretrained


def export(run_dir: str | Path, stem: str, source: str | Path | None = None) -> Path:
    """Make ``common/pretrained/<stem>.pt`` (and ``<stem>.toml``) from a training run: its final checkpoint
    (or ``source``: a checkpoint or a kept policy file of it) as a float16 policy file carrying the run's
    config."""
    names = [name for name, file in pretrained.FILES.items() if file == stem]
    if not names:
        raise ValueError(f"stem: {stem!r} is no shipped policy's file (known: {', '.join(pretrained.FILES.values())})")
    model = pretrained.PRETRAINED[names[0]]
    from common.config import TrainConfig, dump_toml, load_config
    from common.policy_file import load_policy, write_policy
    from learner.checkpoint import latest_checkpoint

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
    out = write_policy(pretrained.HERE / f"{stem}.pt", policy["network_config"], policy["obs_shape"],
                       policy["n_actions"], policy["weights"], extra)
    (pretrained.HERE / f"{stem}.toml").write_text(dump_toml(config))
    return out


def main(argv: list[str] | None = None) -> int:
    import argparse

    parser = argparse.ArgumentParser(prog="python -m learner.export",
                                     description="make a shipped policy from a training run")
    parser.add_argument("run", help="the run directory (lakefleet up --out RUN)")
    parser.add_argument("stem", choices=sorted(set(pretrained.FILES.values())))
    parser.add_argument("--checkpoint", help="a checkpoint or kept policy of the run (default: its final checkpoint)")
    args = parser.parse_args(argv)
    print(f"wrote {export(args.run, args.stem, args.checkpoint)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
