"""The PDO layouts of the winch drive as packed structs, their COB-IDs, and the other fixed frames.

One RPDO and one TPDO per drive, each within 8 bytes (bus load, can-protocol.md section 4):

* RPDO1 (master -> drive, COB-ID 0x200 + node id, synchronous type 1), 6 bytes ``<Hi``:
  controlword 0x6040 (U16), target position 0x607A (I32, counts).
* TPDO1 (drive -> master, COB-ID 0x180 + node id, synchronous type 1), 8 bytes ``<HiH``:
  statusword 0x6041 (U16), position actual value 0x6064 (I32, counts),
  load-cell tension 0x2100 (U16, units of ``load_cell.resolution_N``).

``RPDO1_MAPPING`` / ``TPDO1_MAPPING`` are the (index, subindex, bits) entries in the order packed;
``protocol/winch_drive.eds`` holds the same defaults in 0x1600 / 0x1A00 (tests/test_pdo_eds.py).

Decoders never raise: a payload of the wrong length or type gives ``None`` (the caller counts it and,
for an RPDO, answers EMCY 0x8210). Encoders raise ``ValueError`` on out-of-range fields (a caller bug).
"""

from __future__ import annotations

import struct
from typing import NamedTuple

from . import objects as obj

RPDO1_STRUCT = struct.Struct("<Hi")
TPDO1_STRUCT = struct.Struct("<HiH")
RPDO1_LENGTH = RPDO1_STRUCT.size  # 6
TPDO1_LENGTH = TPDO1_STRUCT.size  # 8

RPDO1_MAPPING: tuple[tuple[int, int, int], ...] = (
    (obj.CONTROLWORD, 0, 16),
    (obj.TARGET_POSITION, 0, 32),
)
TPDO1_MAPPING: tuple[tuple[int, int, int], ...] = (
    (obj.STATUSWORD, 0, 16),
    (obj.POSITION_ACTUAL_VALUE, 0, 32),
    (obj.LOAD_CELL_TENSION, 0, 16),
)
TRANSMISSION_TYPE_SYNC = 1  # synchronous, every SYNC

EMCY_STRUCT = struct.Struct("<HB5s")  # = canopen.emcy.EMCY_STRUCT; always 8 bytes
EMCY_LENGTH = EMCY_STRUCT.size


def mapping_entry(index: int, subindex: int, bits: int) -> int:
    """A PDO mapping entry (index << 16) | (subindex << 8) | bit length, e.g. 0x60400010."""
    return (index << 16) | (subindex << 8) | bits


RPDO1_MAPPING_ENTRIES = tuple(mapping_entry(*m) for m in RPDO1_MAPPING)
TPDO1_MAPPING_ENTRIES = tuple(mapping_entry(*m) for m in TPDO1_MAPPING)


def rpdo1_cob_id(node_id: int) -> int:
    return obj.COB_RPDO1 + int(node_id)


def tpdo1_cob_id(node_id: int) -> int:
    return obj.COB_TPDO1 + int(node_id)


def emcy_cob_id(node_id: int) -> int:
    return obj.COB_EMCY + int(node_id)


def heartbeat_cob_id(node_id: int) -> int:
    return obj.COB_HEARTBEAT + int(node_id)


def sdo_rx_cob_id(node_id: int) -> int:
    """Client -> server (requests to the drive)."""
    return obj.COB_SDO_RX + int(node_id)


def sdo_tx_cob_id(node_id: int) -> int:
    """Server -> client (responses of the drive)."""
    return obj.COB_SDO_TX + int(node_id)


class Rpdo1(NamedTuple):
    controlword: int
    target_position: int  # counts


class Tpdo1(NamedTuple):
    statusword: int
    position_actual: int  # counts
    tension: int  # units of load_cell.resolution_N


class Emcy(NamedTuple):
    code: int
    register: int
    manufacturer: bytes


def _check(name: str, value: int, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise ValueError(f"{name} {value!r} outside {lo}..{hi}")
    return value


def encode_rpdo1(controlword: int, target_position: int) -> bytes:
    """Controlword (U16) + target position (I32, counts) -> 6 bytes."""
    return RPDO1_STRUCT.pack(
        _check("controlword", controlword, 0, 0xFFFF), _check("target position", target_position, -(2**31), 2**31 - 1)
    )


def decode_rpdo1(data) -> Rpdo1 | None:
    """6 bytes -> Rpdo1; None for any other length or a non-bytes payload."""
    try:
        if len(data) != RPDO1_LENGTH:
            return None
        return Rpdo1(*RPDO1_STRUCT.unpack(bytes(data)))
    except (TypeError, ValueError, struct.error):
        return None


def encode_tpdo1(statusword: int, position_actual: int, tension: int) -> bytes:
    """Statusword (U16) + position actual (I32, counts) + tension (U16 units) -> 8 bytes."""
    return TPDO1_STRUCT.pack(
        _check("statusword", statusword, 0, 0xFFFF),
        _check("position actual", position_actual, -(2**31), 2**31 - 1),
        _check("tension", tension, 0, 0xFFFF),
    )


def decode_tpdo1(data) -> Tpdo1 | None:
    """8 bytes -> Tpdo1; None for any other length or a non-bytes payload."""
    try:
        if len(data) != TPDO1_LENGTH:
            return None
        return Tpdo1(*TPDO1_STRUCT.unpack(bytes(data)))
    except (TypeError, ValueError, struct.error):
        return None


def encode_emcy(code: int, register: int, manufacturer: bytes = b"") -> bytes:
    """EMCY payload, always 8 bytes (canopen 2.4.1 unpacks exactly 8)."""
    if len(manufacturer) > 5:
        raise ValueError("EMCY manufacturer data is at most 5 bytes")
    return EMCY_STRUCT.pack(_check("EMCY code", code, 0, 0xFFFF), _check("error register", register, 0, 0xFF), manufacturer)


def decode_emcy(data) -> Emcy | None:
    """8 bytes -> Emcy; None for any other length."""
    try:
        if len(data) != EMCY_LENGTH:
            return None
        return Emcy(*EMCY_STRUCT.unpack(bytes(data)))
    except (TypeError, ValueError, struct.error):
        return None


def encode_nmt(command: int, node_id: int = 0) -> bytes:
    """NMT command frame payload [cmd, node_id] (node_id 0 = all nodes), COB-ID 0x000."""
    if command not in obj.NMT_COMMANDS:
        raise ValueError(f"NMT command 0x{command:02X} is not one of {[hex(c) for c in obj.NMT_COMMANDS]}")
    return bytes((command, _check("node id", node_id, 0, 127)))


def decode_nmt(data) -> tuple[int, int] | None:
    """[cmd, node_id] -> (cmd, node_id); None for a wrong length or an unknown command."""
    try:
        if len(data) != 2:
            return None
        cmd, nid = bytes(data)
    except (TypeError, ValueError):
        return None
    if cmd not in obj.NMT_COMMANDS or nid > 127:
        return None
    return cmd, nid


def decode_heartbeat(data) -> int | None:
    """Heartbeat / boot-up payload -> NMT state byte (bit 7 is the toggle of node guarding, masked off)."""
    try:
        if len(data) != 1:
            return None
        return bytes(data)[0] & 0x7F
    except (TypeError, ValueError):
        return None


def decode_sync(data) -> int | None:
    """SYNC payload -> counter (0 when absent); None for a length other than 0 or 1 (EMCY 0x8240)."""
    try:
        n = len(data)
        if n == 0:
            return 0
        if n == 1:
            return bytes(data)[0]
    except (TypeError, ValueError):
        pass
    return None
