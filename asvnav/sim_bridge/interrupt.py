"""A remembered interrupt: the bridge's signal handler sets it, its loops check it.

The handler also raises KeyboardInterrupt, but Python swallows an exception raised where it
ignores them (a `__del__`, a weakref callback): the run would then go on. The bridge's
loops call `raise_if_interrupted` so that such an interrupt still stops them.
"""

from __future__ import annotations

import threading

#: Set by the signal handler of `asvnav.sim_bridge.run.sigterm_as_interrupt`.
INTERRUPTED = threading.Event()


def raise_if_interrupted() -> None:
    """Raise KeyboardInterrupt if a SIGINT/SIGTERM/SIGHUP came in since the handler was
    installed."""
    if INTERRUPTED.is_set():
        raise KeyboardInterrupt
