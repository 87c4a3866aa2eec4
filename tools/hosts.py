"""Agent hosts: several agents in one OS process, one Zenoh session, one fixed-step loop.

``swarm agent SCENARIO --id 1,2,3`` (and ``swarm run``, which packs agents into hosts
by default: ``tools.run.pack_agents``) runs ``AgentHostProcess``. Each hosted agent is a
whole ``tools.processes.AgentProcess`` without a session of its own: its node, its one
agent step (``bus.agent_step.AgentStep``), its counters, its health and its report
(``agent-<i>.json``). On the wire nothing changes: every hosted agent publishes its
state, command and health on its own keys and declares its own liveliness token
``agent/<i>``, so hosts, field agents (``swarm agent --id I``), the plant, the
recorder and outside viewers mix in one swarm.

The host subscribes once per key: each hosted agent's measurement, the states of the
neighbours that live elsewhere, and the leader's reference if a hosted agent hears it;
a drained sample goes to every hosted agent it is an input of. A co-hosted neighbour's
state never goes through Zenoh: the publishing agent's step hands it over in memory
to each co-hosted listener (and puts it on the bus for everyone else).

Timing of the in-memory path, and why it is the bus's:

* **lockstep**: every hosted agent senses as soon as its measurement of step k is in
  (publishing its state: to the bus, and in memory through the listener's own
  ``AgentProcess._handle_lockstep``, the very code a bus arrival of that state takes:
  step check, seq peek, ``arrived``, then ``node.receive_state(j, payload, t_k)``);
  each acts once its measurement, its neighbours' states of step k and the reference
  are in. Over the bus a state of step k is received at t_k (simulated time) and
  used by the neighbour's act of step k: the same instant, the same fault channel
  (link ``j -> i`` of the same ``FaultPlan``, seeded per link), so lockstep stays
  bit-identical to ``sitl.simulator`` (tests/test_hosts.py).
* **realtime**: one loop period at step k: drain the rings and hand each agent its
  inputs; every hosted agent senses (publishing its state: in memory, received at
  the listener's t_k through ``node.receive`` -> the fault channel of the link);
  then every hosted agent acts. A co-hosted neighbour's state is therefore in the
  table at the step it was sensed, exactly as in lockstep and in ``swarm sim``
  (sense all, then act all); one from another process is used when it arrives,
  usually a period later. Either way the law sees the sample's own stamp, so its
  age is what the delay compensation uses, and injected latency/loss apply to a
  co-hosted link exactly as to a bus link: ``receive_state`` submits it to that
  link's fault channel at the receiver's clock.

Secure hosts (``--secure DIR``): each hosted agent keeps its own certificate and its
own session to the hub (``bus.security``: the ACL allows ``agent-<i>`` only its own
keys), so a host holds one session per hosted agent and one loop; the certificates and
the hub's rules are those of the field layout. Without ``--secure`` there is one
session for the whole host.
"""

from __future__ import annotations

import contextlib
import logging
import os
import time
from collections.abc import Callable, Iterable, Sequence
from typing import Any

from bus import keys
from bus.agent_step import END, HELD, NOTHING
from bus.faults import FaultPlan
from bus.transport import Bus
from sitl.scenario import Scenario

from .processes import (
    _WAIT_SLICE_S,
    EXIT_OK,
    EXIT_STOPPED,
    TX_QUEUE_KEY,
    AgentProcess,
    ProcessOptions,
    _Part,
    die_with_parent,
    session_config,
    tx_queue_batches,
)

log = logging.getLogger("swarm.host")

Item = tuple[str, int, bytes]


def ids_text(ids: Sequence[int]) -> str:
    """``[1, 2, 3, 4]`` -> "1-4"; ``[3, 4]`` -> "3-4"; ``[1, 3, 5]`` -> "1,3,5"; ``[2]`` -> "2"."""
    ids = list(ids)
    if len(ids) >= 2 and ids == list(range(ids[0], ids[0] + len(ids))):
        return f"{ids[0]}-{ids[-1]}"
    return ",".join(map(str, ids))


def host_name(ids: Sequence[int]) -> str:
    """How a process hosting ``ids`` is named in messages: "agent 3", "agents 1-4"."""
    return f"agent {ids[0]}" if len(ids) == 1 else f"agents {ids_text(ids)}"


def parse_ids(values: Iterable[str | int]) -> list[int]:
    """``--id 1,2 --id 3`` -> [1, 2, 3]; ids >= 1, no repeats (ValueError naming the bad one)."""
    out: list[int] = []
    for value in values:
        for part in str(value).split(","):
            part = part.strip()
            if not part.isdigit() or int(part) < 1:
                raise ValueError(f"--id {value!r}: agent ids are ints >= 1 (e.g. --id 1,2,3)")
            if int(part) in out:
                raise ValueError(f"--id {value!r}: agent {part} is given twice")
            out.append(int(part))
    if not out:
        raise ValueError("--id: give at least one agent id")
    return out


class AgentHostProcess(_Part):
    """Several agents (``tools.processes.AgentProcess`` each) in one process and one loop."""

    role = "agent"

    def __init__(
        self,
        sc: Scenario,
        agent_ids: Sequence[int],
        opts: ProcessOptions,
        faults: FaultPlan | None = None,
    ) -> None:
        ids = list(agent_ids)
        if not ids or len(set(ids)) != len(ids):
            raise ValueError(f"an agent host needs distinct agent ids, got {ids}")
        super().__init__(sc, opts, ids[0])
        self.ids = ids
        self.name = host_name(ids)
        plan = faults if faults is not None else FaultPlan.from_config(sc.faults, 0)
        # One plan per agent (each link's random streams depend on (seed, link) alone, so
        # the decisions are the shared plan's), so each report counts its own links.
        self.agents = [AgentProcess(sc, i, opts, FaultPlan(plan.specs, plan.seed)) for i in ids]
        self.by_id = {a.id: a for a in self.agents}
        for a in self.agents:
            a.inbox = self.inbox  # its drops are the host's (one set of rings)
            a.stop = self.stop
            a.name = f"agent {a.id}"
            a.agent.publish_state = self._state_publisher(a)
        hosted = set(ids)
        self.external = sorted({j for a in self.agents for j in a.neighbours} - hosted)
        self.listeners = [a for a in self.agents if a.hears_leader]
        # Which hosted agents an item (kind, sender) is an input of.
        self.routes: dict[tuple[str, int], list[AgentProcess]] = {}
        for a in self.agents:
            self.routes[("meas", a.id)] = [a]
        for j in self.external:
            self.routes[("state", j)] = [a for a in self.agents if j in a.neighbours]
        if self.listeners:
            self.routes[("ref", 0)] = list(self.listeners)
        self.buses: dict[int, Bus] = {}
        self.meas_slots: dict[int, int] = {}
        self.state_slots: dict[int, int] = {}
        self.ref_slot = 0
        self.now = 0.0  # the step's time: what an in-memory hand-over is received at
        self.k = 0
        self.lockstep = opts.mode == "lockstep"
        self.done: set[int] = set()  # realtime: agents past their last step

    # -- the in-memory path ---------------------------------------------------------------------

    def _state_publisher(self, a: AgentProcess) -> Callable[[bytes], None]:
        listeners = [b for b in self.agents if a.id in b.neighbours]
        sender = a.id

        def publish_state(payload: bytes) -> None:
            a.pub_state.put(payload)  # everyone else: the recorder, viewers, other processes
            item = (("state", sender, payload),)
            for b in listeners:
                if self.lockstep:
                    b._handle_lockstep(item)  # what a bus arrival of step k does
                else:
                    b.agent.take(item, self.now)  # received at the listener's clock
            return None

        return publish_state

    def _route(self, items: Iterable[Item]) -> dict[AgentProcess, list[Item]]:
        per: dict[AgentProcess, list[Item]] = {}
        routes = self.routes
        for item in items:
            for a in routes.get((item[0], item[1]), ()):
                per.setdefault(a, []).append(item)
        return per

    # -- bus ------------------------------------------------------------------------------------

    def peers(self) -> list[tuple[str, int | None]]:
        peers: list[tuple[str, int | None]] = [("plant", 0)]
        peers += [("agent", j) for j in self.external]
        if self.listeners:
            peers.append(("leader", 0))
        return peers

    def subscribe(self, bus: Bus) -> None:
        ns = self.ns
        for a in self.agents:
            own = self.buses.get(a.id, bus)  # secure: the agent's own session (its keys)
            self.meas_slots[a.id] = self.feed(own, keys.plant_meas(ns, a.id), "meas", a.id)
            a.meas_slot = self.meas_slots[a.id]
            a.pub_state = own.publisher(keys.agent_state(ns, a.id))
            a.pub_cmd = own.publisher(keys.plant_cmd(ns, a.id))
            a.pub_health = own.publisher(keys.agent_health(ns, a.id))
        for j in self.external:
            self.state_slots[j] = self.feed(bus, keys.agent_state(ns, j), "state", j)
        if self.listeners:
            self.ref_slot = self.feed(bus, keys.leader_ref(ns), "ref", 0)
        for a in self.agents:
            a.state_slots = {j: self.state_slots[j] for j in a.neighbours if j in self.state_slots}
            a.ref_slot = self.ref_slot

    def main(self) -> int:
        die_with_parent()
        if self.opts.rt_priority:
            self._go_realtime(self.opts.rt_priority)
        # Secure: one session per certificate (each hosted agent's own); else one session.
        owners = self.ids if self.opts.secure is not None else self.ids[:1]
        try:
            configs = {i: session_config(self.opts, "agent", i, self.sc.agent_ids) for i in owners}
        except (OSError, ValueError) as exc:  # e.g. a missing certificate
            log.error("%s: %s", self.name, exc)
            return 2
        queue = tx_queue_batches(len(self.ids) // len(owners))
        for config in configs.values():
            config.insert_json5(TX_QUEUE_KEY, str(queue))
        code = EXIT_OK
        with contextlib.ExitStack() as stack:
            opened: dict[int, Bus] = {}
            for i, config in configs.items():
                bus = self._open_bus(config)
                if bus is None:
                    return 2
                opened[i] = stack.enter_context(bus)
            primary = opened[self.ids[0]]
            self.buses = {i: opened.get(i, primary) for i in self.ids}
            with self.stop:
                self.watcher = primary.watch_liveliness(self.inbox.wake)
                for a in self.agents:
                    a.watcher = self.watcher
                self.subscribe(primary)
                for i in self.ids:
                    self.buses[i].declare_liveliness("agent", i)  # one token per hosted agent
                code = self._wait_for_peers()
                if code == EXIT_OK:
                    code = self._run(primary)
                self.finish(primary, code)
        self._write_report(code)
        if code != EXIT_OK:
            log.error("%s: exit %d: %s", self.name, code, self.exit_reason)
        return code

    def finish(self, bus: Bus, code: int) -> None:
        for a in self.agents:
            if not a.exit_reason:
                a.exit_reason = self.exit_reason
            if a.pub_health is not None:
                a._publish_health()
        time.sleep(0.05)  # let the final health leave before the sessions close

    def _write_report(self, code: int) -> None:
        if self.opts.out is None:
            return
        from .common import out_dir, write_json
        from .processes import report_name

        d = out_dir(self.opts.out)
        for a in self.agents:
            data = a.report()
            data["exit_code"] = code
            data["host"] = {"agents": list(self.ids), "pid": os.getpid()}
            write_json(d / report_name("agent", a.id), data)

    def report(self) -> dict[str, Any]:
        out = super().report()
        out["agents"] = list(self.ids)
        return out

    # -- lockstep -------------------------------------------------------------------------------

    def run_lockstep(self, bus: Bus) -> int:
        agents, dt = self.agents, self.dt
        for a in agents:
            a.arrived = dict.fromkeys(a.neighbours, False)
        for k in range(self.steps):
            t = k * dt
            self.k, self.now = k, t
            for a in agents:
                a.k, a.t = k, t
                a.meas_ok = a.sensed = False
                for j in a.arrived:
                    a.arrived[j] = False
                a.ref_ok = not a.hears_leader
                if a.ref_ahead is not None:  # the leader runs a step ahead (LeaderProcess)
                    held, a.ref_ahead = a.ref_ahead, None
                    a._handle_lockstep((("ref", 0, held),))
            code = self._lockstep_step(k, t)
            if code != EXIT_OK or self.plant_left:
                return code
        self._linger()
        self._set_reason("done")
        return EXIT_OK

    plant_left = False

    def _lockstep_step(self, k: int, t: float) -> int:
        to_sense, to_act = list(self.agents), list(self.agents)
        started = time.monotonic()
        while True:
            # Sense every agent whose meas is in (its state reaches co-hosted listeners
            # now), then act every agent whose inputs are all in; a sense can complete
            # another's inputs, so until nothing moves.
            moved = True
            while moved:
                moved = False
                for a in [a for a in to_sense if a.meas_ok]:
                    if not a.agent.publishes_state(k):  # bus.state_every: no state this step
                        for j in a.arrived:
                            a.arrived[j] = True
                    a.agent.sense(k, t)  # the meas of step k is in: it senses at k
                    a.sensed = True
                    to_sense.remove(a)
                    moved = True
                for a in [a for a in to_act if a.sensed and a.ref_ok and all(a.arrived.values())]:
                    a.agent.act(k, t)
                    a.step = k
                    a._maybe_health(k)
                    to_act.remove(a)
                    moved = True
            if not to_act:
                self.step = k
                return EXIT_OK
            items = self.inbox.take(_WAIT_SLICE_S, self._wait_slot(to_sense, to_act))
            for a, mine in self._route(items).items():
                a._handle_lockstep(mine)
            if any(a.meas_ok for a in to_sense) or any(
                a.sensed and a.ref_ok and all(a.arrived.values()) for a in to_act
            ):
                continue
            if self.stop.is_set():
                return self._stopped_or(EXIT_STOPPED, "")
            # A take returns on every input: check the peers only once the wait went quiet
            # (a timeout or a liveliness wake) or ran longer than a slice (a flood).
            if items and time.monotonic() - started <= _WAIT_SLICE_S:
                continue
            what = self._what(to_sense, to_act)
            verdict = self._lockstep_wait_verdict(k, t, to_act, started, what)
            if verdict is not None:
                return verdict

    def _wait_slot(self, to_sense: list[AgentProcess], to_act: list[AgentProcess]) -> int:
        """The ring of an input the step still waits for (a meas first, then a state or ref)."""
        for a in to_sense:
            if not a.meas_ok:
                return self.meas_slots[a.id]
        for a in to_act:
            for j, ok in a.arrived.items():
                if not ok and j in self.state_slots:
                    return self.state_slots[j]
            if not a.ref_ok:
                return self.ref_slot
        return self.meas_slots[self.ids[0]]

    def _what(self, to_sense: list[AgentProcess], to_act: list[AgentProcess]) -> str:
        what = [f"agent {a.id}: {a._missing_meas()}" for a in to_sense if not a.meas_ok]
        what += [f"agent {a.id}: {a._missing_inputs()}" for a in to_act if a.sensed]
        return "; ".join(w for w in what if not w.endswith(": "))

    def _linger(self) -> None:
        # Answer re-sends of the last step until the plant is done (it may have lost a cmd).
        for a in self.agents:
            a.k, a.t = self.steps, self.steps * self.dt
            a.arrived = {}
            a.meas_ok = a.sensed = False
            a.ref_ok = True
        deadline = time.monotonic() + self.opts.step_timeout
        slot = self.meas_slots[self.ids[0]]
        while not self.stop.is_set() and not self.gone("plant", 0) and time.monotonic() < deadline:
            for a, mine in self._route(self.inbox.take(_WAIT_SLICE_S, slot)).items():
                a._handle_lockstep(mine)

    def _set_reason(self, reason: str) -> None:
        self.exit_reason = reason
        for a in self.agents:
            a.exit_reason = reason

    def _stopped_or(self, code: int, reason: str) -> int:
        code = super()._stopped_or(code, reason)
        self._set_reason(self.exit_reason)
        return code

    # -- realtime -------------------------------------------------------------------------------

    def run_realtime(self, bus: Bus, t0_ns: int, clock: Callable[[], int]) -> int:
        phase_ns = round(self.opts.phase_s * 1e9)
        loop, k0, start_ns = self.start_realtime(t0_ns, phase_ns, clock)
        for a in self.agents:
            a.loop = loop  # the host's loop: its overruns are every hosted agent's
            a.node.set_stamp_window(self.opts.stamp_window)
            if k0 > 0:
                # Joining a running swarm (a restart): clean state, then the rejoin trajectory.
                a.node.controller.reset()

        def step(k_loop: int, _deadline: float) -> bool:
            return self.realtime_step(k0 + k_loop)

        loop.run(step, stop=self.stop.event, start_ns=start_ns)
        last = self.steps - 1
        if self.stop.is_set() and any(a.step < last for a in self.agents):
            return self._stopped_or(EXIT_STOPPED, f"stopped at step {self.step}")
        self._set_reason("done")
        return EXIT_OK

    def realtime_step(self, k: int) -> bool:
        """One period at loop step ``k``: inputs, sense all, act all; False when all are done."""
        if k >= self.steps:
            return False
        t = k * self.dt
        self.k, self.now = k, t
        per = self._route(self.inbox.take())
        sensed: list[tuple[AgentProcess, int]] = []
        done = self.done
        for a in self.agents:
            a.agent.take(per.get(a, ()), t)
            if a.id in done or k <= a.step:
                continue  # finished, or an earlier period took a meas of this step already
            sensed.append((a, a.agent.sense(k, t)))
        dt = self.dt
        for a, s in sensed:
            if s == NOTHING:
                continue
            if s == END:
                done.add(a.id)
                continue
            if s != HELD:
                a.agent.act(s, s * dt if s != k else t)
            s = k if s == HELD else s
            a.step = s
            a._maybe_health(s)
            if s >= self.steps - 1:
                done.add(a.id)
        self.step = min(a.step for a in self.agents)
        return len(done) < len(self.agents)


def run_agent_host(
    sc: Scenario, agent_ids: Sequence[int], opts: ProcessOptions, faults: FaultPlan | None = None
) -> int:
    return AgentHostProcess(sc, agent_ids, opts, faults).main()
