"""Model files as hostile input: type and size checked before reading, default K bounded,
models probed on realistic observations at load and before a swap, non-finite Q-values and
out-of-float32 observations held at decision time; and a hypothesis suite over the model
loader (only ModelError may come out)."""

from __future__ import annotations

import os
import threading
from pathlib import Path

import numpy as np
import onnx
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from onnx import TensorProto, helper, numpy_helper

from asvnav import protocol as P
from asvnav.policies import learned, model_checks
from asvnav.policies.learned import (
    MAX_K,
    MAX_MODEL_BYTES,
    META,
    DQNPolicy,
    IQNPolicy,
    ModelError,
    OnnxModel,
    action_table_json,
    layout_json,
    model_content_hash,
)
from asvnav.sim.layout import HOLD_ACTION, OBS_DIM

SHIPPED = learned.DEFAULT_MODELS


def tiny_model(algo: str, q_expr: str = "plain", k: int = 4, seed: int = 0) -> bytes:
    """A small asvnav model. q_expr: "plain": q = obs @ W; "sqrt": q = sqrt(obs) @ W (NaN
    on any negative observation entry, finite on the all-zero one that the old load check
    used); "trigger": q = obs @ W + sqrt(1000 - goal_x) (finite on every realistic
    observation, NaN once goal_x > 1000). IQN: quantiles = q broadcast over K (+ taus)."""
    rng = np.random.default_rng(seed)
    w = numpy_helper.from_array((rng.normal(size=(OBS_DIM, 9)) * 0.1).astype(np.float32), "W")
    nodes = []
    inits = [w]
    if q_expr == "sqrt":
        nodes += [helper.make_node("Sqrt", ["obs"], ["x"]),
                  helper.make_node("MatMul", ["x", "W"], ["q0"])]
    else:
        nodes += [helper.make_node("MatMul", ["obs", "W"], ["q0"])]
    if q_expr == "trigger":
        inits += [numpy_helper.from_array(np.array([0], np.int64), "s0"),
                  numpy_helper.from_array(np.array([1], np.int64), "s1"),
                  numpy_helper.from_array(np.array([1], np.int64), "ax"),
                  numpy_helper.from_array(np.array([[1000.0]], np.float32), "lim")]
        nodes += [helper.make_node("Slice", ["obs", "s0", "s1", "ax"], ["gx"]),
                  helper.make_node("Sub", ["lim", "gx"], ["room"]),
                  helper.make_node("Sqrt", ["room"], ["r"]),
                  helper.make_node("Add", ["q0", "r"], ["qd"])]
    else:
        nodes += [helper.make_node("Identity", ["q0"], ["qd"])]
    obs = helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["B", OBS_DIM])
    q_out = helper.make_tensor_value_info("q", TensorProto.FLOAT, ["B", 9])
    if algo == "dqn":
        nodes += [helper.make_node("Identity", ["qd"], ["q"])]
        inputs, outputs = [obs], [q_out]
    else:
        inits += [numpy_helper.from_array(np.array([1], np.int64), "a1"),
                  numpy_helper.from_array(np.array([2], np.int64), "a2")]
        nodes += [
            helper.make_node("Unsqueeze", ["qd", "a1"], ["q1"]),
            helper.make_node("Unsqueeze", ["taus", "a2"], ["t2"]),
            helper.make_node("Add", ["q1", "t2"], ["quantiles"]),
            helper.make_node("ReduceMean", ["quantiles"], ["q"], axes=[1], keepdims=0),
        ]
        inputs = [obs, helper.make_tensor_value_info("taus", TensorProto.FLOAT, ["B", "K"]),
                  helper.make_tensor_value_info("cvar", TensorProto.FLOAT, ["B"])]
        outputs = [helper.make_tensor_value_info("quantiles", TensorProto.FLOAT,
                                                 ["B", "K", 9]), q_out]
    graph = helper.make_graph(nodes, f"tiny_{algo}", inputs, outputs, inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    meta = {META["format_version"]: "1", META["algo"]: algo, META["obs_layout"]: layout_json(),
            META["action_table"]: action_table_json(), META["default_k"]: str(k),
            META["precision"]: "fp32", META["source"]: "tests/test_model_files.py"}
    helper.set_model_props(model, meta)
    model_id = model_content_hash(model.SerializeToString())
    helper.set_model_props(model, {**meta, META["model_id"]: model_id})
    return model.SerializeToString()


def _file(tmp_path: Path, name: str, data: bytes) -> Path:
    p = tmp_path / name
    p.write_bytes(data)
    return p


def _realistic(n: int = 16) -> np.ndarray:
    return model_checks.probe_observations()[:n].astype(np.float64)


# ------------------------------------------------------------ files before reading


def test_special_and_huge_model_files_are_refused_before_reading(tmp_path: Path) -> None:
    huge = tmp_path / "huge.onnx"
    with open(huge, "wb") as fh:
        fh.truncate(2 << 30)  # 2 GiB, sparse
    with pytest.raises(ModelError, match="too large") as info:
        OnnxModel.load(huge)
    assert f"{MAX_MODEL_BYTES:,}" in str(info.value)
    with pytest.raises(ModelError, match="not a regular file"):
        OnnxModel.load("/dev/zero")
    with pytest.raises(ModelError, match="directory"):
        OnnxModel.load(tmp_path)
    with pytest.raises(ModelError, match="not found"):
        OnnxModel.load(tmp_path / "missing.onnx")
    with pytest.raises(ModelError):
        OnnxModel.load("bad\x00path.onnx")
    fifo = tmp_path / "model.onnx"
    os.mkfifo(fifo)
    got: list[BaseException | None] = []

    def load() -> None:
        try:
            OnnxModel.load(fifo)
            got.append(None)
        except BaseException as exc:  # noqa: BLE001 - checked below
            got.append(exc)

    t = threading.Thread(target=load, daemon=True)
    t.start()
    t.join(10)
    if t.is_alive():  # the old code blocks in open(): release it, then fail
        with open(fifo, "wb"):
            pass
        pytest.fail("OnnxModel.load blocked on a FIFO")
    assert isinstance(got[0], ModelError) and "not a regular file" in str(got[0])
    assert "\n" not in str(got[0])


@pytest.mark.parametrize("k, why", [
    ("2000000", "default K must be in 1..1024"), ("0", "default K must be in"),
    ("-3", "unreadable default K"), ("1e3", "unreadable default K"),
    ("9" * 5000, "unreadable default K"), ("\u0663", "unreadable default K"),
])
def test_default_k_is_bounded(tmp_path: Path, k: str, why: str) -> None:
    proto = onnx.load_from_string(tiny_model("iqn"))
    meta = {p.key: p.value for p in proto.metadata_props if p.key != META["model_id"]}
    meta[META["default_k"]] = k
    from asvnav.export.metadata import stamp

    path = _file(tmp_path, "k.onnx", stamp(proto, meta)[0])
    with pytest.raises(ModelError, match=why):
        OnnxModel.load(path)


def test_policy_k_argument_is_bounded() -> None:
    model = OnnxModel.load(SHIPPED["iqn"])
    for bad in (MAX_K + 1, 2_000_000):
        with pytest.raises(ValueError, match="K"):
            IQNPolicy(model, K=bad)
    assert IQNPolicy(model, K=MAX_K).K == MAX_K


# ------------------------------------------------------------------------ probing


def test_the_probe_set_is_the_exports_check_set() -> None:
    stored = model_checks.probe_observations()
    fresh = model_checks.verification_observations(model_checks.PROBE_ROWS,
                                                   model_checks.PROBE_SEED)
    np.testing.assert_array_equal(stored[:-1], fresh.astype(np.float32))
    assert not stored[-1].any()
    assert np.mean(np.any(stored[:, 4:] != 0, axis=1)) > 0.5  # obstacles/vessels in sight


def test_a_model_giving_nan_on_real_observations_is_refused(tmp_path: Path) -> None:
    for algo in ("dqn", "iqn"):
        path = _file(tmp_path, f"nan-{algo}.onnx", tiny_model(algo, "sqrt"))
        with pytest.raises(ModelError, match="non-finite q|non-finite quantiles") as info:
            OnnxModel.load(path)
        assert "realistic observations" in str(info.value) and str(path) in str(info.value)


def test_the_shipped_models_pass_the_probe() -> None:
    for path in SHIPPED.values():
        model = OnnxModel.load(path)
        assert model.probed and model.probe_problem() is None


def test_a_model_that_skipped_load_is_probed_before_it_decides_or_swaps(tmp_path: Path) -> None:
    good = OnnxModel.load(_file(tmp_path, "good.onnx", tiny_model("dqn")))
    bad_path = _file(tmp_path, "bad.onnx", tiny_model("dqn", "sqrt"))
    import onnxruntime as ort

    session = ort.InferenceSession(bad_path.read_bytes(), learned.session_options(),
                                   providers=["CPUExecutionProvider"])
    unchecked = OnnxModel(bad_path, good.model_id, dict(good.metadata), "dqn", 1, session)
    assert not unchecked.probed
    with pytest.raises(ModelError, match="non-finite"):
        DQNPolicy(unchecked)
    policy = DQNPolicy(good)
    with pytest.raises(ModelError, match="non-finite"):
        policy.swap_model(unchecked)
    assert policy.model is good


# ------------------------------------------------------------------- decision time


@pytest.mark.parametrize("algo", ["dqn", "iqn"])
def test_non_finite_q_at_decision_gives_hold_and_is_counted(tmp_path: Path, algo: str) -> None:
    model = OnnxModel.load(_file(tmp_path, "trigger.onnx", tiny_model(algo, "trigger")))
    policy = DQNPolicy(model) if algo == "dqn" else IQNPolicy(model, risk="adaptive")
    obs = _realistic(6)
    normal = policy.act(obs)
    assert not np.all(normal == HOLD_ACTION) and policy.nonfinite_q == 0
    obs[[1, 4], 0] = 5000.0  # goal_x beyond 1000: the model's Q turns NaN
    acts = policy.act(obs)
    assert acts[1] == acts[4] == HOLD_ACTION
    assert np.array_equal(np.delete(acts, [1, 4]), np.delete(normal, [1, 4]))
    assert policy.nonfinite_q == 2
    for row in obs[[1, 4]]:  # B = 1 (the vessel's case) takes another path
        assert policy.act(row[None, :])[0] == HOLD_ACTION
    assert policy.nonfinite_q == 4
    a, info = policy.act_with_info(obs[1:2])
    assert a[0] == HOLD_ACTION and not np.isfinite(info["q"]).all()
    acts, scores = policy.act_scores(obs[1:2])
    assert acts[0] == HOLD_ACTION and policy.nonfinite_q == 6
    if algo == "iqn":
        keyed = policy.act_keyed(obs[1:2], np.array([[0, 0, 7]]))
        assert keyed[0] == HOLD_ACTION and policy.nonfinite_q == 7


def test_a_shielded_policy_counts_non_finite_q_of_its_base(tmp_path: Path) -> None:
    from asvnav.policies.base import make_policy

    path = _file(tmp_path, "trigger.onnx", tiny_model("dqn", "trigger"))
    policy = make_policy("dqn+shield", model=path)
    obs = _realistic(3)
    obs[1, 0] = 5000.0
    policy.act_keyed(obs, np.array([[0, 0, 1], [0, 1, 1], [0, 2, 1]]))
    assert policy.nonfinite_q == 1  # the vessel runtime reads it through the wrapper


@pytest.mark.parametrize("algo", ["dqn", "iqn"])
def test_observations_beyond_float32_are_held_like_non_finite_ones(algo: str) -> None:
    policy = DQNPolicy(SHIPPED["dqn"]) if algo == "dqn" else IQNPolicy(SHIPPED["iqn"])
    obs = _realistic(4)
    base = policy.act(obs)
    for bad in (1e300, -1e300, np.inf, np.nan):
        x = obs.copy()
        x[2, 5] = bad
        before = policy.nonfinite_obs
        with _no_check():
            acts = policy.act(x)
        assert acts[2] == HOLD_ACTION, bad
        assert np.array_equal(np.delete(acts, 2), np.delete(base, 2))
        assert policy.nonfinite_obs == before + 1
        with _no_check():
            assert policy.act(x[2:3])[0] == HOLD_ACTION
    big = obs.copy()
    big[0, 0] = 3e38  # finite in float32: decided as usual
    assert policy.act(big).shape == (4,)


class _no_check:
    """A context that lets numpy's overflow-in-cast RuntimeWarning pass silently."""

    def __enter__(self) -> None:
        import warnings

        self._w = warnings.catch_warnings()
        self._w.__enter__()
        warnings.simplefilter("ignore", RuntimeWarning)

    def __exit__(self, *exc: object) -> None:
        self._w.__exit__(*exc)


def test_decode_obs_counts_beyond_float32_as_non_finite() -> None:
    obs = _realistic(1)[0]
    for bad in (1e300, -3.5e38, np.inf, np.nan):
        x = obs.copy()
        x[7] = bad
        payload = P.encode_obs("r", 0, 0, 1, x)
        assert P.decode_obs(payload, strict=False).finite is False
        with pytest.raises(P.ProtocolError):
            P.decode_obs(payload)
    x = obs.copy()
    x[7] = 3.4e38
    assert P.decode_obs(P.encode_obs("r", 0, 0, 1, x)).finite


# --------------------------------------------------------------------- hypothesis


_GOOD = tiny_model("dqn")
FUZZ = settings(max_examples=150, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


def _only_model_errors(tmp: Path, data: bytes) -> None:
    path = tmp / "m.onnx"
    path.write_bytes(data)
    try:
        model = OnnxModel.load(path)
    except ModelError as exc:  # one printable line (no newline or terminal escape), short
        assert str(exc).isprintable() and len(str(exc)) < 1200, str(exc)[:2000]
        return
    # accepted: then it decides, and never anything but 0..8
    acts = DQNPolicy(model).act(_realistic(8)) if model.algo == "dqn" else IQNPolicy(
        model).act(_realistic(8))
    assert np.all((acts >= 0) & (acts < 9))


def _damaged(data) -> bytes:
    """A real model with bytes overwritten, inserted or cut, or random bytes."""
    kind = data.draw(st.sampled_from(["overwrite", "insert", "truncate", "random"]))
    raw = _GOOD
    if kind == "random":
        raw = data.draw(st.binary(max_size=2000))
    elif kind == "truncate":
        raw = raw[: data.draw(st.integers(0, len(raw)))]
    else:
        for _ in range(data.draw(st.integers(1, 4))):
            pos = data.draw(st.integers(0, len(raw) - 1))
            junk = data.draw(st.binary(min_size=1, max_size=8))
            raw = (raw[:pos] + junk + raw[pos + (len(junk) if kind == "overwrite" else 0):])
    return raw


@FUZZ
@given(data=st.data())
def test_fuzz_damaged_models_give_only_model_errors(tmp_path: Path, data) -> None:
    _only_model_errors(tmp_path, _damaged(data))


_METADATA_VALUES = st.one_of(st.text(max_size=30), st.sampled_from(
    ["0", "-1", "2000000", "1e309", "nan", "[]", "{}", "null", '{"a": [1], "w": [2]}',
     layout_json()[:-2], action_table_json().replace("0.4", "NaN"), "iqn", "dqn", "2",
     # nested past Python's recursion limit; an integer past float64; terminal escapes
     "[" * 5000 + "]" * 5000, '{"a": [' * 3000, '{"a": [1' + "0" * 400 + '], "w": [1]}',
     action_table_json().replace("0.4", "1" + "0" * 400, 1), "\x1b[2J\x1b]0;x\x07"]))


@FUZZ
@given(data=st.data())
def test_fuzz_model_metadata_gives_only_model_errors(tmp_path: Path, data) -> None:
    """A real model whose metadata values are replaced (re-stamped: the id matches)."""
    from asvnav.export.metadata import stamp

    algo = data.draw(st.sampled_from(["dqn", "iqn"]))
    proto = onnx.load_from_string(tiny_model(algo, data.draw(st.sampled_from(
        ["plain", "sqrt", "trigger"]))))
    meta = {p.key: p.value for p in proto.metadata_props if p.key != META["model_id"]}
    for key in data.draw(st.lists(st.sampled_from(sorted(META)), min_size=1, max_size=3)):
        meta[META[key]] = data.draw(_METADATA_VALUES)
    _only_model_errors(tmp_path, stamp(proto, meta)[0])


@FUZZ
@given(data=st.data())
def test_fuzz_model_metadata_with_any_model_id_gives_only_model_errors(tmp_path: Path,
                                                                       data) -> None:
    """Metadata values, the model id among them, written as they are (not re-stamped)."""
    proto = onnx.load_from_string(tiny_model(data.draw(st.sampled_from(["dqn", "iqn"]))))
    meta = {p.key: p.value for p in proto.metadata_props}
    for key in data.draw(st.lists(st.sampled_from(sorted(META)), min_size=1, max_size=3)):
        meta[META[key]] = data.draw(st.one_of(_METADATA_VALUES, st.text(max_size=70000)))
    del proto.metadata_props[:]
    for k, v in meta.items():
        proto.metadata_props.add(key=k, value=v)
    _only_model_errors(tmp_path, proto.SerializeToString())


def test_hostile_metadata_texts_print_escaped_in_load_errors(tmp_path: Path) -> None:
    """The texts a load error quotes from the file (a model id with a newline, as the fuzz
    test once drew; a 64 KiB algorithm name; terminal escapes) come out escaped and cut."""
    from asvnav.export.metadata import stamp

    proto = onnx.load_from_string(tiny_model("dqn"))
    meta = {p.key: p.value for p in proto.metadata_props if p.key != META["model_id"]}
    good, _ = stamp(proto, meta)
    bad = onnx.load_from_string(good)
    for p in bad.metadata_props:
        if p.key == META["model_id"]:
            p.value = "\n0aba0ff\x1b[2J"
    path = tmp_path / "id.onnx"
    path.write_bytes(bad.SerializeToString())
    with pytest.raises(ModelError, match=r"recorded model id \\n0aba0ff\\x1b\[2J: the file"):
        OnnxModel.load(path)
    for key, value, why in (("algo", "x" * 60000 + "\n", "unknown algorithm 'xxx"),
                            ("format_version", "\x1b]0;1\x07" + "9" * 60000,
                             "format version")):
        path = tmp_path / f"{key}.onnx"
        path.write_bytes(stamp(proto, {**meta, META[key]: value})[0])
        with pytest.raises(ModelError, match=why) as exc:
            OnnxModel.load(path)
        assert str(exc.value).isprintable() and len(str(exc.value)) < 400


def test_onnxruntime_errors_quoting_the_graph_print_escaped(tmp_path: Path) -> None:
    """onnxruntime's load and run errors quote node names and op types from the file; a
    model's errors carry them escaped and cut."""
    proto = onnx.load_from_string(tiny_model("dqn"))
    node = proto.graph.node[0]
    node.name = "n\x1b]0;owned\x07" + "x" * 5000
    node.op_type = "Bogus\x1b[2J"
    path = tmp_path / "op.onnx"
    path.write_bytes(proto.SerializeToString())
    with pytest.raises(ModelError, match="onnxruntime cannot load it") as exc:
        OnnxModel.load(path)
    assert str(exc.value).isprintable() and len(str(exc.value)) < 600, str(exc.value)[:300]
    assert r"\x1b" in str(exc.value)


@pytest.mark.slow
@settings(max_examples=5000, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_fuzz_damaged_models_long(tmp_path: Path, data) -> None:
    _only_model_errors(tmp_path, _damaged(data))


def test_deep_or_huge_metadata_is_a_model_error_and_model_info_escapes(tmp_path: Path,
                                                                        capsys) -> None:
    """Metadata a Python parser chokes on (nesting past the recursion limit, an integer past
    float64) is a ModelError; texts of an accepted model print escaped in `model info`."""
    from asvnav.cli import main
    from asvnav.export.metadata import stamp

    proto = onnx.load_from_string(tiny_model("dqn"))
    meta = {p.key: p.value for p in proto.metadata_props if p.key != META["model_id"]}
    for key, value, why in (
            ("obs_layout", "[" * 5000 + "]" * 5000, "observation layout"),
            ("action_table", '{"a": [' * 3000, "action table"),
            ("action_table", action_table_json().replace("0.4", "1" + "0" * 400, 1),
             "action table")):
        path = tmp_path / f"{key}.onnx"
        path.write_bytes(stamp(proto, {**meta, META[key]: value})[0])
        with pytest.raises(ModelError, match=why):
            OnnxModel.load(path)
    path = tmp_path / "escapes.onnx"
    path.write_bytes(stamp(proto, {**meta, META["run_id"]: "\x1b]0;owned\x07\x1b[2Jrun"})[0])
    assert main(["model", "info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "\x1b" not in out and "\x07" not in out
    assert r"\x1b]0;owned\x07\x1b[2Jrun" in out
