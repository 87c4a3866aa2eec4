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
(a neighbour lost past its timeout may be dropped, see bus.agent_node) and
nu_j = f_j + g_j u_j(t - tau) + d_hat_j, which each neighbour publishes itself
(Remark 5, note 7).

The linear baseline (IMPLEMENTING.md, note 11) is the same feedback
linearisation with chi = sum_k alpha_{k+1} e^(k), no u_s and no d_hat.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from .barrier_gain import BarrierAdaptiveGain, sampled_gain_cap
from .params import ControllerParams
from .signals import LeaderSlot, NeighbourSlot


class ConsensusErrors:
    """Computes e^(0..n-1) of (15)/(45), the neighbour term sum_j a_ij nu_j and D_i.

    Every neighbour sample carries its stamp s_j; ``compensation`` decides how a
    sample taken tau = now - s_j ago is used (docs/delay.md):

    * ``"none"``: as it is (the paper's law; fragile beyond a few ms);
    * ``"predict"``: the neighbour's state is extrapolated along the chain of
      integrators, x_j(now) ~ sum_m x_{j,k+m}(s_j) tau^m / m!, with its own
      published top derivative nu_j;
    * ``"observer"`` (the default): a delayed neighbour is replaced by its
      estimate v_j of the leader's reference (``leader_estimate``), predicted to
      ``now``. v is smooth, so the prediction is accurate to O(tau^(n+2)), and
      the agent's own state enters undelayed: delay no longer reaches the fast
      loop, and the neutral-type coupling through u_j(t - tau) (Remark 5), which
      makes the paper's law diverge at 10 ms, is gone. A neighbour that sends no
      estimate is predicted as in "predict".

    A sample whose stamp equals ``now`` is used exactly as it is in every mode,
    so lockstep without injected faults runs the paper's law unchanged.

    Besides e^(n-1) at ``now``, ``e_top_prev`` is e^(n-1) one step earlier
    computed from the *same* samples, so the sliding variable (25) is a true
    derivative and not the jump a newly arrived (or lost) sample would cause.
    """

    __slots__ = (
        "n",
        "axis",
        "b",
        "degree",
        "dt",
        "e",
        "e_top_prev",
        "compensation",
        "nu_sum",
        "deg_now",
        "y0n",
        "top_rate",
        "_xj",
        "_vj",
        "_acc",
        "_x_top_prev",
        "_raw_top_prev",
        "_now_prev",
        "step_dt",
        "_rate_stamp",
        "_rate_top",
        "_rate_valid",
        "nu_change",
        "coupled",
    )

    def __init__(
        self,
        n: int,
        b: float,
        degree: float,
        axis: int = 0,
        compensation: str = "observer",
        dt: float = 0.001,
    ) -> None:
        if compensation not in ("none", "predict", "observer"):
            raise ValueError(
                f"compensation must be none, predict or observer, got {compensation!r}"
            )
        self.n = n
        self.axis = axis
        self.b = float(b)
        self.degree = float(degree)
        self.dt = float(dt)
        self.compensation = compensation
        self.e = [0.0] * n
        self.e_top_prev = 0.0
        self.nu_sum = 0.0
        self.deg_now = self.degree
        self.y0n = 0.0
        self.top_rate = 0.0  # y0^(n+1), from successive leader samples
        self._xj = [0.0] * (n + 2)
        self._vj = [0.0] * (n + 2)
        self._acc = [0.0] * (n + 2)
        # Per neighbour id (-1: the leader): [x_j,n, nu_j] of the last raw sample.
        self._raw_top_prev: dict[int, list[float]] = {}
        self.nu_change = 0.0
        # Whether a neighbour's input entered this step (a raw or a predicted sample, with
        # its nu_j): the Remark 5 coupling. False when every neighbour was replaced by its
        # leader estimate (compensation "observer" with delayed samples).
        self.coupled = True
        self.reset()

    def reset(self) -> None:
        self._x_top_prev = math.nan
        self._now_prev = -math.inf
        self.step_dt = self.dt
        self._raw_top_prev.clear()
        self.nu_change = 0.0
        self._rate_stamp = -math.inf
        self._rate_top = 0.0
        self._rate_valid = False

    def update(
        self,
        x: Sequence[float],
        nu_own: float,
        slots: Sequence[NeighbourSlot],
        leader: LeaderSlot,
        now: float,
    ) -> list[float]:
        """Fill ``e``, ``e_top_prev``, ``nu_sum``, ``deg_now`` and ``y0n``; returns e."""
        if self.n == 3:
            return self._update_n3(x, slots, leader, now)
        return self._update_any(x, slots, leader, now)

    def _update_n3(
        self, x: Sequence[float], slots: Sequence[NeighbourSlot], leader: LeaderSlot, now: float
    ) -> list[float]:
        """``_update_any`` unrolled for n = 3 (the paper's agents): the same operations in
        the same order on locals, so bit-identical to it (tests/test_consensus.py)."""
        b, axis, dt = self.b, self.axis, self.dt
        comp_none = self.compensation == "none"
        observer = self.compensation == "observer"
        x0, x1, x2 = x[0], x[1], x[2]
        x_top_prev = self._x_top_prev
        step = now - self._now_prev
        if 1.5 * dt <= step < 1e3 * dt:
            dt = step
        if x_top_prev != x_top_prev:
            x_top_prev = x2
        e0 = e1 = e2 = 0.0
        top_prev = 0.0
        nu_sum = 0.0
        nu_change = 0.0
        coupled = False
        deg = b
        base = axis * 3
        xj = self._xj
        raw_prev = self._raw_top_prev
        for slot in slots:
            if not slot.valid:
                continue
            w = slot.weight
            sx = slot.x
            tau = now - slot.stamp
            if comp_none or tau <= 0.0:
                coupled = True
                xj_top = sx[base + 2]
                e0 += w * (x0 - sx[base])
                e1 += w * (x1 - sx[base + 1])
                e2 += w * (x2 - xj_top)
                nuj = slot.nu[axis]
                nu_sum += w * nuj
                hist = raw_prev.get(slot.agent_id)
                if hist is None:
                    hist = raw_prev[slot.agent_id] = [xj_top, nuj]
                top_prev += w * (x_top_prev - hist[0])
                nu_change += w * (nuj - hist[1])
                hist[0] = xj_top
                hist[1] = nuj
            else:
                if observer and slot.v_valid:
                    vb = axis * 5
                    sv = slot.v
                    xj[0], xj[1], xj[2], xj[3], xj[4] = (
                        sv[vb],
                        sv[vb + 1],
                        sv[vb + 2],
                        sv[vb + 3],
                        sv[vb + 4],
                    )
                    length = 5
                else:
                    xj[0], xj[1], xj[2], xj[3] = sx[base], sx[base + 1], sx[base + 2], slot.nu[axis]
                    length = 4
                    coupled = True
                prev = _taylor_at(xj, length, tau - dt if tau > dt else 0.0, 2)
                taylor_in_place(xj, length, tau)
                e0 += w * (x0 - xj[0])
                e1 += w * (x1 - xj[1])
                e2 += w * (x2 - xj[2])
                nu_sum += w * xj[3]
                top_prev += w * (x_top_prev - prev)
                if raw_prev:
                    raw_prev.pop(slot.agent_id, None)
            deg += w
        if b > 0.0:
            ly = leader.y
            ybase = axis * 4
            tau = now - leader.stamp
            if not comp_none and tau > 0.0:
                yl = self._vj
                yl[0], yl[1], yl[2], yl[3] = ly[ybase], ly[ybase + 1], ly[ybase + 2], ly[ybase + 3]
                yl[4] = self.top_rate
                prev = _taylor_at(yl, 5, tau - dt if tau > dt else 0.0, 2)
                taylor_in_place(yl, 5, tau)
                y0, y1, y2, y3 = yl[0], yl[1], yl[2], yl[3]
            else:
                y0, y1, y2, y3 = ly[ybase], ly[ybase + 1], ly[ybase + 2], ly[ybase + 3]
                hist = raw_prev.get(-1)
                if hist is None:
                    hist = raw_prev[-1] = [y2, 0.0]
                prev = hist[0]
                hist[0] = y2
            e0 += b * (x0 - y0)
            e1 += b * (x1 - y1)
            e2 += b * (x2 - y2)
            top_prev += b * (x_top_prev - prev)
            self.y0n = y3
        else:
            self.y0n = 0.0
        e = self.e
        e[0], e[1], e[2] = e0, e1, e2
        self._x_top_prev = x2
        self._now_prev = now
        self.step_dt = dt
        self.e_top_prev = top_prev
        self.nu_change = nu_change
        self.coupled = coupled
        self.nu_sum = nu_sum
        self.deg_now = deg if deg > 0.0 else self.degree
        return e

    def _update_any(
        self, x: Sequence[float], slots: Sequence[NeighbourSlot], leader: LeaderSlot, now: float
    ) -> list[float]:
        """``update`` for any n (the reference ``_update_n3`` must equal)."""
        n, e, b, axis, dt = self.n, self.e, self.b, self.axis, self.dt
        comp = self.compensation
        nm1 = n - 1
        x_top_prev = self._x_top_prev
        # The previous step's instant: a real-time loop that skipped periods ran
        # longer than dt since (lockstep: exactly the step, and dt is kept as is).
        step = now - self._now_prev
        if 1.5 * dt <= step < 1e3 * dt:
            dt = step
        if x_top_prev != x_top_prev:  # first step: no history, no jump
            x_top_prev = x[nm1]
        for k in range(n):
            e[k] = 0.0
        top_prev = 0.0
        nu_sum = 0.0
        nu_change = 0.0
        coupled = False
        deg = b
        base = axis * n
        xj = self._xj
        raw_prev = self._raw_top_prev
        for slot in slots:
            if not slot.valid:
                continue
            w = slot.weight
            sx = slot.x
            tau = now - slot.stamp
            if comp == "none" or tau <= 0.0:
                coupled = True
                for k in range(n):
                    e[k] += w * (x[k] - sx[base + k])
                nuj = slot.nu[axis]
                nu_sum += w * nuj
                xj_top = sx[base + nm1]
                hist = raw_prev.get(slot.agent_id)
                if hist is None:  # first sample of this neighbour: no jump, no change
                    hist = raw_prev[slot.agent_id] = [xj_top, nuj]
                top_prev += w * (x_top_prev - hist[0])
                nu_change += w * (nuj - hist[1])
                hist[0] = xj_top
                hist[1] = nuj
            else:
                vb = axis * (n + 2)
                if comp == "observer" and slot.v_valid:
                    sv = slot.v
                    for k in range(n + 2):
                        xj[k] = sv[vb + k]
                    length = n + 2
                else:
                    for k in range(n):
                        xj[k] = sx[base + k]
                    xj[n] = slot.nu[axis]
                    length = n + 1
                    coupled = True
                # The same samples one step earlier (tau - dt >= 0 here: a sample is
                # never used before its stamp).
                prev = _taylor_at(xj, length, tau - dt if tau > dt else 0.0, nm1)
                taylor_in_place(xj, length, tau)
                for k in range(n):
                    e[k] += w * (x[k] - xj[k])
                nu_sum += w * xj[n]
                top_prev += w * (x_top_prev - prev)
                if raw_prev:
                    raw_prev.pop(slot.agent_id, None)
            deg += w
        if b > 0.0:
            yl = self._vj
            ybase = axis * (n + 1)
            ly = leader.y
            for k in range(n + 1):
                yl[k] = ly[ybase + k]
            yl[n + 1] = self.top_rate
            tau = now - leader.stamp
            if comp != "none" and tau > 0.0:
                prev = _taylor_at(yl, n + 2, tau - dt if tau > dt else 0.0, nm1)
                taylor_in_place(yl, n + 2, tau)
            else:
                hist = raw_prev.get(-1)  # the leader's entry in the raw history
                if hist is None:
                    hist = raw_prev[-1] = [yl[nm1], 0.0]
                prev = hist[0]
                hist[0] = yl[nm1]
            for k in range(n):
                e[k] += b * (x[k] - yl[k])
            top_prev += b * (x_top_prev - prev)
            self.y0n = yl[n]
        else:
            self.y0n = 0.0
        self._x_top_prev = x[nm1]
        self._now_prev = now
        self.step_dt = dt
        self.e_top_prev = top_prev
        self.nu_change = nu_change
        self.coupled = coupled
        self.nu_sum = nu_sum
        self.deg_now = deg if deg > 0.0 else self.degree
        return e

    def leader_estimate(
        self, slots: Sequence[NeighbourSlot], leader: LeaderSlot, now: float, out: list[float]
    ) -> bool:
        """Agent i's estimate v_i of the leader's y0..y0^(n+1) at ``now`` (axis block of ``out``).

        v_i = (sum_j a_ij v_j + b_i y0) / (sum_j a_ij + b_i) over the inputs that
        have one, each predicted to ``now`` by Taylor (v and y0 are smooth). It is
        a Jacobi sweep per step whose iteration matrix is D^-1 A (x) T(tau), with
        T(tau) unit upper triangular, so it contracts like D^-1 A (spectral radius
        < 1 by Lemma 1) whatever the delay, and its fixed point is v_i = y0 for
        every agent. The leader sends y0..y0^(n); y0^(n+1) is estimated by
        differencing successive references (open loop: no feedback through v).
        False if no input had an estimate.
        """
        if self.n == 3:
            return self._leader_estimate_n3(slots, leader, now, out)
        return self._leader_estimate_any(slots, leader, now, out)

    def _leader_estimate_n3(
        self, slots: Sequence[NeighbourSlot], leader: LeaderSlot, now: float, out: list[float]
    ) -> bool:
        """``_leader_estimate_any`` unrolled for n = 3: same operations, same order."""
        vb = self.axis * 5
        a0 = a1 = a2 = a3 = a4 = 0.0
        wsum = 0.0
        vj = self._vj
        for slot in slots:
            if not (slot.valid and slot.v_valid):
                continue
            w = slot.weight
            tau = now - slot.stamp
            if tau > 0.0:
                taylor_copy(slot.v, vb, vj, 0, 5, tau)
                v0, v1, v2, v3, v4 = vj[0], vj[1], vj[2], vj[3], vj[4]
            else:
                sv = slot.v
                v0, v1, v2, v3, v4 = sv[vb], sv[vb + 1], sv[vb + 2], sv[vb + 3], sv[vb + 4]
            a0 += w * v0
            a1 += w * v1
            a2 += w * v2
            a3 += w * v3
            a4 += w * v4
            wsum += w
        b = self.b
        if b > 0.0 and leader.valid:
            ly = leader.y
            lb = self.axis * 4
            top = ly[lb + 3]
            span = leader.stamp - self._rate_stamp
            if not self._rate_valid or span < 0.0:
                self._rate_stamp, self._rate_top, self._rate_valid = leader.stamp, top, True
            elif span >= RATE_SPAN:
                self.top_rate = (top - self._rate_top) / span
                self._rate_stamp, self._rate_top = leader.stamp, top
            v0, v1, v2, v3, v4 = ly[lb], ly[lb + 1], ly[lb + 2], top, self.top_rate
            tau = now - leader.stamp
            if tau > 0.0:
                vj[0], vj[1], vj[2], vj[3], vj[4] = v0, v1, v2, v3, v4
                taylor_in_place(vj, 5, tau)
                v0, v1, v2, v3, v4 = vj[0], vj[1], vj[2], vj[3], vj[4]
            a0 += b * v0
            a1 += b * v1
            a2 += b * v2
            a3 += b * v3
            a4 += b * v4
            wsum += b
        if wsum <= 0.0:
            return False
        out[vb] = a0 / wsum
        out[vb + 1] = a1 / wsum
        out[vb + 2] = a2 / wsum
        out[vb + 3] = a3 / wsum
        out[vb + 4] = a4 / wsum
        return True

    def _leader_estimate_any(
        self, slots: Sequence[NeighbourSlot], leader: LeaderSlot, now: float, out: list[float]
    ) -> bool:
        """``leader_estimate`` for any n (the reference ``_leader_estimate_n3`` must equal)."""
        n, axis = self.n, self.axis
        n2 = n + 2
        vb = axis * n2
        acc = self._acc
        for k in range(n2):
            acc[k] = 0.0
        wsum = 0.0
        vj = self._vj
        for slot in slots:
            if not (slot.valid and slot.v_valid):
                continue
            w = slot.weight
            sv = slot.v
            for k in range(n2):
                vj[k] = sv[vb + k]
            tau = now - slot.stamp
            if tau > 0.0:
                taylor_in_place(vj, n2, tau)
            for k in range(n2):
                acc[k] += w * vj[k]
            wsum += w
        if self.b > 0.0 and leader.valid:
            ly = leader.y
            lb = axis * (n + 1)
            top = ly[lb + n]
            span = leader.stamp - self._rate_stamp
            if not self._rate_valid or span < 0.0:
                self._rate_stamp, self._rate_top, self._rate_valid = leader.stamp, top, True
            elif span >= RATE_SPAN:
                self.top_rate = (top - self._rate_top) / span
                self._rate_stamp, self._rate_top = leader.stamp, top
            for k in range(n + 1):
                vj[k] = ly[lb + k]
            vj[n + 1] = self.top_rate
            tau = now - leader.stamp
            if tau > 0.0:
                taylor_in_place(vj, n2, tau)
            for k in range(n2):
                acc[k] += self.b * vj[k]
            wsum += self.b
        if wsum <= 0.0:
            return False
        for k in range(n2):
            out[vb + k] = acc[k] / wsum
        return True


def _taylor_at(v: list[float], length: int, tau: float, k: int) -> float:
    """Entry k of the Taylor prediction of v over tau, without touching v."""
    # term_m = term_{m-1} * (tau / m) from term_0 = 1.0, so term_1 is exactly tau: the
    # unrolled rows below form the same products in the same order as the loop.
    rows = length - k - 1
    if rows == 2:  # k = n - 1 with the estimate v's n + 2 entries
        return v[k] + v[k + 1] * tau + v[k + 2] * (tau * (tau / 2))
    if rows == 1:  # k = n - 1 with a state's n entries and nu
        return v[k] + v[k + 1] * tau
    acc = v[k]
    term = 1.0
    for m in range(1, length - k):
        term *= tau / m
        acc += v[k + m] * term
    return acc


_tanh = math.tanh

# Steps ahead at which the implicit chi is evaluated (docs/controller.md, "Sampled-data
# form"): its gain on e^(n-1) is at most 1 / (H dt), so the Remark 5 coupling through
# the neighbours' inputs (eigenvalue -0.83 on the paper's graph) stays contracting for
# H > 0.83 / (1 - 0.83) ~ 5. Measured on paper case 1: H = 1, 4, 8, 11, 16 gave 3.3e-5,
# 2.7e-6, 2.9e-7, 6.0e-7, 1.4e-6 at 1 ms and -, 2.7e-2, 2.0e-3, 4.3e-3, 1.0e-2 at 10 ms.
CHI_HORIZON_STEPS = 8
# With output feedback (case 2) x_2 is the high-gain observer's, biased by about
# (gamma_1 / gamma_2) eps y0'' (its steady state on a curved y), so e^(1) of an agent
# that hears the leader is too. The implicit chi predicts e over the stride,
# c_0 = e^(0) + H dt e^(1) + ..., which carries that bias into the e^(0) term, where
# sig(.)^(1/4) amplifies it; the neighbour-coupling chatter the long stride removes
# (~3e-5 at H = 1) is far below the observer's error there. Measured on paper case 2,
# eps = 0.001 / 0.005: H = 1 1.37e-3 / 1.69e-2, 8 1.63e-3 / 1.78e-2 ("paper" 1.40e-3 /
# 1.71e-2).
CHI_HORIZON_STEPS_OUTPUT = 1
# When no neighbour's input entered the step (every neighbour delayed and replaced by its
# leader estimate), there is no coupling for the stride to damp, and a stride only slows
# the rejection of the prediction errors delay and loss put into e. Measured on paper
# case 1 with 5 ms latency + 10 % loss (seed 1), one stride for every step: H = 0, 1, 2,
# 4, 8, 16 gave 2.26e-5, 2.35e-5, 2.44e-5, 2.64e-5, 3.06e-5, 4.04e-5 ("paper" 2.26e-5).
CHI_HORIZON_STEPS_UNCOUPLED = 0
RATE_SPAN = 0.004  # s between the leader samples differenced for y0^(n+1)


def taylor_in_place(v: list[float], length: int, tau: float) -> None:
    """v[k] <- sum_m v[k+m] tau^m / m!  (chain of integrators, top derivative held)."""
    # The terms tau^m / m! do not depend on the row k: formed once, as the loop forms
    # them (term *= tau / m from 1.0), and each row sums in the loop's order, so the
    # unrolled lengths (n + 1 and n + 2 for n = 2, 3) are bit-identical to the loop.
    if length == 5:
        t2 = tau * (tau / 2)
        t3 = t2 * (tau / 3)
        t4 = t3 * (tau / 4)
        v1, v2, v3, v4 = v[1], v[2], v[3], v[4]
        v[0] = v[0] + v1 * tau + v2 * t2 + v3 * t3 + v4 * t4
        v[1] = v1 + v2 * tau + v3 * t2 + v4 * t3
        v[2] = v2 + v3 * tau + v4 * t2
        v[3] = v3 + v4 * tau
        return
    if length == 4:
        t2 = tau * (tau / 2)
        t3 = t2 * (tau / 3)
        v1, v2, v3 = v[1], v[2], v[3]
        v[0] = v[0] + v1 * tau + v2 * t2 + v3 * t3
        v[1] = v1 + v2 * tau + v3 * t2
        v[2] = v2 + v3 * tau
        return
    if length == 3:
        v1, v2 = v[1], v[2]
        v[0] = v[0] + v1 * tau + v2 * (tau * (tau / 2))
        v[1] = v1 + v2 * tau
        return
    _taylor_in_place_loop(v, length, tau)


def _taylor_in_place_loop(v: list[float], length: int, tau: float) -> None:
    """taylor_in_place for any length: the reference the unrolled lengths must equal."""
    for k in range(length - 1):
        acc = v[k]
        term = 1.0
        for m in range(1, length - k):
            term *= tau / m
            acc += v[k + m] * term
        v[k] = acc


def taylor_copy(
    src: Sequence[float], src_at: int, dst: list[float], dst_at: int, length: int, tau: float
) -> None:
    """dst[dst_at + k] <- the Taylor prediction over tau of src[src_at:src_at + length].

    The same arithmetic as copying the block and calling ``taylor_in_place`` on it,
    without the copy.
    """
    if length == 5:
        t2 = tau * (tau / 2)
        t3 = t2 * (tau / 3)
        t4 = t3 * (tau / 4)
        v0, v1, v2, v3, v4 = (
            src[src_at],
            src[src_at + 1],
            src[src_at + 2],
            src[src_at + 3],
            src[src_at + 4],
        )
        dst[dst_at] = v0 + v1 * tau + v2 * t2 + v3 * t3 + v4 * t4
        dst[dst_at + 1] = v1 + v2 * tau + v3 * t2 + v4 * t3
        dst[dst_at + 2] = v2 + v3 * tau + v4 * t2
        dst[dst_at + 3] = v3 + v4 * tau
        dst[dst_at + 4] = v4
        return
    if length == 4:
        t2 = tau * (tau / 2)
        t3 = t2 * (tau / 3)
        v0, v1, v2, v3 = src[src_at], src[src_at + 1], src[src_at + 2], src[src_at + 3]
        dst[dst_at] = v0 + v1 * tau + v2 * t2 + v3 * t3
        dst[dst_at + 1] = v1 + v2 * tau + v3 * t2
        dst[dst_at + 2] = v2 + v3 * tau
        dst[dst_at + 3] = v3
        return
    for k in range(length):
        acc = src[src_at + k]
        term = 1.0
        for m in range(1, length - k):
            term *= tau / m
            acc += src[src_at + k + m] * term
        dst[dst_at + k] = acc


_COMPENSATION = {
    "none": "none",
    "predict": "predict",
    "observer": "observer",
    "default": "observer",
}


def sig(v: float, beta: float) -> float:
    """sgn(v) |v|^beta, continuous at 0 (Lemma 3)."""
    if v > 0.0:
        return v**beta
    if v < 0.0:
        return -((-v) ** beta)
    return 0.0


class _ConsensusLaw:
    """What both laws share: the graph terms of one agent and axis, and its error computer."""

    __slots__ = ("params", "n", "dt", "b", "degree", "errors", "u", "axis", "_alpha")

    def __init__(
        self,
        params: ControllerParams,
        neighbour_weights: Sequence[float],
        b: float,
        dt: float,
        axis: int = 0,
    ) -> None:
        self.params = params
        self.n = params.n
        self.dt = float(dt)
        self.b = float(b)
        self.axis = axis
        self.degree = float(sum(neighbour_weights)) + self.b
        if self.degree <= 0.0:
            raise ValueError("an agent needs at least one neighbour or a leader link (b > 0)")
        self.errors = ConsensusErrors(
            self.n, b, self.degree, axis, _COMPENSATION[params.compensation], dt
        )
        self._alpha = params.alpha
        self.u = 0.0


class BarrierConsensusLaw(_ConsensusLaw):
    """(19)-(25): the distributed finite-time adaptive consensus tracking law, one axis."""

    __slots__ = (
        "gain",
        "u_s",
        "sd_prev",
        "s",
        "chi",
        "_started",
        "_beta",
        "_a",
        "implicit",
        "sigma_next",
        "_dhat_prev",
        "_c",
        "_gam",
        "_gam_dt",
        "chi_iterations",
        "chi_steps",
    )

    def __init__(
        self,
        params: ControllerParams,
        neighbour_weights: Sequence[float],
        b: float,
        dt: float,
        axis: int = 0,
    ) -> None:
        super().__init__(params, neighbour_weights, b, dt, axis)
        # 2 / (a dt): above it the sampled loop u_s[k+1] = u_s[k] - dt K tanh(a s)
        # overshoots zero every step (its linearisation has gain 1 - a dt K < -1).
        self.gain = BarrierAdaptiveGain(
            params.K[0],
            params.omega[0],
            params.p[0],
            params.K0[0],
            k_max=sampled_gain_cap(params.a, dt),
        )
        self._beta = params.beta
        self._a = params.a
        self.implicit = params.discretisation == "implicit"
        # Implicit chi: e at the end of the step, e+ = c + gam w (the chain's exact
        # discretisation with e^(n) = w held), c and gam per step (dt may vary).
        self._c = [0.0] * self.n
        self._gam = [0.0] * self.n
        self._gam_dt = math.nan
        self.chi_iterations = 0
        # The implicit chi's stride in steps (AgentController: CHI_HORIZON_STEPS_OUTPUT
        # with output feedback).
        self.chi_steps = CHI_HORIZON_STEPS
        self.reset()

    def reset(self) -> None:
        self.errors.reset()
        self.gain.reset()
        self.sigma_next = 0.0
        self._dhat_prev = 0.0
        self.u_s = 0.0  # (21): u_s(0) = 0
        self.sd_prev = 0.0
        self.s = 0.0
        self.chi = 0.0
        self.u = 0.0
        self._started = False

    def update(
        self,
        now: float,
        x: Sequence[float],
        f: float,
        g: float,
        d_hat: float,
        s_d: float,
        nu_own: float,
        slots: Sequence[NeighbourSlot],
        leader: LeaderSlot,
    ) -> float:
        errors = self.errors
        e = errors.update(x, nu_own, slots, leader, now)
        if self.implicit:
            # The long stride only where the Remark 5 coupling is (CHI_HORIZON_STEPS).
            steps = self.chi_steps if errors.coupled else CHI_HORIZON_STEPS_UNCOUPLED
            chi = self._chi_implicit(e, errors.step_dt * steps)
        else:
            chi = 0.0
            for ek, ak, bk in zip(e, self._alpha, self._beta, strict=True):  # (20), sig inlined
                if ek > 0.0:
                    chi += ak * ek**bk
                elif ek < 0.0:
                    chi += ak * -((-ek) ** bk)
                else:
                    chi += ak * 0.0
        # (24)-(25): s = (h[k] - h[k-1]) / dt with h = e^(n-1) + int chi + s_d, where
        # e^(n-1)[k-1] is recomputed from this step's samples (ConsensusErrors).
        dt = errors.step_dt  # dt, or the real interval after skipped periods
        started = self._started
        if started:
            s = (e[-1] - errors.e_top_prev) / dt + self.chi + (s_d - self.sd_prev) / dt
            # Remark 5 makes the law use u_j of the previous step, so over the last
            # step every neighbour's true x_j,n' differed from the nu_j the law
            # cancelled by nu_j[k] - nu_j[k-1]: a mismatch this agent *knows*. It is
            # the neighbours' own input chatter, not a disturbance of this agent; left
            # in s it drives u_s into a period-2 limit cycle with |s| ~ 1 >> omega,
            # where the barrier phase never engages (paper case 1: 5e-5 instead of
            # 1.1e-5 worst RMS, and bimodal in the last bits of the initial state).
            s += errors.nu_change
        else:
            s = 0.0
        deg = errors.deg_now
        if self.implicit:
            # s is the mean of s(t) over the last step, when u_s[k-1] was applied, and
            # s = u_s + (D - 1)(d - d_hat) + (what the law cannot cancel), from (19),
            # (24) and s_d' = d_hat - d. Over the next step, with u_s unchanged, s
            # would be s plus the change of d_hat this agent just made: that is z.
            # (21) is then stepped at the end of the step (implicit Euler, Sgn
            # set-valued; BarrierAdaptiveGain.implicit_update), u_s[k] - u_s[k-1] =
            # sigma+ - z = -dt K(sigma+) Sgn(sigma+).
            if started:
                z = s - (deg - 1.0) * (d_hat - self._dhat_prev)
                sigma_next = self.gain.implicit_update(z, dt)
                u_s = self.u_s + (sigma_next - z)
            else:
                sigma_next = 0.0
                u_s = self.u_s
            self._dhat_prev = d_hat
            self.sigma_next = sigma_next
        else:
            k_s = self.gain.update(s, dt) if started else self.gain.gain
            u_s = self.u_s - dt * k_s * _tanh(self._a * s)  # (21), smoothed sgn (note 4)
        self.u_s = u_s
        u = (self.b * errors.y0n + errors.nu_sum - deg * (d_hat + f) - chi + u_s) / (
            deg * g
        )  # (19)
        self.sd_prev = s_d
        self.s = s
        self.chi = chi
        self.u = u
        self._started = True
        return u

    def _chi_implicit(self, e: Sequence[float], dt: float) -> float:
        """chi of (20) where e^(n) = -chi(e) held from now takes e after ``dt``.

        The law calls it with dt = H steps (``CHI_HORIZON_STEPS``); H = 1 is the
        implicit Euler step of e^(n) = -chi(e).

        On the sliding surface (24) the error obeys e^(n) = -chi(e). Held over the
        step, chi(e[k]) is evaluated where the sig(.)^beta of (20) have unbounded
        slope (at e^(k) = 0), so the sampled loop chatters there. Instead chi is
        taken at the state the step ends in, e+ = c + gam w with w = e^(n) held
        (c_k = sum_m e^(k+m) dt^m / m!, gam_k = dt^(n-k) / (n-k)!), and
        w = -chi(e+(w)) is solved: F(w) = w + chi(c + gam w) is strictly increasing
        (gam > 0, sig increasing), so the root is unique, and it lies between 0 and
        -chi(c). This is the consistent (implicit) discretisation of a homogeneous
        finite-time system (Polyakov, Efimov, Brogliato, SIAM J. Control Optim.
        2019): it keeps the origin's finite-time stability step by step.
        Over H > 1 steps it is the same implicit step with a longer stride, which
        bounds the gain from e^(n-1) to chi by 1 / (H dt) instead of 1 / dt.
        Bracketed Newton; returns chi = -w (what the step applies).
        """
        n, c, gam = self.n, self._c, self._gam
        if dt != self._gam_dt:
            for k in range(n):
                gam[k] = dt ** (n - k) / math.factorial(n - k)
            self._gam_dt = dt
        for k in range(n):
            acc = e[n - 1]
            for m in range(n - 1, k, -1):  # Horner in dt: sum_m e^(k+m) dt^m / m!
                acc = e[m - 1] + acc * dt / (m - k)
            c[k] = acc
        alpha, beta = self._alpha, self._beta
        chi0 = 0.0
        for k in range(n):
            ck = c[k]
            if ck > 0.0:
                chi0 += alpha[k] * ck ** beta[k]
            elif ck < 0.0:
                chi0 -= alpha[k] * (-ck) ** beta[k]
        if chi0 == 0.0:
            self.chi_iterations = 0
            return 0.0
        lo, hi = (-chi0, 0.0) if chi0 > 0.0 else (0.0, -chi0)
        w = -chi0 * 0.5
        tol = 1e-13 * (1.0 + abs(chi0))
        it = 0
        while it < 100:
            it += 1
            f = w
            df = 1.0
            for k in range(n):
                v = c[k] + gam[k] * w
                if v > 0.0:
                    pw = v ** beta[k]
                    f += alpha[k] * pw
                    df += alpha[k] * beta[k] * gam[k] * pw / v
                elif v < 0.0:
                    pw = (-v) ** beta[k]
                    f -= alpha[k] * pw
                    df += alpha[k] * beta[k] * gam[k] * pw / -v
                else:
                    df = math.inf
            if f > 0.0:
                hi = w
            elif f < 0.0:
                lo = w
            else:
                break
            step = f / df
            nxt = w - step
            if not lo < nxt < hi:
                nxt = 0.5 * (lo + hi)
            if abs(nxt - w) <= tol or hi - lo <= tol:
                w = nxt
                break
            w = nxt
        self.chi_iterations = it
        return -w


class LinearConsensusLaw(_ConsensusLaw):
    """Baseline (note 11): feedback linearisation with f, g and linear consensus gains alpha."""

    __slots__ = ()

    def reset(self) -> None:
        self.errors.reset()
        self.u = 0.0

    def update(
        self,
        now: float,
        x: Sequence[float],
        f: float,
        g: float,
        d_hat: float,
        s_d: float,
        nu_own: float,
        slots: Sequence[NeighbourSlot],
        leader: LeaderSlot,
    ) -> float:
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
