"""The ropes' modes as Kalman-filter states (controller/loop/tension_modes.py) against the dynamic plant.

The plant (MoorDyn's 20-segment ropes, the real platform) at the thesis' start pose, every winch plucked
(5 mm paid out and back in 40 ms, tests/rope_pluck.py), each tower's tension read at 100 Hz with 5 N of
load-cell noise added. The filter carries the 40 most visible modes below 35 Hz of the chain at that pose
(controller/mechanics/rope_chain.py) and takes the departure from the static catenary as its
measurement. If its modes are the plant's, it predicts the ring: its innovation is the load cells' noise
and it forecasts the tensions a quarter second ahead as well as it measures them; holding the last
reading instead is 42-51 N rms off. Measured: innovation 5.8-5.9 N rms, forecast 5.6-6.5 N rms.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.loop.tension_modes import (TensionModeFilter, TensionModeParams, _compiled_step, _oscillator, block_step,
                                          mass_from_biases, select_modes, static_tower_tensions)
from controller.mechanics.ipk import ConsistentIPK
from controller.mechanics.model import RobotModel
from controller.mechanics.rope_chain import chain_modes
from protocol.robot import load_robot

from rope_pluck import pluck

ROBOT = load_robot()
MODEL = RobotModel.from_description(ROBOT)
POSE = np.array(ROBOT.start_pose, dtype=float)
IPK = ConsistentIPK(MODEL, "exact").solve(POSE)
DT = 0.01
AHEAD = 25  # cycles: a quarter second, a quarter to a half period of the modes that ring most


def _modes(**kw):
    return chain_modes(MODEL, POSE, IPK.lengths_m, IPK.H_N, IPK.V_N, 20, **kw)


def _tower_tensions(H_N, V_N, lengths_m) -> np.ndarray:
    """The catenaries' tensions at the towers (N) from their platform-end forces and lengths."""
    return np.hypot(H_N, V_N + MODEL.w * lengths_m)


def _rms(a) -> np.ndarray:
    """Root mean square over the samples (axis 0), NaN samples left out."""
    return np.sqrt(np.nanmean(np.square(np.asarray(a)), axis=0))


def test_the_oscillators_transition_is_exact_and_its_noise_is_van_loans():
    om, dt = 2.0 * math.pi * 1.3, 0.01
    Phi, Q = _oscillator(om, 0.0, 1.0, dt)
    c, s = math.cos(om * dt), math.sin(om * dt)
    assert np.allclose(Phi, [[c, s / om], [-om * s, c]], atol=1e-12)
    # the white force's integral over dt: Q = int_0^dt e^(A t) G G^T e^(A^T t) dt, by quadrature
    ts = np.linspace(0.0, dt, 2001)
    v = np.array([[math.sin(om * t) / om, math.cos(om * t)] for t in ts])
    Qn = np.trapezoid(v[:, :, None] * v[:, None, :], ts, axis=0)
    assert np.allclose(Q, Qn, rtol=1e-6, atol=1e-15)


def test_the_carried_modes_are_those_below_the_limit_and_a_rebuild_keeps_a_ring():
    cm = _modes()
    sel = select_modes(cm, 40, 35.0, 0.0)
    assert sel.size == 40 and np.all(cm.frequencies_hz[sel] < 35.0)
    assert np.all(np.diff(sel) > 0)
    f = TensionModeFilter(4, 40, DT)
    assert f.set_modes(cm) == 40
    f.kf.x[0:80:2, 0] = np.linspace(0.01, 0.02, 40)
    x0 = f.kf.x.copy()
    f.set_modes(cm)  # the same chain again: the projection is the identity (mass-normalised shapes)
    assert np.allclose(f.kf.x, x0, atol=1e-9)
    # fewer modes: the ring of the ones kept stays, the others' is dropped
    f2 = TensionModeFilter(4, 40, DT, TensionModeParams(f_max_hz=2.0))
    f2.set_modes(cm)
    assert 0 < f2.k < 40 and np.all(f2.frequencies_hz[:f2.k] < 2.0) and np.all(np.isnan(f2.frequencies_hz[f2.k:]))


def test_the_block_step_is_filterpys_predict_and_update():
    # The cycle's step (block_step, compiled where the JIT is on) against filterpy's general predict and
    # update (Joseph form) on the same filter: a ring, a known input, a load cell out for a cycle, a
    # rebuild in between. A wrong block, a dropped bias column or the update's sign would differ at
    # the first step by far more than rounding.
    cm = _modes()
    a, b = TensionModeFilter(4, 40, DT, TensionModeParams(f_max_hz=2.0)), TensionModeFilter(4, 40, DT, compiled=False)
    b.params = a.params
    fast = a._step_fn is not None
    if not fast:  # the JIT off: the same kernel as plain Python, over fewer steps
        a._step_fn = block_step
    a.set_modes(cm)
    b.set_modes(cm)
    assert 0 < a.k < 40 and a.k == b.k   # slots left empty: the kernel must zero them
    rng = np.random.default_rng(3)
    worst = 0.0
    steps = 400 if fast else 12
    for k in range(steps):
        z = 80.0 * np.sin(0.07 * k + np.arange(4)) + rng.normal(0.0, 5.0, 4)
        acc = rng.normal(0.0, 0.2, 3) if k % 3 else None
        if k == steps // 3:
            z[2] = np.nan
        if k == steps // 2:
            a.set_modes(cm)
            b.set_modes(cm)
        a.step(z, acc)
        b.step(z, acc)
        for u, v in ((a.kf.x, b.kf.x), (a.kf.P, b.kf.P), (a.dynamic_N, b.dynamic_N),
                     (a.predicted_N, b.predicted_N), (a.bias_N, b.bias_N), (a.innovation_N, b.innovation_N)):
            if np.all(np.isnan(v)):
                assert np.all(np.isnan(u))
                continue
            worst = max(worst, float(np.max(np.abs(u - v)) / max(1e-12, float(np.max(np.abs(v))))))
        if math.isnan(b.nis):
            assert math.isnan(a.nis)
        else:
            worst = max(worst, abs(a.nis - b.nis) / b.nis)
    assert worst < 1e-9, worst
    assert np.allclose(a.kf.P, a.kf.P.T, rtol=0.0, atol=0.0)   # exactly symmetric


def test_the_compiled_step_is_the_default_where_the_jit_is_on():
    f = TensionModeFilter(4, 40, DT)
    assert (f._step_fn is not None) == (_compiled_step() is not None)


@pytest.fixture(scope="module")
def plucked():
    return pluck(ROBOT, POSE, 30.0)[::10]  # 1 kHz -> the loop's 100 Hz


def _run(rec, modes, seed=1):
    z_true = rec - _tower_tensions(IPK.H_N, IPK.V_N, IPK.lengths_m)
    z = z_true + np.random.default_rng(seed).normal(0.0, 5.0, z_true.shape)
    f = TensionModeFilter(4, 40, DT)
    f.set_modes(modes)
    inn, fc, hold = [], [], []
    for k in range(len(z)):
        f.step(z[k])
        if k >= 100:  # the first second: the filter finds the ring
            inn.append(f.innovation_N.copy())
            if k + AHEAD < len(z):
                fc.append(z_true[k + AHEAD] - f.forecast(AHEAD))
                hold.append(z_true[k + AHEAD] - z_true[k])
    return _rms(inn), _rms(fc), _rms(hold)


def test_the_filter_predicts_the_plucked_plants_load_cells_to_their_noise(plucked):
    inn, fc, hold = _run(plucked, _modes())
    assert np.all(hold > 35.0), hold                 # the ring is there (measured 42-51 N)
    assert np.all(inn < 8.0), inn                   # measured 5.8-5.9 N (the noise alone: 5 N)
    assert np.all(fc < 10.0), fc                    # measured 5.6-6.5 N
    assert np.all(fc < 0.25 * hold), (fc, hold)


def test_the_static_poses_acceleration_drives_the_modes_through_their_participation():
    # G = Phi^T M S: a rigid motion of the whole robot (every node with the platform, S = I per node)
    # would give sum_j G_j^2 = the total mass; with each rope's nodes at k/N of it, less.
    cm = _modes()
    f = TensionModeFilter(4, 231, DT, TensionModeParams(f_max_hz=1e9))
    assert f.set_modes(cm) == 231
    total = float(np.trace(cm.mass_matrix)) / 3.0
    share = np.sum(f.input_gain ** 2, axis=0)
    assert np.all(share < total) and np.all(share > MODEL.mass), (share, total, MODEL.mass)
    # On the filter's own model driven by a known acceleration, the forecast with the input beats the
    # one without it (a sign or a gain wrong in B would not).
    f = TensionModeFilter(4, 40, DT)
    f.set_modes(cm)
    F, B, H = f.kf.F, f.kf.B, f.kf.H
    t = np.arange(1500) * DT
    acc = np.c_[0.3 * np.sin(2 * np.pi * 0.8 * t), 0.2 * np.sin(2 * np.pi * 1.2 * t + 1.0), 0.1 * np.sin(2 * np.pi * 1.1 * t)]
    x = np.zeros((F.shape[0], 1))
    z = np.zeros((t.size, 4))
    for k in range(t.size):
        x = F @ x + B @ acc[k].reshape(3, 1)
        z[k] = (H @ x)[:, 0]
    with_input, without = [], []
    for k in range(t.size - AHEAD):
        f.step(z[k], acc[k])
        if k > 300:
            with_input.append(z[k + AHEAD] - f.forecast(AHEAD, acc[k + 1:k + 1 + AHEAD]))
            without.append(z[k + AHEAD] - f.forecast(AHEAD))
    total = lambda a: float(np.sqrt(np.mean(np.square(a))))  # over every sample and cable
    assert total(z) > 20.0
    assert total(with_input) < 0.05 * total(without), (total(with_input), total(without))


def test_a_payload_is_weighed_from_the_biases_once_the_modes_carry_its_ring():
    # The dynamic plant at the start pose, the lengths held, 50 kg put aboard over 1 s at t = 3 s: the
    # ring it starts is hundreds of newtons in the load cells (5 N of noise added). The static tensions
    # are taken at the model's mass; what a heavier platform adds at these lengths is dT/dm per cable;
    # the biases, with the ring in the modes, weigh the payload. Without the modes the ring is in the
    # biases too. Measured (bias_rate 2): before 0.33 kg rms; 6-15 s after, 1.13 kg rms (max 2.95)
    # with the modes, 2.67 (max 4.99) without.
    from controller.mechanics.fpk import ConsistentFPK
    from winch_emulator.dynamic_plant import DynamicPlant

    plant = DynamicPlant(ROBOT)
    L = plant.rest_lengths(POSE)
    plant.start(L)
    n = 15000
    rec, m_true = np.zeros((n, 4)), np.zeros(n)
    try:
        for k in range(n):
            plant.payload_kg = 50.0 * min(max((k * 0.001 - 3.0) / 1.0, 0.0), 1.0)
            plant.step(L, np.zeros(4), 0.001)
            rec[k], m_true[k] = plant.tower_tensions(), plant.mass_kg
    finally:
        plant.close()
    rec, m_true = rec[::10], m_true[::10]
    fpk = ConsistentFPK(MODEL)
    T0, _ = static_tower_tensions(fpk, L, MODEL.mass, MODEL.g, MODEL.w)
    T1, _ = static_tower_tensions(fpk, L, MODEL.mass + 10.0, MODEL.g, MODEL.w)
    dT_dm = (T1 - T0) / 10.0
    assert np.all(dT_dm > 10.0), dT_dm              # N/kg: every tower carries its share
    z = rec - T0 + np.random.default_rng(1).normal(0.0, 5.0, rec.shape)
    t = np.arange(len(z)) * DT
    assert np.max(np.abs(rec[t > 4.0] - rec[-1])) > 150.0   # the payload rings the ropes
    errors = {}
    for name, params in (("modes", TensionModeParams(bias_rate=2.0)), ("none", TensionModeParams(bias_rate=2.0, f_max_hz=1e-6))):
        f = TensionModeFilter(4, 40, DT, params)
        f.set_modes(_modes())
        e = np.zeros(len(z))
        for k in range(len(z)):
            f.step(z[k])
            e[k] = mass_from_biases(f.bias_N, dT_dm, MODEL.mass) - m_true[k]
        errors[name] = (float(_rms(e[(t > 1.0) & (t < 3.0)])), float(_rms(e[t >= 10.0])), float(np.max(np.abs(e[t >= 10.0]))))
    (before, after, worst), (_, after_none, _) = errors["modes"], errors["none"]
    assert errors["none"][0] < 1.0 and before < 1.0, errors   # at rest, the model's mass weighed
    assert after < 1.6 and worst < 4.0, errors                 # 50 kg aboard, weighed to ~1 kg
    assert after < 0.6 * after_none, errors                    # the modes keep the ring out of the weighing


def evaluate_run(run_dir, seconds: float | None = None, modal_force: float = 0.02, use_input: bool = True,
                 rebuild_m: float = 0.5) -> dict:
    """The filter on a recorded lockstep run (its cycles.csv: the measured lengths and tensions, the
    plant's true tensions and mass): the tensions' departure from the lengths' static equilibrium, the
    filter's innovation, and its forecast AHEAD cycles on against holding the last reading (N rms per
    cable). ``python tests/test_tension_modes.py RUN_DIR [SECONDS]`` prints the docs' row."""
    import csv
    from pathlib import Path

    from scipy.signal import savgol_filter

    from controller.mechanics.fpk import ConsistentFPK

    with open(Path(run_dir) / "cycles.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    col = lambda name: np.array([float(r[name]) if r[name] != "" else np.nan for r in rows])
    t = col("t_s")
    keep = t <= (seconds if seconds is not None else np.inf)
    t = t[keep]
    L = np.c_[[col(f"length_meas_{i}")[keep] for i in range(1, 5)]].T
    Tm = np.c_[[col(f"tension_meas_{i}")[keep] for i in range(1, 5)]].T
    Tt = np.c_[[col(f"tension_true_{i}")[keep] for i in range(1, 5)]].T
    mass = col("mass_true_kg")[keep]
    n, dt = t.size, float(np.median(np.diff(t)))
    fpk = ConsistentFPK(MODEL)
    tr = fpk.new_track()
    Peq, Teq = np.full((n, 3), np.nan), np.full((n, 4), np.nan)
    for k in range(n):
        fpk.set_wrench(0.0, 0.0, mass[k] * MODEL.g)
        fpk.track(L[k], None, tr, 30)
        if tr.converged:
            Peq[k] = tr.pose_m
            Teq[k] = _tower_tensions(tr.H_N, tr.V_N, L[k])
    # (a short window: the active damper moves the lengths at 2.5-10 Hz too, 0.05-0.13 mm rms on the
    # sweep, and a rope is ~360 N per mm; 31 cycles of smoothing left the filter 35-51 N, 5 leaves it 27-38)
    acc = savgol_filter(Peq, 5, 3, deriv=2, delta=dt, axis=0)
    z_true, z = Tt - Teq, Tm - Teq
    f = TensionModeFilter(4, 40, dt, TensionModeParams(modal_force=modal_force))
    last, inn, fc, hold = None, [], [], []
    for k in range(n):
        if not np.all(np.isfinite(Peq[k])):
            continue
        if last is None or np.linalg.norm(Peq[k] - last) > rebuild_m:
            m = MODEL.replace(mass=float(mass[k]))
            r = ConsistentIPK(m, "exact").solve(Peq[k])
            f.set_modes(chain_modes(m, Peq[k], r.lengths_m, r.H_N, r.V_N, 20))
            last = Peq[k].copy()
        a = acc[k] if use_input and np.all(np.isfinite(acc[k])) else None
        f.step(z[k], a)
        if k > 200 and np.all(np.isfinite(z_true[k])):
            inn.append(f.innovation_N.copy())
            if k % 10 == 0 and k + AHEAD < n and np.all(np.isfinite(z_true[k + AHEAD])):
                fut = acc[k + 1:k + 1 + AHEAD] if use_input else None
                fc.append(z_true[k + AHEAD] - f.forecast(AHEAD, fut))
                hold.append(z_true[k + AHEAD] - z_true[k])
    return {"departure_N": _rms(z_true[200:]), "innovation_N": _rms(inn), "forecast_N": _rms(fc), "hold_N": _rms(hold)}


def weigh_run(run_dir, bias_rate: float = 2.0, windows=((2, 20), (26, 124), (124, 400), (400, 600), (600, 929))) -> list:
    """Weighing from the biases replayed on a recorded lockstep run (open loop: the run's own lengths and
    load cells): the static tensions at the model's mass for the measured lengths, dT/dm at those lengths
    (every 10th cycle, interpolated), the filter with the static pose's acceleration as its input, the
    mass from its biases; against the run's own estimate (``mass_est_kg``) and the truth. One row per
    window: (window, (mean, rms, max, share within 2 kg) from the biases, the same for the run's estimate).
    ``python tests/test_tension_modes.py weigh RUN_DIR`` prints the docs' table (5 minutes for the sweep)."""
    import csv
    from pathlib import Path

    from scipy.signal import savgol_filter

    from controller.mechanics.fpk import ConsistentFPK

    with open(Path(run_dir) / "cycles.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    col = lambda name: np.array([float(r[name]) if r[name] != "" else np.nan for r in rows])
    t = col("t_s")
    n = t.size
    L = np.c_[[col(f"length_meas_{i}") for i in range(1, 5)]].T
    Tm = np.c_[[col(f"tension_meas_{i}") for i in range(1, 5)]].T
    mass, m_run = col("mass_true_kg"), col("mass_est_kg")
    fpk = ConsistentFPK(MODEL)
    tr, tr2 = fpk.new_track(), fpk.new_track()
    Teq, S, Peq = np.full((n, 4), np.nan), np.full((n, 4), np.nan), np.full((n, 3), np.nan)
    for k in range(n):
        if not np.all(np.isfinite(L[k])):
            continue
        Teq[k], Peq[k] = static_tower_tensions(fpk, L[k], MODEL.mass, MODEL.g, MODEL.w, tr)
        if k % 10 == 0 and np.all(np.isfinite(Teq[k])):
            T1, _ = static_tower_tensions(fpk, L[k], MODEL.mass + 10.0, MODEL.g, MODEL.w, tr2)
            S[k] = (T1 - Teq[k]) / 10.0
    idx = np.flatnonzero(np.isfinite(S[:, 0]))
    S = np.array([np.interp(np.arange(n), idx, S[idx, i]) for i in range(4)]).T
    Pf = Peq.copy()
    for i in range(3):
        bad = ~np.isfinite(Pf[:, i])
        Pf[bad, i] = np.interp(np.flatnonzero(bad), np.flatnonzero(~bad), Pf[~bad, i])
    acc = savgol_filter(Pf, 5, 3, deriv=2, delta=float(np.median(np.diff(t))), axis=0)
    f = TensionModeFilter(4, 40, float(np.median(np.diff(t))), TensionModeParams(modal_force=0.02, bias_rate=bias_rate))
    last, mh = None, np.full(n, np.nan)
    for k in range(n):
        if not (np.all(np.isfinite(Peq[k])) and np.all(np.isfinite(Tm[k]))):
            continue
        if last is None or np.linalg.norm(Peq[k] - last) > 0.5:
            r = ConsistentIPK(MODEL, "exact").solve(Peq[k])
            f.set_modes(chain_modes(MODEL, Peq[k], r.lengths_m, r.H_N, r.V_N, 20))
            last = Peq[k].copy()
        f.step(Tm[k] - Teq[k], acc[k])
        mh[k] = mass_from_biases(f.bias_N, S[k], MODEL.mass)

    def stats(e):
        return (float(np.nanmean(e)), float(np.sqrt(np.nanmean(e ** 2))), float(np.nanmax(np.abs(e))),
                float(np.nanmean(np.abs(e) <= 2.0)))
    out = []
    for lo, hi in windows:
        w = (t >= lo) & (t < hi)
        if w.any():
            out.append(((lo, hi), stats(mh[w] - mass[w]), stats(m_run[w] - mass[w])))
    return out


if __name__ == "__main__":
    import sys

    if sys.argv[1] == "weigh":
        print("| window (s) | from the biases: mean / rms / max (kg), within 2 kg | the run's estimator: mean / rms / max (kg), within 2 kg |")
        print("|---|---|---|")
        for (lo, hi), a, b in weigh_run(sys.argv[2]):
            cell = lambda v: f"{v[0]:+.2f} / {v[1]:.2f} / {v[2]:.2f}, {v[3] * 100:.0f} %"
            print(f"| {lo}-{hi} | {cell(a)} | {cell(b)} |", flush=True)
        sys.exit(0)
    run = sys.argv[1]
    secs = float(sys.argv[2]) if len(sys.argv) > 2 else None
    for use in (False, True):
        res = evaluate_run(run, secs, use_input=use)
        cells = " | ".join(f"{res[k].min():.0f}-{res[k].max():.0f}" for k in ("departure_N", "innovation_N", "forecast_N", "hold_N"))
        print(f"| {run} ({'the whole run' if secs is None else f'first {secs:g} s'}), input {'on' if use else 'off'} | {cells} |", flush=True)
