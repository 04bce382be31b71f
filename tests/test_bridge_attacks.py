"""Issue 19, section 2, bridge side: forged, misaddressed, late and duplicate actions, step
poisoning, a restarted bridge, a second bridge with the same run id, and floods of bad
messages, over real Zenoh on loopback with `asvnav sim run` and `asvnav vessel` processes.

Each attack is refused or survived: the episode equals the in-process one (nothing forged
was applied), every refused action is counted in the MCAP log as an ``actions_refused``
event, and the bridge's warnings stay few.
"""

from __future__ import annotations

import functools
import math
import queue
import re
import threading
import time
from collections import Counter
from collections.abc import Callable
from datetime import datetime
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import zenoh

from asvnav import protocol as P
from asvnav.policies.base import make_policy
from asvnav.sim.files import load_scenario
from asvnav.sim_bridge.processes import VesselFleet, free_tcp_port, vessel_command
from asvnav.sim_bridge.replay import read_run
from asvnav.sim_bridge.run import BridgeOptions, run_bridge
from asvnav.sim_bridge.zenoh_vessels import REFUSAL_REASONS, check_action
from asvnav.zenoh_session import build_config
from tests import test_bridge_zenoh as _bz
from tests.test_bridge_zenoh import (
    EXIT_TIMEOUT,
    bridge_command,
    expected_record,
    json_line,
    start_external_run,
    wait_exit,
    wait_in_log,
    wait_port,
)

iqn_model = _bz.iqn_model  # the fixture: the shipped IQN model

BLOCK = zenoh.CongestionControl.BLOCK


def refused(log) -> Counter:
    """{(vessel, reason): count} summed over the log's actions_refused events."""
    out: Counter = Counter()
    for e in log.events:
        if e["type"] == "actions_refused":
            reason, count = e["detail"].split(": ")
            assert reason in REFUSAL_REASONS
            out[(e["vessel"], reason)] += int(count)
    return out


def logged_model_ids(log) -> set[str]:
    return {m for a in log.actions.values() for m in a["model_id"]}


#: The step of the forged observations (step poisoning): the largest a message can carry.
POISON_STEP = 2**64 - 1


def forged(msg: P.ObsMessage, **change) -> bytes:
    """An action answering `msg`, with some fields changed (model id "forger")."""
    fields = dict(vessel=msg.vessel, episode=msg.episode, step=msg.step, epoch=msg.epoch,
                  action=0, model_id="forger")
    fields.update(change)
    return P.encode_action(msg.run, fields["vessel"], fields["episode"], fields["step"],
                           fields["action"], fields["model_id"], t_obs_sent_ns=msg.t_sent_ns,
                           t_obs_recv_ns=msg.t_sent_ns, decision_latency_s=0.0,
                           epoch=fields["epoch"])


class Forger:
    """An attacker's Zenoh session on the bridge's endpoint: it sees every observation and
    action of the run and publishes forged actions from its own thread."""

    def __init__(self, endpoint: str, run: str) -> None:
        self.run = run
        self.session = zenoh.open(build_config(mode="peer", connect=[endpoint],
                                               multicast_scouting=False))
        self.obs: queue.Queue = queue.Queue()
        self.actions: queue.Queue = queue.Queue()
        self._subs = [
            self.session.declare_subscriber(P.any_vessel_key(run, "obs"), self._on_obs),
            self.session.declare_subscriber(P.any_vessel_key(run, "action"), self._on_action),
        ]

    def _on_obs(self, sample: zenoh.Sample) -> None:
        self.obs.put(P.decode_obs(sample.payload.to_bytes(), strict=False))

    def _on_action(self, sample: zenoh.Sample) -> None:
        try:
            msg = P.decode_action(sample.payload.to_bytes())
        except P.ProtocolError:
            return  # our own junk
        if msg.model_id != "forger":
            self.actions.put(msg)

    def put(self, vessel: int, payload: bytes) -> None:
        self.session.put(P.action_key(self.run, vessel), payload, congestion_control=BLOCK)

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self.session.close()


def _wait_steps(out: Path, n: int, fleet: VesselFleet, timeout: float = 30.0) -> None:
    """Wait until the bridge's log `out` holds step `n` (wait_in_log: the bridge's exit or
    a reader crash fails at once, with the bridge's output). Without --flush-every 1 the
    steps reach the disk a commit at a time, every 10 steps."""
    wait_in_log(out, fleet, f"step {n}", lambda log: log.last_step >= n, timeout)


class GateVessel:
    """Vessel `vessel` of the run, played in this process by `policy` (the same code the
    vessel process runs): it answers each observation only once `ready(step)` holds, so the
    lockstep bridge cannot move past a step before the attacker has finished it.

    `hold`: the longest wait for the attacker (s), below the bridge's action timeout, so
    that a lagging attacker shows as a stalled step and never as a fallback."""

    def __init__(self, endpoint: str, run: str, vessel: int, policy: str,
                 ready: Callable[[int], bool], cond: threading.Condition,
                 hold: float) -> None:
        self.run, self.vessel, self.ready, self.cond, self.hold = run, vessel, ready, cond, hold
        self.policy = make_policy(policy)
        self.model_id = policy
        self.inbox: queue.Queue = queue.Queue()
        self.stalled: list[int] = []  # steps answered without the attacker being done
        self.failed: list[BaseException] = []  # what stopped the serving thread
        self.session = zenoh.open(build_config(mode="peer", connect=[endpoint],
                                               multicast_scouting=False))
        self._sub = self.session.declare_subscriber(
            P.obs_key(run, vessel), lambda s: self.inbox.put(s.payload.to_bytes()))
        self._token = self.session.liveliness().declare_token(P.alive_key(run, vessel))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        try:
            self._serve_until_stopped()
        except BaseException as exc:  # fail the test with it, not with a hung bridge
            self.failed.append(exc)

    def _serve_until_stopped(self) -> None:
        while not self._stop.is_set():
            try:
                raw = self.inbox.get(timeout=0.1)
            except queue.Empty:
                continue
            msg = P.decode_obs(raw)
            t_recv = time.time_ns()
            step = msg.step
            with self.cond:  # an event, not a sleep: the attacker notifies as it goes
                if not self.cond.wait_for(functools.partial(self.ready, step),
                                          timeout=self.hold):
                    self.stalled.append(step)  # answered anyway, before the deadline
            action = int(np.asarray(self.policy.act(msg.obs[None, :]))[0])
            self.session.put(P.action_key(self.run, self.vessel), P.encode_action(
                self.run, self.vessel, msg.episode, msg.step, action, self.model_id,
                t_obs_sent_ns=msg.t_sent_ns, t_obs_recv_ns=t_recv,
                decision_latency_s=(time.time_ns() - t_recv) / 1e9, epoch=msg.epoch),
                congestion_control=BLOCK)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self._sub.undeclare()
        self._token.undeclare()
        self.session.close()


def test_forged_actions_are_never_applied_in_lockstep(tmp_path):
    """Wrong epoch, wrong step, wrong episode, a vessel-0 payload on vessel 1's key, junk
    with a terminal escape in the model id, copies sent after the real action, and forged
    observations with step 2**64-1: nothing forged is applied, no step falls back, and each
    refused action is counted once in the log.

    The attacker is a Python thread, and on a loaded machine it falls behind a fast APF
    bridge; so the longest-lived other vessel is played in this process and answers each
    step only once the attacker has sent everything it sends before that step."""
    spec, run, forge_until = "paper:obstacles:1", "forge-ls", 150  # the episode has 303 steps
    action_timeout, hold = 20.0, 10.0  # the gate's hold: a stall, never a fallback
    want = expected_record(spec, "apf")
    steps = [v["steps"] for v in want["vessels"]]
    gate = max(range(1, len(steps)), key=lambda i: steps[i])
    last = min(forge_until, steps[0]) - 1  # the last step forged
    assert steps[gate] > last + 1  # the gate outlives the forging
    sent: Counter = Counter()
    cond = threading.Condition()
    done = [-1]  # the attacker has sent all it sends up to this step

    def ready(step: int) -> bool:
        return done[0] >= min(step, last + 1)

    with VesselFleet(tmp_path / "logs") as fleet:
        port = free_tcp_port()
        out = tmp_path / f"{run}.mcap"
        ep = f"tcp/127.0.0.1:{port}"
        fleet.start("bridge", bridge_command(run, spec, out, ep, None, "--action-timeout",
                                             str(action_timeout)))
        wait_port(port)
        forger = Forger(ep, run)
        stop = threading.Event()
        real: dict[tuple[int, int, int], P.ActionMessage] = {}

        def real_action(step: int, epoch: int) -> P.ActionMessage:
            """Vessel 0's own answer to (step, epoch), as seen on the wire; taken out, so
            that a second answer with the same key is waited for (as long as the bridge
            waits for it)."""
            end = time.monotonic() + action_timeout
            while (0, step, epoch) not in real and time.monotonic() < end:
                try:
                    a = forger.actions.get(timeout=0.5)
                except queue.Empty:
                    continue
                real[(a.vessel, a.step, a.epoch)] = a
            return real.pop((0, step, epoch))

        def attack() -> None:
            junk = bytearray(forged(P.ObsMessage(run, 0, 0, 0, 0, None)))  # type: ignore[arg-type]
            junk[96:100] = b"\x1b[2J"
            copy_of: P.ObsMessage | None = None  # the step whose copy is still to send
            while not stop.is_set():
                try:
                    msg = forger.obs.get(timeout=0.1)
                except queue.Empty:
                    continue
                if msg.step == POISON_STEP:
                    continue  # our own forged observation: a session sees its own puts
                if copy_of is not None and msg.step > copy_of.step:
                    # a copy of the real answer, once the bridge has moved on: a duplicate
                    # or a late action (a copy sent when the real one is seen races it on
                    # another path, and may win: telling them apart needs authentication,
                    # section 1 of issue 19)
                    answer = real_action(copy_of.step, copy_of.epoch)
                    forger.put(0, forged(copy_of, action=(answer.action + 1) % 9))
                    sent[(0, "duplicate")] += 1
                    copy_of = None
                if msg.vessel == 0 and msg.step < forge_until:
                    if msg.step in (5, 20):  # vessel 0 decides 62 steps
                        # step poisoning: a forged observation with step 2**64-1, with the
                        # real epoch (the vessel refuses it as an implausible jump) and
                        # with an invented one (the vessel answers it, the bridge refuses)
                        for epoch in (msg.epoch, msg.epoch ^ 2):
                            forger.session.put(P.obs_key(run, 0), P.encode_obs(
                                run, 0, msg.episode, POISON_STEP, msg.obs, epoch=epoch),
                                congestion_control=BLOCK)
                        real_action(POISON_STEP, msg.epoch ^ 2)  # vessel 0 answered it
                        sent[(0, "wrong_epoch")] += 1
                    for reason, vessel, payload in (
                        ("wrong_epoch", 0, forged(msg, epoch=msg.epoch ^ 1)),
                        ("wrong_epoch", 0, forged(msg, epoch=0)),
                        ("wrong_step", 0, forged(msg, step=msg.step + 10_000)),
                        ("wrong_episode", 0, forged(msg, episode=msg.episode + 1)),
                        ("key_mismatch", 1, forged(msg)),
                        ("malformed", 0, bytes(junk)),
                    ):
                        forger.put(vessel, payload)
                        sent[(vessel, reason)] += 1
                    copy_of = msg
                if msg.vessel == 0 or msg.step > last:
                    with cond:
                        done[0] = max(done[0], msg.step)
                        cond.notify_all()

        failed: list[BaseException] = []

        def attack_or_release() -> None:
            try:
                attack()
            except BaseException as exc:  # fail the test, and do not hold the gate shut
                failed.append(exc)
                with cond:
                    done[0] = 2**64
                    cond.notify_all()

        t = threading.Thread(target=attack_or_release, daemon=True)
        gate_vessel: GateVessel | None = None
        try:  # everything started is stopped: an open session keeps the interpreter alive
            t.start()
            gate_vessel = GateVessel(ep, run, gate, "apf", ready, cond, hold)
            for i in range(len(steps)):
                if i != gate:
                    fleet.start(f"vessel{i}", vessel_command(i, run, "apf", [ep]))
            assert wait_exit(fleet, "bridge", 300) == 0, fleet.log_tail("bridge", 30)
            replies = list(forger.session.get(P.status_key(run, 0), timeout=5.0))
            status0 = P.decode_json(replies[0].ok.payload.to_bytes())
        finally:
            stop.set()
            if t.ident is not None:  # started
                t.join(5)
            if gate_vessel is not None:
                gate_vessel.close()
            forger.close()
        got = json_line(fleet, "bridge")
        bridge_log = (fleet.log_dir / "bridge.log").read_text()
    assert not failed, f"the attacker failed: {failed[0]!r}"
    assert not gate_vessel.failed, f"the gate vessel failed: {gate_vessel.failed[0]!r}"
    assert not gate_vessel.stalled, gate_vessel.stalled
    assert done[0] <= max(steps), done  # the gate followed the steps, and never jumped
    # both poisonings reached vessel 0: the real-epoch ones were refused there; each
    # invented epoch was followed, and the real one taken back
    assert status0["implausible"] == 2 and status0["epochs"] == 5, status0
    assert got == want, "a forged action was applied"
    log = read_run(out)
    assert logged_model_ids(log) == {"apf"}
    counts = refused(log)
    assert sent[(0, "wrong_epoch")] == 2 * (last + 1) + 2
    assert sent[(0, "duplicate")] == last + 1
    assert not [e for e in log.events if e["type"] == "fallback"], "the poisoning cost steps"
    for key, n in sent.items():
        if key[1] == "duplicate":
            assert counts[key] + counts[(0, "late")] == n, counts
        else:
            assert counts[key] == n, (key, counts)
    assert sum(counts.values()) == sum(sent.values())
    # a warning at most once a second per reason, not one per message
    assert _warned_once_a_second(bridge_log, run).keys() <= {r for _, r in sent}
    assert "\x1b" not in bridge_log


def test_forged_copies_after_the_real_action_do_not_steer_in_realtime(tmp_path):
    """The realtime attack of issue 19: a forged action 40 ms after each observation, with
    the real model id, used to drive vessel 0. Now the first action that fits wins."""
    spec, run = "paper:obstacles:2", "forge-rt"
    real: dict[int, int] = {}
    sent = Counter()
    copied: list[int] = []  # the step of each copy sent
    with VesselFleet(tmp_path / "logs") as fleet:
        port = free_tcp_port()
        out = tmp_path / f"{run}.mcap"
        ep = f"tcp/127.0.0.1:{port}"
        # vessel 0 arrives at step 74 (7.4 s): room for a loaded machine's missed periods
        fleet.start("bridge", bridge_command(run, spec, out, ep, None, "--mode", "realtime",
                                             "--period", "0.1", "--time-limit", "100"))
        wait_port(port)
        forger = Forger(ep, run)
        stop = threading.Event()

        def attack() -> None:
            # 40 ms after each observation of vessel 0, and after its real answer (a
            # forgery that comes first cannot be told apart without authentication: that
            # is the access control's job, section 1 of issue 19)
            pending: list[tuple[float, P.ObsMessage]] = []
            while not stop.is_set():
                try:
                    msg = forger.obs.get(timeout=0.005)
                    if msg.vessel == 0:
                        pending.append((time.monotonic() + 0.04, msg))
                except queue.Empty:
                    pass
                while True:
                    try:
                        a = forger.actions.get_nowait()
                    except queue.Empty:
                        break
                    # the forgeries (decision latency exactly 0) are not the vessel's
                    if a.vessel == 0 and a.decision_latency_s > 0:
                        real.setdefault(a.step, a.action)
                now = time.monotonic()
                for due, msg in list(pending):
                    if due > now:
                        continue
                    if msg.step in real:
                        # the real model id, epoch and step: only "first wins" stops it
                        forger.put(0, forged(msg, model_id="apf",
                                             action=(real[msg.step] + 4) % 9))
                        sent["copy"] += 1
                        copied.append(msg.step)
                    elif now - due < 0.5:
                        continue
                    pending.remove((due, msg))

        t = threading.Thread(target=attack, daemon=True)
        try:  # everything started is stopped: an open session keeps the interpreter alive
            t.start()
            for i in range(load_scenario(spec).n_vessels):
                fleet.start(f"vessel{i}", vessel_command(i, run, "apf", [ep]))
            assert wait_exit(fleet, "bridge", EXIT_TIMEOUT) == 0, fleet.log_tail("bridge", 30)
        finally:
            stop.set()
            if t.ident is not None:  # started
                t.join(5)
            forger.close()
    log = read_run(out)
    applied = {s: a["action"][a["ids"].index(0)] for s, a in log.actions.items()
               if 0 in a["ids"] and a["source"][a["ids"].index(0)] == "vessel"}
    assert len(applied) >= 30 and sent["copy"] >= 30  # the attack did happen
    assert {s: real.get(s) for s in applied} == applied, "a forged action was applied"
    counts = refused(log)
    # every copy was refused: as a duplicate if it came within its step, else as late. A
    # copy sent in the last 0.5 s (the attacker's window) may come after the bridge has
    # stopped listening; vessel 0's own answers that missed their period are late too.
    final = max(log.actions)
    missed = sum(1 for s, a in log.actions.items()
                 if 0 in a["ids"] and a["source"][a["ids"].index(0)] != "vessel")
    got = counts[(0, "duplicate")] + counts[(0, "late")]
    assert sum(1 for s in copied if s < final - 5) <= got <= len(copied) + missed, \
        (got, len(copied), missed, final)
    # and "first wins" was what refused them: most came within their step
    assert counts[(0, "duplicate")] >= len(copied) // 2, counts


def test_restarted_bridge_and_back_to_back_episodes_need_no_reset(tmp_path):
    """Three bridges one after another with the same run id and the same vessel processes
    (the same scenario twice, then one with a smaller index): no fallback anywhere, every
    episode equals the in-process one. It used to be 2 s of fallback per step."""
    run = "restart"
    hub_port = free_tcp_port()
    hub = f"tcp/127.0.0.1:{hub_port}"
    specs = ["paper:obstacles:2", "paper:obstacles:2", "paper:obstacles:1"]
    session = zenoh.open(build_config(mode="router", listen=[hub], multicast_scouting=False))
    try:
        wait_port(hub_port)
        with VesselFleet(tmp_path / "logs") as fleet:
            for i in range(3):
                fleet.start(f"vessel{i}", vessel_command(i, run, "apf", [hub]))
            for k, spec in enumerate(specs):
                name = f"bridge{k}"
                fleet.start(name, bridge_command(run, spec, tmp_path / f"{k}.mcap", None, hub,
                                                 "--action-timeout", "2"))
                assert wait_exit(fleet, name, EXIT_TIMEOUT) == 0, fleet.log_tail(name, 30)
                got = json_line(fleet, name)
                assert got == expected_record(spec, "apf"), spec
                log = read_run(tmp_path / f"{k}.mcap")
                assert not [e for e in log.events if e["type"] == "fallback"], log.events
                assert {s for a in log.actions.values() for s in a["source"]} == {"vessel"}
            end = time.monotonic() + 20
            while True:  # the last end-of-episode message may still be on its way
                statuses = {}
                for reply in session.get(P.any_vessel_key(run, "status"), timeout=5.0):
                    if reply.ok is not None:
                        body = P.decode_json(reply.ok.payload.to_bytes())
                        statuses[body["vessel"]] = body
                if (len(statuses) == 3 and all(s["episodes_ended"] == 3
                                               for s in statuses.values())
                        or time.monotonic() > end):
                    break
                time.sleep(0.1)
    finally:
        session.close()
    assert sorted(statuses) == [0, 1, 2]
    for status in statuses.values():
        assert status["epochs"] == 3 and status["stale"] == 0
        assert status["episodes_ended"] == 3
    assert read_run(tmp_path / "0.mcap").episode is not None  # the first log is intact


def test_a_second_bridge_with_the_same_run_id_refuses_to_start(tmp_path):
    spec, run = "paper:obstacles:2", "twice"
    with VesselFleet(tmp_path / "logs") as fleet:
        port = free_tcp_port()
        ep = f"tcp/127.0.0.1:{port}"
        first = tmp_path / "first.mcap"
        fleet.start("bridge", bridge_command(run, spec, first, ep, None,
                                             "--start-timeout", "90"))
        wait_port(port)
        # wait until the first bridge holds the run (its token is visible)
        watcher = zenoh.open(build_config(mode="peer", connect=[ep], multicast_scouting=False))
        try:
            end = time.monotonic() + 30
            while time.monotonic() < end:
                if any(r.ok is not None for r in
                       watcher.liveliness().get(P.bridge_key(run), timeout=1.0)):
                    break
            else:
                raise AssertionError("the first bridge never held the run")
        finally:
            watcher.close()
        second = tmp_path / "second.mcap"
        fleet.start("second", bridge_command(run, spec, second, None, ep))
        assert wait_exit(fleet, "second", 30) == 2
        text = (fleet.log_dir / "second.log").read_text().strip()
        last = text.splitlines()[-1]
        assert last.startswith("asvnav: error: run twice is already running"), text
        assert "Traceback" not in text
        assert not second.exists()
        # the first bridge was not disturbed: its vessels come, it runs and logs the episode
        for i in range(load_scenario(spec).n_vessels):
            fleet.start(f"vessel{i}", vessel_command(i, run, "apf", [ep]))
        assert wait_exit(fleet, "bridge", EXIT_TIMEOUT) == 0, fleet.log_tail("bridge", 30)
        assert json_line(fleet, "bridge") == expected_record(spec, "apf")
    log = read_run(first)
    assert not log.truncated and log.episode is not None


def _warned_once_a_second(bridge_log: str, run: str) -> dict[str, int]:
    """The bridge's "refused an action" warnings, per reason: checks that each reason has
    at most one line a second, however long a loaded machine took (no more lines than
    whole seconds between its first and last, plus one), and that every such line was
    read; returns the number of lines per reason. The limiter spaces lines on the
    monotonic clock, the log stamps them with the wall clock a moment later: 0.25 s of
    slack for that moment, far below what a missing limit would give (thousands)."""
    stamps: dict[str, list[datetime]] = {}
    for when, reason in re.findall(
            rf"^(\S+ \S+) WARNING \S+: run {re.escape(run)}: refused an action on .*: "
            r"(\w+)(?: \(\d+ similar suppressed\))?$", bridge_log, re.M):
        stamps.setdefault(reason, []).append(datetime.strptime(when, "%Y-%m-%d %H:%M:%S,%f"))
    assert stamps, bridge_log[-2000:]
    for reason, times in stamps.items():
        span = (times[-1] - times[0]).total_seconds()
        assert len(times) <= math.floor(span + 0.25) + 1, (reason, len(times), span)
    assert bridge_log.count("refused an action") == sum(map(len, stamps.values()))
    return {reason: len(times) for reason, times in stamps.items()}


def test_a_flood_of_bad_actions_is_counted_and_logged_once_a_second(tmp_path):
    """20,000 bad messages used to give 13,744 warning lines. Now every one is counted in
    the log, and the warnings are rate-limited."""
    spec, run, n = "paper:obstacles:1", "flood", 5000
    with VesselFleet(tmp_path / "logs") as fleet:
        out, port = start_external_run(fleet, tmp_path, run, spec, "apf", bridge_extra=(
            "--mode", "realtime", "--period", "0.05", "--time-limit", "100"))
        _wait_steps(out, 3, fleet)
        forger = Forger(f"tcp/127.0.0.1:{port}", run)
        try:  # open until the bridge is done: closing a session drops what is still queued
            for k in range(n):
                forger.put(0, b"junk %d" % k)
                forger.put(77, b"\x1b[31m" * 30)  # not a vessel of the scenario
            assert wait_exit(fleet, "bridge", EXIT_TIMEOUT) == 0, fleet.log_tail("bridge", 30)
        finally:
            forger.close()
        bridge_log = (fleet.log_dir / "bridge.log").read_text()
    log = read_run(out)
    counts = refused(log)
    assert counts[(0, "malformed")] == n and counts[(None, "malformed")] == n, counts
    # at most one line a second per reason (one here: both kinds of junk are malformed)
    assert list(_warned_once_a_second(bridge_log, run)) == ["malformed"]
    assert "\x1b" not in bridge_log
    # the run went on through the flood: the vessel's own actions kept arriving (a flood
    # that starved it would make nearly every step a fallback; a loaded machine makes a
    # vessel miss a 50 ms period now and then: 20 of 200 steps were seen)
    assert log.episode is not None
    fallbacks = [e for e in log.events if e["type"] == "fallback"]
    vessel_steps = sum(len(a["ids"]) for a in log.actions.values())
    assert len(fallbacks) <= 0.5 * vessel_steps, fallbacks


def test_random_quantiles_over_zenoh_equal_the_in_process_source(tmp_path, iqn_model):
    """The episode number the bridge sends is the scenario index, the key of the vessels'
    quantile draws, as in the in-process source: IQN with random taus gives the same
    episode both ways (and the key matters: index 0 would give another)."""
    spec = "paper:obstacles:2"
    sc = load_scenario(spec)
    params = {"model": str(iqn_model)}
    in_process = {idx: run_bridge(sc, BridgeOptions(run="x", out=None, policy="iqn",
                                                    policy_params=params, index=idx)).record
                  for idx in (0, 2)}
    assert in_process[0]["vessels"] != in_process[2]["vessels"]
    with VesselFleet(tmp_path / "logs") as fleet:
        start_external_run(fleet, tmp_path, "keys-iqn", spec, "iqn", ("--taus", "random"),
                           str(iqn_model))
        assert wait_exit(fleet, "bridge", EXIT_TIMEOUT) == 0, fleet.log_tail("bridge", 30)
        got = json_line(fleet, "bridge")
    assert got["vessels"] == in_process[2]["vessels"]


# ------------------------------------------------------------------------- fuzzing

from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

_OBS = P.ObsMessage("fz", 1, 2, 3, 0, None, True, 99)  # type: ignore[arg-type]
_GOOD = forged(_OBS)


@st.composite
def _action_samples(draw) -> tuple[str, bytes]:
    key = draw(st.one_of(st.sampled_from([P.action_key("fz", 1), P.action_key("fz", 0),
                                          P.obs_key("fz", 1), P.action_key("other", 1),
                                          "asvnav/fz/vessel/1/action/x", "", "asvnav/fz"]),
                         st.text(max_size=40)))
    payload = draw(st.one_of(
        st.just(_GOOD), st.binary(max_size=400),
        st.lists(st.tuples(st.integers(0, P.ACTION_SIZE - 1), st.integers(0, 255)),
                 min_size=1, max_size=6).map(
            lambda ch: bytes(b if i not in dict(ch) else dict(ch)[i]
                             for i, b in enumerate(_GOOD)))))
    return key, payload


@settings(max_examples=400, deadline=None)
@given(_action_samples(), st.integers(-1, 5))
def test_fuzz_check_action_never_raises_and_accepts_only_what_fits(sample, step):
    key, payload = sample
    msg, vessel, reason = check_action(key, payload, "fz", 2, 99, step)
    assert reason == "" or reason in REFUSAL_REASONS
    if not reason:
        assert msg is not None and (msg.run, msg.vessel, msg.episode, msg.epoch, msg.step) == (
            "fz", vessel, 2, 99, step)
        assert key == P.action_key("fz", msg.vessel)


def test_check_action_reasons():
    key = P.action_key("fz", 1)
    assert check_action(key, _GOOD, "fz", 2, 99, 3)[2] == ""
    assert check_action(P.action_key("fz", 0), _GOOD, "fz", 2, 99, 3)[2] == "key_mismatch"
    assert check_action(key, _GOOD, "fz", 2, 98, 3)[2] == "wrong_epoch"
    assert check_action(key, _GOOD, "fz", 1, 99, 3)[2] == "wrong_episode"
    assert check_action(key, _GOOD, "fz", 2, 99, 4)[2] == "wrong_step"
    assert check_action(key, _GOOD[:-1], "fz", 2, 99, 3)[2] == "malformed"
    assert check_action(P.obs_key("fz", 1), _GOOD, "fz", 2, 99, 3)[2] == "bad_key"


@pytest.mark.parametrize("reason", REFUSAL_REASONS)
def test_every_refusal_reason_is_documented(reason):
    doc = (Path(__file__).resolve().parent.parent / "docs" / "protocol.md").read_text()
    assert f"`{reason}`" in doc


_JSON = st.recursive(
    st.none() | st.booleans() | st.integers(-2**70, 2**70) | st.floats(allow_nan=False,
                                                                      allow_infinity=False)
    | st.text(max_size=40) | st.sampled_from(["\x1b[2J", "\x00\n\r", "\ud800"]),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner,
                                                               max_size=4),
    max_leaves=30)
_STATUS_KEYS = ("model_id", "policy", "host", "pid", "model_path", "model_metadata")


@settings(max_examples=300, deadline=None)
@given(st.dictionaries(st.sampled_from(_STATUS_KEYS) | st.text(max_size=6), _JSON,
                       max_size=8) | _JSON)
def test_fuzz_a_vessels_status_is_logged_only_as_safe_values(status):
    """Whatever a (forged) vessel's status reply holds, the bridge logs printable short
    texts, a pid only if it is one, text-to-text model metadata, and nothing that the
    recorder cannot write (vessel_meta_from_status)."""
    import json

    from asvnav.sim_bridge.run import MAX_STATUS_LOGGED, vessel_meta_from_status

    meta = vessel_meta_from_status(status)
    assert set(meta) == {*_STATUS_KEYS, "status"}
    for k in ("model_id", "policy", "host", "model_path"):
        assert (k != "model_id" and meta[k] is None) or (
            isinstance(meta[k], str) and meta[k].isprintable() and len(meta[k]) <= 300), meta[k]
    assert meta["pid"] is None or (type(meta["pid"]) is int and meta["pid"] > 0)
    assert all(isinstance(k, str) and isinstance(v, str) and (k + v).isprintable()
               for k, v in meta["model_metadata"].items())
    assert len(json.dumps(meta["status"])) <= MAX_STATUS_LOGGED
    assert len(json.dumps(meta)) <= MAX_STATUS_LOGGED + 64 * (100 + 4096) + 2000


def test_a_huge_status_reply_is_logged_as_its_size():
    import json

    from asvnav.sim_bridge.run import MAX_STATUS_LOGGED, vessel_meta_from_status

    real = {"type": "status", "vessel": 0, "model_id": "985687eabbe12277", "pid": 4242,
            "host": "boat-3", "policy": "adaptive-iqn+shield", "model_path": "/m/iqn.onnx",
            "model_metadata": {"asvnav.algo": "iqn"}, "decisions": 12}
    assert vessel_meta_from_status(real) == {
        "model_id": "985687eabbe12277", "policy": "adaptive-iqn+shield", "host": "boat-3",
        "pid": 4242, "model_path": "/m/iqn.onnx", "model_metadata": {"asvnav.algo": "iqn"},
        "status": real}
    huge = {**real, "junk": "x" * MAX_STATUS_LOGGED, "pid": True}
    meta = vessel_meta_from_status(huge)
    assert meta["status"] == {"dropped": f"a status reply of {len(json.dumps(huge))} "
                                         "characters"}
    assert meta["pid"] is None and meta["model_id"] == "985687eabbe12277"


class _Payload:
    """A sample's payload that says how long it is and counts its copies."""

    def __init__(self, data: bytes, claimed: int | None = None) -> None:
        self.data, self.claimed, self.copies = data, claimed, 0

    def __len__(self) -> int:
        return len(self.data) if self.claimed is None else self.claimed

    def to_bytes(self) -> bytes:
        self.copies += 1
        return self.data


def test_junk_vessel_ids_and_huge_payloads_cost_the_bridge_no_cache_and_no_copy():
    """The bridge's action callback, on a real session: keys of vessels outside the run
    (ids 4..99 of a 4-vessel run) are refused and never enter the parsed-key cache (they
    filled it, so the real vessels' keys were parsed in full on every step), and a payload
    of the wrong size is refused as malformed without being copied."""
    from asvnav.sim_bridge.zenoh_vessels import ZenohVessels

    run = f"junk{int(time.time() * 1000) % 10**9}"
    session = zenoh.open(build_config(mode="peer", multicast_scouting=False))
    try:
        vessels = ZenohVessels(session, run, 4)
        for v in range(4, 100):
            data = P.encode_action(run, v, vessels.episode, 0, 0, "apf", t_obs_sent_ns=1,
                                   t_obs_recv_ns=2, decision_latency_s=0.001,
                                   epoch=vessels.epoch)
            vessels._on_action(SimpleNamespace(  # type: ignore[arg-type]
                key_expr=P.action_key(run, v), payload=_Payload(data)))
        assert vessels._action_keys == {}
        assert sum(vessels.refused_total.values()) == 96
        real = P.action_key(run, 2)
        for claimed in (P.ACTION_SIZE - 1, P.ACTION_SIZE + 1, 1 << 30):
            payload = _Payload(b"\0" * 16, claimed)
            vessels._on_action(SimpleNamespace(  # type: ignore[arg-type]
                key_expr=real, payload=payload))
            assert payload.copies == 0
        assert vessels.refused_total["malformed"] == 3
        assert set(vessels._action_keys.values()) == {2}
    finally:
        session.close()
