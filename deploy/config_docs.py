"""``lakefleet config``: the settings as a page (``docs``) and as resolved TOML (``show``).

The page ``docs/configuration.md`` is generated here from the settings dataclasses of ``common.config``
(``TrainConfig`` and the tables it nests): each field's name, type and default come from the dataclass, its
meaning from the comments written beside it in the source (the comment at the end of the field's line and the
block of comment lines right above it). The comments stay the one place a setting is explained;
``tests/test_docs.py`` fails when the page differs from ``render_configuration()``.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import inspect
import io
import math
import re
import sys
import tokenize
import typing
from pathlib import Path
from typing import Any

from common.config import TrainConfig

REPO = Path(__file__).resolve().parents[1]
DEFAULT_OUT = REPO / "docs" / "configuration.md"
COMMAND = "lakefleet config docs"
TOP = ""  # the table name of TrainConfig's own (not nested) settings


def settings_tables(root: type = TrainConfig) -> list[tuple[str, type, list[dataclasses.Field]]]:
    """``(table, dataclass, scalar fields)``: the root's own settings first (table ``""``), then each nested
    dataclass under its field's name, as TOML files and ``--set table.key=value`` name them."""
    hints = typing.get_type_hints(root)
    own = [f for f in dataclasses.fields(root) if not dataclasses.is_dataclass(hints[f.name])]
    tables = [(TOP, root, own)]
    for f in dataclasses.fields(root):
        if dataclasses.is_dataclass(hints[f.name]):
            tables.append((f.name, hints[f.name], list(dataclasses.fields(hints[f.name]))))
    return tables


@functools.cache
def _source_comments(path: str) -> tuple[ast.Module, dict[int, str], frozenset[int]]:
    """The module's syntax tree, its comments by line, and the lines that hold only a comment."""
    text = Path(path).read_text(encoding="utf-8")
    comments: dict[int, str] = {}
    alone: set[int] = set()
    for tok in tokenize.generate_tokens(io.StringIO(text).readline):
        if tok.type == tokenize.COMMENT:
            line = tok.start[0]
            comments[line] = tok.string.lstrip("#").strip()
            if tok.line.lstrip().startswith("#"):
                alone.add(line)
    return ast.parse(text), comments, frozenset(alone)


def field_comments(cls: type) -> dict[str, str]:
    """``{field: meaning}`` of dataclass ``cls`` from its source: the comment lines right above the field
    (up to a blank or code line) followed by the comment that ends the field's own line(s)."""
    tree, comments, alone = _source_comments(inspect.getsourcefile(cls))
    node = next((n for n in ast.walk(tree) if isinstance(n, ast.ClassDef) and n.name == cls.__name__), None)
    if node is None:
        raise ValueError(f"{cls.__name__}: class not found in {inspect.getsourcefile(cls)}")
    out: dict[str, str] = {}
    for item in node.body:
        if not (isinstance(item, ast.AnnAssign) and isinstance(item.target, ast.Name)):
            continue
        above: list[str] = []
        line = item.lineno - 1
        while line in alone:
            above.insert(0, comments[line])
            line -= 1
        own = [comments[k] for k in range(item.lineno, item.end_lineno + 1) if k in comments and k not in alone]
        out[item.target.id] = " ".join(part for part in [*above, *own] if part)
    return out


def toml_literal(value: Any) -> str:
    """``value`` as a TOML literal, as a config file or ``--set`` would write it."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return f"{value:_}" if abs(value) >= 10_000 else str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            return {math.inf: "inf", -math.inf: "-inf"}.get(value, "nan")
        return re.sub(r"e([+-])0*(\d)", r"e\1\2", repr(value))
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    raise ValueError(f"cannot write {value!r} as a TOML literal")


def _type_name(hint: Any) -> str:
    return getattr(hint, "__name__", None) or str(hint).replace("typing.", "")


def _markdown(text: str) -> str:
    """Source prose (reStructuredText ``code``) as Markdown for a table cell."""
    text = re.sub(r"``(.+?)``", r"`\1`", text)
    parts = re.split(r"(`[^`]*`)", text)  # leave code spans alone
    for k in range(0, len(parts), 2):
        parts[k] = PATH.sub(_link, parts[k].replace("*", r"\*").replace("<", "&lt;"))
    return "".join(parts).replace("|", r"\|")


# a path of the checkout named in a comment, made a link from docs/
PATH = re.compile(r"(?<![\w/.`\[])(?<!\]\()((?:docs|common|deploy|learner|actors|replay|evaluation|bench)/"
                  r"[\w./-]*\w\.(?:md|py|toml))")


def _link(m: re.Match) -> str:
    path = m.group(1)
    return f"[{path}]({path.removeprefix('docs/') if path.startswith('docs/') else '../' + path})"


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    raise ValueError(f"{f.name}: a setting without a default")


def render_configuration(root: type = TrainConfig) -> str:
    """The Markdown of ``docs/configuration.md``."""
    tables = settings_tables(root)
    lines = [
        "# Configuration",
        "",
        f"> Generated by `{COMMAND}` from the settings dataclasses in [`common/config.py`](../common/config.py);",
        "> do not edit it by hand: change the field or its comment there and run the command again.",
        "",
        "Every run is configured by one `TrainConfig`: the defaults below, then a TOML file (`--config FILE`),",
        "then each `--set KEY=VALUE` in order. A key is `table.setting` (`--set env.model=legacy`) or, for the",
        "settings at the top level, the bare name (`--set teacher=rh10`); a value is read as a TOML literal",
        "(`1e-4`, `true`, `\"rh10\"`), and a bare word that is not one is taken as a string. In a file, the",
        "top-level settings come first and each table's under its `[table]` header, as in",
        "[`deploy/paper.toml`](../deploy/paper.toml), the paper's values. A bad key or value is refused before",
        "anything starts, with a message naming the setting (exit status 2).",
        "",
        "`lakefleet up`, `lakefleet train --local` and `lakefleet bench learning` take `--config` and `--set`;",
        "a run writes its resolved settings to `RUN/config.toml` (the file `lakefleet up --resume` reads), and",
        "`lakefleet config show [--config FILE] [--set KEY=VALUE ...]` prints them without running anything.",
        "",
    ]
    for table, cls, _ in tables:
        title = "Top level" if table == TOP else f"[{table}]"
        text = title if table == TOP else f"`{title}`"
        lines.append(f"- [{text}](#{_slug(title)}): `{cls.__name__}`")
    lines.append("")
    for table, cls, fields in tables:
        hints = typing.get_type_hints(cls)
        meanings = field_comments(cls)
        title = "Top level" if table == TOP else f"[{table}]"
        lines += [f"## {title}", ""]
        doc = inspect.getdoc(cls) or ""
        where = "no table header" if table == TOP else f"table `[{table}]`"
        lines += [f"`{cls.__name__}` ({where}): {_markdown(' '.join(doc.split()))}", ""]
        lines += ["| setting | type | default | meaning |", "|---|---|---|---|"]
        for f in fields:
            key = f.name if table == TOP else f"{table}.{f.name}"
            meaning = _markdown(meanings.get(f.name, ""))
            default = toml_literal(_default(f)).replace("|", r"\|")
            lines.append(f"| `{key}` | {_type_name(hints[f.name])} | `{default}` | {meaning} |")
        lines.append("")
    return "\n".join(lines)


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped (not - and _), spaces to -."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def add_arguments(parser: argparse.ArgumentParser, formatter: type | None = None, epilog: str | None = None) -> None:
    """``lakefleet config``'s subcommands: ``docs`` and ``show``."""
    sub = parser.add_subparsers(dest="config_command", required=True, metavar="{docs,show}")
    extra = {"formatter_class": formatter} if formatter else {}
    docs = sub.add_parser("docs", help="write docs/configuration.md from the settings dataclasses",
                          description="write docs/configuration.md from the settings dataclasses",
                          epilog=f"examples:\n  {COMMAND}\n  {COMMAND} --check" + (f"\n\n{epilog}" if epilog else ""),
                          **extra)
    docs.add_argument("--out", help="the page to write (default: docs/configuration.md of this checkout)")
    docs.add_argument("--check", action="store_true", help="write nothing; exit 1 if the page is out of date")
    show = sub.add_parser("show", help="print the resolved settings as TOML (defaults, --config, then --set)",
                          description="print the resolved settings as TOML (defaults, --config, then --set)",
                          epilog="examples:\n  lakefleet config show --set env.model=legacy\n"
                                 "  lakefleet config show --config deploy/paper.toml"
                                 + (f"\n\n{epilog}" if epilog else ""), **extra)
    show.add_argument("--config", metavar="FILE",
                      help="TOML file of settings, a run's config.toml works (default: none, the defaults)")
    show.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                      help="override a setting, repeatable, e.g. --set env.model=legacy (default: none)")


def run(args: argparse.Namespace) -> int:
    """``lakefleet config docs|show``."""
    if args.config_command == "show":
        from common.config import dump_toml, load_config, parse_overrides

        sys.stdout.write(dump_toml(load_config(TrainConfig, args.config, parse_overrides(args.set))))
        return 0
    out = Path(args.out) if args.out else DEFAULT_OUT
    text = render_configuration()
    if args.check:
        current = out.read_text(encoding="utf-8") if out.is_file() else None
        if current != text:
            print(f"{out}: out of date; run `{COMMAND}`", file=sys.stderr)
            return 1
        print(f"{out}: up to date")
        return 0
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text, encoding="utf-8")
    print(f"wrote {out}")
    return 0
