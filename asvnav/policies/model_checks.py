"""Checks of ONNX policy models that need no torch: the simulator observations they are
checked on, single-decision Q values and greedy-action agreement, and single-decision
latency. Used by `asvnav export` and by `asvnav model compare` (which a vessel host can
run: for instance to measure an int8 model's agreement on its own CPU)."""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import onnxruntime as ort

from asvnav.errors import printable
from asvnav.policies.learned import GRAPH_INPUTS, GRAPH_OUTPUTS, OnnxModel
from asvnav.sim.layout import N_ACTIONS, OBS_DIM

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


#: The stored probe set: the first PROBE_ROWS rows of verification_observations(n, PROBE_SEED).
PROBE_FILE = Path(__file__).resolve().parent.parent / "data" / "probe_observations_seed0.npy"
PROBE_ROWS = 128
PROBE_SEED = 0


@functools.cache
def probe_observations() -> np.ndarray:
    """The probe observations, float32 [PROBE_ROWS + 1, 39]: the first rows of the export's
    check set (stored in asvnav/data, so that no simulator runs at load), and an all-zero
    row (nothing observed, at the goal's bearing 0)."""
    obs = np.load(PROBE_FILE, allow_pickle=False)
    if obs.shape != (PROBE_ROWS, OBS_DIM) or obs.dtype != np.float64:
        raise RuntimeError(f"{PROBE_FILE}: damaged probe set ({obs.dtype} {obs.shape})")
    out = np.zeros((PROBE_ROWS + 1, OBS_DIM), np.float32)
    out[:PROBE_ROWS] = obs
    out.setflags(write=False)
    return out


def probe_inputs(algo: str, k: int) -> dict[str, np.ndarray]:
    """Graph inputs of the probe: `probe_observations()`, and for IQN taus U(0, 1) [n, k]
    and cvar [n], U(0.05, 1] with the first and last rows at 1 (greedy)."""
    obs = probe_observations()
    n = len(obs)
    feeds = {"obs": obs}
    if algo == "iqn":
        rng = np.random.default_rng([PROBE_SEED, 1])
        feeds["taus"] = rng.random((n, k), dtype=np.float32)
        cvar = (1.0 - 0.95 * rng.random(n)).astype(np.float32)
        cvar[0] = cvar[-1] = 1.0
        feeds["cvar"] = cvar
    return feeds


def probe_problem(model: OnnxModel) -> str | None:
    """Run `model` on the probe inputs (B = 129, K = its default K, and B = 1 on one row);
    None if every output has the contract's dtype and shape and is finite, else why not."""
    k = model.default_k
    feeds = probe_inputs(model.algo, k)
    n = len(feeds["obs"])
    for b in (n, 1):
        part = {name: v[:b] for name, v in feeds.items()}
        try:
            outs = model.session.run(list(GRAPH_OUTPUTS[model.algo]), part)
        except Exception as exc:  # onnxruntime raises several private exception types
            text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            return f"the graph fails on the probe observations: {printable(text, 300)}"
        shapes = [(b, k, N_ACTIONS), (b, N_ACTIONS)] if model.algo == "iqn" else [(b, N_ACTIONS)]
        for name, out, shape in zip(GRAPH_OUTPUTS[model.algo], outs, shapes, strict=True):
            if not isinstance(out, np.ndarray) or out.shape != shape or out.dtype != np.float32:
                got = (f"{out.dtype} {out.shape}" if isinstance(out, np.ndarray)
                       else type(out).__name__)
                return f"its {name} output on the probe is {got}, expected float32 {shape}"
            if not np.all(np.isfinite(out)):
                bad = int(np.flatnonzero(~np.isfinite(out.reshape(b, -1)).all(axis=1))[0])
                return (f"it outputs non-finite {name} values on realistic observations "
                        f"(probe row {bad} of {b})")
    return None


def model_feeds(model: OnnxModel, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The entries of `inputs` that `model`'s graph takes."""
    return {name: inputs[name] for name in GRAPH_INPUTS[model.algo]}


def single_decision_q(model: OnnxModel, inputs: dict[str, np.ndarray],
                      progress: Callable[[int], None] | None = None) -> np.ndarray:
    """q [n, 9] computed one decision (B=1) at a time; progress(d) after every d more
    decisions (every 1,000 and at the end)."""
    feeds = model_feeds(model, inputs)
    n = len(inputs["obs"])
    out = np.empty((n, 9), np.float32)
    run = model.session.run
    for i in range(n):
        out[i] = run(["q"], {k: v[i : i + 1] for k, v in feeds.items()})[0][0]
        if progress is not None and ((i + 1) % 1000 == 0 or i + 1 == n):
            progress(1000 if (i + 1) % 1000 == 0 else (i + 1) % 1000)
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
