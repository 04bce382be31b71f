"""Scenario files: the only module of `asvnav.sim` that touches the file system.

A scenario file is JSON, optionally gzip-compressed (detected from the content, not the
name), holding one scenario or a list of them, in the reference format or asvnav's own
(`asvnav.sim.scenario`). A path may carry an index: `file.json.gz:17` selects scenario 17.
"""

from __future__ import annotations

import gzip
import json
import os
import zlib
from pathlib import Path
from typing import Any

from asvnav.paths import FileRefused, json_depth, read_regular_file, write_bytes_atomic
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


def _exists(path: str) -> bool:
    try:
        return os.path.exists(path)
    except (ValueError, TypeError):  # embedded NUL, lone surrogate
        return False


def split_index(spec: str) -> tuple[str, int | None]:
    """'file.json:3' -> ('file.json', 3); 'file.json' -> ('file.json', None)."""
    if spec in BUILTIN_SETS:
        return spec, None
    head, sep, tail = spec.rpartition(":")
    digits = tail.lstrip("+-")
    # ASCII digits only: "²" is a digit to str.isdigit, and int() refuses it
    if sep and head and digits.isascii() and digits.isdigit() and not _exists(spec):
        if not tail.isdigit() or len(tail) > 12:
            raise ScenarioError(f"{spec[:200]}: bad scenario index {tail[:20]!r} "
                                "(want 0, 1, ...)")
        return head, int(tail)
    return spec, None


#: Largest scenario (or other JSON) file read, as stored on disk (compressed or not).
MAX_FILE_BYTES = 64 * 1024 * 1024
#: Largest JSON text accepted after gzip decompression (a gzip bomb stops here).
MAX_JSON_BYTES = 128 * 1024 * 1024
#: Deepest nesting of JSON arrays and objects accepted (scenario files need 5, traces 6).
MAX_JSON_DEPTH = 64
#: Most scenarios in one file.
MAX_SCENARIOS_PER_FILE = 100_000


def _gunzip(raw: bytes, limit: int) -> bytes:
    """Decompress gzip data (all members) to at most `limit` bytes; ValueError beyond it,
    OSError/EOFError/zlib.error on corrupt data."""
    out: list[bytes] = []
    total = 0
    data = raw
    while data:
        d = zlib.decompressobj(wbits=16 + zlib.MAX_WBITS)
        chunk = d.decompress(data, limit + 1 - total)
        while True:
            total += len(chunk)
            out.append(chunk)
            if total > limit:
                raise ValueError(f"decompresses to more than {limit:,} bytes (the limit)")
            if d.eof or not d.unconsumed_tail:
                break
            chunk = d.decompress(d.unconsumed_tail, limit + 1 - total)
        if not d.eof:
            raise EOFError("compressed file ended before the end-of-stream marker")
        data = d.unused_data.lstrip(b"\x00")  # gzip allows zero padding between members
        if data and data[:2] != _GZIP_MAGIC:
            raise OSError("trailing garbage after the compressed data")
    return b"".join(out)


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a number in JSON")


def read_json(path: str | os.PathLike[str]) -> Any:
    """Read a JSON file, gzip-compressed or not. Raises ScenarioError naming the file.

    Refused before anything is read: a missing file, a directory, a FIFO or device, a file
    over `MAX_FILE_BYTES`. Refused while decoding: more than `MAX_JSON_BYTES` of JSON text
    after decompression, nesting deeper than `MAX_JSON_DEPTH`, NaN/Infinity literals, and
    every kind of corrupt gzip data, bad UTF-8 or bad JSON.
    """
    p = Path(path)
    try:
        raw = read_regular_file(p, MAX_FILE_BYTES)
    except FileRefused as exc:
        raise ScenarioError(f"{p}: {exc}") from None
    if raw[:2] == _GZIP_MAGIC:
        try:
            raw = _gunzip(raw, MAX_JSON_BYTES)
        except ValueError as exc:
            raise ScenarioError(f"{p}: refused: {exc}") from None
        except (OSError, EOFError, zlib.error) as exc:
            raise ScenarioError(f"{p}: corrupt gzip data: {exc}") from None
    elif len(raw) > MAX_JSON_BYTES:
        raise ScenarioError(f"{p}: refused: more than {MAX_JSON_BYTES:,} bytes of JSON")
    try:
        # strict UTF-8 (a leading BOM allowed): json.loads of bytes would also take
        # UTF-16 and UTF-32
        data = json.loads(raw.decode("utf-8-sig"), parse_constant=_reject_constant)
    except UnicodeDecodeError as exc:
        raise ScenarioError(f"{p}: not valid JSON: not UTF-8 text ({exc.reason} at byte "
                            f"{exc.start})") from None
    except json.JSONDecodeError as exc:
        raise ScenarioError(f"{p}: not valid JSON: {exc}") from None
    except ValueError as exc:  # an integer beyond Python's digit limit, NaN/Infinity
        raise ScenarioError(f"{p}: not valid JSON: {str(exc).splitlines()[0][:200]}") from None
    except RecursionError:  # the parser's own guard, at Python's recursion limit
        raise ScenarioError(f"{p}: refused: JSON nested deeper than {MAX_JSON_DEPTH}") from None
    except MemoryError:
        raise ScenarioError(f"{p}: cannot parse the JSON (out of memory)") from None
    depth = json_depth(data, MAX_JSON_DEPTH)
    if depth > MAX_JSON_DEPTH:
        raise ScenarioError(f"{p}: refused: JSON nested deeper than {MAX_JSON_DEPTH}")
    return data


def load_scenarios(path: str | os.PathLike[str]) -> list[Scenario]:
    """All scenarios of a file (one scenario or a list), or with 'FILE:INDEX' that one
    scenario alone. Names are 'file:index' (the index in the file)."""
    if isinstance(path, str):
        head, idx = split_index(path)
        if idx is not None:  # one scenario of the file `head` (itself never split again)
            scs = _load_file(resolve_path(head))
            if not 0 <= idx < len(scs):
                raise ScenarioError(f"{head}: index {idx} out of range (the file has "
                                    f"{len(scs)} scenarios)")
            scs[idx].file_index = idx
            return [scs[idx]]
    return _load_file(resolve_path(path))


def _load_file(p: Path) -> list[Scenario]:
    """Every scenario of the file `p`."""
    data = read_json(p)
    items = data if isinstance(data, list) else [data]
    if not items:
        raise ScenarioError(f"{p}: the file holds an empty list")
    if len(items) > MAX_SCENARIOS_PER_FILE:
        raise ScenarioError(f"{p}: {len(items):,} scenarios in one file; the limit is "
                            f"{MAX_SCENARIOS_PER_FILE:,}")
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


def check_count_fits(path: str | os.PathLike[str], sample: Scenario, count: int,
                     fmt: str = "asvnav") -> None:
    """Refuse (ScenarioError) `count` scenarios like `sample` in one file at `path` if their
    JSON would pass the readers' limits, estimated from `sample`'s own size with 10% to
    spare (before generating them all). A .json.gz is bounded by its JSON text only; its
    size on disk is checked when it is written."""
    one = len(json.dumps(sample.to_asvnav_dict() if fmt == "asvnav"
                         else sample.to_reference_dict())) + 2
    estimate = int(one * count * 1.1)
    limit = MAX_JSON_BYTES if Path(path).suffix == ".gz" else min(MAX_JSON_BYTES,
                                                                  MAX_FILE_BYTES)
    if estimate > limit:
        raise ScenarioError(
            f"{path}: {count:,} scenarios of about {one:,} bytes make about {estimate:,} "
            f"bytes of JSON; asvnav reads at most {limit:,}: write at most "
            f"{int(limit / (one * 1.1)):,} per file"
            + ("" if Path(path).suffix == ".gz" else " (or a .json.gz)"))


def save_scenarios(path: str | os.PathLike[str], scenarios: list[Scenario] | Scenario,
                   fmt: str = "asvnav") -> None:
    """Write scenarios as JSON ('.gz' suffix: gzip). fmt: 'asvnav' or 'reference'.

    The file is written to a temporary name and renamed, so a crash never leaves half a file.
    """
    if fmt not in ("asvnav", "reference"):
        raise ValueError(f"unknown scenario format {fmt!r}; use 'asvnav' or 'reference'")
    single = isinstance(scenarios, Scenario)
    items = [scenarios] if isinstance(scenarios, Scenario) else list(scenarios)
    dicts = [s.to_asvnav_dict() if fmt == "asvnav" else s.to_reference_dict() for s in items]
    payload = json.dumps(dicts[0] if single else dicts).encode()
    p = Path(path)
    text_bytes = len(payload)
    if p.suffix == ".gz":
        payload = gzip.compress(payload, mtime=0)
    # never write a file that load_scenarios would refuse
    if text_bytes > MAX_JSON_BYTES or len(payload) > MAX_FILE_BYTES:
        raise ScenarioError(
            f"{p}: {len(items):,} scenarios make {text_bytes:,} bytes of JSON "
            f"({len(payload):,} on disk); asvnav reads at most {MAX_JSON_BYTES:,} of JSON "
            f"and {MAX_FILE_BYTES:,} on disk: write fewer per file"
            + ("" if p.suffix == ".gz" else ", or a .json.gz"))
    write_bytes_atomic(p, payload)
