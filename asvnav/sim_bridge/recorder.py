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

Crash safety: messages go into chunks that are closed every `flush_every` steps. Each
time, the new chunk and its message indexes go to the file in one write together with a
provisional summary section and footer (the next write starts over them): a killed
process (even SIGKILL) leaves a complete, indexed MCAP file up to its last chunk, which
any MCAP reader opens. SIGINT/SIGTERM end the run through `close()`, which writes the
final summary. The file is opened exclusively: an existing file is never overwritten
unless `overwrite=True`.
"""

from __future__ import annotations

import base64
import copy
import json
import logging
import math
import os
import platform
import re
import signal
import socket
import struct
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from mcap.data_stream import RecordBuilder
from mcap.records import MessageIndex
from mcap.writer import CompressionType, Writer

from asvnav import __version__
from asvnav.errors import printable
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
TOPIC_SCENE_MARKERS = "/scene/markers"
TOPIC_TF = "/tf"

#: Event types the bridge itself writes on `/asvnav/event`. Any other kind that matches
#: EVENT_KIND_RE may be logged too (e.g. "shield_intervention" from a safety layer).
EVENT_TYPES = ("run_started", "collision", "goal", "timeout", "fallback", "vessel_lost",
               "vessel_joined", "model_swapped", "episode_end", "shield_intervention",
               "interrupted", "non_finite", "invalid_event", "actions_refused")
#: What an event kind may look like: short, lower case, no spaces or control characters.
EVENT_KIND_RE = re.compile(r"[a-z][a-z0-9_.\-]{0,63}")
#: Event kinds that draw a marker on their vessel in the 3D scene (`/scene/markers`).
MARKER_EVENTS = ("shield_intervention",)
#: How long a marker stays in the scene after its event (ns of log time).
MARKER_LIFETIME_NS = 3_000_000_000
#: Longest event detail kept (characters).
MAX_DETAIL = 1000
#: Points per vessel in one `/scene/trails` message (longer tracks are thinned).
TRAIL_MAX_POINTS = 400


#: An MCAP Message record up to its data: opcode, record length (22 + data), channel id,
#: sequence, log time, publish time (the bytes `mcap.records.Message.write` produces).
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")
_MESSAGE_OPCODE = 0x05


class _MessageIndex(MessageIndex):
    """A chunk's message index of one channel, written in one piece (same bytes as
    `MessageIndex.write`: opcode, length, channel id, records length, (time, offset)
    pairs)."""

    def write(self, stream: Any) -> None:
        """Append the record to a RecordBuilder."""
        n = len(self.records)
        stream.write(_INDEX_HEAD.pack(_MESSAGE_INDEX_OPCODE, 6 + 16 * n, self.channel_id,
                                      16 * n))
        if n:
            stream.write(np.asarray(self.records, dtype="<u8").tobytes())


_INDEX_HEAD = struct.Struct("<BQHI")
_MESSAGE_INDEX_OPCODE = 0x07


class _CachedRecord:
    """A summary record serialized once: `write` puts the same bytes again.

    The summary section (schemas, channels, chunk, metadata and attachment indexes) is
    written again at every commit; all of it but the statistics is immutable once made, so
    each record is encoded once instead of field by field at each commit (the chunk indexes
    alone grow with the run). Other attributes are the record's.
    """

    __slots__ = ("_bytes", "_record")

    def __init__(self, record: Any) -> None:
        b = RecordBuilder()
        record.write(b)
        self._bytes = b.end()
        self._record = record

    def write(self, stream: Any) -> None:
        """Append the record's bytes to a RecordBuilder."""
        stream.write(self._bytes)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._record, name)


#: The Writer's summary containers whose records `_CachedRecord` may replace.
_SUMMARY_LISTS = ("_Writer__chunk_indices", "_Writer__metadata_indexes",
                  "_Writer__attachment_indexes")
_SUMMARY_DICTS = ("_Writer__schemas", "_Writer__channels")


class RecorderError(ValueError):
    """The recorder refuses an input (an existing file, an unknown vessel, a bad kind)."""


class LiveSink(Protocol):
    """Where the recorder also sends every message as it is written (a live view)."""

    def add_channel(self, topic: str, schema_name: str, schema: bytes) -> None:
        """Declare a channel (JSON messages, JSON schema `schema`)."""

    def log(self, topic: str, payload: bytes, log_time: int) -> None:
        """Send one message of `topic`."""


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
        "description": "An event: the bridge's own kinds (run_started, collision, goal, "
                       "timeout, fallback, vessel_lost, vessel_joined, model_swapped, "
                       "episode_end, interrupted, non_finite) or any other kind "
                       "(e.g. shield_intervention); vessel null: about the run.",
        "properties": {"step": {"type": "integer"},
                       "type": {"type": "string", "pattern": "^[a-z][a-z0-9_.\\-]{0,63}$"},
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
    TOPIC_SCENE_MARKERS: "foxglove.SceneUpdate",
    TOPIC_TF: "foxglove.FrameTransforms",
}

def live_channels() -> dict[str, tuple[str, bytes]]:
    """Every channel of a run log: topic -> (schema name, JSON schema bytes), as written."""
    return {topic: (schema, json.dumps(SCHEMAS[schema]).encode())
            for topic, schema in CHANNELS.items()}


def _bools(values: np.ndarray) -> str:
    return ",".join(["true" if v else "false" for v in values.tolist()])


def _strs(values: Sequence[str]) -> str:
    """Strings as a JSON list; the last few lists are remembered (a step's sources and
    model ids are mostly those of the step before)."""
    key = tuple(values)
    text = _STRS_SEEN.get(key)
    if text is None:
        text = json.dumps([str(v) for v in values], separators=(",", ":"))
        if len(_STRS_SEEN) >= 64:
            _STRS_SEEN.clear()
        _STRS_SEEN[key] = text
    return text


_STRS_SEEN: dict[tuple[Any, ...], str] = {}


def _floats(values: Sequence[float | None]) -> str:
    """Numbers as JSON text; None and non-finite values become null."""
    return ",".join(["null" if v is None or not math.isfinite(v) else "%.6g" % v
                     for v in values])


def _fixed3(values: list[float]) -> str:
    """"%.3f" numbers as JSON text, non-finite ones as null (JSON has no inf or NaN)."""
    return ",".join(["%.3f" % v if math.isfinite(v) else "null" for v in values])


def json_safe(value: Any) -> Any:
    """`value` with every non-finite float replaced by None (nested dicts/lists/tuples)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    return value


def dumps_safe(value: Any, **kw: Any) -> str:
    """json.dumps that never writes NaN or Infinity (they become null)."""
    try:
        return json.dumps(value, allow_nan=False, **kw)
    except ValueError:
        return json.dumps(json_safe(value), allow_nan=False, **kw)


def _meta_str(value: Any) -> str:
    return value if isinstance(value, str) else dumps_safe(value, default=str)


class _CommitSink:
    """The mcap Writer's output: bytes collect in memory and go to the file in `commit`.

    commit(tail) writes everything collected since the last commit plus `tail` (a
    provisional summary and footer) with one positioned write at the end of the committed
    data, so the file on disk is a complete MCAP file after every commit; the next commit
    overwrites the old tail.
    """

    # not an io.RawIOBase: the mcap Writer would wrap one in a BufferedWriter

    def __init__(self, fd: int) -> None:
        self._fd = fd
        self._base = 0
        self._buf = bytearray()

    def writable(self) -> bool:
        return True

    def write(self, data: Any) -> int:
        self._buf += data
        return len(data)

    def tell(self) -> int:
        return self._base + len(self._buf)

    def flush(self) -> None:
        """Nothing: bytes reach the file in `commit` only."""

    def commit(self, tail: bytes = b"") -> None:
        data = bytes(self._buf) + tail
        view = memoryview(data)
        pos = self._base
        while view:
            n = os.pwrite(self._fd, view, pos)
            view = view[n:]
            pos += n
        self._base += len(self._buf)
        self._buf.clear()
        if os.fstat(self._fd).st_size > pos:
            os.ftruncate(self._fd, pos)


class _OffsetBuffer:
    """An in-memory stream whose tell() starts at `base` (a provisional summary's home)."""

    def __init__(self, base: int) -> None:
        self._base = base
        self.data = bytearray()

    def writable(self) -> bool:
        return True

    def write(self, data: Any) -> int:
        self.data += data
        return len(data)

    def tell(self) -> int:
        return self._base + len(self.data)

    def flush(self) -> None:
        """Nothing to flush."""


@contextmanager
def _signals_held() -> Iterator[None]:
    """Hold SIGINT/SIGTERM/SIGHUP back while inside (main thread), so that a second Ctrl-C
    cannot cut the summary short; they are delivered on leaving."""
    sigs = {signal.SIGINT, signal.SIGTERM, signal.SIGHUP}
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, sigs)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _floats_exact(values: list[float]) -> str:
    """Numbers as shortest round-trip JSON text; non-finite ones as null."""
    return ",".join([repr(v) if math.isfinite(v) else "null" for v in values])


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
                 compression: str = "lz4", overwrite: bool = False,
                 live: LiveSink | None = None,
                 marker_events: Sequence[str] = MARKER_EVENTS,
                 trail_max_points: int | None = TRAIL_MAX_POINTS) -> None:
        """Open `path` for writing (parent folders are created).

        flush_every: steps per chunk (crash safety); trail_every/static_every: steps between
        trail and static scene messages; step_seconds: simulated time per step; overwrite:
        replace an existing file (otherwise RecorderError); live: also send every message
        there; marker_events: event kinds that put a marker on their vessel in the scene;
        trail_max_points: points per vessel in a trail message (None: all, the log then
        grows quadratically with the steps).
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
        flags = os.O_WRONLY | os.O_CREAT | getattr(os, "O_CLOEXEC", 0)
        flags |= os.O_TRUNC if overwrite else os.O_EXCL
        try:
            self._fd = os.open(self.path, flags, 0o644)
        except FileExistsError:
            raise RecorderError(f"{self.path} exists: refusing to overwrite a run log "
                                "(use --overwrite, or another --out/--run)") from None
        except OSError as exc:
            raise RecorderError(f"{self.path}: cannot create: {exc.strerror or exc}") from None
        self._sink = _CommitSink(self._fd)
        self._chunk_size = 64 * 1024 * 1024
        self._writer = Writer(self._sink, chunk_size=self._chunk_size,  # type: ignore[arg-type]
                              compression=comp)
        state = vars(self._writer)
        #: the writer's statistics and chunk builder, for `_add_message`'s direct path (None
        #: with an mcap version laid out otherwise: then Writer.add_message is used)
        self._stats = state.get("_Writer__statistics")
        self._chunk = state.get("_Writer__chunk_builder")
        if not all(hasattr(self._chunk, a) for a in (
                "message_indices", "record_writer", "num_messages", "message_start_time",
                "message_end_time")) or not hasattr(
                    getattr(self._chunk, "record_writer", None), "_buffer") or not all(
                hasattr(self._stats, a) for a in (
                    "message_count", "message_start_time", "message_end_time",
                    "channel_message_counts")) or not all(
                isinstance(state.get(k), list) for k in _SUMMARY_LISTS) or not all(
                isinstance(state.get(k), dict) for k in _SUMMARY_DICTS):
            self._stats = self._chunk = None
        self._live = live
        self.marker_events = tuple(marker_events)
        self.trail_max_points = None if trail_max_points is None else \
            max(2, int(trail_max_points))
        self.event_counts: dict[tuple[str, int | None], int] = {}
        """(kind, vessel) -> events logged."""
        self._non_finite_seen = False
        self._last_step = 0
        self._channels: dict[str, int] = {}
        self._seq = 0
        self._t0_ns = time.time_ns()
        self._scene = SceneBuilder(scenario)
        n = scenario.n_vessels
        self._ids_json = json.dumps(list(range(n)), separators=(",", ":"))
        self._trails: list[list[str]] = [
            [p] if (p := trail_point(float(scenario.start[i, 0]),
                                     float(scenario.start[i, 1]))) else []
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

    def _add_message(self, channel: int, lt: int, payload: bytes) -> None:
        """`Writer.add_message` with its bookkeeping, the record written in one piece.

        The same bytes, statistics and message index entries as the mcap writer's own path
        (checked by tests/test_mcap_recording.py), at a fraction of its cost: it writes each
        field through a struct.pack and a stream write of its own.
        """
        st, cb = self._stats, self._chunk
        if st is None or cb is None:
            self._writer.add_message(channel, log_time=lt, data=payload,
                                     publish_time=time.time_ns(), sequence=self._seq)
            return
        if st.message_count == 0:
            st.message_start_time = lt
        elif lt < st.message_start_time:
            st.message_start_time = lt
        if lt > st.message_end_time:
            st.message_end_time = lt
        st.channel_message_counts[channel] += 1
        st.message_count += 1
        if cb.num_messages == 0:
            cb.message_start_time = lt
        elif lt < cb.message_start_time:
            cb.message_start_time = lt
        if lt > cb.message_end_time:
            cb.message_end_time = lt
        buf = cb.record_writer._buffer
        index = cb.message_indices.get(channel)
        if not index:
            index = cb.message_indices[channel] = _MessageIndex(channel_id=channel, records=[])
        index.records.append((lt, buf.tell()))
        cb.num_messages += 1
        buf.write(_MESSAGE_HEAD.pack(_MESSAGE_OPCODE, 22 + len(payload), channel, self._seq,
                                     lt, time.time_ns()))
        buf.write(payload)
        if buf.tell() > self._chunk_size:
            self._writer.flush()

    def _put(self, topic: str, step: int, payload: bytes) -> None:
        self._seq += 1
        lt = self.log_time(step)
        self._add_message(self._channels[topic], lt, payload)
        if self._live is not None:
            try:
                self._live.log(topic, payload, lt)
            except Exception as exc:  # a live view never stops the recording
                log.warning("live view: %s; no more live messages", exc)
                self._live = None

    def _commit(self) -> None:
        """Close the chunk in progress and put it on disk with a provisional summary.

        The provisional summary is what `Writer.finish` would write now, produced by a copy
        of the writer (chunk, schema, channel, metadata and attachment indexes included),
        so that the file is a complete MCAP file until the next commit replaces its tail.
        """
        with _signals_held():
            self._commit_held()

    def _cache_summary(self) -> None:
        """Serialize the summary records made since the last commit once (_CachedRecord)."""
        if self._chunk is None:  # another mcap layout: its own path
            return
        state = vars(self._writer)
        for key in _SUMMARY_LISTS:
            records = state[key]
            for j in range(len(records) - 1, -1, -1):  # new records are at the end
                if isinstance(records[j], _CachedRecord):
                    break
                records[j] = _CachedRecord(records[j])
        for key in _SUMMARY_DICTS:
            table = state[key]
            for k, rec in table.items():
                if not isinstance(rec, _CachedRecord):
                    table[k] = _CachedRecord(rec)

    def _commit_held(self) -> None:
        self._writer.flush()
        self._cache_summary()
        scratch = _OffsetBuffer(self._sink.tell())
        shadow = copy.copy(self._writer)
        state = vars(shadow)
        if {"_Writer__stream", "_Writer__record_builder", "_Writer__summary_offsets"} <= \
                set(state):
            # finish() only appends summary offsets and writes through the record builder
            # (the chunk in progress is empty after flush): a shallow copy with those
            # three replaced leaves the real writer untouched, at O(1) copying cost
            state["_Writer__stream"] = scratch
            state["_Writer__record_builder"] = type(state["_Writer__record_builder"])()
            state["_Writer__summary_offsets"] = list(state["_Writer__summary_offsets"])
        else:  # another mcap version: copy everything
            shadow = copy.deepcopy(self._writer, {id(self._sink): scratch})
        shadow.finish()
        self._sink.commit(bytes(scratch.data))

    # ------------------------------------------------------------------ lifecycle
    def start(self, vessel_meta: dict[int, dict[str, Any]] | None = None) -> None:
        """Write header, schemas, channels, metadata and attachments; flush them to disk.

        vessel_meta: per vessel id, what is known about it (model id, host, status...).
        """
        try:
            self._start(vessel_meta)
        except BaseException:
            os.close(self._fd)
            self._open = False
            self.path.unlink(missing_ok=True)
            raise

    def _start(self, vessel_meta: dict[int, dict[str, Any]] | None) -> None:
        w = self._writer
        w.start(profile=PROFILE, library=LIBRARY)
        schema_ids = {name: w.register_schema(name, "jsonschema", json.dumps(s).encode())
                      for name, s in SCHEMAS.items()}
        for topic, schema in CHANNELS.items():
            self._channels[topic] = w.register_channel(topic, "json", schema_ids[schema])
            if self._live is not None:
                self._live.add_channel(topic, schema, json.dumps(SCHEMAS[schema]).encode())
        now = time.time_ns()
        sc = self.scenario
        w.add_metadata("asvnav", host_info())
        w.add_metadata("scenario", {
            "name": str(sc.name), "level": str(sc.level), "n_vessels": str(sc.n_vessels),
            "n_cores": str(sc.n_cores), "n_obstacles": str(sc.n_obstacles)})
        w.add_metadata("config", {k: _meta_str(v) for k, v in self.config.items()})
        try:
            scen = json.dumps(sc.to_asvnav_dict(), allow_nan=False).encode()
        except ValueError:
            raise RecorderError("the scenario holds a non-finite number: not logged "
                                "(JSON has no inf or NaN)") from None
        w.add_attachment(now, now, "scenario.json", "application/json", scen)
        w.add_attachment(now, now, "config.json", "application/json",
                         dumps_safe(self.config, indent=1, default=str).encode())
        for vid, meta in sorted((vessel_meta or {}).items()):
            self.set_vessel_meta(vid, meta)
        if vessel_meta:
            w.add_attachment(now, now, "vessels.json", "application/json",
                             dumps_safe({str(k): v for k, v in vessel_meta.items()},
                                        default=str).encode())
        self._put(TOPIC_SCENE_STATIC, 0, self._scene.static_update(self.log_time(0)))
        self._commit()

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
        if np.isfinite(exact).all():
            f3 = ",".join(["%.3f"] * n)
            x, y, th, sp = (f3 % tuple(c) for c in cols)
        else:  # display columns get null; `exact` keeps the bits
            x, y, th, sp = (_fixed3(c) for c in cols)
            if not self._non_finite_seen:
                self._non_finite_seen = True
                bad = np.flatnonzero(~np.isfinite(exact).all(axis=1)).tolist()
                self.event(step, "non_finite", int(bad[0]),
                           f"non-finite state of vessel(s) {bad} (logged as null)")
        msg = ('{"step":%d,"t":%s,"ids":%s,"x":[%s],"y":[%s],"theta":[%s],"speed":[%s],'
               '"active":[%s],"exact":"%s"}' % (
                   step, repr(step * self.step_ns / 1e9), self._ids_json, x, y, th, sp,
                   _bools(active), base64.b64encode(exact.tobytes()).decode("ascii")))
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
                step, ids_json, ",".join([str(int(a)) for a in decisions["action"]]),
                _strs(decisions["source"]), _strs(decisions["model_id"]),
                _floats(decisions["decision_latency_s"]),
                _floats(decisions["round_trip_s"]))).encode())
        self._put(TOPIC_REWARD, step, (
            '{"step":%d,"ids":%s,"reward":[%s],"collision":[%s],"reached":[%s],'
            '"truncated":[%s]}' % (
                step, ids_json, _floats_exact(reward[ids].tolist()),
                _bools(collision[ids]), _bools(reached[ids]), _bools(truncated[ids]))
        ).encode())
        nxt = step + 1
        self._put_state(nxt, states, active)
        xy = states[ids, :2].tolist()
        for i, (x, y) in zip(ids, xy, strict=True):
            p = trail_point(x, y)
            if p:
                self._trails[i].append(p)
        if nxt % self.trail_every == 0:
            self._put(TOPIC_SCENE_TRAILS, nxt,
                      self._scene.trail_update(self.log_time(nxt), self._trails,
                                               self.trail_max_points))
        if nxt % self.static_every == 0:
            self._put(TOPIC_SCENE_STATIC, nxt, self._scene.static_update(self.log_time(nxt)))
        self._last_step = max(self._last_step, nxt)
        self._steps_since_flush += 1
        if self._steps_since_flush >= self.flush_every:
            self._commit()
            self._steps_since_flush = 0
        self.write_cpu_seconds += time.thread_time() - c
        self.write_seconds += time.perf_counter() - t

    def event(self, step: int, type: str, vessel: int | None = None, detail: str = "") -> None:
        """Log an event at `step`, about `vessel` (None: the run).

        type: one of EVENT_TYPES or any other kind matching EVENT_KIND_RE: this is the hook
        for other layers (e.g. a safety layer's "shield_intervention", forwarded by an
        ActionSource's events()). Kinds in `marker_events` also put a marker on their
        vessel in the scene (`/scene/markers`). Events may come from the network, so
        nothing here raises: a bad kind is logged as "invalid_event", a vessel id that is
        not one of the scenario's as None, both with the original in `detail` (escaped),
        which is cut to MAX_DETAIL characters.
        """
        n = self.scenario.n_vessels
        notes = []
        if not isinstance(type, str) or not EVENT_KIND_RE.fullmatch(type):
            notes.append(f"kind {str(type)[:80]!r}")
            type = "invalid_event"
        if vessel is not None:
            if isinstance(vessel, bool) or not isinstance(vessel, int | np.integer) \
                    or not 0 <= int(vessel) < n:
                notes.append(f"vessel {str(vessel)[:40]!r}")
                vessel = None
            else:
                vessel = int(vessel)
        detail = str(detail)
        if notes:
            detail = "invalid " + ", ".join(notes) + (f": {detail}" if detail else "")
        step = int(step)
        t = time.perf_counter()
        detail = str(detail)[:MAX_DETAIL]
        log.info("event step %d %s vessel %s %s", step, type, vessel,
                 printable(detail, MAX_DETAIL))  # one log line, whatever a peer sent
        self._put(TOPIC_EVENT, step, json.dumps({"step": step, "type": type, "vessel": vessel,
                                                 "detail": detail}).encode())
        key = (type, vessel)
        self.event_counts[key] = self.event_counts.get(key, 0) + 1
        if vessel is not None and type in self.marker_events:
            self._put(TOPIC_SCENE_MARKERS, step, self._scene.marker_update(
                self.log_time(step), vessel, type, MARKER_LIFETIME_NS))
        self.write_seconds += time.perf_counter() - t

    def finish(self, record: dict[str, Any], step: int) -> None:
        """Log the episode record (topic, metadata, attachment) and close the file."""
        if not self._open:
            return
        # the last trail message holds every point (one message: the log stays linear)
        self._put(TOPIC_SCENE_TRAILS, step, self._scene.trail_update(self.log_time(step),
                                                                      self._trails))
        payload = dumps_safe(record).encode()
        self._put(TOPIC_EPISODE, step, payload)
        w = self._writer
        w.flush()
        w.add_metadata("episode", {
            "success": str(record.get("success")), "collisions": str(record.get("collisions")),
            "timeouts": str(record.get("timeouts")), "steps": str(step),
            "outcomes": json.dumps([str(v.get("outcome")) for v in record.get("vessels", [])])})
        now = time.time_ns()
        w.add_attachment(now, now, "episode.json", "application/json", payload)
        self._finish_file()

    def _finish_file(self) -> None:
        with _signals_held():
            try:
                self._writer.finish()
                self._sink.commit()
            finally:
                os.close(self._fd)
                self._open = False

    def abandon(self) -> None:
        """Before `start`: close and remove the file (the run never began)."""
        if self._open and self._seq == 0:
            os.close(self._fd)
            self._open = False
            self.path.unlink(missing_ok=True)

    def close(self, reason: str = "interrupted") -> None:
        """End an aborted run (interrupt, signal, error): log an "interrupted" event, then
        write the summary and footer, so the file is complete (without an episode record)."""
        if not self._open:
            return
        try:
            try:
                self.event(self._last_step, "interrupted", None, reason)
                self._put(TOPIC_SCENE_TRAILS, self._last_step, self._scene.trail_update(
                    self.log_time(self._last_step), self._trails, self.trail_max_points))
            finally:
                self._finish_file()
        except OSError as exc:
            log.warning("could not finish %s: %s", self.path, exc)
