"""The drive models the emulator emulates, each with its EDS in protocol/ and its power-up PDOs.

A model is picked per winch by the EDS the robot description names for it (``winch.N.eds``, else
``drive.eds``, else ``winch_drive.eds``; ``--plant-set winch.2.eds=servo_drive_b.eds`` makes the
emulated drive 2 the other model while the controller's description keeps its own):

* ``winch_drive.eds``: today's cablebot winch drive. RPDO1 = controlword + target, TPDO1 =
  statusword + position + load cell 0x2100 (U16, units of ``load_cell.resolution_N``), all SYNC 1.
* ``servo_drive_b.eds``: a generic CiA 402 servo drive of another vendor. Other identity (0x1018),
  two RPDOs and two TPDOs, event-driven factory mappings (RPDO1 = controlword, RPDO2 = controlword +
  target; TPDO1 = statusword every 100 ms, TPDO2 = statusword + position every 10 ms), no 0x2100:
  its winch's load cell is wired to analog input 1, 0x2401:01 (INTEGER16, raw ADC counts,
  tension = 2.0 N x raw - 500 N).

The CiA 404 load-cell amplifier (``load_cell_404.eds``) is :mod:`winch_emulator.load_cell_node`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from protocol import objects as obj
from protocol import pdo
from protocol.pdo_layout import DEFAULT_EDS, resolve_eds


@dataclass(frozen=True)
class PdoDefault:
    """One PDO at power-up: COB-ID base (+ node id), transmission type, event timer, mapping entries."""

    cob_base: int
    transmission_type: int
    entries: tuple[int, ...]
    event_timer_ms: int = 0
    valid: bool = True


@dataclass(frozen=True)
class DriveModel:
    """A model: its EDS, its power-up PDOs, its load-cell object and how that reads a tension."""

    name: str
    eds: str                                   # file name in protocol/
    rpdos: tuple[PdoDefault, ...]
    tpdos: tuple[PdoDefault, ...]
    tension_object: tuple[int, int]            # (index, subindex) of the load cell's reading
    tension_raw: Callable[[float, object], int]  # (tension N, scaling) -> raw value of that object

    @property
    def eds_path(self) -> str:
        return resolve_eds(self.eds)


def _winch_tension(tension_N: float, scaling) -> int:
    return scaling.tension_to_units(tension_N)


ANALOG_SCALE_N = 2.0     # N per ADC count of servo drive B's analog input 1
ANALOG_OFFSET_N = -500.0  # N at ADC count 0


def _analog_tension(tension_N: float, scaling) -> int:
    raw = (tension_N - ANALOG_OFFSET_N) / ANALOG_SCALE_N
    if not math.isfinite(raw):
        return 0
    return int(max(-32768, min(32767, round(raw))))


WINCH_DRIVE = DriveModel(
    "cablebot winch drive", DEFAULT_EDS,
    rpdos=(PdoDefault(obj.COB_RPDO1, 1, pdo.RPDO1_MAPPING_ENTRIES),),
    tpdos=(PdoDefault(obj.COB_TPDO1, 1, pdo.TPDO1_MAPPING_ENTRIES),),
    tension_object=(obj.LOAD_CELL_TENSION, 0), tension_raw=_winch_tension)

ANALOG_INPUT = 0x2401
SERVO_DRIVE_B = DriveModel(
    "servo drive B (generic CiA 402, another vendor)", "servo_drive_b.eds",
    rpdos=(PdoDefault(0x200, 255, (0x60400010,)), PdoDefault(0x300, 255, (0x60400010, 0x607A0020))),
    tpdos=(PdoDefault(0x180, 255, (0x60410010,), event_timer_ms=100),
           PdoDefault(0x280, 255, (0x60410010, 0x60640020), event_timer_ms=10)),
    tension_object=(ANALOG_INPUT, 1), tension_raw=_analog_tension)

MODELS = {m.eds: m for m in (WINCH_DRIVE, SERVO_DRIVE_B)}


def model_of(robot, cable: int) -> DriveModel:
    """The model of cable ``cable`` (0-based): the one whose EDS the description names for it."""
    w = robot.raw["winch"][cable]
    eds = w.get("eds", robot.raw.get("drive", {}).get("eds", DEFAULT_EDS))
    model = MODELS.get(Path(eds).name)
    if model is None:
        raise ValueError(f"winch.{cable + 1}.eds {eds!r}: the emulator has no model for this EDS "
                         f"(it emulates {', '.join(sorted(MODELS))})")
    return model
