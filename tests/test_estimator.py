"""The estimator: FPK (warm-started) + constant-velocity Kalman filter."""

import math

import numpy as np

from controller.loop.estimator import PoseEstimator
from controller.mechanics.fpk import make_fpk
from controller.mechanics.ipk import make_ipk
from controller.mechanics.model import RobotModel
from protocol.robot import load_robot

MODEL = RobotModel.from_description(load_robot())


def test_tracks_a_constant_velocity_motion_and_reports_velocity_and_nis():
    ipk, fpk = make_ipk(MODEL, "consistent"), make_fpk(MODEL, "consistent")
    dt = 0.01
    p0 = np.array([0.0, 0.0, 1.0])
    v = np.array([0.3, -0.2, 0.05])
    est = PoseEstimator(fpk, dt, p0)
    warm = None
    nis = []
    for k in range(150):
        p = p0 + v * k * dt
        res = ipk.solve(p, warm)
        warm = res
        assert est.update(res.lengths_m, res.tensions_tower_N)
        nis.append(est.nis)
        assert est.fpk_iterations <= 6
    assert np.linalg.norm(est.pose - p) < 1e-3
    assert np.linalg.norm(est.velocity - v) < 0.02
    assert np.all(np.isfinite(nis)) and np.allclose(est.covariance, est.covariance.T)


class FailingFPK:
    def solve(self, lengths, tensions=None, warm=None, max_iter=None):
        raise np.linalg.LinAlgError("singular")


def test_a_failing_fpk_only_predicts():
    est = PoseEstimator(FailingFPK(), 0.01, [1.0, 2.0, 1.5])
    assert not est.update(np.ones(4), None)
    assert math.isnan(est.nis) and est.fpk_failures == 1
    assert np.allclose(est.pose, [1.0, 2.0, 1.5])


def test_the_loops_fpk_takes_one_warm_step_per_cycle_and_restarts_cold_after_reset():
    ipk, fpk = make_ipk(MODEL, "consistent"), make_fpk(MODEL, "consistent")
    dt = 0.004
    p0, v = np.array([-3.0, -4.0, 1.0]), np.array([0.4, 0.3, 0.1])
    est = PoseEstimator(fpk, dt, p0)
    warm, its = None, []
    for k in range(100):
        res = ipk.solve(p0 + v * k * dt, warm)
        warm = res
        assert est.update(res.lengths_m, res.tensions_tower_N)
        its.append(est.fpk_iterations)
    assert its[0] > 1 and set(its[1:]) == {1} and est.fpk_status == "tracked"
    assert np.linalg.norm(est.measured_pose - (p0 + v * 99 * dt)) < 1e-6
    est.reset(p0)
    assert est.update(warm.lengths_m, warm.tensions_tower_N) and est.fpk_iterations > 1
