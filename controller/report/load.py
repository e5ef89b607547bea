"""Reading a run folder (schema: :mod:`controller.loop.records`) robustly.

Every file of the folder may be missing, empty, truncated or corrupt (a run killed mid-write, a
disk that filled up). The loader never raises for that: it keeps what it could read and lists each
problem in :attr:`RunData.problems`, one sentence each, for the report to show. Only a folder that
does not exist, or holds none of the run files, is refused (:class:`InputError`).
"""

from __future__ import annotations

import csv
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from controller.loop.records import (ADDED_COLUMN_PREFIXES, ADDED_RUN_JSON_KEYS, CYCLE_COLUMNS, EVENT_KEYS,
                                     EVENT_KINDS, RUN_JSON_KEYS)
from protocol.errors import InputError

RUN_FILES = ("run.json", "cycles.csv", "events.jsonl", "can.log")

# candump -l / python-can CanutilsLogWriter line: "(1700000000.123456) vcan0 181#3706000000000000 R"
_CAN_LINE = re.compile(
    r"^\((?P<ts>[0-9.+\-eE]+)\)\s+(?P<ch>\S+)\s+(?P<id>[0-9A-Fa-f]{1,8})#(?P<data>[0-9A-Fa-f]*|R\d*)(?:\s+(?P<dir>[RTrt]))?$"
)


@dataclass
class CanFrames:
    """Frames of ``can.log`` as parallel arrays (one entry per frame, in file order).

    ``t_s``: timestamp, s (the logger's clock, epoch or monotonic); ``can_id``: arbitration id;
    ``data``: payload bytes (empty for remote frames); ``extended``: 29-bit id; ``rx``: the
    direction the logger recorded (True = received), when the line carried one.
    """

    t_s: np.ndarray
    can_id: np.ndarray
    data: list[bytes]
    extended: np.ndarray
    rx: np.ndarray
    channel: str = ""

    def __len__(self) -> int:
        return len(self.data)


@dataclass
class RunData:
    """What could be read of one run folder."""

    run_dir: Path
    run: dict[str, Any] = field(default_factory=dict)
    columns: list[str] = field(default_factory=list)
    cycles: dict[str, np.ndarray] = field(default_factory=dict)
    n_cycles: int = 0
    events: list[dict[str, Any]] = field(default_factory=list)
    frames: CanFrames | None = None
    problems: list[str] = field(default_factory=list)
    present: dict[str, bool] = field(default_factory=dict)
    # Results derived from the data once and shared by the sections, figures and summary (e.g.
    # the bus load); the report never changes a RunData after loading it.
    derived: dict[str, Any] = field(default_factory=dict, repr=False)

    def has(self, column: str) -> bool:
        """Whether ``cycles.csv`` had this column and it holds at least one finite value."""
        col = self.cycles.get(column)
        return col is not None and bool(np.isfinite(col).any())

    def col(self, column: str) -> np.ndarray:
        """The column as floats (NaN where empty); all NaN when the column is missing."""
        col = self.cycles.get(column)
        return col if col is not None else np.full(self.n_cycles, np.nan)

    @property
    def n_cables(self) -> int:
        """Cables of the robot: from the per-cable columns, else from the robot in run.json."""
        n = 0
        while f"tension_cmd_{n + 1}" in self.cycles or f"length_cmd_{n + 1}" in self.cycles:
            n += 1
        if n:
            return n
        robot = self.run.get("robot")
        if isinstance(robot, dict) and isinstance(robot.get("winch"), list):
            return len(robot["winch"])
        return 4

    @property
    def paced(self) -> bool | None:
        """Whether the loop was paced in real time: the loop's start event, else ``--lockstep`` in
        run.json's command; None when neither says. A lockstep run has no lateness (its deadlines
        are virtual) and its can.log timestamps run faster than the run's own time."""
        for e in self.events:
            d = e.get("detail")
            if e.get("kind") == "start" and isinstance(d, dict) and isinstance(d.get("paced"), bool):
                return d["paced"]
        cmd = self.run.get("command")
        if isinstance(cmd, str) and cmd.startswith("cablebot"):
            return "--lockstep" not in cmd.split()
        return None

    def number(self, key: str, default: float = math.nan) -> float:
        """A numeric top-level value of run.json, or ``default`` when absent or not a number."""
        v = self.run.get(key)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            return default
        return float(v)


def load_run(run_dir: str | Path) -> RunData:
    """Read a run folder; raises :class:`InputError` only when it is not a run folder at all."""
    path = Path(run_dir)
    if not path.exists():
        raise InputError(f"run folder {str(path)!r} does not exist")
    if not path.is_dir():
        raise InputError(f"{str(path)!r} is not a directory (expected a run folder)")
    present = {name: (path / name).is_file() for name in RUN_FILES}
    if not any(present.values()):
        raise InputError(f"{str(path)!r} is not a run folder: none of {', '.join(RUN_FILES)} is there")
    data = RunData(run_dir=path, present=present)
    for name in RUN_FILES:
        if not present[name]:
            data.problems.append(f"{name} is missing")
    if present["run.json"]:
        _load_run_json(path / "run.json", data)
    if present["cycles.csv"]:
        _load_cycles(path / "cycles.csv", data)
    if present["events.jsonl"]:
        _load_events(path / "events.jsonl", data)
    if present["can.log"]:
        _load_can(path / "can.log", data)
    return data


def _load_run_json(file: Path, data: RunData) -> None:
    try:
        text = file.read_text(encoding="utf-8")
    except OSError as exc:
        data.problems.append(f"run.json could not be read ({exc.strerror or exc})")
        return
    if not text.strip():
        data.problems.append("run.json is empty")
        return
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as exc:
        data.problems.append(f"run.json is not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})")
        return
    if not isinstance(obj, dict):
        data.problems.append(f"run.json holds a {type(obj).__name__}, not an object")
        return
    data.run = obj
    missing = [k for k in RUN_JSON_KEYS if k not in obj and k not in ADDED_RUN_JSON_KEYS]
    if missing:
        data.problems.append(f"run.json lacks the keys {', '.join(missing)}")


def _to_float(cell: str) -> float:
    cell = cell.strip()
    if not cell:
        return math.nan
    try:
        return float(cell)
    except ValueError:
        return math.nan


def _load_cycles(file: Path, data: RunData) -> None:
    try:
        with file.open(newline="", encoding="utf-8", errors="replace") as fh:
            text = fh.read()
    except OSError as exc:
        data.problems.append(f"cycles.csv could not be read ({exc.strerror or exc})")
        return
    ends_with_newline = text.endswith("\n")
    rows = list(csv.reader(text.splitlines()))
    if not rows or not any(cell.strip() for cell in rows[0]):
        data.problems.append("cycles.csv is empty (no header row)")
        return
    header = [h.strip() for h in rows[0]]
    body = rows[1:]
    n_cols = len(header)
    good: list[list[str]] = []
    bad_lines: list[int] = []
    # A csv writer ends every row with a line break: a file without one was cut inside its last row,
    # even when that row happens to have the right number of cells (a number cut short).
    cut_last = bool(body) and not ends_with_newline
    for i, row in enumerate(body):
        if cut_last and i == len(body) - 1:
            bad_lines.append(i + 2)
        elif len(row) == n_cols:
            good.append(row)
        elif not row:
            continue
        else:
            bad_lines.append(i + 2)  # 1-based file line, header is line 1
    if bad_lines:
        last = len(body) + 1
        if bad_lines == [last] and not ends_with_newline:
            data.problems.append(f"cycles.csv is truncated: its last line ({last}) is incomplete and was dropped")
        else:
            shown = ", ".join(str(n) for n in bad_lines[:5]) + (" ..." if len(bad_lines) > 5 else "")
            data.problems.append(f"cycles.csv has {len(bad_lines)} malformed line(s) (wrong number of cells: {shown}), dropped")
    if not good:
        data.problems.append("cycles.csv has a header but no complete cycle row")
    data.columns = header
    cols = list(zip(*good)) if good else [()] * n_cols
    data.n_cycles = len(good)
    unparsable: list[str] = []
    for name, cells in zip(header, cols):
        arr = np.fromiter((_to_float(c) for c in cells), dtype=float, count=len(cells))
        non_empty = sum(1 for c in cells if c.strip())
        if non_empty and np.isnan(arr).sum() > len(cells) - non_empty:
            unparsable.append(name)
        data.cycles[name] = arr
    if unparsable:
        data.problems.append(f"cycles.csv has non-numeric cells in {', '.join(unparsable[:8])} (read as empty)")
    # The schema's fixed columns (the per-cable ones depend on the robot: checked for the first cable).
    expected = [c for c in CYCLE_COLUMNS if (not c[-1].isdigit() or c.endswith("_1"))
                and not c.startswith(ADDED_COLUMN_PREFIXES)]
    missing = [c for c in expected if c not in data.cycles]
    if missing:
        data.problems.append(f"cycles.csv lacks the columns {', '.join(missing)}")


def _load_events(file: Path, data: RunData) -> None:
    try:
        lines = file.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError as exc:
        data.problems.append(f"events.jsonl could not be read ({exc.strerror or exc})")
        return
    bad: list[int] = []
    unknown: set[str] = set()
    for i, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            ev = json.loads(line)
        except json.JSONDecodeError:
            bad.append(i)
            continue
        if not isinstance(ev, dict):
            bad.append(i)
            continue
        for k in EVENT_KEYS:
            ev.setdefault(k, None)
        if ev["kind"] not in EVENT_KINDS:
            unknown.add(str(ev["kind"]))
        data.events.append(ev)
    if bad:
        if bad == [len(lines)]:
            data.problems.append(f"events.jsonl is truncated: its last line ({len(lines)}) is not valid JSON and was dropped")
        else:
            data.problems.append(f"events.jsonl has {len(bad)} unreadable line(s) (first: line {bad[0]}), dropped")
    if unknown:
        data.problems.append(f"events.jsonl has events of unknown kind: {', '.join(sorted(unknown))}")
    if not lines or not any(line.strip() for line in lines):
        data.problems.append("events.jsonl is empty")


def _load_can(file: Path, data: RunData) -> None:
    try:
        lines = file.read_text(encoding="ascii", errors="replace").splitlines()
    except OSError as exc:
        data.problems.append(f"can.log could not be read ({exc.strerror or exc})")
        return
    ts: list[float] = []
    ids: list[int] = []
    payload: list[bytes] = []
    ext: list[bool] = []
    rx: list[bool] = []
    channel = ""
    bad: list[int] = []
    for i, line in enumerate(lines, start=1):
        line = line.strip()
        if not line:
            continue
        m = _CAN_LINE.match(line)
        if m is None or (not m["data"].startswith("R") and len(m["data"]) % 2) or len(m["data"]) > 16:
            bad.append(i)
            continue
        ts.append(float(m["ts"]))
        id_str = m["id"]
        ids.append(int(id_str, 16))
        ext.append(len(id_str) > 3)
        payload.append(b"" if m["data"].startswith("R") else bytes.fromhex(m["data"]))
        rx.append((m["dir"] or "R").upper() == "R")
        channel = channel or m["ch"]
    if bad:
        if bad == [len(lines)]:
            data.problems.append(f"can.log is truncated: its last line ({len(lines)}) is incomplete and was dropped")
        else:
            data.problems.append(f"can.log has {len(bad)} unreadable line(s) (first: line {bad[0]}), dropped")
    if not ts:
        data.problems.append("can.log holds no frames")
    data.frames = CanFrames(
        t_s=np.asarray(ts, dtype=float), can_id=np.asarray(ids, dtype=np.int64), data=payload,
        extended=np.asarray(ext, dtype=bool), rx=np.asarray(rx, dtype=bool), channel=channel,
    )
