"""The paper's four agents of Section 5.1 and the double integrator (sitl.models)."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py.model import Model
from sitl.models import DoubleIntegrator, double_integrator, paper_agent

xs = st.lists(st.floats(-5.0, 5.0), min_size=3, max_size=3)
ts = st.floats(0.0, 100.0)

# Section 5.1, typed from the paper independently of sitl.models.
PAPER = {
    1: (
        lambda x: (x[0] + 2) * (x[0] + x[1]),
        lambda x: 1.0,
        lambda x, t: 2 * math.sin(0.1 * math.pi * t),
    ),
    2: (
        lambda x: math.sin(x[1]) * (2 * x[0] + x[1]),
        lambda x: 3 - math.sin(x[0]) + math.cos(x[1]),
        lambda x, t: 1 - 0.5 / (math.cos(0.2 * math.pi * t) + 3),
    ),
    3: (
        lambda x: 0.5 * x[0] ** 2 + 0.5 * x[1] + x[2],
        lambda x: (2 - math.sin(x[1])) * (x[0] ** 2 + 1),
        lambda x, t: 1 / (1 + x[0] ** 2) - math.sin(x[1]) + 0.1,
    ),
    4: (
        lambda x: (x[0] + x[1] + x[2]) * (0.5 * x[0] + x[1] + 2 * x[2]),
        lambda x: x[0] ** 2 + x[1] ** 2 + x[2] ** 2 + 1,
        lambda x, t: 1 / (math.sin(x[0]) + 2),
    ),
}


@pytest.mark.parametrize("index", [1, 2, 3, 4])
@settings(max_examples=40)
@given(x=xs, t=ts)
def test_paper_agents_match_the_papers_formulas(index, x, t):
    model = paper_agent(index)
    f, g, d = PAPER[index]
    assert model.n == 3
    assert model.f(x) == pytest.approx(f(x), rel=1e-12, abs=1e-12)
    assert model.g(x) == pytest.approx(g(x), rel=1e-12, abs=1e-12)
    assert model.d(x, t) == pytest.approx(d(x, t), rel=1e-12, abs=1e-12)


@pytest.mark.parametrize("index", [1, 2, 3, 4])
@settings(max_examples=40)
@given(x=xs)
def test_paper_agents_input_gain_is_bounded_away_from_zero(index, x):
    # g_i in R \ {0} (1): every paper g is >= 1 on the whole state space.
    assert paper_agent(index).g(x) >= 1.0 - 1e-12


@pytest.mark.parametrize("index", [1, 2, 3, 4])
@settings(max_examples=40)
@given(x=xs, t=ts)
def test_paper_disturbances_are_bounded_assumption_1(index, x, t):
    assert abs(paper_agent(index).d(x, t)) <= 2.1 + 1e-12


@pytest.mark.parametrize("index", [0, 5, -1, "1", 1.0 + 1e-9])
def test_paper_agent_index_is_checked(index):
    with pytest.raises(ValueError, match="1, 2, 3 or 4"):
        paper_agent(index)


def test_models_follow_the_protocol():
    for model in [*(paper_agent(i) for i in range(1, 5)), double_integrator()]:
        assert isinstance(model, Model)


def test_double_integrator_per_axis_disturbance():
    model = double_integrator(m=3, amplitude=0.5, frequency=2.0, phase=0.25)
    assert isinstance(model, DoubleIntegrator)
    assert (model.n, model.m) == (2, 3)
    assert model.f([1.0, 2.0]) == 0.0 and model.g([1.0, 2.0]) == 1.0
    for axis in range(3):
        want = 0.5 * math.sin(2 * math.pi * 2.0 * 0.3 + 0.25 + axis)
        assert model.d([0.0, 0.0], 0.3, axis) == pytest.approx(want, rel=1e-14)
    assert double_integrator().d([0.0, 0.0], 1.0) == 0.0  # amplitude 0 by default
