"""Evaluation-sweep throughput on a real Ray cluster on this host: 1 node vs 2 nodes of
1 CPU each, against the local run, all in the same benchmark run; and Ray's per-task
overhead.

The work: `asvnav.policies.evaluate.evaluate` of one policy (default apf) on the paper's
two evaluation sets (500 + 500 scenarios = 1,000 episodes, the "1,000-episode evaluation"),
cut into chunks of 20 scenarios, i.e. 50 work units. Measured:

1. local: the same call in this process, one core (`workers=1`), after a warm-up chunk;
2. a cluster (tests/ray_nodes.py: `ray start --head --num-cpus 0` plus worker nodes of
   `--num-cpus 1`, separate processes in a loopback-only network namespace) with 1 worker
   node, then with 2: a driver in the namespace runs one warm-up task per node (worker
   start-up, imports, compiled-kernel cache: reported as cold start), then the timed
   evaluation with the Ray executor (50 tasks), then 200 empty tasks one after another
   (a task's round trip).

Per-task overhead = (1-node Ray wall - the time the tasks' work took inside the tasks) /
tasks: what a task costs beyond its work (scheduling, argument and result transfer, the
driver's bookkeeping), measured in the same runs, so that the machine's load moves both
terms alike. It is given in ms, as a fraction of one 20-episode task, and as a fraction
of a 1,000-episode evaluation's local time (the target: <= 5 %). (1-node wall - local
wall) / tasks is printed too; on a loaded machine it is mostly noise.) Each setting is
timed `--repeat` times and the best is kept. The results of every run are checked
identical to the local one.

The machine is shared (2 cores, other engineers' tests, a training run): the 2-node
speedup is bounded by the free share of the second core at the time; `load` in the output
is the 1-minute load average before each phase.

    python benchmarks/sweep_scaling.py [--episodes 1000] [--policy apf] [--json]

Needs root and `ip netns` (the cluster's namespace) and the `cluster` extra. Ends with ONE
JSON line.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))


def _scenarios(episodes: int) -> list:
    from asvnav.sim.files import load_scenarios

    both = load_scenarios("paper:obstacles") + load_scenarios("paper:no-obstacles")
    return (both * (episodes // len(both) + 1))[:episodes]


def _digest(records: list) -> str:
    return hashlib.sha256(json.dumps(records).encode()).hexdigest()[:16]


def _noop(x: int) -> int:
    return x


def _timed(fn, job):  # noqa: ANN001, ANN202
    """(seconds fn(job) took inside the task, fn(job))."""
    t0 = time.perf_counter()
    out = fn(job)
    return time.perf_counter() - t0, out


def driver(address: str, episodes: int, policy: str, repeat: int) -> dict:
    """Inside the cluster's namespace: warm up, time the evaluation (best of `repeat`;
    the work inside the tasks timed too) and empty tasks."""
    import functools

    import ray

    from asvnav.cluster import RayExecutor
    from asvnav.policies.evaluate import CHUNK, PolicySpec, evaluate

    ray.init(address=address, log_to_driver=False)
    nodes = [n for n in ray.nodes() if n["Alive"] and n["Resources"].get("CPU", 0) > 0]
    scenarios = _scenarios(episodes)
    spec = PolicySpec(policy)
    ex = RayExecutor()
    t0 = time.perf_counter()  # cold start: one task per node (start-up, imports, kernels)
    evaluate(scenarios[: CHUNK * len(nodes)], spec, seed=0, keep_trajectories=False,
             executor=ex.map)
    cold = time.perf_counter() - t0
    in_task: list[float] = []

    def timed_map(fn, jobs, on_done=None):  # noqa: ANN001, ANN202
        out = ex.map(functools.partial(_timed, fn), jobs, on_done)
        in_task.append(sum(t for t, _ in out))
        return [r for _, r in out]

    walls = []
    for _ in range(repeat):
        ex.tasks_per_node.clear()
        t0 = time.perf_counter()
        records = evaluate(scenarios, spec, seed=0, keep_trajectories=False,
                           executor=timed_map)
        walls.append(time.perf_counter() - t0)
    best = min(range(repeat), key=lambda i: walls[i])
    wall, work = walls[best], in_task[best]
    per_node = dict(ex.tasks_per_node)
    remote = ray.remote(num_cpus=1)(_noop)
    ray.get(remote.remote(0))
    t0 = time.perf_counter()
    for i in range(200):
        ray.get(remote.remote(i))
    noop_ms = (time.perf_counter() - t0) / 200 * 1e3
    ray.shutdown()
    return {"nodes": len(nodes), "cold_start_s": cold, "wall_s": wall, "walls_s": walls,
            "task_work_s": work,
            "tasks": -(-len(scenarios) // CHUNK), "tasks_per_node": sorted(per_node.values()),
            "noop_roundtrip_ms": noop_ms, "digest": _digest(records)}


def _run_driver(cluster, episodes: int, policy: str, repeat: int) -> dict:  # noqa: ANN001
    r = cluster.run(sys.executable, __file__, "--driver", cluster.address, "--episodes",
                    str(episodes), "--policy", policy, "--repeat", str(repeat), timeout=3600)
    if r.returncode != 0:
        raise RuntimeError(f"driver failed:\n{r.stderr[-3000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--policy", default="apf")
    ap.add_argument("--repeat", type=int, default=3, help="timed runs per setting (best kept)")
    ap.add_argument("--driver", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.driver:
        print(json.dumps(driver(args.driver, args.episodes, args.policy, args.repeat)))
        return 0

    from ray_nodes import Cluster

    from asvnav.policies.evaluate import CHUNK, PolicySpec, evaluate

    scenarios = _scenarios(args.episodes)
    spec = PolicySpec(args.policy)
    evaluate(scenarios[:CHUNK], spec, seed=0, workers=1, keep_trajectories=False)  # warm
    load0 = os.getloadavg()[0]
    walls = []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        local = evaluate(scenarios, spec, seed=0, workers=1, keep_trajectories=False)
        walls.append(time.perf_counter() - t0)
    t_local = min(walls)
    digest = _digest(local)
    n_tasks = -(-len(scenarios) // CHUNK)
    print(f"local, 1 process: {len(scenarios)} episodes ({n_tasks} chunks of {CHUNK}) in "
          f"{t_local:.2f} s = {len(scenarios) / t_local:.1f} episodes/s (load {load0:.2f})",
          flush=True)
    with tempfile.TemporaryDirectory(prefix="asvnav-sweep-bench-") as tmp:
        with Cluster(Path(tmp), workers=1, head_cpus=0) as c:
            c.wait_nodes(2)
            load1 = os.getloadavg()[0]
            one = _run_driver(c, args.episodes, args.policy, args.repeat)
            print(f"Ray, 1 node x 1 CPU: {one['wall_s']:.2f} s = "
                  f"{len(scenarios) / one['wall_s']:.1f} episodes/s, tasks per node "
                  f"{one['tasks_per_node']}, cold start {one['cold_start_s']:.2f} s, empty "
                  f"task round trip {one['noop_roundtrip_ms']:.2f} ms (load {load1:.2f})",
                  flush=True)
            c.add_worker()
            c.wait_nodes(3)
            load2 = os.getloadavg()[0]
            two = _run_driver(c, args.episodes, args.policy, args.repeat)
            print(f"Ray, 2 nodes x 1 CPU: {two['wall_s']:.2f} s = "
                  f"{len(scenarios) / two['wall_s']:.1f} episodes/s, tasks per node "
                  f"{two['tasks_per_node']}, cold start {two['cold_start_s']:.2f} s, empty "
                  f"task round trip {two['noop_roundtrip_ms']:.2f} ms (load {load2:.2f})",
                  flush=True)
    speedup = one["wall_s"] / two["wall_s"]
    # what a task costs beyond its work, on one node (one CPU: tasks one after another)
    overhead_s = (one["wall_s"] - one["task_work_s"]) / n_tasks
    vs_local_s = (one["wall_s"] - t_local) / n_tasks
    chunk_s = t_local / n_tasks
    per_1000 = t_local * 1000 / len(scenarios)
    identical = one["digest"] == digest and two["digest"] == digest
    print(f"2 nodes vs 1 node: {speedup:.2f}x (target >= 1.8x); vs local: "
          f"{t_local / two['wall_s']:.2f}x")
    print(f"per-task overhead: {overhead_s * 1e3:.1f} ms = {100 * overhead_s / chunk_s:.1f} % "
          f"of a {CHUNK}-episode task ({chunk_s * 1e3:.0f} ms), "
          f"{100 * overhead_s / per_1000:.2f} % of a 1,000-episode evaluation "
          f"({per_1000:.1f} s) (target <= 5 %); empty-task round trip "
          f"{one['noop_roundtrip_ms']:.2f} ms; 1-node wall minus local wall per task: "
          f"{vs_local_s * 1e3:.1f} ms (load-dependent)")
    print(f"timed runs (s): local {[round(w, 2) for w in walls]}, 1 node "
          f"{[round(w, 2) for w in one['walls_s']]}, 2 nodes "
          f"{[round(w, 2) for w in two['walls_s']]}")
    print(f"work inside the tasks (sum over the 50 tasks): 1 node {one['task_work_s']:.2f} s, "
          f"2 nodes {two['task_work_s']:.2f} s (more on 2 nodes: the tasks themselves ran "
          "slower, i.e. the two nodes did not get two free cores)")
    print(f"results identical to the local run: {identical}")
    print(json.dumps({
        "episodes": len(scenarios), "policy": args.policy, "tasks": n_tasks,
        "local_s": t_local, "ray_1node_s": one["wall_s"], "ray_2nodes_s": two["wall_s"],
        "speedup_2_vs_1": speedup, "speedup_2_vs_local": t_local / two["wall_s"],
        "overhead_ms_per_task": overhead_s * 1e3, "vs_local_ms_per_task": vs_local_s * 1e3,
        "local_walls_s": walls, "ray_1node_walls_s": one["walls_s"],
        "ray_2nodes_walls_s": two["walls_s"],
        "overhead_pct_of_chunk": 100 * overhead_s / chunk_s,
        "overhead_pct_of_1000_episodes": 100 * overhead_s / per_1000,
        "noop_roundtrip_ms": one["noop_roundtrip_ms"],
        "task_work_s": [one["task_work_s"], two["task_work_s"]],
        "cold_start_s": [one["cold_start_s"], two["cold_start_s"]],
        "load": [load0, load1, load2], "identical": identical, "cpu_count": os.cpu_count()}))
    return 0 if identical else 1


if __name__ == "__main__":
    sys.exit(main())
