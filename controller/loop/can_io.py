"""The bus side of the controller's cycle: SYNC producer, TPDO cache, non-blocking RPDOs, heartbeat.

One python-can bus, one Notifier: canopen's :class:`canopen.Network` owns it (python-can >= 4.6
refuses a second Notifier on a bus). :class:`FrameListener` is one more listener on that Notifier;
it decodes every frame the controller cares about into preallocated per-drive caches (plain Python
lists, written by the notifier thread, read by the cycle thread; single writer per field):

- TPDO1 (``0x180 + id``): statusword, position counts, load-cell tension units, and the cycle stamp
  of its arrival (the TPDO age is ``current cycle - stamp``),
- heartbeat / boot-up (``0x700 + id``): NMT state and cycle stamp; boot-up times for the
  configuration phase,
- EMCY (``0x080 + id``): appended to a bounded deque that the supervision drains each cycle.

Frames are also counted per cycle (frames and worst-case bits, :mod:`protocol.busload`), and handed to
the recorder for ``can.log``; with ``receive_own_messages`` the controller's own frames come back
through the same path (a TX timestamp, python-can #2029), so the log holds both directions.

Sending never blocks the loop: every cyclic frame is a preallocated :class:`can.Message` whose data
is edited in place; a ``CanOperationError`` (ENOBUFS on a full socket queue) drops that frame and
counts it. Decoders never raise: frames of the wrong length are counted in ``bad_frames`` (and, for
TPDOs, per drive in ``tpdo_bad_length``); with :meth:`CanIO.set_plausibility`, a TPDO whose position
or tension jumps beyond what the drive and its rope can do in the cycles since the last accepted one
is rejected whole and counted in ``tpdo_rejected`` (the safety supervision faults a drive whose
TPDOs keep being rejected).
"""

from __future__ import annotations

import struct
import threading
from collections import deque
from typing import Any, Sequence

import can

from protocol import objects as obj
from protocol.busload import frame_bits
from protocol.pdo_layout import ROLE_POSITION, ROLE_STATUSWORD, ROLE_TENSION, struct_char

_TPDO = struct.Struct("<HiH")   # protocol.pdo.TPDO1_STRUCT: statusword, position, tension
_RPDO = struct.Struct("<Hi")    # protocol.pdo.RPDO1_STRUCT: controlword, target position
_EMCY = struct.Struct("<HB5s")  # protocol.pdo.EMCY_STRUCT

# Listener dispatch kinds.
_K_TPDO, _K_HB, _K_EMCY, _K_LC, _K_LCHB = 1, 2, 3, 4, 5


class FrameListener(can.Listener):
    """Decodes the drives' frames into the caches of a :class:`CanIO` (runs in the notifier thread of
    bus line ``line``; one listener per line, each the only writer of its line's nodes' caches)."""

    def __init__(self, io: "CanIO", line: int = 0) -> None:
        self.io = io
        self.line = line

    def on_message_received(self, msg: can.Message) -> None:  # noqa: C901 - one flat dispatch
        io = self.io
        line = self.line
        if io.recorder is not None:
            io.recorder.can_frame(msg)
        # Our own frames echoed back (receive_own_messages) are logged, not decoded. They are told by
        # COB-ID, not by msg.is_rx: python-can's socketcan sets is_rx from MSG_DONTROUTE, and on vcan
        # every frame is local, so is_rx is False for the drives' frames too (python-can #1274).
        if msg.arbitration_id in io.own_ids and not msg.is_extended_id:
            if msg.arbitration_id in io.sent_ids:
                io.echoes[line] += 1   # (one of the frames _send counted: drain_echoes waits for them)
            return
        io.rx_frames[line] += 1
        dlc = len(msg.data)
        io.rx_bits[line] += frame_bits(dlc if dlc <= 8 else 8, msg.is_extended_id)
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            return
        entry = io.dispatches[line].get(msg.arbitration_id)
        if entry is None:
            return
        kind, i = entry[0], entry[1]
        data = msg.data
        if kind == _K_TPDO:
            dec = entry[2]
            if dec is _DEFAULT:
                if len(data) != _TPDO.size:
                    io.bad_frames += 1
                    io.tpdo_bad_length[i] += 1
                    return
                sw, pos, ten = _TPDO.unpack_from(data)
                has_pos = has_ten = True
            else:
                if len(data) != dec.size:
                    io.bad_frames += 1
                    io.tpdo_bad_length[i] += 1
                    return
                sw = pos = ten = None
                for role, v in zip(dec.roles, dec.struct.unpack_from(data)):
                    if role == ROLE_STATUSWORD:
                        sw = v
                    elif role == ROLE_POSITION:
                        pos = v
                    elif role == ROLE_TENSION:
                        ten = v * dec.scale + dec.offset
                has_pos, has_ten = pos is not None, ten is not None
            # Plausibility (CanIO.set_plausibility): a position or tension that the drive and its rope
            # cannot reach from the last accepted TPDO in the periods since is rejected whole, and
            # counted; the caches keep the last accepted values.
            if io.check_tpdo:
                bad = False
                if has_pos and io.tpdo_accepted[i]:
                    age = io.cycle - io.tpdo_cycle[i]
                    if age < 1:
                        age = 1  # a second TPDO within one cycle: at most one period's motion
                    bad = abs(pos - io.position[i]) > io.max_step_counts * age + 2
                if not bad and has_ten and io.tension_seen[i]:
                    # (the tension's own age: in a TPDO of its own it may arrive in other cycles)
                    age = io.cycle - io.tension_cycle[i]
                    if age < 1:
                        age = 1
                    bad = ten - io.tension[i] > io.max_rise_units * age + io.rise_floor_units
                if bad:
                    io.tpdo_rejected[i] += 1
                    io.rejected_cycle[i] = io.cycle
                    return
            if has_pos:
                io.tpdo_accepted[i] += 1
                if sw is not None:
                    io.statusword[i] = sw
                io.position[i] = pos
                if io.tpdo_cycle[i] != io.cycle:
                    io.tpdo_cycle[i] = io.cycle
                    io.tpdo_count[i] += 1
            elif sw is not None:
                io.statusword[i] = sw
            if has_ten:
                io.tension[i] = ten
                io.tension_cycle[i] = io.cycle
                io.tension_seen[i] = True
            slot = entry[3]
            if io.slot_cycle[slot] != io.cycle:
                io.slot_cycle[slot] = io.cycle
                io.fresh_by_line[line] += 1
                if sum(io.fresh_by_line) >= io.n_slots:
                    io.all_fresh.set()
        elif kind == _K_LC:
            # A CiA 404 load cell's TPDO (cable i): its process value
            dec = entry[2]
            if len(data) != dec.size:
                io.bad_frames += 1
                io.lc_bad_length[i] += 1
                return
            ten = None
            for role, v in zip(dec.roles, dec.struct.unpack_from(data)):
                if role == ROLE_TENSION:
                    ten = v * dec.scale + dec.offset
            if ten is None:
                return
            if io.check_tpdo and io.lc_count[i]:
                age = io.cycle - io.tension_cycle[i]
                if age < 1:
                    age = 1
                if ten - io.tension[i] > io.max_rise_units * age + io.rise_floor_units:
                    io.tpdo_rejected[i] += 1
                    io.rejected_cycle[i] = io.cycle
                    return
            io.tension[i] = ten
            io.tension_seen[i] = True
            io.lc_count[i] += 1
            if io.tension_cycle[i] != io.cycle:
                io.tension_cycle[i] = io.cycle
            slot = entry[3]
            if io.slot_cycle[slot] != io.cycle:
                io.slot_cycle[slot] = io.cycle
                io.fresh_by_line[line] += 1
                if sum(io.fresh_by_line) >= io.n_slots:
                    io.all_fresh.set()
        elif kind == _K_HB or kind == _K_LCHB:
            if len(data) != 1:
                io.bad_frames += 1
                return
            state = data[0] & 0x7F
            if kind == _K_LCHB:
                if state == obj.NMT_STATE_BOOTUP:
                    io.lc_bootups[i] += 1
                    return
                io.lc_hb_state[i] = state
                io.lc_hb_cycle[i] = io.cycle
                io.lc_hb_count[i] += 1
                return
            if state == obj.NMT_STATE_BOOTUP:
                io.bootups[i] += 1  # a boot-up is not a heartbeat: monitoring starts at the first one
                return
            io.hb_state[i] = state
            io.hb_cycle[i] = io.cycle
            io.hb_count[i] += 1
        elif kind == _K_EMCY:
            if len(data) != _EMCY.size:
                io.bad_frames += 1
                return
            code, register, _ = _EMCY.unpack_from(data)
            io.emcy.append((i, code, register, io.cycle))


class _Decoder:
    """A TPDO's layout as the listener unpacks it: struct, the role of each field, the tension's scale."""

    def __init__(self, layout: Any, entries: Sequence[Any], res_N: float) -> None:
        lc = layout.load_cell
        roles, fmt = [], "<"
        for e in entries:
            role = layout.role(e)
            if role == ROLE_TENSION or (lc.source == "node" and (e.index, e.subindex) == (lc.index, lc.subindex)):
                role = ROLE_TENSION
                fmt += struct_char(e.bits, lc.signed)
            else:
                fmt += struct_char(e.bits, role == ROLE_POSITION)
            roles.append(role)
        self.struct = struct.Struct(fmt)
        self.size = self.struct.size
        self.roles = tuple(roles)
        # tension in units of load_cell.resolution_N (what the cycle reads)
        self.scale = lc.scale_N / res_N
        self.offset = lc.offset_N / res_N


_DEFAULT = None  # the decoder of today's TPDO1 layout: the struct fast path


class CanIO:
    """Caches and cyclic frames of ``n`` drives (node ids in the robot's cable order) on one or more
    bus lines.

    ``bus``: one python-can bus, or a list of them (one per bus line, ``[[bus.line]]``), with
    ``layouts`` (:func:`protocol.pdo_layout.drive_layout` per cable) saying which line each drive is on,
    how its TPDOs are laid out and where its load cell is read. Without ``layouts``: one bus, today's
    layout (protocol/pdo.py). The SYNC, the heartbeat and the RPDOs of a cycle go out on every line;
    the TPDOs of all lines fill one set of caches (each drive's fields written by its line's listener).
    """

    def __init__(self, bus: Any, node_ids: Sequence[int], master_node_id: int,
                 recorder: Any = None, emcy_capacity: int = 256, layouts: Sequence[Any] | None = None,
                 res_N: float = 1.0) -> None:
        self.buses = list(bus) if isinstance(bus, (list, tuple)) else [bus]
        self.bus = self.buses[0]
        self.n_lines = len(self.buses)
        self.node_ids = list(node_ids)
        self.n = n = len(self.node_ids)
        self.master_node_id = int(master_node_id)
        self.recorder = recorder
        self.layouts = list(layouts) if layouts is not None else None
        self.line_of = [lay.line for lay in self.layouts] if self.layouts else [0] * n
        if any(not 0 <= l < self.n_lines for l in self.line_of):
            raise ValueError(f"a drive is on bus line {max(self.line_of)} but {self.n_lines} bus(es) were given")
        self.dispatches: list[dict[int, tuple]] = [{} for _ in self.buses]
        #: cable i's CiA 404 load-cell node id (None: the load cell is an object of the drive)
        self.lc_node = [None] * n
        #: True when cable i's tension arrives in a frame of its own (a load-cell node, or a drive TPDO
        #: without the position): supervised on its own (supervision.py)
        self.tension_separate = [False] * n
        self.n_slots = 0
        for i, nid in enumerate(self.node_ids):
            d = self.dispatches[self.line_of[i]]
            lay = self.layouts[i] if self.layouts else None
            if lay is None or _is_default(lay, res_N):
                d[obj.COB_TPDO1 + nid] = (_K_TPDO, i, _DEFAULT, self.n_slots)
                self.n_slots += 1
            else:
                for p in lay.tpdos:
                    dec = _Decoder(lay, p.entries, res_N)
                    if not any(r in (ROLE_POSITION, ROLE_TENSION, ROLE_STATUSWORD) for r in dec.roles):
                        continue
                    if ROLE_TENSION in dec.roles and ROLE_POSITION not in dec.roles:
                        self.tension_separate[i] = True
                    d[0x180 + 0x100 * (p.number - 1) + nid] = (_K_TPDO, i, dec, self.n_slots)
                    self.n_slots += 1
                lc = lay.load_cell
                if lc.source == "node":
                    self.lc_node[i] = lc.node_id
                    self.tension_separate[i] = True
                    from protocol.pdo_layout import MapEntry
                    dec = _Decoder(lay, [MapEntry(lc.index, lc.subindex, lc.bits)], res_N)
                    d[obj.COB_TPDO1 + lc.node_id] = (_K_LC, i, dec, self.n_slots)
                    d[obj.COB_HEARTBEAT + lc.node_id] = (_K_LCHB, i)
                    self.n_slots += 1
            d[obj.COB_HEARTBEAT + nid] = (_K_HB, i)
            d[obj.COB_EMCY + nid] = (_K_EMCY, i)
        self.dispatch = self.dispatches[0]
        # COB-IDs this master transmits: SYNC, NMT, its heartbeat, each drive's RPDO1 and SDO request.
        lc_ids = [x for x in self.lc_node if x is not None]
        self.own_ids: frozenset[int] = frozenset(
            [obj.COB_SYNC, obj.COB_NMT, obj.COB_HEARTBEAT + self.master_node_id]
            + [obj.COB_RPDO1 + nid for nid in self.node_ids] + [0x600 + nid for nid in self.node_ids + lc_ids])
        # ... of which those sent through _send (counted in sent; the SDO requests go through canopen)
        self.sent_ids: frozenset[int] = frozenset(x for x in self.own_ids if not 0x600 <= x < 0x680)
        # caches (notifier threads write, cycle thread reads)
        self.cycle = -1
        self.statusword = [0] * n
        self.position = [0] * n
        self.tension = [0] * n
        self.tpdo_cycle = [-(10**9)] * n
        self.tension_cycle = [-(10**9)] * n
        self.tension_seen = [False] * n
        self.slot_cycle = [-(10**9)] * self.n_slots
        self.tpdo_count = [0] * n
        self.hb_state = [-1] * n
        self.hb_cycle = [-(10**9)] * n
        self.hb_count = [0] * n
        self.bootups = [0] * n
        # the CiA 404 load-cell nodes (per cable; unused where the load cell is in the drive)
        self.lc_count = [0] * n
        self.lc_bad_length = [0] * n
        self.lc_hb_state = [-1] * n
        self.lc_hb_cycle = [-(10**9)] * n
        self.lc_hb_count = [0] * n
        self.lc_bootups = [0] * n
        self.emcy: deque[tuple[int, int, int, int]] = deque(maxlen=emcy_capacity)
        self.fresh_by_line = [0] * self.n_lines
        self.all_fresh = threading.Event()
        self.bad_frames = 0
        # TPDO plausibility (off until set_plausibility): per drive, frames of the wrong length,
        # frames rejected as physically impossible, frames accepted, cycle of the last rejection
        self.check_tpdo = False
        self.max_step_counts = 0.0
        self.max_rise_units = 0.0
        self.rise_floor_units = 0.0
        self.tpdo_bad_length = [0] * n
        self.tpdo_rejected = [0] * n
        self.tpdo_accepted = [0] * n
        self.rejected_cycle = [-(10**9)] * n
        # counters of the current cycle (reset by begin_cycle), per line
        self.rx_frames = [0] * self.n_lines
        self.rx_bits = [0] * self.n_lines
        self.tx_frames = [0] * self.n_lines
        self.sent = [0] * self.n_lines     # frames sent by _send in all (tx_frames counts per cycle)
        self.echoes = [0] * self.n_lines   # ... and seen back (receive_own_messages)
        self.tx_bits = [0] * self.n_lines
        self.tx_drops = 0
        self.syncs_sent = 0
        # per line over the cycles since reset_line_stats(): the sum and the largest of a cycle's bits
        self.line_bits_sum = [0] * self.n_lines
        self.line_bits_max = [0] * self.n_lines
        self.line_cycles = 0
        self._line_stats = False
        # preallocated cyclic frames (per line: SYNC, heartbeat; per drive: its RPDO1)
        self._sync = [can.Message(arbitration_id=obj.COB_SYNC, data=b"", is_extended_id=False) for _ in self.buses]
        self._rpdo = [can.Message(arbitration_id=obj.COB_RPDO1 + nid, data=bytearray(_RPDO.size),
                                  is_extended_id=False) for nid in self.node_ids]
        self._hb = [can.Message(arbitration_id=obj.COB_HEARTBEAT + self.master_node_id,
                                data=bytearray([obj.NMT_STATE_OPERATIONAL]), is_extended_id=False)
                    for _ in self.buses]
        self._bits_sync = frame_bits(0)
        self._bits_rpdo = frame_bits(_RPDO.size)
        self._bits_hb = frame_bits(1)
        self.listeners = [FrameListener(self, k) for k in range(self.n_lines)]
        self.listener = self.listeners[0]

    # per-cycle counters, summed over the lines (the per-line ones: rx_frames, tx_bits, ...)
    @property
    def frames_rx(self) -> int:
        return sum(self.rx_frames)

    @property
    def bits_rx(self) -> int:
        return sum(self.rx_bits)

    @property
    def frames_tx(self) -> int:
        return sum(self.tx_frames)

    @property
    def bits_tx(self) -> int:
        return sum(self.tx_bits)

    @property
    def fresh(self) -> int:
        """TPDOs (drives' and load cells') of this cycle that have arrived, all lines."""
        return sum(self.fresh_by_line)

    def line_bits(self, line: int) -> int:
        """Bits of this cycle on bus line ``line`` (received and sent)."""
        return self.rx_bits[line] + self.tx_bits[line]

    def set_plausibility(self, max_step_counts: float, max_rise_units: float, rise_floor_units: float = 0.0) -> None:
        """Reject TPDOs whose position moved more than ``max_step_counts`` per cycle since the last
        accepted one (the drive's speed limit, with a margin), or whose tension rose by more than
        ``max_rise_units`` per cycle plus ``rise_floor_units`` (a rope cannot be stretched faster).
        Falls of the tension are never rejected: a broken rope is a fall."""
        self.max_step_counts = float(max_step_counts)
        self.max_rise_units = float(max_rise_units)
        self.rise_floor_units = float(rise_floor_units)
        self.check_tpdo = True

    # ---- cycle ---------------------------------------------------------------------------------
    def begin_cycle(self, cycle: int) -> None:
        """Stamp the cycle for the listeners and reset this cycle's counters (before SYNC)."""
        if self._line_stats:
            # the cycle that ends now: its bits on each line (the frames of a cycle arrive before the next SYNC)
            for k in range(self.n_lines):
                b = self.rx_bits[k] + self.tx_bits[k]
                self.line_bits_sum[k] += b
                if b > self.line_bits_max[k]:
                    self.line_bits_max[k] = b
            self.line_cycles += 1
        for k in range(self.n_lines):
            self.rx_frames[k] = self.rx_bits[k] = self.tx_frames[k] = self.tx_bits[k] = 0
            self.fresh_by_line[k] = 0
        self.all_fresh.clear()
        self.cycle = cycle

    def reset_line_stats(self) -> None:
        """Start counting each line's bits per cycle from the next cycle on (the cyclic phase)."""
        self.line_bits_sum = [0] * self.n_lines
        self.line_bits_max = [0] * self.n_lines
        self.line_cycles = 0
        self._line_stats = True

    def line_loads(self, rate_hz: float, bitrates: Sequence[int]) -> list[dict[str, float]]:
        """Each line's measured load (worst-case stuffed bits of the frames seen, as a share of its
        bitrate): mean over the cycles counted and the cycle with the most bits."""
        out = []
        for k in range(self.n_lines):
            c = max(1, self.line_cycles - 1)   # the first counted cycle holds the frames of the one before
            out.append({"load_mean": self.line_bits_sum[k] / c * rate_hz / bitrates[k],
                        "load_max": self.line_bits_max[k] * rate_hz / bitrates[k],
                        "bits_per_cycle_max": self.line_bits_max[k]})
        return out

    def _send(self, msg: can.Message, bits: int, line: int = 0) -> bool:
        try:
            self.buses[line].send(msg, timeout=0.0)
        except (can.CanOperationError, OSError):
            self.tx_drops += 1  # never block or raise in the loop: this frame is lost, counted
            return False
        self.tx_frames[line] += 1
        self.sent[line] += 1
        self.tx_bits[line] += bits
        return True

    def drain_echoes(self, timeout_s: float = 0.2) -> bool:
        """After the loop (not on the cycle path): wait, bounded, until the notifier threads have seen
        back every frame this master sent (``receive_own_messages``), so that can.log holds the last
        cycle's frames too before the buses are shut down. True when every line is drained; a line that
        echoes nothing (no ``receive_own_messages``) is not waited for."""
        import time

        deadline = time.monotonic() + timeout_s
        while True:
            left = [k for k in range(self.n_lines) if self.echoes[k] and self.echoes[k] < self.sent[k]]
            if not left:
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.001)

    def send_sync(self) -> bool:
        """SYNC on every line (the same cycle); True when every one went out."""
        ok = True
        for k in range(self.n_lines):
            ok = self._send(self._sync[k], self._bits_sync, k) and ok
        self.syncs_sent += ok
        return ok

    def wait_tpdos(self, timeout_s: float) -> bool:
        """Wait (bounded) until every TPDO of this cycle (drives', load cells') is in; True if all arrived."""
        return self.all_fresh.wait(timeout_s)

    def send_rpdos(self, controlwords: Sequence[int], targets: Sequence[int]) -> int:
        """One RPDO1 per drive (controlword, target counts) on its line; returns the number actually sent."""
        sent = 0
        line_of = self.line_of
        for i, msg in enumerate(self._rpdo):
            _RPDO.pack_into(msg.data, 0, controlwords[i] & 0xFFFF, targets[i])
            sent += self._send(msg, self._bits_rpdo, line_of[i])
        return sent

    def send_heartbeat(self) -> bool:
        """The master's heartbeat (``0x700 + master id``, state OPERATIONAL) on every line, consumed by
        the drives (0x1016)."""
        ok = True
        for k in range(self.n_lines):
            ok = self._send(self._hb[k], self._bits_hb, k) and ok
        return ok

    def send_nmt(self, command: int, node_id: int = 0) -> bool:
        """An NMT command on every line (node 0: all nodes)."""
        msg = can.Message(arbitration_id=obj.COB_NMT, data=bytes((command, node_id)), is_extended_id=False)
        ok = True
        for k in range(self.n_lines):
            ok = self._send(msg, frame_bits(2), k) and ok
        return ok

    def rebase_cycles(self, shift: int) -> None:
        """Move every cycle stamp by ``shift`` cycles (the pre-cyclic phase's SYNCs renumbered so that
        the cyclic phase starts at 0): the drives' TPDO and heartbeat stamps, the load cells' tension
        and heartbeat stamps, the TPDO slots'."""
        for stamps in (self.tpdo_cycle, self.hb_cycle, self.tension_cycle, self.lc_hb_cycle, self.slot_cycle):
            for i in range(len(stamps)):
                stamps[i] += shift
        self.cycle += shift

    # ---- supervision helpers ---------------------------------------------------------------------
    def tpdo_age(self, i: int) -> int:
        """Cycles since drive i's last TPDO (0 = it arrived in this cycle)."""
        return self.cycle - self.tpdo_cycle[i]

    def hb_age(self, i: int) -> int:
        """Cycles since drive i's last heartbeat."""
        return self.cycle - self.hb_cycle[i]

    def hb_age_ms(self, i: int, period_s: float) -> float:
        """Age of drive i's last heartbeat on the loop's time, ms.

        The loop's time is its phase grid (skipped periods included), so paced it follows the wall
        clock, and in lockstep it is the emulated time the drives' heartbeat producers keep.
        """
        return (self.cycle - self.hb_cycle[i]) * period_s * 1000.0

    @property
    def bits(self) -> int:
        return self.bits_rx + self.bits_tx


def _is_default(layout: Any, res_N: float) -> bool:
    """True for today's layout (TPDO1 = 0x6041/16 + 0x6064/32 + 0x2100/16 in units of resolution_N):
    decoded with the fixed struct."""
    from protocol import pdo

    t = layout.tpdos
    lc = layout.load_cell
    return (len(t) == 1 and t[0].number == 1 and tuple(e.value for e in t[0].entries) == pdo.TPDO1_MAPPING_ENTRIES
            and lc.source == "drive" and not lc.signed and lc.offset_N == 0.0 and lc.scale_N == res_N)
