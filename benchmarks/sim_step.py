"""Simulator speed: single-environment step time and batched vessel-steps per second.

(a) one environment of the heaviest evaluation class (7 vessels, 8 vortices, 8 obstacles),
    time per `BatchSim.step` call; target <= 0.1 ms (the reference takes about 52 ms).
(b) batched throughput in vessel-steps/s at E = 1, 64, 256 on one thread, and at E = 256
    on every core; targets >= 500,000 on one core and >= 1,000,000 on two.

Ends with one JSON line of the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from asvnav.sim import BatchSim, generate_scenario
from asvnav.sim.kernels import HAVE_NUMBA


def heavy_scenarios(n: int, seed: int = 0) -> list:
    """n scenarios with 7 vessels, 8 vortices, 8 obstacles (start-goal >= 40 m)."""
    rng = np.random.default_rng(seed)
    return [generate_scenario(rng, 7, 8, 8, 40.0) for _ in range(n)]


def measure(n_envs: int, steps: int, threads: int, scenarios: list) -> tuple[float, float]:
    """(seconds per step call, vessel-steps per second) over `steps` steps with auto-reset."""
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
    return elapsed / steps, vessel_steps / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=2000, help="steps per measurement")
    args = parser.parse_args()
    print(f"numba: {HAVE_NUMBA}, cores: {os.cpu_count()}")
    scs = heavy_scenarios(64)
    single, _ = min((measure(1, args.steps, 1, scs) for _ in range(3)), key=lambda r: r[0])
    print(f"(a) single env, 7 vessels / 8 vortices / 8 obstacles: {single * 1e3:.4f} ms/step "
          f"(target <= 0.1 ms; reference ~52 ms -> {0.052 / single:,.0f}x)")
    rates: dict[str, float] = {}
    for n_envs in (1, 64, 256):
        steps = max(50, args.steps * 4 // n_envs) if n_envs > 1 else args.steps
        _, rate = max((measure(n_envs, steps, 1, scs) for _ in range(3)), key=lambda r: r[1])
        rates[str(n_envs)] = rate
        print(f"(b) E={n_envs:4d}, 1 thread : {rate:,.0f} vessel-steps/s")
    threads = os.cpu_count() or 1
    _, par = max((measure(256, max(50, args.steps // 64), threads, scs) for _ in range(3)),
                 key=lambda r: r[1])
    print(f"(b) E= 256, {threads} threads: {par:,.0f} vessel-steps/s "
          f"({par / rates['256']:.2f}x one thread)")
    print(json.dumps({"single_step_ms": single * 1e3, "vessel_steps_per_s": rates,
                      "vessel_steps_per_s_all_cores": {"256": par, "threads": threads}}))


if __name__ == "__main__":
    main()
