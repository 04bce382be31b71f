"""Scenario files, the PettingZoo adapter, import hygiene and the CLI surface."""

from __future__ import annotations

import functools
import gzip
import json
import subprocess
import sys
from typing import Any

import numpy as np
import pytest
from conftest import DATA
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from asvnav.cli import build_parser, main
from asvnav.sim import ScenarioError
from asvnav.sim.files import load_scenario, load_scenarios, save_scenarios


def test_builtin_sets_load():
    obs = load_scenarios("paper:obstacles")
    free = load_scenarios("paper:no-obstacles")
    assert len(obs) == len(free) == 500
    for k in range(5):
        lv = [s for s in obs if s.level == k]
        assert len(lv) == 100
        assert {(s.n_vessels, s.n_cores, s.n_obstacles) for s in lv} == {(3 + k, 4 + k, 4 + k)}
    assert {s.n_obstacles for s in free} == {0}
    assert load_scenario("paper:obstacles:17").name.endswith(":17")


@pytest.mark.parametrize("fmt", ["asvnav", "reference"])
@pytest.mark.parametrize("suffix", [".json", ".json.gz"])
def test_round_trip(tmp_path, fmt, suffix):
    scs = load_scenarios("paper:obstacles")[:5]
    path = tmp_path / f"s{suffix}"
    save_scenarios(path, scs, fmt=fmt)
    back = load_scenarios(path)
    for a, b in zip(scs, back, strict=True):
        assert a.to_reference_dict() == b.to_reference_dict()
    one = tmp_path / f"one{suffix}"
    save_scenarios(one, scs[2], fmt=fmt)
    assert load_scenario(one).to_reference_dict() == scs[2].to_reference_dict()


def test_bad_files_name_file_and_field(tmp_path):
    sc = load_scenarios("paper:obstacles")[0].to_reference_dict()
    bad = json.loads(json.dumps(sc))
    del bad["env"]["cores"]["Gamma"]
    p = tmp_path / "bad.json"
    p.write_text(json.dumps([sc, bad]))
    with pytest.raises(ScenarioError, match=r"bad\.json\[1\].*env\.cores\.Gamma"):
        load_scenarios(p)
    bad = json.loads(json.dumps(sc))
    bad["robots"]["init_speed"] = ["fast", 1, 2]
    p.write_text(json.dumps(bad))
    with pytest.raises(ScenarioError, match=r"robots\.init_speed"):
        load_scenarios(p)
    bad = json.loads(json.dumps(sc))
    bad["robots"]["goal"] = bad["robots"]["goal"][:2]
    p.write_text(json.dumps(bad))
    with pytest.raises(ScenarioError, match=r"robots\.goal"):
        load_scenarios(p)
    p.write_text("{not json")
    with pytest.raises(ScenarioError, match="not valid JSON"):
        load_scenarios(p)
    p.write_bytes(b"\x1f\x8bgarbage")
    with pytest.raises(ScenarioError, match="gzip"):
        load_scenarios(p)
    with pytest.raises(ScenarioError, match="no such file"):
        load_scenarios(tmp_path / "missing.json")
    with pytest.raises(ScenarioError, match="index 600 out of range"):
        load_scenario("paper:obstacles:600")
    p.write_text(json.dumps({"hello": 1}))
    with pytest.raises(ScenarioError, match="not a scenario"):
        load_scenarios(p)


def test_pettingzoo_parallel_api():
    from pettingzoo.test import parallel_api_test

    from asvnav.pettingzoo_env import MarineParallelEnv

    env = MarineParallelEnv(scenario=load_scenario("paper:obstacles:450"), max_cycles=60)
    parallel_api_test(env, num_cycles=200)
    env = MarineParallelEnv(max_cycles=30)
    obs, _ = env.reset(seed=3)
    assert set(obs) == {"vessel_0", "vessel_1", "vessel_2"}
    steps = 0
    ended = set()
    while env.agents:
        _, _, term, trunc, _ = env.step({a: 4 for a in env.agents})
        steps += 1
        ended |= {a for a in term if term[a] or trunc[a]}
        assert all(not trunc[a] for a in trunc) or steps == 30  # truncation only at the limit
    assert steps <= 30 and ended == {"vessel_0", "vessel_1", "vessel_2"}


def test_imports_stay_light():
    code = ("import sys, asvnav, asvnav.sim, asvnav.runtime, asvnav.policies.base, "
            "asvnav.sim.files, asvnav.cli\n"
            "bad = [m for m in ('torch', 'matplotlib') if m in sys.modules]\n"
            "print(','.join(bad))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == ""


def _walk(parser, prefix=()):
    import argparse

    yield prefix
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _walk(sub, (*prefix, name))


def test_every_command_has_help(capsys):
    commands = list(_walk(build_parser()))
    assert ("sim", "verify-trace") in commands and ("evaluate",) in commands
    for cmd in commands:
        with pytest.raises(SystemExit) as exc:
            main([*cmd, "--help"])
        assert exc.value.code == 0
        assert "usage:" in capsys.readouterr().out


def test_verify_trace_cli(tmp_path, capsys):
    assert main(["sim", "verify-trace", str(DATA / "traces_seed101.json.gz")]) == 0
    assert "all traces within tolerance" in capsys.readouterr().out
    traces = json.loads(gzip.decompress((DATA / "traces_seed101.json.gz").read_bytes()))
    tr = traces[3]
    tr["steps"][10]["states"][1][0] += 1e-6
    p = tmp_path / "t.json"
    p.write_text(json.dumps(tr))
    assert main(["sim", "verify-trace", str(p)]) == 1
    out = capsys.readouterr().out
    assert "FAIL" in out and "step 11, vessel 1" in out
    assert main(["sim", "verify-trace", str(tmp_path / "nope.json")]) == 2


def test_render_and_generate_cli(tmp_path):
    import matplotlib  # noqa: F401  (the viz extra: a broken install fails here)

    out = tmp_path / "f.png"
    assert main(["sim", "render", "paper:obstacles", "--index", "450", "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 20_000
    gen = tmp_path / "g.json.gz"
    assert main(["sim", "generate", "--level", "2", "--obstacles", "--count", "3",
                 "--seed", "9", "--out", str(gen)]) == 0
    scs = load_scenarios(gen)
    assert [(s.n_vessels, s.n_cores, s.n_obstacles) for s in scs] == [(5, 6, 6)] * 3
    conv = tmp_path / "c.json"
    assert main(["sim", "convert", str(gen), "--format", "reference", "--out", str(conv)]) == 0
    assert np.allclose(load_scenarios(conv)[1].start, scs[1].start)
    # explicit counts instead of a level, in the reference's format, reproducible by seed
    own = [tmp_path / "own1.json", tmp_path / "own2.json"]
    for f in own:
        assert main(["sim", "generate", "--vessels", "5", "--vortices", "2", "--n-obstacles",
                     "3", "--min-start-goal", "45", "--count", "3", "--seed", "4",
                     "--format", "reference", "--no-progress", "--out", str(f)]) == 0
    assert own[0].read_bytes() == own[1].read_bytes()
    assert {"env", "robots"} <= set(json.loads(own[0].read_text())[0])  # the reference's
    scs = load_scenarios(own[0])
    assert [(s.n_vessels, s.n_cores, s.n_obstacles) for s in scs] == [(5, 2, 3)] * 3
    gaps = [np.linalg.norm(np.asarray(s.goal) - np.asarray(s.start), axis=1) for s in scs]
    assert min(g.min() for g in gaps) >= 45


#: Values a damaged or forged trace file may hold anywhere.
_HOSTILE = [None, "x", "\x1b[2J", 2**70, -2**70, 1e308 * 10, float("nan"), -1, 99, [], {},
            [[1, 2]], True, 10**400]


@functools.cache
def _short_trace_json() -> str:
    tr = json.loads(gzip.decompress((DATA / "traces_seed101.json.gz").read_bytes()))[0]
    tr["steps"] = tr["steps"][:3]
    return json.dumps(tr)


def _short_trace() -> dict:
    """The first reference trace, cut to 3 steps (a fresh copy)."""
    return json.loads(_short_trace_json())


@settings(max_examples=150, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_fuzz_verify_trace_gives_a_verdict_or_a_one_line_error(tmp_path, capsys, data):
    """A trace with any one value replaced (a step's action, state, flag, the scenario's
    numbers, whole sections): `sim verify-trace` says ok/FAIL or gives a one-line error
    (exit 0, 1 or 2); no other exception."""
    tr = _short_trace()
    node: Any = tr
    while isinstance(node, dict | list) and node and data.draw(st.booleans()):
        keys = list(node) if isinstance(node, dict) else list(range(len(node)))
        key = data.draw(st.sampled_from(keys))
        if not isinstance(node[key], dict | list) or not node[key]:
            break
        node = node[key]
    if isinstance(node, dict | list) and node:
        keys = list(node) if isinstance(node, dict) else list(range(len(node)))
        node[data.draw(st.sampled_from(keys))] = data.draw(st.sampled_from(_HOSTILE))
    path = tmp_path / "t.json"
    path.write_text(json.dumps(tr))  # NaN and 1e309 as the JSON extensions Python reads
    rc = main(["sim", "verify-trace", str(path)])
    out, err = capsys.readouterr()
    assert rc in (0, 1, 2)
    assert "Traceback" not in err and len(err.strip().splitlines()) <= 1, err


def test_file_index_selects_one_scenario_wherever_a_file_is_expected(tmp_path, capsys):
    """README: wherever a scenario file is expected, FILE:INDEX selects one scenario; a
    file that is a set gives that one scenario, and `evaluate` runs it alone."""
    whole = load_scenarios("paper:obstacles")
    (one,) = load_scenarios("paper:obstacles:450")
    assert one.name == whole[450].name and np.array_equal(one.start, whole[450].start)
    gen = tmp_path / "g.json"
    assert main(["sim", "generate", "--level", "0", "--count", "3", "--seed", "2",
                 "--no-progress", "--out", str(gen)]) == 0
    assert [s.name for s in load_scenarios(f"{gen}:2")] == ["g.json:2"]
    out = tmp_path / "r.json"
    assert main(["evaluate", "--scenarios", f"{gen}:2", "--policy", "apf", "--workers", "1",
                 "--no-progress", "--no-trajectories", "--out", str(out)]) == 0
    episodes = json.loads(out.read_text())["episodes"]
    assert [e["scenario"] for e in episodes] == ["g.json:2"]
    capsys.readouterr()
    assert main(["evaluate", "--scenarios", f"{gen}:3", "--policy", "apf",
                 "--no-progress", "--out", str(out)]) == 2
    assert "index 3 out of range (the file has 3 scenarios)" in capsys.readouterr().err


def test_file_index_keys_a_named_scenario_by_its_index(tmp_path):
    """A scenario picked with FILE:INDEX is episode INDEX, as `sim run --scenario
    FILE:INDEX` keys it, also when its own name carries no ":N": its decisions (random
    quantile draws, keyed by the episode) and its record are those of that scenario in a
    run of the whole file."""
    from asvnav.policies.evaluate import PolicySpec, evaluate
    from asvnav.sim.files import save_scenarios

    scs = load_scenarios("paper:obstacles")[440:443]
    for k, sc in enumerate(scs):
        sc.name = f"harbor-{'abc'[k]}"
    save_scenarios(tmp_path / "h.json", scs)
    spec = PolicySpec("adaptive-iqn", {"taus": "random"})
    whole = evaluate(load_scenarios(tmp_path / "h.json"), spec, seed=3, time_limit=80,
                     workers=1)
    (one,) = evaluate(load_scenarios(f"{tmp_path / 'h.json'}:2"), spec, seed=3,
                      time_limit=80, workers=1)
    assert one["scenario"] == "harbor-c" and one["index"] == 2 == whole[2]["index"]
    assert one["vessels"] == whole[2]["vessels"]

