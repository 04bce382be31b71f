"""The single-decision fast paths (`decide_one`) decide exactly as the batched ones.

The vessel runtime decides one observation at a time with `decide_one`; the simulator
bridge's in-process vessels and the evaluations decide batches with `act` / `act_keyed`.
A distributed run reproduces an in-process one only if both agree bit for bit, so these
tests compare them on many random observations (and on edge cases), with the shipped
models, and for the safety layer with its per-vessel memory.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from asvnav.policies import learned as L
from asvnav.policies.apf import APFPolicy
from asvnav.policies.base import make_policy
from asvnav.policies.rvo import RVOPolicy
from asvnav.sim.layout import HOLD_ACTION, OBS_DIM

MODELS = L.DEFAULT_MODELS


def random_observations(n: int, seed: int, scale: float = 1.0) -> np.ndarray:
    """float64 [n, 39]: a goal 0-60 m away, a velocity, 0-5 obstacles and vessels (closer
    with a smaller `scale`)."""
    rng = np.random.default_rng(seed)
    obs = np.zeros((n, OBS_DIM))
    obs[:, 0:2] = rng.uniform(-60, 60, (n, 2))
    obs[:, 2:4] = rng.normal(0, 1.5, (n, 2))
    for i in range(n):
        for k in range(rng.integers(0, 6)):
            obs[i, 4 + 3 * k : 7 + 3 * k] = (*rng.uniform(-20, 20, 2) * scale,
                                             rng.uniform(0.2, 3))
        for k in range(rng.integers(0, 6)):
            obs[i, 19 + 4 * k : 23 + 4 * k] = (*rng.uniform(-20, 20, 2) * scale,
                                               *rng.normal(0, 1.5, 2))
    return obs


def edge_observations() -> np.ndarray:
    """Observations on the corners of the arithmetic: zero goal, zero velocity, slots at
    the padding threshold, objects overlapping the vessel, a vessel at rest in front,
    negative zeros, huge values (float32's range)."""
    base = random_observations(400, seed=99, scale=0.3)
    out = [base]
    for fill in ((slice(0, 2), 0.0), (slice(2, 4), 0.0), (slice(2, 4), -0.0),
                 (slice(4, 39), 0.0), (slice(19, 21), 1e-3), (slice(4, 6), 0.3)):
        o = base.copy()
        o[:, fill[0]] = fill[1]
        out.append(o)
    o = base.copy()
    o[:, 19:23] = (2.0, 0.0, 0.0, 0.0)  # a vessel at rest just ahead
    out.append(o)
    o = base.copy()
    o[:, 0] *= 1e30  # far beyond any realistic goal, still within float32's range
    out.append(o)
    return np.concatenate(out)


def observations() -> np.ndarray:
    return np.concatenate([random_observations(6000, seed=1),
                           random_observations(3000, seed=2, scale=0.2), edge_observations()])


def test_apf_single_decision_is_the_batched_one_bit_for_bit():
    apf = APFPolicy()
    obs = observations()
    actions, info = apf.act_with_info(obs)
    terms = np.array([apf.one_terms(o, o.tolist())[:4] for o in obs])
    batched = np.column_stack([info["force"], info["accel_target"], info["heading_change"]])
    # the same bits (the sign of a zero too), not just close values
    assert np.array_equal(terms.view(np.uint64), batched.view(np.uint64))
    one = [apf.decide_one(o, o.tolist(), (0, 0, i)) for i, o in enumerate(obs)]
    assert one == actions.tolist()
    assert len(set(one)) == 9  # the observations reach every action


def test_apf_with_other_parameters_and_a_general_exponent():
    obs = observations()[::7]
    for params in ({"k_att": 10.0, "d0": 5.0, "robot_radius": 1.2, "min_speed": 0.2},
                   {"n": 3.0}):  # n != 2 takes the batched path inside decide_one
        apf = APFPolicy(**params)
        one = [apf.decide_one(o, o.tolist(), (0, 0, 0)) for o in obs]
        assert one == apf.act(obs).tolist()


def level4_observations(n_scenarios: int = 6) -> np.ndarray:
    """float64 [N, 39]: every observation of RVO's own level-4 episodes (7 vessels, 8
    vortices, 8 obstacles) of the paper's obstacle set, as the simulator makes them."""
    from asvnav.sim.batch import BatchSim
    from asvnav.sim.files import load_scenarios

    sc = [s for s in load_scenarios("paper:obstacles") if s.level == 4][:n_scenarios]
    sim = BatchSim(len(sc), max_vessels=max(s.n_vessels for s in sc),
                   max_cores=max(s.n_cores for s in sc),
                   max_obstacles=max(s.n_obstacles for s in sc), time_limit=360)
    sim.reset(sc)
    rvo, out = RVOPolicy(), []
    while sim.running.any():
        live = sim.active & sim.running[:, None]
        out.append(sim.obs[live].copy())
        actions = np.zeros(live.shape, dtype=np.int64)
        actions[live] = rvo.act(out[-1])
        sim.step(actions)
    return np.concatenate(out)


def test_rvo_single_decision_is_the_batched_one():
    rvo = RVOPolicy()
    obs = np.concatenate([observations()[::2], level4_observations()])
    # every path of the single decision is taken: v_pref free, the grid search, and the
    # batched fallback where no candidate is admissible
    v_pref = rvo.preferred_velocity(obs)
    pref_blocked = rvo._pref_blocked(v_pref, rvo._pairs(rvo.cones(obs)))
    actions, info = rvo.act_with_info(obs)
    assert 0.2 < pref_blocked.mean() < 0.9 and (~info["admissible"]).sum() > 50
    marks: list[int] = []
    one = [rvo.decide_one(o, o.tolist(), (0, 0, i), marks) for i, o in enumerate(obs)]
    assert one == actions.tolist()
    assert len(marks) == len(obs) * len(rvo.ONE_STAGES)
    assert len(set(one)) == 9
    for o in obs[pref_blocked & info["admissible"]][:300]:  # the grid's velocity itself
        got = rvo._velocity_one(o, o.tolist())
        assert got is not None
        want = rvo.velocities(o[None])[0][0]
        assert np.array_equal(np.array(got), want)


def test_rvo_with_other_parameters():
    obs = np.concatenate([observations()[::9], level4_observations(2)[::3]])
    for params in ({"heading_step": 0.25, "n_speeds": 3, "v_max": 1.5},
                   {"combined_radius": 5.0, "obstacle_margin": 0.5, "min_speed": 0.3}):
        rvo = RVOPolicy(**params)
        one = [rvo.decide_one(o, o.tolist(), (0, 0, 0)) for o in obs]
        assert one == rvo.act(obs).tolist()


def test_keyed_uniform_one_is_keyed_uniform():
    policy = L.IQNPolicy(MODELS["iqn"], K=32)
    one = policy._runner.one()
    rng = np.random.default_rng(3)
    keys = [(int(e), int(v), int(s)) for e, v, s in zip(
        rng.integers(0, 2**32, 300), rng.integers(0, 2**32, 300),
        rng.integers(0, 2**63, 300), strict=True)]
    keys += [(0, 0, 0), (2**32 - 1, 2**32 - 1, 2**63 - 1)]
    for seed in (0, 5, 2**64 - 1):
        for key in keys:
            L.keyed_uniform_one(seed, key, one)
            ref = L.keyed_uniform(seed, np.array([key], dtype=np.int64), 32)[0]
            assert np.array_equal(one.taus.view(np.uint32), ref.view(np.uint32))


@pytest.mark.parametrize("name,kw", [
    ("adaptive-iqn", {"seed": 7}),
    ("iqn", {"risk": 0.4, "seed": 7}),
    ("iqn", {"risk": "greedy", "taus": "grid"}),
    ("dqn", {}),
])
def test_learned_single_decision_is_the_keyed_batched_one(name, kw):
    algo = "dqn" if name == "dqn" else "iqn"
    fast = make_policy(name, model=MODELS[algo], **kw)
    batched = make_policy(name, model=MODELS[algo], **kw)
    obs = observations()[::4]
    got, want = [], []
    for i, o in enumerate(obs):
        key = (i % 3, 4, 1000 + i)
        got.append(fast.decide_one(o, o.tolist(), key))
        if hasattr(batched, "act_keyed"):
            want.append(int(batched.act_keyed(o[None], np.array([key]))[0]))
        else:
            want.append(int(batched.act(o[None])[0]))
        assert np.array_equal(fast.q_one, batched._runner.buffers(1).q[0])
        if hasattr(fast, "prepare_next"):  # drawn ahead: right for every other decision
            fast.prepare_next((i % 3, 4, 1001 + i) if i % 2 else ((i + 1) % 3, 4, 1001 + i))
    assert got == want
    assert len(set(got)) > 3


def test_the_single_choice_is_numpys_argmax_and_holds_on_non_finite_values():
    policy = L.DQNPolicy(MODELS["dqn"])
    one = policy._runner.one()
    rng = np.random.default_rng(4)
    for _ in range(500):
        one.q[:] = rng.integers(-3, 3, 9)  # many ties: the first maximum wins
        assert L._choose_one(policy, one) == int(one.q.argmax())
    one.q[:] = 3e38  # a sum that overflows, of finite values: not a hold
    one.q[5] = 3.4e38
    assert L._choose_one(policy, one) == 5 and policy.nonfinite_q == 0
    for bad in (math.nan, math.inf, -math.inf):
        one.q[:] = 1.0
        one.q[2] = bad
        assert L._choose_one(policy, one) == HOLD_ACTION
    assert policy.nonfinite_q == 3


@pytest.mark.parametrize("name", ["apf+shield", "rvo+shield", "dqn+shield",
                                  "adaptive-iqn+shield", "adaptive-iqn+shield:learned"])
def test_shielded_single_decision_keeps_the_same_memory(name):
    name, _, current = name.partition(":")
    kw: dict = {} if name.startswith(("apf", "rvo")) else {
        "model": MODELS["dqn" if name.startswith("dqn") else "iqn"]}
    if current:  # the learned current predictor between the layer's two kernels
        kw["shield_current"] = "linear+learned"
    fast, batched = make_policy(name, **kw), make_policy(name, **kw)
    # with info, every action's figures are computed (the others check the base action
    # first and stop when it is safe): the decisions must not change
    full = make_policy(name, **kw)
    obs = random_observations(900, seed=8, scale=0.25)  # crowded: the layer acts
    changed = 0
    for i, o in enumerate(obs):
        # three vessels of two episodes, with a gap in the steps now and then
        vessel = i % 3
        step = i // 3 + (5 if i % 101 == 0 else 0)
        key = (i // 450, vessel, step)
        a = fast.decide_one(o, o.tolist(), key)
        b = int(batched.act_keyed(o[None], np.array([key]))[0])
        c, info = full.act_with_info(o[None], np.array([key]))
        assert a == b == int(c[0])
        assert np.isfinite(info["shield_clearance"]).all()
        assert fast.last_changed.tolist() == batched.last_changed.tolist()
        assert fast.last_none_safe.tolist() == batched.last_none_safe.tolist()
        changed += bool(batched.last_changed[0])
    assert changed > 50
    assert np.array_equal(fast._mem, batched._mem) and np.array_equal(fast._mem, full._mem)
    assert np.array_equal(fast._last_step, batched._last_step)
    assert fast._slots == batched._slots
    assert (fast.memory_starts, fast.interventions, fast.decisions) == (
        batched.memory_starts, batched.interventions, batched.decisions)


def test_a_shield_over_a_base_without_a_single_decision_takes_the_batched_call():
    fast, batched = make_policy("steer+shield"), make_policy("steer+shield")
    assert not hasattr(fast.base, "decide_one")
    assert fast.ONE_STAGES == ("policy",)
    marks: list[int] = []
    for i, o in enumerate(random_observations(60, seed=10, scale=0.3)):
        marks.clear()
        assert fast.decide_one(o, o.tolist(), (0, 1, i), marks) == int(
            batched.act_keyed(o[None], np.array([[0, 1, i]]))[0])
        assert len(marks) == len(fast.ONE_STAGES)
    assert np.array_equal(fast._mem, batched._mem)
