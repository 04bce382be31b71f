"""Output paths for the commands: checked before any work is done, written atomically.

A command that runs for minutes must not find out at the end that it cannot write its
result, and a failed write must not leave half a file or a stray temporary one. Standard
library only (a vessel host imports this too).
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

from asvnav.errors import UserError


def check_output_file(path: str | os.PathLike[str], suffixes: tuple[str, ...] = ()) -> Path:
    """Check that a file can be written at `path` and return it as a Path.

    `suffixes` (e.g. (".json", ".json.gz")), when given, are the accepted endings (case
    insensitive). Missing parent directories are created (as `mkdir -p`), then a temporary
    file is created and removed in the parent to prove it writable. Raises UserError.
    """
    text = os.fspath(path)
    if not text.strip():
        raise UserError("output path is empty")
    p = Path(text)
    if suffixes and not p.name.lower().endswith(tuple(s.lower() for s in suffixes)):
        raise UserError(f"{p}: the output must end with {' or '.join(suffixes)}")
    if p.is_dir():
        raise UserError(f"{p}: is a directory; give a file name")
    _make_writable_dir(p.parent, f"cannot write {p}")
    return p


def check_output_dir(path: str | os.PathLike[str]) -> Path:
    """Check that `path` is (or can be made) a writable directory; create it. Raises UserError."""
    text = os.fspath(path)
    if not text.strip():
        raise UserError("output directory is empty")
    p = Path(text)
    if p.exists() and not p.is_dir():
        raise UserError(f"{p}: exists and is not a directory")
    _make_writable_dir(p, f"cannot write in {p}")
    return p


def _make_writable_dir(d: Path, what: str) -> None:
    """mkdir -p `d`, then prove it writable with a temporary file; UserError(what: why)."""
    for ancestor in (d, *d.parents):
        if ancestor.exists():
            if not ancestor.is_dir():
                raise UserError(f"{what}: {ancestor} is not a directory")
            break
    try:
        d.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=d, prefix=".asvnav.", suffix=".probe")
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise UserError(f"{what}: {exc.strerror or exc}") from None


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path next to `path`; on success it is renamed to `path`, on any
    error it is removed (so neither half a file nor a stray temporary file is left)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(dir=p.parent, prefix=f".{p.name}.", suffix=".tmp")
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, p)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def write_bytes_atomic(path: str | os.PathLike[str], data: bytes) -> None:
    """Write `data` to `path` through `atomic_path`."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask
