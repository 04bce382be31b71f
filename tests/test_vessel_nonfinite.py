"""The vessel runtime over real zenoh (loopback): an observation beyond float32 range is held
and flagged like a non-finite one, and a model that gives non-finite Q-values at a decision
gives HOLD with the policy-error flag and a counted event."""

from __future__ import annotations

import pytest
from test_model_files import tiny_model
from test_vessel_runtime import make_observations, new_run, sim, vessels  # noqa: F401

from asvnav import protocol as P
from asvnav.sim.layout import HOLD_ACTION


@pytest.mark.parametrize("policy", ["dqn", "dqn+shield"])
def test_vessel_holds_on_out_of_range_obs_and_non_finite_q(sim, vessels, tmp_path,  # noqa: F811
                                                           policy):
    run = new_run()
    path = tmp_path / "trigger.onnx"
    path.write_bytes(tiny_model("dqn", "trigger"))
    vessels(run, 0, policy, "--model", str(path)).wait_ready()
    good = make_observations(1, 3)[0]
    good[0] = 20.0
    first = sim.request(run, 0, 0, 1, good)
    assert first.flags & (P.ACTION_FLAG_NONFINITE_OBS | P.ACTION_FLAG_POLICY_ERROR) == 0
    huge = good.copy()
    huge[12] = 1e300  # finite, but infinite once cast to the model's float32
    held = sim.request(run, 0, 0, 2, huge)
    assert held.action == HOLD_ACTION and held.flags == P.ACTION_FLAG_NONFINITE_OBS
    trig = good.copy()
    trig[0] = 5000.0  # this model's Q-values are NaN for goal_x > 1000
    nan_q = sim.request(run, 0, 0, 3, trig)
    assert nan_q.action == HOLD_ACTION and nan_q.flags == P.ACTION_FLAG_POLICY_ERROR
    last = sim.request(run, 0, 0, 4, good)
    assert last.flags & (P.ACTION_FLAG_NONFINITE_OBS | P.ACTION_FLAG_POLICY_ERROR) == 0
    status = sim.wait_status(run, 0, lambda s: s["decisions"] >= 4)
    assert status["nonfinite_obs"] == 1 and status["nonfinite_q"] == 1
    assert status["policy_errors"] == 1 and status["decisions"] == 4
    assert any("step 2" in w and "[12]" in w for w in status["warnings"])
    assert any("non-finite Q-values" in w for w in status["warnings"])
