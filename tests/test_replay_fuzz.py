"""Hypothesis over the log reader (`asvnav replay`): damaged bytes, hostile messages,
hostile attachments. Only RunLogError may come out of reading and analysing a log."""

from __future__ import annotations

import copy
import json
import os
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from asvnav.sim.files import load_scenario
from asvnav.sim_bridge.replay import (
    RunLogError,
    episode_from_log,
    event_counts,
    read_run,
    repair,
    summary_text,
    verify,
)
from asvnav.sim_bridge.run import BridgeOptions, run_bridge

pytestmark = pytest.mark.usefixtures("small_logs", "report_tried")

SPEC = "paper:obstacles:250"
#: Examples per fuzz test (ASVNAV_FUZZ_EXAMPLES=5000 for a long run).
N = int(os.environ.get("ASVNAV_FUZZ_EXAMPLES", "250"))
TRIED = {"bytes": 0, "messages": 0, "attachments": 0}


_LOGS: dict[str, bytes] = {}


@pytest.fixture(scope="module")
def report_tried(request: pytest.FixtureRequest):  # noqa: ANN201
    """After the module: how many inputs its fuzz tests tried (a report, not a test)."""
    yield
    capture = request.config.pluginmanager.get_plugin("capturemanager")
    if capture is not None:
        with capture.global_and_fixture_disabled():
            print(f"\nreplay fuzz inputs tried: {TRIED}")


@pytest.fixture(scope="module")
def small_logs(tmp_path_factory):
    """Two short real logs (8 steps, a chunk per 2 steps): lz4 and uncompressed. The tests
    take them from _LOGS (hypothesis would print a fixture argument in full)."""
    d = tmp_path_factory.mktemp("fuzz")
    out = _LOGS
    for comp in ("lz4", "none"):
        path = d / f"small-{comp}.mcap"
        run_bridge(load_scenario(SPEC), BridgeOptions(run=f"fuzz-{comp}", out=path,
                                                      policy="apf", time_limit=8,
                                                      flush_every=2))
        if comp == "none":  # the same log, uncompressed: mutations hit the JSON itself
            _copy(path, d / "plain.mcap", CompressionType.NONE)
            path = d / "plain.mcap"
        out[comp] = path.read_bytes()


def _records(data: bytes):
    import io

    return list(StreamReader(io.BytesIO(data)).records)


def _copy(src: Path, dst: Path, compression: CompressionType) -> None:
    with open(dst, "wb") as fh:
        _write(fh, _records(src.read_bytes()), compression)


def _write(fh, records, compression=CompressionType.NONE, chunk_size=4096) -> None:
    w = Writer(fh, compression=compression, chunk_size=chunk_size)
    w.start()
    sids: dict[int, int] = {}
    cids: dict[int, int] = {}
    for rec in records:
        if isinstance(rec, Schema):
            sids[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
        elif isinstance(rec, Channel):
            cids[rec.id] = w.register_channel(rec.topic, rec.message_encoding,
                                              sids[rec.schema_id])
        elif isinstance(rec, Message):
            w.add_message(cids[rec.channel_id], rec.log_time, rec.data, rec.publish_time)
        elif isinstance(rec, Metadata):
            w.add_metadata(rec.name, rec.metadata)
        elif isinstance(rec, Attachment):
            w.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type,
                             rec.data)
    w.finish()


def _analyse(path: Path) -> None:
    """Everything `asvnav replay` does with a log but drawing; only RunLogError escapes."""
    try:
        log = read_run(path)
        rec = episode_from_log(log)
        assert all(line.isprintable() for line in summary_text(log, rec).split("\n"))
        event_counts(log)
        json.dumps(rec)
        rep = verify(log)
        assert isinstance(rep.message, str)
    except RunLogError as exc:
        assert str(exc).isprintable() and len(str(exc)) < 1200, str(exc)[:300]
    with tempfile.TemporaryDirectory() as d:
        try:
            repair(path, Path(d) / "r.mcap")
        except RunLogError:
            pass


def _mutate(draw, data: bytes) -> bytes:
    buf = bytearray(data)
    for _ in range(draw(st.integers(1, 6))):
        kind = draw(st.sampled_from(["flip", "byte", "cut", "insert", "delete", "u64"]))
        i = draw(st.integers(0, max(0, len(buf) - 1)))
        if kind == "flip":
            buf[i] ^= 1 << draw(st.integers(0, 7))
        elif kind == "byte":
            buf[i] = draw(st.integers(0, 255))
        elif kind == "cut":
            del buf[i:]
        elif kind == "insert":
            buf[i:i] = draw(st.binary(min_size=1, max_size=16))
        elif kind == "delete":
            del buf[i:i + draw(st.integers(1, 64))]
        else:  # a record length or a count set to something extreme
            buf[i:i + 8] = draw(st.sampled_from([0, 1, 2**31, 2**32 - 1, 2**63, 2**64 - 1])
                                ).to_bytes(8, "little")
        if not buf:
            break
    return bytes(buf)


@settings(max_examples=N, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                  HealthCheck.data_too_large])
@given(st.data())
def test_fuzz_damaged_bytes_give_only_run_log_errors(data):
    raw = _LOGS[data.draw(st.sampled_from(["lz4", "none"]))]
    bad = _mutate(data.draw, raw)
    TRIED["bytes"] += 1
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "bad.mcap"
        p.write_bytes(bad)
        _analyse(p)


_json = st.recursive(
    st.none() | st.booleans() | st.integers(-2**70, 2**70)
    | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=20),
    lambda c: st.lists(c, max_size=6) | st.dictionaries(st.text(max_size=8), c, max_size=6),
    max_leaves=20)


@settings(max_examples=N, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_fuzz_hostile_messages_give_only_run_log_errors(data):
    """Valid MCAP container, valid scenario; messages of the asvnav topics with one field
    (or the whole message) replaced by arbitrary JSON, or by raw bytes."""
    recs = _records(_LOGS["none"])
    topics = {r.id: r.topic for r in recs if isinstance(r, Channel)}
    msgs = [i for i, r in enumerate(recs) if isinstance(r, Message)]
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.sampled_from(msgs))
        m = recs[i]
        how = data.draw(st.sampled_from(["field", "whole", "bytes", "drop"]))
        try:
            doc = json.loads(m.data)
        except ValueError:  # already replaced by bytes in this example
            doc = None
        if not isinstance(doc, dict) and how in ("field", "drop"):
            how = "whole"
        if how == "field":
            key = data.draw(st.sampled_from(sorted(doc) or ["x"]))
            doc[key] = data.draw(_json)
            payload = json.dumps(doc).encode()
        elif how == "whole":
            payload = json.dumps(data.draw(_json)).encode()
        elif how == "bytes":
            payload = data.draw(st.binary(max_size=64))
        else:
            doc.pop(data.draw(st.sampled_from(sorted(doc) or ["x"])), None)
            payload = json.dumps(doc).encode()
        recs[i] = copy.copy(m)
        recs[i].data = payload
        assert topics[m.channel_id]
    TRIED["messages"] += 1
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "hostile.mcap"
        with open(p, "wb") as fh:
            _write(fh, recs)
        _analyse(p)


@settings(max_examples=max(1, N // 2), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_fuzz_hostile_attachments_give_only_run_log_errors(data):
    """scenario.json / config.json with a field replaced by arbitrary JSON, or garbage."""
    recs = _records(_LOGS["none"])
    for i, r in enumerate(recs):
        if isinstance(r, Attachment) and r.name in ("scenario.json", "config.json"):
            if not data.draw(st.booleans()):
                continue
            if data.draw(st.booleans()):
                doc = json.loads(r.data)
                key = data.draw(st.sampled_from(sorted(doc)))
                doc[key] = data.draw(_json)
                new = json.dumps(doc).encode()
            else:
                new = data.draw(st.binary(max_size=40))
            recs[i] = copy.copy(r)
            recs[i].data = new
    TRIED["attachments"] += 1
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "att.mcap"
        with open(p, "wb") as fh:
            _write(fh, recs)
        _analyse(p)


