"""Drawing: the current field, vortices, obstacles, starts, goals and trajectories.

matplotlib is an optional extra (`asvnav[viz]`); it is imported only when drawing.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from asvnav.errors import UserError
from asvnav.paths import atomic_path
from asvnav.sim.batch import current_at
from asvnav.sim.scenario import Scenario

VESSEL_COLORS = ["tab:blue", "tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:olive",
                 "tab:cyan", "gold", "navy", "teal"]


def pyplot() -> Any:
    """matplotlib.pyplot with the Agg backend and every text drawn as it is (no mathtext:
    names from files, such as a scenario's "$\\frac$", would fail to draw, and asvnav's
    own texts use none), or a UserError naming the extra to install."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        matplotlib.rcParams["text.parse_math"] = False
        import matplotlib.pyplot as plt
    except ImportError as exc:
        raise UserError("this command draws and needs matplotlib: "
                        "pip install 'asvnav[viz]'") from exc
    return plt


def draw_scenario(ax: Any, sc: Scenario, grid: int = 120, field: bool = True,
                  colorbar: bool = True) -> None:
    """Draw the current field (streamlines coloured by speed), vortices, obstacles, goals."""
    from matplotlib.patches import Circle

    w, h = sc.world.width, sc.world.height
    if field and sc.n_cores:
        xs = np.linspace(0, w, grid)
        ys = np.linspace(0, h, grid)
        X, Y = np.meshgrid(xs, ys)
        uv = current_at(sc, np.column_stack([X.ravel(), Y.ravel()])).reshape(grid, grid, 2)
        speed = np.hypot(uv[..., 0], uv[..., 1])
        from matplotlib.colors import Normalize

        clipped = np.minimum(speed, 3.0)
        strm = ax.streamplot(X, Y, uv[..., 0], uv[..., 1], color=clipped, cmap="Blues",
                             norm=Normalize(vmin=-1.0, vmax=3.0), density=1.4, linewidth=0.8,
                             arrowsize=0.7)
        if colorbar:
            cb = ax.figure.colorbar(strm.lines, ax=ax, fraction=0.046, pad=0.04,
                                    label="current speed (m/s, clipped at 3)")
            cb.ax.set_ylim(0.0, 3.0)
    for (x, y), cw in zip(sc.core_pos, sc.core_clockwise, strict=True):
        ax.add_patch(Circle((x, y), sc.world.r0, color="steelblue", alpha=0.6, zorder=3))
        ax.annotate("", xy=(x + (0.9 if cw else -0.9), y + 1.2), xytext=(x, y + 1.3),
                    arrowprops={"arrowstyle": "->", "color": "steelblue", "lw": 1.2}, zorder=3)
    for (x, y), r in zip(sc.obstacle_pos, sc.obstacle_r, strict=True):
        ax.add_patch(Circle((x, y), r, color="dimgray", zorder=3))
    for i in range(sc.n_vessels):
        c = VESSEL_COLORS[i % len(VESSEL_COLORS)]
        ax.plot(*sc.start[i], "o", color=c, ms=6, zorder=4)
        ax.plot(*sc.goal[i], "*", color=c, ms=12, zorder=4, mec="k", mew=0.5)
    ax.set_xlim(0, w)
    ax.set_ylim(0, h)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def draw_trajectories(ax: Any, trajectories: Sequence[np.ndarray],
                      outcomes: Sequence[str] | None = None, by_outcome: bool = False) -> None:
    """Draw one [T, 2] polyline per vessel; mark collisions with x, timeouts with a square.

    by_outcome colours vessels green (reached the goal) or red (failed) instead of by id.
    """
    for i, traj in enumerate(trajectories):
        traj = np.asarray(traj)
        out = outcomes[i] if outcomes is not None else None
        if by_outcome:
            c = "green" if out == "goal" else "red"
        else:
            c = VESSEL_COLORS[i % len(VESSEL_COLORS)]
        ax.plot(traj[:, 0], traj[:, 1], "-", color=c, lw=1.6, zorder=5)
        if out == "collision":
            ax.plot(*traj[-1], "x", color="red", ms=10, mew=2.5, zorder=6)
        elif out == "timeout":
            ax.plot(*traj[-1], "s", color="red", ms=7, zorder=6, mfc="none", mew=2)


def render_scenario_png(sc: Scenario, out: str | os.PathLike[str],
                        trajectories: Sequence[np.ndarray] = (),
                        outcomes: Sequence[str] | None = None, title: str | None = None) -> Path:
    """Write a PNG of a scenario (and optional trajectories); returns the path."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7.5, 6.5), dpi=110)
    draw_scenario(ax, sc)
    if len(trajectories):
        draw_trajectories(ax, trajectories, outcomes)
    ax.set_title(title or (sc.name or "scenario"))
    fig.tight_layout()
    out = Path(out)
    try:
        with atomic_path(out) as tmp:
            fig.savefig(tmp, format=out.suffix.lstrip(".").lower() or "png")
    finally:
        plt.close(fig)
    return out
