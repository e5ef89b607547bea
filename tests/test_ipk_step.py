"""The consistent IPK's fused loop step (step_allocate + step_finish: one kernel, piqp, one kernel)
computes what allocate + finish compute, on the loop's capped piqp allocator, along paths that meet
the tension bounds, through its fallbacks, and without overwriting the warm start it was given."""

import math

import numpy as np
import pytest

numba = pytest.importorskip("numba")

# The fused step is the compiled execution's (one kernel, piqp, one kernel): in a process started with
# NUMBA_DISABLE_JIT=1 numba compiles nothing and the IPK takes the general path only.
pytestmark = pytest.mark.skipif(bool(numba.config.DISABLE_JIT),
                                reason="NUMBA_DISABLE_JIT=1: numba compiles nothing in this process")

from controller.loop.cycle import CycleConfig, loop_qp  # noqa: E402
from controller.loop.trajectories_data import THESIS_POSES_M  # noqa: E402
from controller.mechanics import kernels  # noqa: E402
from controller.mechanics.ipk import ConsistentIPK  # noqa: E402
from controller.mechanics.model import RobotModel  # noqa: E402
from controller.offline.bench import sample_path  # noqa: E402
from protocol.robot import load_robot  # noqa: E402

MODEL = RobotModel.from_description(load_robot())
# Across the pond at 0.5 m/s, 100 Hz: far corners, low and high, where the far cable's tension falls
# to 2.66 kN; with a lower bound of 4 kN it is active there (the QP's result then needs the exact
# allocator's polish: the general path).
BOUNDED = MODEL.replace(Tmin=4000.0)
CORNERS = [(-38.0, -23.0, 0.5), (38.0, -23.0, 0.5), (38.0, 23.0, 4.5), (-38.0, 23.0, 4.5), (0.0, 0.0, 5.0)]


def _pair(cfg=None, model=MODEL):
    """Two IPKs on the loop's allocator: one stepped fused, one by allocate + finish."""
    cfg = cfg or CycleConfig(rate_hz=100.0)
    a, b = ConsistentIPK(model), ConsistentIPK(model)
    a.loop_qp, b.loop_qp = loop_qp(model.n, cfg), loop_qp(model.n, cfg)
    return a, b


def _general(ipk, p, warm):
    return ipk.finish(p, ipk.allocate(p, warm, allocator=ipk.loop_qp))


def _walk(path, cfg=None, model=MODEL):
    fused, general = _pair(cfg, model)
    pf, pg = fused.solve(path[0]), general.solve(path[0])
    n_fused = n_general_path = 0
    for p in path[1:]:
        fused.step_allocate(p, pf)
        was_fast = fused._fast
        rf = fused.step_finish(p)
        rg = _general(general, p, pg)
        in_buffer = any(rf is b.result for b in fused._bufs)
        n_fused += in_buffer
        n_general_path += was_fast and not in_buffer
        for f in ("lengths_m", "tensions_N", "tensions_tower_N", "H_N", "V_N", "straight_lengths_m", "pose_m"):
            assert np.array_equal(getattr(rf, f), getattr(rg, f)), (p, f)
        assert np.array_equal(rf.iterations, rg.iterations)
        assert np.array_equal(np.asarray(rf.allocation.x), np.asarray(rg.allocation.x))
        assert rf.equilibrium_residual_N == rg.equilibrium_residual_N and rf.span_residual_m == rg.span_residual_m
        assert rf.status == rg.status and rf.converged == rg.converged
        assert rf.allocation.ok == rg.allocation.ok and rf.allocation.code == rg.allocation.code
        assert rf.allocation.iterations == rg.allocation.iterations
        assert np.array_equal(rf.extra["state"], np.asarray(rg.extra["state"]))
        pf, pg = rf, rg
    return fused, general, n_fused, n_general_path


def test_the_fused_step_is_allocate_plus_finish_along_the_thesis_path():
    path = sample_path(THESIS_POSES_M, 0.5, 1e-2)
    fused, general, n_fused, _ = _walk(path)
    assert n_fused == len(path) - 1  # every step fused (nothing there needs the general path)
    assert fused.loop_qp.last_iterations == general.loop_qp.last_iterations


# Through the four far corners: 5 cm steps in the fast tier (4,900 poses), 5 mm in the slow one (49,000).
@pytest.mark.parametrize("dt_s", [0.1, pytest.param(1e-2, marks=pytest.mark.slow)])
def test_at_active_bounds_the_fused_step_hands_over_to_the_general_path_with_the_same_numbers(dt_s):
    path = sample_path(CORNERS, 0.5, dt_s)
    fused, general, n_fused, n_general = _walk(path, model=BOUNDED)
    assert n_general > 0 and n_fused > 0.5 * len(path)


def test_a_capped_qp_is_accepted_by_the_fused_step_as_by_the_allocator():
    # piqp capped at 3 iterations (it needs 5 at the loop's tolerances) and a loose acceptance
    cfg = CycleConfig(rate_hz=100.0, qp_max_iter=3, qp_tol_eq_N=50.0)
    path = sample_path(THESIS_POSES_M, 0.5, 1e-2)[:300]
    fused, general, _, _ = _walk(path, cfg)
    assert fused.loop_qp.accepted_capped == general.loop_qp.accepted_capped > 0


def test_the_step_never_writes_into_its_warm_start_and_a_result_lives_two_steps():
    ipk, _ = _pair()
    path = sample_path(THESIS_POSES_M, 0.5, 1e-2)
    prev = ipk.solve(path[0])
    kept = []
    for p in path[1:50]:
        before = prev.lengths_m.copy(), prev.extra["state"].copy()
        ipk.step_allocate(p, prev)
        res = ipk.step_finish(p)
        assert res is not prev
        assert np.array_equal(prev.lengths_m, before[0]) and np.array_equal(prev.extra["state"], before[1])
        kept.append((res, res.lengths_m.copy()))
        prev = res
    res1, L1 = kept[-2]
    assert np.array_equal(res1.lengths_m, L1)  # the previous result, intact after the last step
    # the warm start may be an older result (a cycle whose result was not accepted keeps its warm)
    old = kept[-3][0]
    ipk.step_allocate(path[50], old)
    assert ipk.step_finish(path[50]) is not old


def test_cold_starts_and_the_jit_off_take_the_general_path():
    ipk, gen = _pair()
    p = np.array(THESIS_POSES_M[1], dtype=float)
    ipk.step_allocate(p, None)
    assert not ipk._fast
    r = ipk.step_finish(p)
    g = _general(gen, p, None)
    assert np.array_equal(r.lengths_m, g.lengths_m)
    plain = ConsistentIPK(MODEL, jit=False)
    plain.loop_qp = loop_qp(MODEL.n, CycleConfig())
    w = plain.solve(p)
    q = p + np.array([1e-3, 0.0, 0.0])
    plain.step_allocate(q, w)
    assert not plain._fast
    rp = plain.step_finish(q)
    rc = _general(gen, q, gen.solve(p))
    assert np.max(np.abs(rp.lengths_m - rc.lengths_m)) < 1e-9  # (the two executions, to rounding)


def test_the_kernels_as_plain_python_compute_what_the_compiled_ones_compute():
    ipk, _ = _pair()
    path = sample_path(THESIS_POSES_M, 0.5, 1e-2)
    prev = ipk.solve(path[0])
    st = prev.extra["state"].copy()
    p = path[1]
    ipk.step_allocate(p, prev)
    Wc, Qc = ipk._W.copy(), ipk._Q.copy()
    par = ipk._par.copy()
    Wp, Qp, itp = st.copy(), ipk._Q.copy() * 0.0, np.zeros(MODEL.n, dtype=np.int64)
    Wp[:] = prev.extra["state"]
    assert kernels.PYTHON.loop_allocate(Wp, st, itp, par, Qp) == -1
    assert np.allclose(Qp, Qc, rtol=1e-13, atol=0.0) and np.allclose(Wp, Wc, rtol=1e-13, atol=1e-300)
    y = np.array(ipk.loop_qp.result_x)
    B1, B2 = np.zeros((kernels.NROWS + 3, MODEL.n)), np.zeros((kernels.NROWS + 3, MODEL.n))
    i1, i2 = np.zeros(MODEL.n, dtype=np.int64), np.zeros(MODEL.n, dtype=np.int64)
    W1 = Wc.copy()
    out_c = ipk._k.loop_finish(W1, ipk.iters.copy(), y, 1, par, Qc, B1, i1)
    out_p = kernels.PYTHON.loop_finish(Wp, itp, y, 1, par, Qp, B2, i2)
    assert out_c[0] == out_p[0] == 0
    assert all(math.isclose(a, b, rel_tol=1e-12, abs_tol=1e-12) for a, b in zip(out_c[1:], out_p[1:]))
    assert np.allclose(B1, B2, rtol=1e-12, atol=1e-300) and np.array_equal(i1, i2)


def test_the_qp_results_views_read_every_solve():
    qp = loop_qp(MODEL.n, CycleConfig())
    rng = np.random.default_rng(3)
    A = np.asfortranarray(rng.normal(size=(3, MODEL.n)))
    for _ in range(5):
        b = rng.normal(size=3) * 100.0
        qp.solve(A, b, np.full(MODEL.n, -1e4), np.full(MODEL.n, 1e4))
        fresh = qp.solver.result
        assert np.array_equal(qp.result_x, fresh.x) and qp.result_info.iter == fresh.info.iter
