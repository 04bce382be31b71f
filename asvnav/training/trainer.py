"""IQN and DQN training with parameter sharing (paper Algorithm 1), top to bottom.

One network acts for every vessel; every active vessel's transition goes into one replay
buffer; a vessel that collides or reaches its goal leaves its episode (a terminal
transition); an episode ends when every vessel has left or after `time_limit` steps (a
truncation: the last transitions bootstrap). IQN and DQN share everything except the
network head and the loss:

- IQN (paper eqs 14-16): delta_ij = r + gamma * Z_tau'_j(s', pi(s')) - Z_tau_i(s, a), the
  quantile Huber loss rho^kappa_tau(delta) = |tau - 1{delta < 0}| * L_kappa(delta) / kappa,
  summed over the N online samples i and averaged over the N' target samples j; pi(s') is
  greedy on the target network's mean over the same N' samples (`target="mean"`) or, for
  the ablation, each target sample takes its own max over actions
  (`target="per-quantile-max"`, Z_j = max_a Z_tau'_j(s', a)).
- DQN: Huber (smooth L1) loss on r + gamma * max_a Q_target(s', a) - Q(s, a).

Counting (see `asvnav.training.config`): `global_step` counts environment steps (one step
of one environment, all its vessels). `n_envs` environments are stepped together with one
batched forward pass for all their vessels, so one loop iteration adds `n_envs` environment
steps and is followed by the gradient steps they are owed: after S environment steps,
exactly (S - learning_starts) // train_freq updates have been done, the paper's one per 4
steps. The only difference to stepping one environment at a time is that the n_envs
environments of an iteration act with the same weights (a lag of at most
n_envs / train_freq = 4 updates). The target copy happens after the update that brings S
to a multiple of `target_update_freq`. Runs are deterministic given the seed, and a resume
from a checkpoint continues bit for bit when the replay buffer was saved with it
(`save_replay`); without it, the buffer is first refilled with `learning_starts`
environment steps of the current policy that are not counted (a "replay_refill" event in
metrics.jsonl).
"""

from __future__ import annotations

import copy
import json
import logging
import math
import os
import random
import signal
import stat
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from asvnav.errors import UserError, printable
from asvnav.paths import check_kind as _check_kind
from asvnav.paths import open_run_file as _open_run_file
from asvnav.paths import read_json_lines, write_bytes_atomic
from asvnav.policies.shield import ShieldedPolicy
from asvnav.sim.batch import BatchSim
from asvnav.sim.generate import Stage, generate_for_stage, stage_at
from asvnav.sim.layout import N_ACTIONS
from asvnav.sim.scenario import from_asvnav_dict
from asvnav.training.checkpoint import (
    compute_config_hash,
    load_checkpoint,
    save_checkpoint,
    state_dict_mismatch,
)
from asvnav.training.config import (
    TrainConfig,
    check_generation,
    learning_dict,
    resolve_schedule,
    save_json,
    to_dict,
    validate,
)
from asvnav.training.evaluation import (
    eval_scenarios,
    evaluate_network,
    greedy_actions,
    greedy_values,
    shielded_actions,
)
from asvnav.training.networks import IQN, build_network
from asvnav.training.replay import ReplayBuffer

log = logging.getLogger(__name__)

Batch = tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]
"""(obs [B,39], action int64 [B], reward [B], next_obs [B,39], terminal float [B])."""


# =====================================================================================
# Losses and TD targets: the only part (with the network head) where IQN and DQN differ
# =====================================================================================


def quantile_huber_loss(pred: torch.Tensor, target: torch.Tensor, taus: torch.Tensor,
                        kappa: float = 1.0) -> torch.Tensor:
    """Paper eq 16: mean over the batch of (1/N') sum_i sum_j rho^kappa_tau_i(delta_ij).

    pred: Z_tau_i(s, a) [B, N]; target: r + gamma Z_tau'_j [B, N'] (no gradient);
    taus: tau_i [B, N]; delta_ij = target_j - pred_i."""
    delta = target.unsqueeze(1) - pred.unsqueeze(2)  # [B, N, N']
    abs_delta = delta.abs()
    huber = torch.where(abs_delta <= kappa, 0.5 * delta.pow(2), kappa * (abs_delta - 0.5 * kappa))
    weight = (taus.unsqueeze(2) - (delta.detach() < 0).to(delta.dtype)).abs()
    return (weight * huber / kappa).sum(dim=1).mean(dim=1).mean()


def iqn_target(target_net: nn.Module, next_obs: torch.Tensor, reward: torch.Tensor,
               terminal: torch.Tensor, gamma: float, target_taus: torch.Tensor,
               mode: str = "mean") -> torch.Tensor:
    """TD targets [B, N'] = r + gamma (1 - terminal) Z_tau'_j(s', a') at taus [B, N'].

    mode "mean": a' = argmax_a mean_j Z_tau'_j(s', a) (the paper's pi(s')); mode
    "per-quantile-max": each sample j takes max_a Z_tau'_j(s', a)."""
    z_next = target_net(next_obs, target_taus)  # [B, N', 9]
    if mode == "mean":
        a_next = z_next.mean(dim=1).argmax(dim=-1)  # [B]
        z = z_next.gather(2, a_next[:, None, None].expand(-1, z_next.shape[1], 1)).squeeze(2)
    elif mode == "per-quantile-max":
        z = z_next.max(dim=2).values
    else:
        raise ValueError(f"unknown IQN target {mode!r}")
    return reward.unsqueeze(1) + gamma * (1.0 - terminal).unsqueeze(1) * z


def dqn_target(target_net: nn.Module, next_obs: torch.Tensor, reward: torch.Tensor,
               terminal: torch.Tensor, gamma: float) -> torch.Tensor:
    """TD targets [B] = r + gamma (1 - terminal) max_a Q_target(s', a)."""
    return reward + gamma * (1.0 - terminal) * target_net(next_obs).max(dim=-1).values


def draw_taus(cfg: TrainConfig, batch_size: int, generator: torch.Generator
              ) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """IQN: (taus [B, N], target taus [B, N']) ~ U(0, 1) (phi = 1 while learning);
    DQN: (None, None)."""
    if cfg.algo != "iqn":
        return None, None
    taus = torch.rand(batch_size, cfg.n_quantiles, generator=generator)
    return taus, torch.rand(batch_size, cfg.n_target_quantiles, generator=generator)


def iqn_td_target(target_net: nn.Module, batch: Batch, target_taus: torch.Tensor | None,
                  cfg: TrainConfig) -> torch.Tensor:
    """IQN TD targets [B, N'] of a batch (`iqn_target` with the config's target form)."""
    _, _, reward, next_obs, terminal = batch
    assert target_taus is not None
    return iqn_target(target_net, next_obs, reward, terminal, cfg.gamma,
                      target_taus.to(next_obs.device), cfg.target)


def dqn_td_target(target_net: nn.Module, batch: Batch, target_taus: torch.Tensor | None,
                  cfg: TrainConfig) -> torch.Tensor:
    """DQN TD targets [B] of a batch."""
    _, _, reward, next_obs, terminal = batch
    return dqn_target(target_net, next_obs, reward, terminal, cfg.gamma)


def iqn_loss(q_net: nn.Module, batch: Batch, target: torch.Tensor,
             taus: torch.Tensor | None, cfg: TrainConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """(quantile Huber loss, mean Z(s, a)) of a batch against its TD targets [B, N'].

    With cfg.fused_backward the online network's forward and backward pass are the
    hand-derived `FusedIQNLoss` (same loss and gradients to float rounding, fewer ops)."""
    obs, action = batch[0], batch[1]
    assert taus is not None
    taus = taus.to(obs.device)
    if cfg.fused_backward:
        return FusedIQNLoss.apply(obs, taus, action, target, cfg.kappa, q_net.cos_basis,
                                  *fused_parameters(q_net))
    z = q_net(obs, taus)  # [B, N, 9]
    z_a = z.gather(2, action[:, None, None].expand(-1, taus.shape[1], 1)).squeeze(2)
    return quantile_huber_loss(z_a, target, taus, cfg.kappa), z_a.detach().mean()


def dqn_loss(q_net: nn.Module, batch: Batch, target: torch.Tensor,
             taus: torch.Tensor | None, cfg: TrainConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """(Huber TD loss, mean Q(s, a)) of a batch against its TD targets [B]."""
    obs, action = batch[0], batch[1]
    q_a = q_net(obs).gather(1, action[:, None]).squeeze(1)
    return F.smooth_l1_loss(q_a, target), q_a.detach().mean()


#: algo -> (TD target, loss): with the network head, all that differs between the two.
LEARNING_RULES: dict[str, tuple[Callable[..., torch.Tensor],
                                Callable[..., tuple[torch.Tensor, torch.Tensor]]]] = {
    "iqn": (iqn_td_target, iqn_loss), "dqn": (dqn_td_target, dqn_loss)}


# -------------------------------------------------------------------------------------
# Fast path: the IQN online pass with a hand-derived backward (one autograd node)
# -------------------------------------------------------------------------------------


def fused_parameters(net: nn.Module) -> list[torch.Tensor]:
    """The IQN parameters in `FusedIQNLoss` order: self/static/dynamic encoder, cos
    embedding, hidden, hidden_2, output (weight, bias each)."""
    iqn = cast(IQN, net)
    layers = (*iqn.encoder_linears(),
              iqn.cos_embedding, iqn.hidden_layer, iqn.hidden_layer_2, iqn.output_layer)
    return [t for layer in layers for t in (layer.weight, layer.bias)]


class FusedIQNLoss(torch.autograd.Function):
    """`quantile_huber_loss` of the online IQN's Z_tau(s, a), forward and backward by hand.

    forward(obs [B,39], taus [B,N], action [B], target [B,N'], kappa, cos_basis [64],
    *fused_parameters) -> (loss, mean Z(s, a)). The backward pass reuses the forward's
    activations and computes only the taken action's output row; the gradients equal
    autograd's to float rounding (tests/test_training.py checks it)."""

    @staticmethod
    def forward(ctx: Any, obs: torch.Tensor, taus: torch.Tensor, action: torch.Tensor,
                target: torch.Tensor, kappa: float, basis: torch.Tensor,
                *params: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        Ws, bs, Wt, bt, Wd, bd, We, be, W1, b1, W2, b2, W3, b3 = params
        B, N = taus.shape
        M, s0, s1 = B * N, Ws.shape[1], Ws.shape[1] + Wt.shape[1]
        parts = (obs[:, :s0], obs[:, s0:s1], obs[:, s1:])
        f = torch.cat([torch.addmm(b, x, W.t()) for x, W, b in
                       zip(parts, (Ws, Wt, Wd), (bs, bt, bd), strict=True)], 1).relu_()
        cos = torch.cos(taus.reshape(M, 1) * basis)  # [M, 64]
        e = torch.addmm(be, cos, We.t()).relu_()  # [M, F]
        x = (f.unsqueeze(1) * e.view(B, N, -1)).view(M, -1)  # [M, F]
        h1 = torch.addmm(b1, x, W1.t()).relu_()
        h2 = torch.addmm(b2, h1, W2.t()).relu_()
        rows = action.repeat_interleave(N)  # [M]
        w3a = W3[rows]  # [M, H]
        z_a = (h2 * w3a).sum(1).add_(b3[rows]).view(B, N)
        delta = target.unsqueeze(1) - z_a.unsqueeze(2)  # [B, N, N']
        weight = (taus.unsqueeze(2) - (delta < 0).to(delta.dtype)).abs()
        abs_delta = delta.abs()
        huber = torch.where(abs_delta <= kappa, 0.5 * delta * delta,
                            kappa * (abs_delta - 0.5 * kappa))
        scale = 1.0 / (B * target.shape[1] * kappa)
        loss = (weight * huber).sum() * scale
        # dL/dZ_i = -scale * sum_j |tau_i - 1{delta_ij < 0}| clamp(delta_ij, -kappa, kappa)
        g = (weight * delta.clamp(-kappa, kappa)).sum(2).mul_(-scale).view(M, 1)
        ctx.save_for_backward(obs, cos, f, e, x, h1, h2, w3a, rows, g, *params)
        ctx.shape = (B, N, s0, s1)
        mean_z = z_a.mean()
        ctx.mark_non_differentiable(mean_z)
        return loss, mean_z

    @staticmethod
    def backward(ctx: Any, grad_loss: torch.Tensor, _grad_mean: Any) -> tuple[Any, ...]:
        obs, cos, f, e, x, h1, h2, w3a, rows, g, *params = ctx.saved_tensors
        Ws, bs, Wt, bt, Wd, bd, We, be, W1, b1, W2, b2, W3, b3 = params
        B, N, s0, s1 = ctx.shape
        relu_back = torch.ops.aten.threshold_backward
        g = g * grad_loss
        dW3 = torch.zeros_like(W3).index_add_(0, rows, g * h2)
        db3 = torch.zeros_like(b3).index_add_(0, rows, g.view(-1))
        dh2 = relu_back(g * w3a, h2, 0)
        dW2, db2 = dh2.t().mm(h1), dh2.sum(0)
        dh1 = relu_back(dh2.mm(W2), h1, 0)
        dW1, db1 = dh1.t().mm(x), dh1.sum(0)
        dx = dh1.mm(W1).view(B, N, -1)
        df = relu_back((dx * e.view(B, N, -1)).sum(1), f, 0)  # [B, F]
        de = relu_back((dx * f.unsqueeze(1)).view(B * N, -1), e, 0)  # [M, F]
        dWe, dbe = de.t().mm(cos), de.sum(0)
        grads = []
        col = 0
        for x_part, W in zip((obs[:, :s0], obs[:, s0:s1], obs[:, s1:]), (Ws, Wt, Wd),
                             strict=True):
            d = df[:, col:col + W.shape[0]]
            grads += [d.t().mm(x_part), d.sum(0)]
            col += W.shape[0]
        grads += [dWe, dbe, dW1, db1, dW2, db2, dW3, db3]
        return (None, None, None, None, None, None, *grads)


def make_shield(cfg: TrainConfig) -> ShieldedPolicy | None:
    """The safety layer of a run with `cfg.shield` (None without)."""
    if not cfg.shield:
        return None
    # the current model and margin the in-loop runs were made with (the layer's defaults
    # are now "linear+learned" and a margin that grows with the current)
    return ShieldedPolicy(None, horizon=cfg.shield_horizon, margin=cfg.shield_margin,
                          current="linear", margin_per_current=0.0)


def linear_schedule(start: float, end: float, duration: float, t: int) -> float:
    """start -> end linearly over `duration` steps, then end."""
    if duration <= 0:
        return end
    return start + min(1.0, t / duration) * (end - start)


def updates_owed(step: int, cfg: TrainConfig) -> int:
    """Gradient steps due after `step` environment steps: one per train_freq after
    learning_starts."""
    return max(0, step - cfg.learning_starts) // cfg.train_freq


# =====================================================================================
# Run directory, checkpoint state
# =====================================================================================

LATEST = "checkpoints/latest.pt"
BEST = "checkpoints/best.pt"
REPLAY = "checkpoints/replay.npz"
METRICS = "metrics.jsonl"
CONFIG = "config.json"
SIM_ARRAYS = ("pos", "theta", "speed", "vel", "goal", "active", "n_vessels", "vessel_params",
              "env_params", "core_pos", "core_cw", "core_gamma", "n_cores", "obstacle_pos",
              "obstacle_r", "n_obstacles", "steps", "running", "obs")


def run_name(cfg: TrainConfig, when: float | None = None) -> str:
    """{schedule}__{algo}__{seed}__{YYYYmmdd-HHMMSS}; custom schedules become 'custom'."""
    sched = cfg.schedule if cfg.schedule in ("paper", "reference") else "custom"
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(when))
    return f"{sched}__{cfg.algo}__{cfg.seed}__{stamp}"


def new_run_dir(out: str | Path, cfg: TrainConfig, when: float | None = None) -> Path:
    """Create a fresh run directory under `out` (never reuses an existing one)."""
    base = Path(out) / run_name(cfg, when)
    path, k = base, 1
    while True:
        try:
            path.mkdir(parents=True, exist_ok=False)
            return path
        except FileExistsError:
            k += 1
            path = base.with_name(f"{base.name}-{k}")


def _sim_state(sim: BatchSim) -> dict[str, Any]:
    state: dict[str, Any] = {k: torch.from_numpy(getattr(sim, k).copy()) for k in SIM_ARRAYS}
    state["capacity"] = [sim.n_envs, sim.R, sim.V, sim.O, sim.time_limit]
    # through JSON: plain Python values only (checkpoints load with weights_only=True)
    state["scenarios"] = [None if s is None else json.loads(json.dumps(s.to_asvnav_dict()))
                          for s in sim.scenarios]
    return state


def _sim_capacity(cfg: TrainConfig, stages: tuple[Stage, ...]) -> list[int]:
    """[n_envs, vessels, vortices, obstacles, time limit] of the run's BatchSim, as the
    config implies (what a checkpoint's sim state must have)."""
    return [cfg.n_envs, max(1, max(s.n_vessels for s in stages)),
            max(1, max(s.n_cores for s in stages)),
            max(1, max(s.n_obstacles for s in stages)), cfg.time_limit]


def _checked_array(value: Any, name: str, dtype: Any, shape: tuple[int, ...]) -> np.ndarray:
    """The numpy view of a checkpoint tensor of `dtype` and `shape`, finite if floating;
    ValueError naming it otherwise."""
    if not isinstance(value, torch.Tensor):
        raise ValueError(f"{name} is a {type(value).__name__}, not a tensor")
    if value.layout != torch.strided or value.device.type != "cpu":
        raise ValueError(f"{name} is not a dense CPU tensor")
    a = value.numpy()
    if a.dtype != np.dtype(dtype) or a.shape != shape:
        raise ValueError(f"{name} is {a.dtype} {tuple(a.shape)}, expected "
                         f"{np.dtype(dtype)} {shape}")
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        raise ValueError(f"{name} holds NaN or infinite values")
    return a


def _restore_sim(state: Any, capacity: list[int]) -> BatchSim:
    """The BatchSim of a checkpoint's sim state; its capacity must be `capacity` (what the
    config implies: a hostile one asked for terabytes) and every array must have the dtype
    and shape of a fresh BatchSim's, counts within the capacity. Raises ValueError."""
    if not isinstance(state, dict):
        raise ValueError("sim is not a dict")
    got = state["capacity"]
    if not isinstance(got, list | tuple) or [type(x) for x in got] != [int] * 5 \
            or list(got) != capacity:
        raise ValueError(f"sim capacity {printable(got, 80)} is not the config's {capacity}")
    E, R, V, O, limit = capacity
    sim = BatchSim(E, max_vessels=R, max_cores=V, max_obstacles=O, time_limit=limit)
    arrays = {k: _checked_array(state[k], f"sim {k}", getattr(sim, k).dtype,
                                getattr(sim, k).shape) for k in SIM_ARRAYS}
    for k, most in (("n_vessels", R), ("n_cores", V), ("n_obstacles", O), ("steps", limit)):
        if not ((arrays[k] >= 0) & (arrays[k] <= most)).all():
            raise ValueError(f"sim {k} is outside 0..{most}")
    for k, a in arrays.items():
        getattr(sim, k)[...] = a
    scenarios = state["scenarios"]
    if not isinstance(scenarios, list) or len(scenarios) != E:
        raise ValueError(f"sim scenarios is not a list of {E}")
    sim.scenarios = [None if d is None else from_asvnav_dict(d) for d in scenarios]
    return sim


#: Counters that are integers, and the smallest value each may have.
_INT_COUNTERS = {"global_step": 0, "n_updates": 0, "episodes": 0, "last_eval_step": -1,
                 "last_log_step": 0}


def _checked_counters(value: Any, cfg: TrainConfig) -> dict[str, Any]:
    """A checkpoint's counters, each of its type and range (global_step and n_updates
    required, at most as many updates as the steps owe). Raises ValueError."""
    if not isinstance(value, dict):
        raise ValueError(f"counters is a {type(value).__name__}, not a dict")
    out: dict[str, Any] = {}
    for k, v in value.items():
        if k in _INT_COUNTERS:
            if type(v) is not int or not _INT_COUNTERS[k] <= v < 2**62:
                raise ValueError(f"counter {k} is {printable(repr(v), 60)}, not an integer "
                                 f">= {_INT_COUNTERS[k]}")
        elif k in ("eval_success_rate", "best_success_rate"):
            if v is not None and (type(v) not in (int, float) or not 0 <= v <= 1):
                raise ValueError(f"counter {k} is {printable(repr(v), 60)}, not a rate")
        elif k == "acc":
            if not isinstance(v, dict) or len(v) > 64 or not all(
                    isinstance(a, str) and type(b) in (int, float) and math.isfinite(b)
                    for a, b in v.items()):
                raise ValueError("counter acc is not a dict of finite numbers")
            v = {**Counters().acc, **{a: float(b) for a, b in v.items()}}
        else:
            raise ValueError(f"unknown counter {printable(repr(k), 60)}")
        out[k] = v
    for k in ("global_step", "n_updates"):
        if k not in out:
            raise ValueError(f"counter {k} is missing")
    if out["n_updates"] > updates_owed(out["global_step"], cfg):
        raise ValueError(f"{out['n_updates']} updates is more than {out['global_step']} "
                         "steps owe")
    return out


def _optimizer_settings(optimizer: torch.optim.Optimizer) -> list[dict[str, Any]]:
    """The optimizer's settings per parameter group (all but the parameters)."""
    return [{k: copy.deepcopy(v) for k, v in g.items() if k != "params"}
            for g in optimizer.param_groups]


def _check_optimizer(optimizer: torch.optim.Optimizer, settings: list[dict[str, Any]]
                     ) -> None:
    """After load_state_dict: the settings are put back to the run's (`settings`, a fresh
    optimizer's, which the config determines: a checkpoint's lr "x" broke the first step),
    and each parameter's Adam state must be shaped as the parameter; ValueError."""
    for group, fresh in zip(optimizer.param_groups, settings, strict=True):
        group.update(copy.deepcopy(fresh))
    for group in optimizer.param_groups:
        for p in group["params"]:
            st = optimizer.state.get(p, {})
            if set(st) - {"step", "exp_avg", "exp_avg_sq"}:
                raise ValueError("optimizer state has unknown entries")
            for k in ("exp_avg", "exp_avg_sq"):
                if k in st:
                    _checked_array(st[k], f"optimizer {k}", np.float32, tuple(p.shape))
            if "step" in st:
                _checked_array(st["step"], "optimizer step", np.float32, ())


def _np_state(rng: np.random.Generator) -> dict[str, Any]:
    st = rng.bit_generator.state
    return {"bit_generator": st["bit_generator"], "state": str(st["state"]["state"]),
            "inc": str(st["state"]["inc"]), "has_uint32": st["has_uint32"],
            "uinteger": st["uinteger"]}


def _checked_rng(rng: Any) -> dict[str, Any]:
    """A checkpoint's generator states, their types checked before any is indexed or set
    (a damaged file may hold a tensor where a tuple was: torch would warn, then fail).
    Raises TypeError."""
    if not isinstance(rng, dict):
        raise TypeError(f"rng is a {type(rng).__name__}, not a dict")
    py = rng["python"]
    if not (isinstance(py, list | tuple) and len(py) == 3 and isinstance(py[1], list | tuple)):
        raise TypeError("rng python is not the state of Python's random (3 items)")
    for key in ("torch", "act_taus", "learn_taus"):
        if not isinstance(rng[key], torch.Tensor) or rng[key].dtype != torch.uint8:
            raise TypeError(f"rng {key} is not a generator state (a uint8 tensor)")
    return rng


def _np_restore(d: dict[str, Any]) -> np.random.Generator:
    """The generator whose state `_np_state` saved as `d`; a TypeError if `d` is not a
    dict (a damaged checkpoint may hold anything there, a tensor too)."""
    if not isinstance(d, dict):
        raise TypeError(f"a generator state is a dict, not {type(d).__name__}")
    rng = np.random.default_rng()
    rng.bit_generator.state = {
        "bit_generator": d["bit_generator"],
        "state": {"state": int(d["state"]), "inc": int(d["inc"])},
        "has_uint32": d["has_uint32"], "uinteger": d["uinteger"]}
    return rng


@dataclass
class Counters:
    """Progress counters saved in checkpoints."""

    global_step: int = 0
    """Environment steps collected."""
    n_updates: int = 0
    """Gradient steps done."""
    episodes: int = 0
    """Training episodes finished."""
    last_eval_step: int = -1
    """global_step of the last evaluation."""
    last_log_step: int = 0
    """global_step of the last metrics line."""
    eval_success_rate: float | None = None
    """Success rate of the last evaluation."""
    best_success_rate: float | None = None
    """Highest evaluation success rate so far (best.pt)."""
    acc: dict[str, float] = field(default_factory=lambda: {
        "loss": 0.0, "q": 0.0, "updates": 0.0, "ep_return": 0.0, "ep_success": 0.0,
        "ep_length": 0.0, "episodes": 0.0})
    """Sums since the last metrics line."""


# =====================================================================================
# The trainer
# =====================================================================================


def train(cfg: TrainConfig, run_dir: str | Path, *, resume: bool = False,
          until: int | None = None, progress: bool = True,
          progress_position: int | None = None) -> dict[str, Any]:
    """Train (or, with resume=True, continue) the run in `run_dir`; returns a summary.

    until: stop after this many environment steps (a checkpoint is written), e.g. to
    split a run in chunks; the run continues later with resume=True. The run directory
    is locked while training (a second process on it gets a UserError)."""
    run_dir = Path(run_dir)
    if not resume and (run_dir / CONFIG).exists():
        raise UserError(f"{run_dir}: already holds a run (config.json); resume it instead")
    if resume:  # the checks of a fresh run's config, before anything is generated
        try:
            check_generation(validate(cfg))
        except (ValueError, TypeError) as exc:
            raise UserError(f"{run_dir / CONFIG}: bad config: {printable(exc, 300)}") \
                from None
    run_dir.mkdir(parents=True, exist_ok=True)
    lock = _lock_run(run_dir)
    try:
        _check_checkpoints_dir(run_dir / Path(LATEST).parent)
        return _train(cfg, run_dir, resume, until, progress, progress_position)
    finally:
        lock.close()


def _train(cfg: TrainConfig, run_dir: Path, resume: bool, until: int | None, progress: bool,
           progress_position: int | None) -> dict[str, Any]:
    """The body of `train`."""
    stages: tuple[Stage, ...] = resolve_schedule(cfg.schedule, cfg.total_steps)
    config_hash = compute_config_hash(learning_dict(cfg))
    if resume:  # the checkpoint must be this config's before anything is generated
        ckpt = load_checkpoint(run_dir / LATEST)
        if ckpt["config_hash"] != config_hash:
            raise UserError(f"{run_dir / LATEST}: checkpoint config hash "
                            f"{printable(ckpt['config_hash'], 80)} does not match the run's "
                            "config.json "
                            f"({config_hash})")
    device = torch.device(cfg.device)
    torch.set_num_threads(cfg.threads)
    E = cfg.n_envs
    td_target_fn, loss_fn = LEARNING_RULES[cfg.algo]

    # ---- seeding: independent streams for scenarios, exploration, replay sampling, taus
    random.seed(cfg.seed)
    torch.manual_seed(cfg.seed)  # network initialisation
    scen_rng, act_rng, sample_rng = (np.random.default_rng(s) for s in
                                     np.random.SeedSequence(cfg.seed).spawn(3))
    act_gen = torch.Generator().manual_seed(cfg.seed * 2 + 1)  # acting taus
    learn_gen = torch.Generator().manual_seed(cfg.seed * 2 + 2)  # loss taus

    # ---- networks, optimizer, replay buffer, environments, evaluation set
    q_net = build_network(cfg.algo).to(device)
    if cfg.init_from and not resume:  # fine-tuning: start from a checkpoint's online network
        init = load_checkpoint(cfg.init_from)
        if init["algo"] != cfg.algo:
            raise UserError(f"{cfg.init_from}: a {init['algo']} checkpoint cannot start a "
                            f"{cfg.algo} run")
        try:
            q_net.load_state_dict(init["model"])
        except RuntimeError as exc:  # another network's shapes
            raise UserError(f"{cfg.init_from}: its weights do not fit the {cfg.algo} network "
                            f"of this run: {state_dict_mismatch(exc)}") from None
    target_net = build_network(cfg.algo).to(device)
    target_net.load_state_dict(q_net.state_dict())
    optimizer = torch.optim.Adam(q_net.parameters(), lr=cfg.learning_rate, fused=True)
    rb = ReplayBuffer(cfg.buffer_size)
    sim = BatchSim(E, max_vessels=max(s.n_vessels for s in stages),
                   max_cores=max(1, max(s.n_cores for s in stages)),
                   max_obstacles=max(1, max(s.n_obstacles for s in stages)),
                   time_limit=cfg.time_limit)
    for e in range(E):
        sim.reset_at(e, generate_for_stage(scen_rng, stages[0]))
    eval_set, eval_stage_of = eval_scenarios(stages, cfg.eval_per_stage,
                                             cfg.eval_min_start_goal, cfg.eval_seed)
    c = Counters()
    ep_return = np.zeros((E, sim.R))  # per-vessel return of the running episodes
    ep_reached = np.zeros((E, sim.R), dtype=bool)
    refill = False

    # ---- resume: everything that determines the future of the run
    if resume:
        try:
            q_net.load_state_dict(ckpt["model"])
            target_net.load_state_dict(ckpt["target_model"])
            groups = _optimizer_settings(optimizer)
            optimizer.load_state_dict(ckpt["optimizer"])
            _check_optimizer(optimizer, groups)
            for k, v in _checked_counters(ckpt["counters"], cfg).items():
                setattr(c, k, v)
            rng = _checked_rng(ckpt["rng"])
            random.setstate((rng["python"][0], tuple(rng["python"][1]), rng["python"][2]))
            torch.set_rng_state(rng["torch"])
            scen_rng, act_rng, sample_rng = (_np_restore(rng[k]) for k in
                                             ("scenarios", "act", "sample"))
            act_gen.set_state(rng["act_taus"])
            learn_gen.set_state(rng["learn_taus"])
            sim = _restore_sim(ckpt["sim"], _sim_capacity(cfg, stages))
            ep_return = _checked_array(ckpt["ep_return"], "ep_return", np.float64,
                                       (E, sim.R)).copy()
            ep_reached = _checked_array(ckpt["ep_reached"], "ep_reached", np.bool_,
                                        (E, sim.R)).copy()
        except (KeyError, RuntimeError, ValueError, TypeError, AttributeError, IndexError,
                OverflowError) as exc:
            raise UserError(f"{run_dir / LATEST}: incomplete or corrupt training state "
                            f"({type(exc).__name__}: {printable(exc, 300)})") from None
        if c.global_step >= cfg.total_steps:
            log.warning("%s: already finished (%d steps)", run_dir, c.global_step)
            return {"run_dir": str(run_dir), "step": c.global_step, "updates": c.n_updates,
                    "eval_success_rate": c.eval_success_rate,
                    "best_success_rate": c.best_success_rate, "finished": True,
                    "interrupted": False}
        replay_path = run_dir / REPLAY
        loaded = None
        if replay_path.exists():
            try:
                loaded = rb.load(replay_path)
            except ValueError as exc:
                log.warning("%s; refilling the replay buffer", printable(exc, 500))
        if loaded is not None and loaded != c.global_step:
            log.warning("%s is from step %d, the checkpoint from step %d; refilling",
                        replay_path, loaded, c.global_step)
            rb = ReplayBuffer(cfg.buffer_size)
            loaded = None
        refill = loaded is None
        _truncate_metrics(run_dir / METRICS, c.global_step)
    else:
        save_json(cfg, run_dir / CONFIG)
    # never through a symlink, never blocking on a FIFO (closed in finally)
    metrics_file = os.fdopen(_open_run_file(run_dir / METRICS, os.O_WRONLY | os.O_APPEND),
                             "a")
    run_id = run_dir.name

    def write_metrics(row: dict[str, Any]) -> None:
        metrics_file.write(json.dumps({"step": c.global_step, "time": time.time(), **row})
                           + "\n")
        metrics_file.flush()

    write_metrics({"event": "resume" if resume else "start", "config_hash": config_hash,
                   **({"replay": "refill" if refill else "restored"} if resume else {})})

    # ---- one batched environment step: act for every active vessel, step, store, reset
    actions = np.zeros((E, sim.R), dtype=np.int64)
    # the safety layer in the loop (cfg.shield): its memories are keyed by a per-env
    # episode id (unique within this process; a resume starts fresh memories)
    shield = make_shield(cfg)
    episode_id = np.arange(E, dtype=np.int64)
    next_episode_id = [E]

    def env_step(eps: float) -> None:
        live = sim.active & sim.running[:, None]  # every env runs (finished ones reset)
        obs = sim.obs[live].astype(np.float32)  # [n, 39]
        n = len(obs)
        explore = act_rng.random(n) < eps
        acts = act_rng.integers(0, N_ACTIONS, size=n)
        if shield is None:
            if not explore.all():  # one forward pass for the vessels that act greedily
                greedy = ~explore
                acts[greedy] = greedy_actions(q_net, torch.from_numpy(obs[greedy]).to(device),
                                              cfg.n_action_quantiles, cfg.cvar,
                                              act_gen).cpu().numpy()
        else:
            q = greedy_values(q_net, torch.from_numpy(obs).to(device), cfg.n_action_quantiles,
                              cfg.cvar, act_gen).cpu().numpy()
            proposed = np.where(explore, acts, q.argmax(axis=1))
            e_idx, r_idx = np.nonzero(live)
            keys = np.stack([episode_id[e_idx], r_idx, sim.steps[e_idx]], axis=1)
            acts = shielded_actions(shield, q, obs, keys, proposed)
            replaced = shield.last_changed
            for k, v in (("shield_changed", replaced.sum()), ("shield_decisions", n),
                         ("shield_none_safe", shield.last_none_safe.sum())):
                c.acc[k] = c.acc.get(k, 0.0) + float(v)
            flagged = replaced | shield.last_none_safe
        actions[:] = 0
        actions[live] = acts
        res = sim.step(actions)
        reward = res.reward[live].astype(np.float32)
        if shield is not None and cfg.shield_penalty:  # states the layer had to act in
            reward[flagged] += np.float32(cfg.shield_penalty)
        # every active vessel's transition; terminal = collision or goal (not the time limit)
        rb.add(obs, acts, reward, res.obs[live].astype(np.float32), res.terminated[live])
        ep_return[...] += res.reward
        ep_reached[...] |= res.reached & ~res.collision
        for e in np.flatnonzero(res.done):  # episode over: log it, start the next one
            n_v = int(sim.n_vessels[e])
            c.episodes += 1
            c.acc["episodes"] += 1
            c.acc["ep_return"] += float(ep_return[e, :n_v].mean())
            c.acc["ep_length"] += float(sim.steps[e])
            c.acc["ep_success"] += float(ep_reached[e, :n_v].all())
            ep_return[e] = 0.0
            ep_reached[e] = False
            episode_id[e] = next_episode_id[0]
            next_episode_id[0] += 1
            sim.reset_at(int(e), generate_for_stage(scen_rng, stage_at(stages,
                                                                        c.global_step)[1]))

    # ---- one gradient step
    def gradient_step() -> None:
        batch = tuple(torch.from_numpy(a).to(device) for a in rb.sample(sample_rng,
                                                                        cfg.batch_size))
        taus, target_taus = draw_taus(cfg, cfg.batch_size, learn_gen)
        with torch.no_grad():
            target = td_target_fn(target_net, batch, target_taus, cfg)
        loss, q = loss_fn(q_net, batch, target, taus, cfg)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(q_net.parameters(), cfg.max_grad_norm, foreach=True)
        optimizer.step()
        c.n_updates += 1
        c.acc["loss"] += float(loss.detach())
        c.acc["q"] += float(q)
        c.acc["updates"] += 1
        # hard target copy after the update that completes a target period
        if (cfg.learning_starts + c.n_updates * cfg.train_freq) % cfg.target_update_freq \
                < cfg.train_freq:
            target_net.load_state_dict(q_net.state_dict())

    # ---- checkpointing and evaluation
    def checkpoint(path: str) -> None:
        counters = {k: getattr(c, k) for k in Counters.__dataclass_fields__}
        save_checkpoint(
            run_dir / path, algo=cfg.algo, model=q_net, run_id=run_id, config=to_dict(cfg),
            config_hash=config_hash, step=c.global_step,
            eval_success_rate=c.eval_success_rate,
            target_model={k: v.detach().cpu() for k, v in target_net.state_dict().items()},
            optimizer=optimizer.state_dict(), counters=counters,
            rng={"python": list(random.getstate()), "torch": torch.get_rng_state(),
                 "scenarios": _np_state(scen_rng), "act": _np_state(act_rng),
                 "sample": _np_state(sample_rng), "act_taus": act_gen.get_state(),
                 "learn_taus": learn_gen.get_state()},
            sim=_sim_state(sim), ep_return=torch.from_numpy(ep_return.copy()),
            ep_reached=torch.from_numpy(ep_reached.copy()),
            replay_saved=cfg.save_replay)

    def save_latest() -> None:
        checkpoint(LATEST)
        if cfg.save_replay:
            rb.save(run_dir / REPLAY, c.global_step)

    def evaluate_and_checkpoint() -> None:
        if not eval_set:  # eval_per_stage 0: checkpoints only
            c.last_eval_step = c.global_step
            save_latest()
            return
        res = evaluate_network(q_net, eval_set, eval_stage_of,
                               n_quantiles=cfg.n_action_quantiles, cvar=1.0,
                               time_limit=cfg.eval_time_limit, seed=cfg.eval_seed,
                               device=device, shield=make_shield(cfg))
        c.last_eval_step = c.global_step
        c.eval_success_rate = res["success_rate"]
        write_metrics({f"eval/{k}": v for k, v in res.items()})
        log.info("step %d: eval success %.3f, return %.1f", c.global_step,
                 res["success_rate"], res["mean_return"])
        save_latest()
        if c.best_success_rate is None or res["success_rate"] > c.best_success_rate:
            c.best_success_rate = res["success_rate"]
            checkpoint(BEST)

    # ---- stop cleanly (with a checkpoint) on SIGINT / SIGTERM
    stop_requested = threading.Event()
    old_handlers = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            old_handlers[sig] = signal.signal(sig, lambda *_: stop_requested.set())

    stop_at = cfg.total_steps if until is None else min(cfg.total_steps, until)
    bar = _progress_bar(progress, cfg.total_steps, c.global_step, progress_position, run_id)
    t_log, cpu_log, s_log = time.perf_counter(), time.process_time(), c.global_step
    try:
        # ---- a resume without the replay buffer: refill it first, without learning (these
        # environment steps do not count: global_step, epsilon and the stage stay put)
        if refill:
            eps = linear_schedule(cfg.eps_start, cfg.eps_end,
                                  cfg.eps_fraction * cfg.total_steps, c.global_step)
            collected = 0
            for _ in range(math.ceil(cfg.learning_starts / E)):
                env_step(eps)
                collected += E
            write_metrics({"event": "replay_refill", "env_steps": collected,
                           "transitions": len(rb)})
            log.warning("replay buffer not found: refilled with %d env steps (%d transitions)"
                        " of the current policy before learning on", collected, len(rb))

        # ---- the main loop
        while c.global_step < stop_at and not stop_requested.is_set():
            eps = linear_schedule(cfg.eps_start, cfg.eps_end,
                                  cfg.eps_fraction * cfg.total_steps, c.global_step)
            env_step(eps)  # n_envs environment steps
            c.global_step += E
            for _ in range(updates_owed(c.global_step, cfg) - c.n_updates):
                gradient_step()  # one per train_freq environment steps
            bar.update(E)

            if c.global_step // cfg.log_every > c.last_log_step // cfg.log_every \
                    or c.global_step >= stop_at:
                now, cpu = time.perf_counter(), time.process_time()
                row = _log_row(c, stages, eps, (c.global_step - s_log) / max(now - t_log, 1e-9),
                               len(rb))
                row["charts/cpu_ms_per_step"] = 1e3 * (cpu - cpu_log) / max(1, c.global_step
                                                                           - s_log)
                write_metrics(row)
                t_log, cpu_log, s_log = now, cpu, c.global_step
                c.last_log_step = c.global_step
                bar.set_postfix(_postfix(row, c), refresh=False)
            if c.global_step // cfg.eval_every > max(c.last_eval_step, 0) // cfg.eval_every \
                    or (c.global_step >= cfg.total_steps and c.last_eval_step < c.global_step):
                t_eval, cpu_eval = time.perf_counter(), time.process_time()
                evaluate_and_checkpoint()
                # evaluation and checkpointing do not count in charts/steps_per_s
                t_log += time.perf_counter() - t_eval
                cpu_log += time.process_time() - cpu_eval
                bar.set_postfix(_postfix({}, c), refresh=False)
        if c.last_eval_step != c.global_step:
            save_latest()
        if c.global_step >= cfg.total_steps:
            write_metrics({"event": "done"})
    finally:
        bar.close()
        metrics_file.close()
        for sig, h in old_handlers.items():
            signal.signal(sig, h)
    return {"run_dir": str(run_dir), "step": c.global_step, "updates": c.n_updates,
            "eval_success_rate": c.eval_success_rate,
            "best_success_rate": c.best_success_rate,
            "finished": c.global_step >= cfg.total_steps,
            "interrupted": stop_requested.is_set()}


# =====================================================================================
# Helpers
# =====================================================================================


def _log_row(c: Counters, stages: tuple[Stage, ...], eps: float, sps: float,
             replay_size: int) -> dict[str, Any]:
    a = c.acc
    row: dict[str, Any] = {
        "charts/epsilon": eps,
        "charts/stage": stage_at(stages, c.global_step)[0] + 1,
        "charts/steps_per_s": sps,
        "charts/updates": c.n_updates,
        "charts/replay_size": replay_size,
        "charts/episodes": c.episodes,
    }
    if a["updates"]:
        row["losses/td_loss"] = a["loss"] / a["updates"]
        row["losses/q_values"] = a["q"] / a["updates"]
    if a["episodes"]:
        row["charts/episodic_return"] = a["ep_return"] / a["episodes"]
        row["charts/episodic_length"] = a["ep_length"] / a["episodes"]
        row["charts/episode_success"] = a["ep_success"] / a["episodes"]
    if a.get("shield_decisions"):
        row["charts/shield_changed"] = a["shield_changed"] / a["shield_decisions"]
        row["charts/shield_none_safe"] = a["shield_none_safe"] / a["shield_decisions"]
    for k in a:
        a[k] = 0.0
    return row


def _postfix(row: dict[str, Any], c: Counters) -> dict[str, str]:
    out = {}
    if "charts/epsilon" in row:
        out["eps"] = f"{row['charts/epsilon']:.3f}"
        out["stage"] = str(row["charts/stage"])
    if c.eval_success_rate is not None:
        out["eval"] = f"{c.eval_success_rate:.2f}"
    return out


def _progress_bar(enabled: bool, total: int, initial: int, position: int | None,
                  desc: str) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="step", unit_scale=True, disable=not enabled,
                dynamic_ncols=True, position=position, desc=desc if position is not None
                else None, smoothing=0.05)


def _lock_run(run_dir: Path) -> Any:
    """Hold an exclusive lock on the run directory (released when the file is closed).

    The lock file is opened without following a symlink, without blocking on a FIFO and
    without truncating, and must be a regular file: a hostile `.lock` is refused, never
    written through."""
    import fcntl

    path = run_dir / ".lock"
    fd = _open_run_file(path, os.O_RDWR)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        raise UserError(f"{run_dir}: in use by another training process") from None
    return os.fdopen(fd, "r+b", buffering=0)


def _check_checkpoints_dir(path: Path) -> None:
    """A run's checkpoints/ is missing (it is created) or a directory of its own: a
    symlink (checkpoints written through it would land elsewhere) or any other kind of
    file is a UserError, before anything is trained."""
    _check_kind(path, stat.S_ISDIR, "a run's checkpoints must be a directory of its own "
                "(never followed)", "not a directory")


def _truncate_metrics(path: Path, step: int) -> None:
    """Drop metrics lines written after `step` (they will be written again). The file is
    replaced atomically; a metrics file that is a symlink or not a regular file is a
    UserError (nothing is written through a link)."""
    if not _check_kind(path, stat.S_ISREG, "a run's metrics file must be a regular file",
                       "not a regular file"):
        return
    keep = []
    for line, row in read_json_lines(path):  # a line that is not a JSON object goes
        at = row.get("step", 0)
        if isinstance(at, int | float) and not isinstance(at, bool) and at <= step:
            keep.append(line)
    write_bytes_atomic(path, "".join(k + "\n" for k in keep).encode())
