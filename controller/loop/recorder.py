"""The run recorder: a preallocated ring buffer filled by the loop, drained by a thread to the run folder.

The loop only copies one row of floats into a slot of a preallocated array (:meth:`Recorder.push`)
and, rarely, appends an event tuple; it never formats, opens or writes a file. A drainer thread
empties the ring every ``drain_period_s`` into ``logs/<run id>/`` (schema: :mod:`controller.loop.records`):

- ``cycles.csv``  one row per executed cycle (header first; NaN -> empty cell),
- ``events.jsonl`` one JSON object per line,
- ``can.log``     every frame the controller saw (its own with ``receive_own_messages``), candump
  format through python-can's :class:`can.io.CanutilsLogWriter`,
- ``run.json``    configuration, versions, machine, real-time grant; rewritten with the summary.
- ``run.mcap``    (with ``mcap``) the same rows, events and frames as Foxglove channels, handed to
  the writer ``mcap`` builds (:mod:`controller.loop.mcap_log`; the runner's writes in a process of
  its own, where the scene's catenaries are solved).

:meth:`Recorder.close` drains everything that was pushed, flushes and closes the files; the run
command calls it in a ``finally`` (Ctrl-C, SIGTERM turned into an exception, or any error). Each
drain ends with a flush, so even a killed process loses at most one drain period.
If the loop outruns the drainer, the ring does not block a paced loop: rows are dropped and counted
(``dropped_rows`` in the summary and in ``run.json``). A lockstep run has no deadline to keep
(``block_when_full``, the runner's choice when not paced): the loop then waits for the drainer instead,
and every row is kept (a lockstep loop outruns the drainer's formatting of ~100 columns a row: a run of
36,500 cycles had lost 32,000 rows, and its summary was computed from the rest).
"""

from __future__ import annotations

import json
import math
import os
import platform
import queue
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from controller.loop.records import CYCLE_COLUMNS, EVENT_KEYS, EVENT_KINDS, RUN_JSON_KEYS

#: Columns written as integers (counts, states, indices).
INT_PREFIXES = ("cycle", "period_index", "skipped", "ipk_iterations", "ipk_status", "fpk_iterations",
                "qp_iterations", "qp_status", "qp_fallback", "frames_", "bus_bits", "tpdo_age_", "state_",
                "ipk_outer", "tx_drops", "tpdo_rejected", "phase")


def new_run_id(now: float | None = None) -> str:
    """A sortable run id: UTC date-time plus the process id (``20260101T120000Z-1234``)."""
    now = time.time() if now is None else now
    return time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(now)) + f"-{os.getpid()}"


def machine_description() -> dict[str, Any]:
    """A short description of the machine (for run.json and the benchmark)."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "system": platform.system(), "release": platform.release(),
            "python": platform.python_version(), "node": platform.node()}


def _json_safe(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _json_safe(obj.tolist())
    if isinstance(obj, np.generic):
        return _json_safe(obj.item())
    if isinstance(obj, Path):
        return str(obj)
    return obj


class Recorder:
    """Ring buffer + drainer thread + run-folder writer.

    ``columns``: the cycles.csv columns (default :data:`controller.loop.records.CYCLE_COLUMNS`).
    ``keep``: columns kept in memory for the end-of-run summary (:meth:`kept`).
    """

    def __init__(self, run_dir: str | Path, columns: Sequence[str] = CYCLE_COLUMNS, capacity: int = 16384,
                 drain_period_s: float = 0.05, keep: Iterable[str] = (), can_log: bool = True,
                 block_when_full: bool = False, mcap: Callable[[Path, list[str]], Any] | None = None) -> None:
        self.run_dir = Path(run_dir)
        self.columns = list(columns)
        self.index = {c: i for i, c in enumerate(self.columns)}
        self.capacity = int(capacity)
        self._ring = np.full((self.capacity, len(self.columns)), np.nan)
        self._written = 0   # rows pushed (producer counter)
        self._read = 0      # rows drained (consumer counter)
        self.dropped_rows = 0
        self.block_when_full = bool(block_when_full)
        self.full_waits = 0            # pushes that waited for the drainer (block_when_full)
        self._drained = threading.Event()
        self._events: deque[tuple] = deque()
        self._can: "queue.SimpleQueue[Any]" = queue.SimpleQueue()
        self.drain_period_s = drain_period_s
        self._keep_names = [c for c in keep if c in self.index]
        self._keep_idx = [self.index[c] for c in self._keep_names]
        self._kept: list[np.ndarray] = []
        self._int_cols = [c.startswith(INT_PREFIXES) for c in self.columns]
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()   # drain() from close() vs the thread
        self.run_json: dict[str, Any] = {k: None for k in RUN_JSON_KEYS}
        self.rows_on_disk = 0
        self.events_on_disk = 0
        self.frames_on_disk = 0
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._csv = open(self.run_dir / "cycles.csv", "w", buffering=1 << 16)
        self._csv.write(",".join(self.columns) + "\n")
        self._csv.flush()
        self._ev = open(self.run_dir / "events.jsonl", "w")
        self._can_writer = None
        if can_log:
            from can.io import CanutilsLogWriter

            self._can_writer = CanutilsLogWriter(str(self.run_dir / "can.log"))
        # run.mcap: ``mcap(run_dir, columns)`` builds the writer (controller.loop.mcap_log.McapLog).
        # Its failure never costs the CSV: it is reported in ``mcap_error`` and the file is dropped.
        self.mcap_error: str | None = None
        self._mcap = None
        if mcap is not None:
            try:
                self._mcap = mcap(self.run_dir, self.columns)
            except Exception as exc:  # noqa: BLE001 - the run folder's other files matter more
                self.mcap_error = f"run.mcap not written: {exc}"
        self.closed = False

    # ---- producer side (the loop): no I/O, no formatting ------------------------------------
    def push(self, row: np.ndarray) -> None:
        """Copy one cycle row into the ring. When it is full: drop and count the row, or, with
        ``block_when_full`` and the drainer running, wait for the drainer."""
        w = self._written
        if w - self._read >= self.capacity:
            th = self._thread
            if not (self.block_when_full and th is not None and th.is_alive()):
                self.dropped_rows += 1
                return
            # Lockstep: no deadline; wait for the drainer (while it lives) rather than lose the row.
            self.full_waits += 1
            while w - self._read >= self.capacity:
                if not th.is_alive():
                    self.dropped_rows += 1
                    return
                # (a drain between the check and the wait is not lost: the wait times out)
                self._drained.wait(self.drain_period_s)
                self._drained.clear()
        self._ring[w % self.capacity] = row
        self._written = w + 1

    def event(self, t_s: float, cycle: int, kind: str, node: int | None = None, detail: Any = None) -> None:
        """Queue one event (rare: state changes, faults, overruns). ``kind`` in EVENT_KINDS."""
        self._events.append((t_s, cycle, kind, node, detail))

    def can_frame(self, msg: Any) -> None:
        """Queue one CAN frame for can.log (called from the notifier thread)."""
        self._can.put(msg)

    # ---- consumer side ------------------------------------------------------------------------
    def write_run_json(self, **fields: Any) -> None:
        """Update run.json's fields and rewrite it (atomically: write, then rename)."""
        for k, v in fields.items():
            self.run_json[k] = v
        tmp = self.run_dir / "run.json.tmp"
        with open(tmp, "w") as f:
            json.dump(_json_safe(self.run_json), f, indent=2)
            f.write("\n")
        os.replace(tmp, self.run_dir / "run.json")

    def _format_row(self, row: np.ndarray) -> str:
        out = []
        for v, is_int in zip(row.tolist(), self._int_cols):
            if v != v:          # NaN -> empty cell
                out.append("")
            elif is_int and abs(v) < 2**53:
                out.append(str(int(v)))
            else:
                out.append(repr(v))
        return ",".join(out)

    def drain(self) -> int:
        """Write everything pushed so far to disk and flush; returns the rows written."""
        with self._lock:
            n = 0
            w = self._written
            r = self._read
            block = None
            evs: list[dict[str, Any]] = []
            frames: list[Any] = []
            if w > r:
                idx = np.arange(r, w) % self.capacity
                block = self._ring[idx].copy()
                self._read = w
                lines = [self._format_row(row) for row in block]
                self._csv.write("\n".join(lines) + "\n")
                if self._keep_idx:
                    self._kept.append(block[:, self._keep_idx])
                n = w - r
                self.rows_on_disk += n
                self._drained.set()
            while self._events:
                t_s, cycle, kind, node, detail = self._events.popleft()
                if kind not in EVENT_KINDS:
                    detail = {"unknown_kind": kind, "detail": detail}
                    kind = "fault"
                rec = dict(zip(EVENT_KEYS, (t_s, cycle, kind, node, detail)))
                evs.append(rec)
                self._ev.write(json.dumps(_json_safe(rec)) + "\n")
                self.events_on_disk += 1
            if self._can_writer is not None:
                while True:
                    try:
                        msg = self._can.get_nowait()
                    except queue.Empty:
                        break
                    self._can_writer.on_message_received(msg)
                    frames.append(msg)
                    self.frames_on_disk += 1
                self._can_writer.file.flush()
            self._csv.flush()
            self._ev.flush()
            if self._mcap is not None:
                self._drain_mcap(block, evs, frames)
            return n

    def _drain_mcap(self, block: np.ndarray | None, evs: list[dict[str, Any]], frames: list[Any]) -> None:
        """The drained records into run.mcap: frames first (the first SYNC sets its time line)."""
        try:
            for msg in frames:
                self._mcap.can_message(msg)
            for rec in evs:
                self._mcap.event(rec)
            if block is not None:
                self._mcap.rows(block)
            self._mcap.tick()
        except Exception as exc:  # noqa: BLE001 - never lose the CSV for the viewer's file
            self.mcap_error = f"run.mcap stopped: {type(exc).__name__}: {exc}"
            try:
                self._mcap.close()
            except Exception:  # noqa: BLE001
                pass
            self._mcap = None

    def _run(self) -> None:
        while not self._stop.wait(self.drain_period_s):
            self.drain()

    def start(self) -> None:
        """Start the drainer thread."""
        self._thread = threading.Thread(target=self._run, name="recorder-drain", daemon=True)
        self._thread.start()

    def kept(self) -> dict[str, np.ndarray]:
        """The ``keep`` columns of every drained row (call after :meth:`close` for the whole run)."""
        with self._lock:
            if not self._kept:
                return {c: np.zeros(0) for c in self._keep_names}
            block = np.concatenate(self._kept, axis=0)
        return {c: block[:, i] for i, c in enumerate(self._keep_names)}

    @property
    def rows_pushed(self) -> int:
        return self._written

    def close(self) -> None:
        """Stop the drainer, drain what is left, flush and close every file. Idempotent."""
        if self.closed:
            return
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)
        self.drain()
        self._csv.close()
        self._ev.close()
        if self._mcap is not None:
            try:
                self._mcap.close()
            except Exception as exc:  # noqa: BLE001
                self.mcap_error = f"run.mcap not closed: {exc}"
            self._mcap = None
        if self.mcap_error is not None:
            self.run_json["mcap_error"] = self.mcap_error   # in run.json at its next rewrite (the summary)
        if self._can_writer is not None:
            self._can_writer.stop()
        self.closed = True
