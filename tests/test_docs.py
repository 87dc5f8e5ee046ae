"""The documentation holds what it shows.

- ``docs/configuration.md`` is what ``lakefleet config docs`` writes from the settings dataclasses, and that
  page names every setting with its default.
- Every command in a fenced ``bash`` block of the Markdown files parses against the real ``lakefleet`` parser
  (a role's against its own), every ``make X`` names a Makefile target and every ``python -m M`` a module
  that exists; the quick ones (``--help``, ``config``) also run.
- Every relative link and image of the Markdown files points at a file of the checkout (not one git
  ignores), and a ``#anchor`` at a heading of its page.

Each checker has a positive control: a wrong flag, a missing target, a broken link are reported.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import difflib
import functools
import importlib
import importlib.util
import io
import math
import os
import re
import shlex
import subprocess
import sys
import typing
from pathlib import Path
from typing import Any
from unittest import mock
from urllib.parse import unquote

import pytest

REPO = Path(__file__).resolve().parents[1]
SKIPPED_DIRS = {".venv", "venv", "runs", "build", "node_modules", "__pycache__"}


def markdown_files() -> list[Path]:
    """The checkout's Markdown files, outside hidden, virtual-environment, build and run directories."""
    found = []
    for root, dirs, files in os.walk(REPO):
        dirs[:] = [d for d in dirs if not d.startswith(".") and d not in SKIPPED_DIRS and not d.endswith(".egg-info")]
        found += [Path(root) / name for name in files if name.endswith(".md")]
    return sorted(found)


def _where(path: Path, line: int) -> str:
    return f"{path.relative_to(REPO) if path.is_absolute() else path}:{line}"


# ----------------------------------------------------------------------------------------------------------
# docs/configuration.md


def test_configuration_page_is_what_the_command_writes() -> None:
    from deploy.config_docs import COMMAND, DEFAULT_OUT, render_configuration

    expected = render_configuration()
    current = DEFAULT_OUT.read_text(encoding="utf-8") if DEFAULT_OUT.is_file() else ""
    if current != expected:
        diff = "".join(list(difflib.unified_diff(current.splitlines(True), expected.splitlines(True),
                                                 "docs/configuration.md", "render_configuration()", n=0))[:40])
        pytest.fail(f"docs/configuration.md is out of date with common/config.py: run `{COMMAND}`\n{diff}")


def _settings() -> list[tuple[str, type, Any, str]]:
    """``(key, type, default, class)`` of every setting, walked from ``TrainConfig`` here, not by the generator."""
    from common.config import TrainConfig

    out = []
    hints = typing.get_type_hints(TrainConfig)
    for f in dataclasses.fields(TrainConfig):
        if dataclasses.is_dataclass(hints[f.name]):
            cls = hints[f.name]
            sub = typing.get_type_hints(cls)
            out += [(f"{f.name}.{g.name}", sub[g.name], getattr(cls(), g.name), cls.__name__)
                    for g in dataclasses.fields(cls)]
        else:
            out.append((f.name, hints[f.name], getattr(TrainConfig(), f.name), "TrainConfig"))
    return out



def _rows(page: str) -> dict[str, list[str]]:
    rows = {}
    for line in page.splitlines():
        m = re.match(r"\| `([\w.]+)` \|(.*)\|$", line)
        if m:
            rows[m.group(1)] = [cell.strip() for cell in re.split(r"(?<!\\)\|", m.group(2))]
    return rows


def test_configuration_page_names_every_setting_with_its_type_default_and_meaning() -> None:
    from common.config import parse_value
    from deploy.config_docs import render_configuration

    rows = _rows(render_configuration())
    settings = _settings()
    assert len(settings) > 60  # the walk found the nested tables
    problems = []
    for key, hint, default, cls in settings:
        if key not in rows:
            problems.append(f"{key} ({cls}): no row")
            continue
        type_name, default_cell, meaning = rows[key][0], rows[key][1], rows[key][2]
        if type_name != hint.__name__:
            problems.append(f"{key}: type {type_name!r}, the field's is {hint.__name__}")
        written = parse_value(default_cell.strip("`"))
        if isinstance(default, float):
            same = isinstance(written, float) and math.isclose(written, default, rel_tol=1e-12)
        else:
            same = type(written) is type(default) and written == default
        if not same:
            problems.append(f"{key}: default {default_cell} reads back as {written!r}, the field's is {default!r}")
        if not meaning:
            problems.append(f"{key} ({cls}): no meaning (add a comment beside the field in common/config.py)")
    assert set(rows) == {key for key, *_ in settings}, "rows for settings that do not exist"
    assert not problems, "\n".join(problems)


def test_field_comments_take_the_block_above_and_the_end_of_line(tmp_path: Path, monkeypatch) -> None:
    """The comment parser on a module written here: blank lines and code end a block; a field's own comment
    follows the block above it; a multi-line default keeps its comments."""
    (tmp_path / "docs_probe_settings.py").write_text(
        "import dataclasses\n\n\n"
        "@dataclasses.dataclass(frozen=True)\n"
        "class Probe:\n"
        '    """A probe."""\n\n'
        "    # not about a (a blank line follows)\n\n"
        "    a: int = 1\n"
        "    # about b,\n"
        "    # two lines\n"
        "    b: float = 2.0  # and its own\n"
        "    c: str = 'x'  # only its own\n"
        "    d: tuple = (1,\n"
        "                2)  # on the last line\n"
        "    e: bool = True\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    from deploy.config_docs import field_comments

    probe = importlib.import_module("docs_probe_settings")
    assert field_comments(probe.Probe) == {"a": "", "b": "about b, two lines and its own", "c": "only its own",
                                           "d": "on the last line", "e": ""}


def test_config_command_checks_the_page(tmp_path: Path) -> None:
    from deploy.cli import main

    stale = tmp_path / "configuration.md"
    stale.write_text("# old\n")
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()) as err:
        assert main(["config", "docs", "--out", str(stale), "--check"]) == 1
    assert "lakefleet config docs" in err.getvalue()
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(["config", "docs", "--out", str(stale)]) == 0
        assert main(["config", "docs", "--out", str(stale), "--check"]) == 0


# ----------------------------------------------------------------------------------------------------------
# Commands in fenced bash blocks

FENCE = re.compile(r"^ {0,3}(`{3,}|~{3,})\s*([^`\s]*)")
SHELL_LANGUAGES = {"bash", "sh", "shell", "console", "zsh"}
PLACEHOLDER = re.compile(r"<[A-Za-z][^<>\s]*>")  # runs/up-<time>, <run>
REDIRECT = re.compile(r"(?:(?<=\s)|^)\d?(?:&?>>?|<)(?:&\d|\s*[^\s&|;<>]+)")
SEPARATOR = set("();<>|&")
PREFIX_WORDS = {"do", "then", "else", "elif", "if", "while", "until", "!", "time", "nohup", "exec", "{"}


def fenced_blocks(text: str) -> list[tuple[str, list[tuple[int, str]]]]:
    """``(language, [(line number, line)])`` of every fenced code block."""
    blocks, lines = [], text.splitlines()
    k = 0
    while k < len(lines):
        m = FENCE.match(lines[k])
        if not m:
            k += 1
            continue
        fence, language, body = m.group(1), m.group(2).lower(), []
        k += 1
        while k < len(lines) and not re.match(rf"^ {{0,3}}{re.escape(fence[0])}{{{len(fence)},}}\s*$", lines[k]):
            body.append((k + 1, lines[k]))
            k += 1
        blocks.append((language, body))
        k += 1
    return blocks


def _logical_lines(body: list[tuple[int, str]]) -> list[tuple[int, str]]:
    """Backslash continuations joined; a ``$ `` prompt dropped."""
    out, buf, start = [], "", None
    for number, line in body:
        start = number if start is None else start
        stripped = line.rstrip()
        if stripped.endswith("\\"):
            buf += stripped[:-1] + " "
            continue
        out.append((start, buf + line))
        buf, start = "", None
    if start is not None:
        out.append((start, buf))
    return [(n, re.sub(r"^\s*\$\s+", "", line)) for n, line in out]


def _expand(word: str, variables: dict[str, str]) -> list[str]:
    m = re.fullmatch(r"\$\{?(\w+)\}?", word)
    if m:  # unquoted: split into words
        return variables.get(m.group(1), "1").split()
    return [re.sub(r"\$\{?(\w+)\}?", lambda v: variables.get(v.group(1), "1"), word)]


def _without_comment(line: str) -> str:
    """``line`` up to a ``#`` that starts a shell comment (at a word's start, outside quotes)."""
    quote, k = "", 0
    while k < len(line):
        ch = line[k]
        if ch == "\\" and quote != "'":
            k += 2
            continue
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and (k == 0 or line[k - 1].isspace()):
            return line[:k]
        k += 1
    return line


def shell_commands(body: list[tuple[int, str]], variables: dict[str, str] | None = None
                   ) -> list[tuple[int, list[str] | str]]:
    """Each simple command of a block as ``(line, words)``, split on ``&&``, ``||``, ``;``, ``|`` and ``&``,
    comments, redirections, ``...`` and ``VAR=`` prefixes dropped, ``$VAR`` expanded from the assignments
    seen so far (``variables``: a page's blocks share one shell; ``for VAR in FIRST ...`` sets VAR; an unknown
    one reads as ``1``), ``<placeholder>`` read as a word. A line the shell could not read gives
    ``(line, message)``."""
    commands: list[tuple[int, list[str] | str]] = []
    variables = {} if variables is None else variables
    for number, line in _logical_lines(body):
        text = REDIRECT.sub(" ", PLACEHOLDER.sub("X", _without_comment(line)))
        lexer = shlex.shlex(text, posix=True, punctuation_chars=True)
        lexer.whitespace_split, lexer.commenters = True, ""
        try:
            tokens = list(lexer)
        except ValueError as err:
            commands.append((number, f"the shell cannot read it ({err})"))
            continue
        current: list[str] = []
        for tok in [*tokens, ";"]:
            if tok and set(tok) <= SEPARATOR:
                words = current
                current = []
                while words and words[0] in PREFIX_WORDS:
                    words = words[1:]
                if words[:1] in (["export"], ["local"]):
                    words = words[1:]
                    if not all("=" in w for w in words):
                        continue
                if words[:1] == ["for"] and len(words) >= 4 and words[2] == "in":
                    variables[words[1]] = words[3]
                    continue
                while words and re.match(r"^[A-Za-z_]\w*=", words[0]):
                    name, _, value = words[0].partition("=")
                    words = words[1:]
                    if not words:  # an assignment alone: a variable of the block
                        variables[name] = value
                words = [w for word in words for w in _expand(word, variables) if w not in ("...", "…")]
                if words:
                    commands.append((number, words))
            else:
                current.append(tok)
    return commands


@functools.cache
def _parser() -> argparse.ArgumentParser:
    from deploy.cli import build_parser

    return build_parser()


@functools.cache
def make_targets() -> frozenset[str]:
    targets = set()
    for line in (REPO / "Makefile").read_text().splitlines():
        m = re.match(r"^([A-Za-z0-9_./%-][^:=#\s]*(?:\s+[^:=#\s]+)*)\s*::?(?!=)", line)
        if m and not line.startswith("\t"):
            targets.update(t for t in m.group(1).split() if not t.startswith("."))
    return frozenset(targets)


class _ParsedError(Exception):
    """Raised in place of running a role once its arguments have parsed."""


def _parse(parse: typing.Callable[[], object]) -> str | None:
    """None if ``parse`` parses (or prints help), else argparse's message."""
    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        try:
            parse()
        except _ParsedError:
            return None
        except SystemExit as exit_:
            if exit_.code in (0, None):
                return None
            lines = [line for line in err.getvalue().splitlines() if line.strip()]
            return lines[-1] if lines else f"exit status {exit_.code}"
    return None


def check_cli(argv: list[str]) -> str | None:
    """``lakefleet ARGV`` parsed, not run: None, or why the parser refuses it."""
    from deploy.cli import ROLE_MAINS

    if argv and argv[0] in ROLE_MAINS:  # a role parses its own arguments in its main()
        module = importlib.import_module(ROLE_MAINS[argv[0]])
        original = argparse.ArgumentParser.parse_args

        def parse_only(self, args=None, namespace=None):
            original(self, args, namespace)
            raise _ParsedError

        def run_role() -> None:
            module.main(argv[1:])
            pytest.fail(f"lakefleet {argv[0]}: main() returned without parsing its arguments")

        with mock.patch.object(argparse.ArgumentParser, "parse_args", parse_only):
            return _parse(run_role)
    parsed: dict[str, argparse.Namespace] = {}
    problem = _parse(lambda: parsed.setdefault("args", _parser().parse_args(argv)))
    return problem or ("args" in parsed and _check_settings(parsed["args"])) or None


def _check_settings(args: argparse.Namespace) -> str | None:
    """The ``--set`` settings of a parsed command (over its ``--config``, where that is a file of the
    checkout) resolved as the command would: a renamed or refused setting is a problem."""
    from common.config import TrainConfig, load_config, parse_overrides

    if not getattr(args, "set", None):
        return None
    config = getattr(args, "config", None)
    path = REPO / config if config and (REPO / config).is_file() else None
    try:
        load_config(TrainConfig, path, parse_overrides(args.set))
    except ValueError as err:
        return f"--set: {err}"
    return None


def check_command(words: list[str]) -> tuple[str, str | None]:
    """``(kind, problem)``: kind "lakefleet", "make", "module" or "" (not a command this test checks)."""
    program = Path(words[0]).name
    if program == "lakefleet":
        return "lakefleet", check_cli(words[1:])
    if re.fullmatch(r"python(3(\.\d+)?)?", program) and "-m" in words:
        k = words.index("-m")
        if k + 1 >= len(words):
            return "module", "-m without a module"
        module, rest = words[k + 1], words[k + 2:]
        if module == "deploy.cli":
            return "lakefleet", check_cli(rest)
        try:
            spec = importlib.util.find_spec(module)
            if spec is not None and spec.submodule_search_locations is not None:  # a package runs its __main__
                spec = importlib.util.find_spec(f"{module}.__main__")
        except (ImportError, ValueError):
            spec = None
        return "module", None if spec is not None else f"no module {module} to run with python -m"
    if program == "make":
        wanted = [w for w in words[1:] if not w.startswith("-") and "=" not in w]
        missing = [t for t in wanted if t not in make_targets()]
        return "make", f"no target {', '.join(missing)} in the Makefile" if missing else None
    return "", None


def check_markdown_commands(text: str, where: str) -> tuple[list[str], list[list[str]]]:
    """``(problems, lakefleet commands)`` of the shell blocks of one Markdown text."""
    problems, commands, variables = [], [], {}
    for language, body in fenced_blocks(text):
        if language not in SHELL_LANGUAGES:
            continue
        for number, words in shell_commands(body, variables):
            if isinstance(words, str):
                problems.append(f"{where}:{number}: {words}")
                continue
            kind, problem = check_command(words)
            if problem:
                problems.append(f"{where}:{number}: `{shlex.join(words)}`: {problem}")
            if kind == "lakefleet":
                commands.append(words)
    return problems, commands


@functools.cache
def _all_commands() -> tuple[tuple[str, ...], tuple[tuple[str, ...], ...]]:
    problems, commands = [], []
    for path in markdown_files():
        found, lakefleet = check_markdown_commands(path.read_text(encoding="utf-8"), str(path.relative_to(REPO)))
        problems += found
        commands += lakefleet
    return tuple(problems), tuple(tuple(c) for c in commands)


def test_every_documented_command_parses() -> None:
    problems, commands = _all_commands()
    assert commands, "no lakefleet command found in the docs: the extraction is broken"
    assert not problems, "commands in the docs that would not run as written:\n" + "\n".join(problems)


def test_the_checker_refuses_what_the_cli_refuses() -> None:
    """Positive control: a wrong flag, a bad value, a missing target, a missing module, a role's wrong flag."""
    text = "\n".join([
        "```bash",
        "lakefleet up --no-such-flag 3          # a flag that does not exist",
        "cd somewhere && .venv/bin/lakefleet evaluate --workers two",
        "make no-such-target",
        "python -m no_such_module_here --x",
        "A=--no-such-role-flag",
        "lakefleet actor --run-dir runs/r1 --id 0 $A",
        "lakefleet bench learning --minutes \\",
        "    sixty",
        "lakefleet up --set learner.no_such_setting=1 --set env.model=legacy",
        "lakefleet train --local --set learner.lr=1e-5   # below lr_end, while lr_decay is on",
        "lakefleet train --local --config deploy/paper.toml --set learner.lr=1e-5   # fine: the file's lr_decay is 0",
        "```",
    ])
    problems, _ = check_markdown_commands(text, "probe.md")
    assert len(problems) == 8, problems
    assert "unrecognized arguments: --no-such-flag" in problems[0] and problems[0].startswith("probe.md:2:")
    assert "--workers" in problems[1]
    assert "no-such-target" in problems[2]
    assert "no_such_module_here" in problems[3]
    assert "--no-such-role-flag" in problems[4]
    assert "sixty" in problems[5] and problems[5].startswith("probe.md:8:")
    assert "--set: learner.no_such_setting: unknown setting" in problems[6]
    assert "--set: learner.lr_end" in problems[7]


def test_the_checker_reads_shell_as_the_docs_write_it() -> None:
    """Continuations, comments, separators, placeholders, variables, loops, and lines that are not commands."""
    text = "\n".join([
        "Some prose.",
        "```bash",
        "export OMP_NUM_THREADS=1",
        "sudo apt-get install -y chromium && pip install -e '.[test]'",
        "git clone https://example.org/x.git; cd x",
        "source .venv/bin/activate",
        "bash .ci/run",
        "lakefleet up --out runs/up-<time> \\",
        "    --duration 3600   # an hour, the user's",
        "lakefleet status runs/<run> | tail -n 3 > status.txt 2>&1",
        "A=\"--auth-file ~/.lakefleet/auth\"",
        "```",
        "Then, in the same shell:",
        "```bash",
        "for i in 0 1; do",
        "  lakefleet actor --run-dir runs/r1 --id $i --connect tcp/10.0.0.5:7461 $A &",
        "done",
        "python -m deploy.cli view runs/x --web",
        "make run ARGS='--duration 60'",
        "python3 -m venv .venv",
        "lakefleet bench learning --search 5 ...      # and the rest",
        "```",
        "```python",
        "lakefleet --no-such-flag  # not shell: not checked",
        "```",
    ])
    problems, commands = check_markdown_commands(text, "probe.md")
    assert not problems, problems
    assert commands == [
        ["lakefleet", "up", "--out", "runs/up-X", "--duration", "3600"],
        ["lakefleet", "status", "runs/X"],
        ["lakefleet", "actor", "--run-dir", "runs/r1", "--id", "0", "--connect", "tcp/10.0.0.5:7461",
         "--auth-file", "~/.lakefleet/auth"],
        ["python", "-m", "deploy.cli", "view", "runs/x", "--web"],
        ["lakefleet", "bench", "learning", "--search", "5"],
    ]


def _entry_point() -> list[str]:
    script = Path(sys.executable).parent / "lakefleet"
    return [str(script)] if script.exists() else [sys.executable, "-m", "deploy.cli"]


def test_the_quick_documented_commands_run() -> None:
    """Every documented ``--help``, and the configuration commands, run for real (side by side)."""
    _, commands = _all_commands()
    quick = {tuple(c[1:]) for c in commands if "--help" in c or "-h" in c}
    quick |= {("--help",), ("config", "docs", "--check"), ("config", "show", "--set", "env.model=legacy")}
    quick = sorted(quick)[:12]
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1"}
    procs = [(args, subprocess.Popen([*_entry_point(), *args], cwd=REPO, env=env, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True)) for args in quick]
    failed = []
    for args, proc in procs:
        try:
            out, err = proc.communicate(timeout=120)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, err = proc.communicate()
        if proc.returncode != 0:
            failed.append(f"lakefleet {shlex.join(args)}: exit {proc.returncode}: {(err or out).strip()[-300:]}")
        elif args == ("config", "show", "--set", "env.model=legacy"):
            assert 'model = "legacy"' in out
    assert not failed, "\n".join(failed)


# ----------------------------------------------------------------------------------------------------------
# Links and images

INLINE_CODE = re.compile(r"(`+)(.+?)\1", re.S)
LINK = re.compile(r"\]\(\s*(<[^>]*>|[^)\s]*)(?:\s+(?:\"[^\"]*\"|'[^']*'|\([^)]*\)))?\s*\)")
REFERENCE = re.compile(r"^ {0,3}\[[^\]]+\]:\s*(\S+)", re.M)
HTML = re.compile(r"<(?:img|a|source)\b[^>]*?\s(?:src|href|srcset)=[\"']([^\"']+)[\"']", re.I)
SCHEME = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*:|^//")


def _unfenced(text: str) -> str:
    """``text`` with its fenced blocks blanked out (line numbers kept)."""
    lines = text.splitlines()
    for _, body in fenced_blocks(text):
        for number, _line in body:
            lines[number - 1] = ""
    return "\n".join("" if FENCE.match(line) else line for line in lines)


def _prose(text: str) -> str:
    """``text`` with fenced blocks and code spans blanked out (line numbers kept)."""
    return INLINE_CODE.sub(lambda m: re.sub(r"[^\n]", " ", m.group(0)), _unfenced(text))


def github_slug(heading: str) -> str:
    """The anchor GitHub gives a heading's text."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)
    text = re.sub(r"<[^>]+>", "", text).replace("`", "")
    text = re.sub(r"(?<!\w)_+|_+(?!\w)", "", text.strip().lower())
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def anchors(text: str) -> set[str]:
    """The anchors of a Markdown text: its headings' (duplicates numbered as GitHub does) and HTML ids."""
    seen: dict[str, int] = {}
    out = set()
    lines = _unfenced(text).splitlines()
    for k, line in enumerate(lines):
        m = re.match(r"^ {0,3}#{1,6}\s+(.*?)(?:\s+#+)?\s*$", line)
        heading = m.group(1) if m else None
        if heading is None and k > 0 and re.match(r"^ {0,3}(=+|-+)\s*$", line) and lines[k - 1].strip() \
                and not lines[k - 1].lstrip().startswith(("|", "-", "*", "#", ">")):
            heading = lines[k - 1]
        if heading is not None:
            slug = github_slug(heading)
            out.add(slug if slug not in seen else f"{slug}-{seen[slug]}")
            seen[slug] = seen.get(slug, 0) + 1
    out |= set(re.findall(r"<a\s[^>]*(?:name|id)=[\"']([^\"']+)[\"']", text, re.I))
    return out


def link_targets(text: str) -> list[tuple[int, str]]:
    """``(line, target)`` of every inline link, image, reference definition and HTML src/href."""
    prose = _prose(text)
    found = []
    for pattern in (LINK, REFERENCE, HTML):
        for m in pattern.finditer(prose):
            found.append((prose.count("\n", 0, m.start(1)) + 1, m.group(1).strip("<>")))
    return sorted(found)


@functools.cache
def _ignored(paths: tuple[str, ...]) -> frozenset[str]:
    """The paths git ignores (none where git or the repository is missing)."""
    try:
        done = subprocess.run(["git", "check-ignore", "--stdin"], cwd=REPO, input="\n".join(paths),
                              capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.SubprocessError):
        return frozenset()
    return frozenset(done.stdout.split("\n")) if done.returncode in (0, 1) else frozenset()


def check_links(text: str, page: Path) -> list[str]:
    """Problems of one Markdown page's links (``page`` is where it is, for relative paths)."""
    problems, local = [], []
    where = page.relative_to(REPO) if page.is_relative_to(REPO) else page
    for line, target in link_targets(text):
        if not target or SCHEME.match(target):
            continue
        path_part, _, anchor = target.partition("#")
        path_part = unquote(path_part.split("?")[0])
        if not path_part:
            resolved, target_text = page, text
        else:
            resolved = (REPO / path_part.lstrip("/")) if path_part.startswith("/") else page.parent / path_part
            resolved = Path(os.path.normpath(resolved))
            if not resolved.is_relative_to(REPO):
                problems.append(f"{where}:{line}: {target}: outside the repository")
                continue
            if not resolved.exists():
                problems.append(f"{where}:{line}: {target}: no such file")
                continue
            local.append((line, target, resolved))
            target_text = resolved.read_text(encoding="utf-8") if resolved.suffix == ".md" and \
                resolved.is_file() else None
        if anchor and target_text is not None and unquote(anchor).lower() not in anchors(target_text):
            problems.append(f"{where}:{line}: {target}: no heading #{anchor} in {resolved.name}")
    ignored = _ignored(tuple(sorted({str(r.relative_to(REPO)) for _, _, r in local})))
    problems += [f"{where}:{line}: {target}: git ignores it (a reader of the repository does not have it)"
                 for line, target, resolved in local if str(resolved.relative_to(REPO)) in ignored]
    return problems


def test_every_link_and_image_resolves() -> None:
    problems = []
    for path in markdown_files():
        problems += check_links(path.read_text(encoding="utf-8"), path)
    assert not problems, "broken links and images:\n" + "\n".join(problems)


def test_the_link_checker_finds_broken_links() -> None:
    """Positive control on a page written here: a missing file, a missing image, a missing heading, an
    ignored path, and links that are fine (including ones in code, which are not links)."""
    page = REPO / "docs" / "probe.md"
    text = "\n".join([
        "# Probe page",
        "## Second `heading`, with punctuation!",
        "See [the README](../README.md), [a section](#second-heading-with-punctuation) and [web](https://x.org).",
        "![a picture](no-such-picture.png) and [gone](../no/such/file.md).",
        "[wrong anchor](#no-such-heading) and [the Makefile](/Makefile) and [runs](../runs/x.csv)",
        "`[not a link](nowhere.md)`",
        "```bash",
        "[also not](nowhere.md)",
        "```",
        "[ref]: ../README.md#no-such-readme-heading",
    ])
    problems = check_links(text, page)
    assert [p.split(": ", 1)[0] for p in problems].count("docs/probe.md:4") == 2, problems
    assert any("no-such-picture.png: no such file" in p for p in problems)
    assert any("../no/such/file.md: no such file" in p for p in problems)
    assert any("#no-such-heading" in p and p.startswith("docs/probe.md:5") for p in problems)
    assert any("no-such-readme-heading" in p and p.startswith("docs/probe.md:10") for p in problems)
    assert not any("nowhere" in p for p in problems)
    assert any("../runs/x.csv: " in p for p in problems)  # missing, or ignored by git where it exists
    assert len(problems) == 5, problems


def test_github_slugs() -> None:
    assert github_slug("Top level") == "top-level"
    assert github_slug("[env]") == "env"
    assert github_slug("What `lakefleet up` prints, minute by minute") == "what-lakefleet-up-prints-minute-by-minute"
    assert github_slug("2. Results: U(t=T) & AER") == "2-results-utt--aer"
    assert anchors("# A\n## A\nB\n---\n") == {"a", "a-1", "b"}
