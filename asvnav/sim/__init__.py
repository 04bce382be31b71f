"""The simulator core: batched float64 physics of the paper's marine environment.

No network I/O, no torch, no zenoh. `asvnav.sim.files` is the one module that reads and
writes scenario files.

Names are loaded on first use, so that `import asvnav.sim.layout` (all a vessel process
needs) does not compile or even import the physics kernels.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS: dict[str, str] = {
    "BatchSim": "batch", "StepResult": "batch", "current_at": "batch",
    "TRAIN_TIME_LIMIT": "batch", "EVAL_TIME_LIMIT": "batch",
    "Scenario": "scenario", "ScenarioError": "scenario", "VesselParams": "scenario",
    "WorldParams": "scenario",
    "Stage": "generate", "PAPER_SCHEDULE": "generate", "REFERENCE_SCHEDULE": "generate",
    "SCHEDULES": "generate", "get_schedule": "generate", "stage_at": "generate",
    "eval_level_stage": "generate", "generate_scenario": "generate",
    "generate_for_stage": "generate", "GenerationError": "generate",
    "sample_observations": "sampling",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    try:
        module = _EXPORTS[name]
    except KeyError:
        raise AttributeError(f"module 'asvnav.sim' has no attribute {name!r}") from None
    value = getattr(importlib.import_module(f"asvnav.sim.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return __all__

