"""Scenario events act at their time: on the rig alone (period by period) and on `cablebot run`'s
embedded rig in lockstep (the controller sees them in cycles.csv and its faults).

Time counts from the first period in which every drive is in OPERATION ENABLED; an event at ``at_s``
takes effect in the period that ends at ``at_s`` (ScenarioPlayer's docstring).
"""

import csv
from pathlib import Path

import numpy as np
import pytest

from controller.commands.run import run_embedded
from controller.loop.runner import RunOptions
from protocol import objects as obj
from protocol.cia402 import State
from protocol.robot import load_robot
from winch_emulator.rig import Rig
from winch_emulator.scenario import ScenarioPlayer, parse_scenario

ROBOT = load_robot()
DT = 0.01


def _rig(text: str, plant="static") -> Rig:
    rig = Rig(ROBOT, plant=plant, seed=3, period_s=DT)
    rig.scenario = ScenarioPlayer(parse_scenario(text, ROBOT))
    return rig


def _cycle(rig: Rig, cw: int) -> None:
    for d in rig.drives:
        d.receive_rpdo(cw, d.position)
    rig.sync()
    rig.advance()


def _enable(rig: Rig) -> None:
    for d in rig.drives:
        d.request_mode(obj.MODE_CSP)
    for cw in (0x06, 0x07, 0x0F):
        _cycle(rig, cw)
    assert all(d.state == State.OPERATION_ENABLED for d in rig.drives)
    assert rig.scenario.t_enabled_s is not None


def _run_to(rig: Rig, t_s: float) -> None:
    """Periods until the scenario clock has reached t_s (the end of the last period)."""
    while not rig.scenario.t_s >= t_s - 1e-9:
        _cycle(rig, 0x0F)


def _event(kind: str, at: float, **kw) -> str:
    lines = [f"[[event]]", f"at_s = {at}", f'kind = "{kind}"'] + [f"{k} = {v}" for k, v in kw.items()]
    return "\n".join(lines) + "\n"


def test_the_clock_starts_when_every_drive_is_enabled():
    rig = _rig(_event("stop-heartbeat", 0.0))
    for _ in range(20):
        _cycle(rig, 0x06)  # READY TO SWITCH ON only
    assert rig.scenario.t_enabled_s is None and not any(h.heartbeat_stopped for h in rig.hooks)
    for cw in (0x07, 0x0F):
        _cycle(rig, cw)
    assert rig.scenario.t_enabled_s == pytest.approx(rig.time_s - DT)  # the period after the enabling SYNC
    assert all(h.heartbeat_stopped for h in rig.hooks)  # at_s = 0: in that very period


FAULTS = [
    ("break-cable", {"node": 2}, lambda rig: rig.hooks[1].cable_broken and rig.tensions_N[1] == 0.0
     and rig.plant.broken[1] and pdo_tension(rig, 1) == 0),
    ("freeze-encoder", {"node": 3}, lambda rig: rig.encoders[2].frozen and not rig.encoders[0].frozen),
    ("stop-heartbeat", {}, lambda rig: all(h.heartbeat_stopped for h in rig.hooks)),
    ("raise-fault", {"node": 1, "code": "0x2310"},
     lambda rig: rig.drives[0].state in (State.FAULT_REACTION_ACTIVE, State.FAULT) and 0x2310 in rig.drives[0].errors
     and rig.drives[1].state == State.OPERATION_ENABLED),
    ("drop-tpdo", {"share": 1.0}, lambda rig: all(rig.tpdo_payload(i) is None for i in range(rig.n))),
    ("delay-tpdo", {"node": 4, "cycles": 2}, lambda rig: rig.hooks[3].delay_cycles == 2 and rig.hooks[2].delay_cycles == 0),
]


def pdo_tension(rig: Rig, i: int) -> int:
    from protocol import pdo

    return pdo.decode_tpdo1(rig.tpdo_payload(i)).tension


@pytest.mark.parametrize("kind, kw, fired", FAULTS, ids=[f[0] for f in FAULTS])
def test_each_fault_hook_fires_in_the_period_of_its_time(kind, kw, fired):
    rig = _rig(_event(kind, 0.5, **kw))
    _enable(rig)
    _run_to(rig, 0.49)
    assert not rig.scenario.fired
    assert not fired(rig)
    _cycle(rig, 0x0F)  # the period ending at 0.50 s
    assert abs(rig.scenario.t_s - 0.5) < 1e-9
    assert [f.event.kind for f in rig.scenario.fired] == [kind]
    assert all(code == 0 for code in rig.scenario.fired[0].aborts.values())
    assert fired(rig)


def test_a_payload_step_and_ramp_reach_the_plants_truth_at_their_time():
    rig = _rig(_event("payload", 0.3, mass_kg=100.0) + _event("payload", 0.5, mass_kg=-40.0, ramp_s=0.2))
    _enable(rig)
    z0 = rig.plant.truth().pose_m[2]
    _run_to(rig, 0.29)
    assert rig.plant.truth().mass_kg == pytest.approx(258.6)
    _cycle(rig, 0x0F)
    t = rig.plant.truth()
    assert t.mass_kg == pytest.approx(358.6) and rig.plant.payload_kg == pytest.approx(100.0)
    assert t.pose_m[2] < z0 - 0.1  # 100 kg more: the static plant sags ~123 mm at the start pose
    _run_to(rig, 0.6)
    assert rig.plant.truth().mass_kg == pytest.approx(358.6 - 20.0)  # half way down the ramp
    _run_to(rig, 0.8)
    assert rig.plant.truth().mass_kg == pytest.approx(318.6)
    assert sum(rig.plant.truth().tensions_tower_N) > sum(Rig(ROBOT, period_s=DT).tensions_N)


def test_a_force_moves_the_platform_for_its_duration():
    rig = _rig(_event("force", 0.2, force_N=[3000.0, 0.0, 0.0], duration_s=0.3))
    _enable(rig)
    x0 = rig.plant.truth().pose_m[0]
    _run_to(rig, 0.19)
    assert rig.plant.truth().pose_m[0] == pytest.approx(x0, abs=1e-6)
    _run_to(rig, 0.2)
    assert np.allclose(rig.plant.external_force_N, [3000.0, 0.0, 0.0])
    assert rig.plant.truth().pose_m[0] > x0 + 0.005  # pushed along +x (~10 mm at 3 kN)
    _run_to(rig, 0.5)
    assert np.allclose(rig.plant.external_force_N, 0.0)
    assert rig.plant.truth().pose_m[0] == pytest.approx(x0, abs=1e-6)


# --- on cablebot run's embedded rig (lockstep), the controller in the loop ---------------------------


def _opts(tmp_path, **kw):
    base = dict(rate_hz=100.0, duration_s=2.5, paced=False, realtime=False, log_dir=str(tmp_path), run_id="run")
    base.update(kw)
    return RunOptions(**base)


def _rows(run_dir):
    with open(Path(run_dir) / "cycles.csv") as f:
        rows = list(csv.DictReader(f))
    return rows


def _motion_t(rows):
    """cycles.csv's t_s of each row, from the first running cycle (the scenario's zero, +- a period)."""
    t0 = next(float(r["t_s"]) for r in rows if r["phase"] == "1")
    return [(float(r["t_s"]) - t0, r) for r in rows]


def test_payload_and_force_on_the_embedded_rig(tmp_path):
    text = (_event("force", 0.5, force_N=[3000.0, 0.0, 0.0], duration_s=0.5)
            + _event("payload", 1.5, mass_kg=100.0))
    sc = parse_scenario(text, ROBOT)
    summary, ctl = run_embedded(ROBOT, _opts(tmp_path), scenario=sc)
    assert summary["stop_reason"] == "finished" and summary["plant"] == "static"
    assert summary["mass_true_kg"]["final"] == pytest.approx(358.6)
    rows = _motion_t(_rows(summary["run_dir"]))
    running = [(t, r) for t, r in rows if r["phase"] == "1"]
    mass = [(t, float(r["mass_true_kg"])) for t, r in running]
    assert all(m == pytest.approx(258.6) for t, m in mass if t < 1.5 - 0.02)
    assert all(m == pytest.approx(358.6) for t, m in mass if t > 1.5 + 0.02)
    err = [(t, float(r["tracking_error_mm"])) for t, r in running]
    before = max(e for t, e in err if t < 0.5 - 0.05)
    during = max(e for t, e in err if 0.5 + 0.05 < t < 1.0)
    after = max(e for t, e in err if 1.1 < t < 1.5 - 0.05)
    assert before < 1.0 and during > 5.0 and after < 1.0, (before, during, after)
    # the heavier robot's tower tensions, in cycles.csv's truth
    tt = lambda r: sum(float(r[f"tension_true_{i}"]) for i in range(1, 5))  # noqa: E731
    assert np.mean([tt(r) for t, r in running if t > 1.7]) > np.mean([tt(r) for t, r in running if t < 0.4]) + 500
    import json

    run = json.loads((Path(summary["run_dir"]) / "run.json").read_text())
    assert run["scenario"]["events"][1]["kind"] == "payload" and run["plant"] == "static"


def test_a_raised_fault_stops_the_run_at_its_time(tmp_path):
    sc = parse_scenario(_event("raise-fault", 0.5, node=2, code="0x2310"), ROBOT)
    hooks = {}
    summary, ctl = run_embedded(ROBOT, _opts(tmp_path, duration_s=2.0), scenario=sc,
                                rig_hooks=lambda rig, adapter, c: hooks.setdefault("rig", rig))
    assert summary["stop_reason"] == "fault"
    assert summary["faults"][0]["node"] == 2
    rows = _rows(summary["run_dir"])
    k0 = next(int(r["cycle"]) for r in rows if r["phase"] == "1")
    # the fault is in the TPDO of the SYNC after the period it was raised in: 50 or 51 cycles after
    assert 49 <= summary["faults"][0]["cycle"] - k0 <= 52, (summary["faults"][0], k0)
    fired = hooks["rig"].scenario.fired
    assert [f.event.kind for f in fired] == ["raise-fault"] and abs(fired[0].t_s - 0.5) < 1e-9


def test_a_broken_cable_reads_zero_from_its_time(tmp_path):
    sc = parse_scenario(_event("break-cable", 0.4, node=3), ROBOT)
    summary, ctl = run_embedded(ROBOT, _opts(tmp_path, duration_s=1.5), scenario=sc)
    rows = _motion_t(_rows(summary["run_dir"]))
    meas = [(t, float(r["tension_meas_3"] or "nan"), float(r["tension_true_3"] or "nan")) for t, r in rows if t >= 0]
    assert all(m > 1000 for t, m, _ in meas if t < 0.4 - 0.03)
    # (the safety supervision quick-stops the run a cycle or two after the break: few rows follow)
    later = [(m, tr) for t, m, tr in meas if t > 0.4 + 0.015 and m == m]
    assert later and all(m == 0.0 and tr == 0.0 for m, tr in later)


# --- the dynamic plant (MoorDyn): the same events through the same rig --------------------------------


def _hold(rig: Rig, seconds: float) -> None:
    for _ in range(int(round(seconds / DT))):
        _cycle(rig, 0x0F)


def test_dynamic_plant_payload_reaches_the_truth_at_its_time_and_the_platform_sinks():
    rig = _rig(_event("payload", 0.2, mass_kg=100.0), plant="dynamic")
    _enable(rig)
    z0 = rig.plant.truth().pose_m[2]
    _run_to(rig, 0.19)
    assert rig.plant.truth().mass_kg == pytest.approx(258.6)
    _cycle(rig, 0x0F)
    assert rig.plant.truth().mass_kg == pytest.approx(358.6)
    _hold(rig, 1.0)
    assert rig.plant.truth().pose_m[2] < z0 - 0.05  # the static plant's sag is 123 mm: on its way there


def test_dynamic_plant_force_pushes_the_platform():
    rig = _rig(_event("force", 0.2, force_N=[3000.0, 0.0, 0.0], duration_s=0.5), plant="dynamic")
    _enable(rig)
    x0 = rig.plant.truth().pose_m[0]
    _run_to(rig, 0.19)
    assert abs(rig.plant.truth().pose_m[0] - x0) < 1e-4  # at rest before
    _run_to(rig, 0.7)
    assert rig.plant.truth().pose_m[0] > x0 + 0.005  # F/k = 3000 N / 2.26e5 N/m = 13 mm, with inertia
    assert np.allclose(rig.plant.external_force_N, 0.0)  # and released at 0.7 s


def test_dynamic_plant_cable_break_is_the_plants_line_break():
    rig = _rig(_event("break-cable", 0.1, node=4), plant="dynamic")
    _enable(rig)
    p0 = rig.plant.truth().pose_m
    _run_to(rig, 0.09)
    assert rig.plant.truth().tensions_tower_N[3] > 10_000
    _run_to(rig, 0.1)
    for _ in range(30):
        _cycle(rig, 0x0F)
        t = rig.plant.truth()
        assert rig.hooks[3].cable_broken and rig.tensions_N[3] == 0.0
        assert t.tensions_tower_N[3] == pytest.approx(0.0, abs=1e-6)
        assert t.tensions_tower_N[:3].sum() > 10_000  # it hangs on the other three (one may go slack as it swings)
    assert np.linalg.norm(rig.plant.truth().pose_m - p0) > 0.1  # and swings away (0.17 m after 0.3 s)


def test_cablebot_run_json_on_the_dynamic_plant(tmp_path, capsys):
    import json

    from controller.cli import main

    code = main(["run", "--lockstep", "--duration", "1", "--json", "--no-report", "--log-dir", str(tmp_path)])
    out = capsys.readouterr()
    assert code == 0, out.err
    summary = json.loads(out.out)  # nothing of MoorDyn on stdout
    assert summary["plant"] == "dynamic" and summary["mass_true_kg"]["final"] == pytest.approx(258.6)
