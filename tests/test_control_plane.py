"""Issue 19, section 2, vessel side: control queries and observations that used to crash,
block, poison or mislead a vessel, each sent over real Zenoh on loopback to a real
`asvnav vessel` process. Each is refused or survived, and the vessel keeps deciding.

The simulator side and the helpers (Sim, Vessel, tiny ONNX models) are those of
tests/test_vessel_runtime.py.
"""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from asvnav import protocol as P
from asvnav.runtime.vessel import (
    ERROR_MAX_CHARS,
    MODEL_MAX_BYTES,
    OUTSIDE_MODELS_DIR,
    ModelPathError,
    resolve_model_path,
)
from tests import test_vessel_runtime as _vr
from tests.test_vessel_runtime import deploy, make_observations, model_id_of, new_run

# the simulator peer, the vessel processes and the tiny models of test_vessel_runtime
sim, vessels, models = _vr.sim, _vr.vessels, _vr.models


def raw_query(sim, key: str, payload: bytes | None) -> dict:
    """One query with a raw payload; the single reply decoded (ok or error reply)."""
    replies = list(sim.session.get(key, payload=payload, timeout=10.0))
    assert len(replies) == 1, f"{len(replies)} replies to {key}"
    r = replies[0]
    sample = r.ok if r.ok is not None else r.err
    return P.decode_json(sample.payload.to_bytes())


class Stepper:
    """Sends the next observation of epoch 1 and checks that the vessel answers it."""

    def __init__(self, sim, run: str, vessel: int = 0) -> None:
        self.sim, self.run, self.vessel, self.step = sim, run, vessel, 0

    def decide(self) -> P.ActionMessage:
        msg = self.sim.request(self.run, self.vessel, 0, self.step,
                               make_observations(1, self.step)[0], epoch=1)
        self.step += 1
        return msg


def test_control_queries_that_used_to_kill_the_vessel_get_ok_false(sim, vessels, tmp_path,
                                                                    models):
    """NUL byte, lone surrogate, wrong types, "v": true, junk, oversize: ok false, alive."""
    run = new_run()
    mdir = tmp_path / "models"
    mdir.mkdir()
    (mdir / "m.onnx").write_bytes(models["iqn_a"])
    v = vessels(run, 0, "iqn", "--model", str(mdir / "m.onnx")).wait_ready()
    step = Stepper(sim, run)
    step.decide()
    reload_key = P.control_key(run, 0, "reload")
    payloads = [
        b'{"v":1,"path":"a\\u0000"}',
        b'{"v":1,"path":"\\ud800"}',
        b'{"v":1,"path":"\\udcff/m.onnx"}',
        b'{"v":1,"path":3}',
        b'{"v":1,"path":["m.onnx"]}',
        b'{"v":1,"path":{"a":1}}',
        b'{"v":true,"path":"m.onnx"}',
        b'{"v":1.0}',
        b"[1, 2]",
        b"\xff\xfe",
        b"{" * 50_000,
        b'{"v":1,"path":"' + b"x" * 100_000 + b'"}',
        b'{"v":1,"path":"m.onnx","x":' + b"9" * 5000 + b"}",
    ]
    for payload in payloads:
        reply = raw_query(sim, reload_key, payload)
        assert reply["ok"] is False, payload[:40]
        assert len(reply["error"]) <= ERROR_MAX_CHARS
        assert v.proc.poll() is None, f"{payload[:40]!r} ended the vessel:\n{v.log()}"
        step.decide()
    # other control commands with junk payloads
    for cmd in ("reset", "selfdestruct", "status-x"):
        reply = raw_query(sim, P.control_key(run, 0, cmd), b"\x00" * 1000)
        assert reply["ok"] is False, cmd  # reset took any payload; it takes none or {"v":1}
    for ok in (None, b'{"v":1}'):
        assert raw_query(sim, P.control_key(run, 0, "reset"), ok)["ok"] is True
    step.decide()
    status = sim.status(run, 0)
    assert status["decisions"] == step.step and status["model_id"] == model_id_of(models["iqn_a"])
    assert status["rejected"] == len(payloads) + 1  # each refused reload, the junk reset
    assert len(json.dumps(status)) < 20_000  # nothing big kept
    # still a working reload after all that
    (mdir / "b.onnx").write_bytes(models["iqn_b"])
    reply = sim.query(reload_key, P.encode_reload_request("b.onnx"))  # relative: models dir
    assert reply["ok"] is True and reply["swapped"] is True
    assert step.decide().model_id == model_id_of(models["iqn_b"])


def test_reload_accepts_only_regular_files_under_the_models_dir(sim, vessels, tmp_path,
                                                                models):
    """Outside paths (existing or not) get one identical answer; FIFOs, directories and
    oversize files are refused before anything is read; planted models are not swapped."""
    run = new_run()
    mdir = tmp_path / "models"
    mdir.mkdir()
    live = mdir / "live.onnx"
    live.write_bytes(models["iqn_a"])
    id_a = model_id_of(models["iqn_a"])
    outside = tmp_path / "planted.onnx"
    outside.write_bytes(models["iqn_b"])  # a valid model, planted outside the directory
    v = vessels(run, 0, "iqn", "--model", str(live)).wait_ready()
    step = Stepper(sim, run)
    step.decide()
    reload_key = P.control_key(run, 0, "reload")

    def reload(path: str) -> dict:
        reply = sim.query(reload_key, P.encode_reload_request(path))  # fails after 5 s
        assert reply["ok"] is False, (path, reply)
        assert len(reply["error"]) <= ERROR_MAX_CHARS
        assert v.proc.poll() is None, v.log()
        return reply

    # the existence oracle is gone: the same reply for existing and missing outside paths
    (mdir / "escape.onnx").symlink_to(outside)
    (mdir / "zero.onnx").symlink_to("/dev/zero")
    outside_paths = ["/etc/shadow", "/etc/passwd", "/proc/self/environ", "/etc", "/dev/zero",
                     "/nonexistent/x.onnx", str(outside), "../planted.onnx",
                     str(tmp_path / "missing.onnx"), "escape.onnx", "zero.onnx",
                     str(mdir) + "/../planted.onnx", str(mdir), "."]
    replies = {p: reload(p) for p in outside_paths}
    assert {r["error"] for r in replies.values()} == {OUTSIDE_MODELS_DIR}, replies
    # inside the directory: a FIFO (used to block the main thread for ever), a directory,
    # an oversize (sparse) file and a missing file are refused without reading them
    os.mkfifo(mdir / "fifo.onnx")
    (mdir / "sub").mkdir()
    with open(mdir / "huge.onnx", "wb") as f:
        f.truncate(MODEL_MAX_BYTES + 1)
    assert "not a regular file" in reload("fifo.onnx")["error"]
    assert "not a regular file" in reload("sub")["error"]
    assert "larger than" in reload("huge.onnx")["error"]
    assert "not found" in reload("gone.onnx")["error"]
    status = sim.status(run, 0)
    assert status["model_id"] == id_a and status["swaps"] == 0
    assert step.decide().model_id == id_a
    # the watched file itself replaced by a FIFO: the watch goes on, decisions go on
    before = status["warning_count"]
    os.unlink(live)
    os.mkfifo(live)
    status = sim.wait_status(run, 0, lambda s: s["warning_count"] > before)
    assert "not a regular file" in status["last_error"]
    assert step.decide().model_id == id_a
    # and a good model deployed over it is taken
    os.unlink(live)
    deploy(live, models["iqn_b"])
    status = sim.wait_status(run, 0, lambda s: s["swaps"] == 1)
    assert status["model_id"] == model_id_of(models["iqn_b"])
    assert step.decide().model_id == model_id_of(models["iqn_b"])
    # SIGTERM still stops it (the fixture checks exit code 0)
    assert v.stop(signal.SIGTERM) == 0, v.log()


def test_a_huge_reload_path_is_not_kept(sim, vessels, tmp_path, models):
    run = new_run()
    path = tmp_path / "m.onnx"
    path.write_bytes(models["iqn_a"])
    vessels(run, 0, "iqn", "--model", str(path)).wait_ready()
    reply = raw_query(sim, P.control_key(run, 0, "reload"),
                      P.encode_reload_request("/" + "a" * 5_000_000))
    assert reply["ok"] is False and len(reply["error"]) <= ERROR_MAX_CHARS
    status = sim.status(run, 0)
    assert len(json.dumps(status)) < 20_000
    assert status["model_path"] == str(path)


def test_step_poisoning_and_restarted_bridges_need_no_reset(sim, vessels):
    """A forged step 2**64-1 (with the current epoch or an invented one) does not lock the
    vessel out; a new epoch (next episode, restarted bridge) is taken at once, whatever its
    episode and step numbers. No control/reset anywhere."""
    run = new_run()
    vessels(run, 0, "apf").wait_ready()
    obs = make_observations(40, 9)
    for k in range(5):
        assert sim.request(run, 0, 450, k, obs[k], epoch=11).step == k
    # poisoning with the current epoch: refused, no action
    sim.send(run, 0, 450, 2**64 - 1, obs[5], epoch=11)
    sim.wait_status(run, 0, lambda s: s["implausible"] == 1)
    for k in range(5, 10):
        assert sim.request(run, 0, 450, k, obs[k], epoch=11).step == k
    # poisoning with an invented epoch: answered (the bridge refuses that action), and the
    # real epoch is followed again at once
    assert sim.request(run, 0, 450, 2**64 - 1, obs[10], epoch=666).epoch == 666
    for k in range(10, 15):  # each answered, and none stale (the status below)
        assert sim.request(run, 0, 450, k, obs[k], epoch=11).step == k
    # the bridge restarts with the same run id: a new epoch, step 0, same episode number
    for k in range(5):
        assert sim.request(run, 0, 450, k, obs[20 + k], epoch=12).step == k
    # the next episode (another scenario, a smaller index): a new epoch again
    for k in range(5):
        assert sim.request(run, 0, 2, k, obs[30 + k], epoch=13).episode == 2
    status = sim.status(run, 0)
    assert status["decisions"] == 5 + 5 + 1 + 5 + 5 + 5 and status["implausible"] == 1
    assert status["epochs"] == 5 and status["stale"] == 0


def test_models_dir_must_hold_the_starting_model(tmp_path, models, capsys):
    from asvnav.cli import main

    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    (tmp_path / "a" / "m.onnx").write_bytes(models["iqn_a"])
    args = ["vessel", "--id", "0", "--run", "r", "--policy", "iqn", "--no-multicast-scouting",
            "--listen", "tcp/127.0.0.1:0", "--model", str(tmp_path / "a" / "m.onnx")]
    assert main([*args, "--models-dir", str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err
    assert "not a model file under the vessel's models directory" in err
    assert err.count("\n") == 1
    assert main([*args, "--models-dir", str(tmp_path / "nope")]) == 2
    assert "is not a directory" in capsys.readouterr().err


# ------------------------------------------------------------------------- fuzzing


@pytest.fixture(scope="module")
def fuzz_dir(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("fuzz")
    mdir = root / "models"
    mdir.mkdir()
    (mdir / "ok.onnx").write_bytes(b"x" * 10)
    (mdir / "sub").mkdir()
    os.mkfifo(mdir / "fifo")
    (mdir / "out").symlink_to(root)
    (mdir / "loop").symlink_to(mdir / "loop")
    (root / "secret").write_bytes(b"s")
    return mdir


_PATH_PIECES = st.sampled_from(["ok.onnx", "sub", "fifo", "out", "loop", "..", ".", "/",
                                "secret", "/etc/shadow", "/dev/zero", "\x00", "\ud800", "",
                                "//", "a" * 300, "\x1b[2J", "/proc/self/fd/0"])


@settings(max_examples=300, deadline=None)
@given(st.one_of(st.lists(_PATH_PIECES, max_size=6).map("/".join),
                 st.lists(_PATH_PIECES, max_size=6).map("".join), st.text(max_size=60)))
def test_fuzz_resolve_model_path_raises_only_model_path_error(fuzz_dir, path):
    try:
        got, real = resolve_model_path(path, fuzz_dir)
    except ModelPathError as exc:
        assert len(str(exc)) <= ERROR_MAX_CHARS and "secret" not in str(exc)
        return
    root = os.path.realpath(fuzz_dir)
    assert os.path.commonpath([str(real), root]) == root
    assert real.is_file() and real.name == "ok.onnx"


def test_resolve_model_path_outside_answers_never_depend_on_existence(fuzz_dir):
    root = fuzz_dir.parent
    answers = set()
    for p in (root / "secret", root / "nothing", "/etc/shadow", "/nonexistent", "out/secret",
              "out/nothing", "../secret", "../nothing"):
        with pytest.raises(ModelPathError) as err:
            resolve_model_path(p, fuzz_dir)
        answers.add(str(err.value))
    assert answers == {OUTSIDE_MODELS_DIR}



class FakeQuery:
    """Stands in for a zenoh.Query in the unit fuzz of the control handler: records the
    replies. (The handler runs against real queries in the tests above.)"""

    def __init__(self, key: str, payload: bytes | None) -> None:
        import zenoh

        self.key_expr = key
        self.payload = None if payload is None else zenoh.ZBytes(payload)
        self.replies: list[dict] = []

    def reply(self, key: str, payload: bytes, **kw) -> None:
        self.replies.append(P.decode_json(payload))

    def reply_err(self, payload: bytes, **kw) -> None:
        self.replies.append(P.decode_json(payload))

    def drop(self) -> None:
        pass


@pytest.fixture(scope="module")
def unit_runtime(tmp_path_factory, models):
    """A VesselRuntime on a tiny DQN model, not started (no Zenoh traffic needed)."""
    from asvnav.policies.base import make_policy
    from asvnav.runtime.vessel import VesselRuntime

    mdir = tmp_path_factory.mktemp("unit") / "models"
    mdir.mkdir()
    (mdir / "m.onnx").write_bytes(models["dqn"])
    policy = make_policy("dqn", model=mdir / "m.onnx")
    return VesselRuntime(None, "fz", 0, "dqn", policy)  # type: ignore[arg-type]


_COMMANDS = st.sampled_from(["reload", "reset", "status", "nope", "Reload", "a/b", "", "**"])
_PAYLOADS = st.one_of(
    st.none(), st.binary(max_size=200),
    st.dictionaries(st.sampled_from(["v", "path"]), st.one_of(
        st.none(), st.booleans(), st.integers(), st.floats(), st.text(max_size=30),
        st.lists(st.integers(), max_size=3), _PATH_PIECES), max_size=2).map(
            lambda d: json.dumps(d).encode()))


@settings(max_examples=300, deadline=None)
@given(_COMMANDS, _PAYLOADS)
def test_fuzz_control_handler_always_answers_and_never_raises(unit_runtime, command, payload):
    rt = unit_runtime
    q = FakeQuery(f"asvnav/fz/vessel/0/control/{command}", payload)
    before = rt.model_id
    rt._on_control(q)
    rt.poll(0.001)  # the main thread's part: serve a queued reload
    assert len(q.replies) == 1, (command, payload)
    reply = q.replies[0]
    assert isinstance(reply["ok"], bool)
    if not reply["ok"]:
        assert len(reply["error"]) <= ERROR_MAX_CHARS
    assert rt.model_id == before  # nothing planted could be swapped in
    assert len(json.dumps(rt.status())) < 20_000


def test_sigterm_stops_the_vessel_while_it_serves_reloads(sim, tmp_path, models):
    """The signal handler wakes the main thread through a queue that is safe to use from a
    signal handler: with a Queue, a SIGTERM that landed while the main thread was inside
    its `get` deadlocked the process (seen in the suite: SIGTERM never stopped it)."""
    import threading

    from tests.test_vessel_runtime import Vessel

    path = tmp_path / "m.onnx"
    path.write_bytes(models["dqn"])
    for attempt in range(4):
        run = new_run()
        v = Vessel(sim, tmp_path, run, 0, "dqn", "--model", str(path)).wait_ready()
        done, stopping = threading.Event(), threading.Event()
        answered: list[int] = []
        errors: list[BaseException] = []

        def spam(run: str = run, done: threading.Event = done,
                 stopping: threading.Event = stopping, answered: list[int] = answered,
                 errors: list[BaseException] = errors) -> None:
            while not done.is_set():
                try:
                    got = list(sim.session.get(P.control_key(run, 0, "reload"), timeout=1.0))
                except Exception as exc:  # noqa: BLE001 (recorded, and checked below)
                    if not stopping.is_set():
                        errors.append(exc)
                    return
                if got and got[0].ok is not None:
                    answered.append(1)

        threads = [threading.Thread(target=spam, daemon=True) for _ in range(3)]
        for t in threads:
            t.start()
        # the signal lands while reloads are being served: after 3 + attempt answers
        deadline = time.monotonic() + 60
        while len(answered) < 3 + attempt and not errors and time.monotonic() < deadline:
            time.sleep(0.01)  # polling the answer count, with a deadline
        assert len(answered) >= 3 + attempt and not errors, (len(answered), errors, v.log())
        stopping.set()
        try:
            assert v.stop(signal.SIGTERM) == 0, v.log()
        finally:
            done.set()
            if v.proc.poll() is None:
                v.proc.kill()
        for t in threads:
            t.join(5)
