"""The evaluation harness: hand-checked metrics, summaries, reproducibility, the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from asvnav.cli import main
from asvnav.policies.base import register_policy
from asvnav.policies.evaluate import PolicySpec, evaluate, rollout, summarize
from asvnav.sim import Scenario
from asvnav.sim.files import load_scenarios, save_scenarios


class ConstantPolicy:
    """Always the same action."""

    name = "constant"

    def __init__(self, action: int = 7) -> None:
        self.action = action

    def act(self, obs):
        return np.full(len(obs), self.action, dtype=np.int64)

    def act_with_info(self, obs):
        return self.act(obs), {}


register_policy("constant", ConstantPolicy)


def straight_line(goal_x: float = 40.5) -> Scenario:
    """One vessel at full speed (2 m/s), heading +x, no current, no obstacles."""
    return Scenario(core_pos=np.zeros((0, 2)), core_clockwise=[], core_gamma=[],
                    obstacle_pos=np.zeros((0, 2)), obstacle_r=[], start=[[10.0, 25.0]],
                    goal=[[goal_x, 25.0]], init_theta=[0.0], init_speed=[2.0], level=0)


def test_hand_checked_straight_run():
    # a = +0.4 at v = v_max: dv = (0.4 - 0.2 * 2) dt = 0, so the vessel makes exactly 1 m per
    # 0.5 s action. The goal (2 m tolerance) at x = 40.5 is reached after 29 actions, at x = 39.
    rec = rollout([straight_line()], ConstantPolicy(7))[0]
    v = rec["vessels"][0]
    assert v["outcome"] == "goal" and rec["success"]
    assert v["steps"] == 29
    assert v["time"] == pytest.approx(14.5)
    assert v["energy"] == pytest.approx(29.0)  # |a|/0.4 + |w|/(pi/6) = 1 per action
    assert v["trajectory"][0] == [10.0, 25.0] and v["trajectory"][-1][0] == pytest.approx(39.0)
    # turning at full speed: action 8 costs 2 per action
    rec = rollout([straight_line()], ConstantPolicy(8), time_limit=10)[0]
    assert rec["vessels"][0]["outcome"] == "timeout"
    assert rec["vessels"][0]["energy"] == pytest.approx(20.0)
    assert not rec["success"] and rec["timeouts"] == 1


def test_summary_counts_only_successful_vessels():
    recs = rollout([straight_line(), straight_line(45.5)], ConstantPolicy(7))
    recs += rollout([straight_line()], ConstantPolicy(8), time_limit=5)
    s = summarize(recs)
    assert s["all"]["episodes"] == 3 and s["all"]["success_rate"] == pytest.approx(2 / 3)
    assert s["all"]["time"]["n"] == 2
    assert s["all"]["time"]["median"] == pytest.approx((14.5 + 17.0) / 2)
    assert s["0"]["timeouts"] == 1


def test_results_do_not_depend_on_worker_count():
    scs = load_scenarios("paper:obstacles")[::25][:20] + load_scenarios("paper:obstacles")[1:25]
    a = evaluate(scs, PolicySpec("steer"), workers=1)
    b = evaluate(scs, PolicySpec("steer"), workers=2)
    assert json.dumps(a) == json.dumps(b)


def test_evaluate_cli(tmp_path, capsys):
    scs = load_scenarios("paper:obstacles")
    path = tmp_path / "few.json"
    save_scenarios(path, scs[95:105])
    out = tmp_path / "r.json"
    assert main(["evaluate", "--scenarios", str(path), "--policy", "steer", "--workers", "1",
                 "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert set(res["summary"]) == {"0", "1", "all"}
    assert res["summary"]["all"]["episodes"] == 10
    for key in ("success_rate", "collisions", "timeouts", "time", "energy"):
        assert key in res["summary"]["0"]
    ep = res["episodes"][0]
    assert {"scenario", "level", "vessels", "success"} <= set(ep)
    assert {"outcome", "time", "energy", "trajectory"} <= set(ep["vessels"][0])
    assert "level" in capsys.readouterr().out
    assert main(["evaluate", "--scenarios", str(path), "--policy", "nope", "--out",
                 str(out)]) == 2
    assert main(["evaluate", "--scenarios", str(tmp_path / "missing.json"), "--policy",
                 "steer", "--out", str(out)]) == 2
    assert main(["evaluate", "--scenarios", str(path), "--policy", "steer", "--levels", "4",
                 "--out", str(out)]) == 2
    # an existing --out is kept (refused before anything runs) unless --overwrite
    before = out.read_bytes()
    capsys.readouterr()
    again = ["evaluate", "--scenarios", str(path), "--policy", "steer", "--workers", "1",
             "--limit", "2", "--no-progress", "--out", str(out)]
    assert main(again) == 2
    err = capsys.readouterr().err
    assert err == (f"asvnav: error: {out} exists: refusing to replace results (use "
                   "--overwrite, or another --out)\n"), err
    assert out.read_bytes() == before
    assert main([*again, "--overwrite"]) == 0
    assert json.loads(out.read_text())["summary"]["all"]["episodes"] == 2


def test_cli_risk_and_taus_reach_the_learned_policy(tmp_path):
    """`evaluate --policy iqn --risk PHI --taus grid` records the settings and runs the
    policy with them: its episodes are those of the in-process harness with that spec, and
    the risk level changes decisions (CVaR 0.25 against greedy, grid fractions)."""
    scs = load_scenarios("paper:obstacles")[440:443]
    save_scenarios(tmp_path / "s.json", scs)
    runs = {}
    for risk in ("0.25", "greedy"):
        out = tmp_path / f"{risk}.json"
        assert main(["evaluate", "--scenarios", str(tmp_path / "s.json"), "--policy", "iqn",
                     "--risk", risk, "--taus", "grid", "--workers", "1", "--time-limit",
                     "60", "--no-progress", "--out", str(out)]) == 0
        runs[risk] = json.loads(out.read_text())
    assert runs["0.25"]["policy_params"] == {"risk": 0.25, "taus": "grid"}
    assert runs["greedy"]["policy_params"] == {"risk": "greedy", "taus": "grid"}
    want = evaluate(scs, PolicySpec("iqn", {"risk": 0.25, "taus": "grid"}), seed=0,
                    time_limit=60, workers=1)
    assert [e["vessels"] for e in runs["0.25"]["episodes"]] == json.loads(json.dumps(
        [e["vessels"] for e in want]))
    traj = [[v["trajectory"] for v in e["vessels"]] for r in runs.values()
            for e in r["episodes"]]
    assert traj[:3] != traj[3:]  # the risk level is not ignored
