"""The cycle compute: IPK rounds at the loop's tolerance, and a clean stdout on the cycle path."""

import json
import subprocess
import sys

import numpy as np
import pytest

from controller.loop.cycle import ControlCycle, CycleConfig
from controller.loop.trajectory import load_trajectory
from protocol.robot import load_robot

ROBOT = load_robot()


def _run(cfg, n):
    cyc = ControlCycle(ROBOT, cfg)
    traj = load_trajectory("thesis").with_start(cyc.start_pose)
    counts = [int(round(v * cyc.cpm)) for v in cyc.ipk.solve(cyc.start_pose).lengths_m]
    cyc.set_reference(counts)
    cyc.start_motion(0.0, traj)
    pos, ten = list(counts), [0] * cyc.n
    outer, status, L = [], [], []
    for k in range(n):
        cyc.compute(k / cfg.rate_hz, pos, ten)
        pos[:] = cyc.target_counts
        T = cyc.last_res.tensions_tower_N
        ten[:] = [int(round(float(t) / cyc.res_N)) for t in T]
        outer.append(cyc.ipk_outer)
        status.append(cyc.ipk_status)
        L.append(cyc.length_cmd.copy())
    return np.array(outer), np.array(status), np.array(L)


def test_one_ipk_round_per_cycle_at_the_loops_tolerance_commands_the_converged_lengths():
    n = 400  # 4 s at 100 Hz: the start of the path, accelerating
    o1, s1, L1 = _run(CycleConfig(rate_hz=100.0), n)
    # (1e-7 N is below what the loop's piqp tolerances leave, ~1e-5 N: tightened with them)
    o2, s2, L2 = _run(CycleConfig(rate_hz=100.0, ipk_tol_N=1e-7, qp_eps_abs=1e-9, qp_eps_rel=1e-12), n)
    assert (s1 == 0).all() and (s2 == 0).all()
    assert (o1 == 1).mean() > 0.95 and o2.max() >= 2
    assert np.abs(L1 - L2).max() < 5e-6  # m: what the second round would have changed


@pytest.mark.slow
def test_thesis_run_json_on_stdout_parses(tmp_path):
    out = subprocess.run([sys.executable, "-m", "controller", "run", "--method", "thesis", "--lockstep",
                          "--duration", "3", "--json", "--no-realtime", "--log-dir", str(tmp_path)],
                         capture_output=True, text=True, cwd=str(tmp_path), timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    summary = json.loads(out.stdout)  # nothing but the JSON (no LAPACK warnings, no prints)
    assert summary["method"] == "thesis" and summary["stop_reason"] == "finished"
