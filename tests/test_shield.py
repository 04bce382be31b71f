"""The safety layer (asvnav.policies.shield): hand-built encounters, its memory, its
neutrality when nothing is near, and the policy registry's '+shield' names."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from asvnav.policies.base import make_policy, policy_names, unexpected_params
from asvnav.policies.evaluate import rollout
from asvnav.policies.shield import M_SP, ShieldedPolicy
from asvnav.policies.steer import SteerToGoalPolicy
from asvnav.sim.batch import BatchSim
from asvnav.sim.scenario import Scenario


def scenario(start, goal, theta, speed, obstacles=(), radii=(), cores=(), gammas=(),
             name="hand:0") -> Scenario:
    """A hand-built scenario: vessels [R, 2] start/goal, headings, speeds; obstacles."""
    return Scenario(core_pos=np.array(cores, dtype=float).reshape(-1, 2),
                    core_clockwise=np.zeros(len(gammas), dtype=bool),
                    core_gamma=np.array(gammas, dtype=float),
                    obstacle_pos=np.array(obstacles, dtype=float).reshape(-1, 2),
                    obstacle_r=np.array(radii, dtype=float), start=np.array(start, float),
                    goal=np.array(goal, float), init_theta=np.array(theta, float),
                    init_speed=np.array(speed, float), name=name)


HEAD_ON = scenario(start=[(10.0, 25.0), (40.0, 25.0)], goal=[(45.0, 25.0), (5.0, 25.0)],
                   theta=[0.0, math.pi], speed=[1.0, 1.0])
OBSTACLE = scenario(start=[(10.0, 25.0)], goal=[(45.0, 25.0)], theta=[0.0], speed=[1.0],
                    obstacles=[(25.0, 25.0)], radii=[1.5])


@pytest.mark.parametrize("sc, hit", [(HEAD_ON, "vessel"), (OBSTACLE, "obstacle")])
def test_the_shield_turns_a_collision_into_a_goal(sc, hit):
    # steer-to-goal ignores everything: it runs into the other vessel / the obstacle
    plain = rollout([sc], SteerToGoalPolicy(), keep_trajectories=False)[0]
    assert [v["outcome"] for v in plain["vessels"]] == ["collision"] * sc.n_vessels
    assert {v["collision_with"] for v in plain["vessels"]} == {hit}
    shield = ShieldedPolicy(SteerToGoalPolicy())
    safe = rollout([sc], shield, keep_trajectories=False)[0]
    assert safe["collisions"] == 0, safe["vessels"]
    assert safe["interventions"] > 0 and shield.interventions == safe["interventions"]
    if hit == "vessel":  # the two vessels pass each other and go on to their goals
        assert safe["success"], safe["vessels"]
    # (steer-to-goal, which always turns back towards the goal, stays stuck in front of the
    # obstacle: the layer keeps vessels safe, the base policy must find the way round)


def test_nothing_near_means_no_change():
    rng = np.random.default_rng(5)
    obs = np.zeros((500, 39))
    obs[:, 0:2] = rng.uniform(-60, 60, (500, 2))
    obs[:, 2:4] = rng.uniform(-2, 3, (500, 2))
    # half the rows see objects, all beyond the horizon's reach (2 s x (2 + 4) m/s + 1 m)
    far = rng.uniform(14.4, 15.0, 250)
    ang = rng.uniform(0, 2 * math.pi, 250)
    obs[:250, 4] = far * np.cos(ang)
    obs[:250, 5] = far * np.sin(ang)
    obs[:250, 6] = 0.5
    base = make_policy("adaptive-iqn", taus="grid")
    # (with the 3 s default every object in perception range is within reach)
    shield = ShieldedPolicy(make_policy("adaptive-iqn", taus="grid"), horizon=2.0)
    keys = np.column_stack([np.arange(500), np.zeros(500), np.zeros(500)]).astype(np.int64)
    acts, info = shield.act_with_info(obs, keys)
    np.testing.assert_array_equal(acts, base.act(obs))
    assert not info["shield_changed"].any() and shield.interventions == 0
    assert (info["shield_clearance"] == 1e9).all() and info["shield_safe"].all()


def test_info_shows_masked_actions_and_clearances():
    # a vessel 2.2 m from an obstacle straight ahead, moving at 1 m/s towards it; steer to
    # goal accelerates straight on (action 7)
    obs = np.zeros((1, 39))
    obs[0, 0:4] = (30.0, 0.0, 1.0, 0.0)
    obs[0, 4:7] = (4.0, 0.0, 1.0)
    shield = ShieldedPolicy(SteerToGoalPolicy())
    acts, info = shield.act_with_info(obs)
    safe, clear = info["shield_safe"][0], info["shield_clearance"][0]
    assert safe.shape == (9,) and clear.shape == (9,)
    # accelerating straight on (action 7) is unsafe; the decision is a safe action
    assert not safe[7] and clear[7] < 1.0
    assert safe[acts[0]] and info["shield_changed"][0]
    assert info["base_action"][0] != acts[0]
    assert not info["shield_none_safe"][0]


def test_memory_tracks_the_own_speed_exactly_in_still_water():
    sc = scenario(start=[(10.0, 10.0)], goal=[(45.0, 40.0)], theta=[0.3], speed=[0.7])
    sim = BatchSim(1, max_vessels=1, max_cores=1, max_obstacles=1)
    sim.reset([sc])
    shield = ShieldedPolicy(SteerToGoalPolicy())
    for t in range(30):
        keys = np.array([[7, 0, t]])
        act = shield.act_keyed(sim.obs[0, :1], keys)
        slot = shield._slots[(7, 0)]
        # the estimate the decision used is the true speed through water at this step
        assert shield._mem[slot, M_SP] == pytest.approx(sim.speed[0, 0], abs=1e-12)
        actions = np.zeros((1, 1), dtype=np.int64)
        actions[0, 0] = act[0]
        sim.step(actions)
    assert shield.memories == 1 and shield.memory_starts == 1


def test_memory_restarts_on_a_gap_and_on_reset():
    shield = ShieldedPolicy(SteerToGoalPolicy())
    obs = np.zeros((1, 39))
    obs[0, 0:4] = (20.0, 0.0, 1.0, 0.0)
    for step in (0, 1, 2):
        shield.act_keyed(obs, np.array([[1, 4, step]]))
    assert shield.memory_starts == 1
    shield.act_keyed(obs, np.array([[1, 4, 9]]))  # a gap: the vessel was away
    assert shield.memory_starts == 2
    shield.act_keyed(obs, np.array([[2, 4, 10]]))  # another episode: another memory
    assert shield.memory_starts == 3 and shield.memories == 2
    shield.reset(np.array([[1, 4]]))
    assert shield.memories == 1
    shield.reset()
    assert shield.memories == 0


def test_keyed_decisions_do_not_depend_on_the_batch():
    from asvnav.sim.files import load_scenarios

    scs = [s for s in load_scenarios("paper:obstacles") if s.level == 4][:4]
    together = rollout(scs, make_policy("adaptive-iqn+shield", seed=3),
                       keep_trajectories=True)
    alone = [rollout([s], make_policy("adaptive-iqn+shield", seed=3),
                     keep_trajectories=True)[0] for s in scs]
    for a, b in zip(together, alone, strict=True):
        a.pop("index"), b.pop("index")  # the position in the batch, not the scenario key
    assert together == alone


def test_registry_names_and_parameters():
    assert {"apf+shield", "rvo+shield", "dqn+shield", "adaptive-iqn+shield"} <= set(
        policy_names())
    p = make_policy("apf+shield", shield_margin=1.5, shield_horizon=3.0)
    assert isinstance(p, ShieldedPolicy) and p.margin == 1.5 and p.n_steps == 6
    assert p.name == "apf+shield"
    assert unexpected_params("apf+shield", {"shield_margin": 1.0}) == []
    assert unexpected_params("apf+shield", {"shield_size": 1.0}) == ["shield_size"]
    assert unexpected_params("apf+shield", {"model": "x"}) == ["model"]
    for bad in ({"shield_margin": -1.0}, {"shield_horizon": math.nan},
                {"shield_current": "potential"}, {"shield_horizon": 0}):
        with pytest.raises(ValueError, match="shield"):
            make_policy("apf+shield", **bad)


def test_a_hot_swap_keeps_the_memory():
    from asvnav.policies.learned import DEFAULT_MODELS
    from asvnav.policies.learned import _as_model as load_model

    shield = make_policy("adaptive-iqn+shield")
    obs = np.zeros((1, 39))
    obs[0, 0:4] = (20.0, 0.0, 1.0, 0.0)
    shield.act_keyed(obs, np.array([[0, 0, 0]]))
    shield.swap_model(load_model(DEFAULT_MODELS["iqn"]))
    shield.act_keyed(obs, np.array([[0, 0, 1]]))
    assert shield.memory_starts == 1 and shield.memories == 1


@pytest.mark.parametrize("clockwise", [False, True])
def test_vortex_fit_recovers_a_single_vortex(clockwise):
    from asvnav.policies.shield import vortex_fit
    from asvnav.sim.batch import current_at

    sc = scenario(start=[(5.0, 5.0)], goal=[(45.0, 45.0)], theta=[0.0], speed=[0.0],
                  cores=[(20.0, 30.0)], gammas=[25.0])
    sc.core_clockwise[:] = clockwise
    p, h = np.array([[26.0, 24.0]]), 1e-5
    c0 = current_at(sc, p)[0]
    # the gradient by central differences: symmetric and traceless outside the core
    du = (current_at(sc, p + [h, 0]) - current_at(sc, p - [h, 0]))[0] / (2 * h)
    dv = (current_at(sc, p + [0, h]) - current_at(sc, p - [0, h]))[0] / (2 * h)
    a, b = du[0], dv[0]
    assert dv[1] == pytest.approx(-a, abs=1e-6) and du[1] == pytest.approx(b, abs=1e-6)
    kre, kim, zx, zy = vortex_fit(c0[0], c0[1], a, b, p[0, 0], p[0, 1])
    assert (zx, zy) == pytest.approx((20.0, 30.0), abs=1e-4)  # the centre, found
    for q in ([30.0, 30.0], [12.0, 36.0], [24.0, 27.0]):  # elsewhere outside the core
        dx, dy = q[0] - zx, q[1] - zy
        w = complex(kre, kim) / complex(dx, dy)
        assert (w.real, -w.imag) == pytest.approx(tuple(current_at(sc, np.array([q]))[0]),
                                                   abs=1e-4)


def test_filter_shields_outside_decisions_like_the_wrapped_policy():
    # a level-4-like random scene: the layer over steer-to-goal, called as a wrapper and as
    # a filter of the same proposals, decides the same and keeps the same memories
    from asvnav.sim.generate import generate_scenario

    rng = np.random.default_rng(3)
    scs = [generate_scenario(rng, 7, 8, 8, 40.0) for _ in range(3)]
    sim = BatchSim(3, max_vessels=7, max_cores=8, max_obstacles=8, time_limit=200)
    sim.reset(scs)
    steer = SteerToGoalPolicy()
    wrapped, outside = ShieldedPolicy(SteerToGoalPolicy()), ShieldedPolicy(None)
    changed = 0
    for _ in range(60):
        live = sim.active & sim.running[:, None]
        if not live.any():
            break
        obs = sim.obs[live]
        e, r = np.nonzero(live)
        keys = np.stack([e, r, sim.steps[e]], axis=1)
        a = wrapped.act_keyed(obs, keys)
        base = steer.act(obs)
        b = outside.filter(obs, keys, base, outside._near[base])
        np.testing.assert_array_equal(a, b)
        changed += int(outside.last_changed.sum())
        acts = np.zeros((3, sim.R), dtype=np.int64)
        acts[live] = a
        sim.step(acts)
    assert changed > 0 and outside.interventions == wrapped.interventions == changed
    with pytest.raises(TypeError, match="filter"):
        outside.act(obs)
    with pytest.raises(ValueError, match="base actions"):
        outside.filter(obs[:1], keys[:1], np.array([9]), np.zeros((1, 9)))
    with pytest.raises(ValueError, match="keys"):
        outside.filter(obs[:1], keys[:1, :2], base[:1], np.zeros((1, 9)))


def test_the_safety_commands_help_states_the_layers_defaults():
    """`asvnav safety --help` names the layer's defaults without importing the layer: they
    must be the layer's own."""
    import inspect

    from asvnav.experiments.safety import LAYER_DEFAULTS
    from asvnav.policies.shield import CURRENT_MODELS

    d = inspect.signature(ShieldedPolicy.__init__).parameters
    assert LAYER_DEFAULTS == (
        f"horizon {d['horizon'].default:g} s, margin {d['margin'].default:g} m, margin "
        f"per current {d['margin_per_current'].default:g} s, current {d['current'].default}")
    import argparse

    from asvnav.experiments import safety

    parser = argparse.ArgumentParser()
    safety.register(parser.add_subparsers())
    choices = next(a.choices for a in parser._subparsers._group_actions[0].choices[  # type: ignore[union-attr]
        "safety"]._actions if a.dest == "shield_current")
    assert tuple(choices) == CURRENT_MODELS
    # and every --shield-<name> help that states a default states the layer's own
    from asvnav.policies.commands import SHIELD_OPTIONS, add_shield_args

    p = argparse.ArgumentParser()
    add_shield_args(p)
    helps = {a.dest: a.help for a in p._actions if a.dest.startswith("shield_")}
    assert sorted(helps) == sorted(f"shield_{k}" for k in SHIELD_OPTIONS)
    stated = 0
    for k in SHIELD_OPTIONS:
        m = re.search(r"\(default (\S+?)[:)]", helps[f"shield_{k}"] or "")
        if m and k in d:
            default = d[k].default
            assert m.group(1) == (f"{default:.1f}" if isinstance(default, float)
                                  else str(default)), k
            stated += 1
    assert stated == 4  # horizon, margin, margin per current, current


def test_values_the_protocol_accepts_never_break_the_layer():
    """Every observation value at float32's limits (what `decode_obs` lets through), in a
    vessel's memory and in its newest sample: the default layer neither crashes nor reads
    outside its grid, its single and batched decisions agree, and a huge current is
    clipped: its paths are finite and the same as for any other current above the clip."""
    from asvnav.protocol import FLOAT32_MAX

    o = np.zeros(39)
    o[0:4] = (20.0, 0.0, 1.5, 0.0)
    o[4:7] = (2.5, 0.0, 1.0)  # an obstacle dead ahead
    o[19:23] = (6.0, 3.0, -1.0, 0.0)  # a vessel ahead, to port
    one, batched = make_policy("apf+shield"), make_policy("apf+shield")
    ep = 0
    for i in range(39):
        for v in (FLOAT32_MAX, -FLOAT32_MAX, 1e30):
            ep += 1
            for step in range(4):
                q = o.copy()
                if step == 1:
                    q[i] = v
                key = (ep, 0, step)
                a = one.decide_one(q, q.tolist(), key)
                b = int(batched.act_keyed(q[None], np.array([key]))[0])
                assert a == b and 0 <= a < 9
                assert one.last_none_safe.tolist() == batched.last_none_safe.tolist()
    # a measured current of 3e38 m/s, the obstacle out of the margin's way: the paths move
    # with at most MAX_CURRENT, so they are finite, and with the current held (constant)
    # they are those of a 4 m/s current (unclipped, they end 5e4 m or 1e9 m away)
    far = o.copy()
    far[4:7] = (15.0, 0.0, 1.0)
    seen = []
    for c in (4.0, 1e6, 3e38, FLOAT32_MAX):
        q = far.copy()
        q[3] = c
        _, held = ShieldedPolicy(make_policy("apf"), current="constant").act_with_info(q[None])
        _, dflt = make_policy("apf+shield").act_with_info(q[None], np.array([[1, 0, 0]]))
        assert np.isfinite(dflt["shield_clearance"]).all()
        seen.append(held["shield_clearance"].round(9).tolist())
    assert seen[0] == seen[1] == seen[2] == seen[3]


_PARITY = """
import json, sys
import numpy as np
from asvnav.policies.base import make_policy
from asvnav.sim import kernels
rng = np.random.default_rng(4)
obs = np.zeros((16, 39))
obs[:, 0:4] = rng.normal(size=(16, 4)) * (10.0, 10.0, 1.0, 1.0)
obs[:, 4:7] = (3.0, 0.5, 1.0)
obs[:, 19:23] = rng.normal(size=(16, 4)) * (4.0, 4.0, 1.0, 1.0)
obs[7, 3] = 3e38  # a hostile current (NaN paths)
p = make_policy("apf+shield")
make_policy("iqn+shield")  # a second layer in the process: no second warning
out = []
for i, o in enumerate(obs):
    a = p.decide_one(o, o.tolist(), (0, 0, i))
    b, info = p.act_with_info(o[None], np.array([[1, 0, i]]))
    out.append([a, int(b[0]), info["shield_clearance"][0].tolist()])
print(json.dumps([kernels.HAVE_NUMBA, out]))
"""


def test_the_pure_python_layer_decides_as_the_compiled_one():
    """Without numba (ASVNAV_NO_JIT=1) the layer's kernels run as Python: the same
    decisions and clearances, also for a hostile sample, and one warning that says so."""
    import json
    import os
    import subprocess
    import sys

    def run(no_jit: bool) -> list:
        env = dict(os.environ)
        env.pop("ASVNAV_NO_JIT", None)
        if no_jit:
            env["ASVNAV_NO_JIT"] = "1"
        res = subprocess.run([sys.executable, "-c", _PARITY], env=env, capture_output=True,
                             text=True, check=True, timeout=600)
        jit, out = json.loads(res.stdout.strip().splitlines()[-1])
        assert jit is not no_jit
        # without numba the layer says so, once per process (a vessel host's base install)
        assert res.stderr.count("numba is not in use (not installed, or ASVNAV_NO_JIT=1): "
                                "the safety layer") == int(no_jit)
        return out

    compiled, python = run(False), run(True)
    assert [r[:2] for r in compiled] == [r[:2] for r in python]
    assert any(r[0] != 4 for r in compiled)  # not one action throughout
    np.testing.assert_allclose(np.array([r[2] for r in compiled]),
                               np.array([r[2] for r in python]), rtol=1e-12, atol=1e-12)
