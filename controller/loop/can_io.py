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

_TPDO = struct.Struct("<HiH")   # protocol.pdo.TPDO1_STRUCT: statusword, position, tension
_RPDO = struct.Struct("<Hi")    # protocol.pdo.RPDO1_STRUCT: controlword, target position
_EMCY = struct.Struct("<HB5s")  # protocol.pdo.EMCY_STRUCT

# Listener dispatch kinds.
_K_TPDO, _K_HB, _K_EMCY = 1, 2, 3


class FrameListener(can.Listener):
    """Decodes the drives' frames into the caches of a :class:`CanIO` (runs in the notifier thread)."""

    def __init__(self, io: "CanIO") -> None:
        self.io = io

    def on_message_received(self, msg: can.Message) -> None:  # noqa: C901 - one flat dispatch
        io = self.io
        if io.recorder is not None:
            io.recorder.can_frame(msg)
        # Our own frames echoed back (receive_own_messages) are logged, not decoded. They are told by
        # COB-ID, not by msg.is_rx: python-can's socketcan sets is_rx from MSG_DONTROUTE, and on vcan
        # every frame is local, so is_rx is False for the drives' frames too (python-can #1274).
        if msg.arbitration_id in io.own_ids and not msg.is_extended_id:
            return
        io.frames_rx += 1
        dlc = len(msg.data)
        io.bits_rx += frame_bits(dlc if dlc <= 8 else 8, msg.is_extended_id)
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            return
        entry = io.dispatch.get(msg.arbitration_id)
        if entry is None:
            return
        kind, i = entry
        data = msg.data
        if kind == _K_TPDO:
            if len(data) != _TPDO.size:
                io.bad_frames += 1
                io.tpdo_bad_length[i] += 1
                return
            sw, pos, ten = _TPDO.unpack_from(data)
            # Plausibility (CanIO.set_plausibility): a position or tension that the drive and its rope
            # cannot reach from the last accepted TPDO in the periods since is rejected whole, and
            # counted; the caches keep the last accepted values.
            if io.check_tpdo and io.tpdo_accepted[i]:
                age = io.cycle - io.tpdo_cycle[i]
                if age < 1:
                    age = 1  # a second TPDO within one cycle: at most one period's motion
                if (abs(pos - io.position[i]) > io.max_step_counts * age + 2
                        or ten - io.tension[i] > io.max_rise_units * age + io.rise_floor_units):
                    io.tpdo_rejected[i] += 1
                    io.rejected_cycle[i] = io.cycle
                    return
            io.tpdo_accepted[i] += 1
            io.statusword[i] = sw
            io.position[i] = pos
            io.tension[i] = ten
            if io.tpdo_cycle[i] != io.cycle:
                io.tpdo_cycle[i] = io.cycle
                io.tpdo_count[i] += 1
                io.fresh += 1
                if io.fresh >= io.n:
                    io.all_fresh.set()
        elif kind == _K_HB:
            if len(data) != 1:
                io.bad_frames += 1
                return
            state = data[0] & 0x7F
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


class CanIO:
    """Caches and cyclic frames of one bus with ``n`` drives (node ids in the robot's cable order)."""

    def __init__(self, bus: can.BusABC, node_ids: Sequence[int], master_node_id: int,
                 recorder: Any = None, emcy_capacity: int = 256) -> None:
        self.bus = bus
        self.node_ids = list(node_ids)
        self.n = n = len(self.node_ids)
        self.master_node_id = int(master_node_id)
        self.recorder = recorder
        self.dispatch: dict[int, tuple[int, int]] = {}
        for i, nid in enumerate(self.node_ids):
            self.dispatch[obj.COB_TPDO1 + nid] = (_K_TPDO, i)
            self.dispatch[obj.COB_HEARTBEAT + nid] = (_K_HB, i)
            self.dispatch[obj.COB_EMCY + nid] = (_K_EMCY, i)
        # COB-IDs this master transmits: SYNC, NMT, its heartbeat, each drive's RPDO1 and SDO request.
        self.own_ids: frozenset[int] = frozenset(
            [obj.COB_SYNC, obj.COB_NMT, obj.COB_HEARTBEAT + self.master_node_id]
            + [obj.COB_RPDO1 + nid for nid in self.node_ids] + [0x600 + nid for nid in self.node_ids])
        # caches (notifier thread writes, cycle thread reads)
        self.cycle = -1
        self.statusword = [0] * n
        self.position = [0] * n
        self.tension = [0] * n
        self.tpdo_cycle = [-(10**9)] * n
        self.tpdo_count = [0] * n
        self.hb_state = [-1] * n
        self.hb_cycle = [-(10**9)] * n
        self.hb_count = [0] * n
        self.bootups = [0] * n
        self.emcy: deque[tuple[int, int, int, int]] = deque(maxlen=emcy_capacity)
        self.fresh = 0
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
        # counters of the current cycle (reset by begin_cycle)
        self.frames_rx = 0
        self.bits_rx = 0
        self.frames_tx = 0
        self.bits_tx = 0
        self.tx_drops = 0
        self.syncs_sent = 0
        # preallocated cyclic frames
        self._sync = can.Message(arbitration_id=obj.COB_SYNC, data=b"", is_extended_id=False)
        self._rpdo = [can.Message(arbitration_id=obj.COB_RPDO1 + nid, data=bytearray(_RPDO.size),
                                  is_extended_id=False) for nid in self.node_ids]
        self._hb = can.Message(arbitration_id=obj.COB_HEARTBEAT + self.master_node_id,
                               data=bytearray([obj.NMT_STATE_OPERATIONAL]), is_extended_id=False)
        self._bits_sync = frame_bits(0)
        self._bits_rpdo = frame_bits(_RPDO.size)
        self._bits_hb = frame_bits(1)
        self.listener = FrameListener(self)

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
        """Stamp the cycle for the listener and reset this cycle's counters (before SYNC)."""
        self.frames_rx = self.bits_rx = self.frames_tx = self.bits_tx = 0
        self.fresh = 0
        self.all_fresh.clear()
        self.cycle = cycle

    def _send(self, msg: can.Message, bits: int) -> bool:
        try:
            self.bus.send(msg, timeout=0.0)
        except (can.CanOperationError, OSError):
            self.tx_drops += 1  # never block or raise in the loop: this frame is lost, counted
            return False
        self.frames_tx += 1
        self.bits_tx += bits
        return True

    def send_sync(self) -> bool:
        ok = self._send(self._sync, self._bits_sync)
        self.syncs_sent += ok
        return ok

    def wait_tpdos(self, timeout_s: float) -> bool:
        """Wait (bounded) until every drive's TPDO of this cycle is in; True if all arrived."""
        return self.all_fresh.wait(timeout_s)

    def send_rpdos(self, controlwords: Sequence[int], targets: Sequence[int]) -> int:
        """One RPDO1 per drive (controlword, target counts); returns the number actually sent."""
        sent = 0
        for i, msg in enumerate(self._rpdo):
            _RPDO.pack_into(msg.data, 0, controlwords[i] & 0xFFFF, targets[i])
            sent += self._send(msg, self._bits_rpdo)
        return sent

    def send_heartbeat(self) -> bool:
        """The master's heartbeat (``0x700 + master id``, state OPERATIONAL), consumed by the drives (0x1016)."""
        return self._send(self._hb, self._bits_hb)

    def send_nmt(self, command: int, node_id: int = 0) -> bool:
        msg = can.Message(arbitration_id=obj.COB_NMT, data=bytes((command, node_id)), is_extended_id=False)
        return self._send(msg, frame_bits(2))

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
