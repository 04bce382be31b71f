"""The secured three-host layout of docs/security.md on Linux network namespaces.

Host A runs the bridge as the router with the fleet's bridge config (mutual TLS, access
control), host B vessels 0 and 1 (client), host C vessel 2 (peer); B and C have no route to
each other. Needs root and `ip netns` (skips otherwise, like tests/test_bridge_netns.py).
"""

from __future__ import annotations

import json
import subprocess

import pytest
from test_bridge_netns import (
    PY,
    SPEC,
    hosts,  # noqa: F401 - the fixture
    reachable,
    record_of,
    wait_listening,
)

from asvnav.fleet import keys
from asvnav.policies.base import make_policy
from asvnav.policies.evaluate import rollout
from asvnav.sim.files import load_scenario
from asvnav.sim_bridge.processes import VesselFleet
from asvnav.sim_bridge.replay import read_run

pytestmark = pytest.mark.netns
PORT = 7447


def test_three_hosts_secured(hosts, tmp_path):  # noqa: F811
    assert reachable(hosts, "b", hosts.ip["c"]) is False
    a1, a2 = (f"tls/{hosts.ip[k]}:{PORT}" for k in ("a1", "a2"))
    fleet_dir = tmp_path / "fleet"
    keys.init_fleet(fleet_dir, vessels=3)
    keys.issue(fleet_dir, "bridge", hosts=[hosts.ip["a1"], hosts.ip["a2"]],
               listen=[f"tls/0.0.0.0:{PORT}"])
    placement = [("b", 0, "client", a1), ("b", 1, "client", a1), ("c", 2, "peer", a2)]
    for _, vid, mode, ep in placement:
        keys.issue(fleet_dir, "vessel", vid, mode=mode, connect=[ep])
    run = "netns-secure"
    out = tmp_path / "run.mcap"
    with VesselFleet(tmp_path / "logs") as fleet:
        fleet.start("bridge", hosts.exec("a", [
            PY, "-m", "asvnav", "sim", "run", "--scenario", SPEC, "--run", run, "--out",
            str(out), "--json", "--start-timeout", "40",
            "--zenoh-config", str(fleet_dir / "bridge" / "zenoh.json5")]))
        wait_listening(hosts, "a", PORT)
        # a node on host B without a certificate (plain TCP, or TLS trusting the fleet's
        # CA but presenting none) is refused
        probe = ("import json, sys, zenoh\n"
                 "from asvnav.zenoh_session import build_config\n"
                 "refused = 0\n"
                 "for ep in sys.argv[1:3]:\n"
                 "    c = build_config(mode='client', connect=[ep])\n"
                 "    c.insert_json5('transport/link/tls/root_ca_certificate',"
                 " json.dumps(sys.argv[3]))\n"
                 "    try:\n"
                 "        zenoh.open(c).close()\n"
                 "    except zenoh.ZError:\n"
                 "        refused += 1\n"
                 "sys.exit(7 if refused == 2 else 1)\n")
        r = subprocess.run(hosts.exec("b", [PY, "-c", probe, a1.replace("tls/", "tcp/"), a1,
                                            str(fleet_dir / "ca" / "ca.pem")]), timeout=60)
        assert r.returncode == 7
        for host, vid, _, _ in placement:
            fleet.start(f"vessel{vid}", hosts.exec(host, [
                PY, "-m", "asvnav", "vessel", "--id", str(vid), "--run", run,
                "--policy", "apf", "--zenoh-config",
                str(fleet_dir / f"vessel-{vid}" / "zenoh.json5")]))
        try:
            rc = fleet.procs["bridge"].wait(90)
        except subprocess.TimeoutExpired:
            raise AssertionError(fleet.log_tail("bridge", 40)) from None
        assert rc == 0, fleet.log_tail("bridge", 40)
        got = record_of(fleet, "bridge")
    want = rollout([load_scenario(SPEC)], make_policy("apf"))[0]
    want["index"] = 2
    log = read_run(out)
    assert not [e for e in log.events if e["type"] == "fallback"]
    assert {s for a in log.actions.values() for s in a["source"]} == {"vessel"}
    assert got == want
    from mcap.reader import make_reader

    with open(out, "rb") as fh:
        meta = {m.name: m.metadata for m in make_reader(fh).iter_metadata()}
    z = json.loads(meta["config"]["zenoh"])
    assert z["tls"] and z["mtls"] and z["access_control"]
    assert z["listen"] == [f"tls/0.0.0.0:{PORT}"]
