"""A log for repeated problems on a hot path, shared by both ends of the Zenoh link (the
vessel runtime and the simulator bridge): at most one line a second per kind."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any


class RateLimitedLog:
    """Log a repeated hot-path problem at most once per `period` seconds per key."""

    def __init__(self, logger: logging.Logger, period: float = 1.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        """clock: seconds, monotonic (a test gives its own)."""
        self._log = logger
        self._period = period
        self._clock = clock
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def warning(self, key: str, msg: str, *args: Any) -> None:
        """Log `msg % args` at WARNING unless `key` was logged less than `period` s ago."""
        now = self._clock()
        if now - self._last.get(key, -1e18) < self._period:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1
            return
        self._last[key] = now
        n = self._suppressed.pop(key, 0)
        if n:
            msg += f" ({n} similar suppressed)"
        self._log.warning(msg, *args)
