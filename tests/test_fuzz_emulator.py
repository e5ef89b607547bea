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
