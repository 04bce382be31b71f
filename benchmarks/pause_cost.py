"""What a pause before a decision costs: the B = 1 model run after a sleep or a busy wait.

    python benchmarks/pause_cost.py [-n 1000] [--pauses-ms 0.2 1 5]

A vessel sleeps between two decisions, waiting for the next observation. On the shared
VMs this project is measured on, the next piece of work after such a pause runs several
times slower than the same work back to back (docs/runtime.md, "Why the model is slower
in a vessel than in a loop"). This prints, p50 in µs over `n` calls each, the shipped
DQN and IQN models (`run_with_iobinding` on bound buffers) and a numpy MLP of the DQN's
shape (no onnxruntime), back to back and after each pause, sleeping and busy-waiting,
and, as a control, right after writing 4 MB of our own (which evicts the data caches but
does not pause). The last line is one JSON object of the same figures.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from policy_latency import raw_calls, sample_observations, shipped_models  # noqa: E402

from asvnav.policies.learned import OnnxModel  # noqa: E402


def _spin(seconds: float) -> None:
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass


def p50_after(fn: Callable[[], object], before: Callable[[], object], n: int) -> float:
    """p50 µs of `fn()`, each call right after `before()`."""
    out = []
    for _ in range(n):
        before()
        t0 = time.perf_counter_ns()
        fn()
        out.append(time.perf_counter_ns() - t0)
    return float(np.percentile(out, 50)) / 1e3


def numpy_mlp(seed: int = 0) -> Callable[[], object]:
    """A float32 MLP of the DQN's layer sizes, 39 -> 312 -> 156 -> 156 -> 9, at B = 1."""
    rng = np.random.default_rng(seed)
    shapes = [(39, 312), (312, 156), (156, 156), (156, 9)]
    weights = [rng.standard_normal(s).astype(np.float32) / np.sqrt(s[0]) for s in shapes]
    x = rng.standard_normal((1, 39)).astype(np.float32)

    def run() -> object:
        h = x
        for w in weights:
            h = np.maximum(h @ w, 0.0)
        return h

    return run


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("-n", type=int, default=1000, help="calls per figure")
    parser.add_argument("--pauses-ms", type=float, nargs="+", default=[0.2, 1.0, 5.0])
    args = parser.parse_args(argv)
    import os

    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    obs = sample_observations(100, seed=11)
    subjects: dict[str, Callable[[], object]] = {}
    for name, path in shipped_models(None).items():
        if name in ("dqn", "iqn"):
            call = raw_calls(OnnxModel.load(path), obs, 32)["run_with_iobinding"]
            subjects[f"{name}_model"] = lambda call=call: call(0)
    subjects["numpy_mlp"] = numpy_mlp()
    junk = np.zeros((4 << 20) // 8)  # 4 MB of float64

    def evict() -> None:
        junk[:] += 1.0

    result: dict[str, dict[str, float]] = {}
    header = ["back to back", "after 4 MB written"] + [
        f"{kind} {p:g} ms" for kind in ("sleep", "busy") for p in args.pauses_ms]
    print("p50 us".ljust(14) + "".join(h.rjust(20) for h in header))
    for label, fn in subjects.items():
        for _ in range(200):  # warm up
            fn()
        row = {"back to back": p50_after(fn, lambda: None, args.n),
               "after 4 MB written": p50_after(fn, evict, args.n)}
        for p in args.pauses_ms:
            row[f"sleep {p:g} ms"] = p50_after(fn, lambda p=p: time.sleep(p / 1e3), args.n)
        for p in args.pauses_ms:
            row[f"busy {p:g} ms"] = p50_after(fn, lambda p=p: _spin(p / 1e3), args.n)
        result[label] = {k: round(v, 2) for k, v in row.items()}
        print(label.ljust(14) + "".join(f"{row[h]:20.1f}" for h in header))
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
