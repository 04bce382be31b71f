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

#: JSON schema of foxglove.SceneUpdate (the fields asvnav writes and their siblings).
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
    ent.update(prims)
    return ent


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
            self._static_cache = json.dumps({"deletions": [], "entities": ents},
                                            separators=(",", ":")).encode()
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

    def trail_update(self, stamp_ns: int, trails: list[str]) -> bytes:
        """SceneUpdate of the trails: one line strip per vessel.

        trails[i]: vessel i's points already as JSON objects joined by commas (see
        `trail_point`), so that a growing trail costs one point per step to format.
        """
        sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
        parts = [self._trail_tpl[i][0] % (sec, nsec) + pts + self._trail_tpl[i][1]
                 for i, pts in enumerate(trails)]
        return ('{"deletions":[],"entities":[' + ",".join(parts) + "]}").encode()

    def frame_transforms(self, stamp_ns: int, states: np.ndarray) -> bytes:
        """FrameTransforms world -> vessel<i> for every vessel. states: [n, 6]."""
        half = 0.5 * states[:, 2]
        qz = np.sin(half).tolist()
        qw = np.cos(half).tolist()
        sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
        xy = states[:, :2].tolist()
        parts = [_TF_TPL % (sec, nsec, i, xy[i][0], xy[i][1], qz[i], qw[i])
                 for i in range(states.shape[0])]
        return ('{"transforms":[' + ",".join(parts) + "]}").encode()


def trail_point(x: float, y: float) -> str:
    """One trail point as the JSON text `SceneBuilder.trail_update` expects."""
    return '{"x":%.3f,"y":%.3f,"z":0.02}' % (x, y)


def _json_color(c: dict[str, float]) -> str:
    return json.dumps(c, separators=(",", ":"))


_TF_TPL = ('{"timestamp":{"sec":%d,"nsec":%d},"parent_frame_id":"world",'
           '"child_frame_id":"vessel%d","translation":{"x":%.4f,"y":%.4f,"z":0},'
           '"rotation":{"x":0,"y":0,"z":%.6f,"w":%.6f}}')


def _vessel_template(i: int, length: float, width: float, alpha: float) -> str:
    """%-template (sec, nsec) of vessel i's frame-locked entity in frame ``vessel<i>``."""
    c = _json_color(_vessel_rgba(i, alpha))
    ident = '{"x":0,"y":0,"z":0,"w":1}'
    return (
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
    return head, tail
