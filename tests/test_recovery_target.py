"""The recovery target after a break (controller/mechanics/recovery_target.py): the nearest pose the
remaining cables can hold, at least h_min above the pond."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from controller.mechanics.model import RobotModel
from controller.mechanics.recovery_target import FOUND, NONE_FOUND, recovery_target
from controller.mechanics.remaining import OUTSIDE, RemainingWorkspace
from protocol.robot import load_robot

MODEL = RobotModel.from_description(load_robot(None))
WS = {j: RemainingWorkspace(MODEL, j) for j in (1, 3)}


def _nothing_nearer(ws, res, n: int = 80, seed: int = 1) -> None:
    """No pose nearer to the start than the target (less its resolution), above the floor, is holdable:
    random poses of that ball, seeded."""
    rng = np.random.default_rng(seed)
    r_max = res.distance_m - res.resolution_m - 1e-3
    if r_max <= 0.0:
        return
    checked = 0
    while checked < n:
        d = rng.normal(size=3)
        q = res.start_m + d / np.linalg.norm(d) * r_max * rng.uniform() ** (1 / 3)
        if q[2] < res.h_min_m:
            continue
        checked += 1
        assert not ws.hold(q).holdable, q


def test_20_10_2_cable_3_is_caught_elsewhere():
    """Issue 25: at (20, 10, 2) with cable 3 broken the platform falls to the pond bottom, 23 m away; it
    lies outside towers 1, 2, 4's triangle. The target is inside it, holdable, above the floor, and
    nothing nearer is."""
    ws = WS[3]
    start = ws.hold((20.0, 10.0, 2.0))
    assert not start.holdable and start.status == OUTSIDE
    res = recovery_target(ws, (20.0, 10.0, 2.0), h_min_m=0.5)
    assert res.status == FOUND and res.found
    assert res.hold.holdable and res.target_m[2] >= 0.5
    assert ws.hold(res.target_m).holdable  # the same answer again, not a stale one
    assert 5.0 < res.distance_m < 40.0
    # across the diagonal from tower 2 to tower 4 (towers 1, 2, 4's side: below the line y = -(31.1/46.55) x)
    x, y = res.target_m[:2]
    assert y < -(31.1 / 46.55) * x
    assert res.distance_m == pytest.approx(float(np.linalg.norm(res.target_m - res.start_m)))
    _nothing_nearer(ws, res)


def test_from_the_centre_the_target_is_just_inside_the_remaining_triangle():
    """From (0, 0, 1), on the edge of towers 2, 3, 4's triangle after cable 1 breaks, the target is a few
    metres in (the issue's platform came to 2 m in by itself, on a cable 3 too slack to count on); the
    nearest holdable pose lies on the workspace's boundary, where cable 3 is at the band's floor."""
    ws = WS[1]
    res = recovery_target(ws, (0.0, 0.0, 1.0))
    assert res.found and res.hold.holdable and res.target_m[2] >= 0.5
    assert 1.0 < res.distance_m < 6.0
    assert res.target_m[0] + res.target_m[1] > 0.0  # tower 3's side of the diagonal
    lo = ws.band[0]
    assert lo <= res.hold.tensions_N[2] < 1.02 * lo
    _nothing_nearer(ws, res)


def test_a_holdable_pose_is_its_own_target_and_a_low_one_goes_straight_up():
    ws = WS[3]
    res = recovery_target(ws, (-3.0, -4.0, 1.0))
    assert res.found and res.distance_m == 0.0 and res.evaluations == 1
    np.testing.assert_array_equal(res.target_m, (-3.0, -4.0, 1.0))
    low = recovery_target(ws, (-3.0, -4.0, 0.1), h_min_m=0.5)
    assert low.found and low.detail == "straight up to the height floor"
    np.testing.assert_allclose(low.target_m, (-3.0, -4.0, 0.5))
    high = recovery_target(ws, (-3.0, -4.0, 1.0), h_min_m=2.0)
    assert high.found and high.target_m[2] >= 2.0 and high.distance_m == pytest.approx(1.0)


def test_nothing_within_a_small_search_is_reported_as_such():
    ws = WS[3]
    res = recovery_target(ws, (20.0, 10.0, 2.0), radius_m=3.0)
    assert res.status == NONE_FOUND and not res.found
    assert np.all(np.isnan(res.target_m)) and math.isinf(res.distance_m)
    assert res.hold.status == OUTSIDE  # the evidence: why the start cannot be held
    capped = recovery_target(ws, (20.0, 10.0, 2.0), max_evaluations=5)
    assert capped.status == NONE_FOUND and capped.evaluations <= 6


# A pose deep inside each remaining triangle (its incentre, at z 1.5 m), holdable with room to spare.
def _incentre(j: int) -> tuple[float, float, float]:
    P = [MODEL.anchors[i, :2] for i in range(4) if i != j - 1]
    a, b, c = (np.linalg.norm(P[(k + 1) % 3] - P[(k + 2) % 3]) for k in range(3))
    x, y = (a * P[0] + b * P[1] + c * P[2]) / (a + b + c)
    return float(x), float(y), 1.5


@settings(max_examples=6, deadline=None)
@given(st.tuples(st.floats(-40.0, 40.0), st.floats(-24.0, 24.0), st.floats(0.0, 4.0)), st.sampled_from([1, 3]))
def test_the_target_is_never_farther_than_a_pose_known_to_be_holdable(p, j):
    """Wherever the platform is, the target is holdable, above the floor, and no farther than the
    remaining triangle's incentre (plus half a coarse lattice diagonal: some lattice pose near the
    incentre is holdable too, and the search stops at the nearest it finds)."""
    ws = WS[j]
    ref = _incentre(j)
    assert ws.hold(ref).holdable and ws.hold(ref).band_distance_N > 1000.0
    step = 4.0
    res = recovery_target(ws, p, h_min_m=0.5, step_m=step, fine_step_m=1.0)
    assert res.found and res.hold.holdable and res.target_m[2] >= 0.5 - 1e-9
    assert res.distance_m <= math.dist(p, ref) + 0.5 * math.sqrt(3.0) * step + 1e-9


def test_eight_cables_after_a_break_the_path_is_its_own_target():
    """Seven cables remain redundant: a pose of the thesis path stays where it is (no motion needed)."""
    eight = RobotModel.from_description(load_robot(Path(__file__).resolve().parents[1] / "protocol" / "robots"
                                                   / "eight_cables.toml"))
    ws = RemainingWorkspace(eight, 1)
    res = recovery_target(ws, (0.0, 0.0, 2.0))
    assert res.found and res.distance_m == 0.0 and res.hold.holdable
    assert np.isnan(res.hold.tensions_N[0]) and np.all(np.isfinite(res.hold.tensions_N[1:]))
