"""The consensus laws: the paper's barrier-function law and a linear baseline.

One instance per controlled axis. ``update`` reads the neighbour and leader
slots the runtime filled (firmware_py.signals) and returns u_i; it allocates
nothing: every buffer is made in ``__init__``.

Consensus errors, (15) and (45), for k = 0..n-1:

    e^(k) = sum_j a_ij (x_{i,k+1} - x_{j,k+1}) + b_i (x_{i,k+1} - y0^(k))

The barrier law, (19)-(25) (and (43)-(48) with estimates in place of x):

    chi = sum_k alpha_{k+1} sig(e^(k))^beta_{k+1}           (20), sig(v)^b = sgn(v)|v|^b
    h   = e^(n-1) + int chi dt + s_d                          (24)
    s   = (h[k] - h[k-1]) / dt                                (25), Remark 6
    u_s' = -K_s(t, s) tanh(a s)                               (21), Lemma 2 gain (22)
    u   = [b y0^(n) + sum_j a_ij nu_j - D (d_hat + f) - chi + u_s] / (D g)   (19)

with D = sum_j a_ij + b_i over the neighbours the runtime passes this step
(a neighbour lost past its timeout may be dropped, see bus.agent_node) and nu_j = f_j + g_j u_j(t - tau) + d_hat_j, which each
neighbour publishes itself (Remark 5, note 7).

The linear baseline (IMPLEMENTING.md, note 11) is the same feedback
linearisation with chi = sum_k alpha_{k+1} e^(k), no u_s and no d_hat.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from .barrier_gain import BarrierAdaptiveGain
from .params import ControllerParams
from .signals import LeaderSlot, NeighbourSlot


class ConsensusErrors:
    """Computes e^(0..n-1) of (15)/(45), the neighbour term sum_j a_ij nu_j and D_i.

    Every neighbour sample carries its stamp s_j; ``compensation`` decides how a
    sample taken tau = now - s_j ago is brought to ``now`` (docs/delay.md):

    * ``"none"``: used as it is (the paper's law; fragile beyond a few ms);
    * ``"predict"``: the neighbour's state is extrapolated along the chain of
      integrators, x_j(now) ~ sum_m x_{j,k+m}(s_j) tau^m / m!, with its own
      published top derivative nu_j;
    * ``"relative"`` (the default): the *relative* state r = x_i - x_j is formed
      at the neighbour's stamp, from this agent's own recorded history, and only
      r is extrapolated: x_j(now) ~ x_i(now) - Taylor_tau(r(s_j)). Near consensus
      every agent moves along the same leader trajectory, so the common motion
      over tau comes from the agent's own exact measurements and the prediction
      error is of the order of the (small) relative motion, not of the motion
      itself. The top derivative is handled the same way:
      nu_j(now) ~ nu_i(now) - (nu_i(s_j) - nu_j(s_j)).

    The leader's reference carries all derivatives up to n of a smooth signal, so
    it is extrapolated by Taylor in both compensating modes. A sample whose stamp
    equals ``now`` is used exactly as it is in every mode.
    """

    __slots__ = ("n", "axis", "b", "degree", "e", "compensation", "nu_sum", "deg_now", "y0n",
                 "_xj", "_yl", "_r", "_own", "_ht", "_hx", "_head", "_count", "_cap", "_nu_rings", "e_top_raw")

    def __init__(self, n: int, b: float, degree: float, axis: int = 0,
                 compensation: str = "relative", history: int = 512) -> None:
        if compensation not in ("none", "predict", "relative"):
            raise ValueError(f"compensation must be none, predict or relative, got {compensation!r}")
        self.n = n
        self.axis = axis
        self.b = float(b)
        self.degree = float(degree)
        self.e = [0.0] * n
        self.compensation = compensation
        self.nu_sum = 0.0
        self.e_top_raw = 0.0
        self.deg_now = self.degree
        self.y0n = 0.0
        self._xj = [0.0] * (n + 1)
        self._yl = [0.0] * (n + 1)
        self._r = [0.0] * (n + 1)
        self._own = [0.0] * (n + 1)
        # Own history ring: stamps and [x_1..x_n, nu] per sample.
        self._cap = history
        self._ht = [-math.inf] * history
        self._hx = [[0.0] * (n + 1) for _ in range(history)]
        self._head = -1
        self._count = 0
        self._nu_rings: dict = {}

    def reset(self) -> None:
        self._head = -1
        self._count = 0

    def _record(self, now: float, x: Sequence[float], nu: float) -> None:
        head = (self._head + 1) % self._cap
        self._head = head
        if self._count < self._cap:
            self._count += 1
        self._ht[head] = now
        row = self._hx[head]
        n = self.n
        for k in range(n):
            row[k] = x[k]
        row[n] = nu

    def _own_at(self, stamp: float) -> list[float]:
        """Own [x, nu] at ``stamp``, linearly interpolated in the history (clamped to it)."""
        out, n1, cap = self._own, self.n + 1, self._cap
        ht, hx = self._ht, self._hx
        idx = self._head
        newer = idx
        for _ in range(self._count - 1):
            if ht[idx] <= stamp:
                break
            newer = idx
            idx = (idx - 1) % cap
        t0, t1 = ht[idx], ht[newer]
        a, b = hx[idx], hx[newer]
        if idx == newer or t1 <= t0 or stamp <= t0:
            for k in range(n1):
                out[k] = a[k]
        else:
            w = (stamp - t0) / (t1 - t0)
            if w > 1.0:
                w = 1.0
            for k in range(n1):
                out[k] = a[k] + w * (b[k] - a[k])
        return out

    def _nu_mean(self, slot: NeighbourSlot) -> float:
        ring = self._nu_rings.get(slot.agent_id)
        if ring is None:
            ring = self._nu_rings[slot.agent_id] = [[0.0] * NU_WIN, 0, -1, 0]
        buf, head, last_seq, count = ring
        if slot.seq != last_seq:
            head = (head + 1) % NU_WIN
            buf[head] = slot.nu[self.axis]
            count = min(count + 1, NU_WIN)
            ring[1], ring[2], ring[3] = head, slot.seq, count
        if count == 0:
            return slot.nu[self.axis]
        acc = 0.0
        for i in range(count):
            acc += buf[(head - i) % NU_WIN]
        return acc / count

    def update(self, x: Sequence[float], nu_own: float, slots: Sequence[NeighbourSlot],
               leader: LeaderSlot, now: float) -> list[float]:
        """Fill ``e``, ``nu_sum``, ``deg_now`` and ``y0n`` for this instant; returns e."""
        n, e, b, axis = self.n, self.e, self.b, self.axis
        comp = self.compensation
        if comp == "relative":
            self._record(now, x, nu_own)
        for k in range(n):
            e[k] = 0.0
        nu_sum = 0.0
        deg = b
        base = axis * n
        xj = self._xj
        top_raw = 0.0
        nm1 = n - 1
        for slot in slots:
            if not slot.valid:
                continue
            w = slot.weight
            sx = slot.x
            tau = now - slot.stamp
            top_raw += w * (x[nm1] - sx[base + nm1])
            if comp == "none" or tau <= 0.0:
                for k in range(n):
                    e[k] += w * (x[k] - sx[base + k])
                nu_sum += w * slot.nu[axis]
            elif comp == "predict":
                for k in range(n):
                    xj[k] = sx[base + k]
                xj[n] = self._nu_mean(slot)
                _taylor_in_place(xj, n + 1, tau)
                for k in range(n):
                    e[k] += w * (x[k] - xj[k])
                if LAMBDA >= 0.0 and leader.valid:
                    lb = axis * (n + 1)
                    y0n_s = leader.y[lb + n]
                    nu_sum += w * (y0n_s + LAMBDA * (xj[n] - y0n_s))
                else:
                    nu_sum += w * xj[n]
            else:
                own = self._own_at(slot.stamp)
                r = self._r
                for k in range(n):
                    r[k] = own[k] - sx[base + k]
                r[n] = own[n] - slot.nu[axis]
                if REL_TAYLOR:
                    _taylor_in_place(r, n + 1, tau)
                for k in range(n):
                    e[k] += w * r[k]  # x_i(now) - x_j(now) ~ r(now)
                nu_sum += w * (nu_own - r[n] if REL_NU_OWN else slot.nu[axis])
            deg += w
        if b > 0.0:
            yl = self._yl
            ybase = axis * (n + 1)
            ly = leader.y
            for k in range(n + 1):
                yl[k] = ly[ybase + k]
            tau = now - leader.stamp
            if comp == "relative" and PAST_LEADER and tau > 0.0:
                own = self._own_at(leader.stamp)
                for k in range(n):
                    e[k] += b * (own[k] - yl[k])
            else:
                if comp != "none" and tau > 0.0:
                    _taylor_in_place(yl, n + 1, tau)
                for k in range(n):
                    e[k] += b * (x[k] - yl[k])
            top_raw += b * (x[nm1] - yl[nm1])
            self.y0n = yl[n]
        else:
            self.y0n = 0.0
        self.nu_sum = nu_sum
        self.e_top_raw = top_raw
        self.deg_now = deg if deg > 0.0 else self.degree
        return e


def _taylor_in_place(v: list[float], length: int, tau: float) -> None:
    """v[k] <- sum_m v[k+m] tau^m / m!  (chain of integrators, top derivative held)."""
    for k in range(length - 1):
        acc = v[k]
        term = 1.0
        for m in range(1, length - k):
            term *= tau / m
            acc += v[k + m] * term
        v[k] = acc


import os
NU_WIN = int(os.environ.get("NU_WIN", "1"))
PAST_LEADER = os.environ.get("PAST_LEADER", "0") == "1"
REL_TAYLOR = os.environ.get("REL_TAYLOR", "1") == "1"
REL_NU_OWN = os.environ.get("REL_NU_OWN", "1") == "1"
LAMBDA = float(os.environ.get("LAMBDA", "-1"))
RAW_H = os.environ.get("RAW_H", "0") == "1"
_COMPENSATION = {"none": "none", "predict": "predict", "relative": "relative",
                 "default": "predict"}


def sig(v: float, beta: float) -> float:
    """sgn(v) |v|^beta, continuous at 0 (Lemma 3)."""
    if v > 0.0:
        return v**beta
    if v < 0.0:
        return -((-v) ** beta)
    return 0.0


class BarrierConsensusLaw:
    """(19)-(25): the distributed finite-time adaptive consensus tracking law, one axis."""

    __slots__ = ("params", "n", "dt", "b", "degree", "errors", "gain", "u_s", "int_chi", "h_prev",
                 "s", "chi", "u", "_started", "_alpha", "_beta", "_a", "axis")

    def __init__(self, params: ControllerParams, neighbour_weights: Sequence[float], b: float,
                 dt: float, axis: int = 0) -> None:
        self.params = params
        self.n = params.n
        self.dt = float(dt)
        self.b = float(b)
        self.axis = axis
        self.degree = float(sum(neighbour_weights)) + self.b
        if self.degree <= 0.0:
            raise ValueError("an agent needs at least one neighbour or a leader link (b > 0)")
        self.errors = ConsensusErrors(self.n, b, self.degree, axis,
                                      _COMPENSATION[params.compensation])
        self.gain = BarrierAdaptiveGain(params.K[0], params.omega[0], params.p[0], params.K0[0])
        self._alpha = params.alpha
        self._beta = params.beta
        self._a = params.a
        self.reset()

    def reset(self) -> None:
        self.errors.reset()
        self.gain.reset()
        self.u_s = 0.0  # (21): u_s(0) = 0
        self.int_chi = 0.0
        self.h_prev = 0.0
        self.s = 0.0
        self.chi = 0.0
        self.u = 0.0
        self._started = False

    def update(self, now: float, x: Sequence[float], f: float, g: float, d_hat: float,
               s_d: float, nu_own: float, slots: Sequence[NeighbourSlot],
               leader: LeaderSlot) -> float:
        n, dt = self.n, self.dt
        errors = self.errors
        e = errors.update(x, nu_own, slots, leader, now)
        alpha, beta = self._alpha, self._beta
        chi = 0.0
        for k in range(n):
            chi += alpha[k] * sig(e[k], beta[k])  # (20)
        h = (errors.e_top_raw if RAW_H else e[n - 1]) + self.int_chi + s_d  # (24)
        if self._started:
            s = (h - self.h_prev) / dt  # (25)
        else:
            s = 0.0
        k_s = self.gain.update(s, dt) if self._started else self.gain.gain
        self.u_s -= dt * k_s * math.tanh(self._a * s)  # (21), smoothed sgn (note 4)
        nbr, deg, y0n = errors.nu_sum, errors.deg_now, errors.y0n
        u = (self.b * y0n + nbr - deg * (d_hat + f) - chi + self.u_s) / (deg * g)  # (19)
        self.int_chi += dt * chi
        self.h_prev = h
        self.s = s
        self.chi = chi
        self.u = u
        self._started = True
        return u


class LinearConsensusLaw:
    """Baseline (note 11): feedback linearisation with f, g and linear consensus gains alpha."""

    __slots__ = ("params", "n", "b", "degree", "errors", "u", "axis", "_alpha")

    def __init__(self, params: ControllerParams, neighbour_weights: Sequence[float], b: float,
                 dt: float, axis: int = 0) -> None:
        self.params = params
        self.n = params.n
        self.b = float(b)
        self.axis = axis
        self.degree = float(sum(neighbour_weights)) + self.b
        if self.degree <= 0.0:
            raise ValueError("an agent needs at least one neighbour or a leader link (b > 0)")
        self.errors = ConsensusErrors(self.n, b, self.degree, axis,
                                      _COMPENSATION[params.compensation])
        self._alpha = params.alpha
        self.u = 0.0

    def reset(self) -> None:
        self.errors.reset()
        self.u = 0.0

    def update(self, now: float, x: Sequence[float], f: float, g: float, d_hat: float,
               s_d: float, nu_own: float, slots: Sequence[NeighbourSlot],
               leader: LeaderSlot) -> float:
        n = self.n
        errors = self.errors
        e = errors.update(x, nu_own, slots, leader, now)
        alpha = self._alpha
        lin = 0.0
        for k in range(n):
            lin += alpha[k] * e[k]
        nbr, deg, y0n = errors.nu_sum, errors.deg_now, errors.y0n
        self.u = (self.b * y0n + nbr - deg * f - lin) / (deg * g)
        return self.u
