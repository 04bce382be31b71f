"""Greedy action selection and the evaluation run during training.

Action selection (`greedy_actions`) is batched: one forward pass for every vessel that
needs the network, across all environments. For IQN the K quantile samples of one call
are shared by all its vessels (each vessel still averages K fresh U(0, 1) samples, scaled
by phi): the quantile embedding is then computed once per call instead of once per
vessel; each vessel's decision has the same distribution as with its own samples.

Evaluation: a fixed set of scenarios, `per_stage` for each curriculum stage's settings
(start-goal >= 40 m), run greedily with phi = 1 and K = 32. An episode fails at its first
collision (the environment stops there) or when the time limit is reached with a vessel
still out; it succeeds when every vessel reached its goal. Reported: success rate, mean
return (per vessel, averaged over episodes), travel time and energy of the vessels that
reached their goal (0.5 s and |a|/0.4 + |w|/(pi/6) per action, as in the paper).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, cast

import numpy as np
import torch
from torch import nn

from asvnav.policies.shield import ShieldedPolicy
from asvnav.sim.batch import BatchSim
from asvnav.sim.generate import Stage, generate_scenario
from asvnav.sim.layout import N_ACTIONS, action_energy
from asvnav.sim.scenario import Scenario

if TYPE_CHECKING:
    from asvnav.training.networks import IQN

#: Vessels per forward pass in `greedy_actions` (x K rows): keeps activations in L2 cache.
ACT_CHUNK = 32


@torch.no_grad()
def greedy_values(net: nn.Module, obs: torch.Tensor, n_quantiles: int = 32, cvar: float = 1.0,
                  generator: torch.Generator | None = None) -> torch.Tensor:
    """Action values float [B, 9] for obs float32 [B, 39].

    IQN: the mean of K = n_quantiles quantiles at taus phi * U(0,1) (one draw of K taus
    shared by the batch, from `generator`), i.e. the CVaR_phi estimate. DQN: Q."""
    if obs.shape[0] == 0:
        return torch.zeros(0, N_ACTIONS, device=obs.device)
    if getattr(net, "algo", "dqn") != "iqn":
        return cast(torch.Tensor, net(obs))
    taus = torch.rand(1, n_quantiles, generator=generator).to(obs.device) * cvar
    iqn = cast("IQN", net)  # algo "iqn"
    embedding = iqn.quantile_embedding(taus)  # [1, K, 312]
    out = []
    for i in range(0, obs.shape[0], ACT_CHUNK):
        features = iqn.encode(obs[i:i + ACT_CHUNK]).unsqueeze(1)  # [b, 1, 312]
        out.append(iqn.head(features * embedding).mean(dim=1))  # [b, 9]
    return out[0] if len(out) == 1 else torch.cat(out)


def greedy_actions(net: nn.Module, obs: torch.Tensor, n_quantiles: int = 32, cvar: float = 1.0,
                   generator: torch.Generator | None = None) -> torch.Tensor:
    """Greedy actions int64 [B] for obs float32 [B, 39]: the argmax of `greedy_values`."""
    if obs.shape[0] == 0:
        return torch.zeros(0, dtype=torch.int64, device=obs.device)
    return greedy_values(net, obs, n_quantiles, cvar, generator).argmax(dim=-1)


def shielded_actions(shield: ShieldedPolicy, q: np.ndarray, obs: np.ndarray,
                     keys: np.ndarray, proposed: np.ndarray | None = None) -> np.ndarray:
    """Actions int64 [B] of the safety layer over a network's values q [B, 9] for obs
    [B, 39] with decision keys [B, 3]. `proposed` int [B]: the actions put forward (e.g.
    exploratory ones; default the argmax of q); a proposal that is not the argmax is
    preferred by its nearness in the action table."""
    greedy = q.argmax(axis=1)
    if proposed is None:
        proposed = greedy
    scores = np.array(q, dtype=np.float64)
    other = proposed != greedy
    if other.any():
        scores[other] = shield._near[proposed[other]]
    return shield.filter(obs, keys, proposed, scores)


def eval_scenarios(stages: Sequence[Stage], per_stage: int, min_start_goal: float,
                   seed: int) -> tuple[list[Scenario], list[int]]:
    """The fixed evaluation set: `per_stage` scenarios with each stage's counts and a
    start-goal distance of at least `min_start_goal`. Returns (scenarios, stage index)."""
    rng = np.random.default_rng(seed)
    scenarios: list[Scenario] = []
    stage_of: list[int] = []
    for k, st in enumerate(stages):
        for j in range(per_stage):
            sc = generate_scenario(rng, st.n_vessels, st.n_cores, st.n_obstacles,
                                   min_start_goal)
            sc.name = f"eval:stage{k + 1}:{j}"
            scenarios.append(sc)
            stage_of.append(k)
    return scenarios, stage_of


@torch.no_grad()
def evaluate_network(net: nn.Module, scenarios: Sequence[Scenario], stage_of: Sequence[int],
                     *, n_quantiles: int = 32, cvar: float = 1.0, time_limit: int = 1000,
                     seed: int = 0, device: torch.device | str = "cpu",
                     shield: ShieldedPolicy | None = None) -> dict[str, Any]:
    """Run every scenario greedily (one batched simulation), behind `shield` if given
    (decision keys: scenario index, vessel slot, step), and summarize.

    Returns {"success_rate", "mean_return", "time", "energy", "collision_rate",
    "timeout_rate", "episodes", "seconds", "stage<k>/success_rate" (k from 1)}."""
    t0 = time.perf_counter()
    E = len(scenarios)
    if E == 0:
        return {"episodes": 0}
    sim = BatchSim(E, max_vessels=max(s.n_vessels for s in scenarios),
                   max_cores=max(1, max(s.n_cores for s in scenarios)),
                   max_obstacles=max(1, max(s.n_obstacles for s in scenarios)),
                   time_limit=time_limit)
    sim.reset(list(scenarios))
    R = sim.R
    gen = torch.Generator().manual_seed(seed)
    ret = np.zeros((E, R))
    steps = np.zeros((E, R), dtype=np.int64)
    energy = np.zeros((E, R))
    reached = np.zeros((E, R), dtype=bool)
    collided = np.zeros(E, dtype=bool)
    alive = sim.running.copy()
    actions = np.zeros((E, R), dtype=np.int64)
    while alive.any():
        live = sim.active & alive[:, None]
        obs = torch.from_numpy(sim.obs[live].astype(np.float32)).to(device)
        if shield is None:
            acts = greedy_actions(net, obs, n_quantiles, cvar, gen).cpu().numpy()
        else:
            q = greedy_values(net, obs, n_quantiles, cvar, gen).cpu().numpy()
            e_idx, r_idx = np.nonzero(live)
            keys = np.stack([e_idx, r_idx, steps[live]], axis=1)
            acts = shielded_actions(shield, q, obs.cpu().numpy(), keys)
        actions[:] = 0
        actions[live] = acts
        energy[live] += action_energy(acts)
        steps[live] += 1
        res = sim.step(actions, envs=alive)
        ret += res.reward
        reached |= res.reached & ~res.collision
        collided |= res.collision.any(axis=1)
        alive &= sim.running & ~collided
    n_ves = np.array([s.n_vessels for s in scenarios])
    slot = np.arange(R)[None, :] < n_ves[:, None]
    success = (reached | ~slot).all(axis=1) & ~collided
    dt = np.array([[s.vessel_params(i).dt * s.vessel_params(i).n_sub if i < s.n_vessels
                    else 0.0 for i in range(R)] for s in scenarios])
    ok = reached & slot
    out: dict[str, Any] = {
        "success_rate": float(success.mean()),
        "mean_return": float(np.mean([ret[e, :n_ves[e]].mean() for e in range(E)])),
        "time": float((steps * dt)[ok].mean()) if ok.any() else None,
        "energy": float(energy[ok].mean()) if ok.any() else None,
        "collision_rate": float(collided.mean()),
        "timeout_rate": float((~success & ~collided).mean()),
        "episodes": E,
    }
    stage_arr = np.asarray(stage_of)
    for k in sorted(set(stage_of)):
        out[f"stage{k + 1}/success_rate"] = float(success[stage_arr == k].mean())
    out["seconds"] = time.perf_counter() - t0
    return out
