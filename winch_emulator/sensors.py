"""The winch's sensors, seeded: the drum encoder (quantisation, freezing) and the load cell (noise, resolution).

Every random number comes from a ``numpy.random.Generator`` seeded from (seed, stream), so two rigs
built with the same seed read the same noise sequence. The drive's own servo loop uses the true
motor position; what the drive *reports* in 0x6064 is this encoder's reading, so a frozen encoder is
seen by the controller and not hidden by the drive.
"""

from __future__ import annotations

import numpy as np

from protocol.units import I32_MAX, I32_MIN, Scaling


def make_rng(seed: int, stream: int) -> np.random.Generator:
    """An independent generator per (seed, stream): stream 0..n-1 the load cells, 1000+ the fault hooks."""
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, int(stream)])


class Encoder:
    """Absolute drum encoder: rounds the motor position to whole counts; can freeze at its last reading."""

    def __init__(self) -> None:
        self.frozen = False
        self._last = 0

    def read(self, x_counts: float) -> int:
        if not self.frozen:
            c = round(x_counts)
            self._last = int(I32_MIN if c < I32_MIN else I32_MAX if c > I32_MAX else c)
        return self._last


class LoadCell:
    """Tower load cell: gain * tension + offset_N + N(0, noise_N^2), quantised to ``resolution_N`` in the
    U16 of 0x2100 (N).

    ``gain`` and ``offset_N`` are the real cell's calibration error (``load_cell.gain``,
    ``load_cell.offset_N`` of the plant's description; 1 and 0 by default): the controller, which
    reads the model's description, does not know them.
    """

    def __init__(self, noise_N: float, scaling: Scaling, rng: np.random.Generator, gain: float = 1.0,
                 offset_N: float = 0.0) -> None:
        self.noise_N = float(noise_N)
        self.scaling = scaling
        self.rng = rng
        self.gain = float(gain)
        self.offset_N = float(offset_N)

    @classmethod
    def from_robot(cls, robot, scaling: Scaling, rng: np.random.Generator, cable: int | None = None) -> "LoadCell":
        """The load cell of a robot description's ``load_cell`` table; with ``cable`` (0-based) the
        winch's own ``load_cell_gain`` / ``load_cell_offset_N`` where it has them (one cell
        miscalibrated: ``--plant-set winch.2.load_cell_gain=1.2``)."""
        cell = robot.section("load_cell")
        gain, offset = float(cell.get("gain", 1.0)), float(cell.get("offset_N", 0.0))
        if cable is not None:
            w = robot.raw["winch"][cable]
            gain = float(w.get("load_cell_gain", gain))
            offset = float(w.get("load_cell_offset_N", offset))
        return cls(float(cell["noise_N"]), scaling, rng, gain, offset)

    def read_N(self, tension_N: float) -> float:
        """The reading in N before the drive's quantisation: gain * tension + offset_N + noise."""
        noise = self.rng.normal(0.0, self.noise_N) if self.noise_N > 0 else 0.0
        return self.gain * float(tension_N) + self.offset_N + noise

    def read(self, tension_N: float) -> int:
        """The reading in the U16 units of 0x2100 (``load_cell.resolution_N``)."""
        return self.scaling.tension_to_units(self.read_N(tension_N))
