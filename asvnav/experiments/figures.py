"""The paper's figures, drawn from an experiment's results dict (results.json) alone.

Every drawing function returns the values it drew (bar heights, box medians, means,
chosen actions, outcomes), read back from the matplotlib artists, so that tests can check
the picture's data against results.json.
"""

from __future__ import annotations

import importlib
import importlib.util
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from asvnav.errors import printable
from asvnav.experiments.protocol import LABELS, METHOD_ORDER, SETS, over_seeds
from asvnav.plotting import draw_scenario, draw_trajectories, pyplot
from asvnav.sim.layout import action_table

#: One colour per method; reference models share their kind's hue, lighter and hatched.
COLORS: dict[str, str] = {
    "adaptive-iqn": "#d62728", "ref-adaptive-iqn": "#ff9896",
    "iqn": "#ff7f0e", "ref-iqn": "#ffbb78",
    "dqn": "#2ca02c", "ref-dqn": "#98df8a",
    "apf": "#1f77b4", "rvo": "#9467bd",
}
SET_TITLES: dict[str, str] = {"obstacles": "with static obstacles",
                              "no-obstacles": "without static obstacles"}
FIGURE_FILES: dict[str, str] = {
    "fig3": "fig3_learning_curves.png",
    "fig4": "fig4_success_time_energy.png",
    "fig5": "fig5_return_distributions.png",
    "fig6": "fig6_trajectories.png",
}
DPI = 110


class FigureSkipped(Exception):
    """A figure that cannot be drawn; the message says why."""


def _hatch(name: str) -> str | None:
    return "//" if name.startswith("ref-") else None


def ordered_methods(results: dict[str, Any], set_name: str | None = None) -> list[str]:
    """Evaluated methods in METHOD_ORDER (of one set, or of the first set)."""
    sets = results["sets"]
    if not sets:
        return []
    names = sets[set_name or next(iter(sets))]["methods"]
    return [m for m in METHOD_ORDER if m in names]


def level_keys(summary: dict[str, Any]) -> list[str]:
    """The numeric level keys of a summary, in order ("0".."4")."""
    return sorted((k for k in summary if k.isdigit()), key=int)


def reached_values(episodes: Sequence[dict[str, Any]], level: str, metric: str) -> list[float]:
    """`metric` ("time" or "energy") of every vessel of `level` that reached its goal."""
    return [v[metric] for e in episodes if str(e["level"]) == level
            for v in e["vessels"] if v["outcome"] == "goal"]


def vessel_counts(episodes: Sequence[dict[str, Any]]) -> dict[str, int]:
    """Level key -> number of vessels of that level's scenarios."""
    return {str(e["level"]): e["n_vessels"] for e in episodes}


# -------------------------------------------------------------------------- Fig. 4


def fig4(results: dict[str, Any], path: Path) -> dict[str, Any]:
    """Success rate per vessel count (grouped bars: the mean over seeds, min-max whiskers
    for a method run with several seeds), and box plots of travel time and energy of the
    vessels that reached their goal in the first seed's run; one row per set.

    Returns {"success_rate"|"time_median"|"energy_median": {set: {method: [per level]}}},
    read from the drawn bars and box medians (NaN where no vessel reached its goal), and
    "success_range": {set: {method: [[min, max] per level]}} from the whiskers (only the
    methods run with several seeds)."""
    plt = pyplot()
    from matplotlib.patches import Patch

    set_names = list(results["sets"])
    if not set_names:
        raise FigureSkipped("no set was evaluated")
    drawn: dict[str, Any] = {"success_rate": {}, "success_range": {}, "time_median": {},
                             "energy_median": {}}
    fig, axes = plt.subplots(len(set_names), 3, figsize=(17, 4.4 * len(set_names)),
                             squeeze=False, dpi=DPI)
    methods = ordered_methods(results)
    for row, set_name in enumerate(set_names):
        per_method = results["sets"][set_name]["methods"]
        levels = level_keys(per_method[methods[0]]["summary"])
        counts = vessel_counts(per_method[methods[0]]["episodes"])
        x = np.arange(len(levels), dtype=float)
        width = 0.84 / len(methods)
        offsets = (np.arange(len(methods)) - (len(methods) - 1) / 2) * width
        ax = axes[row, 0]
        drawn["success_rate"][set_name] = {}
        drawn["success_range"][set_name] = {}
        for j, m in enumerate(methods):
            over = over_seeds(per_method[m])
            rates = np.array([over[lv]["success_mean"] for lv in levels])
            spread = None
            if len(per_method[m].get("seeds") or [None]) > 1:  # min-max over seeds
                spread = np.array([rates - [over[lv]["success_min"] for lv in levels],
                                   [over[lv]["success_max"] for lv in levels] - rates])
            bars = ax.bar(x + offsets[j], rates, width, color=COLORS[m], hatch=_hatch(m),
                          edgecolor="black", linewidth=0.4, yerr=spread, capsize=2,
                          error_kw={"linewidth": 0.8})
            drawn["success_rate"][set_name][m] = [float(b.get_height()) for b in bars]
            if bars.errorbar is not None:  # the whiskers as drawn: [[low, high] per level]
                segments = bars.errorbar.lines[2][0].get_segments()
                drawn["success_range"][set_name][m] = [
                    [float(seg[:, 1].min()), float(seg[:, 1].max())] for seg in segments]
        ax.set_xticks(x, [str(counts[lv]) for lv in levels])
        ax.set_ylim(0, 1.05)
        ax.set_ylabel("success rate")
        ax.set_xlabel("number of vessels")
        ax.set_title(f"Success rate, {SET_TITLES.get(set_name, set_name)}")
        ax.grid(axis="y", alpha=0.3)
        for col, metric, unit in ((1, "time", "s"), (2, "energy", "")):
            ax = axes[row, col]
            key = f"{metric}_median"
            drawn[key][set_name] = {m: [] for m in methods}
            data, pos, owner = [], [], []
            for li, lv in enumerate(levels):
                for j, m in enumerate(methods):
                    vals = reached_values(per_method[m]["episodes"], lv, metric)
                    data.append(vals if vals else [np.nan])
                    pos.append(x[li] + offsets[j])
                    owner.append(m)
            bp = ax.boxplot(data, positions=pos, widths=width * 0.85, patch_artist=True,
                            showfliers=False, manage_ticks=False,
                            medianprops={"color": "black", "linewidth": 1.0})
            for box, med, m in zip(bp["boxes"], bp["medians"], owner, strict=True):
                box.set_facecolor(COLORS[m])
                box.set_linewidth(0.5)
                if _hatch(m):
                    box.set_hatch(_hatch(m))
                drawn[key][set_name][m].append(float(med.get_ydata()[0]))
            ax.set_xticks(x, [str(counts[lv]) for lv in levels])
            ax.set_xlim(x[0] - 0.5, x[-1] + 0.5)
            ax.set_xlabel("number of vessels")
            ax.set_ylabel(f"{metric} ({unit})" if unit else metric)
            ax.set_title(f"{'Travel time' if metric == 'time' else 'Energy'} of vessels that "
                         f"reached their goal, {SET_TITLES.get(set_name, set_name)}",
                         fontsize=10)
            ax.grid(axis="y", alpha=0.3)
    handles = [Patch(facecolor=COLORS[m], hatch=_hatch(m), edgecolor="black",
                     label=LABELS.get(m, m)) for m in methods]
    fig.legend(handles=handles, loc="upper center", ncol=len(methods), frameon=False)
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.35 / (4.4 * len(set_names))))
    _save(fig, path)
    return drawn


# -------------------------------------------------------------------------- Fig. 6


def fig6_scenario(results: dict[str, Any]) -> Any:
    """The Scenario of the Fig. 6 episode."""
    from asvnav.sim.files import load_scenarios

    f6 = results["fig6"]
    return load_scenarios(SETS[f6["set"]])[f6["file_index"]]


def fig6(results: dict[str, Any], path: Path) -> dict[str, list[str]]:
    """Trajectories of the Fig. 6 episode, one panel per method over the current field;
    vessels that reached their goal green, failed red. Returns {method: [outcome per
    vessel]} as drawn."""
    f6 = results.get("fig6", {})
    if "skipped" in f6 or not f6:
        raise FigureSkipped(f6.get("skipped", "no Fig. 6 episode"))
    plt = pyplot()
    sc = fig6_scenario(results)
    per_method = results["sets"][f6["set"]]["methods"]
    methods = [m for m in METHOD_ORDER if m in per_method]
    ncols = min(4, len(methods))
    nrows = -(-len(methods) // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.6 * ncols, 4.7 * nrows), squeeze=False,
                             dpi=DPI)
    drawn: dict[str, list[str]] = {}
    for k, m in enumerate(methods):
        ax = axes[k // ncols, k % ncols]
        episode = per_method[m]["episodes"][f6["position"]]
        outcomes = [v["outcome"] for v in episode["vessels"]]
        draw_scenario(ax, sc, grid=80, colorbar=False)
        draw_trajectories(ax, [np.asarray(v["trajectory"]) for v in episode["vessels"]],
                          outcomes, by_outcome=True)
        reached = sum(o == "goal" for o in outcomes)
        ax.set_title(f"{LABELS.get(m, m)}: {reached}/{len(outcomes)} reached", fontsize=10)
        drawn[m] = outcomes
    for k in range(len(methods), nrows * ncols):
        axes[k // ncols, k % ncols].set_visible(False)
    fig.suptitle(f"Fig. 6: {f6['scenario']} (level {f6['level']}: {f6['n_vessels']} vessels, "
                 f"{f6['n_cores']} vortices, {f6['n_obstacles']} obstacles); "
                 "green reached the goal, red failed (x collision, square timeout)",
                 fontsize=10)
    fig.tight_layout()
    _save(fig, path)
    return drawn


# -------------------------------------------------------------------------- Fig. 5


def _action_labels() -> list[str]:
    table = action_table()
    return [f"{i}\na {a:+.1f}\nw {w:+.2f}" for i, (a, w) in enumerate(table)]


def fig5(results: dict[str, Any], path: Path) -> dict[str, list[list[Any]]]:
    """Return distributions of adaptive vs greedy IQN at the Fig. 5 instants: per action a
    box plot of its quantile values, its mean (diamond), the chosen action highlighted.

    Returns {"means": [instant][dist] -> [9], "chosen": [instant][dist] -> action},
    read from the drawn markers and highlighted boxes."""
    f5 = results.get("fig5", {})
    if "skipped" in f5 or not f5:
        raise FigureSkipped(f5.get("skipped", "no Fig. 5 data"))
    plt = pyplot()
    instants = f5["instants"]
    fig, axes = plt.subplots(len(instants), 2, figsize=(13, 4.3 * len(instants)),
                             squeeze=False, dpi=DPI, sharey="row")
    drawn: dict[str, list[list[Any]]] = {"means": [], "chosen": []}
    labels = _action_labels()
    for row, inst in enumerate(instants):
        means_row: list[Any] = []
        chosen_row: list[Any] = []
        for col, dist in enumerate(inst["distributions"]):
            ax = axes[row, col]
            z = np.asarray(dist["quantiles"])  # [K, 9]
            bp = ax.boxplot([z[:, a] for a in range(z.shape[1])], positions=range(z.shape[1]),
                            widths=0.6, patch_artist=True, whis=(0, 100),
                            medianprops={"color": "black"})
            means = z.mean(axis=0)
            (dots,) = ax.plot(range(z.shape[1]), means, "D", color="black", ms=5,
                              label="mean", zorder=4)
            highlighted = []
            for a, box in enumerate(bp["boxes"]):
                best = a == int(np.argmax(means))
                box.set_facecolor("gold" if best else "lightsteelblue")
                box.set_edgecolor("darkred" if best else "black")
                box.set_linewidth(2.0 if best else 0.8)
                if best:
                    highlighted.append(a)
            ax.set_xticks(range(z.shape[1]), labels, fontsize=7)
            ax.set_xlabel("action (a in m/s^2, w in rad/s)", fontsize=8)
            if col == 0:
                ax.set_ylabel("return quantiles")
            risk = "Adaptive IQN" if dist["risk"] == "adaptive" else "Greedy IQN"
            ax.set_title(f"{risk}, phi = {dist['cvar']:.2f}: chosen action {highlighted[0]} "
                         f"(gold), diamonds = means", fontsize=9)
            ax.legend(handles=[dots], loc="lower right", fontsize=8)
            ax.grid(axis="y", alpha=0.3)
            means_row.append([float(y) for y in dots.get_ydata()])
            chosen_row.append(highlighted[0])
        clearance = ("clearance >= 10 m" if inst["clearance_m"] is None
                     else f"clearance {inst['clearance_m']:.2f} m")
        axes[row, 0].annotate(
            f"instant {row + 1}: step {inst['step']}, vessel {inst['vessel']}, {clearance}\n"
            f"({inst['why']})", xy=(0, 1.16), xycoords="axes fraction", fontsize=9,
            fontweight="bold")
        drawn["means"].append(means_row)
        drawn["chosen"].append(chosen_row)
    fig.suptitle(f"Fig. 5: return distributions ({f5['logged_run']} run of the Fig. 6 "
                 f"episode, K = {f5['k']} grid quantiles)", fontsize=10)
    fig.tight_layout()
    _save(fig, path)
    return drawn


# -------------------------------------------------------------------------- Fig. 3


def fig3(runs: Sequence[str | Path], path: Path) -> dict[str, Any]:
    """Learning curves of the training runs, through `asvnav.training.plot`'s
    `plot_learning_curves(run_dirs, out_path)` (returns what it drew, or None)."""
    if not runs:
        raise FigureSkipped("no training runs given (--runs RUN_DIR ...)")
    missing = [str(r) for r in runs if not Path(r).is_dir()]
    if missing:
        raise FigureSkipped(f"training run directory not found: {', '.join(missing)}")
    if importlib.util.find_spec("asvnav.training.plot") is None:
        raise FigureSkipped("asvnav.training.plot (learning curves) is not available yet")
    module = importlib.import_module("asvnav.training.plot")
    plot: Callable[..., Any] | None = getattr(module, "plot_learning_curves", None)
    if plot is None:
        raise FigureSkipped("asvnav.training.plot has no plot_learning_curves(run_dirs, out)")
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        out = plot([Path(r) for r in runs], path)
    except Exception as exc:  # a foreign module: report, do not crash the experiment
        raise FigureSkipped(f"plot_learning_curves failed: {type(exc).__name__}: {exc}") from None
    if not path.is_file():
        raise FigureSkipped(f"plot_learning_curves did not write {path}")
    return out if isinstance(out, dict) else {}


# ------------------------------------------------------------------------ all figures


def _save(fig: Any, path: Path) -> None:
    """Save as a 256-colour PNG (about a third of the size of an RGBA one) and close."""
    import io

    import matplotlib.pyplot as plt
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    buf.seek(0)
    with Image.open(buf) as img:
        img.convert("RGB").quantize(colors=256, method=Image.Quantize.MEDIANCUT).save(
            path, optimize=True)


def draw_figures(results: dict[str, Any], out_dir: Path,
                 note: Callable[[str], None] = print) -> tuple[dict[str, Any], dict[str, Any]]:
    """Draw every figure into out_dir. Returns ({fig: {"file": name} or {"skipped": why}},
    {fig: what it drew}); skipped figures are reported through note()."""
    status: dict[str, Any] = {}
    data: dict[str, Any] = {}
    jobs: dict[str, Callable[[Path], Any]] = {
        "fig3": lambda p: fig3(results.get("runs", []), p),
        "fig4": lambda p: fig4(results, p),
        "fig5": lambda p: fig5(results, p),
        "fig6": lambda p: fig6(results, p),
    }
    for name, job in jobs.items():
        path = out_dir / FIGURE_FILES[name]
        try:
            data[name] = job(path)
            status[name] = {"file": FIGURE_FILES[name]}
        except FigureSkipped as exc:
            path.unlink(missing_ok=True)  # never leave a stale figure of an earlier run
            status[name] = {"skipped": str(exc)}
            note(f"{name} skipped: {printable(exc, 500)}")
    return status, data
