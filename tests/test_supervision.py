"""The CiA 402 master's cyclic logic against a fake TPDO cache (no bus)."""

from collections import deque

from controller.loop.supervision import DONE, ENABLING, QUICK_STOP, RUNNING, SHUTDOWN, DriveGroup, Limits
from protocol.cia402 import CW_FAULT_RESET, CW_QUICK_STOP, STATE_STATUSWORD, SW_TARGET_REACHED, State
from protocol import objects as obj


class FakeIO:
    def __init__(self, n=4):
        self.n = n
        self.statusword = [STATE_STATUSWORD[State.SWITCH_ON_DISABLED]] * n
        self.tpdo_cycle = [0] * n
        self.hb_cycle = [0] * n
        self.hb_count = [1] * n
        self.hb_state = [obj.NMT_STATE_OPERATIONAL] * n
        self.emcy = deque()
        self.cycle = 0

    def tpdo_age(self, i):
        return self.cycle - self.tpdo_cycle[i]

    def hb_age_ms(self, i, period_s):
        return (self.cycle - self.hb_cycle[i]) * period_s * 1000.0

    def at(self, k, fresh=True):
        self.cycle = k
        if fresh:
            self.tpdo_cycle = [k] * self.n
            if k % 10 == 0:
                self.hb_cycle = [k] * self.n


def drive_like_a_drive(io, group):
    """Advance each fake drive by the command it got (one transition per cycle, as a drive does)."""
    for i, cw in enumerate(group.controlword):
        st = {0x06: State.READY_TO_SWITCH_ON, 0x07: State.SWITCHED_ON, 0x0F: State.OPERATION_ENABLED}.get(cw & 0x8F)
        cur = [s for s, w in STATE_STATUSWORD.items() if w == io.statusword[i]][0]
        if cw & 0x8F == 0x0F and cur == State.READY_TO_SWITCH_ON:
            st = State.SWITCHED_ON
        if st is not None:
            io.statusword[i] = STATE_STATUSWORD[st]


def enabled_group():
    io, g = FakeIO(), DriveGroup([1, 2, 3, 4], Limits(tpdo_timeout_cycles=3, heartbeat_timeout_ms=300), period_s=0.01)
    for k in range(10):
        io.at(k)
        g.step(k, io)
        drive_like_a_drive(io, g)
        if g.phase == RUNNING:
            break
    return io, g, k


def test_enabling_walks_each_state_machine_with_the_op_table():
    io, g = FakeIO(), DriveGroup([1, 2, 3, 4], period_s=0.01)
    seen = []
    for k in range(6):
        io.at(k)
        g.step(k, io)
        seen.append(g.controlword[0])
        drive_like_a_drive(io, g)
    assert seen[:3] == [0x06, 0x07, 0x0F]  # shutdown, switch on, enable operation
    assert g.phase == RUNNING and g.enabled_cycle == 3


def test_fault_reset_gives_a_rising_edge():
    io, g = FakeIO(), DriveGroup([1, 2, 3, 4], period_s=0.01)
    g.controlword[0] = CW_FAULT_RESET  # as if bit 7 was still set from before
    io.statusword[0] = STATE_STATUSWORD[State.FAULT]
    io.at(0)
    g.step(0, io)
    assert not g.controlword[0] & CW_FAULT_RESET  # 0 first
    io.at(1)
    g.step(1, io)
    assert g.controlword[0] & CW_FAULT_RESET      # then the edge
    assert g.phase == ENABLING


def test_one_faulted_drive_quick_stops_all_in_the_same_step():
    io, g, k = enabled_group()
    io.at(k + 1)
    io.statusword[2] = STATE_STATUSWORD[State.FAULT_REACTION_ACTIVE]
    g.step(k + 1, io)
    assert g.phase == QUICK_STOP and g.quick_stop_cycle == k + 1
    assert all(not cw & CW_QUICK_STOP for cw in g.controlword)
    assert g.faults[0].node == 3


def test_emcy_stale_tpdo_and_lost_heartbeat_each_stop_the_group():
    io, g, k = enabled_group()
    io.at(k + 1)
    io.emcy.append((1, 0x2310, 0x03, k + 1))
    g.step(k + 1, io)
    assert g.phase == QUICK_STOP and "EMCY 0x2310" in g.faults[0].reason

    io, g, k = enabled_group()
    for j in range(1, 4):
        io.at(k + j)
        io.tpdo_cycle[0] = k  # drive 1 falls silent
        g.step(k + j, io)
    assert g.phase == RUNNING  # 3 cycles old: still tolerated
    io.at(k + 4)
    io.tpdo_cycle[0] = k
    g.step(k + 4, io)
    assert g.phase == QUICK_STOP and g.faults[0].node == 1

    io, g, k = enabled_group()
    last = io.hb_cycle[3]
    for j in range(1, 40):
        io.at(k + j)
        io.hb_cycle[3] = last
        g.step(k + j, io)
        if g.phase != RUNNING:
            break
    assert g.faults[0].node == 4 and "heartbeat" in g.faults[0].reason
    assert (io.cycle - last) * 10 > 300 and (io.cycle - last - 1) * 10 <= 300


def test_quick_stop_ends_in_disable_voltage_once_every_drive_stopped():
    io, g, k = enabled_group()
    io.at(k + 1)
    io.statusword[0] = STATE_STATUSWORD[State.FAULT]
    g.step(k + 1, io)
    # still ramping down (statusword bit 10 clear): the power stays on, the quick stop goes on
    io.statusword = [STATE_STATUSWORD[State.FAULT]] + [STATE_STATUSWORD[State.QUICK_STOP_ACTIVE]] * 3
    io.at(k + 2)
    g.step(k + 2, io)
    assert g.phase == QUICK_STOP
    # standing still (target reached): disable voltage
    io.statusword = [STATE_STATUSWORD[State.FAULT]] + [STATE_STATUSWORD[State.QUICK_STOP_ACTIVE] | SW_TARGET_REACHED] * 3
    io.at(k + 3)
    g.step(k + 3, io)
    assert g.phase == DONE and all(cw & 0x02 == 0 for cw in g.controlword)  # disable voltage


def test_shutdown_is_a_controlled_end():
    io, g, k = enabled_group()
    g.request_shutdown(k, "finished")
    assert g.phase == SHUTDOWN
    io.at(k + 1)
    g.step(k + 1, io)
    assert all(cw & 0x87 == 0x06 for cw in g.controlword)  # shutdown: bits 2,1 set, 0 and 7 clear
    io.statusword = [STATE_STATUSWORD[State.READY_TO_SWITCH_ON]] * 4
    io.at(k + 2)
    g.step(k + 2, io)
    assert g.phase == DONE and g.stop_reason == "finished" and g.faults == []


def _paced_group():
    io, g = FakeIO(), DriveGroup([1, 2, 3, 4], Limits(tpdo_timeout_cycles=5, tpdo_timeout_s=0.1, wall_clock=True,
                                                      heartbeat_timeout_ms=300), period_s=0.01)
    t = 0.0
    for k in range(10):
        io.at(k)
        g.step(k, io, now_s=t)
        drive_like_a_drive(io, g)
        t += 0.01
        if g.phase == RUNNING:
            break
    return io, g, k, t


def test_paced_tpdo_timeout_needs_both_the_cycles_and_the_wall_clock_floor():
    # A drive silent for 8 SYNCs sent 10 ms apart (80 ms): a late emulator thread, not a lost drive.
    io, g, k, t = _paced_group()
    for j in range(1, 9):
        io.at(k + j, fresh=False)
        io.tpdo_cycle = [k + j] * 3 + [k]
        g.step(k + j, io, now_s=t + 0.01 * j)
    assert g.phase == RUNNING and not g.faults
    # ... but silent for 110 ms of wall time and more than 5 SYNCs: lost
    io.at(k + 11, fresh=False)
    io.tpdo_cycle = [k + 11] * 3 + [k]
    g.step(k + 11, io, now_s=t + 0.11)
    assert g.phase == QUICK_STOP and g.faults[0].node == 4 and "no TPDO for 11 cycles" in g.faults[0].reason


def test_paced_tpdo_timeout_ignores_a_stall_of_the_controller_itself():
    # 500 ms pass between two steps (the controller's process stalled) but only 2 SYNCs went out.
    io, g, k, t = _paced_group()
    io.at(k + 1, fresh=False)
    io.at(k + 2, fresh=False)
    g.step(k + 2, io, now_s=t + 0.5)
    assert g.phase == RUNNING and not g.faults


def test_paced_heartbeat_loss_on_the_wall_clock():
    io, g, k, t = _paced_group()
    hb = list(io.hb_cycle)
    # heartbeats stop; TPDOs keep coming. 35 cycles, 350 ms later on both clocks: lost.
    for j in range(1, 36):
        io.at(k + j)
        io.hb_cycle = list(hb)
        g.step(k + j, io, now_s=t + 0.01 * j)
        if g.faults:
            break
    assert g.faults and "heartbeat lost" in g.faults[0].reason
    assert 300 < (j + k - hb[0]) * 10 <= 320
