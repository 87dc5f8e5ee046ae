"""Every command's bad input, through the real ``lakefleet`` entry point: one line naming what is wrong, exit
status 2, no traceback, and nothing written or changed on disk.

The cases run side by side (each is mostly interpreter start-up), in a scratch directory that is also their
working directory, so a default output path (``runs/...``) would show up in the before/after listing.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _entry_point() -> list[str]:
    script = Path(sys.executable).parent / "lakefleet"
    return [str(script)] if script.exists() else [sys.executable, "-m", "deploy.cli"]


def _fixtures(root: Path) -> None:
    """The bad inputs: files of every kind that a command reads, each wrong in one way."""
    (root / "bad.toml").write_text("learner = [1, \n")
    (root / "badvalue.toml").write_text("[replay]\nalpha = 2.0\n")
    (root / "cell3.json").write_text(json.dumps({"scenarios": [{"start": [[5, 5, 1]] * 4, "ground_truth_seed": 1}]}))
    (root / "frac.json").write_text(json.dumps({"scenarios": [{"start": [[1.5, 2]] * 4, "ground_truth_seed": 1}]}))
    (root / "notobj.json").write_text(json.dumps([1, 2]))
    (root / "mission.json").write_text(json.dumps({"scenarios": [5]}))
    (root / "garbage.pt").write_bytes(b"this is not a checkpoint")
    (root / "emptydir").mkdir()
    run = root / "run"  # a real run directory's shape: config.toml, a metrics.csv missing a column
    run.mkdir()
    (run / "config.toml").write_text("")
    (run / "metrics.csv").write_text("episode,reward\n0,1.0\n")
    from common.config import LearnerConfig, NetworkConfig
    from learner.checkpoint import save_policy
    from learner.update import DQNLearner

    small = DQNLearner(NetworkConfig(kind="ego", hidden=8), LearnerConfig(), (4, 14, 12), seed=0)
    save_policy(root / "small-lake.pt", small)  # a policy of another lake size


# (arguments, what stderr must name); argparse's own errors print a usage line above theirs
CASES: list[tuple[list[str], str]] = [
    (["up", "--config", "bad.toml", "--duration", "1"], "bad.toml"),
    (["up", "--config", "nofile.toml", "--duration", "1"], "nofile.toml"),
    (["up", "--config", "badvalue.toml", "--duration", "1"], "replay.alpha"),
    (["up", "--shards", "0", "--duration", "1"], "replay.shards"),
    (["up", "--set", "foo", "--duration", "1"], "expected key=value"),
    (["up", "--resume", "emptydir"], "emptydir has no config.toml"),
    (["up", "--bogus-flag"], "unrecognized arguments: --bogus-flag"),
    (["bench", "env", "--reference", "emptydir"], "is not a checkout of derpberk/MultiAgentEntropyDRL"),
    (["bench", "agent", "--reference", "emptydir"], "only `lakefleet bench env`"),
    (["up", "--listen", "tcp/10.213.9.9:7447", "--duration", "1"], "--auth-file"),  # another host, no password
    (["up", "--join", "10.213.9.9:7447"], "--join: expected a zenoh TCP endpoint"),
    (["up", "--join", "tcp/127.0.0.1:7447", "--set", "lakes=2"], "--set: a joining host takes"),
    (["up", "--join", "tcp/127.0.0.1:7447", "--auth-file", "nofile"], "nofile"),
    (["train", "--local", "--set", "learner.gamma=2"], "learner.gamma"),
    (["train", "--local", "--config", "bad.toml"], "bad.toml"),
    (["evaluate", "--out", "o", "--scenarios", "cell3.json"], "scenarios[0].start"),
    (["evaluate", "--out", "o", "--scenarios", "frac.json"], "scenarios[0].start"),
    (["evaluate", "--out", "o", "--scenarios", "notobj.json"], "JSON object"),
    (["evaluate", "--out", "o", "--scenarios", "mission.json"], "scenarios[0]"),
    (["evaluate", "--out", "o", "--scenarios", "nofile.json"], "nofile.json"),
    (["evaluate", "--out", "o", "--policies", "drl:garbage.pt"], "garbage.pt"),
    (["evaluate", "--out", "o", "--policies", "drl:small-lake.pt"], "14x12 lake"),
    (["evaluate", "--out", "o", "--policies", "rss,nosuch"], "unknown policy 'nosuch'"),
    (["evaluate", "--out", "o", "--workers", "0"], "workers"),
    (["status", "nosuch"], "nosuch does not exist"),
    (["status", "emptydir"], "not a run directory"),
    (["view", "emptydir"], "no Rerun recording"),
    (["compare", "a=emptydir", "--out", "c.png"], "no metrics.csv"),
    (["compare", "a=run", "--out", "c.png"], "'wall_seconds'"),
    (["bench", "nosuch"], "invalid choice: 'nosuch'"),
    (["demo", "--agents", "0"], "n_agents"),
    (["demo", "--map", "nosuch"], "map: 'nosuch'"),
    (["demo", "--policy", "nosuch"], "unknown policy 'nosuch'"),
    (["actor", "--run-dir", "emptydir", "--id", "0"], "not a run directory"),
    (["replay", "--run-dir", "emptydir", "--shard", "0"], "not a run directory"),
    (["learner", "--run-dir", "emptydir"], "not a run directory"),
    (["replay", "--run-dir", "run", "--shard", "5"], "--shard: must be in [0, 2)"),
    (["learner", "--run-dir", "run", "--set", "learner.lr=-1"], "learner.lr"),
    (["nosuchcommand"], "invalid choice: 'nosuchcommand'"),
]
ARGPARSE = ("unrecognized arguments", "invalid choice")


def _listing(root: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(root.rglob("*"))}


def test_every_command_refuses_bad_input_in_one_line_and_writes_nothing(tmp_path) -> None:
    root = tmp_path / "work"
    root.mkdir()
    _fixtures(root)
    before = _listing(root)
    env = {**os.environ, "PYTHONPATH": str(REPO), "COLUMNS": "200"}
    procs = [subprocess.Popen([*_entry_point(), *args], cwd=root, env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for args, _ in CASES]
    failures = []
    for (args, expected), proc in zip(CASES, procs, strict=True):
        try:
            _, stderr = proc.communicate(timeout=240)
        except subprocess.TimeoutExpired:
            proc.kill()
            failures.append(f"{args}: still running (a bad input must stop it)")
            continue
        lines = stderr.strip().splitlines()
        problems = []
        if proc.returncode != 2:
            problems.append(f"exit status {proc.returncode}")
        if "Traceback" in stderr:
            problems.append("a traceback")
        if not lines or expected not in lines[-1]:
            problems.append(f"last line does not name {expected!r}")
        if lines and not any(word in stderr for word in ARGPARSE) and len(lines) != 1:
            problems.append(f"{len(lines)} lines")
        if problems:
            failures.append(f"{args}: {', '.join(problems)}: {stderr[-600:]!r}")
    assert not failures, "\n".join(failures)
    after = _listing(root)
    assert after == before, sorted(set(after) ^ set(before)) or "a file changed"


def test_the_positive_control_a_good_command_does_write(tmp_path) -> None:
    """The same harness sees a command that works: exit 0 and its output on disk."""
    result = subprocess.run([*_entry_point(), "evaluate", "--out", "o", "--policies", "rss", "--limit", "1",
                             "--quiet"], cwd=tmp_path, capture_output=True, text=True, timeout=240,
                            env={**os.environ, "PYTHONPATH": str(REPO)})
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "o" / "summary.csv").is_file()
