"""The `asvnav` command runs numpy's OpenBLAS on one thread unless the user says otherwise
(asvnav.BLAS_THREADS_DEFAULT): its spinning threads took 3x the CPU of an evaluation."""

from __future__ import annotations

import os
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))


def openblas_threads() -> int:
    """The thread count numpy's OpenBLAS reports in this process (imports numpy)."""
    import ctypes

    import numpy  # noqa: F401 - loads OpenBLAS

    with open("/proc/self/maps") as fh:
        libs = sorted({line.split()[-1] for line in fh if "openblas" in line.lower()})
    assert libs, "numpy has no OpenBLAS loaded"
    lib = ctypes.CDLL(libs[0])
    names = ("scipy_openblas_get_num_threads64_", "scipy_openblas_get_num_threads",
             "openblas_get_num_threads64_", "openblas_get_num_threads")
    return int(next(getattr(lib, n) for n in names if hasattr(lib, n))())


#: Run in a fresh interpreter: import the command's module first, as the console script
#: does, then numpy, and print the thread count numpy's OpenBLAS itself reports.
PROBE = """
import os
import asvnav.cli
from test_blas_threads import openblas_threads
print(openblas_threads(), os.environ['OPENBLAS_NUM_THREADS'])
"""


def _probe(**env: str) -> tuple[int, str]:
    base = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    base["PYTHONPATH"] = os.pathsep.join(p for p in (HERE, base.get("PYTHONPATH")) if p)
    out = subprocess.run([sys.executable, "-c", PROBE], env={**base, **env}, check=True,
                         capture_output=True, text=True, timeout=120).stdout.split()
    return int(out[0]), out[1]


def test_the_command_runs_blas_on_one_thread():
    assert _probe() == (1, "1")


def test_a_user_setting_is_kept():
    threads, env = _probe(OPENBLAS_NUM_THREADS="2")
    assert env == "2" and threads == min(2, len(os.sched_getaffinity(0)))
