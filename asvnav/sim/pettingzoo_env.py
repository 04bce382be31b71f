"""A PettingZoo `ParallelEnv` over one simulator environment (needs `asvnav[pettingzoo]`).

Agents are `vessel_0` ... `vessel_{n-1}` in the scenario's order. Collision or goal means
`terminated`; the time limit means `truncated`. An agent leaves `env.agents` after the step
in which it terminated or was truncated, as PettingZoo expects.

Observation space: Box(-inf, inf, (39,), float32), in the layout of `asvnav.sim.layout`.
Action space: Discrete(9); action i is acceleration a[i // 3] and angular velocity w[i % 3].
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from asvnav.sim.batch import TRAIN_TIME_LIMIT, BatchSim
from asvnav.sim.generate import Stage, generate_for_stage
from asvnav.sim.layout import N_ACTIONS, OBS_DIM
from asvnav.sim.scenario import Scenario


class MarineParallelEnv(ParallelEnv):
    """The paper's multi-vessel environment as a PettingZoo ParallelEnv.

    Arguments:
        scenario: a fixed scenario to reset to, or None to draw one per reset.
        stage: the counts used when drawing scenarios (default: 3 vessels, 4 vortices).
        time_limit: steps before truncation (1000 in training, 360 in evaluation).
        scenario_fn: alternatively, a function rng -> Scenario called at every reset.
    """

    metadata = {"name": "asvnav_marine_v0", "render_modes": []}

    def __init__(self, scenario: Scenario | None = None, stage: Stage | None = None,
                 time_limit: int = TRAIN_TIME_LIMIT,
                 scenario_fn: Callable[[np.random.Generator], Scenario] | None = None) -> None:
        self._fixed = scenario
        self._stage = stage or Stage(0, 3, 4, 0, 30.0)
        self._scenario_fn = scenario_fn
        self.time_limit = time_limit
        self._rng = np.random.default_rng()
        n = scenario.n_vessels if scenario is not None else self._stage.n_vessels
        self.possible_agents = [f"vessel_{i}" for i in range(n)]
        self.agents: list[str] = []
        self._obs_space = spaces.Box(-np.inf, np.inf, shape=(OBS_DIM,), dtype=np.float32)
        self._act_space = spaces.Discrete(N_ACTIONS)
        self.sim: BatchSim | None = None

    def observation_space(self, agent: str) -> spaces.Space:
        return self._obs_space

    def action_space(self, agent: str) -> spaces.Space:
        return self._act_space

    def _draw(self) -> Scenario:
        if self._fixed is not None:
            return self._fixed
        if self._scenario_fn is not None:
            return self._scenario_fn(self._rng)
        return generate_for_stage(self._rng, self._stage)

    def reset(self, seed: int | None = None, options: dict | None = None,
              ) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        sc = self._draw()
        self.possible_agents = [f"vessel_{i}" for i in range(sc.n_vessels)]
        self.sim = BatchSim(1, max_vessels=sc.n_vessels, time_limit=self.time_limit)
        self.sim.reset_at(0, sc)
        self.agents = list(self.possible_agents)
        obs = {a: self.sim.obs[0, i].astype(np.float32) for i, a in enumerate(self.agents)}
        return obs, {a: {} for a in self.agents}

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        assert self.sim is not None, "call reset() first"
        acts = np.zeros((1, self.sim.R), dtype=np.int64)
        for a in self.agents:
            if a not in actions:
                raise ValueError(f"missing action for active agent {a}")
            acts[0, int(a.split("_")[1])] = actions[a]
        res = self.sim.step(acts)
        obs, rew, term, trunc, info = {}, {}, {}, {}, {}
        for a in self.agents:
            i = int(a.split("_")[1])
            obs[a] = res.obs[0, i].astype(np.float32)
            rew[a] = float(res.reward[0, i])
            term[a] = bool(res.terminated[0, i])
            trunc[a] = bool(res.truncated[0, i])
            info[a] = {"collision": bool(res.collision[0, i]), "reached": bool(res.reached[0, i])}
        self.agents = [a for a in self.agents if not (term[a] or trunc[a])]
        return obs, rew, term, trunc, info
