"""The batched simulator: E environments x R vessel slots, stepped in one call.

    sim = BatchSim(n_envs=64)
    sim.reset_at(0, scenario)          # or sim.reset([sc0, sc1, ...])
    out = sim.step(actions)            # actions: int [E, R]; out.obs: [E, R, 39]

State arrays are public and have the environment as their first dimension:

| array        | shape      | meaning                                            |
|--------------|------------|----------------------------------------------------|
| `pos`        | [E, R, 2]  | position (m)                                       |
| `theta`      | [E, R]     | heading (rad, [0, 2 pi))                           |
| `speed`      | [E, R]     | steering speed (m/s)                               |
| `vel`        | [E, R, 2]  | ground velocity, current included (m/s)            |
| `goal`       | [E, R, 2]  | goal position (m)                                  |
| `active`     | [E, R]     | vessel is in the world                             |
| `n_vessels`  | [E]        | vessels of the env's scenario (slots beyond unused) |
| `steps`      | [E]        | actions taken since the env's reset                |
| `running`    | [E]        | env has a scenario and its episode is not over     |

A vessel that collides or reaches its goal is deactivated right after that step: from
then on nobody observes it or collides with it. An episode ends when every vessel is
inactive, or when `steps` reaches the time limit (truncation).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from asvnav.sim import kernels as K
from asvnav.sim.layout import OBS_DIM
from asvnav.sim.scenario import Scenario

#: Training episodes last at most 1000 steps; the paper's evaluation uses 360 (3 minutes).
TRAIN_TIME_LIMIT = 1000
EVAL_TIME_LIMIT = 360


@dataclass
class StepResult:
    """What one `BatchSim.step` returns. Per-vessel arrays are [E, R]."""

    obs: np.ndarray
    """[E, R, 39] observations after the step (zeros for vessels inactive before it)."""
    reward: np.ndarray
    """[E, R] rewards of the step (0 for vessels inactive before it)."""
    terminated: np.ndarray
    """[E, R] collision or goal this step."""
    truncated: np.ndarray
    """[E, R] still active when the time limit was reached this step."""
    collision: np.ndarray
    """[E, R] collided this step."""
    reached: np.ndarray
    """[E, R] reached the goal this step."""
    acted: np.ndarray
    """[E, R] the vessel was active before the step (its action was applied)."""
    done: np.ndarray
    """[E] the env's episode ended this step."""


class BatchSim:
    """E independent environments of up to R vessels each, stepped together."""

    def __init__(self, n_envs: int = 1, max_vessels: int = 7, max_cores: int = 8,
                 max_obstacles: int = 10, time_limit: int = TRAIN_TIME_LIMIT,
                 threads: int = 1) -> None:
        """Allocate state for `n_envs` environments. Capacities grow when a scenario needs it.

        threads > 1 steps environments in parallel (numba threads); results are identical.
        """
        if n_envs < 1:
            raise ValueError(f"n_envs must be >= 1, got {n_envs}")
        if time_limit < 1:
            raise ValueError(f"time_limit must be >= 1, got {time_limit}")
        self.n_envs = n_envs
        self.time_limit = int(time_limit)
        self.threads = int(threads)
        self._alloc(max(1, max_vessels), max(1, max_cores), max(1, max_obstacles))
        self.scenarios: list[Scenario | None] = [None] * n_envs

    # ----------------------------------------------------------------- allocation
    def _alloc(self, R: int, V: int, O: int) -> None:
        E = self.n_envs
        self.R, self.V, self.O = R, V, O
        self.pos = np.zeros((E, R, 2))
        self.theta = np.zeros((E, R))
        self.speed = np.zeros((E, R))
        self.vel = np.zeros((E, R, 2))
        self.goal = np.zeros((E, R, 2))
        self.active = np.zeros((E, R), dtype=np.bool_)
        self.n_vessels = np.zeros(E, dtype=np.int64)
        self.vessel_params = np.zeros((E, R, K.N_VESSEL_PARAMS))
        self.env_params = np.zeros((E, K.N_ENV_PARAMS))
        self.core_pos = np.zeros((E, V, 2))
        self.core_cw = np.zeros((E, V), dtype=np.int64)
        self.core_gamma = np.zeros((E, V))
        self.n_cores = np.zeros(E, dtype=np.int64)
        self.obstacle_pos = np.zeros((E, O, 2))
        self.obstacle_r = np.zeros((E, O))
        self.n_obstacles = np.zeros(E, dtype=np.int64)
        self.steps = np.zeros(E, dtype=np.int64)
        self.running = np.zeros(E, dtype=np.bool_)
        self.obs = np.zeros((E, R, OBS_DIM))
        self._reward = np.zeros((E, R))
        self._collision = np.zeros((E, R), dtype=np.bool_)
        self._reached = np.zeros((E, R), dtype=np.bool_)
        self._actions = np.zeros((E, R), dtype=np.int64)

    def _grow(self, R: int, V: int, O: int) -> None:
        """Reallocate with larger capacities, keeping every env's state."""
        old = {k: getattr(self, k) for k in (
            "pos", "theta", "speed", "vel", "goal", "active", "n_vessels", "vessel_params",
            "env_params", "core_pos", "core_cw", "core_gamma", "n_cores", "obstacle_pos",
            "obstacle_r", "n_obstacles", "steps", "running", "obs")}
        self._alloc(max(R, self.R), max(V, self.V), max(O, self.O))
        for name, arr in old.items():
            new = getattr(self, name)
            new[tuple(slice(0, s) for s in arr.shape)] = arr

    # ----------------------------------------------------------------- resets
    def reset_at(self, env_index: int, scenario: Scenario) -> np.ndarray:
        """Load `scenario` into env `env_index` and return its observations [R, 39]."""
        e = int(env_index)
        if not 0 <= e < self.n_envs:
            raise IndexError(f"env_index {env_index} out of range for {self.n_envs} envs")
        n, v, o = scenario.n_vessels, scenario.n_cores, scenario.n_obstacles
        if n > self.R or v > self.V or o > self.O:
            self._grow(n, v, o)
        self.scenarios[e] = scenario
        self.n_vessels[e] = n
        self.pos[e] = 0.0
        self.pos[e, :n] = scenario.start
        self.theta[e] = 0.0
        self.theta[e, :n] = scenario.init_theta
        self.speed[e] = 0.0
        self.speed[e, :n] = scenario.init_speed
        self.vel[e] = 0.0
        self.goal[e] = 0.0
        self.goal[e, :n] = scenario.goal
        self.active[e] = False
        self.active[e, :n] = True
        self.vessel_params[e] = 0.0
        for i in range(n):
            vp = scenario.vessel_params(i)
            row = self.vessel_params[e, i]
            row[K.VP_DT] = vp.dt
            row[K.VP_NSUB] = vp.n_sub
            row[K.VP_RADIUS] = vp.r
            row[K.VP_DETECT_R] = vp.detect_r
            row[K.VP_GOAL_DIS] = vp.goal_dis
            row[K.VP_MAX_SPEED] = vp.max_speed
            row[K.VP_RANGE] = vp.perception_range
            row[K.VP_A0:K.VP_A0 + 3] = vp.a
            row[K.VP_W0:K.VP_W0 + 3] = vp.w
        w = scenario.world
        self.env_params[e, K.EP_R0] = w.r0
        self.env_params[e, K.EP_STEP_PENALTY] = w.timestep_penalty
        self.env_params[e, K.EP_COLLISION_PENALTY] = w.collision_penalty
        self.env_params[e, K.EP_GOAL_REWARD] = w.goal_reward
        self.core_pos[e] = 0.0
        self.core_pos[e, :v] = scenario.core_pos
        self.core_cw[e] = 0
        self.core_cw[e, :v] = scenario.core_clockwise
        self.core_gamma[e] = 0.0
        self.core_gamma[e, :v] = scenario.core_gamma
        self.n_cores[e] = v
        self.obstacle_pos[e] = 0.0
        self.obstacle_pos[e, :o] = scenario.obstacle_pos
        self.obstacle_r[e] = 0.0
        self.obstacle_r[e, :o] = scenario.obstacle_r
        self.n_obstacles[e] = o
        self.steps[e] = 0
        self.running[e] = True
        K.init_env(e, self.pos, self.theta, self.speed, self.vel, self.goal, self.active,
                   self.n_vessels, self.core_pos, self.core_cw, self.core_gamma, self.n_cores,
                   self.env_params, self.vessel_params, self.obstacle_pos, self.obstacle_r,
                   self.n_obstacles, self.obs)
        return self.obs[e]

    def reset(self, scenarios: Sequence[Scenario]) -> np.ndarray:
        """Load one scenario per env (len must be E) and return all observations [E, R, 39]."""
        if len(scenarios) != self.n_envs:
            raise ValueError(f"reset needs {self.n_envs} scenarios, got {len(scenarios)}")
        need = (max(s.n_vessels for s in scenarios), max(s.n_cores for s in scenarios),
                max(s.n_obstacles for s in scenarios))
        if need[0] > self.R or need[1] > self.V or need[2] > self.O:
            self._grow(*need)
        for e, sc in enumerate(scenarios):
            self.reset_at(e, sc)
        return self.obs

    # ----------------------------------------------------------------- stepping
    def _check_actions(self, actions: np.ndarray, mask: np.ndarray) -> np.ndarray:
        a = np.asarray(actions)
        if a.shape != (self.n_envs, self.R):
            if a.ndim == 2 and a.shape[0] == self.n_envs and a.shape[1] < self.R:
                pad = np.full((self.n_envs, self.R - a.shape[1]), 0, dtype=a.dtype)
                a = np.concatenate([a, pad], axis=1)
            else:
                raise ValueError(f"actions must have shape (n_envs, max_vessels) = "
                                 f"{(self.n_envs, self.R)}, got {a.shape}")
        live = self.active & mask[:, None]
        if a.dtype.kind not in "iu":
            if a.dtype.kind not in "fb" or a.dtype.kind == "b":
                raise ValueError(f"actions must be integers 0..8, got dtype {a.dtype}")
            with np.errstate(invalid="ignore"):
                bad = live & ~(np.isfinite(a) & (a == np.round(a)))
            if bad.any():
                e, r = map(int, np.argwhere(bad)[0])
                raise ValueError(f"env {e}, vessel {r}: action {a[e, r]!r} is not an integer")
        bad = live & ((a < 0) | (a > 8))
        if bad.any():
            e, r = map(int, np.argwhere(bad)[0])
            raise ValueError(f"env {e}, vessel {r}: action {a[e, r]!r} out of range 0..8")
        out = self._actions
        np.copyto(out, a, casting="unsafe")
        out[~live] = 0
        return out

    def step(self, actions: np.ndarray, envs: np.ndarray | None = None) -> StepResult:
        """Apply one action per vessel in every running env (or only where `envs` is true).

        actions: int [E, R] (entries of inactive vessels are ignored). envs: bool [E] or None.
        Envs that are not running are left as they are.
        """
        mask = self.running.copy() if envs is None else (np.asarray(envs, bool) & self.running)
        acts = self._check_actions(actions, mask)
        acted = self.active & mask[:, None]
        kern = K.step_batch_parallel if self.threads > 1 and K.HAVE_NUMBA else K.step_batch
        if kern is K.step_batch_parallel:
            import numba

            # numba.config sets its attributes at import time, invisible to a type checker
            max_threads = numba.config.NUMBA_NUM_THREADS  # type: ignore[attr-defined]
            numba.set_num_threads(min(self.threads, max_threads))
        obs = self.obs
        kern(mask, acts, self.pos, self.theta, self.speed, self.vel, self.goal, self.active,
             self.n_vessels, self.vessel_params, self.env_params, self.core_pos, self.core_cw,
             self.core_gamma, self.n_cores, self.obstacle_pos, self.obstacle_r,
             self.n_obstacles, obs, self._reward, self._collision, self._reached)
        reward = np.where(mask[:, None], self._reward, 0.0)
        collision = self._collision & mask[:, None]
        reached = self._reached & mask[:, None]
        self.steps[mask] += 1
        timeout = mask & (self.steps >= self.time_limit)
        truncated = self.active & timeout[:, None]
        self.active[timeout] = False
        done = mask & ~self.active.any(axis=1)
        self.running[done] = False
        return StepResult(obs=obs, reward=reward, terminated=collision | reached,
                          truncated=truncated, collision=collision, reached=reached,
                          acted=acted, done=done)

    # ----------------------------------------------------------------- queries
    def current_at(self, env_index: int, points: np.ndarray) -> np.ndarray:
        """Current velocity of env `env_index` at points [P, 2] -> [P, 2]."""
        pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 2)
        e = int(env_index)
        out = np.empty_like(pts)
        K.current_field(pts[:, 0].copy(), pts[:, 1].copy(), self.core_pos[e], self.core_cw[e],
                        self.core_gamma[e], int(self.n_cores[e]), float(self.env_params[e, 0]),
                        out)
        return out

    def states(self, env_index: int) -> np.ndarray:
        """[n, 6] rows of (x, y, theta, speed, vx, vy) for env `env_index`'s vessels."""
        e = int(env_index)
        n = int(self.n_vessels[e])
        return np.column_stack([self.pos[e, :n], self.theta[e, :n], self.speed[e, :n],
                                self.vel[e, :n]])


def current_at(scenario: Scenario, points: np.ndarray) -> np.ndarray:
    """Current velocity of a scenario's field at points [P, 2] -> [P, 2] (m/s)."""
    pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 2)
    out = np.empty_like(pts)
    ccw = scenario.core_clockwise.astype(np.int64)
    K.current_field(pts[:, 0].copy(), pts[:, 1].copy(), scenario.core_pos, ccw,
                    scenario.core_gamma, scenario.n_cores, float(scenario.world.r0), out)
    return out
