"""The dynamic plant (winch_emulator.dynamic_plant: MoorDyn lines, the effector's inertia) and the rig on it."""

import ctypes
import gc
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from protocol import objects as obj
from protocol.cia402 import State
from protocol.errors import InputError
from protocol.robot import load_robot
from reference import SNAPSHOT_FILE
from winch_emulator.dynamic_plant import DynamicPlant
from winch_emulator.modes import modes
from winch_emulator.plant import Plant
from winch_emulator.plant_truth import PlantTruth
from winch_emulator.rig import Rig

ROBOT = load_robot()
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# Ropes a thousand times lighter (their inertia negligible); 4 segments keep MoorDyn's time step,
# whose stability limit scales with the segment's length, affordable.
LIGHT = ["cable.density_kg_m3=7.86", "plant.segments=4"]
UNDAMPED = ["plant.damping_ratio=0", "plant.drag_coefficient=0"]


def started(robot, pose=(0.0, 0.0, 0.0), force_N=None):
    """A plant at rest at the rest lengths of ``pose`` (with ``force_N`` applied during the start)."""
    p = DynamicPlant(robot)
    L = p.rest_lengths(pose)
    if force_N is not None:
        p.external_force_N = np.array(force_N, dtype=float)
    p.start(L)
    return p, L


def simulate(p, L, seconds):
    """Free motion at fixed lengths: (t, pose) every sub-step."""
    h = p.substep_s
    n = int(round(seconds / h))
    zero = np.zeros(p.n)
    t = np.empty(n)
    x = np.empty((n, 3))
    for k in range(n):
        p.step(L, zero, h)
        t[k] = (k + 1) * h
        x[k] = p.pose_m
    return t, x


def frequency(t, y):
    """Frequency (Hz) from the upward zero crossings of y, linearly interpolated."""
    s = np.sign(y)
    i = np.where((s[:-1] < 0) & (s[1:] >= 0))[0]
    tc = t[i] - y[i] * (t[i + 1] - t[i]) / (y[i + 1] - y[i])
    assert len(tc) >= 4
    return (len(tc) - 1) / (tc[-1] - tc[0])


def released(overrides, seconds, force_z=-30.0):
    """Start with a downward force, remove it: free vertical motion about the equilibrium."""
    robot = load_robot(None, overrides)
    eq, L = started(robot)
    z_eq = eq.pose_m[2]
    p, _ = started(robot, force_N=[0.0, 0.0, force_z])
    p.external_force_N = np.zeros(3)
    t, x = simulate(p, L, seconds)
    return robot, p, t, x[:, 2] - z_eq, eq


# --- the moordyn 2.7.2 wrapper defect ----------------------------------------------------------------


def _none_refs_lost(action) -> int:
    """How many references to None ``action()`` dropped (no assert in here: pytest's rewritten asserts
    keep temporaries that hold None)."""
    gc.collect()
    before = sys.getrefcount(None)
    action()
    gc.collect()
    return before - sys.getrefcount(None)


def test_none_refcount_stays_put_over_many_length_updates():
    import moordyn

    p, L = started(ROBOT)
    line = p._lines[0]

    def through_the_wrapper():
        for _ in range(50):
            moordyn.SetLineUnstretchedLength(line, float(L[0]))

    # The defect is real: the wrapper's setter drops a reference to None it never took.
    lost_wrapper = _none_refs_lost(through_the_wrapper)
    for _ in range(max(lost_wrapper, 0)):
        ctypes.pythonapi.Py_IncRef(ctypes.py_object(None))  # give back what the wrapper took
    rates = np.full(p.n, 1e-3)

    def through_the_plant():
        # 6,000 sub-steps are 48,000 setter calls, twice what aborted CPython 3.11 ("none_dealloc")
        for k in range(6000):
            p.step(L + 1e-6 * k, rates, 0.001)
        p.break_cable(2)
        p.tower_tensions()
        p.truth()

    lost_plant = _none_refs_lost(through_the_plant)
    assert lost_wrapper in (0, 50)  # 50 on moordyn 2.7.2 (0 once fixed upstream; the workaround is then moot)
    assert abs(lost_plant) <= 1, lost_plant  # through the wrapper: 48,000 (measured here: 0)


# --- start-up and statics ----------------------------------------------------------------------------


def test_starts_at_rest_in_its_own_equilibrium_without_a_transient():
    p, L = started(ROBOT, pose=ROBOT.start_pose)
    p0 = p.pose_m.copy()
    assert abs(p.rest_residual_N) < 1e-4
    t, x = simulate(p, L, 5.0)
    # MoorDyn's own initial condition left the effector 2-6 N out of balance (a 0.1-1 mm start
    # transient); the exact lumped statics leave it still to a micrometre.
    assert np.abs(x - p0).max() < 1e-6
    assert np.linalg.norm(p.velocity_m_s) < 1e-5
    truth = p.truth()
    assert isinstance(truth, PlantTruth) and truth.mass_kg == ROBOT.mass
    assert np.all(truth.tensions_tower_N > 0.5 * ROBOT.mass * ROBOT.gravity / 4)


def test_lumped_lines_hang_like_the_rope_once_their_chord_defect_is_taken_off():
    from winch_emulator.lumped_statics import chord_defect, solve_rest
    from winch_emulator.modes import stiffness

    static = Plant(ROBOT)
    pose = np.array([-29.4, 10.2, 1.5])
    L = static.rest_lengths(pose)
    st = static.settle(L)
    K, _, H, V = stiffness(ROBOT, st.pose_m, L, st.H_N, st.V_N)
    load = [0.0, 0.0, -ROBOT.mass * ROBOT.gravity]
    w, ea = ROBOT.cable_weight, ROBOT.axial_stiffness

    def rest_error(N, corrected):
        d = np.array([chord_defect(H[i], V[i], L[i], N, w) for i in range(4)]) if corrected else 0.0
        r = solve_rest(ROBOT.anchors, L - d, N, w, ea, load, st.pose_m, K, list(zip(H, V)))
        assert r.residual_N < 1e-4
        return np.linalg.norm(r.pose_m - pose)

    e10, e20, e40 = (rest_error(N, False) for N in (10, 20, 40))
    assert 1.0e-3 < e20 < 2.0e-3  # the chain of straight segments hangs 1.5 mm low at 20 segments
    assert 3.5 < e10 / e20 < 4.5 and 3.5 < e20 / e40 < 4.5  # O(1/N^2)
    assert rest_error(20, True) < 0.05 * e20  # measured 0.01 mm: the defect was the chords'


def _snapshot_poses():
    if not SNAPSHOT_FILE.exists():
        pytest.skip("thesis_snapshot.json not available")
    return [s["pose_m"] for s in json.loads(SNAPSHOT_FILE.read_text())["snapshots"]]


def test_settles_within_a_millimetre_of_the_pose_at_the_snapshot_poses():
    static = Plant(ROBOT)
    for pose in _snapshot_poses():
        p, L = started(ROBOT, pose=pose)
        assert p.segments == 20
        t, x = simulate(p, L, 2.0)
        err = np.abs(x - np.asarray(pose)).max()
        assert err < 1e-3, (pose, err)
        # and the load cells see the tower tensions of the static plant (same rope, same lengths) closely
        st = static.settle(L)
        np.testing.assert_allclose(p.tower_tensions(), st.tensions_tower_N, rtol=5e-3)


# --- dynamics against modes ----------------------------------------------------------------------------


@pytest.mark.slow
def test_light_ropes_vertical_frequency_matches_modes_within_2_percent():
    robot, p, t, z, _ = released(LIGHT + UNDAMPED, 6.0)
    f_modes = modes(robot, (0.0, 0.0, 0.0)).frequencies_hz[0]
    f = frequency(t, z)
    assert abs(f / f_modes - 1.0) < 0.02, (f, f_modes)  # measured: -0.04 %
    # undamped: the amplitude does not decay
    half = len(z) // 2
    assert np.abs(z[half:]).max() > 0.98 * np.abs(z[:half]).max()


@pytest.mark.slow
def test_default_damping_decays_at_the_configured_ratio_within_20_percent():
    robot, p, t, z, _ = released(LIGHT + ["plant.drag_coefficient=0"], 8.0)
    assert p.damping_ratio == 0.02
    peaks = [z[i] for i in range(1, len(z) - 1) if z[i] > z[i - 1] and z[i] >= z[i + 1] and z[i] > 0]
    assert len(peaks) >= 8
    delta = math.log(peaks[0] / peaks[-1]) / (len(peaks) - 1)
    zeta = delta / math.sqrt(4 * math.pi**2 + delta**2)
    assert abs(zeta / 0.02 - 1.0) < 0.2, zeta  # measured: 0.01999


def test_real_ropes_lower_the_vertical_frequency():
    robot, p, t, z, _ = released(UNDAMPED, 12.0, force_z=-300.0)
    f_modes = modes(robot, (0.0, 0.0, 0.0)).frequencies_hz[0]
    f = frequency(t, z)
    # 560 kg of rope against 259 kg of platform: measured 0.611 Hz against modes' 0.809 Hz
    assert 0.6 * f_modes < f < 0.9 * f_modes, (f, f_modes)


@pytest.mark.slow
def test_energy_is_conserved_over_60_s_of_free_motion():
    robot = load_robot(None, UNDAMPED)
    eq, L = started(robot)
    e_rest = eq.energy()["total"]
    p, _ = started(robot, force_N=[0.0, 0.0, -300.0])
    p.external_force_N = np.zeros(3)
    # the lumped lines' chord correction follows the load change once (within 0.2 s), then stays
    simulate(p, L, 0.5)
    e0 = p.energy()
    excess = e0["total"] - e_rest  # the energy of the free motion, J (about 6 J)
    assert excess > 1.0
    zero = np.zeros(p.n)
    worst = 0.0
    kinetic_seen = 0.0
    for k in range(120):  # 60 s, checked every 0.5 s
        for _ in range(500):
            p.step(L, zero, 0.001)
        e = p.energy()
        worst = max(worst, abs(e["total"] - e0["total"]))
        kinetic_seen = max(kinetic_seen, e["effector_kinetic"] + e["rope_kinetic"])
    assert kinetic_seen > 0.3 * excess  # it did move
    assert worst < 0.01 * excess, (worst, excess)  # measured: 0.005 % of it


# --- interface: payload, force, break -----------------------------------------------------------------


def test_payload_and_force_act_on_the_effector():
    p, L = started(ROBOT)
    p.payload_kg = 50.0
    assert p.truth().mass_kg == ROBOT.mass + 50.0
    t, x = simulate(p, L, 0.05)
    a = 2 * (x[-1, 2] - x[0, 2]) / (t[-1] - t[0]) ** 2
    g_share = 50.0 * ROBOT.gravity / (ROBOT.mass + 50.0 + p._m_end)
    assert abs(a / -g_share - 1.0) < 0.1  # it starts to fall at the added weight's acceleration
    q, L = started(ROBOT)
    q.external_force_N = np.array([300.0, 0.0, 0.0])
    t, x = simulate(q, L, 0.5)
    assert x[-1, 0] - x[0, 0] > 1e-4 and abs(x[-1, 1] - x[0, 1]) < 1e-6


def test_break_cable_swings_on_three_lines():
    p, L = started(ROBOT, pose=ROBOT.start_pose)
    p0 = p.pose_m.copy()
    static = Plant(ROBOT)
    static.break_cable(0)
    rest3 = static.settle(L)  # where three cables hold it at rest
    target = rest3.pose_m
    p.break_cable(0)
    t, x = simulate(p, L, 4.0)
    assert np.all(np.isfinite(x))
    moved = x[-1] - p0
    assert np.linalg.norm(moved) > 0.3
    assert np.dot(moved, target - p0) > 0.5 * np.linalg.norm(moved) * np.linalg.norm(target - p0)
    assert x[:, 2].min() > float(ROBOT.section("workspace")["ground_z_m"])
    speeds = np.linalg.norm(np.diff(x, axis=0), axis=1) / 0.001
    assert speeds.max() > 0.1  # it swings
    T = []
    for _ in range(100):  # one more second: the three lines hold it (one may go slack for a moment)
        for _ in range(10):
            p.step(L, np.zeros(p.n), 0.001)
        T.append(p.truth().tensions_tower_N)
    T = np.array(T)
    assert np.all(T[:, 0] == 0.0)
    # swinging about the three-cable rest: the lines beside the broken one carry ~15.5 kN there, the
    # opposite one ~1.2 kN (static plant); on average over a second of the swing, the same order
    mean = T[:, 1:].mean(axis=0)
    np.testing.assert_allclose(mean[[0, 2]], rest3.tensions_tower_N[[1, 3]], rtol=0.25)
    assert 0.1 * rest3.tensions_tower_N[2] < mean[1] < 3.0 * rest3.tensions_tower_N[2]
    with pytest.raises(IndexError):
        p.break_cable(4)


def test_paid_out_far_the_effector_lands_on_the_pond_bottom():
    p, L0 = started(ROBOT, pose=(0.0, 0.0, 1.0))
    ground = float(ROBOT.section("workspace")["ground_z_m"])
    z = []
    for k in range(6000):  # pay out 3 m at 1 m/s, then hold
        t = k * 0.001
        p.step(L0 + min(t, 3.0), np.full(p.n, 1.0 if t < 3.0 else 0.0), 0.001)
        z.append(p.pose_m[2])
    z = np.array(z)
    assert np.all(np.isfinite(z))
    assert z.min() > ground - 0.05  # it does not fall through
    assert abs(z[-1000:].mean() - ground) < 0.01  # it rests on it
    assert abs(p.velocity_m_s[2]) < 0.01  # (the pad is frictionless: the slack ropes may drag it sideways)


def test_moordyn_prints_nothing():
    code = (
        "import numpy as np\n"
        "from protocol.robot import load_robot\n"
        "from winch_emulator.dynamic_plant import DynamicPlant\n"
        "p = DynamicPlant(load_robot()); L = p.rest_lengths((0, 0, 1)); p.start(L)\n"
        "for k in range(200): p.step(L, np.zeros(4), 0.001)\n"
        "p.break_cable(1)\n"
        "for k in range(200): p.step(L, np.zeros(4), 0.001)\n"
        "p.close()\n"
        "print('done')\n"
    )
    env = dict(os.environ, PYTHONPATH=ROOT)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout == "done\n" and r.stderr == ""


def test_inextensible_cables_are_refused():
    with pytest.raises(ValueError, match="axial_stiffness"):
        DynamicPlant(load_robot(None, ["cable.axial_stiffness_N=inf"]))


# --- the [plant] table -----------------------------------------------------------------------------------


@pytest.mark.parametrize("item, word", [
    ("plant.segments=0", "plant.segments"),
    ("plant.segments=500", "plant.segments"),
    ("plant.segments=2.5", "plant.segments"),
    ("plant.model=\"moored\"", "plant.model"),
    ("plant.damping_ratio=-0.1", "plant.damping_ratio"),
    ("plant.damping_ratio=1.5", "plant.damping_ratio"),
    ("plant.drag_coefficient=-1", "plant.drag_coefficient"),
    ("plant.substep_s=0", "plant.substep_s"),
    ("plant.substep_s=0.5", "plant.substep_s"),
    ("plant.wind=3", "plant.wind"),
])
def test_bad_plant_values_are_refused_naming_the_key(item, word):
    with pytest.raises(InputError, match=word.replace(".", r"\.")):
        load_robot(None, [item])


def test_plant_table_defaults_apply_when_it_is_missing():
    from protocol.robot import plant_parameters, validate

    raw = dict(ROBOT.raw)
    raw.pop("plant", None)
    validate(raw)
    assert plant_parameters(type(ROBOT)(raw, "test")) == {
        "model": "dynamic", "segments": 20, "damping_ratio": 0.02, "drag_coefficient": 1.2,
        "axial_damping_ratio": 0.0, "air_density_kg_m3": 1.225, "substep_s": 0.001}


def test_bad_plant_value_on_the_command_line_exits_2():
    env = dict(os.environ, PYTHONPATH=ROOT)
    r = subprocess.run([sys.executable, "-m", "winch_emulator", "modes", "0", "0", "0", "--set", "plant.segments=-3"],
                       capture_output=True, text=True, env=env, cwd=ROOT, timeout=120)
    assert r.returncode == 2 and "plant.segments" in r.stderr and "Traceback" not in r.stderr


# --- the rig on the dynamic plant ------------------------------------------------------------------------


def _enable(rig):
    for d in rig.drives:
        assert d.request_mode(obj.MODE_CSP) == 0
    for cw in (0x06, 0x07, 0x0F):
        for d in rig.drives:
            d.receive_rpdo(cw, d.position)
        rig.sync()
        rig.advance()
    assert all(d.state == State.OPERATION_ENABLED for d in rig.drives)


def test_rig_builds_the_dynamic_plant_at_rest_and_keeps_the_static_default():
    assert isinstance(Rig(ROBOT).plant, Plant)
    rig = Rig(ROBOT, plant="dynamic", period_s=0.01)
    assert isinstance(rig.plant, DynamicPlant)
    assert np.abs(rig.plant_state.pose_m - np.array(ROBOT.start_pose)).max() < 1e-3
    np.testing.assert_allclose(rig.tensions_N, rig.plant.tower_tensions(), rtol=1e-12)
    np.testing.assert_allclose(rig.plant._lengths, rig.lengths_m(), atol=1e-12)  # started on the drums' lengths
    with pytest.raises(ValueError):
        Rig(ROBOT, plant="moored")


def test_rig_substeps_give_the_drives_the_motion_of_the_static_rig():
    rigs = [Rig(ROBOT, plant="static", period_s=0.01), Rig(ROBOT, plant="dynamic", period_s=0.01)]
    for rig in rigs:
        _enable(rig)
    cpm = rigs[0].scaling.counts_per_metre
    for k in range(60):  # pay out 0.3 m/s on cable 1, haul in on cable 3, for 0.6 s
        for rig in rigs:
            for i, d in enumerate(rig.drives):
                step = {0: 0.003, 2: -0.003}.get(i, 0.0) * cpm
                d.receive_rpdo(0x0F, int(round(d.target + step)) if k else d.position)
            rig.sync()
            rig.advance()
    for a, b in zip(*(r.drives for r in rigs)):
        assert a.x == b.x and a.v == b.v and a.state == b.state
    dyn = rigs[1]
    # the plant was given the drums' lengths (at the start of its last sub-step: within 1 ms of travel)
    L_end = dyn.lengths_m()
    assert np.abs(dyn.plant._lengths - L_end).max() < 0.3 * 0.001 + 1e-9
    assert L_end[0] - rigs[1].plant.rest_lengths(ROBOT.start_pose)[0] > 0.1
    assert np.linalg.norm(dyn.plant_state.pose_m - np.array(ROBOT.start_pose)) > 0.05
    # a fault reaction lasts its configured periods on the dynamic rig as on the static one
    seen = []
    for rig in rigs:
        rig.drives[1].raise_fault(0x7121)
        n = 0
        while rig.drives[1].state == State.FAULT_REACTION_ACTIVE:
            n += 1
            for d in rig.drives:
                d.receive_rpdo(0x0F, d.position)
            rig.sync()
            rig.advance()
        seen.append(n)
    assert seen[0] == seen[1] == ROBOT.section("drive")["fault_reaction_cycles"] + 1


def test_rig_break_cable_hook_breaks_the_moordyn_line():
    rig = Rig(ROBOT, plant="dynamic", period_s=0.01)
    assert rig.write_hook(1, obj.HOOK_BREAK_CABLE, 1) == 0
    assert rig.plant.broken[1]
    for _ in range(100):
        rig.sync()
        rig.advance()
    assert rig.tensions_N[1] == 0.0 and np.all(rig.tensions_N[[0, 2, 3]] > 0)
    assert np.linalg.norm(rig.plant_state.pose_m - np.array(ROBOT.start_pose)) > 0.1


def test_lockstep_run_on_the_dynamic_plant(tmp_path, monkeypatch):
    """A `cablebot run` on the embedded rig (lockstep) with the dynamic plant under it."""
    from controller.commands.run import run_embedded
    from controller.loop.runner import RunOptions

    seen = {}

    def hooks(rig, adapter, ctl):
        seen["plant"] = rig.plant

    opts = RunOptions(rate_hz=100.0, duration_s=4.0, paced=False, realtime=False, log_dir=str(tmp_path), run_id="dyn")
    # (run_embedded passes its plant= to the rig: "dynamic" explicitly since the scenarios merge)
    summary, ctl = run_embedded(ROBOT, opts, rig_hooks=hooks, plant="dynamic")
    assert isinstance(seen["plant"], DynamicPlant)
    assert summary["stop_reason"] == "finished", summary.get("stop_reason")
    assert seen["plant"].time_s > 3.9
    err = summary["tracking_error_mm"]
    assert math.isfinite(err["rms"]) and 0.0 < err["rms"] < 200.0  # tens of mm with today's controller
