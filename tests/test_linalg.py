"""expm and the exact first-order-hold discretisation (firmware_py.linalg)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py.linalg import discretise_foh, expm


@pytest.mark.parametrize("diag", [[0.0], [1.0, -2.0, 3.5], [-1000.0, -2000.0], [20.0, 0.5]])
def test_expm_of_a_diagonal_is_the_elementwise_exp(diag):
    np.testing.assert_allclose(expm(np.diag(diag)), np.diag(np.exp(diag)), rtol=1e-13, atol=0)


@pytest.mark.parametrize("n", [2, 3, 5])
@pytest.mark.parametrize("scale", [1.0, 37.0])
def test_expm_of_a_nilpotent_chain_is_its_finite_series(n, scale):
    # N = scale * shift: exp(N)_{ij} = scale^(j-i) / (j-i)! for j >= i.
    a = scale * np.eye(n, k=1)
    want = np.zeros((n, n))
    for i in range(n):
        for j in range(i, n):
            want[i, j] = scale ** (j - i) / math.factorial(j - i)
    np.testing.assert_allclose(expm(a), want, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("theta", [0.1, 1.0, math.pi, 10.0, 123.4])
def test_expm_of_a_generator_of_rotations_is_the_rotation(theta):
    a = np.array([[0.0, -theta], [theta, 0.0]])
    c, s = math.cos(theta), math.sin(theta)
    np.testing.assert_allclose(expm(a), [[c, -s], [s, c]], atol=1e-11 * max(1.0, theta))


def test_expm_of_a_jordan_block():
    lam, t = -3.0, 0.7
    a = np.array([[lam, 1.0], [0.0, lam]]) * t
    e = math.exp(lam * t)
    np.testing.assert_allclose(expm(a), [[e, t * e], [0.0, e]], rtol=1e-13)


matrices = st.integers(1, 4).flatmap(
    lambda n: st.lists(st.floats(-5.0, 5.0), min_size=n * n, max_size=n * n).map(
        lambda v: np.array(v).reshape(n, n)
    )
)


@settings(max_examples=60)
@given(matrices)
def test_expm_inverse_is_expm_of_minus(a):
    n = a.shape[0]
    np.testing.assert_allclose(expm(a) @ expm(-a), np.eye(n), atol=1e-9 * np.exp(np.abs(a).sum()))


@settings(max_examples=40)
@given(st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3))
def test_expm_of_a_similarity_transform(eigs):
    # A = V diag V^-1 with a well-conditioned V: exp(A) = V exp(diag) V^-1.
    v = np.array([[1.0, 0.5, 0.0], [0.0, 1.0, 0.3], [0.2, 0.0, 1.0]])
    a = v @ np.diag(eigs) @ np.linalg.inv(v)
    want = v @ np.diag(np.exp(eigs)) @ np.linalg.inv(v)
    np.testing.assert_allclose(expm(a), want, rtol=1e-10, atol=1e-12)


def foh_step(phi, g0, g1, x, v0, v1):
    return phi @ x + g0 @ np.atleast_1d(v0) + g1 @ (np.atleast_1d(v1) - np.atleast_1d(v0))


@pytest.mark.parametrize(("a", "b"), [(-3.0, 2.0), (-2000.0, 2000.0), (0.5, 1.0)])
def test_scalar_foh_is_exact_for_a_ramp(a, b):
    # x' = a x + b (v0 + r t): x(h) = e^{ah} x0 + b v0 (e^{ah}-1)/a + b r (e^{ah}-1-ah)/a^2.
    h, x0, v0, r = 1e-3, 0.7, -1.2, 5.0
    phi, g0, g1 = discretise_foh(np.array([[a]]), np.array([[b]]), h)
    e = math.exp(a * h)
    want = e * x0 + b * v0 * (e - 1) / a + b * r * (e - 1 - a * h) / a**2
    got = foh_step(phi, g0, g1, np.array([x0]), v0, v0 + r * h)[0]
    assert got == pytest.approx(want, rel=1e-12, abs=1e-15)
    assert phi[0, 0] == pytest.approx(e, rel=1e-13)


def test_double_integrator_foh_is_exact_for_a_ramp_over_many_steps():
    # x'' = v(t), v = v0 + r t: position gains the v0 t^2/2 + r t^3/6 of the integral.
    a = np.array([[0.0, 1.0], [0.0, 0.0]])
    b = np.array([[0.0], [1.0]])
    h, v0, r = 0.01, 0.3, -2.0
    phi, g0, g1 = discretise_foh(a, b, h)
    x = np.array([1.0, -0.5])
    for k in range(500):
        x = foh_step(phi, g0, g1, x, v0 + r * k * h, v0 + r * (k + 1) * h)
    t = 500 * h
    want = [1.0 - 0.5 * t + v0 * t**2 / 2 + r * t**3 / 6, -0.5 + v0 * t + r * t**2 / 2]
    np.testing.assert_allclose(x, want, rtol=1e-10)


def test_constant_input_is_the_zero_order_hold():
    a = np.array([[-1.0, 2.0], [0.0, -3.0]])
    b = np.array([[1.0], [1.0]])
    h = 0.05
    phi, g0, g1 = discretise_foh(a, b, h)
    # ZOH: G0 = A^-1 (e^{Ah} - I) B.
    np.testing.assert_allclose(phi, expm(a * h), rtol=1e-14)
    np.testing.assert_allclose(g0, np.linalg.solve(a, (phi - np.eye(2)) @ b), rtol=1e-12)
    assert g1.shape == (2, 1)


def test_foh_matches_a_fine_rk4_integration_of_a_stiff_observer():
    # The observer's stage 1, (35)-(36), at eps = 0.001 with y a ramp between samples.
    eps, h = 0.001, 1e-3
    a = np.array([[-2.0 / eps, 1.0 / eps], [-1.0 / eps, 0.0]])
    b = np.array([[2.0 / eps], [1.0 / eps]])
    phi, g0, g1 = discretise_foh(a, b, h)
    x0, y0, y1 = np.array([0.3, -0.1]), 0.5, 0.8

    def rhs(t, x):
        return a @ x + b[:, 0] * (y0 + (y1 - y0) * t / h)

    x, sub = x0.copy(), 2000
    dt = h / sub
    for k in range(sub):
        t = k * dt
        k1 = rhs(t, x)
        k2 = rhs(t + dt / 2, x + dt / 2 * k1)
        k3 = rhs(t + dt / 2, x + dt / 2 * k2)
        k4 = rhs(t + dt, x + dt * k3)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    np.testing.assert_allclose(foh_step(phi, g0, g1, x0, y0, y1), x, rtol=1e-9, atol=1e-12)


def test_discretise_is_stable_for_any_stiffness():
    for k in (1e2, 1e5, 1e8):
        phi, g0, g1 = discretise_foh(np.array([[-k]]), np.array([[k]]), 1e-3)
        assert 0.0 <= phi[0, 0] < 1.0 and np.all(np.isfinite(g0)) and np.all(np.isfinite(g1))
        assert phi[0, 0] + g0[0, 0] == pytest.approx(1.0, abs=1e-12)  # DC gain 1
