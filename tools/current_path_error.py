"""How well each current model predicts the current along a vessel's real path.

Runs a scenario file with the shielded adaptive IQN (asvnav.training.current_model's
`collect`, so torch must be installed) and, at each decision of each vessel,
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
from asvnav.policies.current_model import GridSpec, load_current_model
from asvnav.policies.shield import FIT_HISTORY, MAX_CURRENT, MAX_GRADIENT, RIDGE
from asvnav.sim.files import load_scenarios
from asvnav.training.current_model import collect

AHEAD = (2, 4, 6)  # decisions ahead: 1, 2 and 3 s


def record(scs: list, seed: int, history: int) -> tuple[np.ndarray, ...]:
    """Per decision: samples x [N, history, 4] (ego frame, newest first), mask [N, history],
    future positions and true currents [N, 3, 4] in the ego frame of the decision (NaN where
    the vessel's run ended)."""
    d = collect(scs, GridSpec(history, 2, 1.0, 5.0, 2.0),
                make_policy("adaptive-iqn+shield", seed=seed))
    row = {tuple(k): i for i, k in enumerate(d.keys.tolist())}
    F = np.full((len(d.keys), len(AHEAD), 4), np.nan)
    for i, (e, r, t) in enumerate(d.keys.tolist()):
        x, y, th = d.pose[i, :3]
        rot = np.array([[math.cos(th), math.sin(th)], [-math.sin(th), math.cos(th)]])
        for j, k in enumerate(AHEAD):
            b = row.get((e, r, t + k))
            if b is not None:
                F[i, j, :2] = rot @ (d.pose[b, :2] - (x, y))
                F[i, j, 2:] = rot @ d.pose[b, 3:5]
    return d.x.astype(np.float64), d.mask.astype(np.float64), F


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
