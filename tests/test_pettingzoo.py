"""The PettingZoo env against PettingZoo's own test suite and a SuperSuit training pipeline;
its observation bounds, fixed agents, refused actions, state and rendering."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pettingzoo.test import (
    api_test,
    max_cycles_test,
    parallel_api_test,
    parallel_seed_test,
    render_test,
)

import asvnav.pettingzoo_env as pz
from asvnav.pettingzoo_env import (
    InvalidActionError,
    KinematicLimits,
    MarineParallelEnv,
    env,
    observation_bounds,
    parallel_env,
)
from asvnav.sim.files import load_scenario
from asvnav.sim.generate import Stage, generate_scenario
from asvnav.sim.scenario import Scenario

ROOT = Path(__file__).resolve().parents[1]


def test_parallel_api_on_a_fixed_scenario_with_obstacles_and_on_drawn_ones() -> None:
    parallel_api_test(parallel_env(scenario=load_scenario("paper:obstacles:450"),
                                   max_cycles=60), num_cycles=200)
    parallel_api_test(parallel_env(max_cycles=30), num_cycles=200)


def test_parallel_seed_test() -> None:
    parallel_seed_test(lambda: parallel_env(max_cycles=50), num_cycles=120)


def test_api_test_on_the_aec_conversion() -> None:
    api_test(env(max_cycles=40), num_cycles=200)


def test_max_cycles_test() -> None:
    max_cycles_test(pz)


@pytest.mark.filterwarnings("ignore:State numpy array is all zeros")  # after the episode
def test_state_test() -> None:
    from pettingzoo.test import state_test

    state_test(env(max_cycles=30), parallel_env(max_cycles=30), num_cycles=50)


def test_render_test_with_both_modes() -> None:
    render_test(lambda render_mode=None: env(render_mode=render_mode, max_cycles=20))


def test_rgb_frame_shows_the_vessels_moving() -> None:
    """Frames differ as the vessels move (the trail and hull are drawn), and are RGB."""
    e = parallel_env(render_mode="rgb_array", max_cycles=50)
    e.reset(seed=2)
    first = e.render()
    for _ in range(10):
        e.step({a: 6 for a in e.agents})
    later = e.render()
    assert first is not None and later is not None
    assert first.shape == later.shape and first.shape[2] == 3 and first.dtype == np.uint8
    assert np.count_nonzero(np.any(first != later, axis=2)) > 200
    assert parallel_env().render() is None  # render_mode None draws nothing


def test_supersuit_pipeline_runs_1000_steps() -> None:
    """normalize_obs_v0 -> black_death_v3 -> pettingzoo_env_to_vec_env_v1 ->
    concat_vec_envs_v1: the usual route into SB3/CleanRL-style training."""
    import supersuit as ss

    penv = ss.normalize_obs_v0(parallel_env(max_cycles=100))
    penv = ss.black_death_v3(penv)
    venv = ss.pettingzoo_env_to_vec_env_v1(penv)
    venv = ss.concat_vec_envs_v1(venv, 2, num_cpus=0, base_class="gymnasium")
    obs, _ = venv.reset(seed=0)
    assert obs.shape == (6, 39)
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(1000):
        obs, rew, term, trunc, _ = venv.step(rng.integers(0, 9, size=6))
        assert obs.shape == (6, 39) and np.all(np.isfinite(obs)) and np.all(np.isfinite(rew))
        assert obs.min() >= 0.0 and obs.max() <= 1.0  # normalized by the finite bounds
        ends += int(np.sum(term | trunc))
    assert ends >= 6 * 9  # episodes ended (max_cycles 100) and the vector env reset them


def test_possible_agents_are_fixed_and_spaces_are_per_agent() -> None:
    """possible_agents is the configuration's largest vessel count, whatever one reset
    draws; every agent has its own space objects (seeding one leaves the others alone)."""
    def draw(rng: np.random.Generator) -> Scenario:
        return generate_scenario(rng, int(rng.integers(1, 5)), 2, 0, 20.0)

    lim = KinematicLimits.for_stage(Stage(0, 4, 2, 0, 20.0))
    e = parallel_env(scenario_fn=draw, limits=lim, max_cycles=20)
    assert e.possible_agents == [f"vessel_{i}" for i in range(4)]
    counts = set()
    for seed in range(12):
        obs, _ = e.reset(seed=seed)
        counts.add(len(obs))
        assert e.possible_agents == [f"vessel_{i}" for i in range(4)]
        assert set(e.agents) == set(obs) and set(e.agents) <= set(e.possible_agents)
    assert len(counts) > 1
    spaces = [e.action_space(a) for a in e.possible_agents]
    assert len({id(s) for s in spaces}) == 4
    assert len({id(e.observation_space(a)) for a in e.possible_agents}) == 4
    for i, s in enumerate(spaces):
        s.seed(100 + i)
    assert len({tuple(s.sample() for _ in range(20)) for s in spaces}) == 4
    with pytest.raises(ValueError, match="needs limits"):
        parallel_env(scenario_fn=draw)
    small = KinematicLimits.for_stage(Stage(0, 2, 2, 0, 20.0))
    e = parallel_env(scenario_fn=lambda rng: generate_scenario(rng, 4, 2, 0, 20.0),
                     limits=small)
    with pytest.raises(ValueError, match="max_vessels 4 exceeds"):
        e.reset(seed=0)


@pytest.mark.parametrize("bad", [3.7, 3.0, -1, 9, True, "4", None, np.float64(2.0),
                                 np.array([1, 2])])
def test_invalid_actions_are_refused(bad: object) -> None:
    e = parallel_env(max_cycles=10)
    e.reset(seed=0)
    acts: dict[str, object] = {a: 4 for a in e.agents}
    acts["vessel_1"] = bad
    with pytest.raises(InvalidActionError, match="vessel_1"):
        e.step(acts)


def test_unknown_missing_and_ended_agents_are_refused() -> None:
    e = parallel_env(max_cycles=10)
    e.reset(seed=0)
    with pytest.raises(InvalidActionError, match="'vessel_7': not an agent"):
        e.step({**{a: 4 for a in e.agents}, "vessel_7": 4})
    with pytest.raises(InvalidActionError, match="missing action for live agent vessel_2"):
        e.step({"vessel_0": 4, "vessel_1": 4})
    with pytest.raises(InvalidActionError, match="must be a dict"):
        e.step([4, 4, 4])  # type: ignore[arg-type]
    e.step({a: np.int64(4) for a in e.agents})  # numpy integers are fine
    while e.agents:
        e.step({a: 4 for a in e.agents})
    with pytest.raises(InvalidActionError, match="not live"):
        e.step({"vessel_0": 4})
    assert e.step({}) == ({}, {}, {}, {}, {})  # nothing left to act: empty dicts


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.dictionaries(st.one_of(st.text(max_size=10), st.sampled_from(
    ["vessel_0", "vessel_1", "vessel_2", "vessel_3"]), st.integers()),
    st.one_of(st.integers(-10, 20), st.floats(allow_nan=True), st.text(max_size=3),
              st.none(), st.booleans(), st.lists(st.integers(0, 8), max_size=2)),
    max_size=5))
def test_fuzzed_action_dicts_step_or_raise_invalid_action(actions: dict) -> None:
    e = parallel_env(max_cycles=5)
    e.reset(seed=1)
    try:
        obs, *_ = e.step(actions)
    except InvalidActionError:
        return
    assert set(obs) == {"vessel_0", "vessel_1", "vessel_2"}


def test_time_limit_is_an_alias_of_max_cycles() -> None:
    e = MarineParallelEnv(time_limit=7)
    assert e.max_cycles == e.time_limit == 7
    e.reset(seed=0)
    n = 0
    while e.agents:
        e.step({a: 4 for a in e.agents})
        n += 1
    assert n <= 7
    with pytest.raises(ValueError, match="not both"):
        MarineParallelEnv(max_cycles=5, time_limit=7)
    with pytest.raises(ValueError, match="render_mode"):
        MarineParallelEnv(render_mode="ansi")


def test_bounds_table_in_the_docs_matches_the_default_env() -> None:
    """docs/pettingzoo.md gives the default env's bounds; they are the ones it uses."""
    text = (ROOT / "docs" / "pettingzoo.md").read_text()
    high = parallel_env().observation_space("vessel_0").high
    for slot, idx in (("goal", 0), ("velocity", 2), ("obstacle x, y", 4),
                      ("obstacle radius", 6), ("vessel x, y", 19), ("vessel vx, vy", 21)):
        m = re.search(rf"\| {re.escape(slot)} .*?\| *([0-9.,]+) *\|\s*$", text, re.M)
        assert m, slot
        assert float(m.group(1).replace(",", "")) == pytest.approx(float(high[idx]),
                                                                    rel=1e-4), slot


def _extreme_scenario(data: st.DataObject) -> Scenario:
    """A scenario built to push the bounds: vessels in and next to vortex cores, at top
    speed, goals far apart, obstacles and vessels crowding the perception range."""
    n_v = data.draw(st.integers(1, 6))
    n_c = data.draw(st.integers(0, 5))
    n_o = data.draw(st.integers(0, 6))
    xy = st.tuples(st.floats(0, 50), st.floats(0, 50))
    cores = np.array([data.draw(xy) for _ in range(n_c)]).reshape(-1, 2)
    start = []
    for i in range(n_v):
        if n_c and data.draw(st.booleans()):
            c = cores[i % n_c]
            ang = data.draw(st.floats(0, 2 * math.pi))
            rr = data.draw(st.floats(0, 0.6))
            start.append((c[0] + rr * math.cos(ang), c[1] + rr * math.sin(ang)))
        else:
            start.append(data.draw(xy))
    return Scenario(
        core_pos=cores,
        core_clockwise=np.array([data.draw(st.booleans()) for _ in range(n_c)], dtype=bool),
        core_gamma=np.array([2 * math.pi * 0.5 * data.draw(st.floats(5, 10))
                             for _ in range(n_c)]),
        obstacle_pos=np.array([data.draw(xy) for _ in range(n_o)]).reshape(-1, 2),
        obstacle_r=np.array([data.draw(st.floats(0.2, 1.0)) for _ in range(n_o)]),
        start=np.array(start), goal=np.array([data.draw(xy) for _ in range(n_v)]),
        init_theta=np.array([data.draw(st.floats(0, 6.28)) for _ in range(n_v)]),
        init_speed=np.array([data.draw(st.floats(0, 2.0)) for _ in range(n_v)]))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_observations_and_state_never_leave_their_bounds(data: st.DataObject) -> None:
    sc = _extreme_scenario(data)
    cycles = data.draw(st.integers(1, 40))
    e = parallel_env(scenario=sc, max_cycles=cycles)
    obs, _ = e.reset()
    rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
    while True:
        for a, o in obs.items():
            space = e.observation_space(a)
            assert space.contains(o), (a, o[~((o >= space.low) & (o <= space.high))])
        assert e.state_space.contains(e.state())
        if not e.agents:
            break
        obs, *_ = e.step({a: int(rng.integers(0, 9)) for a in e.agents})


def test_bounds_of_a_stage_cover_every_scenario_it_draws() -> None:
    stage = Stage(0, 5, 6, 4, 35.0)
    lim = KinematicLimits.for_stage(stage)
    rng = np.random.default_rng(5)
    for _ in range(20):
        sc = generate_scenario(rng, 5, 6, 4, 35.0)
        assert lim.violation(sc) is None
    low, high = observation_bounds(lim, 1000)
    assert np.all(np.isfinite(low)) and np.all(np.isfinite(high)) and np.all(high > low)


def test_docs_training_loop_runs() -> None:
    """The training loop of docs/pettingzoo.md runs as it is written."""
    text = (ROOT / "docs" / "pettingzoo.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    loop = next(b for b in blocks if "def greedy" in b)
    assert len(loop.strip().splitlines()) <= 25
    scope: dict[str, object] = {}
    exec(compile(loop, "docs/pettingzoo.md", "exec"), scope)  # noqa: S102
    W = scope["W"]
    assert isinstance(W, np.ndarray) and W.shape == (9, 40) and np.all(np.isfinite(W))
    assert np.any(W != 0)
