"""The PDO layout the master writes to every drive, and where each cable's load cell is read.

Read from the robot description (``[pdo]``, ``[load_cell]``, per winch ``load_cell_node_id``, ``eds``,
``bus``); without those keys it is today's layout of :mod:`protocol.pdo`:

* RPDO1 = controlword 0x6040 (16 bit) + target position 0x607A (32 bit), SYNC 1;
* TPDO1 = statusword 0x6041 (16) + position actual value 0x6064 (32) + the load cell's object
  (0x2100, 16 bit, units of ``load_cell.resolution_N``), SYNC 1.

A mapping entry is written ``"0xIIII:SS/BITS"`` (index, subindex, bit length), as in CiA 306's
mapping values ``(index << 16) | (subindex << 8) | bits``. The controller decodes the entries it has a
role for (statusword, position actual value, the load cell's object) and skips the others.

The load cell (``[load_cell] source``):

* ``"drive"``: an object of the drive (``object``, ``bits``, ``signed``), mapped into one of its
  TPDOs (the default layout appends it to TPDO1); tension_N = ``raw_scale_N`` x raw + ``raw_offset_N``
  (defaults: ``resolution_N`` and 0, today's 0x2100).
* ``"node"``: a CiA 404 measuring device of its own, node id ``winch.N.load_cell_node_id``, whose
  TPDO1 carries the process value (default 0x9130:01, INTEGER32, in units of 0.1 N with the decimal
  digits 0x6132 = 1: ``raw_scale_N`` 0.1); its heartbeat is supervised like a drive's.

Units: N for the tensions, ms for the event timer, 100 us for the inhibit time (CiA 301).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from . import objects as obj
from .errors import InputError

DEFAULT_EDS = "winch_drive.eds"
LOAD_CELL_404_EDS = "load_cell_404.eds"
#: CiA 404: AI input process value, INTEGER32 (sub n = channel n), scaled by the decimal digits 0x6132.
AI_INPUT_PV_I32 = 0x9130
AI_DECIMAL_DIGITS_PV = 0x6132
MAX_PDO_BITS = 64
PDO_NUMBERS = (1, 2, 3, 4)
_ENTRY = re.compile(r"^\s*0x([0-9A-Fa-f]{4}):([0-9A-Fa-f]{1,2})/(\d{1,2})\s*$")
_OBJECT = re.compile(r"^\s*0x([0-9A-Fa-f]{4}):([0-9A-Fa-f]{1,2})\s*$")
SOURCES = ("drive", "node")

# Roles of a mapped object (what the controller does with it).
ROLE_NONE, ROLE_STATUSWORD, ROLE_POSITION, ROLE_TENSION, ROLE_CONTROLWORD, ROLE_TARGET = range(6)


@dataclass(frozen=True)
class MapEntry:
    """One mapped object: index, subindex, bit length."""

    index: int
    subindex: int
    bits: int

    @property
    def value(self) -> int:
        """The mapping parameter value, e.g. 0x60410010."""
        return (self.index << 16) | (self.subindex << 8) | self.bits

    def __str__(self) -> str:
        return f"0x{self.index:04X}:{self.subindex:02X}/{self.bits}"

    @classmethod
    def parse(cls, text: Any, key: str) -> "MapEntry":
        m = _ENTRY.match(text) if isinstance(text, str) else None
        if m is None:
            raise InputError(f"{key}: mapping entry {text!r} is not \"0xIIII:SS/BITS\"")
        bits = int(m.group(3))
        if bits not in (8, 16, 32):
            raise InputError(f"{key}: {text!r}: the controller decodes 8, 16 or 32 bit entries, not {bits}")
        return cls(int(m.group(1), 16), int(m.group(2), 16), bits)


def parse_object(text: Any, key: str) -> tuple[int, int]:
    """``"0xIIII:SS"`` -> (index, subindex)."""
    m = _OBJECT.match(text) if isinstance(text, str) else None
    if m is None:
        raise InputError(f"{key}: object {text!r} is not \"0xIIII:SS\"")
    return int(m.group(1), 16), int(m.group(2), 16)


@dataclass(frozen=True)
class PdoSpec:
    """One PDO the master configures: number (1..4), entries, transmission type, inhibit, event timer."""

    number: int
    entries: tuple[MapEntry, ...]
    transmission_type: int = 1
    inhibit_100us: int = 0
    event_timer_ms: int = 0

    @property
    def bits(self) -> int:
        return sum(e.bits for e in self.entries)


@dataclass(frozen=True)
class LoadCellSource:
    """Where cable i's tension is read: an object of its drive, or a CiA 404 node of its own."""

    source: str                 # "drive" | "node"
    index: int
    subindex: int
    bits: int
    signed: bool
    scale_N: float              # N per raw unit
    offset_N: float             # N at raw 0
    node_id: int | None = None  # the CiA 404 node ("node")
    heartbeat_ms: int = 0       # its producer heartbeat ("node")

    @property
    def entry(self) -> MapEntry:
        return MapEntry(self.index, self.subindex, self.bits)

    def describe(self) -> str:
        where = f"CiA 404 node {self.node_id}" if self.source == "node" else "drive object"
        return (f"{where} 0x{self.index:04X}:{self.subindex:02X} ({self.bits} bit {'signed' if self.signed else 'unsigned'}),"
                f" tension = {self.scale_N:g} N x raw + {self.offset_N:g} N")


@dataclass(frozen=True)
class DriveLayout:
    """Cable i's PDOs as the master writes them, its EDS, its load cell and its bus line (index)."""

    node_id: int
    rpdos: tuple[PdoSpec, ...]
    tpdos: tuple[PdoSpec, ...]
    load_cell: LoadCellSource
    eds: str                    # path of the drive's EDS
    line: int = 0

    def role(self, e: MapEntry) -> int:
        """What the controller does with a mapped object."""
        key = (e.index, e.subindex)
        if key == (obj.STATUSWORD, 0):
            return ROLE_STATUSWORD
        if key == (obj.POSITION_ACTUAL_VALUE, 0):
            return ROLE_POSITION
        if key == (obj.CONTROLWORD, 0):
            return ROLE_CONTROLWORD
        if key == (obj.TARGET_POSITION, 0):
            return ROLE_TARGET
        lc = self.load_cell
        if lc.source == "drive" and key == (lc.index, lc.subindex):
            return ROLE_TENSION
        return ROLE_NONE


def struct_char(bits: int, signed: bool) -> str:
    return {(8, False): "B", (8, True): "b", (16, False): "H", (16, True): "h",
            (32, False): "I", (32, True): "i"}[(bits, signed)]


def resolve_eds(name: str, robot: Any = None) -> str:
    """An EDS named in the description: a file packaged in protocol/, or a path (relative to the
    description's file)."""
    packaged = resources.files("protocol").joinpath(name)
    if "/" not in name and packaged.is_file():
        return str(packaged)
    p = Path(name)
    if not p.is_absolute() and robot is not None:
        src = str(getattr(robot, "source", ""))
        if src and not src.startswith("("):
            p = Path(src).parent / p
    return str(p)


# ---- from the description ------------------------------------------------------------------------

def load_cell_source(robot: Any, cable: int) -> LoadCellSource:
    """The load cell of cable ``cable`` (0-based)."""
    raw = robot.raw if hasattr(robot, "raw") else robot
    lc = raw.get("load_cell", {})
    source = lc.get("source", "drive")
    res = float(lc.get("resolution_N", 1.0))
    w = raw["winch"][cable]
    if source == "node":
        index, sub = parse_object(lc.get("object", f"0x{AI_INPUT_PV_I32:04X}:01"), "load_cell.object")
        return LoadCellSource("node", index, sub, int(lc.get("bits", 32)), bool(lc.get("signed", True)),
                              float(lc.get("raw_scale_N", 0.1)), float(lc.get("raw_offset_N", 0.0)),
                              node_id=int(w["load_cell_node_id"]),
                              heartbeat_ms=int(lc.get("node_heartbeat_ms", raw["drive"]["heartbeat_ms"])))
    index, sub = parse_object(lc.get("object", f"0x{obj.LOAD_CELL_TENSION:04X}:00"), "load_cell.object")
    return LoadCellSource("drive", index, sub, int(lc.get("bits", 16)), bool(lc.get("signed", False)),
                          float(lc.get("raw_scale_N", res)), float(lc.get("raw_offset_N", 0.0)))


def _pdo_list(table: dict, prefix: str, default: dict[int, tuple[MapEntry, ...]], key: str) -> dict[int, tuple[MapEntry, ...]]:
    given = {n: table[f"{prefix}{n}"] for n in PDO_NUMBERS if f"{prefix}{n}" in table}
    if not given:
        return default
    out = {}
    for n, entries in given.items():
        if not isinstance(entries, list):
            raise InputError(f"{key}.{prefix}{n}: expected a list of \"0xIIII:SS/BITS\" entries")
        out[n] = tuple(MapEntry.parse(e, f"{key}.{prefix}{n}") for e in entries)
    return out


def drive_layout(robot: Any, cable: int) -> DriveLayout:
    """The layout of cable ``cable`` (0-based) from the description; today's without a [pdo] table."""
    raw = robot.raw if hasattr(robot, "raw") else robot
    table = raw.get("pdo", {})
    lc = load_cell_source(robot, cable)
    w = raw["winch"][cable]
    sw, pos = MapEntry(obj.STATUSWORD, 0, 16), MapEntry(obj.POSITION_ACTUAL_VALUE, 0, 32)
    tpdo1 = (sw, pos) + ((lc.entry,) if lc.source == "drive" else ())
    rpdo = _pdo_list(table, "rpdo", {1: (MapEntry(obj.CONTROLWORD, 0, 16), MapEntry(obj.TARGET_POSITION, 0, 32))}, "pdo")
    tpdo = _pdo_list(table, "tpdo", {1: tpdo1}, "pdo")
    inhibit = int(table.get("tpdo_inhibit_100us", 0))
    event = int(table.get("tpdo_event_timer_ms", 0))
    rpdos = tuple(PdoSpec(n, e) for n, e in sorted(rpdo.items()))
    tpdos = tuple(PdoSpec(n, e, 1, inhibit, event) for n, e in sorted(tpdo.items()))
    eds = w.get("eds", raw.get("drive", {}).get("eds", DEFAULT_EDS))
    lines = line_names(raw)
    line = lines.index(w["bus"]) if "bus" in w else 0
    return DriveLayout(int(w["node_id"]), rpdos, tpdos, lc, resolve_eds(eds, robot), line)


def line_names(raw: dict) -> list[str]:
    """The names of the description's bus lines (``[[bus.line]]``), or ``["bus"]`` for one bus."""
    lines = raw.get("bus", {}).get("line") or []
    return [str(l.get("name", f"line{i + 1}")) for i, l in enumerate(lines)] or ["bus"]


def bus_lines(robot: Any) -> list[dict[str, Any]]:
    """Every bus line with its keys filled in: name, interface (or None), channel (or None), bitrate."""
    raw = robot.raw if hasattr(robot, "raw") else robot
    bus = raw["bus"]
    lines = bus.get("line") or [{}]
    out = []
    for i, l in enumerate(lines):
        out.append({"name": str(l.get("name", "bus" if not bus.get("line") else f"line{i + 1}")),
                    "interface": l.get("interface"), "channel": l.get("channel"),
                    "bitrate_bit_s": int(l.get("bitrate_bit_s", bus["bitrate_bit_s"]))})
    return out


def validate_layouts(raw: dict) -> None:
    """The description's PDO, load-cell and bus-line keys, per winch (InputError naming the key)."""
    lc = raw.get("load_cell", {})
    source = lc.get("source", "drive")
    if source not in SOURCES:
        raise InputError(f"load_cell.source: must be one of {', '.join(SOURCES)}, got {source!r}")
    bits = lc.get("bits")
    if bits is not None and bits not in (8, 16, 32):
        raise InputError(f"load_cell.bits: must be 8, 16 or 32, got {bits}")
    if "raw_scale_N" in lc and not lc["raw_scale_N"] != 0:
        raise InputError("load_cell.raw_scale_N: must not be 0")
    bus = raw.get("bus", {})
    lines = bus.get("line")
    if lines is not None:
        if not isinstance(lines, list) or not lines or not all(isinstance(l, dict) for l in lines):
            raise InputError("bus.line: expected [[bus.line]] tables")
        names = []
        for i, l in enumerate(lines, start=1):
            for k, v in l.items():
                if k not in ("name", "interface", "channel", "bitrate_bit_s"):
                    raise InputError(f"bus.line.{i}.{k}: unknown key")
                if k == "bitrate_bit_s":
                    if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
                        raise InputError(f"bus.line.{i}.bitrate_bit_s: expected a positive integer, got {v!r}")
                elif not isinstance(v, str):
                    raise InputError(f"bus.line.{i}.{k}: expected a string, got {v!r}")
            names.append(l.get("name", f"line{i}"))
        if len(set(names)) != len(names):
            raise InputError("bus.line: two lines have the same name")
    names = line_names(raw)
    lc_ids = []
    for i, w in enumerate(raw["winch"], start=1):
        if "bus" in w and w["bus"] not in names:
            raise InputError(f"winch.{i}.bus: no bus line named {w['bus']!r} (lines: {', '.join(names)})")
        if source == "node":
            if "load_cell_node_id" not in w:
                raise InputError(f"winch.{i}.load_cell_node_id: missing (load_cell.source is \"node\")")
            nid = w["load_cell_node_id"]
            if not 1 <= nid <= 127:
                raise InputError(f"winch.{i}.load_cell_node_id: must be a CANopen node id 1..127, got {nid}")
            lc_ids.append(nid)
        layout = drive_layout(raw, i - 1)
        roles = [layout.role(e) for t in layout.tpdos for e in t.entries]
        for name, role in (("statusword 0x6041:00", ROLE_STATUSWORD), ("position actual value 0x6064:00", ROLE_POSITION)):
            if role not in roles:
                raise InputError(f"pdo: no TPDO maps the {name}")
        if source == "drive" and ROLE_TENSION not in roles:
            raise InputError(f"pdo: no TPDO maps the load cell's object {layout.load_cell.entry}")
        rroles = [layout.role(e) for r in layout.rpdos for e in r.entries]
        for name, role in (("controlword 0x6040:00", ROLE_CONTROLWORD), ("target position 0x607A:00", ROLE_TARGET)):
            if role not in rroles:
                raise InputError(f"pdo: no RPDO maps the {name}")
        if len(layout.rpdos) != 1 or len(layout.rpdos[0].entries) != 2 or layout.rpdos[0].entries[0].index != obj.CONTROLWORD:
            raise InputError("pdo.rpdo1: the controller sends one RPDO, controlword 0x6040:00/16 then target 0x607A:00/32")
        for p in layout.tpdos + layout.rpdos:
            if p.bits > MAX_PDO_BITS:
                kind = "tpdo" if p in layout.tpdos else "rpdo"
                raise InputError(f"pdo.{kind}{p.number}: {p.bits} bits exceed a classic CAN frame's 64 "
                                 f"(map the rest into another PDO)")
    drive_ids = [w["node_id"] for w in raw["winch"]]
    for i, nid in enumerate(lc_ids, start=1):
        if nid in drive_ids or lc_ids.index(nid) != i - 1 or nid == bus.get("master_node_id"):
            raise InputError(f"winch.{i}.load_cell_node_id: node id {nid} is used twice")


def line_endpoints(robot: Any, interface: str | None, channel: str | None) -> list[tuple[str, str, int]]:
    """(interface, channel, bitrate) of every bus line to open. A line's own ``interface`` / ``channel``
    win; a line without them takes the command line's ``--interface`` and (the first line only)
    ``--channel``. Raises InputError naming the line that has no channel."""
    out = []
    for k, l in enumerate(bus_lines(robot)):
        itf = l["interface"] or interface
        ch = l["channel"] or (channel if k == 0 else None)
        if itf is None or ch is None:
            raise InputError(f"bus.line.{k + 1} ({l['name']}): no {'interface' if itf is None else 'channel'}: "
                             f"give it in the description's [[bus.line]] table")
        out.append((itf, ch, l["bitrate_bit_s"]))
    return out


def check_eds_files(robot: Any) -> None:
    """Every drive's EDS exists (InputError naming the key otherwise): checked before any frame."""
    raw = robot.raw if hasattr(robot, "raw") else robot
    for i, w in enumerate(raw["winch"]):
        path = drive_layout(robot, i).eds
        if not Path(path).is_file():
            key = f"winch.{i + 1}.eds" if "eds" in w else "drive.eds"
            raise InputError(f"{key}: no EDS file {path}")
