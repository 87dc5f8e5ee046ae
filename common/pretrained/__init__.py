"""The policies shipped with the package: ``drl:pretrained`` (gp model) and ``drl:pretrained-legacy``.

Each is a policy file (``common.policy_file``: the acting network in float16) with, beside it,
the resolved config of the run that trained it (``<name>.toml``); how they were made and re-made:
docs/experiments/2026-12-24-shipped-policies.md. ``stale_reason`` says why a shipped policy no longer fits the code:
its lake or network settings differ from today's defaults of the same model, or its weights do not fit the
network those settings build. A test refuses a stale one, so they are re-made when the lake or the network
changes. ``python -m learner.export`` makes them from a run.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

HERE = Path(__file__).resolve().parent
# drl:<name> -> the model it was trained on
PRETRAINED = {"pretrained": "gp", "pretrained-legacy": "legacy", "pretrained-general": "gp"}
# drl:<name> -> its file's stem here (<stem>.pt, <stem>.toml)
FILES = {"pretrained": "gp", "pretrained-legacy": "legacy", "pretrained-general": "general"}
# settings a shipped policy was trained with on purpose, apart from its model's defaults: the general policy's
# fixed coarse view, which lets it act on any map (deploy/general.py)
DELIBERATE = {"pretrained-general": {"network.ego_reach": 12}}
# env settings that do not change what the network sees or is paid for (evaluation switches RMSE tracking on)
IRRELEVANT_ENV = ("track_rmse",)


def pretrained_path(name: str) -> Path:
    """The policy file of ``drl:<name>``; ``ValueError`` when the package does not ship it."""
    if name not in PRETRAINED:
        raise ValueError(f"drl:{name}: no such shipped policy (known: {', '.join(PRETRAINED)})")
    path = HERE / f"{FILES[name]}.pt"
    if not path.is_file():
        raise ValueError(f"drl:{name}: {path} is missing from this installation")
    return path


def config_difference(trained: dict, model: str, deliberate: dict | None = None) -> str | None:
    """Why a run's resolved ``config`` (a dict) no longer matches today's defaults of ``model`` (with the
    ``deliberate`` overrides) in the lake and network tables, or None when it does."""
    from common.config import TrainConfig, load_config, saved_network_values

    today = load_config(TrainConfig, overrides={"env.model": model, **(deliberate or {})})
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
    from common.policy_file import load_policy

    model = PRETRAINED[name]
    policy = load_policy(pretrained_path(name))
    trained = policy["extra"].get("config")
    if trained is None:
        return "it carries no config"
    reason = config_difference(trained, model, DELIBERATE.get(name))
    if reason is not None:
        return reason
    today = load_config(TrainConfig, overrides={"env.model": model, **DELIBERATE.get(name, {})})
    shape = (N_CHANNELS, *lake_geometry(today.env).shape)
    for key, tensor in build_network(today.network, shape).state_dict().items():
        if key not in policy["weights"] or tuple(policy["weights"][key].shape) != tuple(tensor.shape):
            return f"its weights do not fit today's {today.network.kind} network ({key})"
    return None
