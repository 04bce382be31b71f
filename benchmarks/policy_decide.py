"""Decisions per second of the policies, at a few batch sizes.

    python benchmarks/policy_decide.py [--policies apf rvo] [--batch-sizes 1 512] [--seconds 1]

Observations come from tests/data/decisions_seed101.json.gz (tiled to the batch size), or
are random but realistic when that file is missing. The last line of output is one JSON
object: {"<policy>_decisions_per_s": {"<B>": value, ...}, ...}. The numpy kernels of the
baselines are element-wise, so they run on a single core.

To add a policy, add an entry to `POLICIES` (a name and a zero-argument factory).
"""

from __future__ import annotations

import argparse
import gzip
import json
import math
import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from asvnav.policies.base import Policy, make_policy
from asvnav.sim.layout import DYNAMIC_SLICE, OBS_DIM, STATIC_SLICE

DATA = Path(__file__).resolve().parent.parent / "tests" / "data" / "decisions_seed101.json.gz"

#: name -> factory of the policy to time.
POLICIES: dict[str, Callable[[], Policy]] = {
    "apf": lambda: make_policy("apf"),
    "rvo": lambda: make_policy("rvo"),
}


def load_observations(n_random: int = 3000, seed: int = 0) -> np.ndarray:
    """Observations [N, 39]: the reference decisions file, else random realistic ones."""
    if DATA.exists():
        with gzip.open(DATA, "rt") as fh:
            return np.array([row["observation"] for row in json.load(fh)], dtype=np.float64)
    return random_observations(n_random, seed)


def random_observations(n: int, seed: int = 0) -> np.ndarray:
    """n random observations [n, 39]: goal 2-50 m, speed 0-3 m/s, 0-5 obstacles/vessels."""
    rng = np.random.default_rng(seed)

    def polar(r: np.ndarray, a: np.ndarray) -> np.ndarray:
        return np.stack([r * np.cos(a), r * np.sin(a)], axis=-1)

    obs = np.zeros((n, OBS_DIM))
    obs[:, 0:2] = polar(rng.uniform(2.0, 50.0, n), rng.uniform(-math.pi, math.pi, n))
    obs[:, 2:4] = polar(rng.uniform(0.0, 3.0, n), rng.uniform(-math.pi, math.pi, n))
    sta = obs[:, STATIC_SLICE].reshape(n, 5, 3)
    ves = obs[:, DYNAMIC_SLICE].reshape(n, 5, 4)
    shown_s = np.arange(5)[None, :] < rng.integers(0, 6, n)[:, None]
    shown_v = np.arange(5)[None, :] < rng.integers(0, 6, n)[:, None]
    sta[..., 0:2] = polar(rng.uniform(2.5, 16.0, (n, 5)), rng.uniform(-math.pi, math.pi, (n, 5)))
    sta[..., 2] = 1.0
    ves[..., 0:2] = polar(rng.uniform(2.0, 15.0, (n, 5)), rng.uniform(-math.pi, math.pi, (n, 5)))
    ves[..., 2:4] = polar(rng.uniform(0.0, 3.0, (n, 5)), rng.uniform(-math.pi, math.pi, (n, 5)))
    sta *= shown_s[..., None]
    ves *= shown_v[..., None]
    obs[:, STATIC_SLICE] = sta.reshape(n, -1)
    obs[:, DYNAMIC_SLICE] = ves.reshape(n, -1)
    return obs


def batches(obs: np.ndarray, batch_size: int, count: int = 16) -> list[np.ndarray]:
    """`count` distinct [batch_size, 39] slices of obs (wrapping around)."""
    out = []
    for k in range(count):
        idx = (np.arange(batch_size) + k * batch_size) % len(obs)
        out.append(np.ascontiguousarray(obs[idx]))
    return out


def decisions_per_second(
    policy: Policy, obs: np.ndarray, batch_size: int, seconds: float, rounds: int = 3
) -> float:
    """Best of `rounds` timings of policy.act on batches of batch_size, each ~seconds long."""
    data = batches(obs, batch_size)
    policy.act(data[0])  # warm-up
    best = 0.0
    for _ in range(rounds):
        done = 0
        calls = 0
        start = time.perf_counter()
        while True:
            policy.act(data[calls % len(data)])
            calls += 1
            done += batch_size
            elapsed = time.perf_counter() - start
            if elapsed >= seconds / rounds:
                break
        best = max(best, done / elapsed)
    return best


def run(
    names: list[str], batch_sizes: list[int], seconds: float, obs: np.ndarray
) -> dict[str, dict[str, float]]:
    """Time every policy at every batch size; prints one line each, returns the results."""
    results: dict[str, dict[str, float]] = {}
    for name in names:
        policy = POLICIES[name]()
        per_b: dict[str, float] = {}
        for b in batch_sizes:
            rate = decisions_per_second(policy, obs, b, seconds)
            per_b[str(b)] = round(rate, 1)
            print(f"{name:>6}  B={b:<5d} {rate:12,.0f} decisions/s  {1e3 * b / rate:8.3f} ms/call")
        results[f"{name}_decisions_per_s"] = per_b
    return results


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policies", nargs="+", default=list(POLICIES), choices=list(POLICIES))
    parser.add_argument("--batch-sizes", nargs="+", type=int, default=[1, 512])
    parser.add_argument("--seconds", type=float, default=1.5, help="per policy and batch size")
    parser.add_argument("--no-learned", action="store_true",
                        help="skip the single-decision latency of the ONNX IQN/DQN policies")
    parser.add_argument("--latency-n", type=int, default=5000,
                        help="timed decisions per ONNX latency measurement (default 5000)")
    args = parser.parse_args(argv)
    obs = load_observations()
    print(f"{len(obs)} observations ({'reference file' if DATA.exists() else 'random'}); "
          f"load average {os.getloadavg()[0]:.2f}")
    results: dict = run(args.policies, args.batch_sizes, args.seconds, obs)
    if not args.no_learned:
        # the learned policies' B = 1 latency: the shipped model files (policy_latency.py)
        from policy_latency import measure

        print("single-decision latency of the shipped ONNX models (one thread):")
        results.update(measure(args.latency_n))
    print(json.dumps(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
