"""`asvnav train ...` (IQN / DQN training) and `asvnav train plot` (learning curves).

torch is imported only inside the handlers, so `asvnav --help` stays fast.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import os
from pathlib import Path
from typing import Any

from asvnav.argtypes import output_file
from asvnav.errors import UserError
from asvnav.training import config as C

log = logging.getLogger(__name__)

DESCRIPTION = """\
Train the shared IQN (or the DQN baseline) on the curriculum, as in the paper: one network
for every vessel, 6M environment steps (one step of one environment, all its vessels), one
gradient step every 4 environment steps, evaluation every 60,000 steps. Each seed gets a run
directory OUT/{schedule}__{algo}__{seed}__{time} with config.json, metrics.jsonl and
checkpoints/{latest,best}.pt (+ replay.npz with --save-replay). --resume RUN_DIR continues a
run from its latest checkpoint: exactly where it left off if the run saved its replay buffer
(--save-replay); otherwise the buffer is refilled first with the current policy, without
learning, and the run goes on from there."""


def register(sub: argparse._SubParsersAction) -> None:
    """Add `train` and `train plot`."""
    p = sub.add_parser("train", help="train IQN or DQN (and plot learning curves)",
                       description=DESCRIPTION,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=_seeds_arg, nargs="+", default=None, metavar="SEED",
                   help="train one run per seed (instead of --seed); ranges like 1-30 "
                   "are inclusive")
    p.add_argument("--ray", default=None, type=_ray_address, metavar="ADDRESS",
                   help="train each seed as a Ray task (the `cluster` extra): local, auto or "
                   "the head's HOST:PORT; run directories OUT/{schedule}__{algo}__{seed} "
                   "(no time stamp), so running the same command again skips finished "
                   "seeds and resumes the others from their last checkpoints")
    p.add_argument("--procs", type=int, default=1,
                   help="seeds trained in parallel processes (default 1)")
    p.add_argument("--out", default="runs", help="parent directory of new runs (default runs/)")
    p.add_argument("--resume", metavar="RUN_DIR", default=None,
                   help="continue this run from its latest checkpoint (its config is kept; "
                   "only runtime options --threads, --device, --save-replay, --log-every "
                   "may change)")
    p.add_argument("--until", type=int, default=None, metavar="STEPS",
                   help="stop with a checkpoint after this many environment steps "
                   "(continue later with --resume)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    C.add_arguments(p)
    p.set_defaults(func=cmd_train)
    tsub = p.add_subparsers(dest="train_command", metavar="SUBCOMMAND")
    pp = tsub.add_parser("plot", help="learning curves of runs: IQN vs DQN, mean +- SE",
                         description="Draw evaluation success rate and return against "
                         "environment steps, mean and standard-error band over seeds, "
                         "grouping runs by the algo of their config.json.")
    pp.add_argument("runs", nargs="+", metavar="RUN_DIR", help="run directories")
    pp.add_argument("--out", required=True, type=output_file(".png"), help="output PNG")
    pp.add_argument("--title", default=None, help="figure title")
    pp.set_defaults(func=cmd_plot)
    pc = tsub.add_parser(
        "current", help="train the safety layer's learned current predictor",
        description="Run generated level-3 and level-4 episodes with a policy, record what "
        "each vessel measures of the current and the true field around it, and train the "
        "predictor that the safety layer's 'learned' and 'linear+learned' current models "
        "use (see docs/safety.md). The default settings make models/current-grid.npz.")
    pc.add_argument("--out", required=True, type=output_file(".npz"),
                    help="predictor file to write (.npz)")
    pc.add_argument("--epochs", type=_positive_int, default=12, help="training epochs")
    pc.add_argument("--hidden", type=_positive_int, default=256,
                    help="units in each of the two hidden layers (default: 256)")
    pc.add_argument("--episodes", type=_positive_int, default=None, metavar="N",
                    help="episodes per generated set (default: 300 per obstacle set, 100 "
                    "per obstacle-free set)")
    pc.add_argument("--data-scale", type=float, default=1.0, metavar="X",
                    help="episodes per generated set times X (default 1; ignored with "
                    "--episodes)")
    pc.add_argument("--seed", type=_non_negative_int, default=0,
                    help="seed of the training and of the policy's quantile draws")
    pc.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    pc.add_argument("--no-progress", action="store_true", help="no progress lines")
    pc.set_defaults(func=cmd_current)


# --------------------------------------------------------------------------- train


def _seeds_arg(text: str) -> list[int]:
    from asvnav.training.sweep import seeds_argument

    return seeds_argument(text)


def _ray_address(text: str) -> str:
    from asvnav.cluster import check_address

    return check_address(text)


def read_run_config(run_dir: Path) -> C.TrainConfig:
    """The config.json of a run directory, validated. Raises UserError."""
    if not run_dir.is_dir():
        raise UserError(f"{run_dir}: no such run directory")
    from asvnav.paths import read_json_object

    path = run_dir / "config.json"
    if not path.exists() and not path.is_symlink():
        raise UserError(f"{run_dir}: not a training run (no config.json)")
    data = read_json_object(path)
    try:
        return C.from_dict(data, source=str(path))
    except (ValueError, TypeError) as exc:
        raise UserError(str(exc)[:500]) from None


def resume_config(run_dir: Path, overrides: dict[str, Any]) -> C.TrainConfig:
    """The run's config with the runtime overrides applied; any other override that
    differs from the run's config is an error (a resumed run keeps its config)."""
    cfg = read_run_config(run_dir)
    current = C.to_dict(cfg)
    bad = {k: v for k, v in overrides.items() if k not in C.RUNTIME_FIELDS and current[k] != v}
    if bad:
        what = ", ".join(f"--{k.replace('_', '-')} {v} (run has {current[k]})"
                         for k, v in bad.items())
        raise UserError(f"{run_dir}: {what}: a resumed run keeps its config; only "
                        f"{', '.join(sorted(C.RUNTIME_FIELDS))} may change")
    if not (run_dir / "checkpoints" / "latest.pt").is_file():
        raise UserError(f"{run_dir}: no checkpoint to resume from "
                        "(checkpoints/latest.pt is missing)")
    try:  # checked as a fresh run's config is (with the runtime overrides)
        cfg = C.validate(dataclasses.replace(cfg, **{k: v for k, v in overrides.items()
                                                     if k in C.RUNTIME_FIELDS}))
        C.check_generation(cfg)
        return cfg
    except (ValueError, TypeError) as exc:
        raise UserError(f"bad config: {exc}") from None


def _check_device(cfg: C.TrainConfig) -> None:
    import torch

    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise UserError("--device cuda: no CUDA device is available to torch here")


def _train_one(job: tuple[dict[str, Any], str, bool, int | None, bool, int | None]
               ) -> dict[str, Any]:
    """Worker entry point (also used in-process): train one run."""
    cfg_dict, run_dir, resume, until, progress, position = job
    from asvnav.training.trainer import train

    logging.basicConfig(level=logging.WARNING)
    return train(C.from_dict(cfg_dict), run_dir, resume=resume, until=until,
                 progress=progress, progress_position=position)


def cmd_train(args: argparse.Namespace) -> int:
    overrides = C.overrides_from_args(args)
    progress = not args.no_progress
    if args.procs < 1:
        raise UserError(f"--procs must be >= 1, got {args.procs}")
    if args.until is not None and args.until < 1:
        raise UserError(f"--until must be >= 1, got {args.until}")
    if args.seeds:  # each item is a seed or an inclusive range
        args.seeds = [s for group in args.seeds for s in group]
    if args.resume:
        if args.ray:
            raise UserError("--ray cannot be used with --resume (give --seeds and --ray "
                            "again instead: the runs resume where they stopped)")
        if args.seeds:
            raise UserError("--seeds cannot be used with --resume (a run has one seed)")
        run_dir = Path(args.resume)
        cfg = resume_config(run_dir, overrides)
        _check_device(cfg)
        res = _train_one((C.to_dict(cfg), str(run_dir), True, args.until, progress, None))
        _report([res])
        return 0

    if args.seeds and "seed" in overrides:
        raise UserError("give either --seed or --seeds, not both")
    try:
        base = C.validate(C.TrainConfig(**overrides))
        C.check_generation(base)  # before a run directory exists
    except (ValueError, TypeError) as exc:
        raise UserError(f"bad config: {exc}") from None
    _check_device(base)
    seeds = args.seeds or [base.seed]
    if len(set(seeds)) != len(seeds):
        raise UserError(f"--seeds has duplicates: {seeds}")
    from asvnav.training.trainer import new_run_dir

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out}: exists and is not a directory")
    if args.ray:
        return _train_on_ray(base, seeds, out, args)
    jobs = []
    for i, seed in enumerate(seeds):
        cfg = dataclasses.replace(base, seed=seed)
        run_dir = new_run_dir(out, cfg)
        print(f"run {run_dir}")
        position = i if args.procs > 1 and len(seeds) > 1 else None
        jobs.append((C.to_dict(cfg), str(run_dir), False, args.until, progress, position))
    if args.procs > 1 and len(jobs) > 1:
        from asvnav.training.sweep import run_in_processes

        # a worker that dies (killed, out of memory) is an error naming its run, not a wait
        results = run_in_processes(_train_one, jobs, min(args.procs, os.cpu_count() or 1),
                                   [job[1] for job in jobs],
                                   hint="the other runs were stopped (a run with a "
                                   "checkpoint continues with --resume RUN_DIR)")
    else:
        results = [_train_one(job) for job in jobs]
    _report(results)
    return 0


def _train_on_ray(base: C.TrainConfig, seeds: list[int], out: Path,
                  args: argparse.Namespace) -> int:
    """--ray: one Ray task per seed (asvnav.training.sweep), resumable run directories."""
    from asvnav.training.sweep import SeedJob, run_jobs
    from asvnav.training.trainer import run_name

    jobs = []
    for seed in seeds:
        cfg = dataclasses.replace(base, seed=seed)
        name = run_name(cfg).rsplit("__", 1)[0]  # {schedule}__{algo}__{seed}
        jobs.append(SeedJob("", seed, C.to_dict(cfg), str(out / name), args.until))
        print(f"run {out / name}")
    results = run_jobs(jobs, args.ray, progress=not args.no_progress)
    _report(results)
    return 0


def _report(results: list[dict[str, Any]]) -> None:
    for r in results:
        sr = r.get("eval_success_rate")
        best = r.get("best_success_rate")
        state = "finished" if r.get("finished") else "stopped (resume with --resume)"
        last = "-" if sr is None else f"{sr:.3f}"
        top = "-" if best is None else f"{best:.3f}"
        print(f"{r['run_dir']}: step {r['step']:,}, {state}; last eval success {last}, "
              f"best {top}")


# --------------------------------------------------------------------------- plot


def _positive_int(text: str) -> int:
    from asvnav.argtypes import positive_int

    return positive_int(text)


def _non_negative_int(text: str) -> int:
    from asvnav.argtypes import non_negative_int

    return non_negative_int(text)


def cmd_current(args: argparse.Namespace) -> int:
    from asvnav.training.current_model import CurrentTrainConfig, train_current_model

    out = Path(args.out)
    if out.exists() and not args.overwrite:
        raise UserError(f"{out} exists: use --overwrite to replace it")
    if args.hidden > 4096:
        raise UserError(f"--hidden {args.hidden}: at most 4096 units")
    cfg = CurrentTrainConfig(epochs=args.epochs, seed=args.seed, hidden=args.hidden)
    if not (math.isfinite(args.data_scale) and 0 < args.data_scale <= 20):
        raise UserError(f"--data-scale {args.data_scale}: must be in (0, 20]")
    if args.episodes is not None:
        cfg = dataclasses.replace(cfg, sets=tuple((lv, ob, args.episodes, sd)
                                                  for lv, ob, _n, sd in cfg.sets),
                                  chunk=min(cfg.chunk, args.episodes))
    elif args.data_scale != 1.0:
        cfg = dataclasses.replace(cfg, sets=tuple(
            (lv, ob, max(1, round(n * args.data_scale)), sd) for lv, ob, n, sd in cfg.sets))
    say = None if args.no_progress else (lambda msg: print(msg, flush=True))
    predictor, report = train_current_model(cfg, progress=say)
    predictor.save(out)
    print(f"wrote {out}: {report['decisions']:,} decisions, validation error "
          f"{report['validation_error']:.4f} (m/s)^2 against {report['constant_error']:.4f} "
          f"for a constant current ({report['data_s']:.0f} s data, {report['train_s']:.0f} s "
          "training)")
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from asvnav.training.plot import plot_learning_curves

    out = plot_learning_curves(args.runs, args.out, title=args.title)
    print(f"wrote {out}")
    return 0
