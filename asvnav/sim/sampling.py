"""Realistic observation samples, for verifying exported models and quantization."""

from __future__ import annotations

import numpy as np

from asvnav.sim.batch import BatchSim
from asvnav.sim.generate import PAPER_SCHEDULE, generate_for_stage
from asvnav.sim.layout import OBS_DIM
from asvnav.sim.scenario import Scenario


def _steer(obs: np.ndarray) -> np.ndarray:
    """Turn toward the goal and keep moving: obs [N, 39] -> actions [N]."""
    bearing = np.arctan2(obs[:, 1], obs[:, 0])
    w_idx = np.where(bearing > 0.1, 2, np.where(bearing < -0.1, 0, 1))
    a_idx = np.where(np.hypot(obs[:, 2], obs[:, 3]) < 1.5, 2, 1)
    return a_idx * 3 + w_idx


def sample_observations(n: int, seed: int = 0, n_envs: int = 16,
                        random_fraction: float = 0.3) -> np.ndarray:
    """n observations float64 [n, 39] from rollouts on the paper's curriculum settings.

    Scenarios cycle through the six curriculum stages; vessels steer to their goal, with a
    `random_fraction` of uniformly random actions. Deterministic given the seed.
    """
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    rng = np.random.default_rng(seed)
    sim = BatchSim(n_envs, max_vessels=7, max_cores=8, max_obstacles=8, time_limit=200)
    k = 0

    def fresh() -> Scenario:
        nonlocal k
        st = PAPER_SCHEDULE[k % len(PAPER_SCHEDULE)]
        k += 1
        return generate_for_stage(rng, st)

    sim.reset([fresh() for _ in range(n_envs)])
    out = np.empty((n, OBS_DIM))
    got = 0
    obs = sim.obs
    while got < n:
        live = sim.active
        take = obs[live]
        m = min(n - got, len(take))
        out[got:got + m] = take[:m]
        got += m
        acts = _steer(obs.reshape(-1, OBS_DIM)).reshape(sim.n_envs, sim.R)
        rand = rng.random(acts.shape) < random_fraction
        acts = np.where(rand, rng.integers(0, 9, size=acts.shape), acts)
        res = sim.step(acts)
        obs = res.obs
        for e in np.flatnonzero(~sim.running):
            sim.reset_at(int(e), fresh())
            obs[e] = sim.obs[e]
    return out
