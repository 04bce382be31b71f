"""Ray connection helpers and the Ray executor (the optional `cluster` extra).

Nothing here imports ray at module level, and nothing outside `--ray` code paths imports
this module: a vessel host and a plain training run never load ray.

`--ray` takes one of:

- `local`: start a private single-node Ray instance in this process, bound to loopback
  (a laptop or one big machine; it ends with the command);
- `auto`: join the cluster this machine already belongs to (`ray start` on it, or the
  RAY_ADDRESS environment variable);
- `HOST:PORT` (the head's GCS address, as `ray start --head` prints it) or
  `ray://HOST:PORT` (Ray Client).

`RayExecutor.map(fn, jobs, on_done)` runs `fn(job)` as one Ray task per job and returns the
results in job order, exactly as the local process pool does: it is the executor that
`asvnav.policies.evaluate.evaluate` takes (see `Executor` there).
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

from asvnav.errors import UserError

INSTALL_HINT = "pip install 'asvnav[cluster]'"
#: How often (s) a waiting driver wakes up to refresh progress and check the head.
POLL_S = 1.0
_ADDRESS_RE = re.compile(r"^(ray://)?[A-Za-z0-9.\-\[\]:]+:\d{1,5}$")


class HeadLostError(UserError):
    """The connection to the Ray head was lost (the head node stopped or is unreachable)."""


def check_address(text: str) -> str:
    """argparse type of `--ray`: local, auto, HOST:PORT or ray://HOST:PORT."""
    import argparse

    text = text.strip()
    if text in ("local", "auto") or (_ADDRESS_RE.match(text) and len(text) <= 300):
        return text
    raise argparse.ArgumentTypeError(
        f"expected local, auto, HOST:PORT or ray://HOST:PORT, got {text!r}")


def import_ray() -> Any:
    """The ray module, or a UserError saying how to install it."""
    try:
        import ray
    except ImportError:
        raise UserError(f"--ray needs Ray, which this install does not have: {INSTALL_HINT}"
                        ) from None
    return ray


@dataclass
class ClusterInfo:
    """What the driver is connected to."""

    address: str
    """The --ray value."""
    nodes: int
    """Alive nodes."""
    cpus: float
    """CPUs of the cluster."""

    def describe(self) -> str:
        """One line for the user."""
        return (f"Ray cluster {self.address}: {self.nodes} node{'s' * (self.nodes != 1)}, "
                f"{self.cpus:g} CPU{'s' * (self.cpus != 1)}")


@contextmanager
def connect(address: str, num_cpus: int | None = None) -> Iterator[ClusterInfo]:
    """Connect to (or, for `local`, start) Ray for the duration of the block.

    num_cpus: only for `local` (default: every core). Raises UserError when Ray is missing
    or the cluster cannot be reached."""
    ray = import_ray()
    if ray.is_initialized():  # a caller (a test, a notebook) already connected: reuse it
        yield _info(ray, address)
        return
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    kwargs: dict[str, Any] = {"log_to_driver": False, "configure_logging": False}
    if address == "local":
        # a single-machine instance: loopback only (Ray otherwise binds its services to the
        # machine's network address, as for a cluster); inherited by its worker processes
        os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
        kwargs.update(num_cpus=num_cpus or os.cpu_count() or 1, include_dashboard=False)
    else:
        kwargs["address"] = address
    try:
        ray.init(**kwargs)
    except (ConnectionError, RuntimeError, ValueError, OSError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise UserError(f"--ray {address}: cannot connect to a Ray cluster ({first})"
                        ) from None
    try:
        yield _info(ray, address)
    finally:
        try:
            ray.shutdown()
        except Exception:  # noqa: BLE001 (a head that went away cannot be told goodbye)
            pass


def _info(ray: Any, address: str) -> ClusterInfo:
    nodes = [n for n in ray.nodes() if n.get("Alive")]
    return ClusterInfo(address, len(nodes), float(ray.cluster_resources().get("CPU", 0.0)))


def _task_error(exc: BaseException) -> BaseException:
    """The exception a failed Ray task should raise in the driver: the task's own
    exception where Ray can rebuild it (a UserError stays a UserError)."""
    cause = getattr(exc, "cause", None)
    if isinstance(cause, UserError):
        return cause
    return exc


def head_lost(exc: BaseException) -> bool:
    """True if `exc` means the driver lost its connection to the cluster (not a task's
    own failure)."""
    ray = import_ray()
    lost = (ray.exceptions.RaySystemError, ConnectionError)
    rpc = getattr(ray.exceptions, "RpcError", None)
    if rpc is not None:
        lost = (*lost, rpc)
    return isinstance(exc, lost) and not isinstance(exc, ray.exceptions.RayTaskError)


class RayExecutor:
    """Run work units as Ray tasks; results in job order, whatever the order they finish.

    A unit whose worker dies (its process or its whole node) is retried by Ray up to
    `max_retries` times; an exception raised by the unit itself is not retried (it would
    fail again) and is raised in the driver."""

    def __init__(self, num_cpus: float = 1.0, max_retries: int = 3) -> None:
        self.num_cpus = num_cpus
        self.max_retries = max_retries

    def map(self, fn: Callable[[Any], Any], jobs: Sequence[Any],
            on_done: Callable[[int], None] | None = None) -> list[Any]:
        """[fn(job) for job in jobs], one Ray task per job; on_done(k) as job k finishes."""
        ray = import_ray()
        remote = ray.remote(num_cpus=self.num_cpus, max_retries=self.max_retries,
                            retry_exceptions=False)(fn)
        pending = {remote.remote(job): k for k, job in enumerate(jobs)}
        results: list[Any] = [None] * len(jobs)
        try:
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1, timeout=POLL_S)
                for ref in ready:
                    k = pending.pop(ref)
                    results[k] = ray.get(ref)
                    if on_done:
                        on_done(k)
        except UserError:
            raise
        except Exception as exc:
            _cancel(ray, pending)
            if head_lost(exc):
                raise HeadLostError(
                    f"lost the Ray cluster while {len(pending)} of {len(jobs)} tasks were "
                    f"unfinished ({type(exc).__name__}): run the same command again once "
                    "the head is back") from None
            err = _task_error(exc)
            if err is exc:
                raise
            raise err from None
        return results


def _cancel(ray: Any, pending: dict[Any, int]) -> None:
    for ref in pending:
        try:
            ray.cancel(ref)
        except Exception:  # noqa: BLE001 (best effort: the cluster may be gone)
            pass


def executor_for(address: str | None) -> RayExecutor | None:
    """A RayExecutor when `--ray` was given (the caller must be inside `connect`)."""
    return None if address is None else RayExecutor()
