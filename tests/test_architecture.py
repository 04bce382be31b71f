"""The shape of the package (the brief's architecture): dependencies point toward the
simulator core, and the heavy libraries stay where they belong.

A static scan of every import statement. An import anywhere in a module counts for the
module's own rules (a lazy import is still a dependency); the rules also follow the chain
of module-level imports through other asvnav modules, which is what importing a module
really loads. Not seen: `importlib.import_module` by name (the command and policy
registries), which load modules that have their own rules here.
"""

from __future__ import annotations

import ast
import functools
import re
from dataclasses import dataclass, field
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "asvnav"

#: Optional extras (pyproject's optional-dependencies): never a hard import on the paths a
#: vessel host with the base install runs.
EXTRAS = ("torch", "onnx", "matplotlib", "ray", "foxglove", "foxglove_schemas_protobuf",
          "cryptography", "pettingzoo", "supersuit", "numba")
#: What a vessel host or a bridge with the base install imports.
BASE = ("asvnav", "asvnav.cli", "asvnav.errors", "asvnav.paths", "asvnav.argtypes",
        "asvnav.protocol", "asvnav.zenoh_session", "asvnav.ratelog", "asvnav.sim",
        "asvnav.policies", "asvnav.runtime", "asvnav.sim_bridge", "asvnav.fleet")


@dataclass
class Imports:
    """What one module imports: `anywhere` (every import statement), `top` (those run when
    the module is imported: module level, not in a function, not under TYPE_CHECKING, not
    in a try that catches ImportError)."""

    anywhere: set[str] = field(default_factory=set)
    top: set[str] = field(default_factory=set)


def _names(node: ast.Import | ast.ImportFrom, package: list[str]) -> set[str]:
    if isinstance(node, ast.Import):
        return {a.name for a in node.names}
    if node.level:  # relative: from the module's own package upwards
        base = package[: len(package) - (node.level - 1)]
        mod = ".".join(base + ([node.module] if node.module else []))
    else:
        mod = str(node.module)
    # `from asvnav import runtime` imports the subpackage asvnav.runtime as well
    return {mod} | {f"{mod}.{a.name}" for a in node.names if a.name != "*"}


def _catches_import_error(node: ast.Try) -> bool:
    for h in node.handlers:
        names = [h.type] if not isinstance(h.type, ast.Tuple) else list(h.type.elts)
        if h.type is None or any(isinstance(n, ast.Name) and n.id in (
                "ImportError", "ModuleNotFoundError", "Exception") for n in names):
            return True
    return False


def _walk_top(body: list[ast.stmt], package: list[str], out: Imports) -> None:
    """Collect the imports that run at import time, from a module's (or block's) body."""
    for node in body:
        if isinstance(node, ast.Import | ast.ImportFrom):
            out.top |= _names(node, package)
        elif isinstance(node, ast.If):
            test = node.test
            if not (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING"):
                _walk_top(node.body, package, out)
            _walk_top(node.orelse, package, out)
        elif isinstance(node, ast.Try):
            if not _catches_import_error(node):
                _walk_top(node.body, package, out)
            _walk_top(node.finalbody, package, out)
        elif isinstance(node, ast.With):
            _walk_top(node.body, package, out)


def scan(root: Path) -> dict[str, Imports]:
    """{module: its Imports}, for every module of the package at `root`."""
    out: dict[str, Imports] = {}
    for path in sorted(root.rglob("*.py")):
        parts = path.relative_to(root.parent).with_suffix("").parts
        package = list(parts[:-1])
        module = ".".join(parts[:-1] if path.name == "__init__.py" else parts)
        tree = ast.parse(path.read_text(encoding="utf-8"))
        imp = Imports()
        for node in ast.walk(tree):
            if isinstance(node, ast.Import | ast.ImportFrom):
                imp.anywhere |= _names(node, package)
        _walk_top(tree.body, package, imp)
        out[module] = imp
    return out


@functools.cache
def package_graph() -> dict[str, Imports]:
    """scan(PACKAGE), once per test session."""
    return scan(PACKAGE)


def loads(graph: dict[str, Imports], module: str) -> set[str]:
    """Every name importing `module` loads: its module-level imports, followed through the
    package's own modules (a package's __init__ is loaded with any of its modules)."""
    seen: set[str] = set()
    todo = [module]
    while todo:
        m = todo.pop()
        parents = [".".join(m.split(".")[:i]) for i in range(1, m.count(".") + 1)]
        for name in [m, *parents]:
            if name in graph and name not in seen:
                seen.add(name)
                todo.extend(graph[name].top)
    return set().union(*(graph[m].top for m in seen)) | seen


def _hits(names: set[str], banned: tuple[str, ...]) -> list[str]:
    return sorted(n for n in names if any(n == b or n.startswith(b + ".") for b in banned))


def _under(graph: dict[str, Imports], prefix: str) -> list[str]:
    mods = [m for m in graph if m == prefix or m.startswith(prefix + ".")]
    assert mods, f"no module under {prefix}"
    return mods


#: (modules under this prefix, what they must never import, why)
RULES = [
    ("asvnav.sim", ("asvnav.policies", "asvnav.training", "asvnav.export", "asvnav.runtime",
                    "asvnav.sim_bridge", "asvnav.fleet", "asvnav.experiments",
                    "asvnav.cluster", "asvnav.zenoh_session", "torch", "zenoh",
                    "onnxruntime", "ray", "mcap", "matplotlib"),
     "the simulator core: numpy/numba, no I/O libraries, nothing above it"),
    ("asvnav.policies", ("torch", "asvnav.training", "asvnav.export", "asvnav.runtime",
                         "asvnav.sim_bridge"),
     "policies run on a vessel host: no torch"),
    ("asvnav.runtime", ("torch", "asvnav.training", "asvnav.export", "asvnav.sim_bridge"),
     "the vessel process: onnxruntime and Zenoh, never torch, nothing of the bridge"),
    ("asvnav.sim_bridge", ("torch", "asvnav.training", "asvnav.export", "asvnav.runtime"),
     "the bridge: shared helpers sit beside protocol.py, not in the vessel runtime"),
    ("asvnav.protocol", ("zenoh", "torch", "asvnav.runtime", "asvnav.sim_bridge"),
     "the wire format: plain bytes, used by both ends"),
    ("asvnav.ratelog", ("asvnav.runtime", "asvnav.sim_bridge", "zenoh", "numpy"),
     "a helper of both ends: depends on neither"),
]


@pytest.mark.parametrize("prefix,banned,why", RULES, ids=[r[0] for r in RULES])
def test_dependencies_point_toward_the_core(prefix, banned, why):
    graph = package_graph()
    bad = {}
    for m in _under(graph, prefix):
        hits = _hits(graph[m].anywhere | loads(graph, m), banned)
        if hits:
            bad[m] = hits
    assert not bad, f"{why}: {bad}"


def test_only_training_and_export_use_torch():
    graph = package_graph()
    users = sorted(m for m, imp in graph.items() if _hits(imp.anywhere, ("torch",)))
    assert users and all(m.startswith(("asvnav.training", "asvnav.export")) for m in users), users


@pytest.mark.parametrize("prefix", BASE)
def test_the_base_install_loads_no_extra(prefix):
    """Importing what a vessel host or a bridge runs never needs an optional extra: those
    are imported inside the function that needs them, or under try/except ImportError."""
    graph = package_graph()
    mods = [prefix] if prefix == "asvnav" else _under(graph, prefix)  # the package alone
    bad = {m: _hits(loads(graph, m), EXTRAS) for m in mods}
    assert not {m: h for m, h in bad.items() if h}


def test_the_scan_itself(tmp_path):
    """Relative, lazy, guarded, TYPE_CHECKING and `from pkg import sub` imports, and the
    chain of module-level imports, on a package made for it."""
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("import json\n")
    (pkg / "sub" / "a.py").write_text(
        "from __future__ import annotations\n"
        "from typing import TYPE_CHECKING\n"
        "from . import b\n"
        "from .. import other\n"
        "from pkg import third\n"
        "try:\n    import numba\nexcept ImportError:\n    numba = None\n"
        "if TYPE_CHECKING:\n    import torch\n"
        "def f():\n    import matplotlib\n")
    (pkg / "sub" / "b.py").write_text("import zenoh\n")
    (pkg / "other.py").write_text("def g():\n    import ray\n")
    (pkg / "third.py").write_text("import mcap\n")
    graph = scan(pkg)
    a = graph["pkg.sub.a"]
    assert {"pkg.sub.b", "pkg.other", "pkg.third", "numba", "torch", "matplotlib"} <= a.anywhere
    assert {"pkg.sub.b", "pkg.other", "pkg.third"} <= a.top
    assert not {"numba", "torch", "matplotlib"} & a.top
    loaded = loads(graph, "pkg.sub.a")
    assert {"zenoh", "mcap", "json", "pkg.sub.b"} <= loaded  # b's, third's and sub's own
    assert "ray" not in loaded  # other imports it lazily


# ------------------------------------------------------------------ the suite's own skips

#: The only places a test may skip itself: conditions a user may really lack (root and
#: `ip netns`), which CI turns into failures (ASVNAV_TEST_NETNS=require, .ci/run).
SKIP_ALLOWED = {"test_bridge_netns.py", "test_cluster_ray.py"}
SKIP_CALLS = re.compile(r"\b(importorskip|xfail|SkipTest)\b|\bskip(if)?\(|\bmark\.skip(if)?\b"
                        r"|\bskip\.Exception\b|from\s+pytest\s+import\s+.*\bskip\b")


def test_tests_skip_only_where_a_user_may_lack_the_condition():
    """A test of a declared dependency imports it plainly: an importorskip made a broken
    install pass quietly wherever ASVNAV_TEST_NO_SKIPS was not set (issue 20, section 1),
    and 17 such skips had come back in files written after the first clean-up."""
    here = Path(__file__).resolve().parent
    found = sorted(f"{p.name}:{i}" for p in here.glob("*.py") if p.name not in SKIP_ALLOWED
                   for i, line in enumerate(p.read_text().splitlines(), 1)
                   if SKIP_CALLS.search(line.partition("#")[0])
                   and p.name != Path(__file__).name)
    assert not found, found
    for line in ('x = pytest.importorskip("zenoh")', "@pytest.mark.skipif(True, reason='')",
                 "pytestmark = pytest.mark.skip", "from pytest import importorskip",
                 "from pytest import skip", "pt.skip('why')", "pytest.xfail('why')",
                 "@pytest.mark.xfail", "raise pytest.skip.Exception('why')",
                 "raise unittest.SkipTest('why')"):
        assert SKIP_CALLS.search(line), line
    for line in ("def test_fig3_skips_with_a_reason(tmp_path):", "skipped = 0",
                 "assert not reporter.stats.get('skipped')"):
        assert not SKIP_CALLS.search(line), line


BENCHMARKS = PACKAGE.parent / "benchmarks"
TESTS = PACKAGE.parent / "tests"


def _top_names(path: Path) -> set[str]:
    """Names a module defines at its top level (functions, classes, assignments, imports)."""
    names: set[str] = set()
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            names.add(node.name)
        elif isinstance(node, ast.Assign | ast.AnnAssign):
            for t in node.targets if isinstance(node, ast.Assign) else [node.target]:
                names.update(n.id for n in ast.walk(t) if isinstance(n, ast.Name))
        elif isinstance(node, ast.Import | ast.ImportFrom):
            names.update((a.asname or a.name).split(".")[0] for a in node.names)
    return names


def _sibling_imports(path: Path) -> list[tuple[int, str, str, Path]]:
    """(line, module, name, file) of every `from M import name` in `path` (anywhere) where
    M is a file of benchmarks/ or tests/ (how benchmarks share code)."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and not node.level:
            for folder in (BENCHMARKS, TESTS):
                target = folder / f"{node.module}.py"
                if target.is_file():
                    out += [(node.lineno, node.module, a.name, target) for a in node.names]
                    break
    return out


def test_benchmarks_import_only_what_their_siblings_define():
    """A benchmark's import of another benchmark's (or a test helper's) function must name
    one that exists: benchmarks are not run by the default suite, and a renamed helper
    once left `policy_decide.py` failing with ImportError after its first half."""
    files = sorted(BENCHMARKS.glob("*.py"))
    assert len(files) >= 10
    seen, broken = 0, []
    for path in files:
        for line, module, name, target in _sibling_imports(path):
            seen += 1
            if name not in _top_names(target):
                broken.append(f"{path.name}:{line}: {module} has no {name}")
    assert seen >= 8, seen  # the scan found the imports it is there for
    assert not broken, broken


def test_the_sibling_import_scan(tmp_path):
    mod = tmp_path / "policy_latency.py"
    mod.write_text("import os\nX: int = 1\ndef measure():\n    pass\nclass C:\n    pass\n")
    assert _top_names(mod) == {"os", "X", "measure", "C"}
    user = tmp_path / "user.py"
    user.write_text("def f():\n    from policy_latency import measure, gone\n")
    assert [(m, n) for _, m, n, _ in _sibling_imports(user)] == [
        ("policy_latency", "measure"), ("policy_latency", "gone")]
