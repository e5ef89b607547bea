"""run.mcap: the run for Foxglove, from the rows, events and frames the recorder's drainer drains.

:class:`McapLog` takes what :class:`~controller.loop.recorder.Recorder` drains (blocks of cycle rows,
event records, CAN frames) and writes the channels of :mod:`controller.loop.foxglove` into one MCAP
file with the ``mcap`` package, solving each cable's catenary for the scene from the recorded
lengths and poses. Nothing of it runs in the cycle. In a run it runs in a process of its own
(:class:`McapProcess`, the runner's choice): the drainer only hands over what it drained, because
the formatting, done in the drainer thread, shared the GIL with the loop and made it overrun
(docs/foxglove.md, "Measured"). ``cablebot report --mcap`` runs it in-process.

Crash safety: the file is chunked (zstd), and :meth:`McapLog.tick` ends the chunk in progress and
flushes the file every ``flush_period_s`` (1 s): a killed writer leaves a file whose chunks up to the
last flush are whole and readable (it has no summary section; readers that stream records, as
``mcap``'s stream reader, Foxglove, or ``mcap recover``, read it). :meth:`close` writes the summary;
the writer process also closes the file when its parent (the controller) dies.

Time: a message's log time is ``base + t_s`` of its cycle (ns since the epoch), where ``base`` is
the time stamp of the first SYNC frame the controller sent (cycle 0 starts with it), so that the
rows, the events and the CAN frames (stamped by the bus) share one time line on a paced run. A
lockstep run's cycles follow emulated time and its frames the wall clock; the two then diverge.
The scene is written at most every ``scene_period_s`` (0.1 s) of run time and at the last row;
the state and timing channels once per cycle.
"""

from __future__ import annotations

import math
import os
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from controller.loop import foxglove as fx
from controller.loop.records import STAGES

#: The ``phase`` column's codes (controller.loop.runner.PHASE_CODES).
PHASE_NAMES = {0: "enabling", 1: "running", 2: "quick-stop", 3: "shutdown", 4: "done", 5: "recovery"}
SYNC_ID = 0x080


class McapLog:
    """Writes run.mcap from drained records. ``columns``: the cycles.csv columns of the rows.

    ``geometry``: the towers and ropes (:class:`controller.loop.foxglove.SceneGeometry`).
    ``base_ns``: the time of cycle 0 (ns since the epoch) when known beforehand (a recorded folder);
    otherwise the first SYNC frame seen, or, without one, the wall clock at the first rows.
    """

    def __init__(self, path: str | Path, columns: Sequence[str], geometry: fx.SceneGeometry,
                 flush_period_s: float = 1.0, scene_period_s: float = 0.1, base_ns: int | None = None,
                 chunk_size: int = 1 << 20, metadata: dict[str, str] | None = None) -> None:
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self.columns = list(columns)
        self.idx = {c: i for i, c in enumerate(self.columns)}
        self.n = 0
        while f"length_meas_{self.n + 1}" in self.idx:
            self.n += 1
        self.geo = geometry
        self.flush_period_s = float(flush_period_s)
        self.scene_period_s = float(scene_period_s)
        self.base_ns = base_ns
        self._file = open(self.path, "wb")
        self._w = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._w.start(profile="", library="cablebot")
        self._ch: dict[str, int] = {}
        schema_ids: dict[str, int] = {}
        for topic, name in fx.CHANNELS.items():
            if name not in schema_ids:
                schema_ids[name] = self._w.register_schema(name=name, encoding="jsonschema",
                                                           data=fx.schema_bytes(name))
            self._ch[topic] = self._w.register_channel(topic=topic, message_encoding="json",
                                                       schema_id=schema_ids[name])
        if metadata:
            self._w.add_metadata("cablebot", {str(k): str(v) for k, v in metadata.items()})
        self._seq = {t: 0 for t in self._ch}
        self._faults: list[dict[str, Any]] = []
        self._prev: tuple[float, list[float]] | None = None   # (t_s, estimate) of the previous row
        self._next_scene_t = -math.inf
        self._next_truth_t = -math.inf
        self._last_row: list[float] | None = None
        self._last_row_scened = False
        self._warm_est = [math.nan] * self.n
        self._warm_true = [math.nan] * self.n
        self._last_flush = time.monotonic()
        self.messages = 0
        self.scenes = 0
        self.closed = False
        self._pending_events: list[dict[str, Any]] = []
        self._groups: dict[tuple[str, ...], tuple[int, ...]] = {}
        self._cable_names: dict[str, tuple[str, ...]] = {}
        self._stage_cols = tuple((s, f"t_{s}_us") for s in STAGES)

    # ---- time ---------------------------------------------------------------------------------
    def _t_ns(self, t_s: float) -> int:
        base = self.base_ns if self.base_ns is not None else 0
        return base + int(round((t_s if math.isfinite(t_s) else 0.0) * 1e9))

    def _put(self, topic: str, t_ns: int, msg: dict[str, Any]) -> None:
        t_ns = max(int(t_ns), 0)
        seq = self._seq[topic]
        self._seq[topic] = seq + 1
        self._w.add_message(channel_id=self._ch[topic], log_time=t_ns, publish_time=t_ns, sequence=seq,
                            data=fx.encode(msg, free_text=topic == "/events"))
        self.messages += 1

    # ---- inputs -------------------------------------------------------------------------------
    def can_frame(self, timestamp_s: float, can_id: int, data: bytes, extended: bool = False, remote: bool = False,
                  rx: bool | None = None, dlc: int | None = None) -> None:
        """One CAN frame (the bus's time stamp, s since the epoch)."""
        t_ns = int(round(timestamp_s * 1e9))
        if self.base_ns is None and can_id == SYNC_ID and not extended and rx is not True:
            self.base_ns = t_ns
        self._put("/can", t_ns, fx.can_message(t_ns, can_id, data, extended, remote, rx, dlc))

    def can_message(self, msg: Any) -> None:
        """A python-can Message (what can.log gets)."""
        self.can_frame(float(msg.timestamp), int(msg.arbitration_id), bytes(msg.data), bool(msg.is_extended_id),
                       bool(msg.is_remote_frame), bool(getattr(msg, "is_rx", True)), int(msg.dlc))

    def event(self, rec: dict[str, Any]) -> None:
        """One events.jsonl record (keys of controller.loop.records.EVENT_KEYS)."""
        if rec.get("kind") == "fault":
            d = rec.get("detail")
            self._faults.append({"cycle": rec.get("cycle"), "node": rec.get("node"),
                                 "kind": d.get("kind") if isinstance(d, dict) else None,
                                 "reason": (d.get("reason") if isinstance(d, dict) else d)})
        if self.base_ns is None:
            self._pending_events.append(rec)   # written once the time line is known
            return
        self._write_event(rec)

    def _write_event(self, rec: dict[str, Any]) -> None:
        t = rec.get("t_s")
        t_ns = self._t_ns(float(t) if isinstance(t, (int, float)) else 0.0)
        self._put("/events", t_ns, fx.log_message(t_ns, rec))

    def rows(self, block: np.ndarray) -> None:
        """Cycle rows (one per cycle, the recorder's columns)."""
        if len(block) == 0:
            return
        if self.base_ns is None:
            t_last = float(block[-1, self.idx["t_s"]])
            self.base_ns = time.time_ns() - int(round((t_last if math.isfinite(t_last) else 0.0) * 1e9))
        if self._pending_events:
            for rec in self._pending_events:
                self._write_event(rec)
            self._pending_events.clear()
        for row in block:
            self._row(row)
            # hand the GIL over between rows (where this runs in the controller's own process: the
            # loop then never waits behind more than one row's formatting)
            time.sleep(0)

    # ---- one row ------------------------------------------------------------------------------
    def _v(self, row, name: str) -> float:
        """A column's value of a row (a list of floats: ``ndarray.tolist()``, which is ~10x faster to
        index than the array), NaN when the run has no such column."""
        i = self.idx.get(name)
        return row[i] if i is not None else math.nan

    def _ids(self, names: tuple[str, ...]) -> tuple[int, ...]:
        ids = self._groups.get(names)
        if ids is None:
            ids = self._groups[names] = tuple(self.idx.get(c, -1) for c in names)
        return ids

    def _vec(self, row, names: tuple[str, ...]) -> list[float] | None:
        v = [row[i] if i >= 0 else math.nan for i in self._ids(names)]
        return v if all(math.isfinite(x) for x in v) else None

    def _cables(self, row, prefix: str) -> list[float]:
        names = self._cable_names.get(prefix)
        if names is None:
            names = self._cable_names[prefix] = tuple(f"{prefix}{i}" for i in range(1, self.n + 1))
        return [row[i] if i >= 0 else math.nan for i in self._ids(names)]

    def _row(self, arr: np.ndarray) -> None:
        row = arr.tolist()
        cycle = int(self._v(row, "cycle"))
        t_s = self._v(row, "t_s")
        t_ns = self._t_ns(t_s)
        ts = fx.stamp(t_ns)
        est = self._vec(row, ("est_x", "est_y", "est_z"))
        true = self._vec(row, ("true_x", "true_y", "true_z"))
        vel = None
        if est is not None and self._prev is not None and math.isfinite(t_s) and t_s > self._prev[0]:
            dt = t_s - self._prev[0]
            vel = [(a - b) / dt for a, b in zip(est, self._prev[1])]
        if est is not None and math.isfinite(t_s):
            self._prev = (t_s, est)
        phase = self._v(row, "phase")
        truth = None
        if true is not None:
            truth = {"pose_m": true, "velocity_m_s": self._vec(row, ("true_vx", "true_vy", "true_vz")),
                     "mass_kg": self._v(row, "mass_true_kg"), "tensions_N": self._cables(row, "tension_true_")}
        faults = [f for f in self._faults if isinstance(f.get("cycle"), int) and f["cycle"] <= cycle]
        self._put("/state", t_ns, {
            "timestamp": ts, "cycle": cycle, "t_s": t_s,
            "phase": PHASE_NAMES.get(int(phase), str(phase)) if math.isfinite(phase) else "unknown",
            "state": None, "pose_m": est, "velocity_m_s": vel,
            "target_m": self._vec(row, ("desired_x", "desired_y", "desired_z")),
            "tensions_N": self._cables(row, "tension_meas_"), "tensions_cmd_N": self._cables(row, "tension_cmd_"),
            "lengths_m": self._cables(row, "length_meas_"), "lengths_cmd_m": self._cables(row, "length_cmd_"),
            "mass_kg": self._v(row, "mass_est_kg"), "faults": faults,
            "pose_error_mm": self._v(row, "pose_error_mm"), "tracking_error_mm": self._v(row, "tracking_error_mm"),
            "truth": truth})
        sk = self._v(row, "skipped")
        self._put("/timing", t_ns, {
            "timestamp": ts, "cycle": cycle, "t_s": t_s, "lateness_us": self._v(row, "lateness_us"),
            "skipped": int(sk) if math.isfinite(sk) else None, "wait_us": self._v(row, "t_wait_us"),
            "cycle_us": self._v(row, "t_cycle_us"),
            "stages_us": {s: self._v(row, c) for s, c in self._stage_cols},
            "iterations": {"ipk_max": self._v(row, "ipk_iterations_max"), "ipk_sum": self._v(row, "ipk_iterations_sum"),
                           "ipk_outer": self._v(row, "ipk_outer"), "fpk": self._v(row, "fpk_iterations"),
                           "qp": self._v(row, "qp_iterations")}})
        self._last_row = row
        self._last_row_scened = False
        t = t_s if math.isfinite(t_s) else 0.0
        if not math.isfinite(t_s) or t_s >= self._next_scene_t:
            self._scene(row)
            self._next_scene_t = t + self.scene_period_s
        # the plant's truth comes with some cycles only (the dynamic plant's samples): its own cadence
        if true is not None and (not math.isfinite(t_s) or t_s >= self._next_truth_t):
            self._truth_scene(row)
            self._next_truth_t = t + self.scene_period_s

    def scene_inputs(self, row) -> dict[str, Any]:
        """What a row's scene is drawn from (the tests check the polylines against these)."""
        ea = self._v(row, "ea_scale")
        ws = self._v(row, "rope_weight_scale")
        return {"estimate": self._vec(row, ("est_x", "est_y", "est_z")),
                "truth": self._vec(row, ("true_x", "true_y", "true_z")),
                "target": self._vec(row, ("desired_x", "desired_y", "desired_z")),
                "lengths": self._cables(row, "length_meas_"),
                "tensions": self._cables(row, "tension_meas_"),
                "tensions_true": self._cables(row, "tension_true_"),
                "ea_scale": ea if math.isfinite(ea) and ea > 0 else 1.0,
                "rope_weight_scale": ws if math.isfinite(ws) and ws > 0 else 1.0}

    def _scene(self, row) -> None:
        t_ns = self._t_ns(self._v(row, "t_s"))
        ts = fx.stamp(t_ns)
        inp = self.scene_inputs(row)
        # the estimate is drawn with the rope the controller believes (identified scales applied)
        r = self.geo.rope
        rope = fx.Rope(r.w * inp["rope_weight_scale"], r.inv_EA / inp["ea_scale"])
        geo = fx.SceneGeometry(self.geo.anchors, rope, self.geo.plant_rope, self.geo.platform_m)
        ents = fx.static_entities(ts, geo)
        side, _ = fx.side_entities(ts, geo, "estimate", inp["estimate"], inp["lengths"], inp["tensions"],
                                   self._warm_est, inp["tensions"])
        ents += side + fx.target_entity(ts, inp["target"])
        self._put("/scene", t_ns, fx.scene_update(ents))
        time.sleep(0)   # (see rows)
        self.scenes += 1
        self._last_row_scened = True

    def _truth_scene(self, row) -> None:
        """The plant's truth: its cables (the plant's rope) from the true pose and the paid-out lengths."""
        t_ns = self._t_ns(self._v(row, "t_s"))
        inp = self.scene_inputs(row)
        side, _ = fx.side_entities(fx.stamp(t_ns), self.geo, "truth", inp["truth"], inp["lengths"],
                                   inp["tensions_true"], self._warm_true, inp["tensions_true"])
        self._put("/scene/truth", t_ns, fx.scene_update(side))

    # ---- flushing -----------------------------------------------------------------------------
    def tick(self, now: float | None = None) -> bool:
        """End the chunk and flush the file when ``flush_period_s`` has passed; True when it did."""
        now = time.monotonic() if now is None else now
        if now - self._last_flush < self.flush_period_s:
            return False
        self.flush()
        self._last_flush = now
        return True

    def flush(self) -> None:
        """End the chunk in progress and flush the file (not fsync)."""
        self._w.flush()

    def close(self) -> None:
        """Write the last row's scene (if not yet), the summary and close the file. Idempotent."""
        if self.closed:
            return
        if self._pending_events:
            self.base_ns = self.base_ns if self.base_ns is not None else time.time_ns()
            for rec in self._pending_events:
                self._write_event(rec)
            self._pending_events.clear()
        if self._last_row is not None and not self._last_row_scened:
            self._scene(self._last_row)
        self._w.finish()
        self._file.close()
        self.closed = True


def mcap_log_for_run(run_dir: str | Path, columns: Sequence[str], robot_raw: dict[str, Any],
                     plant_raw: dict[str, Any] | None = None, **kw: Any) -> McapLog:
    """``<run_dir>/run.mcap`` for a robot description (and the plant's, on the embedded rig)."""
    return McapLog(Path(run_dir) / "run.mcap", columns, fx.SceneGeometry.from_raw(robot_raw, plant_raw), **kw)


# ---- the writer in a process of its own ------------------------------------------------------------
class McapProcess:
    """:class:`McapLog` in a child process: the drainer only hands it what it drained.

    Measured on the embedded rig (docs/foxglove.md, "Measured"): formatting run.mcap in the drainer
    thread (~0.25 ms of CPU a row, ~4 ms a scene) shares the GIL with the loop and stretched its
    cycles into overruns. Here the drainer appends each drain's block of rows, its events and its
    frames (as tuples) to a queue; a feeder thread pickles them (microseconds for a block) onto the
    stdin pipe of a child, ``python -m controller.loop.mcap_log`` (a fresh interpreter: no fork of a
    threaded process, no re-import of the command's main module), which solves the catenaries,
    encodes and writes. The child finishes the file when it reads the end of the pipe, which is
    :meth:`close`, or the parent's death, so a killed controller still leaves a whole, indexed
    run.mcap; a child killed with it leaves the chunks it flushed. Same methods as :class:`McapLog`.
    """

    def __init__(self, path: str | Path, columns: Sequence[str], geometry: fx.SceneGeometry,
                 close_timeout_s: float = 60.0, **kw: Any) -> None:
        import pickle
        import queue as _queue
        import subprocess
        import sys
        import threading

        self.path = Path(path)
        root = str(Path(__file__).resolve().parents[2])   # the tree this package was imported from
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([root] + [p for p in [os.environ.get("PYTHONPATH")] if p]))
        self._proc = subprocess.Popen([sys.executable, "-m", "controller.loop.mcap_log"], stdin=subprocess.PIPE,
                                      env=env, close_fds=True)
        self._pickle = pickle
        self._q: "_queue.SimpleQueue[Any]" = _queue.SimpleQueue()
        self._q.put((str(path), list(columns), geometry, kw))
        self._feeder = threading.Thread(target=self._feed, name="mcap-feeder", daemon=True)
        self._feeder.start()
        self.close_timeout_s = close_timeout_s
        self._frames: list[tuple] = []
        self._events: list[dict[str, Any]] = []
        self.error: str | None = None
        self.closed = False

    def _feed(self) -> None:
        out = self._proc.stdin
        try:
            while True:
                item = self._q.get()
                if item is None:
                    break
                data = self._pickle.dumps(item, protocol=5)
                out.write(len(data).to_bytes(8, "little") + data)
                out.flush()
        except (OSError, ValueError) as exc:   # the child is gone: what it wrote stays
            self.error = f"run.mcap writer gone: {exc}"
        finally:
            try:
                out.close()
            except OSError:
                pass

    def can_message(self, msg: Any) -> None:
        self._frames.append((float(msg.timestamp), int(msg.arbitration_id), bytes(msg.data), bool(msg.is_extended_id),
                             bool(msg.is_remote_frame), bool(getattr(msg, "is_rx", True)), int(msg.dlc)))

    def can_frame(self, timestamp_s: float, can_id: int, data: bytes, extended: bool = False, remote: bool = False,
                  rx: bool | None = None, dlc: int | None = None) -> None:
        self._frames.append((timestamp_s, can_id, bytes(data), extended, remote, rx, dlc))

    def event(self, rec: dict[str, Any]) -> None:
        self._events.append(rec)

    def rows(self, block: np.ndarray) -> None:
        self._send(block)

    def _send(self, block: np.ndarray | None) -> None:
        if self.error is not None:
            # the writer is gone: hold nothing for it (the queue would only grow)
            self._frames, self._events = [], []
            raise RuntimeError(self.error)
        if self._frames or self._events or block is not None:
            self._q.put(("drain", self._frames, self._events, block))
            self._frames, self._events = [], []

    def tick(self, now: float | None = None) -> bool:
        self._send(None)   # the frames and events of a drain without rows
        return False

    def flush(self) -> None:
        self._send(None)
        self._q.put(("flush",))

    def close(self) -> None:
        """Hand over what is left, end the pipe, wait for the child to finish the file. Idempotent."""
        if self.closed:
            return
        self.closed = True
        if self.error is None:
            self._send(None)
        self._q.put(None)
        self._feeder.join(self.close_timeout_s)
        try:
            code = self._proc.wait(self.close_timeout_s)
        except Exception:  # noqa: BLE001 - subprocess.TimeoutExpired
            self._proc.kill()
            raise RuntimeError(f"the run.mcap writer did not finish within {self.close_timeout_s:g} s") from None
        if code != 0:
            raise RuntimeError(f"the run.mcap writer exited with {code}")


def _leave_the_loop_alone() -> None:
    """The writer is ordinary work: off the isolated CPUs it inherited from the service (the loop's;
    a SCHED_FIFO loop preempts it there anyway, but it would starve when the loop is busy) and at a
    lower priority than the machine's other ordinary work (nice 10). Both need no privilege."""
    try:
        os.nice(10)
    except OSError:
        pass
    try:
        text = Path("/sys/devices/system/cpu/isolated").read_text().strip()
        isolated: set[int] = set()
        for part in filter(None, text.split(",")):
            lo, _, hi = part.partition("-")
            isolated.update(range(int(lo), int(hi or lo) + 1))
        others = set(range(os.cpu_count() or 1)) - isolated
        if isolated and others:
            os.sched_setaffinity(0, others)
    except (OSError, ValueError):
        pass


def _child_main() -> int:
    """The child: length-prefixed pickles on stdin (from :class:`McapProcess`, the parent only);
    ticks the flush while it waits; finishes the file at the end of the pipe."""
    import pickle
    import select
    import signal
    import sys

    # Ctrl-C reaches the whole foreground group, and a unit's stop may signal every process: the
    # writer ends at the end of its pipe, after the controller has handed over its last drain
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    _leave_the_loop_alone()
    # unbuffered: select() sees the pipe itself, and a buffered reader could hold read-ahead items
    # that select() would not report until the next write
    src = open(sys.stdin.fileno(), "rb", buffering=0, closefd=False)

    def read_exact(n: int) -> bytes | None:
        buf = b""
        while len(buf) < n:
            part = src.read(n - len(buf))
            if not part:
                return None
            buf += part
        return buf

    def read_item():
        head = read_exact(8)
        if head is None:
            return None
        data = read_exact(int.from_bytes(head, "little"))
        return None if data is None else pickle.loads(data)

    first = read_item()
    if first is None:
        return 0
    path, columns, geometry, kw = first
    log = McapLog(path, columns, geometry, **kw)
    try:
        while True:
            ready, _, _ = select.select([src], [], [], 0.5)
            if not ready:
                log.tick()
                continue
            item = read_item()
            if item is None:
                break           # the end of the pipe: close() or the parent's death
            if item[0] == "flush":
                log.flush()
                continue
            _, frames, events, block = item
            for f in frames:
                log.can_frame(*f)
            for rec in events:
                log.event(rec)
            if block is not None:
                log.rows(block)
            log.tick()
    finally:
        log.close()
    return 0


def mcap_process_for_run(run_dir: str | Path, columns: Sequence[str], robot_raw: dict[str, Any],
                         plant_raw: dict[str, Any] | None = None, **kw: Any) -> McapProcess:
    """``<run_dir>/run.mcap`` written by a child process (what the runner uses)."""
    return McapProcess(Path(run_dir) / "run.mcap", columns, fx.SceneGeometry.from_raw(robot_raw, plant_raw), **kw)


if __name__ == "__main__":
    raise SystemExit(_child_main())
