"""The barrier-function adaptive gain of Lemma 2, (5) and (8).

Two phases (Obeid et al., Automatica 2018, the source of Lemma 2):
  * adaptive: K_a' = K_bar |sigma| (8), from K_a(0), until sigma first reaches
    zero (in discrete time: changes sign, or lands on zero);
  * barrier: K_b(sigma) = omega p / (omega - |sigma|) (5), which holds sigma
    inside (-omega, omega) in continuous time.

t_bar is also taken when sigma settles inside ``entry_band * omega`` without
changing sign: with tanh(a sigma) in place of sgn, a bounded disturbance can
hold the equilibrium of sigma on the side it started from, and the adaptive
gain would then grow without bound (like sqrt(t)) in a long run.

In discrete time |sigma| can still step to or past the barrier, where (5) is
infinite or negative. The gain is never evaluated there: the step falls back
to the adaptive phase (IMPLEMENTING.md, note 3) and re-enters the barrier phase
at the next zero crossing inside the barrier. The adaptive phase restarts from
the present gain capped at K_b(omega/2) = 2p: measured on paper case 1,
restarting from the uncapped present gain (which can be sampled next to the
wall, K ~ 3000) diverges, and restarting from the gain the first adaptive phase
ended with diverges too.

``k_max`` caps the barrier value where the *sampled* loop stops being stable:
for u_s[k+1] = u_s[k] - dt K tanh(a s) the linearised loop gain is 1 - a dt K,
so K > 2 / (a dt) (= 20 = 4p with Table 1's numbers at 1 ms) overshoots zero
every step. Near the wall (5) is orders of magnitude above that; one such step
threw paper case 1 from 1e-5 to 0.1 errors. The cap keeps the continuous law's
shape where the sampled loop can follow it.
"""

from __future__ import annotations

import math

ADAPTIVE = 0
BARRIER = 1


def sampled_gain_cap(a: float, dt: float) -> float:
    """2 / (a dt): the largest K the sampled loop x[k+1] = x[k] - dt K tanh(a x) follows
    without overshooting zero every step (the ``k_max`` of the module docstring)."""
    return 2.0 / (a * dt)


class BarrierAdaptiveGain:
    """K(t, sigma) of (8): one instance per sliding variable (s_i of (22), s_d of (29))."""

    __slots__ = (
        "rate",
        "omega",
        "p",
        "k0",
        "phase",
        "gain",
        "_last_sigma",
        "_started",
        "barrier_exits",
        "overshoots",
        "k_max",
        "entry_band",
    )

    def __init__(
        self,
        rate: float,
        omega: float,
        p: float,
        k0: float,
        k_max: float = float("inf"),
        entry_band: float = 0.5,
    ) -> None:
        if not (rate > 0 and omega > 0 and p > 0 and k0 > 0):
            raise ValueError("BarrierAdaptiveGain: rate, omega, p and k0 must all be > 0")
        self.rate = float(rate)
        self.omega = float(omega)
        self.p = float(p)
        self.k0 = float(k0)
        self.k_max = float(k_max)
        self.entry_band = float(entry_band)
        self.barrier_exits = 0
        self.overshoots = 0
        self.reset()

    def reset(self) -> None:
        self.phase = ADAPTIVE
        self.gain = self.k0
        self._last_sigma = 0.0
        self._started = False

    def barrier(self, sigma: float) -> float:
        """(5): omega p / (omega - |sigma|); only for |sigma| < omega."""
        return self.omega * self.p / (self.omega - abs(sigma))

    def update(self, sigma: float, dt: float) -> float:
        """Advance the gain to this sample of sigma and return K(t, sigma)."""
        mag = sigma if sigma >= 0.0 else -sigma
        omega = self.omega
        if self.phase == BARRIER:
            if mag < omega:
                k = omega * self.p / (omega - mag)
                k_max = self.k_max
                self.gain = k if k < k_max else k_max
            else:
                # Stepped out of the barrier: adapt upward from the present gain.
                self.phase = ADAPTIVE
                self.barrier_exits += 1
                # Restart no higher than K_b(omega / 2) = 2 p: the last barrier
                # value may have been sampled next to the wall (thousands), and
                # a gain that large makes the sampled loop chatter and diverge.
                self.gain = min(self.gain, 2.0 * self.p) + self.rate * mag * dt
        else:
            crossed = self._started and (sigma == 0.0 or (sigma > 0.0) != (self._last_sigma > 0.0))
            if (crossed and mag < omega) or (self._started and mag <= self.entry_band * omega):
                self.phase = BARRIER
                # Capped on entry too: a crossing can land next to the wall.
                k = omega * self.p / (omega - mag)
                k_max = self.k_max
                self.gain = k if k < k_max else k_max
            elif crossed:
                # Sampled sigma jumped across zero and over the whole barrier band:
                # the gain is already more than enough; growing it further only
                # makes the jumps larger. Fall back to the same cap and go on.
                self.overshoots += 1
                self.gain = min(self.gain, 2.0 * self.p) + self.rate * mag * dt
            else:
                self.gain += self.rate * mag * dt  # (8), forward Euler
        self._last_sigma = sigma
        self._started = True
        return self.gain

    def implicit_update(self, z: float, dt: float) -> float:
        """The implicit (backward Euler) step of sigma' = -K(t, sigma) Sgn(sigma) + delta.

        ``z`` is sigma one step ahead if the switching term did nothing this step
        (the caller's prediction, delta included); the step solves

            sigma+ = z - dt K(sigma+) Sgn(sigma+),   Sgn(0) = [-1, 1] (set-valued)

        for sigma+ and returns it; the correction the caller applies is z - sigma+.
        With K evaluated at sigma+ (not at the sample before, as ``update`` does):

        * adaptive phase, (8) with K_a(k) = K_a(k-1) + dt K_bar |sigma+|: if
          |z| <= dt K_a(k-1), sigma+ = 0 -- sigma reaches zero within the step,
          which is t_bar, and the barrier phase starts; else
          |sigma+| = (|z| - dt K_a(k-1)) / (1 + dt^2 K_bar);
        * barrier phase, (5): |sigma+| + dt omega p / (omega - |sigma+|) = |z| has,
          for |z| > dt p, exactly one root in (0, omega) (the left side runs from
          dt p to infinity there), the smaller root of
          r^2 - (omega + |z|) r + omega (|z| - dt p) = 0; for |z| <= dt p, sigma+ = 0.

        So sigma+ is inside the barrier for every z: (5) is never evaluated at or
        past omega, no cap is needed, and the correction is at most |z| (no gain
        sampled next to the wall can throw the loop). Obeid et al.'s continuous
        argument is kept step by step: zero is reached in finitely many steps (each
        adaptive step takes dt K_a >= dt K_a(0) off |sigma| until it fits), and from
        then on |sigma+| < omega.
        """
        mag = z if z >= 0.0 else -z
        p, omega = self.p, self.omega
        if self.phase == BARRIER:
            step = dt * p
            if mag <= step:
                self.gain = p
                self._last_sigma = 0.0
                return 0.0
            # Product of the roots over the larger one: no cancellation for large |z|.
            r = (
                2.0
                * omega
                * (mag - step)
                / (omega + mag + math.sqrt((omega - mag) * (omega - mag) + 4.0 * omega * step))
            )
            if r >= omega:  # only by rounding, for |z| >> omega
                r = math.nextafter(omega, 0.0)
            self.gain = omega * p / (omega - r)
        else:
            step = dt * self.gain
            self._started = True
            if mag <= step:
                self.phase = BARRIER
                self.gain = p  # K_b(0) = p (5)
                self._last_sigma = 0.0
                return 0.0
            r = (mag - step) / (1.0 + dt * dt * self.rate)
            self.gain += dt * self.rate * r
        sigma = r if z >= 0.0 else -r
        self._last_sigma = sigma
        return sigma
