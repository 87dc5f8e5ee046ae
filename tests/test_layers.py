"""The code's layers, as docs/architecture.md draws them, hold: every import points down (or stays in its package).

    common.config            settings, no project imports
    common.lake              the lake: maps, GP, fleet rules, observations, the Gymnasium envs (numpy/scipy)
    common.network           the Q-network (torch) | common.protocol: transitions and the msgpack wire format
                             | common.policy_file: the policy-file format
    common.runtime           Zenoh transport, the service loop, bad-input counting | common.view: the Rerun
                             recording, its episodes and layout | common.pretrained: the shipped policies
    planners                 the searches over the lake itself (greedy, GA, receding horizon, the optimiser)
    actors replay learner evaluation   the roles, side by side; the one sideways edge: learner -> replay
                             (the learner consumes the table through the replay's client)
    bench                    benchmarks and the experiment runner, which import no launcher
    deploy                   the launchers and the command line, which may use anything

The oracle is the source text itself (``ast``), not the modules' own idea of their layer; the positive control
shows that the checker does find an upward import when one is planted.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAYER = {"common.config": 0, "common.lake": 1, "common.network": 2, "common.protocol": 2, "common.policy_file": 2,
         "common.runtime": 3, "common.view": 3, "common.pretrained": 3, "planners": 4,
         "actors": 5, "replay": 5, "learner": 5, "evaluation": 5, "bench": 6, "deploy": 7}
# The one sideways edge the design allows: the learner samples the replay through its client (replay.client).
SIDEWAYS = {("learner", "replay")}
# Third-party packages that only the runtime layer and above may import.
RUNTIME_ONLY = {"zenoh": 3, "rerun": 3, "torch": 2}


def unit(module: str) -> str | None:
    """The layer unit of a dotted module name (``common.lake.gp`` -> ``common.lake``), None when outside."""
    parts = module.split(".")
    for length in (2, 1):
        name = ".".join(parts[:length])
        if name in LAYER:
            return name
    return None


def imports(source: str, module: str) -> list[str]:
    """Every module ``source`` imports, at any depth (functions included), relative imports resolved."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found.extend(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".")[: -node.level]
                found.append(".".join(base + ([node.module] if node.module else [])))
            elif node.module:
                found.append(node.module)
                found.extend(f"{node.module}.{alias.name}" for alias in node.names)
    return found


def violations(module: str, source: str) -> list[str]:
    """What is wrong with the imports of ``module`` (its text ``source``)."""
    own = unit(module)
    if own is None:
        return []
    bad = []
    for target in imports(source, module):
        top = target.split(".")[0]
        if top in RUNTIME_ONLY and LAYER[own] < RUNTIME_ONLY[top]:
            bad.append(f"{module} imports {target} (third-party package reserved for layer >= {RUNTIME_ONLY[top]})")
        other = unit(target)
        if other is None or other == own or LAYER[other] < LAYER[own] or (own, other) in SIDEWAYS:
            continue
        bad.append(f"{module} (layer {LAYER[own]}) imports {target} (layer {LAYER[other]})")
    return bad


def project_modules() -> list[tuple[str, Path]]:
    out = []
    for path in sorted(ROOT.glob("*/**/*.py")):
        relative = path.relative_to(ROOT)
        if relative.parts[0] in {"tests", ".venv"} or relative.parts[0].startswith("."):
            continue
        parts = list(relative.with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out.append((".".join(parts), path))
    return out


def test_every_import_points_down_the_layers() -> None:
    modules = project_modules()
    assert len(modules) > 30 and {"common.lake.env", "common.runtime.transport", "deploy.cli"} <= {
        name for name, _ in modules}
    bad = [line for name, path in modules for line in violations(name, path.read_text())]
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize(("module", "line"), [
    ("common.lake.env", "from common.runtime import transport"),
    ("common.lake.gp", "import torch"),
    ("common.protocol.wire", "import zenoh"),
    ("common.runtime.service", "from learner import update"),
    ("replay.service", "from learner.update import td_errors"),
    ("learner.service", "def f():\n    from deploy.up import main"),
    ("common.protocol.wire", "from ..runtime import transport"),
    ("evaluation.policies", "from actors.teachers import make_teacher"),  # roles side by side: no edge
    ("evaluation.policies", "from learner.checkpoint import load_policy"),  # the policy file is in the base
    ("actors.teachers", "from evaluation.policies import RecedingHorizon"),  # planners are below the roles
    ("replay.table", "from learner.update import DQNLearner"),  # the allowed edge is one way
    ("bench.chaos", "from deploy.up import main"),  # benchmarks import no launcher
    ("planners.baselines", "from evaluation.harness import run_missions"),
])
def test_the_checker_finds_a_planted_upward_import(module: str, line: str) -> None:
    assert violations(module, line), f"{module}: {line!r} should break the layers"


def test_the_checker_accepts_downward_and_allowed_imports() -> None:
    assert not violations("learner.service", "from replay.store import PrioritizedStore\nimport torch")
    assert not violations("common.runtime.transport", "import zenoh\nfrom common.protocol import wire")
    assert not violations("deploy.up", "from learner import service\nimport rerun")
    assert not violations("actors.teachers", "def f():\n    from planners.baselines import RecedingHorizon")
    assert not violations("learner.service", "from replay.client import Prefetcher")
    assert not violations("deploy.cli", "from bench import chaos")


def test_the_lake_imports_without_the_transport_the_viewer_or_torch() -> None:
    code = ("import sys, common.lake.env, common.protocol.wire\n"
            "loaded = sorted(m for m in ('zenoh', 'rerun', 'torch') if m in sys.modules)\n"
            "print(','.join(loaded))")
    result = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == ""
    probe = "import sys, common.runtime.transport; print('zenoh' in sys.modules)"  # positive control
    control = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert control.stdout.strip() == "True", control.stderr


def test_numba_caches_are_dropped_when_any_kernel_source_changes(tmp_path):
    """numba keys a cached kernel on its own file only; ``common`` drops every kernel cache when any kernel
    folder's source changed (a caller in fleet.py would otherwise keep an old gp.py callee)."""
    from common.kernel_cache import drop_stale_kernel_caches

    for folder in ("a", "b"):
        (tmp_path / folder / "__pycache__").mkdir(parents=True)
        (tmp_path / folder / "k.py").write_text("x = 1\n")
    names = ("k.f-1.py311.nbi", "k.f-1.py311.nbc")
    caches = [tmp_path / f / "__pycache__" / name for f in ("a", "b") for name in names]
    for c in caches:
        c.write_bytes(b"cache")
    drop_stale_kernel_caches(tmp_path, ("a", "b"))  # no stamp yet: dropped, stamped
    assert not any(c.exists() for c in caches)
    for c in caches:
        c.write_bytes(b"cache")
    drop_stale_kernel_caches(tmp_path, ("a", "b"))  # nothing changed: kept (the positive control)
    assert all(c.exists() for c in caches)
    (tmp_path / "b" / "k.py").write_text("x = 2\n")  # one folder's source changes: both folders' caches go
    drop_stale_kernel_caches(tmp_path, ("a", "b"))
    assert not any(c.exists() for c in caches)
    other = tmp_path / "a" / "__pycache__" / "k.cpython-311.pyc"
    other.write_bytes(b"bytecode")
    (tmp_path / "a" / "k.py").write_text("x = 3\n")
    drop_stale_kernel_caches(tmp_path, ("a", "b"))
    assert other.exists()  # Python's own bytecode is not numba's to drop


def top_level_calls(source: str) -> list[str]:
    """The statements of a module that run something when it is imported: calls, loops, ``with``, ``if``
    blocks with calls (``if __name__ == "__main__"`` excepted), as ``line: text``."""
    tree = ast.parse(source)
    found = []
    for node in tree.body:
        if isinstance(node, ast.If) and "__name__" in ast.unparse(node.test):
            continue
        if isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant):
            continue  # a docstring
        if isinstance(node, ast.Expr | ast.For | ast.While | ast.With | ast.If):
            found.append(f"{node.lineno}: {ast.unparse(node).splitlines()[0]}")
    return found


def test_no_package_runs_anything_when_it_is_imported() -> None:
    """A package's ``__init__`` only defines: importing ``common`` once dropped numba caches and wrote files."""
    inits = [path for name, path in project_modules() if path.name == "__init__.py"]
    assert len(inits) >= 8
    bad = {str(path.relative_to(ROOT)): calls for path in inits if (calls := top_level_calls(path.read_text()))}
    assert not bad, bad
    # positive control: the old common/__init__.py's last line is found
    assert top_level_calls('"""doc."""\nimport x\n\ndef f():\n    pass\n\nf()\n') == ["7: f()"]
