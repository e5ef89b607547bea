"""One rope's own natural frequencies at its static shape: Irvine's linear theory of cable vibration.

The ropes of a large cable robot weigh about twice its platform; their own vibration is what the load
cells see beyond the quasi-static catenaries (issue 29: 60-170 N rms along the sweep). This module
gives, for one cable at its static shape (the consistent model's catenary: horizontal span s, height h
of the tower top above the platform, horizontal tension H, unstretched length L, weight per metre w,
axial stiffness EA), the frequencies of its modes with **both ends fixed**, from

- H. M. Irvine and T. K. Caughey, "The linear theory of free vibrations of a suspended cable",
  Proc. R. Soc. Lond. A 341 (1974) 299-315, and H. M. Irvine, *Cable Structures* (MIT Press, 1981),
  chapter 4, for a cable of small sag; the inclined cable (section 4.7) by the chord's length l, its
  inclination theta, the chord-wise tension T_c = H / cos(theta) and gravity's component across the
  chord, w cos(theta):

      lambda^2 = (w l cos(theta) / T_c)^2 * l / (T_c L_e / EA),   L_e = l (1 + (w l cos(theta) / T_c)^2 / 8)

  (Irvine's parameter: the cable's elastic against its geometric stiffness), the wave speed
  c = sqrt(T_c / mu), mu = w / g the mass per metre, and omega_bar = omega l / c:

  - in-plane **symmetric** modes: tan(omega_bar / 2) = omega_bar / 2 - (4 / lambda^2) (omega_bar / 2)^3;
    the k-th root lies in ((2k - 1) pi, (2k + 1) pi) (a taut string's (2k - 1) pi as lambda^2 -> 0;
    the inextensible chain's 2.86 pi for k = 1 as lambda^2 -> inf). These are the modes that stretch
    the rope, so they change its tension at first order: what a load cell at the tower sees;
  - in-plane antisymmetric modes: omega_bar = 2 n pi (no first-order tension change);
  - out-of-plane (swinging) modes: omega_bar = n pi (none either);
  - axial (longitudinal) modes of the rope between fixed ends: omega = n pi / L sqrt(EA / mu).

The first symmetric and the antisymmetric frequency cross at lambda^2 = 4 pi^2; the thesis' ropes at
the pond's centre sit near it (lambda^2 ~ 30-40). The platform at the rope's lower end is not a fixed
end: in the robot the ropes' modes couple with the platform's (winch_emulator.modes, whose ropes are
massless) and with each other's: :mod:`controller.mechanics.rope_chain` is that coupled model; these
are the ropes' own frequencies it starts from. Checked against the dynamic plant (MoorDyn's lumped ropes, the
platform made too heavy to move): tests/test_rope_modes.py.

Plain Python on floats (a few microseconds a cable): planning and offline tools, and the estimator's
model when it carries rope states.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from protocol.errors import InputError


@dataclass(frozen=True)
class RopeModes:
    """The fixed-end modes of one rope at its static shape. Frequencies in Hz, ascending per family.

    ``chord_m`` l, ``inclination_rad`` theta of the chord above the horizontal, ``tension_chord_N``
    T_c, ``lambda2`` Irvine's parameter, ``sag_ratio`` the mid-span sag across the chord over l
    (w l cos(theta) / (8 T_c)), ``wave_speed_m_s`` c; ``symmetric_hz`` the in-plane symmetric modes
    (the load cell's), ``antisymmetric_hz`` the in-plane antisymmetric, ``out_of_plane_hz`` the
    swinging, ``axial_hz`` the longitudinal ones.
    """

    chord_m: float
    inclination_rad: float
    tension_chord_N: float
    lambda2: float
    sag_ratio: float
    wave_speed_m_s: float
    symmetric_hz: tuple[float, ...]
    antisymmetric_hz: tuple[float, ...]
    out_of_plane_hz: tuple[float, ...]
    axial_hz: tuple[float, ...]


def symmetric_root(lambda2: float, k: int = 1) -> float:
    """The k-th root omega_bar (k >= 1) of Irvine's symmetric-mode equation
    tan(omega_bar / 2) = omega_bar / 2 - (4 / lambda^2) (omega_bar / 2)^3, by bisection.

    With u = omega_bar / 2 the residual tan(u) - u + (4 / lambda^2) u^3 rises monotonically on
    ((k - 1/2) pi, (k + 1/2) pi) (its slope sec^2 u - 1 + 12 u^2 / lambda^2 >= 0), from -inf to +inf:
    exactly one root there. ``lambda2`` = inf: the inextensible cable (tan u = u)."""
    if not lambda2 > 0.0:
        raise InputError(f"Irvine's lambda^2 {lambda2}: must be positive")
    if k < 1:
        raise InputError(f"symmetric mode {k}: counted from 1")
    c = 0.0 if math.isinf(lambda2) else 4.0 / lambda2
    lo = (k - 0.5) * math.pi
    hi = (k + 0.5) * math.pi
    eps = 1e-12 * hi
    a, b = lo + eps, hi - eps
    for _ in range(200):
        m = 0.5 * (a + b)
        r = math.tan(m) - m + c * m * m * m
        if r > 0.0:
            b = m
        else:
            a = m
        if b - a < 1e-15 * hi:
            break
    return a + b  # 2 u


def rope_modes(s: float, h: float, H: float, L: float, w: float, EA: float, g: float = 9.81,
               n_modes: int = 3) -> RopeModes:
    """The first ``n_modes`` frequencies (Hz) of each family of one rope (see the module docstring).

    ``s`` (m, > 0) the horizontal span and ``h`` (m) the height of the upper end above the lower one,
    ``H`` (N, > 0) the horizontal tension, ``L`` (m) the unstretched length, ``w`` (N/m, > 0) the weight
    per metre, ``EA`` (N, inf for an inextensible rope), ``g`` (m/s^2)."""
    for name, v in (("span s", s), ("horizontal tension H", H), ("length L", L), ("weight per metre w", w),
                    ("EA", EA), ("g", g)):
        if not v > 0.0:
            raise InputError(f"rope modes: {name} = {v} must be positive")
    if not math.isfinite(h):
        raise InputError(f"rope modes: height h = {h} must be finite")
    if n_modes < 1:
        raise InputError(f"rope modes: n_modes = {n_modes} must be at least 1")
    l = math.hypot(s, h)
    cos_t = s / l
    Tc = H / cos_t
    mu = w / g
    wn = w * l * cos_t / Tc                      # the chord's load parameter (8 x the sag ratio)
    Le = l * (1.0 + wn * wn / 8.0)
    lam2 = math.inf if math.isinf(EA) else wn * wn * l / (Tc * Le / EA)
    c = math.sqrt(Tc / mu)
    f = c / (2.0 * math.pi * l)                  # omega_bar = 1 in Hz
    sym = tuple(symmetric_root(lam2, k) * f for k in range(1, n_modes + 1))
    anti = tuple(2.0 * n * math.pi * f for n in range(1, n_modes + 1))
    oop = tuple(n * math.pi * f for n in range(1, n_modes + 1))
    ax = tuple(math.inf for _ in range(n_modes)) if math.isinf(EA) else \
        tuple(n / (2.0 * L) * math.sqrt(EA / mu) for n in range(1, n_modes + 1))
    return RopeModes(l, math.atan2(h, s), Tc, lam2, wn / 8.0, c, sym, anti, oop, ax)
