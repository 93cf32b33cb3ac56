"""foxglove.SceneUpdate messages as plain dicts, and their JSON Schema.

The schema is written from Foxglove's public message specification
(docs: foxglove.SceneUpdate, SceneEntity, LinePrimitive, SpherePrimitive, TextPrimitive,
Pose, Vector3, Quaternion, Color, Time, Duration, KeyValuePair), restricted to the
primitives viscover emits. With JSON encoding and this schema on the MCAP channel,
Foxglove's 3D panel shows the recorded scene without conversion.
"""

from __future__ import annotations

__all__ = ["SCENE_UPDATE_SCHEMA", "SCHEMA_NAME", "scene_update", "line_loop", "sphere", "text",
           "entity", "stamp"]

SCHEMA_NAME = "foxglove.SceneUpdate"

_num = {"type": "number"}
_vec3 = {"type": "object", "properties": {"x": _num, "y": _num, "z": _num},
         "required": ["x", "y", "z"]}
_quat = {"type": "object", "properties": {"x": _num, "y": _num, "z": _num, "w": _num},
         "required": ["x", "y", "z", "w"]}
_pose = {"type": "object", "properties": {"position": _vec3, "orientation": _quat},
         "required": ["position", "orientation"]}
_color = {"type": "object", "properties": {k: {"type": "number", "minimum": 0, "maximum": 1}
                                           for k in "rgba"}, "required": list("rgba")}
_time = {"type": "object", "properties": {"sec": {"type": "integer", "minimum": 0},
                                          "nsec": {"type": "integer", "minimum": 0,
                                                   "maximum": 999999999}},
         "required": ["sec", "nsec"]}
_duration = {"type": "object", "properties": {"sec": {"type": "integer"},
                                              "nsec": {"type": "integer", "minimum": 0,
                                                       "maximum": 999999999}},
             "required": ["sec", "nsec"]}
_line = {"title": "foxglove.LinePrimitive", "type": "object", "properties": {
    "type": {"type": "integer", "enum": [0, 1, 2], "description": "0 LINE_STRIP, 1 LINE_LOOP, 2 LINE_LIST"},
    "pose": _pose, "thickness": {"type": "number", "minimum": 0},
    "scale_invariant": {"type": "boolean"}, "points": {"type": "array", "items": _vec3},
    "color": _color, "colors": {"type": "array", "items": _color},
    "indices": {"type": "array", "items": {"type": "integer", "minimum": 0}}},
    "required": ["type", "pose", "thickness", "scale_invariant", "points", "color", "colors", "indices"]}
_sphere = {"title": "foxglove.SpherePrimitive", "type": "object",
           "properties": {"pose": _pose, "size": _vec3, "color": _color},
           "required": ["pose", "size", "color"]}
_text = {"title": "foxglove.TextPrimitive", "type": "object", "properties": {
    "pose": _pose, "billboard": {"type": "boolean"}, "font_size": {"type": "number"},
    "scale_invariant": {"type": "boolean"}, "color": _color, "text": {"type": "string"}},
    "required": ["pose", "billboard", "font_size", "scale_invariant", "color", "text"]}
_kv = {"type": "object", "properties": {"key": {"type": "string"}, "value": {"type": "string"}},
       "required": ["key", "value"]}
_empty_list = {"type": "array", "maxItems": 0}
_entity = {"title": "foxglove.SceneEntity", "type": "object", "properties": {
    "timestamp": _time, "frame_id": {"type": "string"}, "id": {"type": "string"},
    "lifetime": _duration, "frame_locked": {"type": "boolean"},
    "metadata": {"type": "array", "items": _kv},
    "arrows": _empty_list, "cubes": _empty_list, "cylinders": _empty_list,
    "triangles": _empty_list, "models": _empty_list,
    "spheres": {"type": "array", "items": _sphere},
    "lines": {"type": "array", "items": _line},
    "texts": {"type": "array", "items": _text}},
    "required": ["timestamp", "frame_id", "id", "lifetime", "frame_locked", "metadata",
                 "arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts",
                 "models"]}
_deletion = {"title": "foxglove.SceneEntityDeletion", "type": "object", "properties": {
    "timestamp": _time, "type": {"type": "integer", "enum": [0, 1]}, "id": {"type": "string"}},
    "required": ["timestamp", "type", "id"]}

SCENE_UPDATE_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": SCHEMA_NAME, "description": "An update to the entities displayed in a 3D scene",
    "type": "object",
    "properties": {"deletions": {"type": "array", "items": _deletion},
                   "entities": {"type": "array", "items": _entity}},
    "required": ["deletions", "entities"],
}

_IDENT = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
_ORIGIN = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": _IDENT}


def stamp(ns: int) -> dict:
    return {"sec": int(ns // 1_000_000_000), "nsec": int(ns % 1_000_000_000)}


def _rgba(c) -> dict:
    r, g, b, a = (float(v) for v in c)
    return {"r": r, "g": g, "b": b, "a": a}


def line_loop(points, color, thickness=0.04, *, z=0.0) -> dict:
    return {"type": 1, "pose": _ORIGIN, "thickness": float(thickness), "scale_invariant": False,
            "points": [{"x": float(x), "y": float(y), "z": z} for x, y in points],
            "color": _rgba(color), "colors": [], "indices": []}


def sphere(center, diameter, color) -> dict:
    return {"pose": {"position": {"x": float(center[0]), "y": float(center[1]), "z": 0.0},
                     "orientation": _IDENT},
            "size": {"x": float(diameter), "y": float(diameter), "z": float(diameter)},
            "color": _rgba(color)}


def text(at, label, color=(0, 0, 0, 1), size=0.3) -> dict:
    return {"pose": {"position": {"x": float(at[0]), "y": float(at[1]), "z": 0.2},
                     "orientation": _IDENT}, "billboard": True, "font_size": float(size),
            "scale_invariant": False, "color": _rgba(color), "text": str(label)}


def entity(eid: str, ns: int, *, lines=(), spheres=(), texts=(), frame="map",
           metadata=None) -> dict:
    return {"timestamp": stamp(ns), "frame_id": frame, "id": eid,
            "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False,
            "metadata": [{"key": k, "value": str(v)} for k, v in (metadata or {}).items()],
            "arrows": [], "cubes": [], "spheres": list(spheres), "cylinders": [],
            "lines": list(lines), "triangles": [], "texts": list(texts), "models": []}


def scene_update(entities, deletions=()) -> dict:
    return {"deletions": list(deletions), "entities": list(entities)}
