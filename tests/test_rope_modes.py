"""The ropes' own modes (controller/mechanics/rope_modes.py): Irvine's theory against its limits and
against the dynamic plant.

The plant check: MoorDyn's lumped ropes (20 segments) at the thesis' start pose, the platform made
10^6 kg heavy and carried by an equal upward force (its static load unchanged, its motion nil: both
rope ends fixed, the theory's case), every winch plucked (5 mm paid out and back in 40 ms); each
tower's load cell is analysed for its peaks. Tolerances: 1 % on the first symmetric and the axial
mode (the small-sag theory's error is of the order of the sag ratio squared, the 20-segment chain's
0.4 % on the axial mode), 2 % on the second symmetric one (the lumped chain's spatial resolution of
its shorter wave and the theory's neglected sag terms); the measured agreement is 0.1 %, 1 % and 0.1 %.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.mechanics.ipk import ConsistentIPK
from controller.mechanics.model import RobotModel
from controller.mechanics.rope_modes import rope_modes, symmetric_root
from protocol.errors import InputError
from protocol.robot import load_robot

from rope_pluck import interpolated, pluck, spectrum

ROBOT = load_robot()
MODEL = RobotModel.from_description(ROBOT)


def test_the_symmetric_roots_tend_to_the_taut_string_and_the_inextensible_chain():
    # lambda^2 -> 0: a taut string's symmetric modes, (2k - 1) pi
    for k in (1, 2, 3):
        assert symmetric_root(1e-9, k) == pytest.approx((2 * k - 1) * math.pi, rel=1e-6)
    # lambda^2 -> inf: tan u = u, u = 4.4934 (Irvine's 2.86 pi)
    assert symmetric_root(math.inf) == pytest.approx(2 * 4.493409457909064, rel=1e-12)
    # the cross-over with the first antisymmetric mode at lambda^2 = 4 pi^2
    assert symmetric_root(4 * math.pi**2) == pytest.approx(2 * math.pi, rel=1e-9)


@settings(max_examples=200, deadline=None)
@given(st.floats(1e-3, 1e4), st.integers(1, 4))
def test_each_root_solves_irvines_equation_in_its_interval(lam2, k):
    x = symmetric_root(lam2, k)
    u = 0.5 * x
    assert (k - 0.5) * math.pi < u < (k + 0.5) * math.pi
    # the residual in a form without tan's poles: sin u - cos u (u - 4 u^3 / lambda^2)
    assert abs(math.sin(u) - math.cos(u) * (u - 4.0 * u**3 / lam2)) < 1e-9 * (1.0 + 4.0 * u**3 / lam2)


def test_bad_inputs_are_refused():
    with pytest.raises(InputError, match="lambda"):
        symmetric_root(0.0)
    with pytest.raises(InputError, match="horizontal tension H"):
        rope_modes(50.0, 6.0, -1.0, 51.0, 24.2, 2e7)
    with pytest.raises(InputError, match="height h"):
        rope_modes(50.0, math.nan, 1e4, 51.0, 24.2, 2e7)


def test_a_flat_taut_rope_is_a_string():
    """No sag to speak of (w -> 0): symmetric and antisymmetric modes interleave as a string's n c / (2 l)."""
    rm = rope_modes(50.0, 0.0, 1e4, 50.0, 1e-6, 2e7, n_modes=3)
    f1 = rm.wave_speed_m_s / (2 * 50.0)
    assert rm.symmetric_hz == pytest.approx((f1, 3 * f1, 5 * f1), rel=1e-6)
    assert rm.antisymmetric_hz == pytest.approx((2 * f1, 4 * f1, 6 * f1), rel=1e-12)
    assert rm.out_of_plane_hz == pytest.approx((f1, 2 * f1, 3 * f1), rel=1e-12)


def _start_pose_modes():
    p = np.array(ROBOT.start_pose, dtype=float)
    res = ConsistentIPK(MODEL, "exact").solve(p)
    out = []
    for i, a in enumerate(MODEL.anchors):
        s = float(np.hypot(a[0] - p[0], a[1] - p[1]))
        out.append(rope_modes(s, float(a[2] - p[2]), float(res.H_N[i]), float(res.lengths_m[i]), MODEL.w, MODEL.EA,
                              MODEL.g, n_modes=2))
    return out


def _peak_hz(x, lo, hi):
    """The largest bin of x's spectrum in (lo, hi) Hz, interpolated (tests/rope_pluck.py)."""
    f, p = spectrum(x)
    return interpolated(f, p, int(np.argmax(np.where((f > lo) & (f < hi), p, 0.0))))


def test_the_dynamic_plants_ropes_ring_at_irvines_frequencies():
    modes = _start_pose_modes()
    rec = pluck(ROBOT, ROBOT.start_pose, 16.0, held_still=True)
    for i, m in enumerate(modes):
        x = rec[1000:, i]
        assert _peak_hz(x, 0.7 * m.symmetric_hz[0], 0.5 * (m.symmetric_hz[0] + m.symmetric_hz[1])) == \
            pytest.approx(m.symmetric_hz[0], rel=0.01), f"cable {i + 1}: first symmetric mode"
        assert _peak_hz(x, 0.5 * (m.symmetric_hz[0] + m.symmetric_hz[1]), 2.5) == \
            pytest.approx(m.symmetric_hz[1], rel=0.02), f"cable {i + 1}: second symmetric mode"
        assert _peak_hz(x, 15.0, 40.0) == pytest.approx(m.axial_hz[0], rel=0.01), f"cable {i + 1}: axial mode"
