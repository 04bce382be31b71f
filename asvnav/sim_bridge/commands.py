"""`asvnav demo` and `asvnav replay`, and `asvnav sim run` (asvnav.sim_bridge.run) added to the
core's `sim` group through `extend_group`."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from asvnav.argtypes import output_file, playback_speed, positive_int, seconds
from asvnav.errors import UserError


def register(sub: argparse._SubParsersAction) -> None:
    """Add the `demo` and `replay` commands."""
    p = sub.add_parser(
        "demo", help="a bridge and one vessel process per vessel on loopback: run, log, draw",
        description="Start the simulator bridge and one `asvnav vessel` process per vessel on "
        "loopback Zenoh, run one episode of a paper evaluation scenario (default: level 4 of "
        "the obstacle set, 7 vessels), write the MCAP log and a PNG of the trajectories and "
        "print the summary. The vessels run adaptive-iqn+shield on the shipped model "
        "iqn.onnx if it exists, APF otherwise. Every process started is stopped at the "
        "end, also on Ctrl-C.")
    p.add_argument("--scenario", default="paper:obstacles:450",
                   help="scenario FILE[:INDEX] (default paper:obstacles:450)")
    p.add_argument("--policy", default=None,
                   help="vessel policy (default adaptive-iqn+shield with the shipped iqn.onnx, "
                   "else apf)")
    p.add_argument("--model", default=None, help="ONNX model for a learned policy")
    from asvnav.policies.commands import add_shield_args

    add_shield_args(p, "passed on to every vessel")
    p.add_argument("--time-limit", type=positive_int, default=360,
                   help="steps of 0.5 s (default 360)")
    p.add_argument("--out", default="out/demo.png", type=output_file(".png"),
                   help="PNG to write (default out/demo.png); the MCAP file goes next to it")
    p.add_argument("--start-timeout", type=seconds, default=60.0,
                   help="seconds to wait for the vessel processes (default 60)")
    p.add_argument("--mode", choices=["lockstep", "realtime"], default="lockstep",
                   help="lockstep: as fast as the vessels answer (default); realtime: one "
                   "step every 0.5 s, as on the water")
    p.add_argument("--fleet", metavar="DIR", default=None,
                   help="run secured: mutual TLS and access control with the configs of a "
                   "fleet folder made by `asvnav fleet keys` (DIR/bridge and DIR/vessel-<i> "
                   "for every vessel; endpoints are replaced by a free loopback port)")
    from asvnav.sim_bridge.run import add_exit_code_arg, add_log_args

    add_log_args(p)
    add_exit_code_arg(p)
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser(
        "replay", help="read a run's MCAP log: summary, JSON record, verification, drawing",
        description="Read an MCAP file written by `asvnav sim run` (a cut or damaged file is "
        "read as far as it goes: undecodable messages and unreadable records are skipped, "
        "counted and reported). --summary prints the outcome, time and "
        "energy per vessel, the events and latency statistics; --json prints the episode as "
        "one JSON record shaped like an entry of `asvnav evaluate`'s episodes; --verify "
        "re-simulates the logged scenario with the logged actions and checks every logged "
        "state bit for bit (exit 1 at the first difference, naming step and vessel, or "
        "when the log is damaged, incomplete or has nothing to check); "
        "--render draws the trajectories over the current field (.png) or animates the "
        "episode (.gif). Without options: --summary.")
    p.add_argument("file", metavar="RUN.mcap")
    p.add_argument("--verify", action="store_true", help="re-simulate and compare states")
    p.add_argument("--render", metavar="OUT.png|OUT.gif", default=None,
                   type=output_file(".png", ".gif"),
                   help="draw the trajectories (.png) or animate the episode (.gif)")
    p.add_argument("--summary", action="store_true", help="print the summary")
    p.add_argument("--json", action="store_true", help="print the episode record as JSON")
    p.add_argument("--repair", metavar="OUT.mcap", default=None, type=output_file(".mcap"),
                   help="write everything recoverable of a damaged or interrupted log to "
                   "OUT.mcap as a complete, indexed MCAP file (any MCAP reader opens it)")
    p.add_argument("--foxglove", metavar="[HOST:]PORT", default=None,
                   help="serve the log over Foxglove's WebSocket protocol with the live "
                   "view's layout (host default 127.0.0.1; needs 'asvnav[live]'); plays it "
                   "once at --speed when the first client subscribes")
    p.add_argument("--speed", type=playback_speed, default=1.0,
                   help="with --foxglove: playback speed, 0.01 to 1000 (default 1: real time)")
    p.set_defaults(func=cmd_replay)


def extend_group(group: str, sub: argparse._SubParsersAction) -> None:
    """Add the bridge's subcommands to another module's command group: `sim run`."""
    if group == "sim":
        from asvnav.sim_bridge.run import register_sim_run

        register_sim_run(sub)


def cmd_replay(args: argparse.Namespace) -> int:
    """Entry point of `asvnav replay`."""
    from asvnav.sim.scenario import ScenarioError
    from asvnav.sim_bridge.replay import (
        RunLogError,
        episode_from_log,
        model_timeline,
        read_run,
        render_gif,
        render_png,
        summary_text,
        verify,
    )

    if args.repair:
        from asvnav.sim_bridge.replay import repair

        try:
            fixed = repair(args.file, args.repair)
        except RunLogError as exc:
            raise UserError(str(exc)) from None
        print(f"repaired {args.file} -> {args.repair}: {fixed.messages} messages on "
              f"{fixed.channels} channels, {fixed.metadata} metadata, {fixed.attachments} "
              f"attachments" + (f", {fixed.dropped} message(s) without a channel dropped"
                                if fixed.dropped else "")
              + (f" ({fixed.damage})" if fixed.damage else " (the source was intact)"),
              file=sys.stderr)
        if not (args.summary or args.verify or args.render or args.json or args.foxglove):
            return 0
    try:
        run = read_run(args.file)
        record = episode_from_log(run)
    except (RunLogError, ScenarioError) as exc:
        raise UserError(str(exc)) from None
    if run.truncated:
        print(f"warning: {args.file} is truncated ({run.error}); read {run.messages} messages "
              f"up to step {run.last_step}", file=sys.stderr)
    rc = 0
    if args.summary or not (args.verify or args.render or args.json or args.repair
                            or args.foxglove):
        print(summary_text(run, record), file=sys.stderr if args.json else sys.stdout)
    if args.verify:
        rep = verify(run)
        print(("verify: ok, " if rep.ok else "verify: MISMATCH at ") + rep.message,
              file=sys.stderr if args.json else sys.stdout)
        rc = 0 if rep.ok else 1
    if args.render:
        out = Path(args.render)
        # --render is checked to end with .png or .gif
        path = render_gif(run, out) if out.suffix.lower() == ".gif" else render_png(run, out)
        print(f"wrote {path}", file=sys.stderr if args.json else sys.stdout)
    if args.foxglove:
        from asvnav.sim_bridge.foxglove import LiveError, start_live
        from asvnav.sim_bridge.replay import serve_log

        def start(channels: dict[str, tuple[str, bytes]]) -> Any:
            try:
                return start_live(args.foxglove, channels)
            except LiveError as exc:
                raise UserError(str(exc)) from None

        try:
            n = serve_log(args.file, start, speed=args.speed)
        except RunLogError as exc:
            raise UserError(str(exc)) from None
        print(f"foxglove: sent {n} messages", file=sys.stderr)
    if args.json:
        from asvnav.sim_bridge.replay import event_counts

        # the evaluate-shaped record, plus the events per kind and vessel and each
        # vessel's model timeline
        timeline = {str(i): e for i, e in sorted(model_timeline(run).items())}
        print(json.dumps({**record, "events": event_counts(run), "model_timeline": timeline}))
    return rc


#: The demo's default policy: the shipped IQN with adaptive risk behind the safety layer.
DEMO_POLICY = "adaptive-iqn+shield"


def explain_failure(record: dict[str, Any]) -> str | None:
    """One line on why an episode failed (which vessels hit what, or ran out of time, and
    when), or None if it succeeded."""
    if record.get("success"):
        return None
    parts = []
    for i, v in enumerate(record["vessels"]):
        t = f"at {v['time']:.1f} s (step {v['steps']})"
        if v["outcome"] == "collision":
            what = {"obstacle": "an obstacle", "vessel": "another vessel",
                    "both": "an obstacle and another vessel"}.get(
                        v.get("collision_with", ""), "something")
            parts.append(f"vessel {i} hit {what} {t}")
        elif v["outcome"] != "goal":
            parts.append(f"vessel {i} did not reach its goal in time ({v['outcome']})")
    return "episode failed: " + "; ".join(parts)


def _demo_policy(args: argparse.Namespace) -> tuple[str, str | None, list[str]]:
    """(policy name, model file or None, the vessels' --shield-* options)."""
    from asvnav.policies.commands import shield_argv, shielded_policy

    policy, model = _demo_base_policy(args)
    policy, params = shielded_policy(args, policy, {})
    if params:  # checked here, before any vessel starts with them
        from asvnav.policies.shield import ShieldedPolicy, split_shield_params

        try:
            ShieldedPolicy(None, **split_shield_params(params)[1])
        except ValueError as exc:  # a bad value (a bad current model file: UserError)
            raise UserError(str(exc)) from None
    return policy, model, shield_argv(params)


def _demo_base_policy(args: argparse.Namespace) -> tuple[str, str | None]:
    from asvnav.policies.commands import policy_params
    from asvnav.policies.learned import DEFAULT_MODELS

    if args.policy is not None:
        from asvnav.policies.base import VESSEL_POLICIES  # what `asvnav vessel` runs

        policy_params(args, args.policy)  # checks the name and --model (exists, fits)
        if args.policy not in VESSEL_POLICIES:
            raise UserError(f"--policy {args.policy}: not one a vessel process runs (one "
                            f"of {', '.join(VESSEL_POLICIES)})")
        return args.policy, args.model
    if args.model is not None:  # a model named by the user must exist: no silent fallback
        policy_params(args, DEMO_POLICY)
        return DEMO_POLICY, args.model
    model = DEFAULT_MODELS["iqn"]
    if model.is_file():
        return DEMO_POLICY, str(model)
    print(f"note: {model} not found: the demo's vessels use APF", file=sys.stderr)
    return "apf", None


def cmd_demo(args: argparse.Namespace) -> int:
    """Entry point of `asvnav demo`: bridge in this process, vessels as child processes."""
    import os

    from asvnav.sim.files import load_scenario, split_index
    from asvnav.sim.scenario import ScenarioError
    from asvnav.sim_bridge.engine import StartTimeout
    from asvnav.sim_bridge.processes import VesselFleet, free_tcp_port, vessel_command
    from asvnav.sim_bridge.replay import read_run, summary_text
    from asvnav.sim_bridge.run import (
        BridgeOptions,
        command_line,
        run_bridge,
        sigterm_as_interrupt,
        start_live_view,
    )
    from asvnav.zenoh_session import build_config, effective_settings, open_session

    try:
        sc = load_scenario(args.scenario)
    except ScenarioError as exc:
        raise UserError(str(exc)) from None
    policy, model, shield = _demo_policy(args)
    png = Path(args.out)
    mcap = png.with_suffix(".mcap")
    port = free_tcp_port()
    endpoint = f"{'tls' if args.fleet else 'tcp'}/127.0.0.1:{port}"
    bridge_file, vessel_files = _demo_fleet_configs(args.fleet, sc.n_vessels)
    if mcap.exists() and not args.overwrite:  # before any process starts
        raise UserError(f"{mcap} exists: refusing to overwrite a run log (use --overwrite, "
                        "or another --out)")
    run = f"demo-{os.getpid()}"
    print(f"{sc.name}: {sc.n_vessels} vessels, {sc.n_cores} vortices, {sc.n_obstacles} "
          f"obstacles; policy {policy}{f' ({model})' if model else ''}; run {run} on {endpoint}",
          flush=True)
    opts = BridgeOptions(run=run, out=mcap, time_limit=args.time_limit, mode=args.mode,
                         start_timeout=args.start_timeout, action_timeout=5.0,
                         index=int(split_index(args.scenario)[1] or 0),
                         scenario_spec=args.scenario, overwrite=args.overwrite,
                         zenoh={}, progress=not args.no_progress,
                         argv=command_line(args))
    t0 = time.perf_counter()
    fleet = VesselFleet(log_dir=png.parent / f"{png.stem}-logs")
    session: Any = None
    with sigterm_as_interrupt():
        try:
            opts.live = start_live_view(args.foxglove)
            config = build_config(bridge_file, mode=None if bridge_file else "peer",
                                  listen=[endpoint], multicast_scouting=False)
            opts.zenoh = effective_settings(config)
            session = open_session(config)
            # the demo is self-contained on loopback: the vessels ignore a ZENOH_CONFIG
            child_env = {k: v for k, v in os.environ.items() if k != "ZENOH_CONFIG"}
            for i in range(sc.n_vessels):
                extra = ["--zenoh-config", vessel_files[i]] if vessel_files else []
                extra += shield
                fleet.start(f"vessel{i}", vessel_command(i, run, policy, [endpoint], model,
                                                         extra), env=child_env)

            def abort() -> str | None:
                dead = fleet.dead()
                if not dead:
                    return None
                name, rc = sorted(dead.items())[0]
                return f"{name} exited with code {rc} before the run started:\n" + \
                    fleet.log_tail(name)

            try:
                result = run_bridge(sc, opts, session, abort=abort)
            except StartTimeout as exc:
                raise UserError(str(exc)) from None
            except RuntimeError as exc:  # abort(): a vessel's log tail, its lines kept
                err = UserError(str(exc))
                err.multiline = True
                raise err from None
        finally:
            fleet.stop()
            if session is not None:
                session.close()
            if opts.live is not None:
                opts.live.close()
    wall = time.perf_counter() - t0
    log_ = read_run(mcap)
    print(summary_text(log_, result.record))
    reached = sum(v["outcome"] == "goal" for v in result.record["vessels"])
    out = _draw_if_possible(log_, png)
    print(f"{result.steps} steps in {wall:.1f} s (processes included); {reached}/{sc.n_vessels} "
          f"vessels reached their goal")
    if policy.endswith("+shield"):
        print(f"safety layer: {result.interventions} of "
              f"{sum(v['steps'] for v in result.record['vessels'])} decisions changed")
    why = explain_failure(result.record)
    if why:
        print(why)
    print(f"wrote {mcap}" + (f" and {out}" if out is not None else ""))
    return 1 if args.exit_code and not result.record["success"] else 0


def _demo_fleet_configs(fleet: str | None, n_vessels: int) -> tuple[str | None, list[str]]:
    """The Zenoh config files of `asvnav demo --fleet DIR`: the bridge's and one per vessel."""
    if fleet is None:
        return None, []
    root = Path(fleet)
    files = [root / "bridge" / "zenoh.json5"]
    files += [root / f"vessel-{i}" / "zenoh.json5" for i in range(n_vessels)]
    missing = [str(f.parent.name) for f in files if not f.is_file()]
    if missing:
        raise UserError(f"--fleet {fleet} has no config for {', '.join(missing)}: issue them "
                        f"with `asvnav fleet keys issue {fleet} --role bridge|vessel ...`")
    return str(files[0]), [str(f) for f in files[1:]]


def _draw_if_possible(log_: Any, png: Path) -> Path | None:
    """The demo's PNG, or None with a note if matplotlib is missing (a lean vessel-host
    install): the run and its log are what matter, the drawing can be made later with
    `asvnav replay LOG --render OUT.png` where matplotlib is."""
    import importlib.util

    from asvnav.sim_bridge.replay import render_png

    if importlib.util.find_spec("matplotlib") is None:
        print("note: no PNG drawn: matplotlib is not installed (pip install 'asvnav[viz]')",
              file=sys.stderr)
        return None
    return render_png(log_, png)
