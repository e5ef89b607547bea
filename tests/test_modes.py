"""Small-motion dynamics of the end-effector (winch_emulator.modes) and `python -m winch_emulator modes`."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from protocol.robot import load_robot
from winch_emulator.modes import modes, stiffness

ROBOT = load_robot()
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_nominal_pose_matches_mechanics_md_within_half_a_percent():
    m = modes(ROBOT, [0.0, 0.0, 0.0])
    K = m.stiffness_N_m
    # mechanics.md, "What the static twin hides": K = diag(2.2595e5, 1.0124e5, 6.6788e3) N/m
    for got, want in zip(np.diag(K), (2.2595e5, 1.0124e5, 6.6788e3)):
        assert abs(got / want - 1.0) < 0.005
    assert np.abs(K - np.diag(np.diag(K))).max() < 1e-6 * np.abs(K).max()  # symmetric pose: no coupling
    # 0.809 Hz (vertical), 3.149 Hz (y), 4.704 Hz (x), ascending
    for got, want in zip(m.frequencies_hz, (0.809, 3.149, 4.704)):
        assert abs(got / want - 1.0) < 0.005
    np.testing.assert_allclose(np.abs(m.mode_shapes), np.array([[0, 0, 1], [0, 1, 0], [1, 0, 0]]), atol=1e-9)
    # the lengths are the plant's rest lengths (elastic, EA 2e7 N) at the pose
    np.testing.assert_allclose(m.lengths_m, 56.514144, atol=1e-5)


@pytest.mark.parametrize("pose", [(-29.4, 10.2, 1.5), (20.0, -10.0, 3.0)])
def test_analytic_stiffness_equals_finite_differences_of_the_cable_forces(pose):
    m = modes(ROBOT, pose)
    K = m.stiffness_N_m
    e = 1e-5
    Kfd = np.zeros((3, 3))
    for j in range(3):
        dp = np.zeros(3)
        dp[j] = e
        _, Fp, _, _ = stiffness(ROBOT, np.array(pose) + dp, m.lengths_m, m.H_N, m.V_N)
        _, Fm, _, _ = stiffness(ROBOT, np.array(pose) - dp, m.lengths_m, m.H_N, m.V_N)
        Kfd[:, j] = -(Fp - Fm) / (2 * e)
    np.testing.assert_allclose(K, Kfd, rtol=0, atol=1e-5 * np.abs(K).max())
    # at the rest lengths the cables hold the weight: net force = (0, 0, m g)
    _, F, _, _ = stiffness(ROBOT, pose, m.lengths_m, m.H_N, m.V_N)
    np.testing.assert_allclose(F, [0, 0, ROBOT.mass * ROBOT.gravity], atol=1e-5)
    # K / m's eigen-decomposition: shapes are unit vectors, frequencies ascending
    assert np.all(np.diff(m.frequencies_hz) > 0)
    np.testing.assert_allclose(np.linalg.norm(m.mode_shapes, axis=1), 1.0, atol=1e-12)
    for f, v in zip(m.frequencies_hz, m.mode_shapes):
        np.testing.assert_allclose(K @ v, ROBOT.mass * (2 * np.pi * f) ** 2 * v, atol=1e-6 * np.abs(K).max())


def _cli(*args):
    env = dict(os.environ, PYTHONPATH=ROOT)
    return subprocess.run([sys.executable, "-m", "winch_emulator", "modes", *args], capture_output=True, text=True,
                          env=env, cwd=ROOT, timeout=120)


def test_cli_json_keys_and_values():
    r = _cli("0", "0", "0", "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    for k in ("pose_m", "lengths_m", "stiffness_N_m", "frequencies_hz", "mode_shapes"):
        assert k in d
    assert len(d["stiffness_N_m"]) == 3 and all(len(row) == 3 for row in d["stiffness_N_m"])
    assert d["frequencies_hz"] == sorted(d["frequencies_hz"])
    assert abs(d["frequencies_hz"][0] / 0.809 - 1) < 0.005
    assert len(d["lengths_m"]) == 4 and len(d["mode_shapes"]) == 3
    # negative coordinates are coordinates, not options
    r = _cli("-29.4", "10.2", "1.5", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["pose_m"] == [-29.4, 10.2, 1.5]


@pytest.mark.parametrize("args, word", [
    (("0", "0"), "X Y Z"),
    (("0", "zero", "0"), "'zero'"),
    (("0", "0", "nan"), "finite"),
    (("-46.55", "-31.1", "0"), "below an anchor"),
    (("0", "0", "0", "--set", "effector.mass_kg=-1"), "effector.mass_kg"),
])
def test_cli_bad_input_exits_2_naming_it(args, word):
    r = _cli(*args)
    assert r.returncode == 2
    assert word in r.stderr and "Traceback" not in r.stderr
    assert r.stdout == ""
