"""Preflight of a deployment: is it safe to let ``cablebot run`` move the robot on this bus and PC?

Each check is a function returning :class:`CheckRow` s: ``(name, ok, severity, detail)``. The
severity says what a row that is not ok means: ``"fail"`` makes a run unsafe (the report fails),
``"warn"`` degrades it (timing, margins) without making it unsafe, ``"info"`` is only reported.
:func:`run_preflight` runs them all and returns a :class:`PreflightReport`; ``cablebot check``
prints it and ``cablebot run`` refuses to move the robot when it is not ok.

What is checked (../shared/spec/can-protocol.md, realtime.md):

* the CAN interface: for socketcan, ``ip -details -statistics -json link show CH`` (iproute2):
  exists, up, controller state (ERROR-ACTIVE; ERROR-PASSIVE and BUS-OFF fail), bitrate equal to
  ``bus.bitrate_bit_s``, error counters, txqueuelen >= 100; the ``virtual`` bus has no bitrate;
* every drive of the robot description answers: boot-up or heartbeat within a timeout (by
  listening, then after an NMT reset communication addressed to the silent nodes only), SDO read
  of the identity 0x1018 and of the objects the controller needs, CSP in 0x6502;
* the PDOs: what the master will write in its configuration phase (the description's layout,
  :mod:`protocol.pdo_layout`) and what the drive has now (every RPDO/TPDO its EDS declares, read
  with canopen's PDO API); a drive whose mapping differs is no longer refused, the master re-maps it;
  a CiA 404 load-cell node of a cable answers (identity, the process value object);
* the worst-case bus load of the configured rate against ``bus.max_load`` of the bitrate;
* the real-time settings that can be granted (probed in a child process so that the caller's
  scheduling and memory locks are untouched), PREEMPT_RT, CPU frequency governor, isolated CPUs,
  and the clock source.

SDO goes through canopen 2.4.1. Its ``Network.connect`` always creates a ``can.Notifier`` and
python-can 4.6 allows one active Notifier per bus, so a bus passed in by the caller must not have
one yet; the preflight stops its Notifier (and leaves a borrowed bus open) before it returns.
"""

from __future__ import annotations

import glob
import json
import math
import os
import shutil
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

from protocol import busload
from protocol import objects as obj
from protocol.errors import InputError
from protocol.pdo_layout import drive_layout, load_cell_source
from protocol.robot import RobotDescription

SEVERITIES = ("fail", "warn", "info")

# The CAN controller states iproute2 prints (linux/can/netlink.h, can_state_names in iplink_can.c).
_CAN_STATE_SEVERITY = {"ERROR-ACTIVE": None, "ERROR-WARNING": "warn", "ERROR-PASSIVE": "fail",
                       "BUS-OFF": "fail", "STOPPED": "fail", "SLEEPING": "fail"}
RECOMMENDED_TXQUEUELEN = 100   # can-protocol.md 7.2.5: ENOBUFS drops below this at high rates

# Objects the controller reads or writes on every drive, besides the PDO configuration:
# (index, subindex, bytes, name).
NEEDED_OBJECTS: tuple[tuple[int, int, int, str], ...] = (
    (obj.STATUSWORD, 0, 2, "statusword"),
    (obj.POSITION_ACTUAL_VALUE, 0, 4, "position actual value"),
    (obj.SUPPORTED_DRIVE_MODES, 0, 4, "supported drive modes"),
    (obj.INTERPOLATION_TIME_PERIOD, 1, 1, "interpolation time period value"),
    (obj.INTERPOLATION_TIME_PERIOD, 2, 1, "interpolation time period exponent"),
    (obj.FOLLOWING_ERROR_WINDOW, 0, 4, "following error window"),
)
CSP_BIT = 1 << 7   # 0x6502 bit 7: cyclic synchronous position


@dataclass(frozen=True)
class CheckRow:
    """One line of the preflight table. ``severity`` is what ``ok=False`` means (fail/warn/info)."""

    name: str
    ok: bool
    severity: str
    detail: str

    def __post_init__(self) -> None:
        if self.severity not in SEVERITIES:
            raise ValueError(f"severity {self.severity!r} not in {SEVERITIES}")

    @property
    def status(self) -> str:
        """PASS, FAIL, WARN or INFO: what the table prints."""
        if self.severity == "info":
            return "INFO"
        if self.ok:
            return "PASS"
        return "FAIL" if self.severity == "fail" else "WARN"

    @property
    def blocks(self) -> bool:
        """True when this row makes a run unsafe."""
        return not self.ok and self.severity == "fail"


@dataclass(frozen=True)
class PreflightReport:
    """All rows; ``ok`` is False when any row blocks."""

    ok: bool
    rows: list[CheckRow]

    @classmethod
    def from_rows(cls, rows: Iterable[CheckRow]) -> "PreflightReport":
        rows = list(rows)
        return cls(ok=not any(r.blocks for r in rows), rows=rows)

    @property
    def failures(self) -> list[CheckRow]:
        return [r for r in self.rows if r.blocks]

    @property
    def warnings(self) -> list[CheckRow]:
        return [r for r in self.rows if not r.ok and r.severity == "warn"]

    def to_dict(self) -> dict[str, Any]:
        return {"ok": self.ok,
                "failures": [r.name for r in self.failures],
                "warnings": [r.name for r in self.warnings],
                "rows": [dict(asdict(r), status=r.status) for r in self.rows]}

    def table(self) -> str:
        """The human table: status, check name, detail; a summary line at the end."""
        width = max([len(r.name) for r in self.rows] + [5])
        lines = [f"{'':4}  {'check':<{width}}  detail"]
        for r in self.rows:
            lines.append(f"{r.status:4}  {r.name:<{width}}  {r.detail}")
        verdict = "PASS" if self.ok else f"FAIL ({len(self.failures)} failed: {', '.join(r.name for r in self.failures)})"
        lines.append(f"preflight: {verdict}; {len(self.warnings)} warning(s)")
        return "\n".join(lines)


# --------------------------------------------------------------------------- CAN interface

@dataclass(frozen=True)
class LinkStatus:
    """What iproute2 says about one network interface (None where it does not say)."""

    name: str
    kind: str | None            # "can", "vcan", ...
    up: bool                    # UP flag set and operstate not DOWN
    operstate: str | None
    txqueuelen: int | None
    state: str | None           # CAN controller state, e.g. ERROR-ACTIVE
    bitrate: int | None
    berr_tx: int | None
    berr_rx: int | None
    restart_ms: int | None
    xstats: dict[str, int] = field(default_factory=dict)   # restarts, bus_error, error_passive, bus_off, ...
    tx_errors: int = 0
    tx_dropped: int = 0
    rx_errors: int = 0
    rx_dropped: int = 0


def parse_ip_link(text: str, channel: str) -> LinkStatus:
    """Parse ``ip -details -statistics -json link show CHANNEL`` output (a JSON list of links)."""
    try:
        links = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"ip -json output is not JSON: {exc}") from None
    link = next((l for l in links if l.get("ifname") == channel), None)
    if link is None:
        raise ValueError(f"ip -json output has no interface {channel!r}")
    info = link.get("linkinfo") or {}
    data = info.get("info_data") or {}
    berr = data.get("berr_counter") or {}
    stats = link.get("stats64") or link.get("stats") or {}
    flags = link.get("flags") or []
    operstate = link.get("operstate")
    return LinkStatus(
        name=channel, kind=info.get("info_kind"), up="UP" in flags and operstate != "DOWN",
        operstate=operstate, txqueuelen=link.get("txqlen"), state=data.get("state"),
        bitrate=(data.get("bittiming") or {}).get("bitrate", data.get("bittiming_bitrate")),
        berr_tx=berr.get("tx"), berr_rx=berr.get("rx"), restart_ms=data.get("restart_ms"),
        xstats={k: int(v) for k, v in (info.get("info_xstats") or {}).items() if isinstance(v, int)},
        tx_errors=int((stats.get("tx") or {}).get("errors", 0)),
        tx_dropped=int((stats.get("tx") or {}).get("dropped", 0)),
        rx_errors=int((stats.get("rx") or {}).get("errors", 0)),
        rx_dropped=int((stats.get("rx") or {}).get("dropped", 0)),
    )


def read_ip_link(channel: str) -> str | None:
    """Run iproute2 for ``channel``; the JSON text, or None when the interface does not exist.

    Raises FileNotFoundError when ``ip`` is not installed.
    """
    ip = shutil.which("ip") or next((p for p in ("/usr/sbin/ip", "/sbin/ip") if os.path.exists(p)), None)
    if ip is None:
        raise FileNotFoundError("ip (iproute2) not found")
    proc = subprocess.run([ip, "-details", "-statistics", "-json", "link", "show", "dev", channel],
                          capture_output=True, text=True, timeout=5)
    if proc.returncode != 0:
        return None
    return proc.stdout


def link_rows(link: LinkStatus | None, channel: str, expected_bitrate: int) -> list[CheckRow]:
    """Rows for one SocketCAN interface from its :class:`LinkStatus` (None: it does not exist)."""
    if link is None:
        return [CheckRow("interface", False, "fail",
                         f"{channel} does not exist (ip link show {channel} failed); "
                         f"set it up: ip link set {channel} up type can bitrate {expected_bitrate}")]
    rows = [CheckRow("interface", True, "fail", f"{channel} exists (kind {link.kind or 'unknown'})")]
    if link.up:
        rows.append(CheckRow("interface up", True, "fail", f"{channel} is up (operstate {link.operstate})"))
    else:
        rows.append(CheckRow("interface up", False, "fail",
                             f"{channel} is down (operstate {link.operstate}): ip link set {channel} up"))
    if link.kind == "vcan":
        rows.append(CheckRow("bitrate", True, "info",
                             f"{channel} is a vcan: no bitrate, no arbitration, no error counters; "
                             f"bus load is computed against bus.bitrate_bit_s = {expected_bitrate}"))
    elif link.kind == "can":
        sev = _CAN_STATE_SEVERITY.get(link.state or "", "fail")
        rows.append(CheckRow("controller state", sev is None, sev or "fail",
                             f"{link.state} (berr-counter tx {link.berr_tx} rx {link.berr_rx}"
                             f"{', restart-ms ' + str(link.restart_ms) if link.restart_ms is not None else ''})"))
        if link.bitrate is None:
            rows.append(CheckRow("bitrate", False, "fail",
                                 f"{channel} has no bit timing: ip link set {channel} type can bitrate {expected_bitrate}"))
        else:
            rows.append(CheckRow("bitrate", link.bitrate == expected_bitrate, "fail",
                                 f"{link.bitrate} bit/s; the robot description's bus.bitrate_bit_s is {expected_bitrate}"))
        counters = {k: link.xstats.get(k, 0) for k in ("bus_off", "error_passive", "error_warning", "bus_error",
                                                       "arbitration_lost", "restarts")}
        bad = {k: v for k, v in counters.items() if v}
        rows.append(CheckRow("error counters", not bad, "warn",
                             "none since the interface came up" if not bad else
                             "since the interface came up: " + ", ".join(f"{k} {v}" for k, v in bad.items())
                             + " (wiring, termination or bitrate of some node)"))
    else:
        rows.append(CheckRow("interface kind", False, "fail",
                             f"{channel} is a {link.kind or 'non-CAN'} interface, not can or vcan"))
    if link.txqueuelen is None:
        rows.append(CheckRow("txqueuelen", False, "warn", "not reported"))
    else:
        rows.append(CheckRow("txqueuelen", link.txqueuelen >= RECOMMENDED_TXQUEUELEN, "warn",
                             f"{link.txqueuelen} (>= {RECOMMENDED_TXQUEUELEN} recommended: "
                             f"ip link set {channel} txqueuelen 1000)"))
    drops = {k: v for k, v in (("tx errors", link.tx_errors), ("tx dropped", link.tx_dropped),
                               ("rx errors", link.rx_errors), ("rx dropped", link.rx_dropped)) if v}
    rows.append(CheckRow("frame drops", not drops, "warn",
                         "none" if not drops else ", ".join(f"{k} {v}" for k, v in drops.items())))
    return rows


def check_interface(interface: str, channel: str, expected_bitrate: int,
                    ip_reader: Callable[[str], str | None] = read_ip_link) -> tuple[list[CheckRow], int | None]:
    """Rows for the interface, and the bitrate it runs at (None when it has none, e.g. virtual, vcan)."""
    if interface == "virtual":
        return [CheckRow("interface", True, "info",
                         f"python-can virtual bus {channel!r}: in-process, no bitrate, no arbitration, no error "
                         f"frames; bus load is computed against bus.bitrate_bit_s = {expected_bitrate}")], None
    if interface != "socketcan":
        return [CheckRow("interface", True, "info",
                         f"{interface} {channel}: state and error counters are not inspected for this interface; "
                         f"the bus is opened at bus.bitrate_bit_s = {expected_bitrate}")], expected_bitrate
    try:
        text = ip_reader(channel)
    except (FileNotFoundError, subprocess.TimeoutExpired) as exc:
        return [CheckRow("interface", False, "fail", f"cannot inspect {channel}: {exc}")], None
    if text is None:
        return link_rows(None, channel, expected_bitrate), None
    link = parse_ip_link(text, channel)
    return link_rows(link, channel, expected_bitrate), (link.bitrate if link.kind == "can" else None)


# --------------------------------------------------------------------------- bus load

def line_cycle_bits(robot: RobotDescription, line: int | None = None) -> tuple[int, int, list[str]]:
    """(worst-case bits of one CSP cycle, frames per second of heartbeats, what it counts) on bus line
    ``line`` (None: all drives, one bus): SYNC, each drive's RPDO and TPDOs of its layout
    (protocol/pdo_layout.py), each CiA 404 load-cell node's TPDO."""
    from protocol.pdo_layout import drive_layout

    bits = busload.frame_bits(0)
    hb_per_s = 1000.0 / robot.section("bus")["master_heartbeat_ms"]
    what = ["SYNC"]
    n = 0
    for i in range(robot.n_cables):
        lay = drive_layout(robot, i)
        if line is not None and lay.line != line:
            continue
        n += 1
        for p in lay.rpdos:
            bits += busload.frame_bits((p.bits + 7) // 8)
        for p in lay.tpdos:
            bits += busload.frame_bits((p.bits + 7) // 8)
        hb_per_s += 1000.0 / robot.section("drive")["heartbeat_ms"]
        lc = lay.load_cell
        if lc.source == "node":
            bits += busload.frame_bits((lc.bits + 7) // 8)
            hb_per_s += 1000.0 / lc.heartbeat_ms
    lay0 = drive_layout(robot, 0)
    what.append(f"{n} x RPDO {sum((p.bits + 7) // 8 for p in lay0.rpdos)} B")
    what.append(f"{n} x TPDO " + " + ".join(f"{(p.bits + 7) // 8} B" for p in lay0.tpdos))
    if lay0.load_cell.source == "node":
        what.append(f"{n} x load-cell TPDO {(lay0.load_cell.bits + 7) // 8} B")
    return bits, int(round(hb_per_s)), what


def check_bus_load(robot: RobotDescription, rate_hz: float, bitrate_bit_s: int, line: int | None = None,
                   name: str = "bus load") -> CheckRow:
    """Worst-case (stuffed) bits of one CSP cycle at ``rate_hz``, plus heartbeats, against bus.max_load
    (on bus line ``line``; None: one bus with every drive)."""
    bits, hb_frames_s, what = line_cycle_bits(robot, line)
    hb_bit_s = busload.frame_bits(1) * hb_frames_s
    bus = robot.section("bus")
    load = busload.bus_load(bits, rate_hz, bitrate_bit_s) + hb_bit_s / bitrate_bit_s
    limit = float(bus["max_load"])
    detail = (f"{load * 100:.1f} % of {bitrate_bit_s} bit/s at {rate_hz:g} Hz (worst case {bits} bits/cycle: "
              f"{' + '.join(what)}, plus heartbeats); limit bus.max_load {limit * 100:.0f} %")
    if load > limit:
        fit = (limit * bitrate_bit_s - hb_bit_s) / bits
        detail += f"; the highest rate that fits is {math.floor(fit)} Hz"
    return CheckRow(name, load <= limit, "fail", detail)


def check_bus_loads(robot: RobotDescription, rate_hz: float, bitrates: Sequence[int | None] | None = None) -> list[CheckRow]:
    """One bus-load row per bus line of the description (``bus load`` for a description with one bus,
    ``bus load (line NAME)`` for each of its ``[[bus.line]]``)."""
    from protocol.pdo_layout import bus_lines

    lines = bus_lines(robot)
    if not robot.section("bus").get("line"):
        rate = (bitrates or [None])[0] or lines[0]["bitrate_bit_s"]
        return [check_bus_load(robot, rate_hz, rate)]
    rows = []
    for k, l in enumerate(lines):
        rate = (bitrates[k] if bitrates and k < len(bitrates) else None) or l["bitrate_bit_s"]
        rows.append(check_bus_load(robot, rate_hz, rate, k, f"bus load (line {l['name']})"))
    return rows


# --------------------------------------------------------------------------- real time, kernel, clock

_PROBE = r"""
import json, sys
from controller.loop.realtime import apply_realtime
args = json.loads(sys.argv[1])
g = apply_realtime(sched_fifo=True, priority=args["priority"], cpus=args["cpus"], lock_memory=True,
                   switch_interval_s=None, announce=False)
print(json.dumps(g.to_dict()))
"""


def probe_realtime(priority: int = 50, cpus: Sequence[int] | None = None) -> dict[str, Any]:
    """What :func:`controller.loop.realtime.apply_realtime` is granted here, asked in a child process.

    A child, so that the caller's scheduling policy, affinity and memory locks stay as they are.
    """
    proc = subprocess.run([sys.executable, "-c", _PROBE,
                           json.dumps({"priority": priority, "cpus": list(cpus) if cpus is not None else None})],
                          capture_output=True, text=True, timeout=30)
    if proc.returncode != 0:
        raise RuntimeError(f"real-time probe failed: {proc.stderr.strip().splitlines()[-1:]}")
    return json.loads(proc.stdout)


def realtime_rows(grant: dict[str, Any], cpus: Sequence[int] | None) -> list[CheckRow]:
    """Rows from a grant dict (the fields of controller.loop.realtime.RealtimeGrant).

    A refusal names the privilege that was missing (the grant's notes: capability and rlimit), a grant
    what granted it (CAP_SYS_NICE, RLIMIT_RTPRIO, ...): the unit grants rlimits, not capabilities.
    """
    notes = grant.get("notes", [])
    by = grant.get("granted_by", {})

    def note(prefix: str) -> str:
        return " ".join(n for n in notes if n.startswith(prefix)) or "no reason given"

    rows = [CheckRow("SCHED_FIFO", bool(grant.get("sched_fifo")), "warn",
                     f"granted, priority {grant.get('priority')}"
                     + (f" (by {by['SCHED_FIFO']})" if by.get("SCHED_FIFO") else "") if grant.get("sched_fifo") else
                     f"{note('SCHED_FIFO')}; the loop would run SCHED_OTHER"),
             CheckRow("mlockall", bool(grant.get("mlockall")), "warn",
                      "granted (MCL_CURRENT | MCL_FUTURE)"
                      + (f" (by {by['mlockall']})" if by.get("mlockall") else "") if grant.get("mlockall") else
                      note("mlockall"))]
    if cpus is None:
        rows.append(CheckRow("CPU affinity", True, "info", f"not requested; runs on CPUs {grant.get('affinity')}"))
    else:
        got = grant.get("affinity")
        ok = got is not None and sorted(got) == sorted(cpus)
        rows.append(CheckRow("CPU affinity", ok, "warn",
                             f"pinned to CPUs {got}" if ok else f"asked for CPUs {list(cpus)}, got {got}: {note('affinity')}"))
    return rows


def _read(path: Path) -> str | None:
    try:
        return path.read_text().strip()
    except OSError:
        return None


def kernel_rows(root: str | os.PathLike = "/", uname_version: str | None = None) -> list[CheckRow]:
    """PREEMPT_RT, CPU frequency governors, isolated CPUs and the clock source, read under ``root``."""
    root = Path(root)
    version = os.uname().version if uname_version is None else uname_version
    rt = _read(root / "sys/kernel/realtime") == "1" or "PREEMPT_RT" in version
    rows = [CheckRow("PREEMPT_RT kernel", rt, "warn",
                     f"yes ({version})" if rt else f"no ({version}): wake-up latency tails are the stock kernel's; "
                     "install linux-image-rt-amd64")]
    governors: dict[str, list[str]] = {}
    for p in sorted(glob.glob(str(root / "sys/devices/system/cpu/cpu[0-9]*/cpufreq/scaling_governor"))):
        gov = _read(Path(p)) or "?"
        governors.setdefault(gov, []).append(Path(p).parent.parent.name)
    if not governors:
        rows.append(CheckRow("CPU governor", True, "info", "no cpufreq (fixed frequency or a VM)"))
    else:
        slow = {g: c for g, c in governors.items() if g != "performance"}
        rows.append(CheckRow("CPU governor", not slow, "warn",
                             ", ".join(f"{g}: {' '.join(c)}" for g, c in governors.items())
                             + ("" if not slow else "; set performance (cpupower frequency-set -g performance)")))
    isolated = _read(root / "sys/devices/system/cpu/isolated") or ""
    nohz = _read(root / "sys/devices/system/cpu/nohz_full") or ""
    nohz = "" if nohz == "(null)" else nohz
    rows.append(CheckRow("isolated CPUs", bool(isolated), "warn",
                         f"isolcpus {isolated}, nohz_full {nohz or 'none'}" if isolated else
                         "none: the loop shares its CPU with everything else (isolcpus= nohz_full= on the kernel command line)"))
    clock = _read(root / "sys/devices/system/clocksource/clocksource0/current_clocksource")
    rows.append(CheckRow("clock source", clock == "tsc", "warn",
                         f"{clock}" if clock == "tsc" else
                         f"{clock or 'unknown'}: reading the clock costs more and drifts more than with tsc"))
    return rows


# --------------------------------------------------------------------------- drives over CANopen

@dataclass
class _BusWatch:
    """What the listener saw: first heartbeat/boot-up per node, EMCYs, SYNC frames."""

    nmt: dict[int, int] = field(default_factory=dict)        # node -> last NMT state byte
    bootup: set[int] = field(default_factory=set)
    emcy: dict[int, int] = field(default_factory=dict)       # node -> last EMCY code
    sync_frames: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)
    changed: threading.Condition = field(init=False)

    def __post_init__(self) -> None:
        self.changed = threading.Condition(self.lock)

    def on_heartbeat(self, can_id: int, data: bytearray, ts: float) -> None:
        if not data:
            return
        with self.changed:
            node = can_id - 0x700
            self.nmt[node] = data[0] & 0x7F
            if data[0] == 0:
                self.bootup.add(node)
            self.changed.notify_all()

    def on_emcy(self, can_id: int, data: bytearray, ts: float) -> None:
        if len(data) >= 2:
            with self.lock:
                self.emcy[can_id - 0x80] = data[0] | (data[1] << 8)

    def on_sync(self, can_id: int, data: bytearray, ts: float) -> None:
        with self.lock:
            self.sync_frames += 1

    def wait_for(self, nodes: Iterable[int], deadline: float, bootup: bool = False) -> None:
        nodes = set(nodes)
        with self.changed:
            while True:
                seen = self.bootup if bootup else set(self.nmt)
                left = deadline - time.monotonic()
                if nodes <= seen or left <= 0:
                    return
                self.changed.wait(left)


_NMT_NAMES = {0x00: "boot-up", 0x04: "STOPPED", 0x05: "OPERATIONAL", 0x7F: "PRE-OPERATIONAL"}


def _upload(node: Any, index: int, sub: int) -> bytes:
    return bytes(node.sdo.upload(index, sub))


def _uint(data: bytes, size: int) -> int:
    return int.from_bytes(data[:size].ljust(size, b"\0"), "little")


def _drive_rows(network: Any, watch: _BusWatch, cable: int, node_id: int, how_heard: str | None,
                silence: str | None, layout: Any = None) -> list[CheckRow]:
    """Answer, objects and PDO mapping rows of one drive (cable numbers from 1).

    ``how_heard``: how its NMT state was seen; ``silence``: why it was not (None when heard).
    """
    import canopen

    label = f"drive {cable} (node {node_id})"
    node = canopen.RemoteNode(node_id, canopen.ObjectDictionary())
    network.add_node(node)
    try:
        ident = [_uint(_upload(node, obj.IDENTITY, s), 4) for s in (1, 2, 3, 4)]
    except (canopen.SdoAbortedError, canopen.SdoCommunicationError) as exc:
        return [CheckRow(label, False, "fail", f"node {node_id} does not answer: {how_heard or silence}; "
                                               f"SDO read of identity 0x1018 failed: {exc}")]
    rows = [CheckRow(label, True, "fail",
                     f"{how_heard or silence + ' but answers SDO'}; identity vendor 0x{ident[0]:08X} "
                     f"product 0x{ident[1]:08X} revision 0x{ident[2]:08X} serial {ident[3]}")]

    problems, values = [], {}
    needed = list(NEEDED_OBJECTS)
    if layout.load_cell.source == "drive":
        lc = layout.load_cell
        needed.append((lc.index, lc.subindex, lc.bits // 8, "load-cell tension"))
    for index, sub, size, name in needed:
        try:
            values[(index, sub)] = _uint(_upload(node, index, sub), size)
        except (canopen.SdoAbortedError, canopen.SdoCommunicationError) as exc:
            problems.append(f"0x{index:04X}:{sub:02X} {name}: {exc}")
    modes = values.get((obj.SUPPORTED_DRIVE_MODES, 0))
    if modes is not None and not modes & CSP_BIT:
        problems.append(f"0x{obj.SUPPORTED_DRIVE_MODES:04X} supported drive modes 0x{modes:08X} lacks CSP (bit 7)")
    sw = values.get((obj.STATUSWORD, 0))
    rows.append(CheckRow(f"{label} objects", not problems, "fail",
                         "; ".join(problems) if problems else
                         ", ".join(f"0x{i:04X}:{s:02X} {values[(i, s)]:#x}" for i, s, _, _ in needed)
                         + " (CSP supported)"))
    if sw is not None and sw & 0x4F == 0x08:
        rows.append(CheckRow(f"{label} state", False, "warn",
                             f"statusword 0x{sw:04X}: FAULT (last EMCY 0x{watch.emcy.get(node_id, 0):04X}); "
                             "the controller will try a fault reset"))

    rows.append(_pdo_row(network, label, node_id, layout))
    return rows


def _pdo_row(network: Any, label: str, node_id: int, layout: Any) -> CheckRow:
    """What the master will write to the node's PDOs and what the node has now (read over SDO with
    canopen's PDO API on the node's EDS): an info row, or a failure when the EDS cannot be used or the
    node cannot be read."""
    import canopen

    from controller.loop.pdo_config import compare_rows, read_pdos, wanted_states

    try:
        node = canopen.RemoteNode(node_id, layout.eds)
    except (OSError, ValueError, KeyError) as exc:
        return CheckRow(f"{label} PDO mapping", False, "fail", f"cannot load its EDS {layout.eds}: {exc}")
    network.add_node(node)
    try:
        have = read_pdos(node)
    except (canopen.SdoAbortedError, canopen.SdoCommunicationError) as exc:
        return CheckRow(f"{label} PDO mapping", False, "fail", f"reading its PDOs failed: {exc}")
    wants, diffs = compare_rows(wanted_states(layout), have)
    missing = [d for d in diffs if "not in the node's EDS" in d]
    if missing:
        return CheckRow(f"{label} PDO mapping", False, "fail", "; ".join(missing))
    detail = "will write " + "; ".join(wants)
    detail += ("; the drive has it already" if not diffs else "; the drive has now: " + "; ".join(diffs))
    return CheckRow(f"{label} PDO mapping", True, "info", detail)


def _load_cell_rows(network: Any, robot: RobotDescription, cables: Sequence[int]) -> list[CheckRow]:
    """Rows of the CiA 404 load-cell nodes (load_cell.source = "node"): identity and process value."""
    import canopen

    from controller.loop.supervision import _LoadCellLayout, load_cell_eds_path
    from protocol.pdo_layout import load_cell_source

    rows = []
    for i in cables:
        lc = load_cell_source(robot, i)
        if lc.source != "node":
            continue
        label = f"load cell {i + 1} (node {lc.node_id})"
        node = canopen.RemoteNode(lc.node_id, canopen.ObjectDictionary())
        network.add_node(node)
        try:
            ident = [_uint(_upload(node, obj.IDENTITY, s), 4) for s in (1, 2)]
            pv = int.from_bytes(_upload(node, lc.index, lc.subindex)[: lc.bits // 8], "little", signed=lc.signed)
        except (canopen.SdoAbortedError, canopen.SdoCommunicationError) as exc:
            rows.append(CheckRow(label, False, "fail", f"node {lc.node_id} does not answer: {exc}"))
            continue
        rows.append(CheckRow(label, True, "fail",
                             f"identity vendor 0x{ident[0]:08X} product 0x{ident[1]:08X}; process value "
                             f"0x{lc.index:04X}:{lc.subindex:02X} = {pv} ({pv * lc.scale_N + lc.offset_N:.1f} N)"))
        rows.append(_pdo_row(network, label, lc.node_id, _LoadCellLayout(lc, load_cell_eds_path())))
    return rows


def check_drives(network: Any, robot: RobotDescription, timeout_s: float = 1.0,
                 reset: bool = True, line: int | None = None) -> list[CheckRow]:
    """Rows for every drive of ``robot`` (of bus line ``line``; None: all) on a connected canopen ``network``.

    Listens for heartbeats for ``timeout_s``; the nodes that stay silent get an NMT reset
    communication addressed to them alone (unless ``reset`` is False or another master is
    producing SYNC, i.e. a controller is running) and another ``timeout_s`` for their boot-up.
    Then each drive is read over SDO whether it was heard or not (heartbeats may be off).
    """
    watch = _BusWatch()
    cables = [i for i in range(robot.n_cables) if line is None or drive_layout(robot, i).line == line]
    ids = [robot.node_ids[i] for i in cables]
    for nid in ids:
        network.subscribe(0x700 + nid, watch.on_heartbeat)
        network.subscribe(0x080 + nid, watch.on_emcy)
    network.subscribe(0x080, watch.on_sync)
    rows: list[CheckRow] = []
    watch.wait_for(ids, time.monotonic() + timeout_s)
    heard = {nid: f"heartbeat {_NMT_NAMES.get(watch.nmt[nid], hex(watch.nmt[nid]))}" for nid in ids if nid in watch.nmt}
    silent = [nid for nid in ids if nid not in heard]
    if watch.sync_frames:
        rows.append(CheckRow("no other master", False, "fail",
                             f"{watch.sync_frames} SYNC frames seen in {timeout_s:g} s: another controller is driving "
                             "this bus; stop it first (no NMT reset sent)"))
    elif silent and reset:
        for nid in silent:
            network.send_message(0x000, bytes([0x82, nid]))   # reset communication, this node only
        watch.wait_for(silent, time.monotonic() + timeout_s, bootup=True)
        for nid in silent:
            if nid in watch.bootup:
                heard[nid] = "boot-up after NMT reset communication"
    for cable, nid in ((i + 1, robot.node_ids[i]) for i in cables):
        silence = None
        if nid not in heard:
            silence = (f"no boot-up within {timeout_s:g} s after NMT reset communication"
                       if reset and not watch.sync_frames else f"no heartbeat within {timeout_s:g} s")
        rows.extend(_drive_rows(network, watch, cable, nid, heard.get(nid), silence, drive_layout(robot, cable - 1)))
    rows.extend(_load_cell_rows(network, robot, cables))
    lc_ids = {load_cell_source(robot, i).node_id for i in range(robot.n_cables)}
    others = sorted(set(network.scanner.nodes) - set(ids) - lc_ids - {robot.section("bus")["master_node_id"]})
    if others:
        rows.append(CheckRow("other nodes", True, "info", f"nodes not in the robot description answer too: {others}"))
    return rows


# --------------------------------------------------------------------------- the whole preflight

def run_preflight(robot: RobotDescription, interface: str, channel: str, rate_hz: float, bus: Any = None, *,
                  timeout_s: float = 1.0, reset: bool = True, priority: int = 50,
                  cpus: Sequence[int] | None = None, sysfs_root: str | os.PathLike = "/",
                  ip_reader: Callable[[str], str | None] = read_ip_link,
                  realtime_probe: Callable[[int, Sequence[int] | None], dict[str, Any]] = probe_realtime) -> PreflightReport:
    """Run every check; ``bus``: an open python-can bus to use (left open, no Notifier may be on it).

    Without ``bus`` the preflight opens ``interface``/``channel`` itself and shuts it down again.
    Raises :class:`InputError` for an unknown interface name or a non-positive rate.
    """
    import can

    if interface not in can.interfaces.VALID_INTERFACES:
        raise InputError(f"--interface {interface!r}: unknown python-can interface "
                         f"(one of {', '.join(sorted(can.interfaces.VALID_INTERFACES))})")
    if not (isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz) and rate_hz > 0):
        raise InputError(f"--rate {rate_hz}: must be a positive number of Hz")
    expected_bitrate = int(robot.section("bus")["bitrate_bit_s"])
    if robot.section("bus").get("line"):
        rows = _lines_rows(robot, interface, channel, rate_hz, timeout_s, reset, ip_reader)
    else:
        rows, bitrate = check_interface(interface, channel, expected_bitrate, ip_reader)
        interface_usable = not any(r.blocks for r in rows)
        rows.extend(check_bus_loads(robot, rate_hz, [bitrate or expected_bitrate]))
        if interface_usable:
            rows.extend(_drives_on_bus(robot, interface, channel, expected_bitrate, bus, timeout_s, reset))
        else:
            rows.append(CheckRow("drives", False, "fail", "not checked: the interface is not usable"))
    try:
        rows.extend(realtime_rows(realtime_probe(priority, cpus), cpus))
    except (RuntimeError, subprocess.TimeoutExpired, json.JSONDecodeError) as exc:
        rows.append(CheckRow("real-time probe", False, "warn", str(exc)))
    rows.extend(kernel_rows(sysfs_root))
    return PreflightReport.from_rows(rows)


def _lines_rows(robot: RobotDescription, interface: str, channel: str, rate_hz: float, timeout_s: float,
                reset: bool, ip_reader: Callable[[str], str | None]) -> list[CheckRow]:
    """A description with ``[[bus.line]]``: per line its interface, its bus load and its drives (the
    rows of a line other than the only one name it: ``interface (line b)``)."""
    from protocol.pdo_layout import bus_lines, line_endpoints

    rows: list[CheckRow] = []
    names = [l["name"] for l in bus_lines(robot)]
    for k, (itf, ch, rate) in enumerate(line_endpoints(robot, interface, channel)):
        line_rows, bitrate = check_interface(itf, ch, rate, ip_reader)
        usable = not any(r.blocks for r in line_rows)
        line_rows.append(check_bus_load(robot, rate_hz, bitrate or rate, k, "bus load"))
        if usable:
            line_rows.extend(_drives_on_bus(robot, itf, ch, rate, None, timeout_s, reset, k))
        else:
            line_rows.append(CheckRow("drives", False, "fail", "not checked: the interface is not usable"))
        rows.extend(CheckRow(f"{r.name} (line {names[k]})" if not r.name.startswith(("drive ", "load cell "))
                             else r.name, r.ok, r.severity, r.detail) for r in line_rows)
    return rows


def _drives_on_bus(robot: RobotDescription, interface: str, channel: str, bitrate: int, bus: Any,
                   timeout_s: float, reset: bool, line: int | None = None) -> list[CheckRow]:
    import can
    import canopen

    own = bus is None
    if own:
        kwargs: dict[str, Any] = {}
        if interface not in ("socketcan", "virtual"):
            kwargs["bitrate"] = bitrate   # socketcan's bitrate is the kernel's (ip link), virtual has none
        try:
            bus = can.Bus(interface=interface, channel=channel, **kwargs)
        except (can.CanError, OSError, ValueError) as exc:
            return [CheckRow("open bus", False, "fail", f"cannot open {interface} {channel}: {exc}")]
    network = canopen.Network(bus)
    network.NOTIFIER_CYCLE = 0.1   # the notifier's recv timeout: how long stopping it may take
    try:
        network.connect()
        return check_drives(network, robot, timeout_s=timeout_s, reset=reset, line=line)
    finally:
        if network.notifier is not None:
            network.notifier.stop(1.0)
        network.bus = None          # a borrowed bus stays open for the caller
        if own:
            bus.shutdown()
