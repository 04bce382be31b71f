"""Artificial potential field (APF) baseline, batched over observations.

Paper section V, with the reference parameters. Everything happens in the ego frame of
the observation (`asvnav.sim.layout`), where the vessel sits at the origin.

Force on the vessel, for a batch of B observations:

- attraction ``F_att = k_att * goal``;
- each observed static obstacle (centre p, radius r) with clearance
  ``d = |p| - r - robot_radius`` below ``d0`` adds
  ``-k_rep (1/d - 1/d0) |goal|^n / d^2 * p/|p|`` (away from the obstacle) and
  ``-(n/2) k_rep (1/d - 1/d0)^2 |goal|^(n-1) * goal/|goal|``;
- each observed vessel that is approached (``v_ao >= 0``, ``v_ao`` the relative velocity
  projected on the unit vector towards it) adds the same two terms with
  ``r = vessel_radius``, plus ``-k_v v_ao / d * p/|p|``.

The goal-direction term points *away* from the goal. The paper's formula (Ge and Cui's
improved APF) makes it point towards the goal, but the reference controller's decisions
(tests/data/decisions_seed101.json.gz) agree with the away-from-goal sign, 3000 out of
3000, and with the toward-goal sign for only 90.0 % of them. The reference defines
behaviour here, so asvnav keeps its sign.

The force becomes a discrete action with `discretize`: the angular velocity closest to the
heading change from the current velocity direction to F (the angle itself, in rad,
compared with w in rad/s: one second of turning), and the acceleration closest to the
projection of F/m on the velocity direction. Below `min_speed` the vessel must accelerate.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from asvnav.policies.base import check_obs
from asvnav.sim.layout import (
    ACCELERATIONS,
    ANGULAR_VELOCITIES,
    DYNAMIC_DIM,
    DYNAMIC_SLICE,
    N_DYNAMIC,
    N_STATIC,
    PAD_EPS,
    STATIC_DIM,
    STATIC_SLICE,
)

logger = logging.getLogger(__name__)

_ACC = np.asarray(ACCELERATIONS, dtype=np.float64)
_ANG = np.asarray(ANGULAR_VELOCITIES, dtype=np.float64)
#: Index of the largest acceleration: the mandated one below the minimum speed.
_ACC_UP = int(np.argmax(_ACC))
#: Smallest clearance used in the 1/d terms, so that an overlap (d <= 0) still pushes away.
MIN_CLEARANCE = 1e-6


def wrap_angle(angle: np.ndarray) -> np.ndarray:
    """Wrap angles (any shape) into [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def discretize(
    direction: np.ndarray, accel: np.ndarray, vel: np.ndarray, min_speed: float
) -> tuple[np.ndarray, np.ndarray]:
    """Map a desired direction and acceleration to action indices.

    direction: [B, 2] desired direction (any length), accel: [B] desired acceleration
    (m/s^2), vel: [B, 2] current velocity. Returns (actions int64 [B], heading change [B]):
    w is the angular velocity closest to the wrapped heading change from vel to direction,
    a the acceleration closest to accel, forced to the largest one while |vel| < min_speed.
    Ties go to the lower index.
    """
    dtheta = wrap_angle(
        np.arctan2(direction[:, 1], direction[:, 0]) - np.arctan2(vel[:, 1], vel[:, 0])
    )
    w_idx = np.abs(_ANG[None, :] - dtheta[:, None]).argmin(axis=1)
    a_idx = np.abs(_ACC[None, :] - accel[:, None]).argmin(axis=1)
    speed = np.hypot(vel[:, 0], vel[:, 1])
    a_idx = np.where(speed < min_speed, _ACC_UP, a_idx)
    return (a_idx * len(_ANG) + w_idx).astype(np.int64), dtheta


def observed(xy: np.ndarray) -> np.ndarray:
    """[..., 2] slot positions -> bool [...]: True where the slot holds something."""
    return (np.abs(xy[..., 0]) >= PAD_EPS) | (np.abs(xy[..., 1]) >= PAD_EPS)


class APFPolicy:
    """Artificial potential field controller (batched numpy)."""

    name = "apf"

    def __init__(
        self,
        *,
        k_att: float = 50.0,
        k_rep: float = 500.0,
        k_v: float = 1.0,
        n: float = 2.0,
        d0: float = 15.0,
        mass: float = 500.0,
        min_speed: float = 1.0,
        robot_radius: float = 0.8,
        vessel_radius: float = 0.8,
    ) -> None:
        if d0 <= 0 or mass <= 0:
            raise ValueError("d0 and mass must be positive")
        self.k_att = float(k_att)
        self.k_rep = float(k_rep)
        self.k_v = float(k_v)
        self.n = float(n)
        self.d0 = float(d0)
        self.mass = float(mass)
        self.min_speed = float(min_speed)
        self.robot_radius = float(robot_radius)
        self.vessel_radius = float(vessel_radius)

    def __repr__(self) -> str:
        return (
            f"APFPolicy(k_att={self.k_att}, k_rep={self.k_rep}, k_v={self.k_v}, n={self.n}, "
            f"d0={self.d0}, mass={self.mass}, min_speed={self.min_speed})"
        )

    def _position_terms(
        self, p: np.ndarray, radius: np.ndarray, active: np.ndarray, goal: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Repulsion from K objects per observation.

        p: [B, K, 2] positions, radius: [B, K], active: bool [B, K], goal: [B, 2].
        Returns (force [B, 2], unit vectors towards the objects [B, K, 2], clearance
        [B, K], in_range bool [B, K]); inactive or out-of-range objects contribute nothing.
        """
        dist = np.hypot(p[..., 0], p[..., 1])  # [B, K]
        safe = np.where(dist > 0.0, dist, 1.0)
        unit = p / safe[..., None]
        clear = np.maximum(dist - radius - self.robot_radius, MIN_CLEARANCE)
        in_range = active & (clear < self.d0)
        gn = np.hypot(goal[:, 0], goal[:, 1])  # [B]
        goal_unit = goal / np.where(gn > 0.0, gn, 1.0)[:, None]
        inv = 1.0 / clear - 1.0 / self.d0
        away = np.where(in_range, self.k_rep * inv * gn[:, None] ** self.n / clear**2, 0.0)
        along_goal = np.where(
            in_range,
            0.5 * self.n * self.k_rep * inv**2 * gn[:, None] ** (self.n - 1.0),
            0.0,
        )
        force = -(away[..., None] * unit).sum(axis=1)
        force -= along_goal.sum(axis=1)[:, None] * goal_unit
        return force, unit, clear, in_range

    def forces(self, obs: np.ndarray) -> np.ndarray:
        """obs: float [B, 39] (or [39]) -> total force [B, 2] in the ego frame."""
        return self._forces(check_obs(obs))[0]

    def _forces(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """obs [B, 39] -> (force [B, 2], static in-range [B, 5], vessels counted [B, 5])."""
        goal = obs[:, 0:2]
        vel = obs[:, 2:4]
        static = obs[:, STATIC_SLICE].reshape(-1, N_STATIC, STATIC_DIM)
        vessels = obs[:, DYNAMIC_SLICE].reshape(-1, N_DYNAMIC, DYNAMIC_DIM)

        force = self.k_att * goal
        f_static, _, _, s_in = self._position_terms(
            static[..., 0:2], static[..., 2], observed(static[..., 0:2]), goal
        )
        force = force + f_static

        pv = vessels[..., 0:2]
        dist = np.hypot(pv[..., 0], pv[..., 1])
        unit = pv / np.where(dist > 0.0, dist, 1.0)[..., None]
        rel = vel[:, None, :] - vessels[..., 2:4]
        v_ao = (rel * unit).sum(axis=-1)  # [B, 5], >= 0 when approaching
        approaching = observed(pv) & (v_ao >= 0.0)
        radius = np.full(dist.shape, self.vessel_radius)
        f_dyn, unit, clear, v_in = self._position_terms(pv, radius, approaching, goal)
        damp = np.where(v_in, self.k_v * v_ao / clear, 0.0)
        force = force + f_dyn - (damp[..., None] * unit).sum(axis=1)
        return force, s_in, v_in

    def act(self, obs: np.ndarray) -> np.ndarray:
        """obs: float [B, 39] -> int64 [B] action indices in 0..8."""
        return self.act_with_info(obs)[0]

    def act_with_info(self, obs: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """obs [B, 39] -> (actions int64 [B], info).

        info: "force" [B, 2], "heading_change" [B] (rad), "accel_target" [B] (m/s^2),
        "n_static" and "n_vessels" int [B] (objects that contributed a repulsion).
        """
        arr = check_obs(obs)
        force, s_in, v_in = self._forces(arr)
        vel = arr[:, 2:4]
        speed = np.hypot(vel[:, 0], vel[:, 1])
        vel_unit = vel / np.where(speed > 0.0, speed, 1.0)[:, None]
        accel = (force * vel_unit).sum(axis=1) / self.mass
        actions, dtheta = discretize(force, accel, vel, self.min_speed)
        info = {
            "force": force,
            "heading_change": dtheta,
            "accel_target": accel,
            "n_static": s_in.sum(axis=1),
            "n_vessels": v_in.sum(axis=1),
        }
        return actions, info
