"""CAN traffic of a run: bus load per cycle from the frames actually logged, TPDO age, lost frames.

Bus load (can-protocol.md, section 4) is the bits the frames of one period put on the wire over the
bits the configured bitrate carries in that period. It is computed (once per run folder) with
:mod:`protocol.busload`: with the stuff bits of each frame's real content (``frame_bits_exact``) and
with worst-case stuffing (``frame_bits``). Periods are cut at the SYNC frames (COB-ID 0x080) the
controller sends at each cycle start; a log without SYNC is cut into periods from its first frame.
vcan and the virtual bus deliver frames without arbitration, so this arithmetic is what tells
whether the same traffic fits a real bus.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from protocol.busload import frame_bits

from .budget import period_us, stats, Stats
from .load import RunData

SYNC_ID = 0x080
TPDO1_BASE = 0x180
RPDO1_BASE = 0x200


def bitrate(data: RunData) -> tuple[float, str]:
    """(bit/s, where it came from): run.json ``bitrate_bit_s``, else the robot's ``bus.bitrate_bit_s``."""
    b = data.number("bitrate_bit_s")
    if math.isfinite(b) and b > 0:
        return b, "run.json bitrate_bit_s"
    robot = data.run.get("robot")
    if isinstance(robot, dict):
        bus = robot.get("bus")
        if isinstance(bus, dict) and isinstance(bus.get("bitrate_bit_s"), (int, float)):
            return float(bus["bitrate_bit_s"]), "robot bus.bitrate_bit_s"
    return 1_000_000.0, "not recorded; 1 Mbit/s assumed"


def node_ids(data: RunData) -> list[int]:
    """CANopen node ids of the drives in cable order (robot description), else 1..n."""
    robot = data.run.get("robot")
    if isinstance(robot, dict):
        winches = robot.get("winch", robot.get("winches"))
        if isinstance(winches, list):
            ids = [w.get("node_id") for w in winches if isinstance(w, dict)]
            if ids and all(isinstance(i, int) for i in ids):
                return ids
    return list(range(1, data.n_cables + 1))


@dataclass
class BusLoad:
    period_us: float
    bitrate_bit_s: float
    bitrate_source: str
    frames: int
    periods: int                    # periods the log was cut into
    cut_at_sync: bool
    t_s: np.ndarray                 # start of each period, s from the first frame
    bits_exact: np.ndarray          # bits per period, exact stuffing
    bits_worst: np.ndarray          # bits per period, worst-case stuffing
    load_exact: np.ndarray          # share of the bus per period (0..1, may exceed 1)
    load_worst: np.ndarray
    mean_load_exact: float          # all bits of the log over the log's span
    recorded_load: np.ndarray       # from cycles.csv bus_bits (the loop's own count), per cycle
    by_service: dict[str, int] = field(default_factory=dict)  # frames per CANopen service


def _service(can_id: int, extended: bool) -> str:
    if extended:
        return "extended"
    fn = can_id & 0x780
    return {0x000: "NMT", 0x080: "SYNC" if can_id == SYNC_ID else "EMCY", 0x100: "TIME",
            0x180: "TPDO1", 0x280: "TPDO2", 0x380: "TPDO3", 0x480: "TPDO4",
            0x200: "RPDO1", 0x300: "RPDO2", 0x400: "RPDO3", 0x500: "RPDO4",
            0x580: "SDO tx", 0x600: "SDO rx", 0x700: "heartbeat"}.get(fn, "other")


def period_edges(data: RunData) -> tuple[np.ndarray, bool]:
    """Start times of the periods of can.log: its SYNC frames, else a grid of the period."""
    fr = data.frames
    if fr is None or len(fr) == 0:
        return np.zeros(0), False
    sync = fr.t_s[(fr.can_id == SYNC_ID) & ~fr.extended]
    if sync.size >= 2:
        return sync, True
    p = period_us(data)
    if not math.isfinite(p) or p <= 0:
        return np.zeros(0), False
    n = int(math.floor((fr.t_s[-1] - fr.t_s[0]) / (p * 1e-6))) + 1
    return fr.t_s[0] + np.arange(n) * p * 1e-6, False


def _bits_msb(values: np.ndarray, width: int) -> np.ndarray:
    """(n, width) bits of ``values``, most significant first (the order CAN sends them)."""
    shifts = np.arange(width - 1, -1, -1, dtype=np.int64)
    return ((values.astype(np.int64)[:, None] >> shifts) & 1).astype(np.int8)


def exact_bits_batch(can_id: np.ndarray, payload: np.ndarray, extended: bool) -> np.ndarray:
    """:func:`protocol.busload.frame_bits_exact` of n frames of one length and id format at once.

    ``payload``: (n, dlc) uint8. The same bit stream (SOF .. CRC, CRC-15 over it) and the same stuff
    rule, column by column over all frames: a 30 s run's 27,000 frames take milliseconds instead of
    the second the per-frame Python loop took.
    """
    n, dlc = payload.shape
    ids = can_id.astype(np.int64)
    cols = [np.zeros((n, 1), dtype=np.int8)]  # SOF
    if extended:
        cols += [_bits_msb((ids >> 18) & 0x7FF, 11), np.ones((n, 2), dtype=np.int8),  # SRR, IDE
                 _bits_msb(ids & 0x3FFFF, 18), np.zeros((n, 3), dtype=np.int8)]      # RTR, r1, r0
    else:
        cols += [_bits_msb(ids & 0x7FF, 11), np.zeros((n, 3), dtype=np.int8)]        # RTR, IDE, r0
    cols.append(_bits_msb(np.full(n, dlc), 4))
    if dlc:
        cols.append(np.unpackbits(payload.astype(np.uint8), axis=1).astype(np.int8))
    bits = np.concatenate(cols, axis=1)
    crc = np.zeros(n, dtype=np.int64)
    for j in range(bits.shape[1]):
        nxt = bits[:, j] ^ ((crc >> 14) & 1)
        crc = ((crc << 1) & 0x7FFF) ^ (nxt * 0x4599)
    bits = np.concatenate([bits, _bits_msb(crc, 15)], axis=1)
    stuff = np.zeros(n, dtype=np.int64)
    last = np.full(n, -1, dtype=np.int8)
    run = np.zeros(n, dtype=np.int64)
    for j in range(bits.shape[1]):
        b = bits[:, j]
        same = b == last
        hit = same & (run == 4)   # the fifth equal bit: a stuff bit of the opposite level follows
        stuff += hit
        run = np.where(same & ~hit, run + 1, 1)
        last = np.where(hit, 1 - b, b).astype(np.int8)
    # + CRC delimiter, ACK slot, ACK delimiter, 7 EOF, 3 interframe space
    return (bits.shape[1] + stuff + 1 + 2 + 7 + 3).astype(float)


def exact_bits(fr: Any) -> np.ndarray:
    """Bits on the wire of each frame of ``fr`` with its real stuff bits (as ``frame_bits_exact``),
    computed in batches of frames with the same length and id format."""
    out = np.empty(len(fr), dtype=float)
    lengths = np.fromiter((len(d) for d in fr.data), dtype=np.int64, count=len(fr))
    ext = np.asarray(fr.extended, dtype=bool)
    for dlc in np.unique(lengths):
        for e in (False, True):
            idx = np.flatnonzero((lengths == dlc) & (ext == e))
            if idx.size == 0:
                continue
            if dlc > 8:
                raise ValueError(f"dlc {dlc} outside 0..8")
            payload = np.frombuffer(b"".join(fr.data[i] for i in idx), dtype=np.uint8).reshape(idx.size, int(dlc))
            out[idx] = exact_bits_batch(fr.can_id[idx], payload, e)
    return out


def bus_load(data: RunData) -> BusLoad | None:
    """Bus load per period from can.log; None when there is no can.log with frames.

    Computed once per RunData (the CAN section, its figure and the JSON summary share it).
    """
    if "bus_load" not in data.derived:
        data.derived["bus_load"] = _bus_load(data)
    return data.derived["bus_load"]


def _bus_load(data: RunData) -> BusLoad | None:
    fr = data.frames
    p = period_us(data)
    rate, source = bitrate(data)
    bits_col = data.col("bus_bits")
    recorded = bits_col / (p * 1e-6 * rate) if math.isfinite(p) else np.full(data.n_cycles, np.nan)
    if fr is None or len(fr) == 0 or not math.isfinite(p):
        return None
    exact = exact_bits(fr)
    worst = np.fromiter((frame_bits(len(d), bool(e)) for d, e in zip(fr.data, fr.extended)),
                        dtype=float, count=len(fr))
    edges, at_sync = period_edges(data)
    # Frames before the first SYNC (configuration phase) fall outside the cyclic periods.
    k = np.searchsorted(edges, fr.t_s, side="right") - 1
    inside = k >= 0
    n = len(edges)
    bits_e = np.bincount(k[inside], weights=exact[inside], minlength=n)[:n]
    bits_w = np.bincount(k[inside], weights=worst[inside], minlength=n)[:n]
    if at_sync and n:
        # the last SYNC's period ends with the log, usually short of a full period: drop it
        bits_e, bits_w, edges = bits_e[:-1], bits_w[:-1], edges[:-1]
    per_period_bits = p * 1e-6 * rate
    span = float(fr.t_s[-1] - fr.t_s[0])
    mean_exact = float(exact.sum() / (span * rate)) if span > 0 else math.nan
    services: dict[str, int] = {}
    for i, e in zip(fr.can_id, fr.extended):
        s = _service(int(i), bool(e))
        services[s] = services.get(s, 0) + 1
    return BusLoad(p, rate, source, len(fr), len(edges), at_sync, edges - fr.t_s[0], bits_e, bits_w,
                   bits_e / per_period_bits, bits_w / per_period_bits, mean_exact, recorded, services)


@dataclass
class DriveTraffic:
    """One drive's PDO traffic: TPDO age (cycles.csv) and PDOs missing from can.log."""

    cable: int
    node_id: int
    tpdo_age: Stats | None          # cycles since the last TPDO, per cycle (0 = it arrived in this cycle)
    stale_cycles: int               # cycles whose TPDO age was above 0 (no fresh feedback that cycle)
    tpdos_logged: int
    tpdo_periods_missing: int       # SYNC periods (while the drive was sending) without its TPDO
    rpdos_logged: int
    rpdo_periods_missing: int       # SYNC periods (while the controller was sending) without its RPDO
    tpdos_lost: int = 0             # TPDOs fewer than SYNC periods in that span (never sent / lost)
    rpdos_lost: int = 0


def _missing_periods(edges: np.ndarray, times: np.ndarray) -> tuple[int, int]:
    """(periods, frames short) of a once-per-period series between its first and last frame.

    periods: SYNC periods that hold none of its frames; frames short: how many fewer frames than
    periods that span holds, i.e. frames that never came. A frame that arrives after the next SYNC
    (a late answer) empties one period and doubles the next: it counts in the first, not the second.
    """
    if times.size == 0 or edges.size < 2:
        return 0, 0
    k = np.searchsorted(edges, times, side="right") - 1
    k = k[k >= 0]
    if k.size == 0:
        return 0, 0
    span = np.arange(k.min(), k.max() + 1)
    return int(np.setdiff1d(span, k).size), max(0, int(span.size - k.size))


def drive_traffic(data: RunData) -> list[DriveTraffic]:
    """Per drive, in cable order; computed once per RunData."""
    if "drive_traffic" not in data.derived:
        data.derived["drive_traffic"] = _drive_traffic(data)
    return data.derived["drive_traffic"]


def _drive_traffic(data: RunData) -> list[DriveTraffic]:
    fr = data.frames
    edges, at_sync = period_edges(data)
    out: list[DriveTraffic] = []
    for cable, node in enumerate(node_ids(data), start=1):
        age = data.col(f"tpdo_age_{cable}")
        st = stats(age)
        stale = int(np.sum(age[np.isfinite(age)] > 0))
        if fr is not None and len(fr):
            std = ~fr.extended
            t_tpdo = fr.t_s[std & (fr.can_id == TPDO1_BASE + node)]
            t_rpdo = fr.t_s[std & (fr.can_id == RPDO1_BASE + node)]
        else:
            t_tpdo = t_rpdo = np.zeros(0)
        miss_t, lost_t = _missing_periods(edges, t_tpdo) if at_sync else (0, 0)
        miss_r, lost_r = _missing_periods(edges, t_rpdo) if at_sync else (0, 0)
        out.append(DriveTraffic(cable, node, st, stale, int(t_tpdo.size), miss_t, int(t_rpdo.size), miss_r,
                                lost_t, lost_r))
    return out


@dataclass
class FrameCounts:
    """Frames the loop counted (cycles.csv) against the frames in can.log."""

    loop_tx: int | None
    loop_rx: int | None
    log_tx: int
    log_rx: int
    log_has_direction: bool


def frame_counts(data: RunData) -> FrameCounts:
    tx, rx = data.col("frames_tx"), data.col("frames_rx")
    loop_tx = int(np.nansum(tx)) if data.has("frames_tx") else None
    loop_rx = int(np.nansum(rx)) if data.has("frames_rx") else None
    fr = data.frames
    if fr is None or len(fr) == 0:
        return FrameCounts(loop_tx, loop_rx, 0, 0, False)
    n_rx = int(fr.rx.sum())
    return FrameCounts(loop_tx, loop_rx, len(fr) - n_rx, n_rx, bool((~fr.rx).any()))


def summary_dict(data: RunData) -> dict[str, Any]:
    bl = bus_load(data)
    drives = drive_traffic(data)
    out: dict[str, Any] = {"bus_load": None, "drives": []}
    if bl is not None:
        se, sw = stats(bl.load_exact * 100), stats(bl.load_worst * 100)
        out["bus_load"] = {
            "bitrate_bit_s": bl.bitrate_bit_s, "frames": bl.frames, "periods": bl.periods,
            "percent_exact": se.to_dict() if se else None, "percent_worst": sw.to_dict() if sw else None,
            # over can.log's wall-clock span: meaningless in lockstep (the log runs faster than the run)
            "mean_percent_exact": bl.mean_load_exact * 100 if data.paced is not False else None,
        }
    for d in drives:
        out["drives"].append({"cable": d.cable, "node_id": d.node_id,
                              "tpdo_age_max": d.tpdo_age.max if d.tpdo_age else None,
                              "stale_cycles": d.stale_cycles, "tpdo_periods_missing": d.tpdo_periods_missing,
                              "rpdo_periods_missing": d.rpdo_periods_missing, "tpdos_lost": d.tpdos_lost,
                              "rpdos_lost": d.rpdos_lost})
    return out
