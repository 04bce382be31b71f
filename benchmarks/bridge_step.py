"""Bridge step time in lockstep with 7 vessel processes on loopback Zenoh, with and without MCAP.

For each policy (APF, and IQN if a model is available: --iqn-model, default models/iqn.onnx)
7 `asvnav vessel` processes are started once; the bridge (this process) then runs
`--episodes` episodes of paper:obstacles:478 (7 vessels, 8 vortices, 8 obstacles; with APF all
7 stay under way for 125 steps), alternating MCAP logging on and off. The step time is the
bridge's wall time per step: publish the observations, wait for every action, simulate,
record. Only steps with all 7 vessels active
count. Targets: p50 <= 3 ms, p99 <= 15 ms; logging must add at most 10 % to the step time.

"mcap_overhead" is measured in episodes where only every other step is recorded: the median
time of the steps that carry a recording over that of their neighbours that do not, minus 1
(neighbouring steps see the same load, which matters on a shared machine); the ratio of the
means is printed too. The recorder works while the vessels think, so only part of its own
time shows. "mcap_write_fraction" is the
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
    """Figures for one vessel policy: step p50/p99 (ms) with and without logging, overhead.

    Episodes cycle through three kinds: no logging, full MCAP logging, and logging of every
    other step only. The overhead comes from the third kind: within one episode, steps that
    carry a recording are compared with their neighbours that do not, so both see the same
    load (the machine may be shared).
    """
    import zenoh

    from asvnav.sim.files import load_scenario
    from asvnav.sim_bridge.engine import run_episode
    from asvnav.sim_bridge.processes import VesselFleet, free_tcp_port, vessel_command
    from asvnav.sim_bridge.recorder import RunRecorder
    from asvnav.sim_bridge.zenoh_vessels import ZenohVessels
    from asvnav.zenoh_session import build_config

    class EveryOtherStep(RunRecorder):
        """Records the even decision steps only (the overhead measurement)."""

        def record_step(self, step: int, *args: object, **kw: object) -> None:
            if step % 2 == 0:
                super().record_step(step, *args, **kw)  # type: ignore[arg-type]

    sc = load_scenario(scenario)
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    run = f"bench-{policy}"
    times: dict[str, list[float]] = {"off": [], "on": [], "with": [], "without": []}
    write_s: list[float] = []
    write_cpu: list[float] = []
    n_steps_logged = 0
    session = zenoh.open(build_config(mode="peer", listen=[ep], multicast_scouting=False))
    try:
        with VesselFleet(workdir / f"logs-{policy}") as fleet:
            for i in range(sc.n_vessels):
                fleet.start(f"vessel{i}", vessel_command(i, run, policy, [ep], model, extra))
            for k in range(episodes + 1):  # episode 0 warms up
                kind = ("off", "on", "alternate")[k % 3]
                vessels = ZenohVessels(session, run, sc.n_vessels, episode=k)
                vessels.wait_ready(60.0)
                rec = None
                if kind != "off":
                    cls = RunRecorder if kind == "on" else EveryOtherStep
                    rec = cls(workdir / f"{policy}-{k}.mcap", sc, {"bench": True})
                    rec.start({})
                res = run_episode(sc, vessels, rec, action_timeout=5.0)
                vessels.close()
                if res.fallbacks:
                    print(f"  warning: {res.fallbacks} fallback actions in episode {k}",
                          file=sys.stderr)
                if k == 0:
                    continue
                full = [(s, t) for s, (t, n) in enumerate(zip(res.step_times, res.step_vessels,
                                                               strict=True))
                        if n == sc.n_vessels and s > 0]
                if kind == "alternate":
                    # step s's time includes the recording of step s - 1 (see run_episode)
                    times["with"] += [t for s, t in full if (s - 1) % 2 == 0]
                    times["without"] += [t for s, t in full if (s - 1) % 2 == 1]
                else:
                    times[kind] += [t for _, t in full]
                if kind == "on" and rec is not None:
                    write_s.append(rec.write_seconds)
                    write_cpu.append(rec.write_cpu_seconds)
                    n_steps_logged += res.steps
    finally:
        session.close()
    out: dict[str, float] = {}
    for kind, tag in (("off", "nolog"), ("on", "mcap")):
        a = np.asarray(times[kind]) * 1e3
        out[f"{tag}_p50_ms"] = float(np.percentile(a, 50))
        out[f"{tag}_p99_ms"] = float(np.percentile(a, 99))
        out[f"{tag}_mean_ms"] = float(a.mean())
        out[f"{tag}_steps"] = int(a.size)
    w, wo = np.asarray(times["with"]), np.asarray(times["without"])
    out["mcap_overhead"] = float(np.median(w) / np.median(wo)) - 1.0
    out["mcap_overhead_mean"] = float(w.mean() / wo.mean()) - 1.0
    out["mcap_overhead_steps"] = int(w.size + wo.size)
    out["mcap_write_ms_per_step"] = 1e3 * sum(write_s) / max(1, n_steps_logged)
    out["mcap_write_fraction"] = out["mcap_write_ms_per_step"] / out["nolog_p50_ms"]
    out["mcap_write_cpu_ms_per_step"] = 1e3 * sum(write_cpu) / max(1, n_steps_logged)
    return out


def main() -> None:
    """Run the benchmark and print the figures, then one JSON line."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=18,
                    help="measured episodes per policy: a third without logging, a third "
                    "logged, a third with every other step logged (default 18)")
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
                  f"({r['mcap_overhead_mean'] * 100:+.1f} % of the mean, "
                  f"{r['mcap_overhead_steps']} steps); recorder "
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
