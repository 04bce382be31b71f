"""Single-decision latency (B=1, one thread) of the ONNX policies: IQN K=32 fp32 and int8, DQN.

The IQN is the shipped model's training checkpoint (training_runs/<run id of models/iqn.onnx>/
checkpoints/best.pt, or --iqn-checkpoint), exported to fp32 and int8 in a temp dir; without one,
the reference IQN from tests/data/reference_pretrained is imported instead. The DQN is always
the imported reference one (its latency does not depend on the weights). Measured: the full
`policy.act` path, and the raw onnxruntime call (`session.run` with a feed dict, and
`run_with_iobinding` on preallocated buffers), the cases taking turns in 5 rounds.
Ends with one JSON line.

Targets: IQN K=32 p50 <= 150 us; DQN p50 <= 30 us; int8 >= 1.5x faster than fp32.

    python benchmarks/policy_latency.py [--n 5000] [--iqn-checkpoint PATH]
"""

from __future__ import annotations

import argparse
import json
import logging
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import onnxruntime as ort

from asvnav.export.reference import import_reference
from asvnav.policies.learned import DQNPolicy, IQNPolicy, OnnxModel
from asvnav.sim import sample_observations

ROOT = Path(__file__).resolve().parents[1]
REF = ROOT / "tests" / "data" / "reference_pretrained"


def shipped_checkpoint() -> Path | None:
    """best.pt of the run that models/iqn.onnx was exported from, if it is committed."""
    model = ROOT / "models" / "iqn.onnx"
    if not model.is_file():
        return None
    run_id = OnnxModel.load(model).metadata.get("asvnav.run_id", "")
    ckpt = ROOT / "training_runs" / run_id / "checkpoints" / "best.pt"
    return ckpt if run_id and ckpt.is_file() else None


def iqn_exports(tmp: Path, checkpoint: Path | None) -> tuple[str, Path, object]:
    """(description, fp32 model path, int8 export report) of the measured IQN."""
    if checkpoint is None:
        fp32 = import_reference(REF / "IQN", tmp / "iqn.onnx").path
        return "reference IQN (imported)", fp32, import_reference(
            REF / "IQN", tmp / "iqn8.onnx", int8=True)
    from asvnav.export.onnx_export import export_checkpoint

    fp32 = export_checkpoint(checkpoint, tmp / "iqn.onnx").path
    return f"asvnav IQN {checkpoint}", fp32, export_checkpoint(
        checkpoint, tmp / "iqn8.onnx", int8=True)


def percentiles(
    fns: dict[str, Callable[[int], object]], n: int, rounds: int = 5, warmup: int = 500
) -> dict[str, tuple[float, float]]:
    """name -> (p50, p99) in microseconds of fn(i), i = 0..n-1, after `warmup` calls. The
    n calls are made in `rounds` turns, the cases taking turns, so that a busy spell of a
    shared machine hits all cases alike (the ratios between them are what is compared)."""
    for fn in fns.values():
        for i in range(warmup):
            fn(i)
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


def measure(n: int = 5000, checkpoint: Path | None = None) -> dict[str, float]:
    """Measure every case, print a table, and return the summary figures."""
    logging.basicConfig(level=logging.ERROR)
    obs = sample_observations(1000, seed=11)
    rows = [obs[i : i + 1] for i in range(len(obs))]
    m = len(rows)
    results: dict[str, float] = {}
    with tempfile.TemporaryDirectory(prefix="asvnav-bench-") as tmp:
        t = Path(tmp)
        what, fp32_path, report8 = iqn_exports(t, checkpoint)
        print(f"IQN measured: {what}")
        fp32 = OnnxModel.load(fp32_path)
        int8 = OnnxModel.load(report8.path)
        dqn = OnnxModel.load(import_reference(REF / "DQN", t / "dqn.onnx").path)
        print(
            f"int8 greedy-action agreement with fp32: {100 * report8.int8_agreement:.2f}% "
            f"(target >= 99%), fp32 vs itself with redrawn taus: "
            f"{100 * report8.fp32_resample_agreement:.2f}%"
        )
        cases = {
            "iqn": IQNPolicy(fp32, risk="greedy", K=32),
            "adaptive_iqn": IQNPolicy(fp32, risk="adaptive", K=32),
            "iqn_int8": IQNPolicy(int8, risk="greedy", K=32),
            "adaptive_iqn_int8": IQNPolicy(int8, risk="adaptive", K=32),
            "dqn": DQNPolicy(dqn),
        }
        models = {"iqn": fp32, "iqn_int8": int8, "dqn": dqn}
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
        f"int8 speed-up {ratio:.2f}x >= 1.5x [{'ok' if ratio >= 1.5 else 'MISSED'}]"
    )
    keys = ["iqn_p50_us", "iqn_p99_us", "dqn_p50_us", "iqn_int8_p50_us"]
    summary = {k: round(results[k], 1) for k in keys}
    summary.update(
        adaptive_iqn_p50_us=round(results["adaptive_iqn_p50_us"], 1),
        dqn_p99_us=round(results["dqn_p99_us"], 1),
        iqn_int8_speedup=round(ratio, 2),
        iqn_int8_agreement=round(report8.int8_agreement, 4),
    )
    return summary


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=5000, help="timed decisions per measurement")
    ap.add_argument("--iqn-checkpoint", type=Path, default=None,
                    help="asvnav IQN checkpoint to export and measure (default: the shipped "
                         "model's best.pt under training_runs/, else the reference IQN)")
    args = ap.parse_args()
    print(json.dumps(measure(args.n, args.iqn_checkpoint or shipped_checkpoint())))


if __name__ == "__main__":
    main()
