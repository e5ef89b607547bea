"""The plant: static equilibrium of the point mass on elastic catenaries (winch_emulator.plant)."""

import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.robot import load_robot
from winch_emulator.plant import Plant
from reference import SNAPSHOT_FILE

SNAPSHOT = json.loads(SNAPSHOT_FILE.read_text()) if SNAPSHOT_FILE.exists() else None
PLANT_CHECKS = [
    # (lengths, settles at), from thesis_snapshot.json plant_checks (inextensible cables)
    ([56.704] * 4, (0.0, 0.0, -1.04)),
    ([56.4967] * 4, (0.0, 0.0, 0.315)),
    ([56.54184] * 4, (0.0, 0.0, 0.0)),
    ([45.2592, 27.7265, 81.3824, 87.8745], (-30.19, 10.25, -0.537)),
    ([45.1334, 27.7154, 79.009, 86.6678], (-29.198, 10.187, 2.162)),
]


@pytest.fixture(scope="module")
def rigid() -> Plant:
    return Plant(load_robot(None, ["cable.axial_stiffness_N=inf"]))


@pytest.fixture(scope="module")
def elastic() -> Plant:
    return Plant(load_robot(None))  # default EA 2e7 N


def test_plant_checks_match_the_snapshot_file():
    if SNAPSHOT is None:
        pytest.skip("shared snapshot not available")
    assert [(c["lengths_m"], tuple(c["settles_at_m"])) for c in SNAPSHOT["plant_checks"]] == PLANT_CHECKS


@pytest.mark.parametrize("lengths, expected", PLANT_CHECKS)
def test_reproduces_plant_checks_inextensible(rigid, lengths, expected):
    s = rigid.settle(lengths)
    assert s.status == "ok" and s.converged
    assert np.abs(s.pose_m - expected).max() < 2e-3
    assert s.residual_N < 1e-5


def _irvine(H, V, L, w, c):
    """The test's own Irvine elastic catenary (span of a cable from the end-effector end)."""
    s = H * L * c + H / w * (np.arcsinh((V + w * L) / H) - np.arcsinh(V / H))
    h = (V * L + w * L**2 / 2) * c + (np.sqrt(H**2 + (V + w * L) ** 2) - np.sqrt(H**2 + V**2)) / w
    return s, h


@pytest.mark.parametrize("which", ["rigid", "elastic"])
@pytest.mark.parametrize("lengths, _", PLANT_CHECKS)
def test_settled_state_satisfies_catenaries_and_equilibrium(request, which, lengths, _):
    plant = request.getfixturevalue(which)
    s = plant.settle(lengths)
    robot = plant.robot
    w = robot.cable_weight
    c = 0.0 if math.isinf(robot.axial_stiffness) else 1.0 / robot.axial_stiffness
    d = plant.anchors - s.pose_m
    span = np.hypot(d[:, 0], d[:, 1])
    ss, hh = _irvine(s.H_N, s.V_N, np.array(lengths), w, c)
    np.testing.assert_allclose(ss, span, atol=1e-9)
    np.testing.assert_allclose(hh, d[:, 2], atol=1e-9)
    force = np.array([
        (s.H_N * d[:, 0] / span).sum(),
        (s.H_N * d[:, 1] / span).sum(),
        s.V_N.sum() - robot.mass * robot.gravity,
    ])
    assert np.linalg.norm(force) < 1e-5
    np.testing.assert_allclose(s.tensions_effector_N, np.hypot(s.H_N, s.V_N))
    np.testing.assert_allclose(s.tensions_tower_N, np.hypot(s.H_N, s.V_N + w * np.array(lengths)))


def test_nominal_consistent_rest_lengths(rigid):
    r = rigid.rest_solution((0.0, 0.0, 0.0))
    np.testing.assert_allclose(r.lengths_m, 56.54184, atol=1e-5)
    assert np.ptp(r.lengths_m) < 1e-9  # symmetric pose, symmetric solution
    np.testing.assert_allclose(r.H_N, 9700.6, atol=0.05)
    np.testing.assert_allclose(r.V_N, 634.2, atol=0.05)
    np.testing.assert_allclose(r.tensions_effector_N, 9721.3, atol=0.05)
    np.testing.assert_allclose(r.tensions_tower_N, 9905.4, atol=0.05)
    assert r.equilibrium_residual_N < 1e-6


def test_rest_lengths_minimise_the_effector_tension_norm(rigid):
    """Along the one redundant direction, any other equilibrium has a larger tension 2-norm."""
    pose = (-29.4, 10.2, 1.5)
    r = rigid.rest_solution(pose)
    base = float(np.sum(r.tensions_effector_N**2))
    d = rigid.anchors - np.array(pose)
    u = d[:, :2] / np.hypot(d[:, 0], d[:, 1])[:, None]
    null = np.linalg.svd(u.T)[2][-1]  # horizontal-equilibrium-preserving change of H
    s = np.hypot(d[:, 0], d[:, 1])
    for eps in (-50.0, 50.0):
        H = r.H_N + eps * null
        # the vertical equation fixes the remaining freedom: scale along H to restore sum V = m g
        lo, hi = 0.5, 1.5
        for _ in range(80):
            k = 0.5 * (lo + hi)
            V = np.array([rigid._cable_fns(i, s[i], d[i, 2], k * H[i])[0] for i in range(4)])
            lo, hi = (k, hi) if V.sum() < rigid.mass * rigid.g else (lo, k)
        other = float(np.sum((k * H) ** 2 + V**2))
        assert other > base


@pytest.mark.parametrize("which", ["rigid", "elastic"])
@settings(max_examples=12, deadline=None)
@given(
    x=st.floats(-40.45, 40.45),
    y=st.floats(-25.0, 25.0),
    z=st.floats(0.0, 5.0),
)
def test_rest_lengths_settle_round_trip(request, which, x, y, z):
    plant = request.getfixturevalue(which)
    r = plant.rest_solution((x, y, z))
    assert r.equilibrium_residual_N < 1e-6
    s = plant.settle(r.lengths_m)
    assert s.status == "ok" and s.converged
    assert np.abs(s.pose_m - (x, y, z)).max() < 1e-6
    np.testing.assert_allclose(s.H_N, r.H_N, rtol=1e-6)


def test_elastic_settles_lower_than_inextensible(rigid, elastic):
    for lengths, _ in PLANT_CHECKS:
        zr = rigid.settle(lengths).pose_m[2]
        ze = elastic.settle(lengths).pose_m[2]
        assert ze < zr - 0.05  # ~28 mm stretch per 10 kN over 56 m, steep cables -> lower by decimetres


def test_warm_start_same_answer_fewer_iterations(elastic, rigid):
    for plant in (elastic, rigid):
        lengths = np.array([45.2592, 27.7265, 81.3824, 87.8745])
        prev = plant.settle(lengths)
        for step in range(5):  # a 1 kHz step of a 1 m/s winch: 1 mm
            lengths = lengths + np.array([1e-3, -1e-3, 5e-4, -5e-4])
            warm = plant.settle(lengths, warm=prev)
            cold = plant.settle(lengths)
            assert warm.converged and cold.converged
            assert not warm.cold_start and cold.cold_start
            np.testing.assert_allclose(warm.pose_m, cold.pose_m, atol=1e-9)
            np.testing.assert_allclose(warm.tensions_tower_N, cold.tensions_tower_N, rtol=1e-8)
            assert warm.iterations < cold.iterations
            assert warm.iterations <= 4
            prev = warm


def test_slack_cable_is_detected_and_carries_nothing(rigid):
    s = rigid.settle([56.54184, 56.54184, 56.54184, 80.0])
    assert s.status == "slack" and s.converged
    assert list(s.slack) == [False, False, False, True]
    assert s.tensions_tower_N[3] == 0.0 and s.tensions_effector_N[3] == 0.0
    assert np.all(s.tensions_tower_N[:3] > 1000.0)
    assert s.residual_N < 1e-5
    # cable 4 really is longer than a slack configuration needs at that pose
    p = s.pose_m
    a = rigid.anchors[3]
    need = (a[2] - rigid.ground_z) + math.hypot(a[0] - p[0], a[1] - p[1]) + (p[2] - rigid.ground_z)
    assert 80.0 > need
    # same equilibrium as with that cable cut
    rigid.break_cable(3)
    try:
        b = rigid.settle([56.54184, 56.54184, 56.54184, 80.0])
    finally:
        rigid.repair()
    np.testing.assert_allclose(b.pose_m, s.pose_m, atol=1e-9)


def test_long_but_hanging_cable_is_not_slack(rigid):
    s = rigid.settle([56.54184, 56.54184, 56.54184, 66.0])
    assert s.status == "ok" and not s.slack.any()
    assert s.tensions_effector_N[3] > 100.0
    assert s.touches_ground[3]  # its free catenary dips below the pond bottom (reported, not modelled)


def test_no_equilibrium_below_ground(elastic):
    s = elastic.settle([70.0] * 4)
    assert s.status == "no_equilibrium" and not s.converged
    assert "below the ground" in s.reason
    assert np.isnan(s.pose_m).all()


def test_no_equilibrium_when_inextensible_cables_are_too_short(rigid, elastic):
    s = rigid.settle([50.0] * 4)
    assert s.status == "no_equilibrium" and "too short" in s.reason
    e = elastic.settle([56.0] * 4)  # elastic cables stretch instead
    assert e.status == "ok" and e.tensions_tower_N.min() > 2e4


def test_broken_cable(rigid):
    lengths = [56.54184] * 4
    rigid.break_cable(0)
    try:
        s = rigid.settle(lengths)
        assert s.converged and s.status == "slack"
        assert s.broken[0] and not s.slack[0]
        assert s.tensions_tower_N[0] == 0.0 and s.tensions_effector_N[0] == 0.0
        assert np.linalg.norm(s.pose_m) > 0.1  # swings away from cable 1's tower
        assert s.pose_m[0] > 0 and s.pose_m[1] > 0
    finally:
        rigid.repair()
    r = rigid.settle(lengths)
    assert r.status == "ok" and np.abs(r.pose_m).max() < 1e-4  # 56.54184 is the 5-decimal value
    with pytest.raises(IndexError):
        rigid.break_cable(4)


def test_all_cables_broken_is_no_equilibrium(rigid):
    for i in range(4):
        rigid.break_cable(i)
    try:
        s = rigid.settle([56.54184] * 4)
    finally:
        rigid.repair()
    assert s.status == "no_equilibrium" and "no cable" in s.reason


def test_bad_lengths_are_refused(rigid):
    with pytest.raises(ValueError):
        rigid.settle([56.0] * 3)
    with pytest.raises(ValueError):
        rigid.settle([56.0, 56.0, -1.0, 56.0])
