"""Payload estimation (controller/loop/estimator.py PayloadEstimator) and the wrench plumbing.

Synthetic measurements from the controller's own catenaries (a static platform: tower tensions and
lengths of the consistent IPK at a pose for the TRUE mass), so the estimator's measurement model is
tested alone; the rig tests (tests/test_payload_rig.py) run it in the loop.
"""

import math

import numpy as np
import pytest

from controller.loop.estimator import PayloadEstimator, PayloadParams
from controller.mechanics.fpk import ConsistentFPK
from controller.mechanics.ipk import make_ipk
from controller.mechanics.model import RobotModel
from protocol.robot import load_robot

ROBOT = load_robot()
MODEL = RobotModel.from_description(ROBOT)
DT = 0.01
POSE = np.array([-3.0, -4.0, 1.0])


def _estimator(**kw):
    pp = PayloadParams.from_robot(ROBOT)
    for k, v in kw.items():
        setattr(pp, k, v)
    fpk = ConsistentFPK(MODEL, sigma_F=pp.force_sigma_N)
    return PayloadEstimator(fpk, DT, POSE, MODEL.mass, MODEL.anchors, MODEL.g, MODEL.external_force, pp)


def _measurement(mass, pose=POSE):
    """Lengths and tower tensions of the platform of ``mass`` in equilibrium at ``pose``."""
    res = make_ipk(MODEL.replace(mass=mass)).solve(np.asarray(pose, dtype=float))
    return np.array(res.lengths_m), np.array(res.tensions_tower_N)


def test_the_model_mass_stays_put_and_the_pose_is_the_truth():
    est = _estimator()
    L, T = _measurement(MODEL.mass)
    rng = np.random.default_rng(1)
    for _ in range(300):
        assert est.update(L, T + rng.normal(0.0, 5.0, 4), (0.0, 0.0, 0.0))
    assert abs(est.mass_estimate - MODEL.mass) < 0.5
    assert np.linalg.norm(est.pose - POSE) < 5e-4
    assert est.load_cells_consistent and est.load_cell_rejects == 0


def test_a_platform_100_kg_heavier_is_weighed_within_1_kg_in_2_s():
    est = _estimator()
    # The platform 100 kg heavier hangs lower at the same lengths: its equilibrium for the lengths
    # the model would command at POSE (what the static plant does).
    heavy = MODEL.mass + 100.0
    L, _ = _measurement(MODEL.mass)
    settled = ConsistentFPK(MODEL.replace(mass=heavy)).solve(L)
    assert settled.converged and settled.pose_m[2] < POSE[2] - 0.1  # ~147 mm lower
    _, T = _measurement(heavy, settled.pose_m)
    rng = np.random.default_rng(2)
    masses = []
    for _ in range(200):
        est.update(L, T + rng.normal(0.0, 5.0, 4), None)
        masses.append(est.mass_estimate)
    assert abs(np.mean(masses[-50:]) - heavy) < 1.0 and abs(masses[-1] - heavy) < 2.0
    assert np.linalg.norm(est.pose - settled.pose_m) < 2e-3
    # the rate limit held on the way: at most mass_rate_kg_s x dt per cycle
    steps = np.abs(np.diff([MODEL.mass] + masses))
    assert steps.max() <= est.params.mass_rate_kg_s * DT + 1e-9


def test_acceleration_is_not_read_as_mass():
    """A platform accelerating up at 0.5 m/s^2: the cables pull m (g + a); the planned acceleration
    and the motion explain it, the mass stays (the static u_z / g would read 13 kg more)."""
    est = _estimator()
    m, a = MODEL.mass, 0.5
    p0 = POSE.copy()
    for k in range(100):
        t = k * DT
        p = p0 + np.array([0.0, 0.0, 0.5 * a * t * t])
        # the cables at p carry m (g + a): the IPK of a platform of mass m (g + a)/g
        L, T = _measurement(m * (MODEL.g + a) / MODEL.g, p)
        est.update(L, T, (0.0, 0.0, a))
    assert abs(est.mass_estimate - m) < 1.0
    assert abs(est.pose[2] - p[2]) < 1e-3


def test_a_load_cell_reading_20_percent_high_is_rejected_and_the_mass_held():
    est = _estimator()
    L, T = _measurement(MODEL.mass)
    Tb = T.copy()
    Tb[0] *= 1.2
    for _ in range(200):
        est.update(L, Tb, None)
    assert not est.load_cells_consistent and est.load_cells_latched and est.load_cell_rejects >= 150
    # the mass the cell moved while its disagreement built up (~0.1 s) is rolled back, then held
    assert abs(est.mass_estimate - MODEL.mass) < 3.0
    # the pose comes from the lengths alone: still right
    assert np.linalg.norm(est.pose - POSE) < 1e-3


@pytest.mark.parametrize("pose", [(-3.0, -4.0, 1.0), (0.0, 0.0, 2.0), (3.0, 4.0, 2.0)])
@pytest.mark.parametrize("cell", [0, 1, 2, 3])
def test_any_cell_20_percent_high_is_caught_at_any_pose(pose, cell):
    est = _estimator()
    est.reset(pose)
    L, T = _measurement(MODEL.mass, pose)
    T = T.copy()
    T[cell] *= 1.2
    rng = np.random.default_rng(cell)
    for _ in range(250):
        est.update(L, T + rng.normal(0.0, 5.0, 4), None)
    # latched, the mass held within 8 kg (where the cell shows least, ~10 sigma, the gate takes ~0.3 s)
    assert est.load_cells_latched and abs(est.mass_estimate - MODEL.mass) < 8.0


def test_bounds_hold_whatever_the_load_cells_say():
    est = _estimator(mass_max_kg=300.0, mass_rate_kg_s=1000.0)
    L, _ = _measurement(MODEL.mass)
    _, T = _measurement(600.0)  # every cell consistent with a far heavier platform
    for _ in range(300):
        est.update(L, T, None)
        assert MODEL.mass * 0.5 - 1e-9 <= est.mass_estimate <= 300.0 + 1e-9
    assert est.mass_estimate == pytest.approx(300.0)


def test_reset_keeps_the_mass_unless_given():
    est = _estimator()
    L, _ = _measurement(MODEL.mass)
    settled = ConsistentFPK(MODEL.replace(mass=MODEL.mass + 50.0)).solve(L)
    _, T = _measurement(MODEL.mass + 50.0, settled.pose_m)
    for _ in range(200):
        est.update(L, T, None)
    m = est.mass_estimate
    est.reset(POSE)
    assert est.mass_estimate == m and np.allclose(est.pose, POSE)
    est.reset(POSE, mass_kg=MODEL.mass)
    assert est.mass_estimate == pytest.approx(MODEL.mass)


def test_set_wrench_gives_the_ipk_of_the_other_mass():
    """The loop's wrench b = m' g e_z on the model's IPK and FPK is the model with mass m'."""
    m2 = MODEL.mass + 73.0
    ipk, ref = make_ipk(MODEL), make_ipk(MODEL.replace(mass=m2))
    ipk.set_wrench(0.0, 0.0, m2 * MODEL.g)
    p = np.array([3.0, 4.0, 2.0])
    a, b = ipk.solve(p), ref.solve(p)
    assert np.max(np.abs(a.lengths_m - b.lengths_m)) < 1e-9
    fpk = ConsistentFPK(MODEL)
    fpk.set_wrench(0.0, 0.0, m2 * MODEL.g)
    r = fpk.solve(b.lengths_m)
    assert r.converged and np.linalg.norm(r.pose_m - p) < 1e-6
    # with the model's mass, the same lengths are a pose ~100 mm higher: the wrench matters
    assert ConsistentFPK(MODEL).solve(b.lengths_m).pose_m[2] > p[2] + 0.05


def test_payload_keys_are_validated():
    from protocol.errors import InputError

    r = load_robot(overrides=["payload.mass_rate_kg_s=50", "motion.max_jerk_m_s3=1.0",
                              "payload.damping_N_s_m=[100.0, 100.0, 500.0]"])
    assert PayloadParams.from_robot(r).mass_rate_kg_s == 50.0
    with pytest.raises(InputError):
        load_robot(overrides=["payload.mass_rate_kg_s=-1"])
    with pytest.raises(InputError):
        load_robot(overrides=["payload.nonsense=1"])
    assert math.isclose(PayloadParams.from_robot(ROBOT).mass_max_kg, 3.0 * MODEL.mass)


def _settled(est, L, T, cycles=200, seed=3):
    rng = np.random.default_rng(seed)
    for _ in range(cycles):
        est.update(L, T + rng.normal(0.0, 5.0, 4), (0.0, 0.0, 0.0))
    return rng


@pytest.mark.parametrize("gate", [25.0, 0.0])
def test_a_wave_in_the_tower_tensions_is_rejected_by_the_validation_gate(gate):
    """A 400 N, 2.5 Hz swing common to the four tower tensions (the ropes' own waves on the dynamic
    plant) while the platform stands still: with the validation gate the pose with the tensions is
    rejected as an outlier, the cycle measured from the lengths and the mass held; without it (gate 0)
    the swing is taken for mass and pose. The difference is what the gate is for."""
    est = _estimator(innovation_gate=gate)
    L, T = _measurement(MODEL.mass)
    rng = _settled(est, L, T)
    m0 = est.mass_estimate
    dm = dp = 0.0
    for k in range(30):
        wave = 400.0 * math.sin(2.0 * math.pi * 2.5 * k * DT)
        est.update(L, T + wave + rng.normal(0.0, 5.0, 4), (0.0, 0.0, 0.0))
        dm = max(dm, abs(est.mass_estimate - m0))
        dp = max(dp, float(np.linalg.norm(est.pose - POSE)))
    if gate > 0.0:
        assert est.innovation_rejects > 0 and est.innovation_releases == 0
        assert dm < 6.0 and dp < 15e-3          # measured: 4.3 kg, 10.9 mm
    else:
        assert est.innovation_rejects == 0
        assert dm > 10.0 and dp > 25e-3         # measured: 13.4 kg, 32.4 mm
    assert est.load_cell_rejects == 0           # the cells agree among themselves all along


@pytest.mark.parametrize("extra", [50.0, 100.0])
def test_a_payload_put_on_at_once_is_released_through_the_gate_and_weighed(extra):
    """A step of payload (no ramp) fails the validation gate like a wave; a rejection that lasts
    innovation_release_s is let in with the mass's variance raised, and the platform is weighed.
    Without the release (innovation_release_s huge) the mass would stay the old one for ever."""
    for release_s, weighed in ((0.5, True), (1e9, False)):
        est = _estimator(innovation_release_s=release_s)
        L, T0 = _measurement(MODEL.mass)
        rng = _settled(est, L, T0, cycles=100, seed=2)
        heavy = MODEL.mass + extra
        settled = ConsistentFPK(MODEL.replace(mass=heavy)).solve(L)
        _, T = _measurement(heavy, settled.pose_m)
        for _ in range(200):
            est.update(L, T + rng.normal(0.0, 5.0, 4), None)
        assert est.innovation_rejects >= min(est._release_cycles, 200)
        if weighed:
            assert est.innovation_releases >= 1
            assert abs(est.mass_estimate - heavy) < 1.0                      # measured: 0.2-0.4 kg at 2 s
            assert np.linalg.norm(est.pose - settled.pose_m) < 2e-3
        else:
            assert est.innovation_releases == 0 and abs(est.mass_estimate - MODEL.mass) < 1.0


@pytest.mark.parametrize("told", [True, False])
def test_a_cycle_with_a_missing_tpdo_only_predicts(told):
    """The platform moving at 0.2 m/s along x; every 4th cycle drive 2's TPDO is missing, so its
    length and tension are the last cycle's (2 mm behind). Told so (``fresh=False``), the filter only
    predicts in that cycle: the pose stays within 0.2 mm and the mass put. Not told, it measures a
    pose from the stale length: 1 mm off (measured 1.0 against 0.04 mm)."""
    est = _estimator()
    rng = np.random.default_rng(4)
    prev = None
    for k in range(400):
        p = POSE + np.array([0.2 * k * DT, 0.0, 0.0])
        L, T = (a.copy() for a in _measurement(MODEL.mass, p))
        stale = k % 4 == 3 and prev is not None
        if stale:
            L[1], T[1] = prev[0][1], prev[1][1]
        prev = _measurement(MODEL.mass, p)
        measured = est.update(L, T + rng.normal(0.0, 5.0, 4), (0.0, 0.0, 0.0), fresh=not (stale and told))
        if stale and told:
            assert not measured and est.source == 0 and math.isnan(est.nis)
    err = float(np.linalg.norm(est.pose - p))
    assert est.load_cell_rejects == 0
    if told:
        assert err < 2e-4 and abs(est.mass_estimate - MODEL.mass) < 0.1
    else:
        assert err > 5e-4
