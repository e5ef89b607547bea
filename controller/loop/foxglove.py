"""What the viewers see: the channels, their JSON schemas and the messages, for run.mcap and the live gateway.

No I/O, no clock, no threads: functions of values that return JSON-ready dicts. The recorder's
drainer (:mod:`controller.loop.mcap_log`) turns cycle rows into them; the viewer gateway
(:mod:`controller.viewer`) turns the control socket's state lines into the same messages.

Channels (message encoding ``json``, schema encoding ``jsonschema``):

========================  ======================  =================================================
topic                     schema                  what
========================  ======================  =================================================
``/scene``                ``foxglove.SceneUpdate`` the pond, the towers, each cable as the catenary of
                                                  the estimate, the platform (estimate), the target
``/scene/truth``          ``foxglove.SceneUpdate`` the plant's truth (embedded rig): cables, platform
``/state``                ``cablebot.State``       one per cycle: pose, velocity, tensions, lengths,
                                                  mass, faults (the control socket's state keys)
``/timing``               ``cablebot.Timing``      one per cycle: lateness, each stage's time, waits
``/can``                  ``cablebot.CanFrame``    every CAN frame the controller saw
``/events``               ``foxglove.Log``         the run's events (events.jsonl), levelled
========================  ======================  =================================================

The Foxglove schemas follow the published definitions (foxglove.SceneUpdate, SceneEntity,
LinePrimitive, CubePrimitive, CylinderPrimitive, SpherePrimitive, TextPrimitive, foxglove.Log):
same field names, types and enum values, so Foxglove's 3D and Log panels read them by schema name.
Frame: ``world`` is frame {A} (origin at the centre of the pond surface, z up), metres.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any, Sequence

from controller.mechanics.cable_shape import CableShape, polyline, through_length, through_tower_tension
from controller.mechanics.catenary import inv_stiffness

FRAME = "world"

# ---- JSON schemas ------------------------------------------------------------------------------
_TIME = {"type": "object", "title": "time", "properties": {
    "sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}},
    "required": ["sec", "nsec"]}
_DURATION = {"type": "object", "title": "duration", "properties": {
    "sec": {"type": "integer"}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}},
    "required": ["sec", "nsec"]}
_VEC3 = {"type": "object", "title": "foxglove.Vector3", "properties": {
    "x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}}, "required": ["x", "y", "z"]}
_POINT3 = {"type": "object", "title": "foxglove.Point3", "properties": {
    "x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}}, "required": ["x", "y", "z"]}
_QUAT = {"type": "object", "title": "foxglove.Quaternion", "properties": {
    "x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}, "w": {"type": "number"}},
    "required": ["x", "y", "z", "w"]}
_POSE = {"type": "object", "title": "foxglove.Pose", "properties": {"position": _VEC3, "orientation": _QUAT},
         "required": ["position", "orientation"]}
_COLOR = {"type": "object", "title": "foxglove.Color", "properties": {
    "r": {"type": "number", "minimum": 0, "maximum": 1}, "g": {"type": "number", "minimum": 0, "maximum": 1},
    "b": {"type": "number", "minimum": 0, "maximum": 1}, "a": {"type": "number", "minimum": 0, "maximum": 1}},
    "required": ["r", "g", "b", "a"]}
_KV = {"type": "object", "title": "foxglove.KeyValuePair", "properties": {
    "key": {"type": "string"}, "value": {"type": "string"}}, "required": ["key", "value"]}


def _obj(title: str, props: dict[str, Any], required: Sequence[str] | None = None) -> dict[str, Any]:
    return {"type": "object", "title": title, "properties": props,
            "required": list(props) if required is None else list(required)}


_LINE = _obj("foxglove.LinePrimitive", {
    "type": {"type": "integer", "enum": [0, 1, 2], "description": "0 LINE_STRIP, 1 LINE_LOOP, 2 LINE_LIST"},
    "pose": _POSE, "thickness": {"type": "number", "minimum": 0}, "scale_invariant": {"type": "boolean"},
    "points": {"type": "array", "items": _POINT3}, "color": _COLOR, "colors": {"type": "array", "items": _COLOR},
    "indices": {"type": "array", "items": {"type": "integer", "minimum": 0}}})
_CUBE = _obj("foxglove.CubePrimitive", {"pose": _POSE, "size": _VEC3, "color": _COLOR})
_SPHERE = _obj("foxglove.SpherePrimitive", {"pose": _POSE, "size": _VEC3, "color": _COLOR})
_CYLINDER = _obj("foxglove.CylinderPrimitive", {
    "pose": _POSE, "size": _VEC3, "bottom_scale": {"type": "number"}, "top_scale": {"type": "number"},
    "color": _COLOR})
_TEXT = _obj("foxglove.TextPrimitive", {
    "pose": _POSE, "billboard": {"type": "boolean"}, "font_size": {"type": "number"},
    "scale_invariant": {"type": "boolean"}, "color": _COLOR, "text": {"type": "string"}})
_ARRAY_ANY = {"type": "array", "items": {"type": "object"}}
_ENTITY = _obj("foxglove.SceneEntity", {
    "timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"}, "lifetime": _DURATION,
    "frame_locked": {"type": "boolean"}, "metadata": {"type": "array", "items": _KV},
    "arrows": _ARRAY_ANY, "cubes": {"type": "array", "items": _CUBE}, "spheres": {"type": "array", "items": _SPHERE},
    "cylinders": {"type": "array", "items": _CYLINDER}, "lines": {"type": "array", "items": _LINE},
    "triangles": _ARRAY_ANY, "texts": {"type": "array", "items": _TEXT}, "models": _ARRAY_ANY})
_DELETION = _obj("foxglove.SceneEntityDeletion", {
    "timestamp": _TIME, "type": {"type": "integer", "enum": [0, 1], "description": "0 MATCHING_ID, 1 ALL"},
    "id": {"type": "string"}})
SCENE_UPDATE = {"$schema": "https://json-schema.org/draft/2020-12/schema", **_obj(
    "foxglove.SceneUpdate", {"deletions": {"type": "array", "items": _DELETION},
                             "entities": {"type": "array", "items": _ENTITY}})}
LOG = {"$schema": "https://json-schema.org/draft/2020-12/schema", **_obj("foxglove.Log", {
    "timestamp": _TIME,
    "level": {"type": "integer", "enum": [0, 1, 2, 3, 4, 5],
              "description": "0 UNKNOWN, 1 DEBUG, 2 INFO, 3 WARNING, 4 ERROR, 5 FATAL"},
    "message": {"type": "string"}, "name": {"type": "string"}, "file": {"type": "string"},
    "line": {"type": "integer", "minimum": 0}})}

_NUM = {"type": ["number", "null"]}
_VEC = {"type": ["array", "null"], "items": _NUM}
STATE = {"$schema": "https://json-schema.org/draft/2020-12/schema", **_obj("cablebot.State", {
    "timestamp": _TIME,
    "cycle": {"type": "integer"}, "t_s": _NUM, "phase": {"type": "string"},
    "state": {"type": ["string", "null"], "description": "the service's state (live), else null"},
    "pose_m": _VEC, "velocity_m_s": _VEC, "target_m": _VEC,
    "tensions_N": _VEC, "tensions_cmd_N": _VEC, "lengths_m": _VEC, "lengths_cmd_m": _VEC,
    "mass_kg": _NUM, "faults": {"type": "array", "items": {"type": "object"}},
    "pose_error_mm": _NUM, "tracking_error_mm": _NUM,
    "truth": {"type": ["object", "null"], "properties": {
        "pose_m": _VEC, "velocity_m_s": _VEC, "mass_kg": _NUM, "tensions_N": _VEC}},
    "job": {"type": ["object", "null"], "description": "live: the running job {id, kind, progress}"},
    "queue": {"type": ["integer", "null"], "description": "live: jobs waiting"},
}, ["timestamp", "cycle", "phase", "pose_m", "velocity_m_s", "tensions_N", "mass_kg", "faults"])}
TIMING = {"$schema": "https://json-schema.org/draft/2020-12/schema", **_obj("cablebot.Timing", {
    "timestamp": _TIME, "cycle": {"type": "integer"}, "t_s": _NUM, "lateness_us": _NUM,
    "skipped": {"type": ["integer", "null"]}, "wait_us": _NUM, "cycle_us": _NUM,
    "stages_us": {"type": "object", "additionalProperties": _NUM},
    "iterations": {"type": "object", "additionalProperties": _NUM},
    "window_us": {"type": "object", "description": "live: the service's cycle_time_us over the last second",
                  "additionalProperties": _NUM},
    "overruns": {"type": ["integer", "null"]},
}, ["timestamp", "cycle", "stages_us", "cycle_us"])}
CAN_FRAME = {"$schema": "https://json-schema.org/draft/2020-12/schema", **_obj("cablebot.CanFrame", {
    "timestamp": _TIME, "id": {"type": "integer", "minimum": 0}, "extended": {"type": "boolean"},
    "remote": {"type": "boolean"}, "rx": {"type": ["boolean", "null"]}, "dlc": {"type": "integer", "minimum": 0},
    "data": {"type": "array", "items": {"type": "integer", "minimum": 0, "maximum": 255}},
    "cob": {"type": "string", "description": "the CANopen object the COB-ID names (SYNC, TPDO1 ...)"},
    "node": {"type": ["integer", "null"]}})}

SCHEMAS: dict[str, dict[str, Any]] = {s["title"]: s for s in (SCENE_UPDATE, LOG, STATE, TIMING, CAN_FRAME)}

#: topic -> schema name, in the order the channels are registered.
CHANNELS: dict[str, str] = {
    "/scene": "foxglove.SceneUpdate",
    "/scene/truth": "foxglove.SceneUpdate",
    "/state": "cablebot.State",
    "/timing": "cablebot.Timing",
    "/can": "cablebot.CanFrame",
    "/events": "foxglove.Log",
}


def schema_bytes(name: str) -> bytes:
    """The JSON schema of a channel's schema name, as the bytes written into MCAP / advertised."""
    return json.dumps(SCHEMAS[name], separators=(",", ":")).encode()


def encode(msg: dict[str, Any], free_text: bool = False) -> bytes:
    """A message as compact UTF-8 JSON (non-finite floats become null).

    Encoded by the C encoder as it is, then json's NaN and Infinity tokens replaced by null: walking the
    message to replace them first cost the drainer more than the encoding itself. ``free_text``: the
    message has strings of any content (a log line), which that replacement could touch: walk it."""
    if free_text:
        return json.dumps(_finite(msg), separators=(",", ":"), allow_nan=False).encode()
    text = json.dumps(msg, separators=(",", ":"))
    if "NaN" in text or "Infinity" in text:
        # the other messages' strings are names and reprs ("nan", "inf", "None"): the tokens are values
        text = text.replace("-Infinity", "null").replace("Infinity", "null").replace("NaN", "null")
    return text.encode()


def _finite(v: Any) -> Any:
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_finite(x) for x in v]
    return v


def stamp(t_ns: int) -> dict[str, int]:
    """A Foxglove time from nanoseconds since the epoch."""
    t_ns = max(int(t_ns), 0)
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


# ---- the scene ---------------------------------------------------------------------------------
_IDENTITY = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
COLORS = {
    "estimate": {"r": 0.12, "g": 0.47, "b": 0.71, "a": 1.0},
    "truth": {"r": 0.85, "g": 0.37, "b": 0.01, "a": 0.9},
    "target": {"r": 0.17, "g": 0.63, "b": 0.17, "a": 0.9},
    "tower": {"r": 0.45, "g": 0.45, "b": 0.45, "a": 1.0},
    "pond": {"r": 0.35, "g": 0.6, "b": 0.75, "a": 0.35},
    "unsolved": {"r": 0.8, "g": 0.1, "b": 0.1, "a": 0.6},
}


def _pose(x: float, y: float, z: float) -> dict[str, Any]:
    return {"position": {"x": float(x), "y": float(y), "z": float(z)}, "orientation": dict(_IDENTITY)}


def _entity(ts: dict[str, int], eid: str, **prims: Any) -> dict[str, Any]:
    e = {"timestamp": ts, "frame_id": FRAME, "id": eid, "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False,
         "metadata": [], "arrows": [], "cubes": [], "spheres": [], "cylinders": [], "lines": [], "triangles": [],
         "texts": [], "models": []}
    for k, v in prims.items():
        e[k] = v
    return e


@dataclass(frozen=True)
class Rope:
    """The cable model a side draws with: weight per metre ``w`` (N/m) and 1/EA (1/N)."""

    w: float
    inv_EA: float


@dataclass(frozen=True)
class SceneGeometry:
    """What the scene needs of a robot description: the tower tops ({A}, m), the ropes of the
    controller's model and of the plant, the platform's size (m) and the pond's extent."""

    anchors: tuple[tuple[float, float, float], ...]
    rope: Rope
    plant_rope: Rope
    platform_m: float = 1.0

    @classmethod
    def from_raw(cls, raw: dict[str, Any], plant_raw: dict[str, Any] | None = None) -> "SceneGeometry":
        """From a robot description's TOML dict (run.json's ``robot`` / ``plant_robot``, where
        ``inf`` was written as null)."""
        def rope(r: dict[str, Any]) -> Rope:
            c = r.get("cable", {})
            d, rho = float(c["diameter_m"]), float(c["density_kg_m3"])
            g = float(r.get("gravity_m_s2", 9.81) or 9.81)
            ea = c.get("axial_stiffness_N")
            ea = math.inf if ea is None else float(ea)
            return Rope(rho * math.pi * d * d / 4.0 * g, inv_stiffness(ea))

        anchors = tuple(tuple(float(v) for v in w["anchor_m"]) for w in raw["winch"])
        size = raw.get("effector", {}).get("size_m")
        return cls(anchors, rope(raw), rope(plant_raw or raw), float(size) if isinstance(size, (int, float)) else 1.0)


def static_entities(ts: dict[str, int], geo: SceneGeometry) -> list[dict[str, Any]]:
    """The pond (a thin slab at z = 0 over the anchors' rectangle) and the towers (cylinders from the
    pond's level to each tower top), with their labels."""
    xs = [a[0] for a in geo.anchors]
    ys = [a[1] for a in geo.anchors]
    cx, cy = (max(xs) + min(xs)) / 2, (max(ys) + min(ys)) / 2
    pond = _entity(ts, "pond", cubes=[{"pose": _pose(cx, cy, -0.05), "size": {
        "x": max(xs) - min(xs), "y": max(ys) - min(ys), "z": 0.1}, "color": COLORS["pond"]}])
    out = [pond]
    for i, (ax, ay, az) in enumerate(geo.anchors, start=1):
        out.append(_entity(ts, f"tower/{i}", cylinders=[{
            "pose": _pose(ax, ay, az / 2.0), "size": {"x": 0.6, "y": 0.6, "z": az}, "bottom_scale": 1.0,
            "top_scale": 0.6, "color": COLORS["tower"]}], texts=[{
                "pose": _pose(ax, ay, az + 1.0), "billboard": True, "font_size": 14.0, "scale_invariant": True,
                "color": COLORS["tower"], "text": f"tower {i}"}]))
    return out


@dataclass
class CableDrawing:
    """One drawn cable: its shape, the points, and what it was drawn from."""

    shape: CableShape
    points: Any   # (n, 3) ndarray, {A}, m
    source: str   # "length" or "tower-tension" or "chord"


def draw_cable(pose: Sequence[float], anchor: Sequence[float], rope: Rope, length: float | None = None,
               tower_tension: float | None = None, H0: float = math.nan, n: int = 25) -> CableDrawing:
    """The cable from the platform at ``pose`` to ``anchor``: the elastic catenary of unstretched
    ``length`` (m) when finite, else of tension ``tower_tension`` (N) at the tower, else the chord."""
    if length is not None and math.isfinite(length):
        sh = through_length(pose, anchor, length, rope.w, rope.inv_EA, H0)
        if sh.ok:
            return CableDrawing(sh, polyline(pose, anchor, sh, rope.w, rope.inv_EA, n), "length")
    if tower_tension is not None and math.isfinite(tower_tension):
        sh = through_tower_tension(pose, anchor, tower_tension, rope.w, rope.inv_EA, H0)
        if sh.ok:
            return CableDrawing(sh, polyline(pose, anchor, sh, rope.w, rope.inv_EA, n), "tower-tension")
    import numpy as np

    pts = np.array([[p + (a - p) * i / (n - 1) for p, a in zip(pose, anchor)] for i in range(n)], dtype=float)
    nan = math.nan
    return CableDrawing(CableShape(nan, nan, nan, nan, 0, math.inf, False), pts, "chord")


def _finite3(v: Sequence[float] | None) -> bool:
    return v is not None and len(v) == 3 and all(isinstance(x, (int, float)) and math.isfinite(x) for x in v)


def side_entities(ts: dict[str, int], geo: SceneGeometry, side: str, pose: Sequence[float] | None,
                  lengths: Sequence[float | None] | None = None, tensions: Sequence[float | None] | None = None,
                  warm: list[float] | None = None, recorded_tensions: Sequence[float | None] | None = None
                  ) -> tuple[list[dict[str, Any]], list[CableDrawing]]:
    """The platform at ``pose`` and its cables for one side (``estimate`` with the controller's rope
    or ``truth`` with the plant's). ``warm`` holds each cable's previous H (updated in place)."""
    if not _finite3(pose):
        return [], []
    rope = geo.rope if side == "estimate" else geo.plant_rope
    color = COLORS[side]
    ents: list[dict[str, Any]] = []
    drawings: list[CableDrawing] = []
    s = geo.platform_m
    ents.append(_entity(ts, f"platform/{side}", cubes=[{"pose": _pose(*pose), "size": {"x": s, "y": s, "z": 0.4 * s},
                                                         "color": color}]))
    for i, anchor in enumerate(geo.anchors):
        L = None if lengths is None else lengths[i]
        T = None if tensions is None else tensions[i]
        d = draw_cable(pose, anchor, rope, L, T, H0=warm[i] if warm else math.nan)
        if warm is not None and d.shape.ok:
            warm[i] = d.shape.H
        drawings.append(d)
        rec_T = None if recorded_tensions is None else recorded_tensions[i]
        meta = [{"key": "drawn_from", "value": d.source},
                {"key": "length_m", "value": repr(d.shape.L)},
                {"key": "H_N", "value": repr(d.shape.H)}, {"key": "V_N", "value": repr(d.shape.V)},
                {"key": "tower_tension_model_N", "value": repr(d.shape.tower_tension_N)},
                {"key": "tower_tension_recorded_N", "value": repr(rec_T)}]
        ents.append(_entity(ts, f"cable/{side}/{i + 1}", metadata=meta, lines=[{
            "type": 0, "pose": _pose(0.0, 0.0, 0.0), "thickness": 0.08, "scale_invariant": False,
            "points": [{"x": float(p[0]), "y": float(p[1]), "z": float(p[2])} for p in d.points],
            "color": color if d.source != "chord" else COLORS["unsolved"], "colors": [], "indices": []}]))
    return ents, drawings


def target_entity(ts: dict[str, int], target: Sequence[float] | None) -> list[dict[str, Any]]:
    """The desired pose now, a small sphere (none when unknown)."""
    if not _finite3(target):
        return []
    return [_entity(ts, "target", spheres=[{"pose": _pose(*target), "size": {"x": 0.5, "y": 0.5, "z": 0.5},
                                             "color": COLORS["target"]}])]


def scene_update(entities: list[dict[str, Any]]) -> dict[str, Any]:
    return {"deletions": [], "entities": entities}


# ---- events and frames -------------------------------------------------------------------------
#: foxglove.Log level of each event kind (controller.loop.records.EVENT_KINDS).
LOG_LEVELS = {"fault": 4, "quick_stop": 4, "emcy": 4, "heartbeat": 3, "overrun": 3, "fallback": 3,
              "stop": 2, "start": 2, "state": 2, "config": 1, "viewer": 3}


def log_message(t_ns: int, event: dict[str, Any]) -> dict[str, Any]:
    """An events.jsonl record (t_s, cycle, kind, node, detail) as a foxglove.Log."""
    kind = str(event.get("kind"))
    node = event.get("node")
    detail = event.get("detail")
    text = kind + (f" node {node}" if node is not None else "") + f" (cycle {event.get('cycle')})"
    if detail is not None:
        text += ": " + (detail if isinstance(detail, str) else json.dumps(_finite(detail), sort_keys=True))
    return {"timestamp": stamp(t_ns), "level": LOG_LEVELS.get(kind, 2), "message": text, "name": "cablebot",
            "file": "", "line": 0}


def _cob(can_id: int) -> tuple[str, int | None]:
    fn, node = can_id & 0x780, can_id & 0x7F
    names = {0x080: "EMCY", 0x180: "TPDO1", 0x200: "RPDO1", 0x280: "TPDO2", 0x300: "RPDO2", 0x380: "TPDO3",
             0x400: "RPDO3", 0x480: "TPDO4", 0x500: "RPDO4", 0x580: "SDO tx", 0x600: "SDO rx", 0x700: "heartbeat"}
    if can_id == 0x000:
        return "NMT", None
    if can_id == 0x080:
        return "SYNC", None
    if can_id == 0x100:
        return "TIME", None
    return names.get(fn, "other"), node if fn in names else None


def can_message(t_ns: int, can_id: int, data: bytes, extended: bool = False, remote: bool = False,
                rx: bool | None = None, dlc: int | None = None) -> dict[str, Any]:
    """One CAN frame; ``cob`` and ``node`` name its CANopen object (11-bit ids)."""
    cob, node = ("extended", None) if extended else _cob(int(can_id))
    return {"timestamp": stamp(t_ns), "id": int(can_id), "extended": bool(extended), "remote": bool(remote),
            "rx": rx, "dlc": int(len(data) if dlc is None else dlc), "data": list(bytes(data)), "cob": cob,
            "node": node}
