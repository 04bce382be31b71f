"""A child process that ends with the process that started it.

`VesselFleet` starts each vessel and bridge in its own process group, so that stopping one
reaches what it started. The price: when the parent dies without cleaning up (SIGKILL, or a
SIGTERM that Python does not turn into an exception, such as pytest's), nothing reaches
those groups, and the vessels wait for a bridge for ever. So the parent puts its pid in
``ASVNAV_EXIT_WITH_PARENT``, and `asvnav` arms the kernel's parent-death signal with it
(Linux ``prctl(PR_SET_PDEATHSIG, SIGTERM)``): the child gets SIGTERM, its usual clean stop,
when the parent goes.

The kernel sends the signal when the *thread* that started the child ends, so the parent
sets the variable only when it starts the child from its main thread (`child_env`).
Elsewhere (other systems, or a value that is not a pid) nothing is armed.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
from collections.abc import Mapping, MutableMapping

ENV = "ASVNAV_EXIT_WITH_PARENT"
_PR_SET_PDEATHSIG = 1


class ParentGone(Exception):
    """The parent named in ``ASVNAV_EXIT_WITH_PARENT`` had already exited."""


def child_env(env: Mapping[str, str] | None = None) -> dict[str, str] | None:
    """The environment for a child that must end with this process: `env` (None: this
    process's) plus ``ASVNAV_EXIT_WITH_PARENT=<our pid>``. Returns `env` unchanged (None
    stays None) when called off the main thread or off Linux (see the module docstring),
    less any such variable passed down to this process."""
    arming = sys.platform.startswith("linux") and (
        threading.current_thread() is threading.main_thread())
    if env is None and not arming and ENV not in os.environ:
        return None
    out = dict(os.environ if env is None else env)
    if arming:
        out[ENV] = str(os.getpid())
    else:
        out.pop(ENV, None)  # a value passed down to us names another process
    return out


def arm(environ: MutableMapping[str, str] | None = None) -> bool:
    """Arm the parent-death signal if `environ` (default: os.environ) names our parent.

    The variable is removed, so that it does not reach our own children with a pid that is
    not theirs. Returns whether the signal was armed. Raises ParentGone if the named parent
    had exited before the signal was armed (the kernel would never send it). A parent that
    is alive but is not ours (a wrapper such as `timeout` or `strace -f` forked in between)
    disarms it: that wrapper's death says nothing about the fleet.
    """
    environ = os.environ if environ is None else environ
    raw = environ.pop(ENV, None)
    if raw is None or not sys.platform.startswith("linux"):
        return False
    try:
        parent = int(raw)
    except ValueError:
        return False
    if not 1 < parent < 2**22:  # Linux pids stop at 2**22 (pid_max); os.kill takes no more
        return False
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0) != 0:
        return False
    if os.getppid() == parent:  # after arming: no window in which a death goes unseen
        return True
    libc.prctl(_PR_SET_PDEATHSIG, 0, 0, 0, 0)
    try:
        os.kill(parent, 0)
    except ProcessLookupError:
        raise ParentGone(f"the process that started this one (pid {parent}) has exited"
                         ) from None
    except PermissionError:  # alive, someone else's
        pass
    return False
