"""One agent's runtime around the firmware: bus in, firmware step, bus out.

The same object runs in the in-process simulator, in the Zenoh agent process and
on a vehicle's companion computer, so the step is the same everywhere:

    receive_*()        bytes from the bus -> fault channel -> neighbour / leader table
    deliver(now)       what the fault channels release by ``now`` -> the tables
    receive_meas()     the plant's (or the vehicle's) measurement -> controller.meas
    sense(t, k)        firmware phase 1 -> the ``agent/i/state`` payload
    act(t, k)          staleness policy -> firmware phase 2 -> the ``plant/i/cmd`` payload

Staleness policy (``[staleness]`` in a scenario; every sample carries its stamp):

* a neighbour whose sample is older than ``neighbour_timeout`` is *lost*. With
  ``policy = "drop"`` (default) the edge is dropped from the law (the degree
  D_i shrinks with it) while the agent still has another live neighbour or the
  leader; ``"predict"`` keeps using its last sample, extrapolated by the delay
  compensation at most ``predict_horizon`` seconds; ``"hold"`` holds the agent.
  An agent left with no live neighbour and no leader holds.
* the leader's reference older than ``leader_timeout`` makes an agent with
  b_i > 0 hold (``AgentController.hold``: brake to rest) rather than chase it.
* every transition is logged once and counted (``lost_events``,
  ``hold_steps``), and visible in the health message and ``metrics.json``.
An agent cannot see the whole graph, so "stays connected to the leader" is
checked locally: it drops an edge only while it keeps some other input.

Measurement loss: with no measurement newer than ``measurement_timeout`` the agent
does not run the law on old data; it holds its last output for ``measurement_hold``
seconds, then outputs zero (SITL; a vehicle's runtime asks the autopilot for a hold
when ``meas_status`` is "lost"). Each transition is logged once and counted
(``meas_hold_steps``, ``meas_zero_steps``, ``meas_lost_events``). Measurements back
within the hold: the law resumes; back after "lost": the controller restarts clean
(observers re-initialised, gains reset).

Message checks on top of the codec's and the tables' (``CheckedDecoder``): a sequence
number ahead of the wall clock (``SeqCounter`` counts from it) is "future_seq", and
with ``set_stamp_window`` (realtime) a stamp further than the window from the
receiver's clock is "stamp_window"; both counted with the other rejection reasons.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Mapping, Sequence
from typing import Any

from firmware_py.agent import AgentController
from firmware_py.consensus import taylor_in_place
from firmware_py.signals import NeighbourSlot

from .codec import Decoder, encode_cmd, encode_state
from .faults import PLANT_ID, FaultPlan, LinkChannel
from .messages import LEADER_ID, SeqCounter
from .neighbours import LeaderTable, NeighbourTable

log = logging.getLogger("swarm.agent")

POLICIES = ("drop", "predict", "hold")
STALENESS_KEYS = {
    "neighbour_timeout",
    "leader_timeout",
    "policy",
    "predict_horizon",
    "measurement_timeout",
    "measurement_hold",
}


class StalenessPolicy:
    def __init__(self, table: Mapping[str, Any] | None = None) -> None:
        table = dict(table or {})
        unknown = sorted(set(table) - STALENESS_KEYS)
        if unknown:
            raise ValueError(
                f"staleness: unknown key(s) {unknown}; known: {sorted(STALENESS_KEYS)}"
            )
        self.neighbour_timeout = _positive(
            "staleness.neighbour_timeout", table.get("neighbour_timeout", 0.25)
        )
        self.leader_timeout = _positive(
            "staleness.leader_timeout", table.get("leader_timeout", 0.5)
        )
        self.predict_horizon = _positive(
            "staleness.predict_horizon", table.get("predict_horizon", 0.05)
        )
        self.measurement_timeout = _positive(
            "staleness.measurement_timeout", table.get("measurement_timeout", 0.1)
        )
        self.measurement_hold = _positive(
            "staleness.measurement_hold", table.get("measurement_hold", 0.5)
        )
        self.policy = table.get("policy", "drop")
        if self.policy not in POLICIES:
            raise ValueError(f"staleness.policy must be one of {POLICIES}, got {self.policy!r}")


# SeqCounter starts at the wall clock in us and counts one per message (far below 1 MHz), so
# an honest seq is never ahead of the receiver's wall clock by more than the clocks' offset.
SEQ_HORIZON_US = 60_000_000
CHECK_REASONS = ("future_seq", "stamp_window")
MEAS_STATUSES = ("ok", "holding", "lost")


class CheckedDecoder(Decoder):
    """A ``Decoder`` that also rejects seqs from the future and (optionally) stamps off-clock.

    ``rejected`` may be shared with a table (``NeighbourTable.rejected``), so every
    reason is counted in one place. ``now`` is the receiver's swarm time, set by the
    caller before a message is offered; ``stamp_window`` None disables the stamp check
    (lockstep: time is simulated and every step is checked by its number).
    """

    __slots__ = ("now", "stamp_window")

    def __init__(self, n: int, m: int = 1, rejected: dict[str, int] | None = None) -> None:
        super().__init__(n, m)
        if rejected is not None:
            rejected.update({k: rejected.get(k, 0) for k in self.rejected})
            self.rejected = rejected
        for reason in CHECK_REASONS:
            self.rejected.setdefault(reason, 0)
        self.now = 0.0
        self.stamp_window: float | None = None

    def _checked(self, fields: Any) -> Any:
        if fields is None:
            return None
        if fields[0] > _time_ns() // 1000 + SEQ_HORIZON_US:
            self.rejected["future_seq"] += 1
            return None
        window = self.stamp_window
        if window is not None and abs(fields[1] - self.now) > window:
            self.rejected["stamp_window"] += 1
            return None
        return fields

    # The parent's methods by name, not super(): these run for every message.
    def parse_state_v(self, payload: bytes, key_sender: int) -> Any:
        fields = _parse_state_v(self, payload, key_sender)
        if fields is None or (
            self.stamp_window is None and fields[0] <= _time_ns() // 1000 + SEQ_HORIZON_US
        ):
            return fields  # the common case of _checked, without its call
        return self._checked(fields)

    def parse_ref(self, payload: bytes, key_sender: int = LEADER_ID) -> Any:
        return self._checked(_parse_ref(self, payload, key_sender))

    def parse_meas(self, payload: bytes, key_sender: int) -> Any:
        return self._checked(_parse_meas(self, payload, key_sender))


_time_ns = time.time_ns
_parse_state_v = Decoder.parse_state_v
_parse_ref = Decoder.parse_ref
_parse_meas = Decoder.parse_meas


def _positive(name: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not v > 0 or not math.isfinite(v):
        raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
    return float(v)


class AgentNode:
    """Bus-facing wrapper of one ``AgentController``; allocation-light, never raises on input."""

    def __init__(
        self,
        controller: AgentController,
        faults: FaultPlan | None = None,
        staleness: StalenessPolicy | None = None,
        offset: Sequence[float] | None = None,
    ) -> None:
        c = controller
        self.controller = c
        self.id = c.agent_id
        self.n, self.m = c.n, c.m
        neighbours = dict(zip(c.neighbour_ids, c.neighbour_weights, strict=True))
        self.table = NeighbourTable(neighbours, c.n, c.m)
        self.leader = LeaderTable(c.n, c.m)
        self.hears_leader = c.b > 0.0
        plan = faults if faults is not None else FaultPlan()
        self.channels: dict[int, LinkChannel] = {j: plan.link(j, self.id) for j in neighbours}
        self.leader_channel = plan.link(LEADER_ID, self.id)
        # The plant's measurement of this agent: a fault channel only if a plant table asks.
        self.meas_channel = plan.plant_link(PLANT_ID, self.id)
        self.policy = staleness or StalenessPolicy()
        self.offset = [float(v) for v in offset] if offset is not None else [0.0] * c.m
        if len(self.offset) != c.m:
            raise ValueError(f"agent {self.id}: offset needs {c.m} values, got {len(self.offset)}")
        self.meas_decoder = CheckedDecoder(c.n, c.m)
        self.table.decoder = CheckedDecoder(c.n, c.m, self.table.rejected)
        self.leader.decoder = CheckedDecoder(c.n, c.m, self.leader.rejected)
        self._checks = (self.meas_decoder, self.table.decoder, self.leader.decoder)
        self.meas_status = "ok"
        self.meas_hold_steps = 0
        self.meas_zero_steps = 0
        self.meas_lost_events = 0
        self.meas_stamp = -math.inf
        self.meas_step = -1
        self._active: list[NeighbourSlot] = []
        self._meas_raw = [0.0] * (c.n * c.m)
        self._meas_buf = [0.0] * (c.n + 1)
        self._meas_valid = False
        self.meas_predicted = 0
        self._v = [0.0] * ((c.n + 2) * c.m)
        self._lost = {j: False for j in neighbours}
        self._leader_lost = False
        # Seqs start at the wall clock (us), so a restarted agent is heard again.
        self._seq_state = SeqCounter()
        self._seq_cmd = SeqCounter()
        self.lost_events = 0
        self.hold_steps = 0
        self.dropped_edges_steps = 0
        self.meas_stale = 0

    # -- bus in ---------------------------------------------------------------------------
    def set_stamp_window(self, window: float | None) -> None:
        """Realtime: reject inputs stamped more than ``window`` s from ``now`` (None: off)."""
        if window is not None and not (window > 0 and math.isfinite(window)):
            raise ValueError(f"stamp window must be a finite number > 0, got {window!r}")
        for decoder in self._checks:
            decoder.stamp_window = window

    def receive_state(self, sender: int, payload: bytes, now: float) -> None:
        ch = self.channels.get(sender)
        if ch is None:
            self.table.offer(payload, sender, now)  # counted as not_neighbour
        elif ch.passthrough:
            self.table.decoder.now = now
            self.table.offer(payload, sender, now)
        else:
            ch.submit(now, payload)

    def receive_ref(self, payload: bytes, now: float) -> None:
        if self.leader_channel.passthrough:
            self.leader.decoder.now = now
            self.leader.offer(payload, now)
        else:
            self.leader_channel.submit(now, payload)

    def receive(self, kind: str, sender: int, payload: bytes, now: float) -> None:
        """One inbox item ``(kind, sender, payload)``: "state", "meas" or "ref"."""
        if kind == "state":
            self.receive_state(sender, payload, now)
        elif kind == "meas":
            self.receive_meas(payload, now)
        else:
            self.receive_ref(payload, now)

    def deliver(self, now: float) -> None:
        """Move what the fault channels release by ``now`` into the tables."""
        self.table.decoder.now = self.leader.decoder.now = now
        for j, ch in self.channels.items():
            if ch.passthrough:
                continue
            for payload in ch.pop_due(now):
                self.table.offer(payload, j, now)
        ch = self.leader_channel
        if not ch.passthrough:
            for payload in ch.pop_due(now):
                self.leader.offer(payload, now)
        ch = self.meas_channel
        if not ch.passthrough:
            for payload in ch.pop_due(now):
                self._take_meas(payload, now)

    def receive_meas(self, payload: bytes, now: float) -> bool:
        """The plant's measurement of this agent -> controller.meas (formation offset removed).

        True if it was taken (or, with faults on the plant link, handed to its channel)."""
        ch = self.meas_channel
        if not ch.passthrough:
            ch.submit(now, payload)
            return True
        return self._take_meas(payload, now)

    def _take_meas(self, payload: bytes, now: float) -> bool:
        self.meas_decoder.now = now
        fields = self.meas_decoder.parse_meas(payload, self.id)
        if fields is None:
            return False
        _seq, stamp, step, x = fields
        if step <= self.meas_step and stamp <= self.meas_stamp:
            self.meas_stale += 1
            return False
        self.set_measurement(x, stamp, step)
        return True

    def set_measurement(self, x: Sequence[float], stamp: float, step: int) -> None:
        """Direct measurement input (MAVLink adapter, tests): position minus formation offset."""
        meas, n = self.controller.meas, self.n
        for k in range(len(meas)):
            meas[k] = x[k]
        for a in range(self.m):
            meas[a * n] -= self.offset[a]
        raw = self._meas_raw
        for k in range(len(meas)):
            raw[k] = meas[k]
        self._meas_valid = True
        self.meas_stamp = stamp
        self.meas_step = step

    def _predict_measurement(self, t: float) -> None:
        """A step without a new measurement (late in real time): the last one, predicted.

        Along the chain of integrators with x_n' = f + g u + d_hat as the disturbance
        observer integrated it over the step (``rate_applied``), so s_d = phi - x_n does
        not move. A stale sample would freeze x while phi runs on, and the jump in s_d
        when the sample comes kicks u by orders of magnitude; predicting with ``nu``
        (which holds the previous u) moved s_d by g (u - u_prev) dt instead, enough to
        push the observer's barrier gain to its cap: d_hat, then u, spiked by ~10-50.
        """
        c, n = self.controller, self.n
        tau = t - self.meas_stamp
        if tau > self.policy.measurement_timeout:
            return  # lost, not late: the measurement-loss policy takes over
        buf, raw, meas = self._meas_buf, self._meas_raw, c.meas
        for a in range(self.m):
            base = a * n
            for k in range(n):
                buf[k] = raw[base + k]
            buf[n] = c.rate_applied(a)
            taylor_in_place(buf, n + 1, tau)
            for k in range(n):
                meas[base + k] = buf[k]
        self.meas_predicted += 1

    # -- measurement loss -----------------------------------------------------------------
    def measurement_fresh(self, t: float) -> bool:
        """A measurement at most ``measurement_timeout`` old; back after "lost": a clean restart."""
        fresh = self.meas_step >= 0 and t - self.meas_stamp <= self.policy.measurement_timeout
        if fresh and self.meas_status != "ok":
            if self.meas_status == "lost":
                # After the zero output the observers and integrators describe another
                # time: start over. A gap inside the hold just resumes.
                self.controller.reset()
            log.warning(
                "agent %d: measurement back at t = %.3f s%s",
                self.id,
                t,
                ": controller re-initialised" if self.meas_status == "lost" else "",
            )
            self.meas_status = "ok"
        return fresh

    def act_without_measurement(self, t: float, step: int) -> bytes:
        """No fresh measurement: the last output for ``measurement_hold`` s, then zero."""
        pol, u = self.policy, self.controller.u
        age = t - self.meas_stamp
        if self.meas_status == "ok":
            self.meas_lost_events += 1
        if age <= pol.measurement_timeout + pol.measurement_hold:
            if self.meas_status != "holding":
                log.warning(
                    "agent %d: no measurement for %.3f s (timeout %.3f s): holding the last "
                    "output for %.3f s",
                    self.id,
                    age,
                    pol.measurement_timeout,
                    pol.measurement_hold,
                )
                self.meas_status = "holding"
            self.meas_hold_steps += 1
        else:
            if self.meas_status != "lost":
                log.warning(
                    "agent %d: no measurement for %.3f s: measurement lost, output zero",
                    self.id,
                    age,
                )
                self.meas_status = "lost"
            for a in range(self.m):
                u[a] = 0.0
            self.meas_zero_steps += 1
        return encode_cmd(self.id, self._seq_cmd.next(), t, step, u)

    # -- firmware -------------------------------------------------------------------------
    def sense(self, t: float, step: int) -> bytes:
        c = self.controller
        if self.meas_stamp < t and self._meas_valid:
            self._predict_measurement(t)
        c.sense(t)
        v = self._v if c.leader_estimate_at(t, self._v) else None
        return encode_state(self.id, self._seq_state.next(), t, step, c.state, c.nu, v)

    def act(self, t: float, step: int) -> bytes:
        u = self.step_law(t)
        return encode_cmd(self.id, self._seq_cmd.next(), t, step, u)

    def step_law(self, t: float) -> list[float]:
        """Apply the staleness policy and run phase 2; returns the controller's u buffer.

        Holds both tables' locks for the step, so Zenoh callbacks never write a
        slot while the law reads it (uncontended: ~0.1 us each).
        """
        with self.table.lock, self.leader.lock:
            return self._step_law(t)

    def _step_law(self, t: float) -> list[float]:
        c, pol = self.controller, self.policy
        active = self._active
        active.clear()
        any_lost = False
        for slot in self.table.slots:
            if not slot.valid:
                continue
            age = t - slot.stamp
            lost = age > pol.neighbour_timeout
            if lost != self._lost[slot.agent_id]:
                self._lost[slot.agent_id] = lost
                if lost:
                    self.lost_events += 1
                    log.warning(
                        "agent %d: neighbour %d lost (sample %.3f s old, timeout %.3f s), "
                        "policy %s",
                        self.id,
                        slot.agent_id,
                        age,
                        pol.neighbour_timeout,
                        pol.policy,
                    )
                else:
                    log.info("agent %d: neighbour %d back", self.id, slot.agent_id)
            if lost:
                any_lost = True
                if pol.policy == "predict" and age <= pol.neighbour_timeout + pol.predict_horizon:
                    active.append(slot)
                continue
            active.append(slot)
        leader_ok = True
        if self.hears_leader:
            lslot = self.leader.slot
            leader_ok = lslot.valid and (t - lslot.stamp) <= pol.leader_timeout
            if lslot.valid and leader_ok == self._leader_lost:
                self._leader_lost = not leader_ok
                if not leader_ok:
                    self.lost_events += 1
                    log.warning(
                        "agent %d: leader reference lost (%.3f s old, timeout %.3f s): holding",
                        self.id,
                        t - lslot.stamp,
                        pol.leader_timeout,
                    )
                else:
                    log.info("agent %d: leader reference back", self.id)
        if any_lost:
            self.dropped_edges_steps += 1
        hold = (
            (self.hears_leader and not leader_ok)
            or (not self.hears_leader and not active)
            or (any_lost and pol.policy == "hold")
        )
        if hold:
            self.hold_steps += 1
            return c.hold(t)
        return c.act(t, active, self.leader.slot)

    # -- visibility -----------------------------------------------------------------------
    def counters(self) -> dict[str, int | float]:
        rejected = {f"rejected_{k}": v for k, v in self.table.rejected.items() if v}
        for k, v in self.leader.rejected.items():
            if v:
                rejected[f"rejected_leader_{k}"] = v
        for k, v in self.meas_decoder.rejected.items():
            if v:
                rejected[f"rejected_meas_{k}"] = v
        if self.meas_stale:
            rejected["rejected_meas_stale"] = self.meas_stale
        return {
            "rejected_messages": self.rejected_total(),
            "numeric_faults": self.controller.numeric_faults,
            "lost_events": self.lost_events,
            "hold_steps": self.hold_steps,
            "meas_predicted_steps": self.meas_predicted,
            "meas_lost_events": self.meas_lost_events,
            "meas_hold_steps": self.meas_hold_steps,
            "meas_zero_steps": self.meas_zero_steps,
            "dropped_edge_steps": self.dropped_edges_steps,
            **rejected,
        }

    def rejected_total(self) -> int:
        return (
            sum(self.table.rejected.values())
            + sum(self.leader.rejected.values())
            + sum(self.meas_decoder.rejected.values())
            + self.meas_stale
        )
