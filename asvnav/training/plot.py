"""Learning curves (the paper's training figure): evaluation success rate and return
against environment steps, mean and standard-error band over seeds, one line per algorithm.

Runs are grouped by the `algo` of their config.json; the curves come from the `eval/`
lines of their metrics.jsonl; dotted lines mark the curriculum's stage boundaries. At each
evaluation step the mean and standard error are over the runs that reached that step
(seeds of unequal length are allowed).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from asvnav.errors import UserError
from asvnav.paths import atomic_path, json_finite, json_step, read_json_lines, read_json_object
from asvnav.training.config import resolve_schedule

COLORS = {"iqn": "tab:blue", "dqn": "tab:orange"}
METRICS = (("eval/success_rate", "success rate"), ("eval/mean_return", "mean return"))


@dataclass
class RunCurves:
    """One run's evaluation curves."""

    path: Path
    """Run directory."""
    algo: str
    """Algorithm from config.json."""
    seed: int
    """Seed from config.json."""
    steps: np.ndarray
    """[T] evaluation steps."""
    stage_ends: list[int]
    """Environment steps where the run's curriculum stages end (all but the last)."""
    values: dict[str, np.ndarray]
    """metric name -> [T] values (NaN where missing)."""


#: Largest config.json and metrics.jsonl read (a 6M-step run's metrics are a few MB).
MAX_CONFIG_BYTES, MAX_METRICS_BYTES = 1 << 20, 512 << 20


def load_run(path: str | Path) -> RunCurves:
    """Read a run directory's config.json and metrics.jsonl. Raises UserError.

    Lines of metrics.jsonl that are not evaluation rows (cut short by a crash, not a JSON
    object, no integer step) are skipped."""
    path = Path(path)
    if not path.is_dir():
        raise UserError(f"{path}: no such run directory")
    cfg = read_json_object(path / "config.json", MAX_CONFIG_BYTES)
    try:
        algo, seed = str(cfg["algo"]), int(cfg.get("seed", 0))
    except (ValueError, KeyError, TypeError, OverflowError) as exc:
        raise UserError(f"{path}: unreadable config.json ({str(exc)[:200]})") from None
    try:
        stages = resolve_schedule(str(cfg["schedule"]), int(cfg["total_steps"]))
        stage_ends = [int(x) for x in np.cumsum([st.steps for st in stages])[:-1]]
    except (KeyError, ValueError, TypeError, OverflowError):
        stage_ends = []
    rows: dict[int, dict] = {}
    for _, row in read_json_lines(path / "metrics.jsonl", MAX_METRICS_BYTES):
        if METRICS[0][0] not in row:
            continue
        step = json_step(row.get("step"))
        if step is not None:
            rows[step] = row  # a repeated step (resume): the last wins
    if not rows:
        raise UserError(f"{path}: metrics.jsonl has no evaluation lines yet")
    steps = np.array(sorted(rows))
    values = {k: np.array([_num(rows[s].get(k)) for s in steps]) for k, _ in METRICS}
    return RunCurves(path, algo, seed, steps, stage_ends, values)


def _num(v: object) -> float:
    """`v` as a float; NaN for what is not a finite number."""
    f = json_finite(v)
    return math.nan if f is None else f


def aggregate(runs: Sequence[RunCurves], metric: str
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(steps [T], mean [T], standard error [T], runs counted [T]) over `runs`."""
    steps = np.array(sorted({int(s) for r in runs for s in r.steps}))
    table = np.full((len(runs), len(steps)), np.nan)
    for i, r in enumerate(runs):
        table[i, np.searchsorted(steps, r.steps)] = r.values[metric]
    n = (~np.isnan(table)).sum(axis=0)
    mean = np.where(n > 0, np.nansum(table, axis=0) / np.maximum(n, 1), np.nan)
    dev = np.where(np.isnan(table), 0.0, table - mean)
    var = (dev ** 2).sum(axis=0) / np.maximum(n - 1, 1)
    se = np.where(n > 1, np.sqrt(var / np.maximum(n, 1)), 0.0)
    return steps, mean, se, n


def group_by_algo(runs: Sequence[RunCurves]) -> dict[str, list[RunCurves]]:
    """Runs per algorithm, IQN first."""
    groups: dict[str, list[RunCurves]] = {}
    for r in runs:
        groups.setdefault(r.algo, []).append(r)
    return dict(sorted(groups.items(), key=lambda kv: (kv[0] != "iqn", kv[0])))


def plot_learning_curves(run_dirs: Sequence[str | Path], out: str | Path,
                         title: str | None = None) -> Path:
    """Draw success rate and return against steps for the runs; returns the PNG path."""
    from asvnav.plotting import pyplot

    if not run_dirs:
        raise UserError("no run directories given")
    runs = [load_run(p) for p in run_dirs]
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), dpi=110)
    for algo, group in group_by_algo(runs).items():
        color = COLORS.get(algo)
        for ax, (metric, label) in zip(axes, METRICS, strict=True):
            steps, mean, se, _ = aggregate(group, metric)
            ax.plot(steps, mean, color=color, lw=1.6,
                    label=f"{algo.upper()} ({len(group)} seed{'s' * (len(group) > 1)})")
            ax.fill_between(steps, mean - se, mean + se, color=color, alpha=0.25, lw=0)
            ax.set_ylabel(label)
    ends = {tuple(r.stage_ends) for r in runs}
    for ax in axes:
        if len(ends) == 1:  # one curriculum for all runs: mark its stage boundaries
            for x in next(iter(ends)):
                ax.axvline(x, color="gray", ls=":", lw=0.8)
        ax.set_xlabel("environment steps")
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    axes[0].set_ylim(-0.02, 1.02)
    fig.suptitle(title or "evaluation during training (mean +- standard error over seeds)")
    fig.tight_layout()
    out = Path(out)
    try:
        with atomic_path(out) as tmp:
            fig.savefig(tmp, format=out.suffix.lstrip(".").lower() or "png")
    finally:
        plt.close(fig)
    return out
