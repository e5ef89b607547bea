"""The static workspace on the remaining cables after a break (controller/mechanics/remaining.py).

Physics checked independently of the solver: the lengths it returns, put between the platform and each
remaining tower as catenaries by another solver (cable_shape.through_length: a Newton in H on the length),
pull on the platform with forces that balance its weight. And against issue 25's measurements on the
dynamic plant (every drive holding its length after the break).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import assume, example, given, settings, strategies as st

from controller.loop.trajectories_data import THESIS_POSES_M
from controller.mechanics.cable_shape import polyline, through_length
from controller.mechanics.catenary import inv_stiffness
from controller.mechanics.ipk import make_ipk
from controller.mechanics.model import RobotModel
from controller.mechanics.remaining import (HOLDABLE, IN_POND, NO_ALLOCATION, NOT_CONVERGED, OUTSIDE, OVERLOAD,
                                            SLACK,
                                            RemainingWorkspace)
from protocol.errors import InputError
from protocol.robot import load_robot

MODEL = RobotModel.from_description(load_robot(None))
EIGHT = RobotModel.from_description(load_robot(Path(__file__).resolve().parents[1] / "protocol" / "robots"
                                               / "eight_cables.toml"))
WS = {j: RemainingWorkspace(MODEL, j) for j in (None, 1, 2, 3, 4)}
MG = MODEL.mass * MODEL.g


def net_force_independent(model: RobotModel, r, lowest: list | None = None) -> np.ndarray:
    """The remaining cables' forces on the platform plus its weight (N, {A}), each cable re-solved from
    the result's unstretched length alone (through_length), not from the result's H and V. ``lowest``:
    each cable's lowest sampled point's z (polyline) is appended to it."""
    p = r.pose_m
    f = np.array([0.0, 0.0, -model.mass * model.g]) + np.array(model.external_force)
    for i, a in enumerate(model.anchors):
        if not math.isfinite(r.lengths_m[i]):
            continue
        c = through_length(p, a, float(r.lengths_m[i]), model.w, inv_stiffness(model.EA), H0=float(r.H_N[i]))
        assert c.ok, (i, c)
        u = (a[:2] - p[:2]) / np.linalg.norm(a[:2] - p[:2])
        f += np.array([c.H * u[0], c.H * u[1], c.V])
        # the tension at the tower agrees with the result's (the load cell's reading there)
        assert abs(c.tower_tension_N - r.tensions_tower_N[i]) < 1e-6 * r.tensions_tower_N[i]
        if lowest is not None:
            lowest.append(float(polyline(p, a, c, model.w, inv_stiffness(model.EA), n=200)[:, 2].min()))
    return f


pond = st.tuples(st.floats(-40.45, 40.45), st.floats(-25.0, 25.0), st.floats(0.0, 5.0))


@settings(max_examples=60, deadline=None)
@given(pond, st.sampled_from([1, 2, 3, 4]))
@example((-26.3125, 0.0, 0.0), 3)   # the platform at the surface, a remaining cable dipping 15 um below it (CI found it)
def test_three_cable_equilibrium_balances_the_weight(p, j):
    """Wherever the 3-cable equilibrium exists, the lengths found hold the platform: the net force is
    under 1e-6 of m g, and a pose called holdable has every remaining tension inside the band."""
    r = WS[j].hold(p)
    assume(r.status != OUTSIDE)
    if not r.converged and r.status == OVERLOAD:
        # certain before the equilibrium: a horizontal tension already above the band on the way to it
        assert r.extra["H_lower_bound_N"] > r.band_N[1] and not r.holdable
        return
    if not r.converged:
        # only where a cable would need kilometres of rope (a float of lambda moves its V by more than 1e-8
        # m g), which then hangs into the pond
        assert r.status in (IN_POND, NOT_CONVERGED) and not r.holdable
        assert r.extra["length_to_chord"] > 10.0, r.detail
        assert (r.status == IN_POND) == (r.extra["lowest_cable_z_m"] < 0.0)
        return
    assert r.converged, r.status
    assert r.iterations <= (12 if r.holdable else WS[j].max_iter)
    assert r.equilibrium_residual_N < 1e-6 * MG and r.span_residual_m < 1e-10 * np.nanmax(r.lengths_m)
    lowest: list = []
    assert np.linalg.norm(net_force_independent(MODEL, r, lowest)) < 1e-6 * MG
    # the lowest point of each cable, sampled on the independently solved curve, against the result's
    assert min(lowest) >= r.extra["lowest_cable_z_m"] - 1e-6
    assert (r.status == IN_POND) == (r.extra["lowest_cable_z_m"] < 0.0)
    assert math.isnan(r.tensions_N[j - 1]) and math.isnan(r.lengths_m[j - 1])
    T = np.delete(r.tensions_N, j - 1)
    assert np.all(T > 0.0)
    lo, hi = r.band_N
    # (the pond criterion on the result's own lowest point, which the sampled curve bounds above: the
    # samples miss a dip of micrometres next to a platform at the surface, not one of centimetres)
    assert r.holdable == (bool(np.all((T >= lo) & (T <= hi))) and r.extra["lowest_cable_z_m"] >= 0.0)
    if r.extra["lowest_cable_z_m"] < -0.01:
        assert min(lowest) < 0.0
    assert r.band_distance_N == pytest.approx(min(np.min(T - lo), np.min(hi - T)), abs=1e-6)


@settings(max_examples=30, deadline=None)
@given(pond, st.sampled_from([1, 2, 3, 4]))
def test_outside_the_remaining_triangle_nothing_holds(p, j):
    """Seen from above, three pulling cables can only balance each other inside their towers' triangle:
    outside it no pose is holdable, at any height."""
    r = WS[j].hold(p)
    others = [a for i, a in enumerate(MODEL.anchors[:, :2]) if i != j - 1]

    def cross(u, v):
        return u[0] * v[1] - u[1] * v[0]

    # on the same side of every edge as the third tower
    inside = all(cross(others[(k + 1) % 3] - others[k], np.asarray(p[:2]) - others[k]) * cross(
        others[(k + 1) % 3] - others[k], others[(k + 2) % 3] - others[k]) > 1e-6 for k in range(3))
    if not inside:
        assert not r.holdable and r.status == OUTSIDE


def test_centre_of_the_pond_on_three_cables():
    """(0, 0, 1): both diagonals of the pond pass through its centre, so whichever cable breaks, the centre
    lies on the edge of the remaining triangle, where the cable across from that edge would need H = 0:
    not holdable. On the dynamic plant (issue 25, docs/cable-break.md) the platform moved 2 m into the
    triangle and stayed up (z 0.86 m after 20 s, at (1.13, 1.68, 0.95) m after 60 s for cable 1). There
    the 3-cable equilibrium exists with cable 3, across the diagonal, nearly slack: below Tmin and
    hanging below the pond surface (the plant has no pond: its rope can hang there); not to be held on
    purpose. 5 m in along the diagonal's normal it is holdable."""
    assert WS[None].hold((0.0, 0.0, 1.0)).holdable
    for j in (1, 2, 3, 4):
        r = WS[j].hold((0.0, 0.0, 1.0))
        assert not r.holdable and r.status == OUTSIDE, (j, r.status)
    end = WS[1].hold((1.13, 1.68, 0.95))
    assert end.converged and end.status in (SLACK, IN_POND)
    assert np.nanargmin(end.tensions_N) == 2 and 0.0 < end.tensions_N[2] < MODEL.Tmin
    # the two cables along the diagonal carry the platform: tensions of the 4-cable robot's order
    assert 15e3 < end.tensions_N[1] < 25e3 and 15e3 < end.tensions_N[3] < 25e3
    assert WS[1].hold((5.0, 5.0, 1.0)).holdable
    assert WS[3].hold((-5.0, -5.0, 1.0)).holdable


# Issue 25's table (dynamic plant, every drive holding its length after the break): where the platform
# reached the pond (z < 0 or its bottom) and where it stayed up, at rest.
FELL = [((-3.0, -4.0, 1.0), 1), ((20.0, 10.0, 2.0), 3), ((-30.0, -18.0, 1.0), 1), ((35.0, 20.0, 1.0), 3)]
STAYED = [((-3.0, -4.0, 1.0), 3), ((20.0, 10.0, 2.0), 1), ((-30.0, -18.0, 1.0), 3), ((35.0, 20.0, 1.0), 1)]


@pytest.mark.parametrize("pose,j", FELL)
def test_the_issues_falls_are_outside_the_remaining_workspace(pose, j):
    r = WS[j].hold(pose)
    assert not r.holdable and r.status == OUTSIDE


@pytest.mark.parametrize("pose,j", STAYED)
def test_where_the_issues_platform_stayed_up_it_can_be_held(pose, j):
    r = WS[j].hold(pose)
    assert r.holdable, r.detail
    assert np.linalg.norm(net_force_independent(MODEL, r)) < 1e-6 * MG


def test_no_break_the_thesis_path_is_in_the_four_cable_workspace():
    """With no cable broken it is the consistent IPK of the 4-cable robot with the band as its bounds:
    every pose of the thesis path is holdable, with the IPK's own tensions (no bound active there)."""
    ipk = make_ipk(MODEL)
    for p in THESIS_POSES_M:
        r = WS[None].hold(p)
        assert r.holdable, (p, r.status, r.detail)
        assert r.band_distance_N > 0.0
        np.testing.assert_allclose(r.tensions_N, ipk.solve(p).tensions_N, rtol=1e-9)
        assert np.linalg.norm(net_force_independent(MODEL, r)) < 1e-6 * MG


def test_eight_cables_after_a_break_still_hold_the_thesis_path():
    """The 8-cable robot keeps seven, still redundant: the thesis path stays holdable (QP allocation
    over the seven), the broken cable carries nothing."""
    for j in (1, 6):
        ws = RemainingWorkspace(EIGHT, j)
        # a sweep corner after a break (the IPK finds no allocation; the SLSQP second opinion runs on 7)
        corner = ws.hold((36.0, 22.0, 1.0))
        assert corner.status in (HOLDABLE, NO_ALLOCATION) and corner.iterations > 0
        if corner.holdable:
            assert np.linalg.norm(net_force_independent(EIGHT, corner)) < 1e-6 * EIGHT.mass * EIGHT.g
        for p in THESIS_POSES_M[::4]:
            r = ws.hold(p)
            assert r.holdable, (j, p, r.status, r.detail)
            assert math.isnan(r.tensions_N[j - 1]) and np.sum(np.isfinite(r.tensions_N)) == 7
            assert np.linalg.norm(net_force_independent(EIGHT, r)) < 1e-6 * EIGHT.mass * EIGHT.g


def test_the_margin_shrinks_the_workspace():
    """Walking from the centre into cable 1's remaining triangle (towards tower 3), the slack cable 3
    tightens: the first holdable pose comes later with a 10 % margin than with none, and between them
    cable 3's tension lies between Tmin and 1.1 Tmin."""
    u = (MODEL.anchors[2, :2] - MODEL.anchors[0, :2]) / np.linalg.norm(MODEL.anchors[2, :2] - MODEL.anchors[0, :2])
    ws0 = RemainingWorkspace(MODEL, 1, margin=0.0)
    first = {}
    for name, ws in (("none", ws0), ("10 %", WS[1])):
        for d in np.arange(0.25, 15.0, 0.25):
            if ws.hold((d * u[0], d * u[1], 1.0)).holdable:
                first[name] = d
                break
    assert first["none"] < first["10 %"]
    mid = ws0.hold((first["none"] * u[0], first["none"] * u[1], 1.0))
    assert MODEL.Tmin <= mid.tensions_N[2] < 1.1 * MODEL.Tmin


def test_a_heavier_platform_needs_more_tension():
    light = WS[1].hold((10.0, 10.0, 1.0))
    heavy = RemainingWorkspace(MODEL, 1, mass_kg=MODEL.mass + 100.0).hold((10.0, 10.0, 1.0))
    assert light.converged and heavy.converged
    assert np.all(np.delete(heavy.tensions_N - light.tensions_N, 0) > 0.0)
    assert heavy.V_N[1:].sum() - light.V_N[1:].sum() == pytest.approx(100.0 * MODEL.g, rel=1e-6)


@pytest.mark.parametrize("kwargs,msg", [({"broken_cable": 5}, "cables 1..4"), ({"broken_cable": 0}, "cables 1..4"),
                                        ({"broken_cable": 1, "margin": 1.0}, "margin"),
                                        ({"broken_cable": 1, "mass_kg": -1.0}, "mass")])
def test_bad_arguments_are_input_errors(kwargs, msg):
    with pytest.raises(InputError, match=msg):
        RemainingWorkspace(MODEL, **kwargs)


def test_eight_cables_sweep_corner_is_holdable_within_the_band():
    """The 8-cable robot, no cable broken, at the sweep's corner (-36, -22, 1): the plant's independent
    solver (SLSQP on the same catenaries, winch_emulator.plant.rest_solution) finds tensions inside the
    10 % band, so the pose is holdable. The IPK with the band as its bounds reports it infeasible (its SQP
    where many lower bounds are active); the second opinion (SLSQP in remaining.py) finds the same tensions."""
    from winch_emulator.plant import Plant

    lo, hi = RemainingWorkspace(EIGHT, None).band
    robot = load_robot(Path(__file__).resolve().parents[1] / "protocol" / "robots" / "eight_cables.toml",
                       overrides=[f"tension.min_N={lo}", f"tension.max_N={hi}"])
    rest = Plant(robot).rest_solution((-36.0, -22.0, 1.0))
    T = np.maximum(rest.tensions_tower_N, rest.tensions_effector_N)
    assert np.all(T >= lo * (1 - 1e-6)) and np.all(T <= hi) and rest.equilibrium_residual_N < 1e-6 * MG
    r = RemainingWorkspace(EIGHT, None).hold((-36.0, -22.0, 1.0))
    assert r.holdable and "SLSQP after the IPK" in r.detail
    np.testing.assert_allclose(r.tensions_N, T, rtol=1e-5)
    assert np.linalg.norm(net_force_independent(EIGHT, r)) < 1e-6 * EIGHT.mass * EIGHT.g
