"""`asvnav sim ...`: verify-trace, render, convert, generate.

`sim run` belongs to the bridge: asvnav.sim_bridge.commands adds it to this group (see
`asvnav.cli.GROUP_EXTENSIONS`), so that the simulator core imports nothing from the bridge.
"""

from __future__ import annotations

import argparse

from asvnav.argtypes import (
    int_in,
    non_negative_float,
    non_negative_int,
    output_file,
    positive_int,
)
from asvnav.cli import add_group
from asvnav.errors import UserError, printable


def register(sub: argparse._SubParsersAction) -> None:
    """Add the `sim` command group."""
    g = add_group(sub, "sim", "the simulator: verify fidelity, draw, convert, generate, run")

    p = g.add_parser("verify-trace", help="replay reference traces and report the errors",
                     description="Replay reference traces (the format of the authors' "
                     "recorded traces, e.g. tests/data/traces_seed101.json.gz of a clone) "
                     "from their scenario and actions, and print per trace the "
                     "largest absolute error in states, observations, rewards and current "
                     "samples, and any flag mismatch. Exits 1 if anything exceeds --tol.")
    p.add_argument("files", nargs="+", metavar="FILE", help="trace files (.json or .json.gz)")
    p.add_argument("--tol", type=non_negative_float, default=1e-9,
                   help="tolerance (default 1e-9)")
    p.set_defaults(func=cmd_verify_trace)

    p = g.add_parser("render", help="draw a scenario's current field and objects to a PNG",
                     description="Draw the current field (streamlines coloured by speed), "
                     "vortices with their sense of rotation, obstacles, starts and goals.")
    p.add_argument("scenario", metavar="SCENARIO_FILE",
                   help="scenario file (or paper:obstacles / paper:no-obstacles), "
                   "optionally FILE:INDEX")
    p.add_argument("--index", type=int, default=None, help="scenario index in the file")
    p.add_argument("--out", required=True, type=output_file(".png"), help="output PNG")
    p.set_defaults(func=cmd_render)

    p = g.add_parser("convert", help="convert scenario files between formats",
                     description="Read scenarios in either format and write them in asvnav's "
                     "format (default) or the reference format. A .gz output is gzipped.")
    p.add_argument("input", help="scenario file, optionally FILE:INDEX for one scenario")
    p.add_argument("--out", required=True, type=output_file(".json", ".json.gz"),
                   help="output file (.json or .json.gz)")
    p.add_argument("--format", choices=["asvnav", "reference"], default="asvnav")
    p.set_defaults(func=cmd_convert)

    p = g.add_parser("generate", help="generate scenarios with the reference rules",
                     description="Draw scenarios by seeded rejection sampling with the "
                     "reference rules, for a paper evaluation level or explicit counts.")
    from asvnav.sim.files import MAX_SCENARIOS_PER_FILE

    p.add_argument("--count", type=int_in(1, MAX_SCENARIOS_PER_FILE), default=1,
                   help=f"number of scenarios (at most {MAX_SCENARIOS_PER_FILE:,}, and no "
                   "more than a file that asvnav reads holds: checked after the first one)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--seed", type=non_negative_int, default=0, help="random seed (>= 0)")
    p.add_argument("--level", type=int, choices=range(5), default=None,
                   help="paper evaluation level 0..4 (3+L vessels, 4+L vortices)")
    p.add_argument("--obstacles", action="store_true", help="with --level: add 4+L obstacles")
    p.add_argument("--vessels", type=positive_int, default=None,
                   help="vessels (default 3; not with --level)")
    p.add_argument("--vortices", type=non_negative_int, default=None,
                   help="vortices (default 4; not with --level)")
    p.add_argument("--n-obstacles", type=non_negative_int, default=None,
                   help="obstacles (default 0; not with --level)")
    p.add_argument("--min-start-goal", type=non_negative_float, default=None,
                   help="smallest start-goal distance (default 40; not with --level)")
    p.add_argument("--format", choices=["asvnav", "reference"], default="asvnav")
    p.add_argument("--out", required=True, type=output_file(".json", ".json.gz"),
                   help="output file (.json or .json.gz)")
    p.set_defaults(func=cmd_generate)


def cmd_verify_trace(args: argparse.Namespace) -> int:
    from asvnav.sim.files import read_json
    from asvnav.sim.scenario import ScenarioError
    from asvnav.sim.trace import verify_trace

    failed = 0
    for path in args.files:
        try:
            data = read_json(path)
        except ScenarioError as exc:
            raise UserError(str(exc)) from None
        traces = data if isinstance(data, list) else [data]
        for k, tr in enumerate(traces):
            name = f"{printable(path, 1000)}[{k}]"  # a file name is printed escaped
            try:
                rep = verify_trace(tr, name, tol=args.tol)
            except KeyError as exc:
                raise UserError(f"{name}: not a valid trace: missing field {exc}") from None
            except (TypeError, ValueError, IndexError, OverflowError, AttributeError,
                    ScenarioError) as exc:  # OverflowError: a number past int64 or float64
                raise UserError(f"{name}: not a valid trace: {str(exc)[:300]}") from None
            ok = rep.ok(args.tol)
            failed += not ok
            print(f"{'ok  ' if ok else 'FAIL'} {name}: {rep.n_vessels} vessels, "
                  f"{rep.n_steps} steps | state {rep.state_err:.2e}  obs {rep.obs_err:.2e}  "
                  f"reward {rep.reward_err:.2e}  current {rep.current_err:.2e}  "
                  f"flags {len(rep.flag_mismatches)} mismatched")
            for m in rep.flag_mismatches[:5]:
                print(f"     flag: {m}")
            if not ok and rep.first_bad:
                print(f"     first: {rep.first_bad}")
    print(f"{'all traces within' if not failed else f'{failed} trace(s) beyond'} "
          f"tolerance {args.tol:g}")
    return 1 if failed else 0


def _load_one(spec: str, index: int | None):
    from asvnav.sim.files import load_scenario
    from asvnav.sim.scenario import ScenarioError

    try:
        return load_scenario(spec, index)
    except ScenarioError as exc:
        raise UserError(str(exc)) from None


def cmd_render(args: argparse.Namespace) -> int:
    from asvnav.plotting import render_scenario_png

    sc = _load_one(args.scenario, args.index)
    out = render_scenario_png(sc, args.out)
    print(f"wrote {out}")
    return 0


def cmd_convert(args: argparse.Namespace) -> int:
    from asvnav.sim.files import load_scenario, load_scenarios, save_scenarios, split_index
    from asvnav.sim.scenario import ScenarioError

    try:
        path, index = split_index(args.input)
        scs = load_scenarios(path) if index is None else [load_scenario(path, index)]
        save_scenarios(args.out, scs if len(scs) > 1 else scs[0], fmt=args.format)
    except ScenarioError as exc:  # also a file too large for the format's readers
        raise UserError(str(exc)) from None
    print(f"wrote {len(scs)} scenario(s) to {printable(args.out, 1000)} ({args.format} "
          "format)")
    return 0


def cmd_generate(args: argparse.Namespace) -> int:
    import numpy as np

    from asvnav.sim.files import save_scenarios
    from asvnav.sim.generate import GenerationError, eval_level_stage, generate_scenario

    explicit = {"--vessels": args.vessels, "--vortices": args.vortices,
                "--n-obstacles": args.n_obstacles, "--min-start-goal": args.min_start_goal}
    if args.level is not None:
        given = [k for k, v in explicit.items() if v is not None]
        if given:
            raise UserError(f"{', '.join(given)} cannot be combined with --level (the level "
                            "sets the counts)")
        st = eval_level_stage(args.level, args.obstacles)
        counts = (st.n_vessels, st.n_cores, st.n_obstacles, st.min_start_goal)
    else:
        if args.obstacles:
            raise UserError("--obstacles goes with --level; use --n-obstacles N otherwise")
        counts = (3 if args.vessels is None else args.vessels,
                  4 if args.vortices is None else args.vortices,
                  0 if args.n_obstacles is None else args.n_obstacles,
                  40.0 if args.min_start_goal is None else args.min_start_goal)
    from tqdm import tqdm

    from asvnav.sim.files import check_count_fits

    rng = np.random.default_rng(args.seed)
    try:
        first = generate_scenario(rng, *counts, level=args.level)
        check_count_fits(args.out, first, args.count, args.format)  # before the long part
        scs = [first] + [generate_scenario(rng, *counts, level=args.level)
                         for _ in tqdm(range(args.count - 1), desc="scenarios",
                                       unit="scenario",
                                       disable=args.no_progress or args.count < 200)]
        save_scenarios(args.out, scs if len(scs) > 1 else scs[0], fmt=args.format)
    except (GenerationError, ValueError) as exc:  # ScenarioError too
        raise UserError(str(exc)) from None
    print(f"wrote {len(scs)} scenario(s) to {args.out}")
    return 0
