"""Tests of firmware_py.loop: deadline grid, overrun skipping, stopping, histograms, stats."""

from __future__ import annotations

import gc
import json
import math
import threading
import time
import tracemalloc

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py.loop import (
    FixedStepLoop,
    Histogram,
    LoopStats,
    main,
    measure_jitter,
    run_bare_sleep_loop,
    sleep_until_ns,
)

STATS_KEYS = {
    "period_s",
    "steps",
    "overruns",
    "missed_periods",
    "overrun_fraction",
    "jitter_us_p50",
    "jitter_us_p90",
    "jitter_us_p99",
    "jitter_us_max",
    "jitter_us_mean",
    "exec_us_p50",
    "exec_us_p90",
    "exec_us_p99",
    "exec_us_max",
    "exec_us_mean",
}


class FakeClock:
    """Deterministic monotonic clock: each reading advances 1 us, sleep advances by its
    argument plus ``overshoot_ns``."""

    def __init__(self, start_ns: int = 1_000_000_000, tick_ns: int = 1_000) -> None:
        self.now_ns = start_ns
        self.tick_ns = tick_ns
        self.overshoot_ns = 0
        self.sleeps = 0

    def clock(self) -> int:
        self.now_ns += self.tick_ns
        return self.now_ns

    def sleep(self, seconds: float) -> None:
        self.sleeps += 1
        self.now_ns += round(seconds * 1e9) + self.overshoot_ns


class Recorder:
    """Step that records (k, t_deadline, clock at call) into preallocated lists."""

    def __init__(self, clock, capacity: int = 64) -> None:
        self.clock = clock
        self.ks = [0] * capacity
        self.deadlines = [0.0] * capacity
        self.called_ns = [0] * capacity
        self.n = 0

    def __call__(self, k: int, t_deadline: float) -> None:
        self.ks[self.n] = k
        self.deadlines[self.n] = t_deadline
        self.called_ns[self.n] = self.clock()
        self.n += 1

    def seen_ks(self) -> list[int]:
        return self.ks[: self.n]


def test_steps_run_in_order_at_absolute_deadlines():
    fake = FakeClock()
    loop = FixedStepLoop(0.01, spin_s=0.0002, clock=fake.clock, sleep=fake.sleep)
    recorder = Recorder(fake.clock)
    stats = loop.run(recorder, max_steps=10)
    assert stats.steps == 10
    assert recorder.seen_ks() == list(range(10))
    for i in range(10):
        assert recorder.deadlines[i] == (loop.t0_ns + i * loop.period_ns) / 1e9
        assert recorder.called_ns[i] >= loop.t0_ns + i * loop.period_ns
    assert stats.overruns == 0 and stats.missed_periods == 0
    assert fake.sleeps == 10


def test_overrun_skips_missed_periods_and_stays_on_grid_fake_clock():
    fake = FakeClock()
    period_s = 0.01
    loop = FixedStepLoop(period_s, clock=fake.clock, sleep=fake.sleep)
    recorder = Recorder(fake.clock)

    def step(k: int, t_deadline: float) -> None:
        recorder(k, t_deadline)
        if k == 2:
            fake.sleep(3.5 * period_s)

    stats = loop.run(step, max_steps=8)
    assert stats.missed_periods == 3
    assert stats.overruns == 1
    assert recorder.seen_ks() == [0, 1, 2, 6, 7, 8, 9, 10]
    for i, k in enumerate(recorder.seen_ks()):
        assert recorder.deadlines[i] == (loop.t0_ns + k * loop.period_ns) / 1e9
    assert stats.overrun_fraction == pytest.approx(1 / 8)
    # The late step ran exactly once; its execution time is the injected 3.5 periods.
    assert stats.exec_us_max >= 3.5 * period_s * 1e6


def test_overrun_skips_missed_periods_and_stays_on_grid_real_clock():
    # A big injected sleep (3.5 periods of 100 ms) leaves half a period of margin for noise.
    period_s = 0.1
    loop = FixedStepLoop(period_s)
    recorder = Recorder(time.monotonic_ns)

    def step(k: int, t_deadline: float) -> None:
        recorder(k, t_deadline)
        if k == 2:
            time.sleep(3.5 * period_s)

    stats = loop.run(step, max_steps=6)
    assert stats.missed_periods == 3
    assert stats.overruns == 1
    assert recorder.seen_ks() == [0, 1, 2, 6, 7, 8]
    for i, k in enumerate(recorder.seen_ks()):
        deadline_ns = loop.t0_ns + k * loop.period_ns
        assert recorder.deadlines[i] == deadline_ns / 1e9
        assert recorder.called_ns[i] >= deadline_ns


def test_late_wake_up_counts_as_overrun():
    fake = FakeClock()
    loop = FixedStepLoop(0.01, spin_s=0.0, clock=fake.clock, sleep=fake.sleep)
    recorder = Recorder(fake.clock)

    def step(k: int, t_deadline: float) -> None:
        recorder(k, t_deadline)
        # The OS wakes the next sleep 2.5 periods late, once.
        fake.overshoot_ns = 25_000_000 if k == 1 else 0

    stats = loop.run(step, max_steps=4)
    assert recorder.seen_ks() == [0, 1, 2, 5]
    assert stats.overruns == 1 and stats.missed_periods == 2
    assert stats.jitter_us_max >= 25_000.0


def test_start_ns_sets_the_grid():
    fake = FakeClock(start_ns=0)
    loop = FixedStepLoop(0.001, clock=fake.clock, sleep=fake.sleep)
    recorder = Recorder(fake.clock)
    loop.run(recorder, max_steps=3, start_ns=5_000_000)
    assert recorder.deadlines[:3] == [0.005, 0.006, 0.007]
    assert loop.deadline_ns(10) == 15_000_000


def test_step_returning_false_stops_the_loop():
    fake = FakeClock()
    loop = FixedStepLoop(0.01, clock=fake.clock, sleep=fake.sleep)
    seen = []
    stats = loop.run(lambda k, t: seen.append(k) or k != 3)
    assert seen == [0, 1, 2, 3]
    assert stats.steps == 4


def test_stop_event_stops_the_loop():
    fake = FakeClock()
    loop = FixedStepLoop(0.01, clock=fake.clock, sleep=fake.sleep)
    stop = threading.Event()
    seen = []

    def step(k: int, t_deadline: float) -> None:
        seen.append(k)
        if k == 4:
            stop.set()

    stats = loop.run(step, stop=stop)
    assert seen == [0, 1, 2, 3, 4]
    assert stats.steps == 5
    assert loop.run(step, stop=stop).steps == 0


def test_stop_event_from_another_thread_real_clock():
    loop = FixedStepLoop(0.002)
    stop = threading.Event()
    result: list[LoopStats] = []
    runner = threading.Thread(target=lambda: result.append(loop.run(lambda k, t: None, stop=stop)))
    runner.start()
    time.sleep(0.05)
    stop.set()
    runner.join(timeout=10.0)
    assert not runner.is_alive()
    assert result and result[0].steps >= 1


def test_max_steps_zero_runs_nothing():
    fake = FakeClock()
    loop = FixedStepLoop(0.01, clock=fake.clock, sleep=fake.sleep)
    assert loop.run(lambda k, t: pytest.fail("called"), max_steps=0).steps == 0


def test_run_resets_stats_between_runs():
    fake = FakeClock()
    loop = FixedStepLoop(0.01, clock=fake.clock, sleep=fake.sleep)
    loop.run(lambda k, t: None, max_steps=7)
    stats = loop.run(lambda k, t: None, max_steps=3)
    assert stats.steps == 3
    assert loop.jitter.count == 3 and loop.exec_time.count == 3


def test_gc_disabled_during_run_and_restored():
    fake = FakeClock()
    inside = []

    def step(k: int, t_deadline: float) -> None:
        inside.append((gc.isenabled(), gc.get_freeze_count() > 0))

    assert gc.isenabled()
    FixedStepLoop(0.01, clock=fake.clock, sleep=fake.sleep).run(step, max_steps=2)
    assert inside[0] == (False, True)
    assert gc.isenabled()
    assert gc.get_freeze_count() == 0

    inside.clear()
    loop = FixedStepLoop(0.01, clock=fake.clock, sleep=fake.sleep, disable_gc=False)
    loop.run(step, max_steps=1)
    assert inside[0][0] is True

    gc.disable()
    try:
        FixedStepLoop(0.01, clock=fake.clock, sleep=fake.sleep).run(step, max_steps=1)
        assert not gc.isenabled()
    finally:
        gc.enable()


def test_step_exception_propagates_and_restores_state():
    fake = FakeClock()
    loop = FixedStepLoop(0.01, clock=fake.clock, sleep=fake.sleep)

    def step(k: int, t_deadline: float) -> None:
        if k == 2:
            raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match="boom"):
        loop.run(step)
    assert gc.isenabled() and gc.get_freeze_count() == 0
    assert not loop.running
    assert loop.stats.steps == 2


@pytest.mark.parametrize(
    "kwargs", [{"period_s": 0.0}, {"period_s": -1.0}, {"period_s": math.nan}, {"spin_s": -1e-3}]
)
def test_invalid_construction_is_rejected(kwargs):
    args = {"period_s": 0.01, **kwargs}
    with pytest.raises(ValueError):
        FixedStepLoop(**args)


def test_clock_in_float_seconds_is_rejected():
    with pytest.raises(TypeError):
        FixedStepLoop(0.01, clock=time.monotonic)


def test_no_allocation_per_iteration():
    loop = FixedStepLoop(0.0001, spin_s=0.0001)

    def empty_step(k: int, t_deadline: float) -> None:
        return None

    tracemalloc.start()
    try:
        loop.run(empty_step, max_steps=100)  # warm-up: caches, interned constants
        stats = None
        before = tracemalloc.get_traced_memory()[0]
        stats = loop.run(empty_step, max_steps=5000)
        after = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    assert stats.steps == 5000
    # One retained int or float per iteration would be >= 5000 * 24 bytes; allow the
    # stats snapshot and interpreter noise.
    assert after - before < 4096


def test_sleep_until_returns_at_or_after_deadline():
    deadline = time.monotonic_ns() + 2_000_000
    assert sleep_until_ns(deadline, 200_000) >= deadline
    fake = FakeClock()
    passed = fake.now_ns - 10
    assert sleep_until_ns(passed, 0, fake.clock, fake.sleep) >= passed
    assert fake.sleeps == 0


def test_histogram_percentiles_exact_on_synthetic_data():
    hist = Histogram()
    for value_us in range(1, 101):
        hist.record_us(value_us)
    assert hist.percentiles_us((50.0, 90.0, 99.0, 100.0)) == [50.0, 90.0, 99.0, 100.0]
    assert hist.percentile_us(0.0) == 1.0
    assert hist.max_us == 100.0
    assert hist.mean_us == pytest.approx(50.5)
    assert hist.count == 100


def test_histogram_floors_to_bin_and_reports_overflow_as_max():
    hist = Histogram(bin_ns=1000, n_bins=5000)
    hist.record_ns(1999)
    assert hist.percentile_us(50.0) == 1.0
    assert hist.max_us == 1.999
    hist.record_ns(7_250_000)
    hist.record_ns(6_000_000)
    assert hist.counts[5000] == 2
    assert hist.percentile_us(100.0) == 7250.0
    assert hist.percentile_us(50.0) == 7250.0
    hist.record_ns(-5)
    assert hist.counts[0] == 1
    hist.reset()
    assert hist.count == 0 and sum(hist.counts) == 0
    assert math.isnan(hist.percentile_us(50.0)) and math.isnan(hist.max_us)
    with pytest.raises(ValueError):
        hist.percentile_us(101.0)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.integers(min_value=0, max_value=4999), min_size=1, max_size=300))
def test_histogram_percentiles_match_nearest_rank(values):
    hist = Histogram()
    for value in values:
        hist.record_us(value)
    quantiles = (0.0, 10.0, 50.0, 90.0, 99.0, 100.0)
    expected = np.percentile(np.array(values), quantiles, method="inverted_cdf")
    assert hist.percentiles_us(quantiles) == [float(v) for v in expected]
    assert hist.max_us == max(values)


def test_stats_as_dict_keys_and_json():
    fake = FakeClock()
    loop = FixedStepLoop(0.01, clock=fake.clock, sleep=fake.sleep)
    stats = loop.run(lambda k, t: None, max_steps=5)
    as_dict = stats.as_dict()
    assert set(as_dict) == STATS_KEYS
    assert as_dict["steps"] == 5 and as_dict["period_s"] == 0.01
    assert loop.stats == stats
    bare = FixedStepLoop(0.01, clock=fake.clock, sleep=fake.sleep).run_bare(3).as_dict()
    assert bare["exec_us_p50"] is None and bare["steps"] == 3
    json.loads(json.dumps(bare, allow_nan=False))


def test_bare_sleep_loop_and_measure_jitter_real_clock():
    bare = run_bare_sleep_loop(0.001, 20)
    assert bare.steps == 20
    assert bare.jitter_us_p50 >= 0.0
    assert math.isnan(bare.exec_us_p50)
    measured = measure_jitter(0.001, 0.02)
    assert measured.steps == 20
    assert measured.exec_us_max >= 0.0
    calls = []
    assert measure_jitter(0.001, 0.005, step=lambda k, t: calls.append(k)).steps == 5
    assert calls == sorted(calls) and len(calls) == 5
    assert measure_jitter(0.001, 0.005, bare=True).steps == 5


def test_main_prints_stats_json(capsys):
    main(["--period", "0.001", "--seconds", "0.01"])
    printed = json.loads(capsys.readouterr().out)
    assert set(printed) == STATS_KEYS
    assert printed["steps"] == 10
