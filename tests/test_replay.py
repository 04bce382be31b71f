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


def test_render_png_and_gif(tmp_path):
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
    res = asvnav("replay", str(short), "--render", str(tmp_path / "t.bmp"))
    assert res.returncode == 2 and ".png or .gif" in res.stderr


def test_not_a_run_log(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"hello, this is not an MCAP file at all")
    res = asvnav("replay", str(junk))
    assert res.returncode == 2 and "not an MCAP file" in res.stderr
    res = asvnav("replay", str(tmp_path / "missing.mcap"))
    assert res.returncode == 2 and "cannot open" in res.stderr
