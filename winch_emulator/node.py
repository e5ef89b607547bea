"""CAN adapter: the rig's drives as CANopen nodes on any python-can bus.

Per drive, a ``canopen.LocalNode`` built from ``protocol/winch_drive.eds`` serves SDO (its read and
write callbacks map the objects onto the live :class:`~winch_emulator.drive.Drive402`, the comm
configuration and the fault hooks). Everything canopen 2.4.1 does not do for a slave is done here
(can-protocol.md 2.2/2.2a): NMT (boot-up, PRE-OPERATIONAL, OPERATIONAL, STOPPED, reset node, reset
communication restoring the comm objects and PDO configuration), SYNC handling, RPDO reception with
length checks, TPDO transmission gated by NMT, heartbeat producer (0x1017) and consumer (0x1016),
RPDO deadline (0x1400:5) and SYNC loss (1.5 x 0x1006, free-running mode), EMCY frames (always 8 bytes).

Threads: one python-can Notifier on the bus (created here; no canopen ``Network.connect``, which would
create a second one) delivers every frame to :meth:`CanAdapter.handle`; in free-running mode a
:class:`~winch_emulator.rig.FreeRunningClock` thread calls :meth:`CanAdapter.tick`. One lock
serialises both. Bad frames never raise: they are ignored and counted, and where a drive would
answer (PDO length 0x8210, SYNC length 0x8240, reference limit 0x8612) it answers with an EMCY.
Time: integer microseconds of emulated time; in lockstep it advances by the period at each SYNC.
"""

from __future__ import annotations

import functools
import logging
import struct
import threading
from dataclasses import dataclass, field
from importlib import resources
from typing import Any, Callable

import can
import canopen
from canopen.sdo import SdoAbortedError

from protocol import objects as obj
from protocol import pdo
from protocol.pdo_layout import drive_layout, load_cell_source
from protocol.units import interpolation_period_s

from .load_cell_node import LoadCellNode
from .models import PdoDefault, model_of
from .rig import FREE_RUNNING, LOCKSTEP, FreeRunningClock, Rig

log = logging.getLogger(__name__)

EDS_PATH = str(resources.files("protocol").joinpath("winch_drive.eds"))


@dataclass
class PdoComm:
    """One RPDO or TPDO of a node: communication (0x1400+k / 0x1800+k) and mapping (0x1600+k / 0x1A00+k)."""

    cob: int                 # sub1, with bit 31 (not valid)
    type: int                # sub2, transmission type
    entries: list[int]       # mapping subs 1..8 (0 = unused)
    mapped: int              # mapping sub0
    event_timer_ms: int = 0  # sub5 (RPDO: the deadline monitor)
    inhibit_100us: int = 0   # sub3
    next_us: int = 0         # an event-driven TPDO's next transmission (emulated time)

    def copy(self) -> "PdoComm":
        return PdoComm(self.cob, self.type, list(self.entries), self.mapped, self.event_timer_ms, self.inhibit_100us)

    @property
    def valid(self) -> bool:
        return not self.cob & obj.COB_ID_INVALID and self.mapped > 0

    def mapping(self) -> tuple[int, ...]:
        return tuple(self.entries[: self.mapped])


MAX_MAPPED = 8


@dataclass
class CommConfig:
    """The communication objects of one node (0x1000-0x1FFF) that the adapter acts on."""

    heartbeat_ms: int = 0  # 0x1017
    consumer_node: int = 0  # 0x1016:1 bits 16..22
    consumer_ms: int = 0  # 0x1016:1 bits 0..15
    cycle_period_us: int = 0  # 0x1006
    error_behaviour: int = 1  # 0x1029:1
    sync_cob: int = obj.COB_SYNC  # 0x1005
    rpdos: list[PdoComm] = field(default_factory=list)
    tpdos: list[PdoComm] = field(default_factory=list)

    def copy(self) -> "CommConfig":
        c = CommConfig(**{k: v for k, v in self.__dict__.items() if k not in ("rpdos", "tpdos")})
        c.rpdos = [p.copy() for p in self.rpdos]
        c.tpdos = [p.copy() for p in self.tpdos]
        return c

    # RPDO1 / TPDO1 (the drive's first PDOs), as the fault-injection and older tests name them
    @property
    def rpdo_cob(self) -> int:
        return self.rpdos[0].cob

    @property
    def tpdo_cob(self) -> int:
        return self.tpdos[0].cob

    @property
    def rpdo_mapped(self) -> int:
        return self.rpdos[0].mapped

    @property
    def tpdo_mapped(self) -> int:
        return self.tpdos[0].mapped

    @property
    def rpdo_event_timer_ms(self) -> int:
        return self.rpdos[0].event_timer_ms


@dataclass
class _Node:
    i: int
    node_id: int
    local: canopen.LocalNode
    defaults: CommConfig
    comm: CommConfig
    model: Any = None
    line: int = 0
    nmt: int = obj.NMT_STATE_BOOTUP
    hb_next_us: int = 0
    master_seen_us: int | None = None
    master_lost: bool = False
    rpdo_seen_us: int | None = None
    rpdo_lost: bool = False
    sync_count: int = 0
    tpdo_sent: int = 0
    boots: int = 0
    extra: dict = field(default_factory=dict)


class CanAdapter:
    """All drives of ``rig`` on ``bus``. ``start()`` attaches the notifier and sends the boot-ups.

    ``bus`` may be a list of buses, one per bus line of the description (``[[bus.line]]``): each drive
    (and load-cell node) answers on its winch's line. Each drive is the model of its EDS
    (:mod:`winch_emulator.models`); a cable with ``load_cell.source = "node"`` gets a CiA 404
    load-cell node (:mod:`winch_emulator.load_cell_node`).
    """

    def __init__(self, bus: Any, rig: Rig, master_node_id: int | None = None,
                 master_heartbeat_timeout_ms: int | None = None, heartbeat_ms: int | None = None,
                 defer_advance: bool = False) -> None:
        """``defer_advance`` (lockstep): compute each period's motion at the next SYNC, before the
        drives latch and the TPDOs are sampled, instead of right after the TPDOs went out. The physics
        and every frame's content are the same (the period [k, k+1] runs on the targets latched at SYNC
        k either way); what moves is *when* the emulator computes. For the embedded rig, whose
        emulator shares the controller's process and GIL: computed after the TPDOs, the plant's
        sub-steps run while the loop computes and stretch its compute; computed before them, they run
        while the loop waits for the TPDOs, and the loop computes alone. (A separate emulator process
        keeps the default: there the plant runs on its own core while the loop computes.)"""
        self.buses = list(bus) if isinstance(bus, (list, tuple)) else [bus]
        self.bus = self.buses[0]
        self.rig = rig
        self.defer_advance = bool(defer_advance)
        self._advance_pending = False
        self.lock = threading.RLock()
        self.now_us = 0
        self.period_us = max(1, int(round(rig.period_s * 1e6)))
        self.frames_ignored = 0
        self.sync_received = 0
        self.tx_errors = 0
        self.internal_errors = 0
        self.last_sync_us: int | None = None
        self.sync_lost = False
        # never connected: the notifiers below are the only ones; one per line (SDO answers go out on it)
        self.networks = [canopen.Network(b) for b in self.buses]
        self.network = self.networks[0]
        bus_cfg = rig.robot.section("bus")
        master = int(bus_cfg["master_node_id"]) if master_node_id is None else master_node_id
        consumer_ms = int(bus_cfg["master_heartbeat_timeout_ms"]) if master_heartbeat_timeout_ms is None \
            else master_heartbeat_timeout_ms
        hb_ms = int(rig.robot.section("drive")["heartbeat_ms"]) if heartbeat_ms is None else heartbeat_ms
        self.nodes: list[_Node] = []
        od_cache: dict[int, Any] = {}
        lines = [drive_layout(rig.robot, i).line for i in range(rig.n)]
        if max(lines, default=0) >= len(self.buses):
            raise ValueError(f"the robot's drives are on {max(lines) + 1} bus lines, {len(self.buses)} bus(es) given")
        for i, nid in enumerate(rig.node_ids):
            model = model_of(rig.robot, i)
            od = od_cache.get(nid) or canopen.import_od(model.eds_path, nid)
            local = canopen.LocalNode(nid, od)
            self.networks[lines[i]].add_node(local)
            # canopen's NmtSlave would start a send_periodic heartbeat on a 0x1017 write; this adapter
            # produces the heartbeat itself on emulated time, so its hook is removed (canopen 2.4.1).
            local._write_callbacks.clear()
            defaults = CommConfig(heartbeat_ms=hb_ms, consumer_node=master, consumer_ms=consumer_ms,
                                  rpdos=[_pdo_default(p, nid) for p in model.rpdos],
                                  tpdos=[_pdo_default(p, nid) for p in model.tpdos])
            node = _Node(i, nid, local, defaults, defaults.copy(), model=model, line=lines[i])
            local.add_read_callback(self._make_read(node))
            local.add_write_callback(self._make_write(node))
            self.nodes.append(node)
        self.load_cell_nodes: list[LoadCellNode] = []
        for i in range(rig.n):
            lc = load_cell_source(rig.robot, i)
            if lc.source == "node":
                self.load_cell_nodes.append(LoadCellNode(i, lc.node_id, lines[i], rig, self._send, self.networks[lines[i]],
                                                         lambda: self.now_us))
        self._line_syncs = [0] * len(self.buses)   # SYNCs seen per line (more than one line)
        self._round = 0
        self._by_cob: list[dict[int, Callable[[can.Message], None]]] = [{} for _ in self.buses]
        self._rebuild_dispatch()
        self._notifier: can.Notifier | None = None
        self._clock: FreeRunningClock | None = None
        self._tick_deadline_ns: int | None = None  # the clock's deadline_ns as of the last tick, under the lock
        self.sent_frames = 0

    # --- lifecycle -------------------------------------------------------------------------------
    def start(self) -> None:
        """Boot every node (boot-up frame, PRE-OPERATIONAL), attach the notifier, start the clock."""
        with self.lock:
            for n in self.nodes:
                self._boot(n)
            for c in self.load_cell_nodes:
                c.boot(self.now_us)
        self._notifiers = [can.Notifier(b, [_Listener(self, k)], timeout=0.1) for k, b in enumerate(self.buses)]
        self._notifier = self._notifiers[0]
        if self.rig.mode == FREE_RUNNING:
            self._clock = FreeRunningClock(self.rig.period_s, self._clock_tick)
            self._clock.start()

    def stop(self) -> None:
        """Stop the clock and the notifier (the bus stays open: its owner shuts it down)."""
        if self._clock is not None:
            self._clock.stop()
            self._clock = None
        notifiers = list(getattr(self, "_notifiers", []))
        if self._notifier is not None and self._notifier not in notifiers:
            notifiers.append(self._notifier)   # (a test may attach its own)
        for nt in notifiers:
            nt.stop(timeout=2.0)
        self._notifiers = []
        self._notifier = None

    def __enter__(self) -> "CanAdapter":
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # --- sending -----------------------------------------------------------------------------------
    def _send(self, cob_id: int, data: bytes, line: int = 0) -> None:
        try:
            self.buses[line].send(can.Message(arbitration_id=cob_id, data=data, is_extended_id=False))
            self.sent_frames += 1
        except (can.CanError, OSError, ValueError):
            self.tx_errors += 1  # a full TX queue drops this frame, it does not stop the drive

    def _flush_emcy(self) -> None:
        for n in self.nodes:
            d = self.rig.drives[n.i]
            if not d.emcy_out:
                continue
            out = d.take_emcy()
            if n.nmt == obj.NMT_STATE_STOPPED:
                continue  # only NMT and heartbeat in STOPPED
            for code, reg in out:
                self._send(pdo.emcy_cob_id(n.node_id), pdo.encode_emcy(code, reg), n.line)

    # --- NMT ---------------------------------------------------------------------------------------
    def _boot(self, n: _Node) -> None:
        n.nmt = obj.NMT_STATE_BOOTUP
        n.boots += 1
        self._send(pdo.heartbeat_cob_id(n.node_id), bytes([obj.NMT_STATE_BOOTUP]), n.line)
        n.nmt = obj.NMT_STATE_PRE_OPERATIONAL
        n.hb_next_us = self.now_us + n.comm.heartbeat_ms * 1000
        n.master_seen_us = None
        n.master_lost = False
        n.rpdo_seen_us = None
        n.rpdo_lost = False
        n.sync_count = 0

    def _reset_communication(self, n: _Node) -> None:
        n.comm = n.defaults.copy()
        for index in [k for k in n.local.data_store if 0x1000 <= k <= 0x1FFF]:
            del n.local.data_store[index]
        self._rebuild_dispatch()

    def _on_nmt(self, msg: can.Message, line: int = 0) -> None:
        cmd = pdo.decode_nmt(msg.data)
        if cmd is None:
            self.frames_ignored += 1
            return
        code, target = cmd
        for c in self.load_cell_nodes:
            if c.line == line and target in (0, c.node_id):
                c.on_nmt(code, self.now_us)
        for n in self.nodes:
            if target not in (0, n.node_id) or n.line != line:
                continue
            if code == obj.NMT_START:
                if n.nmt != obj.NMT_STATE_OPERATIONAL:
                    n.nmt = obj.NMT_STATE_OPERATIONAL
                    n.rpdo_seen_us = None
                    n.rpdo_lost = False
                    for t in n.comm.tpdos:
                        t.next_us = self.now_us + t.event_timer_ms * 1000
            elif code == obj.NMT_STOP:
                n.nmt = obj.NMT_STATE_STOPPED
            elif code == obj.NMT_PRE_OPERATIONAL:
                n.nmt = obj.NMT_STATE_PRE_OPERATIONAL
            elif code == obj.NMT_RESET_NODE:
                self.rig.reset_drive(n.i)
                for index in [k for k in n.local.data_store if k >= 0x2000]:
                    del n.local.data_store[index]
                self._reset_communication(n)
                self._boot(n)
            elif code == obj.NMT_RESET_COMMUNICATION:
                self._reset_communication(n)
                self._boot(n)

    # --- dispatch ----------------------------------------------------------------------------------
    def _rebuild_dispatch(self) -> None:
        tables = []
        for line in range(len(self.buses)):
            table: dict[int, Callable[[can.Message], None]] = {obj.COB_NMT: functools.partial(self._on_nmt, line=line)}
            nodes = [n for n in self.nodes if n.line == line]
            for n in nodes:
                table[pdo.sdo_rx_cob_id(n.node_id)] = self._make_sdo(n)
                for p in n.comm.rpdos:
                    if p.valid:
                        table[p.cob & obj.COB_ID_MASK] = self._make_rpdo(n, p)
            for c in self.load_cell_nodes:
                if c.line == line:
                    table[pdo.sdo_rx_cob_id(c.node_id)] = self._make_lc_sdo(c)
            sync_cobs = {n.comm.sync_cob & obj.COB_ID_MASK for n in nodes} or {obj.COB_SYNC}
            for cob in sync_cobs:
                table[cob] = functools.partial(self._on_sync, line=line)
            masters = {n.comm.consumer_node for n in nodes if n.comm.consumer_ms and n.comm.consumer_node}
            for m in masters:
                table.setdefault(pdo.heartbeat_cob_id(m), functools.partial(self._on_master_heartbeat, line=line))
            tables.append(table)
        self._by_cob = tables
        # the TPDOs each node sends at SYNC (and their packers): rebuilt with the mapping
        for n in self.nodes:
            n.extra["tpdo_packers"] = [self._tpdo_packer(n, k, t) for k, t in enumerate(n.comm.tpdos)]

    def _make_lc_sdo(self, c: LoadCellNode) -> Callable[[can.Message], None]:
        def on_sdo(msg: can.Message) -> None:
            try:
                if not c.on_sdo(msg):
                    self.frames_ignored += 1
            except struct.error:
                self.frames_ignored += 1
        return on_sdo

    def handle(self, msg: can.Message, line: int = 0) -> None:
        """One received frame (on bus line ``line``). Never raises."""
        with self.lock:
            try:
                if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id or msg.is_fd:
                    self.frames_ignored += 1
                    return
                handler = self._by_cob[line].get(msg.arbitration_id)
                if handler is None:
                    self.frames_ignored += 1
                    return
                handler(msg)
                self._flush_emcy()
            except Exception:  # a bug must not stop the drives; counted and logged (tests assert 0)
                self.internal_errors += 1
                log.exception("winch emulator: error while handling 0x%03X", msg.arbitration_id)

    def _make_sdo(self, n: _Node) -> Callable[[can.Message], None]:
        def on_sdo(msg: can.Message) -> None:
            if len(msg.data) != 8 or n.nmt == obj.NMT_STATE_STOPPED:
                self.frames_ignored += 1
                return
            try:
                n.local.sdo.on_request(msg.arbitration_id, bytearray(msg.data), msg.timestamp)
            except struct.error:
                # canopen 2.4.1's SdoServer.abort() packs its last index, which is None when a segment
                # request arrives with no transfer open: answer the abort here instead.
                self.frames_ignored += 1
                index, sub = struct.unpack_from("<HB", bytes(msg.data), 1)
                self._send(pdo.sdo_tx_cob_id(n.node_id), struct.pack("<BHBL", 0x80, index, sub, 0x05040001), n.line)
        return on_sdo

    def _make_rpdo(self, n: _Node, p: PdoComm) -> Callable[[can.Message], None]:
        d = self.rig.drives[n.i]
        mapping = p.mapping()
        if mapping == pdo.RPDO1_MAPPING_ENTRIES:
            decode = pdo.decode_rpdo1
        else:
            # another mapping of controlword / target (the master writes the layout, a drive of another
            # model powers up with its own): unpacked by the entries' sizes
            fmt = "<" + "".join({8: "B", 16: "H", 32: "i" if e >> 16 == obj.TARGET_POSITION else "I"}[e & 0xFF]
                                for e in mapping)
            st = struct.Struct(fmt)
            roles = [e >> 16 for e in mapping]

            def decode(data):  # -> (controlword, target) with the drive's last for a field not mapped
                if len(data) != st.size:
                    return None
                cw, tgt = d._cw_pending, d._target_pending
                for r, v in zip(roles, st.unpack(bytes(data))):
                    if r == obj.CONTROLWORD:
                        cw = v
                    elif r == obj.TARGET_POSITION:
                        tgt = v
                return cw, tgt

        def on_rpdo(msg: can.Message) -> None:
            if n.nmt != obj.NMT_STATE_OPERATIONAL:
                self.frames_ignored += 1
                return
            r = decode(msg.data)
            if r is None:
                d.pdo_length_error()
                return
            d.receive_rpdo(r[0], r[1])
            n.rpdo_seen_us = self._received_us()
            if n.rpdo_lost:
                n.rpdo_lost = False
                d.clear_error(obj.EMCY_RPDO_TIMEOUT)
        return on_rpdo

    def _on_master_heartbeat(self, msg: can.Message, line: int = 0) -> None:
        if pdo.decode_heartbeat(msg.data) is None:
            self.frames_ignored += 1
            return
        master = msg.arbitration_id - obj.COB_HEARTBEAT
        for n in self.nodes:
            if n.comm.consumer_node != master or not n.comm.consumer_ms or n.line != line:
                continue
            n.master_seen_us = self._received_us()
            if n.master_lost:
                n.master_lost = False
                self.rig.drives[n.i].clear_error(obj.EMCY_HEARTBEAT)

    def _on_sync(self, msg: can.Message, line: int = 0) -> None:
        counter = pdo.decode_sync(msg.data)
        multi = len(self.buses) > 1
        drives = self.rig.drives if not multi else [self.rig.drives[n.i] for n in self.nodes if n.line == line]
        if counter is None:
            self.frames_ignored += 1
            for d in drives:
                d.add_error(obj.EMCY_SYNC_LENGTH)
            return
        self.sync_received += 1
        lockstep = self.rig.mode == LOCKSTEP
        if multi:
            # One SYNC per line and cycle (the master sends them from the same cycle): the first of a
            # round starts the period, the drives of each line latch at their own line's SYNC.
            self._line_syncs[line] += 1
            first = self._line_syncs[line] > self._round
            if first:
                self._round = self._line_syncs[line]
        else:
            first = True
        if lockstep and self._advance_pending and first:
            # (defer_advance: the last period's motion, computed now; see __init__)
            self._advance_pending = False
            self._advance(self.period_us)
        for d in drives:
            d.clear_error(obj.EMCY_SYNC_LENGTH)
        self.last_sync_us = self._received_us()
        if self.sync_lost:
            self.sync_lost = False
            for d in self.rig.drives:
                d.clear_error(obj.EMCY_SYNC_LOSS)
        if multi:
            self.rig.sync([n.i for n in self.nodes if n.line == line])
        else:
            self.rig.sync()
        for n in self.nodes:
            if n.line != line:
                continue
            n.sync_count += 1
            if n.nmt != obj.NMT_STATE_OPERATIONAL:
                continue
            for t, packer in zip(n.comm.tpdos, n.extra["tpdo_packers"]):
                if not t.valid or not 0 <= t.type <= 240:
                    continue
                every = t.type if t.type >= 1 else 1
                if n.sync_count % every:
                    continue
                payload = packer()
                if payload is not None:
                    self._send(t.cob & obj.COB_ID_MASK, payload, n.line)
                    n.tpdo_sent += 1
        for c in self.load_cell_nodes:
            if c.line == line:
                c.on_sync()
        self._flush_emcy()
        if lockstep and (not multi or all(k == self._round for k in self._line_syncs)):
            if self.defer_advance:
                self._advance_pending = True
            else:
                self._advance(self.period_us)

    def _tpdo_packer(self, n: _Node, k: int, t: PdoComm) -> Callable[[], bytes | None]:
        """What TPDO ``k`` of node ``n`` sends at a SYNC: today's TPDO1 through :meth:`Rig.tpdo_payload`,
        any other mapping packed object by object (the load cell's reading with its noise, the
        encoder's position, every other object from the object dictionary). The TPDO hooks (drop,
        delay) act on the TPDO that carries the position."""
        rig = self.rig
        i = n.i
        mapping = t.mapping()
        if mapping == pdo.TPDO1_MAPPING_ENTRIES and n.model.tension_object == (obj.LOAD_CELL_TENSION, 0):
            return lambda: rig.tpdo_payload(i)
        model = n.model
        parts = []
        for e in mapping:
            index, sub, bits = e >> 16, (e >> 8) & 0xFF, e & 0xFF
            if (index, sub) == model.tension_object:
                var = _od_var(n.local, index, sub)
                parts.append(("tension", bits // 8, var is not None and var.data_type in _SIGNED))
            elif (index, sub) == (obj.POSITION_ACTUAL_VALUE, 0):
                parts.append(("position", 4, True))
            else:
                parts.append(((index, sub), bits // 8, False))
        hooked = any(p[0] == "position" for p in parts)
        local = n.local
        d = rig.drives[i]

        def pack() -> bytes | None:
            out = bytearray()
            for what, size, signed in parts:
                if what == "tension":
                    tension = 0.0 if rig.hooks[i].cable_broken else rig.load_cell_N(i)
                    v = model.tension_raw(tension, rig.scaling)
                    out += int(v).to_bytes(size, "little", signed=signed)
                elif what == "position":
                    out += int(rig.encoders[i].read(d.x)).to_bytes(4, "little", signed=True)
                else:
                    out += bytes(local.get_data(what[0], what[1], check_readable=True))[:size].ljust(size, b"\0")
            payload = bytes(out)
            return rig.hooks[i].pass_tpdo(payload) if hooked else payload
        return pack

    # --- time ----------------------------------------------------------------------------------------
    def _received_us(self) -> int:
        """Emulated time (us) at which a frame handled now arrived: what the drives' timeouts measure from.

        In lockstep, time moves only with SYNC: the current emulated time. Free-running, the clock
        ticks once per period, and a frame handled between two ticks (or while a late tick is still
        pending) arrived after the last tick's scheduled time: it is stamped with that time plus the
        wall time since, capped at the clock's catch-up horizon (beyond it the clock skips periods).
        Stamped with the last tick's time alone, a consumer timeout (0x1016) or an RPDO event timer
        expired early on the bus's clock by as much as the tick was late (a starved emulator process
        runs its ticks late now and then, e.g. in the vcan guest).
        """
        clock, deadline = self._clock, self._tick_deadline_ns
        if clock is None or deadline is None:
            return self.now_us
        since = min(max(clock.clock() - deadline, 0), (clock.max_catch_up + 1) * clock.period_ns)
        return self.now_us + since // 1000

    def _clock_tick(self, dt: float) -> None:
        with self.lock:
            if self._clock is not None:
                self._tick_deadline_ns = self._clock.deadline_ns
            try:
                self._advance(self.period_us)
                self._flush_emcy()
            except Exception:
                self.internal_errors += 1
                log.exception("winch emulator: error in the clock tick")

    def tick(self, dt_us: int | None = None) -> None:
        """Let one period (or ``dt_us``) of emulated time pass without a SYNC (free-running step, tests)."""
        with self.lock:
            self._advance(self.period_us if dt_us is None else int(dt_us))
            self._flush_emcy()

    def _advance(self, dt_us: int) -> None:
        self.rig.advance(dt_us / 1e6)
        self.now_us += dt_us
        now = self.now_us
        for n in self.nodes:
            c = n.comm
            d = self.rig.drives[n.i]
            if c.heartbeat_ms > 0:
                step = c.heartbeat_ms * 1000
                while now >= n.hb_next_us:
                    if not self.rig.hooks[n.i].heartbeat_stopped:
                        self._send(pdo.heartbeat_cob_id(n.node_id), bytes([n.nmt]), n.line)
                    n.hb_next_us += step
            else:
                n.hb_next_us = now
            if (c.consumer_ms and n.master_seen_us is not None and not n.master_lost
                    and now - n.master_seen_us > c.consumer_ms * 1000):
                n.master_lost = True
                d.abort_connection(obj.EMCY_HEARTBEAT)
                if c.error_behaviour == 0 and n.nmt == obj.NMT_STATE_OPERATIONAL:
                    n.nmt = obj.NMT_STATE_PRE_OPERATIONAL
                elif c.error_behaviour == 2:
                    n.nmt = obj.NMT_STATE_STOPPED
            if n.nmt == obj.NMT_STATE_OPERATIONAL:
                # event-driven TPDOs (types 254/255) with an event timer: a drive's factory mapping
                for t, packer in zip(c.tpdos, n.extra.get("tpdo_packers", ())):
                    if t.valid and t.type >= 254 and t.event_timer_ms > 0:
                        while now >= t.next_us:
                            payload = packer()
                            if payload is not None:
                                self._send(t.cob & obj.COB_ID_MASK, payload, n.line)
                            t.next_us += t.event_timer_ms * 1000
            if (n.nmt == obj.NMT_STATE_OPERATIONAL and c.rpdo_event_timer_ms and n.rpdo_seen_us is not None
                    and not n.rpdo_lost and now - n.rpdo_seen_us > c.rpdo_event_timer_ms * 1000):
                n.rpdo_lost = True
                d.abort_connection(obj.EMCY_RPDO_TIMEOUT)
        for lc in self.load_cell_nodes:
            lc.advance(now)
        if (self.rig.mode == FREE_RUNNING and self.last_sync_us is not None and not self.sync_lost):
            period = self.nodes[0].comm.cycle_period_us if self.nodes else 0
            if period and now - self.last_sync_us > 1.5 * period:
                self.sync_lost = True
                for d in self.rig.drives:
                    d.abort_connection(obj.EMCY_SYNC_LOSS)

    # --- the object dictionary ---------------------------------------------------------------------
    def _make_read(self, n: _Node) -> Callable[..., int | None]:
        d = self.rig.drives[n.i]
        rig = self.rig

        def diag(sub: int) -> int:
            c = d.counters
            return {
                obj.DIAG_RPDO_RECEIVED: c.rpdo_received,
                obj.DIAG_PDO_LENGTH_ERRORS: c.pdo_length_errors,
                obj.DIAG_REFERENCE_LIMIT: c.reference_limit,
                obj.DIAG_TPDO_SENT: n.tpdo_sent,
                obj.DIAG_TPDO_DROPPED: rig.hooks[n.i].dropped,
                obj.DIAG_SYNC_RECEIVED: self.sync_received,
                obj.DIAG_FRAMES_IGNORED: self.frames_ignored,
            }.get(sub, obj.DIAGNOSTICS_SUBS) & 0xFFFFFFFF

        def read(index: int, subindex: int, od: Any) -> int | None:
            c = n.comm
            p = d.params
            if index == obj.STATUSWORD:
                return d.statusword
            if index == obj.POSITION_ACTUAL_VALUE:
                return rig.encoders[n.i].read(d.x)
            if (index, subindex) == n.model.tension_object:
                t = 0.0 if rig.hooks[n.i].cable_broken else float(rig.tensions_N[n.i])
                return n.model.tension_raw(t, rig.scaling)
            if index == obj.CONTROLWORD:
                return d.controlword
            if index == obj.TARGET_POSITION:
                return d.target
            if index == obj.MODES_OF_OPERATION:
                return d.mode_requested
            if index == obj.MODES_OF_OPERATION_DISPLAY:
                return d.mode_display
            if index == obj.POSITION_DEMAND_VALUE:
                return d.position_demand
            if index == obj.VELOCITY_ACTUAL_VALUE:
                return d.velocity
            if index == obj.FOLLOWING_ERROR_ACTUAL:
                return d.following_error
            if index == obj.ERROR_CODE:
                return d.error_code
            if index == obj.ERROR_REGISTER:
                return d.error_register
            if index == obj.PREDEFINED_ERROR_FIELD:
                if subindex == 0:
                    return len(d.history)
                return d.history[subindex - 1] if subindex <= len(d.history) else 0
            if index == obj.FOLLOWING_ERROR_WINDOW:
                return p.following_error_window
            if index == obj.FOLLOWING_ERROR_TIMEOUT:
                return p.following_error_timeout_ms
            if index == obj.POSITION_WINDOW:
                return p.position_window
            if index == obj.QUICK_STOP_OPTION:
                return p.quick_stop_option
            if index == obj.FAULT_REACTION_OPTION:
                return p.fault_reaction_option
            if index == obj.ABORT_CONNECTION_OPTION:
                return p.abort_connection_option
            if index == obj.SOFTWARE_POSITION_LIMIT and subindex in (1, 2):
                return p.position_limit_min if subindex == 1 else p.position_limit_max
            if index == obj.MAX_MOTOR_SPEED:
                return min(int(round(p.max_speed)), 0xFFFFFFFF)
            if index == obj.MAX_ACCELERATION:
                return min(int(round(p.max_accel)), 0xFFFFFFFF)
            if index == obj.QUICK_STOP_DECELERATION:
                return min(int(round(p.quick_stop_decel)), 0xFFFFFFFF)
            if index == obj.PROFILE_DECELERATION:
                return min(int(round(p.profile_decel)), 0xFFFFFFFF)
            if index == obj.PRODUCER_HEARTBEAT_TIME:
                return c.heartbeat_ms
            if index == obj.CONSUMER_HEARTBEAT_TIME and subindex == 1:
                return (c.consumer_node << 16) | c.consumer_ms
            if index == obj.COMMUNICATION_CYCLE_PERIOD:
                return c.cycle_period_us
            if index == obj.ERROR_BEHAVIOUR and subindex == 1:
                return c.error_behaviour
            if index == obj.COB_ID_SYNC:
                return c.sync_cob
            if 0x1400 <= index < 0x1C00:
                return self._read_pdo(n, index, subindex)
            if index == obj.TEST_HOOKS:
                return rig.read_hook(n.i, subindex)
            if index == obj.DIAGNOSTICS:
                return diag(subindex)
            return None
        return read

    def _make_write(self, n: _Node) -> Callable[..., None]:
        d = self.rig.drives[n.i]
        rig = self.rig

        def write(index: int, subindex: int, od: Any, data: bytes) -> None:
            value = od.decode_raw(data)
            c = n.comm
            p = d.params

            def abort(code: int) -> None:
                raise SdoAbortedError(code)

            def u32_param(lo: int = 0) -> int:
                if not lo <= value <= 0xFFFFFFFF:
                    abort(obj.ABORT_VALUE_RANGE)
                return int(value)

            if index == obj.CONTROLWORD:
                d.write_controlword(value)
            elif index == obj.TARGET_POSITION:
                if not d.write_target(value):
                    abort(obj.ABORT_VALUE_RANGE)
            elif index == obj.MODES_OF_OPERATION:
                code = d.request_mode(value)
                if code:
                    abort(code)
            elif index == obj.FOLLOWING_ERROR_WINDOW:
                p.following_error_window = u32_param()
            elif index == obj.FOLLOWING_ERROR_TIMEOUT:
                p.following_error_timeout_ms = int(value)
            elif index == obj.POSITION_WINDOW:
                p.position_window = u32_param()
            elif index == obj.QUICK_STOP_OPTION:
                if value not in (-1, 0, 1, 2, 3, 4, 5, 6, 7, 8):
                    abort(obj.ABORT_VALUE_RANGE)
                p.quick_stop_option = int(value)
            elif index == obj.FAULT_REACTION_OPTION:
                if value not in (0, 1, 2):
                    abort(obj.ABORT_VALUE_RANGE)
                p.fault_reaction_option = int(value)
            elif index == obj.ABORT_CONNECTION_OPTION:
                if value not in (0, 1, 2, 3):
                    abort(obj.ABORT_VALUE_RANGE)
                p.abort_connection_option = int(value)
            elif index == obj.SOFTWARE_POSITION_LIMIT:
                if subindex == 1:
                    p.position_limit_min = int(value)
                elif subindex == 2:
                    p.position_limit_max = int(value)
            elif index == obj.MAX_MOTOR_SPEED:
                p.max_speed = float(u32_param(1))
            elif index == obj.MAX_ACCELERATION:
                p.max_accel = float(u32_param(1))
            elif index == obj.QUICK_STOP_DECELERATION:
                p.quick_stop_decel = float(u32_param(1))
            elif index == obj.PROFILE_DECELERATION:
                p.profile_decel = float(u32_param(1))
            elif index == obj.INTERPOLATION_TIME_PERIOD:
                self._write_interpolation(n, subindex, int(value))
            elif index == obj.PRODUCER_HEARTBEAT_TIME:
                c.heartbeat_ms = int(value)
                n.hb_next_us = self.now_us + c.heartbeat_ms * 1000
            elif index == obj.CONSUMER_HEARTBEAT_TIME:
                node_id, ms = (value >> 16) & 0xFF, value & 0xFFFF
                if value >> 24 or node_id > 127:
                    abort(obj.ABORT_VALUE_RANGE)
                c.consumer_node, c.consumer_ms = node_id, ms
                n.master_seen_us, n.master_lost = None, False
                self._rebuild_dispatch()
            elif index == obj.COMMUNICATION_CYCLE_PERIOD:
                c.cycle_period_us = int(value)
            elif index == obj.ERROR_BEHAVIOUR:
                if value not in (0, 1, 2):
                    abort(obj.ABORT_VALUE_RANGE)
                c.error_behaviour = int(value)
            elif index == obj.COB_ID_SYNC:
                if value & (1 << 30) or value & 0x1FFFF800:
                    abort(obj.ABORT_VALUE_RANGE)  # this drive consumes SYNC, never produces it
                c.sync_cob = int(value)
                self._rebuild_dispatch()
            elif index == obj.PREDEFINED_ERROR_FIELD:
                if subindex != 0 or value != 0:
                    abort(obj.ABORT_VALUE_RANGE)
                d.clear_history()
            elif 0x1400 <= index < 0x1600 or 0x1800 <= index < 0x1A00:
                self._write_pdo_comm(n, index, subindex, int(value))
            elif 0x1600 <= index < 0x1800 or 0x1A00 <= index < 0x1C00:
                self._write_pdo_mapping(n, index, subindex, int(value))
            elif index == obj.TEST_HOOKS:
                code = rig.write_hook(n.i, subindex, int(value))
                if code:
                    abort(code)
        return write

    def _write_interpolation(self, n: _Node, subindex: int, value: int) -> None:
        store = n.local.data_store.get(obj.INTERPOLATION_TIME_PERIOD, {})
        od = n.local.object_dictionary[obj.INTERPOLATION_TIME_PERIOD]

        def current(sub: int) -> int:
            raw = store.get(sub)
            return od[sub].decode_raw(raw) if raw is not None else od[sub].default

        v = value if subindex == 1 else current(1)
        e = value if subindex == 2 else current(2)
        period = interpolation_period_s(v, e)
        if not 1e-5 <= period <= 1.0:
            raise SdoAbortedError(obj.ABORT_VALUE_RANGE)
        self.rig.drives[n.i].params.period_s = period

    @staticmethod
    def _pdo_of(n: _Node, index: int) -> tuple[bool, PdoComm | None]:
        """(is an RPDO, the PDO) of a communication or mapping index (None: the node has no such PDO)."""
        rx = index < 0x1800
        k = (index - (0x1400 if rx else 0x1800)) & 0x1FF
        pdos = n.comm.rpdos if rx else n.comm.tpdos
        return rx, (pdos[k] if k < len(pdos) else None)

    def _read_pdo(self, n: _Node, index: int, subindex: int) -> int | None:
        rx, p = self._pdo_of(n, index)
        if p is None:
            return None
        if (index & 0x0200) == 0:   # communication 0x1400 / 0x1800
            return {1: p.cob, 2: p.type, 3: p.inhibit_100us, 5: p.event_timer_ms}.get(subindex)
        if subindex == 0:
            return p.mapped
        return p.entries[subindex - 1] if subindex <= MAX_MAPPED else None

    def _write_pdo_comm(self, n: _Node, index: int, subindex: int, value: int) -> None:
        rx, p = self._pdo_of(n, index)
        if p is None:
            raise SdoAbortedError(obj.ABORT_NOT_IN_OD)
        if subindex == obj.PDO_COB_ID:
            if value & 0x1FFFF800 or (not value & obj.COB_ID_INVALID and not 0x181 <= value & 0x7FF <= 0x57F):
                raise SdoAbortedError(obj.ABORT_VALUE_RANGE)
            # CiA 301: the COB-ID of a valid PDO may only change after it was made invalid (bit 31).
            if not p.cob & obj.COB_ID_INVALID and not value & obj.COB_ID_INVALID and \
                    (value & 0x7FF) != (p.cob & 0x7FF):
                raise SdoAbortedError(obj.ABORT_VALUE_RANGE)
            p.cob = value
            self._rebuild_dispatch()
        elif subindex == obj.PDO_TRANSMISSION_TYPE:
            if not (value <= 240 or value in (254, 255)):
                raise SdoAbortedError(obj.ABORT_VALUE_RANGE)
            p.type = value
        elif subindex == obj.PDO_INHIBIT_TIME:
            p.inhibit_100us = value
        elif subindex == obj.PDO_EVENT_TIMER:
            p.event_timer_ms = value
            p.next_us = self.now_us + value * 1000
            if rx:
                n.rpdo_seen_us, n.rpdo_lost = None, False

    def _write_pdo_mapping(self, n: _Node, index: int, subindex: int, value: int) -> None:
        """CiA 301's remap procedure: entries only while the PDO is not valid and sub0 is 0; an object
        the drive cannot map in that direction is refused with 0x06040041, a mapping of more than 64
        bits with 0x06040042."""
        rx, p = self._pdo_of(n, index)
        if p is None:
            raise SdoAbortedError(obj.ABORT_NOT_IN_OD)
        if not p.cob & obj.COB_ID_INVALID:
            raise SdoAbortedError(obj.ABORT_DEVICE_STATE)  # remap only while the PDO is invalid
        if subindex == 0:
            if value > MAX_MAPPED:
                raise SdoAbortedError(obj.ABORT_MAP_LENGTH)
            entries = p.entries[:value]
            if any(e == 0 for e in entries):
                raise SdoAbortedError(obj.ABORT_CANNOT_MAP)
            if sum(e & 0xFF for e in entries) > 64:
                raise SdoAbortedError(obj.ABORT_MAP_LENGTH)
            p.mapped = value
            self._rebuild_dispatch()
        elif 1 <= subindex <= MAX_MAPPED:
            if p.mapped:
                raise SdoAbortedError(obj.ABORT_DEVICE_STATE)  # sub0 must be 0 while entries change
            if value and not self._mappable(n, value, rx):
                raise SdoAbortedError(obj.ABORT_CANNOT_MAP)
            p.entries[subindex - 1] = value
        else:
            raise SdoAbortedError(obj.ABORT_SUBINDEX)

    @staticmethod
    def _mappable(n: _Node, entry: int, rx: bool) -> bool:
        """Can this drive map ``entry`` into an RPDO (rx) / TPDO? Its EDS says PDOMapping=1, the size
        matches, the direction fits its access; an RPDO takes only the controlword and the target."""
        index, sub, bits = entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF
        var = _od_var(n.local, index, sub)
        if var is None or not var.pdo_mappable or len(var) != bits:
            return False
        if rx:
            return index in (obj.CONTROLWORD, obj.TARGET_POSITION) and var.writable
        return var.readable

    # --- inspection (tests, CLI) -------------------------------------------------------------------
    def nmt_state(self, node_id: int) -> int:
        return self.nodes[self.rig.index_of(node_id)].nmt

    def drive(self, node_id: int):
        return self.rig.drives[self.rig.index_of(node_id)]

    def consistent(self) -> str:
        """Empty when every node and drive is self-consistent (for the fuzz test)."""
        for n in self.nodes:
            if n.nmt not in (obj.NMT_STATE_STOPPED, obj.NMT_STATE_OPERATIONAL, obj.NMT_STATE_PRE_OPERATIONAL):
                return f"node {n.node_id}: NMT state 0x{n.nmt:02X}"
            why = self.rig.drives[n.i].consistent()
            if why:
                return f"node {n.node_id}: {why}"
        if self.internal_errors:
            return f"{self.internal_errors} internal errors"
        return ""


_SIGNED = (canopen.objectdictionary.INTEGER8, canopen.objectdictionary.INTEGER16, canopen.objectdictionary.INTEGER32)


def _od_var(local: Any, index: int, sub: int) -> Any:
    """The ODVariable of (index, sub) in a node's dictionary, or None."""
    try:
        var = local.object_dictionary[index]
        if not isinstance(var, canopen.objectdictionary.ODVariable):
            var = var[sub]
    except KeyError:
        return None
    return var


def _pdo_default(p: PdoDefault, node_id: int) -> PdoComm:
    entries = list(p.entries) + [0] * (MAX_MAPPED - len(p.entries))
    return PdoComm((p.cob_base + node_id) | (0 if p.valid else obj.COB_ID_INVALID), p.transmission_type,
                   entries, len(p.entries), p.event_timer_ms)


class _Listener(can.Listener):
    def __init__(self, adapter: CanAdapter, line: int = 0) -> None:
        self.adapter = adapter
        self.line = line

    def on_message_received(self, msg: can.Message) -> None:
        if self.line:
            self.adapter.handle(msg, self.line)
        else:
            self.adapter.handle(msg)   # (one line: the call tests wrap)

    def on_error(self, exc: Exception) -> None:
        self.adapter.internal_errors += 1
        log.error("winch emulator: bus receive failed: %s", exc)
