"""The loop's arithmetic (controller/mechanics/kernels.py) under its two executions: compiled by numba
and as plain Python. One code, and what each kernel promises (kernels.py's docstring):

- every kernel gives the same bits in both executions, on any x86-64 that numba compiles for
  (fastmath off: no FMA contraction, no reassociation; no libm call whose two executions differ):
  the consistent IPK's steps along the thesis trajectory as the loop runs them, cold solves, the
  scalar catenary functions, the FPK residual, the load-cell consistency test and the Kalman steps.
  Compared in one process (ConsistentIPK(jit=False) against jit=True) and against a child process
  with the JIT switched off (CABLEBOT_NO_JIT=1, NUMBA_DISABLE_JIT=1), where numba is not even imported.
- the consistent FPK's warm step with tensions is a different algorithm in the two executions
  (compiled: kernels.fpk_track_step's own Cholesky; Python: numpy's J'J and LAPACK's dposv, whose
  kernels OpenBLAS picks for the CPU): equal within FPK_RTOL.
- against other libraries (filterpy's Kalman filter, numpy's inverse): to their rounding.

CI runs this file with NUMBA_CPU_NAME=generic (code for no particular CPU's extensions) as well, so
that a promise that holds only on one CPU shows on any machine.
"""

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
from types import SimpleNamespace

pytest.importorskip("numba")

import numba  # noqa: E402

# Every test here runs the compiled execution. numba reads NUMBA_DISABLE_JIT once, at its import: in a
# process started with it, njit returns the Python function, so there is nothing to compare (the
# tests' own child processes with the JIT off, test_a_process_with_the_jit_off_..., cover that side).
pytestmark = pytest.mark.skipif(bool(numba.config.DISABLE_JIT),
                                reason="NUMBA_DISABLE_JIT=1: numba compiles nothing in this process")

from controller.mechanics import catenary  # noqa: E402
from controller.mechanics import kernels  # noqa: E402
from controller.mechanics.allocation.exact import solve_sym3  # noqa: E402
from controller.offline.bench import _DEFAULT_EA_N, loop_ipk, loop_rounds, sample_path  # noqa: E402
from controller.mechanics.ipk import ConsistentIPK  # noqa: E402
from controller.mechanics.model import RobotModel  # noqa: E402
from controller.loop.trajectories_data import THESIS_POSES_M  # noqa: E402
from protocol.robot import load_robot  # noqa: E402

SAME = 0.0  # the two executions of one kernel: the same bits
# ConsistentFPK.track's compiled warm step against its Python one (LAPACK): the rounding of an 11 x 11
# normal-equation solve whose tensions are ~1e4 N and positions ~10 m (a relative 1e-12 is 1e-11 m).
FPK_RTOL = 1e-12


@pytest.fixture(autouse=True)
def _jit_allowed(monkeypatch):
    # (these tests compare both executions, so they run the compiled one even under CABLEBOT_NO_JIT=1)
    monkeypatch.delenv("CABLEBOT_NO_JIT", raising=False)
    monkeypatch.delenv("NUMBA_DISABLE_JIT", raising=False)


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
        assert _rel(getattr(ra, f), getattr(rb, f)) <= SAME, (where, f)
    assert _rel(ra.allocation.x, rb.allocation.x) <= SAME, (where, "x")
    assert np.array_equal(ra.iterations, rb.iterations), where
    assert (ra.status, ra.converged, ra.outer_iterations) == (rb.status, rb.converged, rb.outer_iterations), where
    assert (ra.allocation.code, ra.allocation.iterations) == (rb.allocation.code, rb.allocation.iterations), where
    # (the residuals are rounding near zero, computed by numpy's dot products outside the kernels: 1 nN)
    assert abs(ra.equilibrium_residual_N - rb.equilibrium_residual_N) <= 1e-9, where
    sa, sb = ra.allocation, rb.allocation
    assert _rel([sa.objective], [sb.objective]) <= SAME, (where, "objective")
    assert abs(sa.bound_violation - sb.bound_violation) <= 1e-9 and abs(sa.eq_residual - sb.eq_residual) <= 1e-9, where
    assert _rel(ra.extra["hessian_diag"], rb.extra["hessian_diag"]) <= SAME, where


def test_one_code_two_executions():
    """The compiled entry points are numba's compilations of the very functions the Python
    execution runs, and the scalar catenary functions of catenary.py are the kernels' own."""
    k = kernels.compiled()
    assert k is not None
    for f in kernels.ENTRY_POINTS:
        assert getattr(kernels.PYTHON, f.__name__) is f
        d = getattr(k, f.__name__)
        assert isinstance(d, numba.core.registry.CPUDispatcher) and d.py_func is f and d.signatures
    for name in ("span", "span_jac", "solve_given_H", "curvature_given_H", "inextensible_given_H", "tension_largest"):
        assert getattr(catenary, name) is getattr(kernels, name)
        assert not isinstance(getattr(catenary, name), numba.core.registry.CPUDispatcher)


@pytest.mark.parametrize("var", ["CABLEBOT_NO_JIT", "NUMBA_DISABLE_JIT"])
def test_default_is_compiled_and_env_switch_falls_back(models, monkeypatch, var):
    assert ConsistentIPK(models["elastic"]).jit
    monkeypatch.setenv(var, "1")
    ipk = ConsistentIPK(models["elastic"])
    assert not ipk.jit and isinstance(ipk.H, list) and ipk._k is kernels.PYTHON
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
    # A result of the Python execution warm-starts the compiled one and vice versa.
    r0 = py.solve(path[0])
    assert_same(py.solve(path[3], warm=r0), jt.solve(path[3], warm=r0), "python warm -> jit")
    r1 = jt.solve(path[0])
    assert_same(py.solve(path[3], warm=r1), jt.solve(path[3], warm=r1), "jit warm -> python")
    # Far outside the workspace both executions give up the same way.
    far = np.array([200.0, -150.0, -80.0])
    a, b = py.solve(far), jt.solve(far)
    assert (a.status, a.converged) == (b.status, b.converged)


def test_catenary_kernels_match_python():
    """The scalar functions compiled by numba (as the entry points compile them in) against the same
    functions run by Python."""
    jit = numba.njit(fastmath=False)
    c_solve, c_curv, c_sym3 = jit(kernels.solve_given_H), jit(kernels.curvature_given_H), jit(kernels.solve_sym3)
    c_span_jac = jit(kernels.span_jac)
    rng = np.random.default_rng(7)
    for _ in range(300):
        H = float(rng.uniform(50.0, 5000.0))
        s, h = float(rng.uniform(1.0, 40.0)), float(rng.uniform(-5.0, 30.0))
        w, ie = float(rng.uniform(0.05, 3.0)), float(rng.choice([0.0, 1e-6, 1e-5]))
        V0, L0 = catenary.inextensible_given_H(H, s, h, w)
        L0 *= 1.0 + float(rng.uniform(-1e-3, 1e-3))
        assert _rel(catenary.span_jac(H, V0, L0, w, ie), c_span_jac(H, V0, L0, w, ie)) <= SAME
        for max_iter in (8, 1, 0):
            a = catenary.solve_given_H(H, s, h, w, ie, V0, L0, catenary.SPAN_RTOL, max_iter)
            b = c_solve(H, s, h, w, ie, V0, L0, catenary.SPAN_RTOL, max_iter)
            assert a[8] == b[8]
            assert _rel(a[:8], b[:8]) <= SAME and a[9] == b[9]
        st = catenary.solve_given_H(H, s, h, w, ie)
        args = (H, st[0], st[1], st[2], st[3], st[4], st[5], st[6], st[7], w, ie)
        assert _rel(catenary.curvature_given_H(*args), c_curv(*args)) <= SAME
        m = rng.normal(size=(3, 3))
        m = m @ m.T
        r = rng.normal(size=3)
        args = tuple(float(v) for v in (m[0, 0], m[0, 1], m[0, 2], m[1, 1], m[1, 2], m[2, 2], r[0], r[1], r[2]))
        ok, *lam = c_sym3(*args)
        assert ok and _rel(lam, solve_sym3(*args)) <= SAME
    assert not c_sym3(1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 2.0, 3.0)[0]
    assert solve_sym3(1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 2.0, 3.0) is None


# The child: the loop's steps along the first samples of the thesis trajectory at 1 kHz and a few
# cold solves, in a process whose JIT is off; it prints every figure (repr: exact round trip).
_CHILD = """
import json, math, sys
from controller.mechanics.ipk import ConsistentIPK
from controller.mechanics.model import RobotModel
from controller.offline.bench import _DEFAULT_EA_N, loop_ipk, loop_rounds, sample_path
from controller.loop.trajectories_data import THESIS_POSES_M
from protocol.robot import load_robot
assert "numba" not in sys.modules, "the JIT is off: numba must not be imported"
model = RobotModel.from_description(load_robot(None))
model = model.replace(EA=model.EA if math.isfinite(model.EA) else _DEFAULT_EA_N)  # (as the fixture's)
path = sample_path(THESIS_POSES_M, 0.5, 1e-3)
ipk = ConsistentIPK(model)
assert not ipk.jit
out = []
def dump(r):
    out.append({"L": r.lengths_m.tolist(), "T": r.tensions_N.tolist(), "H": r.H_N.tolist(), "V": r.V_N.tolist(),
                "x": r.allocation.x.tolist(), "it": r.iterations.tolist(), "status": r.status,
                "res": r.equilibrium_residual_N})
cap, tol, stol = loop_rounds()
r = ipk.solve(path[0])
dump(r)
for k in range(1, int(sys.argv[1])):
    r = loop_ipk(ipk, path[k], r, cap, tol, stol)
    dump(r)
for k in range(0, len(path), 4000):
    dump(ipk.solve(path[k]))
assert "numba" not in sys.modules
print(json.dumps(out))
"""


def _snapshot(r):
    """The compared figures of a result, copied."""
    return SimpleNamespace(lengths_m=r.lengths_m.copy(), tensions_N=r.tensions_N.copy(), H_N=r.H_N.copy(),
                           V_N=r.V_N.copy(), allocation=SimpleNamespace(x=np.array(r.allocation.x)),
                           iterations=r.iterations.copy(), status=r.status,
                           equilibrium_residual_N=r.equilibrium_residual_N)


@pytest.mark.parametrize("var", ["CABLEBOT_NO_JIT", "NUMBA_DISABLE_JIT"])
def test_a_process_with_the_jit_off_computes_what_the_compiled_loop_computes(models, path, var):
    steps = 600
    env = dict(os.environ, **{var: "1"})
    env["PYTHONPATH"] = os.pathsep.join(p for p in (os.getcwd(), env.get("PYTHONPATH", "")) if p)
    proc = subprocess.run([sys.executable, "-c", _CHILD, str(steps)], env=env, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr
    theirs = json.loads(proc.stdout)
    ipk = ConsistentIPK(models["elastic"])
    assert ipk.jit
    ours = []
    cap, tol, stol = loop_rounds()
    r = ipk.solve(path[0])
    ours.append(_snapshot(r))
    for k in range(1, steps):
        r = loop_ipk(ipk, path[k], r, cap, tol, stol)
        ours.append(_snapshot(r))  # (the loop's fused step reuses its two result buffers)
    ours += [ipk.solve(path[k]) for k in range(0, len(path), 4000)]
    assert len(ours) == len(theirs)
    for j, (a, b) in enumerate(zip(ours, theirs)):
        for f, key in (("lengths_m", "L"), ("tensions_N", "T"), ("H_N", "H"), ("V_N", "V")):
            assert _rel(getattr(a, f), b[key]) <= SAME, (j, f)
        assert _rel(a.allocation.x, b["x"]) <= SAME, (j, "x")
        assert a.iterations.tolist() == b["it"] and a.status == b["status"], j
        assert abs(a.equilibrium_residual_N - b["res"]) <= 1e-9, j


def test_fpk_residual_kernel_matches_python(models, path):
    """kernels.fpk_eval (the consistent FPK's residual and Jacobian) compiled against the same function
    run by Python on lists, at perturbed warm states with and without tensions; and the 2-norm kernel
    against math.hypot, with its inf/nan conventions."""
    from controller.mechanics.fpk import ConsistentFPK

    k = kernels.compiled()
    rng = np.random.default_rng(11)
    for kind, model in models.items():
        fpk = ConsistentFPK(model, jit=False)
        ipk = ConsistentIPK(model)
        AX, AY, AZ = (np.array([float(a[c]) for a in model.anchors]) for c in range(3))
        n, nu = model.n, 3 + 2 * model.n
        for j in range(0, len(path), 3000):
            r = ipk.solve(path[j])
            z = np.concatenate([path[j] + rng.normal(scale=1e-3, size=3), r.H_N * (1 + 1e-3 * rng.normal(size=n)),
                                r.V_N * (1 + 1e-3 * rng.normal(size=n))])
            L, T = r.lengths_m, r.tensions_tower_N + rng.normal(scale=2.0, size=n)
            for with_t in (False, True):
                rows = 3 + (3 if with_t else 2) * n
                wl, wf, wt = fpk._wts_T if with_t else fpk._wts_L
                for jac in (True, False):
                    args = (with_t, jac, model.w, fpk.inv_EA, wl, wf, wt, 1.0, -2.0, float(model.weight))
                    rc, Jc = np.zeros(rows), np.zeros(rows * nu)
                    rp, Jp = [0.0] * rows, [0.0] * (rows * nu)
                    a = kernels.fpk_eval(z.tolist(), L.tolist(), T.tolist(), *args[:2], AX.tolist(), AY.tolist(),
                                         AZ.tolist(), *args[2:], rp, Jp)
                    b = k.fpk_eval(z, L, T, *args[:2], AX, AY, AZ, *args[2:], rc, Jc)
                    # (the residuals are differences of ~10 m spans: compared at the rounding of their terms)
                    scale_r = 100.0 * max(wl, wf * float(model.weight))
                    assert a == b, (kind, j)
                    assert float(np.max(np.abs(np.subtract(rp, rc)))) <= SAME * scale_r, (kind, j)
                    assert float(np.max(np.abs(np.subtract(Jp, Jc)))) <= SAME * float(np.max(np.abs(Jc))), (kind, j)
                    assert abs(a - math.hypot(*rp)) <= 1e-13 * a
                    assert (np.array(Jp) != 0.0).any() == jac
    assert kernels.norm2([3.0, math.nan, math.inf]) == math.inf and math.isnan(kernels.norm2([1.0, math.nan]))
    assert kernels.norm2([0.0, 0.0]) == 0.0 and kernels.norm2([1e300, 1e300]) == math.hypot(1e300, 1e300)


def test_fpk_track_compiled_matches_python(models, path):
    """The loop's FPK step (ConsistentFPK.track, warm, with and without tensions) compiled and as
    plain Python (numpy + LAPACK, not the kernel) along the trajectory: the same statuses and
    iterations, z within FPK_RTOL."""
    from controller.mechanics.fpk import ConsistentFPK

    model = models["elastic"]
    ipk = ConsistentIPK(model)
    py, jt = ConsistentFPK(model, jit=False), ConsistentFPK(model, jit=True)
    assert jt.jit and not py.jit
    for with_t in (False, True):
        sp, sj = py.new_track(), jt.new_track()
        r = None
        for j in range(0, 1200, 3):
            r = ipk.solve(path[j], warm=r)
            T = r.tensions_tower_N if with_t else None
            py.track(r.lengths_m, T, sp)
            jt.track(r.lengths_m, T, sj)
            assert (sp.status, sp.iterations, sp.converged) == (sj.status, sj.iterations, sj.converged), j
            # (the weighted residual: spans weigh 1/sigma_L = 1e4/m, so 1e-9 is 1e-13 m of rounding)
            assert _rel(sp.z, sj.z) <= FPK_RTOL and abs(sp.residual - sj.residual) <= 1e-9, j


def test_estimator_kernels_match_python_and_numpy(models, path):
    """kernels.tension_consistency (the payload estimator's load-cell check) compiled against Python on
    lists: zero for the tensions the model gives at the pose, tens of N for one cell 30 N off; kernels.inv3 against numpy's inverse, and singular S refused."""
    k = kernels.compiled()
    model = models["elastic"]
    ipk = ConsistentIPK(model)
    AX, AY = (np.array([float(a[c]) for a in model.anchors]) for c in range(2))
    ie = catenary.inv_stiffness(model.EA)
    for j in range(0, len(path), 4000):
        r = ipk.solve(path[j])
        H, V, L, T = r.H_N, r.V_N, r.lengths_m, r.tensions_tower_N
        for Tm in (T, T + np.array([30.0, 0.0, 0.0, 0.0])):
            a = kernels.tension_consistency(H.tolist(), V.tolist(), L.tolist(), Tm.tolist(), AX.tolist(), AY.tolist(),
                                            float(path[j][0]), float(path[j][1]), model.w, ie)
            b = k.tension_consistency(H, V, L, Tm, AX, AY, float(path[j][0]), float(path[j][1]), model.w, ie)
            assert a[0] and b[0] and a[1] == b[1], j
            if Tm is T:
                assert abs(a[1]) < 1e-6, j
        assert abs(b[1]) > 1.0 and abs(a[1]) > 1.0  # one cell 30 N off shows
    rng = np.random.default_rng(3)
    for _ in range(50):
        m = rng.normal(size=(3, 3))
        S = m @ m.T + 1e-3 * np.eye(3)
        for f in (kernels.inv3, k.inv3):
            out = np.empty((3, 3))
            assert f(S, out)
            assert np.allclose(out, np.linalg.inv(S), rtol=1e-9, atol=1e-12)
    for f in (kernels.inv3, k.inv3):
        assert not f(np.ones((3, 3)), np.empty((3, 3)))
        assert not f(np.full((3, 3), np.nan), np.empty((3, 3)))


@pytest.mark.parametrize("nx", [6, 7])
def test_kalman_update_kernel_is_filterpys_update(nx):
    """kernels.kf_update_position, compiled and as plain Python, against filterpy's KalmanFilter.update
    (H = [I 0], then P symmetrised as the estimator does): x, P, y, S, SI, K and the NIS to rounding;
    a singular S changes nothing and returns nan."""
    from filterpy.kalman import KalmanFilter

    k = kernels.compiled()
    rng = np.random.default_rng(nx)
    for _ in range(20):
        m = rng.normal(size=(nx, nx))
        P0 = m @ m.T + 0.1 * np.eye(nx)
        x0 = rng.normal(size=(nx, 1))
        z = rng.normal(size=(3, 1))
        R = np.diag(rng.uniform(0.1, 1.0, size=3))
        H = np.zeros((3, nx))
        H[0, 0] = H[1, 1] = H[2, 2] = 1.0
        kf = KalmanFilter(dim_x=nx, dim_z=3)
        kf.x, kf.P = x0.copy(), P0.copy()
        kf.update(z, R, H)
        P_ref = 0.5 * (kf.P + kf.P.T)
        y = np.ravel(kf.y)
        nis_ref = float(y @ kf.SI @ y)
        for f in (kernels.kf_update_position, k.kf_update_position):
            x, P = x0.copy(), P0.copy()
            out = [np.zeros((3, 1)), np.zeros((3, 3)), np.zeros((3, 3)), np.zeros((nx, 3)), np.zeros((nx, nx))]
            nis = f(x, P, z, R, *out)
            assert np.allclose(x, kf.x, rtol=1e-12, atol=1e-13) and np.allclose(P, P_ref, rtol=1e-11, atol=1e-13)
            assert np.array_equal(P, P.T)
            for a, b in zip(out[:4], (kf.y, kf.S, kf.SI, kf.K)):
                assert np.allclose(a, b, rtol=1e-11, atol=1e-13)
            assert abs(nis - nis_ref) <= 1e-11 * (1.0 + nis_ref)
        # the validation gate's NIS of the same prior, without the update
        for f in (kernels.position_nis, k.position_nis):
            x, P = x0.copy(), P0.copy()
            nis = f(x, P, z, R, np.zeros((3, 3)), np.zeros((3, 3)))
            assert abs(nis - nis_ref) <= 1e-11 * (1.0 + nis_ref)
            assert np.array_equal(x, x0) and np.array_equal(P, P0)
    for f in (kernels.position_nis, k.position_nis):
        assert math.isnan(f(x0, np.ones((nx, nx)), z, np.zeros((3, 3)), np.zeros((3, 3)), np.zeros((3, 3))))
    x, P = x0.copy(), np.ones((nx, nx))
    assert math.isnan(k.kf_update_position(x, P, z, np.zeros((3, 3)), *[np.zeros(s) for s in
                                           ((3, 1), (3, 3), (3, 3), (nx, 3), (nx, nx))]))
    assert np.array_equal(x, x0) and np.array_equal(P, np.ones((nx, nx)))


def test_fpk_track_step_kernel_matches_python(models, path):
    """kernels.fpk_track_step (the warm Gauss-Newton step with tensions in one call) compiled against
    the same function run by Python: the same codes, the step and residuals to rounding; a step
    larger than ``big`` is refused (code 3)."""
    from controller.mechanics.fpk import ConsistentFPK

    k = kernels.compiled()
    model = models["elastic"]
    fpk = ConsistentFPK(model, jit=True)
    ipk = ConsistentIPK(model)
    rng = np.random.default_rng(5)
    n = model.n
    nu, rows = 3 + 2 * n, 3 + 3 * n
    wl, wf, wt = fpk._wts_T
    seen = set()
    for j in range(0, len(path), 2000):
        r = ipk.solve(path[j])
        for big, dp in ((0.01, 1e-3), (1e-6, 1e-3)):
            z = np.concatenate([path[j] + rng.normal(scale=dp, size=3), r.H_N, r.V_N])
            T = r.tensions_tower_N + rng.normal(scale=1.0, size=n)
            out = []
            for f in (kernels.fpk_track_step, k.fpk_track_step):
                zt, rl, Jl, N, g = np.zeros(nu), np.zeros(rows), np.zeros(rows * nu), np.zeros(nu * nu), np.zeros(nu)
                res = f(z, zt, r.lengths_m, T, fpk._AX, fpk._AY, fpk._AZ, model.w, fpk.inv_EA, wl, wf, wt,
                        *fpk._target, rl, Jl, N, g, big)
                out.append((res, zt, g))
            (ca, a0, a1), za, ga = out[0]
            (cb, b0, b1), zb, gb = out[1]
            assert ca == cb, j
            seen.add(ca)
            assert a0 == b0 and np.array_equal(ga, gb), j
            if ca == 0:
                assert np.array_equal(za, zb) and a1 == b1, j
    assert seen == {0, 3}


@pytest.mark.parametrize("nx", [6, 7])
def test_kalman_predict_kernel_is_filterpys_predict(nx):
    """kernels.kf_predict, compiled and as plain Python, against filterpy's KalmanFilter.predict, with
    and without a control input: x and P to rounding, in place."""
    from filterpy.kalman import KalmanFilter

    k = kernels.compiled()
    rng = np.random.default_rng(20 + nx)
    for with_u in (False, True):
        m = rng.normal(size=(nx, nx))
        P0, x0 = m @ m.T, rng.normal(size=(nx, 1))
        F = np.eye(nx) + 0.01 * rng.normal(size=(nx, nx))
        q = rng.normal(size=(nx, nx))
        Q = q @ q.T
        B = rng.normal(size=(nx, 1)) if with_u else np.zeros((nx, 1))
        kf = KalmanFilter(dim_x=nx, dim_z=3)
        kf.x, kf.P, kf.F, kf.Q = x0.copy(), P0.copy(), F, Q
        if with_u:
            kf.B = B
            kf.predict(u=np.ones((1, 1)))
        else:
            kf.predict()
        for f in (kernels.kf_predict, k.kf_predict):
            x, P = x0.copy(), P0.copy()
            f(F, B, np.ones((1, 1)), Q, x, P, np.zeros((nx, nx)), np.zeros(nx))
            assert np.allclose(x, kf.x, rtol=1e-12, atol=1e-13) and np.allclose(P, kf.P, rtol=1e-12, atol=1e-12)


def _bits(a) -> bytes:
    """The exact bytes of a kernel's output (arrays, floats, ints, bools, tuples of them)."""
    if isinstance(a, tuple):
        return b"|".join(_bits(v) for v in a)
    return np.ascontiguousarray(np.asarray(a, dtype=float)).tobytes()


@pytest.mark.parametrize("nx", [6, 7])
def test_kalman_and_inverse_kernels_give_the_same_bits_in_both_executions(nx):
    """kf_predict, kf_update_position, position_nis and inv3 are bit-identical compiled and as plain
    Python (the promise of kernels.py, which holds on any x86-64 numba targets: CI runs it with
    NUMBA_CPU_NAME=generic too): every output array and the NIS, over random well- and ill-scaled
    priors (the estimator's covariances span 1e-10 m^2 to 1e4 N^2)."""
    k = kernels.compiled()
    rng = np.random.default_rng(100 + nx)
    for trial in range(40):
        scale = np.diag(10.0 ** rng.uniform(-5, 2, size=nx))
        m = rng.normal(size=(nx, nx))
        P0 = scale @ (m @ m.T + 0.1 * np.eye(nx)) @ scale
        x0 = rng.normal(size=(nx, 1))
        z = rng.normal(size=(3, 1)) * 1e-3
        R = np.diag(10.0 ** rng.uniform(-8, -4, size=3))
        F = np.eye(nx) + 0.01 * rng.normal(size=(nx, nx))
        q = rng.normal(size=(nx, nx)) * 1e-3
        Q, B = q @ q.T, rng.normal(size=(nx, 1))
        outs = []
        for f in (kernels, k):
            x, P = x0.copy(), P0.copy()
            f.kf_predict(F, B, np.ones((1, 1)), Q, x, P, np.zeros((nx, nx)), np.zeros(nx))
            xp, Pp = x.copy(), P.copy()
            nis_gate = f.position_nis(x, P, z, R, np.zeros((3, 3)), np.zeros((3, 3)))
            buf = [np.zeros((3, 1)), np.zeros((3, 3)), np.zeros((3, 3)), np.zeros((nx, 3)), np.zeros((nx, nx))]
            nis = f.kf_update_position(x, P, z, R, *buf)
            inv = np.empty((3, 3))
            ok = f.inv3(P[:3, :3].copy(), inv)
            outs.append(_bits((xp, Pp, nis_gate, x, P, nis, *buf[:4], float(ok), inv)))
        assert outs[0] == outs[1], trial
