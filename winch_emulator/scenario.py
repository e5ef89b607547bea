"""Scenarios: a timeline of events applied to the plant and the drives (`--scenario FILE`, cli.md).

A scenario file is TOML with one ``[[event]]`` table per event::

    [[event]]
    at_s = 6.0                # s of emulated time from the moment every drive is in OPERATION ENABLED
    kind = "payload"          # mass added at the end-effector, kg (negative removes it)
    mass_kg = 100.0
    ramp_s = 1.0              # spread linearly over this long (0 or omitted: a step)

    [[event]]
    at_s = 4.0
    kind = "force"            # external force on the end-effector (wind), N, frame {A}
    force_N = [300.0, 0.0, 0.0]
    duration_s = 2.0          # omitted: stays on to the end of the run

    [[event]]
    at_s = 10.0
    kind = "break-cable"      # node required
    node = 2

The fault kinds go through the drives' fault hooks (manufacturer record 0x2000, the same path as the
start-up flags and the SDO writes: :meth:`winch_emulator.rig.Rig.write_hook`):
``break-cable`` (node required), ``freeze-encoder``, ``stop-heartbeat``, ``raise-fault``
(``code``, 0x0001..0xFFFF), ``drop-tpdo`` (``share`` 0..1), ``delay-tpdo`` (``cycles``
0..MAX_TPDO_DELAY_CYCLES); ``node`` omitted = every drive.

:func:`load_scenario` validates the whole file against the robot before anything runs (an unknown
kind or key, a node that is not a drive of the robot, a value out of range, a payload that would
leave the end-effector without mass: :class:`InputError` naming the event and the key).
:class:`ScenarioPlayer` is attached to a rig (``rig.scenario``); the rig calls :meth:`ScenarioPlayer.step`
once per period, before the drives move and the plant follows, and the player starts its clock at
the first period in which every drive is in OPERATION ENABLED.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from protocol import objects as obj
from protocol.cia402 import State
from protocol.errors import InputError

#: kind -> {key: (parser name, required)}; every kind also has at_s (required) and kind.
_KEYS: dict[str, dict[str, tuple[str, bool]]] = {
    "payload": {"mass_kg": ("finite", True), "ramp_s": ("nonneg", False)},
    "force": {"force_N": ("vec3", True), "duration_s": ("pos", False)},
    "break-cable": {"node": ("node", True)},
    "freeze-encoder": {"node": ("node", False)},
    "stop-heartbeat": {"node": ("node", False)},
    "raise-fault": {"node": ("node", False), "code": ("code", True)},
    "drop-tpdo": {"node": ("node", False), "share": ("share", True)},
    "delay-tpdo": {"node": ("node", False), "cycles": ("cycles", True)},
}
KINDS = tuple(_KEYS)
#: The fault kinds and the 0x2000 hook each one writes.
HOOK_OF_KIND = {
    "break-cable": obj.HOOK_BREAK_CABLE,
    "freeze-encoder": obj.HOOK_FREEZE_ENCODER,
    "stop-heartbeat": obj.HOOK_HEARTBEAT_STOP,
    "raise-fault": obj.HOOK_RAISE_FAULT,
    "drop-tpdo": obj.HOOK_TPDO_DROP_PER_MILLE,
    "delay-tpdo": obj.HOOK_TPDO_DELAY_CYCLES,
}


@dataclass(frozen=True)
class Event:
    """One validated event. ``node`` None = every drive (fault kinds); ``value`` the hook's value."""

    index: int          # 1-based position in the file (for messages)
    at_s: float
    kind: str
    node: int | None = None
    mass_kg: float = 0.0
    ramp_s: float = 0.0
    force_N: tuple[float, float, float] = (0.0, 0.0, 0.0)
    duration_s: float = math.inf
    value: int = 0      # fault kinds: the value written to the hook

    def describe(self) -> str:
        return f"event {self.index} ({self.kind} at {self.at_s:g} s)"


@dataclass
class Scenario:
    """A validated timeline, events in file order."""

    source: str
    events: list[Event] = field(default_factory=list)

    @property
    def needs_plant(self) -> bool:
        return any(e.kind in ("payload", "force") for e in self.events)


def _number(where: str, key: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise InputError(f"{where}: {key} = {v!r}: expected a number")
    x = float(v)
    if not math.isfinite(x):
        raise InputError(f"{where}: {key} = {v!r}: must be finite")
    return x


def _integer(where: str, key: str, v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise InputError(f"{where}: {key} = {v!r}: expected an integer")
    return int(v)


def _parse_event(i: int, table: Any, node_ids: list[int]) -> Event:
    where = f"event {i}"
    if not isinstance(table, dict):
        raise InputError(f"{where}: expected a [[event]] table")
    kind = table.get("kind")
    if kind is None:
        raise InputError(f"{where}: kind is missing (one of {', '.join(KINDS)})")
    if kind not in _KEYS:
        raise InputError(f"{where}: unknown kind {kind!r} (one of {', '.join(KINDS)})")
    where = f"event {i} ({kind})"
    allowed = _KEYS[kind]
    for key in table:
        if key not in ("at_s", "kind") and key not in allowed:
            raise InputError(f"{where}: unknown key {key!r} (allowed: at_s, kind, {', '.join(allowed)})")
    if "at_s" not in table:
        raise InputError(f"{where}: at_s is missing")
    at_s = _number(where, "at_s", table["at_s"])
    if at_s < 0:
        raise InputError(f"{where}: at_s = {at_s:g}: must be >= 0")
    for key, (_, required) in allowed.items():
        if required and key not in table:
            raise InputError(f"{where}: {key} is missing")
    kw: dict[str, Any] = {}
    for key, v in table.items():
        if key in ("at_s", "kind"):
            continue
        parser = allowed[key][0]
        if parser == "finite":
            kw[key] = _number(where, key, v)
        elif parser == "nonneg":
            x = _number(where, key, v)
            if x < 0:
                raise InputError(f"{where}: {key} = {x:g}: must be >= 0")
            kw[key] = x
        elif parser == "pos":
            x = _number(where, key, v)
            if not x > 0:
                raise InputError(f"{where}: {key} = {x:g}: must be > 0")
            kw[key] = x
        elif parser == "vec3":
            if not isinstance(v, list) or len(v) != 3:
                raise InputError(f"{where}: {key} = {v!r}: expected a list of 3 numbers (N, frame {{A}})")
            kw[key] = tuple(_number(where, key, x) for x in v)
        elif parser == "node":
            nid = _integer(where, key, v)
            if nid not in node_ids:
                raise InputError(f"{where}: node {nid} is not a drive of the robot (node ids {node_ids})")
            kw[key] = nid
        elif parser == "code":
            code = _integer(where, key, v)
            if not 1 <= code <= 0xFFFF:
                raise InputError(f"{where}: code = {code:#x}: must lie in 0x0001..0xFFFF")
            kw["value"] = code
        elif parser == "share":
            share = _number(where, key, v)
            if not 0.0 <= share <= 1.0:
                raise InputError(f"{where}: share = {share:g}: must lie in 0..1")
            kw["value"] = int(round(share * 1000))
        elif parser == "cycles":
            n = _integer(where, key, v)
            if not 0 <= n <= obj.MAX_TPDO_DELAY_CYCLES:
                raise InputError(f"{where}: cycles = {n}: must lie in 0..{obj.MAX_TPDO_DELAY_CYCLES}")
            kw["value"] = n
    if kind in ("break-cable", "freeze-encoder", "stop-heartbeat"):
        kw["value"] = 1
    return Event(index=i, at_s=at_s, kind=kind, **kw)


def parse_scenario(text: str, robot: Any, source: str = "<scenario>") -> Scenario:
    """Validate a scenario's TOML text against ``robot`` (node ids, mass). InputError names what is wrong."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"--scenario {source}: invalid TOML: {exc}") from None
    try:
        for key in data:
            if key != "event":
                raise InputError(f"unknown key {key!r} (a scenario holds [[event]] tables only)")
        events = data.get("event")
        if events is None:
            raise InputError("no [[event]] table")
        if not isinstance(events, list):
            raise InputError("event: expected [[event]] tables")
        node_ids = list(robot.node_ids)
        out = [_parse_event(i, t, node_ids) for i, t in enumerate(events, start=1)]
        # The end-effector must keep a positive mass whatever the payload events do (in time order).
        mass = float(robot.mass)
        for e in sorted((e for e in out if e.kind == "payload"), key=lambda e: e.at_s):
            mass += e.mass_kg
            if not mass > 0:
                raise InputError(f"{e.describe()}: mass_kg = {e.mass_kg:g} would leave the end-effector "
                                 f"with {mass:g} kg (it has {robot.mass:g} kg)")
    except InputError as exc:
        raise InputError(f"--scenario {source}: {exc}") from None
    return Scenario(source, out)


def load_scenario(path: str | Path, robot: Any) -> Scenario:
    """Read and validate a scenario file (InputError, one line naming the file and what is wrong)."""
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise InputError(f"--scenario {path}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise InputError(f"--scenario {path}: not a text file") from None
    return parse_scenario(text, robot, str(path))


@dataclass
class Fired:
    """One event as applied: ``t_s`` the scenario time of the period it took effect in, ``abort``
    the hook's SDO abort code per drive (0 = accepted), for fault kinds."""

    event: Event
    t_s: float
    aborts: dict[int, int] = field(default_factory=dict)


class ScenarioPlayer:
    """Applies a :class:`Scenario` to a rig, period by period (see the module docstring).

    Time: ``t_enabled_s`` is the rig time (s) of the first period in which every drive was in
    OPERATION ENABLED; an event at ``at_s`` takes effect in the period that ends at or after
    ``t_enabled_s + at_s``. Payload and force are applied to the plant as
    ``payload_kg = base + sum(mass_kg * ramp fraction)`` and
    ``external_force_N = base + sum(active forces)``, so overlapping events add up.
    """

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.t_enabled_s: float | None = None
        self.fired: list[Fired] = []
        self._pending = sorted((e for e in scenario.events if e.kind in HOOK_OF_KIND), key=lambda e: e.at_s)
        self._payloads = [e for e in scenario.events if e.kind == "payload"]
        self._forces = [e for e in scenario.events if e.kind == "force"]
        self._started: set[int] = set()  # payload / force events that began (for ``fired``)
        self._base_payload: float | None = None
        self._base_force: np.ndarray | None = None
        self._last_payload: float | None = None
        self._last_force: np.ndarray | None = None
        self.t_s = math.nan  # scenario time of the last period (NaN before the enable)

    @staticmethod
    def _all_enabled(rig: Any) -> bool:
        return all(d.state == State.OPERATION_ENABLED for d in rig.drives)

    def step(self, rig: Any, dt: float) -> None:
        """One period of ``dt`` s is about to pass on ``rig`` (its ``time_s`` not yet advanced)."""
        if self.t_enabled_s is None:
            if not self._all_enabled(rig):
                return
            self.t_enabled_s = float(rig.time_s)
            plant = rig.plant
            if plant is not None and hasattr(plant, "payload_kg"):
                self._base_payload = float(plant.payload_kg)
                self._base_force = np.asarray(plant.external_force_N, dtype=float).copy()
        t = float(rig.time_s) + dt - self.t_enabled_s  # the end of this period, scenario time
        self.t_s = t
        eps = 1e-9 * max(1.0, abs(t))
        while self._pending and self._pending[0].at_s <= t + eps:
            e = self._pending.pop(0)
            targets = range(rig.n) if e.node is None else [rig.index_of(e.node)]
            sub = HOOK_OF_KIND[e.kind]
            aborts = {rig.node_ids[i]: rig.write_hook(i, sub, e.value) for i in targets}
            self.fired.append(Fired(e, t, aborts))
        if self._base_payload is None:
            return
        plant = rig.plant
        payload = self._base_payload
        for e in self._payloads:
            if e.at_s <= t + eps:
                frac = 1.0 if e.ramp_s <= 0 else min(1.0, (t - e.at_s) / e.ramp_s)
                payload += e.mass_kg * max(0.0, frac)
                if e.index not in self._started:
                    self._started.add(e.index)
                    self.fired.append(Fired(e, t))
        force = self._base_force.copy()
        for e in self._forces:
            if e.at_s <= t + eps and t < e.at_s + e.duration_s - eps:
                force += e.force_N
                if e.index not in self._started:
                    self._started.add(e.index)
                    self.fired.append(Fired(e, t))
        if payload != self._last_payload:
            plant.payload_kg = payload
            self._last_payload = payload
        if self._last_force is None or not np.array_equal(force, self._last_force):
            plant.external_force_N = force
            self._last_force = force
