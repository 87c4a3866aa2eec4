"""Our ArduPilot-like vehicle against a trace recorded from the real ArduCopter SITL.

tests/data/arducopter_guided_east.csv holds what real ArduCopter (V4.7.0-dev SITL, its
default parameters, GUIDED) did with setpoints streamed at 50 Hz: a 2 m position step,
and 1 m sines at 1 and 2 rad/s sent as consistent position + velocity + acceleration
trajectories. Replayed through the same parts ``sitl.vehicle.VehicleSim`` flies in
ArduPilot mode (``GuidedTargetShaper`` -> ``PositionController`` -> dynamics ``f``),
our vehicle has to do what the real one did where it matters for a controller flying
on top of it: how fast a step is taken, the lag on a trajectory it can follow, and that
a trajectory above its acceleration limit is reshaped, not followed.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from sitl.vehicle_dynamics import (
    ARDUPILOT_GAINS,
    GuidedTargetShaper,
    PositionController,
    VehicleParams,
    f,
    hover_state,
    rk4_step,
)

TRACE = Path(__file__).parent / "data" / "arducopter_guided_east.csv"
PHYSICS_DT = 1.0 / 200.0  # VehicleSim's default physics rate


def segments() -> dict[int, np.ndarray]:
    rows = np.loadtxt(TRACE, delimiter=",", comments="#")
    return {int(k): rows[rows[:, 1] == k] for k in (1, 11, 12)}


def replay(seg: np.ndarray, shaping: bool) -> np.ndarray:
    """East positions of our vehicle at the recorded times, given the recorded setpoints."""
    t_rec = seg[:, 0] - seg[0, 0]
    # NED: east is axis 1. Start where the real vehicle was, hovering.
    x = hover_state(np.array([0.0, seg[0, 5], -5.0]))
    x[4] = seg[0, 6]
    ctrl = PositionController(ARDUPILOT_GAINS)
    shaper = GuidedTargetShaper()
    shaper.reset(x[0:3], x[3:6])
    params = VehicleParams()
    out = np.empty(len(seg))
    k_sp = 0
    t = 0.0
    for i, t_i in enumerate(t_rec):
        while t < t_i - 1e-9:
            while k_sp < len(seg) and t_rec[k_sp] <= t + 1e-9:
                pos = np.array([0.0, seg[k_sp, 2], -5.0])
                vel = np.array([0.0, seg[k_sp, 3], 0.0])
                acc = np.array([0.0, seg[k_sp, 4], 0.0])
                if shaping:
                    shaper.set_input(pos, vel, acc)
                else:
                    ctrl.set_target(pos, vel, acc)
                k_sp += 1
            if shaping:
                ctrl.set_target(*shaper.update(PHYSICS_DT))
            a_cmd = ctrl.update(x[0:3], x[3:6], PHYSICS_DT)
            x = rk4_step(f, t, x, a_cmd, PHYSICS_DT, params)
            t += PHYSICS_DT
        out[i] = x[1]
    return out


def rise_time(t: np.ndarray, pos: np.ndarray, frac: float) -> float:
    x = pos - pos[0]
    return float(t[np.argmax(x >= frac * x[-1])] - t[0])


def sine_fit(t: np.ndarray, y: np.ndarray, w: float) -> tuple[float, float]:
    """Amplitude and phase of y at frequency w (least squares, after the first 3 s)."""
    m = t - t[0] > 3.0
    tt = t[m] - t[0]
    basis = np.column_stack([np.sin(w * tt), np.cos(w * tt), np.ones(m.sum())])
    c = np.linalg.lstsq(basis, y[m], rcond=None)[0]
    return float(math.hypot(c[0], c[1])), float(math.atan2(c[1], c[0]))


def test_the_trace_is_what_the_header_says() -> None:
    seg = segments()
    assert len(seg[1]) > 300 and len(seg[11]) > 500 and len(seg[12]) > 500
    step = seg[1]
    assert step[0, 2] - step[0, 5] == pytest.approx(2.0, abs=0.05)  # a 2 m step
    for k, w in ((11, 1.0), (12, 2.0)):
        amp, _ = sine_fit(seg[k][:, 0], seg[k][:, 2], w)
        assert amp == pytest.approx(1.0, abs=0.01)


def test_a_position_step_is_taken_as_fast_as_on_the_real_autopilot() -> None:
    step = segments()[1]
    t = step[:, 0]
    ours = replay(step, shaping=True)
    for frac in (0.1, 0.5, 0.9):
        real = rise_time(t, step[:, 5], frac)
        assert rise_time(t, ours, frac) == pytest.approx(real, rel=0.3), frac
    real_over = step[:, 5].max() - step[0, 2]
    assert ours.max() - step[0, 2] < max(2.0 * real_over, 0.1)
    # Without GUIDED's shaping our vehicle took a step a third faster than the real one.
    unshaped = replay(step, shaping=False)
    assert rise_time(t, unshaped, 0.5) < 0.75 * rise_time(t, step[:, 5], 0.5)


def test_a_trajectory_within_the_limits_is_followed_with_the_real_lag() -> None:
    seg = segments()[11]
    t = seg[:, 0]
    amp_sp, ph_sp = sine_fit(t, seg[:, 2], 1.0)
    amp_real, ph_real = sine_fit(t, seg[:, 5], 1.0)
    amp_ours, ph_ours = sine_fit(t, replay(seg, shaping=True), 1.0)
    lag_real = ph_sp - ph_real  # rad at 1 rad/s = seconds
    lag_ours = ph_sp - ph_ours
    assert 0.05 < lag_real < 0.15  # ~90 ms measured
    assert lag_ours == pytest.approx(lag_real, abs=0.025)
    assert amp_ours / amp_sp == pytest.approx(amp_real / amp_sp, abs=0.05)


def test_a_trajectory_above_the_acceleration_limit_is_reshaped_like_the_real_one() -> None:
    seg = segments()[12]
    t = seg[:, 0]
    late = t - t[0] > 3.0

    def rms(y: np.ndarray) -> float:
        return float(np.sqrt(np.mean((y[late] - seg[late, 2]) ** 2)))

    real = rms(seg[:, 5])
    ours = rms(replay(seg, shaping=True))
    unshaped = rms(replay(seg, shaping=False))
    assert real > 1.0  # the real autopilot does not follow 4 m/s^2 peaks
    assert ours == pytest.approx(real, rel=0.5)
    assert unshaped < 0.5 * real  # the old sim followed it: the gap that hid the failure
