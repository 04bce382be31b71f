"""`asvnav evaluate`: run a policy on a scenario set, as the paper measures it."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from asvnav.argtypes import non_negative_int, output_file, positive_int
from asvnav.errors import UserError, printable
from asvnav.paths import write_bytes_atomic

if TYPE_CHECKING:
    from asvnav.cluster import RayExecutor


def register(sub: argparse._SubParsersAction) -> None:
    """Add the `evaluate` command."""
    p = sub.add_parser(
        "evaluate", help="evaluate a policy on a scenario set (success, time, energy)",
        description="Run a policy on every scenario of a scenario file in the in-process "
        "simulator, batched across scenarios and spread over processes, and write "
        "results.json with a per-level summary and every episode (outcomes, time, energy, "
        "trajectories). An episode succeeds only if every vessel reaches its goal in time.")
    p.add_argument("--scenarios", required=True,
                   help="scenario file, or paper:obstacles / paper:no-obstacles")
    p.add_argument("--levels", type=non_negative_int, nargs="+", default=None, metavar="L",
                   help="only these levels (default: all)")
    p.add_argument("--limit", type=positive_int, default=None,
                   help="only the first N scenarios (after --levels)")
    p.add_argument("--policy", required=True, help="apf, rvo, steer, iqn, adaptive-iqn, dqn")
    p.add_argument("--model", default=None, help="ONNX model file for learned policies")
    p.add_argument("--risk", default=None,
                   help="learned IQN: greedy, adaptive, or a CVaR level phi in (0, 1]")
    p.add_argument("--taus", choices=["random", "grid"], default=None,
                   help="IQN quantile samples (default random, seeded)")
    seeds = p.add_mutually_exclusive_group()
    seeds.add_argument("--seed", type=non_negative_int, default=0,
                       help="seed of the policies' randomness")
    seeds.add_argument("--seeds", type=non_negative_int, nargs="+", default=None,
                       metavar="S", help="evaluate once per seed and report the mean and "
                       "spread over seeds per level")
    add_shield_args(p)
    p.add_argument("--time-limit", type=positive_int, default=360,
                   help="steps of 0.5 s (default 360)")
    p.add_argument("--workers", type=positive_int, default=None,
                   help="processes (default: all cores)")
    p.add_argument("--no-trajectories", action="store_true",
                   help="leave trajectories out of results.json (much smaller)")
    add_ray_argument(p)
    p.add_argument("--out", default=None, type=output_file(".json"),
                   help="output JSON (default out/results.json); an existing file is kept "
                   "unless --overwrite")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing --out (checked before anything runs)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_evaluate)


#: The parameters of the safety layer, as `--shield-<name>` options (see add_shield_args).
SHIELD_OPTIONS = ("horizon", "margin", "margin_per_current", "current", "current_model")


def add_shield_args(p: argparse.ArgumentParser, note: str = "", flag: bool = True) -> None:
    """--shield (unless not `flag`) and its parameters (see asvnav.policies.shield); note:
    added to the group's title (when the options apply)."""
    g = p.add_argument_group("safety layer (asvnav.policies.shield)" +
                             (f"; {note}" if note else ""))
    if flag:
        g.add_argument("--shield", action="store_true",
                       help="put the policy behind the safety layer (same as the policy "
                       "name with '+shield')")
    g.add_argument("--shield-horizon", type=float, default=None, metavar="S",
                   help="prediction horizon in seconds (default 4.0)")
    g.add_argument("--shield-margin", type=float, default=None, metavar="M",
                   help="clearance in metres a safe action must keep (default 1.0)")
    g.add_argument("--shield-margin-per-current", type=float, default=None, metavar="T",
                   help="the margin grows by T seconds times the measured current speed "
                   "(default 0.0)")
    g.add_argument("--shield-current", default=None,
                   choices=["constant", "linear", "vortex", "learned", "linear+learned"],
                   help="current model of the prediction (default linear+learned: an action "
                   "is safe only if it is under both the fitted gradient and the learned "
                   "predictor's field)")
    g.add_argument("--shield-current-model", default=None, metavar="FILE",
                   help="the learned current predictor (.npz, from `asvnav train current`; "
                   "default: the shipped models/current-grid.npz)")


def shield_options(args: argparse.Namespace) -> list[str]:
    """The safety-layer options given on the command line, as "--shield..." names."""
    given = ["--shield"] if getattr(args, "shield", False) else []
    return given + ["--shield-" + k.replace("_", "-") for k in SHIELD_OPTIONS
                    if getattr(args, f"shield_{k}", None) is not None]


def shield_argv(params: dict[str, Any]) -> list[str]:
    """The `--shield-<name> VALUE` options of the shield_* entries of `params` (as
    `shielded_policy` returns them), for a vessel process's command line."""
    argv = []
    for k in SHIELD_OPTIONS:
        if params.get(f"shield_{k}") is not None:
            argv += ["--shield-" + k.replace("_", "-"), str(params[f"shield_{k}"])]
    return argv


def shielded_policy(args: argparse.Namespace, policy: str, params: dict) -> tuple[str, dict]:
    """(policy name, params) with the --shield options applied. Raises UserError."""
    from asvnav.policies.base import SHIELD_SUFFIX

    extra = {f"shield_{k}": getattr(args, f"shield_{k}", None) for k in SHIELD_OPTIONS}
    extra = {k: v for k, v in extra.items() if v is not None}
    if getattr(args, "shield", False) and not policy.endswith(SHIELD_SUFFIX):
        policy += SHIELD_SUFFIX
    if extra and not policy.endswith(SHIELD_SUFFIX):
        raise UserError(f"{', '.join('--' + k.replace('_', '-') for k in extra)}: only "
                        "with --shield (or a policy name ending in +shield)")
    return policy, {**params, **extra}


def add_ray_argument(p: argparse.ArgumentParser) -> None:
    """`--ray ADDRESS|auto|local`: run the work units as Ray tasks (the `cluster` extra)."""
    from asvnav.cluster import check_address

    p.add_argument("--ray", default=None, type=check_address, metavar="ADDRESS",
                   help="run the chunks of 20 scenarios as Ray tasks: local (a private "
                   "Ray instance on this machine), auto (the cluster this machine joined) "
                   "or the head's HOST:PORT; results identical to a run without --ray")


def policy_params(args: argparse.Namespace, policy: str | None = None) -> dict:
    """Policy constructor parameters from --model/--risk/--taus (only those given).

    With `policy`, parameters that policy does not take are an error (e.g. --model with
    apf). Raises UserError."""
    params: dict = {}
    if args.model is not None:
        model = Path(args.model)
        if model.is_dir():
            raise UserError(f"{model}: is a directory, not a model file")
        if not model.is_file():
            raise UserError(f"{model}: no such model file")
        params["model"] = args.model
    if getattr(args, "risk", None) is not None:  # `demo` has no --risk
        risk: str | float = args.risk
        if risk not in ("greedy", "adaptive"):
            try:
                risk = float(risk)
            except ValueError:
                raise UserError(f"--risk must be greedy, adaptive or a number in (0, 1], "
                                f"got {args.risk!r}") from None
            if not 0.0 < risk <= 1.0:
                raise UserError(f"--risk {risk} is outside (0, 1]")
        params["risk"] = risk
    if getattr(args, "taus", None) is not None:
        params["taus"] = args.taus
    if policy is not None:
        from asvnav.policies.base import unexpected_params

        try:
            extra = unexpected_params(policy, params)
        except ValueError as exc:
            raise UserError(str(exc)) from None
        if extra:
            raise UserError(f"policy {policy!r} takes no "
                            f"{', '.join('--' + k for k in extra)} (those go with a learned "
                            "policy: iqn, adaptive-iqn, dqn)")
    return params


@contextlib.contextmanager
def ray_executor(address: str | None, workers: int | None = None
                 ) -> Iterator[RayExecutor | None]:
    """None without --ray; else connected to Ray, a RayExecutor for `evaluate_runs`'s
    chunk jobs (ray is imported only here). A chunk whose first attempt was lost (its
    worker or node died) prints a one-line notice when its retry finishes; its retry
    record (`RayExecutor.retries`) gets the chunk's `chunk_info`."""
    if address is None:
        yield None
        return
    from tqdm import tqdm
    from tqdm.contrib.logging import logging_redirect_tqdm

    from asvnav.cluster import RayExecutor, connect
    from asvnav.policies.evaluate import chunk_info

    def on_retry(job: Any, retry: dict[str, Any]) -> None:
        retry["chunk"] = info = chunk_info(job)
        tqdm.write(f"Ray: {retry_text(info, retry)}")

    with connect(address, num_cpus=workers) as cluster:
        print(cluster.describe())
        executor = RayExecutor(on_retry=on_retry,
                               describe=lambda job: chunk_text(chunk_info(job)))
        with logging_redirect_tqdm():  # -v lines (a result per task) above the bar
            yield executor
        used = executor.tasks_per_node
        n = len(executor.retries)
        print(f"Ray: {sum(used.values())} tasks on {len(used)} node"
              f"{'s' * (len(used) != 1)} ({', '.join(str(n) for n in sorted(used.values()))})"
              f"{f', {n} retried' if n else ''}")


def chunk_text(info: dict[str, Any]) -> str:
    """A chunk's name for messages, from its `chunk_info`."""
    return (f"chunk {info['chunk']} of {info['policy']} seed {info['seed']} (episodes "
            f"{info['first_index']}-{info['first_index'] + info['episodes'] - 1})")


def retry_text(info: dict[str, Any], retry: dict[str, Any]) -> str:
    """One line about a retried chunk (see `ray_executor`)."""
    starts = retry["starts"]
    lost = [f"attempt {s.get('attempt')} on node {str(s.get('node'))[:8]}"
            for s in starts[:-1]]
    unnoted = int(retry["attempts"]) - len(starts)  # died before noting their start
    if unnoted > 0 and retry.get("starts_complete", True):
        lost.append(f"{unnoted} attempt{'s' * (unnoted != 1)} that died before noting "
                    f"{'its node' if unnoted == 1 else 'their nodes'}")
    last = starts[-1] if starts else {}
    return (f"{chunk_text(info)} was retried:"
            f" {', '.join(lost) or 'an earlier attempt'} was lost (its worker or node died);"
            f" attempt {retry['attempts']} on node {str(last.get('node'))[:8]} gave its "
            "result")


def cmd_evaluate(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from asvnav import __version__
    from asvnav.policies.base import policy_names
    from asvnav.policies.evaluate import (
        EvalRun,
        PolicySpec,
        evaluate_runs,
        format_seeds_table,
        format_table,
        summarize,
        summarize_seeds,
    )
    from asvnav.sim.files import load_scenarios
    from asvnav.sim.scenario import ScenarioError

    if args.policy not in policy_names():
        raise UserError(f"unknown policy {args.policy!r}; choose one of "
                        f"{', '.join(policy_names())}")
    try:
        scenarios = load_scenarios(args.scenarios)
    except ScenarioError as exc:
        raise UserError(str(exc)) from None
    if args.levels is not None:
        scenarios = [s for s in scenarios if s.level in set(args.levels)]
        if not scenarios:
            raise UserError(f"no scenario of level {args.levels} in {args.scenarios}")
    if args.limit is not None:
        scenarios = scenarios[: args.limit]
    name, params = shielded_policy(args, args.policy, policy_params(args, args.policy))
    spec = PolicySpec(name, params)
    seeds = args.seeds if args.seeds is not None else [args.seed]
    if len(set(seeds)) != len(seeds):
        raise UserError(f"--seeds repeats a seed: {' '.join(map(str, seeds))}")
    try:  # fail fast, in this process, on a bad model or parameter
        spec.build(seed=seeds[0])
    except (ValueError, TypeError, OSError) as exc:
        raise UserError(f"cannot create policy {name!r}: {exc}") from None
    if args.out is None:  # the default, made once the arguments are known to be good
        from asvnav.paths import check_output_file

        args.out = check_output_file("out/results.json", (".json",))
    if os.path.lexists(args.out) and not args.overwrite:  # an hour's evaluation, say
        raise UserError(f"{printable(args.out, 300)} exists: refusing to replace results "
                        "(use --overwrite, or another --out)")
    t0 = time.perf_counter()
    with ray_executor(args.ray, args.workers) as ray_ex, \
            tqdm(total=len(scenarios) * len(seeds), unit="ep", desc=f"evaluate {name}",
                 disable=args.no_progress) as bar:
        # every seed's chunks are work units of one executor call (processes or Ray)
        runs = [EvalRun(scenarios, spec, seed) for seed in seeds]
        per_seed = dict(zip(seeds, evaluate_runs(
            runs, time_limit=args.time_limit, workers=args.workers,
            keep_trajectories=not args.no_trajectories, progress=bar.update,
            executor=None if ray_ex is None else ray_ex.map), strict=True))
    wall = time.perf_counter() - t0
    summaries = {seed: summarize(recs) for seed, recs in per_seed.items()}
    out: dict = {
        "asvnav_version": __version__,
        "scenarios": str(args.scenarios),
        "policy": name,
        "policy_params": spec.params,
        "time_limit": args.time_limit,
    }
    title = f"{name} on {args.scenarios}"
    if args.seeds is None:
        records = per_seed[args.seed]
        out.update(seed=args.seed, summary=summaries[args.seed], episodes=records)
        table = format_table(summaries[args.seed],
                             title=f"{title} ({len(records)} episodes, {wall:.1f} s)")
    else:
        over = summarize_seeds(list(summaries.values()))
        out.update(seeds=seeds, summary_over_seeds=over,
                   per_seed={str(k): {"summary": v, "episodes": per_seed[k]}
                             for k, v in summaries.items()})
        table = format_seeds_table(over, title=f"{title} (seeds {' '.join(map(str, seeds))}, "
                                               f"{len(scenarios)} episodes each, {wall:.1f} s)")
    if ray_ex is not None:  # how it ran (the results above do not depend on it)
        out["ray"] = {"address": args.ray, **ray_ex.report()}
    path = Path(args.out)
    write_bytes_atomic(path, json.dumps(out).encode())
    print(table)
    print(f"wrote {path}")
    return 0
