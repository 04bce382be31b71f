"""`asvnav fleet status | reload | watch`: operate a running fleet without writing Zenoh code.

Argparse-level imports only: zenoh loads when a subcommand runs.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any, cast

from asvnav.argtypes import int_in, seconds
from asvnav.zenoh_session import add_zenoh_args, config_from_args

_ZENOH_NOTE = """\
Reach the fleet like a vessel does: --connect the router (the bridge in router mode, or
any Zenoh router) or a vessel's --listen endpoint; or use multicast scouting on one LAN.
No bridge is needed: the vessels are found by their liveliness tokens.
"""



def register(sub: argparse._SubParsersAction) -> None:
    """Add the `fleet` command group."""
    from asvnav.cli import add_group

    fleet = add_group(sub, "fleet", "operate a fleet: status, model reload, live events; keys "
                      "and secure Zenoh configs")

    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("--run", required=True, metavar="RUN", help="run id")
        add_zenoh_args(p, modes=("peer", "client"))
        p.set_defaults(connect_timeout=10.0)  # an operator command: fail soon

    p = fleet.add_parser(
        "status", help="every vessel's status (model, swaps, decisions, fallbacks, ...)",
        description="Ask every vessel of RUN for its status and print one line per vessel. "
        "Waits until every expected vessel (--expect, plus every vessel whose liveliness "
        "token is seen) has answered, or until --wait runs out. Exit code 1 if a vessel did "
        "not answer (or none was found).",
        epilog=_ZENOH_NOTE + "\nexample:\n  asvnav fleet status --run trial1 "
        "--connect tcp/127.0.0.1:7447 --no-multicast-scouting --expect 7",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    common(p)
    p.add_argument("--wait", type=seconds, default=5.0, metavar="S",
                   help="seconds to wait for every answer (default 5)")
    p.add_argument("--expect", type=int_in(1, MAX_VESSELS), metavar="N",
                   help="vessels 0..N-1 must answer (default: those whose token is seen)")
    p.add_argument("--min-decisions", type=int_in(1, 2**31), default=None, metavar="D",
                   help="also wait (within --wait) until every vessel has made D decisions: "
                   "the episode is under way (a script's cue for a reload during it)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead")
    p.set_defaults(func=_status)

    p = fleet.add_parser(
        "reload", help="switch vessels to another model (control/reload)",
        description="Ask vessels to load, validate and swap in the model FILE (the path as "
        "the vessel's host sees it). Prints per vessel whether it was accepted or why it was "
        "refused; a refusing vessel keeps its old model. Exit code 1 unless all accepted "
        "(also when none was found).",
        epilog=_ZENOH_NOTE + "\nexample:\n  asvnav fleet reload --run trial1 --id all "
        "--model /srv/models/iqn-v2.onnx --connect tcp/127.0.0.1:7447",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    common(p)
    p.add_argument("--id", required=True, metavar="ID|all",
                   help="vessel id, comma-separated ids, or all (every vessel present)")
    p.add_argument("--model", required=True, metavar="FILE", help="the new ONNX model")
    p.add_argument("--wait", type=seconds, default=5.0, metavar="S",
                   help="seconds to wait for the vessels to be reachable (default 5)")
    p.add_argument("--timeout", type=seconds, default=30.0, metavar="S",
                   help="seconds to wait for each vessel's answer (default 30)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead")
    p.set_defaults(func=_reload)

    p = fleet.add_parser(
        "watch", help="print live events: joins, losses, swaps, fallbacks, interventions",
        description="Print events of RUN as they happen, one line each: vessels joining and "
        "lost (liveliness), model swaps (a new model id in a vessel's actions), fallbacks "
        "(a vessel holding on a non-finite observation or a failing policy), interventions "
        "(other action flags) and episode ends. Runs until Ctrl-C or --duration.",
        epilog=_ZENOH_NOTE, formatter_class=argparse.RawDescriptionHelpFormatter)
    common(p)
    p.add_argument("--duration", type=seconds, metavar="S", help="stop after S seconds")
    p.add_argument("--json", action="store_true", help="one JSON object per event")
    p.set_defaults(func=_watch)

    try:  # `asvnav fleet keys ...` (asvnav.fleet.keys, TLS certificates and configs)
        from asvnav.fleet.keys import add_keys_commands
    except ImportError:  # pragma: no cover - a tree without it
        return
    add_keys_commands(fleet)


def _positive(value: float, name: str) -> float:
    from asvnav.errors import UserError

    if not value > 0 or value != value:
        raise UserError(f"--{name} must be a positive number of seconds")
    return value


def _open(args: argparse.Namespace) -> Any:
    from asvnav.zenoh_session import open_session

    return open_session(config_from_args(args), args.connect_timeout)


def _fleet(session: Any, run: str) -> Any:
    from asvnav import protocol as P
    from asvnav.errors import UserError
    from asvnav.fleet import Fleet

    try:
        return Fleet(session, run)
    except P.ProtocolError as exc:
        raise UserError(str(exc)) from None


#: = asvnav.fleet.keys.MAX_VESSELS, the largest fleet (not imported: keys loads more).
MAX_VESSELS = 4096


def printable(text: object, limit: int) -> str:
    """Text from the network made safe to print (asvnav.errors.printable)."""
    from asvnav.errors import printable as escape

    return escape(text, limit)


def _cell(value: Any) -> str:
    """A table cell; texts from the network are escaped (no terminal escapes) and cut."""
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.1f}"
    return printable(value, 64)


def status_row(vid: int, body: dict[str, Any]) -> dict[str, Any]:
    """The fields `fleet status` reports, from one status reply (None: not reported)."""
    fallbacks = body.get("fallbacks")
    if fallbacks is None:  # the vessel's own HOLDs
        counts = [body.get(k) for k in ("nonfinite_obs", "policy_errors")]
        if all(isinstance(c, int) and not isinstance(c, bool) for c in counts):
            fallbacks = sum(cast(list[int], counts))
    return {"vessel": vid, "model_id": body.get("model_id"), "swaps": body.get("swaps"),
            "memory_resets": body.get("memory_resets"), "decisions": body.get("decisions"),
            "interventions": body.get("interventions"),
            "fallbacks": fallbacks, "host": body.get("host"), "uptime_s": body.get("uptime_s"),
            "policy": body.get("policy"), "last_error": body.get("last_error")}


def _decisions(body: dict[str, Any]) -> int:
    """A status reply's decision count (0 if it reports none that is an int)."""
    d = body.get("decisions")
    return d if isinstance(d, int) and not isinstance(d, bool) else 0


def _short_of(answers: dict[int, Any], expected: set[int], need: int) -> list[int]:
    """The expected vessels that have not answered, or not with `need` decisions."""
    return [v for v in sorted(expected) if v not in answers or answers[v].error is not None
            or answers[v].body is None or _decisions(answers[v].body) < need]


def _status(args: argparse.Namespace) -> int:
    from asvnav.errors import UserError

    wait = _positive(args.wait, "wait")
    if args.expect is not None and args.expect < 1:
        raise UserError("--expect must be at least 1")
    expect = set(range(args.expect)) if args.expect else set()
    session = _open(args)
    deadline = time.monotonic() + wait
    need = args.min_decisions
    try:
        fleet = _fleet(session, args.run)
        try:
            answers, expected = fleet.status(deadline, expect)
            while need is not None and _short_of(answers, expected, need) \
                    and time.monotonic() < deadline:
                time.sleep(0.1)  # ask again: the counts grow as the episode runs
                again, expected_now = fleet.status(deadline, expect)
                expected |= expected_now
                answers.update({v: a for v, a in again.items()  # a late round's timeouts
                                if a.error is None or v not in answers})  # keep the last
            present = fleet.present()
        finally:
            fleet.close()
    finally:
        session.close()
    rows = [status_row(v, a.body) for v, a in sorted(answers.items()) if a.body is not None
            and a.error is None]
    missing = []
    short = [] if need is None else [  # answered, but not yet with --min-decisions
        {"vessel": v, "decisions": _decisions(answers[v].body)}
        for v in _short_of(answers, expected, need)
        if v in answers and answers[v].error is None and answers[v].body is not None]
    for v in sorted(expected):
        a = answers.get(v)
        if a is not None and a.body is not None and a.error is None:
            continue
        why = (a.error if a is not None and a.error
               else "no liveliness token" if v not in present
               else f"no status reply within {wait:g} s")
        missing.append({"vessel": v, "reason": why})
    ok = bool(rows) and not missing and not short
    if args.json:
        print(json.dumps({"run": args.run, "ok": ok, "vessels": rows, "missing": missing,
                          **({} if need is None else {"short_of_decisions": short}),
                          "status": {str(v): a.body for v, a in sorted(answers.items())}}))
    else:
        header = ("vessel", "model", "swaps", "memory resets", "decisions", "fallbacks",
                  "interventions", "host", "uptime s")
        table = [header] + [
            (str(r["vessel"]), _cell(r["model_id"]), _cell(r["swaps"]),
             _cell(r["memory_resets"]), _cell(r["decisions"]), _cell(r["fallbacks"]),
             _cell(r["interventions"]), _cell(r["host"]), _cell(r["uptime_s"]))
            for r in rows]
        widths = [max(len(row[i]) for row in table) for i in range(len(header))]
        for row in table:
            print("  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip())
        if any(r["memory_resets"] is None or r["interventions"] is None for r in rows):
            print("('-': not reported by that vessel's runtime)")
        for m in missing:
            print(f"vessel {m['vessel']} did not answer: {printable(m['reason'], 300)}")
        for m in short:
            print(f"vessel {m['vessel']}: {m['decisions']} decision(s), fewer than {need} "
                  f"within {wait:g} s")
        if not rows and not missing:
            print(f"no vessel of run {args.run!r} found within {wait:g} s "
                  "(no liveliness token seen)")
        print(f"{len(rows)} of {len(expected)} vessels answered", file=sys.stderr)
    return 0 if ok else 1


def _parse_ids(text: str) -> list[int] | None:
    from asvnav.errors import UserError

    if text == "all":
        return None
    try:
        ids = [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise UserError(f"--id must be an integer, a comma-separated list or all, "
                        f"got {text!r}") from None
    if not ids or any(not 0 <= i <= 2**32 - 1 for i in ids):
        raise UserError(f"--id {text!r}: vessel ids are integers 0..4294967295")
    return ids


def _reload(args: argparse.Namespace) -> int:
    from asvnav.errors import UserError

    wait = _positive(args.wait, "wait")
    timeout = _positive(args.timeout, "timeout")
    ids = _parse_ids(args.id)
    if not args.model or "\x00" in args.model:
        raise UserError("--model must be a file path")
    session = _open(args)
    try:
        fleet = _fleet(session, args.run)
        try:
            if ids is None:
                ids = sorted(fleet.discover_all(time.monotonic() + wait))
            # none found is a failed reload (exit 1), as in `fleet status`
            answers = (fleet.reload(ids, args.model, time.monotonic() + wait, timeout)
                       if ids else {})
        finally:
            fleet.close()
    finally:
        session.close()
    results = []
    for v in sorted(answers):
        a = answers[v]
        body = a.body or {}
        accepted = a.error is None and body.get("ok") is True
        results.append({"vessel": v, "accepted": accepted,
                        "model_id": body.get("model_id"), "swapped": body.get("swapped"),
                        "error": None if accepted else (a.error or body.get("error")
                                                        or "refused without a reason")})
    ok = bool(results) and all(r["accepted"] for r in results)
    if args.json:
        print(json.dumps({"run": args.run, "model": args.model, "ok": ok,
                          "vessels": results}))
    else:
        for r in results:
            if r["accepted"]:
                what = "now deciding with" if r["swapped"] else "already deciding with"
                print(f"vessel {r['vessel']}: accepted, {what} model "
                      f"{printable(r['model_id'], 80)}")
            else:
                kept = f" (kept model {printable(r['model_id'], 80)})" if r["model_id"] else ""
                print(f"vessel {r['vessel']}: refused: {printable(r['error'], 300)}{kept}")
        if not results:
            print(f"no vessel of run {args.run!r} found within {wait:g} s "
                  "(no liveliness token seen)")
    return 0 if ok else 1


def _watch(args: argparse.Namespace) -> int:
    import threading

    from asvnav.fleet import FleetEvent

    if args.duration is not None:
        _positive(args.duration, "duration")
    session = _open(args)
    lock = threading.Lock()

    def show(ev: FleetEvent) -> None:
        with lock:
            if args.json:
                print(json.dumps(ev.as_dict()), flush=True)
            else:
                stamp = time.strftime("%H:%M:%S", time.localtime(ev.t))
                who = f"vessel {ev.vessel}" if ev.vessel is not None else "run"
                print(f"{stamp} {ev.kind:<12} {who}: {printable(ev.detail, 300)}",
                      flush=True)

    stop_event = threading.Event()
    try:
        fleet = _fleet(session, args.run)
        stop = fleet.watch(show)
        try:
            fleet.discover(time.monotonic() + 1.0)
            if not args.json:
                print(f"watching run {args.run} (Ctrl-C to stop)", file=sys.stderr, flush=True)
            stop_event.wait(args.duration)  # None: until Ctrl-C
        except KeyboardInterrupt:
            pass
        finally:
            stop()
            fleet.close()
    finally:
        session.close()
    return 0
