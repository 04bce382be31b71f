"""What mutual TLS and access control cost: obs -> action round trip, plain TCP vs secured.

    python benchmarks/secure_roundtrip.py [-n 2000] [--policy apf] [--rounds 2]

This process plays the bridge; one `asvnav vessel` subprocess answers. Plain: a peer on
tcp/127.0.0.1 and a vessel connecting to it, as in benchmarks/vessel_roundtrip.py. Secured:
a fleet made with `asvnav fleet keys` in a temporary folder, this process with the bridge's
config (router, TLS only, mutual TLS, the fleet's ACL) and the vessel with vessel 0's. The
two are measured in alternation (`--rounds` times each, same observations) so that the load
of a shared machine falls on both; the ratio secured/plain of the medians is printed, and
the last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parent))
from vessel_roundtrip import SimSide, free_port, observations  # noqa: E402

from asvnav import protocol as P  # noqa: E402
from asvnav.zenoh_session import build_config  # noqa: E402


class Side(SimSide):
    """SimSide with a given Zenoh config and endpoint."""

    def __init__(self, config: zenoh.Config, endpoint: str) -> None:  # noqa: D107
        self.endpoint = endpoint
        self.session = zenoh.open(config)
        self._event = threading.Event()
        self._last = None
        self._alive: set[str] = set()
        self._alive_cv = threading.Condition()
        self._sub = self.session.declare_subscriber("asvnav/*/vessel/*/action", self._on_action)
        self._live = self.session.liveliness().declare_subscriber(
            "asvnav/*/vessel/*/alive", self._on_alive, history=True)


def one(kind: str, fleet: Path, policy: str, obs: np.ndarray, warmup: int) -> np.ndarray:
    """Round trips (ms) [n] of one vessel process, plain ("tcp") or secured ("tls")."""
    endpoint = f"{kind}/127.0.0.1:{free_port()}"
    run = f"sec-bench-{kind}-{time.time_ns() % 10**9}"
    cmd = [sys.executable, "-m", "asvnav", "vessel", "--id", "0", "--run", run,
           "--policy", policy, "--connect", endpoint]
    if kind == "tls":
        config = build_config(fleet / "bridge" / "zenoh.json5", listen=[endpoint])
        cmd += ["--zenoh-config", str(fleet / "vessel-0" / "zenoh.json5")]
    else:
        config = build_config(mode="peer", listen=[endpoint])
    side = Side(config, endpoint)
    proc = subprocess.Popen(cmd)
    try:
        if not side.wait_alive(P.alive_key(run, 0), 60.0):
            raise RuntimeError(f"{kind} vessel did not come up")
        rtt, _ = side.measure(run, obs, warmup)
    finally:
        proc.terminate()
        proc.wait(10)
        side.session.close()
    return rtt


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; prints a table and a final JSON line."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("-n", type=int, default=2000, help="measured round trips per round")
    parser.add_argument("--warmup", type=int, default=200, help="round trips not measured")
    parser.add_argument("--rounds", type=int, default=2, help="alternations plain/secured")
    parser.add_argument("--policy", default="apf", help="the vessel's policy (default apf)")
    args = parser.parse_args(argv)

    from asvnav.fleet import keys

    obs = observations(args.n + args.warmup)
    res: dict[str, list[np.ndarray]] = {"tcp": [], "tls": []}
    with tempfile.TemporaryDirectory() as tmpdir:
        fleet = Path(tmpdir) / "fleet"
        keys.init_fleet(fleet, vessels=1)
        keys.issue(fleet, "bridge")
        keys.issue(fleet, "vessel", 0)
        for _ in range(args.rounds):
            for kind in ("tcp", "tls"):
                res[kind].append(one(kind, fleet, args.policy, obs, args.warmup))
    out: dict[str, float | int] = {"n": args.n * args.rounds, "policy": args.policy}
    for kind in ("tcp", "tls"):
        rtt = np.concatenate(res[kind])
        p50, p99 = np.percentile(rtt, [50, 99])
        name = "plain tcp" if kind == "tcp" else "mTLS+ACL "
        print(f"{name} round trip p50 {p50:.3f} ms  p99 {p99:.3f} ms  max {rtt.max():.3f} ms")
        out[f"{kind}_rtt_p50_ms"] = round(float(p50), 4)
        out[f"{kind}_rtt_p99_ms"] = round(float(p99), 4)
    out["ratio_p50"] = round(out["tls_rtt_p50_ms"] / out["tcp_rtt_p50_ms"], 3)
    out["ratio_p99"] = round(out["tls_rtt_p99_ms"] / out["tcp_rtt_p99_ms"], 3)
    print(f"secured / plain: p50 x{out['ratio_p50']}, p99 x{out['ratio_p99']}")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
