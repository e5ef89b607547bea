"""An emulated CiA 404 load-cell amplifier: one CANopen node of its own per winch (``load_cell.source = "node"``).

Its object dictionary is ``protocol/load_cell_404.eds`` (a canopen ``LocalNode`` serves SDO): the
process value 0x9130:01 (AI input PV, INTEGER32) with the decimal digits 0x6132:01 = 1, i.e. the
tension in units of 0.1 N, read from the winch's load cell (its noise and calibration,
:class:`winch_emulator.sensors.LoadCell`, the same cell the drive would read); TPDO1 (factory: the
process value, event driven every 100 ms; the master sets SYNC 1), the producer heartbeat 0x1017,
NMT (boot-up, PRE-OPERATIONAL, OPERATIONAL, STOPPED, resets). Test hooks 0x2000: sub1 = 1 mutes
its TPDO, sub3 = 1 stops its heartbeat (a silent amplifier: the controller's fault of that cable).

The :class:`~winch_emulator.node.CanAdapter` owns it: it routes the node's frames here and calls
:meth:`on_sync` at every SYNC of its bus line and :meth:`advance` as emulated time passes.
"""

from __future__ import annotations

import math
from typing import Any, Callable

import canopen
from canopen.sdo import SdoAbortedError

from protocol import objects as obj
from protocol.pdo_layout import AI_INPUT_PV_I32, LOAD_CELL_404_EDS, resolve_eds

PV_DIGITS = 1             # 0x6132:01: the process value in 0.1 N
HOOK_MUTE_TPDO = 1
HOOK_HEARTBEAT_STOP = 3
_PV_ENTRY = (AI_INPUT_PV_I32 << 16) | (1 << 8) | 32


class LoadCellNode:
    """Cable ``cable``'s amplifier, node ``node_id`` on bus line ``line``."""

    def __init__(self, cable: int, node_id: int, line: int, rig: Any, send: Callable[[int, bytes, int], None],
                 network: Any, now_us: Callable[[], int]) -> None:
        self.i = cable
        self.node_id = int(node_id)
        self.line = line
        self.rig = rig
        self._send_frame = send
        self._now_us = now_us
        od = canopen.import_od(resolve_eds(LOAD_CELL_404_EDS), self.node_id)
        self.local = canopen.LocalNode(self.node_id, od)
        network.add_node(self.local)
        self.local._write_callbacks.clear()  # no canopen heartbeat task: time is the emulator's
        self.local.add_read_callback(self._read)
        self.local.add_write_callback(self._write)
        self.nmt = obj.NMT_STATE_BOOTUP
        self.boots = 0
        self.muted = False
        self.heartbeat_stopped = False
        self.tpdo_sent = 0
        self._reset_comm()

    # --- communication state --------------------------------------------------------------------------
    def _reset_comm(self) -> None:
        self.heartbeat_ms = 0
        self.tpdo_cob = obj.COB_TPDO1 + self.node_id
        self.tpdo_type = 255
        self.event_timer_ms = 100
        self.entries = [_PV_ENTRY, 0, 0, 0]
        self.mapped = 1
        self.hb_next_us = 0
        self.event_next_us = 0
        self.sync_count = 0
        for index in [k for k in self.local.data_store if 0x1000 <= k <= 0x1FFF]:
            del self.local.data_store[index]

    def _send(self, cob: int, data: bytes) -> None:
        self._send_frame(cob, data, self.line)

    def boot(self, now_us: int) -> None:
        self.nmt = obj.NMT_STATE_BOOTUP
        self.boots += 1
        self._send(obj.COB_HEARTBEAT + self.node_id, bytes([obj.NMT_STATE_BOOTUP]))
        self.nmt = obj.NMT_STATE_PRE_OPERATIONAL
        self.hb_next_us = now_us + self.heartbeat_ms * 1000
        self.sync_count = 0

    def on_nmt(self, code: int, now_us: int) -> None:
        if code == obj.NMT_START:
            if self.nmt != obj.NMT_STATE_OPERATIONAL:
                self.event_next_us = now_us + self.event_timer_ms * 1000
            self.nmt = obj.NMT_STATE_OPERATIONAL
        elif code == obj.NMT_STOP:
            self.nmt = obj.NMT_STATE_STOPPED
        elif code == obj.NMT_PRE_OPERATIONAL:
            self.nmt = obj.NMT_STATE_PRE_OPERATIONAL
        elif code in (obj.NMT_RESET_NODE, obj.NMT_RESET_COMMUNICATION):
            if code == obj.NMT_RESET_NODE:
                self.muted = self.heartbeat_stopped = False
            self._reset_comm()
            self.boot(now_us)

    def on_sdo(self, msg: Any) -> bool:
        """An SDO request to this node; False when it is not served (wrong length, STOPPED)."""
        if len(msg.data) != 8 or self.nmt == obj.NMT_STATE_STOPPED:
            return False
        self.local.sdo.on_request(msg.arbitration_id, bytearray(msg.data), msg.timestamp)
        return True

    # --- the process value ----------------------------------------------------------------------------
    def process_value(self, sample: bool = True) -> int:
        """0x9130:01 now, in 0.1 N: the load cell's reading (``sample``: with its noise, as the TPDO)."""
        rig = self.rig
        if rig.hooks[self.i].cable_broken:
            tension = 0.0
        elif sample:
            tension = rig.load_cell_N(self.i)
        else:
            tension = float(rig.tensions_N[self.i])
        v = tension * 10 ** PV_DIGITS
        if not math.isfinite(v):
            return 0
        return int(max(-(2**31), min(2**31 - 1, round(v))))

    def _payload(self) -> bytes:
        out = b""
        for e in self.entries[: self.mapped]:
            if e == _PV_ENTRY:
                out += self.process_value().to_bytes(4, "little", signed=True)
            else:
                index, sub = e >> 16, (e >> 8) & 0xFF
                out += bytes(self.local.get_data(index, sub, check_readable=True))
        return out

    def _tpdo_on(self) -> bool:
        return (self.nmt == obj.NMT_STATE_OPERATIONAL and not self.tpdo_cob & obj.COB_ID_INVALID
                and self.mapped > 0 and not self.muted)

    def on_sync(self) -> None:
        """A SYNC of its line: a synchronous TPDO samples and goes out."""
        self.sync_count += 1
        if not self._tpdo_on() or not (0 <= self.tpdo_type <= 240):
            return
        every = self.tpdo_type if self.tpdo_type >= 1 else 1
        if self.sync_count % every:
            return
        self._send(self.tpdo_cob & obj.COB_ID_MASK, self._payload())
        self.tpdo_sent += 1

    def advance(self, now_us: int) -> None:
        """Emulated time passed: the heartbeat producer and an event-driven TPDO's timer."""
        if self.heartbeat_ms > 0:
            while now_us >= self.hb_next_us:
                if not self.heartbeat_stopped:
                    self._send(obj.COB_HEARTBEAT + self.node_id, bytes([self.nmt]))
                self.hb_next_us += self.heartbeat_ms * 1000
        else:
            self.hb_next_us = now_us
        if self.tpdo_type >= 254 and self.event_timer_ms > 0 and self._tpdo_on():
            while now_us >= self.event_next_us:
                self._send(self.tpdo_cob & obj.COB_ID_MASK, self._payload())
                self.tpdo_sent += 1
                self.event_next_us += self.event_timer_ms * 1000

    # --- object dictionary ----------------------------------------------------------------------------
    def _read(self, index: int, subindex: int, od: Any) -> int | None:
        if index == AI_INPUT_PV_I32 and subindex == 1:
            return self.process_value(sample=False)
        if index == obj.PRODUCER_HEARTBEAT_TIME:
            return self.heartbeat_ms
        if index == obj.TPDO1_COMMUNICATION:
            return {1: self.tpdo_cob, 2: self.tpdo_type, 5: self.event_timer_ms}.get(subindex)
        if index == obj.TPDO1_MAPPING:
            return self.mapped if subindex == 0 else (self.entries[subindex - 1] if subindex <= 4 else None)
        if index == obj.TEST_HOOKS:
            return {HOOK_MUTE_TPDO: int(self.muted), HOOK_HEARTBEAT_STOP: int(self.heartbeat_stopped)}.get(subindex)
        return None

    def _write(self, index: int, subindex: int, od: Any, data: bytes) -> None:
        value = int(od.decode_raw(data))
        if index == obj.PRODUCER_HEARTBEAT_TIME:
            self.heartbeat_ms = value
            self.hb_next_us = self._now_us() + value * 1000
        elif index == obj.TPDO1_COMMUNICATION:
            if subindex == obj.PDO_COB_ID:
                if value & 0x1FFFF800 or (not value & obj.COB_ID_INVALID and not 0x181 <= value & 0x7FF <= 0x57F):
                    raise SdoAbortedError(obj.ABORT_VALUE_RANGE)
                if not self.tpdo_cob & obj.COB_ID_INVALID and not value & obj.COB_ID_INVALID \
                        and (value & 0x7FF) != (self.tpdo_cob & 0x7FF):
                    raise SdoAbortedError(obj.ABORT_VALUE_RANGE)
                self.tpdo_cob = value
            elif subindex == obj.PDO_TRANSMISSION_TYPE:
                if not (value <= 240 or value in (254, 255)):
                    raise SdoAbortedError(obj.ABORT_VALUE_RANGE)
                self.tpdo_type = value
            elif subindex == obj.PDO_EVENT_TIMER:
                self.event_timer_ms = value
        elif index == obj.TPDO1_MAPPING:
            if not self.tpdo_cob & obj.COB_ID_INVALID:
                raise SdoAbortedError(obj.ABORT_DEVICE_STATE)
            if subindex == 0:
                if value > 4 or sum(e & 0xFF for e in self.entries[:value]) > 64:
                    raise SdoAbortedError(obj.ABORT_MAP_LENGTH)
                self.mapped = value
            else:
                if self.mapped:
                    raise SdoAbortedError(obj.ABORT_DEVICE_STATE)
                if value and not self._mappable(value):
                    raise SdoAbortedError(obj.ABORT_CANNOT_MAP)
                self.entries[subindex - 1] = value
        elif index == obj.TEST_HOOKS:
            if value not in (0, 1):
                raise SdoAbortedError(obj.ABORT_VALUE_RANGE)
            if subindex == HOOK_MUTE_TPDO:
                self.muted = bool(value)
            elif subindex == HOOK_HEARTBEAT_STOP:
                self.heartbeat_stopped = bool(value)

    def _mappable(self, entry: int) -> bool:
        index, sub, bits = entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF
        try:
            var = self.local.object_dictionary[index]
            if not isinstance(var, canopen.objectdictionary.ODVariable):
                var = var[sub]
        except KeyError:
            return False
        return bool(var.pdo_mappable) and var.readable and len(var) == bits
