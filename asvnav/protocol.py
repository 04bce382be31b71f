"""The asvnav wire protocol: Zenoh key expressions and message encodings.

This module is the one place that knows how keys are spelled and how messages are laid out;
the vessel runtime and the simulator bridge both use it. It imports only the standard library
and numpy. The byte-level specification lives in ``docs/protocol.md``.

Key space (``<run>`` is a run id, ``<id>`` a decimal vessel id)::

    asvnav/<run>/vessel/<id>/obs          observation, simulator -> vessel (binary, ObsMessage)
    asvnav/<run>/vessel/<id>/action       action, vessel -> simulator (binary, ActionMessage)
    asvnav/<run>/vessel/<id>/status       queryable served by the vessel (JSON)
    asvnav/<run>/vessel/<id>/control/<c>  queryables served by the vessel, e.g. control/reload
    asvnav/<run>/vessel/<id>/alive        liveliness token held by the vessel while it runs
    asvnav/<run>/episode                  end-of-episode message, simulator -> all (JSON)
    asvnav/<run>/bridge                   liveliness token held by the bridge running the run

Observation and action messages use a compact fixed-size little-endian binary layout
(``struct``, version `PROTOCOL_VERSION`); status, control and episode messages are UTF-8 JSON
objects with a ``"v"`` version field (`JSON_VERSION`). Every decoder raises `ProtocolError`
(a `ValueError`) on bad input and nothing else.

Freshness: every observation carries the bridge's *epoch*, a random 64-bit nonce drawn for
each episode, and an action is applied only if it echoes it (with the run, episode and step).
`ObsOrder` is the vessel's acceptance rule (new epoch, duplicate, stale, implausible jump).
"""

from __future__ import annotations

import json
import math
import re
import secrets
import struct
import time
from dataclasses import dataclass
from typing import Any, Final, TypeGuard

import numpy as np

from asvnav.errors import printable
from asvnav.paths import json_depth
from asvnav.sim.layout import N_ACTIONS, OBS_DIM

#: Version of the binary observation and action messages (2: the epoch nonce was added).
PROTOCOL_VERSION: Final = 2
#: Version of the JSON messages (status, control, episode); fields are only added within it.
JSON_VERSION: Final = 1
#: First chunk of every asvnav key expression.
ROOT: Final = "asvnav"

#: Run ids: 1..32 characters from [A-Za-z0-9_.-], starting with a letter or a digit.
RUN_ID_MAX_LEN: Final = 32
RUN_ID_RE: Final = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.\-]{0,31}")
#: Vessel ids are integers 0..2**32-1, spelled in decimal without leading zeros in keys.
VESSEL_ID_MAX: Final = 2**32 - 1
_VESSEL_CHUNK_RE: Final = re.compile(r"0|[1-9][0-9]{0,9}")
#: Control command names (the chunk after ``control/``).
COMMAND_RE: Final = re.compile(r"[a-z][a-z0-9_\-]{0,31}")
#: Model ids are carried in a 64-byte UTF-8 field.
MODEL_ID_MAX_BYTES: Final = 64

#: Key kinds a vessel key can have (the last chunk(s) after ``vessel/<id>/``).
VESSEL_KINDS: Final = ("obs", "action", "status", "control", "alive")
#: Run-level key kinds (``asvnav/<run>/<kind>``).
RUN_KINDS: Final = ("episode", "bridge")
#: Largest JSON message a decoder accepts by default (bytes).
JSON_MAX_BYTES: Final = 1 << 20
#: Deepest nesting of arrays and objects in a JSON message (status replies need 3).
JSON_MAX_DEPTH: Final = 16
#: Largest control query payload a vessel reads (bytes).
CONTROL_MAX_BYTES: Final = 64 * 1024
#: Longest model path a reload request may carry (UTF-8 bytes; Linux PATH_MAX).
RELOAD_PATH_MAX_BYTES: Final = 4096
#: Within one epoch, a step may run ahead of the last one answered by at most
#: STEP_JUMP_SLACK + STEP_JUMP_RATE * (seconds since that one); more is implausible.
STEP_JUMP_SLACK: Final = 64
STEP_JUMP_RATE: Final = 1000.0

# ---------------------------------------------------------------------------------------
# Errors and validation
# ---------------------------------------------------------------------------------------


class ProtocolError(ValueError):
    """A key or a message that does not follow the asvnav protocol."""


def validate_run_id(run: str) -> str:
    """Return `run` if it is a valid run id, else raise ProtocolError."""
    if not isinstance(run, str) or RUN_ID_RE.fullmatch(run) is None:
        raise ProtocolError(
            f"invalid run id {run!r}: use 1..{RUN_ID_MAX_LEN} characters from "
            "[A-Za-z0-9_.-], starting with a letter or digit"
        )
    return run


def validate_vessel_id(vessel: int | str) -> int:
    """Return `vessel` as an int if it is a valid vessel id (0..2**32-1), else raise.

    Accepts an int (numpy integers too) or its decimal spelling without sign or leading
    zeros ("0", "17").
    """
    if isinstance(vessel, bool):
        raise ProtocolError(f"invalid vessel id {vessel!r}")
    if isinstance(vessel, str):
        if _VESSEL_CHUNK_RE.fullmatch(vessel) is None:
            raise ProtocolError(f"invalid vessel id {vessel!r}: expected a decimal integer")
        vessel = int(vessel)
    elif isinstance(vessel, np.integer):
        vessel = int(vessel)
    if not isinstance(vessel, int) or not 0 <= vessel <= VESSEL_ID_MAX:
        raise ProtocolError(f"invalid vessel id {vessel!r}: expected an integer 0..{VESSEL_ID_MAX}")
    return vessel


def validate_command(command: str) -> str:
    """Return `command` if it is a valid control command name, else raise ProtocolError."""
    if not isinstance(command, str) or COMMAND_RE.fullmatch(command) is None:
        raise ProtocolError(f"invalid control command {command!r}")
    return command


# ---------------------------------------------------------------------------------------
# Key expressions
# ---------------------------------------------------------------------------------------


def run_prefix(run: str) -> str:
    """``asvnav/<run>``."""
    return f"{ROOT}/{validate_run_id(run)}"


def vessel_prefix(run: str, vessel: int | str) -> str:
    """``asvnav/<run>/vessel/<id>``."""
    return f"{run_prefix(run)}/vessel/{validate_vessel_id(vessel)}"


def obs_key(run: str, vessel: int | str) -> str:
    """Key of the observations sent to one vessel."""
    return f"{vessel_prefix(run, vessel)}/obs"


def action_key(run: str, vessel: int | str) -> str:
    """Key of the actions published by one vessel."""
    return f"{vessel_prefix(run, vessel)}/action"


def status_key(run: str, vessel: int | str) -> str:
    """Key of the status queryable of one vessel."""
    return f"{vessel_prefix(run, vessel)}/status"


def control_key(run: str, vessel: int | str, command: str) -> str:
    """Key of one control queryable of a vessel (``command`` such as "reload")."""
    return f"{vessel_prefix(run, vessel)}/control/{validate_command(command)}"


def control_key_all(run: str, vessel: int | str) -> str:
    """``asvnav/<run>/vessel/<id>/control/**``: every control queryable of a vessel."""
    return f"{vessel_prefix(run, vessel)}/control/**"


def alive_key(run: str, vessel: int | str) -> str:
    """Key of the liveliness token a vessel holds while it runs."""
    return f"{vessel_prefix(run, vessel)}/alive"


def episode_key(run: str) -> str:
    """Run-level key of the end-of-episode messages."""
    return f"{run_prefix(run)}/episode"


def bridge_key(run: str) -> str:
    """Key of the liveliness token held by the bridge that runs `run` (one per run)."""
    return f"{run_prefix(run)}/bridge"


def any_vessel_key(run: str, kind: str) -> str:
    """Wildcard over every vessel of a run for one kind, e.g. ``asvnav/r1/vessel/*/action``.

    `kind` is one of "obs", "action", "status", "alive" ("control" gives ``control/**``).
    """
    if kind not in VESSEL_KINDS:
        raise ProtocolError(f"unknown key kind {kind!r}; choose one of {', '.join(VESSEL_KINDS)}")
    suffix = "control/**" if kind == "control" else kind
    return f"{run_prefix(run)}/vessel/*/{suffix}"


@dataclass(frozen=True, slots=True)
class KeyInfo:
    """A parsed asvnav key: which run, which vessel (None for run-level keys) and what kind."""

    run: str
    kind: str  # "obs" | "action" | "status" | "control" | "alive" | "episode" | "bridge"
    vessel: int | None = None
    command: str | None = None  # only for kind == "control"


def parse_key(key: str) -> KeyInfo:
    """Parse a concrete asvnav key back into its parts; raise ProtocolError if it is not one."""
    if not isinstance(key, str):
        raise ProtocolError(f"key must be a str, got {type(key).__name__}")
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != ROOT:
        raise ProtocolError(f"not an asvnav key: {key!r}")
    run = validate_run_id(parts[1])
    if len(parts) == 3 and parts[2] in RUN_KINDS:
        return KeyInfo(run=run, kind=parts[2])
    if len(parts) < 5 or parts[2] != "vessel":
        raise ProtocolError(f"not an asvnav key: {key!r}")
    vessel = validate_vessel_id(parts[3])
    kind = parts[4]
    if kind == "control":
        if len(parts) != 6:
            raise ProtocolError(f"control key needs exactly one command chunk: {key!r}")
        return KeyInfo(run=run, kind=kind, vessel=vessel, command=validate_command(parts[5]))
    if len(parts) != 5 or kind not in VESSEL_KINDS:
        raise ProtocolError(f"unknown asvnav vessel key: {key!r}")
    return KeyInfo(run=run, kind=kind, vessel=vessel)


# ---------------------------------------------------------------------------------------
# Binary messages
# ---------------------------------------------------------------------------------------

OBS_MAGIC: Final = b"ASVO"
ACTION_MAGIC: Final = b"ASVA"

#: Observation header: magic, version, flags, reserved, vessel, episode, step, epoch,
#: t_sent_ns, run.
_OBS_HEADER: Final = struct.Struct("<4sBBHIIQQq32s")
#: The full observation message: header + 39 float64.
OBS_STRUCT: Final = struct.Struct(_OBS_HEADER.format + f"{OBS_DIM}d")
OBS_SIZE: Final = OBS_STRUCT.size  # 384
OBS_HEADER_SIZE: Final = _OBS_HEADER.size  # 72

#: Action: magic, version, action, flags, vessel, episode, step, epoch, t_obs_sent_ns,
#: t_obs_recv_ns, t_sent_ns, decision_latency_s, run, model_id.
ACTION_STRUCT: Final = struct.Struct("<4sBBHIIQQqqqd32s64s")
ACTION_SIZE: Final = ACTION_STRUCT.size  # 160

#: Action flag: the observation was not finite, so the vessel sent the safe HOLD action.
ACTION_FLAG_NONFINITE_OBS: Final = 0x0001
#: Action flag: the policy failed on this observation, so the vessel sent the HOLD action.
ACTION_FLAG_POLICY_ERROR: Final = 0x0002
#: Action flag: the vessel's safety layer changed its base policy's action.
ACTION_FLAG_SHIELD_CHANGED: Final = 0x0004
#: Action flag: the vessel's safety layer saw no safe action (with SHIELD_CHANGED or not).
ACTION_FLAG_SHIELD_NONE_SAFE: Final = 0x0008
_ACTION_FLAGS_KNOWN: Final = (ACTION_FLAG_NONFINITE_OBS | ACTION_FLAG_POLICY_ERROR
                              | ACTION_FLAG_SHIELD_CHANGED | ACTION_FLAG_SHIELD_NONE_SAFE)
#: Observation flags: none defined (the byte must be 0).
_OBS_FLAGS_KNOWN: Final = 0

#: Largest observation magnitude; beyond it an observation counts as non-finite.
FLOAT32_MAX: Final = float(np.finfo(np.float32).max)
_U32_MAX: Final = 2**32 - 1
_U64_MAX: Final = 2**64 - 1
_I64_MIN: Final = -(2**63)
_I64_MAX: Final = 2**63 - 1
#: Epoch nonces are 64-bit; 0 is never drawn by a bridge (`new_epoch`).
EPOCH_MAX: Final = _U64_MAX


def new_epoch() -> int:
    """A fresh random epoch nonce, 1..2**64-1 (from the OS's secure random source).

    It makes messages of other episodes and blind forgeries not fit; it is never used as a
    random seed (the quantile draws are keyed by episode, vessel and step).
    """
    while True:
        epoch = secrets.randbits(64)
        if epoch:
            return epoch


@dataclass(slots=True)
class ObsMessage:
    """A decoded observation message.

    obs: float64 [39], a read-only view on the message bytes (see asvnav.sim.layout).
    finite: False when obs holds a NaN, an infinity, or a value beyond float32's range (the
    models' input type, where it would become an infinity); only possible with strict=False.
    epoch: the bridge's nonce of this episode; the action must echo it.
    """

    run: str
    vessel: int
    episode: int
    step: int
    t_sent_ns: int
    obs: np.ndarray
    finite: bool = True
    epoch: int = 0


@dataclass(slots=True)
class ActionMessage:
    """A decoded action message (one decision of one vessel for one observation)."""

    run: str
    vessel: int
    episode: int
    step: int
    action: int
    model_id: str
    t_obs_sent_ns: int
    t_obs_recv_ns: int
    t_sent_ns: int
    decision_latency_s: float
    flags: int = 0
    epoch: int = 0

    @property
    def nonfinite_obs(self) -> bool:
        """True if the vessel held because the observation was not finite."""
        return bool(self.flags & ACTION_FLAG_NONFINITE_OBS)


def _pack_text(text: str, size: int, what: str) -> bytes:
    if not isinstance(text, str):
        raise ProtocolError(f"{what} must be a str, got {type(text).__name__}")
    try:
        raw = text.encode("utf-8")
    except UnicodeEncodeError:
        raise ProtocolError(f"{what} {printable(text, 80)!r} is not valid UTF-8") from None
    if len(raw) > size:
        raise ProtocolError(f"{what} {printable(text, 80)!r} is longer than {size} bytes")
    if b"\x00" in raw:
        raise ProtocolError(f"{what} {printable(text, 80)!r} contains a NUL character")
    return raw


def _unpack_text(raw: bytes, what: str) -> str:
    text = raw.rstrip(b"\x00")
    if b"\x00" in text:
        raise ProtocolError(f"{what} field has bytes after its NUL padding")
    try:
        return text.decode("utf-8")
    except UnicodeDecodeError:
        raise ProtocolError(f"{what} field is not valid UTF-8") from None


def _check_model_id(model_id: str) -> str:
    if not model_id.isprintable():
        raise ProtocolError(f"model id {printable(model_id, 80)!r} has non-printable characters")
    return model_id


def _check_int(value: int, lo: int, hi: int, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ProtocolError(f"{what} must be an integer, got {value!r}")
    value = int(value)
    if not lo <= value <= hi:
        raise ProtocolError(f"{what} {value} out of range {lo}..{hi}")
    return value


def _to_bytes(buf: bytes | bytearray | memoryview) -> bytes:
    if isinstance(buf, bytes):
        return buf
    if isinstance(buf, bytearray | memoryview):
        return bytes(buf)
    raise ProtocolError(f"message must be bytes, got {type(buf).__name__}")


def encode_obs(
    run: str,
    vessel: int,
    episode: int,
    step: int,
    obs: np.ndarray,
    t_sent_ns: int | None = None,
    *,
    epoch: int = 0,
) -> bytes:
    """Encode one observation message (384 bytes).

    obs: float [39] (a [1, 39] batch of one is accepted). Non-finite values are encoded as
    they are: the vessel answers them with the documented safe action. `t_sent_ns` defaults
    to now (``time.time_ns()``, Unix epoch nanoseconds). `epoch`: the episode's nonce
    (`new_epoch`); a bridge always sends one, 0 is for tests and tools.
    """
    arr = np.asarray(obs, dtype="<f8").reshape(-1)
    if arr.shape != (OBS_DIM,):
        raise ProtocolError(f"observation must have {OBS_DIM} values, got {arr.size}")
    header = _OBS_HEADER.pack(
        OBS_MAGIC,
        PROTOCOL_VERSION,
        0,
        0,
        _check_int(validate_vessel_id(vessel), 0, _U32_MAX, "vessel"),
        _check_int(episode, 0, _U32_MAX, "episode"),
        _check_int(step, 0, _U64_MAX, "step"),
        _check_int(epoch, 0, EPOCH_MAX, "epoch"),
        _check_int(time.time_ns() if t_sent_ns is None else t_sent_ns, _I64_MIN, _I64_MAX, "t"),
        _pack_text(validate_run_id(run), RUN_ID_MAX_LEN, "run id"),
    )
    return header + arr.tobytes()


def decode_obs(buf: bytes | bytearray | memoryview, *, strict: bool = True) -> ObsMessage:
    """Decode an observation message.

    With strict=True a non-finite observation raises ProtocolError. With strict=False it is
    returned with ``finite=False`` so that the receiver can answer it with the safe action and
    report it (this is what the vessel runtime does). Everything else that is wrong (size,
    magic, version, flags, ids, padding) always raises ProtocolError.
    """
    data = _to_bytes(buf)
    if len(data) != OBS_SIZE:
        raise ProtocolError(f"observation message must be {OBS_SIZE} bytes, got {len(data)}")
    magic, version, flags, reserved, vessel, episode, step, epoch, t_sent, run_raw = (
        _OBS_HEADER.unpack_from(data)
    )
    if magic != OBS_MAGIC:
        raise ProtocolError(f"bad observation magic {magic!r}, expected {OBS_MAGIC!r}")
    if version != PROTOCOL_VERSION:
        raise ProtocolError(f"unsupported protocol version {version} (this is {PROTOCOL_VERSION})")
    if flags & ~_OBS_FLAGS_KNOWN or reserved != 0:
        raise ProtocolError(f"unknown observation flags 0x{flags:02x} / reserved 0x{reserved:04x}")
    run = validate_run_id(_unpack_text(run_raw, "run id"))
    obs = np.frombuffer(data, dtype="<f8", count=OBS_DIM, offset=OBS_HEADER_SIZE)
    finite = bool((np.abs(obs) <= FLOAT32_MAX).all())  # False for NaN too
    if strict and not finite:
        raise ProtocolError("observation holds non-finite values (or beyond float32 range)")
    return ObsMessage(run, vessel, episode, step, t_sent, obs, finite, epoch)


def encode_action(
    run: str,
    vessel: int,
    episode: int,
    step: int,
    action: int,
    model_id: str,
    *,
    t_obs_sent_ns: int,
    t_obs_recv_ns: int,
    decision_latency_s: float,
    t_sent_ns: int | None = None,
    flags: int = 0,
    epoch: int = 0,
) -> bytes:
    """Encode one action message (160 bytes).

    `action` is an index 0..8 (asvnav.sim.layout); `t_obs_sent_ns` echoes the observation's
    send time, `t_obs_recv_ns` is when the vessel received it and `t_sent_ns` (default now)
    when the action left, all Unix epoch nanoseconds. `decision_latency_s` is the time the
    vessel spent from receipt to decision (finite, >= 0). `epoch` echoes the observation's.
    `model_id` must be printable (no control characters).
    """
    latency = float(decision_latency_s)
    if not math.isfinite(latency) or latency < 0:
        raise ProtocolError(f"decision latency must be finite and >= 0, got {latency!r}")
    flags = _check_int(flags, 0, 0xFFFF, "flags")
    if flags & ~_ACTION_FLAGS_KNOWN:
        raise ProtocolError(f"unknown action flags 0x{flags:04x}")
    model_raw = _pack_text(model_id, MODEL_ID_MAX_BYTES, "model id")
    _check_model_id(model_id)
    return ACTION_STRUCT.pack(
        ACTION_MAGIC,
        PROTOCOL_VERSION,
        _check_int(action, 0, N_ACTIONS - 1, "action"),
        flags,
        _check_int(validate_vessel_id(vessel), 0, _U32_MAX, "vessel"),
        _check_int(episode, 0, _U32_MAX, "episode"),
        _check_int(step, 0, _U64_MAX, "step"),
        _check_int(epoch, 0, EPOCH_MAX, "epoch"),
        _check_int(t_obs_sent_ns, _I64_MIN, _I64_MAX, "t_obs_sent_ns"),
        _check_int(t_obs_recv_ns, _I64_MIN, _I64_MAX, "t_obs_recv_ns"),
        _check_int(time.time_ns() if t_sent_ns is None else t_sent_ns, _I64_MIN, _I64_MAX, "t"),
        latency,
        _pack_text(validate_run_id(run), RUN_ID_MAX_LEN, "run id"),
        model_raw,
    )


def decode_action(buf: bytes | bytearray | memoryview) -> ActionMessage:
    """Decode an action message; raise ProtocolError if it is malformed."""
    data = _to_bytes(buf)
    if len(data) != ACTION_SIZE:
        raise ProtocolError(f"action message must be {ACTION_SIZE} bytes, got {len(data)}")
    (
        magic,
        version,
        action,
        flags,
        vessel,
        episode,
        step,
        epoch,
        t_obs_sent,
        t_obs_recv,
        t_sent,
        latency,
        run_raw,
        model_raw,
    ) = ACTION_STRUCT.unpack(data)
    if magic != ACTION_MAGIC:
        raise ProtocolError(f"bad action magic {magic!r}, expected {ACTION_MAGIC!r}")
    if version != PROTOCOL_VERSION:
        raise ProtocolError(f"unsupported protocol version {version} (this is {PROTOCOL_VERSION})")
    if action >= N_ACTIONS:
        raise ProtocolError(f"action index {action} out of range 0..{N_ACTIONS - 1}")
    if flags & ~_ACTION_FLAGS_KNOWN:
        raise ProtocolError(f"unknown action flags 0x{flags:04x}")
    if not math.isfinite(latency) or latency < 0:
        raise ProtocolError(f"decision latency must be finite and >= 0, got {latency!r}")
    run = validate_run_id(_unpack_text(run_raw, "run id"))
    model_id = _check_model_id(_unpack_text(model_raw, "model id"))
    return ActionMessage(
        run, vessel, episode, step, action, model_id, t_obs_sent, t_obs_recv, t_sent, latency,
        flags, epoch,
    )


# ---------------------------------------------------------------------------------------
# Observation order (the vessel's acceptance rule)
# ---------------------------------------------------------------------------------------

#: `ObsOrder.admit` verdicts. Accepted: NEXT (same epoch, a later step) and NEW_EPOCH.
NEXT: Final = "next"
NEW_EPOCH: Final = "new_epoch"
DUPLICATE: Final = "duplicate"
STALE: Final = "stale"
JUMP: Final = "jump"
EPISODE_CHANGED: Final = "episode_changed"
ACCEPTED: Final = (NEXT, NEW_EPOCH)


class ObsOrder:
    """Which observations a vessel answers, by (epoch, episode, step) (docs/protocol.md).

    - an epoch other than the current one starts a new episode: accepted whatever its step
      (a bridge draws a fresh epoch per episode, and after a restart);
    - within the epoch, the episode must stay the same and the step must grow: an equal step
      is a duplicate, a smaller one stale; a step more than
      ``STEP_JUMP_SLACK + STEP_JUMP_RATE * seconds since the last accepted one`` ahead is an
      implausible jump (a forged step 2**64-1 cannot lock the vessel out).

    Not thread-safe: the caller holds its own lock.
    """

    def __init__(self, slack: int = STEP_JUMP_SLACK, rate: float = STEP_JUMP_RATE) -> None:
        self.slack = int(slack)
        self.rate = float(rate)
        self.epoch: int | None = None
        self.episode = 0
        self.step = 0
        self._t = 0.0
        self.epochs = 0

    def reset(self) -> None:
        """Forget the current epoch: the next observation is accepted as a new one."""
        self.epoch = None

    @property
    def last(self) -> tuple[int, int] | None:
        """(episode, step) last accepted, or None."""
        return None if self.epoch is None else (self.episode, self.step)

    def admit(self, epoch: int, episode: int, step: int, now: float) -> str:
        """The verdict on one observation (now: `time.monotonic()`); updates the state if
        accepted (NEXT or NEW_EPOCH). Never raises for integer inputs."""
        if self.epoch is None or epoch != self.epoch:
            self.epoch, self.episode, self.step, self._t = epoch, episode, step, now
            self.epochs += 1
            return NEW_EPOCH
        if episode != self.episode:
            return EPISODE_CHANGED
        if step == self.step:
            return DUPLICATE
        if step < self.step:
            return STALE
        allowed = self.slack + self.rate * max(0.0, now - self._t)
        if step - self.step > allowed:
            return JUMP
        self.step, self._t = step, now
        return NEXT


# ---------------------------------------------------------------------------------------
# JSON messages (status, control, episode)
# ---------------------------------------------------------------------------------------


def _finite_json(value: Any) -> Any:
    """Replace non-finite floats by None so that the output is strict JSON."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): _finite_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite_json(v) for v in value]
    if isinstance(value, np.generic):
        return _finite_json(value.item())
    return value


def encode_json(message: dict[str, Any]) -> bytes:
    """Encode a JSON message (adds ``"v": JSON_VERSION``); NaN/inf become null."""
    body = {"v": JSON_VERSION, **_finite_json(message)}
    return json.dumps(body, separators=(",", ":"), allow_nan=False).encode("utf-8")


def _reject_constant(name: str) -> Any:
    raise ProtocolError(f"non-finite number {name} in JSON message")


def _finite_float(text: str) -> float:
    """A JSON number with a fraction or exponent; one that overflows (1e999) is refused."""
    value = float(text)
    if not math.isfinite(value):
        raise ProtocolError(f"JSON number {printable(text, 40)} is beyond float64's range")
    return value


def _brief(value: Any) -> str:
    """A short printable description of a decoded JSON value for an error text."""
    if isinstance(value, dict | list):
        return f"a JSON {'object' if isinstance(value, dict) else 'array'}"
    return printable(repr(value), 40)


def _is_int(value: Any) -> TypeGuard[int]:
    """True for a JSON integer (not a bool, not a float)."""
    return type(value) is int


def decode_json(buf: bytes | bytearray | memoryview | str,
                max_bytes: int = JSON_MAX_BYTES) -> dict[str, Any]:
    """Decode a JSON message: an object with ``"v" == JSON_VERSION`` (an integer: true or
    1.0 do not count), at most `max_bytes` long; else ProtocolError."""
    if isinstance(buf, str):
        if len(buf) > max_bytes:
            raise ProtocolError(f"JSON message longer than {max_bytes} bytes")
        text = buf
    else:
        data = _to_bytes(buf)
        if len(data) > max_bytes:
            raise ProtocolError(f"JSON message longer than {max_bytes} bytes")
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError:
            raise ProtocolError("JSON message is not valid UTF-8") from None
    try:
        body = json.loads(text, parse_constant=_reject_constant, parse_float=_finite_float)
    except ProtocolError:
        raise
    except (ValueError, RecursionError) as exc:
        raise ProtocolError(f"malformed JSON message: {printable(exc, 120)}") from None
    if not isinstance(body, dict):
        raise ProtocolError("JSON message must be an object")
    if json_depth(body, JSON_MAX_DEPTH) > JSON_MAX_DEPTH:
        raise ProtocolError(f"JSON message nested deeper than {JSON_MAX_DEPTH}")
    version = body.get("v")
    if not _is_int(version) or version != JSON_VERSION:
        raise ProtocolError(f"unsupported JSON message version {_brief(version)}")
    return body


@dataclass(frozen=True, slots=True)
class EpisodeMessage:
    """End of an episode of a run: which episode, why it ended, optional per-run details.

    epoch: the nonce of the episode that ended (None from senders that do not give it)."""

    run: str
    episode: int
    t_sent_ns: int
    reason: str = ""
    info: dict[str, Any] | None = None
    epoch: int | None = None


def encode_episode(
    run: str,
    episode: int,
    reason: str = "",
    info: dict[str, Any] | None = None,
    t_sent_ns: int | None = None,
    *,
    epoch: int | None = None,
) -> bytes:
    """Encode an end-of-episode message (JSON) for ``asvnav/<run>/episode``."""
    body: dict[str, Any] = {
        "type": "episode_end",
        "run": validate_run_id(run),
        "episode": _check_int(episode, 0, _U32_MAX, "episode"),
        "t_sent_ns": time.time_ns() if t_sent_ns is None else int(t_sent_ns),
        "reason": str(reason),
    }
    if epoch is not None:
        body["epoch"] = _check_int(epoch, 0, EPOCH_MAX, "epoch")
    if info is not None:
        body["info"] = info
    return encode_json(body)


def decode_episode(buf: bytes | bytearray | memoryview | str) -> EpisodeMessage:
    """Decode an end-of-episode message; raise ProtocolError if it is malformed."""
    body = decode_json(buf)
    if body.get("type") != "episode_end":
        raise ProtocolError(f"not an episode message (type {_brief(body.get('type'))})")
    run = body.get("run")
    if not isinstance(run, str):
        raise ProtocolError("episode message without a run id")
    validate_run_id(run)
    episode = body.get("episode")
    t_sent = body.get("t_sent_ns")
    reason = body.get("reason", "")
    info = body.get("info")
    epoch = body.get("epoch")
    if not _is_int(episode) or not 0 <= episode <= _U32_MAX:
        raise ProtocolError(f"bad episode number {_brief(episode)}")
    if not _is_int(t_sent):
        raise ProtocolError(f"bad t_sent_ns {_brief(t_sent)}")
    if not isinstance(reason, str):
        raise ProtocolError("bad reason: not a string")
    if info is not None and not isinstance(info, dict):
        raise ProtocolError("episode info must be an object")
    if epoch is not None and (not _is_int(epoch) or not 0 <= epoch <= EPOCH_MAX):
        raise ProtocolError(f"bad epoch {_brief(epoch)}")
    return EpisodeMessage(run, episode, t_sent, reason, info, epoch)


def encode_reload_request(path: str | None = None) -> bytes:
    """Payload of a ``control/reload`` query: reload `path`, or the current file if None."""
    return encode_json({} if path is None else {"path": str(path)})


def check_reset_request(buf: bytes | bytearray | memoryview | None) -> None:
    """Check a ``control/reset`` query's payload: empty, or a JSON message (``{"v":1}``) of
    at most CONTROL_MAX_BYTES; raises ProtocolError otherwise."""
    if buf is None or len(buf) == 0:
        return
    decode_json(buf, max_bytes=CONTROL_MAX_BYTES)


def decode_reload_request(buf: bytes | bytearray | memoryview | str | None) -> str | None:
    """Model path asked for by a ``control/reload`` query (None: reload the current file).

    An empty payload means "reload the current file". The payload is at most
    CONTROL_MAX_BYTES; the path a non-empty string of at most RELOAD_PATH_MAX_BYTES UTF-8
    bytes without NUL or other non-printable characters (a lone surrogate is refused too).
    Error texts never repeat the path.
    """
    if buf is None or (not isinstance(buf, str) and len(buf) == 0):
        return None
    body = decode_json(buf, max_bytes=CONTROL_MAX_BYTES)
    path = body.get("path")
    if path is None:
        return None
    if not isinstance(path, str) or not path:
        raise ProtocolError("reload 'path' must be a non-empty string")
    try:
        raw = path.encode("utf-8")
    except UnicodeEncodeError:
        raise ProtocolError("reload 'path' is not valid UTF-8 (lone surrogate)") from None
    if len(raw) > RELOAD_PATH_MAX_BYTES:
        raise ProtocolError(f"reload 'path' is longer than {RELOAD_PATH_MAX_BYTES} bytes")
    if not path.isprintable():
        raise ProtocolError("reload 'path' holds NUL or other non-printable characters")
    return path
