"""Scenarios: one environment's vortices, obstacles and vessels, and their dict formats.

Two dict formats are understood (file reading and writing is in `asvnav.sim.files`):

- the reference format of the paper's implementation: `{"env": {...}, "robots": {...}}`
  with parallel per-vessel lists (see `from_reference_dict`);
- asvnav's own format, one record per object (see `to_asvnav_dict`):
  `{"format": "asvnav-scenario", "version": 1, "vortices": [...], "obstacles": [...],
  "vessels": [...], "world": {...}, "level": ..., "name": ...}`.
"""

from __future__ import annotations

import math
import re
import reprlib
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from asvnav.errors import printable

ASVNAV_FORMAT = "asvnav-scenario"
ASVNAV_FORMAT_VERSION = 1


class ScenarioError(ValueError):
    """A scenario (or scenario file) is malformed. The message names the source and field."""


# Limits of a scenario, generously above the paper's (its evaluation sets have at most 7
# vessels, 8 obstacles and 8 vortices on a 50 m map). They keep every state finite and every
# run bounded in time, whatever a scenario file says; docs/scenarios.md lists them.

#: Most vessels in one scenario.
MAX_VESSELS = 64
#: Most static obstacles in one scenario.
MAX_OBSTACLES = 1024
#: Most vortices in one scenario.
MAX_VORTICES = 256
#: Largest |x| or |y| (m) of a start, goal, vortex centre or obstacle centre.
MAX_COORD = 1e6
#: Largest |Gamma| (m^2/s) of a vortex (the paper's is at most 2 pi 0.5 10 = 31.4).
MAX_GAMMA = 1e4
#: Largest |initial heading| (rad).
MAX_HEADING = 1e4
#: Largest length of a scenario name (characters).
MAX_NAME_LEN = 1000

#: Vessel constants: attribute, reference-format name, low, high, low excluded, integer.
VESSEL_LIMITS: tuple[tuple[str, str, float, float, bool, bool], ...] = (
    ("dt", "dt", 1e-4, 1.0, False, False),
    ("n_sub", "N", 1, 100, False, True),
    ("length", "length", 0.0, 1e3, True, False),
    ("width", "width", 0.0, 1e3, True, False),
    ("r", "r", 0.0, 1e3, True, False),
    ("detect_r", "detect_r", 0.0, 1e3, False, False),
    ("goal_dis", "goal_dis", 0.0, 1e4, True, False),
    ("obs_dis", "obs_dis", 0.0, 1e4, False, False),
    ("max_speed", "max_speed", 0.0, 1e3, True, False),
    ("perception_range", "perception.range", 0.0, 1e4, True, False),
)
#: Largest |entry| of the action table: accelerations (m/s^2) and angular velocities (rad/s).
MAX_ACTION_ENTRY = 1e3
#: World constants: attribute, reference-format name, low, high, low excluded.
WORLD_LIMITS: tuple[tuple[str, str, float, float, bool], ...] = (
    ("width", "width", 0.0, MAX_COORD, True),
    ("height", "height", 0.0, MAX_COORD, True),
    ("r0", "r", 1e-3, 1e3, False),
    ("v_rel_max", "v_rel_max", 0.0, 1e4, True),
    ("p", "p", 0.0, 1e3, False),
    ("clear_r", "clear_r", 0.0, MAX_COORD, False),
    ("timestep_penalty", "timestep_penalty", -1e9, 1e9, False),
    ("collision_penalty", "collision_penalty", -1e9, 1e9, False),
    ("goal_reward", "goal_reward", -1e9, 1e9, False),
)
#: World ranges [lo, hi]: attribute, reference-format name, low, high, low excluded.
WORLD_RANGES: tuple[tuple[str, str, float, float, bool], ...] = (
    ("v_range", "v_range", 0.0, 1e4, False),
    ("obs_r_range", "obs_r_range", 0.0, 1e4, True),
)


def _is_number(value: Any) -> bool:
    return not isinstance(value, bool) and isinstance(value, int | float | np.integer
                                                      | np.floating)


def check_number(value: Any, lo: float, hi: float, lo_open: bool = False,
                 integer: bool = False) -> str | None:
    """None if `value` is a real number (not a bool) in [lo, hi] ((lo, hi] if lo_open),
    an integer if asked; else why not."""
    if not _is_number(value):
        return f"expected a number, got {type(value).__name__}"
    try:
        x = float(value)
    except OverflowError:
        return "out of range (too large for a float)"
    if not math.isfinite(x):
        return "non-finite value"
    if integer and not x.is_integer():
        return f"expected an integer, got {x!r}"
    if lo_open and lo == 0 and x <= 0:
        return f"must be positive, got {x!r}"
    if x < lo or (lo_open and x == lo):
        return f"must be {'above' if lo_open else 'at least'} {lo:g}, got {x!r}"
    if x > hi:
        return f"must be at most {hi:g}, got {x!r}"
    return None


def check_seed(seed: Any) -> str | None:
    """None if `seed` is None or an integer in [0, 2^64), else why not."""
    if seed is None:
        return None
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or not (
            0 <= int(seed) < 2**64):
        return "expected null or an integer in [0, 2^64)"
    return None


def check_name(name: Any) -> str | None:
    """None if `name` is None or a printable string of at most MAX_NAME_LEN characters."""
    if name is None:
        return None
    if not isinstance(name, str):
        return f"expected a string, got {type(name).__name__}"
    if len(name) > MAX_NAME_LEN:
        return f"longer than {MAX_NAME_LEN} characters"
    if not name.isprintable():
        return "holds control or unprintable characters"
    return None


def check_level(level: Any) -> str | None:
    """None if `level` is None or an integer in [0, 10^6]."""
    if level is None:
        return None
    if isinstance(level, bool) or not isinstance(level, int | np.integer) or not (
            0 <= int(level) <= 10**6):
        return "expected null or an integer in [0, 1000000]"
    return None


@dataclass(frozen=True)
class WorldParams:
    """World constants of a scenario (the reference `env` entries other than objects)."""

    width: float = 50.0
    """Map width (m)."""
    height: float = 50.0
    """Map height (m)."""
    r0: float = 0.5
    """Vortex core radius (m)."""
    v_rel_max: float = 1.0
    """Maximum relative current speed used when spacing same-sense vortices (m/s)."""
    p: float = 0.8
    """Opposite-sense vortex spacing factor."""
    v_range: tuple[float, float] = (5.0, 10.0)
    """Range of the vortex edge speed v_edge (m/s); Gamma = 2 pi r0 v_edge."""
    obs_r_range: tuple[float, float] = (1.0, 1.0)
    """Range of static obstacle radii (m)."""
    clear_r: float = 5.0
    """Clearance kept around starts and goals when generating (m)."""
    timestep_penalty: float = -1.0
    """Reward per step."""
    collision_penalty: float = -50.0
    """Reward on collision."""
    goal_reward: float = 100.0
    """Reward on reaching the goal."""
    seed: int | None = None
    """Seed the scenario was generated with, if known."""


@dataclass(frozen=True)
class VesselParams:
    """Per-vessel constants (identical for every vessel in the paper)."""

    dt: float = 0.05
    """Sub-step length (s)."""
    n_sub: int = 10
    """Sub-steps per action (one action lasts n_sub * dt = 0.5 s)."""
    length: float = 1.0
    """Hull length (m)."""
    width: float = 0.5
    """Hull width (m)."""
    r: float = 0.8
    """Collision radius (m)."""
    detect_r: float = 0.5 * math.sqrt(1.0**2 + 0.5**2)
    """Radius under which other vessels detect this one (m)."""
    goal_dis: float = 2.0
    """Goal tolerance (m)."""
    obs_dis: float = 5.0
    """Obstacle distance parameter of the reference (unused by the physics)."""
    max_speed: float = 2.0
    """Maximum steering speed v_max (m/s)."""
    a: tuple[float, float, float] = (-0.4, 0.0, 0.4)
    """Accelerations of the action table (m/s^2)."""
    w: tuple[float, float, float] = (-math.pi / 6, 0.0, math.pi / 6)
    """Angular velocities of the action table (rad/s)."""
    perception_range: float = 15.0
    """Perception range (m)."""
    perception_angle: float = 2 * math.pi
    """Perception field of view (rad); only 2 pi (all around) is supported."""


@dataclass
class Scenario:
    """One environment. Arrays: V vortices, O obstacles, R vessels."""

    core_pos: np.ndarray
    """[V, 2] vortex centres (m)."""
    core_clockwise: np.ndarray
    """[V] bool, True if the vortex turns clockwise."""
    core_gamma: np.ndarray
    """[V] circulation Gamma (m^2/s)."""
    obstacle_pos: np.ndarray
    """[O, 2] static obstacle centres (m)."""
    obstacle_r: np.ndarray
    """[O] static obstacle radii (m)."""
    start: np.ndarray
    """[R, 2] vessel start positions (m)."""
    goal: np.ndarray
    """[R, 2] vessel goals (m)."""
    init_theta: np.ndarray
    """[R] initial headings (rad, [0, 2 pi))."""
    init_speed: np.ndarray
    """[R] initial steering speeds (m/s)."""
    world: WorldParams = field(default_factory=WorldParams)
    vessels: list[VesselParams] | None = None
    """Per-vessel constants, or None for the defaults."""
    level: int | None = None
    """Evaluation level (0..4), if the scenario comes from an evaluation set."""
    name: str | None = None
    """Optional identifier, e.g. "eval_obstacles_seed3:17"."""
    file_index: int | None = field(default=None, compare=False, repr=False)
    """Set when the scenario was picked out of its file with FILE:INDEX: that index, which
    is then its episode key and record index (as `sim run --scenario FILE:INDEX` uses)."""

    def __post_init__(self) -> None:
        try:
            self._as_arrays()
        except (TypeError, ValueError, OverflowError) as exc:
            raise ScenarioError(f"scenario: arrays of the wrong shape or type: {exc}") from None
        self.validate()

    def _as_arrays(self) -> None:
        self.core_pos = np.asarray(self.core_pos, dtype=np.float64).reshape(-1, 2)
        self.core_clockwise = np.asarray(self.core_clockwise, dtype=bool).reshape(-1)
        self.core_gamma = np.asarray(self.core_gamma, dtype=np.float64).reshape(-1)
        self.obstacle_pos = np.asarray(self.obstacle_pos, dtype=np.float64).reshape(-1, 2)
        self.obstacle_r = np.asarray(self.obstacle_r, dtype=np.float64).reshape(-1)
        self.start = np.asarray(self.start, dtype=np.float64).reshape(-1, 2)
        self.goal = np.asarray(self.goal, dtype=np.float64).reshape(-1, 2)
        self.init_theta = np.asarray(self.init_theta, dtype=np.float64).reshape(-1)
        self.init_speed = np.asarray(self.init_speed, dtype=np.float64).reshape(-1)

    # ------------------------------------------------------------------ properties
    @property
    def n_vessels(self) -> int:
        return self.start.shape[0]

    @property
    def n_cores(self) -> int:
        return self.core_pos.shape[0]

    @property
    def n_obstacles(self) -> int:
        return self.obstacle_pos.shape[0]

    def vessel_params(self, i: int) -> VesselParams:
        """Constants of vessel i."""
        return self.vessels[i] if self.vessels is not None else VesselParams()

    def validate(self, source: str = "scenario") -> None:
        """Check shapes, types, finiteness and ranges (see the limits at the top of this
        module); raise ScenarioError naming the field. Vessel parameters that pass are
        normalized to float (n_sub to int, a and w to tuples of floats)."""
        v, o, r = self.n_cores, self.n_obstacles, self.n_vessels

        def need(ok: bool, fieldname: str, why: str) -> None:
            if not ok:
                raise ScenarioError(f"{source}: field {fieldname!r}: {why}")

        def each(ok: np.ndarray, fieldname: str, why: str) -> None:
            """need() for an elementwise check over the rows of an array field."""
            if not bool(np.all(ok)):
                rows = ok.reshape(ok.shape[0], -1).all(axis=1) if ok.ndim else ok
                first = int(np.flatnonzero(~rows)[0]) if ok.ndim else 0
                raise ScenarioError(f"{source}: field {fieldname!r}: entry {first}: {why}")

        def number(value: Any, fieldname: str, lo: float, hi: float, lo_open: bool = False,
                   integer: bool = False) -> None:
            why = check_number(value, lo, hi, lo_open, integer)
            need(why is None, fieldname, why or "")

        need(r <= MAX_VESSELS, "robots.start", f"{r:,} vessels; the limit is {MAX_VESSELS}")
        need(o <= MAX_OBSTACLES, "obstacles.positions",
             f"{o:,} obstacles; the limit is {MAX_OBSTACLES}")
        need(v <= MAX_VORTICES, "cores.positions", f"{v:,} vortices; the limit is {MAX_VORTICES}")
        need(self.core_clockwise.shape == (v,), "cores.clockwise", f"expected {v} entries")
        need(self.core_gamma.shape == (v,), "cores.Gamma", f"expected {v} entries")
        need(self.obstacle_r.shape == (o,), "obstacles.r", f"expected {o} entries")
        need(r >= 1, "robots.start", "a scenario needs at least one vessel")
        need(self.goal.shape == (r, 2), "robots.goal", f"expected {r} [x, y] pairs")
        need(self.init_theta.shape == (r,), "robots.init_theta", f"expected {r} entries")
        need(self.init_speed.shape == (r,), "robots.init_speed", f"expected {r} entries")
        for name in ("core_pos", "core_gamma", "obstacle_pos", "obstacle_r", "start", "goal",
                     "init_theta", "init_speed"):
            each(np.isfinite(getattr(self, name)), name, "non-finite value")
        for name in ("core_pos", "obstacle_pos", "start", "goal"):
            each(np.abs(getattr(self, name)) <= MAX_COORD, name,
                 f"coordinates must be within +-{MAX_COORD:g} m")
        each(np.abs(self.core_gamma) <= MAX_GAMMA, "cores.Gamma",
             f"|Gamma| must be at most {MAX_GAMMA:g}")
        each(self.obstacle_r > 0, "obstacles.r", "radii must be positive")
        each(self.obstacle_r <= 1e4, "obstacles.r", "radii must be at most 10000 m")
        each(np.abs(self.init_theta) <= MAX_HEADING, "robots.init_theta",
             f"|heading| must be at most {MAX_HEADING:g} rad")
        each(self.init_speed >= 0, "robots.init_speed", "must be >= 0")
        each(self.init_speed <= 1e3, "robots.init_speed", "must be at most 1000 m/s")
        if self.vessels is not None:
            need(isinstance(self.vessels, list) and len(self.vessels) == r, "robots",
                 f"expected parameters for {r} vessels")
            for i, vp in enumerate(self.vessels):
                need(isinstance(vp, VesselParams), f"robots[{i}]", "expected VesselParams")
                for attr, ref, lo, hi, lo_open, integer in VESSEL_LIMITS:
                    number(getattr(vp, attr), f"robots.{ref}[{i}]", lo, hi, lo_open, integer)
                number(vp.perception_angle, f"robots.perception.angle[{i}]", 0, 10)
                need(abs(vp.perception_angle - 2 * math.pi) < 1e-9,
                     f"robots.perception.angle[{i}]", "only 2 pi (360 degree) is supported")
                for key in ("a", "w"):
                    table = getattr(vp, key)
                    need(isinstance(table, tuple | list) and len(table) == 3,
                         f"robots.{key}[{i}]", "the action table needs 3 accelerations and 3 "
                         "angular velocities")
                    for j, x in enumerate(table):
                        number(x, f"robots.{key}[{i}][{j}]", -MAX_ACTION_ENTRY, MAX_ACTION_ENTRY)
            self.vessels = [_normalized(vp) for vp in self.vessels]
        w = self.world
        need(isinstance(w, WorldParams), "env", "expected WorldParams")
        for attr, ref, lo, hi, lo_open in WORLD_LIMITS:
            number(getattr(w, attr), f"env.{ref}", lo, hi, lo_open)
        for attr, ref, lo, hi, lo_open in WORLD_RANGES:
            rng = getattr(w, attr)
            need(isinstance(rng, tuple | list) and len(rng) == 2, f"env.{ref}",
                 "expected [low, high]")
            for j, x in enumerate(rng):
                number(x, f"env.{ref}[{j}]", lo, hi, lo_open)
            need(rng[0] <= rng[1], f"env.{ref}", "low must not exceed high")
        why = check_seed(w.seed)
        need(why is None, "env.seed", why or "")
        why = check_level(self.level)
        need(why is None, "level", why or "")
        why = check_name(self.name)
        need(why is None, "name", why or "")

    # ------------------------------------------------------------------ conversions
    def to_reference_dict(self) -> dict[str, Any]:
        """The scenario in the reference implementation's dict format."""
        w = self.world
        vps = [self.vessel_params(i) for i in range(self.n_vessels)]
        env: dict[str, Any] = {
            "seed": w.seed, "width": w.width, "height": w.height, "r": w.r0,
            "v_rel_max": w.v_rel_max, "p": w.p, "v_range": list(w.v_range),
            "obs_r_range": list(w.obs_r_range), "clear_r": w.clear_r,
            "timestep_penalty": w.timestep_penalty, "collision_penalty": w.collision_penalty,
            "goal_reward": w.goal_reward,
            "cores": {
                "positions": self.core_pos.tolist(),
                "clockwise": [int(c) for c in self.core_clockwise],
                "Gamma": self.core_gamma.tolist(),
            },
            "obstacles": {"positions": self.obstacle_pos.tolist(), "r": self.obstacle_r.tolist()},
        }
        robots: dict[str, Any] = {
            "cooperative": [True] * self.n_vessels,
            "dt": [vp.dt for vp in vps],
            "N": [vp.n_sub for vp in vps],
            "length": [vp.length for vp in vps],
            "width": [vp.width for vp in vps],
            "r": [vp.r for vp in vps],
            "detect_r": [vp.detect_r for vp in vps],
            "goal_dis": [vp.goal_dis for vp in vps],
            "obs_dis": [vp.obs_dis for vp in vps],
            "max_speed": [vp.max_speed for vp in vps],
            "a": [list(vp.a) for vp in vps],
            "w": [list(vp.w) for vp in vps],
            "start": self.start.tolist(),
            "goal": self.goal.tolist(),
            "init_theta": self.init_theta.tolist(),
            "init_speed": self.init_speed.tolist(),
            "perception": {
                "range": [vp.perception_range for vp in vps],
                "angle": [vp.perception_angle for vp in vps],
            },
        }
        out: dict[str, Any] = {"env": env, "robots": robots}
        if self.level is not None:
            out["level"] = self.level
        return out

    def to_asvnav_dict(self) -> dict[str, Any]:
        """The scenario in asvnav's own format: one record per object."""
        w = self.world
        out: dict[str, Any] = {
            "format": ASVNAV_FORMAT,
            "version": ASVNAV_FORMAT_VERSION,
            "name": self.name,
            "level": self.level,
            "world": {
                "width": w.width, "height": w.height, "r0": w.r0, "v_rel_max": w.v_rel_max,
                "p": w.p, "v_range": list(w.v_range), "obs_r_range": list(w.obs_r_range),
                "clear_r": w.clear_r, "timestep_penalty": w.timestep_penalty,
                "collision_penalty": w.collision_penalty, "goal_reward": w.goal_reward,
                "seed": w.seed,
            },
            "vortices": [
                {"x": float(p[0]), "y": float(p[1]), "gamma": float(g), "clockwise": bool(c)}
                for p, g, c in zip(self.core_pos, self.core_gamma, self.core_clockwise,
                                   strict=True)
            ],
            "obstacles": [
                {"x": float(p[0]), "y": float(p[1]), "r": float(r)}
                for p, r in zip(self.obstacle_pos, self.obstacle_r, strict=True)
            ],
            "vessels": [],
        }
        for i in range(self.n_vessels):
            rec: dict[str, Any] = {
                "start": self.start[i].tolist(),
                "goal": self.goal[i].tolist(),
                "heading": float(self.init_theta[i]),
                "speed": float(self.init_speed[i]),
            }
            if self.vessels is not None and self.vessels[i] != VesselParams():
                rec["params"] = _vessel_params_dict(self.vessels[i])
            out["vessels"].append(rec)
        return out


def _triple(values: Any) -> tuple[float, float, float]:
    """Three numbers as a tuple of floats (checked to be 3 before)."""
    a, b, c = (float(x) for x in values)
    return a, b, c


def _normalized(vp: VesselParams) -> VesselParams:
    """A checked VesselParams with plain float fields (n_sub int, a and w float tuples)."""
    return VesselParams(
        dt=float(vp.dt), n_sub=int(vp.n_sub), length=float(vp.length), width=float(vp.width),
        r=float(vp.r), detect_r=float(vp.detect_r), goal_dis=float(vp.goal_dis),
        obs_dis=float(vp.obs_dis), max_speed=float(vp.max_speed),
        a=_triple(vp.a), w=_triple(vp.w), perception_range=float(vp.perception_range),
        perception_angle=float(vp.perception_angle),
    )


def _vessel_params_dict(vp: VesselParams) -> dict[str, Any]:
    return {
        "dt": vp.dt, "n_sub": vp.n_sub, "length": vp.length, "width": vp.width, "r": vp.r,
        "detect_r": vp.detect_r, "goal_dis": vp.goal_dis, "obs_dis": vp.obs_dis,
        "max_speed": vp.max_speed, "a": list(vp.a), "w": list(vp.w),
        "perception_range": vp.perception_range, "perception_angle": vp.perception_angle,
    }


#: Longest list read as an array (every per-object list is far shorter under the limits).
_MAX_LIST = 4 * (MAX_VESSELS + MAX_OBSTACLES + MAX_VORTICES)


_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxstring, _REPR.maxother, _REPR.maxlong = 2, 40, 40, 40
_REPR.maxtuple = _REPR.maxlist = _REPR.maxdict = _REPR.maxset = 4


def _short(value: Any) -> str:
    """A printable repr of a value of a file, at most 40 characters; bounded work however
    large the value (a list of 10^6 items is not rendered whole)."""
    try:
        text = _REPR.repr(value)
    except ValueError:  # an integer past Python's digit limit has no repr
        text = f"<{type(value).__name__} too large to show>"
    return printable(text, 40)


_NUMBER_TYPES = frozenset({int, float})


def _first_non_number(x: Any, depth: int, bools: bool
                      ) -> tuple[tuple[int, ...], Any] | None:
    """(index path, leaf) of the first leaf of `x` that is not an int or a float (nor a bool,
    unless `bools`), where `x` is a number or lists (or tuples) nested `depth` deep; None if
    there is none. Lists nested deeper are left to the shape check."""
    if isinstance(x, list | tuple):
        if depth < 0:
            return None
        for i, y in enumerate(x):
            if type(y) in _NUMBER_TYPES:  # the common case, at list speed
                continue
            bad = _first_non_number(y, depth - 1, bools)
            if bad is not None:
                return (i, *bad[0]), bad[1]
        return None
    if isinstance(x, np.ndarray):
        return None if x.dtype.kind in "iuf" + "b" * bools else ((), x)
    if isinstance(x, bool | np.bool_):
        return None if bools else ((), x)
    if isinstance(x, int | float | np.integer | np.floating):
        return None
    return (), x


class _Reader:
    """Fetches fields from a nested dict, with errors that name the source and the field."""

    def __init__(self, source: str) -> None:
        self.source = source

    def get(self, d: Any, key: str, path: str, default: Any = ...) -> Any:
        if not isinstance(d, dict):
            raise ScenarioError(f"{self.source}: field {path!r}: expected an object")
        if key not in d:
            if default is not ...:
                return default
            raise ScenarioError(f"{self.source}: missing field {f'{path}.{key}'.lstrip('.')!r}")
        return d[key]

    def array(self, value: Any, path: str, shape_tail: tuple[int, ...] = (),
              bools: bool = False) -> np.ndarray:
        """The numbers of `value` (a list or tuple, of them for a `shape_tail`), float64
        [n, *shape_tail]; ints and floats only (bools too if `bools`), all finite."""
        if isinstance(value, list | tuple) and len(value) > _MAX_LIST:
            raise ScenarioError(f"{self.source}: field {path!r}: {len(value):,} entries; the "
                                f"limit is {_MAX_LIST:,}")
        bad = _first_non_number(value, len(shape_tail), bools)
        if bad is not None:  # numpy would turn "20" and true into numbers
            index, leaf = bad
            raise ScenarioError(f"{self.source}: field "
                                f"{path + ''.join(f'[{i}]' for i in index)!r}: expected a "
                                f"number, got {type(leaf).__name__}")
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError, OverflowError):
            raise ScenarioError(f"{self.source}: field {path!r}: not numeric") from None
        if arr.size == 0:
            arr = arr.reshape((0, *shape_tail))
        if arr.ndim != 1 + len(shape_tail) or arr.shape[1:] != shape_tail:
            want = "a list of " + (f"{shape_tail[0]}-vectors" if shape_tail else "numbers")
            raise ScenarioError(f"{self.source}: field {path!r}: expected {want}, got "
                                f"shape {arr.shape}")
        if not np.all(np.isfinite(arr)):  # named down to the entry: 'robots.dt[3]'
            at = "".join(f"[{i}]" for i in np.argwhere(~np.isfinite(arr))[0])
            raise ScenarioError(f"{self.source}: field {path + at!r}: non-finite value")
        return arr

    def point(self, value: Any, path: str) -> np.ndarray:
        """An [x, y] pair, float64 [2]."""
        arr = self.array(value, path)
        if arr.shape != (2,):
            raise ScenarioError(f"{self.source}: field {path!r}: expected [x, y], got "
                                f"{arr.shape[0]} number(s)")
        return arr

    def number(self, value: Any, path: str) -> float:
        why = check_number(value, -math.inf, math.inf)
        if why is not None:
            raise ScenarioError(f"{self.source}: field {path!r}: {why}")
        return float(value)

    def flag(self, value: Any, path: str) -> bool:
        """A boolean: true/false, or the integers 0 and 1."""
        if isinstance(value, bool):
            return value
        if isinstance(value, int) and value in (0, 1):
            return bool(value)
        raise ScenarioError(f"{self.source}: field {path!r}: expected true or false, got "
                            f"{_short(value)}")


def from_reference_dict(d: Any, source: str = "scenario") -> Scenario:
    """Parse a scenario in the reference format. Raises ScenarioError naming the field."""
    rd = _Reader(source)
    env = rd.get(d, "env", "")
    robots = rd.get(d, "robots", "")
    cores = rd.get(env, "cores", "env")
    obst = rd.get(env, "obstacles", "env")
    wd = WorldParams()
    world = WorldParams(
        width=rd.number(rd.get(env, "width", "env", wd.width), "env.width"),
        height=rd.number(rd.get(env, "height", "env", wd.height), "env.height"),
        r0=rd.number(rd.get(env, "r", "env", wd.r0), "env.r"),
        v_rel_max=rd.number(rd.get(env, "v_rel_max", "env", wd.v_rel_max), "env.v_rel_max"),
        p=rd.number(rd.get(env, "p", "env", wd.p), "env.p"),
        v_range=tuple(rd.array(rd.get(env, "v_range", "env", list(wd.v_range)), "env.v_range")),
        obs_r_range=tuple(rd.array(rd.get(env, "obs_r_range", "env", list(wd.obs_r_range)),
                                   "env.obs_r_range")),
        clear_r=rd.number(rd.get(env, "clear_r", "env", wd.clear_r), "env.clear_r"),
        timestep_penalty=rd.number(rd.get(env, "timestep_penalty", "env", wd.timestep_penalty),
                                   "env.timestep_penalty"),
        collision_penalty=rd.number(rd.get(env, "collision_penalty", "env",
                                           wd.collision_penalty), "env.collision_penalty"),
        goal_reward=rd.number(rd.get(env, "goal_reward", "env", wd.goal_reward),
                              "env.goal_reward"),
        seed=rd.get(env, "seed", "env", None),
    )
    core_pos = rd.array(rd.get(cores, "positions", "env.cores"), "env.cores.positions", (2,))
    clockwise = rd.array(rd.get(cores, "clockwise", "env.cores"), "env.cores.clockwise",
                         bools=True)
    if not np.all((clockwise == 0) | (clockwise == 1)):
        raise ScenarioError(f"{source}: field 'env.cores.clockwise': expected 0/1 or "
                            "true/false entries")
    gamma = rd.array(rd.get(cores, "Gamma", "env.cores"), "env.cores.Gamma")
    opos = rd.array(rd.get(obst, "positions", "env.obstacles"), "env.obstacles.positions", (2,))
    orad = rd.array(rd.get(obst, "r", "env.obstacles"), "env.obstacles.r")
    start = rd.array(rd.get(robots, "start", "robots"), "robots.start", (2,))
    n = start.shape[0]
    if n > MAX_VESSELS:  # before any per-vessel work
        raise ScenarioError(f"{source}: field 'robots.start': {n:,} vessels; the limit is "
                            f"{MAX_VESSELS}")
    goal = rd.array(rd.get(robots, "goal", "robots"), "robots.goal", (2,))
    theta = rd.array(rd.get(robots, "init_theta", "robots"), "robots.init_theta")
    speed = rd.array(rd.get(robots, "init_speed", "robots"), "robots.init_speed")

    def per_vessel(key: str, default: Any, tail: tuple[int, ...] = ()) -> np.ndarray:
        value = rd.get(robots, key, "robots", None)
        if value is None:
            return np.broadcast_to(np.asarray(default, dtype=np.float64), (n, *tail))
        arr = rd.array(value, f"robots.{key}", tail)
        if arr.shape[0] != n:
            raise ScenarioError(f"{source}: field 'robots.{key}': expected {n} entries "
                                f"(one per vessel), got {arr.shape[0]}")
        return arr

    dv = VesselParams()
    perception = rd.get(robots, "perception", "robots", {})
    prange_ = perception.get("range") if isinstance(perception, dict) else None
    pangle = perception.get("angle") if isinstance(perception, dict) else None
    cols = {
        "dt": per_vessel("dt", dv.dt), "N": per_vessel("N", dv.n_sub),
        "length": per_vessel("length", dv.length), "width": per_vessel("width", dv.width),
        "r": per_vessel("r", dv.r), "detect_r": per_vessel("detect_r", dv.detect_r),
        "goal_dis": per_vessel("goal_dis", dv.goal_dis),
        "obs_dis": per_vessel("obs_dis", dv.obs_dis),
        "max_speed": per_vessel("max_speed", dv.max_speed),
        "a": per_vessel("a", dv.a, (3,)), "w": per_vessel("w", dv.w, (3,)),
    }
    prange_arr = (np.full(n, dv.perception_range) if prange_ is None
                  else rd.array(prange_, "robots.perception.range"))
    pangle_arr = (np.full(n, dv.perception_angle) if pangle is None
                  else rd.array(pangle, "robots.perception.angle"))
    for key, arr in (("perception.range", prange_arr), ("perception.angle", pangle_arr)):
        if arr.shape[0] != n:
            raise ScenarioError(f"{source}: field 'robots.{key}': expected {n} entries")
    for key, val in cols.items():
        if key == "N" and not np.all(val == np.round(val)):
            raise ScenarioError(f"{source}: field 'robots.N': must be integers")
    vessels = [
        VesselParams(
            dt=float(cols["dt"][i]), n_sub=int(cols["N"][i]), length=float(cols["length"][i]),
            width=float(cols["width"][i]), r=float(cols["r"][i]),
            detect_r=float(cols["detect_r"][i]), goal_dis=float(cols["goal_dis"][i]),
            obs_dis=float(cols["obs_dis"][i]), max_speed=float(cols["max_speed"][i]),
            a=_triple(cols["a"][i]), w=_triple(cols["w"][i]),
            perception_range=float(prange_arr[i]), perception_angle=float(pangle_arr[i]),
        )
        for i in range(n)
    ]
    level = d.get("level") if isinstance(d, dict) else None
    if level is not None and (isinstance(level, bool) or not isinstance(level, int)):
        raise ScenarioError(f"{source}: field 'level': expected an integer")
    sc = Scenario.__new__(Scenario)
    sc.core_pos, sc.core_clockwise, sc.core_gamma = core_pos, clockwise.astype(bool), gamma
    sc.obstacle_pos, sc.obstacle_r = opos, orad
    sc.start, sc.goal, sc.init_theta, sc.init_speed = start, goal, theta, speed
    sc.world = world
    sc.vessels = None if all(v == dv for v in vessels) else vessels
    sc.level = level
    sc.name = None
    try:
        sc.validate(source)
    except ScenarioError:
        raise
    return sc


#: validate()'s field names (reference format) -> the same fields in asvnav's format
_ASVNAV_FIELD_NAMES = {
    "cores.clockwise": "vortices[].clockwise", "cores.Gamma": "vortices[].gamma",
    "core_pos": "vortices[].x/y", "core_gamma": "vortices[].gamma",
    "obstacles.r": "obstacles[].r", "obstacle_pos": "obstacles[].x/y",
    "obstacles.positions": "obstacles", "cores.positions": "vortices",
    "obstacle_r": "obstacles[].r", "robots.start": "vessels", "start": "vessels[].start",
    "robots.goal": "vessels[].goal", "goal": "vessels[].goal",
    "robots.init_theta": "vessels[].heading", "init_theta": "vessels[].heading",
    "robots.init_speed": "vessels[].speed", "init_speed": "vessels[].speed",
    "env.r": "world.r0", "env.width": "world.width", "env.height": "world.height",
    "robots": "vessels",
}


_VESSEL_PARAM_KEYS = tuple(f.name for f in fields(VesselParams))
_RECORD_LIMITS = {"vortices": MAX_VORTICES, "obstacles": MAX_OBSTACLES, "vessels": MAX_VESSELS}
_VESSEL_ATTR = {ref: attr for attr, ref, *_ in VESSEL_LIMITS} | {
    "perception.angle": "perception_angle"}
_WORLD_ATTR = {ref: attr for attr, ref, *_ in WORLD_LIMITS + WORLD_RANGES} | {"seed": "seed"}


def _asvnav_field_names(msg: str) -> str:
    """validate()'s messages name fields as the reference format does; say them as asvnav's."""
    for ref_name, own in _ASVNAV_FIELD_NAMES.items():
        msg = msg.replace(f"field {ref_name!r}", f"field {own!r}")
    msg = re.sub(r"field 'robots\.([\w./]+)\[(\d+)\]((?:\[\d+\])?)'",
                 lambda m: f"field 'vessels[{m[2]}].params.{_VESSEL_ATTR.get(m[1], m[1])}{m[3]}'",
                 msg)
    return re.sub(r"field 'env\.(\w+)((?:\[\d+\])?)'",
                  lambda m: f"field 'world.{_WORLD_ATTR.get(m[1], m[1])}{m[2]}'", msg)


def from_asvnav_dict(d: Any, source: str = "scenario") -> Scenario:
    """Parse a scenario in asvnav's own format. Raises ScenarioError naming the field."""
    rd = _Reader(source)
    if rd.get(d, "format", "") != ASVNAV_FORMAT:
        raise ScenarioError(f"{source}: field 'format': expected {ASVNAV_FORMAT!r}")
    version = rd.get(d, "version", "")
    if isinstance(version, bool) or version != ASVNAV_FORMAT_VERSION:
        raise ScenarioError(f"{source}: field 'version': unsupported version "
                            f"{printable(repr(version), 60)} "
                            f"(this asvnav reads version {ASVNAV_FORMAT_VERSION})")
    wdict = rd.get(d, "world", "", {})
    if not isinstance(wdict, dict):
        raise ScenarioError(f"{source}: field 'world': expected an object")
    wd = WorldParams()
    kw: dict[str, Any] = {}
    for key in ("width", "height", "r0", "v_rel_max", "p", "clear_r", "timestep_penalty",
                "collision_penalty", "goal_reward"):
        if key in wdict:
            kw[key] = rd.number(wdict[key], f"world.{key}")
    for key in ("v_range", "obs_r_range"):
        if key in wdict:
            kw[key] = tuple(rd.array(wdict[key], f"world.{key}"))
    kw["seed"] = wdict.get("seed", wd.seed)
    world = WorldParams(**kw)

    def records(key: str, fields: tuple[str, ...]) -> list[dict[str, Any]]:
        recs = rd.get(d, key, "", [])
        if not isinstance(recs, list):
            raise ScenarioError(f"{source}: field {key!r}: expected a list")
        limit = _RECORD_LIMITS[key]
        if len(recs) > limit:
            raise ScenarioError(f"{source}: field {key!r}: {len(recs):,} {key}; the limit is "
                                f"{limit:,}")
        for i, rec in enumerate(recs):
            for f in fields:
                rd.get(rec, f, f"{key}[{i}]")
        return recs

    vort = records("vortices", ("x", "y", "gamma", "clockwise"))
    obs = records("obstacles", ("x", "y", "r"))
    ves = records("vessels", ("start", "goal", "heading", "speed"))
    vessels: list[VesselParams] = []
    for i, rec in enumerate(ves):
        p = rec.get("params")
        if p is None:
            vessels.append(VesselParams())
            continue
        if not isinstance(p, dict):
            raise ScenarioError(f"{source}: field 'vessels[{i}].params': expected an object")
        unknown = sorted(set(p) - set(_VESSEL_PARAM_KEYS))
        if unknown:
            raise ScenarioError(f"{source}: field 'vessels[{i}].params': unknown parameter "
                                f"{_short(unknown[0])} (known: {', '.join(_VESSEL_PARAM_KEYS)})")
        try:
            p = dict(p)
            if "a" in p:
                p["a"] = tuple(p["a"])
            if "w" in p:
                p["w"] = tuple(p["w"])
            vessels.append(VesselParams(**p))
        except TypeError as exc:
            raise ScenarioError(f"{source}: field 'vessels[{i}].params': {exc}") from None
    try:
        f64 = np.float64
        sc = Scenario(
            core_pos=np.array([[rd.number(v["x"], f"vortices[{i}].x"),
                                rd.number(v["y"], f"vortices[{i}].y")]
                               for i, v in enumerate(vort)], f64).reshape(-1, 2),
            core_clockwise=np.array([rd.flag(v["clockwise"], f"vortices[{i}].clockwise")
                                     for i, v in enumerate(vort)], bool),
            core_gamma=np.array([rd.number(v["gamma"], f"vortices[{i}].gamma")
                                 for i, v in enumerate(vort)], f64),
            obstacle_pos=np.array([[rd.number(o["x"], f"obstacles[{i}].x"),
                                    rd.number(o["y"], f"obstacles[{i}].y")]
                                   for i, o in enumerate(obs)], f64).reshape(-1, 2),
            obstacle_r=np.array([rd.number(o["r"], f"obstacles[{i}].r")
                                 for i, o in enumerate(obs)], f64),
            start=np.array([rd.point(v["start"], f"vessels[{i}].start")
                            for i, v in enumerate(ves)], f64).reshape(-1, 2),
            goal=np.array([rd.point(v["goal"], f"vessels[{i}].goal")
                           for i, v in enumerate(ves)], f64).reshape(-1, 2),
            init_theta=np.array([rd.number(v["heading"], f"vessels[{i}].heading")
                                 for i, v in enumerate(ves)], f64),
            init_speed=np.array([rd.number(v["speed"], f"vessels[{i}].speed")
                                 for i, v in enumerate(ves)], f64),
            world=world,
            vessels=None if all(v == VesselParams() for v in vessels) else vessels,
            level=d.get("level"),
            name=d.get("name"),
        )
    except ScenarioError as exc:
        # validate() names fields as the reference format does; say them in this format
        msg = str(exc).replace("scenario:", f"{source}:", 1)
        raise ScenarioError(_asvnav_field_names(msg)) from None
    except ValueError as exc:
        raise ScenarioError(f"{source}: {exc}") from None
    return sc


def scenario_from_dict(d: Any, source: str = "scenario") -> Scenario:
    """Parse either format, detected from the keys."""
    if isinstance(d, dict) and d.get("format") == ASVNAV_FORMAT:
        return from_asvnav_dict(d, source)
    if isinstance(d, dict) and "env" in d and "robots" in d:
        return from_reference_dict(d, source)
    raise ScenarioError(f"{source}: not a scenario (expected the reference format with 'env' "
                        f"and 'robots', or an asvnav scenario with 'format': {ASVNAV_FORMAT!r})")
