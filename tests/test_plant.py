"""The plant (1): chain of integrators with f, g, d, integrated by RK4 with u held (sitl.plant)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sitl.models import double_integrator, paper_agent
from sitl.plant import Plant, dynamics


class LinearAxis:
    """x1' = x2, x2' = -k x1 - c x2 + u (+ 0 disturbance): a damped oscillator."""

    n = 2

    def __init__(self, k: float = 4.0, c: float = 0.6) -> None:
        self.k, self.c = k, c

    def f(self, x):
        return -self.k * x[0] - self.c * x[1]

    def g(self, x):
        return 1.0

    def d(self, x, t):
        return 0.0


def exact_linear(model: LinearAxis, x0, u: float, t: float) -> np.ndarray:
    """x(t) = e^{At} x0 + A^-1 (e^{At} - I) B u, by eigen-decomposition (independent of linalg)."""
    a = np.array([[0.0, 1.0], [-model.k, -model.c]])
    w, v = np.linalg.eig(a)
    eat = (v @ np.diag(np.exp(w * t)) @ np.linalg.inv(v)).real
    b = np.array([0.0, 1.0])
    return eat @ np.asarray(x0) + np.linalg.solve(a, (eat - np.eye(2)) @ b) * u


def test_dynamics_is_equation_1():
    model = paper_agent(3)
    x, t, u = [0.3, -0.2, 0.5], 1.7, 0.8
    out = dynamics(t, x, u, model, [0.0] * 3)
    assert out[:2] == [-0.2, 0.5]  # A_bar x: the chain of integrators
    assert out[2] == pytest.approx(model.f(x) + model.g(x) * u + model.d(x, t), rel=1e-15)


def test_dynamics_passes_the_axis_to_multi_axis_disturbances():
    model = double_integrator(m=2, amplitude=1.0, frequency=0.5)
    out0 = dynamics(0.4, [0.0, 0.0], 0.0, model, [0.0, 0.0], axis=0)[1]
    out1 = dynamics(0.4, [0.0, 0.0], 0.0, model, [0.0, 0.0], axis=1)[1]
    assert out0 == pytest.approx(model.d([0, 0], 0.4, 0))
    assert out1 == pytest.approx(model.d([0, 0], 0.4, 1)) and out0 != out1


@pytest.mark.parametrize("u", [0.0, 1.5])
def test_rk4_is_fourth_order_on_a_linear_system(u):
    model = LinearAxis()
    x0, t_end = [1.0, -0.5], 2.0
    errors = []
    for dt in (0.1, 0.05, 0.025):
        plant = Plant([model], [x0])
        steps = int(round(t_end / dt))
        for k in range(steps):
            plant.step(k * dt, [[u]], dt)
        errors.append(np.max(np.abs(np.array(plant.x[0]) - exact_linear(model, x0, u, t_end))))
    for coarse, fine in zip(errors, errors[1:], strict=False):
        assert coarse / fine == pytest.approx(16.0, rel=0.15)  # halving dt: 2^4


def test_rk4_is_fourth_order_in_time_varying_forcing():
    # x' = cos(t) via d(x, t) (n = 1): x(T) = sin(T) exactly.
    class Forced:
        n = 1

        def f(self, x):
            return 0.0

        def g(self, x):
            return 1.0

        def d(self, x, t):
            return math.cos(3.0 * t)

    errors = []
    for dt in (0.2, 0.1, 0.05):
        plant = Plant([Forced()], [[0.0]])
        for k in range(int(round(2.0 / dt))):
            plant.step(k * dt, [[0.0]], dt)
        errors.append(abs(plant.x[0][0] - math.sin(6.0) / 3.0))
    assert errors[0] / errors[1] == pytest.approx(16.0, rel=0.15)
    assert errors[1] / errors[2] == pytest.approx(16.0, rel=0.15)


def test_input_is_held_over_the_step():
    # x'' = u (double integrator): one step from rest gives u dt^2 / 2 exactly.
    plant = Plant([double_integrator()], [[0.0, 0.0]])
    plant.step(0.0, [[2.0]], 0.1)
    assert plant.x[0] == pytest.approx([0.01, 0.2], rel=1e-14)


def test_multi_axis_agents_step_every_axis_independently():
    model = double_integrator(m=3)
    plant = Plant([model, paper_agent(1)], [[0.0, 1.0, 1.0, 0.0, 5.0, -1.0], [1.0, 0.2, 0.0]])
    plant.step(0.0, [[0.0, 2.0, 0.0], [0.0]], 0.5)
    assert plant.x[0] == pytest.approx([0.5, 1.0, 1.25, 1.0, 4.5, -1.0], rel=1e-14)
    assert all(math.isfinite(v) for v in plant.x[1])


def test_paper_agent_step_matches_a_hand_rk4():
    model = paper_agent(4)
    x0, u, t, dt = [0.3, -0.1, 0.2], 0.7, 0.5, 1e-3

    def rhs(tt, x):
        return np.array([x[1], x[2], model.f(x) + model.g(x) * u + model.d(x, tt)])

    x = np.array(x0)
    k1 = rhs(t, x)
    k2 = rhs(t + dt / 2, x + dt / 2 * k1)
    k3 = rhs(t + dt / 2, x + dt / 2 * k2)
    k4 = rhs(t + dt, x + dt * k3)
    want = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    plant = Plant([model], [x0])
    plant.step(t, [[u]], dt)
    np.testing.assert_allclose(plant.x[0], want, rtol=1e-14, atol=1e-16)


def test_initial_state_length_is_checked():
    with pytest.raises(ValueError, match="x0 needs 3 values"):
        Plant([paper_agent(1)], [[0.0, 0.0]])
    with pytest.raises(ValueError, match="x0 needs 4 values"):
        Plant([double_integrator(m=2)], [[0.0, 0.0]])
    with pytest.raises(ValueError):
        Plant([paper_agent(1), paper_agent(2)], [[0.0, 0.0, 0.0]])


def _textbook_rk4(model, x: list[float], t: float, u: list[float], dt: float) -> list[float]:
    """RK4 with full derivative vectors, in the plain-Python operation order of (1):
    x + h k per element and x + dt/6 (k1 + 2 k2 + 2 k3 + k4), so results are bit-exact."""
    n, m = model.n, getattr(model, "m", 1)
    out = []
    for a in range(m):
        xa = x[a * n : (a + 1) * n]

        def rhs(tt: float, s: list[float], a: int = a) -> list[float]:
            d = model.d(s, tt) if m == 1 else model.d(s, tt, a)
            return s[1:] + [model.f(s) + model.g(s) * u[a] + d]

        half = 0.5 * dt
        k1 = rhs(t, xa)
        k2 = rhs(t + half, [xk + half * kk for xk, kk in zip(xa, k1, strict=True)])
        k3 = rhs(t + half, [xk + half * kk for xk, kk in zip(xa, k2, strict=True)])
        k4 = rhs(t + dt, [xk + dt * kk for xk, kk in zip(xa, k3, strict=True)])
        sixth = dt / 6.0
        out += [xa[k] + sixth * (k1[k] + 2.0 * k2[k] + 2.0 * k3[k] + k4[k]) for k in range(n)]
    return out


def test_step_is_bit_identical_to_textbook_rk4_for_mixed_orders_and_axes():
    # Agents of different orders and axis counts share the stage buffers by order.
    rng = np.random.default_rng(7)
    models = [paper_agent(1), double_integrator(m=2, amplitude=0.3), paper_agent(2)]
    models += [paper_agent(3), paper_agent(4), LinearAxis()]
    x0 = [list(rng.normal(0.0, 0.5, size=mo.n * getattr(mo, "m", 1))) for mo in models]
    plant = Plant(models, x0)
    want = [list(map(float, x)) for x in x0]
    t, dt = 0.25, 1e-3
    for _ in range(50):
        u = [list(rng.normal(0.0, 1.0, size=getattr(mo, "m", 1))) for mo in models]
        before = want
        want = [_textbook_rk4(mo, x, t, ui, dt) for mo, x, ui in zip(models, want, u, strict=True)]
        plant.step(t, u, dt)
        assert plant.x == want  # exact, not approx
        # d_last: the true disturbance at the start of the step, per axis.
        assert plant.d_last[0] == [models[0].d(before[0], t)]
        assert plant.d_last[1] == [models[1].d(before[1][2 * a : 2 * a + 2], t, a) for a in (0, 1)]
        t += dt
