"""RateLimitedLog: one line per period per kind, and the count of what it held back."""

from __future__ import annotations

import logging
import time as ratelog_time

from asvnav.ratelog import RateLimitedLog


def test_one_line_per_period_per_key_with_the_suppressed_count(caplog):
    now = [100.0]
    rlog = RateLimitedLog(logging.getLogger("asvnav.test.ratelog"), period=1.0,
                          clock=lambda: now[0])
    with caplog.at_level(logging.WARNING, logger="asvnav.test.ratelog"):
        rlog.warning("a", "problem %d", 1)
        rlog.warning("a", "problem %d", 2)  # held back: 0 s later
        rlog.warning("b", "other %s", "x")  # another kind: its own clock
        now[0] += 0.999
        rlog.warning("a", "problem %d", 3)  # still within the period
        now[0] += 0.001
        rlog.warning("a", "problem %d", 4)  # a full period since the first line
        rlog.warning("a", "problem %d", 5)
    assert [r.getMessage() for r in caplog.records] == [
        "problem 1", "other x", "problem 4 (2 similar suppressed)"]


def test_the_default_clock_is_monotonic():
    rlog = RateLimitedLog(logging.getLogger("asvnav.test.ratelog"))
    assert rlog._clock is ratelog_time.monotonic
