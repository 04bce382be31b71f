"""Training throughput: environment steps per second, learning included, on stage-6 settings.

Runs the real trainer (`asvnav.training.trainer.train`) on the hardest curriculum stage
alone (7 vessels, 8 vortices, 8 obstacles; schedule "7x8x8") with epsilon held at 0.05,
the exploration of the last stages, so nearly every vessel decision goes through the
network. An environment step is one step of one environment with all its vessels; one
gradient step per 4 of them, as in the paper. Two rates:

- inner loop: over the steps after `--warmup` (learning runs from step 2000 on), without
  evaluation and checkpointing (the trainer's own charts/steps_per_s);
- end to end, as a real run sees it: the measured window ends with one evaluation and its
  checkpoints (latest and best), timed in the same run; the rate a run pays at the real
  cadence (one evaluation per TrainConfig.eval_every = 60,000 steps) is
  60,000 / (60,000 / inner + evaluation s + checkpoint s). The rates the committed runs
  under training_runs/ recorded (median inner-loop rate, and steps over wall time of
  their contiguous stretches) are printed beside, for comparison.

    python benchmarks/train_throughput.py [--steps 20000] [--warmup 6000] [--levers]

--levers also measures the configuration variants (one env, autograd, threads, ...) to
show what each lever gives.

Tried and dropped (commit 526742c): overlapping the gradient steps (worker thread, plus a
thread computing the next TD targets) with acting and simulation. On this 2-vCPU machine
it ran slower than the synchronous loop (about 450-550 env steps/s against its inner-loop
rate, measured then on a quieter machine), with twice the CPU per step: GIL hand-offs
between many small torch ops, and the two vCPUs do not give two cores' worth of AVX-512
throughput. The committed IQN runs (4.2-6M steps each) recorded 615-690 inner-loop (median
per run) and 505-675 end-to-end env steps/s, on a shared machine; the DQN run about 1,470
and 1,100. Evaluation and checkpointing cost about 1 % at the real cadence (about 1 s
per 60,000 steps): the gap between the two rates of a real run is the machine's varying
load over hours (a median of rates against steps over wall time), not evaluation.

Ends with ONE JSON line {"iqn_env_steps_per_s": ..., "iqn_end_to_end_env_steps_per_s": ...,
"dqn_env_steps_per_s": ..., ...}.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from asvnav.training.config import TrainConfig
from asvnav.training.trainer import train


def measure(cfg: TrainConfig, steps: int, warmup: int) -> dict[str, float]:
    """Figures of `train` between `warmup` and `warmup + steps`: "inner" (env steps/s
    without evaluation), "cpu_ms" (process CPU ms per env step), "window" (env steps/s of
    the window with its closing evaluation and checkpoints), "eval_s", "checkpoint_s"."""
    with tempfile.TemporaryDirectory(prefix="asvnav-bench-") as tmp:
        until = warmup + steps
        cfg = replace(cfg, total_steps=max(cfg.total_steps, until + 1),
                      eval_every=until, log_every=min(1000, steps // 4))
        train(cfg, Path(tmp) / "run", until=until, progress=False)
        t_end = time.time()
        rows = [json.loads(line) for line in (Path(tmp) / "run/metrics.jsonl").open()]
        evals = [r for r in rows if "eval/seconds" in r]
        rows = [r for r in rows if "charts/steps_per_s" in r]
        first = min((r for r in rows if r["step"] >= warmup), key=lambda r: r["step"])
        last = max(rows, key=lambda r: r["step"])
        timed = [r for r in rows if r["step"] > first["step"]]
        cpu = sum(r["charts/cpu_ms_per_step"] * (r["step"] - p["step"])
                  for p, r in zip([first, *timed], timed, strict=False)) / (last["step"]
                                                                           - first["step"])
        (ev,) = evals  # the one evaluation, at `until`
        return {"inner": (last["step"] - first["step"]) / (last["time"] - first["time"]),
                "cpu_ms": cpu,
                "window": (until - first["step"]) / (t_end - first["time"]),
                "eval_s": float(ev["eval/seconds"]),
                "checkpoint_s": t_end - ev["time"]}


def end_to_end(inner: float, eval_s: float, checkpoint_s: float, every: int) -> float:
    """env steps/s of a run that evaluates and checkpoints once per `every` steps."""
    return every / (every / inner + eval_s + checkpoint_s)


def recorded_rates(runs_dir: Path) -> dict[str, tuple[float, float]]:
    """run name -> (median charts/steps_per_s, steps / wall time over the stretches whose
    consecutive metric lines are < 15 min apart) of the committed training runs."""
    out = {}
    for metrics in sorted(runs_dir.glob("paper__*/metrics.jsonl")):
        rows = []
        for line in metrics.open():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:  # a line cut by a stopped run
                continue
        rows = [r for r in rows if "time" in r and "step" in r]
        inner = [r["charts/steps_per_s"] for r in rows if "charts/steps_per_s" in r]
        steps = secs = 0.0
        for a, b in zip(rows, rows[1:], strict=False):
            if b["step"] > a["step"] and 0 < b["time"] - a["time"] < 900:
                steps += b["step"] - a["step"]
                secs += b["time"] - a["time"]
        if inner and secs:
            out[metrics.parent.name] = (statistics.median(inner), steps / secs)
    return out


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
    every = TrainConfig().eval_every
    print(f"cores: {os.cpu_count()}, load average: {os.getloadavg()[0]:.2f} (a shared "
          "machine: the rates vary from run to run)")
    figures: dict[str, float] = {}
    for algo in ("iqn", "dqn"):
        m = measure(replace(base, algo=algo), args.steps, args.warmup)
        e2e = end_to_end(m["inner"], m["eval_s"], m["checkpoint_s"], every)
        figures[f"{algo}_env_steps_per_s"] = m["inner"]
        figures[f"{algo}_end_to_end_env_steps_per_s"] = e2e
        figures[f"{algo}_window_env_steps_per_s"] = m["window"]
        print(f"{algo}: inner loop {m['inner']:,.0f} env steps/s, {m['cpu_ms']:.2f} CPU ms per "
              f"env step (defaults: n_envs={base.n_envs}, fused backward, {base.threads} "
              f"thread); evaluation {m['eval_s']:.1f} s + checkpoints {m['checkpoint_s']:.1f} s"
              f" -> end to end {e2e:,.0f} env steps/s at one evaluation per {every:,} steps "
              f"(this {args.steps:,}-step window with its evaluation: {m['window']:,.0f})")
    rec = recorded_rates(Path(__file__).resolve().parents[1] / "training_runs")
    for name, (inner, e2e) in rec.items():
        print(f"recorded by {name}: inner loop {inner:,.0f} (median), end to end {e2e:,.0f} "
              "env steps/s")
    if args.levers:
        for name, over in LEVERS.items():
            r = measure(replace(base, algo="iqn", **over), args.steps, args.warmup)
            print(f"iqn, {name:48s}: {r['inner']:7,.0f} env steps/s, {r['cpu_ms']:.2f} CPU "
                  "ms/step")
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
