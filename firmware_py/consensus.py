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
    """Computes e^(0..n-1) of (15)/(45) into a preallocated list.

    ``compensation`` brings every sample to the same instant before it is
    compared (issue 4): "none" uses samples as they are; "predict" extrapolates
    each neighbour's and the leader's sample from its stamp to ``now`` along the
    chain of integrators, using the neighbour's own published top derivative nu_j.
    """

    __slots__ = ("n", "axis", "b", "degree", "e", "compensation", "_xj", "_yl")

    def __init__(self, n: int, b: float, degree: float, axis: int = 0,
                 compensation: str = "none") -> None:
        self.n = n
        self.axis = axis
        self.b = float(b)
        self.degree = float(degree)
        self.e = [0.0] * n
        self.compensation = compensation
        self._xj = [0.0] * (n + 1)
        self._yl = [0.0] * (n + 1)

    def _neighbour_at(self, slot: NeighbourSlot, now: float) -> list[float]:
        n, base, out = self.n, self.axis * self.n, self._xj
        x = slot.x
        for k in range(n):
            out[k] = x[base + k]
        out[n] = slot.nu[self.axis]
        if self.compensation != "none":
            tau = now - slot.stamp
            if tau > 0.0:
                _taylor_in_place(out, n + 1, tau)
        return out

    def _leader_at(self, leader: LeaderSlot, now: float) -> list[float]:
        n, out = self.n, self._yl
        base = self.axis * (n + 1)
        y = leader.y
        for k in range(n + 1):
            out[k] = y[base + k]
        if self.compensation != "none":
            tau = now - leader.stamp
            if tau > 0.0:
                _taylor_in_place(out, n + 1, tau)
        return out

    def update(self, x: Sequence[float], slots: Sequence[NeighbourSlot], leader: LeaderSlot,
               now: float) -> list[float]:
        """Fill and return e; also returns y0^(n) and sum a_ij nu_j via attributes of the law."""
        n, e, b = self.n, self.e, self.b
        for k in range(n):
            e[k] = 0.0
        for slot in slots:
            if not slot.valid:
                continue
            xj = self._neighbour_at(slot, now)
            w = slot.weight
            for k in range(n):
                e[k] += w * (x[k] - xj[k])
        if b > 0.0:
            yl = self._leader_at(leader, now)
            for k in range(n):
                e[k] += b * (x[k] - yl[k])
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
        comp = "none" if params.compensation == "none" else "predict"
        self.errors = ConsensusErrors(self.n, b, self.degree, axis, comp)
        self.gain = BarrierAdaptiveGain(params.K[0], params.omega[0], params.p[0], params.K0[0])
        self._alpha = params.alpha
        self._beta = params.beta
        self._a = params.a
        self.reset()

    def reset(self) -> None:
        self.gain.reset()
        self.u_s = 0.0  # (21): u_s(0) = 0
        self.int_chi = 0.0
        self.h_prev = 0.0
        self.s = 0.0
        self.chi = 0.0
        self.u = 0.0
        self._started = False

    def update(self, now: float, x: Sequence[float], f: float, g: float, d_hat: float,
               s_d: float, slots: Sequence[NeighbourSlot], leader: LeaderSlot) -> float:
        n, dt = self.n, self.dt
        e = self.errors.update(x, slots, leader, now)
        alpha, beta = self._alpha, self._beta
        chi = 0.0
        for k in range(n):
            chi += alpha[k] * sig(e[k], beta[k])  # (20)
        h = e[n - 1] + self.int_chi + s_d  # (24)
        if self._started:
            s = (h - self.h_prev) / dt  # (25)
        else:
            s = 0.0
        k_s = self.gain.update(s, dt) if self._started else self.gain.gain
        self.u_s -= dt * k_s * math.tanh(self._a * s)  # (21), smoothed sgn (note 4)
        nbr = 0.0
        deg = self.b
        for slot in slots:
            if slot.valid:
                nbr += slot.weight * slot.nu[self.axis]
                deg += slot.weight
        if deg <= 0.0:
            deg = self.degree
        y0n = leader.y[self.axis * (n + 1) + n] if self.b > 0.0 else 0.0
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
        comp = "none" if params.compensation == "none" else "predict"
        self.errors = ConsensusErrors(self.n, b, self.degree, axis, comp)
        self._alpha = params.alpha
        self.u = 0.0

    def reset(self) -> None:
        self.u = 0.0

    def update(self, now: float, x: Sequence[float], f: float, g: float, d_hat: float,
               s_d: float, slots: Sequence[NeighbourSlot], leader: LeaderSlot) -> float:
        n = self.n
        e = self.errors.update(x, slots, leader, now)
        alpha = self._alpha
        lin = 0.0
        for k in range(n):
            lin += alpha[k] * e[k]
        nbr = 0.0
        deg = self.b
        for slot in slots:
            if slot.valid:
                nbr += slot.weight * slot.nu[self.axis]
                deg += slot.weight
        if deg <= 0.0:
            deg = self.degree
        y0n = leader.y[self.axis * (n + 1) + n] if self.b > 0.0 else 0.0
        self.u = (self.b * y0n + nbr - deg * f - lin) / (deg * g)
        return self.u
