"""The robot description: geometry, cable, drums, drives, bus, limits (TOML), loaded and validated.

Both the controller and the emulator read the same description. Keys are dotted paths into the TOML
(``cable.diameter_m``, ``winch.2.anchor_m`` with cables numbered from 1 in the thesis' order).
Every value is in SI units; the frame is {A}: origin at the centre of the pond surface, z up.

A description is refused, with an :class:`InputError` that names the key, when it has unknown keys,
missing keys, values of the wrong type, non-finite values where a finite one is needed, or
non-physical values (mass <= 0, fewer than 4 winches, coincident anchors, Tmin > Tmax, ...).
"""

from __future__ import annotations

import copy
import math
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Iterable

from .errors import InputError

DEFAULT_ROBOT = "thesis.toml"

# The schema: section -> key -> (kind, constraint). kinds: "float", "int", "vec3", "str", "range2".
# Constraints: "pos" (> 0, finite), "nonneg" (>= 0, finite), "pos_or_inf" (> 0, inf allowed),
# "finite", "nonneg_or_inf", None.
_SCHEMA: dict[str, dict[str, tuple[str, str | None]]] = {
    "": {"name": ("str", None), "gravity_m_s2": ("float", "pos")},
    "effector": {
        "mass_kg": ("float", "pos"),
        "external_force_N": ("vec3", "finite"),
        "start_pose_m": ("vec3", "finite"),
    },
    "cable": {
        "diameter_m": ("float", "pos"),
        "density_kg_m3": ("float", "pos"),
        "axial_stiffness_N": ("float", "pos_or_inf"),
    },
    "tension": {"min_N": ("float", "nonneg"), "max_N": ("float", "pos_or_inf"), "slack_N": ("float", "nonneg")},
    "workspace": {
        "x_m": ("range2", "finite"),
        "y_m": ("range2", "finite"),
        "z_m": ("range2", "finite"),
        "ground_z_m": ("float", "finite"),
    },
    "drum": {"radius_m": ("float", "pos"), "encoder_counts_per_rev": ("int", "pos")},
    "drive": {
        "max_speed_m_s": ("float", "pos"),
        "max_accel_m_s2": ("float", "pos"),
        "servo_time_constant_s": ("float", "nonneg"),
        "following_error_window_m": ("float", "pos"),
        "following_error_timeout_ms": ("int", "nonneg"),
        "heartbeat_ms": ("int", "pos"),
        "quick_stop_option": ("int", None),
        "quick_stop_decel_m_s2": ("float", "pos"),
        "fault_reaction_cycles": ("int", "nonneg"),
        "eds": ("str", None),   # the drives' EDS (packaged name or path; default winch_drive.eds)
    },
    # gain and offset_N: the real load cell's calibration error (reading = gain * tension + offset_N
    # + noise); the controller's model keeps 1 and 0, a --plant-set makes the plant's differ.
    "load_cell": {"noise_N": ("float", "nonneg"), "resolution_N": ("float", "pos"), "gain": ("float", "pos"),
                  "offset_N": ("float", "finite"),
                  # where the controller reads the tension (protocol/pdo_layout.py; defaults: today's 0x2100)
                  "source": ("str", None), "object": ("str", None), "bits": ("int", "pos"), "signed": ("bool", None),
                  "raw_scale_N": ("float", "finite"), "raw_offset_N": ("float", "finite"),
                  "node_heartbeat_ms": ("int", "pos")},
    # The PDO layout the master writes (protocol/pdo_layout.py; optional, default today's layout).
    "pdo": {**{f"{k}pdo{n}": ("list", None) for k in "rt" for n in (1, 2, 3, 4)},
            "tpdo_inhibit_100us": ("int", "nonneg"), "tpdo_event_timer_ms": ("int", "nonneg")},
    # The emulated robot's plant (winch_emulator): optional table, every key has a default (_DEFAULTS).
    "plant": {
        "model": ("str", None),
        "segments": ("int", "pos"),
        "damping_ratio": ("float", "nonneg"),
        "drag_coefficient": ("float", "nonneg"),
        "axial_damping_ratio": ("float", "nonneg"),
        "air_density_kg_m3": ("float", "nonneg"),
        "substep_s": ("float", "pos"),
    },
    "bus": {
        "bitrate_bit_s": ("int", "pos"),
        "max_load": ("float", "pos"),
        "master_node_id": ("int", "pos"),
        "master_heartbeat_ms": ("int", "pos"),
        "master_heartbeat_timeout_ms": ("int", "pos"),
        "drive_heartbeat_timeout_ms": ("int", "pos"),
        "line": ("list", None),  # [[bus.line]]: name, interface, channel, bitrate_bit_s (protocol/pdo_layout.py)
    },
    # Optional tables (every key optional; controller/loop/estimator.py PayloadParams has the defaults).
    "payload": {
        "mass_min_kg": ("float", "pos"),
        "mass_max_kg": ("float", "pos"),
        "mass_rate_kg_s": ("float", "pos"),
        "mass_process_kg": ("float", "nonneg"),
        "mass_sigma0_kg": ("float", "pos"),
        "accel_process": ("float", "pos"),
        "r_pos_m": ("float", "pos"),
        "force_sigma_N": ("float", "pos"),
        "innovation_gate": ("float", "nonneg"),
        "innovation_release_s": ("float", "pos"),
        "innovation_release_kg": ("float", "pos"),
        "load_cell_gate": ("float", "pos"),
        "load_cell_hold_s": ("float", "nonneg"),
        "load_cell_window_s": ("float", "pos"),
        "mass_filter_s": ("float", "nonneg"),   # low-pass of the mass the wrench uses, s
        "tension_inertia_N_s2_m": ("float", "nonneg"),  # ropes' vertical inertia off each tower tension (estimate)
        "damping_N_s_m": ("vec3", "nonneg"),    # active damping gains, N s/m ({A})
        "rope_inertia_kg": ("vec3", "nonneg"),  # diagonal, kg ({A}): the ropes' share in the feed-forward
    },
    "motion": {"max_jerk_m_s3": ("float", "pos_or_inf")},
    # Active damping through the cables (controller/loop/damping.py DampingParams has the defaults).
    "damping": {
        "gain_s": ("vec3", "nonneg"),            # K_d per axis, s: pose shift per m/s of velocity error
        "integral_per_s": ("vec3", "nonneg"),    # K_i per axis, 1/s: the pose error's integral rate
        "max_shift_m": ("float", "nonneg"),      # bound of each axis' shift, m
        "integral_max_m": ("float", "nonneg"),   # bound of each axis' integral share, m
        "max_rate_m_s": ("float", "pos"),        # bound of the shift's rate, m/s
        "max_accel_m_s2": ("float", "pos"),      # bound of the shift's change of rate, m/s^2
        "workspace_margin_m": ("float", "nonneg"),
        "velocity_filter_s": ("float", "nonneg"),  # low-pass of the velocity error, s
        "cable_gain_m_s_N": ("float", "nonneg"),   # collocated: pay-out rate per N of tension error, m/(s N)
        "cable_highpass_s": ("float", "nonneg"),   # its high-pass of the tension error, s
        "cable_leak_s": ("float", "nonneg"),       # its offset's return to zero, s
        "cable_max_offset_m": ("float", "nonneg"), # bound of each cable's offset, m
        "cable_vertical_inertia_N_s2_m": ("float", "finite"),  # tower tension per m/s^2 of planned a_z, N
    },
    # Optional table (every key optional; controller/loop/rope_identification.py RopeIdParams has the
    # defaults): the online identification of the ropes' EA and weight per metre.
    "rope_identification": {
        "window_s": ("float", "pos"),
        "sigma_tension_N": ("float", "pos"),
        "sigma_force_N": ("float", "pos"),
        "prior_sigma": ("float", "pos"),
        "apply_sigma_weight": ("float", "pos"),
        "apply_sigma_ea": ("float", "pos"),
        "freeze_sigma_weight": ("float", "pos"),
        "weight_deadband": ("float", "nonneg"),
        "rate_per_s": ("float", "pos"),
        "ea_scale_min": ("float", "pos"),
        "ea_scale_max": ("float", "pos"),
        "weight_scale_min": ("float", "pos"),
        "weight_scale_max": ("float", "pos"),
        "gate": ("float", "pos"),
        "pretension_N": ("float", "nonneg"),
        "pretension_s": ("float", "pos"),
        "ea_rate_per_s": ("float", "pos"),
        "ea_deadband": ("float", "nonneg"),
        "calibration_mass_kg": ("float", "nonneg"),
    },
    # Safety supervision (controller/loop/safety.py): debounce times, windows and tolerances. The
    # whole table is optional: a description without it gets SAFETY_DEFAULTS (recorded in run.json).
    "safety": {
        "slack_debounce_ms": ("float", "nonneg"),
        "overload_debounce_ms": ("float", "nonneg"),
        "break_debounce_ms": ("float", "nonneg"),
        "break_window_ms": ("float", "pos"),
        "encoder_window_ms": ("float", "pos"),
        "encoder_tolerance_m": ("float", "pos"),
        "encoder_freeze_m": ("float", "pos"),
        "encoder_debounce_ms": ("float", "nonneg"),
        "estimator_window_ms": ("float", "pos"),
        "estimator_false_alarm": ("float", "pos"),
        "estimator_nis_scale": ("float", "pos"),
        "estimator_debounce_ms": ("float", "nonneg"),
        "capacity_margin": ("float", "nonneg"),
        "capacity_window_ms": ("float", "pos"),
        "capacity_debounce_ms": ("float", "nonneg"),
        "tpdo_speed_factor": ("float", "pos"),
        "tpdo_tension_rate_N_s": ("float", "pos"),
        "tpdo_reject_limit": ("int", "pos"),
        "tpdo_reject_window_ms": ("float", "pos"),
        # After a cable break (controller/loop/recovery.py): "recover" | "quick-stop", and the recovery
        # target's least height above the pond surface, m.
        "cable_break_response": ("str", None),
        "recovery_height_m": ("float", "nonneg"),
        # The break-safe map (controller/loop/break_safe_region.py: `cablebot study break-safe`'s CSV; a
        # bare name packaged in protocol/robots/, else relative to this file; "" none) and whether a path
        # must stay where a break can be caught (run and serve refuse it otherwise; else the run reports
        # the path's unsafe share).
        "break_safe_map": ("str", None),
        "require_break_safe": ("bool", None),
    },
}
_OPTIONAL_TABLES = {"payload", "motion", "damping", "rope_identification", "pdo"}
_WINCH_SCHEMA: dict[str, tuple[str, str | None]] = {
    "node_id": ("int", "pos"), "anchor_m": ("vec3", "finite"),
    # Optional: this winch's load cell's calibration error, instead of the [load_cell] table's gain and
    # offset_N (the emulated plant's; `--plant-set winch.2.load_cell_gain=1.2`: one cell 20 % high).
    "load_cell_gain": ("float", "pos"), "load_cell_offset_N": ("float", "finite"),
    # Optional (protocol/pdo_layout.py): the CiA 404 load-cell node of this cable (load_cell.source =
    # "node"), the drive's EDS (instead of drive.eds; the emulator emulates the model of that EDS), its bus line.
    "load_cell_node_id": ("int", "pos"), "eds": ("str", None), "bus": ("str", None),
}
_WINCH_OPTIONAL = {"load_cell_gain", "load_cell_offset_N", "load_cell_node_id", "eds", "bus"}
_OPTIONAL = {("", "name"), ("effector", "external_force_N"), ("load_cell", "gain"), ("load_cell", "offset_N"),
             ("load_cell", "source"), ("load_cell", "object"), ("load_cell", "bits"), ("load_cell", "signed"),
             ("load_cell", "raw_scale_N"), ("load_cell", "raw_offset_N"), ("load_cell", "node_heartbeat_ms"),
             ("drive", "eds"), ("bus", "line")}

#: Values of keys a description may leave out (descriptions written before the safety supervision
#: keep working). The packaged descriptions set every one explicitly, with the reasons for its value;
#: these are the same values.
SAFETY_DEFAULTS: dict[str, Any] = {
    "slack_debounce_ms": 100.0, "overload_debounce_ms": 50.0, "break_debounce_ms": 20.0,
    "break_window_ms": 100.0, "encoder_window_ms": 200.0, "encoder_tolerance_m": 0.005,
    "encoder_freeze_m": 0.0005, "encoder_debounce_ms": 100.0, "estimator_window_ms": 500.0, "estimator_false_alarm": 1e-6,
    "estimator_nis_scale": 10.0,   "estimator_debounce_ms": 300.0, "capacity_margin": 0.1, "capacity_window_ms": 500.0,
    "capacity_debounce_ms": 200.0, "tpdo_speed_factor": 1.5, "tpdo_tension_rate_N_s": 2.0e6,
    "tpdo_reject_limit": 5, "tpdo_reject_window_ms": 1000.0,
    "cable_break_response": "quick-stop", "recovery_height_m": 1.0,
    "break_safe_map": "", "require_break_safe": False,
}
#: ``[safety] cable_break_response``'s values (controller/loop/recovery.py).
CABLE_BREAK_RESPONSES = ("recover", "quick-stop")
TENSION_SLACK_DEFAULT_N = 1500.0


def _fill_defaults(raw: dict[str, Any]) -> None:
    """Add the optional safety keys a description leaves out (in place), before validation."""
    t = raw.get("tension")
    if isinstance(t, dict):
        t.setdefault("slack_N", TENSION_SLACK_DEFAULT_N)
    s = raw.setdefault("safety", {})
    if isinstance(s, dict):
        for k, v in SAFETY_DEFAULTS.items():
            s.setdefault(k, v)


# Optional tables and the defaults of their keys (a missing key takes its default).
_DEFAULTS: dict[str, dict[str, Any]] = {
    "plant": {
        "model": "dynamic",            # the emulator's plant when no --plant is given: "dynamic" | "static"
        "segments": 20,                # MoorDyn segments per cable (static offset ~0.5 mm at 20, 1/N^2)
        "damping_ratio": 0.02,         # viscous damping of the effector, fraction of critical, vertical mode
        "drag_coefficient": 1.2,       # transverse drag coefficient of the rope in air
        "axial_damping_ratio": 0.0,    # structural damping of each segment's axial mode (MoorDyn BA/-zeta)
        "air_density_kg_m3": 1.225,
        "substep_s": 0.001,            # the plant's largest integration sub-step per SYNC
    },
}
PLANT_MODELS = ("dynamic", "static")


@dataclass(frozen=True)
class Winch:
    """One winch: its CANopen node id and its cable's drawing point (tower top) in {A}, m."""

    node_id: int
    anchor_m: tuple[float, float, float]


@dataclass(frozen=True)
class RobotDescription:
    """A validated robot description. ``raw`` keeps the whole (overridden) TOML as a dict."""

    raw: dict[str, Any]
    source: str

    # Convenience accessors for the values every side needs; everything else is in ``raw``.
    @property
    def name(self) -> str:
        return self.raw.get("name", "")

    @property
    def gravity(self) -> float:
        """Gravitational acceleration, m/s^2 (positive; gravity points along -z)."""
        return float(self.raw["gravity_m_s2"])

    @property
    def mass(self) -> float:
        """End-effector mass, kg."""
        return float(self.raw["effector"]["mass_kg"])

    @property
    def external_force(self) -> tuple[float, float, float]:
        """External force on the end-effector besides gravity, N, frame {A}."""
        return tuple(float(v) for v in self.raw["effector"].get("external_force_N", (0.0, 0.0, 0.0)))  # type: ignore[return-value]

    @property
    def start_pose(self) -> tuple[float, float, float]:
        return tuple(float(v) for v in self.raw["effector"]["start_pose_m"])  # type: ignore[return-value]

    @property
    def cable_diameter(self) -> float:
        return float(self.raw["cable"]["diameter_m"])

    @property
    def cable_density(self) -> float:
        return float(self.raw["cable"]["density_kg_m3"])

    @property
    def linear_density(self) -> float:
        """Cable mass per metre, kg/m: rho * pi/4 * d^2."""
        return self.cable_density * math.pi / 4.0 * self.cable_diameter**2

    @property
    def cable_weight(self) -> float:
        """Cable weight per metre w = rho_L g, N/m."""
        return self.linear_density * self.gravity

    @property
    def axial_stiffness(self) -> float:
        """EA of the cable, N; ``math.inf`` for an inextensible cable."""
        return float(self.raw["cable"]["axial_stiffness_N"])

    @property
    def tension_min(self) -> float:
        return float(self.raw["tension"]["min_N"])

    @property
    def tension_max(self) -> float:
        return float(self.raw["tension"]["max_N"])

    @property
    def winches(self) -> tuple[Winch, ...]:
        return tuple(Winch(int(w["node_id"]), tuple(float(v) for v in w["anchor_m"])) for w in self.raw["winch"])  # type: ignore[misc]

    @property
    def anchors(self) -> list[tuple[float, float, float]]:
        return [w.anchor_m for w in self.winches]

    @property
    def node_ids(self) -> list[int]:
        return [w.node_id for w in self.winches]

    @property
    def n_cables(self) -> int:
        return len(self.raw["winch"])

    def section(self, name: str) -> dict[str, Any]:
        """One TOML table (``drum``, ``drive``, ``bus``, ...), as a dict."""
        return self.raw[name]

    def with_overrides(self, overrides: Iterable[str], flag: str = "--set") -> "RobotDescription":
        """A new validated description with ``KEY=VALUE`` overrides applied (``flag`` names them in errors)."""
        raw = copy.deepcopy(self.raw)
        for item in overrides:
            apply_override(raw, item, flag)
        _fill_defaults(raw)
        validate(raw)
        return RobotDescription(raw, self.source)


def _parse_value(text: str) -> Any:
    """Parse a --set value as a TOML value (numbers, inf, arrays, booleans, quoted strings)."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text  # a bare string


def apply_override(raw: dict[str, Any], item: str, flag: str = "--set") -> None:
    """Apply one ``KEY=VALUE`` to a raw description in place. Unknown keys are refused (named with ``flag``)."""
    if "=" not in item:
        raise InputError(f"{flag} {item!r}: expected KEY=VALUE")
    key, text = item.split("=", 1)
    key = key.strip()
    parts = key.split(".")
    value = _parse_value(text.strip())
    if parts[0] == "winch":
        if len(parts) != 3 or not parts[1].isdigit():
            raise InputError(f"{flag} {key}: winch keys are winch.N.KEY with N the cable number from 1")
        n = int(parts[1])
        winches = raw.get("winch", [])
        if not 1 <= n <= len(winches):
            raise InputError(f"{flag} {key}: there is no winch {n} (cables are numbered 1..{len(winches)})")
        if parts[2] not in _WINCH_SCHEMA:
            raise InputError(f"{flag} {key}: unknown key {parts[2]!r} of a winch")
        winches[n - 1][parts[2]] = value
        return
    if len(parts) == 1:
        section, name = "", parts[0]
    elif len(parts) == 2:
        section, name = parts
    else:
        raise InputError(f"{flag} {key}: unknown key")
    if section not in _SCHEMA or name not in _SCHEMA[section]:
        raise InputError(f"{flag} {key}: unknown key")
    if section:
        raw.setdefault(section, {})[name] = value
    else:
        raw[name] = value


def _check_value(key: str, value: Any, kind: str, constraint: str | None) -> None:
    def number(v: Any, what: str) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise InputError(f"{what}: expected a number, got {v!r}")
        return float(v)

    def check_constraint(x: float, what: str) -> None:
        if math.isnan(x):
            raise InputError(f"{what}: is NaN")
        inf_ok = constraint in ("pos_or_inf", "nonneg_or_inf")
        if math.isinf(x) and not (inf_ok and x > 0):
            raise InputError(f"{what}: must be finite, got {x}")
        if constraint in ("pos", "pos_or_inf") and not x > 0:
            raise InputError(f"{what}: must be > 0, got {x}")
        if constraint in ("nonneg", "nonneg_or_inf") and not x >= 0:
            raise InputError(f"{what}: must be >= 0, got {x}")

    if kind == "bool":
        if not isinstance(value, bool):
            raise InputError(f"{key}: expected true or false, got {value!r}")
    elif kind == "list":
        if not isinstance(value, list):
            raise InputError(f"{key}: expected a list, got {value!r}")
    elif kind == "str":
        if not isinstance(value, str):
            raise InputError(f"{key}: expected a string, got {value!r}")
    elif kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise InputError(f"{key}: expected an integer, got {value!r}")
        check_constraint(float(value), key)
    elif kind == "float":
        check_constraint(number(value, key), key)
    elif kind in ("vec3", "range2"):
        n = 3 if kind == "vec3" else 2
        if not isinstance(value, list) or len(value) != n:
            raise InputError(f"{key}: expected a list of {n} numbers, got {value!r}")
        xs = [number(v, key) for v in value]
        for x in xs:
            check_constraint(x, key)
        if kind == "range2" and not xs[0] < xs[1]:
            raise InputError(f"{key}: expected [min, max] with min < max, got {value!r}")


def validate(raw: dict[str, Any]) -> None:
    """Check a raw description against the schema and physics; raise InputError naming the key.

    The optional safety keys a description leaves out are filled in first (in place)."""
    _fill_defaults(raw)
    for top, value in raw.items():
        if top == "winch":
            continue
        if top in _SCHEMA and top != "":
            if not isinstance(value, dict):
                raise InputError(f"{top}: expected a table")
            for name in value:
                if name not in _SCHEMA[top]:
                    raise InputError(f"{top}.{name}: unknown key")
        elif top not in _SCHEMA[""]:
            raise InputError(f"{top}: unknown key")
    for section, keys in _SCHEMA.items():
        table = raw if section == "" else raw.get(section)
        if table is None and section in _OPTIONAL_TABLES:
            continue
        if table is None:
            if section in _DEFAULTS:
                continue
            raise InputError(f"{section}: missing table")
        for name, (kind, constraint) in keys.items():
            key = f"{section}.{name}" if section else name
            if name not in table:
                if (section, name) in _OPTIONAL or name in _DEFAULTS.get(section, {}) or section in _OPTIONAL_TABLES:
                    continue
                raise InputError(f"{key}: missing")
            _check_value(key, table[name], kind, constraint)
    _check_plant(raw)

    winches = raw.get("winch")
    if not isinstance(winches, list) or not all(isinstance(w, dict) for w in winches):
        raise InputError("winch: expected [[winch]] tables")
    if len(winches) < 4:
        raise InputError(f"winch: at least 4 winches are needed, got {len(winches)}")
    for i, w in enumerate(winches, start=1):
        for name in w:
            if name not in _WINCH_SCHEMA:
                raise InputError(f"winch.{i}.{name}: unknown key")
        for name, (kind, constraint) in _WINCH_SCHEMA.items():
            if name not in w:
                if name in _WINCH_OPTIONAL:
                    continue
                raise InputError(f"winch.{i}.{name}: missing")
            _check_value(f"winch.{i}.{name}", w[name], kind, constraint)
        if not 1 <= w["node_id"] <= 127:
            raise InputError(f"winch.{i}.node_id: must be a CANopen node id 1..127, got {w['node_id']}")
    ids = [w["node_id"] for w in winches]
    for i, nid in enumerate(ids, start=1):
        if ids.index(nid) != i - 1:
            raise InputError(f"winch.{i}.node_id: node id {nid} is used twice")
    anchors = [tuple(float(v) for v in w["anchor_m"]) for w in winches]
    for i in range(len(anchors)):
        for j in range(i):
            if math.dist(anchors[i], anchors[j]) < 1e-6:
                raise InputError(f"winch.{i + 1}.anchor_m: coincides with winch.{j + 1}.anchor_m")
    if raw["bus"]["master_node_id"] in ids or not 1 <= raw["bus"]["master_node_id"] <= 127:
        raise InputError("bus.master_node_id: must be 1..127 and differ from every drive's node id")

    tmin, tmax = float(raw["tension"]["min_N"]), float(raw["tension"]["max_N"])
    if tmin > tmax:
        raise InputError(f"tension.min_N: {tmin} is greater than tension.max_N {tmax}")
    slack = float(raw["tension"]["slack_N"])
    if slack > tmin:
        raise InputError(f"tension.slack_N: {slack} must not exceed tension.min_N {tmin}")
    if raw["drum"]["encoder_counts_per_rev"] > 2**24:
        raise InputError("drum.encoder_counts_per_rev: more than 2^24 counts per revolution overflow the 32-bit position")
    zmax = min(a[2] for a in anchors)
    ws = raw["workspace"]
    if ws["z_m"][1] >= zmax:
        raise InputError(f"workspace.z_m: the top {ws['z_m'][1]} must lie below the lowest anchor ({zmax} m)")
    if ws["ground_z_m"] >= ws["z_m"][0]:
        raise InputError("workspace.ground_z_m: the ground must lie below the workspace")
    sp = raw["effector"]["start_pose_m"]
    for axis, v in zip("xyz", sp):
        lo, hi = ws[f"{axis}_m"]
        if not lo <= v <= hi:
            raise InputError(f"effector.start_pose_m: {axis} = {v} lies outside workspace.{axis}_m [{lo}, {hi}]")
    if raw["bus"]["master_heartbeat_timeout_ms"] <= raw["bus"]["master_heartbeat_ms"]:
        raise InputError("bus.master_heartbeat_timeout_ms: must exceed bus.master_heartbeat_ms")
    if raw["bus"]["drive_heartbeat_timeout_ms"] <= raw["drive"]["heartbeat_ms"]:
        raise InputError("bus.drive_heartbeat_timeout_ms: must exceed drive.heartbeat_ms")
    if raw["drive"]["quick_stop_option"] not in (-1, 0, 1, 2, 3, 4, 5, 6, 7, 8):
        raise InputError("drive.quick_stop_option: 0x605A must be one of -1, 0..8")
    resp = raw["safety"]["cable_break_response"]
    if resp not in CABLE_BREAK_RESPONSES:
        raise InputError(f"safety.cable_break_response: must be one of {', '.join(CABLE_BREAK_RESPONSES)}, got {resp!r}")
    if raw["safety"]["require_break_safe"] and not raw["safety"]["break_safe_map"]:
        raise InputError("safety.require_break_safe: needs safety.break_safe_map (cablebot study break-safe's CSV)")
    from .pdo_layout import validate_layouts

    validate_layouts(raw)


def _check_plant(raw: dict[str, Any]) -> None:
    """The [plant] table's ranges (its types were checked with the schema)."""
    p = {**_DEFAULTS["plant"], **raw.get("plant", {})}
    if p["model"] not in PLANT_MODELS:
        raise InputError(f"plant.model: must be one of {', '.join(PLANT_MODELS)}, got {p['model']!r}")
    if not 2 <= p["segments"] <= 200:
        raise InputError(f"plant.segments: must be 2..200 segments per cable, got {p['segments']}")
    if not p["damping_ratio"] < 1.0:
        raise InputError(f"plant.damping_ratio: must be below 1 (critical damping), got {p['damping_ratio']}")
    if not p["axial_damping_ratio"] <= 2.0:
        raise InputError(f"plant.axial_damping_ratio: must be 0..2, got {p['axial_damping_ratio']}")
    if not p["substep_s"] <= 0.01:
        raise InputError(f"plant.substep_s: must be > 0 and at most 0.01 s, got {p['substep_s']}")


def plant_parameters(robot: "RobotDescription") -> dict[str, Any]:
    """The robot's [plant] table with every missing key at its default (units in the key names)."""
    return {**_DEFAULTS["plant"], **robot.raw.get("plant", {})}


def load_robot(path: str | Path | None = None, overrides: Iterable[str] = ()) -> RobotDescription:
    """Load and validate a robot description; ``path=None`` gives the packaged thesis robot.

    Raises :class:`InputError` (one line, naming the file or key) on anything invalid.
    """
    if path is None:
        source = f"(packaged) {DEFAULT_ROBOT}"
        text = resources.files("protocol.robots").joinpath(DEFAULT_ROBOT).read_text()
    else:
        source = str(path)
        try:
            text = Path(path).read_text()
        except OSError as exc:
            raise InputError(f"--robot {path}: cannot read: {exc.strerror or exc}") from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"--robot {source}: invalid TOML: {exc}") from None
    try:
        _fill_defaults(raw)
        for item in overrides:
            apply_override(raw, item)
        validate(raw)
    except InputError as exc:
        raise InputError(f"robot description {source}: {exc}") from None
    return RobotDescription(raw, source)
