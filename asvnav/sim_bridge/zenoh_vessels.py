"""Vessels over Zenoh: discovery by liveliness, observations out, actions in, deadlines.

The bridge side of the asvnav protocol (`asvnav.protocol`, keys under ``asvnav/<run>/``):

- discovery: each vessel holds a liveliness token ``vessel/<id>/alive``; the bridge subscribes
  to them (with history) and starts when every expected id is present and its observation
  publisher has a matching subscriber, or fails after the start timeout naming the missing
  ids (`StartTimeout`);
- per step it publishes one observation per active vessel on ``vessel/<id>/obs`` and applies,
  per vessel, the first action from ``vessel/*/action`` that fits (`check_action`): the
  key's vessel is the payload's, and the run, episode, step and epoch are this step's. The
  episode number is the scenario index (the key of keyed quantile draws, as in the
  in-process source); the epoch is a fresh random nonce per episode (`new_episode`), for
  freshness only. Every action that does not fit, and every later one for a vessel and step
  already answered, is counted: one ``actions_refused`` event per vessel and reason per step
  (detail ``reason: count``), and a warning at most once a second per reason;
- a vessel whose token disappears mid-run is "lost": it gets the fallback action from then
  on (without waiting for it) and a ``vessel_lost`` event; a token that comes back gives
  ``vessel_joined``; a change of model id in a vessel's actions gives ``model_swapped``;
- at the end it publishes the end-of-episode message on ``episode``.

Threading: Zenoh calls `_on_action` / `_on_alive` from its own threads; everything they share
with the main loop is guarded by one condition variable.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import zenoh

from asvnav import protocol as P
from asvnav.ratelog import RateLimitedLog
from asvnav.sim_bridge.engine import (
    DECODE,
    FALLBACK_ACTION,
    PUBLISH,
    WAIT,
    Decision,
    SourceEvent,
    StartTimeout,
    StepProfile,
)

log = logging.getLogger(__name__)

__all__ = ["REFUSAL_REASONS", "StartTimeout", "ZenohVessels", "check_action"]

#: Why an action was not applied (the ``reason`` of an ``actions_refused`` event).
REFUSAL_REASONS = (
    "bad_key",        # not an action key of this run
    "malformed",      # the payload does not decode (asvnav.protocol.decode_action)
    "key_mismatch",   # the payload's vessel or run is not the key's
    "wrong_episode",  # another episode number
    "wrong_epoch",    # not the nonce of this episode's observations
    "wrong_step",     # a step that was not asked for (ahead, or never sent)
    "late",           # for an earlier step of this episode, after its deadline
    "unexpected",     # a vessel that was not asked this step (inactive, lost, unknown)
    "duplicate",      # a second action for a vessel and step already answered
)


def check_action(key: str, payload: bytes, run: str, episode: int, epoch: int, step: int
                 ) -> tuple[P.ActionMessage | None, int | None, str]:
    """Does one action sample fit this step? Returns (message, vessel, reason).

    reason is "" when it fits (message then set), else one of REFUSAL_REASONS; vessel is the
    key's vessel id when the key parses (None otherwise). Never raises.
    """
    try:
        info = P.parse_key(key)
    except P.ProtocolError:
        return None, None, "bad_key"
    if info.kind != "action" or info.run != run or info.vessel is None:
        return None, None, "bad_key"
    return check_payload(info.vessel, payload, run, episode, epoch, step)


def check_payload(vessel: int, payload: bytes, run: str, episode: int, epoch: int, step: int
                  ) -> tuple[P.ActionMessage | None, int | None, str]:
    """`check_action` after the key: `vessel` is the id of a valid action key of `run`."""
    try:
        msg = P.decode_action(payload)
    except P.ProtocolError:
        return None, vessel, "malformed"
    if msg.vessel != vessel or msg.run != run:
        return None, vessel, "key_mismatch"
    if msg.episode != episode:
        return None, vessel, "wrong_episode"
    if msg.epoch != epoch:
        return None, vessel, "wrong_epoch"
    if msg.step != step:
        return msg, vessel, "wrong_step"
    return msg, vessel, ""


class ObsEncoder:
    """Observation messages of one run, episode and epoch, with their header fields checked
    once instead of per message: the bytes of `P.encode_obs` (the wire format is
    protocol.py's; tests/test_bridge_zenoh.py compares the two)."""

    def __init__(self, run: str, episode: int, epoch: int) -> None:
        P.encode_obs(run, 0, episode, 0, np.zeros(P.OBS_DIM), 0, epoch=epoch)  # checks them
        self.run, self.episode, self.epoch = run, int(episode), int(epoch)
        self._run = run.encode("utf-8")
        self._pack = P._OBS_HEADER.pack

    def encode(self, vessel: int, step: int, obs: np.ndarray, t_sent_ns: int) -> bytes:
        """One message. obs: float64 [39], little-endian and contiguous (`rows` makes them);
        vessel: a valid id (0 <= vessel < the run's count)."""
        return self._pack(P.OBS_MAGIC, P.PROTOCOL_VERSION, 0, 0, vessel, self.episode, step,
                          self.epoch, t_sent_ns, self._run) + obs.tobytes()

    @staticmethod
    def rows(obs: np.ndarray) -> np.ndarray | None:
        """obs [k, 39] as little-endian contiguous float64, or None if it is not [k, 39]."""
        if obs.ndim != 2 or obs.shape[1] != P.OBS_DIM:
            return None
        return np.ascontiguousarray(obs, dtype="<f8")


class ZenohVessels:
    """The `ActionSource` of vessels reached over a Zenoh session."""

    def __init__(self, session: zenoh.Session, run: str, n_vessels: int,
                 episode: int = 0) -> None:
        """Declare the subscribers and publishers of `run` for vessels 0..n_vessels-1.

        episode: the episode number sent to the vessels, the scenario index (the key of
        their quantile draws, as `PolicySource.episode_index`). A fresh epoch is drawn.
        """
        self.session = session
        self.run = P.validate_run_id(run)
        self.n = int(n_vessels)
        self.episode = int(episode)
        self.epoch = P.new_epoch()
        self._rlog = RateLimitedLog(log)
        #: refused actions since the last `events()`: (vessel or None, reason) -> count
        self._refused: Counter[tuple[int | None, str]] = Counter()
        #: refused actions over the whole life of this source, per reason
        self.refused_total: Counter[str] = Counter()
        self._last_step = -1
        self._cond = threading.Condition()
        self._present: set[int] = set()
        self._lost: set[int] = set()
        self._started = False
        self._events: list[SourceEvent] = []
        self._step = -1
        self._waiting: set[int] = set()
        self._expected: set[int] = set()
        self._got: dict[int, tuple[P.ActionMessage, int]] = {}
        self._model: dict[int, str] = {}
        self.bad_messages = 0
        self._encoder: ObsEncoder | None = None
        #: action key -> its vessel id, for keys that parsed as this run's action keys
        #: (bounded: a peer sending many keys only makes the others parse each time)
        self._action_keys: dict[str, int] = {}
        self.profile: StepProfile | None = None
        """Set by `run_episode(profile=...)`: decide marks its publish, wait, decode phases."""
        # express: no batching delay. BLOCK: an observation must never be dropped (with the
        # default DROP, observations crossing a router got lost now and then under load, and
        # in lockstep a lost one costs the whole action deadline).
        # Encodings: observations are asvnav's binary struct, the episode message is JSON.
        obs_encoding = zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema("asvnav.obs")
        self._pubs = {
            i: session.declare_publisher(P.obs_key(run, i), express=True,
                                         congestion_control=zenoh.CongestionControl.BLOCK,
                                         priority=zenoh.Priority.INTERACTIVE_HIGH,
                                         encoding=obs_encoding)
            for i in range(self.n)}
        self._episode_pub = session.declare_publisher(
            P.episode_key(run), congestion_control=zenoh.CongestionControl.BLOCK,
            encoding=zenoh.Encoding.APPLICATION_JSON)
        self._action_sub = session.declare_subscriber(
            P.any_vessel_key(run, "action"),
            zenoh.handlers.Callback(self._on_action, indirect=False))
        self._alive_sub = session.liveliness().declare_subscriber(
            P.any_vessel_key(run, "alive"), self._on_alive, history=True)

    # ------------------------------------------------------------------ callbacks
    def _on_alive(self, sample: zenoh.Sample) -> None:
        try:
            info = P.parse_key(str(sample.key_expr))
        except P.ProtocolError:
            return
        vid = info.vessel
        if vid is None or info.kind != "alive":
            return
        if not 0 <= vid < self.n:
            self._rlog.warning("alive", "run %s: vessel %d is not in the scenario (0..%d); "
                               "ignored", self.run, vid, self.n - 1)
            return
        with self._cond:
            if sample.kind == zenoh.SampleKind.PUT:
                self._present.add(vid)
                if vid in self._lost:
                    self._lost.discard(vid)
                    self._events.append(SourceEvent("vessel_joined", vid,
                                                    "liveliness token is back"))
                log.info("run %s: vessel %d present", self.run, vid)
            else:
                self._present.discard(vid)
                if self._started:
                    self._lost.add(vid)
                    self._waiting.discard(vid)
                    self._events.append(SourceEvent("vessel_lost", vid,
                                                    "liveliness token gone; fallback from now"))
                log.warning("run %s: vessel %d gone", self.run, vid)
            self._cond.notify_all()

    def new_episode(self, episode: int) -> None:
        """Start another episode on the same vessels: its number (the scenario index) and a
        fresh epoch; actions of the previous one no longer fit."""
        with self._cond:
            self.episode = int(episode)
            self.epoch = P.new_epoch()
            self._last_step = -1

    def _refuse(self, vessel: int | None, reason: str) -> None:
        """Count one refused action (call with the condition held)."""
        self.bad_messages += 1
        book = vessel if vessel is not None and 0 <= vessel < self.n else None
        self._refused[(book, reason)] += 1
        self.refused_total[reason] += 1

    def _on_action(self, sample: zenoh.Sample) -> None:
        t_recv = time.time_ns()
        try:
            key = str(sample.key_expr)
            # a payload of the wrong size is refused as malformed without being copied
            payload = (sample.payload.to_bytes() if len(sample.payload) == P.ACTION_SIZE
                       else b"")
        except Exception:  # a sample zenoh cannot hand over: nothing to check
            key, payload = "", b""
        known = self._action_keys.get(key)  # the key parsed before as this run's action key
        if known is None:
            try:
                info = P.parse_key(key)
            except P.ProtocolError:
                info = None
            # only this run's vessels: junk ids would fill the cache for the real ones
            if info is not None and info.kind == "action" and info.run == self.run and \
                    info.vessel is not None and 0 <= info.vessel < self.n and \
                    len(self._action_keys) < 4 * self.n + 8:
                known = self._action_keys[key] = info.vessel
        with self._cond:
            if known is not None:
                msg, vessel, reason = check_payload(known, payload, self.run, self.episode,
                                                    self.epoch, self._step)
            else:
                msg, vessel, reason = check_action(key, payload, self.run, self.episode,
                                                   self.epoch, self._step)
            if reason == "wrong_step" and msg is not None and msg.step <= max(
                    self._step - 1, self._last_step):
                reason = "late"
            if not reason and (msg is None or msg.vessel not in self._expected
                               or msg.vessel in self._lost):
                reason = "unexpected"
            if not reason and msg is not None and msg.vessel in self._got:
                reason = "duplicate"  # the first valid action of a vessel and step wins
            if reason or msg is None:
                self._refuse(vessel, reason or "unexpected")
            else:
                self._got[msg.vessel] = (msg, t_recv)
                self._waiting.discard(msg.vessel)
                if not self._waiting:
                    self._cond.notify_all()
                return
        if reason != "late":
            self._rlog.warning(reason, "run %s: refused an action on %s: %s", self.run,
                               P.printable(key, 120), reason)

    # ------------------------------------------------------------------ discovery
    def wait_ready(self, timeout: float, abort: Callable[[], str | None] | None = None) -> None:
        """Block until every vessel 0..n-1 is present and subscribed, or raise StartTimeout.

        abort: polled while waiting; a non-empty string it returns stops the wait with a
        RuntimeError carrying it (e.g. "vessel 3 exited").
        """
        end = time.monotonic() + timeout
        next_poll = time.monotonic() + 1.0
        while True:
            with self._cond:
                why = abort() if abort is not None else None
                if why:
                    raise RuntimeError(why)
                no_token = [i for i in range(self.n) if i not in self._present]
                # zenoh's stub says bool; the property is a MatchingStatus
                pubs = self._pubs
                no_sub = [i for i in range(self.n)
                          if not pubs[i].matching_status.matching]  # type: ignore[attr-defined]
                missing = sorted(set(no_token) | set(no_sub))
                if not missing:
                    self._started = True
                    return
                left = end - time.monotonic()
                if left <= 0:
                    detail = ", ".join(
                        part for part in (
                            f"no liveliness token from {no_token}" if no_token else "",
                            f"no observation subscriber of {no_sub}" if no_sub else "")
                        if part)
                    raise StartTimeout(missing, timeout, self.run, detail)
                self._cond.wait(min(left, 0.05))
            if no_token and time.monotonic() >= next_poll:
                # the liveliness subscriber can miss a token declared while this session's
                # routes were still being set up (seen through a brokering peer under load):
                # ask for the current tokens as well, once a second
                next_poll = time.monotonic() + 1.0
                self._poll_tokens()

    def _poll_tokens(self) -> None:
        """Query the current liveliness tokens and mark their vessels present."""
        try:
            for reply in self.session.liveliness().get(P.any_vessel_key(self.run, "alive"),
                                                       timeout=0.5):
                if reply.ok is not None and reply.ok.kind == zenoh.SampleKind.PUT:
                    self._on_alive(reply.ok)
        except zenoh.ZError as exc:
            log.debug("run %s: liveliness query failed: %s", self.run, exc)

    def present(self) -> set[int]:
        """Ids whose liveliness token is there now."""
        with self._cond:
            return set(self._present)

    def query_status(self, timeout: float = 2.0) -> dict[int, dict[str, Any]]:
        """Ask every vessel's status queryable; {vessel id: decoded JSON} of those that answer."""
        out: dict[int, dict[str, Any]] = {}
        try:
            replies = self.session.get(P.any_vessel_key(self.run, "status"), timeout=timeout)
            for reply in replies:
                if reply.ok is None:
                    continue
                try:
                    info = P.parse_key(str(reply.ok.key_expr))
                    body = P.decode_json(reply.ok.payload.to_bytes())
                except P.ProtocolError as exc:
                    self._rlog.warning("status", "run %s: bad status reply: %s", self.run,
                                       P.printable(exc))
                    continue
                if info.kind != "status":
                    continue
                if info.vessel is not None and 0 <= info.vessel < self.n:
                    out[info.vessel] = body
        except zenoh.ZError as exc:
            log.warning("run %s: status query failed: %s", self.run, exc)
        return out

    # ------------------------------------------------------------------ ActionSource
    def decide(self, step: int, ids: Sequence[int], obs: np.ndarray, deadline: float,
               wait_all: bool, while_waiting: Callable[[], None] | None = None
               ) -> list[Decision]:
        """Publish the observations, wait for the actions, fill in fallbacks (see module doc)."""
        ids = list(ids)
        with self._cond:
            self._step = step
            self._expected = set(ids)
            self._got = {}
            self._waiting = {i for i in ids if i not in self._lost}
        t_sent = time.time_ns()
        enc = self._encoder
        if enc is None or enc.episode != self.episode or enc.epoch != self.epoch:
            enc = self._encoder = ObsEncoder(self.run, self.episode, self.epoch)
        rows = enc.rows(obs)
        lost = self._lost
        for k, i in enumerate(ids):
            if i in lost:
                continue
            if rows is not None and 0 <= i < self.n:
                self._pubs[i].put(enc.encode(i, step, rows[k], t_sent))
            else:  # not the usual shapes: the checking encoder says what is wrong
                self._pubs[i].put(P.encode_obs(self.run, i, self.episode, step, obs[k],
                                               t_sent, epoch=self.epoch))
        prof = self.profile
        if prof is not None:
            prof.mark(PUBLISH)
        if while_waiting is not None:
            while_waiting()  # marks RECORD itself when profiled
        with self._cond:
            while True:
                left = deadline - time.monotonic()
                if left <= 0 or (wait_all and not self._waiting):
                    break
                self._cond.wait(left)
            got = dict(self._got)
            lost = set(self._lost)
            self._last_step = step
            self._step = -1
            self._waiting = set()
        if prof is not None:
            prof.mark(WAIT)
        out = []
        for i in ids:
            if i in got:
                msg, t_recv = got[i]
                prev = self._model.get(i)
                if prev is not None and prev != msg.model_id:
                    with self._cond:
                        self._events.append(SourceEvent(
                            "model_swapped", i, f"{prev} -> {msg.model_id}"))
                self._model[i] = msg.model_id
                shield = None
                if msg.flags & P.ACTION_FLAG_SHIELD_CHANGED:  # the vessel's safety layer
                    shield = {"none_safe": bool(msg.flags & P.ACTION_FLAG_SHIELD_NONE_SAFE)}
                out.append(Decision(msg.action, "vessel", msg.model_id, msg.decision_latency_s,
                                    (t_recv - t_sent) / 1e9, shield=shield))
            elif i in lost:
                out.append(Decision(FALLBACK_ACTION, "fallback", self._model.get(i, ""),
                                    reason=""))
            else:
                why = ("no action within the step period" if not wait_all
                       else "no action before the deadline")
                out.append(Decision(FALLBACK_ACTION, "fallback", self._model.get(i, ""),
                                    reason=why))
        if prof is not None:
            prof.mark(DECODE)
        return out

    def events(self) -> list[SourceEvent]:
        """Lost / joined / model-swapped events since the last call, then one
        ``actions_refused`` event per (vessel, reason) counted since then."""
        with self._cond:
            ev, self._events = self._events, []
            refused, self._refused = self._refused, Counter()
        for (vessel, reason), count in sorted(refused.items(),
                                              key=lambda kv: (kv[0][0] is None, kv[0])):
            ev.append(SourceEvent("actions_refused", vessel, f"{reason}: {count}"))
        return ev

    def end(self, reason: str, info: dict[str, Any]) -> None:
        """Publish the end-of-episode message."""
        self._episode_pub.put(P.encode_episode(self.run, self.episode, reason, info,
                                               epoch=self.epoch))

    def model_ids(self) -> dict[int, str]:
        """Model id last seen in each vessel's actions."""
        return dict(self._model)

    def close(self) -> None:
        """Undeclare everything (the session stays open)."""
        ents: list[zenoh.Subscriber[Any] | zenoh.Publisher] = [
            self._action_sub, self._alive_sub, self._episode_pub, *self._pubs.values()]
        for ent in ents:
            try:
                ent.undeclare()
            except zenoh.ZError:
                pass
