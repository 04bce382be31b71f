"""How well each current model predicts the current along a vessel's real path.

Runs a scenario file with the shielded adaptive IQN and, at each decision of each vessel,
compares the current each model predicts for where the vessel really is 1, 2 and 3 s
later with the simulator's true current there (root mean square error, m/s): the measured
current held, the layer's linear fit (newest 4 samples) and the learned predictor (newest
8 samples). The figures back docs/safety.md ("What limits it").

    python tools/current_path_error.py out/val/obst_l4.json [--model models/current-grid.npz]
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from asvnav.policies.base import make_policy
from asvnav.policies.current_model import load_current_model
from asvnav.policies.shield import FIT_HISTORY, MAX_CURRENT, MAX_GRADIENT, RIDGE
from asvnav.sim.batch import BatchSim
from asvnav.sim.files import load_scenarios

AHEAD = (2, 4, 6)  # decisions ahead: 1, 2 and 3 s


def record(scs: list, seed: int, history: int) -> tuple[np.ndarray, ...]:
    """Per decision: samples x [N, history, 4] (ego frame, newest first), mask [N, history],
    future positions and true currents [N, 3, 4] in the ego frame of the decision (NaN where
    the vessel's run ended)."""
    E = len(scs)
    sim = BatchSim(E, max_vessels=7, max_cores=8, max_obstacles=8, time_limit=1000)
    sim.reset(scs)
    pol = make_policy("adaptive-iqn+shield", seed=seed)
    pol.reset()
    dt = scs[0].vessel_params(0).dt
    hist: dict[tuple[int, int], list] = {}
    X, M, rows = [], [], []
    t = 0
    while sim.running.any():
        live = sim.active & sim.running[:, None]
        idx = np.argwhere(live)
        for e, r in idx:
            ps = sim.pos[e, r] - sim.vel[e, r] * dt
            h = hist.setdefault((e, r), [])
            h.insert(0, (ps, sim.current_at(e, ps[None])[0]))
            del h[history:]
            th = sim.theta[e, r]
            rot = np.array([[math.cos(th), math.sin(th)], [-math.sin(th), math.cos(th)]])
            x = np.zeros((history, 4))
            m = np.zeros(history)
            for k, (p, c) in enumerate(h):
                x[k, :2], x[k, 2:], m[k] = rot @ (p - sim.pos[e, r]), rot @ c, 1.0
            X.append(x)
            M.append(m)
            here = sim.current_at(e, sim.pos[e, r][None])[0]
            rows.append((e, r, t, *sim.pos[e, r], th, *here))
        keys = np.column_stack([idx, np.full(len(idx), t)]).astype(np.int64)
        acts = np.zeros(sim.active.shape, dtype=np.int64)
        acts[live] = pol.act_keyed(sim.obs[live], keys)
        sim.step(acts)
        t += 1
    rec = np.array(rows)
    at = {(int(a[0]), int(a[1]), int(a[2])): a for a in rec}
    F = np.full((len(rec), len(AHEAD), 4), np.nan)
    for i, a in enumerate(rec):
        rot = np.array([[math.cos(a[5]), math.sin(a[5])], [-math.sin(a[5]), math.cos(a[5])]])
        for j, k in enumerate(AHEAD):
            b = at.get((int(a[0]), int(a[1]), int(a[2]) + k))
            if b is not None:
                F[i, j, :2], F[i, j, 2:] = rot @ (b[3:5] - a[3:5]), rot @ b[6:8]
    return np.array(X), np.array(M), F


def clip(c: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(c, axis=-1, keepdims=True)
    return c * np.minimum(1.0, MAX_CURRENT / np.maximum(n, 1e-12))


def linear(X: np.ndarray, M: np.ndarray, F: np.ndarray) -> np.ndarray:
    """The layer's fit: c0 + J (p - p0), J = [[a, b], [b, -a]] -> [N, 3, 2]."""
    q0, c0 = X[:, 0, :2], X[:, 0, 2:]
    dq = X[:, 1:FIT_HISTORY, :2] - q0[:, None]
    dc = X[:, 1:FIT_HISTORY, 2:] - c0[:, None]
    m = M[:, 1:FIT_HISTORY]
    na = ((dq[..., 0] * dc[..., 0] - dq[..., 1] * dc[..., 1]) * m).sum(1)
    nb = ((dq[..., 1] * dc[..., 0] + dq[..., 0] * dc[..., 1]) * m).sum(1)
    den = RIDGE + ((dq ** 2).sum(-1) * m).sum(1)
    a = np.clip(na / den, -MAX_GRADIENT, MAX_GRADIENT)[:, None]
    b = np.clip(nb / den, -MAX_GRADIENT, MAX_GRADIENT)[:, None]
    p = F[..., :2] - q0[:, None]
    return clip(c0[:, None] + np.stack([a * p[..., 0] + b * p[..., 1],
                                        b * p[..., 0] - a * p[..., 1]], -1))


def learned(X: np.ndarray, M: np.ndarray, F: np.ndarray, path: str | None) -> np.ndarray:
    """The predictor's grid, read bilinearly at the future positions -> [N, 3, 2]."""
    pred = load_current_model(path)
    s = pred.spec
    g = pred.predict(X[:, :s.history], M[:, :s.history])
    out = np.empty(F[..., :2].shape)
    r = np.arange(len(X))
    for j in range(F.shape[1]):
        fx = np.clip((F[:, j, 0] - s.g0) / s.spacing, 0, s.size - 1.000001)
        fy = np.clip((F[:, j, 1] - s.g0) / s.spacing, 0, s.size - 1.000001)
        i0, j0 = fx.astype(int), fy.astype(int)
        tx, ty = (fx - i0)[:, None], (fy - j0)[:, None]
        out[:, j] = ((1 - tx) * (1 - ty) * g[r, i0, j0] + tx * (1 - ty) * g[r, i0 + 1, j0]
                     + (1 - tx) * ty * g[r, i0, j0 + 1] + tx * ty * g[r, i0 + 1, j0 + 1])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("scenarios")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--model", default=None, help="predictor file (default: the shipped one)")
    args = ap.parse_args()
    X, M, F = record(load_scenarios(args.scenarios), args.seed, 8)
    ok = ~np.isnan(F[..., 0]).any(1)
    X, M, F = X[ok], M[ok], F[ok]
    true = clip(F[..., 2:])
    strong = np.linalg.norm(F[:, -1, 2:], axis=-1) > 2.0
    models = {"the measured current, held": np.repeat(X[:, None, 0, 2:], len(AHEAD), 1),
              "linear": linear(X, M, F), "learned": learned(X, M, F, args.model)}
    print(f"{len(X):,} decisions; strong current (> 2 m/s 3 s ahead): {strong.mean():.1%}")
    for name, pred in models.items():
        e2 = ((pred - true) ** 2).sum(-1)
        allr = " / ".join(f"{math.sqrt(e2[:, j].mean()):.2f}" for j in range(len(AHEAD)))
        sr = " / ".join(f"{math.sqrt(e2[strong, j].mean()):.2f}" for j in range(len(AHEAD)))
        print(f"{name:28s} RMS error 1/2/3 s: {allr}   strong current: {sr}")


if __name__ == "__main__":
    main()
