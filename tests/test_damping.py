"""Active damping (controller/loop/damping.py): the collocated cable damper and the pose correction,
their signs, bounds and safety gates, the description keys and the run flag; and, in lockstep on the
embedded rig with the dynamic plant, that it damps the ringing a +100 kg payload leaves (and that with
``damping=False`` the ringing is today's)."""

import csv
import math
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from controller.loop.cycle import ControlCycle, CycleConfig
from controller.loop.damping import ActiveDamping, CableDamping, DampingParams
from protocol.errors import InputError
from protocol.robot import load_robot

ROBOT = load_robot()
DT = 0.01


def _cable(b=5e-6, hp=0.3, leak=1.0, omax=0.02, vmax=0.1, amax=1.0, n=4):
    return CableDamping(n, b, hp, leak, omax, vmax, amax, DT)


def test_cable_damper_pays_out_while_the_tension_rises_and_a_static_error_pays_out_nothing():
    cd = _cable()
    ref = [10000.0] * 4
    cd.update(ref, ref, True)
    # cable 1 pulled 500 N harder from now on (a step): it yields (pays out), then the high-pass and
    # the leak bring the offset back to 0 (a static disagreement is not a motion to damp)
    meas = [10500.0, 10000.0, 10000.0, 10000.0]
    cd.update(meas, ref, True)
    assert cd.rate[0] > 0.0 and cd.offset[0] > 0.0 and cd.offset[1] == 0.0
    peak = 0.0
    for _ in range(1000):  # 10 s
        cd.update(meas, ref, True)
        peak = max(peak, cd.offset[0])
    assert peak > 1e-4 and abs(cd.offset[0]) < 1e-6
    # and a falling tension hauls in
    cd2 = _cable()
    cd2.update(ref, ref, True)
    cd2.update([9500.0] + ref[1:], ref, True)
    assert cd2.offset[0] < 0.0


def test_cable_damper_absorbs_power_over_a_cycle_of_a_tension_oscillation():
    # dT * d(offset)/dt averaged over whole periods of a 0.6 Hz tension swing: > 0 (a damper)
    cd = _cable()
    ref = [10000.0] * 4
    w = 2 * math.pi * 0.6
    p = 0.0
    for k in range(3000):
        dT = 300.0 * math.sin(w * k * DT)
        cd.update([10000.0 + dT] * 4, ref, True)
        if k >= 1000:
            p += dT * cd.rate[0]
    assert p > 0.0


def test_cable_damper_is_bounded_in_offset_rate_and_acceleration():
    rng = np.random.default_rng(1)
    cd = _cable(b=1e-3)  # a gain far too high, fed wild tensions: the limits hold
    ref = [10000.0] * 4
    prev_o, prev_r = [0.0] * 4, [0.0] * 4
    for k in range(3000):
        meas = list(10000.0 + rng.normal(0.0, 5000.0, 4) * (1 + (k // 300) % 3))
        cd.update(meas, ref, True)
        for i in range(4):
            assert abs(cd.offset[i]) <= 0.02 + 1e-12
            assert abs(cd.offset[i] - prev_o[i]) <= 0.1 * DT + 1e-12
            assert abs(cd.rate[i] - prev_r[i]) <= 1.0 * DT + 1e-9  # (braking toward the bound included)
            prev_o[i], prev_r[i] = cd.offset[i], cd.rate[i]


def test_cable_damper_is_released_smoothly_when_the_load_cells_are_not_trusted():
    cd = _cable(b=1e-4)
    ref = [10000.0] * 4
    cd.update(ref, ref, True)
    for _ in range(30):
        cd.update([12000.0] * 4, ref, True)
    assert cd.offset[0] > 1e-3
    prev = cd.offset[0]
    for k in range(500):
        cd.update([math.nan] * 4, ref, True)   # a non-finite reading: not fed back
        assert not cd.active
        assert abs(cd.offset[0] - prev) <= 0.1 * DT + 1e-12
        prev = cd.offset[0]
    assert abs(cd.offset[0]) < 1e-9 and cd.untrusted_cycles == 500


def test_the_dampers_allocate_nothing_per_cycle():
    cd = _cable()
    ad = ActiveDamping(DampingParams(gain_s=(0.1, 0.1, 0.1)), DT, [(-40, 40), (-25, 25), (0, 5)])
    T, R = np.full(4, 10000.0), np.full(4, 9990.0)
    pose, vel, ref, vref, cmd = [0.0, 0.0, 1.0], [0.0, 0.0, 0.01], [0.0, 0.0, 1.0], [0.0, 0.0, 0.0], [0.0, 0.0, 1.0]
    L = np.zeros(4)
    for _ in range(100):
        cd.update(T, R, True), cd.apply(L), ad.update(pose, vel, ref, vref, True), ad.apply(cmd)
    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    for _ in range(5000):
        cd.update(T, R, True)
        cd.apply(L)
        ad.update(pose, vel, ref, vref, True)
        ad.apply(cmd)
    after = tracemalloc.get_traced_memory()[0]
    tracemalloc.stop()
    assert after - before < 512  # bytes: nothing kept per cycle


def test_pose_correction_opposes_the_velocity_error_is_bounded_and_stays_in_the_workspace():
    p = DampingParams(gain_s=(0.1, 0.1, 0.3), max_shift_m=0.01, max_rate_m_s=0.1, max_accel_m_s2=1.0)
    ad = ActiveDamping(p, DT, [(-40.45, 40.45), (-25.0, 25.0), (0.0, 5.0)])
    for _ in range(200):
        ad.update([0.0, 0.0, 1.0], [0.0, 0.0, 0.02], [0.0, 0.0, 1.0], [0.0, 0.0, 0.0], True)
    assert ad.shift[2] == pytest.approx(-0.006, abs=1e-6) and ad.shift[0] == 0.0  # -K_d v
    for _ in range(200):
        ad.update([0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 0.0], True)
    assert ad.shift[2] == pytest.approx(-0.01)  # clamped at max_shift_m
    cmd = [0.0, 0.0, 0.005]
    ad.apply(cmd)
    assert cmd[2] == 0.0  # never below the workspace
    # untrusted: back to 0 within the rate limit, no jump
    prev = ad.shift[2]
    for _ in range(100):
        ad.update([math.nan] * 3, [0.0] * 3, [0.0] * 3, [0.0] * 3, True)
        assert abs(ad.shift[2] - prev) <= 0.1 * DT + 1e-12
        prev = ad.shift[2]
    assert ad.shift[2] == pytest.approx(0.0, abs=1e-12) and not ad.active


def test_description_keys_defaults_and_validation():
    p = DampingParams.from_robot(ROBOT)
    assert p.cable_gain_m_s_N == 2e-5 and p.cable_vertical_inertia_N_s2_m == 450.0 and p.gain_s == (0.0, 0.0, 0.0)
    assert DampingParams.from_robot(load_robot("controller/deploy/robot.toml")).cable_gain_m_s_N == 2e-5
    r = ROBOT.with_overrides(["damping.cable_gain_m_s_N=1e-5", "damping.gain_s=[0,0,0.02]"])
    p = DampingParams.from_robot(r)
    assert p.cable_gain_m_s_N == 1e-5 and p.gain_s == (0.0, 0.0, 0.02)
    with pytest.raises(InputError, match="damping.cable_gain_m_s_N"):
        ROBOT.with_overrides(["damping.cable_gain_m_s_N=-1"])
    with pytest.raises(InputError, match="damping.nope"):
        ROBOT.with_overrides(["damping.nope=1"])


def test_the_cycle_damps_only_with_the_payload_estimator_and_the_flag():
    on = ControlCycle(ROBOT, CycleConfig(feedforward=True, mass_estimation=True, damping=True))
    assert on.cable_damper.enabled
    assert not ControlCycle(ROBOT, CycleConfig(feedforward=True, mass_estimation=True)).cable_damper.enabled
    assert not ControlCycle(ROBOT, CycleConfig(mass_estimation=False, damping=True)).cable_damper.enabled


# ---- lockstep on the embedded rig, dynamic plant (MoorDyn, 20 segments, 2 % damping) -------------

def _ramp_run(tmp_path, run_id, damping):
    from controller.commands.run import run_embedded
    from controller.loop.runner import RunOptions
    from winch_emulator.scenario import load_scenario

    path = tmp_path / "payload.toml"
    path.write_text('[[event]]\nat_s = 6.0\nkind = "payload"\nmass_kg = 100.0\nramp_s = 1.0\n')
    opts = RunOptions(rate_hz=100.0, duration_s=22.0, paced=False, realtime=False, log_dir=str(tmp_path),
                      run_id=run_id, feedforward=True, mass_estimation=True, damping=damping)
    summary, _ = run_embedded(ROBOT, opts, plant="dynamic", scenario=load_scenario(str(path), ROBOT))
    with open(Path(summary["run_dir"]) / "cycles.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["phase"] == "1"]
    col = {k: np.array([float(r[k]) if r[k] != "" else np.nan for r in rows]) for k in rows[0]}
    col["t"] = col["t_s"] - col["t_s"][0]
    return summary, col


def _ringing_mm(c, t0, t1):
    """Half the peak-to-peak of the vertical tracking error about its mean in [t0, t1), mm."""
    m = (c["t"] >= t0) & (c["t"] < t1)
    ez = (c["true_z"][m] - c["desired_z"][m]) * 1e3
    # (a lockstep cycle on a loaded machine may lack the truth: an empty cell, NaN; most must be there)
    assert np.isfinite(ez).mean() > 0.9
    return 0.5 * float(np.nanmax(ez) - np.nanmin(ez))


@pytest.mark.slow
def test_lockstep_damping_shortens_the_ringing_after_a_100_kg_payload(tmp_path):
    on, c_on = _ramp_run(tmp_path, "damp_on", True)
    off, c_off = _ramp_run(tmp_path, "damp_off", False)
    assert on["stop_reason"] == off["stop_reason"] == "finished" and on["damping"] and not off["damping"]
    assert on["safety"]["targets_clamped_cycles"] == 0  # the correction never reaches the drives' limits
    # today (off): the payload's arrival rings the 2 %-damped vertical mode for tens of seconds
    # (measured: 25.0 mm off, 0.6 mm on: half the peak-to-peak of the vertical error over 18-22 s,
    # 11-15 s after the ramp ends)
    ring_off = _ringing_mm(c_off, 18.0, 22.0)
    assert ring_off > 15.0
    ring_on = _ringing_mm(c_on, 18.0, 22.0)
    assert ring_on < 0.15 * ring_off, (ring_on, ring_off)
    # recovered: the tracking error back under 1.5 mm there (0.7 mm measured; 25 mm off)
    late_on = (c_on["t"] >= 18.0) & (c_on["t"] < 22.0)
    late_off = (c_off["t"] >= 18.0) & (c_off["t"] < 22.0)
    assert np.nanmax(c_on["tracking_error_mm"][late_on]) < 1.5
    assert np.nanmax(c_off["tracking_error_mm"][late_off]) > 10.0
    # and the mass estimate is right there (the payload weighed while the platform settles)
    me = c_on["mass_est_kg"][late_on] - c_on["mass_true_kg"][late_on]
    assert abs(np.nanmean(me)) < 2.0
    # what it commanded is recorded, within its bound, and zero with damping off
    dl = np.stack([c_on[f"damping_dl_{i}"] for i in range(1, 5)])
    assert 1e-4 < np.nanmax(np.abs(dl)) <= 0.02
    assert np.nanmax(np.abs(np.stack([c_off[f"damping_dl_{i}"] for i in range(1, 5)]))) == 0.0
    assert np.nanmean(c_on["damping_active"]) > 0.9


@pytest.mark.slow
def test_cli_damping_flag(tmp_path):
    import json
    import subprocess
    import sys

    def run(*extra):
        out = subprocess.run([sys.executable, "-m", "controller", "run", "--lockstep", "--plant", "static",
                              "--duration", "1", "--json", "--no-realtime", "--no-report", "--log-dir", str(tmp_path),
                              *extra], capture_output=True, text=True, timeout=300)
        return out

    on, off = run(), run("--damping", "off")
    assert on.returncode == 0 and off.returncode == 0, (on.stderr[-800:], off.stderr[-800:])
    assert json.loads(on.stdout)["damping"] is True and json.loads(off.stdout)["damping"] is False
    bad = run("--damping", "maybe")
    assert bad.returncode == 2 and "--damping" in bad.stderr and "Traceback" not in bad.stderr
