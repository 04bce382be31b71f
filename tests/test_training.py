"""Training: losses and TD targets by hand, replay, config/CLI, end-to-end runs, resume,
learning on an easy setting, bad input."""

from __future__ import annotations

import copy
import dataclasses
import json
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from asvnav.cli import main as cli_main
from asvnav.errors import UserError
from asvnav.sim.generate import generate_scenario
from asvnav.training import config as C
from asvnav.training.checkpoint import load_checkpoint, network_from_checkpoint
from asvnav.training.evaluation import evaluate_network, greedy_actions
from asvnav.training.networks import build_network
from asvnav.training.replay import ReplayBuffer
from asvnav.training.trainer import (
    dqn_loss,
    dqn_target,
    dqn_td_target,
    draw_taus,
    iqn_loss,
    iqn_target,
    iqn_td_target,
    linear_schedule,
    quantile_huber_loss,
    run_name,
    train,
    updates_owed,
)

# ------------------------------------------------------------------ losses and targets


def test_quantile_huber_loss_by_hand() -> None:
    # pred Z_tau_i = (0, 1) at tau = (0.25, 0.75); targets (0.5, 3):
    # delta = [[0.5, 3], [-0.5, 2]]; Huber(k=1) = [[.125, 2.5], [.125, 1.5]];
    # |tau - 1{delta<0}| = [[.25, .25], [.25, .75]] -> sum = 1.8125, / N' = 0.90625
    pred = torch.tensor([[0.0, 1.0]], requires_grad=True)
    target = torch.tensor([[0.5, 3.0]])
    taus = torch.tensor([[0.25, 0.75]])
    loss = quantile_huber_loss(pred, target, taus, kappa=1.0)
    assert loss.item() == pytest.approx(0.90625)
    # dL/dpred_i = -(1/N') sum_j w_ij clamp(delta_ij, -1, 1)
    loss.backward()
    assert pred.grad[0].tolist() == pytest.approx([-(0.25 * 0.5 + 0.25 * 1.0) / 2,
                                                   -(0.25 * -0.5 + 0.75 * 1.0) / 2])
    # kappa = 2: Huber/kappa = [[.0625, 2], [.0625, 1]] -> (.015625 + .5 + .015625 + .75) / 2
    assert quantile_huber_loss(pred, target, taus, kappa=2.0).item() == pytest.approx(0.640625)
    # batch mean: a second, identical row leaves the loss unchanged
    two = quantile_huber_loss(pred.detach().repeat(2, 1), target.repeat(2, 1), taus.repeat(2, 1))
    assert two.item() == pytest.approx(0.90625)


class _TableNet(torch.nn.Module):
    """A stub network returning a fixed table (IQN: [B, N', A]; DQN: [B, A])."""

    def __init__(self, table: list, algo: str) -> None:
        super().__init__()
        self.table = torch.nn.Parameter(torch.tensor(table))
        self.algo = algo

    def forward(self, obs: torch.Tensor, taus: torch.Tensor | None = None) -> torch.Tensor:
        return self.table


Z_NEXT = [[[1.0, 5.0, 2.0], [3.0, 0.0, 4.0]],  # b=0: mean over j (2, 2.5, 3) -> a' = 2
          [[0.0, 1.0, 0.0], [0.0, 1.0, 10.0]]]  # b=1: terminal
REWARD = torch.tensor([1.0, -1.0])
TERMINAL = torch.tensor([0.0, 1.0])


def test_iqn_targets_by_hand() -> None:
    net = _TableNet(Z_NEXT, "iqn")
    obs, taus = torch.zeros(2, 39), torch.zeros(2, 2)
    mean = iqn_target(net, obs, REWARD, TERMINAL, 0.5, taus, "mean")
    # b=0: r + gamma Z_j(s', a'=2) = 1 + 0.5 * (2, 4); b=1 terminal: r
    assert mean.tolist() == [[2.0, 3.0], [-1.0, -1.0]]
    pqm = iqn_target(net, obs, REWARD, TERMINAL, 0.5, taus, "per-quantile-max")
    # b=0: max over actions per sample: (5, 4) -> 1 + 0.5 * (5, 4)
    assert pqm.tolist() == [[3.5, 3.0], [-1.0, -1.0]]
    with pytest.raises(ValueError):
        iqn_target(net, obs, REWARD, TERMINAL, 0.5, taus, "bogus")


def test_dqn_target_and_loss_by_hand() -> None:
    target_net = _TableNet([[1.0, 5.0, 2.0], [7.0, 0.0, 0.0]], "dqn")
    y = dqn_target(target_net, torch.zeros(2, 39), REWARD, TERMINAL, 0.5)
    assert y.tolist() == [3.5, -1.0]  # 1 + 0.5 * 5; terminal -> r
    q_net = _TableNet([[0.0, 3.0, 0.0], [0.0, 0.0, -2.5]], "dqn")
    batch = (torch.zeros(2, 39), torch.tensor([1, 2]), REWARD, torch.zeros(2, 39), TERMINAL)
    cfg = C.TrainConfig(algo="dqn", gamma=0.5)
    assert dqn_td_target(target_net, batch, None, cfg).tolist() == [3.5, -1.0]
    loss, q = dqn_loss(q_net, batch, y, None, cfg)
    # Q(s,a) = (3, -2.5), targets (3.5, -1): |d| = (0.5, 1.5) -> Huber (0.125, 1.0), mean
    assert loss.item() == pytest.approx((0.125 + 1.0) / 2)
    assert q.item() == pytest.approx(0.25)


@pytest.mark.parametrize("target", ["mean", "per-quantile-max"])
def test_fused_iqn_backward_equals_autograd(target: str) -> None:
    torch.manual_seed(0)
    net = build_network("iqn")
    target_net = copy.deepcopy(net)
    with torch.no_grad():
        for p in target_net.parameters():
            p.add_(0.05 * torch.randn_like(p))
    B = 32
    batch = (torch.randn(B, 39), torch.randint(0, 9, (B,)), torch.randn(B) * 3,
             torch.randn(B, 39), (torch.rand(B) < 0.3).float())
    out = {}
    for fused in (False, True):
        cfg = C.TrainConfig(fused_backward=fused, kappa=0.7, target=target)
        taus, target_taus = draw_taus(cfg, B, torch.Generator().manual_seed(3))
        with torch.no_grad():
            y = iqn_td_target(target_net, batch, target_taus, cfg)
        assert y.shape == (B, 8)
        net.zero_grad()
        loss, q = iqn_loss(net, batch, y, taus, cfg)
        loss.backward()
        out[fused] = (loss.item(), q.item(), [p.grad.clone() for p in net.parameters()])
    assert out[True][0] == pytest.approx(out[False][0], rel=1e-5)
    assert out[True][1] == pytest.approx(out[False][1], rel=1e-4, abs=1e-6)
    for a, b in zip(out[False][2], out[True][2], strict=True):
        torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-6)
    assert any(g.abs().max() > 0 for g in out[True][2])


def test_schedules_and_update_ratio() -> None:
    assert linear_schedule(0.6, 0.05, 100, 0) == 0.6
    assert linear_schedule(0.6, 0.05, 100, 50) == pytest.approx(0.325)
    assert linear_schedule(0.6, 0.05, 100, 500) == pytest.approx(0.05)
    cfg = C.TrainConfig()
    assert updates_owed(2000, cfg) == 0
    assert updates_owed(2004, cfg) == 1
    assert updates_owed(6_000_000, cfg) == (6_000_000 - 2000) // 4


def test_greedy_actions_mean_over_quantiles() -> None:
    torch.manual_seed(1)
    net = build_network("iqn")
    obs = torch.randn(70, 39)  # more than one chunk
    gen = torch.Generator().manual_seed(4)
    acts = greedy_actions(net, obs, 32, 1.0, gen)
    taus = torch.rand(1, 32, generator=torch.Generator().manual_seed(4)).expand(70, 32)
    with torch.no_grad():
        expected = net(obs, taus).mean(1).argmax(-1)
    assert torch.equal(acts, expected)
    dqn = build_network("dqn")
    with torch.no_grad():
        assert torch.equal(greedy_actions(dqn, obs), dqn(obs).argmax(-1))


# ------------------------------------------------------------------ replay, config


def test_replay_ring_sample_and_roundtrip(tmp_path: Path) -> None:
    rb = ReplayBuffer(5)
    for k in range(3):  # 9 rows through a 5-row ring: rows 4..8 survive
        rows = np.arange(3 * k, 3 * k + 3)
        rb.add(np.repeat(rows[:, None], 39, 1).astype(np.float32), rows % 9,
               rows.astype(np.float32), -np.repeat(rows[:, None], 39, 1).astype(np.float32),
               rows % 2 == 0)
    assert len(rb) == 5 and rb.pos == 4
    assert sorted(rb.reward.tolist()) == [4, 5, 6, 7, 8]
    obs, act, rew, nobs, term = rb.sample(np.random.default_rng(0), 64)
    assert obs.shape == (64, 39) and act.dtype == np.int64 and term.dtype == np.float32
    assert np.array_equal(obs[:, 0], rew) and np.array_equal(nobs[:, 0], -rew)
    assert np.array_equal(term, (rew % 2 == 0).astype(np.float32))
    rb.save(tmp_path / "r.npz", step=77)
    rb2 = ReplayBuffer(5)
    assert rb2.load(tmp_path / "r.npz") == 77
    assert np.array_equal(rb2.obs, rb.obs) and (rb2.pos, rb2.size) == (rb.pos, rb.size)
    with pytest.raises(ValueError, match="capacity"):
        ReplayBuffer(6).load(tmp_path / "r.npz")
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="unreadable"):
        rb2.load(tmp_path / "bad.npz")


def _replay_file(path: Path, **changes: object) -> Path:
    """A 3-row replay file of a 5-row buffer saved at step 7, with arrays replaced."""
    rb = ReplayBuffer(5)
    rb.add(np.ones((3, 39), np.float32), np.array([0, 4, 8]), np.ones(3, np.float32),
           np.ones((3, 39), np.float32), np.array([True, False, True]))
    rb.save(path, step=7)
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays.update(changes)  # type: ignore[arg-type]
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)  # type: ignore[arg-type]
    return path


def _npy_bytes(header_shape: tuple[int, ...], dtype: str = "<f4") -> bytes:
    """An npy member whose header claims `header_shape` but holds no data."""
    import io

    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": dtype, "fortran_order": False,
                                               "shape": header_shape})
    return buf.getvalue()


@pytest.mark.parametrize("change, msg", [
    ({"capacity": np.array([1, 2])}, "capacity is int64 (2,)"),
    ({"capacity": np.int64(6)}, "replay capacity 6 != 5"),
    ({"obs": np.float32(1.0)}, "obs is float32 ()"),
    ({"obs": np.ones((3, 38), np.float32)}, "obs is float32 (3, 38)"),
    ({"obs": np.ones((3, 39), np.float64)}, "obs is float64"),
    ({"reward": np.array([1.0, np.nan, 0.0], np.float32)}, "reward holds NaN"),
    ({"action": np.array([0, 9, 1], np.uint8)}, "action is outside 0..8"),
    ({"size": np.int64(6)}, "inconsistent sizes"),
    ({"pos": np.int64(-1)}, "inconsistent sizes"),
    ({"terminal": np.array(["a", "b", "c"])}, "terminal is <U1"),
    ({"format": np.array(b"asvnav-replay-1")}, "not an asvnav replay file"),
    ({"format": np.array([1.5])}, "format is float64 (1,)"),
    ({"step": np.array("x")}, "step is <U1"),
])
def test_replay_load_refuses_damaged_arrays(tmp_path: Path, change: dict, msg: str) -> None:
    """A damaged replay file is a ValueError naming what is wrong (the trainer then refills
    the buffer with a warning), never a TypeError; the buffer is left as it was."""
    path = _replay_file(tmp_path / "r.npz", **change)
    rb = ReplayBuffer(5)
    with pytest.raises(ValueError, match="r.npz: ") as info:
        rb.load(path)
    assert msg in str(info.value), info.value
    assert len(rb) == 0 and rb.pos == 0 and not rb.obs.any()


def test_replay_load_checks_headers_before_reading(tmp_path: Path) -> None:
    """An npy header that claims 10^12 rows (or a huge string) is refused from the header,
    nothing allocated; a file beyond a full buffer's size, a FIFO and a directory are
    refused before reading."""
    import os
    import zipfile

    def replaced(name: str, member: bytes) -> Path:
        path = _replay_file(tmp_path / "r.npz")
        with zipfile.ZipFile(path) as zf:
            members = {n: zf.read(n) for n in zf.namelist()}
        members[name] = member
        with zipfile.ZipFile(path, "w") as zf:
            for n, b in members.items():
                zf.writestr(n, b)
        return path

    with pytest.raises(ValueError, match=r"obs is float32 \(1000000000000, 39\)"):
        ReplayBuffer(5).load(replaced("obs.npy", _npy_bytes((10**12, 39))))
    with pytest.raises(ValueError, match="format is <U100000"):
        ReplayBuffer(5).load(replaced("format.npy", _npy_bytes((), "<U100000")))
    with pytest.raises(ValueError, match="unreadable replay file"):
        ReplayBuffer(5).load(replaced("step.npy", b"\x93NUMPY\x09\x00junk"))
    big = tmp_path / "big.npz"
    big.write_bytes(b"\0" * (ReplayBuffer(5).max_file_bytes() + 1))
    with pytest.raises(ValueError, match="file too large"):
        ReplayBuffer(5).load(big)
    os.mkfifo(tmp_path / "fifo.npz")  # np.load of it blocked for ever
    with pytest.raises(ValueError, match="not a regular file"):
        ReplayBuffer(5).load(tmp_path / "fifo.npz")
    with pytest.raises(ValueError, match="directory"):
        ReplayBuffer(5).load(tmp_path)


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_fuzz_replay_load(tmp_path: Path, data: st.DataObject) -> None:
    """Damaged bytes or replaced arrays of a replay file: load gives the saved step or a
    ValueError, nothing else, and a refused file leaves the buffer untouched."""
    keys = ["format", "step", "capacity", "pos", "size", "obs", "next_obs", "action",
            "reward", "terminal"]
    values = st.sampled_from([np.int64(3), np.int64(-5), np.array([1, 2]), np.float32(1),
                              np.array("x"), np.ones((3, 39), np.float32),
                              np.full(3, np.inf, np.float32), np.zeros(3, np.uint8),
                              np.zeros((0,), np.bool_), np.ones((2, 2, 2)),
                              np.array([True, False, True]), np.int64(2**62)])
    change = data.draw(st.dictionaries(st.sampled_from(keys), values, max_size=3))
    path = _replay_file(tmp_path / "r.npz", **change)
    raw = bytearray(path.read_bytes())
    for at, byte in data.draw(st.lists(st.tuples(st.integers(0, len(raw) - 1),
                                                 st.integers(0, 255)), max_size=4)):
        raw[at] = byte
    if data.draw(st.booleans()):
        raw = raw[:data.draw(st.integers(0, len(raw)))]
    path.write_bytes(bytes(raw))
    rb = ReplayBuffer(5)
    try:
        step = rb.load(path)
    except ValueError:
        assert len(rb) == 0 and not rb.obs.any()
        return
    assert step >= 0 and len(rb) <= 5 and np.isfinite(rb.obs).all()


def test_config_docs_cli_and_validation(capsys: pytest.CaptureFixture) -> None:
    docs = C.field_docs()
    names = [f.name for f in dataclasses.fields(C.TrainConfig)]
    assert set(docs) == set(names) and all(docs.values())
    with pytest.raises(SystemExit):
        cli_main(["train", "--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    for name in names:
        assert "--" + name.replace("_", "-") in help_text
        assert " ".join(docs[name].split())[:40] in help_text
    cfg = C.TrainConfig()
    assert (cfg.batch_size, cfg.buffer_size, cfg.learning_rate, cfg.gamma) == (32, 10**6, 1e-4,
                                                                               0.99)
    assert (cfg.train_freq, cfg.learning_starts, cfg.target_update_freq) == (4, 2000, 10_000)
    assert (cfg.eps_start, cfg.eps_end, cfg.eps_fraction, cfg.max_grad_norm) == (0.6, 0.05,
                                                                                 0.25, 0.5)
    assert (cfg.n_quantiles, cfg.n_target_quantiles, cfg.n_action_quantiles) == (8, 8, 32)
    assert (cfg.total_steps, cfg.eval_every, cfg.kappa, cfg.cvar) == (6_000_000, 60_000, 1, 1)
    assert C.from_dict(C.to_dict(cfg)) == cfg
    with pytest.raises(ValueError, match="unknown config keys"):
        C.from_dict({"bogus": 1})
    with pytest.raises(ValueError, match="should be int"):
        C.from_dict({"n_envs": "4"})
    with pytest.raises(ValueError, match="schedule"):
        C.validate(C.TrainConfig(schedule="7y8"))
    st = C.resolve_schedule("1x0x0,7x8x8@35", 100)
    assert [(s.n_vessels, s.n_cores, s.n_obstacles, s.min_start_goal, s.steps) for s in st] == \
        [(1, 0, 0, 40.0, 50), (7, 8, 8, 35.0, 50)]
    assert C.resolve_schedule("paper", 1)[5].n_obstacles == 8
    assert run_name(C.TrainConfig(seed=3), 0).startswith("paper__iqn__3__")


# ------------------------------------------------------------------ evaluation


class _SteerNet(torch.nn.Module):
    """A DQN-like stub: Q is highest for 'accelerate, turn toward the goal'."""

    algo = "dqn"

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        bearing = torch.atan2(obs[:, 1], obs[:, 0])
        w = torch.where(bearing > 0.05, 2, torch.where(bearing < -0.05, 0, 1))
        speed = torch.hypot(obs[:, 2], obs[:, 3])
        dist = torch.hypot(obs[:, 0], obs[:, 1])
        a = torch.where(speed < torch.clamp(dist / 4, 0.3, 1.5), 2, 0)
        return torch.nn.functional.one_hot(a * 3 + w, 9).float()


def test_evaluate_network_success_and_failure() -> None:
    rng = np.random.default_rng(0)
    scs = [generate_scenario(rng, 1, 0, 0, 20.0) for _ in range(4)]
    res = evaluate_network(_SteerNet(), scs, [0, 0, 1, 1], time_limit=300)
    assert res["success_rate"] == 1.0 and res["stage2/success_rate"] == 1.0
    assert res["time"] > 5 and res["energy"] > 0 and res["mean_return"] > 50

    class Spin(torch.nn.Module):
        algo = "dqn"

        def forward(self, obs: torch.Tensor) -> torch.Tensor:
            return torch.nn.functional.one_hot(torch.zeros(len(obs), dtype=torch.long), 9)

    res = evaluate_network(Spin(), scs, [0] * 4, time_limit=30)
    assert res["success_rate"] == 0.0 and res["timeout_rate"] == 1.0 and res["time"] is None


# ------------------------------------------------------------------ end to end


def tiny(**kw: object) -> C.TrainConfig:
    """A few-thousand-step config on a light schedule with a tiny evaluation."""
    base = dict(schedule="3x2x1", total_steps=2400, n_envs=8, learning_starts=400,
                eval_every=1200, eval_per_stage=2, eval_time_limit=100, buffer_size=20_000,
                target_update_freq=400, log_every=400, time_limit=200, save_replay=True)
    base.update(kw)
    return C.TrainConfig(**base)  # type: ignore[arg-type]


def _params(path: Path) -> dict:
    ck = load_checkpoint(path / "checkpoints/latest.pt")
    return {"model": ck["model"], "target": ck["target_model"], "opt": ck["optimizer"],
            "counters": ck["counters"]}


def _same(a: dict, b: dict) -> bool:
    return (all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])
            and all(torch.equal(a["target"][k], b["target"][k]) for k in a["target"])
            and all(torch.equal(x["exp_avg"], y["exp_avg"]) for x, y in
                    zip(a["opt"]["state"].values(), b["opt"]["state"].values(), strict=True))
            and a["counters"]["n_updates"] == b["counters"]["n_updates"])


@pytest.fixture(scope="module")
def straight_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run = tmp_path_factory.mktemp("runs") / "straight"
    summary = train(tiny(), run, progress=False)
    assert summary["finished"] and summary["step"] == 2400
    return run


def test_end_to_end_writes_metrics_and_checkpoints(straight_run: Path) -> None:
    run = straight_run
    assert C.from_dict(json.loads((run / "config.json").read_text())) == tiny()
    for f in ("checkpoints/latest.pt", "checkpoints/best.pt", "checkpoints/replay.npz"):
        assert (run / f).is_file(), f
    rows = [json.loads(line) for line in (run / "metrics.jsonl").open()]
    evals = [r for r in rows if "eval/success_rate" in r]
    assert [r["step"] for r in evals] == [1200, 2400]
    for key in ("eval/mean_return", "eval/time", "eval/energy", "eval/stage1/success_rate"):
        assert key in evals[-1]
    charts = [r for r in rows if "charts/epsilon" in r]
    assert all(r["step"] % 400 == 0 for r in charts) and charts[-1]["step"] == 2400
    assert "losses/td_loss" in charts[-1] and "charts/steps_per_s" in charts[-1]
    assert charts[0]["charts/epsilon"] > charts[-1]["charts/epsilon"]
    ck = load_checkpoint(run / "checkpoints/latest.pt")
    cfg = tiny()
    # the paper's ratio: (S - learning_starts) / train_freq gradient steps after S steps
    assert ck["counters"]["n_updates"] == updates_owed(2400, cfg) == (2400 - 400) // 4
    assert ck["step"] == 2400 and ck["config"] == C.to_dict(cfg)
    best = load_checkpoint(run / "checkpoints/best.pt")
    assert best["eval_success_rate"] == max(r["eval/success_rate"] for r in evals)
    net = network_from_checkpoint(ck)
    assert not net.training, "the rebuilt network must be in eval mode"
    state = net.state_dict()
    assert state.keys() == ck["model"].keys()
    assert all(torch.equal(state[k], ck["model"][k]) for k in state)
    # trained weights, not a fresh initialisation (and not the target network's copy)
    assert any(not torch.equal(state[k], build_network(ck["algo"], ck.get("net_params"))
                               .state_dict()[k]) for k in state)


def test_resume_is_bit_exact(straight_run: Path, tmp_path: Path) -> None:
    run = tmp_path / "split"
    first = train(tiny(), run, progress=False, until=1200)
    assert not first["finished"] and first["step"] == 1200
    train(tiny(), run, resume=True, progress=False)
    assert _same(_params(straight_run), _params(run))
    strip = lambda rows: [{k: v for k, v in r.items()  # noqa: E731
                           if k not in ("time", "charts/steps_per_s", "eval/seconds",
                                        "charts/cpu_ms_per_step")}
                          for r in rows if "event" not in r]
    a = [json.loads(x) for x in (straight_run / "metrics.jsonl").open()]
    b = [json.loads(x) for x in (run / "metrics.jsonl").open()]
    assert strip(a) == strip(b)
    assert any(r.get("event") == "resume" for r in b)


def test_resume_without_replay_refills(tmp_path: Path) -> None:
    run = tmp_path / "norp"
    train(tiny(total_steps=1600), run, progress=False, until=800)
    (run / "checkpoints/replay.npz").unlink()
    train(tiny(total_steps=1600), run, resume=True, progress=False)
    rows = [json.loads(x) for x in (run / "metrics.jsonl").open()]
    refill = [r for r in rows if r.get("event") == "replay_refill"]
    assert len(refill) == 1 and refill[0]["step"] == 800 and refill[0]["env_steps"] >= 400
    assert rows[-1].get("event") == "done"


def test_resume_with_a_fifo_or_damaged_replay_file_refills(tmp_path: Path, half_run: Path,
                                                           caplog: pytest.LogCaptureFixture
                                                           ) -> None:
    """A replay.npz that is a FIFO (np.load of it hung) or damaged is dropped with a
    warning, and the buffer refilled, as documented."""
    import os

    for kind in ("fifo", "damaged"):
        run = _copy_run(half_run, tmp_path / kind)
        replay = run / "checkpoints/replay.npz"
        with np.load(replay) as z:
            arrays = {k: z[k] for k in z.files}
        replay.unlink()
        if kind == "fifo":
            os.mkfifo(replay)
        else:  # a 0-d obs array: a TypeError (len() of unsized object) inside load
            with open(replay, "wb") as fh:
                np.savez(fh, **{**arrays, "obs": np.float32(1)})
        res = train(tiny(total_steps=1600, save_replay=False), run, resume=True,
                    progress=False, until=808)
        assert res["step"] == 808
        rows = [json.loads(x) for x in (run / "metrics.jsonl").open()]
        assert [r["replay"] for r in rows if r.get("event") == "resume"] == ["refill"]
    assert "not a regular file" in caplog.text, caplog.text
    assert "obs is float32 ()" in caplog.text, caplog.text


def test_dqn_end_to_end(tmp_path: Path) -> None:
    cfg = tiny(total_steps=1200, eval_every=1200, algo="dqn", n_envs=7)
    train(cfg, tmp_path / "dqn", progress=False)
    ck = load_checkpoint(tmp_path / "dqn/checkpoints/latest.pt")
    # 7 envs: the run stops after the batched step that reaches 1200 (172 * 7 = 1204)
    assert ck["step"] == 1204 and ck["algo"] == "dqn"
    assert ck["counters"]["n_updates"] == updates_owed(1204, cfg) == (1204 - 400) // 4
    rows = [json.loads(x) for x in (tmp_path / "dqn/metrics.jsonl").open()]
    assert [r["step"] for r in rows if "eval/success_rate" in r] == [1204]


# ------------------------------------------------------------------ learning


def _easy(algo: str, steps: int, **kw: object) -> C.TrainConfig:
    """One vessel in still water without obstacles, start-goal >= 20 m."""
    base = dict(algo=algo, schedule="1x0x0@20", total_steps=steps, n_envs=16,
                time_limit=200, learning_starts=1000, learning_rate=1e-3,
                target_update_freq=1000, eval_every=steps, eval_per_stage=10,
                eval_min_start_goal=20, eval_time_limit=200, buffer_size=100_000,
                log_every=2000)
    base.update(kw)
    return C.TrainConfig(**base)  # type: ignore[arg-type]


def _fresh_success(run: Path) -> dict:
    """Greedy success of the run's final network on 20 fresh easy episodes."""
    net = network_from_checkpoint(load_checkpoint(run / "checkpoints/latest.pt"))
    rng = np.random.default_rng(12345)
    fresh = [generate_scenario(rng, 1, 0, 0, 20.0) for _ in range(20)]
    return evaluate_network(net, fresh, [0] * 20, time_limit=200, seed=1)


@pytest.mark.slow
def test_learning_moves_q_values_sensibly(tmp_path: Path) -> None:
    """Fast check: on the easy setting the TD loss starts small, Q(s,a) follows the
    returns (which are positive once the goal is found), and greedy actions change."""
    train(_easy("iqn", 8000), tmp_path / "q", progress=False)
    rows = [json.loads(x) for x in (tmp_path / "q/metrics.jsonl").open()]
    charts = [r for r in rows if "losses/td_loss" in r]
    assert len(charts) >= 3
    assert all(math.isfinite(r["losses/td_loss"]) for r in charts)
    ck = load_checkpoint(tmp_path / "q/checkpoints/latest.pt")
    net, init = network_from_checkpoint(ck), build_network("iqn")
    obs = torch.from_numpy(np.random.default_rng(0).normal(0, 5, (200, 39)).astype(np.float32))
    obs[:, 4:] = 0.0  # nothing around, as in the easy setting
    gen = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    changed = (greedy_actions(net, obs, 32, 1.0, gen()) !=
               greedy_actions(init, obs, 32, 1.0, gen())).float().mean()
    assert changed > 0.3
    # a goal straight ahead at 3 m is worth more than one 40 m behind
    near = torch.zeros(1, 39)
    near[0, 0], near[0, 2] = 3.0, 1.5
    far = torch.zeros(1, 39)
    far[0, 0], far[0, 2] = -40.0, 1.5
    taus = torch.full((1, 32), 0.5)
    with torch.no_grad():
        assert net(near, taus).mean(1).max() > net(far, taus).mean(1).max()


def test_iqn_learns_easy_setting(tmp_path: Path) -> None:
    """A 20k-step IQN run's greedy policy reaches the goal in >= 90% of 20 fresh episodes
    (about 25 s; 4 of 4 seeds tried reach 100%; untrained: 0%)."""
    train(_easy("iqn", 20_000, target_update_freq=500, eps_fraction=0.1), tmp_path / "iqn",
          progress=False)
    res = _fresh_success(tmp_path / "iqn")
    assert res["success_rate"] >= 0.9, res


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["iqn", "dqn"])
def test_learns_easy_setting(algo: str, tmp_path: Path) -> None:
    """A 30k-step run's greedy policy reaches the goal in >= 90% of 20 fresh episodes."""
    train(_easy(algo, 30_000), tmp_path / algo, progress=False)
    res = _fresh_success(tmp_path / algo)
    assert res["success_rate"] >= 0.9, res


# ------------------------------------------------------------------ CLI, bad input


def _cli(capsys: pytest.CaptureFixture, *argv: str) -> tuple[int, str]:
    rc = cli_main(["train", *argv])
    cap = capsys.readouterr()
    return rc, cap.out + cap.err


@pytest.mark.parametrize("argv, msg", [
    (["--seed", "-1"], "seed must be in 0..2"),
    (["--eval-seed", "-1"], "eval_seed must be in 0..2"),
    (["--buffer-size", str(10**12)], "buffer_size must be <= 100,000,000"),
    (["--n-envs", str(10**9)], "n_envs must be <= 4,096"),
    (["--eval-min-start-goal", "70.5"], "eval_min_start_goal must be in [0, 70] m"),
    (["--schedule", "3x4x0@69"], "schedule stage 1: "),
    (["--eval-min-start-goal", "69"], "eval_min_start_goal 69 with the vessels of schedule"),
    (["--threads", str(10**6)], "threads must be in 1..256"),  # libgomp segfaulted
    (["--threads", "0"], "threads must be in 1..256"),
])
def test_train_refuses_what_would_fail_inside_a_run(tmp_path: Path, capsys, argv,
                                                    msg) -> None:
    """Values that training itself would trip over (numpy refuses negative seeds, a 10^12
    buffer does not fit, a 69 m start-goal distance cannot be generated) are one-line
    errors before any run directory is made."""
    out = tmp_path / "runs"
    rc, text = _cli(capsys, "--out", str(out), "--total-steps", "1000", *argv)
    assert rc == 2 and msg in text, text
    assert len(text.strip().splitlines()) == 1, text
    assert not out.exists() or not any(out.iterdir())


def _snapshot(run: Path) -> dict[str, bytes]:
    return {str(p): p.read_bytes() for p in sorted(run.rglob("*")) if p.is_file()}


def test_cli_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture,
                       straight_run: Path) -> None:
    rc, out = _cli(capsys, "--resume", str(tmp_path / "nope"))
    assert rc == 2 and "no such run directory" in out
    (tmp_path / "empty").mkdir()
    rc, out = _cli(capsys, "--resume", str(tmp_path / "empty"))
    assert rc == 2 and "no config.json" in out
    rc, out = _cli(capsys, "--schedule", "7y8", "--out", str(tmp_path))
    assert rc == 2 and "schedule" in out
    rc, out = _cli(capsys, "--seed", "1", "--seeds", "2", "3", "--out", str(tmp_path))
    assert rc == 2 and "either --seed or --seeds" in out

    # a copy of a finished run: mismatching overrides and a corrupt checkpoint
    import shutil

    run = tmp_path / "copy"
    shutil.copytree(straight_run, run)
    before = _snapshot(run)
    rc, out = _cli(capsys, "--resume", str(run), "--schedule", "reference")
    assert rc == 2 and "--schedule reference (run has 3x2x1)" in out
    rc, out = _cli(capsys, "--resume", str(run), "--seeds", "1")
    assert rc == 2 and "--seeds cannot be used with --resume" in out
    (run / "checkpoints/latest.pt").write_bytes(b"garbage")
    before[str(run / "checkpoints/latest.pt")] = b"garbage"
    rc, out = _cli(capsys, "--resume", str(run), "--no-progress")
    assert rc == 2 and "latest.pt" in out and ("corrupt" in out or "not a readable" in out)
    assert _snapshot(run) == before  # nothing was overwritten
    (run / "checkpoints/latest.pt").unlink()
    rc, out = _cli(capsys, "--resume", str(run))
    assert rc == 2 and "no checkpoint to resume from" in out
    with pytest.raises(UserError, match="already holds a run"):
        train(tiny(), straight_run, progress=False)


@pytest.fixture(scope="module")
def half_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A run stopped half way (800 of 1600 steps, replay buffer saved): copy it to resume."""
    run = tmp_path_factory.mktemp("runs") / "half"
    assert not train(tiny(total_steps=1600), run, progress=False, until=800)["finished"]
    return run


def _copy_run(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    (dst / ".lock").unlink()
    return dst


@pytest.mark.parametrize("kind", ["symlink", "dangling", "fifo", "dir"])
def test_resume_refuses_a_hostile_lock_file(tmp_path: Path, capsys: pytest.CaptureFixture,
                                            half_run: Path, kind: str) -> None:
    """A .lock that is a symlink is neither followed nor emptied, a FIFO does not hang."""
    import os

    run = _copy_run(half_run, tmp_path / "run")
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    if kind == "symlink":
        (run / ".lock").symlink_to("../victim.txt")
    elif kind == "dangling":
        (run / ".lock").symlink_to("../made.txt")
    elif kind == "fifo":
        os.mkfifo(run / ".lock")
    else:
        (run / ".lock").mkdir()
    rc, out = _cli(capsys, "--resume", str(run), "--no-progress")
    assert rc == 2 and ".lock" in out and len(out.strip().splitlines()) == 1, out
    assert victim.read_text() == "precious" and not (tmp_path / "made.txt").exists()
    assert json.loads((run / "metrics.jsonl").read_text().splitlines()[-1])["step"] == 800


@pytest.mark.parametrize("kind", ["symlink", "dangling", "fifo"])
def test_resume_refuses_a_hostile_metrics_file(tmp_path: Path, capsys: pytest.CaptureFixture,
                                               half_run: Path, kind: str) -> None:
    """A metrics.jsonl that is a symlink is never written through; a FIFO does not hang."""
    import os

    run = _copy_run(half_run, tmp_path / "run")
    victim = tmp_path / "victim.txt"
    victim.write_text('{"step": 5000}\n')
    (run / "metrics.jsonl").unlink()
    if kind == "symlink":
        (run / "metrics.jsonl").symlink_to("../victim.txt")
    elif kind == "dangling":
        (run / "metrics.jsonl").symlink_to("../made.txt")
    else:
        os.mkfifo(run / "metrics.jsonl")
    rc, out = _cli(capsys, "--resume", str(run), "--no-progress")
    assert rc == 2 and "metrics.jsonl" in out and len(out.strip().splitlines()) == 1, out
    assert victim.read_text() == '{"step": 5000}\n' and not (tmp_path / "made.txt").exists()


@pytest.mark.parametrize("kind", ["symlink", "file"])
def test_resume_refuses_a_checkpoints_dir_that_is_not_its_own(
        tmp_path: Path, capsys: pytest.CaptureFixture, half_run: Path, kind: str) -> None:
    """A checkpoints/ that is a symlink to another directory is never written through (a
    resume there would replace that directory's latest.pt); a file there is refused too."""
    import shutil

    run = _copy_run(half_run, tmp_path / "run")
    elsewhere = tmp_path / "elsewhere"
    shutil.move(run / "checkpoints", elsewhere)
    before = {p.name: p.read_bytes() for p in elsewhere.iterdir()}
    if kind == "symlink":
        (run / "checkpoints").symlink_to(elsewhere)
    else:
        (run / "checkpoints").write_text("x")
    rc, out = _cli(capsys, "--resume", str(run), "--no-progress")
    assert rc == 2 and len(out.strip().splitlines()) == 1, out
    assert "checkpoints" in out and (kind != "symlink" or "is a symlink" in out), out
    assert {p.name: p.read_bytes() for p in elsewhere.iterdir()} == before
    assert json.loads((run / "metrics.jsonl").read_text().splitlines()[-1])["step"] == 800


def test_resume_truncates_metrics_atomically(tmp_path: Path, half_run: Path) -> None:
    """The lines after the checkpoint go; the file is replaced, not rewritten in place."""
    run = _copy_run(half_run, tmp_path / "run")
    with (run / "metrics.jsonl").open("a") as fh:
        fh.write('{"step": 99999, "later": 1}\n')
    inode = (run / "metrics.jsonl").stat().st_ino
    from asvnav.training.trainer import _truncate_metrics

    _truncate_metrics(run / "metrics.jsonl", 800)
    rows = [json.loads(x) for x in (run / "metrics.jsonl").open()]
    assert rows and all(r["step"] <= 800 for r in rows)
    assert (run / "metrics.jsonl").stat().st_ino != inode
    assert [p.name for p in run.iterdir() if p.name.startswith(".metrics")] == []


def test_threads_are_bounded_on_resume_too(tmp_path: Path, capsys: pytest.CaptureFixture,
                                           half_run: Path) -> None:
    """10^6 threads (which crashed libgomp, leaving the .lock behind) are refused before
    anything starts, from the CLI and from a resumed run's config.json."""
    with pytest.raises(ValueError, match=r"threads must be in 1\.\.256, got 1000000"):
        C.validate(C.TrainConfig(threads=10**6))
    assert C.validate(C.TrainConfig(threads=C.MAX_THREADS)).threads == 256
    run = _copy_run(half_run, tmp_path / "run")
    before = _snapshot(run)
    rc, out = _cli(capsys, "--resume", str(run), "--no-progress", "--threads", str(10**6))
    assert rc == 2 and "threads must be in 1..256" in out and len(out.splitlines()) == 1, out
    cfg = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps({**cfg, "threads": 10**6}))
    before[str(run / "config.json")] = (run / "config.json").read_bytes()
    rc, out = _cli(capsys, "--resume", str(run), "--no-progress")
    assert rc == 2 and "threads must be in 1..256" in out and len(out.splitlines()) == 1, out
    assert _snapshot(run) == before and not (run / ".lock").exists()


def _edit_latest(run: Path, edit: Callable[[dict], object]) -> None:
    """Rewrite the run's latest.pt with `edit(ckpt)` applied (what an attacker can do)."""
    path = run / "checkpoints/latest.pt"
    ck = torch.load(path, weights_only=True)
    edit(ck)
    torch.save(ck, path)


def _set(keys: tuple, value: object) -> Callable[[dict], None]:
    def edit(ck: dict) -> None:
        d = ck
        for k in keys[:-1]:
            d = d[k]
        d[keys[-1]] = value
    return edit


@pytest.mark.parametrize("keys, value, msg", [
    (("counters", "global_step"), "x", "counter global_step is 'x'"),
    (("counters", "global_step"), -5, "counter global_step is -5"),
    (("counters", "n_updates"), 10**9, "more than 800 steps owe"),
    (("counters", "acc"), {"loss": float("nan")}, "acc is not a dict of finite"),
    (("counters", "eval_success_rate"), "1", "not a rate"),
    (("counters",), [1], "counters is a list"),
    (("ep_return",), [1.0], "ep_return is a list"),
    (("ep_return",), torch.zeros(8, 2, dtype=torch.float64), "ep_return is float64 (8, 2)"),
    (("ep_reached",), torch.zeros(8, 3), "ep_reached is float32"),
    (("sim", "capacity"), [10**6, 10**6, 8, 8, 1000], "is not the config's [8, 3, 2, 1, 200]"),
    (("sim", "capacity"), "x", "sim capacity x"),
    (("sim", "pos"), torch.zeros(3), "sim pos is float32 (3,)"),
    (("sim", "n_vessels"), torch.full((8,), 10**6), "sim n_vessels is outside 0..3"),
    (("sim", "steps"), torch.full((8,), -1), "sim steps is outside 0..200"),
    (("sim", "theta"), torch.full((8, 3), float("nan"), dtype=torch.float64), "NaN"),
    (("sim", "scenarios"), [None], "sim scenarios is not a list of 8"),
    (("sim",), 5, "sim is not a dict"),
    (("rng", "python"), "x", "incomplete or corrupt"),
    (("rng", "scenarios", "state"), "9" * 5000, "incomplete or corrupt"),
    (("rng", "act_taus"), [1], "incomplete or corrupt"),
    # tensors where tuples and dicts were: torch warned (tensor indexing) before the error
    (("rng",), torch.zeros(3), "rng is a Tensor, not a dict"),
    (("rng", "python"), torch.zeros(8, 3), "rng python is not the state"),
    (("rng", "sample"), torch.zeros(8, 3), "a generator state is a dict, not Tensor"),
    (("rng", "learn_taus"), torch.zeros(8), "rng learn_taus is not a generator state"),
])
@pytest.mark.filterwarnings("error")  # one line, and nothing printed before it
def test_resume_refuses_a_hostile_training_state(tmp_path: Path, capsys: pytest.CaptureFixture,
                                                 half_run: Path, keys: tuple, value: object,
                                                 msg: str) -> None:
    """An edited latest.pt (types, shapes, sizes of the resume state) is a one-line error
    before anything is written: it gave TypeErrors, AttributeErrors and a 14.6 TiB
    allocation."""
    run = _copy_run(half_run, tmp_path / "run")
    _edit_latest(run, _set(keys, value))
    before = _snapshot(run)
    rc, out = _cli(capsys, "--resume", str(run), "--no-progress")
    assert rc == 2 and "incomplete or corrupt training state" in out and msg in out, out
    assert len(out.strip().splitlines()) == 1, out
    after = _snapshot(run)
    after.pop(str(run / ".lock"))
    assert after == before


def test_resume_restores_the_optimizer_settings_of_the_config(tmp_path: Path,
                                                              half_run: Path) -> None:
    """A checkpoint's optimizer settings are not taken (lr "x" broke the first update, after
    the resume had started); mis-shaped Adam state is refused."""
    run = _copy_run(half_run, tmp_path / "run")
    _edit_latest(run, lambda ck: ck["optimizer"]["param_groups"][0].update(lr="x"))
    assert train(tiny(total_steps=1600), run, resume=True, progress=False,
                 until=808)["step"] == 808
    run = _copy_run(half_run, tmp_path / "run2")
    _edit_latest(run, lambda ck: ck["optimizer"]["state"][0].update(exp_avg=torch.zeros(2)))
    with pytest.raises(UserError, match="optimizer exp_avg is float32 \\(2,\\)"):
        train(tiny(total_steps=1600), run, resume=True, progress=False, until=808)


_HOSTILE_VALUES = st.sampled_from(["x", -1, 2**70, 1.5, float("nan"), None, [1], {}, {"a": 1},
                                   [10**6] * 5, torch.zeros(0), torch.zeros(8, 3),
                                   torch.full((8,), 10**6), torch.zeros(8, 3, dtype=torch.bool),
                                   torch.zeros(8, 3, dtype=torch.float64)])
_STATE_KEYS = st.sampled_from([
    ("counters",), ("counters", "global_step"), ("counters", "n_updates"),
    ("counters", "episodes"), ("counters", "last_eval_step"), ("counters", "acc"),
    ("counters", "best_success_rate"), ("counters", "bogus"), ("ep_return",), ("ep_reached",),
    ("sim",), ("sim", "capacity"), ("sim", "scenarios"), ("sim", "obs"), ("sim", "active"),
    ("sim", "n_obstacles"), ("sim", "core_cw"), ("rng",), ("rng", "python"), ("rng", "torch"),
    ("rng", "sample"), ("rng", "sample", "inc"), ("rng", "act", "bit_generator"),
    ("rng", "act", "has_uint32"), ("rng", "learn_taus"), ("target_model",), ("optimizer",)])


@settings(max_examples=25, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(edits=st.lists(st.tuples(_STATE_KEYS, _HOSTILE_VALUES), min_size=1, max_size=2))
def test_fuzz_resume_state(tmp_path: Path, half_run: Path, edits: list) -> None:
    """Hostile values anywhere in the resume state: the resume runs or is a UserError."""
    run = tmp_path / "run"
    if not run.exists():
        _copy_run(half_run, run)
    for name in ("checkpoints/latest.pt", "checkpoints/replay.npz", "metrics.jsonl"):
        (run / name).write_bytes((half_run / name).read_bytes())

    def edit(ck: dict) -> None:
        for keys, value in edits:
            try:
                _set(keys, value)(ck)
            except (TypeError, KeyError, IndexError):
                pass  # an earlier edit replaced the container
    _edit_latest(run, edit)
    try:
        train(tiny(total_steps=1600), run, resume=True, progress=False, until=808)
    except UserError:
        pass


def test_resume_checks_the_config_as_a_fresh_run_does(tmp_path: Path,
                                                      capsys: pytest.CaptureFixture,
                                                      half_run: Path) -> None:
    """A resumed config.json whose schedule cannot be generated is a one-line error before
    anything is generated or written (a GenerationError traceback came from inside the
    run, before the config-hash check)."""
    run = _copy_run(half_run, tmp_path / "run")
    cfg = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps({**cfg, "schedule": "1x1x1@" + "9" * 400}))
    before = _snapshot(run)
    rc, out = _cli(capsys, "--resume", str(run), "--no-progress")
    assert rc == 2 and "schedule stage 1:" in out and len(out.strip().splitlines()) == 1, out
    assert _snapshot(run) == before
    with pytest.raises(UserError, match="config.json: bad config: schedule stage 1"):
        train(tiny(total_steps=1600, schedule="1x1x1@" + "9" * 400), run, resume=True,
              progress=False)
    assert _snapshot(run) == before


def test_cli_train_and_resume_smoke(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    args = ["--schedule", "2x1x0", "--total-steps", "480", "--n-envs", "8",
            "--learning-starts", "200", "--eval-every", "480", "--eval-per-stage", "1",
            "--buffer-size", "5000", "--log-every", "240", "--algo", "dqn", "--no-progress",
            "--out", str(tmp_path)]
    rc, out = _cli(capsys, *args, "--until", "240")
    assert rc == 0, out
    (run,) = list(tmp_path.iterdir())
    assert run.name.startswith("custom__dqn__0__")
    assert "stopped" in out
    rc, out = _cli(capsys, "--resume", str(run), "--no-progress", "--threads", "1")
    assert rc == 0 and "finished" in out, out
    rc, out = _cli(capsys, "--resume", str(run), "--no-progress")
    assert rc == 0 and "step 480" in out  # already finished: nothing to do


def test_cli_seeds_in_parallel_processes(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    rc, out = _cli(capsys, "--schedule", "1x0x0", "--total-steps", "160", "--n-envs", "8",
                   "--learning-starts", "80", "--eval-every", "160", "--eval-per-stage", "1",
                   "--buffer-size", "2000", "--algo", "dqn", "--no-progress", "--seeds", "4",
                   "5", "--procs", "2", "--out", str(tmp_path))
    assert rc == 0, out
    runs = sorted(tmp_path.iterdir())
    assert [r.name.split("__")[2] for r in runs] == ["4", "5"]
    seeds = [json.loads((r / "config.json").read_text())["seed"] for r in runs]
    assert seeds == [4, 5] and out.count("finished") == 2
    a, b = (load_checkpoint(r / "checkpoints/latest.pt")["model"] for r in runs)
    assert not all(torch.equal(a[k], b[k]) for k in a)  # different seeds, different nets


def _fake_run(path: Path, algo: str, seed: int, curve: list[float]) -> Path:
    path.mkdir(parents=True)
    (path / "config.json").write_text(json.dumps({"algo": algo, "seed": seed}))
    rows = [{"step": 60_000 * (i + 1), "eval/success_rate": v, "eval/mean_return": 100 * v}
            for i, v in enumerate(curve)]
    (path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows)
                                        + '{"step": 1, "trunc')
    return path


def test_plot_learning_curves(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from asvnav.training.plot import aggregate, load_run

    runs = [_fake_run(tmp_path / f"i{s}", "iqn", s, [0.1 * s, 0.5, 0.9]) for s in (1, 2, 3)]
    runs.append(_fake_run(tmp_path / "d1", "dqn", 1, [0.0, 0.2]))
    steps, mean, se, n = aggregate([load_run(r) for r in runs[:3]], "eval/success_rate")
    assert steps.tolist() == [60_000, 120_000, 180_000]
    assert mean.tolist() == pytest.approx([0.2, 0.5, 0.9])
    assert se[0] == pytest.approx(np.std([0.1, 0.2, 0.3], ddof=1) / np.sqrt(3))
    assert se[1] == 0 and n.tolist() == [3, 3, 3]
    out = tmp_path / "curves.png"
    rc, text = _cli(capsys, "plot", *map(str, runs), "--out", str(out))
    assert rc == 0 and out.read_bytes()[:4] == b"\x89PNG"
    rc, text = _cli(capsys, "plot", str(tmp_path / "missing"), "--out", str(out))
    assert rc == 2 and "no such run directory" in text
    (tmp_path / "noeval").mkdir()
    (tmp_path / "noeval/config.json").write_text('{"algo": "iqn"}')
    (tmp_path / "noeval/metrics.jsonl").write_text("")
    rc, text = _cli(capsys, "plot", str(tmp_path / "noeval"), "--out", str(out))
    assert rc == 2 and "no evaluation lines" in text


_HOSTILE_JSON = st.sampled_from(
    ["5", "null", "[]", '"x"', '{"eval/success_rate": 1}', '{"step": "x", '
     '"eval/success_rate": 1}', '{"step": 1e999, "eval/success_rate": 1}',
     '{"step": 1' + "0" * 400 + ', "eval/success_rate": 1}',
     '{"step": 5, "eval/success_rate": 1' + "0" * 400 + '}', "[" * 5000,
     '{"step": 7, "eval/success_rate": "\\u001b[2J"}', '{"step": -3, "eval/success_rate": 1}'])


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(lines=st.lists(_HOSTILE_JSON | st.text(max_size=30), max_size=6),
       config=st.sampled_from(['{"algo": "iqn"}', '{"algo": "iqn", "seed": "x"}', "[]", "7",
                               '{"algo": "iqn", "seed": 1' + "0" * 400 + "}", "[" * 5000,
                               '{"algo": "iqn", "schedule": 5, "total_steps": 1e999}']),
       raw=st.binary(max_size=20))
def test_fuzz_train_plot_reads_any_run_files(tmp_path: Path, lines, config, raw) -> None:
    """Any metrics.jsonl lines and config.json: load_run gives curves of the valid rows or a
    UserError; nothing else."""
    from asvnav.training.plot import load_run

    run = tmp_path / "run"
    run.mkdir(exist_ok=True)
    (run / "config.json").write_text(config)
    (run / "metrics.jsonl").write_bytes(
        "\n".join([*lines, '{"step": 60000, "eval/success_rate": 0.5}', ""]).encode() + raw)
    if config.startswith('{"algo": "iqn"') and '"x"' not in config:  # readable configs
        curves = load_run(run)  # a readable config and one good row: curves, whatever else
        assert 60000 in curves.steps.tolist() and curves.steps.dtype.kind == "i"
        return
    with pytest.raises(UserError, match="config.json"):
        load_run(run)


def test_schedule_has_at_most_1000_stages(tmp_path: Path, capsys: pytest.CaptureFixture
                                          ) -> None:
    """1000 stages are a schedule, 1001 are refused; a config.json of 170,000 tiny stages
    no longer keeps `train plot` drawing stage lines for minutes."""
    import time

    from asvnav.training.plot import load_run

    assert len(C.resolve_schedule(",".join(["1x0x0"] * C.MAX_STAGES), 10**6)) == 1000
    with pytest.raises(ValueError, match="1,001 stages; at most 1,000"):
        C.resolve_schedule(",".join(["1x0x0"] * 1001), 10**6)
    rc, out = _cli(capsys, "--schedule", ",".join(["1x0x0"] * 1001), "--out",
                   str(tmp_path / "runs"))
    assert rc == 2 and "at most 1,000" in out and not (tmp_path / "runs").exists(), out
    run = _fake_run(tmp_path / "run", "iqn", 1, [0.5])
    cfg = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps({**cfg, "schedule": ",".join(["1x0x0"] * 170_000),
                                                 "total_steps": 10**6}))
    t0 = time.perf_counter()
    curves = load_run(run)
    assert curves.stage_ends == [] and time.perf_counter() - t0 < 1.0
    rc, out = _cli(capsys, "plot", str(run), "--out", str(tmp_path / "p.png"))
    assert rc == 0 and time.perf_counter() - t0 < 10.0


def test_train_plot_never_reads_a_fifo(tmp_path: Path) -> None:
    import os

    from asvnav.training.plot import load_run

    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text('{"algo": "iqn"}')
    os.mkfifo(run / "metrics.jsonl")  # an open() of it would block for ever
    with pytest.raises(UserError, match="not a regular file"):
        load_run(run)


# ------------------------------------------------------------ the safety layer in the loop


def test_shielded_evaluation_keeps_the_steering_net_off_the_obstacle() -> None:
    from asvnav.policies.shield import ShieldedPolicy
    from tests.test_shield import HEAD_ON

    plain = evaluate_network(_SteerNet(), [HEAD_ON], [0], time_limit=300)
    assert plain["collision_rate"] == 1.0  # head on, both steer straight at their goals
    shield = ShieldedPolicy(None)
    safe = evaluate_network(_SteerNet(), [HEAD_ON], [0], time_limit=300, shield=shield)
    assert safe["collision_rate"] == 0.0 and safe["success_rate"] == 1.0
    assert shield.interventions > 0 and shield.memory_starts == 2


def test_shield_fields_keep_old_run_hashes_and_validate() -> None:
    plain = C.learning_dict(C.TrainConfig())
    assert not {"shield", "shield_penalty", "shield_horizon", "init_from"} & set(plain)
    shielded = C.learning_dict(C.TrainConfig(shield=True, shield_penalty=-5.0))
    assert shielded["shield"] is True and shielded["shield_penalty"] == -5.0
    for bad in ({"shield_penalty": 1.0}, {"shield_horizon": 0.0}, {"shield_margin": -1.0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            C.validate(C.TrainConfig(**bad))  # type: ignore[arg-type]


def test_shielded_training_run_logs_interventions(tmp_path: Path) -> None:
    cfg = tiny(schedule="4x2x3", shield=True, shield_penalty=-5.0, save_replay=False)
    summary = train(cfg, tmp_path / "run", progress=False)
    assert summary["finished"]
    rows = [json.loads(line) for line in (tmp_path / "run/metrics.jsonl").open()]
    changed = [r["charts/shield_changed"] for r in rows if "charts/shield_changed" in r]
    assert changed and all(0.0 <= x <= 1.0 for x in changed) and max(changed) > 0.0
    assert C.from_dict(json.loads((tmp_path / "run/config.json").read_text())) == cfg


def test_docs_state_the_training_limits_the_code_applies() -> None:
    """docs/inputs.md's training table gives the limits that validate() applies."""
    from asvnav.training.config import LIMITS, MAX_STAGES, MAX_START_GOAL, MAX_THREADS

    text = (Path(__file__).resolve().parents[1] / "docs" / "inputs.md").read_text()
    rows = {line.split("|")[1].strip(): line.split("|")[2].strip()
            for line in text.splitlines() if line.startswith("| `")}
    assert rows["`threads` (`MAX_THREADS`)"].startswith(f"1..{MAX_THREADS},")
    assert rows["`schedule` (`MAX_STAGES`)"] == f"at most {MAX_STAGES:,} stages"
    assert rows["`eval_min_start_goal` (`MAX_START_GOAL`)"].startswith(
        f"[0, {MAX_START_GOAL:g}] m")
    sizes = rows["`buffer_size` / `n_envs` / `batch_size` (`LIMITS`)"]
    assert sizes == (f"1..10^{len(str(LIMITS['buffer_size'])) - 1} / "
                     f"1..{LIMITS['n_envs']:,} / 1..{LIMITS['batch_size']:,}")
    assert LIMITS["buffer_size"] == 10 ** (len(str(LIMITS["buffer_size"])) - 1)
    quantiles = {LIMITS[k] for k in ("n_quantiles", "n_target_quantiles", "n_action_quantiles")}
    assert rows["`n_quantiles`, `n_target_quantiles`, `n_action_quantiles`"] == (
        f"1..{quantiles.pop():,} each") and not quantiles
