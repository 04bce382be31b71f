"""The shape of the package (the brief's architecture): dependencies point toward the
simulator core, and the heavy libraries stay where they belong. A static scan of every
import statement, function-level ones included, so that a lazy import counts too."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "asvnav"


def imports() -> dict[str, set[str]]:
    """{module: the absolute names it imports}, for every module of asvnav."""
    out: dict[str, set[str]] = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        package = list(parts[:-1])
        module = ".".join(parts[:-1] if path.name == "__init__.py" else parts)
        names: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                names.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom):
                if node.level:  # relative: from the module's own package upwards
                    base = package[: len(package) - (node.level - 1)]
                    names.add(".".join(base + ([node.module] if node.module else [])))
                else:
                    names.add(str(node.module))
        out[module] = names
    return out


def _hits(names: set[str], banned: tuple[str, ...]) -> list[str]:
    return sorted(n for n in names if any(n == b or n.startswith(b + ".") for b in banned))


#: (modules under this prefix, what they must never import, why)
RULES = [
    ("asvnav.sim", ("asvnav.policies", "asvnav.training", "asvnav.export", "asvnav.runtime",
                    "asvnav.sim_bridge", "asvnav.fleet", "asvnav.experiments",
                    "asvnav.cluster", "torch", "zenoh", "onnxruntime", "ray", "matplotlib"),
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
]


@pytest.mark.parametrize("prefix,banned,why", RULES, ids=[r[0] for r in RULES])
def test_dependencies_point_toward_the_core(prefix, banned, why):
    graph = imports()
    mods = [m for m in graph if m == prefix or m.startswith(prefix + ".")]
    assert mods, f"no module under {prefix}"
    bad = {m: _hits(graph[m], banned) for m in mods if _hits(graph[m], banned)}
    assert not bad, f"{why}: {bad}"


def test_only_training_and_export_use_torch():
    graph = imports()
    users = sorted(m for m, names in graph.items() if _hits(names, ("torch",)))
    assert users and all(m.startswith(("asvnav.training", "asvnav.export")) for m in users), users


def test_the_scan_sees_lazy_and_relative_imports():
    """The scan itself: module-level and function-level imports are both found."""
    graph = imports()
    # asvnav.sim_bridge.zenoh_vessels imports the rate-limited log at module level, the
    # training commands import torch inside functions
    assert "asvnav.ratelog" in graph["asvnav.sim_bridge.zenoh_vessels"]
    assert any(n.startswith("torch") for n in graph["asvnav.training.commands"])
