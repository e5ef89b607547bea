"""10,000+ random frames at the emulator on the virtual bus: it keeps running with a consistent state,
and afterwards still boots and enables like a fresh drive."""

import random
import time

import can
import pytest

from protocol import cia402
from protocol import objects as obj
from protocol import pdo
from protocol.cia402 import State
from protocol.robot import load_robot
from winch_emulator.node import CanAdapter
from winch_emulator.rig import Rig

N_FRAMES = 10_000
INTERESTING = [0x000, 0x080, 0x201, 0x202, 0x203, 0x204, 0x601, 0x602, 0x603, 0x604, 0x77F, 0x181, 0x7E5]


def random_frame(rng: random.Random) -> can.Message:
    r = rng.random()
    if r < 0.6:
        cob = rng.choice(INTERESTING)
    else:
        cob = rng.randrange(0, 0x800)
    n = rng.choice([0, 1, 2, 5, 6, 6, 6, 7, 8, 8, 8]) if r < 0.9 else rng.randrange(0, 9)
    data = bytes(rng.randrange(256) for _ in range(n))
    if cob == 0x000 and rng.random() < 0.5:  # enough valid NMT to reach OPERATIONAL now and then
        data = bytes([rng.choice(obj.NMT_COMMANDS), rng.choice([0, 1, 2, 3, 4])])
    if cob == 0x080 and rng.random() < 0.8:
        data = b""
    ext = rng.random() < 0.02
    rtr = not ext and rng.random() < 0.02
    return can.Message(arbitration_id=cob if not ext else rng.randrange(0, 2**29), data=data,
                       is_extended_id=ext, is_remote_frame=rtr, dlc=n)


def test_fuzz_frames_keep_the_emulator_consistent():
    channel = "fuzz-emulator"
    robot = load_robot()
    emu_bus = can.Bus(interface="virtual", channel=channel)
    master = can.Bus(interface="virtual", channel=channel)
    rig = Rig(robot, plant=None, seed=3, period_s=0.01)
    adapter = CanAdapter(emu_bus, rig)
    received = 0
    try:
        adapter.start()
        rng = random.Random(20240611)
        handled0 = adapter.frames_ignored
        for k in range(N_FRAMES):
            master.send(random_frame(rng))
            while master.recv(0.0) is not None:  # drain the emulator's answers (the virtual bus never drops)
                received += 1
            if k % 1000 == 999:
                with adapter.lock:
                    assert adapter.consistent() == "", k
        # wait for the notifier to work through the queue
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:
            with adapter.lock:
                done = sum(d.counters.rpdo_received + d.counters.pdo_length_errors for d in rig.drives)
            time.sleep(0.05)
            with adapter.lock:
                again = sum(d.counters.rpdo_received + d.counters.pdo_length_errors for d in rig.drives)
            if again == done and emu_bus.queue.empty():
                break
        with adapter.lock:
            assert adapter.consistent() == ""
            assert adapter.internal_errors == 0
            assert adapter.frames_ignored > handled0  # the junk was seen and counted
            assert sum(d.counters.syncs for d in rig.drives) > 0

        # It still works as a drive: reset everything, clear the test hooks, boot and enable node 1.
        while master.recv(0.0) is not None:
            pass
        master.send(can.Message(arbitration_id=0, data=pdo.encode_nmt(obj.NMT_RESET_NODE, 0), is_extended_id=False))
        time.sleep(0.2)
        with adapter.lock:
            for i in range(rig.n):
                rig.write_hook(i, obj.HOOK_TPDO_DROP_PER_MILLE, 0)
                rig.write_hook(i, obj.HOOK_TPDO_DELAY_CYCLES, 0)
            pos = rig.drives[0].position
        master.send(can.Message(arbitration_id=0, data=pdo.encode_nmt(obj.NMT_START, 1), is_extended_id=False))
        # mode 8 over a raw expedited SDO download: 0x2F = 1 byte, index 0x6060 sub 0
        master.send(can.Message(arbitration_id=0x601, data=bytes([0x2F, 0x60, 0x60, 0x00, 8, 0, 0, 0]),
                                is_extended_id=False))
        states = []
        for cw in (0x06, 0x07, 0x0F):
            master.send(can.Message(arbitration_id=0x201, data=pdo.encode_rpdo1(cw, pos), is_extended_id=False))
            master.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
            t_end = time.monotonic() + 5.0
            while time.monotonic() < t_end:
                m = master.recv(0.5)
                if m is not None and m.arbitration_id == 0x181:
                    states.append(cia402.decode_statusword(pdo.decode_tpdo1(m.data).statusword))
                    break
        assert states == [State.READY_TO_SWITCH_ON, State.SWITCHED_ON, State.OPERATION_ENABLED]
    finally:
        adapter.stop()
        master.shutdown()
        emu_bus.shutdown()


def _pdo_sdo(rng: random.Random, node: int) -> can.Message:
    """An expedited SDO download to a PDO communication / mapping object: the remap path."""
    index = rng.choice([0x1400, 0x1401, 0x1600, 0x1601, 0x1800, 0x1801, 0x1A00, 0x1A01])
    sub = rng.randrange(0, 9)
    value = rng.choice([0, 1, 2, 3, 255, 0x80000000 | (0x180 + node), 0x180 + node, 0x60410010, 0x60640020,
                        0x24010110, 0x21000010, 0x607A0020, 0x60400010, rng.randrange(2**32)])
    return can.Message(arbitration_id=0x600 + node, data=bytes([0x23, index & 0xFF, index >> 8, sub])
                       + value.to_bytes(4, "little"), is_extended_id=False)


def test_fuzz_frames_keep_servo_drive_b_and_the_cia404_nodes_consistent():
    """The other model (two RPDOs/TPDOs, any mapping its EDS allows) and a CiA 404 node per cable."""
    channel = "fuzz-emulator-b"
    robot = load_robot(None, ["drive.eds=servo_drive_b.eds", "load_cell.object=0x2401:01", "load_cell.signed=true",
                              "load_cell.source=node"] + [f"winch.{k}.load_cell_node_id={32 + k}" for k in range(1, 5)])
    emu_bus = can.Bus(interface="virtual", channel=channel)
    master = can.Bus(interface="virtual", channel=channel)
    rig = Rig(robot, plant=None, seed=3, period_s=0.01)
    adapter = CanAdapter(emu_bus, rig)
    interesting = INTERESTING + [0x301, 0x302, 0x621, 0x622, 0x624, 0x7A1]
    try:
        adapter.start()
        rng = random.Random(20261223)
        for k in range(3000):
            r = rng.random()
            if r < 0.25:
                msg = _pdo_sdo(rng, rng.choice([1, 2, 33, 34]))
            elif r < 0.35:
                msg = can.Message(arbitration_id=rng.choice(interesting), data=bytes(rng.randrange(256) for _ in range(8)),
                                  is_extended_id=False)
            else:
                msg = random_frame(rng)
            master.send(msg)
            while master.recv(0.0) is not None:
                pass
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline and not emu_bus.queue.empty():
            time.sleep(0.05)
        time.sleep(0.2)
        with adapter.lock:
            assert adapter.consistent() == ""
            assert adapter.internal_errors == 0
            for n in adapter.nodes:
                for p in n.comm.rpdos + n.comm.tpdos:
                    assert 0 <= p.mapped <= 8 and sum(e & 0xFF for e in p.entries[:p.mapped]) <= 64
            for c in adapter.load_cell_nodes:
                assert c.nmt in (obj.NMT_STATE_STOPPED, obj.NMT_STATE_OPERATIONAL, obj.NMT_STATE_PRE_OPERATIONAL)
                assert 0 <= c.mapped <= 4
    finally:
        adapter.stop()
        master.shutdown()
        emu_bus.shutdown()
