"""Unit tests of the safety supervision (controller/loop/safety.py), the TPDO plausibility of the
listener (controller/loop/can_io.py), the description keys and the exit codes."""

import math
import tomllib
from importlib import resources
from types import SimpleNamespace

import can
import numpy as np
import pytest

from controller.commands.run import exit_code
from controller.loop.can_io import CanIO
from controller.loop.safety import CapacityTable, SafetyLimits, SafetyMonitor, static_mass_kg
from controller.loop.supervision import FAULT_KINDS, SAFETY_KINDS, DriveGroup, Fault
from controller.loop.trajectory import load_trajectory
from controller.mechanics.ipk import make_ipk
from controller.mechanics.model import RobotModel
from protocol import cia402
from protocol.errors import InputError
from protocol.robot import SAFETY_DEFAULTS, load_robot

ROBOT = load_robot()
PERIOD = 0.01


def test_packaged_descriptions_set_every_safety_key_to_the_documented_default():
    # (but the break-safe map: one robot's own, packaged for the thesis robot, none in the template)
    for path, map_ in (("protocol/robots/thesis.toml", "thesis_break_safe.csv"), ("controller/deploy/robot.toml", "")):
        raw = tomllib.loads(open(path).read())
        assert raw["safety"].pop("break_safe_map") == map_, path
        assert raw["safety"] == {k: v for k, v in SAFETY_DEFAULTS.items() if k != "break_safe_map"}, path
        assert raw["tension"]["slack_N"] < raw["tension"]["min_N"] < raw["tension"]["max_N"] < math.inf
    # the rope: 0.356 x 20^2 x 1960 N = 279 kN, coefficient of utilisation 5
    assert ROBOT.tension_max == pytest.approx(0.356 * 20**2 * 1960 / 5, rel=0.002)


def test_a_description_without_the_safety_keys_gets_the_defaults():
    text = resources.files("protocol.robots").joinpath("thesis.toml").read_text()
    start = text.index("\n[safety]")
    end = text.index("\n# One table per cable")
    old = text[:start] + text[end:]
    old = old.replace("slack_N = 1500.0", "")
    import tempfile, os
    with tempfile.NamedTemporaryFile("w", suffix=".toml", delete=False) as f:
        f.write(old)
    try:
        r = load_robot(f.name)
    finally:
        os.unlink(f.name)
    assert r.raw["safety"] == SAFETY_DEFAULTS and r.raw["tension"]["slack_N"] == 1500.0


@pytest.mark.parametrize("setting, key", [
    ("tension.slack_N=3000", "tension.slack_N"),        # above min_N
    ("safety.encoder_tolerance_m=0", "safety.encoder_tolerance_m"),
    ("safety.tpdo_reject_limit=1.5", "safety.tpdo_reject_limit"),
    ("safety.nonsense=1", "safety.nonsense"),
])
def test_bad_safety_keys_are_refused_naming_the_key(setting, key):
    with pytest.raises(InputError, match=key.replace(".", r"\.")):
        load_robot(overrides=[setting])


def test_limits_in_cycles_and_counts():
    lim = SafetyLimits.from_robot(ROBOT, PERIOD)
    assert (lim.slack_cycles, lim.overload_cycles, lim.break_cycles, lim.encoder_cycles) == (10, 5, 2, 10)
    assert lim.estimator_window_cycles == 50
    # chi-square bound of the window mean (3 dof x 50 samples) at 1e-6 is 4.94, times estimator_nis_scale (10)
    from scipy.stats import chi2
    assert lim.estimator_bound == pytest.approx(10.0 * chi2.isf(1e-6, 150) / 50)
    cpm = 65536 / (2 * math.pi * 0.25)
    assert lim.clamp_step_counts == pytest.approx(1.0 * PERIOD * cpm)
    assert lim.max_step_counts == pytest.approx(1.5 * 1.0 * PERIOD * cpm)
    # at 4 Hz every debounce is at least one cycle
    slow = SafetyLimits.from_robot(ROBOT, 0.25)
    assert slow.break_cycles == 1 and slow.overload_cycles == 1


def _fake(n=4):
    io = SimpleNamespace(tpdo_rejected=[0] * n, tpdo_cycle=[0] * n, statusword=[0] * n, position=[0] * n,
                         tpdo_bad_length=[0] * n, bad_frames=0)
    cyc = SimpleNamespace(tensions=np.full(n, 10000.0), estimator=SimpleNamespace(nis=0.5), last_res=None)
    return io, cyc


def _run(mon, io, cyc, cycles, start=0, running=True, before=None):
    sw = cia402.STATE_STATUSWORD[cia402.State.OPERATION_ENABLED] | cia402.SW_FOLLOWS_COMMAND
    for k in range(start, start + cycles):
        for i in range(mon.n):
            io.tpdo_cycle[i] = k
            io.statusword[i] = sw
        if before:
            before(k)
        det = mon.step(k, running, io, cyc, 0.0)
        mon.record_targets(k, mon.clamp([io.position[i] for i in range(mon.n)], running))
        if det is not None:
            return k, det
    return None, None


def test_a_collapse_below_slack_is_a_cable_break_after_its_debounce():
    lim = SafetyLimits.from_robot(ROBOT, PERIOD)
    mon = SafetyMonitor([1, 2, 3, 4], lim)
    io, cyc = _fake()
    assert _run(mon, io, cyc, 50) == (None, None)

    def brk(k):
        cyc.tensions[1] = 0.0
    k, det = _run(mon, io, cyc, 20, start=50, before=brk)
    assert det[0] == "cable-break" and det[1] == 2 and k == 50 + lim.break_cycles - 1


def test_a_slow_fall_below_slack_is_slack_not_a_break_and_a_missed_tpdo_does_not_count():
    lim = SafetyLimits.from_robot(ROBOT, PERIOD)
    mon = SafetyMonitor([1, 2, 3, 4], lim)
    io, cyc = _fake()
    cyc.tensions[2] = 2000.0   # below the "taut" midpoint (2018 N): a later fall is no collapse
    _run(mon, io, cyc, 30)

    def low(k):
        cyc.tensions[2] = 1400.0
        if k == 35:
            io.tpdo_cycle[2] = k - 1   # this cycle's TPDO of drive 3 was lost
    k, det = _run(mon, io, cyc, 40, start=30, before=low)
    assert det[0] == "slack" and det[1] == 3
    assert k == 30 + lim.slack_cycles  # one sample missing: one cycle later


def test_overload_after_its_debounce():
    lim = SafetyLimits.from_robot(ROBOT, PERIOD)
    mon = SafetyMonitor([1, 2, 3, 4], lim)
    io, cyc = _fake()

    def high(k):
        cyc.tensions[3] = lim.max_N + 1.0 if k != 12 else lim.max_N - 1.0  # one sample back under
    k, det = _run(mon, io, cyc, 40, start=10, before=high)
    assert det[0] == "overload" and det[1] == 4 and k == 13 + lim.overload_cycles - 1


def test_a_frozen_encoder_of_a_following_drive_is_named():
    lim = SafetyLimits.from_robot(ROBOT, PERIOD)
    mon = SafetyMonitor([1, 2, 3, 4], lim)
    io, cyc = _fake()
    pos = [0, 0, 0, 0]

    def move(k):
        # targets ramp at 3 counts per cycle (0.07 mm/cycle, 7 mm/s); the drive follows 2 cycles late
        for i in range(4):
            pos[i] = 3 * (k - 2)
            io.position[i] = pos[i] if not (i == 0 and k >= 40) else 3 * (40 - 2)

    def targets(k):
        move(k)
        mon_targets[:] = [3 * k] * 4
    mon_targets = [0] * 4
    sw = cia402.STATE_STATUSWORD[cia402.State.OPERATION_ENABLED] | cia402.SW_FOLLOWS_COMMAND
    found = None
    for k in range(0, 200):
        targets(k)
        for i in range(4):
            io.tpdo_cycle[i] = k
            io.statusword[i] = sw
        det = mon.step(k, True, io, cyc, 0.0)
        mon.record_targets(k, mon_targets)
        if det:
            found = (k, det)
            break
    assert found is not None
    k, det = found
    assert det[0] == "encoder" and det[1] == 1
    # frozen from cycle 41 on (the first repeated count); 0.5 mm of target motion = 21 counts = 7 cycles
    assert 41 + lim.encoder_cycles - 1 <= k <= 41 + lim.encoder_cycles + 8


def test_a_drive_not_following_is_not_blamed_for_a_standing_encoder():
    lim = SafetyLimits.from_robot(ROBOT, PERIOD)
    mon = SafetyMonitor([1, 2, 3, 4], lim)
    io, cyc = _fake()
    for k in range(100):
        for i in range(4):
            io.tpdo_cycle[i] = k
            io.statusword[i] = cia402.STATE_STATUSWORD[cia402.State.QUICK_STOP_ACTIVE]
        assert mon.step(k, True, io, cyc, 0.0) is None
        mon.record_targets(k, [3 * k] * 4)


def test_estimator_window_over_its_bound_is_run_wide_unless_a_drive_shows_a_symptom():
    lim = SafetyLimits.from_robot(ROBOT, PERIOD)
    mon = SafetyMonitor([1, 2, 3, 4], lim)
    io, cyc = _fake()
    _run(mon, io, cyc, 60)
    cyc.estimator.nis = 10 * lim.estimator_bound
    k, det = _run(mon, io, cyc, 200, start=60)
    assert det[0] == "estimator" and det[1] == 0
    # with a drive's load cell low meanwhile, the drive is named (cable break: low + estimator)
    mon = SafetyMonitor([1, 2, 3, 4], lim)
    io, cyc = _fake()
    _run(mon, io, cyc, 60)
    cyc.estimator.nis = 10 * lim.estimator_bound
    cyc.tensions[0] = 1000.0
    k2, det = _run(mon, io, cyc, 200, start=60)
    assert det[1] == 1 and det[0] in ("cable-break", "slack")


def test_tpdo_rejections_within_the_window_fault_that_drive():
    lim = SafetyLimits.from_robot(ROBOT, PERIOD)
    mon = SafetyMonitor([1, 2, 3, 4], lim)
    io, cyc = _fake()

    def reject(k):
        if k % 3 == 0:
            io.tpdo_rejected[2] += 1
    k, det = _run(mon, io, cyc, 100, before=reject)
    assert det[0] == "tpdo" and det[1] == 3 and k == 3 * (lim.reject_limit - 1)


def test_the_clamp_limits_steps_to_the_drives_speed_and_acceleration():
    lim = SafetyLimits.from_robot(ROBOT, PERIOD)
    mon = SafetyMonitor([1, 2, 3, 4], lim)
    mon.clamp([1000] * 4, True)            # first call: the reference
    out = list(mon.clamp([1000, 1000 + 10**7, 1000 - 10**7, 1005], True))
    assert out[0] == 1000 and out[3] == 1005
    assert abs(out[1] - 1000) <= lim.clamp_accel_counts + 2 and out[1] > 1000
    prev = out[1]
    steps = [out[1] - 1000]
    for _ in range(300):
        o = mon.clamp([10**7] * 4, True)[1]
        steps.append(o - prev)
        prev = o
    assert max(steps) <= lim.clamp_step_counts + 1
    assert max(np.diff([0] + steps)) <= lim.clamp_accel_counts + 2
    assert mon.clamped > 0
    # stop phases pass through (the drives ramp down on their own)
    assert mon.clamp([5, 5, 5, 5], False) == [5, 5, 5, 5]


def test_the_listener_drops_wrong_lengths_and_rejects_impossible_jumps():
    bus = can.Bus(interface="virtual", channel="safety-unit")
    io = CanIO(bus, [1, 2, 3, 4], 127)
    io.set_plausibility(max_step_counts=600, max_rise_units=20000, rise_floor_units=50)
    lst = io.listener

    def tpdo(node, sw, pos, ten, dlc=8):
        data = sw.to_bytes(2, "little") + pos.to_bytes(4, "little", signed=True) + ten.to_bytes(2, "little")
        lst.on_message_received(can.Message(arbitration_id=0x180 + node, data=data[:dlc], is_extended_id=False))

    io.begin_cycle(0)
    tpdo(2, 0x1237, 100000, 10000)
    assert io.position[1] == 100000 and io.tpdo_accepted[1] == 1
    io.begin_cycle(1)
    tpdo(2, 0x1237, 100000 + 5000, 10000)        # 5000 counts in one cycle: impossible
    tpdo(2, 0x1237, 100300, 60000)               # +50 kN in a cycle: impossible
    tpdo(2, 0x1237, 100300, 10000, dlc=5)        # wrong length
    assert io.position[1] == 100000 and io.tension[1] == 10000
    assert io.tpdo_rejected[1] == 2 and io.tpdo_bad_length[1] == 1
    tpdo(2, 0x1237, 100300, 0)                   # a fall to 0 (a break) is physical
    assert io.position[1] == 100300 and io.tension[1] == 0
    io.begin_cycle(5)                            # four cycles later: four periods of motion allowed
    tpdo(2, 0x1237, 100300 + 2000, 0)
    assert io.position[1] == 102300
    bus.shutdown()


def test_static_mass_from_the_tensions_of_the_model_is_the_model_mass():
    model = RobotModel.from_description(ROBOT)
    ipk = make_ipk(model, "consistent")
    for pose in ((0.0, 0.0, 1.0), (-3.0, -4.0, 2.0), (20.0, 10.0, 1.5)):
        res = ipk.solve(np.array(pose))
        assert static_mass_kg(res, res.tensions_tower_N, model) == pytest.approx(model.mass, rel=1e-6)
        # 10 % more tension in every cable reads heavier
        assert static_mass_kg(res, 1.1 * res.tensions_tower_N, model) > 1.3 * model.mass


def test_capacity_table_of_the_thesis_path():
    model = RobotModel.from_description(ROBOT)
    traj = load_trajectory("thesis").with_start(ROBOT.start_pose)
    cap = CapacityTable(model, "consistent", traj)
    m, j = cap.remaining(0.0)
    # a sample of the path is infeasible just above its capacity, feasible at it
    p = cap.poses[j]
    for mass, ok in ((m, True), (m * 1.03, False)):
        mm = model.replace(mass=mass)
        T = make_ipk(mm, "consistent", max_iter=40).solve(p).tensions_N
        assert (T.max() <= model.Tmax + 1e-3) == ok
    assert 1000.0 < m < 5000.0 and "waypoint" in cap.describe(j)
    # the remaining capacity never decreases along the path (a suffix minimum)
    caps = [cap.remaining(t)[0] for t in np.linspace(0, traj.duration_s, 50)]
    assert all(b >= a for a, b in zip(caps, caps[1:]))
    # without an upper bound there is nothing to check
    free = CapacityTable(model.replace(Tmax=math.inf), "consistent", traj)
    assert not free.bounded and free.remaining(0.0)[0] == math.inf


def test_fault_entries_carry_kind_node_reason_and_the_exit_code_follows_the_kind():
    g = DriveGroup([1, 2, 3, 4])
    g.phase = "running"
    g.quick_stop_all(7, "drive 2: cable break: ...", 2, "cable-break")
    g.refresh_controlwords(7)
    assert all(not cw & cia402.CW_QUICK_STOP for cw in g.controlword)
    d = g.faults[0].to_dict()
    assert d == {"cycle": 7, "node": 2, "kind": "cable-break", "reason": "drive 2: cable break: ..."}
    assert Fault(1, 0, "x", "estimator").to_dict()["node"] is None
    assert set(SAFETY_KINDS) <= set(FAULT_KINDS)
    assert exit_code({"stop_reason": "fault", "faults": [d]}) == 3
    assert exit_code({"stop_reason": "fault", "faults": [{"kind": "heartbeat", "reason": ""}]}) == 1
    assert exit_code({"stop_reason": "finished", "faults": []}) == 0
    assert exit_code({"stop_reason": "refused", "faults": [{"kind": "capacity", "reason": "r"}]}) == 3


def test_the_capacity_mass_is_the_larger_of_the_load_cells_balance_and_the_estimate():
    model = RobotModel.from_description(ROBOT)
    res = make_ipk(model, "consistent").solve(np.array([0.0, 0.0, 1.0]))
    mon = SafetyMonitor([1, 2, 3, 4], SafetyLimits.from_robot(ROBOT, PERIOD), model)
    cyc = SimpleNamespace(tensions=np.array(res.tensions_tower_N), last_res=res, estimator=SimpleNamespace())
    assert mon.mass_now(cyc) == pytest.approx(model.mass, rel=1e-6)        # no estimate: the balance
    cyc.estimator.mass_estimate = model.mass                                 # --mass-estimation off: the constant
    cyc.tensions = 1.2 * cyc.tensions                                        # ... while a payload loads the cells
    assert mon.mass_now(cyc) > 1.2 * model.mass
    cyc.estimator.mass_estimate = 5 * model.mass                             # an estimate above the balance
    assert mon.mass_now(cyc) == 5 * model.mass
