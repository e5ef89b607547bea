"""`cablebot bench`: the timing harness, and the bench in its quick mode (JSON keys, types, iteration
bounds). No wall-clock assertions: the machine is shared and noisy."""

from __future__ import annotations

import gc

import numpy as np
import pytest

from controller.offline.bench import gc_frozen, sample_path, time_call


def test_time_call_counts_iterations_and_repetitions():
    calls = []

    def fn():
        calls.append(1)
        return [1, 2, 3, 6] if len(calls) % 2 else 2

    t = time_call("x", fn, warmup=5, min_reps=40, max_reps=40, min_time_s=0.0)
    assert len(calls) == 45 and t.reps == 40
    # 20 calls return [1, 2, 3, 6] (mean 3) and 20 return 2.
    assert t.iterations_max == 6
    assert t.iterations_mean == pytest.approx((20 * 12 + 20 * 2) / (20 * 4 + 20))
    assert 0.0 < t.p50_us <= t.p99_us


def test_time_call_without_iterations_and_min_time():
    t = time_call("y", lambda: None, warmup=0, min_reps=3, max_reps=100000, min_time_s=0.002)
    assert t.iterations_mean is None and t.iterations_max is None
    assert t.reps > 3  # min_time_s keeps it going past min_reps


def test_gc_is_frozen_while_timing_and_restored():
    seen = []
    t = time_call("z", lambda: seen.append((gc.isenabled(), gc.get_freeze_count())), warmup=0, min_reps=2,
                  max_reps=2, min_time_s=0.0)
    assert t.reps == 2 and all(not enabled for enabled, _ in seen)
    assert gc.isenabled() and gc.get_freeze_count() == 0
    with pytest.raises(RuntimeError):
        with gc_frozen():
            raise RuntimeError("boom")
    assert gc.isenabled() and gc.get_freeze_count() == 0


def test_sample_path_is_at_constant_speed():
    poses = [(0.0, 0.0, 0.0), (0.5, 0.0, 0.0), (0.5, 0.0, 0.5)]
    p = sample_path(poses, speed_m_s=0.5, dt_s=1e-3)
    assert p.shape == (2001, 3)
    steps = np.linalg.norm(np.diff(p, axis=0), axis=1)
    np.testing.assert_allclose(steps, 0.5e-3, atol=1e-12)
    np.testing.assert_allclose(p[0], poses[0])
    np.testing.assert_allclose(p[-1], poses[-1])


SOLVERS = (
    "ipk_straight", "ipk_thesis_newton",
    "ipk_consistent_cold_inextensible", "ipk_consistent_loop_warm_inextensible",
    "ipk_consistent_cold_elastic", "ipk_consistent_warm_elastic", "ipk_consistent_step_warm_elastic",
    "alloc_qp_piqp", "alloc_exact", "alloc_lp", "alloc_pi",
    "ipk_consistent_loop_warm_elastic",
    "fpk_consistent_warm", "fpk_consistent_warm_with_tensions", "kalman_step", "cycle_compute", "scipy_thesis", "scipy_thesis_code_guess",
)


@pytest.fixture(scope="module")
def bench_json():
    """`cablebot bench --json --quick` on the first 1500 samples (1.5 s) of the 1 kHz trajectory:
    the vertical rise and the first corner."""
    import io
    import json
    from contextlib import redirect_stdout

    from controller.cli import main

    buf = io.StringIO()
    with redirect_stdout(buf):
        code = main(["bench", "--json", "--quick", "--samples", "1500"])
    assert code == 0
    return json.loads(buf.getvalue())


def test_bench_json_keys_and_types(bench_json):
    r = bench_json
    for key in ("solvers", "cycle_compute_us", "ipk_warm_iterations", "speedup_vs_scipy_thesis", "machine"):
        assert key in r
    assert set(SOLVERS) <= set(r["solvers"])
    for name, t in r["solvers"].items():
        assert set(t) >= {"p50_us", "p99_us", "iterations_mean", "iterations_max"}, name
        assert isinstance(t["p50_us"], float) and t["p50_us"] > 0, name
        assert t["p99_us"] >= t["p50_us"], name
        if t["iterations_max"] is not None:
            assert isinstance(t["iterations_max"], int) and 0 <= t["iterations_mean"] <= t["iterations_max"], name
    assert r["solvers"]["kalman_step"]["iterations_max"] is None
    assert set(r["cycle_compute_us"]) == {"p50", "p99"} and r["cycle_compute_us"]["p50"] > 0
    assert set(r["ipk_warm_iterations"]) >= {"mean", "max"}
    assert isinstance(r["speedup_vs_scipy_thesis"], float) and r["speedup_vs_scipy_thesis"] > 0
    assert isinstance(r["machine"], str) and "Python" in r["machine"]
    assert r["trajectory"]["samples"] == 1500 and r["trajectory"]["rate_hz"] == 1000.0
    # the rope-mode filter's step, compiled and filterpy's side by side (a reason instead with the JIT off)
    tm = r["tension_modes_step_us"]
    if "reason" not in tm:
        assert tm["states"] == 2 * tm["modes"] + 4 and tm["modes"] == 40
        assert 0 < tm["compiled"]["p50"] <= tm["compiled"]["p99"] and 0 < tm["filterpy"]["p50"]
        assert tm["speedup"] == round(tm["filterpy"]["p50"] / tm["compiled"]["p50"], 2)
    # the cycle with the two weighings, side by side
    wc = r["weighing_cycle_us"]
    for name in ("estimator", "rope-modes"):
        assert 0 < wc[name]["estimate_p50"] < wc[name]["cycle_p50"] <= wc[name]["cycle_p99"]
    assert wc["estimate_ratio"] == round(wc["rope-modes"]["estimate_p50"] / wc["estimator"]["estimate_p50"], 2)


def test_bench_iteration_counts_within_bounds(bench_json):
    r = bench_json
    s = r["solvers"]
    # Warm consistent IPK along the 1 kHz trajectory: at most 3 per cable, mean at most 2 (issue 7).
    assert r["ipk_warm_iterations"]["max"] <= 3 and r["ipk_warm_iterations"]["mean"] <= 2.0
    for form, stats in r["ipk_warm_iterations_by_form"].items():
        assert stats["max"] <= 3 and stats["mean"] <= 2.0, form
        # Warm-started solutions are still in equilibrium (N; the effector weighs 2537 N).
        assert stats["max_equilibrium_residual_N"] < 1e-2, form
    # The iteration caps of the solvers (A's defaults: consistent 8 outer, thesis Newton 30, piqp 30).
    assert s["ipk_consistent_cold_elastic"]["iterations_max"] <= 8
    assert s["ipk_thesis_newton"]["iterations_max"] <= 30
    assert s["alloc_qp_piqp"]["iterations_max"] <= 30
    assert s["alloc_exact"]["iterations_max"] == 0
    # The SciPy baseline's MINPACK evaluations per cable: more than a handful.
    assert s["scipy_thesis"]["iterations_mean"] > 5


def test_bench_refuses_a_too_short_trajectory():
    from controller.cli import main

    assert main(["bench", "--quick", "--samples", "2"]) == 2
