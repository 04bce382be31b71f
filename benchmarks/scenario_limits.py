"""What the scenario size limits cost: time per `BatchSim.step` of one environment at the
limits (MAX_VESSELS vessels, MAX_OBSTACLES obstacles, MAX_VORTICES vortices on a 1 km map)
against the paper's heaviest evaluation scenario (7 vessels, 8 obstacles, 8 vortices),
measured in the same run, and the worst evaluation episode that follows (EVAL_TIME_LIMIT
steps). Ends with one JSON line of the figures."""

from __future__ import annotations

import json
import time

import numpy as np

from asvnav.policies.evaluate import EVAL_TIME_LIMIT
from asvnav.sim import BatchSim
from asvnav.sim.files import load_scenarios
from asvnav.sim.scenario import MAX_OBSTACLES, MAX_VESSELS, MAX_VORTICES, Scenario


def at_limits(seed: int = 0) -> Scenario:
    rng = np.random.default_rng(seed)
    side = 1000.0
    return Scenario(
        core_pos=rng.uniform(0, side, (MAX_VORTICES, 2)),
        core_clockwise=rng.random(MAX_VORTICES) < 0.5,
        core_gamma=rng.uniform(15, 32, MAX_VORTICES),
        obstacle_pos=rng.uniform(0, side, (MAX_OBSTACLES, 2)), obstacle_r=np.ones(MAX_OBSTACLES),
        start=rng.uniform(0, side, (MAX_VESSELS, 2)), goal=rng.uniform(0, side, (MAX_VESSELS, 2)),
        init_theta=rng.uniform(0, 6.28, MAX_VESSELS), init_speed=np.zeros(MAX_VESSELS),
    )


def per_step(sc: Scenario, steps: int) -> float:
    sim = BatchSim(1, max_vessels=sc.n_vessels, max_cores=sc.n_cores,
                   max_obstacles=sc.n_obstacles, time_limit=10**9)
    sim.reset([sc])
    rng = np.random.default_rng(1)
    sim.step(rng.integers(0, 9, size=(1, sim.R)))  # compile / warm up
    t0 = time.perf_counter()
    for _ in range(steps):
        sim.step(rng.integers(0, 9, size=(1, sim.R)))
    return (time.perf_counter() - t0) / steps


def main() -> None:
    paper = load_scenarios("paper:obstacles")[450]
    t_paper = per_step(paper, 200)
    t_limit = per_step(at_limits(), 20)
    print(f"paper level 4 ({paper.n_vessels} vessels): {t_paper * 1e3:.3f} ms/step")
    print(f"at the limits ({MAX_VESSELS}/{MAX_OBSTACLES}/{MAX_VORTICES}): "
          f"{t_limit * 1e3:.1f} ms/step, {t_limit / t_paper:.0f}x the paper's; a full "
          f"{EVAL_TIME_LIMIT}-step episode {t_limit * EVAL_TIME_LIMIT:.1f} s")
    print(json.dumps({"paper_ms": t_paper * 1e3, "limits_ms": t_limit * 1e3,
                      "ratio": t_limit / t_paper,
                      "episode_s": t_limit * EVAL_TIME_LIMIT}))


if __name__ == "__main__":
    main()
