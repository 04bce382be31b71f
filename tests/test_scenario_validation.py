"""Scenario input validation: every field checked for type, finiteness and range, size
limits, and `read_json` against hostile files (bombs, deep nesting, FIFOs, devices, corrupt
gzip, bad UTF-8). A hypothesis suite feeds the loader dicts, JSON text and raw bytes: only
ScenarioError may come out."""

from __future__ import annotations

import contextlib
import copy
import functools
import gzip
import json
import math
import os
import threading
import tracemalloc
import zlib
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from asvnav.sim import BatchSim
from asvnav.sim import files as F
from asvnav.sim import scenario as S
from asvnav.sim.files import load_scenario, load_scenarios, read_json
from asvnav.sim.scenario import (
    MAX_OBSTACLES,
    MAX_VESSELS,
    MAX_VORTICES,
    Scenario,
    ScenarioError,
    VesselParams,
    WorldParams,
    scenario_from_dict,
)


@pytest.fixture(scope="module")
def paper() -> Scenario:
    return load_scenarios("paper:obstacles")[450]  # level 4: 7 vessels, 8 obstacles, 8 vortices


@pytest.fixture(scope="module")
def own(paper: Scenario) -> dict:
    d = paper.to_asvnav_dict()
    d["vessels"][0]["params"] = S._vessel_params_dict(VesselParams())
    return d


@pytest.fixture(scope="module")
def ref(paper: Scenario) -> dict:
    return paper.to_reference_dict()


@contextlib.contextmanager
def _peak_memory() -> Iterator[list[int]]:
    """The peak of Python's allocations inside the block, in bytes (as [peak], set on exit):
    a measure of the work done that does not depend on how busy the machine is."""
    out = [0]
    tracing = tracemalloc.is_tracing()  # already on (-X tracemalloc): keep it on
    if not tracing:
        tracemalloc.start()
    tracemalloc.reset_peak()
    before = tracemalloc.get_traced_memory()[0]
    try:
        yield out
    finally:
        out[0] = tracemalloc.get_traced_memory()[1] - before
        if not tracing:
            tracemalloc.stop()


def _refused(d: dict, match: str) -> str:
    with pytest.raises(ScenarioError, match=match) as info:
        scenario_from_dict(d, source="x.json")
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith("x.json: ")
    return msg


# ------------------------------------------------------- the examples, one each


@pytest.mark.parametrize("key, value, why", [
    ("dt", "abc", "expected a number, got str"),
    ("dt", math.inf, "non-finite"),
    ("dt", 0.0, "must be at least 0.0001, got 0.0"),
    ("goal_dis", math.nan, "non-finite"),
    ("max_speed", math.inf, "non-finite"),
    ("r", -5, "must be positive, got -5.0"),
    ("n_sub", 2.5, "expected an integer"),
    ("n_sub", True, "expected a number, got bool"),
    ("n_sub", 10**6, "must be at most 100"),
    ("length", None, "expected a number"),
    ("perception_range", 1e300, "must be at most 10000"),
    ("a", [0.1, 0.2], "3 accelerations"),
    ("a", "abc", "a\\[0\\]"),
    ("w", [0.1, math.nan, 0.0], "w\\[1\\]': non-finite"),
    ("perception_angle", math.pi, "only 2 pi"),
    ("colour", "red", "unknown parameter 'colour'"),
])
def test_vessel_params_are_checked(own: dict, key: str, value, why: str) -> None:
    d = copy.deepcopy(own)
    d["vessels"][0]["params"][key] = value
    msg = _refused(d, why)
    assert "vessels[0].params" in msg


def test_a_huge_or_escaping_value_is_quoted_short_and_printable(own: dict) -> None:
    """An unknown parameter named by 10^6 characters with terminal escapes, and a flag
    given as a list of 10^5 items: one short printable line, the list never rendered
    whole (the peak allocation stays far below its full repr, about 0.6 MB)."""
    d = copy.deepcopy(own)
    d["vessels"][0]["params"]["\x1b[2J" + "k" * 10**6] = 1
    msg = _refused(d, "unknown parameter")
    assert len(msg) < 400 and msg.isprintable() and "\x1b" not in msg
    d = copy.deepcopy(own)
    d["vortices"][0]["clockwise"] = list(range(10**5))
    with _peak_memory() as peak:
        msg = _refused(d, "clockwise")
    assert len(msg) < 300 and "[0, 1, 2, 3, ...]" in msg, msg
    assert peak[0] < 200_000, peak


def test_vessel_params_that_pass_are_plain_floats(own: dict) -> None:
    d = copy.deepcopy(own)
    d["vessels"][0]["params"].update(n_sub=12.0, dt=np.float32(0.05).item(), a=[-1, 0, 1])
    vp = scenario_from_dict(d).vessels[0]
    assert type(vp.n_sub) is int and vp.n_sub == 12 and vp.a == (-1.0, 0.0, 1.0)
    assert all(type(x) is float for x in vp.a)


def test_clockwise_must_be_a_boolean(own: dict, ref: dict) -> None:
    d = copy.deepcopy(own)
    d["vortices"][0]["clockwise"] = "false"  # bool("false") is True: it used to turn cw
    _refused(d, "vortices\\[0\\].clockwise': expected true or false")
    d["vortices"][0]["clockwise"] = 0
    assert not scenario_from_dict(d).core_clockwise[0]
    r = copy.deepcopy(ref)
    r["env"]["cores"]["clockwise"][0] = 0.5
    _refused(r, "env.cores.clockwise")


@pytest.mark.parametrize("where, value, why", [
    (("vessels", 0, "start"), [1e308, 0.0], "within"),
    (("vessels", 1, "goal"), [0.0, -2e6], "entry 1: coordinates"),
    (("vessels", 0, "speed"), 10**400, "out of range"),
    (("vessels", 0, "speed"), 5000.0, "at most 1000"),
    (("vessels", 0, "heading"), 1e300, "heading"),
    (("vortices", 0, "gamma"), 1e9, "Gamma"),
    (("vortices", 0, "x"), math.inf, "non-finite"),
    (("obstacles", 0, "r"), 0.0, "positive"),
    (("world", "width"), math.inf, "non-finite"),
    (("world", "r0"), 1e-9, "world.r0"),
    (("world", "v_range"), [10.0, 5.0], "low must not exceed high"),
    (("world", "obs_r_range"), [1.0], "expected \\[low, high\\]"),
    (("world", "seed"), -1, "world.seed"),
    (("world", "seed"), "3", "world.seed"),
    (("level",), "4", "level"),
    (("level",), True, "level"),
    (("name",), "evil\x1b[2J", "control"),
    (("name",), "n" * 5000, "longer"),
    (("version",), True, "version"),
])
def test_scenario_fields_are_checked(own: dict, where: tuple, value, why: str) -> None:
    d = copy.deepcopy(own)
    target = d
    for k in where[:-1]:
        target = target[k]
    target[where[-1]] = value
    _refused(d, why)


@pytest.mark.parametrize("where, value, why", [
    (("robots", "dt", 0), math.inf, "robots\\.dt\\[0\\]': non-finite value"),
    (("robots", "dt", 1), 1e300, "robots.dt\\[1\\]"),
    (("robots", "N", 0), 2.5, "robots.N"),
    (("robots", "r", 2), -5.0, "robots.r\\[2\\]"),
    (("robots", "goal_dis", 0), None, "robots\\.goal_dis\\[0\\]': expected a number, got NoneType"),
    (("robots", "goal_dis", 1), "20", "robots\\.goal_dis\\[1\\]': expected a number, got str"),
    (("env", "v_range"), [True, 10], "env\\.v_range\\[0\\]': expected a number, got bool"),
    (("robots", "start", 1), ["43", 43.0], "robots\\.start\\[1\\]\\[0\\]': expected a number"),
    (("env", "cores", "Gamma"), ["20"], "env\\.cores\\.Gamma\\[0\\]': expected a number"),
    (("env", "cores", "clockwise"), ["1"], "env\\.cores\\.clockwise\\[0\\]': expected a number"),
    (("robots", "start", 0), [1e308, 1.0], "start"),
    (("env", "width"), 10**400, "env.width"),
    (("env", "seed"), 2.5, "env.seed"),
])
def test_reference_format_fields_are_checked(ref: dict, where: tuple, value, why: str) -> None:
    d = copy.deepcopy(ref)
    target = d
    for k in where[:-1]:
        target = target[k]
    target[where[-1]] = value
    _refused(d, why)


def test_scenario_dicts_built_in_python_may_use_tuples_and_numpy(ref: dict) -> None:
    """The number check walks tuples as lists, and takes numpy arrays and scalars: a dict
    built in Python loads as its JSON twin does."""
    d = copy.deepcopy(ref)
    d["env"]["v_range"] = tuple(d["env"]["v_range"])
    d["robots"]["start"] = [tuple(p) for p in d["robots"]["start"]]
    d["robots"]["goal"] = np.asarray(d["robots"]["goal"])
    d["robots"]["init_theta"] = [np.float64(t) for t in d["robots"]["init_theta"]]
    d["env"]["cores"]["clockwise"] = [np.bool_(c) for c in d["env"]["cores"]["clockwise"]]
    a, b = scenario_from_dict(d), scenario_from_dict(ref)
    assert np.array_equal(a.start, b.start) and np.array_equal(a.goal, b.goal)
    assert np.array_equal(a.core_clockwise, b.core_clockwise)
    d["robots"]["start"][0] = ("43", 43.0)
    _refused(d, "robots\\.start\\[0\\]\\[0\\]': expected a number, got str")


def test_size_limits(own: dict, ref: dict) -> None:
    d = copy.deepcopy(own)
    d["vessels"] = d["vessels"][:1] * (MAX_VESSELS + 1)
    _refused(d, f"the limit is {MAX_VESSELS}")
    d = copy.deepcopy(own)
    d["obstacles"] = [{"x": 1.0, "y": 1.0, "r": 1.0}] * 200_000
    with _peak_memory() as peak:
        _refused(d, "200,000 obstacles; the limit is 1,024")
    assert peak[0] < 1 << 20  # refused up front: no obstacle was built (bytes, not time)
    d = copy.deepcopy(own)
    d["vortices"] = d["vortices"][:1] * (MAX_VORTICES + 1)
    _refused(d, "vortices")
    r = copy.deepcopy(ref)
    for key in ("start", "goal"):
        r["robots"][key] = r["robots"][key][:1] * 20_000
    _refused(r, "robots\\.start': 20,000 entries; the limit is")
    r = copy.deepcopy(ref)
    r["env"]["obstacles"] = {"positions": [[1.0, 1.0]] * (MAX_OBSTACLES + 1),
                             "r": [1.0] * (MAX_OBSTACLES + 1)}
    _refused(r, "obstacles")
    with pytest.raises(ScenarioError, match="vessels; the limit"):
        Scenario(core_pos=np.zeros((0, 2)), core_clockwise=[], core_gamma=[],
                 obstacle_pos=np.zeros((0, 2)), obstacle_r=[],
                 start=np.zeros((MAX_VESSELS + 1, 2)), goal=np.ones((MAX_VESSELS + 1, 2)),
                 init_theta=np.zeros(MAX_VESSELS + 1), init_speed=np.zeros(MAX_VESSELS + 1))


def test_programmatic_scenarios_are_checked_too() -> None:
    base = dict(core_pos=np.zeros((0, 2)), core_clockwise=[], core_gamma=[],
                obstacle_pos=np.zeros((0, 2)), obstacle_r=[], start=[[1.0, 1.0]],
                goal=[[20.0, 20.0]], init_theta=[0.0], init_speed=[0.0])
    with pytest.raises(ScenarioError, match="dt"):
        Scenario(**base, vessels=[VesselParams(dt="abc")])  # type: ignore[arg-type]
    with pytest.raises(ScenarioError, match="env.width"):
        Scenario(**base, world=WorldParams(width=math.inf))
    with pytest.raises(ScenarioError, match="wrong shape or type"):
        Scenario(**{**base, "start": [["a", "b"]]})


def test_the_extreme_allowed_scenario_stays_finite() -> None:
    """Every limit at once (fast, strong currents, long steps, far starts): the states stay
    finite, so the bridge never writes `inf` into its log."""
    vp = VesselParams(dt=1.0, n_sub=100, max_speed=1e3, a=(-1e3, 0.0, 1e3),
                      w=(-1e3, 0.0, 1e3), perception_range=1e4)
    sc = Scenario(core_pos=[[0.0, 0.0], [1e6, -1e6]], core_clockwise=[True, False],
                  core_gamma=[1e4, -1e4], obstacle_pos=[[5.0, 5.0]], obstacle_r=[1e4],
                  start=[[1e6, 1e6], [-1e6, -1e6]], goal=[[-1e6, -1e6], [1e6, 1e6]],
                  init_theta=[1e4, -1e4], init_speed=[1e3, 0.0], vessels=[vp, vp],
                  world=WorldParams(r0=1e-3, width=1e6, height=1e6))
    sim = BatchSim(1, max_vessels=2, max_cores=2, max_obstacles=1, time_limit=50)
    sim.reset([sc])
    rng = np.random.default_rng(0)
    for _ in range(50):
        sim.step(rng.integers(0, 9, size=(1, sim.R)))
        assert np.all(np.isfinite(sim.pos)) and np.all(np.isfinite(sim.obs))


def test_the_paper_sets_still_load() -> None:
    for name in ("paper:obstacles", "paper:no-obstacles"):
        scs = load_scenarios(name)
        assert len(scs) == 500
        again = [scenario_from_dict(s.to_asvnav_dict()) for s in scs[::50]]
        for a, b in zip(scs[::50], again, strict=True):
            assert np.array_equal(a.start, b.start) and a.vessels == b.vessels


# ------------------------------------------------------------------------- read_json


def _write(tmp_path: Path, name: str, data: bytes) -> Path:
    p = tmp_path / name
    p.write_bytes(data)
    return p


def test_a_gzip_bomb_is_not_inflated(tmp_path: Path) -> None:
    """1 MB of gzip that would inflate to 1 GiB: refused after at most the limit."""
    # run-length deflate: the same ~1 MB as level 9, compressed about 3 times as fast
    comp = zlib.compressobj(1, zlib.DEFLATED, 31, 9, zlib.Z_RLE)
    block = b" " * (1 << 20)
    parts = [comp.compress(b"[")] + [comp.compress(block) for _ in range(1024)]
    parts += [comp.compress(b"]"), comp.flush()]
    bomb = _write(tmp_path, "bomb.json.gz", b"".join(parts))
    assert bomb.stat().st_size < 2 << 20
    with _peak_memory() as peak, pytest.raises(ScenarioError,
                                               match="decompresses to more than"):
        read_json(bomb)
    # at most the limit is inflated: measured 2.0x the limit at the peak (zlib grows its
    # output buffer as it goes), where the old code inflated all 1 GiB, then parsed it
    assert peak[0] < 3 * F.MAX_JSON_BYTES


@pytest.mark.parametrize("name, data, why", [
    ("deep.json", b"[" * 100_000 + b"]" * 100_000, "nested deeper"),
    ("deep65.json", b"[" * 65 + b"]" * 65, "nested deeper than 64"),
    ("digits.json", b"1" * 5000, "not valid JSON"),
    ("badgz.json.gz", b"\x1f\x8b\x08\x00" + b"garbage" * 10, "corrupt gzip"),
    ("crc.json.gz", gzip.compress(b"[1]")[:-8] + b"\0" * 8, "corrupt gzip"),
    ("trunc.json.gz", gzip.compress(b"[1, 2, 3]" * 100)[:-12], "corrupt gzip"),
    ("tail.json.gz", gzip.compress(b"[1]") + b"junk", "corrupt gzip"),
    ("latin.json", b'{"name": "\xff\xfe"}', "not UTF-8"),
    ("utf16.json", "[1, 2]".encode("utf-16"), "not UTF-8"),  # json.loads(bytes) took both
    ("utf32.json", '{"a": 1}'.encode("utf-32-le"), "not valid JSON"),
    ("nan.json", b"[NaN]", "NaN is not a number"),
    ("inf.json", b"[-Infinity]", "Infinity is not a number"),
    ("empty.json", b"", "not valid JSON"),
])
def test_read_json_refuses_with_a_scenario_error(tmp_path: Path, name: str, data: bytes,
                                                 why: str) -> None:
    p = _write(tmp_path, name, data)
    with pytest.raises(ScenarioError, match=why) as info:
        read_json(p)
    assert str(p) in str(info.value) and "\n" not in str(info.value)


def test_read_json_reads_multi_member_gzip_and_nesting_at_the_limit(tmp_path: Path) -> None:
    p = _write(tmp_path, "two.json.gz", gzip.compress(b"[1, ") + gzip.compress(b"2]"))
    assert read_json(p) == [1, 2]
    p = _write(tmp_path, "deep64.json", b"[" * 64 + b"]" * 64)
    assert F.json_depth(read_json(p), F.MAX_JSON_DEPTH) == 64


def test_read_json_refuses_special_and_huge_files_before_reading(tmp_path: Path) -> None:
    fifo = tmp_path / "fifo.json"
    os.mkfifo(fifo)
    result: list[BaseException | None] = []

    def load() -> None:
        try:
            read_json(fifo)
            result.append(None)
        except BaseException as exc:  # noqa: BLE001 - reported below
            result.append(exc)

    t = threading.Thread(target=load, daemon=True)
    t.start()
    t.join(10)
    if t.is_alive():  # old code: blocked in open(); unblock it before failing
        with open(fifo, "wb"):
            pass
        pytest.fail("read_json blocked on a FIFO")
    assert isinstance(result[0], ScenarioError) and "not a regular file" in str(result[0])
    with pytest.raises(ScenarioError, match="not a regular file"):
        read_json("/dev/zero")
    with pytest.raises(ScenarioError, match="directory"):
        read_json(tmp_path)
    huge = tmp_path / "huge.json"
    with open(huge, "wb") as fh:
        fh.truncate(2 << 30)  # sparse: 2 GiB of size, no disk
    with pytest.raises(ScenarioError, match="too large"):
        read_json(huge)
    with pytest.raises(ScenarioError, match="no such file"):
        read_json(tmp_path / "missing.json")
    for bad in ("a\x00b.json", "x\udcff.json:3", "x.json:²", "x.json:" + "9" * 5000,
                "paper:obstacles:" + "9" * 5000, "paper:obstacles:٣"):
        with pytest.raises(ScenarioError):
            load_scenario(bad)


# ------------------------------------------------------------------------ hypothesis

_json_scalars = st.one_of(
    st.none(), st.booleans(), st.integers(-10**30, 10**30), st.text(max_size=8),
    st.floats(allow_nan=True, allow_infinity=True),
)
_json = st.recursive(
    _json_scalars,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner,
                                                                max_size=4),
    max_leaves=20,
)


def _mutations(base: dict) -> st.SearchStrategy[dict]:
    """A valid scenario dict with one to three values anywhere in it replaced."""
    paths: list[tuple] = []

    def walk(obj, path: tuple) -> None:
        paths.append(path)
        if isinstance(obj, dict):
            for k, v in obj.items():
                walk(v, (*path, k))
        elif isinstance(obj, list):
            for i, v in enumerate(obj[:3]):
                walk(v, (*path, i))

    walk(base, ())
    paths = [p for p in paths if p]

    def apply(changes: list[tuple[tuple, object]]) -> dict:
        d = copy.deepcopy(base)
        for path, value in changes:
            target = d
            try:
                for k in path[:-1]:
                    target = target[k]
                target[path[-1]] = value
            except (KeyError, IndexError, TypeError):
                pass  # an earlier change removed the place
        return d

    special = st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 10**400, "abc",
                               "false", True, None, [], {}, [1.0], [1.0, 2.0, 3.0], -5, 2.5,
                               0, 10**6, "\x1b[2J"])
    return st.lists(st.tuples(st.sampled_from(paths), special | _json), min_size=1,
                    max_size=3).map(apply)


def _only_scenario_errors(d: object) -> None:
    try:
        sc = scenario_from_dict(d, source="fuzz")
    except ScenarioError as exc:  # one printable line (no escape), short
        assert str(exc).isprintable() and len(str(exc)) < 1200, str(exc)[:300]
        return
    # accepted: then it is within the limits and round-trips
    assert sc.n_vessels <= MAX_VESSELS and np.all(np.isfinite(sc.start))
    scenario_from_dict(sc.to_asvnav_dict())
    scenario_from_dict(sc.to_reference_dict())


FUZZ = settings(max_examples=300, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@FUZZ
@given(data=st.data())
def test_fuzz_mutated_scenarios_give_only_scenario_errors(own: dict, ref: dict, data) -> None:
    base = data.draw(st.sampled_from([own, ref]))
    _only_scenario_errors(data.draw(_mutations(base)))


@FUZZ
@given(d=_json)
def test_fuzz_arbitrary_json_gives_only_scenario_errors(d) -> None:
    _only_scenario_errors(d)
    _only_scenario_errors({"format": S.ASVNAV_FORMAT, "version": 1, "vessels": d})
    _only_scenario_errors({"env": d, "robots": d})


_SAMPLE = json.dumps(load_scenarios("paper:obstacles")[0].to_reference_dict()).encode()


@FUZZ
@given(data=st.data())
def test_fuzz_file_bytes_give_only_scenario_errors(tmp_path_factory, data) -> None:
    """Raw bytes, damaged JSON and damaged gzip of a real scenario, through the file loader."""
    kind = data.draw(st.sampled_from(["bytes", "json", "gzip"]))
    if kind == "bytes":
        raw = data.draw(st.binary(max_size=400))
    else:
        raw = _SAMPLE if kind == "json" else gzip.compress(_SAMPLE, mtime=0)
        cuts = data.draw(st.lists(st.tuples(st.integers(0, len(raw) - 1), st.binary(max_size=4)),
                                  min_size=1, max_size=4))
        for pos, junk in cuts:
            raw = raw[:pos] + junk + raw[pos + len(junk):]
        if data.draw(st.booleans()):
            raw = raw[: data.draw(st.integers(0, len(raw)))]
    p = tmp_path_factory.mktemp("fuzz") / "s.json"
    p.write_bytes(raw)
    try:
        load_scenarios(p)
    except ScenarioError as exc:
        assert str(exc).isprintable() and len(str(exc)) < 1200, str(exc)[:300]


@pytest.mark.slow
@settings(max_examples=20_000, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(data=st.data())
def test_fuzz_mutated_scenarios_long(own: dict, ref: dict, data) -> None:
    base = data.draw(st.sampled_from([own, ref]))
    _only_scenario_errors(data.draw(_mutations(base)))


# --------------------------------------------------------------------------- the CLI


@pytest.mark.parametrize("params, why", [
    ({"dt": "abc"}, "vessels[0].params.dt': expected a number"),
    ({"dt": 1e999}, "vessels[0].params.dt': non-finite"),  # json.dumps writes Infinity
    ({"n_sub": 2.5}, "vessels[0].params.n_sub': expected an integer"),
    ({"max_speed": 1e999}, "params.max_speed"),
    ({"clockwise": "false"}, "vortices[0].clockwise"),
    ({"start": [1e308, 0.0]}, "coordinates must be within"),
])
def test_evaluate_refuses_bad_scenarios_in_one_line_without_hanging(
        tmp_path: Path, own: dict, params: dict, why: str) -> None:
    """`asvnav evaluate` used to hang at 0% on dt = inf: now exit 2, one line, promptly."""
    import subprocess
    import sys

    d = copy.deepcopy(own)
    if "clockwise" in params:
        d["vortices"][0]["clockwise"] = params["clockwise"]
    elif "start" in params:
        d["vessels"][0]["start"] = params["start"]
    else:
        d["vessels"][0]["params"].update(params)
    bad = tmp_path / "bad.json"
    # json.dumps writes inf as Infinity, which read_json refuses: write it as a number that
    # overflows to inf instead, so that the scenario check itself is what refuses it
    bad.write_text(json.dumps(d).replace("Infinity", "1e999"))
    proc = subprocess.run(
        [sys.executable, "-m", "asvnav", "evaluate", "--scenarios", str(bad), "--policy", "apf",
         "--workers", "1", "--out", str(tmp_path / "r.json")],
        capture_output=True, text=True, timeout=120)
    err = proc.stderr.strip()
    assert proc.returncode == 2 and why in err and "Traceback" not in err, err
    assert len(err.splitlines()) == 1
    assert not (tmp_path / "r.json").exists()


@functools.cache
def _small_scenario() -> S.Scenario:
    return load_scenario("paper:obstacles:2")


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=30) | st.sampled_from(["x:²", "x:" + "9" * 30, "x:4294967296",
                                               "x:4294967295", "x:٣", "x:-1", ":7", "x:"]))
def test_fuzz_any_scenario_name_gives_an_episode_key(name):
    """A scenario file's name is free text: its ":N" is the episode key only when N is an
    episode number (ASCII digits, a u32); else the position decides. It once raised
    ValueError ("x:²") or OverflowError ("x:" + 30 nines) inside `asvnav evaluate`."""
    from asvnav.policies.evaluate import MAX_EPISODE_KEY, scenario_key

    sc = copy.copy(_small_scenario())
    sc.name = name
    key = scenario_key(sc, 5)
    tail = name.rpartition(":")[2]
    if ":" in name and tail.isascii() and tail.isdigit() and int(tail) <= MAX_EPISODE_KEY:
        assert key == int(tail)
    else:
        assert key == 5


def test_a_hostile_scenario_name_evaluates(tmp_path):
    """End to end: names that broke the episode keys load, and evaluate runs on them."""
    from asvnav.policies.base import make_policy
    from asvnav.policies.evaluate import rollout

    base = _small_scenario().to_asvnav_dict()
    scs = []
    for name in ("x:²", "x:" + "9" * 30):
        path = tmp_path / f"s{len(scs)}.json"
        path.write_text(json.dumps({**base, "name": name}))
        scs.append(load_scenario(str(path)))
    records = rollout(scs, make_policy("apf"), time_limit=5)
    assert [r["vessels"] != [] for r in records] == [True, True]


def test_save_never_writes_a_file_that_load_refuses(tmp_path, monkeypatch):
    """`save_scenarios` (and `sim generate --count`) refuses to write more than the readers
    take (here with the limits scaled down: 5 scenarios of ~1.5 kB against 4 kB)."""
    scs = load_scenarios("paper:obstacles")[:5]
    monkeypatch.setattr(F, "MAX_JSON_BYTES", 4000)
    for name in ("many.json", "many.json.gz"):
        with pytest.raises(ScenarioError, match="write fewer per file"):
            F.save_scenarios(tmp_path / name, scs)
        assert not (tmp_path / name).exists()
    F.save_scenarios(tmp_path / "one.json", scs[0])
    assert F.load_scenario(str(tmp_path / "one.json")).n_vessels == scs[0].n_vessels
