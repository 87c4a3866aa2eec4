"""The plant (1): x_i' = A x_i + B [f_i(x_i) + g_i(x_i) u_i + d_i(x_i, t)], per axis.

``dynamics`` is the pure right-hand side (python-control style f(t, x, u, params));
``Plant`` integrates every agent with RK4 over each step with the input held.
"""

from __future__ import annotations

from collections.abc import Sequence

from firmware_py.model import Model


def dynamics(
    t: float, x: Sequence[float], u: float, model: Model, out: list[float], axis: int = 0
) -> list[float]:
    """(1) for one axis: chain of integrators with the model's f, g and the true d."""
    n = model.n
    for k in range(n - 1):
        out[k] = x[k + 1]
    d = model.d(x, t) if getattr(model, "m", 1) == 1 else model.d(x, t, axis)
    out[n - 1] = model.f(x) + model.g(x) * u + d
    return out


class Plant:
    """The true states of N agents, advanced by RK4 with each input held over the step."""

    def __init__(self, models: Sequence[Model], x0: Sequence[Sequence[float]]) -> None:
        self.models = list(models)
        self.x: list[list[float]] = []
        for i, (model, x) in enumerate(zip(self.models, x0, strict=True)):
            m = int(getattr(model, "m", 1))
            if len(x) != model.n * m:
                raise ValueError(f"agent {i}: x0 needs {model.n * m} values, got {len(x)}")
            self.x.append([float(v) for v in x])
        nmax = max(m.n for m in self.models)
        self._k = [[0.0] * nmax for _ in range(4)]
        self._tmp = [0.0] * nmax
        self._xa = [0.0] * nmax

    def step(self, t: float, u: Sequence[Sequence[float]], dt: float) -> None:
        """Advance every agent from t to t + dt with u[i][axis] held."""
        for i, model in enumerate(self.models):
            n = model.n
            x = self.x[i]
            for a in range(int(getattr(model, "m", 1))):
                self._rk4_axis(model, x, a * n, n, t, u[i][a], dt, a)

    def _rk4_axis(
        self,
        model: Model,
        x: list[float],
        base: int,
        n: int,
        t: float,
        u: float,
        dt: float,
        axis: int,
    ) -> None:
        k1, k2, k3, k4 = (self._k[j][:n] for j in range(4))
        xa = [x[base + k] for k in range(n)]
        tmp = [0.0] * n
        dynamics(t, xa, u, model, k1, axis)
        for k in range(n):
            tmp[k] = xa[k] + 0.5 * dt * k1[k]
        dynamics(t + 0.5 * dt, tmp, u, model, k2, axis)
        for k in range(n):
            tmp[k] = xa[k] + 0.5 * dt * k2[k]
        dynamics(t + 0.5 * dt, tmp, u, model, k3, axis)
        for k in range(n):
            tmp[k] = xa[k] + dt * k3[k]
        dynamics(t + dt, tmp, u, model, k4, axis)
        for k in range(n):
            x[base + k] = xa[k] + dt / 6.0 * (k1[k] + 2.0 * k2[k] + 2.0 * k3[k] + k4[k])
