"""Import a checkpoint of the paper's reference implementation as an asvnav ONNX model.

A reference checkpoint directory holds a PyTorch `state_dict` (`*.pth`) and the network's
constructor parameters (`*.json`); the file names differ between IQN and DQN directories
(`network_params.pth` / `dqn_network_params.pth`, ...), so they are detected. IQN vs DQN
is told from the keys (an IQN has `cos_embedding.*`). The parameter names equal asvnav's,
so the state_dict loads into `asvnav.training.networks` unchanged.

Optionally the imported model is checked against a reference forward file (the format of
`forward_seed5.json.gz`): quantiles and Q within the export parity rule, and identical
greedy actions. The check runs before the file is moved into place.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import numpy as np
import torch

from asvnav.errors import UserError, printable
from asvnav.export.onnx_export import (
    ExportError,
    ExportReport,
    Progress,
    export_model,
    parity,
)
from asvnav.paths import read_json_object
from asvnav.policies.learned import MAX_K, OnnxModel
from asvnav.sim.layout import N_ACTIONS, OBS_DIM
from asvnav.training.checkpoint import (
    MAX_CHECKPOINT_BYTES,
    compute_config_hash,
    state_dict_mismatch,
    torch_load,
)
from asvnav.training.networks import DEFAULT_NET_PARAMS, DQN, IQN, build_network, detect_algo

_WEIGHT_SUFFIXES = (".pth", ".pt")


def _pick(candidates: list[Path], hint: str, what: str, directory: Path) -> Path:
    if len(candidates) == 1:
        return candidates[0]
    hinted = [p for p in candidates if hint in p.name]
    if len(hinted) == 1:
        return hinted[0]
    if not candidates:
        raise ExportError(f"{directory}: no {what} file found")
    names = printable(", ".join(p.name for p in candidates), 300)
    raise ExportError(f"{directory}: several {what} files ({names}); keep only one")


def find_reference_files(directory: str | Path) -> tuple[Path, Path]:
    """(state_dict file, constructor-params json) of a reference checkpoint directory."""
    d = Path(directory)
    if not d.is_dir():
        raise ExportError(f"{d}: not a directory (expected a reference checkpoint directory)")
    files = sorted(p for p in d.iterdir() if p.is_file())
    weights = _pick(
        [p for p in files if p.suffix in _WEIGHT_SUFFIXES], "network_params", "state_dict (.pth)", d
    )
    params = _pick(
        [p for p in files if p.suffix == ".json"],
        "constructor_params",
        "constructor params (.json)",
        d,
    )
    return weights, params


def load_reference(directory: str | Path) -> tuple[IQN | DQN, dict[str, Any], Path, Path]:
    """Load a reference checkpoint directory -> (network in eval mode, constructor params,
    weights path, params path)."""
    weights, params_path = find_reference_files(directory)
    try:
        params = read_json_object(params_path)
    except UserError as exc:
        raise ExportError(f"unreadable constructor params: {exc}") from None
    layout_keys = ("self_dimension", "static_dimension", "dynamic_dimension", "action_size")
    mismatched = {
        k: params[k] for k in layout_keys if k in params and params[k] != DEFAULT_NET_PARAMS[k]
    }
    if mismatched:
        raise ExportError(
            f"{params_path}: network does not fit asvnav's observation layout and action "
            f"table: {printable(mismatched, 300)}"
        )
    size = weights.stat().st_size
    if size > MAX_CHECKPOINT_BYTES:  # read whole below (torch.load, then its sha256)
        raise ExportError(f"{weights}: {size:,} bytes; a state_dict may have at most "
                          f"{MAX_CHECKPOINT_BYTES:,}")
    try:
        state = torch_load(weights, map_location="cpu", weights_only=True)
    except Exception as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        first = printable(first, 300)  # torch quotes the archive's record names
        raise ExportError(f"{weights}: not a readable PyTorch state_dict: {first}") from None
    if not isinstance(state, dict) or not all(isinstance(k, str) and isinstance(v, torch.Tensor)
                                              for k, v in state.items()):
        raise ExportError(f"{weights}: expected a state_dict (a dict of tensors)")
    algo = detect_algo(state)
    try:
        net = build_network(algo, params)
    except ValueError as exc:
        raise ExportError(f"{params_path}: {exc}") from None
    try:
        net.load_state_dict(state)
    except RuntimeError as exc:
        raise ExportError(f"{weights}: weights do not fit the {algo} network: "
                          f"{state_dict_mismatch(exc)}") from None
    return net.eval(), params, weights, params_path


#: A forward file's arrays: key -> (shape, with "n" the observations and "k" the quantile
#: samples, and whether it holds action indices). The file may hold other keys (a "note").
FORWARD_ARRAYS: dict[str, tuple[tuple[str | int, ...], bool]] = {
    "observations": (("n", OBS_DIM), False),
    "taus": (("n", "k"), False),
    "cvar": (("n",), False),
    "adaptive_cvar": (("n",), False),
    "iqn_quantiles": (("n", "k", N_ACTIONS), False),
    "iqn_greedy_action": (("n",), True),
    "dqn_q": (("n", N_ACTIONS), False),
    "dqn_greedy_action": (("n",), True),
}
#: The keys `check_forward` reads, per algorithm.
FORWARD_NEEDS = {"iqn": ("observations", "taus", "cvar", "iqn_quantiles", "iqn_greedy_action"),
                 "dqn": ("observations", "dqn_q", "dqn_greedy_action")}


def load_forward(path: str | Path) -> dict[str, np.ndarray]:
    """A reference forward file (JSON, gzipped or not, like forward_seed5.json.gz) as arrays
    (FORWARD_ARRAYS: observations [n, OBS_DIM] and, each where present, taus [n, k], cvar
    [n], iqn_quantiles [n, k, 9], dqn_q [n, 9], greedy actions [n]). ExportError, naming the
    key, for anything else: a missing observations array, a ragged, non-numeric or
    non-finite one, shapes that disagree, an action index outside 0..8."""
    from asvnav.sim.files import read_json
    from asvnav.sim.scenario import ScenarioError

    path = Path(path)
    try:
        raw = read_json(path)
    except ScenarioError as exc:
        raise ExportError(f"unreadable forward file: {exc}") from None
    if not isinstance(raw, dict):
        raise ExportError(f"{path}: not a forward file (expected a JSON object)")
    if "observations" not in raw:
        raise ExportError(f"{path}: not a forward file (no observations)")
    sizes: dict[str, int] = {}
    out: dict[str, np.ndarray] = {}
    for key, (shape, actions) in FORWARD_ARRAYS.items():
        if key not in raw:
            continue
        where = f"{path}: forward array {key!r}"
        try:
            arr = np.asarray(raw[key], dtype=np.float64)
        except (ValueError, TypeError, OverflowError):
            raise ExportError(f"{where} is not a rectangular array of numbers") from None
        if arr.ndim != len(shape):
            raise ExportError(f"{where} has {arr.ndim} dimension(s), not {len(shape)}")
        for dim, want in zip(arr.shape, shape, strict=True):
            if isinstance(want, int):
                if dim != want:
                    raise ExportError(f"{where} has shape {arr.shape}, expected "
                                      f"({', '.join(map(str, shape))})")
            elif sizes.setdefault(want, dim) != dim:
                raise ExportError(f"{where} has shape {arr.shape}: its {want} = {dim} "
                                  f"disagrees with the other arrays' {sizes[want]}")
        if not np.isfinite(arr).all():
            raise ExportError(f"{where} holds a value that is not a finite number")
        if actions:
            if not (np.all(arr == np.round(arr)) and np.all((arr >= 0) & (arr < N_ACTIONS))):
                raise ExportError(f"{where} holds a value that is not an action 0..8")
            arr = arr.astype(np.int64)
        out[key] = arr
    if sizes.get("n", 0) == 0:
        raise ExportError(f"{path}: the forward file holds no observations")
    if not 1 <= sizes.get("k", 1) <= MAX_K:
        raise ExportError(f"{path}: {sizes['k']} quantile samples (1 to {MAX_K})")
    return out


def check_forward(model: OnnxModel, forward: dict[str, np.ndarray]) -> dict[str, Any]:
    """Compare a model with reference forward data. fp32 models must match values (export
    parity rule) and greedy actions exactly; int8 models only report agreement.
    Returns the figures; raises ExportError on a mismatch."""
    missing = [k for k in FORWARD_NEEDS[model.algo] if k not in forward]
    if missing:
        raise ExportError(f"the forward file has no {', '.join(missing)}: it cannot check "
                          f"this {model.algo} model; no file written")
    obs = forward["observations"].astype(np.float32)
    strict = model.precision == "fp32"
    figures: dict[str, Any] = {}
    if model.algo == "iqn":
        quantiles, q = model.session.run(
            None,
            {
                "obs": obs,
                "taus": forward["taus"].astype(np.float32),
                "cvar": forward["cvar"].astype(np.float32),
            },
        )
        ref_quantiles = forward["iqn_quantiles"]
        compare = {"quantiles": (quantiles, ref_quantiles), "q": (q, ref_quantiles.mean(axis=1))}
        greedy, ref_greedy = q.argmax(axis=1), forward["iqn_greedy_action"]
    else:
        (q,) = model.session.run(None, {"obs": obs})
        compare = {"q": (q, forward["dqn_q"])}
        greedy, ref_greedy = q.argmax(axis=1), forward["dqn_greedy_action"]
    for name, (ours, ref) in compare.items():
        diff, tol = parity(ours.astype(np.float64), ref.astype(np.float64))
        figures[f"{name}_max_abs_diff"] = diff
        figures[f"{name}_tolerance"] = tol
        if strict and not diff <= tol:
            raise ExportError(
                f"the model's {name} differs from the reference forward data by {diff:.3g} "
                f"(> {tol:.3g}): no file written"
            )
    figures["greedy_agreement"] = float(np.mean(greedy == ref_greedy))
    if strict and figures["greedy_agreement"] != 1.0:
        n_diff = int(np.sum(greedy != ref_greedy))
        raise ExportError(
            f"the model's greedy action differs from the reference on {n_diff} of "
            f"{len(obs)} observations: no file written"
        )
    figures["n"] = int(len(obs))
    return figures


def import_reference(
    directory: str | Path,
    out_path: str | Path,
    *,
    forward: str | Path | None = None,
    int8: bool = False,
    progress: Progress | None = None,
) -> ExportReport:
    """Convert a reference checkpoint directory into a verified asvnav ONNX model
    (`progress`: see export_model)."""
    directory = Path(directory)
    net, params, weights, params_path = load_reference(directory)
    forward_data = load_forward(forward) if forward is not None else None

    def extra_check(model: OnnxModel) -> dict[str, Any]:
        return {} if forward_data is None else check_forward(model, forward_data)

    report = export_model(
        net,
        net.algo,
        out_path,
        source=f"reference-import:{directory.resolve()}",
        run_id=f"reference:{directory.resolve().name}",
        config_hash=compute_config_hash(params),
        extra_metadata={
            "asvnav.reference_files": f"{weights.name},{params_path.name}",
            "asvnav.reference_weights_sha256": hashlib.sha256(weights.read_bytes()).hexdigest(),
        },
        int8=int8,
        extra_check=extra_check,
        progress=progress,
    )
    if forward is not None:
        report.checks = {f"forward check ({Path(forward).name})": report.checks}
    return report
