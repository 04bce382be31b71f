"""`asvnav fleet status | reload | watch` against real vessel processes on loopback Zenoh.

No bridge: a plain Zenoh router (a Python session in router mode) and `asvnav vessel`
processes in client mode. Status answers must all arrive from a freshly opened session on
every try (the race of the old docs snippet gave 0 of 7 now and then).
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
import uuid

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_vessel_runtime import build_model, model_id_of

from asvnav import protocol as P
from asvnav.fleet import Fleet, FleetEvent, _decode_reply
from asvnav.fleet.commands import status_row
from asvnav.sim.layout import OBS_DIM
from asvnav.sim_bridge.processes import VesselFleet, free_tcp_port, vessel_command
from asvnav.zenoh_session import build_config
from asvnav.zenoh_session import open_session as zenoh_open

ROUTER_SRC = """
import json, signal, sys, time, zenoh
c = zenoh.Config()
c.insert_json5("mode", '"router"')
c.insert_json5("listen/endpoints", json.dumps([sys.argv[1]]))
c.insert_json5("scouting/multicast/enabled", "false")
s = zenoh.open(c)
signal.signal(signal.SIGTERM, lambda *a: sys.exit(0))
print("router up", flush=True)
while True:
    time.sleep(0.5)
"""

N_APF = 3
DQN_ID = N_APF  # vessel 3 runs dqn
#: Vessels that the reload and watch tests start for themselves and change (a swap, a
#: fallback, a kill), so that the fixture's vessels 0..3 stay as they started and no test
#: depends on which ran before it. Outside 0..5, the ids the status tests ask for.
RELOAD_ID, WATCH_ID = 10, 11


def asvnav(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "asvnav", *args], capture_output=True,
                          text=True, timeout=timeout)


def wait_for(pred, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < end, f"timed out waiting for {what}"
        time.sleep(0.05)


@pytest.fixture(scope="module")
def fleet_env(tmp_path_factory):
    """A router and 4 client-mode vessels (3 apf, 1 dqn) of one run; yields a dict."""
    tmp = tmp_path_factory.mktemp("fleet")
    models = tmp / "models"
    models.mkdir()
    data = build_model("dqn", seed=1)
    (models / "dqn.onnx").write_bytes(data)
    run = f"fleet-{uuid.uuid4().hex[:8]}"
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    with VesselFleet(tmp / "logs") as procs:
        procs.start("router", [sys.executable, "-c", ROUTER_SRC, ep])
        for i in range(N_APF + 1):
            policy, extra = ("apf", ()) if i < N_APF else (
                "dqn", ("--model", str(models / "dqn.onnx")))
            procs.start(f"vessel{i}", vessel_command(i, run, policy, [ep],
                                                     extra=("--zenoh-mode", "client", *extra)))
        env = {"run": run, "ep": ep, "procs": procs, "models": models, "tmp": tmp,
               "zargs": ["--connect", ep, "--no-multicast-scouting"],
               "model_id": model_id_of(data)}
        session = open_session(ep)
        try:
            f = Fleet(session, run)
            wait_for(lambda: f.discover(time.monotonic() + 0.5) >= set(range(N_APF + 1))
                     or procs.dead(), 60, "the vessels' liveliness tokens")
            assert not procs.dead(), {n: procs.log_tail(n) for n in procs.dead()}
            f.close()
        finally:
            session.close()
        yield env


def open_session(ep: str):
    return zenoh_open(build_config(mode="client", connect=[ep], multicast_scouting=False),
                      connect_timeout=30)


def wait_presence(env: dict, vessel: int, present: bool) -> None:
    """Wait (60 s at most) until `vessel`'s liveliness token is there (present) or gone."""
    session = open_session(env["ep"])
    try:
        f = Fleet(session, env["run"])
        try:
            wait_for(lambda: (vessel in f.discover(time.monotonic() + 0.5)) == present
                     or (present and f"vessel{vessel}" in env["procs"].dead()), 60,
                     f"vessel {vessel}'s token to {'come' if present else 'go'}")
        finally:
            f.close()
    finally:
        session.close()
    if present:
        assert f"vessel{vessel}" not in env["procs"].dead(), \
            env["procs"].log_tail(f"vessel{vessel}")


def start_dqn_vessel(env: dict, vessel: int) -> None:
    """Start `vessel` of the fixture's run on the fixture's dqn model (models/dqn.onnx)."""
    env["procs"].start(f"vessel{vessel}", vessel_command(
        vessel, env["run"], "dqn", [env["ep"]],
        extra=("--zenoh-mode", "client", "--model", str(env["models"] / "dqn.onnx"))))


def stop_vessel(env: dict, vessel: int) -> None:
    """Kill `vessel` and wait until its token is gone (the next test does not see it)."""
    env["procs"].kill(f"vessel{vessel}")
    wait_presence(env, vessel, False)


def test_status_answers_on_every_fresh_session(fleet_env):
    """20 back-to-back tries, each from a freshly opened session: every vessel answers."""
    got = []
    for _ in range(20):
        session = open_session(fleet_env["ep"])
        try:
            f = Fleet(session, fleet_env["run"])
            answers, expected = f.status(time.monotonic() + 10.0)
            f.close()
        finally:
            session.close()
        got.append((len([a for a in answers.values() if a.error is None]), len(expected)))
    assert got == [(N_APF + 1, N_APF + 1)] * 20


def test_status_cli(fleet_env):
    r = asvnav("fleet", "status", "--run", fleet_env["run"], "--expect", str(N_APF + 1),
               "--json", *fleet_env["zargs"])
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["ok"] and not out["missing"]
    rows = {row["vessel"]: row for row in out["vessels"]}
    assert sorted(rows) == list(range(N_APF + 1))
    assert rows[DQN_ID]["model_id"] == fleet_env["model_id"]
    assert rows[0]["model_id"] == "apf"
    for row in rows.values():
        assert row["fallbacks"] == 0 and row["uptime_s"] > 0 and row["host"]
        # apf/dqn: no memory, no safety layer (the counters are there, at 0)
        assert row["memory_resets"] == 0 and row["interventions"] == 0
    r = asvnav("fleet", "status", "--run", fleet_env["run"], *fleet_env["zargs"])
    assert r.returncode == 0, r.stderr
    assert "4 of 4 vessels answered" in r.stderr
    assert r.stdout.splitlines()[0].split()[:3] == ["vessel", "model", "swaps"]


def test_status_names_the_missing_and_fails(fleet_env):
    # vessels 0..5 expected, 4 and 5 do not exist
    r = asvnav("fleet", "status", "--run", fleet_env["run"], "--expect", "6", "--wait", "2",
               *fleet_env["zargs"])
    assert r.returncode == 1
    assert "vessel 4 did not answer: no liveliness token" in r.stdout
    assert "vessel 5 did not answer: no liveliness token" in r.stdout
    r = asvnav("fleet", "status", "--run", "nobody-" + uuid.uuid4().hex[:6], "--wait", "1",
               *fleet_env["zargs"])
    assert r.returncode == 1 and "no vessel of run" in r.stdout
    # a reload that finds no vessel fails the same way (it was exit 2, as a usage error)
    nobody = "nobody-" + uuid.uuid4().hex[:6]
    r = asvnav("fleet", "reload", "--run", nobody, "--id", "all", "--model", "m.onnx",
               "--wait", "1", *fleet_env["zargs"])
    assert r.returncode == 1 and "no vessel of run" in r.stdout, r.stderr
    r = asvnav("fleet", "reload", "--run", nobody, "--id", "all", "--model", "m.onnx",
               "--wait", "1", "--json", *fleet_env["zargs"])
    assert r.returncode == 1 and json.loads(r.stdout) == {
        "run": nobody, "model": "m.onnx", "ok": False, "vessels": []}
    # no bridge steps this run: every vessel answers, none with a decision
    r = asvnav("fleet", "status", "--run", fleet_env["run"], "--expect", str(N_APF + 1),
               "--min-decisions", "1", "--wait", "1.5", *fleet_env["zargs"])
    assert r.returncode == 1, r.stdout
    for v in range(N_APF + 1):
        assert f"vessel {v}: 0 decision(s), fewer than 1 within 1.5 s" in r.stdout, r.stdout
    assert "did not answer" not in r.stdout
    r = asvnav("fleet", "status", "--run", fleet_env["run"], "--min-decisions", "1",
               "--wait", "1", "--json", *fleet_env["zargs"])
    out = json.loads(r.stdout)
    assert r.returncode == 1 and not out["ok"] and not out["missing"]
    assert out["short_of_decisions"] == [{"vessel": v, "decisions": 0}
                                         for v in range(N_APF + 1)]


def test_short_of_decisions_counts_only_whole_answers():
    """`--min-decisions`: a vessel is short until it has answered, without an error, with a
    count that is an int of at least D (a bool or a string counts as 0)."""
    from asvnav.fleet import Answer
    from asvnav.fleet.commands import _short_of

    answers = {0: Answer(0, body={"decisions": 5}), 1: Answer(1, body={"decisions": True}),
               2: Answer(2, error="refused"), 3: Answer(3, body={"decisions": "9"}),
               4: Answer(4, body={"decisions": 1})}
    assert _short_of(answers, {0, 1, 2, 3, 4, 5}, 2) == [1, 2, 3, 4, 5]
    assert _short_of(answers, {0, 4}, 1) == []


def test_reload_accepts_refuses_and_keeps_the_old_model(fleet_env):
    """On a dqn vessel of its own (RELOAD_ID): a broken and a mismatched model are refused
    and the old one kept; "all" asks every vessel present; a good model is swapped in."""
    models, run, zargs = fleet_env["models"], fleet_env["run"], fleet_env["zargs"]
    v = RELOAD_ID
    start_dqn_vessel(fleet_env, v)
    try:
        wait_presence(fleet_env, v, True)
        _reload_checks(fleet_env, models, run, zargs, v)
    finally:
        stop_vessel(fleet_env, v)


def _reload_checks(fleet_env: dict, models, run: str, zargs: list[str], v: int) -> None:
    new = build_model("dqn", seed=2)
    (models / "dqn-v2.onnx").write_bytes(new)
    (models / "broken.onnx").write_bytes(b"not an onnx file")
    (models / "iqn.onnx").write_bytes(build_model("iqn", seed=3))

    def reload(ids: str, name: str) -> tuple[int, dict]:
        r = asvnav("fleet", "reload", "--run", run, "--id", ids, "--model",
                   str(models / name), "--json", *zargs)
        assert r.stdout.strip(), r.stderr
        out = json.loads(r.stdout)
        out["stderr"] = r.stderr  # shown by a failing assertion below
        return r.returncode, out

    rc, out = reload(str(v), "broken.onnx")
    assert rc == 1, out
    (res,) = out["vessels"]
    assert not res["accepted"] and res["error"] and res["model_id"] == fleet_env["model_id"]
    rc, out = reload(str(v), "iqn.onnx")
    assert rc == 1 and "cannot replace" in out["vessels"][0]["error"], out
    # "all": every vessel present is asked; none takes a broken file
    rc, out = reload("all", "broken.onnx")
    assert rc == 1, out
    by = {r["vessel"]: r for r in out["vessels"]}
    assert sorted(by) == [*range(N_APF + 1), v], out
    assert all(not r["accepted"] for r in by.values()), out
    assert all("no model" in by[i]["error"] for i in range(N_APF)), out
    assert by[DQN_ID]["model_id"] == by[v]["model_id"] == fleet_env["model_id"], out
    rc, out = reload(f"0,{v}", "dqn-v2.onnx")
    assert rc == 1, out  # the apf vessel has no model to reload
    by = {r["vessel"]: r for r in out["vessels"]}
    assert sorted(by) == [0, v]
    assert by[v]["accepted"] and by[v]["swapped"], out
    assert by[v]["model_id"] == model_id_of(new)
    assert not by[0]["accepted"] and "no model" in by[0]["error"], out
    r = asvnav("fleet", "status", "--run", run, "--json", "--expect", str(N_APF + 1),
               *zargs)  # and every vessel whose token is seen: v too
    row = {x["vessel"]: x for x in json.loads(r.stdout)["vessels"]}[v]
    assert row["model_id"] == model_id_of(new) and row["swaps"] == 1, (row, r.stderr)
    # the swap is in the vessel's log at the default log level (no -v)
    log = fleet_env["procs"].log_tail(f"vessel{v}", 200)
    assert f"now deciding with model {model_id_of(new)}" in log, log
    # a vessel that is not there is not asked: reload gives up after --wait, never waits
    # the --timeout of an answer (600 s here; the call itself may take 60 s)
    r = asvnav("fleet", "reload", "--run", run, "--id", "9", "--model", str(models / "x"),
               "--wait", "1", "--timeout", "600", *zargs)
    assert r.returncode == 1 and "vessel 9: refused: no liveliness token" in r.stdout, \
        (r.stdout, r.stderr)


def test_watch_sees_swaps_fallbacks_joins_and_losses(fleet_env):
    """On a dqn vessel of its own (WATCH_ID), started after the watch: its join, a fallback,
    a swap and its loss; and a forged action's intervention flag."""
    import zenoh

    run, ep, procs = fleet_env["run"], fleet_env["ep"], fleet_env["procs"]
    session = open_session(ep)
    events: list[FleetEvent] = []
    cond = threading.Condition()

    def on_event(ev: FleetEvent) -> None:
        with cond:
            events.append(ev)
            cond.notify_all()

    def wait_event(pred, what: str, timeout: float = 30.0) -> FleetEvent:
        end = time.monotonic() + timeout
        with cond:
            while True:
                for ev in events:
                    if pred(ev):
                        return ev
                left = end - time.monotonic()
                assert left > 0, f"no {what} event; got {[e.as_dict() for e in events]}"
                cond.wait(left)

    v = WATCH_ID
    f = Fleet(session, run)
    stop = f.watch(on_event)
    started = False
    try:
        start_dqn_vessel(fleet_env, v)
        started = True
        wait_event(lambda e: e.kind == "joined" and e.vessel == v, "join", 60)
        pub = session.declare_publisher(P.obs_key(run, v),
                                        congestion_control=zenoh.CongestionControl.BLOCK)
        answered: list[int] = []
        action_sub = session.declare_subscriber(
            P.action_key(run, v),
            lambda s: answered.append(P.decode_action(s.payload.to_bytes()).step))
        obs = np.zeros(OBS_DIM)
        obs[0:2] = (20.0, 3.0)
        step = 1000

        def send(o: np.ndarray) -> None:
            nonlocal step
            step += 1
            pub.put(P.encode_obs(run, v, 0, step, o, time.time_ns()))

        wait_for(lambda: (send(obs), answered)[1], 30, "a first action")
        bad = obs.copy()
        bad[5] = np.nan
        send(bad)
        ev = wait_event(lambda e: e.kind == "fallback", "fallback")
        assert ev.vessel == v and "non-finite" in ev.detail
        third = build_model("dqn", seed=4)
        (fleet_env["models"] / "dqn-v3.onnx").write_bytes(third)
        res = f.reload([v], str(fleet_env["models"] / "dqn-v3.onnx"),
                       time.monotonic() + 10, 30)
        assert res[v].body and res[v].body["ok"], res
        send(obs)
        ev = wait_event(lambda e: e.kind == "swap", "swap")
        assert ev.vessel == v and ev.detail.split(" -> ")[1].startswith(model_id_of(third))
        procs.kill(f"vessel{v}")
        started = False
        wait_event(lambda e: e.kind == "lost" and e.vessel == v, "loss")
        # a safety layer's intervention, as a vessel running a +shield policy flags it;
        # first, the same from vessel 7 in vessel 3's name: the key says who sent it, so
        # that one is no event (one session's puts arrive in order)
        now = time.time_ns()
        session.put(P.action_key(run, 7), P.encode_action(
            run, 3, 0, 5, 3, "apf", t_obs_sent_ns=now, t_obs_recv_ns=now,
            decision_latency_s=0.001, flags=P.ACTION_FLAG_SHIELD_CHANGED))
        session.put(P.action_key(run, 7), P.encode_action(
            run, 7, 0, 5, 3, "apf", t_obs_sent_ns=now, t_obs_recv_ns=now,
            decision_latency_s=0.001, flags=P.ACTION_FLAG_SHIELD_CHANGED))
        ev = wait_event(lambda e: e.kind == "intervention", "intervention")
        assert ev.vessel == 7 and "changed the action" in ev.detail
        assert not [e for e in events if e.kind == "intervention" and e.vessel == 3], \
            [e.as_dict() for e in events]
        action_sub.undeclare()
        pub.undeclare()
    finally:
        stop()
        f.close()
        session.close()
        if started:
            procs.kill(f"vessel{v}")
    # the vessel's token is gone before the next test asks who is there
    wait_presence(fleet_env, v, False)


def test_watch_cli_runs_for_its_duration(fleet_env):
    r = asvnav("fleet", "watch", "--run", fleet_env["run"], "--duration", "1", "--json",
               *fleet_env["zargs"])
    assert r.returncode == 0, r.stderr
    joined = {json.loads(ln)["vessel"] for ln in r.stdout.splitlines()
              if json.loads(ln)["event"] == "joined"}
    assert joined == set(range(N_APF + 1))  # those of the fixture; none was stopped


@pytest.mark.parametrize("argv, msg", [
    (["status", "--run", "bad run"], "run id"),
    (["status", "--run", "r", "--wait", "0"], "--wait"),
    (["status", "--run", "r", "--wait", "nan"], "--wait"),
    (["status", "--run", "r", "--expect", "0"], "--expect"),
    (["reload", "--run", "r", "--id", "x", "--model", "m"], "--id"),
    (["reload", "--run", "r", "--id", "-1", "--model", "m"], "--id"),
    (["watch", "--run", "r", "--duration", "-1"], "--duration"),
])
def test_bad_arguments_are_one_line_errors(argv, msg):
    r = asvnav("fleet", *argv, "--no-multicast-scouting", "--connect",
               f"tcp/127.0.0.1:{free_tcp_port()}", "--zenoh-mode", "peer")
    assert r.returncode == 2 and msg in r.stderr and "Traceback" not in r.stderr


class _Reply:
    def __init__(self, ok: bytes | None, err: bytes | None) -> None:
        class _S:
            def __init__(self, raw: bytes) -> None:
                self.payload = self
                self._raw = raw

            def to_bytes(self) -> bytes:
                return self._raw

        self.ok = _S(ok) if ok is not None else None
        self.err = _S(err) if err is not None else None


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=300), st.booleans())
def test_hostile_replies_give_answers_not_crashes(raw, as_ok):
    a = _decode_reply(3, _Reply(raw if as_ok else None, None if as_ok else raw))
    assert a.vessel == 3 and (a.body is not None or a.error)
    if a.body is not None:
        assert status_row(3, a.body)["vessel"] == 3


@settings(max_examples=100, deadline=None)
@given(st.dictionaries(st.sampled_from(["model_id", "swaps", "decisions", "host",
                                        "nonfinite_obs", "policy_errors", "uptime_s"]),
                       st.one_of(st.none(), st.integers(0, 10**6), st.text(max_size=5))))
def test_status_row_of_odd_bodies(body):
    row = status_row(1, body)
    assert row["vessel"] == 1
    counts = [body.get(k) for k in ("nonfinite_obs", "policy_errors")]
    if all(isinstance(c, int) for c in counts):
        assert row["fallbacks"] == sum(counts)


def test_client_without_router_retries_then_gives_up_clearly():
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    r = asvnav("vessel", "--id", "0", "--run", "noroute", "--policy", "apf", "--zenoh-mode",
               "client", "--connect", ep, "--no-multicast-scouting", "--connect-timeout", "1.5")
    assert r.returncode == 2, r.stderr
    assert "cannot reach the Zenoh router yet" in r.stderr  # the retry's log line
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("asvnav: error: cannot open the Zenoh session") and "gave up" in last
    r = asvnav("fleet", "status", "--run", "x", "--zenoh-mode", "client", "--connect", ep,
               "--no-multicast-scouting", "--connect-timeout", "0")
    assert r.returncode == 2 and "gave up" not in r.stderr and "Traceback" not in r.stderr


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGINT"])
def test_a_signal_while_the_router_is_not_there_stops_the_vessel_cleanly(tmp_path, sig):
    """docs/runtime.md: SIGINT and SIGTERM stop the vessel cleanly, exit code 0. A vessel
    still trying to reach its router (up to --connect-timeout, 300 s) was killed outright
    by SIGTERM (-15) and interrupted by SIGINT (130): its handlers came after the session."""
    import signal

    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    err = tmp_path / "vessel.err"
    with err.open("w") as fh:
        proc = subprocess.Popen(
            [sys.executable, "-m", "asvnav", "vessel", "--id", "0", "--run", "noroute",
             "--policy", "apf", "--zenoh-mode", "client", "--connect", ep,
             "--no-multicast-scouting", "--connect-timeout", "300"],
            stdout=subprocess.DEVNULL, stderr=fh)
    try:
        wait_for(lambda: "cannot reach the Zenoh router yet" in err.read_text(), 120,
                 "the vessel's first retry")
        proc.send_signal(getattr(signal, sig))
        assert proc.wait(timeout=60) == 0, err.read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert "stopped before it reached the router" in err.read_text()


#: Terminal escapes and line breaks a forged vessel or bridge may send (a title change, a
#: screen clear, colour, a fake next line).
HOSTILE_TEXT = "\x1b]0;owned\x07\x1b[2J\x1b[31mred\nvessel 0: accepted\r"


def test_text_from_the_network_is_printed_escaped(fleet_env):
    """A forged vessel (id 12: a token, a status and a reload queryable) and a forged
    end-of-episode message fill every text field with terminal escapes: `fleet status`,
    `reload` and `watch` print them escaped (as \\x1b...), never raw."""
    run, v = fleet_env["run"], 12
    session = open_session(fleet_env["ep"])

    def answer(body: dict):
        def on_query(query) -> None:
            query.reply(query.key_expr, P.encode_json(body))
        return on_query

    status = {"type": "status", "vessel": v, "model_id": HOSTILE_TEXT, "host": HOSTILE_TEXT,
              "policy": HOSTILE_TEXT, "swaps": HOSTILE_TEXT, "decisions": 1,
              "fallbacks": 0, "uptime_s": 1.0}
    refusal = {"type": "reload", "ok": False, "error": HOSTILE_TEXT, "model_id": HOSTILE_TEXT}
    token = session.liveliness().declare_token(P.alive_key(run, v))
    queryables = [session.declare_queryable(P.status_key(run, v), answer(status)),
                  session.declare_queryable(P.control_key(run, v, "reload"), answer(refusal))]
    stop = threading.Event()

    def forge_episode_ends() -> None:
        while not stop.wait(0.1):
            session.put(P.episode_key(run), P.encode_episode(run, 3, HOSTILE_TEXT))

    forger = threading.Thread(target=forge_episode_ends, daemon=True)
    try:
        wait_presence(fleet_env, v, True)
        outs = {
            "status": asvnav("fleet", "status", "--run", run, *fleet_env["zargs"]),
            "reload": asvnav("fleet", "reload", "--run", run, "--id", str(v), "--model",
                             str(fleet_env["models"] / "dqn.onnx"), *fleet_env["zargs"]),
        }
        forger.start()
        outs["watch"] = asvnav("fleet", "watch", "--run", run, "--duration", "2",
                               *fleet_env["zargs"])
    finally:
        stop.set()
        if forger.is_alive():
            forger.join()
        for q in queryables:
            q.undeclare()
        token.undeclare()
        session.close()
    escaped = r"\x1b]0;owned\x07\x1b[2J\x1b[31mred\nvessel 0: accepted\r"
    for name, r in outs.items():
        text = r.stdout + r.stderr
        assert "\x1b" not in text and "\x07" not in text and "\r" not in text, (name, text)
        assert "Traceback" not in text, (name, text)
        assert escaped[:40] in r.stdout, (name, r.stdout)  # the field was printed, escaped
    row = next(ln for ln in outs["status"].stdout.splitlines() if ln.startswith(f"{v} "))
    assert row.count(escaped[:20]) >= 3, row  # model, swaps and host: each escaped
    assert outs["reload"].returncode == 1
    assert f"vessel {v}: refused: {escaped}" in outs["reload"].stdout
    assert "episode_end" in outs["watch"].stdout and outs["watch"].returncode == 0
    wait_presence(fleet_env, v, False)


class _Sub:
    def undeclare(self) -> None:
        pass


class _Bytes:
    def __init__(self, data: bytes) -> None:
        self._data = data

    def to_bytes(self) -> bytes:
        return self._data


class _Sample:
    def __init__(self, key: str, data: bytes) -> None:
        self.key_expr, self.payload = key, _Bytes(data)


class _Session:
    """Stands in for a Zenoh session in the unit fuzz below: keeps the watch's callbacks."""

    def __init__(self) -> None:
        self.callbacks: dict[str, object] = {}

    def liveliness(self) -> _Session:
        return self

    def declare_subscriber(self, key: str, callback: object, **_: object) -> _Sub:
        self.callbacks[key] = callback
        return _Sub()


_KEYS = st.sampled_from(["asvnav/fz/vessel/3/action", "asvnav/fz/vessel/7/action",
                         "asvnav/fz/vessel/3/obs", "asvnav/other/vessel/3/action",
                         "asvnav/fz/vessel/03/action", "asvnav/fz/vessel/x/action", "junk",
                         "asvnav/fz/vessel/4294967295/action"])


@st.composite
def _actions(draw: st.DrawFn) -> bytes:
    """Action payloads: well formed (of any vessel, run, flags, model id) or damaged."""
    payload = P.encode_action(
        draw(st.sampled_from(["fz", "other"])), draw(st.sampled_from([3, 7, 2**32 - 1])),
        draw(st.integers(0, 2**32 - 1)), draw(st.integers(0, 2**64 - 1)),
        draw(st.integers(0, 8)), draw(st.sampled_from(["apf", "m-1", "m-2\u00e9"])),
        t_obs_sent_ns=1, t_obs_recv_ns=2, decision_latency_s=0.001,
        flags=draw(st.integers(0, 0xF)))  # the four known flags (others do not encode)
    cut = draw(st.integers(0, len(payload)))
    return draw(st.sampled_from([payload, payload[:cut], payload[:cut] + b"\xff" * 3]))


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(_KEYS, _actions() | st.binary(max_size=200)), max_size=12))
def test_fuzz_watch_events_name_only_the_key_s_vessel(samples):
    """Whatever arrives on the action keys, the watch never raises, and every event it
    makes names the vessel of the key the sample came on (a vessel can publish only on
    its own key), with printable details."""
    session = _Session()
    fleet = Fleet(session, "fz")  # type: ignore[arg-type]
    events: list[FleetEvent] = []
    stop = fleet.watch(events.append)
    on_action = session.callbacks[P.any_vessel_key("fz", "action")]
    for key, data in samples:
        before = len(events)
        on_action(_Sample(key, data))  # type: ignore[operator]
        for ev in events[before:]:
            assert key == P.action_key("fz", ev.vessel), (key, ev)
            assert ev.detail.isprintable() and len(ev.detail) < 400
    stop()
