"""The emulated CiA 402 winch drive, pure: power state machine, CSP servo, error bookkeeping.

No bus, no clock: the CAN adapter hands it frames' contents and calls :meth:`Drive402.sync` on each
SYNC and :meth:`Drive402.advance` with the time that passes; both are deterministic.

Order within one cycle (can-protocol.md 1.7): at SYNC_k the drive latches the last controlword and
target received before it, runs the state machine, and the TPDO then samples the statusword (the
new state) and the position actual value (where the motor is now). During the period that follows
(:meth:`advance`) the motor moves from target_{k-1} to target_k, interpolated over 0x60C2, so a
target reaches the position feedback one cycle later.

Units: positions counts, velocities counts/s, accelerations counts/s^2, times s (the OD's ms are
converted by the adapter).

Motor model, as a CSP drive closes its loops: the position demand is the linear interpolation from
target_{k-1} to target_k over the interpolation period 0x60C2, and the velocity command is the
demand's own velocity (feedforward, (target_k - target_{k-1}) / period) plus a position correction
that closes the residual error with the first-order time constant ``drive.servo_time_constant_s``.
The motor's velocity is limited by 0x6080 and its acceleration by 0x60C5; the correction brakes no
later than the acceleration limit allows (no overshoot after a lag). So a target stream within the
limits is followed with a following error that vanishes at constant speed (only velocity changes
leave a transient, decaying with the time constant), and a stream beyond the limits lags more and
more until the following-error monitor trips. The controller needs to know none of this.

The following error 0x60F4 = position demand (the interpolated demand at the end of the elapsed
time) - actual; if its magnitude stays above 0x6065 for longer than 0x6066 the drive sets
statusword bit 13, sends EMCY 0x8611 and faults.

Errors: ``errors`` holds the active error codes in the order they appeared. A new code sends its
EMCY (queued in ``emcy_out`` as (code, error register)); when the last one clears, EMCY 0x0000.
0x1001, 0x1003 and 0x603F are derived from the same bookkeeping so they cannot disagree.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from protocol import cia402
from protocol import objects as obj
from protocol.cia402 import Command, State

_I32_MIN, _I32_MAX = -(2**31), 2**31 - 1


@dataclass
class DriveParams:
    """The drive's parameters (the 0x6000 objects an SDO client may write), in counts and seconds."""

    period_s: float = 0.010  # 0x60C2 interpolation period = time per SYNC in lockstep
    max_speed: float = 41722.0  # 0x6080, counts/s
    max_accel: float = 83443.0  # 0x60C5, counts/s^2
    quick_stop_decel: float = 166886.0  # 0x6085, counts/s^2
    profile_decel: float = 166886.0  # 0x6084, counts/s^2 (halt)
    servo_time_constant_s: float = 0.004
    following_error_window: int = 2086  # 0x6065 counts; 0 or 0xFFFFFFFF = off
    following_error_timeout_ms: int = 20  # 0x6066
    position_window: int = 42  # 0x6067 counts, statusword bit 10
    quick_stop_option: int = 2  # 0x605A
    fault_reaction_option: int = 2  # 0x605E: 0 brake at once, else ramp at 0x6085
    abort_connection_option: int = 1  # 0x6007: 0 none, 1 fault, 2 disable voltage, 3 quick stop
    fault_reaction_cycles: int = 2
    position_limit_min: int = 0  # 0x607D:1
    position_limit_max: int = _I32_MAX  # 0x607D:2

    def copy(self) -> "DriveParams":
        return DriveParams(**self.__dict__)


@dataclass
class DriveCounters:
    rpdo_received: int = 0
    pdo_length_errors: int = 0
    reference_limit: int = 0
    syncs: int = 0


class Drive402:
    """One CiA 402 drive in CSP (mode 8). ``position_counts``: where the motor is at power-up."""

    MAX_HISTORY = obj.PREDEFINED_ERROR_FIELD_LENGTH
    SUPPORTED_MODES = (obj.MODE_NONE, obj.MODE_CSP)

    def __init__(self, params: DriveParams, position_counts: float = 0.0) -> None:
        self.defaults = params.copy()
        self.params = params.copy()
        self.x = float(position_counts)  # motor position, counts (true, not quantised)
        self.v = 0.0  # counts/s
        self.counters = DriveCounters()
        self.emcy_out: list[tuple[int, int]] = []
        self.transitions: list[int] = []  # numbers of the transitions taken, oldest first (bounded)
        self.errors: dict[int, None] = {}
        self.history: list[int] = []  # 0x1003, newest first
        self.error_code = 0  # 0x603F
        self._power_up()

    # --- power-up and reset ----------------------------------------------------------------------
    def _power_up(self) -> None:
        self.state = State.START
        self.controlword = 0
        self._cw_pending = 0
        self._prev_cw = 0
        self.target = int(round(self.x))
        self._target_pending = self.target
        self._demand_start = self.x
        self._demand_end = self.x
        self._elapsed = 0.0
        self.mode_requested = obj.MODE_NONE
        self.mode_display = obj.MODE_NONE
        self.following_error = 0
        self._fe_timer = 0.0
        self.fe_flag = False
        self.limit_active = False
        self.fault_code = 0
        self._fr_left = 0
        self._take(cia402.T0_START)
        self._take(cia402.T1_SELF_TEST_DONE)  # the self test of an emulated drive passes at once

    def reset_application(self) -> None:
        """NMT reset node: parameters back to their power-on values, state machine restarts, errors cleared.

        The motor does not move (an absolute encoder keeps its position across a reset).
        """
        self.params = self.defaults.copy()
        self.errors.clear()
        self.error_code = 0
        self.emcy_out.clear()
        self.v = 0.0
        self._power_up()

    def _take(self, t: cia402.Transition) -> None:
        self.state = t.target
        self.transitions.append(t.number)
        if len(self.transitions) > 64:
            del self.transitions[:32]

    # --- inputs ------------------------------------------------------------------------------------
    def receive_rpdo(self, controlword: int, target: int) -> None:
        """RPDO1 contents; applied at the next SYNC. A target outside 0x607D is ignored (EMCY 0x8612)."""
        self.counters.rpdo_received += 1
        self._cw_pending = int(controlword) & 0xFFFF
        if self.params.position_limit_min <= target <= self.params.position_limit_max:
            self._target_pending = int(target)
            if self.limit_active:
                self.limit_active = False
                self.clear_error(obj.EMCY_REFERENCE_LIMIT)
        else:
            self.counters.reference_limit += 1
            self.limit_active = True
            self.add_error(obj.EMCY_REFERENCE_LIMIT)
        self.clear_error(obj.EMCY_PDO_LENGTH)

    def pdo_length_error(self) -> None:
        """An RPDO of the wrong length arrived: not processed, counted, EMCY 0x8210 (until a good one)."""
        self.counters.pdo_length_errors += 1
        self.add_error(obj.EMCY_PDO_LENGTH)

    def write_controlword(self, controlword: int) -> None:
        """A controlword written over SDO; acts at the next SYNC like one from the RPDO."""
        self._cw_pending = int(controlword) & 0xFFFF

    def write_target(self, target: int) -> bool:
        """A target written over SDO; False (and nothing changes) when it lies outside 0x607D."""
        if not self.params.position_limit_min <= target <= self.params.position_limit_max:
            return False
        self._target_pending = int(target)
        return True

    def request_mode(self, mode: int) -> int:
        """0x6060 written: 0 if accepted (0x6061 echoes it at the next SYNC), else an SDO abort code.

        Accepted in every state, OPERATION ENABLED included: CiA 402 lets the master switch the mode
        of operation at any time and the drive reports the mode it runs in 0x6061 (canopen's
        ``BaseNode402`` relies on this: its homing switches to mode 6 and back while enabled). The
        switch takes effect at the next SYNC: leaving CSP while enabled, the motor ramps down at
        0x6084 and holds (statusword bit 12 clears); entering CSP, it follows the targets from
        where it stands (the demand restarts at the motor position). Only unsupported modes are
        refused (0x06090030, value range).
        """
        if mode not in self.SUPPORTED_MODES:
            return obj.ABORT_VALUE_RANGE
        self.mode_requested = int(mode)
        return 0

    # --- errors ----------------------------------------------------------------------------------
    @property
    def error_register(self) -> int:
        """0x1001 from the active errors: bit 0 whenever any is active, plus the class bit of each."""
        reg = 0
        for code in self.errors:
            reg |= obj.ERR_REG_GENERIC | obj.error_register_bits(code)
        return reg

    def add_error(self, code: int) -> None:
        """Activate an error code: EMCY, 0x1003 entry and 0x603F on its first occurrence."""
        if code in self.errors:
            return
        self.errors[code] = None
        self.history.insert(0, code)
        del self.history[self.MAX_HISTORY :]
        self.error_code = code
        self.emcy_out.append((code, self.error_register))

    def clear_error(self, code: int) -> None:
        """Deactivate an error code (not the fault's own code while the drive is in fault)."""
        if code not in self.errors:
            return
        if code == self.fault_code and self.state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
            return
        del self.errors[code]
        if not self.errors:
            self.error_code = 0
            self.emcy_out.append((obj.EMCY_NO_ERROR, 0))

    def clear_history(self) -> None:
        """0x1003:0 written with 0."""
        self.history.clear()

    def raise_fault(self, code: int) -> None:
        """A drive fault: transition 13 to FAULT REACTION ACTIVE (if not already in fault) and EMCY."""
        code = int(code) & 0xFFFF
        if code == 0:
            return
        if self.state in cia402.FAULT_TRANSITION_SOURCES:
            self.fault_code = code
            self._fr_left = max(0, int(self.params.fault_reaction_cycles))
            self._take(cia402.t13_fault(self.state))
        self.add_error(code)

    def abort_connection(self, code: int) -> None:
        """Heartbeat, RPDO or SYNC loss: EMCY ``code`` and the 0x6007 reaction."""
        option = self.params.abort_connection_option
        if option == 1:
            self.raise_fault(code)
            return
        self.add_error(code)
        if option == 2:
            self._command(Command.DISABLE_VOLTAGE)
        elif option == 3:
            self._command(Command.QUICK_STOP)

    # --- the SYNC event --------------------------------------------------------------------------
    def sync(self) -> None:
        """SYNC: echo the mode, latch the last RPDO, run the commanded transitions."""
        self.counters.syncs += 1
        self.mode_display = self.mode_requested
        cw = self._cw_pending
        prev, self.controlword = self.controlword, cw
        self._prev_cw = prev
        new_target = self._target_pending
        if cia402.fault_reset_edge(prev, cw) and self.state == State.FAULT:
            self._fault_reset()
        else:
            self._command(cia402.decode_command(cw))
        # Interpolate from the previous target to the new one over the coming period.
        if self.following:
            self._demand_start = self._demand_end
            self._demand_end = float(new_target)
        else:
            self._demand_start = self._demand_end = self.x
        self.target = new_target
        self._elapsed = 0.0

    def _command(self, command: Command) -> None:
        # Two passes: 0x0F from READY TO SWITCH ON is transition 3 then 4 in the same cycle.
        for _ in range(2):
            t = cia402.TRANSITIONS.get((self.state, command))
            if t is None:
                return
            if t.condition == "qs_stays" and not cia402.quick_stop_stays(self.params.quick_stop_option):
                return
            entering_enabled = t.target == State.OPERATION_ENABLED
            self._take(t)
            if entering_enabled:
                # The motor holds where it is until the first target of this enable (no jump inside the drive).
                self._demand_start = self._demand_end = self.x
                self._fe_timer = 0.0
            if t.target == State.QUICK_STOP_ACTIVE and self.params.quick_stop_option in (0, -1):
                self._take(cia402.T12_QUICK_STOP_DONE)  # 0 / -1: disable drive at once
                self.v = 0.0
                return

    def _fault_reset(self) -> None:
        self._take(cia402.TRANSITIONS[(State.FAULT, Command.FAULT_RESET)])
        code, self.fault_code = self.fault_code, 0
        self.fe_flag = False
        self._fe_timer = 0.0
        if code:
            self.clear_error(code)
        self.clear_error(obj.EMCY_FOLLOWING_ERROR)

    # --- physics over a period -------------------------------------------------------------------
    @property
    def following(self) -> bool:
        """True while the drive follows the CSP command value (statusword bit 12)."""
        return (
            self.state == State.OPERATION_ENABLED
            and self.mode_display == obj.MODE_CSP
            and not self.controlword & cia402.CW_HALT
        )

    def advance(self, dt: float) -> None:
        """Let ``dt`` seconds pass: servo, ramps, the fault reaction and the following-error monitor."""
        if not dt > 0:
            return
        p = self.params
        tau = max(0.0, p.servo_time_constant_s)
        h_max = min(0.001, tau / 4.0) if tau > 0 else 0.001
        n = max(1, int(math.ceil(dt / h_max - 1e-9)))
        h = dt / n
        state = self.state
        if self.following:
            T = p.period_s if p.period_s > 0 else dt
            d0, d1 = self._demand_start, self._demand_end
            v_interp = (d1 - d0) / T
            for _ in range(n):
                # demand and its velocity at the start of the sub-step (the loop acts on what it sees)
                frac = self._elapsed / T
                if frac >= 1.0:
                    demand, v_ff = d1, 0.0
                else:
                    demand, v_ff = d0 + (d1 - d0) * frac, v_interp
                self._servo_step(demand, v_ff, tau, h)
                self._elapsed += h
            frac = self._elapsed / T
            demand = d1 if frac >= 1.0 else d0 + (d1 - d0) * frac
            fe = demand - self.x
            self.following_error = int(max(_I32_MIN, min(_I32_MAX, round(fe))))
            self._monitor_following_error(abs(fe), dt)
            return
        self.following_error = 0
        self._fe_timer = 0.0
        if state == State.OPERATION_ENABLED:  # halt or no CSP mode: ramp down and hold
            self._ramp_down(p.profile_decel, dt, n)
        elif state == State.QUICK_STOP_ACTIVE:
            self._ramp_down(p.quick_stop_decel, dt, n)
            if self.v == 0.0 and not cia402.quick_stop_stays(p.quick_stop_option):
                self._take(cia402.T12_QUICK_STOP_DONE)
        elif state == State.FAULT_REACTION_ACTIVE:
            if p.fault_reaction_option == 0:
                self.v = 0.0  # the holding brake closes at once
            else:
                self._ramp_down(p.quick_stop_decel, dt, n)
            if self._fr_left <= 0:
                self.v = 0.0  # end of the reaction: power off, brake closed
                self._take(cia402.T14_FAULT_REACTION_DONE)
            self._fr_left -= 1
        else:
            self.v = 0.0  # power stage off: the holding brake keeps the drum
        self._demand_start = self._demand_end = self.x

    def _servo_step(self, demand: float, v_ff: float, tau: float, h: float) -> None:
        """One sub-step of the loop: velocity command = feedforward + correction, then the limits."""
        p = self.params
        e = demand - self.x
        ae = abs(e)
        # The correction closes the residual error with time constant tau, but never faster than a
        # stop under the acceleration limit allows: after a lag (a demand beyond the limits) the motor
        # arrives at the demand instead of overshooting it.
        corr = ae / tau if tau > 0 else ae / h
        brake = math.sqrt(2.0 * p.max_accel * ae)
        if brake < corr:
            corr = brake
        v_des = v_ff + math.copysign(corr, e)
        if v_des > p.max_speed:
            v_des = p.max_speed
        elif v_des < -p.max_speed:
            v_des = -p.max_speed
        dv = v_des - self.v
        lim = p.max_accel * h
        if dv > lim:
            dv = lim
        elif dv < -lim:
            dv = -lim
        self.v += dv
        self.x += self.v * h

    def _ramp_down(self, decel: float, dt: float, n: int) -> None:
        h = dt / n
        for _ in range(n):
            if self.v == 0.0:
                return
            dv = decel * h
            if abs(self.v) <= dv:
                self.x += 0.5 * self.v * h
                self.v = 0.0
            else:
                self.v -= math.copysign(dv, self.v)
                self.x += self.v * h

    def _monitor_following_error(self, afe: float, dt: float) -> None:
        window = self.params.following_error_window
        if window in (0, obj.FOLLOWING_ERROR_WINDOW_OFF) or afe <= window:
            self._fe_timer = 0.0
            return
        self._fe_timer += dt
        if self._fe_timer * 1000.0 > self.params.following_error_timeout_ms + 1e-9:
            self.fe_flag = True
            self.raise_fault(obj.EMCY_FOLLOWING_ERROR)

    # --- outputs ---------------------------------------------------------------------------------
    @property
    def statusword(self) -> int:
        s = self.state
        sw = cia402.STATE_STATUSWORD[s] | cia402.SW_REMOTE
        if s != State.NOT_READY_TO_SWITCH_ON:
            sw |= cia402.SW_VOLTAGE_ENABLED
        if self.errors and s not in (State.FAULT, State.FAULT_REACTION_ACTIVE):
            sw |= cia402.SW_WARNING
        if self.limit_active:
            sw |= cia402.SW_INTERNAL_LIMIT
        if self.fe_flag:
            sw |= cia402.SW_FOLLOWING_ERROR
        if self.following:
            sw |= cia402.SW_FOLLOWS_COMMAND
            if abs(self.target - self.x) <= self.params.position_window:
                sw |= cia402.SW_TARGET_REACHED
        elif s in (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE) and self.v == 0.0:
            sw |= cia402.SW_TARGET_REACHED  # halted / quick-stopped and standing still
        return sw

    @property
    def position_demand(self) -> int:
        """0x6062, counts: the interpolated demand now (the latched target once the period is over)."""
        T = self.params.period_s
        d0, d1 = self._demand_start, self._demand_end
        demand = d1 if not T > 0 or self._elapsed >= T else d0 + (d1 - d0) * (self._elapsed / T)
        return int(max(_I32_MIN, min(_I32_MAX, round(demand))))

    @property
    def position(self) -> int:
        """The true motor position rounded to counts (the encoder model adds freezing)."""
        return int(max(_I32_MIN, min(_I32_MAX, round(self.x))))

    @property
    def velocity(self) -> int:
        """0x606C, counts/s."""
        return int(max(_I32_MIN, min(_I32_MAX, round(self.v))))

    def take_emcy(self) -> list[tuple[int, int]]:
        """The EMCYs queued since the last call, oldest first."""
        out, self.emcy_out = self.emcy_out, []
        return out

    def consistent(self) -> str:
        """An empty string when the drive's bookkeeping is self-consistent, else what is not (for tests)."""
        if self.state not in STATES_REACHABLE:
            return f"state {self.state!r}"
        if bool(self.errors) != bool(self.error_register):
            return "error register disagrees with active errors"
        if self.errors and self.error_code not in self.errors and self.error_code != self.history[0]:
            return "0x603F is neither active nor the newest history entry"
        if not self.errors and self.error_code != 0:
            return "0x603F non-zero without an active error"
        if self.state in (State.FAULT, State.FAULT_REACTION_ACTIVE) and self.fault_code not in self.errors:
            return "in fault without its code active"
        if cia402.decode_statusword(self.statusword) != self.state:
            return "statusword does not decode to the state"
        if not (math.isfinite(self.x) and math.isfinite(self.v)):
            return "non-finite motor state"
        return ""


STATES_REACHABLE = frozenset(s for s in State if s != State.START)
