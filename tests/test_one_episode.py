"""One episode everywhere: `asvnav evaluate`, the bridge's in-process policy (`sim run
--policy`) and external vessel processes over Zenoh give bit-identical episodes for the
default policy with its default settings (adaptive IQN, random quantile samples), and for
its shielded version, whose per-vessel memory lives in each path's own policy objects."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from asvnav.policies.evaluate import PolicySpec, evaluate
from asvnav.sim.files import load_scenario
from asvnav.sim_bridge.processes import VesselFleet, free_tcp_port, vessel_command

PY = sys.executable
SPECS = ("paper:obstacles:450", "paper:no-obstacles:333")


def normalized(rec: dict) -> dict:
    """The episode record without its position field (evaluate: place in the batch; the
    bridge: the scenario index)."""
    rec = dict(rec)
    rec.pop("index", None)
    return rec


def evaluated(spec: str, policy: str, seed: int = 0) -> dict:
    return evaluate([load_scenario(spec)], PolicySpec(policy, {}), seed=seed, workers=1)[0]


def in_process(spec: str, policy: str, tmp: Path) -> dict:
    out = subprocess.run(
        [PY, "-m", "asvnav", "sim", "run", "--scenario", spec, "--policy", policy,
         "--run", "inproc", "--out", str(tmp / "inproc.mcap"), "--json"],
        capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    line = [ln for ln in out.stdout.splitlines() if ln.startswith("{")][-1]
    return json.loads(line)


@pytest.mark.parametrize("policy", ["adaptive-iqn", "adaptive-iqn+shield"])
@pytest.mark.parametrize("spec", SPECS)
def test_evaluate_equals_the_bridge_in_process(spec, policy, tmp_path):
    assert normalized(in_process(spec, policy, tmp_path)) == normalized(
        evaluated(spec, policy))


def test_the_draws_matter():
    """Another seed changes the episode, so the equalities above check the keying."""
    a = evaluated(SPECS[0], "adaptive-iqn", seed=0)
    b = evaluated(SPECS[0], "adaptive-iqn", seed=1)
    assert a["vessels"] != b["vessels"]


# The shielded run over Zenoh is slow only (-m slow): its parts run by default, the same
# external run unshielded (above: adaptive-iqn), the shielded in-process bridge equal to
# evaluate (test_evaluate_equals_the_bridge_in_process[paper:obstacles:450-adaptive-iqn+
# shield]) and a shielded vessel process deciding exactly as the in-process shielded
# policy, interventions included (test_vessel_runtime.py::
# test_a_shielded_vessel_decides_like_the_in_process_policy).
@pytest.mark.parametrize("policy", [
    "adaptive-iqn", pytest.param("adaptive-iqn+shield", marks=pytest.mark.slow)])
def test_external_vessels_equal_evaluate(policy, tmp_path):
    spec = SPECS[0]
    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    run = f"one-{policy.replace('+', '-')}"
    with VesselFleet(tmp_path / "logs") as fleet:
        fleet.start("bridge", [PY, "-m", "asvnav", "sim", "run", "--scenario", spec,
                               "--run", run, "--out", str(tmp_path / "ext.mcap"),
                               "--no-multicast-scouting", "--json", "--listen", endpoint,
                               "--start-timeout", "120"])
        for i in range(load_scenario(spec).n_vessels):
            fleet.start(f"vessel{i}", vessel_command(i, run, policy, [endpoint]))
        rc = fleet.procs["bridge"].wait(300)
        assert rc == 0, fleet.log_tail("bridge", 30)
        text = (fleet.log_dir / "bridge.log").read_text()
    got = json.loads([ln for ln in text.splitlines() if ln.startswith("{")][-1])
    assert normalized(got) == normalized(evaluated(spec, policy))
