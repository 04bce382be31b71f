"""Bridge step time in lockstep with 7 vessel processes on loopback Zenoh, with and without MCAP.

For each policy (APF, and IQN if a model is available: --iqn-model, default models/iqn.onnx)
7 `asvnav vessel` processes are started once; the bridge (this process) then runs
`--episodes` episodes of paper:obstacles:478 (7 vessels, 8 vortices, 8 obstacles; with APF all
7 stay under way for 125 steps), logging to MCAP in every other episode. The step time is the
bridge's wall time per step: publish the observations, wait for every action, simulate,
record (a step's time includes the recording of the step before it).

Step figures (targets p50 <= 3 ms, p99 <= 15 ms) are over the steps with all 7 vessels
active. The MCAP overhead is what a user pays, over every step: the first, the partial ones
at the end, the chunk flushes (every 10 steps) and the scene/trail writes (every 20):
- "mean": the episodes' wall time (recorder start and finish included) per step, logged
  over not logged, minus 1 (target <= 10 %);
- "p99": the 99th percentile step time, logged over not logged, minus 1.
The ratio of the median step times (the figure this benchmark used to report, in which
flushes vanish) is printed beside them. The recorder's own time per recorded step (mean, p99,
max: the flush steps are the tail) and its start and finish times are printed too. Logged and
unlogged episodes alternate, so that both see the same load of a shared machine.

Where a step goes (issue 18): after the measured episodes, `--profile-episodes` more (logged
and not in turn) run with `StepProfile`, which prints the bridge's wall and main-thread CPU
time per step and phase (observe, publish, record, wait, decode, events, simulate,
bookkeep) in µs. Over the measured episodes, the CPU time per step of every process is
read (the bridge from getrusage, all its threads; each vessel from /proc/<pid>/stat), and
from it the step time on a host with a core per process is projected: the bridge's CPU
outside the recorder and the wait, plus the longer of the recorder and the slowest vessel's
CPU per step with a loopback round trip (ROUND_TRIP_FLOOR_MS). IQN runs with 7 vessels and,
with `--small-scenario`, with 3.

Ends with one JSON line of the figures.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

#: A Python Zenoh round trip on loopback, p50 (ms), measured on this machine class (issue 18).
ROUND_TRIP_FLOOR_MS = 0.17


def _proc_cpu_s(pid: int) -> float:
    """utime + stime of process `pid` (s), all threads, from /proc (clock ticks)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _self_cpu_s() -> float:
    """This process's user + system CPU time (s), all threads."""
    import resource

    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def run_policy(policy: str, model: str | None, episodes: int, extra: tuple[str, ...],
               workdir: Path, scenario: str, profile_episodes: int = 2) -> dict[str, Any]:
    """Figures for one vessel policy: step times (ms) with and without logging, overheads,
    the step profile and the CPU per step of every process."""
    import zenoh

    from asvnav.sim.files import load_scenario
    from asvnav.sim_bridge.engine import StepProfile, run_episode
    from asvnav.sim_bridge.processes import VesselFleet, free_tcp_port, vessel_command
    from asvnav.sim_bridge.recorder import RunRecorder
    from asvnav.sim_bridge.zenoh_vessels import ZenohVessels
    from asvnav.zenoh_session import build_config

    class TimedRecorder(RunRecorder):
        """A RunRecorder that times each recorded step, its start and its finish."""

        def __init__(self, *args: Any, **kw: Any) -> None:
            super().__init__(*args, **kw)
            self.step_s: list[float] = []
            self.start_s = self.finish_s = 0.0

        def start(self, *args: Any, **kw: Any) -> None:
            t0 = time.perf_counter()
            super().start(*args, **kw)
            self.start_s = time.perf_counter() - t0

        def record_step(self, *args: Any, **kw: Any) -> None:
            t0 = time.perf_counter()
            super().record_step(*args, **kw)
            self.step_s.append(time.perf_counter() - t0)

        def finish(self, *args: Any, **kw: Any) -> None:
            t0 = time.perf_counter()
            super().finish(*args, **kw)
            self.finish_s = time.perf_counter() - t0

    sc = load_scenario(scenario)
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    run = f"bench-{policy}-{time.time_ns() % 10**9}"
    full: dict[str, list[float]] = {"off": [], "on": []}  # all-7-active steps
    every: dict[str, list[float]] = {"off": [], "on": []}  # every step
    wall: dict[str, float] = {"off": 0.0, "on": 0.0}
    n_steps: dict[str, int] = {"off": 0, "on": 0}
    rec_step: list[float] = []
    rec_start: list[float] = []
    rec_finish: list[float] = []
    profiles = {"off": StepProfile(), "on": StepProfile()}
    cpu_bridge = {"off": 0.0, "on": 0.0}
    cpu_vessels = {"off": np.zeros(sc.n_vessels), "on": np.zeros(sc.n_vessels)}
    session = zenoh.open(build_config(mode="peer", listen=[ep], multicast_scouting=False))
    try:
        with VesselFleet(workdir / f"logs-{policy}-{sc.n_vessels}") as fleet:
            for i in range(sc.n_vessels):
                fleet.start(f"vessel{i}", vessel_command(i, run, policy, [ep], model, extra))
            pids = [fleet.procs[f"vessel{i}"].pid for i in range(sc.n_vessels)]
            for k in range(episodes + 1 + profile_episodes):  # episode 0 warms up
                kind = ("on", "off")[k % 2]
                profiled = k > episodes
                vessels = ZenohVessels(session, run, sc.n_vessels, episode=k)
                vessels.wait_ready(60.0)
                c_bridge = _self_cpu_s()
                c_vessels = np.array([_proc_cpu_s(p) for p in pids])
                t0 = time.perf_counter()
                rec = None
                if kind == "on":
                    rec = TimedRecorder(workdir / f"{policy}-{sc.n_vessels}-{k}.mcap", sc,
                                        {"bench": True})
                    rec.start({})
                prof = StepProfile() if profiled else None
                res = run_episode(sc, vessels, rec, action_timeout=5.0, profile=prof)
                elapsed = time.perf_counter() - t0
                c_bridge = _self_cpu_s() - c_bridge
                c_vessels = np.array([_proc_cpu_s(p) for p in pids]) - c_vessels
                vessels.close()
                if res.fallbacks:
                    print(f"  warning: {res.fallbacks} fallback actions in episode {k}",
                          file=sys.stderr)
                if k == 0:
                    continue
                if prof is not None:
                    profiles[kind].add(prof)
                    continue
                cpu_bridge[kind] += c_bridge
                cpu_vessels[kind] += c_vessels
                wall[kind] += elapsed
                n_steps[kind] += len(res.step_times)
                every[kind] += list(res.step_times)
                full[kind] += [t for t, n in zip(res.step_times, res.step_vessels, strict=True)
                               if n == sc.n_vessels]
                if rec is not None:
                    rec_step += rec.step_s
                    rec_start.append(rec.start_s)
                    rec_finish.append(rec.finish_s)
    finally:
        session.close()
    out: dict[str, float] = {}
    for kind, tag in (("off", "nolog"), ("on", "mcap")):
        a = np.asarray(full[kind]) * 1e3
        out[f"{tag}_p50_ms"] = float(np.percentile(a, 50))
        out[f"{tag}_p99_ms"] = float(np.percentile(a, 99))
        out[f"{tag}_mean_ms"] = float(a.mean())
        out[f"{tag}_steps"] = int(a.size)
        e = np.asarray(every[kind]) * 1e3
        out[f"{tag}_all_p99_ms"] = float(np.percentile(e, 99))
        out[f"{tag}_episode_ms_per_step"] = 1e3 * wall[kind] / max(1, n_steps[kind])
    out["mcap_overhead_mean"] = out["mcap_episode_ms_per_step"] / out[
        "nolog_episode_ms_per_step"] - 1.0
    out["mcap_overhead_p99"] = out["mcap_all_p99_ms"] / out["nolog_all_p99_ms"] - 1.0
    out["mcap_overhead_median"] = float(np.median(every["on"]) / np.median(every["off"])) - 1.0
    out["mcap_overhead_steps"] = n_steps["on"] + n_steps["off"]
    r = np.asarray(rec_step) * 1e3
    out["recorder_step_mean_ms"] = float(r.mean())
    out["recorder_step_p99_ms"] = float(np.percentile(r, 99))
    out["recorder_step_max_ms"] = float(r.max())
    out["recorder_start_ms"] = 1e3 * float(np.mean(rec_start))
    out["recorder_finish_ms"] = 1e3 * float(np.mean(rec_finish))
    out["n_vessels"] = sc.n_vessels
    for kind, tag in (("off", "nolog"), ("on", "mcap")):
        p = profiles[kind]
        steps = max(1, p.steps)
        out[f"{tag}_profile_wall_us"] = {ph: float(v) / steps / 1e3
                                         for ph, v in zip(p.PHASES, p.wall_ns, strict=True)}
        out[f"{tag}_profile_cpu_us"] = {ph: float(v) / steps / 1e3
                                        for ph, v in zip(p.PHASES, p.cpu_ns, strict=True)}
        ns = max(1, n_steps[kind])
        out[f"{tag}_cpu_bridge_us"] = 1e6 * cpu_bridge[kind] / ns
        out[f"{tag}_cpu_vessel_mean_us"] = float(1e6 * cpu_vessels[kind].mean() / ns)
        out[f"{tag}_cpu_vessel_max_us"] = float(1e6 * cpu_vessels[kind].max() / ns)
        cpu = out[f"{tag}_profile_cpu_us"]
        serial = sum(v for ph, v in cpu.items() if ph not in ("record", "wait"))
        out[f"{tag}_projected_step_ms"] = (serial + max(
            cpu["record"], out[f"{tag}_cpu_vessel_max_us"] + 1e3 * ROUND_TRIP_FLOOR_MS)) / 1e3
    return out


def print_profile(name: str, r: dict[str, Any]) -> None:
    """The step profile table and the CPU per step per process."""
    from asvnav.sim_bridge.engine import StepProfile

    print(f"  {name}, {r['n_vessels']} vessels: where a step goes (µs per step, profiled "
          "episodes; wall / bridge main-thread CPU)")
    print("  " + " " * 12 + "".join(f"{ph:>17}" for ph in (*StepProfile.PHASES, "total")))
    for tag in ("nolog", "mcap"):
        w, c = r[f"{tag}_profile_wall_us"], r[f"{tag}_profile_cpu_us"]
        cells = [f"{w[ph]:8.0f} /{c[ph]:6.0f}" for ph in StepProfile.PHASES]
        cells.append(f"{sum(w.values()):8.0f} /{sum(c.values()):6.0f}")
        print(f"  {tag:<12}" + "".join(f"{x:>17}" for x in cells))
    for tag in ("nolog", "mcap"):
        print(f"  CPU per step ({tag}): bridge {r[f'{tag}_cpu_bridge_us']:.0f} µs (all "
              f"threads), vessels mean {r[f'{tag}_cpu_vessel_mean_us']:.0f} µs, max "
              f"{r[f'{tag}_cpu_vessel_max_us']:.0f} µs; total "
              f"{r[f'{tag}_cpu_bridge_us'] + r['n_vessels'] * r[f'{tag}_cpu_vessel_mean_us']:.0f}"
              f" µs; projected step with a core per process "
              f"{r[f'{tag}_projected_step_ms']:.2f} ms")


def main() -> None:
    """Run the benchmark and print the figures, then one JSON line."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=18,
                    help="measured episodes per policy, logged and not logged in turn "
                    "(default 18)")
    ap.add_argument("--scenario", default="paper:obstacles:478",
                    help="a 7-vessel scenario (default paper:obstacles:478)")
    ap.add_argument("--small-scenario", default="paper:obstacles:33",
                    help="a 3-vessel scenario for IQN's second run (default "
                    "paper:obstacles:33; '' to skip)")
    ap.add_argument("--profile-episodes", type=int, default=4,
                    help="profiled episodes after the measured ones (default 4)")
    ap.add_argument("--iqn-model", default=None,
                    help="IQN ONNX model (default models/iqn.onnx; skipped if missing)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    from asvnav.policies.learned import DEFAULT_MODELS

    figures: dict[str, Any] = {}
    model = Path(args.iqn_model) if args.iqn_model else DEFAULT_MODELS["iqn"]
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        plan = [("apf", None, (), args.scenario)]
        if model.is_file():
            iqn = ("iqn", str(model), ("--risk", "adaptive"))
            plan.insert(0, (*iqn, args.scenario))
            if args.small_scenario:
                plan.insert(1, (*iqn, args.small_scenario))
        else:
            print(f"IQN skipped: no model at {model} (pass --iqn-model, or create it with "
                  "`asvnav import-reference <reference>/pretrained/IQN --out models/iqn.onnx`)")
            figures["iqn_step_p50_ms"] = figures["iqn_step_p99_ms"] = None
        for name, mdl, extra, scenario in plan:
            t0 = time.perf_counter()
            r = run_policy(name, mdl, args.episodes, extra, work, scenario,
                           args.profile_episodes)
            if scenario != args.scenario:
                name = f"{name}{r['n_vessels']}"
            print(f"{name}: step p50 {r['nolog_p50_ms']:.2f} ms, p99 {r['nolog_p99_ms']:.2f} ms "
                  f"without logging ({r['nolog_steps']} steps, all {r['n_vessels']} active); "
                  f"with MCAP p50 "
                  f"{r['mcap_p50_ms']:.2f} ms, p99 {r['mcap_p99_ms']:.2f} ms")
            print(f"  MCAP overhead over every step ({r['mcap_overhead_steps']} steps): mean "
                  f"{r['mcap_overhead_mean'] * 100:+.1f} % ({r['nolog_episode_ms_per_step']:.2f}"
                  f" -> {r['mcap_episode_ms_per_step']:.2f} ms per step, start and finish "
                  f"included), p99 {r['mcap_overhead_p99'] * 100:+.1f} % "
                  f"({r['nolog_all_p99_ms']:.2f} -> {r['mcap_all_p99_ms']:.2f} ms); "
                  f"ratio of medians {r['mcap_overhead_median'] * 100:+.1f} %")
            print(f"  recorder per step: mean {r['recorder_step_mean_ms']:.3f} ms, p99 "
                  f"{r['recorder_step_p99_ms']:.3f} ms, max {r['recorder_step_max_ms']:.3f} ms;"
                  f" start {r['recorder_start_ms']:.2f} ms, finish "
                  f"{r['recorder_finish_ms']:.2f} ms [{time.perf_counter() - t0:.0f} s]")
            print_profile(name, r)
            figures[f"{name}_step_p50_ms"] = r["nolog_p50_ms"]
            figures[f"{name}_step_p99_ms"] = r["nolog_p99_ms"]
            figures[f"{name}_mcap_step_p50_ms"] = r["mcap_p50_ms"]
            figures[f"{name}_mcap_step_p99_ms"] = r["mcap_p99_ms"]
            for key in ("mcap_overhead_mean", "mcap_overhead_p99", "mcap_overhead_median",
                        "recorder_step_mean_ms", "recorder_step_p99_ms",
                        "nolog_cpu_bridge_us", "mcap_cpu_bridge_us", "mcap_cpu_vessel_max_us",
                        "mcap_projected_step_ms", "mcap_profile_cpu_us", "nolog_profile_cpu_us"):
                figures[f"{name}_{key}"] = r[key]
    key = "iqn" if figures.get("iqn_mcap_overhead_mean") is not None else "apf"
    figures["mcap_overhead_mean"] = figures[f"{key}_mcap_overhead_mean"]
    figures["mcap_overhead_p99"] = figures[f"{key}_mcap_overhead_p99"]
    print("targets: p50 <= 3 ms, p99 <= 15 ms; IQN with 7 vessels and MCAP p50 <= 1.8 ms, p99 "
          "<= 6 ms (issue 18: on 2 cores, see the projection); MCAP overhead (mean) <= 10 %; "
          "load average "
          f"{os.getloadavg()[0]:.2f} (a shared machine: the figures vary from run to run)")
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
