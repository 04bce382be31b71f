"""`asvnav experiment`: the paper's experiments, figures and docs/results.md."""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from asvnav.argtypes import non_negative_int, output_dir, output_file, positive_int
from asvnav.errors import UserError, printable
from asvnav.paths import write_bytes_atomic

#: Largest results.json read back (--report-only); a full experiment's is a few MB.
MAX_RESULTS_BYTES = 256 << 20


def read_results(path: Path) -> dict[str, Any]:
    """A results.json read back (asvnav.paths.read_json_object: a FIFO is never opened for
    reading, and the file must be a JSON object of at most MAX_RESULTS_BYTES)."""
    from asvnav.paths import read_json_object

    return read_json_object(path, MAX_RESULTS_BYTES)


def register(sub: argparse._SubParsersAction) -> None:
    """Add the `experiment` command."""
    p = sub.add_parser(
        "experiment", help="run the paper's experiments (section V): tables and figures",
        description="Evaluate every method on the first N scenarios of each level of the "
        "paper's two 500-scenario sets, write results.json and the paper's figures "
        "(Fig. 3 learning curves, Fig. 4 success/time/energy, Fig. 5 return distributions, "
        "Fig. 6 trajectories) to the output directory, and optionally docs/results.md. "
        "A method whose model is missing is skipped with its reason.")
    p.add_argument("--set", choices=["obstacles", "no-obstacles", "both"], default="both",
                   help="scenario set(s) (default both)")
    p.add_argument("--episodes-per-level", type=positive_int, default=100, metavar="N",
                   help="the first N scenarios of each level (default 100: all)")
    p.add_argument("--methods", default="adaptive-iqn,iqn,dqn,apf,rvo",
                   help="comma-separated methods (default adaptive-iqn,iqn,dqn,apf,rvo)")
    p.add_argument("--models", default=None, metavar="DIR",
                   help="directory with asvnav's iqn.onnx and dqn.onnx (default: models/ if "
                   "it holds either, else the shipped models of `asvnav model list`)")
    p.add_argument("--compare-reference", default=None, metavar="DIR",
                   help="directory with reference checkpoints IQN/ and DQN/: adds the methods "
                   "ref-adaptive-iqn, ref-iqn, ref-dqn")
    p.add_argument("--runs", nargs="+", default=[], metavar="RUN_DIR",
                   help="training run directories for the Fig. 3 learning curves")
    seeds = p.add_mutually_exclusive_group()
    seeds.add_argument("--seed", type=non_negative_int, default=None,
                       help="seed of the policies' randomness (default 0; the same as "
                       "--seeds with one seed)")
    seeds.add_argument("--seeds", type=non_negative_int, nargs="+", default=None,
                       metavar="S", help="evaluate every stochastic method (the IQN ones) "
                       "once per seed, the deterministic ones (DQN, APF, RVO) once; report "
                       "the mean and spread over seeds, judge the targets on the means "
                       "(with 3 or more seeds); figures from the first seed")
    p.add_argument("--workers", type=positive_int, default=None,
                   help="processes (default: all cores)")
    from asvnav.policies.commands import add_ray_argument

    add_ray_argument(p)
    p.add_argument("--out", default="out/results", type=output_dir,
                   help="output directory (default out/results/)")
    p.add_argument("--docs", default=None, metavar="MD", type=output_file(".md"),
                   help="also write this Markdown report (e.g. docs/results.md) and copy the "
                   "figures next to it, into figures/")
    p.add_argument("--report-only", action="store_true",
                   help="do not evaluate: redraw the figures and rewrite --docs from "
                   "<out>/results.json")
    add_overwrite_argument(p)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_experiment)


def add_overwrite_argument(p: argparse.ArgumentParser) -> None:
    """--overwrite: an experiment's results.json is replaced only when it is given."""
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing <out>/results.json (without it, an existing "
                   "one is refused before anything is evaluated)")


def refuse_overwrite(args: argparse.Namespace, results_path: Path) -> None:
    """A UserError if `results_path` exists (a file, a link, anything) and neither
    --overwrite nor --report-only was given: an evaluation of an hour is not lost to a
    rerun that forgot its --out."""
    if not args.report_only and not args.overwrite and os.path.lexists(results_path):
        raise UserError(f"{results_path} exists: refusing to overwrite an experiment's "
                        "results (use --overwrite, or another --out)")


def _print_rates(results: dict[str, Any]) -> None:
    from asvnav.experiments.figures import level_keys, ordered_methods
    from asvnav.experiments.protocol import over_seeds, results_seeds

    seeds = results_seeds(results)
    several = len(seeds) > 1
    for set_name, set_result in results["sets"].items():
        methods = ordered_methods(results, set_name)
        levels = level_keys(set_result["methods"][methods[0]]["summary"])
        what = (f"mean over seeds {' '.join(map(str, seeds))}, deterministic methods: one run"
                if several else f"seed {seeds[0]}")
        lines = [f"\nsuccess rate, {set_result['scenarios']} "
                 f"({set_result['episodes']} episodes per method and seed; {what})",
                 f"{'method':>18} " + " ".join(f"{'L' + lv:>6}" for lv in levels)
                 + f" {'all':>6}"]
        for m in methods:
            s = over_seeds(set_result["methods"][m])
            lines.append(f"{m:>18} " + " ".join(f"{100 * s[lv]['success_mean']:>5.1f}%"
                                                for lv in [*levels, "all"]))
        for line in lines:  # names from results.json, escaped
            print(("\n" if line.startswith("\n") else "") + printable(line.lstrip("\n"), 1000))


def _write_json(path: Path, data: dict[str, Any]) -> None:
    write_bytes_atomic(path, json.dumps(data).encode())


def report_only_guard(args: argparse.Namespace, path: Path,
                      run: Callable[[argparse.Namespace], int]) -> int:
    """run(args); with --report-only (the results read back from `path`), a missing or
    mistyped entry of the file is a UserError naming it, not a traceback."""
    if not args.report_only:
        return run(args)
    try:
        return run(args)
    except (KeyError, TypeError, IndexError, ValueError, AttributeError,
            OverflowError) as exc:  # OverflowError: an integer of 400 digits as a figure
        raise UserError(f"{path}: incomplete or damaged results ({type(exc).__name__}: "
                        f"{str(exc)[:200]})") from None


def _models_dir(given: str | None) -> Path:
    """--models, or models/ of the working directory if it holds a model (a clone), or the
    shipped models (an installed wheel run from anywhere)."""
    if given is not None:
        return Path(given)
    here = Path("models")
    if any((here / f"{algo}.onnx").is_file() for algo in ("iqn", "dqn")):
        return here
    from asvnav.policies.learned import shipped_models_dir

    return shipped_models_dir()


def cmd_experiment(args: argparse.Namespace) -> int:
    """Entry point of `asvnav experiment`."""
    return report_only_guard(args, Path(args.out) / "results.json", _cmd_experiment)


def _cmd_experiment(args: argparse.Namespace) -> int:
    from asvnav.experiments.figures import draw_figures
    from asvnav.experiments.protocol import (
        RESULTS_FORMAT,
        RESULTS_FORMAT_VERSION,
        SETS,
        ExperimentConfig,
        check_seeds,
        run_experiment,
    )
    from asvnav.experiments.report import write_report
    from asvnav.plotting import pyplot

    pyplot()  # fails before the evaluation, not after it, if matplotlib is missing
    t0 = time.perf_counter()
    out = Path(args.out)
    results_path = out / "results.json"
    refuse_overwrite(args, results_path)
    if args.report_only:
        results = read_results(results_path)
        version = results.get("format_version") if isinstance(results, dict) else None
        if (not isinstance(results, dict) or results.get("format") != RESULTS_FORMAT
                or not isinstance(version, int) or not 1 <= version <= RESULTS_FORMAT_VERSION):
            raise UserError(f"{results_path}: not an asvnav experiment's results (format "
                            f"{RESULTS_FORMAT} version 1 to {RESULTS_FORMAT_VERSION})")
    else:
        if args.workers is not None and args.workers < 1:
            raise UserError("--workers must be at least 1")
        seeds = tuple(args.seeds) if args.seeds is not None else (
            args.seed if args.seed is not None else 0,)
        check_seeds(seeds)
        config = ExperimentConfig(
            sets=tuple(SETS) if args.set == "both" else (args.set,),
            episodes_per_level=args.episodes_per_level,
            methods=tuple(m.strip() for m in args.methods.split(",") if m.strip()),
            models_dir=_models_dir(args.models),
            reference_dir=Path(args.compare_reference) if args.compare_reference else None,
            runs=tuple(Path(r) for r in args.runs),
            seeds=seeds, workers=args.workers, out=out, progress=not args.no_progress)
        if config.reference_dir is not None and not config.reference_dir.is_dir():
            raise UserError(f"--compare-reference {config.reference_dir}: not a directory (a "
                            "clone holds the reference's checkpoints in "
                            "tests/data/reference_pretrained)")
        from asvnav.policies.commands import ray_executor

        with ray_executor(args.ray, args.workers) as ray_ex:
            config.executor = None if ray_ex is None else ray_ex.map
            results = run_experiment(config)
        if ray_ex is not None:  # how it ran (the results do not depend on it)
            results["ray"] = {"address": args.ray, **ray_ex.report()}
        results["command"] = config.command(docs=args.docs)
        results["wall_time_s"] = time.perf_counter() - t0
        _write_json(results_path, results)  # before the figures: drawing cannot lose it
    figures, _ = draw_figures(results, out / "figures")
    results["figures"] = figures
    if not args.report_only:
        results["wall_time_s"] = time.perf_counter() - t0
        _write_json(results_path, results)
    _print_rates(results)
    if args.docs:
        md = write_report(results, figures, out / "figures", Path(args.docs),
                          results["command"])
        print(f"wrote {md} and its figures")
    if args.report_only:
        print(f"redrew {out / 'figures'}/ from {results_path} (experiment wall time "
              f"{results['wall_time_s']:.1f} s)")
    else:
        print(f"wrote {results_path} and {out / 'figures'}/")
        print(f"wall time: {results['wall_time_s']:.1f} s")
    return 0
