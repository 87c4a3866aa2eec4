"""The barrier-function disturbance observer (26)-(29), with the sign of erratum 1."""

from __future__ import annotations

import math
from collections.abc import Callable

import pytest

from firmware_py.barrier_gain import BARRIER, BarrierAdaptiveGain
from firmware_py.disturbance_observer import DisturbanceObserver
from sitl.models import paper_agent
from sitl.plant import Plant

RATE, OMEGA, P, K0, A, DT = 100.0, 0.01, 5.0, 10.0, 100.0, 1e-3  # Table 1


def observer(s_d0: float = 0.1) -> DisturbanceObserver:
    return DisturbanceObserver(RATE, OMEGA, P, K0, A, s_d0)


def test_reset_sets_phi_from_s_d0_and_the_first_estimate_uses_k0():
    dob = observer(s_d0=0.2)
    dob.reset(1.5)
    assert dob.phi == pytest.approx(1.7)  # note 10: phi(0) = s_d(0) + x_n(0)
    assert dob.s_d == pytest.approx(0.2)
    d_hat = dob.update(1.5, DT)
    # (29): the gain takes one Euler step of K_a' = K_bar |s_d| first; (28) with erratum 1.
    k = K0 + RATE * 0.2 * DT
    assert d_hat == pytest.approx(-k * math.tanh(A * 0.2), rel=1e-12)
    dob.reset(0.0, s_d0=-0.05)
    assert dob.phi == pytest.approx(-0.05) and dob.gain.gain == K0


def test_k_max_bounds_the_estimate_when_s_d_lands_next_to_the_barrier():
    # One sample of x_n off by a period's motion (x_n' dt ~ omega) puts s_d next to
    # the wall: uncapped, (5) makes |d_hat| hundreds in one step.
    k_max = 2.0 / (A * DT)
    for cap, bound in ((math.inf, 100.0), (k_max, k_max)):
        dob = DisturbanceObserver(RATE, OMEGA, P, K0, A, 0.0, cap)
        dob.reset(0.0)
        dob.phi = -0.005  # s_d = -0.005 ...
        dob.update(0.0, DT)
        dob.phi = 0.00995  # ... then crosses zero to land next to +omega
        d_hat = dob.update(0.0, DT)
        assert dob.gain.phase == BARRIER
        if cap == math.inf:
            assert abs(d_hat) > bound  # what the cap is for
        else:
            assert abs(d_hat) <= bound


def test_propagate_is_27_with_the_input_held():
    dob = observer()
    dob.reset(0.0)
    dob.update(0.0, DT)
    phi0, d_hat = dob.phi, dob.d_hat
    dob.propagate(f=1.25, g=-2.0, u=0.5, dt=DT)
    assert dob.phi == pytest.approx(phi0 + DT * (1.25 - 1.0 + d_hat), rel=1e-15)


Disturbance = Callable[[float, float], float]

SCALAR_DISTURBANCES: dict[str, Disturbance] = {
    "constant": lambda t, x: 1.5,
    "negative constant": lambda t, x: -3.0,
    "d1 = 2 sin(0.1 pi t)": lambda t, x: 2.0 * math.sin(0.1 * math.pi * t),
    "d2 = 1 - 0.5/(cos(0.2 pi t) + 3)": lambda t, x: 1.0 - 0.5 / (math.cos(0.2 * math.pi * t) + 3),
    "state dependent 1/(sin x + 2)": lambda t, x: 1.0 / (math.sin(x) + 2.0),
    "sinusoid 1 Hz": lambda t, x: 0.8 * math.sin(2.0 * math.pi * t),
}


def run_scalar(d: Disturbance, seconds: float, sign: float = -1.0):
    """x' = f + g u + d, forward Euler; the observer sees only x and the known f, g, u.

    ``sign = -1`` is the observer under test; ``sign = +1`` rebuilds the same loop
    inline with the printed ``d_hat = +K_d sgn(s_d)``.
    """
    x = 0.3
    dob = observer()
    dob.reset(x)
    gain = BarrierAdaptiveGain(RATE, OMEGA, P, K0)
    phi = dob.phi
    rows = []
    for k in range(int(seconds / DT)):
        t = k * DT
        f, g, u = -x, 2.0 + math.sin(x), math.sin(t)
        if sign < 0:
            d_hat = dob.update(x, DT)
            s_d = dob.s_d
            dob.propagate(f, g, u, DT)
        else:
            s_d = phi - x
            if not math.isfinite(s_d) or abs(s_d) > 1e6:
                rows.append((t, s_d, math.inf, d(t, x)))
                break
            d_hat = +gain.update(s_d, DT) * math.tanh(A * s_d)  # the printed (28)
            phi += DT * (f + g * u + d_hat)
        dk = d(t, x)
        rows.append((t, s_d, d_hat, dk))
        x += DT * (f + g * u + dk)
    return rows, dob


@pytest.mark.parametrize("name", list(SCALAR_DISTURBANCES))
def test_s_d_evolves_as_d_hat_minus_d_in_discrete_time(name):
    rows, _ = run_scalar(SCALAR_DISTURBANCES[name], seconds=1.0)
    for (_, s0, d_hat, d), (_, s1, _, _) in zip(rows, rows[1:], strict=False):
        # s_d' = d_hat - d (the line after (30)), exact for the Euler plant.
        assert s1 - s0 == pytest.approx(DT * (d_hat - d), abs=1e-12)


@pytest.mark.parametrize(
    ("name", "bound"),
    [
        ("constant", 1e-9),
        ("negative constant", 1e-3),
        ("d1 = 2 sin(0.1 pi t)", 5e-3),
        ("d2 = 1 - 0.5/(cos(0.2 pi t) + 3)", 1e-3),
        ("state dependent 1/(sin x + 2)", 5e-3),
        ("sinusoid 1 Hz", 5e-2),
    ],
)
def test_d_hat_converges_to_d_after_a_transient(name, bound):
    rows, _ = run_scalar(SCALAR_DISTURBANCES[name], seconds=8.0)
    transient = [abs(d_hat - d) for t, _, d_hat, d in rows if t < 0.05]
    steady = [abs(d_hat - d) for t, _, d_hat, d in rows if t >= 3.0]
    assert max(transient) > 1.0  # it really starts wrong (s_d(0) = 0.1, K_a(0) = 10)
    assert max(steady) < bound
    assert max(abs(s) for t, s, _, _ in rows if t >= 3.0) < OMEGA  # held inside the barrier


@pytest.mark.parametrize("name", ["constant", "d1 = 2 sin(0.1 pi t)", "sinusoid 1 Hz"])
def test_s_d_crossing_zero_switches_to_the_barrier_phase(name):
    _, dob = run_scalar(SCALAR_DISTURBANCES[name], seconds=8.0)
    assert dob.gain.phase == BARRIER


def test_a_disturbance_that_keeps_s_d_on_one_side_still_reaches_the_barrier_phase():
    # s_d(0) = 0.1 > 0 and d = -3: s_d' = -K tanh(a s_d) + 3 settles at s_d ~ +0.003 > 0.
    rows, dob = run_scalar(SCALAR_DISTURBANCES["negative constant"], seconds=8.0)
    assert max(abs(s) for t, s, _, _ in rows if t >= 1.0) < OMEGA  # it has converged...
    assert dob.gain.phase == BARRIER  # ...but Lemma 2's switch never happens


def test_the_printed_plus_sign_diverges():
    rows, _ = run_scalar(SCALAR_DISTURBANCES["constant"], seconds=8.0, sign=+1.0)
    worst = max(abs(d_hat - d) if math.isfinite(d_hat) else math.inf for _, _, d_hat, d in rows)
    last_s_d = rows[-1][1]
    assert worst > 1e3 or not math.isfinite(worst)
    assert abs(last_s_d) > 1.0  # s_d runs away instead of sliding at zero
    # The corrected sign on the very same loop converges (the test above), so it is the sign.
    good, _ = run_scalar(SCALAR_DISTURBANCES["constant"], seconds=8.0)
    assert abs(good[-1][1]) < OMEGA


@pytest.mark.parametrize("index", [1, 2, 3, 4])
def test_paper_agents_disturbances_are_estimated_on_the_rk4_plant(index):
    """The paper's agents and d_1..d_4, stabilised by a linear feedback that ignores d."""
    model = paper_agent(index)
    plant = Plant([model], [[0.5, 0.2, 0.0]])
    dob = observer(s_d0=0.1)
    x = plant.x[0]
    dob.reset(x[2])
    steady = []
    for k in range(int(6.0 / DT)):
        t = k * DT
        d_hat = dob.update(x[2], DT)
        f, g = model.f(x), model.g(x)
        # x3' = -8 x1 - 12 x2 - 6 x3 + d (poles at -2) plus a bounded excitation.
        u = (-f - 8.0 * x[0] - 12.0 * x[1] - 6.0 * x[2] + math.sin(t)) / g
        dob.propagate(f, g, u, DT)
        if t >= 3.0:
            steady.append(abs(d_hat - model.d(x, t)))
        plant.step(t, [[u]], DT)
    # RK4 with u held over the step: the observer's Euler phi is the only mismatch.
    assert max(steady) < 2e-3
