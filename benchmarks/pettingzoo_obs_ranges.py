"""Observed observation ranges of the PettingZoo env next to its derived bounds.

    python benchmarks/pettingzoo_obs_ranges.py [--episodes 20] [--max-cycles 1000]

Runs episodes of the default env (3 vessels, 4 vortices) with uniformly random actions and
prints, per slot group, the smallest and largest value seen and the env's bound.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
from tqdm import tqdm

from asvnav.pettingzoo_env import parallel_env

GROUPS = {
    "goal x, y": [0, 1],
    "velocity": [2, 3],
    "obstacle x, y": [4 + 3 * k + j for k in range(5) for j in (0, 1)],
    "obstacle radius": [6 + 3 * k for k in range(5)],
    "vessel x, y": [19 + 4 * k + j for k in range(5) for j in (0, 1)],
    "vessel vx, vy": [21 + 4 * k + j for k in range(5) for j in (0, 1)],
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--max-cycles", type=int, default=1000)
    ap.add_argument("--stage", default="0,3,4,0,30", help="steps,vessels,vortices,obstacles,"
                    "min start-goal of the drawn scenarios")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args()
    from asvnav.sim.generate import Stage

    s = [float(x) for x in args.stage.split(",")]
    env = parallel_env(max_cycles=args.max_cycles,
                       stage=Stage(int(s[0]), int(s[1]), int(s[2]), int(s[3]), s[4]))
    lo = np.full(39, np.inf)
    hi = np.full(39, -np.inf)
    rng = np.random.default_rng(0)
    for ep in tqdm(range(args.episodes), disable=args.no_progress, desc="episodes"):
        obs, _ = env.reset(seed=ep)
        while True:
            for o in obs.values():
                np.minimum(lo, o, out=lo)
                np.maximum(hi, o, out=hi)
            if not env.agents:
                break
            obs, *_ = env.step({a: int(rng.integers(9)) for a in env.agents})
    bound = env.observation_space("vessel_0").high
    print(f"{'slots':16} {'seen min':>10} {'seen max':>10} {'bound':>10} {'max/bound':>10}")
    figures = {}
    for name, idx in GROUPS.items():
        seen = max(-lo[idx].min(), hi[idx].max())
        ratio = seen / bound[idx].max()
        print(f"{name:16} {lo[idx].min():10.2f} {hi[idx].max():10.2f} {bound[idx].max():10.2f} "
              f"{ratio:10.4f}")
        figures[name] = {"seen_min": float(lo[idx].min()), "seen_max": float(hi[idx].max()),
                         "bound": float(bound[idx].max()), "ratio": float(ratio)}
    print(json.dumps({"benchmark": "pettingzoo_obs_ranges", "episodes": args.episodes,
                      "max_cycles": args.max_cycles, "slots": figures}))


if __name__ == "__main__":
    main()
