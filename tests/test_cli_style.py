"""One CLI style: Zenoh flags named alike everywhere, ZENOH_CONFIG, encodings on the wire,
summaries on stdout, --no-progress, -v after the subcommand, --exit-code, and `sim run`
registered by the bridge (the simulator core imports nothing from it)."""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from asvnav import protocol as P
from asvnav.cli import build_parser, main

ROOT = Path(__file__).resolve().parents[1]


def _all_parsers() -> dict[str, argparse.ArgumentParser]:
    """Every command and subcommand parser, by its `asvnav ...` path."""
    out: dict[str, argparse.ArgumentParser] = {}

    def walk(prefix: str, parser: argparse.ArgumentParser) -> None:
        for a in parser._actions:
            if isinstance(a, argparse._SubParsersAction):
                for name, p in a.choices.items():
                    out[f"{prefix} {name}"] = p
                    walk(f"{prefix} {name}", p)

    walk("asvnav", build_parser())
    return out


def _options(p: argparse.ArgumentParser) -> set[str]:
    return {s for a in p._actions for s in a.option_strings}


def test_zenoh_options_have_the_same_names_on_every_command() -> None:
    parsers = _all_parsers()
    zenoh_cmds = {n: p for n, p in parsers.items() if "--connect" in _options(p)}
    assert {"asvnav vessel", "asvnav sim run", "asvnav fleet keys issue"} <= set(zenoh_cmds)
    for name, p in zenoh_cmds.items():  # a Zenoh mode option is --zenoh-mode everywhere
        assert "--zenoh-mode" in _options(p), name
        assert not re.search(r"--mode \{peer", p.format_help()), name
    for name, p in zenoh_cmds.items():
        if "--zenoh-config" in _options(p):  # commands that open a session: the same set
            for flag in ("--connect", "--listen", "--no-multicast-scouting",
                         "--multicast-scouting"):
                assert flag in _options(p), (name, flag)
    vessel = parsers["asvnav vessel"]
    base = ["--id", "0", "--run", "r", "--policy", "apf"]
    assert vessel.parse_args([*base, "--zenoh-mode", "client"]).zenoh_mode == "client"
    assert vessel.parse_args([*base, "--mode", "client"]).zenoh_mode == "client"  # old name
    assert not re.search(r"--mode\b", vessel.format_help())  # a hidden alias
    assert parsers["asvnav sim run"].parse_args(
        ["--level", "0", "--zenoh-mode", "router", "--mode", "realtime"]).mode == "realtime"


def test_zenoh_config_env_var_is_read_and_the_option_wins(tmp_path: Path,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    from asvnav.errors import UserError
    from asvnav.sim_bridge.run import add_bridge_zenoh_args, zenoh_config
    from asvnav.zenoh_session import add_zenoh_args, config_from_args

    env_file = tmp_path / "env.json5"
    env_file.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:9"] } }')
    opt_file = tmp_path / "opt.json5"
    opt_file.write_text('{ mode: "peer" }')
    vessel = argparse.ArgumentParser()
    add_zenoh_args(vessel)
    bridge = argparse.ArgumentParser()
    add_bridge_zenoh_args(bridge)
    monkeypatch.setenv("ZENOH_CONFIG", str(env_file))
    for parser, build in ((vessel, config_from_args), (bridge, zenoh_config)):
        cfg = build(parser.parse_args([]))
        assert json.loads(cfg.get_json("mode")) == "client"
        assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/127.0.0.1:9"]
        cfg = build(parser.parse_args(["--zenoh-config", str(opt_file)]))
        assert json.loads(cfg.get_json("mode")) == "peer"
        cfg = build(parser.parse_args(["--zenoh-mode", "peer"]))  # overrides apply on top
        assert json.loads(cfg.get_json("mode")) == "peer"
    monkeypatch.setenv("ZENOH_CONFIG", str(tmp_path / "missing.json5"))
    with pytest.raises(UserError, match="missing.json5"):
        config_from_args(vessel.parse_args([]))
    monkeypatch.delenv("ZENOH_CONFIG")
    # without either, Zenoh's defaults (no file): the mode is left unset
    assert json.loads(config_from_args(vessel.parse_args([])).get_json("mode")) is None


def test_verbose_is_accepted_after_the_subcommand(tmp_path: Path) -> None:
    parser = build_parser(["sim", "generate"])
    args = parser.parse_args(["-v", "sim", "generate", "--out", "x.json", "-vv"])
    assert args.verbose + args.verbose_sub == 3
    for name, p in _all_parsers().items():
        assert "-v" in _options(p), name
    res = subprocess.run([sys.executable, "-m", "asvnav", "sim", "generate", "--out",
                          str(tmp_path / "s.json"), "-vv"], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert "wrote 1 scenario(s)" in res.stdout  # a summary on stdout


def test_sim_run_is_registered_by_the_bridge_and_the_core_does_not_import_it() -> None:
    assert "asvnav sim run" in _all_parsers()
    code = ("import sys, pkgutil, importlib, asvnav.sim as S\n"
            "for m in pkgutil.iter_modules(S.__path__):\n"
            "    importlib.import_module('asvnav.sim.' + m.name)\n"
            "print(sorted(k for k in sys.modules if k.startswith('asvnav.sim_bridge')))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "[]"
    for path in (ROOT / "asvnav" / "sim").glob("*.py"):
        assert "sim_bridge" not in path.read_text().replace(
            "asvnav.sim_bridge.commands adds it", ""), path


def test_sim_run_summary_on_stdout_and_exit_code(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    base = ["sim", "run", "--level", "0", "--policy", "apf", "--time-limit", "3"]
    assert main([*base, "--out", str(tmp_path / "a.mcap")]) == 0
    out, err = capsys.readouterr()
    assert "episode failed" in out and "wrote" in out and "episode failed" not in err
    assert main([*base, "--out", str(tmp_path / "b.mcap"), "--exit-code"]) == 1
    capsys.readouterr()
    assert main([*base, "--out", str(tmp_path / "c.mcap"), "--json", "--exit-code"]) == 1
    out, err = capsys.readouterr()
    assert json.loads(out)["success"] is False  # stdout carries only the record
    assert "episode failed" in err
    # a run that succeeds exits 0 with --exit-code
    assert main(["sim", "run", "--level", "0", "--seed", "1", "--policy", "apf", "--out",
                 str(tmp_path / "d.mcap"), "--exit-code"]) == 0
    assert "episode succeeded" in capsys.readouterr().out


def test_demo_exit_code_when_the_episode_fails(tmp_path: Path) -> None:
    res = subprocess.run(
        [sys.executable, "-m", "asvnav", "demo", "--scenario", "paper:no-obstacles:0",
         "--policy", "apf", "--time-limit", "2", "--out", str(tmp_path / "d.png"),
         "--exit-code"], capture_output=True, text=True, timeout=300)
    assert res.returncode == 1, res.stdout + res.stderr
    assert "0/3 vessels reached their goal" in res.stdout


def test_no_progress_on_every_command_with_a_bar(tmp_path: Path) -> None:
    parsers = _all_parsers()
    for name in ("asvnav train", "asvnav evaluate", "asvnav experiment",
                 "asvnav sim generate", "asvnav safety", "asvnav sim run", "asvnav demo",
                 "asvnav export", "asvnav import-reference", "asvnav model compare"):
        assert "--no-progress" in _options(parsers[name]), name
    cmd = [sys.executable, "-m", "asvnav", "evaluate", "--scenarios", "paper:no-obstacles",
           "--limit", "2", "--policy", "apf", "--workers", "1", "--time-limit", "3"]
    with_bar = subprocess.run([*cmd, "--out", str(tmp_path / "a.json")], capture_output=True,
                              text=True)
    assert with_bar.returncode == 0, with_bar.stderr
    assert "evaluate apf" in with_bar.stderr  # tqdm's bar
    quiet = subprocess.run([*cmd, "--out", str(tmp_path / "b.json"), "--no-progress"],
                           capture_output=True, text=True)
    assert quiet.returncode == 0, quiet.stderr
    assert "evaluate apf" not in quiet.stderr


def _stderr_on_a_terminal(cmd: list[str], timeout: float = 300.0) -> str:
    """Run `cmd` with its stderr on a pty (160 columns: tqdm draws nothing at width 0), with
    every tqdm refresh drawn (TQDM_MININTERVAL=0); returns what it wrote there. Fails on a
    non-zero exit or past `timeout` seconds."""
    import fcntl
    import os
    import pty
    import select
    import struct
    import termios

    env = {k: v for k, v in os.environ.items() if not k.startswith("TQDM_")}
    env["TQDM_MININTERVAL"] = "0"  # every step drawn: the bar's last state is on the pty
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 160, 0, 0))
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=slave, env=env)
    os.close(slave)
    chunks = []
    deadline = time.monotonic() + timeout
    try:
        while time.monotonic() < deadline:
            ready, _, _ = select.select([master], [], [], 1.0)
            if not ready:
                if proc.poll() is not None:
                    break
                continue
            try:
                data = os.read(master, 65536)
            except OSError:  # EIO: the child closed its end
                break
            if not data:
                break
            chunks.append(data)
        else:
            raise AssertionError(f"{cmd[3:5]} did not end in {timeout:.0f} s")
    finally:
        os.close(master)
        if proc.poll() is None:
            proc.kill()
    shown = b"".join(chunks).decode("utf-8", errors="replace")
    assert proc.wait(timeout=60) == 0, shown
    return shown


def _stderr_in_a_pipe(cmd: list[str]) -> str:
    """Run `cmd` with its stderr in a pipe; returns it. Fails on a non-zero exit."""
    import os

    env = {k: v for k, v in os.environ.items() if not k.startswith("TQDM_")}
    env["TQDM_MININTERVAL"] = "0"
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert res.returncode == 0, res.stderr
    return res.stderr


def test_sim_run_draws_its_step_bar_on_a_terminal_only(tmp_path: Path) -> None:
    """`sim run` (and `demo`, through the same options) draws a bar of the episode's steps
    when stderr is a terminal (a pty here), none with --no-progress, and none into a pipe
    or a log file."""
    cmd = [sys.executable, "-m", "asvnav", "sim", "run", "--level", "1", "--seed", "3",
           "--policy", "apf", "--time-limit", "40", "--run", "bar-test", "--overwrite",
           "--out", str(tmp_path / "r.mcap")]
    shown = _stderr_on_a_terminal(cmd)
    assert re.search(r"bar-test: +0%\|.*\| *0/40 ", shown)  # drawn at the start
    assert re.search(r"bar-test: +100%\|.*\| *40/40 .*4/4 vessels under way", shown)
    bar = re.compile(r"bar-test: +\d+%\|")
    assert not bar.search(_stderr_on_a_terminal([*cmd, "--no-progress"]))
    assert "bar-test:" not in _stderr_in_a_pipe(cmd)


def test_export_draws_its_stage_bar_on_a_terminal_only(
        tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """`import-reference --int8` (and `export`, through the same bar) draws each stage of
    the export, in order, on a terminal; nothing with --no-progress or into a pipe (here
    pytest's capture, in this process)."""
    from asvnav.export.onnx_export import export_stages

    cmd = [sys.executable, "-m", "asvnav", "import-reference",
           str(ROOT / "tests" / "data" / "reference_pretrained" / "DQN"), "--int8"]
    shown = _stderr_on_a_terminal([*cmd, "--out", str(tmp_path / "a.onnx")])
    stages = export_stages("dqn", int8=True)
    drawn = re.findall(r"([a-z0-9 ]+): (\d+)/(\d+) stages \|", shown)
    last = {name: (int(done), int(total)) for name, done, total in drawn}
    assert [name for name in last if name in stages] == list(stages), drawn
    assert all(last[name] == (i, len(stages)) for i, name in enumerate(stages)), last
    assert last["done"] == (len(stages), len(stages))
    assert "stages |" not in _stderr_on_a_terminal(
        [*cmd, "--out", str(tmp_path / "b.onnx"), "--no-progress"])
    assert main([*cmd[3:], "--out", str(tmp_path / "c.onnx")]) == 0
    assert "stages |" not in capsys.readouterr().err


def test_model_compare_draws_its_decision_bar_on_a_terminal_only() -> None:
    """`model compare` counts both models' decisions (2 x --n) on a terminal; nothing with
    --no-progress or into a pipe, where --json's line is all there is."""
    models = ROOT / "models"
    cmd = [sys.executable, "-m", "asvnav", "model", "compare", str(models / "iqn.onnx"),
           str(models / "iqn-int8.onnx"), "--n", "2500"]
    shown = _stderr_on_a_terminal(cmd)
    counts = [int(n) for n in re.findall(r"compare: +\d+%\|.*?\| *(\d+)/5000 ", shown)]
    assert counts and counts == sorted(counts) and counts[-1] == 5000, shown
    assert 1000 in counts and 3500 in counts  # every 1,000, and a model's last 500
    assert "compare:" not in _stderr_on_a_terminal([*cmd, "--no-progress"])
    assert "compare:" not in _stderr_in_a_pipe([*cmd, "--json"])


def test_publications_carry_zenoh_encodings(tmp_path: Path) -> None:
    """Observations and the episode message from the bridge's ZenohVessels, and an action
    from a real `asvnav vessel` process, over loopback."""
    import zenoh

    from asvnav.sim_bridge.processes import VesselFleet, free_tcp_port, vessel_command
    from asvnav.sim_bridge.zenoh_vessels import ZenohVessels
    from asvnav.zenoh_session import build_config

    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    run = f"enc{int(time.time() * 1000) % 10**9}"
    bridge = zenoh.open(build_config(mode="peer", listen=[endpoint], multicast_scouting=False))
    probe = zenoh.open(build_config(mode="peer", connect=[endpoint], multicast_scouting=False))
    got: dict[str, str] = {}
    cond = threading.Condition()

    def on_sample(sample: zenoh.Sample) -> None:
        kind = str(sample.key_expr).rsplit("/", 1)[-1]
        with cond:
            got.setdefault(kind, str(sample.encoding))
            cond.notify_all()

    subs = [probe.declare_subscriber(f"asvnav/{run}/**", on_sample)]
    fleet = VesselFleet(log_dir=tmp_path / "logs")
    try:
        vessels = ZenohVessels(bridge, run, 1)
        fleet.start("vessel0", vessel_command(0, run, "apf", [endpoint]))
        vessels.wait_ready(120.0)  # the vessel's liveliness token
        # Step until the probe has seen an action too, not only the bridge: the vessel's
        # subscriber may lag its token, and the probe gets the vessel's actions over a link
        # of its own to the vessel (peers learn of each other from the bridge; a loaded
        # machine once took longer than the first answered step to make that link)
        decisions = []
        end = time.monotonic() + 60
        step = 0
        while time.monotonic() < end:
            decisions = vessels.decide(step, [0], np.zeros((1, 39)), time.monotonic() + 5.0,
                                       wait_all=True)
            step += 1
            with cond:
                if decisions[0].source == "vessel" and cond.wait_for(
                        lambda: "action" in got, 0.5):
                    break
        assert decisions and decisions[0].source == "vessel", fleet.log_tail("vessel0")
        vessels.end("done", {"steps": step})
        with cond:
            assert cond.wait_for(lambda: {"obs", "action", "episode"} <= set(got), 30), \
                (got, fleet.log_tail("vessel0"))
        assert got["obs"] == "application/octet-stream;asvnav.obs"
        assert got["action"] == "application/octet-stream;asvnav.action"
        assert got["episode"] == "application/json"
        vessels.close()
    finally:
        fleet.stop()
        for s in subs:
            s.undeclare()
        probe.close()
        bridge.close()
    assert P.episode_key(run).endswith("/episode")
