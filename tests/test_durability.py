"""A SIGKILL or a full disk in the middle of writing a checkpoint or a replay snapshot leaves the previous one
usable: writes go to a temporary file that is renamed over the old one only when complete.

A child process writes the same file over and over (each version numbered); the test kills it with SIGKILL
at random moments, many of them mid-write, and after each kill reads the file back with the loaders the
processes use. A full disk is a file-size limit (RLIMIT_FSIZE, SIGXFSZ ignored) below the next version's
size: the write fails, and the old file is byte for byte what it was, with no temporary file left behind.
"""

from __future__ import annotations

import hashlib
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]

CHECKPOINT_WRITER = r"""
import sys
sys.path.insert(0, {repo!r})
from common.config import LearnerConfig, NetworkConfig
from learner.checkpoint import save_checkpoint
from learner.update import DQNLearner
learner = DQNLearner(NetworkConfig(kind="ego"), LearnerConfig(), (4, 38, 58), seed=0)  # ~25 MB a checkpoint
k = {start}
while True:
    save_checkpoint({path!r}, learner, {{"version": k}})
    print(k, flush=True)
    k += 1
"""

SNAPSHOT_WRITER = r"""
import sys
import numpy as np
sys.path.insert(0, {repo!r})
from replay.service import ShardServer
from tests.test_distributed import SHAPE, small_config, transitions
from pathlib import Path
shard = ShardServer(small_config(**{{"replay.capacity": 40_000}}), 0, SHAPE, seed=0)
rng = np.random.default_rng(0)
k = 0
while True:
    shard.store.insert(transitions(500, rng, 500 * k), np.ones(500))
    shard.snapshot(Path({path!r}))
    print(shard.store.size, flush=True)
    k += 1
"""


def _kill_mid_write(code: str, rng: np.random.Generator, kills: int) -> list[int]:
    """Start the writer ``kills`` times, SIGKILL it at a random moment after its second write; returns the
    last version each run reported complete."""
    completed = []
    for _ in range(kills):
        proc = subprocess.Popen([sys.executable, "-c", code], cwd=REPO, stdout=subprocess.PIPE, text=True)
        try:
            lines = [proc.stdout.readline() for _ in range(2)]
            assert all(lines), "the writer stopped before writing twice"
            time.sleep(float(rng.uniform(0.0, 0.4)))
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=30)
            rest = proc.stdout.read().split()
            completed.append(int((rest or lines)[-1]))
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.stdout.close()
    return completed


@pytest.mark.slow
def test_sigkill_while_writing_a_checkpoint_leaves_a_usable_one(tmp_path) -> None:
    from learner.checkpoint import list_checkpoints, load_checkpoint

    path = tmp_path / "checkpoint_000000001.pt"
    rng = np.random.default_rng(0)
    for run in range(3):
        [last] = _kill_mid_write(CHECKPOINT_WRITER.format(repo=str(REPO), path=str(path), start=100 * run), rng, 1)
        version = load_checkpoint(path)["extra"]["version"]  # reads whole: never a torn file
        assert version in (last, last + 1), (version, last)  # the last reported, or one finished just before
        assert list_checkpoints(tmp_path) == [path]  # a temporary file a kill left behind is never taken for one


@pytest.mark.slow
def test_sigkill_while_writing_a_snapshot_leaves_a_usable_one(tmp_path) -> None:
    from replay.service import ShardServer
    from tests.test_distributed import SHAPE, small_config

    path = tmp_path / "shard-0.npz"
    rng = np.random.default_rng(1)
    for _ in range(3):
        [last] = _kill_mid_write(SNAPSHOT_WRITER.format(repo=str(REPO), path=str(path)), rng, 1)
        shard = ShardServer(small_config(**{"replay.capacity": 40_000}), 0, SHAPE, seed=0)
        assert shard.restore(path), "the snapshot left by the kill does not restore"
        assert shard.store.size in (last, last + 500), (shard.store.size, last)


FULL_DISK_WRITER = r"""
import resource, signal, sys
sys.path.insert(0, {repo!r})
from common.config import LearnerConfig, NetworkConfig
from learner.checkpoint import save_checkpoint
from learner.update import DQNLearner
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails (EFBIG), as on a full disk
resource.setrlimit(resource.RLIMIT_FSIZE, ({limit}, resource.RLIM_INFINITY))
learner = DQNLearner(NetworkConfig(kind="ego"), LearnerConfig(), (4, 38, 58), seed=1)
try:
    save_checkpoint({path!r}, learner, {{"version": 2}})
except (OSError, RuntimeError) as err:  # torch reports the short write as a RuntimeError
    print("refused", type(err).__name__, flush=True)
"""


def test_a_full_disk_while_writing_a_checkpoint_keeps_the_old_one(tmp_path) -> None:
    from common.config import LearnerConfig, NetworkConfig
    from learner.checkpoint import load_checkpoint, save_checkpoint
    from learner.update import DQNLearner

    path = tmp_path / "checkpoint_000000001.pt"
    small = DQNLearner(NetworkConfig(kind="ego", hidden=16), LearnerConfig(), (4, 38, 58), seed=0)
    save_checkpoint(path, small, {"version": 1})
    before = hashlib.sha256(path.read_bytes()).hexdigest()
    limit = path.stat().st_size * 2  # far below the ~25 MB of the next version
    assert limit < 20_000_000 and resource.RLIMIT_FSIZE
    out = subprocess.run([sys.executable, "-c", FULL_DISK_WRITER.format(repo=str(REPO), path=str(path),
                                                                        limit=limit)],
                         cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.stdout.startswith("refused"), out.stdout + out.stderr  # the write did fail
    assert hashlib.sha256(path.read_bytes()).hexdigest() == before  # the old file, byte for byte
    assert load_checkpoint(path)["extra"]["version"] == 1
    assert list(tmp_path.iterdir()) == [path]  # no temporary file left behind


SNAPSHOT_FULL_DISK = r"""
import resource, signal, sys
import numpy as np
sys.path.insert(0, {repo!r})
from pathlib import Path
from common.runtime.service import Rates
from replay.service import ShardServer
from tests.test_distributed import SHAPE, small_config, transitions
rates = Rates()
shard = ShardServer(small_config(**{{"replay.capacity": 40_000}}), 0, SHAPE, seed=0, rates=rates)
shard.store.insert(transitions(20_000, np.random.default_rng(0)), np.ones(20_000))
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
resource.setrlimit(resource.RLIMIT_FSIZE, ({limit}, resource.RLIM_INFINITY))
written = shard.snapshot(Path({path!r}))
print(written, rates.totals.get("snapshot_failures", 0), flush=True)
"""


def test_a_full_disk_while_writing_a_snapshot_keeps_the_old_one_and_the_shard_goes_on(tmp_path) -> None:
    from replay.service import ShardServer
    from tests.test_distributed import SHAPE, small_config, transitions

    path = tmp_path / "shard-0.npz"
    shard = ShardServer(small_config(**{"replay.capacity": 40_000}), 0, SHAPE, seed=0)
    shard.store.insert(transitions(100, np.random.default_rng(1)), np.ones(100))
    assert shard.snapshot(path)
    before = hashlib.sha256(path.read_bytes()).hexdigest()
    out = subprocess.run([sys.executable, "-c", SNAPSHOT_FULL_DISK.format(repo=str(REPO), path=str(path),
                                                                         limit=path.stat().st_size * 4)],
                         cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.stdout.split() == ["False", "1"], out.stdout + out.stderr  # refused, counted, no traceback
    assert hashlib.sha256(path.read_bytes()).hexdigest() == before
    assert list(tmp_path.iterdir()) == [path]
    restored = ShardServer(small_config(**{"replay.capacity": 40_000}), 0, SHAPE, seed=0)
    assert restored.restore(path) and restored.store.size == 100


def test_the_policy_keeper_goes_on_from_a_resumed_clock_and_keeps_what_it_kept(tmp_path):
    """A learner restarted 400 s into a run with policies every 5 minutes keeps its next policy at minute 10,
    not again at minute 5 (which would overwrite the policy kept before the crash with resumed weights)."""
    import time

    from common.config import LearnerConfig, NetworkConfig
    from learner.checkpoint import PolicyKeeper, list_policies
    from learner.update import DQNLearner

    learner = DQNLearner(NetworkConfig(kind="compact", hidden=8), LearnerConfig(), (4, 9, 9), seed=0)
    now = time.monotonic()
    fresh = PolicyKeeper(tmp_path / "fresh", 5.0, started=now)
    assert fresh.maybe_keep(learner, now + 299.0, {}) is None
    assert fresh.maybe_keep(learner, now + 300.5, {}).name == "minute-0005.0.pt"
    resumed = PolicyKeeper(tmp_path / "resumed", 5.0, started=now - 400.0)
    assert resumed.maybe_keep(learner, now + 150.0, {}) is None  # 550 s: minute 5 was kept before the crash
    assert resumed.maybe_keep(learner, now + 201.0, {}).name == "minute-0010.0.pt"
    assert [minute for minute, _ in list_policies(tmp_path / "resumed")] == [10.0]
