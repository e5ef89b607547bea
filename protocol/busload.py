"""CAN bus load from the frames actually sent (classic CAN 2.0A/B), as can-utils' canbusload counts it.

Bits of one data frame with an 11-bit identifier and N data bytes: 47 + 8N without stuffing;
at most 55 + 10N with worst-case stuffing (can-protocol.md, section 4). :func:`frame_bits_exact`
counts the stuff bits of the real bit stream (SOF .. CRC, with the CRC-15 computed), which is what
the wire carries for that frame. Interframe space (3 bits) is included in the 47.
"""

from __future__ import annotations

from typing import Iterable


def frame_bits(dlc: int, extended: bool = False, worst_case: bool = True) -> int:
    """Bits on the wire of one data frame of ``dlc`` bytes (0..8)."""
    if not 0 <= dlc <= 8:
        raise ValueError(f"dlc {dlc} outside 0..8")
    if extended:
        return (67 + 8 * dlc) if not worst_case else (67 + 8 * dlc + (54 + 8 * dlc - 1) // 4)
    return (47 + 8 * dlc) if not worst_case else (55 + 10 * dlc)


def _crc15(bits: list[int]) -> int:
    crc = 0
    for b in bits:
        nxt = b ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= 0x4599
    return crc


def frame_bits_exact(can_id: int, data: bytes, extended: bool = False) -> int:
    """Bits on the wire of one data frame, with the stuff bits of its actual content counted."""
    dlc = len(data)
    if dlc > 8:
        raise ValueError(f"dlc {dlc} outside 0..8")
    bits: list[int] = [0]  # SOF
    if extended:
        base, ext = (can_id >> 18) & 0x7FF, can_id & 0x3FFFF
        bits += [(base >> i) & 1 for i in range(10, -1, -1)] + [1, 1]  # SRR, IDE
        bits += [(ext >> i) & 1 for i in range(17, -1, -1)] + [0, 0, 0]  # RTR, r1, r0
    else:
        bits += [(can_id >> i) & 1 for i in range(10, -1, -1)] + [0, 0, 0]  # RTR, IDE, r0
    bits += [(dlc >> i) & 1 for i in range(3, -1, -1)]
    for byte in data:
        bits += [(byte >> i) & 1 for i in range(7, -1, -1)]
    crc = _crc15(bits)
    bits += [(crc >> i) & 1 for i in range(14, -1, -1)]
    stuff, run, last = 0, 0, None
    for b in bits:
        if b == last:
            run += 1
            if run == 5:
                stuff += 1
                last, run = 1 - b, 1  # the stuff bit starts a new run of the opposite level
                continue
        else:
            last, run = b, 1
    # + CRC delimiter, ACK slot, ACK delimiter, 7 EOF, 3 interframe space
    return len(bits) + stuff + 1 + 2 + 7 + 3


def bits_per_cycle(n_drives: int, rpdo_bytes: int = 6, tpdo_bytes: int = 8, tpdos_per_drive: int = 1,
                   sync_bytes: int = 0, worst_case: bool = True) -> int:
    """Bits of one CSP cycle: 1 SYNC + one RPDO and ``tpdos_per_drive`` TPDOs per drive."""
    return (frame_bits(sync_bytes, worst_case=worst_case)
            + n_drives * frame_bits(rpdo_bytes, worst_case=worst_case)
            + n_drives * tpdos_per_drive * frame_bits(tpdo_bytes, worst_case=worst_case))


def bus_load(bits_per_cycle_: float, rate_hz: float, bitrate_bit_s: float) -> float:
    """Share of the bus (0..1, may exceed 1) that ``bits_per_cycle_`` at ``rate_hz`` takes."""
    return bits_per_cycle_ * rate_hz / bitrate_bit_s


def bits_of_frames(frames: Iterable[tuple[int, bytes, bool]], exact: bool = True) -> int:
    """Total bits of ``(can_id, data, is_extended)`` frames, exact stuffing or worst case."""
    total = 0
    for can_id, data, ext in frames:
        total += frame_bits_exact(can_id, data, ext) if exact else frame_bits(len(data), ext)
    return total
