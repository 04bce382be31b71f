"""`asvnav sim run`: the simulator as a Zenoh node (or with in-process policies), logged to MCAP.

    asvnav sim run --scenario paper:obstacles:450 --run trial1 --listen tcp/0.0.0.0:7447
    asvnav vessel --run trial1 --id 0 --policy apf --connect tcp/<bridge-host>:7447  # x n

The bridge waits for vessels 0..n-1 (liveliness), runs the episode in lockstep or realtime
mode, publishes the end-of-episode message and writes out/<RUN>.mcap. With --policy the same
loop runs with in-process policies and no Zenoh at all.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import signal
import socket
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

from asvnav.argtypes import non_negative_int, output_file, positive_int, seconds
from asvnav.errors import UserError
from asvnav.paths import check_output_file
from asvnav.sim_bridge.interrupt import INTERRUPTED, raise_if_interrupted

log = logging.getLogger(__name__)

ZENOH_MODES = ("peer", "client", "router")
#: How long a starting bridge asks the network for another bridge of its run (s).
CLAIM_TIMEOUT = 1.0


class RunTaken(UserError):
    """Another bridge holds the run id (its liveliness token is on the network)."""


def claim_run(session: Any, run: str, timeout: float = CLAIM_TIMEOUT) -> Any:
    """Hold the run: declare the liveliness token ``asvnav/<run>/bridge`` unless another
    bridge already holds it (then raise RunTaken, a one-line UserError).

    Returns the token (undeclare it at the end). Two bridges that start within the same
    moment, or that cannot reach each other, cannot tell; any other second bridge can.
    """
    from asvnav import protocol as P

    key = P.bridge_key(run)
    held = False
    for reply in session.liveliness().get(key, timeout=timeout):
        if reply.ok is not None:
            held = True
    if held:
        raise RunTaken(f"run {run} is already running on this network (another bridge holds "
                       f"{key}); choose another --run")
    return session.liveliness().declare_token(key)


def add_bridge_zenoh_args(parser: argparse.ArgumentParser) -> None:
    """Zenoh options of the bridge: those of `asvnav vessel`, with --zenoh-mode for --mode.

    (`--mode` of `sim run` is the stepping mode, lockstep or realtime.)
    """
    from asvnav.zenoh_session import add_zenoh_args

    add_zenoh_args(parser, modes=ZENOH_MODES)


def zenoh_config(args: argparse.Namespace) -> Any:
    """The zenoh.Config described by `add_bridge_zenoh_args`' options."""
    from asvnav.zenoh_session import config_from_args

    return config_from_args(args)


def register_sim_run(sub: argparse._SubParsersAction) -> None:
    """Add `asvnav sim run` to the `sim` group's subparsers."""
    p = sub.add_parser(
        "run", help="run an episode: the simulator as a Zenoh node, logged to MCAP",
        description="Run one episode of a scenario. Vessels 0..n-1 (scenario order, = "
        "`asvnav vessel --id`) are found through their liveliness tokens under asvnav/<RUN>/; "
        "the run starts when all are present. Each step the bridge publishes every active "
        "vessel's observation and applies the actions that come back; a missing action gets "
        "the safe HOLD action (4) and an event. lockstep: wait for every vessel up to "
        "--action-timeout (as fast as the slowest vessel). realtime: fixed --period, the "
        "action received within the period is used. Everything is written to an MCAP file "
        "(`asvnav replay` reads it). With --policy, in-process policies decide instead "
        "(no Zenoh).",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="examples:\n"
        "  asvnav sim run --scenario paper:obstacles:450 --run t1 --listen tcp/0.0.0.0:7447\n"
        "  asvnav sim run --level 2 --seed 7 --obstacles --policy apf --out out/apf.mcap\n")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--scenario", metavar="FILE[:INDEX]",
                     help="scenario file (or paper:obstacles / paper:no-obstacles), "
                     "optionally with :INDEX")
    src.add_argument("--level", type=int, choices=range(5),
                     help="generate a scenario of paper evaluation level L (with --seed)")
    p.add_argument("--seed", type=non_negative_int, default=0,
                   help="seed of the generated scenario")
    p.add_argument("--obstacles", action="store_true", help="with --level: add obstacles")
    p.add_argument("--run", default=None, metavar="RUN",
                   help="run id (key space asvnav/<RUN>/; default run-<time>-<pid>)")
    p.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep",
                   help="stepping mode (default lockstep)")
    p.add_argument("--period", type=seconds, default=0.5,
                   help="realtime step period in seconds (default 0.5)")
    who = p.add_mutually_exclusive_group()
    who.add_argument("--vessels-external", action="store_true",
                     help="vessels are `asvnav vessel` processes over Zenoh (the default)")
    who.add_argument("--policy", default=None,
                     help="decide in process with this policy instead (apf, rvo, iqn, ...)")
    p.add_argument("--model", default=None, help="ONNX model for a learned --policy")
    p.add_argument("--risk", default=None, help="IQN --policy: greedy, adaptive or phi")
    p.add_argument("--taus", choices=("random", "grid"), default=None,
                   help="IQN --policy quantile fractions")
    from asvnav.policies.commands import add_shield_args

    add_shield_args(p, "with --policy; external vessels set their own on `asvnav vessel`")
    p.add_argument("--action-timeout", type=seconds, default=2.0, metavar="S",
                   help="lockstep: seconds to wait for a step's actions (default 2)")
    p.add_argument("--start-timeout", type=seconds, default=30.0, metavar="S",
                   help="seconds to wait for every vessel to appear (default 30)")
    p.add_argument("--time-limit", type=positive_int, default=360,
                   help="steps of 0.5 s (default 360)")
    p.add_argument("--out", default=None, type=output_file(".mcap"),
                   help="MCAP file (default out/<RUN>.mcap)")
    p.add_argument("--flush-every", type=positive_int, default=10,
                   help="steps per MCAP chunk written to disk (default 10)")
    add_log_args(p)
    p.add_argument("--json", action="store_true",
                   help="print the episode record as one JSON line on stdout (the summary "
                   "then goes to stderr)")
    add_exit_code_arg(p)
    add_bridge_zenoh_args(p)
    p.set_defaults(func=cmd_sim_run)


def add_log_args(p: argparse.ArgumentParser) -> None:
    """--overwrite, --foxglove and --no-progress (shared by `sim run` and `demo`)."""
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bar of the steps (it is drawn only on a terminal)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing MCAP file (default: refuse to start)")
    p.add_argument("--foxglove", metavar="[HOST:]PORT", default=None,
                   help="also serve the run live over Foxglove's WebSocket protocol while it "
                   "records (host default 127.0.0.1; needs pip install 'asvnav[live]')")


def start_live_view(spec: str | None) -> Any:
    """The LiveServer of --foxglove (None without it); a one-line UserError if it fails."""
    if spec is None:
        return None
    from asvnav.sim_bridge.foxglove import LiveError, start_live
    from asvnav.sim_bridge.recorder import live_channels

    try:
        return start_live(spec, live_channels())
    except LiveError as exc:
        raise UserError(str(exc)) from None


def add_exit_code_arg(parser: argparse.ArgumentParser) -> None:
    """--exit-code, shared by `sim run` and `demo`."""
    parser.add_argument("--exit-code", action="store_true",
                        help="exit with status 1 if the episode failed (not every vessel "
                        "reached its goal), for scripts; 0 otherwise")


def default_run_id() -> str:
    """run-<yymmdd-hhmmss>-<pid>: unique enough on one host, valid as a run id."""
    return f"run-{time.strftime('%y%m%d-%H%M%S')}-{os.getpid() % 100000}"


def load_run_scenario(args: argparse.Namespace) -> tuple[Any, int, str]:
    """(scenario, index, spec) from --scenario or --level/--seed/--obstacles."""
    from asvnav.sim.files import load_scenario, split_index
    from asvnav.sim.scenario import ScenarioError

    if args.scenario is not None:
        try:
            sc = load_scenario(args.scenario)
        except ScenarioError as exc:
            raise UserError(str(exc)) from None
        _, idx = split_index(args.scenario)
        return sc, int(idx or 0), args.scenario
    import numpy as np

    from asvnav.sim.generate import GenerationError, eval_level_stage, generate_scenario

    st = eval_level_stage(args.level, args.obstacles)
    try:
        sc = generate_scenario(np.random.default_rng(args.seed), st.n_vessels, st.n_cores,
                               st.n_obstacles, st.min_start_goal, level=args.level)
    except (GenerationError, ValueError) as exc:
        raise UserError(str(exc)) from None
    spec = f"level {args.level}{' obstacles' if args.obstacles else ''} seed {args.seed}"
    sc.name = sc.name or f"level{args.level}{'-obstacles' if args.obstacles else ''}-" \
                         f"seed{args.seed}"
    return sc, 0, spec


def _text(value: Any) -> Any:
    """A text from the network made printable and short; other values as they are."""
    from asvnav import protocol as P

    return P.printable(value, 300) if isinstance(value, str) else value


#: The most of one vessel's status reply (JSON characters) that the log keeps whole; a
#: vessel's own reply is a few kB (its model's metadata, 20 warnings of 300 characters).
MAX_STATUS_LOGGED = 64 * 1024
#: Model metadata entries kept per vessel, and characters per value.
MAX_META_ENTRIES, MAX_META_VALUE = 64, 4096


def vessel_meta_from_status(st: Any) -> dict[str, Any]:
    """What the log keeps of a vessel's status reply (decoded JSON from the network): texts
    printable and short, a pid only if it is one, the model metadata only as text to text,
    and the whole reply only up to MAX_STATUS_LOGGED characters (else a note of its size)."""
    from asvnav import protocol as P

    st = st if isinstance(st, dict) else {}
    pid = st.get("pid")
    meta = st.get("model_metadata")
    if not isinstance(meta, dict) or not all(isinstance(k, str) and isinstance(v, str)
                                             for k, v in meta.items()):
        meta = {}
    try:
        size = len(json.dumps(st))
    except (ValueError, TypeError, RecursionError):
        size = -1
    def text(key: str) -> str | None:  # a text field that is not a text is not kept
        value = st.get(key)
        return P.printable(value, 300) if isinstance(value, str) else None

    return {"model_id": text("model_id") or "", "policy": text("policy"),
            "host": text("host"),
            "pid": pid if type(pid) is int and 0 < pid < 2**31 else None,
            "model_path": text("model_path"),
            "model_metadata": {P.printable(k, 100): P.printable(v, MAX_META_VALUE)
                               for k, v in list(meta.items())[:MAX_META_ENTRIES]},
            "status": st if 0 <= size <= MAX_STATUS_LOGGED else
            {"dropped": f"a status reply of {size if size >= 0 else 'unknown'} characters"}}


@dataclass
class BridgeOptions:
    """Everything a bridge run needs besides the scenario (CLI-independent)."""

    run: str
    out: Path | None
    mode: str = "lockstep"
    time_limit: int = 360
    action_timeout: float = 2.0
    start_timeout: float = 30.0
    period: float = 0.5
    flush_every: int = 10
    policy: str | None = None
    policy_params: dict[str, Any] = field(default_factory=dict)
    index: int = 0
    scenario_spec: str = ""
    zenoh: dict[str, Any] = field(default_factory=dict)
    """Resolved Zenoh options, for the record only."""
    overwrite: bool = False
    """Replace an existing log file (otherwise the run refuses to start)."""
    live: Any = None
    """A recorder LiveSink (asvnav.sim_bridge.foxglove.LiveServer) or None."""
    progress: bool = False
    """A progress bar of the episode's steps on stderr (drawn only if it is a terminal)."""
    argv: list[str] | None = None
    """The command line, for the record (None: this process's `sys.argv`)."""

    def config(self) -> dict[str, Any]:
        """The resolved configuration written to the MCAP file."""
        return {"run": self.run, "mode": self.mode, "time_limit": self.time_limit,
                "action_timeout": self.action_timeout, "start_timeout": self.start_timeout,
                "period": self.period, "flush_every": self.flush_every,
                "vessels": "in-process" if self.policy else "external",
                "policy": self.policy, "policy_params": self.policy_params,
                "scenario": self.scenario_spec, "index": self.index, "zenoh": self.zenoh,
                "bridge_host": socket.gethostname(),
                "argv": sys.argv if self.argv is None else self.argv}


def run_bridge(scenario: Any, opts: BridgeOptions, session: Any = None,
               abort: Callable[[], str | None] | None = None) -> Any:
    """Run one episode; returns the engine's EpisodeResult.

    session: an open zenoh.Session for external vessels (None with opts.policy); abort:
    polled while waiting for the vessels (see ZenohVessels.wait_ready). Raises
    StartTimeout if vessels are missing. The MCAP file is finished even on an exception
    (then without the episode record).
    """
    from tqdm import tqdm
    from tqdm.contrib.logging import logging_redirect_tqdm

    from asvnav.sim_bridge.engine import PolicySource, run_episode
    from asvnav.sim_bridge.recorder import RecorderError, RunRecorder

    if opts.out is not None and not opts.overwrite and os.path.lexists(opts.out):
        # early, before waiting for vessels; the recorder's exclusive create is the guarantee
        raise UserError(f"{opts.out} exists: refusing to overwrite a run log (use "
                        "--overwrite, or another --out/--run)")
    source: Any
    vessels = None
    token: Any = None
    vessel_meta: dict[int, dict[str, Any]] = {}
    if opts.policy is not None:
        from asvnav.policies.base import make_policy

        try:
            policy = make_policy(opts.policy, **opts.policy_params)
        except (ValueError, OSError, ImportError) as exc:
            raise UserError(f"cannot create policy {opts.policy!r}: {exc}") from None
        source = PolicySource(policy, episode_index=opts.index)
        for i in range(scenario.n_vessels):
            vessel_meta[i] = {"model_id": source.model_id, "policy": opts.policy,
                              "host": socket.gethostname(), "in_process": True}
    else:
        from asvnav.sim_bridge.zenoh_vessels import ZenohVessels

        if session is None:
            raise ValueError("external vessels need a zenoh session")
        token = claim_run(session, opts.run)
        try:
            # the episode number is the scenario index: the vessels key their quantile
            # draws by it, as PolicySource does in process
            vessels = ZenohVessels(session, opts.run, scenario.n_vessels, episode=opts.index)
        except BaseException:
            token.undeclare()
            raise
        source = vessels
        log.info("run %s: waiting for vessels 0..%d", opts.run, scenario.n_vessels - 1)
        try:
            def checked_abort() -> str | None:
                raise_if_interrupted()
                return abort() if abort is not None else None

            vessels.wait_ready(opts.start_timeout, checked_abort)
        except BaseException:
            vessels.close()
            token.undeclare()
            raise
        status = vessels.query_status()
        for i in range(scenario.n_vessels):
            # what the vessels say about themselves is logged, and printed by `replay`
            vessel_meta[i] = vessel_meta_from_status(status.get(i, {}))
    recorder = None
    if opts.out is not None:
        try:
            recorder = RunRecorder(opts.out, scenario, opts.config(),
                                   flush_every=opts.flush_every,
                                   step_seconds=scenario.vessel_params(0).dt
                                   * scenario.vessel_params(0).n_sub,
                                   overwrite=opts.overwrite, live=opts.live)
            recorder.start(vessel_meta)
        except RecorderError as exc:
            if vessels is not None:
                vessels.close()
            raise UserError(str(exc)) from None
    bar: Any = None

    def on_step(step: int, active: int) -> None:
        bar.update(step - bar.n)
        bar.set_postfix_str(f"{active}/{scenario.n_vessels} vessels under way", refresh=False)

    try:
        bar = tqdm(total=opts.time_limit, unit="step", desc=opts.run[:40], leave=False,
                   disable=None if opts.progress else True)  # None: only on a terminal
        with contextlib.nullcontext() if bar.disable else logging_redirect_tqdm():
            result = run_episode(scenario, source, recorder, mode=opts.mode,
                                 time_limit=opts.time_limit,
                                 action_timeout=opts.action_timeout, period=opts.period,
                                 index=opts.index, on_step=on_step)
    except BaseException as exc:
        if recorder is not None:  # SIGINT/SIGTERM arrive as KeyboardInterrupt: finish the file
            recorder.close("interrupted (signal)" if isinstance(exc, KeyboardInterrupt)
                           else f"{type(exc).__name__}: {exc}"[:200])
        if vessels is not None:
            try:
                vessels.end("aborted", {})
            except Exception as exc:  # the session may be gone already
                log.debug("could not publish the episode end: %s", exc)
        raise
    finally:
        if vessels is not None:
            vessels.close()
        if token is not None:
            token.undeclare()
        if bar is not None:
            with contextlib.suppress(Exception):  # a terminal gone: nothing to clear
                bar.close()
    return result


@contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Turn SIGINT, SIGTERM and SIGHUP into KeyboardInterrupt while inside (main thread
    only), so that `finally` clauses (closing the log, stopping child processes) run for
    them too. The interrupt is also remembered (asvnav.sim_bridge.interrupt): one raised
    where Python swallows exceptions (a `__del__`, a weakref callback) still stops the run
    at its next step."""
    def handler(signum: int, frame: FrameType | None) -> None:
        INTERRUPTED.set()
        raise KeyboardInterrupt

    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    INTERRUPTED.clear()
    old = {sig: signal.signal(sig, handler)
           for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    try:
        yield
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)
        INTERRUPTED.clear()  # remembered only inside: later runs in this process start clean


def format_result(result: Any, scenario: Any) -> str:
    """A few lines: per-vessel outcome, time, energy; the episode outcome."""
    rec = result.record
    lines = [f"{scenario.name}: {scenario.n_vessels} vessels, {result.steps} steps, "
             f"{result.fallbacks} fallback action(s)"]
    for i, v in enumerate(rec["vessels"]):
        lines.append(f"  vessel {i}: {v['outcome']:<9} time {v['time']:6.1f} s  "
                     f"energy {v['energy']:6.1f}")
    lines.append(f"episode {'succeeded' if rec['success'] else 'failed'}")
    return "\n".join(lines)


def command_line(args: argparse.Namespace) -> list[str] | None:
    """["asvnav", *the arguments given to asvnav.cli.main] (None outside it)."""
    given = getattr(args, "_argv", None)
    return None if given is None else ["asvnav", *given]


def cmd_sim_run(args: argparse.Namespace) -> int:
    """Entry point of `asvnav sim run`."""
    from asvnav import protocol as P
    from asvnav.zenoh_session import config_file_from_args

    scenario, index, spec = load_run_scenario(args)
    run = args.run or default_run_id()
    try:
        P.validate_run_id(run)
    except P.ProtocolError as exc:
        raise UserError(str(exc)) from None
    from asvnav.policies.commands import policy_params, shield_options, shielded_policy

    if args.policy is None and (args.model or args.risk or args.taus):
        raise UserError("--model/--risk/--taus go with --policy")
    if args.policy is None and shield_options(args):
        raise UserError(f"{', '.join(shield_options(args))}: only with --policy (an "
                        "external vessel's safety layer is set on its own `asvnav vessel`)")
    params: dict[str, Any] = {}
    if args.policy:
        args.policy, params = shielded_policy(args, args.policy,
                                              policy_params(args, args.policy))
    out = Path(args.out) if args.out else check_output_file(Path("out") / f"{run}.mcap")
    opts = BridgeOptions(
        run=run, out=out, mode=args.mode, time_limit=args.time_limit,
        action_timeout=args.action_timeout, start_timeout=args.start_timeout,
        period=args.period, flush_every=args.flush_every, policy=args.policy,
        policy_params=params, index=index, scenario_spec=spec,
        zenoh={}, overwrite=args.overwrite, progress=not args.no_progress,
        argv=command_line(args))
    config = None
    if args.policy is None:
        from asvnav.zenoh_session import effective_settings

        config = zenoh_config(args)
        opts.zenoh = {"config": config_file_from_args(args),
                      **effective_settings(config)}
    session = None
    try:
        with sigterm_as_interrupt():
            opts.live = start_live_view(args.foxglove)
            if config is not None:
                from asvnav.zenoh_session import open_session

                session = open_session(config, getattr(args, "connect_timeout", None))
                print(f"run {run}: waiting for {scenario.n_vessels} vessel(s) "
                      f"(asvnav vessel --run {run} --id 0..{scenario.n_vessels - 1})",
                      file=sys.stderr, flush=True)
            from asvnav.sim_bridge.engine import StartTimeout

            try:
                result = run_bridge(scenario, opts, session)
            except StartTimeout as exc:
                raise UserError(str(exc)) from None
    finally:
        if session is not None:
            session.close()
        if opts.live is not None:
            opts.live.close()
    # the summary goes to stdout, unless stdout carries the JSON record
    print(format_result(result, scenario), file=sys.stderr if args.json else sys.stdout)
    print(f"wrote {out}", file=sys.stderr if args.json else sys.stdout)
    if args.json:
        print(json.dumps(result.record))
    return 1 if args.exit_code and not result.record["success"] else 0
