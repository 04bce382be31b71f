"""Children of a VesselFleet end with its process, even when it is SIGKILLed
(asvnav.lifeline): they used to wait for a bridge for ever."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

from asvnav import lifeline

PY = sys.executable


def _alive(pid: int) -> bool:
    """Whether `pid` runs (a zombie nobody reaps counts as gone)."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rpartition(")")[2].split()[0] != "Z"
    except FileNotFoundError:
        return False


def _wait_for(predicate, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < end, f"{what}: not within {timeout} s"
        time.sleep(0.05)


def test_vessel_of_a_killed_fleet_process_stops(tmp_path: Path):
    """A process starts one vessel with VesselFleet and is SIGKILLed: no cleanup of its own
    runs, and the vessel (waiting for a bridge that never comes) still stops cleanly."""
    logs = tmp_path / "logs"
    parent = subprocess.Popen([PY, "-c", textwrap.dedent(f"""
        import sys, time
        from asvnav.sim_bridge.processes import VesselFleet, vessel_command
        fleet = VesselFleet({str(logs)!r})
        proc = fleet.start("v0", vessel_command(0, "orphan", "apf", ["tcp/127.0.0.1:9"]))
        print(proc.pid, flush=True)
        time.sleep(600)
        """)], stdout=subprocess.PIPE, text=True)
    child = 0
    try:
        assert parent.stdout is not None
        child = int(parent.stdout.readline())
        log = logs / "v0.log"
        _wait_for(lambda: "up:" in (log.read_text() if log.exists() else ""), 60,
                  "the vessel came up")
        parent.kill()
        parent.wait(10)
        _wait_for(lambda: not _alive(child), 30, "the orphaned vessel stopped")
        text = log.read_text()
        assert "signal 15, shutting down" in text and " down" in text.splitlines()[-1], text
    finally:
        parent.kill()
        if child and _alive(child):
            os.kill(child, signal.SIGKILL)


def _in_child(code: str, env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    """Run `code` in a fresh interpreter (arming changes the process for good)."""
    return subprocess.run([PY, "-c", textwrap.dedent(code)], env={**os.environ, **env},
                          capture_output=True, text=True, timeout=60)


def test_arm_reads_and_removes_the_variable():
    got = _in_child(f"""
        import os
        from asvnav import lifeline
        print(lifeline.arm(), os.environ.get({lifeline.ENV!r}))
        """, {lifeline.ENV: str(os.getpid())})
    assert got.returncode == 0, got.stderr
    assert got.stdout.split() == ["True", "None"]


def test_arm_ignores_what_is_not_a_pid():
    # past any pid (os.kill raised OverflowError: a traceback on every command)
    for raw in ("", "abc", "1", "0", "-5", "1e3", "99999999999999999999999", "2147483648",
                str(2**22)):
        got = _in_child("""
            from asvnav import lifeline
            print(lifeline.arm())
            """, {lifeline.ENV: raw})
        assert got.returncode == 0, (raw, got.stderr)
        assert got.stdout.split() == ["False"], raw


def test_a_parent_already_gone_is_a_one_line_error():
    """The named parent is not ours (it has exited): asvnav stops at once, before any
    command runs."""
    gone = subprocess.Popen(["true"])
    gone.wait()  # reaped: its pid names no process (pids are not reused this soon)
    got = _in_child("""
        import sys
        from asvnav.cli import main
        sys.exit(main(["--version"]))
        """, {lifeline.ENV: str(gone.pid)})
    assert got.returncode == 1
    assert got.stdout == ""
    assert got.stderr.startswith("asvnav: error: the process that started this one")
    assert len(got.stderr.splitlines()) == 1


def test_a_wrapper_in_between_disarms_instead_of_failing():
    """`timeout` (or strace -f, sudo...) forks between the fleet and asvnav: the named
    parent is alive but not ours. asvnav runs, unarmed: the wrapper's death says nothing."""
    got = subprocess.run(["timeout", "60", PY, "-c", textwrap.dedent("""
        import os
        from asvnav import lifeline
        print(lifeline.arm(), os.environ.get(lifeline.ENV))
        """)], env={**os.environ, lifeline.ENV: str(os.getpid())}, capture_output=True,
        text=True, timeout=90)
    assert got.returncode == 0, got.stderr
    assert got.stdout.split() == ["False", "None"]


def test_child_env_names_this_process_only_from_the_main_thread(monkeypatch):
    env = lifeline.child_env({"A": "1"})
    assert env == {"A": "1", lifeline.ENV: str(os.getpid())}
    assert lifeline.ENV in (lifeline.child_env() or {})
    seen: list[dict[str, str] | None] = []
    t = threading.Thread(target=lambda: seen.append(lifeline.child_env({"A": "1"})))
    t.start()
    t.join()
    assert seen == [{"A": "1"}]
    t = threading.Thread(target=lambda: seen.append(lifeline.child_env()))
    t.start()
    t.join()
    assert seen[1] is None
    # off the main thread, a value passed down to this process is not passed on
    monkeypatch.setenv(lifeline.ENV, "12345")
    for env in (None, {"A": "1", lifeline.ENV: "12345"}):
        t = threading.Thread(target=lambda env=env: seen.append(lifeline.child_env(env)))
        t.start()
        t.join()
        assert seen[-1] is not None and lifeline.ENV not in seen[-1]


def test_a_childs_log_is_never_written_through_a_planted_link_nor_read_whole(tmp_path: Path):
    """VesselFleet's logs: a symlink planted at <log_dir>/<name>.log is refused (its target
    is not truncated), a FIFO there does not block, and log_tail reads only the end."""
    import pytest

    from asvnav.errors import UserError
    from asvnav.sim_bridge.processes import TAIL_BYTES, VesselFleet

    logs = tmp_path / "logs"
    logs.mkdir()
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    (logs / "a.log").symlink_to(victim)
    os.mkfifo(logs / "b.log")
    quiet = [sys.executable, "-c", "pass"]
    with VesselFleet(logs) as fleet:
        with pytest.raises(UserError, match="symlink"):
            fleet.start("a", quiet)
        with pytest.raises(UserError, match="not a regular file"):
            fleet.start("b", quiet)
        assert fleet.procs == {}
        proc = fleet.start("c", [sys.executable, "-c",
                                 f"print('x' * {TAIL_BYTES * 4}); print('last line')"])
        assert proc.wait(60) == 0
        assert fleet.log_tail("c", 1) == "last line"
        (logs / "c.log").unlink()
        os.mkfifo(logs / "c.log")  # the log replaced by a FIFO: no tail, and no wait
        assert fleet.log_tail("c") == ""
    assert victim.read_text() == "keep me"
