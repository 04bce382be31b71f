"""Bad input to the commands: a one-line error and exit code 2, before any work, and no
file (final or temporary) left behind."""

from __future__ import annotations

import json
import os
import re

import pytest

from asvnav.cli import main
from asvnav.errors import UserError
from asvnav.paths import atomic_path, check_output_file
from asvnav.sim.files import load_scenarios, save_scenarios


@pytest.fixture
def scenario(tmp_path):
    path = tmp_path / "s.json"
    save_scenarios(path, load_scenarios("paper:obstacles")[450])
    return path


def run_out(argv: list[str], capsys) -> tuple[int, str, str]:
    """main(argv) -> (exit code, stderr, stdout); argparse errors (SystemExit) count as
    codes."""
    try:
        rc = main(argv)
    except SystemExit as exc:
        rc = exc.code
    out, err = capsys.readouterr()
    assert "Traceback" not in err
    return rc, err, out


def run(argv: list[str], capsys) -> tuple[int, str]:
    """main(argv) -> (exit code, stderr)."""
    rc, err, _ = run_out(argv, capsys)
    return rc, err


def listing(d) -> list[str]:
    return sorted(p.name for p in d.iterdir())


@pytest.mark.parametrize(
    "out, message",
    [
        ("afile/x.png", "afile is not a directory"),
        ("adir", "must end with .png"),
        ("", "output path is empty"),
        ("x.txt", "must end with .png"),
        ("/proc/asvnav/x.png", "cannot write"),
    ],
)
def test_bad_output_paths_are_refused_up_front(tmp_path, scenario, capsys, monkeypatch, out,
                                               message):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "afile").write_text("a file")
    (tmp_path / "adir").mkdir()
    before = listing(tmp_path)
    rc, err = run(["sim", "render", str(scenario), "--out", out], capsys)
    assert rc == 2 and message in err, err
    assert listing(tmp_path) == before


def test_a_directory_as_output_file(tmp_path, scenario, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "out.json").mkdir()
    rc, err = run(["sim", "convert", str(scenario), "--out", "out.json"], capsys)
    assert rc == 2 and "is a directory" in err
    assert listing(tmp_path) == ["out.json", "s.json"]


def test_evaluate_checks_its_output_before_running(tmp_path, scenario, capsys):
    (tmp_path / "afile").write_text("")
    rc, err, out = run_out(["evaluate", "--scenarios", str(scenario), "--policy", "apf",
                            "--out", str(tmp_path / "afile" / "r.json")], capsys)
    assert rc == 2 and "afile is not a directory" in err
    assert out == ""  # no evaluation ran: it would have printed "apf on ..."


@pytest.mark.parametrize(
    "argv, message",
    [
        (["evaluate", "--scenarios", "S", "--policy", "apf", "--limit", "0"], "--limit"),
        (["evaluate", "--scenarios", "S", "--policy", "apf", "--workers", "-2"], "--workers"),
        (["evaluate", "--scenarios", "S", "--policy", "apf", "--model", "S"],
         "policy 'apf' takes no --model"),
        (["evaluate", "--scenarios", "S", "--policy", "iqn", "--risk", "foo"], "--risk"),
        (["sim", "run", "--scenario", "S", "--policy", "apf", "--seed", "-1"], "--seed"),
        (["sim", "run", "--scenario", "S", "--policy", "apf", "--flush-every", "0"],
         "--flush-every"),
        (["sim", "run", "--scenario", "S", "--policy", "iqn", "--risk", "foo"], "--risk"),
        (["sim", "generate", "--level", "1", "--vessels", "5", "--out", "OUT.json"],
         "cannot be combined with --level"),
        (["sim", "generate", "--obstacles", "--out", "OUT.json"], "--obstacles goes with --level"),
        (["sim", "generate", "--seed", "-1", "--out", "OUT"], "--seed"),
        (["sim", "verify-trace", "--tol", "-1", "S"], "--tol"),
        (["sim", "render", "S:-1", "--out", "OUT.png"], "bad scenario index"),
        (["sim", "render", "S:0", "--index", "1", "--out", "OUT.png"], "disagree"),
        (["demo", "--time-limit", "-1", "--out", "OUT.png"], "--time-limit"),
        (["demo", "--policy", "nope", "--out", "OUT.png"], "unknown policy 'nope'"),
        (["demo", "--policy", "steer", "--out", "OUT.png"],
         "--policy steer: not one a vessel process runs"),
        (["demo", "--model", "missing.onnx", "--out", "OUT.png"], "no such model file"),
        # waits Python cannot make (OverflowError past about 9e9 s) or that spin or hang
        (["sim", "run", "--scenario", "S", "--action-timeout", "1e10"], "--action-timeout"),
        (["sim", "run", "--scenario", "S", "--mode", "realtime", "--period", "1e10"],
         "--period"),
        (["sim", "run", "--scenario", "S", "--start-timeout", "inf"], "--start-timeout"),
        (["demo", "--start-timeout", "nan", "--out", "OUT.png"], "--start-timeout"),
        (["vessel", "--id", "0", "--run", "r", "--watch-interval", "nan"], "--watch-interval"),
        (["vessel", "--id", "0", "--run", "r", "--watch-interval", "1e10"],
         "--watch-interval"),
        (["vessel", "--id", "0", "--run", "r", "--watch-interval", "1e-9"],
         "--watch-interval"),
        (["fleet", "watch", "--run", "r", "--duration", "inf"], "--duration"),
        (["fleet", "status", "--run", "r", "--wait", "1e10"], "--wait"),
        (["fleet", "reload", "--run", "r", "--id", "0", "--model", "m", "--timeout", "inf"],
         "--timeout"),
        (["replay", "S", "--foxglove", "0", "--speed", "1e-10"], "--speed"),
        (["fleet", "keys", "init", "OUT", "--days", "3000000"], "--days"),
        # sizes that would allocate for ever, or write a file asvnav refuses to read
        (["fleet", "status", "--run", "r", "--expect", "1000000000"], "--expect"),
        (["model", "compare", "S", "S", "--n", "1000000000"], "--n"),
        (["export", "S", "--out", "OUT.onnx", "--k", "2000"], "--k"),
        (["sim", "generate", "--count", "100001", "--out", "OUT.json"], "--count"),
        # refused after the first scenario, not after the 100,000th (64 MiB on disk)
        (["sim", "generate", "--count", "100000", "--level", "4", "--obstacles", "--out",
          "OUT.json"], "(or a .json.gz)"),
        (["sim", "generate", "--count", "100000", "--level", "4", "--obstacles", "--out",
          "OUT.json.gz"], "write at most 4"),
    ],
)
def test_bad_arguments(tmp_path, scenario, capsys, monkeypatch, argv, message):
    monkeypatch.chdir(tmp_path)
    argv = [a.replace("S", str(scenario)) if a.startswith("S") else a for a in argv]
    argv = [a.replace("OUT", str(tmp_path / "out")) for a in argv]
    rc, err = run(argv, capsys)
    assert rc == 2 and message in err, err
    assert listing(tmp_path) == ["s.json"], "nothing may be written"


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda d: d.__setitem__("world", "x"), "field 'world': expected an object"),
        (lambda d: d["world"].__setitem__("width", -50), "field 'world.width': must be positive"),
        (lambda d: d["vessels"][0].__setitem__("start", [1.0]),
         "field 'vessels[0].start': expected [x, y]"),
        (lambda d: d["world"].__setitem__("r0", -1), "field 'world.r0'"),
        (lambda d: d["vessels"][0].__setitem__("speed", -1), "field 'vessels[].speed'"),
    ],
)
def test_bad_scenario_values_name_the_field(tmp_path, scenario, capsys, edit, message):
    d = json.loads(scenario.read_text())
    edit(d)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(d))
    for argv in (["sim", "render", str(bad), "--out", str(tmp_path / "r.png")],
                 ["evaluate", "--scenarios", str(bad), "--policy", "apf",
                  "--out", str(tmp_path / "r.json")]):
        rc, err = run(argv, capsys)
        assert rc == 2 and message in err, err
    assert listing(tmp_path) == ["bad.json", "s.json"]


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda t: t["steps"][0].__setitem__("actions", [99] * 3), "out of range 0..8"),
        (lambda t: t["steps"][0].__setitem__("actions", ["x"] * 3), "invalid literal"),
        (lambda t: t.__setitem__("initial_states", t["initial_states"][:1]), "not a valid"),
        (lambda t: t.pop("steps"), "missing field 'steps'"),
    ],
)
def test_bad_trace_contents(tmp_path, traces, capsys, edit, message):
    trace = json.loads(json.dumps(traces[0]))
    edit(trace)
    bad = tmp_path / "t.json"
    bad.write_text(json.dumps(trace))
    rc, err = run(["sim", "verify-trace", str(bad)], capsys)
    assert rc == 2 and "not a valid trace" in err and message in err, err


def test_zenoh_failure_is_one_line(capsys):
    rc, err = run(["vessel", "--id", "0", "--run", "r1", "--policy", "apf",
                   "--no-multicast-scouting", "--listen", "tcp/192.0.2.1:7447"], capsys)
    assert rc == 2 and "cannot open the Zenoh session" in err, err
    assert ".rs:" not in err and len(err.strip().splitlines()) == 1
    assert err.strip().isprintable(), err



@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("{ mode: ", "invalid Zenoh config file"),  # not JSON5
        ('{ mode: "satellite" }', "invalid Zenoh config file"),  # JSON5, not a Zenoh config
        # Zenoh's parser quotes the file: its escapes and line breaks come out escaped
        ('{ mode: "sat\x1b[2J\x1b]0;x\x07",\n  scouting: {\n\x1b[31m } }',
         "invalid Zenoh config file"),
        (None, "Zenoh config file not found"),
        (b"{ mode: \"\xff\" }", "not UTF-8 text"),
        ("fifo", "refused: not a regular file"),
        ("dir", "refused: "),
        ("big", "refused: file too large"),
    ],
)
def test_bad_zenoh_config_file_is_one_line(tmp_path, capsys, text, message):
    """Read through one checked descriptor: a FIFO does not block, a big file is not read."""
    cfg = tmp_path / "z.json5"
    if text == "fifo":
        os.mkfifo(cfg)
    elif text == "dir":
        cfg.mkdir()
    elif text == "big":
        with open(cfg, "wb") as f:
            f.truncate((1 << 20) + 1)  # sparse: nothing written
    elif isinstance(text, bytes):
        cfg.write_bytes(text)
    elif text is not None:
        cfg.write_text(text)
    rc, err = run(["vessel", "--id", "0", "--run", "r1", "--policy", "apf",
                   "--zenoh-config", str(cfg)], capsys)
    assert rc == 2 and message in err and str(cfg) in err, err
    assert ".rs:" not in err and len(err.strip().splitlines()) == 1
    assert err.strip().isprintable(), err


def test_a_yaml_zenoh_config_file_still_loads(tmp_path):
    """Zenoh reads YAML only by path: a .yaml file is checked, then given to Zenoh."""
    from asvnav.zenoh_session import build_config

    cfg = tmp_path / "z.yaml"
    cfg.write_text("mode: client\n")
    assert json.loads(build_config(cfg).get_json("mode")) == "client"
    os.mkfifo(tmp_path / "f.yml")
    with pytest.raises(UserError, match="refused: not a regular file"):
        build_config(tmp_path / "f.yml")


@pytest.mark.parametrize("kind", ["fifo", "dir", "big"])
def test_a_zenoh_certificate_path_that_is_no_regular_file_is_one_line(tmp_path, capsys, kind):
    """Zenoh opens the TLS files itself, by path: a FIFO there would block it."""
    ca = tmp_path / "ca.pem"
    if kind == "fifo":
        os.mkfifo(ca)
    elif kind == "dir":
        ca.mkdir()
    else:
        with open(ca, "wb") as f:
            f.truncate((1 << 20) + 1)
    cfg = tmp_path / "z.json5"
    cfg.write_text('{ transport: { link: { tls: { root_ca_certificate: "ca.pem" } } } }')
    rc, err = run(["vessel", "--id", "0", "--run", "r1", "--policy", "apf",
                   "--zenoh-config", str(cfg)], capsys)
    assert rc == 2 and "root_ca_certificate" in err and "not a regular file" in err, err
    assert str(ca) in err and len(err.strip().splitlines()) == 1


def test_error_text_is_one_printable_line_unless_multiline_by_design():
    """What `asvnav.cli.main` prints of a UserError (error_text): the message escaped on one
    line and cut; a `multiline` one (a child's log tail) keeps its lines, each escaped."""
    from asvnav.errors import MAX_ERROR_CHARS, MAX_ERROR_LINES, error_text

    assert error_text(UserError("plain")) == "plain"
    assert error_text(UserError("a\nb\x1b[2J\x00")) == r"a\nb\x1b[2J\x00"
    assert error_text(UserError("C:\\new\\t.onnx")) == "C:\\new\\t.onnx"  # printable: as is
    # a backslash beside an escape is doubled: "\\n" cannot pass for an escaped newline
    assert error_text(UserError("a\\nb\n")) == r"a\\nb\n"
    long = error_text(UserError("x" * 10**6))
    assert len(long) == MAX_ERROR_CHARS and long.endswith("...")
    err = UserError("vessel0 exited:\nline \x1b[31mred\n" + "tail\n" * 100)
    err.multiline = True
    lines = error_text(err).split("\n")
    assert lines[:2] == ["vessel0 exited:", r"line \x1b[31mred"]
    assert len(lines) == MAX_ERROR_LINES and lines[-1] == "... (64 more line(s))"
    assert all(line.isprintable() for line in lines)
    err = UserError("\n".join(map(str, range(MAX_ERROR_LINES))))
    err.multiline = True
    assert error_text(err) == str(err)  # exactly the cap: every line


def test_demo_prints_a_dead_vessels_log_tail_line_by_line(tmp_path, monkeypatch, capsys):
    """A vessel that dies before the run starts (here a child that writes a traceback with a
    terminal escape, and exits 1): the demo's error keeps the lines of its log tail, each
    escaped."""
    import sys

    import asvnav.sim_bridge.processes as processes

    def dying(i, *args, **kwargs):
        return [sys.executable, "-c", "import sys; print('ModelError: no such model');"
                f"print('  boom{i} \\x1b[31m red'); sys.exit(1)"]

    monkeypatch.setattr(processes, "vessel_command", dying)
    rc, err = run(["demo", "--scenario", "paper:obstacles:450", "--no-progress",
                   "--out", str(tmp_path / "d.png")], capsys)
    assert rc == 2, err
    lines = err.strip().splitlines()
    assert re.fullmatch(r"asvnav: error: vessel\d exited with code 1 before the run started:",
                        lines[0]), err
    assert lines[1] == "ModelError: no such model"
    assert re.fullmatch(r"  boom\d \\x1b\[31m red", lines[2]), err


def test_a_hostile_file_name_is_printed_escaped(tmp_path, capsys):
    """The CLI's last line of defence: a message quoting a name with a line break and a
    terminal escape is printed as one escaped line."""
    bad = tmp_path / "m\n\x1b]0;owned\x07.onnx"
    rc, err = run(["model", "info", str(bad)], capsys)
    assert rc == 2 and len(err.strip().splitlines()) == 1 and err.strip().isprintable(), err
    assert r"m\n\x1b]0;owned\x07.onnx" in err and "model file not found" in err


def test_atomic_path_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "x.bin"
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_bytes(b"half")
        raise RuntimeError("crash")
    assert listing(tmp_path) == []
    with atomic_path(target) as tmp:
        tmp.write_bytes(b"whole")
    assert target.read_bytes() == b"whole" and listing(tmp_path) == ["x.bin"]
    assert oct(target.stat().st_mode & 0o777) == oct(0o666 & ~_umask())


def test_check_output_file_creates_parents(tmp_path):
    p = check_output_file(tmp_path / "a" / "b" / "c.json", (".json", ".json.gz"))
    assert p.parent.is_dir() and not p.exists()
    assert check_output_file(tmp_path / "d.JSON.GZ", (".json", ".json.gz")).name == "d.JSON.GZ"
    with pytest.raises(UserError, match="must end with"):
        check_output_file(tmp_path / "e.gz", (".json", ".json.gz"))


def test_a_failed_command_leaves_no_empty_directory_it_made(tmp_path, capsys):
    """--out makes its directories when the arguments are read; a command that then fails
    (its own check, argparse's, or an exception) removes the ones still empty, and only
    those: a directory that was there before, or that holds a file, stays."""
    from asvnav.cli import main

    out = tmp_path / "a" / "b" / "safety"
    assert main(["safety", "--seeds", "0", "0", "--out", str(out)]) == 2
    assert "--seeds repeats a seed" in capsys.readouterr().err
    assert sorted(os.listdir(tmp_path)) == []  # a, a/b and a/b/safety are gone
    with pytest.raises(SystemExit):  # argparse: --workers after the --out that made x/y
        main(["evaluate", "--scenarios", "paper:obstacles", "--policy", "apf", "--out",
              str(tmp_path / "x" / "y" / "r.json"), "--workers", "0"])
    assert sorted(os.listdir(tmp_path)) == []
    (tmp_path / "kept").mkdir()  # there before: kept, empty or not
    assert main(["safety", "--seeds", "1", "1", "--out", str(tmp_path / "kept" / "new")]) == 2
    assert sorted(os.listdir(tmp_path)) == ["kept"] and os.listdir(tmp_path / "kept") == []
    # a failure after a file was written in a new directory keeps that directory and file
    target = tmp_path / "n" / "m" / "scen.json"
    gen = ["sim", "generate", "--level", "0", "--count", "1", "--no-progress", "--out"]
    assert main([*gen, str(target)]) == 0
    assert main([*gen, str(tmp_path / "n" / "m" / "z" / "s.json"), "--n-obstacles", "3"]) == 2
    assert sorted(os.listdir(tmp_path / "n" / "m")) == ["scen.json"]
    # what an earlier command made is not a later one's to remove, even if empty by then
    assert main([*gen, str(tmp_path / "p" / "q" / "scen.json")]) == 0
    (tmp_path / "p" / "q" / "scen.json").unlink()
    assert main(["safety", "--seeds", "2", "2", "--out", str(tmp_path / "o")]) == 2
    assert (tmp_path / "p" / "q").is_dir() and not (tmp_path / "o").exists()


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def test_demo_takes_a_named_model_file(tmp_path):
    """demo has --model but no --risk/--taus: policy_params must cope (it once raised
    AttributeError here)."""
    import argparse

    from asvnav.sim_bridge.commands import _demo_policy

    model = tmp_path / "m.onnx"
    model.write_bytes(b"x")
    args = argparse.Namespace(policy=None, model=str(model))
    assert _demo_policy(args) == ("adaptive-iqn+shield", str(model), [])
    args = argparse.Namespace(policy="dqn", model=str(model))
    assert _demo_policy(args) == ("dqn", str(model), [])
    with pytest.raises(UserError, match="takes no --model"):
        _demo_policy(argparse.Namespace(policy="apf", model=str(model)))


def test_demo_passes_its_shield_options_to_every_vessel():
    """`asvnav demo --shield ...`: the vessels' command lines carry the options, and the
    vessel's own parser reads them back as the same layer; bad values stop the demo before
    any vessel starts."""
    from asvnav.cli import build_parser
    from asvnav.policies.commands import shielded_policy
    from asvnav.sim_bridge.commands import _demo_policy

    parser = build_parser()
    demo = parser.parse_args(["demo", "--policy", "apf", "--shield", "--shield-margin", "2.5",
                              "--shield-current", "linear", "--shield-horizon", "3"])
    policy, model, argv = _demo_policy(demo)
    assert (policy, model) == ("apf+shield", None)
    vessel = parser.parse_args(["vessel", "--id", "0", "--run", "r", "--policy", policy,
                                *argv])
    want = {"shield_margin": 2.5, "shield_current": "linear", "shield_horizon": 3.0}
    assert shielded_policy(vessel, vessel.policy, {}) == ("apf+shield", want)
    # the default policy is behind the layer already: the options alone are enough
    demo = parser.parse_args(["demo", "--shield-margin", "0.5"])
    assert _demo_policy(demo)[2] == ["--shield-margin", "0.5"]
    for bad, msg in ((["--shield-margin", "nan"], "shield margin must be in"),
                     (["--shield-horizon", "0"], "shield horizon must be in"),
                     (["--policy", "apf", "--shield-margin", "2"], "only with --shield")):
        with pytest.raises(UserError, match=msg):
            _demo_policy(parser.parse_args(["demo", *bad]))


def test_sim_run_shield_options_need_an_in_process_policy(tmp_path, capsys):
    """`sim run --policy P --shield-*` puts P behind the layer with those values (they are in
    the log's config); without --policy the options are refused in one line."""
    from asvnav.sim_bridge.replay import read_run

    out = tmp_path / "s.mcap"
    rc, err, _ = run_out(["sim", "run", "--scenario", "paper:obstacles:2", "--policy", "apf",
                          "--shield", "--shield-margin", "2.5", "--shield-current", "linear",
                          "--time-limit", "20", "--out", str(out)], capsys)
    assert rc == 0, err
    config = read_run(out).config
    assert config["policy"] == "apf+shield", config
    assert config["policy_params"] == {"shield_margin": 2.5, "shield_current": "linear"}, \
        config
    rc, err, stdout = run_out(["sim", "run", "--scenario", "paper:obstacles:2",
                               "--shield-margin", "2", "--out", str(tmp_path / "t.mcap")],
                              capsys)
    assert rc == 2 and stdout == ""
    assert err.strip().splitlines() == [
        "asvnav: error: --shield-margin: only with --policy (an external vessel's safety "
        "layer is set on its own `asvnav vessel`)"]
    assert not (tmp_path / "t.mcap").exists()



def test_demo_without_matplotlib_keeps_its_log_and_skips_the_png(tmp_path, monkeypatch, capsys):
    """A lean install (no [viz]) still runs the demo: the drawing is skipped with a note."""
    import importlib.util

    from asvnav.sim_bridge import commands

    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec",
        lambda name, *a: None if name == "matplotlib" else real(name, *a),
    )
    assert commands._draw_if_possible(object(), tmp_path / "d.png") is None
    assert "no PNG drawn: matplotlib is not installed" in capsys.readouterr().err
    assert not (tmp_path / "d.png").exists()


def test_missing_optional_dependency_names_its_extra(tmp_path, monkeypatch, capsys):
    """`asvnav export` on a vessel-host install (no onnx, no torch): one line naming the
    extra. Simulated by hiding onnx and the already imported export module."""
    import sys

    monkeypatch.setitem(sys.modules, "onnx", None)  # `import onnx` now fails
    monkeypatch.delitem(sys.modules, "asvnav.export.onnx_export", raising=False)
    rc, err = run(["export", str(tmp_path / "c.pt"), "--out", str(tmp_path / "m.onnx")], capsys)
    assert rc == 2, err
    assert "needs onnx" in err and "pip install 'asvnav[train]'" in err
    assert len(err.strip().splitlines()) == 1
    # a missing module that is not an optional dependency is a bug: it is not hidden
    from asvnav.export import commands

    def broken(args):
        raise ModuleNotFoundError("No module named 'no_such_module'", name="no_such_module")

    monkeypatch.setattr(commands, "_cmd_model_info", broken)
    with pytest.raises(ModuleNotFoundError):
        main(["model", "info", str(tmp_path / "m.onnx")])


def test_experiment_without_matplotlib_fails_before_evaluating(tmp_path, monkeypatch, capsys):
    """The figures are the point of `asvnav experiment`: no matplotlib is an error up front,
    not after minutes of evaluation whose results would then be lost."""
    import sys

    from asvnav.experiments import protocol

    monkeypatch.setitem(sys.modules, "matplotlib", None)
    monkeypatch.setattr(protocol, "run_experiment",
                        lambda config: pytest.fail("evaluated without matplotlib"))
    rc, err = run(["experiment", "--methods", "apf", "--episodes-per-level", "1",
                   "--out", str(tmp_path / "ex")], capsys)
    assert rc == 2 and "needs matplotlib" in err and "asvnav[viz]" in err, err


_SHIM = '''
import argparse, runpy, sys
import asvnav.cli

def build_parser(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("-v", "--verbose", action="count", default=0)
    # a Ctrl-C landing while exec() of a string runs, as when a module defining dataclasses
    # is imported mid-command
    p.set_defaults(func=lambda args: exec("raise KeyboardInterrupt"))
    return p

asvnav.cli.build_parser = build_parser
sys.argv = ["asvnav"]
runpy.run_module("asvnav", run_name="__main__", alter_sys=True)
'''


def test_python_m_exits_130_after_an_interrupt_inside_exec(tmp_path):
    """`python -m asvnav` interrupted while exec() of a string runs: exit code 130 and
    "interrupted", not death by SIGINT (CPython's stale unhandled-interrupt note; the race
    of the demo's Ctrl-C test)."""
    import subprocess
    import sys
    from pathlib import Path

    (tmp_path / "interrupt_shim.py").write_text(_SHIM)
    repo = str(Path(__file__).resolve().parent.parent)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [repo, *filter(None, [os.environ.get("PYTHONPATH")])])}
    r = subprocess.run([sys.executable, "-m", "interrupt_shim"], cwd=tmp_path, env=env,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 130, (r.returncode, r.stderr)
    assert r.stderr.strip() == "interrupted"


def test_a_bad_current_predictor_file_is_one_line(tmp_path, scenario, capsys):
    bad = tmp_path / "c.npz"
    bad.write_bytes(b"PK\x03\x04 not a zip")
    rc, err = run(["evaluate", "--scenarios", str(scenario), "--policy", "apf+shield",
                   "--shield-current-model", str(bad), "--out", str(tmp_path / "r.json")],
                  capsys)
    assert rc == 2  # refused before any work
    assert "not a current-predictor file" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "r.json").exists()


def test_a_lost_ray_head_exits_3_as_documented(monkeypatch, capsys):
    """docs/cluster.md: losing the Ray head ends a command with code 3, whether the
    watchdog sees it or a Ray call reports it (HeadLostError); other errors stay 2."""
    import asvnav.policies.commands as pc
    from asvnav.cli import main
    from asvnav.cluster import HeadLostError

    def lost(args):
        raise HeadLostError("lost the Ray cluster while 3 of 5 tasks were unfinished")

    monkeypatch.setattr(pc, "cmd_evaluate", lost)
    assert main(["evaluate", "--scenarios", "paper:obstacles", "--policy", "apf"]) == 3
    assert capsys.readouterr().err == ("asvnav: error: lost the Ray cluster while 3 of 5 "
                                       "tasks were unfinished\n")
    assert UserError.exit_code == 2



@pytest.mark.parametrize("argv", [
    ["evaluate", "--scenarios", "x", "--policy", "apf", "extra\n\x1b[2Jword"],
    ["sim", "run", "--scenario", "x", "--bogus\x1b]0;t\x07"],
    ["evaluate", "--levels", "1\n2", "--scenarios", "x", "--policy", "apf"],
])
def test_usage_errors_quote_the_words_escaped(argv, capsys):
    """argparse's own usage errors quote the user's words: a word with a line break or a
    terminal escape is printed escaped, in one error line after the usage."""
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    last = err.rstrip("\n").split("\n")[-1]
    assert last.startswith("asvnav") and ": error: " in last, err
    assert "\x1b" not in err and (r"\x1b" in last or r"\n" in last), err


def test_a_bad_ray_reconnect_timeout_is_one_line(monkeypatch, capsys):
    """Ray's reconnect-timeout variable, which the head watchdog reads, set to a word, NaN
    or a negative number: a one-line error before Ray starts (it was a traceback)."""
    import asvnav.cluster as cluster

    def no_ray():
        raise AssertionError("Ray must not be started")

    monkeypatch.setattr(cluster, "import_ray", no_ray)
    for bad in ["abc", "nan", "-5", "inf", "1e\n9"]:
        monkeypatch.setenv(cluster.RECONNECT_TIMEOUT_ENV, bad)
        with pytest.raises(UserError) as exc:
            with cluster.connect("local"):
                pass
        text = str(exc.value)
        assert cluster.RECONNECT_TIMEOUT_ENV in text and "\n" not in text, text
        assert "positive number of seconds" in text
    monkeypatch.setenv(cluster.RECONNECT_TIMEOUT_ENV, "12.5")
    assert cluster.reconnect_timeout_s() == 12.5
    monkeypatch.delenv(cluster.RECONNECT_TIMEOUT_ENV)
    assert cluster.reconnect_timeout_s() == 60.0


@pytest.mark.parametrize("fails", ["nodes", "put", "remote"])
def test_a_ray_head_lost_while_work_is_sent_is_head_lost(monkeypatch, fails):
    """The loss of the head while a map call sends its work (the ledger actor, the
    function, the tasks), not only while it waits, is a HeadLostError (exit code 3). A
    stand-in for Ray's module: the real loss is tests/test_cluster_ray.py's."""
    import types

    import asvnav.cluster as cluster

    class SystemError_(Exception):
        pass

    class TaskError(Exception):
        pass

    def maybe_fail(where):
        if where == fails:
            raise ConnectionError("GCS at 127.0.0.1:6379 is unreachable")

    class Remote:
        def remote(self, *args):
            maybe_fail("remote")
            return object()

        def options(self, **kw):
            return self

    def nodes():
        maybe_fail("nodes")
        return [{"NodeID": "ab" * 28, "Alive": True, "Resources": {"node:__internal_head__": 1}}]

    def put(obj):
        maybe_fail("put")
        return obj

    cancelled = []
    fake = types.SimpleNamespace(
        exceptions=types.SimpleNamespace(RaySystemError=SystemError_, RayTaskError=TaskError),
        remote=lambda *a, **kw: (lambda f: Remote()), nodes=nodes, put=put,
        cancel=cancelled.append,
        get_runtime_context=lambda: types.SimpleNamespace(get_node_id=lambda: "ab" * 28))
    monkeypatch.setattr(cluster, "import_ray", lambda: fake)
    with pytest.raises(cluster.HeadLostError, match=r"while 3 of 3 tasks were unfinished "
                       r"\(ConnectionError\)") as exc:
        cluster.RayExecutor().map(len, [[1], [2], [3]])
    assert exc.value.exit_code == 3
    if fails == "remote":  # what was sent before the loss is cancelled (none here)
        assert cancelled == []


def test_file_names_in_normal_output_are_printed_escaped(tmp_path, capsys):
    """A trace file or a model file named with a line break and a terminal escape: the
    lines that name it (not only the errors) print it escaped, one line each."""
    import shutil
    from pathlib import Path

    data = Path(__file__).parent / "data"
    evil = "evil\x1b[31mRED\nfake"
    trace = tmp_path / f"{evil}.json.gz"
    shutil.copy(data / "traces_seed101.json.gz", trace)
    models = Path(__file__).parents[1] / "models"
    model = tmp_path / f"{evil}.onnx"
    shutil.copy(models / "dqn.onnx", model)
    for argv in (["sim", "verify-trace", str(trace)], ["model", "info", str(model)],
                 ["model", "compare", str(model), str(model), "--n", "20", "--no-progress"]):
        capsys.readouterr()
        assert main(argv) == 0, argv
        out = capsys.readouterr().out
        assert "\x1b" not in out and "\nfake" not in out, (argv, out)
        assert r"evil\x1b[31mRED\nfake" in out, (argv, out)


def test_sim_convert_past_the_file_limit_is_one_line(tmp_path, capsys, monkeypatch):
    """Scenarios too many for one file of the format (its readers' size limit, made small
    here): one line, no file (it was a ScenarioError traceback, exit 1)."""
    from asvnav.sim import files

    monkeypatch.setattr(files, "MAX_FILE_BYTES", 400_000)  # the set is 307 kB gzipped
    rc, err = run(["sim", "convert", "paper:obstacles", "--format", "reference", "--out",
                   str(tmp_path / "all.json")], capsys)
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "bytes" in err, err
    assert not (tmp_path / "all.json").exists()
