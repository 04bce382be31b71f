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
   - ``"linear"``: the measured current plus a gradient fitted to the history.
     Outside vortex cores the current field is a potential flow, so its Jacobian is
     symmetric and traceless, J = [[a, b], [b, -a]]: two unknowns, which even a straight
     track identifies. It is fitted by least squares over the newest 4 samples (a closed
     form);
   - ``"learned"``: the field a small network (asvnav.policies.current_model) predicts on
     a grid around the vessel from the newest 8 samples;
   - ``"linear+learned"`` (default): both; an action is safe only if it is safe under
     both, and where none is, the learned field decides alone.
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
from asvnav.policies.current_model import CurrentPredictor, load_current_model
from asvnav.sim import kernels as _kernels
from asvnav.sim.kernels import jit
from asvnav.sim.layout import N_ACTIONS, PAD_EPS
from asvnav.sim.scenario import VesselParams

#: Current models of the prediction.
CURRENT_MODELS = ("constant", "linear", "vortex", "learned", "linear+learned")
#: Models that need the learned current predictor.
LEARNED_MODELS = ("learned", "linear+learned")
#: Decision samples kept per vessel (the learned current predictor's input).
HISTORY = 8
#: The newest of them used by the gradient fit.
FIT_HISTORY = 4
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
#: No given current field (see `ShieldedPolicy.oracle_field`).
_NO_FIELD = np.zeros((1, 1, 4))
_NO_GRID = np.zeros((1, 2, 2, 2))
_NO_DONE = np.zeros((1, 2, 2), dtype=np.bool_)
_NO_HID = np.zeros((1, 8), dtype=np.float32)
_NO_W2G = np.zeros((2, 2, 2, 8), dtype=np.float32)
_NO_B2G = np.zeros((2, 2, 2))
_NO_FEAT = np.zeros((0, HISTORY, 4))
_NO_MASK = np.zeros((0, HISTORY))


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


#: Current sources of one prediction pass (`_advance`'s `mode`).
SRC_LINEAR, SRC_VORTEX, SRC_GRID, SRC_FIELD = 0, 1, 2, 3


#: Bound of the predictor's input values (m, m/s): far beyond any real one, it keeps a
#: hostile observation's values from overflowing the network's float32.
FEATURE_BOUND = 1e4


@jit
def _bound(v):
    """v clipped to [-FEATURE_BOUND, FEATURE_BOUND] (a NaN gives -FEATURE_BOUND)."""
    if v < FEATURE_BOUND:
        return v if v > -FEATURE_BOUND else -FEATURE_BOUND
    return FEATURE_BOUND


@jit
def _grid_point(grd, done, hid, w2g, b2g, i, j):
    """Fill grid point (i, j) of grd [G, G, 2] from the predictor's last hidden layer
    hid float32 [H] and its output weights w2g float32 [G, G, 2, H], biases b2g [G, G, 2],
    unless done [G, G] says it is filled. Eight partial sums of exact float64 products
    (np.float64, not float(), which numba leaves float32), the same in Python and
    compiled."""
    if done[i, j]:
        return
    H = hid.shape[0]
    for c in range(2):
        w = w2g[i, j, c]
        a0 = a1 = a2 = a3 = a4 = a5 = a6 = a7 = 0.0
        k = 0
        while k + 8 <= H:
            a0 += np.float64(hid[k]) * np.float64(w[k])
            a1 += np.float64(hid[k + 1]) * np.float64(w[k + 1])
            a2 += np.float64(hid[k + 2]) * np.float64(w[k + 2])
            a3 += np.float64(hid[k + 3]) * np.float64(w[k + 3])
            a4 += np.float64(hid[k + 4]) * np.float64(w[k + 4])
            a5 += np.float64(hid[k + 5]) * np.float64(w[k + 5])
            a6 += np.float64(hid[k + 6]) * np.float64(w[k + 6])
            a7 += np.float64(hid[k + 7]) * np.float64(w[k + 7])
            k += 8
        while k < H:
            a0 += np.float64(hid[k]) * np.float64(w[k])
            k += 1
        grd[i, j, c] = b2g[i, j, c] + (((a0 + a1) + (a2 + a3)) + ((a4 + a5) + (a6 + a7)))
    done[i, j] = True


@jit
def _advance(x, y, ch, sh, s, t, cmin, tv, a_cmd, cw, sw, nsub, dt, vmax, k_drag, st, max_c,
             ox, oy, orad, no, px0, py0, pvx, pvy, nv, rv, margin, never, mode, grd, done, hid,
             w2g, b2g, g0, gs, fld, nf):
    """Integrate one action (nsub sub-steps) from position (x, y), heading (cos ch, sin sh),
    speed s at time t; the heading turns by (cos cw, sin sw) per sub-step. Tracks the
    smallest clearance cmin and the first time tv it falls below margin. The current comes
    from `mode`: SRC_LINEAR c0 + J (p - ps) (st: the row's state, see `_shield_prepare`),
    SRC_VORTEX the fitted point vortex, SRC_GRID the predicted grid grd [G, G, 2]
    (bilinear, held at its border; its points are computed when first read, see
    `_grid_point`), SRC_FIELD nf Rankine vortices fld [nf, 4]."""
    max_c2 = max_c * max_c
    cx0 = st[ST_CX]
    cy0 = st[ST_CY]
    sx = st[ST_SX]
    sy = st[ST_SY]
    j00 = st[ST_JA]
    j01 = st[ST_JB]
    ng = grd.shape[0]
    for _ in range(nsub):
        if mode == SRC_FIELD:
            # Rankine vortices (fld rows: centre x, y, signed circulation / 2 pi, core
            # radius), as the simulator computes them
            cu = 0.0
            cv = 0.0
            for q in range(nf):
                dx = fld[q, 0] - x
                dy = fld[q, 1] - y
                d2 = dx * dx + dy * dy
                r2 = fld[q, 3] * fld[q, 3]
                if d2 == 0.0:
                    continue
                g = fld[q, 2] / (d2 if d2 > r2 else r2)
                cu -= g * dy
                cv += g * dx
        elif mode == SRC_GRID:
            # held at the border; a non-finite position (from hostile inputs) reads the
            # first point, never outside the grid
            fx = (x - g0) / gs
            fy = (y - g0) / gs
            fx = min(fx, ng - 1.000001) if fx > 0.0 else 0.0
            fy = min(fy, ng - 1.000001) if fy > 0.0 else 0.0
            i = int(fx)
            j = int(fy)
            tx = fx - i
            ty = fy - j
            if not (done[i, j] and done[i + 1, j] and done[i, j + 1] and
                    done[i + 1, j + 1]):
                _grid_point(grd, done, hid, w2g, b2g, i, j)
                _grid_point(grd, done, hid, w2g, b2g, i + 1, j)
                _grid_point(grd, done, hid, w2g, b2g, i, j + 1)
                _grid_point(grd, done, hid, w2g, b2g, i + 1, j + 1)
            w00 = (1.0 - tx) * (1.0 - ty)
            w10 = tx * (1.0 - ty)
            w01 = (1.0 - tx) * ty
            w11 = tx * ty
            cu = (w00 * grd[i, j, 0] + w10 * grd[i + 1, j, 0] + w01 * grd[i, j + 1, 0] +
                  w11 * grd[i + 1, j + 1, 0])
            cv = (w00 * grd[i, j, 1] + w10 * grd[i + 1, j, 1] + w01 * grd[i, j + 1, 1] +
                  w11 * grd[i + 1, j + 1, 1])
        elif mode == SRC_VORTEX:
            # w = u - i v = k / (z - z0), the single vortex that fits c0 and J
            dx = x - st[ST_Z0X]
            dy = y - st[ST_Z0Y]
            den = dx * dx + dy * dy
            if den < 1e-12:
                den = 1e-12
            cu = (st[ST_KRE] * dx + st[ST_KIM] * dy) / den
            cv = -(st[ST_KIM] * dx - st[ST_KRE] * dy) / den
        else:
            du = x - sx
            dv = y - sy
            cu = cx0 + j00 * du + j01 * dv
            cv = cy0 + j01 * du - j00 * dv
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
        if c < cmin or c != c:
            cmin = c  # a NaN (from hostile inputs) sticks: unsafe
        if (c < margin or c != c) and tv == never:
            tv = t
    return x, y, ch, sh, s, t, cmin, tv


@jit
def _first_action(a1, order, sp, st, mode, dt, nsub, n_steps, vmax, acc, ang, k_drag, max_c,
                  ox, oy, orad, no, px0, py0, pvx, pvy, nv, rv, margin, never, grd, done, hid,
                  w2g, b2g, g0, gs, fld, nf):
    """First action a1 then its follow-ups (order [9, 9]: keep it, hold, the others) under
    one current model, until one keeps the margin. Returns (clearance: of that follow-up,
    else the best over all; latest first violation over the follow-ups tried)."""
    cw = math.cos(ang[a1 % 3] * dt)
    sw = math.sin(ang[a1 % 3] * dt)
    x1, y1, ch1, sh1, s1, t1, cmin1, tv1 = _advance(
        0.0, 0.0, 1.0, 0.0, sp, 0.0, 1e9, never, acc[a1 // 3], cw, sw, nsub, dt, vmax,
        k_drag, st, max_c, ox, oy, orad, no, px0, py0, pvx, pvy, nv, rv, margin, never,
        mode, grd, done, hid, w2g, b2g, g0, gs, fld, nf)
    best_c = -1e9
    best_t = 0.0
    for i in range(9):
        # the first follow-up that stays safe settles the first action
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
                x, y, ch, sh, s, t, cmin, tv, acc[f // 3], cw, sw, nsub, dt, vmax, k_drag,
                st, max_c, ox, oy, orad, no, px0, py0, pvx, pvy, nv, rv, margin, never,
                mode, grd, done, hid, w2g, b2g, g0, gs, fld, nf)
        if cmin > best_c:
            best_c = cmin
        if tv > best_t:
            best_t = tv
        if n_steps == 1 or cmin >= margin:
            break
    return best_c, best_t


#: Columns of a row's state (`_shield_prepare`): own speed, current c0 (ego frame) where the
#: last sub-step started, that point (sx, sy), the gradient (a, b) of J = [[a, b], [b, -a]]
#: (ego frame), and the fitted vortex (Re k, Im k, Re z0, Im z0), if any (ST_VORTEX = 1).
ST_SP, ST_CX, ST_CY, ST_SX, ST_SY, ST_JA, ST_JB, ST_VORTEX = 0, 1, 2, 3, 4, 5, 6, 7
ST_KRE, ST_KIM, ST_Z0X, ST_Z0Y = 8, 9, 10, 11
ST_COLS = 12


@jit
def _shield_prepare(obs, slots, fresh, mem, dt, nsub, vmax, acc, ang, model, ridge, max_grad,
                    state, feat, fmask):
    """Each decision's own state, from its observation and memory (updated in place).

    obs [B, 39]; slots int [B] memory row per decision (-1: no memory); fresh bool [B]
    (the memory starts now); mem float [S, MEM_COLS]. Writes state [B, ST_COLS] and, when
    feat has HISTORY rows per decision (feat [B, HISTORY, 4], fmask [B, HISTORY]), the
    learned predictor's input: the samples held, newest first, (x, y) relative to the
    vessel and (u, v), in the ego frame, with a 1 in fmask."""
    B = obs.shape[0]
    H = HISTORY
    k_drag = max(acc[0], max(acc[1], acc[2])) / vmax
    t_action = nsub * dt
    want_feat = feat.shape[0] == B and B > 0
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
        n = 1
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
            nfit = min(n, FIT_HISTORY)
            if model >= 1 and nfit > 1:
                # potential-flow gradient J = [[a, b], [b, -a]], least squares over the
                # differences to the newest sample (a closed form), with a ridge term
                num_a = 0.0
                num_b = 0.0
                den = ridge
                for h in range(1, nfit):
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
            if want_feat:
                # the vessel now, goal-anchored; each sample relative to it, ego frame
                pgx = -(ct * obs[b, 0] - st * obs[b, 1])
                pgy = -(st * obs[b, 0] + ct * obs[b, 1])
                for h in range(H):
                    if h < n:
                        dx = mem[slot, M_Q + 2 * h] - pgx
                        dy = mem[slot, M_Q + 2 * h + 1] - pgy
                        cu = mem[slot, M_C + 2 * h]
                        cv = mem[slot, M_C + 2 * h + 1]
                        feat[b, h, 0] = _bound(ct * dx + st * dy)
                        feat[b, h, 1] = _bound(-st * dx + ct * dy)
                        feat[b, h, 2] = _bound(ct * cu + st * cv)
                        feat[b, h, 3] = _bound(-st * cu + ct * cv)
                        fmask[b, h] = 1.0
                    else:
                        for c in range(4):
                            feat[b, h, c] = 0.0
                        fmask[b, h] = 0.0
        elif want_feat:
            feat[b, 0, 0] = _bound(sx)
            feat[b, 0, 1] = _bound(sy)
            feat[b, 0, 2] = _bound(cx0)
            feat[b, 0, 3] = _bound(cy0)
            fmask[b, 0] = 1.0
            for h in range(1, H):
                for c in range(4):
                    feat[b, h, c] = 0.0
                fmask[b, h] = 0.0
        state[b, ST_SP] = sp
        state[b, ST_CX] = cx0
        state[b, ST_CY] = cy0
        state[b, ST_SX] = sx
        state[b, ST_SY] = sy
        state[b, ST_JA] = j00
        state[b, ST_JB] = j01
        # model 2: the single vortex w = k / (z - z0) with the measured w0 = c0 and
        # dw/dz = a - i b at the sample point: z0 = zs + w0 / w', k = -w0^2 / w'
        state[b, ST_VORTEX] = 0.0
        if model == 2 and j00 * j00 + j01 * j01 > 1e-8:
            kre, kim, z0x, z0y = vortex_fit(cx0, cy0, j00, j01, sx, sy)
            state[b, ST_VORTEX] = 1.0
            state[b, ST_KRE] = kre
            state[b, ST_KIM] = kim
            state[b, ST_Z0X] = z0x
            state[b, ST_Z0Y] = z0y


@jit
def _shield_rows(obs, state, scores, base_act, dt, nsub, vmax, acc, ang, r_self, r_other,
                 n_steps, margin0, margin_per_current, max_c, model, grid, done, hid, w2g,
                 b2g, g0, gs, field, nfield, full, out_act, out_clear, out_tviol, out_none,
                 out_margin):
    """The safety layer's prediction and choice for B decisions.

    obs [B, 39]; state [B, ST_COLS] from `_shield_prepare`; scores [B, 9] (higher is
    preferred); base_act int [B]; models 3 and 4: the predicted current grid, computed
    point by point where the prediction reads it, from hid float32 [B, H] (the
    predictor's last hidden layer) and its output layer w2g float32 [G, G, 2, H], b2g
    [G, G, 2], into the scratch grid [B, G, G, 2] and done bool [B, G, G] (else unused
    arrays of any size); field [B, V, 4] and nfield int [B]: a given Rankine
    field that replaces the model where nfield > 0 (diagnostics). Model 4 checks every
    action under both the grid and the linear fit: an action is safe only if it is under
    both. Writes out_act int [B] (the decision), out_clear [B, 9] (predicted clearance of
    each first action: of the first follow-up that keeps the margin, else the best over
    all follow-ups; under model 4 the smaller over the two models for the actions the grid
    finds safe, the grid's for the others; 1e9 when nothing is in reach),
    out_tviol [B, 9] (latest first violation over the follow-ups, n_steps * nsub * dt +
    1 if some follow-up never violates; the earlier over the models), out_none bool [B]
    (no action is safe), out_margin [B] (the margin applied: margin0 plus
    margin_per_current (s) times the measured current speed). full (bool): figures for
    every first action; else the base action is checked first and, when it is safe under
    every model, it is the decision and the other actions' figures are NaN (the
    decisions are the same either way)."""
    B = obs.shape[0]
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
    srcs = np.empty(2, dtype=np.int64)
    lc = np.empty(9)
    lt = np.empty(9)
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
        st = state[b]
        sp = st[ST_SP]
        cx0 = st[ST_CX]
        cy0 = st[ST_CY]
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
        # ---- the current models to check against
        n_src = 1
        if nfield[b] > 0:
            srcs[0] = SRC_FIELD
        elif model == 3:
            srcs[0] = SRC_GRID
        elif model == 4:
            # the learned field first: its own figures decide where no action is safe
            # under both; the linear model is then run only for the actions it finds safe
            srcs[0] = SRC_GRID
            srcs[1] = SRC_LINEAR
            n_src = 2
        elif model == 2 and st[ST_VORTEX] > 0.0:
            srcs[0] = SRC_VORTEX
        else:
            srcs[0] = SRC_LINEAR
        fb = b if nfield[b] > 0 else 0
        gb = b if model >= 3 else 0
        grd = grid[gb]
        dn = done[gb]
        hd = hid[gb]
        if model >= 3:
            dn[:, :] = False
        fld = field[fb]
        nf = nfield[b]
        ba = base_act[b]
        if not full:
            # the base action alone first: if it is safe under every model, it is the
            # decision (as the full pass would find), and the other actions are not needed
            c_ba = 1e9
            t_ba = never
            safe = True
            for m in range(n_src):
                c, t = _first_action(ba, order, sp, st, srcs[m], dt, nsub, n_steps, vmax,
                                     acc, ang, k_drag, max_c, ox, oy, orad, no, px0, py0,
                                     pvx, pvy, nv, rv, margin, never, grd, dn, hd, w2g, b2g,
                                     g0, gs, fld, nf)
                if c < c_ba:
                    c_ba = c
                if t < t_ba:
                    t_ba = t
                if not c >= margin:
                    safe = False
                    break
            if safe:
                for a1 in range(9):
                    out_clear[b, a1] = math.nan
                    out_tviol[b, a1] = math.nan
                out_clear[b, ba] = c_ba
                out_tviol[b, ba] = t_ba
                out_act[b] = ba
                out_none[b] = False
                continue
        # ---- 9 first actions x 9 follow-ups, under each model
        for a1 in range(9):
            out_clear[b, a1] = 1e9
            out_tviol[b, a1] = never
        for m in range(n_src):
            for a1 in range(9):
                if m > 0 and lc[a1] < margin:
                    continue  # unsafe under the first model: unsafe under both
                best_c, best_t = _first_action(
                    a1, order, sp, st, srcs[m], dt, nsub, n_steps, vmax, acc, ang, k_drag,
                    max_c, ox, oy, orad, no, px0, py0, pvx, pvy, nv, rv, margin, never, grd,
                    dn, hd, w2g, b2g, g0, gs, fld, nf)
                if best_c < out_clear[b, a1]:
                    out_clear[b, a1] = best_c
                if best_t < out_tviol[b, a1]:
                    out_tviol[b, a1] = best_t
                if m == 0:
                    lc[a1] = best_c  # the first model's own figures
                    lt[a1] = best_t
        # ---- the choice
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
        if n_src > 1:
            # safe under no model together: the first model (the learned field) decides
            # alone, as a one-model layer would
            if lc[ba] >= margin:
                out_act[b] = ba
                continue
            for a1 in range(9):
                if lc[a1] >= margin and (best < 0 or scores[b, a1] > scores[b, best]):
                    best = a1
            if best >= 0:
                out_act[b] = best
                continue
        best = 0
        for a1 in range(1, 9):
            tb = lt[best]
            ta = lt[a1]
            if ta > tb or (ta == tb and (lc[a1] > lc[best] or (
                    lc[a1] == lc[best] and scores[b, a1] > scores[b, best]))):
                best = a1
        out_act[b] = best


class _Outputs:
    """The kernels' per-row outputs and scratch for B rows."""

    def __init__(self, B: int) -> None:
        self.acts = np.empty(B, dtype=np.int64)
        self.clear = np.empty((B, N_ACTIONS))
        self.tviol = np.empty((B, N_ACTIONS))
        self.none_safe = np.empty(B, dtype=np.bool_)
        self.margin = np.empty(B)
        self.state = np.empty((B, ST_COLS))
        self.feat = np.zeros((B, HISTORY, 4))
        self.fmask = np.zeros((B, HISTORY))
        self._grid: tuple[np.ndarray, np.ndarray] | None = None
        self._scratch: tuple[Any, tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None

    def scratch(self, pred: CurrentPredictor) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The predictor's `hidden` buffers for B rows, made once per predictor."""
        if self._scratch is None or self._scratch[0] is not pred:
            self._scratch = (pred, pred.scratch(len(self.acts)))
        return self._scratch[1]

    def grid(self, size: int) -> tuple[np.ndarray, np.ndarray]:
        """Scratch for the predicted grids: (float [B, size, size, 2], bool [B, size,
        size]), made once."""
        if self._grid is None or self._grid[0].shape[1] != size:
            B = len(self.acts)
            self._grid = (np.zeros((B, size, size, 2)),
                          np.zeros((B, size, size), dtype=np.bool_))
        return self._grid


class _OneShield(_Outputs):
    """Preallocated B = 1 arguments and outputs of the kernel, of the types it was compiled
    for (float64 C arrays, int64, bool), for `ShieldedPolicy.decide_one`."""

    def __init__(self) -> None:
        super().__init__(1)
        self.obs = np.zeros((1, 39))
        self.slots = np.zeros(1, dtype=np.int64)
        self.fresh = np.zeros(1, dtype=np.bool_)
        self.scores = np.zeros((1, N_ACTIONS))
        self.base = np.zeros(1, dtype=np.int64)


_warned_without_numba = False


def _warn_without_numba() -> None:
    """Once per process: without numba the prediction runs as Python (a vessel host's base
    install), tens of times slower."""
    global _warned_without_numba
    if not _kernels.HAVE_NUMBA and not _warned_without_numba:
        _warned_without_numba = True
        import logging

        logging.getLogger(__name__).warning(
            "numba is not in use (not installed, or ASVNAV_NO_JIT=1): the safety layer's "
            "prediction runs as plain Python, milliseconds per decision instead of about "
            "0.1 ms (pip install 'asvnav[fast]')")


class ShieldedPolicy:
    """A base policy behind the safety layer (see the module docstring).

    Decisions with keys (`act_keyed(obs, keys)`, keys int [B, 3] = (episode, vessel id,
    step)) use and update each vessel's memory; `act(obs)` without keys treats every row
    as a vessel seen for the first time (no memory). Not thread-safe.

    Parameters: base policy (None: a layer that only `filter`s decisions taken
    elsewhere); horizon (s) of the prediction; margin (m), the clearance an
    action must keep, plus margin_per_current (s) times the measured current speed (m/s);
    current model ("constant", "linear", "vortex", "learned": the learned predictor's
    field, or "linear+learned": an action is safe only if it is under both the linear fit
    and the learned field); the vessel's own constants (`VesselParams`, the paper's by
    default); the radius assumed for other vessels; the learned predictor's file
    (`current_model`, default: the shipped models/current-grid.npz).
    """

    def __init__(self, base: Policy | None, horizon: float = 4.0, margin: float = 1.0,
                 current: str = "linear+learned", margin_per_current: float = 0.0,
                 vessel: VesselParams | None = None, other_radius: float = 0.8,
                 current_model: Any = None) -> None:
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
        _warn_without_numba()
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
        self.predictor: CurrentPredictor | None = None
        if current in LEARNED_MODELS:
            self.predictor = (current_model if isinstance(current_model, CurrentPredictor)
                              else load_current_model(current_model))
        elif current_model is not None:
            raise ValueError(f"shield current_model needs current {' or '.join(LEARNED_MODELS)}")
        self._model = CURRENT_MODELS.index(self.current)
        spec = self.predictor.spec if self.predictor is not None else None
        if spec is not None and spec.history > HISTORY:
            raise ValueError(f"the current predictor wants {spec.history} samples; the "
                             f"layer keeps {HISTORY}")
        self._g0 = spec.g0 if spec is not None else 0.0
        self._gs = spec.spacing if spec is not None else 1.0
        #: The constant arguments of the two kernels.
        self._prep_args = (float(vp.dt), int(vp.n_sub), float(vp.max_speed), self._acc,
                           self._ang, self._model, RIDGE, MAX_GRADIENT)
        self._kernel_args = (
            float(vp.dt), int(vp.n_sub), float(vp.max_speed), self._acc, self._ang,
            float(vp.r), self.other_radius, self.n_steps, self.margin,
            self.margin_per_current, MAX_CURRENT, self._model)
        self.oracle_field: tuple[np.ndarray, np.ndarray] | None = None
        """Diagnostics only (no vessel has it): the true current field for the next batched
        call, (float [B, V, 4] vortex rows of (x, y, signed circulation / 2 pi, core radius)
        in each row's ego frame, int [B] vortices per row); it replaces the current model
        and is cleared by that call."""
        self._one = _OneShield()
        self._nf1 = np.zeros(1, dtype=np.int64)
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
        """Compile (or load from numba's cache) the kernels now, not at the first decision."""
        one = _OneShield()
        one.obs[0, 0], one.obs[0, 4:7] = 10.0, (3.0, 0.0, 1.0)
        one.slots[0] = -1
        one.fresh[0] = True
        self._run(one.obs, one.slots, one.fresh, one.scores, one.base, one, _NO_FIELD,
                  np.zeros(1, dtype=np.int64))

    def _run(self, obs: np.ndarray, slots: np.ndarray, fresh: np.ndarray, scores: np.ndarray,
             base_act: np.ndarray, out: Any, field: np.ndarray, nfield: np.ndarray,
             full: bool = False) -> None:
        """Both kernels and, between them, the learned predictor (if any) on B rows, with
        the given Rankine field where nfield [B] > 0 (`oracle_field`); the results go to
        out's acts, clear, tviol, none_safe and margin (each [B, ...]; clear and tviol of
        every action only if `full`, see `_shield_rows`)."""
        state = out.state
        pred = self.predictor
        if pred is not None:
            feat, fmask = out.feat, out.fmask
        else:
            feat, fmask = _NO_FEAT, _NO_MASK
        _shield_prepare(obs, slots, fresh, self._mem, *self._prep_args, state, feat, fmask)
        if pred is not None:
            h = pred.spec.history
            hid = pred.hidden(feat[:, :h], fmask[:, :h], out.scratch(pred))
            w2g, b2g = pred.out_weights()
            grid, done = out.grid(pred.spec.size)
        else:
            hid, w2g, b2g, grid, done = _NO_HID, _NO_W2G, _NO_B2G, _NO_GRID, _NO_DONE
        _shield_rows(obs, state, scores, base_act, *self._kernel_args, grid, done, hid, w2g,
                     b2g, self._g0, self._gs, field, nfield, full, out.acts, out.clear,
                     out.tviol, out.none_safe, out.margin)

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
                                                              base_act, scores, want_info)
        if want_info:
            info = dict(info)
            info.update(shield_safe=clear >= margin[:, None], shield_clearance=clear,
                        shield_margin=margin,
                        shield_none_safe=none_safe, shield_changed=changed,
                        base_action=base_act)
        return acts, info

    def _apply(self, obs: np.ndarray, keys: np.ndarray | None, slots: np.ndarray,
               fresh: np.ndarray, base_act: np.ndarray, scores: np.ndarray,
               full: bool = False
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Run the kernel on checked rows; update memories and counters. Returns (actions
        [B], changed [B], clearance [B, 9] (of every action only if `full`), none_safe
        [B], margin [B])."""
        B = len(obs)
        out = _Outputs(B)
        # a writeable float64 C array: the type the kernel was compiled for (a read-only
        # one, e.g. decoded from a message, would make numba compile another version)
        obs = np.array(obs, dtype=np.float64, order="C")
        field, nfield = _NO_FIELD, np.zeros(B, dtype=np.int64)
        if self.oracle_field is not None:
            field, nfield = self.oracle_field
            self.oracle_field = None
            field = np.ascontiguousarray(field, dtype=np.float64)
            nfield = np.ascontiguousarray(nfield, dtype=np.int64)
            if field.ndim != 3 or field.shape[0] != B or field.shape[2] != 4 or \
                    nfield.shape != (B,) or (nfield > field.shape[1]).any():
                raise ValueError("oracle_field must be ([B, V, 4], [B] <= V)")
        self._run(obs, slots, fresh, scores, base_act, out, field, nfield, full)
        acts, clear, none_safe, margin = out.acts, out.clear, out.none_safe, out.margin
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
        self._run(one.obs, one.slots, one.fresh, one.scores, one.base, one, _NO_FIELD,
                  self._nf1)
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
        """Like `act_keyed` (or `act`), plus (for a base without Q-values, APF or RVO) the
        base policy's info and: shield_safe bool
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
                 "shield_margin_per_current", "shield_current_model")


def split_shield_params(params: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """(base policy params, ShieldedPolicy params) of a make_policy call."""
    base = {k: v for k, v in params.items() if not k.startswith("shield_")}
    shield = {k[len("shield_"):]: v for k, v in params.items() if k.startswith("shield_")}
    unknown = sorted(set(params) - set(base) - set(SHIELD_PARAMS))
    if unknown:
        raise ValueError(f"unknown shield parameters {', '.join(unknown)}; "
                         f"use {', '.join(SHIELD_PARAMS)}")
    return base, shield
