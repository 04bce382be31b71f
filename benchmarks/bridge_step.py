"""Bridge step time in lockstep with 7 vessel processes on loopback Zenoh, with and without MCAP.

For each policy (APF, and IQN if a model is available: --iqn-model, default models/iqn.onnx)
7 `asvnav vessel` processes are started once; the bridge (this process) then runs
`--episodes` episodes of paper:obstacles:478 (7 vessels, 8 vortices, 8 obstacles; with APF all
7 stay under way for 125 steps), alternating MCAP logging on and off. The step time is the
bridge's wall time per step: publish the observations, wait for every action, simulate,
record. Only steps with all 7 vessels active
count. Targets: p50 <= 3 ms, p99 <= 15 ms; logging must add at most 10 % to the step time.

"mcap_overhead" compares the median step time of each logged episode with that of the
unlogged episode just before it (median over those pairs of the ratio, minus 1): pairs close
in time see the same load on a shared machine. The recorder works while the vessels think,
so little of its own time shows. The ratio of the means is printed too (it follows the p99
spikes). "mcap_write_fraction" is the
recorder's own time per step over the median step time without logging (what logging would
cost if it could not overlap).

Ends with one JSON line of the figures.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def run_policy(policy: str, model: str | None, episodes: int, extra: tuple[str, ...],
               workdir: Path, scenario: str) -> dict[str, float]:
    """Figures for one vessel policy: step p50/p99 (ms) with and without logging."""
    import zenoh

    from asvnav.runtime.zenoh_config import build_config
    from asvnav.sim.files import load_scenario
    from asvnav.sim_bridge.engine import run_episode
    from asvnav.sim_bridge.processes import VesselFleet, free_tcp_port, vessel_command
    from asvnav.sim_bridge.recorder import RunRecorder
    from asvnav.sim_bridge.zenoh_vessels import ZenohVessels

    sc = load_scenario(scenario)
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    run = f"bench-{policy}"
    times: dict[bool, list[float]] = {True: [], False: []}
    ratios: list[float] = []
    last_off: float | None = None
    write_s: list[float] = []
    write_cpu: list[float] = []
    n_steps_logged = 0
    session = zenoh.open(build_config(mode="peer", listen=[ep], multicast_scouting=False))
    try:
        with VesselFleet(workdir / f"logs-{policy}") as fleet:
            for i in range(sc.n_vessels):
                fleet.start(f"vessel{i}", vessel_command(i, run, policy, [ep], model, extra))
            for k in range(episodes + 1):  # episode 0 warms up
                log_it = k % 2 == 0
                vessels = ZenohVessels(session, run, sc.n_vessels, episode=k)
                vessels.wait_ready(60.0)
                rec = None
                if log_it:
                    rec = RunRecorder(workdir / f"{policy}-{k}.mcap", sc, {"bench": True})
                    rec.start({})
                res = run_episode(sc, vessels, rec, action_timeout=5.0)
                vessels.close()
                if res.fallbacks:
                    print(f"  warning: {res.fallbacks} fallback actions in episode {k}",
                          file=sys.stderr)
                if k == 0:
                    continue
                full = [t for t, n in zip(res.step_times, res.step_vessels, strict=True)
                        if n == sc.n_vessels]
                times[log_it] += full
                if not log_it:
                    last_off = float(np.median(full))
                elif last_off is not None:
                    ratios.append(float(np.median(full)) / last_off)
                if rec is not None:
                    write_s.append(rec.write_seconds)
                    write_cpu.append(rec.write_cpu_seconds)
                    n_steps_logged += res.steps
    finally:
        session.close()
    out = {}
    for log_it in (False, True):
        a = np.asarray(times[log_it]) * 1e3
        tag = "mcap" if log_it else "nolog"
        out[f"{tag}_p50_ms"] = float(np.percentile(a, 50))
        out[f"{tag}_p99_ms"] = float(np.percentile(a, 99))
        out[f"{tag}_mean_ms"] = float(a.mean())
        out[f"{tag}_steps"] = int(a.size)
    out["mcap_overhead"] = float(np.median(ratios)) - 1.0
    out["mcap_overhead_pooled_p50"] = out["mcap_p50_ms"] / out["nolog_p50_ms"] - 1.0
    out["mcap_overhead_mean"] = out["mcap_mean_ms"] / out["nolog_mean_ms"] - 1.0
    out["mcap_write_ms_per_step"] = 1e3 * sum(write_s) / max(1, n_steps_logged)
    out["mcap_write_fraction"] = out["mcap_write_ms_per_step"] / out["nolog_p50_ms"]
    out["mcap_write_cpu_ms_per_step"] = 1e3 * sum(write_cpu) / max(1, n_steps_logged)
    return out


def main() -> None:
    """Run the benchmark and print the figures, then one JSON line."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=16,
                    help="measured episodes per policy, half of them logged (default 16)")
    ap.add_argument("--scenario", default="paper:obstacles:478",
                    help="a 7-vessel scenario (default paper:obstacles:478)")
    ap.add_argument("--iqn-model", default=None,
                    help="IQN ONNX model (default models/iqn.onnx; skipped if missing)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    from asvnav.policies.learned import DEFAULT_MODELS

    figures: dict[str, float | None] = {}
    model = Path(args.iqn_model) if args.iqn_model else DEFAULT_MODELS["iqn"]
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        plan = [("apf", None, ())]
        if model.is_file():
            plan.insert(0, ("iqn", str(model), ("--risk", "adaptive")))
        else:
            print(f"IQN skipped: no model at {model} (pass --iqn-model, or create it with "
                  "`asvnav import-reference <reference>/pretrained/IQN --out models/iqn.onnx`)")
            figures["iqn_step_p50_ms"] = figures["iqn_step_p99_ms"] = None
        for name, mdl, extra in plan:
            t0 = time.perf_counter()
            r = run_policy(name, mdl, args.episodes, extra, work, args.scenario)
            print(f"{name}: step p50 {r['nolog_p50_ms']:.2f} ms, p99 {r['nolog_p99_ms']:.2f} ms "
                  f"without logging ({r['nolog_steps']} steps); with MCAP p50 "
                  f"{r['mcap_p50_ms']:.2f} ms, p99 {r['mcap_p99_ms']:.2f} ms; overhead "
                  f"{r['mcap_overhead'] * 100:+.1f} % of the median step time "
                  f"({r['mcap_overhead_mean'] * 100:+.1f} % of the mean); recorder "
                  f"{r['mcap_write_ms_per_step']:.3f} ms/step, "
                  f"{r['mcap_write_cpu_ms_per_step']:.3f} ms CPU "
                  f"({r['mcap_write_fraction'] * 100:.1f} % of a step) "
                  f"[{time.perf_counter() - t0:.0f} s]")
            figures[f"{name}_step_p50_ms"] = r["nolog_p50_ms"]
            figures[f"{name}_step_p99_ms"] = r["nolog_p99_ms"]
            figures[f"{name}_mcap_step_p50_ms"] = r["mcap_p50_ms"]
            figures[f"{name}_mcap_step_p99_ms"] = r["mcap_p99_ms"]
            figures[f"{name}_mcap_overhead"] = r["mcap_overhead"]
            figures[f"{name}_mcap_write_fraction"] = r["mcap_write_fraction"]
    key = "iqn" if figures.get("iqn_mcap_overhead") is not None else "apf"
    figures["mcap_overhead"] = figures[f"{key}_mcap_overhead"]
    print("targets: p50 <= 3 ms, p99 <= 15 ms, MCAP overhead <= 10 %")
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
