"""Every command's bad input, through the real ``lakefleet`` entry point: one line naming what is wrong, exit
status 2, no traceback, and nothing written or changed on disk; and the help a new user reads first (the
user's commands only, each with its line, every option with its default).

The cases run side by side (each is mostly interpreter start-up), in a scratch directory that is also their
working directory, so a default output path (``runs/...``) would show up in the before/after listing.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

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
    started = root / "started"  # a run whose learner has started: metrics.csv's header, no episode yet
    started.mkdir()
    (started / "metrics.csv").write_text("episode,wall_seconds,final_uncertainty\n")
    from common.config import LearnerConfig, NetworkConfig
    from learner.checkpoint import save_policy
    from learner.update import DQNLearner

    small = DQNLearner(NetworkConfig(kind="ego", hidden=8), LearnerConfig(), (4, 14, 12), seed=0)
    save_policy(root / "small-lake.pt", small)  # a policy of another lake size
    save_policy(root / "legacy-run.pt", _lake_sized_learner(), {"config": {"env": {"model": "legacy"}}})


def _lake_sized_learner():
    """A tiny network for the default lake (58 x 38 cells)."""
    from common.config import LearnerConfig, NetworkConfig
    from learner.update import DQNLearner

    return DQNLearner(NetworkConfig(kind="ego", hidden=8), LearnerConfig(), (4, 58, 38), seed=0)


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
    # issue 46: each refused in one line, before anything slow
    (["evaluate", "--out", "o", "--policies", "rss", "--figure-scenario", "9", "--limit", "1"], "--figure-scenario"),
    (["evaluate", "--out", "o", "--rerun", "bogus"], "--rerun: unknown mode 'bogus' (expected off, save"),
    (["compare", "a=nosuch", "--out", "c.png"], "no metrics.csv: nosuch is not a directory"),
    (["compare", "a=started", "--out", "c.png"], "has no episode yet"),
    (["view", "nosuch"], "RUN: nosuch does not exist"),
    (["evaluate", "--out", "o", "--policies", "drl:pretrained-legacy"], "trained on the legacy model"),
    (["evaluate", "--out", "o", "--policies", "drl5:pretrained", "--model", "legacy"], "trained on the gp model"),
    (["evaluate", "--out", "o", "--policies", "drl:legacy-run.pt"], "trained on the legacy model"),
    (["demo", "--policy", "drl:pretrained-legacy"], "the missions are of the gp model"),
    (["demo", "--mission", "-1"], "argument --mission: must be >= 0"),
    (["demo", "--seed", "3"], "unrecognized arguments: --seed"),  # renamed --mission
    (["up", "--seed", "-1"], "argument --seed: must be >= 0"),
    (["up", "--join", "tcp/127.0.0.1:7447", "--seed", "3"], "--seed: a joining host"),
    (["train", "--local", "--seed", "x"], "argument --seed: expected an integer"),
]
ARGPARSE = ("unrecognized arguments", "invalid choice", "argument --", "the following arguments are required")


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
        if lines and not (lines[-1].startswith("lakefleet") and ": error: " in lines[-1]):
            problems.append("no `lakefleet...: error:` prefix")
        if "recording.py" in stderr or "site-packages" in stderr:
            problems.append("a source path")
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
                             "--figure-scenario", "0", "--quiet"], cwd=tmp_path, capture_output=True, text=True,
                            timeout=240, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "o" / "summary.csv").is_file()
    assert (tmp_path / "o" / "paths.png").is_file()  # the figure's mission is among those played


# ----------------------------------------------------------------------------------------------------------
# the help: what a new user reads first


def _help(argv: list[str], capsys) -> str:
    from deploy.cli import main

    try:
        main([*argv, "--help"])
    except SystemExit as done:
        assert done.code == 0
    return capsys.readouterr().out


def _commands(parser: argparse.ArgumentParser, prefix: tuple[str, ...] = ()):
    """``(words, parser)`` of every command and nested command of ``parser``, the roles left out."""
    from deploy.cli import ROLE_MAINS

    yield prefix, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, child in action.choices.items():
                if name not in ROLE_MAINS:
                    yield from _commands(child, (*prefix, name))


def test_top_level_help_lists_the_users_commands_each_with_a_line_and_no_internal_role(capsys) -> None:
    from deploy.cli import ROLE_MAINS, build_parser

    text = _help([], capsys)
    assert "``" not in text and "`" not in text.split("commands:")[0]  # a plain description, no RST
    listed = re.findall(r"^ {4}(\S+) +\S", text, flags=re.MULTILINE)
    commands = build_parser().commands
    assert listed == list(commands) and {"demo", "up", "evaluate", "view"} <= set(listed)
    assert "{" + ",".join(commands) + "}" in text  # the usage line's metavar names the same commands
    for role in ROLE_MAINS:
        assert not re.search(rf"[{{,]{role}[,}}]|^ {{4}}{role} ", text, flags=re.MULTILINE), role
    for words, parser in _commands(build_parser()):  # every command's help starts with its one line
        if words:
            assert parser.description and "\n" not in parser.description, words


def test_the_internal_roles_still_run_and_take_their_own_help(capsys) -> None:
    """``up``'s supervisord config starts ``python -m deploy.cli actor ...``: hidden from the help, not gone."""
    for role, option in (("actor", "--id"), ("replay", "--shard"), ("learner", "--run-dir")):
        assert option in _help([role], capsys), role


def test_every_option_of_every_command_shows_its_default() -> None:
    from deploy.cli import build_parser

    missing = []
    for words, parser in _commands(build_parser()):
        formatter = parser.formatter_class(prog="lakefleet")
        for action in parser._actions:
            if not action.option_strings or action.required or action.default is argparse.SUPPRESS:
                continue  # positionals, required options, --help, --version
            text = formatter._expand_help(action) if action.help else ""
            if "(default: " not in text:
                missing.append(f"lakefleet {' '.join(words)} {action.option_strings[-1]}: {text!r}")
    assert not missing, "\n".join(missing)


def test_help_shows_defaults_and_the_policy_and_mission_forms(capsys) -> None:
    demo = _help(["demo"], capsys)
    assert "--agents N" in demo and "boats in the fleet (default: 4)" in demo
    assert "(default: ypacarai_58x38)" in demo and "--mission K" in demo and "--seed" not in demo
    evaluate = " ".join(_help(["evaluate"], capsys).split())  # (unwrapped)
    assert "(default: 1)" in evaluate and "(default: 100)" in evaluate and "(default: off)" in evaluate
    for form in ("drlH:", "drl:pretrained ", "drl:pretrained-legacy", "drl:PATH", "rh10", "saN", "lawnmower"):
        assert form in evaluate, form
    assert "validation" in evaluate and "default (the 10 shipped" in evaluate
    assert "common/runtime" not in evaluate  # the --rerun help names no source file
    assert "drlH:" in " ".join(demo.split()) and "drl:pretrained " in " ".join(demo.split())
    for command in ("up", "train"):
        text = " ".join(_help([command], capsys).split())
        assert "--set KEY=VALUE override a setting" in text and "--seed N the run's random seed" in text
        assert "the same as --set seed=N (default: 0" in text
    assert "validation" in " ".join(_help(["floor", "show"], capsys).split())


def test_seed_is_the_runs_seed_setting(monkeypatch) -> None:
    """``--seed N`` is ``--set seed=N`` for ``up`` and ``train``; ``demo --mission K`` picks the first mission."""
    import types

    import deploy.up
    from deploy.cli import build_parser, main
    from deploy.up import resolve_config

    seen = {}
    monkeypatch.setattr(deploy.up, "up", lambda args: seen.setdefault("up", args) and 0)
    assert main(["up", "--seed", "7", "--device", "cpu", "--set", "lakes=2", "--duration", "1"]) == 0
    config = resolve_config(seen["up"])
    assert (config.seed, config.lakes) == (7, 2)
    assert resolve_config(build_parser().parse_args(["up", "--device", "cpu"])).seed == 0  # positive control

    class Trainer:  # train --local up to the trainer, which is not built
        def __init__(self, config, out, **kwargs):
            seen["train"] = config
            raise SystemExit(0)

    monkeypatch.setitem(sys.modules, "deploy.local", types.SimpleNamespace(LocalTrainer=Trainer,
                                                                           configure_threads=lambda n: None))
    with pytest.raises(SystemExit):
        main(["train", "--local", "--seed", "11", "--out", "unused"])
    assert seen["train"].seed == 11
    assert build_parser().parse_args(["demo", "--mission", "3"]).mission == 3


def test_the_refused_inputs_positive_controls(tmp_path, capsys) -> None:
    """What the bad inputs above get wrong, done right, passes the same checks."""
    from deploy.cli import build_parser, main

    parser = build_parser()
    for mode in ("off", "save", "serve=9000", "spawn"):
        assert parser.parse_args(["evaluate", "--out", "o", "--rerun", mode]).rerun == mode
    run = tmp_path / "run"
    (run / "rerun").mkdir(parents=True)
    (run / "rerun" / "actor-0.rrd").write_bytes(b"")
    assert main(["view", str(run), "--print"]) == 0 and "actor-0.rrd" in capsys.readouterr().out
    (run / "metrics.csv").write_text("episode,wall_seconds,final_uncertainty\n0,10.0,0.5\n1,400.0,0.4\n")
    assert main(["compare", f"a={run}", "--out", str(tmp_path / "c.png")]) == 0
    assert (tmp_path / "c.png").is_file()


def test_a_policy_is_refused_on_missions_of_the_other_model_and_taken_on_its_own(tmp_path) -> None:
    from common.config import EnvSettings
    from evaluation.policies import check_policy_model, make_policy
    from learner.checkpoint import save_policy

    check_policy_model("pretrained", "gp")  # the shipped ones on their own model: passed without loading them
    check_policy_model("pretrained-legacy", "legacy")
    with pytest.raises(ValueError, match="trained on the gp model, the missions are of the legacy model"):
        check_policy_model("pretrained", "legacy")
    learner = _lake_sized_learner()
    for model in ("gp", "legacy"):
        path = save_policy(tmp_path / f"{model}.pt", learner, {"config": {"env": {"model": model}}})
        assert make_policy(f"drl:{path}", EnvSettings(model=model)).path == str(path)
        other = "legacy" if model == "gp" else "gp"
        with pytest.raises(ValueError, match=f"drl:{path}: the network was trained on the {model} model"):
            make_policy(f"drl:{path}", EnvSettings(model=other))
    bare = save_policy(tmp_path / "bare.pt", learner)  # a file that records no lake settings: taken on either
    assert make_policy(f"drl:{bare}", EnvSettings(model="legacy")).path == str(bare)
