"""Multi-seed training sweeps: `asvnav sweep FILE.toml [--ray ...]` and `asvnav train
--seeds A-B --ray ...`.

A *seed job* trains one seed of one configuration into its own run directory, exactly as
`asvnav train` does (config.json, metrics.jsonl, checkpoints/), and resumes from that
directory's latest checkpoint when it is run again: after a retry (its worker or node
died), or when the whole sweep is started again after a stop. Every start of a seed job
appends a `{"event": "task", ...}` line to the run's metrics.jsonl (sweep id, attempt,
node, the step it resumed from), so retries are on record. A finished seed is not trained
again.

Seed jobs run in this process (or `--procs` processes), or as Ray tasks (`--ray`, see
`asvnav.cluster`): Ray retries a task whose worker or node dies. Results (the table, the
learning curves) are read from the run directories; when the nodes share no file system
with the driver, each task sends its run's config.json, metrics.jsonl and checkpoints back
with its result and the driver writes them under its own output directory.

The sweep file (TOML):

    name = "risk"              # optional (default: the file's stem)
    out = "sweeps/risk"        # optional (default: sweeps/<name>, relative to the cwd)
    seeds = "1-30"             # or [1, 2, 3]: the seeds of every configuration

    [base]                     # TrainConfig fields shared by every configuration
    algo = "iqn"
    total_steps = 6000000

    [grid]                     # every combination of these values is one configuration
    cvar = [1.0, 0.5]

    [[configs]]                # and/or a list of configurations (name optional)
    name = "dqn"
    algo = "dqn"
    seeds = [1, 2]             # optional: this configuration's own seeds

Layout: OUT/<configuration>/seed-<s>/ (run directories), OUT/sweep.json (the resolved
sweep), OUT/results.json and OUT/results.md (the table: mean and standard deviation over
seeds per configuration), OUT/curves/<configuration>.png (learning curves).
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import math
import os
import re
import stat
import threading
import time
import tomllib
import unicodedata
import uuid
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from asvnav.cluster import number_attempt, task_line
from asvnav.errors import UserError, printable
from asvnav.paths import (
    FileRefused,
    check_kind,
    json_finite,
    json_step,
    open_run_file,
    read_json_lines,
    read_json_object,
    read_regular_file,
    write_bytes_atomic,
)
from asvnav.training import config as C

METRICS = "metrics.jsonl"
CONFIG = "config.json"
LATEST = "checkpoints/latest.pt"
MARKER = ".sweep-driver"
#: Files a task sends back when the driver cannot see its run directory.
GATHERED = ("config.json", "metrics.jsonl", "checkpoints/latest.pt", "checkpoints/best.pt")
MAX_SWEEP_BYTES = 1 << 20
MAX_SEEDS = 10_000
MAX_CONFIGS = 10_000
MAX_SEED = 2**31 - 1
#: Times Ray runs a seed's task again after its worker or node died.
RAY_RETRIES = 3
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._=,+-]{0,127}$")
#: What the sweep writes in OUT besides the configurations' directories: no configuration
#: takes one of these names (in any case: a file system may ignore it).
OUT_FILES = ("results.json", "results.md", "sweep.json", "curves")


# =====================================================================================
# Seeds
# =====================================================================================


def parse_seeds(items: Sequence[str | int], what: str = "--seeds") -> list[int]:
    """Seeds from items like 3, "7", "1-30" (inclusive); duplicates are an error."""
    seeds: list[int] = []
    for item in items:
        if isinstance(item, bool):
            raise UserError(f"{what}: expected seeds, got {item!r}")
        if isinstance(item, int):
            lo = hi = item
        elif isinstance(item, str):
            m = re.fullmatch(r"\s*(\d{1,10})\s*(?:-\s*(\d{1,10})\s*)?", item)
            if m is None:
                raise UserError(f"{what}: expected a seed or a range like 1-30, got {item!r}")
            lo = int(m[1])
            hi = int(m[2]) if m[2] is not None else lo
        else:
            raise UserError(f"{what}: expected seeds, got {item!r}")
        if not 0 <= lo <= hi <= MAX_SEED:
            raise UserError(f"{what}: {item!r} is not a range of seeds in 0..{MAX_SEED}")
        if hi - lo + 1 + len(seeds) > MAX_SEEDS:
            raise UserError(f"{what}: more than {MAX_SEEDS} seeds")
        seeds.extend(range(lo, hi + 1))
    if not seeds:
        raise UserError(f"{what}: no seeds")
    dup = sorted(s for s, n in Counter(seeds).items() if n > 1)
    if dup:
        raise UserError(f"{what} has duplicates: {dup[:10]}")
    return seeds


def seeds_argument(text: str) -> list[int]:
    """argparse type: one seed or an inclusive range A-B."""
    try:
        return parse_seeds([text])
    except UserError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("--seeds: ")) from None


# =====================================================================================
# Seed jobs: one seed of one configuration, in a worker
# =====================================================================================


@dataclass
class SeedJob:
    """One seed's training, as sent to a worker (plain values only)."""

    name: str
    """Configuration name ("" for `asvnav train`)."""
    seed: int
    config: dict[str, Any]
    """TrainConfig as a dict (its seed is `seed`)."""
    run_dir: str
    until: int | None = None
    sweep_id: str = ""
    """Id of this invocation of the sweep (a new one every run of the command)."""
    executor: str = "local"
    """local or ray (recorded in the task line)."""
    board: Any = None
    """Ray actor collecting progress (None: no live progress)."""
    progress: bool = True
    """Local runs: the trainer's progress bar."""
    cwd: str = ""
    """The driver's working directory (relative paths mean the same on a worker that
    shares its file system)."""

    @property
    def label(self) -> str:
        """configuration/seed for messages."""
        return f"{self.name}/seed-{self.seed}" if self.name else f"seed {self.seed}"


def _read_lines(path: Path) -> list[dict[str, Any]]:
    """The JSON objects of a metrics.jsonl (asvnav.paths.read_json_lines)."""
    return [row for _, row in read_json_lines(path)]


def check_run_config(run_dir: Path, cfg: C.TrainConfig) -> bool:
    """False if `run_dir` holds no config.json; True if it holds a run of `cfg` (the same
    learning settings). Raises UserError if it holds another configuration's run: its
    results are never reported, resumed or skipped as this configuration's."""
    cfg_path = run_dir / CONFIG
    if not cfg_path.exists() and not cfg_path.is_symlink():
        return False
    old, new = C.learning_dict(read_json_object(cfg_path)), C.learning_dict(cfg)
    if old != new:
        diff = [k for k in new if old.get(k, "(unset)") != new[k]] + \
            [k for k in old if k not in new]
        shown = ", ".join(f"{k} {printable(repr(old.get(k, '(unset)')), 40)} there, "
                          f"{printable(repr(new.get(k, '(unset)')), 40)} here"
                          for k in diff[:3])
        raise UserError(f"{run_dir}: holds a run with another configuration ({shown}"
                        f"{', ...' if len(diff) > 3 else ''}); use another output directory")
    return True


def _prepare(job: SeedJob, cfg: C.TrainConfig) -> tuple[bool, int]:
    """Decide how the seed starts: (resume, from step). A run that died before its first
    checkpoint starts over (its task lines are kept). Raises UserError if the directory
    holds another configuration's run."""
    run_dir = Path(job.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    cfg_path = run_dir / CONFIG
    if not check_run_config(run_dir, cfg):
        return False, 0
    if not (run_dir / LATEST).is_file():  # died before its first checkpoint: start over
        metrics = run_dir / METRICS
        check_kind(metrics, stat.S_ISREG, "a run's metrics file must be a regular file",
                   "not a regular file")  # replaced below, never written through
        keep = [r for r in _read_lines(metrics) if r.get("event") == "task"]
        cfg_path.unlink()
        write_bytes_atomic(metrics, "".join(json.dumps(r) + "\n" for r in keep).encode())
        return False, 0
    from asvnav.training.checkpoint import load_checkpoint

    return True, int(load_checkpoint(run_dir / LATEST)["step"])


def _record_task(job: SeedJob, step: int, resume: bool) -> int:
    """Append this start's task line (`asvnav.cluster.task_line`) to metrics.jsonl;
    returns the attempt number within this sweep invocation (2+ is a retry)."""
    path = Path(job.run_dir) / METRICS
    row = number_attempt(_read_lines(path), task_line(
        job.sweep_id, job.executor, step=step, resume_from=step if resume else None))
    # never through a symlink, never blocking on a FIFO
    with os.fdopen(open_run_file(path, os.O_WRONLY | os.O_APPEND), "a") as fh:
        fh.write(json.dumps(row) + "\n")
    return int(row["attempt"])


class _Tail:
    """Follows a run's metrics.jsonl: its progress (step, total, last eval success,
    steps/s) from the lines added since the last poll."""

    def __init__(self, path: Path, total: int) -> None:
        self.path = path
        self.info: dict[str, Any] = {"step": 0, "total": total, "eval": None, "sps": None}
        self.offset = 0

    def poll(self) -> dict[str, Any] | None:
        """The progress if new complete lines were written, else None."""
        try:
            if self.path.stat().st_size < self.offset:  # rewritten (a run started over)
                self.offset = 0
            with open(self.path, "rb") as fh:
                fh.seek(self.offset)
                chunk = fh.read()
        except OSError:
            return None
        last_nl = chunk.rfind(b"\n")
        if last_nl < 0:
            return None
        self.offset += last_nl + 1
        for line in chunk[:last_nl + 1].splitlines():
            try:
                row = json.loads(line)
            except (json.JSONDecodeError, UnicodeDecodeError):
                continue
            if not isinstance(row, dict):
                continue
            if (step := json_step(row.get("step"))) is not None:
                self.info["step"] = step
            if "eval/success_rate" in row:  # a damaged value: no value, not a crash
                self.info["eval"] = json_finite(row["eval/success_rate"])
            if "charts/steps_per_s" in row:
                self.info["sps"] = json_finite(row["charts/steps_per_s"])
        return dict(self.info)


def _reporter(job: SeedJob, total: int, stop: threading.Event) -> None:
    """Send the run's progress (from its metrics.jsonl) to the board every second."""
    tail = _Tail(Path(job.run_dir) / METRICS, total)
    while not stop.wait(1.0):
        info = tail.poll()
        if info is None:
            continue
        try:
            job.board.update.remote(job.label, info)
        except Exception:  # noqa: BLE001 (progress is best effort)
            return


def run_seed(job: SeedJob) -> dict[str, Any]:
    """Train (or resume, or skip if finished) one seed; the worker entry point.

    Returns train()'s summary plus name, seed, attempt and, when the driver cannot see
    this run directory, its files (`files`: relative path -> bytes)."""
    import logging

    from asvnav.training.trainer import train

    logging.basicConfig(level=logging.WARNING)
    if job.executor == "ray":
        from asvnav.cluster import enter_directory

        enter_directory(job.cwd)
    run_dir = Path(job.run_dir)
    cfg = C.from_dict(job.config)
    # the driver marks the directory before sending the job: if this worker does not see
    # the mark, it shares no file system with the driver and must send the files back
    shared = _marked(run_dir, job.sweep_id)
    resume, step = _prepare(job, cfg)
    attempt = _record_task(job, step, resume)
    stop = threading.Event()
    thread = None
    if job.board is not None:
        thread = threading.Thread(target=_reporter, args=(job, cfg.total_steps, stop),
                                  daemon=True)
        thread.start()
    try:
        res = train(cfg, run_dir, resume=resume, until=job.until, progress=job.progress
                    and job.executor == "local", progress_position=None)
    finally:
        stop.set()
        if thread is not None:
            thread.join(timeout=5)
    res.update(name=job.name, seed=job.seed, attempt=attempt)
    if job.board is not None:
        try:
            job.board.update.remote(job.label, {"step": res["step"], "total": cfg.total_steps,
                                                "eval": res["eval_success_rate"], "sps": None,
                                                "done": True})
        except Exception:  # noqa: BLE001
            pass
    if not shared and job.executor == "ray":
        res["files"] = {rel: (run_dir / rel).read_bytes() for rel in GATHERED
                        if (run_dir / rel).is_file()}
    return res


def _mark(run_dir: Path, sweep_id: str) -> None:
    """Mark a run directory as this sweep invocation's, before its task is sent (the file
    is replaced: never written through a symlink, never a FIFO opened)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(run_dir / MARKER, (sweep_id + "\n").encode())


def _marked(run_dir: Path, sweep_id: str) -> bool:
    """True if this worker sees the driver's mark (`_mark`): a shared file system. A mark
    that is not a small regular file is no mark."""
    try:
        return read_regular_file(run_dir / MARKER, 256).decode(errors="replace").strip() \
            == sweep_id
    except FileRefused:
        return False


def _gather(job: SeedJob, res: dict[str, Any]) -> None:
    """Write the files a task sent back into the driver's run directory (each replaced
    atomically, never written through a symlink; a checkpoints/ that is not a directory
    of its own is a UserError)."""
    files = res.pop("files", None)
    if not isinstance(files, dict) or not files:
        return
    run_dir = Path(job.run_dir)
    for rel, data in files.items():
        if rel not in GATHERED or not isinstance(data, bytes):
            continue
        dst = run_dir / rel
        if dst.parent != run_dir and not check_kind(
                dst.parent, stat.S_ISDIR, "a run's checkpoints must be a directory of its own "
                "(never followed)", "not a directory"):
            dst.parent.mkdir(parents=True, exist_ok=True)
        write_bytes_atomic(dst, data)


# =====================================================================================
# Running seed jobs: locally or on Ray, with progress per seed and overall
# =====================================================================================


def seed_state(run_dir: Path, total_steps: int) -> tuple[int, bool]:
    """(last step on record, finished) of a run directory, from its metrics.jsonl."""
    rows = _read_lines(run_dir / METRICS)
    step = max((s for r in rows if (s := json_step(r.get("step"))) is not None), default=0)
    done = any(r.get("event") == "done" for r in rows) and (run_dir / LATEST).is_file()
    return step, done and step >= total_steps


def run_jobs(jobs: list[SeedJob], ray_address: str | None = None, procs: int = 1,
             progress: bool = True, note: Callable[[str], None] = print) -> list[dict[str, Any]]:
    """Run the seed jobs; returns their summaries in job order. Finished seeds are not run
    again (their summary comes from their metrics). Every run directory that holds a run
    is checked first: one of another configuration is a UserError before anything runs."""
    sweep_id = uuid.uuid4().hex[:12]
    results: list[dict[str, Any] | None] = [None] * len(jobs)
    todo: list[int] = []
    for job in jobs:
        check_run_config(Path(job.run_dir), C.from_dict(job.config))
    for k, job in enumerate(jobs):
        job.sweep_id = sweep_id
        job.progress = progress
        job.cwd = os.getcwd()
        total = int(job.config["total_steps"])
        step, done = seed_state(Path(job.run_dir), total)
        if done:
            results[k] = {**summary_from_metrics(Path(job.run_dir)), "name": job.name,
                          "seed": job.seed, "run_dir": job.run_dir, "skipped": True}
            note(f"{job.label}: finished earlier ({step:,} steps), not trained again")
        else:
            todo.append(k)
            if step:
                note(f"{job.label}: resuming from its last checkpoint (on record: step "
                     f"{step:,})")
    if todo:
        sub = [jobs[k] for k in todo]
        if ray_address is None:
            out = _run_local(sub, procs, progress)
        else:
            out = _run_ray(sub, ray_address, progress, note)
        for k, res in zip(todo, out, strict=True):
            results[k] = res
    assert all(r is not None for r in results)
    return [r for r in results if r is not None]


def _run_local(jobs: list[SeedJob], procs: int, progress: bool,
               fn: Callable[[SeedJob], dict[str, Any]] = run_seed) -> list[dict[str, Any]]:
    """fn (run_seed) of each job in this process (the trainer's own progress bar), or in
    `procs` processes (`run_in_processes`): then this process shows the same bars as a Ray
    sweep, from the runs' metrics.jsonl."""
    for job in jobs:
        job.executor = "local"
        Path(job.run_dir).mkdir(parents=True, exist_ok=True)
    if procs <= 1 or len(jobs) <= 1:
        return [fn(job) for job in jobs]
    view = _Progress(jobs, enabled=progress)
    tails = {j.label: _Tail(Path(j.run_dir) / METRICS, int(j.config["total_steps"]))
             for j in jobs}
    try:
        return run_in_processes(
            fn, [dataclasses.replace(j, progress=False) for j in jobs], procs,
            [j.label for j in jobs], on_done=lambda k, res: view.finished(jobs[k], res),
            poll=lambda: view.update({label: info for label, tail in tails.items()
                                      if (info := tail.poll()) is not None}),
            hint="finished seeds are kept; run the same command again to resume the rest "
            "from their checkpoints")
    finally:
        view.close()


def run_in_processes(fn: Callable[[Any], Any], jobs: Sequence[Any], procs: int,
                     labels: Sequence[str],
                     on_done: Callable[[int, Any], None] | None = None,
                     poll: Callable[[], None] | None = None, hint: str = "") -> list[Any]:
    """[fn(job) for job in jobs], each job in a spawned process of its own, at most `procs`
    at a time; on_done(k, result) as job k finishes, poll() about every second.

    A job's own exception is raised here; a process that ends without sending its result
    (killed, out of memory, os._exit) is a UserError naming its job (`labels`), then
    `hint`. Either way the other processes are ended first."""
    import multiprocessing as mp
    from multiprocessing.connection import wait

    ctx = mp.get_context("spawn")
    results: list[Any] = [None] * len(jobs)
    todo = list(range(len(jobs)))[::-1]
    running: dict[int, tuple[Any, Any]] = {}  # job -> (process, its result's pipe)
    try:
        while todo or running:
            while todo and len(running) < procs:
                k = todo.pop()
                recv, send = ctx.Pipe(duplex=False)
                proc = ctx.Process(target=_in_process, args=(fn, jobs[k], send), daemon=True,
                                   name=f"asvnav {labels[k]}")
                proc.start()
                send.close()  # the child holds the only write end: EOF when it ends
                running[k] = (proc, recv)
            ready = wait([conn for _, conn in running.values()], timeout=1.0)
            for k in [k for k, (_, conn) in running.items() if conn in ready]:
                proc, conn = running[k]  # stays listed until it has ended (see finally)
                try:
                    status, value = conn.recv()
                except EOFError:
                    proc.join(10)
                    raise UserError(f"{labels[k]}: its worker process died "
                                    f"({_exit_text(proc.exitcode)}) before it finished"
                                    f"{'; ' + hint if hint else ''}") from None
                except Exception as exc:  # noqa: BLE001 (a result that cannot be rebuilt)
                    raise UserError(f"{labels[k]}: its worker process sent a result that "
                                    f"cannot be read ({type(exc).__name__})") from None
                _end(proc, 30)  # it has sent its result: it returns at once
                conn.close()
                del running[k]
                if status != "ok":
                    raise value
                results[k] = value
                if on_done is not None:
                    on_done(k, value)
            if poll is not None:
                poll()
    finally:
        for proc, _ in running.values():
            proc.terminate()
        for proc, conn in running.values():
            _end(proc, 10)
            conn.close()
    return results


def _end(proc: Any, timeout: float) -> None:
    """Wait up to `timeout` s for process `proc` to end, then SIGTERM it, then SIGKILL it."""
    proc.join(timeout)
    if proc.is_alive():
        proc.terminate()
        proc.join(5)
    if proc.is_alive():
        proc.kill()
        proc.join()


def _in_process(fn: Callable[[Any], Any], job: Any, conn: Any) -> None:
    """A `run_in_processes` process: send ("ok", fn(job)) or ("error", its exception; with
    the traceback as a note unless it is a UserError) back."""
    try:
        out: tuple[str, Any] = ("ok", fn(job))
    except BaseException as exc:  # noqa: BLE001 (sent to the driver, raised there)
        if not isinstance(exc, UserError):
            import traceback

            exc.add_note("in the worker process:\n" + "".join(
                traceback.format_exception(exc)).rstrip())
        out = ("error", exc)
    try:
        conn.send(out)
    except Exception as exc:  # noqa: BLE001 (a result or exception that cannot be pickled)
        what = "the result" if out[0] == "ok" else f"its {type(out[1]).__name__}"
        conn.send(("error", RuntimeError(f"the worker process cannot send {what} to the "
                                         f"driver ({type(exc).__name__}: {exc})")))
    conn.close()


def _exit_text(code: int | None) -> str:
    """How a process ended, from its exit code."""
    import signal

    if code is None:
        return "still running"
    if code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        return f"killed by {name}" + (", perhaps for lack of memory"
                                      if -code == signal.SIGKILL else "")
    return f"exit code {code}"


class _Board:
    """Ray actor: the latest progress of every seed (label -> info)."""

    def __init__(self) -> None:
        self.state: dict[str, dict[str, Any]] = {}

    def update(self, label: str, info: dict[str, Any]) -> None:
        self.state[label] = info

    def snapshot(self) -> dict[str, dict[str, Any]]:
        return self.state


def _run_ray(jobs: list[SeedJob], address: str, progress: bool,
             note: Callable[[str], None]) -> list[dict[str, Any]]:
    from asvnav.cluster import HeadLostError, connect, head_actor, head_lost, task_failure

    with connect(address) as info:
        import ray

        note(info.describe())
        board = head_actor(ray, _Board)
        remote = ray.remote(run_seed)
        pending: dict[Any, int] = {}
        for k, job in enumerate(jobs):
            job.executor, job.board = "ray", board
            _mark(Path(job.run_dir), job.sweep_id)
            threads = int(job.config.get("threads", 1))
            ref = remote.options(num_cpus=threads, max_retries=RAY_RETRIES,
                                 retry_exceptions=False, name=f"train {job.label}").remote(job)
            pending[ref] = k
        results: list[dict[str, Any] | None] = [None] * len(jobs)
        view = _Progress(jobs, enabled=progress)
        try:
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1, timeout=2.0)
                for ref in ready:
                    k = pending.pop(ref)
                    try:
                        res = ray.get(ref)
                    except Exception as exc:  # noqa: BLE001 (sorted out by task_failure)
                        err = task_failure(exc, jobs[k].label, RAY_RETRIES, hint=(
                            "finished seeds are kept; run the same command again to resume "
                            "the rest from their checkpoints"))
                        if err is exc:
                            raise
                        raise err from None
                    _gather(jobs[k], res)
                    results[k] = res
                    view.finished(jobs[k], res)
                try:
                    snapshot: Any = board.snapshot.remote()  # type: ignore[attr-defined]
                    view.update(ray.get(snapshot, timeout=5))
                except Exception as exc:  # noqa: BLE001
                    if head_lost(exc):
                        raise
        except UserError:
            raise
        except Exception as exc:
            if head_lost(exc):
                raise HeadLostError(
                    f"lost the Ray cluster at {address} with {len(pending)} of {len(jobs)} "
                    f"seeds unfinished ({type(exc).__name__}): finished seeds are kept; run "
                    "the same command again to resume the rest from their checkpoints"
                ) from None
            raise
        finally:
            view.close()
    return [r for r in results if r is not None]


class _Progress:
    """One bar per seed (steps, eval success, time left) and an overall bar."""

    def __init__(self, jobs: list[SeedJob], enabled: bool) -> None:
        from tqdm import tqdm

        self.enabled = enabled
        self.totals = {j.label: int(j.config["total_steps"]) for j in jobs}
        self.stop_at = {j.label: min(self.totals[j.label], j.until or self.totals[j.label])
                        for j in jobs}
        self.overall = tqdm(total=sum(self.stop_at.values()), unit="step", unit_scale=True,
                            desc=f"{len(jobs)} seeds", position=0, disable=not enabled,
                            dynamic_ncols=True, smoothing=0.1)
        self.bars = {j.label: tqdm(total=self.stop_at[j.label], unit="step", unit_scale=True,
                                   desc=j.label, position=i + 1, disable=not enabled,
                                   dynamic_ncols=True, leave=False, smoothing=0.1)
                     for i, j in enumerate(jobs)}
        self.seen: dict[str, int] = {}
        self.done = 0

    def update(self, state: dict[str, dict[str, Any]]) -> None:
        """Show the progress of seeds (label -> step, eval), as the board or the runs'
        metrics report it: a value of the wrong type is not shown (never an error)."""
        if not isinstance(state, dict):
            state = {}
        for label, info in state.items():
            bar = self.bars.get(label) if isinstance(label, str) else None
            if bar is None or not isinstance(info, dict):
                continue
            if label not in self.seen:  # the seed's task started: its rate counts from now
                self.seen[label] = 1
                bar.reset(total=self.stop_at[label])
            got = json_step(info.get("step"))
            step = min(bar.n if got is None else got, self.stop_at[label])
            delta = step - bar.n
            if delta:  # a retry that resumed from an earlier checkpoint goes back too
                bar.update(delta)
                self.overall.update(delta)
            post = {}
            if (rate := json_finite(info.get("eval"))) is not None:
                post["eval"] = f"{rate:.2f}"
            bar.set_postfix(post, refresh=False)
        self.overall.set_postfix({"done": f"{self.done}/{len(self.bars)}"}, refresh=False)
        for bar in (*self.bars.values(), self.overall):
            bar.refresh()

    def finished(self, job: SeedJob, res: dict[str, Any]) -> None:
        self.done += 1
        sr = json_finite(res.get("eval_success_rate"))
        step = json_step(res.get("step"))
        msg = (f"{job.label}: step {'?' if step is None else format(step, ',')}, "
               f"{'finished' if res.get('finished') else 'stopped'}, last eval success "
               f"{'-' if sr is None else format(sr, '.3f')}"
               f"{', after a retry' if (json_step(res.get('attempt')) or 1) > 1 else ''}")
        if self.enabled:
            self.overall.write(msg)
        else:
            print(msg, flush=True)
        self.update({job.label: {"step": step, "eval": sr}})

    def close(self) -> None:
        for bar in (*self.bars.values(), self.overall):
            bar.close()


# =====================================================================================
# Sweep files
# =====================================================================================


@dataclass
class Sweep:
    """A resolved sweep: named configurations with their seeds."""

    name: str
    out: Path
    configs: dict[str, dict[str, Any]] = field(default_factory=dict)
    """name -> TrainConfig dict (seed field unused)."""
    seeds: dict[str, list[int]] = field(default_factory=dict)
    """name -> seeds."""

    def jobs(self, until: int | None = None) -> list[SeedJob]:
        """One SeedJob per configuration and seed, in file order."""
        return [SeedJob(name, s, {**cfg, "seed": s}, str(self.out / name / f"seed-{s}"),
                        until) for name, cfg in self.configs.items() for s in self.seeds[name]]


def _fmt_value(v: Any) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def _check_table(value: Any, where: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise UserError(f"{where}: expected a table")
    return value


def _config_dict(values: dict[str, Any], where: str) -> dict[str, Any]:
    names = {f.name for f in dataclasses.fields(C.TrainConfig)}
    for key in values:
        if key == "seed":
            raise UserError(f"{where}: give seeds with `seeds`, not `seed`")
        if key not in names:
            raise UserError(f"{where}: unknown training setting {printable(repr(key), 80)}")
    try:
        cfg = C.from_dict(values, source=where)
    except (ValueError, TypeError) as exc:
        raise UserError(str(exc)) from None
    try:
        C.check_generation(cfg)
    except ValueError as exc:
        raise UserError(f"{where}: {exc}") from None
    return C.to_dict(cfg)


def _seeds_value(value: Any, where: str) -> list[int]:
    if isinstance(value, str | int) and not isinstance(value, bool):
        return parse_seeds([value], where)
    if isinstance(value, list):
        return parse_seeds(value, where)
    raise UserError(f"{where}: expected seeds like \"1-30\" or [1, 2, 3], got {value!r}")


def parse_sweep(text: str, source: str = "sweep", default_name: str = "sweep") -> Sweep:
    """A validated sweep from TOML text. Raises UserError naming what is wrong."""
    try:
        data = tomllib.loads(text)
    except (ValueError, RecursionError) as exc:  # TOMLDecodeError, and what tomllib lets
        # through: an integer of more than 4300 digits (ValueError), arrays nested deep
        raise UserError(f"{source}: not valid TOML ({str(exc)[:200]})") from None
    known = {"name", "out", "seeds", "base", "grid", "configs"}
    unknown = sorted(set(data) - known)
    if unknown:
        raise UserError(f"{source}: unknown key(s) {printable(', '.join(unknown), 200)} "
                        "(expected "
                        f"{', '.join(sorted(known))})")
    name = data.get("name", default_name)
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise UserError(f"{source}: name must be a short file-name-safe string, got {name!r}")
    out = data.get("out", f"sweeps/{name}")
    if not isinstance(out, str) or not out.strip() or len(out) > 4096 \
            or any(unicodedata.category(c) == "Cc" for c in out):  # NUL, newline, ESC...
        raise UserError(f"{source}: out must be a directory path, got "
                        f"{printable(repr(out), 200)}")
    seeds = _seeds_value(data["seeds"], f"{source}: seeds") if "seeds" in data else None
    base = _check_table(data.get("base", {}), f"{source}: [base]")
    grid = _check_table(data.get("grid", {}), f"{source}: [grid]")
    listed = data.get("configs", [])
    if not isinstance(listed, list) or not all(isinstance(c, dict) for c in listed):
        raise UserError(f"{source}: configs must be an array of tables ([[configs]])")
    entries: list[tuple[str, dict[str, Any], list[int] | None]] = []
    n = 0
    if grid:
        for key, values in grid.items():
            if not isinstance(values, list) or not values:
                raise UserError(f"{source}: [grid] {printable(key, 80)} must be a non-empty "
                                "list of values")
        n = math.prod(len(v) for v in grid.values())
        if n > MAX_CONFIGS:
            raise UserError(f"{source}: the grid has {n} configurations (at most "
                            f"{MAX_CONFIGS})")
    if n + len(listed) > MAX_CONFIGS:  # counted before anything is expanded
        raise UserError(f"{source}: more than {MAX_CONFIGS} configurations")
    # the seed runs are counted as each entry's seeds are read, and the file is refused as
    # soon as they pass the limit: never more than two entries' worth of seeds in memory
    runs = n * len(seeds or [])
    too_many = f"{source}: more than {MAX_SEEDS} seed runs (configurations times seeds)"
    if runs > MAX_SEEDS:
        raise UserError(too_many)
    if grid:
        for combo in itertools.product(*grid.values()):
            point = dict(zip(grid, combo, strict=True))
            label = ",".join(f"{k}={_fmt_value(v)}" for k, v in point.items())
            entries.append((label, point, None))
    for i, entry in enumerate(listed):
        entry = dict(entry)
        own_seeds = (_seeds_value(entry.pop("seeds"), f"{source}: configs[{i}].seeds")
                     if "seeds" in entry else None)
        runs += len(own_seeds if own_seeds is not None else seeds or [])
        if runs > MAX_SEEDS:
            raise UserError(too_many)
        label = entry.pop("name", None)
        if label is None:
            label = ",".join(f"{k}={_fmt_value(v)}" for k, v in entry.items()) or f"config{i}"
        entries.append((label, entry, own_seeds))
    if not entries:
        entries.append(("base", {}, None))
    if len(entries) > MAX_CONFIGS:
        raise UserError(f"{source}: more than {MAX_CONFIGS} configurations")
    sweep = Sweep(name, Path(out))
    for label, values, own_seeds in entries:
        if not isinstance(label, str) or not _NAME_RE.match(label):
            raise UserError(f"{source}: configuration name {label!r} is not file-name-safe "
                            "(letters, digits and ._=,+- only, at most 128)")
        if label.lower() in OUT_FILES:
            raise UserError(f"{source}: configuration name {label!r} is taken by the sweep's "
                            f"own output ({', '.join(OUT_FILES)})")
        if label in sweep.configs:
            raise UserError(f"{source}: two configurations are named {label!r}")
        merged = {**base, **values}
        sweep.configs[label] = _config_dict(merged, f"{source}: configuration {label!r}")
        chosen = own_seeds if own_seeds is not None else seeds
        if chosen is None:
            raise UserError(f"{source}: configuration {label!r} has no seeds (give `seeds`)")
        sweep.seeds[label] = chosen
    n_jobs = sum(len(s) for s in sweep.seeds.values())
    if n_jobs > MAX_SEEDS:
        raise UserError(f"{source}: {n_jobs} seed runs (at most {MAX_SEEDS})")
    return sweep


def load_sweep(path: str | Path) -> Sweep:
    """Read and validate a sweep file (a regular file of at most 1 MiB)."""
    path = Path(path)
    if not path.exists():
        raise UserError(f"{path}: no such sweep file")
    if not path.is_file():
        raise UserError(f"{path}: not a regular file")
    try:
        with open(path, "rb") as fh:
            raw = fh.read(MAX_SWEEP_BYTES + 1)
    except OSError as exc:
        raise UserError(f"{path}: unreadable ({exc.strerror or exc})") from None
    if len(raw) > MAX_SWEEP_BYTES:
        raise UserError(f"{path}: larger than {MAX_SWEEP_BYTES} bytes; not a sweep file")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise UserError(f"{path}: not UTF-8 text") from None
    return parse_sweep(text, str(path), default_name=_safe_stem(path))


def _safe_stem(path: Path) -> str:
    stem = re.sub(r"[^A-Za-z0-9._=,+-]", "_", path.stem)[:128] or "sweep"
    return stem if stem[0].isalnum() else "s" + stem[:127]


# =====================================================================================
# Results: the table (mean and spread over seeds) and the learning curves
# =====================================================================================


def summary_from_metrics(run_dir: Path) -> dict[str, Any]:
    """A run's result from its metrics.jsonl: steps, last and best evaluation, retries.

    Every value is read as hostile: one that is not a finite number (a step: an int in
    0..paths.MAX_STEP) counts as missing and is counted in `ignored` (the last
    evaluation's success rate is then None, not an earlier one's)."""
    rows = _read_lines(run_dir / METRICS)
    evals = [r for r in rows if "eval/success_rate" in r]
    tasks = [r for r in rows if r.get("event") == "task"]
    last = evals[-1] if evals else {}
    steps = [json_step(r["step"]) for r in rows if "step" in r]
    rates = [json_finite(r["eval/success_rate"]) for r in evals]
    returns = [json_finite(r["eval/mean_return"]) for r in evals if "eval/mean_return" in r]
    return {
        "run_dir": str(run_dir),
        "step": max((s for s in steps if s is not None), default=0),
        "finished": any(r.get("event") == "done" for r in rows),
        "eval_success_rate": json_finite(last.get("eval/success_rate")),
        "eval_mean_return": json_finite(last.get("eval/mean_return")),
        "best_success_rate": max((v for v in rates if v is not None), default=None),
        "tasks": len(tasks), "retries": sum(1 for r in tasks if r.get("retry") is True),
        "ignored": sum(v is None for v in (*steps, *rates, *returns)),
    }


def _spread(values: list[Any]) -> dict[str, float | int | None]:
    """n, mean, sample sd, min and max of the finite numbers among `values` (sd None if
    it is past float64)."""
    vals = [v for v in values if json_finite(v) is not None]  # ints stay ints
    if not vals:
        return {"n": 0, "mean": None, "sd": None, "min": None, "max": None}
    n = len(vals)
    scale = max(abs(v) for v in vals) or 1.0  # scaled: no overflow for values near 1e308
    mean = sum(v / scale for v in vals) / n * scale
    sd: float | None = 0.0
    if n > 1:
        sd = math.sqrt(sum(((v - mean) / scale) ** 2 for v in vals) / (n - 1)) * scale
        sd = sd if math.isfinite(sd) else None
    return {"n": n, "mean": mean, "sd": sd, "min": min(vals), "max": max(vals)}


def results_table(sweep: Sweep) -> dict[str, Any]:
    """Per configuration: its seeds' results and the mean/sd over seeds. A run directory
    holding another configuration's run is a UserError (`check_run_config`)."""
    out: dict[str, Any] = {}
    for job in sweep.jobs():
        check_run_config(Path(job.run_dir), C.from_dict(job.config))
    for name in sweep.configs:
        runs = [summary_from_metrics(sweep.out / name / f"seed-{s}") for s in sweep.seeds[name]]
        out[name] = {
            "seeds": sweep.seeds[name],
            "finished": sum(r["finished"] for r in runs),
            "steps": _spread([r["step"] for r in runs]),
            "eval_success_rate": _spread([r["eval_success_rate"] for r in runs]),
            "best_success_rate": _spread([r["best_success_rate"] for r in runs]),
            "eval_mean_return": _spread([r["eval_mean_return"] for r in runs]),
            "retries": sum(r["retries"] for r in runs),
            "runs": runs,
        }
    return out


def format_markdown(sweep: Sweep, table: dict[str, Any]) -> str:
    """The results table as Markdown."""

    def ms(s: dict[str, Any], spec: str = ".3f") -> str:
        if s["mean"] is None:
            return "-"
        return f"{format(s['mean'], spec)} ± {'-' if s['sd'] is None else format(s['sd'], spec)}"

    lines = [f"# sweep {sweep.name}", "",
             "Mean ± standard deviation over seeds, from the last evaluation of each run "
             "(best: the highest evaluation of each run).", "",
             "| configuration | seeds (finished) | steps | last eval success | "
             "best eval success | last eval return | retries |",
             "|---|---|---|---|---|---|---|"]
    for name, row in table.items():
        lines.append(f"| {name} | {len(row['seeds'])} ({row['finished']}) | "
                     f"{ms(row['steps'], ',.0f')} | {ms(row['eval_success_rate'])} | "
                     f"{ms(row['best_success_rate'])} | {ms(row['eval_mean_return'], '.1f')} | "
                     f"{row['retries']} |")
    return "\n".join(lines) + "\n"


def write_results(sweep: Sweep, plots: bool = True,
                  note: Callable[[str], None] = print) -> dict[str, Any]:
    """Write OUT/results.json, OUT/results.md and OUT/curves/<configuration>.png."""
    table = results_table(sweep)
    for row in table.values():
        for run in row["runs"]:
            if run["ignored"]:
                note(f"{Path(run['run_dir']) / METRICS}: {run['ignored']} value(s) that are "
                     "not finite numbers (or not steps) ignored")
    write_bytes_atomic(sweep.out / "results.json", json.dumps(
        {"sweep": sweep.name, "configs": table}, indent=1, allow_nan=False).encode())
    md = format_markdown(sweep, table)
    write_bytes_atomic(sweep.out / "results.md", md.encode())
    if plots:
        from asvnav.training.plot import plot_learning_curves

        (sweep.out / "curves").mkdir(parents=True, exist_ok=True)
        for name in sweep.configs:
            dirs = [r["run_dir"] for r in table[name]["runs"]
                    if any("eval/success_rate" in x for x in _read_lines(Path(r["run_dir"])
                                                                         / METRICS))]
            if not dirs:
                note(f"{name}: no evaluation yet, no learning curves")
                continue
            plot_learning_curves(dirs, sweep.out / "curves" / f"{name}.png",
                                 title=f"{sweep.name}: {name} ({len(dirs)} seeds)")
    return table


# =====================================================================================
# `asvnav sweep`
# =====================================================================================


#: The largest OUT/sweep.json read back (10,000 configurations: about 20 MB).
MAX_RECORD_BYTES = 64 << 20


def sweep_record(sweep: Sweep) -> dict[str, Any]:
    """What OUT/sweep.json holds: the resolved sweep (name, configurations, seeds)."""
    return {"name": sweep.name, "configs": sweep.configs, "seeds": sweep.seeds}


def _same_sweep(record: dict[str, Any], sweep: Sweep) -> bool:
    """True if a sweep.json `record` is of `sweep`: the same name and configurations, with
    the same learning settings (runtime settings such as threads, and the seeds, may
    differ: a seed added, or a resume on another machine, is the same sweep)."""
    configs = record.get("configs")
    if record.get("name") != sweep.name or not isinstance(configs, dict) \
            or set(configs) != set(sweep.configs):
        return False
    try:
        return all(isinstance(configs[k], dict)
                   and C.learning_dict(configs[k]) == C.learning_dict(v)
                   for k, v in json.loads(json.dumps(sweep.configs)).items())
    except (TypeError, ValueError):
        return False


def check_out(sweep: Sweep, overwrite: bool) -> None:
    """Refuse (UserError) to write this sweep's sweep.json and table over another sweep's.

    OUT may hold nothing of a sweep yet, or this same sweep (`_same_sweep`: a rerun resumes
    and skips, and --report-only redraws). A sweep.json of another
    sweep (or a damaged one), or results.json or results.md without a sweep.json, is
    replaced only with `overwrite` (--overwrite). The run directories are never replaced:
    one that holds another configuration's run is refused whatever (`check_run_config`)."""
    if overwrite:
        return
    path = sweep.out / "sweep.json"
    if os.path.lexists(path):
        try:
            same = _same_sweep(read_json_object(path, MAX_RECORD_BYTES), sweep)
            why = "another sweep"
        except UserError as exc:
            same, why = False, f"no readable sweep ({printable(exc, 200)})"
        if not same:
            raise UserError(f"{path}: holds {why}, not this one: refusing to overwrite its "
                            "results (use --overwrite, or another --out)")
        return
    for name in ("results.json", "results.md"):
        if os.path.lexists(sweep.out / name):
            raise UserError(f"{sweep.out / name} exists, with no sweep.json: refusing to "
                            "overwrite it (use --overwrite, or another --out)")


def register(sub: argparse._SubParsersAction) -> None:
    """Add the `sweep` command."""
    from asvnav.cluster import check_address

    p = sub.add_parser(
        "sweep", help="train a grid or list of configurations over seeds (locally or on Ray)",
        description="Train every configuration of a sweep file (TOML) with each of its "
        "seeds, one run directory per seed (OUT/<configuration>/seed-<s>/), then write "
        "OUT/results.md and results.json (mean and standard deviation over seeds per "
        "configuration) and OUT/curves/<configuration>.png. Running the same sweep again "
        "skips finished seeds and resumes the others from their last checkpoints. See "
        "docs/cluster.md for the file format and for running on a Ray cluster.")
    p.add_argument("file", metavar="FILE.toml", help="sweep file")
    p.add_argument("--ray", default=None, type=check_address, metavar="ADDRESS",
                   help="run each seed as a Ray task: local, auto or the head's HOST:PORT")
    p.add_argument("--procs", type=int, default=1,
                   help="without --ray: seeds trained in parallel processes (default 1)")
    p.add_argument("--out", default=None, help="output directory (default: the file's `out`)")
    p.add_argument("--until", type=int, default=None, metavar="STEPS",
                   help="stop every seed with a checkpoint after this many steps")
    p.add_argument("--report-only", action="store_true",
                   help="do not train: rewrite the table and the curves from the run "
                   "directories")
    p.add_argument("--overwrite", action="store_true",
                   help="replace OUT's sweep.json, results.json and results.md when they are "
                   "another sweep's (without it, that is refused before anything runs; the "
                   "same sweep again resumes without it, and run directories are never "
                   "replaced)")
    p.add_argument("--no-plots", action="store_true", help="no learning-curve PNGs")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_sweep)


def cmd_sweep(args: argparse.Namespace) -> int:
    sweep = load_sweep(args.file)
    if args.out:
        sweep.out = Path(args.out)
    if args.procs < 1:
        raise UserError(f"--procs must be >= 1, got {args.procs}")
    if args.until is not None and args.until < 1:
        raise UserError(f"--until must be >= 1, got {args.until}")
    if sweep.out.exists() and not sweep.out.is_dir():
        raise UserError(f"{sweep.out}: exists and is not a directory")
    # every check before anything is written: OUT holds no results or this sweep's, and
    # no run directory holds another configuration's run
    check_out(sweep, args.overwrite)
    jobs = sweep.jobs(args.until)
    for job in jobs:
        check_run_config(Path(job.run_dir), C.from_dict(job.config))
    sweep.out.mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(sweep.out / "sweep.json", json.dumps(sweep_record(sweep),
                                                            indent=1).encode())
    n_cfg = len(sweep.configs)
    print(f"sweep {sweep.name}: {n_cfg} configuration{'s' * (n_cfg != 1)}, {len(jobs)} "
          f"seed runs -> {sweep.out}")
    t0 = time.perf_counter()
    if not args.report_only:
        run_jobs(jobs, args.ray, procs=args.procs, progress=not args.no_progress)
    table = write_results(sweep, plots=not args.no_plots)
    print(format_markdown(sweep, table))
    print(f"wrote {sweep.out / 'results.md'}, results.json"
          f"{'' if args.no_plots else ' and curves/'} ({time.perf_counter() - t0:.1f} s)")
    return 0
