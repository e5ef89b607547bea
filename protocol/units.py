"""Units and scaling between the physical winch and the drive's objects.

Position: ``0x6064`` / ``0x607A`` count encoder counts of the drum. The encoder zero is the drum
position at which the paid-out unstretched cable length is zero, and counts grow as cable is paid
out, so the position is absolute::

    length_m = counts / counts_per_metre,   counts_per_metre = encoder_counts_per_rev / (2 pi r_drum)

(one layer on the drum, no rope-diameter growth). A drive powers up at ``round(L0 * counts_per_metre)``
with L0 the plant's rest length at ``effector.start_pose_m``.

Velocity: counts/s; acceleration: counts/s^2 (``0x6080``, ``0x6085``, ``0x60C5`` on this drive).

Tension: the load cell's ``0x2100`` is an unsigned 16-bit count of ``load_cell.resolution_N``
newtons, saturating at 0 and 0xFFFF (65535 N with the thesis' 1 N resolution).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

I32_MIN = -(2**31)
I32_MAX = 2**31 - 1
U16_MAX = 0xFFFF
U32_MAX = 0xFFFFFFFF


@dataclass(frozen=True)
class Scaling:
    """Conversions of one winch (all winches of a robot share the drum and encoder)."""

    drum_radius_m: float
    encoder_counts_per_rev: int
    tension_resolution_N: float

    @property
    def counts_per_metre(self) -> float:
        """Encoder counts per metre of cable paid out."""
        return self.encoder_counts_per_rev / (2.0 * math.pi * self.drum_radius_m)

    @property
    def metres_per_count(self) -> float:
        return 1.0 / self.counts_per_metre

    def metres_to_counts(self, length_m: float) -> int:
        """Cable length (m) -> position counts (I32). ValueError when it does not fit 32 bits or is not finite."""
        x = float(length_m) * self.counts_per_metre
        if not math.isfinite(x):
            raise ValueError(f"length {length_m!r} m is not finite")
        c = round(x)
        if not I32_MIN <= c <= I32_MAX:
            raise ValueError(f"length {length_m} m = {c} counts exceeds the 32-bit position range")
        return c

    def counts_to_metres(self, counts: int | float) -> float:
        return float(counts) / self.counts_per_metre

    def speed_to_counts(self, speed_m_s: float) -> float:
        """m/s -> counts/s."""
        return float(speed_m_s) * self.counts_per_metre

    def counts_to_speed(self, counts_s: float) -> float:
        return float(counts_s) / self.counts_per_metre

    def accel_to_counts(self, accel_m_s2: float) -> float:
        """m/s^2 -> counts/s^2."""
        return float(accel_m_s2) * self.counts_per_metre

    def tension_to_units(self, tension_N: float) -> int:
        """Tension (N) -> 0x2100 units, rounded and saturated to 0..0xFFFF (NaN -> 0)."""
        if not tension_N == tension_N:  # NaN
            return 0
        u = float(tension_N) / self.tension_resolution_N
        if u <= 0.0:
            return 0
        if u >= U16_MAX:
            return U16_MAX
        return int(round(u))

    def units_to_tension(self, units: int) -> float:
        """0x2100 units -> tension, N."""
        return float(units) * self.tension_resolution_N

    @property
    def tension_full_scale_N(self) -> float:
        """The largest tension 0x2100 can carry before it saturates, N."""
        return U16_MAX * self.tension_resolution_N


def scaling_from_robot(robot) -> Scaling:
    """The scaling of a :class:`protocol.robot.RobotDescription` (``drum.*``, ``load_cell.resolution_N``)."""
    drum = robot.section("drum")
    cell = robot.section("load_cell")
    return Scaling(float(drum["radius_m"]), int(drum["encoder_counts_per_rev"]), float(cell["resolution_N"]))


def interpolation_period_s(value: int, exponent: int) -> float:
    """0x60C2 (sub1 value, sub2 exponent) -> seconds, e.g. (10, -3) -> 0.010."""
    return float(value) * 10.0 ** int(exponent)


def period_to_interpolation(period_s: float) -> tuple[int, int]:
    """Seconds -> 0x60C2 (value U8, exponent I8) with the finest exponent that fits, e.g. 0.004 -> (40, -4), 0.010 -> (100, -4)."""
    if not (math.isfinite(period_s) and period_s > 0):
        raise ValueError(f"period {period_s!r} s must be positive")
    for exponent in (-6, -5, -4, -3, -2, -1, 0):
        value = period_s / 10.0**exponent
        if value <= 255 and abs(value - round(value)) < 1e-6 * max(1.0, value):
            return int(round(value)), exponent
    for exponent in (-6, -5, -4, -3, -2, -1, 0):
        value = round(period_s / 10.0**exponent)
        if 1 <= value <= 255:
            return int(value), exponent
    raise ValueError(f"period {period_s} s cannot be expressed in 0x60C2")
