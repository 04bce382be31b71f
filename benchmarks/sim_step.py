"""Simulator speed: single-environment step time and batched vessel-steps per second.

(a) one environment of the heaviest evaluation class (7 vessels, 8 vortices, 8 obstacles),
    time per `BatchSim.step` call, timed only on steps that start with all 7 vessels active
    (random actions make vessels collide and leave; an environment that lost one is reloaded,
    untimed). Mean, p50 and p99 of every timed step, one measurement (no best-of-N).
    Target: <= 0.1 ms. Beside it, the same step time with the JIT off (pure Python, the
    same code; ASVNAV_NO_JIT=1 in a subprocess), measured in the same run as the baseline.
    The paper authors' implementation is not timed: ../shared/reference holds its outputs
    (traces, decisions, weights), not its code, so no ratio to it is printed.
(b) batched throughput in vessel-steps/s (active vessels only) at E = 1, 64, 256 on one
    thread, and at E = 256 on every core, with environments reloaded as they finish
    (untimed); the mean number of active vessels per environment is printed beside each
    figure. Targets: >= 500,000 on one core and >= 1,000,000 on two.

Ends with one JSON line of the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

from asvnav.sim import BatchSim, generate_scenario
from asvnav.sim.kernels import HAVE_NUMBA


def heavy_scenarios(n: int, seed: int = 0) -> list:
    """n scenarios with 7 vessels, 8 vortices, 8 obstacles (start-goal >= 40 m)."""
    rng = np.random.default_rng(seed)
    return [generate_scenario(rng, 7, 8, 8, 40.0) for _ in range(n)]


def measure_full(steps: int, scenarios: list) -> dict[str, float]:
    """Single env: seconds per step over `steps` steps that each start with all 7 vessels
    active; {"mean_s", "p50_s", "p99_s", "reloads"}."""
    sim = BatchSim(1, time_limit=10**9, threads=1)
    k = 0
    sim.reset([scenarios[0]])
    rng = np.random.default_rng(1)
    sim.step(rng.integers(0, 9, size=(1, sim.R)))  # compile / warm up
    times = np.empty(steps)
    reloads = 0
    n = 0
    while n < steps:
        if not sim.running[0] or int(sim.active[0].sum()) < 7:
            k += 1
            reloads += 1
            sim.reset_at(0, scenarios[k % len(scenarios)])
            continue
        actions = rng.integers(0, 9, size=(1, sim.R))
        t0 = time.perf_counter()
        sim.step(actions)
        times[n] = time.perf_counter() - t0
        n += 1
    return {"mean_s": float(times.mean()), "p50_s": float(np.percentile(times, 50)),
            "p99_s": float(np.percentile(times, 99)), "reloads": reloads}


def measure_batch(n_envs: int, steps: int, threads: int, scenarios: list
                  ) -> tuple[float, float]:
    """(vessel-steps per second, mean active vessels per env) over `steps` steps, finished
    envs reloaded (untimed)."""
    sim = BatchSim(n_envs, time_limit=10**9, threads=threads)
    sim.reset([scenarios[e % len(scenarios)] for e in range(n_envs)])
    rng = np.random.default_rng(1)
    actions = rng.integers(0, 9, size=(steps, n_envs, sim.R))
    sim.step(actions[0])  # compile / warm up
    vessel_steps = 0
    elapsed = 0.0
    for t in range(steps):
        n_active = int(sim.active.sum())
        t0 = time.perf_counter()
        sim.step(actions[t])
        elapsed += time.perf_counter() - t0
        vessel_steps += n_active
        if not sim.running.all():  # keep every env full: reload finished ones (untimed)
            for e in np.flatnonzero(~sim.running):
                sim.reset_at(int(e), scenarios[(t + int(e)) % len(scenarios)])
    return vessel_steps / elapsed, vessel_steps / (steps * n_envs)


def no_jit_baseline(steps: int) -> dict[str, float] | None:
    """`measure_full` in a subprocess with ASVNAV_NO_JIT=1 (None if that fails)."""
    code = ("import json, sys; sys.path.insert(0, sys.argv[1]); import sim_step as b; "
            "print(json.dumps(b.measure_full(int(sys.argv[2]), b.heavy_scenarios(64))))")
    env = dict(os.environ, ASVNAV_NO_JIT="1")
    res = subprocess.run([sys.executable, "-c", code, os.path.dirname(os.path.abspath(__file__)),
                          str(steps)], capture_output=True, text=True, env=env, timeout=600)
    if res.returncode != 0:
        print(f"no-JIT baseline failed: {res.stderr.strip()[-300:]}", file=sys.stderr)
        return None
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=2000, help="steps per measurement")
    parser.add_argument("--baseline-steps", type=int, default=100,
                        help="timed steps of the pure-Python baseline (slow)")
    args = parser.parse_args()
    print(f"numba: {HAVE_NUMBA}, cores: {os.cpu_count()}, "
          f"load average: {os.getloadavg()[0]:.2f} (a shared machine: figures vary)")
    scs = heavy_scenarios(64)
    full = measure_full(args.steps, scs)
    base = no_jit_baseline(args.baseline_steps)
    ratio = f"{base['mean_s'] / full['mean_s']:,.0f}x faster" if base else "not measured"
    print(f"(a) single env, all 7 vessels active (8 vortices, 8 obstacles): mean "
          f"{full['mean_s'] * 1e3:.4f} ms/step, p50 {full['p50_s'] * 1e3:.4f}, p99 "
          f"{full['p99_s'] * 1e3:.4f} ms ({args.steps} steps, {full['reloads']} reloads; "
          f"target <= 0.1 ms)")
    if base:
        print(f"    baseline, JIT off (pure Python): mean {base['mean_s'] * 1e3:.3f} ms/step "
              f"({args.baseline_steps} steps) -> the JIT path is {ratio}")
    print("    reference implementation: not timed (../shared/reference has its outputs, "
          "not its code)")
    rates: dict[str, float] = {}
    active: dict[str, float] = {}
    for n_envs in (1, 64, 256):
        steps = max(50, args.steps * 4 // n_envs) if n_envs > 1 else args.steps
        rates[str(n_envs)], active[str(n_envs)] = measure_batch(n_envs, steps, 1, scs)
        print(f"(b) E={n_envs:4d}, 1 thread : {rates[str(n_envs)]:,.0f} vessel-steps/s "
              f"(mean {active[str(n_envs)]:.2f} of 7 vessels active)")
    threads = os.cpu_count() or 1
    par, par_active = measure_batch(256, max(50, args.steps // 64), threads, scs)
    print(f"(b) E= 256, {threads} threads: {par:,.0f} vessel-steps/s "
          f"({par / rates['256']:.2f}x one thread; mean {par_active:.2f} active)")
    print(json.dumps({
        "single_step_all7_mean_ms": full["mean_s"] * 1e3,
        "single_step_all7_p50_ms": full["p50_s"] * 1e3,
        "single_step_all7_p99_ms": full["p99_s"] * 1e3,
        "no_jit_step_all7_mean_ms": base["mean_s"] * 1e3 if base else None,
        "vessel_steps_per_s": rates, "mean_active_vessels": active,
        "vessel_steps_per_s_all_cores": {"256": par, "threads": threads,
                                         "mean_active_vessels": par_active}}))


if __name__ == "__main__":
    main()
