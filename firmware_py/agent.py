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
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

from .consensus import BarrierConsensusLaw, LinearConsensusLaw, taylor_in_place
from .disturbance_observer import DisturbanceObserver
from .high_gain_observer import CascadedHighGainObserver, PlainHighGainObserver
from .model import Model
from .params import ControllerParams, ObserverParams
from .signals import LeaderSlot, NeighbourSlot

MEASUREMENTS = ("full", "output")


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
    ) -> None:
        if measurement not in MEASUREMENTS:
            raise ValueError(f"measurement must be one of {MEASUREMENTS}, got {measurement!r}")
        if measurement == "output" and observer is None:
            raise ValueError('measurement = "output" needs observer parameters (gamma, M, eps)')
        if not dt > 0:
            raise ValueError(f"dt must be > 0, got {dt}")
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
        k2, w2, p2, k02 = params.K[1], params.omega[1], params.p[1], params.K0[1]
        self.dobs = [DisturbanceObserver(k2, w2, p2, k02, params.a, sd0[a]) for a in range(m)]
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
        self._vtmp = [0.0] * (n + 2)
        self.numeric_faults = 0
        self.steps = 0
        self._fresh = True  # re-initialise observers at the next sense()
        self._faulted = False
        self._holding = False
        self.holds = 0
        self._t_act = math.inf  # when act()/hold() last integrated (27)

    def reset(self) -> None:
        """Clean state (e.g. after a restart): observers re-initialised, gains reset."""
        for law in self.laws:
            law.reset()
        for a in range(self.m):
            self.u[a] = 0.0
        self.v_valid = False
        self._fresh = True

    def sense(self, t: float) -> None:
        """Measurement -> observers -> ``state`` and ``nu`` (step phase 1)."""
        n, m, meas = self.n, self.m, self.meas
        self._faulted = False
        for v in meas:
            if not math.isfinite(v):
                self._fault()
                return
        output = self.measurement == "output"
        # A real-time loop that skipped periods: (27) was integrated over one dt at the
        # last act, but the plant ran for the whole interval (lockstep: exactly dt).
        gap = t - self._t_act - self.dt
        if gap >= 0.5 * self.dt and self.barrier and not self._fresh:
            for a in range(m):
                self.dobs[a].propagate(self._f[a], self._g[a], self.u[a], gap)
        for a in range(m):
            base = a * n
            xa = self._xa[a]
            if output:
                xh = self.observers[a].update(meas[base]) if not self._fresh else None
                if xh is None:
                    self.observers[a].reset(meas[base])
                    xh = self.observers[a].x_hat
                for k in range(n):
                    xa[k] = xh[k]
                xa[0] = meas[base]  # y and x_n are measured (note 8)
                xa[n - 1] = meas[base + n - 1]
            else:
                for k in range(n):
                    xa[k] = meas[base + k]
            dob = self.dobs[a]
            if self._fresh:
                dob.reset(xa[n - 1])
            d_hat = dob.update(xa[n - 1], self.dt) if self.barrier else 0.0
            f = self.model.f(xa)
            g = self.model.g(xa)
            if g == 0.0 or not (math.isfinite(f) and math.isfinite(g) and math.isfinite(d_hat)):
                self._fault()  # (1) needs g != 0: u is undefined here
                return
            self._f[a], self._g[a], self.d_hat[a] = f, g, d_hat
            self.nu[a] = f + g * self.u[a] + d_hat
            for k in range(n):
                self.state[base + k] = xa[k]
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
        dt = self.dt
        for a in range(self.m):
            dob = self.dobs[a]
            u = self.laws[a].update(
                t,
                self._xa[a],
                self._f[a],
                self._g[a],
                self.d_hat[a],
                dob.s_d,
                self.nu[a],
                slots,
                leader,
            )
            if not math.isfinite(u):
                self._fault()
                return self.u
            self.u[a] = u
            if self.barrier:
                dob.propagate(self._f[a], self._g[a], u, dt)
        self._t_act = t
        self._update_leader_estimate(t, slots, leader)
        self.steps += 1
        return self.u

    def _update_leader_estimate(
        self, t: float, slots: Sequence[NeighbourSlot], leader: LeaderSlot
    ) -> None:
        ok = True
        for a in range(self.m):
            ok = self.laws[a].errors.leader_estimate(slots, leader, t, self.v) and ok
        if ok:
            self.v_stamp = t
            self.v_valid = True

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
        buf = self._vtmp
        for a in range(self.m):
            base = a * n2
            for k in range(n2):
                buf[k] = self.v[base + k]
            if tau > 0.0:
                taylor_in_place(buf, n2, tau)
            for k in range(n2):
                out[base + k] = buf[k]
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
