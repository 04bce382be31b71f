"""The observation layout and the action table: the contract between simulator and policies.

Observation: 39 float values in the vessel's own (ego) frame, x forward, y to port.

| index   | slot                 | meaning                                                  |
|---------|----------------------|----------------------------------------------------------|
| 0, 1    | goal_x, goal_y       | goal position                                            |
| 2, 3    | vel_x, vel_y         | own velocity over ground (steering + current)            |
| 4..18   | static_k_{x,y,r}     | up to 5 static obstacles, nearest clearance first        |
| 19..38  | vessel_k_{x,y,vx,vy} | up to 5 other active vessels, nearest first; vx, vy are  |
|         |                      | their ground velocity rotated into the ego frame         |

Missing slots are zero. A slot with |x| < 1e-3 and |y| < 1e-3 means "nothing there".

Action: index i in 0..8 means acceleration `ACCELERATIONS[i // 3]` (m/s^2) and angular
velocity `ANGULAR_VELOCITIES[i % 3]` (rad/s).
"""

from __future__ import annotations

import math

import numpy as np

OBS_DIM = 39
SELF_DIM = 4
N_STATIC = 5
STATIC_DIM = 3
N_DYNAMIC = 5
DYNAMIC_DIM = 4
STATIC_SLICE = slice(SELF_DIM, SELF_DIM + N_STATIC * STATIC_DIM)  # 4:19
DYNAMIC_SLICE = slice(STATIC_SLICE.stop, STATIC_SLICE.stop + N_DYNAMIC * DYNAMIC_DIM)  # 19:39

#: Accelerations a (m/s^2) and angular velocities w (rad/s) of the 9 discrete actions.
ACCELERATIONS = (-0.4, 0.0, 0.4)
ANGULAR_VELOCITIES = (-math.pi / 6, 0.0, math.pi / 6)
N_ACTIONS = 9
#: The documented safe action: hold speed and heading command (a = 0, w = 0).
HOLD_ACTION = 4

#: Threshold under which an observation slot counts as zero padding.
PAD_EPS = 1e-3


def obs_slot_names() -> list[str]:
    """Names of the 39 observation values, in order."""
    names = ["goal_x", "goal_y", "vel_x", "vel_y"]
    for k in range(N_STATIC):
        names += [f"static{k}_x", f"static{k}_y", f"static{k}_r"]
    for k in range(N_DYNAMIC):
        names += [f"vessel{k}_x", f"vessel{k}_y", f"vessel{k}_vx", f"vessel{k}_vy"]
    return names


def action_table() -> np.ndarray:
    """The [9, 2] float64 table of (a, w) per action index."""
    return np.array(
        [(ACCELERATIONS[i // 3], ANGULAR_VELOCITIES[i % 3]) for i in range(N_ACTIONS)]
    )


def action_energy(actions: np.ndarray) -> np.ndarray:
    """Paper's energy per action: |a|/0.4 + |w|/(pi/6). actions: int [...] -> float [...]."""
    table = action_table()
    a = table[np.asarray(actions), 0]
    w = table[np.asarray(actions), 1]
    return np.abs(a) / 0.4 + np.abs(w) / (math.pi / 6)
