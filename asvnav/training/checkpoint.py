"""The asvnav training checkpoint: what the trainer saves and `asvnav export` reads.

A checkpoint is one `torch.save`d dict:

| key                 | type                 | meaning                                        |
|---------------------|----------------------|------------------------------------------------|
| `format`            | str                  | always "asvnav-checkpoint"                     |
| `version`           | int                  | format version, `CHECKPOINT_VERSION` (1)       |
| `algo`              | str                  | "iqn" or "dqn"                                 |
| `model`             | state_dict           | the online network (`asvnav.training.networks`) |
| `net_params`        | dict[str, int]       | network constructor parameters                 |
| `run_id`            | str                  | training run id                                |
| `config`            | dict                 | the training configuration (JSON-like)         |
| `config_hash`       | str                  | `compute_config_hash(config)` unless given |
| `step`              | int                  | environment steps trained                      |
| `eval_success_rate` | float or None        | last evaluation's success rate                 |

The trainer adds its own keys (`target_model`, `optimizer`, counters, rng states); they are
kept as they are. Files are read with `torch.load(weights_only=True)`, so every value must
be a tensor or a plain container/scalar (store numpy rng states as lists or tensors), unless
the caller passes `trusted=True`.
"""

from __future__ import annotations

import hashlib
import json
import math
import pickle
import warnings
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from asvnav.errors import UserError, printable
from asvnav.paths import atomic_path
from asvnav.training.networks import (
    ALGOS,
    DEFAULT_NET_PARAMS,
    DQN,
    IQN,
    build_network,
    check_net_params,
    detect_algo,
)

#: Largest checkpoint file read (the paper's networks with optimizer state: a few MB).
MAX_CHECKPOINT_BYTES = 1 << 30
CHECKPOINT_FORMAT = "asvnav-checkpoint"
CHECKPOINT_VERSION = 1
SUPPORTED_VERSIONS = (1,)

#: Required keys and their accepted types.
REQUIRED_KEYS: dict[str, tuple[type, ...]] = {
    "format": (str,),
    "version": (int,),
    "algo": (str,),
    "model": (Mapping,),
    "run_id": (str,),
    "config": (Mapping,),
    "config_hash": (str,),
    "step": (int,),
    "eval_success_rate": (float, int, type(None)),
}


def compute_config_hash(config: Mapping[str, Any]) -> str:
    """First 16 hex digits of the sha256 of the config as canonical JSON (sorted keys)."""
    text = json.dumps(config, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def validate_checkpoint(ckpt: Any, path: str | Path) -> dict[str, Any]:
    """Check the checkpoint dict's format; returns it (with `net_params` filled in).
    Raises UserError naming `path` and what is wrong."""
    if not isinstance(ckpt, Mapping):
        raise UserError(f"{path}: not an asvnav checkpoint (holds a {type(ckpt).__name__})")
    fmt, version = ckpt.get("format"), ckpt.get("version")
    if not isinstance(fmt, str) or fmt != CHECKPOINT_FORMAT:  # a tensor compares elementwise
        raise UserError(
            f"{path}: not an asvnav checkpoint (format is "
            f"{printable(repr(fmt), 80)}, expected "
            f"{CHECKPOINT_FORMAT!r}); for a reference state_dict use `asvnav import-reference`"
        )
    if not isinstance(version, int) or isinstance(version, bool) \
            or version not in SUPPORTED_VERSIONS:
        raise UserError(
            f"{path}: checkpoint version {printable(repr(version), 80)} is not "
            "supported "
            f"(supported: {', '.join(map(str, SUPPORTED_VERSIONS))})"
        )
    missing = [k for k in REQUIRED_KEYS if k not in ckpt]
    if missing:
        raise UserError(f"{path}: checkpoint lacks the keys {', '.join(missing)}")
    for key, types in REQUIRED_KEYS.items():
        value = ckpt[key]
        if not isinstance(value, types) or (isinstance(value, bool) and bool not in types):
            raise UserError(
                f"{path}: checkpoint key {key!r} has type {type(value).__name__}, expected "
                f"{' or '.join(t.__name__ for t in types)}"
            )
    rate = ckpt["eval_success_rate"]
    if rate is not None and not (math.isfinite(rate) and 0.0 <= rate <= 1.0):
        raise UserError(f"{path}: checkpoint eval_success_rate {printable(rate, 40)} is not "
                        "a success rate in [0, 1]")
    if ckpt["algo"] not in ALGOS:
        raise UserError(f"{path}: unknown algorithm {printable(repr(ckpt['algo']), 80)} "
                        "(expected iqn or dqn)")
    model = ckpt["model"]
    if not all(isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in model.items()):
        raise UserError(f"{path}: checkpoint 'model' is not a state_dict of tensors")
    if detect_algo(model) != ckpt["algo"]:
        raise UserError(
            f"{path}: checkpoint says algo {ckpt['algo']!r} but its model looks like a "
            f"{detect_algo(model)} network"
        )
    out = dict(ckpt)
    try:
        out["net_params"] = check_net_params(ckpt.get("net_params") or DEFAULT_NET_PARAMS)
    except ValueError as exc:
        raise UserError(f"{path}: {exc}") from None
    return out


def save_checkpoint(
    path: str | Path,
    *,
    algo: str,
    model: nn.Module | Mapping[str, torch.Tensor],
    run_id: str,
    config: Mapping[str, Any],
    step: int,
    eval_success_rate: float | None = None,
    net_params: Mapping[str, int] | None = None,
    config_hash: str | None = None,
    **extra: Any,
) -> Path:
    """Write a checkpoint atomically (temp file + os.replace). `extra` holds the trainer's
    own keys (target_model, optimizer, counters, rng states). Returns the path."""
    path = Path(path)
    if isinstance(model, nn.Module):
        if net_params is None:
            net_params = getattr(model, "net_params", None)
        state = model.state_dict()
    else:
        state = dict(model)
    clash = set(extra) & (set(REQUIRED_KEYS) | {"net_params"})
    if clash:
        raise ValueError(f"extra checkpoint keys clash with standard keys: {sorted(clash)}")
    ckpt: dict[str, Any] = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "algo": algo,
        "model": {k: v.detach().cpu() for k, v in state.items()},
        "net_params": dict(net_params or DEFAULT_NET_PARAMS),
        "run_id": str(run_id),
        "config": dict(config),
        "config_hash": config_hash or compute_config_hash(config),
        "step": int(step),
        "eval_success_rate": None if eval_success_rate is None else float(eval_success_rate),
        **extra,
    }
    validate_checkpoint(ckpt, path)
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        torch.save(ckpt, fh)
    return path


def _first_line(exc: BaseException) -> str:
    """The first line of a library's error, escaped and cut (it may quote the file)."""
    text = str(exc).strip()
    return printable(text.splitlines()[0], 300) if text else type(exc).__name__


def state_dict_mismatch(exc: BaseException) -> str:
    """A load_state_dict error on one line: its first specific line and how many more."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    detail = lines[1:] or lines
    more = f" (and {len(detail) - 1} more)" if len(detail) > 1 else ""
    return (printable(detail[0], 300) if detail else type(exc).__name__) + more


def torch_load(path: str | Path, **kwargs: Any) -> Any:
    """`torch.load(path, **kwargs)` without the warnings torch's unpickler gives on a
    damaged or hostile file (an unusual pickle protocol; a tensor called as a function,
    which makes its check compare it with the allowed globals and warn about a deprecated
    `__torch_function__`): such a file is refused with one error line, not a warning that
    quotes torch's own source first."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Detected pickle protocol",
                                category=UserWarning)
        warnings.filterwarnings("ignore", message="Defining your `__torch_function__`",
                                category=UserWarning)
        return torch.load(path, **kwargs)


def load_checkpoint(
    path: str | Path, *, map_location: str | torch.device = "cpu", trusted: bool = False
) -> dict[str, Any]:
    """Read and validate a checkpoint; raises UserError naming the path for a missing,
    corrupt or wrong file. trusted=True allows arbitrary pickled objects."""
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{path}: is a directory; give a checkpoint file (e.g. "
                        f"{path / 'checkpoints' / 'best.pt'})")
    if not path.is_file():
        raise UserError(f"{path}: checkpoint not found")
    if path.stat().st_size > MAX_CHECKPOINT_BYTES:
        raise UserError(f"{path}: {path.stat().st_size:,} bytes; a checkpoint may have at "
                        f"most {MAX_CHECKPOINT_BYTES:,}")
    if not zipfile.is_zipfile(path):
        raise UserError(
            f"{path}: not a torch checkpoint (torch.save writes a zip archive; this file is "
            "not one: corrupt, truncated, or another kind of file)"
        )
    try:
        ckpt = torch_load(path, map_location=map_location, weights_only=not trusted)
    except pickle.UnpicklingError as exc:
        if "Unsupported global" in str(exc):
            raise UserError(
                f"{path}: checkpoint holds objects other than tensors and plain containers; "
                "load it with trusted=True only if you trust the file"
            ) from None
        raise UserError(f"{path}: corrupt checkpoint ({_first_line(exc)})") from None
    except Exception as exc:  # torch raises RuntimeError, EOFError, IndexError, ... on bad data
        raise UserError(
            f"{path}: not a readable torch checkpoint (corrupt or truncated?): {_first_line(exc)}"
        ) from None
    return validate_checkpoint(ckpt, path)


def network_from_checkpoint(
    ckpt: Mapping[str, Any], path: str | Path = "<checkpoint>"
) -> IQN | DQN:
    """The checkpoint's online network (eval mode, CPU)."""
    try:
        net = build_network(ckpt["algo"], ckpt.get("net_params"))
    except ValueError as exc:
        raise UserError(f"{path}: {exc}") from None
    try:
        net.load_state_dict(ckpt["model"])
    except RuntimeError as exc:
        raise UserError(  # torch's text has a line per tensor: one line says enough
            f"{path}: model weights do not fit the {ckpt['algo']} network: "
            f"{state_dict_mismatch(exc)}") from None
    return net.eval()
