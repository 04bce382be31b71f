"""Seeded scenario generation (rejection sampling with the reference rules) and schedules.

Rules, in the order they are applied (all from the paper's reference environment):

1. Vessels: start and goal uniform in [2, W-2] x [2, H-2], start-goal distance at least
   the minimum, start and goal at least `clear_r` (5 m) from every other vessel's start
   and goal.
2. Vortices: centres uniform in the map, at least r0 + clear_r from every start and goal,
   Gamma = 2 pi r0 v_edge with v_edge ~ U[v_range], sense of rotation a fair coin. Two
   vortices turning the same way are at least Gamma_i/(2 pi v_rel_max) +
   Gamma_j/(2 pi v_rel_max) apart; two turning opposite ways need
   Gamma_large / (2 pi (d - 2 r0)) <= p * Gamma_small / (2 pi r0).
3. Obstacles: radius ~ U[obs_r_range] (1 m), centre uniform in [5, W-5] x [5, H-5], at
   least r + clear_r from every start and goal, not touching a vortex core or another
   obstacle.
4. Initial heading ~ U[0, 2 pi), initial speed ~ U[0, v_max].

Each kind gets at most 500 tries. If a kind cannot be completed, the whole scenario is
drawn again (from the same generator, so the result is still a function of the seed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from asvnav.sim.scenario import Scenario, VesselParams, WorldParams

MAX_TRIES = 500
MAX_SCENARIO_ATTEMPTS = 100


class GenerationError(RuntimeError):
    """The requested scenario could not be generated (too crowded)."""


@dataclass(frozen=True)
class Stage:
    """One curriculum stage, or one evaluation setting."""

    steps: int
    """Environment steps spent in this stage."""
    n_vessels: int
    """Vessels per scenario."""
    n_cores: int
    """Vortices per scenario."""
    n_obstacles: int
    """Static obstacles per scenario."""
    min_start_goal: float
    """Minimum start-goal distance (m)."""


#: The paper's Table I curriculum: 6 stages of 1M steps.
PAPER_SCHEDULE: tuple[Stage, ...] = (
    Stage(1_000_000, 3, 4, 0, 30.0),
    Stage(1_000_000, 5, 6, 0, 35.0),
    Stage(1_000_000, 7, 8, 2, 40.0),
    Stage(1_000_000, 7, 8, 4, 40.0),
    Stage(1_000_000, 7, 8, 6, 40.0),
    Stage(1_000_000, 7, 8, 8, 40.0),
)

#: The reference code's variant: obstacles 0, 0, 0, 6, 8, 10.
REFERENCE_SCHEDULE: tuple[Stage, ...] = tuple(
    Stage(s.steps, s.n_vessels, s.n_cores, n_obs, s.min_start_goal)
    for s, n_obs in zip(PAPER_SCHEDULE, (0, 0, 0, 6, 8, 10), strict=True)
)

SCHEDULES: dict[str, tuple[Stage, ...]] = {
    "paper": PAPER_SCHEDULE,
    "reference": REFERENCE_SCHEDULE,
}


def get_schedule(name: str) -> tuple[Stage, ...]:
    """A schedule by name ('paper' or 'reference')."""
    try:
        return SCHEDULES[name]
    except KeyError:
        raise ValueError(f"unknown schedule {name!r}; choose one of {', '.join(SCHEDULES)}") \
            from None


def stage_at(schedule: tuple[Stage, ...], step: int) -> tuple[int, Stage]:
    """(index, stage) in effect at environment step `step`; the last stage continues."""
    acc = 0
    for i, st in enumerate(schedule):
        acc += st.steps
        if step < acc:
            return i, st
    return len(schedule) - 1, schedule[-1]


def eval_level_stage(level: int, obstacles: bool) -> Stage:
    """The paper's evaluation setting of a level 0..4: 3+k vessels, 4+k vortices."""
    return Stage(0, 3 + level, 4 + level, (4 + level) if obstacles else 0, 40.0)


def _place_vessels(rng: np.random.Generator, n: int, min_dist: float, w: WorldParams,
                   ) -> tuple[np.ndarray, np.ndarray] | None:
    starts: list[np.ndarray] = []
    goals: list[np.ndarray] = []
    for _ in range(MAX_TRIES):
        if len(starts) == n:
            break
        s = rng.uniform([2.0, 2.0], [w.width - 2.0, w.height - 2.0])
        g = rng.uniform([2.0, 2.0], [w.width - 2.0, w.height - 2.0])
        if np.linalg.norm(g - s) < min_dist:
            continue
        ok = all(np.linalg.norm(s - p) >= w.clear_r and np.linalg.norm(g - p) >= w.clear_r
                 for p in starts + goals)
        if ok:
            starts.append(s)
            goals.append(g)
    if len(starts) < n:
        return None
    return np.array(starts).reshape(-1, 2), np.array(goals).reshape(-1, 2)


def vortices_compatible(p1: np.ndarray, cw1: bool, g1: float, p2: np.ndarray, cw2: bool,
                        g2: float, w: WorldParams) -> bool:
    """The reference spacing rule between two vortices (see the module docstring)."""
    d = float(np.linalg.norm(p1 - p2))
    if cw1 == cw2:
        return d >= g1 / (2 * math.pi * w.v_rel_max) + g2 / (2 * math.pi * w.v_rel_max)
    if d <= 2 * w.r0:
        return False
    g_large, g_small = max(g1, g2), min(g1, g2)
    return g_large / (2 * math.pi * (d - 2 * w.r0)) <= w.p * g_small / (2 * math.pi * w.r0)


def _place_vortices(rng: np.random.Generator, n: int, w: WorldParams, points: np.ndarray,
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    pos: list[np.ndarray] = []
    cw: list[bool] = []
    gam: list[float] = []
    for _ in range(MAX_TRIES):
        if len(pos) == n:
            break
        c = rng.uniform([0.0, 0.0], [w.width, w.height])
        if len(points) and np.min(np.linalg.norm(points - c, axis=1)) < w.r0 + w.clear_r:
            continue
        clockwise = bool(rng.random() < 0.5)
        gamma = 2 * math.pi * w.r0 * rng.uniform(w.v_range[0], w.v_range[1])
        if all(vortices_compatible(c, clockwise, gamma, p, k, g, w)
               for p, k, g in zip(pos, cw, gam, strict=True)):
            pos.append(c)
            cw.append(clockwise)
            gam.append(gamma)
    if len(pos) < n:
        return None
    return np.array(pos).reshape(-1, 2), np.array(cw, dtype=bool), np.array(gam)


def _place_obstacles(rng: np.random.Generator, n: int, w: WorldParams, points: np.ndarray,
                     cores: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    pos: list[np.ndarray] = []
    rad: list[float] = []
    for _ in range(MAX_TRIES):
        if len(pos) == n:
            break
        c = rng.uniform([5.0, 5.0], [w.width - 5.0, w.height - 5.0])
        r = float(rng.uniform(w.obs_r_range[0], w.obs_r_range[1]))
        if len(points) and np.min(np.linalg.norm(points - c, axis=1)) < r + w.clear_r:
            continue
        if len(cores) and np.min(np.linalg.norm(cores - c, axis=1)) <= r + w.r0:
            continue
        if any(np.linalg.norm(c - p) <= r + q for p, q in zip(pos, rad, strict=True)):
            continue
        pos.append(c)
        rad.append(r)
    if len(pos) < n:
        return None
    return np.array(pos).reshape(-1, 2), np.array(rad)


def generate_scenario(rng: np.random.Generator | int, n_vessels: int, n_cores: int,
                      n_obstacles: int, min_start_goal: float = 40.0,
                      world: WorldParams | None = None, level: int | None = None,
                      ) -> Scenario:
    """Draw one scenario with the reference rules. `rng` is a Generator or a seed."""
    if n_vessels < 1 or n_cores < 0 or n_obstacles < 0:
        raise ValueError("need n_vessels >= 1, n_cores >= 0, n_obstacles >= 0")
    seed = rng if isinstance(rng, int) else None
    gen = np.random.default_rng(rng) if isinstance(rng, int) else rng
    w = world or WorldParams(seed=seed)
    vmax = VesselParams().max_speed
    for _ in range(MAX_SCENARIO_ATTEMPTS):
        ves = _place_vessels(gen, n_vessels, min_start_goal, w)
        if ves is None:
            continue
        starts, goals = ves
        points = np.concatenate([starts, goals])
        vor = _place_vortices(gen, n_cores, w, points)
        if vor is None:
            continue
        obs = _place_obstacles(gen, n_obstacles, w, points, vor[0])
        if obs is None:
            continue
        theta = gen.uniform(0.0, 2 * math.pi, size=n_vessels)
        speed = gen.uniform(0.0, vmax, size=n_vessels)
        return Scenario(core_pos=vor[0], core_clockwise=vor[1], core_gamma=vor[2],
                        obstacle_pos=obs[0], obstacle_r=obs[1], start=starts, goal=goals,
                        init_theta=theta, init_speed=speed, world=w, level=level)
    raise GenerationError(
        f"could not place {n_vessels} vessels, {n_cores} vortices and {n_obstacles} obstacles "
        f"(min start-goal {min_start_goal} m) in {MAX_SCENARIO_ATTEMPTS} attempts")


def generate_for_stage(rng: np.random.Generator | int, stage: Stage,
                       level: int | None = None) -> Scenario:
    """A scenario with a stage's (or evaluation level's) counts."""
    return generate_scenario(rng, stage.n_vessels, stage.n_cores, stage.n_obstacles,
                             stage.min_start_goal, level=level)
