"""Fixed-step real-time loop: absolute deadlines, overrun skipping, timing histograms.

Step ``k`` is due at ``t0 + k * period`` on the monotonic clock. Deadlines are computed
from ``k`` (integer nanoseconds), never by adding up sleeps, so the grid does not drift
over hours however late single steps are.

Waiting is sleep-then-spin: ``time.sleep`` until ``spin_s`` before the deadline, then a
busy-wait on the clock until the deadline. The trade-off is CPU against jitter: the OS
wakes a sleeper late by its timer slack (50 us by default on Linux) plus scheduling
latency, so a spin budget a little above that turns most of the wake-up error into a few
microseconds, at the cost of burning ``spin_s / period_s`` of a core (200 us at 100 Hz is
2 %). ``spin_s = 0`` is pure sleep: no busy CPU, jitter = sleep overshoot. Lower the
slack (``firmware_py.realtime.try_realtime(timer_slack_ns=...)``) or run SCHED_FIFO to
shrink the overshoot itself.

Overruns follow ros2_control's controller manager: if an iteration (wake-up plus step)
ends after the next deadline, the late step has run once and every deadline that has
already passed is skipped, not replayed in a burst; the loop resumes at the first grid
deadline still ahead, and the skipped ones are counted in ``missed_periods``.

Statistics live in fixed-bin histograms allocated at construction (1 us bins up to 5 ms,
plus an overflow bin); the loop's own code allocates nothing that outlives an iteration.
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import threading
import time
from array import array
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass

import numpy as np

StepFunction = Callable[[int, float], bool | None]
ClockNs = Callable[[], int]

_NS_PER_S = 1_000_000_000
_NS_PER_US = 1_000


class Histogram:
    """Fixed-bin histogram of non-negative nanosecond durations, read out in microseconds.

    ``n_bins`` bins of ``bin_ns`` each, plus one overflow bin; allocated once. The exact
    maximum and sum are tracked beside the bins. Negative values (a clock that runs
    backwards) are clamped into bin 0.
    """

    __slots__ = ("bin_ns", "n_bins", "counts", "count", "max_ns", "sum_ns")

    def __init__(self, bin_ns: int = _NS_PER_US, n_bins: int = 5000) -> None:
        if bin_ns <= 0 or n_bins <= 0:
            raise ValueError("bin_ns and n_bins must be positive")
        self.bin_ns = int(bin_ns)
        self.n_bins = int(n_bins)
        # 'q' array: the counters are machine integers stored in place, not int objects.
        self.counts = array("q", bytes(8 * (self.n_bins + 1)))
        self.count = 0
        self.max_ns = 0
        self.sum_ns = 0

    def reset(self) -> None:
        for i in range(len(self.counts)):
            self.counts[i] = 0
        self.count = 0
        self.max_ns = 0
        self.sum_ns = 0

    def record_ns(self, value_ns: int) -> None:
        if value_ns < 0:
            value_ns = 0
        index = value_ns // self.bin_ns
        if index > self.n_bins:
            index = self.n_bins
        self.counts[index] += 1
        self.count += 1
        self.sum_ns += value_ns
        if value_ns > self.max_ns:
            self.max_ns = value_ns

    def record_us(self, value_us: float) -> None:
        self.record_ns(round(value_us * _NS_PER_US))

    def percentiles_us(self, quantiles: Sequence[float]) -> list[float]:
        """Nearest-rank percentiles (``q`` in 0..100): the smallest bin holding at least
        ``q`` % of the samples, reported as its lower edge (floored to the bin width).
        A percentile in the overflow bin reports the exact maximum. NaN when empty.
        """
        for q in quantiles:
            if not 0.0 <= q <= 100.0:
                raise ValueError(f"percentile {q} outside 0..100")
        if self.count == 0:
            return [float("nan")] * len(quantiles)
        cumulative = np.cumsum(np.frombuffer(self.counts, dtype=np.int64))
        total = int(cumulative[-1])
        values = []
        for q in quantiles:
            rank = max(1, int(np.ceil(q / 100.0 * total)))
            index = int(np.searchsorted(cumulative, rank, side="left"))
            if index >= self.n_bins:
                values.append(self.max_ns / _NS_PER_US)
            else:
                values.append(index * self.bin_ns / _NS_PER_US)
        return values

    def percentile_us(self, q: float) -> float:
        return self.percentiles_us((q,))[0]

    @property
    def max_us(self) -> float:
        return self.max_ns / _NS_PER_US if self.count else float("nan")

    @property
    def mean_us(self) -> float:
        return self.sum_ns / self.count / _NS_PER_US if self.count else float("nan")


@dataclass(frozen=True)
class LoopStats:
    """Snapshot of a loop's counters and timing percentiles (microseconds).

    ``steps``: steps executed; ``overruns``: iterations that ended after the next
    deadline; ``missed_periods``: deadlines skipped because of overruns. Jitter is the
    actual wake-up time minus the deadline; exec is the step's own run time.
    """

    period_s: float
    steps: int
    overruns: int
    missed_periods: int
    overrun_fraction: float
    jitter_us_p50: float
    jitter_us_p90: float
    jitter_us_p99: float
    jitter_us_max: float
    jitter_us_mean: float
    exec_us_p50: float
    exec_us_p90: float
    exec_us_p99: float
    exec_us_max: float
    exec_us_mean: float

    def as_dict(self) -> dict[str, float | int | None]:
        """Plain dict; NaN (no samples) becomes None so ``json.dumps`` gives valid JSON."""
        return {
            key: None if isinstance(value, float) and math.isnan(value) else value
            for key, value in asdict(self).items()
        }


def sleep_until_ns(
    deadline_ns: int,
    spin_ns: int,
    clock: ClockNs = time.monotonic_ns,
    sleep: Callable[[float], None] = time.sleep,
) -> int:
    """Sleep until ``spin_ns`` before ``deadline_ns``, then busy-wait to it; returns the
    wake-up time (>= deadline_ns). Returns at once if the deadline has passed."""
    now = clock()
    remaining_ns = deadline_ns - spin_ns - now
    if remaining_ns > 0:
        sleep(remaining_ns / _NS_PER_S)
        now = clock()
    while now < deadline_ns:
        now = clock()
    return now


class FixedStepLoop:
    """Calls ``step(k, t_deadline)`` at ``t0 + k * period`` (see the module docstring).

    ``k`` is the index of the deadline on the grid, so it jumps over skipped periods and
    ``t_deadline`` (seconds on ``clock``'s time base) is always exactly
    ``(t0 + k * period) / 1e9``. The period is rounded to whole nanoseconds.

    ``disable_gc`` (default on) runs ``gc.collect(); gc.freeze(); gc.disable()`` before
    the run and restores the previous state afterwards: a collection pass mid-loop costs
    milliseconds, and freezing moves every existing object out of the collector's reach.
    The GC switch is process-wide, so reference cycles made by other threads pile up
    until the run returns; the loop itself makes none.
    """

    def __init__(
        self,
        period_s: float,
        spin_s: float = 0.0002,
        clock: ClockNs = time.monotonic_ns,
        sleep: Callable[[float], None] = time.sleep,
        *,
        disable_gc: bool = True,
        hist_bin_us: float = 1.0,
        hist_max_us: float = 5000.0,
    ) -> None:
        if not period_s > 0.0:
            raise ValueError(f"period_s must be > 0, got {period_s}")
        if not spin_s >= 0.0:
            raise ValueError(f"spin_s must be >= 0, got {spin_s}")
        if not isinstance(clock(), int):
            raise TypeError("clock must return integer nanoseconds (like time.monotonic_ns)")
        self.period_ns = max(1, round(period_s * _NS_PER_S))
        self.period_s = self.period_ns / _NS_PER_S
        self.spin_ns = round(spin_s * _NS_PER_S)
        self.clock = clock
        self.sleep = sleep
        self.disable_gc = disable_gc
        bin_ns = max(1, round(hist_bin_us * _NS_PER_US))
        n_bins = max(1, round(hist_max_us * _NS_PER_US / bin_ns))
        self.jitter = Histogram(bin_ns, n_bins)
        self.exec_time = Histogram(bin_ns, n_bins)
        self.steps = 0
        self.overruns = 0
        self.missed_periods = 0
        self.t0_ns = 0
        self.running = False

    def reset_stats(self) -> None:
        self.jitter.reset()
        self.exec_time.reset()
        self.steps = 0
        self.overruns = 0
        self.missed_periods = 0

    def deadline_ns(self, k: int) -> int:
        """Absolute deadline of step ``k`` of the current (or last) run."""
        return self.t0_ns + k * self.period_ns

    @property
    def stats(self) -> LoopStats:
        """Snapshot of the counters; safe to call from another thread during a run."""
        steps = self.steps
        j50, j90, j99 = self.jitter.percentiles_us((50.0, 90.0, 99.0))
        e50, e90, e99 = self.exec_time.percentiles_us((50.0, 90.0, 99.0))
        return LoopStats(
            period_s=self.period_s,
            steps=steps,
            overruns=self.overruns,
            missed_periods=self.missed_periods,
            overrun_fraction=self.overruns / steps if steps else 0.0,
            jitter_us_p50=j50,
            jitter_us_p90=j90,
            jitter_us_p99=j99,
            jitter_us_max=self.jitter.max_us,
            jitter_us_mean=self.jitter.mean_us,
            exec_us_p50=e50,
            exec_us_p90=e90,
            exec_us_p99=e99,
            exec_us_max=self.exec_time.max_us,
            exec_us_mean=self.exec_time.mean_us,
        )

    def run(
        self,
        step: StepFunction,
        max_steps: int | None = None,
        stop: threading.Event | None = None,
        *,
        start_ns: int | None = None,
    ) -> LoopStats:
        """Run until ``step`` returns False, ``max_steps`` steps have run, or ``stop`` is set
        (checked once per period, before sleeping). ``start_ns`` is the deadline of k = 0
        (e.g. a multiple of the period, to share a grid between processes); default one
        period from now. Statistics are reset at the start. Exceptions from ``step``
        propagate (the GC state is restored first).
        """
        return self._run(step, max_steps, stop, start_ns, bare=False)

    def run_bare(
        self, n_steps: int, stop: threading.Event | None = None, *, start_ns: int | None = None
    ) -> LoopStats:
        """Only wait for the deadlines, with the same method, recording jitter: the
        baseline against which the loop's own jitter is judged."""
        return self._run(None, n_steps, stop, start_ns, bare=True)

    def _run(
        self,
        step: StepFunction | None,
        max_steps: int | None,
        stop: threading.Event | None,
        start_ns: int | None,
        bare: bool,
    ) -> LoopStats:
        if self.running:
            raise RuntimeError("FixedStepLoop.run is already running")
        if max_steps is not None and max_steps < 0:
            raise ValueError("max_steps must be >= 0")
        self.running = True
        self.reset_stats()
        gc_was_enabled = gc.isenabled()
        if self.disable_gc:
            gc.collect()
            gc.freeze()
            gc.disable()
        try:
            clock = self.clock
            self.t0_ns = clock() + self.period_ns if start_ns is None else int(start_ns)
            if bare:
                self._bare_iterations(max_steps if max_steps is not None else 0, stop)
            else:
                self._iterations(step, max_steps, stop)
        finally:
            if self.disable_gc:
                gc.unfreeze()
                if gc_was_enabled:
                    gc.enable()
            self.running = False
        return self.stats

    def _iterations(
        self, step: StepFunction, max_steps: int | None, stop: threading.Event | None
    ) -> None:
        # Hot loop: everything bound to locals once; only short-lived ints/floats per pass.
        clock = self.clock
        sleep = self.sleep
        t0_ns = self.t0_ns
        period_ns = self.period_ns
        spin_ns = self.spin_ns
        record_jitter = self.jitter.record_ns
        record_exec = self.exec_time.record_ns
        stop_is_set = stop.is_set if stop is not None else None
        limit = -1 if max_steps is None else max_steps
        steps = 0
        k = 0
        while steps != limit:
            if stop_is_set is not None and stop_is_set():
                break
            deadline_ns = t0_ns + k * period_ns
            woke_ns = sleep_until_ns(deadline_ns, spin_ns, clock, sleep)
            result = step(k, deadline_ns / _NS_PER_S)
            ended_ns = clock()
            steps += 1
            self.steps = steps
            record_jitter(woke_ns - deadline_ns)
            record_exec(ended_ns - woke_ns)
            if result is False:
                break
            k += 1
            late_ns = ended_ns - (deadline_ns + period_ns)
            if late_ns > 0:
                # Deadlines k, k+1, ... that are already behind us are skipped, not replayed.
                skipped = (late_ns - 1) // period_ns + 1
                self.overruns += 1
                self.missed_periods += skipped
                k += skipped

    def _bare_iterations(self, n_steps: int, stop: threading.Event | None) -> None:
        clock = self.clock
        sleep = self.sleep
        t0_ns = self.t0_ns
        period_ns = self.period_ns
        spin_ns = self.spin_ns
        record_jitter = self.jitter.record_ns
        stop_is_set = stop.is_set if stop is not None else None
        steps = 0
        k = 0
        while steps != n_steps:
            if stop_is_set is not None and stop_is_set():
                break
            deadline_ns = t0_ns + k * period_ns
            woke_ns = sleep_until_ns(deadline_ns, spin_ns, clock, sleep)
            steps += 1
            self.steps = steps
            record_jitter(woke_ns - deadline_ns)
            k += 1
            late_ns = woke_ns - (deadline_ns + period_ns)
            if late_ns > 0:
                skipped = (late_ns - 1) // period_ns + 1
                self.overruns += 1
                self.missed_periods += skipped
                k += skipped


def run_bare_sleep_loop(period_s: float, n_steps: int, spin_s: float = 0.0002) -> LoopStats:
    """Sleep to ``n_steps`` deadlines exactly as FixedStepLoop does, calling nothing."""
    return FixedStepLoop(period_s, spin_s).run_bare(n_steps)


def _empty_step(k: int, t_deadline: float) -> None:
    return None


def measure_jitter(
    period_s: float,
    seconds: float,
    step: StepFunction | None = None,
    *,
    spin_s: float = 0.0002,
    bare: bool = False,
) -> LoopStats:
    """Run the loop for about ``seconds`` with ``step`` (default: an empty step) and
    return its statistics; ``bare=True`` measures the sleep-only baseline instead."""
    n_steps = max(1, round(seconds / period_s))
    if bare:
        return run_bare_sleep_loop(period_s, n_steps, spin_s)
    loop = FixedStepLoop(period_s, spin_s)
    return loop.run(step if step is not None else _empty_step, max_steps=n_steps)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Measure the fixed-step loop's jitter.")
    parser.add_argument("--period", type=float, default=0.001, help="period in seconds")
    parser.add_argument("--seconds", type=float, default=5.0, help="duration in seconds")
    parser.add_argument("--spin", type=float, default=0.0002, help="busy-wait budget in seconds")
    parser.add_argument("--bare", action="store_true", help="sleep-only baseline")
    args = parser.parse_args(argv)
    stats = measure_jitter(args.period, args.seconds, spin_s=args.spin, bare=args.bare)
    print(json.dumps(stats.as_dict()))


if __name__ == "__main__":
    main()
