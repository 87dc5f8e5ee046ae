"""Checkpoints of the learner: one ``torch.save`` file per checkpoint, written atomically.

A checkpoint file holds ``{"format_version": 1, "learner": DQNLearner.state_dict(), "extra": {...}}``.
Everything in it is a tensor, a number, a string, a list or a dict, so it loads with
``torch.load(..., weights_only=True)`` (nothing is unpickled as an arbitrary object).

Writing: a temporary file in the same directory, flushed and fsync'ed, then ``os.replace`` onto the final
name, so a reader never sees half a checkpoint and a crash leaves the previous one intact.

Naming: ``checkpoint_path(dir, index)`` -> ``dir/checkpoint_000000123.pt``; ``latest_checkpoint`` and
``prune_checkpoints`` go by that index (an episode or update count, the caller's choice).

A *policy file* (``save_policy``; its format, ``write_policy`` and ``load_policy``: ``common.policy_file``) is what
acting needs and nothing else: the acting
network's weights (the moving average of the online ones, ``learner.average_horizon``, or with 0 the online
ones) in float16, its config and
observation shape, and plain ``extra`` values (the run's config, the update count, the minute of training).
About 3 MB for the ``ego`` network, against ~25 MB for a checkpoint (two networks and Adam's moments in
float32). Runs keep one every ``keep_every_minutes`` in ``RUN/policies/minute-MMM.pt`` (the learning curve,
``lakefleet bench learning``); the shipped pretrained policies are such files. ``load_policy`` reads either kind.
"""

from __future__ import annotations

import dataclasses
import re
import time
from pathlib import Path
from typing import Any

import torch

from common.policy_file import CHECKPOINT_FORMAT_VERSION, check_plain, write_atomically, write_policy
from learner.update import DQNLearner

FORMAT_VERSION = CHECKPOINT_FORMAT_VERSION
_NAME = re.compile(r"^checkpoint_(\d+)\.pt$")


def checkpoint_path(directory: str | Path, index: int) -> Path:
    return Path(directory) / f"checkpoint_{index:09d}.pt"


def save_checkpoint(path: str | Path, learner: DQNLearner, extra: dict[str, Any] | None = None) -> Path:
    """Write the learner's state (and ``extra``, plain values only) to ``path`` atomically."""
    extra = dict(extra or {})
    check_plain(extra, "extra")
    return write_atomically(Path(path), {"format_version": FORMAT_VERSION, "learner": learner.state_dict(),
                                          "extra": extra})


def save_policy(path: str | Path, learner: DQNLearner, extra: dict[str, Any] | None = None,
                network: torch.nn.Module | None = None) -> Path:
    """Write one of the learner's networks as a policy file (float16 weights), atomically: ``network``, by
    default ``policy_network()`` (the moving average when ``average_horizon`` is set, else the online one)."""
    network = learner.policy_network() if network is None else network
    return write_policy(path, dataclasses.asdict(learner.network_config), learner.obs_shape, learner.n_actions,
                        network.state_dict(), extra)


def load_checkpoint(path: str | Path, learner: DQNLearner | None = None) -> dict[str, Any]:
    """Read a checkpoint (``weights_only=True``, onto the CPU); restore ``learner`` from it when given.

    Returns the file's contents: ``{"format_version", "learner", "extra"}``. Raises ``ValueError`` when the
    file is not a checkpoint of this format or when a network parameter's shape differs from the learner's.
    """
    try:
        contents = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - torch raises many kinds for a truncated or corrupt file
        raise ValueError(f"{path}: cannot read it as a checkpoint ({type(err).__name__}: {err})") from None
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


def load_newest_valid(directory: str | Path, learner: DQNLearner) -> tuple[Path | None, dict[str, Any] | None,
                                                                           list[tuple[Path, str]]]:
    """Restore ``learner`` from the newest checkpoint in ``directory`` that reads and fits, skipping damaged
    ones (truncated by a kill mid-write, corrupt, another network's). Returns ``(path, contents, skipped)``
    with ``skipped`` the newer files passed over and why; ``(None, None, skipped)`` when none is usable, in
    which case ``learner`` may hold part of a failed load and should be rebuilt."""
    skipped: list[tuple[Path, str]] = []
    for path in reversed(list_checkpoints(directory)):
        try:
            contents = load_checkpoint(path, learner)
        except (ValueError, KeyError, RuntimeError) as err:
            skipped.append((path, str(err)))
            continue
        return path, contents, skipped
    return None, None, skipped


class PolicyKeeper:
    """Writes ``directory/minute-MMM.pt`` (a policy file) each time another ``every_minutes`` of training
    have passed; ``maybe_keep`` is cheap to call after every update. With a moving average on, that file holds
    the average and ``minute-MMM-online.pt`` beside it the online weights (``list_policies`` skips those)."""

    def __init__(self, directory: str | Path, every_minutes: float, started: float) -> None:
        self.directory = Path(directory)
        self.every_s = 60.0 * every_minutes
        self.started = started  # time.monotonic() when training started (earlier than now for a resumed run)
        # a resumed run keeps its next policy at the next multiple, not again at those it kept before
        self.kept = int(max(0.0, time.monotonic() - started) // self.every_s) if self.every_s > 0 else 0

    def maybe_keep(self, learner: DQNLearner, now: float, extra: dict[str, Any]) -> Path | None:
        if self.every_s <= 0 or now - self.started < (self.kept + 1) * self.every_s:
            return None
        self.kept = int((now - self.started) // self.every_s)
        minute = self.kept * self.every_s / 60.0
        path = self.directory / f"minute-{minute:06.1f}.pt"
        values = {**extra, "minute": minute, "updates": learner.updates}
        if learner.averaged is not None:  # the online weights beside the average, to measure one against the other
            save_policy(self.directory / f"minute-{minute:06.1f}-online.pt", learner, values, learner.online)
        return save_policy(path, learner, values)


def list_policies(directory: str | Path) -> list[tuple[float, Path]]:
    """``(minute, path)`` of the kept policies in ``directory``, in order."""
    found = []
    for p in Path(directory).glob("minute-*.pt"):
        try:
            found.append((float(p.stem.split("-", 1)[1]), p))
        except ValueError:
            continue
    return sorted(found)


def checkpoint_index(path: str | Path) -> int:
    """The index in a checkpoint's name (``checkpoint_000000123.pt`` -> 123); ``ValueError`` otherwise."""
    match = _NAME.match(Path(path).name)
    if match is None:
        raise ValueError(f"{path}: not a checkpoint name (checkpoint_<index>.pt)")
    return int(match.group(1))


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
