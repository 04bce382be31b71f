"""A real multi-node Ray cluster on this host (tests/ray_nodes.py: `ray start --head` plus
worker nodes of 1 CPU, separate processes, in a loopback-only network namespace).

- a 4-seed training sweep and an evaluation split across the nodes equal the local run;
- one worker node is killed (all its processes, SIGKILL) while it trains a seed: the task
  is retried from the seed's last checkpoint, the retry is in the run's metrics, the sweep
  completes, nothing is counted twice or lost, and the result still equals the local run
  (the runs save their replay buffers, so a resume continues bit for bit);
- the head is killed mid-sweep: the command says so and exits 3; a re-run on a new
  cluster keeps the finished seeds, resumes the rest, and the result equals the local run;
- one worker node is killed while it evaluates a chunk (`asvnav evaluate --ray`): the
  chunk is retried on the other node, the command completes, its results equal the local
  run, and the retry is in its output (JSON and a notice line).

Slow (each starts a cluster: ~20 s, and trains); needs root and `ip netns` (skips
otherwise, fails with ASVNAV_TEST_NETNS=require). The figures are printed (run with -s to see them).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from ray_nodes import Cluster, Unavailable

pytestmark = pytest.mark.slow
ASVNAV = str(Path(sys.executable).parent / "asvnav")
ROOT = Path(__file__).resolve().parents[1]
CFG = {"algo": "iqn", "schedule": "1x0x0", "total_steps": 4000, "n_envs": 8,
       "learning_starts": 400, "eval_every": 1000, "eval_per_stage": 2, "buffer_size": 20000,
       "log_every": 400, "time_limit": 200, "eval_time_limit": 200,
       "target_update_freq": 400, "save_replay": True}


def _unavailable(exc: Exception) -> None:
    """Skip (a user may lack root or iproute2), except where ASVNAV_TEST_NETNS=require."""
    if os.environ.get("ASVNAV_TEST_NETNS") == "require":
        pytest.fail(f"{exc} (and ASVNAV_TEST_NETNS=require)")
    pytest.skip(str(exc))


def _sweep_file(path: Path, total_steps: int = 4000) -> Path:
    base = {**CFG, "total_steps": total_steps}
    path.write_text('name = "four"\nseeds = "1-4"\n[base]\n'
                    + "\n".join(f"{k} = {json.dumps(v)}" for k, v in base.items()) + "\n")
    return path


def _rows(run: Path) -> list[dict]:
    """The metrics lines of a run ([] before its task started)."""
    path = run / "metrics.jsonl"
    if not path.is_file():
        return []
    return [json.loads(x) for x in path.read_text().splitlines()]


def _evals(run: Path) -> list[dict]:
    """The evaluation rows without wall-clock fields."""
    return [{k: v for k, v in r.items() if k not in ("time", "eval/seconds")}
            for r in _rows(run) if "eval/success_rate" in r]


def _weights(run: Path) -> dict:
    import torch

    ck = torch.load(run / "checkpoints" / "latest.pt", weights_only=True)
    return {k: v.clone() for k, v in ck["model"].items()}


def _same_weights(a: dict, b: dict) -> bool:
    import torch

    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.fixture
def cluster(tmp_path: Path):  # noqa: ANN201
    try:
        c = Cluster(tmp_path / "cluster", workers=2, head_cpus=0)
    except Unavailable as exc:
        _unavailable(exc)
    try:
        try:
            c.start()
        except Unavailable as exc:
            _unavailable(exc)
        c.wait_nodes(3)
        yield c
    finally:
        c.stop()  # on any failure too: every process this cluster started, by id


@pytest.fixture(scope="module")
def local_sweep(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The 4-seed sweep run locally, without Ray (the reference)."""
    tmp = tmp_path_factory.mktemp("local")
    f = _sweep_file(tmp / "four.toml")
    t0 = time.perf_counter()
    r = subprocess.run([ASVNAV, "sweep", str(f), "--out", str(tmp / "out"), "--no-progress",
                        "--no-plots"], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    print(f"\nlocal sweep, 4 seeds x 4,000 steps, one process: {time.perf_counter() - t0:.1f} s")
    return tmp / "out"


def _wait_for(cond, timeout: float, what: str) -> object:  # noqa: ANN001
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = cond()
        if got:
            return got
        time.sleep(0.2)  # polling files for an event, with a deadline
    raise TimeoutError(what)


def _assert_equal_to_local(out: Path, local: Path) -> None:
    for s in range(1, 5):
        a, b = out / "base" / f"seed-{s}", local / "base" / f"seed-{s}"
        assert _evals(a) == _evals(b), f"seed {s}: evaluations differ from the local run"
        assert _same_weights(_weights(a), _weights(b)), f"seed {s}: weights differ"
        steps = [r["step"] for r in _rows(a) if "eval/success_rate" in r]
        assert steps == [1000, 2000, 3000, 4000]  # every evaluation once
    ra = json.loads((out / "results.json").read_text())["configs"]["base"]
    rb = json.loads((local / "results.json").read_text())["configs"]["base"]
    for key in ("eval_success_rate", "best_success_rate", "eval_mean_return", "steps"):
        assert ra[key] == rb[key]
    assert ra["finished"] == 4


def test_sweep_and_evaluation_on_a_cluster_survive_a_dead_worker(
        cluster: Cluster, local_sweep: Path, tmp_path: Path) -> None:
    # ---- an evaluation split across the two worker nodes equals the local run
    local_json, ray_json = tmp_path / "local.json", tmp_path / "ray.json"
    # a learned policy with a relative model path: the nodes run elsewhere (ray_nodes
    # starts them in their temp dir), the tasks in the driver's directory
    args = ["evaluate", "--scenarios", "paper:obstacles", "--limit", "100", "--policy", "iqn",
            "--model", "models/iqn.onnx", "--no-trajectories", "--seed", "5"]
    t0 = time.perf_counter()
    r = subprocess.run([ASVNAV, *args, "--workers", "1", "--out", str(local_json)],
                       capture_output=True, text=True, timeout=600, cwd=ROOT)
    t_local = time.perf_counter() - t0
    assert r.returncode == 0, r.stderr[-2000:]
    t0 = time.perf_counter()
    r = cluster.run(ASVNAV, *args, "--ray", cluster.address, "--out", str(ray_json), cwd=ROOT)
    t_ray = time.perf_counter() - t0
    assert r.returncode == 0, r.stderr[-3000:]
    assert "3 nodes, 2 CPUs" in r.stdout
    assert "5 tasks on 2 nodes" in r.stdout, r.stdout
    a, b = json.loads(local_json.read_text()), json.loads(ray_json.read_text())
    assert a["episodes"] == b["episodes"] and a["summary"] == b["summary"]
    print(f"\nevaluation, 100 episodes (5 chunks): local 1 process {t_local:.1f} s, "
          f"2 one-CPU nodes {t_ray:.1f} s (each command's start-up included)")

    # ---- the sweep on the cluster; kill the worker node that trains a seed mid-run
    f = _sweep_file(tmp_path / "four.toml")
    out = tmp_path / "out"
    log = open(tmp_path / "driver.log", "w")  # noqa: SIM115
    t0 = time.perf_counter()
    driver = cluster.popen(ASVNAV, "sweep", str(f), "--out", str(out), "--ray",
                           cluster.address, "--no-progress", "--no-plots",
                           stdout=log, stderr=subprocess.STDOUT)
    workers = cluster.nodes[1:]

    def victim() -> tuple[int, object] | None:
        """(seed, node) of a seed that has a checkpoint, is not done, and runs on a
        worker node."""
        for s in range(1, 5):
            run = out / "base" / f"seed-{s}"
            if not (run / "checkpoints" / "latest.pt").is_file():
                continue
            rows = _rows(run)
            tasks = [x for x in rows if x.get("event") == "task"]
            if not tasks or any(x.get("event") == "done" for x in rows):
                continue
            for node in workers:
                if tasks[-1]["pid"] in node.pids():
                    return s, node
        return None

    try:
        seed, node = _wait_for(victim, 300, "no seed reached a checkpoint on a worker")
        t_kill = time.perf_counter() - t0
        killed = node.kill()
        cluster.add_worker()  # a replacement node, as an autoscaler would start
        rc = driver.wait(timeout=900)
    finally:
        if driver.poll() is None:
            driver.kill()
        log.close()
    t_total = time.perf_counter() - t0
    text = (tmp_path / "driver.log").read_text()
    assert rc == 0, text[-3000:]
    run = out / "base" / f"seed-{seed}"
    tasks = [x for x in _rows(run) if x.get("event") == "task"]
    assert [t["attempt"] for t in tasks] == [1, 2], tasks
    assert tasks[1]["retry"] and tasks[1]["resume_from"] is not None
    assert tasks[1]["resume_from"] >= 1000 and tasks[1]["node"] != tasks[0]["node"]
    assert f"base/seed-{seed}: step 4,000, finished" in text and "after a retry" in text
    for s in set(range(1, 5)) - {seed}:  # the other seeds ran once
        assert [t["attempt"] for t in _rows(out / "base" / f"seed-{s}")
                if t.get("event") == "task"] == [1]
    res = json.loads((out / "results.json").read_text())["configs"]["base"]
    assert res["retries"] == 1 and "| base | 4 (4) |" in (out / "results.md").read_text()
    _assert_equal_to_local(out, local_sweep)
    print(f"sweep on 2 one-CPU worker nodes: killed node {node.name} ({len(killed)} "
          f"processes) at {t_kill:.1f} s while it trained seed {seed}; the retry resumed "
          f"from step {tasks[1]['resume_from']:,}; sweep complete after {t_total:.1f} s; "
          "all 4 seeds equal the local run (evaluations and weights)")


def test_head_lost_then_rerun_resumes(local_sweep: Path, tmp_path: Path) -> None:
    f = _sweep_file(tmp_path / "four.toml")
    out = tmp_path / "out"
    try:
        c = Cluster(tmp_path / "c1", workers=2, head_cpus=0)
    except Unavailable as exc:
        _unavailable(exc)
    try:
        try:
            c.start()
        except Unavailable as exc:
            _unavailable(exc)
        c.wait_nodes(3)
        log = open(tmp_path / "driver1.log", "w")  # noqa: SIM115
        driver = c.popen(ASVNAV, "sweep", str(f), "--out", str(out), "--ray", c.address,
                         "--no-progress", "--no-plots", stdout=log, stderr=subprocess.STDOUT)

        def one_done() -> bool:
            return any(any(r.get("event") == "done" for r in _rows(out / "base" / f"seed-{s}"))
                       for s in range(1, 5))

        try:
            _wait_for(one_done, 300, "no seed finished")
            t0 = time.perf_counter()
            c.nodes[0].kill()  # the head: GCS, its raylet, everything it started
            rc = driver.wait(timeout=120)
            t_msg = time.perf_counter() - t0
        finally:
            if driver.poll() is None:
                driver.kill()
            log.close()
    finally:
        c.stop()
    text = (tmp_path / "driver1.log").read_text()
    assert rc == 3, text[-3000:]
    assert "asvnav: error: lost the Ray head at" in text and "run the same command" in text
    finished = {s for s in range(1, 5)
                if any(r.get("event") == "done" for r in _rows(out / "base" / f"seed-{s}"))}
    assert finished and finished != {1, 2, 3, 4}, finished
    shutil.rmtree(tmp_path / "c1", ignore_errors=True)

    # ---- a new cluster, the same command: finished seeds kept, the others resumed
    c2 = Cluster(tmp_path / "c2", workers=2, head_cpus=0)
    try:
        c2.start()
        c2.wait_nodes(3)
        r = c2.run(ASVNAV, "sweep", str(f), "--out", str(out), "--ray", c2.address,
                   "--no-progress", "--no-plots", timeout=900)
    finally:
        c2.stop()
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.count("finished earlier") == len(finished)
    for s in finished:
        assert [t["attempt"] for t in _rows(out / "base" / f"seed-{s}")
                if t.get("event") == "task"] == [1]
    _assert_equal_to_local(out, local_sweep)
    print(f"\nhead killed with {len(finished)} of 4 seeds finished: the command said so and "
          f"exited 3 after {t_msg:.1f} s; the re-run kept them and resumed the rest; all 4 "
          "seeds equal the local run")


def test_sweep_without_a_shared_file_system(local_sweep: Path, tmp_path: Path) -> None:
    """Worker nodes that do not see the driver's output directory (a tmpfs of their own
    over it): the tasks send the run files back and the driver writes them."""
    out = tmp_path / "out"
    f = tmp_path / "two.toml"
    f.write_text(_sweep_file(tmp_path / "x.toml").read_text().replace('"1-4"', '"1-2"'))
    try:
        c = Cluster(tmp_path / "c", workers=2, head_cpus=0, private_dir=out)
    except Unavailable as exc:
        _unavailable(exc)
    try:
        try:
            c.start()
        except Unavailable as exc:
            _unavailable(exc)
        c.wait_nodes(3)
        r = c.run(ASVNAV, "sweep", str(f), "--out", str(out), "--ray", c.address,
                  "--no-progress", "--no-plots", timeout=900)
    finally:
        c.stop()
    assert r.returncode == 0, r.stderr[-3000:]
    for s in (1, 2):
        run, ref = out / "base" / f"seed-{s}", local_sweep / "base" / f"seed-{s}"
        for rel in ("config.json", "checkpoints/latest.pt", "checkpoints/best.pt"):
            assert (run / rel).is_file(), rel
        assert not (run / "checkpoints" / "replay.npz").exists()  # stays on the worker
        assert _evals(run) == _evals(ref)
        assert _same_weights(_weights(run), _weights(ref))
    assert "| base | 2 (2) |" in (out / "results.md").read_text()


def _running_task(node: object) -> list[int]:
    """The node's worker processes that are running an executor task (Ray titles a
    worker by what it runs: `ray::_on_node` during a task, `ray::IDLE` between tasks)."""
    busy = []
    for pid in node.pids():  # type: ignore[attr-defined]
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as fh:
                title = fh.read().split(b"\0")[0]
        except OSError:
            continue
        if title.startswith(b"ray::_on_node"):
            busy.append(pid)
    return busy


#: The driver's -v line as it takes a task's result (asvnav.cluster.RayExecutor.map).
TAKEN = re.compile(r"task (\d+) of call \d+: result taken from attempt \S+ on node (\w+), "
                   r"pid (\d+)")


def _delivered_and_busy(log: Path, node: object) -> tuple[str, list[int]] | None:
    """(the node's id, its workers running a task) once the driver holds a result that the
    node gave, and the node runs another task; else None."""
    pids = set(node.pids())  # type: ignore[attr-defined]
    taken = [m.group(2) for m in TAKEN.finditer(log.read_text(errors="replace"))
             if int(m.group(3)) in pids]
    busy = _running_task(node)
    return (taken[0], busy) if taken and busy else None


def test_evaluation_survives_a_dead_worker(cluster: Cluster, tmp_path: Path) -> None:
    local_json, ray_json = tmp_path / "local.json", tmp_path / "ray.json"
    args = ["evaluate", "--scenarios", "paper:obstacles", "--limit", "500", "--policy",
            "iqn", "--model", "models/iqn.onnx", "--no-trajectories", "--seed", "5",
            "--no-progress"]
    t0 = time.perf_counter()
    r = subprocess.run([ASVNAV, *args, "--workers", "1", "--out", str(local_json)],
                       capture_output=True, text=True, timeout=600, cwd=ROOT)
    t_local = time.perf_counter() - t0
    assert r.returncode == 0, r.stderr[-2000:]
    log = open(tmp_path / "driver.log", "w")  # noqa: SIM115
    t0 = time.perf_counter()
    driver = cluster.popen(ASVNAV, *args, "-v", "--ray", cluster.address, "--out", str(ray_json),
                           stdout=log, stderr=subprocess.STDOUT, cwd=ROOT)
    victim = cluster.nodes[1]
    try:
        # once the driver holds a chunk's result from it (which must not be run again),
        # and it runs another chunk
        dead, busy = _wait_for(lambda: _delivered_and_busy(tmp_path / "driver.log", victim),
                               300, "the worker node never ran a chunk after its first")
        t_kill = time.perf_counter() - t0
        assert driver.poll() is None, "the evaluation ended before the kill"
        killed = victim.kill()  # every process of the node, SIGKILL, mid-chunk
        rc = driver.wait(timeout=600)
    finally:
        if driver.poll() is None:
            driver.kill()
        log.close()
    t_ray = time.perf_counter() - t0
    text = (tmp_path / "driver.log").read_text()
    assert rc == 0, text[-3000:]
    a, b = json.loads(local_json.read_text()), json.loads(ray_json.read_text())
    # nothing lost, nothing counted twice: every episode once, as in the local run
    assert [e["index"] for e in b["episodes"]] == list(range(500))
    assert a["episodes"] == b["episodes"] and a["summary"] == b["summary"]
    ray = b["ray"]
    assert ray["address"] == cluster.address and ray["tasks"] == 25  # one result per chunk
    assert ray["retries"], text[-3000:]
    # a start is on record once its task line reached the ledger; a kill as the chunk
    # began leaves none, and Ray's own count (ray_attempt) still makes it a retry
    unnoted = 0
    for retry in ray["retries"]:
        starts, last = retry["starts"], retry["starts"][-1]
        assert last["attempt"] == retry["attempts"] >= 2 and last["retry"]
        assert last["ray_attempt"] == retry["attempts"] - 1  # Ray counted every attempt
        assert last["pid"] not in killed and retry["chunk"]["seed"] == 5
        assert all(s["pid"] in killed and s["node"] != last["node"] for s in starts[:-1])
        numbers = [s["attempt"] for s in starts]
        assert numbers == sorted(set(numbers))  # each attempt once
        unnoted += retry["attempts"] - len(starts)
    # the chunks killed mid-run are among them: their starts on record, or not on record
    missing = [p for p in busy if not any(s["pid"] == p for rt in ray["retries"]
                                          for s in rt["starts"])]
    assert len(missing) <= unnoted, (busy, ray["retries"])
    chunks = sorted(rt["chunk"]["chunk"] for rt in ray["retries"])
    # the results the driver took from the killed node (before the kill) are kept: none of
    # those chunks ran again; every retry's earlier starts were there, its result not
    taken = [int(m.group(1)) for m in TAKEN.finditer(text) if m.group(2) == dead]
    before = ray["tasks_per_node"][dead]
    assert len(taken) == before and not set(taken) & {rt["task"] for rt in ray["retries"]}
    assert all(s["node"] == dead for rt in ray["retries"] for s in rt["starts"][:-1])
    assert all(rt["starts"][-1]["node"] != dead for rt in ray["retries"])
    assert text.count("was retried:") == len(chunks)
    assert "Ray: 25 tasks on " in text and f"{len(chunks)} retried" in text
    print(f"\nevaluation, 500 episodes (25 chunks): local 1 process {t_local:.1f} s; on 2 "
          f"one-CPU nodes, node {victim.name} killed ({len(killed)} processes) at "
          f"{t_kill:.1f} s while it ran a chunk, after {before} chunks of its own; chunk(s) "
          f"{chunks} retried on the other node ({unnoted} attempt(s) killed before noting "
          f"their start); complete after {t_ray:.1f} s, equal to the "
          "local run")
