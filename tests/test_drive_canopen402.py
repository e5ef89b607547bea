"""canopen's own CiA 402 master (``canopen.BaseNode402``) against the emulated drive on the virtual bus.

BaseNode402 switches the mode of operation (0x6060) whenever its user asks, also in OPERATION ENABLED
(as CiA 402 allows): the drive must accept it there and echo it in 0x6061 at the next SYNC. Lockstep
rig (time advances with SYNC); canopen's SYNC producer and a periodic RPDO1 at 10 ms drive it.
"""

import itertools
import time
from importlib import resources

import can
import canopen
import pytest

from protocol import objects as obj
from protocol.robot import load_robot
from winch_emulator.node import CanAdapter
from winch_emulator.rig import Rig

EDS = str(resources.files("protocol").joinpath("winch_drive.eds"))
PERIOD_S = 0.01
_channels = itertools.count()


@pytest.fixture
def node402():
    channel = f"emu-402-{next(_channels)}"
    robot = load_robot()
    bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    rig = Rig(robot, plant=None, seed=1, period_s=PERIOD_S)
    adapter = CanAdapter(bus, rig)
    adapter.start()
    net = canopen.Network()
    net.NOTIFIER_CYCLE = 0.05
    net.connect(interface="virtual", channel=channel, receive_own_messages=False)
    node = canopen.BaseNode402(1, EDS)
    net.add_node(node)
    try:
        node.nmt.state = "OPERATIONAL"
        net.sync.start(PERIOD_S)  # lockstep: the drives' time (and heartbeat) moves with SYNC
        node.nmt.wait_for_heartbeat(5.0)
        node.setup_402_state_machine(read_pdos=True)
        # The target must be where the motor stands before the drive is enabled (CSP follows it).
        node.rpdo_pointers[obj.TARGET_POSITION].raw = node.sdo[obj.POSITION_ACTUAL_VALUE].raw
        node.rpdo[1].start(PERIOD_S)
        yield node, rig
    finally:
        net.sync.stop()
        for rpdo in node.rpdo.values():
            rpdo.stop()
        net.disconnect()
        adapter.stop()
        bus.shutdown()


def _enable(node) -> None:
    deadline = time.monotonic() + 10.0
    while node.state != "OPERATION ENABLED":  # BaseNode402's own walk through the state machine
        assert time.monotonic() < deadline, f"stuck in {node.state}"
        try:
            node.state = "OPERATION ENABLED"
        except RuntimeError:  # its per-step time-outs are short for a loaded machine: walk on
            pass


def test_basenode402_sets_the_mode_while_operation_enabled(node402):
    node, rig = node402
    assert node.op_mode == "NO MODE"
    _enable(node)
    assert rig.drives[0].state.name == "OPERATION_ENABLED"
    node.op_mode = "CYCLIC SYNCHRONOUS POSITION"  # refused with 0x08000022 before
    assert node.sdo[obj.MODES_OF_OPERATION].raw == obj.MODE_CSP
    assert node.op_mode == "CYCLIC SYNCHRONOUS POSITION"  # 0x6061 followed at a SYNC
    assert node.state == "OPERATION ENABLED"
    deadline = time.monotonic() + 5.0
    while not node.check_statusword() & (1 << 12):  # bit 12: the drive follows the CSP target now
        assert time.monotonic() < deadline, "never followed the CSP target"
    node.op_mode = "NO MODE"  # and back, still enabled
    assert node.op_mode == "NO MODE" and node.state == "OPERATION ENABLED"


def test_basenode402_mode_change_is_echoed_only_at_the_next_sync(node402):
    node, rig = node402
    _enable(node)
    d = rig.drives[0]
    syncs = d.counters.syncs
    node.sdo[obj.MODES_OF_OPERATION].raw = obj.MODE_CSP
    assert d.mode_requested == obj.MODE_CSP
    # 0x6061 reads the new mode only once a SYNC has passed since the write
    shown = node.sdo[obj.MODES_OF_OPERATION_DISPLAY].raw
    assert shown != obj.MODE_CSP or d.counters.syncs > syncs
    deadline = time.monotonic() + 5.0
    while node.sdo[obj.MODES_OF_OPERATION_DISPLAY].raw != obj.MODE_CSP:
        assert time.monotonic() < deadline
    assert d.counters.syncs > syncs
