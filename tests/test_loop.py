"""The fixed-rate loop against a simulated clock: deadlines, lateness, ros2_control's overrun policy."""

import pytest

from controller.loop.clock import FixedRateLoop, RunningStats, StageClock


class SimClock:
    """A monotonic clock in ns that advances only when the loop sleeps or reads it (spin)."""

    def __init__(self, t0=1_000_000_000, read_cost_ns=1_000, oversleep_ns=30_000):
        self.t = t0
        self.read_cost = read_cost_ns
        self.oversleep = oversleep_ns
        self.sleeps = []

    def clock(self):
        self.t += self.read_cost
        return self.t

    def sleep(self, s):
        self.sleeps.append(s)
        self.t += int(s * 1e9) + self.oversleep  # timer slack: wakes up late

    def work(self, ns):
        self.t += ns


def make(rate=1000.0, **kw):
    c = SimClock(**kw)
    loop = FixedRateLoop(rate, spin_ns=100_000, clock=c.clock, sleep=c.sleep)
    loop.start(t0_ns=c.t + loop.period_ns)
    return c, loop


def test_deadlines_are_absolute_and_the_spin_removes_timer_slack():
    c, loop = make()
    for k in range(50):
        loop.wait()
        assert loop.period_index == k
        # woke at the deadline despite the 30 us oversleep, thanks to sleeping only to deadline-100us
        assert 0 <= loop.lateness_ns <= 2 * c.read_cost
        assert loop.wake_ns - loop.t0_ns == pytest.approx(k * loop.period_ns, abs=2_000)
        c.work(200_000)
        assert loop.finish_cycle() == 0
    assert loop.overruns == 0 and loop.cycles == 50


def test_overrun_skips_missed_periods_and_resyncs_to_the_grid():
    c, loop = make()
    loop.wait()
    c.work(3_500_000)  # 3.5 periods of work: deadlines 1, 2, 3 are missed
    skipped = loop.finish_cycle()
    assert skipped == 3
    assert loop.overruns == 1 and loop.skipped_total == 3
    assert loop.period_index == 4
    loop.wait()
    # back on the original phase grid: t0 + 4 T, no catch-up burst
    assert loop.wake_ns - loop.t0_ns == pytest.approx(4 * loop.period_ns, abs=2_000)
    c.work(100_000)
    assert loop.finish_cycle() == 0


def test_unpaced_mode_never_waits_and_reports_virtual_time():
    c = SimClock()
    loop = FixedRateLoop(250.0, paced=False, clock=c.clock, sleep=c.sleep)
    loop.start()
    for k in range(10):
        loop.wait()
        assert loop.t_s == pytest.approx(k * 0.004)
        c.work(50_000_000)  # far longer than a period: no overrun without pacing
        loop.finish_cycle()
    assert c.sleeps == [] and loop.overruns == 0


def test_running_stats_match_the_direct_formulas():
    xs = [3.0, 1.0, 4.0, 1.0, 5.0, 9.0, 2.0, 6.0]
    s = RunningStats()
    for x in xs:
        s.add(x)
    mean = sum(xs) / len(xs)
    var = sum((x - mean) ** 2 for x in xs) / (len(xs) - 1)
    assert s.mean == pytest.approx(mean) and s.std == pytest.approx(var ** 0.5)
    assert (s.min, s.max, s.n) == (1.0, 9.0, 8)


def test_stage_clock_times_each_stage():
    t = [0]

    def clock():
        return t[0]

    sc = StageClock(3, clock=clock)
    sc.begin()
    t[0] += 5_000
    sc.mark(0)
    t[0] += 7_000
    sc.mark(1)
    t[0] += 1_000
    sc.mark(2)
    assert list(sc.times_us) == [5.0, 7.0, 1.0]
    assert sc.end() == 13.0


def test_rate_must_be_positive():
    with pytest.raises(ValueError):
        FixedRateLoop(0.0)
