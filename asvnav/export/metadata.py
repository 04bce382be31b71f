"""Metadata of asvnav ONNX models: what is written into metadata_props, and the model id.

The keys and the model-id rule are defined next to their reader, in
`asvnav.policies.learned` (`META`, `model_content_hash`); this module builds the values
and stamps them into an `onnx.ModelProto`, together with the ModelProto fields:
producer_name "asvnav" and producer_version asvnav's version, model_version the training
step (0 when unknown), and a doc string on every graph input and output. Those fields are
part of the model id; the versions of torch and of the exporter go into metadata_props
(`TORCH_VERSION_KEY`, `EXPORTER_KEY`), which is not.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
from typing import Any

import onnx

from asvnav import __version__
from asvnav.policies.learned import (
    ALGOS,
    META,
    MODEL_FORMAT_VERSION,
    action_table_json,
    layout_json,
    model_content_hash,
)

#: Default number of quantile samples K recorded in IQN models.
DEFAULT_K = 32

#: metadata_props key: the torch version that built the graph ("" if torch is absent).
TORCH_VERSION_KEY = "asvnav.torch_version"
#: metadata_props key: which torch exporter built the graph.
EXPORTER_KEY = "asvnav.exporter"
#: The exporter asvnav uses (see asvnav.export.onnx_export.to_onnx for why this one).
EXPORTER = "torch.onnx.export(dynamo=False)"

#: Doc strings of the graph inputs and outputs, per name (shapes: B decisions, K samples).
GRAPH_DOCS: dict[str, str] = {
    "obs": "float32 [B, 39]: observations in the layout of metadata asvnav.obs_layout "
           "(ego frame, m and m/s)",
    "taus": "float32 [B, K]: quantile fractions in (0, 1), scaled by cvar inside the graph",
    "cvar": "float32 [B]: CVaR threshold phi in (0, 1]; 1 is risk-neutral",
    "quantiles": "float32 [B, K, 9]: return quantiles per sampled fraction and action",
    "q": "float32 [B, 9]: action values (IQN: mean of the quantiles over K); the greedy "
         "action is the argmax, actions as in metadata asvnav.action_table",
}


def _torch_version() -> str:
    from importlib import metadata

    try:
        return metadata.version("torch")
    except metadata.PackageNotFoundError:
        return ""


def _json_value(value: Any) -> str:
    """Numbers and None as JSON text ("123", "0.95", "null")."""
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"metadata value must be finite, got {value}")
    return json.dumps(value)


def build_metadata(
    algo: str,
    *,
    source: str,
    opset: int,
    precision: str = "fp32",
    default_k: int = DEFAULT_K,
    run_id: str | None = None,
    config_hash: str | None = None,
    step: int | None = None,
    eval_success_rate: float | None = None,
    created: str | None = None,
    extra: dict[str, str] | None = None,
) -> dict[str, str]:
    """All metadata_props of a model except the model id (added by `stamp`)."""
    if algo not in ALGOS:
        raise ValueError(f"unknown algorithm {algo!r}")
    if precision not in ("fp32", "int8"):
        raise ValueError(f"precision must be fp32 or int8, got {precision!r}")
    if default_k < 1:
        raise ValueError(f"default K must be positive, got {default_k}")
    meta = {
        META["format_version"]: str(MODEL_FORMAT_VERSION),
        META["asvnav_version"]: __version__,
        META["algo"]: algo,
        META["obs_layout"]: layout_json(),
        META["action_table"]: action_table_json(),
        META["default_k"]: str(int(default_k)),
        META["run_id"]: run_id or "",
        META["config_hash"]: config_hash or "",
        META["step"]: _json_value(None if step is None else int(step)),
        META["eval_success_rate"]: _json_value(
            None if eval_success_rate is None else float(eval_success_rate)
        ),
        META["created"]: created
        or _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds").replace("+00:00", "Z"),
        META["source"]: source,
        META["opset"]: str(int(opset)),
        META["precision"]: precision,
        TORCH_VERSION_KEY: _torch_version(),
        EXPORTER_KEY: EXPORTER,
    }
    for key, value in (extra or {}).items():
        if key in meta or key == META["model_id"]:
            raise ValueError(f"extra metadata key {key!r} clashes with a standard key")
        meta[key] = str(value)
    return meta


def describe(model: onnx.ModelProto, step: int | None = None) -> None:
    """Set the ModelProto fields asvnav fills in (see the module docstring), in place."""
    model.producer_name = "asvnav"
    model.producer_version = __version__
    model.model_version = max(0, int(step or 0))
    for value in (*model.graph.input, *model.graph.output):
        if value.name in GRAPH_DOCS:
            value.doc_string = GRAPH_DOCS[value.name]


def stamp(model: onnx.ModelProto, meta: dict[str, str]) -> tuple[bytes, str]:
    """Fill in the producer, model version and graph doc strings (`describe`), replace the
    model's metadata_props with `meta` plus the model id; returns the serialized model and
    its id. The id hashes everything but metadata_props."""
    try:  # model_version: the recorded step if it is one (stamp also takes foreign metadata)
        step = json.loads(meta.get(META["step"], "null"))
    except (ValueError, RecursionError):  # RecursionError: nested too deep
        step = None
    ok = isinstance(step, int) and not isinstance(step, bool) and 0 <= step < 2**63
    describe(model, step if ok else None)
    del model.metadata_props[:]
    onnx.helper.set_model_props(model, meta)
    model_id = model_content_hash(model.SerializeToString())
    onnx.helper.set_model_props(model, {**meta, META["model_id"]: model_id})
    data = model.SerializeToString()
    if model_content_hash(data) != model_id:  # serialization must not touch other fields
        raise RuntimeError("model id changed when the metadata was added")
    return data, model_id


def parse_metadata_value(key: str, value: str) -> Any:
    """Decode a metadata value for display: JSON-valued keys become Python objects."""
    if key in (META["obs_layout"], META["action_table"], META["step"], META["eval_success_rate"]):
        try:
            return json.loads(value)
        except (ValueError, RecursionError):
            return value
    return value
