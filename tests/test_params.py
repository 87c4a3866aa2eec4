"""Parameter validation (firmware_py.params): every rule of Lemma 3, (11), Table 1 is named."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from firmware_py.params import (
    COMPENSATIONS,
    LAWS,
    ControllerParams,
    ObserverParams,
    ParameterError,
    beta_from_beta_n,
    is_hurwitz,
)

TABLE1 = {
    "alpha": [40.0, 30.0, 15.0],
    "beta_n": 0.5,
    "K": [100.0, 100.0],
    "K0": [10.0, 10.0],
    "omega": [0.01, 0.01],
    "p": [5.0, 5.0],
    "a": 100.0,
}
OBSERVER = {"gamma": [2.0, 1.0, 1.0], "M": [10.0, 5.0], "eps": 0.005}


def controller(**changes: Any) -> dict[str, Any]:
    table = dict(TABLE1)
    table.update(changes)
    return {k: v for k, v in table.items() if v is not None}


def observer(**changes: Any) -> dict[str, Any]:
    table = dict(OBSERVER)
    table.update(changes)
    return {k: v for k, v in table.items() if v is not None}


# --- the valid set -----------------------------------------------------------------------------


def test_table1_builds_with_the_papers_values():
    p = ControllerParams.from_mapping(3, TABLE1)
    assert p.n == 3 and p.law == "barrier" and p.compensation == "default"
    assert p.alpha == (40.0, 30.0, 15.0)
    assert p.beta == pytest.approx((1 / 4, 1 / 3, 1 / 2), abs=1e-15)
    assert (p.K, p.K0, p.omega, p.p, p.a) == (
        (100.0, 100.0),
        (10.0, 10.0),
        (0.01, 0.01),
        (5.0, 5.0),
        100.0,
    )


def test_scalars_apply_to_both_loops_and_defaults_are_table1():
    p = ControllerParams.from_mapping(3, {"alpha": [40, 30, 15], "beta_n": 0.5, "p": 7})
    assert p.p == (7.0, 7.0)
    assert (p.K, p.K0, p.omega, p.a) == ((100.0, 100.0), (10.0, 10.0), (0.01, 0.01), 100.0)


@pytest.mark.parametrize(
    ("beta_n", "n", "expected"),
    [
        (0.5, 3, (1 / 4, 1 / 3, 1 / 2)),  # Table 1
        (0.5, 1, (0.5,)),
        (0.5, 2, (1 / 3, 1 / 2)),
        (0.75, 2, (0.75 * 1 / (2 - 0.75), 0.75)),
    ],
)
def test_beta_from_beta_n_is_recursion_11(beta_n, n, expected):
    assert beta_from_beta_n(beta_n, n) == pytest.approx(expected, abs=1e-15)


@given(st.floats(0.05, 0.999), st.integers(1, 6))
def test_beta_from_beta_n_satisfies_11_and_decreases(beta_n, n):
    b = (*beta_from_beta_n(beta_n, n), 1.0)
    for i in range(1, n):  # beta_{i-1} = beta_i beta_{i+1} / (2 beta_{i+1} - beta_i)
        assert b[i - 1] == pytest.approx(b[i] * b[i + 1] / (2 * b[i + 1] - b[i]), rel=1e-12)
        assert 0.0 < b[i - 1] < b[i]
    assert b[n - 1] == beta_n


def test_explicit_beta_that_satisfies_11_is_accepted():
    p = ControllerParams.from_mapping(3, controller(beta_n=None, beta=[0.25, 1 / 3, 0.5]))
    assert p.beta[0] == 0.25


def test_replace_revalidates():
    p = ControllerParams.from_mapping(3, TABLE1)
    assert p.replace(law="linear").law == "linear"
    with pytest.raises(ParameterError, match="controller.law"):
        p.replace(law="pid")


def test_observer_table_builds():
    o = ObserverParams.from_mapping(3, OBSERVER)
    assert (o.gamma, o.M, o.eps) == ((2.0, 1.0, 1.0), (10.0, 5.0), 0.005)


# --- every rule, one error naming parameter and rule -------------------------------------------


@pytest.mark.parametrize(
    ("table", "name", "rule"),
    [
        (controller(alpha=[10.0, 1.0, 1.0]), "controller.alpha", "Hurwitz"),  # a3 a2 < a1
        (controller(alpha=[40.0, 30.0]), "controller.alpha", "3 entries"),
        (controller(alpha=[40.0, 30.0, 15.0, 1.0]), "controller.alpha", "3 entries"),
        (controller(alpha=[40.0, -30.0, 15.0]), "controller.alpha[1]", "> 0"),
        (controller(alpha=[0.0, 30.0, 15.0]), "controller.alpha[0]", "> 0"),
        (controller(alpha="40 30 15"), "controller.alpha", "list of 3"),
        (controller(alpha=40.0), "controller.alpha", "list of 3"),
        (controller(alpha=None), "controller.alpha", "required"),
        (controller(beta_n=None, beta=[0.3, 0.3, 0.5]), "controller.beta", "(11)"),
        (controller(beta_n=None, beta=[0.25, 1 / 3]), "controller.beta", "3 entries"),
        (controller(beta_n=None, beta=[0.25, 1 / 3, 1.5]), "controller.beta[2]", "(0, 1]"),
        (controller(beta_n=None, beta=[-0.25, 1 / 3, 0.5]), "controller.beta[0]", "(0, 1]"),
        (controller(beta=[0.25, 1 / 3, 0.5]), "controller", "either beta or beta_n"),
        (controller(beta_n=None), "controller.beta", "required"),
        (controller(beta_n=1.0), "controller.beta_n", "(0, 1)"),
        (controller(beta_n=0.0), "controller.beta_n", "(0, 1)"),
        (controller(beta_n=-0.5), "controller.beta_n", "(0, 1)"),
        (controller(law="pid"), "controller.law", "one of"),
        (controller(law=1), "controller.law", "one of"),
        (controller(compensation="magic"), "controller.compensation", "one of"),
        (controller(gains=[1, 2]), "unknown key(s) ['gains']", "known"),
        (controller(K=[100.0, 100.0, 1.0]), "controller.K", "2 entries"),
    ],
)
def test_controller_rule_violations_name_parameter_and_rule(table, name, rule):
    with pytest.raises(ParameterError) as info:
        ControllerParams.from_mapping(3, table)
    assert name in str(info.value)
    assert rule in str(info.value)


@pytest.mark.parametrize("key", ["K", "K0", "omega", "p"])
@pytest.mark.parametrize("value", [0.0, -1.0])
def test_non_positive_pair_gains_are_rejected(key, value):
    with pytest.raises(ParameterError, match=rf"controller\.{key} must be > 0"):
        ControllerParams.from_mapping(3, controller(**{key: value}))
    with pytest.raises(ParameterError, match=rf"controller\.{key}\[1\] must be > 0"):
        ControllerParams.from_mapping(3, controller(**{key: [1.0, value]}))
    with pytest.raises(ParameterError, match=rf"controller\.{key}\[0\] must be > 0"):
        ControllerParams.from_mapping(3, controller(**{key: [value, 1.0]}))


@pytest.mark.parametrize("value", [0.0, -100.0])
def test_non_positive_tanh_slope_is_rejected(value):
    with pytest.raises(ParameterError, match=r"controller\.a must be > 0"):
        ControllerParams.from_mapping(3, controller(a=value))


BAD_NUMBERS = [
    (True, "must be a number"),
    (False, "must be a number"),
    ("5", "must be a number"),
    (None, "must be a number"),
    (math.nan, "must be finite"),
    (math.inf, "must be finite"),
    (-math.inf, "must be finite"),
]


@pytest.mark.parametrize("key", ["K", "K0", "omega", "p", "a", "beta_n"])
@pytest.mark.parametrize(("value", "rule"), BAD_NUMBERS)
def test_bool_str_nan_inf_scalars_are_rejected(key, value, rule):
    table = controller()
    table[key] = value
    with pytest.raises(ParameterError) as info:
        ControllerParams.from_mapping(3, table)
    assert f"controller.{key}" in str(info.value) and rule in str(info.value)


@pytest.mark.parametrize("key", ["alpha", "beta"])
@pytest.mark.parametrize(("value", "rule"), BAD_NUMBERS)
def test_bool_str_nan_inf_vector_entries_are_rejected(key, value, rule):
    good = {"alpha": [40.0, 30.0, 15.0], "beta": [0.25, 1 / 3, 0.5]}[key]
    table = controller(beta_n=None, beta=[0.25, 1 / 3, 0.5])
    table[key] = [good[0], value, good[2]]
    with pytest.raises(ParameterError) as info:
        ControllerParams.from_mapping(3, table)
    assert f"controller.{key}[1]" in str(info.value) and rule in str(info.value)


@pytest.mark.parametrize("n", [0, -1, 1.5, True, "3"])
def test_model_order_must_be_a_positive_int(n):
    with pytest.raises(ParameterError, match="model order n"):
        ControllerParams.from_mapping(n, TABLE1)


def test_every_law_and_compensation_name_is_accepted():
    for law in LAWS:
        for comp in COMPENSATIONS:
            p = ControllerParams.from_mapping(3, controller(law=law, compensation=comp))
            assert (p.law, p.compensation) == (law, comp)


def test_hurwitz_message_prints_the_polynomial():
    with pytest.raises(ParameterError) as info:
        ControllerParams.from_mapping(3, controller(alpha=[10.0, 1.0, 1.0]))
    msg = str(info.value)
    assert msg.startswith("controller.alpha: s^3 + 1 s^2 + 1 s^1 + 10")
    assert "Lemma 3" in msg


@pytest.mark.parametrize(
    ("table", "name", "rule"),
    [
        (observer(eps=0.0), "observer.eps", "> 0"),
        (observer(eps=-0.001), "observer.eps", "> 0"),
        (observer(eps=math.nan), "observer.eps", "finite"),
        (observer(eps=math.inf), "observer.eps", "finite"),
        (observer(eps=True), "observer.eps", "a number"),
        (observer(eps="0.001"), "observer.eps", "a number"),
        (observer(M=[10.0, 0.0]), "observer.M[1] (M_3)", "> 0"),
        (observer(M=[-10.0, 5.0]), "observer.M[0] (M_2)", "> 0"),
        (observer(M=[10.0]), "observer.M", "2 entries"),
        (observer(M=[10.0, math.inf]), "observer.M[1]", "finite"),
        (observer(gamma=[2.0, 1.0]), "observer.gamma", "3 entries"),
        (observer(gamma=[2.0, 0.0, 1.0]), "observer.gamma[1]", "> 0"),
        (observer(gamma=[2.0, 1.0, False]), "observer.gamma[2]", "a number"),
        (observer(eps=None), "observer.eps", "required"),
        (observer(gamma=None), "observer.gamma", "required"),
        (observer(M=None), "observer.M", "required"),
        (observer(epsilon=0.001), "unknown key(s) ['epsilon']", "known"),
    ],
)
def test_observer_rule_violations_name_parameter_and_rule(table, name, rule):
    with pytest.raises(ParameterError) as info:
        ObserverParams.from_mapping(3, table)
    assert name in str(info.value)
    assert rule in str(info.value)


def test_cascaded_observer_needs_order_two():
    with pytest.raises(ParameterError, match="n >= 2"):
        ObserverParams.from_mapping(1, {"gamma": [1.0], "M": [], "eps": 0.001})


def test_parameter_error_is_a_value_error():
    assert issubclass(ParameterError, ValueError)


def test_direct_construction_with_order_zero_is_a_parameter_error():
    with pytest.raises(ParameterError):
        ControllerParams(n=0, alpha=(), beta=())


# --- is_hurwitz against independent criteria ---------------------------------------------------


def routh_hurwitz_3(alpha: tuple[float, float, float]) -> bool:
    """s^3 + a3 s^2 + a2 s + a1 is Hurwitz iff a1, a3 > 0 and a3 a2 > a1."""
    a1, a2, a3 = alpha
    return a1 > 0 and a3 > 0 and a3 * a2 > a1


coef = st.floats(-50.0, 50.0, allow_nan=False)


@given(coef, coef, coef)
def test_is_hurwitz_matches_routh_hurwitz_for_n3(a1, a2, a3):
    # Keep away from the stability boundary, where any root finder is a coin toss.
    assume(min(abs(a1), abs(a3), abs(a3 * a2 - a1)) > 1e-3)
    assert is_hurwitz((a1, a2, a3)) == routh_hurwitz_3((a1, a2, a3))


@given(coef, coef)
def test_is_hurwitz_matches_routh_hurwitz_for_n2(a1, a2):
    assume(min(abs(a1), abs(a2)) > 1e-6)
    assert is_hurwitz((a1, a2)) == (a1 > 0 and a2 > 0)


def poly_from_roots(roots: list[complex]) -> tuple[float, ...]:
    """alpha (constant term first) of the monic polynomial with these roots."""
    coeffs = np.real(np.poly(roots))  # highest power first, leading 1
    return tuple(float(c) for c in coeffs[1:][::-1])


root_pairs = st.lists(st.tuples(st.floats(0.1, 10.0), st.floats(0.0, 10.0)), min_size=1, max_size=3)


@settings(max_examples=200)
@given(root_pairs, st.booleans(), st.floats(0.1, 10.0))
def test_is_hurwitz_on_polynomials_built_from_chosen_roots(pairs, unstable, bad_real):
    roots: list[complex] = []
    for decay, freq in pairs:
        roots += [complex(-decay, freq), complex(-decay, -freq)]
    if unstable:
        roots.append(complex(bad_real, 0.0))
    else:
        roots.append(complex(-bad_real, 0.0))
    assert is_hurwitz(poly_from_roots(roots)) is (not unstable)


def test_marginally_stable_polynomial_is_not_hurwitz():
    # s^3 + s^2 + s + 1 = (s + 1)(s^2 + 1): a3 a2 = a1, undamped pair at +-i.
    assert not is_hurwitz((1.0, 1.0, 1.0))


def test_imaginary_axis_root_at_zero_is_not_hurwitz():
    assert not is_hurwitz((0.0, 1.0))  # s (s + 1)
