"""The barrier-function adaptive disturbance observer, (26)-(29) and (49)-(52).

    s_d = phi - x_n                          (26)
    phi' = f(x) + g(x) u + d_hat             (27)
    d_hat = -K_d(t, s_d) tanh(a s_d)         (28), sign corrected: erratum 1
    K_d: Lemma 2 on sigma = s_d              (29), with K_a' = K_bar |s_d|: erratum 2

With these signs s_d' = d_hat - d, which is Lemma 2's sigma' = mu + delta, so
d_hat converges to the lumped disturbance d. The printed +K_d sgn(s_d) diverges.

Two samplings (``implicit``; docs/controller.md, "Sampled-data form"):

* paper (``implicit=False``): (28) at the sample, d_hat[k] = -K(s_d[k]) tanh(a s_d[k]),
  then (27) by forward Euler;
* implicit: over the step to come, s_d[k+1] = s_d[k] + dt (d_hat[k] - delta[k]), with
  delta the step's mean of x_n' - f - g u. The last step's delta is known exactly
  from the samples, delta[k-1] = d_hat[k-1] - (s_d[k] - s_d[k-1]) / dt, and is the
  prediction of delta[k]; then (28) is solved at the end of the step,
  d_hat[k] = -K(s_d+) Sgn(s_d+) with s_d+ = z + dt d_hat[k], z = s_d[k] - dt delta[k-1]
  (``BarrierAdaptiveGain.implicit_update``). |d_hat| <= K still; inside the sliding
  set (|z| <= dt K) d_hat = -z / dt puts s_d+ on zero.
"""

from __future__ import annotations

import math

from .barrier_gain import BarrierAdaptiveGain

_tanh = math.tanh


class DisturbanceObserver:
    """Estimates the lumped disturbance d_i of one axis from x_n and the known f, g."""

    __slots__ = ("a", "gain", "phi", "s_d", "d_hat", "_sd0", "implicit", "_sd_prev", "_span")

    def __init__(
        self,
        rate: float,
        omega: float,
        p: float,
        k0: float,
        a: float,
        s_d0: float = 0.0,
        k_max: float = float("inf"),
        implicit: bool = False,
    ) -> None:
        self.a = float(a)
        self.implicit = bool(implicit)
        # k_max: with d_hat = -K tanh(a s_d), (26)-(27) sampled at dt give
        # s_d[k+1] = s_d[k] - dt K tanh(a s_d[k]) - dt d: the same loop as u_s of (21),
        # which overshoots zero every step for K > 2 / (a dt) (barrier_gain.py).
        self.gain = BarrierAdaptiveGain(rate, omega, p, k0, k_max=k_max)
        self._sd0 = float(s_d0)
        self.phi = 0.0
        self.s_d = 0.0
        self.d_hat = 0.0
        self._sd_prev = 0.0
        self._span = 0.0  # s integrated by propagate() since the last sample

    def reset(self, x_n: float, s_d0: float | None = None) -> None:
        """phi(0) = s_d(0) + x_n(0) (note 10); clears the adaptive gain."""
        if s_d0 is not None:
            self._sd0 = float(s_d0)
        self.phi = self._sd0 + x_n
        self.s_d = self._sd0
        self.d_hat = 0.0
        self._sd_prev = self.s_d
        self._span = 0.0
        self.gain.reset()

    def update(self, x_n: float, dt: float) -> float:
        """Take this sample of x_n and return d_hat (26), (28), (29)."""
        s_d = self.phi - x_n
        self.s_d = s_d
        if self.implicit:
            span = self._span
            # delta of the last step, exactly; none before the first propagated step.
            delta = self.d_hat - (s_d - self._sd_prev) / span if span > 0.0 else 0.0
            z = s_d - dt * delta
            d_hat = (self.gain.implicit_update(z, dt) - z) / dt
            self._sd_prev = s_d
            self._span = 0.0
        else:
            k = self.gain.update(s_d, dt)
            d_hat = -k * _tanh(self.a * s_d)
        self.d_hat = d_hat
        return d_hat

    def propagate(self, f: float, g: float, u: float, dt: float) -> None:
        """Integrate (27) over the step with the input held."""
        self.phi += dt * (f + g * u + self.d_hat)
        self._span += dt
