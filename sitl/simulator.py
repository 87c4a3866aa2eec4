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

import time
from array import array
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bus.agent_node import AgentNode, StalenessPolicy
from bus.codec import Decoder, encode_meas, encode_ref
from bus.faults import FaultPlan

from .metrics import DIVERGENCE_BOUND, compute_metrics
from .plant import Plant
from .scenario import Scenario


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


@dataclass
class SimResult:
    metrics: dict[str, Any]
    trace: Trace
    nodes: dict[int, AgentNode] = field(default_factory=dict)
    wall_s: float = 0.0


class InProcessSimulator:
    def __init__(self, scenario: Scenario, faults: FaultPlan | None = None) -> None:
        self.sc = sc = scenario
        self.faults = faults if faults is not None else FaultPlan.from_config(sc.faults, 0)
        policy = StalenessPolicy(sc.staleness)
        self.ids = sc.agent_ids
        self.nodes = {
            i: AgentNode(
                sc.make_agent(i), self.faults, policy, sc.agent_spec(i).extra.get("offset")
            )
            for i in self.ids
        }
        self.plant = Plant(
            [sc.models[i] for i in self.ids], [sc.agent_spec(i).x0 for i in self.ids]
        )
        self.leader = sc.leader()
        self.cmd_decoder = Decoder(sc.n, sc.m)
        self.neighbours = {i: list(sc.neighbours(i)) for i in self.ids}
        self.listeners = {i: [j for j in self.ids if i in self.neighbours[j]] for i in self.ids}

    def run(self, progress: Callable[[int, int], None] | None = None) -> SimResult:
        sc, ids, nodes, plant = self.sc, self.ids, self.nodes, self.plant
        n, m, dt, steps = sc.n, sc.m, sc.dt, sc.steps
        N = len(ids)
        tr = Trace(
            ids=list(ids),
            t=np.arange(steps + 1) * dt,
            x=np.full((steps + 1, N, m * n), np.nan),
            x_hat=np.full((steps + 1, N, m * n), np.nan),
            y0=np.zeros((steps + 1, m * (n + 1))),
            u=np.zeros((steps + 1, N, m)),
            d=np.zeros((steps + 1, N, m)),
            d_hat=np.zeros((steps + 1, N, m)),
            n=n,
            m=m,
        )
        ref = [0.0] * (m * (n + 1))
        u_applied = [[0.0] * m for _ in ids]
        zero_u = [0.0] * m
        node_list = [nodes[i] for i in ids]
        controllers = [node.controller for node in node_list]
        listeners = [[nodes[j] for j in self.listeners[i]] for i in ids]
        hears_leader = [node.hears_leader for node in node_list]
        # Rows are appended to flat C arrays and viewed as numpy once at the end: numpy
        # item assignment per step costs more than the step itself, and lists of lists
        # would keep ~2 kB of float objects alive per step (more memory, slower long runs).
        rec_x, rec_xh, rec_y0, rec_u, rec_d, rec_dh = (array("d") for _ in range(6))
        parse_cmd = self.cmd_decoder.parse_cmd
        diverged = False
        # isfinite(v) and |v| < bound, in C: bound.__gt__(nan) is False.
        below_bound = float(DIVERGENCE_BOUND).__gt__
        row_x = [v for x in plant.x for v in x]
        wall0 = time.perf_counter()
        report_every = max(1, steps // 100)
        for k in range(steps):
            t = k * dt
            self.leader.derivatives(t, ref)
            rec_y0.extend(ref)
            rec_x.extend(row_x)
            ref_payload = encode_ref(k + 1, t, k, ref)
            for q, node in enumerate(node_list):
                if hears_leader[q]:  # b_i = 0: the reference is not this agent's input
                    node.receive_ref(ref_payload, t)
                node.receive_meas(encode_meas(ids[q], k + 1, t, k, plant.x[q]), t)
            # Phase 1: every agent publishes before any agent acts.
            for q, node in enumerate(node_list):
                payload = node.sense(t, k)
                sender = ids[q]
                for other in listeners[q]:
                    other.receive_state(sender, payload, t)
            for node in node_list:
                node.deliver(t)
            # Phase 2.
            for q, node in enumerate(node_list):
                fields = parse_cmd(node.act(t, k), ids[q])
                # A rejected (e.g. non-finite) command never reaches the plant.
                u_applied[q][:] = zero_u if fields is None else fields[3]
                c = controllers[q]
                rec_xh.extend(c.state)
                rec_u.extend(u_applied[q])
                rec_dh.extend(c.d_hat)
            try:
                plant.step(t, u_applied, dt)
            except (OverflowError, ValueError, ZeroDivisionError):
                diverged = True
            for d in plant.d_last:
                rec_d.extend(d)
            if diverged:
                break
            row_x = [v for x in plant.x for v in x]  # also the next step's record
            if not all(map(below_bound, map(abs, row_x))):
                diverged = True
                break
            if progress is not None and k % report_every == 0:
                progress(k, steps)
        done = len(rec_u) // (N * m)
        if not diverged:
            t = steps * dt
            rec_y0.extend(self.leader.derivatives(t, ref))
            rec_x.extend([v for x in plant.x for v in x])
        with np.errstate(all="ignore"):
            rows = len(rec_x) // (N * m * n)
            tr.x[:rows] = np.frombuffer(rec_x, dtype=float).reshape(rows, N, m * n)
            tr.y0[:rows] = np.frombuffer(rec_y0, dtype=float).reshape(rows, m * (n + 1))
            if done:
                tr.x_hat[:done] = np.frombuffer(rec_xh, dtype=float).reshape(done, N, m * n)
                tr.u[:done] = np.frombuffer(rec_u, dtype=float).reshape(done, N, m)
                tr.d_hat[:done] = np.frombuffer(rec_dh, dtype=float).reshape(done, N, m)
                tr.d[:done] = np.frombuffer(rec_d, dtype=float).reshape(done, N, m)
        tr.steps_done = done
        wall = time.perf_counter() - wall0
        y, y0 = tr.outputs()
        if sc.agents and any(a.extra.get("offset") for a in sc.agents):
            off = np.array([nodes[i].offset for i in ids])
            y = y - off[None, :, :]
        metrics = compute_metrics(
            scenario=sc.name,
            mode="inproc",
            ids=ids,
            t=tr.t,
            y=y,
            y0=y0,
            u=tr.u,
            edges=sc.edges,
            b=sc.b,
            window=sc.rms_window,
            steps=tr.steps_done,
            diverged=diverged,
            extra={
                "dt": dt,
                "wall_s": wall,
                "realtime_factor": (tr.steps_done * dt) / wall if wall > 0 else None,
                "per_agent": {str(i): nodes[i].counters() for i in ids},
                "rejected_messages": [nodes[i].rejected_total() for i in ids],
                "faults": self.faults.counters() if self.faults else {},
            },
        )
        return SimResult(metrics=metrics, trace=tr, nodes=nodes, wall_s=wall)
