"""run.mcap for a run folder recorded before the recorder wrote it (``cablebot report RUN_DIR --mcap``).

Reads the folder with :func:`controller.report.load.load_run` (cycles.csv, events.jsonl, can.log,
run.json) and feeds the same writer the drainer uses (:class:`controller.loop.mcap_log.McapLog`),
frames first, so the channels, schemas and time line are those of a live run's file. The robot (and,
on the embedded rig, the plant's description) comes from run.json; a run.json without a robot
description gets the packaged robot's, and the problem says so.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from controller.loop.mcap_log import SYNC_ID, McapLog
from controller.loop.foxglove import SceneGeometry
from controller.loop.records import EVENT_KEYS

from .load import RunData

MCAP_FILE = "run.mcap"


def _robot_raw(data: RunData, problems: list[str]) -> tuple[dict[str, Any], dict[str, Any] | None]:
    robot = data.run.get("robot")
    if not (isinstance(robot, dict) and isinstance(robot.get("winch"), list) and "cable" in robot):
        from protocol.robot import load_robot

        problems.append("run.json has no robot description: run.mcap drawn with the packaged robot's")
        robot = load_robot().raw
    plant = data.run.get("plant_robot")
    return robot, plant if isinstance(plant, dict) and isinstance(plant.get("winch"), list) else None


def write_mcap(data: RunData, path: str | Path | None = None) -> tuple[Path, list[str]]:
    """Write ``run.mcap`` (default: in the run folder) from a loaded run; returns (path, problems)."""
    problems: list[str] = []
    out = Path(path) if path is not None else data.run_dir / MCAP_FILE
    robot, plant = _robot_raw(data, problems)
    frames = data.frames
    base = None
    if frames is not None and len(frames):
        sync = np.flatnonzero((frames.can_id == SYNC_ID) & ~frames.extended & ~frames.rx)
        if sync.size:
            base = int(round(float(frames.t_s[sync[0]]) * 1e9))
    if base is None:
        problems.append("can.log has no SYNC the controller sent: run.mcap's time line starts at run.json's start")
        base = _started_ns(data.run.get("started_utc"))
    columns = [c for c in data.columns if c in data.cycles]
    log = McapLog(out, columns, SceneGeometry.from_raw(robot, plant), base_ns=base,
                  metadata={"run_id": data.run.get("run_id") or data.run_dir.name, "source": "cablebot report --mcap"})
    try:
        if frames is not None:
            for t, cid, payload, ext, rx in zip(frames.t_s, frames.can_id, frames.data, frames.extended, frames.rx):
                log.can_frame(float(t), int(cid), payload, bool(ext), False, bool(rx))
        for ev in data.events:
            log.event({k: ev.get(k) for k in EVENT_KEYS})
        if columns and data.n_cycles:
            block = np.column_stack([np.asarray(data.cycles[c], dtype=float) for c in columns])
            log.rows(block)
    finally:
        log.close()
    return out, problems


def _started_ns(text: Any) -> int:
    import calendar
    import time

    if isinstance(text, str):
        try:
            return calendar.timegm(time.strptime(text, "%Y-%m-%dT%H:%M:%SZ")) * 1_000_000_000
        except ValueError:
            pass
    return 0 if not isinstance(text, (int, float)) or not math.isfinite(text) else int(text * 1e9)
