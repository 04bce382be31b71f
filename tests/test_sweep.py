"""Sweeps and the Ray executor, fast part: seed ranges, sweep files (and fuzzing them), the
evaluation's executor seam, a local sweep end to end, no ray import on the plain paths,
and one local Ray instance (in this process) for the Ray executor's results and errors.

The multi-node Ray cluster tests (faults included) are in tests/test_cluster_ray.py (slow).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from asvnav.cli import main as cli_main
from asvnav.errors import UserError
from asvnav.policies.evaluate import PolicySpec, evaluate, process_map
from asvnav.sim.files import load_scenarios
from asvnav.training.sweep import load_sweep, parse_seeds, parse_sweep, results_table
from tests.ray_units import LedgerThatKills, exit_at_once, times_ten, times_ten_once_killed

TINY = {"schedule": "1x0x0", "total_steps": 1200, "n_envs": 8, "learning_starts": 300,
        "eval_every": 600, "eval_per_stage": 2, "buffer_size": 10000, "log_every": 300,
        "time_limit": 150, "eval_time_limit": 150, "target_update_freq": 300}


def _toml(d: dict) -> str:
    return "\n".join(f"{k} = {json.dumps(v)}" for k, v in d.items())


# ------------------------------------------------------------------ seeds


def test_parse_seeds_ranges_and_lists() -> None:
    assert parse_seeds(["1-5"]) == [1, 2, 3, 4, 5]
    assert parse_seeds(["3", "7-8", 10]) == [3, 7, 8, 10]
    assert parse_seeds(["0"]) == [0]
    for bad in (["5-1"], ["a"], ["1-"], ["-3"], ["1-3", "2"], [True], [], ["1.5"],
                [f"0-{10**6}"]):
        with pytest.raises(UserError):
            parse_seeds(bad)


def test_train_seeds_argument_takes_ranges(tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        cli_main(["train", "--seeds", "3-1", "--out", str(tmp_path)])
    assert "not a range of seeds" in capsys.readouterr().err
    assert cli_main(["train", "--seeds", "1-2", "2", "--out", str(tmp_path)]) == 2
    assert "duplicates" in capsys.readouterr().err
    assert cli_main(["train", "--resume", str(tmp_path), "--ray", "local"]) == 2
    assert "--ray cannot be used with --resume" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exited:
        cli_main(["train", "--ray", "not an address", "--out", str(tmp_path)])
    assert exited.value.code == 2
    assert "expected local, auto, HOST:PORT or ray://HOST:PORT, got 'not an address'" in \
        capsys.readouterr().err


# ------------------------------------------------------------------ sweep files


def test_sweep_grid_and_list(tmp_path: Path) -> None:
    text = f"""
name = "risk"
out = "{tmp_path / 'out'}"
seeds = "1-3"
[base]
{_toml(TINY)}
[grid]
algo = ["iqn", "dqn"]
cvar = [1.0, 0.5]
[[configs]]
name = "long"
total_steps = 2400
seeds = [7]
"""
    sw = parse_sweep(text)
    assert list(sw.configs) == ["algo=iqn,cvar=1", "algo=iqn,cvar=0.5", "algo=dqn,cvar=1",
                                "algo=dqn,cvar=0.5", "long"]
    assert sw.configs["algo=dqn,cvar=0.5"]["algo"] == "dqn"
    assert sw.configs["algo=dqn,cvar=0.5"]["cvar"] == 0.5
    assert sw.configs["long"]["total_steps"] == 2400 and sw.configs["long"]["algo"] == "iqn"
    assert sw.seeds["long"] == [7] and sw.seeds["algo=iqn,cvar=1"] == [1, 2, 3]
    jobs = sw.jobs()
    assert len(jobs) == 4 * 3 + 1
    assert {j.config["seed"] for j in jobs} == {1, 2, 3, 7}
    assert jobs[-1].run_dir == str(tmp_path / "out" / "long" / "seed-7")
    # the file: default name from the stem, default out sweeps/<name>
    f = tmp_path / "my sweep.toml"
    f.write_text('seeds = [1]\n[base]\nalgo = "dqn"\n')
    sw2 = load_sweep(f)
    assert sw2.name == "my_sweep" and sw2.out == Path("sweeps/my_sweep")
    # any name without control characters is a folder: a no-break or an ideographic space,
    # an emoji sequence (a tab or a newline is a control character)
    odd = "runs/a b\xa0c\u3000d\U0001f468\u200d\U0001f469"
    text = f"seeds = [1]\nout = {json.dumps(odd, ensure_ascii=False)}"
    assert parse_sweep(text, "f.toml").out == Path(odd)
    assert list(sw2.configs) == ["base"]


@pytest.mark.parametrize("text,needle", [
    ("seeds = [1]\n[base]\nseed = 3", "`seeds`, not `seed`"),
    ("seeds = [1]\n[base]\nbogus = 3", "unknown training setting 'bogus'"),
    ("seeds = [1]\n[base]\ntotal_steps = 'many'", "total_steps should be int"),
    ("seeds = [1]\n[base]\nalgo = 'ppo'", "algo"),
    ("seeds = [1]\n[grid]\nalgo = []", "non-empty list"),
    ("seeds = [1]\n[grid]\nalgo = 'iqn'", "non-empty list"),
    ("[base]\nalgo = 'iqn'", "has no seeds"),
    ("seeds = '1-2'\nextra = 1", "unknown key"),
    ("seeds = [1, 1]", "duplicates"),
    ("seeds = [1]\nname = '../x'", "name must be"),
    ("seeds = [1]\nout = \"a\\nb\"", "out must be a directory path, got 'a\\nb'"),
    ("seeds = [1]\nout = \"a\\u001b[2J\"", "out must be a directory path, got 'a\\x1b[2J'"),
    ("seeds = [1]\n\"a\\u001b[2J\" = 1", "unknown key(s) a\\x1b[2J (expected"),
    ("seeds = [1]\n[[configs]]\nname = 'a/b'", "not file-name-safe"),
    ("seeds = [1]\n[[configs]]\nname = 'a'\n[[configs]]\nname = 'a'", "two configurations"),
    *[(f"seeds = [1]\n[[configs]]\nname = '{n}'", f"configuration name '{n}' is taken by the "
       "sweep's own output (results.json, results.md, sweep.json, curves)")
      for n in ("results.json", "Results.MD", "sweep.json", "curves")],
    ("seeds = [1\n", "not valid TOML"),
    ("seeds = [1]\n[grid]\n" + "\n".join(f"lr{i} = [1,2,3,4,5,6,7,8,9,10]" for i in range(5)),
     "at most"),
])
def test_sweep_file_errors(text: str, needle: str) -> None:
    with pytest.raises(UserError, match=None) as info:
        parse_sweep(text, "f.toml")
    assert needle in str(info.value), str(info.value)


def test_a_sweep_of_too_many_seed_runs_is_refused_before_they_are_expanded() -> None:
    """[[configs]] entries with seeds of their own are counted as they are read: a file of
    100 entries of 10,000 seeds each (3 KB; 1 MiB holds 60,000) is one line, and no more
    than two entries' seeds are ever held (all of them: a million ints, about 36 MB)."""
    import tracemalloc

    text = 'seeds = "0-9999"\n' + '[[configs]]\nseeds = "0-9999"\n' * 100
    tracemalloc.start()
    try:
        with pytest.raises(UserError) as info:
            parse_sweep(text, "f.toml")
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 4 << 20, peak
    assert str(info.value) == ("f.toml: more than 10000 seed runs (configurations times "
                               "seeds)")
    # the limit itself still holds: 10,000 runs in two entries are a sweep
    ok = parse_sweep('[[configs]]\nseeds = "0-4999"\n[[configs]]\nseeds = "1-5000"\n')
    assert sum(len(v) for v in ok.seeds.values()) == 10_000
    with pytest.raises(UserError, match="more than 10000 seed runs"):
        parse_sweep('seeds = "0-4999"\n[grid]\ncvar = [1.0, 0.5, 0.25]\n')
    with pytest.raises(UserError, match="more than 10000 configurations"):
        parse_sweep('seeds = [1]\n[grid]\ncvar = [' + "1.0, " * 5000 + ']\n'
                    + "[[configs]]\n" * 5001)


def test_sweep_file_not_a_regular_file(tmp_path: Path) -> None:
    with pytest.raises(UserError, match="no such sweep file"):
        load_sweep(tmp_path / "missing.toml")
    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)
    with pytest.raises(UserError, match="not a regular file"):
        load_sweep(fifo)  # would block forever if it were opened
    big = tmp_path / "big.toml"
    big.write_bytes(b"#" * (2 << 20))
    with pytest.raises(UserError, match="larger than"):
        load_sweep(big)
    binary = tmp_path / "bin.toml"
    binary.write_bytes(b"seeds = [1]\n\xff\xfe")
    with pytest.raises(UserError, match="UTF-8"):
        load_sweep(binary)


_values = st.recursive(
    st.none() | st.booleans() | st.integers(-10**12, 10**12) | st.floats(allow_nan=True)
    | st.text(max_size=12) | st.sampled_from([10**400, -10**400, 2**63]),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner,
                                                                max_size=4),
    max_leaves=12)
_keys = st.sampled_from(["name", "out", "seeds", "base", "grid", "configs", "algo", "seed",
                         "total_steps", "cvar", "x"])


def _to_toml_value(v: object) -> str:
    if v is None:
        return '""'
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if v != v else ("inf" if v == float("inf") else
                                     "-inf" if v == float("-inf") else repr(v))
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_to_toml_value(x) for x in v) + "]"
    assert isinstance(v, dict)
    return "{" + ", ".join(f"{json.dumps(k)} = {_to_toml_value(x)}" for k, x in v.items()) + "}"


@settings(max_examples=300, deadline=None)
@given(st.dictionaries(_keys, _values, max_size=6))
def test_fuzz_sweep_structures(doc: dict) -> None:
    text = "\n".join(f"{k} = {_to_toml_value(v)}" for k, v in doc.items())
    try:
        parse_sweep(text)
    except UserError:
        pass


#: Typed settings of [base] and [grid] (a random key is almost never one of them).
_FIELDS = st.sampled_from(["learning_rate", "gamma", "total_steps", "n_envs", "batch_size",
                           "algo", "cvar", "time_limit", "buffer_size"])


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(["base", "grid"]), st.dictionaries(_FIELDS, _values, max_size=3))
def test_fuzz_sweep_settings(table: str, values: dict) -> None:
    """[base]/[grid] with the real settings' names and any values (grid values in lists)."""
    body = "\n".join(f"{k} = {_to_toml_value([v] if table == 'grid' else v)}"
                     for k, v in values.items())
    try:
        parse_sweep(f"[{table}]\n{body}")
    except UserError:
        pass


@pytest.mark.parametrize("text", [
    "x = " + "9" * 5000,  # tomllib's int() past Python's 4300 digits: a plain ValueError
    "[base]\nlearning_rate = 1" + "0" * 400,  # an int for a float setting, past float64
    "x = " + "[" * 3000 + "]" * 3000,
])
def test_sweep_numbers_past_the_parsers_are_user_errors(text: str) -> None:
    with pytest.raises(UserError):
        parse_sweep(text)


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=300))
def test_fuzz_sweep_text(text: str) -> None:
    try:
        parse_sweep(text)
    except UserError:
        pass


@settings(max_examples=300, deadline=None)
@given(st.lists(st.one_of(st.text(max_size=12), st.integers(-5, 10**11), st.booleans(),
                          st.none(), st.floats()), max_size=5))
def test_fuzz_seeds(items: list) -> None:
    try:
        seeds = parse_seeds(items)
    except UserError:
        return
    assert len(seeds) == len(set(seeds)) and all(0 <= s < 2**31 for s in seeds)


# ------------------------------------------------- a seed's damaged files, at a restart

#: Lines a crash, a full disk or another program may leave in a metrics.jsonl.
_METRIC_LINES = st.sampled_from([
    '{"event": "task", "sweep_id": "s1", "pid": 3}', '{"event": "task", "sweep_id": "s2"}',
    '{"event": "task", "sweep_id": "s1"', '{"step": 300, "train/loss": 1.0}', "[1, 2]",
    '"task"', "null", "[" * 5000, '{"event": "task", "sweep_id": ["s1"]}',
    '{"event": "task", "sweep_id": "s1", "ray_attempt": 1' + "0" * 30 + "}",
    '{"step": 1e999}', '{"event": "eval", "step": 600}', "\x00\x01",
    '{"event": "task", "sweep_id": "s1", "x": "\ud800"}',
]) | st.text(max_size=20)


def _task_lines_of(text: str) -> list[dict]:
    """The oracle: the lines of `text` that are JSON objects with event "task"."""
    out = []
    for line in text.splitlines():
        try:
            row = json.loads(line)
        except (ValueError, RecursionError):
            continue
        if isinstance(row, dict) and row.get("event") == "task":
            out.append(row)
    return out


@settings(max_examples=80, deadline=None)
@given(lines=st.lists(_METRIC_LINES, max_size=8), raw=st.binary(max_size=12))
def test_fuzz_a_seed_restarting_over_a_damaged_metrics_file(tmp_path_factory, lines,
                                                            raw) -> None:
    """A seed that died before its first checkpoint starts over: of any metrics.jsonl, only
    its task lines are kept, and the next start is numbered among this sweep's."""
    from asvnav.training import config as C
    from asvnav.training.sweep import SeedJob, _prepare, _record_task

    run = tmp_path_factory.mktemp("seed")
    cfg = C.from_dict({**TINY, "seed": 0})
    C.save_json(cfg, run / "config.json")
    text = "\n".join(lines).encode("utf-8", "surrogatepass") + b"\n" + raw
    (run / "metrics.jsonl").write_bytes(text)
    want = _task_lines_of(text.decode("utf-8", errors="replace"))
    job = SeedJob(name="", seed=0, config=C.to_dict(cfg), run_dir=str(run), sweep_id="s1")
    assert _prepare(job, cfg) == (False, 0)  # no checkpoint: start over
    assert not (run / "config.json").exists()
    kept = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert kept == want
    attempt = _record_task(job, 0, False)
    assert attempt == 1 + sum(r.get("sweep_id") == "s1" for r in want)
    assert json.loads((run / "metrics.jsonl").read_text().splitlines()[-1])["attempt"] == \
        attempt


def test_a_restart_and_a_resume_over_a_known_damaged_file(tmp_path) -> None:
    """The fuzz tests' oracles, pinned by hand on one file."""
    from asvnav.training import config as C
    from asvnav.training.sweep import SeedJob, _prepare
    from asvnav.training.trainer import _truncate_metrics

    lines = ['{"event": "task", "sweep_id": "s1"}', '{"step": 300, "eval/x": 1}',
             '{"event": "task", "sweep_id": "s2", "step": 600}', '{"event": "tas', "[1]",
             '{"step": 900}', '{"step": true}', '{"event": "eval", "step": 0}', "\x00"]
    text = "\n".join(lines) + "\n"
    path = tmp_path / "metrics.jsonl"
    path.write_text(text)
    _truncate_metrics(path, 600)
    assert path.read_text().splitlines() == [lines[0], lines[1], lines[2], lines[7]]
    run = tmp_path / "seed"
    run.mkdir()
    cfg = C.from_dict({**TINY, "seed": 0})
    C.save_json(cfg, run / "config.json")
    (run / "metrics.jsonl").write_text(text)
    job = SeedJob(name="", seed=0, config=C.to_dict(cfg), run_dir=str(run))
    assert _prepare(job, cfg) == (False, 0)
    assert [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()] == [
        {"event": "task", "sweep_id": "s1"}, {"event": "task", "sweep_id": "s2", "step": 600}]


def test_a_seed_with_a_fifo_for_its_files_is_a_user_error(tmp_path) -> None:
    """A FIFO in place of a seed's config.json or metrics.jsonl is refused at once (an
    open() of it would block the worker for ever)."""
    from asvnav.training import config as C
    from asvnav.training.sweep import SeedJob, _prepare, _record_task

    cfg = C.from_dict({**TINY, "seed": 0})
    job = SeedJob(name="", seed=0, config=C.to_dict(cfg), run_dir=str(tmp_path))
    os.mkfifo(tmp_path / "config.json")
    with pytest.raises(UserError, match="config.json: not a regular file"):
        _prepare(job, cfg)
    os.unlink(tmp_path / "config.json")
    os.mkfifo(tmp_path / "metrics.jsonl")
    with pytest.raises(UserError, match="metrics.jsonl: not a regular file"):
        _record_task(job, 0, False)


def test_a_seed_never_writes_through_a_symlink(tmp_path: Path) -> None:
    """A symlink in place of a seed's metrics.jsonl (at its start or its restart), of the
    driver's mark, of a gathered file or of checkpoints/ is refused or replaced, never
    written through: the file it points at is unchanged."""
    from asvnav.training import config as C
    from asvnav.training.sweep import MARKER, SeedJob, _gather, _mark, _prepare, _record_task

    outside = tmp_path / "outside"
    outside.write_text("keep\n")
    cfg = C.from_dict({**TINY, "seed": 0})
    run = tmp_path / "run"
    run.mkdir()
    job = SeedJob(name="", seed=0, config=C.to_dict(cfg), run_dir=str(run), sweep_id="s1")
    (run / "metrics.jsonl").symlink_to(outside)
    with pytest.raises(UserError) as info:
        _record_task(job, 0, False)
    assert str(info.value) == f"{run / 'metrics.jsonl'}: cannot open: is a symlink (never " \
        "followed)"
    C.save_json(cfg, run / "config.json")  # a run that died before its first checkpoint
    with pytest.raises(UserError) as info:
        _prepare(job, cfg)
    assert str(info.value) == (f"{run / 'metrics.jsonl'}: is a symlink; a run's metrics "
                               "file must be a regular file")
    assert (run / "config.json").is_file()  # refused before anything was removed
    (run / MARKER).symlink_to(outside)
    _mark(run, "s1")
    assert not (run / MARKER).is_symlink() and (run / MARKER).read_text() == "s1\n"
    (run / "checkpoints").mkdir()
    (run / "checkpoints" / "latest.pt").symlink_to(outside)
    (run / "checkpoints" / "latest.pt.tmp").symlink_to(outside)
    _gather(job, {"files": {"checkpoints/latest.pt": b"sent back"}})
    assert (run / "checkpoints" / "latest.pt").read_bytes() == b"sent back"
    assert not (run / "checkpoints" / "latest.pt").is_symlink()
    (run / "checkpoints" / "latest.pt").unlink()
    (run / "checkpoints").rename(tmp_path / "elsewhere")
    (run / "checkpoints").symlink_to(tmp_path / "elsewhere")
    with pytest.raises(UserError, match="checkpoints: is a symlink; a run's checkpoints"):
        _gather(job, {"files": {"checkpoints/latest.pt": b"sent back"}})
    assert not (tmp_path / "elsewhere" / "latest.pt").exists()
    assert outside.read_text() == "keep\n"


@settings(max_examples=60, deadline=None)
@given(lines=st.lists(_METRIC_LINES | st.builds(
    lambda s: json.dumps({"step": s, "eval/success_rate": 0.5}),
    st.one_of(st.integers(-10, 3000), st.floats(allow_nan=True), st.booleans()))),
    step=st.integers(0, 2000))
def test_fuzz_resume_truncates_any_metrics_file(tmp_path_factory, lines, step) -> None:
    """A resume from `step` keeps exactly the metrics lines that are JSON objects logged at
    or before it (a line without a step counts as step 0), whatever else the file holds."""
    from asvnav.training.trainer import _truncate_metrics

    path = tmp_path_factory.mktemp("resume") / "metrics.jsonl"
    path.write_bytes("\n".join(lines).encode("utf-8", "surrogatepass"))
    want = []
    for line in path.read_bytes().decode("utf-8", errors="replace").splitlines():
        try:
            row = json.loads(line)
        except (ValueError, RecursionError):
            continue
        if not isinstance(row, dict):
            continue
        at = row.get("step", 0)
        if type(at) in (int, float) and at <= step:  # NaN is never <= step
            want.append(row)
    _truncate_metrics(path, step)
    got = [json.loads(x) for x in path.read_text().splitlines()]
    assert got == want


#: Records a damaged or hostile metrics.jsonl may hold: the keys the results and the
#: progress read, with values of any type (null, text, NaN, inf, huge ints, nested).
_RECORDS = st.dictionaries(
    st.sampled_from(["step", "eval/success_rate", "eval/mean_return", "event", "retry",
                     "charts/steps_per_s"]),
    _values | st.sampled_from(["done", "task", float("inf"), float("-inf"), 1e308, -1e308,
                               0.5, 300, 2**62, -1]), max_size=6)


def _json_line(record: dict) -> str:
    try:
        return json.dumps(record)  # NaN and inf as Python writes them (NaN, Infinity)
    except ValueError:  # an integer past Python's digit limit for str()
        return "{}"


@settings(max_examples=150, deadline=None)
@given(records=st.lists(_RECORDS, max_size=8))
def test_fuzz_results_and_progress_over_hostile_metrics(tmp_path_factory, records) -> None:
    """The table (results.json, results.md), a run's summary, its state at a restart and
    the progress bars over any metrics records: clean output (finite numbers or None,
    JSON without NaN) or a UserError, never a TypeError or a ValueError."""
    from asvnav.training.sweep import (
        Sweep,
        _Progress,
        _Tail,
        format_markdown,
        seed_state,
        summary_from_metrics,
    )

    out = tmp_path_factory.mktemp("hostile")
    sweep = Sweep("h", out, configs={"c": {**TINY}}, seeds={"c": [1, 2]})
    for s in (1, 2):
        run = out / "c" / f"seed-{s}"
        run.mkdir(parents=True)
        (run / "metrics.jsonl").write_text("".join(_json_line(r) + "\n" for r in records))
    summary = summary_from_metrics(out / "c" / "seed-1")
    for key in ("eval_success_rate", "eval_mean_return", "best_success_rate"):
        v = summary[key]
        assert v is None or (type(v) is float and v == v and abs(v) != float("inf"))
    assert type(summary["step"]) is int and summary["step"] >= 0
    table = results_table(sweep)
    json.dumps(table, allow_nan=False)
    assert format_markdown(sweep, table).startswith("# sweep h")
    step, done = seed_state(out / "c" / "seed-1", 600)
    assert type(step) is int and isinstance(done, bool)
    jobs = sweep.jobs()
    view = _Progress(jobs, enabled=False)
    try:
        info = _Tail(out / "c" / "seed-1" / "metrics.jsonl", 600).poll()
        view.update({jobs[0].label: info} if info is not None else {})
        for record in records:  # a board (a Ray actor) that sends anything
            view.update({jobs[1].label: {"step": record.get("step"),
                                         "eval": record.get("eval/success_rate")}})
            view.update({jobs[1].label: record})
        view.finished(jobs[0], {**summary, "attempt": records[0].get("retry")
                                if records else 1})
    finally:
        view.close()


def test_a_table_over_mixed_evaluation_values(tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    """Pinned by hand: null next to 0.5 (max() of them was a TypeError), text for a
    success rate in the progress bar (format() was a ValueError), NaN and a huge int."""
    from asvnav.training.sweep import Sweep, _Progress, summary_from_metrics, write_results

    out = tmp_path / "out"
    run = out / "c" / "seed-1"
    run.mkdir(parents=True)
    (run / "metrics.jsonl").write_text(
        '{"step": 300, "eval/success_rate": null, "eval/mean_return": NaN}\n'
        '{"step": 600, "eval/success_rate": 0.5, "eval/mean_return": ' + "9" * 400 + '}\n'
        '{"step": "900", "eval/success_rate": 0.25, "eval/mean_return": -3}\n')
    got = summary_from_metrics(run)
    assert (got["step"], got["eval_success_rate"], got["best_success_rate"],
            got["eval_mean_return"], got["ignored"]) == (600, 0.25, 0.5, -3.0, 4)
    sweep = Sweep("h", out, configs={"c": {**TINY}}, seeds={"c": [1]})
    notes: list[str] = []
    table = write_results(sweep, plots=False, note=notes.append)
    assert notes == [f"{run / 'metrics.jsonl'}: 4 value(s) that are not finite numbers (or "
                     "not steps) ignored"]
    assert table["c"]["best_success_rate"]["mean"] == 0.5
    assert json.loads((out / "results.json").read_text())["configs"]["c"]["steps"] == {
        "n": 1, "mean": 600, "sd": 0, "min": 600, "max": 600}
    view = _Progress(sweep.jobs(), enabled=False)
    view.update({"c/seed-1": {"step": 300, "eval": "0.5"}})
    view.update({"c/seed-1": {"step": 300, "eval": {"x": 1}}})
    view.close()


# ------------------------------------------------------------------ the executor seam


def _reversed_map(fn, jobs, on_done=None):  # noqa: ANN001, ANN202 (a test executor)
    """Run the jobs last first: the results must still come back in job order."""
    out = [None] * len(jobs)
    for k in reversed(range(len(jobs))):
        out[k] = fn(jobs[k])
        if on_done:
            on_done(k)
    return out


def test_evaluate_results_do_not_depend_on_the_executor() -> None:
    scenarios = load_scenarios("paper:obstacles")[:50]
    spec = PolicySpec("apf")
    base = evaluate(scenarios, spec, seed=3, workers=1, keep_trajectories=False)
    done: list[int] = []
    other = evaluate(scenarios, spec, seed=3, keep_trajectories=False,
                     executor=_reversed_map, progress=done.append)
    assert other == base
    assert sorted(done) == [10, 20, 20]  # progress in episodes per finished chunk
    assert [r["index"] for r in base] == list(range(50))


def test_process_map_order_and_errors() -> None:
    assert process_map(abs, [-3, 2, -1], workers=1) == [3, 2, 1]
    assert process_map(abs, [-3, 2, -1, 5], workers=2) == [3, 2, 1, 5]
    with pytest.raises(TypeError):
        process_map(abs, ["x", 1], workers=2)


# ------------------------------------------------------------------ a local sweep


def _write_sweep(path: Path, out: Path, seeds: str = "1-2", **extra: object) -> Path:
    base = {**TINY, **extra}
    path.write_text(f'name = "tiny"\nout = "{out}"\nseeds = "{seeds}"\n[base]\n{_toml(base)}\n'
                    '[grid]\nalgo = ["iqn", "dqn"]\n')
    return path


def test_local_sweep_table_curves_and_rerun(tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    f = _write_sweep(tmp_path / "s.toml", out, seeds="1")
    # two processes: this one shows a bar per seed (steps, eval, time left) and overall
    assert cli_main(["sweep", str(f), "--procs", "2", "--until", "600"]) == 0
    got = capsys.readouterr()
    for name in ("algo=iqn", "algo=dqn"):
        assert f"{name}/seed-1: step 600, stopped, last eval success 0." in got.out
        bars = [x for x in got.err.replace("\r", "\n").splitlines()
                if x.startswith(f"{name}/seed-1:")]
        assert any("600/600" in x and "eval=0." in x for x in bars), bars[-3:]
    assert any("2 seeds:" in x and "1.20k/1.20k" in x and "done=2/2" in x
               for x in got.err.replace("\r", "\n").splitlines()), got.err[-500:]
    # --report-only on the stopped sweep trains nothing: no task line, no checkpoint moves
    stopped = {n: (out / n / "seed-1" / "metrics.jsonl").read_bytes()
               for n in ("algo=iqn", "algo=dqn")}
    assert cli_main(["sweep", str(f), "--report-only", "--no-progress", "--no-plots"]) == 0
    assert "resuming" not in capsys.readouterr().out
    for name, before in stopped.items():
        assert (out / name / "seed-1" / "metrics.jsonl").read_bytes() == before
    assert results_table(load_sweep(f))["algo=iqn"]["steps"]["mean"] == 600
    # stopped at 600 of 1200 steps: a second run resumes both seeds and finishes them
    assert cli_main(["sweep", str(f), "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "resuming from its last checkpoint" in text
    sweep = load_sweep(f)
    table = results_table(sweep)
    for name in ("algo=iqn", "algo=dqn"):
        run = out / name / "seed-1"
        assert (run / "config.json").is_file() and (run / "checkpoints/latest.pt").is_file()
        cfg = json.loads((run / "config.json").read_text())
        assert cfg["algo"] == name.split("=")[1] and cfg["seed"] == 1
        rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
        tasks = [r for r in rows if r.get("event") == "task"]
        assert [t["resume_from"] for t in tasks] == [None, 600]
        assert all(t["attempt"] == 1 and not t["retry"] for t in tasks)  # two invocations
        evals = [r["step"] for r in rows if "eval/success_rate" in r]
        assert evals == [600, 1200]  # each evaluation once: none lost, none repeated
        assert table[name]["finished"] == 1 and table[name]["steps"]["mean"] == 1200
        assert (out / "curves" / f"{name}.png").stat().st_size > 1000
    md = (out / "results.md").read_text()
    assert "| algo=iqn | 1 (1) | 1,200 ± 0 |" in md
    # a third run trains nothing
    assert cli_main(["sweep", str(f), "--no-progress", "--no-plots"]) == 0
    assert capsys.readouterr().out.count("finished earlier") == 2
    # --report-only rewrites the table and the curves from the run directories alone
    metrics = {n: (out / n / "seed-1" / "metrics.jsonl").read_bytes()
               for n in ("algo=iqn", "algo=dqn")}
    results = json.loads((out / "results.json").read_text())
    (out / "results.md").unlink()
    (out / "results.json").unlink()
    for png in (out / "curves").iterdir():
        png.unlink()
    assert cli_main(["sweep", str(f), "--report-only", "--no-progress"]) == 0
    assert "resuming" not in capsys.readouterr().out
    assert (out / "results.md").read_text() == md
    assert json.loads((out / "results.json").read_text()) == results
    for name, before in metrics.items():
        assert (out / name / "seed-1" / "metrics.jsonl").read_bytes() == before  # no task
        assert (out / "curves" / f"{name}.png").stat().st_size > 1000
    # the directory now holds this configuration: another one there is refused
    f2 = _write_sweep(tmp_path / "s2.toml", out, seeds="1", learning_rate=0.01,
                      total_steps=2400)
    assert cli_main(["sweep", str(f2), "--no-progress", "--no-plots"]) == 2
    assert "holds another sweep, not this one" in capsys.readouterr().err
    assert cli_main(["sweep", str(f2), "--no-progress", "--no-plots", "--overwrite"]) == 2
    assert "another configuration" in capsys.readouterr().err


def _one_run_sweep(path: Path, out: Path, **extra: object) -> Path:
    """A sweep file of one configuration ("base") and one seed (1), 300 steps."""
    base = {**TINY, "total_steps": 300, "eval_every": 300, "learning_starts": 100, **extra}
    path.write_text(f'name = "one"\nout = "{out}"\nseeds = [1]\n[base]\n{_toml(base)}\n')
    return path


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The output directory of a finished one-run sweep (`_one_run_sweep`); read only."""
    tmp = tmp_path_factory.mktemp("finished")
    out = tmp / "out"
    assert cli_main(["sweep", str(_one_run_sweep(tmp / "s.toml", out)), "--no-progress",
                     "--no-plots"]) == 0
    return out


@pytest.mark.parametrize("change", [{"learning_rate": 0.01}, {"algo": "dqn"}])
def test_a_finished_seed_of_another_configuration_is_not_skipped(
        finished_run: Path, tmp_path: Path, change: dict,
        capsys: pytest.CaptureFixture[str]) -> None:
    """A rerun whose configuration differs from a finished run's (the same total_steps,
    so the run looks finished) is refused before anything runs: its old numbers are never
    reported as the new configuration's (a sweep, --report-only, `train --seeds --ray`)."""
    from asvnav.training.sweep import run_jobs

    run = finished_run / "base" / "seed-1"
    before = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}
    f = _one_run_sweep(tmp_path / "s.toml", finished_run, **change)
    ((key, value),) = change.items()
    old = json.loads((run / "config.json").read_text())[key]
    want = (f"{run}: holds a run with another configuration ({key} {old!r} there, "
            f"{value!r} here); use another output directory")
    with pytest.raises(UserError) as info:
        run_jobs(load_sweep(f).jobs(), progress=False, note=lambda msg: None)
    assert str(info.value) == want
    with pytest.raises(UserError) as info:
        results_table(load_sweep(f))  # --report-only's table
    assert str(info.value) == want
    capsys.readouterr()
    assert {p: p.read_bytes() for p in run.rglob("*") if p.is_file()} == before
    # the same configuration again is still a finished seed
    same = load_sweep(_one_run_sweep(tmp_path / "same.toml", finished_run))
    notes: list[str] = []
    (res,) = run_jobs(same.jobs(), progress=False, note=notes.append)
    assert res["skipped"] and res["step"] >= 300
    assert notes == [f"base/seed-1: finished earlier ({res['step']} steps), not trained again"]


def test_another_sweep_does_not_replace_a_sweep_s_results(
        finished_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """OUT's sweep.json, results.json and results.md are replaced by another sweep only
    with --overwrite (and then not if a run directory holds another configuration's run);
    the same sweep again resumes (skips) and redraws without it."""
    import shutil

    out = tmp_path / "out"
    shutil.copytree(finished_run, out)
    kept = ("sweep.json", "results.json", "results.md")
    before = {n: (out / n).read_bytes() for n in kept}
    other = _one_run_sweep(tmp_path / "other.toml", out, learning_rate=0.01)
    refused = (f"asvnav: error: {out / 'sweep.json'}: holds another sweep, not this one: "
               "refusing to overwrite its results (use --overwrite, or another --out)\n")
    for extra in ([], ["--report-only"]):
        assert cli_main(["sweep", str(other), "--no-progress", "--no-plots", *extra]) == 2
        assert capsys.readouterr().err == refused
    assert cli_main(["sweep", str(other), "--no-progress", "--no-plots", "--overwrite"]) == 2
    run = out / "base" / "seed-1"
    assert capsys.readouterr().err == (
        f"asvnav: error: {run}: holds a run with another configuration (learning_rate 0.0001 "
        "there, 0.01 here); use another output directory\n")
    assert {n: (out / n).read_bytes() for n in kept} == before  # nothing written
    # the same sweep: a rerun that skips the finished seed, and --report-only
    same = _one_run_sweep(tmp_path / "same.toml", out)
    for extra in ([], ["--report-only"]):
        assert cli_main(["sweep", str(same), "--no-progress", "--no-plots", *extra]) == 0
        assert capsys.readouterr().err == ""
    assert (out / "sweep.json").read_bytes() == before["sweep.json"]
    # other runtime settings (a resume on another machine) are the same sweep too
    threads = _one_run_sweep(tmp_path / "threads.toml", out, threads=2)
    assert cli_main(["sweep", str(threads), "--no-progress", "--no-plots"]) == 0
    assert capsys.readouterr().err == ""
    # a sweep of another name over the same runs is another sweep; --overwrite replaces
    renamed = tmp_path / "renamed.toml"
    renamed.write_text(same.read_text().replace('name = "one"', 'name = "two"'))
    assert cli_main(["sweep", str(renamed), "--no-progress", "--no-plots"]) == 2
    assert capsys.readouterr().err == refused
    assert cli_main(["sweep", str(renamed), "--no-progress", "--no-plots", "--overwrite"]) == 0
    assert json.loads((out / "sweep.json").read_text())["name"] == "two"
    assert (out / "results.md").read_text().startswith("# sweep two")
    # results without a sweep.json (another command's output, or an older sweep's)
    (out / "sweep.json").unlink()
    assert cli_main(["sweep", str(same), "--no-progress", "--no-plots"]) == 2
    assert capsys.readouterr().err == (
        f"asvnav: error: {out / 'results.json'} exists, with no sweep.json: refusing to "
        "overwrite it (use --overwrite, or another --out)\n")
    # a damaged sweep.json is not this sweep's either
    (out / "sweep.json").write_text("[1, 2")
    assert cli_main(["sweep", str(same), "--no-progress", "--no-plots"]) == 2
    assert "sweep.json: holds no readable sweep (" in capsys.readouterr().err


@pytest.mark.parametrize("seeds,want", [
    ([1, 2], "x/seed-2: its worker process died (exit code 3) before it finished; finished "
     "seeds are kept; run the same command again to resume the rest from their checkpoints"),
    ([4, 1], "x/seed-4: its worker process died (killed by SIGKILL, perhaps for lack of "
     "memory) before it finished; finished seeds are kept; run the same command again to "
     "resume the rest from their checkpoints"),
    ([1, 5], "seed 5 is bad"),
])
def test_a_procs_worker_that_dies_is_one_line_not_a_wait(tmp_path: Path, seeds: list[int],
                                                         want: str) -> None:
    """`--procs`: a worker process that dies (it ends itself, or is killed) is a one-line
    error naming its seed (a process pool waited for its result for ever); a seed's own
    error is raised as it is."""
    from asvnav.training.sweep import SeedJob, _run_local
    from tests.ray_units import fake_seed_or_death

    jobs = [SeedJob("x", s, {**TINY, "seed": s}, str(tmp_path / f"seed-{s}")) for s in seeds]
    with pytest.raises(UserError) as info:
        _run_local(jobs, 2, False, fn=fake_seed_or_death)
    assert type(info.value) is UserError and str(info.value) == want


def test_train_seeds_procs_worker_that_dies_is_one_line(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    """`train --seeds 1 2 --procs 2` whose workers die: one line naming a run, not a wait
    for ever (the stand-in for the training is importable in the spawned processes)."""
    import asvnav.training.commands as commands
    from tests.ray_units import exit_in_training

    monkeypatch.setattr(commands, "_train_one", exit_in_training)
    assert cli_main(["train", "--seeds", "1", "2", "--procs", "2", "--out", str(tmp_path),
                     "--schedule", "1x0x0", "--total-steps", "300", "--no-progress"]) == 2
    got = capsys.readouterr()
    runs = [line.removeprefix("run ") for line in got.out.splitlines()]
    assert len(runs) == 2
    first = got.err.removeprefix("asvnav: error: ").split(":")[0]
    assert first in runs and got.err == (
        f"asvnav: error: {first}: its worker process died (exit code 5) before it finished; "
        "the other runs were stopped (a run with a checkpoint continues with --resume "
        "RUN_DIR)\n")


def test_plain_paths_never_import_ray(tmp_path: Path) -> None:
    """A vessel host's modules, a plain training run and a local sweep do not load ray."""
    f = _write_sweep(tmp_path / "s.toml", tmp_path / "sw", seeds="1", total_steps=300,
                     eval_every=300)
    code = f"""
import sys
import time
import asvnav.runtime.vessel, asvnav.runtime.commands, asvnav.policies.learned
from asvnav.cli import main
assert main(["train", "--schedule", "1x0x0", "--total-steps", "300", "--n-envs", "8",
             "--learning-starts", "100", "--eval-every", "300", "--eval-per-stage", "1",
             "--buffer-size", "5000", "--no-progress", "--out", {str(tmp_path / 'runs')!r}]) == 0
assert main(["sweep", {str(f)!r}, "--no-progress", "--no-plots"]) == 0
assert main(["evaluate", "--scenarios", "paper:obstacles", "--limit", "2", "--policy", "apf",
             "--no-trajectories", "--out", {str(tmp_path / 'r.json')!r}]) == 0
bad = sorted(m for m in sys.modules if m == "ray" or m.startswith("ray."))
assert not bad, bad[:5]
print("no ray")
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "no ray" in r.stdout


# ------------------------------------------------------------------ a local Ray instance


@pytest.fixture(scope="module")
def local_ray(tmp_path_factory: pytest.TempPathFactory):  # noqa: ANN201
    """One local Ray instance (1 CPU, loopback, a token of its own) for this module."""
    from asvnav.cluster import connect

    tmp = tmp_path_factory.mktemp("ray")
    token = tmp / "token"
    token.write_text(os.urandom(16).hex())
    saved = {k: os.environ.get(k) for k in ("RAY_AUTH_TOKEN_PATH",
                                            "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER")}
    os.environ["RAY_AUTH_TOKEN_PATH"] = str(token)
    try:
        with connect("local", num_cpus=1) as info:
            yield info
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _fail_on_three(x: int) -> int:
    if x == 3:
        raise UserError("job 3 is bad")
    return x * 10


#: A driver whose environment has no BLAS setting (it does not import asvnav.cli): its own
#: local Ray instance starts from that environment, so a worker has OPENBLAS_NUM_THREADS
#: only if the connection gave it.
BLAS_DRIVER = """
import os, sys
assert "OPENBLAS_NUM_THREADS" not in os.environ and "OMP_NUM_THREADS" not in os.environ
from asvnav.cluster import RayExecutor, connect

def task(_):
    sys.path.insert(0, TESTS)  # sent by value; its helper is imported on the worker
    from test_blas_threads import openblas_threads
    return openblas_threads(), os.environ.get("OPENBLAS_NUM_THREADS")

with connect("local", num_cpus=1):
    print(RayExecutor().map(task, [0, 1, 2]))
"""


def test_ray_workers_run_blas_on_one_thread(tmp_path: Path) -> None:
    """Every Ray worker gets the driver's BLAS setting from the connection (its runtime
    env), not from the environment it happens to start in: a node's workers do not
    inherit the driver's, and Ray's per-task OMP_NUM_THREADS reaches OpenBLAS only in a
    worker's first task."""
    token = tmp_path / "token"
    token.write_text(os.urandom(16).hex())
    env = {k: v for k, v in os.environ.items()
           if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
    env["RAY_AUTH_TOKEN_PATH"] = str(token)
    code = BLAS_DRIVER.replace("TESTS", repr(str(Path(__file__).resolve().parent)))
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.strip().splitlines()[-1] == str([(1, "1")] * 3)


def test_ray_executor_equals_local_and_reports_task_errors(local_ray) -> None:  # noqa: ANN001
    import ray

    from asvnav.cluster import RayExecutor

    assert local_ray.nodes == 1 and local_ray.cpus == 1
    assert ray.nodes()[0]["NodeManagerAddress"] == "127.0.0.1"  # loopback only
    scenarios = load_scenarios("paper:obstacles")[:45]
    spec = PolicySpec("apf")
    base = evaluate(scenarios, spec, seed=1, workers=1, keep_trajectories=True)
    ex = RayExecutor()
    got: list[int] = []
    on_ray = evaluate(scenarios, spec, seed=1, keep_trajectories=True, executor=ex.map,
                      progress=got.append)
    assert json.dumps(on_ray) == json.dumps(base)  # bit-identical, trajectories included
    assert sum(got) == 45 and sum(ex.tasks_per_node.values()) == 3
    assert ex.map(_fail_on_three, [1, 2]) == [10, 20]
    with pytest.raises(UserError) as info:
        ex.map(_fail_on_three, [1, 3, 2])
    assert type(info.value) is UserError and str(info.value) == "job 3 is bad"


def test_a_ray_task_s_own_error_is_its_one_line(local_ray) -> None:  # noqa: ANN001
    """A unit's UserError reaches the driver as that error, its message alone: not Ray's
    RayTaskError, which is a UserError too but whose text is the worker's traceback."""
    from asvnav.cluster import RayExecutor

    with pytest.raises(UserError) as info:
        RayExecutor().map(_fail_on_three, [3])
    assert type(info.value) is UserError and str(info.value) == "job 3 is bad"


def test_a_sweep_seed_s_own_error_on_ray_is_its_one_line(
        local_ray, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:  # noqa: ANN001
    """A seed whose task fails by itself on Ray (a damaged checkpoint) ends the sweep with
    that task's one-line error, as the same seed does locally (no worker traceback)."""
    from asvnav.training import config as C
    from asvnav.training.sweep import _prepare

    out = tmp_path / "out"
    f = _one_run_sweep(tmp_path / "s.toml", out)
    (job,) = load_sweep(f).jobs()
    run = Path(job.run_dir)
    (run / "checkpoints").mkdir(parents=True)
    cfg = C.from_dict(job.config)
    C.save_json(cfg, run / "config.json")
    (run / "checkpoints" / "latest.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(UserError) as local:
        _prepare(job, cfg)
    msg = str(local.value)
    assert "\n" not in msg and "latest.pt" in msg
    assert cli_main(["sweep", str(f), "--ray", "local", "--no-progress", "--no-plots"]) == 2
    assert capsys.readouterr().err == f"asvnav: error: {msg}\n"


def test_a_ray_unit_whose_worker_keeps_dying_is_one_line(local_ray) -> None:  # noqa: ANN001
    """A unit whose worker dies on its every attempt (none here: max_retries=0) ends the
    call with one line naming the unit, not Ray's WorkerCrashedError."""
    from asvnav.cluster import RayExecutor

    with pytest.raises(UserError) as info:
        RayExecutor(max_retries=0).map(exit_at_once, [7])
    assert type(info.value) is UserError and str(info.value) == (
        "Ray task 0 of call 0: its worker or node died, and Ray gave up on it after at most "
        "0 retries (WorkerCrashedError: The worker died unexpectedly while executing this "
        "task. Check python-core-worker-*.log files for more information.)")


def test_task_failure_of_a_worker_that_kept_dying_is_one_line() -> None:
    """Ray's errors for a task whose worker or node died after its retries become one
    line naming the task; a task's own UserError is unwrapped; anything else is kept."""
    import ray.exceptions as rx

    from asvnav.cluster import head_lost, task_failure

    def wrapped(cause: BaseException) -> BaseException:
        tb = f"Traceback (most recent call last):\n  File \"x.py\", line 1\n{cause!r}"
        return rx.RayTaskError("f", tb, cause, proctitle="ray::f", pid=1,
                               ip="127.0.0.1").as_instanceof_cause()

    own = wrapped(UserError("job 3 is bad"))
    assert isinstance(own, UserError) and "x.py" in str(own)  # what used to print
    got = task_failure(own, "cfg/seed-3", 3)
    assert type(got) is UserError and str(got) == "job 3 is bad"
    for exc, first in ((rx.WorkerCrashedError(), "The worker died unexpectedly while "
                        "executing this task. Check python-core-worker-*.log files for more "
                        "information."),
                       (rx.NodeDiedError("node 1 died\n\x1b[2Jdetails"), "node 1 died"),
                       (rx.OutOfMemoryError("\nTask was killed: low memory\nMore"),
                        "Task was killed: low memory")):
        got = task_failure(exc, "cfg/seed-3", 3, hint="run it again")
        assert type(got) is UserError
        assert str(got) == (f"cfg/seed-3: its worker or node died, and Ray gave up on it "
                            f"after at most 3 retries ({type(exc).__name__}: {first}); run "
                            "it again")
    for other in (ValueError("bug"), wrapped(ValueError("bug")), rx.RaySystemError("x"),
                  rx.LocalRayletDiedError()):
        assert task_failure(other, "t", 3) is other
    # the driver's own raylet gone is a lost cluster (exit code 3), not a task's death
    assert head_lost(rx.LocalRayletDiedError()) and not head_lost(rx.WorkerCrashedError())


def test_a_start_killed_before_it_was_noted_is_still_a_retry(
        local_ray, monkeypatch: pytest.MonkeyPatch) -> None:  # noqa: ANN001
    """Ray's own attempt count numbers a retry whose first start left no line: the unit is
    listed as retried, with 2 attempts and the one start on record, and its notice says
    that an attempt died before noting its node."""
    import ray

    import asvnav.cluster as cluster
    from asvnav.policies.commands import retry_text

    monkeypatch.setattr(cluster, "TaskLedger", LedgerThatKills)
    ex = cluster.RayExecutor()
    assert ex.map(times_ten_once_killed, [0, 1, 2]) == [0, 10, 20]
    (killed,) = ray.get(ex._ledger.killed_pids.remote())
    (retry,) = ex.retries
    assert retry["task"] == 1 and retry["attempts"] == 2 and retry["starts_complete"]
    (only,) = retry["starts"]  # the killed start was never noted
    assert only["attempt"] == 2 and only["retry"] and only["ray_attempt"] == 1
    assert only["pid"] != killed
    info = {"chunk": 1, "policy": "apf", "seed": 7, "first_index": 20, "episodes": 20}
    assert retry_text(info, retry) == (
        "chunk 1 of apf seed 7 (episodes 20-39) was retried: 1 attempt that died before "
        f"noting its node was lost (its worker or node died); attempt 2 on node "
        f"{only['node'][:8]} gave its result")
    # the other units ran once: one line each, attempt 1 by Ray's count (a task does not
    # wait for the ledger, so its line may reach it after the result)
    deadline = time.monotonic() + 30
    while True:
        lines = [ray.get(ex._ledger.starts.remote((0, k))) for k in (0, 2)]
        if all(lines) or time.monotonic() > deadline:
            break
        time.sleep(0.1)  # polling the ledger for the lines, with a deadline
    for (line,) in lines:
        assert (line["attempt"], line["retry"], line["ray_attempt"]) == (1, False, 0)
    assert ex.map(times_ten, [3]) == [30] and len(ex.retries) == 1  # and a later call


def test_train_seeds_on_ray_resume_where_they_stopped(local_ray, tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]
                                                    ) -> None:  # noqa: ANN001
    """`train --seeds --ray`: one Ray task per seed, run directories named without a time
    stamp, so that the same command again resumes each seed from its checkpoint and a
    third one trains nothing."""
    out = tmp_path / "runs"
    argv = ["train", "--seeds", "1", "2", "--ray", "local", "--out", str(out), "--no-progress",
            "--schedule", "1x0x0", "--total-steps", "600", "--n-envs", "4",
            "--learning-starts", "100", "--eval-every", "300", "--eval-per-stage", "1",
            "--buffer-size", "5000", "--log-every", "300", "--time-limit", "150",
            "--eval-time-limit", "150"]
    assert cli_main([*argv, "--until", "300"]) == 0
    text = capsys.readouterr().out
    runs = sorted(p.name for p in out.iterdir())
    assert runs == ["custom__iqn__1", "custom__iqn__2"]  # {schedule name}__{algo}__{seed}
    for name in runs:
        assert f"{out / name}: step 300, stopped (resume with --resume)" in text
    assert cli_main(argv) == 0
    text = capsys.readouterr().out
    for name in runs:
        assert f"{out / name}: step 600, finished" in text
        rows = [json.loads(x) for x in (out / name / "metrics.jsonl").read_text().splitlines()]
        tasks = [r for r in rows if r.get("event") == "task"]
        assert [(t["executor"], t["resume_from"]) for t in tasks] == [("ray", None),
                                                                      ("ray", 300)]
        assert [r["step"] for r in rows if "eval/success_rate" in r] == [300, 600]
        cfg = json.loads((out / name / "config.json").read_text())
        assert cfg["seed"] == int(name[-1]) and cfg["total_steps"] == 600
    before = {n: (out / n / "metrics.jsonl").read_bytes() for n in runs}
    assert cli_main(argv) == 0
    text = capsys.readouterr().out
    for name in runs:
        assert f"{out / name}: step 600, finished" in text
        assert (out / name / "metrics.jsonl").read_bytes() == before[name]  # not started
    assert sorted(p.name for p in out.iterdir()) == runs


def test_number_attempt_takes_the_higher_count() -> None:
    from asvnav.cluster import number_attempt

    mine = {"event": "task", "sweep_id": "a"}
    other = {"event": "task", "sweep_id": "b"}  # an earlier invocation: not this one's
    assert number_attempt([], {"sweep_id": "a"})["attempt"] == 1
    assert number_attempt([mine, other], {"sweep_id": "a"})["attempt"] == 2
    got = number_attempt([], {"sweep_id": "a", "ray_attempt": 2})
    assert (got["attempt"], got["retry"]) == (3, True)
    assert number_attempt([mine, mine], {"sweep_id": "a", "ray_attempt": 0})["attempt"] == 3
    for bad in (-1, True, "2", None, 2.5):  # a line from a file: only a count counts
        assert number_attempt([], {"sweep_id": "a", "ray_attempt": bad})["attempt"] == 1


def test_check_address() -> None:
    import argparse

    from asvnav.cluster import check_address

    for ok in ("local", "auto", "127.0.0.1:6379", "ray://head:10001", "[::1]:6379"):
        assert check_address(ok) == ok
    for bad in ("", "head", "127.0.0.1", "x y:1", "a:b"):
        with pytest.raises(argparse.ArgumentTypeError):
            check_address(bad)


@pytest.mark.parametrize("address,port", [("head:0", 0), ("head:65536", 65536),
                                          ("ray://head:99999", 99999), ("[::1]:00000", 0),
                                          ("10.0.0.1:70000", 70000)])
def test_check_address_refuses_ports_outside_1_to_65535(address: str, port: int) -> None:
    import argparse

    from asvnav.cluster import check_address

    with pytest.raises(argparse.ArgumentTypeError) as info:
        check_address(address)
    assert str(info.value) == f"{address!r}: port {port} is not a TCP port (1..65535)"
    for ok in ("head:1", "head:65535", "ray://head:00080"):
        assert check_address(ok) == ok


@settings(max_examples=300, deadline=None)
@given(st.text(st.sampled_from("ab.:[]-19065 \x1b\n/"), max_size=20) | st.builds(
    lambda host, port: f"{host}:{port}", st.sampled_from(["head", "ray://h", "[::1]", "1.2"]),
    st.integers(0, 10**6)))
def test_fuzz_check_address(text: str) -> None:
    """An address is local, auto or HOST:PORT with a port in 1..65535; anything else is
    argparse's one-line error, printable."""
    import argparse

    from asvnav.cluster import check_address

    try:
        got = check_address(text)
    except argparse.ArgumentTypeError as exc:
        assert str(exc).isprintable()
        return
    assert got in ("local", "auto") or 1 <= int(got.rpartition(":")[2]) <= 65535


# slow: 212 s on a loaded 2-core machine (the whole experiment twice, then each seed alone);
# the default suite keeps test_experiment_command_on_ray_says_how_it_ran and the evaluation
# equalities on the same local Ray instance
@pytest.mark.slow
def test_experiment_on_ray_equals_local(local_ray, tmp_path: Path) -> None:  # noqa: ANN001
    """Seeds x methods x sets x chunks as Ray tasks of one batch: the same results as local
    processes, and each seed's records the same as that seed evaluated alone."""
    from asvnav.cluster import RayExecutor
    from asvnav.experiments.protocol import (
        SETS,
        ExperimentConfig,
        run_experiment,
        select_scenarios,
    )

    models = Path(__file__).resolve().parents[1] / "models"  # the committed models

    def once(executor) -> dict:  # noqa: ANN001
        cfg = ExperimentConfig(sets=("obstacles", "no-obstacles"), episodes_per_level=4,
                               methods=("adaptive-iqn", "apf"), models_dir=models,
                               seeds=(2, 0, 5), workers=1, out=tmp_path / "out",
                               progress=False, executor=executor)
        return run_experiment(cfg, note=lambda msg: None)

    ex = RayExecutor()
    a, b = once(None), once(ex.map)
    # 2 sets x (3 seeds of adaptive-iqn + 1 run of the deterministic apf), 1 chunk each,
    # submitted together; each set's chunk sent to the cluster once for its 4 runs
    assert ex.batches == [2 * (3 + 1)] and sum(ex.tasks_per_node.values()) == 8
    assert ex.shared_puts == 2
    for d in (a, b):
        for s in d["sets"].values():
            for m in s["methods"].values():
                assert m.pop("chunk_time_s") > 0
    for key in ("sets", "fig6", "fig5"):
        assert json.dumps(a[key], sort_keys=True) == json.dumps(b[key], sort_keys=True), key
    got = b["sets"]["no-obstacles"]["methods"]["adaptive-iqn"]
    assert got["seeds"] == [2, 0, 5] and set(got["seed_episodes"]) == {"0", "5"}
    scenarios, _ = select_scenarios(SETS["no-obstacles"], 4)
    spec = PolicySpec("adaptive-iqn", {"model": str(models / "iqn.onnx")})
    for seed in (2, 0, 5):  # the old way: one seed at a time, one evaluate call each
        alone = evaluate(scenarios, spec, seed=seed, workers=1, keep_trajectories=False)
        recs = got["episodes"] if seed == 2 else got["seed_episodes"][str(seed)]
        assert [{k: v for k, v in r.items() if k != "file_index"} for r in recs] == alone
    assert got["seed_episodes"]["0"] != got["seed_episodes"]["5"]  # the seeds do differ


def test_evaluate_command_with_seeds_on_ray_equals_local(local_ray, tmp_path: Path,  # noqa: ANN001
                                                         capsys: pytest.CaptureFixture[str]
                                                         ) -> None:
    """`asvnav evaluate --seeds ... --ray`: every seed's chunks as Ray tasks at once; the
    same results.json as without --ray."""
    args = ["evaluate", "--scenarios", "paper:obstacles", "--limit", "30", "--policy", "apf",
            "--seeds", "1", "2"]
    assert cli_main([*args, "--workers", "1", "--out", str(tmp_path / "a.json")]) == 0
    assert cli_main([*args, "--ray", "local", "--out", str(tmp_path / "b.json")]) == 0
    assert "Ray: 4 tasks on 1 node (4)\n" in capsys.readouterr().out
    a = json.loads((tmp_path / "a.json").read_text())
    b = json.loads((tmp_path / "b.json").read_text())
    ray = b.pop("ray")  # how it ran; everything else equals the local run
    assert ray["address"] == "local" and ray["tasks"] == 4 and ray["retries"] == []
    assert a == b


def _die_once(marker_dir: str, fn, job):  # noqa: ANN001, ANN202 (a test work unit)
    """fn(job), except that the first attempt at chunk 1 of seed 7 ends its worker process
    (as a killed worker would) after leaving a mark; its retry then runs normally."""
    _, _, seed, chunk, _, _ = job
    mark = Path(marker_dir) / f"{seed}-{chunk}"
    if seed == 7 and chunk == 1 and not mark.exists():
        mark.write_text(str(os.getpid()))
        os._exit(1)
    return fn(job)


# slow: 175 s on a loaded 2-core machine (Ray's detection of the dead worker); the
# multi-node fault tests of test_cluster_ray.py are slow too
@pytest.mark.slow
def test_a_chunk_whose_worker_dies_is_retried_and_recorded(local_ray, tmp_path: Path,  # noqa: ANN001
                                                          capsys: pytest.CaptureFixture[str]
                                                          ) -> None:
    """A chunk whose worker process dies: Ray runs it again, the results equal the local
    run (nothing lost or counted twice), and the executor records the retry and says so."""
    import functools

    from asvnav.policies.commands import ray_executor
    from asvnav.policies.evaluate import EvalRun, evaluate_runs

    scenarios = load_scenarios("paper:obstacles")[:50]
    runs = [EvalRun(scenarios, PolicySpec("apf"), seed) for seed in (3, 7)]
    base = evaluate_runs(runs, workers=1, keep_trajectories=False)
    with ray_executor("local") as ex:
        assert ex is not None

        def dying_map(fn, jobs, on_done=None):  # noqa: ANN001, ANN202
            return ex.map(functools.partial(_die_once, str(tmp_path), fn), jobs, on_done)

        on_ray = evaluate_runs(runs, keep_trajectories=False, executor=dying_map)
    text = capsys.readouterr().out
    assert json.dumps(on_ray) == json.dumps(base)
    report = ex.report()
    assert report["tasks"] == 6  # 2 seeds x 3 chunks, each result once
    (retry,) = report["retries"]
    assert retry["task"] == 4 and retry["attempts"] == 2
    assert retry["chunk"] == {"policy": "apf", "seed": 7, "chunk": 1, "first_index": 20,
                              "episodes": 20, "first_scenario": scenarios[20].name}
    assert retry["starts_complete"]
    *earlier, last = retry["starts"]
    assert last["attempt"] == 2 and last["retry"] and last["ray_attempt"] == 1
    assert last["pid"] != int((tmp_path / "7-1").read_text())
    # a task notes its start without waiting: one that dies at once may leave no line
    if earlier:
        (first,) = earlier
        assert first["attempt"] == 1 and first["pid"] == int((tmp_path / "7-1").read_text())
        lost = f"attempt 1 on node {first['node'][:8]}"
    else:
        lost = "1 attempt that died before noting its node"
    assert f"Ray: chunk 1 of apf seed 7 (episodes 20-39) was retried: {lost} was lost" in text
    assert "Ray: 6 tasks on 1 node (6), 1 retried" in text


def test_experiment_command_on_ray_says_how_it_ran(local_ray, tmp_path: Path,  # noqa: ANN001
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    """`asvnav experiment --ray`: results.json says how it ran under "ray" (tasks, nodes,
    retries: none here)."""
    assert cli_main(["experiment", "--set", "obstacles", "--episodes-per-level", "4",
                     "--methods", "apf", "--ray", "local", "--out", str(tmp_path / "e"),
                     "--no-progress"]) == 0
    assert "Ray: 1 tasks on 1 node (1)\n" in capsys.readouterr().out
    ray = json.loads((tmp_path / "e" / "results.json").read_text())["ray"]
    assert ray["address"] == "local" and ray["tasks"] == 1 and ray["retries"] == []
    assert list(ray["tasks_per_node"].values()) == [1]
