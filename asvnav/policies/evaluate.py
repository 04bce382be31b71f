"""The evaluation harness: run a policy on a set of scenarios and measure it as the paper does.

Scenarios are cut into fixed chunks of `CHUNK` consecutive scenarios. Each chunk is one
batched simulation with its own policy instance, seeded from (seed, chunk index), so the
results do not depend on how many worker processes share the chunks.

Metrics (paper section V):
- an episode succeeds only if every vessel reaches its goal within the time limit;
- travel time: 0.5 s per action while the vessel is active;
- energy: the sum over the vessel's actions of |a|/0.4 + |w|/(pi/6);
- time and energy statistics are over vessels that reached their goal.
"""

from __future__ import annotations

import inspect
import math
import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Protocol, cast

import numpy as np

from asvnav.policies.base import Policy, make_policy, resolve_factory
from asvnav.sim import kernels as K
from asvnav.sim.batch import EVAL_TIME_LIMIT, BatchSim
from asvnav.sim.layout import action_energy
from asvnav.sim.scenario import Scenario

#: Scenarios per chunk (one batched simulation, one policy instance).
CHUNK = 20


@dataclass
class PolicySpec:
    """How to build a policy in a worker process: a registry name and its parameters."""

    name: str
    params: dict[str, Any] = field(default_factory=dict)

    def build(self, seed: int) -> Policy:
        """Create the policy; pass `seed` if its factory takes one."""
        params = dict(self.params)
        factory = resolve_factory(self.name)
        try:
            sig = inspect.signature(factory)
            takes_seed = "seed" in sig.parameters or any(
                p.kind is inspect.Parameter.VAR_KEYWORD for p in sig.parameters.values())
        except (TypeError, ValueError):
            takes_seed = False
        if takes_seed and "seed" not in params:
            params["seed"] = seed
        return make_policy(self.name, **params)


#: The largest episode key: the episode number of the protocol is a u32.
MAX_EPISODE_KEY = 2**32 - 1


def scenario_key(scenario: Scenario, default: int) -> int:
    """The episode identity that keys a policy's random draws and its per-vessel memory:
    the scenario's index in its file (the ":N" its name ends with, else the index it was
    picked with, FILE:INDEX), else `default`.

    The bridge's in-process source and the vessel processes key by the same number (the
    scenario index of `FILE:INDEX`), so that every path decides alike."""
    head, sep, tail = (scenario.name or "").rpartition(":")
    # ASCII digits only ("²" is a digit to str.isdigit), and what an episode number can be
    # (a u32 on the wire): a name is free text of a scenario file
    if sep and tail.isascii() and tail.isdigit() and len(tail) <= 10 and \
            int(tail) <= MAX_EPISODE_KEY:
        return int(tail)
    if scenario.file_index is not None:
        return int(scenario.file_index)
    return int(default)


def collision_kind(pos: np.ndarray, radius: float, obstacle_pos: np.ndarray,
                   obstacle_r: np.ndarray, others_pos: np.ndarray, others_r: np.ndarray
                   ) -> str:
    """"obstacle", "vessel" or "both": what a vessel at pos [2] of `radius` touches, among
    obstacles obstacle_pos [O, 2] of radii obstacle_r [O] and the other vessels active
    before the step, at others_pos [M, 2] of radii others_r [M] ("obstacle" if neither:
    the simulator's collision test is the same distance test)."""
    d_o = np.hypot(*(obstacle_pos - pos).T) if len(obstacle_pos) else np.zeros(0)
    hit_o = bool(np.any(d_o <= obstacle_r + radius))
    d_v = np.hypot(*(others_pos - pos).T) if len(others_pos) else np.zeros(0)
    hit_v = bool(np.any(d_v <= others_r + radius))
    return "both" if hit_o and hit_v else "vessel" if hit_v else "obstacle"


def collision_kinds(sim: BatchSim, live: np.ndarray, collided: np.ndarray
                    ) -> list[tuple[int, int, str]]:
    """(env, vessel, "obstacle" | "vessel" | "both") for each collision of the step just
    taken. live: bool [E, R] vessels active before the step; collided: bool [E, R]."""
    out = []
    rad = sim.vessel_params[..., K.VP_RADIUS]
    for e, r in np.argwhere(collided):
        n_o = int(sim.n_obstacles[e])
        others = live[e].copy()
        others[r] = False
        kind = collision_kind(sim.pos[e, r], rad[e, r], sim.obstacle_pos[e, :n_o],
                              sim.obstacle_r[e, :n_o], sim.pos[e, others], rad[e, others])
        out.append((int(e), int(r), kind))
    return out


class _KeyedPolicy(Protocol):
    """A policy that also decides by keys (see `rollout`)."""

    def act_keyed(self, obs: np.ndarray, keys: np.ndarray) -> np.ndarray:
        """obs float [B, 39], keys int64 [B, 3] -> int64 [B] actions."""
        ...


def rollout(scenarios: Sequence[Scenario], policy: Policy, time_limit: int = EVAL_TIME_LIMIT,
            keep_trajectories: bool = True, decimals: int = 3,
            first_index: int = 0, on_sim: Callable[[BatchSim], None] | None = None
            ) -> list[dict[str, Any]]:
    """Run every scenario to its end with one batched simulation; one record per episode.

    Keyed policies (`act_keyed`) decide with keys (episode, vessel id, step), the episode
    being `scenario_key(scenario, first_index + e)`; a policy with `reset` is reset first.
    `on_sim(sim)` is called once, after the reset (diagnostics that read the true state,
    such as tools/shield_oracle.py)."""
    E = len(scenarios)
    sim = BatchSim(E, max_vessels=max(s.n_vessels for s in scenarios),
                   max_cores=max(1, max(s.n_cores for s in scenarios)),
                   max_obstacles=max(1, max(s.n_obstacles for s in scenarios)),
                   time_limit=time_limit)
    sim.reset(list(scenarios))
    if on_sim is not None:
        on_sim(sim)
    R = sim.R
    steps = np.zeros((E, R), dtype=np.int64)
    energy = np.zeros((E, R))
    outcome = np.full((E, R), "", dtype=object)
    traj: list[list[list[np.ndarray]]] = [[[sim.pos[e, r].copy()] for r in range(R)]
                                          for e in range(E)]
    actions = np.zeros((E, R), dtype=np.int64)
    keyed = hasattr(policy, "act_keyed")
    if hasattr(policy, "reset"):
        policy.reset()
    episode_keys = np.array([scenario_key(sc, first_index + e)
                             for e, sc in enumerate(scenarios)], dtype=np.int64)
    collision_kind = np.full((E, R), "", dtype=object)
    interventions = np.zeros((E, R), dtype=np.int64)
    t = 0
    while sim.running.any():
        live = sim.active & sim.running[:, None]
        idx = np.argwhere(live)
        obs = sim.obs[live]
        if keyed:
            # (episode index, vessel id, step): the keys the bridge and the vessel processes
            # use too, so that a distributed run reproduces this one exactly
            keys = np.column_stack([episode_keys[idx[:, 0]], idx[:, 1],
                                    np.full(len(idx), t)]).astype(np.int64)
            acts = cast(_KeyedPolicy, policy).act_keyed(obs, keys)
            changed = getattr(policy, "last_changed", None)  # a safety layer's changes
            if changed is not None and len(changed) == len(acts):
                interventions[live] += changed
        else:
            acts = policy.act(obs)
        actions[:] = 0
        actions[live] = acts
        energy[live] += action_energy(acts)
        steps[live] += 1
        res = sim.step(actions)
        t += 1
        if res.collision.any():
            for e, r, kind in collision_kinds(sim, live, res.collision):
                collision_kind[e, r] = kind
        outcome[res.collision] = "collision"
        outcome[res.reached & ~res.collision] = "goal"
        outcome[res.truncated] = "timeout"
        if keep_trajectories:
            for e, r in idx:
                traj[e][r].append(sim.pos[e, r].copy())
    records = []
    dt_action = [[s.vessel_params(i).dt * s.vessel_params(i).n_sub
                  for i in range(s.n_vessels)] for s in scenarios]
    for e, sc in enumerate(scenarios):
        n = sc.n_vessels
        vessels = []
        for r in range(n):
            rec: dict[str, Any] = {
                "outcome": outcome[e, r] or "timeout",
                "steps": int(steps[e, r]),
                "time": float(steps[e, r] * dt_action[e][r]),
                "energy": float(round(energy[e, r], 9)),
            }
            if collision_kind[e, r]:
                rec["collision_with"] = collision_kind[e, r]
            if interventions[e, r]:
                rec["interventions"] = int(interventions[e, r])
            if keep_trajectories:
                rec["trajectory"] = np.round(np.array(traj[e][r]), decimals).tolist()
            vessels.append(rec)
        records.append({
            "scenario": sc.name,
            "index": sc.file_index if sc.file_index is not None else first_index + e,
            "level": sc.level,
            "n_vessels": n,
            "success": all(v["outcome"] == "goal" for v in vessels),
            "collisions": sum(v["outcome"] == "collision" for v in vessels),
            "timeouts": sum(v["outcome"] == "timeout" for v in vessels),
            "collisions_obstacle": sum(v.get("collision_with") in ("obstacle", "both")
                                       for v in vessels),
            "collisions_vessel": sum(v.get("collision_with") in ("vessel", "both")
                                     for v in vessels),
            "interventions": sum(v.get("interventions", 0) for v in vessels),
            "vessels": vessels,
        })
    return records


def chunk_policy(spec: PolicySpec, seed: int, chunk_id: int) -> Policy:
    """The policy that runs chunk `chunk_id`. Keyed policies draw by (seed, episode, vessel,
    step), the same in every path that runs them, so they get `seed` itself; the others
    get a seed of their own per chunk."""
    policy = spec.build(seed=seed)
    if not hasattr(policy, "act_keyed"):
        policy = spec.build(seed=seed * 1_000_003 + chunk_id)
    return policy


def _run_chunk(args: tuple[list[Scenario], PolicySpec, int, int, int, bool]) -> list[dict]:
    scenarios, spec, seed, chunk_id, time_limit, keep = args
    return rollout(scenarios, chunk_policy(spec, seed, chunk_id), time_limit, keep,
                   first_index=chunk_id * CHUNK)


def _run_chunk_timed(args: tuple[list[Scenario], PolicySpec, int, int, int, bool]
                     ) -> tuple[list[dict], float]:
    """(`_run_chunk(args)`, the seconds it took)."""
    t0 = time.perf_counter()
    records = _run_chunk(args)
    return records, time.perf_counter() - t0


def chunk_info(job: tuple[list[Scenario], PolicySpec, int, int, int, bool]) -> dict[str, Any]:
    """What a chunk job of `evaluate_runs` evaluates (for a retry's record): policy, seed,
    chunk number, its first episode index and episode count, its first scenario's name."""
    scenarios, spec, seed, chunk_id, _, _ = job
    return {"policy": spec.name, "seed": seed, "chunk": chunk_id,
            "first_index": chunk_id * CHUNK, "episodes": len(scenarios),
            "first_scenario": scenarios[0].name if scenarios else None}


#: A "map over work units": executor(fn, jobs, on_done) -> [fn(job) for job in jobs], in job
#: order, calling on_done(k) as job k finishes. `process_map` is the local one; a Ray
#: executor (`asvnav.cluster.RayExecutor.map`) runs each job as a Ray task. The jobs and
#: what `fn` does with them are the executor's business only as picklable values.
Executor = Callable[[Callable[[Any], Any], Sequence[Any], Callable[[int], None] | None],
                    list[Any]]


def process_map(fn: Callable[[Any], Any], jobs: Sequence[Any],
                on_done: Callable[[int], None] | None = None,
                workers: int | None = None) -> list[Any]:
    """[fn(job) for job in jobs] in this process (workers <= 1) or a forked process pool."""
    workers = workers or os.cpu_count() or 1
    results: list[Any] = [None] * len(jobs)
    if workers <= 1 or len(jobs) <= 1:
        for k, job in enumerate(jobs):
            results[k] = fn(job)
            if on_done:
                on_done(k)
        return results
    import multiprocessing as mp
    from concurrent.futures import as_completed

    ctx = mp.get_context("fork")
    with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=ctx) as pool:
        futures = {pool.submit(fn, job): k for k, job in enumerate(jobs)}
        for fut in as_completed(futures):
            k = futures[fut]
            results[k] = fut.result()
            if on_done:
                on_done(k)
    return results


def evaluate(scenarios: Sequence[Scenario], spec: PolicySpec, seed: int = 0,
             time_limit: int = EVAL_TIME_LIMIT, workers: int | None = None,
             keep_trajectories: bool = True,
             progress: Callable[[int], None] | None = None,
             executor: Executor | None = None) -> list[dict[str, Any]]:
    """Evaluate a policy on scenarios; episode records in scenario order.

    workers: processes (default: every core). progress(n) is called with episodes done.
    executor: runs the chunk jobs (default: `process_map` with `workers`); the results do
    not depend on it."""
    return evaluate_runs([EvalRun(scenarios, spec, seed)], time_limit, workers,
                         keep_trajectories, progress, executor)[0]


@dataclass
class EvalRun:
    """One evaluation of `evaluate_runs`: a policy on scenarios, with a seed."""

    scenarios: Sequence[Scenario]
    spec: PolicySpec
    seed: int = 0
    chunk_seconds: float = 0.0
    """Filled in by `evaluate_runs`: the time its chunks took, summed (inside the work
    units, wherever they ran)."""


def evaluate_runs(runs: Sequence[EvalRun], time_limit: int = EVAL_TIME_LIMIT,
                  workers: int | None = None, keep_trajectories: bool = True,
                  progress: Callable[[int], None] | None = None,
                  executor: Executor | None = None) -> list[list[dict[str, Any]]]:
    """Several evaluations at once: every run's chunks are work units of one executor
    call, so that seeds x methods x chunks fill a process pool or a Ray cluster together.
    Returns each run's episode records, as `evaluate` of that run alone returns them.

    Runs that share a scenarios object share its chunk lists (an executor that sends each
    distinct object once, like Ray's, then sends each chunk once)."""
    chunked: dict[int, list[list[Scenario]]] = {}
    jobs: list[tuple[list[Scenario], PolicySpec, int, int, int, bool]] = []
    owner: list[int] = []
    for r, run in enumerate(runs):
        chunks = chunked.get(id(run.scenarios))
        if chunks is None:
            sc = run.scenarios
            chunks = chunked[id(sc)] = [list(sc[i:i + CHUNK]) for i in range(0, len(sc), CHUNK)]
        jobs += [(c, run.spec, run.seed, k, time_limit, keep_trajectories)
                 for k, c in enumerate(chunks)]
        owner += [r] * len(chunks)

    def on_done(k: int) -> None:
        if progress:
            progress(len(jobs[k][0]))

    if executor is None:
        results = process_map(_run_chunk_timed, jobs, on_done, workers=workers)
    else:
        results = executor(_run_chunk_timed, jobs, on_done)
    out: list[list[dict[str, Any]]] = [[] for _ in runs]
    for run in runs:
        run.chunk_seconds = 0.0
    for r, (records, seconds) in zip(owner, results, strict=True):
        out[r] += records
        runs[r].chunk_seconds += seconds
    return out


def _stats(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"n": 0, "mean": None, "median": None, "q1": None, "q3": None}
    a = np.asarray(values)
    return {"n": int(a.size), "mean": float(a.mean()), "median": float(np.median(a)),
            "q1": float(np.percentile(a, 25)), "q3": float(np.percentile(a, 75))}


def summarize(records: Sequence[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Summary per level ("0".."4", or "none") and "all": success rate, counts, statistics."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for rec in records:
        key = "none" if rec["level"] is None else str(rec["level"])
        groups.setdefault(key, []).append(rec)
    groups = dict(sorted(groups.items()))
    groups["all"] = list(records)
    out = {}
    for key, recs in groups.items():
        ok = [v for r in recs for v in r["vessels"] if v["outcome"] == "goal"]
        out[key] = {
            "episodes": len(recs),
            "success_rate": (sum(r["success"] for r in recs) / len(recs)) if recs else math.nan,
            "collisions": sum(r["collisions"] for r in recs),
            "collisions_obstacle": sum(r.get("collisions_obstacle", 0) for r in recs),
            "collisions_vessel": sum(r.get("collisions_vessel", 0) for r in recs),
            "timeouts": sum(r["timeouts"] for r in recs),
            "interventions": sum(r.get("interventions", 0) for r in recs),
            "vessels": sum(r["n_vessels"] for r in recs),
            "vessels_reached": len(ok),
            "time": _stats([v["time"] for v in ok]),
            "energy": _stats([v["energy"] for v in ok]),
        }
    return out


def summarize_seeds(per_seed: Sequence[dict[str, dict[str, Any]]]
                    ) -> dict[str, dict[str, Any]]:
    """Per level, over the `summarize` outputs of several seeds: the mean, standard
    deviation (ddof 1), min and max of the success rate, the means of collisions (all, with
    obstacles, between vessels), timeouts and interventions, and the mean of the median
    travel time and energy."""
    out: dict[str, dict[str, Any]] = {}
    levels = list(per_seed[0]) if per_seed else []
    for key in levels:
        rows = [s[key] for s in per_seed if key in s]
        rate = np.array([r["success_rate"] for r in rows], dtype=np.float64)

        def mean_of(name: str, rows: list[dict[str, Any]] = rows) -> float:
            return float(np.mean([r.get(name, 0) for r in rows]))

        def mean_stat(name: str, rows: list[dict[str, Any]] = rows) -> float | None:
            vals = [r[name]["median"] for r in rows if r[name]["median"] is not None]
            return float(np.mean(vals)) if vals else None

        out[key] = {
            "seeds": len(rows), "episodes": rows[0]["episodes"],
            "success_mean": float(rate.mean()),
            "success_std": float(rate.std(ddof=1)) if len(rate) > 1 else 0.0,
            "success_min": float(rate.min()), "success_max": float(rate.max()),
            "collisions_mean": mean_of("collisions"),
            "collisions_obstacle_mean": mean_of("collisions_obstacle"),
            "collisions_vessel_mean": mean_of("collisions_vessel"),
            "timeouts_mean": mean_of("timeouts"),
            "interventions_mean": mean_of("interventions"),
            "time_median_mean": mean_stat("time"),
            "energy_median_mean": mean_stat("energy"),
        }
    return out


def format_seeds_table(summary: dict[str, dict[str, Any]], title: str = "") -> str:
    """A compact text table of a `summarize_seeds` output."""
    lines = [title] if title else []
    lines.append(f"{'level':>6} {'episodes':>8} {'success (mean +- sd, min-max)':>30} "
                 f"{'coll.obst':>9} {'coll.vess':>9} {'timeouts':>8} {'time med':>9} "
                 f"{'energy med':>10}")

    def fmt(x: float | None, spec: str) -> str:
        return "-" if x is None else format(x, spec)

    for key, s in summary.items():
        rate = (f"{s['success_mean'] * 100:5.1f}% +- {s['success_std'] * 100:4.1f} "
                f"({s['success_min'] * 100:.0f}-{s['success_max'] * 100:.0f})")
        lines.append(f"{key:>6} {s['episodes']:>8d} {rate:>30} "
                     f"{s['collisions_obstacle_mean']:>9.1f} {s['collisions_vessel_mean']:>9.1f} "
                     f"{s['timeouts_mean']:>8.1f} {fmt(s['time_median_mean'], '9.1f')} "
                     f"{fmt(s['energy_median_mean'], '10.1f')}")
    return "\n".join(lines)


def format_table(summary: dict[str, dict[str, Any]], title: str = "") -> str:
    """A compact text table of a summary."""
    lines = [title] if title else []
    lines.append(f"{'level':>6} {'episodes':>8} {'success':>8} {'collis.':>8} {'timeouts':>8} "
                 f"{'time med':>9} {'energy med':>10}")

    def fmt(x: float | None, spec: str) -> str:
        return "-" if x is None else format(x, spec)

    for key, s in summary.items():
        lines.append(f"{key:>6} {s['episodes']:>8d} {s['success_rate'] * 100:>7.1f}% "
                     f"{s['collisions']:>8d} {s['timeouts']:>8d} "
                     f"{fmt(s['time']['median'], '9.1f')} {fmt(s['energy']['median'], '10.1f')}")
    return "\n".join(lines)
