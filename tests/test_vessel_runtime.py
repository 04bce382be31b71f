"""The vessel runtime end to end: real zenoh sessions on loopback, each vessel its own process.

The test process plays the simulator: one zenoh peer listening on tcp/127.0.0.1:<free port>
(multicast scouting off); every vessel is an `asvnav vessel` subprocess connecting to it.
Models are tiny ONNX graphs built here with the asvnav model contract (metadata, model id),
so that two different models, a DQN, and an incompatible layout are all at hand.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
import uuid
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import zenoh
from onnx import TensorProto, helper, numpy_helper

from asvnav import protocol as P
from asvnav.policies.base import make_policy
from asvnav.policies.learned import (
    META,
    action_table_json,
    layout_json,
    model_content_hash,
)
from asvnav.sim.layout import HOLD_ACTION, OBS_DIM
from asvnav.zenoh_session import build_config

START_TIMEOUT = 30.0
REPLY_TIMEOUT = 5.0


# ------------------------------------------------------------------------------ helpers


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def build_model(algo: str, seed: int, k: int = 4, layout: str | None = None) -> bytes:
    """A tiny asvnav ONNX model (serialized).

    IQN: quantiles[b, k, :] = obs[b] @ W + cvar[b] * taus[b, k] * c, q = mean over k, so the
    decision depends on the observation, the CVaR threshold and the sampled taus.
    DQN: q = obs @ W. `layout` overrides the observation layout metadata (to make an
    incompatible model).
    """
    rng = np.random.default_rng(seed)
    w = numpy_helper.from_array((rng.normal(size=(OBS_DIM, 9)) * 0.01).astype(np.float32), "W")
    obs = helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["B", OBS_DIM])
    q_out = helper.make_tensor_value_info("q", TensorProto.FLOAT, ["B", 9])
    if algo == "dqn":
        nodes = [helper.make_node("MatMul", ["obs", "W"], ["q"])]
        inputs, outputs, inits = [obs], [q_out], [w]
    else:
        c = numpy_helper.from_array((rng.normal(size=(1, 1, 9)) * 10).astype(np.float32), "c")
        a1 = numpy_helper.from_array(np.array([1], np.int64), "a1")
        a2 = numpy_helper.from_array(np.array([2], np.int64), "a2")
        nodes = [
            helper.make_node("MatMul", ["obs", "W"], ["base"]),
            helper.make_node("Unsqueeze", ["cvar", "a1"], ["cvar1"]),
            helper.make_node("Mul", ["taus", "cvar1"], ["tp"]),
            helper.make_node("Unsqueeze", ["tp", "a2"], ["tp2"]),
            helper.make_node("Mul", ["tp2", "c"], ["spread"]),
            helper.make_node("Unsqueeze", ["base", "a1"], ["base1"]),
            helper.make_node("Add", ["base1", "spread"], ["quantiles"]),
            helper.make_node("ReduceMean", ["quantiles"], ["q"], axes=[1], keepdims=0),
        ]
        inputs = [
            obs,
            helper.make_tensor_value_info("taus", TensorProto.FLOAT, ["B", "K"]),
            helper.make_tensor_value_info("cvar", TensorProto.FLOAT, ["B"]),
        ]
        outputs = [
            helper.make_tensor_value_info("quantiles", TensorProto.FLOAT, ["B", "K", 9]),
            q_out,
        ]
        inits = [w, c, a1, a2]
    graph = helper.make_graph(nodes, f"tiny_{algo}_{seed}", inputs, outputs, inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    meta = {
        META["format_version"]: "1",
        META["algo"]: algo,
        META["obs_layout"]: layout or layout_json(),
        META["action_table"]: action_table_json(),
        META["default_k"]: str(k),
        META["precision"]: "fp32",
        META["source"]: "tests/test_vessel_runtime.py",
    }
    helper.set_model_props(model, meta)
    model_id = model_content_hash(model.SerializeToString())
    helper.set_model_props(model, {**meta, META["model_id"]: model_id})
    return model.SerializeToString()


def model_id_of(data: bytes) -> str:
    return model_content_hash(data)


def deploy(path: Path, data: bytes) -> None:
    """The documented way: write a temporary file next to the target, then rename it."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def make_observations(n: int, seed: int) -> np.ndarray:
    """float64 [n, 39] plausible observations: a goal, a velocity, some obstacles/vessels."""
    rng = np.random.default_rng(seed)
    obs = np.zeros((n, OBS_DIM))
    obs[:, 0:2] = rng.uniform(-40, 40, size=(n, 2))
    obs[:, 2:4] = rng.normal(size=(n, 2))
    for i in range(n):
        for k in range(rng.integers(0, 4)):
            obs[i, 4 + 3 * k : 7 + 3 * k] = (*rng.uniform(-25, 25, 2), rng.uniform(0.5, 2))
        for k in range(rng.integers(0, 4)):
            obs[i, 19 + 4 * k : 23 + 4 * k] = (*rng.uniform(-25, 25, 2), *rng.normal(size=2))
    return obs


def decide_like_vessel(policy, obs: np.ndarray, episode: int, vessel: int, step: int) -> int:
    """The in-process decision for one observation [39], keyed as the vessel keys it."""
    if hasattr(policy, "act_keyed"):
        return int(policy.act_keyed(obs[None, :], np.array([[episode, vessel, step]]))[0])
    return int(policy.act(obs[None, :])[0])


def new_run() -> str:
    return "t" + uuid.uuid4().hex[:12]


class Sim:
    """The simulator side of the tests: a listening zenoh peer that sends observations,
    collects actions, follows liveliness tokens, and queries status/control."""

    def __init__(self) -> None:
        for attempt in range(5):  # the free port may be taken before zenoh listens on it
            self.endpoint = f"tcp/127.0.0.1:{free_port()}"
            config = build_config(mode="peer", listen=[self.endpoint], multicast_scouting=False)
            try:
                self.session = zenoh.open(config)
                break
            except zenoh.ZError:
                if attempt == 4:
                    raise
        self._cv = threading.Condition()
        self.actions: dict[str, list[P.ActionMessage]] = defaultdict(list)
        self.recv_ns: dict[str, list[int]] = defaultdict(list)
        self.alive: set[str] = set()
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._sub = self.session.declare_subscriber("asvnav/*/vessel/*/action", self._on_action)
        self._live = self.session.liveliness().declare_subscriber(
            "asvnav/*/vessel/*/alive", self._on_alive, history=True
        )

    def close(self) -> None:
        self.session.close()

    def _on_action(self, sample: zenoh.Sample) -> None:
        t = time.perf_counter_ns()
        msg = P.decode_action(sample.payload.to_bytes())
        with self._cv:
            self.actions[str(sample.key_expr)].append(msg)
            self.recv_ns[str(sample.key_expr)].append(t)
            self._cv.notify_all()

    def _on_alive(self, sample: zenoh.Sample) -> None:
        with self._cv:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(str(sample.key_expr))
            else:
                self.alive.discard(str(sample.key_expr))
            self._cv.notify_all()

    def wait_for(self, predicate, timeout: float) -> bool:
        with self._cv:
            return self._cv.wait_for(predicate, timeout)

    def publish(self, run: str, vessel: int, payload: bytes) -> None:
        key = P.obs_key(run, vessel)
        if key not in self._pubs:
            # BLOCK, as the bridge publishes: with the default DROP, a burst of puts on a
            # loaded machine overflows the transmit queue and the last ones are lost
            pub = self.session.declare_publisher(
                key, express=True, congestion_control=zenoh.CongestionControl.BLOCK)
            # a fresh publisher may not know the vessel's subscriber yet (a put then goes
            # nowhere); wait for the match, as the bridge does
            deadline = time.monotonic() + 5.0
            while not pub.matching_status.matching and time.monotonic() < deadline:
                time.sleep(0.01)
            self._pubs[key] = pub
        self._pubs[key].put(payload)

    def send(self, run: str, vessel: int, episode: int, step: int, obs: np.ndarray,
             t_sent_ns: int | None = None, epoch: int = 0) -> None:
        self.publish(run, vessel, P.encode_obs(run, vessel, episode, step, obs, t_sent_ns,
                                               epoch=epoch))

    def count(self, run: str, vessel: int) -> int:
        with self._cv:
            return len(self.actions[P.action_key(run, vessel)])

    def request(
        self, run: str, vessel: int, episode: int, step: int, obs: np.ndarray,
        timeout: float = REPLY_TIMEOUT, t_sent_ns: int | None = None, epoch: int = 0,
    ) -> P.ActionMessage:
        """Send one observation and wait for the action with the same epoch, episode and
        step."""
        key = P.action_key(run, vessel)
        with self._cv:
            start = len(self.actions[key])
        self.send(run, vessel, episode, step, obs, t_sent_ns, epoch)
        want = (epoch, episode, step)

        def answered() -> bool:
            return any((m.epoch, m.episode, m.step) == want for m in self.actions[key][start:])

        assert self.wait_for(answered, timeout), f"no action for {key} step {step}"
        with self._cv:
            return next(
                m for m in self.actions[key][start:] if (m.epoch, m.episode, m.step) == want
            )

    def query(self, key: str, payload: bytes | None = None) -> dict:
        replies = list(self.session.get(key, payload=payload, timeout=REPLY_TIMEOUT))
        assert len(replies) == 1, f"{len(replies)} replies to {key}"
        reply = replies[0]
        assert reply.ok is not None, f"error reply to {key}: {reply.err}"
        return P.decode_json(reply.ok.payload.to_bytes())

    def status(self, run: str, vessel: int) -> dict:
        return self.query(P.status_key(run, vessel))

    def wait_status(self, run: str, vessel: int, predicate, timeout: float = 10.0) -> dict:
        """The vessel's first status for which predicate holds; AssertionError (with the
        last status) if none does within timeout seconds."""
        deadline = time.monotonic() + timeout
        while True:
            status = self.status(run, vessel)
            if predicate(status):
                return status
            if time.monotonic() > deadline:
                raise AssertionError(f"vessel {vessel}: no such status in {timeout:g} s; "
                                     f"last: {status}")
            time.sleep(0.1)  # polling the vessel's status for an event, with a deadline


class Vessel:
    """An `asvnav vessel` subprocess connected to the Sim."""

    def __init__(
        self, sim: Sim, tmp: Path, run: str, vessel: int, policy: str, *args: str,
        mode: str = "peer", argv_prefix: list[str] | None = None,
    ) -> None:
        self.sim, self.run, self.vessel = sim, run, vessel
        self.alive_key = P.alive_key(run, vessel)
        self.log_path = tmp / f"vessel-{run}-{vessel}.log"
        zargs = ["--mode", mode, "--no-multicast-scouting", "--connect", sim.endpoint]
        if mode == "peer":
            zargs += ["--listen", f"tcp/127.0.0.1:{free_port()}"]
        cmd = (argv_prefix or [sys.executable, "-m", "asvnav"]) + [
            "-v", "vessel", "--id", str(vessel), "--run", run, "--policy", policy,
            "--watch-interval", "0.1", *zargs, *args,
        ]
        self._log = open(self.log_path, "wb")  # noqa: SIM115
        self.proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT)

    def wait_ready(self) -> Vessel:
        ok = self.sim.wait_for(
            lambda: self.alive_key in self.sim.alive or self.proc.poll() is not None,
            START_TIMEOUT,
        )
        assert ok and self.proc.poll() is None, f"vessel did not start:\n{self.log()}"
        return self

    def log(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(errors="replace")

    def stop(self, sig: int = signal.SIGTERM) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            return self.proc.wait(30)  # a loaded CI machine can take a while
        finally:
            self._log.close()


@pytest.fixture(scope="module")
def sim():
    s = Sim()
    yield s
    s.close()


@pytest.fixture
def vessels(sim, tmp_path):
    """Factory of vessel subprocesses; all are stopped (and checked) at teardown."""
    started: list[Vessel] = []

    def start(run: str, vessel: int, policy: str, *args: str, **kw) -> Vessel:
        v = Vessel(sim, tmp_path, run, vessel, policy, *args, **kw)
        started.append(v)
        return v

    yield start
    for v in started:
        if v.proc.poll() is None:
            rc = v.stop()
            assert rc == 0, f"vessel exited with {rc}:\n{v.log()}"


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> dict[str, bytes]:
    wrong_layout = json.dumps(json.loads(layout_json())[:-1] + ["vessel4_speed"])
    return {
        "iqn_a": build_model("iqn", 1),
        "iqn_b": build_model("iqn", 2),
        "dqn": build_model("dqn", 3),
        "iqn_wrong_layout": build_model("iqn", 4, layout=wrong_layout),
    }


# -------------------------------------------------------------------------------- tests


def test_actions_equal_the_in_process_policy(sim, vessels, tmp_path, models):
    run = new_run()
    iqn_path, dqn_path = tmp_path / "iqn.onnx", tmp_path / "dqn.onnx"
    iqn_path.write_bytes(models["iqn_a"])
    dqn_path.write_bytes(models["dqn"])
    procs = {
        0: (vessels(run, 0, "adaptive-iqn", "--model", str(iqn_path), "--seed", "5"),
            make_policy("adaptive-iqn", model=iqn_path, seed=5), model_id_of(models["iqn_a"])),
        1: (vessels(run, 1, "iqn", "--model", str(iqn_path), "--risk", "0.5", "--seed", "5"),
            make_policy("iqn", model=iqn_path, risk=0.5, seed=5), model_id_of(models["iqn_a"])),
        2: (vessels(run, 2, "dqn", "--model", str(dqn_path)),
            make_policy("dqn", model=dqn_path), model_id_of(models["dqn"])),
        3: (vessels(run, 3, "apf"), make_policy("apf"), "apf"),
    }
    for v, _, _ in procs.values():
        v.wait_ready()
    obs = make_observations(150, seed=11)
    for vid, (_, policy, model_id) in procs.items():
        got, expected = [], []
        for step, o in enumerate(obs):
            # the observation's send stamp is a sequence number here, not the wall clock
            # (two processes' clocks give no order): the action must echo exactly it
            seq = 1_000_000 * vid + step + 1
            msg = sim.request(run, vid, 0, step, o, t_sent_ns=seq)
            assert (msg.run, msg.vessel, msg.episode, msg.step) == (run, vid, 0, step)
            assert msg.model_id == model_id and msg.flags == 0
            assert msg.t_obs_sent_ns == seq
            assert msg.decision_latency_s > 0
            got.append(msg.action)
            expected.append(decide_like_vessel(policy, o, 0, vid, step))
        assert got == expected, f"vessel {vid} decided differently from the in-process policy"
    # the random taus matter (so the comparison above checks the seed and the keys):
    # another seed, or another vessel id as key, decides differently somewhere
    seed5 = make_policy("iqn", model=iqn_path, risk=0.5, seed=5)
    seed6 = make_policy("iqn", model=iqn_path, risk=0.5, seed=6)
    reference = [decide_like_vessel(seed5, o, 0, 1, i) for i, o in enumerate(obs)]
    assert reference != [decide_like_vessel(seed6, o, 0, 1, i) for i, o in enumerate(obs)]
    assert reference != [decide_like_vessel(seed5, o, 0, 2, i) for i, o in enumerate(obs)]
    status = sim.status(run, 0)
    assert status["model_id"] == model_id_of(models["iqn_a"])
    assert status["policy"] == "adaptive-iqn" and status["vessel"] == 0 and status["run"] == run
    assert status["model_metadata"][META["algo"]] == "iqn"
    assert status["decisions"] == 150 and status["rejected"] == 0 and status["stale"] == 0
    lat = status["decision_latency_ms"]
    assert lat["n"] == 150 and 0 < lat["p50"] <= lat["p99"] <= lat["max"]
    assert status["uptime_s"] > 0 and status["last_error"] is None
    assert sim.status(run, 3)["model_id"] == "apf"


def test_a_shielded_vessel_decides_like_the_in_process_policy(sim, vessels, tmp_path, models):
    """The safety layer's memory (own speed, heading, current samples) lives in the vessel
    process; keyed by (episode, vessel, step) it decides exactly as in process."""
    run = new_run()
    iqn_path = tmp_path / "iqn.onnx"
    iqn_path.write_bytes(models["iqn_a"])
    proc = vessels(run, 4, "adaptive-iqn+shield", "--model", str(iqn_path), "--seed", "5",
                   "--shield-horizon", "3")
    policy = make_policy("adaptive-iqn+shield", model=iqn_path, seed=5, shield_horizon=3.0)
    base = make_policy("adaptive-iqn", model=iqn_path, seed=5)
    proc.wait_ready()
    # observations close to obstacles and vessels, so that the layer acts
    obs = make_observations(120, seed=12)
    obs[:, 4:7] = np.column_stack([np.full(120, 3.0), np.linspace(-2, 2, 120), np.ones(120)])
    got, expected, unshielded, flagged = [], [], [], 0
    for step, o in enumerate(obs):
        msg = sim.request(run, 4, 9, step, o)
        got.append(msg.action)
        flagged += bool(msg.flags & P.ACTION_FLAG_SHIELD_CHANGED)
        expected.append(decide_like_vessel(policy, o, 9, 4, step))
        unshielded.append(decide_like_vessel(base, o, 9, 4, step))
    assert got == expected
    changed = sum(a != b for a, b in zip(expected, unshielded, strict=True))
    assert changed > 0 and flagged == changed == policy.interventions
    status = sim.status(run, 4)
    assert status["interventions"] == changed and status["memory_resets"] == 1
    assert status["policy"] == "adaptive-iqn+shield"


def test_the_fast_and_the_generic_path_send_the_same_actions(sim, vessels, tmp_path, models):
    """The single-decision fast path and the generic (batched) path of the vessel give the
    same action messages (but for the times), for observations that take the fast path
    and for those that fall back to the generic one (non-finite, a step beyond int64);
    --profile-stages reports each path's stages in the status. The two vessels of a pair
    have the same id (the decision keys), in two runs."""
    run_fast, run_generic = new_run(), new_run()
    iqn_path = tmp_path / "iqn.onnx"
    iqn_path.write_bytes(models["iqn_a"])
    policies = {0: ("adaptive-iqn+shield", "--model", str(iqn_path), "--seed", "3"),
                1: ("apf",), 2: ("rvo",)}
    for vid, (policy, *args) in policies.items():
        vessels(run_fast, vid, policy, *args, "--profile-stages").wait_ready()
        vessels(run_generic, vid, policy, *args, "--profile-stages",
                "--generic-path").wait_ready()
    obs = make_observations(80, seed=13)
    obs[:, 4:7] = np.column_stack([np.full(80, 3.0), np.linspace(-2, 2, 80), np.ones(80)])
    obs[40, 7] = np.nan  # the generic path answers these on both vessels
    for vid in policies:
        got: dict[str, list[tuple]] = {run_fast: [], run_generic: []}
        for step, o in enumerate(obs):
            for run in got:
                msg = sim.request(run, vid, 2, step, o, epoch=77)
                got[run].append((msg.action, msg.flags, msg.episode, msg.step, msg.epoch,
                                 msg.model_id))
        for run in got:  # a step beyond int64: the generic path on both
            msg = sim.request(run, vid, 2, 2**63, obs[0], epoch=78)
            got[run].append((msg.action, msg.flags))
        assert got[run_fast] == got[run_generic]
        assert got[run_fast][40][1] == P.ACTION_FLAG_NONFINITE_OBS
        if vid == 0:  # keyed: a step past int64 keeps its 64 bits in the int64 key
            assert not got[run_fast][-1][1] & P.ACTION_FLAG_POLICY_ERROR, got[run_fast][-1]
            assert sum(f & P.ACTION_FLAG_SHIELD_CHANGED > 0 for _, f, *_ in got[run_fast]) > 0
        fast, generic = sim.status(run_fast, vid), sim.status(run_generic, vid)
        assert fast["decisions"] == generic["decisions"] == 81
        assert fast["interventions"] == generic["interventions"]
        assert set(fast["stage_us"]) == {"fast", "generic"}  # the NaN one: generic
        assert set(generic["stage_us"]) == {"generic"}
        assert fast["stage_us"]["fast"]["n"] == 79
        for name, figures in fast["stage_us"]["fast"]["stages"]:
            assert 0 <= figures["p50"] <= figures["p99"], name
    policy_stages = {0: ["obs", "taus", "phi", "onnx", "choice", "shield"], 1: ["policy"],
                     2: ["policy"]}
    for vid, inner in policy_stages.items():
        stages = [n for n, _ in sim.status(run_fast, vid)["stage_us"]["fast"]["stages"]]
        assert stages == ["receive", "decode", "order", *inner, "checks", "encode", "put",
                          "count", "prepare"]


REFERENCE = Path(__file__).parent / "data" / "reference_pretrained"


@pytest.fixture(scope="module")
def reference_models(tmp_path_factory) -> dict[str, Path]:
    """The paper's pretrained IQN and DQN, imported as `asvnav import-reference` does (in
    one subprocess, so that torch is imported once and never in this process)."""
    out = tmp_path_factory.mktemp("reference")
    paths = {algo: out / f"{algo}.onnx" for algo in ("iqn", "dqn")}
    script = "; ".join(
        ["import sys", "from asvnav.export.reference import import_reference"]
        + [f"import_reference(sys.argv[{2 * i + 1}], sys.argv[{2 * i + 2}])" for i in range(2)]
    )
    args = [str(a) for algo in paths for a in (REFERENCE / algo.upper(), paths[algo])]
    subprocess.run([sys.executable, "-c", script, *args], check=True, capture_output=True)
    return paths


def test_reference_models_decide_like_in_process(sim, vessels, reference_models):
    run = new_run()
    iqn = vessels(run, 0, "adaptive-iqn", "--model", str(reference_models["iqn"]))
    dqn = vessels(run, 1, "dqn", "--model", str(reference_models["dqn"]))
    iqn.wait_ready()
    dqn.wait_ready()
    obs = make_observations(100, seed=21)
    for vid, name in ((0, "adaptive-iqn"), (1, "dqn")):
        policy = make_policy(name, model=reference_models[name.removeprefix("adaptive-")])
        got = [sim.request(run, vid, 2, step, o) for step, o in enumerate(obs)]
        assert {m.model_id for m in got} == {policy.model_id}
        assert [m.action for m in got] == [
            decide_like_vessel(policy, o, 2, vid, step) for step, o in enumerate(obs)
        ]


def test_hot_swap_mid_stream_loses_and_repeats_nothing(sim, vessels, tmp_path, models):
    run = new_run()
    path = tmp_path / "model.onnx"
    path.write_bytes(models["iqn_a"])
    id_a, id_b = model_id_of(models["iqn_a"]), model_id_of(models["iqn_b"])
    vessel = vessels(run, 0, "iqn", "--model", str(path), "--seed", "2").wait_ready()
    obs = make_observations(2000, seed=12)
    received: list[P.ActionMessage] = []
    step = 0
    deployed_at = None
    while step < len(obs):
        received.append(sim.request(run, 0, 0, step, obs[step]))
        step += 1
        if step == 100:
            deploy(path, models["iqn_b"])
            deployed_at = step
        if received[-1].model_id == id_b and sum(m.model_id == id_b for m in received) >= 100:
            break
    assert deployed_at is not None
    ids = [m.model_id for m in received]
    assert id_b in ids, "the new model was never used"
    switch = ids.index(id_b)
    assert switch >= deployed_at and ids[:switch] == [id_a] * switch
    assert ids[switch:] == [id_b] * (len(ids) - switch), "model id went back and forth"
    # exactly one action per step, none extra
    assert sim.count(run, 0) == len(received) == step
    assert [m.step for m in received] == list(range(step))
    # the same decisions as one in-process policy swapped at the same step
    from asvnav.policies.learned import OnnxModel

    a_path = tmp_path / "a.onnx"
    a_path.write_bytes(models["iqn_a"])
    policy = make_policy("iqn", model=a_path, seed=2)
    expected = []
    for i in range(step):
        if i == switch:
            policy.swap_model(OnnxModel.load(path))
        expected.append(decide_like_vessel(policy, obs[i], 0, 0, i))
    assert [m.action for m in received] == expected
    # (the stream's round trip times are benchmarks/vessel_roundtrip.py's: no timing here)
    status = sim.status(run, 0)
    assert status["model_id"] == id_b and status["swaps"] == 1 and status["last_error"] is None
    assert status["decisions"] == step
    assert "now deciding with model " + id_b in vessel.log()


def test_bad_model_files_keep_the_old_model(sim, vessels, tmp_path, models):
    run = new_run()
    path = tmp_path / "model.onnx"
    path.write_bytes(models["iqn_a"])
    id_a = model_id_of(models["iqn_a"])
    vessels(run, 0, "iqn", "--model", str(path)).wait_ready()
    step = 0

    def decide() -> P.ActionMessage:
        nonlocal step
        step += 1
        return sim.request(run, 0, 0, step, make_observations(1, step)[0])

    assert decide().model_id == id_a
    bad_files = {
        "corrupt": (os.urandom(3000), "not an ONNX model"),
        # (a watcher that looks between the truncation and the write sees "empty file, not
        # an ONNX model": the same words)
        "half-written": (models["iqn_b"][: len(models["iqn_b"]) // 2], "not an ONNX model"),
        "dqn for an iqn vessel": (models["dqn"], "cannot replace the running iqn"),
        "wrong layout": (models["iqn_wrong_layout"], "observation layout"),
        "empty": (b"", "empty"),
    }
    for what, (data, why) in bad_files.items():
        before = sim.status(run, 0)["warning_count"]
        if what == "half-written":  # in place, not by rename
            path.write_bytes(data)
        else:
            deploy(path, data)
        status = sim.wait_status(run, 0, lambda s, b=before: s["warning_count"] > b)
        assert status["warning_count"] == before + 1, f"{what}: no warning"
        assert status["model_id"] == id_a, f"{what}: swapped to a bad model"
        assert "model not swapped" in status["last_error"] and why in status["last_error"]
        assert decide().model_id == id_a, f"{what}: old model not deciding"
    # a missing file: warned once, old model keeps deciding
    path.unlink()
    status = sim.wait_status(run, 0, lambda s: "missing" in " ".join(s["warnings"]))
    assert "missing" in status["warnings"][-1] and decide().model_id == id_a
    # reload through the control queryable
    reload_key = P.control_key(run, 0, "reload")
    reply = sim.query(reload_key, P.encode_reload_request(str(tmp_path / "nope.onnx")))
    assert reply["ok"] is False and "not found" in reply["error"]
    other = tmp_path / "other.onnx"
    other.write_bytes(models["iqn_wrong_layout"])
    reply = sim.query(reload_key, P.encode_reload_request(str(other)))
    assert reply["ok"] is False and reply["model_id"] == id_a
    deploy(other, models["iqn_b"])
    reply = sim.query(reload_key, P.encode_reload_request(str(other)))
    assert reply == {"v": 1, "ok": True, "model_id": model_id_of(models["iqn_b"]),
                     "path": str(other), "swapped": True}
    assert decide().model_id == model_id_of(models["iqn_b"])
    status = sim.status(run, 0)
    assert status["model_path"] == str(other) and status["swaps"] == 1
    # reload of the current file without a path: nothing to swap
    reply = sim.query(reload_key, b"")
    assert reply["ok"] is True and reply["swapped"] is False
    # deploy by switching a symlink (the link is watched, not its target)
    link = tmp_path / "current.onnx"
    link.symlink_to(other)
    assert sim.query(reload_key, P.encode_reload_request(str(link)))["swapped"] is False
    a_copy = tmp_path / "a-copy.onnx"
    a_copy.write_bytes(models["iqn_a"])
    (tmp_path / "current.tmp").symlink_to(a_copy)
    os.replace(tmp_path / "current.tmp", link)
    status = sim.wait_status(run, 0, lambda s: s["model_id"] == id_a)
    assert status["model_id"] == id_a and status["model_path"] == str(link)
    assert status["swaps"] == 2 and decide().model_id == id_a
    reply = sim.query(P.control_key(run, 0, "selfdestruct"))
    assert reply["ok"] is False and "unknown control command" in reply["error"]
    assert sim.status(run, 0)["decisions"] == step


def test_malformed_stale_duplicate_and_non_finite_messages(sim, vessels):
    run = new_run()
    vessels(run, 0, "apf").wait_ready()
    good = make_observations(1, 3)[0]
    valid = P.encode_obs(run, 0, 0, 10, good)
    for payload in (
        b"junk",
        valid[:-8],
        b"XXXX" + valid[4:],
        valid[:4] + b"\x07" + valid[5:],
        P.encode_obs(run, 5, 0, 11, good),  # another vessel's observation on our key
        P.encode_obs("elsewhere", 0, 0, 12, good),  # another run's
    ):
        sim.publish(run, 0, payload)
    assert sim.request(run, 0, 0, 10, good).action in range(9)
    sim.send(run, 0, 0, 10, good)  # duplicate
    sim.send(run, 0, 0, 9, good)  # stale
    bad = good.copy()
    bad[[1, 30]] = [np.nan, np.inf]
    held = sim.request(run, 0, 0, 11, bad)
    assert held.action == HOLD_ACTION and held.nonfinite_obs
    assert not sim.request(run, 0, 0, 12, good).nonfinite_obs
    # a new epoch (the next episode, or a restarted bridge) restarts the steps, whatever
    # its episode number
    assert sim.request(run, 0, 0, 0, good, epoch=1).epoch == 1
    sim.send(run, 0, 1, 500, good, epoch=1)  # another episode under the same epoch: refused
    sim.send(run, 0, 0, 0, good, epoch=1)  # a duplicate of the epoch's first step
    block = zenoh.CongestionControl.BLOCK
    sim.session.put(P.episode_key(run), P.encode_episode(run, 0, reason="done"),
                    congestion_control=block)
    sim.session.put(P.episode_key(run), b"{broken", congestion_control=block)
    # observations and queries are served on different threads: let the duplicate land
    # before the reset, or it would count as the first step after it
    assert sim.wait_status(run, 0, lambda s: s["duplicates"] == 2)["duplicates"] == 2
    assert sim.query(P.control_key(run, 0, "reset"))["ok"] is True
    assert sim.request(run, 0, 0, 0, good, epoch=1).step == 0  # accepted again after a reset
    status = sim.wait_status(run, 0, lambda s: s["rejected"] >= 8 and s["episodes_ended"] >= 1)
    assert status["rejected"] == 8, status
    assert status["duplicates"] == 2 and status["stale"] == 1 and status["implausible"] == 1
    assert status["epochs"] == 3  # 0, 1, and 1 again after the reset
    assert status["nonfinite_obs"] == 1 and status["decisions"] == 5
    assert status["episodes_ended"] == 1 and status["last_episode_ended"] == 0
    assert any("non-finite" in w and "step 11" in w for w in status["warnings"])
    assert sim.count(run, 0) == 5


_FLAKY_VESSEL = textwrap.dedent(
    """
    import logging, sys
    import numpy as np
    from asvnav.policies.base import register_policy
    from asvnav.runtime import vessel
    from asvnav.zenoh_session import build_config

    class Flaky:
        # action 1, except: raises for goal_x > 1000, returns 12 for goal_x < -1000
        name = "flaky"

        def act(self, obs):
            if obs[0, 0] > 1000:
                raise RuntimeError("boom")
            return np.array([12 if obs[0, 0] < -1000 else 1])

        def act_with_info(self, obs):
            return self.act(obs), {}

    logging.basicConfig(level=logging.INFO)
    register_policy("flaky", lambda **kw: Flaky())
    endpoint, run = sys.argv[1], sys.argv[2]
    config = build_config(mode="client", connect=[endpoint], multicast_scouting=False)
    sys.exit(vessel.main(config, 0, run, "flaky", watch_interval=0.1))
    """
)


def test_a_failing_policy_gets_hold_and_the_loop_goes_on(sim, vessels):
    """vessel.main called directly (not through the CLI) with a stand-in policy."""
    run = new_run()
    prefix = [sys.executable, "-c", _FLAKY_VESSEL, sim.endpoint, run, "--"]
    vessels(run, 0, "flaky", argv_prefix=prefix).wait_ready()
    obs = make_observations(4, 5)
    obs[1, 0], obs[2, 0] = 5000.0, -5000.0
    got = [sim.request(run, 0, 0, step, o) for step, o in enumerate(obs)]
    assert [m.action for m in got] == [1, HOLD_ACTION, HOLD_ACTION, 1]
    assert [m.flags for m in got] == [0, P.ACTION_FLAG_POLICY_ERROR, P.ACTION_FLAG_POLICY_ERROR, 0]
    status = sim.status(run, 0)
    assert status["policy_errors"] == 2 and status["decisions"] == 4
    assert "returned action 12" in status["last_error"]
    assert any("boom" in w for w in status["warnings"])
    assert status["model_id"] == "flaky" and status["model_path"] is None
    reply = sim.query(P.control_key(run, 0, "reload"))
    assert reply["ok"] is False and "no model" in reply["error"]


def test_liveliness_token_goes_away_with_the_process(sim, vessels):
    run = new_run()
    killed = vessels(run, 0, "apf")
    stopped = vessels(run, 1, "rvo")
    killed.wait_ready()
    stopped.wait_ready()
    killed.stop(signal.SIGKILL)
    assert sim.wait_for(lambda: killed.alive_key not in sim.alive, 10.0), "token of a killed vessel"
    assert stopped.alive_key in sim.alive
    assert stopped.stop(signal.SIGINT) == 0
    assert sim.wait_for(lambda: stopped.alive_key not in sim.alive, 10.0)
    assert "down" in stopped.log()


def test_two_runs_on_one_network_do_not_cross_talk(sim, vessels):
    run_a, run_b = new_run(), new_run()
    va = vessels(run_a, 0, "apf", mode="client")
    vb = vessels(run_b, 0, "apf")
    va.wait_ready()
    vb.wait_ready()
    obs = make_observations(20, 4)
    for step, o in enumerate(obs):
        assert sim.request(run_a, 0, 0, step, o).run == run_a
    assert sim.status(run_b, 0)["decisions"] == 0 and sim.count(run_b, 0) == 0
    for step, o in enumerate(obs[:5]):
        assert sim.request(run_b, 0, 0, step, o).run == run_b
    # the proof, with no sleep to "let cross-talk land": vessel B handles observations in
    # order on one thread, and run A's went out on the same links before B's own; so once
    # B has answered its 5, any of A's that reached it have been handled and counted
    assert sim.status(run_a, 0)["decisions"] == 20 and sim.status(run_b, 0)["decisions"] == 5
    assert sim.count(run_a, 0) == 20 and sim.count(run_b, 0) == 5


_IMPORT_PROBE = textwrap.dedent(
    """
    import atexit, json, sys
    def dump():
        with open(sys.argv[1], "w") as f:
            json.dump(sorted(sys.modules), f)
    atexit.register(dump)
    from asvnav.cli import main
    sys.exit(main(sys.argv[2:]))
    """
)


@pytest.fixture(scope="module")
def vessel_modules(sim, tmp_path_factory, models) -> list[str]:
    """sys.modules of a real `asvnav vessel --policy adaptive-iqn` process after decisions."""
    tmp = tmp_path_factory.mktemp("imports")
    path = tmp / "iqn.onnx"
    path.write_bytes(models["iqn_a"])
    dump = tmp / "modules.json"
    run = new_run()
    v = Vessel(sim, tmp, run, 0, "adaptive-iqn", "--model", str(path),
               argv_prefix=[sys.executable, "-c", _IMPORT_PROBE, str(dump)])
    v.wait_ready()
    sim.request(run, 0, 0, 0, make_observations(1, 0)[0])
    sim.status(run, 0)
    assert v.stop() == 0, v.log()
    return json.loads(dump.read_text())


def test_vessel_process_never_imports_torch_or_matplotlib(vessel_modules):
    top = {m.split(".")[0] for m in vessel_modules}
    assert {"asvnav", "numpy", "onnxruntime", "zenoh"} <= top
    for forbidden in ("torch", "matplotlib", "onnx", "mcap", "pettingzoo", "tqdm"):
        assert forbidden not in top, f"the vessel process imported {forbidden}"
    heavy = ("asvnav.training.", "asvnav.export.", "asvnav.plotting", "asvnav.experiments.")
    loaded = [m for m in vessel_modules if m.startswith(heavy) and not m.endswith(".commands")]
    assert loaded == [], "the vessel process loaded training/export/plotting modules"


def test_vessel_process_imports_only_the_runtime_closure(vessel_modules):
    third_party = {m.split(".")[0] for m in vessel_modules} - set(sys.stdlib_module_names)
    # cython_runtime is the interpreter-level module every Cython extension registers
    third_party = {m for m in third_party if not m.startswith("_")} - {"asvnav", "cython_runtime"}
    assert third_party <= {"numpy", "onnxruntime", "zenoh"}, sorted(third_party)
    allowed_prefixes = ("asvnav.runtime", "asvnav.policies", "asvnav.protocol")
    allowed = {"asvnav", "asvnav.cli", "asvnav.errors", "asvnav.sim", "asvnav.sim.layout"}
    extra = [
        m for m in vessel_modules
        if m.startswith("asvnav.") and m not in allowed and not m.startswith(allowed_prefixes)
        and not (m.endswith(".commands") or m.count(".") == 1)  # CLI registration modules
    ]
    assert extra == []


def test_cli_rejects_bad_arguments(capsys):
    from asvnav.cli import main

    cases = [
        (["--policy", "apf", "--model", "x.onnx"], "takes no model"),
        (["--policy", "dqn", "--risk", "0.5", "--model", "x.onnx"], "--risk applies"),
        (["--policy", "adaptive-iqn", "--risk", "greedy"], "adaptive"),
        (["--policy", "iqn", "--model", "/nonexistent/m.onnx"], "not found"),
        (["--policy", "iqn", "--risk", "1.5", "--model", "/nonexistent/m.onnx"],
         "CVaR threshold must be in (0, 1], got 1.5"),
        (["--policy", "apf", "--k", "3"], "--k applies"),
    ]
    for args, message in cases:
        assert main(["vessel", "--id", "0", "--run", "r", *args]) == 2, args
        assert message in capsys.readouterr().err
    assert main(["vessel", "--id", "0", "--run", "a/b", "--policy", "apf"]) == 2
    assert "invalid run id" in capsys.readouterr().err
    assert main(["vessel", "--id", "x", "--run", "r", "--policy", "apf"]) == 2
    assert main(["vessel", "--id", "0", "--run", "r", "--policy", "apf",
                 "--connect", "nonsense"]) == 2
    assert "invalid Zenoh endpoint" in capsys.readouterr().err


def test_zenoh_config_file_then_overrides(tmp_path):
    from asvnav.errors import UserError

    cfg = tmp_path / "z.json5"
    cfg.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:1"] } }')
    config = build_config(cfg)
    assert json.loads(config.get_json("mode")) == "client"
    config = build_config(cfg, mode="peer", connect=["tcp/127.0.0.1:2"], multicast_scouting=False)
    assert json.loads(config.get_json("mode")) == "peer"
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/127.0.0.1:2"]
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    with pytest.raises(UserError, match="not found"):
        build_config(tmp_path / "missing.json5")
    (tmp_path / "bad.json5").write_text("{ mode: ")
    with pytest.raises(UserError, match="invalid Zenoh config"):
        build_config(tmp_path / "bad.json5")
    with pytest.raises(UserError, match="mode"):
        build_config(mode="satellite")


def test_vessel_default_policy_is_the_safe_one() -> None:
    from asvnav.cli import build_parser
    from asvnav.policies.base import make_policy
    from asvnav.policies.shield import ShieldedPolicy

    args = build_parser(["vessel", "--id", "0", "--run", "r"]).parse_args(
        ["vessel", "--id", "0", "--run", "r"])
    assert args.policy == "adaptive-iqn+shield"
    policy = make_policy(args.policy)
    assert isinstance(policy, ShieldedPolicy) and policy.base.name == "adaptive-iqn"
