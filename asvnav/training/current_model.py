"""Training of the safety layer's learned current predictor (`asvnav train current`).

Data: episodes of generated scenarios run by a policy (the shipped adaptive IQN behind the
layer by default). At each decision of each vessel the sample is what the layer itself
measures: the current where the last sub-step started, with that point. The input is the
vessel's last `history` samples in its ego frame (see asvnav.policies.current_model); the
target is the true current field on the ego grid, clipped to `MAX_CURRENT`.

Model: a two-hidden-layer ReLU MLP, trained with Adam and a cosine learning rate on a
squared error weighted towards the vessel, exp(-|g| / weight_length) per grid point g.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from asvnav.policies.base import make_policy
from asvnav.policies.current_model import CurrentPredictor, GridSpec
from asvnav.policies.shield import MAX_CURRENT
from asvnav.sim.batch import BatchSim
from asvnav.sim.generate import eval_level_stage, generate_for_stage
from asvnav.sim.scenario import Scenario


@dataclass(frozen=True)
class CurrentTrainConfig:
    """Data and training settings of `asvnav train current`."""

    history: int = 8
    size: int = 15
    spacing: float = 2.0
    hidden: int = 256
    epochs: int = 12
    batch: int = 512
    lr: float = 1e-3
    weight_length: float = 5.0
    seed: int = 0
    policy: str = "adaptive-iqn+shield"
    #: The policy's parameters: the layer as it was before the learned predictor (linear
    #: current, 3 s), so that the data do not depend on a predictor file already shipped.
    policy_params: tuple[tuple[str, Any], ...] = (
        ("shield_current", "linear"), ("shield_horizon", 3.0), ("shield_margin", 1.0),
        ("shield_margin_per_current", 0.0))
    #: (level, obstacles, episodes, scenario seed) of each generated set.
    sets: tuple[tuple[int, bool, int, int], ...] = (
        (4, True, 300, 704), (3, True, 300, 703), (4, False, 100, 714), (3, False, 100, 713))
    chunk: int = 100


def _rotations(theta: np.ndarray) -> np.ndarray:
    """World -> ego rotations [n, 2, 2] for headings theta [n]."""
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([np.stack([c, s], -1), np.stack([-s, c], -1)], -2)


@dataclass
class Decisions:
    """What `collect` records at every decision (N of them, in the order taken)."""

    x: np.ndarray
    """float32 [N, history, 4]: the samples, newest first, (x, y, u, v) in the ego frame."""
    mask: np.ndarray
    """float32 [N, history]: 1 for the samples held."""
    target: np.ndarray
    """float32 [N, size * size, 2]: the true field on the ego grid, clipped."""
    keys: np.ndarray
    """int [N, 3]: (episode index, vessel, step)."""
    pose: np.ndarray
    """float [N, 5]: the vessel's world position (x, y), heading and the true current
    (u, v) where it is."""


def collect(scenarios: Sequence[Scenario], spec: GridSpec, policy: Any) -> Decisions:
    """Run `scenarios` with `policy` (keyed) and record every decision."""
    E = len(scenarios)
    sim = BatchSim(E, max_vessels=max(s.n_vessels for s in scenarios),
                   max_cores=max(1, max(s.n_cores for s in scenarios)),
                   max_obstacles=max(1, max(s.n_obstacles for s in scenarios)))
    sim.reset(list(scenarios))
    if hasattr(policy, "reset"):
        policy.reset()
    K = spec.history
    grid = spec.points()
    hist = np.zeros((E, sim.R, K, 4))  # world frame: sample point, current
    held = np.zeros((E, sim.R), dtype=np.int64)
    dts = np.array([[s.vessel_params(min(r, s.n_vessels - 1)).dt for r in range(sim.R)]
                    for s in scenarios])
    xs, ms, ys, ks, ps_ = [], [], [], [], []
    t = 0
    while sim.running.any():
        live = sim.active & sim.running[:, None]
        idx = np.argwhere(live)
        e_i, r_i = idx[:, 0], idx[:, 1]
        pos = sim.pos[e_i, r_i]
        ps = pos - sim.vel[e_i, r_i] * dts[e_i, r_i, None]
        rot = _rotations(sim.theta[e_i, r_i])
        world = pos[:, None, :] + np.einsum("gk,nkj->ngj", grid, rot)  # R(th) g
        cur = np.empty_like(ps)
        here = np.empty_like(ps)
        field = np.empty_like(world)
        for e in np.unique(e_i):
            rows = np.nonzero(e_i == e)[0]
            cur[rows] = sim.current_at(e, ps[rows])
            here[rows] = sim.current_at(e, pos[rows])
            field[rows] = sim.current_at(e, world[rows].reshape(-1, 2)).reshape(
                len(rows), -1, 2)
        h = hist[e_i, r_i]
        h[:, 1:] = h[:, :-1].copy()
        h[:, 0, :2], h[:, 0, 2:] = ps, cur
        hist[e_i, r_i] = h
        held[e_i, r_i] = np.minimum(held[e_i, r_i] + 1, K)
        mask = (np.arange(K)[None, :] < held[e_i, r_i, None]).astype(np.float64)
        x = np.empty((len(idx), K, 4))
        x[..., :2] = np.einsum("nij,nkj->nki", rot, h[..., :2] - pos[:, None, :])
        x[..., 2:] = np.einsum("nij,nkj->nki", rot, h[..., 2:])
        x *= mask[..., None]
        y = np.einsum("nij,ngj->ngi", rot, field)
        speed = np.linalg.norm(y, axis=-1, keepdims=True)
        y *= np.minimum(1.0, MAX_CURRENT / np.maximum(speed, 1e-12))
        xs.append(x.astype(np.float32))
        ms.append(mask.astype(np.float32))
        ys.append(y.astype(np.float32))
        keys = np.column_stack([e_i, r_i, np.full(len(idx), t)]).astype(np.int64)
        ks.append(keys)
        ps_.append(np.column_stack([pos, sim.theta[e_i, r_i], here]))
        acts = policy.act_keyed(sim.obs[live], keys)
        actions = np.zeros((E, sim.R), dtype=np.int64)
        actions[live] = acts
        sim.step(actions)
        t += 1
    return Decisions(np.concatenate(xs), np.concatenate(ms), np.concatenate(ys),
                     np.concatenate(ks), np.concatenate(ps_))


def train_current_model(cfg: CurrentTrainConfig,
                        progress: Callable[[str], None] | None = None
                        ) -> tuple[CurrentPredictor, dict[str, Any]]:
    """Collect the data of cfg.sets, train, and return (predictor, report)."""
    import torch

    say = progress or (lambda _msg: None)
    spec = GridSpec(history=cfg.history, size=cfg.size, spacing=cfg.spacing, pos_scale=5.0,
                    cur_scale=2.0)
    t0 = time.perf_counter()
    xs, ms, ys = [], [], []
    for level, obstacles, count, seed in cfg.sets:
        # as `asvnav sim generate --level L [--obstacles] --count N --seed S`
        rng = np.random.default_rng(seed)
        stage = eval_level_stage(level, obstacles)
        scs = [generate_for_stage(rng, stage, level=level) for _ in range(count)]
        for i in range(0, len(scs), cfg.chunk):
            policy = make_policy(cfg.policy, seed=cfg.seed + i, **dict(cfg.policy_params))
            d = collect(scs[i:i + cfg.chunk], spec, policy)
            xs.append(d.x)
            ms.append(d.mask)
            ys.append(d.target)
            say(f"data: level {level}{' obstacles' if obstacles else ''} episodes "
                f"{i + len(scs[i:i + cfg.chunk])}/{count}: {len(d.x):,} decisions")
    X, M, Y = np.concatenate(xs), np.concatenate(ms), np.concatenate(ys)
    t_data = time.perf_counter() - t0
    N = len(X)
    scale = np.array([spec.pos_scale] * 2 + [spec.cur_scale] * 2, dtype=np.float32)
    inp = torch.from_numpy(np.concatenate([(X / scale).reshape(N, -1), M], 1))
    tgt = torch.from_numpy((Y / spec.cur_scale).reshape(N, -1))
    w = np.exp(-np.linalg.norm(spec.points(), axis=1) / cfg.weight_length)
    wt = torch.from_numpy(np.repeat(w / w.mean(), 2).astype(np.float32))
    gen = torch.Generator().manual_seed(cfg.seed)
    torch.manual_seed(cfg.seed)
    perm = torch.randperm(N, generator=gen)
    n_val = max(1, N // 10)
    val, tr = perm[:n_val], perm[n_val:]
    H = cfg.hidden
    net = torch.nn.Sequential(torch.nn.Linear(inp.shape[1], H), torch.nn.ReLU(),
                              torch.nn.Linear(H, H), torch.nn.ReLU(),
                              torch.nn.Linear(H, tgt.shape[1]))
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    steps = max(1, cfg.epochs * (len(tr) // cfg.batch))
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)

    def val_loss() -> float:
        with torch.no_grad():
            return float((((net(inp[val]) - tgt[val]) ** 2) * wt).mean()) * spec.cur_scale ** 2

    c0 = inp[val][:, 2:4].repeat(1, len(w))
    with torch.no_grad():
        base = float((((c0 - tgt[val]) ** 2) * wt).mean()) * spec.cur_scale ** 2
    say(f"data: {N:,} decisions in {t_data:.0f} s; validation error of a constant current "
        f"{base:.4f} (m/s)^2")
    curve = []
    for ep in range(cfg.epochs):
        order = tr[torch.randperm(len(tr), generator=gen)]
        for i in range(0, len(order) - cfg.batch + 1, cfg.batch):
            b = order[i:i + cfg.batch]
            loss = (((net(inp[b]) - tgt[b]) ** 2) * wt).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
        curve.append(val_loss())
        say(f"epoch {ep + 1}/{cfg.epochs}: validation error {curve[-1]:.4f} (m/s)^2")
    layers = [m for m in net if isinstance(m, torch.nn.Linear)]
    weights = {}
    for i, lin in enumerate(layers):
        weights[f"w{i}"] = lin.weight.detach().numpy().T.astype(np.float32)
        weights[f"b{i}"] = lin.bias.detach().numpy().astype(np.float32)
    report = {"decisions": N, "validation_error": curve[-1], "constant_error": base,
              "curve": curve, "data_s": round(t_data, 1),
              "train_s": round(time.perf_counter() - t0 - t_data, 1)}
    meta = {"trained_by": "asvnav train current", "policy": cfg.policy,
            "policy_params": dict(cfg.policy_params),
            "sets": [list(s) for s in cfg.sets], "seed": cfg.seed, "epochs": cfg.epochs,
            "hidden": cfg.hidden, "weight_length": cfg.weight_length,
            "validation_error": round(curve[-1], 6), "constant_error": round(base, 6)}
    if not all(math.isfinite(v) for v in curve):
        raise RuntimeError("training diverged (non-finite validation error)")
    return CurrentPredictor(spec, weights, meta), report
