"""Operate a running fleet over Zenoh: who is there, their status, model reloads, events.

`Fleet` wraps an open Zenoh session and one run id. The set of vessels is known from their
liveliness tokens (``asvnav/<run>/vessel/<id>/alive``), so it works with or without a
simulator bridge: it only needs to reach the vessels (a router, the bridge in router mode,
or a vessel's ``--listen`` endpoint).

Queries right after opening a session can miss queryables whose routes have not arrived
yet (that race gave 0 of 7 status replies). So every query here first waits for its
vessel's liveliness token and for a matching queryable (a Zenoh querier's matching status),
then asks, and asks again until an answer arrives or the deadline passes. Nothing sleeps a
fixed time.

Importing this module does not import zenoh (the `asvnav fleet` parser stays light).
Certificates and secure configs for the fleet: `asvnav.fleet.keys`.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from asvnav import protocol as P

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger(__name__)

#: How long one status query waits for its reply before it is sent again (s).
STATUS_TRY_S = 1.0
#: Poll period while waiting for a token or a matching queryable (s).
POLL_S = 0.02
#: Most vessel ids one `Fleet` keeps track of (present tokens; model ids per watch); beyond
#: it, new ids are ignored, so a peer that invents ids cannot grow memory without bound.
MAX_WATCHED_VESSELS = 4096


@dataclass
class Answer:
    """One vessel's answer to a query: the decoded JSON body, or why there is none."""

    vessel: int
    body: dict[str, Any] | None = None
    error: str | None = None


@dataclass
class FleetEvent:
    """A live event seen on the wire (for `asvnav fleet watch`)."""

    t: float  # time.time() when seen
    kind: str  # joined | lost | swap | fallback | intervention | episode_end
    vessel: int | None
    detail: str
    extra: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {"t": self.t, "event": self.kind, "vessel": self.vessel,
                "detail": self.detail, **self.extra}


class Fleet:
    """The vessels of one run, seen through an open Zenoh session (the caller's)."""

    def __init__(self, session: zenoh.Session, run: str) -> None:
        import zenoh

        self.session = session
        self.run = P.validate_run_id(run)
        self._cond = threading.Condition()
        self._present: set[int] = set()
        self._listeners: list[Callable[[FleetEvent], None]] = []
        self._zenoh = zenoh
        # last: with history, Zenoh calls _on_alive from its own thread before this returns,
        # so everything the callback reads is set before (a loaded machine showed it)
        self._alive_sub = session.liveliness().declare_subscriber(
            P.any_vessel_key(self.run, "alive"), self._on_alive, history=True)

    # ------------------------------------------------------------------ liveliness
    def _on_alive(self, sample: zenoh.Sample) -> None:
        try:
            info = P.parse_key(str(sample.key_expr))
        except P.ProtocolError:
            return
        if info.vessel is None or info.kind != "alive" or info.run != self.run:
            return
        vid = info.vessel
        put = sample.kind == self._zenoh.SampleKind.PUT
        with self._cond:
            if put:
                if vid in self._present:
                    return
                if len(self._present) >= MAX_WATCHED_VESSELS:
                    log.debug("run %s: ignoring vessel %d: already %d vessels present",
                              self.run, vid, MAX_WATCHED_VESSELS)
                    return
                self._present.add(vid)
            else:
                if vid not in self._present:
                    return
                self._present.discard(vid)
            listeners = list(self._listeners)
            self._cond.notify_all()
        ev = FleetEvent(time.time(), "joined" if put else "lost", vid,
                        "liveliness token present" if put else "liveliness token gone")
        for fn in listeners:
            fn(ev)

    def _poll_tokens(self, timeout: float) -> set[int]:
        """Ask for the current liveliness tokens (the subscriber's history can come late);
        returns the ids that answered (a fresh session may get none: see `status`)."""
        found: set[int] = set()
        try:
            replies = self.session.liveliness().get(P.any_vessel_key(self.run, "alive"),
                                                    timeout=max(0.05, timeout))
            for reply in replies:
                if reply.ok is not None and reply.ok.kind == self._zenoh.SampleKind.PUT:
                    self._on_alive(reply.ok)
                    try:
                        vid = P.parse_key(str(reply.ok.key_expr)).vessel
                    except P.ProtocolError:
                        continue
                    if vid is not None:
                        found.add(vid)
        except self._zenoh.ZError as exc:
            log.debug("run %s: liveliness query failed: %s", self.run, exc)
        return found

    def present(self) -> set[int]:
        """Vessel ids whose liveliness token is there now."""
        with self._cond:
            return set(self._present)

    def discover(self, deadline: float, expect: Iterable[int] | None = None) -> set[int]:
        """The vessels present, once the current tokens have been asked for.

        expect: ids that must be there; waits for them (polling the tokens once a second)
        until `deadline` (time.monotonic()). Returns the ids present then.
        """
        want = set(expect or ())
        self._poll_tokens(min(2.0, max(0.05, deadline - time.monotonic())))
        next_poll = time.monotonic() + 1.0
        while True:
            with self._cond:
                if want <= self._present or time.monotonic() >= deadline:
                    return set(self._present)
                self._cond.wait(min(POLL_S * 5, max(0.0, deadline - time.monotonic())))
            if time.monotonic() >= next_poll:
                next_poll = time.monotonic() + 1.0
                self._poll_tokens(min(0.5, max(0.05, deadline - time.monotonic())))

    def discover_all(self, deadline: float) -> set[int]:
        """Every vessel present, confirmed: a token query right after a session opens can
        come back empty, so this returns once a second query agrees with a non-empty set
        already seen, else at `deadline` with what is there."""
        while True:
            first = self._poll_tokens(min(1.0, max(0.05, deadline - time.monotonic())))
            seen = self.present() | first
            if seen:
                confirm = self._poll_tokens(min(1.0, max(0.05, deadline - time.monotonic())))
                if confirm and confirm <= self.present():
                    return self.present()
            if time.monotonic() >= deadline:
                return self.present()
            with self._cond:  # woken by a token; else ask again shortly
                self._cond.wait(min(0.1, max(0.0, deadline - time.monotonic())))

    # ------------------------------------------------------------------ queries
    def _ask(self, keys: dict[int, str], payload: bytes | None, deadline: float,
             try_s: float, wanted: Callable[[], set[int]] | None = None,
             resend: bool = True) -> dict[int, Answer]:
        """Query each vessel's key until it answers or `deadline` passes.

        keys: {vessel: concrete key}. A vessel is asked only once its token is present and
        its querier matches a queryable; an unanswered query is sent again after `try_s`
        (only if `resend`: a reload is sent once). wanted: called each round for more
        vessels to ask (status of vessels that join late).
        """
        z = self._zenoh
        queriers: dict[int, Any] = {}
        pending: dict[int, tuple[Any, float]] = {}  # vessel -> (reply handler, sent at)
        sent: set[int] = set()
        answers: dict[int, Answer] = {}
        try:
            while True:
                if wanted is not None:
                    for vid in wanted():
                        keys.setdefault(vid, P.status_key(self.run, vid))
                todo = [v for v in keys if v not in answers]
                if not todo:
                    break
                now = time.monotonic()
                if now >= deadline:
                    break
                present = self.present()
                for vid in todo:
                    if vid in pending or vid not in present:
                        continue
                    if vid in sent and not resend:
                        continue
                    q = queriers.get(vid)
                    if q is None:
                        q = queriers[vid] = self.session.declare_querier(
                            keys[vid], timeout=max(0.1, min(try_s, deadline - now)))
                    # zenoh's stub says bool; the property is a MatchingStatus
                    if not q.matching_status.matching:  # type: ignore[union-attr]
                        continue
                    pending[vid] = (q.get(payload=payload), now)
                    sent.add(vid)
                for vid, (handler, t_sent) in list(pending.items()):
                    try:
                        reply = handler.try_recv()
                    except z.ZError:  # the query is over without (more) replies
                        reply = None
                        done = True
                    else:
                        done = False
                    if reply is not None:
                        answers[vid] = _decode_reply(vid, reply)
                        del pending[vid]
                    elif done or time.monotonic() - t_sent > try_s + 0.5:
                        del pending[vid]
                        if not resend:
                            answers[vid] = Answer(vid, error=f"no reply within {try_s:g} s")
                with self._cond:
                    self._cond.wait(POLL_S)
        finally:
            for q in queriers.values():
                try:
                    q.undeclare()
                except z.ZError:
                    pass
        return answers

    def status(self, deadline: float, expect: Iterable[int] | None = None,
               follow: bool = True) -> tuple[dict[int, Answer], set[int]]:
        """Status of every vessel: ({vessel: Answer} of those that answered, expected ids).

        Expected: `expect` plus every vessel whose liveliness token is seen. Right after a
        session opens, a token query can come back empty although the vessels are there
        (the router's declarations have not arrived yet), so the answers count as complete
        only once a token query made *after* them returns a non-empty set of vessels that
        have all answered. Returns then, or at `deadline` (time.monotonic()).
        """
        want = set(expect or ())
        answers: dict[int, Answer] = {}
        while True:
            self._poll_tokens(min(1.0, max(0.05, deadline - time.monotonic())))
            keys = {v: P.status_key(self.run, v)
                    for v in (want | self.present()) if v not in answers}
            if keys:
                answers.update(self._ask(keys, None, deadline, STATUS_TRY_S,
                                         wanted=(lambda: self.present() - set(answers))
                                         if follow else None))
            done = {v for v, a in answers.items() if a.error is None}
            confirm = self._poll_tokens(min(1.0, max(0.05, deadline - time.monotonic())))
            if confirm and confirm <= done and want <= done:
                break
            if time.monotonic() >= deadline:
                break
            with self._cond:  # woken by a token; else ask again shortly
                self._cond.wait(min(0.1, max(0.0, deadline - time.monotonic())))
        return answers, want | self.present() | set(answers)

    def reload(self, ids: Iterable[int], path: str, deadline: float,
               reply_timeout: float) -> dict[int, Answer]:
        """Send ``control/reload`` with `path` once to each vessel; their answers."""
        ids = sorted(set(ids))
        self.discover(deadline, ids)
        # a vessel without a liveliness token by the deadline is not asked: no wait of
        # `reply_timeout` for a vessel that is not there
        present = self.present()
        keys = {v: P.control_key(self.run, v, "reload") for v in ids if v in present}
        answers = self._ask(keys, P.encode_reload_request(path), deadline + reply_timeout,
                            reply_timeout, resend=False) if keys else {}
        for v in ids:
            if v not in answers:
                why = ("no liveliness token" if v not in self.present()
                       else "its control/reload queryable was not reachable")
                answers[v] = Answer(v, error=why)
        return answers

    # ------------------------------------------------------------------ events
    def watch(self, on_event: Callable[[FleetEvent], None]) -> Callable[[], None]:
        """Call `on_event` for every live event (from Zenoh's threads); returns `stop`.

        Events: joined / lost (liveliness), swap (a vessel's actions carry a new model id),
        fallback (a vessel sent the safe HOLD action itself: non-finite observation or
        policy error), intervention (the vessel's safety layer changed the action or saw
        no safe one, from the action flags), episode_end (the bridge's end-of-episode
        message).
        """
        z = self._zenoh
        models: dict[int, str] = {}
        lock = threading.Lock()

        def on_action(sample: zenoh.Sample) -> None:
            try:
                info = P.parse_key(str(sample.key_expr))
                msg = P.decode_action(sample.payload.to_bytes())
            except P.ProtocolError:
                return
            # the key, not the payload, says who sent it (the access list is on keys)
            if (info.kind != "action" or msg.vessel != info.vessel
                    or not self.run == info.run == msg.run):
                return
            where = {"episode": msg.episode, "step": msg.step, "model_id": msg.model_id}
            with lock:
                prev = models.get(msg.vessel)
                if prev is not None or len(models) < MAX_WATCHED_VESSELS:
                    models[msg.vessel] = msg.model_id
            if prev is not None and prev != msg.model_id:
                on_event(FleetEvent(time.time(), "swap", msg.vessel,
                                    f"{prev} -> {msg.model_id} from episode {msg.episode} "
                                    f"step {msg.step}", where))
            flags = int(getattr(msg, "flags", 0))
            if flags & P.ACTION_FLAG_NONFINITE_OBS:
                on_event(FleetEvent(time.time(), "fallback", msg.vessel,
                                    f"HOLD at step {msg.step}: non-finite observation", where))
            if flags & P.ACTION_FLAG_POLICY_ERROR:
                on_event(FleetEvent(time.time(), "fallback", msg.vessel,
                                    f"HOLD at step {msg.step}: the policy failed", where))
            changed = getattr(P, "ACTION_FLAG_SHIELD_CHANGED", 0)
            none_safe = getattr(P, "ACTION_FLAG_SHIELD_NONE_SAFE", 0)
            if flags & (changed | none_safe):
                why = ("the safety layer changed the action" if flags & changed
                       else "the safety layer kept the action")
                if flags & none_safe:
                    why += "; it saw no safe action"
                on_event(FleetEvent(time.time(), "intervention", msg.vessel,
                                    f"step {msg.step}: {why} (action {msg.action})", where))
            other = flags & ~(P.ACTION_FLAG_NONFINITE_OBS | P.ACTION_FLAG_POLICY_ERROR
                              | changed | none_safe)
            if other:
                on_event(FleetEvent(time.time(), "intervention", msg.vessel,
                                    f"action flags 0x{other:04x} at step {msg.step}", where))

        def on_episode(sample: zenoh.Sample) -> None:
            try:
                msg = P.decode_episode(sample.payload.to_bytes())
            except P.ProtocolError:
                return
            if msg.run == self.run:
                on_event(FleetEvent(time.time(), "episode_end", None,
                                    f"episode {msg.episode} ended ({msg.reason or '-'})",
                                    {"episode": msg.episode, "info": msg.info}))

        with self._cond:
            self._listeners.append(on_event)
            already = sorted(self._present)
        for vid in already:
            on_event(FleetEvent(time.time(), "joined", vid, "liveliness token present"))
        subs = [self.session.declare_subscriber(P.any_vessel_key(self.run, "action"),
                                                on_action),
                self.session.declare_subscriber(P.episode_key(self.run), on_episode)]

        def stop() -> None:
            with self._cond:
                if on_event in self._listeners:
                    self._listeners.remove(on_event)
            for s in subs:
                try:
                    s.undeclare()
                except z.ZError:
                    pass

        return stop

    def close(self) -> None:
        """Undeclare the liveliness subscriber (the session stays open)."""
        try:
            self._alive_sub.undeclare()
        except self._zenoh.ZError:
            pass


def _decode_reply(vid: int, reply: Any) -> Answer:
    """An Answer from one Zenoh reply (ok: the JSON body; err: its text)."""
    if reply.ok is not None:
        try:
            return Answer(vid, body=P.decode_json(reply.ok.payload.to_bytes()))
        except P.ProtocolError as exc:
            return Answer(vid, error=f"unreadable reply: {exc}")
    try:
        body = P.decode_json(reply.err.payload.to_bytes())
        return Answer(vid, body=body, error=str(body.get("error") or "error reply"))
    except (P.ProtocolError, AttributeError) as exc:
        return Answer(vid, error=f"error reply: {exc}")
