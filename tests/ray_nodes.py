"""A real multi-node Ray cluster on one host, for the tests and benchmarks/sweep_scaling.py.

Every node is its own `ray start ... --block` process (head, then workers with
`--num-cpus 1`), each in its own process group, all inside a fresh network namespace that
has only a loopback interface: Ray binds its services to the host's network address
otherwise, and this keeps all its traffic on 127.0.0.1 of that namespace. Commands that
talk to the cluster (the `asvnav` driver) run in the same namespace (`Cluster.run`).

Token authentication is on, with a token made for the cluster in its temporary directory
(nothing in the user's home). `stop()` ends exactly the processes this object started
(their process groups and descendants, by id), never `ray stop`, which ends every Ray
process of the machine. Needs root and `ip netns`; `Unavailable` says why otherwise.
"""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

BIN = Path(sys.executable).parent


class Unavailable(RuntimeError):
    """A cluster cannot be started here (no root, no ip netns, no ray)."""


def _children(pid: int) -> list[int]:
    """All descendants of pid (from /proc)."""
    parent: dict[int, int] = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as fh:
                    fields = fh.read().rsplit(")", 1)[1].split()
                parent[int(d)] = int(fields[1])
            except (OSError, IndexError, ValueError):
                continue
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        kids = [c for c, pp in parent.items() if pp == p]
        out += kids
        todo += kids
    return out


class Node:
    """One `ray start --block` process and what it spawned."""

    def __init__(self, name: str, proc: subprocess.Popen, log: Path) -> None:
        self.name, self.proc, self.log = name, proc, log

    def pids(self) -> list[int]:
        """The node's processes: the ray start process and its descendants."""
        return [self.proc.pid, *_children(self.proc.pid)]

    def kill(self, sig: int = signal.SIGKILL) -> list[int]:
        """Signal every process of the node (by id); returns the pids signalled."""
        pids = self.pids()
        for pid in pids:
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass
        return pids

    def wait_started(self, deadline: float) -> None:
        while time.monotonic() < deadline:
            text = self.log.read_text(errors="replace") if self.log.exists() else ""
            if "Ray runtime started" in text:
                return
            if self.proc.poll() is not None:
                raise RuntimeError(f"ray node {self.name} exited:\n{text[-3000:]}")
            time.sleep(0.2)  # polling a log file for an event, with a deadline
        raise TimeoutError(f"ray node {self.name} did not start in time:\n"
                           f"{self.log.read_text(errors='replace')[-3000:]}")


class Cluster:
    """Head (0 CPUs unless head_cpus) + `workers` nodes of 1 CPU each, in a netns."""

    def __init__(self, tmp: Path, workers: int = 2, head_cpus: int = 0,
                 port: int = 46379, private_dir: Path | None = None) -> None:
        if os.geteuid() != 0 or shutil.which("ip") is None:
            raise Unavailable("needs root and ip netns")
        if not (BIN / "ray").exists():  # a declared extra: a broken install fails, not skips
            raise RuntimeError(f"no {BIN / 'ray'}: the test install is pip install -e '.[all]'")
        self.tmp = Path(tmp)
        self.tmp.mkdir(parents=True, exist_ok=True)
        self.ns = f"asvray{uuid.uuid4().hex[:6]}"
        self.port = port
        self.address = f"127.0.0.1:{port}"
        self.n_workers, self.head_cpus = workers, head_cpus
        #: worker nodes see an empty tmpfs of their own at this path (a mount namespace
        #: each): nodes that share no file system with the driver there
        self.private_dir = private_dir
        self.nodes: list[Node] = []
        token = self.tmp / "ray-token"
        token.write_text(secrets.token_hex(32))
        token.chmod(0o600)
        self.env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0", "RAY_AUTH_MODE": "token",
                    "RAY_AUTH_TOKEN_PATH": str(token),
                    # find a dead node in ~3 s instead of ~30 s
                    "RAY_health_check_period_ms": "1000",
                    "RAY_health_check_timeout_ms": "1000",
                    "RAY_health_check_failure_threshold": "3",
                    "RAY_gcs_rpc_server_reconnect_timeout_s": "10",
                    "PATH": f"{BIN}:{os.environ.get('PATH', '')}"}
        self.env.pop("RAY_ADDRESS", None)
        self._netns = False
        # Ray's sockets live under its temp dir: AF_UNIX paths must stay under 108 bytes
        self.ray_tmp = Path(tempfile.mkdtemp(prefix="asvray-", dir="/tmp"))

    # ------------------------------------------------------------------ lifecycle
    def start(self, timeout: float = 120.0) -> Cluster:
        r = subprocess.run(["ip", "netns", "add", self.ns], capture_output=True, text=True)
        if r.returncode != 0:
            raise Unavailable(f"ip netns add: {r.stderr.strip()}")
        self._netns = True
        subprocess.run(["ip", "-n", self.ns, "link", "set", "lo", "up"], check=True)
        deadline = time.monotonic() + timeout
        self.nodes.append(self._start_node("head", ["--head", f"--port={self.port}",
                                                    f"--num-cpus={self.head_cpus}",
                                                    "--include-dashboard=false"]))
        self.nodes[0].wait_started(deadline)
        for _ in range(self.n_workers):
            self.add_worker(deadline)
        return self

    def add_worker(self, deadline: float | None = None) -> Node:
        """Start one more 1-CPU worker node and wait until it has joined."""
        deadline = deadline or time.monotonic() + 120
        n = len(self.nodes)
        node = self._start_node(f"worker{n}", [f"--address={self.address}", "--num-cpus=1"],
                                private=self.private_dir)
        self.nodes.append(node)
        node.wait_started(deadline)
        return node

    def _start_node(self, name: str, args: list[str], private: Path | None = None) -> Node:
        log = self.tmp / f"{name}.log"
        fh = open(log, "w")  # noqa: SIM115 (the child holds it)
        wrap: list[str] = []
        if private is not None:
            Path(private).mkdir(parents=True, exist_ok=True)
            wrap = ["unshare", "--mount", "--propagation", "private", "sh", "-c",
                    'mount -t tmpfs asvnav-private "$0" && exec "$@"', str(private)]
        proc = subprocess.Popen(
            ["ip", "netns", "exec", self.ns, *wrap, str(BIN / "ray"), "start", *args,
             "--block", "--disable-usage-stats", f"--temp-dir={self.ray_tmp}"],
            stdout=fh, stderr=subprocess.STDOUT, env=self.env, start_new_session=True,
            cwd=self.ray_tmp)  # not the driver's directory: relative paths must be mapped
        fh.close()
        return Node(name, proc, log)

    def stop(self) -> None:
        """End every process this cluster started (by id) and remove the namespace."""
        for node in reversed(self.nodes):
            node.kill(signal.SIGTERM)
        deadline = time.monotonic() + 5
        for node in self.nodes:
            try:
                node.proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        for node in self.nodes:  # whatever is left, and orphans reparented elsewhere
            node.kill(signal.SIGKILL)
            try:
                node.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                pass
        self._kill_namespace_leftovers()
        if self._netns:
            subprocess.run(["ip", "netns", "del", self.ns], capture_output=True)
            self._netns = False
        shutil.rmtree(self.ray_tmp, ignore_errors=True)

    def _kill_namespace_leftovers(self) -> None:
        r = subprocess.run(["ip", "netns", "pids", self.ns], capture_output=True, text=True)
        for tok in r.stdout.split():
            try:
                os.kill(int(tok), signal.SIGKILL)
            except (ValueError, ProcessLookupError):
                pass

    def __enter__(self) -> Cluster:
        try:
            return self.start()
        except BaseException:
            self.stop()
            raise

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ using it
    def command(self, *cmd: str) -> list[str]:
        """cmd run inside the cluster's namespace."""
        return ["ip", "netns", "exec", self.ns, *cmd]

    def run(self, *cmd: str, timeout: float = 600, **kw: object) -> subprocess.CompletedProcess:
        """Run cmd in the namespace (env: the cluster's), capturing its output."""
        return subprocess.run(self.command(*cmd), capture_output=True, text=True,
                              env=self.env, timeout=timeout, **kw)  # type: ignore[call-overload]

    def popen(self, *cmd: str, **kw: object) -> subprocess.Popen:
        """Start cmd in the namespace (env: the cluster's)."""
        return subprocess.Popen(self.command(*cmd), env=self.env, **kw)  # type: ignore[call-overload]

    def wait_nodes(self, n: int, timeout: float = 60) -> None:
        """Until the cluster reports n alive nodes."""
        code = ("import ray,sys,time\nray.init(address=sys.argv[1],log_to_driver=False)\n"
                "d=time.monotonic()+float(sys.argv[3])\n"
                "while sum(x['Alive'] for x in ray.nodes())!=int(sys.argv[2]):\n"
                "    assert time.monotonic()<d, ray.nodes()\n    time.sleep(0.3)\n")
        r = self.run(sys.executable, "-c", code, self.address, str(n), str(timeout),
                     timeout=timeout + 30)
        if r.returncode != 0:
            raise RuntimeError(f"cluster did not reach {n} nodes: {r.stderr[-2000:]}")
