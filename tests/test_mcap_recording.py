"""MCAP run logs: channels, schema names, metadata, attachments, Foxglove messages, crash safety."""

from __future__ import annotations

import base64
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from asvnav import __version__
from asvnav.sim.files import load_scenario
from asvnav.sim_bridge import recorder as R
from asvnav.sim_bridge.replay import RunLogError, episode_from_log, read_run, verify
from asvnav.sim_bridge.run import BridgeOptions, run_bridge

PY = sys.executable
SPEC = "paper:obstacles:450"  # 7 vessels, 8 vortices, 8 obstacles


@pytest.fixture(scope="module")
def apf_run(tmp_path_factory):
    """One in-process APF run of the 7-vessel scenario, logged; (path, result, scenario)."""
    out = tmp_path_factory.mktemp("mcap") / "apf.mcap"
    sc = load_scenario(SPEC)
    opts = BridgeOptions(run="mcap-test", out=out, policy="apf", index=450,
                         scenario_spec=SPEC, flush_every=7)
    result = run_bridge(sc, opts)
    return out, result, sc


def read_all(path: Path):
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        msgs = [(s, c, m) for s, c, m in reader.iter_messages()]
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        att = {a.name: a for a in reader.iter_attachments()}
    return summary, msgs, meta, att


def test_channels_and_schemas(apf_run):
    path, result, _ = apf_run
    summary, msgs, _, _ = read_all(path)
    topics = {c.topic: (summary.schemas[c.schema_id].name, summary.schemas[c.schema_id].encoding,
                        c.message_encoding) for c in summary.channels.values()}
    assert topics[R.TOPIC_SCENE] == ("foxglove.SceneUpdate", "jsonschema", "json")
    assert topics[R.TOPIC_SCENE_STATIC][0] == topics[R.TOPIC_SCENE_TRAILS][0] == \
        "foxglove.SceneUpdate"
    assert topics[R.TOPIC_TF] == ("foxglove.FrameTransforms", "jsonschema", "json")
    for topic, name in [(R.TOPIC_STATE, "asvnav.State"), (R.TOPIC_OBS, "asvnav.Observations"),
                        (R.TOPIC_ACTION, "asvnav.Actions"), (R.TOPIC_REWARD, "asvnav.Rewards"),
                        (R.TOPIC_EVENT, "asvnav.Event"), (R.TOPIC_EPISODE, "asvnav.Episode")]:
        assert topics[topic] == (name, "jsonschema", "json"), topic
    for sch in summary.schemas.values():
        assert json.loads(sch.data)["title"] == sch.name
    counts = {summary.channels[k].topic: v
              for k, v in summary.statistics.channel_message_counts.items()}
    n = result.steps
    assert counts[R.TOPIC_STATE] == counts[R.TOPIC_TF] == n + 1
    # vessels: at the start, when one finishes (7 vessels, some finish together), every 20
    assert 2 <= counts[R.TOPIC_SCENE] <= 1 + 7 + n // 20 + 1
    assert counts[R.TOPIC_OBS] == counts[R.TOPIC_ACTION] == counts[R.TOPIC_REWARD] == n
    assert counts[R.TOPIC_EPISODE] == 1
    # small chunks: one per flush_every (7) steps at least
    assert summary.statistics.chunk_count >= n // 7
    for _, _, m in msgs:
        json.loads(m.data)  # every message is valid JSON
    # log times are simulation times: 0.5 s per step
    st = [(json.loads(m.data)["step"], m.log_time) for _, c, m in msgs if c.topic == R.TOPIC_STATE]
    (s0, t0), (s1, t1) = st[0], st[-1]
    assert t1 - t0 == (s1 - s0) * 500_000_000


def test_metadata_and_attachments(apf_run):
    path, result, sc = apf_run
    _, _, meta, att = read_all(path)
    assert meta["asvnav"]["version"] == __version__
    assert meta["asvnav"]["host"]
    assert meta["scenario"]["n_vessels"] == "7" and meta["scenario"]["level"] == "4"
    cfg = json.loads(att["config.json"].data)
    assert cfg["policy"] == "apf" and cfg["time_limit"] == 360 and cfg["index"] == 450
    assert meta["config"]["mode"] == "lockstep" and meta["config"]["bridge_host"]
    for i in range(7):
        assert meta[f"vessel.{i}"]["model_id"] == "apf"
    assert json.loads(att["scenario.json"].data) == sc.to_asvnav_dict()
    assert json.loads(att["episode.json"].data) == result.record
    assert meta["episode"]["success"] == str(result.record["success"])


def test_step_messages_hold_exact_values(apf_run):
    path, result, sc = apf_run
    _, msgs, _, _ = read_all(path)
    by = {}
    for _, c, m in msgs:
        by.setdefault(c.topic, []).append(json.loads(m.data))
    s0 = by[R.TOPIC_STATE][0]
    exact = np.frombuffer(base64.b64decode(s0["exact"]), "<f8").reshape(7, 6)
    assert np.array_equal(exact[:, :2], sc.start) and np.array_equal(exact[:, 2], sc.init_theta)
    assert s0["x"] == pytest.approx(sc.start[:, 0].tolist(), abs=5e-4)
    obs0 = by[R.TOPIC_OBS][0]
    obs = np.frombuffer(base64.b64decode(obs0["obs"]), "<f8").reshape(len(obs0["ids"]), 39)
    from asvnav.sim.batch import BatchSim

    sim = BatchSim(1, max_vessels=7, max_cores=8, max_obstacles=8)
    assert np.array_equal(obs, sim.reset_at(0, sc)[:7])
    a0 = by[R.TOPIC_ACTION][0]
    assert set(a0) >= {"step", "ids", "action", "source", "model_id", "decision_latency_s",
                       "round_trip_s"}
    assert a0["source"] == ["policy"] * 7
    kinds = {e["type"] for e in by[R.TOPIC_EVENT]}
    assert {"run_started", "collision", "goal", "episode_end"} <= kinds
    goals = [e["vessel"] for e in by[R.TOPIC_EVENT] if e["type"] == "goal"]
    assert sorted(goals) == [i for i, v in enumerate(result.record["vessels"])
                             if v["outcome"] == "goal"]


def test_foxglove_scene(apf_run):
    path, _, sc = apf_run
    _, msgs, _, _ = read_all(path)
    static = next(json.loads(m.data) for _, c, m in msgs if c.topic == R.TOPIC_SCENE_STATIC)
    ids = {e["id"]: e for e in static["entities"]}
    assert {f"vortex{k}" for k in range(8)} | {f"obstacle{k}" for k in range(8)} | \
        {f"goal{i}" for i in range(7)} <= set(ids)
    for k in range(8):
        sense = {kv["key"]: kv["value"] for kv in ids[f"vortex{k}"]["metadata"]}["sense"]
        assert sense == ("clockwise" if sc.core_clockwise[k] else "counterclockwise")
        assert ids[f"vortex{k}"]["texts"][0]["text"] == ("CW" if sc.core_clockwise[k] else "CCW")
        assert ids[f"vortex{k}"]["arrows"], "the sense of rotation is drawn as an arrow"
    ob = ids["obstacle0"]["cylinders"][0]
    assert ob["size"]["x"] == pytest.approx(2 * sc.obstacle_r[0])
    for e in static["entities"]:
        assert e["frame_id"] == "world" and set(e["timestamp"]) == {"sec", "nsec"}
    # vessels: frame-locked entities in their own frames, moved by /tf
    scene = [json.loads(m.data) for _, c, m in msgs if c.topic == R.TOPIC_SCENE]
    ents = {e["id"]: e for e in scene[0]["entities"]}
    assert set(ents) == {f"vessel{i}" for i in range(7)}
    v0 = ents["vessel0"]
    assert v0["frame_id"] == "vessel0" and v0["frame_locked"] is True
    assert v0["cubes"][0]["size"]["x"] == 1.0 and v0["arrows"] and v0["texts"][0]["text"] == "0"
    assert v0["cubes"][0]["color"]["a"] == 1.0
    # once a vessel is out it is drawn translucent
    out = [i for i, v in enumerate(_result_vessels(apf_run)) if v["outcome"] != "timeout"]
    last = {e["id"]: e for e in scene[-1]["entities"]}
    assert all(last[f"vessel{i}"]["cubes"][0]["color"]["a"] < 1.0 for i in out)
    trails = [json.loads(m.data) for _, c, m in msgs if c.topic == R.TOPIC_SCENE_TRAILS]
    last = {e["id"]: e for e in trails[-1]["entities"]}
    assert len(last["trail0"]["lines"][0]["points"]) > 10
    tf = next(json.loads(m.data) for _, c, m in msgs if c.topic == R.TOPIC_TF)
    assert [t["child_frame_id"] for t in tf["transforms"]] == [f"vessel{i}" for i in range(7)]
    assert {t["parent_frame_id"] for t in tf["transforms"]} == {"world"}
    for i, t in enumerate(tf["transforms"]):
        assert t["translation"]["x"] == pytest.approx(sc.start[i, 0], abs=1e-4)
        assert t["translation"]["y"] == pytest.approx(sc.start[i, 1], abs=1e-4)
        q = t["rotation"]
        assert 2 * np.arctan2(q["z"], q["w"]) % (2 * np.pi) == pytest.approx(
            sc.init_theta[i], abs=1e-5)


def _to_proto_json(obj, key=None):
    """Foxglove's JSON form -> protobuf's JSON mapping: {"sec", "nsec"} times become
    RFC 3339 strings (Timestamp) or "<s>s" (Duration); everything else is unchanged."""
    if isinstance(obj, dict):
        if set(obj) == {"sec", "nsec"}:
            from google.protobuf.duration_pb2 import Duration
            from google.protobuf.timestamp_pb2 import Timestamp

            kind = Duration() if key == "lifetime" else Timestamp()
            kind.seconds, kind.nanos = obj["sec"], obj["nsec"]
            return kind.ToJsonString()
        return {k: _to_proto_json(v, k) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_to_proto_json(v, key) for v in obj]
    return obj


def test_foxglove_messages_conform_to_the_published_schemas(apf_run):
    """Every SceneUpdate and FrameTransforms message parses into Foxglove's own protobuf
    definitions (foxglove-schemas-protobuf) with unknown fields refused: field names, types
    and enum values are the ones Foxglove reads."""
    from foxglove_schemas_protobuf import FrameTransforms_pb2 as fg_tf
    from foxglove_schemas_protobuf import SceneUpdate_pb2 as fg_scene
    from google.protobuf import json_format
    path, _, _ = apf_run
    _, msgs, _, _ = read_all(path)
    kinds = {"foxglove.SceneUpdate": fg_scene.SceneUpdate,
             "foxglove.FrameTransforms": fg_tf.FrameTransforms}
    seen = {name: 0 for name in kinds}
    entity_kinds = set()
    for schema, _, m in msgs:
        if schema.name not in kinds:
            continue
        proto = json_format.ParseDict(_to_proto_json(json.loads(m.data)), kinds[schema.name](),
                                      ignore_unknown_fields=False)
        seen[schema.name] += 1
        if schema.name == "foxglove.SceneUpdate":
            for e in proto.entities:
                entity_kinds |= {f.name for f, _ in e.ListFields()
                                 if f.name in ("arrows", "cubes", "cylinders", "lines", "texts")}
    assert seen["foxglove.SceneUpdate"] > 10 and seen["foxglove.FrameTransforms"] > 10, seen
    assert entity_kinds == {"arrows", "cubes", "cylinders", "lines", "texts"}
    # a misspelt field is refused, so the check has teeth
    bad = {"entities": [{"id": "x", "frame_id": "world", "cubez": []}]}
    with pytest.raises(json_format.ParseError):
        json_format.ParseDict(bad, fg_scene.SceneUpdate(), ignore_unknown_fields=False)


def _result_vessels(apf_run) -> list:
    return apf_run[1].record["vessels"]


def test_recorder_accounts_its_write_time(apf_run):
    """The recorder sums its own write time (what benchmarks/bridge_step.py reports as the
    logging overhead, mean and p99 per step; no timing target is checked in a test)."""
    sc = load_scenario(SPEC)
    from asvnav.policies.base import make_policy
    from asvnav.sim_bridge.engine import PolicySource, run_episode
    from asvnav.sim_bridge.recorder import RunRecorder

    path = apf_run[0].with_name("overhead.mcap")
    rec = RunRecorder(path, sc, {})
    rec.start({})
    t0 = time.perf_counter()
    res = run_episode(sc, PolicySource(make_policy("apf")), rec)
    elapsed = time.perf_counter() - t0
    assert 0 < rec.write_seconds < elapsed
    assert read_run(path).last_step == res.steps


def _stopped_bridge(tmp_path: Path, sig: signal.Signals, name: str) -> tuple[Path, int]:
    """A realtime bridge run stopped by `sig` once 30 steps are on disk; (log, exit code)."""
    out = tmp_path / f"{name}.mcap"
    proc = subprocess.Popen(
        [PY, "-m", "asvnav", "sim", "run", "--scenario", SPEC, "--policy", "apf", "--mode",
         "realtime", "--period", "0.02", "--flush-every", "5", "--run", name,
         "--out", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
        start_new_session=True)
    try:
        end = time.monotonic() + 30
        while time.monotonic() < end:
            if out.exists() and out.stat().st_size > 0:
                try:
                    if read_run(out).last_step >= 30:
                        break
                except RunLogError:  # the header and attachments are not all on disk yet
                    pass
            time.sleep(0.05)
        assert proc.poll() is None, "the run ended before it could be stopped"
        proc.send_signal(sig)
        rc = proc.wait(20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    return out, rc


def _standard_readers(path: Path) -> dict[str, int]:
    """Messages read by the mcap library's readers: seeking (make_reader on a file, with its
    summary), non-seeking in log-time order (its default) and in file order."""
    from mcap.reader import NonSeekingReader

    out = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        out["seeking"] = sum(1 for _ in reader.iter_messages())
        assert out["seeking"] == summary.statistics.message_count
    with open(path, "rb") as fh:
        out["non-seeking"] = sum(1 for _ in NonSeekingReader(fh).iter_messages())
    with open(path, "rb") as fh:
        out["non-seeking unordered"] = sum(
            1 for _ in NonSeekingReader(fh).iter_messages(log_time_order=False))
    return out


def test_killed_bridge_leaves_a_complete_file(tmp_path):
    """SIGKILL the bridge mid-run: the file is a complete MCAP file up to its last chunk,
    which every standard reader opens, and which verifies."""
    out, rc = _stopped_bridge(tmp_path, signal.SIGKILL, "killed")
    assert rc == -signal.SIGKILL
    log = read_run(out)
    assert log.truncated and log.episode is None and not log.interrupted
    assert log.last_step >= 30
    assert log.last_step % 5 == 0, "a chunk holds whole steps"
    counts = _standard_readers(out)
    assert set(counts.values()) == {log.messages}, counts
    assert verify(log).ok
    rec = episode_from_log(log)
    assert rec["n_vessels"] == 7 and len(rec["vessels"][0]["trajectory"]) >= 2
    assert rec["truncated"] is True
    res = subprocess.run([PY, "-m", "asvnav", "replay", str(out), "--summary", "--verify"],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert "TRUNCATED" in res.stdout and "verify: ok" in res.stdout
    assert "truncated" in res.stderr


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_interrupted_bridge_finishes_its_file(tmp_path, sig):
    """SIGINT/SIGTERM: the bridge writes an "interrupted" event, the summary and the footer."""
    out, rc = _stopped_bridge(tmp_path, sig, f"stopped-{sig.name}")
    assert rc == 130
    log = read_run(out)
    assert not log.truncated and log.interrupted and log.episode is None
    assert log.events[-1]["type"] == "interrupted"
    assert log.error is None
    counts = _standard_readers(out)
    assert set(counts.values()) == {log.messages}, counts
    assert verify(log).ok
    assert "unfinished" in {v["outcome"] for v in episode_from_log(log)["vessels"]}


def test_cut_file_reads_up_to_the_cut(apf_run, tmp_path):
    path, result, _ = apf_run
    data = path.read_bytes()
    for frac in (0.3, 0.77):
        cut = tmp_path / f"cut{frac}.mcap"
        cut.write_bytes(data[: int(len(data) * frac)])
        log = read_run(cut)
        assert log.truncated and log.error
        assert 0 < log.last_step < result.steps
        assert verify(log).ok
        # the log ends before the episode: vessels still under way are not timeouts
        rec = episode_from_log(log)
        assert rec["truncated"] is True and rec["timeouts"] == 0
        under_way = [v for v in rec["vessels"] if v["outcome"] == "unfinished"]
        assert under_way and rec["unfinished"] == len(under_way)
    assert "truncated" not in episode_from_log(read_run(path))


def _strict_json(data: bytes):
    """json.loads that refuses NaN/Infinity (they are not JSON)."""
    def no_constant(name):
        raise ValueError(f"{name} is not JSON")

    return json.loads(data, parse_constant=no_constant)


def test_every_message_validates_against_foxglove_json_schemas_and_its_own(apf_run):
    """Every Foxglove message of a real run against Foxglove's official JSON schemas (from
    @foxglove/schemas, tests/data/foxglove_jsonschema), and every message against the
    JSON schema its channel declares in the file."""
    import jsonschema

    data = Path(__file__).parent / "data" / "foxglove_jsonschema"
    official = {name: jsonschema.Draft202012Validator(
        json.loads((data / f"{name.split('.')[1]}.json").read_text()))
        for name in ("foxglove.SceneUpdate", "foxglove.FrameTransforms")}
    path, _, _ = apf_run
    _, msgs, _, _ = read_all(path)
    own = {}
    seen = {name: 0 for name in official}
    errors = []
    for schema, channel, m in msgs:
        doc = _strict_json(m.data)
        if schema.name in official:
            seen[schema.name] += 1
            errors += [f"{channel.topic}: {e.message}" for e in official[schema.name]
                       .iter_errors(doc)][:3]
        v = own.setdefault(schema.id, jsonschema.Draft202012Validator(json.loads(schema.data)))
        errors += [f"{channel.topic} (own schema): {e.message}" for e in v.iter_errors(doc)][:3]
    assert not errors, errors[:10]
    assert seen["foxglove.SceneUpdate"] > 20 and seen["foxglove.FrameTransforms"] > 100, seen
    # the check has teeth: a missing empty primitive list is an error
    ent = json.loads(next(m.data for s, _, m in msgs if s.name == "foxglove.SceneUpdate"))
    del ent["entities"][0]["triangles"]
    assert list(official["foxglove.SceneUpdate"].iter_errors(ent))


def test_refuses_to_overwrite_a_log(apf_run, tmp_path):
    from asvnav.sim_bridge.recorder import RecorderError, RunRecorder

    path, _, sc = apf_run
    before = path.read_bytes()
    with pytest.raises(RecorderError, match="exists"):
        RunRecorder(path, sc, {})
    assert path.read_bytes() == before
    # a second bridge with the same --out: one-line error, the first log intact
    res = subprocess.run([PY, "-m", "asvnav", "sim", "run", "--scenario", SPEC, "--policy",
                          "apf", "--out", str(path)], capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 2 and "exists" in res.stderr and "Traceback" not in res.stderr
    assert path.read_bytes() == before
    # --overwrite replaces it
    copy = tmp_path / "copy.mcap"
    copy.write_bytes(b"old")
    res = subprocess.run([PY, "-m", "asvnav", "sim", "run", "--scenario", SPEC, "--policy",
                          "apf", "--time-limit", "5", "--out", str(copy), "--overwrite"],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert read_run(copy).last_step == 5
    # the demo refuses before it starts anything
    png = tmp_path / "demo.png"
    png.with_suffix(".mcap").write_bytes(b"x")
    res = subprocess.run([PY, "-m", "asvnav", "demo", "--out", str(png)], capture_output=True,
                         text=True, timeout=60)
    assert res.returncode == 2 and "exists" in res.stderr


def test_non_finite_states_never_reach_the_log_as_invalid_json(tmp_path):
    """States that overflow to inf/NaN: every message stays JSON (display columns null,
    transforms and trail points left out), the exact bits are kept, an event says so."""
    from asvnav.sim_bridge.recorder import RunRecorder

    sc = load_scenario(SPEC)
    n = sc.n_vessels
    path = tmp_path / "inf.mcap"
    rec = RunRecorder(path, sc, {"period": float("inf")}, flush_every=3, trail_every=2)
    rec.start({0: {"model_id": "m", "x": float("nan")}})
    states = np.zeros((n, 6))
    states[:, :2] = sc.start
    active = np.ones(n, bool)
    rec.record_initial(states, active)
    ids = list(range(n))
    for step in range(6):
        states = states.copy()
        states[1, :] = [np.inf, -np.inf, np.nan, np.inf, 1.0, 2.0]
        rw = np.full(n, np.nan)
        rec.record_step(step, ids, np.full((n, 39), np.inf),
                        {"action": [4] * n, "source": ["vessel"] * n, "model_id": ["m"] * n,
                         "decision_latency_s": [float("inf")] * n,
                         "round_trip_s": [float("nan")] * n},
                        rw, np.zeros(n, bool), np.zeros(n, bool), np.zeros(n, bool),
                        states, active)
    rec.event(6, "collision", 1, "detail with nan")
    rec.finish({"success": False, "vessels": [{"outcome": "timeout",
                                               "trajectory": [[float("inf"), 0.0]]}]}, 6)
    _, msgs, meta, att = read_all(path)
    for _, _c, m in msgs:
        _strict_json(m.data)
    for a in att.values():
        _strict_json(a.data)
    for rec_meta in meta.values():
        for v in rec_meta.values():
            assert "Infinity" not in v and "NaN" not in v
    st = [json.loads(m.data) for _, c, m in msgs if c.topic == R.TOPIC_STATE][-1]
    assert st["x"][1] is None and st["x"][0] is not None
    exact = np.frombuffer(base64.b64decode(st["exact"]), "<f8").reshape(n, 6)
    assert np.isinf(exact[1, 0]) and np.isnan(exact[1, 2])
    tf = [json.loads(m.data) for _, c, m in msgs if c.topic == R.TOPIC_TF][-1]
    assert "vessel1" not in [t["child_frame_id"] for t in tf["transforms"]]
    kinds = [json.loads(m.data)["type"] for _, c, m in msgs if c.topic == R.TOPIC_EVENT]
    assert kinds.count("non_finite") == 1
    log = read_run(path)
    assert log.bad_messages == 0


def test_any_event_kind_is_recorded_counted_and_marked(tmp_path):
    """The hook for other layers: any event kind with a vessel id is logged, counted per
    vessel and kind by replay, and a marker kind puts a marker on the vessel in the scene;
    bad kinds or vessel ids from the network are logged as invalid_event, never raised."""
    from asvnav.policies.base import make_policy
    from asvnav.sim_bridge.engine import PolicySource, run_episode
    from asvnav.sim_bridge.recorder import RunRecorder
    from asvnav.sim_bridge.replay import event_counts, summary_text

    sc = load_scenario(SPEC)
    path = tmp_path / "events.mcap"
    rec = RunRecorder(path, sc, {})
    rec.start({})
    orig = rec.record_step

    def record_step(step, *a, **k):
        orig(step, *a, **k)
        if step in (3, 4, 9):
            rec.event(step, "shield_intervention", 2, "speed limited")
        if step == 5:
            rec.event(step, "shield_intervention", 4, "turned")
            rec.event(step, "my_layer.note", 0, "something")
            rec.event(step, "Bad Kind\x1b[31m", 1, "x")
            rec.event(step, "shield_intervention", 99, "no such vessel")

    rec.record_step = record_step
    run_episode(sc, PolicySource(make_policy("apf")), rec)
    log = read_run(path)
    counts = event_counts(log)
    assert counts["shield_intervention"] == {"run": 1, "2": 3, "4": 1}
    assert counts["my_layer.note"] == {"0": 1}
    assert counts["invalid_event"] == {"1": 1}  # the kind was bad, the vessel fine
    assert rec.event_counts[("shield_intervention", 2)] == 3
    text = summary_text(log)
    assert "shield_intervention per vessel: 2: 3, 4: 1" in text
    assert "\x1b" not in text
    _, msgs, _, _ = read_all(path)
    markers = [json.loads(m.data) for _, c, m in msgs if c.topic == R.TOPIC_SCENE_MARKERS]
    assert len(markers) == 4
    ent = markers[0]["entities"][0]
    assert ent["id"] == "marker2" and ent["frame_id"] == "vessel2" and ent["frame_locked"]
    assert ent["lifetime"]["sec"] > 0 and ent["texts"][0]["text"] == "shield_intervention"
    # markers are strict Foxglove messages too (official JSON schema and protobuf)
    import foxglove_schemas_protobuf.SceneUpdate_pb2 as fg_scene
    import jsonschema
    from google.protobuf import json_format

    official = jsonschema.Draft202012Validator(json.loads(
        (Path(__file__).parent / "data" / "foxglove_jsonschema" / "SceneUpdate.json")
        .read_text()))
    for m in markers:
        assert not list(official.iter_errors(m))
        json_format.ParseDict(_to_proto_json(m), fg_scene.SceneUpdate(),
                              ignore_unknown_fields=False)
    res = subprocess.run([PY, "-m", "asvnav", "replay", str(path), "--json"],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["events"]["shield_intervention"]["2"] == 3


def test_safety_layer_interventions_reach_the_log_replay_and_scene(tmp_path):
    """The integrator's safety layer (a '+shield' policy) logs "shield_intervention" events
    through the hook: replay counts them per vessel like the run's own record, and each
    puts a marker on its vessel."""
    from asvnav.sim_bridge.replay import event_counts

    sc = load_scenario(SPEC)
    out = tmp_path / "shield.mcap"
    result = run_bridge(sc, BridgeOptions(run="shield", out=out, policy="apf+shield",
                                          index=450, time_limit=120))
    log = read_run(out)
    rec = episode_from_log(log)
    assert result.record["interventions"] > 0, "the scenario should make the layer act"
    assert rec["interventions"] == result.record["interventions"]
    assert [v.get("interventions", 0) for v in rec["vessels"]] == \
        [v.get("interventions", 0) for v in result.record["vessels"]]
    per = event_counts(log)["shield_intervention"]
    assert sum(per.values()) == result.record["interventions"] and "run" not in per
    _, msgs, _, _ = read_all(out)
    markers = [json.loads(m.data) for _, c, m in msgs if c.topic == R.TOPIC_SCENE_MARKERS]
    assert len(markers) == result.record["interventions"]


def test_direct_message_path_writes_the_mcap_writers_bytes(tmp_path, monkeypatch):
    """The recorder writes message records into the chunk itself (`_add_message`): the file
    is byte for byte the one mcap's own Writer.add_message produces (clock fixed)."""
    from asvnav.policies.base import make_policy
    from asvnav.sim_bridge.engine import PolicySource, run_episode

    sc = load_scenario(SPEC)
    ticks = iter(())
    monkeypatch.setattr(R.time, "time_ns", lambda: next(ticks))
    # the in-process policy's decision latency is measured with perf_counter: fixed too
    monkeypatch.setattr(R.time, "perf_counter", lambda: 1.0)
    files = []
    for direct in (True, False):
        path = tmp_path / f"direct-{direct}.mcap"
        ticks = iter(range(10**6, 10**9, 1000))
        rec = R.RunRecorder(path, sc, {"direct": "same"}, flush_every=7)
        assert rec._chunk is not None  # the direct path applies to this mcap version
        if not direct:
            rec._stats = rec._chunk = None
        rec.start({})
        run_episode(sc, PolicySource(make_policy("apf")), rec, time_limit=40)
        files.append(path.read_bytes())
    diff = next((i for i, (a, b) in enumerate(zip(*files, strict=False)) if a != b), None)
    assert len(files[0]) > 10_000 and len(files[0]) == len(files[1]) and diff is None, diff


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_a_swallowed_interrupt_still_stops_the_run_and_finishes_its_file(tmp_path):
    """A SIGINT whose KeyboardInterrupt was raised where Python swallows exceptions (a
    `__del__`) is remembered: the run stops at its next step and logs "interrupted"."""
    import gc
    import os

    from asvnav.policies.base import make_policy
    from asvnav.sim_bridge.engine import PolicySource, run_episode
    from asvnav.sim_bridge.interrupt import INTERRUPTED
    from asvnav.sim_bridge.run import sigterm_as_interrupt

    class SignalsInDel:
        def __del__(self) -> None:
            os.kill(os.getpid(), signal.SIGINT)  # its KeyboardInterrupt is "ignored"

    sc = load_scenario(SPEC)
    out = tmp_path / "swallowed.mcap"
    rec = R.RunRecorder(out, sc, {"run": "swallowed"})
    rec.start({})
    steps = []

    class Source(PolicySource):
        def decide(self, step, *args, **kw):  # type: ignore[override]
            steps.append(step)
            if step == 3:
                obj = SignalsInDel()
                del obj
                gc.collect()
            return super().decide(step, *args, **kw)

    with sigterm_as_interrupt():
        try:
            with pytest.raises(KeyboardInterrupt):
                run_episode(sc, Source(make_policy("apf")), rec)
            assert INTERRUPTED.is_set()
        finally:
            rec.close("interrupted (signal)")
    assert steps == [0, 1, 2, 3]  # stopped at the step after the swallowed interrupt
    assert not INTERRUPTED.is_set()  # forgotten on leaving: a later run is not stopped
    run = read_run(out)
    assert run.interrupted and run.episode is None
    res = run_episode(sc, PolicySource(make_policy("apf")), None)
    assert res.steps > 3


def test_run_episode_reports_every_step_to_on_step():
    """on_step gets (steps done, vessels still under way) after every step, as the progress
    bar of `sim run` draws it."""
    from asvnav.policies.base import make_policy
    from asvnav.sim_bridge.engine import PolicySource, run_episode

    sc = load_scenario("paper:obstacles:450")
    calls: list[tuple[int, int]] = []
    res = run_episode(sc, PolicySource(make_policy("apf")), None, time_limit=60,
                      on_step=lambda step, active: calls.append((step, active)))
    assert [c[0] for c in calls] == list(range(1, res.steps + 1))
    # vessels under way after step k are those that decided at step k+1
    assert [c[1] for c in calls[:-1]] == res.step_vessels[1:]
    assert calls[-1][1] == 0  # the episode ends when no vessel is under way
    assert [v["outcome"] for v in res.record["vessels"]].count("") == 0



def test_the_log_records_the_command_line_it_was_given(tmp_path):
    """The MCAP config's argv is the command given to asvnav (not the caller's own argv,
    here pytest's, when `main` runs in process)."""
    from asvnav.cli import main

    out = tmp_path / "r.mcap"
    argv = ["sim", "run", "--level", "0", "--seed", "1", "--policy", "apf", "--time-limit",
            "3", "--no-progress", "--out", str(out)]
    assert main(argv) == 0
    assert read_run(out).config["argv"] == ["asvnav", *argv]


def test_an_events_detail_is_logged_as_one_escaped_line(tmp_path, caplog):
    """A peer's event detail with line breaks and terminal escapes cannot forge log lines:
    the recorder's log line quotes it escaped, while the MCAP message keeps the text."""
    from asvnav.sim_bridge.recorder import RunRecorder

    sc = load_scenario(SPEC)
    path = tmp_path / "detail.mcap"
    rec = RunRecorder(path, sc, {})
    rec.start({})
    detail = "turned\n2026-01-01 INFO fake line\x1b[2J"
    with caplog.at_level("INFO", logger="asvnav.sim_bridge.recorder"):
        rec.event(0, "shield_intervention", 1, detail)
    rec.close("test")
    lines = [r.getMessage() for r in caplog.records if "event step 0" in r.getMessage()]
    assert len(lines) == 1 and lines[0].isprintable(), lines
    assert r"turned\n2026-01-01 INFO fake line\x1b[2J" in lines[0]
    _, msgs, _, _ = read_all(path)
    sent = [json.loads(m.data) for _, c, m in msgs if c.topic == R.TOPIC_EVENT]
    assert [e["detail"] for e in sent if e["type"] == "shield_intervention"] == [detail]
