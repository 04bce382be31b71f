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

Attempts: every start of a task is a *task line* (`task_line`: node, pid, time), numbered
by `number_attempt`: 1 + the earlier starts of the same task in this invocation on record,
or 1 + Ray's own count of the task's earlier attempts where that is higher (it includes a
start that died before it was noted); 2+ is a retry. A training seed keeps its lines in
its metrics.jsonl (`asvnav.training.sweep`); the executor's tasks, which have no run
directory, send theirs to a `TaskLedger` actor on the head node (without waiting, where
Ray counts the attempts), and the executor lists the retried tasks (`RayExecutor.retries`).
"""

from __future__ import annotations

import logging
import math
import os
import re
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

from asvnav import BLAS_THREADS_DEFAULT
from asvnav.errors import UserError, printable

log = logging.getLogger(__name__)

INSTALL_HINT = "pip install 'asvnav[cluster]'"
#: How often (s) a waiting driver wakes up to refresh progress and check the head.
POLL_S = 1.0
_ADDRESS_RE = re.compile(r"^(ray://)?[A-Za-z0-9.\-\[\]:]+:\d{1,5}$")


class HeadLostError(UserError):
    """The connection to the Ray head was lost (the head node stopped or is unreachable):
    exit code 3, as when the watchdog gives up (docs/cluster.md)."""

    exit_code = 3


def check_address(text: str) -> str:
    """argparse type of `--ray`: local, auto, HOST:PORT or ray://HOST:PORT."""
    import argparse

    text = text.strip()
    if text in ("local", "auto"):
        return text
    if _ADDRESS_RE.match(text) and len(text) <= 300:
        port = int(text.rpartition(":")[2])
        if 1 <= port <= 65535:
            return text
        raise argparse.ArgumentTypeError(f"{text!r}: port {port} is not a TCP port "
                                         "(1..65535)")
    raise argparse.ArgumentTypeError(
        f"expected local, auto, HOST:PORT or ray://HOST:PORT, got {printable(repr(text), 200)}")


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
    or the cluster cannot be reached, or when Ray's reconnect timeout is set to a bad
    value (checked before anything starts)."""
    reconnect_timeout_s()
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    # every worker, on every node, starts with the driver's BLAS setting (one thread unless
    # the user said otherwise): a node's workers do not inherit the driver's environment,
    # and Ray's per-task OMP_NUM_THREADS is read by OpenBLAS only in a worker's first task
    blas = os.environ.get("OPENBLAS_NUM_THREADS", BLAS_THREADS_DEFAULT)
    kwargs: dict[str, Any] = {"log_to_driver": False, "configure_logging": False,
                              "runtime_env": {"env_vars": {"OPENBLAS_NUM_THREADS": blas}}}
    restore = None
    if address == "local":
        # A single-machine instance: loopback only. On Linux Ray binds its services to the
        # machine's network address, as for a cluster; its switch for single-machine
        # platforms (read when ray is imported, and inherited by its worker processes)
        # makes it use 127.0.0.1.
        restore = os.environ.get(_SINGLE_HOST_ENV)
        os.environ[_SINGLE_HOST_ENV] = "0"
        # address="local": always a new instance, never the latest `ray start` cluster of
        # this machine, which a bare ray.init() would connect to
        kwargs.update(address="local", num_cpus=num_cpus or os.cpu_count() or 1,
                      include_dashboard=False)
    else:
        kwargs["address"] = address
    ray = import_ray()
    if ray.is_initialized():  # a caller (a test, a notebook) already connected: reuse it
        if address == "local":
            _restore_env(restore)
        yield _info(ray, address)
        return
    constants = getattr(getattr(ray, "_private", None), "ray_constants", None)
    was_cluster = getattr(constants, "ENABLE_RAY_CLUSTER", None)
    if address == "local" and was_cluster:  # ray was imported before the switch was set
        constants.ENABLE_RAY_CLUSTER = False  # type: ignore[union-attr]
    try:
        ray.init(**kwargs)
    except (ConnectionError, RuntimeError, ValueError, OSError) as exc:
        if address == "local":
            _restore_env(restore)
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise UserError(f"--ray {address}: cannot connect to a Ray cluster ({first})"
                        ) from None
    watchdog = None if address.startswith("ray://") else HeadWatchdog(ray, address)
    try:
        yield _info(ray, address)
    finally:
        if watchdog is not None:
            watchdog.stop()
        try:
            ray.shutdown()
        except Exception:  # noqa: BLE001 (a head that went away cannot be told goodbye)
            pass
        if address == "local":
            _restore_env(restore)
            if was_cluster is not None:
                constants.ENABLE_RAY_CLUSTER = was_cluster  # type: ignore[union-attr]


_SINGLE_HOST_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"


def _restore_env(value: str | None) -> None:
    if value is None:
        os.environ.pop(_SINGLE_HOST_ENV, None)
    else:
        os.environ[_SINGLE_HOST_ENV] = value


#: Ray's own setting of how long a worker waits for a lost GCS (its default: 60 s).
RECONNECT_TIMEOUT_ENV = "RAY_gcs_rpc_server_reconnect_timeout_s"


def reconnect_timeout_s() -> float:
    """Ray's GCS reconnect timeout in seconds, from RECONNECT_TIMEOUT_ENV (default 60).
    Raises UserError if it is set to anything but a positive finite number."""
    raw = os.environ.get(RECONNECT_TIMEOUT_ENV)
    if raw is None or raw.strip() == "":
        return 60.0
    try:
        value = float(raw)
    except ValueError:
        value = math.nan
    if not math.isfinite(value) or value <= 0:
        raise UserError(f"{RECONNECT_TIMEOUT_ENV}={printable(raw, 40)!s} is not a positive "
                        "number of seconds")
    return value


class HeadWatchdog:
    """Ends the command with a clear message when the Ray head stops answering.

    Without it, Ray's core worker ends the driver process by itself once the head's GCS
    has been unreachable for `gcs_rpc_server_reconnect_timeout_s` (default 60 s), with a
    log line about the GCS and exit code 1. The watchdog probes the GCS port every
    second and, after `grace_s` seconds without an answer (less than Ray's timeout),
    prints `HEAD_LOST_MESSAGE` and exits with code 3. Work already written to disk (the
    finished seeds, the checkpoints) is kept: running the same command again resumes."""

    def __init__(self, ray: Any, address: str, grace_s: float | None = None) -> None:
        import threading

        self.address = address
        try:
            host, _, port = str(ray.get_runtime_context().gcs_address).rpartition(":")
            self.target: tuple[str, int] | None = (host.strip("[]"), int(port))
        except (AttributeError, ValueError, TypeError):
            self.target = None
        ray_timeout = reconnect_timeout_s()
        self.grace_s = grace_s if grace_s is not None else max(2.0, min(10.0,
                                                                        ray_timeout - 3))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, daemon=True,
                                        name="asvnav-ray-head-watchdog")
        if self.target is not None:
            self._thread.start()

    def _alive(self) -> bool:
        import socket

        assert self.target is not None
        try:
            with socket.create_connection(self.target, timeout=2.0):
                return True
        except OSError:
            return False

    def _watch(self) -> None:
        import sys
        import time

        down_since: float | None = None
        while not self._stop.wait(1.0):
            if self._alive():
                down_since = None
                continue
            now = time.monotonic()
            down_since = down_since or now
            if now - down_since >= self.grace_s and not self._stop.is_set():
                print(f"asvnav: error: lost the Ray head at {self.address} (its GCS at "
                      f"{self.target[0]}:{self.target[1]} has not answered for "  # type: ignore[index]
                      f"{self.grace_s:.0f} s): {HEAD_LOST_MESSAGE}", file=sys.stderr,
                      flush=True)
                os._exit(3)

    def stop(self) -> None:
        """Stop watching (the command is done with the cluster)."""
        self._stop.set()


#: What a user does after losing the head.
HEAD_LOST_MESSAGE = ("work already written (finished seeds, checkpoints) is kept; start the "
                     "cluster again and run the same command to resume the rest")


def node_id() -> str:
    """The Ray node id of this process inside a Ray task, else the host name (a label)."""
    import socket
    import sys

    ray = sys.modules.get("ray")  # never imported here: a local run does not load ray
    try:
        if ray is not None and ray.is_initialized():
            return str(ray.get_runtime_context().get_node_id())
    except Exception:  # noqa: BLE001 (only a label)
        pass
    return socket.gethostname()


def ray_attempt() -> int | None:
    """Ray's count of the earlier attempts of the task this process runs (0 on its first),
    or None outside a Ray task or where Ray has no such count.

    The count is Ray's own, so it includes an attempt killed before it could note its
    start anywhere. It is read through `CoreWorker.get_current_task_attempt_number`, a
    private API of Ray 2.x (checked against the real thing by tests/test_sweep.py)."""
    import sys

    ray = sys.modules.get("ray")  # never imported here: a local run does not load ray
    try:
        if ray is None or not ray.is_initialized():
            return None
        worker = ray._private.worker.global_worker
        if worker.mode != ray.WORKER_MODE:  # the driver runs no task
            return None
        n = worker.core_worker.get_current_task_attempt_number()
    except Exception:  # noqa: BLE001 (another Ray: the task's own record still counts)
        return None
    return n if isinstance(n, int) and n >= 0 else None


def task_line(run_id: str, executor: str, **extra: Any) -> dict[str, Any]:
    """The record of one start of a task, made where it runs (not yet numbered); in a
    Ray task it holds Ray's count of the earlier attempts too (`ray_attempt`)."""
    import time

    line = {"time": time.time(), "event": "task", "sweep_id": run_id, "executor": executor,
            "node": node_id(), "pid": os.getpid(), **extra}
    earlier = ray_attempt()
    if earlier is not None:
        line["ray_attempt"] = earlier
    return line


def number_attempt(earlier: Sequence[dict[str, Any]], line: dict[str, Any]
                   ) -> dict[str, Any]:
    """`line` with its attempt and retry (attempt > 1) set; earlier: the task's lines on
    record (any invocation).

    The attempt is 1 + the earlier starts of this invocation (`sweep_id`) on record, or
    1 + Ray's count (`ray_attempt`) where that is higher: a worker killed as its task began
    leaves no line, but Ray counted it."""
    attempt = 1 + sum(1 for r in earlier if r.get("event") == "task"
                      and r.get("sweep_id") == line.get("sweep_id"))
    counted = line.get("ray_attempt")
    if isinstance(counted, int) and not isinstance(counted, bool) and counted >= 0:
        attempt = max(attempt, 1 + counted)
    return {**line, "attempt": attempt, "retry": attempt > 1}


class TaskLedger:
    """Ray actor (on the head node, `head_actor`): the task lines of every task, by key."""

    def __init__(self) -> None:
        self.lines: dict[Any, list[dict[str, Any]]] = {}

    def start(self, key: Any, line: dict[str, Any]) -> dict[str, Any]:
        """Number and keep a start of task `key`; returns the numbered line."""
        done = self.lines.setdefault(key, [])
        line = number_attempt(done, line)
        done.append(line)
        return line

    def starts(self, key: Any) -> list[dict[str, Any]]:
        """Every start of task `key`, in order."""
        return self.lines.get(key, [])


def head_actor(ray: Any, cls: type) -> Any:
    """A 0-CPU actor of class cls on the head node (where the GCS runs: if it goes, the
    command ends anyway, see `HeadWatchdog`), else on the driver's node.

    Not simply the driver's node: on one host every node has the same address, and the
    driver may be attached to a worker node's raylet, which a fault test kills."""
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    head = next((n["NodeID"] for n in ray.nodes() if n.get("Alive")
                 and "node:__internal_head__" in n.get("Resources", {})),
                ray.get_runtime_context().get_node_id())
    return ray.remote(num_cpus=0)(cls).options(
        scheduling_strategy=NodeAffinitySchedulingStrategy(head, soft=True)).remote()


def _info(ray: Any, address: str) -> ClusterInfo:
    nodes = [n for n in ray.nodes() if n.get("Alive")]
    return ClusterInfo(address, len(nodes), float(ray.cluster_resources().get("CPU", 0.0)))


#: Ray's errors for a task whose worker or node died (after its retries), by name.
#: (Not LocalRayletDiedError: the driver's own raylet is gone, so the cluster is lost.)
WORKER_DIED = ("WorkerCrashedError", "NodeDiedError", "OutOfMemoryError")


def task_failure(exc: BaseException, what: str, retries: int, hint: str = "") -> BaseException:
    """The exception to raise in the driver when `ray.get` of task `what` raised `exc`.

    A task's own UserError comes back from Ray as a RayTaskError that is also a UserError
    and whose text is the worker's whole traceback: the task's own error (its `cause`) is
    returned instead, one line. A task whose worker or node kept dying (Ray gave up after
    `retries` retries) is a one-line UserError naming it (then `hint`). Anything else
    (a bug in a task, a lost head) is `exc` itself."""
    ray = import_ray()
    if isinstance(exc, ray.exceptions.RayTaskError):
        cause = getattr(exc, "cause", None)
        return cause if isinstance(cause, UserError) else exc
    died = tuple(t for t in (getattr(ray.exceptions, n, None) for n in WORKER_DIED)
                 if isinstance(t, type))
    if died and isinstance(exc, died):
        first = next((line.strip() for line in str(exc).splitlines() if line.strip()), "")
        return UserError(f"{what}: its worker or node died, and Ray gave up on it after at "
                         f"most {retries} retries ({type(exc).__name__}: "
                         f"{printable(first, 200)}){'; ' + hint if hint else ''}")
    return exc


def head_lost(exc: BaseException) -> bool:
    """True if `exc` means the driver lost its connection to the cluster (not a task's
    own failure)."""
    ray = import_ray()
    lost: tuple[type, ...] = (ray.exceptions.RaySystemError, ConnectionError)
    for name in ("RpcError", "LocalRayletDiedError"):  # the driver's own raylet: gone too
        kind = getattr(ray.exceptions, name, None)
        if isinstance(kind, type):
            lost = (*lost, kind)
    return isinstance(exc, lost) and not isinstance(exc, ray.exceptions.RayTaskError)


class RayExecutor:
    """Run work units as Ray tasks; results in job order, whatever the order they finish.

    A unit whose worker dies (its process or its whole node) is retried by Ray up to
    `max_retries` times; an exception raised by the unit itself is not retried (it would
    fail again) and is raised in the driver (a UserError as its own one line); a unit whose
    worker died on every attempt is a one-line UserError (`task_failure`). Each start of a
    unit is numbered in a `TaskLedger`; a unit whose result came from attempt 2 or later is
    listed in `retries` and passed to `on_retry(job, retry)` when it finishes."""

    def __init__(self, num_cpus: float = 1.0, max_retries: int = 3,
                 on_retry: Callable[[Any, dict[str, Any]], None] | None = None,
                 describe: Callable[[Any], str] | None = None) -> None:
        self.num_cpus = num_cpus
        self.max_retries = max_retries
        self.on_retry = on_retry
        self.describe = describe
        """A unit's name in the error of a unit whose worker kept dying."""
        self.run_id = _new_id()
        """Id of this executor's tasks in their task lines."""
        self.retries: list[dict[str, Any]] = []
        """One entry per retried unit, in the order they finished: batch (map call
        number), task (job index), attempts (Ray's count of its attempts: at least the
        starts on record), starts (the task lines of every start on record, the one that
        gave the result last; fewer than attempts where a worker died before it noted its
        start) and starts_complete (False if the ledger could not be read, and starts
        holds only the last)."""
        self._ledger: Any = None
        self.tasks_per_node: dict[str, int] = {}
        """Node id -> tasks it ran (over every map call)."""
        self.batches: list[int] = []
        """Tasks submitted by each map call, in call order (all of a call's at once)."""
        self.shared_puts = 0
        """Objects that several jobs hold and that were sent to the cluster once."""
        self._remote: Any = None

    def map(self, fn: Callable[[Any], Any], jobs: Sequence[Any],
            on_done: Callable[[int], None] | None = None) -> list[Any]:
        """[fn(job) for job in jobs], one Ray task per job; on_done(k) as job k finishes.

        fn goes to the cluster once per call; so does each list, dict or array that
        several tuple jobs hold (the same object, e.g. the scenario chunk that every seed
        and method of an experiment runs): the tasks get a reference to it."""
        ray = import_ray()
        pending: dict[Any, int] = {}
        results: list[Any] = [None] * len(jobs)
        batch = len(self.batches)
        done = 0
        try:  # the head may go away while the work is sent too, not only while it runs
            if self._remote is None:  # one remote function per executor: exported once
                self._remote = ray.remote(num_cpus=self.num_cpus,
                                          max_retries=self.max_retries,
                                          retry_exceptions=False)(_on_node)
            if self._ledger is None:
                self._ledger = head_actor(ray, TaskLedger)
            fn_ref = ray.put(fn)
            cwd = os.getcwd()
            parts = _share(ray, jobs)
            self.shared_puts += parts.puts
            start = (self._ledger, self.run_id, batch)
            for k, job in enumerate(jobs):
                pending[self._remote.remote(fn_ref, cwd, start, k, *parts.args(job))] = k
            self.batches.append(len(pending))
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1, timeout=POLL_S)
                for ref in ready:
                    k = pending.pop(ref)
                    try:
                        line, results[k] = ray.get(ref)
                    except Exception as exc:  # noqa: BLE001 (sorted out by task_failure)
                        err = task_failure(exc, self._describe(k, jobs[k], batch),
                                           self.max_retries)
                        if err is exc:
                            raise
                        raise err from None
                    done += 1
                    node = printable(line["node"], 80)  # a worker's report, quoted in logs
                    self.tasks_per_node[node] = self.tasks_per_node.get(node, 0) + 1
                    log.info("task %d of call %d: result taken from attempt %s on node %s, "
                             "pid %s", k, batch, line.get("attempt"), node, line.get("pid"))
                    if line.get("retry"):
                        self._retried(ray, batch, k, jobs[k], line)
                    if on_done:
                        on_done(k)
        except Exception as exc:
            _cancel(ray, pending)  # the other units of a call that failed are not wanted
            if not isinstance(exc, UserError) and head_lost(exc):
                raise HeadLostError(
                    f"lost the Ray cluster while {len(jobs) - done} of {len(jobs)} tasks were "
                    f"unfinished ({type(exc).__name__}): run the same command again once "
                    "the head is back") from None
            raise
        return results

    def _describe(self, k: int, job: Any, batch: int) -> str:
        """A unit's name in an error: `describe(job)` if given, else its numbers."""
        if self.describe is not None:
            try:
                return self.describe(job)
            except Exception:  # noqa: BLE001 (only a name)
                pass
        return f"Ray task {k} of call {batch}"

    def _retried(self, ray: Any, batch: int, k: int, job: Any, line: dict[str, Any]) -> None:
        try:
            starts = list(ray.get(self._ledger.starts.remote((batch, k)), timeout=10))
            complete = True
        except Exception:  # noqa: BLE001 (the record is what the task itself said)
            starts, complete = [], False
        if not starts or starts[-1] != line:  # its line has not reached the ledger yet
            starts = [*starts, line]
        retry = {"batch": batch, "task": k, "attempts": line["attempt"], "starts": starts,
                 "starts_complete": complete}
        self.retries.append(retry)
        if self.on_retry is not None:
            self.on_retry(job, retry)

    def report(self) -> dict[str, Any]:
        """What ran where, for a results file: tasks, tasks per node, retries."""
        return {"tasks": sum(self.tasks_per_node.values()),
                "tasks_per_node": dict(self.tasks_per_node),
                "retries": list(self.retries)}


def _new_id() -> str:
    import uuid

    return uuid.uuid4().hex[:12]


class _Shared:
    """Task arguments of the jobs of one map call, with shared objects put once."""

    def __init__(self, refs: dict[int, Any]) -> None:
        self.refs = refs
        self.puts = len(refs)

    def args(self, job: Any) -> tuple[Any, ...]:
        """The task's arguments after (fn, cwd): True and a tuple job's items (ObjectRefs
        for the shared ones, which Ray resolves before the task runs), or False and the
        job itself."""
        if not isinstance(job, tuple):
            return (False, job)
        return (True, *(self.refs.get(id(x), x) for x in job))


def _share(ray: Any, jobs: Sequence[Any]) -> _Shared:
    """Put every list, dict or ndarray that two or more tuple jobs hold (by identity)."""
    import numpy as np

    seen: dict[int, int] = {}
    objects: dict[int, Any] = {}
    for job in jobs:
        if isinstance(job, tuple):
            for x in job:
                if isinstance(x, list | dict | np.ndarray):
                    seen[id(x)] = seen.get(id(x), 0) + 1
                    objects[id(x)] = x
    return _Shared({i: ray.put(objects[i]) for i, n in seen.items() if n > 1})


def _on_node(fn: Callable[[Any], Any], cwd: str, start: tuple[Any, str, int], k: int,
             is_tuple: bool, *items: Any) -> tuple[dict[str, Any], Any]:
    """The Ray task: (its numbered task line, fn(job)), run in the driver's working
    directory where this node has it (so relative paths, e.g. a model file, mean the same
    as on the driver; a worker runs one task at a time). start: (ledger, run id, batch);
    the task notes its start in the ledger first. See `_Shared.args`."""
    import ray

    ledger, run_id, batch = start
    line = task_line(run_id, "ray", task=k, batch=batch)
    if "ray_attempt" in line:
        # numbered by Ray's own count; the ledger keeps the line, and the task does not
        # wait for it: a task blocked in ray.get lends its CPU, and Ray would start
        # another task on this node meanwhile
        line = number_attempt([], line)
        ledger.start.remote((batch, k), line)
    else:  # a Ray without the count: the ledger numbers the starts it has seen
        try:
            line = ray.get(ledger.start.remote((batch, k), line), timeout=30)
        except Exception:  # noqa: BLE001 (not on record: unnumbered, the result counts)
            line = {**line, "attempt": None, "retry": False}
    job = tuple(items) if is_tuple else items[0]
    enter_directory(cwd)
    return line, fn(job)


def enter_directory(cwd: str) -> None:
    """chdir to the driver's working directory if this node has it (shared file system)."""
    if cwd and os.path.isdir(cwd) and os.getcwd() != cwd:
        os.chdir(cwd)


def _cancel(ray: Any, pending: dict[Any, int]) -> None:
    for ref in pending:
        try:
            ray.cancel(ref)
        except Exception:  # noqa: BLE001 (best effort: the cluster may be gone)
            pass


def executor_for(address: str | None) -> RayExecutor | None:
    """A RayExecutor when `--ray` was given (the caller must be inside `connect`)."""
    return None if address is None else RayExecutor()
