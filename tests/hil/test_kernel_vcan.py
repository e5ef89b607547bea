"""The kernel's SocketCAN stack on vcan0, seen from separate sockets and from candump.

This is what the in-process ``virtual`` bus of python-can does not have: per-socket kernel
filters, no echo of one's own frames by default, and a third process (candump) seeing every frame.
"""

from __future__ import annotations

import can
import pytest

from hil_support import SLOW, Candump, read_candump_log

pytestmark = pytest.mark.vcan


def _recv_all(bus: can.BusABC, expect: int, quiet_s: float = 0.2) -> list[can.Message]:
    """Frames until ``expect`` arrived (generous wait each) and then ``quiet_s`` of silence, so an
    extra frame would be seen too."""
    out: list[can.Message] = []
    while (msg := bus.recv(timeout=(2.0 * SLOW if len(out) < expect else quiet_s))) is not None:
        out.append(msg)
    return out


def test_two_sockets_filters_and_candump(vcan0, tmp_path):
    dump = Candump(tmp_path)
    sent = [can.Message(arbitration_id=0x080, data=b"", is_extended_id=False)]
    sent += [can.Message(arbitration_id=0x200 + n, data=bytes([0x0F, 0x00, n, 0, 0, 0]), is_extended_id=False)
             for n in range(1, 5)]
    sent += [can.Message(arbitration_id=0x180 + n, data=bytes([0x37, 0x12, n, 0, 0, 0, 0, 0]), is_extended_id=False)
             for n in range(1, 5)]
    # A master-like socket that, as the controller should, lets the kernel drop everything but
    # TPDO1 (0x180 + id): the filter runs in the kernel, not in Python.
    with can.Bus(interface="socketcan", channel=vcan0) as tx, \
            can.Bus(interface="socketcan", channel=vcan0) as rx_all, \
            can.Bus(interface="socketcan", channel=vcan0,
                    can_filters=[{"can_id": 0x180, "can_mask": 0x780, "extended": False}]) as rx_tpdo:
        for m in sent:
            tx.send(m)
        got_all = _recv_all(rx_all, len(sent))
        got_tpdo = _recv_all(rx_tpdo, 4)
        got_own = _recv_all(tx, 0)
    log = dump.stop()

    key = lambda m: (m.arbitration_id, bytes(m.data))  # noqa: E731
    assert [key(m) for m in got_all] == [key(m) for m in sent]
    assert [key(m) for m in got_tpdo] == [key(m) for m in sent if 0x181 <= m.arbitration_id <= 0x184]
    assert got_own == []  # SocketCAN does not hand a socket its own frames unless asked
    # Kernel receive timestamps are monotonic non-decreasing across the burst.
    stamps = [m.timestamp for m in got_all]
    assert stamps == sorted(stamps)

    captured = read_candump_log(log)
    assert [f.key for f in captured] == [key(m) for m in sent]
    assert all(not f.extended for f in captured)


def test_receive_own_messages_is_opt_in(vcan0):
    with can.Bus(interface="socketcan", channel=vcan0, receive_own_messages=True) as bus:
        bus.send(can.Message(arbitration_id=0x701, data=b"\x05", is_extended_id=False))
        echo = bus.recv(timeout=1.0 * SLOW)
    assert echo is not None and echo.arbitration_id == 0x701 and bytes(echo.data) == b"\x05"

