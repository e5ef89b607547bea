"""Online rope identification (controller/loop/rope_identification.py): the reduced rows' derivatives,
the encoder reference's per-cable length, and lockstep runs on the embedded rig (dynamic plant, the
thesis path at 100 Hz), asserted on recorded cycles (cycles.csv), never on wall-clock time."""

import csv
import math
from pathlib import Path

import numpy as np
import pytest

from controller.commands.run import run_embedded
from controller.loop.rope_identification import NROWS, reduced_rows, reference_length
from controller.loop.runner import RunOptions
from controller.mechanics.ipk import make_ipk
from controller.mechanics.kernels import span_jac
from controller.mechanics.model import RobotModel
from protocol.robot import load_robot

ROBOT = load_robot()
MISMATCH = ["cable.axial_stiffness_N=1.6e7", "cable.density_kg_m3=8646"]  # EA -20 %, density +10 %


def _model_case():
    m = RobotModel.from_description(ROBOT)
    res = make_ipk(m).solve(np.array([5.0, -3.0, 1.5]))
    return m, res


def _spans(m, p, L, w, ie, H0, V0):
    """(H, V) of each cable through p with length L (Newton on the span equations)."""
    H, V = np.array(H0, dtype=float), np.array(V0, dtype=float)
    for i, (ax, ay, az) in enumerate(m.anchors):
        s, h = math.hypot(ax - p[0], ay - p[1]), az - p[2]
        for _ in range(30):
            ss, hh, sH, sV, _sL, hH, hV, _hL = span_jac(H[i], V[i], L[i], w, ie)
            det = sH * hV - sV * hH
            es, eh = ss - s, hh - h
            H[i] -= (hV * es - sV * eh) / det
            V[i] -= (-hH * es + sH * eh) / det
    return H, V


@pytest.mark.parametrize("nn", [4, 3])  # projected off the pose and the mass, or the pose alone (mass known)
def test_the_reduced_rows_are_the_projected_derivatives_of_the_rows(nn):
    m, res = _model_case()
    p = np.array(res.pose_m)
    AX, AY, AZ = (m.anchors[:, k].copy() for k in range(3))
    w_m, ie_m = m.w, 1.0 / m.EA
    T = np.array(res.tensions_tower_N) + [3.0, -5.0, 2.0, 7.0]
    mass = m.mass + 3.0
    D = np.array([[0.004, 0.01], [0.003, -0.01], [0.002, 0.005], [0.001, 0.0]])
    L = np.array(res.lengths_m)

    def rows(p, c, om, mass):
        Lx = L + D @ np.array([c - 1.0, om - 1.0])
        H, V = _spans(m, p, Lx, w_m * om, ie_m * c, res.H_N, res.V_N)
        r, f = np.zeros(7), np.zeros(3)
        for i in range(4):
            dx, dy = AX[i] - p[0], AY[i] - p[1]
            s = math.hypot(dx, dy)
            r[i] = (math.hypot(H[i], V[i] + w_m * om * Lx[i]) - T[i]) / 20.0
            f += [H[i] * dx / s, H[i] * dy / s, V[i]]
        r[4:] = (f - mass * np.array([0.0, 0.0, 9.81])) / 20.0
        return r

    c, om = 1.1, 1.05
    Lk = L + D @ np.array([c - 1.0, om - 1.0])
    H, V = _spans(m, p, Lk, w_m * om, ie_m * c, res.H_N, res.V_N)
    A, B, r, N = np.zeros((NROWS, 4)), np.zeros((NROWS, 2)), np.zeros(NROWS), np.zeros((4, 4))
    # (the FPK's end forces are a least-squares fit: start them off the spans; the kernel steps back)
    chi, b00, b01, b11, g0, g1 = reduced_rows(p[0], p[1], p[2], H + 5.0, V - 3.0, Lk, T, AX, AY, AZ, w_m * om,
                                              ie_m * c, w_m, ie_m, D, mass, 0.0, 0.0, 9.81, 0.0, 0.0, 0.0, 20.0,
                                              20.0, 100.0, A, B, r, N, c, om, nn)
    e = 1e-6
    An = np.zeros((7, 4))
    for k in range(3):
        dp = np.zeros(3)
        dp[k] = e
        An[:, k] = (rows(p + dp, c, om, mass) - rows(p - dp, c, om, mass)) / (2 * e)
    An[:, 3] = (rows(p, c, om, mass + 100 * e) - rows(p, c, om, mass - 100 * e)) / (2 * e)
    Bn = np.column_stack([(rows(p, c + e, om, mass) - rows(p, c - e, om, mass)) / (2 * e),
                          (rows(p, c, om + e, mass) - rows(p, c, om - e, mass)) / (2 * e)])
    An = An[:, :nn]
    P = np.eye(7) - An @ np.linalg.solve(An.T @ An, An.T)
    r0 = rows(p, c, om, mass)
    assert np.abs(P @ Bn - B).max() < 1e-4 * np.abs(B).max()
    # (the kernel's one Newton step from the offset end forces leaves ~0.02 N in the vertical balance,
    # which the mass column takes up when it is projected off; from the exact forces both agree to 1e-4)
    tol = 1e-4 if nn == 4 else 5e-4
    assert np.abs(P @ r0 - r).max() < tol * max(1.0, np.abs(r).max())
    assert chi == pytest.approx(float((P @ r0) @ (P @ r0)), rel=tol)
    Bp = P @ Bn
    y = Bp @ np.array([c, om]) - P @ r0
    assert [b00, b01, b11] == pytest.approx([Bp[:, 0] @ Bp[:, 0], Bp[:, 0] @ Bp[:, 1], Bp[:, 1] @ Bp[:, 1]], rel=1e-3)
    assert [g0, g1] == pytest.approx([Bp[:, 0] @ y, Bp[:, 1] @ y], rel=1e-3)
    # the compiled kernel (numba, unless the JIT is off) agrees with the plain Python one
    from controller.loop.rope_identification import _kernel

    k = _kernel()
    if k is not None:
        out = k(p[0], p[1], p[2], H + 5.0, V - 3.0, Lk, T, AX, AY, AZ, w_m * om, ie_m * c, w_m, ie_m, D, mass, 0.0,
                0.0, 9.81, 0.0, 0.0, 0.0, 20.0, 20.0, 100.0, A, B, r, N, c, om, nn)
        assert list(out) == pytest.approx([chi, b00, b01, b11, g0, g1], rel=1e-9)


def test_the_reference_length_is_the_ipk_length_for_its_tower_tension():
    m, res = _model_case()
    p = res.pose_m
    for i, (ax, ay, az) in enumerate(m.anchors):
        s, h = math.hypot(ax - p[0], ay - p[1]), az - p[2]
        L = reference_length(s, h, float(res.tensions_tower_N[i]), m.w, 1.0 / m.EA, 0.9 * float(res.H_N[i]))
        assert L == pytest.approx(float(res.lengths_m[i]), abs=1e-8)


# ---- lockstep on the embedded rig: the dynamic plant, the thesis path's first 22 s at 100 Hz -----------

def _dyn(tmp_path, run_id, plant_robot=None, hooks=None, duration=22.0, robot=ROBOT, **kw):
    base = dict(rate_hz=100.0, duration_s=duration, paced=False, realtime=False, log_dir=str(tmp_path),
                run_id=run_id, feedforward=True, mass_estimation=True,
                post_fault_limit_s=1.0)  # (what the platform does after a fault: tests/test_post_fault.py)
    base.update(kw)
    summary, _ = run_embedded(robot, RunOptions(**base), rig_hooks=hooks, plant="dynamic", plant_robot=plant_robot)
    with open(Path(summary["run_dir"]) / "cycles.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["phase"] == "1"]
    return summary, rows


def _col(rows, name):
    return np.array([float(r[name]) if r[name] != "" else np.nan for r in rows])


@pytest.mark.slow
def test_a_softer_heavier_rope_than_the_model_is_identified_and_tracked_closer(tmp_path):
    plant = ROBOT.with_overrides(MISMATCH)
    off, rows_off = _dyn(tmp_path, "off", plant_robot=plant)
    on, rows_on = _dyn(tmp_path, "on", plant_robot=plant, rope_identification=True)
    assert off["stop_reason"] == on["stop_reason"] == "finished"
    assert off["rope_identification"] is None and on["rope_identification"] is not None
    w = _col(rows_on, "rope_weight_scale")
    ea = _col(rows_on, "ea_scale")
    # the rope's weight per metre: identified within 0.03 of the plant's 1.10, never outside its bounds
    assert abs(w[-1] - 1.10) < 0.03 and on["rope_identification"]["rope_weight_scale"] == pytest.approx(w[-1])
    assert np.all((w >= 0.7) & (w <= 1.5)) and np.all((ea >= 0.5) & (ea <= 2.0))
    assert np.allclose(_col(rows_off, "rope_weight_scale"), 1.0)
    # moving at most at its rate limit (0.02 per second, description)
    assert np.nanmax(np.abs(np.diff(w))) <= 0.02 * 0.01 + 1e-12
    t = _col(rows_on, "t_s") - _col(rows_on, "t_s")[0]
    late = t >= 15.0
    tr_on, tr_off = _col(rows_on, "tracking_error_mm"), _col(rows_off, "tracking_error_mm")
    # the lengths the identified rope needs: the error the model's rope leaves is about halved
    assert np.nanmax(tr_on) < 0.7 * np.nanmax(tr_off)
    assert np.nanmean(tr_on[late]) < 0.6 * np.nanmean(tr_off[late])
    # what the estimate of the mass had absorbed of the heavier rope is given back
    m_on, m_off = _col(rows_on, "mass_est_kg"), _col(rows_off, "mass_est_kg")
    assert abs(np.nanmean(m_on[late]) - ROBOT.mass) < 0.5 * abs(np.nanmean(m_off[late]) - ROBOT.mass)


@pytest.mark.slow
def test_the_calibration_with_the_known_mass_identifies_both_scales_at_rest_and_tracks_within_5_mm(tmp_path):
    from controller.loop.rope_identification import RopeIdParams

    cal_s = RopeIdParams().pretension_s
    plant = ROBOT.with_overrides(MISMATCH)
    on, rows = _dyn(tmp_path, "calm", plant_robot=plant, duration=22.0 + cal_s, rope_identification=True,
                    rope_calibration=True)
    assert on["stop_reason"] == "finished"
    t = _col(rows, "t_s") - _col(rows, "t_s")[0]
    ea, w = _col(rows, "ea_scale"), _col(rows, "rope_weight_scale")
    # the platform carries the description's mass at start-up (calibration_mass_kg's default): at rest
    # the weighed mass shows the heavier rope, the pretension the softer one; both are applied before
    # the path starts and kept for the run
    assert on["rope_identification"]["calibrated"]
    at_start = np.searchsorted(t, cal_s)
    assert abs(ea[at_start] - 0.8) < 0.04 and abs(w[at_start] - 1.10) < 0.015
    assert ea[-1] == ea[at_start] and w[-1] == w[at_start]
    assert np.nanmax(np.abs(np.diff(w))) <= 0.02 * 0.01 + 1e-12  # at the weight's rate limit
    # at rest the held mass is what the readings weigh with the applied rope: the platform stays put
    tr = _col(rows, "tracking_error_mm")
    assert np.nanmax(tr[t < cal_s]) < 3.0
    # the mismatch figure, calibration and path alike (4.6 / 16.5 mm with the mass unknown)
    assert math.sqrt(np.nanmean(tr * tr)) <= 2.0 and np.nanmax(tr) <= 5.0
    m = _col(rows, "mass_est_kg")
    assert abs(np.nanmean(m[t > cal_s + 5.0]) - ROBOT.mass) < 5.0


@pytest.mark.slow
def test_the_pretension_calibration_with_the_mass_unknown_takes_the_weight_from_the_path(tmp_path):
    from controller.loop.rope_identification import RopeIdParams

    cal_s = RopeIdParams().pretension_s
    plant = ROBOT.with_overrides(MISMATCH)
    robot = ROBOT.with_overrides(["rope_identification.calibration_mass_kg=0"])
    on, rows = _dyn(tmp_path, "cal", plant_robot=plant, duration=22.0 + cal_s, rope_identification=True,
                    rope_calibration=True, robot=robot)
    assert on["stop_reason"] == "finished" and not on["rope_identification"]["calibrated"]
    t = _col(rows, "t_s") - _col(rows, "t_s")[0]
    ea, w = _col(rows, "ea_scale"), _col(rows, "rope_weight_scale")
    # at rest, during the calibration, nothing is applied (its rows are linearised at the model's rope)
    assert np.allclose(ea[t < cal_s], 1.0) and np.allclose(w[t < cal_s], 1.0)
    # the compliance, from the calibration's combination given the weight the path shows (EA -20 %)
    assert abs(ea[-1] - 0.8) < 0.06 and abs(w[-1] - 1.10) < 0.03
    tr = _col(rows, "tracking_error_mm")
    late = t >= cal_s + 15.0
    # without the calibration the EA is held at 1: 12-18 mm there (the module docstring)
    assert np.nanmean(tr[late]) < 8.0


@pytest.mark.slow
def test_with_no_mismatch_the_scales_stay_near_1_and_the_path_is_tracked_as_without(tmp_path):
    on, rows = _dyn(tmp_path, "same", rope_identification=True)
    assert on["stop_reason"] == "finished"
    rid = on["rope_identification"]
    assert rid["cycles_used"] > 1000 and abs(rid["target_rope_weight_scale"] - 1.0) < 0.03
    assert np.nanmax(np.abs(_col(rows, "rope_weight_scale") - 1.0)) < 0.03
    assert np.nanmax(np.abs(_col(rows, "ea_scale") - 1.0)) < 0.05
    tr = _col(rows, "tracking_error_mm")
    assert math.sqrt(np.nanmean(tr * tr)) <= 1.0 and np.nanmax(tr) <= 3.0


@pytest.mark.slow
def test_with_no_mismatch_the_calibration_with_the_known_mass_keeps_the_rope_and_the_tracking(tmp_path):
    from controller.loop.rope_identification import RopeIdParams

    cal_s = RopeIdParams().pretension_s
    on, rows = _dyn(tmp_path, "calsame", duration=22.0 + cal_s, rope_identification=True, rope_calibration=True)
    assert on["stop_reason"] == "finished"
    w, ea = _col(rows, "rope_weight_scale"), _col(rows, "ea_scale")
    # (while the pretension rises the targets rest on a few seconds' rows: 0.99-1.016 and 0.967-1.046
    # measured, the platform held within 1.1 mm meanwhile; then 0.999 and 0.979 for the run)
    assert np.nanmax(np.abs(w - 1.0)) < 0.025 and np.nanmax(np.abs(ea - 1.0)) < 0.07
    assert abs(w[-1] - 1.0) < 0.01 and abs(ea[-1] - 1.0) < 0.04
    tr = _col(rows, "tracking_error_mm")
    assert math.sqrt(np.nanmean(tr * tr)) <= 1.0 and np.nanmax(tr) <= 3.0
    m = _col(rows, "mass_est_kg")
    t = _col(rows, "t_s") - _col(rows, "t_s")[0]
    path = t > cal_s
    assert abs(np.nanmean(m[path]) - ROBOT.mass) < 1.5 and np.nanmax(np.abs(m[path] - ROBOT.mass)) < 6.0


def test_one_load_cell_20_percent_high_holds_the_identified_rope(tmp_path):
    def bad_cell(rig, adapter, ctl):
        rig.load_cells[1].gain = 1.2  # drive 2's load cell reads 20 % high from the start

    on, rows = _dyn(tmp_path, "bad", hooks=bad_cell, duration=8.0, rope_identification=True)
    assert on["stop_reason"] == "fault"
    assert on["faults"][0]["kind"] == "estimator"  # the safety supervision stops the run, as before
    rid = on["rope_identification"]
    assert rid["held"] and rid["cycles_used"] == 0
    assert np.allclose(_col(rows, "ea_scale"), 1.0) and np.allclose(_col(rows, "rope_weight_scale"), 1.0)


@pytest.mark.parametrize("argv, says", [
    (["--rope-identification", "on", "--mass-estimation", "off"], "--rope-identification on: needs --mass-estimation on"),
    (["--rope-identification", "on", "--set", "cable.axial_stiffness_N=inf"], "cable.axial_stiffness_N is inf"),
    (["--set", "rope_identification.rate_per_s=0"], "rope_identification.rate_per_s: must be > 0"),
    (["--set", "rope_identification.colour=red"], "rope_identification.colour: unknown key"),
])
def test_bad_rope_identification_options_exit_2_with_one_line(argv, says, tmp_path, capsys):
    from controller.cli import main as cablebot

    try:
        code = cablebot(["run", "--lockstep", "--log-dir", str(tmp_path / "logs"), *argv])
    except SystemExit as exc:
        code = exc.code
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and says in err[0], err
    assert not (tmp_path / "logs").exists()


def test_the_flag_reaches_the_cycle_and_the_summary(tmp_path, capsys):
    import json

    from controller.cli import main as cablebot

    code = cablebot(["run", "--lockstep", "--duration", "1.0", "--json", "--no-report", "--log-dir", str(tmp_path),
                     "--run-id", "r", "--rope-identification", "on"])
    out = capsys.readouterr()
    assert code == 0, out.err
    summary = json.loads(out.out)
    rid = summary["rope_identification"]
    assert rid["ea_scale"] == 1.0 and rid["rope_weight_scale"] == 1.0 and not rid["held"]
    with open(tmp_path / "r" / "cycles.csv") as f:
        header = f.readline().strip().split(",")
    assert "ea_scale" in header and "rope_weight_scale" in header


@pytest.mark.slow
def test_a_load_cell_going_20_percent_high_mid_path_holds_what_was_identified(tmp_path):
    plant = ROBOT.with_overrides(MISMATCH)

    def bad_later(rig, adapter, ctl):
        cell = rig.load_cells[1]
        read = cell.read

        def bad_read(t):
            cyc = ctl.cycle  # (the test reads the controller's motion clock to time the plant's fault)
            if cyc.moving and cyc._t_now - cyc.t_run0 > 14.0:
                cell.gain = 1.2  # drive 2's load cell reads 20 % high from 14 s of motion on
            return read(t)

        cell.read = bad_read

    on, rows = _dyn(tmp_path, "badlate", plant_robot=plant, hooks=bad_later, duration=17.0, rope_identification=True)
    assert on["stop_reason"] == "fault" and on["faults"][0]["kind"] == "estimator"
    rid = on["rope_identification"]
    assert rid["held"] and rid["cycles_used"] > 1000 and rid["cycles_rejected"] > 0
    t = _col(rows, "t_s") - _col(rows, "t_s")[0]
    w = _col(rows, "rope_weight_scale")
    before = w[np.nonzero(t <= 14.0)[0][-1]]
    assert abs(before - 1.10) < 0.03          # identified before the cell went bad
    assert np.nanmax(np.abs(w[t > 14.0] - before)) < 1e-9  # and held from then on, not driven by the cell
    assert np.allclose(_col(rows, "ea_scale"), 1.0)
