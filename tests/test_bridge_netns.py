"""Bridge and vessels on different "hosts": Linux network namespaces joined by veth pairs.

Needs root and `ip netns`; skips (saying why) where namespaces cannot be created.

Topologies (each host is a namespace; hosts on different links have no route to each other,
so all traffic crosses the rendezvous host):

The vessels start first, before anything listens on host A: client-mode vessels keep trying
to reach their router (--connect-timeout) and join once it is up.

- bridge-router: host A runs the bridge in router mode (the rendezvous); host B runs vessels
  0 and 1 in client mode, host C vessel 2 in peer mode, both connecting to A;
- separate-router: host A runs a plain Python Zenoh session in router mode (no zenohd); the
  bridge on host B connects to it in client mode, the vessels on host C in peer and client
  mode.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
import uuid

import pytest

from asvnav.policies.base import make_policy
from asvnav.policies.evaluate import rollout
from asvnav.sim.files import load_scenario
from asvnav.sim_bridge.processes import VesselFleet, vessel_command

pytestmark = pytest.mark.netns
PY = sys.executable
SPEC = "paper:obstacles:2"  # 3 vessels
PORT = 7447

ROUTER_SRC = """
import json, signal, sys, time, zenoh
c = zenoh.Config()
c.insert_json5("mode", '"router"')
c.insert_json5("listen/endpoints", json.dumps([sys.argv[1]]))
c.insert_json5("scouting/multicast/enabled", "false")
s = zenoh.open(c)
signal.signal(signal.SIGTERM, lambda *a: sys.exit(0))
print("router up", flush=True)
while True:
    time.sleep(1)
"""


def sh(*cmd: str) -> subprocess.CompletedProcess:
    return subprocess.run(list(cmd), capture_output=True, text=True, timeout=20)


class Hosts:
    """Namespaces a, b, c; a<->b on 10.<n>.1.0/24 and a<->c on 10.<n>.2.0/24."""

    def __init__(self) -> None:
        tag = uuid.uuid4().hex[:5]
        self.ns = {h: f"asv{tag}{h}" for h in "abc"}
        self.net = 100 + os.getpid() % 100
        self.ip = {"a1": f"10.{self.net}.1.1", "b": f"10.{self.net}.1.2",
                   "a2": f"10.{self.net}.2.1", "c": f"10.{self.net}.2.2"}
        self.created: list[str] = []

    def up(self) -> None:
        a, b, c = (self.ns[h] for h in "abc")
        for ns in (a, b, c):
            r = sh("ip", "netns", "add", ns)
            if r.returncode != 0:
                raise OSError(f"ip netns add {ns}: {r.stderr.strip()}")
            self.created.append(ns)
            self._ok("ip", "-n", ns, "link", "set", "lo", "up")
        for far, sub, a_ip, far_ip in ((b, 1, self.ip["a1"], self.ip["b"]),
                                       (c, 2, self.ip["a2"], self.ip["c"])):
            va, vf = f"{a[-6:]}a{sub}", f"{a[-6:]}f{sub}"
            self._ok("ip", "link", "add", va, "netns", a, "type", "veth", "peer", "name", vf,
                     "netns", far)
            self._ok("ip", "-n", a, "addr", "add", f"{a_ip}/24", "dev", va)
            self._ok("ip", "-n", far, "addr", "add", f"{far_ip}/24", "dev", vf)
            self._ok("ip", "-n", a, "link", "set", va, "up")
            self._ok("ip", "-n", far, "link", "set", vf, "up")

    def _ok(self, *cmd: str) -> None:
        r = sh(*cmd)
        if r.returncode != 0:
            raise OSError(f"{' '.join(cmd)}: {r.stderr.strip()}")

    def exec(self, host: str, argv: list[str]) -> list[str]:
        return ["ip", "netns", "exec", self.ns[host], *argv]

    def down(self) -> None:
        for ns in self.created:
            sh("ip", "netns", "del", ns)


def _cannot(reason: str) -> None:
    """Skip (a user may lack root or iproute2), except where ASVNAV_TEST_NETNS=require: CI
    runs as root and sets it, so that there these tests run or fail, never skip."""
    if os.environ.get("ASVNAV_TEST_NETNS") == "require":
        pytest.fail(f"{reason} (and ASVNAV_TEST_NETNS=require)")
    pytest.skip(reason)


@pytest.fixture
def hosts():
    if shutil.which("ip") is None:
        _cannot("the `ip` tool (iproute2) is not installed")
    if os.geteuid() != 0:
        _cannot("network namespaces need root")
    h = Hosts()
    try:
        h.up()
    except OSError as exc:
        h.down()
        _cannot(f"cannot create network namespaces here: {exc}")
    try:
        yield h
    finally:
        h.down()


def reachable(hosts: Hosts, host: str, ip: str) -> bool:
    """Whether `ip` answers at the IP level from `host` (a refused TCP connect counts)."""
    probe = ("import socket,sys\n"
             "s=socket.socket(); s.settimeout(2)\n"
             "try: s.connect((sys.argv[1], 9))\n"
             "except ConnectionRefusedError: sys.exit(0)\n"
             "except OSError: sys.exit(3)\n"
             "sys.exit(0)\n")
    r = subprocess.run(hosts.exec(host, [PY, "-c", probe, ip]), timeout=20)
    assert r.returncode in (0, 3)
    return r.returncode == 0


def wait_listening(hosts: Hosts, host: str, port: int, timeout: float = 20.0) -> None:
    probe = ("import socket,sys,time\n"
             "end=time.time()+float(sys.argv[2])\n"
             "while time.time()<end:\n"
             " s=socket.socket()\n"
             " if s.connect_ex(('127.0.0.1',int(sys.argv[1])))==0: sys.exit(0)\n"
             " time.sleep(0.05)\n"
             "sys.exit(1)\n")
    r = subprocess.run(hosts.exec(host, [PY, "-c", probe, str(port), str(timeout)]),
                       timeout=timeout + 10)
    assert r.returncode == 0, f"nothing listens on port {port} in host {host}"


def wait_in_log(fleet: VesselFleet, name: str, text: str, timeout: float = 30.0) -> None:
    """Poll child `name`'s log until it contains `text` (or it exits, or `timeout`)."""
    end = time.monotonic() + timeout
    while text not in fleet.log_tail(name, 50):
        assert fleet.procs[name].poll() is None, fleet.log_tail(name, 20)
        assert time.monotonic() < end, f"{name} never logged {text!r}: {fleet.log_tail(name)}"
        time.sleep(0.1)


def bridge_argv(run: str, out, *zenoh_args: str) -> list[str]:
    return [PY, "-m", "asvnav", "sim", "run", "--scenario", SPEC, "--run", run, "--out",
            str(out), "--json", "--start-timeout", "40", "--no-multicast-scouting",
            *zenoh_args]


def record_of(fleet: VesselFleet, name: str) -> dict:
    text = (fleet.log_dir / f"{name}.log").read_text()
    lines = [ln for ln in text.splitlines() if ln.startswith("{")]
    assert lines, text[-3000:]
    return json.loads(lines[-1])


@pytest.mark.parametrize("topology", ["bridge-router", "separate-router"])
def test_three_hosts(hosts, tmp_path, topology):
    # b and c cannot reach each other (no route): everything must go through a
    assert reachable(hosts, "b", hosts.ip["c"]) is False
    assert reachable(hosts, "b", hosts.ip["a1"]) is True
    run = f"netns-{topology}"
    out = tmp_path / "run.mcap"
    a1, a2 = (f"tcp/{hosts.ip[k]}:{PORT}" for k in ("a1", "a2"))
    if topology == "bridge-router":
        vessels = [("b", 0, "client", a1), ("b", 1, "client", a1), ("c", 2, "peer", a2)]
    else:
        vessels = [("c", 0, "peer", a2), ("c", 1, "client", a2), ("c", 2, "peer", a2)]
    with VesselFleet(tmp_path / "logs") as fleet:
        # start in any order: the vessels first, with nothing to connect to yet; the
        # client-mode ones keep trying (--connect-timeout) until the router is up
        for host, vid, mode, ep in vessels:
            fleet.start(f"vessel{vid}", hosts.exec(host, vessel_command(
                vid, run, "apf", [ep], extra=("--mode", mode))))
        client = f"vessel{next(v for _, v, m, _ in vessels if m == 'client')}"
        wait_in_log(fleet, client, "cannot reach the Zenoh router yet")
        assert not fleet.dead(), {n: fleet.log_tail(n) for n in fleet.dead()}
        if topology == "bridge-router":
            fleet.start("bridge", hosts.exec("a", bridge_argv(
                run, out, "--zenoh-mode", "router", "--listen", f"tcp/0.0.0.0:{PORT}")))
        else:
            fleet.start("router", hosts.exec("a", [PY, "-c", ROUTER_SRC,
                                                   f"tcp/0.0.0.0:{PORT}"]))
            wait_listening(hosts, "a", PORT)
            fleet.start("bridge", hosts.exec("b", bridge_argv(
                run, out, "--zenoh-mode", "client", "--connect", a1)))
        try:
            rc = fleet.procs["bridge"].wait(60)
        except subprocess.TimeoutExpired:
            raise AssertionError(fleet.log_tail("bridge", 40)) from None
        assert rc == 0, fleet.log_tail("bridge", 40)
        got = record_of(fleet, "bridge")
    want = rollout([load_scenario(SPEC)], make_policy("apf"))[0]
    want["index"] = 2
    from asvnav.sim_bridge.replay import read_run

    log = read_run(out)
    fallbacks = [e for e in log.events if e["type"] == "fallback"]
    assert not fallbacks, fallbacks
    assert {s for a in log.actions.values() for s in a["source"]} == {"vessel"}
    assert got == want
