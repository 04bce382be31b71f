"""`asvnav demo` (and, with the bridge, `asvnav replay`)."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from asvnav.errors import UserError


def register(sub: argparse._SubParsersAction) -> None:
    """Add the `demo` command."""
    p = sub.add_parser(
        "demo", help="run a multi-vessel episode on a paper scenario and draw it",
        description="Roll out a policy for every vessel of a paper evaluation scenario "
        "(default: level 4 of the obstacle set, 7 vessels, 8 vortices, 8 obstacles), print "
        "the outcome and write a PNG of the current field and the trajectories.")
    p.add_argument("--scenario", default="paper:obstacles:450",
                   help="scenario FILE[:INDEX] (default paper:obstacles:450)")
    p.add_argument("--policy", default="apf", help="policy for every vessel (default apf)")
    p.add_argument("--model", default=None, help="ONNX model for learned policies")
    p.add_argument("--time-limit", type=int, default=360)
    p.add_argument("--out", default="out/demo.png", help="PNG to write (default out/demo.png)")
    p.set_defaults(func=cmd_demo)


def cmd_demo(args: argparse.Namespace) -> int:
    from asvnav.plotting import render_scenario_png
    from asvnav.policies.base import make_policy
    from asvnav.policies.evaluate import rollout
    from asvnav.sim.files import load_scenario
    from asvnav.sim.scenario import ScenarioError

    try:
        sc = load_scenario(args.scenario)
    except ScenarioError as exc:
        raise UserError(str(exc)) from None
    params = {"model": args.model} if args.model else {}
    try:
        policy = make_policy(args.policy, **params)
    except (ValueError, ImportError) as exc:
        raise UserError(f"cannot create policy {args.policy!r}: {exc}") from None
    t0 = time.perf_counter()
    rec = rollout([sc], policy, time_limit=args.time_limit)[0]
    wall = time.perf_counter() - t0
    print(f"{sc.name}: {sc.n_vessels} vessels, {sc.n_cores} vortices, {sc.n_obstacles} "
          f"obstacles, policy {args.policy} ({wall * 1e3:.0f} ms)")
    for i, v in enumerate(rec["vessels"]):
        print(f"  vessel {i}: {v['outcome']:<9} time {v['time']:6.1f} s  energy "
              f"{v['energy']:6.1f}")
    print(f"episode {'succeeded' if rec['success'] else 'failed'}")
    out = render_scenario_png(
        sc, Path(args.out), [v["trajectory"] for v in rec["vessels"]],
        [v["outcome"] for v in rec["vessels"]],
        title=f"{sc.name} — {args.policy}: {sum(v['outcome'] == 'goal' for v in rec['vessels'])}"
              f"/{sc.n_vessels} reached the goal")
    print(f"wrote {out}")
    return 0
