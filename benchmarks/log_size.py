"""MCAP log size against episode length: the trails must keep the log linear in the steps.

Runs the 7-vessel scenario paper:obstacles:450 in process with a policy that keeps every
vessel turning in circles (action 5: keep speed, turn left), so that vessels stay under way
for the whole episode and their trails grow every step, for 400 and 6000 steps. Each
length is logged twice in the same run: with the recorder's bounded trail messages (at most
TRAIL_MAX_POINTS points per vessel, the default) and with whole tracks in every trail
message (the old behaviour: the baseline). Target: the 6000-step log at most 16 times the
400-step one (15 times the steps). Ends with one JSON line of the figures.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np


class CirclePolicy:
    """Every vessel keeps its speed and turns left: under way for as long as it lasts."""

    name = "circle"

    def act(self, obs: np.ndarray) -> np.ndarray:
        """obs [B, 39] -> int64 [B] (all 5)."""
        return np.full(obs.shape[0], 5, dtype=np.int64)


def one_log(steps: int, trail_max_points: int | None, workdir: Path) -> dict[str, float]:
    from asvnav.sim.files import load_scenario
    from asvnav.sim_bridge.engine import PolicySource, run_episode
    from asvnav.sim_bridge.recorder import RunRecorder
    from asvnav.sim_bridge.replay import read_run

    sc = load_scenario("paper:obstacles:450")
    path = workdir / f"log-{steps}-{trail_max_points}.mcap"
    rec = RunRecorder(path, sc, {}, trail_max_points=trail_max_points)
    rec.start({})
    t0 = time.perf_counter()
    res = run_episode(sc, PolicySource(CirclePolicy()), rec, time_limit=steps)
    wall = time.perf_counter() - t0
    log = read_run(path)
    vessel_steps = sum(len(a["ids"]) for a in log.actions.values())
    trails = log.topics.get("/scene/trails", 0)
    return {"steps": res.steps, "bytes": path.stat().st_size, "vessel_steps": vessel_steps,
            "trail_messages": trails, "wall_s": round(wall, 2),
            "write_ms_per_step": round(1e3 * rec.write_seconds / max(1, res.steps), 3)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--short", type=int, default=400, help="steps of the short log")
    ap.add_argument("--long", type=int, default=6000, help="steps of the long log")
    args = ap.parse_args()
    from asvnav.sim_bridge.recorder import TRAIL_MAX_POINTS

    out: dict[str, dict[str, float]] = {}
    with tempfile.TemporaryDirectory() as d:
        for name, cap in (("bounded", TRAIL_MAX_POINTS), ("baseline", None)):
            for steps in (args.short, args.long):
                r = one_log(steps, cap, Path(d))
                out[f"{name}_{steps}"] = r
                print(f"{name:8s} {r['steps']:5d} steps ({r['vessel_steps']} vessel-steps): "
                      f"{r['bytes'] / 1e6:8.2f} MB, {r['trail_messages']} trail messages, "
                      f"recorder {r['write_ms_per_step']} ms/step", flush=True)
    figures = {}
    for name in ("bounded", "baseline"):
        s, lg = out[f"{name}_{args.short}"], out[f"{name}_{args.long}"]
        figures[f"{name}_ratio"] = round(lg["bytes"] / s["bytes"], 2)
        figures[f"{name}_long_mb"] = round(lg["bytes"] / 1e6, 2)
        figures[f"{name}_short_mb"] = round(s["bytes"] / 1e6, 3)
    figures["steps_ratio"] = round(out[f"bounded_{args.long}"]["steps"]
                                   / out[f"bounded_{args.short}"]["steps"], 2)
    figures["long_vs_baseline"] = round(out[f"bounded_{args.long}"]["bytes"]
                                        / out[f"baseline_{args.long}"]["bytes"], 3)
    figures["target_ratio"] = 16
    figures["target_met"] = figures["bounded_ratio"] <= 16
    print(f"{args.long}/{args.short} steps: log {figures['bounded_ratio']}x (baseline, whole "
          f"tracks: {figures['baseline_ratio']}x; steps {figures['steps_ratio']}x; target "
          f"<= 16x)")
    print(json.dumps(figures))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
