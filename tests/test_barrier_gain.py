"""The barrier-function adaptive gain of Lemma 2, (5)-(9) (firmware_py.barrier_gain)."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py.barrier_gain import ADAPTIVE, BARRIER, BarrierAdaptiveGain

RATE, OMEGA, P, K0, DT = 100.0, 0.01, 5.0, 10.0, 1e-3  # Table 1, note 10


def gain() -> BarrierAdaptiveGain:
    return BarrierAdaptiveGain(RATE, OMEGA, P, K0)


def test_starts_adaptive_at_k0():
    g = gain()
    assert (g.phase, g.gain, g.barrier_exits, g.overshoots) == (ADAPTIVE, K0, 0, 0)


@pytest.mark.parametrize("sigma", [0.5, -0.5, 3.0, 0.02, -0.03])
def test_adaptive_phase_grows_like_kbar_abs_sigma_dt(sigma):
    g = gain()
    for k in range(1, 101):
        # (8): K_a' = K_bar |sigma|, forward Euler; no sign change, so no switch.
        assert g.update(sigma, DT) == pytest.approx(K0 + k * RATE * abs(sigma) * DT, rel=1e-12)
        assert g.phase == ADAPTIVE


@pytest.mark.parametrize("sigma", [1e-4, -2e-3, 0.5 * OMEGA])
def test_settling_inside_the_entry_band_without_a_sign_change_starts_the_barrier_phase(sigma):
    # t_bar without a zero crossing: sigma held at a one-sided equilibrium inside the band.
    g = gain()
    g.update(0.5, DT)
    assert g.phase == ADAPTIVE
    k = g.update(sigma, DT)
    assert g.phase == BARRIER
    assert k == pytest.approx(OMEGA * P / (OMEGA - abs(sigma)), rel=1e-12)


def test_adaptive_phase_integrates_a_varying_sigma():
    g = gain()
    sigmas = [0.3, 0.1, 0.7, 0.02, 1.5]
    for s in sigmas:
        g.update(s, DT)
    assert g.gain == pytest.approx(K0 + RATE * DT * sum(sigmas), rel=1e-12)


@pytest.mark.parametrize("after", [-0.005, 0.0, -1e-9, 0.0099])
def test_switches_to_barrier_at_a_zero_crossing_inside_the_band(after):
    g = gain()
    before = 0.5 if after <= 0.0 else -0.5
    g.update(before, DT)
    g.update(before, DT)
    k = g.update(after, DT)
    assert g.phase == BARRIER
    assert k == pytest.approx(OMEGA * P / (OMEGA - abs(after)), rel=1e-12)  # (5)


@pytest.mark.parametrize("after", [0.0099, -0.00999, 0.009])
def test_a_crossing_next_to_the_wall_enters_the_barrier_phase_at_most_at_k_max(after):
    # A crossing that lands next to the wall: (5) is hundreds there, far above the
    # largest gain the sampled loop stays stable with; entry is capped like the rest
    # of the barrier phase (the uncapped entry kicked d_hat by ~600 in a real run).
    k_max = 20.0
    g = BarrierAdaptiveGain(RATE, OMEGA, P, K0, k_max=k_max)
    before = -0.5 if after > 0.0 else 0.5
    g.update(before, DT)
    g.update(before, DT)
    k = g.update(after, DT)
    assert g.phase == BARRIER
    assert k == min(OMEGA * P / (OMEGA - abs(after)), k_max)
    assert k == k_max


def test_first_sample_never_counts_as_a_crossing():
    g = gain()
    g.update(0.0, DT)  # nothing to cross from yet
    assert g.phase == ADAPTIVE and g.gain == K0


def test_crossing_over_the_whole_band_stays_adaptive_and_caps_the_gain():
    g = gain()
    for _ in range(1000):  # grow the gain well above 2 p
        g.update(1.0, DT)
    assert g.gain > 2 * P
    k = g.update(-0.5, DT)  # crossed zero but landed outside (-omega, omega)
    assert g.phase == ADAPTIVE and g.overshoots == 1
    assert k == pytest.approx(2 * P + RATE * 0.5 * DT, rel=1e-12)


@given(st.lists(st.floats(-0.999 * OMEGA, 0.999 * OMEGA), min_size=1, max_size=50))
def test_barrier_value_equals_omega_p_over_omega_minus_abs_sigma(sigmas):
    g = gain()
    g.update(0.5, DT)
    g.update(0.0, DT)  # lands on zero: barrier phase, K = p
    assert g.phase == BARRIER and g.gain == P
    for s in sigmas:
        assert g.update(s, DT) == pytest.approx(OMEGA * P / (OMEGA - abs(s)), rel=1e-12)
        assert g.phase == BARRIER
        assert g.barrier(s) == pytest.approx(g.gain, rel=1e-15)


@pytest.mark.parametrize("outside", [OMEGA, -OMEGA, 1.0000001 * OMEGA, 0.5, -7.0, 1e12])
def test_stepping_out_of_the_band_returns_to_adaptive_with_a_capped_gain(outside):
    g = gain()
    g.update(0.5, DT)
    g.update(0.0, DT)
    g.update(0.99999 * OMEGA, DT)  # right next to the wall: K_b ~ 5e5
    assert g.gain > 1e5
    k = g.update(outside, DT)
    assert g.phase == ADAPTIVE and g.barrier_exits == 1
    assert math.isfinite(k) and 0.0 < k <= 2 * P + RATE * abs(outside) * DT
    # ...and re-enters the barrier phase at the next crossing inside the band.
    g.update(-math.copysign(0.001, outside), DT)
    assert g.phase == BARRIER


def test_reset_restores_the_adaptive_phase_and_k0():
    g = gain()
    g.update(0.5, DT)
    g.update(0.0, DT)
    g.reset()
    assert (g.phase, g.gain) == (ADAPTIVE, K0)
    g.update(0.0, DT)
    assert g.phase == ADAPTIVE  # reset also forgets the last sample


@pytest.mark.parametrize("args", [(0, 1, 1, 1), (1, 0, 1, 1), (1, 1, -1, 1), (1, 1, 1, 0)])
def test_non_positive_constants_are_rejected(args):
    with pytest.raises(ValueError, match="must all be > 0"):
        BarrierAdaptiveGain(*args)


# Values at, next to and beyond the wall, huge and tiny, both signs.
edge_values = st.sampled_from(
    [
        0.0,
        OMEGA,
        -OMEGA,
        OMEGA * (1 - 1e-15),
        OMEGA * (1 + 1e-15),
        -OMEGA * (1 - 1e-12),
        math.nextafter(OMEGA, 0.0),
        math.nextafter(OMEGA, 1.0),
        1e-300,
        -1e-300,
        5e-324,
    ]
)
sigma_values = st.one_of(
    edge_values,
    st.floats(-2 * OMEGA, 2 * OMEGA),
    st.floats(-1e100, 1e100),
    st.floats(-1e-200, 1e-200),
)


@settings(max_examples=300)
@given(st.lists(sigma_values, min_size=1, max_size=200))
def test_gain_is_always_finite_and_positive_and_barrier_is_never_evaluated_outside(sigmas):
    g = gain()
    for s in sigmas:
        phase_before = g.phase
        k = g.update(s, DT)
        assert math.isfinite(k) and k > 0.0
        if g.phase == BARRIER:
            # Only ever evaluated strictly inside the band, where (5) is >= p.
            assert abs(s) < OMEGA and k >= P
            assert k == pytest.approx(OMEGA * P / (OMEGA - abs(s)), rel=1e-12)
        if phase_before == BARRIER and g.phase == ADAPTIVE:
            assert abs(s) >= OMEGA
            assert k <= 2 * P + RATE * abs(s) * DT * (1 + 1e-12)


def closed_loop(
    p: float, delta_max: float, sigma0: float, seconds: float = 15.0, a: float = 100.0
) -> tuple[list[float], BarrierAdaptiveGain]:
    """sigma' = -K(t, sigma) tanh(a sigma) + delta(t), (6)-(7), forward Euler at 1 kHz."""
    g = BarrierAdaptiveGain(RATE, OMEGA, p, K0)
    sigma, out = sigma0, []
    for k in range(int(seconds / DT)):
        t = k * DT
        delta = delta_max * (0.6 * math.sin(2.0 * t) + 0.4 * math.cos(7.0 * t))
        sigma += DT * (-g.update(sigma, DT) * math.tanh(a * sigma) + delta)
        out.append(sigma)
    return out, g


@pytest.mark.parametrize("sigma0", [1.0, -3.0, 0.005])
def test_closed_loop_converges_into_the_band_when_p_exceeds_delta_max(sigma0):
    sigmas, g = closed_loop(p=5.0, delta_max=3.0, sigma0=sigma0)
    tail = sigmas[-5000:]
    assert g.phase == BARRIER
    assert max(abs(s) for s in tail) < OMEGA
    # The residual is tanh's smoothing, not the band: K_b tanh(a sigma) = delta.
    assert max(abs(s) for s in tail) < 0.5 * OMEGA


def test_closed_loop_stays_in_the_band_of_9_when_p_is_below_delta_max():
    # (9): sigma_1 = omega (1 - p / delta_max); the barrier still holds |sigma| < omega.
    sigmas, g = closed_loop(p=1.0, delta_max=3.0, sigma0=1.0)
    tail = sigmas[-5000:]
    assert g.phase == BARRIER
    assert max(abs(s) for s in tail) < OMEGA
    assert max(abs(s) for s in tail) > OMEGA * (1 - 1.0 / 3.0) * 0.9  # it really is pushed out


def test_a_constant_gain_below_delta_max_does_not_converge():
    # The control experiment: without the adaptive/barrier gain sigma leaves the band.
    sigma = 1.0
    tail = []
    for k in range(15000):
        t = k * DT
        delta = 3.0 * (0.6 * math.sin(2.0 * t) + 0.4 * math.cos(7.0 * t))
        sigma += DT * (-1.0 * math.tanh(100.0 * sigma) + delta)
        tail.append(abs(sigma))
    assert max(tail[-5000:]) > OMEGA


@given(
    st.floats(-10.0, 10.0, allow_nan=False),
    st.floats(1e-4, 0.05),
    st.integers(0, 30),
)
def test_implicit_step_never_crosses_the_barrier(z, dt, adaptive_steps):
    """Issue 17: sigma+ of the implicit step solves sigma+ = z - dt K(sigma+) Sgn(sigma+)
    and, once in the barrier phase, |sigma+| < omega for every z."""
    gain = BarrierAdaptiveGain(RATE, OMEGA, P, K0)
    for _ in range(adaptive_steps):
        gain.implicit_update(0.5, dt)
    k_before = gain.gain
    sig = gain.implicit_update(z, dt)
    if gain.phase == BARRIER:
        assert abs(sig) < OMEGA
        if sig == 0.0:
            assert abs(z) <= dt * max(k_before, gain.gain) + 1e-12
        else:
            assert sig + dt * gain.gain * math.copysign(1.0, sig) == pytest.approx(z, abs=1e-9)
    else:
        assert sig == 0.0 or abs(sig) < abs(z)


def test_implicit_step_enters_the_barrier_phase_when_zero_is_reachable():
    gain = BarrierAdaptiveGain(RATE, OMEGA, P, K0)
    assert gain.implicit_update(0.5, DT) > 0.0 and gain.phase == ADAPTIVE
    assert gain.implicit_update(0.5 * DT * K0, DT) == 0.0
    assert gain.phase == BARRIER and gain.gain == P
