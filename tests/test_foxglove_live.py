"""Live view: `sim run --foxglove` and `replay --foxglove` seen by a real WebSocket client
(foxglove.websocket.v1 over the `websockets` package) against foxglove-sdk's server."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest
from foxglove_ws import collect, connect_when_up  # tests/ helper

from asvnav.sim_bridge import recorder as R
from asvnav.sim_bridge.foxglove import LiveError, parse_host_port
from asvnav.sim_bridge.processes import free_tcp_port
from asvnav.sim_bridge.replay import read_run

PY = sys.executable
SPEC = "paper:obstacles:250"  # level 2: 5 vessels
# APF on SPEC: goals at steps 57-75, vessel 4 runs to the time limit (default 360 steps, 14 s
# at the live test's period); 200 steps keep the goals and ~5 s of run after them
TIME_LIMIT = "200"
TOPICS = {R.TOPIC_SCENE, R.TOPIC_SCENE_STATIC, R.TOPIC_TF, R.TOPIC_EVENT, R.TOPIC_STATE}


def test_parse_host_port():
    assert parse_host_port("8765") == ("127.0.0.1", 8765)
    assert parse_host_port("0.0.0.0:9000") == ("0.0.0.0", 9000)
    assert parse_host_port("[::1]:9000") == ("::1", 9000)
    # "²" and "٣" are digits to str.isdigit; int() of 5000 digits is a ValueError
    for bad in ("", "x", "70000", "host:", "1:2:x", "-1", "²", "host:٣", "9" * 5000):
        with pytest.raises(LiveError):
            parse_host_port(bad)


#: A vessel's outcome events: goals at steps 57-75, vessel 4's timeout at the limit. A live
#: client that connected after the goals (a loaded machine) still sees the timeout.
OUTCOMES = ("goal", "timeout")


def _enough(msgs) -> bool:
    ends = [m for _, m in msgs[R.TOPIC_EVENT] if m["type"] in OUTCOMES]
    return len(msgs[R.TOPIC_TF]) >= 20 and bool(msgs[R.TOPIC_SCENE]) and bool(ends)


def _check_decoded(channels, msgs, n_vessels: int, outcomes: tuple[str, ...] = ("goal",)
                   ) -> None:
    for topic in TOPICS:
        ch = channels[topic]
        assert ch["encoding"] == "json" and ch["schemaEncoding"] == "jsonschema"
        assert ch["schemaName"] == R.CHANNELS[topic]
    tf = msgs[R.TOPIC_TF][-1][1]
    assert [t["child_frame_id"] for t in tf["transforms"]] == \
        [f"vessel{i}" for i in range(n_vessels)]
    ents = {e["id"] for _, m in msgs[R.TOPIC_SCENE] for e in m["entities"]}
    assert ents == {f"vessel{i}" for i in range(n_vessels)}
    assert any(e["type"] in outcomes and e["vessel"] is not None
               for _, e in msgs[R.TOPIC_EVENT])
    times = [lt for lt, _ in msgs[R.TOPIC_TF]]
    assert times == sorted(times) and len(set(times)) == len(times)


def test_sim_run_serves_the_run_live(tmp_path):
    """A client connects while the run goes on and decodes scene, transforms and events."""
    port = free_tcp_port()
    out = tmp_path / "live.mcap"
    proc = subprocess.Popen(
        [PY, "-m", "asvnav", "sim", "run", "--scenario", SPEC, "--policy", "apf", "--mode",
         "realtime", "--period", "0.04", "--time-limit", TIME_LIMIT, "--run", "live-test",
         "--out", str(out), "--foxglove", f"127.0.0.1:{port}"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        with connect_when_up(f"ws://127.0.0.1:{port}", deadline) as ws:
            channels, msgs = collect(ws, TOPICS, deadline, done=_enough)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 0, err
    assert f"ws://127.0.0.1:{port}" in err
    assert _enough(msgs), {k: len(v) for k, v in msgs.items()}
    _check_decoded(channels, msgs, 5, OUTCOMES)
    # what the client saw is what the file holds; it saw the run as it went on (a state
    # before the last), not only its end
    log = read_run(out)
    logged = {int(m["step"]) for _, m in msgs[R.TOPIC_STATE]}
    assert logged and logged <= set(log.states), {k: len(v) for k, v in msgs.items()}
    assert min(logged) < max(log.states) - 20, (min(logged), max(log.states))


def test_replay_serves_a_recorded_run(tmp_path):
    out = tmp_path / "rec.mcap"
    res = subprocess.run([PY, "-m", "asvnav", "sim", "run", "--scenario", SPEC, "--policy",
                          "apf", "--time-limit", TIME_LIMIT, "--run", "rec", "--out",
                          str(out)],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    port = free_tcp_port()
    proc = subprocess.Popen([PY, "-m", "asvnav", "replay", str(out), "--foxglove", str(port),
                             "--speed", "20"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        with connect_when_up(f"ws://127.0.0.1:{port}", deadline) as ws:
            channels, msgs = collect(ws, TOPICS, deadline, done=lambda m: proc.poll()
                                     is not None)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 0, err
    assert set(channels) == set(R.CHANNELS), "the live view's layout: every channel"
    log = read_run(out)
    # the first subscription starts the playback; the rest subscribe within the same frame
    assert len(msgs[R.TOPIC_TF]) >= log.topics[R.TOPIC_TF] - 2
    _check_decoded(channels, msgs, 5)


def test_port_in_use_is_a_one_line_error(tmp_path):
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        res = subprocess.run([PY, "-m", "asvnav", "sim", "run", "--scenario", SPEC,
                              "--policy", "apf", "--out", str(tmp_path / "x.mcap"),
                              "--foxglove", str(port)], capture_output=True, text=True,
                             timeout=60)
    assert res.returncode != 0
    assert "Traceback" not in res.stderr and "cannot serve" in res.stderr


def test_demo_and_sim_run_have_the_log_options():
    for cmd in (["demo"], ["sim", "run"]):
        res = subprocess.run([PY, "-m", "asvnav", *cmd, "--help"], capture_output=True,
                             text=True, timeout=60)
        assert res.returncode == 0
        assert "--foxglove [HOST:]PORT" in res.stdout and "--overwrite" in res.stdout
