"""Observation -> action round trip of `asvnav vessel` processes over loopback Zenoh.

    python benchmarks/vessel_roundtrip.py [--policies iqn dqn apf] [-n 3000] \\
        [--iqn-model models/iqn.onnx] [--dqn-model models/dqn.onnx]

This process plays the simulator: a zenoh peer listening on tcp/127.0.0.1:<free port>
(multicast scouting off). Each policy gets its own `asvnav vessel` subprocess connected to
it. Observations are sent one at a time; the round trip is the time from `put` of the
observation to the arrival of the action with the same step in this process (perf_counter).
The vessel's own decision latency (from the action message) is reported next to it.

A lockstep run has 7 vessels, not one on an idle host: the fleet case (--fleet 7, the
default; 0 to leave it out) starts 7 `asvnav vessel` processes of --fleet-policy (default
iqn) at once, and each step sends all 7 observations, then waits for all 7 actions. It
reports the step round trip (first put to last action, what the bridge waits for) and the
per-vessel round trips of those steps, p50 and p99.

"iqn" is the adaptive-CVaR IQN vessel (the paper's method, `--policy adaptive-iqn`). Models
default to models/{iqn,dqn}.onnx, or are imported from tests/data/reference_pretrained with
`asvnav import-reference` (needs torch) into a temporary directory when those are missing.
Targets for IQN (one vessel): p50 <= 0.5 ms, p99 <= 3 ms. The last line of output is one
JSON object: {"iqn_rtt_p50_ms": ..., "iqn_rtt_p99_ms": ..., "iqn_decision_p50_ms": ...,
"fleet7_iqn_step_rtt_p50_ms": ..., ...}.
"""

from __future__ import annotations

import argparse
import json
import math
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from asvnav import protocol as P
from asvnav.sim.layout import OBS_DIM
from asvnav.zenoh_session import build_config

ROOT = Path(__file__).resolve().parent.parent
REFERENCE = ROOT / "tests" / "data" / "reference_pretrained"
VESSEL_POLICY = {"iqn": "adaptive-iqn", "dqn": "dqn", "apf": "apf", "rvo": "rvo"}


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def observations(n: int, seed: int = 0) -> np.ndarray:
    """n plausible observations [n, 39]: a goal 2-50 m away, 0-3 obstacles and vessels."""
    rng = np.random.default_rng(seed)
    obs = np.zeros((n, OBS_DIM))
    ang = rng.uniform(-math.pi, math.pi, n)
    dist = rng.uniform(2.0, 50.0, n)
    obs[:, 0], obs[:, 1] = dist * np.cos(ang), dist * np.sin(ang)
    obs[:, 2] = rng.uniform(0.0, 3.0, n)
    for i in range(n):
        for k in range(rng.integers(0, 4)):
            obs[i, 4 + 3 * k : 7 + 3 * k] = (*rng.uniform(-15, 15, 2), 1.0)
        for k in range(rng.integers(0, 4)):
            obs[i, 19 + 4 * k : 23 + 4 * k] = (*rng.uniform(-15, 15, 2), *rng.normal(size=2))
    return obs


def resolve_model(algo: str, given: str | None, tmp: Path) -> str:
    """The model file for `algo`: given, models/<algo>.onnx, or imported from the reference."""
    if given:
        return given
    default = ROOT / "models" / f"{algo}.onnx"
    if default.is_file():
        return str(default)
    out = tmp / f"{algo}.onnx"
    src = REFERENCE / algo.upper()
    print(f"importing {src} -> {out}", file=sys.stderr)
    subprocess.run(
        [sys.executable, "-m", "asvnav", "import-reference", str(src), "--out", str(out)],
        check=True,
        stdout=subprocess.DEVNULL,
    )
    return str(out)


class SimSide:
    """The simulator end: publishes observations, waits for each action."""

    def __init__(self) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.session = zenoh.open(
            build_config(mode="peer", listen=[self.endpoint], multicast_scouting=False)
        )
        self._event = threading.Event()
        self._last: tuple[int, P.ActionMessage] | None = None
        self._fleet_cv = threading.Condition()
        self._arrivals: dict[tuple[int, int], tuple[int, P.ActionMessage]] = {}
        self._alive: set[str] = set()
        self._alive_cv = threading.Condition()
        self._sub = self.session.declare_subscriber("asvnav/*/vessel/*/action", self._on_action)
        self._live = self.session.liveliness().declare_subscriber(
            "asvnav/*/vessel/*/alive", self._on_alive, history=True
        )

    def _on_action(self, sample: zenoh.Sample) -> None:
        t = time.perf_counter_ns()
        msg = P.decode_action(sample.payload.to_bytes())
        self._last = (t, msg)
        self._event.set()
        with self._fleet_cv:
            self._arrivals[(msg.vessel, msg.step)] = (t, msg)
            self._fleet_cv.notify_all()

    def _on_alive(self, sample: zenoh.Sample) -> None:
        with self._alive_cv:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(str(sample.key_expr))
            else:
                self._alive.discard(str(sample.key_expr))
            self._alive_cv.notify_all()

    def wait_alive(self, key: str, timeout: float) -> bool:
        with self._alive_cv:
            return self._alive_cv.wait_for(lambda: key in self._alive, timeout)

    def measure(self, run: str, obs: np.ndarray, warmup: int) -> tuple[np.ndarray, np.ndarray]:
        """Round trips (ms) [N] and vessel decision latencies (ms) [N] after `warmup` steps."""
        pub = self.session.declare_publisher(  # as the bridge publishes
            P.obs_key(run, 0), express=True, congestion_control=zenoh.CongestionControl.BLOCK)
        rtt, decision = [], []
        epoch = P.new_epoch()  # one episode, as a bridge sends it
        try:
            for step, o in enumerate(obs):
                payload = P.encode_obs(run, 0, 0, step, o, epoch=epoch)
                self._event.clear()
                t0 = time.perf_counter_ns()
                pub.put(payload)
                if not self._event.wait(5.0):
                    raise RuntimeError(f"no action for step {step} within 5 s")
                assert self._last is not None
                t1, msg = self._last
                if msg.step != step:
                    raise RuntimeError(f"action for step {msg.step}, expected {step}")
                if step >= warmup:
                    rtt.append((t1 - t0) / 1e6)
                    decision.append(msg.decision_latency_s * 1e3)
        finally:
            pub.undeclare()
        return np.asarray(rtt), np.asarray(decision)


    def measure_fleet(self, run: str, n_vessels: int, obs: np.ndarray, warmup: int
                      ) -> tuple[np.ndarray, np.ndarray]:
        """Lockstep steps of `n_vessels` vessels: step round trips (ms) [N], first put to
        last action, and every vessel's own round trip (ms) [N * n_vessels], after `warmup`
        steps. Vessel i gets observation (step + 97 i) mod len(obs), so they differ."""
        pubs = [self.session.declare_publisher(
            P.obs_key(run, v), express=True, congestion_control=zenoh.CongestionControl.BLOCK)
            for v in range(n_vessels)]
        for pub in pubs:  # as the bridge does: wait until each put reaches its vessel
            deadline = time.monotonic() + 30.0
            while not pub.matching_status.matching:
                if time.monotonic() > deadline:
                    raise RuntimeError("a vessel's observation subscriber never matched")
                time.sleep(0.01)
        steps, per_vessel = [], []
        try:
            for step in range(len(obs)):
                payloads = [P.encode_obs(run, v, 0, step, obs[(step + 97 * v) % len(obs)])
                            for v in range(n_vessels)]
                sent = []
                for pub, payload in zip(pubs, payloads, strict=True):
                    sent.append(time.perf_counter_ns())
                    pub.put(payload)
                keys = [(v, step) for v in range(n_vessels)]
                with self._fleet_cv:
                    if not self._fleet_cv.wait_for(
                            lambda ks=keys: all(k in self._arrivals for k in ks), 5.0):
                        raise RuntimeError(f"not every action of step {step} within 5 s")
                    got = [self._arrivals.pop(k)[0] for k in keys]
                if step >= warmup:
                    steps.append((max(got) - sent[0]) / 1e6)
                    per_vessel += [(g - t) / 1e6 for g, t in zip(got, sent, strict=True)]
        finally:
            for pub in pubs:
                pub.undeclare()
        return np.asarray(steps), np.asarray(per_vessel)


def vessel_cmd(name: str, run: str, vid: int, sim: SimSide, model: str | None) -> list[str]:
    """The `asvnav vessel` command line of policy `name` as vessel `vid`."""
    cmd = [sys.executable, "-m", "asvnav", "vessel", "--id", str(vid), "--run", run,
           "--policy", VESSEL_POLICY[name], "--no-multicast-scouting",
           "--connect", sim.endpoint, "--listen", f"tcp/127.0.0.1:{free_port()}"]
    return cmd + (["--model", model] if model else [])


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; prints a table and a final JSON line."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--policies", nargs="+", default=["iqn", "dqn", "apf"],
                        choices=sorted(VESSEL_POLICY))
    parser.add_argument("-n", type=int, default=3000, help="measured round trips per policy")
    parser.add_argument("--warmup", type=int, default=300, help="round trips not measured")
    parser.add_argument("--iqn-model")
    parser.add_argument("--dqn-model")
    parser.add_argument("--fleet", type=int, default=7,
                        help="vessels of the concurrent (lockstep) case; 0: leave it out")
    parser.add_argument("--fleet-policy", default="iqn", choices=sorted(VESSEL_POLICY))
    parser.add_argument("--fleet-steps", type=int, default=1000,
                        help="measured lockstep steps of the fleet case")
    args = parser.parse_args(argv)

    sim = SimSide()
    obs = observations(args.n + args.warmup)
    result: dict[str, float | int] = {"n": args.n}
    with tempfile.TemporaryDirectory() as tmpdir:
        tmp = Path(tmpdir)
        for name in args.policies:
            run = f"bench-{name}-{time.time_ns() % 10**9}"
            model = None
            if name in ("iqn", "dqn"):
                given = args.iqn_model if name == "iqn" else args.dqn_model
                model = resolve_model(name, given, tmp)
            proc = subprocess.Popen(vessel_cmd(name, run, 0, sim, model))
            try:
                if not sim.wait_alive(P.alive_key(run, 0), 60.0):
                    raise RuntimeError(f"{name} vessel did not come up")
                rtt, decision = sim.measure(run, obs, args.warmup)
            finally:
                proc.terminate()
                proc.wait(10)
            p50, p99 = np.percentile(rtt, [50, 99])
            d50, d99 = np.percentile(decision, [50, 99])
            print(f"{name:4s} round trip p50 {p50:.3f} ms  p99 {p99:.3f} ms  max {rtt.max():.3f}"
                  f" ms | vessel decision p50 {d50:.3f} ms  p99 {d99:.3f} ms")
            result.update({
                f"{name}_rtt_p50_ms": round(float(p50), 4),
                f"{name}_rtt_p99_ms": round(float(p99), 4),
                f"{name}_decision_p50_ms": round(float(d50), 4),
                f"{name}_decision_p99_ms": round(float(d99), 4),
            })
        if args.fleet > 0:
            name, n_v = args.fleet_policy, args.fleet
            run = f"bench-fleet-{time.time_ns() % 10**9}"
            model = None
            if name in ("iqn", "dqn"):
                given = args.iqn_model if name == "iqn" else args.dqn_model
                model = resolve_model(name, given, tmp)
            procs = [subprocess.Popen(vessel_cmd(name, run, v, sim, model)) for v in range(n_v)]
            try:
                for v in range(n_v):
                    if not sim.wait_alive(P.alive_key(run, v), 120.0):
                        raise RuntimeError(f"fleet vessel {v} did not come up")
                fleet_obs = observations(args.fleet_steps + args.warmup, seed=1)
                step_rtt, each = sim.measure_fleet(run, n_v, fleet_obs, args.warmup)
            finally:
                for proc in procs:
                    proc.terminate()
                for proc in procs:
                    proc.wait(10)
            s50, s99 = np.percentile(step_rtt, [50, 99])
            e50, e99 = np.percentile(each, [50, 99])
            print(f"{n_v} concurrent {name} vessels (lockstep, {len(step_rtt)} steps): step "
                  f"round trip p50 {s50:.3f} ms  p99 {s99:.3f} ms  max {step_rtt.max():.3f} "
                  f"ms | per vessel p50 {e50:.3f} ms  p99 {e99:.3f} ms")
            tag = f"fleet{n_v}_{name}"
            result.update({
                f"{tag}_step_rtt_p50_ms": round(float(s50), 4),
                f"{tag}_step_rtt_p99_ms": round(float(s99), 4),
                f"{tag}_vessel_rtt_p50_ms": round(float(e50), 4),
                f"{tag}_vessel_rtt_p99_ms": round(float(e99), 4),
            })
    sim.session.close()
    if "iqn_rtt_p50_ms" in result:
        ok = result["iqn_rtt_p50_ms"] <= 0.5 and result["iqn_rtt_p99_ms"] <= 3.0
        print(f"IQN targets, one vessel (p50 <= 0.5 ms, p99 <= 3 ms): "
              f"{'met' if ok else 'NOT met'}")
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
