"""The emulated robot: every drive of the robot description, the plant, the sensors and the fault hooks.

Stepped by SYNC, without a bus (the CAN adapter in :mod:`winch_emulator.node` calls it):

* :meth:`Rig.sync` at each SYNC: every drive latches its last RPDO and runs its state machine;
  :meth:`Rig.tpdo_payload` then gives the TPDO1 bytes a drive sends (encoder reading, load-cell reading,
  after the drop/delay hooks).
* :meth:`Rig.advance` lets one period pass: drives move, the plant settles at the new lengths, the
  load cells see the new tower tensions.

Timing modes: *lockstep* (the adapter calls ``advance`` inside the SYNC handler: time moves only with
SYNC, deterministic) and *free-running* (:class:`FreeRunningClock` calls the adapter's tick at the
configured period on a monotonic clock, and SYNCs only latch and sample).

Length convention (protocol/units.py): cable i's paid-out unstretched length is
``counts_i / counts_per_metre``; at power-up each drive stands at ``round(L0_i * counts_per_metre)``
with ``L0 = plant.rest_lengths(effector.start_pose_m)``. Without a plant (``plant=None``: drives
only, for protocol tests) L0 is the straight anchor-to-start-pose distance and the load cells read 0.
"""

from __future__ import annotations

import math
import threading
import time
from typing import Any, Callable

import numpy as np

from protocol import objects as obj
from protocol.cia402 import State
from protocol.robot import RobotDescription
from protocol.units import Scaling, scaling_from_robot
from protocol import pdo

from .drive import Drive402, DriveParams
from .faults import HOOK_RANGES, FaultHooks, HookSetting
from .sensors import Encoder, LoadCell, make_rng

LOCKSTEP = "lockstep"
_FAULT_REACTION = State.FAULT_REACTION_ACTIVE
FREE_RUNNING = "free-running"


def drive_params_from_robot(robot: RobotDescription, scaling: Scaling, period_s: float) -> DriveParams:
    """The power-on parameters of every drive (the robot's ``drive`` table scaled to counts)."""
    d = robot.section("drive")
    cpm = scaling.counts_per_metre
    return DriveParams(
        period_s=float(period_s),
        max_speed=float(d["max_speed_m_s"]) * cpm,
        max_accel=float(d["max_accel_m_s2"]) * cpm,
        quick_stop_decel=float(d["quick_stop_decel_m_s2"]) * cpm,
        profile_decel=float(d["quick_stop_decel_m_s2"]) * cpm,
        servo_time_constant_s=float(d["servo_time_constant_s"]),
        following_error_window=int(round(float(d["following_error_window_m"]) * cpm)),
        following_error_timeout_ms=int(d["following_error_timeout_ms"]),
        position_window=max(1, int(round(0.001 * cpm))),  # 1 mm
        quick_stop_option=int(d["quick_stop_option"]),
        fault_reaction_cycles=int(d["fault_reaction_cycles"]),
    )


def default_plant(robot: RobotDescription) -> Any:
    """The static plant of :mod:`winch_emulator.plant` (imported lazily: the drives do not need it)."""
    from .plant import Plant

    return Plant(robot)


PLANT_KINDS = ("static", "dynamic")


def default_plant_kind(robot: RobotDescription) -> str:
    """The command lines' default ``--plant``: the description's ``plant.model`` (default "dynamic", cli.md)."""
    from protocol.robot import plant_parameters

    return str(plant_parameters(robot)["model"])


def make_plant(robot: RobotDescription, plant: Any) -> Any:
    """The plant a :class:`Rig` is given: ``"static"`` (or ``"default"``), ``"dynamic"``, None, or an object.

    ``"static"``: :class:`winch_emulator.plant.Plant`, in equilibrium at every SYNC. ``"dynamic"``:
    :class:`winch_emulator.dynamic_plant.DynamicPlant` (MoorDyn lines, the effector's inertia).
    """
    if isinstance(plant, str):
        if plant in ("static", "default"):
            return default_plant(robot)
        if plant == "dynamic":
            try:
                from .dynamic_plant import DynamicPlant
            except ImportError:
                raise ValueError("the dynamic plant (winch_emulator/dynamic_plant.py) is not in this build; "
                                 "use --plant static") from None
            return DynamicPlant(robot)
        raise ValueError(f"plant {plant!r}: expected 'static' or 'dynamic'")
    return plant


def is_dynamic(plant: Any) -> bool:
    """True for a plant stepped in time (``step(lengths, rates, dt)``), False for a settling one."""
    return plant is not None and hasattr(plant, "step") and hasattr(plant, "substep_s")


class Rig:
    """All drives + plant + sensors + hooks of one robot. Not thread-safe: the adapter holds one lock.

    ``scenario``: a :class:`winch_emulator.scenario.ScenarioPlayer` (or None), stepped once per
    :meth:`advance` before the drives move, so its events act on the period that follows.
    """

    scenario: Any = None

    def __init__(self, robot: RobotDescription, plant: Any = "static", seed: int = 0, period_s: float = 0.01,
                 mode: str = LOCKSTEP) -> None:
        if mode not in (LOCKSTEP, FREE_RUNNING):
            raise ValueError(f"mode {mode!r}: expected {LOCKSTEP!r} or {FREE_RUNNING!r}")
        if not (math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"period {period_s!r} s must be positive")
        self.robot = robot
        self.mode = mode
        self.period_s = float(period_s)
        self.scaling = scaling_from_robot(robot)
        self.node_ids = list(robot.node_ids)
        self.n = len(self.node_ids)
        self.plant = make_plant(robot, plant)
        self.dynamic = is_dynamic(self.plant)
        start = np.asarray(robot.start_pose, dtype=float)
        if self.plant is not None and hasattr(self.plant, "rest_lengths"):
            lengths0 = np.asarray(self.plant.rest_lengths(start), dtype=float)
        else:
            lengths0 = np.array([math.dist(a, start) for a in robot.anchors])
        params = drive_params_from_robot(robot, self.scaling, period_s)
        self.drives = [Drive402(params, float(self.scaling.metres_to_counts(L))) for L in lengths0]
        self.encoders = [Encoder() for _ in range(self.n)]
        self.load_cells = [LoadCell.from_robot(robot, self.scaling, make_rng(seed, i), i) for i in range(self.n)]
        self.hooks = [FaultHooks(seed=seed, stream=i) for i in range(self.n)]
        self.plant_state: Any = None
        self.tensions_N = np.zeros(self.n)
        self.plant_failures = 0
        self.time_s = 0.0
        self.cycles = 0
        self._lengths = np.array(lengths0, dtype=float)
        # buffers of the dynamic plant's sub-steps (allocated once)
        self._sub_L0 = np.zeros(self.n)
        self._sub_L1 = np.zeros(self.n)
        self._sub_rates = np.zeros(self.n)
        self._sub_react: list = [None] * self.n
        self._plant_dead = False
        if self.dynamic:
            self._start_dynamic()
        elif self.plant is not None:
            self._settle()

    # --- the cycle ---------------------------------------------------------------------------------
    def index_of(self, node_id: int) -> int:
        return self.node_ids.index(node_id)

    def sync(self, indices: Any = None) -> None:
        """SYNC: every drive (or the drives ``indices``, those of one bus line) latches its RPDO and runs
        its state machine."""
        if indices is None:
            for d in self.drives:
                d.sync()
        else:
            for i in indices:
                self.drives[i].sync()

    def load_cell_N(self, i: int) -> float:
        """Cable i's load cell read now, N (its calibration and noise; 0 with the cable broken): what a
        drive's analog input or a CiA 404 amplifier converts."""
        if self.hooks[i].cable_broken:
            return 0.0
        return self.load_cells[i].read_N(self.tensions_N[i])

    def tpdo_payload(self, i: int) -> bytes | None:
        """TPDO1 of drive i sampled now, after the delay/drop hooks (None: nothing goes out this SYNC)."""
        d = self.drives[i]
        pos = self.encoders[i].read(d.x)
        tension = 0 if self.hooks[i].cable_broken else self.load_cells[i].read(self.tensions_N[i])
        return self.hooks[i].pass_tpdo(pdo.encode_tpdo1(d.statusword, pos, tension))

    def advance(self, dt: float | None = None) -> None:
        """One period (``dt`` s, default the configured period): drives move, then the plant follows.

        Static plant: the drives move over the whole period, then the plant settles at the new lengths.
        Dynamic plant: drives and plant advance together in sub-steps of at most ``plant.substep_s``
        (each sub-step the plant is given the drums' lengths at its start and their rates over it), and
        the load cells see the tower tensions at the end of the period.
        """
        dt = self.period_s if dt is None else dt
        if self.scenario is not None:
            self.scenario.step(self, dt)
        if self.dynamic:
            self._advance_dynamic(dt)
        else:
            for d in self.drives:
                d.advance(dt)
        self.time_s += dt
        self.cycles += 1
        if self.plant is not None:
            self._settle()

    def _advance_dynamic(self, dt: float) -> None:
        """Sub-step the drives and the dynamic plant over ``dt`` seconds.

        A drive's advance(h) in sub-steps gives the same motion as one advance(dt) (its CSP
        interpolation runs on the time elapsed since the SYNC, its servo on <= 1 ms steps; the test
        compares them), with two differences: the following-error monitor looks at every sub-step, so
        a following-error fault can come up to a period earlier; and FAULT REACTION ACTIVE, whose
        length counts advance calls (cycles), is advanced once over what is left of the period, the
        plant seeing the drive's position interpolated over it.
        """
        if not dt > 0:
            return
        n_sub = max(1, int(math.ceil(dt / self.plant.substep_s - 1e-9)))
        h = dt / n_sub
        mpc = self.scaling.metres_per_count
        drives = self.drives
        n = self.n
        L0 = self._sub_L0
        L1 = self._sub_L1
        rates = self._sub_rates
        react = self._sub_react  # per drive: None, or (x_from, x_to, t_from, t_to) of a reaction in this period
        for i in range(n):
            react[i] = None
            L0[i] = drives[i].x * mpc
        for k in range(n_sub):
            t0 = k * h
            for i in range(n):
                d = drives[i]
                r = react[i]
                if r is None and d.state == _FAULT_REACTION:
                    x_from = d.x
                    d.advance(dt - t0)  # once for the rest of the period (see the docstring)
                    r = react[i] = (x_from, d.x, t0, dt)
                if r is None:
                    d.advance(h)
                    L1[i] = d.x * mpc
                else:
                    frac = (t0 + h - r[2]) / (r[3] - r[2])
                    L1[i] = (r[0] + (r[1] - r[0]) * min(1.0, frac)) * mpc
                rates[i] = (L1[i] - L0[i]) / h
            if not self._plant_dead:
                try:
                    self.plant.step(L0, rates, h)
                except Exception:  # the plant must never take the bus down: count it, keep the last tensions
                    self.plant_failures += 1
                    self._plant_dead = True  # a MoorDyn that failed (NaN) does not recover: stop stepping it
            L0[:] = L1

    def lengths_m(self) -> np.ndarray:
        """Paid-out unstretched cable lengths now, m (true motor positions)."""
        mpc = self.scaling.metres_per_count
        for i, d in enumerate(self.drives):
            self._lengths[i] = d.x * mpc
        return self._lengths

    def _settle(self) -> None:
        if self.dynamic:
            self._read_dynamic()
            return
        try:
            state = self.plant.settle(self.lengths_m(), warm=self.plant_state)
        except Exception:  # the plant must never take the bus down; count and keep the last tensions
            self.plant_failures += 1
            return
        if getattr(state, "status", "ok") == "ok" or getattr(state, "converged", False):
            self.plant_state = state
            self.tensions_N[:] = np.asarray(state.tensions_tower_N, dtype=float)
        else:
            self.plant_failures += 1
            self.plant_state = None  # cold start next time
        for i, h in enumerate(self.hooks):
            if h.cable_broken:
                self.tensions_N[i] = 0.0

    def _start_dynamic(self) -> None:
        """Start the dynamic plant at rest in its own equilibrium for the drives' power-up lengths."""
        self.plant.start(np.array(self.lengths_m(), dtype=float))
        self._read_dynamic()

    def _read_dynamic(self) -> None:
        """The load cells' tensions and the truth from the dynamic plant, at the end of a period."""
        if self._plant_dead:
            return
        truth = self.plant.truth()
        self.plant_state = truth
        self.tensions_N[:] = np.asarray(truth.tensions_tower_N, dtype=float)
        for i, h in enumerate(self.hooks):
            if h.cable_broken:
                self.tensions_N[i] = 0.0

    def reset_drive(self, i: int) -> None:
        """NMT reset node of drive i (the application part; the adapter resets communication)."""
        self.drives[i].reset_application()

    # --- fault hooks (0x2000) ----------------------------------------------------------------------
    def write_hook(self, i: int, sub: int, value: int) -> int:
        """Write hook ``sub`` of drive i; 0 or an SDO abort code."""
        if sub not in HOOK_RANGES:
            return obj.ABORT_SUBINDEX
        lo, hi = HOOK_RANGES[sub]
        if not lo <= value <= hi:
            return obj.ABORT_VALUE_RANGE
        h = self.hooks[i]
        if sub == obj.HOOK_TPDO_DROP_PER_MILLE:
            h.drop_per_mille = value
        elif sub == obj.HOOK_TPDO_DELAY_CYCLES:
            h.delay_cycles = value
        elif sub == obj.HOOK_HEARTBEAT_STOP:
            h.heartbeat_stopped = bool(value)
        elif sub == obj.HOOK_RAISE_FAULT:
            h.last_fault_raised = value
            if value:
                self.drives[i].raise_fault(value)
        elif sub == obj.HOOK_FREEZE_ENCODER:
            h.freeze_encoder = bool(value)
            self.encoders[i].frozen = h.freeze_encoder
        elif sub == obj.HOOK_BREAK_CABLE:
            if value and not h.cable_broken:
                h.cable_broken = True
                if self.plant is not None and hasattr(self.plant, "break_cable"):
                    self.plant.break_cable(i)
                    self.plant_state = None
                self.tensions_N[i] = 0.0
            elif not value and h.cable_broken:
                return obj.ABORT_VALUE_RANGE  # a broken cable stays broken
        elif sub == obj.HOOK_SEED:
            h.reseed(value)
        return 0

    def read_hook(self, i: int, sub: int) -> int | None:
        h = self.hooks[i]
        return {
            0: obj.TEST_HOOKS_SUBS,
            obj.HOOK_TPDO_DROP_PER_MILLE: h.drop_per_mille,
            obj.HOOK_TPDO_DELAY_CYCLES: h.delay_cycles,
            obj.HOOK_HEARTBEAT_STOP: int(h.heartbeat_stopped),
            obj.HOOK_RAISE_FAULT: h.last_fault_raised,
            obj.HOOK_FREEZE_ENCODER: int(h.freeze_encoder),
            obj.HOOK_BREAK_CABLE: int(h.cable_broken),
            obj.HOOK_SEED: h.seed & 0xFFFFFFFF,
        }.get(sub)

    def apply_settings(self, settings: list[HookSetting]) -> None:
        """Start-up faults (command-line flags); a node id not in the robot raises ValueError."""
        for s in settings:
            targets = range(self.n) if s.node_id is None else [self._index_or_raise(s.node_id)]
            for i in targets:
                code = self.write_hook(i, s.sub, s.value)
                if code:
                    raise ValueError(f"fault hook 0x2000:{s.sub} = {s.value} refused (abort 0x{code:08X})")

    def _index_or_raise(self, node_id: int) -> int:
        if node_id not in self.node_ids:
            raise ValueError(f"node id {node_id} is not a drive of the robot (node ids {self.node_ids})")
        return self.node_ids.index(node_id)


class FreeRunningClock:
    """Calls ``tick(dt)`` every ``period_s`` on absolute monotonic deadlines, in its own thread.

    When it falls behind by more than ``max_catch_up`` periods it skips the missed ones (counted in
    ``skipped``) instead of bursting, like ros2_control's controller manager.
    """

    def __init__(self, period_s: float, tick: Callable[[float], None], max_catch_up: int = 5,
                 clock: Callable[[], int] = time.monotonic_ns) -> None:
        self.period_ns = int(round(period_s * 1e9))
        self.tick = tick
        self.max_catch_up = max_catch_up
        self.clock = clock
        self.skipped = 0
        self.ticks = 0
        #: Scheduled time (``clock``, ns) of the tick being executed or last executed: the wall time that
        #: the emulated time after that tick stands for (None before the first tick).
        self.deadline_ns: int | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="winch-emulator-clock", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)

    def _run(self) -> None:
        period = self.period_ns
        dt = period / 1e9
        deadline = self.clock() + period
        while not self._stop.is_set():
            now = self.clock()
            if now < deadline:
                self._stop.wait((deadline - now) / 1e9)
                continue
            behind = (now - deadline) // period
            if behind > self.max_catch_up:
                self.skipped += int(behind)
                deadline += int(behind) * period
            self.deadline_ns = deadline
            self.tick(dt)
            self.ticks += 1
            deadline += period
