# ruff: noqa: UP031  (%-templates on purpose: they are the cheapest way to write JSON here)
"""Foxglove visualisation messages as JSON: `foxglove.SceneUpdate` and `foxglove.FrameTransforms`.

The messages follow Foxglove's well-known schemas (https://docs.foxglove.dev/docs/
visualization/message-schemas/) in their JSON form: times are ``{"sec", "nsec"}``, enums are
numbers, colours are RGBA in 0..1. The JSON schemas below cover the fields asvnav writes;
Foxglove recognises the messages by the schema *name*.

World frame ``world``: x east, y north, z up, in metres (the simulator's own frame). Each
vessel also gets a frame ``vessel<i>`` (FrameTransforms), x forward along its heading.
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np

from asvnav.sim.scenario import Scenario

WORLD_FRAME = "world"

_TIME = {"type": "object", "title": "time",
         "properties": {"sec": {"type": "integer", "minimum": 0},
                        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}
_DURATION = {"type": "object", "title": "duration",
             "properties": {"sec": {"type": "integer"},
                            "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}
_VEC3 = {"type": "object", "title": "foxglove.Vector3",
         "properties": {k: {"type": "number"} for k in "xyz"}}
_POINT3 = {"type": "object", "title": "foxglove.Point3",
           "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"type": "object", "title": "foxglove.Quaternion",
         "properties": {k: {"type": "number"} for k in "xyzw"}}
_POSE = {"type": "object", "title": "foxglove.Pose",
         "properties": {"position": _VEC3, "orientation": _QUAT}}
_COLOR = {"type": "object", "title": "foxglove.Color",
          "properties": {k: {"type": "number"} for k in "rgba"}}


def _prim(title: str, **props: Any) -> dict[str, Any]:
    return {"type": "object", "title": title, "properties": {"pose": _POSE, **props}}


_ENTITY = {
    "type": "object",
    "title": "foxglove.SceneEntity",
    "properties": {
        "timestamp": _TIME,
        "frame_id": {"type": "string"},
        "id": {"type": "string"},
        "lifetime": _DURATION,
        "frame_locked": {"type": "boolean"},
        "metadata": {"type": "array", "items": {
            "type": "object", "title": "foxglove.KeyValuePair",
            "properties": {"key": {"type": "string"}, "value": {"type": "string"}}}},
        "arrows": {"type": "array", "items": _prim(
            "foxglove.ArrowPrimitive", shaft_length={"type": "number"},
            shaft_diameter={"type": "number"}, head_length={"type": "number"},
            head_diameter={"type": "number"}, color=_COLOR)},
        "cubes": {"type": "array", "items": _prim("foxglove.CubePrimitive", size=_VEC3,
                                                  color=_COLOR)},
        "spheres": {"type": "array", "items": _prim("foxglove.SpherePrimitive", size=_VEC3,
                                                    color=_COLOR)},
        "cylinders": {"type": "array", "items": _prim(
            "foxglove.CylinderPrimitive", size=_VEC3, bottom_scale={"type": "number"},
            top_scale={"type": "number"}, color=_COLOR)},
        "lines": {"type": "array", "items": _prim(
            "foxglove.LinePrimitive",
            type={"type": "integer", "description": "0 LINE_STRIP, 1 LINE_LOOP, 2 LINE_LIST"},
            thickness={"type": "number"}, scale_invariant={"type": "boolean"},
            points={"type": "array", "items": _POINT3}, color=_COLOR,
            colors={"type": "array", "items": _COLOR},
            indices={"type": "array", "items": {"type": "integer", "minimum": 0}})},
        "triangles": {"type": "array", "items": _prim(
            "foxglove.TriangleListPrimitive", points={"type": "array", "items": _POINT3},
            color=_COLOR, colors={"type": "array", "items": _COLOR},
            indices={"type": "array", "items": {"type": "integer", "minimum": 0}})},
        "texts": {"type": "array", "items": _prim(
            "foxglove.TextPrimitive", billboard={"type": "boolean"},
            font_size={"type": "number"}, scale_invariant={"type": "boolean"}, color=_COLOR,
            text={"type": "string"})},
        "models": {"type": "array", "items": _prim(
            "foxglove.ModelPrimitive", scale=_VEC3, color=_COLOR,
            override_color={"type": "boolean"}, url={"type": "string"},
            media_type={"type": "string"}, data={"type": "string",
                                                 "contentEncoding": "base64"})},
    },
}

def _strict(schema: Any) -> Any:
    """A copy of `schema` where every object requires all its properties (as Foxglove's
    published schemas do: a reader may rely on every field being there)."""
    if isinstance(schema, dict):
        out = {k: _strict(v) for k, v in schema.items()}
        if isinstance(schema.get("properties"), dict) and schema.get("type") == "object":
            out["required"] = list(schema["properties"])
        return out
    if isinstance(schema, list):
        return [_strict(v) for v in schema]
    return schema


#: JSON schema of foxglove.SceneUpdate (every field required, as in Foxglove's own).
SCENE_UPDATE_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "foxglove.SceneUpdate",
    "description": "An update to the entities displayed in a 3D scene",
    "type": "object",
    "properties": {
        "deletions": {"type": "array", "items": {
            "type": "object", "title": "foxglove.SceneEntityDeletion",
            "properties": {"timestamp": _TIME,
                           "type": {"type": "integer", "description": "0 MATCHING_ID, 1 ALL"},
                           "id": {"type": "string"}}}},
        "entities": {"type": "array", "items": _ENTITY},
    },
}
SCENE_UPDATE_SCHEMA = _strict(SCENE_UPDATE_SCHEMA)

_FRAME_TRANSFORM = {
    "type": "object",
    "title": "foxglove.FrameTransform",
    "properties": {"timestamp": _TIME, "parent_frame_id": {"type": "string"},
                   "child_frame_id": {"type": "string"}, "translation": _VEC3,
                   "rotation": _QUAT},
}

#: JSON schema of foxglove.FrameTransforms.
FRAME_TRANSFORMS_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "foxglove.FrameTransforms",
    "description": "A list of transforms between frames",
    "type": "object",
    "properties": {"transforms": {"type": "array", "items": _FRAME_TRANSFORM}},
}
FRAME_TRANSFORMS_SCHEMA = _strict(FRAME_TRANSFORMS_SCHEMA)

#: The primitive lists of a SceneEntity: Foxglove's schema requires all of them (empty ones
#: included).
PRIMITIVES = ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts",
              "models")


#: RGB of `asvnav.plotting.VESSEL_COLORS` (no matplotlib needed to record).
VESSEL_RGB = [(0.1216, 0.4667, 0.7059), (1.0, 0.498, 0.0549), (0.5804, 0.4039, 0.7412),
              (0.549, 0.3373, 0.2941), (0.8902, 0.4667, 0.7608), (0.7373, 0.7412, 0.1333),
              (0.0902, 0.7451, 0.8118), (1.0, 0.8431, 0.0), (0.0, 0.0, 0.502),
              (0.0, 0.502, 0.502)]


def _vessel_rgba(i: int, alpha: float = 1.0) -> dict[str, float]:
    r, g, b = VESSEL_RGB[i % len(VESSEL_RGB)]
    return {"r": r, "g": g, "b": b, "a": alpha}


def ftime(ns: int) -> dict[str, int]:
    """Nanoseconds -> Foxglove time {sec, nsec}."""
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def yaw_quat(theta: float) -> dict[str, float]:
    """Rotation by `theta` (rad) about z as a quaternion {x, y, z, w}."""
    return {"x": 0.0, "y": 0.0, "z": math.sin(theta / 2), "w": math.cos(theta / 2)}


def _pose(x: float, y: float, z: float = 0.0, theta: float = 0.0) -> dict[str, Any]:
    return {"position": {"x": x, "y": y, "z": z}, "orientation": yaw_quat(theta)}


def _entity(eid: str, stamp: dict[str, int], **prims: Any) -> dict[str, Any]:
    ent: dict[str, Any] = {"timestamp": stamp, "frame_id": WORLD_FRAME, "id": eid,
                           "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False,
                           "metadata": []}
    ent.update({k: [] for k in PRIMITIVES})
    ent.update(prims)
    return ent


def _with_empty_primitives(entity_json: str) -> str:
    """Entity JSON text (ending in "}") with the primitive lists it lacks added, empty."""
    missing = "".join(f',"{k}":[]' for k in PRIMITIVES if f'"{k}":' not in entity_json)
    return entity_json[:-1] + missing + "}"


class SceneBuilder:
    """Builds the JSON SceneUpdate / FrameTransforms messages of one scenario.

    Static objects (vortices with their sense of rotation, obstacles, goals) come from
    `static_update`; vessels (oriented hulls with a heading arrow, frame-locked to their
    frames, which `frame_transforms` moves) from `vessel_update`;
    trails from `trail_update`. Every method returns the encoded JSON bytes.
    """

    def __init__(self, scenario: Scenario) -> None:
        """Precompute the static entities of `scenario`."""
        self.scenario = scenario
        sc = scenario
        self._static: list[dict[str, Any]] = []
        r0 = float(sc.world.r0)
        for k in range(sc.n_cores):
            x, y = (float(v) for v in sc.core_pos[k])
            cw = bool(sc.core_clockwise[k])
            color = {"r": 0.85, "g": 0.25, "b": 0.2, "a": 0.8} if cw else \
                {"r": 0.2, "g": 0.4, "b": 0.9, "a": 0.8}
            ring_r = 2.0
            pts = [{"x": x + ring_r * math.cos(a), "y": y + ring_r * math.sin(a), "z": 0.0}
                   for a in np.linspace(0.0, 2 * math.pi, 25)]
            # arrow tangent to the ring at its top, pointing along the flow
            arrow_theta = 0.0 if cw else math.pi
            self._static.append({
                "id": f"vortex{k}", "metadata": [
                    {"key": "sense", "value": "clockwise" if cw else "counterclockwise"},
                    {"key": "gamma", "value": f"{float(sc.core_gamma[k]):.4f}"}],
                "cylinders": [{"pose": _pose(x, y, 0.05), "size": {"x": 2 * r0, "y": 2 * r0,
                               "z": 0.1}, "bottom_scale": 1.0, "top_scale": 1.0,
                               "color": color}],
                "lines": [{"type": 0, "pose": _pose(0.0, 0.0), "thickness": 0.08,
                           "scale_invariant": False, "points": pts, "color": color,
                           "colors": [], "indices": []}],
                "arrows": [{"pose": _pose(x, y + ring_r, 0.05, arrow_theta),
                            "shaft_length": 0.6, "shaft_diameter": 0.12, "head_length": 0.5,
                            "head_diameter": 0.4, "color": color}],
                "texts": [{"pose": _pose(x, y - ring_r - 0.6, 0.1), "billboard": True,
                           "font_size": 12.0, "scale_invariant": True, "color": color,
                           "text": "CW" if cw else "CCW"}],
            })
        for k in range(sc.n_obstacles):
            x, y = (float(v) for v in sc.obstacle_pos[k])
            d = 2 * float(sc.obstacle_r[k])
            self._static.append({
                "id": f"obstacle{k}",
                "cylinders": [{"pose": _pose(x, y, 0.5), "size": {"x": d, "y": d, "z": 1.0},
                               "bottom_scale": 1.0, "top_scale": 1.0,
                               "color": {"r": 0.4, "g": 0.4, "b": 0.4, "a": 1.0}}],
            })
        for i in range(sc.n_vessels):
            gx, gy = (float(v) for v in sc.goal[i])
            tol = 2 * sc.vessel_params(i).goal_dis
            self._static.append({
                "id": f"goal{i}",
                "spheres": [{"pose": _pose(gx, gy, 0.3), "size": {"x": 0.6, "y": 0.6, "z": 0.6},
                             "color": _vessel_rgba(i)}],
                "cylinders": [{"pose": _pose(gx, gy, 0.01), "size": {"x": tol, "y": tol,
                               "z": 0.02}, "bottom_scale": 1.0, "top_scale": 1.0,
                               "color": _vessel_rgba(i, 0.25)}],
                "texts": [{"pose": _pose(gx, gy + 1.2, 0.5), "billboard": True,
                           "font_size": 12.0, "scale_invariant": True,
                           "color": _vessel_rgba(i), "text": f"goal {i}"}],
            })
        self._vessel_tpl = [
            tuple(_vessel_template(i, sc.vessel_params(i).length, sc.vessel_params(i).width,
                                   alpha) for alpha in (1.0, 0.3))
            for i in range(sc.n_vessels)]
        self._trail_tpl = [_trail_template(i) for i in range(sc.n_vessels)]
        self._static_cache: bytes | None = None

    def static_update(self, stamp_ns: int) -> bytes:
        """SceneUpdate with every static entity (vortices, obstacles, goals)."""
        if self._static_cache is None:
            ents = []
            for e in self._static:
                ent = _entity(e["id"], {"sec": 1234567, "nsec": 7654321})
                ent.update({k: v for k, v in e.items() if k != "id"})
                ents.append(ent)
            # allow_nan=False: a non-finite scenario value is refused, never written as JSON
            self._static_cache = json.dumps({"deletions": [], "entities": ents},
                                            separators=(",", ":"), allow_nan=False).encode()
        sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
        return self._static_cache.replace(b'"sec":1234567,"nsec":7654321',
                                          b'"sec":%d,"nsec":%d' % (sec, nsec))

    def vessel_update(self, stamp_ns: int, active: np.ndarray) -> bytes:
        """SceneUpdate of the vessels. active: bool [n].

        Each vessel is an entity in its own frame ``vessel<i>``, frame-locked: a hull (cube),
        a heading arrow and its id, which move with the frame's transform (`/tf`), so that
        this message is needed only when a vessel's active flag changes (and now and then
        for seeking). Inactive vessels are drawn translucent.
        """
        sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
        parts = [self._vessel_tpl[i][0 if active[i] else 1] % (sec, nsec)
                 for i in range(len(self._vessel_tpl))]
        return ('{"deletions":[],"entities":[' + ",".join(parts) + "]}").encode()

    def trail_update(self, stamp_ns: int, trails: list[list[str]],
                     max_points: int | None = None) -> bytes:
        """SceneUpdate of the trails: one line strip per vessel, each a whole track.

        trails[i]: vessel i's points already as JSON text (see `trail_point`), so that a
        growing trail costs one point per step to format. max_points: at most this many
        points per vessel (None: all): a longer track is thinned to every 2^k-th point (the
        last one always kept), so that a message stays bounded and the log linear in the
        steps, while every message still holds the whole track (seeking shows it).
        """
        sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
        parts = [self._trail_tpl[i][0] % (sec, nsec) + ",".join(thin_trail(pts, max_points))
                 + self._trail_tpl[i][1] for i, pts in enumerate(trails)]
        return ('{"deletions":[],"entities":[' + ",".join(parts) + "]}").encode()

    def marker_update(self, stamp_ns: int, vessel: int, kind: str,
                      lifetime_ns: int) -> bytes:
        """SceneUpdate with a marker on `vessel` for an event of `kind` (e.g.
        "shield_intervention"): a red ring and a label in the vessel's frame, frame-locked,
        that Foxglove removes by itself after `lifetime_ns`."""
        sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
        lsec, lnsec = divmod(int(lifetime_ns), 1_000_000_000)
        red = {"r": 0.9, "g": 0.1, "b": 0.1, "a": 0.9}
        pts = [{"x": 1.2 * math.cos(a), "y": 1.2 * math.sin(a), "z": 0.6}
               for a in np.linspace(0.0, 2 * math.pi, 17)]
        ent = _entity(f"marker{vessel}", {"sec": sec, "nsec": nsec},
                      frame_id=f"vessel{vessel}", frame_locked=True,
                      lifetime={"sec": lsec, "nsec": lnsec},
                      metadata=[{"key": "event", "value": kind}],
                      lines=[{"type": 1, "pose": _pose(0.0, 0.0), "thickness": 0.12,
                              "scale_invariant": False, "points": pts, "color": red,
                              "colors": [], "indices": []}],
                      texts=[{"pose": _pose(0.0, 0.0, 1.8), "billboard": True,
                              "font_size": 12.0, "scale_invariant": True, "color": red,
                              "text": kind}])
        return json.dumps({"deletions": [], "entities": [ent]}, separators=(",", ":"),
                          allow_nan=False).encode()

    def frame_transforms(self, stamp_ns: int, states: np.ndarray) -> bytes:
        """FrameTransforms world -> vessel<i> for every vessel. states: [n, 6].

        A vessel whose position or heading is not finite gets no transform (JSON has no inf).
        """
        half = 0.5 * states[:, 2]
        qz = np.sin(half).tolist()
        qw = np.cos(half).tolist()
        sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
        xy = states[:, :2].tolist()
        rows: list[int] | range = range(states.shape[0])
        if not np.isfinite(states[:, :3]).all():  # a vessel that left the reals: no transform
            rows = np.flatnonzero(np.isfinite(states[:, :3]).all(axis=1)).tolist()
        parts = [_TF_TPL % (sec, nsec, i, xy[i][0], xy[i][1], qz[i], qw[i]) for i in rows]
        return ('{"transforms":[' + ",".join(parts) + "]}").encode()


def trail_point(x: float, y: float) -> str:
    """One trail point as the JSON text `SceneBuilder.trail_update` expects ("" for a
    non-finite point: it is left out)."""
    if not (math.isfinite(x) and math.isfinite(y)):
        return ""
    return '{"x":%.3f,"y":%.3f,"z":0.02}' % (x, y)


def thin_trail(points: list[str], max_points: int | None) -> list[str]:
    """`points` thinned to at most `max_points` (every 2^k-th point, the last one kept).

    The stride is a power of two, so the kept points stay the same from one message to
    the next until the stride doubles: the drawn track does not jitter.
    """
    if max_points is None or len(points) <= max_points:
        return points
    keep = max(2, int(max_points))
    stride = 1
    while -(-len(points) // stride) > keep - 1:
        stride *= 2
    out = points[::stride]
    if (len(points) - 1) % stride:
        out.append(points[-1])
    return out


def _json_color(c: dict[str, float]) -> str:
    return json.dumps(c, separators=(",", ":"))


_TF_TPL = ('{"timestamp":{"sec":%d,"nsec":%d},"parent_frame_id":"world",'
           '"child_frame_id":"vessel%d","translation":{"x":%.4f,"y":%.4f,"z":0},'
           '"rotation":{"x":0,"y":0,"z":%.6f,"w":%.6f}}')


def _vessel_template(i: int, length: float, width: float, alpha: float) -> str:
    """%-template (sec, nsec) of vessel i's frame-locked entity in frame ``vessel<i>``."""
    c = _json_color(_vessel_rgba(i, alpha))
    ident = '{"x":0,"y":0,"z":0,"w":1}'
    return _with_empty_primitives(
        '{"timestamp":{"sec":%d,"nsec":%d},'
        f'"frame_id":"vessel{i}","id":"vessel{i}","lifetime":{{"sec":0,"nsec":0}},'
        '"frame_locked":true,"metadata":[],'
        f'"cubes":[{{"pose":{{"position":{{"x":0,"y":0,"z":0.25}},"orientation":{ident}}},'
        f'"size":{{"x":{length},"y":{width},"z":0.5}},"color":{c}}}],'
        f'"arrows":[{{"pose":{{"position":{{"x":0,"y":0,"z":0.55}},"orientation":{ident}}},'
        f'"shaft_length":1.0,"shaft_diameter":0.1,"head_length":0.35,"head_diameter":0.3,'
        f'"color":{c}}}],'
        f'"texts":[{{"pose":{{"position":{{"x":0,"y":0,"z":1.2}},"orientation":{ident}}},'
        f'"billboard":true,"font_size":12.0,"scale_invariant":true,"color":{c},'
        f'"text":"{i}"}}]}}'
    )


def _trail_template(i: int) -> tuple[str, str]:
    """Head (%-template with sec, nsec) and tail of vessel i's trail entity."""
    c = _json_color(_vessel_rgba(i))
    head = ('{"timestamp":{"sec":%d,"nsec":%d},"frame_id":"world",'
            f'"id":"trail{i}","lifetime":{{"sec":0,"nsec":0}},"frame_locked":false,'
            '"metadata":[],"lines":[{"type":0,"pose":{"position":{"x":0,"y":0,"z":0},'
            '"orientation":{"x":0,"y":0,"z":0,"w":1}},"thickness":0.1,'
            '"scale_invariant":false,"points":[')
    tail = f'],"color":{c},"colors":[],"indices":[]}}]}}'
    head, tail = _with_empty_primitives(head + "\x00" + tail).split("\x00")
    return head, tail


# ---------------------------------------------------------------------------- live view
DEFAULT_LIVE_HOST = "127.0.0.1"


class LiveError(ValueError):
    """The live view cannot start (foxglove-sdk missing, bad address, port taken)."""


def parse_host_port(spec: str) -> tuple[str, int]:
    """"[HOST:]PORT" -> (host, port); the host defaults to loopback. Port 0: any free one."""
    text = str(spec).strip()
    host, sep, port_s = text.rpartition(":")
    if not sep:
        host, port_s = DEFAULT_LIVE_HOST, text
    host = host.strip("[]") or DEFAULT_LIVE_HOST
    if len(port_s) > 5 or not (port_s.isascii() and port_s.isdigit()) or \
            not 0 <= int(port_s) <= 65535:
        raise LiveError(f"--foxglove {text[:80]!r}: expected [HOST:]PORT with a port 0..65535")
    return host, int(port_s)


class LiveServer:
    """asvnav's channels served live over Foxglove's WebSocket protocol
    (foxglove.websocket.v1, through the `foxglove-sdk` package: extra ``live``).

    A recorder LiveSink: the recorder declares its channels (`add_channel`) and sends every
    message it writes (`log`), so a Foxglove app connected to ws://HOST:PORT sees the same
    topics, schemas and messages as in the MCAP file while the run goes on.
    """

    def __init__(self, host: str = DEFAULT_LIVE_HOST, port: int = 8765,
                 channels: dict[str, tuple[str, bytes]] | None = None,
                 name: str = "asvnav") -> None:
        """Start the server on host:port (port 0: a free one, see `port`).

        channels: topic -> (schema name, JSON schema), declared before the server starts:
        foxglove-sdk 0.30 advertises a channel created while a client is connected before
        it accepts subscriptions to it (the client's subscribe is refused as "unknown
        channel"), so every channel known in advance is created first.
        """
        try:
            import foxglove
        except ImportError:
            raise LiveError("--foxglove needs the foxglove-sdk package: "
                            "pip install 'asvnav[live]'") from None
        import threading

        self._fg = foxglove
        self._ctx = foxglove.Context()
        self.subscribed = threading.Event()
        """Set once a client has subscribed to a channel."""
        self._channels: dict[str, Any] = {}
        for topic, (schema_name, schema) in (channels or {}).items():
            self.add_channel(topic, schema_name, schema)
        try:
            self._server = foxglove.start_server(name=name, host=host, port=port,
                                                 context=self._ctx,
                                                 server_listener=_Listener(self.subscribed),  # type: ignore[arg-type]
                                                 )
        except Exception as exc:  # the SDK raises its own error types (port in use, ...)
            raise LiveError(f"--foxglove {host}:{port}: cannot serve: {exc}") from None
        self.host = host

    @property
    def port(self) -> int:
        """The port actually bound."""
        return int(self._server.port)

    @property
    def url(self) -> str:
        """ws://host:port of the server."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    def add_channel(self, topic: str, schema_name: str, schema: bytes) -> None:
        """Declare a JSON channel with a JSON schema (idempotent per topic)."""
        if topic in self._channels:
            return
        fg = self._fg
        self._channels[topic] = fg.Channel(
            topic, schema=fg.Schema(name=schema_name, encoding="jsonschema", data=schema),
            message_encoding="json", context=self._ctx)

    def log(self, topic: str, payload: bytes, log_time: int) -> None:
        """Send one message (JSON bytes) on `topic` with log time `log_time` (ns)."""
        ch = self._channels.get(topic)
        if ch is not None:
            ch.log(payload, log_time=int(log_time))

    def close(self) -> None:
        """Stop the server."""
        try:
            self._server.stop()
        except Exception:  # already stopped
            pass


class _Listener:
    """foxglove-sdk ServerListener: notes the first subscription."""

    def __init__(self, event: Any) -> None:
        self._event = event

    def on_subscribe(self, client: Any, channel: Any) -> None:
        self._event.set()

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        """Nothing to do."""


def start_live(spec: str | None,
               channels: dict[str, tuple[str, bytes]] | None = None) -> LiveServer | None:
    """A LiveServer for a `--foxglove [HOST:]PORT` option (None: no live view) with
    `channels` (see LiveServer); says where it serves on stderr."""
    if spec is None:
        return None
    import sys

    host, port = parse_host_port(spec)
    server = LiveServer(host, port, channels)
    print(f"foxglove: serving the run live on {server.url} (Foxglove: open connection, "
          "Foxglove WebSocket)", file=sys.stderr, flush=True)
    return server
