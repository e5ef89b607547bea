"""The service's state lines as the channels of run.mcap (:mod:`controller.loop.foxglove`).

A state object (cli.md: ``state``, ``job``, ``queue``, ``pose_m``, ``velocity_m_s``, ``target_m``,
``tensions_N``, ``mass_kg``, ``faults``, ``reference``, ``cycle``, ``cycle_time_us``, ``overruns``,
on the embedded rig ``truth``) becomes:

- ``/state``: the same keys as run.mcap's state (``state`` and ``job`` as the service says);
- ``/timing``: the cycle, the window's ``cycle_time_us`` and ``overruns`` (the stream carries no
  per-stage times: run.mcap has them);
- ``/scene``: the towers, the platform at the estimate, the target, and each cable as the elastic
  catenary between the tower top and the platform of its unstretched length when the state carries
  ``lengths_m``, else of its tension at the tower ``tensions_N`` (the load cells);
- ``/scene/truth``: the plant's platform (and cables, with ``lengths_m``) on the embedded rig;
- ``/events``: the ``job`` and ``fault`` events as foxglove.Log.
"""

from __future__ import annotations

import math
from typing import Any

from controller.loop import foxglove as fx

LIVE_CHANNELS = ("/scene", "/scene/truth", "/state", "/timing", "/events")


def _vec(v: Any, n: int | None = None) -> list[float] | None:
    if not isinstance(v, list) or (n is not None and len(v) != n):
        return None
    out = []
    for x in v:
        if isinstance(x, bool) or not isinstance(x, (int, float)):
            out.append(math.nan)
        else:
            out.append(float(x))
    return out


def _num(v: Any) -> float:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else math.nan


class StateMessages:
    """Turns state lines into channel messages; keeps each cable's last H to warm-start the next."""

    def __init__(self, geometry: fx.SceneGeometry, scene_period_s: float = 0.05) -> None:
        self.geo = geometry
        self.n = len(geometry.anchors)
        self.scene_period_s = scene_period_s
        self._warm_est = [math.nan] * self.n
        self._warm_true = [math.nan] * self.n
        self._next_scene_ns = 0

    def state(self, st: dict[str, Any], t_ns: int) -> list[tuple[str, dict[str, Any]]]:
        ts = fx.stamp(t_ns)
        cycle = st.get("cycle")
        cycle = int(cycle) if isinstance(cycle, int) and not isinstance(cycle, bool) else -1
        pose = _vec(st.get("pose_m"), 3)
        truth = st.get("truth") if isinstance(st.get("truth"), dict) else None
        tensions = _vec(st.get("tensions_N"), self.n)
        lengths = _vec(st.get("lengths_m"), self.n)
        faults = st.get("faults") if isinstance(st.get("faults"), list) else []
        out: list[tuple[str, dict[str, Any]]] = []
        out.append(("/state", {
            "timestamp": ts, "cycle": cycle, "t_s": None, "phase": str(st.get("state", "unknown")),
            "state": st.get("state") if isinstance(st.get("state"), str) else None,
            "pose_m": pose, "velocity_m_s": _vec(st.get("velocity_m_s"), 3), "target_m": _vec(st.get("target_m"), 3),
            "tensions_N": tensions, "tensions_cmd_N": None, "lengths_m": lengths, "lengths_cmd_m": None,
            "mass_kg": _num(st.get("mass_kg")), "faults": [f for f in faults if isinstance(f, dict)],
            "pose_error_mm": None, "tracking_error_mm": None,
            "truth": None if truth is None else {
                "pose_m": _vec(truth.get("pose_m"), 3), "velocity_m_s": _vec(truth.get("velocity_m_s"), 3),
                "mass_kg": _num(truth.get("mass_kg")), "tensions_N": None},
            "job": st.get("job") if isinstance(st.get("job"), dict) else None,
            "queue": st.get("queue") if isinstance(st.get("queue"), int) else None}))
        ct = st.get("cycle_time_us") if isinstance(st.get("cycle_time_us"), dict) else {}
        out.append(("/timing", {
            "timestamp": ts, "cycle": cycle, "t_s": None, "lateness_us": None, "skipped": None, "wait_us": None,
            "cycle_us": _num(ct.get("p50")), "stages_us": {}, "iterations": {},
            "window_us": {k: _num(ct.get(k)) for k in ("p50", "p99", "max")},
            "overruns": st.get("overruns") if isinstance(st.get("overruns"), int) else None}))
        if t_ns >= self._next_scene_ns:
            self._next_scene_ns = t_ns + int(self.scene_period_s * 1e9)
            ents = fx.static_entities(ts, self.geo)
            side, _ = fx.side_entities(ts, self.geo, "estimate", pose, lengths, tensions, self._warm_est, tensions)
            ents += side + fx.target_entity(ts, _vec(st.get("target_m"), 3))
            out.append(("/scene", fx.scene_update(ents)))
            if truth is not None:
                side, _ = fx.side_entities(ts, self.geo, "truth", _vec(truth.get("pose_m"), 3), lengths, None,
                                           self._warm_true)
                if lengths is None:   # no lengths: the plant's platform alone (its cables' tensions are not sent)
                    side = [e for e in side if e["id"].startswith("platform/")]
                out.append(("/scene/truth", fx.scene_update(side)))
        return out

    def event(self, body: dict[str, Any], t_ns: int) -> list[tuple[str, dict[str, Any]]]:
        """A ``job`` or ``fault`` event (or one the service adds) as a foxglove.Log."""
        kind = str(body.get("event"))
        detail = {k: v for k, v in body.items() if k != "event"}
        rec = {"kind": "fault" if kind == "fault" else kind, "cycle": detail.get("cycle"), "node": None,
               "detail": detail}
        msg = fx.log_message(t_ns, rec)
        if kind == "job" and body.get("outcome") in ("faulted", "refused"):
            msg["level"] = 3
        return [("/events", msg)]
