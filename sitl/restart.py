"""A killed agent and its restart, emulated in one process and deterministically.

What ``swarm run --mode realtime --restart on-failure`` does to agent ``i`` when it
is killed, with the classes the processes use and none of the clocks:

* at ``t_kill`` agent i stops: no state, no command. The plant holds its last
  command for the vehicle failsafe's timeout, then brakes the vehicle to rest
  (``tools.supervise.CmdFailsafe``, as ``PlantProcess`` does);
* its neighbours see its samples age, drop the edge after ``neighbour_timeout``
  (``bus.agent_node``'s staleness policy) and go on with the rest of the graph;
* at ``t_back`` a *fresh* ``AgentNode`` around a fresh ``AgentController`` for i
  (``Scenario.make_agent``: nothing of the killed one survives) starts receiving
  its measurement, the leader's reference and its neighbours' states, and joins.

Real time is emulated by delivering every published state ``state_delay`` steps
after it was sensed (the agents' loops run side by side, so a neighbour's freshest
sample is the one of the previous step: the stamps say so and the delay
compensation runs as in a real-time process) and the leader's reference
``ref_delay`` steps late. ``state_delay = ref_delay = 0`` is lockstep.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bus.agent_node import AgentNode, StalenessPolicy
from bus.codec import Decoder, encode_meas, encode_ref

from .metrics import DIVERGENCE_BOUND, compute_metrics
from .plant import Plant
from .scenario import Scenario


@dataclass
class Outage:
    """Agent ``agent`` is dead for ``t_kill <= t < t_back`` (``t_back`` inf: never back)."""

    agent: int
    t_kill: float
    t_back: float
    cmd_timeout: float = 0.1  # the plant's vehicle failsafe (tools.supervise)


@dataclass
class RestartResult:
    metrics: dict[str, Any]
    t: np.ndarray
    err: np.ndarray  # (T, N) |y_i - y0| per agent, true outputs (norm over axes)
    x: np.ndarray  # (T, N, m*n) true states
    u: np.ndarray  # (T, N, m) applied inputs
    nodes: dict[int, AgentNode] = field(default_factory=dict)
    probes: dict[str, list[float]] = field(default_factory=dict)

    def settle_time(self, agent_index: int, bound: float, after: float) -> float:
        """First t >= ``after`` from which agent's error stays <= ``bound`` (inf: never)."""
        e = self.err[:, agent_index]
        above = np.nonzero((e > bound) & (self.t >= after))[0]
        if above.size == 0:
            return after
        last = above[-1]
        return float(self.t[last + 1]) if last + 1 < len(self.t) else math.inf


def run_with_restart(
    sc: Scenario,
    outage: Outage,
    *,
    state_delay: int = 1,
    ref_delay: int = 0,
    rejoin: bool = True,
    make_node: Callable[[Scenario, int], AgentNode] | None = None,
    probe: Callable[[AgentNode, float], dict[str, float]] | None = None,
) -> RestartResult:
    """Run ``sc`` with ``outage``; ``make_node`` builds every node (default: as the processes).

    ``rejoin``: the fresh agent starts with the rejoin trajectory (``AgentController.reset``).
    """
    policy_table = sc.staleness

    def default_node(s: Scenario, i: int) -> AgentNode:
        offset = s.agent_spec(i).extra.get("offset")
        return AgentNode(s.make_agent(i), None, StalenessPolicy(policy_table), offset)

    build = make_node or default_node
    ids = sc.agent_ids
    n, m, dt, steps = sc.n, sc.m, sc.dt, sc.steps
    N = len(ids)
    nodes: dict[int, AgentNode | None] = {i: build(sc, i) for i in ids}
    plant = Plant([sc.models[i] for i in ids], [sc.agent_spec(i).x0 for i in ids])
    leader = sc.leader()
    from tools.supervise import CmdFailsafe  # the plant process's own failsafe

    failsafe = CmdFailsafe(
        [sc.models[i] for i in ids],
        [list(sc.controller_params(i).alpha) for i in ids],
        n,
        m,
        dt,
        timeout_s=outage.cmd_timeout,
    )
    listeners = {i: [j for j in ids if i in sc.neighbours(j)] for i in ids}
    decoder = Decoder(n, m)
    ref = [0.0] * (m * (n + 1))
    u = [[0.0] * m for _ in ids]
    last_cmd = [-1] * N
    in_flight: list[list[tuple[int, int, bytes]]] = [[] for _ in range(state_delay)]
    refs: list[bytes] = []
    rec_x, rec_y0, rec_u = [], [], []
    probes: dict[str, list[float]] = {}
    k_kill = math.ceil(outage.t_kill / dt - 1e-9)
    k_back = math.ceil(outage.t_back / dt - 1e-9) if math.isfinite(outage.t_back) else steps + 1
    diverged = False
    for k in range(steps):
        t = k * dt
        if k == k_kill:
            nodes[outage.agent] = None
        if k == k_back:
            fresh = nodes[outage.agent] = build(sc, outage.agent)  # clean state
            # What a process joining a running swarm does (tools.processes.AgentProcess).
            fresh.controller.reset(rejoin=rejoin)
        leader.derivatives(t, ref)
        rec_y0.append(list(ref))
        rec_x.append([v for x in plant.x for v in x])
        refs.append(encode_ref(k + 1, t, k, ref))
        if len(refs) > ref_delay + 1:
            refs.pop(0)
        ref_payload = refs[0]
        # States sensed state_delay steps ago arrive now (real time: the last period's).
        arriving: list[tuple[int, int, bytes]] = []
        if state_delay:
            arriving = in_flight.pop(0)
            in_flight.append([])
        for q, i in enumerate(ids):
            node = nodes[i]
            if node is None:
                continue
            if node.hears_leader:
                node.receive_ref(ref_payload, t)
            node.receive_meas(encode_meas(i, k + 1, t, k, plant.x[q]), t)
        for sender, receiver, payload in arriving:
            node = nodes[receiver]
            if node is not None:
                node.receive_state(sender, payload, t)
        for i in ids:
            node = nodes[i]
            if node is None:
                continue
            payload = node.sense(t, k)
            for j in listeners[i]:
                if state_delay:
                    in_flight[-1].append((i, j, payload))
                elif nodes[j] is not None:
                    nodes[j].receive_state(i, payload, t)
        for q, i in enumerate(ids):
            node = nodes[i]
            if node is None:
                continue
            fields = decoder.parse_cmd(node.act(t, k), i)
            u[q][:] = [0.0] * m if fields is None else fields[3]
            last_cmd[q] = k
        failsafe.apply(k, last_cmd, plant.x, u)
        rec_u.append([v for uq in u for v in uq])
        if probe is not None and nodes[outage.agent] is not None:
            for key, value in probe(nodes[outage.agent], t).items():
                probes.setdefault(key, []).append(value)
            probes.setdefault("t", []).append(t)
        try:
            plant.step(t, u, dt)
        except (OverflowError, ValueError, ZeroDivisionError):
            diverged = True
        if diverged or not all(
            math.isfinite(v) and abs(v) < DIVERGENCE_BOUND for x in plant.x for v in x
        ):
            diverged = True
            break
    done = len(rec_u)
    if not diverged:
        rec_y0.append(list(leader.derivatives(steps * dt, ref)))
        rec_x.append([v for x in plant.x for v in x])
        rec_u.append(rec_u[-1])
    rows = len(rec_x)
    t_arr = np.arange(rows) * dt
    x_arr = np.array(rec_x, dtype=float).reshape(rows, N, m * n)
    y0_arr = np.array(rec_y0, dtype=float)
    u_arr = np.array(rec_u, dtype=float).reshape(len(rec_u), N, m)
    y = x_arr[:, :, ::n]
    y0 = y0_arr[:, :: n + 1]
    err = np.sqrt(np.sum((y - y0[:, None, :]) ** 2, axis=-1))
    metrics = compute_metrics(
        scenario=sc.name,
        mode="restart-emulation",
        ids=ids,
        t=t_arr,
        y=y,
        y0=y0,
        u=u_arr[:rows],
        edges=sc.edges,
        b=sc.b,
        window=sc.rms_window,
        steps=done,
        diverged=diverged,
        extra={"failsafe_steps": failsafe.steps, "outage": outage.__dict__},
    )
    live = {i: nd for i, nd in nodes.items() if nd is not None}
    return RestartResult(metrics, t_arr, err, x_arr, u_arr, live, probes)
