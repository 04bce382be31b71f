"""A decentralized, decision-time safety layer ("shield") over any base policy.

Each vessel uses only what a real vessel has: its own 39-value observation, its own past
actions and its own kinematics (the constants of `asvnav.sim.scenario.VesselParams`).
Nothing about other vessels' intentions, and no current field beyond what the vessel
measures itself.

Per decision and vessel:

1. **Memory** (per vessel and episode, keyed by the decision keys (episode, vessel id,
   step)). The vessel's own speed through water is estimated once, from its ground
   velocity, when the memory starts (a new episode, a vessel that joins, a gap in the
   steps); after that it is carried forward exactly through the vessel's own actions with
   the known speed law. Its heading relative to the first decision is carried the same
   way, so that with the goal's position in the ego frame it knows its own position in a
   goal-anchored frame.
2. **Current estimate.** The current where the vessel is = ground velocity minus steering
   velocity (the last sub-step's, which is what the ground velocity is made of). Each
   decision adds one such sample (position, current) to a short history.
3. **Current model** over the horizon (`current=`):
   - ``"constant"``: the measured current, held constant;
   - ``"vortex"``: the single Rankine-free (point) vortex that has the measured current
     and the fitted gradient below, w = u - i v = k / (z - z0), which grows towards its
     centre as a real vortex does (clipped at `MAX_CURRENT`);
   - ``"linear"`` (default): the measured current plus a gradient fitted to the history.
     Outside vortex cores the current field is a potential flow, so its Jacobian is
     symmetric and traceless, J = [[a, b], [b, -a]]: two unknowns, which even a straight
     track identifies. It is fitted by least squares over the history (a closed form).
4. **Prediction.** Each of the 9 first actions, followed by each of the 9 actions held
   constant (81 short trajectories, `horizon` seconds), is integrated with the vessel's
   own kinematics, sub-step by sub-step. Other vessels keep their observed ground
   velocity; obstacles stay put.
5. **Choice.** A first action is *safe* if some follow-up keeps the clearance (distance
   minus both radii) at or above `margin` over the whole horizon. The base policy's action
   is kept when it is safe. Otherwise the safe action the base policy prefers most (its
   Q-values where it has them, else the action nearest to its own in the action table) is
   taken; if none is safe, the action whose first predicted violation comes latest (then
   the largest clearance).

With numba installed (`asvnav[fast]`) the prediction kernel is compiled; without it, the
same function runs as Python (identical results, much slower).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from asvnav.policies.base import Policy, check_obs
from asvnav.sim.kernels import jit
from asvnav.sim.layout import N_ACTIONS, PAD_EPS
from asvnav.sim.scenario import VesselParams

#: Current models of the prediction.
CURRENT_MODELS = ("constant", "linear", "vortex")
#: Decision samples kept per vessel for the gradient fit.
HISTORY = 4
#: Ridge term of the gradient fit (m^2): keeps it small until the samples spread out.
RIDGE = 0.5
#: Predicted currents are clipped to this speed (m/s): the linear model must not run away.
MAX_CURRENT = 4.0
#: Largest |a|, |b| of a fitted gradient (1/s).
MAX_GRADIENT = 1.0
#: Most memories kept; beyond it, the ones not used in the latest call are dropped.
MAX_MEMORIES = 20_000


#: Columns of the per-vessel memory rows (float64): own speed through water after the
#: last action, heading relative to the first decision, last action (-1: none), samples
#: held, then HISTORY sample positions (x, y) and HISTORY currents (u, v), newest first,
#: in the goal-anchored frame.
M_SP, M_THETA, M_ACTION, M_N, M_Q = 0, 1, 2, 3, 4
M_C = M_Q + 2 * HISTORY
MEM_COLS = M_C + 2 * HISTORY


@jit
def vortex_fit(u0, v0, a, b, sx, sy):
    """The point vortex w(z) = u - i v = k / (z - z0) whose current at (sx, sy) is
    (u0, v0) and whose gradient there is J = [[a, b], [b, -a]] (dw/dz = a - i b).
    Returns (Re k, Im k, Re z0, Im z0); needs a, b not both 0."""
    w0 = complex(u0, -v0)
    wp = complex(a, -b)
    z0 = complex(sx, sy) + w0 / wp
    k = -w0 * w0 / wp
    return k.real, k.imag, z0.real, z0.imag


@jit
def _advance(x, y, ch, sh, s, t, cmin, tv, a_cmd, cw, sw, nsub, dt, vmax, k_drag, cx0, cy0,
             j00, j01, j10, j11, sx, sy, max_c, ox, oy, orad, no, px0, py0, pvx, pvy, nv, rv,
             margin, never, vortex, kre, kim, z0x, z0y):
    """Integrate one action (nsub sub-steps) from position (x, y), heading (cos ch, sin sh),
    speed s at time t; the heading turns by (cos cw, sin sw) per sub-step. Tracks the
    smallest clearance cmin and the first time tv it falls below margin."""
    max_c2 = max_c * max_c
    for _ in range(nsub):
        if vortex:
            # w = u - i v = k / (z - z0), the single vortex that fits c0 and J
            dx = x - z0x
            dy = y - z0y
            den = dx * dx + dy * dy
            if den < 1e-12:
                den = 1e-12
            cu = (kre * dx + kim * dy) / den
            cv = -(kim * dx - kre * dy) / den
        else:
            du = x - sx
            dv = y - sy
            cu = cx0 + j00 * du + j01 * dv
            cv = cy0 + j10 * du + j11 * dv
        cm2 = cu * cu + cv * cv
        if cm2 > max_c2:
            f = max_c / math.sqrt(cm2)
            cu *= f
            cv *= f
        x += (s * ch + cu) * dt
        y += (s * sh + cv) * dt
        s += (a_cmd - k_drag * s) * dt
        if s < 0.0:
            s = 0.0
        elif s > vmax:
            s = vmax
        c2 = ch * cw - sh * sw
        sh = sh * cw + ch * sw
        ch = c2
        t += dt
        c = 1e9
        for k in range(no):
            d = math.sqrt((x - ox[k]) ** 2 + (y - oy[k]) ** 2) - orad[k]
            if d < c:
                c = d
        for k in range(nv):
            qx = px0[k] + pvx[k] * t
            qy = py0[k] + pvy[k] * t
            d = math.sqrt((x - qx) ** 2 + (y - qy) ** 2) - rv
            if d < c:
                c = d
        if c < cmin:
            cmin = c
        if c < margin and tv == never:
            tv = t
    return x, y, ch, sh, s, t, cmin, tv


@jit
def _shield_rows(obs, slots, fresh, mem, scores, base_act, dt, nsub, vmax, acc, ang, r_self,
                 r_other, n_steps, margin0, margin_per_current, max_c, model, ridge, max_grad,
                 out_act, out_clear, out_tviol, out_none, out_margin):
    """The safety layer for B decisions.

    obs [B, 39]; slots int [B] memory row per decision (-1: no memory); fresh bool [B]
    (the memory starts now); mem float [S, MEM_COLS], updated in place; scores [B, 9]
    (higher is preferred); base_act int [B]. Writes out_act int [B] (the decision),
    out_clear [B, 9] (predicted clearance of each first action: of the first follow-up
    that keeps the margin, else the best over all follow-ups; 1e9 when nothing is in
    reach), out_tviol [B, 9] (latest first violation over the
    follow-ups, n_steps * nsub * dt + 1 if some follow-up never violates), out_none bool
    [B] (no action is safe), out_margin [B] (the margin applied: margin0 plus
    margin_per_current (s) times the measured current speed)."""
    B = obs.shape[0]
    H = HISTORY
    k_drag = max(acc[0], max(acc[1], acc[2])) / vmax
    never = n_steps * nsub * dt + 1.0
    t_action = nsub * dt
    horizon = n_steps * t_action
    reach0 = horizon * (vmax + max_c)
    ox = np.empty(5)
    oy = np.empty(5)
    orad = np.empty(5)
    px0 = np.empty(5)
    py0 = np.empty(5)
    pvx = np.empty(5)
    pvy = np.empty(5)
    rv = r_self + r_other
    order = np.empty((9, 9), dtype=np.int64)
    for a1 in range(9):
        order[a1, 0] = a1
        i = 1
        if a1 != 4:
            order[a1, 1] = 4
            i = 2
        for f in range(9):
            if f != a1 and f != 4:
                order[a1, i] = f
                i += 1
    for b in range(B):
        vx = obs[b, 2]
        vy = obs[b, 3]
        # ---- own speed and the current where the last sub-step started
        slot = slots[b]
        w_last = 0.0
        theta = 0.0
        sp = min(max(vx, 0.0), vmax)  # estimate when the memory starts
        before = sp
        if slot >= 0 and not fresh[b] and mem[slot, M_ACTION] >= 0:
            la = int(mem[slot, M_ACTION])
            a = acc[la // 3]
            w_last = ang[la % 3]
            s = mem[slot, M_SP]
            before = s
            for _ in range(nsub):
                before = s
                s += (a - k_drag * s) * dt
                if s < 0.0:
                    s = 0.0
                elif s > vmax:
                    s = vmax
            sp = s
            theta = mem[slot, M_THETA] + w_last * t_action
        phi = -w_last * dt
        cx0 = vx - before * math.cos(phi)
        cy0 = vy - before * math.sin(phi)
        sx = -vx * dt
        sy = -vy * dt
        j00 = 0.0
        j01 = 0.0
        if slot >= 0:
            ct = math.cos(theta)
            st = math.sin(theta)
            # sample position (goal at the origin) and current, goal-anchored frame
            qx = -(ct * obs[b, 0] - st * obs[b, 1]) + (ct * sx - st * sy)
            qy = -(st * obs[b, 0] + ct * obs[b, 1]) + (st * sx + ct * sy)
            cwx = ct * cx0 - st * cy0
            cwy = st * cx0 + ct * cy0
            n = 0 if fresh[b] else int(mem[slot, M_N])
            for h in range(H - 1, 0, -1):
                mem[slot, M_Q + 2 * h] = mem[slot, M_Q + 2 * h - 2]
                mem[slot, M_Q + 2 * h + 1] = mem[slot, M_Q + 2 * h - 1]
                mem[slot, M_C + 2 * h] = mem[slot, M_C + 2 * h - 2]
                mem[slot, M_C + 2 * h + 1] = mem[slot, M_C + 2 * h - 1]
            mem[slot, M_Q] = qx
            mem[slot, M_Q + 1] = qy
            mem[slot, M_C] = cwx
            mem[slot, M_C + 1] = cwy
            n = min(n + 1, H)
            mem[slot, M_N] = n
            mem[slot, M_SP] = sp
            mem[slot, M_THETA] = theta
            if model >= 1 and n > 1:
                # potential-flow gradient J = [[a, b], [b, -a]], least squares over the
                # differences to the newest sample (a closed form), with a ridge term
                num_a = 0.0
                num_b = 0.0
                den = ridge
                for h in range(1, n):
                    dqx = mem[slot, M_Q + 2 * h] - qx
                    dqy = mem[slot, M_Q + 2 * h + 1] - qy
                    dcx = mem[slot, M_C + 2 * h] - cwx
                    dcy = mem[slot, M_C + 2 * h + 1] - cwy
                    num_a += dqx * dcx - dqy * dcy
                    num_b += dqy * dcx + dqx * dcy
                    den += dqx * dqx + dqy * dqy
                ga = min(max(num_a / den, -max_grad), max_grad)
                gb = min(max(num_b / den, -max_grad), max_grad)
                # into the ego frame: R(-theta) J R(theta)
                c2 = math.cos(2.0 * theta)
                s2 = math.sin(2.0 * theta)
                j00 = ga * c2 + gb * s2
                j01 = -ga * s2 + gb * c2
        j10 = j01
        j11 = -j00
        # model 2: the single vortex w = k / (z - z0) with the measured w0 = c0 and
        # dw/dz = a - i b at the sample point: z0 = zs + w0 / w', k = -w0^2 / w'
        vortex = model == 2 and j00 * j00 + j01 * j01 > 1e-8
        kre = 0.0
        kim = 0.0
        z0x = 0.0
        z0y = 0.0
        if vortex:
            kre, kim, z0x, z0y = vortex_fit(cx0, cy0, j00, j01, sx, sy)
        margin = margin0 + margin_per_current * math.sqrt(cx0 * cx0 + cy0 * cy0)
        out_margin[b] = margin
        reach = reach0 + margin
        # ---- the objects within reach of the horizon
        no = 0
        for k in range(5):
            x = obs[b, 4 + 3 * k]
            y = obs[b, 5 + 3 * k]
            if abs(x) < PAD_EPS and abs(y) < PAD_EPS:
                continue
            r = obs[b, 6 + 3 * k] + r_self
            if math.sqrt(x * x + y * y) - r > reach:
                continue
            ox[no] = x
            oy[no] = y
            orad[no] = r
            no += 1
        nv = 0
        for k in range(5):
            x = obs[b, 19 + 4 * k]
            y = obs[b, 20 + 4 * k]
            if abs(x) < PAD_EPS and abs(y) < PAD_EPS:
                continue
            u = obs[b, 21 + 4 * k]
            v = obs[b, 22 + 4 * k]
            if math.sqrt(x * x + y * y) - rv > reach + horizon * math.sqrt(u * u + v * v):
                continue
            px0[nv] = x
            py0[nv] = y
            pvx[nv] = u
            pvy[nv] = v
            nv += 1
        if no == 0 and nv == 0:  # nothing in reach: every action is safe
            for a1 in range(9):
                out_clear[b, a1] = 1e9
                out_tviol[b, a1] = never
            out_act[b] = base_act[b]
            out_none[b] = False
            continue
        # ---- 9 first actions x 9 follow-ups
        for a1 in range(9):
            cw = math.cos(ang[a1 % 3] * dt)
            sw = math.sin(ang[a1 % 3] * dt)
            x1, y1, ch1, sh1, s1, t1, cmin1, tv1 = _advance(
                0.0, 0.0, 1.0, 0.0, sp, 0.0, 1e9, never, acc[a1 // 3], cw, sw, nsub, dt,
                vmax, k_drag, cx0, cy0, j00, j01, j10, j11, sx, sy, max_c, ox, oy, orad, no,
                px0, py0, pvx, pvy, nv, rv, margin, never, vortex, kre, kim, z0x, z0y)
            best_c = -1e9
            best_t = 0.0
            for i in range(9):
                # follow-ups in the order: keep the first action, hold, the others; the
                # first one that stays safe settles the first action
                f = order[a1, i]
                x = x1
                y = y1
                ch = ch1
                sh = sh1
                s = s1
                t = t1
                cmin = cmin1
                tv = tv1
                cw = math.cos(ang[f % 3] * dt)
                sw = math.sin(ang[f % 3] * dt)
                for _ in range(1, n_steps):
                    if cmin < best_c and tv < never and tv <= best_t:
                        break  # this follow-up can no longer improve either figure
                    x, y, ch, sh, s, t, cmin, tv = _advance(
                        x, y, ch, sh, s, t, cmin, tv, acc[f // 3], cw, sw, nsub, dt, vmax,
                        k_drag, cx0, cy0, j00, j01, j10, j11, sx, sy, max_c, ox, oy, orad,
                        no, px0, py0, pvx, pvy, nv, rv, margin, never, vortex, kre, kim,
                        z0x, z0y)
                if cmin > best_c:
                    best_c = cmin
                if tv > best_t:
                    best_t = tv
                if n_steps == 1 or cmin >= margin:
                    break
            out_clear[b, a1] = best_c
            out_tviol[b, a1] = best_t
        # ---- the choice
        ba = base_act[b]
        if out_clear[b, ba] >= margin:
            out_act[b] = ba
            out_none[b] = False
            continue
        best = -1
        for a1 in range(9):
            if out_clear[b, a1] >= margin and (best < 0 or scores[b, a1] > scores[b, best]):
                best = a1
        if best >= 0:
            out_act[b] = best
            out_none[b] = False
            continue
        out_none[b] = True
        best = 0
        for a1 in range(1, 9):
            tb = out_tviol[b, best]
            ta = out_tviol[b, a1]
            if ta > tb or (ta == tb and (out_clear[b, a1] > out_clear[b, best] or (
                    out_clear[b, a1] == out_clear[b, best] and
                    scores[b, a1] > scores[b, best]))):
                best = a1
        out_act[b] = best


class _OneShield:
    """Preallocated B = 1 arguments and outputs of the kernel, of the types it was compiled
    for (float64 C arrays, int64, bool), for `ShieldedPolicy.decide_one`."""

    def __init__(self) -> None:
        self.obs = np.zeros((1, 39))
        self.slots = np.zeros(1, dtype=np.int64)
        self.fresh = np.zeros(1, dtype=np.bool_)
        self.scores = np.zeros((1, N_ACTIONS))
        self.base = np.zeros(1, dtype=np.int64)
        self.acts = np.zeros(1, dtype=np.int64)
        self.clear = np.zeros((1, N_ACTIONS))
        self.tviol = np.zeros((1, N_ACTIONS))
        self.none_safe = np.zeros(1, dtype=np.bool_)
        self.margin = np.zeros(1)


class ShieldedPolicy:
    """A base policy behind the safety layer (see the module docstring).

    Decisions with keys (`act_keyed(obs, keys)`, keys int [B, 3] = (episode, vessel id,
    step)) use and update each vessel's memory; `act(obs)` without keys treats every row
    as a vessel seen for the first time (no memory). Not thread-safe.

    Parameters: base policy (None: a layer that only `filter`s decisions taken
    elsewhere); horizon (s) of the prediction; margin (m), the clearance an
    action must keep, plus margin_per_current (s) times the measured current speed (m/s);
    current model ("constant", "linear" or "vortex"); the vessel's own constants
    (`VesselParams`, the paper's by default) and the radius assumed for other vessels.
    """

    def __init__(self, base: Policy | None, horizon: float = 3.0, margin: float = 1.0,
                 current: str = "linear", margin_per_current: float = 0.0,
                 vessel: VesselParams | None = None, other_radius: float = 0.8) -> None:
        vp = vessel if vessel is not None else VesselParams()
        if not (isinstance(horizon, int | float) and math.isfinite(horizon) and
                0 < horizon <= 10):
            raise ValueError(f"shield horizon must be in (0, 10] s, got {horizon!r}")
        if not (isinstance(margin, int | float) and math.isfinite(margin) and
                0 <= margin <= 10):
            raise ValueError(f"shield margin must be in [0, 10] m, got {margin!r}")
        if not (isinstance(margin_per_current, int | float) and
                math.isfinite(margin_per_current) and 0 <= margin_per_current <= 10):
            raise ValueError(f"shield margin_per_current must be in [0, 10] s, got "
                             f"{margin_per_current!r}")
        if current not in CURRENT_MODELS:
            raise ValueError(f"shield current model must be one of "
                             f"{', '.join(CURRENT_MODELS)}, got {current!r}")
        self.base = base
        self.name = f"{base.name}+shield" if base is not None else "shield"
        self.horizon = float(horizon)
        self.margin = float(margin)
        self.margin_per_current = float(margin_per_current)
        self.current = current
        self.vp = vp
        self.other_radius = float(other_radius)
        self.t_action = vp.dt * vp.n_sub
        self.n_steps = max(1, int(round(self.horizon / self.t_action)))
        self._acc = np.asarray(vp.a, dtype=np.float64)
        self._ang = np.asarray(vp.w, dtype=np.float64)
        self._table = np.array([(vp.a[i // 3], vp.w[i % 3]) for i in range(N_ACTIONS)])
        # action-table distance, for base policies without Q-values
        span = np.array([max(np.ptp(self._acc), 1e-9), max(np.ptp(self._ang), 1e-9)])
        d = np.abs(self._table[:, None, :] - self._table[None, :, :]) / span
        self._near = -(d.sum(-1)) - 1e-3 * np.arange(N_ACTIONS)[None, :]  # [9, 9]
        self._has_scores = hasattr(base, "act_scores")
        #: The kernel's constant arguments (between base_act and the outputs).
        self._kernel_args = (
            float(vp.dt), int(vp.n_sub), float(vp.max_speed), self._acc, self._ang,
            float(vp.r), self.other_radius, self.n_steps, self.margin,
            self.margin_per_current, MAX_CURRENT, CURRENT_MODELS.index(self.current), RIDGE,
            MAX_GRADIENT)
        self._one = _OneShield()
        self._slots: dict[tuple[int, int], int] = {}
        self._alloc(64)
        self._warm_up()
        self.interventions = 0
        """Decisions changed by the layer so far."""
        self.decisions = 0
        """Decisions taken so far."""
        self.last_changed = np.zeros(0, dtype=bool)
        """bool [B]: which decisions of the latest call the layer changed."""
        self.last_none_safe = np.zeros(0, dtype=bool)
        """bool [B]: which decisions of the latest call saw no safe action."""
        self.memory_starts = 0
        """Memories started afresh (a new episode, a vessel that joins, a gap in steps)."""

    def _warm_up(self) -> None:
        """Compile (or load from numba's cache) the kernel now, not at the first decision."""
        obs = np.zeros((1, 39))
        obs[0, 0], obs[0, 4:7] = 10.0, (3.0, 0.0, 1.0)
        _shield_rows(obs, np.full(1, -1, dtype=np.int64), np.ones(1, dtype=np.bool_),
                     self._mem, np.zeros((1, N_ACTIONS)), np.zeros(1, dtype=np.int64),
                     float(self.vp.dt), int(self.vp.n_sub), float(self.vp.max_speed),
                     self._acc, self._ang, float(self.vp.r), self.other_radius, self.n_steps,
                     self.margin, self.margin_per_current, MAX_CURRENT,
                     CURRENT_MODELS.index(self.current), RIDGE, MAX_GRADIENT,
                     np.zeros(1, dtype=np.int64), np.zeros((1, N_ACTIONS)),
                     np.zeros((1, N_ACTIONS)), np.zeros(1, dtype=np.bool_), np.zeros(1))

    # ----------------------------------------------------------------- memory

    def _alloc(self, n: int) -> None:
        self._mem = np.zeros((n, MEM_COLS))
        self._mem[:, M_ACTION] = -1.0
        self._last_step = np.full(n, -2, dtype=np.int64)  # step of the last decision
        self._free = list(range(n - 1, -1, -1))

    def _grow(self) -> None:
        n = len(self._mem)
        mem, last = self._mem, self._last_step
        self._alloc(2 * n)
        self._mem[:n], self._last_step[:n] = mem, last
        self._free = list(range(2 * n - 1, n - 1, -1))

    def reset(self, vessels: np.ndarray | None = None) -> None:
        """Forget every memory, or those of `vessels` int [n, 2] (episode, vessel id)."""
        if vessels is None:
            self._slots.clear()
            self._alloc(64)
            return
        for ep, vid in np.asarray(vessels, dtype=np.int64).reshape(-1, 2).tolist():
            slot = self._slots.pop((ep, vid), None)
            if slot is not None:
                self._free.append(slot)

    @property
    def memories(self) -> int:
        """Vessels (episode, id) with a memory."""
        return len(self._slots)

    def _slot_of(self, ep: int, vid: int) -> int:
        """The memory row of vessel (episode, id); a new one (no step yet) if it has none."""
        slot = self._slots.get((ep, vid))
        if slot is None:
            if not self._free:
                self._grow()
            slot = self._free.pop()
            self._slots[(ep, vid)] = slot
            self._last_step[slot] = -2
        return slot

    def _slots_for(self, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(slot [B], fresh bool [B]) for key rows [B, 3]; a memory (re)starts when it is
        new or its step does not follow the previous one."""
        rows = keys.tolist()
        slots = np.empty(len(rows), dtype=np.int64)
        if len(self._slots) > MAX_MEMORIES:
            keep = {(r[0], r[1]) for r in rows}
            for k in [k for k in self._slots if k not in keep]:
                self._free.append(self._slots.pop(k))
        for i, (ep, vid, _step) in enumerate(rows):
            slots[i] = self._slot_of(ep, vid)
        fresh = self._last_step[slots] != keys[:, 2] - 1
        return slots, fresh

    # ---------------------------------------------------------------- decisions

    def _base(self, obs: np.ndarray, keys: np.ndarray | None
              ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        """(base actions int [B], preference scores [B, 9], base info)."""
        base = self.base
        if base is None:
            raise TypeError("this safety layer has no base policy: use filter()")
        info: dict[str, np.ndarray] = {}
        scores = None
        if self._has_scores:
            acts, scores = base.act_scores(obs, keys)  # type: ignore[attr-defined]
        elif keys is not None and hasattr(base, "act_keyed"):
            acts = base.act_keyed(obs, keys)  # type: ignore[attr-defined]
        else:
            acts, info = base.act_with_info(obs)
            scores = info.get("q")
        acts = np.asarray(acts, dtype=np.int64)
        if scores is None:
            scores = self._near[acts]
        return acts, np.ascontiguousarray(scores, dtype=np.float64), info

    def _decide(self, obs: np.ndarray, keys: np.ndarray | None, want_info: bool = False
                ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        obs = check_obs(obs)
        B = len(obs)
        if keys is not None:
            keys = np.asarray(keys, dtype=np.int64)
            if keys.shape != (B, 3):
                raise ValueError(f"keys must have shape [B, 3] = [{B}, 3], got {keys.shape}")
            slots, fresh = self._slots_for(keys)
        else:
            slots, fresh = np.full(B, -1, dtype=np.int64), np.ones(B, dtype=bool)
        base_act, scores, info = self._base(obs, keys)
        acts, changed, clear, none_safe, margin = self._apply(obs, keys, slots, fresh,
                                                              base_act, scores)
        if want_info:
            info = dict(info)
            info.update(shield_safe=clear >= margin[:, None], shield_clearance=clear,
                        shield_margin=margin,
                        shield_none_safe=none_safe, shield_changed=changed,
                        base_action=base_act)
        return acts, info

    def _apply(self, obs: np.ndarray, keys: np.ndarray | None, slots: np.ndarray,
               fresh: np.ndarray, base_act: np.ndarray, scores: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Run the kernel on checked rows; update memories and counters. Returns (actions
        [B], changed [B], clearance [B, 9], none_safe [B], margin [B])."""
        B = len(obs)
        acts = np.empty(B, dtype=np.int64)
        clear = np.empty((B, N_ACTIONS))
        tviol = np.empty((B, N_ACTIONS))
        none_safe = np.empty(B, dtype=np.bool_)
        margin = np.empty(B)
        vp = self.vp
        # a writeable float64 C array: the type the kernel was compiled for (a read-only
        # one, e.g. decoded from a message, would make numba compile another version)
        obs = np.array(obs, dtype=np.float64, order="C")
        _shield_rows(obs, slots, fresh, self._mem, scores, base_act,
                     float(vp.dt), int(vp.n_sub), float(vp.max_speed), self._acc, self._ang,
                     float(vp.r), self.other_radius, self.n_steps, self.margin,
                     self.margin_per_current, MAX_CURRENT,
                     CURRENT_MODELS.index(self.current), RIDGE,
                     MAX_GRADIENT, acts, clear, tviol, none_safe, margin)
        held = ~np.isfinite(scores).all(axis=1)
        if held.any():  # the base policy held on a non-finite value: the hold stands
            acts[held] = base_act[held]
        if keys is not None:
            self._mem[slots, M_ACTION] = acts
            self._last_step[slots] = keys[:, 2]
        changed = acts != base_act
        self.last_changed = changed
        self.last_none_safe = none_safe
        self.memory_starts += int(np.count_nonzero(fresh & (slots >= 0)))
        self.decisions += B
        self.interventions += int(changed.sum())
        return acts, changed, clear, none_safe, margin

    def filter(self, obs: np.ndarray, keys: np.ndarray, base_act: np.ndarray,
               scores: np.ndarray) -> np.ndarray:
        """Shield decisions taken elsewhere (e.g. by a network in training): obs float
        [B, 39], keys int [B, 3] (episode, vessel id, step), the proposed actions int [B]
        and the proposer's preference scores float [B, 9] (higher is preferred). Returns
        the actions int64 [B]; `last_changed` and `last_none_safe` tell what happened. The
        base policy is not called."""
        obs = check_obs(obs)
        B = len(obs)
        keys = np.asarray(keys, dtype=np.int64)
        base_act = np.asarray(base_act, dtype=np.int64)
        scores = np.ascontiguousarray(scores, dtype=np.float64)
        if keys.shape != (B, 3) or base_act.shape != (B,) or scores.shape != (B, N_ACTIONS):
            raise ValueError(f"filter needs keys [B, 3], base_act [B], scores [B, 9] for "
                             f"B = {B}, got {keys.shape}, {base_act.shape}, {scores.shape}")
        if B and not ((base_act >= 0) & (base_act < N_ACTIONS)).all():
            raise ValueError("filter: base actions must be in [0, 9)")
        slots, fresh = self._slots_for(keys)
        return self._apply(obs, keys, slots, fresh, base_act, scores)[0]

    def act(self, obs: np.ndarray) -> np.ndarray:
        """obs float [B, 39] -> int64 [B] actions (no memory: every row is a new vessel)."""
        return self._decide(obs, None)[0]

    @property
    def ONE_STAGES(self) -> tuple[str, ...]:  # noqa: N802 (the policies' class constant)
        """The stages of `decide_one`: the base policy's, then "shield" (one "policy" stage
        when the base policy has no `decide_one`: the batched call does it all)."""
        if not hasattr(self.base, "decide_one"):
            return ("policy",)
        return tuple(getattr(self.base, "ONE_STAGES", ("policy",))) + ("shield",)

    def decide_one(self, obs: np.ndarray, row: Sequence[float], key: tuple[int, int, int],
                   marks: list[int] | None = None) -> int:
        """One keyed decision, with the memory of key (episode, vessel id, step): the action
        `act_keyed(obs[None], [key])[0]` gives, with the same memory, counters,
        `last_changed` and `last_none_safe`. obs float64 [39] finite, row its values as
        Python floats, 0 <= step < 2**63. Uses the base policy's `decide_one` when it has
        one. If `marks` is a list, the base policy's marks are followed by one at the end.
        """
        base: Any = self.base
        if base is None or not hasattr(base, "decide_one"):  # (no base: act_keyed raises)
            act = int(self.act_keyed(obs[None, :], np.array([key], dtype=np.int64))[0])
            if marks is not None:
                marks.append(time.perf_counter_ns())
            return act
        ep, vid, step = key
        if len(self._slots) > MAX_MEMORIES:  # as `_slots_for`: keep only this vessel's
            for k in [k for k in self._slots if k != (ep, vid)]:
                self._free.append(self._slots.pop(k))
        slot = self._slot_of(ep, vid)
        fresh = int(self._last_step[slot]) != step - 1
        base_act = int(base.decide_one(obs, row, key, marks))
        one = self._one
        if self._has_scores:
            scores = one.scores
            scores[0] = base.q_one
            finite = math.isfinite(sum(scores[0].tolist())) or bool(np.isfinite(scores).all())
        else:
            one.scores[0] = self._near[base_act]
            finite = True
        one.obs[0] = obs
        one.slots[0] = slot
        one.fresh[0] = fresh
        one.base[0] = base_act
        _shield_rows(one.obs, one.slots, one.fresh, self._mem, one.scores, one.base,
                     *self._kernel_args, one.acts, one.clear, one.tviol, one.none_safe,
                     one.margin)
        act = int(one.acts[0]) if finite else base_act  # a hold on non-finite values stands
        self._mem[slot, M_ACTION] = act
        self._last_step[slot] = step
        changed = act != base_act
        self.last_changed = np.array([changed])
        self.last_none_safe = one.none_safe.copy()
        self.memory_starts += fresh
        self.decisions += 1
        self.interventions += changed
        if marks is not None:
            marks.append(time.perf_counter_ns())
        return act

    def act_keyed(self, obs: np.ndarray, keys: np.ndarray) -> np.ndarray:
        """Like `act`, with the memories of keys int [B, 3] (episode, vessel id, step)."""
        return self._decide(obs, keys)[0]

    def act_with_info(self, obs: np.ndarray, keys: np.ndarray | None = None
                      ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Like `act_keyed` (or `act`), plus the base policy's info and: shield_safe bool
        [B, 9] (which first actions are safe), shield_clearance [B, 9] (predicted clearance
        of each first action, m: with the first follow-up found to keep the margin, else
        the best follow-up; 1e9 when nothing is in reach),
        shield_none_safe bool [B], shield_changed bool [B], base_action int [B]."""
        return self._decide(obs, keys, want_info=True)

    def trajectories(self, obs: np.ndarray) -> np.ndarray:
        """Predicted ego-frame positions [9, 9, n_steps * n_sub + 1, 2] of the 81
        trajectories of one observation [39], as a vessel without memory sees them (speed
        from the ground velocity, measured current held constant). For figures."""
        o = check_obs(obs)[0]
        vp = self.vp
        k = float(self._acc.max()) / vp.max_speed
        s0 = min(max(float(o[2]), 0.0), vp.max_speed)
        cu, cv = float(o[2]) - s0, float(o[3])
        n = self.n_steps * int(vp.n_sub)
        out = np.zeros((N_ACTIONS, N_ACTIONS, n + 1, 2))
        for a1 in range(N_ACTIONS):
            for f in range(N_ACTIONS):
                x = y = th = 0.0
                s = s0
                for i in range(n):
                    a = a1 if i < vp.n_sub else f
                    x += (s * math.cos(th) + cu) * vp.dt
                    y += (s * math.sin(th) + cv) * vp.dt
                    s = min(max(s + (self._acc[a // 3] - k * s) * vp.dt, 0.0), vp.max_speed)
                    th += self._ang[a % 3] * vp.dt
                    out[a1, f, i + 1] = (x, y)
        return out

    # ------------------------------------------------------------ pass-throughs

    @property
    def model_id(self) -> str:
        """The base policy's model id (or its name)."""
        if self.base is None:
            return self.name
        return str(getattr(self.base, "model_id", "") or self.base.name)

    def swap_model(self, new: Any) -> None:
        """Swap the base policy's model; the memories are kept."""
        if self.base is None:
            raise TypeError("this safety layer has no base policy to swap")
        self.base.swap_model(new)  # type: ignore[attr-defined]

    def __getattr__(self, name: str) -> Any:
        # model, K, seed, ... of the base policy (only called for missing attributes)
        if name.startswith("_") or name == "base":
            raise AttributeError(name)
        return getattr(self.base, name)


#: make_policy parameters that configure the shield (prefix "shield_").
SHIELD_PARAMS = ("shield_horizon", "shield_margin", "shield_current",
                 "shield_margin_per_current")


def split_shield_params(params: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """(base policy params, ShieldedPolicy params) of a make_policy call."""
    base = {k: v for k, v in params.items() if not k.startswith("shield_")}
    shield = {k[len("shield_"):]: v for k, v in params.items() if k.startswith("shield_")}
    unknown = sorted(set(params) - set(base) - set(SHIELD_PARAMS))
    if unknown:
        raise ValueError(f"unknown shield parameters {', '.join(unknown)}; "
                         f"use {', '.join(SHIELD_PARAMS)}")
    return base, shield
