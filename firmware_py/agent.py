"""One agent's controller: observers + consensus law for each of its m axes.

The step is split the way the data flows (DESIGN.md, "Data flow of one step"):

    sense(t)                    measurement -> observers -> published state and nu
    act(t, slots, leader) -> u  neighbour table + leader reference -> consensus law

Like PX4's PositionControl this is a plain class: the runtime writes the
measurement into ``meas``, calls the two methods, and reads ``state``, ``nu``
and ``u``. No I/O, no clock, no allocation per step.

A non-finite value anywhere in a step (a bad measurement, a gain at its limit)
is caught at the step boundary: the step outputs ``u_safe``, the fault is
counted, and the controller re-initialises from the next good measurement, so a
NaN never reaches the plant.

Rejoin (``reset()``: a restarted agent, or one whose measurement came back after
"lost"): the vehicle is wherever the outage left it, far from the consensus
trajectory, and the paper's law from a large error is slow (on the sliding
surface its finite-time dynamics e^(n) = -chi(e) take ~7 s from errors of a few
units on paper case 1). So the first act after a reset measures the agent's
consensus error e_0 and tracks the consensus trajectory plus an offset o(t) that
starts at e_0 / D and reaches zero with its first n derivatives after
``rejoin_s`` (a polynomial of degree 2n). The law sees zero error from its first
step; the offset is removed from the state it uses and publishes, as a formation
offset is, and its n-th derivative enters the law with f.
``docs/controller.md``, "Restart and rejoin".
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

from .barrier_gain import sampled_gain_cap
from .consensus import (
    CHI_HORIZON_STEPS_OUTPUT,
    BarrierConsensusLaw,
    LinearConsensusLaw,
    taylor_copy,
)
from .disturbance_observer import DisturbanceObserver
from .high_gain_observer import CascadedHighGainObserver, PlainHighGainObserver
from .model import Model
from .params import ControllerParams, ObserverParams
from .signals import LeaderSlot, NeighbourSlot

_isfinite = math.isfinite
MEASUREMENTS = ("full", "output")
REJOIN_S = 2.0  # s for a reset agent's offset to the consensus trajectory to reach zero


class AgentController:
    """The firmware of agent ``agent_id``: construct once, then sense/act every step."""

    def __init__(
        self,
        agent_id: int,
        model: Model,
        params: ControllerParams,
        neighbours: Mapping[int, float],
        b: float,
        dt: float,
        measurement: str = "full",
        observer: ObserverParams | None = None,
        s_d0: float | Sequence[float] = 0.0,
        u_safe: float = 0.0,
        rejoin_s: float = REJOIN_S,
    ) -> None:
        if measurement not in MEASUREMENTS:
            raise ValueError(f"measurement must be one of {MEASUREMENTS}, got {measurement!r}")
        if measurement == "output" and observer is None:
            raise ValueError('measurement = "output" needs observer parameters (gamma, M, eps)')
        if not dt > 0:
            raise ValueError(f"dt must be > 0, got {dt}")
        if not (rejoin_s >= 0 and math.isfinite(rejoin_s)):
            raise ValueError(f"rejoin_s must be a finite number >= 0 (0: off), got {rejoin_s}")
        n = model.n
        m = int(getattr(model, "m", 1))
        if params.n != n:
            raise ValueError(f"controller parameters are for n = {params.n}, model has n = {n}")
        self.agent_id = int(agent_id)
        self.model = model
        self.params = params
        self.n, self.m, self.dt = n, m, float(dt)
        self.b = float(b)
        self.neighbour_ids = tuple(int(j) for j in neighbours)
        self.neighbour_weights = tuple(float(w) for w in neighbours.values())
        self.measurement = measurement
        self.u_safe = float(u_safe)
        self.barrier = params.law == "barrier"
        sd0 = list(s_d0) if isinstance(s_d0, Sequence) else [float(s_d0)] * m
        if len(sd0) != m:
            raise ValueError(f"s_d0 must have {m} entries (one per axis), got {len(sd0)}")
        self._sd0 = sd0

        law_cls = BarrierConsensusLaw if self.barrier else LinearConsensusLaw
        self.laws = [law_cls(params, self.neighbour_weights, b, dt, axis=a) for a in range(m)]
        if self.barrier and measurement == "output" and n > 2:
            for law in self.laws:  # x_2.. are estimated: the short stride (consensus.py)
                law.chi_steps = CHI_HORIZON_STEPS_OUTPUT
        k2, w2, p2, k02 = params.K[1], params.omega[1], params.p[1], params.K0[1]
        k_max = sampled_gain_cap(params.a, dt)  # as the law's gain (BarrierConsensusLaw)
        self.dobs = [
            DisturbanceObserver(
                k2, w2, p2, k02, params.a, sd0[a], k_max, params.discretisation == "implicit"
            )
            for a in range(m)
        ]
        self.observers: list[CascadedHighGainObserver | PlainHighGainObserver] = []
        if measurement == "output":
            for _ in range(m):
                if self.barrier:
                    obs = CascadedHighGainObserver(n, observer.gamma, observer.M, observer.eps, dt)
                else:
                    obs = PlainHighGainObserver(n, observer.gamma, observer.eps, dt)
                self.observers.append(obs)

        # Buffers the runtime reads and writes; allocated once.
        self.meas = [0.0] * (n * m)  # written by the runtime before sense()
        self.state = [0.0] * (n * m)  # published: the state estimate
        self.nu = [0.0] * m  # published: f + g u(prev) + d_hat per axis (note 7)
        self.u = [0.0] * m  # the output of act()
        self.d_hat = [0.0] * m
        self._xa = [[0.0] * n for _ in range(m)]  # per-axis view of the estimate
        self._f = [0.0] * m
        self._g = [1.0] * m
        # Leader estimate v: y0..y0^(n+1) per axis, published with the state (docs/delay.md).
        self.v = [0.0] * ((n + 2) * m)
        self.v_stamp = -math.inf
        self.v_valid = False
        self.numeric_faults = 0
        self.steps = 0
        self._fresh = True  # re-initialise observers at the next sense()
        self._faulted = False
        self._holding = False
        self.holds = 0
        self._t_act = math.inf  # when act()/hold() last integrated (27)
        # Rejoin offset o(t) per axis: p(s) = sum_i coef[i] s^i, s = (t - t0) / rejoin_s.
        self.rejoin_s = float(rejoin_s)
        self.rejoins = 0
        self._rejoin_armed = False
        self._rejoin_t0 = math.nan
        self._rejoin_end = -math.inf
        self._rejoin_coef = [[0.0] * (2 * n + 1) for _ in range(m)]
        self._rejoin_q = [0.0] * n
        self._offset = [[0.0] * (n + 1) for _ in range(m)]  # o, o', ..., o^(n)
        self._x_law = [[0.0] * n for _ in range(m)]
        # (1 - s)^(n+1), and the series of its inverse: C(n + j, j).
        self._one_minus_s = [math.comb(n + 1, i) * (-1.0) ** i for i in range(n + 2)]
        self._inv_series = [float(math.comb(n + j, j)) for j in range(n)]
        self._fact = [float(math.factorial(k)) for k in range(2 * n + 2)]

    def reset(self, rejoin: bool = True) -> None:
        """Clean state (e.g. after a restart): observers re-initialised, gains reset.

        ``rejoin``: the first act() starts the rejoin trajectory (module docstring).
        """
        for law in self.laws:
            law.reset()
        for a in range(self.m):
            self.u[a] = 0.0
        self.v_valid = False
        self._fresh = True
        self._rejoin_armed = rejoin and self.rejoin_s > 0.0
        self._rejoin_end = -math.inf

    @property
    def rejoining(self) -> bool:
        """Armed, or still tracking the consensus trajectory plus the decaying offset."""
        return self._rejoin_armed or self._t_act < self._rejoin_end

    def sense(self, t: float) -> None:
        """Measurement -> observers -> ``state`` and ``nu`` (step phase 1)."""
        n, m, meas = self.n, self.m, self.meas
        self._faulted = False
        if not all(map(_isfinite, meas)):
            self._fault()
            return
        output = self.measurement == "output"
        fresh, barrier, dt = self._fresh, self.barrier, self.dt
        u_prev, f_out, g_out, d_out = self.u, self._f, self._g, self.d_hat
        # A real-time loop that skipped periods: (27) was integrated over one dt at the
        # last act, but the plant ran for the whole interval (lockstep: exactly dt).
        gap = t - self._t_act - dt
        if gap >= 0.5 * dt and barrier and not fresh:
            for a in range(m):
                self.dobs[a].propagate(f_out[a], g_out[a], u_prev[a], gap)
        model_f, model_g = self.model.f, self.model.g
        state, nu = self.state, self.nu
        for a in range(m):
            base = a * n
            top = base + n
            xa = self._xa[a]
            if output:
                obs = self.observers[a]
                xh = obs.update(meas[base]) if not fresh else None
                if xh is None:
                    obs.reset(meas[base])
                    xh = obs.x_hat
                xa[:] = xh
                xa[0] = meas[base]  # y and x_n are measured (note 8)
                xa[n - 1] = meas[top - 1]
            elif m == 1:
                xa[:] = meas
            else:
                for k in range(n):
                    xa[k] = meas[base + k]
            dob = self.dobs[a]
            x_n = xa[n - 1]
            if fresh:
                dob.reset(x_n)
            d_hat = dob.update(x_n, dt) if barrier else 0.0
            f = model_f(xa)
            g = model_g(xa)
            if g == 0.0 or not (_isfinite(f) and _isfinite(g) and _isfinite(d_hat)):
                self._fault()  # (1) needs g != 0: u is undefined here
                return
            f_out[a], g_out[a], d_out[a] = f, g, d_hat
            nu[a] = f + g * u_prev[a] + d_hat
            state[base:top] = xa
        if t < self._rejoin_end:
            # Publish the state the law uses (as with a formation offset), so that no
            # neighbour is pulled towards where the outage left this vehicle.
            for a in range(m):
                o = self._rejoin_offset(a, t)
                base = a * n
                for k in range(n):
                    self.state[base + k] -= o[k]
                self.nu[a] -= o[n]
        self._fresh = False

    def act(self, t: float, slots: Sequence[NeighbourSlot], leader: LeaderSlot) -> list[float]:
        """Neighbour slots + leader reference -> ``u`` (step phase 2)."""
        if self._faulted:
            return self.u
        if self._holding:
            # The law's integrators (u_s, int chi, h) describe the time before the
            # hold; resume from a clean law, keeping the disturbance estimate.
            for law in self.laws:
                law.reset()
            self._holding = False
        if self._rejoin_armed:
            self._start_rejoin(t, slots, leader)
        shifted = t < self._rejoin_end
        dt, barrier, u_out = self.dt, self.barrier, self.u
        f_in, g_in, d_in, nu_in = self._f, self._g, self.d_hat, self.nu
        for a in range(self.m):
            dob = self.dobs[a]
            x_law, f_law = self._xa[a], f_in[a]
            if shifted:
                # The law tracks consensus + o(t): it sees x - o, and o^(n) is a known input.
                o = self._rejoin_offset(a, t)
                x_law = self._x_law[a]
                for k in range(self.n):
                    x_law[k] = self._xa[a][k] - o[k]
                f_law -= o[self.n]
            u = self.laws[a].update(
                t, x_law, f_law, g_in[a], d_in[a], dob.s_d, nu_in[a], slots, leader
            )
            if not _isfinite(u):
                self._fault()
                return u_out
            u_out[a] = u
            if barrier:
                dob.propagate(f_in[a], g_in[a], u, dt)
        self._t_act = t
        ok = True
        v = self.v
        for law in self.laws:
            ok = law.errors.leader_estimate(slots, leader, t, v) and ok
        if ok:
            self.v_stamp = t
            self.v_valid = True
        self.steps += 1
        return u_out

    def _start_rejoin(self, t: float, slots: Sequence[NeighbourSlot], leader: LeaderSlot) -> None:
        """o(t0) = e(t0) / D per axis, and the polynomial that takes it to zero at t0 + T.

        p(s) = (1 - s)^(n+1) q(s) with deg q = n - 1 has p^(k)(1) = 0 for k = 0..n, so u
        is continuous when the offset ends; q matches p^(k)(0) = o^(k)(t0) T^k for k < n:
        q = [sum_k p^(k)(0) s^k / k!] (1 - s)^-(n+1), truncated to degree n - 1.
        """
        n, big_t, fact, inv = self.n, self.rejoin_s, self._fact, self._inv_series
        q, bino = self._rejoin_q, self._one_minus_s
        for a in range(self.m):
            errors = self.laws[a].errors
            e = errors.update(self._xa[a], self.nu[a], slots, leader, t)
            deg = errors.deg_now
            for j in range(n):
                acc = 0.0
                for k in range(j + 1):
                    acc += (e[k] / deg) * big_t**k / fact[k] * inv[j - k]
                q[j] = acc
            coef = self._rejoin_coef[a]
            for i in range(2 * n + 1):
                acc = 0.0
                for j in range(n):
                    if 0 <= i - j <= n + 1:
                        acc += q[j] * bino[i - j]
                coef[i] = acc
            errors.reset()  # the law starts from this step's samples, without history
        self._rejoin_t0 = t
        self._rejoin_end = t + big_t
        self._rejoin_armed = False
        self.rejoins += 1

    def _rejoin_offset(self, a: int, t: float) -> list[float]:
        """o, o', ..., o^(n) of axis ``a`` at ``t`` (the offset buffer, rewritten)."""
        n, coef, fact = self.n, self._rejoin_coef[a], self._fact
        out = self._offset[a]
        s = (t - self._rejoin_t0) / self.rejoin_s
        inv_t = 1.0 / self.rejoin_s
        scale = 1.0
        for k in range(n + 1):
            acc = 0.0
            power = 1.0
            for i in range(k, 2 * n + 1):
                acc += coef[i] * fact[i] / fact[i - k] * power
                power *= s
            out[k] = acc * scale
            scale *= inv_t
        return out

    def rate_applied(self, axis: int) -> float:
        """x_n' over the current step as the disturbance observer integrates it (27).

        f + g u + d_hat with this step's u: what a prediction of the next measurement
        must use to stay consistent with the observer (``nu`` holds the previous u).
        """
        return self._f[axis] + self._g[axis] * self.u[axis] + self.d_hat[axis]

    def leader_estimate_at(self, t: float, out: list[float], max_age: float = 0.1) -> bool:
        """The leader estimate predicted to ``t`` (for publishing with the state).

        False when the estimate is older than ``max_age`` (the agent held, cut off
        from every input): a Taylor prediction over seconds is garbage, and a
        neighbour would track it after the link heals.
        """
        if not self.v_valid:
            return False
        n2 = self.n + 2
        tau = t - self.v_stamp
        if tau > max_age:
            return False
        v = self.v
        if tau > 0.0:
            for base in range(0, self.m * n2, n2):
                taylor_copy(v, base, out, base, n2, tau)
        else:
            out[: self.m * n2] = v
        return True

    def hold(self, t: float) -> list[float]:
        """The safe output when the consensus input is stale (leader or all neighbours lost).

        Brakes every derivative above position to zero with the law's own gains,
        u = (-f - d_hat - sum_{k>=2} alpha_k x_k) / g, i.e. the agent comes to rest
        where it is instead of chasing a stale reference. The disturbance observer
        keeps running so the estimate is current when the input comes back.
        """
        if self._faulted:
            return self.u
        n, alpha, dt = self.n, self.params.alpha, self.dt
        for a in range(self.m):
            xa = self._xa[a]
            brake = 0.0
            for k in range(1, n):
                brake += alpha[k] * xa[k]
            u = (-self._f[a] - self.d_hat[a] - brake) / self._g[a]
            if not math.isfinite(u):
                self._fault()
                return self.u
            self.u[a] = u
            if self.barrier:
                self.dobs[a].propagate(self._f[a], self._g[a], u, dt)
        self._t_act = t
        if not self._holding:
            self.holds += 1
        self._holding = True
        self.steps += 1
        return self.u

    def apply_limited(self, u_applied: Sequence[float]) -> None:
        """The plant was given ``u_applied`` instead of ``act``'s output (an actuator limit).

        The disturbance observer (27) integrated the law's u over the step; re-integrated
        with what was applied, it does not read the limit as a disturbance and wind up
        d_hat (and with it u) while the limit acts. ``nu`` of the next step reports the
        applied input too. Allocation-free; a no-op where nothing was limited.
        """
        if self._faulted:
            return
        dt, g = self.dt, self._g
        for a in range(self.m):
            du = u_applied[a] - self.u[a]
            if du == 0.0 or not _isfinite(du):
                continue
            if self.barrier:
                self.dobs[a].phi += dt * g[a] * du
            self.u[a] = u_applied[a]

    @property
    def holding(self) -> bool:
        return self._holding

    def _fault(self) -> None:
        self.numeric_faults += 1
        self._faulted = True
        for a in range(self.m):
            self.u[a] = self.u_safe
        for law in self.laws:
            law.reset()
        self._fresh = True
