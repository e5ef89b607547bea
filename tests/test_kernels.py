"""The compiled (numba) path of the consistent IPK against its pure-Python path: same results.

Both paths evaluate the same expressions in the same order (fastmath off), so they agree to
rounding (libm's hypot may differ from Python's by an ulp): x, H, V, L within 1e-12 relative,
iterations, statuses and allocator iterations identical, along the thesis trajectory as the loop
runs it (one allocate + finish per cycle, warm) and in cold solves.
"""

import math

import numpy as np
import pytest

pytest.importorskip("numba")

from controller.mechanics import catenary  # noqa: E402
from controller.mechanics import kernels  # noqa: E402
from controller.mechanics.allocation.exact import solve_sym3  # noqa: E402
from controller.offline.bench import _DEFAULT_EA_N, loop_ipk, loop_rounds, sample_path  # noqa: E402
from controller.mechanics.ipk import ConsistentIPK  # noqa: E402
from controller.mechanics.model import RobotModel  # noqa: E402
from controller.loop.trajectories_data import THESIS_POSES_M  # noqa: E402
from protocol.robot import load_robot  # noqa: E402

RTOL = 1e-12


@pytest.fixture(autouse=True)
def _jit_allowed(monkeypatch):
    # (these tests compare both paths, so they run the compiled one even under CABLEBOT_NO_JIT=1)
    monkeypatch.delenv("CABLEBOT_NO_JIT", raising=False)


@pytest.fixture(scope="module")
def models():
    model = RobotModel.from_description(load_robot(None))
    ea = model.EA if math.isfinite(model.EA) else _DEFAULT_EA_N
    return {"inextensible": model.replace(EA=math.inf), "elastic": model.replace(EA=ea)}


@pytest.fixture(scope="module")
def path():
    return sample_path(THESIS_POSES_M, 0.5, 1e-3)


def _rel(a, b) -> float:
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    scale = np.maximum(np.maximum(np.abs(a), np.abs(b)), 1e-300)
    return float(np.max(np.abs(a - b) / scale))


def assert_same(ra, rb, where):
    for f in ("lengths_m", "H_N", "V_N", "tensions_N", "tensions_effector_N", "tensions_tower_N"):
        assert _rel(getattr(ra, f), getattr(rb, f)) <= RTOL, (where, f)
    assert _rel(ra.allocation.x, rb.allocation.x) <= RTOL, (where, "x")
    assert np.array_equal(ra.iterations, rb.iterations), where
    assert (ra.status, ra.converged, ra.outer_iterations) == (rb.status, rb.converged, rb.outer_iterations), where
    assert (ra.allocation.code, ra.allocation.iterations) == (rb.allocation.code, rb.allocation.iterations), where
    assert abs(ra.equilibrium_residual_N - rb.equilibrium_residual_N) <= 1e-9, where
    sa, sb = ra.allocation, rb.allocation
    assert _rel([sa.objective], [sb.objective]) <= RTOL, (where, "objective")
    assert abs(sa.bound_violation - sb.bound_violation) <= 1e-9 and abs(sa.eq_residual - sb.eq_residual) <= 1e-9, where
    assert _rel(ra.extra["hessian_diag"], rb.extra["hessian_diag"]) <= RTOL, where


def test_default_is_compiled_and_env_switch_falls_back(models, monkeypatch):
    assert ConsistentIPK(models["elastic"]).jit
    monkeypatch.setenv("CABLEBOT_NO_JIT", "1")
    ipk = ConsistentIPK(models["elastic"])
    assert not ipk.jit and isinstance(ipk.H, list)
    with pytest.raises(RuntimeError):
        ConsistentIPK(models["elastic"], jit=True)


@pytest.mark.parametrize("kind", ["elastic", "inextensible"])
@pytest.mark.parametrize("allocator", ["qp", "exact"])
def test_loop_steps_along_the_trajectory_match_python(models, path, kind, allocator):
    py = ConsistentIPK(models[kind], allocator, jit=False)
    jt = ConsistentIPK(models[kind], allocator, jit=True)
    ra, rb = py.solve(path[0]), jt.solve(path[0])
    assert_same(ra, rb, "cold start")
    cap, tol, stol = loop_rounds()
    # Every 1 kHz sample over the first 1500 (the loop's case), then larger pose steps.
    ks = list(range(1, 1500)) + list(range(1500, len(path), 40))
    for k in ks:
        ra = loop_ipk(py, path[k], ra, cap, tol, stol)
        rb = loop_ipk(jt, path[k], rb, cap, tol, stol)
        assert_same(ra, rb, (kind, allocator, k))
        assert py.step_scale == jt.step_scale


@pytest.mark.parametrize("kind", ["elastic", "inextensible"])
def test_cold_and_converged_solves_match_python(models, path, kind):
    py = ConsistentIPK(models[kind], jit=False)
    jt = ConsistentIPK(models[kind], jit=True)
    for k in range(0, len(path), 1200):
        assert_same(py.solve(path[k]), jt.solve(path[k]), ("cold", k))
    # A reference tension (the |x - ref| objective), the LP allocator (no curvature term), several
    # inner Newton steps per cable (catenary.solve_given_H in place of the fused one step).
    ref = np.full(4, 1500.0)
    assert_same(py.solve(path[300], ref=ref), jt.solve(path[300], ref=ref), "ref")
    for ipk in (py, jt):
        ipk.inner_iter = 3
    assert_same(py.solve(path[500]), jt.solve(path[500]), "inner_iter 3")
    lp_py = ConsistentIPK(models[kind], "lp", jit=False)
    lp_jt = ConsistentIPK(models[kind], "lp", jit=True)
    assert_same(lp_py.solve(path[700]), lp_jt.solve(path[700]), "lp")


def test_mixed_warm_state_and_outside_workspace(models, path):
    py = ConsistentIPK(models["elastic"], jit=False)
    jt = ConsistentIPK(models["elastic"], jit=True)
    # A Python-path result warm-starts the compiled path and vice versa.
    r0 = py.solve(path[0])
    assert_same(py.solve(path[3], warm=r0), jt.solve(path[3], warm=r0), "python warm -> jit")
    r1 = jt.solve(path[0])
    assert_same(py.solve(path[3], warm=r1), jt.solve(path[3], warm=r1), "jit warm -> python")
    # Far outside the workspace both paths give up the same way.
    far = np.array([200.0, -150.0, -80.0])
    a, b = py.solve(far), jt.solve(far)
    assert (a.status, a.converged) == (b.status, b.converged)


def test_catenary_kernels_match_python():
    rng = np.random.default_rng(7)
    for _ in range(300):
        H = float(rng.uniform(50.0, 5000.0))
        s, h = float(rng.uniform(1.0, 40.0)), float(rng.uniform(-5.0, 30.0))
        w, ie = float(rng.uniform(0.05, 3.0)), float(rng.choice([0.0, 1e-6, 1e-5]))
        V0, L0 = catenary.inextensible_given_H(H, s, h, w)
        L0 *= 1.0 + float(rng.uniform(-1e-3, 1e-3))
        a = catenary.solve_given_H(H, s, h, w, ie, V0, L0, catenary.SPAN_RTOL, 8)
        b = kernels.solve_given_H(H, s, h, w, ie, V0, L0, catenary.SPAN_RTOL, 8)
        assert a[8] == b[8]
        assert _rel(a[:8], b[:8]) <= RTOL and abs(a[9] - b[9]) <= 1e-12
        if ie:
            a = catenary.newton_step_given_H(H, s, h, w, ie, V0, L0)
            b = kernels.newton_step_given_H(H, s, h, w, ie, V0, L0)
            assert _rel(a[:8], b[:8]) <= RTOL and a[8] == b[8] and abs(a[9] - b[9]) <= 1e-12
        st = catenary.solve_given_H(H, s, h, w, ie)
        args = (H, st[0], st[1], st[2], st[3], st[4], st[5], st[6], st[7], w, ie)
        assert _rel(catenary.curvature_given_H(*args), kernels.curvature_given_H(*args)) <= RTOL
        m = rng.normal(size=(3, 3))
        m = m @ m.T
        r = rng.normal(size=3)
        args = (m[0, 0], m[0, 1], m[0, 2], m[1, 1], m[1, 2], m[2, 2], r[0], r[1], r[2])
        ok, *lam = kernels.solve_sym3(*args)
        assert ok and _rel(lam, solve_sym3(*args)) <= RTOL
    assert not kernels.solve_sym3(1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 2.0, 3.0)[0]
