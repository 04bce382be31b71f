"""Starting and stopping `asvnav vessel` processes (demo, benchmark, tests).

Each vessel runs in its own process group (``start_new_session``), so that stopping it
reaches whatever it started too; `VesselFleet.stop` sends SIGTERM to every group, waits, and
SIGKILLs what is left. Use the fleet as a context manager: it stops even on Ctrl-C. If this
process dies without stopping them (SIGKILL), each `asvnav` child gets SIGTERM from the
kernel (`asvnav.lifeline`), when the fleet was started from the main thread.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import socket
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from types import TracebackType
from typing import IO

from asvnav import lifeline
from asvnav.paths import open_run_file

log = logging.getLogger(__name__)


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free on `host` a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def vessel_command(vessel: int, run: str, policy: str, connect: Sequence[str] = (),
                   model: str | None = None, extra: Sequence[str] = (),
                   multicast: bool = False) -> list[str]:
    """argv of `asvnav vessel` for one vessel (run with this Python)."""
    cmd = [sys.executable, "-m", "asvnav", "vessel", "--id", str(vessel), "--run", run,
           "--policy", policy]
    if model is not None:
        cmd += ["--model", str(model)]
    for ep in connect:
        cmd += ["--connect", ep]
    if not multicast:
        cmd.append("--no-multicast-scouting")
    return cmd + list(extra)


_DEFERRED = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
#: Most bytes of a child's log that `log_tail` reads (from its end).
TAIL_BYTES = 64 * 1024


@contextlib.contextmanager
def _signals_deferred() -> Iterator[None]:
    """Hold SIGINT/SIGTERM/SIGHUP back while inside, then deliver them to the old handlers.

    Only on the main thread (elsewhere Python cannot change handlers; nothing is deferred).
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending: list[int] = []
    old = {sig: signal.signal(sig, lambda s, f: pending.append(s)) for sig in _DEFERRED}
    try:
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
        for signum in pending:
            signal.raise_signal(signum)


class VesselFleet:
    """A set of child processes, each in its own process group; stopped as a whole."""

    def __init__(self, log_dir: str | os.PathLike[str] | None = None) -> None:
        """log_dir: where each child's output goes (<log_dir>/<name>.log); None: discarded."""
        self.log_dir = Path(log_dir) if log_dir is not None else None
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self._logs: dict[str, Path] = {}

    def start(self, name: str, argv: Sequence[str], env: dict[str, str] | None = None
              ) -> subprocess.Popen[bytes]:
        """Start `argv` as child `name` in a new process group; an `asvnav` child ends
        with this process (`asvnav.lifeline`)."""
        out: int | IO[bytes] = subprocess.DEVNULL
        fh = None
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            path = self.log_dir / f"{name}.log"
            fd = open_run_file(path, os.O_WRONLY)  # never through a planted symlink or FIFO
            fh = os.fdopen(fd, "wb")  # the child keeps it; closed below
            try:
                fh.truncate(0)
            except BaseException:
                fh.close()
                raise
            self._logs[name] = path
            out = fh
        with _signals_deferred():  # a Ctrl-C now must not orphan an unregistered child
            try:
                proc = subprocess.Popen(list(argv), stdin=subprocess.DEVNULL, stdout=out,
                                        stderr=subprocess.STDOUT, start_new_session=True,
                                        env=lifeline.child_env(env))
            finally:
                if fh is not None:
                    fh.close()
            self.procs[name] = proc
        log.debug("started %s (pid %d): %s", name, proc.pid, " ".join(argv))
        return proc

    def dead(self) -> dict[str, int]:
        """Children that have exited: {name: return code}."""
        return {n: p.returncode for n, p in self.procs.items() if p.poll() is not None}

    def log_tail(self, name: str, lines: int = 8) -> str:
        """The last lines of child `name`'s output, from at most its last `TAIL_BYTES`
        ('' if not logged, or if the log is no longer a regular file of its own)."""
        path = self._logs.get(name)
        if path is None:
            return ""
        flags = os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_NOFOLLOW", 0) | os.O_CLOEXEC
        try:
            fd = os.open(path, flags)
        except OSError:
            return ""
        try:
            st = os.fstat(fd)
            if not stat.S_ISREG(st.st_mode):
                return ""
            data = os.pread(fd, TAIL_BYTES, max(0, st.st_size - TAIL_BYTES))
        except OSError:
            return ""
        finally:
            os.close(fd)
        return "\n".join(data.decode(errors="replace").splitlines()[-lines:])

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        """Send `sig` to child `name`'s process group."""
        proc = self.procs[name]
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            pass

    def stop(self, timeout: float = 5.0) -> None:
        """SIGTERM every child's group, wait up to `timeout` s, then SIGKILL the rest."""
        for name, proc in self.procs.items():
            if proc.poll() is None:
                self.kill(name, signal.SIGTERM)
        end = time.monotonic() + timeout
        for name, proc in self.procs.items():
            try:
                proc.wait(max(0.0, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("%s (pid %d) ignored SIGTERM; killing it", name, proc.pid)
                self.kill(name, signal.SIGKILL)
                proc.wait(5)
            # the group may hold grandchildren: make sure they are gone too
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass

    def __enter__(self) -> VesselFleet:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()
