"""Checks of ONNX policy models that need no torch: the simulator observations they are
checked on, single-decision Q values and greedy-action agreement, and single-decision
latency. Used by `asvnav export` and by `asvnav model compare` (which a vessel host can
run: for instance to measure an int8 model's agreement on its own CPU)."""

from __future__ import annotations

import time

import numpy as np
import onnxruntime as ort

from asvnav.policies.learned import GRAPH_INPUTS, GRAPH_OUTPUTS, OnnxModel
from asvnav.sim.layout import OBS_DIM

#: Seed (added to the export's seed, 0 by default) of the export's int8 agreement check set;
#: `asvnav model compare` uses it too by default, so that it reproduces that figure.
CHECK_SEED = 7


def verification_observations(n: int, seed: int = 0) -> np.ndarray:
    """n realistic observations float64 [n, 39] (simulator rollouts) to verify exports on."""
    from asvnav.sim import sample_observations

    return np.asarray(sample_observations(n, seed), dtype=np.float64).reshape(n, OBS_DIM)


def verification_inputs(n: int, k: int, seed: int) -> dict[str, np.ndarray]:
    """float32 graph inputs: observations, U(0,1) taus [n, k], cvar U(0.05, 1] [n]."""
    rng = np.random.default_rng([seed, 1])
    return {
        "obs": verification_observations(n, seed).astype(np.float32),
        "taus": rng.random((n, k), dtype=np.float32),
        "cvar": (1.0 - 0.95 * rng.random(n)).astype(np.float32),
    }


def model_feeds(model: OnnxModel, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The entries of `inputs` that `model`'s graph takes."""
    return {name: inputs[name] for name in GRAPH_INPUTS[model.algo]}


def single_decision_q(model: OnnxModel, inputs: dict[str, np.ndarray]) -> np.ndarray:
    """q [n, 9] computed one decision (B=1) at a time."""
    feeds = model_feeds(model, inputs)
    n = len(inputs["obs"])
    out = np.empty((n, 9), np.float32)
    run = model.session.run
    for i in range(n):
        out[i] = run(["q"], {k: v[i : i + 1] for k, v in feeds.items()})[0][0]
    return out


def single_decision_p50_us(
    models: list[OnnxModel], rounds: int = 7, n: int = 500, warmup: int = 200
) -> list[float]:
    """p50 of one B=1 session run (IO binding, preallocated buffers) per model, in
    microseconds: the median over `rounds` rounds of n timed runs, the models taking turns
    within each round, so that a busy spell of a shared machine hits them alike."""
    rng = np.random.default_rng(0)
    runs = []
    for model in models:
        arrays = {"obs": rng.normal(size=(1, OBS_DIM)).astype(np.float32)}
        if model.algo == "iqn":
            arrays["taus"] = rng.random((1, model.default_k), dtype=np.float32)
            arrays["cvar"] = np.ones(1, np.float32)
        binding = model.session.io_binding()
        keep = [ort.OrtValue.ortvalue_from_numpy(a) for a in arrays.values()]
        for name, value in zip(arrays, keep, strict=True):
            binding.bind_ortvalue_input(name, value)
        for name in GRAPH_OUTPUTS[model.algo]:
            binding.bind_output(name)
        run = model.session.run_with_iobinding
        for _ in range(warmup):
            run(binding)
        runs.append((run, binding, keep))
    p50 = np.empty((rounds, len(models)))
    times = np.empty(n)
    for r in range(rounds):
        for j, (run, binding, _keep) in enumerate(runs):
            for i in range(n):
                t0 = time.perf_counter_ns()
                run(binding)
                times[i] = time.perf_counter_ns() - t0
            p50[r, j] = np.percentile(times, 50)
    return [float(v) for v in np.median(p50, axis=0) / 1e3]


def deployed_inputs(n: int, k: int, seed: int) -> dict[str, np.ndarray]:
    """`verification_inputs` with cvar from the deployed risk rule (adaptive phi, eq. 17)
    instead of a uniform draw: what a vessel running adaptive-iqn feeds its model."""
    from asvnav.policies.learned import adaptive_cvar

    inputs = verification_inputs(n, k, seed)
    inputs["cvar"] = adaptive_cvar(inputs["obs"].astype(np.float64)).astype(np.float32)
    return inputs


def greedy_agreement(q_ref: np.ndarray, q_other: np.ndarray) -> tuple[float, float]:
    """(share of rows where argmax q_other == argmax q_ref, mean over rows of
    max q_ref - q_ref[argmax q_other]) for q [n, 9]: how often another model picks the
    reference's greedy action, and what its picks lose by the reference's own values."""
    chosen = q_other.argmax(axis=1)
    agreement = float(np.mean(chosen == q_ref.argmax(axis=1)))
    regret = float(np.mean(q_ref.max(axis=1) - q_ref[np.arange(len(chosen)), chosen]))
    return agreement, regret
