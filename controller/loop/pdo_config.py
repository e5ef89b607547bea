"""The master's PDO configuration of one node in PRE-OPERATIONAL, with canopen's PDO API.

For every RPDO / TPDO the node's EDS declares (canopen's ``node.rpdo.map`` / ``node.tpdo.map``):
read it over SDO (``PdoMap.read``); a PDO of the layout (:mod:`protocol.pdo_layout`) is cleared,
mapped entry by entry (``add_variable``), given its COB-ID of the predefined connection set,
transmission type (SYNC 1), inhibit time and event timer, and written (``PdoMap.save``: COB-ID
invalid, communication parameters, sub0 = 0, entries, sub0 = N, COB-ID valid, the CiA 301 remap
procedure); a PDO the layout does not use is made invalid (COB-ID bit 31). Then every PDO is read
back over SDO and compared with what was written.

A node that refuses (an SDO abort, e.g. 0x06040041 object cannot be mapped, 0x06040042 mapping
exceeds the PDO length) fails the configuration with a :class:`PdoConfigError` naming the node, the
object and the abort code. Blocking SDO: configuration phase only, never in the cycle.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Sequence

from protocol import objects as obj
from protocol.pdo_layout import MapEntry, PdoSpec

ABORT_TEXT = {
    obj.ABORT_CANNOT_MAP: "object cannot be mapped to the PDO",
    obj.ABORT_MAP_LENGTH: "the mapped objects exceed the PDO length",
    obj.ABORT_NOT_IN_OD: "object does not exist",
    obj.ABORT_SUBINDEX: "subindex does not exist",
    obj.ABORT_READ_ONLY: "attempt to write a read-only object",
    obj.ABORT_VALUE_RANGE: "value range exceeded",
    obj.ABORT_DEVICE_STATE: "not possible in the present device state",
    obj.ABORT_LENGTH: "data type length mismatch",
}
PDO_NOT_VALID = obj.COB_ID_INVALID


class PdoConfigError(RuntimeError):
    """A node refused (or did not keep) its PDO configuration; the message names node, object, abort."""


def abort_text(code: int) -> str:
    return f"SDO abort 0x{code:08X} ({ABORT_TEXT.get(code, 'refused')})"


def predefined_cob_id(rx: bool, number: int, node_id: int) -> int:
    """COB-ID of RPDO/TPDO ``number`` (1..4) in CiA 301's predefined connection set."""
    return (0x200 if rx else 0x180) + 0x100 * (number - 1) + node_id


@dataclass(frozen=True)
class PdoState:
    """One PDO as read from a node: valid, COB-ID, transmission type, inhibit, event timer, entries."""

    kind: str                  # "RPDO" | "TPDO"
    number: int
    enabled: bool
    cob_id: int
    transmission_type: int | None
    inhibit_100us: int | None
    event_timer_ms: int | None
    entries: tuple[MapEntry, ...]

    def describe(self) -> str:
        if not self.enabled:
            return f"{self.kind}{self.number} not valid"
        ent = " + ".join(str(e) for e in self.entries) or "nothing mapped"
        extra = ""
        if self.kind == "TPDO" and self.inhibit_100us:
            extra += f", inhibit {self.inhibit_100us} x 100 us"
        if self.kind == "TPDO" and self.event_timer_ms:
            extra += f", event timer {self.event_timer_ms} ms"
        return f"{self.kind}{self.number} 0x{self.cob_id:03X} type {self.transmission_type}{extra}: {ent}"


def wanted_states(layout: Any) -> list[PdoState]:
    """What the master writes for ``layout`` (a :class:`protocol.pdo_layout.DriveLayout`-like object)."""
    out = []
    for kind, specs in (("RPDO", layout.rpdos), ("TPDO", layout.tpdos)):
        for p in specs:
            out.append(PdoState(kind, p.number, True, predefined_cob_id(kind == "RPDO", p.number, layout.node_id),
                                p.transmission_type, p.inhibit_100us if kind == "TPDO" else None,
                                p.event_timer_ms if kind == "TPDO" else None, p.entries))
    return out


def _sub_raw(record: Any, sub: int) -> int | None:
    try:
        return int(record[sub].raw)
    except KeyError:
        return None


def read_state(kind: str, number: int, m: Any) -> PdoState:
    """Read one canopen PdoMap over SDO (``PdoMap.read``) into a :class:`PdoState`."""
    m.read(from_od=False)
    entries = tuple(MapEntry(v.index, v.subindex, v.length) for v in m.map)
    inhibit = _sub_raw(m.com_record, obj.PDO_INHIBIT_TIME) if kind == "TPDO" else None
    event = _sub_raw(m.com_record, obj.PDO_EVENT_TIMER) if kind == "TPDO" else None
    return PdoState(kind, number, bool(m.enabled), int(m.cob_id) & obj.COB_ID_MASK, m.trans_type, inhibit, event, entries)


def read_pdos(node: Any) -> list[PdoState]:
    """Every RPDO and TPDO of ``node`` (a canopen RemoteNode on its EDS), read over SDO."""
    out = []
    for kind, maps in (("RPDO", node.rpdo.map), ("TPDO", node.tpdo.map)):
        for number, m in sorted(maps.items()):
            out.append(read_state(kind, number, m))
    _unsubscribe(node)
    return out


def _unsubscribe(node: Any) -> None:
    # PdoMap.read/save subscribe the map's COB-ID on the network (canopen would then decode every
    # TPDO in the notifier thread); the cycle decodes its PDOs itself (controller/loop/can_io.py).
    net = node.network
    for maps in (node.rpdo.map, node.tpdo.map):
        for m in maps.values():
            if m.cob_id is not None:
                try:
                    net.unsubscribe(m.cob_id, m.on_message)
                except (ValueError, KeyError, AttributeError):
                    pass


def _refused(label: str, kind: str, spec: PdoSpec, m: Any, code: int) -> PdoConfigError:
    """The error for an abort during ``PdoMap.save``: which entry (read back) the node refused."""
    map_index = m.map_array.od.index
    try:
        for sub, e in enumerate(spec.entries, start=1):
            got = int(m.map_array[sub].raw)
            if got != e.value:
                return PdoConfigError(f"{label}: {kind}{spec.number} mapping 0x{map_index:04X}:{sub:02X} = 0x{e.value:08X} "
                                      f"(object {e}) refused: {abort_text(code)}")
    except Exception:  # noqa: BLE001 - the read-back is a diagnosis only
        pass
    ent = " + ".join(str(e) for e in spec.entries)
    return PdoConfigError(f"{label}: {kind}{spec.number} configuration ({ent}, {spec.bits} bits) refused: {abort_text(code)}")


def configure_pdos(node: Any, layout: Any, label: str | None = None,
                   log: Callable[[str], None] | None = None) -> list[PdoState]:
    """Write ``layout``'s PDOs to ``node`` (canopen RemoteNode, PRE-OPERATIONAL), read back, compare.

    Returns the PDO states read back. Raises :class:`PdoConfigError` naming node, object and abort code.
    """
    from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError

    label = label or f"node {node.id}"
    specs = {("RPDO", p.number): p for p in layout.rpdos}
    specs.update({("TPDO", p.number): p for p in layout.tpdos})
    for kind, maps in (("RPDO", node.rpdo.map), ("TPDO", node.tpdo.map)):
        for (k, n) in specs:
            if k == kind and n not in maps:
                raise PdoConfigError(f"{label}: its EDS has no {kind}{n} (0x{(0x1400 if kind == 'RPDO' else 0x1800) + n - 1:04X})")
    try:
        for kind, maps in (("RPDO", node.rpdo.map), ("TPDO", node.tpdo.map)):
            for number, m in sorted(maps.items()):
                spec = specs.get((kind, number))
                m.read(from_od=False)
                if spec is None:
                    if m.enabled:   # a PDO the controller does not use: not valid (COB-ID bit 31)
                        m.com_record[obj.PDO_COB_ID].raw = (m.cob_id & obj.COB_ID_MASK) | PDO_NOT_VALID
                        m.enabled = False
                    continue
                m.clear()
                for e in spec.entries:
                    if m.add_variable(e.index, e.subindex, e.bits) is None:
                        raise PdoConfigError(f"{label}: {kind}{number}: object {e} is not in the EDS the master "
                                             f"uses for it ({layout.eds})")
                m.cob_id = predefined_cob_id(kind == "RPDO", number, node.id)
                m.trans_type = spec.transmission_type
                if kind == "TPDO":
                    m.inhibit_time = spec.inhibit_100us
                    m.event_timer = spec.event_timer_ms
                m.enabled = True
                try:
                    m.save()
                except SdoAbortedError as exc:
                    raise _refused(label, kind, spec, m, exc.code) from None
                if log is not None:
                    log(f"{kind}{number} written")
        got = read_pdos(node)
    except SdoAbortedError as exc:
        raise PdoConfigError(f"{label}: PDO configuration: {abort_text(exc.code)}") from None
    except SdoCommunicationError as exc:
        raise PdoConfigError(f"{label}: PDO configuration: no SDO answer ({exc})") from None
    finally:
        _unsubscribe(node)
    want = {(s.kind, s.number): s for s in wanted_states(layout)}
    for s in got:
        w = want.get((s.kind, s.number))
        if w is None:
            if s.enabled:
                raise PdoConfigError(f"{label}: {s.kind}{s.number} is still valid after it was disabled")
            continue
        if s != w:
            raise PdoConfigError(f"{label}: read back {s.describe()}, wrote {w.describe()}")
    return got


def compare_rows(want: Sequence[PdoState], have: Sequence[PdoState]) -> tuple[list[str], list[str]]:
    """(what will be written, what differs from it now) for the preflight's report."""
    by = {(s.kind, s.number): s for s in have}
    wants = [w.describe() for w in want]
    diffs = []
    for w in want:
        h = by.get((w.kind, w.number))
        if h is None:
            diffs.append(f"{w.kind}{w.number}: not in the node's EDS")
        elif h != w:
            diffs.append(h.describe())
    used = {(w.kind, w.number) for w in want}
    for h in have:
        if (h.kind, h.number) not in used and h.enabled:
            diffs.append(f"{h.describe()} (will be made not valid)")
    return wants, diffs
