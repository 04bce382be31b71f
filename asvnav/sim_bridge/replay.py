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
import json
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from asvnav.sim.layout import OBS_DIM, action_energy
from asvnav.sim.scenario import Scenario, scenario_from_dict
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
    """The file ends before its footer (the writer was killed or the file was cut)."""
    error: str | None = None
    """What stopped the reading early, if anything."""
    messages: int = 0
    topics: dict[str, int] = field(default_factory=dict)
    schemas: dict[str, str] = field(default_factory=dict)
    """topic -> schema name."""

    @property
    def scenario(self) -> Scenario:
        """The logged scenario (from the scenario.json attachment, floats exact)."""
        raw = self.attachments.get("scenario.json")
        if raw is None:
            raise RunLogError(f"{self.path}: no scenario.json attachment")
        return scenario_from_dict(json.loads(raw), source=f"{self.path}:scenario.json")

    @property
    def config(self) -> dict[str, Any]:
        """The resolved run configuration (config.json attachment)."""
        raw = self.attachments.get("config.json")
        return json.loads(raw) if raw else {}

    @property
    def last_step(self) -> int:
        """Highest step with a logged state (0: only the initial state)."""
        return max(self.states) if self.states else -1


def _decode(topic: str, data: bytes, run: RunLog) -> None:
    msg = json.loads(data)
    if topic == R.TOPIC_STATE:
        n = len(msg["ids"])
        msg["exact"] = np.frombuffer(base64.b64decode(msg["exact"]), dtype="<f8").reshape(n, 6)
        run.states[int(msg["step"])] = msg
    elif topic == R.TOPIC_OBS:
        k = len(msg["ids"])
        msg["obs"] = np.frombuffer(base64.b64decode(msg["obs"]), dtype="<f8").reshape(k, OBS_DIM)
        run.observations[int(msg["step"])] = msg
    elif topic == R.TOPIC_ACTION:
        run.actions[int(msg["step"])] = msg
    elif topic == R.TOPIC_REWARD:
        run.rewards[int(msg["step"])] = msg
    elif topic == R.TOPIC_EVENT:
        run.events.append(msg)
    elif topic == R.TOPIC_EPISODE:
        run.episode = msg


def read_run(path: str | os.PathLike[str]) -> RunLog:
    """Read an asvnav run log; tolerate a truncated file (read what is there, flag it).

    Raises RunLogError if the file is missing or not an MCAP file at all.
    """
    from mcap.exceptions import InvalidMagic, McapError
    from mcap.records import Attachment, Channel, Footer, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader

    p = Path(path)
    run = RunLog(path=p)
    try:
        fh = open(p, "rb")  # noqa: SIM115 - closed below
    except OSError as exc:
        raise RunLogError(f"{p}: cannot open: {exc.strerror or exc}") from None
    schemas: dict[int, str] = {}
    channels: dict[int, str] = {}
    footer = False
    with fh:
        reader = StreamReader(fh, skip_magic=False)
        try:
            for rec in reader.records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec.name
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec.topic
                    run.schemas[rec.topic] = schemas.get(rec.schema_id, "")
                elif isinstance(rec, Message):
                    topic = channels.get(rec.channel_id, "")
                    run.messages += 1
                    run.topics[topic] = run.topics.get(topic, 0) + 1
                    _decode(topic, rec.data, run)
                elif isinstance(rec, Metadata):
                    run.metadata[rec.name] = dict(rec.metadata)
                elif isinstance(rec, Attachment):
                    run.attachments[rec.name] = bytes(rec.data)
                elif isinstance(rec, Footer):
                    footer = True
        except InvalidMagic as exc:
            if run.messages == 0 and not run.attachments:
                raise RunLogError(f"{p}: not an MCAP file ({exc})") from None
            run.error = f"bad magic: {exc}"
        except (McapError, EOFError, ValueError, KeyError, OSError, Exception) as exc:
            # a cut file ends in the middle of a record; anything after is unreadable
            run.error = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    if not footer:
        run.truncated = True
        if run.error is None:
            run.error = "the file ends before its footer"
    if "scenario.json" not in run.attachments:
        raise RunLogError(f"{p}: not an asvnav run log (no scenario.json attachment)"
                          + (f"; reading stopped: {run.error}" if run.error else ""))
    return run


def episode_from_log(run: RunLog, decimals: int = 3) -> dict[str, Any]:
    """The episode record (shape of `asvnav evaluate`'s episodes entries) from the steps.

    Built from the logged states, actions and reward flags alone, so it works on a truncated
    log too: if the log ends before the episode, vessels still under way are "unfinished"
    and the record says "truncated": true.
    """
    from asvnav.sim_bridge.engine import episode_record

    sc = run.scenario
    n = sc.n_vessels
    steps = np.zeros(n, dtype=np.int64)
    energy = np.zeros(n)
    outcome = ["" for _ in range(n)]
    s0 = run.states.get(0)
    if s0 is None:
        start = sc.start
    else:
        start = s0["exact"][:, :2]
    traj: list[list[list[float]]] = [[start[i].tolist()] for i in range(n)]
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
        for k, i in enumerate(ids):
            traj[i].append(nxt["exact"][i, :2].tolist())
            if rw is not None:
                if rw["collision"][k]:
                    outcome[i] = "collision"
                elif rw["reached"][k]:
                    outcome[i] = "goal"
                elif rw["truncated"][k]:
                    outcome[i] = "timeout"
    index = int(run.config.get("index", 0) or 0)
    record = episode_record(sc, index, outcome, steps, energy, traj, decimals)
    if run.truncated and run.episode is None:
        # the log ends before the episode did: vessels still under way did not time out
        for i, vessel in enumerate(record["vessels"]):
            if not outcome[i]:
                vessel["outcome"] = "unfinished"
        record["timeouts"] = sum(v["outcome"] == "timeout" for v in record["vessels"])
        record["unfinished"] = sum(v["outcome"] == "unfinished" for v in record["vessels"])
        record["truncated"] = True
    return record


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

    sc = run.scenario
    n = sc.n_vessels
    time_limit = int(run.config.get("time_limit", 360))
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
    if checked == 0 and not run.actions:
        return VerifyReport(True, 0, "no steps logged (only the initial state was checked)")
    return VerifyReport(True, checked, f"all {checked} logged steps match the re-simulation "
                        "bit for bit")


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
    return ", ".join([first["model_id"]] + [f"{e['model_id']} from step {e['from_step']}"
                                            for e in rest])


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
    lat = latency_stats(run)
    n_events: dict[str, int] = {}
    for ev in run.events:
        n_events[ev["type"]] = n_events.get(ev["type"], 0) + 1
    status = "succeeded" if rec["success"] else "failed"
    if run.truncated and run.episode is None:
        status = "unfinished (log truncated)"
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
    for ev in run.events:
        if ev["type"] in ("run_started", "goal"):
            continue
        who = "" if ev.get("vessel") is None else f" vessel {ev['vessel']}"
        lines.append(f"  step {ev['step']:4d} {ev['type']}{who}: {ev.get('detail', '')}")
    lines.append(f"decision latency: {_pct(lat['decision_all'])}")
    lines.append(f"round trip:       {_pct(lat['round_trip_all'])}")
    return "\n".join(lines)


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
    step_s = float(run.config.get("period", 0.5)) if run.config.get("mode") == "realtime" \
        else 0.5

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
    out.parent.mkdir(parents=True, exist_ok=True)
    anim.save(out, writer=PillowWriter(fps=fps))
    plt.close(fig)
    return out
