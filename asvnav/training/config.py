"""The training configuration: one dataclass, one docstring per field, CLI options from it.

Every field of `TrainConfig` becomes an option of `asvnav train` (`--field-name`), its
help the docstring under the field. The resolved config is saved as the run's
`config.json`; `config_hash` covers every field that changes what is learned (not the
`RUNTIME_FIELDS`).

Counting: an *environment step* is one step of one environment, all its active vessels
acting at once (Algorithm 1 of the paper: one time step, one transition per active vessel).
`total_steps`, `learning_starts`, `train_freq`, `target_update_freq`, `eval_every` and the
curriculum's stage lengths all count environment steps, as in the paper; `n_envs`
environments stepped together advance the count by `n_envs`.

Schedules: "paper" (Table I), "reference" (the reference code's obstacle counts), or a
custom list of stages "VxCxO[@D]" separated by commas (V vessels, C vortices, O obstacles,
minimum start-goal distance D, default 40 m; at most 1000 stages), which share
`total_steps` equally; e.g.
"1x0x0" for one vessel in still water, "7x8x8" for the hardest stage alone.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import inspect
import json
import math
import re
import textwrap
import typing
from dataclasses import dataclass, field
from typing import Any

from asvnav.errors import printable
from asvnav.sim.generate import SCHEDULES, Stage

ALGOS = ("iqn", "dqn")
TARGETS = ("mean", "per-quantile-max")
DEVICES = ("cpu", "cuda")


@dataclass
class TrainConfig:
    """Hyperparameters and settings of one training run (defaults: the paper's)."""

    algo: str = field(default="iqn", metadata={"choices": ALGOS})
    """Learning rule: iqn (distributional, quantile Huber loss) or dqn (baseline)."""
    seed: int = 0
    """Seed of the run: network init, scenarios, exploration, replay sampling, taus."""
    schedule: str = "paper"
    """Curriculum: paper (Table I), reference, or custom stages like 1x0x0,7x8x8@40."""
    total_steps: int = 6_000_000
    """Environment steps to train for (one step of one environment, all its vessels)."""
    n_envs: int = 16
    """Environments stepped together; each batched step counts n_envs environment steps."""
    time_limit: int = 1000
    """Steps after which a training episode is truncated (bootstrapped through)."""
    buffer_size: int = 1_000_000
    """Replay capacity in vessel transitions (every active vessel adds one per step)."""
    batch_size: int = 32
    """Transitions per gradient step."""
    learning_rate: float = 1e-4
    """Adam learning rate."""
    gamma: float = 0.99
    """Discount factor."""
    train_freq: int = 4
    """Environment steps per gradient step."""
    learning_starts: int = 2000
    """Environment steps collected before the first gradient step."""
    target_update_freq: int = 10_000
    """Environment steps between hard copies of the online network into the target."""
    max_grad_norm: float = 0.5
    """Gradient-norm clip."""
    eps_start: float = 0.6
    """Initial epsilon of epsilon-greedy exploration."""
    eps_end: float = 0.05
    """Final epsilon, kept after the decay."""
    eps_fraction: float = 0.25
    """Fraction of total_steps over which epsilon decays linearly."""
    n_quantiles: int = 8
    """IQN: quantile samples N of the online network in the loss."""
    n_target_quantiles: int = 8
    """IQN: quantile samples N' of the target network in the loss."""
    n_action_quantiles: int = 32
    """IQN: quantile samples K for choosing actions (training and evaluation)."""
    kappa: float = 1.0
    """IQN: Huber threshold kappa of the quantile Huber loss."""
    cvar: float = 1.0
    """IQN: CVaR threshold phi while training (acting taus are phi * U(0, 1))."""
    target: str = field(default="mean", metadata={"choices": TARGETS})
    """IQN target: mean (greedy a' on the target mean) or per-quantile-max (ablation)."""
    eval_every: int = 60_000
    """Environment steps between evaluations (each one also writes the checkpoints)."""
    eval_per_stage: int = 10
    """Evaluation episodes per curriculum stage's settings (a fixed set); 0: no evaluation
    (the checkpoint is still written every eval_every steps, and there is no best.pt)."""
    eval_min_start_goal: float = 40.0
    """Minimum start-goal distance of the evaluation scenarios (m)."""
    eval_time_limit: int = 1000
    """Steps after which an evaluation episode fails."""
    eval_seed: int = 2024
    """Seed of the fixed evaluation set and of the evaluation's quantile samples."""
    log_every: int = 4000
    """Environment steps between metrics lines (losses/, charts/)."""
    fused_backward: bool = True
    """IQN: hand-derived forward/backward of the online network (same gradients, faster)."""
    threads: int = 1
    """torch intra-op threads, 1..256; 2 helps only on an otherwise idle machine (see
    benchmarks)."""
    device: str = field(default="cpu", metadata={"choices": DEVICES})
    """torch device of the networks."""
    save_replay: bool = False
    """Save the replay buffer with the latest checkpoint (float32 npz) for exact resumes."""
    init_from: str = ""
    """Checkpoint whose online network starts the run (fine-tuning); empty: a fresh init."""
    shield: bool = False
    """Run the safety layer in the loop: the executed (and stored) action is the shielded
    one, and the in-training evaluation is shielded too. The layer in training has its own
    settings (--shield-horizon, --shield-margin; a linear current model, no margin growth),
    not those of the deployed default (4 s, linear+learned; docs/safety.md)."""
    shield_penalty: float = 0.0
    """With `shield`: added to the reward of each decision the layer changed or found no
    safe action for, so that the network learns to keep out of such states (0: none)."""
    shield_horizon: float = 3.0
    """With `shield`: the layer's prediction horizon (s)."""
    shield_margin: float = 1.0
    """With `shield`: the clearance (m) a safe action keeps."""


#: Fields that do not change what is learned: not hashed, may change on resume.
RUNTIME_FIELDS = frozenset({"threads", "device", "save_replay", "log_every"})
# fused_backward changes float rounding only, but a resume should stay bit-exact: hashed.

#: The most stages of a custom schedule (a config.json of 170,000 tiny stages made
#: `train plot` draw for minutes).
MAX_STAGES = 1000

_STAGE_RE = re.compile(r"^(\d+)x(\d+)x(\d+)(?:@(\d+(?:\.\d*)?))?$")


def field_docs(cls: type = TrainConfig) -> dict[str, str]:
    """The docstring under each field of a dataclass, from its source."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs: dict[str, str] = {}
    for node, nxt in zip(body, body[1:], strict=False):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)
                and isinstance(nxt.value.value, str)):
            docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


def resolve_schedule(spec: str, total_steps: int) -> tuple[Stage, ...]:
    """The stages of a schedule spec (see the module docstring). Raises ValueError."""
    if spec in SCHEDULES:
        return SCHEDULES[spec]
    if spec.count(",") >= MAX_STAGES:
        raise ValueError(f"schedule has {spec.count(',') + 1:,} stages; at most "
                         f"{MAX_STAGES:,}")
    parts = [p.strip() for p in spec.split(",")]
    matches = [_STAGE_RE.match(p) for p in parts]
    if not parts or not all(matches):
        raise ValueError(f"unknown schedule {printable(repr(spec), 100)}: use paper, "
                         "reference or stages like "
                         f"'3x4x0,7x8x8@40' (vessels x vortices x obstacles [@ min start-goal])")
    n = len(parts)
    stages = []
    for m in matches:
        assert m is not None
        v, c, o = int(m[1]), int(m[2]), int(m[3])
        if v < 1:
            raise ValueError(f"schedule {printable(repr(spec), 100)}: a stage needs at "
                             "least one vessel")
        stages.append(Stage(max(1, total_steps // n), v, c, o, float(m[4] or 40.0)))
    return tuple(stages)


#: Upper bounds of sizes (a replay buffer of 10^8 transitions is tens of GB).
LIMITS = {"buffer_size": 10**8, "n_envs": 4096, "batch_size": 65536, "n_quantiles": 1024,
          "n_target_quantiles": 1024, "n_action_quantiles": 1024}
#: The most torch threads a run may ask for (a fixed bound, whatever the host).
MAX_THREADS = 256
#: The largest start-goal distance asked of the scenario generator (m): the world is
#: 50 m x 50 m, so its diagonal (70.7 m) bounds it; whether a distance can be met with a
#: stage's vessels and obstacles is checked by generating (`check_generation`).
MAX_START_GOAL = 70.0


def validate(cfg: TrainConfig) -> TrainConfig:
    """Check ranges and choices; raise ValueError naming the field. Returns cfg."""
    for f in dataclasses.fields(cfg):
        choices = f.metadata.get("choices")
        if choices and getattr(cfg, f.name) not in choices:
            raise ValueError(f"{f.name}: {printable(repr(getattr(cfg, f.name)), 100)} is "
                             "not one of "
                             f"{', '.join(choices)}")
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"{f.name} must be a finite number, got {value}")
    positive = ("total_steps", "n_envs", "time_limit", "buffer_size", "batch_size",
                "train_freq", "target_update_freq", "n_quantiles", "n_target_quantiles",
                "n_action_quantiles", "eval_every", "eval_time_limit", "log_every")
    for name in positive:
        if getattr(cfg, name) < 1:
            raise ValueError(f"{name} must be >= 1, got {getattr(cfg, name)}")
    if not 1 <= cfg.threads <= MAX_THREADS:  # 10^6 threads crashed libgomp and the machine
        raise ValueError(f"threads must be in 1..{MAX_THREADS}, got {cfg.threads}")
    for name in ("seed", "eval_seed"):  # numpy's seeds are non-negative
        if not 0 <= getattr(cfg, name) < 2**63:
            raise ValueError(f"{name} must be in 0..2**63-1, got {getattr(cfg, name)}")
    for name, most in LIMITS.items():  # what one host can hold
        if getattr(cfg, name) > most:
            raise ValueError(f"{name} must be <= {most:,}, got {getattr(cfg, name):,}")
    if not 0.0 <= cfg.eval_min_start_goal <= MAX_START_GOAL:
        raise ValueError(f"eval_min_start_goal must be in [0, {MAX_START_GOAL:g}] m, got "
                         f"{cfg.eval_min_start_goal}")
    for name in ("learning_starts", "eval_per_stage"):
        if getattr(cfg, name) < 0:
            raise ValueError(f"{name} must be >= 0, got {getattr(cfg, name)}")
    if not 0.0 < cfg.gamma <= 1.0:
        raise ValueError(f"gamma must be in (0, 1], got {cfg.gamma}")
    for name in ("learning_rate", "max_grad_norm", "kappa"):
        if getattr(cfg, name) <= 0:
            raise ValueError(f"{name} must be > 0, got {getattr(cfg, name)}")
    for name in ("eps_start", "eps_end", "eps_fraction"):
        if not 0.0 <= getattr(cfg, name) <= 1.0:
            raise ValueError(f"{name} must be in [0, 1], got {getattr(cfg, name)}")
    if not 0.0 < cfg.cvar <= 1.0:
        raise ValueError(f"cvar must be in (0, 1], got {cfg.cvar}")
    if not -1000.0 <= cfg.shield_penalty <= 0.0:
        raise ValueError(f"shield_penalty must be in [-1000, 0], got {cfg.shield_penalty}")
    if not 0.0 < cfg.shield_horizon <= 10.0:
        raise ValueError(f"shield_horizon must be in (0, 10] s, got {cfg.shield_horizon}")
    if not 0.0 <= cfg.shield_margin <= 10.0:
        raise ValueError(f"shield_margin must be in [0, 10] m, got {cfg.shield_margin}")
    resolve_schedule(cfg.schedule, cfg.total_steps)
    return cfg


def check_generation(cfg: TrainConfig) -> None:
    """Generate one scenario of every stage and of the evaluation set, so that a stage the
    generator cannot make (a start-goal distance too long for the world) is a ValueError
    before a run starts, not a GenerationError inside it. About 30 ms per stage; the answer
    is remembered per schedule (a sweep's grid points mostly share theirs). One draw per
    stage: a distance that the generator meets only now and then may still fail later."""
    _check_generation(cfg.schedule, cfg.total_steps,
                      cfg.eval_min_start_goal if cfg.eval_per_stage else None)


@functools.lru_cache(maxsize=256)
def _check_generation(schedule: str, total_steps: int, eval_min_start_goal: float | None
                      ) -> None:
    from asvnav.sim.generate import GenerationError, generate_for_stage, generate_scenario

    for k, st in enumerate(resolve_schedule(schedule, total_steps)):
        try:
            generate_for_stage(k, st)
        except GenerationError as exc:
            raise ValueError(f"schedule stage {k + 1}: {exc}") from None
        if eval_min_start_goal is not None:
            try:
                generate_scenario(k, st.n_vessels, st.n_cores, st.n_obstacles,
                                  eval_min_start_goal)
            except GenerationError as exc:
                raise ValueError(f"eval_min_start_goal {eval_min_start_goal:g} with the "
                                 f"vessels of schedule stage {k + 1}: {exc}") from None


def to_dict(cfg: TrainConfig) -> dict[str, Any]:
    """The config as a JSON-ready dict (field order)."""
    return dataclasses.asdict(cfg)


def from_dict(d: dict[str, Any], source: str = "config") -> TrainConfig:
    """A validated config from a dict; unknown keys or wrong types raise ValueError."""
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ValueError(f"{source}: unknown config keys {printable(', '.join(unknown), 300)}")
    hints = typing.get_type_hints(TrainConfig)
    values = {}
    for name, value in d.items():
        t = hints[name]
        if t is float and isinstance(value, int) and not isinstance(value, bool):
            try:
                value = float(value)
            except OverflowError:
                raise ValueError(f"{source}: {name} is too large ({str(value)[:20]}...)") \
                    from None
        if not isinstance(value, t) or (t is int and isinstance(value, bool)):
            raise ValueError(f"{source}: {name} should be {t.__name__}, got "
                             f"{printable(repr(value), 100)}")
        values[name] = value
    return validate(TrainConfig(**values))


#: Fields added after runs were made: hashed only when they differ from these defaults,
#: so that the earlier runs keep their hash and resume.
LATER_FIELDS: dict[str, Any] = {"init_from": "", "shield": False, "shield_penalty": 0.0,
                                "shield_horizon": 3.0, "shield_margin": 1.0}


def learning_dict(cfg: TrainConfig | dict[str, Any]) -> dict[str, Any]:
    """The fields that change what is learned (everything but `RUNTIME_FIELDS`, and the
    `LATER_FIELDS` at their defaults)."""
    d = to_dict(cfg) if isinstance(cfg, TrainConfig) else dict(cfg)
    return {k: v for k, v in d.items() if k not in RUNTIME_FIELDS
            and not (k in LATER_FIELDS and v == LATER_FIELDS[k])}


def save_json(cfg: TrainConfig, path: Any) -> None:
    """Write the config as indented JSON."""
    with open(path, "w") as fh:
        json.dump(to_dict(cfg), fh, indent=2)
        fh.write("\n")


def add_arguments(parser: argparse.ArgumentParser, skip: tuple[str, ...] = ()) -> None:
    """Add one `--field-name` option per config field (default: not given, so overrides
    can be told from defaults); help text is the field's docstring plus its default."""
    docs = field_docs()
    hints = typing.get_type_hints(TrainConfig)
    group = parser.add_argument_group("config (defaults: the paper's)")
    for f in dataclasses.fields(TrainConfig):
        if f.name in skip:
            continue
        t = hints[f.name]
        flag = "--" + f.name.replace("_", "-")
        helptext = f"{docs.get(f.name, '')} (default: {f.default})".replace("%", "%%")
        kwargs: dict[str, Any] = {"dest": f.name, "default": argparse.SUPPRESS,
                                  "help": helptext}
        if t is bool:
            group.add_argument(flag, action=argparse.BooleanOptionalAction, **kwargs)
            continue
        if f.metadata.get("choices"):
            kwargs["choices"] = f.metadata["choices"]
        group.add_argument(flag, type=t, metavar=t.__name__.upper() if "choices" not in
                           kwargs else None, **kwargs)


def overrides_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """The config fields given on the command line."""
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    return {k: v for k, v in vars(args).items() if k in names}


__all__ = ["TrainConfig", "RUNTIME_FIELDS", "field_docs", "resolve_schedule", "validate",
           "to_dict", "from_dict", "learning_dict", "save_json", "add_arguments",
           "overrides_from_args"]
