# ruff: noqa: UP031  (%-templates on purpose: they are the cheapest way to write JSON here)
"""MCAP recording of a run: every step, every event, the scenario and the config.

One run = one MCAP file, readable by Foxglove and by `asvnav replay`. Layout:

| topic                 | schema (jsonschema)        | one message per        |
|-----------------------|----------------------------|------------------------|
| `/asvnav/state`       | `asvnav.State`             | step (step 0 = start)  |
| `/asvnav/observation` | `asvnav.Observations`      | decision step          |
| `/asvnav/action`      | `asvnav.Actions`           | decision step          |
| `/asvnav/reward`      | `asvnav.Rewards`           | decision step          |
| `/asvnav/event`       | `asvnav.Event`             | event                  |
| `/asvnav/episode`     | `asvnav.Episode`           | run (at the end)       |
| `/scene`              | `foxglove.SceneUpdate`     | vessel change (vessels)|
| `/scene/static`       | `foxglove.SceneUpdate`     | `static_every` steps   |
| `/scene/trails`       | `foxglove.SceneUpdate`     | `trail_every` steps    |
| `/tf`                 | `foxglove.FrameTransforms` | step                   |

Every message is JSON (message encoding ``json``). Per-vessel fields are columns: lists
aligned with ``ids``. Log times are simulation times (start wall clock + step * 0.5 s), so
Foxglove plays an episode at its real pace; publish times are wall clock.

Metadata records: ``asvnav`` (version, host, python), ``scenario``, ``config``, one
``vessel.<id>`` per vessel (model id, host, ...), and ``episode`` at the end. Attachments:
``scenario.json`` (asvnav scenario format, floats exact), ``config.json``, ``vessels.json``
and ``episode.json`` (the `asvnav evaluate` episode record).

Crash safety: messages go into chunks that are closed and flushed to the OS every
`flush_every` steps, so a killed process leaves a file readable up to its last chunk
(no summary section; `asvnav replay` reads such a file sequentially and says so).
"""

from __future__ import annotations

import base64
import json
import logging
import os
import platform
import socket
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from mcap.writer import CompressionType, Writer

from asvnav import __version__
from asvnav.sim.scenario import Scenario
from asvnav.sim_bridge.foxglove import (
    FRAME_TRANSFORMS_SCHEMA,
    SCENE_UPDATE_SCHEMA,
    SceneBuilder,
    trail_point,
)

log = logging.getLogger(__name__)

#: MCAP profile string of asvnav runs (custom; messages are plain JSON).
PROFILE = ""
LIBRARY = f"asvnav {__version__}"

TOPIC_STATE = "/asvnav/state"
TOPIC_OBS = "/asvnav/observation"
TOPIC_ACTION = "/asvnav/action"
TOPIC_REWARD = "/asvnav/reward"
TOPIC_EVENT = "/asvnav/event"
TOPIC_EPISODE = "/asvnav/episode"
TOPIC_SCENE = "/scene"
TOPIC_SCENE_STATIC = "/scene/static"
TOPIC_SCENE_TRAILS = "/scene/trails"
TOPIC_TF = "/tf"

#: Event types written on `/asvnav/event`.
EVENT_TYPES = ("run_started", "collision", "goal", "timeout", "fallback", "vessel_lost",
               "vessel_joined", "model_swapped", "episode_end", "shield_intervention")


def _num_list(kind: str = "number") -> dict[str, Any]:
    return {"type": "array", "items": {"type": kind}}


_NULLABLE_NUM = {"type": "array", "items": {"type": ["number", "null"]}}

SCHEMAS: dict[str, dict[str, Any]] = {
    "asvnav.State": {
        "type": "object", "title": "asvnav.State",
        "description": "Vessel states after `step` actions (columns aligned with ids). "
                       "x, y, theta, speed are rounded for display; `exact` holds the "
                       "float64 [n, 6] array (x, y, theta, speed, vx, vy) bit for bit.",
        "properties": {
            "step": {"type": "integer"}, "t": {"type": "number", "description": "sim time s"},
            "ids": _num_list("integer"), "x": _num_list(), "y": _num_list(),
            "theta": _num_list(), "speed": _num_list(), "active": _num_list("boolean"),
            "exact": {"type": "string", "contentEncoding": "base64",
                      "description": "little-endian float64 [n, 6], row-major"},
        },
    },
    "asvnav.Observations": {
        "type": "object", "title": "asvnav.Observations",
        "description": "Observations sent for decision `step`: float64 [k, 39] (ego frame, "
                       "asvnav.sim.layout), one row per id, base64 of little-endian bytes.",
        "properties": {"step": {"type": "integer"}, "ids": _num_list("integer"),
                       "obs": {"type": "string", "contentEncoding": "base64"}},
    },
    "asvnav.Actions": {
        "type": "object", "title": "asvnav.Actions",
        "description": "Actions applied at decision `step`; source is vessel, policy or "
                       "fallback; latencies in seconds (null for fallbacks).",
        "properties": {
            "step": {"type": "integer"}, "ids": _num_list("integer"),
            "action": _num_list("integer"), "source": _num_list("string"),
            "model_id": _num_list("string"), "decision_latency_s": _NULLABLE_NUM,
            "round_trip_s": _NULLABLE_NUM,
        },
    },
    "asvnav.Rewards": {
        "type": "object", "title": "asvnav.Rewards",
        "description": "Rewards and flags of the transition from `step` to `step + 1`.",
        "properties": {
            "step": {"type": "integer"}, "ids": _num_list("integer"), "reward": _num_list(),
            "collision": _num_list("boolean"), "reached": _num_list("boolean"),
            "truncated": _num_list("boolean"),
        },
    },
    "asvnav.Event": {
        "type": "object", "title": "asvnav.Event",
        "properties": {"step": {"type": "integer"},
                       "type": {"type": "string", "enum": list(EVENT_TYPES)},
                       "vessel": {"type": ["integer", "null"]},
                       "detail": {"type": "string"}},
    },
    "asvnav.Episode": {
        "type": "object", "title": "asvnav.Episode",
        "description": "The episode record, as in `asvnav evaluate`'s episodes list.",
    },
    "foxglove.SceneUpdate": SCENE_UPDATE_SCHEMA,
    "foxglove.FrameTransforms": FRAME_TRANSFORMS_SCHEMA,
}

CHANNELS: dict[str, str] = {
    TOPIC_STATE: "asvnav.State",
    TOPIC_OBS: "asvnav.Observations",
    TOPIC_ACTION: "asvnav.Actions",
    TOPIC_REWARD: "asvnav.Rewards",
    TOPIC_EVENT: "asvnav.Event",
    TOPIC_EPISODE: "asvnav.Episode",
    TOPIC_SCENE: "foxglove.SceneUpdate",
    TOPIC_SCENE_STATIC: "foxglove.SceneUpdate",
    TOPIC_SCENE_TRAILS: "foxglove.SceneUpdate",
    TOPIC_TF: "foxglove.FrameTransforms",
}

def _bools(values: np.ndarray) -> str:
    return ",".join(["true" if v else "false" for v in values.tolist()])


def _strs(values: Sequence[str]) -> str:
    return json.dumps(list(values), separators=(",", ":"))


def _floats(values: Sequence[float | None]) -> str:
    return ",".join(["null" if v is None else "%.6g" % v for v in values])


def _meta_str(value: Any) -> str:
    return value if isinstance(value, str) else json.dumps(value, default=str)


def host_info() -> dict[str, str]:
    """This host's name, OS, Python and asvnav version, as metadata strings."""
    return {"version": __version__, "host": socket.gethostname(),
            "platform": platform.platform(), "python": sys.version.split()[0],
            "pid": str(os.getpid())}


class RunRecorder:
    """Writes one run to an MCAP file (see the module docstring for the layout).

    Usage: `start(...)` once, `record_step(...)` per step, `event(...)` whenever, then
    `finish(record)`. `close()` without `finish` leaves a readable, unfinished file.
    """

    def __init__(self, path: str | os.PathLike[str], scenario: Scenario,
                 config: dict[str, Any], *, flush_every: int = 10, trail_every: int = 20,
                 static_every: int = 20, step_seconds: float = 0.5,
                 compression: str = "lz4") -> None:
        """Open `path` for writing (parent folders are created).

        flush_every: steps per chunk (crash safety); trail_every/static_every: steps between
        trail and static scene messages; step_seconds: simulated time per step.
        """
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.scenario = scenario
        self.config = dict(config)
        self.flush_every = max(1, int(flush_every))
        self.trail_every = max(1, int(trail_every))
        self.static_every = max(1, int(static_every))
        self.step_ns = int(round(step_seconds * 1e9))
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                "none": CompressionType.NONE}[compression]
        self._fh = open(self.path, "wb")  # noqa: SIM115 - closed in finish()/close()
        self._writer = Writer(self._fh, chunk_size=4 * 1024 * 1024, compression=comp)
        self._channels: dict[str, int] = {}
        self._seq = 0
        self._t0_ns = time.time_ns()
        self._scene = SceneBuilder(scenario)
        n = scenario.n_vessels
        self._ids_json = json.dumps(list(range(n)), separators=(",", ":"))
        self._trails: list[str] = [
            trail_point(float(scenario.start[i, 0]), float(scenario.start[i, 1]))
            for i in range(n)]
        self._steps_since_flush = 0
        self._active: np.ndarray | None = None
        self._open = True
        self.vessel_meta: dict[int, dict[str, Any]] = {}
        self.write_seconds = 0.0
        """Wall time spent in record_step/event (s), for the overhead figure."""
        self.write_cpu_seconds = 0.0
        """CPU time of this thread spent in record_step (s)."""

    # ------------------------------------------------------------------ helpers
    def log_time(self, step: int) -> int:
        """Log time (ns) of `step`: start wall clock + step * step_seconds."""
        return self._t0_ns + int(step) * self.step_ns

    def _put(self, topic: str, step: int, payload: bytes) -> None:
        self._seq += 1
        self._writer.add_message(self._channels[topic], log_time=self.log_time(step),
                                 data=payload, publish_time=time.time_ns(), sequence=self._seq)

    # ------------------------------------------------------------------ lifecycle
    def start(self, vessel_meta: dict[int, dict[str, Any]] | None = None) -> None:
        """Write header, schemas, channels, metadata and attachments; flush them to disk.

        vessel_meta: per vessel id, what is known about it (model id, host, status...).
        """
        w = self._writer
        w.start(profile=PROFILE, library=LIBRARY)
        schema_ids = {name: w.register_schema(name, "jsonschema", json.dumps(s).encode())
                      for name, s in SCHEMAS.items()}
        for topic, schema in CHANNELS.items():
            self._channels[topic] = w.register_channel(topic, "json", schema_ids[schema])
        now = time.time_ns()
        sc = self.scenario
        w.add_metadata("asvnav", host_info())
        w.add_metadata("scenario", {
            "name": str(sc.name), "level": str(sc.level), "n_vessels": str(sc.n_vessels),
            "n_cores": str(sc.n_cores), "n_obstacles": str(sc.n_obstacles)})
        w.add_metadata("config", {k: _meta_str(v) for k, v in self.config.items()})
        scen = json.dumps(sc.to_asvnav_dict()).encode()
        w.add_attachment(now, now, "scenario.json", "application/json", scen)
        w.add_attachment(now, now, "config.json", "application/json",
                         json.dumps(self.config, indent=1, default=str).encode())
        for vid, meta in sorted((vessel_meta or {}).items()):
            self.set_vessel_meta(vid, meta)
        if vessel_meta:
            w.add_attachment(now, now, "vessels.json", "application/json",
                             json.dumps({str(k): v for k, v in vessel_meta.items()},
                                        default=str).encode())
        self._put(TOPIC_SCENE_STATIC, 0, self._scene.static_update(self.log_time(0)))
        w.flush()

    def set_vessel_meta(self, vessel: int, meta: dict[str, Any]) -> None:
        """Write a ``vessel.<id>`` metadata record (model id, host, model metadata...)."""
        self.vessel_meta[vessel] = dict(meta)
        self._writer.add_metadata(f"vessel.{vessel}",
                                  {str(k): _meta_str(v) for k, v in meta.items()})

    def record_initial(self, states: np.ndarray, active: np.ndarray) -> None:
        """Log the state at step 0. states: [n, 6] (x, y, theta, speed, vx, vy); active: [n]."""
        t = time.perf_counter()
        self._put_state(0, states, active)
        self.write_seconds += time.perf_counter() - t

    def _put_state(self, step: int, states: np.ndarray, active: np.ndarray) -> None:
        exact = np.ascontiguousarray(states, dtype="<f8")
        cols = exact[:, :4].T.tolist()
        n = exact.shape[0]
        f3 = ",".join(["%.3f"] * n)
        msg = ('{"step":%d,"t":%s,"ids":%s,"x":[%s],"y":[%s],"theta":[%s],"speed":[%s],'
               '"active":[%s],"exact":"%s"}' % (
                   step, repr(step * self.step_ns / 1e9), self._ids_json,
                   f3 % tuple(cols[0]), f3 % tuple(cols[1]), f3 % tuple(cols[2]),
                   f3 % tuple(cols[3]), _bools(active),
                   base64.b64encode(exact.tobytes()).decode("ascii")))
        self._put(TOPIC_STATE, step, msg.encode())
        lt = self.log_time(step)
        self._put(TOPIC_TF, step, self._scene.frame_transforms(lt, states))
        if (self._active is None or step % self.static_every == 0
                or not np.array_equal(active, self._active)):
            self._put(TOPIC_SCENE, step, self._scene.vessel_update(lt, active))
            self._active = active.copy()

    def record_step(self, step: int, ids: Sequence[int], obs: np.ndarray,
                    decisions: dict[str, list[Any]], reward: np.ndarray,
                    collision: np.ndarray, reached: np.ndarray, truncated: np.ndarray,
                    states: np.ndarray, active: np.ndarray) -> None:
        """Log decision step `step` and the state after it.

        ids: the k vessels that decided; obs: [k, 39] what they were sent; decisions: columns
        "action", "source", "model_id", "decision_latency_s", "round_trip_s" (k entries each);
        reward/collision/reached/truncated: [n] for every vessel; states: [n, 6] and
        active: [n] after the step.
        """
        t = time.perf_counter()
        c = time.thread_time()
        ids = list(ids)
        ids_json = "[" + ",".join(map(str, ids)) + "]"
        raw = np.ascontiguousarray(obs, dtype="<f8").tobytes()
        self._put(TOPIC_OBS, step, ('{"step":%d,"ids":%s,"obs":"%s"}' % (
            step, ids_json, base64.b64encode(raw).decode("ascii"))).encode())
        self._put(TOPIC_ACTION, step, (
            '{"step":%d,"ids":%s,"action":[%s],"source":%s,"model_id":%s,'
            '"decision_latency_s":[%s],"round_trip_s":[%s]}' % (
                step, ids_json, ",".join(map(str, decisions["action"])),
                _strs(decisions["source"]), _strs(decisions["model_id"]),
                _floats(decisions["decision_latency_s"]),
                _floats(decisions["round_trip_s"]))).encode())
        self._put(TOPIC_REWARD, step, (
            '{"step":%d,"ids":%s,"reward":[%s],"collision":[%s],"reached":[%s],'
            '"truncated":[%s]}' % (
                step, ids_json, ",".join(map(repr, reward[ids].tolist())),
                _bools(collision[ids]), _bools(reached[ids]), _bools(truncated[ids]))
        ).encode())
        nxt = step + 1
        self._put_state(nxt, states, active)
        xy = states[ids, :2].tolist()
        for i, (x, y) in zip(ids, xy, strict=True):
            self._trails[i] += "," + trail_point(x, y)
        if nxt % self.trail_every == 0:
            self._put(TOPIC_SCENE_TRAILS, nxt,
                      self._scene.trail_update(self.log_time(nxt), self._trails))
        if nxt % self.static_every == 0:
            self._put(TOPIC_SCENE_STATIC, nxt, self._scene.static_update(self.log_time(nxt)))
        self._steps_since_flush += 1
        if self._steps_since_flush >= self.flush_every:
            self._writer.flush()
            self._steps_since_flush = 0
        self.write_cpu_seconds += time.thread_time() - c
        self.write_seconds += time.perf_counter() - t

    def event(self, step: int, type: str, vessel: int | None = None, detail: str = "") -> None:
        """Log an event (one of EVENT_TYPES) at `step`, about `vessel` (None: the run)."""
        if type not in EVENT_TYPES:
            raise ValueError(f"unknown event type {type!r}")
        t = time.perf_counter()
        log.info("event step %d %s vessel %s %s", step, type, vessel, detail)
        self._put(TOPIC_EVENT, step, json.dumps({"step": step, "type": type, "vessel": vessel,
                                                 "detail": detail}).encode())
        self.write_seconds += time.perf_counter() - t

    def finish(self, record: dict[str, Any], step: int) -> None:
        """Log the episode record (topic, metadata, attachment) and close the file."""
        if not self._open:
            return
        self._put(TOPIC_SCENE_TRAILS, step, self._scene.trail_update(self.log_time(step),
                                                                      self._trails))
        payload = json.dumps(record).encode()
        self._put(TOPIC_EPISODE, step, payload)
        w = self._writer
        w.flush()
        w.add_metadata("episode", {
            "success": str(record.get("success")), "collisions": str(record.get("collisions")),
            "timeouts": str(record.get("timeouts")), "steps": str(step),
            "outcomes": json.dumps([v["outcome"] for v in record.get("vessels", [])])})
        now = time.time_ns()
        w.add_attachment(now, now, "episode.json", "application/json", payload)
        w.finish()
        self._fh.close()
        self._open = False

    def close(self) -> None:
        """Flush what was recorded and close the file without a summary (an aborted run)."""
        if not self._open:
            return
        try:
            self._writer.flush()
        finally:
            self._fh.close()
            self._open = False
