"""Status and reload queries during a realtime run (issue 15's 19.6 s stall): every query
is answered, and the reloads show as swaps in the actions of the vessels under way: in
all, at least one per vessel and at most one per vessel and reload (which reloads land in
a vessel's actions depends on when it leaves the world; this test checks the total). The
timing figures (step overrun, query latencies) come from
`python benchmarks/fleet_stress.py`."""

from __future__ import annotations

import importlib.util
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "fleet_stress.py"


def test_queries_during_a_realtime_run_are_all_answered(tmp_path):
    spec = importlib.util.spec_from_file_location("fleet_stress", BENCH)
    assert spec is not None and spec.loader is not None
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    f = bench.run_stress("paper:obstacles:2", period=0.1, steps=60, status_every=0.1,
                         reload_every=0.5, workdir=tmp_path)
    assert f["steps"] > 20
    assert f["status_rounds"] > 5 and f["status_rounds_all_answered"] == f["status_rounds"]
    assert f["reloads"] >= 2 and f["reload_errors"] == []
    assert f["reload_answers_ok"] == f["reload_answers_expected"] == 3 * f["reloads"]
    # each reload alternates fp32/int8, so every vessel still under way shows swaps in its
    # actions (a vessel that has left the world sends no more actions)
    assert 3 <= f["swaps_in_actions"] <= 3 * f["reloads"]
