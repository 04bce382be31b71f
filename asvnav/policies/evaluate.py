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
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from asvnav.policies.base import Policy, make_policy, resolve_factory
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


def rollout(scenarios: Sequence[Scenario], policy: Policy, time_limit: int = EVAL_TIME_LIMIT,
            keep_trajectories: bool = True, decimals: int = 3,
            first_index: int = 0) -> list[dict[str, Any]]:
    """Run every scenario to its end with one batched simulation; one record per episode."""
    E = len(scenarios)
    sim = BatchSim(E, max_vessels=max(s.n_vessels for s in scenarios),
                   max_cores=max(1, max(s.n_cores for s in scenarios)),
                   max_obstacles=max(1, max(s.n_obstacles for s in scenarios)),
                   time_limit=time_limit)
    sim.reset(list(scenarios))
    R = sim.R
    steps = np.zeros((E, R), dtype=np.int64)
    energy = np.zeros((E, R))
    outcome = np.full((E, R), "", dtype=object)
    traj: list[list[list[np.ndarray]]] = [[[sim.pos[e, r].copy()] for r in range(R)]
                                          for e in range(E)]
    actions = np.zeros((E, R), dtype=np.int64)
    keyed = hasattr(policy, "act_keyed")
    t = 0
    while sim.running.any():
        live = sim.active & sim.running[:, None]
        idx = np.argwhere(live)
        obs = sim.obs[live]
        if keyed:
            # (episode index, vessel id, step): the keys the bridge and the vessel processes
            # use too, so that a distributed run reproduces this one exactly
            keys = np.column_stack([idx[:, 0] + first_index, idx[:, 1],
                                    np.full(len(idx), t)]).astype(np.int64)
            acts = policy.act_keyed(obs, keys)
        else:
            acts = policy.act(obs)
        actions[:] = 0
        actions[live] = acts
        energy[live] += action_energy(acts)
        steps[live] += 1
        res = sim.step(actions)
        t += 1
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
            if keep_trajectories:
                rec["trajectory"] = np.round(np.array(traj[e][r]), decimals).tolist()
            vessels.append(rec)
        records.append({
            "scenario": sc.name,
            "index": first_index + e,
            "level": sc.level,
            "n_vessels": n,
            "success": all(v["outcome"] == "goal" for v in vessels),
            "collisions": sum(v["outcome"] == "collision" for v in vessels),
            "timeouts": sum(v["outcome"] == "timeout" for v in vessels),
            "vessels": vessels,
        })
    return records


def _run_chunk(args: tuple[list[Scenario], PolicySpec, int, int, int, bool]) -> list[dict]:
    scenarios, spec, seed, chunk_id, time_limit, keep = args
    policy = spec.build(seed=seed * 1_000_003 + chunk_id)
    return rollout(scenarios, policy, time_limit, keep, first_index=chunk_id * CHUNK)


def evaluate(scenarios: Sequence[Scenario], spec: PolicySpec, seed: int = 0,
             time_limit: int = EVAL_TIME_LIMIT, workers: int | None = None,
             keep_trajectories: bool = True,
             progress: Callable[[int], None] | None = None) -> list[dict[str, Any]]:
    """Evaluate a policy on scenarios; episode records in scenario order.

    workers: processes (default: every core). progress(n) is called with episodes done.
    """
    chunks = [list(scenarios[i:i + CHUNK]) for i in range(0, len(scenarios), CHUNK)]
    jobs = [(c, spec, seed, k, time_limit, keep_trajectories) for k, c in enumerate(chunks)]
    workers = workers or os.cpu_count() or 1
    results: list[list[dict]] = [[] for _ in jobs]
    if workers <= 1 or len(jobs) <= 1:
        for k, job in enumerate(jobs):
            results[k] = _run_chunk(job)
            if progress:
                progress(len(job[0]))
    else:
        import multiprocessing as mp

        ctx = mp.get_context("fork")
        with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=ctx) as pool:
            futures = {pool.submit(_run_chunk, job): k for k, job in enumerate(jobs)}
            from concurrent.futures import as_completed

            for fut in as_completed(futures):
                k = futures[fut]
                results[k] = fut.result()
                if progress:
                    progress(len(jobs[k][0]))
    return [rec for chunk in results for rec in chunk]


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
            "timeouts": sum(r["timeouts"] for r in recs),
            "vessels": sum(r["n_vessels"] for r in recs),
            "vessels_reached": len(ok),
            "time": _stats([v["time"] for v in ok]),
            "energy": _stats([v["energy"] for v in ok]),
        }
    return out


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
