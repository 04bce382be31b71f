"""Scenario files: the only module of `asvnav.sim` that touches the file system.

A scenario file is JSON, optionally gzip-compressed (detected from the content, not the
name), holding one scenario or a list of them, in the reference format or asvnav's own
(`asvnav.sim.scenario`). A path may carry an index: `file.json.gz:17` selects scenario 17.
"""

from __future__ import annotations

import gzip
import json
import os
from pathlib import Path
from typing import Any

from asvnav.paths import write_bytes_atomic
from asvnav.sim.scenario import Scenario, ScenarioError, scenario_from_dict

_GZIP_MAGIC = b"\x1f\x8b"
_DATA = Path(__file__).resolve().parent.parent / "data"

#: Built-in scenario sets, usable wherever a scenario file is expected.
BUILTIN_SETS: dict[str, Path] = {
    "paper:obstacles": _DATA / "eval_obstacles_seed3.json.gz",
    "paper:no-obstacles": _DATA / "eval_no_obstacles_seed3.json.gz",
}


def resolve_path(path: str | os.PathLike[str]) -> Path:
    """A file path, or the vendored file of a built-in set name such as 'paper:obstacles'."""
    return BUILTIN_SETS.get(str(path), Path(path))


def split_index(spec: str) -> tuple[str, int | None]:
    """'file.json:3' -> ('file.json', 3); 'file.json' -> ('file.json', None)."""
    if spec in BUILTIN_SETS:
        return spec, None
    head, sep, tail = spec.rpartition(":")
    if sep and head and tail.lstrip("+-").isdigit() and not Path(spec).exists():
        if not tail.isdigit():
            raise ScenarioError(f"{spec}: bad scenario index {tail!r} (want 0, 1, ...)")
        return head, int(tail)
    return spec, None


def read_json(path: str | os.PathLike[str]) -> Any:
    """Read a JSON file, gzip-compressed or not. Raises ScenarioError naming the file."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise ScenarioError(f"{p}: no such file") from None
    except OSError as exc:
        raise ScenarioError(f"{p}: cannot read: {exc.strerror or exc}") from None
    if raw[:2] == _GZIP_MAGIC:
        try:
            raw = gzip.decompress(raw)
        except (OSError, EOFError) as exc:
            raise ScenarioError(f"{p}: corrupt gzip data: {exc}") from None
    try:
        return json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ScenarioError(f"{p}: not valid JSON: {exc}") from None


def load_scenarios(path: str | os.PathLike[str]) -> list[Scenario]:
    """All scenarios of a file (one scenario or a list). Names are 'file:index'."""
    p = resolve_path(path)
    data = read_json(p)
    items = data if isinstance(data, list) else [data]
    if not items:
        raise ScenarioError(f"{p}: the file holds an empty list")
    out = []
    stem = p.name
    for i, item in enumerate(items):
        src = f"{p}[{i}]" if isinstance(data, list) else str(p)
        sc = scenario_from_dict(item, source=src)
        if sc.name is None:
            sc.name = f"{stem}:{i}"
        out.append(sc)
    return out


def load_scenario(spec: str | os.PathLike[str], index: int | None = None) -> Scenario:
    """One scenario: `spec` may be 'file' or 'file:INDEX' (index 0 if the file has several)."""
    path, idx = split_index(str(spec))
    if index is not None:
        if idx is not None and idx != index:
            raise ScenarioError(f"{spec}: the file's index {idx} and --index {index} disagree")
        idx = index
    scs = load_scenarios(path)
    idx = 0 if idx is None else idx
    if not 0 <= idx < len(scs):
        raise ScenarioError(f"{path}: index {idx} out of range (the file has {len(scs)} "
                            "scenarios)")
    return scs[idx]


def save_scenarios(path: str | os.PathLike[str], scenarios: list[Scenario] | Scenario,
                   fmt: str = "asvnav") -> None:
    """Write scenarios as JSON ('.gz' suffix: gzip). fmt: 'asvnav' or 'reference'.

    The file is written to a temporary name and renamed, so a crash never leaves half a file.
    """
    if fmt not in ("asvnav", "reference"):
        raise ValueError(f"unknown scenario format {fmt!r}; use 'asvnav' or 'reference'")
    single = isinstance(scenarios, Scenario)
    items = [scenarios] if single else list(scenarios)
    dicts = [s.to_asvnav_dict() if fmt == "asvnav" else s.to_reference_dict() for s in items]
    payload = json.dumps(dicts[0] if single else dicts).encode()
    p = Path(path)
    if p.suffix == ".gz":
        payload = gzip.compress(payload, mtime=0)
    write_bytes_atomic(p, payload)
