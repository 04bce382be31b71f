"""ONNX-backed learned policies: IQN (greedy, fixed-CVaR, adaptive-CVaR) and DQN.

No torch here: models are asvnav ONNX files (written by `asvnav export` or
`asvnav import-reference`) run with onnxruntime on one thread.

Model contract (the metadata keys are in `META`):

- IQN graph: obs float32 [B, 39], taus float32 [B, K], cvar float32 [B] ->
  quantiles float32 [B, K, 9] (for tau' = cvar * tau) and q float32 [B, 9] (mean over K).
- DQN graph: obs float32 [B, 39] -> q float32 [B, 9].
- metadata_props carry the format version, the algorithm, the observation layout and
  action table (which must equal `asvnav.sim.layout`'s), the default K, provenance, and
  the model id: the first 16 hex digits of the sha256 of the serialized ModelProto with
  its metadata_props entries left out (`model_content_hash`). The id is checked on load.

Adaptive CVaR (paper, and the reference forward data): phi = min(1, d_min / 10), where
d_min is the smallest clearance over the observed objects: |p| - r - 0.8 for a static
obstacle, |p| - 1.6 for another vessel; zero-padded slots are skipped, and with nothing
observed phi = 1. The reference data never has d_min < 1 m, so it says nothing about a
lower clip; asvnav clips phi at 0 (reached only when overlapping, i.e. in collision),
because cos(pi i tau') is even and a negative phi would act like |phi|.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from asvnav.policies.base import check_obs
from asvnav.sim.layout import (
    HOLD_ACTION,
    N_ACTIONS,
    N_DYNAMIC,
    N_STATIC,
    OBS_DIM,
    PAD_EPS,
    action_table,
    obs_slot_names,
)

log = logging.getLogger(__name__)

#: Version of the asvnav model metadata format that this module writes and reads.
MODEL_FORMAT_VERSION = 1
SUPPORTED_FORMAT_VERSIONS = (1,)
ALGOS = ("iqn", "dqn")

#: metadata_props keys of an asvnav model.
META: dict[str, str] = {
    "format_version": "asvnav.format_version",
    "asvnav_version": "asvnav.version",
    "algo": "asvnav.algo",
    "obs_layout": "asvnav.obs_layout",
    "action_table": "asvnav.action_table",
    "default_k": "asvnav.default_k",
    "run_id": "asvnav.run_id",
    "config_hash": "asvnav.config_hash",
    "step": "asvnav.step",
    "eval_success_rate": "asvnav.eval_success_rate",
    "created": "asvnav.created",
    "source": "asvnav.source",
    "opset": "asvnav.opset",
    "precision": "asvnav.precision",
    "model_id": "asvnav.model_id",
}

#: Graph input and output names per algorithm.
GRAPH_INPUTS: dict[str, tuple[str, ...]] = {"iqn": ("obs", "taus", "cvar"), "dqn": ("obs",)}
GRAPH_OUTPUTS: dict[str, tuple[str, ...]] = {"iqn": ("quantiles", "q"), "dqn": ("q",)}

#: Collision radius of a vessel (m); the clearance to another vessel is |p| - 2 * radius.
VESSEL_RADIUS = 0.8
#: Clearance (m) at and above which the adaptive rule gives phi = 1.
CVAR_DISTANCE = 10.0

_REPO_ROOT = Path(__file__).resolve().parents[2]


#: Where an installed wheel puts the shipped models: package data of `asvnav._models`
#: (pyproject.toml maps that package onto models/ of the source tree).
_PACKAGED_MODELS = Path(__file__).resolve().parents[1] / "_models"


def _installed_models_dir() -> Path | None:
    """The folder of the models an installed wheel brought (asvnav/_models next to the
    installed code, whatever the install scheme: venv, --user, --prefix, distro); None in a
    source tree or an editable install, which have none."""
    return _PACKAGED_MODELS if _PACKAGED_MODELS.is_dir() else None


def _has_models(folder: Path) -> bool:
    return any((folder / f"{algo}.onnx").is_file() for algo in ("iqn", "dqn"))


def models_search_path() -> list[Path]:
    """Where the shipped models are looked for, in order: models/ of the source tree (a
    clone, an editable install), then where installing a wheel put them."""
    installed = _installed_models_dir()
    return [_REPO_ROOT / "models"] + ([installed] if installed is not None else [])


def shipped_models_dir() -> Path:
    """The first folder of `models_search_path()` that holds iqn.onnx or dqn.onnx (else the
    source tree's, so that error messages name a sensible place). The installed wheel's
    file list is only read when the source tree has no models."""
    source = _REPO_ROOT / "models"
    if _has_models(source):
        return source
    installed = _installed_models_dir()
    return installed if installed is not None and _has_models(installed) else source


#: The default model file per algorithm (`shipped_models_dir()`, at import).
_SHIPPED = shipped_models_dir()
DEFAULT_MODELS: dict[str, Path] = {algo: _SHIPPED / f"{algo}.onnx" for algo in ("iqn", "dqn")}


class ModelError(ValueError):
    """A model file that cannot be used: missing, corrupt, or incompatible."""


#: Largest model file read (bytes). The shipped models are under 0.5 MB.
MAX_MODEL_BYTES = 64 * 1024 * 1024
#: Largest number of quantile samples K (a model's default K, or a policy's K argument);
#: the paper uses 32.
MAX_K = 1024
#: Largest metadata entry read from a model (bytes of its value).
MAX_METADATA_VALUE = 64 * 1024


# --------------------------------------------------------------------------- model id


def _read_varint(buf: bytes, pos: int) -> tuple[int, int]:
    """Decode a protobuf varint at buf[pos:]; returns (value, next position)."""
    result = 0
    shift = 0
    while True:
        if pos >= len(buf) or shift > 63:
            raise ValueError("truncated or malformed varint")
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, pos
        shift += 7


#: Field number of ModelProto.metadata_props in onnx.proto.
_METADATA_PROPS_FIELD = 14


def model_content_hash(model_bytes: bytes) -> str:
    """The model id of a serialized ONNX ModelProto: the first 16 hex digits of the sha256
    over its top-level fields (graph, weights, opsets, ...) in file order, with the
    metadata_props fields left out. Raises ValueError if the bytes are not a protobuf
    message (for example a truncated file)."""
    digest = hashlib.sha256()
    pos = 0
    n = len(model_bytes)
    fields = 0
    while pos < n:
        start = pos
        tag, pos = _read_varint(model_bytes, pos)
        field, wire = tag >> 3, tag & 7
        if field == 0:
            raise ValueError("field number 0")
        if wire == 0:
            _, pos = _read_varint(model_bytes, pos)
        elif wire == 1:
            pos += 8
        elif wire == 2:
            length, pos = _read_varint(model_bytes, pos)
            pos += length
        elif wire == 5:
            pos += 4
        else:
            raise ValueError(f"unsupported wire type {wire}")
        if pos > n:
            raise ValueError("truncated message")
        if field != _METADATA_PROPS_FIELD:
            digest.update(model_bytes[start:pos])
        fields += 1
    if fields == 0:
        raise ValueError("empty message")
    return digest.hexdigest()[:16]


# ------------------------------------------------------------------ layout contract


def layout_json() -> str:
    """The observation layout as stored in model metadata (JSON list of slot names)."""
    return json.dumps(obs_slot_names())


def action_table_json() -> str:
    """The action table as stored in model metadata: JSON {"a": [9], "w": [9]} per index."""
    table = action_table()
    return json.dumps({"a": table[:, 0].tolist(), "w": table[:, 1].tolist()})


def _check_layout(meta: Mapping[str, str]) -> str | None:
    """None if the metadata's layout and action table equal asvnav.sim.layout's, else why."""
    from asvnav.errors import printable

    try:
        names = json.loads(meta[META["obs_layout"]])
    except (KeyError, ValueError, RecursionError):  # RecursionError: nested too deep
        return "missing or unreadable observation layout"
    if names != obs_slot_names():
        try:
            shown = printable(json.dumps(names)[:200], 120)
        except RecursionError:
            shown = "nested too deep"
        return (
            f"observation layout differs from asvnav.sim.layout "
            f"({len(names) if isinstance(names, list) else '?'} slots: {shown})"
        )
    try:
        table = json.loads(meta[META["action_table"]])
        a = np.asarray(table["a"], dtype=np.float64)
        w = np.asarray(table["w"], dtype=np.float64)
    except (KeyError, ValueError, TypeError, OverflowError, RecursionError):
        return "missing or unreadable action table"
    ref = action_table()
    if a.shape != (N_ACTIONS,) or w.shape != (N_ACTIONS,):
        return f"action table has {a.size} entries, expected {N_ACTIONS}"
    if not (np.allclose(a, ref[:, 0], rtol=0, atol=1e-9) and np.allclose(w, ref[:, 1], atol=1e-9)):
        return f"action table differs from asvnav.sim.layout (a={a.tolist()}, w={w.tolist()})"
    return None


# ------------------------------------------------------------------------ OnnxModel


def session_options() -> ort.SessionOptions:
    """Options of every policy session: 1 intra-op and 1 inter-op thread, no spinning,
    all graph optimizations."""
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.add_session_config_entry("session.inter_op.allow_spinning", "0")
    so.log_severity_level = 3
    return so


class OnnxModel:
    """A validated asvnav ONNX model and its onnxruntime session. Create with `load`."""

    path: Path
    model_id: str
    metadata: dict[str, str]
    algo: str
    default_k: int
    session: ort.InferenceSession

    def __init__(
        self,
        path: Path,
        model_id: str,
        metadata: dict[str, str],
        algo: str,
        default_k: int,
        session: ort.InferenceSession,
    ) -> None:
        self.path = path
        self.model_id = model_id
        self.metadata = metadata
        self.algo = algo
        self.default_k = default_k
        self.session = session

    def __repr__(self) -> str:
        return f"OnnxModel({str(self.path)!r}, algo={self.algo!r}, model_id={self.model_id!r})"

    @property
    def precision(self) -> str:
        """'fp32' or 'int8'."""
        return self.metadata.get(META["precision"], "fp32")

    @classmethod
    def load(cls, path: str | Path) -> OnnxModel:
        """Load and validate an asvnav model; raises ModelError naming the file and problem."""
        path = Path(path)

        def fail(what: str) -> ModelError:
            return ModelError(f"{path}: {what}")

        from asvnav.errors import printable
        from asvnav.paths import FileMissing, FileRefused, read_regular_file

        try:
            data = read_regular_file(path, MAX_MODEL_BYTES)
        except FileMissing:
            raise fail("model file not found") from None
        except FileRefused as exc:
            raise fail(f"model file refused: {exc}") from None
        if not data:
            raise fail("empty file, not an ONNX model")
        try:
            content_id = model_content_hash(data)
        except ValueError as exc:
            raise fail(f"not an ONNX model (corrupt or truncated file: {exc})") from None
        try:
            session = ort.InferenceSession(
                data, sess_options=session_options(), providers=["CPUExecutionProvider"]
            )
        except Exception as exc:  # onnxruntime raises several private exception types
            msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            msg = printable(msg, 300)  # onnxruntime quotes node and graph names of the file
            raise fail(
                f"onnxruntime cannot load it (corrupt or not an ONNX model): {msg}"
            ) from None
        try:
            meta = dict(session.get_modelmeta().custom_metadata_map)
        except (UnicodeDecodeError, RuntimeError, ValueError) as exc:
            raise fail(f"unreadable model metadata ({type(exc).__name__})") from None
        for key, value in meta.items():
            if len(value) > MAX_METADATA_VALUE:
                raise fail(f"metadata entry {key[:60]!r} is longer than {MAX_METADATA_VALUE} "
                           "characters")
        version = meta.get(META["format_version"])
        if version is None:
            raise fail("not an asvnav model (no asvnav metadata; export it with `asvnav export`)")
        try:
            version_int = int(version)
        except ValueError:
            raise fail(f"unreadable model format version {printable(repr(version), 60)}"
                       ) from None
        if version_int not in SUPPORTED_FORMAT_VERSIONS:
            raise fail(
                f"model format version {version_int} is not supported by this asvnav "
                f"(supported: {', '.join(map(str, SUPPORTED_FORMAT_VERSIONS))})"
            )
        stored_id = meta.get(META["model_id"], "")
        if stored_id != content_id:
            raise fail(
                f"content hash {content_id} does not match the recorded model id "
                f"{printable(stored_id, 40) or '(none)'}: the file was modified or is corrupt"
            )
        algo = meta.get(META["algo"], "")
        if algo not in ALGOS:
            raise fail(f"unknown algorithm {printable(repr(algo), 60)} (expected one of "
                       f"{', '.join(ALGOS)})")
        problem = _check_layout(meta)
        if problem:
            raise fail(f"incompatible with this asvnav: {problem}")
        k_text = meta.get(META["default_k"], "32")
        if not (k_text.isascii() and k_text.isdigit() and len(k_text) <= 12):
            raise fail(f"unreadable default K {k_text[:40]!r} (want an integer in 1..{MAX_K})")
        default_k = int(k_text)
        if not 1 <= default_k <= MAX_K:
            raise fail(f"default K must be in 1..{MAX_K}, got {default_k}")
        try:
            inputs = tuple(i.name for i in session.get_inputs())
            outputs = tuple(o.name for o in session.get_outputs())
        except (UnicodeDecodeError, RuntimeError, ValueError) as exc:
            raise fail(f"unreadable graph inputs/outputs ({type(exc).__name__})") from None
        if inputs != GRAPH_INPUTS[algo] or outputs != GRAPH_OUTPUTS[algo]:
            raise fail(
                f"{algo} graph must have inputs {GRAPH_INPUTS[algo]} and outputs "
                f"{GRAPH_OUTPUTS[algo]}, got {printable(inputs, 200)} -> "
                f"{printable(outputs, 200)}"
            )
        model = cls(path, content_id, meta, algo, default_k, session)
        model._test_inference(fail)
        return model

    #: True once `probe` passed: the model gives finite values on realistic observations.
    probed: bool = False

    def _test_inference(self, fail: Any) -> None:
        """Probe the model; raise `fail(why)` if it does not pass."""
        problem = self.probe_problem()
        if problem is not None:
            raise fail(problem)

    def probe_problem(self) -> str | None:
        """Run the graph on the probe set (realistic observations, see
        `asvnav.policies.model_checks.probe_problem`); None and `probed` set if it gives
        finite outputs of the right shapes, else why not."""
        from asvnav.policies.model_checks import probe_problem

        problem = probe_problem(self)
        self.probed = problem is None
        return problem

    def probe(self) -> None:
        """`probe_problem`, raising ModelError naming the file if the model fails it."""
        problem = self.probe_problem()
        if problem is not None:
            raise ModelError(f"{self.path}: {problem}")


def _as_model(model: str | Path | OnnxModel) -> OnnxModel:
    return model if isinstance(model, OnnxModel) else OnnxModel.load(model)


# -------------------------------------------------------------------- adaptive CVaR


_SX = tuple(4 + 3 * k for k in range(N_STATIC))
_VX = tuple(4 + 3 * N_STATIC + 4 * k for k in range(N_DYNAMIC))
_XS = np.array(_SX + _VX)
_RS = np.array(_SX) + 2
_VESSEL_CLEARANCE = 2.0 * VESSEL_RADIUS
#: Up to this batch size the per-row scalar code is faster than numpy.
_SCALAR_ROWS = 2


def _adaptive_cvar_row(row: Sequence[float]) -> float:
    """phi of one observation row (plain floats); same operations as the vectorized path."""
    d = math.inf
    for i in _SX:
        x, y = row[i], row[i + 1]
        if abs(x) < PAD_EPS and abs(y) < PAD_EPS:
            continue
        c = math.sqrt(x * x + y * y) - row[i + 2] - VESSEL_RADIUS
        if c < d:
            d = c
    for i in _VX:
        x, y = row[i], row[i + 1]
        if abs(x) < PAD_EPS and abs(y) < PAD_EPS:
            continue
        c = math.sqrt(x * x + y * y) - _VESSEL_CLEARANCE
        if c < d:
            d = c
    return min(1.0, max(0.0, d / CVAR_DISTANCE))


def adaptive_cvar(obs: np.ndarray) -> np.ndarray:
    """The adaptive CVaR threshold phi = clip(d_min / 10, 0, 1). obs [B, 39] -> float64 [B].

    d_min: smallest clearance, |p| - r - 0.8 for static obstacles and |p| - 1.6 for other
    vessels, over non-padded slots; phi = 1 when nothing is observed."""
    obs = check_obs(obs)
    if obs.shape[0] <= _SCALAR_ROWS:
        return np.array([_adaptive_cvar_row(row) for row in obs.tolist()])
    xs, ys = obs[:, _XS], obs[:, _XS + 1]
    d = np.sqrt(xs * xs + ys * ys)
    d[:, :N_STATIC] -= obs[:, _RS]
    d[:, :N_STATIC] -= VESSEL_RADIUS
    d[:, N_STATIC:] -= _VESSEL_CLEARANCE
    d[(np.abs(xs) < PAD_EPS) & (np.abs(ys) < PAD_EPS)] = np.inf
    return np.clip(d.min(axis=1) / CVAR_DISTANCE, 0.0, 1.0)


# ------------------------------------------------------------------------- runners


class _Buffers:
    """Preallocated float32 inputs/outputs for one batch size, bound to the session."""

    __slots__ = ("obs", "taus", "cvar", "quantiles", "q", "binding", "_keep")

    def __init__(
        self, session: ort.InferenceSession, algo: str, b: int, k: int, grid: bool
    ) -> None:
        self.obs = np.zeros((b, OBS_DIM), np.float32)
        self.q = np.zeros((b, N_ACTIONS), np.float32)
        arrays: dict[str, np.ndarray] = {"obs": self.obs, "q": self.q}
        if algo == "iqn":
            self.taus = np.zeros((b, k), np.float32)
            if grid:  # midpoints (k + 0.5) / K, the same for every decision
                self.taus[:] = (np.arange(k, dtype=np.float32) + 0.5) / k
            self.cvar = np.ones(b, np.float32)
            self.quantiles = np.zeros((b, k, N_ACTIONS), np.float32)
            arrays.update(taus=self.taus, cvar=self.cvar, quantiles=self.quantiles)
        self.binding = session.io_binding()
        values = {name: ort.OrtValue.ortvalue_from_numpy(arr) for name, arr in arrays.items()}
        for name in GRAPH_INPUTS[algo]:
            self.binding.bind_ortvalue_input(name, values[name])
        for name in GRAPH_OUTPUTS[algo]:
            self.binding.bind_ortvalue_output(name, values[name])
        self._keep = values  # the OrtValues must outlive the binding


class _Runner:
    """A model plus its per-batch-size buffers. Swapped as one object by swap_model."""

    _MAX_CACHED = 8

    def __init__(self, model: OnnxModel, k: int, grid: bool = False) -> None:
        if isinstance(k, bool) or not isinstance(k, int) or not 1 <= k <= MAX_K:
            raise ValueError(f"K must be an integer in 1..{MAX_K}, got {k!r}")
        if not model.probed:  # a model built without `load`: probe it before it decides
            model.probe()
        self.model = model
        self.k = k
        self.grid = grid
        self.run = model.session.run_with_iobinding
        self._buffers: dict[int, _Buffers] = {}
        self._one: _One | None = None

    def one(self) -> _One:
        """The single-decision (B = 1) views and scratch arrays, made on first use."""
        one = self._one
        if one is None:
            one = self._one = _One(self.buffers(1), self.k)
        return one

    def buffers(self, b: int) -> _Buffers:
        buf = self._buffers.get(b)
        if buf is None:
            if len(self._buffers) >= self._MAX_CACHED:
                self._buffers.pop(next(iter(self._buffers)))
            buf = self._buffers[b] = _Buffers(
                self.model.session, self.model.algo, b, self.k, self.grid
            )
        return buf


class _One:
    """Views of the B = 1 buffers and scratch arrays for `decide_one`: no allocation, no
    per-call reshaping. The buffers stay bound to the session (the same as `buffers(1)`)."""

    __slots__ = ("buf", "obs", "taus", "q", "cvar", "z", "t", "consts", "half", "scale",
                 "next_key", "next_taus")

    def __init__(self, buf: _Buffers, k: int) -> None:
        self.buf = buf
        self.obs = buf.obs[0]  # float32 [39]
        self.q = buf.q[0]  # float32 [9]
        if hasattr(buf, "taus"):
            self.taus = buf.taus[0]  # float32 [K]
            self.cvar = buf.cvar
        self.z = np.zeros(k, np.uint64)  # the K counters being hashed
        self.t = np.zeros(k, np.uint64)  # scratch of the shifts
        jm = np.array([(j * _J_MULT) & _M64 for j in range(k)], dtype=np.uint64)
        self.consts = [jm] + [np.full(k, c, np.uint64) for c in _SPLITMIX]
        self.half = np.full(k, 0.5, np.float32)
        self.scale = np.full(k, 1.0 / (1 << 24), np.float32)
        #: (seed, key) of the samples drawn ahead by `IQNPolicy.prepare_next`, and them
        self.next_key: tuple[int, tuple[int, int, int]] | None = None
        self.next_taus = np.zeros(k, np.float32)


def _run_and_choose_one(policy: Any, runner: Any, one: _One, marks: list[int] | None
                        ) -> int:
    """Run the model on `one`'s bound inputs and choose (`_choose_one`), with a time mark
    after each of the two when `marks` is given."""
    runner.run(one.buf.binding)
    if marks is not None:
        marks.append(time.perf_counter_ns())
    action = _choose_one(policy, one)
    if marks is not None:
        marks.append(time.perf_counter_ns())
    return action


def _choose_one(policy: Any, one: _One) -> int:
    """The greedy action of one decision from one.q (float32 [9]): the first maximum, as
    numpy's argmax; HOLD_ACTION (counted in `policy.nonfinite_q`) if a Q-value is not
    finite. The observation is finite (`decide_one`'s contract), so only q is checked."""
    q = one.q.tolist()
    if not math.isfinite(sum(q)):  # a NaN or an inf makes the sum so; check exactly
        if not all(map(math.isfinite, q)):
            n = policy.nonfinite_q = policy.nonfinite_q + 1
            if n & (n - 1) == 0:  # passing 1, 2, 4, 8, ...: as `_decide` logs
                log.warning("%s: 1 decision(s) held (action %d): the model gave non-finite "
                            "Q-values; %d so far", policy.name, HOLD_ACTION, n)
            return HOLD_ACTION
    best = 0
    top = q[0]
    for i in range(1, N_ACTIONS):
        if q[i] > top:
            best, top = i, q[i]
    return best


def _fast_check_obs(obs: Any) -> np.ndarray:
    """`check_obs` with a shortcut for the common case, a float64 [B, 39] array, B >= 1."""
    if not (
        isinstance(obs, np.ndarray)
        and obs.dtype == np.float64
        and obs.ndim == 2
        and obs.shape[1] == OBS_DIM
    ):
        obs = check_obs(obs)
    if obs.shape[0] == 0:
        raise ValueError("observations must have at least one row (B >= 1)")
    return obs


def _decide(policy: Any, buf: _Buffers) -> np.ndarray:
    """Greedy actions int64 [B] from buf.q [B, 9]; HOLD_ACTION in every row whose float32
    observation (NaN, infinite, or beyond float32's range before the cast) or whose Q-values
    are not finite. Such rows are counted in `policy.nonfinite_obs` / `policy.nonfinite_q`."""
    actions = buf.q.argmax(axis=1)
    if len(actions) <= _SCALAR_ROWS:  # plain sums: a NaN or an inf anywhere makes them so
        ok = math.isfinite(sum(buf.q.ravel().tolist()) + sum(buf.obs.ravel().tolist()))
    else:
        ok = bool(np.isfinite(buf.q).all() and np.isfinite(buf.obs).all())
    if not ok:  # (a sum can also overflow: the exact check below finds nothing then)
        bad_obs = ~np.isfinite(buf.obs).all(axis=1)
        bad_q = ~np.isfinite(buf.q).all(axis=1) & ~bad_obs
        actions[bad_obs | bad_q] = HOLD_ACTION
        for attr, rows in (("nonfinite_obs", bad_obs), ("nonfinite_q", bad_q)):
            n = int(rows.sum())
            if n:
                total = getattr(policy, attr) + n
                setattr(policy, attr, total)
                if total.bit_length() != (total - n).bit_length():  # passing 1, 2, 4, 8, ...
                    log.warning("%s: %d decision(s) held (action %d): %s; %d so far",
                                policy.name, n, HOLD_ACTION,
                                "non-finite observation" if attr == "nonfinite_obs"
                                else "the model gave non-finite Q-values", total)
    return actions


def _parse_risk(risk: str | float) -> float | None:
    """None for adaptive, else the fixed phi in (0, 1]."""
    if isinstance(risk, str):
        if risk == "adaptive":
            return None
        if risk == "greedy":
            return 1.0
        try:
            risk = float(risk)
        except ValueError:
            raise ValueError(
                f"risk must be 'greedy', 'adaptive' or a CVaR threshold in (0, 1], got {risk!r}"
            ) from None
    phi = float(risk)
    if not (0.0 < phi <= 1.0) or math.isnan(phi):
        raise ValueError(f"CVaR threshold must be in (0, 1], got {phi}")
    return phi


_M64 = 0xFFFFFFFFFFFFFFFF
_J_MULT = 0xD1B54A32D192ED03
_J_CACHE: dict[int, np.ndarray] = {}


def _splitmix64_int(x: int) -> int:
    """The splitmix64 finalizer on one Python int (mod 2^64)."""
    x = (x + 0x9E3779B97F4A7C15) & _M64
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _M64
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _M64
    return x ^ (x >> 31)


def _splitmix64(x: np.ndarray) -> np.ndarray:
    """The splitmix64 finalizer, elementwise on uint64 (wrapping arithmetic), in place."""
    x += np.uint64(0x9E3779B97F4A7C15)
    x ^= x >> np.uint64(30)
    x *= np.uint64(0xBF58476D1CE4E5B9)
    x ^= x >> np.uint64(27)
    x *= np.uint64(0x94D049BB133111EB)
    x ^= x >> np.uint64(31)
    return x


def keyed_uniform(seed: int, keys: np.ndarray, k: int) -> np.ndarray:
    """Counter-based U(0, 1) samples: float32 [B, k], a pure function of (seed, key row, j).

    keys: int [B, m], e.g. (episode index, vessel id, step). The same seed and keys give the
    same samples whatever the batch they are drawn in, in this process or in a vessel
    process, which is what makes a distributed run reproduce an in-process one exactly.
    """
    keys = np.asarray(keys, dtype=np.int64)
    if keys.ndim != 2:
        raise ValueError(f"keys must have shape [B, m], got {keys.shape}")
    h0 = _splitmix64_int(seed & _M64)
    rows = [h0] * keys.shape[0]
    for b, key in enumerate(keys.tolist()):  # per-row hashing on Python ints: cheap at small B
        h = h0
        for v in key:
            h = _splitmix64_int(h ^ (v & _M64))
        rows[b] = h
    jm = _J_CACHE.get(k)
    if jm is None:
        jm = _J_CACHE[k] = np.array([(j * _J_MULT) & _M64 for j in range(k)], dtype=np.uint64)
    z = np.array(rows, dtype=np.uint64)[:, None] ^ jm[None, :]
    with np.errstate(over="ignore"):
        _splitmix64(z)
    # 24 random bits -> a float32 in (0, 1), exactly representable, never 0 or 1
    out = (z >> np.uint64(40)).astype(np.float32)
    out += np.float32(0.5)
    out *= np.float32(1.0 / (1 << 24))
    return out


#: splitmix64's constants and shifts, and the float32 steps of `keyed_uniform`.
_SPLITMIX = (0x9E3779B97F4A7C15, 0xBF58476D1CE4E5B9, 0x94D049BB133111EB, 30, 27, 31, 40)


def keyed_uniform_one(seed: int, key: tuple[int, int, int], one: _One,
                      out: np.ndarray | None = None) -> None:
    """`keyed_uniform(seed, [key], K)[0]` written into `out` (float32 [K], default
    one.taus) in place: the same integer and float32 operations in the same order, on
    preallocated arrays (a ufunc with a numpy scalar operand costs more than with an
    array)."""
    h = _splitmix64_int(seed & _M64)
    for v in key:
        h = _splitmix64_int(h ^ (v & _M64))
    z, t, c = one.z, one.t, one.consts
    np.bitwise_xor(c[0], h, out=z)  # c[0]: j * _J_MULT (mod 2**64), j = 0..K-1
    np.add(z, c[1], out=z)  # uint64 array arithmetic wraps, without a warning
    np.right_shift(z, c[4], out=t)
    np.bitwise_xor(z, t, out=z)
    np.multiply(z, c[2], out=z)
    np.right_shift(z, c[5], out=t)
    np.bitwise_xor(z, t, out=z)
    np.multiply(z, c[3], out=z)
    np.right_shift(z, c[6], out=t)
    np.bitwise_xor(z, t, out=z)
    np.right_shift(z, c[7], out=t)
    taus = one.taus if out is None else out
    np.copyto(taus, t, casting="unsafe")  # < 2**24: exact in float32
    np.add(taus, one.half, out=taus)
    np.multiply(taus, one.scale, out=taus)


class IQNPolicy:
    """IQN policy on an ONNX model: greedy (phi = 1), fixed CVaR phi, or adaptive CVaR.

    Quantile samples: `taus="grid"` uses the midpoints (k + 0.5)/K; `taus="random"` draws
    U(0, 1) from a generator seeded with `seed` in `act`, or, in `act_keyed`, from a
    counter-based generator keyed by (seed, episode, vessel id, step) (see `keyed_uniform`).

    Not thread-safe: one policy per decision loop. `act` reuses preallocated buffers.
    """

    #: Decisions held (HOLD_ACTION) because the observation or the Q-values were not finite.
    nonfinite_obs = 0
    nonfinite_q = 0

    def __init__(
        self,
        model: str | Path | OnnxModel,
        risk: str | float = "greedy",
        taus: str = "random",
        K: int | None = None,
        seed: int = 0,
    ) -> None:
        self._phi = _parse_risk(risk)
        self.risk: str | float = risk if isinstance(risk, str) else float(risk)
        self.name = "adaptive-iqn" if self._phi is None else "iqn"
        if taus not in ("random", "grid"):
            raise ValueError(f"taus must be 'random' or 'grid', got {taus!r}")
        self.taus_mode = taus
        if K is not None and (int(K) != K or K < 1):
            raise ValueError(f"K must be a positive integer, got {K!r}")
        self._k_arg = None if K is None else int(K)
        self.seed = seed
        self._rng = np.random.default_rng(seed)
        m = _as_model(model)
        self._check_algo(m)
        self._runner = self._make_runner(m)

    @staticmethod
    def _check_algo(model: OnnxModel) -> None:
        if model.algo != "iqn":
            raise ModelError(f"{model.path}: an IQN policy needs an iqn model, got {model.algo}")

    def _make_runner(self, model: OnnxModel) -> _Runner:
        return _Runner(model, self._k_arg or model.default_k, grid=self.taus_mode == "grid")

    @property
    def model(self) -> OnnxModel:
        """The model deciding now."""
        return self._runner.model

    @property
    def model_id(self) -> str:
        """Id (content hash) of the model deciding now."""
        return self._runner.model.model_id

    @property
    def K(self) -> int:
        """Number of quantile samples per decision."""
        return self._runner.k

    @property
    def stochastic(self) -> bool:
        """Whether decisions depend on the seed (random quantile samples)."""
        return self.taus_mode == "random"

    def swap_model(self, new: OnnxModel) -> None:
        """Replace the model between decisions (same algorithm required)."""
        self._check_algo(new)
        self._runner = self._make_runner(new)  # one assignment: atomic for the next act()
        log.info("swapped IQN model to %s (%s)", new.model_id, new.path)

    def _run(self, obs: np.ndarray, keys: np.ndarray | None = None) -> _Buffers:
        runner = self._runner
        obs = _fast_check_obs(obs)
        buf = runner.buffers(obs.shape[0])
        np.copyto(buf.obs, obs, casting="same_kind")
        if not runner.grid:
            if keys is None:
                self._rng.random(out=buf.taus, dtype=np.float32)
            else:
                if len(keys) != len(obs):
                    raise ValueError(f"need one key row per observation: {len(keys)} keys "
                                     f"for {len(obs)} observations")
                buf.taus[:] = keyed_uniform(self.seed, keys, runner.k)
        if self._phi is None:
            if len(obs) == 1:
                buf.cvar[0] = _adaptive_cvar_row(obs[0].tolist())
            else:
                buf.cvar[:] = adaptive_cvar(obs)
        else:
            buf.cvar.fill(self._phi)
        runner.run(buf.binding)
        return buf

    def act(self, obs: np.ndarray) -> np.ndarray:
        """obs float [B, 39] -> int64 [B] actions (argmax of the mean over quantiles)."""
        return _decide(self, self._run(obs))

    def act_keyed(self, obs: np.ndarray, keys: np.ndarray) -> np.ndarray:
        """Like `act`, with samples keyed by `keys` int [B, 3] (episode, vessel id, step)."""
        return _decide(self, self._run(obs, keys))

    #: The stages of `decide_one`, in order (one mark each when marks are taken).
    ONE_STAGES = ("obs", "taus", "phi", "onnx", "choice")

    def decide_one(self, obs: np.ndarray, row: Sequence[float], key: tuple[int, int, int],
                   marks: list[int] | None = None) -> int:
        """One keyed decision: the action `act_keyed(obs[None], [key])[0]` would give.

        obs: float64 [39], finite and within float32's range (a vessel checks that first);
        row: the same 39 values as Python floats; key: (episode, vessel id, step). If
        `marks` is a list, `time.perf_counter_ns()` is appended after each of
        `ONE_STAGES`. Q-values that are not finite give HOLD_ACTION (counted in
        `nonfinite_q`), as in `act_keyed`.
        """
        runner = self._runner
        one = runner.one()
        np.copyto(one.obs, obs, casting="same_kind")
        if marks is not None:
            marks.append(time.perf_counter_ns())
        if not runner.grid:
            if one.next_key is not None and one.next_key == (self.seed, key):
                np.copyto(one.taus, one.next_taus)  # drawn ahead, between two decisions
            else:
                keyed_uniform_one(self.seed, key, one)
            one.next_key = None
        if marks is not None:
            marks.append(time.perf_counter_ns())
        if self._phi is None:
            one.cvar[0] = _adaptive_cvar_row(row)
        else:
            one.cvar[0] = self._phi
        if marks is not None:
            marks.append(time.perf_counter_ns())
        return _run_and_choose_one(self, runner, one, marks)

    @property
    def q_one(self) -> np.ndarray:
        """float32 [9]: the (CVaR) values of the latest `decide_one` (a reused buffer)."""
        return self._runner.one().q

    def prepare_next(self, key: tuple[int, int, int]) -> None:
        """Draw the quantile samples of a likely next `decide_one` (key: episode, vessel
        id, step) now, between decisions: a `decide_one` with this key (and the same seed)
        then takes them instead of drawing them; any other key draws its own. A vessel
        calls it after sending an action, with the next step."""
        runner = self._runner
        if runner.grid:
            return
        one = runner.one()
        keyed_uniform_one(self.seed, key, one, one.next_taus)
        one.next_key = (self.seed, key)

    def act_scores(self, obs: np.ndarray, keys: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
        """(actions int64 [B], q float32 [B, 9]): `act` (or `act_keyed`) with the
        (CVaR) values it chose by; q is a view of a buffer reused by the next call."""
        buf = self._run(obs, keys)
        return _decide(self, buf), buf.q

    def act_with_info(self, obs: np.ndarray, keys: np.ndarray | None = None,
                      ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Like `act` (or `act_keyed` with keys), plus quantiles [B,K,9], q [B,9], cvar [B],
        taus [B,K] (float32)."""
        buf = self._run(obs, keys)
        actions = _decide(self, buf)
        info = {
            "quantiles": buf.quantiles.copy(),
            "q": buf.q.copy(),
            "cvar": buf.cvar.copy(),
            "taus": buf.taus.copy(),
        }
        return actions, info


class DQNPolicy:
    """DQN policy on an ONNX model: argmax of Q. Not thread-safe."""

    name = "dqn"
    #: Decisions held (HOLD_ACTION) because the observation or the Q-values were not finite.
    nonfinite_obs = 0
    nonfinite_q = 0

    def __init__(self, model: str | Path | OnnxModel, seed: int | None = None) -> None:
        """`seed` is accepted for a uniform policy interface; a DQN decision is deterministic."""
        m = _as_model(model)
        self._check_algo(m)
        self._runner = _Runner(m, 1)

    @staticmethod
    def _check_algo(model: OnnxModel) -> None:
        if model.algo != "dqn":
            raise ModelError(f"{model.path}: a DQN policy needs a dqn model, got {model.algo}")

    @property
    def model(self) -> OnnxModel:
        """The model deciding now."""
        return self._runner.model

    @property
    def model_id(self) -> str:
        """Id (content hash) of the model deciding now."""
        return self._runner.model.model_id

    def swap_model(self, new: OnnxModel) -> None:
        """Replace the model between decisions (same algorithm required)."""
        self._check_algo(new)
        self._runner = _Runner(new, 1)
        log.info("swapped DQN model to %s (%s)", new.model_id, new.path)

    def _run(self, obs: np.ndarray) -> _Buffers:
        runner = self._runner
        obs = _fast_check_obs(obs)
        buf = runner.buffers(obs.shape[0])
        np.copyto(buf.obs, obs, casting="same_kind")
        runner.run(buf.binding)
        return buf

    def act(self, obs: np.ndarray) -> np.ndarray:
        """obs float [B, 39] -> int64 [B] actions (argmax of Q)."""
        return _decide(self, self._run(obs))

    #: The stages of `decide_one`, in order.
    ONE_STAGES = ("obs", "onnx", "choice")

    def decide_one(self, obs: np.ndarray, row: Sequence[float], key: tuple[int, int, int],
                   marks: list[int] | None = None) -> int:
        """One decision: the action `act(obs[None])[0]` would give (see
        `IQNPolicy.decide_one`; row and key are not used)."""
        runner = self._runner
        one = runner.one()
        np.copyto(one.obs, obs, casting="same_kind")
        if marks is not None:
            marks.append(time.perf_counter_ns())
        return _run_and_choose_one(self, runner, one, marks)

    @property
    def q_one(self) -> np.ndarray:
        """float32 [9]: the Q-values of the latest `decide_one` (a reused buffer)."""
        return self._runner.one().q

    def act_scores(self, obs: np.ndarray, keys: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
        """(actions int64 [B], q float32 [B, 9]); keys are ignored (a DQN decision is
        deterministic); q is a view of a buffer reused by the next call."""
        buf = self._run(obs)
        return _decide(self, buf), buf.q

    def act_with_info(self, obs: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Like `act`, plus q [B, 9] (float32)."""
        buf = self._run(obs)
        return _decide(self, buf), {"q": buf.q.copy()}


# ------------------------------------------------------------------------ factories


def _default_model(algo: str) -> Path:
    path = DEFAULT_MODELS[algo]
    if not path.is_file():
        ref = "IQN" if algo == "iqn" else "DQN"
        raise ModelError(
            f"no {algo} model given and the default model {path} is missing; get one with "
            f"`asvnav import-reference <reference>/pretrained/{ref} --out {path}`, or "
            f"`asvnav train` followed by `asvnav export <checkpoint> --out {path}`"
        )
    return path


def make_iqn(model: str | Path | OnnxModel | None = None, **kw: Any) -> IQNPolicy:
    """IQN policy (risk="greedy" unless given); model defaults to the shipped iqn.onnx."""
    return IQNPolicy(model if model is not None else _default_model("iqn"), **kw)


def make_adaptive_iqn(model: str | Path | OnnxModel | None = None, **kw: Any) -> IQNPolicy:
    """Adaptive-CVaR IQN policy; model defaults to the shipped iqn.onnx."""
    if kw.setdefault("risk", "adaptive") != "adaptive":
        raise ValueError(f"adaptive-iqn always uses risk='adaptive', got risk={kw['risk']!r}")
    return IQNPolicy(model if model is not None else _default_model("iqn"), **kw)


def make_dqn(model: str | Path | OnnxModel | None = None, **kw: Any) -> DQNPolicy:
    """DQN policy; model defaults to the shipped dqn.onnx."""
    return DQNPolicy(model if model is not None else _default_model("dqn"), **kw)
