"""`asvnav safety`: the safe-navigation experiment, judged over seeds.

Each method (by default the shipped adaptive IQN, unshielded and behind the safety layer)
runs every scenario of the chosen sets once per seed. Per set, method and level it reports
the mean and spread over seeds of the success rate, collisions with obstacles and between
vessels, timeouts, interventions, and the median travel time and energy; it pairs the
shielded method with its base episode by episode (McNemar sign test over the discordant
pairs of all seeds), and it checks the issue's targets. The paper's two sets are the test:
tune on sets of your own (`--scenarios FILE ...`, e.g. from `asvnav sim generate`).

With `--docs docs/results.md` the report replaces the block between
`<!-- safety:begin -->` and `<!-- safety:end -->` (appended if absent); the rest of the file
is left as it is.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from asvnav.argtypes import non_negative_int, output_dir, output_file, positive_int
from asvnav.errors import UserError, printable
from asvnav.experiments.stats import paired_over_seeds
from asvnav.paths import atomic_path, copy_file_atomic, read_document, write_bytes_atomic
from asvnav.policies.commands import SHIELD_OPTIONS, add_shield_args, shield_options

BEGIN, END = "<!-- safety:begin -->", "<!-- safety:end -->"
#: Settings of the safety layer beyond its defaults (which were chosen on the validation
#: sets, docs/safety.md): none.
SHIELD_DEFAULTS: dict[str, Any] = {}
#: The layer's own defaults, for the help text (a test checks them against
#: `ShieldedPolicy`; not imported here, which would load numba for every command).
LAYER_DEFAULTS = "horizon 4 s, margin 1 m, margin per current 0 s, current linear+learned"
DEFAULT_METHODS = ("adaptive-iqn", "adaptive-iqn+shield")
TEST_SETS = {"obstacles": "paper:obstacles", "no-obstacles": "paper:no-obstacles"}
#: Targets: (set, level or "all", minimum mean success rate).
TARGETS = [("obstacles", "4", 0.90), ("obstacles", "3", 0.93)] + [
    ("no-obstacles", str(lv), 0.95) for lv in range(5)]
#: Largest allowed rise of the median travel time and energy over the unshielded method.
COST_LIMIT = 0.05


def register(sub: argparse._SubParsersAction) -> None:
    """Add the `safety` command."""
    p = sub.add_parser(
        "safety", help="the safe-navigation experiment: methods over seeds, targets, report",
        description="Run each method on every scenario of the paper's two sets (or of "
        "--scenarios files) once per seed; print per level the mean and spread over seeds "
        "of success, collisions (with obstacles, between vessels), timeouts and "
        "interventions; compare the shielded method with its base episode by episode; "
        "check the targets; write results.json, a figure and optionally the safety block "
        "of docs/results.md.")
    p.add_argument("--methods", nargs="+", default=list(DEFAULT_METHODS), metavar="POLICY",
                   help="policy names; '+shield' ones use the layer's defaults "
                   f"({LAYER_DEFAULTS}) unless --shield-* are given (default: "
                   f"{' '.join(DEFAULT_METHODS)})")
    p.add_argument("--seeds", type=non_negative_int, nargs="+", default=[0, 1, 2],
                   metavar="S", help="seeds (default 0 1 2)")
    p.add_argument("--scenarios", nargs="+", default=None, metavar="FILE",
                   help="scenario files to run instead of the paper's sets (validation)")
    p.add_argument("--levels", type=non_negative_int, nargs="+", default=None, metavar="L",
                   help="only these levels")
    add_shield_args(p, "of the +shield methods", flag=False)
    p.add_argument("--workers", type=positive_int, default=None,
                   help="processes (default: all cores)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--out", default="out/safety", type=output_dir,
                   help="output directory (default out/safety)")
    p.add_argument("--docs", default=None, metavar="MD", type=output_file(".md"),
                   help="also write the safety block of this Markdown file (e.g. "
                   "docs/results.md) and its figure next to it, in figures/")
    p.add_argument("--report-only", action="store_true",
                   help="do not evaluate: redraw and rewrite the report from "
                   "<out>/results.json")
    from asvnav.experiments.commands import add_overwrite_argument

    add_overwrite_argument(p)
    p.set_defaults(func=cmd_safety)


def _method_params(name: str, args: argparse.Namespace) -> dict[str, Any]:
    if not name.endswith("+shield"):
        return {}
    params = dict(SHIELD_DEFAULTS)
    for key in SHIELD_OPTIONS:
        value = getattr(args, f"shield_{key}", None)
        if value is not None:
            params[f"shield_{key}"] = value
    return params


def run_safety(sets: dict[str, str], methods: dict[str, dict[str, Any]], seeds: list[int],
               levels: list[int] | None, workers: int | None, progress: bool
               ) -> dict[str, Any]:
    """Evaluate; returns the results dict (see the module docstring)."""
    from tqdm import tqdm

    from asvnav.policies.evaluate import PolicySpec, evaluate, summarize, summarize_seeds
    from asvnav.sim.files import load_scenarios
    from asvnav.sim.scenario import ScenarioError

    loaded = {}
    for set_name, spec in sets.items():
        try:
            scs = load_scenarios(spec)
        except ScenarioError as exc:
            raise UserError(str(exc)) from None
        if levels is not None:
            scs = [s for s in scs if s.level in set(levels)]
        if not scs:
            raise UserError(f"{spec}: no scenario of the levels asked for")
        loaded[set_name] = scs
    for name, params in methods.items():  # fail fast on a bad name or parameter
        try:
            PolicySpec(name, params).build(seed=seeds[0])
        except (ValueError, TypeError, OSError) as exc:
            raise UserError(f"cannot create policy {name!r}: {exc}") from None
    total = sum(len(s) for s in loaded.values()) * len(methods) * len(seeds)
    results: dict[str, Any] = {"seeds": seeds, "methods": methods, "sets": {}}
    t0 = time.perf_counter()
    with tqdm(total=total, unit="ep", desc="safety", disable=not progress) as bar:
        for set_name, scs in loaded.items():
            set_out: dict[str, Any] = {"scenarios": sets[set_name], "episodes": len(scs),
                                       "methods": {}}
            episodes: dict[str, dict[int, list[dict[str, Any]]]] = {}
            for name, params in methods.items():
                per_seed = {}
                t_m = time.perf_counter()
                for seed in seeds:
                    per_seed[seed] = evaluate(scs, PolicySpec(name, params), seed=seed,
                                              workers=workers, keep_trajectories=False,
                                              progress=bar.update)
                episodes[name] = per_seed
                summaries = [summarize(recs) for recs in per_seed.values()]
                set_out["methods"][name] = {
                    "params": params, "over_seeds": summarize_seeds(summaries),
                    "per_seed": {str(s): sm for s, sm in zip(seeds, summaries, strict=True)},
                    "wall_s": time.perf_counter() - t_m}
            pairs = {}
            for name in methods:
                base = name.removesuffix("+shield")
                if name.endswith("+shield") and base in methods:
                    pairs[name] = {"base": base, "levels": paired_over_seeds(
                        episodes[name], episodes[base])}
            set_out["paired"] = pairs
            results["sets"][set_name] = set_out
    results["wall_time_s"] = time.perf_counter() - t0
    results["targets"] = check_targets(results)
    return results


def check_targets(results: dict[str, Any]) -> list[dict[str, Any]]:
    """The issue's targets for every shielded method with its base in the results."""
    out = []
    for set_name, set_res in results["sets"].items():
        for name, pair in set_res.get("paired", {}).items():
            shielded = set_res["methods"][name]["over_seeds"]
            base = set_res["methods"][pair["base"]]["over_seeds"]
            for t_set, level, floor in TARGETS:
                if t_set == set_name and level in shielded:
                    got = shielded[level]["success_mean"]
                    out.append({"check": f"{set_name} level {level}: {name} success >= "
                                f"{floor:.0%}", "value": got, "holds": got >= floor})
            for level in (k for k in shielded if k != "all"):
                got, ref = shielded[level]["success_mean"], base[level]["success_mean"]
                out.append({"check": f"{set_name} level {level}: {name} success >= "
                            f"{pair['base']}", "value": got, "base": ref, "holds": got >= ref})
                for stat in ("time_median_mean", "energy_median_mean"):
                    a, b = shielded[level][stat], base[level][stat]
                    if a is None or b is None:
                        continue
                    rise = a / b - 1.0
                    out.append({"check": f"{set_name} level {level}: {name} "
                                f"{stat.split('_')[0]} (median) within +{COST_LIMIT:.0%} of "
                                f"{pair['base']}", "value": rise,
                                "holds": rise <= COST_LIMIT})
    return out


def _pct(x: float | None) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.1f}%"


def render(results: dict[str, Any], command: str, figure: str | None) -> str:
    """The Markdown safety block."""
    seeds = " ".join(map(str, results["seeds"]))
    L = [BEGIN, "", "## Safe navigation: the safety layer, over seeds", "",
         f"Generated by `{command}` ({results['wall_time_s'] / 60:.1f} min). Every method ran "
         f"every scenario once per seed ({seeds}); cells give the mean success rate over the "
         "seeds +- its standard deviation, then, per seed on average, the vessels that hit an "
         "obstacle / hit another vessel / ran out of time. The layer's settings were chosen "
         "on validation scenarios generated for the purpose (docs/safety.md); the paper's "
         "sets below are the test.", ""]
    for set_res in results["sets"].values():
        methods = list(set_res["methods"])
        first = set_res["methods"][methods[0]]["over_seeds"]
        levels = [k for k in first if k != "all"] + ["all"]
        L += [f"### {set_res['scenarios']} ({set_res['episodes']} episodes per seed)", "",
              "| method | " + " | ".join(f"level {lv}" if lv != "all" else "all"
                                         for lv in levels) + " |",
              "|---" * (len(levels) + 1) + "|"]
        for name in methods:
            s = set_res["methods"][name]["over_seeds"]
            cells = [f"{_pct(s[lv]['success_mean'])} +- {100 * s[lv]['success_std']:.1f} "
                     f"({s[lv]['collisions_obstacle_mean']:.1f} / "
                     f"{s[lv]['collisions_vessel_mean']:.1f} / {s[lv]['timeouts_mean']:.1f})"
                     for lv in levels]
            L.append(f"| {name} | " + " | ".join(cells) + " |")
        L += ["", "Median travel time / energy of the vessels that reached their goal (mean "
              "over seeds):", "", "| method | " + " | ".join(levels) + " |",
              "|---" * (len(levels) + 1) + "|"]
        for name in methods:
            s = set_res["methods"][name]["over_seeds"]

            def cell(lv: str, s: dict[str, Any] = s) -> str:
                t, e = s[lv]["time_median_mean"], s[lv]["energy_median_mean"]
                return "-" if t is None else f"{t:.1f} s / {e:.1f}"

            L.append(f"| {name} | " + " | ".join(cell(lv) for lv in levels) + " |")
        for name, pair in set_res.get("paired", {}).items():
            L += ["", f"{name} against {pair['base']}, episode by episode over all seeds: "
                  "episodes only one of them solved, and the sign-test p:", "",
                  "| level | pairs | only " + name + " | only " + pair["base"] + " | p |",
                  "|---|---|---|---|---|"]
            for lv, r in pair["levels"].items():
                L.append(f"| {lv} | {r['pairs']} | {r['only_left']} | {r['only_right']} | "
                         f"{r['p']:.2g} |")
        L.append("")
    if results.get("targets"):
        L += ["### Targets", "", "| check | value | verdict |", "|---|---|---|"]
        for t in results["targets"]:
            v = t["value"]
            val = f"{v:+.1%}" if "within" in t["check"] else _pct(v)
            if "base" in t:
                val += f" vs {_pct(t['base'])}"
            L.append(f"| {t['check']} | {val} | {'holds' if t['holds'] else 'does not hold'} |")
        L.append("")
    if figure:
        L += [f"![Success rate per level, mean over seeds with min-max bars.]({figure})", ""]
    L.append(END)
    return "\n".join(L)


def draw(results: dict[str, Any], out: Path) -> Path:
    """Success rate per level and method, per set: mean over seeds, min-max bars."""
    from asvnav.plotting import pyplot

    plt = pyplot()
    sets = list(results["sets"])
    fig, axes = plt.subplots(1, len(sets), figsize=(5 * len(sets), 3.6), squeeze=False)
    for ax, set_name in zip(axes[0], sets, strict=True):
        set_res = results["sets"][set_name]
        methods = list(set_res["methods"])
        width = 0.8 / len(methods)
        for j, name in enumerate(methods):
            s = set_res["methods"][name]["over_seeds"]
            levels = [k for k in s if k != "all"]
            x = np.arange(len(levels)) + (j - (len(methods) - 1) / 2) * width
            mean = np.array([s[lv]["success_mean"] for lv in levels]) * 100
            lo = np.maximum(mean - np.array([s[lv]["success_min"] for lv in levels]) * 100, 0)
            hi = np.maximum(np.array([s[lv]["success_max"] for lv in levels]) * 100 - mean, 0)
            ax.bar(x, mean, width, yerr=[lo, hi], capsize=2, label=name)
            ax.set_xticks(np.arange(len(levels)), [f"L{lv}" for lv in levels])
        ax.set_ylim(0, 100)
        ax.set_title(set_res["scenarios"])
        ax.set_ylabel("success rate (%)")
        ax.grid(axis="y", alpha=0.3)
    axes[0][0].legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    with atomic_path(out) as tmp:  # never half a PNG
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    return out


def decision_example() -> np.ndarray:
    """A hand-built observation [39] for the decision figure: goal 30 m ahead, 1.2 m/s over
    ground with a 0.6 m/s current to port, an obstacle ahead to starboard, a vessel crossing
    from port."""
    obs = np.zeros(39)
    obs[0:4] = (30.0, 2.0, 1.5, 0.6)
    obs[4:7] = (4.4, 0.6, 1.2)
    obs[19:23] = (6.0, 4.5, -0.3, -1.2)
    return obs


def draw_decision(out: Path, obs: np.ndarray | None = None) -> Path:
    """The safety layer at one decision: the 81 predicted trajectories (9 first actions,
    each with 9 follow-ups) in the vessel's frame, green where the trajectory keeps the
    margin, red where it does not; the chosen action bold; obstacles and the other
    vessel's predicted track."""
    from asvnav.plotting import pyplot
    from asvnav.policies.shield import ShieldedPolicy
    from asvnav.policies.steer import SteerToGoalPolicy

    plt = pyplot()
    obs = decision_example() if obs is None else obs
    shield = ShieldedPolicy(SteerToGoalPolicy())
    acts, info = shield.act_with_info(obs[None, :])
    traj = shield.trajectories(obs)  # [9, 9, T, 2]
    safe = info["shield_safe"][0]
    fig, ax = plt.subplots(figsize=(6.4, 5.2))
    # each trajectory's own smallest clearance (obstacles fixed, vessels at constant velocity)
    n_t = traj.shape[2]
    times = np.arange(n_t) * shield.vp.dt
    clear = np.full(traj.shape[:3], np.inf)
    for k in range(5):
        x, y, r = obs[4 + 3 * k: 7 + 3 * k]
        if abs(x) > 1e-3 or abs(y) > 1e-3:
            d = np.hypot(traj[..., 0] - x, traj[..., 1] - y) - r - shield.vp.r
            clear = np.minimum(clear, d)
    for k in range(5):
        x, y, vx, vy = obs[19 + 4 * k: 23 + 4 * k]
        if abs(x) > 1e-3 or abs(y) > 1e-3:
            d = np.hypot(traj[..., 0] - (x + vx * times), traj[..., 1] - (y + vy * times))
            clear = np.minimum(clear, d - shield.vp.r - shield.other_radius)
    ok = clear[..., 1:].min(axis=2) >= shield.margin  # [9, 9]
    for a1 in range(9):
        for f in range(9):
            ax.plot(traj[a1, f, :, 0], traj[a1, f, :, 1], lw=0.6, alpha=0.5,
                    color="tab:green" if ok[a1, f] else "tab:red")
    chosen, base = int(acts[0]), int(info["base_action"][0])
    ax.plot(traj[base, base, :, 0], traj[base, base, :, 1], lw=2.2, color="tab:red",
            ls="--", label=f"base policy's action {base}, held")
    ax.plot(traj[chosen, chosen, :, 0], traj[chosen, chosen, :, 1], lw=2.4, color="k",
            label=f"chosen action {chosen}, held")
    for k in range(5):
        x, y, r = obs[4 + 3 * k: 7 + 3 * k]
        if abs(x) > 1e-3 or abs(y) > 1e-3:
            ax.add_patch(plt.Circle((x, y), r, color="0.4"))
            ax.add_patch(plt.Circle((x, y), r + 0.8 + shield.margin, fill=False, ls=":",
                                    color="0.4"))
    t = shield.n_steps * shield.t_action
    for k in range(5):
        x, y, vx, vy = obs[19 + 4 * k: 23 + 4 * k]
        if abs(x) > 1e-3 or abs(y) > 1e-3:
            ax.plot([x, x + vx * t], [y, y + vy * t], color="tab:blue", lw=1.5)
            ax.add_patch(plt.Circle((x, y), 0.8, color="tab:blue", alpha=0.6))
    ax.add_patch(plt.Circle((0, 0), 0.8, color="k", alpha=0.3))
    ax.annotate("", xy=(obs[2] * 1.5, obs[3] * 1.5), xytext=(0, 0),
                arrowprops={"arrowstyle": "->"})
    ax.set_aspect("equal")
    ax.set_xlim(-2, 11)
    ax.set_ylim(-5, 7)
    ax.set_xlabel("x ahead (m), vessel frame")
    ax.set_ylabel("y to port (m)")
    ax.set_title(f"safety layer at one decision: {int(safe.sum())} of 9 first actions safe "
                 f"({t:.0f} s horizon, {shield.margin:.0f} m margin)", fontsize=9)
    ax.legend(loc="lower left", fontsize=7)
    fig.tight_layout()
    with atomic_path(out) as tmp:  # never half a PNG
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    return out


def block_span(md: Path, text: str) -> tuple[int, int] | None:
    """(start, end) of the safety block in text (md's): from BEGIN to the end of END, or
    None if it has neither. UserError unless each marker is there once, BEGIN first (the
    block would be put in the wrong place, or the rest of the file lost)."""
    begins, ends = text.count(BEGIN), text.count(END)
    if begins == ends == 0:
        return None
    start, stop = text.find(BEGIN), text.find(END)
    if begins != 1 or ends != 1 or stop < start:
        raise UserError(f"{printable(md, 300)}: its safety block markers are not one "
                        f"{BEGIN} followed by one {END} ({begins} and {ends}"
                        f"{', the end first' if begins == ends == 1 else ''}): fix them, or "
                        "remove both to have the block appended")
    return start, stop + len(END)


def write_block(md: Path, block: str) -> None:
    """Replace the safety block of md (or append it)."""
    text = read_document(md)
    span = block_span(md, text)
    if span is not None:
        text = text[: span[0]] + block + text[span[1]:]
    else:
        text = text.rstrip("\n") + "\n\n" + block + "\n"
    write_bytes_atomic(md.resolve(), text.encode())  # through a symlink, as before


def cmd_safety(args: argparse.Namespace) -> int:
    """Entry point of `asvnav safety`."""
    from asvnav.experiments.commands import report_only_guard

    return report_only_guard(args, Path(args.out) / "results.json", _cmd_safety)


def _cmd_safety(args: argparse.Namespace) -> int:
    import importlib.util
    import shlex
    import sys

    if importlib.util.find_spec("matplotlib") is None:
        raise UserError("asvnav safety draws a figure: pip install 'asvnav[viz]'")
    if len(set(args.seeds)) != len(args.seeds):
        raise UserError("--seeds repeats a seed")
    out = Path(args.out)
    from asvnav.experiments.commands import refuse_overwrite

    refuse_overwrite(args, out / "results.json")
    if args.docs:  # the markers checked before an evaluation of minutes, not after it
        block_span(Path(args.docs), read_document(Path(args.docs)))
    if args.report_only:
        from asvnav.experiments.commands import read_results

        results = read_results(out / "results.json")
        command = results.get("command")
        if not isinstance(command, str):
            raise UserError(f"{out / 'results.json'}: cannot read results (no command)")
    else:
        sets = ({Path(f).name: f for f in args.scenarios} if args.scenarios
                else dict(TEST_SETS))
        if args.scenarios and len(sets) < len(args.scenarios):  # the report names sets so
            raise UserError("--scenarios: two files have the same name; the report names "
                            "each set by its file name, so give files of distinct names")
        given = shield_options(args)
        if given and not any(m.endswith("+shield") for m in args.methods):
            raise UserError(f"{', '.join(given)}: only with a +shield method in --methods")
        methods = {m: _method_params(m, args) for m in args.methods}
        results = run_safety(sets, methods, list(args.seeds), args.levels, args.workers,
                             not args.no_progress)
        argv = getattr(args, "_argv", None)  # set by asvnav.cli.main
        command = "asvnav " + shlex.join(sys.argv[1:] if argv is None else argv)
        results["command"] = command
        out.mkdir(parents=True, exist_ok=True)
        write_bytes_atomic(out / "results.json", json.dumps(results).encode())
    png = draw(results, out / "safety_success.png")
    figure = None
    if args.docs:
        md = Path(args.docs)
        dest = md.parent / "figures" / "safety_success.png"
        dest.parent.mkdir(parents=True, exist_ok=True)
        copy_file_atomic(png, dest)
        draw_decision(md.parent / "figures" / "safety_decision.png")
        figure = "figures/safety_success.png"
    block = render(results, command, figure)
    shown = block.replace(BEGIN, "").replace(END, "").strip()
    print("\n".join(printable(line, 2000) for line in shown.split("\n")))  # results.json's
    if args.docs:
        write_block(Path(args.docs), block)
        print(f"wrote the safety block of {args.docs}")
    print(f"wrote {out / 'results.json'} and {png}")
    return 0
