"""The catenary spans: analytic derivatives, closed form, elastic solve, limits."""

import math

import pytest

from controller.mechanics.catenary import (curvature_given_H, inextensible_given_H, solve_given_H, span, span_jac,
                                           tension_effector, tension_tower)

W = 24.224  # N/m, the thesis cable
S, HGT = math.hypot(46.55, 31.1), 7.6  # nominal pose, any cable


@pytest.mark.parametrize("inv_EA", [0.0, 1 / 2e7])
@pytest.mark.parametrize("H,V,L", [(9700.0, 634.0, 56.5), (3000.0, -800.0, 81.0), (12000.0, 1900.0, 15.0)])
def test_span_jacobian_matches_finite_differences(H, V, L, inv_EA):
    J = span_jac(H, V, L, W, inv_EA)
    assert J[:2] == pytest.approx(span(H, V, L, W, inv_EA), rel=1e-14)
    for k, (e, idx) in enumerate([((1e-3, 0, 0), 2), ((0, 1e-3, 0), 3), ((0, 0, 1e-6), 4)]):
        p = span(H + e[0], V + e[1], L + e[2], W, inv_EA)
        m = span(H - e[0], V - e[1], L - e[2], W, inv_EA)
        d = 2 * sum(e)
        assert (p[0] - m[0]) / d == pytest.approx(J[idx], rel=1e-5, abs=1e-10)
        assert (p[1] - m[1]) / d == pytest.approx(J[idx + 3], rel=1e-5, abs=1e-10)


def test_closed_form_nominal_matches_reference_and_spans():
    V, L = inextensible_given_H(9700.555, S, HGT, W)
    assert L == pytest.approx(56.54184, abs=1e-5)
    assert V == pytest.approx(634.2, abs=0.05)
    s, h = span(9700.555, V, L, W, 0.0)
    assert (s, h) == pytest.approx((S, HGT), abs=1e-10)
    # Inextensible catenary: tower minus end-effector tension is w h.
    assert tension_tower(9700.555, V, L, W) - tension_effector(9700.555, V) == pytest.approx(W * HGT, rel=1e-9)


def test_elastic_solve_meets_the_span_and_stretches():
    inv = 1 / 2e7
    V, L, *_ , it, res = solve_given_H(9700.0, S, HGT, W, inv, max_iter=8)
    assert res < 1e-10 and it <= 4
    Vi, Li = inextensible_given_H(9700.0, S, HGT, W)
    # Shorter unstretched length by about T L / EA (~27 mm here).
    assert Li - L == pytest.approx(9720.0 * 56.5 * inv, rel=0.02)


def test_sensitivities_match_resolve():
    V, L, k, mL, i11, i12, i21, i22, _, _ = solve_given_H(9700.0, S, HGT, W, 0.0)
    V2, L2 = inextensible_given_H(9701.0, S, HGT, W)
    assert (V2 - V) == pytest.approx(k, rel=1e-3)
    assert (L2 - L) == pytest.approx(mL, rel=1e-3)
    V3, L3 = inextensible_given_H(9700.0, S + 1e-4, HGT, W)
    assert (V3 - V) / 1e-4 == pytest.approx(i11, rel=1e-3)
    assert (L3 - L) / 1e-4 == pytest.approx(i21, rel=1e-3)


def test_weightless_limit_is_the_straight_line():
    w = W * 1e-7
    V, L = inextensible_given_H(9700.0, S, HGT, w)
    assert L == pytest.approx(math.hypot(S, HGT), abs=1e-9)
    assert V == pytest.approx(9700.0 * HGT / S, rel=1e-7)
    s, h = span(9700.0, V, L, w, 0.0)
    assert (s, h) == pytest.approx((S, HGT), abs=1e-9)


@pytest.mark.parametrize("inv_EA", [0.0, 1 / 2e7])
@pytest.mark.parametrize("H,s,h", [(9700.0, S, HGT), (3000.0, 80.0, 6.0), (800.0, 86.0, 7.0), (12000.0, 15.0, 2.0)])
def test_curvature_matches_finite_differences_of_the_sensitivities(H, s, h, inv_EA):
    """d2V/dH2 and d2L/dH2 at fixed (s, h) (the IPK's Hessian term) against central differences of
    the analytic first derivatives, including a slack cable (H = 800 N over 86 m)."""
    def sens(Hx):
        r = solve_given_H(Hx, s, h, W, inv_EA, max_iter=30, rtol=1e-15)
        return r

    V, L, k, mL, i11, i12, i21, i22, _, _ = sens(H)
    d2V, d2L = curvature_given_H(H, V, L, k, mL, i11, i12, i21, i22, W, inv_EA)
    e = 1e-4 * H
    fd_V = (sens(H + e)[2] - sens(H - e)[2]) / (2 * e)
    fd_L = (sens(H + e)[3] - sens(H - e)[3]) / (2 * e)
    assert d2V == pytest.approx(fd_V, rel=1e-6)
    assert d2L == pytest.approx(fd_L, rel=1e-6)


@pytest.mark.parametrize("H,s,h,dV,dL", [(9700.0, S, HGT, 3.0, 1e-4), (3000.0, 80.0, 6.0, -20.0, -2e-3),
                                           (800.0, 86.0, 7.0, 50.0, 1e-2), (12000.0, 15.0, 2.0, 0.5, 1e-6)])
def test_the_loops_one_newton_step_from_off_the_curve_converges_quadratically(H, s, h, dV, dL):
    """solve_given_H with max_iter=1 (the loop's one step per cable per cycle) from a start off the
    curve, including a slack cable: one iteration, the span residual about squared."""
    ie = 1 / 2e7
    V0, L0, *_ = solve_given_H(H, s, h, W, ie)
    ss, hh = span(H, V0 + dV, L0 + dL, W, ie)
    before = math.hypot(ss - s, hh - h)
    got = solve_given_H(H, s, h, W, ie, V0 + dV, L0 + dL, max_iter=1)
    assert got[8] == 1
    assert got[9] <= max(1e-2 * before, 1e-12)
