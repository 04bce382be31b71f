"""The per-vessel runtime: observations in, actions out, over Zenoh.

One process per vessel. It subscribes to ``asvnav/<run>/vessel/<id>/obs``, decides with its
policy and publishes the action on ``.../action`` with the same episode and step number.
It serves ``.../status`` (JSON) and ``.../control/reload`` / ``.../control/reset``, and holds
the liveliness token ``.../alive`` while it runs. See docs/runtime.md and docs/protocol.md.

Threads:

- decisions run in the observation subscriber's callback, which zenoh runs on one
  dedicated thread; every decision holds `VesselRuntime.lock`;
- the main thread polls the model file (every `watch_interval` seconds) and serves reload
  requests: it loads and validates a new model *outside* the lock, then swaps it in under
  the lock, i.e. between two decisions. No decision is lost or repeated, and the first
  decision after the swap carries the new model id.

This module imports only the standard library, numpy, zenoh and asvnav's protocol, policy
and layout modules; onnxruntime comes in with a learned policy. Never torch or matplotlib.
"""

from __future__ import annotations

import gc
import logging
import os
import queue
import signal
import socket
import stat
import struct
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any

import numpy as np

from asvnav import protocol as P
from asvnav.errors import UserError
from asvnav.policies.base import Policy, make_policy
from asvnav.ratelog import RateLimitedLog
from asvnav.sim.layout import HOLD_ACTION, N_ACTIONS, OBS_DIM

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger(__name__)

#: Policies whose decisions come from an ONNX model file.
MODEL_POLICIES = ("iqn", "adaptive-iqn", "dqn")
#: Decision latencies kept for the status percentiles (a ring buffer).
LATENCY_WINDOW = 4096
#: Recent warnings kept for the status reply.
WARNINGS_KEPT = 20
#: Default period (s) of the model file check.
WATCH_INTERVAL = 0.5
#: Largest model file a vessel loads (bytes); checked before anything is read.
MODEL_MAX_BYTES = 64 * 1024 * 1024
#: Longest error or warning text kept for a reply or the status (characters).
ERROR_MAX_CHARS = 300
#: Reload requests waiting for the main thread at most; more are answered "busy".
PENDING_RELOADS_MAX = 8
#: The one answer for any path that is not under the models directory: it never tells
#: whether such a path exists, or what it is.
OUTSIDE_MODELS_DIR = "not a model file under the vessel's models directory"

#: The first 12 bytes of an observation (magic, version, flags, reserved, vessel), compared
#: as bytes by the fast path, and the rest (episode, step, epoch, t_sent_ns, run, the 39
#: values), unpacked at once: together `asvnav.protocol`'s observation struct.
_OBS_PREFIX = struct.Struct("<4sBBHI")
_OBS_REST = struct.Struct(f"<IQQq{P.RUN_ID_MAX_LEN}s{OBS_DIM}d")
if _OBS_PREFIX.format + _OBS_REST.format[1:] != P.OBS_STRUCT.format:  # pragma: no cover
    raise ImportError("the vessel's fast decoding does not match asvnav.protocol")
_F8 = np.dtype("<f8")
#: A safety layer's "no safe action" before it has decided (never read in practice).
_NONE_SAFE_DEFAULT = np.zeros(1, dtype=bool)
_I64_MAX = 2**63 - 1


class LatencyRing:
    """Bounded ring buffer of the last `size` latencies (seconds), for percentiles."""

    def __init__(self, size: int = LATENCY_WINDOW) -> None:
        self._buf = [0.0] * size  # a list: storing a float is cheaper than into an array
        self._size = size
        self._n = 0

    def add(self, value: float) -> None:
        """Record one latency (s)."""
        self._buf[self._n % self._size] = value
        self._n += 1

    def snapshot(self) -> np.ndarray:
        """Copy of the recorded latencies: float64 [min(n, size)] (order not meaningful)."""
        return np.array(self._buf[: min(self._n, self._size)], dtype=np.float64)

    @staticmethod
    def summary_ms(values: np.ndarray) -> dict[str, float | int | None]:
        """{"n", "p50", "p99", "max"} in milliseconds of a latency array [N] in seconds."""
        if values.size == 0:
            return {"n": 0, "p50": None, "p99": None, "max": None}
        p50, p99 = np.percentile(values, [50.0, 99.0]) * 1e3
        return {"n": int(values.size), "p50": float(p50), "p99": float(p99),
                "max": float(values.max() * 1e3)}


class StageProfile:
    """Per-stage times of the latest decisions (`--profile-stages`), for the status reply.

    A decision records its path ("fast" or "generic"), the names of its stages, and its
    `time.perf_counter_ns()` marks: the callback's entry, then one at the end of each stage.
    """

    def __init__(self, size: int = LATENCY_WINDOW) -> None:
        self._rows: deque[tuple[str, tuple[str, ...], list[int]]] = deque(maxlen=size)

    def add(self, path: str, stages: tuple[str, ...], marks: list[int]) -> None:
        """Record one decision's marks [len(stages) + 1] (ns); a decision that ended early
        (with fewer marks) is not recorded."""
        if len(marks) == len(stages) + 1:
            self._rows.append((path, stages, marks[:]))

    def snapshot(self) -> list[tuple[str, tuple[str, ...], list[int]]]:
        """The recorded decisions (path, stages, marks), oldest first."""
        return list(self._rows)

    @staticmethod
    def summary_us(rows: list[tuple[str, tuple[str, ...], list[int]]]) -> dict[str, Any]:
        """{path: {"n", "stages": [[name, {"p50", "p99", "mean"}], ...], "total": {...}}}
        in µs of `snapshot()` rows, stages in their order (a path whose stages changed
        keeps the latest)."""
        groups: dict[str, tuple[tuple[str, ...], list[list[int]]]] = {}
        for path, stages, marks in rows:
            if path not in groups or groups[path][0] != stages:
                groups[path] = (stages, [])
            groups[path][1].append(marks)
        out: dict[str, Any] = {}
        for path, (stages, marks_rows) in groups.items():
            t = np.diff(np.array(marks_rows, dtype=np.int64), axis=1) / 1e3  # [N, S] µs
            out[path] = {
                "n": len(marks_rows),
                "stages": [[name, _percentiles(t[:, i])] for i, name in enumerate(stages)],
                "total": _percentiles(t.sum(axis=1)),
            }
        return out


def _percentiles(values: np.ndarray) -> dict[str, float]:
    """{"p50", "p99", "mean"} of values [N] (N >= 1)."""
    p50, p99 = np.percentile(values, [50.0, 99.0])
    return {"p50": round(float(p50), 3), "p99": round(float(p99), 3),
            "mean": round(float(values.mean()), 3)}


def file_signature(path: Path) -> tuple[int, int, int, int] | None:
    """(device, inode, size, mtime_ns) of `path` (following symlinks), or None if missing
    or not statable (a NUL byte or a lone surrogate in the name too)."""
    try:
        st = os.stat(path)
    except (OSError, ValueError):
        return None
    return (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)


class ModelPathError(ValueError):
    """A reload path that the vessel refuses (outside its models directory, not a regular
    file, too large). The message is short and never tells what lies outside the directory."""


def resolve_model_path(requested: str | os.PathLike[str], models_dir: Path,
                       max_bytes: int = MODEL_MAX_BYTES) -> tuple[Path, Path]:
    """Check a model path before anything is read; returns (path, resolved path).

    requested: absolute, or relative to `models_dir`. The resolved path (symlinks followed)
    must lie under the resolved `models_dir`, and be a regular file of at most `max_bytes`
    bytes; this is checked with ``os.open(O_NONBLOCK | O_NOFOLLOW)`` + ``fstat``, so a FIFO
    or a device is refused without blocking or reading. Raises ModelPathError.
    """
    try:
        raw = os.fspath(requested)
        if not isinstance(raw, str) or not raw or "\x00" in raw:
            raise ModelPathError("invalid model path")
        raw.encode("utf-8")
        root = os.path.realpath(models_dir)
        path = Path(os.path.abspath(os.path.join(root if not os.path.isabs(raw) else "", raw)))
        real = os.path.realpath(path)
    except ModelPathError:
        raise
    except (ValueError, OSError, TypeError):  # NUL, surrogates, loops...
        raise ModelPathError("invalid model path") from None
    if os.path.commonpath([real, root]) != root or real == root:
        raise ModelPathError(OUTSIDE_MODELS_DIR)
    try:  # the type first, without opening: opening some devices has side effects
        if not stat.S_ISREG(os.stat(real, follow_symlinks=False).st_mode):
            raise ModelPathError("not a regular file (a directory, FIFO, device or socket)")
    except FileNotFoundError:
        raise ModelPathError("model file not found in the models directory") from None
    except OSError as exc:
        raise ModelPathError(f"cannot open the model file ({exc.strerror})") from None
    flags = os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(real, flags)
    except FileNotFoundError:
        raise ModelPathError("model file not found in the models directory") from None
    except OSError as exc:
        raise ModelPathError(f"cannot open the model file ({exc.strerror})") from None
    try:
        st = os.fstat(fd)
    finally:
        os.close(fd)
    if not stat.S_ISREG(st.st_mode):
        raise ModelPathError("not a regular file (a directory, FIFO, device or socket)")
    if st.st_size > max_bytes:
        raise ModelPathError(f"model file is larger than {max_bytes} bytes")
    return path, Path(real)


def policy_params(
    policy_name: str, model: str | os.PathLike[str] | None, risk: str | None
) -> dict[str, Any]:
    """The make_policy parameters for `policy_name` with the CLI's --model and --risk.

    Raises UserError for combinations that make no sense (a model for apf, --risk for dqn).
    """
    params: dict[str, Any] = {}
    policy_name = policy_name.removesuffix("+shield")  # the base policy's parameters
    if policy_name in MODEL_POLICIES:
        if model is not None:
            params["model"] = os.fspath(model)
    elif model is not None:
        raise UserError(f"--policy {policy_name} takes no model (drop --model)")
    if risk is not None:
        if policy_name == "iqn":
            params["risk"] = risk
        elif policy_name == "adaptive-iqn":
            if risk != "adaptive":
                raise UserError("--policy adaptive-iqn always uses --risk adaptive")
        else:
            raise UserError(f"--risk applies to iqn policies, not to --policy {policy_name}")
    return params


def _check_probe(policy: Policy) -> None:
    """Run `policy` on a few observations; raise ValueError unless it gives valid actions."""
    obs = np.zeros((3, OBS_DIM), dtype=np.float64)
    obs[1, 0:2] = (20.0, 5.0)  # a goal ahead
    obs[2, 0:4] = (-10.0, 30.0, 1.0, 0.0)  # a goal behind, moving
    obs[2, 19:23] = (6.0, -1.0, -1.0, 0.0)  # and a vessel close ahead
    actions = np.asarray(policy.act(obs))
    if actions.shape != (3,) or not np.issubdtype(actions.dtype, np.integer):
        raise ValueError(f"test decision gave {actions.dtype} {actions.shape}, expected int [3]")
    if actions.min() < 0 or actions.max() >= N_ACTIONS:
        raise ValueError(f"test decision gave actions outside 0..{N_ACTIONS - 1}: {actions}")


@dataclass
class _Reload:
    """A reload request for the main thread: a path (None: the current one) and its query."""

    path: str | None
    query: Any  # zenoh.Query, replied to by the main thread


def _bounded(text: object) -> str:
    """An error or warning text made printable and cut to ERROR_MAX_CHARS."""
    return P.printable(text, ERROR_MAX_CHARS)


class VesselRuntime:
    """One vessel on an open zenoh session: decide, publish, serve status and control.

    Create it, call `start()`, then call `run(stop)` on the main thread (or `poll()`
    periodically yourself), and `close()` at the end. The session stays the caller's.
    """

    def __init__(
        self,
        session: zenoh.Session,
        run: str,
        vessel_id: int,
        policy_name: str,
        policy: Policy,
        params: Mapping[str, Any] | None = None,
        watch_interval: float = WATCH_INTERVAL,
        models_dir: str | os.PathLike[str] | None = None,
        *,
        fast_path: bool = True,
        profile_stages: bool = False,
    ) -> None:
        self.run_id = P.validate_run_id(run)
        self.vessel_id = P.validate_vessel_id(vessel_id)
        self.session = session
        self.policy_name = policy_name
        self.policy = policy
        self.params = {k: v for k, v in (params or {}).items() if k != "model"}
        self.watch_interval = float(watch_interval)
        #: Held by every decision and by the model swap.
        self.lock = threading.Lock()
        self._rlog = RateLimitedLog(log)
        self._t_start = time.monotonic()
        # a SimpleQueue: its put is reentrant, so the signal handler (`wake`) can use it
        # even when the signal lands while the main thread is inside `get` (a Queue's lock
        # deadlocked the process there, and SIGTERM never stopped it)
        self._requests: queue.SimpleQueue[_Reload | None] = queue.SimpleQueue()
        self._pending = 0  # reload requests queued, at most PENDING_RELOADS_MAX
        self._pending_lock = threading.Lock()  # never taken by the signal handler
        # decision state (under lock)
        self._order = P.ObsOrder()  # epoch / episode / step acceptance (docs/protocol.md)
        self._latency = LatencyRing()
        self.decisions = 0
        self.stale = 0
        self.duplicates = 0
        self.jumps = 0
        self.rejected = 0
        self.nonfinite = 0
        self.policy_errors = 0
        #: Decisions held because the model gave non-finite Q-values (also policy_errors).
        self.nonfinite_q = 0
        self.warning_count = 0
        self._warnings: deque[str] = deque(maxlen=WARNINGS_KEPT)
        self.last_error: str | None = None
        self.last_rejection: str | None = None
        self.episodes_ended = 0
        self.last_episode: int | None = None
        self.swaps = 0
        #: decisions a safety layer changed; fresh starts of the policy's memory
        self.interventions = 0
        self.memory_starts = 0
        # model state
        model = getattr(policy, "model", None)
        # absolute, but symlinks kept: switching a symlink is a way to deploy
        self.model_path: Path | None = (
            Path(os.path.abspath(model.path)) if model is not None else None
        )
        self._model_sig = file_signature(self.model_path) if self.model_path else None
        self._failed_sig: tuple[int, int, int, int] | None = None
        self._missing_reported = False
        #: reloads accept only regular files under this directory (resolved)
        self.models_dir: Path | None = None
        if self.model_path is not None:
            self.models_dir = Path(os.path.realpath(
                models_dir if models_dir is not None else os.path.dirname(
                    os.path.realpath(self.model_path))))
            if not self.models_dir.is_dir():
                raise UserError(f"--models-dir {P.printable(self.models_dir)} is not a directory")
            try:
                resolve_model_path(self.model_path, self.models_dir)
            except ModelPathError as exc:
                raise UserError(f"--model {P.printable(self.model_path)}: {exc} "
                                f"({P.printable(self.models_dir)}; see --models-dir)") from None
        self.model_id = self._current_model_id()
        if not self.model_id.isprintable():
            raise UserError(f"model id {P.printable(self.model_id)!r} has non-printable "
                            "characters and cannot be sent")
        if len(self.model_id.encode("utf-8")) > P.MODEL_ID_MAX_BYTES:
            raise UserError(f"model id {P.printable(self.model_id)!r} is longer than "
                            f"{P.MODEL_ID_MAX_BYTES} bytes and cannot be sent")
        self._obs_key = P.obs_key(self.run_id, self.vessel_id)
        #: Keyed policies (IQN) draw their samples from (episode, vessel, step): the same
        #: keys as the simulator bridge's in-process source, so both decide identically.
        self._act_keyed: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = getattr(
            policy, "act_keyed", None
        )
        self._keys = np.array([[0, self.vessel_id, 0]], dtype=np.int64)  # [1, 3]
        #: The B = 1 decision of the policy (None: the generic, batched path for all).
        self._decide_one: Callable[..., int] | None = (
            getattr(policy, "decide_one", None) if fast_path else None)
        #: Called with the next step's key after an action is sent (IQN: draws the next
        #: decision's quantile samples ahead, off the round trip).
        self._prepare_next: Callable[[tuple[int, int, int]], None] | None = (
            getattr(policy, "prepare_next", None) if self._decide_one is not None else None)
        self._fast_stages = ("receive", "decode", "order",
                             *getattr(policy, "ONE_STAGES", ("policy",)),
                             "checks", "encode", "put", "count", "prepare")
        self._shielded = hasattr(policy, "last_changed")
        # what a well-formed observation for this vessel starts with, and its run field
        self._obs_prefix = _OBS_PREFIX.pack(P.OBS_MAGIC, P.PROTOCOL_VERSION, 0, 0,
                                            self.vessel_id)
        self._run_raw = self.run_id.encode("utf-8").ljust(P.RUN_ID_MAX_LEN, b"\x00")
        self._model_raw = self.model_id.encode("utf-8")
        #: Stage times of the decisions (None unless profiling: then one list of marks,
        #: reused by every decision).
        self.stage_profile: StageProfile | None = StageProfile() if profile_stages else None
        self._marks: list[int] | None = [] if profile_stages else None
        self._declared: list[Any] = []
        self._token: Any = None
        self._pub: Any = None
        self._closed = False

    # ------------------------------------------------------------------ setup / teardown

    def _current_model_id(self) -> str:
        model_id = getattr(self.policy, "model_id", None)
        return str(model_id) if model_id else self.policy_name

    def start(self) -> None:
        """Declare the publisher, subscribers, queryables and (last) the liveliness token."""
        run, vid = self.run_id, self.vessel_id
        # express: no batching delay. The default priority measured faster than
        # INTERACTIVE_HIGH on loopback (the simulator publishes at the default too).
        # BLOCK: an action is never dropped under congestion (a lost action costs the bridge
        # its whole lockstep deadline; through a router, DROP lost messages regularly).
        import zenoh

        self._pub = self.session.declare_publisher(
            P.action_key(run, vid), express=True,
            congestion_control=zenoh.CongestionControl.BLOCK,
            encoding=zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema("asvnav.action"))
        self._declared.append(self._pub)
        self._declared.append(self.session.declare_subscriber(self._obs_key, self._on_obs))
        self._declared.append(
            self.session.declare_queryable(P.status_key(run, vid), self._on_status)
        )
        self._declared.append(
            self.session.declare_queryable(P.control_key_all(run, vid), self._on_control)
        )
        self._declared.append(self.session.declare_subscriber(P.episode_key(run), self._on_episode))
        self._token = self.session.liveliness().declare_token(P.alive_key(run, vid))
        log.info("vessel %d of run %s up: policy %s, model %s", vid, run, self.policy_name,
                 P.printable(self.model_id))

    def close(self) -> None:
        """Undeclare everything (the token first). Idempotent; leaves the session open."""
        with self.lock:
            if self._closed:
                return
            self._closed = True
        if self._token is not None:
            self._token.undeclare()
        for entity in reversed(self._declared):
            try:
                entity.undeclare()
            except Exception as exc:  # a closed session makes undeclare fail; nothing to do
                log.debug("undeclare failed: %s", exc)
        with self.lock:  # wait for a decision in flight
            pass
        while True:  # answer reload requests that will never be served
            try:
                req = self._requests.get_nowait()
            except queue.Empty:
                break
            if req is not None:
                self._reply_json(req.query, {"ok": False, "error": "vessel shutting down"})
        log.info("vessel %d of run %s down", self.vessel_id, self.run_id)

    # ------------------------------------------------------------------ hot path

    def _reject(self, reason: str) -> None:
        reason = _bounded(reason)
        with self.lock:
            self._count_rejection(reason)
        self._rlog.warning("reject", "vessel %d rejected a message: %s", self.vessel_id, reason)

    def _count_rejection(self, reason: str) -> None:
        """Count a rejected message (call with the lock held)."""
        self.rejected += 1
        self.last_rejection = reason

    def _warn(self, text: str) -> None:
        """Record a warning for the status reply (call with the lock held)."""
        self.warning_count += 1
        self._warnings.append(_bounded(text))

    def _on_obs(self, sample: zenoh.Sample) -> None:
        """Decide for one observation sample and publish the action (same episode and step).

        The fast path takes a well-formed, finite observation for this vessel and run
        (compared as raw bytes with what such a message must hold) to a policy with
        `decide_one`; everything else (and every policy without one) takes the generic
        path, which decodes with `asvnav.protocol` and reports what is wrong. Both give the
        same action and the same action message.
        """
        t_recv_ns = time.time_ns()
        t0 = time.perf_counter_ns()
        marks = self._marks
        if marks is not None:
            marks.clear()
            marks.append(t0)
        data = sample.payload.to_bytes()
        if marks is not None:
            marks.append(time.perf_counter_ns())
        if (self._decide_one is not None and len(data) == P.OBS_SIZE
                and data.startswith(self._obs_prefix)):
            fields = _OBS_REST.unpack_from(data, _OBS_PREFIX.size)
            row = fields[5:]
            # this run; finite and within float32's range (a NaN makes the sum fail the
            # test); a step that fits the int64 keys (the generic path wraps others)
            if (fields[4] == self._run_raw and sum(map(abs, row)) <= P.FLOAT32_MAX
                    and fields[1] <= _I64_MAX):
                self._decide_fast(data, row, fields[0], fields[1], fields[2], fields[3],
                                  t_recv_ns, t0, marks)
                return
        self._decide_generic(data, t_recv_ns, t0, marks)

    def _decide_fast(self, data: bytes, row: tuple[float, ...], episode: int, step: int,
                     epoch: int, t_sent: int, t_recv_ns: int, t0: int,
                     marks: list[int] | None) -> None:
        """The fast path's decision: obs [39] is a view on `data`, row its values."""
        obs = np.frombuffer(data, dtype=_F8, count=OBS_DIM, offset=P.OBS_HEADER_SIZE)
        if marks is not None:
            marks.append(time.perf_counter_ns())
        with self.lock:
            if self._closed:
                return
            verdict = self._order.admit(epoch, episode, step, time.monotonic())
            if verdict not in P.ACCEPTED:
                self._refuse_order(verdict, episode, step)
                return
            if marks is not None:
                marks.append(time.perf_counter_ns())
            policy = self.policy
            decide_one = self._decide_one
            assert decide_one is not None  # the fast path is only taken with one
            held_q = getattr(policy, "nonfinite_q", 0)
            try:
                action = decide_one(obs, row, (episode, self.vessel_id, step), marks)
                flags = self._shield_flags() if self._shielded else 0
                if not 0 <= action < N_ACTIONS:
                    raise ValueError(f"policy returned action {action}")
                if getattr(policy, "nonfinite_q", 0) != held_q:
                    raise ValueError("the model gave non-finite Q-values")
            except Exception as exc:  # the loop must go on: hold and report
                action, flags = self._policy_failed(exc, step, held_q)
            now = time.perf_counter_ns()
            if marks is not None:
                marks.append(now)
            latency = (now - t0) / 1e9
            try:  # the fields are in range by construction (decoded, checked above)
                payload = P.ACTION_STRUCT.pack(
                    P.ACTION_MAGIC, P.PROTOCOL_VERSION, action, flags, self.vessel_id,
                    episode, step, epoch, t_sent, t_recv_ns, time.time_ns(), latency,
                    self._run_raw, self._model_raw)
                if marks is not None:
                    marks.append(time.perf_counter_ns())
                self._pub.put(payload)
            except Exception as exc:  # e.g. the session closing under us: report, go on
                self._publish_failed(exc, step)
                return
            if marks is not None:
                marks.append(time.perf_counter_ns())
            self._latency.add(latency)
            self.decisions += 1
            if marks is not None:
                marks.append(time.perf_counter_ns())
            if self._prepare_next is not None:  # the action is out: off the round trip
                try:
                    self._prepare_next((episode, self.vessel_id, step + 1))
                except Exception as exc:  # only an optimization: the next decision draws
                    self._rlog.warning("prepare", "vessel %d: prepare_next failed: %r",
                                       self.vessel_id, exc)
            if marks is not None:
                marks.append(time.perf_counter_ns())
                self._record("fast", self._fast_stages, marks)

    #: The stages of the generic path.
    GENERIC_STAGES = ("receive", "decode", "order", "policy", "checks", "encode", "put",
                      "count")

    def _decide_generic(self, data: bytes, t_recv_ns: int, t0: int,
                        marks: list[int] | None) -> None:
        """The generic path: `asvnav.protocol`'s decoding and the batched policy call."""
        try:
            msg = P.decode_obs(data, strict=False)
        except P.ProtocolError as exc:
            self._reject(str(exc))
            return
        if msg.run != self.run_id or msg.vessel != self.vessel_id:
            self._reject(
                f"observation for run {msg.run!r} vessel {msg.vessel} arrived on {self._obs_key}"
            )
            return
        if marks is not None:
            marks.append(time.perf_counter_ns())
        with self.lock:
            if self._closed:
                return
            verdict = self._order.admit(msg.epoch, msg.episode, msg.step, time.monotonic())
            if verdict not in P.ACCEPTED:
                self._refuse_order(verdict, msg.episode, msg.step)
                return
            if marks is not None:
                marks.append(time.perf_counter_ns())
            flags = 0
            if not msg.finite:
                action = HOLD_ACTION
                flags = P.ACTION_FLAG_NONFINITE_OBS
                self.nonfinite += 1
                bad = np.flatnonzero(~(np.abs(msg.obs) <= P.FLOAT32_MAX)).tolist()
                self._warn(
                    f"episode {msg.episode} step {msg.step}: non-finite observation "
                    f"(slots {bad}); sent HOLD action {HOLD_ACTION}"
                )
                self._rlog.warning(
                    "nonfinite", "vessel %d: non-finite observation at step %d, holding",
                    self.vessel_id, msg.step,
                )
                if marks is not None:
                    marks.append(time.perf_counter_ns())
            else:
                held_q = getattr(self.policy, "nonfinite_q", 0)
                try:
                    if self._act_keyed is not None:
                        keys = self._keys
                        # a step past int64 (the protocol's steps are uint64) keeps its
                        # 64 bits in the int64 key: the same step, the same draws
                        keys[0, 0] = msg.episode
                        keys[0, 2] = msg.step - (msg.step > _I64_MAX) * 2**64
                        action = int(self._act_keyed(msg.obs[None, :], keys)[0])
                    else:
                        action = int(self.policy.act(msg.obs[None, :])[0])
                    if marks is not None:
                        marks.append(time.perf_counter_ns())
                    flags = self._shield_flags() if self._shielded else 0
                    if not 0 <= action < N_ACTIONS:
                        raise ValueError(f"policy returned action {action}")
                    if getattr(self.policy, "nonfinite_q", 0) != held_q:
                        raise ValueError("the model gave non-finite Q-values")
                except Exception as exc:  # the loop must go on: hold and report
                    action, flags = self._policy_failed(exc, msg.step, held_q)
            now = time.perf_counter_ns()
            if marks is not None:
                marks.append(now)
            latency = (now - t0) / 1e9
            try:
                payload = P.encode_action(
                    self.run_id,
                    self.vessel_id,
                    msg.episode,
                    msg.step,
                    action,
                    self.model_id,
                    t_obs_sent_ns=msg.t_sent_ns,
                    t_obs_recv_ns=t_recv_ns,
                    decision_latency_s=latency,
                    flags=flags,
                    epoch=msg.epoch,
                )
                if marks is not None:
                    marks.append(time.perf_counter_ns())
                self._pub.put(payload)
            except Exception as exc:  # e.g. the session closing under us: report, go on
                self._publish_failed(exc, msg.step)
                return
            if marks is not None:
                marks.append(time.perf_counter_ns())
            self._latency.add(latency)
            self.decisions += 1
            if marks is not None:
                marks.append(time.perf_counter_ns())
                self._record("generic", self.GENERIC_STAGES, marks)

    def _record(self, path: str, stages: tuple[str, ...], marks: list[int]) -> None:
        """Keep a profiled decision's marks (lock held)."""
        if self.stage_profile is not None:
            self.stage_profile.add(path, stages, marks)

    def _policy_failed(self, exc: Exception, step: int, held_q: int) -> tuple[int, int]:
        """Count and report a failed decision (lock held); returns (HOLD_ACTION, flags)."""
        self.policy_errors += 1
        self.nonfinite_q += getattr(self.policy, "nonfinite_q", 0) != held_q
        self.last_error = f"policy failed at step {step}: {exc!r}"
        self._warn(self.last_error)
        self._rlog.warning("policy", "vessel %d: %s", self.vessel_id, self.last_error)
        return HOLD_ACTION, P.ACTION_FLAG_POLICY_ERROR

    def _publish_failed(self, exc: Exception, step: int) -> None:
        """Report an action that could not be published (lock held)."""
        self.last_error = f"could not publish the action of step {step}: {exc!r}"
        self._warn(self.last_error)
        self._rlog.warning("publish", "vessel %d: %s", self.vessel_id, self.last_error)

    def _shield_flags(self) -> int:
        """Action flags of a safety layer's last decision (0 without one); counts its
        interventions and the fresh starts of its memory."""
        changed = getattr(self.policy, "last_changed", None)
        if changed is None:
            return 0
        starts = int(getattr(self.policy, "memory_starts", 0))
        if starts != self.memory_starts:
            log.info("vessel %d: the policy's memory starts afresh (start %d of this "
                     "process)", self.vessel_id, starts)
            self.memory_starts = starts
        flags = 0
        if len(changed) and bool(changed[0]):
            flags |= P.ACTION_FLAG_SHIELD_CHANGED
            self.interventions += 1
        if bool(getattr(self.policy, "last_none_safe", _NONE_SAFE_DEFAULT)[0]):
            flags |= P.ACTION_FLAG_SHIELD_NONE_SAFE
        return flags

    def _refuse_order(self, verdict: str, episode: int, step: int) -> None:
        """Count an observation that does not fit the order (call with the lock held)."""
        if verdict == P.DUPLICATE:
            self.duplicates += 1
        elif verdict == P.STALE:
            self.stale += 1
        else:  # an implausible step jump, or another episode under the same epoch
            self.jumps += 1
            last = self._order.last
            why = (f"step {step} is an implausible jump from step {last[1] if last else '-'}"
                   if verdict == P.JUMP else
                   f"episode {episode} under the epoch of episode {last[0] if last else '-'}")
            self._count_rejection(f"observation refused: {why}")
            self._rlog.warning("order", "vessel %d refused an observation: %s",
                               self.vessel_id, why)

    # ------------------------------------------------------------------ status / control

    def status(self) -> dict[str, Any]:
        """The status reply as a dict (see docs/runtime.md for the fields)."""
        with self.lock:
            lat = self._latency.snapshot()
            body: dict[str, Any] = {
                "type": "status",
                "run": self.run_id,
                "vessel": self.vessel_id,
                "policy": self.policy_name,
                "model_id": self.model_id,
                "model_path": str(self.model_path) if self.model_path else None,
                "model_metadata": dict(getattr(getattr(self.policy, "model", None),
                                               "metadata", None) or {}),
                "models_dir": str(self.models_dir) if self.models_dir else None,
                "decisions": self.decisions,
                "last_step": list(self._order.last) if self._order.last else None,
                "epochs": self._order.epochs,
                "stale": self.stale,
                "duplicates": self.duplicates,
                "implausible": self.jumps,
                "rejected": self.rejected,
                "last_rejection": self.last_rejection,
                "nonfinite_obs": self.nonfinite,
                "policy_errors": self.policy_errors,
                "nonfinite_q": self.nonfinite_q,
                "warning_count": self.warning_count,
                "warnings": list(self._warnings),
                "last_error": self.last_error,
                "swaps": self.swaps,
                "interventions": self.interventions,
                "memory_resets": self.memory_starts,
                "episodes_ended": self.episodes_ended,
                "last_episode_ended": self.last_episode,
                "uptime_s": time.monotonic() - self._t_start,
                "pid": os.getpid(),
                "host": socket.gethostname(),
            }
        body["decision_latency_ms"] = LatencyRing.summary_ms(lat)
        if self.stage_profile is not None:
            with self.lock:
                rows = self.stage_profile.snapshot()
            body["stage_us"] = StageProfile.summary_us(rows)
        return body

    @staticmethod
    def _reply_json(query: Any, body: dict[str, Any], key: str | None = None) -> None:
        """Reply `body` as JSON on `key` (a concrete key; None: the query's own key), or
        with an error reply if `key` is None and the query key is not concrete."""
        import zenoh

        try:
            if key is None:
                key = str(query.key_expr)
                if "*" in key or "$" in key:
                    query.reply_err(P.encode_json(body), encoding=zenoh.Encoding.APPLICATION_JSON)
                    return
            query.reply(key, P.encode_json(body), encoding=zenoh.Encoding.APPLICATION_JSON)
        except Exception as exc:  # the querier may be gone; never kill the runtime for it
            log.warning("could not reply to %s: %s", P.printable(query.key_expr, 200),
                        P.printable(exc, 300))
        finally:
            try:
                query.drop()
            except Exception as exc:
                log.debug("query.drop failed: %s", exc)

    def _on_status(self, query: zenoh.Query) -> None:
        try:
            body = self.status()
        except Exception as exc:  # never let a status query end the process
            log.error("vessel %d: status failed: %s", self.vessel_id, _bounded(repr(exc)))
            body = {"ok": False, "error": "status unavailable"}
        self._reply_json(query, body, P.status_key(self.run_id, self.vessel_id))

    def _on_control(self, query: zenoh.Query) -> None:
        """Serve a control query. Any error gives ``{"ok": false, "error"}``; never raises."""
        try:
            key = P.printable(query.key_expr, 120)
            info = P.parse_key(str(query.key_expr))
            if info.command == "reload":
                payload = query.payload
                if payload is not None and len(payload) > P.CONTROL_MAX_BYTES:
                    raise P.ProtocolError(f"control payload longer than {P.CONTROL_MAX_BYTES} "
                                          "bytes")
                path = P.decode_reload_request(None if payload is None else payload.to_bytes())
                with self._pending_lock:
                    busy = self._pending >= PENDING_RELOADS_MAX
                    if not busy:
                        self._pending += 1
                if busy:
                    self._reply_json(query, {"ok": False, "error": "busy: too many reload "
                                             "requests waiting"})
                else:
                    self._requests.put(_Reload(path, query))  # served by the main thread
                return
            if info.command == "reset":
                payload = query.payload
                if payload is not None and len(payload) > P.CONTROL_MAX_BYTES:
                    raise P.ProtocolError(f"control payload longer than {P.CONTROL_MAX_BYTES} "
                                          "bytes")
                P.check_reset_request(None if payload is None else payload.to_bytes())
                with self.lock:
                    self._order.reset()
                log.info("vessel %d: step tracking reset", self.vessel_id)
                self._reply_json(query, {"ok": True})
                return
            self._reply_json(query, {"ok": False, "error": f"unknown control command in {key}"})
        except P.ProtocolError as exc:
            self._reject(f"control query: {exc}")
            self._reply_json(query, {"ok": False, "error": _bounded(exc)})
        except Exception as exc:  # anything else: answer, count, go on
            self._reject(f"control query failed: {exc!r}")
            self._reply_json(query, {"ok": False, "error": "control query failed"})

    def _on_episode(self, sample: zenoh.Sample) -> None:
        try:
            msg = P.decode_episode(sample.payload.to_bytes())
        except P.ProtocolError as exc:
            self._reject(f"episode message: {exc}")
            return
        except Exception as exc:  # never end the process for a message
            self._reject(f"episode message failed: {exc!r}")
            return
        if msg.run != self.run_id:
            self._reject(f"episode message for run {msg.run!r} on run {self.run_id!r}")
            return
        with self.lock:
            self.episodes_ended += 1
            self.last_episode = msg.episode
        log.info("run %s: episode %d ended (%s)", msg.run, msg.episode,
                 P.printable(msg.reason or "-", 80))

    # ------------------------------------------------------------------ model swap

    def reload(self, path: str | os.PathLike[str] | None = None) -> dict[str, Any]:
        """Load, validate and swap in the model at `path` (None: the watched file).

        Returns {"ok": True, "model_id", "path", "swapped"} or {"ok": False, "error"}; on any
        error the running model stays. A successful reload with a new path makes that path
        the watched one. Runs on the caller's thread; only the swap itself takes the lock.
        """
        if self.model_path is None or self.models_dir is None:
            return {"ok": False, "error": f"policy {self.policy_name} has no model to reload"}
        target = self.model_path
        sig = None
        try:
            target, real = resolve_model_path(path if path is not None else self.model_path,
                                              self.models_dir)
            sig = file_signature(target)
            new, probe = self._load_candidate(real)
        except Exception as exc:  # ModelPathError, ModelError, OSError, onnxruntime's own types
            error = _bounded(str(exc) or type(exc).__name__)
            with self.lock:
                self.last_error = _bounded(f"model not swapped, kept {self.model_id}: {error}")
                self._warn(self.last_error)
            if target == self.model_path:
                self._failed_sig = sig or file_signature(target)
            log.error("vessel %d: %s", self.vessel_id, self.last_error)
            return {"ok": False, "error": error, "model_id": self.model_id}
        del probe
        swapped = new.model_id != self.model_id
        with self.lock:  # between two decisions
            if swapped:
                self.policy.swap_model(new)  # type: ignore[attr-defined]
                self.model_id = self._current_model_id()
                self._model_raw = self.model_id.encode("utf-8")
                self.swaps += 1
            self.model_path = target
            self._model_sig = sig
            self._failed_sig = None
            self._missing_reported = False
        if swapped:
            log.info("vessel %d: now deciding with model %s (%s)", self.vessel_id,
                     P.printable(self.model_id), P.printable(target))
        return {"ok": True, "model_id": self.model_id, "path": str(target), "swapped": swapped}

    def _load_candidate(self, path: Path) -> tuple[Any, Policy]:
        """Load `path` and check it can replace the running model; returns (model, probe).

        Checks: the file loads and validates (`OnnxModel.load`, which also runs a test
        inference), its algorithm matches the running one, and a fresh policy of the same
        kind built on it decides valid actions on test observations.
        """
        from asvnav.policies.learned import ModelError, OnnxModel

        new = OnnxModel.load(path)
        if (len(new.model_id.encode("utf-8")) > P.MODEL_ID_MAX_BYTES
                or not new.model_id.isprintable()):
            raise ModelError(f"{path}: model id {P.printable(new.model_id, 80)!r} cannot be sent "
                             f"(at most {P.MODEL_ID_MAX_BYTES} bytes, printable)")
        current = getattr(self.policy, "model", None)
        if current is not None and new.algo != current.algo:
            raise ModelError(
                f"{path}: a {new.algo} model cannot replace the running {current.algo} model"
            )
        probe = make_policy(self.policy_name, model=new, **self.params)
        _check_probe(probe)
        return new, probe

    def check_model_file(self) -> None:
        """Poll the watched model file; reload it if its signature changed since last load."""
        if self.model_path is None:
            return
        sig = file_signature(self.model_path)
        if sig is None:
            if not self._missing_reported:
                self._missing_reported = True
                with self.lock:
                    self._warn(f"model file {self.model_path} is missing; keeping {self.model_id}")
                log.warning("vessel %d: model file %s is missing", self.vessel_id,
                            P.printable(self.model_path))
            return
        self._missing_reported = False
        if sig == self._model_sig or sig == self._failed_sig:
            return
        time.sleep(0.05)  # let an in-place writer finish; a rename is atomic anyway
        if file_signature(self.model_path) != sig:
            return  # still changing: next poll
        log.info("vessel %d: model file %s changed, reloading", self.vessel_id,
                 P.printable(self.model_path))
        self.reload(None)

    # ------------------------------------------------------------------ main loop

    def poll(self, timeout: float) -> None:
        """Serve reload requests for up to `timeout` s, then check the model file."""
        deadline = time.monotonic() + timeout
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            try:
                req = self._requests.get(timeout=remaining)
            except queue.Empty:
                break
            if req is None:  # wake-up (shutdown)
                return
            with self._pending_lock:
                self._pending -= 1
            try:
                reply = self.reload(req.path)
            except Exception as exc:  # reload catches its own errors; belt and braces
                log.error("vessel %d: reload failed: %s", self.vessel_id, _bounded(repr(exc)))
                reply = {"ok": False, "error": "reload failed", "model_id": self.model_id}
            self._reply_json(req.query, reply)
        try:
            self.check_model_file()
        except Exception as exc:  # the watch must go on, whatever the file system does
            log.error("vessel %d: model file check failed: %s", self.vessel_id,
                      _bounded(repr(exc)))

    def wake(self) -> None:
        """Wake a `poll` in progress (used on shutdown; safe in a signal handler)."""
        self._requests.put(None)

    def run(self, stop: threading.Event) -> None:
        """Serve until `stop` is set: reload requests and the model file watch."""
        while not stop.is_set():
            self.poll(self.watch_interval)


def main(
    config: zenoh.Config,
    vessel_id: int,
    run: str,
    policy_name: str,
    model: str | os.PathLike[str] | None = None,
    risk: str | None = None,
    *,
    extra_params: Mapping[str, Any] | None = None,
    watch_interval: float = WATCH_INTERVAL,
    stop: threading.Event | None = None,
    on_ready: Callable[[VesselRuntime], None] | None = None,
    connect_timeout: float | None = None,
    models_dir: str | os.PathLike[str] | None = None,
    fast_path: bool = True,
    profile_stages: bool = False,
) -> int:
    """Run one vessel until SIGINT/SIGTERM (or `stop` is set); returns the exit code 0.

    config: the zenoh.Config to open the session with (see asvnav.zenoh_session).
    extra_params: more make_policy parameters (e.g. {"taus": "grid", "K": 32, "seed": 1}).
    connect_timeout: client mode: how long to keep trying to reach the router (s; None:
    the default of `open_session`).
    models_dir: the only directory `control/reload` may load from (default: the directory of
    the starting model).
    fast_path: False sends every decision down the generic (batched) path, for comparisons.
    profile_stages: record the time of each stage of the decisions; the status reply
    reports them ("stage_us", see docs/runtime.md).
    Raises UserError for bad ids, an unknown policy or an unusable model at startup.
    """
    try:
        run = P.validate_run_id(run)
        vessel_id = P.validate_vessel_id(vessel_id)
    except P.ProtocolError as exc:
        raise UserError(str(exc)) from None
    stop = stop or threading.Event()
    runtime: VesselRuntime | None = None

    # from the start: a signal while the model loads or while the router is not there
    # yet stops the vessel as cleanly as one while it runs
    def on_signal(signum: int, frame: FrameType | None) -> None:
        log.info("vessel %d: signal %d, shutting down", vessel_id, signum)
        stop.set()
        if runtime is not None:
            runtime.wake()

    previous: dict[signal.Signals, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, on_signal)
    try:
        params = policy_params(policy_name, model, risk)
        params.update(extra_params or {})
        try:
            policy = make_policy(policy_name, **params)
        except (ValueError, OSError) as exc:  # ModelError is a ValueError
            raise UserError(f"cannot create policy {policy_name}: {exc}") from None
        from asvnav.zenoh_session import SessionStopped, open_session

        try:
            session = open_session(config, connect_timeout, stop=stop)
        except SessionStopped:
            log.info("vessel %d: stopped before it reached the router", vessel_id)
            return 0
        try:
            runtime = VesselRuntime(
                session, run, vessel_id, policy_name, policy, params, watch_interval,
                models_dir, fast_path=fast_path, profile_stages=profile_stages,
            )
        except BaseException:
            session.close()
            raise
        try:
            runtime.start()
            # everything alive now (modules, onnxruntime, the model) lives as long as the
            # process: out of the collector's sight, a full collection scans what the
            # process allocates from now on, not ~100,000 objects (about 100 ms on a
            # loaded machine, in whatever decision it lands)
            gc.freeze()
            if on_ready is not None:
                on_ready(runtime)
            runtime.run(stop)
        finally:
            runtime.close()
            session.close()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0
