"""The in-process simulator: plant, leader and every agent in one process, in lockstep.

It runs the agents through exactly the path the Zenoh processes use
(``bus.agent_node.AgentNode``: msgpack codec, fault channels, neighbour and
leader tables), with an in-memory hand-over instead of Zenoh. One step k:

  1. the leader publishes y0(t_k) and its derivatives; the plant publishes each
     agent's measurement x_i(t_k);
  2. phase 1: every agent senses and publishes its state (t_k, x_hat_i, nu_i);
     the states go through the fault channels into the neighbour tables;
  3. phase 2: every agent acts on its table (a neighbour's nu_j holds u_j of step
     k-1: Remark 5) and publishes its command;
  4. the plant integrates every agent from t_k to t_{k+1} with RK4, input held.
"""

from __future__ import annotations

import math
import os
import time
from array import array
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bus.agent_node import AgentNode
from bus.agent_step import NOTHING, AgentStep
from bus.codec import Decoder, encode_meas, encode_ref
from bus.faults import PLANT_ID, FaultPlan

from .failsafe import scenario_failsafe
from .metrics import DIVERGENCE_BOUND, MetricsStream, compute_metrics
from .plant import Plant
from .scenario import Scenario
from .tracefile import FIELDS, TraceWriter, load_chunks


@dataclass
class Trace:
    """Everything a report needs, sampled at t_k = k dt for k = 0..steps."""

    ids: list[int]
    t: np.ndarray
    x: np.ndarray  # (T, N, m*n) true states
    x_hat: np.ndarray  # (T, N, m*n) what each agent published
    y0: np.ndarray  # (T, m*(n+1)) leader reference and derivatives
    u: np.ndarray  # (T, N, m) input applied over [t_k, t_k+1)
    d: np.ndarray  # (T, N, m) true lumped disturbance
    d_hat: np.ndarray  # (T, N, m) disturbance estimate
    n: int = 1
    m: int = 1
    steps_done: int = 0

    def outputs(self) -> tuple[np.ndarray, np.ndarray]:
        """True outputs y (T, N, m) and leader y0 (T, m)."""
        y = self.x[:, :, :: self.n]
        y0 = self.y0[:, :: self.n + 1]
        return y, y0

    def save(self, path: str) -> None:
        np.savez_compressed(
            path,
            ids=np.array(self.ids),
            t=self.t,
            x=self.x,
            x_hat=self.x_hat,
            y0=self.y0,
            u=self.u,
            d=self.d,
            d_hat=self.d_hat,
            n=self.n,
            m=self.m,
            steps_done=self.steps_done,
        )

    @classmethod
    def load(cls, path: str) -> Trace:
        """A ``trace.npz``, or a streamed chunk folder (``sitl.tracefile``; a run that died
        leaves one, readable up to its last chunk)."""
        if os.path.isdir(path):
            c = load_chunks(path)
            return cls(**{k: c[k] for k in (*FIELDS, "ids", "t", "n", "m", "steps_done")})
        z = np.load(path)
        return cls(
            ids=[int(i) for i in z["ids"]],
            t=z["t"],
            x=z["x"],
            x_hat=z["x_hat"],
            y0=z["y0"],
            u=z["u"],
            d=z["d"],
            d_hat=z["d_hat"],
            n=int(z["n"]),
            m=int(z["m"]),
            steps_done=int(z["steps_done"]),
        )


def trace_metrics(
    sc: Scenario, trace: Trace, mode: str, diverged: bool, extra: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """``sitl.metrics.compute_metrics`` of a trace (in-process or the plant process's),
    formation offsets removed: the one "metrics from a trace"."""
    y, y0 = trace.outputs()
    if any(a.extra.get("offset") for a in sc.agents):
        off = np.array([sc.agent_spec(i).extra.get("offset") or [0.0] * sc.m for i in trace.ids])
        y = y - off[None, :, :]
    return compute_metrics(
        scenario=sc.name,
        mode=mode,
        ids=trace.ids,
        t=trace.t,
        y=y,
        y0=y0,
        u=trace.u,
        edges=sc.edges,
        b=sc.b,
        window=sc.rms_window,
        steps=trace.steps_done,
        diverged=diverged,
        extra=extra,
    )


def metrics_stream(sc: Scenario, ids: Sequence[int]) -> MetricsStream:
    """``trace_metrics`` fed chunk by chunk (``sitl.tracefile.TraceWriter``): same numbers."""
    off = None
    if any(a.extra.get("offset") for a in sc.agents):
        off = np.array([sc.agent_spec(i).extra.get("offset") or [0.0] * sc.m for i in ids])
    return MetricsStream(ids, sc.n, sc.m, sc.edges, sc.b, sc.rms_window, off)


@dataclass
class SimResult:
    metrics: dict[str, Any]
    trace: Trace | None  # None when it streamed to a folder
    nodes: dict[int, AgentNode] = field(default_factory=dict)
    wall_s: float = 0.0


@dataclass(frozen=True)
class Outage:
    """Agent ``agent`` is dead for ``t_kill <= t < t_back`` (``t_back`` inf: never back).

    What ``swarm run --mode realtime --restart on-failure`` does to a killed agent, in
    simulated time: it stops (no state, no command; the plant holds its last command for
    the vehicle failsafe's timeout, then brakes the vehicle: ``sitl.failsafe``), and at
    ``t_back`` a fresh node from the scenario (nothing of the killed one survives) joins
    as a restarted process does (``AgentController.reset``: the rejoin trajectory)."""

    agent: int
    t_kill: float
    t_back: float = math.inf

    @classmethod
    def parse(cls, text: str) -> Outage:
        """``"3:2.0:3.1"`` (agent 3 dead from 2.0 s until 3.1 s) or ``"3:2.0"`` (never back)."""
        parts = text.split(":")
        try:
            if len(parts) not in (2, 3):
                raise ValueError
            agent, t_kill = int(parts[0]), float(parts[1])
            t_back = float(parts[2]) if len(parts) == 3 else math.inf
        except ValueError:
            raise ValueError(f"--outage {text!r}: give AGENT:T_KILL[:T_BACK] (seconds)") from None
        if not (math.isfinite(t_kill) and t_kill >= 0 and t_back > t_kill):
            raise ValueError(f"--outage {text!r}: needs 0 <= T_KILL < T_BACK")
        return cls(agent, t_kill, t_back)


class InProcessSimulator:
    """Plant, leader and every agent in one process (see the module docstring).

    ``faults`` act on the bus's links and, with ``plant`` tables, on the plant's: a
    measurement the channel has not released is not there when the agent senses; a
    command it has not released leaves the plant on the last one (then the vehicle
    failsafe). ``outages`` kill agents and bring fresh ones back (``Outage``);
    ``rejoin`` False restarts them without the rejoin trajectory.
    """

    def __init__(
        self,
        scenario: Scenario,
        faults: FaultPlan | None = None,
        outages: Sequence[Outage] = (),
        rejoin: bool = True,
    ) -> None:
        self.sc = sc = scenario
        self.faults = faults if faults is not None else FaultPlan.from_config(sc.faults, 0)
        self.ids = sc.agent_ids
        for outage in outages:
            sc.agent_spec(outage.agent)  # a clear error for an unknown id
        self.outages = list(outages)
        self.rejoin = rejoin
        self.nodes = {i: sc.make_node(i, self.faults) for i in self.ids}
        self.plant = Plant(
            [sc.models[i] for i in self.ids], [sc.agent_spec(i).x0 for i in self.ids]
        )
        self.leader = sc.leader()
        self.cmd_decoder = Decoder(sc.n, sc.m)
        self.neighbours = {i: list(sc.neighbours(i)) for i in self.ids}
        self.listeners = {i: [j for j in self.ids if i in self.neighbours[j]] for i in self.ids}
        self.cmd_channels = [self.faults.plant_link(i, PLANT_ID) for i in self.ids]
        self.failsafe = scenario_failsafe(sc)
        self.now = 0.0
        self.u_applied = [[0.0] * sc.m for _ in self.ids]
        self.last_cmd_step = [-1] * len(self.ids)
        self.steps: list[AgentStep | None] = []

    def _agent_step(self, q: int) -> AgentStep:
        """Agent ``q``'s step, its state handed to its listeners and its cmd to the plant."""
        i, node = self.ids[q], self.nodes[self.ids[q]]
        listeners = [(self.ids.index(j), j) for j in self.listeners[i]]
        nodes = self.nodes

        def publish_state(payload: bytes) -> None:
            for qj, j in listeners:
                if self.steps[qj] is not None:  # a killed agent hears nothing
                    nodes[j].receive_state(i, payload, self.now)

        channel = self.cmd_channels[q]

        def publish_cmd(payload: bytes) -> None:
            if channel.passthrough:
                self._take_cmd(q, payload)
            else:
                channel.submit(self.now, payload)

        return AgentStep(node, publish_state, publish_cmd, self.sc.dt, self.sc.state_every)

    def _take_cmd(self, q: int, payload: bytes) -> None:
        fields = self.cmd_decoder.parse_cmd(payload, self.ids[q])
        # A rejected (e.g. non-finite) command never reaches the plant; the agent's step
        # publishes zeros for a u that would not validate.
        self.u_applied[q][:] = self._zero_u if fields is None else fields[3]
        self.last_cmd_step[q] = fields[2] if fields is not None else self.last_cmd_step[q]

    def _outage_events(self) -> dict[int, list[tuple[str, int]]]:
        dt, events = self.sc.dt, {}
        for o in self.outages:
            events.setdefault(math.ceil(o.t_kill / dt - 1e-9), []).append(("kill", o.agent))
            if math.isfinite(o.t_back):
                events.setdefault(math.ceil(o.t_back / dt - 1e-9), []).append(("back", o.agent))
        return events

    def run(
        self,
        progress: Callable[[int, int], None] | None = None,
        trace_dir: str | None = None,
        chunk_steps: int | None = None,
    ) -> SimResult:
        """Run the scenario. The trace streams in chunks of ``chunk_steps`` rows (default 1 s)
        to ``trace_dir`` (``sitl.tracefile``; the result's ``trace`` is then None) or, without
        one, into memory; the metrics are computed from the stream either way."""
        sc, ids, nodes, plant = self.sc, self.ids, self.nodes, self.plant
        n, m, dt, steps = sc.n, sc.m, sc.dt, sc.steps
        N = len(ids)
        chunk = chunk_steps or max(1, round(1.0 / dt))
        stream = metrics_stream(sc, ids)
        writer = TraceWriter(trace_dir, ids, n, m, dt, steps + 1, chunk, metrics=stream)
        ref = [0.0] * (m * (n + 1))
        u_applied = self.u_applied
        self._zero_u = [0.0] * m
        self.steps = agents = [self._agent_step(q) for q in range(N)]
        cmd_channels = [None if ch.passthrough else ch for ch in self.cmd_channels]
        faulty_cmds = any(ch is not None for ch in cmd_channels)
        events = self._outage_events()
        failsafe = self.failsafe if (faulty_cmds or events) else None
        hidden = [math.nan] * (m * n)
        # Rows are appended to flat C arrays and moved to the trace writer one chunk at a
        # time: numpy item assignment per step costs more than the step itself, and lists of
        # lists would keep ~2 kB of float objects alive per step (more memory, slower runs).
        recs = {name: array("d") for name in FIELDS}
        rec_x, rec_xh, rec_y0, rec_u, rec_d, rec_dh = (recs[name] for name in FIELDS)
        widths = {name: int(np.prod(shape)) for name, shape in writer.shapes.items()}

        def move() -> None:
            """The recorded rows into the writer's chunk buffer (rows from ``writer.k0``)."""
            for name, rec in recs.items():
                rows = len(rec) // widths[name]
                if rows:  # (the buffer's view must be gone before the array is cleared)
                    shape = (rows, *writer.shapes[name])
                    writer.buf[name][:rows] = np.frombuffer(rec, dtype=float).reshape(shape)
                del rec[:]

        diverged = False
        # isfinite(v) and |v| < bound, in C: bound.__gt__(nan) is False.
        below_bound = float(DIVERGENCE_BOUND).__gt__
        row_x = [v for x in plant.x for v in x]
        wall0 = time.perf_counter()
        report_every = max(1, steps // 100)
        done = 0
        for k in range(steps):
            t = self.now = k * dt
            for what, i in events.get(k, ()):
                q = ids.index(i)
                if what == "kill":
                    agents[q] = None
                    node = nodes[i]  # what was on the wire to it is gone with it
                    for ch in (*node.channels.values(), node.leader_channel, node.meas_channel):
                        ch.pop_due(math.inf)
                else:  # a fresh node: nothing of the killed one survives
                    nodes[i] = sc.make_node(i, self.faults)
                    nodes[i].controller.reset(rejoin=self.rejoin)
                    agents[q] = self._agent_step(q)
            self.leader.derivatives(t, ref)
            rec_y0.extend(ref)
            rec_x.extend(row_x)
            ref_payload = encode_ref(k + 1, t, k, ref)
            for q, agent in enumerate(agents):
                if agent is None:
                    continue
                node = agent.node
                if node.hears_leader:  # b_i = 0: the reference is not this agent's input
                    node.receive_ref(ref_payload, t)
                node.receive_meas(encode_meas(ids[q], k + 1, t, k, plant.x[q]), t)
            # Phase 1: every agent publishes before any agent acts.
            sensed = [NOTHING if agent is None else agent.sense(k, t) for agent in agents]
            # Phase 2.
            for q, agent in enumerate(agents):
                if sensed[q] >= 0:
                    agent.act(k, t)
            if faulty_cmds:
                for q, ch in enumerate(cmd_channels):
                    if ch is not None:
                        for payload in ch.pop_due(t):
                            self._take_cmd(q, payload)
            if failsafe is not None:
                failsafe.apply(k, self.last_cmd_step, plant.x, u_applied)
            for q, agent in enumerate(agents):
                if agent is None:
                    rec_xh.extend(hidden)
                    rec_dh.extend(hidden[:m])
                else:
                    c = agent.node.controller
                    rec_xh.extend(c.state)
                    rec_dh.extend(c.d_hat)
                rec_u.extend(u_applied[q])
            try:
                plant.step(t, u_applied, dt)
            except (OverflowError, ValueError, ZeroDivisionError):
                diverged = True
            for d in plant.d_last:
                rec_d.extend(d)
            done = k + 1
            if diverged:
                break
            row_x = [v for x in plant.x for v in x]  # also the next step's record
            if not all(map(below_bound, map(abs, row_x))):
                diverged = True
                break
            if writer.full(k):
                move()
                writer.flush()
            if progress is not None and k % report_every == 0:
                progress(k, steps)
        if not diverged:
            t = steps * dt
            rec_y0.extend(self.leader.derivatives(t, ref))
            rec_x.extend([v for x in plant.x for v in x])
        rows_x = len(rec_x) // widths["x"]
        move()
        writer.close(writer.k0 + rows_x - 1, done)
        tr: Trace | None = None
        if trace_dir is None:
            tr = Trace(
                ids=list(ids),
                n=n,
                m=m,
                steps_done=done,
                t=np.arange(steps + 1) * dt,
                **writer.arrays(),
            )
        wall = time.perf_counter() - wall0
        metrics = stream.result(
            scenario=sc.name,
            mode="inproc",
            steps=done,
            diverged=diverged,
            extra={
                "dt": dt,
                "wall_s": wall,
                "realtime_factor": (done * dt) / wall if wall > 0 else None,
                "per_agent": {str(i): nodes[i].counters() for i in ids},
                "rejected_messages": [nodes[i].rejected_total() for i in ids],
                "faults": self.faults.counters() if self.faults else {},
            },
        )
        return SimResult(metrics=metrics, trace=tr, nodes=nodes, wall_s=wall)
