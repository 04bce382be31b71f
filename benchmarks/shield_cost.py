"""What the safety layer adds to a decision, at B = 1 and batched, on realistic observations.

Observations come from level-4 obstacle scenarios of a validation set drawn here (7 vessels,
8 vortices, 8 obstacles), stepped with the shipped adaptive IQN, so that the mix of
"nothing near" and "crowded" decisions is what an episode has. Each case decides every
observation in turn, keyed like a vessel (episode, vessel, step), and the cases take turns
over several rounds (the machine is shared and noisy). Printed per case: p50 and mean per
decision of the base policy, of the shielded policy, and the difference (the layer's cost),
plus the cost on "crowded" decisions alone (some object within the horizon's reach). Ends
with one JSON line.

Target: the layer adds at most 100 us per decision at B = 1.

    python benchmarks/shield_cost.py [--rounds 5] [--steps 60]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from asvnav.policies.base import make_policy
from asvnav.sim.batch import BatchSim
from asvnav.sim.generate import eval_level_stage, generate_for_stage


def observations(n_envs: int, steps: int, seed: int) -> np.ndarray:
    """[steps, n_envs * 7, 39] observations (zeros where a vessel is done) and a mask."""
    rng = np.random.default_rng(seed)
    stage = eval_level_stage(4, obstacles=True)
    sim = BatchSim(n_envs, max_vessels=7, max_cores=8, max_obstacles=8)
    sim.reset([generate_for_stage(rng, stage) for _ in range(n_envs)])
    policy = make_policy("adaptive-iqn", seed=seed)
    out = []
    for _ in range(steps):
        live = sim.active & sim.running[:, None]
        if not live.any():
            break
        out.append(sim.obs[live].copy())
        actions = np.zeros((n_envs, 7), dtype=np.int64)
        actions[live] = policy.act(sim.obs[live])
        sim.step(actions)
    return np.concatenate(out)


def crowded(obs: np.ndarray, reach: float) -> np.ndarray:
    """bool [N]: some observed obstacle or vessel within `reach` of clearance."""
    xs = np.concatenate([obs[:, 4:19].reshape(-1, 5, 3)[..., :2],
                         obs[:, 19:39].reshape(-1, 5, 4)[..., :2]], axis=1)
    d = np.hypot(xs[..., 0], xs[..., 1])
    present = (np.abs(xs[..., 0]) > 1e-3) | (np.abs(xs[..., 1]) > 1e-3)
    return (present & (d < reach)).any(axis=1)


def decide(policy, obs: np.ndarray, keys: np.ndarray) -> np.ndarray:
    """A vessel's call: keyed if the policy takes keys."""
    if hasattr(policy, "act_keyed"):
        return policy.act_keyed(obs, keys)
    return policy.act(obs)


def time_b1(policy, obs: np.ndarray) -> np.ndarray:
    """Seconds per decision [N], one observation at a time, as a vessel decides: its
    single-decision path (`decide_one`, given the observation as an array and as floats,
    which the vessel decodes once) where the policy has one, else a keyed batch of 1."""
    out = np.empty(len(obs))
    keys = np.zeros((1, 3), dtype=np.int64)
    one = hasattr(policy, "decide_one")
    for i, o in enumerate(obs):
        keys[0, 1], keys[0, 2] = i % 7, i
        if one:
            floats = o.tolist()
            key = (0, i % 7, i)
            t = time.perf_counter()
            policy.decide_one(o, floats, key)
        else:
            row = o[None, :]
            t = time.perf_counter()
            decide(policy, row, keys)
        out[i] = time.perf_counter() - t
    return out


def time_batched(policy, obs: np.ndarray, b: int) -> float:
    """Mean seconds per decision over batches of b."""
    t_all = 0.0
    n = 0
    for start in range(0, len(obs) - b + 1, b):
        batch = obs[start:start + b]
        keys = np.column_stack([np.arange(b) // 7, np.arange(b) % 7,
                                np.full(b, start)]).astype(np.int64)
        t = time.perf_counter()
        decide(policy, batch, keys)
        t_all += time.perf_counter() - t
        n += b
    return t_all / max(n, 1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args()
    obs = observations(20, args.steps, args.seed)
    cases = {
        # the layer as chosen before the learned predictor: linear current, 3 s
        "iqn-linear-3s": (make_policy("adaptive-iqn"),
                          make_policy("adaptive-iqn+shield", shield_horizon=3.0,
                                      shield_current="linear")),
        # the default: the learned predictor checked with the linear fit, over 4 s
        "adaptive-iqn": (make_policy("adaptive-iqn"), make_policy("adaptive-iqn+shield")),
        "apf": (make_policy("apf"), make_policy("apf+shield")),
    }
    near = crowded(obs, reach=4.0 * (2.0 + 4.0) + 1.0 + 2.0)
    b1: dict[str, dict[str, list[np.ndarray]]] = {k: {"base": [], "shield": []} for k in cases}
    bat: dict[str, dict[str, list[float]]] = {k: {"base": [], "shield": []} for k in cases}
    for _ in range(args.rounds):  # the cases take turns
        for name, (base, shield) in cases.items():
            b1[name]["base"].append(time_b1(base, obs))
            b1[name]["shield"].append(time_b1(shield, obs))
            bat[name]["base"].append(time_batched(base, obs, 140))
            bat[name]["shield"].append(time_batched(shield, obs, 140))
    report: dict[str, dict[str, float]] = {}
    print(f"{len(obs)} observations ({near.mean():.0%} with an object within the horizon's "
          f"reach), {args.rounds} rounds; us per decision")
    print(f"{'case':>14} {'base p50':>9} {'shield p50':>10} {'added p50':>9} {'added mean':>10} "
          f"{'added p50 crowded':>17} {'B=140 base':>10} {'B=140 shield':>12} {'added':>6}")
    for name in cases:
        base = np.median(np.stack(b1[name]["base"]), axis=0)  # per observation, over rounds
        shield = np.median(np.stack(b1[name]["shield"]), axis=0)
        added = shield - base
        r = {"b1_base_p50_us": float(np.median(base) * 1e6),
             "b1_shield_p50_us": float(np.median(shield) * 1e6),
             "b1_added_p50_us": float(np.median(added) * 1e6),
             "b1_added_mean_us": float(added.mean() * 1e6),
             "b1_added_p50_crowded_us": float(np.median(added[near]) * 1e6),
             "b1_added_p99_us": float(np.percentile(added, 99) * 1e6),
             "b140_base_us": float(np.median(bat[name]["base"]) * 1e6),
             "b140_shield_us": float(np.median(bat[name]["shield"]) * 1e6)}
        r["b140_added_us"] = r["b140_shield_us"] - r["b140_base_us"]
        report[name] = r
        print(f"{name:>14} {r['b1_base_p50_us']:>9.1f} {r['b1_shield_p50_us']:>10.1f} "
              f"{r['b1_added_p50_us']:>9.1f} {r['b1_added_mean_us']:>10.1f} "
              f"{r['b1_added_p50_crowded_us']:>17.1f} {r['b140_base_us']:>10.1f} "
              f"{r['b140_shield_us']:>12.1f} {r['b140_added_us']:>6.1f}")
    worst = max(r["b1_added_p50_crowded_us"] for r in report.values())
    print(f"target: <= 100 us added at B = 1 (p50 of crowded decisions, worst case): "
          f"{worst:.1f} us, {'met' if worst <= 100 else 'NOT met'}")
    print(json.dumps({"n_obs": len(obs), "crowded_share": float(near.mean()), **report}))


if __name__ == "__main__":
    main()
