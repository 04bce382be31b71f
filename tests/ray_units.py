"""Work units and actors for tests that run on Ray (tests/test_sweep.py).

A Ray worker imports the module of each function or class it runs, so these live in a
module of their own that imports little: a test module would bring numba, hypothesis and
the simulator into every worker process."""

from __future__ import annotations

import os
import signal
import time
from typing import Any

from asvnav.cluster import TaskLedger, ray_attempt


def times_ten(x: int) -> int:
    """A work unit: x * 10."""
    return x * 10


def times_ten_once_killed(x: int) -> int:
    """x * 10; except that the first attempt at x = 1 waits to be killed (by
    LedgerThatKills, as its start reaches the ledger), and fails if it is not."""
    if x == 1 and ray_attempt() == 0:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            time.sleep(0.05)  # waiting for the ledger's SIGKILL, with a deadline
        raise RuntimeError("the ledger never killed this worker")
    return x * 10


class LedgerThatKills(TaskLedger):
    """A TaskLedger that, instead of noting the first start of task 1 of the first map
    call, kills the worker that sent it (SIGKILL): the kill lands where a node's death
    may, after Ray began the task and before its start is on record (the task does not
    wait for the ledger: `times_ten_once_killed` waits to be killed)."""

    def __init__(self) -> None:
        super().__init__()
        self.killed: list[int] = []

    def start(self, key: Any, line: dict[str, Any]) -> dict[str, Any]:
        """As TaskLedger.start, except for the one start it kills instead."""
        if key == (0, 1) and not self.killed:
            self.killed.append(int(line["pid"]))
            os.kill(int(line["pid"]), signal.SIGKILL)
            return line  # never received: its worker is gone
        return super().start(key, line)

    def killed_pids(self) -> list[int]:
        """The pids of the workers it killed."""
        return self.killed


def exit_at_once(code: int) -> None:
    """A work unit whose process ends at once (as a killed worker's would), every time."""
    os._exit(code)


def fake_seed_or_death(job: Any) -> dict[str, Any]:
    """A stand-in for asvnav.training.sweep.run_seed in a `--procs` worker: seed 2's
    process ends at once with exit code 3, seed 4's kills itself (SIGKILL), seed 5 fails
    with a UserError; any other seed returns a summary without training."""
    from asvnav.errors import UserError

    if job.seed == 2:
        os._exit(3)
    if job.seed == 4:
        os.kill(os.getpid(), signal.SIGKILL)
    if job.seed == 5:
        raise UserError("seed 5 is bad")
    return {"name": job.name, "seed": job.seed, "step": 0, "finished": False,
            "eval_success_rate": None, "attempt": 1}


def exit_in_training(job: Any) -> dict[str, Any]:
    """A stand-in for asvnav.training.commands._train_one whose process ends at once."""
    os._exit(5)
