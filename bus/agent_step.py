"""The agent step: what one agent does in one period, with the transport injected.

Every host runs an agent through this one class: the in-process simulator
(``sitl.simulator``), the lockstep and real-time agent processes
(``tools.processes.AgentProcess``), the vehicle agent (``tools.vehicles``) and the
bench's loop worker (``tools.bench_workers``). A host hands it the items that arrived
(``take``) and the step; the step publishes through the two callables it was given
(``publish_state``, ``publish_cmd``: a Zenoh publisher's ``put``, an in-memory hand-over,
a MAVLink adapter). One period, in order:

1. **dispatch** (``take``): each ``(kind, sender, payload)`` into the node (fault channel
   -> neighbour / leader table, or the measurement);
2. **sense** (``sense``): what the fault channels release by now into the tables; then
   the measurement policy: no measurement yet -> nothing this step; none fresher than
   ``staleness.measurement_timeout`` -> the last output, then zero, and no state (the
   node's measurement-loss policy); a measurement of a later step (a real-time loop
   woken after the plant's next period) -> the step is realigned to the measurement's;
   then firmware phase 1, and the state is published on every ``state_every``-th step
   (``bus.state_every``);
3. **act** (``act``): the fault channels again (lockstep: the neighbours' states of this
   step came in since), the staleness policy and firmware phase 2, and **the one check**
   of ``u`` before it leaves: a command that would not validate at the plant is replaced
   by zeros (counted ``cmd_invalid_zeroed``), so the plant never has to tell an agent's
   invalid command from injected garbage.

``step`` is sense and act in a row (real time, the bench). Lockstep and the in-process
simulator call ``sense`` and ``act`` separately: every agent senses (and publishes)
before any agent acts, as the paper's step does.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable

from .agent_node import AgentNode
from .codec import MAX_ABS, Decoder, encode_cmd
from .messages import SeqCounter

NOTHING = -1  # sense: no measurement yet; nothing published, no act
HELD = -2  # sense: the measurement is lost; the held (or zero) command is out, no act
END = -3  # sense: realigned past the run's last step (``end``); nothing done
STEP_COUNTERS = ("cmd_invalid_zeroed", "steps_without_meas", "meas_late_steps", "meas_ahead_steps")


class AgentStep:
    """One agent's period around its ``AgentNode``; publishes through the callables given."""

    def __init__(
        self,
        node: AgentNode,
        publish_state: Callable[[bytes], object],
        publish_cmd: Callable[[bytes], object],
        dt: float,
        state_every: int = 1,
        counters: dict[str, int] | None = None,
        end: int | None = None,
    ) -> None:
        if isinstance(state_every, bool) or not isinstance(state_every, int) or state_every < 1:
            raise ValueError(f"state_every must be an int >= 1, got {state_every!r}")
        self.node = node
        self.publish_state = publish_state
        self.publish_cmd = publish_cmd
        self.dt = dt
        self.state_every = state_every
        self.end = end  # the run's step count: a realignment to it or past it is END
        self.counters = counters if counters is not None else {}
        for key in STEP_COUNTERS:
            self.counters.setdefault(key, 0)
        self._cmd_check = Decoder(node.n, node.m)
        self._fallback_seq = SeqCounter()
        self._zero_u = [0.0] * node.m
        self.state_step = -1  # the step of the last state published
        self.last_state = b""
        self.last_cmd = b""

    def take(self, items: Iterable[tuple[str, int, bytes]], t: float) -> None:
        """Dispatch: every arrived item into the node, received at ``t``."""
        node = self.node
        for kind, sender, payload in items:
            node.receive(kind, sender, payload, t)

    def publishes_state(self, k: int) -> bool:
        """Whether step ``k`` puts the agent's state on the wire (``bus.state_every``)."""
        return k % self.state_every == 0

    def sense(self, k: int, t: float) -> int:
        """Phase 1 at step ``k`` (time ``t``): the step sensed (>= 0, realigned to a later
        measurement's), or ``NOTHING`` / ``HELD`` / ``END`` (then no ``act`` this step)."""
        node, c = self.node, self.counters
        node.deliver(t)
        if node.meas_step < 0:
            c["steps_without_meas"] += 1  # nothing to sense yet: publish nothing
            return NOTHING
        if not node.measurement_fresh(t):
            # No state from old data; the cmd holds the last output, then zero.
            self._publish_cmd(node.act_without_measurement(t, k), t, k)
            return HELD
        if node.meas_step < k:
            c["meas_late_steps"] += 1  # the plant's meas of step k was not in: older one
        elif node.meas_step > k:
            # Woken after the plant's next period: sensed at the loop's t, a meas of
            # k + 1 would put the observer one period behind the plant (s_d off by
            # x_n' dt, the size of omega: a jump of d_hat). Take the step of the
            # meas instead, as a loop that had skipped the period would.
            c["meas_ahead_steps"] += node.meas_step - k
            k = node.meas_step
            if self.end is not None and k >= self.end:
                return END
            t = k * self.dt
        state = node.sense(t, k)
        if k % self.state_every == 0:
            self.last_state = state
            self.state_step = k
            self.publish_state(state)
        return k

    def act(self, k: int, t: float) -> bytes:
        """Phase 2 at step ``k``: the law on what the tables hold by ``t``; the checked
        command is published and returned."""
        node = self.node
        node.deliver(t)
        return self._publish_cmd(node.act(t, k), t, k)

    def step(self, k: int, t: float, items: Iterable[tuple[str, int, bytes]] = ()) -> int:
        """Dispatch, sense and act in a row: the step acted at, or ``NOTHING`` / ``HELD`` /
        ``END``."""
        self.take(items, t)
        sensed = self.sense(k, t)
        if sensed >= 0:
            self.act(sensed, sensed * self.dt if sensed != k else t)
        return sensed

    def _publish_cmd(self, cmd: bytes, t: float, k: int) -> bytes:
        # ``cmd`` encodes the controller's u with our own id, seq, t and k, so only u can
        # fail the plant's checks: a finite 2-norm <= MAX_ABS bounds every element (and is
        # inf/nan if any is). That costs ~0.3 us instead of re-parsing the cmd (~8 us of the
        # 1 ms step); anything else takes the plant's full check, and fails to zeros.
        if not math.hypot(*self.node.controller.u) <= MAX_ABS and (
            self._cmd_check.parse_cmd(cmd, self.node.id) is None
        ):
            self.counters["cmd_invalid_zeroed"] += 1
            cmd = encode_cmd(self.node.id, self._fallback_seq.next(), t, k, self._zero_u)
        self.last_cmd = cmd
        self.publish_cmd(cmd)
        return cmd
