"""Export, metadata, checkpoints, reference import and the CLI commands of asvnav.export."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from asvnav.cli import main
from asvnav.errors import UserError
from asvnav.export import onnx_export
from asvnav.export.metadata import stamp
from asvnav.export.onnx_export import ExportError, ExportReport, export_checkpoint, export_model
from asvnav.export.reference import find_reference_files, import_reference, load_forward
from asvnav.policies.learned import META, ModelError, OnnxModel, model_content_hash
from asvnav.sim.layout import action_table, obs_slot_names
from asvnav.training.checkpoint import (
    compute_config_hash,
    load_checkpoint,
    network_from_checkpoint,
    save_checkpoint,
)
from asvnav.training.networks import build_network

DATA = Path(__file__).parent / "data"
REF = DATA / "reference_pretrained"
FORWARD = DATA / "forward_seed5.json.gz"


def _ckpt(path: Path, algo: str, seed: int = 0, **kw: object) -> Path:
    torch.manual_seed(seed)
    net = build_network(algo)
    args: dict = dict(algo=algo, model=net, run_id=f"run-{algo}", config={"lr": 1e-4}, step=1234)
    args.update(kw)
    return save_checkpoint(path, **args)


@pytest.fixture(scope="module")
def imported(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("imported")
    return {
        "iqn": import_reference(REF / "IQN", d / "iqn.onnx", forward=FORWARD).path,
        "dqn": import_reference(REF / "DQN", d / "dqn.onnx", forward=FORWARD).path,
    }


# ------------------------------------------------------------------ checkpoints


def test_checkpoint_round_trip(tmp_path: Path) -> None:
    path = _ckpt(
        tmp_path / "c.pt", "iqn", eval_success_rate=0.75, optimizer={"lr": 0.1}, episodes=3
    )
    ckpt = load_checkpoint(path)
    assert ckpt["format"] == "asvnav-checkpoint" and ckpt["version"] == 1
    assert (ckpt["algo"], ckpt["run_id"], ckpt["step"]) == ("iqn", "run-iqn", 1234)
    assert ckpt["config_hash"] == compute_config_hash({"lr": 1e-4})
    assert ckpt["eval_success_rate"] == 0.75 and ckpt["episodes"] == 3
    net = network_from_checkpoint(ckpt)
    torch.manual_seed(0)
    ref = build_network("iqn")
    for k, v in ref.state_dict().items():
        assert torch.equal(net.state_dict()[k], v)


def test_config_hash_is_order_independent() -> None:
    assert compute_config_hash({"a": 1, "b": 2}) == compute_config_hash({"b": 2, "a": 1})
    assert compute_config_hash({"a": 1}) != compute_config_hash({"a": 2})


@pytest.mark.parametrize(
    "content, match",
    [
        (b"", "not a torch checkpoint"),
        (b"\x00garbage" * 100, "not a torch checkpoint"),
        ("truncate", "corrupt|not a readable"),
    ],
)
def test_corrupt_checkpoints_are_refused(tmp_path: Path, content: object, match: str) -> None:
    path = tmp_path / "bad.pt"
    if content == "truncate":
        good = _ckpt(tmp_path / "good.pt", "dqn").read_bytes()
        path.write_bytes(good[: len(good) // 2])
    else:
        path.write_bytes(content)  # type: ignore[arg-type]
    with pytest.raises(UserError, match=match) as info:
        load_checkpoint(path)
    assert str(path) in str(info.value)


def test_wrong_checkpoints_are_refused(tmp_path: Path) -> None:
    with pytest.raises(UserError, match="not found"):
        load_checkpoint(tmp_path / "missing.pt")
    torch.save({"a": torch.zeros(2)}, tmp_path / "sd.pt")
    with pytest.raises(UserError, match="not an asvnav checkpoint"):
        load_checkpoint(tmp_path / "sd.pt")
    good = torch.load(_ckpt(tmp_path / "g.pt", "iqn"), weights_only=True)
    for change, match in [
        ({"version": 99}, "version 99"),
        ({"algo": "dqn"}, "looks like a iqn"),
        ({"step": "ten"}, "'step' has type str"),
    ]:
        torch.save({**good, **change}, tmp_path / "x.pt")
        with pytest.raises(UserError, match=match):
            load_checkpoint(tmp_path / "x.pt")
    del good["run_id"]
    torch.save(good, tmp_path / "y.pt")
    with pytest.raises(UserError, match="lacks the keys run_id"):
        load_checkpoint(tmp_path / "y.pt")


@pytest.mark.parametrize("rate", [float("nan"), float("inf"), -0.5, 1.5])
def test_a_checkpoints_success_rate_must_be_a_rate(tmp_path: Path, rate: float) -> None:
    """eval_success_rate NaN, inf or outside [0, 1] is refused on load: `asvnav export`
    failed late, with a ValueError traceback from the model's metadata."""
    good = torch.load(_ckpt(tmp_path / "g.pt", "dqn"), weights_only=True)
    torch.save({**good, "eval_success_rate": rate}, tmp_path / "x.pt")
    with pytest.raises(UserError, match=r"eval_success_rate .* is not a success rate in "
                       r"\[0, 1\]"):
        load_checkpoint(tmp_path / "x.pt")
    assert main(["export", str(tmp_path / "x.pt"), "--out", str(tmp_path / "x.onnx"),
                 "--no-progress"]) == 2
    assert not (tmp_path / "x.onnx").exists()


_HOSTILE_PARAMS = st.one_of(st.sampled_from(
    [None, "156", 156.0, -1, 0, 10**12, 2**70, True, [], {"a": 1}, "nan", 4097, 5,
     # texts a message might quote: a newline and terminal escapes, a 100 kB string, and
     # a 2-D tensor (its repr has line breaks)
     "iqn\n\x1b[2J\x1b]0;x\x07", "x" * 100_000]), st.builds(lambda: torch.zeros(3, 3)))


@settings(max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_fuzz_checkpoint_contents_give_only_user_errors(tmp_path: Path, data) -> None:
    """A real checkpoint with its network parameters, model keys or fields replaced (a file
    from anywhere, loaded with weights_only): load_checkpoint and network_from_checkpoint
    give a network or a UserError; nothing else (no ValueError, OverflowError, torch
    RuntimeError, and no allocation of a 10^12-wide layer)."""
    algo = data.draw(st.sampled_from(["dqn", "iqn"]))
    good = _good_checkpoints(tmp_path, algo)
    ckpt = dict(good)
    kind = data.draw(st.sampled_from(["net_params", "net_params_value", "model_key", "field"]))
    if kind == "net_params":
        ckpt["net_params"] = data.draw(st.sampled_from(["x", 5, [1, 2], {"x": 1}]))
    elif kind == "net_params_value":
        key = data.draw(st.sampled_from(sorted(good["net_params"])))
        ckpt["net_params"] = {**good["net_params"], key: data.draw(_HOSTILE_PARAMS)}
    elif kind == "model_key":
        model = dict(good["model"])
        model[data.draw(st.sampled_from([1, (2, 3), b"cos_embedding.w",
                                         "hidden\n\x1b[2Jlayer.weight"]))] = torch.zeros(2)
        ckpt["model"] = model
    else:
        ckpt[data.draw(st.sampled_from(["step", "algo", "model", "config", "version",
                                        "format", "config_hash", "eval_success_rate"]))] = \
            data.draw(_HOSTILE_PARAMS | st.floats())
    path = tmp_path / "x.pt"
    torch.save(ckpt, path)
    try:
        network_from_checkpoint(load_checkpoint(path), path)
    except UserError as exc:  # one printable line (no escape), short
        assert str(exc).isprintable() and len(str(exc)) < 1200, str(exc)[:300]


_GOOD: dict[str, dict] = {}


def _good_checkpoints(tmp_path: Path, algo: str) -> dict:
    if algo not in _GOOD:
        _GOOD[algo] = torch.load(_ckpt(tmp_path / f"good-{algo}.pt", algo), weights_only=True)
    return _GOOD[algo]


def test_init_from_another_networks_weights_is_a_user_error(tmp_path: Path) -> None:
    """`train --init-from` a checkpoint of other widths: one line, not torch's RuntimeError."""
    from asvnav.training import config as C
    from asvnav.training.trainer import train

    small = build_network("dqn", {"hidden_dimension": 8})
    path = save_checkpoint(tmp_path / "small.pt", algo="dqn", model=small, run_id="r",
                           config={}, step=1)
    cfg = C.TrainConfig(algo="dqn", total_steps=100, init_from=str(path), n_envs=1,
                        eval_per_stage=0)
    with pytest.raises(UserError, match="do not fit the dqn network"):
        train(cfg, tmp_path / "run")


def test_init_from_starts_the_run_from_the_checkpoints_weights(tmp_path: Path) -> None:
    """`train --init-from`: the run's network starts as the checkpoint's (here nothing is
    learned: learning starts after the run ends, so the run ends with those weights); a
    checkpoint of the other algorithm is a one-line error."""
    from asvnav.training import config as C
    from asvnav.training.checkpoint import load_checkpoint
    from asvnav.training.trainer import train

    torch.manual_seed(123)
    start = build_network("dqn")
    path = save_checkpoint(tmp_path / "start.pt", algo="dqn", model=start, run_id="r",
                           config={}, step=1)
    cfg = C.TrainConfig(algo="dqn", total_steps=64, learning_starts=10_000, init_from=str(
        path), n_envs=2, eval_per_stage=0, seed=5)
    train(cfg, tmp_path / "run")
    end = load_checkpoint(tmp_path / "run" / "checkpoints" / "latest.pt")["model"]
    assert set(end) == set(start.state_dict())
    assert all(torch.equal(end[k], v) for k, v in start.state_dict().items())
    fresh = C.TrainConfig(algo="dqn", total_steps=64, learning_starts=10_000, n_envs=2,
                          eval_per_stage=0, seed=5)
    train(fresh, tmp_path / "fresh")  # without --init-from: the seed's own initialisation
    other = load_checkpoint(tmp_path / "fresh" / "checkpoints" / "latest.pt")["model"]
    assert not all(torch.equal(other[k], v) for k, v in start.state_dict().items())
    wrong = C.TrainConfig(algo="iqn", total_steps=64, init_from=str(path), n_envs=2,
                          eval_per_stage=0)
    with pytest.raises(UserError, match="a dqn checkpoint cannot start a iqn run"):
        train(wrong, tmp_path / "wrong")


# ----------------------------------------------------------------------- export


@pytest.mark.parametrize("algo", ["iqn", "dqn"])
def test_export_parity_and_metadata_round_trip(tmp_path: Path, algo: str) -> None:
    ckpt = _ckpt(tmp_path / "c.pt", algo, eval_success_rate=0.5)
    calls: list[tuple[int, int, str]] = []
    report = export_checkpoint(ckpt, tmp_path / "m.onnx", progress=lambda *c: calls.append(c))
    assert calls == [(0, 2, "export"), (1, 2, "check"), (2, 2, "done")]
    for name, diff in report.parity.items():
        assert diff <= report.tolerance[name]
    model = OnnxModel.load(tmp_path / "m.onnx")
    meta = model.metadata
    assert model.algo == algo and model.default_k == 32
    assert meta[META["run_id"]] == f"run-{algo}"
    assert meta[META["config_hash"]] == compute_config_hash({"lr": 1e-4})
    assert json.loads(meta[META["step"]]) == 1234
    assert json.loads(meta[META["eval_success_rate"]]) == 0.5
    assert meta[META["source"]] == "asvnav-train"
    assert meta[META["precision"]] == "fp32"
    assert meta[META["format_version"]] == "1"
    assert int(meta[META["opset"]]) == report.opset
    assert json.loads(meta[META["obs_layout"]]) == obs_slot_names()
    table = json.loads(meta[META["action_table"]])
    np.testing.assert_array_equal(np.c_[table["a"], table["w"]], action_table())
    assert meta[META["created"]].endswith("Z")
    data = (tmp_path / "m.onnx").read_bytes()
    assert model.model_id == meta[META["model_id"]] == model_content_hash(data)
    proto = onnx.load_model_from_string(data)
    assert proto.opset_import[0].version == report.opset
    assert [i.name for i in proto.graph.input][:1] == ["obs"]
    # dynamic B (and K): the graph's batch dimension is symbolic
    assert proto.graph.input[0].type.tensor_type.shape.dim[0].dim_param


def test_model_id_ignores_metadata_but_not_weights(tmp_path: Path) -> None:
    export_checkpoint(_ckpt(tmp_path / "c.pt", "dqn"), tmp_path / "m.onnx")
    proto = onnx.load(tmp_path / "m.onnx")
    model_id = model_content_hash(proto.SerializeToString())
    for prop in proto.metadata_props:
        if prop.key == META["run_id"]:
            prop.value = "another run"
    assert model_content_hash(proto.SerializeToString()) == model_id
    init = proto.graph.initializer[0]
    arr = onnx.numpy_helper.to_array(init).copy()
    arr.flat[0] += 1.0
    init.CopyFrom(onnx.numpy_helper.from_array(arr, init.name))
    assert model_content_hash(proto.SerializeToString()) != model_id
    onnx.save(proto, tmp_path / "tampered.onnx")
    with pytest.raises(ModelError, match="does not match the recorded model id"):
        OnnxModel.load(tmp_path / "tampered.onnx")


def test_failed_verification_writes_no_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    ckpt = _ckpt(tmp_path / "c.pt", "iqn")
    out = tmp_path / "out" / "m.onnx"
    out.parent.mkdir()
    out.write_bytes(b"previous model")
    real = onnx_export._torch_outputs
    monkeypatch.setattr(
        onnx_export, "_torch_outputs", lambda net, inputs: [a + 1e-3 for a in real(net, inputs)]
    )
    with pytest.raises(ExportError, match="disagree on quantiles.*no file written"):
        export_checkpoint(ckpt, out)
    assert out.read_bytes() == b"previous model"
    assert sorted(p.name for p in out.parent.iterdir()) == ["m.onnx"]  # no temp files left


def test_export_rejects_mismatched_algo(tmp_path: Path) -> None:
    with pytest.raises(ExportError, match="does not match"):
        export_model(build_network("dqn"), "iqn", tmp_path / "m.onnx")
    assert not (tmp_path / "m.onnx").exists()


@pytest.fixture(scope="module")
def int8_iqn(tmp_path_factory: pytest.TempPathFactory) -> tuple[torch.nn.Module, ExportReport,
                                                                Path]:
    """One int8 export of a fresh IQN network, shared by the int8 tests that only read it
    (an int8 export takes about 8 s, most of it GPTQ): (network, report, path)."""
    net = build_network("iqn")
    path = tmp_path_factory.mktemp("int8") / "q.onnx"
    report = export_model(net, "iqn", path, int8=True, n_int8_agreement=500,
                          progress=lambda *call: _INT8_IQN_PROGRESS.append(call))
    return net, report, path


#: The progress calls of the int8_iqn fixture's export: (done, total, stage).
_INT8_IQN_PROGRESS: list[tuple[int, int, str]] = []


def test_int8_export(int8_iqn: tuple[torch.nn.Module, ExportReport, Path], tmp_path: Path,
                     monkeypatch: pytest.MonkeyPatch) -> None:
    net, report, path = int8_iqn
    # its progress: every stage once, in order, then done (the IQN's has channel splits)
    assert _INT8_IQN_PROGRESS == [
        (0, 5, "export"), (1, 5, "check fp32"), (2, 5, "split channels"),
        (3, 5, "quantize int8"), (4, 5, "check int8"), (5, 5, "done")]
    model = OnnxModel.load(path)
    assert model.precision == "int8" and report.precision == "int8"
    ops = {n.op_type for n in onnx.load(path).graph.node}
    assert "MatMulInteger" in ops
    assert report.n_int8_agreement == 500
    assert 0.85 <= report.int8_agreement <= 1.0
    assert report.int8_mean_regret >= 0.0
    assert report.fp32_p50_us > 0 and report.int8_p50_us > 0
    assert "agreement" in report.summary()
    # an int8 model below the floor is refused and not written
    monkeypatch.setattr(onnx_export, "INT8_AGREEMENT_FLOOR", 1.01)
    with pytest.raises(ExportError, match="quantization broke the model"):
        export_model(net, "iqn", tmp_path / "q2.onnx", int8=True, n_int8_agreement=200)
    assert not (tmp_path / "q2.onnx").exists()


def test_gptq_rows_beats_plain_rounding_on_the_same_grid() -> None:
    rng = np.random.default_rng(3)
    # strongly correlated, non-negative inputs, as after a ReLU in a trained network
    x = rng.normal(size=(2000, 8)) @ rng.normal(size=(8, 40))
    x = np.maximum(x + 0.1 * rng.normal(size=x.shape), 0.0)
    w = rng.normal(size=(40, 12))
    scale = np.abs(w).max(axis=0) / 127.0
    q = onnx_export.gptq_rows(w, scale, x, pair_limit=None)
    assert q.dtype == np.int8 and q.shape == w.shape
    assert np.abs(q.astype(int)).max() <= 127
    rtn = np.clip(np.round(w / scale), -127, 127)
    err_gptq = np.linalg.norm(x @ w - x @ (q * scale))
    err_rtn = np.linalg.norm(x @ w - x @ (rtn * scale))
    assert err_gptq < 0.8 * err_rtn
    # it only moves weights by a few grid steps
    assert np.abs(q - rtn).max() <= 8
    # unconstrained, these weights have pairs that a non-VNNI x86 kernel would saturate
    assert onnx_export.pair_overflow(rtn.astype(np.int8)) > 0
    # on the pair-safe grid, plain rounding is safe, and GPTQ stays safe and still wins
    safe = onnx_export.pair_scale(w, scale.astype(np.float32)).astype(np.float64)
    assert np.all(safe >= scale.astype(np.float32))
    rtn_safe = np.clip(np.round(w / safe), -127, 127)
    assert onnx_export.pair_overflow(rtn_safe.astype(np.int8)) == 0
    q_safe = onnx_export.gptq_rows(w, safe, x)
    assert onnx_export.pair_overflow(q_safe) == 0
    err_safe = np.linalg.norm(x @ w - x @ (q_safe * safe))
    assert err_safe < 0.8 * np.linalg.norm(x @ w - x @ (rtn_safe * safe))


def test_pair_overflow_counts_same_sign_pairs_past_the_limit() -> None:
    q = np.array([[100, 100, -100, 127, 0], [28, 29, -29, -127, 0], [1, 0, 0, 0, 0]], np.int8)
    # rows (0, 1) pair up; row 2 pairs with a zero row. Columns: 128 ok, 129 over,
    # -129 over, opposite signs ok, zeros ok
    assert onnx_export.pair_overflow(q) == 2
    assert onnx_export.pair_overflow(q, limit=129) == 0


def test_pair_order_keeps_outlier_rows_apart() -> None:
    rng = np.random.default_rng(6)
    w = 0.1 * rng.normal(size=(20, 5))
    w[[4, 5, 12], 1] = 1.0  # three large same-sign weights in one column; 4 and 5 neighbours
    order = onnx_export.pair_order(w)
    assert sorted(order.tolist()) == list(range(20))
    pairs = [set(order[j : j + 2].tolist()) for j in range(0, 20, 2)]
    assert not any(len(p & {4, 5, 12}) > 1 for p in pairs)
    # after reordering, the widest pair of each column is within ~its largest weight
    ordered = w[order]
    scale = onnx_export.pair_scale(ordered, np.ones(5, np.float32))
    assert np.all(scale <= 1.15 * np.abs(w).max(axis=0) / 127)


def test_weight_splits_go_to_the_rows_of_outlier_weights() -> None:
    rng = np.random.default_rng(4)
    w = rng.normal(size=(30, 6))
    w[7, 2], w[11, 4] = 40.0, -25.0  # two outliers, each dominating its column
    copies = onnx_export.weight_splits(w, 3)
    assert copies.dtype == np.int64 and copies.sum() == 30 + 3
    assert copies[7] == 3 and copies[11] == 2  # 40/3 still beats 25/2 only until it is split
    eff = np.abs(w) / copies[:, None]
    assert eff.max() < 0.5 * np.abs(w).max()
    assert np.array_equal(onnx_export.weight_splits(w, 0), np.ones(30, np.int64))


@pytest.mark.parametrize(
    "splits", [{"hidden_layr": 4}, {"hidden_layer": -1}, {"hidden_layer": 1.5}]
)
def test_split_channels_rejects_bad_splits(splits: dict) -> None:
    with pytest.raises(ValueError, match="splits"):
        onnx_export.split_channels(build_network("dqn"), splits)


@pytest.mark.parametrize("algo", ["iqn", "dqn"])
def test_split_channels_computes_the_same_function(algo: str) -> None:
    torch.manual_seed(5)
    net = build_network(algo)
    with torch.no_grad():  # outliers for the splits to find
        net.hidden_layer.weight[3, 17] = 5.0
        net.hidden_layer_2.weight[9, 40] = -4.0
    wide = onnx_export.split_channels(net, {"hidden_layer": 6, "hidden_layer_2": 4})
    assert wide.net.hidden_layer.in_features == 312 + 6
    assert wide.net.hidden_layer.out_features == 156 + 4
    assert wide.net.hidden_layer_2.in_features == 156 + 4
    # the net itself is left alone
    assert net.hidden_layer.in_features == 312 and net.hidden_layer.weight[3, 17] == 5.0
    # and the outliers were split
    assert wide.net.hidden_layer.weight.abs().max() < 5.0
    assert wide.net.hidden_layer_2.weight.abs().max() < 4.0
    inputs = onnx_export.verification_inputs(64, 8, seed=3)
    names = ("obs", "taus", "cvar") if algo == "iqn" else ("obs",)
    args = [torch.from_numpy(inputs[k]) for k in names]
    with torch.no_grad():
        ours, ref = wide(*args), onnx_export.export_wrapper(net)(*args)
    pairs = zip(ours, ref, strict=True) if algo == "iqn" else [(ours, ref)]
    for a, b in pairs:
        assert a.shape == b.shape
        assert torch.allclose(a, b, rtol=0, atol=1e-5 * max(1.0, float(b.abs().max())))


def test_int8_iqn_graph_has_the_split_channels(
    int8_iqn: tuple[torch.nn.Module, ExportReport, Path],
) -> None:
    from onnx import numpy_helper

    graph = onnx.load(int8_iqn[2]).graph
    inits = {t.name: numpy_helper.to_array(t) for t in graph.initializer}
    shapes = sorted(inits[n.input[1]].shape for n in graph.node if n.op_type == "MatMulInteger")
    n1, n2 = (onnx_export.INT8_SPLITS["iqn"][k] for k in ("hidden_layer", "hidden_layer_2"))
    assert shapes == sorted([(64, 312 + n1), (312 + n1, 156 + n2), (156 + n2, 156)])


def test_int8_export_refuses_a_channel_split_that_changes_the_function(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    real = onnx_export.split_channels

    def broken(net: object, splits: dict[str, int]) -> torch.nn.Module:
        wide = real(net, splits)
        with torch.no_grad():
            wide.net.hidden_layer.bias.add_(1.0)
        return wide

    monkeypatch.setattr(onnx_export, "split_channels", broken)
    with pytest.raises(ExportError, match="channel-split graph differs from fp32"):
        export_model(build_network("iqn"), "iqn", tmp_path / "q.onnx", int8=True)
    assert not (tmp_path / "q.onnx").exists()


def _shipped_iqn_checkpoint() -> Path:
    """best.pt of the run that models/iqn.onnx records as its own (committed with it)."""
    root = Path(__file__).parents[1]
    model = root / "models" / "iqn.onnx"
    run_id = OnnxModel.load(model).metadata.get(META["run_id"], "") if model.exists() else ""
    return root / "training_runs" / (run_id or "none") / "checkpoints" / "best.pt"


SHIPPED_IQN_CHECKPOINT = _shipped_iqn_checkpoint()


def test_shipped_iqn_int8_export_meets_the_target_and_model_compare_agrees(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The >= 99% target on the full 10,000-decision check, for the checkpoint of
    models/iqn.onnx (the latency ratio is for benchmarks/policy_latency.py); and `asvnav
    model compare` (no torch) on the fp32 and int8 exports measures the same agreement as
    the export did: same observations, samples and rule."""
    from asvnav.export import commands
    from asvnav.policies import model_checks

    assert commands.CHECK_SEED == model_checks.CHECK_SEED
    fp32 = export_checkpoint(SHIPPED_IQN_CHECKPOINT, tmp_path / "f.onnx").path
    report = export_checkpoint(SHIPPED_IQN_CHECKPOINT, tmp_path / "q.onnx", int8=True)
    assert report.n_int8_agreement == 10_000
    assert report.int8_agreement >= onnx_export.MIN_INT8_AGREEMENT
    assert main(["model", "compare", str(fp32), str(report.path), "--json"]) == 0
    got = json.loads(capsys.readouterr().out)
    assert got["decisions"] == report.n_int8_agreement
    assert got["greedy_agreement"] == report.int8_agreement
    assert got["mean_q_regret"] == pytest.approx(report.int8_mean_regret)
    # the int8 speed-up is not checked here: timing is benchmarks/policy_latency.py's job
    # (a shared, loaded machine makes any timed assertion either loose or flaky)
    assert got["other_id"] == report.model_id and "speedup" in got
    # int8 only flips near-ties: where it differs, the fp32 choice was far from clear
    assert got["median_top2_gap_where_they_differ"] < 0.2 * got["median_top2_gap"]
    # and a model compared with itself agrees everywhere
    assert main(["model", "compare", str(fp32), str(fp32), "--n", "200", "--json"]) == 0
    same = json.loads(capsys.readouterr().out)
    assert same["greedy_agreement"] == 1.0 and same["median_top2_gap_where_they_differ"] is None


@pytest.mark.parametrize("algo", ["iqn", "dqn"])
def test_int8_graph_keeps_per_channel_scales(tmp_path: Path, algo: str,
                                             request: pytest.FixtureRequest) -> None:
    """Also for the DQN, whose Gemm weights the quantizer stores transposed."""
    from onnx import numpy_helper

    if algo == "iqn":
        path = request.getfixturevalue("int8_iqn")[2]
    else:
        path = tmp_path / "q.onnx"
        export_model(build_network(algo), algo, path, int8=True, n_int8_agreement=50)
    graph = onnx.load(path).graph
    inits = {t.name: numpy_helper.to_array(t) for t in graph.initializer}
    matmuls = [n for n in graph.node if n.op_type == "MatMulInteger"]
    assert len(matmuls) == len(onnx_export.INT8_LAYERS[algo])
    for mm in matmuls:
        q = inits[mm.input[1]]
        scale = inits[mm.input[1].removesuffix("_quantized") + "_scale"]
        assert q.dtype == np.int8 and scale.shape == (q.shape[1],)
        assert onnx_export.pair_overflow(q) == 0  # exact int32 sums on every CPU


# -------------------------------------------------------------- reference import


@pytest.mark.parametrize("algo", ["iqn", "dqn"])
def test_import_parity_against_forward_data(imported: dict[str, Path], algo: str) -> None:
    fwd = load_forward(FORWARD)
    model = OnnxModel.load(imported[algo])
    assert model.metadata[META["source"]].startswith("reference-import:")
    assert model.metadata[META["source"]].endswith(algo.upper())
    obs = fwd["observations"].astype(np.float32)
    if algo == "iqn":
        quantiles, q = model.session.run(
            None,
            {
                "obs": obs,
                "taus": fwd["taus"].astype(np.float32),
                "cvar": fwd["cvar"].astype(np.float32),
            },
        )
        ref = fwd["iqn_quantiles"]
        scale = max(1.0, np.abs(ref).max())
        assert np.abs(quantiles - ref).max() <= 1e-5 * scale
        assert np.abs(q - ref.mean(axis=1)).max() <= 1e-5 * scale
        np.testing.assert_array_equal(q.argmax(axis=1), fwd["iqn_greedy_action"])
    else:
        (q,) = model.session.run(None, {"obs": obs})
        assert np.abs(q - fwd["dqn_q"]).max() <= 1e-5 * max(1.0, np.abs(fwd["dqn_q"]).max())
        np.testing.assert_array_equal(q.argmax(axis=1), fwd["dqn_greedy_action"])


def test_reference_files_are_detected(tmp_path: Path) -> None:
    assert [p.name for p in find_reference_files(REF / "IQN")] == [
        "network_params.pth",
        "constructor_params.json",
    ]
    assert [p.name for p in find_reference_files(REF / "DQN")] == [
        "dqn_network_params.pth",
        "dqn_constructor_params.json",
    ]
    d = tmp_path / "ref"
    shutil.copytree(REF / "DQN", d)
    (d / "dqn_constructor_params.json").unlink()
    with pytest.raises(ExportError, match="no constructor params"):
        find_reference_files(d)
    shutil.copy(REF / "IQN" / "constructor_params.json", d / "a.json")
    shutil.copy(d / "dqn_network_params.pth", d / "other.pth")
    # two weight files: the one named like the reference's wins
    assert find_reference_files(d)[0].name == "dqn_network_params.pth"
    (d / "dqn_network_params.pth").rename(d / "weights.pth")
    with pytest.raises(ExportError, match="several state_dict"):
        find_reference_files(d)
    with pytest.raises(ExportError, match="not a directory"):
        find_reference_files(d / "a.json")


def test_import_refuses_wrong_weights(tmp_path: Path) -> None:
    d = tmp_path / "ref"
    shutil.copytree(REF / "IQN", d)
    (d / "network_params.pth").write_bytes(b"not a pickle")
    with pytest.raises(ExportError, match="not a readable PyTorch state_dict"):
        import_reference(d, tmp_path / "m.onnx")
    params = json.loads((REF / "IQN" / "constructor_params.json").read_text())
    (d / "constructor_params.json").write_text(json.dumps({**params, "action_size": 5}))
    with pytest.raises(ExportError, match="action_size"):
        import_reference(d, tmp_path / "m.onnx")
    assert not (tmp_path / "m.onnx").exists()


@pytest.mark.parametrize("text, match", [
    ("[" * 5000 + "]" * 5000, "unreadable constructor params"),  # past the recursion limit
    ('{"hidden_dimension": "wide"}', "'hidden_dimension' must be an integer"),
    ('{"hidden_dimension": 1' + "0" * 30 + "}", "'hidden_dimension' must be 1 to 4096"),
    ('{"static_feature_dimension": -1}', "'static_feature_dimension' must be 1 to 4096"),
    ('{"hidden_dimension": 156.0}', "must be an integer"),
    ("[1, 2]", "unreadable constructor params: .*expected a JSON object"),
    ("{" + '"a": 1, ' * 200_000 + "}", "unreadable constructor params: .*bytes"),  # > 1 MiB
])
def test_import_refuses_hostile_constructor_params(tmp_path: Path, text: str,
                                                   match: str) -> None:
    """A third party's constructor_params.json: nested deep, mistyped or absurd widths are
    ExportErrors (RecursionError, ValueError, OverflowError or a huge allocation before)."""
    d = tmp_path / "ref"
    shutil.copytree(REF / "IQN", d)
    (d / "constructor_params.json").write_text(text)
    with pytest.raises(ExportError, match=match):
        import_reference(d, tmp_path / "m.onnx")
    assert not (tmp_path / "m.onnx").exists()


def test_import_refuses_weights_past_the_checkpoint_limit(tmp_path: Path) -> None:
    """A weights file over 1 GiB (sparse here) is refused by its size, before torch reads
    it whole; no model file is written."""
    from asvnav.training.checkpoint import MAX_CHECKPOINT_BYTES

    d = tmp_path / "ref"
    shutil.copytree(REF / "IQN", d)
    with open(d / "network_params.pth", "r+b") as f:
        f.truncate(MAX_CHECKPOINT_BYTES + 1)
    with pytest.raises(ExportError, match=r"network_params.pth: 1,073,741,825 bytes; a "
                       r"state_dict may have at most 1,073,741,824"):
        import_reference(d, tmp_path / "m.onnx")
    assert not (tmp_path / "m.onnx").exists()
    (d / "network_params.pth").unlink()  # pytest keeps the last runs' folders


# -------------------------------------------------------------------------- CLI


def test_cli_commands(
    tmp_path: Path, imported: dict[str, Path], capsys: pytest.CaptureFixture
) -> None:
    assert main(["model", "info", str(imported["iqn"]), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["metadata"][META["algo"]] == "iqn"
    assert info["metadata"][META["obs_layout"]] == obs_slot_names()
    assert main(["model", "info", str(imported["dqn"])]) == 0
    text = capsys.readouterr().out
    assert "valid asvnav dqn model" in text and META["model_id"] in text

    (tmp_path / "junk.onnx").write_bytes(np.random.default_rng(0).bytes(4096))
    assert main(["model", "info", str(tmp_path / "junk.onnx")]) == 2
    assert "junk.onnx" in capsys.readouterr().err

    ckpt = _ckpt(tmp_path / "c.pt", "dqn")
    assert main(["export", str(ckpt), "--out", str(tmp_path / "d.onnx"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["algo"] == "dqn"
    # --k: the model's default number of quantile samples, as a vessel reads it
    iqn_ckpt = _ckpt(tmp_path / "i.pt", "iqn")
    assert main(["export", str(iqn_ckpt), "--out", str(tmp_path / "k8.onnx"), "--k", "8"]) == 0
    capsys.readouterr()
    assert OnnxModel.load(tmp_path / "k8.onnx").default_k == 8
    assert main(["model", "info", str(tmp_path / "k8.onnx"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["metadata"][META["default_k"]] == "8"
    assert main(["import-reference", str(REF / "DQN"), "--out", str(tmp_path / "r.onnx")]) == 0
    assert "wrote" in capsys.readouterr().out
    assert main(["export", str(tmp_path / "r.onnx"), "--out", str(tmp_path / "x.onnx")]) == 2
    assert "not a torch checkpoint" in capsys.readouterr().err

    for cmd in (["export"], ["import-reference"], ["model"], ["model", "info"]):
        with pytest.raises(SystemExit) as exc:
            main([*cmd, "--help"])
        assert exc.value.code == 0
        assert "usage: asvnav" in capsys.readouterr().out


def test_commands_module_does_not_import_torch() -> None:
    code = (
        "import sys, asvnav.export.commands, asvnav.cli\n"
        "asvnav.cli.build_parser()\n"
        "assert 'torch' not in sys.modules, 'torch imported'\n"
        "assert 'onnx' not in sys.modules, 'onnx imported'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_stamp_replaces_metadata() -> None:
    from asvnav.export.metadata import build_metadata

    proto = onnx.helper.make_model(onnx.helper.make_graph([], "g", [], []))
    onnx.helper.set_model_props(proto, {"old": "x"})
    meta = build_metadata("dqn", source="test", opset=17, step=5, created="2024-01-01T00:00:00Z")
    data, model_id = stamp(proto, meta)
    props = {p.key: p.value for p in onnx.load_model_from_string(data).metadata_props}
    assert "old" not in props and props[META["model_id"]] == model_id
    assert props[META["step"]] == "5" and props[META["eval_success_rate"]] == "null"
    with pytest.raises(ValueError, match="clashes"):
        build_metadata("dqn", source="t", opset=17, extra={META["algo"]: "x"})


def test_model_list_shows_each_model_and_flags_broken_ones(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from asvnav.policies import learned

    export_model(build_network("dqn"), "dqn", tmp_path / "dqn.onnx")
    (tmp_path / "broken.onnx").write_bytes(b"not a model")
    monkeypatch.setattr(learned, "shipped_models_dir", lambda: tmp_path)
    assert main(["model", "list"]) == 0
    out = capsys.readouterr().out
    assert f"shipped models in {tmp_path}" in out
    assert "broken.onnx" in out and "NOT USABLE" in out
    assert "dqn.onnx" in out and "dqn fp32" in out
    assert main(["model", "list", "--json"]) == 0
    listed = json.loads(capsys.readouterr().out)
    assert [m["valid"] for m in listed["models"]] == [False, True]


def test_model_list_without_models_says_where_it_looked(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from asvnav.policies import learned

    monkeypatch.setattr(learned, "models_search_path", lambda: [tmp_path / "a", tmp_path / "b"])
    monkeypatch.setattr(learned, "shipped_models_dir", lambda: tmp_path / "a")
    assert main(["model", "list"]) == 2
    err = capsys.readouterr().err
    assert "no shipped models found" in err and str(tmp_path / "b") in err


def test_export_summary_says_when_int8_is_not_faster(tmp_path: Path) -> None:
    report = onnx_export.ExportReport(
        tmp_path / "m.onnx", "dqn", "id", "int8", 17, {}, 1000,
        int8_agreement=0.99, int8_mean_regret=0.0, n_int8_agreement=10,
        fp32_p50_us=9.0, int8_p50_us=12.0,
    )
    assert "prefer the fp32 model" in report.summary()
    report.int8_p50_us = 6.0
    assert "prefer the fp32 model" not in report.summary()



def test_cli_constants_equal_their_sources() -> None:
    """Constants the CLI modules copy (so that `asvnav --help` loads no onnxruntime and no
    cryptography) equal the originals."""
    from asvnav.export import commands
    from asvnav.fleet import commands as fleet_commands
    from asvnav.fleet.keys import MAX_VESSELS
    from asvnav.policies import learned, model_checks

    assert commands.CHECK_SEED == model_checks.CHECK_SEED
    assert commands.MAX_K == learned.MAX_K
    assert fleet_commands.MAX_VESSELS == MAX_VESSELS


_JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
    lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=8), c, max_size=4),
    max_leaves=12)
_PARAM_KEYS = ["hidden_dimension", "self_feature_dimension", "static_feature_dimension",
               "dynamic_feature_dimension", "self_dimension", "static_dimension",
               "dynamic_dimension", "action_size", "seed", "device"]


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(params=_JSON | st.dictionaries(st.sampled_from(_PARAM_KEYS), _JSON | st.integers(
    -2, 10_000), max_size=5), algo=st.sampled_from(["IQN", "DQN"]))
def test_fuzz_reference_constructor_params_give_only_export_errors(
        tmp_path_factory: pytest.TempPathFactory, params: object, algo: str) -> None:
    """Any JSON as a reference checkpoint's constructor params: loading it raises only
    ExportError (one printable line), or builds the network the weights fit."""
    from asvnav.errors import error_text
    from asvnav.export.reference import load_reference

    d = tmp_path_factory.mktemp("ref") / algo
    shutil.copytree(REF / algo, d)
    name = "constructor_params.json" if algo == "IQN" else "dqn_constructor_params.json"
    (d / name).write_text(json.dumps(params))
    try:
        net, _, _, _ = load_reference(d)
    except ExportError as exc:
        text = error_text(exc)
        assert text.isprintable() and len(text) <= 2000, text
        return
    assert not net.training
    shutil.rmtree(d)


@settings(max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_fuzz_reference_weights_give_only_export_errors(
        tmp_path_factory: pytest.TempPathFactory, data: st.DataObject) -> None:
    """The reference's state_dict file cut, with bytes changed, or replaced by garbage:
    loading it raises only ExportError, or loads weights that fit the network."""
    from asvnav.export.reference import load_reference

    d = tmp_path_factory.mktemp("refw") / "IQN"
    shutil.copytree(REF / "IQN", d)
    real = (d / "network_params.pth").read_bytes()
    how = data.draw(st.sampled_from(["cut", "flip", "garbage"]))
    if how == "cut":
        raw = real[: data.draw(st.integers(0, len(real) - 1))]
    elif how == "flip":
        raw = bytearray(real)
        for i in data.draw(st.lists(st.integers(0, len(real) - 1), min_size=1, max_size=8)):
            raw[i] ^= data.draw(st.integers(1, 255))
        raw = bytes(raw)
    else:
        raw = data.draw(st.binary(max_size=400))
    (d / "network_params.pth").write_bytes(raw)
    try:
        load_reference(d)
    except ExportError as exc:
        assert str(exc).isprintable() and len(str(exc)) <= 2000, str(exc)
    shutil.rmtree(d)


def _tensor_called_as_a_function(real: bytes) -> bytes:
    """`real` (a torch zip file) with an empty tuple and REDUCE added after its first
    tensor's REDUCE (`_rebuild_tensor_v2(*args)`): the unpickler is asked to call a
    tensor, and its allow-list check compares the tensor with the allowed globals."""
    import io
    import pickletools
    import zipfile

    def with_call(data: bytes) -> bytes:
        ops = [(op.name, arg, pos) for op, arg, pos in pickletools.genops(data)]
        start = next(i for i, (name, arg, _) in enumerate(ops)
                     if name == "GLOBAL" and str(arg).endswith("_rebuild_tensor_v2"))
        last = None
        for name, _, pos in ops[start:]:
            if name == "REDUCE" and last == "TUPLE":
                return data[: pos + 1] + b")R" + data[pos + 1:]
            if name not in ("BINPUT", "LONG_BINPUT", "PUT", "MEMOIZE"):
                last = name
        raise AssertionError("no tensor rebuilt in the file")

    out = io.BytesIO()
    with zipfile.ZipFile(io.BytesIO(real)) as zin, \
            zipfile.ZipFile(out, "w", zipfile.ZIP_STORED) as zout:
        for info in zin.infolist():
            data = zin.read(info)
            zout.writestr(info.filename,
                          with_call(data) if info.filename.endswith("data.pkl") else data)
    return out.getvalue()


def test_a_weights_file_that_calls_a_tensor_is_one_error_and_no_warning(
        tmp_path: Path) -> None:
    """Found by the fuzz test above, once in a loaded run: a few changed bytes made torch's
    unpickler compare a tensor with its allowed globals, and torch printed a UserWarning
    about `__torch_function__` (quoting its own source) before the refusal. torch warns
    once per process, so the load runs in a fresh interpreter."""
    d = tmp_path / "IQN"
    shutil.copytree(REF / "IQN", d)
    raw = _tensor_called_as_a_function((d / "network_params.pth").read_bytes())
    (d / "network_params.pth").write_bytes(raw)
    code = f"""
import json, sys, warnings
from asvnav.export.onnx_export import ExportError
from asvnav.export.reference import load_reference
with warnings.catch_warnings(record=True) as seen:
    warnings.simplefilter("always")
    try:
        load_reference({str(d)!r})
    except ExportError as exc:
        print(json.dumps({{"error": str(exc), "warnings": [str(w.message) for w in seen]}}))
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=300, cwd=Path(__file__).resolve().parents[1])
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert "not a readable PyTorch state_dict" in out["error"]
    assert out["warnings"] == [], out["warnings"]


def test_cli_import_reference_checks_a_forward_file(
        tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """`import-reference --check-forward F --json`: the forward figures are in the report
    and within tolerance; a forward file whose Q values are off, or that lacks the arrays of
    the model's algorithm, fails the import and no model file is written."""
    import gzip

    out = tmp_path / "dqn.onnx"
    assert main(["import-reference", str(REF / "DQN"), "--out", str(out), "--check-forward",
                 str(FORWARD), "--json", "--no-progress"]) == 0
    report = json.loads(capsys.readouterr().out)
    fwd = report["checks"][f"forward check ({FORWARD.name})"]
    assert fwd["n"] == 256 and fwd["greedy_agreement"] == 1.0
    assert 0 <= fwd["q_max_abs_diff"] <= fwd["q_tolerance"] < 1e-2
    assert OnnxModel.load(out).algo == "dqn"
    data = json.loads(gzip.decompress(FORWARD.read_bytes()))
    off = {**data, "dqn_q": (np.asarray(data["dqn_q"]) + 0.5).tolist()}
    (tmp_path / "off.json").write_text(json.dumps(off))
    no_iqn = {k: v for k, v in data.items() if not k.startswith("iqn_")}
    (tmp_path / "no_iqn.json").write_text(json.dumps(no_iqn))
    for algo, name, message in [("DQN", "off.json", "the model's q differs from the "
                                 r"reference forward data by 0.5 \(> .*\): no file written"),
                                ("IQN", "no_iqn.json", "the forward file has no "
                                 "iqn_quantiles, iqn_greedy_action: it cannot check this "
                                 "iqn model; no file written")]:
        bad = tmp_path / f"bad-{algo}.onnx"
        assert main(["import-reference", str(REF / algo), "--out", str(bad),
                     "--check-forward", str(tmp_path / name), "--no-progress"]) == 2
        err = capsys.readouterr().err
        assert re.fullmatch(f"asvnav: error: {message}\n", err), err
        assert not bad.exists() and not list(tmp_path.glob(".*.tmp"))


@pytest.mark.parametrize("edit, message", [
    (lambda d: {"x": 1}, r"not a forward file \(no observations\)"),
    (lambda d: {**d, "observations": [[1, 2], [3]]}, "'observations' is not a rectangular"),
    (lambda d: {**d, "observations": "abc"}, "'observations' is not a rectangular"),
    (lambda d: {**d, "observations": []}, "'observations' has 1 dimension"),
    (lambda d: {**d, "dqn_q": d["dqn_q"][:10]}, r"'dqn_q' has shape \(10, 9\): its n = 10 "
     "disagrees with the other arrays' 256"),
    (lambda d: {**d, "taus": [r[:4] for r in d["taus"]]}, "'iqn_quantiles' has shape"),
    (lambda d: {**d, "dqn_greedy_action": [9] * 256}, "not an action 0..8"),
    (lambda d: {**d, "dqn_greedy_action": [0.5] * 256}, "not an action 0..8"),
    (lambda d: {**d, "cvar": [1e309] * 256}, "not a finite number"),
    (lambda d: {**d, "observations": [[0.0] * 40] * 256}, r"expected \(n, 39\)"),
])
def test_hostile_forward_files_are_export_errors(tmp_path: Path, edit, message: str) -> None:
    """A forward file is third-party data: ragged, non-numeric, mis-shaped or out-of-range
    arrays are ExportErrors naming the array (they were tracebacks: ValueError, KeyError)."""
    import gzip

    data = json.loads(gzip.decompress(FORWARD.read_bytes()))
    (tmp_path / "f.json").write_text(json.dumps(edit(data)).replace("Infinity", "1e309"))
    with pytest.raises(ExportError, match=message):
        load_forward(tmp_path / "f.json")


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(key=st.sampled_from(["observations", "taus", "cvar", "iqn_quantiles",
                            "iqn_greedy_action", "dqn_q", "dqn_greedy_action"]),
       value=_JSON)
def test_fuzz_forward_files_give_only_export_errors(tmp_path_factory, imported, key: str,
                                                    value: object) -> None:
    """Any JSON in place of one array of the real forward file: loading it and checking the
    reference DQN and IQN against it raise only ExportError."""
    import gzip

    from asvnav.export.reference import check_forward

    data = json.loads(gzip.decompress(FORWARD.read_bytes()))
    path = tmp_path_factory.mktemp("fwd") / "f.json"
    path.write_text(json.dumps({**data, key: value}))
    try:
        forward = load_forward(path)
        for algo in ("iqn", "dqn"):
            check_forward(OnnxModel.load(imported[algo]), forward)
    except ExportError as exc:
        assert str(exc).isprintable(), str(exc)

