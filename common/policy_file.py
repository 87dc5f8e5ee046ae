"""Policy files, the format acting needs and every role reads: write, load, versions.

A *policy file* holds the acting network's weights in float16, its config and observation shape, the
number of actions, and plain ``extra`` values (the run's config, the update count, the minute of training):
``{"format": "lakefleet-policy", "format_version": 1, "network_config", "obs_shape", "n_actions", "weights",
"extra"}``. ``load_policy`` reads it, or a learner checkpoint (``learner.checkpoint``: ``{"format_version": 1,
"learner": state, "extra"}``), whose acting weights are its moving average when it keeps one, else its online
network's. Everything in either is a tensor, a number, a string, a list or a dict, so both load with
``torch.load(..., weights_only=True)``; both are written atomically (``write_atomically``).
The shipped policies are such files (``common.pretrained``).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import torch

from common.config import saved_network_values

CHECKPOINT_FORMAT_VERSION = 1  # a learner checkpoint's ``format_version`` (``learner.checkpoint``)
POLICY_FORMAT = "lakefleet-policy"
POLICY_FORMAT_VERSION = 1


def check_plain(value: Any, where: str) -> None:
    """Refuse what ``weights_only`` loading could not read back."""
    if isinstance(value, dict):
        for key, item in value.items():
            if not isinstance(key, str | int):
                raise ValueError(f"{where}: keys must be strings or integers, got {type(key).__name__}")
            check_plain(item, f"{where}.{key}")
    elif isinstance(value, list | tuple):
        for i, item in enumerate(value):
            check_plain(item, f"{where}[{i}]")
    elif not (value is None or isinstance(value, bool | int | float | str | torch.Tensor)):
        raise ValueError(f"{where}: cannot store a {type(value).__name__} in a checkpoint "
                         "(use numbers, strings, lists, dicts or tensors)")


def write_policy(path: str | Path, network_config: dict[str, Any], obs_shape, n_actions: int,
                 weights: dict[str, torch.Tensor], extra: dict[str, Any] | None = None) -> Path:
    """Write a policy file from its parts (what ``load_policy`` returns), float16 weights, atomically."""
    extra = dict(extra or {})
    check_plain(extra, "extra")
    contents = {"format": POLICY_FORMAT, "format_version": POLICY_FORMAT_VERSION,
                "network_config": dict(network_config), "obs_shape": [int(n) for n in obs_shape],
                "n_actions": int(n_actions),
                "weights": {name: t.detach().to("cpu", torch.float16).clone() for name, t in weights.items()},
                "extra": extra}
    return write_atomically(Path(path), contents)


def load_policy(path: str | Path) -> dict[str, Any]:
    """What acting needs from a policy file or a checkpoint: ``{"network_config": dict, "obs_shape": list,
    "n_actions": int, "weights": {name: float32 tensor}, "extra": dict}``; a checkpoint's weights are its
    moving average when it holds one (``average_horizon``), else its online network's. Raises ``ValueError`` for a file
    of neither kind or one that cannot be read (truncated, corrupt)."""
    try:
        contents = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - torch raises many kinds for a damaged file
        raise ValueError(f"{path}: cannot read it as a policy or checkpoint ({type(err).__name__}: {err})") from None
    if isinstance(contents, dict) and contents.get("format") == POLICY_FORMAT:
        if contents.get("format_version") != POLICY_FORMAT_VERSION:
            raise ValueError(f"{path}: policy file format {contents.get('format_version')!r}, this version "
                             f"reads {POLICY_FORMAT_VERSION}")
        weights = {name: t.float() for name, t in contents["weights"].items()}
        return {"network_config": saved_network_values(contents["network_config"]),
                "obs_shape": list(contents["obs_shape"]),
                "n_actions": int(contents["n_actions"]), "weights": weights, "extra": dict(contents["extra"])}
    if isinstance(contents, dict) and contents.get("format_version") == CHECKPOINT_FORMAT_VERSION \
            and "learner" in contents:
        state = contents["learner"]
        return {"network_config": saved_network_values(state["network_config"]), "obs_shape": list(state["obs_shape"]),
                "n_actions": int(state["n_actions"]), "weights": state.get("averaged", state["online"]),
                "extra": {"updates": int(state["updates"]), **contents.get("extra", {})}}
    raise ValueError(f"{path}: neither a lakefleet policy file nor a checkpoint")


def write_atomically(path: Path, contents: dict[str, Any]) -> Path:
    """``torch.save`` ``contents`` to ``path`` through a temporary file in its directory, fsync'ed, then renamed
    onto it: a reader never sees half a file and a crash leaves the previous one."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(contents, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp_name, path)
    except BaseException:
        Path(tmp_name).unlink(missing_ok=True)
        raise
    # Make the rename itself durable.
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
    return path
