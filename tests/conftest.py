"""Shared test fixtures. Reference data lives in tests/data/ (see tests/data/README.md)."""

from __future__ import annotations

import gzip
import json
import os
from pathlib import Path

import pytest

DATA = Path(__file__).parent / "data"

# Ray starts its workers at niceness 15 (its `worker_niceness` setting). On a machine whose
# cores are busy (tools/stress_suite.sh loads both), such a worker gets about 3% of a core
# and a Ray test runs 25 times slower than idle: 200 s instead of 8 for the train-resume
# test. The suite's local Ray instances (and those of the subprocesses it starts) run their
# workers at the same priority as the rest of the suite.
os.environ.setdefault("RAY_worker_niceness", "0")


def load_data(name: str):
    """Load a (gzipped) JSON file from tests/data."""
    raw = (DATA / name).read_bytes()
    if raw[:2] == b"\x1f\x8b":
        raw = gzip.decompress(raw)
    return json.loads(raw)


@pytest.fixture(scope="session", autouse=True)
def numba_kernels_cached() -> None:
    """Compile the simulator's and the safety layer's numba kernels once, here, into numba's
    on-disk cache (asvnav/**/__pycache__) before any test starts processes. On a fresh
    clone, the first test that starts shielded vessels (`asvnav demo`: 7 of them and the
    bridge) would otherwise compile the same kernels in every process at once: about 20 s
    more on 2 cores. From the cache this takes about a second; without numba, nothing."""
    import importlib.util

    if importlib.util.find_spec("numba") is None:
        return  # plain Python kernels: nothing to compile
    from asvnav.policies.evaluate import PolicySpec, evaluate
    from asvnav.sim.files import load_scenario

    evaluate([load_scenario("paper:obstacles:450")], PolicySpec("apf+shield", {}), workers=1)


@pytest.fixture(scope="session")
def traces() -> list:
    return load_data("traces_seed101.json.gz")


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    """With ASVNAV_TEST_NO_SKIPS=1 (set by .ci/run), a run that skipped any test fails: on a
    full install as root, every test of the default suite must run."""
    if os.environ.get("ASVNAV_TEST_NO_SKIPS") != "1" or exitstatus != 0:
        return
    reporter = session.config.pluginmanager.get_plugin("terminalreporter")
    skipped = reporter.stats.get("skipped", []) if reporter is not None else []
    if skipped:
        reporter.ensure_newline()
        reporter.write_line(f"ASVNAV_TEST_NO_SKIPS=1: {len(skipped)} test(s) skipped; failing",
                            red=True)
        session.exitstatus = pytest.ExitCode.TESTS_FAILED
