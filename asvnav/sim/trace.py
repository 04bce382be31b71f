"""Replay reference traces and measure how closely the simulator reproduces them.

A trace (format: tests/data/README.md, or ../shared/reference/README.md) holds a scenario,
the initial states and observations, and per step the actions and the resulting states,
observations, rewards and flags. `verify_trace` re-simulates it from the scenario and the
actions alone and reports the largest absolute errors.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from asvnav.errors import printable
from asvnav.sim.batch import BatchSim, current_at
from asvnav.sim.scenario import from_reference_dict


@dataclass
class TraceReport:
    """Largest absolute errors of one replayed trace."""

    name: str
    n_vessels: int
    n_steps: int
    state_err: float = 0.0
    obs_err: float = 0.0
    reward_err: float = 0.0
    current_err: float = 0.0
    flag_mismatches: list[str] = field(default_factory=list)
    first_bad: str | None = None

    def ok(self, tol: float) -> bool:
        """True if every error is within `tol` and every flag matches."""
        return (max(self.state_err, self.obs_err, self.reward_err, self.current_err) <= tol
                and not self.flag_mismatches)


def _maxdiff(a: Any, b: Any) -> float:
    return float(np.max(np.abs(np.asarray(a, dtype=np.float64) - np.asarray(b, np.float64))))


def verify_trace(trace: dict[str, Any], name: str = "trace", tol: float = 1e-9) -> TraceReport:
    """Replay one reference trace; return its error report (first violation is recorded)."""
    sc = from_reference_dict(trace["scenario"], source=name)
    n = sc.n_vessels
    sim = BatchSim(1, max_vessels=n, time_limit=10**9)
    sim.reset_at(0, sc)
    rep = TraceReport(name=name, n_vessels=n, n_steps=len(trace["steps"]))

    def note(kind: str, step: int, vessel: int, err: float) -> None:
        if err > tol and rep.first_bad is None:
            rep.first_bad = f"{kind} error {err:.3g} at step {step}, vessel {vessel}"

    for i in range(n):
        err = _maxdiff(sim.states(0)[i], trace["initial_states"][i])
        rep.state_err = max(rep.state_err, err)
        note("state", 0, i, err)
        err = _maxdiff(sim.obs[0, i], trace["initial_observations"][i])
        rep.obs_err = max(rep.obs_err, err)
        note("observation", 0, i, err)
    samples = np.asarray(trace.get("current_samples", []), dtype=np.float64).reshape(-1, 4)
    if len(samples):
        rep.current_err = _maxdiff(current_at(sc, samples[:, :2]), samples[:, 2:])
        if rep.current_err > tol and rep.first_bad is None:
            rep.first_bad = f"current sample error {rep.current_err:.3g}"
    actions = np.zeros((1, sim.R), dtype=np.int64)
    for t, step in enumerate(trace["steps"], start=1):
        acts = step["actions"]
        for i in range(n):
            actions[0, i] = 0 if acts[i] is None else acts[i]
            if (acts[i] is None) == bool(sim.active[0, i]):
                rep.flag_mismatches.append(f"step {t} vessel {i}: active={sim.active[0, i]} "
                                           f"but trace action is "
                                           f"{printable(repr(acts[i]), 40)}")
        out = sim.step(actions)
        st = sim.states(0)
        for i in range(n):
            if step["states"][i] is None or not out.acted[0, i]:
                continue
            err = _maxdiff(st[i], step["states"][i])
            rep.state_err = max(rep.state_err, err)
            note("state", t, i, err)
            if step["observations"][i] is not None:
                err = _maxdiff(out.obs[0, i], step["observations"][i])
                rep.obs_err = max(rep.obs_err, err)
                note("observation", t, i, err)
            if step["rewards"][i] is not None:
                err = abs(float(out.reward[0, i]) - float(step["rewards"][i]))
                rep.reward_err = max(rep.reward_err, err)
                note("reward", t, i, err)
            for flag, mine in (("collision", out.collision), ("reach_goal", out.reached)):
                if bool(mine[0, i]) != bool(step[flag][i]):
                    rep.flag_mismatches.append(f"step {t} vessel {i}: {flag} is {bool(mine[0, i])}"
                                               f", trace says {bool(step[flag][i])}")
        if not sim.running[0]:
            break
    return rep
