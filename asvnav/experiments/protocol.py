"""The experiment protocol of the paper (section V), run on asvnav's simulator.

Every method is evaluated with `asvnav.policies.evaluate.evaluate` on the first N scenarios
of each level of the paper's two 500-scenario sets (`paper:obstacles`,
`paper:no-obstacles`; level k has 3 + k vessels). Evaluation is chunked and seeded per
chunk, so the same seed gives the same numbers for any number of workers.

Methods: `adaptive-iqn`, `iqn` (greedy, phi = 1) and `dqn` on asvnav's models
(`<models>/iqn.onnx`, `<models>/dqn.onnx`), the `apf` and `rvo` baselines, and, with a
reference directory, `ref-adaptive-iqn`, `ref-iqn`, `ref-dqn` on the reference checkpoints
converted by `asvnav.export.reference.import_reference`. A method that cannot run (model
missing or unusable, import failed) is skipped with its reason, which results.json keeps.

Seeds (`--seeds S ...`): a stochastic method (its policy's decisions depend on the seed:
the IQN methods, which sample their quantiles at random) is evaluated once per seed; a
deterministic one (DQN, APF, RVO) once, with the first seed, and that run stands for every
seed. Per set and method, results.json keeps the first seed's episode records and summary
where a single-seed run has them (`episodes`, `summary`: Fig. 4 to 6 use them), and adds
`per_seed` (the summary of each seed evaluated), `over_seeds` (`summarize_seeds` of those),
`seed_episodes` (the other seeds' episode records, for the paired tests over seeds),
`stochastic` and `seeds` (the seeds evaluated). Format version 2; version 1 (one seed, none
of these keys) is read as a run with the one seed `seed`.

Fig. 6 episode (deterministic rule, `FIG6_RULE`): among the level-4 episodes of the obstacle
set (7 vessels, 8 vortices, 8 obstacles), those that the primary method (the first
evaluated method in `METHOD_ORDER`, adaptive IQN when it exists) solves; of those, the one
in which all other methods together lose the most vessels; ties go to the lowest index. If
the primary method solves none, the same maximum over all level-4 episodes.
The episode's chunk is rerun for every method with trajectories on, and the rerun must
reproduce the evaluated outcomes exactly.

Fig. 5 decision instants (`FIG5_RULE`), taken from the observations logged in the
adaptive-IQN run of that episode: (1) the decision with the smallest positive clearance
(smallest adaptive phi > 0), (2) the first decision (by step, then vessel) at which the
adaptive and the greedy policy choose different actions; if they never differ, the first
decision of the vessel of instant 1. Both distributions are evaluated on the fixed
quantile grid tau_k = (k + 0.5) / K, K = 32.
"""

from __future__ import annotations

import hashlib
import logging
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from asvnav.errors import UserError
from asvnav.policies.base import Policy, is_stochastic, register_policy
from asvnav.policies.evaluate import (
    CHUNK,
    EvalRun,
    PolicySpec,
    chunk_policy,
    evaluate_runs,
    rollout,
    scenario_key,
    summarize,
    summarize_seeds,
)
from asvnav.sim.batch import EVAL_TIME_LIMIT
from asvnav.sim.scenario import Scenario

log = logging.getLogger(__name__)

#: The two evaluation sets: experiment name -> built-in scenario set.
SETS: dict[str, str] = {"obstacles": "paper:obstacles", "no-obstacles": "paper:no-obstacles"}
#: Methods run by default.
DEFAULT_METHODS: tuple[str, ...] = ("adaptive-iqn", "iqn", "dqn", "apf", "rvo")
#: Methods added by --compare-reference.
REFERENCE_METHODS: tuple[str, ...] = ("ref-adaptive-iqn", "ref-iqn", "ref-dqn")
#: Display order: each asvnav model next to the imported reference model of its kind.
METHOD_ORDER: tuple[str, ...] = (
    "adaptive-iqn", "ref-adaptive-iqn", "iqn", "ref-iqn", "dqn", "ref-dqn", "apf", "rvo",
)
LABELS: dict[str, str] = {
    "adaptive-iqn": "Adaptive IQN",
    "ref-adaptive-iqn": "Adaptive IQN (ref.)",
    "iqn": "Greedy IQN",
    "ref-iqn": "Greedy IQN (ref.)",
    "dqn": "DQN",
    "ref-dqn": "DQN (ref.)",
    "apf": "APF",
    "rvo": "RVO",
}
#: Levels the paper calls congested (6 and 7 vessels).
CONGESTED_LEVELS: tuple[int, ...] = (3, 4)
FIG6_SET = "obstacles"
FIG6_LEVEL = 4
#: Quantile samples per distribution in Fig. 5 (fixed grid).
FIG5_K = 32
RESULTS_FORMAT = "asvnav-experiment"
#: 2: seeds (`seeds`; per method `stochastic`, `seeds`, `per_seed`, `over_seeds`,
#: `seed_episodes`). A reader takes 1 (one seed) and 2.
RESULTS_FORMAT_VERSION = 2
#: How a results.json's seeds were used (also in the report).
SEEDS_RULE = ("stochastic methods (random quantile samples: the IQN methods) ran once per "
              "seed; deterministic ones (DQN, APF, RVO) ran once, with seed {first}, and that "
              "run stands for every seed")

FIG6_RULE = (
    "among the level-4 episodes of the obstacle set (7 vessels, 8 vortices, 8 obstacles) "
    "that the primary method ({primary}) solves, the one in which all other methods together "
    "lose the most vessels (collisions + timeouts); ties go to the lowest index; if the "
    "primary method solves none, the same maximum over all level-4 episodes"
)
FIG5_RULE = (
    "decisions logged in the {logged} run of the Fig. 6 episode: instant 1 is the decision "
    "with the smallest positive clearance (smallest adaptive phi > 0); instant 2 is the first "
    "decision (by step, then vessel) at which adaptive and greedy IQN choose different "
    "actions, or, if they never differ, the first decision of instant 1's vessel. "
    "Distributions on the fixed grid tau_k = (k + 0.5)/K, K = {k}"
)


def make_dqn_policy(model: str, seed: int = 0) -> Policy:
    """DQN policy factory for the evaluation harness, which passes a `seed`; DQN is
    deterministic, so the seed is accepted and not used."""
    from asvnav.policies.learned import make_dqn

    del seed
    return make_dqn(model)


register_policy("experiment-dqn", "asvnav.experiments.protocol:make_dqn_policy")


@dataclass
class Method:
    """One evaluated method: how to build its policy and where its model came from."""

    name: str
    """Method name in results.json ("adaptive-iqn", "ref-dqn", "apf", ...)."""
    policy: str
    """Policy registry name."""
    params: dict[str, Any] = field(default_factory=dict)
    """Policy constructor parameters."""
    source: str = "baseline"
    """"asvnav", "reference" or "baseline"."""
    model: str | None = None
    model_id: str | None = None
    origin: str | None = None
    """Where the model came from (models dir file, or the reference checkpoint dir)."""
    stochastic: bool = False
    """Whether its decisions depend on the seed (`is_stochastic` of its built policy)."""

    @property
    def kind(self) -> str:
        """The method without its "ref-" prefix."""
        return self.name.removeprefix("ref-")

    def spec(self) -> PolicySpec:
        """The evaluation harness's policy spec."""
        return PolicySpec(self.policy, dict(self.params))

    def info(self) -> dict[str, Any]:
        """JSON description for results.json."""
        return {"name": self.name, "label": LABELS.get(self.name, self.name),
                "policy": self.policy, "params": dict(self.params), "source": self.source,
                "model": self.model, "model_id": self.model_id, "origin": self.origin,
                "stochastic": self.stochastic}


@dataclass
class ExperimentConfig:
    """Everything `asvnav experiment` needs."""

    sets: tuple[str, ...] = ("obstacles", "no-obstacles")
    episodes_per_level: int = 100
    methods: tuple[str, ...] = DEFAULT_METHODS
    models_dir: Path = Path("models")
    reference_dir: Path | None = None
    runs: tuple[Path, ...] = ()
    seed: int = 0
    """The seed of a single-seed run (the first of `seeds` when they are given)."""
    seeds: tuple[int, ...] = ()
    """Seeds of the stochastic methods' randomness; empty: (`seed`,)."""
    workers: int | None = None
    out: Path = Path("results")
    time_limit: int = EVAL_TIME_LIMIT
    cache_dir: Path | None = None
    """Where converted reference models are cached (default <out>/.cache)."""
    progress: bool = True
    executor: Any = None
    """Runs the evaluation chunks (`asvnav.policies.evaluate.Executor`, e.g. Ray's); None:
    local processes. The results do not depend on it."""

    def __post_init__(self) -> None:
        self.seeds = tuple(int(s) for s in self.seeds) or (int(self.seed),)
        self.seed = self.seeds[0]

    def command(self, docs: str | None = None) -> str:
        """The `asvnav experiment` command line that reproduces this configuration."""
        set_arg = "both" if set(self.sets) == set(SETS) else self.sets[0]
        parts = ["asvnav experiment", f"--set {set_arg}",
                 f"--episodes-per-level {self.episodes_per_level}",
                 f"--methods {','.join(self.methods)}", f"--models {self.models_dir}"]
        if self.reference_dir is not None:
            parts.append(f"--compare-reference {self.reference_dir}")
        if self.runs:
            parts.append("--runs " + " ".join(str(r) for r in self.runs))
        parts.append(f"--seed {self.seed}" if len(self.seeds) == 1
                     else "--seeds " + " ".join(map(str, self.seeds)))
        parts.append(f"--out {self.out}")
        if docs:
            parts.append(f"--docs {docs}")
        return " ".join(parts)


# ------------------------------------------------------------------------ methods


def _asvnav_model(models_dir: Path, algo: str) -> tuple[str, str, str] | str:
    """(path, model id, origin) of <models_dir>/<algo>.onnx, or why it cannot be used."""
    from asvnav.policies.learned import ModelError, OnnxModel

    path = models_dir / f"{algo}.onnx"
    if not path.is_file():
        return (f"model missing: {path} not found (train with `asvnav train`, then "
                f"`asvnav export <checkpoint> --out {path}`)")
    try:
        model = OnnxModel.load(path)
    except ModelError as exc:
        return f"model unusable: {exc}"
    if model.algo != algo:
        return f"model unusable: {path} holds a {model.algo} model, expected {algo}"
    return str(path), model.model_id, str(path)


def _reference_model(reference_dir: Path, algo: str,
                     cache_dir: Path) -> tuple[str, str, str] | str:
    """Convert <reference_dir>/<IQN|DQN> into a cached asvnav ONNX model; (path, model id,
    origin) or why it failed. The cache file name holds a hash of the checkpoint files."""
    sub = reference_dir / algo.upper()
    if not sub.is_dir():
        return f"reference checkpoint missing: {sub} is not a directory"
    try:
        from asvnav.export.reference import find_reference_files, import_reference
        from asvnav.policies.learned import ModelError, OnnxModel
    except ImportError as exc:
        return f"reference import unavailable ({exc}); install asvnav[train]"
    try:
        weights, params = find_reference_files(sub)
        digest = hashlib.sha256()
        for f in (weights, params):
            digest.update(hashlib.sha256(f.read_bytes()).digest())
        out = cache_dir / f"ref-{algo}-{digest.hexdigest()[:16]}.onnx"
        if out.is_file():
            try:
                model = OnnxModel.load(out)
                if model.algo == algo:
                    return str(out), model.model_id, str(sub)
            except ModelError:
                pass
            out.unlink(missing_ok=True)
        report = import_reference(sub, out)
        return str(out), report.model_id, str(sub)
    except (UserError, OSError, RuntimeError, ValueError) as exc:
        return f"reference import of {sub} failed: {exc}"


def resolve_methods(names: Sequence[str], models_dir: Path, reference_dir: Path | None,
                    cache_dir: Path,
                    note: Callable[[str], None] = print) -> tuple[list[Method], dict[str, str]]:
    """The runnable methods (in the order asked, reference methods appended) and the
    skipped ones with their reasons. Raises UserError on unknown names."""
    known = set(DEFAULT_METHODS) | set(REFERENCE_METHODS)
    unknown = [n for n in names if n not in known]
    if unknown:
        raise UserError(f"unknown method(s) {', '.join(unknown)}; choose from "
                        f"{', '.join(METHOD_ORDER)}")
    wanted = list(dict.fromkeys(names))
    if reference_dir is None and any(n.startswith("ref-") for n in wanted):
        raise UserError("ref-* methods need --compare-reference DIR")
    if reference_dir is not None:
        wanted += [n for n in REFERENCE_METHODS if n not in wanted]
    models: dict[tuple[str, str], tuple[str, str, str] | str] = {}
    methods: list[Method] = []
    skipped: dict[str, str] = {}
    for name in wanted:
        kind = name.removeprefix("ref-")
        if kind in ("apf", "rvo"):
            methods.append(Method(name, kind))
            continue
        algo = "dqn" if kind == "dqn" else "iqn"
        source = "reference" if name.startswith("ref-") else "asvnav"
        key = (source, algo)
        if key not in models:
            if source == "asvnav":
                models[key] = _asvnav_model(models_dir, algo)
            else:
                assert reference_dir is not None
                models[key] = _reference_model(reference_dir, algo, cache_dir)
        got = models[key]
        if isinstance(got, str):
            skipped[name] = got
            note(f"skipping {name}: {got}")
            continue
        path, model_id, origin = got
        policy = {"adaptive-iqn": "adaptive-iqn", "iqn": "iqn", "dqn": "experiment-dqn"}[kind]
        params: dict[str, Any] = {"model": path}
        if kind == "iqn":
            params["risk"] = "greedy"
        methods.append(Method(name, policy, params, source, path, model_id, origin))
    return methods, skipped


def check_seeds(seeds: Sequence[int]) -> None:
    """Raise UserError unless seeds are one or more distinct integers >= 0."""
    if not seeds:
        raise UserError("--seeds needs at least one seed")
    bad = [s for s in seeds if isinstance(s, bool) or not isinstance(s, int | np.integer)
           or s < 0]
    if bad:
        raise UserError(f"--seeds must be integers >= 0, got {' '.join(map(str, bad))}")
    if len(set(seeds)) != len(seeds):
        raise UserError(f"--seeds repeats a seed: {' '.join(map(str, seeds))}")


def results_seeds(results: dict[str, Any]) -> list[int]:
    """The seeds of a results dict (format 1: its one `seed`)."""
    return [int(s) for s in results.get("seeds") or [results.get("seed", 0)]]


def seed_runs(method_result: dict[str, Any], seeds: Sequence[int]
              ) -> dict[int, list[dict[str, Any]]]:
    """A method's episode records per seed of `seeds`: the first seed's are its
    `episodes`, the others' its `seed_episodes`; a method evaluated once (deterministic,
    or a format-1 results dict) has its one run stand for every seed."""
    first = method_result["episodes"]
    if len(method_result.get("seeds") or [None]) <= 1:
        return {s: first for s in seeds}
    stored = {int(k): v for k, v in method_result.get("seed_episodes", {}).items()}
    missing = [s for s in seeds[1:] if s not in stored]
    if missing:
        raise ValueError(f"no episode records of seed(s) {' '.join(map(str, missing))}")
    return {s: first if i == 0 else stored[s] for i, s in enumerate(seeds)}


def over_seeds(method_result: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """A method's `summarize_seeds` summary (format 1: that of its one summary)."""
    return method_result.get("over_seeds") or summarize_seeds([method_result["summary"]])


# ---------------------------------------------------------------------- scenarios


def select_scenarios(set_spec: str, per_level: int) -> tuple[list[Scenario], list[int]]:
    """The first `per_level` scenarios of each level, level by level, and their indices
    in the set file."""
    from asvnav.sim.files import load_scenarios

    scenarios = load_scenarios(set_spec)
    levels = sorted({s.level for s in scenarios if s.level is not None})
    chosen: list[Scenario] = []
    file_index: list[int] = []
    for level in levels:
        idx = [i for i, s in enumerate(scenarios) if s.level == level][:per_level]
        chosen += [scenarios[i] for i in idx]
        file_index += idx
    return chosen, file_index


# ------------------------------------------------------------------ episode rerun


class _Recorder:
    """Wraps a policy, deciding exactly as it does, and logs the observations and actions
    of one episode (its key `episode`, see `scenario_key`) via the harness's keyed calls."""

    def __init__(self, inner: Policy, episode: int) -> None:
        self.inner = inner
        self.name = inner.name
        self.episode = episode
        #: (step, vessel, obs [39], action) per decision of the episode.
        self.log: list[tuple[int, int, np.ndarray, int]] = []

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.inner.act(obs)

    def act_with_info(self, obs: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        return self.inner.act_with_info(obs)

    def act_keyed(self, obs: np.ndarray, keys: np.ndarray) -> np.ndarray:
        """obs [B, 39], keys int [B, 3] = (episode, vessel, step) -> actions [B]."""
        inner_keyed = getattr(self.inner, "act_keyed", None)
        acts = inner_keyed(obs, keys) if inner_keyed is not None else self.inner.act(obs)
        for row in np.flatnonzero(keys[:, 0] == self.episode):
            self.log.append((int(keys[row, 2]), int(keys[row, 1]), np.array(obs[row]),
                             int(acts[row])))
        return acts


def rerun_episode(scenarios: Sequence[Scenario], index: int, method: Method, seed: int,
                  time_limit: int) -> tuple[dict[str, Any], list[tuple[int, int, np.ndarray, int]]]:
    """Rerun the chunk holding episode `index` as the evaluation ran it, with trajectories;
    returns the episode's record and its logged decisions (step, vessel, obs, action)."""
    chunk_id = index // CHUNK
    first = chunk_id * CHUNK
    policy = _Recorder(chunk_policy(method.spec(), seed, chunk_id),
                       scenario_key(scenarios[index], index))
    records = rollout(scenarios[first:first + CHUNK], policy, time_limit,
                      keep_trajectories=True, first_index=first)
    return records[index - first], policy.log


def _same_outcome(a: dict[str, Any], b: dict[str, Any]) -> bool:
    return [(v["outcome"], v["steps"], v["energy"]) for v in a["vessels"]] == \
        [(v["outcome"], v["steps"], v["energy"]) for v in b["vessels"]]


def primary_method(names: Sequence[str]) -> str:
    """The first of `names` in METHOD_ORDER."""
    return min(names, key=METHOD_ORDER.index)


def choose_fig6_episode(set_result: dict[str, Any],
                        level: int = FIG6_LEVEL) -> dict[str, Any] | None:
    """Apply FIG6_RULE to one set's results; None if no episode of `level` was run."""
    per_method = set_result["methods"]
    primary = primary_method(list(per_method))
    episodes = per_method[primary]["episodes"]
    pool = [i for i, e in enumerate(episodes) if e["level"] == level]
    if not pool:
        return None

    def failed_by_others(i: int) -> int:
        return sum(sum(v["outcome"] != "goal" for v in res["episodes"][i]["vessels"])
                   for name, res in per_method.items() if name != primary)

    solved = [i for i in pool if episodes[i]["success"]]
    candidates = solved or pool
    best = max(candidates, key=lambda i: (failed_by_others(i), -i))
    return {"primary": primary, "position": best, "primary_solves": bool(solved),
            "failed_vessels_other_methods": failed_by_others(best),
            "rule": FIG6_RULE.format(primary=primary)}


# ------------------------------------------------------------------------ Fig. 5


def _fig5_data(decisions: list[tuple[int, int, np.ndarray, int]], model: str,
               logged: str) -> dict[str, Any]:
    """Apply FIG5_RULE to the logged decisions; the two distributions at each instant."""
    from asvnav.policies.learned import CVAR_DISTANCE, IQNPolicy, adaptive_cvar

    adaptive = IQNPolicy(model, risk="adaptive", taus="grid", K=FIG5_K)
    greedy = IQNPolicy(model, risk="greedy", taus="grid", K=FIG5_K)
    order = sorted(range(len(decisions)), key=lambda j: (decisions[j][0], decisions[j][1]))
    decisions = [decisions[j] for j in order]
    obs = np.stack([d[2] for d in decisions])  # [N, 39]
    phi = adaptive_cvar(obs)  # [N]
    a_act, g_act = adaptive.act(obs), greedy.act(obs)
    positive = np.flatnonzero(phi > 0)
    first = int(positive[np.argmin(phi[positive])]) if positive.size else int(np.argmin(phi))
    chosen = [(first, "smallest clearance")]
    differ = [j for j in range(len(decisions)) if a_act[j] != g_act[j] and j != first]
    if differ:
        chosen.append((differ[0], "first decision where adaptive and greedy IQN differ"))
    else:
        same_vessel = [j for j in range(len(decisions))
                       if decisions[j][1] == decisions[first][1] and j != first]
        if same_vessel:
            chosen.append((same_vessel[0], "first decision of the same vessel"))
    instants = []
    for j, why in chosen:
        step, vessel, o, taken = decisions[j]
        dists = []
        for risk, pol in (("adaptive", adaptive), ("greedy", greedy)):
            act, info = pol.act_with_info(o[None, :])
            dists.append({"risk": risk, "cvar": float(info["cvar"][0]),
                          "taus": info["taus"][0].tolist(),
                          "quantiles": info["quantiles"][0].tolist(),  # [K][9]
                          "q": info["q"][0].tolist(), "action": int(act[0])})
        instants.append({"why": why, "step": step, "vessel": vessel,
                         "phi": float(phi[j]),
                         "clearance_m": float(phi[j] * CVAR_DISTANCE) if phi[j] < 1 else None,
                         "rollout_action": taken, "observation": o.tolist(),
                         "distributions": dists})
    return {"model": model, "logged_run": logged, "k": FIG5_K,
            "rule": FIG5_RULE.format(logged=logged, k=FIG5_K), "instants": instants}


# ------------------------------------------------------------------------ protocol


def run_experiment(config: ExperimentConfig,
                   note: Callable[[str], None] = print) -> dict[str, Any]:
    """Run the protocol; returns the results dict (without figures; see figures.py).

    note(msg) receives the human-readable messages (skipped methods and figures)."""
    from tqdm import tqdm

    from asvnav import __version__

    t_start = time.perf_counter()
    if config.episodes_per_level < 1:
        raise UserError("--episodes-per-level must be at least 1")
    check_seeds(config.seeds)
    seeds = list(config.seeds)
    unknown = [s for s in config.sets if s not in SETS]
    if unknown:
        raise UserError(f"unknown set(s) {unknown}; choose from {', '.join(SETS)}")
    cache = config.cache_dir or config.out / ".cache"
    methods, skipped = resolve_methods(config.methods, config.models_dir,
                                       config.reference_dir, cache, note)
    runnable: list[Method] = []
    for m in methods:  # fail fast, in this process
        try:
            m.stochastic = is_stochastic(m.spec().build(seed=config.seed))
        except (ValueError, TypeError, OSError) as exc:
            skipped[m.name] = f"cannot create policy: {exc}"
            note(f"skipping {m.name}: {skipped[m.name]}")
            continue
        runnable.append(m)
    if not runnable:
        raise UserError("no method can run: " + "; ".join(f"{k}: {v}" for k, v in skipped.items()))
    workers = config.workers or os.cpu_count() or 1
    selected = {name: select_scenarios(SETS[name], config.episodes_per_level)
                for name in config.sets}
    runs_per_set = sum(len(seeds) if m.stochastic else 1 for m in runnable)
    total = sum(len(sc) for sc, _ in selected.values()) * runs_per_set
    # every (set, method, seed) evaluation's chunks are the work units of one executor
    # call, so that they fill the local processes or the Ray cluster together; each chunk
    # is seeded by its own (seed, chunk), so the results equal a run one by one
    plan: list[tuple[str, Method, int]] = [
        (set_name, m, seed) for set_name in selected for m in runnable
        for seed in (seeds if m.stochastic else seeds[:1])]
    eval_runs = [EvalRun(selected[set_name][0], m.spec(), seed) for set_name, m, seed in plan]
    with tqdm(total=total, unit="ep", disable=not config.progress,
              desc=f"experiment: {len(plan)} runs of {len(selected)} set"
                   f"{'s' * (len(selected) != 1)} x {len(runnable)} methods") as bar:
        records = evaluate_runs(eval_runs, time_limit=config.time_limit, workers=workers,
                                keep_trajectories=False, progress=bar.update,
                                executor=config.executor)
    by_run: dict[tuple[str, str], dict[int, list[dict[str, Any]]]] = {}
    seconds: dict[tuple[str, str], float] = {}
    for (set_name, m, seed), run, recs in zip(plan, eval_runs, records, strict=True):
        file_index = selected[set_name][1]
        for rec in recs:
            rec["file_index"] = file_index[rec["index"]]
        by_run.setdefault((set_name, m.name), {})[seed] = recs
        seconds[set_name, m.name] = seconds.get((set_name, m.name), 0.0) + run.chunk_seconds
    sets: dict[str, Any] = {}
    for set_name, (scenarios, _) in selected.items():
        per_method: dict[str, Any] = {}
        for m in runnable:
            per_method[m.name] = _method_result(m, by_run[set_name, m.name], seeds)
            # the work of its chunks (summed; they ran in parallel with the others')
            per_method[m.name]["chunk_time_s"] = seconds[set_name, m.name]
        sets[set_name] = {"scenarios": SETS[set_name], "episodes": len(scenarios),
                          "methods": per_method}
    eval_wall = time.perf_counter() - t_start

    fig6: dict[str, Any]
    fig5: dict[str, Any]
    if FIG6_SET not in sets:
        fig6 = {"skipped": f"the {FIG6_SET} set was not run"}
        fig5 = {"skipped": fig6["skipped"]}
    else:
        fig6, fig5 = _episode_figures_data(sets[FIG6_SET], selected[FIG6_SET], runnable, config)
    for name, d in (("Fig. 6", fig6), ("Fig. 5", fig5)):
        if "skipped" in d:
            note(f"{name} skipped: {d['skipped']}")
    return {
        "format": RESULTS_FORMAT,
        "format_version": RESULTS_FORMAT_VERSION,
        "asvnav_version": __version__,
        "command": config.command(),
        "seed": config.seed,
        "seeds": seeds,
        "seeds_rule": SEEDS_RULE.format(first=config.seed),
        "episodes_per_level": config.episodes_per_level,
        "time_limit": config.time_limit,
        "workers": workers,
        "cpu_count": os.cpu_count(),
        "evaluation_wall_time_s": eval_wall,
        "wall_time_s": time.perf_counter() - t_start,
        "methods": [m.info() for m in runnable],
        "skipped": skipped,
        "sets": sets,
        "fig6": fig6,
        "fig5": fig5,
        "runs": [str(r) for r in config.runs],
    }


def _method_result(method: Method, runs: dict[int, list[dict[str, Any]]],
                   seeds: list[int]) -> dict[str, Any]:
    """One method's entry in a set's results (see the module docstring); runs: episode
    records per evaluated seed, the first seed first."""
    summaries = {seed: summarize(records) for seed, records in runs.items()}
    first = seeds[0]
    out: dict[str, Any] = {
        "summary": summaries[first], "episodes": runs[first],
        "stochastic": method.stochastic, "seeds": list(runs),
        "per_seed": {str(seed): sm for seed, sm in summaries.items()},
        "over_seeds": summarize_seeds(list(summaries.values())),
        "seed_episodes": {str(seed): recs for seed, recs in runs.items() if seed != first},
    }
    if not method.stochastic and len(seeds) > 1:
        out["note"] = (f"deterministic: evaluated once, with seed {first}; that run stands "
                       f"for every seed ({' '.join(map(str, seeds))})")
    return out


def _episode_figures_data(set_result: dict[str, Any],
                          selected: tuple[list[Scenario], list[int]],
                          methods: list[Method],
                          config: ExperimentConfig) -> tuple[dict[str, Any], dict[str, Any]]:
    """Choose the Fig. 6 episode, rerun it for every method (trajectories stored in its
    episode records), and compute the Fig. 5 data."""
    scenarios, file_index = selected
    choice = choose_fig6_episode(set_result)
    if choice is None:
        reason = f"no level-{FIG6_LEVEL} episode in the {FIG6_SET} set was run"
        return {"skipped": reason}, {"skipped": reason}
    pos = choice["position"]
    sc = scenarios[pos]
    decisions: dict[str, list[tuple[int, int, np.ndarray, int]]] = {}
    for m in methods:
        rec, logged = rerun_episode(scenarios, pos, m, config.seed, config.time_limit)
        evaluated = set_result["methods"][m.name]["episodes"][pos]
        if not _same_outcome(rec, evaluated):
            raise RuntimeError(f"rerun of episode {pos} with {m.name} does not reproduce the "
                               "evaluation (has the harness's chunk seeding changed?)")
        for v_eval, v_rerun in zip(evaluated["vessels"], rec["vessels"], strict=True):
            v_eval["trajectory"] = v_rerun["trajectory"]
        decisions[m.name] = logged
    fig6 = dict(choice, set=FIG6_SET, scenario=sc.name, file_index=file_index[pos],
                level=sc.level, n_vessels=sc.n_vessels, n_cores=sc.n_cores,
                n_obstacles=sc.n_obstacles, methods=[m.name for m in methods])
    by_name = {m.name: m for m in methods}
    for adaptive_name, greedy_name in (("adaptive-iqn", "iqn"), ("ref-adaptive-iqn", "ref-iqn")):
        logged_name = adaptive_name if adaptive_name in by_name else greedy_name
        if logged_name in by_name:
            model = by_name[logged_name].model
            assert model is not None
            return fig6, _fig5_data(decisions[logged_name], model, logged_name)
    return fig6, {"skipped": "no IQN model was evaluated (model missing or not asked for)"}
