"""The cascaded high-gain observer (35)-(40), and the plain one that peaks."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py.high_gain_observer import CascadedHighGainObserver, PlainHighGainObserver

GAMMA, M, DT = (2.0, 1.0, 1.0), (10.0, 5.0), 1e-3  # Section 5.2


def is_finite_list(values: list[float]) -> bool:
    return all(math.isfinite(v) for v in values)


def cascaded(eps: float, n: int = 3) -> CascadedHighGainObserver:
    gamma = (GAMMA + (1.0,) * n)[:n]
    bounds = (M + (5.0,) * n)[: n - 1]
    return CascadedHighGainObserver(n, gamma, bounds, eps, DT)


def sine(t: float) -> tuple[float, float, float]:
    """y = 2 sin(2 t), the paper's leader, and its first two derivatives."""
    return 2.0 * math.sin(2.0 * t), 4.0 * math.cos(2.0 * t), -8.0 * math.sin(2.0 * t)


def run_on_sine(obs, seconds: float = 3.0, start: float | None = None):
    """Feed samples of y; return (t, x_hat copy) rows. ``start`` = a wrong first y."""
    rows = []
    if start is not None:
        obs.reset(start)
    for k in range(int(seconds / DT) + 1):
        t = k * DT
        xh = obs.update(sine(t)[0])
        rows.append((t, list(xh)))
    return rows


def ultimate_x2_error(eps: float) -> float:
    rows = run_on_sine(cascaded(eps))
    return max(abs(xh[1] - sine(t)[1]) for t, xh in rows if t >= 1.0)


def test_first_sample_initialises_at_y_with_the_intermediate_states_at_zero():
    obs = cascaded(0.005)
    xh = obs.update(0.7)
    assert xh == [0.7, 0.0, 0.0]
    assert obs.update(0.7) is xh  # one owned buffer, overwritten in place


def test_x2_ultimate_bound_shrinks_with_eps():
    # Lemma 5, (42): |x2 - x2_hat| <= a eps after T(eps).
    e5, e1, e05 = (ultimate_x2_error(eps) for eps in (0.005, 0.001, 0.0005))
    assert e5 > e1 > e05
    assert e5 / e1 == pytest.approx(5.0, rel=0.2)  # linear in eps while eps >> dt
    # The floor of a sampled y: the slope of a chord is the derivative half a step back.
    floor = 0.5 * DT * 8.0
    assert e05 < 20 * 0.0005 + floor


def test_x1_estimate_error_is_second_order_in_eps():
    # (41): |x1 - x1_hat| <= a1 eps^2.
    errs = []
    for eps in (0.005, 0.0025):
        rows = run_on_sine(cascaded(eps))
        errs.append(max(abs(xh[0] - sine(t)[0]) for t, xh in rows if t >= 1.0))
    assert errs[0] / errs[1] == pytest.approx(4.0, rel=0.25)


@pytest.fixture(scope="module")
def paper_trajectories() -> tuple[np.ndarray, np.ndarray]:
    """True states of the four paper agents under the case-1 law, first 2 s."""
    from sitl import scenario
    from sitl.simulator import InProcessSimulator

    sc = scenario.load("paper_case1", ["sim.duration=2.0", "sim.rms_window=[1.0, 2.0]"])
    tr = InProcessSimulator(sc).run().trace
    return tr.t, tr.x


@pytest.mark.parametrize("agent", [0, 1, 2, 3])
def test_x2_bound_shrinks_with_eps_on_the_paper_agent_trajectories(paper_trajectories, agent):
    t, x = paper_trajectories
    assert np.abs(x[:, agent, 1]).max() < M[0]  # inside the observer's compact set
    bounds = []
    for eps in (0.005, 0.001, 0.0005):
        obs = cascaded(eps)
        worst = 0.0
        for k in range(len(t)):
            xh = obs.update(float(x[k, agent, 0]))
            assert abs(xh[1]) <= M[0]
            if t[k] >= 0.5:
                worst = max(worst, abs(xh[1] - x[k, agent, 1]))
        bounds.append(worst)
    assert bounds[0] > bounds[1] > bounds[2]
    assert bounds[1] < 0.02


wrong_start = st.floats(-50.0, 50.0)
internal = st.floats(-1e6, 1e6)


@settings(max_examples=40, deadline=None)
@given(wrong_start, internal, internal, st.sampled_from([0.005, 0.001, 0.0005, 1e-5]))
def test_no_estimate_ever_exceeds_its_bound_m_from_wrong_initial_conditions(y0, c2, c3, eps):
    obs = cascaded(eps)
    obs.reset(y0)
    obs.c[1], obs.c[2] = c2, c3  # arbitrary internal states, as after a glitch
    for k in range(1, 1001):
        xh = obs.update(sine(k * DT)[0])
        assert abs(xh[1]) <= M[0] and abs(xh[2]) <= M[1]
    assert abs(xh[1] - sine(1.0)[1]) < 0.2  # and it has converged after 1 s


@settings(max_examples=30, deadline=None)
@given(st.floats(-9.0, -1.0).map(lambda e: 10.0**e))
def test_any_eps_is_stable_at_one_millisecond(eps):
    # Including eps far below dt: the linear parts are discretised exactly (note 8).
    obs = cascaded(eps)
    for k in range(2001):
        t = k * DT
        y = sine(t)[0]
        xh = obs.update(y)
        assert is_finite_list(xh)
        assert abs(xh[1]) <= M[0] and abs(xh[2]) <= M[1]
    assert abs(xh[0] - y) < 0.05
    if eps <= 1e-3:
        assert abs(xh[1] - sine(t)[1]) < 0.05


@pytest.mark.parametrize("eps", [1e-5, 1e-7])
def test_eps_much_smaller_than_dt_tracks_the_sampled_derivative(eps):
    rows = run_on_sine(cascaded(eps), seconds=2.0)
    assert all(is_finite_list(xh) for _, xh in rows)
    err = max(abs(xh[1] - sine(t)[1]) for t, xh in rows if t >= 0.1)
    assert err < 0.5 * DT * 8.0 * 1.05  # the chord floor, nothing from the observer


@pytest.mark.parametrize("eps", [0.005, 0.001])
def test_plain_observer_peaks_where_the_cascade_does_not(eps):
    """The paper's point (Remark 8): same start, y(0) wrong by 5."""
    cas = run_on_sine(cascaded(eps), start=5.0)
    plain = run_on_sine(PlainHighGainObserver(3, GAMMA, eps, DT), start=5.0)
    cas_peak = max(abs(xh[1]) for _, xh in cas)
    plain_peak = max(abs(xh[1]) for _, xh in plain)
    assert cas_peak <= M[0]
    assert plain_peak > 50 * M[0]
    # Both converge afterwards; the plain one is even more accurate (Table 3 remark).
    t_end, cas_end = cas[-1]
    assert abs(cas_end[1] - sine(t_end)[1]) < 0.1
    assert abs(plain[-1][1][1] - sine(t_end)[1]) < 0.1


def test_plain_observer_peaks_more_for_smaller_eps():
    peaks = []
    for eps in (0.005, 0.001):
        rows = run_on_sine(PlainHighGainObserver(3, GAMMA, eps, DT), seconds=0.5, start=5.0)
        peaks.append(max(abs(xh[1]) for _, xh in rows))
    assert peaks[1] > 3 * peaks[0]  # the peak grows like 1/eps


@pytest.mark.parametrize("n", [2, 4])
def test_other_orders(n):
    obs = cascaded(0.001, n)
    bounds = obs.M
    for k in range(3001):
        t = k * DT
        xh = obs.update(math.sin(t))
        for r in range(1, n):
            assert abs(xh[r]) <= bounds[r - 1]
    truth = [math.sin(t), math.cos(t), -math.sin(t), -math.cos(t)][:n]
    assert xh[1] == pytest.approx(truth[1], abs=0.01)
    if n == 4:
        assert xh[3] == pytest.approx(truth[3], abs=0.1)  # two dirty derivatives down


def test_a_constant_y_gives_zero_derivative_estimates():
    obs = cascaded(0.001)
    for _ in range(500):
        xh = obs.update(1.25)
    assert xh[0] == pytest.approx(1.25, abs=1e-12)
    assert xh[1] == pytest.approx(0.0, abs=1e-9) and xh[2] == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize(
    "args",
    [
        (1, (1.0,), (), 0.001, DT),
        (3, GAMMA, M, 0.0, DT),
        (3, GAMMA, M, -1e-3, DT),
        (3, GAMMA, M, 0.001, 0.0),
    ],
)
def test_cascaded_rejects_bad_construction(args):
    with pytest.raises(ValueError):
        CascadedHighGainObserver(*args)


def test_plain_rejects_order_one_and_non_hurwitz_gains():
    with pytest.raises(ValueError, match="n >= 2"):
        PlainHighGainObserver(1, (1.0,), 0.01, DT)
    with pytest.raises(ValueError, match="Hurwitz"):
        PlainHighGainObserver(2, (-1.0, 1.0), 0.01, DT)


def test_is_finite_list():
    assert is_finite_list([0.0, 1.0, -2.0])
    assert not is_finite_list([0.0, math.nan])
    assert not is_finite_list([math.inf])
