"""CLI: `asvnav export`, `asvnav import-reference`, `asvnav model info|list|compare`.

Only argparse at import time; torch, onnx and onnxruntime are imported inside handlers.
"""

from __future__ import annotations

import argparse
import contextlib
import json
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from asvnav.argtypes import int_in, non_negative_int, output_file
from asvnav.cli import add_group
from asvnav.errors import UserError, printable

if TYPE_CHECKING:
    from asvnav.export.onnx_export import ExportReport, Progress
    from asvnav.policies.learned import OnnxModel

#: = asvnav.policies.model_checks.CHECK_SEED (not imported here: that loads onnxruntime)
CHECK_SEED = 7
#: = asvnav.policies.learned.MAX_K: the most quantile samples a model may default to.
MAX_K = 1024
#: The most decisions `model compare` makes (10^6 take minutes and 280 MB of inputs).
MAX_COMPARE = 1_000_000


def _report_json(report: ExportReport) -> str:
    """One JSON object describing an export."""
    return json.dumps(
        {
            "path": str(report.path),
            "algo": report.algo,
            "model_id": report.model_id,
            "precision": report.precision,
            "opset": report.opset,
            "parity_max_abs_diff": report.parity,
            "parity_tolerance": report.tolerance,
            "int8_agreement": report.int8_agreement,
            "int8_mean_regret": report.int8_mean_regret,
            "fp32_resample_agreement": report.fp32_resample_agreement,
            "fp32_p50_us": report.fp32_p50_us,
            "int8_p50_us": report.int8_p50_us,
            "int8_splits": report.int8_splits,
            "checks": report.checks,
        },
        default=str,
    )


def _print_report(report: ExportReport, as_json: bool) -> None:
    print(_report_json(report) if as_json else report.summary())


@contextlib.contextmanager
def _stage_bar(args: argparse.Namespace) -> Iterator[Progress]:
    """A bar of the export's stages on stderr, drawn only on a terminal and without
    --no-progress (an int8 export takes some 20 s); yields the export's progress callback."""
    from tqdm import tqdm

    bars: list[Any] = []  # made at the first stage, when the number of stages is known

    def progress(done: int, total: int, stage: str) -> None:
        with contextlib.suppress(OSError):  # a terminal gone must not fail a written model
            if not bars:
                bars.append(tqdm(total=total, unit="stage", leave=False,
                                 bar_format="{desc}: {n_fmt}/{total_fmt} stages |{bar}| "
                                 "{elapsed}",  # None: drawn only on a terminal
                                 disable=True if args.no_progress else None))
            bars[0].n = done
            bars[0].set_description_str(stage, refresh=False)
            bars[0].refresh()

    try:
        yield progress
    finally:
        with contextlib.suppress(OSError):
            for bar in bars:
                bar.close()


def _cmd_export(args: argparse.Namespace) -> int:
    from asvnav.export.onnx_export import export_checkpoint

    with _stage_bar(args) as progress:
        report = export_checkpoint(args.checkpoint, args.out, int8=args.int8,
                                   default_k=args.k, progress=progress)
    _print_report(report, args.json)
    return 0


def _cmd_import_reference(args: argparse.Namespace) -> int:
    from asvnav.export.reference import import_reference

    with _stage_bar(args) as progress:
        report = import_reference(args.directory, args.out, forward=args.check_forward,
                                  int8=args.int8, progress=progress)
    _print_report(report, args.json)
    return 0


def _load(path: Path) -> OnnxModel:
    """The model at `path`, or a UserError saying why it cannot be used."""
    from asvnav.policies.learned import ModelError, OnnxModel

    try:
        return OnnxModel.load(path)
    except ModelError as exc:
        raise UserError(str(exc)) from None


def _cmd_model_info(args: argparse.Namespace) -> int:
    from asvnav.export.metadata import parse_metadata_value

    path = Path(args.model)
    model = _load(path)
    if args.json:
        meta = {k: parse_metadata_value(k, v) for k, v in sorted(model.metadata.items())}
        print(json.dumps({"path": str(path), "valid": True, "metadata": meta}, indent=2))
        return 0
    print(f"{printable(path, 1000)}: valid asvnav {model.algo} model, id {model.model_id}")
    # a model file may come from anywhere: its texts are printed escaped
    shown = {printable(k, 100): printable(v, 4096) for k, v in model.metadata.items()}
    width = max(len(k) for k in shown)
    for key in sorted(shown):
        print(f"  {key:<{width}}  {shown[key]}")
    return 0


def _cmd_model_list(args: argparse.Namespace) -> int:
    from asvnav.policies.learned import (
        ModelError,
        OnnxModel,
        models_search_path,
        shipped_models_dir,
    )

    folder = shipped_models_dir()
    if not any(folder.glob("*.onnx")):
        looked = ", ".join(str(d) for d in models_search_path())
        raise UserError(f"no shipped models found (looked in: {looked}); pass a model file "
                        "with --model, or reinstall asvnav from a wheel that carries them")
    rows: list[dict[str, Any]] = []
    for path in sorted(folder.glob("*.onnx")):
        try:
            model = OnnxModel.load(path)
        except ModelError as exc:
            rows.append({"path": str(path), "valid": False, "error": str(exc)})
            continue
        meta = model.metadata
        rows.append({
            "path": str(path), "valid": True, "algo": model.algo, "precision": model.precision,
            "model_id": model.model_id, "run_id": meta.get("asvnav.run_id", ""),
            "step": meta.get("asvnav.step", ""),
        })
    if args.json:
        print(json.dumps({"directory": str(folder), "models": rows}, indent=2))
        return 0
    print(f"shipped models in {printable(folder, 1000)}:")
    width = max(len(printable(Path(r["path"]).name, 100)) for r in rows)
    for r in rows:
        name = printable(Path(r["path"]).name, 100)
        if not r["valid"]:
            print(f"  {name:<{width}}  NOT USABLE: {printable(r['error'], 300)}")
            continue
        print(f"  {name:<{width}}  {r['algo']} {r['precision']}  id {r['model_id']}  "
              f"run {printable(r['run_id'] or '-', 100)} step "
              f"{printable(r['step'] or '-', 40)}")
    return 0


def _cmd_model_compare(args: argparse.Namespace) -> int:
    import numpy as np
    from tqdm import tqdm

    from asvnav.policies.model_checks import (
        deployed_inputs,
        greedy_agreement,
        single_decision_p50_us,
        single_decision_q,
    )

    ref, other = _load(args.reference), _load(args.other)
    inputs = deployed_inputs(args.n, ref.default_k, args.seed)
    # on stderr, on a terminal only (None), without --no-progress: 10,000 decisions take
    # some 2 s, the most allowed some 3 minutes
    with tqdm(total=2 * args.n, unit="decision", desc="compare", leave=False,
              disable=True if args.no_progress else None) as bar:
        q_ref = single_decision_q(ref, inputs, bar.update)
        q_other = single_decision_q(other, inputs, bar.update)
    agreement, regret = greedy_agreement(q_ref, q_other)
    top2 = np.sort(q_ref, axis=1)[:, -2:]
    gap = top2[:, 1] - top2[:, 0]  # how clear the reference's own choice is
    differ = q_other.argmax(axis=1) != q_ref.argmax(axis=1)
    gap_all = float(np.median(gap))
    gap_differ = float(np.median(gap[differ])) if differ.any() else None
    p50_ref, p50_other = single_decision_p50_us([ref, other])
    result = {
        "reference": str(args.reference), "reference_id": ref.model_id,
        "other": str(args.other), "other_id": other.model_id,
        "decisions": args.n, "seed": args.seed, "k": ref.default_k,
        "greedy_agreement": agreement, "mean_q_regret": regret,
        "median_top2_gap": gap_all, "median_top2_gap_where_they_differ": gap_differ,
        "reference_p50_us": p50_ref, "other_p50_us": p50_other,
        "speedup": p50_ref / p50_other,
    }
    if args.json:
        print(json.dumps(result))
        return 0
    # names given on the command line, printed escaped (a file name may hold anything)
    print(f"reference {printable(args.reference, 1000)} ({ref.algo} {ref.precision}, id "
          f"{ref.model_id})")
    print(f"other     {printable(args.other, 1000)} ({other.algo} {other.precision}, id "
          f"{other.model_id})")
    print(f"greedy-action agreement: {100 * agreement:.2f}% of {args.n} single decisions "
          f"(simulator observations, seed {args.seed}, adaptive phi, K={ref.default_k}); "
          f"mean Q regret {regret:.4g}")
    if gap_differ is not None:
        print(f"the reference's gap between its best and second-best Q: median {gap_all:.3g} "
              f"over all decisions, {gap_differ:.3g} where the two models differ")
    print(f"single-decision latency p50 on this machine: reference {p50_ref:.1f} us, other "
          f"{p50_other:.1f} us (reference/other = {p50_ref / p50_other:.2f}x)")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add the export, import-reference and model commands."""
    p = sub.add_parser(
        "export",
        help="export a training checkpoint to a verified ONNX model",
        description=(
            "Export an asvnav training checkpoint to an ONNX model with metadata. The model "
            "is checked (onnx.checker, onnxruntime vs torch on 1,000 observations) before it "
            "is written; a failed check writes no file."
        ),
    )
    p.add_argument("checkpoint", help="checkpoint file written by `asvnav train`")
    p.add_argument("--out", required=True, type=output_file(".onnx"), help="output .onnx path")
    p.add_argument(
        "--int8",
        action="store_true",
        help="dynamic int8 quantization; reports greedy-action agreement and speed-up vs fp32",
    )
    p.add_argument("--k", type=int_in(1, MAX_K), default=32,
                   help=f"default number of quantile samples K (1 to {MAX_K})")
    p.add_argument("--json", action="store_true", help="print the report as one JSON line")
    p.add_argument("--no-progress", action="store_true",
                   help="no bar of the export's stages (it is drawn only on a terminal)")
    p.set_defaults(func=_cmd_export)

    p = sub.add_parser(
        "import-reference",
        help="import a checkpoint of the paper's reference implementation",
        description=(
            "Convert a reference checkpoint directory (a state_dict .pth and its constructor "
            "params .json; IQN or DQN is detected) into a verified asvnav ONNX model."
        ),
    )
    p.add_argument("directory", type=Path, help="reference checkpoint directory")
    p.add_argument("--out", required=True, type=output_file(".onnx"), help="output .onnx path")
    p.add_argument(
        "--check-forward",
        type=Path,
        metavar="FILE",
        help="also check against a reference forward file (like forward_seed5.json.gz)",
    )
    p.add_argument("--int8", action="store_true", help="dynamic int8 quantization")
    p.add_argument("--json", action="store_true", help="print the report as one JSON line")
    p.add_argument("--no-progress", action="store_true",
                   help="no bar of the import's stages (it is drawn only on a terminal)")
    p.set_defaults(func=_cmd_import_reference)

    models = add_group(sub, "model", "inspect asvnav ONNX models")
    p = models.add_parser(
        "info",
        help="validate a model and print its metadata",
        description="Validate an asvnav ONNX model (as a vessel would) and print its metadata.",
    )
    p.add_argument("model", type=Path, help="model .onnx file")
    p.add_argument("--json", action="store_true", help="print the metadata as JSON")
    p.set_defaults(func=_cmd_model_info)

    p = models.add_parser(
        "list",
        help="list the shipped models and where they are",
        description=(
            "List the models shipped with asvnav (the defaults of `asvnav vessel`, `demo` and "
            "`evaluate`): models/ of a source tree, or asvnav/_models next to the code of an "
            "installed wheel. Any model can be passed on with "
            "--model PATH."
        ),
    )
    p.add_argument("--json", action="store_true", help="print the list as JSON")
    p.set_defaults(func=_cmd_model_list)

    p = models.add_parser(
        "compare",
        help="greedy-action agreement and speed of two models, on this machine",
        description=(
            "Run two models on the same simulator observations and quantile samples, one "
            "decision at a time as on a vessel, and print how often OTHER picks the greedy "
            "action of REFERENCE, and both models' single-decision latency. Needs no torch: "
            "for instance, check an int8 model on the CPU of the vessel that will run it "
            "(int8 kernels differ between CPUs). The default --seed is the check set of "
            "`asvnav export --int8`."
        ),
    )
    p.add_argument("reference", type=Path, help="reference model .onnx (e.g. the fp32 one)")
    p.add_argument("other", type=Path, help="model .onnx to compare with it")
    p.add_argument("--n", type=int_in(1, MAX_COMPARE), default=10_000,
                   help=f"decisions (default 10000, at most {MAX_COMPARE:,})")
    p.add_argument("--seed", type=non_negative_int, default=CHECK_SEED,
                   help=f"seed of the observations and samples (default {CHECK_SEED})")
    p.add_argument("--json", action="store_true", help="print the result as one JSON line")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bar (drawn on stderr, only on a terminal)")
    p.set_defaults(func=_cmd_model_compare)

