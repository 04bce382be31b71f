"""Observation -> action round trip of `asvnav vessel` processes over loopback Zenoh, and
where the vessel's decision time goes.

    python benchmarks/vessel_roundtrip.py [--policies iqn dqn apf iqn+shield] [-n 3000] \\
        [--before-tree /path/to/other/checkout] [--fleet 7]

This process plays the simulator: a zenoh peer listening on tcp/127.0.0.1:<free port>
(multicast scouting off). Each vessel is an `asvnav vessel` subprocess connected to it.
Observations are sent one at a time; the round trip is the time from `put` of the
observation to the arrival of the action with the same step in this process (perf_counter).
The vessel's own decision time (from the action message: entry of the zenoh callback to
just before the action is encoded) is reported next to it, and the round trip is split
into "in" (observation encoded -> vessel callback) and "out" (action encoded -> here) by the
wall-clock stamps the messages carry (same host, same clock).

Variants per policy, run back to back so that they share the machine's load:
- "fast": this tree's vessel (the single-decision path);
- "generic": this tree's vessel with --generic-path (every decision on the batched path,
  the decision path as it was before the fast one);
- "before": the vessel of another source tree (--before-tree, e.g. a checkout of main),
  started with that tree first on PYTHONPATH.
The stage breakdown (µs per stage, p50) comes from extra runs of "fast" and "generic" with
--profile-stages, read from the vessels' status replies ("prepare", the IQN samples of the
next step drawn ahead, comes after the put: it is not in the round trip). Floors measured
in the same run: the model alone (onnxruntime's run_with_iobinding on bound buffers, B = 1,
one thread, as benchmarks/policy_latency.py measures it), the policy call in this process
(batched `act` at B = 1 and `decide_one`), and a bare Python Zenoh round trip (an echo
process that puts back each payload it gets, with the vessel's publisher settings).

Fleet case (--fleet 7, the default; 0 to leave it out): 7 `asvnav vessel` processes of
--fleet-policy (default iqn) at once, each step sends all 7 observations, then waits for all
7 actions (what a lockstep bridge waits for): step round trip and per-vessel round trips,
p50 and p99, for "fast" (profiled too) and "before" (or "generic" without --before-tree).

"iqn" is the adaptive-CVaR IQN vessel (the paper's method, `--policy adaptive-iqn`);
"+shield" puts a policy behind the safety layer. Models default to models/{iqn,dqn}.onnx, or
are imported from tests/data/reference_pretrained with `asvnav import-reference` (needs
torch) into a temporary directory when those are missing. Targets (one vessel, "fast"):
IQN decision p50 <= 0.12 ms, APF and DQN decision p50 <= 0.06 ms, IQN round trip p50 <=
0.35 ms and p99 <= 1.5 ms. The last line of output is one JSON object: {"iqn_rtt_p50_ms":
..., "iqn_decision_p50_ms": ..., "iqn_generic_rtt_p50_ms": ..., "iqn_fast_stage_us":
{...}, "floor_echo_rtt_p50_ms": ..., "fleet7_iqn_step_rtt_p50_ms": ..., ...}.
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
from collections.abc import Callable
from pathlib import Path

import numpy as np
import zenoh

from asvnav import protocol as P
from asvnav.sim.layout import OBS_DIM
from asvnav.zenoh_session import build_config

ROOT = Path(__file__).resolve().parent.parent
REFERENCE = ROOT / "tests" / "data" / "reference_pretrained"
VESSEL_POLICY = {"iqn": "adaptive-iqn", "dqn": "dqn", "apf": "apf", "rvo": "rvo"}
VESSEL_POLICY.update({f"{k}+shield": f"{v}+shield" for k, v in list(VESSEL_POLICY.items())})
#: Echo topics of the bare Zenoh round trip.
ECHO_PING, ECHO_PONG = "asvnav-bench/echo/ping", "asvnav-bench/echo/pong"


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
        wall = time.time_ns()
        msg = P.decode_action(sample.payload.to_bytes())
        self._last = (t, msg)
        self._last_wall = wall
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
        rtt, decision, _, _ = self.measure_detail(run, obs, warmup)
        return rtt, decision

    def measure_detail(self, run: str, obs: np.ndarray, warmup: int
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """`measure`, plus the "in" and "out" legs (ms) [N]: observation stamped -> vessel
        callback, action stamped -> here (wall clock, same host)."""
        pub = self.session.declare_publisher(  # as the bridge publishes
            P.obs_key(run, 0), express=True, congestion_control=zenoh.CongestionControl.BLOCK)
        rtt, decision, leg_in, leg_out = [], [], [], []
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
                    leg_in.append((msg.t_obs_recv_ns - msg.t_obs_sent_ns) / 1e6)
                    leg_out.append((self._last_wall - msg.t_sent_ns) / 1e6)
        finally:
            pub.undeclare()
        return np.asarray(rtt), np.asarray(decision), np.asarray(leg_in), np.asarray(leg_out)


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


def vessel_cmd(name: str, run: str, vid: int, sim: SimSide, model: str | None,
               flags: tuple[str, ...] = ()) -> list[str]:
    """The `asvnav vessel` command line of policy `name` as vessel `vid`."""
    cmd = [sys.executable, "-m", "asvnav", "vessel", "--id", str(vid), "--run", run,
           "--policy", VESSEL_POLICY[name], "--no-multicast-scouting",
           "--connect", sim.endpoint, "--listen", f"tcp/127.0.0.1:{free_port()}", *flags]
    return cmd + (["--model", model] if model else [])


#: Variant -> the vessel's extra flags (and whether it runs from --before-tree).
VARIANTS: dict[str, tuple[str, ...]] = {"fast": (), "generic": ("--generic-path",),
                                        "before": ()}


def start_vessels(name: str, variant: str, run: str, sim: SimSide, model: str | None,
                  n_vessels: int, profile: bool, before_tree: Path | None
                  ) -> list[subprocess.Popen[bytes]]:
    """Start `n_vessels` vessels of one variant and wait until they are alive."""
    import os

    env = dict(os.environ)
    flags = VARIANTS[variant] + (("--profile-stages",) if profile else ())
    if variant == "before":
        assert before_tree is not None
        env["PYTHONPATH"] = str(before_tree) + os.pathsep + env.get("PYTHONPATH", "")
    procs = [subprocess.Popen(vessel_cmd(name, run, v, sim, model, flags), env=env,
                              cwd=before_tree if variant == "before" else None,
                              stderr=subprocess.DEVNULL)
             for v in range(n_vessels)]
    try:
        for v in range(n_vessels):
            if not sim.wait_alive(P.alive_key(run, v), 120.0):
                raise RuntimeError(f"{name} {variant} vessel {v} did not come up")
    except BaseException:
        stop_vessels(procs)
        raise
    return procs


def stop_vessels(procs: list[subprocess.Popen[bytes]]) -> None:
    """Terminate the vessels and wait for them."""
    for proc in procs:
        proc.terminate()
    for proc in procs:
        proc.wait(10)


def query_stages(sim: SimSide, run: str, vid: int) -> dict:
    """The "stage_us" of vessel `vid`'s status reply ({} if it has none)."""
    for reply in sim.session.get(P.status_key(run, vid), timeout=5.0):
        if reply.ok is not None:
            return dict(P.decode_json(reply.ok.payload.to_bytes()).get("stage_us") or {})
    return {}


def echo_main(endpoint: str) -> int:
    """The echo process of the bare round trip: put back every ping as a pong."""
    session = zenoh.open(build_config(mode="peer", connect=[endpoint], multicast_scouting=False,
                                      listen=[f"tcp/127.0.0.1:{free_port()}"]))
    pub = session.declare_publisher(ECHO_PONG, express=True,
                                    congestion_control=zenoh.CongestionControl.BLOCK)
    session.declare_subscriber(ECHO_PING, lambda sample: pub.put(sample.payload.to_bytes()))
    token = session.liveliness().declare_token("asvnav-bench/echo/alive")
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        token.undeclare()
        session.close()
    return 0


def echo_floor(sim: SimSide, n: int, warmup: int) -> np.ndarray:
    """Round trips (ms) [n] of a 384-byte payload through a bare Python echo process."""
    got = threading.Event()
    sub = sim.session.declare_subscriber(ECHO_PONG, lambda sample: got.set())
    alive = threading.Event()
    live = sim.session.liveliness().declare_subscriber(
        "asvnav-bench/echo/alive", lambda sample: alive.set(), history=True)
    proc = subprocess.Popen([sys.executable, __file__, "--echo", sim.endpoint])
    pub = sim.session.declare_publisher(ECHO_PING, express=True,
                                        congestion_control=zenoh.CongestionControl.BLOCK)
    try:
        if not alive.wait(60.0):
            raise RuntimeError("the echo process did not come up")
        deadline = time.monotonic() + 30.0
        while not pub.matching_status.matching:
            if time.monotonic() > deadline:
                raise RuntimeError("the echo subscriber never matched")
            time.sleep(0.01)
        payload = bytes(P.OBS_SIZE)
        out = []
        for i in range(n + warmup):
            got.clear()
            t0 = time.perf_counter_ns()
            pub.put(payload)
            if not got.wait(5.0):
                raise RuntimeError("no echo within 5 s")
            if i >= warmup:
                out.append((time.perf_counter_ns() - t0) / 1e6)
    finally:
        pub.undeclare()
        sub.undeclare()
        live.undeclare()
        proc.send_signal(2)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    return np.asarray(out)


def paused_p50(fn: Callable[[int], object], pause_s: float, n: int) -> float:
    """p50 µs of `fn` called after a sleep of `pause_s` each time: what a vessel pays, whose
    process sleeps between decisions. On the shared VMs this was measured on, caches and
    clocks cool in that sleep: the DQN model took 10.6 µs back to back and 85 µs after 1 ms
    of sleep, and a numpy MLP of the same size the same (so it is the machine, not
    onnxruntime). Timed as benchmarks/pause_cost.py times its sleeps."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from pause_cost import p50_after

    return p50_after(lambda: fn(0), lambda: time.sleep(pause_s), n)


def policy_floors(models: dict[str, str], obs: np.ndarray, n: int,
                  pause_s: float) -> dict[str, float]:
    """In-process floors, p50 µs: the model alone (run_with_iobinding, B = 1), back to back
    and after a sleep of `pause_s` (the echo round trip: a vessel's idle time between
    decisions in this benchmark), and each policy's B = 1 call, batched `act` and
    `decide_one`."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from policy_latency import percentiles, raw_calls

    from asvnav.policies.base import make_policy
    from asvnav.policies.learned import OnnxModel

    out: dict[str, float] = {}
    fns = {}
    for algo, path in models.items():
        fns[f"{algo}_model"] = raw_calls(OnnxModel.load(path), obs, 32)["run_with_iobinding"]
    rows = [o for o in obs[:1000]]
    keys = np.zeros((1, 3), dtype=np.int64)
    for name in ("iqn", "dqn", "apf", "rvo"):
        if name in ("iqn", "dqn") and name not in models:
            continue
        kw = {"model": models[name]} if name in models else {}
        pol = make_policy(VESSEL_POLICY[name], **kw)
        keyed = getattr(pol, "act_keyed", None)

        def act(i: int, pol=pol, keyed=keyed) -> object:
            o = rows[i % len(rows)][None, :]
            if keyed is not None:
                keys[0, 2] = i
                return keyed(o, keys)
            return pol.act(o)

        def one(i: int, pol=pol) -> object:
            o = rows[i % len(rows)]
            return pol.decide_one(o, o.tolist(), (0, 0, i))

        fns[f"{name}_act_b1"] = act
        fns[f"{name}_decide_one"] = one
    # 5 long rounds: these are the "back to back" floors that docs/runtime.md sets against
    # "after a pause" (policy_latency's default of turns of 20 calls would mix the two)
    for label, (p50, _) in percentiles(fns, n, turn=-(-n // 5), warmup=200).items():
        out[label] = round(p50, 2)
    for algo in models:
        out[f"{algo}_model_paused"] = round(paused_p50(fns[f"{algo}_model"], pause_s, n), 2)
    return out


def pct(values: np.ndarray) -> tuple[float, float]:
    """(p50, p99) of values [N]."""
    p50, p99 = np.percentile(values, [50, 99])
    return float(p50), float(p99)


def print_stage_table(name: str, stages: dict[str, dict]) -> None:
    """One table per policy: stage | generic p50 µs | fast p50 µs."""
    cols = [v for v in ("generic", "fast") if v in stages]
    if not cols:
        return
    order: list[str] = []
    for v in cols:
        for stage, _ in stages[v]["stages"]:
            if stage not in order:
                order.append(stage)
    print(f"  {name} stages (p50 us){''.join(f'{c:>10}' for c in cols)}")
    for stage in order:
        cells = []
        for c in cols:
            got = dict((k, v) for k, v in stages[c]["stages"]).get(stage)
            cells.append(f"{got['p50']:>10.1f}" if got else f"{'-':>10}")
        print(f"    {stage:<22}{''.join(cells)}")
    totals = "".join(f"{stage_total(stages[c]):>10.1f}" for c in cols)
    print(f"    {'total (p50s, to count)':<22}{totals}")


def stage_total(got: dict) -> float:
    """The sum of the stages' p50s (µs) up to "count": "prepare" comes after the put."""
    return sum(v["p50"] for stage, v in got["stages"] if stage != "prepare")


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; prints tables and a final JSON line."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--policies", nargs="+", default=["iqn", "dqn", "apf", "iqn+shield"],
                        choices=sorted(VESSEL_POLICY))
    parser.add_argument("-n", type=int, default=3000, help="measured round trips per variant")
    parser.add_argument("--warmup", type=int, default=300, help="round trips not measured")
    parser.add_argument("--iqn-model")
    parser.add_argument("--dqn-model")
    parser.add_argument("--before-tree", type=Path,
                        help="another source tree (e.g. a checkout of main) whose vessel is "
                        "measured as the 'before' variant")
    parser.add_argument("--variants", nargs="+", default=["fast", "generic", "before"],
                        choices=list(VARIANTS))
    parser.add_argument("--no-profile", action="store_true",
                        help="leave out the profiled runs (the stage breakdown)")
    parser.add_argument("--fleet", type=int, default=7,
                        help="vessels of the concurrent (lockstep) case; 0: leave it out")
    parser.add_argument("--fleet-policy", default="iqn", choices=sorted(VESSEL_POLICY))
    parser.add_argument("--fleet-steps", type=int, default=1000,
                        help="measured lockstep steps of the fleet case")
    parser.add_argument("--echo", metavar="ENDPOINT", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.echo:
        return echo_main(args.echo)
    variants = [v for v in args.variants if v != "before" or args.before_tree]
    import os

    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores "
          "(a shared machine: compare the variants of one run, not runs)")
    sim = SimSide()
    obs = observations(args.n + args.warmup)
    result: dict[str, object] = {"n": args.n, "load_average": round(os.getloadavg()[0], 2)}
    with tempfile.TemporaryDirectory() as tmpdir:
        tmp = Path(tmpdir)
        models = {}
        for algo in ("iqn", "dqn"):
            if any(p.removesuffix("+shield") == algo for p in args.policies + [args.fleet_policy]):
                models[algo] = resolve_model(algo, getattr(args, f"{algo}_model"), tmp)
        echo = echo_floor(sim, min(args.n, 2000), args.warmup)
        e50, e99 = pct(echo)
        floors = policy_floors(models, obs, 2000, e50 / 1e3)
        print(f"floors: bare Python Zenoh round trip p50 {e50:.3f} ms  p99 {e99:.3f} ms; "
              "in-process p50 us: " + ", ".join(f"{k} {v:.1f}" for k, v in floors.items()))
        result.update(floor_echo_rtt_p50_ms=round(e50, 4), floor_echo_rtt_p99_ms=round(e99, 4))
        result.update({f"floor_{k}_p50_us": v for k, v in floors.items()})
        print(f"{'policy':<12}{'variant':<9}{'decision p50':>13}{'p99':>8}{'rtt p50':>9}"
              f"{'p99':>8}{'in p50':>8}{'out p50':>8}  (ms)")
        for name in args.policies:
            model = models.get(name.removesuffix("+shield"))
            stages: dict[str, dict] = {}
            runs = [(v, False) for v in variants]
            if not args.no_profile:
                runs += [(v, True) for v in ("generic", "fast") if v in variants]
            for variant, profile in runs:
                run = f"bench-{variant}-{time.time_ns() % 10**9}"
                procs = start_vessels(name, variant, run, sim, model, 1, profile,
                                      args.before_tree)
                try:
                    count = args.n // 2 if profile else args.n
                    rtt, dec, leg_in, leg_out = sim.measure_detail(
                        run, obs[: count + args.warmup], args.warmup)
                    if profile:
                        got = query_stages(sim, run, 0)
                        path = "fast" if variant == "fast" else "generic"
                        if path in got:
                            stages[variant] = got[path]
                finally:
                    stop_vessels(procs)
                if profile:
                    continue
                (r50, r99), (d50, d99) = pct(rtt), pct(dec)
                print(f"{name:<12}{variant:<9}{d50:>13.3f}{d99:>8.3f}{r50:>9.3f}{r99:>8.3f}"
                      f"{np.median(leg_in):>8.3f}{np.median(leg_out):>8.3f}")
                tag = name if variant == "fast" else f"{name}_{variant}"
                result.update({
                    f"{tag}_rtt_p50_ms": round(r50, 4), f"{tag}_rtt_p99_ms": round(r99, 4),
                    f"{tag}_decision_p50_ms": round(d50, 4),
                    f"{tag}_decision_p99_ms": round(d99, 4),
                    f"{tag}_in_p50_ms": round(float(np.median(leg_in)), 4),
                    f"{tag}_out_p50_ms": round(float(np.median(leg_out)), 4),
                })
            print_stage_table(name, stages)
            for variant, got in stages.items():
                result[f"{name}_{variant}_stage_us"] = {
                    stage: v["p50"] for stage, v in got["stages"]}
        if args.fleet > 0:
            name, n_v = args.fleet_policy, args.fleet
            model = models.get(name.removesuffix("+shield"))
            fleet_obs = observations(args.fleet_steps + args.warmup, seed=1)
            other = "before" if "before" in variants else "generic"
            for variant, profile in (("fast", True), (other, False)):
                run = f"bench-fleet-{variant}-{time.time_ns() % 10**9}"
                procs = start_vessels(name, variant, run, sim, model, n_v, profile,
                                      args.before_tree)
                try:
                    step_rtt, each = sim.measure_fleet(run, n_v, fleet_obs, args.warmup)
                    per_vessel = [query_stages(sim, run, v).get("fast") for v in range(n_v)]
                finally:
                    stop_vessels(procs)
                (s50, s99), (e50, e99) = pct(step_rtt), pct(each)
                note = " (profiled)" if profile else ""
                print(f"{n_v} concurrent {name} vessels, {variant}{note} (lockstep, "
                      f"{len(step_rtt)} steps): step round trip p50 {s50:.3f} ms  p99 "
                      f"{s99:.3f} ms | per vessel p50 {e50:.3f} ms  p99 {e99:.3f} ms")
                tag = f"fleet{n_v}_{name}" + ("" if variant == "fast" else f"_{variant}")
                result.update({
                    f"{tag}_step_rtt_p50_ms": round(s50, 4),
                    f"{tag}_step_rtt_p99_ms": round(s99, 4),
                    f"{tag}_vessel_rtt_p50_ms": round(e50, 4),
                    f"{tag}_vessel_rtt_p99_ms": round(e99, 4),
                })
                got = [g for g in per_vessel if g]
                if got:  # the median over the vessels of each stage's p50
                    names = [stage for stage, _ in got[0]["stages"]]
                    med = {stage: round(float(np.median(
                        [dict((k, v) for k, v in g["stages"])[stage]["p50"] for g in got])), 2)
                        for stage in names}
                    total = round(float(np.median([stage_total(g) for g in got])), 2)
                    print(f"  per-vessel stages (p50 us, median of {len(got)} vessels): "
                          + ", ".join(f"{k} {v:.1f}" for k, v in med.items())
                          + f"; total {total:.1f}")
                    result[f"{tag}_stage_us"] = med
    sim.session.close()
    if "iqn_rtt_p50_ms" in result:
        checks = [("IQN decision p50 <= 0.12 ms", result["iqn_decision_p50_ms"], 0.12),
                  ("IQN round trip p50 <= 0.35 ms", result["iqn_rtt_p50_ms"], 0.35),
                  ("IQN round trip p99 <= 1.5 ms", result["iqn_rtt_p99_ms"], 1.5)]
        for name, limit in (("apf", 0.06), ("dqn", 0.06)):
            if f"{name}_decision_p50_ms" in result:
                checks.append((f"{name.upper()} decision p50 <= {limit} ms",
                               result[f"{name}_decision_p50_ms"], limit))
        for label, value, limit in checks:
            print(f"target {label}: {value:.3f} [{'met' if value <= limit else 'NOT met'}]")
        for algo in ("iqn", "dqn"):  # the target's own measure: "about twice the model"
            warm = result.get(f"floor_{algo}_model_p50_us")
            cool = result.get(f"floor_{algo}_model_paused_p50_us")
            decided = result.get(f"{algo}_decision_p50_ms")
            if isinstance(warm, float) and isinstance(cool, float) and \
                    isinstance(decided, float):
                us = 1e3 * decided
                print(f"{algo.upper()} decision / its model: {us / warm:.2f}x the model back "
                      f"to back ({warm:.1f} us), {us / cool:.2f}x the model after a sleep of "
                      f"one echo round trip ({cool:.1f} us)")
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
