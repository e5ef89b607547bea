"""Fault injection: the test hooks of each drive (manufacturer record 0x2000), set at start-up or over SDO.

Sub-indices (protocol/objects.py): 1 TPDO drop share (per mille, seeded), 2 TPDO delay (whole SYNC
cycles), 3 heartbeat stop, 4 raise a drive fault code, 5 freeze the encoder, 6 break the cable,
7 seed of the drop generator. One path (``winch_emulator.rig.Rig.write_hook``) serves the
command-line flags and SDO writes, so a start-up fault and a run-time fault behave the same.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from protocol import objects as obj
from protocol.errors import InputError

# sub -> (min, max) of the value a client may write
HOOK_RANGES: dict[int, tuple[int, int]] = {
    obj.HOOK_TPDO_DROP_PER_MILLE: (0, 1000),
    obj.HOOK_TPDO_DELAY_CYCLES: (0, obj.MAX_TPDO_DELAY_CYCLES),
    obj.HOOK_HEARTBEAT_STOP: (0, 1),
    obj.HOOK_RAISE_FAULT: (0, 0xFFFF),
    obj.HOOK_FREEZE_ENCODER: (0, 1),
    obj.HOOK_BREAK_CABLE: (0, 1),
    obj.HOOK_SEED: (0, 0xFFFFFFFF),
}


@dataclass
class FaultHooks:
    """The hook values of one drive and the state they need (drop generator, delay line)."""

    drop_per_mille: int = 0
    delay_cycles: int = 0
    heartbeat_stopped: bool = False
    freeze_encoder: bool = False
    cable_broken: bool = False
    last_fault_raised: int = 0
    seed: int = 0
    stream: int = 0
    rng: np.random.Generator = field(default=None, repr=False)  # type: ignore[assignment]
    _line: deque = field(default_factory=deque, repr=False)
    dropped: int = 0

    def __post_init__(self) -> None:
        self.reseed(self.seed)

    def reseed(self, seed: int) -> None:
        self.seed = int(seed)
        self.rng = np.random.default_rng([self.seed & 0xFFFFFFFF, 1000 + self.stream])

    def pass_tpdo(self, payload: bytes) -> bytes | None:
        """The TPDO to send this SYNC, after the delay line and the drop share; None = nothing this cycle."""
        if self.delay_cycles > 0:
            self._line.append(payload)
            if len(self._line) <= self.delay_cycles:
                return None
            while len(self._line) > self.delay_cycles + 1:  # the delay was shortened: drop the oldest
                self._line.popleft()
            payload = self._line.popleft()
        elif self._line:
            self._line.clear()
        if self.drop_per_mille > 0 and self.rng.integers(0, 1000) < self.drop_per_mille:
            self.dropped += 1
            return None
        return payload


@dataclass(frozen=True)
class HookSetting:
    """One start-up fault: ``node_id`` None = every drive."""

    node_id: int | None
    sub: int
    value: int


def _split(flag: str, text: str, need_node: bool) -> tuple[int | None, str]:
    if ":" in text:
        node, value = text.split(":", 1)
        try:
            nid = int(node, 0)
        except ValueError:
            raise InputError(f"{flag} {text!r}: node id {node!r} is not an integer") from None
        return nid, value
    if need_node:
        raise InputError(f"{flag} {text!r}: expected NODE:VALUE")
    return None, text


def _int(flag: str, text: str) -> int:
    try:
        return int(text, 0)
    except ValueError:
        raise InputError(f"{flag} {text!r}: expected an integer") from None


def parse_fault_flags(
    drop_tpdo: list[str], delay_tpdo: list[str], stop_heartbeat: list[str], raise_fault: list[str],
    freeze_encoder: list[str], break_cable: list[str],
) -> list[HookSetting]:
    """Command-line fault flags -> hook settings. ``[NODE:]VALUE`` forms; InputError names the bad flag."""
    out: list[HookSetting] = []
    for text in drop_tpdo:
        nid, v = _split("--drop-tpdo", text, False)
        try:
            share = float(v)
        except ValueError:
            raise InputError(f"--drop-tpdo {text!r}: expected a share 0..1") from None
        if not 0.0 <= share <= 1.0:
            raise InputError(f"--drop-tpdo {text!r}: the share must lie in 0..1")
        out.append(HookSetting(nid, obj.HOOK_TPDO_DROP_PER_MILLE, int(round(share * 1000))))
    for text in delay_tpdo:
        nid, v = _split("--delay-tpdo", text, False)
        n = _int("--delay-tpdo", v)
        lo, hi = HOOK_RANGES[obj.HOOK_TPDO_DELAY_CYCLES]
        if not lo <= n <= hi:
            raise InputError(f"--delay-tpdo {text!r}: cycles must lie in {lo}..{hi}")
        out.append(HookSetting(nid, obj.HOOK_TPDO_DELAY_CYCLES, n))
    for text in stop_heartbeat:
        out.append(HookSetting(_int("--stop-heartbeat", text), obj.HOOK_HEARTBEAT_STOP, 1))
    for text in raise_fault:
        nid, v = _split("--raise-fault", text, True)
        code = _int("--raise-fault", v)
        if not 1 <= code <= 0xFFFF:
            raise InputError(f"--raise-fault {text!r}: the code must lie in 0x0001..0xFFFF")
        out.append(HookSetting(nid, obj.HOOK_RAISE_FAULT, code))
    for text in freeze_encoder:
        out.append(HookSetting(_int("--freeze-encoder", text), obj.HOOK_FREEZE_ENCODER, 1))
    for text in break_cable:
        out.append(HookSetting(_int("--break-cable", text), obj.HOOK_BREAK_CABLE, 1))
    return out
