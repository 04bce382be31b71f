"""Single-decision latency (B=1, one thread) of the shipped ONNX models: IQN K=32 fp32, int8, DQN.

The files measured are the ones a vessel runs: models/iqn.onnx, models/iqn-int8.onnx and
models/dqn.onnx (or those of --models DIR), loaded as they are, with no re-export and no
torch. Measured: the full `policy.act` path, and the raw onnxruntime call (`session.run` with
a feed dict, and `run_with_iobinding` on preallocated buffers), the cases taking turns every
20 calls (about 2 ms), so that a busy spell of a shared machine hits all cases alike. The
int8 greedy-action agreement with fp32 is measured on the export's own check set
(asvnav.policies.model_checks: 10,000 deployed decisions, CHECK_SEED), where the >= 99%
target is stated. Ends with one JSON line.

Targets: IQN K=32 p50 <= 150 us; DQN p50 <= 30 us; int8 >= 1.5x faster than fp32.

    python benchmarks/policy_latency.py [--n 5000] [--models DIR]
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import onnxruntime as ort

from asvnav.policies.learned import DEFAULT_MODELS, DQNPolicy, IQNPolicy, OnnxModel
from asvnav.policies.model_checks import (
    CHECK_SEED,
    deployed_inputs,
    greedy_agreement,
    single_decision_q,
)
from asvnav.sim import sample_observations

MIN_INT8_AGREEMENT = 0.99  # asvnav.export.onnx_export.MIN_INT8_AGREEMENT (no torch here)


def shipped_models(models_dir: Path | None) -> dict[str, Path]:
    """{"iqn", "iqn_int8", "dqn"} -> the model files to measure."""
    if models_dir is None:
        iqn = DEFAULT_MODELS["iqn"]
        return {"iqn": iqn, "iqn_int8": iqn.with_name("iqn-int8.onnx"),
                "dqn": DEFAULT_MODELS["dqn"]}
    return {"iqn": models_dir / "iqn.onnx", "iqn_int8": models_dir / "iqn-int8.onnx",
            "dqn": models_dir / "dqn.onnx"}


def percentiles(
    fns: dict[str, Callable[[int], object]], n: int, turn: int = 20, warmup: int = 500
) -> dict[str, tuple[float, float]]:
    """name -> (p50, p99) in microseconds of fn(i), i = 0..n-1, after `warmup` calls. The
    cases take turns every `turn` calls, so that a busy spell of a shared machine hits all
    cases alike (the ratios between them are what is compared). With turns of 1000 calls
    (5 rounds, as before), the int8 speed-up of one loaded hour read 1.33x to 2.14x. The
    first call after a switch is colder: with turns of 20 it is 5% of the samples, so the
    p99 holds the cost of switching too."""
    for fn in fns.values():
        for i in range(warmup):
            fn(i)
    rounds = -(-n // max(1, turn))
    per_round = -(-n // rounds)
    times = {name: np.empty(per_round * rounds) for name in fns}
    clock = time.perf_counter_ns
    for r in range(rounds):
        for name, fn in fns.items():
            out = times[name]
            for i in range(r * per_round, (r + 1) * per_round):
                t0 = clock()
                fn(i)
                out[i] = clock() - t0
    return {
        name: tuple(float(v) for v in np.percentile(t, [50, 99]) / 1e3)  # type: ignore[misc]
        for name, t in times.items()
    }


def raw_calls(model: OnnxModel, obs: np.ndarray, k: int) -> dict[str, Callable[[int], object]]:
    """session.run with a feed dict, and run_with_iobinding on bound buffers (B=1)."""
    feed = {"obs": obs[:1].astype(np.float32)}
    if model.algo == "iqn":
        feed["taus"] = np.random.default_rng(0).random((1, k), dtype=np.float32)
        feed["cvar"] = np.ones(1, np.float32)
    names = [o.name for o in model.session.get_outputs()]
    binding = model.session.io_binding()
    values = {name: ort.OrtValue.ortvalue_from_numpy(a) for name, a in feed.items()}
    for name, value in values.items():
        binding.bind_ortvalue_input(name, value)
    outs = {"q": np.zeros((1, 9), np.float32), "quantiles": np.zeros((1, k, 9), np.float32)}
    out_values = {name: ort.OrtValue.ortvalue_from_numpy(outs[name]) for name in names}
    for name, value in out_values.items():
        binding.bind_ortvalue_output(name, value)
    run, run_bound = model.session.run, model.session.run_with_iobinding
    return {
        "session.run": lambda i: run(names, feed),
        "run_with_iobinding": lambda i: (run_bound(binding), values, out_values),
    }


def measure(n: int = 5000, models_dir: Path | None = None) -> dict[str, float]:
    """Measure every case, print a table, and return the summary figures."""
    logging.basicConfig(level=logging.ERROR)
    paths = shipped_models(models_dir)
    for name, path in paths.items():
        if not path.is_file():
            raise SystemExit(f"policy_latency: no {name} model at {path}")
    obs = sample_observations(1000, seed=11)
    rows = [obs[i : i + 1] for i in range(len(obs))]
    m = len(rows)
    results: dict[str, float] = {}
    fp32, int8, dqn = (OnnxModel.load(paths[k]) for k in ("iqn", "iqn_int8", "dqn"))
    for name, model in (("iqn", fp32), ("iqn_int8", int8), ("dqn", dqn)):
        print(f"{name}: {paths[name]} (model {model.model_id}, {model.precision}, run "
              f"{model.metadata.get('asvnav.run_id', '?')}, step "
              f"{model.metadata.get('asvnav.step', '?')})")
    check = deployed_inputs(10_000, fp32.default_k, CHECK_SEED)
    agreement, regret = greedy_agreement(single_decision_q(fp32, check),
                                         single_decision_q(int8, check))
    print(f"int8 greedy-action agreement with fp32 on the export's check set: "
          f"{100 * agreement:.2f}% of 10,000 (target >= 99%), mean Q regret {regret:.2g}")
    cases = {
        "iqn": IQNPolicy(fp32, risk="greedy", K=32),
        "adaptive_iqn": IQNPolicy(fp32, risk="adaptive", K=32),
        "iqn_int8": IQNPolicy(int8, risk="greedy", K=32),
        "adaptive_iqn_int8": IQNPolicy(int8, risk="adaptive", K=32),
        "dqn": DQNPolicy(dqn),
    }
    models = {"iqn": fp32, "iqn_int8": int8, "dqn": dqn}
    print(f"load average {os.getloadavg()[0]:.2f} (a shared machine: p99 is mostly its noise)")
    print(f"{'case':<34}{'p50 us':>10}{'p99 us':>10}")
    acts = {
        name: (lambda i, act=policy.act: act(rows[i % m])) for name, policy in cases.items()
    }
    for name, (p50, p99) in percentiles(acts, n).items():
        results[f"{name}_p50_us"], results[f"{name}_p99_us"] = p50, p99
        print(f"{name + ' policy.act':<34}{p50:>10.1f}{p99:>10.1f}")
    raw = {
        f"{name} {how}": fn
        for name, model in models.items()
        for how, fn in raw_calls(model, obs, 32).items()
    }
    for label, (p50, p99) in percentiles(raw, n).items():
        name, how = label.split(" ")
        results[f"{name}_raw_{how.replace('.', '_')}_p50_us"] = p50
        print(f"{label:<34}{p50:>10.1f}{p99:>10.1f}")
    ratio = results["iqn_p50_us"] / results["iqn_int8_p50_us"]
    print(
        f"targets: iqn p50 {results['iqn_p50_us']:.1f} <= 150 us "
        f"[{'ok' if results['iqn_p50_us'] <= 150 else 'MISSED'}]; dqn p50 "
        f"{results['dqn_p50_us']:.1f} <= 30 us "
        f"[{'ok' if results['dqn_p50_us'] <= 30 else 'MISSED'}]; "
        f"int8 speed-up {ratio:.2f}x >= 1.5x [{'ok' if ratio >= 1.5 else 'MISSED'}]; "
        f"int8 agreement {100 * agreement:.2f}% >= 99% "
        f"[{'ok' if agreement >= MIN_INT8_AGREEMENT else 'MISSED'}]"
    )
    keys = ["iqn_p50_us", "iqn_p99_us", "dqn_p50_us", "iqn_int8_p50_us"]
    summary = {k: round(results[k], 1) for k in keys}
    summary.update(
        adaptive_iqn_p50_us=round(results["adaptive_iqn_p50_us"], 1),
        dqn_p99_us=round(results["dqn_p99_us"], 1),
        iqn_int8_speedup=round(ratio, 2),
        iqn_int8_agreement=round(agreement, 4),
    )
    return summary


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=5000, help="timed decisions per measurement")
    ap.add_argument("--models", type=Path, default=None,
                    help="directory with iqn.onnx, iqn-int8.onnx and dqn.onnx (default: the "
                         "shipped models)")
    args = ap.parse_args()
    print(json.dumps(measure(args.n, args.models)))


if __name__ == "__main__":
    main()
