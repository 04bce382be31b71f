"""asvnav.protocol: keys, binary obs/action messages, JSON messages, and every rejection path."""

from __future__ import annotations

import json
import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from asvnav import protocol as P
from asvnav.sim.layout import HOLD_ACTION, OBS_DIM

RUN = "trial-1.a_b"


def _obs(seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=OBS_DIM) * 10


def _action_bytes(**kw) -> bytes:
    args = dict(
        run=RUN, vessel=3, episode=2, step=17, action=7, model_id="1889834ca97ac818",
        t_obs_sent_ns=1_000, t_obs_recv_ns=2_000, decision_latency_s=1.5e-4, t_sent_ns=3_000,
    )
    args.update(kw)
    return P.encode_action(
        args.pop("run"), args.pop("vessel"), args.pop("episode"), args.pop("step"),
        args.pop("action"), args.pop("model_id"), **args,
    )


# ----------------------------------------------------------------------------- keys


def test_key_builders_spell_the_documented_key_space():
    assert P.obs_key(RUN, 3) == f"asvnav/{RUN}/vessel/3/obs"
    assert P.action_key(RUN, "3") == f"asvnav/{RUN}/vessel/3/action"
    assert P.status_key(RUN, 0) == f"asvnav/{RUN}/vessel/0/status"
    assert P.control_key(RUN, 12, "reload") == f"asvnav/{RUN}/vessel/12/control/reload"
    assert P.control_key_all(RUN, 12) == f"asvnav/{RUN}/vessel/12/control/**"
    assert P.alive_key(RUN, 1) == f"asvnav/{RUN}/vessel/1/alive"
    assert P.episode_key(RUN) == f"asvnav/{RUN}/episode"
    assert P.any_vessel_key(RUN, "action") == f"asvnav/{RUN}/vessel/*/action"
    assert P.any_vessel_key(RUN, "control") == f"asvnav/{RUN}/vessel/*/control/**"
    with pytest.raises(P.ProtocolError):
        P.any_vessel_key(RUN, "bogus")


@pytest.mark.parametrize(
    "key, expected",
    [
        ("asvnav/r/vessel/4/obs", P.KeyInfo("r", "obs", 4)),
        ("asvnav/r/vessel/4/action", P.KeyInfo("r", "action", 4)),
        ("asvnav/r/vessel/0/status", P.KeyInfo("r", "status", 0)),
        ("asvnav/r/vessel/9/alive", P.KeyInfo("r", "alive", 9)),
        ("asvnav/r/vessel/9/control/reload", P.KeyInfo("r", "control", 9, "reload")),
        ("asvnav/r/episode", P.KeyInfo("r", "episode")),
    ],
)
def test_parse_key_inverts_the_builders(key, expected):
    assert P.parse_key(key) == expected


@pytest.mark.parametrize(
    "key",
    [
        "",
        "asvnav",
        "other/r/vessel/1/obs",
        "asvnav/r/vessel/1",
        "asvnav/r/vessel/01/obs",  # leading zero
        "asvnav/r/vessel/-1/obs",
        "asvnav/r/vessel/4294967296/obs",  # > u32
        "asvnav/r/vessel/x/obs",
        "asvnav/r/vessel/1/odometry",
        "asvnav/r/vessel/1/obs/extra",
        "asvnav/r/vessel/1/control",
        "asvnav/r/vessel/1/control/**",
        "asvnav/r/vessel/1/control/Reload",
        "asvnav/r/ship/1/obs",
        "asvnav/r/episode/3",
        "asvnav/*/vessel/1/obs",
        "asvnav/bad$run/vessel/1/obs",
        "asvnav//vessel/1/obs",
    ],
)
def test_parse_key_rejects_non_asvnav_keys(key):
    with pytest.raises(P.ProtocolError):
        P.parse_key(key)


@pytest.mark.parametrize(
    "run",
    ["", "a/b", "a*", "**", "$x", "a?b", "a#b", "-lead", ".hidden", "x" * 33, "sp ace", "é", 5],
)
def test_invalid_run_ids_are_rejected(run):
    with pytest.raises(P.ProtocolError):
        P.validate_run_id(run)
    with pytest.raises(P.ProtocolError):
        P.obs_key(run, 0)


@pytest.mark.parametrize("vessel", [-1, 2**32, "1.0", "+1", "007", "", True, 1.0, None])
def test_invalid_vessel_ids_are_rejected(vessel):
    with pytest.raises(P.ProtocolError):
        P.validate_vessel_id(vessel)


def test_valid_ids_pass():
    assert P.validate_run_id("A" * 32) == "A" * 32
    assert P.validate_vessel_id("4294967295") == 2**32 - 1
    assert P.validate_vessel_id(np.int64(5)) == 5
    assert P.obs_key("r", np.uint32(7)) == "asvnav/r/vessel/7/obs"


# ------------------------------------------------------------------------ obs messages


def test_obs_round_trip_is_exact_and_fixed_size():
    obs = _obs()
    buf = P.encode_obs(RUN, 7, 3, 2**40, obs, t_sent_ns=123456789, epoch=2**64 - 1)
    assert len(buf) == P.OBS_SIZE == 384
    msg = P.decode_obs(buf)
    assert (msg.run, msg.vessel, msg.episode, msg.step, msg.t_sent_ns, msg.epoch) == (
        RUN, 7, 3, 2**40, 123456789, 2**64 - 1,
    )
    assert msg.finite
    assert msg.obs.dtype == np.float64 and msg.obs.shape == (OBS_DIM,)
    np.testing.assert_array_equal(msg.obs, obs)  # bit-exact float64


def test_obs_layout_matches_the_documented_byte_table():
    obs = np.arange(OBS_DIM, dtype=np.float64)
    buf = P.encode_obs("r", 258, 5, 6, obs, t_sent_ns=-7, epoch=0x0102030405060708)
    assert buf[0:4] == b"ASVO"
    assert buf[4] == 2 and buf[5] == 0 and buf[6:8] == b"\0\0"
    assert struct.unpack_from("<IIQQq", buf, 8) == (258, 5, 6, 0x0102030405060708, -7)
    assert buf[40:72] == b"r" + b"\0" * 31
    assert struct.unpack_from("<39d", buf, 72) == tuple(float(i) for i in range(OBS_DIM))


def test_obs_defaults_time_to_now_and_accepts_a_batch_of_one(monkeypatch):
    import itertools

    # a clock that counts (a sequence number per reading), not the wall clock, which may
    # step: the default stamp is exactly the reading taken while encoding
    clock = itertools.count(1_000)
    monkeypatch.setattr(P.time, "time_ns", lambda: next(clock))
    msg = P.decode_obs(P.encode_obs(RUN, 0, 0, 0, _obs()[None, :]))
    assert msg.t_sent_ns == 1_000 and next(clock) == 1_001
    assert P.decode_obs(P.encode_obs(RUN, 0, 0, 1, _obs(), t_sent_ns=7)).t_sent_ns == 7


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_obs_strict_rejects_lenient_flags(bad):
    obs = _obs()
    obs[20] = bad
    buf = P.encode_obs(RUN, 1, 0, 5, obs)
    with pytest.raises(P.ProtocolError, match="non-finite"):
        P.decode_obs(buf)
    msg = P.decode_obs(buf, strict=False)
    assert not msg.finite and msg.step == 5
    assert np.isfinite(msg.obs).sum() == OBS_DIM - 1


def _patched(buf: bytes, offset: int, raw: bytes) -> bytes:
    return buf[:offset] + raw + buf[offset + len(raw):]


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda b: b[:-1], "384 bytes"),
        (lambda b: b + b"\0", "384 bytes"),
        (lambda b: b"", "384 bytes"),
        (lambda b: _patched(b, 0, b"ASVA"), "magic"),
        (lambda b: _patched(b, 4, b"\x01"), "version"),  # version 1 had no epoch
        (lambda b: _patched(b, 4, b"\x03"), "version"),
        (lambda b: _patched(b, 4, b"\x00"), "version"),
        (lambda b: _patched(b, 5, b"\x01"), "flags"),
        (lambda b: _patched(b, 6, b"\x00\x01"), "reserved"),
        (lambda b: _patched(b, 40, b"\0" * 32), "run id"),
        (lambda b: _patched(b, 40, b"a/b"), "run id"),
        (lambda b: _patched(b, 40, b"ab\0c"), "NUL"),
        (lambda b: _patched(b, 40, b"\xff\xfe"), "UTF-8"),
    ],
)
def test_malformed_obs_raise_protocol_error(mutate, match):
    buf = P.encode_obs("run", 1, 0, 5, _obs())
    with pytest.raises(P.ProtocolError, match=match):
        P.decode_obs(mutate(buf), strict=False)


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(obs=np.zeros(38)),
        dict(obs=np.zeros((2, OBS_DIM))),
        dict(episode=-1),
        dict(episode=2**32),
        dict(step=-1),
        dict(step=2**64),
        dict(step=1.5),
        dict(vessel=-1),
        dict(run="x/y"),
        dict(t_sent_ns=2**63),
        dict(epoch=-1),
        dict(epoch=2**64),
        dict(epoch=True),
    ],
)
def test_encode_obs_rejects_bad_values(kwargs):
    args = dict(run=RUN, vessel=0, episode=0, step=0, obs=np.zeros(OBS_DIM))
    args.update(kwargs)
    with pytest.raises(P.ProtocolError):
        P.encode_obs(**args)


def test_decoders_accept_bytearray_and_memoryview_but_not_str():
    buf = P.encode_obs(RUN, 0, 0, 1, _obs())
    assert P.decode_obs(bytearray(buf)).step == 1
    assert P.decode_obs(memoryview(buf)).step == 1
    with pytest.raises(P.ProtocolError):
        P.decode_obs("x" * P.OBS_SIZE)  # type: ignore[arg-type]
    with pytest.raises(P.ProtocolError):
        P.decode_action(None)  # type: ignore[arg-type]


# --------------------------------------------------------------------- action messages


def test_action_round_trip():
    buf = _action_bytes(flags=P.ACTION_FLAG_NONFINITE_OBS, action=HOLD_ACTION, step=2**63,
                        epoch=12345)
    assert len(buf) == P.ACTION_SIZE == 160
    msg = P.decode_action(buf)
    assert msg == P.ActionMessage(
        RUN, 3, 2, 2**63, HOLD_ACTION, "1889834ca97ac818", 1_000, 2_000, 3_000, 1.5e-4,
        P.ACTION_FLAG_NONFINITE_OBS, 12345,
    )
    assert msg.nonfinite_obs
    assert not P.decode_action(_action_bytes()).nonfinite_obs


def test_action_layout_matches_the_documented_byte_table():
    buf = _action_bytes(model_id="m" * 64, epoch=99)
    assert buf[0:4] == b"ASVA" and buf[4] == 2 and buf[5] == 7
    assert struct.unpack_from("<HIIQQqqqd", buf, 6) == (
        0, 3, 2, 17, 99, 1000, 2000, 3000, 1.5e-4)
    assert buf[64:96].rstrip(b"\0") == RUN.encode()
    assert buf[96:160] == b"m" * 64


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda b: b[:-1], "160 bytes"),
        (lambda b: b + b"x", "160 bytes"),
        (lambda b: _patched(b, 0, b"ASVO"), "magic"),
        (lambda b: _patched(b, 4, b"\x09"), "version"),
        (lambda b: _patched(b, 5, b"\x09"), "action index"),
        (lambda b: _patched(b, 6, b"\x10\x00"), "flags"),
        (lambda b: _patched(b, 4, b"\x01"), "version"),
        (lambda b: _patched(b, 56, struct.pack("<d", math.nan)), "latency"),
        (lambda b: _patched(b, 56, struct.pack("<d", math.inf)), "latency"),
        (lambda b: _patched(b, 56, struct.pack("<d", -1.0)), "latency"),
        (lambda b: _patched(b, 64, b"*"), "run id"),
        (lambda b: _patched(b, 96, b"\xc3("), "UTF-8"),
        (lambda b: _patched(b, 96, b"a\0b"), "NUL"),
        (lambda b: _patched(b, 96, b"\x1b[2J"), "non-printable"),  # a terminal escape
        (lambda b: _patched(b, 96, b"id\n"), "non-printable"),
    ],
)
def test_malformed_actions_raise_protocol_error(mutate, match):
    with pytest.raises(P.ProtocolError, match=match):
        P.decode_action(mutate(_action_bytes()))


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(action=9),
        dict(action=-1),
        dict(model_id="x" * 65),
        dict(model_id="a\0b"),
        dict(model_id="\x1b]0;owned\x07"),
        dict(model_id="\ud800"),
        dict(epoch=2**64),
        dict(decision_latency_s=math.nan),
        dict(decision_latency_s=-1e-3),
        dict(flags=0x100),
        dict(run="bad run"),
        dict(vessel=2**32),
    ],
)
def test_encode_action_rejects_bad_values(kwargs):
    with pytest.raises(P.ProtocolError):
        _action_bytes(**kwargs)


# ----------------------------------------------------------------------- JSON messages


def test_episode_round_trip():
    buf = P.encode_episode(RUN, 4, reason="all_done", info={"success": [1, 0]}, t_sent_ns=9)
    assert json.loads(buf)["v"] == P.JSON_VERSION == 1
    assert P.decode_episode(buf) == P.EpisodeMessage(RUN, 4, 9, "all_done", {"success": [1, 0]})
    buf = P.encode_episode(RUN, 4, t_sent_ns=9, epoch=2**64 - 1)
    assert P.decode_episode(buf).epoch == 2**64 - 1


@pytest.mark.parametrize(
    "payload",
    [
        b"",
        b"\xff",
        b"[1]",
        b'{"v": 2, "type": "episode_end"}',
        b'{"type": "episode_end", "run": "r", "episode": 1, "t_sent_ns": 1}',
        b'{"v": 1, "type": "status"}',
        b'{"v": 1, "type": "episode_end", "run": "a/b", "episode": 1, "t_sent_ns": 1}',
        b'{"v": 1, "type": "episode_end", "run": "r", "episode": -1, "t_sent_ns": 1}',
        b'{"v": 1, "type": "episode_end", "run": "r", "episode": true, "t_sent_ns": 1}',
        b'{"v": 1, "type": "episode_end", "run": "r", "episode": 1, "t_sent_ns": 1.5}',
        b'{"v": 1, "type": "episode_end", "run": "r", "episode": 1, "t_sent_ns": 1, "info": 3}',
        b'{"v": 1, "type": "episode_end", "run": "r", "episode": 1, "t_sent_ns": NaN}',
        b'{"v": 1, "type": "episode_end", "run": 5, "episode": 1, "t_sent_ns": 1}',
        b'{"v": true, "type": "episode_end", "run": "r", "episode": 1, "t_sent_ns": 1}',
        b'{"v": 1.0, "type": "episode_end", "run": "r", "episode": 1, "t_sent_ns": 1}',
        b'{"v": 1, "type": "episode_end", "run": "r", "episode": 1, "t_sent_ns": 1, '
        b'"epoch": -1}',
        b'{"v": 1, "type": "episode_end", "run": "r", "episode": 1, "t_sent_ns": 1, '
        b'"epoch": 18446744073709551616}',
        b"[" * 100_000,
        b'{"v": 1, "x": "' + b"a" * (P.JSON_MAX_BYTES + 1) + b'"}',
    ],
)
def test_bad_episode_messages_raise_protocol_error(payload):
    with pytest.raises(P.ProtocolError):
        P.decode_episode(payload)


def test_encode_json_turns_non_finite_floats_into_null():
    body = json.loads(P.encode_json({"a": math.nan, "b": [math.inf, 1.0], "c": np.float32(2)}))
    assert body == {"v": 1, "a": None, "b": [None, 1.0], "c": 2.0}


def test_json_version_must_be_the_integer_1():
    assert P.decode_json(b'{"v": 1}') == {"v": 1}
    for bad in (b'{"v": true}', b'{"v": 1.0}', b'{"v": "1"}', b'{"v": [1]}', b'{}'):
        with pytest.raises(P.ProtocolError, match="version"):
            P.decode_json(bad)
    with pytest.raises(P.ProtocolError, match="longer than 10 bytes"):
        P.decode_json(b'{"v": 1, "a": 2}', max_bytes=10)


def test_json_numbers_beyond_float64_and_deep_nesting_are_refused():
    """json.loads turns 1e999 into inf (parse_constant only sees the NaN/Infinity words);
    a decoded message holds only finite numbers, and no deeper than JSON_MAX_DEPTH."""
    for big in ("1e999", "-1e999", "1.5e400", "[1e999]"):
        with pytest.raises(P.ProtocolError, match="beyond float64"):
            P.decode_json(f'{{"v": 1, "x": {big}}}'.encode())
    assert P.decode_json(b'{"v": 1, "x": 1e308, "y": 5e-324}')["x"] == 1e308

    def nested(depth: int) -> bytes:  # the object itself is depth 1
        return b'{"v": 1, "x": ' + b"[" * (depth - 1) + b"]" * (depth - 1) + b"}"

    assert P.decode_json(nested(P.JSON_MAX_DEPTH))["v"] == 1
    with pytest.raises(P.ProtocolError, match=f"nested deeper than {P.JSON_MAX_DEPTH}"):
        P.decode_json(nested(P.JSON_MAX_DEPTH + 1))
    # about 1 kB that json.loads takes, and that the recorder's json_safe walk could not
    with pytest.raises(P.ProtocolError, match="nested deeper"):
        P.decode_json(b'{"v": 1, "x": ' + b"[" * 500 + b"1" + b"]" * 500 + b"}")


def _json_text_values() -> st.SearchStrategy[str]:
    """JSON value texts, with numbers beyond float64 and nesting of any depth."""
    number = st.sampled_from(["1e999", "-1e999", "1e308", "0.5", "-0", "12345678901234567890"])
    return st.recursive(
        number | st.sampled_from(["null", "true", '"s"']),
        lambda inner: st.lists(inner, max_size=3).map(lambda xs: "[" + ",".join(xs) + "]")
        | st.lists(inner, max_size=3).map(
            lambda xs: "{" + ",".join(f'"k{i}":{x}' for i, x in enumerate(xs)) + "}"),
        max_leaves=40)


@settings(max_examples=300, deadline=None)
@given(_json_text_values(), st.integers(0, 40))
def test_fuzz_a_decoded_json_message_can_always_be_written_strictly(value, extra_depth):
    """What decode_json accepts, the recorder can write with allow_nan=False, and its
    json_safe walk does not hit the recursion limit."""
    from asvnav.sim_bridge.recorder import json_safe

    text = '{"v":1,"x":' + "[" * extra_depth + value + "]" * extra_depth + "}"
    try:
        body = P.decode_json(text.encode())
    except P.ProtocolError as exc:
        assert len(str(exc)) < 400 and "\n" not in str(exc)
        return
    assert json.loads(json.dumps(json_safe(body), allow_nan=False)) == json_safe(body)
    assert json.dumps(body, allow_nan=False)


def test_reload_request_refuses_nul_surrogates_and_long_paths_without_echoing_them():
    cases = {
        '{"v":1,"path":"a\\u0000"}': "non-printable",
        '{"v":1,"path":"\\ud800.onnx"}': "surrogate",
        '{"v":1,"path":"a\\u001b[2J"}': "non-printable",
        '{"v":true,"path":"m.onnx"}': "version",
        '{"v":1,"path":["m.onnx"]}': "non-empty string",
        '{"v":1,"path":{"x":1}}': "non-empty string",
        '{"v":1,"path":' + json.dumps("x" * (P.RELOAD_PATH_MAX_BYTES + 1)) + "}": "longer",
        '{"v":1,"path":"' + "y" * P.CONTROL_MAX_BYTES + '"}': "longer",
    }
    for payload, why in cases.items():
        with pytest.raises(P.ProtocolError, match=why) as err:
            P.decode_reload_request(payload.encode())
        assert len(str(err.value)) < 120 and "xxxx" not in str(err.value)
    assert P.decode_reload_request(b'{"v":1,"path":"' + b"p" * 4096 + b'"}') == "p" * 4096
    assert P.decode_reload_request(b'{"v":1,"path":null}') is None


def test_bridge_key_is_a_run_level_key():
    assert P.bridge_key(RUN) == f"asvnav/{RUN}/bridge"
    assert P.parse_key(P.bridge_key(RUN)) == P.KeyInfo(RUN, "bridge")
    with pytest.raises(P.ProtocolError):
        P.parse_key(f"asvnav/{RUN}/bridge/x")


def test_printable_escapes_control_characters_and_bounds_the_length():
    assert P.printable("ab c") == "ab c"
    assert P.printable("\x1b[2Jx\n\x00") == "\\x1b[2Jx\\n\\x00"
    assert P.printable("\ud800") == "\\ud800"
    assert P.printable("z" * 10_000, 50) == "z" * 47 + "..."
    assert P.printable(b"\x1b") == "b'\\x1b'"


def test_new_epochs_are_random_nonzero_64_bit():
    epochs = {P.new_epoch() for _ in range(1000)}
    assert len(epochs) == 1000 and all(0 < e < 2**64 for e in epochs)
    assert max(epochs) > 2**60  # the whole range is used


def test_obs_order_new_epochs_duplicates_stale_and_implausible_jumps():
    order = P.ObsOrder()
    t = 100.0
    assert order.admit(7, 3, 0, t) == P.NEW_EPOCH
    assert order.admit(7, 3, 1, t) == P.NEXT
    assert order.admit(7, 3, 1, t) == P.DUPLICATE
    assert order.admit(7, 3, 0, t) == P.STALE
    assert order.admit(7, 4, 2, t) == P.EPISODE_CHANGED
    assert order.admit(7, 3, 2**64 - 1, t) == P.JUMP  # the poisoning: refused, no harm
    assert order.admit(7, 3, 2, t) == P.NEXT
    assert order.admit(7, 3, 2 + P.STEP_JUMP_SLACK + 1, t) == P.JUMP
    assert order.admit(7, 3, 2 + P.STEP_JUMP_SLACK, t) == P.NEXT
    # a vessel that was paused for 10 s may see 10,000 steps more
    assert order.admit(7, 3, 66 + 10_000, t + 10.0) == P.NEXT
    assert order.last == (3, 10_066)
    # a restarted bridge (or the next episode) has a new epoch: step 0 is welcome again,
    # and so is any episode number
    assert order.admit(8, 0, 0, t) == P.NEW_EPOCH
    assert order.last == (0, 0)
    # a forged epoch is followed, and the real one is taken back at once
    assert order.admit(666, 0, 2**64 - 1, t) == P.NEW_EPOCH
    assert order.admit(8, 0, 1, t) == P.NEW_EPOCH
    assert order.epochs == 4
    order.reset()
    assert order.last is None and order.admit(8, 0, 1, t) == P.NEW_EPOCH


@settings(max_examples=400, deadline=None)
@given(st.lists(st.tuples(st.sampled_from([0, 1, 2**64 - 1]), st.integers(0, 2**32 - 1),
                          st.one_of(st.integers(0, 200), st.integers(0, 2**64 - 1)),
                          st.floats(0, 1e6)), max_size=40))
def test_fuzz_obs_order_never_raises_and_never_goes_back(seq):
    order = P.ObsOrder()
    for epoch, episode, step, now in seq:
        before = (order.epoch, order.last)
        verdict = order.admit(epoch, episode, step, now)
        assert verdict in (P.NEXT, P.NEW_EPOCH, P.DUPLICATE, P.STALE, P.JUMP,
                           P.EPISODE_CHANGED)
        if verdict == P.NEXT:
            assert before[0] == epoch and before[1] is not None and step > before[1][1]
        elif verdict == P.NEW_EPOCH:
            assert order.epoch == epoch and order.last == (episode, step)
        else:
            assert (order.epoch, order.last) == before


def test_reload_request_round_trip():
    assert P.decode_reload_request(P.encode_reload_request("/m/iqn.onnx")) == "/m/iqn.onnx"
    assert P.decode_reload_request(P.encode_reload_request()) is None
    assert P.decode_reload_request(b"") is None
    assert P.decode_reload_request(None) is None
    for bad in (b'{"v": 1, "path": 3}', b'{"v": 1, "path": ""}', b"nope"):
        with pytest.raises(P.ProtocolError):
            P.decode_reload_request(bad)


# ---------------------------------------------------------------------------- fuzzing

_valid_obs = P.encode_obs("fz", 1, 2, 3, np.linspace(-5, 5, OBS_DIM), epoch=2**63 + 5)
_valid_action = _action_bytes(epoch=2**63 + 5)


def _mutations(valid: bytes) -> st.SearchStrategy[bytes]:
    """Random bytes, random lengths, and the valid message with a few bytes flipped."""
    flips = st.lists(
        st.tuples(st.integers(0, len(valid) - 1), st.integers(0, 255)), min_size=1, max_size=8
    )

    def flip(changes: list[tuple[int, int]]) -> bytes:
        b = bytearray(valid)
        for i, v in changes:
            b[i] = v
        return bytes(b)

    return st.one_of(
        st.binary(max_size=2 * len(valid)),
        st.binary(min_size=len(valid), max_size=len(valid)),
        flips.map(flip),
    )


@settings(max_examples=400, deadline=None)
@given(_mutations(_valid_obs), st.booleans())
def test_fuzz_decode_obs_raises_only_protocol_error(buf, strict):
    try:
        msg = P.decode_obs(buf, strict=strict)
    except P.ProtocolError:
        return
    assert len(buf) == P.OBS_SIZE and msg.obs.shape == (OBS_DIM,)
    assert msg.finite == bool((np.abs(msg.obs) <= P.FLOAT32_MAX).all())  # float32 range
    assert P.encode_obs(msg.run, msg.vessel, msg.episode, msg.step, msg.obs, msg.t_sent_ns,
                        epoch=msg.epoch) == buf


@settings(max_examples=400, deadline=None)
@given(_mutations(_valid_action))
def test_fuzz_decode_action_raises_only_protocol_error(buf):
    try:
        msg = P.decode_action(buf)
    except P.ProtocolError:
        return
    assert 0 <= msg.action < 9 and math.isfinite(msg.decision_latency_s)
    again = P.encode_action(
        msg.run, msg.vessel, msg.episode, msg.step, msg.action, msg.model_id,
        t_obs_sent_ns=msg.t_obs_sent_ns, t_obs_recv_ns=msg.t_obs_recv_ns,
        decision_latency_s=msg.decision_latency_s, t_sent_ns=msg.t_sent_ns, flags=msg.flags,
        epoch=msg.epoch,
    )
    assert again == buf
    assert msg.model_id.isprintable()


def _json_values() -> st.SearchStrategy:
    scalars = st.one_of(st.none(), st.booleans(), st.integers(), st.floats(allow_nan=False),
                        st.text(max_size=20))
    return st.recursive(scalars, lambda inner: st.one_of(
        st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=8), inner, max_size=4)),
        max_leaves=6)


_MESSAGE_KEYS = ("v", "type", "run", "episode", "t_sent_ns", "reason", "info", "epoch", "path")


@st.composite
def _json_messages(draw) -> bytes:
    """JSON objects with the messages' own keys and any values (true, 1.0, nesting...)."""
    body = draw(st.dictionaries(st.sampled_from(_MESSAGE_KEYS), _json_values(), max_size=8))
    if draw(st.booleans()):
        body["v"] = 1
    if draw(st.booleans()):
        body["type"] = "episode_end"
    return json.dumps(body).encode()


@settings(max_examples=300, deadline=None)
@given(st.one_of(st.binary(max_size=300), st.text(max_size=300).map(str.encode),
                 _json_messages()))
def test_fuzz_json_decoders_raise_only_protocol_error(buf):
    for decode in (P.decode_episode, P.decode_reload_request, P.decode_json):
        try:
            out = decode(buf)
        except P.ProtocolError as exc:
            assert len(str(exc)) < 400
            continue
        if decode is P.decode_reload_request and out is not None:
            assert out.isprintable() and len(out.encode()) <= P.RELOAD_PATH_MAX_BYTES
        if decode is P.decode_episode:
            assert out.epoch is None or 0 <= out.epoch < 2**64


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=80))
def test_fuzz_parse_key_raises_only_protocol_error(key):
    try:
        info = P.parse_key(key)
    except P.ProtocolError:
        return
    assert key.startswith("asvnav/") and info.run in key
