"""The emulated drives on python-can's virtual bus, driven by a small test master (lockstep: deterministic).

The master uses canopen (one Network, one Notifier on its own bus object) for SDO and a BufferedReader
for every frame. An SDO upload is the barrier: the emulator handles frames in order in one thread, so
once the SDO answer is back, everything caused by the frames sent before it is on the bus.
"""

import itertools
from importlib import resources

import can
import canopen
import pytest

from protocol import cia402
from protocol import objects as obj
from protocol import pdo
from protocol.cia402 import State
from protocol.robot import load_robot
from winch_emulator.node import CanAdapter
from winch_emulator.rig import FREE_RUNNING, Rig

EDS = str(resources.files("protocol").joinpath("winch_drive.eds"))
_channels = itertools.count()


class Master:
    def __init__(self, channel: str, node_ids: list[int]):
        self.net = canopen.Network()
        self.reader = can.BufferedReader()
        self.net.listeners.append(self.reader)
        self.net.NOTIFIER_CYCLE = 0.05  # fast teardown
        self.net.connect(interface="virtual", channel=channel, receive_own_messages=False)
        self.nodes = {nid: self.net.add_node(nid, EDS) for nid in node_ids}
        self.ids = node_ids
        self.cw = {nid: 0 for nid in node_ids}
        self.target = {nid: 0 for nid in node_ids}

    def send(self, cob: int, data: bytes) -> None:
        self.net.send_message(cob, data)

    def barrier(self) -> None:
        self.nodes[self.ids[-1]].sdo.upload(obj.DEVICE_TYPE, 0)  # node 4: never stopped in these tests

    def frames(self) -> list[can.Message]:
        out = []
        while (m := self.reader.get_message(0.0)) is not None:
            if not (0x580 <= m.arbitration_id <= 0x5FF):  # SDO answers are the barrier's
                out.append(m)
        return out

    def rpdo(self, nid: int, cw: int, target: int | None = None) -> None:
        self.cw[nid] = cw
        if target is not None:
            self.target[nid] = target
        self.send(pdo.rpdo1_cob_id(nid), pdo.encode_rpdo1(cw, self.target[nid]))

    def cycle(self, cw: dict[int, int] | None = None, targets: dict[int, int] | None = None) -> list[can.Message]:
        """RPDOs for every node (cached values), SYNC, barrier; returns the frames seen."""
        for nid in self.ids:
            self.rpdo(nid, (cw or {}).get(nid, self.cw[nid]), (targets or {}).get(nid))
        self.send(obj.COB_SYNC, b"")
        self.barrier()
        return self.frames()

    @staticmethod
    def tpdos(frames, nid) -> list[pdo.Tpdo1]:
        return [pdo.decode_tpdo1(m.data) for m in frames if m.arbitration_id == pdo.tpdo1_cob_id(nid)]

    @staticmethod
    def emcys(frames, nid) -> list[int]:
        return [pdo.decode_emcy(m.data).code for m in frames if m.arbitration_id == pdo.emcy_cob_id(nid)]

    def close(self) -> None:
        self.net.disconnect()


@pytest.fixture
def rig_factory():
    made = []

    def make(mode="lockstep", overrides=(), **adapter_kw):
        channel = f"emu-test-{next(_channels)}"
        robot = load_robot(None, list(overrides))
        master = Master(channel, robot.node_ids)
        bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        rig = Rig(robot, plant=None, seed=1, period_s=0.01, mode=mode)
        adapter = CanAdapter(bus, rig, **adapter_kw)
        made.append((master, adapter, bus))
        if mode == FREE_RUNNING:
            # The clock thread is replaced by explicit ticks so the test stays deterministic.
            from winch_emulator import node as node_mod
            adapter._notifier = can.Notifier(bus, [node_mod._Listener(adapter)], timeout=0.1)
            with adapter.lock:
                for n in adapter.nodes:
                    adapter._boot(n)
        else:
            adapter.start()
        master.barrier()
        return master, adapter, rig

    yield make
    for master, adapter, bus in made:
        adapter.stop()
        master.close()
        bus.shutdown()


def start_and_enable(master: Master, adapter: CanAdapter):
    master.send(obj.COB_NMT, pdo.encode_nmt(obj.NMT_START, 0))
    for nid in master.ids:
        master.nodes[nid].sdo[obj.MODES_OF_OPERATION].raw = obj.MODE_CSP
    f = master.cycle()  # first SYNC: the TPDO tells the actual position
    for nid in master.ids:
        master.target[nid] = master.tpdos(f, nid)[-1].position_actual
    states = []
    for cw in (0x06, 0x07, 0x0F):
        f = master.cycle({nid: cw for nid in master.ids})
        states.append({nid: cia402.decode_statusword(master.tpdos(f, nid)[-1].statusword) for nid in master.ids})
    return states


def test_boot_up_frames_and_pre_operational(rig_factory):
    master, adapter, rig = rig_factory()
    boots = [m for m in master.frames() if m.arbitration_id in [pdo.heartbeat_cob_id(n) for n in master.ids]]
    assert sorted(m.arbitration_id for m in boots) == [0x701, 0x702, 0x703, 0x704]
    assert all(bytes(m.data) == b"\x00" for m in boots)
    assert all(adapter.nmt_state(n) == obj.NMT_STATE_PRE_OPERATIONAL for n in master.ids)
    # no PDOs before OPERATIONAL
    f = master.cycle()
    assert not any(master.tpdos(f, n) for n in master.ids)


def test_enable_sequence_and_mode_echo(rig_factory):
    master, adapter, rig = rig_factory()
    master.send(obj.COB_NMT, pdo.encode_nmt(obj.NMT_START, 0))
    node = master.nodes[1]
    node.sdo[obj.MODES_OF_OPERATION].raw = obj.MODE_CSP
    assert node.sdo[obj.MODES_OF_OPERATION_DISPLAY].raw == 0  # echo only after the next SYNC
    master.cycle()
    assert node.sdo[obj.MODES_OF_OPERATION_DISPLAY].raw == obj.MODE_CSP
    states = start_and_enable(master, adapter)
    for nid in master.ids:
        assert [s[nid] for s in states] == [State.READY_TO_SWITCH_ON, State.SWITCHED_ON, State.OPERATION_ENABLED]
    f = master.cycle()
    sw = master.tpdos(f, 1)[-1].statusword
    assert sw & cia402.SW_FOLLOWS_COMMAND and sw & cia402.SW_TARGET_REACHED
    # a mode change while enabled is accepted (CiA 402) and echoed at the next SYNC
    node.sdo[obj.MODES_OF_OPERATION].raw = 0
    assert node.sdo[obj.MODES_OF_OPERATION_DISPLAY].raw == obj.MODE_CSP
    f = master.cycle()
    assert node.sdo[obj.MODES_OF_OPERATION_DISPLAY].raw == 0
    assert not master.tpdos(f, 1)[-1].statusword & cia402.SW_FOLLOWS_COMMAND


def test_csp_motion_reaches_the_position_feedback_one_cycle_later(rig_factory):
    master, adapter, rig = rig_factory()
    start_and_enable(master, adapter)
    x0 = master.target[2]
    seen = []
    for k in range(1, 30):
        f = master.cycle(targets={2: x0 + 40 * k})
        seen.append(master.tpdos(f, 2)[-1].position_actual)
    assert seen[-1] > x0 + 40 * 25  # it follows a 4000 counts/s ramp (about 0.1 m/s)
    assert all(b >= a for a, b in zip(seen, seen[1:]))


def test_following_error_jump_emcy_fault_and_reset_edge(rig_factory):
    master, adapter, rig = rig_factory()
    start_and_enable(master, adapter)
    jump = master.target[3] + rig.scaling.metres_to_counts(1.0)
    frames = []
    for _ in range(8):
        frames += master.cycle(targets={3: jump})
    assert obj.EMCY_FOLLOWING_ERROR in master.emcys(frames, 3)
    sws = [t.statusword for t in master.tpdos(frames, 3)]
    states = [cia402.decode_statusword(s) for s in sws]
    assert State.FAULT_REACTION_ACTIVE in states and states[-1] == State.FAULT
    assert sws[-1] & cia402.SW_FOLLOWING_ERROR
    node = master.nodes[3]
    assert node.sdo[obj.ERROR_CODE].raw == obj.EMCY_FOLLOWING_ERROR
    assert node.sdo[obj.ERROR_REGISTER].raw & obj.ERR_REG_PROFILE
    assert node.sdo[obj.PREDEFINED_ERROR_FIELD][1].raw == obj.EMCY_FOLLOWING_ERROR
    # the other drives are not affected
    assert cia402.decode_statusword(master.tpdos(frames, 1)[-1].statusword) == State.OPERATION_ENABLED
    # fault reset: bits 0-3 kept, bit 7 rising (0x0F -> 0x8F)
    f = master.cycle({3: 0x8F})
    assert cia402.decode_statusword(master.tpdos(f, 3)[-1].statusword) == State.SWITCH_ON_DISABLED
    assert 0x0000 in master.emcys(f, 3)
    assert node.sdo[obj.ERROR_REGISTER].raw == 0 and node.sdo[obj.ERROR_CODE].raw == 0


def test_heartbeats_at_the_configured_period(rig_factory):
    master, adapter, rig = rig_factory()
    master.nodes[2].sdo[obj.PRODUCER_HEARTBEAT_TIME].raw = 50
    master.send(obj.COB_NMT, pdo.encode_nmt(obj.NMT_START, 0))
    master.barrier()
    master.frames()
    per_sync = []
    for _ in range(60):  # 600 ms of emulated time at 10 ms per SYNC
        f = master.cycle()
        per_sync.append({n: sum(1 for m in f if m.arbitration_id == pdo.heartbeat_cob_id(n)) for n in master.ids})
    hb1 = [k for k, c in enumerate(per_sync) if c[1]]
    hb2 = [k for k, c in enumerate(per_sync) if c[2]]
    assert len(hb1) == 6 and all(b - a == 10 for a, b in zip(hb1, hb1[1:]))  # 100 ms (robot drive.heartbeat_ms)
    assert len(hb2) == 12 and all(b - a == 5 for a, b in zip(hb2, hb2[1:]))  # 50 ms as written


def test_heartbeat_carries_the_nmt_state(rig_factory):
    master, adapter, rig = rig_factory()
    for _ in range(10):
        f = master.cycle()
    states = {bytes(m.data) for m in f if m.arbitration_id == 0x701}
    assert states == {bytes([obj.NMT_STATE_PRE_OPERATIONAL])}
    master.send(obj.COB_NMT, pdo.encode_nmt(obj.NMT_STOP, 1))
    frames = []
    for _ in range(10):
        frames += master.cycle()
    assert {bytes(m.data) for m in frames if m.arbitration_id == 0x701} == {bytes([obj.NMT_STATE_STOPPED])}
    assert not master.tpdos(frames, 1)


def test_nmt_reset_gives_boot_up_and_restores_comm_defaults(rig_factory):
    master, adapter, rig = rig_factory()
    node = master.nodes[4]
    node.sdo[obj.PRODUCER_HEARTBEAT_TIME].raw = 20
    node.sdo[obj.TPDO1_COMMUNICATION][1].raw = pdo.tpdo1_cob_id(4) | obj.COB_ID_INVALID
    master.frames()
    master.send(obj.COB_NMT, pdo.encode_nmt(obj.NMT_RESET_COMMUNICATION, 4))
    master.barrier()
    f = master.frames()
    assert [(m.arbitration_id, bytes(m.data)) for m in f] == [(0x704, b"\x00")]
    assert node.sdo[obj.PRODUCER_HEARTBEAT_TIME].raw == 100
    assert node.sdo[obj.TPDO1_COMMUNICATION][1].raw == pdo.tpdo1_cob_id(4)
    assert adapter.nmt_state(4) == obj.NMT_STATE_PRE_OPERATIONAL
    # reset node: also the application (drive state machine, modes)
    start_and_enable(master, adapter)
    assert adapter.drive(4).state == State.OPERATION_ENABLED
    master.send(obj.COB_NMT, pdo.encode_nmt(obj.NMT_RESET_NODE, 0))
    master.barrier()
    f = master.frames()
    assert sorted((m.arbitration_id, bytes(m.data)) for m in f) == [(0x700 + n, b"\x00") for n in master.ids]
    assert adapter.drive(4).state == State.SWITCH_ON_DISABLED
    assert node.sdo[obj.MODES_OF_OPERATION_DISPLAY].raw == 0


def test_master_heartbeat_loss_triggers_the_6007_reaction(rig_factory):
    master, adapter, rig = rig_factory()
    start_and_enable(master, adapter)
    hb = pdo.heartbeat_cob_id(127)
    # no heartbeat of the master yet: no monitoring, however long
    frames = []
    for _ in range(40):
        frames += master.cycle()
    assert obj.EMCY_HEARTBEAT not in master.emcys(frames, 1)
    master.nodes[2].sdo[obj.ABORT_CONNECTION_OPTION].raw = 2  # disable voltage on node 2, fault (1) elsewhere
    frames = []
    for k in range(20):
        if k % 5 == 0:
            master.send(hb, bytes([obj.NMT_STATE_OPERATIONAL]))
        frames += master.cycle()
    assert obj.EMCY_HEARTBEAT not in master.emcys(frames, 1)
    frames = []
    for _ in range(30):  # silent master for 300 ms > 250 ms (bus.master_heartbeat_timeout_ms)
        frames += master.cycle()
    assert master.emcys(frames, 1)[0] == obj.EMCY_HEARTBEAT
    assert cia402.decode_statusword(master.tpdos(frames, 1)[-1].statusword) == State.FAULT
    # 0x0F keeps coming but cannot re-enable from SWITCH ON DISABLED (a shutdown 0x06 is needed first)
    assert cia402.decode_statusword(master.tpdos(frames, 2)[-1].statusword) == State.SWITCH_ON_DISABLED
    assert master.nodes[1].sdo[obj.ERROR_CODE].raw == obj.EMCY_HEARTBEAT
    # the master comes back: the communication error clears on node 2 (EMCY 0x0000)
    master.send(hb, bytes([obj.NMT_STATE_OPERATIONAL]))
    f = master.cycle()
    assert 0x0000 in master.emcys(f, 2)


def test_rpdo_timeout_gives_8250(rig_factory):
    master, adapter, rig = rig_factory()
    start_and_enable(master, adapter)
    master.nodes[1].sdo[obj.RPDO1_COMMUNICATION][obj.PDO_EVENT_TIMER].raw = 30
    master.cycle()  # arms the monitor
    frames = []
    for _ in range(5):
        for nid in (2, 3, 4):
            master.rpdo(nid, 0x0F)
        master.send(obj.COB_SYNC, b"")
        master.barrier()
        frames += master.frames()
    assert obj.EMCY_RPDO_TIMEOUT in master.emcys(frames, 1)
    assert obj.EMCY_RPDO_TIMEOUT not in master.emcys(frames, 2)


def test_bad_frames_answered_as_a_drive_would(rig_factory):
    master, adapter, rig = rig_factory()
    start_and_enable(master, adapter)
    node = master.nodes[1]
    ignored0 = node.sdo[obj.DIAGNOSTICS][obj.DIAG_FRAMES_IGNORED].raw
    master.send(pdo.rpdo1_cob_id(1), b"\x0f\x00\x00")  # 3 bytes
    master.send(0x7F0, b"\x01\x02")  # nobody's COB-ID
    master.send(pdo.sdo_rx_cob_id(1), b"\x40")  # short SDO request
    master.send(obj.COB_SYNC, b"\x01\x02\x03")  # SYNC of a wrong length
    master.barrier()
    f = master.frames()
    assert obj.EMCY_PDO_LENGTH in master.emcys(f, 1) and obj.EMCY_SYNC_LENGTH in master.emcys(f, 2)
    assert all(len(m.data) == 8 for m in f if 0x081 <= m.arbitration_id <= 0x0FF)
    assert node.sdo[obj.DIAGNOSTICS][obj.DIAG_PDO_LENGTH_ERRORS].raw == 1
    assert node.sdo[obj.DIAGNOSTICS][obj.DIAG_FRAMES_IGNORED].raw == ignored0 + 3
    # out-of-range target (0x607D min is 0): ignored, counted, EMCY 0x8612, bit 11, still enabled
    f = master.cycle(targets={1: -1000})
    assert obj.EMCY_REFERENCE_LIMIT in master.emcys(f, 1)
    t = master.tpdos(f, 1)[-1]
    assert t.statusword & cia402.SW_INTERNAL_LIMIT
    assert cia402.decode_statusword(t.statusword) == State.OPERATION_ENABLED
    assert node.sdo[obj.DIAGNOSTICS][obj.DIAG_REFERENCE_LIMIT].raw == 1
    assert adapter.consistent() == ""


def test_fault_hooks_over_sdo(rig_factory):
    master, adapter, rig = rig_factory()
    start_and_enable(master, adapter)
    hooks1, hooks2, hooks3 = (master.nodes[n].sdo[obj.TEST_HOOKS] for n in (1, 2, 3))
    hooks1[obj.HOOK_TPDO_DROP_PER_MILLE].raw = 1000
    hooks2[obj.HOOK_TPDO_DELAY_CYCLES].raw = 2
    hooks3[obj.HOOK_RAISE_FAULT].raw = 0x2310
    f = master.cycle()
    assert not master.tpdos(f, 1) and not master.tpdos(f, 2)  # dropped / still in the delay line
    assert master.emcys(f, 3) == [0x2310]
    frames = []
    for _ in range(3):
        frames += master.cycle()
    assert not master.tpdos(frames, 1) and len(master.tpdos(frames, 2)) == 2  # 2 cycles late
    assert master.nodes[1].sdo[obj.DIAGNOSTICS][obj.DIAG_TPDO_DROPPED].raw == 4
    hooks1[obj.HOOK_HEARTBEAT_STOP].raw = 1
    hooks1[obj.HOOK_TPDO_DROP_PER_MILLE].raw = 0
    frames = []
    for _ in range(20):
        frames += master.cycle()
    assert not [m for m in frames if m.arbitration_id == 0x701]
    assert len([m for m in frames if m.arbitration_id == 0x702]) == 2
    # frozen encoder: the reported position stops while the motor moves
    master.nodes[4].sdo[obj.TEST_HOOKS][obj.HOOK_FREEZE_ENCODER].raw = 1
    x = master.target[4]
    pos = [master.tpdos(master.cycle(targets={4: x + 30 * k}), 4)[-1].position_actual for k in range(1, 6)]
    assert len(set(pos)) == 1 and adapter.drive(4).x > pos[0] + 50
    with pytest.raises(canopen.SdoAbortedError):
        hooks2[obj.HOOK_TPDO_DROP_PER_MILLE].raw = 1001


def test_free_running_sync_loss_gives_8700(rig_factory):
    master, adapter, rig = rig_factory(mode=FREE_RUNNING)
    for n in master.ids:
        master.nodes[n].sdo[obj.COMMUNICATION_CYCLE_PERIOD].raw = 10_000
    master.nodes[1].sdo[obj.ABORT_CONNECTION_OPTION].raw = 0  # EMCY only; node 2 keeps 1 (fault)
    master.send(obj.COB_NMT, pdo.encode_nmt(obj.NMT_START, 0))
    master.send(obj.COB_SYNC, b"")
    master.barrier()
    master.frames()
    adapter.tick()
    adapter.tick()  # 20 ms without SYNC > 1.5 x 10 ms
    master.barrier()
    f = master.frames()
    assert obj.EMCY_SYNC_LOSS in master.emcys(f, 1) and obj.EMCY_SYNC_LOSS in master.emcys(f, 2)
    for _ in range(3):  # drive.fault_reaction_cycles = 2
        adapter.tick()
    assert adapter.drive(2).state == State.FAULT and adapter.drive(1).state == State.SWITCH_ON_DISABLED
    master.send(obj.COB_SYNC, b"")
    master.barrier()
    f = master.frames()
    assert 0x0000 in master.emcys(f, 1) and 0x0000 not in master.emcys(f, 2)  # a fault needs its reset


def test_free_running_timeouts_measure_from_the_arrival_not_from_the_last_tick(rig_factory):
    """A frame that arrives while the emulator's tick is late is stamped with the emulated time of its
    arrival: the master's heartbeat consumer (0x1016, 250 ms) expires no earlier than 250 ms after
    the heartbeat on the clock that ticks the drives, however late the tick before it ran."""
    from winch_emulator.rig import FreeRunningClock

    master, adapter, rig = rig_factory(mode=FREE_RUNNING)
    now_ns = [0]
    clock = FreeRunningClock(0.01, adapter._clock_tick, clock=lambda: now_ns[0])
    adapter._clock = clock  # ticked by hand below, as FreeRunningClock._run does: deadline_ns, then tick

    def tick_at(deadline_ms: int) -> list[int]:
        now_ns[0] = clock.deadline_ns = deadline_ms * 1_000_000
        adapter._clock_tick(clock.period_ns / 1e9)
        master.barrier()
        return master.emcys(master.frames(), 1)

    master.send(obj.COB_NMT, pdo.encode_nmt(obj.NMT_START, 0))
    master.barrier()
    tick_at(10)
    # The tick due at 20 ms has not run yet when the master's heartbeat arrives at 25 ms.
    now_ns[0] = 25_000_000
    master.send(pdo.heartbeat_cob_id(127), bytes([obj.NMT_STATE_OPERATIONAL]))
    master.barrier()
    lost_at = next(t for t in range(20, 400, 10) if obj.EMCY_HEARTBEAT in tick_at(t))
    # Stamped with the last tick's time (10 ms), the loss came at 270 ms: 245 ms after the heartbeat.
    assert lost_at - 25 >= 250 and lost_at == 280


def test_rig_with_the_plant_reports_rest_lengths_and_tower_tensions():
    robot = load_robot()
    rig = Rig(robot, seed=7, period_s=0.01)  # the real plant of winch_emulator/plant.py
    rest = rig.plant.rest_lengths(robot.start_pose)
    cpm = rig.scaling.counts_per_metre
    for i, d in enumerate(rig.drives):
        assert d.position == round(rest[i] * cpm)
    rig.sync()
    t = [pdo.decode_tpdo1(rig.tpdo_payload(i)) for i in range(rig.n)]
    for i in range(rig.n):
        assert t[i].position_actual == rig.drives[i].position
        assert abs(rig.scaling.units_to_tension(t[i].tension) - rig.tensions_N[i]) < 6 * 5.0 + 1.0  # noise 5 N
        assert rig.tensions_N[i] > 0.5 * robot.mass * robot.gravity / rig.n
    assert rig.write_hook(0, obj.HOOK_BREAK_CABLE, 1) == 0
    rig.advance()
    assert pdo.decode_tpdo1(rig.tpdo_payload(0)).tension == 0 and rig.tensions_N[0] == 0.0
