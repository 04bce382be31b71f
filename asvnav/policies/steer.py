"""A simple steer-to-goal controller: turn toward the goal, cruise at 1 m/s or more.

It ignores currents and every obstacle, so it is a baseline of what "doing nothing clever"
achieves, and a cheap way to produce realistic observations.
"""

from __future__ import annotations

import numpy as np

from asvnav.policies.base import check_obs


class SteerToGoalPolicy:
    """Turn toward the goal; accelerate below `cruise` m/s, brake above it. No avoidance."""

    name = "steer"

    def __init__(self, cruise: float = 1.5, deadband: float = 0.1) -> None:
        self.cruise = float(cruise)
        self.deadband = float(deadband)

    def act_with_info(self, obs: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """obs [B, 39] -> actions int64 [B], info {"bearing": [B]} (rad, goal in ego frame)."""
        o = check_obs(obs)
        bearing = np.arctan2(o[:, 1], o[:, 0])
        w_idx = np.where(bearing > self.deadband, 2, np.where(bearing < -self.deadband, 0, 1))
        speed = np.hypot(o[:, 2], o[:, 3])
        a_idx = np.where(speed < self.cruise, 2, 1)
        return (a_idx * 3 + w_idx).astype(np.int64), {"bearing": bearing}

    def act(self, obs: np.ndarray) -> np.ndarray:
        """obs [B, 39] -> int64 [B]."""
        return self.act_with_info(obs)[0]
