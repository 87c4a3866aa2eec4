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
    """The true states of N agents, advanced by RK4 with each input held over the step.

    ``d_last[i][a]`` is the true disturbance at the start of the last step (the
    first RK4 stage's), for the record.
    """

    def __init__(self, models: Sequence[Model], x0: Sequence[Sequence[float]]) -> None:
        self.models = list(models)
        self.x: list[list[float]] = []
        self._axes: list[int] = []
        for i, (model, x) in enumerate(zip(self.models, x0, strict=True)):
            m = int(getattr(model, "m", 1))
            if len(x) != model.n * m:
                raise ValueError(f"agent {i}: x0 needs {model.n * m} values, got {len(x)}")
            self.x.append([float(v) for v in x])
            self._axes.append(m)
        self.d_last = [[0.0] * m for m in self._axes]
        nmax = max(m.n for m in self.models)
        self._k = [[0.0] * nmax for _ in range(4)]
        self._xa = [0.0] * nmax
        self._tmp = [0.0] * nmax

    def step(self, t: float, u: Sequence[Sequence[float]], dt: float) -> None:
        """Advance every agent from t to t + dt with u[i][axis] held."""
        for i, model in enumerate(self.models):
            n = model.n
            x = self.x[i]
            m = self._axes[i]
            for a in range(m):
                self.d_last[i][a] = self._rk4_axis(model, m, x, a * n, n, t, u[i][a], dt, a)

    def _rk4_axis(
        self,
        model: Model,
        m: int,
        x: list[float],
        base: int,
        n: int,
        t: float,
        u: float,
        dt: float,
        axis: int,
    ) -> float:
        k1, k2, k3, k4 = self._k
        xa, tmp = self._xa, self._tmp
        if len(xa) != n:  # agents of different orders share the buffers
            xa, tmp = xa[:n], tmp[:n]
        for k in range(n):
            xa[k] = x[base + k]
        f, g, dist = model.f, model.g, model.d
        half = 0.5 * dt
        # Stage 1..4 of RK4, written out: (1) is a chain of integrators.
        d1 = dist(xa, t) if m == 1 else dist(xa, t, axis)
        for k in range(n - 1):
            k1[k] = xa[k + 1]
        k1[n - 1] = f(xa) + g(xa) * u + d1
        for k in range(n):
            tmp[k] = xa[k] + half * k1[k]
        th = t + half
        for k in range(n - 1):
            k2[k] = tmp[k + 1]
        k2[n - 1] = f(tmp) + g(tmp) * u + (dist(tmp, th) if m == 1 else dist(tmp, th, axis))
        for k in range(n):
            tmp[k] = xa[k] + half * k2[k]
        for k in range(n - 1):
            k3[k] = tmp[k + 1]
        k3[n - 1] = f(tmp) + g(tmp) * u + (dist(tmp, th) if m == 1 else dist(tmp, th, axis))
        for k in range(n):
            tmp[k] = xa[k] + dt * k3[k]
        t1 = t + dt
        for k in range(n - 1):
            k4[k] = tmp[k + 1]
        k4[n - 1] = f(tmp) + g(tmp) * u + (dist(tmp, t1) if m == 1 else dist(tmp, t1, axis))
        sixth = dt / 6.0
        for k in range(n):
            x[base + k] = xa[k] + sixth * (k1[k] + 2.0 * k2[k] + 2.0 * k3[k] + k4[k])
        return d1
