"""The dynamic plant: the four cables as MoorDyn lumped-mass lines, the end-effector a point mass.

What it is (mechanics.md, "The dynamic plant"): each cable is a MoorDyn line (NREL's mooring-line
dynamics library, ``moordyn`` 2.7.2) of ``plant.segments`` segments: point masses joined by axial
springs EA/l (no compression), with gravity, drag in air (``plant.drag_coefficient``, transverse) and an
optional axial structural damping (``plant.axial_damping_ratio`` of each segment's axial mode). End A of
line i is fixed at its tower's drawing point; end B is a *Coupled* point, the end-effector: MoorDyn
moves it as told and returns the lines' force on it. The plant integrates the end-effector itself:

    (m + m_end) a = F_lines + (0, 0, -m g) + F_ext - c v,        c = 2 zeta sqrt(k_z m)

with m the effector's mass plus the payload (``payload_kg``, settable), m_end the lines' end-node
masses (half a segment each, which MoorDyn hands to the coupled point instead of moving them),
F_lines the lines' force including those end nodes' weight, F_ext ``external_force_N`` (settable),
zeta = ``plant.damping_ratio`` of the vertical mode and k_z the vertical stiffness at the start pose
(:mod:`winch_emulator.modes`). Time integration: velocity Verlet (leapfrog) with MoorDyn stepped over
each sub-step with the effector moving at the mid-step velocity, so the point MoorDyn moves is exactly
where the plant puts it (no jumps of the line's end: energy is conserved when nothing dissipates).
MoorDyn's own time step dtM is its stability limit for the shortest line now (CFL on the segments'
axial mode, RK4), at most the sub-step.

Frames: the plant's state is in {A} (origin at the centre of the pond surface, z up). MoorDyn's frame
is {A} shifted down by ``_z_offset`` so that the whole robot lies below MoorDyn's "water surface" (its
fluid, here air, acts on every node) and its seabed is the pond bottom (``workspace.ground_z_m``).
The line mass per metre given to MoorDyn is the rope's plus the displaced air's, so that the weight
MoorDyn applies (mass minus buoyancy) is exactly the rope's weight the static plant and the
controller use.

Start-up: :meth:`start` solves the statics of MoorDyn's own lumped lines and effector for the given
lengths exactly (:mod:`winch_emulator.lumped_statics`) and loads that state into MoorDyn
(``SaveState``/``LoadState``): a run begins at rest, without a transient. (MoorDyn's own
initial-condition solver, a pseudo-time relaxation, left 2-6 N unbalanced at the thesis' start pose
after 1.5 s of CPU, i.e. a 0.1-1 mm start transient; it is cut short here.)

Chord correction: a chain of straight segments of length l hangs lower than the continuous rope of
the same length (0.75-1.74 mm at the effector at the thesis' snapshot poses with 20 segments, O(1/N^2)).
Each MoorDyn line is given the drum's length less its chord defect
(:func:`winch_emulator.lumped_statics.chord_defect`), evaluated from the static rope's tensions for
the current lengths and loads (never from the dynamic state, so the free motion stays conservative);
the lumped plant then rests within 0.02 mm of the continuous rope.

Cable break: ``moordyn.BreakLine`` detaches the line from the end-effector (it then hangs from its
tower; the effector swings on the others).

The moordyn 2.7.2 Python wrapper returns None from ``SetLineUnstretchedLength`` and
``SetLineUnstretchedLengthVel`` (and ``SetDt``, ``SaveState``, ``LoadState``) without taking a
reference to it (every call lowers None's reference count by one; CPython 3.11 aborts with
"none_dealloc" after some tens of thousands of calls). This module therefore calls those functions and
``Step`` in the C library libmoordyn shipped in the wheel, through ctypes, on the handles the Python
API created.
ctypes releases the GIL during the call, so a Step no longer blocks the controller's thread.
Everything else goes through the Python API. MoorDyn's console output is silenced: its verbosity is
set to none, per-step output is disabled in the input file, and its construction runs with the
process's stdout/stderr file descriptors redirected to a file (shown only when construction fails).
"""

from __future__ import annotations

import contextlib
import ctypes
import glob
import math
import os
import shutil
import sys
import tempfile
from typing import Iterator

import numpy as np

from protocol.robot import RobotDescription, plant_parameters

from .lumped_statics import chord_defect, solve_rest
from .modes import stiffness
from .plant_truth import PlantTruth

# RK4's stability limit for an undamped oscillator is omega h < 2.83; a chain of N equal segments has
# its highest axial mode near 2 omega_seg, so h < 1.41 / omega_seg = 0.225 T_seg. CFL below as a
# fraction of a segment's axial period T_seg = 2 pi sqrt(m_seg / k_seg), with margin.
_CFL = 0.2
# MoorDyn's Step runs without the GIL (ctypes.CDLL), so the controller's thread can run meanwhile on
# the other core; False calls it holding the GIL, as moordyn's own wrapper does.
RELEASE_GIL_IN_STEP = True
# The effector lands on the pond bottom (workspace.ground_z_m) as on a stiff, well-damped, frictionless pad (a
# penalty contact: 1 cm under the weight of the thesis robot's platform and 1 t of payload; the
# contact mode at ~10 Hz is far inside the 1 ms sub-step's stability). The lines' nodes rest on
# MoorDyn's own seabed at the same height.
_GROUND_STIFFNESS_N_M = 1.0e6
_GROUND_DAMPING_N_S_M = 2.0e4
# The lumped lines' chord correction (lumped_statics.chord_defect) is a function of the configuration:
# the drums' lengths and the loads (mass, external force), through the static rope's tensions. It is
# re-evaluated every _DEFECT_EVERY_S of plant time when the lengths moved by more than _DEFECT_DL_M or
# the loads changed, and ramped to its new value over the next _DEFECT_EVERY_S. With the lengths and
# loads fixed it does not change (the free motion's energy is conserved).
_DEFECT_EVERY_S = 0.1
_DEFECT_DL_M = 1e-4


# ---------------------------------------------------------------------------------------------------
# libmoordyn through ctypes (see the module docstring for why)


class _Lib:
    """The C API of the libmoordyn that the moordyn wheel's extension module loaded."""

    _instance: "_Lib | None" = None

    def __init__(self) -> None:
        import cmoordyn  # loads libmoordyn into the process first

        here = os.path.dirname(os.path.abspath(cmoordyn.__file__))
        paths = sorted(glob.glob(os.path.join(here, "moordyn.libs", "libmoordyn*.so*")))
        paths += sorted(glob.glob(os.path.join(here, "moordyn.libs", "libmoordyn*.dylib")))
        if not paths:
            raise RuntimeError(f"libmoordyn not found beside {cmoordyn.__file__} (moordyn wheel layout changed?)")
        lib = ctypes.CDLL(paths[0])  # the same file cmoordyn loaded: dlopen returns that handle
        # Step through CDLL releases the GIL while MoorDyn computes; PyDLL (same library) keeps it.
        step_lib = lib if RELEASE_GIL_IN_STEP else ctypes.PyDLL(paths[0])
        vp, d, dp = ctypes.c_void_p, ctypes.c_double, ctypes.POINTER(ctypes.c_double)
        self.step = step_lib.MoorDyn_Step
        self.step.argtypes = [vp, dp, dp, dp, dp, dp]
        self.step.restype = ctypes.c_int
        self.set_ulen = lib.MoorDyn_SetLineUnstretchedLength
        self.set_ulen.argtypes = [vp, d]
        self.set_ulen.restype = ctypes.c_int
        self.set_ulenv = lib.MoorDyn_SetLineUnstretchedLengthVel
        self.set_ulenv.argtypes = [vp, d]
        self.set_ulenv.restype = ctypes.c_int
        self.set_dt = lib.MoorDyn_SetDt
        self.set_dt.argtypes = [vp, d]
        self.set_dt.restype = ctypes.c_int
        self.node_ten = lib.MoorDyn_GetLineNodeTen
        self.node_ten.argtypes = [vp, ctypes.c_uint, dp]
        self.node_ten.restype = ctypes.c_int
        self.save_state = lib.MoorDyn_SaveState
        self.save_state.argtypes = [vp, ctypes.c_char_p]
        self.save_state.restype = ctypes.c_int
        self.load_state = lib.MoorDyn_LoadState
        self.load_state.argtypes = [vp, ctypes.c_char_p]
        self.load_state.restype = ctypes.c_int
        self.break_line = lib.MoorDyn_BreakLine
        self.break_line.argtypes = [vp, vp, vp]
        self.break_line.restype = ctypes.c_int
        self.point_m = lib.MoorDyn_GetPointM
        self.point_m.argtypes = [vp, dp]
        self.point_m.restype = ctypes.c_int
        get_pointer = ctypes.pythonapi.PyCapsule_GetPointer
        get_pointer.argtypes = [ctypes.py_object, ctypes.c_char_p]
        get_pointer.restype = ctypes.c_void_p
        get_name = ctypes.pythonapi.PyCapsule_GetName
        get_name.argtypes = [ctypes.py_object]
        get_name.restype = ctypes.c_char_p
        self._get_pointer, self._get_name = get_pointer, get_name

    @classmethod
    def get(cls) -> "_Lib":
        if cls._instance is None:
            cls._instance = cls()
        return cls._instance

    def pointer(self, capsule) -> int:
        """The C handle inside one of moordyn's PyCapsules (system, line, point)."""
        return int(self._get_pointer(capsule, self._get_name(capsule)))


@contextlib.contextmanager
def _quiet_fds(log_path: str) -> Iterator[None]:
    """Send the process's stdout and stderr (file descriptors 1 and 2) to ``log_path`` meanwhile.

    MoorDyn's C++ code prints its banner and log to std::cout/cerr before its verbosity can be set;
    Python-level redirection does not catch that. Used only at construction (never on the cycle path).
    """
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    libc = ctypes.CDLL(None)
    saved = []
    with open(log_path, "ab") as log:
        try:
            for fd in (1, 2):
                try:
                    saved.append((fd, os.dup(fd)))
                    os.dup2(log.fileno(), fd)
                except OSError:
                    pass
            yield
        finally:
            with contextlib.suppress(Exception):
                libc.fflush(None)
            for fd, old in saved:
                os.dup2(old, fd)
                os.close(old)


class DynamicPlant:
    """The MoorDyn plant of one robot description (the *plant's* description: the real robot).

    Units SI, frame {A}. Not thread-safe (the rig's adapter holds one lock). Build, then :meth:`start`
    with the drives' lengths (the rig does it), then :meth:`step` in sub-steps of at most
    ``substep_s``; :meth:`tower_tensions` and :meth:`truth` read the state.
    """

    def __init__(self, robot: RobotDescription) -> None:
        from .plant import Plant

        params = plant_parameters(robot)
        self.robot = robot
        self.n = robot.n_cables
        self.segments = int(params["segments"])
        self.damping_ratio = float(params["damping_ratio"])
        self.drag_coefficient = float(params["drag_coefficient"])
        self.axial_damping_ratio = float(params["axial_damping_ratio"])
        self.air_density = float(params["air_density_kg_m3"])
        self.substep_s = float(params["substep_s"])
        ea = robot.axial_stiffness
        if not math.isfinite(ea):
            raise ValueError("the dynamic plant needs elastic cables: cable.axial_stiffness_N must be finite")
        self.EA = float(ea)
        self.g = robot.gravity
        self.static = Plant(robot)  # the independent static solver, for rest_lengths
        self.anchors = np.array(robot.anchors, dtype=float)
        ground = float(robot.section("workspace")["ground_z_m"])
        self._z_offset = float(self.anchors[:, 2].max()) + 1.0
        self._depth = self._z_offset - ground
        self._ground_md = ground - self._z_offset  # the pond bottom in MoorDyn's frame
        area = math.pi / 4.0 * robot.cable_diameter**2
        self._mass_per_m = robot.linear_density + self.air_density * area  # see the module docstring
        self.effector_mass = robot.mass
        self.payload_kg = 0.0
        self.external_force_N = np.array(robot.external_force, dtype=float)
        self.broken = [False] * self.n
        self.c_damp = 0.0  # N s/m, set by start() from the vertical stiffness
        self.k_vertical = math.nan
        self.time_s = 0.0
        self.started = False
        self._lib = _Lib.get()
        self._system = None
        self._lines: list = []
        self._effector = None
        self._line_ptr: list[int] = []
        self._sys_ptr = 0
        self._eff_ptr = 0
        # state of the effector, MoorDyn frame, plain floats (the cycle path avoids numpy for 3-vectors)
        self._p = [0.0, 0.0, 0.0]
        self._v = [0.0, 0.0, 0.0]
        self._f = [0.0, 0.0, 0.0]
        self._vh = [0.0, 0.0, 0.0]  # the mid-step velocity (buffer)
        self._m_end = 0.0
        self._dtm = 0.0
        self._lengths = np.zeros(self.n)  # the drums' unstretched lengths, m (MoorDyn's: less _defect)
        self._defect = np.zeros(self.n)  # chord correction of each lumped line, m (see start())
        self._defect_rate = np.zeros(self.n)
        self._since_defect = 0.0
        self._defect_static = None  # the static rope under the current loads (for the correction)
        self._defect_warm = None
        self._defect_loads: tuple = ()
        self._defect_L = np.zeros(self.n)
        # ctypes buffers, allocated once
        self._x = (ctypes.c_double * 3)()
        self._xd = (ctypes.c_double * 3)()
        self._fo = (ctypes.c_double * 3)()
        self._t = ctypes.c_double(0.0)
        self._dt = ctypes.c_double(0.0)
        self._ten = (ctypes.c_double * 3)()
        self._m33 = (ctypes.c_double * 9)()
        self._tensions = np.zeros(self.n)
        self.log = ""  # what MoorDyn printed at construction

    # --- the plant interface --------------------------------------------------------------------------
    def rest_lengths(self, pose) -> np.ndarray:
        """Unstretched lengths (m) for static equilibrium at ``pose`` (m, {A}): the static plant's solver."""
        return self.static.rest_lengths(pose)

    @property
    def mass_kg(self) -> float:
        """The mass hanging at the end-effector, kg: the effector's plus the payload."""
        return self.effector_mass + self.payload_kg

    def break_cable(self, i: int) -> None:
        """Break cable i (0-based) at the end-effector: MoorDyn's BreakLine (the line then hangs from its tower)."""
        import moordyn

        if not 0 <= i < self.n:
            raise IndexError(f"cable {i} does not exist (0..{self.n - 1})")
        if self.broken[i]:
            return
        self.broken[i] = True
        if self._defect_static is not None:
            self._defect_static.break_cable(i)
        if self._system is not None:
            moordyn.BreakLine(self._system, self._effector, self._lines[i])
            self._refresh_end_mass()

    def truth(self) -> PlantTruth:
        """The plant's state now (pose and velocity in {A}, tower tensions, hanging mass)."""
        p, v = self._p, self._v
        return PlantTruth(
            pose_m=np.array([p[0], p[1], p[2] + self._z_offset]),
            velocity_m_s=np.array(v, dtype=float),
            tensions_tower_N=self.tower_tensions().copy(),
            mass_kg=self.mass_kg,
        )

    @property
    def pose_m(self) -> np.ndarray:
        """The end-effector's position now, m, frame {A}."""
        return np.array([self._p[0], self._p[1], self._p[2] + self._z_offset])

    @property
    def velocity_m_s(self) -> np.ndarray:
        return np.array(self._v, dtype=float)

    def tower_tensions(self) -> np.ndarray:
        """Each line's tension at its tower end (node 0 of the line), N; 0 for a broken cable."""
        ten, out = self._ten, self._tensions
        for i, ptr in enumerate(self._line_ptr):
            if self.broken[i]:
                out[i] = 0.0
                continue
            self._lib.node_ten(ptr, 0, ten)
            out[i] = math.sqrt(ten[0] * ten[0] + ten[1] * ten[1] + ten[2] * ten[2])
        return out

    # --- start-up ---------------------------------------------------------------------------------------
    def start(self, lengths_m) -> None:
        """Build MoorDyn at rest in the plant's own equilibrium for the unstretched ``lengths_m`` (m).

        The lumped lines' statics are solved exactly (:mod:`winch_emulator.lumped_statics`, from the
        static plant's catenary equilibrium) and loaded into MoorDyn as its state: no start transient.
        """
        L = np.array(lengths_m, dtype=float)
        if L.shape != (self.n,) or not np.all(np.isfinite(L)) or not np.all(L > 0):
            raise ValueError(f"start: expected {self.n} positive lengths, got {lengths_m!r}")
        fe = self.external_force_N
        loads = (self.mass_kg, float(fe[0]), float(fe[1]), float(fe[2]))
        self._defect_static = None
        defect = self._defects_for(L, loads)
        st = self._defect_warm
        if defect is None or st is None:
            raise ValueError(f"start: the plant has no equilibrium with every cable taut for lengths {L.tolist()}")
        K, _, H, V = stiffness(self.robot, st.pose_m, L, st.H_N, st.V_N)
        self.k_vertical = float(K[2, 2])
        self.c_damp = 2.0 * self.damping_ratio * math.sqrt(max(self.k_vertical, 0.0) * self.mass_kg)
        load = np.array([fe[0], fe[1], fe[2] - self.mass_kg * self.g])
        w = self.robot.cable_weight
        self._defect[:] = defect
        self._defect_rate[:] = 0.0
        rest = solve_rest(self.anchors, L - self._defect, self.segments, w, self.EA, load, st.pose_m, K,
                          list(zip(H, V)))
        self.rest_residual_N = rest.residual_N
        self._build(L - self._defect, rest.pose_m, [c.nodes_m for c in rest.chains])
        self._lengths[:] = L
        self._since_defect = 0.0
        self.time_s = 0.0
        self.started = True

    def _input_file(self, L: np.ndarray, p0: np.ndarray) -> str:
        """MoorDyn's input file text (v2 format) for the lengths and the effector's start position."""
        zo = self._z_offset
        d = self.robot.cable_diameter
        rows = [
            "--------------------- MoorDyn Input File ------------------------------------",
            f"cablebot dynamic plant: {self.robot.name}",
            "----------------------- LINE TYPES ------------------------------------------",
            "TypeName Diam Mass/m EA BA/-zeta EI Cd Ca CdAx CaAx",
            "(name) (m) (kg/m) (N) (N-s/-) (N-m^2) (-) (-) (-) (-)",
            f"rope {d:.12g} {self._mass_per_m:.15g} {self.EA:.15g} {-self.axial_damping_ratio:.12g} 0 "
            f"{self.drag_coefficient:.12g} 0 0 0",
            "---------------------- POINTS --------------------------------",
            "ID Attachment X Y Z M V CdA CA",
            "(#) (-) (m) (m) (m) (kg) (m^3) (m^2) (-)",
        ]
        for i, a in enumerate(self.anchors):
            rows.append(f"{i + 1} Fixed {a[0]:.15g} {a[1]:.15g} {a[2] - zo:.15g} 0 0 0 0")
        rows.append(f"{self.n + 1} Coupled {p0[0]:.15g} {p0[1]:.15g} {p0[2] - zo:.15g} 0 0 0 0")
        rows += [
            "---------------------- LINES --------------------------------------",
            "ID LineType AttachA AttachB UnstrLen NumSegs LineOutputs",
            "(#) (name) (#) (#) (m) (-) (-)",
        ]
        for i in range(self.n):
            rows.append(f"{i + 1} rope {i + 1} {self.n + 1} {L[i]:.15g} {self.segments} -")
        rows += [
            "---------------------- OPTIONS -----------------------------------------",
            f"{self.g:.15g} g",
            f"{self.air_density:.15g} rho",
            f"{self._depth:.15g} WtrDpth",
            "RK4 tScheme",
            f"{min(self.substep_s, self._stable_dt(L)):.15g} dtM",
            # MoorDyn's own initial-condition solver is cut short: the exact statics are loaded after
            "0.001 TmaxIC",
            "1 disableOutput",
            "1 disableOutTime",
            "0 writeLog",
            "--------------------- need this line ------------------",
            "",
        ]
        return "\n".join(rows)

    def _stable_dt(self, L) -> float:
        """MoorDyn's time step for lines of lengths L: CFL on the shortest segment's axial period."""
        lseg = float(np.min(L)) / self.segments
        return _CFL * 2.0 * math.pi * lseg * math.sqrt(self._mass_per_m / self.EA)

    def _build(self, L: np.ndarray, p0: np.ndarray, nodes: list[np.ndarray]) -> None:
        """Create and initialise MoorDyn with the effector at p0 ({A}) and the lines' internal nodes
        at ``nodes`` (per line (N-1, 3), {A}), at rest."""
        import moordyn

        self.close()
        folder = tempfile.mkdtemp(prefix="cablebot-moordyn-")
        try:
            path = os.path.join(folder, "lines.txt")
            with open(path, "w") as f:
                f.write(self._input_file(L, p0))
            log_path = os.path.join(folder, "console.log")
            state_path = os.path.join(folder, "state.bin")
            x = [float(p0[0]), float(p0[1]), float(p0[2] - self._z_offset)]
            err = None
            system = None
            with _quiet_fds(log_path):
                try:
                    system = moordyn.Create(path)
                    moordyn.SetVerbosity(system, moordyn.LEVEL_NONE)
                    rc = moordyn.Init(system, x, [0.0, 0.0, 0.0])
                    if rc != 0:
                        raise RuntimeError(f"MoorDyn Init returned {rc}")
                    # SaveState/LoadState through the C API: the wrapper's lose a reference to None too
                    sys_ptr = self._lib.pointer(system)
                    if self._lib.save_state(sys_ptr, state_path.encode()) != 0:
                        raise RuntimeError("MoorDyn SaveState failed")
                    self._write_state(state_path, nodes)
                    if self._lib.load_state(sys_ptr, state_path.encode()) != 0:
                        raise RuntimeError("MoorDyn LoadState failed")
                except Exception as exc:  # reported below, with what MoorDyn printed
                    err = f"{type(exc).__name__}: {exc}"
            with contextlib.suppress(OSError):
                with open(log_path, errors="replace") as f:
                    self.log = f.read()
            if err is not None:
                if system is not None:
                    with contextlib.suppress(Exception):
                        moordyn.Close(system)
                tail = " | ".join(line.strip() for line in self.log.strip().splitlines()[-5:])
                raise RuntimeError(f"the dynamic plant could not start MoorDyn: {err} ({tail})")
        finally:
            shutil.rmtree(folder, ignore_errors=True)  # MoorDyn keeps its (unused) output file open
        self._system = system
        self._lines = [moordyn.GetLine(system, i + 1) for i in range(self.n)]
        self._effector = moordyn.GetPoint(system, self.n + 1)
        lib = self._lib
        self._sys_ptr = lib.pointer(system)
        self._line_ptr = [lib.pointer(line) for line in self._lines]
        self._eff_ptr = lib.pointer(self._effector)
        self._lengths[:] = L
        self._p = list(x)
        self._v = [0.0, 0.0, 0.0]
        self._t.value = 0.0
        self._dtm = 0.0
        self._set_dt(L)
        for i in range(self.n):
            if self.broken[i]:
                moordyn.BreakLine(system, self._effector, self._lines[i])
        self._refresh_end_mass()
        # The forces MoorDyn holds were computed before LoadState: one negligible step (1 ns) with
        # the effector at rest recomputes them from the loaded state.
        self._f = self._forces_now(1e-9)

    def _write_state(self, path: str, nodes: list[np.ndarray]) -> None:
        """Put the lines' internal nodes (at rest) into the MoorDyn state file MoorDyn just saved.

        Layout (MoorDyn 2.7 ``SaveState``): "MoorDyn", major, minor (bytes), the count of 64-bit words,
        then the number of objects and, per object (points, then lines), rows, columns and rows x
        columns IEEE doubles: a line's rows are its N-1 internal nodes (x, y, z, vx, vy, vz) in
        MoorDyn's frame. Checked against the layout before anything is written.
        """
        with open(path, "rb") as f:
            blob = bytearray(f.read())
        head = 9
        words = np.frombuffer(blob, dtype=np.uint64, offset=head)
        data = np.frombuffer(blob, dtype=np.float64, offset=head)
        if bytes(blob[:7]) != b"MoorDyn" or int(words[0]) != len(words) - 1:
            raise RuntimeError("MoorDyn's state file has an unexpected layout")
        n_obj = int(words[1])
        if n_obj != 2 * self.n + 1:
            raise RuntimeError(f"MoorDyn's state has {n_obj} objects, expected {2 * self.n + 1}")
        k = 2
        out = np.array(data)  # a writable copy, as doubles
        for _ in range(self.n + 1):  # points: 1 x 6 each
            k += 2 + int(words[k]) * int(words[k + 1])
        for i in range(self.n):
            rows, cols = int(words[k]), int(words[k + 1])
            if rows != self.segments - 1 or cols != 6:
                raise RuntimeError(f"MoorDyn's state of line {i + 1} is {rows} x {cols}, expected {self.segments - 1} x 6")
            blk = np.zeros((rows, 6))
            blk[:, :3] = nodes[i]
            blk[:, 2] -= self._z_offset
            out[k + 2:k + 2 + rows * 6] = blk.reshape(-1)
            k += 2 + rows * cols
        if k != len(words):
            raise RuntimeError("MoorDyn's state file has an unexpected length")
        raw = out.view(np.uint64)
        raw[0], raw[1] = words[0], words[1]  # the integer words stay integers
        body = bytearray(raw.tobytes())
        # restore the row/column words of every object (they were reinterpreted through doubles)
        ints = np.frombuffer(blob, dtype=np.uint64, offset=head)
        mixed = np.frombuffer(body, dtype=np.uint64).copy()
        k = 2
        for _ in range(2 * self.n + 1):
            mixed[k], mixed[k + 1] = ints[k], ints[k + 1]
            k += 2 + int(ints[k]) * int(ints[k + 1])
        with open(path, "wb") as f:
            f.write(bytes(blob[:head]) + mixed.tobytes())

    def _forces_now(self, dt: float = 0.0) -> list[float]:
        """The lines' force on the effector now (a zero-length Step only collects it)."""
        x, xd = self._x, self._xd
        for k in range(3):
            x[k] = self._p[k]
            xd[k] = self._v[k]
        self._dt.value = dt
        rc = self._lib.step(self._sys_ptr, x, xd, self._fo, ctypes.byref(self._t), ctypes.byref(self._dt))
        if rc != 0:
            raise RuntimeError(f"MoorDyn Step failed (error {rc})")
        return [self._fo[0], self._fo[1], self._fo[2]]

    def _refresh_end_mass(self) -> None:
        self._lib.point_m(self._eff_ptr, self._m33)
        self._m_end = float(self._m33[0])

    def _net_static_force(self) -> list[float]:
        """The net force on the effector now, N, without damping (lines + weight + external force)."""
        f = self._f
        m = self.mass_kg
        fe = self.external_force_N
        return [f[0] + fe[0], f[1] + fe[1], f[2] + fe[2] - m * self.g]

    def _set_dt(self, L) -> None:
        dt = min(self._stable_dt(L), self.substep_s)
        self._lib.set_dt(self._sys_ptr, dt)
        self._dtm = dt

    # --- the cycle -----------------------------------------------------------------------------------
    def step(self, lengths_m, rates_m_s, dt_s: float) -> None:
        """Advance by ``dt_s`` (s, at most ``substep_s``): the winches pay out ``lengths_m`` (m, at the
        start of the sub-step) at ``rates_m_s`` (m/s, constant over it).

        Velocity Verlet on the effector; MoorDyn integrates the lines over the sub-step with the
        effector moving at the mid-step velocity and the unstretched lengths following their rates.
        """
        if not self.started:
            self.start(lengths_m)
        h = float(dt_s)
        if not h > 0.0:
            return
        lib = self._lib
        lines = self._line_ptr
        defect, drate = self._defect, self._defect_rate
        lmin = math.inf
        for i in range(self.n):
            Li = float(lengths_m[i])
            Lmd = Li - defect[i]
            lib.set_ulen(lines[i], Lmd)
            lib.set_ulenv(lines[i], float(rates_m_s[i]) - drate[i])
            self._lengths[i] = Li
            defect[i] += drate[i] * h
            if Lmd < lmin:
                lmin = Lmd
        # MoorDyn's step must stay below the stability limit of the shortest line (it changes as the
        # winches move): re-set it when it would be exceeded, or is 20 % below what is allowed.
        allowed = min(_CFL * 2.0 * math.pi * (lmin / self.segments) * math.sqrt(self._mass_per_m / self.EA), self.substep_s)
        if allowed < self._dtm or allowed > 1.2 * self._dtm:
            lib.set_dt(self._sys_ptr, allowed)
            self._dtm = allowed
        m = self.mass_kg
        meff = m + self._m_end
        c = self.c_damp
        fe = self.external_force_N
        ldx, ldy, ldz = float(fe[0]), float(fe[1]), float(fe[2]) - m * self.g
        p, v, f = self._p, self._v, self._f
        half = 0.5 * h / meff
        x, xd = self._x, self._xd
        vh = self._vh
        load = (ldx, ldy, ldz)
        for k in range(3):
            vh[k] = v[k] + half * (f[k] + load[k] - c * v[k])
            x[k] = p[k]
            xd[k] = vh[k]
        zg = self._ground_md
        if p[2] < zg:  # resting on the pond bottom (see _GROUND_*)
            vh[2] += half * self._ground_force(p[2], v[2])
            xd[2] = vh[2]
        self._dt.value = h
        rc = lib.step(self._sys_ptr, x, xd, self._fo, ctypes.byref(self._t), ctypes.byref(self._dt))
        if rc != 0:
            raise RuntimeError(f"MoorDyn Step failed at t = {self.time_s:.3f} s (error {rc})")
        fo = self._fo
        denom = 1.0 + half * c
        for k in range(3):
            p[k] += h * vh[k]
            f[k] = fo[k]
            v[k] = (vh[k] + half * (f[k] + load[k])) / denom
        if p[2] < zg:
            v[2] += half * self._ground_force(p[2], vh[2]) / denom
        self.time_s += h
        self._since_defect += h
        if self._since_defect >= _DEFECT_EVERY_S:
            self._update_defect_rate(lengths_m, rates_m_s, h)

    def _ground_force(self, z: float, vz: float) -> float:
        """The pond bottom's push on the effector below ``workspace.ground_z_m``, N (never a pull)."""
        pen = self._ground_md - z
        return max(0.0, _GROUND_STIFFNESS_N_M * pen - _GROUND_DAMPING_N_S_M * vz)

    def _update_defect_rate(self, lengths_m, rates_m_s, h: float) -> None:
        """Ramp each line's chord correction toward its value for the configuration now."""
        self._since_defect = 0.0
        L = np.array([float(lengths_m[i]) + float(rates_m_s[i]) * h for i in range(self.n)])
        loads = (self.mass_kg, float(self.external_force_N[0]), float(self.external_force_N[1]),
                 float(self.external_force_N[2]))
        if np.abs(L - self._defect_L).max() <= _DEFECT_DL_M and loads == self._defect_loads:
            self._defect_rate[:] = 0.0
            return
        target = self._defects_for(L, loads)
        if target is None:  # no taut static equilibrium (a break, slack cables): keep the correction
            self._defect_rate[:] = 0.0
            return
        self._defect_rate[:] = (target - self._defect) / _DEFECT_EVERY_S

    def _defects_for(self, L: np.ndarray, loads: tuple) -> np.ndarray | None:
        """The chord corrections (m) for drum lengths L under ``loads`` (mass, Fx, Fy, Fz), from the
        static rope's tensions; None when the static rope has no equilibrium with every line taut."""
        from .plant import Plant

        if self._defect_static is None or loads != self._defect_loads:
            m, fx, fy, fz = loads
            robot = self.robot.with_overrides([f"effector.mass_kg={m!r}", f"effector.external_force_N=[{fx!r}, {fy!r}, {fz!r}]"])
            self._defect_static = Plant(robot)  # (the previous state stays a good warm start)
            for i, b in enumerate(self.broken):
                if b:
                    self._defect_static.break_cable(i)
        self._defect_loads = loads
        self._defect_L = np.array(L, dtype=float)
        try:
            st = self._defect_static.settle(L, warm=self._defect_warm)
        except Exception:
            return None
        if st.status != "ok" or not st.converged:
            self._defect_warm = None
            return None
        self._defect_warm = st
        w = self.robot.cable_weight
        return np.array([chord_defect(st.H_N[i], st.V_N[i], L[i], self.segments, w) for i in range(self.n)])

    # --- diagnostics (not on the cycle path) ---------------------------------------------------------
    def energy(self) -> dict[str, float]:
        """The mechanical energy now, J: the effector's and the ropes' (from MoorDyn's node states).

        ``effector_kinetic`` (effector + payload + the lines' end nodes moving with it),
        ``effector_potential`` (its weight and the external force; the end nodes' weight is counted
        with the ropes), ``rope_kinetic`` (internal nodes), ``rope_potential`` (every node's weight as
        MoorDyn applies it, buoyancy included), ``elastic`` (sum over segments of EA/(2 l) stretch^2,
        none in compression), ``total``. Potential energies relative to z = 0 of frame {A}.
        """
        import moordyn

        zo = self._z_offset
        p, v = self._p, self._v
        m = self.mass_kg
        fe = self.external_force_N
        pa = np.array([p[0], p[1], p[2] + zo])
        e_kin = 0.5 * (m + self._m_end) * float(np.dot(v, v))
        e_pot = m * self.g * pa[2] - float(np.dot(fe, pa))
        r_kin = r_pot = elastic = 0.0
        for i, line in enumerate(self._lines):
            nn = moordyn.GetLineNumberNodes(line)
            L = moordyn.GetLineUnstretchedLength(line)
            lseg = L / (nn - 1)
            prev = None
            for j in range(nn):
                r = np.array(moordyn.GetLineNodePos(line, j), dtype=float)
                r[2] += zo
                wgt = np.array(moordyn.GetLineNodeWeight(line, j), dtype=float)
                r_pot -= float(np.dot(wgt, r))
                if 0 < j < nn - 1 or (j == nn - 1 and self.broken[i]):
                    vel = np.array(moordyn.GetLineNodeVel(line, j), dtype=float)
                    mass = np.array(moordyn.GetLineNodeM(line, j), dtype=float)
                    r_kin += 0.5 * float(vel @ mass @ vel)
                if prev is not None:
                    stretch = float(np.linalg.norm(r - prev)) - lseg
                    if stretch > 0:
                        elastic += 0.5 * self.EA / lseg * stretch * stretch
                prev = r
        total = e_kin + e_pot + r_kin + r_pot + elastic
        return {"effector_kinetic": e_kin, "effector_potential": e_pot, "rope_kinetic": r_kin,
                "rope_potential": r_pot, "elastic": elastic, "total": total}

    def close(self) -> None:
        """Release MoorDyn (also done when the plant is garbage-collected)."""
        import moordyn

        if self._system is not None:
            system, self._system = self._system, None
            self._lines, self._effector, self._line_ptr = [], None, []
            with contextlib.suppress(Exception):
                moordyn.Close(system)

    def __del__(self) -> None:
        with contextlib.suppress(Exception):
            self.close()
