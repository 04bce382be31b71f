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
import time
from collections.abc import Sequence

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


_ACC_LIST = tuple(_ACC.tolist())
_ANG_LIST = tuple(_ANG.tolist())
#: Where the pairs (x, y) whose norms APF takes sit in an observation: goal, velocity,
#: the 5 static obstacles, the 5 vessels.
_HYPOT_X = np.array([0, 2] + [STATIC_SLICE.start + STATIC_DIM * j for j in range(N_STATIC)]
                    + [DYNAMIC_SLICE.start + DYNAMIC_DIM * j for j in range(N_DYNAMIC)])
_HYPOT_Y = _HYPOT_X + 1


def _nearest(values: tuple[float, ...], x: float) -> int:
    """Index of the value nearest to x, the first one on a tie (numpy's argmin of |v - x|)."""
    best, gap = 0, abs(values[0] - x)
    for i in range(1, len(values)):
        d = abs(values[i] - x)
        if d < gap:
            best, gap = i, d
    return best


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

    #: The stages of `decide_one`, in order (one mark each when marks are taken).
    ONE_STAGES = ("policy",)

    def decide_one(self, obs: np.ndarray, row: Sequence[float], key: tuple[int, int, int],
                   marks: list[int] | None = None) -> int:
        """One decision on plain floats: the action `act(obs[None])[0]` gives, bit for bit.

        obs: float64 [39], finite; row: the same 39 values as Python floats; key is not
        used. The arithmetic is `act`'s, operation by operation and in the same order
        (numpy's sums over slots start from +0.0 and add in slot order); the square roots
        and angles come from numpy's own hypot and arctan2, so that they are the batched
        path's. If `marks` is a list, `time.perf_counter_ns()` is appended at the end.
        """
        if self.n != 2.0:  # the batched path's gn ** n is gn * gn only for n = 2
            action = int(self.act(obs[None, :])[0])
        else:
            action = self._decide_one(obs, row)
        if marks is not None:
            marks.append(time.perf_counter_ns())
        return action

    def _decide_one(self, obs: np.ndarray, row: Sequence[float]) -> int:
        _, _, accel, dtheta, speed = self.one_terms(obs, row)
        w_idx = _nearest(_ANG_LIST, dtheta)
        a_idx = _ACC_UP if speed < self.min_speed else _nearest(_ACC_LIST, accel)
        return a_idx * len(_ANG_LIST) + w_idx

    def one_terms(self, obs: np.ndarray, row: Sequence[float]
                  ) -> tuple[float, float, float, float, float]:
        """(force x, force y, accel target, heading change, speed) of one observation, as
        `act_with_info` computes them (force, accel_target, heading_change), for n = 2.
        obs float64 [39] finite, row its values as Python floats."""
        norms = np.hypot(obs[_HYPOT_X], obs[_HYPOT_Y]).tolist()  # goal, vel, 5 + 5 objects
        g0, g1, v0, v1 = row[0], row[1], row[2], row[3]
        gn, speed = norms[0], norms[1]
        gden = gn if gn > 0.0 else 1.0
        gu0, gu1 = g0 / gden, g1 / gden
        k_rep, d0, rr = self.k_rep, self.d0, self.robot_radius
        inv_d0 = 1.0 / d0
        gn_n = gn * gn  # gn ** n, n = 2 (numpy squares)
        gn_n1 = gn  # gn ** (n - 1) = gn ** 1.0
        c_along = 0.5 * self.n * k_rep

        def terms(k: int, x: float, y: float, radius: float, active: bool
                  ) -> tuple[float, float, float, float, float, float, bool]:
            """`_position_terms` of one object (norm k): (away * unit_x, away * unit_y,
            along, unit_x, unit_y, clearance, in range)."""
            dist = norms[k]
            safe = dist if dist > 0.0 else 1.0
            ux, uy = x / safe, y / safe
            c = dist - radius - rr
            clear = MIN_CLEARANCE if c < MIN_CLEARANCE else c  # np.maximum keeps a NaN
            in_range = active and clear < d0
            inv = 1.0 / clear - inv_d0
            away = k_rep * inv * gn_n / (clear * clear) if in_range else 0.0
            along = c_along * (inv * inv) * gn_n1 if in_range else 0.0
            return away * ux, away * uy, along, ux, uy, clear, in_range

        fx, fy = self.k_att * g0, self.k_att * g1
        sx = sy = sa = 0.0
        for j in range(N_STATIC):
            i = 4 + STATIC_DIM * j
            x, y = row[i], row[i + 1]
            active = abs(x) >= PAD_EPS or abs(y) >= PAD_EPS
            ax, ay, al = terms(2 + j, x, y, row[i + 2], active)[:3]
            sx += ax
            sy += ay
            sa += al
        fx, fy = fx + (-sx - sa * gu0), fy + (-sy - sa * gu1)
        sx = sy = sa = dx = dy = 0.0
        vr = self.vessel_radius
        for j in range(N_DYNAMIC):
            i = 4 + STATIC_DIM * N_STATIC + DYNAMIC_DIM * j
            x, y = row[i], row[i + 1]
            dist = norms[7 + j]
            safe = dist if dist > 0.0 else 1.0
            v_ao = 0.0 + (v0 - row[i + 2]) * (x / safe) + (v1 - row[i + 3]) * (y / safe)
            active = (abs(x) >= PAD_EPS or abs(y) >= PAD_EPS) and v_ao >= 0.0
            ax, ay, al, ux, uy, clear, in_range = terms(7 + j, x, y, vr, active)
            sx += ax
            sy += ay
            sa += al
            damp = self.k_v * v_ao / clear if in_range else 0.0
            dx += damp * ux
            dy += damp * uy
        fx = fx + (-sx - sa * gu0) - dx
        fy = fy + (-sy - sa * gu1) - dy
        sden = speed if speed > 0.0 else 1.0
        accel = (0.0 + fx * (v0 / sden) + fy * (v1 / sden)) / self.mass
        ang = np.arctan2(np.array((fy, v1)), np.array((fx, v0))).tolist()
        dtheta = (ang[0] - ang[1] + math.pi) % (2.0 * math.pi) - math.pi
        return fx, fy, accel, dtheta, speed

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
