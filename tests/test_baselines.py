"""APF and RVO baselines: agreement with the reference decisions, properties, input checks."""

from __future__ import annotations

import gzip
import json
import logging
import math
from functools import cache
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from asvnav.policies.apf import APFPolicy
from asvnav.policies.base import Policy, make_policy
from asvnav.policies.rvo import RVOPolicy, in_between
from asvnav.sim.layout import ANGULAR_VELOCITIES, DYNAMIC_SLICE, OBS_DIM, STATIC_SLICE

DATA = Path(__file__).parent / "data" / "decisions_seed101.json.gz"
logger = logging.getLogger(__name__)


@cache
def decisions() -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """(observations [3000, 39], {"apf": int [3000], "rvo": int [3000]})."""
    with gzip.open(DATA, "rt") as fh:
        rows = json.load(fh)
    obs = np.array([r["observation"] for r in rows], dtype=np.float64)
    return obs, {k: np.array([r[k] for r in rows], dtype=np.int64) for k in ("apf", "rvo")}


@pytest.mark.parametrize("name", ["apf", "rvo"])
def test_agreement_with_reference_decisions(name: str) -> None:
    obs, ref = decisions()
    policy = make_policy(name)
    assert isinstance(policy, Policy) and policy.name == name
    actions = policy.act(obs)
    assert actions.dtype == np.int64 and actions.shape == (len(obs),)
    agreement = float((actions == ref[name]).mean())
    logger.info("%s agreement with the reference: %.4f", name, agreement)
    # every one of the 3,000 reference decisions is reproduced (measured): require all
    differ = np.flatnonzero(actions != ref[name])
    assert differ.size == 0, f"{name}: {differ.size} decisions differ, rows {differ[:10]}"


def test_rvo_fallback_rows_are_exercised() -> None:
    """The data holds rows with no admissible velocity; the fallback must decide those."""
    obs, ref = decisions()
    actions, info = RVOPolicy().act_with_info(obs)
    stuck = ~info["admissible"]
    assert 0 < stuck.sum() < 10
    np.testing.assert_array_equal(actions[stuck], ref["rvo"][stuck])


def test_rvo_close_objects_follow_reference_quirk() -> None:
    """Rows with an object inside its cone radius (a cone about pi wide) depend on the
    reference's angle test and its last-bit rounding; all of them must agree."""
    obs, ref = decisions()
    cones = RVOPolicy().cones(obs)
    close = (cones["valid"] & (cones["dist"] <= cones["radius"])).any(axis=1)
    assert close.sum() > 50
    np.testing.assert_array_equal(RVOPolicy().act(obs[close]), ref["rvo"][close])


# ------------------------------------------------------------------ random observations
def _polar(r: float, a: float) -> tuple[float, float]:
    return r * math.cos(a), r * math.sin(a)


angles = st.floats(-math.pi, math.pi, allow_nan=False)
goal_st = st.tuples(st.floats(2.1, 60.0), angles)
vel_st = st.tuples(st.floats(0.0, 3.0), angles)
static_st = st.lists(st.tuples(st.floats(2.1, 16.0), angles), max_size=5)
vessel_st = st.lists(
    st.tuples(st.floats(1.0, 15.5), angles, st.floats(0.0, 3.0), angles), max_size=5
)
observation = st.builds(lambda g, v, s, d: (g, v, s, d), goal_st, vel_st, static_st, vessel_st)


def build_obs(spec) -> np.ndarray:
    """(goal, vel, statics, vessels) polar spec -> observation [39]."""
    (gr, ga), (vr, va), statics, vessels = spec
    obs = np.zeros(OBS_DIM)
    obs[0:2] = _polar(gr, ga)
    obs[2:4] = _polar(vr, va)
    for k, (r, a) in enumerate(statics):
        obs[STATIC_SLICE.start + 3 * k : STATIC_SLICE.start + 3 * k + 3] = (*_polar(r, a), 1.0)
    for k, (r, a, s, b) in enumerate(vessels):
        base = DYNAMIC_SLICE.start + 4 * k
        obs[base : base + 4] = (*_polar(r, a), *_polar(s, b))
    return obs


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(goal_st, vel_st), min_size=1, max_size=16))
def test_apf_with_nothing_observed_turns_to_goal(specs) -> None:
    obs = np.stack([build_obs((g, v, [], [])) for g, v in specs])
    actions, info = APFPolicy().act_with_info(obs)
    goal, vel = obs[:, 0:2], obs[:, 2:4]
    # the force is pure attraction, parallel to the goal
    cross = goal[:, 0] * info["force"][:, 1] - goal[:, 1] * info["force"][:, 0]
    np.testing.assert_allclose(cross, 0.0, atol=1e-6 * np.abs(info["force"]).max())
    to_goal = np.arctan2(goal[:, 1], goal[:, 0]) - np.arctan2(vel[:, 1], vel[:, 0])
    to_goal = (to_goal + math.pi) % (2 * math.pi) - math.pi
    w = np.asarray(ANGULAR_VELOCITIES)[actions % 3]
    half_step = ANGULAR_VELOCITIES[2] / 2  # pi/12: half-way between w = 0 and pi/6
    clear = np.abs(np.abs(to_goal) - half_step) > 1e-9
    turn = clear & (np.abs(to_goal) > half_step) & (np.abs(to_goal) < math.pi - 1e-9)
    aligned = clear & (np.abs(to_goal) < half_step)
    assert np.all(np.sign(w[turn]) == np.sign(to_goal[turn]))
    assert np.all(w[aligned] == 0.0)
    slow = np.hypot(vel[:, 0], vel[:, 1]) < 1.0
    assert np.all(actions[slow] // 3 == 2)


def spec_cones(obs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Cones straight from the issue's spec: (apex [B, 10, 2], axis [B, 10], half-angle
    [B, 10], proper bool [B, 10]); proper = observed and farther than the cone radius."""
    ves = obs[:, DYNAMIC_SLICE].reshape(-1, 5, 4)
    sta = obs[:, STATIC_SLICE].reshape(-1, 5, 3)
    pos = np.concatenate([ves[..., 0:2], sta[..., 0:2]], axis=1)
    apex = np.concatenate([(obs[:, None, 2:4] + ves[..., 2:4]) / 2, np.zeros_like(sta[..., :2])], 1)
    radius = np.concatenate([np.full(ves.shape[:2], 3.2), 2 * sta[..., 2] * 1.5 + 1.6], axis=1)
    dist = np.hypot(pos[..., 0], pos[..., 1]) + 0.001
    seen = (np.abs(pos[..., 0]) >= 1e-3) | (np.abs(pos[..., 1]) >= 1e-3)
    half = np.arcsin(np.minimum(radius / dist, 1.0))
    return apex, np.arctan2(pos[..., 1], pos[..., 0]), half, seen & (dist > radius)


def strictly_inside(v: np.ndarray, obs: np.ndarray, margin: float = 1e-7) -> np.ndarray:
    """v [B, 2] -> bool [B]: v lies inside a proper spec cone by more than margin (rad)."""
    apex, axis, half, proper = spec_cones(obs)
    rel = v[:, None, :] - apex
    off = np.arctan2(rel[..., 1], rel[..., 0]) - axis
    off = np.abs((off + math.pi) % (2 * math.pi) - math.pi)
    return (proper & (off < half - margin)).any(axis=1)


@settings(max_examples=60, deadline=None)
@given(st.lists(observation, min_size=1, max_size=16))
def test_rvo_avoids_cones_when_it_can(specs) -> None:
    obs = np.stack([build_obs(s) for s in specs])
    policy = RVOPolicy()
    actions, info = policy.act_with_info(obs)
    assert actions.shape == (len(obs),) and np.all((actions >= 0) & (actions < 9))
    adm = info["admissible"]
    assert not np.any(strictly_inside(info["velocity"][adm], obs[adm]))
    # admissible is False exactly when every candidate is blocked
    cand, valid = policy.candidates(obs)
    blocked = policy.blocked(obs)
    np.testing.assert_array_equal(adm, (valid & ~blocked).any(axis=1))
    # and an admissible choice is the candidate nearest to v_pref
    v_pref = info["v_pref"]
    gap = np.hypot(*(cand - v_pref[:, None, :]).transpose(2, 0, 1))
    best = np.where(valid & ~blocked, gap, np.inf).min(axis=1)
    chosen = np.hypot(*(info["velocity"] - v_pref).T)
    np.testing.assert_allclose(chosen[adm], best[adm], atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(st.lists(observation, min_size=1, max_size=8))
def test_rvo_fast_cone_test_matches_angle_test(specs) -> None:
    """The fast ray form agrees with the reference's angle test, except for a candidate on
    a cone's edge (to 1e-9 rad), where the two round differently: hypothesis found one
    whose angle equalled the edge's to the last bit (`test_rvo_edge_ties`)."""
    obs = np.stack([build_obs(s) for s in specs])
    policy = RVOPolicy()
    fast, exact = policy.blocked(obs), policy.blocked(obs, exact=True)
    for b, j in zip(*np.nonzero(fast != exact), strict=True):
        assert _edge_gap(policy, obs, b, j) < 1e-9, (b, j, _edge_gap(policy, obs, b, j))


def _edge_gap(policy: RVOPolicy, obs: np.ndarray, b: int, j: int) -> float:
    """Smallest angle (rad) between candidate j of row b and an edge of a valid cone."""
    cones = policy.cones(obs)
    cand, _ = policy.candidates(obs)
    gaps = [math.inf]
    for k in np.flatnonzero(cones["valid"][b]):
        d = cand[b, j] - cones["apex"][b, k]
        td = math.atan2(d[1], d[0])
        for edge in (cones["right"][b, k], cones["left"][b, k]):
            gaps.append(abs(math.remainder(td - edge, 2 * math.pi)))
    return min(gaps)


def test_rvo_edge_ties() -> None:
    """The case hypothesis found: candidate 100 lies on the left edge of the cone of a
    vessel at (1, 1): the angle test (inclusive) blocks it, the ray form does not. Only
    such ties may differ."""
    obs = build_obs(((3.0, 0.0), (0.04, 0.0), [], [(1.0, 1.0, 0.0, 0.0)]))[None]
    policy = RVOPolicy()
    fast, exact = policy.blocked(obs), policy.blocked(obs, exact=True)
    assert np.flatnonzero(fast[0] != exact[0]).tolist() == [100]
    assert _edge_gap(policy, obs, 0, 100) == 0.0


@settings(max_examples=30, deadline=None)
@given(angles, goal_st, vel_st, st.floats(4.7, 5.25))
def test_rvo_fallback_trades_time_to_collision_against_speed(turn, goal, vel, dist) -> None:
    """Three obstacles at 120 degrees block every candidate (apex-0 cones of half-angle
    asin(4.6 / d) > 60 degrees); the choice minimises 0.2 / tc + |v - v_pref|, with tc the
    ray's time to reach the nearest inflated circle (plain geometry), plus 0.001."""
    statics = [(dist, turn + k * 2 * math.pi / 3) for k in range(3)]
    obs = build_obs((goal, vel, statics, []))[None, :]
    policy = RVOPolicy()
    _, info = policy.act_with_info(obs)
    assert not info["admissible"][0]
    cand, valid = policy.candidates(obs)
    cand = cand[0][valid[0]]
    centres = obs[0, STATIC_SLICE].reshape(5, 3)[:3, :2]
    centre_dist = np.hypot(centres[:, 0], centres[:, 1]) + 0.001
    radius = 2 * 1.0 * 1.5 + 1.6
    speed = np.hypot(cand[:, 0], cand[:, 1])
    off = np.arctan2(cand[:, 1], cand[:, 0])[:, None] - np.arctan2(centres[:, 1], centres[:, 0])
    along = centre_dist * np.cos(off)
    across = centre_dist * np.abs(np.sin(off))
    hit = (across <= radius) & (along > 0)
    to_circle = along - np.sqrt(np.maximum(radius**2 - across**2, 0.0))
    tc = np.where(hit, to_circle / (speed[:, None] + 0.001), np.inf).min(axis=1) + 0.001
    cost = 0.2 / tc + np.hypot(*(cand - info["v_pref"][0]).T)
    # the chosen velocity is a candidate, and its cost is the minimum (symmetric layouts
    # can tie to the last bit, so compare costs rather than the arg-min itself)
    chosen = np.argmin(np.hypot(*(cand - info["velocity"][0]).T))
    np.testing.assert_allclose(info["velocity"][0], cand[chosen], atol=1e-12)
    assert cost[chosen] <= cost.min() + 1e-9


def test_in_between_wrap() -> None:
    """Edges more than pi apart are handled by wrapping; exactly opposite edges are not."""
    # an ordinary cone around +x, a cone around -x that straddles +-pi
    assert in_between(np.array(-0.3), np.array(0.1), np.array(0.3))
    assert not in_between(np.array(-0.3), np.array(0.5), np.array(0.3))
    assert in_between(np.array(2.9), np.array(-3.1), np.array(-2.9))
    assert not in_between(np.array(2.9), np.array(0.0), np.array(-2.9))
    # right > left with |right - left| <= pi: nothing is inside
    assert not in_between(np.array(1.0), np.array(1.5), np.array(-1.0))


# ------------------------------------------------------------------ interface and inputs
@pytest.mark.parametrize("cls", [APFPolicy, RVOPolicy])
@pytest.mark.parametrize("shape", [(38,), (2, 38), (2, 3, 39), (), (39, 2)])
def test_bad_shapes_raise(cls, shape) -> None:
    with pytest.raises(ValueError, match="shape"):
        cls().act(np.zeros(shape))


@pytest.mark.parametrize("cls", [APFPolicy, RVOPolicy])
def test_single_vector_and_batch_agree(cls) -> None:
    obs, _ = decisions()
    policy = cls()
    batch = policy.act(obs[:20])
    singles = np.concatenate([policy.act(o) for o in obs[:20]])
    np.testing.assert_array_equal(batch, singles)
    _, info = policy.act_with_info(obs[:20])
    assert all(v.shape[0] == 20 for v in info.values())


def test_info_keys() -> None:
    obs, _ = decisions()
    _, apf = APFPolicy().act_with_info(obs[:5])
    _, rvo = RVOPolicy().act_with_info(obs[:5])
    assert apf["force"].shape == (5, 2)
    assert rvo["velocity"].shape == (5, 2) and rvo["admissible"].dtype == bool
