"""The bridge's episode loop: one scenario, one simulator, actions from a source, a recorder.

The loop is the same for vessels over Zenoh (`asvnav.sim_bridge.zenoh_vessels`) and for
in-process policies (`PolicySource`): per step, the observations of the active vessels go to
the source, which returns one `Decision` per vessel (a fallback HOLD for a vessel that did not
answer in time); the simulator applies them; the recorder logs everything.

Modes:
- lockstep: the source returns as soon as every active vessel answered, or at the action
  deadline (`action_timeout`); the episode runs as fast as the slowest vessel.
- realtime: fixed period (0.5 s): observations go out at the start of each period and the
  action received for that step by its end is used; a vessel that missed gets the fallback.

The episode record has the shape of one entry of `asvnav evaluate`'s episodes list
(`asvnav.policies.evaluate.rollout`), trajectories included.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from asvnav.policies.base import Policy
from asvnav.policies.evaluate import collision_kinds
from asvnav.sim.batch import EVAL_TIME_LIMIT, BatchSim
from asvnav.sim.layout import HOLD_ACTION, N_ACTIONS, action_energy
from asvnav.sim.scenario import Scenario
from asvnav.sim_bridge.interrupt import raise_if_interrupted
from asvnav.sim_bridge.recorder import RunRecorder

log = logging.getLogger(__name__)

MODES = ("lockstep", "realtime")
FALLBACK_ACTION = HOLD_ACTION
#: `action_energy` of every action index, [N_ACTIONS] (the same values, without building the
#: action table on every step).
ACTION_ENERGY = action_energy(np.arange(N_ACTIONS))
#: GIL switch interval (s) while an episode runs (Python's default is 0.005).
SWITCH_INTERVAL = 1e-4


class StepProfile:
    """Where a bridge step's time goes: wall and main-thread CPU time per phase (ns).

    Phases, in step order: observe (the active vessels' observations), publish (encode and
    put them), record (the recorder, while the vessels think), wait (for the actions),
    decode (the actions into decisions), events (source events, fallbacks, safety-layer
    interventions), simulate (`BatchSim.step`), bookkeep (outcomes, trails, the deferred
    recording). `mark(phase)` closes the phase that ran since the previous mark. Opt in:
    `run_episode(profile=...)` (the marks cost two clock reads each).
    """

    PHASES = ("observe", "publish", "record", "wait", "decode", "events", "simulate",
              "bookkeep")

    def __init__(self) -> None:
        self.wall_ns = np.zeros(len(self.PHASES), dtype=np.int64)
        """Wall time per phase (ns), summed over the profiled steps."""
        self.cpu_ns = np.zeros(len(self.PHASES), dtype=np.int64)
        """Main-thread CPU time per phase (ns), summed over the profiled steps."""
        self.steps = 0
        self._wall = 0
        self._cpu = 0

    def begin(self) -> None:
        """A step starts."""
        self.steps += 1
        self._wall = time.perf_counter_ns()
        self._cpu = time.thread_time_ns()

    def mark(self, phase: int) -> None:
        """The phase with index `phase` (of PHASES) ends now."""
        w, c = time.perf_counter_ns(), time.thread_time_ns()
        self.wall_ns[phase] += w - self._wall
        self.cpu_ns[phase] += c - self._cpu
        self._wall, self._cpu = w, c

    def add(self, other: StepProfile) -> None:
        """Add another profile's sums to this one."""
        self.wall_ns += other.wall_ns
        self.cpu_ns += other.cpu_ns
        self.steps += other.steps


OBSERVE, PUBLISH, RECORD, WAIT, DECODE, EVENTS, SIMULATE, BOOKKEEP = range(8)


class StartTimeout(RuntimeError):
    """Not every expected vessel showed up in time; `missing` lists their ids."""

    def __init__(self, missing: Sequence[int], timeout: float, run: str,
                 detail: str = "") -> None:
        self.missing = sorted(missing)
        super().__init__(
            f"run {run}: vessel(s) {', '.join(map(str, self.missing))} did not show up within "
            f"{timeout:g} s (start them with `asvnav vessel --run {run} --id <id>`)"
            + (f"; {detail}" if detail else ""))


@dataclass(slots=True)
class Decision:
    """What a vessel decided for one step (or the fallback the bridge applied instead)."""

    action: int
    source: str
    """"vessel" (over Zenoh), "policy" (in process) or "fallback"."""
    model_id: str = ""
    decision_latency_s: float | None = None
    """Time the vessel spent deciding (its own measure)."""
    round_trip_s: float | None = None
    """From the observation leaving the bridge to the action arriving (bridge clock)."""
    reason: str = ""
    """Why a fallback was applied."""
    shield: dict[str, Any] | None = None
    """A safety layer's intervention (it changed the base policy's action): base_action,
    none_safe and, where known, the predicted clearance of each action (m)."""


def shield_details(info: dict[str, np.ndarray], i: int) -> dict[str, Any] | None:
    """The intervention details of row i of a shielded policy's `act_with_info` info, or
    None if the layer did not change that decision."""
    changed = info.get("shield_changed")
    if changed is None or not bool(changed[i]):
        return None
    return {"base_action": int(info["base_action"][i]),
            "none_safe": bool(info["shield_none_safe"][i]),
            "clearance": [round(float(c), 3) for c in info["shield_clearance"][i]]}


@dataclass(slots=True)
class SourceEvent:
    """Something the action source noticed: a vessel lost or (re)joined, a model swap."""

    type: str
    vessel: int | None
    detail: str = ""


class ActionSource(Protocol):
    """Where decisions come from."""

    def decide(self, step: int, ids: Sequence[int], obs: np.ndarray, deadline: float,
               wait_all: bool, while_waiting: Callable[[], None] | None = None
               ) -> list[Decision]:
        """One decision per id. obs: float [k, 39] for the k ids.

        deadline: `time.monotonic()` value by which to give up; wait_all: return as soon as
        every vessel answered (lockstep) instead of waiting for the deadline (realtime);
        while_waiting: called once the observations are out, before waiting (the bridge
        records the previous step there, while the vessels think).
        """
        ...

    def events(self) -> list[SourceEvent]:
        """Events since the last call (drained)."""
        ...

    def end(self, reason: str, info: dict[str, Any]) -> None:
        """The episode is over: tell the vessels."""
        ...


class PolicySource:
    """Decisions from an in-process policy, batched over the active vessels like `rollout`."""

    def __init__(self, policy: Policy, episode_index: int = 0) -> None:
        """policy: any asvnav Policy; episode_index: first key of keyed policies (the
        scenario index, as `asvnav evaluate` keys it). A policy with memory is reset."""
        self.policy = policy
        self.episode_index = int(episode_index)
        self.model_id = str(getattr(policy, "model_id", "") or getattr(policy, "name", ""))
        if hasattr(policy, "reset"):
            policy.reset()

    def decide(self, step: int, ids: Sequence[int], obs: np.ndarray, deadline: float,
               wait_all: bool, while_waiting: Callable[[], None] | None = None
               ) -> list[Decision]:
        """Actions for obs [k, 39] in one batched call (decision latency = that call / k)."""
        if while_waiting is not None:
            while_waiting()
        t0 = time.perf_counter()
        info: dict[str, np.ndarray] = {}
        if hasattr(self.policy, "act_keyed"):
            idx = np.asarray(ids, dtype=np.int64)
            keys = np.column_stack([np.full(len(idx), self.episode_index), idx,
                                    np.full(len(idx), step)]).astype(np.int64)
            if hasattr(self.policy, "last_changed"):  # a safety layer: keep its details
                acts, info = self.policy.act_with_info(obs, keys)  # type: ignore[call-arg]
            else:
                acts = self.policy.act_keyed(obs, keys)
        else:
            acts = self.policy.act(obs)
        dt = (time.perf_counter() - t0) / max(1, len(ids))
        return [Decision(int(a), "policy", self.model_id, dt, dt,
                         shield=shield_details(info, i) if info else None)
                for i, a in enumerate(acts)]

    def events(self) -> list[SourceEvent]:
        """In-process policies never get lost."""
        return []

    def end(self, reason: str, info: dict[str, Any]) -> None:
        """Nothing to tell."""


@dataclass
class EpisodeResult:
    """The outcome of `run_episode`."""

    record: dict[str, Any]
    """Episode record, as one entry of `asvnav evaluate`'s episodes."""
    steps: int
    step_times: list[float] = field(default_factory=list)
    """Wall time of every step (s): decide + simulate + record."""
    step_vessels: list[int] = field(default_factory=list)
    """Active vessels at every step."""
    fallbacks: int = 0
    interventions: int = 0
    """Decisions a safety layer changed."""
    reason: str = ""


def episode_record(scenario: Scenario, index: int, outcome: Sequence[str],
                   steps: np.ndarray, energy: np.ndarray,
                   trajectories: Sequence[Sequence[Sequence[float]]] | None,
                   decimals: int = 3, collision_with: Sequence[str] | None = None,
                   interventions: np.ndarray | None = None) -> dict[str, Any]:
    """Build the `rollout`-shaped record of one episode.

    outcome: [n] "goal"/"collision"/"timeout" ("" counts as timeout); steps: int [n];
    energy: float [n]; trajectories: per vessel [T_i, 2] positions (start included) or None;
    collision_with: [n] "obstacle"/"vessel"/"both"/"" per vessel; interventions: int [n]
    decisions a safety layer changed.
    """
    vessels = []
    for r in range(scenario.n_vessels):
        vp = scenario.vessel_params(r)
        rec: dict[str, Any] = {
            "outcome": outcome[r] or "timeout",
            "steps": int(steps[r]),
            "time": float(steps[r] * (vp.dt * vp.n_sub)),
            "energy": float(round(energy[r], 9)),
        }
        if collision_with is not None and collision_with[r]:
            rec["collision_with"] = collision_with[r]
        if interventions is not None and interventions[r]:
            rec["interventions"] = int(interventions[r])
        if trajectories is not None:
            rec["trajectory"] = np.round(np.array(trajectories[r]), decimals).tolist()
        vessels.append(rec)
    return {
        "scenario": scenario.name,
        "index": index,
        "level": scenario.level,
        "n_vessels": scenario.n_vessels,
        "success": all(v["outcome"] == "goal" for v in vessels),
        "collisions": sum(v["outcome"] == "collision" for v in vessels),
        "timeouts": sum(v["outcome"] == "timeout" for v in vessels),
        "collisions_obstacle": sum(v.get("collision_with") in ("obstacle", "both")
                                   for v in vessels),
        "collisions_vessel": sum(v.get("collision_with") in ("vessel", "both")
                                 for v in vessels),
        "interventions": sum(v.get("interventions", 0) for v in vessels),
        "vessels": vessels,
    }


def _recording(recorder: RunRecorder, step: int, ids: list[int], obs: np.ndarray,
               decisions: list[Decision], reward: np.ndarray, collision: np.ndarray,
               reached: np.ndarray, truncated: np.ndarray, states: np.ndarray,
               active: np.ndarray, ended: list[tuple[int, str, int]]) -> Callable[[], None]:
    """A deferred `record_step` of decision step `step` (arrays as in record_step)."""

    def write() -> None:
        recorder.record_step(
            step, ids, obs,
            {"action": [d.action for d in decisions], "source": [d.source for d in decisions],
             "model_id": [d.model_id for d in decisions],
             "decision_latency_s": [d.decision_latency_s for d in decisions],
             "round_trip_s": [d.round_trip_s for d in decisions]},
            reward, collision, reached, truncated, states, active)
        for i, what, n_actions in ended:
            recorder.event(step + 1, what, i, f"after {n_actions} actions")

    return write


def run_episode(scenario: Scenario, source: ActionSource, recorder: RunRecorder | None = None,
                *, mode: str = "lockstep", time_limit: int = EVAL_TIME_LIMIT,
                action_timeout: float = 2.0, period: float = 0.5,
                index: int = 0, profile: StepProfile | None = None,
                on_step: Callable[[int, int], None] | None = None) -> EpisodeResult:
    """Run one episode of `scenario` with decisions from `source`; log it to `recorder`.

    mode: "lockstep" or "realtime"; action_timeout: lockstep deadline per step (s); period:
    realtime step period (s); index: the record's "index"; profile: sums each step's phase
    times there (a source with a `profile` attribute marks its own phases); on_step: called
    after each step with (steps done, vessels still active), e.g. for a progress bar.
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    # The recorder works while the vessels think; Zenoh's callback threads must get the GIL
    # at once when an action arrives, not after the default 5 ms switch interval.
    old_switch = sys.getswitchinterval()
    sys.setswitchinterval(SWITCH_INTERVAL)
    try:
        return _run_episode(scenario, source, recorder, mode, time_limit, action_timeout,
                            period, index, profile, on_step)
    finally:
        sys.setswitchinterval(old_switch)
        if hasattr(source, "profile"):
            source.profile = None


def _run_episode(scenario: Scenario, source: ActionSource, recorder: RunRecorder | None,
                 mode: str, time_limit: int, action_timeout: float, period: float,
                 index: int, prof: StepProfile | None,
                 on_step: Callable[[int, int], None] | None = None) -> EpisodeResult:
    n = scenario.n_vessels
    sim = BatchSim(1, max_vessels=n, max_cores=max(1, scenario.n_cores),
                   max_obstacles=max(1, scenario.n_obstacles), time_limit=time_limit)
    sim.reset_at(0, scenario)
    R = sim.R
    steps = np.zeros(n, dtype=np.int64)
    energy = np.zeros(n)
    outcome = ["" for _ in range(n)]
    collision_with = ["" for _ in range(n)]
    interventions = np.zeros(n, dtype=np.int64)
    traj: list[list[list[float]]] = [[sim.pos[0, r].tolist()] for r in range(n)]
    actions = np.zeros((1, R), dtype=np.int64)
    result = EpisodeResult(record={}, steps=0)
    if recorder is not None:
        recorder.record_initial(sim.states(0), sim.active[0, :n].copy())
        recorder.event(0, "run_started", None, f"mode {mode}, {n} vessels")
    step = 0
    realtime = mode == "realtime"
    next_tick = time.monotonic()
    pending: list[Callable[[], None]] = []

    def flush_pending() -> None:
        while pending:
            pending.pop(0)()
        if prof is not None:
            prof.mark(RECORD)

    source_profiles = hasattr(source, "profile")
    if source_profiles:
        source.profile = prof  # type: ignore[attr-defined]
    while sim.running[0]:
        raise_if_interrupted()
        t_step = time.perf_counter()
        if prof is not None:
            prof.begin()
        live = np.flatnonzero(sim.active[0, :n])
        ids = live.tolist()
        obs = sim.obs[0, live]
        if prof is not None:
            prof.mark(OBSERVE)
        if realtime:
            next_tick += period
            deadline = next_tick
        else:
            deadline = time.monotonic() + action_timeout
        decisions = source.decide(step, ids, obs, deadline, wait_all=not realtime,
                                  while_waiting=flush_pending)
        if prof is not None and not source_profiles:
            prof.mark(DECODE)  # a source without phases: its whole decide counts as decode
        flush_pending()
        if realtime:  # a source that answered early still keeps the period
            left = deadline - time.monotonic()
            if left > 0:
                time.sleep(left)
        for ev in source.events():
            if recorder is not None:
                recorder.event(step, ev.type, ev.vessel, ev.detail)
        acts = np.fromiter((d.action for d in decisions), dtype=np.int64, count=len(ids))
        for i, d in zip(ids, decisions, strict=True):
            if d.source == "fallback":
                result.fallbacks += 1
                if recorder is not None and d.reason:
                    recorder.event(step, "fallback", i, d.reason)
            elif d.shield is not None:
                result.interventions += 1
                interventions[i] += 1
                if recorder is not None:
                    recorder.event(step, "shield_intervention", i,
                                   json.dumps({"action": d.action, **d.shield}))
        actions[:] = 0
        actions[0, live] = acts
        energy[live] += ACTION_ENERGY[acts]
        steps[live] += 1
        live_before = sim.active.copy()
        if prof is not None:
            prof.mark(EVENTS)
        res = sim.step(actions)
        if prof is not None:
            prof.mark(SIMULATE)
        step += 1
        if res.collision.any():
            for _, r, kind in collision_kinds(sim, live_before, res.collision):
                collision_with[r] = kind
        ended = []
        for i in ids:
            traj[i].append(sim.pos[0, i].tolist())
            if res.collision[0, i]:
                outcome[i] = "collision"
            elif res.reached[0, i]:
                outcome[i] = "goal"
            elif res.truncated[0, i]:
                outcome[i] = "timeout"
            else:
                continue
            ended.append(i)
        if recorder is not None:
            # Recorded while the vessels decide the next step (see ActionSource.decide).
            pending.append(_recording(
                recorder, step - 1, ids, obs.copy(), decisions, res.reward[0, :n].copy(),
                res.collision[0, :n].copy(), res.reached[0, :n].copy(),
                res.truncated[0, :n].copy(), sim.states(0), sim.active[0, :n].copy(),
                [(i, outcome[i], int(steps[i])) for i in ended]))
        if prof is not None:
            prof.mark(BOOKKEEP)
        result.step_times.append(time.perf_counter() - t_step)
        result.step_vessels.append(len(ids))
        if on_step is not None:
            on_step(step, len(ids) - len(ended))
    flush_pending()
    for ev in source.events():  # what arrived during the last step (refused actions...)
        if recorder is not None:
            recorder.event(step, ev.type, ev.vessel, ev.detail)
    result.steps = step
    result.reason = "time_limit" if step >= time_limit else "all_done"
    result.record = episode_record(scenario, index, outcome, steps, energy, traj,
                                   collision_with=collision_with, interventions=interventions)
    info = {"steps": step, "success": result.record["success"],
            "outcomes": [v["outcome"] for v in result.record["vessels"]]}
    source.end(result.reason, info)
    if recorder is not None:
        recorder.event(step, "episode_end", None, result.reason)
        recorder.finish(result.record, step)
    return result
