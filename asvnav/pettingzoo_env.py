"""The paper's multi-vessel environment as a PettingZoo `ParallelEnv` (needs `asvnav[pettingzoo]`).

    from asvnav.pettingzoo_env import parallel_env, env
    penv = parallel_env(max_cycles=1000)            # ParallelEnv
    aenv = env(max_cycles=1000)                     # the AEC form (parallel_to_aec)

Agents are `vessel_0` ... `vessel_{N-1}`, where N (`possible_agents`, fixed for the life of
the env) is the largest vessel count of the env's configuration; a scenario with fewer vessels
starts only the first ones. Collision or goal means `terminated`; reaching `max_cycles` steps
means `truncated`. An agent leaves `env.agents` after the step in which it ended.

Observation space: one `Box(low, high, (39,), float32)` object per agent, in the layout of
`asvnav.sim.layout`, with finite bounds derived from the configuration's kinematic limits
(`observation_bounds`; docs/pettingzoo.md has the table). Observations never leave them.
Action space: one `Discrete(9)` object per agent; action i is acceleration a[i // 3] and
angular velocity w[i % 3]. An action outside the space, or a key that is not a live agent,
is refused with `InvalidActionError`.

`state()` is the global state, `STATE_DIM_PER_VESSEL` = 10 values per possible agent (see
`STATE_FIELDS`), in `state_space`. `render_mode` is None, "rgb_array" or "human"; drawing
needs matplotlib (`asvnav[viz]`), imported only when a frame is drawn.

This module lives outside `asvnav.sim` because rendering draws and shows windows: the core
does no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import AECEnv, ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec

from asvnav.sim.batch import TRAIN_TIME_LIMIT, BatchSim
from asvnav.sim.generate import Stage, generate_for_stage
from asvnav.sim.layout import (
    DYNAMIC_DIM,
    N_ACTIONS,
    N_DYNAMIC,
    N_STATIC,
    OBS_DIM,
    SELF_DIM,
    STATIC_DIM,
)
from asvnav.sim.scenario import Scenario, VesselParams, WorldParams

#: Per-vessel fields of `state()`, in world coordinates; a vessel that has ended is zeros.
STATE_FIELDS = ("x", "y", "cos_theta", "sin_theta", "speed", "vx", "vy", "goal_x", "goal_y",
                "active")
STATE_DIM_PER_VESSEL = len(STATE_FIELDS)

#: Relative and absolute slack added to every derived bound, for floating-point rounding.
_REL_SLACK = 1e-6
_ABS_SLACK = 1e-6


class InvalidActionError(ValueError):
    """An action dict that the env refuses: unknown agent, missing agent, or bad action."""


@dataclass(frozen=True)
class KinematicLimits:
    """The limits of a configuration that bound every observation (all in m, m/s, s).

    `from_scenario` takes them from one scenario, `for_stage` from the generator's rules.
    """

    max_vessels: int
    """Largest vessel count (the number of possible agents)."""
    max_speed: float
    """Largest steering speed: max(v_max, initial speeds)."""
    max_current: float
    """Bound on the current speed anywhere: sum over vortices of Gamma / (2 pi r0)."""
    perception_range: float
    """Largest perception range."""
    max_detect_r: float
    """Largest radius under which another vessel is detected beyond the range."""
    max_obstacle_r: float
    """Largest static obstacle radius (at least the world's obs_r_range upper end)."""
    max_start_goal: float
    """Largest start-goal distance."""
    step_seconds: float
    """Longest action step (n_sub * dt)."""
    area: tuple[float, float, float, float]
    """(xmin, ymin, xmax, ymax) containing every start and goal."""

    @staticmethod
    def from_scenario(sc: Scenario) -> KinematicLimits:
        """The limits of one fixed scenario."""
        vps = [sc.vessel_params(i) for i in range(sc.n_vessels)]
        pts = np.concatenate([sc.start, sc.goal])
        return KinematicLimits(
            max_vessels=sc.n_vessels,
            max_speed=max(max(vp.max_speed for vp in vps), float(np.max(sc.init_speed))),
            max_current=float(np.sum(np.abs(sc.core_gamma)) / (2 * math.pi * sc.world.r0)),
            perception_range=max(vp.perception_range for vp in vps),
            max_detect_r=max(vp.detect_r for vp in vps),
            max_obstacle_r=max(float(np.max(sc.obstacle_r, initial=0.0)),
                               float(sc.world.obs_r_range[1])),
            max_start_goal=float(np.max(np.linalg.norm(sc.goal - sc.start, axis=1))),
            step_seconds=max(vp.n_sub * vp.dt for vp in vps),
            area=(float(pts[:, 0].min()), float(pts[:, 1].min()),
                  float(pts[:, 0].max()), float(pts[:, 1].max())),
        )

    @staticmethod
    def for_stage(stage: Stage, world: WorldParams | None = None) -> KinematicLimits:
        """The limits of every scenario `generate_for_stage` can draw for `stage`."""
        w = world or WorldParams()
        vp = VesselParams()
        return KinematicLimits(
            max_vessels=stage.n_vessels,
            max_speed=vp.max_speed,  # initial speeds are drawn in [0, v_max)
            max_current=stage.n_cores * float(w.v_range[1]),  # Gamma = 2 pi r0 v_edge
            perception_range=vp.perception_range,
            max_detect_r=vp.detect_r,
            max_obstacle_r=float(w.obs_r_range[1]),
            max_start_goal=math.hypot(w.width - 4.0, w.height - 4.0),  # in [2, W-2] x [2, H-2]
            step_seconds=vp.n_sub * vp.dt,
            area=(2.0, 2.0, w.width - 2.0, w.height - 2.0),
        )

    def violation(self, sc: Scenario) -> str | None:
        """Why `sc` does not fit these limits, or None if it does."""
        got = KinematicLimits.from_scenario(sc)
        for name in ("max_vessels", "max_speed", "max_current", "perception_range",
                     "max_detect_r", "max_obstacle_r", "max_start_goal", "step_seconds"):
            if getattr(got, name) > getattr(self, name) * (1 + 1e-12):
                return f"{name} {getattr(got, name):g} exceeds the env's {getattr(self, name):g}"
        x0, y0, x1, y1 = self.area
        g0, h0, g1, h1 = got.area
        if g0 < x0 or h0 < y0 or g1 > x1 or h1 > y1:
            return f"starts/goals {got.area} outside the env's area {self.area}"
        return None


def _slack(x: np.ndarray) -> np.ndarray:
    return x + np.abs(x) * _REL_SLACK + _ABS_SLACK


def observation_bounds(lim: KinematicLimits, max_cycles: int) -> tuple[np.ndarray, np.ndarray]:
    """(low, high), float32 [39] each: bounds no observation of an episode of at most
    `max_cycles` steps can leave. Every slot is a vector rotated into the ego frame, so each
    component is bounded by the vector's length:

    - goal: start-goal distance plus the farthest a vessel can move, max_cycles *
      step_seconds * (max_speed + max_current);
    - own and other vessels' velocity: max_speed + max_current;
    - static obstacle x, y: perception_range + max_obstacle_r (obstacles are seen up to
      that distance); radius: 0 .. max_obstacle_r;
    - other vessel x, y: perception_range + max_detect_r.
    """
    v = lim.max_speed + lim.max_current
    goal = lim.max_start_goal + max_cycles * lim.step_seconds * v
    high = np.empty(OBS_DIM)
    high[0:2] = goal
    high[2:4] = v
    for k in range(N_STATIC):
        b = SELF_DIM + STATIC_DIM * k
        high[b:b + 2] = lim.perception_range + lim.max_obstacle_r
        high[b + 2] = lim.max_obstacle_r
    for k in range(N_DYNAMIC):
        b = SELF_DIM + STATIC_DIM * N_STATIC + DYNAMIC_DIM * k
        high[b:b + 2] = lim.perception_range + lim.max_detect_r
        high[b + 2:b + 4] = v
    low = -high
    for k in range(N_STATIC):
        low[SELF_DIM + STATIC_DIM * k + 2] = 0.0
    return (-_slack(-low)).astype(np.float32), _slack(high).astype(np.float32)


def state_bounds(lim: KinematicLimits, max_cycles: int) -> tuple[np.ndarray, np.ndarray]:
    """(low, high), float32 [max_vessels * 10] each, for `STATE_FIELDS` per vessel."""
    v = lim.max_speed + lim.max_current
    travel = max_cycles * lim.step_seconds * v
    x0, y0, x1, y1 = lim.area
    low = [min(0.0, x0 - travel), min(0.0, y0 - travel), -1.0, -1.0, 0.0, -v, -v,
           min(0.0, x0), min(0.0, y0), 0.0]
    high = [max(0.0, x1 + travel), max(0.0, y1 + travel), 1.0, 1.0, lim.max_speed, v, v,
            max(0.0, x1), max(0.0, y1), 1.0]
    lo = np.tile(np.array(low), lim.max_vessels)
    hi = np.tile(np.array(high), lim.max_vessels)
    return (-_slack(-lo)).astype(np.float32), _slack(hi).astype(np.float32)


class MarineParallelEnv(ParallelEnv):
    """The paper's multi-vessel environment as a PettingZoo ParallelEnv.

    Arguments:
        scenario: a fixed scenario to reset to, or None to draw one per reset.
        stage: the counts used when drawing scenarios (default: 3 vessels, 4 vortices).
        max_cycles: steps before truncation (1000 in training, 360 in evaluation).
        scenario_fn: alternatively, a function rng -> Scenario called at every reset; it
            needs `limits` (a drawn scenario outside them is refused at reset).
        limits: the kinematic limits the bounds come from (default: from the scenario or
            the stage).
        render_mode: None, "rgb_array" (render() returns [H, W, 3] uint8) or "human".
        time_limit: old name of max_cycles.
    """

    metadata: dict[str, Any] = {"name": "asvnav_marine_v1",
                                "render_modes": ["rgb_array", "human"], "render_fps": 4,
                                "is_parallelizable": True}

    def __init__(self, scenario: Scenario | None = None, stage: Stage | None = None,
                 max_cycles: int = TRAIN_TIME_LIMIT,
                 scenario_fn: Callable[[np.random.Generator], Scenario] | None = None,
                 limits: KinematicLimits | None = None, render_mode: str | None = None,
                 *, time_limit: int | None = None) -> None:
        if time_limit is not None:
            if max_cycles not in (TRAIN_TIME_LIMIT, time_limit):
                raise ValueError("give max_cycles or its old name time_limit, not both")
            max_cycles = time_limit
        if not isinstance(max_cycles, int | np.integer) or max_cycles < 1:
            raise ValueError(f"max_cycles must be an integer >= 1, got {max_cycles!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of "
                             f"{self.metadata['render_modes']}, got {render_mode!r}")
        if scenario_fn is not None and limits is None:
            raise ValueError("scenario_fn needs limits=KinematicLimits(...): the observation "
                             "bounds cannot be derived from a function")
        self._fixed = scenario
        self._stage = stage or Stage(0, 3, 4, 0, 30.0)
        self._scenario_fn = scenario_fn
        self.max_cycles = int(max_cycles)
        self.render_mode = render_mode
        if limits is None:
            limits = (KinematicLimits.from_scenario(scenario) if scenario is not None
                      else KinematicLimits.for_stage(self._stage))
        elif scenario is not None and (why := limits.violation(scenario)) is not None:
            raise ValueError(f"the scenario does not fit the limits: {why}")
        self.limits = limits
        self._rng = np.random.default_rng()
        self.possible_agents = [f"vessel_{i}" for i in range(limits.max_vessels)]
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        self.agents: list[str] = []
        low, high = observation_bounds(limits, self.max_cycles)
        self.observation_spaces = {a: spaces.Box(low, high, dtype=np.float32)
                                   for a in self.possible_agents}
        self.action_spaces = {a: spaces.Discrete(N_ACTIONS) for a in self.possible_agents}
        slo, shi = state_bounds(limits, self.max_cycles)
        self.state_space = spaces.Box(slo, shi, dtype=np.float32)
        self.sim: BatchSim | None = None
        self.scenario: Scenario | None = None
        self._trails: list[list[tuple[float, float]]] = []
        self._canvas: Any = None

    @property
    def time_limit(self) -> int:
        """Old name of `max_cycles`."""
        return self.max_cycles

    def observation_space(self, agent: str) -> spaces.Box:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Discrete:
        return self.action_spaces[agent]

    def _draw(self) -> Scenario:
        if self._fixed is not None:
            return self._fixed
        sc = (self._scenario_fn(self._rng) if self._scenario_fn is not None
              else generate_for_stage(self._rng, self._stage))
        why = self.limits.violation(sc)
        if why is not None:
            raise ValueError(f"scenario_fn drew a scenario outside the env's limits: {why}")
        return sc

    def _obs(self, rows: np.ndarray, agents: list[str]) -> dict[str, np.ndarray]:
        return {a: rows[self._index[a]].astype(np.float32) for a in agents}

    def reset(self, seed: int | None = None, options: dict | None = None,
              ) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        sc = self._draw()
        self.scenario = sc
        self.sim = BatchSim(1, max_vessels=sc.n_vessels, max_cores=max(1, sc.n_cores),
                            max_obstacles=max(1, sc.n_obstacles), time_limit=self.max_cycles)
        self.sim.reset_at(0, sc)
        self.agents = self.possible_agents[:sc.n_vessels]
        self._trails = [[(float(x), float(y))] for x, y in sc.start]
        self._canvas = None
        if self.render_mode == "human":
            self.render()
        return self._obs(self.sim.obs[0], self.agents), {a: {} for a in self.agents}

    def _check_actions(self, actions: Any) -> np.ndarray:
        if not isinstance(actions, dict):
            raise InvalidActionError(f"actions must be a dict agent -> action, got "
                                     f"{type(actions).__name__}")
        live = set(self.agents)
        unknown = [a for a in actions if a not in live]
        if unknown:
            what = "not an agent of this env" if unknown[0] not in self._index else "not live"
            raise InvalidActionError(f"action for {unknown[0]!r}: {what} "
                                     f"(live agents: {', '.join(self.agents) or 'none'})")
        acts = np.zeros((1, max(1, self.sim.R if self.sim is not None else 1)), dtype=np.int64)
        for a in self.agents:
            if a not in actions:
                raise InvalidActionError(f"missing action for live agent {a}")
            act = actions[a]
            ok = (isinstance(act, int | np.integer) and not isinstance(act, bool | np.bool_)
                  ) or (isinstance(act, np.ndarray) and act.shape == () and act.dtype.kind in "iu")
            if not ok or not 0 <= int(act) < N_ACTIONS:
                raise InvalidActionError(f"action for {a}: {act!r} is not an integer "
                                         f"0..{N_ACTIONS - 1}")
            acts[0, self._index[a]] = int(act)
        return acts

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        """One action per live agent; returns (obs, rewards, terminations, truncations,
        infos) for the agents live before the step. With no live agent it returns empties."""
        if self.sim is None:
            raise RuntimeError("call reset() first")
        acts = self._check_actions(actions)
        if not self.agents:
            return {}, {}, {}, {}, {}
        res = self.sim.step(acts)
        obs, rew, term, trunc, info = {}, {}, {}, {}, {}
        for a in self.agents:
            i = self._index[a]
            obs[a] = res.obs[0, i].astype(np.float32)
            rew[a] = float(res.reward[0, i])
            term[a] = bool(res.terminated[0, i])
            trunc[a] = bool(res.truncated[0, i])
            info[a] = {"collision": bool(res.collision[0, i]), "reached": bool(res.reached[0, i])}
            self._trails[i].append((float(self.sim.pos[0, i, 0]), float(self.sim.pos[0, i, 1])))
        self.agents = [a for a in self.agents if not (term[a] or trunc[a])]
        if self.render_mode == "human":
            self.render()
        return obs, rew, term, trunc, info

    def state(self) -> np.ndarray:
        """The global state, float32 [max_vessels * 10]: `STATE_FIELDS` per possible agent
        (world frame); vessels that have ended or do not exist in this scenario are zeros."""
        out = np.zeros((len(self.possible_agents), STATE_DIM_PER_VESSEL), dtype=np.float64)
        if self.sim is not None:
            s = self.sim
            for a in self.agents:
                i = self._index[a]
                th = s.theta[0, i]
                out[i] = (s.pos[0, i, 0], s.pos[0, i, 1], math.cos(th), math.sin(th),
                          s.speed[0, i], s.vel[0, i, 0], s.vel[0, i, 1], s.goal[0, i, 0],
                          s.goal[0, i, 1], 1.0)
        return out.reshape(-1).astype(np.float32)

    # ------------------------------------------------------------------ rendering
    def _figure(self) -> Any:
        """Build the figure for the current scenario: field, vortices, obstacles, goals
        (drawn once per reset), plus one trail, hull circle and heading line per vessel."""
        from asvnav.plotting import VESSEL_COLORS, draw_scenario

        if self.render_mode == "human":
            import matplotlib.pyplot as plt

            plt.ion()
            fig = plt.figure(figsize=(6.0, 6.0), dpi=80)
        else:
            from matplotlib.backends.backend_agg import FigureCanvasAgg
            from matplotlib.figure import Figure

            fig = Figure(figsize=(6.0, 6.0), dpi=80)
            FigureCanvasAgg(fig)
        from matplotlib.patches import Circle

        ax = fig.add_subplot(1, 1, 1)
        assert self.scenario is not None
        draw_scenario(ax, self.scenario, grid=50, colorbar=False)
        artists = []
        for i in range(self.scenario.n_vessels):
            c = VESSEL_COLORS[i % len(VESSEL_COLORS)]
            (trail,) = ax.plot([], [], "-", color=c, lw=1.4, zorder=5)
            hull = Circle((0.0, 0.0), self.scenario.vessel_params(i).r, color=c, zorder=6)
            ax.add_patch(hull)
            (head,) = ax.plot([], [], "-", color="k", lw=1.2, zorder=7)
            artists.append((trail, hull, head))
        title = ax.set_title("")
        fig.tight_layout()
        self._canvas = (fig, artists, title)
        return self._canvas

    def render(self) -> np.ndarray | None:
        """Draw the current field, vessels (hull and heading), obstacles, goals and trails.
        rgb_array: returns [H, W, 3] uint8; human: shows the frame and returns None."""
        if self.render_mode is None:
            return None
        if self.sim is None:
            raise RuntimeError("call reset() before render()")
        fig, artists, title = self._canvas or self._figure()
        s = self.sim
        for i, (trail, hull, head) in enumerate(artists):
            xy = np.asarray(self._trails[i])
            trail.set_data(xy[:, 0], xy[:, 1])
            x, y = xy[-1]
            hull.center = (x, y)
            alive = bool(s.active[0, i])
            hull.set_alpha(0.9 if alive else 0.3)
            th = s.theta[0, i]
            head.set_data([x, x + 1.5 * math.cos(th)], [y, y + 1.5 * math.sin(th)])
        title.set_text(f"step {int(s.steps[0])} / {self.max_cycles}, "
                       f"{len(self.agents)} vessel(s) under way")
        if self.render_mode == "human":
            import matplotlib.pyplot as plt

            if getattr(fig.canvas, "required_interactive_framework", None) is None:
                fig.canvas.draw()  # a non-interactive backend (no display): nothing to show
            else:
                fig.canvas.draw_idle()
                plt.pause(1.0 / self.metadata["render_fps"])
            return None
        fig.canvas.draw()
        return np.asarray(fig.canvas.buffer_rgba())[:, :, :3].copy()

    def close(self) -> None:
        if self._canvas is not None and self.render_mode == "human":
            import matplotlib.pyplot as plt

            plt.close(self._canvas[0])
        self._canvas = None


def parallel_env(**kwargs: Any) -> MarineParallelEnv:
    """A `MarineParallelEnv` (the arguments are its constructor's)."""
    return MarineParallelEnv(**kwargs)


def env(**kwargs: Any) -> AECEnv:
    """The AEC form of `parallel_env(**kwargs)` (PettingZoo's parallel_to_aec)."""
    return parallel_to_aec(parallel_env(**kwargs))


def raw_env(**kwargs: Any) -> AECEnv:
    """Same as `env` (PettingZoo's naming for an env without extra wrappers)."""
    return env(**kwargs)
