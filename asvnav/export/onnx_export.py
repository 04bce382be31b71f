"""torch -> ONNX export of IQN/DQN networks, with verification on every export.

Graphs (B and K dynamic, one self-contained file, opset `DEFAULT_OPSET`):

- IQN: obs f32 [B, 39], taus f32 [B, K], cvar f32 [B] -> quantiles f32 [B, K, 9], q f32 [B, 9]
- DQN: obs f32 [B, 39] -> q f32 [B, 9]

Exporter: torch's TorchScript-based `torch.onnx.export(dynamo=False)`, whose deprecation
warnings `_quiet_export` silences. The supported dynamo exporter was tried on the trained
paper-scale IQN and DQN (torch 2.13, onnxscript 0.7.2): parity with torch is the same (max
abs diff 3.81e-5 on quantiles, 1.14e-5 on q, 1.72e-5 on DQN's q; greedy actions identical
on 1,000 observations) and B=1 latency within 5% (374 vs 359 us, IQN, best of 7). It is not
used because: (1) it cannot write the IQN at opset 17 (it implements opset >= 18 only, and
the conversion down to 17 fails in onnx's version converter: "axes_input_to_attribute ...
No initializer or constant input to node found"), so the file would be opset 18 / IR 10,
newer than the oldest onnxruntime the base install accepts (1.17, which implements ONNX
1.15; IR 10 came with ONNX 1.16);
(2) one export takes 8-12 s instead of 0.1-0.3 s, and the test suite exports dozens of
models; (3) it adds onnxscript and onnx-ir to the train extra; (4) the int8 rewrite below
(`quantize_int8`) matches the TorchScript graph's node patterns and would need re-checking.
Revisit when the DEFAULT_OPSET and the onnxruntime floor move to 18+/1.18+.

Verification, before anything is written under the final name: `onnx.checker`, loading
through `asvnav.policies.learned.OnnxModel` (the same checks a vessel runs), then
onnxruntime against torch on 1,000 observations. The parity rule is
max |ort - torch| <= 1e-5 * max(1, max |torch|): float32 results of two BLAS libraries
differ by a few ulps of the largest intermediate values, so a bare absolute 1e-5 cannot
hold for trained networks whose values reach ~100.

With `int8`, the K-dependent matmuls are quantized with onnxruntime's `quantize_dynamic`
(per-channel int8 weights, uint8 activations scaled per call). Two things make the IQN's
int8 weights lose less, at the same int8 arithmetic:
- outlier channel splitting (`split_channels`): before quantizing, the input channels that
  hold the largest weights of the hidden layers are duplicated and share those weights, an
  exact rewrite of the fp32 network that shrinks the per-column int8 steps;
- error-compensating rounding on the same grid (GPTQ, `gptq_rows`), calibrated on 4,000
  simulator observations other than the check's.
The int8 weights are also made safe for the int16 step of onnxruntime's x86 kernels on CPUs
without VNNI (`INT8_PAIR_LIMIT`), so that their int32 sums are exact on every CPU and the
agreement measured on one CPU holds on another: the input channels are reordered
(`pair_order`, exact) so that large weights do not pair up, the few columns whose pairs
still would overflow get a wider grid (`pair_scale`), and GPTQ keeps every pair within the
limit (on the shipped IQN, 99.34% instead of 99.44% on a VNNI CPU, where the unconstrained
weights gave 85.56% on an AVX2-only one).
On the check set of the paper-scale IQNs, plain rounding agrees with fp32 on ~97% of greedy
actions, GPTQ alone on 98.8-98.9%, and both on 99.3-99.5%, for ~6% more int8 time.
Also tried, and no better on held-out observations: bias correction, clipped scales,
SmoothQuant-style rescaling, splitting the channels with the largest activations, more
calibration data, and end-to-end fine-tuning of the rounding (straight-through) against
the fp32 Q values. The report gives the greedy-action agreement with the fp32 model over
10,000 single decisions (B=1, as on a vessel: dynamic quantization scales activations per
call, so the batch size changes results) and the latency ratio. The target is >= 99%
agreement; below it the export still succeeds with a warning, because the paper's IQN has
many near-ties (fp32 itself changes its greedy action on ~7% of observations when the taus
are redrawn, reported as `fp32_resample_agreement`). Below `INT8_AGREEMENT_FLOOR` the
quantization is considered broken and nothing is written.
"""

from __future__ import annotations

import contextlib
import copy
import io
import logging
import tempfile
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort
import torch

from asvnav.errors import UserError, printable
from asvnav.export.metadata import DEFAULT_K, build_metadata, describe, stamp
from asvnav.paths import atomic_path
from asvnav.policies.learned import (
    GRAPH_INPUTS,
    GRAPH_OUTPUTS,
    ModelError,
    OnnxModel,
)
from asvnav.policies.model_checks import (  # noqa: F401  (verification_* are part of this API)
    CHECK_SEED,
    deployed_inputs,
    greedy_agreement,
    model_feeds,
    single_decision_p50_us,
    single_decision_q,
    verification_inputs,
    verification_observations,
)
from asvnav.sim.layout import OBS_DIM
from asvnav.training.networks import DQN, IQN, export_wrapper

log = logging.getLogger(__name__)

DEFAULT_OPSET = 17
#: Parity tolerance, relative to max(1, largest |value|) of the torch output.
PARITY_TOL = 1e-5
N_VERIFY = 1000
N_INT8_AGREEMENT = 10_000
#: Observations used to calibrate the int8 weights (a different draw from the check's).
N_INT8_CALIBRATION = 4000
#: Target greedy-action agreement of int8 with fp32 (warning below).
MIN_INT8_AGREEMENT = 0.99
#: Below this agreement an int8 export is refused.
INT8_AGREEMENT_FLOOR = 0.85
#: Layers quantized by --int8: the big matmuls (for IQN the K-dependent ones, where the time
#: goes). The encoders run once per observation and the output layer is small; both stay
#: float32. Weights are int8 per output channel, rounded by `gptq_rows`.
INT8_LAYERS: dict[str, tuple[str, ...]] = {
    "iqn": ("cos_embedding", "hidden_layer", "hidden_layer_2"),
    "dqn": ("hidden_layer", "hidden_layer_2"),
}
#: Outlier channel splitting before int8 (`split_channels`): per hidden layer, how many
#: input channels get one more copy, each sharing the channel's weights. Chosen on the two
#: paper-scale IQN seeds by agreement on 30,000 held-out decisions (16 to 96 splits per layer
#: gave 99.1-99.4%, against 98.7-99.0% without, each 16 splits costing ~3% more int8 time);
#: the DQN gained nothing, so it has none.
INT8_SPLITS: dict[str, dict[str, int]] = {
    "iqn": {"hidden_layer": 32, "hidden_layer_2": 32},
    "dqn": {},
}


#: An export's progress: called as progress(done, total, stage) when `stage` starts, with
#: `done` of `total` stages finished, and once more as progress(total, total, "done").
Progress = Callable[[int, int, str], None]


def export_stages(algo: str, int8: bool) -> tuple[str, ...]:
    """The stages an export of `algo` goes through, in order (for its progress bar)."""
    if not int8:
        return ("export", "check")
    split = ("split channels",) if INT8_SPLITS[algo] else ()
    return ("export", "check fp32", *split, "quantize int8", "check int8")


class ExportError(UserError):
    """An export or import that failed; no output file was written."""


@dataclass
class ExportReport:
    """What an export wrote and how it was verified."""

    path: Path
    algo: str
    model_id: str
    precision: str
    opset: int
    metadata: dict[str, str]
    n_verify: int
    #: max |ort - torch| per output name, and the tolerance that applied
    parity: dict[str, float] = field(default_factory=dict)
    tolerance: dict[str, float] = field(default_factory=dict)
    int8_agreement: float | None = None
    #: mean over decisions of max_a Q_fp32 - Q_fp32(int8's action)
    int8_mean_regret: float | None = None
    #: IQN: fp32 greedy-action agreement between two independent draws of the taus
    fp32_resample_agreement: float | None = None
    n_int8_agreement: int = 0
    fp32_p50_us: float | None = None
    int8_p50_us: float | None = None
    #: int8: input channels split per hidden layer before quantizing (`split_channels`)
    int8_splits: dict[str, int] = field(default_factory=dict)
    #: extra checks (for example against reference forward data)
    checks: dict[str, Any] = field(default_factory=dict)

    def summary(self) -> str:
        """Human-readable lines for the CLI."""
        lines = [
            f"wrote {printable(self.path, 1000)} ({self.algo}, {self.precision}, opset "
            f"{self.opset})",
            f"model id: {self.model_id}",
        ]
        for name, diff in self.parity.items():
            lines.append(
                f"parity onnxruntime vs torch on {self.n_verify} observations: {name} max abs "
                f"diff {diff:.3g} (tolerance {self.tolerance[name]:.3g})"
            )
        if self.int8_agreement is not None:
            met = "met" if self.int8_agreement >= MIN_INT8_AGREEMENT else "NOT met"
            lines.append(
                f"int8 greedy-action agreement with fp32: {100 * self.int8_agreement:.2f}% of "
                f"{self.n_int8_agreement} single decisions (target >= "
                f"{100 * MIN_INT8_AGREEMENT:.0f}%: {met}); mean Q regret "
                f"{self.int8_mean_regret:.4g}"
            )
        if self.int8_splits:
            split = ", ".join(f"{n} in {layer}" for layer, n in self.int8_splits.items())
            lines.append(f"int8 outlier channel splitting: {split}")
        if self.fp32_resample_agreement is not None:
            lines.append(
                "for scale: fp32 greedy-action agreement between two tau draws: "
                f"{100 * self.fp32_resample_agreement:.2f}%"
            )
        if self.fp32_p50_us and self.int8_p50_us:
            ratio = self.fp32_p50_us / self.int8_p50_us
            lines.append(
                f"single-decision latency p50: fp32 {self.fp32_p50_us:.1f} us, int8 "
                f"{self.int8_p50_us:.1f} us (fp32/int8 = {ratio:.2f}x)"
                + ("; int8 is not faster for this network here: prefer the fp32 model"
                   if ratio < 1.0 else "")
            )
        for name, value in self.checks.items():
            lines.append(f"{name}: {value}")
        return "\n".join(lines)


# ------------------------------------------------------------------ observations


# ----------------------------------------------------------------------- export


@contextlib.contextmanager
def _quiet_export() -> Iterator[None]:
    """Silence the legacy exporter's deprecation warnings and the quantizer's root-logger
    advice (asvnav uses the TorchScript exporter: no onnxscript dependency)."""

    def drop(record: logging.LogRecord) -> bool:
        return record.levelno > logging.WARNING

    root = logging.getLogger()
    root.addFilter(drop)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        root.removeFilter(drop)


def to_onnx(
    net: IQN | DQN, opset: int = DEFAULT_OPSET, wrapper: torch.nn.Module | None = None
) -> onnx.ModelProto:
    """Trace `net` (eval mode, CPU, float32) into an ONNX model with dynamic B and K; or,
    given, `wrapper`: an export wrapper of `net` with changed weights (`split_channels`)."""
    net = net.to("cpu", torch.float32).eval()
    wrapper = (export_wrapper(net) if wrapper is None else wrapper).eval()
    algo = net.algo
    obs = torch.zeros(2, OBS_DIM)
    if algo == "iqn":
        args: tuple[torch.Tensor, ...] = (obs, torch.rand(2, 3), torch.ones(2))
        axes = {
            "obs": {0: "B"},
            "taus": {0: "B", 1: "K"},
            "cvar": {0: "B"},
            "quantiles": {0: "B", 1: "K"},
            "q": {0: "B"},
        }
    else:
        args = (obs,)
        axes = {"obs": {0: "B"}, "q": {0: "B"}}
    buf = io.BytesIO()
    with _quiet_export(), torch.no_grad():
        torch.onnx.export(
            wrapper,
            args,
            buf,  # type: ignore[arg-type]  # torch's stub omits the file-like objects it takes
            dynamo=False,
            input_names=list(GRAPH_INPUTS[algo]),
            output_names=list(GRAPH_OUTPUTS[algo]),
            dynamic_axes=axes,
            opset_version=opset,
            do_constant_folding=True,
        )
    model = onnx.load_model_from_string(buf.getvalue())
    model.doc_string = f"asvnav {algo.upper()} policy network"
    describe(model)  # producer asvnav <version>; `stamp` sets them again with the step
    return model


#: Largest |q[2j] + q[2j+1]| of two same-sign int8 weights that feed one output (`gptq_rows`).
#: onnxruntime's U8S8 MatMulInteger kernels for x86 CPUs without VNNI (AVX2, AVX-512BW: the
#: `vpmaddubsw` instruction) add the products of consecutive pairs along the input axis in
#: int16 with saturation, before summing in int32. A uint8 activation reaches 255, so a pair
#: is exact only while 255 * |q[2j] + q[2j+1]| <= 32767, i.e. the sum is at most 128; on VNNI
#: or ARM CPUs there is no such step. Seen on an AVX2-only AMD EPYC: the shipped IQN's
#: unconstrained int8 weights saturated there, and its greedy-action agreement with fp32 fell
#: from 99.44% to 85.56%.
INT8_PAIR_LIMIT = 128


def gptq_rows(
    w: np.ndarray,
    scale: np.ndarray,
    x: np.ndarray,
    damp: float = 0.01,
    pair_limit: int | None = INT8_PAIR_LIMIT,
) -> np.ndarray:
    """Error-compensating rounding of w [in, out] to the int8 grid `scale` [out] (GPTQ,
    Frantar et al. 2023): rows (input channels) are rounded one at a time, those with the
    most input energy first, and each rounding error is pushed onto the rows not yet
    rounded, weighted by the inverse Hessian of the calibration inputs x [n, in], so that
    x @ w changes as little as possible. With `pair_limit`, each row of a pair (2j, 2j+1)
    rounded after its partner is clipped so that same-sign pairs sum to at most
    `pair_limit` in magnitude (`INT8_PAIR_LIMIT`: exact int32 results on every CPU); the
    clipping error is compensated like any rounding error. Returns int8 [in, out]."""
    x = x.astype(np.float64)
    h = x.T @ x
    order = np.argsort(-np.diag(h), kind="stable")
    h = h[np.ix_(order, order)]
    w = w.astype(np.float64)[order].copy()
    dead = np.diag(h) == 0
    h[dead, dead] = 1.0
    w[dead, :] = 0.0
    h += damp * float(np.mean(np.diag(h))) * np.eye(len(h))
    # upper Cholesky factor of H^-1: row i holds the update weights for rows > i
    u = np.linalg.cholesky(np.linalg.inv(h)).T
    s = scale.astype(np.float64)
    n_rows = w.shape[0]
    out = np.empty(w.shape, np.int8)  # in rounding order
    done = np.zeros(n_rows, bool)  # by original row
    position = np.argsort(order)  # original row -> rounding order
    for i in range(n_rows):
        q = np.clip(np.round(w[i] / s), -127, 127)
        row = int(order[i])
        partner = row ^ 1
        if pair_limit is not None and partner < n_rows and done[partner]:
            other = out[position[partner]].astype(np.float64)
            q = np.clip(q, -pair_limit - np.minimum(other, 0), pair_limit - np.maximum(other, 0))
        out[i] = q
        done[row] = True
        err = (w[i] - q * s) / u[i, i]
        w[i + 1 :] -= np.outer(u[i, i + 1 :], err)
    return out[position]


def pair_scale(w: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """Per-column int8 scales float32 [out] for w [in, out] under which plain rounding
    keeps every same-sign pair of rows (2j, 2j+1) within `INT8_PAIR_LIMIT` (the larger of
    the pair's magnitude sums / 127, and max |w| / 127); `scale` [out] is kept where a column
    is all zero. Columns without a large same-sign pair keep their max |w| / 127 grid."""
    v = np.abs(w.astype(np.float64))
    if len(v) % 2:
        v = np.concatenate([v, np.zeros((1, v.shape[1]))])
    signed = w.astype(np.float64)
    if len(signed) % 2:
        signed = np.concatenate([signed, np.zeros((1, signed.shape[1]))])
    a, b = signed[0::2], signed[1::2]
    pos = np.maximum(a, 0) + np.maximum(b, 0)
    neg = -(np.minimum(a, 0) + np.minimum(b, 0))
    top = np.maximum(np.maximum(pos, neg).max(axis=0), v.max(axis=0))
    # round(a / s) + round(b / s) <= (a + b) / s + 1 <= INT8_PAIR_LIMIT
    out = (top / (INT8_PAIR_LIMIT - 1)).astype(np.float32)
    return np.where(top > 0, out, scale).astype(np.float32)


def pair_overflow(q: np.ndarray, limit: int = INT8_PAIR_LIMIT) -> int:
    """How many (pair, output) sums of int8 weights q [in, out] over rows (2j, 2j+1) exceed
    `limit` in magnitude with both weights of one sign, i.e. can saturate a non-VNNI x86
    kernel (`INT8_PAIR_LIMIT`); 0 for weights that are exact on every CPU."""
    v = q.astype(np.int64)
    if len(v) % 2:
        v = np.concatenate([v, np.zeros((1, v.shape[1]), np.int64)])
    a, b = v[0::2], v[1::2]
    pos = np.maximum(a, 0) + np.maximum(b, 0)
    neg = np.minimum(a, 0) + np.minimum(b, 0)
    return int(np.count_nonzero(pos > limit) + np.count_nonzero(neg < -limit))


def weight_splits(w: np.ndarray, n: int) -> np.ndarray:
    """Copies per input row of w [in, out] (int [in], >= 1) after n greedy splits.

    With per-output-column int8 scales, one large weight coarsens its whole column. Each
    split gives the row that holds the largest weight of the most outlier-dominated column
    (max |w| / rms) one more copy; the copies share the row's weights equally, and the
    input channel is duplicated to feed them, so the layer computes the same sums."""
    copies = np.ones(w.shape[0], np.int64)
    magnitude = np.abs(w.astype(np.float64))
    rms = np.sqrt(np.mean(magnitude**2, axis=0)) + 1e-30
    for _ in range(n):
        eff = magnitude / copies[:, None]
        column = int(np.argmax(eff.max(axis=0) / rms))
        copies[int(np.argmax(eff[:, column]))] += 1
    return copies


def pair_order(w: np.ndarray) -> np.ndarray:
    """A permutation int64 [in] of the rows (input channels) of w [in, out] that puts rows
    with large weights next to rows with small or opposite-sign ones, so that the pairs
    (2j, 2j+1) that non-VNNI x86 kernels add in int16 (`INT8_PAIR_LIMIT`) stay within
    their columns' max |w|. Greedy: the row with the largest weight relative to its
    column's max takes the partner whose worst same-sign column sum is smallest."""
    v = w.astype(np.float64)
    v = v / (np.abs(v).max(axis=0) + 1e-30)
    pos, neg = np.maximum(v, 0), -np.minimum(v, 0)
    left = list(np.argsort(-np.abs(v).max(axis=1), kind="stable"))
    order: list[int] = []
    while left:
        row, rest = left[0], np.array(left[1:], np.int64)
        order.append(int(row))
        if len(rest) == 0:
            break
        cost = np.maximum(pos[row] + pos[rest], neg[row] + neg[rest]).max(axis=1)
        pick = int(np.argmin(cost))
        order.append(int(rest[pick]))
        left = [int(r) for k, r in enumerate(rest) if k != pick]
    return np.array(order, np.int64)


def split_channels(net: IQN | DQN, splits: dict[str, int]) -> torch.nn.Module:
    """An export wrapper of `net` that computes the same function with more input channels
    into its hidden layers and smaller weights on them (outlier channel splitting, Zhao et
    al. 2019), so that int8 rounding per output column loses less.

    `splits[layer]` is the number of `weight_splits` for "hidden_layer" and
    "hidden_layer_2". Exact in real arithmetic: the copies of an input channel come from
    duplicated output rows of the layers that feed it (the fused encoder and, for IQN, the
    cosine embedding, whose elementwise product feeds "hidden_layer"; "hidden_layer" feeds
    "hidden_layer_2"), and each copy carries weight / copies. Returns an eval-mode module
    for `to_onnx(net, wrapper=...)`; only its own forward is meant to be used (its `net`
    keeps the 312-channel attributes of the original). `net` itself is not changed.
    The input channels of the int8 layers (and, for IQN, the cosine basis functions) are
    put in `pair_order`, also an exact rewrite, so that `pair_scale` rarely has to widen
    an int8 grid."""
    unknown = set(splits) - {"hidden_layer", "hidden_layer_2"}
    if unknown or any(int(n) != n or n < 0 for n in splits.values()):
        raise ValueError(f"splits: expected counts >= 0 for hidden_layer and hidden_layer_2, "
                         f"got {splits}")
    wrapper = export_wrapper(copy.deepcopy(net).to("cpu", torch.float32).eval()).eval()
    inner = wrapper.net

    def params(layer: torch.nn.Linear) -> tuple[np.ndarray, np.ndarray]:
        """(weight [out, in], bias [out]) float64"""
        return layer.weight.detach().double().numpy(), layer.bias.detach().double().numpy()

    def linear(weight: np.ndarray, bias: np.ndarray) -> torch.nn.Linear:
        out = torch.nn.Linear(weight.shape[1], weight.shape[0])
        with torch.no_grad():
            out.weight.copy_(torch.from_numpy(weight))
            out.bias.copy_(torch.from_numpy(bias))
        return out

    (w1, b1), (w2, b2) = params(inner.hidden_layer), params(inner.hidden_layer_2)
    copies1 = weight_splits(w1.T, splits.get("hidden_layer", 0))
    copies2 = weight_splits(w2.T, splits.get("hidden_layer_2", 0))
    i1 = np.repeat(np.arange(len(copies1)), copies1)  # source channel of each copy
    i2 = np.repeat(np.arange(len(copies2)), copies2)
    # the input channels of each layer in `pair_order` (copies of a split channel, whose
    # weights are equal, would otherwise be neighbours and pair up)
    i1 = i1[pair_order((w1[:, i1] / copies1[i1]).T)]
    i2 = i2[pair_order((w2[:, i2] / copies2[i2]).T)]
    enc_w, enc_b = params(wrapper.encoder)
    wrapper.encoder = linear(enc_w[i1], enc_b[i1])
    if isinstance(inner, IQN):
        emb_w, emb_b = params(inner.cos_embedding)
        i0 = pair_order(emb_w[i1].T)  # the cosine basis functions, reordered alike
        inner.cos_embedding = linear(emb_w[i1][:, i0], emb_b[i1])
        inner.cos_basis = inner.cos_basis[torch.from_numpy(i0)].clone()
    inner.hidden_layer = linear((w1[:, i1] / copies1[i1])[i2], b1[i2])
    inner.hidden_layer_2 = linear(w2[:, i2] / copies2[i2], b2)
    return wrapper


def quantize_int8(
    model: onnx.ModelProto, algo: str, calibration: dict[str, np.ndarray]
) -> onnx.ModelProto:
    """Dynamic int8 quantization of the `INT8_LAYERS[algo]` matmuls.

    onnxruntime's `quantize_dynamic` builds the graph (uint8 activations with a per-call
    scale, int8 weights with per-output-channel scales); its round-to-nearest weights are
    then replaced by error-compensated ones (`gptq_rows`) on the same grid, calibrated on
    `calibration` (graph inputs of the fp32 model, [n, ...])."""
    from onnx import numpy_helper
    from onnxruntime.quantization import QuantType, quantize_dynamic

    layers = INT8_LAYERS[algo]
    nodes = [
        n.name
        for n in model.graph.node
        if n.op_type in ("MatMul", "Gemm") and any(f"/{layer}/" in n.name for layer in layers)
    ]
    if len(nodes) != len(layers):
        raise ExportError(f"int8: expected matmuls of {layers} in the graph, found {nodes}")
    with tempfile.TemporaryDirectory(prefix="asvnav-int8-") as tmp, _quiet_export():
        src, dst = Path(tmp) / "fp32.onnx", Path(tmp) / "int8.onnx"
        onnx.save_model(model, src)
        # the quantizer first splits a Gemm into "<name>_MatMul" + "<name>_Add"
        targets = nodes + [f"{name}_MatMul" for name in nodes]
        quantize_dynamic(
            src, dst, weight_type=QuantType.QInt8, per_channel=True, nodes_to_quantize=targets
        )
        quantized = onnx.load_model(dst)
    graph = quantized.graph
    inits = {t.name: t for t in graph.initializer}
    producers = {o: n for n in graph.node for o in n.output}
    matmuls = [n for n in graph.node if n.op_type == "MatMulInteger"]
    if len(matmuls) != len(layers):
        raise ExportError(f"int8: {len(matmuls)} matmuls were quantized, expected {len(layers)}")
    # the float inputs of the quantized matmuls, taken from the fp32 model
    x_names = []
    for mm in matmuls:
        dql = producers.get(mm.input[0])
        if dql is None or dql.op_type != "DynamicQuantizeLinear":
            raise ExportError(f"int8: unexpected input of {mm.name}")
        x_names.append(dql.input[0])
    probe = onnx.ModelProto.FromString(model.SerializeToString())
    probe.graph.output.extend(onnx.ValueInfoProto(name=x) for x in x_names)
    session = ort.InferenceSession(probe.SerializeToString(), providers=["CPUExecutionProvider"])
    feeds = {i.name: calibration[i.name] for i in session.get_inputs()}
    xs = session.run(x_names, feeds)
    weights = _fp32_weights(model, nodes)
    for mm, x in zip(matmuls, xs, strict=True):
        q_name = mm.input[1]
        base = q_name.removesuffix("_quantized")
        scale = numpy_helper.to_array(inits[f"{base}_scale"]).astype(np.float64)
        zero = numpy_helper.to_array(inits[f"{base}_zero_point"])
        q_rtn = numpy_helper.to_array(inits[q_name])
        if np.any(zero != 0) or scale.shape != (q_rtn.shape[1],):
            raise ExportError(f"int8: {mm.name} is not symmetric per-channel as expected")
        w = weights.get(mm.name.removesuffix("_quant"), np.empty(0))
        if w.shape != q_rtn.shape:
            raise ExportError(f"int8: {mm.name}: float weight {w.shape}, int8 {q_rtn.shape}")
        scale32 = pair_scale(w, scale.astype(np.float32))
        q = gptq_rows(w, scale32.astype(np.float64), x.reshape(-1, x.shape[-1]))
        if pair_overflow(q):
            raise ExportError(f"int8: {mm.name}: weight pairs that can saturate remain")
        inits[q_name].CopyFrom(numpy_helper.from_array(q, q_name))
        inits[f"{base}_scale"].CopyFrom(numpy_helper.from_array(scale32, f"{base}_scale"))
    return quantized


def _fp32_weights(model: onnx.ModelProto, nodes: list[str]) -> dict[str, np.ndarray]:
    """The float weight [in, out] of each MatMul or Gemm node named in `nodes`, keyed by the
    name the quantizer gives its matmul: the node's own name for a MatMul, "<name>_MatMul"
    for a Gemm (which the quantizer splits, storing its transposed weight under a name that
    depends on the onnxruntime version: "<weight>_Transposed" from 1.32, the weight's own
    name before). Taken from the fp32 graph, so no quantizer naming is relied on."""
    from onnx import numpy_helper

    inits = {t.name: t for t in model.graph.initializer}
    out: dict[str, np.ndarray] = {}
    for node in model.graph.node:
        if node.name not in nodes:
            continue
        if node.input[1] not in inits:
            raise ExportError(f"int8: {node.name} has no constant weight")
        w = numpy_helper.to_array(inits[node.input[1]])
        if node.op_type == "Gemm":
            attrs = {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}
            if attrs.get("transA", 0) or attrs.get("alpha", 1.0) != 1.0:
                raise ExportError(f"int8: unexpected Gemm attributes on {node.name}: {attrs}")
            out[f"{node.name}_MatMul"] = w.T if attrs.get("transB", 0) else w
        else:
            out[node.name] = w
    return out


def _torch_outputs(net: IQN | DQN, inputs: dict[str, np.ndarray]) -> list[np.ndarray]:
    """Reference outputs of the *unfused* torch network, float32."""
    obs = torch.from_numpy(inputs["obs"])
    with torch.no_grad():
        if isinstance(net, IQN):
            quantiles = net(obs, torch.from_numpy(inputs["taus"] * inputs["cvar"][:, None]))
            return [quantiles.numpy(), quantiles.mean(dim=1).numpy()]
        return [net(obs).numpy()]


def parity(ours: np.ndarray, ref: np.ndarray) -> tuple[float, float]:
    """(max |ours - ref|, tolerance PARITY_TOL * max(1, max |ref|))."""
    return float(np.max(np.abs(ours - ref))), PARITY_TOL * max(1.0, float(np.max(np.abs(ref))))


def _check_same_function(
    model: onnx.ModelProto, fp32: OnnxModel, inputs: dict[str, np.ndarray], out: Path
) -> None:
    """Raise ExportError unless `model` (the channel-split graph) gives fp32's outputs on
    `inputs` within the export parity tolerance."""
    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    names = list(GRAPH_OUTPUTS[fp32.algo])
    feeds = {k: v[:500] for k, v in model_feeds(fp32, inputs).items()}
    for name, ours, ref in zip(
        names, session.run(names, feeds), fp32.session.run(names, feeds), strict=True
    ):
        diff, tol = parity(ours, ref)
        if not diff <= tol:
            raise ExportError(
                f"{out}: int8: the channel-split graph differs from fp32 on {name} "
                f"(max abs diff {diff:.3g} > {tol:.3g}); no file written"
            )


def _write_verified(data: bytes, out: Path, verify: Any) -> tuple[OnnxModel, Any]:
    """Write `data` to a temp file next to `out`, run verify(OnnxModel), then os.replace.
    On any failure the temp file is removed and ExportError says why."""
    with atomic_path(out) as tmp:
        tmp.write_bytes(data)
        try:
            model = OnnxModel.load(tmp)
        except ModelError as exc:
            raise ExportError(
                f"{out}: exported model does not load: {exc}; no file written"
            ) from None
        result = verify(model)
    model.path = out
    return model, result


def export_model(
    net: IQN | DQN,
    algo: str,
    out_path: str | Path,
    *,
    source: str = "asvnav-train",
    run_id: str | None = None,
    config_hash: str | None = None,
    step: int | None = None,
    eval_success_rate: float | None = None,
    default_k: int = DEFAULT_K,
    int8: bool = False,
    opset: int = DEFAULT_OPSET,
    seed: int = 0,
    extra_metadata: dict[str, str] | None = None,
    extra_check: Callable[[OnnxModel], dict[str, Any]] | None = None,
    n_int8_agreement: int = N_INT8_AGREEMENT,
    progress: Progress | None = None,
) -> ExportReport:
    """Export `net` to `out_path` as a verified asvnav ONNX model (see module docstring).

    `extra_check(model)` runs on the final model before it is moved into place; it returns
    figures for the report or raises ExportError. `progress` is told of each stage
    (`export_stages`). Raises ExportError (a UserError) and writes nothing if any check
    fails."""
    out = Path(out_path)
    if algo != net.algo:
        raise ExportError(f"{out}: algo {algo!r} does not match the network ({net.algo})")
    stages = export_stages(algo, int8)

    def stage(name: str) -> None:
        assert name in stages or name == "done", name
        if progress is not None:
            progress(stages.index(name) if name in stages else len(stages), len(stages), name)

    stage("export")
    fp32_model = to_onnx(net, opset)
    try:
        onnx.checker.check_model(fp32_model, full_check=True)
    except onnx.checker.ValidationError as exc:
        raise ExportError(
            f"{out}: onnx.checker rejected the graph: {exc}; no file written"
        ) from None
    if any(t.data_location == onnx.TensorProto.EXTERNAL for t in fp32_model.graph.initializer):
        raise ExportError(f"{out}: exported graph uses external data; no file written")

    def meta(precision: str) -> dict[str, str]:
        return build_metadata(
            algo,
            source=source,
            opset=opset,
            precision=precision,
            default_k=default_k,
            run_id=run_id,
            config_hash=config_hash,
            step=step,
            eval_success_rate=eval_success_rate,
            extra=extra_metadata,
        )

    fp32_bytes, _ = stamp(fp32_model, meta("fp32"))
    inputs = verification_inputs(N_VERIFY, default_k, seed)
    reference = _torch_outputs(net, inputs)

    def check_fp32(model: OnnxModel) -> tuple[dict[str, float], dict[str, float]]:
        diffs: dict[str, float] = {}
        tols: dict[str, float] = {}
        outs = model.session.run(list(GRAPH_OUTPUTS[algo]), model_feeds(model, inputs))
        for name, ours, ref in zip(GRAPH_OUTPUTS[algo], outs, reference, strict=True):
            diffs[name], tols[name] = parity(ours, ref)
            if not diffs[name] <= tols[name]:  # also catches NaN
                raise ExportError(
                    f"{out}: onnxruntime and torch disagree on {name}: max abs diff "
                    f"{diffs[name]:.3g} > {tols[name]:.3g}; no file written"
                )
        # dynamic shapes: another B and K must run and agree too
        small = {k: v[:3, :5] if v.ndim == 2 and k == "taus" else v[:3] for k, v in inputs.items()}
        got = model.session.run(list(GRAPH_OUTPUTS[algo]), model_feeds(model, small))
        for name, ours, ref in zip(
            GRAPH_OUTPUTS[algo], got, _torch_outputs(net, small), strict=True
        ):
            d, t = parity(ours, ref)
            if ours.shape != ref.shape or not d <= t:
                raise ExportError(f"{out}: dynamic-shape check failed on {name}; no file written")
        return diffs, tols

    def run_extra(model: OnnxModel) -> dict[str, Any]:
        return extra_check(model) if extra_check is not None else {}

    if not int8:
        stage("check")
        model, ((diffs, tols), checks) = _write_verified(
            fp32_bytes, out, lambda m: (check_fp32(m), run_extra(m))
        )
        stage("done")
        return ExportReport(
            out,
            algo,
            model.model_id,
            "fp32",
            opset,
            model.metadata,
            N_VERIFY,
            diffs,
            tols,
            checks=checks,
        )

    # int8: the fp32 model is verified in a temp dir first, then the quantized one.
    with tempfile.TemporaryDirectory(prefix="asvnav-export-") as tmp:
        stage("check fp32")
        fp32, (diffs, tols) = _write_verified(fp32_bytes, Path(tmp) / "fp32.onnx", check_fp32)
        # calibrated on the deployed risk rule (adaptive phi), on other draws than the check
        calibration = deployed_inputs(N_INT8_CALIBRATION, default_k, seed + 11)
        graph = fp32_model
        if INT8_SPLITS[algo]:
            stage("split channels")
            graph = to_onnx(net, opset, split_channels(net, INT8_SPLITS[algo]))
            _check_same_function(graph, fp32, calibration, out)
        stage("quantize int8")
        int8_bytes, _ = stamp(quantize_int8(graph, algo, calibration), meta("int8"))
        stage("check int8")
        agree_inputs = deployed_inputs(n_int8_agreement, default_k, seed + CHECK_SEED)
        q_fp32 = single_decision_q(fp32, agree_inputs)
        resample = None
        if algo == "iqn":
            redrawn = dict(agree_inputs)
            redrawn["taus"] = np.random.default_rng([seed, 8]).random(
                agree_inputs["taus"].shape, dtype=np.float32
            )
            q_redrawn = fp32.session.run(["q"], redrawn)[0]
            resample = float(np.mean(q_redrawn.argmax(axis=1) == q_fp32.argmax(axis=1)))

        def check_int8(model: OnnxModel) -> tuple[float, float, float, float, dict[str, Any]]:
            agreement, regret = greedy_agreement(q_fp32, single_decision_q(model, agree_inputs))
            if agreement < INT8_AGREEMENT_FLOOR:
                raise ExportError(
                    f"{out}: int8 model agrees with fp32 on only {100 * agreement:.2f}% of "
                    f"greedy actions (< {100 * INT8_AGREEMENT_FLOOR:.0f}%): quantization "
                    "broke the model; no file written"
                )
            if agreement < MIN_INT8_AGREEMENT:
                log.warning(
                    "%s: int8 greedy-action agreement with fp32 is %.2f%%, below the %.0f%% "
                    "target (mean Q regret %.4g)",
                    out,
                    100 * agreement,
                    100 * MIN_INT8_AGREEMENT,
                    regret,
                )
            checks = run_extra(model)
            p50_fp32, p50_int8 = single_decision_p50_us([fp32, model])
            return agreement, regret, p50_fp32, p50_int8, checks

        model, (agreement, regret, p50_fp32, p50_int8, checks) = _write_verified(
            int8_bytes, out, check_int8
        )
    stage("done")
    return ExportReport(
        out,
        algo,
        model.model_id,
        "int8",
        opset,
        model.metadata,
        N_VERIFY,
        diffs,
        tols,
        int8_agreement=agreement,
        int8_mean_regret=regret,
        fp32_resample_agreement=resample,
        n_int8_agreement=n_int8_agreement,
        fp32_p50_us=p50_fp32,
        int8_p50_us=p50_int8,
        int8_splits=dict(INT8_SPLITS[algo]),
        checks=checks,
    )


def export_checkpoint(
    checkpoint: str | Path, out_path: str | Path, *, int8: bool = False,
    default_k: int = DEFAULT_K, progress: Progress | None = None,
) -> ExportReport:
    """`asvnav export`: load an asvnav training checkpoint and export its model (`progress`:
    see export_model)."""
    from asvnav.training.checkpoint import load_checkpoint, network_from_checkpoint

    ckpt = load_checkpoint(checkpoint)
    net = network_from_checkpoint(ckpt, checkpoint)
    return export_model(
        net,
        ckpt["algo"],
        out_path,
        source="asvnav-train",
        run_id=str(ckpt["run_id"]),
        config_hash=str(ckpt["config_hash"]),
        step=int(ckpt["step"]),
        eval_success_rate=ckpt["eval_success_rate"],
        default_k=default_k,
        int8=int8,
        progress=progress,
    )
