"""Checkpoints of the learner: one ``torch.save`` file per checkpoint, written atomically.

A checkpoint file holds ``{"format_version": 1, "learner": DQNLearner.state_dict(), "extra": {...}}``.
Everything in it is a tensor, a number, a string, a list or a dict, so it loads with
``torch.load(..., weights_only=True)`` (nothing is unpickled as an arbitrary object).

Writing: a temporary file in the same directory, flushed and fsync'ed, then ``os.replace`` onto the final
name, so a reader never sees half a checkpoint and a crash leaves the previous one intact.

Naming: ``checkpoint_path(dir, index)`` -> ``dir/checkpoint_000000123.pt``; ``latest_checkpoint`` and
``prune_checkpoints`` go by that index (an episode or update count, the caller's choice).
"""

from __future__ import annotations

import os
import re
import tempfile
from pathlib import Path
from typing import Any

import torch

from learner.update import DQNLearner

FORMAT_VERSION = 1
_NAME = re.compile(r"^checkpoint_(\d+)\.pt$")


def checkpoint_path(directory: str | Path, index: int) -> Path:
    return Path(directory) / f"checkpoint_{index:09d}.pt"


def _check_plain(value: Any, where: str) -> None:
    """Refuse what ``weights_only`` loading could not read back."""
    if isinstance(value, dict):
        for key, item in value.items():
            if not isinstance(key, str | int):
                raise ValueError(f"{where}: keys must be strings or integers, got {type(key).__name__}")
            _check_plain(item, f"{where}.{key}")
    elif isinstance(value, list | tuple):
        for i, item in enumerate(value):
            _check_plain(item, f"{where}[{i}]")
    elif not (value is None or isinstance(value, bool | int | float | str | torch.Tensor)):
        raise ValueError(f"{where}: cannot store a {type(value).__name__} in a checkpoint "
                         "(use numbers, strings, lists, dicts or tensors)")


def save_checkpoint(path: str | Path, learner: DQNLearner, extra: dict[str, Any] | None = None) -> Path:
    """Write the learner's state (and ``extra``, plain values only) to ``path`` atomically."""
    path = Path(path)
    extra = dict(extra or {})
    _check_plain(extra, "extra")
    contents = {"format_version": FORMAT_VERSION, "learner": learner.state_dict(), "extra": extra}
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


def load_checkpoint(path: str | Path, learner: DQNLearner | None = None) -> dict[str, Any]:
    """Read a checkpoint (``weights_only=True``, onto the CPU); restore ``learner`` from it when given.

    Returns the file's contents: ``{"format_version", "learner", "extra"}``. Raises ``ValueError`` when the
    file is not a checkpoint of this format or when a network parameter's shape differs from the learner's.
    """
    contents = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(contents, dict) or contents.get("format_version") != FORMAT_VERSION:
        version = contents.get("format_version") if isinstance(contents, dict) else None
        raise ValueError(f"{path}: not a lakefleet checkpoint of format {FORMAT_VERSION} "
                         f"(format {version!r})")
    if learner is not None:
        try:
            learner.load_state_dict(contents["learner"])
        except ValueError as err:
            raise ValueError(f"{path}: {err}") from None
    return contents


def list_checkpoints(directory: str | Path) -> list[Path]:
    """The checkpoints in ``directory``, oldest (lowest index) first."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in directory.iterdir() if (m := _NAME.match(p.name))]
    return [p for _, p in sorted(found)]


def latest_checkpoint(directory: str | Path) -> Path | None:
    checkpoints = list_checkpoints(directory)
    return checkpoints[-1] if checkpoints else None


def prune_checkpoints(directory: str | Path, keep: int) -> list[Path]:
    """Delete all but the ``keep`` newest checkpoints; returns the deleted paths."""
    if keep < 1:
        raise ValueError(f"keep: must be >= 1 (got {keep})")
    old = list_checkpoints(directory)[:-keep]
    for p in old:
        p.unlink(missing_ok=True)
    return old
