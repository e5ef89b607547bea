"""The run folder's record schema: the single source of truth shared by the recorder and the report.

A run folder ``logs/<run id>/`` holds:

- ``run.json``: one object with the keys of :data:`RUN_JSON_KEYS` (configuration, budgets, the
  controller's robot description and, on the embedded rig, the plant's, versions, machine, real-time
  settings granted, summary).
- ``cycles.csv``: one row per executed control cycle, columns :data:`CYCLE_COLUMNS` (header row first).
  Times are microseconds of ``time.perf_counter_ns`` differences; poses are metres in frame {A};
  tensions newtons; lengths metres (unstretched, paid-out). Missing values are empty cells (NaN).
- ``events.jsonl``: one JSON object per line with the keys of :data:`EVENT_KEYS`; ``kind`` is one of
  :data:`EVENT_KINDS`.
- ``can.log``: the CAN frames the controller sent and received, in candump ``-l`` format
  (``(1700000000.123456) vcan0 181#3706000000000000``), written by python-can's ``can.Logger``.
"""

from __future__ import annotations

#: Stages of one cycle, in order (read -> estimate -> plan -> allocate -> IPK -> write -> safety: the
#: supervision of this cycle's readings and estimate and the clamp of the targets it sends).
STAGES = ("read", "estimate", "plan", "allocate", "ipk", "write", "safety")


def _per_cable(prefix: str, n: int) -> list[str]:
    return [f"{prefix}{i}" for i in range(1, n + 1)]


def cycle_columns(n_cables: int = 4) -> list[str]:
    """Column names of ``cycles.csv`` for a robot with ``n_cables`` cables."""
    cols = [
        "cycle",            # index of the executed cycle, from 0
        "period_index",     # index on the phase grid (cycle + skipped periods so far)
        "t_s",              # deadline of this cycle, s since the start of the cyclic phase
        "lateness_us",      # wake-up minus absolute deadline (cyclictest's latency)
        "skipped",          # periods skipped before this cycle because of an overrun
    ]
    cols += [f"t_{s}_us" for s in STAGES]
    cols += ["t_cycle_us"]  # compute time read -> end of the safety stage (the targets are final)
    cols += [
        "ipk_iterations_max",   # largest per-cable Newton iteration count this cycle
        "ipk_iterations_sum",   # sum over cables
        "ipk_residual",         # equilibrium residual of the IPK solution, N
        "ipk_status",           # 0 accepted (equilibrium residual within the loop's CycleConfig.ipk_tol_N), else failed / capped (the previous lengths were held)
        "fpk_iterations",
        "fpk_residual",
        "qp_iterations",
        "qp_status",            # piqp status (1 solved, -1 max iterations, ...)
        "qp_residual",          # |A T - b| of the accepted tensions, N
        "qp_fallback",          # 1 when the exact one-redundancy solution replaced the QP
        "nis",                  # normalised innovation squared of the Kalman update
        "mass_est_kg",          # end-effector mass estimate, kg (--mass-estimation on; off: the model's mass)
        "mass_weighed_kg",      # the mass weighed from the load cells' biases, kg (--weighing rope-modes; else empty)
        "frames_tx", "frames_rx", "bus_bits",  # frames and bits (worst-case stuffing) of this cycle
    ]
    cols += ["desired_x", "desired_y", "desired_z"]
    cols += ["est_x", "est_y", "est_z"]
    cols += ["true_x", "true_y", "true_z"]  # plant truth when known (embedded rig), else empty
    cols += ["true_vx", "true_vy", "true_vz"]  # the plant's velocity, m/s (embedded rig), else empty
    cols += _per_cable("tension_cmd_", n_cables)   # allocated (largest along the cable), N
    cols += _per_cable("tension_meas_", n_cables)  # load-cell reading at the tower, N
    cols += _per_cable("tension_true_", n_cables)  # the plant's true tension at the tower, N (embedded rig)
    cols += _per_cable("length_cmd_", n_cables)    # commanded unstretched length, m
    cols += _per_cable("length_meas_", n_cables)   # length from the encoder, m
    cols += _per_cable("tpdo_age_", n_cables)      # cycles since the drive's last TPDO
    cols += _per_cable("state_", n_cables)         # CiA 402 state code of each drive (protocol.cia402)
    cols += [
        "t_wait_us",            # waiting for this cycle's TPDOs (not compute; not in t_cycle_us)
        "tracking_error_mm",    # |true - desired| when the truth is known, mm
        "pose_error_mm",        # |estimate - true| when the truth is known, mm
        "ipk_outer",            # allocate+finish rounds of the IPK this cycle
        "tx_drops",             # frames the bus refused this cycle (never retried)
        "tpdo_rejected",        # TPDOs dropped so far (wrong length) or rejected as implausible (safety.py), all drives
        "phase",                # 0 enabling, 1 running, 2 quick stop, 3 shutdown, 4 done
        "mass_true_kg",         # the plant's mass at the end-effector (effector + payload), kg (embedded rig)
        "ea_scale",             # identified rope EA / the model's (--rope-identification on; off: 1)
        "rope_weight_scale",    # identified rope weight per metre / the model's (--rope-identification on; off: 1)
        "estimate_source",      # the estimator's measurement: 0 none (predicted), 1 the lengths alone, 2 the lengths
                                # and tower tensions, 3 the lengths alone after the validation gate rejected 2
    ]
    # active damping (controller/loop/damping.py): each cable's length offset, m (paid out positive;
    # 0 with --damping off), and whether the feedback ran this cycle (1) or was held off (0)
    cols += _per_cable("damping_dl_", n_cables)
    cols += ["damping_active"]
    return cols


CYCLE_COLUMNS = cycle_columns(4)

#: Columns and run.json keys added after the first recorded runs: a run folder recorded before them
#: lacks them and is still complete (the report shows what they hold when they are there).
ADDED_COLUMN_PREFIXES = ("true_v", "tension_true_", "mass_true_kg", "mass_est_kg", "tpdo_rejected", "t_safety_us",
                         "damping_")
ADDED_RUN_JSON_KEYS = ("plant", "plant_robot", "scenario")

EVENT_KEYS = ("t_s", "cycle", "kind", "node", "detail")

# (the rope identification's columns, added after the above)
ADDED_COLUMN_PREFIXES += ("ea_scale", "rope_weight_scale")
# (the estimator's measurement source, added with its validation gate)
ADDED_COLUMN_PREFIXES += ("estimate_source",)
# (the rope-modes weighing's mass)
ADDED_COLUMN_PREFIXES += ("mass_weighed_kg",)

EVENT_KINDS = (
    "start",        # the cyclic phase began
    "config",       # configuration-phase step (NMT, SDO)
    "state",        # a drive's CiA 402 state changed (detail: from, to)
    "emcy",         # an EMCY frame (detail: code, register)
    "fault",        # a fault that stops the run (detail: reason)
    "heartbeat",    # heartbeat lost or regained
    "overrun",      # a cycle overran (detail: skipped periods)
    "fallback",     # the QP was replaced by the exact solution (detail: status)
    "quick_stop",   # all drives quick-stopped (detail: reason)
    "stop",         # the run ended (detail: reason: finished, interrupted, fault, error)
    "service",      # cablebot serve: a transition of its state machine (detail: from, to, event)
    "job",          # cablebot serve: a job's outcome (detail: job, outcome, ...)
    "rearm",        # cablebot serve: the drives enabled again after a reset
    "viewer",       # cablebot serve --foxglove: the gateway child exited (detail: viewer, returncode, listen)
)
# after a fault stop, the recording until the platform is at rest (detail: step start | end, and at the
# end outcome, message and the figures of controller/loop/post_fault.py)
EVENT_KINDS += ("post_fault",)
# after a cable break with [safety] cable_break_response = "recover" (controller/loop/recovery.py):
# detail step start | target | at target lengths | to the dock | parking | at the dock's lengths |
# recovered | fallback, with its figures
EVENT_KINDS += ("recovery",)

RUN_JSON_KEYS = (
    "run_id", "started_utc", "command", "rate_hz", "period_us", "duration_s", "trajectory", "method",
    "interface", "channel", "bitrate_bit_s", "budgets_us", "iteration_caps", "robot", "versions",
    "machine", "realtime", "summary",
    "plant",        # the embedded rig's plant: "static" or "dynamic" (null on a bus)
    "plant_robot",  # the plant's description (the model's with --plant-set), null on a bus
    "scenario",     # {"source", "events"} of --scenario, else null
)
