"""The ropes and the platform together (controller/mechanics/rope_chain.py) against the dynamic plant.

The plant: MoorDyn's 20-segment ropes at the thesis' start pose, the real platform (258.6 kg), every
winch plucked (5 mm paid out and back in 40 ms), 45 s of each tower's load cell at 1 kHz (the coupled
modes lie 0.06 Hz apart: a Hann window needs ~35 s to part them). The chain model is linear, undamped
and without drag: its frequencies are held to 0.5 % (measured: 0.1 %), and the mode it says a pluck
rings most on each load cell must be the plant's strongest peak. With the platform made 10^6 kg heavy
the chain is the fixed-end rope of Irvine's theory (controller/mechanics/rope_modes.py), within 0.5 %.
"""

from __future__ import annotations

import numpy as np
import pytest

from controller.mechanics.ipk import ConsistentIPK
from controller.mechanics.model import RobotModel
from controller.mechanics.rope_chain import chain_modes
from controller.mechanics.rope_modes import rope_modes
from protocol.errors import InputError
from protocol.robot import load_robot

from rope_pluck import interpolated, pluck, spectrum

ROBOT = load_robot()
MODEL = RobotModel.from_description(ROBOT)
POSE = np.array(ROBOT.start_pose, dtype=float)
IPK = ConsistentIPK(MODEL, "exact").solve(POSE)


def _modes(model=MODEL, **kw):
    return chain_modes(model, POSE, IPK.lengths_m, IPK.H_N, IPK.V_N, 20, **kw)


def test_the_chain_hangs_like_the_catenary_and_has_its_degrees_of_freedom():
    cm = _modes()
    assert cm.dof == 4 * 19 * 3 + 3
    for i, nodes in enumerate(cm.nodes_m):
        assert np.allclose(nodes[0], MODEL.anchors[i], atol=1e-8) and np.allclose(nodes[-1], POSE, atol=1e-8)
        # the tower's tension of the chain and of the continuous rope: the chain's first segment
        # carries the rope's tension there within its node's half weight (24 N / 2 x 2.6 m)
        T_top = np.hypot(IPK.H_N[i], IPK.V_N[i] + MODEL.w * IPK.lengths_m[i])
        assert cm.segment_tension_N[i][0] == pytest.approx(T_top, abs=MODEL.w * IPK.lengths_m[i] / 20)
    # mass-normalised shapes, positive frequencies
    assert np.allclose(cm.shapes.T @ cm.mass_matrix @ cm.shapes, np.eye(cm.dof), atol=1e-8)
    assert np.all(cm.frequencies_hz > 0.0)


def test_a_platform_too_heavy_to_move_leaves_each_rope_as_irvines_fixed_end_rope():
    heavy = _modes(MODEL.replace(mass=1e6))
    for i, a in enumerate(MODEL.anchors):
        rm = rope_modes(float(np.hypot(a[0] - POSE[0], a[1] - POSE[1])), float(a[2] - POSE[2]), float(IPK.H_N[i]),
                        float(IPK.lengths_m[i]), MODEL.w, MODEL.EA, MODEL.g)
        # the mode that rings cable i's load cell most in the band of its first symmetric mode
        band = np.abs(heavy.frequencies_hz - rm.symmetric_hz[0]) < 0.2 * rm.symmetric_hz[0]
        resp = np.abs(heavy.pluck_response(np.eye(4)[i]))[i]
        j = int(np.argmax(np.where(band, resp, 0.0)))
        assert heavy.frequencies_hz[j] == pytest.approx(rm.symmetric_hz[0], rel=0.005), f"cable {i + 1}"


def test_a_broken_cable_is_left_out():
    cm = _modes(broken=2)
    assert cm.dof == 3 * 19 * 3 + 3 and cm.cables == (0, 2, 3) and cm.nodes_m[1] is None
    assert np.all(cm.tower_tension_N[1] == 0.0)
    with pytest.raises(InputError, match="segments"):
        chain_modes(MODEL, POSE, IPK.lengths_m, IPK.H_N, IPK.V_N, 1)


def _peaks(x, lo, hi, k):
    """The k largest local maxima of x's spectrum in (lo, hi) Hz, interpolated (tests/rope_pluck.py)."""
    f, p = spectrum(x)
    idx = [j for j in range(1, f.size - 1) if lo < f[j] < hi and p[j] > p[j - 1] and p[j] > p[j + 1]]
    return [interpolated(f, p, j) for j in sorted(idx, key=lambda j: -p[j])[:k]]


def test_the_dynamic_plants_load_cells_ring_at_the_chains_coupled_modes():
    cm = _modes(air_kg_m=0.0)
    rec = pluck(ROBOT, POSE, 46.0)
    f = cm.frequencies_hz
    resp = np.abs(cm.pluck_response(np.ones(4)))
    band = (f > 0.4) & (f < 2.5)
    for i in range(4):
        peaks = _peaks(rec[1000:, i], 0.4, 2.5, 4)
        for fp in peaks:
            assert np.min(np.abs(f - fp)) < 0.005 * fp, f"cable {i + 1}: a peak at {fp:.3f} Hz no chain mode has"
        strongest = f[int(np.argmax(np.where(band, resp[i], 0.0)))]
        assert peaks[0] == pytest.approx(strongest, rel=0.005), f"cable {i + 1}: the strongest peak"
