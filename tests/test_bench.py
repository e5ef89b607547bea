"""`cablebot bench`: the timing harness, and the bench in its quick mode (JSON keys, types, iteration
bounds). No wall-clock assertions: the machine is shared and noisy."""

from __future__ import annotations

import gc

import numpy as np
import pytest

from controller.bench import gc_frozen, sample_path, time_call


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
