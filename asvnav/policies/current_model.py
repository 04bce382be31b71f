"""A learned current predictor for the safety layer (numpy only, no torch).

From a vessel's own history of current samples it predicts the current field around the
vessel, on a grid in its ego frame. The input is the last `history` samples, newest first,
each (x, y, u, v): the position where the sample was measured relative to the vessel now,
and the current measured there, both in the ego frame (x ahead, y to port), plus a 0/1 mask
of the samples held. The output is the current (u, v) at the grid points
(g0 + i * spacing, g0 + j * spacing), i, j in [0, size), g0 = -(size - 1) / 2 * spacing.

The network is a two-hidden-layer ReLU MLP. Its file is an uncompressed `.npz` with arrays
w0, b0, w1, b1, w2, b2 (float32) and `meta`, a JSON text with the format version and the
input and grid constants; `asvnav train-current` writes it (asvnav.training.current_model).
A file is hostile until checked: its size, its zip members, every array's shape and dtype,
and finite values are checked before it is used.
"""

from __future__ import annotations

import io
import json
import math
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from asvnav.errors import UserError, printable
from asvnav.paths import FileRefused, read_regular_file

#: Format version of a predictor file.
FORMAT = 1
#: Largest predictor file (bytes), and largest uncompressed size of its members.
MAX_BYTES = 16_000_000
#: Largest magnitude of a weight or bias: trained ones are of order 1; with the layer's
#: bounded inputs this keeps every float32 product finite.
MAX_WEIGHT = 1e4
#: Layer arrays of the file.
LAYERS = ("w0", "b0", "w1", "b1", "w2", "b2")
#: File name of the shipped predictor.
SHIPPED_NAME = "current-grid.npz"


def shipped_current_model() -> Path:
    """The shipped predictor: in models/ of the source tree, else where installing a wheel
    put the models (asvnav/_models)."""
    source = Path(__file__).resolve().parents[2] / "models" / SHIPPED_NAME
    installed = Path(__file__).resolve().parents[1] / "_models" / SHIPPED_NAME
    return source if source.is_file() or not installed.is_file() else installed


#: The shipped predictor's path (at import).
DEFAULT_PATH = shipped_current_model()


class CurrentModelError(UserError):
    """A current-predictor file that cannot be used; the message names the file."""


@dataclass(frozen=True)
class GridSpec:
    """Input history length, grid size and spacing (m), and input scales."""

    history: int
    size: int
    spacing: float
    pos_scale: float
    cur_scale: float

    @property
    def g0(self) -> float:
        """Ego-frame coordinate of the first grid line (m)."""
        return -(self.size - 1) / 2 * self.spacing

    def points(self) -> np.ndarray:
        """Grid points [size * size, 2] in the ego frame, index i * size + j -> (x_i, y_j)."""
        g = self.g0 + np.arange(self.size) * self.spacing
        return np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)


class CurrentPredictor:
    """history features -> current grid. `predict(x)`: x float [B, history, 4] (newest
    first, (x, y, u, v) in the ego frame), mask float [B, history] -> float64 [B, size,
    size, 2] (m/s), computed in float32."""

    def __init__(self, spec: GridSpec, weights: dict[str, np.ndarray],
                 meta: dict[str, Any] | None = None) -> None:
        self.spec = spec
        self.meta = dict(meta or {})
        w = {k: np.asarray(weights[k], dtype=np.float64) for k in LAYERS}
        n_in = 5 * spec.history
        n_out = 2 * spec.size * spec.size
        h0, h1 = w["w0"].shape[1] if w["w0"].ndim == 2 else -1, w["w1"].shape[-1]
        want = {"w0": (n_in, h0), "b0": (h0,), "w1": (h0, h1), "b1": (h1,),
                "w2": (h1, n_out), "b2": (n_out,)}
        for k, shape in want.items():
            if w[k].shape != shape:
                raise ValueError(f"array {k} has shape {w[k].shape}, expected {shape}")
            if not np.isfinite(w[k]).all():
                raise ValueError(f"array {k} has non-finite values")
            if w[k].size and np.abs(w[k]).max() > MAX_WEIGHT:
                raise ValueError(f"array {k} has values beyond +-{MAX_WEIGHT:g}")
        self._w = w
        scale = np.tile([spec.pos_scale, spec.pos_scale, spec.cur_scale, spec.cur_scale],
                        spec.history)
        f32 = np.float32
        # [n_in + 1, H0] and [H0 + 1, H1]: the input scales folded in, the bias last
        self._w0e = np.concatenate([w["w0"][:4 * spec.history] / scale[:, None],
                                    w["w0"][4 * spec.history:], w["b0"][None]]).astype(f32)
        self._w1e = np.concatenate([w["w1"], w["b1"][None]]).astype(f32)
        self._w2 = np.ascontiguousarray(w["w2"] * spec.cur_scale, f32)
        self._b2 = (w["b2"] * spec.cur_scale).astype(f32)
        self._w2g: tuple[np.ndarray, np.ndarray] | None = None

    def hidden(self, x: np.ndarray, mask: np.ndarray,
               scratch: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
               ) -> np.ndarray:
        """x [B, history, 4], mask [B, history] -> the last hidden layer, float32 [B, H]
        (after its ReLU): `predict` is hidden @ w2 + b2, and the safety layer computes
        only the grid points it reads from it (`out_weights`). With `scratch` (from
        `scratch(B)`) the buffers are reused and the result is its last array."""
        B = len(x)
        n = 4 * self.spec.history
        inp, z0, z1 = scratch if scratch is not None else self.scratch(B)
        # in float32, the weights' own precision: at B = 1 the products are bound by
        # reading the weights, so half the bytes is about half the time. The input scales
        # are folded into the first layer's weights, and each layer's bias is the row of
        # a constant 1 input, so that a layer is one product and one ReLU
        inp[:, :n] = x.reshape(B, n)
        inp[:, n:-1] = mask
        np.matmul(inp, self._w0e, out=z0[:, :-1])
        np.maximum(z0, 0.0, out=z0)
        np.matmul(z0, self._w1e, out=z1)
        np.maximum(z1, 0.0, out=z1)
        return z1

    def scratch(self, B: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Buffers for `hidden` of B rows: float32 input [B, 5 * history + 1], first
        hidden layer [B, H0 + 1] (the last columns a constant 1) and second [B, H1]."""
        inp = np.ones((B, self._w0e.shape[0]), dtype=np.float32)
        z0 = np.ones((B, self._w1e.shape[0]), dtype=np.float32)
        return inp, z0, np.empty((B, self._w1e.shape[1]), dtype=np.float32)

    def out_weights(self) -> tuple[np.ndarray, np.ndarray]:
        """The output layer per grid point: (float32 [size, size, 2, H] weights, float64
        [size, size, 2] biases), so that grid[i, j, c] = w[i, j, c] . hidden + b[i, j, c]
        (m/s)."""
        if self._w2g is None:
            G = self.spec.size
            H = self._w2.shape[0]
            self._w2g = (np.ascontiguousarray(self._w2.T.reshape(G, G, 2, H)),
                         self._b2.astype(np.float64).reshape(G, G, 2))
        return self._w2g

    def predict(self, x: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """x [B, history, 4], mask [B, history] -> grid [B, size, size, 2] (m/s)."""
        out = self.hidden(x, mask) @ self._w2
        out += self._b2
        return out.astype(np.float64).reshape(len(x), self.spec.size, self.spec.size, 2)

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the predictor file (see the module docstring)."""
        meta = dict(self.meta, format=FORMAT, history=self.spec.history,
                    size=self.spec.size, spacing=self.spec.spacing,
                    pos_scale=self.spec.pos_scale, cur_scale=self.spec.cur_scale)
        buf = io.BytesIO()
        arrays: dict[str, Any] = {k: self._w[k].astype(np.float32) for k in LAYERS}
        arrays["meta"] = np.array(json.dumps(meta, sort_keys=True))
        np.savez(buf, **arrays)
        from asvnav.paths import write_bytes_atomic
        write_bytes_atomic(path, buf.getvalue())


def _number(meta: dict[str, Any], key: str, lo: float, hi: float, integer: bool) -> Any:
    v: Any = meta.get(key)
    ok = (isinstance(v, int) and not isinstance(v, bool)) if integer else (
        isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v))
    if not ok or not lo <= v <= hi:
        kind = "an integer" if integer else "a number"
        raise ValueError(f"meta {key!r} must be {kind} in [{lo}, {hi}], got {v!r}")
    return int(v) if integer else float(v)


def load_current_model(path: str | os.PathLike[str] | None = None) -> CurrentPredictor:
    """Read and check a predictor file (default: the shipped one). Raises
    CurrentModelError with a one-line reason."""
    p = Path(path) if path is not None else DEFAULT_PATH
    try:
        raw = read_regular_file(p, MAX_BYTES)
    except FileRefused as exc:
        raise CurrentModelError(f"{p}: {exc}") from None
    try:
        with zipfile.ZipFile(io.BytesIO(raw)) as zf:
            infos = zf.infolist()
            names = sorted(i.filename for i in infos)
            want = sorted(f"{k}.npy" for k in (*LAYERS, "meta"))
            if names != want:
                raise ValueError(f"members {names[:10]} are not {want}")
            if sum(i.file_size for i in infos) > MAX_BYTES:
                raise ValueError(f"more than {MAX_BYTES:,} bytes uncompressed")
        with np.load(io.BytesIO(raw), allow_pickle=False) as npz:
            arrays = {k: npz[k] for k in (*LAYERS, "meta")}
        if arrays["meta"].shape != () or arrays["meta"].dtype.kind != "U":
            raise ValueError("meta is not one text")
        meta = json.loads(str(arrays["meta"]))
        if not isinstance(meta, dict):
            raise ValueError("meta is not a JSON object")
        if meta.get("format") != FORMAT:
            raise ValueError(f"format {meta.get('format')!r} is not {FORMAT}")
        spec = GridSpec(history=_number(meta, "history", 1, 64, True),
                        size=_number(meta, "size", 2, 64, True),
                        spacing=_number(meta, "spacing", 0.05, 20.0, False),
                        pos_scale=_number(meta, "pos_scale", 1e-3, 1e3, False),
                        cur_scale=_number(meta, "cur_scale", 1e-3, 1e3, False))
        for k in LAYERS:
            if arrays[k].dtype != np.float32:
                raise ValueError(f"array {k} is {arrays[k].dtype}, not float32")
        return CurrentPredictor(spec, {k: arrays[k] for k in LAYERS}, meta)
    except CurrentModelError:
        raise
    except (ValueError, KeyError, OSError, EOFError, zipfile.BadZipFile, TypeError,
            IndexError, RecursionError, MemoryError, NotImplementedError) as exc:
        msg = printable(str(exc).splitlines()[0], 200) if str(exc) else type(exc).__name__
        raise CurrentModelError(f"{p}: not a current-predictor file: {msg}") from None
