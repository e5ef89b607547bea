"""Fuzz the controller's frame decoders (the TPDO/heartbeat/EMCY listener): never raise, decode only valid frames."""

import can
from hypothesis import given, settings, strategies as st

from controller.loop.can_io import CanIO


class NullBus:
    def send(self, msg, timeout=None):
        pass


frames = st.builds(
    lambda cid, data, ext, rtr, own: can.Message(arbitration_id=cid, data=data, is_extended_id=ext,
                                                 is_remote_frame=rtr, is_rx=not own, check=False),
    st.sampled_from([0x181, 0x182, 0x183, 0x184, 0x701, 0x704, 0x081, 0x084, 0x080, 0x000, 0x581, 0x77F])
    | st.integers(0, 0x7FF),
    st.binary(min_size=0, max_size=8), st.booleans(), st.booleans(), st.booleans())


@settings(max_examples=400, deadline=None)
@given(st.lists(frames, max_size=30))
def test_listener_never_raises_and_only_decodes_valid_lengths(msgs):
    io = CanIO(NullBus(), [1, 2, 3, 4], 127)
    io.begin_cycle(5)
    for m in msgs:
        io.listener.on_message_received(m)
    for i in range(4):
        if io.tpdo_count[i]:
            assert io.tpdo_cycle[i] == 5
            assert 0 <= io.statusword[i] <= 0xFFFF and 0 <= io.tension[i] <= 0xFFFF
    valid_tpdo = sum(1 for m in msgs if not m.is_extended_id and not m.is_remote_frame
                     and 0x181 <= m.arbitration_id <= 0x184 and len(m.data) == 8)
    assert sum(io.tpdo_count) <= valid_tpdo
    assert all(e[1] <= 0xFFFF for e in io.emcy)
    assert io.all_fresh.is_set() == (io.fresh >= 4)


def test_a_valid_tpdo_is_decoded():
    io = CanIO(NullBus(), [1, 2, 3, 4], 127)
    io.begin_cycle(0)
    io.listener.on_message_received(can.Message(arbitration_id=0x183, data=bytes([0x37, 0x12, 1, 2, 3, 4, 0x10, 0x27]),
                                                is_extended_id=False, is_rx=True))
    assert io.statusword[2] == 0x1237 and io.position[2] == 0x04030201 and io.tension[2] == 10000
    io.listener.on_message_received(can.Message(arbitration_id=0x183, data=bytes(7), is_extended_id=False, is_rx=True))
    assert io.bad_frames == 1 and io.statusword[2] == 0x1237


def test_drive_frames_are_decoded_even_when_is_rx_is_false_and_own_frames_are_not():
    # On vcan python-can's socketcan marks every frame is_rx=False (python-can #1274): the drives'
    # frames must still be decoded, and the master's own echoed frames never are.
    io = CanIO(NullBus(), [1, 2, 3, 4], 127)
    io.begin_cycle(0)
    io.listener.on_message_received(can.Message(arbitration_id=0x701, data=b"\x00", is_extended_id=False, is_rx=False))
    io.listener.on_message_received(can.Message(arbitration_id=0x182, data=bytes([0x37, 0x12, 1, 0, 0, 0, 5, 0]),
                                                is_extended_id=False, is_rx=False))
    assert io.statusword[1] == 0x1237 and io.tpdo_count[1] == 1
    rx = io.frames_rx
    for own in (0x080, 0x000, 0x77F, 0x201, 0x601):
        io.listener.on_message_received(can.Message(arbitration_id=own, data=bytes(6), is_extended_id=False, is_rx=False))
    assert io.frames_rx == rx
