"""Reading run logs back: `asvnav replay RUN.mcap [--verify] [--render X] [--summary] [--json]`.

`read_run` reads an MCAP file written by `asvnav.sim_bridge.recorder` sequentially, so that a
file cut short (a killed bridge: no summary section, maybe half a chunk at the end) gives
everything up to its last complete chunk, with `RunLog.truncated` set.

From a log: `episode_from_log` rebuilds the episode record (same shape as an entry of
`asvnav evaluate`'s episodes), `verify` re-simulates the logged scenario with the logged
actions and compares every logged state bit for bit, `summary_text` prints outcome, time,
energy, events and latency statistics, `render_png` / `render_gif` draw it.
"""

from __future__ import annotations

import base64
import contextlib
import io
import json
import logging
import os
import stat
import struct
import sys
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from asvnav.errors import printable
from asvnav.paths import atomic_path
from asvnav.sim.layout import OBS_DIM, action_energy
from asvnav.sim.scenario import Scenario, ScenarioError, scenario_from_dict
from asvnav.sim_bridge import recorder as R

log = logging.getLogger(__name__)

STATE_FIELDS = ("x", "y", "theta", "speed", "vx", "vy")


class RunLogError(ValueError):
    """The file is not a readable asvnav run log."""


@dataclass
class RunLog:
    """What an asvnav MCAP file holds (see `asvnav.sim_bridge.recorder`)."""

    path: Path
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    states: dict[int, dict[str, Any]] = field(default_factory=dict)
    """step -> state message; "exact" decoded to float64 [n, 6]."""
    observations: dict[int, dict[str, Any]] = field(default_factory=dict)
    """step -> observation message; "obs" decoded to float64 [k, 39]."""
    actions: dict[int, dict[str, Any]] = field(default_factory=dict)
    rewards: dict[int, dict[str, Any]] = field(default_factory=dict)
    events: list[dict[str, Any]] = field(default_factory=list)
    episode: dict[str, Any] | None = None
    """The episode record the bridge wrote at the end (None if it never got there)."""
    truncated: bool = False
    """The log ends before the run did: the file ends before its footer (cut), or it ends
    without the episode record and without an "interrupted" event (the writer was killed
    after a chunk: the recorder keeps the file complete up to its last chunk)."""
    interrupted: bool = False
    """The run was stopped (SIGINT/SIGTERM, an error): an "interrupted" event, no episode."""
    error: str | None = None
    """What stopped the reading early, if anything."""
    messages: int = 0
    topics: dict[str, int] = field(default_factory=dict)
    schemas: dict[str, str] = field(default_factory=dict)
    """topic -> schema name."""
    _scenario: Scenario | None = field(default=None, repr=False)
    bad_messages: int = 0
    """Messages skipped because they did not decode or did not fit (counted, not fatal)."""
    bad_examples: list[str] = field(default_factory=list)
    """What was wrong with the first few of them."""
    corrupt_records: int = 0
    """MCAP records skipped because they did not parse (a damaged chunk, a bad CRC)."""
    stopped_early: bool = False
    """Reading stopped before the end of the file: what follows could not be read."""

    def bad(self, what: str) -> None:
        """Count one skipped message, keeping the first few reasons."""
        self.bad_messages += 1
        if len(self.bad_examples) < MAX_EXAMPLES:
            self.bad_examples.append(what[:200])

    @property
    def scenario(self) -> Scenario:
        """The logged scenario (from the scenario.json attachment, floats exact).

        Raises RunLogError if it is missing or not a valid scenario."""
        if self._scenario is None:
            raw = self.attachments.get("scenario.json")
            if raw is None:
                raise RunLogError(f"{self.path}: no scenario.json attachment")
            try:
                self._scenario = scenario_from_dict(json.loads(raw),
                                                    source=f"{self.path}:scenario.json")
            except (ValueError, RecursionError, TypeError, KeyError, AttributeError,
                    IndexError, OverflowError) as exc:
                # ScenarioError is a ValueError; the others are what a hostile file gives
                msg = str(exc) if isinstance(exc, ScenarioError) else \
                    f"{type(exc).__name__}: {str(exc)[:120]}"
                raise RunLogError(f"{self.path}: bad scenario.json attachment: "
                                  f"{msg}") from None
        return self._scenario

    @property
    def config(self) -> dict[str, Any]:
        """The resolved run configuration (config.json attachment; {} if unreadable)."""
        raw = self.attachments.get("config.json")
        try:
            cfg = json.loads(raw) if raw else {}
        except (ValueError, RecursionError):
            return {}
        return cfg if isinstance(cfg, dict) else {}

    def config_number(self, key: str, default: float, lo: float, hi: float) -> float:
        """A number of the config, `default` if missing or outside lo..hi."""
        v = self.config.get(key, default)
        if isinstance(v, bool) or not isinstance(v, int | float) or not lo <= v <= hi:
            return default
        return v

    @property
    def last_step(self) -> int:
        """Highest step with a logged state (0: only the initial state)."""
        return max(self.states) if self.states else -1


MAGIC = b"\x89MCAP0\r\n"
#: Largest record, and largest decompressed chunk, the reader accepts (bytes).
MAX_RECORD = 1 << 30
#: Largest vessel id and step accepted in a message.
MAX_ID = 100_000
MAX_STEP = 10**9
#: Undecodable messages described in `RunLog.bad_examples`.
MAX_EXAMPLES = 5
#: Topics that --verify needs.
VERIFY_TOPICS = (R.TOPIC_STATE, R.TOPIC_ACTION, R.TOPIC_REWARD, R.TOPIC_OBS)


class _Bad(ValueError):
    """One message is not what its topic says (caught per message and counted)."""


def _int(v: Any, what: str, lo: int = 0, hi: int = MAX_STEP) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise _Bad(f"{what} is not an integer in {lo}..{hi}")
    return v


def _ids(msg: dict[str, Any]) -> list[int]:
    ids = msg.get("ids")
    if not isinstance(ids, list) or len(ids) > MAX_ID:
        raise _Bad("ids is not a list")
    out = [_int(i, "an id", 0, MAX_ID) for i in ids]
    if len(set(out)) != len(out):
        raise _Bad("ids repeat")
    return out


def _col(msg: dict[str, Any], key: str, k: int, kinds: tuple[type, ...],
         nullable: bool = False) -> list[Any]:
    col = msg.get(key)
    if not isinstance(col, list) or len(col) != k:
        raise _Bad(f"{key} is not a list of {k}")
    for v in col:
        if v is None and nullable:
            continue
        if not isinstance(v, kinds) or (bool not in kinds and isinstance(v, bool)):
            raise _Bad(f"{key} holds a {type(v).__name__}")
    return col


def _floats_b64(text: Any, shape: tuple[int, int], key: str) -> np.ndarray:
    if not isinstance(text, str) or len(text) > 4 * (shape[0] * shape[1] * 8 + 2) // 3 + 4:
        raise _Bad(f"{key} is not base64 of float64 {list(shape)}")
    try:
        raw = base64.b64decode(text, validate=True)
    except ValueError:
        raise _Bad(f"{key} is not base64") from None
    if len(raw) != shape[0] * shape[1] * 8:
        raise _Bad(f"{key} holds {len(raw)} bytes, not float64 {list(shape)}")
    return np.frombuffer(raw, dtype="<f8").reshape(shape)


def _decode(topic: str, data: bytes, run: RunLog) -> None:
    """Decode and check one message of an asvnav topic into `run`; raises _Bad."""
    if topic not in _TOPICS:
        return
    try:
        msg = json.loads(data)
    except (ValueError, RecursionError) as exc:
        raise _Bad(f"not JSON ({type(exc).__name__})") from None
    if not isinstance(msg, dict):
        raise _Bad("not a JSON object")
    if topic == R.TOPIC_EPISODE:
        run.episode = msg
        return
    step = _int(msg.get("step"), "step")
    if topic == R.TOPIC_EVENT:
        kind = msg.get("type")
        vessel = msg.get("vessel")
        if not isinstance(kind, str) or not R.EVENT_KIND_RE.fullmatch(kind):
            raise _Bad("event type is not an event kind")
        if vessel is not None:
            _int(vessel, "event vessel", 0, MAX_ID)
        if not isinstance(msg.get("detail", ""), str):
            raise _Bad("event detail is not a string")
        run.events.append(msg)
        return
    ids = _ids(msg)
    k = len(ids)
    if topic == R.TOPIC_STATE:
        msg["exact"] = _floats_b64(msg.get("exact"), (k, 6), "exact")
        _col(msg, "active", k, (bool,))
        run.states[step] = msg
    elif topic == R.TOPIC_OBS:
        msg["obs"] = _floats_b64(msg.get("obs"), (k, OBS_DIM), "obs")
        run.observations[step] = msg
    elif topic == R.TOPIC_ACTION:
        for a in _col(msg, "action", k, (int,)):
            _int(a, "an action", 0, 8)
        _col(msg, "source", k, (str,))
        _col(msg, "model_id", k, (str,))
        _col(msg, "decision_latency_s", k, (int, float), nullable=True)
        _col(msg, "round_trip_s", k, (int, float), nullable=True)
        run.actions[step] = msg
    elif topic == R.TOPIC_REWARD:
        _col(msg, "reward", k, (int, float), nullable=True)
        for key in ("collision", "reached", "truncated"):
            _col(msg, key, k, (bool,))
        run.rewards[step] = msg


_TOPICS = frozenset({R.TOPIC_STATE, R.TOPIC_OBS, R.TOPIC_ACTION, R.TOPIC_REWARD,
                     R.TOPIC_EVENT, R.TOPIC_EPISODE})


@dataclass
class _Scan:
    """What `_scan_records` found besides the records themselves."""

    footer: bool = False
    cut: bool = False
    """The file ends inside a record (a killed writer, a cut copy)."""
    stopped: str | None = None
    """Why reading stopped before the end of the file (unreadable bytes after it)."""
    corrupt: int = 0
    """Records skipped because their content did not parse (bad chunk, bad CRC...)."""
    first_corrupt: str | None = None


def _decompress(chunk: Any) -> bytes:
    size = int(chunk.uncompressed_size)
    if size > MAX_RECORD:
        raise ValueError(f"chunk claims {size} bytes uncompressed")
    if chunk.compression == "lz4":
        import lz4.frame

        d = lz4.frame.LZ4FrameDecompressor()
        try:
            data = d.decompress(chunk.data, max_length=size + 1)
        except RuntimeError as exc:  # what lz4 raises for a damaged frame
            raise ValueError(f"lz4: {exc}") from None
        if not d.eof:
            raise ValueError("lz4 frame incomplete or larger than announced")
    elif chunk.compression == "zstd":
        import zstandard

        try:
            data = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=size)
        except zstandard.ZstdError as exc:
            raise ValueError(f"zstd: {exc}") from None
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise ValueError(f"unknown compression {str(chunk.compression)[:20]!r}")
    if len(data) != size:
        raise ValueError(f"chunk holds {len(data)} bytes, announced {size}")
    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        raise ValueError("chunk CRC mismatch")
    return bytes(data)


def _records_in(data: bytes, outer: bool) -> Iterator[Any]:
    """Parse MCAP records from `data` (a chunk's content when not outer)."""
    from mcap.data_stream import ReadDataStream
    from mcap.records import (
        Attachment,
        Channel,
        Chunk,
        DataEnd,
        Footer,
        Message,
        Metadata,
        Schema,
    )

    pos = 0
    end = len(data)
    while pos < end:
        if end - pos < 9:
            raise ValueError("record header cut")
        opcode, length = struct.unpack_from("<BQ", data, pos)
        pos += 9
        if length > end - pos:
            raise ValueError("record longer than its container")
        body = data[pos:pos + length]
        pos += length
        stream = ReadDataStream(io.BytesIO(body))
        if opcode == 0x03:
            yield Schema.read(stream)
        elif opcode == 0x04:
            yield Channel.read(stream)
        elif opcode == 0x05:
            yield Message.read(stream, length)
        elif outer and opcode == 0x06:
            yield Chunk.read(stream)
        elif outer and opcode == 0x0C:
            yield Metadata.read(stream)
        elif outer and opcode == 0x09:
            yield Attachment.read(stream)
        elif outer and opcode == 0x0F:
            yield DataEnd.read(stream)
        elif outer and opcode == 0x02:
            yield Footer.read(stream)


_PARSE_ERRORS = (ValueError, struct.error, EOFError, OverflowError, MemoryError, IndexError,
                 KeyError, TypeError)


def _scan_records(fh: Any, size: int, scan: _Scan) -> Iterator[Any]:
    """Every readable record of an MCAP file, chunks opened: Schema, Channel, Message,
    Metadata, Attachment (others skipped). Never raises on bad content: a record that does
    not parse is skipped and counted (its length is known); a length past the end of the
    file is a cut; a length beyond MAX_RECORD stops the reading (scan.stopped)."""
    from mcap.exceptions import McapError
    from mcap.records import Chunk, DataEnd, Footer

    pos = len(MAGIC)
    in_summary = False
    while True:
        head = fh.read(9)
        if not head:
            return
        if len(head) < 9:
            scan.cut = True
            return
        opcode, length = struct.unpack("<BQ", head)
        pos += 9
        if length > size - pos or opcode not in _OPCODES:
            # a cut file, or a damaged record header: look for the next sound chunk
            at = pos - 9
            nxt = _resync(fh, at + 1, size, scan)
            if nxt is None:
                if opcode in _OPCODES and not in_summary:
                    scan.cut = True
                elif scan.stopped is None and not in_summary:
                    scan.stopped = f"an unreadable record header at offset {at}"
                return
            scan.corrupt += 1
            if scan.first_corrupt is None:
                scan.first_corrupt = f"a damaged record header at offset {at}"
            fh.seek(nxt)
            pos = nxt
            continue
        if length > MAX_RECORD:
            scan.stopped = f"a record of {length} bytes at offset {pos - 9}"
            return
        if opcode == 0x02 and length == 20 and pos + length == size - len(MAGIC):
            scan.footer = True  # the footer, followed by the closing magic
            return
        if in_summary:  # summary section: everything it holds is in the data section
            fh.seek(length, os.SEEK_CUR)
            pos += length
            continue
        body = fh.read(length)
        pos += length
        try:
            recs = list(_records_in(head + body, outer=True))
            for rec in recs:
                if isinstance(rec, Chunk):
                    inner = list(_records_in(_decompress(rec), outer=False))
                    yield from inner
                elif isinstance(rec, DataEnd):
                    in_summary = True
                elif not isinstance(rec, Footer):
                    yield rec
        except (McapError, *_PARSE_ERRORS) as exc:
            scan.corrupt += 1
            if scan.first_corrupt is None:
                scan.first_corrupt = (f"record at offset {pos - length - 9}: "
                                      f"{type(exc).__name__}: {str(exc)[:120]}")


_OPCODES = frozenset(range(0x01, 0x10))
#: Candidate positions `_resync` tries before it gives up.
RESYNC_CANDIDATES = 2000


def _resync(fh: Any, start: int, size: int, scan: _Scan) -> int | None:
    """Offset of the next chunk record after `start` whose content checks out (CRC or
    decompression), or None. Bounded: at most RESYNC_CANDIDATES tries, MAX_RECORD bytes."""
    from mcap.data_stream import ReadDataStream
    from mcap.records import Chunk

    fh.seek(start)
    rest = fh.read(min(size - start, MAX_RECORD))
    i = -1
    tries = 0
    while tries < RESYNC_CANDIDATES:
        i = rest.find(b"\x06", i + 1)
        if i < 0 or len(rest) - i < 9:
            return None
        (length,) = struct.unpack_from("<Q", rest, i + 1)
        if length > len(rest) - i - 9 or length < 40:
            continue  # the cheap test: a length that fits (random bytes rarely do)
        tries += 1
        try:
            chunk = Chunk.read(ReadDataStream(io.BytesIO(rest[i + 9:i + 9 + length])))
            if not chunk.uncompressed_crc:
                continue
            _decompress(chunk)
        except Exception:  # noqa: BLE001 - a candidate that does not parse is not one
            continue
        return start + i
    if scan.stopped is None:
        scan.stopped = f"no readable record found after offset {start - 1}"
    return None


def _iter_log(path: Path, scan: _Scan) -> Iterator[Any]:
    """Open `path` (a regular file only: no FIFO, no device) and scan its records."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    except OSError as exc:
        raise RunLogError(f"{path}: cannot open: {exc.strerror or exc}") from None
    with os.fdopen(fd, "rb") as fh:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise RunLogError(f"{path}: not a regular file")
        if fh.read(len(MAGIC)) != MAGIC:
            raise RunLogError(f"{path}: not an MCAP file (bad magic)")
        yield from _scan_records(fh, st.st_size, scan)


def read_run(path: str | os.PathLike[str]) -> RunLog:
    """Read an asvnav run log; tolerate a damaged file (read what is there, flag it).

    Undecodable messages are skipped and counted (`bad_messages`), unreadable records too
    (`corrupt_records`); a file cut short is `truncated`; bytes that cannot be read past
    some point make `stopped_early`. Raises RunLogError if the file is missing, not an
    MCAP file, or has no (valid) scenario.
    """
    from mcap.records import Attachment, Channel, Message, Metadata, Schema

    p = Path(path)
    run = RunLog(path=p)
    scan = _Scan()
    schemas: dict[int, str] = {}
    channels: dict[int, str] = {}
    for rec in _iter_log(p, scan):
        if isinstance(rec, Schema):
            schemas[rec.id] = rec.name
        elif isinstance(rec, Channel):
            channels[rec.id] = rec.topic
            run.schemas[rec.topic] = schemas.get(rec.schema_id, "")
        elif isinstance(rec, Message):
            topic = channels.get(rec.channel_id)
            if topic is None:
                run.bad(f"message on unknown channel {rec.channel_id}")
                continue
            run.messages += 1
            run.topics[topic] = run.topics.get(topic, 0) + 1
            try:
                _decode(topic, rec.data, run)
            except _Bad as exc:
                run.bad(f"{topic}: {exc}")
        elif isinstance(rec, Metadata):
            run.metadata[str(rec.name)] = {str(k): str(v) for k, v in rec.metadata.items()}
        elif isinstance(rec, Attachment):
            run.attachments[str(rec.name)] = bytes(rec.data)
    run.corrupt_records = scan.corrupt
    run.stopped_early = scan.stopped is not None
    if not scan.footer:
        run.truncated = True
    reasons = [r for r in (scan.stopped and f"reading stopped at {scan.stopped}",
                           scan.first_corrupt and f"{scan.corrupt} unreadable record(s), "
                           f"first {scan.first_corrupt}",
                           scan.cut and "the file ends inside a record",
                           not scan.footer and not scan.cut and not scan.stopped
                           and "the file ends before its footer") if r]
    run.interrupted = any(ev["type"] == "interrupted" for ev in run.events)
    if run.episode is None and not run.interrupted and not run.truncated:
        # a complete file (the writer's provisional summary) of a run that never ended
        run.truncated = True
        reasons.append("the log ends before the run did (no episode record, no "
                       "interrupted event: the writer was killed)")
    run.error = "; ".join(reasons) or None
    if "scenario.json" not in run.attachments:
        raise RunLogError(f"{p}: not an asvnav run log (no scenario.json attachment)"
                          + (f"; {run.error}" if run.error else ""))
    _check_against_scenario(run)
    return run


def _check_against_scenario(run: RunLog) -> None:
    """Drop (and count) messages whose vessel ids are not the scenario's."""
    n = run.scenario.n_vessels
    for name, table in (("state", run.states), ("observation", run.observations),
                        ("action", run.actions), ("reward", run.rewards)):
        for step in list(table):
            ids = table[step]["ids"]
            if (name == "state" and len(ids) != n) or any(i >= n for i in ids):
                del table[step]
                run.bad(f"{name} of step {step}: ids {ids[:8]} do not fit the scenario's "
                        f"{n} vessels")
    keep = []
    for ev in run.events:
        if ev.get("vessel") is not None and ev["vessel"] >= n:
            run.bad(f"event {ev['type']}: vessel {ev['vessel']} is not one of 0..{n - 1}")
        else:
            keep.append(ev)
    run.events = keep


@dataclass
class RepairReport:
    """What `repair` recovered."""

    messages: int
    channels: int
    metadata: int
    attachments: int
    dropped: int
    """Messages left out (their channel was never declared)."""
    damage: str | None
    """What was wrong with the source (None: it was intact)."""


def repair(src: str | os.PathLike[str], dst: str | os.PathLike[str],
           overwrite: bool = False) -> RepairReport:
    """Write everything recoverable of MCAP file `src` to `dst` as a complete, indexed MCAP
    file (chunks, message indexes, summary, footer) that any MCAP reader opens.

    Reads like `read_run` (a cut tail and unreadable records are skipped) but keeps every
    record as it is: schemas, channels, messages (in file order), metadata, attachments.
    Raises RunLogError if `src` is not an MCAP file or `dst` exists (unless overwrite).
    """
    from mcap.records import Attachment, Channel, Message, Metadata, Schema
    from mcap.writer import CompressionType, Writer

    src_p, dst_p = Path(src), Path(dst)
    try:
        if dst_p.exists() and src_p.exists() and os.path.samefile(src_p, dst_p):
            raise RunLogError(f"{dst_p}: the repaired file must not replace its source")
    except OSError as exc:
        raise RunLogError(f"{dst_p}: {exc.strerror or exc}") from None
    scan = _Scan()
    records = _iter_log(src_p, scan)
    first = next(records, None)  # opens and checks src before dst is created
    # the name is claimed first (O_EXCL: an existing file is never replaced without
    # overwrite), the records go to a temporary file next to it, and that file is renamed
    # over the claim at the end: a failure or Ctrl-C leaves neither half a file nor the claim
    if not overwrite:
        try:
            os.close(os.open(dst_p, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644))
        except FileExistsError:
            raise RunLogError(f"{dst_p} exists: refusing to overwrite it") from None
        except OSError as exc:
            raise RunLogError(f"{dst_p}: cannot create: {exc.strerror or exc}") from None
    counts = {"messages": 0, "channels": 0, "metadata": 0, "attachments": 0, "dropped": 0}
    try:
        with atomic_path(dst_p) as tmp:
            with open(tmp, "wb") as fh:
                w = Writer(fh, compression=CompressionType.LZ4)
                w.start(profile=R.PROFILE, library=f"{R.LIBRARY} (repaired)")
                schema_ids: dict[int, int] = {}
                chan_ids: dict[int, int] = {}
                for rec in _chain_first(first, records):
                    if isinstance(rec, Schema):
                        schema_ids[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
                    elif isinstance(rec, Channel):
                        if rec.id in chan_ids:
                            continue
                        chan_ids[rec.id] = w.register_channel(
                            rec.topic, rec.message_encoding, schema_ids.get(rec.schema_id, 0),
                            dict(rec.metadata))
                        counts["channels"] += 1
                    elif isinstance(rec, Message):
                        cid = chan_ids.get(rec.channel_id)
                        if cid is None:
                            counts["dropped"] += 1
                            continue
                        w.add_message(cid, log_time=rec.log_time, data=rec.data,
                                      publish_time=rec.publish_time, sequence=rec.sequence)
                        counts["messages"] += 1
                    elif isinstance(rec, Metadata):
                        w.add_metadata(rec.name, dict(rec.metadata))
                        counts["metadata"] += 1
                    elif isinstance(rec, Attachment):
                        w.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type,
                                         rec.data)
                        counts["attachments"] += 1
                w.finish()
    except BaseException:
        if not overwrite:
            with contextlib.suppress(OSError):
                dst_p.unlink()
        raise
    damage = [r for r in (scan.stopped and f"reading stopped at {scan.stopped}",
                          scan.corrupt and f"{scan.corrupt} unreadable record(s) skipped",
                          scan.cut and "the file ended inside a record",
                          not scan.footer and not scan.cut and "no footer") if r]
    return RepairReport(damage="; ".join(damage) or None, **counts)


def serve_log(path: str | os.PathLike[str], start_server: Any, speed: float = 1.0,
              progress: bool | None = None) -> int:
    """Serve the messages of a log live: the same channels and schemas as the file (the
    live view's layout), played once in log-time order at `speed` times real time,
    starting when the first client subscribes. start_server(channels) gives the server (a
    foxglove.LiveServer, closed here). Returns the messages sent."""

    from mcap.records import Channel, Message, Schema

    scan = _Scan()
    schemas: dict[int, tuple[str, str, bytes]] = {}
    topics: dict[int, str] = {}
    declared: dict[str, tuple[str, bytes]] = {}
    msgs: list[tuple[int, str, bytes]] = []
    for rec in _iter_log(Path(path), scan):
        if isinstance(rec, Schema):
            schemas[rec.id] = (rec.name, rec.encoding, bytes(rec.data))
        elif isinstance(rec, Channel):
            name, enc, data = schemas.get(rec.schema_id, ("", "", b""))
            if rec.message_encoding == "json" and enc == "jsonschema":
                declared.setdefault(rec.topic, (name, data))
                topics[rec.id] = rec.topic
        elif isinstance(rec, Message) and rec.channel_id in topics:
            msgs.append((int(rec.log_time), topics[rec.channel_id], bytes(rec.data)))
    if not msgs:
        raise RunLogError(f"{path}: no JSON messages to serve")
    msgs.sort(key=lambda m: m[0])
    server = start_server(declared)
    try:
        return _play(server, msgs, len(declared), speed, progress)
    finally:
        server.close()


def _play(server: Any, msgs: list[tuple[int, str, bytes]], n_channels: int, speed: float,
          progress: bool | None) -> int:
    import time

    from tqdm import tqdm

    print(f"foxglove: {len(msgs)} messages on {n_channels} channels; "
          "waiting for a client to subscribe (Ctrl-C to stop)", file=sys.stderr, flush=True)
    while not server.subscribed.wait(0.2):
        pass
    t0 = time.monotonic()
    lt0 = msgs[0][0]
    for lt, topic, data in tqdm(msgs, desc="foxglove", unit="msg", disable=progress is False
                                or (progress is None and not sys.stderr.isatty())):
        delay = t0 + (lt - lt0) / 1e9 / speed - time.monotonic()
        if delay > 0:
            time.sleep(delay)  # pacing the playback, not synchronisation
        server.log(topic, data, lt)
    return len(msgs)


def _chain_first(first: Any, rest: Iterator[Any]) -> Iterator[Any]:
    if first is not None:
        yield first
    yield from rest


def episode_from_log(run: RunLog, decimals: int = 3) -> dict[str, Any]:
    """The episode record (shape of `asvnav evaluate`'s episodes entries) from the steps.

    Built from the logged states, actions and reward flags alone, so it works on a truncated
    log too: if the log ends before the episode, vessels still under way are "unfinished"
    and the record says "truncated": true.
    """
    from asvnav.policies.evaluate import collision_kind
    from asvnav.sim_bridge.engine import episode_record

    sc = run.scenario
    n = sc.n_vessels
    steps = np.zeros(n, dtype=np.int64)
    energy = np.zeros(n)
    outcome = ["" for _ in range(n)]
    collision_with = ["" for _ in range(n)]
    radius = np.array([sc.vessel_params(i).r for i in range(n)])
    s0 = run.states.get(0)
    if s0 is None:
        start = sc.start
    else:
        start = s0["exact"][:, :2]
    traj: list[list[list[float]]] = [[start[i].tolist()] for i in range(n)]
    no_reward: set[int] = set()
    for step in sorted(run.actions):
        act = run.actions[step]
        nxt = run.states.get(step + 1)
        if nxt is None:
            break
        ids = act["ids"]
        acts = np.asarray(act["action"], dtype=np.int64)
        energy[ids] += action_energy(acts)
        steps[ids] += 1
        rw = run.rewards.get(step)
        flags = {} if rw is None else {
            i: (rw["collision"][k], rw["reached"][k], rw["truncated"][k])
            for k, i in enumerate(rw["ids"])}
        for i in ids:
            traj[i].append(nxt["exact"][i, :2].tolist())
            if i not in flags:
                no_reward.add(i)
                continue
            collided, reached, truncated = flags[i]
            if collided:
                outcome[i] = "collision"
                # what it hit, from the logged state after the step (as the bridge and the
                # evaluation harness tell it), among the vessels under way before the step
                others = [j for j in ids if j != i]
                where = nxt["exact"][:, :2]
                collision_with[i] = collision_kind(
                    where[i], radius[i], sc.obstacle_pos, sc.obstacle_r, where[others],
                    radius[others])
            elif reached:
                outcome[i] = "goal"
            elif truncated:
                outcome[i] = "timeout"
    index = int(run.config_number("index", 0, 0, 2**31))
    shielded = np.zeros(n, dtype=np.int64)  # a safety layer's interventions, from the events
    for ev in run.events:
        if ev["type"] == "shield_intervention" and ev.get("vessel") is not None:
            shielded[ev["vessel"]] += 1
    record = episode_record(sc, index, outcome, steps, energy, traj, decimals,
                            collision_with=collision_with, interventions=shielded)
    unknown = [i for i in sorted(no_reward) if not outcome[i]]
    if unknown:
        # no reward flags logged for them: their outcome is not known (not a timeout)
        for i in unknown:
            record["vessels"][i]["outcome"] = "unknown"
        record["success"] = False
        record["timeouts"] = sum(v["outcome"] == "timeout" for v in record["vessels"])
        record["unknown"] = len(unknown)
    if run.episode is None and (run.truncated or run.interrupted):
        # the log ends before the episode did: vessels still under way did not time out
        for i, vessel in enumerate(record["vessels"]):
            if not outcome[i]:
                vessel["outcome"] = "unfinished"
        record["timeouts"] = sum(v["outcome"] == "timeout" for v in record["vessels"])
        record["unfinished"] = sum(v["outcome"] == "unfinished" for v in record["vessels"])
        record["truncated"] = True
    return record


def event_counts(run: RunLog) -> dict[str, dict[str, int]]:
    """Events per kind and vessel: {kind: {"run" or vessel id as text: count}}.

    Every kind is counted, the bridge's own and any other (e.g. "shield_intervention"
    from a safety layer), so a per-vessel tally of interventions comes out of any log."""
    out: dict[str, dict[str, int]] = {}
    for ev in run.events:
        who = "run" if ev.get("vessel") is None else str(ev["vessel"])
        per = out.setdefault(str(ev["type"]), {})
        per[who] = per.get(who, 0) + 1
    return {k: dict(sorted(v.items(), key=lambda kv: (kv[0] != "run", len(kv[0]), kv[0])))
            for k, v in sorted(out.items())}


@dataclass
class VerifyReport:
    """Result of `verify`: ok, steps checked, and the first difference."""

    ok: bool
    steps_checked: int
    message: str
    step: int | None = None
    vessel: int | None = None


def verify(run: RunLog) -> VerifyReport:
    """Re-simulate the logged scenario with the logged actions; compare states bit for bit.

    Every logged state (x, y, theta, speed, vx, vy, and the active flag) of every vessel at
    every step is compared with the re-simulation's. Stops at the first difference, naming
    the step and the vessel. Observations, where logged, are compared bit for bit too.
    """
    from asvnav.sim.batch import BatchSim

    refused = _unverifiable(run)
    if refused is not None:
        return VerifyReport(False, 0, refused)
    sc = run.scenario
    n = sc.n_vessels
    time_limit = int(run.config_number("time_limit", 360, 1, 10**7))
    sim = BatchSim(1, max_vessels=n, max_cores=max(1, sc.n_cores),
                   max_obstacles=max(1, sc.n_obstacles), time_limit=time_limit)
    sim.reset_at(0, sc)

    def compare(step: int) -> VerifyReport | None:
        logged = run.states.get(step)
        if logged is None:
            return None
        mine = sim.states(0)
        theirs = logged["exact"]
        if theirs.shape != mine.shape:
            return VerifyReport(False, step, f"step {step}: logged {theirs.shape[0]} vessels, "
                                f"the scenario has {mine.shape[0]}", step, None)
        diff = mine.view(np.int64) != np.ascontiguousarray(theirs).view(np.int64)
        if diff.any():
            i, f = map(int, np.argwhere(diff)[0])
            return VerifyReport(
                False, step, f"step {step}, vessel {i}: {STATE_FIELDS[f]} logged "
                f"{theirs[i, f]!r}, re-simulated {mine[i, f]!r}", step, i)
        act = np.asarray(logged["active"], dtype=bool)
        bad = np.flatnonzero(act != sim.active[0, :n])
        if bad.size:
            i = int(bad[0])
            return VerifyReport(False, step, f"step {step}, vessel {i}: logged active="
                                f"{bool(act[i])}, re-simulated {bool(sim.active[0, i])}",
                                step, i)
        return None

    bad = compare(0)
    if bad:
        return bad
    checked = 0
    actions = np.zeros((1, sim.R), dtype=np.int64)
    step = 0
    while step in run.actions:
        if not sim.running[0]:
            return VerifyReport(False, checked, f"step {step}: actions logged after the "
                                "episode ended in the re-simulation", step, None)
        rec = run.actions[step]
        ids = [int(i) for i in rec["ids"]]
        live = np.flatnonzero(sim.active[0, :n]).tolist()
        if ids != live:
            extra = sorted(set(ids) ^ set(live))
            return VerifyReport(False, checked, f"step {step}, vessel {extra[0]}: logged "
                                f"deciding vessels {ids}, re-simulation has active {live}",
                                step, extra[0])
        obs = run.observations.get(step)
        if obs is not None and obs["ids"] != ids:
            return VerifyReport(False, checked, f"step {step}: observations logged for "
                                f"{obs['ids'][:8]}, actions for {ids[:8]}", step, None)
        if obs is not None:
            mine = sim.obs[0, ids]
            d = mine.view(np.int64) != np.ascontiguousarray(obs["obs"]).view(np.int64)
            if d.any():
                k, j = map(int, np.argwhere(d)[0])
                return VerifyReport(False, checked, f"step {step}, vessel {ids[k]}: observation "
                                    f"slot {j} logged {obs['obs'][k, j]!r}, re-simulated "
                                    f"{mine[k, j]!r}", step, ids[k])
        actions[:] = 0
        actions[0, ids] = rec["action"]
        sim.step(actions)
        if step + 1 not in run.states:
            break
        bad = compare(step + 1)
        if bad:
            return bad
        checked += 1
        step += 1
    if checked == 0:
        return VerifyReport(False, 0, "nothing checked: no step has both its actions and "
                            "the state after it" + (f" (actions logged from step "
                                                    f"{min(run.actions)})" if run.actions
                                                   else ""))
    missing = sorted(set(range(min(run.actions), max(run.actions) + 1)) - set(run.actions))
    if missing or step <= max(run.actions):
        gap = missing[0] if missing else step
        return VerifyReport(False, checked, f"step {gap}: the log has a gap (actions or "
                            f"state missing); {checked} steps checked before it", gap, None)
    note = f" (log truncated: {run.error})" if run.truncated else ""
    return VerifyReport(True, checked, f"all {checked} logged steps match the re-simulation "
                        f"bit for bit{note}")


def _unverifiable(run: RunLog) -> str | None:
    """Why `verify` cannot vouch for `run` before comparing anything (None: it can)."""
    if run.stopped_early:
        return f"reading stopped early: {run.error}"
    if run.corrupt_records:
        return f"{run.corrupt_records} unreadable record(s) in the log ({run.error})"
    if run.bad_messages:
        return (f"{run.bad_messages} undecodable message(s) in the log, first: "
                f"{run.bad_examples[0] if run.bad_examples else '?'}")
    absent = [t for t in VERIFY_TOPICS if t not in run.schemas]
    if absent:
        return f"the log has no {', '.join(absent)} channel (needed to verify)"
    if 0 not in run.states:
        return "the initial state (step 0) is not in the log"
    return None


def _pct(values: list[float]) -> str:
    if not values:
        return "-"
    a = np.asarray(values) * 1e3
    p50, p90, p99 = np.percentile(a, [50, 90, 99])
    return f"p50 {p50:.2f}  p90 {p90:.2f}  p99 {p99:.2f}  max {a.max():.2f} ms (n={a.size})"


def latency_stats(run: RunLog) -> dict[str, Any]:
    """Per vessel and overall: decision and round-trip latencies (s) and fallback counts."""
    out: dict[str, Any] = {"decision": {}, "round_trip": {}, "fallbacks": {}}
    dec_all: list[float] = []
    rt_all: list[float] = []
    for msg in run.actions.values():
        for k, i in enumerate(msg["ids"]):
            d = msg["decision_latency_s"][k]
            r = msg["round_trip_s"][k]
            if msg["source"][k] == "fallback":
                out["fallbacks"][i] = out["fallbacks"].get(i, 0) + 1
            if d is not None:
                out["decision"].setdefault(i, []).append(d)
                dec_all.append(d)
            if r is not None:
                out["round_trip"].setdefault(i, []).append(r)
                rt_all.append(r)
    out["decision_all"] = dec_all
    out["round_trip_all"] = rt_all
    return out


def model_timeline(run: RunLog) -> dict[int, list[dict[str, Any]]]:
    """Per vessel, which model decided from which step: {vessel: [{"from_step", "model_id"}]}.

    Built from the logged actions' model ids (fallback actions carry the last model seen and
    do not start a new entry); a hot swap shows as a second entry.
    """
    out: dict[int, list[dict[str, Any]]] = {}
    for step in sorted(run.actions):
        msg = run.actions[step]
        for k, i in enumerate(msg["ids"]):
            model = msg["model_id"][k]
            if not model or msg["source"][k] == "fallback":
                continue
            entries = out.setdefault(int(i), [])
            if not entries or entries[-1]["model_id"] != model:
                entries.append({"from_step": int(step), "model_id": model})
    return out


def _timeline_text(entries: list[dict[str, Any]]) -> str:
    if not entries:
        return "-"
    first, *rest = entries
    return ", ".join([printable(first["model_id"])]
                     + [f"{printable(e['model_id'])} from step {e['from_step']}" for e in rest])


def summary_text(run: RunLog, record: dict[str, Any] | None = None) -> str:
    """Human-readable summary: outcome, per-vessel time/energy, events, latency statistics."""
    rec = record or episode_from_log(run)
    cfg = run.config
    lines = [f"{run.path}: run {cfg.get('run', '?')}, scenario {rec['scenario']} "
             f"(level {rec['level']}), {rec['n_vessels']} vessels, mode {cfg.get('mode', '?')}, "
             f"{cfg.get('vessels', '?')} vessels"]
    if run.truncated:
        lines.append(f"TRUNCATED: the file was cut short ({run.error}); read up to step "
                     f"{run.last_step}")
    lines.extend(damage_lines(run))
    lat = latency_stats(run)
    n_events: dict[str, int] = {}
    for ev in run.events:
        n_events[ev["type"]] = n_events.get(ev["type"], 0) + 1
    status = "succeeded" if rec["success"] else "failed"
    if run.truncated and run.episode is None:
        status = "unfinished (log truncated)"
    elif run.interrupted and run.episode is None:
        status = "unfinished (run interrupted)"
    unfinished = f", {rec['unfinished']} unfinished" if rec.get("unfinished") else ""
    lines.append(f"outcome: episode {status}; {rec['collisions']} collision(s), "
                 f"{rec['timeouts']} timeout(s){unfinished}, {run.last_step} steps")
    models = model_timeline(run)
    for i, v in enumerate(rec["vessels"]):
        lines.append(f"  vessel {i}: {v['outcome']:<9} time {v['time']:6.1f} s  energy "
                     f"{v['energy']:7.1f}  fallbacks {lat['fallbacks'].get(i, 0):3d}  "
                     f"model {_timeline_text(models.get(i, []))}")
    lines.append("events: " + (", ".join(f"{k} x{v}" for k, v in sorted(n_events.items()))
                               or "none"))
    lines.extend(event_count_lines(event_counts(run)))
    for ev in run.events:
        if ev["type"] in ("run_started", "goal"):
            continue
        who = "" if ev.get("vessel") is None else f" vessel {ev['vessel']}"
        lines.append(f"  step {ev['step']:4d} {ev['type']}{who}: "
                     f"{printable(ev.get('detail', ''))}")
    lines.append(f"decision latency: {_pct(lat['decision_all'])}")
    lines.append(f"round trip:       {_pct(lat['round_trip_all'])}")
    # every text of the log (its config, events, errors) printed escaped, line by line
    return "\n".join(printable(line, 100_000) for line in lines)  # each field is cut


def damage_lines(run: RunLog) -> list[str]:
    """What was skipped while reading (empty for an intact log)."""
    out = []
    if run.stopped_early:
        out.append(f"STOPPED EARLY: {run.error}")
    if run.corrupt_records:
        out.append(f"DAMAGED: {run.corrupt_records} unreadable record(s) skipped")
    if run.bad_messages:
        out.append(f"DAMAGED: {run.bad_messages} undecodable message(s) skipped, first: "
                   + "; ".join(printable(e) for e in run.bad_examples[:3]))
    absent = [t for t in (R.TOPIC_STATE, R.TOPIC_ACTION, R.TOPIC_REWARD) if t not in run.schemas]
    if absent:
        out.append(f"INCOMPLETE: no {', '.join(absent)} channel in the log")
    return out


def event_count_lines(counts: dict[str, dict[str, int]]) -> list[str]:
    """Per-vessel counts of every event kind that concerns vessels."""
    out = []
    for kind, per in counts.items():
        vessels = {k: v for k, v in per.items() if k != "run"}
        if vessels:
            out.append(f"  {kind} per vessel: " + ", ".join(f"{k}: {v}"
                                                            for k, v in vessels.items()))
    return out


def _trajectories(rec: dict[str, Any]) -> list[np.ndarray]:
    return [np.asarray(v["trajectory"]) for v in rec["vessels"]]


def render_png(run: RunLog, out: str | os.PathLike[str]) -> Path:
    """Trajectories over the current field, as a PNG."""
    from asvnav.plotting import render_scenario_png

    rec = episode_from_log(run)
    sc = run.scenario
    reached = sum(v["outcome"] == "goal" for v in rec["vessels"])
    title = f"{sc.name}: {reached}/{sc.n_vessels} reached the goal" + (
        " (truncated log)" if run.truncated else "")
    return render_scenario_png(sc, out, _trajectories(rec),
                               [v["outcome"] for v in rec["vessels"]], title=title)


def render_gif(run: RunLog, out: str | os.PathLike[str], fps: int = 10,
               max_frames: int = 90) -> Path:
    """The episode animated (matplotlib animation, PillowWriter): vessels and trails over
    the current field. At most `max_frames` frames (steps are strided to fit).

    The field is drawn once and reused as a background image: redrawing streamlines per
    frame would take minutes.
    """
    from matplotlib.animation import FuncAnimation, PillowWriter

    from asvnav.plotting import VESSEL_COLORS, draw_scenario, pyplot

    plt = pyplot()
    sc = run.scenario
    steps = sorted(run.states)
    if not steps:
        raise RunLogError(f"{run.path}: no states logged, nothing to animate")
    stride = max(1, -(-len(steps) // max_frames))
    frames = steps[::stride]
    if frames[-1] != steps[-1]:
        frames.append(steps[-1])
    fig, ax = plt.subplots(figsize=(6.0, 5.4), dpi=72)
    draw_scenario(ax, sc, grid=80, colorbar=False)
    ax.set_title(sc.name or "scenario")
    fig.tight_layout()
    fig.canvas.draw()
    background = np.asarray(fig.canvas.buffer_rgba()).copy()
    box = ax.get_position()
    fig.clear()
    bg_ax = fig.add_axes((0.0, 0.0, 1.0, 1.0))
    bg_ax.imshow(background, interpolation="nearest")
    bg_ax.set_axis_off()
    ax = fig.add_axes((box.x0, box.y0, box.width, box.height))
    ax.set_xlim(0, sc.world.width)
    ax.set_ylim(0, sc.world.height)
    ax.set_axis_off()
    ax.patch.set_alpha(0.0)
    n = sc.n_vessels
    colors = [VESSEL_COLORS[i % len(VESSEL_COLORS)] for i in range(n)]
    trails = [ax.plot([], [], "-", color=colors[i], lw=1.5)[0] for i in range(n)]
    heads = [ax.plot([], [], ls="none", marker=(3, 0, 0), ms=10, color=colors[i],
                     mec="k")[0] for i in range(n)]
    clock = ax.text(0.02, 0.97, "", transform=ax.transAxes, va="top", fontsize=10,
                    bbox={"facecolor": "white", "alpha": 0.7, "lw": 0})
    ex = np.stack([run.states[s]["exact"] for s in steps])  # [T, n, 6]
    act = np.stack([np.asarray(run.states[s]["active"], bool) for s in steps])  # [T, n]
    pos_of = {s: k for k, s in enumerate(steps)}
    step_s = float(run.config_number("period", 0.5, 1e-6, 1e6)) \
        if run.config.get("mode") == "realtime" else 0.5

    def draw(step: int) -> list[Any]:
        k = pos_of[step]
        for i in range(n):
            moving = np.flatnonzero(act[: k + 1, i])
            upto = min(k + 1, (int(moving[-1]) + 2) if moving.size else 1)
            trails[i].set_data(ex[:upto, i, 0], ex[:upto, i, 1])
            j = upto - 1
            heads[i].set_data([ex[j, i, 0]], [ex[j, i, 1]])
            heads[i].set_marker((3, 0, float(np.degrees(ex[j, i, 2])) - 90.0))
            heads[i].set_alpha(1.0 if act[k, i] else 0.35)
        clock.set_text(f"t = {step * step_s:5.1f} s")
        return [*trails, *heads, clock]

    anim = FuncAnimation(fig, draw, frames=frames, blit=False)
    out = Path(out)
    try:
        with atomic_path(out, suffix=".tmp.gif") as tmp:  # never half a GIF
            anim.save(tmp, writer=PillowWriter(fps=fps))
    finally:
        plt.close(fig)
    return out
