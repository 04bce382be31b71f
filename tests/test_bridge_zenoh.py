"""The bridge over real Zenoh sessions on loopback, with every vessel in its own process.

Each test opens its own endpoints (tcp/127.0.0.1:<free port>, multicast scouting off) and run
ids, starts `asvnav sim run` and `asvnav vessel` as child processes (each in its own process
group, all stopped at the end) and checks what the bridge logged.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import zenoh

from asvnav import protocol as P
from asvnav.policies.base import make_policy
from asvnav.policies.evaluate import rollout
from asvnav.sim.files import load_scenario
from asvnav.sim_bridge.processes import VesselFleet, free_tcp_port, vessel_command
from asvnav.sim_bridge.replay import RunLog, RunLogError, model_timeline, read_run, summary_text
from asvnav.zenoh_session import build_config

REPO = Path(__file__).resolve().parent.parent
PY = sys.executable


#: The bridges' --start-timeout (s): 7 vessel processes may take a while to start on a
#: loaded machine (the default is 30 s); a test that needs another value passes it in extra.
START_TIMEOUT = 120
#: How long a test waits for a bridge with START_TIMEOUT to exit (s): the start timeout plus
#: the episode, so that a slow start ends in the bridge's own error, not in "still running".
EXIT_TIMEOUT = START_TIMEOUT + 60


def bridge_command(run: str, scenario: str, out: Path, listen: str | None = None,
                   connect: str | None = None, *extra: str) -> list[str]:
    cmd = [PY, "-m", "asvnav", "sim", "run", "--scenario", scenario, "--run", run,
           "--out", str(out), "--no-multicast-scouting", "--json", "--start-timeout",
           str(START_TIMEOUT)]
    if listen:
        cmd += ["--listen", listen]
    if connect:
        cmd += ["--connect", connect]
    return cmd + list(extra)


def wait_port(port: int, timeout: float = 20.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise AssertionError(f"nothing listens on port {port} after {timeout} s")


def wait_exit(fleet: VesselFleet, name: str, timeout: float) -> int:
    proc = fleet.procs[name]
    try:
        return proc.wait(timeout)
    except Exception:
        raise AssertionError(f"{name} still running after {timeout} s:\n"
                             f"{fleet.log_tail(name, 30)}") from None


def wait_in_log(out: Path, fleet: VesselFleet, what: str, predicate: Callable[[RunLog], bool],
                timeout: float = 60.0) -> RunLog:
    """Poll the bridge's MCAP log `out` until `predicate(log)` holds and return that log; fail
    (with the bridge's output) if the bridge exits first or after `timeout` s. The bridge is
    started with --flush-every 1, so that each step is on disk once it is done."""
    end = time.monotonic() + timeout
    while True:
        exited = fleet.procs["bridge"].poll() is not None
        log = None
        if out.exists() and out.stat().st_size:
            try:
                log = read_run(out)
            except RunLogError:  # the header and attachments are not all on disk yet
                pass
        if log is not None and predicate(log):
            return log
        if exited or time.monotonic() > end:
            why = "the bridge exited" if exited else f"{timeout} s passed"
            raise AssertionError(f"{why} before {what}:\n{fleet.log_tail('bridge', 30)}")
        time.sleep(0.05)


def fallback_steps(log: RunLog, vessel: int) -> list[int]:
    """Steps at which `vessel` got a fallback action, in order."""
    return sorted(e["step"] for e in log.events
                  if e["type"] == "fallback" and e["vessel"] == vessel)


def sources(log: RunLog, vessel: int) -> list[tuple[int, str]]:
    """(step, source of `vessel`'s action) for every logged step the vessel is in."""
    return [(s, a["source"][a["ids"].index(vessel)]) for s, a in sorted(log.actions.items())
            if vessel in a["ids"]]


def json_line(fleet: VesselFleet, name: str) -> dict:
    """The episode record the bridge printed (its --json line)."""
    text = (fleet.log_dir / f"{name}.log").read_text()
    lines = [ln for ln in text.splitlines() if ln.startswith("{")]
    assert lines, f"{name} printed no JSON record:\n{text[-2000:]}"
    return json.loads(lines[-1])


def expected_record(spec: str, policy: str, **params) -> dict:
    sc = load_scenario(spec)
    rec = rollout([sc], make_policy(policy, **params))[0]
    rec["index"] = int(spec.rsplit(":", 1)[1])
    return rec


def start_external_run(fleet: VesselFleet, tmp: Path, run: str, spec: str, policy: str,
                       vessel_extra: tuple[str, ...] = (), model: str | None = None,
                       bridge_extra: tuple[str, ...] = ()) -> tuple[Path, int]:
    port = free_tcp_port()
    out = tmp / f"{run}.mcap"
    fleet.start("bridge", bridge_command(run, spec, out, f"tcp/127.0.0.1:{port}", None,
                                         *bridge_extra))
    wait_port(port)
    n = load_scenario(spec).n_vessels
    for i in range(n):
        fleet.start(f"vessel{i}", vessel_command(i, run, policy, [f"tcp/127.0.0.1:{port}"],
                                                 model, vessel_extra))
    return out, port


def test_bridge_obs_encoder_writes_encode_obs_bytes():
    """The bridge's per-episode observation encoder: the bytes of protocol.encode_obs, for
    every vessel, large steps and times, non-finite values and strided input rows."""
    from asvnav.sim_bridge.zenoh_vessels import ObsEncoder

    rng = np.random.default_rng(5)
    obs = rng.normal(size=(7, 2 * P.OBS_DIM))[:, ::2]  # not contiguous
    obs[3, 4], obs[5, 0] = np.nan, -np.inf
    enc = ObsEncoder("run-x.1", 12, P.new_epoch())
    rows = enc.rows(obs)
    assert rows is not None and ObsEncoder.rows(obs[:, :5]) is None
    for vessel in range(7):
        for step, t in ((0, 0), (123, time.time_ns()), (2**40, -5)):
            assert enc.encode(vessel, step, rows[vessel], t) == P.encode_obs(
                "run-x.1", vessel, 12, step, obs[vessel], t, epoch=enc.epoch)
    with pytest.raises(P.ProtocolError):
        ObsEncoder("bad run id!", 0, 0)


def test_lockstep_external_apf_matches_in_process_rollout(tmp_path):
    """7 APF vessel processes in lockstep give exactly the in-process rollout's episode."""
    spec = "paper:obstacles:450"
    with VesselFleet(tmp_path / "logs") as fleet:
        out, _ = start_external_run(fleet, tmp_path, "det-apf", spec, "apf")
        assert wait_exit(fleet, "bridge", EXIT_TIMEOUT) == 0, fleet.log_tail("bridge", 30)
        got = json_line(fleet, "bridge")
    assert got == expected_record(spec, "apf")
    log = read_run(out)
    assert not log.truncated
    sources = {s for a in log.actions.values() for s in a["source"]}
    assert sources == {"vessel"}, "every action must come from a vessel process"
    rts = [r for a in log.actions.values() for r in a["round_trip_s"]]
    assert all(r is not None and r > 0 for r in rts)


@pytest.fixture(scope="module")
def iqn_model() -> Path:
    """The shipped IQN model (models/iqn.onnx, committed with the source)."""
    from asvnav.policies.learned import DEFAULT_MODELS

    assert DEFAULT_MODELS["iqn"].is_file(), DEFAULT_MODELS["iqn"]
    return DEFAULT_MODELS["iqn"]


def test_lockstep_external_iqn_matches_in_process_rollout(tmp_path, iqn_model):
    """IQN vessel processes (taus grid: deterministic) reproduce the in-process rollout."""
    spec = "paper:obstacles:2"
    with VesselFleet(tmp_path / "logs") as fleet:
        start_external_run(fleet, tmp_path, "det-iqn", spec, "iqn",
                           ("--taus", "grid"), str(iqn_model))
        assert wait_exit(fleet, "bridge", EXIT_TIMEOUT) == 0, fleet.log_tail("bridge", 30)
        got = json_line(fleet, "bridge")
    want = expected_record(spec, "iqn", model=str(iqn_model), taus="grid")
    assert got == want


def test_two_concurrent_runs_are_isolated(tmp_path):
    """Two runs with the same vessel ids share one Zenoh network and do not mix."""
    runs = {"iso-a": "paper:obstacles:2", "iso-b": "paper:obstacles:5"}
    port = free_tcp_port()
    hub = f"tcp/127.0.0.1:{port}"
    ends: list = []
    with VesselFleet(tmp_path / "logs") as fleet:
        # the rendezvous is a Python session in router mode (the documented deployment),
        # which is also our own listener for the end-of-episode messages; both bridges and
        # every vessel connect to it
        session = zenoh.open(build_config(mode="router", listen=[hub],
                                          multicast_scouting=False))
        wait_port(port)
        sub = session.declare_subscriber("asvnav/*/episode",
                                         lambda s: ends.append(P.decode_episode(
                                             s.payload.to_bytes())))
        for run, spec in runs.items():
            fleet.start(f"bridge-{run}", bridge_command(run, spec, tmp_path / f"{run[-1]}.mcap",
                                                        None, hub))
        for run, spec in runs.items():
            for i in range(load_scenario(spec).n_vessels):
                fleet.start(f"{run}-v{i}", vessel_command(i, run, "apf", [hub]))
        try:
            for run in runs:
                assert wait_exit(fleet, f"bridge-{run}", EXIT_TIMEOUT) == 0, \
                    fleet.log_tail(f"bridge-{run}")
            end = time.monotonic() + 10  # the end messages may still be on their way
            while len(ends) < len(runs) and time.monotonic() < end:
                time.sleep(0.02)
        finally:
            sub.undeclare()
            session.close()
        got = {run: json_line(fleet, f"bridge-{run}") for run in runs}
    # the episode number is the scenario index; each run has its own epoch
    assert sorted((e.run, e.episode) for e in ends) == [("iso-a", 2), ("iso-b", 5)]
    assert len({e.epoch for e in ends}) == 2 and None not in {e.epoch for e in ends}
    for e in ends:
        assert e.reason == "all_done"
        assert e.info["outcomes"] == [v["outcome"] for v in got[e.run]["vessels"]]
    for run, spec in runs.items():
        assert got[run] == expected_record(spec, "apf"), run
    for name in ("a", "b"):
        log = read_run(tmp_path / f"{name}.mcap")
        assert {s for a in log.actions.values() for s in a["source"]} == {"vessel"}
    assert got["iso-a"]["vessels"] != got["iso-b"]["vessels"]


def test_start_timeout_names_the_missing_vessels(tmp_path):
    spec = "paper:obstacles:2"  # 3 vessels; only 0 and 2 come
    with VesselFleet(tmp_path / "logs") as fleet:
        port = free_tcp_port()
        ep = f"tcp/127.0.0.1:{port}"
        fleet.start("bridge", bridge_command("tmo", spec, tmp_path / "t.mcap", ep, None,
                                             "--start-timeout", "2"))
        wait_port(port)
        for i in (0, 2):
            fleet.start(f"vessel{i}", vessel_command(i, "tmo", "apf", [ep]))
        rc = wait_exit(fleet, "bridge", 30)
        text = (fleet.log_dir / "bridge.log").read_text()
    assert rc == 2, text
    assert "vessel(s) 1 did not show up within 2 s" in text


def test_realtime_missed_steps_and_killed_vessel(tmp_path):
    """realtime mode: vessel 0 stalls (SIGSTOP) until it has missed 3 periods: HOLD +
    fallback events, then (SIGCONT) it decides again; vessel 1 is SIGKILLed: lost, HOLD from
    then on, the run goes on; a new vessel 1 process joins later and decides again. Every
    step of this waits for the logged event itself, not for a time."""
    spec = "paper:obstacles:1"  # vessel 1 needs ~300 steps: still under way when killed
    limit = 250  # steps of 0.1 s: room for a slow restart of vessel 1 on a loaded machine
    with VesselFleet(tmp_path / "logs") as fleet:
        out, port = start_external_run(
            fleet, tmp_path, "kill", spec, "apf",
            bridge_extra=("--mode", "realtime", "--period", "0.1", "--time-limit", str(limit),
                          "--flush-every", "1"))
        wait_in_log(out, fleet, "step 10", lambda log: log.last_step >= 10)
        fleet.kill("vessel0", signal.SIGSTOP)
        stalled = wait_in_log(out, fleet, "3 fallbacks of the stopped vessel 0",
                              lambda log: len(fallback_steps(log, 0)) >= 3)
        fleet.kill("vessel0", signal.SIGCONT)
        last_fb = fallback_steps(stalled, 0)[-1]
        wait_in_log(out, fleet, "vessel 0 deciding again",
                    lambda log: any(s > last_fb and src == "vessel"
                                    for s, src in sources(log, 0)))
        fleet.kill("vessel1", signal.SIGKILL)
        wait_in_log(out, fleet, "vessel 1 lost",
                    lambda log: any(e["type"] == "vessel_lost" for e in log.events))
        fleet.start("vessel1-again", vessel_command(1, "kill", "apf",
                                                    [f"tcp/127.0.0.1:{port}"]))
        rejoined = wait_in_log(out, fleet, "vessel 1 joined again",
                               lambda log: any(e["type"] == "vessel_joined"
                                               for e in log.events))
        j_seen = next(e["step"] for e in rejoined.events if e["type"] == "vessel_joined")
        wait_in_log(out, fleet, "vessel 1 deciding again",
                    lambda log: any(s > j_seen + 1 and src == "vessel"
                                    for s, src in sources(log, 1)))
        assert wait_exit(fleet, "bridge", EXIT_TIMEOUT) == 0, fleet.log_tail("bridge", 30)
    log = read_run(out)
    assert not log.truncated
    # A loaded shared machine can make any vessel miss a period now and then: the checks
    # below allow a few such misses (5% of the steps, at least 2) besides the provoked ones.
    fb0 = [e for e in log.events if e["type"] == "fallback" and e["vessel"] == 0]
    assert all(e["detail"] == "no action within the step period" for e in fb0)
    src0 = [src for _, src in sources(log, 0)]
    assert src0.count("fallback") == len(fb0)
    slack = max(2, len(src0) // 20)
    stall = max(len(r) for r in "".join("F" if x == "fallback" else "v"
                                        for x in src0).split("v"))
    assert stall >= 3, src0  # it stayed stopped until 3 fallbacks were logged
    assert src0.count("vessel") >= len(src0) - stall - slack
    lost = [e for e in log.events if e["type"] == "vessel_lost"]
    assert [e["vessel"] for e in lost] == [1], log.events
    k = lost[0]["step"]
    joined = [e for e in log.events if e["type"] == "vessel_joined"]
    assert [e["vessel"] for e in joined] == [1], log.events
    j = joined[0]["step"]
    assert 10 <= k < j < limit
    v1 = [(s, a["source"][a["ids"].index(1)], a["action"][a["ids"].index(1)])
          for s, a in sorted(log.actions.items()) if 1 in a["ids"]]
    before = [src for s, src, _ in v1 if s < k - 1]
    # lost during step k; joined during step j, whose action may already be the new one's
    gone = [(src, act) for s, src, act in v1 if k < s < j]
    back = [src for s, src, _ in v1 if s > j + 1]
    assert before and before.count("fallback") <= max(2, len(before) // 20)
    assert gone and set(gone) == {("fallback", 4)}
    assert back and back.count("vessel") >= len(back) - max(2, len(back) // 20)
    # the other vessels kept deciding
    others = [a["source"][j] for s, a in log.actions.items() if s > k
              for j, i in enumerate(a["ids"]) if i != 1]
    assert others.count("fallback") <= max(2, len(others) // 20), \
        [e for e in log.events if e["type"] == "fallback"]
    assert others and max(log.actions) > j + 1  # the run went on past the loss
    assert log.episode is not None and max(log.states) <= limit


def test_stuck_vessel_gets_fallback_then_recovers(tmp_path):
    """lockstep: a vessel that stops answering (SIGSTOP) gets HOLD at each deadline, with a
    fallback event, and decides again once it resumes (SIGCONT, sent once 3 fallbacks are
    logged); its token never went away."""
    spec = "paper:obstacles:1"
    with VesselFleet(tmp_path / "logs") as fleet:
        out, _ = start_external_run(fleet, tmp_path, "stuck", spec, "apf",
                                    bridge_extra=("--action-timeout", "0.5",
                                                  "--time-limit", "120", "--flush-every", "1"))
        # the log exists a moment before the first step (the simulator loads its kernels):
        # wait for steps, or the stall could fall before the episode
        wait_in_log(out, fleet, "step 3", lambda log: log.last_step >= 3)
        fleet.kill("vessel2", signal.SIGSTOP)
        wait_in_log(out, fleet, "3 fallbacks of the stopped vessel 2",
                    lambda log: len(fallback_steps(log, 2)) >= 3)
        fleet.kill("vessel2", signal.SIGCONT)
        assert wait_exit(fleet, "bridge", EXIT_TIMEOUT) == 0, fleet.log_tail("bridge", 30)
    log = read_run(out)
    fb = [e for e in log.events if e["type"] == "fallback"]
    assert fb and {e["vessel"] for e in fb} == {2}
    assert all("deadline" in e["detail"] for e in fb)
    assert not [e for e in log.events if e["type"] == "vessel_lost"]
    src2 = [src for _, src in sources(log, 2)]
    first, last = src2.index("fallback"), len(src2) - 1 - src2[::-1].index("fallback")
    assert last - first + 1 >= 3
    assert set(src2[last + 1:]) == {"vessel"} and len(src2[last + 1:]) > 10
    assert set(src2[first:last + 1]) == {"fallback"}
    fallback_steps_ = {e["step"] for e in fb}
    for s_, a in log.actions.items():
        if 2 in a["ids"]:
            k = a["ids"].index(2)
            assert (a["source"][k] == "fallback") == (s_ in fallback_steps_)
            if s_ in fallback_steps_:
                assert a["action"][k] == 4 and a["round_trip_s"][k] is None


def _processes_with(text: str) -> list[int]:
    pids = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                cmd = Path(f"/proc/{d}/cmdline").read_bytes().replace(b"\0", b" ").decode()
            except OSError:
                continue
            if text in cmd and "pytest" not in cmd:
                pids.append(int(d))
    return pids


def test_demo_runs_and_leaves_no_process(tmp_path):
    import subprocess

    png = tmp_path / "demo.png"
    proc = subprocess.Popen([PY, "-m", "asvnav", "demo", "--out", str(png)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0, out
    assert png.is_file() and png.with_suffix(".mcap").is_file()
    assert "7 vessels" in out and "decision latency" in out and "round trip" in out
    assert not _processes_with(f"--run demo-{proc.pid} ")
    log = read_run(png.with_suffix(".mcap"))
    assert not log.truncated and log.episode is not None
    assert {s for a in log.actions.values() for s in a["source"]} == {"vessel"}


def test_demo_ctrl_c_stops_every_process(tmp_path):
    """Ctrl-C (SIGINT) soon after the vessels start: exit 130, every process gone. The
    interrupt often lands while the bridge imports its modules; a KeyboardInterrupt inside a
    dataclass's exec() once made `python -m` die of SIGINT instead (asvnav.cli.settle_interrupt)."""
    import subprocess

    # realtime: the episode lasts minutes, so the interrupt surely lands mid-run
    proc = subprocess.Popen([PY, "-m", "asvnav", "demo", "--out", str(tmp_path / "d.png"),
                             "--start-timeout", "60", "--mode", "realtime"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    tag = f"--run demo-{proc.pid} "
    end = time.monotonic() + 30
    while time.monotonic() < end and len(_processes_with(tag)) < 7:
        time.sleep(0.05)
    assert len(_processes_with(tag)) == 7
    proc.send_signal(signal.SIGINT)
    out, _ = proc.communicate(timeout=30)
    # the documented exit of an interrupted command (asvnav.cli: 130, "interrupted"), not a
    # crash's traceback
    assert proc.returncode == 130 and "interrupted" in out, out
    assert "Traceback" not in out, out
    end = time.monotonic() + 10  # children in their own groups may take a moment to go
    while _processes_with(tag) and time.monotonic() < end:
        time.sleep(0.05)
    assert not _processes_with(tag), out


def perturbed_copy(model: Path, out: Path) -> str:
    """A copy of an asvnav ONNX model with one weight changed: a new valid model id."""
    import onnx
    from onnx import numpy_helper

    from asvnav.policies.learned import META, model_content_hash

    m = onnx.load(str(model))
    init = max(m.graph.initializer, key=lambda t: int(np.prod(t.dims)))
    w = numpy_helper.to_array(init).copy()
    w.flat[0] += 0.01
    init.CopyFrom(numpy_helper.from_array(w, init.name))
    new_id = model_content_hash(m.SerializeToString())
    for p in m.metadata_props:
        if p.key == META["model_id"]:
            p.value = new_id
    out.write_bytes(m.SerializeToString())
    return new_id


def test_model_swap_mid_run_is_logged(tmp_path, iqn_model):
    """The model file is replaced (atomic rename) while the run goes on: the vessels swap it
    in, their actions carry the new id and the bridge logs one model_swapped per vessel."""
    spec = "paper:obstacles:1"
    live = tmp_path / "live.onnx"
    live.write_bytes(Path(iqn_model).read_bytes())
    new_id = perturbed_copy(live, tmp_path / "next.onnx")
    from asvnav.policies.learned import OnnxModel

    old_id = OnnxModel.load(live).model_id
    assert new_id != old_id
    with VesselFleet(tmp_path / "logs") as fleet:
        out, _ = start_external_run(
            fleet, tmp_path, "swap", spec, "iqn", ("--taus", "grid", "--watch-interval", "0.1"),
            str(live), bridge_extra=("--mode", "realtime", "--period", "0.1",
                                     "--time-limit", "200", "--flush-every", "1"))
        # the old model decides a few steps first, then the file is replaced; the run goes
        # on until every vessel's swap is logged. The vessels arrive at steps 50 to 65:
        # with 0.1 s steps, each has about 4.5 s to see the file, load and probe the model,
        # and decide with it
        wait_in_log(out, fleet, "step 5", lambda log: log.last_step >= 5)
        os.replace(tmp_path / "next.onnx", live)
        wait_in_log(out, fleet, "a model_swapped event of each vessel",
                    lambda log: sorted(e["vessel"] for e in log.events
                                       if e["type"] == "model_swapped") == [0, 1, 2])
        assert wait_exit(fleet, "bridge", EXIT_TIMEOUT) == 0, fleet.log_tail("bridge", 30)
    log = read_run(out)
    swaps = [e for e in log.events if e["type"] == "model_swapped"]
    assert sorted(e["vessel"] for e in swaps) == [0, 1, 2], log.events
    assert all(e["detail"] == f"{old_id} -> {new_id}" for e in swaps)
    for i in range(3):
        ids = [a["model_id"][a["ids"].index(i)] for s, a in sorted(log.actions.items())
               if i in a["ids"] and a["source"][a["ids"].index(i)] == "vessel"]
        k = ids.index(new_id)
        assert k > 0 and set(ids[:k]) == {old_id} and set(ids[k:]) == {new_id}
        # the model timeline of replay --summary / --json: old model, then new from a step
        (first, second) = model_timeline(log)[i]
        assert first == {"from_step": 0, "model_id": old_id}
        assert second["model_id"] == new_id and second["from_step"] > 0
    assert f"{new_id} from step " in summary_text(log)
    assert log.metadata["vessel.0"]["model_id"] == old_id
