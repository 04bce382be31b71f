"""Reciprocal velocity obstacle (RVO) baseline, batched over observations.

The reference variant, in the ego frame of the observation (`asvnav.sim.layout`):

- preferred velocity: ``v_pref = v_max * goal / (|goal| + eps)``;
- each observed vessel B gives a reciprocal velocity obstacle, a cone with apex
  ``(v_A + v_B) / 2``, axis towards B and half-angle ``asin(R / d)``, ``R = 3.2``,
  ``d = |p_B| + eps`` raised to R when closer;
- each observed static obstacle gives a plain velocity obstacle: apex 0, radius
  ``obstacle_scale * r + obstacle_margin`` (2 * 1.5 * r + 1.6);
- candidates: headings 0, 0.1, 0.2, ... < 2 pi (ego frame) times speeds
  ``0.02 + k * (|v_pref| + eps) / 5`` below ``|v_pref| + eps + 0.02`` (a `numpy.arange`
  grid, so 5 speeds in practice), in that order, then v_pref itself;
- choice: the admissible candidate (inside no cone) nearest to v_pref; if there is none,
  the candidate minimising ``time_weight / tc + |v - v_pref|``, where tc is the smallest
  time to collision over the cones containing the candidate, plus 0.001. Ties go to the
  first candidate in the order above.

``eps = 0.001`` is added to every Euclidean norm, as the reference does.

Cone membership follows the reference's angle test: it compares atan2 angles of the
candidate and of the cone's two edges and handles the wrap at +-pi only when the edges
are more than pi apart. When an object is within its cone radius (half-angle pi/2) that
test selects the intended half plane, the complementary one or nothing, depending on how
the edge angles round. 10 of the 3000 reference decisions depend on this, so it is
reproduced (`in_between`), and the edge angles of such cones are computed with `math`
(the C library), whose last bits the reference has and numpy's atan2/arcsin sometimes
lack (6 decisions depend on that). The hot path uses an equivalent cross-product form of
the same test (equal except exactly on a cone edge) and searches the grid only where
v_pref itself is blocked; the angle form is used for the rare no-admissible fallback.

The chosen velocity becomes an action with `asvnav.policies.apf.discretize`: w closest to
the heading change, a closest to ``(v_new . v_A / |v_A| - |v_A|) / action_dt`` (plain
norms here), acceleration mandated below `min_speed`.

`RVOPolicy.decide_one` is the vessel runtime's single decision (B = 1): the same
arithmetic on plain floats, with numpy left only for the angles and the grid search, and
the same actions as `act` bit for bit (tests/test_decide_one.py).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from typing import cast

import numpy as np

from asvnav.policies.apf import _ACC_LIST, _ACC_UP, _ANG_LIST, _nearest, discretize, observed
from asvnav.policies.base import check_obs
from asvnav.sim.layout import (
    DYNAMIC_DIM,
    DYNAMIC_SLICE,
    N_DYNAMIC,
    N_STATIC,
    PAD_EPS,
    STATIC_DIM,
    STATIC_SLICE,
)

logger = logging.getLogger(__name__)

_TWO_PI = 2.0 * math.pi
#: Cones whose edges are within this of pi apart get their angles from `math` (libm).
_WIDE_TOL = 1e-6


def in_between(tr: np.ndarray, td: np.ndarray, tl: np.ndarray) -> np.ndarray:
    """The reference's cone test on atan2 angles (all broadcastable, values in [-pi, pi]).

    tr, tl: right and left edge angles, td: candidate angle. Returns bool: inside.
    """
    case_a = np.abs(tr - tl) <= math.pi
    inside_a = (tr <= td) & (td <= tl)
    td2 = np.where(td < 0.0, td + _TWO_PI, td)
    inside_b1 = (tr <= td2) & (td2 <= tl + _TWO_PI)
    inside_b2 = (tl <= td2) & (td2 <= tr + _TWO_PI)
    b1 = ~case_a & (tl < 0.0) & (tr > 0.0)
    b2 = ~case_a & (tl > 0.0) & (tr < 0.0)
    return np.where(case_a, inside_a, (b1 & inside_b1) | (b2 & inside_b2))


def _exact_wide_cones(
    pos: np.ndarray,
    radius: np.ndarray,
    dist: np.ndarray,
    valid: np.ndarray,
    left: np.ndarray,
    right: np.ndarray,
) -> None:
    """Recompute, in place, the edge angles of cones about pi wide with libm (`math`).

    For such cones (an object within the cone radius) `in_between` depends on whether
    |right - left| rounds above or below pi, so the last bit matters. numpy's atan2 and
    arcsin differ from the C library's in the last bit for some inputs; the reference
    used the C library's. pos [B, C, 2]; radius, dist, valid, left, right [B, C].
    """
    wide = valid & (np.abs(np.abs(right - left) - math.pi) < _WIDE_TOL)
    for b, c in zip(*np.nonzero(wide), strict=True):
        theta = math.atan2(pos[b, c, 1], pos[b, c, 0])
        half = math.asin(min(radius[b, c] / dist[b, c], 1.0))
        left[b, c] = math.atan2(math.sin(theta + half), math.cos(theta + half))
        right[b, c] = math.atan2(math.sin(theta - half), math.cos(theta - half))


#: Where the cone slots' positions (x, y) sit in an observation, in `cones`' slot order:
#: the 5 vessels, then the 5 static obstacles. int [10, 2].
_POS_INDEX = np.array(
    [[DYNAMIC_SLICE.start + DYNAMIC_DIM * j + c for c in (0, 1)] for j in range(N_DYNAMIC)]
    + [[STATIC_SLICE.start + STATIC_DIM * j + c for c in (0, 1)] for j in range(N_STATIC)]
)
#: Per vessel slot: where its velocity (vx, vy) sits in an observation.
_VEL_AT = tuple(DYNAMIC_SLICE.start + DYNAMIC_DIM * j + 2 for j in range(N_DYNAMIC))
#: Per static slot: where its radius sits in an observation.
_RADIUS_AT = tuple(STATIC_SLICE.start + STATIC_DIM * j + 2 for j in range(N_STATIC))


def _norm(x: np.ndarray, y: np.ndarray, eps: float) -> np.ndarray:
    """Reference norm sqrt(x^2 + y^2) + eps (element-wise)."""
    return np.sqrt(x * x + y * y) + eps


class RVOPolicy:
    """Reciprocal velocity obstacle controller (batched numpy)."""

    name = "rvo"

    def __init__(
        self,
        *,
        v_max: float = 2.0,
        combined_radius: float = 3.2,
        obstacle_scale: float = 3.0,
        obstacle_margin: float = 1.6,
        heading_step: float = 0.1,
        n_speeds: int = 5,
        speed_offset: float = 0.02,
        time_weight: float = 0.2,
        tc_eps: float = 0.001,
        norm_eps: float = 0.001,
        action_dt: float = 0.5,
        min_speed: float = 1.0,
    ) -> None:
        if heading_step <= 0 or n_speeds < 1 or action_dt <= 0:
            raise ValueError("heading_step, n_speeds and action_dt must be positive")
        self.v_max = float(v_max)
        self.combined_radius = float(combined_radius)
        self.obstacle_scale = float(obstacle_scale)
        self.obstacle_margin = float(obstacle_margin)
        self.heading_step = float(heading_step)
        self.n_speeds = int(n_speeds)
        self.speed_offset = float(speed_offset)
        self.time_weight = float(time_weight)
        self.tc_eps = float(tc_eps)
        self.norm_eps = float(norm_eps)
        self.action_dt = float(action_dt)
        self.min_speed = float(min_speed)
        headings = np.arange(0.0, _TWO_PI, self.heading_step)
        self._cos = np.cos(headings)  # [T]
        self._sin = np.sin(headings)

    def __repr__(self) -> str:
        return (
            f"RVOPolicy(v_max={self.v_max}, combined_radius={self.combined_radius}, "
            f"heading_step={self.heading_step}, n_speeds={self.n_speeds})"
        )

    # ----------------------------------------------------------------- geometry
    def preferred_velocity(self, obs: np.ndarray) -> np.ndarray:
        """obs [B, 39] -> v_pref [B, 2]."""
        arr = check_obs(obs)
        g = arr[:, 0:2]
        n = _norm(g[:, 0], g[:, 1], self.norm_eps)
        return g * self.v_max / n[:, None]

    def _speeds(self, v_pref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """v_pref [B, 2] -> (speeds [B, K], valid bool [B, K]) like numpy.arange per row."""
        nv = _norm(v_pref[:, 0], v_pref[:, 1], self.norm_eps)
        step = nv / self.n_speeds
        start = self.speed_offset
        count = np.ceil(((nv + start) - start) / step).astype(np.int64)
        k_max = max(int(count.max()), 1)
        second = start + step  # numpy.arange fills start + i * (second - start)
        delta = second - start
        k = np.arange(k_max, dtype=np.float64)
        speeds = start + k[None, :] * delta[:, None]
        if k_max > 1:
            speeds[:, 1] = second
        valid = np.arange(k_max)[None, :] < count[:, None]
        return speeds, valid

    def candidates(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """obs [B, 39] -> (candidate velocities [B, J, 2], valid bool [B, J]).

        J = T * K + 1: heading-major grid, speed-minor, then v_pref last.
        """
        arr = check_obs(obs)
        v_pref = self.preferred_velocity(arr)
        return self._candidates(v_pref)

    def _candidates(self, v_pref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        speeds, valid = self._speeds(v_pref)
        b, k = speeds.shape
        cx = (speeds[:, None, :] * self._cos[None, :, None]).reshape(b, -1)
        cy = (speeds[:, None, :] * self._sin[None, :, None]).reshape(b, -1)
        cand = np.stack([cx, cy], axis=-1)
        cand = np.concatenate([cand, v_pref[:, None, :]], axis=1)
        valid = np.broadcast_to(valid[:, None, :], (b, len(self._cos), k)).reshape(b, -1)
        valid = np.concatenate([valid, np.ones((b, 1), dtype=bool)], axis=1)
        return cand, valid

    def cones(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        """obs [B, 39] -> cone arrays, C = 10 slots (5 vessels, then 5 static obstacles).

        "apex" [B, C, 2], "right", "left" edge angles [B, C], "dist" [B, C] (raised to the
        radius), "radius" [B, C], "valid" bool [B, C] (slot observed).
        """
        arr = check_obs(obs)
        vel = arr[:, 2:4]
        ves = arr[:, DYNAMIC_SLICE].reshape(-1, N_DYNAMIC, DYNAMIC_DIM)
        sta = arr[:, STATIC_SLICE].reshape(-1, N_STATIC, STATIC_DIM)
        b = arr.shape[0]
        apex = np.concatenate(
            [0.5 * (ves[..., 2:4] + vel[:, None, :]), np.zeros((b, N_STATIC, 2))], axis=1
        )
        pos = np.concatenate([ves[..., 0:2], sta[..., 0:2]], axis=1)
        radius = np.concatenate(
            [
                np.full((b, N_DYNAMIC), self.combined_radius),
                sta[..., 2] * self.obstacle_scale + self.obstacle_margin,
            ],
            axis=1,
        )
        valid = observed(pos)
        dist = _norm(pos[..., 0], pos[..., 1], self.norm_eps)
        dist = np.where(radius > dist, radius, dist)
        theta = np.arctan2(pos[..., 1], pos[..., 0])
        half = np.arcsin(np.minimum(radius / dist, 1.0))
        left = np.arctan2(np.sin(theta + half), np.cos(theta + half))
        right = np.arctan2(np.sin(theta - half), np.cos(theta - half))
        _exact_wide_cones(pos, radius, dist, valid, left, right)
        return {
            "apex": apex,
            "right": right,
            "left": left,
            "dist": dist,
            "radius": radius,
            "valid": valid,
        }

    @staticmethod
    def _arcs(cones: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The set `in_between` accepts, as a counter-clockwise arc of width <= pi.

        Returns (start angle [B, C], end angle [B, C], active bool [B, C]).
        """
        tr, tl = cones["right"], cones["left"]
        case_a = np.abs(tr - tl) <= math.pi
        b1 = ~case_a & (tl < 0.0) & (tr > 0.0)
        b2 = ~case_a & (tl > 0.0) & (tr < 0.0)
        start = np.where(b2, tl, tr)
        end = np.where(b2, tr, tl)
        nonempty = np.where(case_a, tr <= tl, b1 | b2)
        return start, end, cones["valid"] & nonempty

    def blocked(self, obs: np.ndarray, exact: bool = False) -> np.ndarray:
        """obs [B, 39] -> bool [B, J]: candidate lies in some cone.

        exact=False is the fast ray form used by `act`; exact=True applies `in_between`
        to every candidate and cone (slow; for checks).
        """
        arr = check_obs(obs)
        cones = self.cones(arr)
        v_pref = self.preferred_velocity(arr)
        if exact:
            cand, _ = self._candidates(v_pref)
            return cast(np.ndarray, self._contains_exact(cand, cones).any(axis=1))
        return self._blocked_fast(v_pref, cones)

    def _contains_exact(self, cand: np.ndarray, cones: dict[str, np.ndarray]) -> np.ndarray:
        """cand [B, J, 2] -> bool [B, C, J] by the reference angle test."""
        dif = cand[:, None, :, :] - cones["apex"][:, :, None, :]
        td = np.arctan2(dif[..., 1], dif[..., 0])
        inside = in_between(cones["right"][..., None], td, cones["left"][..., None])
        return inside & cones["valid"][..., None]

    @staticmethod
    def _pairs(cones: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The M active (row, cone) pairs, in row order.

        "row" int [M]; arc edge unit vectors "sx", "sy" (start) and "ex", "ey" (end) [M];
        apex "px", "py" [M].
        """
        start, end, active = RVOPolicy._arcs(cones)
        bi, ci = np.nonzero(active)
        s, e = start[bi, ci], end[bi, ci]
        return {
            "row": bi,
            "sx": np.cos(s),
            "sy": np.sin(s),
            "ex": np.cos(e),
            "ey": np.sin(e),
            "px": cones["apex"][bi, ci, 0],
            "py": cones["apex"][bi, ci, 1],
        }

    @staticmethod
    def _pref_blocked(v_pref: np.ndarray, pairs: dict[str, np.ndarray]) -> np.ndarray:
        """v_pref [B, 2] -> bool [B]: v_pref lies in some cone (cross-product form)."""
        row = pairs["row"]
        dx = v_pref[row, 0] - pairs["px"]
        dy = v_pref[row, 1] - pairs["py"]
        # a zero offset has atan2 angle 0 in the reference: test direction (1, 0)
        dx = np.where((dx == 0.0) & (dy == 0.0), 1.0, dx)
        inside = (pairs["sx"] * dy - pairs["sy"] * dx >= 0.0) & (
            dx * pairs["ey"] - dy * pairs["ex"] >= 0.0
        )
        blocked = np.zeros(v_pref.shape[0], dtype=bool)
        blocked[row[inside]] = True
        return blocked

    def _grid_blocked(
        self, speeds: np.ndarray, pairs: dict[str, np.ndarray], rows: np.ndarray
    ) -> np.ndarray:
        """Grid candidates in some cone, for the sorted row indices `rows` [R].

        speeds [B, K] -> bool [R, T * K]. A candidate s * u_t is inside the arc of edges
        e_s, e_e around apex p when cross(e_s, s u - p) >= 0 and cross(s u - p, e_e) >= 0.
        """
        t, k = len(self._cos), speeds.shape[1]
        out = np.zeros((rows.size, t * k), dtype=bool)
        local = np.full(speeds.shape[0], -1)
        local[rows] = np.arange(rows.size)
        sel = np.flatnonzero(local[pairs["row"]] >= 0)
        if sel.size == 0:
            return out
        loc = local[pairs["row"][sel]]
        sx, sy, ex, ey = (pairs[key][sel] for key in ("sx", "sy", "ex", "ey"))
        px, py = pairs["px"][sel], pairs["py"][sel]
        a_s = sx[:, None] * self._sin[None, :] - sy[:, None] * self._cos[None, :]  # [M, T]
        a_e = self._cos[None, :] * ey[:, None] - self._sin[None, :] * ex[:, None]
        k_s = (sx * py - sy * px)[:, None, None]  # [M, 1, 1]
        k_e = (px * ey - py * ex)[:, None, None]
        s = speeds[rows][loc][:, None, :]  # [M, 1, K]
        inside = (s * a_s[:, :, None] >= k_s) & (s * a_e[:, :, None] >= k_e)
        first = np.flatnonzero(np.r_[True, loc[1:] != loc[:-1]])
        out[loc[first]] = np.logical_or.reduceat(inside.reshape(sel.size, t * k), first, axis=0)
        return out

    def _blocked_fast(self, v_pref: np.ndarray, cones: dict[str, np.ndarray]) -> np.ndarray:
        """Ray form of the cone test: bool [B, J] (grid candidates, then v_pref)."""
        speeds, _ = self._speeds(v_pref)
        pairs = self._pairs(cones)
        grid = self._grid_blocked(speeds, pairs, np.arange(v_pref.shape[0]))
        return np.concatenate([grid, self._pref_blocked(v_pref, pairs)[:, None]], axis=1)

    def _fallback(
        self, cand: np.ndarray, valid: np.ndarray, v_pref: np.ndarray, cones: dict[str, np.ndarray]
    ) -> np.ndarray:
        """Rows with no admissible candidate: argmin of time_weight / tc + |v - v_pref|.

        cand [F, J, 2], valid [F, J], v_pref [F, 2], cones sliced to F rows -> index [F].
        """
        inside = self._contains_exact(cand, cones)  # [F, C, J]
        dif = cand[:, None, :, :] - cones["apex"][:, :, None, :]
        td = np.arctan2(dif[..., 1], dif[..., 0])
        mid = 0.5 * (cones["left"] + cones["right"])[..., None]
        small = np.abs(td - mid)
        dist = cones["dist"][..., None]
        perp = np.abs(dist * np.sin(small))
        rad = np.maximum(cones["radius"][..., None], perp)
        big = np.arcsin(np.minimum(perp / rad, 1.0))
        dist_tg = np.maximum(np.abs(dist * np.cos(small)) - np.abs(rad * np.cos(big)), 0.0)
        tc_each = dist_tg / _norm(dif[..., 0], dif[..., 1], self.norm_eps)
        tc = np.where(inside, tc_each, np.inf).min(axis=1) + self.tc_eps  # [F, J]
        gap = _norm(
            cand[..., 0] - v_pref[:, None, 0], cand[..., 1] - v_pref[:, None, 1], self.norm_eps
        )
        cost = np.where(valid, self.time_weight / tc + gap, np.inf)
        return cost.argmin(axis=1)

    # ----------------------------------------------------------------- decisions
    def velocities(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """obs [B, 39] -> (chosen velocity [B, 2], admissible bool [B])."""
        v, adm, _ = self._decide(check_obs(obs))
        return v, adm

    def _decide(self, arr: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        """arr [B, 39] -> (chosen velocity [B, 2], admissible [B], extra info).

        v_pref, the last candidate, is at distance 0 from itself: where it is admissible it
        is the choice (a grid candidate equal to it would be the same velocity), so only
        the rows where it is blocked search the grid.
        """
        b = arr.shape[0]
        cones = self.cones(arr)
        v_pref = self.preferred_velocity(arr)
        speeds, speed_ok = self._speeds(v_pref)
        pairs = self._pairs(cones)
        chosen = v_pref.copy()
        admissible = np.ones(b, dtype=bool)
        rows = np.flatnonzero(self._pref_blocked(v_pref, pairs))
        if rows.size:
            blocked = self._grid_blocked(speeds, pairs, rows)
            s = speeds[rows][:, None, :]
            cx = (s * self._cos[None, :, None]).reshape(rows.size, -1)  # [R, T * K]
            cy = (s * self._sin[None, :, None]).reshape(rows.size, -1)
            valid = np.broadcast_to(
                speed_ok[rows][:, None, :], s.shape[:1] + (len(self._cos),) + s.shape[2:]
            ).reshape(rows.size, -1)
            ok = valid & ~blocked
            gap = _norm(cx - v_pref[rows, 0, None], cy - v_pref[rows, 1, None], self.norm_eps)
            idx = np.where(ok, gap, np.inf).argmin(axis=1)
            found = ok.any(axis=1)
            pick = np.arange(rows.size)[found]
            chosen[rows[found]] = np.stack([cx[pick, idx[found]], cy[pick, idx[found]]], axis=1)
            stuck = rows[~found]
            admissible[stuck] = False
            if stuck.size:
                logger.debug(
                    "rvo: %d of %d observations have no admissible velocity", stuck.size, b
                )
                cand, cvalid = self._candidates(v_pref[stuck])
                sub = {key: val[stuck] for key, val in cones.items()}
                fidx = self._fallback(cand, cvalid, v_pref[stuck], sub)
                chosen[stuck] = cand[np.arange(stuck.size), fidx]
        extra = {"v_pref": v_pref, "n_cones": cones["valid"].sum(axis=1)}
        return chosen, admissible, extra

    def act(self, obs: np.ndarray) -> np.ndarray:
        """obs: float [B, 39] -> int64 [B] action indices in 0..8."""
        return self.act_with_info(obs)[0]

    def act_with_info(self, obs: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """obs [B, 39] -> (actions int64 [B], info).

        info: "velocity" [B, 2] chosen velocity, "admissible" bool [B], "v_pref" [B, 2],
        "heading_change" [B], "accel_target" [B], "n_cones" int [B].
        """
        arr = check_obs(obs)
        chosen, admissible, extra = self._decide(arr)
        vel = arr[:, 2:4]
        speed = np.hypot(vel[:, 0], vel[:, 1])
        unit = vel / np.where(speed > 0.0, speed, 1.0)[:, None]
        accel = ((chosen * unit).sum(axis=1) - speed) / self.action_dt
        actions, dtheta = discretize(chosen, accel, vel, self.min_speed)
        info = {
            "velocity": chosen,
            "admissible": admissible,
            "v_pref": extra["v_pref"],
            "heading_change": dtheta,
            "accel_target": accel,
            "n_cones": extra["n_cones"],
        }
        return actions, info

    # ------------------------------------------------------- one decision (B = 1)
    #: The stages of `decide_one`, in order (one mark each when marks are taken).
    ONE_STAGES = ("policy",)

    def decide_one(self, obs: np.ndarray, row: Sequence[float], key: tuple[int, int, int],
                   marks: list[int] | None = None) -> int:
        """One decision: the action `act(obs[None])[0]` gives, bit for bit, without most of
        the batched path's numpy calls (the vessel runtime's fast path).

        obs: float64 [39], finite; row: the same 39 values as Python floats; key is not
        used. The arithmetic is `act`'s, operation by operation: plain float operations in
        Python, the angles (atan2, asin, sin, cos) and hypot from numpy's own ufuncs on
        arrays laid out as in the batched path, so that they are its bits. A blocked v_pref
        searches the grid with numpy as `act` does, on the one row; the rare observation
        with no admissible velocity takes the batched call. If `marks` is a list,
        `time.perf_counter_ns()` is appended at the end."""
        chosen = self._velocity_one(obs, row)
        if chosen is None:  # no admissible candidate: the batched fallback
            action = int(self.act(obs[None, :])[0])
        else:
            action = self._action_one(obs, row, chosen[0], chosen[1])
        if marks is not None:
            marks.append(time.perf_counter_ns())
        return action

    def _action_one(self, obs: np.ndarray, row: Sequence[float], c0: float, c1: float) -> int:
        """`act_with_info`'s action for the chosen velocity (c0, c1) of one observation."""
        v0, v1 = row[2], row[3]
        speed = float(np.hypot(obs[2:3], obs[3:4])[0])
        sden = speed if speed > 0.0 else 1.0
        accel = ((0.0 + c0 * (v0 / sden) + c1 * (v1 / sden)) - speed) / self.action_dt
        ang = np.arctan2(np.array((c1, v1)), np.array((c0, v0))).tolist()
        dtheta = (ang[0] - ang[1] + math.pi) % (2.0 * math.pi) - math.pi
        w_idx = _nearest(_ANG_LIST, dtheta)
        a_idx = _ACC_UP if speed < self.min_speed else _nearest(_ACC_LIST, accel)
        return a_idx * len(_ANG_LIST) + w_idx

    def _velocity_one(self, obs: np.ndarray, row: Sequence[float]
                      ) -> tuple[float, float] | None:
        """`_decide`'s chosen velocity of one observation, or None where no candidate is
        admissible. obs float64 [39], row its values as Python floats."""
        eps = self.norm_eps
        g0, g1, v0, v1 = row[0], row[1], row[2], row[3]
        n = math.sqrt(g0 * g0 + g1 * g1) + eps
        vp0, vp1 = g0 * self.v_max / n, g1 * self.v_max / n
        # ---- the cones (`cones`): the slots in its order, 5 vessels then 5 obstacles
        pos = obs[_POS_INDEX]  # [10, 2], as the batched path's pos[b]
        xs, ys = pos[:, 0].tolist(), pos[:, 1].tolist()
        radius = [self.combined_radius] * N_DYNAMIC + [
            row[i] * self.obstacle_scale + self.obstacle_margin for i in _RADIUS_AT]
        dist = []
        ratio = []
        for x, y, r in zip(xs, ys, radius, strict=True):
            d = math.sqrt(x * x + y * y) + eps
            d = r if r > d else d
            dist.append(d)
            q = r / d
            ratio.append(q if q < 1.0 else 1.0)  # np.minimum(radius / dist, 1.0)
        theta = np.arctan2(pos[:, 1], pos[:, 0]).tolist()
        half = np.arcsin(np.array(ratio)).tolist()
        # theta + half for the left edges, theta - half for the right ones: one array
        both = np.array([t + h for t, h in zip(theta, half, strict=True)]
                        + [t - h for t, h in zip(theta, half, strict=True)])
        edge = np.arctan2(np.sin(both), np.cos(both)).tolist()
        left, right = edge[:10], edge[10:]
        # ---- the active arcs (`_arcs`, `_pairs`) and their apexes
        starts: list[float] = []
        ends: list[float] = []
        apex: list[tuple[float, float]] = []
        for c in range(N_DYNAMIC + N_STATIC):
            x, y = xs[c], ys[c]
            if not (abs(x) >= PAD_EPS or abs(y) >= PAD_EPS):
                continue
            tl, tr = left[c], right[c]
            if abs(abs(tr - tl) - math.pi) < _WIDE_TOL:  # `_exact_wide_cones`
                th = math.atan2(y, x)
                hf = math.asin(min(radius[c] / dist[c], 1.0))
                tl = math.atan2(math.sin(th + hf), math.cos(th + hf))
                tr = math.atan2(math.sin(th - hf), math.cos(th - hf))
            if abs(tr - tl) <= math.pi:
                if not tr <= tl:
                    continue
                starts.append(tr)
                ends.append(tl)
            elif tl < 0.0 and tr > 0.0:
                starts.append(tr)
                ends.append(tl)
            elif tl > 0.0 and tr < 0.0:
                starts.append(tl)
                ends.append(tr)
            else:
                continue
            if c < N_DYNAMIC:
                i = _VEL_AT[c]
                apex.append((0.5 * (row[i] + v0), 0.5 * (row[i + 1] + v1)))
            else:
                apex.append((0.0, 0.0))
        if not apex:
            return vp0, vp1
        edges = np.array(starts + ends)
        cos_e, sin_e = np.cos(edges).tolist(), np.sin(edges).tolist()
        m = len(apex)
        # ---- v_pref itself (`_pref_blocked`)
        blocked = False
        for j in range(m):
            px, py = apex[j]
            dx, dy = vp0 - px, vp1 - py
            if dx == 0.0 and dy == 0.0:
                dx = 1.0
            if (cos_e[j] * dy - sin_e[j] * dx >= 0.0
                    and dx * sin_e[m + j] - dy * cos_e[m + j] >= 0.0):
                blocked = True
                break
        if not blocked:
            return vp0, vp1
        return self._grid_one(vp0, vp1, apex, cos_e, sin_e)

    def _grid_one(self, vp0: float, vp1: float, apex: list[tuple[float, float]],
                  cos_e: list[float], sin_e: list[float]) -> tuple[float, float] | None:
        """The admissible grid candidate nearest to v_pref (`_decide` on one row), or None.

        apex: the M active cones' apexes; cos_e, sin_e [2M]: their start edges, then their
        end edges."""
        eps = self.norm_eps
        # `_speeds` of one row
        nv = math.sqrt(vp0 * vp0 + vp1 * vp1) + eps
        step = nv / self.n_speeds
        start = self.speed_offset
        count = math.ceil(((nv + start) - start) / step)
        k_max = max(count, 1)
        second = start + step
        delta = second - start
        speeds = [start + float(k) * delta for k in range(k_max)]
        if k_max > 1:
            speeds[1] = second
        s = np.array(speeds)  # [K]
        m = len(apex)
        # `_grid_blocked`: inside an arc when cross(e_s, c - p) >= 0 and cross(c - p, e_e)
        # >= 0, for c = s u_t, i.e. s a_s >= k_s and s a_e >= k_e with a_s = sx sin_t -
        # sy cos_t, k_s = sx py - sy px. For the end edge a_e = -(ex sin_t - ey cos_t) and
        # k_e = -(ex py - ey px) exactly (IEEE negation), so one product for both edges
        # and s a_e >= k_e is s (ex sin_t - ey cos_t) <= ex py - ey px.
        e_c, e_s = np.array(cos_e)[:, None], np.array(sin_e)[:, None]  # [2M, 1]
        cos_t, sin_t = self._cos, self._sin
        a = e_c * sin_t[None, :] - e_s * cos_t[None, :]  # [2M, T]
        k = np.array([c * py - si * px for c, si, (px, py)
                      in zip(cos_e, sin_e, apex + apex, strict=True)])  # [2M]
        # speed-major here ([K, ..., T]: numpy's inner loops run over the long axis); the
        # candidates' order, heading-major, is restored by the transposes below
        prod = s[:, None, None] * a[None, :, :]  # [K, 2M, T]
        inside = (prod[:, :m] >= k[None, :m, None]) & (prod[:, m:] <= k[None, m:, None])
        ok = ~np.logical_or.reduce(inside, axis=1)  # [K, T]
        if count < k_max:
            ok[count:] = False
        if not ok.any():
            return None
        cx = s[:, None] * cos_t[None, :]  # [K, T]
        cy = s[:, None] * sin_t[None, :]
        gx, gy = cx - vp0, cy - vp1
        gap = np.sqrt(gx * gx + gy * gy) + eps
        idx = int(np.where(ok, gap, np.inf).T.argmin())  # first minimum, heading-major
        cx, cy = cx.T, cy.T
        return float(cx.flat[idx]), float(cy.flat[idx])
