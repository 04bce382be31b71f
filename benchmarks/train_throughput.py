"""Training throughput: environment steps per second, learning included, on stage-6 settings.

Runs the real trainer (`asvnav.training.trainer.train`) on the hardest curriculum stage
alone (7 vessels, 8 vortices, 8 obstacles; schedule "7x8x8") with epsilon held at 0.05,
the exploration of the last stages, so nearly every vessel decision goes through the
network. An environment step is one step of one environment with all its vessels; one
gradient step per 4 of them, as in the paper. The rate is measured over the steps after
`--warmup` (learning runs from step 2000 on), evaluation excluded.

    python benchmarks/train_throughput.py [--steps 20000] [--warmup 6000] [--levers]

--levers also measures the configuration variants (one env, autograd, threads, ...) to
show what each lever gives.

Tried and dropped (commit 526742c): overlapping the gradient steps (worker thread, plus a
thread computing the next TD targets) with acting and simulation. On this 2-vCPU machine
it ran at ~450-550 env steps/s against ~870-930 for the synchronous loop, with twice the
CPU per step: GIL hand-offs between many small torch ops, and the two vCPUs do not give
two cores' worth of AVX-512 throughput.

Ends with ONE JSON line {"iqn_env_steps_per_s": ..., "dqn_env_steps_per_s": ...}.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from dataclasses import replace
from pathlib import Path

from asvnav.training.config import TrainConfig
from asvnav.training.trainer import train


def measure(cfg: TrainConfig, steps: int, warmup: int) -> tuple[float, float]:
    """(env steps per second, process CPU ms per env step) of `train` between `warmup`
    and `warmup + steps`."""
    with tempfile.TemporaryDirectory(prefix="asvnav-bench-") as tmp:
        until = warmup + steps
        cfg = replace(cfg, total_steps=max(cfg.total_steps, until + 1),
                      eval_every=10 * until, log_every=min(1000, steps // 4))
        train(cfg, Path(tmp) / "run", until=until, progress=False)
        rows = [json.loads(line) for line in (Path(tmp) / "run/metrics.jsonl").open()]
        rows = [r for r in rows if "charts/steps_per_s" in r]
        first = min((r for r in rows if r["step"] >= warmup), key=lambda r: r["step"])
        last = max(rows, key=lambda r: r["step"])
        timed = [r for r in rows if r["step"] > first["step"]]
        cpu = sum(r["charts/cpu_ms_per_step"] * (r["step"] - p["step"])
                  for p, r in zip([first, *timed], timed, strict=False)) / (last["step"]
                                                                           - first["step"])
        return (last["step"] - first["step"]) / (last["time"] - first["time"]), cpu


#: Variants of the IQN defaults, from the naive loop to the defaults.
LEVERS: dict[str, dict] = {
    "naive: 1 env, autograd": {"n_envs": 1, "fused_backward": False},
    "1 env, fused backward": {"n_envs": 1},
    "16 envs batched, autograd": {"fused_backward": False},
    "4 envs, fused backward": {"n_envs": 4},
    "64 envs, fused backward": {"n_envs": 64},
    "16 envs, fused backward, 2 torch threads": {"threads": 2},
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_000, help="measured env steps")
    parser.add_argument("--warmup", type=int, default=6_000, help="env steps before measuring")
    parser.add_argument("--levers", action="store_true", help="also measure the variants")
    args = parser.parse_args()
    base = TrainConfig(schedule="7x8x8", eps_start=0.05, eps_end=0.05, total_steps=10**7)
    print(f"cores: {os.cpu_count()}, load average: {os.getloadavg()[0]:.2f}")
    rates = {}
    for algo in ("iqn", "dqn"):
        rates[algo], cpu = measure(replace(base, algo=algo), args.steps, args.warmup)
        print(f"{algo}: {rates[algo]:,.0f} env steps/s, {cpu:.2f} CPU ms per env step "
              f"(defaults: n_envs={base.n_envs}, fused backward, {base.threads} thread)")
    if args.levers:
        for name, over in LEVERS.items():
            r, cpu = measure(replace(base, algo="iqn", **over), args.steps, args.warmup)
            print(f"iqn, {name:48s}: {r:7,.0f} env steps/s, {cpu:.2f} CPU ms/step")
    print(json.dumps({"iqn_env_steps_per_s": rates["iqn"], "dqn_env_steps_per_s": rates["dqn"]}))


if __name__ == "__main__":
    main()
