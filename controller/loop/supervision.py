"""The CiA 402 master: configuration over SDO, enabling, and cyclic supervision of every drive.

Configuration phase (:func:`configure_drives`; blocking SDO is fine here, nothing moves yet):
NMT reset communication -> wait for every boot-up -> per drive over SDO (canopen
:class:`~canopen.RemoteNode` on the packaged EDS): producer heartbeat 0x1017, consumer heartbeat
0x1016:1 of the master's heartbeat, interpolation period 0x60C2 = the cycle period, following-error
window / time-out 0x6065 / 0x6066, software position limits 0x607D, max speed 0x6080, quick-stop
deceleration 0x6085 and option 0x605A, mode 8 (CSP) in 0x6060 and wait for its echo in 0x6061 ->
NMT start. Every step is an event in the run folder.

Cyclic phase (:class:`DriveGroup`; no blocking call, no SDO, nothing from canopen's
``BaseNode402``): each cycle it decodes every cached statusword, drives each state machine one step
towards its target state with ros2_canopen's ``Op(set, reset)`` table applied to the cached
controlword (the fault-reset rising edge takes two cycles: bit 7 cleared, then set), and checks
every drive: TPDO age, heartbeat age and NMT state (canopen has no heartbeat consumer timeout,
#543), EMCY, FAULT / FAULT REACTION ACTIVE, the following-error bit 13, an unexpected exit from
OPERATION ENABLED.

Ages are kept on two clocks. The cycle count (SYNCs actually sent) is the only clock of a lockstep
rig, whose drives live on SYNC time. Paced (``Limits.wall_clock``), a drive is lost only when its
age exceeds the configured time-out on the wall clock (monotonic, sampled at each step, so one
period of resolution) **and** in executed cycles: a stall of the controller's own process, during
which it sent no SYNC and could read no frame, is not blamed on the drives, and an emulator or
notifier thread that falls behind for less than the wall-clock time-out is not a lost drive either.
For drives on their own clock the cycle age never exceeds the wall age, so the rule is the
wall-clock time-out, counted over the periods in which the controller was actually listening. On any of them **all** drives get the quick-stop command in the same cycle (so
no rope goes slack or overloads while the others keep pulling), and the group ends the run in a
controlled stop: quick-stop until every drive has stopped (or a time-out), then disable voltage.

A normal end (duration over) is also controlled: the targets are held and every drive is shut down
(OPERATION ENABLED -> READY TO SWITCH ON, transition 8).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from importlib import resources
from typing import Any, Callable, Sequence

from protocol import cia402
from protocol import objects as obj
from protocol.cia402 import COMMAND_OPS, Command, State
from protocol.errors import ConfigurationError  # noqa: F401 - raised here, and importable from here as before

# Phases of the group.
ENABLING, RUNNING, QUICK_STOP, SHUTDOWN, DONE = "enabling", "running", "quick_stop", "shutdown", "done"
# After a cable break with [safety] cable_break_response = "recover" (controller/loop/recovery.py): the
# broken cable's drive quick-stopped alone, the others enabled, following the recovery's targets.
RECOVERY = "recovery"

_CW_FR = cia402.CW_FAULT_RESET


#: TPDO time-out (paced runs): this many periods, but never less than the floor below.
TPDO_TIMEOUT_PERIODS = 5
TPDO_TIMEOUT_FLOOR_MS = 100.0


def tpdo_limits(period_s: float) -> tuple[int, float]:
    """(cycles, wall-clock s) of the TPDO time-out at a cycle period: ``TPDO_TIMEOUT_PERIODS`` periods
    of SYNCs without an answer, and ``max(TPDO_TIMEOUT_PERIODS * period, TPDO_TIMEOUT_FLOOR_MS)`` of
    wall time since the last TPDO (100 ms at 100 Hz..1 kHz: a bus or drive that stays silent that long
    is lost; a shared machine's scheduling hiccups of tens of ms are not)."""
    return TPDO_TIMEOUT_PERIODS, max(TPDO_TIMEOUT_PERIODS * period_s, TPDO_TIMEOUT_FLOOR_MS / 1000.0)


@dataclass
class Limits:
    """Supervision thresholds (converted from the robot description by the caller).

    ``tpdo_timeout_cycles``: SYNCs without an answer; ``tpdo_timeout_s``: wall-clock age of the last
    TPDO (checked only with ``wall_clock``); ``heartbeat_timeout_ms``: bus.drive_heartbeat_timeout_ms,
    on the cycle clock (executed cycles x period) and, with ``wall_clock``, on the wall clock too.
    """

    tpdo_timeout_cycles: int = 3       # a drive whose TPDO is older is lost
    heartbeat_timeout_ms: float = 300.0  # bus.drive_heartbeat_timeout_ms
    tpdo_timeout_s: float = 0.1
    wall_clock: bool = False           # paced runs: both clocks must agree that a drive is lost
    enable_timeout_cycles: int = 200    # enabling must finish within this
    stop_timeout_cycles: int = 200      # quick stop / shutdown must finish within this
    fault_resets: int = 3               # fault-reset attempts per drive while enabling


#: Fault kinds (cli.md: ``faults[].kind``). The first group are the safety supervision's
#: (controller/loop/safety.py; exit code 3 from ``cablebot run``), the rest the CiA 402 master's.
SAFETY_KINDS = ("slack", "overload", "cable-break", "encoder", "estimator", "capacity", "tpdo")
FAULT_KINDS = SAFETY_KINDS + ("heartbeat", "drive-fault")


@dataclass
class Fault:
    """One reason to stop: ``node`` the drive's node id (0 for a run-wide reason, null in JSON),
    ``kind`` one of :data:`FAULT_KINDS`, ``reason`` one line."""

    cycle: int
    node: int
    reason: str
    kind: str = "drive-fault"

    def to_dict(self) -> dict[str, Any]:
        return {"cycle": self.cycle, "node": self.node or None, "kind": self.kind, "reason": self.reason}


class DriveGroup:
    """State machines of ``n`` drives, driven from the cached statuswords of a :class:`controller.loop.can_io.CanIO`.

    After :meth:`step`, ``controlword[i]`` is what drive i gets this cycle, ``phase`` what the group is
    doing, ``state[i]`` the decoded CiA 402 state, ``faults`` every reason found (first = the cause),
    ``events`` the (cycle, kind, node, detail) tuples of this step for the recorder.
    """

    def __init__(self, node_ids: Sequence[int], limits: Limits | None = None,
                 quick_stop_option: int = 6, period_s: float = 0.01) -> None:
        self.period_s = float(period_s)
        self.node_ids = list(node_ids)
        self.n = len(self.node_ids)
        self.limits = limits or Limits()
        self.quick_stop_option = int(quick_stop_option)
        self.controlword = [0] * self.n
        self.state = [State.NOT_READY_TO_SWITCH_ON] * self.n
        self._sw = [0] * self.n       # this cycle's statuswords
        self._last_state = [None] * self.n
        self.target = [State.OPERATION_ENABLED] * self.n
        self.phase = ENABLING
        self.phase_cycle = 0          # cycle at which the phase began
        self.faults: list[Fault] = []
        self.events: list[tuple[int, str, int | None, Any]] = []
        self._resets = [0] * self.n
        self.stop_reason = ""
        self.quick_stop_cycle = -1    # cycle in which the quick stop was commanded
        self.recovering = -1          # in RECOVERY: the index of the broken cable's drive
        self.enabled_cycle = -1       # cycle in which all drives reported OPERATION ENABLED
        self._started = False
        # wall-clock arrival (monotonic s, at step resolution) of each drive's last TPDO / heartbeat,
        # detected from the cycle stamps the cache keeps
        self._tpdo_mark = [None] * self.n
        self._tpdo_wall = [0.0] * self.n
        self._hb_mark = [None] * self.n
        self._hb_wall = [0.0] * self.n
        self.now_s = 0.0
        self.lost = [False] * self.n  # declared lost (TPDO or heartbeat time-out): nothing to wait for
        # the load cells that send frames of their own (a CiA 404 node, a TPDO without the position):
        # wall-clock arrival of their last tension / heartbeat, as for the drives
        self._lc_mark = [None] * self.n
        self._lc_wall = [0.0] * self.n
        self._lchb_mark = [None] * self.n
        self._lchb_wall = [0.0] * self.n
        # cable i's load cell declared lost (its own TPDO or heartbeat timed out): not waited for either
        self.lc_lost = [False] * self.n

    # ---- phase control ---------------------------------------------------------------------------
    def _enter(self, phase: str, cycle: int) -> None:
        self.phase = phase
        self.phase_cycle = cycle

    def request_shutdown(self, cycle: int, reason: str = "finished") -> None:
        """A controlled end: hold the targets and shut every drive down."""
        if self.phase in (ENABLING, RUNNING):
            self.stop_reason = reason
            self._enter(SHUTDOWN, cycle)

    def quick_stop_all(self, cycle: int, reason: str, node: int = 0, kind: str = "drive-fault") -> None:
        """Quick-stop every drive in this cycle (idempotent; each drive's first reason is kept).

        Called from :meth:`step` (the drives' own faults) or after it, from the safety supervision
        (:mod:`controller.loop.safety`): then :meth:`refresh_controlwords` makes this very cycle's
        RPDOs carry the quick stop."""
        if any(f.node == node for f in self.faults) and self.phase in (QUICK_STOP, DONE):
            return  # this drive's fault is already known; its later symptoms add nothing
        self.faults.append(Fault(cycle, node, reason, kind))
        self.events.append((cycle, "fault", node or None, {"reason": reason, "kind": kind}))
        if self.phase in (QUICK_STOP, DONE):
            return
        self.stop_reason = "fault"
        self.quick_stop_cycle = cycle
        self.events.append((cycle, "quick_stop", None, {"reason": reason, "kind": kind}))
        self._enter(QUICK_STOP, cycle)

    def recover(self, cycle: int, reason: str, node: int, kind: str = "cable-break") -> None:
        """A cable break with the recovery response: quick-stop drive ``node`` alone in this cycle (its
        fault recorded as the cause), keep the others enabled (phase RECOVERY). A later fault of any
        other drive quick-stops every drive, as :meth:`quick_stop_all` always does."""
        if self.phase != RUNNING:
            return
        i = self.node_ids.index(node)
        self.faults.append(Fault(cycle, node, reason, kind))
        self.events.append((cycle, "fault", node, {"reason": reason, "kind": kind}))
        self.events.append((cycle, "quick_stop", node, {"reason": reason, "kind": kind, "drives": [node]}))
        self.stop_reason = "fault"
        self.quick_stop_cycle = cycle
        self.recovering = i
        self._enter(RECOVERY, cycle)

    def end_recovery(self, cycle: int, reason: str) -> None:
        """The recovery is over (the platform at rest at its target): stop every drive where it is (the
        quick stop of a drive at rest, then the power stage off with the holding brakes closed); no
        new fault: the cable break stays the run's."""
        if self.phase != RECOVERY:
            return
        self.events.append((cycle, "quick_stop", None, {"reason": reason, "kind": "recovered"}))
        self._enter(QUICK_STOP, cycle)

    def rearm(self, cycle: int) -> None:
        """After a stop for a fault (phase DONE), enable every drive again (the service's ``reset``, once
        its cause is gone): the faults are cleared (the caller keeps them), the drives' own FAULT is
        reset on the way (``_towards``), and enabling starts from the actual positions."""
        if self.phase != DONE:
            return
        self.faults.clear()
        self.lost = [False] * self.n
        self.lc_lost = [False] * self.n
        self._resets = [0] * self.n
        self.stop_reason = ""
        self.quick_stop_cycle = -1
        self.recovering = -1
        self.events.append((cycle, "rearm", None, {}))
        self._enter(ENABLING, cycle)

    @property
    def running(self) -> bool:
        return self.phase == RUNNING

    @property
    def done(self) -> bool:
        return self.phase == DONE

    # ---- checks ------------------------------------------------------------------------------------
    def _check(self, cycle: int, io: Any) -> None:
        lim = self.limits
        while io.emcy:
            i, code, register, c = io.emcy.popleft()
            nid = self.node_ids[i]
            self.events.append((cycle, "emcy", nid, {"code": f"0x{code:04X}", "register": register}))
            if code != obj.EMCY_NO_ERROR and self.phase != DONE:
                self.quick_stop_all(cycle, f"drive {nid}: EMCY 0x{code:04X}", nid, "drive-fault")
        wall = lim.wall_clock
        now = self.now_s
        recovering = self.recovering if self.phase == RECOVERY else -1
        following = self.phase in (RUNNING, RECOVERY)
        for i in range(self.n):
            if i == recovering:
                continue  # its cable is broken and its drive quick-stopped: nothing more to learn from it
            nid = self.node_ids[i]
            age_c = io.tpdo_age(i)
            if age_c > lim.tpdo_timeout_cycles:
                wall_ms = (now - self._tpdo_wall[i]) * 1000.0
                if not wall or wall_ms > lim.tpdo_timeout_s * 1000.0:
                    why = f" ({wall_ms:.0f} ms)" if wall else ""
                    self.lost[i] = True
                    self.quick_stop_all(cycle, f"drive {nid}: no TPDO for {age_c} cycles{why}", nid, "tpdo")
                    continue
            if io.hb_count[i] > 0:  # consumer monitoring starts at the first heartbeat (CiA 301 7.5.2.19)
                age = io.hb_age_ms(i, self.period_s)
                if wall:
                    age = min(age, (now - self._hb_wall[i]) * 1000.0)  # both clocks must exceed
                if age > lim.heartbeat_timeout_ms:
                    self.events.append((cycle, "heartbeat", nid, {"lost": True, "age_ms": round(age, 1)}))
                    self.lost[i] = True
                    self.quick_stop_all(cycle, f"drive {nid}: heartbeat lost ({age:.0f} ms)", nid, "heartbeat")
                    continue
                if io.hb_state[i] not in (obj.NMT_STATE_OPERATIONAL,):
                    name = obj.NMT_STATE_NAMES.get(io.hb_state[i], str(io.hb_state[i]))
                    self.quick_stop_all(cycle, f"drive {nid}: NMT state {name}", nid, "heartbeat")
                    continue
            if self._check_load_cell(cycle, io, i, now):
                continue
            st = self.state[i]
            if st in (State.FAULT, State.FAULT_REACTION_ACTIVE) and (self.phase != ENABLING or self._resets[i] >= lim.fault_resets):
                self.quick_stop_all(cycle, f"drive {nid}: {cia402.STATE_NAMES[st]} (statusword 0x{io.statusword[i]:04X})", nid)
            elif following and io.statusword[i] & cia402.SW_FOLLOWING_ERROR:
                self.quick_stop_all(cycle, f"drive {nid}: following error (statusword bit 13)", nid, "drive-fault")
            elif following and st != State.OPERATION_ENABLED:
                self.quick_stop_all(cycle, f"drive {nid}: left OPERATION ENABLED ({cia402.STATE_NAMES[st]})", nid)

    def _check_load_cell(self, cycle: int, io: Any, i: int, now: float) -> bool:
        """A load cell whose tension comes in frames of its own (a CiA 404 node with its heartbeat, or a
        drive TPDO without the position) is supervised like a drive: a silent one is a fault of its cable
        (kind ``tpdo`` or ``heartbeat``, the node that fell silent named). True when it faulted."""
        separate = getattr(io, "tension_separate", None)
        if not separate or not separate[i]:
            return False
        lim = self.limits
        lc = io.lc_node[i]
        who = f"cable {i + 1}: load cell " + (f"node {lc}" if lc is not None else f"TPDO of drive {self.node_ids[i]}")
        node = lc if lc is not None else self.node_ids[i]
        wall = lim.wall_clock
        age_c = io.cycle - io.tension_cycle[i]
        if age_c > lim.tpdo_timeout_cycles:
            wall_ms = (now - self._lc_wall[i]) * 1000.0
            if not wall or wall_ms > lim.tpdo_timeout_s * 1000.0:
                why = f" ({wall_ms:.0f} ms)" if wall else ""
                self.lc_lost[i] = True
                self.quick_stop_all(cycle, f"{who}: no TPDO for {age_c} cycles{why}", node, "tpdo")
                return True
        if lc is not None and io.lc_hb_count[i] > 0:
            age = (io.cycle - io.lc_hb_cycle[i]) * self.period_s * 1000.0
            if wall:
                age = min(age, (now - self._lchb_wall[i]) * 1000.0)
            if age > lim.heartbeat_timeout_ms:
                self.events.append((cycle, "heartbeat", lc, {"lost": True, "age_ms": round(age, 1), "cable": i + 1}))
                self.lc_lost[i] = True
                self.quick_stop_all(cycle, f"{who}: heartbeat lost ({age:.0f} ms)", lc, "heartbeat")
                return True
            if io.lc_hb_state[i] != obj.NMT_STATE_OPERATIONAL:
                name = obj.NMT_STATE_NAMES.get(io.lc_hb_state[i], str(io.lc_hb_state[i]))
                self.quick_stop_all(cycle, f"{who}: NMT state {name}", lc, "heartbeat")
                return True
        return False

    # ---- one cycle -----------------------------------------------------------------------------------
    def _mark_arrivals(self, io: Any, now: float) -> None:
        """Note the wall-clock time of every TPDO / heartbeat whose cycle stamp changed since the last step."""
        for i in range(self.n):
            t = io.tpdo_cycle[i]
            if t != self._tpdo_mark[i]:
                self._tpdo_mark[i] = t
                self._tpdo_wall[i] = now
            h = io.hb_cycle[i]
            if h != self._hb_mark[i]:
                self._hb_mark[i] = h
                self._hb_wall[i] = now
        separate = getattr(io, "tension_separate", None)
        if separate:
            for i in range(self.n):
                if not separate[i]:
                    continue
                t = io.tension_cycle[i]
                if t != self._lc_mark[i]:
                    self._lc_mark[i] = t
                    self._lc_wall[i] = now
                h = io.lc_hb_cycle[i]
                if h != self._lchb_mark[i]:
                    self._lchb_mark[i] = h
                    self._lchb_wall[i] = now

    def step(self, cycle: int, io: Any, now_s: float | None = None) -> None:
        """Decode, check, and compute this cycle's controlwords (no blocking, no allocation of note).

        ``now_s``: the wall clock (monotonic s) of this step; default ``time.monotonic()`` when the
        limits use the wall clock.
        """
        self.events.clear()
        if self.limits.wall_clock:
            self.now_s = time.monotonic() if now_s is None else float(now_s)
            self._mark_arrivals(io, self.now_s)
        for i in range(self.n):
            self._sw[i] = io.statusword[i]
            st = cia402.decode_statusword(self._sw[i])
            self.state[i] = st
            if st != self._last_state[i]:
                prev = self._last_state[i]
                self.events.append((cycle, "state", self.node_ids[i],
                                    {"from": cia402.STATE_NAMES[prev] if prev is not None else None,
                                     "to": cia402.STATE_NAMES[st]}))
                self._last_state[i] = st
        if self.phase != DONE:
            self._check(cycle, io)
        lim = self.limits
        if self.phase == ENABLING:
            if all(s == State.OPERATION_ENABLED for s in self.state):
                self.enabled_cycle = cycle
                self._enter(RUNNING, cycle)
            elif cycle - self.phase_cycle > lim.enable_timeout_cycles:
                self.quick_stop_all(cycle, f"enabling timed out after {lim.enable_timeout_cycles} cycles")
        self._controlwords(cycle)

    def refresh_controlwords(self, cycle: int) -> None:
        """Recompute this cycle's controlwords after a fault raised after :meth:`step` (the safety
        supervision runs once the cycle's compute is done): the quick stop goes out in this cycle."""
        if self.phase in (QUICK_STOP, RECOVERY) and self.phase_cycle == cycle:
            self._controlwords(cycle)

    def _controlwords(self, cycle: int) -> None:
        lim = self.limits
        if self.phase in (ENABLING, RUNNING):
            for i in range(self.n):
                self.controlword[i] = self._towards(i, State.OPERATION_ENABLED)
        elif self.phase == RECOVERY:
            qs = COMMAND_OPS[Command.QUICK_STOP]
            for i in range(self.n):
                self.controlword[i] = (qs.apply(self.controlword[i]) & ~_CW_FR if i == self.recovering
                                       else self._towards(i, State.OPERATION_ENABLED))
        elif self.phase == QUICK_STOP:
            qs = COMMAND_OPS[Command.QUICK_STOP]
            # A drive in QUICK STOP ACTIVE has stopped once it stands still (statusword bit 10, target
            # reached): only then is its power stage removed (its holding brake would otherwise catch a
            # moving drum). A drive declared lost gives nothing to wait for.
            stopped = all(self.lost[i]
                          or (s == State.QUICK_STOP_ACTIVE and self._sw[i] & cia402.SW_TARGET_REACHED)
                          or s in (State.SWITCH_ON_DISABLED, State.FAULT, State.READY_TO_SWITCH_ON,
                                   State.SWITCHED_ON, State.NOT_READY_TO_SWITCH_ON)
                          for i, s in enumerate(self.state))
            if cycle == self.phase_cycle or not stopped and cycle - self.phase_cycle <= lim.stop_timeout_cycles:
                for i in range(self.n):
                    self.controlword[i] = qs.apply(self.controlword[i]) & ~_CW_FR
            else:
                # every drive has stopped (or the time-out passed): remove the power stage
                dv = COMMAND_OPS[Command.DISABLE_VOLTAGE]
                for i in range(self.n):
                    self.controlword[i] = dv.apply(self.controlword[i])
                self.events.append((cycle, "stop", None, {"reason": self.stop_reason or "fault"}))
                self._enter(DONE, cycle)
        elif self.phase == SHUTDOWN:
            sd = COMMAND_OPS[Command.SHUTDOWN]
            for i in range(self.n):
                self.controlword[i] = sd.apply(self.controlword[i])
            if (all(s in (State.READY_TO_SWITCH_ON, State.SWITCH_ON_DISABLED) for s in self.state)
                    or cycle - self.phase_cycle > lim.stop_timeout_cycles):
                self.events.append((cycle, "stop", None, {"reason": self.stop_reason or "finished"}))
                self._enter(DONE, cycle)

    def _towards(self, i: int, target: State) -> int:
        cw = self.controlword[i]
        st = self.state[i]
        cmd = cia402.next_command(st, target)
        if cmd == Command.NONE:
            return cw & ~_CW_FR
        if cmd == Command.FAULT_RESET:
            if cw & _CW_FR:
                return cw & ~_CW_FR     # give the drive a 0 first: bit 7 acts on the rising edge
            self._resets[i] += 1
            return COMMAND_OPS[Command.FAULT_RESET].apply(cw)
        return COMMAND_OPS[cmd].apply(cw)


# ---- configuration phase ---------------------------------------------------------------------------

@dataclass
class DriveConfig:
    """What the configuration phase writes to every drive (SI in, scaled to drive units here)."""

    period_s: float
    heartbeat_ms: int
    master_node_id: int
    master_heartbeat_timeout_ms: int
    following_error_window_counts: int
    following_error_timeout_ms: int
    max_speed_counts_s: int
    quick_stop_decel_counts_s2: int
    quick_stop_option: int
    position_limits_counts: tuple[int, int] | None = None
    extra: dict[tuple[int, int], int] = field(default_factory=dict)


def drive_config_from_robot(robot: Any, period_s: float) -> DriveConfig:
    """The configuration of the robot description's drives at a cycle period (s)."""
    from protocol.units import scaling_from_robot

    sc = scaling_from_robot(robot)
    d = robot.section("drive")
    bus = robot.section("bus")
    return DriveConfig(
        period_s=period_s,
        heartbeat_ms=int(d["heartbeat_ms"]),
        master_node_id=int(bus["master_node_id"]),
        master_heartbeat_timeout_ms=int(bus["master_heartbeat_timeout_ms"]),
        following_error_window_counts=int(round(sc.metres_to_counts(float(d["following_error_window_m"])))),
        following_error_timeout_ms=int(d["following_error_timeout_ms"]),
        max_speed_counts_s=int(round(sc.speed_to_counts(float(d["max_speed_m_s"])))),
        quick_stop_decel_counts_s2=int(round(sc.accel_to_counts(float(d["quick_stop_decel_m_s2"])))),
        quick_stop_option=int(d["quick_stop_option"]),
    )


def eds_path() -> str:
    """The packaged EDS of the winch drive."""
    return str(resources.files("protocol").joinpath("winch_drive.eds"))


class _LoadCellLayout:
    """The PDO layout the master writes to a CiA 404 load-cell node: its TPDO1 = the process value."""

    def __init__(self, lc: Any, eds: str) -> None:
        from protocol.pdo_layout import PdoSpec

        self.node_id = int(lc.node_id)
        self.rpdos = ()
        self.tpdos = (PdoSpec(1, (lc.entry,)),)
        self.load_cell = lc
        self.eds = eds


def load_cell_eds_path() -> str:
    """The packaged EDS of the CiA 404 load-cell amplifier."""
    from protocol.pdo_layout import LOAD_CELL_404_EDS

    return str(resources.files("protocol").joinpath(LOAD_CELL_404_EDS))


def configure_drives(network: Any, io: Any, cfg: DriveConfig, log: Callable[[str, int | None, Any], None],
                     bootup_timeout_s: float = 3.0, sdo_timeout_s: float = 1.0,
                     pump: Callable[[], None] | None = None, layouts: Sequence[Any] | None = None) -> list[Any]:
    """NMT reset communication, boot-ups, PDO configuration, SDO configuration, mode 8, NMT start.
    Returns the RemoteNodes of the drives.

    ``io`` is the :class:`~controller.loop.can_io.CanIO` whose listener counts boot-ups. ``log(kind, node,
    detail)`` records each step. ``pump`` is called while waiting for the mode echo (the embedded rig
    in lockstep advances its drives on SYNC, so the caller sends one). ``network``: a canopen Network,
    or one per bus line. ``layouts`` (:func:`protocol.pdo_layout.drive_layout` per cable): the PDOs
    written to each drive (controller/loop/pdo_config.py) and the EDS its RemoteNode is built on;
    without them the drives keep the PDOs they have (today's, protocol/pdo.py). A CiA 404 load-cell
    node of a cable gets its heartbeat and its TPDO1. Raises ConfigurationError.
    """
    import canopen
    from canopen.sdo.exceptions import SdoError

    from protocol.units import period_to_interpolation

    from .pdo_config import PdoConfigError, configure_pdos

    networks = list(network) if isinstance(network, (list, tuple)) else [network]
    line_of = getattr(io, "line_of", [0] * io.n)
    nodes = []
    for i, nid in enumerate(io.node_ids):
        node = canopen.RemoteNode(nid, layouts[i].eds if layouts else eds_path())
        node.sdo.RESPONSE_TIMEOUT = sdo_timeout_s
        networks[line_of[i]].add_node(node)
        nodes.append(node)
    lc_nodes = []   # (cable index, RemoteNode, layout)
    lc_ids = getattr(io, "lc_node", [None] * io.n)
    for i, lc in enumerate(lc_ids):
        if lc is None or not layouts:
            continue
        lay = _LoadCellLayout(layouts[i].load_cell, load_cell_eds_path())
        node = canopen.RemoteNode(lc, lay.eds)
        node.sdo.RESPONSE_TIMEOUT = sdo_timeout_s
        networks[line_of[i]].add_node(node)
        lc_nodes.append((i, node, lay))
    before = list(io.bootups)
    lc_before = list(getattr(io, "lc_bootups", [0] * io.n))
    io.send_nmt(obj.NMT_RESET_COMMUNICATION, 0)
    log("config", None, {"step": "NMT reset communication"})
    t_end = time.monotonic() + bootup_timeout_s

    def silent() -> list[int]:
        out = [io.node_ids[i] for i in range(io.n) if io.bootups[i] <= before[i]]
        return out + [n.id for i, n, _ in lc_nodes if io.lc_bootups[i] <= lc_before[i]]

    while silent():
        if time.monotonic() > t_end:
            raise ConfigurationError(f"no boot-up from node(s) {silent()} within {bootup_timeout_s} s")
        time.sleep(0.002)
    log("config", None, {"step": "boot-up", "nodes": list(io.node_ids) + [n.id for _, n, _ in lc_nodes]})
    # PDOs first (PRE-OPERATIONAL, CiA 301's remap procedure), read back and compared.
    for i, node in enumerate(nodes):
        if not layouts:
            break
        try:
            got = configure_pdos(node, layouts[i], f"drive {node.id}")
        except PdoConfigError as exc:
            raise ConfigurationError(str(exc)) from None
        log("config", node.id, {"step": "PDO configuration", "pdos": [s.describe() for s in got if s.enabled]})
    for i, node, lay in lc_nodes:
        try:
            node.sdo.download(obj.PRODUCER_HEARTBEAT_TIME, 0, _pack("U16", lay.load_cell.heartbeat_ms))
            got = configure_pdos(node, lay, f"cable {i + 1}: load cell node {node.id}")
        except PdoConfigError as exc:
            raise ConfigurationError(str(exc)) from None
        except (SdoError, canopen.SdoAbortedError) as exc:  # type: ignore[attr-defined]
            raise ConfigurationError(f"cable {i + 1}: load cell node {node.id}: SDO write 0x1017 failed: {exc}") from None
        log("config", node.id, {"step": "load cell configuration", "cable": i + 1,
                                "heartbeat_ms": lay.load_cell.heartbeat_ms,
                                "pdos": [s.describe() for s in got if s.enabled]})
    value, exponent = period_to_interpolation(cfg.period_s)
    for node in nodes:
        nid = node.id
        writes = [
            (obj.PRODUCER_HEARTBEAT_TIME, 0, cfg.heartbeat_ms, "U16"),
            (obj.CONSUMER_HEARTBEAT_TIME, 1, (cfg.master_node_id << 16) | cfg.master_heartbeat_timeout_ms, "U32"),
            (obj.INTERPOLATION_TIME_PERIOD, 1, value, "U8"),
            (obj.INTERPOLATION_TIME_PERIOD, 2, exponent, "I8"),
            (obj.FOLLOWING_ERROR_WINDOW, 0, cfg.following_error_window_counts, "U32"),
            (obj.FOLLOWING_ERROR_TIMEOUT, 0, cfg.following_error_timeout_ms, "U16"),
            (obj.MAX_MOTOR_SPEED, 0, cfg.max_speed_counts_s, "U32"),
            (obj.QUICK_STOP_DECELERATION, 0, cfg.quick_stop_decel_counts_s2, "U32"),
            (obj.QUICK_STOP_OPTION, 0, cfg.quick_stop_option, "I16"),
        ]
        if cfg.position_limits_counts is not None:
            writes += [(obj.SOFTWARE_POSITION_LIMIT, 1, cfg.position_limits_counts[0], "I32"),
                       (obj.SOFTWARE_POSITION_LIMIT, 2, cfg.position_limits_counts[1], "I32")]
        writes += [(idx, sub, v, "I32") for (idx, sub), v in cfg.extra.items()]
        writes.append((obj.MODES_OF_OPERATION, 0, obj.MODE_CSP, "I8"))
        for idx, sub, v, kind in writes:
            try:
                node.sdo.download(idx, sub, _pack(kind, v))
            except (SdoError, canopen.SdoAbortedError) as exc:  # type: ignore[attr-defined]
                raise ConfigurationError(f"drive {nid}: SDO write 0x{idx:04X}:{sub} = {v} failed: {exc}") from None
        log("config", nid, {"step": "SDO configuration", "heartbeat_ms": cfg.heartbeat_ms,
                            "interpolation_period": [value, exponent], "mode": obj.MODE_CSP})
    # Wait for every drive to echo mode 8 in 0x6061.
    for node in nodes:
        t_end = time.monotonic() + bootup_timeout_s
        while True:
            try:
                mode = int.from_bytes(node.sdo.upload(obj.MODES_OF_OPERATION_DISPLAY, 0), "little", signed=True)
            except Exception as exc:  # noqa: BLE001 - any SDO failure ends the configuration
                raise ConfigurationError(f"drive {node.id}: reading 0x6061 failed: {exc}") from None
            if mode == obj.MODE_CSP:
                break
            if time.monotonic() > t_end:
                raise ConfigurationError(f"drive {node.id}: 0x6061 shows mode {mode}, not 8 (CSP)")
            if pump is not None:
                pump()
            time.sleep(0.001)
        log("config", node.id, {"step": "mode 8 echoed in 0x6061"})
    io.send_nmt(obj.NMT_START, 0)
    log("config", None, {"step": "NMT start"})
    return nodes


def _pack(kind: str, v: int) -> bytes:
    size = {"U8": 1, "I8": 1, "U16": 2, "I16": 2, "U32": 4, "I32": 4}[kind]
    return int(v).to_bytes(size, "little", signed=kind.startswith("I"))


def cycles_of(ms: float, period_s: float) -> int:
    """A time in ms as a whole number of cycles (at least 1), rounded up."""
    return max(1, int(math.ceil(ms / 1000.0 / period_s - 1e-9)))
