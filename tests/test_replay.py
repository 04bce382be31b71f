"""`asvnav replay`: verify (good and tampered logs), JSON record, summary, rendering."""

from __future__ import annotations

import base64
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import Writer

from asvnav.policies.base import make_policy
from asvnav.policies.evaluate import rollout
from asvnav.sim.files import load_scenario
from asvnav.sim_bridge import recorder as R
from asvnav.sim_bridge.replay import episode_from_log, read_run, summary_text, verify

PY = sys.executable
SPEC = "paper:obstacles:250"  # level 2: 5 vessels


def asvnav(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([PY, "-m", "asvnav", *args], capture_output=True, text=True,
                          timeout=120)


@pytest.fixture(scope="module")
def good(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("replay") / "good.mcap"
    res = asvnav("sim", "run", "--scenario", SPEC, "--policy", "apf", "--run", "good",
                 "--out", str(out))
    assert res.returncode == 0, res.stderr
    return out


def rewrite(src: Path, dst: Path, edit) -> None:
    """Copy an MCAP file record by record; edit(topic, payload dict) may change a message."""
    with open(src, "rb") as fh, open(dst, "wb") as out:
        w = Writer(out)
        w.start()
        schema_ids: dict[int, int] = {}
        chan_ids: dict[int, int] = {}
        topics: dict[int, str] = {}
        for rec in StreamReader(fh).records:
            if isinstance(rec, Schema):
                schema_ids[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
            elif isinstance(rec, Channel):
                chan_ids[rec.id] = w.register_channel(rec.topic, rec.message_encoding,
                                                      schema_ids[rec.schema_id])
                topics[rec.id] = rec.topic
            elif isinstance(rec, Message):
                msg = json.loads(rec.data)
                new = edit(topics[rec.channel_id], msg)
                data = rec.data if new is None else json.dumps(new).encode()
                w.add_message(chan_ids[rec.channel_id], rec.log_time, data, rec.publish_time)
            elif isinstance(rec, Metadata):
                w.add_metadata(rec.name, rec.metadata)
            elif isinstance(rec, Attachment):
                w.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type,
                                 rec.data)
        w.finish()


def test_verify_passes_on_a_good_log(good):
    log = read_run(good)
    rep = verify(log)
    assert rep.ok and rep.steps_checked == log.last_step
    res = asvnav("replay", str(good), "--verify")
    assert res.returncode == 0 and "verify: ok" in res.stdout


def test_verify_names_step_and_vessel_of_a_tampered_state(good, tmp_path):
    def flip(topic, msg):
        if topic == R.TOPIC_STATE and msg["step"] == 17:
            a = np.frombuffer(base64.b64decode(msg["exact"]), "<f8").reshape(-1, 6).copy()
            a.view(np.int64)[2, 1] ^= 1  # the last bit of vessel 2's y
            msg["exact"] = base64.b64encode(a.tobytes()).decode()
            return msg
        return None

    bad = tmp_path / "tampered.mcap"
    rewrite(good, bad, flip)
    rep = verify(read_run(bad))
    assert not rep.ok and (rep.step, rep.vessel) == (17, 2)
    assert "step 17, vessel 2: y" in rep.message
    res = asvnav("replay", str(bad), "--verify")
    assert res.returncode == 1
    assert "step 17, vessel 2" in res.stdout


def test_verify_catches_a_changed_action(good, tmp_path):
    log = read_run(good)
    act = log.actions[30]
    k = 1
    vessel = act["ids"][k]
    new_action = (act["action"][k] + 3) % 9

    def change(topic, msg):
        if topic == R.TOPIC_ACTION and msg["step"] == 30:
            msg["action"][k] = new_action
            return msg
        return None

    bad = tmp_path / "action.mcap"
    rewrite(good, bad, change)
    rep = verify(read_run(bad))
    assert not rep.ok and rep.step == 31 and rep.vessel == vessel, rep.message


def test_json_record_has_the_evaluate_shape(good):
    res = asvnav("replay", str(good), "--json")
    assert res.returncode == 0, res.stderr
    lines = res.stdout.strip().splitlines()
    assert len(lines) == 1
    rec = json.loads(lines[0])
    # plus which model decided from which step (APF: its name, from step 0)
    assert rec.pop("model_timeline") == {
        str(i): [{"from_step": 0, "model_id": "apf"}] for i in range(rec["n_vessels"])}
    # the record `asvnav evaluate` gives for this scenario (its episodes entries)
    from asvnav.policies.evaluate import PolicySpec, evaluate

    want = evaluate([load_scenario(SPEC)], PolicySpec("apf"), workers=1)[0]
    assert rec.pop("events")["episode_end"] == {"run": 1}  # events per kind and vessel
    assert rec.keys() == want.keys()
    assert rec["vessels"][0].keys() == want["vessels"][0].keys()
    assert {k: v for k, v in rec.items() if k != "index"} == \
        {k: v for k, v in want.items() if k != "index"}
    assert rec["index"] == 250
    assert rec == read_run(good).episode


def test_record_from_log_equals_rollout(good):
    log = read_run(good)
    want = rollout([load_scenario(SPEC)], make_policy("apf"))[0]
    got = episode_from_log(log)
    assert got["index"] == 250
    got["index"] = want["index"]
    assert got == want


def test_record_from_log_tells_what_each_vessel_hit(tmp_path):
    """A run with collisions of both kinds (paper:obstacles:308 with APF: a vessel hits an
    obstacle, two hit each other): the record rebuilt from the log names what each vessel
    hit, as the bridge's own record and the evaluation harness do. It used to count the
    collisions but put 0 obstacle and 0 vessel collisions."""
    spec = "paper:obstacles:308"
    out = tmp_path / "hits.mcap"
    res = asvnav("sim", "run", "--scenario", spec, "--policy", "apf", "--run", "hits",
                 "--out", str(out), "--no-progress")
    assert res.returncode == 0, res.stderr
    log = read_run(out)
    got = episode_from_log(log)
    want = rollout([load_scenario(spec)], make_policy("apf"), first_index=308)[0]
    assert [v.get("collision_with") for v in got["vessels"]] == \
        [v.get("collision_with") for v in want["vessels"]]
    assert (got["collisions_obstacle"], got["collisions_vessel"]) == (1, 2) == \
        (want["collisions_obstacle"], want["collisions_vessel"])
    assert got == want == log.episode


def test_summary(good):
    res = asvnav("replay", str(good), "--summary")
    assert res.returncode == 0
    text = res.stdout
    assert "outcome: episode" in text and "decision latency: p50" in text
    assert "round trip:" in text and "events:" in text
    for i in range(5):
        assert f"vessel {i}:" in text
    assert "TRUNCATED" not in text
    log = read_run(good)
    rec = log.episode
    for i, v in enumerate(rec["vessels"]):
        assert f"vessel {i}: {v['outcome']:<9} time {v['time']:6.1f} s" in summary_text(log)


def test_render_png_and_gif(tmp_path, monkeypatch):
    from asvnav.sim_bridge.replay import render_gif, render_png
    from asvnav.sim_bridge.run import BridgeOptions, run_bridge

    short = tmp_path / "short.mcap"
    run_bridge(load_scenario("paper:obstacles:0"),
               BridgeOptions(run="short", out=short, policy="apf", time_limit=12))
    log = read_run(short)
    png = render_png(log, tmp_path / "t.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    gif = render_gif(log, tmp_path / "t.gif")
    from PIL import Image

    with Image.open(gif) as im:
        assert im.format == "GIF" and im.n_frames == 13  # initial state + 12 steps
        im.seek(12)
        frame = np.asarray(im.convert("RGB"))
        im.seek(0)
        first = np.asarray(im.convert("RGB"))
    assert (frame != first).any(), "the vessels move between the first and the last frame"
    # a render that fails half way (here: the last frame) leaves the old GIF whole, and no
    # temporary file
    from matplotlib.animation import PillowWriter

    before = gif.read_bytes()
    calls = {"n": 0}
    grab = PillowWriter.grab_frame

    def failing_grab(self, **kw):
        calls["n"] += 1
        if calls["n"] == 13:
            raise OSError("disk full")
        return grab(self, **kw)

    monkeypatch.setattr(PillowWriter, "grab_frame", failing_grab)
    with pytest.raises(OSError, match="disk full"):
        render_gif(log, gif)
    monkeypatch.undo()
    assert calls["n"] == 13 and gif.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["short.mcap", "t.gif", "t.png"]
    res = asvnav("replay", str(short), "--render", str(tmp_path / "t.bmp"))
    assert res.returncode == 2 and ".png or .gif" in res.stderr


def test_names_from_files_are_drawn_as_text_not_mathtext(tmp_path):
    """A scenario named "$\\frac$" (a valid name) and a plot title like it: every figure
    draws them as they are (matplotlib's mathtext raised ValueError: a traceback)."""
    import dataclasses

    from asvnav.cli import main
    from asvnav.sim.files import save_scenarios
    from asvnav.sim_bridge.replay import render_gif, render_png
    from asvnav.sim_bridge.run import BridgeOptions, run_bridge

    sc = dataclasses.replace(load_scenario("paper:obstacles:0"), name="$\\frac$ x^2_y")
    save_scenarios(tmp_path / "math.json", [sc])
    assert main(["sim", "render", str(tmp_path / "math.json"), "--out",
                 str(tmp_path / "s.png")]) == 0
    run_bridge(sc, BridgeOptions(run="math", out=tmp_path / "m.mcap", policy="apf",
                                 time_limit=3))
    log = read_run(tmp_path / "m.mcap")
    assert log.scenario.name == "$\\frac$ x^2_y"
    assert render_png(log, tmp_path / "m.png").stat().st_size > 0
    assert render_gif(log, tmp_path / "m.gif").stat().st_size > 0
    run = Path(__file__).parents[1] / "training_runs" / "custom__iqn__11__20261218-103730"
    assert main(["train", "plot", str(run), "--out", str(tmp_path / "c.png"), "--title",
                 "$\\frac$"]) == 0  # a title from the command line


def test_not_a_run_log(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"hello, this is not an MCAP file at all")
    res = asvnav("replay", str(junk))
    assert res.returncode == 2 and "not an MCAP file" in res.stderr
    res = asvnav("replay", str(tmp_path / "missing.mcap"))
    assert res.returncode == 2 and "cannot open" in res.stderr


def rewrite_raw(src: Path, dst: Path, edit, drop_topics=()) -> None:
    """Copy an MCAP file; edit(topic, data bytes) -> new bytes (None: unchanged); channels
    of drop_topics are left out with their messages."""
    def keep(topic, msg):
        return None

    with open(src, "rb") as fh, open(dst, "wb") as out:
        w = Writer(out)
        w.start()
        schema_ids: dict[int, int] = {}
        chan_ids: dict[int, int] = {}
        topics: dict[int, str] = {}
        for rec in StreamReader(fh).records:
            if isinstance(rec, Schema):
                schema_ids[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
            elif isinstance(rec, Channel):
                topics[rec.id] = rec.topic
                if rec.topic not in drop_topics:
                    chan_ids[rec.id] = w.register_channel(rec.topic, rec.message_encoding,
                                                          schema_ids[rec.schema_id])
            elif isinstance(rec, Message):
                if rec.channel_id not in chan_ids:
                    continue
                new = edit(topics[rec.channel_id], rec.data)
                w.add_message(chan_ids[rec.channel_id], rec.log_time,
                              rec.data if new is None else new, rec.publish_time)
            elif isinstance(rec, Metadata):
                w.add_metadata(rec.name, rec.metadata)
            elif isinstance(rec, Attachment):
                w.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type,
                                 rec.data)
        w.finish()


def test_undecodable_messages_are_skipped_and_counted(good, tmp_path):
    """Bad messages in the middle: everything after them is still read; verify fails
    and names them; the summary says so; no traceback."""
    ref = read_run(good)
    count = {"n": 0}

    def spoil(topic, data):
        msg = json.loads(data)
        if topic == R.TOPIC_STATE and msg["step"] == 10:
            return b"{not json"
        if topic == R.TOPIC_ACTION and msg["step"] == 12:
            msg["ids"] = [0, 99]  # out of range
            return json.dumps(msg).encode()
        if topic == R.TOPIC_REWARD and msg["step"] == 14:
            msg["ids"] = "zero"
            return json.dumps(msg).encode()
        if topic == R.TOPIC_EVENT and count["n"] == 0:
            count["n"] += 1
            msg["vessel"] = 1000  # not one of the 5
            return json.dumps(msg).encode()
        return None

    bad = tmp_path / "spoilt.mcap"
    rewrite_raw(good, bad, spoil)
    log = read_run(bad)
    assert log.bad_messages == 4, log.bad_examples
    assert log.last_step == ref.last_step, "reading goes on after a bad message"
    assert 10 not in log.states and 12 not in log.actions and 14 not in log.rewards
    rep = verify(log)
    assert not rep.ok and "4 undecodable message(s)" in rep.message
    res = asvnav("replay", str(bad), "--summary", "--verify")
    assert res.returncode == 1, res.stderr
    assert "Traceback" not in res.stderr
    assert "DAMAGED: 4 undecodable message(s) skipped" in res.stdout
    assert "verify: MISMATCH" in res.stdout and "undecodable" in res.stdout


@pytest.mark.parametrize("topic", [R.TOPIC_ACTION, R.TOPIC_REWARD, R.TOPIC_STATE])
def test_verify_fails_without_a_channel_it_needs(good, tmp_path, topic):
    bad = tmp_path / "nochannel.mcap"
    rewrite_raw(good, bad, lambda t, d: None, drop_topics=(topic,))
    log = read_run(bad)
    rep = verify(log)
    assert not rep.ok and topic in rep.message
    res = asvnav("replay", str(bad), "--summary", "--verify")
    assert res.returncode == 1 and "Traceback" not in res.stderr
    assert f"INCOMPLETE: no {topic} channel" in res.stdout
    if topic == R.TOPIC_REWARD:  # outcomes are unknown, not timeouts
        rec = episode_from_log(log)
        assert {v["outcome"] for v in rec["vessels"]} == {"unknown"}
        assert rec["timeouts"] == 0 and not rec["success"]


def test_verify_fails_when_nothing_was_checked(good, tmp_path):
    bad = tmp_path / "onlystart.mcap"
    rewrite_raw(good, bad, lambda t, d: None if t != R.TOPIC_STATE or
                json.loads(d)["step"] == 0 else b"[]")
    rep = verify(read_run(bad))
    assert not rep.ok and "undecodable" in rep.message
    # no steps at all (a valid log whose run stopped at once)
    empty = tmp_path / "empty.mcap"
    rewrite_raw(good, empty, lambda t, d: None,
                drop_topics=(R.TOPIC_OBS, R.TOPIC_ACTION, R.TOPIC_REWARD))
    rep = verify(read_run(empty))
    assert not rep.ok


def test_damaged_chunk_is_skipped_and_reading_goes_on(good, tmp_path):
    """A chunk whose bytes are damaged (CRC) is skipped and counted; the chunks after it
    are read; a damaged record header is resynchronised past."""
    from mcap.reader import make_reader

    with open(good, "rb") as fh:
        chunks = make_reader(fh).get_summary().chunk_indexes
    assert len(chunks) >= 4
    data = bytearray(good.read_bytes())
    c = chunks[1]
    data[c.chunk_start_offset + c.chunk_length - 5] ^= 0xFF  # inside chunk 1's data
    h = chunks[3].chunk_start_offset
    data[h + 1: h + 9] = (2**62).to_bytes(8, "little")  # chunk 3's length: nonsense
    bad = tmp_path / "damaged.mcap"
    bad.write_bytes(bytes(data))
    log = read_run(bad)
    ref = read_run(good)
    assert log.corrupt_records == 2, log.error
    assert log.last_step == ref.last_step, "the chunks after the damage are read"
    assert not verify(log).ok and "unreadable record" in verify(log).message


def test_repair_writes_a_file_every_reader_opens(good, tmp_path):
    """A file cut inside a chunk (a writer killed during a write): the mcap library's
    readers fail on it; --repair writes a complete, indexed file that they all open."""
    from mcap.reader import NonSeekingReader, make_reader

    data = good.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    with open(cut, "rb") as fh, pytest.raises(Exception):  # noqa: B017 - any mcap error
        list(make_reader(fh).iter_messages())
    with open(cut, "rb") as fh, pytest.raises(Exception):  # noqa: B017
        list(NonSeekingReader(fh).iter_messages())
    log = read_run(cut)
    out = tmp_path / "fixed.mcap"
    res = asvnav("replay", str(cut), "--repair", str(out))
    assert res.returncode == 0, res.stderr
    assert "repaired" in res.stderr and "ended inside a record" in res.stderr
    with open(out, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        n_seek = sum(1 for _ in reader.iter_messages())
        assert summary.chunk_indexes and summary.statistics.message_count == n_seek
        assert {a.name for a in reader.iter_attachments()} >= {"scenario.json",
                                                               "config.json"}
    with open(out, "rb") as fh:
        assert sum(1 for _ in NonSeekingReader(fh).iter_messages()) == n_seek
    assert n_seek == log.messages
    fixed = read_run(out)
    assert fixed.last_step == log.last_step and fixed.truncated  # still no episode
    assert verify(fixed).ok
    # never over the source or an existing file
    res = asvnav("replay", str(out), "--repair", str(out))
    assert res.returncode == 2 and "Traceback" not in res.stderr
    res = asvnav("replay", str(cut), "--repair", str(out))
    assert res.returncode == 2 and "exists" in res.stderr


def test_an_interrupted_repair_leaves_nothing_behind(good, tmp_path, monkeypatch):
    """Ctrl-C halfway through --repair: no half-written output and no temporary file, so
    that the retry is not refused ("exists"); the retry writes the whole file."""
    from mcap.writer import Writer

    from asvnav.sim_bridge.replay import repair

    real, calls = Writer.add_message, []

    def interrupted(self, *a, **k):
        calls.append(1)
        if len(calls) == 50:
            raise KeyboardInterrupt
        return real(self, *a, **k)

    monkeypatch.setattr(Writer, "add_message", interrupted)
    out = tmp_path / "fixed.mcap"
    with pytest.raises(KeyboardInterrupt):
        repair(good, out)
    assert sorted(p.name for p in tmp_path.iterdir()) == []
    monkeypatch.setattr(Writer, "add_message", real)
    report = repair(good, out)
    assert report.messages == read_run(good).messages and read_run(out).messages == \
        report.messages
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fixed.mcap"]


def test_replay_refuses_fifos_and_directories_without_blocking(tmp_path):
    import os

    fifo = tmp_path / "pipe.mcap"
    os.mkfifo(fifo)
    res = asvnav("replay", str(fifo), "--summary")  # a blocking open would hang (timeout)
    assert res.returncode == 2 and "not a regular file" in res.stderr
    res = asvnav("replay", str(tmp_path), "--summary")
    assert res.returncode == 2 and "Traceback" not in res.stderr
