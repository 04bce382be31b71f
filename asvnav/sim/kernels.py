"""Compiled physics kernels: currents, vessel kinematics, collisions, rewards, observations.

Every kernel works on one environment at a time and is looped over the batch, so an
environment's results never depend on which other environments share the batch.

The kernels are plain Python written in the subset that numba compiles. With numba
installed (`pip install 'asvnav[fast]'`) they are JIT-compiled and cached on disk; without
it, or with `ASVNAV_NO_JIT=1`, the very same functions run as Python. Both paths do the
same float64 operations in the same order, so they agree bit for bit.

Numerical rules that decide fidelity to the reference traces (see tests/data/README.md):
- vortex contributions are summed one at a time, nearest vortex first, into a float64
  accumulator, with `d = sqrt(dx*dx + dy*dy)`;
- the ground velocity of a sub-step is computed from the state before that sub-step's
  position update, and the state's velocity after a step is the last sub-step's;
- no fused multiply-add, no fast-math, no reassociation.
"""

from __future__ import annotations

import math
import os
from typing import Any

import numpy as np

try:  # numba is an optional extra: `asvnav[fast]`
    if os.environ.get("ASVNAV_NO_JIT", "") not in ("", "0"):
        raise ImportError("disabled by ASVNAV_NO_JIT")
    import numba

    HAVE_NUMBA = True

    def jit(func):
        """numba.njit with an on-disk cache and strict IEEE semantics (no fastmath)."""
        return numba.njit(cache=True, fastmath=False, nogil=True)(func)

    def jit_parallel(func):
        """Like `jit`, with `prange` loops spread over threads."""
        return numba.njit(cache=True, fastmath=False, nogil=True, parallel=True)(func)

    prange: Any = numba.prange  # the fallback below binds the builtin range
except ImportError:  # pragma: no cover - exercised by the pure-Python parity test
    HAVE_NUMBA = False

    def jit(func):
        return func

    jit_parallel = jit
    prange = range

TWO_PI = 2.0 * math.pi

# Layout of the per-environment parameter row `env_params[e, :]`.
EP_R0 = 0  # vortex core radius r0 (m)
EP_STEP_PENALTY = 1  # reward per step (-1)
EP_COLLISION_PENALTY = 2  # reward on collision (-50)
EP_GOAL_REWARD = 3  # reward on reaching the goal (+100)
N_ENV_PARAMS = 4

# Layout of the per-vessel parameter row `vessel_params[e, r, :]`.
VP_DT = 0  # sub-step length (s)
VP_NSUB = 1  # sub-steps per action
VP_RADIUS = 2  # collision radius (m)
VP_DETECT_R = 3  # radius under which others detect this vessel (m)
VP_GOAL_DIS = 4  # goal tolerance (m)
VP_MAX_SPEED = 5  # v_max (m/s)
VP_RANGE = 6  # perception range (m)
VP_A0 = 7  # accelerations a[0..2] at 7, 8, 9
VP_W0 = 10  # angular velocities w[0..2] at 10, 11, 12
N_VESSEL_PARAMS = 13

OBS_DIM = 39
N_STATIC_SLOTS = 5
N_DYNAMIC_SLOTS = 5


@jit
def current_velocity(x, y, cpos, ccw, cgamma, ncores, r0, dbuf, ibuf):
    """Current (u, v) at (x, y): the sum of Rankine vortices, nearest first.

    cpos: [V, 2] centres, ccw: [V] 1 if clockwise, cgamma: [V] circulation, ncores: vortices
    in use; dbuf: float [V], ibuf: int [V] scratch buffers. Returns two floats.
    """
    for k in range(ncores):
        dx = cpos[k, 0] - x
        dy = cpos[k, 1] - y
        d = math.sqrt(dx * dx + dy * dy)
        # insertion sort by (distance, index); ties keep index order
        m = k
        while m > 0 and dbuf[m - 1] > d:
            dbuf[m] = dbuf[m - 1]
            ibuf[m] = ibuf[m - 1]
            m -= 1
        dbuf[m] = d
        ibuf[m] = k
    u = 0.0
    v = 0.0
    for m in range(ncores):
        k = ibuf[m]
        d = dbuf[m]
        if d == 0.0:  # at the very centre the velocity is zero (and the direction undefined)
            continue
        rx = (cpos[k, 0] - x) / d
        ry = (cpos[k, 1] - y) / d
        if d <= r0:
            speed = cgamma[k] / (2.0 * math.pi * r0 * r0) * d
        else:
            speed = cgamma[k] / (2.0 * math.pi * d)
        if ccw[k]:  # clockwise: the unit vector towards the core turned +90 degrees
            u += -ry * speed
            v += rx * speed
        else:
            u += ry * speed
            v += -rx * speed
    return u, v


@jit
def _move_vessel(e, r, action, pos, theta, speed, vel, vparams, cpos, ccw, cgamma, ncores,
                 r0, dbuf, ibuf):
    """Advance vessel (e, r) by one action of N sub-steps, in place."""
    vp = vparams[e, r]
    dt = vp[VP_DT]
    nsub = int(vp[VP_NSUB])
    vmax = vp[VP_MAX_SPEED]
    amax = max(vp[VP_A0], max(vp[VP_A0 + 1], vp[VP_A0 + 2]))
    k_drag = amax / vmax
    a = vp[VP_A0 + action // 3]
    w = vp[VP_W0 + action % 3]
    x = pos[e, r, 0]
    y = pos[e, r, 1]
    th = theta[e, r]
    sp = speed[e, r]
    vx = vel[e, r, 0]
    vy = vel[e, r, 1]
    for _ in range(nsub):
        cu, cv = current_velocity(x, y, cpos[e], ccw[e], cgamma[e], ncores, r0, dbuf, ibuf)
        vx = sp * math.cos(th) + cu
        vy = sp * math.sin(th) + cv
        x += vx * dt
        y += vy * dt
        sp += (a - k_drag * sp) * dt
        if sp < 0.0:
            sp = 0.0
        elif sp > vmax:
            sp = vmax
        th += w * dt
        while th < 0.0:
            th += TWO_PI
        while th >= TWO_PI:
            th -= TWO_PI
    pos[e, r, 0] = x
    pos[e, r, 1] = y
    theta[e, r] = th
    speed[e, r] = sp
    vel[e, r, 0] = vx
    vel[e, r, 1] = vy


@jit
def _observe_env(e, pos, theta, vel, goal, active, nves, vparams, opos, orad, nobst, out,
                 kbuf, jbuf):
    """Write the 39-value observation of every active vessel of env e into out[e]; zero others.

    kbuf: float scratch [>= max(O, R)], jbuf: int scratch [same].
    """
    for i in range(out.shape[1]):
        for c in range(OBS_DIM):
            out[e, i, c] = 0.0
    for i in range(nves[e]):
        if not active[e, i]:
            continue
        x = pos[e, i, 0]
        y = pos[e, i, 1]
        c = math.cos(theta[e, i])
        s = math.sin(theta[e, i])
        dx = goal[e, i, 0] - x
        dy = goal[e, i, 1] - y
        out[e, i, 0] = c * dx + s * dy
        out[e, i, 1] = -s * dx + c * dy
        out[e, i, 2] = c * vel[e, i, 0] + s * vel[e, i, 1]
        out[e, i, 3] = -s * vel[e, i, 0] + c * vel[e, i, 1]
        rng = vparams[e, i, VP_RANGE]
        # static obstacles within range, nearest clearance first
        n = 0
        for k in range(nobst[e]):
            dx = opos[e, k, 0] - x
            dy = opos[e, k, 1] - y
            d = math.sqrt(dx * dx + dy * dy)
            if d > rng + orad[e, k]:
                continue
            key = d - orad[e, k] - vparams[e, i, VP_RADIUS]
            m = n
            while m > 0 and kbuf[m - 1] > key:
                kbuf[m] = kbuf[m - 1]
                jbuf[m] = jbuf[m - 1]
                m -= 1
            kbuf[m] = key
            jbuf[m] = k
            n += 1
        for m in range(min(n, N_STATIC_SLOTS)):
            k = jbuf[m]
            dx = opos[e, k, 0] - x
            dy = opos[e, k, 1] - y
            base = 4 + 3 * m
            out[e, i, base] = c * dx + s * dy
            out[e, i, base + 1] = -s * dx + c * dy
            out[e, i, base + 2] = orad[e, k]
        # other active vessels within range, nearest first
        n = 0
        for j in range(nves[e]):
            if j == i or not active[e, j]:
                continue
            dx = pos[e, j, 0] - x
            dy = pos[e, j, 1] - y
            d = math.sqrt(dx * dx + dy * dy)
            if d > rng + vparams[e, j, VP_DETECT_R]:
                continue
            m = n
            while m > 0 and kbuf[m - 1] > d:
                kbuf[m] = kbuf[m - 1]
                jbuf[m] = jbuf[m - 1]
                m -= 1
            kbuf[m] = d
            jbuf[m] = j
            n += 1
        for m in range(min(n, N_DYNAMIC_SLOTS)):
            j = jbuf[m]
            dx = pos[e, j, 0] - x
            dy = pos[e, j, 1] - y
            base = 19 + 4 * m
            out[e, i, base] = c * dx + s * dy
            out[e, i, base + 1] = -s * dx + c * dy
            out[e, i, base + 2] = c * vel[e, j, 0] + s * vel[e, j, 1]
            out[e, i, base + 3] = -s * vel[e, j, 0] + c * vel[e, j, 1]


@jit
def _step_env(e, actions, pos, theta, speed, vel, goal, active, nves, vparams, eparams, cpos,
              ccw, cgamma, ncore, opos, orad, nobst, obs, reward, collision, reached):
    """One action step of env e: move, check collisions and goals, reward, observe.

    Writes reward/collision/reached [e, :] for vessels active before the step and the
    observations after it (seen by the vessels active before the step, of the world as it
    is before deactivation). Deactivates vessels that collided or reached their goal.
    """
    nv = nves[e]
    scratch = max(ncore[e], max(nobst[e], nv)) + 1
    dbuf = np.empty(scratch)
    ibuf = np.empty(scratch, dtype=np.int64)
    r0 = eparams[e, EP_R0]
    x0 = np.empty(nv)
    y0 = np.empty(nv)
    for r in range(reward.shape[1]):
        reward[e, r] = 0.0
        collision[e, r] = False
        reached[e, r] = False
    for r in range(nv):
        x0[r] = pos[e, r, 0]
        y0[r] = pos[e, r, 1]
        if active[e, r]:
            _move_vessel(e, r, actions[e, r], pos, theta, speed, vel, vparams, cpos, ccw,
                         cgamma, ncore[e], r0, dbuf, ibuf)
    for r in range(nv):
        if not active[e, r]:
            continue
        x = pos[e, r, 0]
        y = pos[e, r, 1]
        rad = vparams[e, r, VP_RADIUS]
        hit = False
        for k in range(nobst[e]):
            dx = opos[e, k, 0] - x
            dy = opos[e, k, 1] - y
            if math.sqrt(dx * dx + dy * dy) <= orad[e, k] + rad:
                hit = True
        for j in range(nv):
            if j == r or not active[e, j]:
                continue
            dx = pos[e, j, 0] - x
            dy = pos[e, j, 1] - y
            if math.sqrt(dx * dx + dy * dy) <= vparams[e, j, VP_RADIUS] + rad:
                hit = True
        gx = goal[e, r, 0]
        gy = goal[e, r, 1]
        dx = gx - x
        dy = gy - y
        d1 = math.sqrt(dx * dx + dy * dy)
        dx = gx - x0[r]
        dy = gy - y0[r]
        d0 = math.sqrt(dx * dx + dy * dy)
        got = d1 <= vparams[e, r, VP_GOAL_DIS]
        rew = eparams[e, EP_STEP_PENALTY] + (d0 - d1)
        if hit:
            rew += eparams[e, EP_COLLISION_PENALTY]
        if got:
            rew += eparams[e, EP_GOAL_REWARD]
        reward[e, r] = rew
        collision[e, r] = hit
        reached[e, r] = got
    _observe_env(e, pos, theta, vel, goal, active, nves, vparams, opos, orad, nobst, obs,
                 dbuf, ibuf)
    for r in range(nv):
        if collision[e, r] or reached[e, r]:
            active[e, r] = False


@jit
def step_batch(mask, actions, pos, theta, speed, vel, goal, active, nves, vparams, eparams,
               cpos, ccw, cgamma, ncore, opos, orad, nobst, obs, reward, collision, reached):
    """Step every env e with mask[e] true, one after the other (see `_step_env`)."""
    for e in range(mask.shape[0]):
        if mask[e]:
            _step_env(e, actions, pos, theta, speed, vel, goal, active, nves, vparams, eparams,
                      cpos, ccw, cgamma, ncore, opos, orad, nobst, obs, reward, collision,
                      reached)


@jit_parallel
def step_batch_parallel(mask, actions, pos, theta, speed, vel, goal, active, nves, vparams,
                        eparams, cpos, ccw, cgamma, ncore, opos, orad, nobst, obs, reward,
                        collision, reached):
    """`step_batch` with environments spread over numba's threads (same results)."""
    for e in prange(mask.shape[0]):
        if mask[e]:
            _step_env(e, actions, pos, theta, speed, vel, goal, active, nves, vparams, eparams,
                      cpos, ccw, cgamma, ncore, opos, orad, nobst, obs, reward, collision,
                      reached)


@jit
def init_env(e, pos, theta, speed, vel, goal, active, nves, cpos, ccw, cgamma, ncore, eparams,
             vparams, opos, orad, nobst, obs):
    """After loading a scenario into env e: set each vessel's ground velocity and observe."""
    scratch = max(ncore[e], max(nobst[e], nves[e])) + 1
    dbuf = np.empty(scratch)
    ibuf = np.empty(scratch, dtype=np.int64)
    for r in range(nves[e]):
        cu, cv = current_velocity(pos[e, r, 0], pos[e, r, 1], cpos[e], ccw[e], cgamma[e],
                                  ncore[e], eparams[e, EP_R0], dbuf, ibuf)
        vel[e, r, 0] = speed[e, r] * math.cos(theta[e, r]) + cu
        vel[e, r, 1] = speed[e, r] * math.sin(theta[e, r]) + cv
    _observe_env(e, pos, theta, vel, goal, active, nves, vparams, opos, orad, nobst, obs,
                 dbuf, ibuf)


@jit
def current_field(xs, ys, cpos, ccw, cgamma, ncores, r0, out):
    """Current at many points of one env: xs, ys [P] -> out [P, 2]."""
    dbuf = np.empty(ncores + 1)
    ibuf = np.empty(ncores + 1, dtype=np.int64)
    for p in range(xs.shape[0]):
        u, v = current_velocity(xs[p], ys[p], cpos, ccw, cgamma, ncores, r0, dbuf, ibuf)
        out[p, 0] = u
        out[p, 1] = v
