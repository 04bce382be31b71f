"""The simulator: fidelity to the reference traces, determinism, bad input, properties."""

from __future__ import annotations

import math
import os
import subprocess
import sys

import numpy as np
import pytest
from conftest import DATA
from hypothesis import given, settings
from hypothesis import strategies as st

from asvnav.sim import BatchSim, Scenario, current_at, generate_scenario
from asvnav.sim.generate import MAX_TRIES, PAPER_SCHEDULE, vortices_compatible
from asvnav.sim.scenario import WorldParams, from_reference_dict
from asvnav.sim.trace import verify_trace

TOL = 1e-9


@pytest.mark.parametrize("k", range(15))
def test_reference_trace_reproduced(traces, k):
    rep = verify_trace(traces[k], f"trace{k}", tol=TOL)
    assert rep.flag_mismatches == []
    assert rep.state_err <= TOL, rep.first_bad
    assert rep.obs_err <= TOL, rep.first_bad
    assert rep.reward_err <= TOL, rep.first_bad
    assert rep.current_err <= TOL
    # the states are in fact reproduced bit for bit
    assert rep.state_err == 0.0


def test_trace_verifier_detects_a_change(traces):
    tr = dict(traces[0])
    tr["steps"] = [dict(s) for s in tr["steps"]]
    acts = list(tr["steps"][5]["actions"])
    acts[0] = (acts[0] + 1) % 9
    tr["steps"][5]["actions"] = acts
    rep = verify_trace(tr, "perturbed", tol=TOL)
    assert not rep.ok(TOL)
    assert "step 6" in rep.first_bad


def test_pure_python_kernels_match_compiled(traces):
    """Without numba (ASVNAV_NO_JIT=1) the same code gives the same bits."""
    code = (
        "import gzip, json, sys\n"
        "from asvnav.sim import kernels\n"
        "assert not kernels.HAVE_NUMBA\n"
        "from asvnav.sim.trace import verify_trace\n"
        f"t = json.load(gzip.open({str(DATA / 'traces_seed101.json.gz')!r}))[9]\n"
        "r = verify_trace(t, 'x')\n"
        "print(r.state_err, r.obs_err, r.reward_err, len(r.flag_mismatches))\n"
    )
    env = dict(os.environ, ASVNAV_NO_JIT="1")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         check=True).stdout.split()
    assert float(out[0]) == 0.0 and float(out[1]) <= TOL and float(out[2]) <= TOL
    assert out[3] == "0"


# ---------------------------------------------------------------- determinism
def _rollout(sim: BatchSim, e: int, actions: np.ndarray) -> np.ndarray:
    """Step the batch with `actions` [T, R] for env e (random for the others)."""
    rng = np.random.default_rng(7)
    states = []
    for t in range(actions.shape[0]):
        a = rng.integers(0, 9, size=(sim.n_envs, sim.R))
        a[e] = actions[t]
        sim.step(a)
        states.append(np.concatenate([sim.pos[e].ravel(), sim.theta[e], sim.speed[e],
                                      sim.vel[e].ravel(), sim.obs[e].ravel()]))
    return np.array(states)


def test_trajectory_independent_of_batch(traces):
    sc = from_reference_dict(traces[8]["scenario"])
    rng = np.random.default_rng(0)
    acts = rng.integers(0, 9, size=(120, 7))
    alone = BatchSim(1, time_limit=10**6)
    alone.reset([sc])
    ref = _rollout(alone, 0, acts)
    others = [generate_scenario(rng, int(rng.integers(1, 8)), 8, 8, 30.0) for _ in range(9)]
    for n_envs, slot, threads in ((4, 2, 1), (10, 9, 2)):
        sim = BatchSim(n_envs, time_limit=10**6, threads=threads)
        # load in reverse order, so reset order differs too
        for e in reversed(range(n_envs)):
            sim.reset_at(e, sc if e == slot else others[e % len(others)])
        got = _rollout(sim, slot, acts)
        np.testing.assert_array_equal(got, ref)


def test_reset_at_one_env_leaves_others_alone():
    rng = np.random.default_rng(3)
    scs = [generate_scenario(rng, 5, 6, 4, 35.0) for _ in range(3)]
    sim = BatchSim(3)
    sim.reset(scs)
    for _ in range(10):
        sim.step(np.full((3, sim.R), 7))
    before = (sim.pos.copy(), sim.obs.copy(), sim.steps.copy())
    sim.reset_at(1, scs[0])
    assert np.array_equal(sim.pos[[0, 2]], before[0][[0, 2]])
    assert np.array_equal(sim.obs[[0, 2]], before[1][[0, 2]])
    assert sim.steps[1] == 0 and sim.steps[0] == 10
    np.testing.assert_array_equal(sim.pos[1, :5], scs[0].start)


def test_same_seed_same_result():
    a = generate_scenario(42, 7, 8, 8, 40.0)
    b = generate_scenario(42, 7, 8, 8, 40.0)
    assert a.to_asvnav_dict() == b.to_asvnav_dict()
    acts = np.random.default_rng(1).integers(0, 9, size=(60, 1, 7))
    outs = []
    for sc in (a, b):
        sim = BatchSim(1)
        sim.reset([sc])
        for t in range(60):
            sim.step(acts[t])
        outs.append(sim.pos.copy())
    assert np.array_equal(outs[0], outs[1])


def test_time_limit_truncates():
    sc = generate_scenario(5, 3, 0, 0, 40.0)
    sim = BatchSim(1, time_limit=3)
    sim.reset([sc])
    res = None
    for _ in range(3):
        res = sim.step(np.full((1, sim.R), 4))
    assert res.truncated[0, :3].all() and res.done[0]
    assert not res.terminated.any()
    assert not sim.running[0]


def test_capacity_grows_for_bigger_scenarios():
    sim = BatchSim(2, max_vessels=2, max_cores=1, max_obstacles=1)
    sc = generate_scenario(0, 6, 7, 5, 30.0)
    sim.reset_at(1, sc)
    assert sim.R >= 6 and sim.V >= 7 and sim.O >= 5
    np.testing.assert_array_equal(sim.pos[1, :6], sc.start)


# ---------------------------------------------------------------- bad input
def test_bad_actions_name_env_and_vessel():
    rng = np.random.default_rng(0)
    sim = BatchSim(2)
    sim.reset([generate_scenario(rng, 3, 4, 0, 30.0) for _ in range(2)])
    acts = np.full((2, sim.R), 4)
    acts[1, 2] = 9
    with pytest.raises(ValueError, match=r"env 1, vessel 2.*out of range"):
        sim.step(acts)
    facts = np.full((2, sim.R), 4.0)
    facts[0, 1] = 2.5
    with pytest.raises(ValueError, match=r"env 0, vessel 1.*not an integer"):
        sim.step(facts)
    with pytest.raises(ValueError, match="shape"):
        sim.step(np.zeros((3, sim.R), dtype=int))
    with pytest.raises(ValueError, match="integers"):
        sim.step(np.full((2, sim.R), "a"))
    # an invalid action of an inactive (unused) slot is ignored: the step is the one a
    # valid action there gives, and the unused slot's state stays as it was
    twin = BatchSim(2)
    rng = np.random.default_rng(0)
    twin.reset([generate_scenario(rng, 3, 4, 0, 30.0) for _ in range(2)])
    assert not sim.active[:, 5].any()
    fields = ("pos", "theta", "speed", "vel", "goal", "active", "steps", "running", "obs")
    for name in fields:
        np.testing.assert_array_equal(getattr(sim, name), getattr(twin, name), err_msg=name)
    slot_before = {name: getattr(sim, name)[:, 5].copy() for name in fields[:6] + ("obs",)}
    acts = np.full((2, sim.R), 4)
    acts[:, 5] = -100
    got = sim.step(acts)
    want = twin.step(np.full((2, sim.R), 4))
    for name in fields:
        np.testing.assert_array_equal(getattr(sim, name), getattr(twin, name), err_msg=name)
    for name, before in slot_before.items():
        np.testing.assert_array_equal(getattr(sim, name)[:, 5], before, err_msg=name)
    for name in ("obs", "reward", "terminated", "truncated", "collision"):
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
    assert (sim.steps == 1).all()


def test_integral_float_actions_are_accepted():
    sc = generate_scenario(1, 3, 4, 0, 30.0)
    s1, s2 = BatchSim(1), BatchSim(1)
    s1.reset([sc])
    s2.reset([sc])
    s1.step(np.full((1, s1.R), 7))
    s2.step(np.full((1, s2.R), 7.0))
    assert np.array_equal(s1.pos, s2.pos)


# ---------------------------------------------------------------- properties
def _one_vortex(cx: float, cy: float, gamma: float, cw: bool) -> Scenario:
    return Scenario(core_pos=[[cx, cy]], core_clockwise=[cw], core_gamma=[gamma],
                    obstacle_pos=np.zeros((0, 2)), obstacle_r=[], start=[[1.0, 1.0]],
                    goal=[[2.0, 2.0]], init_theta=[0.0], init_speed=[0.0])


@settings(max_examples=60, deadline=None)
@given(st.floats(5, 45), st.floats(5, 45), st.floats(15.0, 32.0), st.booleans(),
       st.floats(0.01, 4.0), st.floats(0, 2 * math.pi))
def test_current_is_tangential(cx, cy, gamma, cw, dist, ang):
    sc = _one_vortex(cx, cy, gamma, cw)
    p = np.array([[cx + dist * math.cos(ang), cy + dist * math.sin(ang)]])
    uv = current_at(sc, p)[0]
    radial = p[0] - [cx, cy]
    assert abs(np.dot(uv, radial)) <= 1e-9 * (1 + np.linalg.norm(uv) * np.linalg.norm(radial))
    # sense of rotation: clockwise means negative angular momentum
    cross = radial[0] * uv[1] - radial[1] * uv[0]
    assert (cross < 0) == cw
    r0 = 0.5
    expect = gamma / (2 * math.pi) * (dist / r0**2 if dist <= r0 else 1 / dist)
    assert math.isclose(np.linalg.norm(uv), expect, rel_tol=1e-6)


@settings(max_examples=40, deadline=None)
@given(st.floats(15.0, 32.0), st.booleans(), st.floats(0, 2 * math.pi))
def test_current_continuous_at_core_edge(gamma, cw, ang):
    sc = _one_vortex(25.0, 25.0, gamma, cw)
    d = np.array([math.cos(ang), math.sin(ang)])
    inside = current_at(sc, [[25.0, 25.0] + (0.5 - 1e-9) * d])[0]
    outside = current_at(sc, [[25.0, 25.0] + (0.5 + 1e-9) * d])[0]
    assert np.linalg.norm(inside - outside) < 1e-6


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31))
def test_ego_frame_is_inverse_consistent(seed):
    sc = generate_scenario(seed, 4, 4, 3, 30.0)
    sim = BatchSim(1)
    sim.reset([sc])
    for _ in range(int(seed % 20)):
        sim.step(np.random.default_rng(seed).integers(0, 9, size=(1, sim.R)))
    for i in np.flatnonzero(sim.active[0]):
        th = sim.theta[0, i]
        rot = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
        o = sim.obs[0, i]
        np.testing.assert_allclose(rot @ o[0:2] + sim.pos[0, i], sim.goal[0, i], atol=1e-9)
        np.testing.assert_allclose(rot @ o[2:4], sim.vel[0, i], atol=1e-9)
        for k in range(5):
            x, y, r = o[4 + 3 * k: 7 + 3 * k]
            if abs(x) < 1e-3 and abs(y) < 1e-3:
                continue
            world = rot @ [x, y] + sim.pos[0, i]
            assert np.min(np.linalg.norm(sc.obstacle_pos - world, axis=1)) < 1e-9


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31), st.sampled_from(PAPER_SCHEDULE))
def test_generated_scenarios_satisfy_constraints(seed, stage):
    sc = generate_scenario(seed, stage.n_vessels, stage.n_cores, stage.n_obstacles,
                           stage.min_start_goal)
    w = WorldParams()
    assert sc.n_vessels == stage.n_vessels and sc.n_cores == stage.n_cores
    assert sc.n_obstacles == stage.n_obstacles
    pts = np.concatenate([sc.start, sc.goal])
    assert np.all((pts >= 2) & (pts <= 48))
    assert np.all(np.linalg.norm(sc.goal - sc.start, axis=1) >= stage.min_start_goal)
    for i in range(sc.n_vessels):
        for j in range(sc.n_vessels):
            if i != j:
                for p in (sc.start[i], sc.goal[i]):
                    assert np.linalg.norm(p - sc.start[j]) >= w.clear_r
                    assert np.linalg.norm(p - sc.goal[j]) >= w.clear_r
    for k in range(sc.n_cores):
        assert np.all((sc.core_pos[k] >= 0) & (sc.core_pos[k] <= 50))
        assert np.min(np.linalg.norm(pts - sc.core_pos[k], axis=1)) >= w.r0 + w.clear_r
        v_edge = sc.core_gamma[k] / (2 * math.pi * w.r0)
        assert 5 <= v_edge <= 10
        for m in range(k):
            assert vortices_compatible(sc.core_pos[k], sc.core_clockwise[k], sc.core_gamma[k],
                                       sc.core_pos[m], sc.core_clockwise[m], sc.core_gamma[m], w)
    for k in range(sc.n_obstacles):
        c, r = sc.obstacle_pos[k], sc.obstacle_r[k]
        assert np.all((c >= 5) & (c <= 45))
        assert np.min(np.linalg.norm(pts - c, axis=1)) >= r + w.clear_r
        if sc.n_cores:
            assert np.min(np.linalg.norm(sc.core_pos - c, axis=1)) > r + w.r0
        for m in range(k):
            assert np.linalg.norm(sc.obstacle_pos[m] - c) > r + sc.obstacle_r[m]
    assert np.all((sc.init_theta >= 0) & (sc.init_theta < 2 * math.pi))
    assert np.all((sc.init_speed >= 0) & (sc.init_speed <= 2))
    assert MAX_TRIES == 500


def test_vortex_spacing_rules():
    w = WorldParams()
    g = 2 * math.pi * 0.5 * 5  # v_edge = 5
    # same sense: need d >= g/(2 pi) * 2 = 5
    assert not vortices_compatible(np.array([0, 0.0]), True, g, np.array([4.9, 0]), True, g, w)
    assert vortices_compatible(np.array([0, 0.0]), True, g, np.array([5.1, 0]), True, g, w)
    # opposite sense: g/(2 pi (d - 1)) <= 0.8 g/(2 pi 0.5)  <=>  d >= 1.625
    assert not vortices_compatible(np.array([0, 0.0]), True, g, np.array([1.6, 0]), False, g, w)
    assert vortices_compatible(np.array([0, 0.0]), True, g, np.array([1.7, 0]), False, g, w)
