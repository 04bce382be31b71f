"""The simulator core: batched float64 physics of the paper's marine environment.

No network I/O, no torch, no zenoh. `asvnav.sim.files` is the one module that reads and
writes scenario files.
"""

from asvnav.sim.batch import EVAL_TIME_LIMIT, TRAIN_TIME_LIMIT, BatchSim, StepResult, current_at
from asvnav.sim.generate import (
    PAPER_SCHEDULE,
    REFERENCE_SCHEDULE,
    SCHEDULES,
    GenerationError,
    Stage,
    eval_level_stage,
    generate_for_stage,
    generate_scenario,
    get_schedule,
    stage_at,
)
from asvnav.sim.sampling import sample_observations
from asvnav.sim.scenario import Scenario, ScenarioError, VesselParams, WorldParams

__all__ = [
    "BatchSim", "StepResult", "current_at", "TRAIN_TIME_LIMIT", "EVAL_TIME_LIMIT",
    "Scenario", "ScenarioError", "VesselParams", "WorldParams",
    "Stage", "PAPER_SCHEDULE", "REFERENCE_SCHEDULE", "SCHEDULES", "get_schedule", "stage_at",
    "eval_level_stage", "generate_scenario", "generate_for_stage", "GenerationError",
    "sample_observations",
]
