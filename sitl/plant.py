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
        # Per order n: the RK4 stage states (length n, as the models expect), shared.
        stages = {model.n: tuple([0.0] * model.n for _ in range(4)) for model in self.models}
        # Everything a step looks up, resolved once per agent.
        self._agents = [
            (model.f, model.g, model.d, m, model.n, *stages[model.n])
            for model, m in zip(self.models, self._axes, strict=True)
        ]

    def step(self, t: float, u: Sequence[Sequence[float]], dt: float) -> None:
        """Advance every agent from t to t + dt with u[i][axis] held (RK4 on (1))."""
        half = 0.5 * dt
        th = t + half
        t1 = t + dt
        sixth = dt / 6.0
        xs, d_last = self.x, self.d_last
        for i, (f, g, dist, m, n, xa, s2, s3, s4) in enumerate(self._agents):
            x = xs[i]
            ui = u[i]
            nm1 = n - 1
            for a in range(m):
                base = a * n
                ua = ui[a]
                for k in range(n):
                    xa[k] = x[base + k]
                # (1) is a chain of integrators: every stage's derivative is the stage
                # state shifted by one, plus the top row f + g u + d. So the stage states
                # s2..s4 hold all of k1..k4 but their tops (same operations as stored k's).
                d1 = dist(xa, t) if m == 1 else dist(xa, t, a)
                k1 = f(xa) + g(xa) * ua + d1
                for k in range(nm1):
                    s2[k] = xa[k] + half * xa[k + 1]
                s2[nm1] = xa[nm1] + half * k1
                k2 = f(s2) + g(s2) * ua + (dist(s2, th) if m == 1 else dist(s2, th, a))
                for k in range(nm1):
                    s3[k] = xa[k] + half * s2[k + 1]
                s3[nm1] = xa[nm1] + half * k2
                k3 = f(s3) + g(s3) * ua + (dist(s3, th) if m == 1 else dist(s3, th, a))
                for k in range(nm1):
                    s4[k] = xa[k] + dt * s3[k + 1]
                s4[nm1] = xa[nm1] + dt * k3
                k4 = f(s4) + g(s4) * ua + (dist(s4, t1) if m == 1 else dist(s4, t1, a))
                for k in range(nm1):
                    x[base + k] = xa[k] + sixth * (
                        xa[k + 1] + 2.0 * s2[k + 1] + 2.0 * s3[k + 1] + s4[k + 1]
                    )
                x[base + nm1] = xa[nm1] + sixth * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
                d_last[i][a] = d1
