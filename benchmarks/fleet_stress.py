"""Stress: a realtime run while status and reload queries keep coming (the 19.6 s stall).

Issue 15 saw one realtime step take 19.6 s, and two reload queries get no reply within
10 s, while status and reload queries were being sent. This script recreates that load on
loopback Zenoh and measures it:

- the bridge (this process, in Zenoh router mode) runs one realtime episode of
  `--scenario` (default paper:obstacles:450, 7 vessels) with a `--period` step;
- one `asvnav vessel` process per vessel (adaptive IQN, the shipped model), client mode;
- a querier process (its own Zenoh session, like an operator's) asks every vessel for its
  status every `--status-every` s and sends a reload to all vessels every `--reload-every`
  s, alternating between the shipped fp32 IQN and its int8 copy, so every reload is a
  real swap.

Figures: the bridge's step wall time (p50, p99, max; "overrun" = max - period, the stall),
realtime fallbacks (actions that missed their period), status rounds with every vessel
answering, reload answers, their latencies, and the swaps seen in the run's actions.
Ratios are to the period measured in the same run. Ends with one JSON line of figures.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

QUERIER = r"""
import json, sys, threading, time
from asvnav.fleet import Fleet
from asvnav.zenoh_session import build_config, open_session
ep, run, n, status_every, reload_every, models = (sys.argv[1], sys.argv[2], int(sys.argv[3]),
    float(sys.argv[4]), float(sys.argv[5]), sys.argv[6].split(","))
s = open_session(build_config(mode="client", connect=[ep], multicast_scouting=False), 60)
f = Fleet(s, run)
f.status(time.monotonic() + 60, range(n))
print("ready", flush=True)
stop = threading.Event()
status, reloads = [], []
def do_status():
    while not stop.is_set():
        t0 = time.monotonic()
        a, _ = f.status(t0 + 10, range(n), follow=False)
        status.append((sum(x.error is None for x in a.values()), time.monotonic() - t0))
        stop.wait(status_every)
def do_reload():
    k = 0
    while not stop.is_set():
        k += 1
        t0 = time.monotonic()
        a = f.reload(range(n), models[k % len(models)], t0 + 5, 10)
        ok = sum(bool(x.body and x.body.get("ok")) for x in a.values())
        reloads.append((ok, len(a), time.monotonic() - t0,
                        sorted({x.error for x in a.values() if x.error})))
        stop.wait(reload_every)
ts = [threading.Thread(target=do_status), threading.Thread(target=do_reload)]
for t in ts: t.start()
sys.stdin.readline()  # the bridge says when the episode is over
stop.set()
for t in ts: t.join()
print(json.dumps({"status": status, "reloads": reloads}), flush=True)
f.close()
s.close()
"""


def run_stress(scenario: str, period: float, steps: int, status_every: float,
               reload_every: float, workdir: Path) -> dict[str, object]:
    """Run the stress once; returns the figures (see the module doc)."""
    from asvnav.policies.learned import DEFAULT_MODELS
    from asvnav.sim.files import load_scenario
    from asvnav.sim_bridge.engine import run_episode
    from asvnav.sim_bridge.processes import VesselFleet, free_tcp_port, vessel_command
    from asvnav.sim_bridge.recorder import RunRecorder
    from asvnav.sim_bridge.replay import model_timeline, read_run
    from asvnav.sim_bridge.zenoh_vessels import ZenohVessels
    from asvnav.zenoh_session import build_config, open_session

    sc = load_scenario(scenario)
    n = sc.n_vessels
    models = workdir / "models"
    models.mkdir(parents=True, exist_ok=True)
    fp32 = models / "iqn.onnx"
    int8 = models / "iqn-int8.onnx"
    fp32.write_bytes(Path(DEFAULT_MODELS["iqn"]).read_bytes())
    int8.write_bytes((Path(DEFAULT_MODELS["iqn"]).parent / "iqn-int8.onnx").read_bytes())
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    run = f"stress-{int(time.time() * 1000) % 10**8}"
    session = open_session(build_config(mode="router", listen=[ep], multicast_scouting=False))
    out = workdir / "stress.mcap"
    with VesselFleet(workdir / "logs") as fleet:
        for i in range(n):
            fleet.start(f"vessel{i}", vessel_command(
                i, run, "adaptive-iqn", [ep], model=str(fp32), extra=("--zenoh-mode", "client")))
        vessels = ZenohVessels(session, run, n)
        vessels.wait_ready(120)
        q = subprocess.Popen([sys.executable, "-c", QUERIER, ep, run, str(n), str(status_every),
                              str(reload_every), f"{int8},{fp32}"], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True)
        assert q.stdout is not None and q.stdin is not None
        if q.stdout.readline().strip() != "ready":
            raise RuntimeError("the querier did not start")
        rec = RunRecorder(out, sc, {"run": run, "mode": "realtime", "period": period},
                          step_seconds=sc.vessel_params(0).dt * sc.vessel_params(0).n_sub)
        rec.start({})
        try:
            res = run_episode(sc, vessels, rec, mode="realtime", time_limit=steps,
                              period=period)
        finally:
            q.stdin.write("done\n")
            q.stdin.flush()
            line = q.stdout.readline()
            try:
                q.wait(30)
            except subprocess.TimeoutExpired:
                q.kill()
            queried = json.loads(line)
            vessels.close()
            fleet.stop()  # the vessels first, while their router is still there
    session.close()
    log = read_run(out)
    swaps = sum(len(v) - 1 for v in model_timeline(log).values())
    st = np.asarray(res.step_times)
    status = queried["status"]
    reloads = queried["reloads"]
    return {
        "scenario": scenario, "vessels": n, "steps": int(res.steps), "period_s": period,
        "step_p50_s": float(np.percentile(st, 50)), "step_p99_s": float(np.percentile(st, 99)),
        "step_max_s": float(st.max()), "overrun_max_s": float(st.max() - period),
        "step_max_over_period": float(st.max() / period),
        "fallbacks": int(res.fallbacks),
        "status_rounds": len(status),
        "status_rounds_all_answered": sum(a == n for a, _ in status),
        "status_latency_max_s": max((t for _, t in status), default=None),
        "reloads": len(reloads),
        "reload_answers_ok": sum(ok for ok, _, _, _ in reloads),
        "reload_answers_expected": sum(k for _, k, _, _ in reloads),
        "reload_latency_max_s": max((t for _, _, t, _ in reloads), default=None),
        "reload_errors": sorted({e for *_, errs in reloads for e in errs}),
        "swaps_in_actions": swaps,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper:obstacles:450")
    ap.add_argument("--period", type=float, default=0.1)
    ap.add_argument("--steps", type=int, default=300, help="time limit in steps")
    ap.add_argument("--status-every", type=float, default=0.1)
    ap.add_argument("--reload-every", type=float, default=0.5)
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--keep", metavar="DIR", help="keep the logs and MCAP files in DIR")
    args = ap.parse_args()
    figures = []
    for k in range(args.repeat):
        with tempfile.TemporaryDirectory() as tmp:
            work = Path(args.keep) / f"run{k + 1}" if args.keep else Path(tmp)
            f = run_stress(args.scenario, args.period, args.steps, args.status_every,
                           args.reload_every, work)
        figures.append(f)
        print(f"run {k + 1}: {f['steps']} steps of {f['period_s']} s; step p50 "
              f"{f['step_p50_s'] * 1e3:.1f} ms, p99 {f['step_p99_s'] * 1e3:.1f} ms, max "
              f"{f['step_max_s'] * 1e3:.1f} ms ({f['step_max_over_period']:.2f}x the period); "
              f"{f['fallbacks']} fallbacks; status {f['status_rounds_all_answered']}/"
              f"{f['status_rounds']} rounds complete; reloads {f['reload_answers_ok']}/"
              f"{f['reload_answers_expected']} ok (max {f['reload_latency_max_s']:.2f} s); "
              f"{f['swaps_in_actions']} swaps in the actions; load average "
              f"{os.getloadavg()[0]:.2f}", flush=True)
    print(json.dumps(figures if args.repeat > 1 else figures[0]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
