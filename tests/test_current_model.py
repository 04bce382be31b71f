"""The safety layer's learned current predictor: its file (hostile until checked), the
features the layer feeds it, and the training command."""

from __future__ import annotations

import io
import json
import os
import zipfile

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from asvnav.policies.base import make_policy
from asvnav.policies.current_model import (
    DEFAULT_PATH,
    LAYERS,
    CurrentModelError,
    CurrentPredictor,
    GridSpec,
    load_current_model,
)
from asvnav.sim.generate import eval_level_stage, generate_for_stage


def _small(seed: int = 0, history: int = 8, size: int = 5) -> CurrentPredictor:
    rng = np.random.default_rng(seed)
    n_in, h, n_out = 5 * history, 16, 2 * size * size
    w = {"w0": rng.normal(size=(n_in, h)), "b0": rng.normal(size=h),
         "w1": rng.normal(size=(h, h)), "b1": rng.normal(size=h),
         "w2": rng.normal(size=(h, n_out)), "b2": rng.normal(size=n_out)}
    w = {k: v.astype(np.float32) for k, v in w.items()}
    return CurrentPredictor(GridSpec(history, size, 2.0, 5.0, 2.0), w)


def _npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _valid_arrays() -> dict[str, np.ndarray]:
    p = _small()
    meta = {"format": 1, "history": 8, "size": 5, "spacing": 2.0, "pos_scale": 5.0,
            "cur_scale": 2.0}
    return {"meta": np.array(json.dumps(meta)),
            **{k: p._w[k].astype(np.float32) for k in LAYERS}}


def test_a_saved_predictor_loads_and_predicts_the_same(tmp_path):
    p = _small(3)
    p.save(tmp_path / "c.npz")
    q = load_current_model(tmp_path / "c.npz")
    assert q.spec == p.spec
    x = np.random.default_rng(1).normal(size=(7, 8, 4))
    m = np.ones((7, 8))
    out = q.predict(x, m)
    assert out.shape == (7, 5, 5, 2)
    assert np.allclose(out, p.predict(x, m), atol=1e-4)


def test_the_shipped_predictor_loads_and_says_how_it_was_made():
    q = load_current_model()
    assert q.spec.history == 8 and q.spec.size == 15
    assert q.meta["trained_by"] == "asvnav train current"
    assert q.meta["validation_error"] < 0.6 * q.meta["constant_error"]


@pytest.mark.parametrize("change, reason", [
    (lambda a: a.pop("w2"), "members"),
    (lambda a: a.update(extra=np.zeros(1)), "members"),
    (lambda a: a.update(w1=a["w1"][:, :3]), "shape"),
    (lambda a: a.update(b2=np.full_like(a["b2"], np.nan)), "non-finite"),
    (lambda a: a.update(w0=a["w0"].astype(np.float64)), "float32"),
    (lambda a: a.update(meta=np.array("not json")), "Expecting value"),
    (lambda a: a.update(meta=np.array("[1]")), "JSON object"),
    (lambda a: a.update(meta=np.array(json.dumps({"format": 2}))), "format"),
    (lambda a: a.update(meta=np.array(json.dumps(
        {"format": 1, "history": 8.5, "size": 5, "spacing": 2, "pos_scale": 5,
         "cur_scale": 2}))), "history"),
    (lambda a: a.update(meta=np.array(json.dumps(
        {"format": 1, "history": 8, "size": 5, "spacing": float("nan"), "pos_scale": 5,
         "cur_scale": 2}))), "spacing"),
    (lambda a: a.update(meta=np.array(json.dumps(
        {"format": 1, "history": 8, "size": 10 ** 6, "spacing": 2, "pos_scale": 5,
         "cur_scale": 2}))), "size"),
    (lambda a: a.update(meta=np.zeros(3)), "one text"),
])
def test_a_bad_predictor_file_is_refused_in_one_line(tmp_path, change, reason):
    arrays = _valid_arrays()
    change(arrays)
    f = tmp_path / "bad.npz"
    f.write_bytes(_npz_bytes(arrays))
    with pytest.raises(CurrentModelError) as err:
        load_current_model(f)
    msg = str(err.value)
    assert "\n" not in msg and str(f) in msg and reason in msg, msg


def test_a_fifo_a_directory_a_missing_and_a_huge_file_are_refused(tmp_path):
    fifo = tmp_path / "fifo.npz"
    os.mkfifo(fifo)
    big = tmp_path / "big.npz"
    with open(big, "wb") as fh:
        fh.truncate(17_000_000)
    for path, why in ((fifo, "FIFO"), (tmp_path, "directory"), (tmp_path / "no.npz",
                                                                 "no such file"),
                      (big, "too large")):
        with pytest.raises(CurrentModelError, match=why):
            load_current_model(path)


def test_a_zip_bomb_is_refused_before_it_is_inflated(tmp_path):
    arrays = _valid_arrays()
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for k, v in arrays.items():
            member = io.BytesIO()
            np.save(member, v)
            data = member.getvalue()
            if k == "w2":
                data += b"\0" * 20_000_000  # compresses to almost nothing
            zf.writestr(f"{k}.npy", data)
    f = tmp_path / "bomb.npz"
    f.write_bytes(buf.getvalue())
    assert f.stat().st_size < 1_000_000
    with pytest.raises(CurrentModelError, match="uncompressed"):
        load_current_model(f)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_fuzzed_predictor_files_raise_only_the_projects_error(tmp_path_factory, data):
    raw = bytearray(_npz_bytes(_valid_arrays()))
    kind = data.draw(st.sampled_from(["flip", "truncate", "random"]))
    if kind == "flip":
        for _ in range(data.draw(st.integers(1, 20))):
            i = data.draw(st.integers(0, len(raw) - 1))
            raw[i] = data.draw(st.integers(0, 255))
    elif kind == "truncate":
        raw = raw[:data.draw(st.integers(0, len(raw) - 1))]
    else:
        raw = bytearray(data.draw(st.binary(max_size=4096)))
    f = tmp_path_factory.mktemp("fuzz") / "f.npz"
    f.write_bytes(bytes(raw))
    try:
        q = load_current_model(f)
    except CurrentModelError as exc:
        assert str(exc).isprintable() and len(str(exc)) < 1200, str(exc)[:300]
        return
    out = q.predict(np.zeros((1, q.spec.history, 4)), np.ones((1, q.spec.history)))
    assert np.isfinite(out).all()


class _Recorder(CurrentPredictor):
    """A predictor that records the layer's input."""

    def __init__(self) -> None:
        super().__init__(_small(size=2).spec, _small(size=2)._w)
        self.inputs: list[tuple[np.ndarray, np.ndarray]] = []

    def hidden(self, x: np.ndarray, mask: np.ndarray, scratch=None) -> np.ndarray:
        self.inputs.append((x.copy(), mask.copy()))
        return super().hidden(x, mask, scratch)


def test_the_layer_feeds_the_predictor_what_the_training_data_holds():
    """The features the layer builds from its memory (dead-reckoned heading, positions
    from the goal) equal those the training data computes from the simulator's state."""
    from asvnav.training.current_model import collect

    rng = np.random.default_rng(11)
    stage = eval_level_stage(4, True)
    scs = [generate_for_stage(rng, stage, level=4) for _ in range(3)]
    rec = _Recorder()
    pol = make_policy("adaptive-iqn+shield", seed=0, shield_current="linear+learned",
                      shield_current_model=rec)
    rec.inputs.clear()  # the layer's warm-up call
    d = collect(scs, GridSpec(8, 2, 2.0, 5.0, 2.0), pol)
    x, m, step = d.x, d.mask, d.keys[:, 2]
    xs = np.concatenate([a for a, _ in rec.inputs])
    ms = np.concatenate([b for _, b in rec.inputs])
    assert xs.shape == x.shape and len(x) > 1000
    assert np.array_equal(ms, m)
    # positions to 1e-6 m
    assert np.abs(xs[..., :2] - x[..., :2]).max() < 1e-6
    # currents rest on the own speed, estimated from the first ground velocity (which
    # holds the current too) and carried through the speed law: off by up to 0.5 m/s at
    # first, the error dies out over tens of seconds
    err = np.abs(xs[..., 2:] - x[..., 2:]).max(-1)[m > 0]
    late = np.broadcast_to(step[:, None] >= 40, m.shape)[m > 0]
    assert err.max() < 0.5
    assert err[late].max() < 0.05 and np.median(err[late]) < 0.005


@pytest.mark.parametrize("current", ["learned", "linear+learned"])
def test_learned_current_models_decide_and_report(current):
    from asvnav.policies.evaluate import rollout

    rng = np.random.default_rng(5)
    stage = eval_level_stage(4, True)
    scs = [generate_for_stage(rng, stage, level=4) for _ in range(4)]
    pol = make_policy("adaptive-iqn+shield", seed=0, shield_current=current)
    recs = rollout(scs, pol, keep_trajectories=False)
    assert pol.decisions > 500 and pol.interventions > 0
    assert sum(r["interventions"] for r in recs) == pol.interventions  # each one counted once


def test_a_current_model_file_without_a_learned_model_is_refused():
    with pytest.raises(ValueError, match="current_model needs"):
        make_policy("apf+shield", shield_current="linear", shield_current_model=DEFAULT_PATH)


def test_the_oracle_field_is_used_once_and_checked():
    """The diagnostic hook of tools/shield_oracle.py: a given field replaces the model for
    one call; a field that pushes the vessel onto an obstacle makes its action unsafe."""
    pol = make_policy("apf+shield", shield_current="linear")
    obs = np.zeros((1, 39))
    obs[0, 0] = 30.0  # goal ahead
    obs[0, 4:7] = (0.0, 4.0, 1.0)  # an obstacle 4 m to port, radius 1
    calm = pol.act_with_info(obs)[1]["shield_safe"][0]
    assert calm.all()
    # a strong vortex 2 m ahead whose flow runs towards port (+y, 4 m/s) at the vessel
    field = np.array([[[2.0, 0.0, 8.0, 0.5]]])
    pol.oracle_field = (field, np.array([1]))
    pushed = pol.act_with_info(obs)[1]["shield_safe"][0]
    assert pol.oracle_field is None and not pushed.all()
    assert pol.act_with_info(obs)[1]["shield_safe"][0].all()  # the next call: no field
    pol.oracle_field = (np.zeros((2, 1, 4)), np.array([1]))
    with pytest.raises(ValueError, match="oracle_field"):
        pol.act(obs)


def test_train_current_writes_a_predictor_that_beats_a_constant_current(tmp_path, capsys):
    """`train current` writes a predictor whose validation error (the one it prints) is
    below a constant current's; an existing --out is kept unless --overwrite."""
    from asvnav.cli import main

    out = tmp_path / "c.npz"
    argv = ["train", "current", "--out", str(out), "--episodes", "3", "--epochs", "2",
            "--no-progress"]
    assert main(argv) == 0
    q = load_current_model(out)
    assert q.meta["trained_by"] == "asvnav train current" and q.meta["epochs"] == 2
    assert q.meta["validation_error"] < q.meta["constant_error"]
    said = capsys.readouterr().out
    assert f"validation error {q.meta['validation_error']:.4f} (m/s)^2 against " \
           f"{q.meta['constant_error']:.4f} for a constant current" in said, said
    before = out.read_bytes()
    assert main(argv) == 2
    assert capsys.readouterr().err == (f"asvnav: error: {out} exists: use --overwrite to "
                                       "replace it\n")
    assert out.read_bytes() == before
    assert main([*argv, "--seed", "1", "--overwrite"]) == 0
    assert out.read_bytes() != before and load_current_model(out).meta["epochs"] == 2


def test_the_layers_grid_points_are_the_predictors_grid():
    """The layer computes only the grid points its prediction reads (`_grid_point`, from
    the last hidden layer): each agrees with `predict`'s to float32 precision (it sums
    exact float64 products), and `hidden` with reused buffers equals a fresh call."""
    from asvnav.policies.shield import _grid_point

    p = load_current_model(None)
    rng = np.random.default_rng(5)
    x = rng.normal(size=(3, p.spec.history, 4))
    m = (rng.random((3, p.spec.history)) < 0.8).astype(float)
    grid = p.predict(x, m)
    assert np.abs(grid).max() > 0.05  # a field, not zeros
    buf = p.scratch(3)
    hid = p.hidden(x, m, buf)
    assert np.array_equal(hid, p.hidden(x, m)) and hid is buf[2]
    w2g, b2g = p.out_weights()
    G = p.spec.size
    for b in range(3):
        got = np.full((G, G, 2), np.nan)
        done = np.zeros((G, G), dtype=np.bool_)
        for i, j in rng.permutation([(i, j) for i in range(G) for j in range(G)]):
            _grid_point(got, done, hid[b], w2g, b2g, int(i), int(j))
        assert done.all()
        assert np.abs(got - grid[b]).max() < 1e-5
        got[0, 0, :] = 99.0  # a point already done is left as it is
        _grid_point(got, done, hid[b], w2g, b2g, 0, 0)
        assert (got[0, 0] == 99.0).all()


def test_weights_beyond_the_bound_are_refused(tmp_path):
    """Finite but huge weights could overflow the float32 network: refused."""
    from asvnav.policies.current_model import MAX_WEIGHT

    p = _small()
    w = {k: v.copy() for k, v in p._w.items()}
    w["w1"][0, 0] = 2 * MAX_WEIGHT
    with pytest.raises(ValueError, match="beyond"):
        CurrentPredictor(p.spec, w)
