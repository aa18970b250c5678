"""The `/fivebar/scene` channel: the linkage as a Foxglove `SceneUpdate`, so the 3D panel shows it move.

Written by the logger (never the real-time thread), decimated to `scene_hz`,
from the angles in the cycle records. JSON with a JSON schema named
`foxglove.SceneUpdate`: Foxglove recognises the schema by that name and needs
no plugin; the schema text below describes the subset of fields written.
Pure functions: no I/O.
"""
from __future__ import annotations

import json
import math

from ..model import kinematics

SCENE_TOPIC = "/fivebar/scene"
SCENE_SCHEMA_NAME = "foxglove.SceneUpdate"
SCENE_FRAME = "fivebar"   # the robot's base frame: x along O2→O5, y up the workspace, z out of the plane

_VEC3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_POSE = {"type": "object", "properties": {
    "position": _VEC3, "orientation": {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}}}
_COLOR = {"type": "object", "properties": {k: {"type": "number"} for k in "rgba"}}
_TIME = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
SCENE_SCHEMA = json.dumps({
    "title": SCENE_SCHEMA_NAME,
    "description": "fivebar_rt: the five-bar linkage (the subset of foxglove.SceneUpdate written)",
    "type": "object",
    "properties": {
        "deletions": {"type": "array", "items": {"type": "object"}},
        "entities": {"type": "array", "items": {"type": "object", "properties": {
            "timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"},
            "lifetime": _TIME, "frame_locked": {"type": "boolean"},
            "metadata": {"type": "array", "items": {"type": "object"}},
            "spheres": {"type": "array", "items": {"type": "object", "properties": {
                "pose": _POSE, "size": _VEC3, "color": _COLOR}}},
            "lines": {"type": "array", "items": {"type": "object", "properties": {
                "type": {"type": "integer"}, "pose": _POSE, "thickness": {"type": "number"},
                "scale_invariant": {"type": "boolean"}, "points": {"type": "array", "items": _VEC3},
                "color": _COLOR, "colors": {"type": "array"}, "indices": {"type": "array"}}}},
        }}},
    },
}).encode()

_IDENTITY = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}
_LINK_COLOR = {"r": 0.25, "g": 0.55, "b": 0.95, "a": 1.0}
_JOINT_COLOR = {"r": 0.9, "g": 0.9, "b": 0.9, "a": 1.0}
_TOOL_COLOR = {"r": 1.0, "g": 0.45, "b": 0.1, "a": 1.0}
_REF_COLOR = {"r": 0.2, "g": 0.85, "b": 0.3, "a": 0.8}
LINE_STRIP = 0


DIGITS = 5   # coordinates to 10 µm: finer than any screen shows, and a third of the JSON of full floats


def linkage_points(geometry: kinematics.Geometry, assembly: int, th2: float, th5: float) -> list[tuple[float, float]] | None:
    """[O2, A, P, B, O5] as (x, y) in m (rounded to DIGITS), or None where the angles do not close
    the linkage (or are not finite: JSON has no NaN)."""
    if not (math.isfinite(th2) and math.isfinite(th5)):
        return None
    try:
        px, py, _, _ = kinematics.forward(geometry, th2, th5, assembly)
    except kinematics.KinematicsError:
        return None
    l1, l2, _, _, l5 = geometry
    points = ((0.0, 0.0), (l2 * math.cos(th2), l2 * math.sin(th2)), (px, py),
              (l1 + l5 * math.cos(th5), l5 * math.sin(th5)), (l1, 0.0))
    return [(round(x, DIGITS), round(y, DIGITS)) for x, y in points]


def _sphere(x, y, diameter, color):
    pose = {"position": {"x": x, "y": y, "z": 0.0}, "orientation": _IDENTITY["orientation"]}
    return {"pose": pose, "size": {"x": diameter, "y": diameter, "z": diameter}, "color": color}


def scene_update(log_time_ns: int, points: list[tuple[float, float]], x_ref: float, y_ref: float) -> bytes:
    """One SceneUpdate: the links as a line strip, the joints and the tool as spheres, the reference
    point when it is finite. Entities replace the previous ones by id."""
    stamp = {"sec": log_time_ns // 1_000_000_000, "nsec": log_time_ns % 1_000_000_000}
    linkage = {
        "timestamp": stamp, "frame_id": SCENE_FRAME, "id": "linkage", "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": False, "metadata": [],
        "lines": [{"type": LINE_STRIP, "pose": _IDENTITY, "thickness": 0.008, "scale_invariant": False,
                   "points": [{"x": x, "y": y, "z": 0.0} for x, y in points], "color": _LINK_COLOR,
                   "colors": [], "indices": []}],
        "spheres": [_sphere(x, y, 0.02, _JOINT_COLOR) for x, y in points[:2] + points[3:]]
                   + [_sphere(*points[2], 0.025, _TOOL_COLOR)],
    }
    entities = [linkage]
    if math.isfinite(x_ref) and math.isfinite(y_ref):
        entities.append({"timestamp": stamp, "frame_id": SCENE_FRAME, "id": "reference",
                         "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False, "metadata": [],
                         "lines": [], "spheres": [_sphere(round(x_ref, DIGITS), round(y_ref, DIGITS), 0.012,
                                                          _REF_COLOR)]})
    return json.dumps({"deletions": [], "entities": entities}, separators=(",", ":"), allow_nan=False).encode()
