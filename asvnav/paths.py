"""Output paths for the commands: checked before any work is done, written atomically.

A command that runs for minutes must not find out at the end that it cannot write its
result, and a failed write must not leave half a file or a stray temporary one. Standard
library only (a vessel host imports this too).
"""

from __future__ import annotations

import contextlib
import errno
import json
import math
import os
import shutil
import stat
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, BinaryIO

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


#: Directories that the output checks created in this command, outermost first (see
#: remove_created_dirs).
_created_dirs: list[Path] = []


def forget_created_dirs() -> None:
    """Start a command: the directories created so far are kept whatever happens."""
    _created_dirs.clear()


def remove_created_dirs() -> None:
    """A command failed: remove the directories its output checks created that are still
    empty, innermost first (nothing that holds a file is touched)."""
    while _created_dirs:
        with contextlib.suppress(OSError):
            _created_dirs.pop().rmdir()


def _make_writable_dir(d: Path, what: str) -> None:
    """mkdir -p `d`, then prove it writable with a temporary file; UserError(what: why).
    The directories made are remembered for remove_created_dirs."""
    missing = []
    for ancestor in (d, *d.parents):
        if ancestor.exists():
            if not ancestor.is_dir():
                raise UserError(f"{what}: {ancestor} is not a directory")
            break
        missing.append(ancestor)
    try:
        for m in reversed(missing):
            with contextlib.suppress(FileExistsError):  # made meanwhile by someone else
                m.mkdir()
                _created_dirs.append(m)
        d.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=d, prefix=".asvnav.", suffix=".probe")
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise UserError(f"{what}: {exc.strerror or exc}") from None


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str], suffix: str = ".tmp") -> Iterator[Path]:
    """Yield a temporary path next to `path` (ending in `suffix`, for writers that tell the
    format from the name); on success it is renamed to `path`, on any error it is removed
    (so neither half a file nor a stray temporary file is left)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(dir=p.parent, prefix=f".{p.name}.", suffix=suffix)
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


def copy_file_atomic(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> None:
    """Copy the file `src` to `dst` through `atomic_path` (a reader of `dst` sees the old
    file or the new one, never half of it); a `dst` that is a symlink is written through."""
    with atomic_path(Path(dst).resolve()) as tmp:
        shutil.copyfile(src, tmp)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


class FileRefused(UserError):
    """A file that is not read: missing, not a regular file, or larger than allowed. The
    message says why, without the path (the caller prefixes it)."""


class FileMissing(FileRefused):
    """The file does not exist."""


def json_depth(value: Any, limit: int) -> int:
    """Nesting depth of parsed JSON (a scalar: 0, [1]: 1, [[1]]: 2, ...), counted without
    recursion; the walk stops as soon as the depth passes `limit` (and returns it)."""
    if not isinstance(value, list | dict):
        return 0
    deepest = 1
    stack: list[tuple[Any, int]] = [(value, 1)]
    while stack:
        obj, depth = stack.pop()
        deepest = max(deepest, depth)
        if depth > limit:
            return depth
        for item in obj.values() if isinstance(obj, dict) else obj:
            if isinstance(item, list | dict):
                stack.append((item, depth + 1))
    return deepest


#: Steps past this are not a step of a run (a run's metrics read back as hostile).
MAX_STEP = 2**62


def json_finite(value: Any) -> float | None:
    """`value` as a float if it is a finite number (not a bool), else None: a value read
    back from JSON lines is hostile (null, text, NaN, an integer past float64, nested)."""
    if isinstance(value, int | float) and not isinstance(value, bool):
        try:
            f = float(value)
        except OverflowError:
            return None
        return f if math.isfinite(f) else None
    return None


def json_step(value: Any) -> int | None:
    """`value` if it is a step (an int in 0..MAX_STEP, not a bool), else None."""
    return value if type(value) is int and 0 <= value < MAX_STEP else None


#: Largest JSON-lines file of a run read back (metrics.jsonl of a 6M-step run: a few MB).
MAX_JSONL_BYTES = 512 << 20


def read_json_lines(path: str | os.PathLike[str],
                    max_bytes: int = MAX_JSONL_BYTES) -> list[tuple[str, dict[str, Any]]]:
    """(line, object) of each line of a JSON-lines file that is a JSON object; other lines
    (cut short by a crash, not JSON, nested too deep, not an object) are skipped. A missing
    file has no lines; a FIFO, device or directory, or a file over `max_bytes`, is a
    UserError naming the path."""
    try:
        text = read_regular_file(path, max_bytes).decode("utf-8", errors="replace")
    except FileMissing:
        return []
    except FileRefused as exc:
        raise UserError(f"{path}: {exc}") from None
    out = []
    for line in text.splitlines():
        try:
            row = json.loads(line)
        except (ValueError, RecursionError):
            continue
        if isinstance(row, dict):
            out.append((line, row))
    return out


def read_json_object(path: str | os.PathLike[str], max_bytes: int = 1 << 20) -> dict[str, Any]:
    """A JSON object file of bounded size (a config.json); UserError naming the path if it
    is missing, not a regular file, too large, not JSON or not an object."""
    try:
        # strict UTF-8 (json.loads of bytes would also take UTF-16 and UTF-32)
        data = json.loads(read_regular_file(path, max_bytes).decode("utf-8-sig"))
    except FileRefused as exc:
        raise UserError(f"{path}: {exc}") from None
    except (ValueError, RecursionError) as exc:  # not JSON, not UTF-8, nested too deep
        raise UserError(f"{path}: unreadable ({str(exc)[:200]})") from None
    if not isinstance(data, dict):
        raise UserError(f"{path}: expected a JSON object")
    return data


def read_document(path: str | os.PathLike[str], max_bytes: int = 16 << 20) -> str:
    """A text document that a command rewrites (a --docs Markdown file): "" if it does not
    exist, else its text (bad UTF-8 replaced); a FIFO, device or directory, or a file over
    `max_bytes`, is a UserError naming the path."""
    try:
        return read_regular_file(path, max_bytes).decode("utf-8", errors="replace")
    except FileMissing:
        return ""
    except FileRefused as exc:
        raise UserError(f"{path}: {exc}") from None


def read_regular_file(path: str | os.PathLike[str], max_bytes: int) -> bytes:
    """The bytes of a regular file of at most `max_bytes` bytes; raises FileRefused.

    The file is opened non-blocking (a FIFO does not block the open), and its type and size
    are checked on the open descriptor before anything is read: FIFOs, devices, sockets and
    directories are refused, and so is a file larger than `max_bytes` (also one that grows
    past it while being read, or a /proc file that claims size 0).
    """
    with open_regular_file(path, max_bytes) as f:
        chunks: list[bytes] = []
        total = 0
        try:
            while True:
                chunk = f.read(min(1 << 20, max_bytes + 1 - total))
                if not chunk:
                    break
                chunks.append(chunk)
                total += len(chunk)
                if total > max_bytes:
                    raise FileRefused(f"file too large (more than {max_bytes:,} bytes)")
        except OSError as exc:
            raise FileRefused(f"cannot read: {exc.strerror or type(exc).__name__}") from None
        return b"".join(chunks)


def open_regular_file(path: str | os.PathLike[str], max_bytes: int) -> BinaryIO:
    """A binary file object (seekable, for readers like np.load) of a regular file of at
    most `max_bytes` bytes, opened and checked as `read_regular_file` does; raises
    FileRefused. The caller closes it."""
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(path, flags)
    except FileNotFoundError:
        raise FileMissing("no such file") from None
    except IsADirectoryError:
        raise FileRefused("is a directory, not a file") from None
    except OSError as exc:
        raise FileRefused(f"cannot open: {exc.strerror or type(exc).__name__}") from None
    except (ValueError, TypeError) as exc:  # embedded NUL, lone surrogate, not a path
        raise FileRefused(f"not a usable path ({type(exc).__name__})") from None
    try:
        st = os.fstat(fd)
        if stat.S_ISDIR(st.st_mode):
            raise FileRefused("is a directory, not a file")
        if not stat.S_ISREG(st.st_mode):
            raise FileRefused("not a regular file (a FIFO, device or socket is never read)")
        if st.st_size > max_bytes:
            raise FileRefused(f"file too large ({st.st_size:,} bytes; the limit is "
                              f"{max_bytes:,})")
        if hasattr(os, "set_blocking"):
            os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except OSError as exc:  # fstat or set_blocking on a descriptor that went bad
        os.close(fd)
        raise FileRefused(f"cannot read: {exc.strerror or type(exc).__name__}") from None
    except BaseException:
        os.close(fd)
        raise


def check_kind(path: str | os.PathLike[str], is_kind: Callable[[int], bool], link_why: str,
               kind_why: str) -> bool:
    """False if `path` does not exist; True if it is of the kind `is_kind` (a stat.S_IS*
    test of its mode, not following a link). A symlink ("is a symlink; {link_why}"), any
    other kind (kind_why) or an lstat error is a UserError naming the path."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return False
    except OSError as exc:
        raise UserError(f"{path}: cannot read: {exc.strerror or exc}") from None
    if stat.S_ISLNK(st.st_mode):
        raise UserError(f"{path}: is a symlink; {link_why}")
    if not is_kind(st.st_mode):
        raise UserError(f"{path}: {kind_why}")
    return True


def open_run_file(path: str | os.PathLike[str], mode: int) -> int:
    """A descriptor of the regular file `path` (a run's metrics.jsonl, its lock), created if
    missing (never truncated): opened with O_NOFOLLOW and O_NONBLOCK, its type checked on
    the descriptor. A symlink, FIFO, device or directory is a UserError."""
    flags = (mode | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0)
             | getattr(os, "O_CLOEXEC", 0))
    try:
        fd = os.open(path, flags, 0o666)
    except OSError as exc:
        why = ("is a symlink (never followed)" if exc.errno == errno.ELOOP
               else "not a regular file (a FIFO with no reader)" if exc.errno == errno.ENXIO
               else exc.strerror or type(exc).__name__)
        raise UserError(f"{path}: cannot open: {why}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise UserError(f"{path}: not a regular file (a FIFO, device or socket is never "
                            "used)")
        os.set_blocking(fd, True)
    except BaseException:
        os.close(fd)
        raise
    return fd
