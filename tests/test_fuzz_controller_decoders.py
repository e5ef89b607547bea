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


def _layouts(overrides):
    from protocol.pdo_layout import drive_layout
    from protocol.robot import load_robot

    robot = load_robot(None, overrides)
    return [drive_layout(robot, i) for i in range(4)]


SERVO_B = ["drive.eds=servo_drive_b.eds", "load_cell.object=0x2401:01", "load_cell.signed=true",
           "load_cell.raw_scale_N=2.0", "load_cell.raw_offset_N=-500.0",
           "pdo.tpdo1=[\"0x6041:00/16\", \"0x6064:00/32\"]", "pdo.tpdo2=[\"0x2401:01/16\", \"0x6061:00/8\"]"]
CIA404 = ["load_cell.source=node"] + [f"winch.{k}.load_cell_node_id={32 + k}" for k in range(1, 5)]
other_frames = st.builds(
    lambda cid, data, ext, rtr: can.Message(arbitration_id=cid, data=data, is_extended_id=ext, is_remote_frame=rtr,
                                            check=False),
    st.sampled_from([0x181, 0x182, 0x281, 0x284, 0x1A1, 0x1A4, 0x721, 0x724, 0x701, 0x081]) | st.integers(0, 0x7FF),
    st.binary(min_size=0, max_size=8), st.booleans(), st.booleans())


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(["servo-b", "cia404"]), st.lists(other_frames, max_size=30))
def test_the_listener_of_any_layout_never_raises_and_decodes_only_whole_frames(which, msgs):
    """A drive TPDO split in two (servo drive B's analog input in TPDO2) and a CiA 404 node per cable:
    the generic decoders and the load-cell path, on random frames."""
    layouts = _layouts(SERVO_B if which == "servo-b" else CIA404)
    io = CanIO(NullBus(), [1, 2, 3, 4], 127, layouts=layouts, res_N=1.0)
    assert io.n_slots == 8 and all(io.tension_separate)
    io.begin_cycle(3)
    for m in msgs:
        io.listener.on_message_received(m)
    tension_ids = ({0x280 + k for k in range(1, 5)} if which == "servo-b" else {0x1A0 + k for k in range(1, 5)})
    size = 3 if which == "servo-b" else 4
    valid = [m for m in msgs if not m.is_extended_id and not m.is_remote_frame and m.arbitration_id in tension_ids
             and len(m.data) == size]
    for i in range(4):
        if io.tension_cycle[i] == 3:
            assert any(m.arbitration_id & 0x7F == (i + 1 if which == "servo-b" else 33 + i) for m in valid)
            # the decoded value's whole range: servo drive B's signed 16-bit analog input x 2.0 - 500 N,
            # a CiA 404 node's signed 32-bit process value x 0.1 N (0x80000000 included)
            lo, hi = (2.0 * -2**15 - 500.0, 2.0 * (2**15 - 1) - 500.0) if which == "servo-b" else (-2**31 / 10, (2**31 - 1) / 10)
            assert lo - 1e-6 <= io.tension[i] <= hi + 1e-6, (which, io.tension[i])
    assert io.all_fresh.is_set() == (io.fresh >= 8)


def test_a_split_tpdo_and_a_cia404_value_are_decoded_in_newtons():
    io = CanIO(NullBus(), [1, 2, 3, 4], 127, layouts=_layouts(SERVO_B), res_N=1.0)
    io.begin_cycle(0)
    io.listener.on_message_received(can.Message(arbitration_id=0x181, data=bytes([0x37, 0x12, 1, 2, 3, 4]),
                                                is_extended_id=False))
    assert io.position[0] == 0x04030201 and io.tension_cycle[0] < 0 and not io.all_fresh.is_set()
    # TPDO2: analog input 1 = -100 counts (signed) -> 2.0 * -100 - 500 = -700 N; 0x6061 skipped
    io.listener.on_message_received(can.Message(arbitration_id=0x281, data=(-100).to_bytes(2, "little", signed=True) + b"\x08",
                                                is_extended_id=False))
    assert io.tension[0] == -700.0 and io.tension_cycle[0] == 0
    io = CanIO(NullBus(), [1, 2, 3, 4], 127, layouts=_layouts(CIA404), res_N=1.0)
    io.begin_cycle(0)
    io.listener.on_message_received(can.Message(arbitration_id=0x1A2, data=(123456).to_bytes(4, "little", signed=True),
                                                is_extended_id=False))
    assert io.tension[1] == 12345.6 and io.lc_count[1] == 1
    io.listener.on_message_received(can.Message(arbitration_id=0x722, data=b"\x05", is_extended_id=False))
    assert io.lc_hb_state[1] == 5 and io.lc_hb_count[1] == 1


def test_a_tension_in_a_tpdo_of_its_own_is_checked_against_its_own_last_reading():
    # Plausibility on a split layout: the first tension is accepted whatever it is (nothing to compare
    # with), a rise faster than a rope can give is rejected, a fall never is.
    io = CanIO(NullBus(), [1, 2, 3, 4], 127, layouts=_layouts(SERVO_B), res_N=1.0)
    io.set_plausibility(max_step_counts=1000.0, max_rise_units=100.0, rise_floor_units=10.0)
    io.begin_cycle(0)
    io.listener.on_message_received(can.Message(arbitration_id=0x181, data=bytes(6), is_extended_id=False))
    tpdo2 = lambda counts: can.Message(arbitration_id=0x281, data=counts.to_bytes(2, "little", signed=True) + b"\x08",
                                       is_extended_id=False)
    io.listener.on_message_received(tpdo2(5000))          # 9500 N: the first reading
    assert io.tension[0] == 9500.0 and io.tpdo_rejected[0] == 0
    io.begin_cycle(1)
    io.listener.on_message_received(tpdo2(5100))          # +200 N in one cycle > 100 + 10: rejected
    assert io.tension[0] == 9500.0 and io.tpdo_rejected[0] == 1
    io.listener.on_message_received(tpdo2(0))              # a fall (a broken rope): accepted
    assert io.tension[0] == -500.0 and io.tpdo_rejected[0] == 1
