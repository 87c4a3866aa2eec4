"""State observers for unmeasured intermediate states.

``CascadedHighGainObserver`` is (35)-(40) (Khalil's cascade with saturation):

    c1' = (c2 + g1 (y - c1)) / eps                    (35)
    c2' = g2 (y - c1) / eps                           (36)
    x1_hat = c1                                       (37)
    x2_hat = M2 sat(c2 / (eps M2))                    (38)
    c_r' = -g_r (c_r + x_{r-1}_hat) / eps, r >= 3     (39)
    x_r_hat = M_r sat(g_r (c_r + x_{r-1}_hat) / (eps M_r))   (40)

Stage 1 is a linear second-order high-gain observer of y; each later stage is a
dirty derivative of the previous, saturated estimate, so no stage can peak past
its bound M_r. Its poles sit near -g/eps: with eps = 0.001 at dt = 1 ms forward
Euler is at the edge of stability (note 8). Every linear part is therefore
discretised exactly, with the input taken linear between the two samples the
observer has at step k (first-order hold; it is causal because y[k] is already
measured when the step runs), so any eps > 0 is stable.

``PlainHighGainObserver`` is the textbook n-th order observer (no cascade, no
saturation): the baseline's state estimator, which peaks.
"""

from __future__ import annotations

import numpy as np

from .linalg import discretise_foh


def _sat(v: float) -> float:
    return 1.0 if v > 1.0 else (-1.0 if v < -1.0 else v)


class CascadedHighGainObserver:
    """Estimates x_2..x_n of one axis from y = x_1, (35)-(40)."""

    __slots__ = (
        "n",
        "gamma",
        "M",
        "eps",
        "dt",
        "c",
        "x_hat",
        "_phi",
        "_g0",
        "_g1",
        "_stage_decay",
        "_stage_g0",
        "_stage_g1",
        "_y_prev",
        "_prev_in",
        "_started",
    )

    def __init__(
        self, n: int, gamma: tuple[float, ...], M: tuple[float, ...], eps: float, dt: float
    ) -> None:
        if n < 2:
            raise ValueError("CascadedHighGainObserver needs n >= 2")
        if not (eps > 0 and dt > 0):
            raise ValueError("CascadedHighGainObserver: eps and dt must be > 0")
        self.n, self.gamma, self.M, self.eps, self.dt = n, tuple(gamma), tuple(M), eps, dt
        g1, g2 = gamma[0], gamma[1]
        a = np.array([[-g1 / eps, 1.0 / eps], [-g2 / eps, 0.0]])
        b = np.array([[g1 / eps], [g2 / eps]])
        phi, g0, gg1 = discretise_foh(a, b, dt)
        self._phi = [float(v) for v in phi.ravel()]
        self._g0 = [float(v) for v in g0.ravel()]
        self._g1 = [float(v) for v in gg1.ravel()]
        # Stages r >= 3: c' = -k (c + v), exact for v linear over the step.
        self._stage_decay = [0.0] * n
        self._stage_g0 = [0.0] * n
        self._stage_g1 = [0.0] * n
        for r in range(2, n):
            k = gamma[r] / eps
            ph, s0, s1 = discretise_foh(np.array([[-k]]), np.array([[-k]]), dt)
            self._stage_decay[r] = float(ph[0, 0])
            self._stage_g0[r] = float(s0[0, 0])
            self._stage_g1[r] = float(s1[0, 0])
        self.c = [0.0] * n
        self.x_hat = [0.0] * n
        self._prev_in = [0.0] * n  # x_{r-1}_hat at the previous sample, per stage
        self._y_prev = 0.0
        self._started = False

    def reset(self, y: float) -> None:
        """Start at the first measurement with the intermediate estimates at zero."""
        for i in range(self.n):
            self.c[i] = 0.0
            self.x_hat[i] = 0.0
            self._prev_in[i] = 0.0
        self.c[0] = y
        self.x_hat[0] = y
        self._y_prev = y
        self._started = True

    def update(self, y: float) -> list[float]:
        """Advance from the previous sample to this one and return x_hat (owned buffer)."""
        if not self._started:
            self.reset(y)
            return self.x_hat
        c, xh, eps, M = self.c, self.x_hat, self.eps, self.M
        phi, g0, g1 = self._phi, self._g0, self._g1
        yp = self._y_prev
        dy = y - yp
        c1, c2 = c[0], c[1]
        c[0] = phi[0] * c1 + phi[1] * c2 + g0[0] * yp + g1[0] * dy
        c[1] = phi[2] * c1 + phi[3] * c2 + g0[1] * yp + g1[1] * dy
        self._y_prev = y
        xh[0] = c[0]
        xh[1] = M[0] * _sat(c[1] / (eps * M[0]))
        for r in range(2, self.n):
            v_prev = self._prev_in[r]
            v = xh[r - 1]
            c[r] = (
                self._stage_decay[r] * c[r]
                + self._stage_g0[r] * v_prev
                + self._stage_g1[r] * (v - v_prev)
            )
            self._prev_in[r] = v
            g = self.gamma[r]
            xh[r] = M[r - 1] * _sat(g * (c[r] + v) / (eps * M[r - 1]))
        return xh


class PlainHighGainObserver:
    """x_hat' = A x_hat + H (y - x1_hat), H_k = gamma_k / eps^k: the baseline's observer."""

    __slots__ = ("n", "x_hat", "_phi", "_g0", "_g1", "_y_prev", "_tmp", "_started")

    def __init__(self, n: int, gamma: tuple[float, ...], eps: float, dt: float) -> None:
        if n < 2:
            raise ValueError("PlainHighGainObserver needs n >= 2")
        a = np.zeros((n, n))
        h = np.array([gamma[k] / eps ** (k + 1) for k in range(n)])
        for k in range(n - 1):
            a[k, k + 1] = 1.0
        a[:, 0] -= h
        phi, g0, g1 = discretise_foh(a, h.reshape(n, 1), dt)
        if not np.all(np.abs(np.linalg.eigvals(phi)) < 1.0):
            raise ValueError("PlainHighGainObserver: gamma must make the observer Hurwitz")
        self.n = n
        self._phi = [[float(v) for v in row] for row in phi]
        self._g0 = [float(v) for v in g0.ravel()]
        self._g1 = [float(v) for v in g1.ravel()]
        self.x_hat = [0.0] * n
        self._tmp = [0.0] * n
        self._y_prev = 0.0
        self._started = False

    def reset(self, y: float) -> None:
        for i in range(self.n):
            self.x_hat[i] = 0.0
        self.x_hat[0] = y
        self._y_prev = y
        self._started = True

    def update(self, y: float) -> list[float]:
        if not self._started:
            self.reset(y)
            return self.x_hat
        xh, tmp, n = self.x_hat, self._tmp, self.n
        yp = self._y_prev
        dy = y - yp
        for i in range(n):
            row = self._phi[i]
            acc = self._g0[i] * yp + self._g1[i] * dy
            for j in range(n):
                acc += row[j] * xh[j]
            tmp[i] = acc
        for i in range(n):
            xh[i] = tmp[i]
        self._y_prev = y
        return xh
