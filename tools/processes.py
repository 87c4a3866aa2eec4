"""The plant, leader and agent processes of a SITL swarm over Zenoh (lockstep and realtime).

One process per part; ``swarm run`` launches them, ``swarm plant|leader|agent`` run
one by hand (e.g. on separate machines). Keys (``bus.keys``): ``ns/plant/<i>/meas``,
``ns/leader/ref``, ``ns/agent/<i>/state``, ``ns/plant/<i>/cmd``,
``ns/agent/<i>/health`` and one liveliness token per process.

Every process: subscribes, declares its liveliness token, then waits (bounded by
``startup_timeout``) for the tokens of the parts it exchanges data with, so its
first messages find their subscribers. Zenoh puts raw payloads into one ring
channel per key (in Rust, no Python on Zenoh's threads); the process's own
thread drains them (``tools.lockstep_inbox.LockstepInbox``: blocking on the
input it waits for; realtime ``tools.fastpath.PolledInbox``: once per step), so
the agent step (``bus.agent_node.AgentNode``) and the fault channels run on one
thread. SIGTERM/SIGINT set a stop flag that every wait checks; sessions and
publishers close through their context managers.

Lockstep (deterministic, same numbers as ``sitl.simulator``), one step k:
  1. the plant publishes every agent's meas of step k (true x_i(t_k));
  2. the leader publishes the ref of step k + 1 when it sees the plant's meas of
     step k (it subscribes to one agent's meas key: the step tick is the meas);
     the ref depends on k alone, so agents hold it until step k + 1, and it is
     in before the step's meas (one hop fewer on each step's chain);
  3. agent i waits for its meas of step k, senses, publishes its state, waits
     for the raw arrival (before fault injection) of every neighbour's state of
     step k and, if b_i > 0, the ref of step k, then ``deliver(t_k)``,
     ``act(t_k, k)`` and publishes the cmd. ``now`` of the fault channels is
     simulated time t_k, so faults are deterministic too;
  4. the plant waits for every cmd of step k (a rejected cmd never counts) and
     integrates to k + 1 exactly as ``sitl.simulator`` does.
  Stall recovery: a plant that got no new cmd for ``resend_after`` seconds
  publishes the meas of step k again (same bytes); an agent that sees a meas it
  already used re-publishes its last state (and cmd), the leader its refs of
  steps k and k + 1.
  Receivers ignore copies of what they already have (counted as
  ``resent_ignored``, not rejected), so a message lost at start-up (a
  subscription not yet propagated) costs time, never a different result.
  Every wait is bounded by ``step_timeout`` and reports what it waited for.

Realtime: every process runs ``firmware_py.loop.FixedStepLoop`` at ``dt`` on one
swarm time base, t = clock - t0 (``--clock monotonic``: one machine; across
machines use ``--clock realtime`` with PTP/chrony-synchronised clocks and the same
``--t0`` epoch on every machine). Step k is due at t0 + k dt (agents at
t0 + k dt + phase, so the plant's meas of step k is usually in). The plant
integrates each period with the latest command of each agent; agents sense the
latest meas and act on the freshest neighbour data they have, whatever its age.
A process that starts after t0 joins at the current step (the plant integrates
the missed periods first). gc is frozen and disabled for the loop (process-wide).
"""

from __future__ import annotations

import argparse
import ctypes
import json
import logging
import math
import os
import select
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bus import keys
from bus.agent_node import CheckedDecoder
from bus.agent_step import END, HELD, NOTHING, AgentStep
from bus.codec import Decoder, encode_health, encode_meas, encode_ref
from bus.faults import FaultPlan
from bus.messages import SeqCounter
from bus.transport import Bus, LivelinessWatcher, make_config
from firmware_py.loop import FixedStepLoop
from sitl.failsafe import scenario_failsafe
from sitl.metrics import DIVERGENCE_BOUND
from sitl.plant import Plant
from sitl.scenario import BUS_KEYS, Scenario
from sitl.simulator import Trace, metrics_stream, trace_metrics
from sitl.tracefile import TraceWriter

from .fastpath import PolledInbox
from .lockstep_inbox import LockstepInbox

log = logging.getLogger("swarm.process")

MODES = ("lockstep", "realtime")
CLOCKS = ("monotonic", "realtime")
EXIT_OK = 0
EXIT_PEER_GONE = 3  # a part this process depends on went away (a consequence, not a cause)
EXIT_TIMEOUT = 4  # a bounded wait ran out (the message says what was missing)
EXIT_STOPPED = 143  # stopped by SIGTERM/SIGINT before the run was complete
TRACE_NAME = "trace.npz"
PARENT_ENV = "SWARM_PARENT_PID"
_WAIT_SLICE_S = 0.1  # longest sleep between checks of the stop flag
_PR_SET_PDEATHSIG = 1
LEAD_STEPS = 1  # lockstep: the leader publishes the ref of step k + LEAD_STEPS on meas k
STAMP_WINDOW_S = 0.5  # realtime: inputs stamped further from the receiver's clock are dropped
REF_PERIOD_S = 0.01  # realtime: the leader's reference every 10 ms (agents predict it between)


def report_name(role: str, process_id: int) -> str:
    """File a process writes its final counters to, inside ``--out``."""
    return f"{role}.json" if role != "agent" else f"agent-{process_id}.json"


# -- options ------------------------------------------------------------------------------------


@dataclass
class ProcessOptions:
    """Everything a process needs besides the scenario (CLI flags over the ``[bus]`` table)."""

    mode: str = "lockstep"
    ns: str = keys.DEFAULT_NS
    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)
    out: Path | None = None
    t0_ns: int | None = None  # realtime: k = 0 is due at t0 on ``clock``
    t0_from_stdin: bool = False  # realtime: read t0 (integer ns) from the first stdin line
    clock: str = "monotonic"
    wait_for: list[tuple[str, int | None]] = field(default_factory=list)
    startup_timeout: float = 30.0
    step_timeout: float = 10.0
    resend_after: float = 0.5
    health_period: float = 0.1
    phase_s: float = 0.0004  # realtime agents: loop offset after the plant's deadline
    rt_priority: int | None = None  # SCHED_FIFO priority (best effort), before Zenoh's threads
    inbox_limit: int = 100_000
    secure: Path | None = None  # certificates from `swarm certs`: mTLS client of the hub
    stamp_window: float = STAMP_WINDOW_S  # realtime: |stamp - own clock| accepted on input
    # realtime: agents publish their state, and the leader its reference, every N-th step.
    # Delayed samples enter the law through the smooth leader estimates (docs/delay.md), so
    # a few ms between samples cost little accuracy and save Zenoh's per-message CPU.
    state_every: int = 1
    # The plant's trace streams to OUT/trace/ in chunks of this many seconds (sitl/tracefile.py)
    trace_chunk_s: float = 1.0


def _as_list(value: Any, name: str) -> list[str]:
    if value is None:
        return []
    if isinstance(value, str):
        return [value]
    if isinstance(value, list) and all(isinstance(v, str) for v in value):
        return list(value)
    raise ValueError(f"bus.{name} must be an endpoint string or a list of them, got {value!r}")


def parse_wait_for(text: str) -> tuple[str, int | None]:
    """``recorder`` (any id) or ``recorder:0`` -> (role, id or None)."""
    role, _, ident = text.partition(":")
    if role not in ("agent", "plant", "leader", "recorder", "viewer"):
        raise ValueError(
            f"--wait-for {text!r}: role must be agent, plant, leader, recorder or viewer"
        )
    if not ident:
        return role, None
    if not ident.isdigit():
        raise ValueError(f"--wait-for {text!r}: id must be an int >= 0")
    return role, int(ident)


def parse_t0(text: str | None) -> tuple[int | None, bool]:
    """``--t0`` seconds on the swarm clock -> (t0_ns, from_stdin); ``-`` reads it from stdin."""
    if text is None:
        return None, False
    if text.strip() == "-":
        return None, True
    try:
        t0 = float(text)
    except ValueError:
        raise ValueError(f"--t0 {text!r}: seconds on the swarm clock, or '-' for stdin") from None
    if not math.isfinite(t0) or t0 < 0:
        raise ValueError(f"--t0 {text!r}: must be a finite number >= 0")
    return round(t0 * 1e9), False


def options_from_args(sc: Scenario, args: argparse.Namespace) -> ProcessOptions:
    """CLI flags first, then the scenario's ``[bus]`` table (listen, connect, ns, mode)."""
    table = sc.bus  # its keys and state_every are validated when the scenario loads
    mode = args.mode or table.get("mode", "lockstep")
    if mode not in MODES:
        raise ValueError(f"mode {mode!r}: must be one of {MODES} (--mode or bus.mode)")
    ns = keys.validate_ns(args.ns or table.get("ns", keys.DEFAULT_NS))
    listen = list(args.listen) or _as_list(table.get("listen"), "listen")
    connect = list(args.connect) or _as_list(table.get("connect"), "connect")
    # The process that listens at the entry point must not also connect to it (to itself).
    connect = [ep for ep in connect if ep not in listen]
    t0_ns, t0_stdin = parse_t0(args.t0)
    if mode == "realtime" and t0_ns is None and not t0_stdin:
        raise ValueError(
            "realtime mode needs --t0: the swarm epoch in seconds on the swarm clock, the same "
            "for every process (e.g. --t0 $(python3 -c 'import time; print(time.monotonic()+5)')"
            "), or '-' to read it from stdin; swarm run hands it over itself"
        )
    return ProcessOptions(
        mode=mode,
        ns=ns,
        listen=listen,
        connect=connect,
        out=Path(args.out) if args.out else None,
        t0_ns=t0_ns,
        t0_from_stdin=t0_stdin,
        clock=args.clock,
        wait_for=[parse_wait_for(w) for w in args.wait_for],
        startup_timeout=args.startup_timeout,
        step_timeout=args.step_timeout,
        resend_after=args.resend_after,
        phase_s=ProcessOptions.phase_s if getattr(args, "phase", None) is None else args.phase,
        rt_priority=args.rt_priority or None,
        secure=Path(args.secure) if getattr(args, "secure", None) else None,
        state_every=sc.state_every,
        trace_chunk_s=getattr(args, "trace_chunk", None) or ProcessOptions.trace_chunk_s,
    )


def add_process_args(p: argparse.ArgumentParser) -> None:
    """The flags shared by ``swarm plant``, ``swarm leader`` and ``swarm agent``."""
    from .common import add_fault_args, add_scenario_args

    add_scenario_args(p)
    g = p.add_argument_group("bus (defaults from the scenario's [bus] table)")
    g.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="EP",
        help="Zenoh endpoint to listen on (repeatable; default tcp/127.0.0.1:0)",
    )
    g.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="EP",
        help="Zenoh endpoint to join, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    g.add_argument("--mode", choices=MODES, default=None, help="lockstep (default) or realtime")
    g.add_argument("--ns", default=None, help="key namespace (default swarm)")
    g.add_argument(
        "--wait-for",
        action="append",
        default=[],
        metavar="ROLE[:ID]",
        help="also wait for this liveliness token before stepping (e.g. recorder)",
    )
    g.add_argument(
        "--startup-timeout",
        type=float,
        default=30.0,
        help="seconds to wait for the other parts at start",
    )
    g.add_argument(
        "--step-timeout",
        type=float,
        default=10.0,
        help="lockstep: seconds to wait for one step's messages",
    )
    g.add_argument(
        "--resend-after",
        type=float,
        default=0.5,
        help="lockstep: seconds without progress before the plant re-publishes a step",
    )
    t = p.add_argument_group("realtime")
    t.add_argument(
        "--t0",
        default=None,
        help="swarm epoch: seconds on --clock at which step 0 is due; '-' reads "
        "integer nanoseconds from the first line of stdin (swarm run does)",
    )
    t.add_argument(
        "--clock",
        choices=CLOCKS,
        default="monotonic",
        help="swarm clock: monotonic (one machine) or realtime (synchronised clocks)",
    )
    t.add_argument(
        "--rt-priority",
        type=int,
        default=None,
        metavar="N",
        help="run at SCHED_FIFO priority N (best effort: needs root or CAP_SYS_NICE; Zenoh's "
        "threads inherit it)",
    )
    p.add_argument(
        "--secure",
        default=None,
        metavar="DIR",
        help="mutual TLS with the certificates in DIR (`swarm certs DIR`): connect to the hub "
        "(--connect tls/HOST:PORT) as a client with this process's own certificate",
    )
    p.add_argument("--out", default=None, help="folder for the final report (and the trace)")
    p.add_argument(
        "--trace-chunk",
        type=float,
        default=None,
        metavar="S",
        help="plant: write the trace to OUT/trace/ in chunks of S seconds of samples (default "
        "1): the most a killed plant loses",
    )
    p.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    add_fault_args(p)


# -- plumbing ----------------------------------------------------------------------------------


class StopFlag:
    """SIGTERM/SIGINT -> a flag every wait checks (handlers restored on exit)."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self.signal_name = ""
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> StopFlag:
        if threading.current_thread() is threading.main_thread():
            for s in (signal.SIGTERM, signal.SIGINT):
                self._previous[s] = signal.signal(s, self._on_signal)
        return self

    def _on_signal(self, signum: int, _frame: object) -> None:
        self.signal_name = signal.Signals(signum).name
        self.event.set()

    def __exit__(self, *_exc: object) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)

    def is_set(self) -> bool:
        return self.event.is_set()


def die_with_parent() -> None:
    """If started by ``swarm run`` (``SWARM_PARENT_PID``), get SIGTERM when it dies."""
    parent = os.environ.get(PARENT_ENV)
    if not parent or not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    except (OSError, AttributeError):
        return
    if os.getppid() != int(parent):  # it died before prctl took effect
        os.kill(os.getpid(), signal.SIGTERM)


def _names(ids: Iterable[int]) -> str:
    return ", ".join("the leader" if i == 0 else f"agent {i}" for i in ids)


def clock_ns(name: str) -> Callable[[], int]:
    if name not in CLOCKS:
        raise ValueError(f"clock {name!r}: must be one of {CLOCKS}")
    return time.monotonic_ns if name == "monotonic" else time.time_ns


def _clean_counters(counters: Mapping[str, Any]) -> dict[str, int | float]:
    """Only finite numbers (health messages reject anything else)."""
    out: dict[str, int | float] = {}
    for k, v in counters.items():
        if isinstance(v, bool):
            out[k] = int(v)
        elif isinstance(v, int) or (isinstance(v, float) and math.isfinite(v)):
            out[k] = v
    return out


def _bounded(states: Sequence[Sequence[float]]) -> bool:
    """Every value finite and below DIVERGENCE_BOUND (the plant's divergence test)."""
    for x in states:
        # A finite 2-norm below the bound bounds every element (nan/inf if any is); only
        # a state near the bound pays for the element-wise test. ~1 us instead of ~6 us.
        if not math.hypot(*x) < DIVERGENCE_BOUND and not all(
            math.isfinite(v) and abs(v) < DIVERGENCE_BOUND for v in x
        ):
            return False
    return True


def loop_counters(stats: Any) -> dict[str, int | float]:
    """The health/report view of ``LoopStats`` (None/NaN fields left out)."""
    if stats is None:
        return {}
    # Attributes, not ``as_dict``: its deep copy was ~45 us of every health message.
    picked = {
        "overruns": stats.overruns,
        "missed_periods": stats.missed_periods,
        "loop_steps": stats.steps,
        "loop_jitter_us_p50": stats.jitter_us_p50,
        "loop_jitter_us_p99": stats.jitter_us_p99,
        "loop_jitter_us_max": stats.jitter_us_max,
        "loop_exec_us_p99": stats.exec_us_p99,
        "loop_exec_us_max": stats.exec_us_max,
    }
    return _clean_counters(picked)  # drops NaN (no samples yet)


# Zenoh's per-priority TX queue, in batches. The control path (state, cmd, meas) is
# REAL_TIME, express (one batch per message) and dropped after 1 ms in a full queue. The
# default of 2 batches fits a field agent's 2 messages per step; a host puts 2 per hosted
# agent, and the plant one meas per agent, in one burst on one link (to the host): with 4
# agents in 2 batches, lockstep lost a message every ~130 steps (loaded 2-core machine)
# and waited the plant's 0.5 s re-send each time.
TX_QUEUE_KEY = "transport/link/tx/queue/size/real_time"
TX_QUEUE_MAX = 16  # Zenoh's upper bound for a queue size


def tx_queue_batches(agents_per_session: int) -> int:
    """REAL_TIME TX queue batches for a session publishing for that many agents."""
    return max(2, min(TX_QUEUE_MAX, 2 * agents_per_session + 2))


def session_config(
    opts: ProcessOptions, role: str, process_id: int, agent_ids: Sequence[int]
) -> Any:
    """The process's Zenoh config: a meshing peer, or (``--secure``) an mTLS client of the hub."""
    config = _session_config(opts, role, process_id, agent_ids)
    if role == "plant":
        # One meas per agent per step, in one burst, all on one link when a host has them.
        config.insert_json5(TX_QUEUE_KEY, str(tx_queue_batches(len(agent_ids))))
    return config


def _session_config(
    opts: ProcessOptions, role: str, process_id: int, agent_ids: Sequence[int]
) -> Any:
    if opts.secure is None:
        return make_config(listen=opts.listen, connect=opts.connect)
    from bus.security import process_name, secure_config_entries

    agent_id = process_id if role == "agent" else None
    name = process_name(role, agent_id)
    entries = secure_config_entries(opts.secure, name, opts.ns, role, agent_id, list(agent_ids))
    # A client listens nowhere and dials only the hub (docs/security.md).
    return make_config(mode="client", connect=opts.connect, extra=entries)


class _Part:
    """What the three processes share: the bus, liveliness, start-up wait, stop, report."""

    role = "part"

    def __init__(self, sc: Scenario, opts: ProcessOptions, process_id: int) -> None:
        self.sc = sc
        self.opts = opts
        self.id = process_id
        self.ns = opts.ns
        self.dt = sc.dt
        self.steps = sc.steps
        # Inputs in Zenoh ring channels, no GIL on Zenoh's threads. Realtime: polled once per
        # step; lockstep: waited on with a blocking recv (tools/lockstep_inbox.py).
        self.inbox: LockstepInbox | PolledInbox = (
            PolledInbox(opts.inbox_limit)
            if opts.mode == "realtime"
            else LockstepInbox(opts.inbox_limit)
        )
        self.stop = StopFlag()
        self.watcher: LivelinessWatcher | None = None
        self.loop: FixedStepLoop | None = None
        self.step = -1  # last completed step
        self.exit_reason = ""
        self.counters: dict[str, int] = {"resends": 0, "resent_ignored": 0, "unexpected_step": 0}
        self.name = f"{self.role} {process_id}" if self.role == "agent" else self.role

    # Peers whose tokens must be up before the first message (overridden per role).
    def peers(self) -> list[tuple[str, int | None]]:
        return []

    def feed(self, bus: Bus, key: str, kind: str, ident: int) -> int:
        """Samples on ``key`` into the inbox as ``(kind, ident, payload)``; returns the slot
        a lockstep ``take`` can block on."""
        if isinstance(self.inbox, PolledInbox):
            self.inbox.add(bus, key, kind, ident)
            return 0
        return self.inbox.add(bus, key, kind, ident)

    def subscribe(self, bus: Bus) -> None:
        raise NotImplementedError

    def run_lockstep(self, bus: Bus) -> int:
        raise NotImplementedError

    def run_realtime(self, bus: Bus, start_ns: int, clock: Callable[[], int]) -> int:
        raise NotImplementedError

    def report(self) -> dict[str, Any]:
        return {
            "role": self.role,
            "id": self.id,
            "step": self.step,
            "exit_reason": self.exit_reason,
            "counters": dict(self.counters),
            "inbox_dropped": self.inbox.dropped,
        }

    # -- lifecycle ---------------------------------------------------------------------------

    def main(self) -> int:
        die_with_parent()
        if self.opts.rt_priority:
            self._go_realtime(self.opts.rt_priority)
        try:
            config = session_config(self.opts, self.role, self.id, self.sc.agent_ids)
        except (OSError, ValueError) as exc:  # e.g. a missing certificate
            log.error("%s: %s", self.name, exc)
            return 2
        code = EXIT_OK
        bus = self._open_bus(config)
        if bus is None:
            return 2
        with self.stop, bus:
            self.watcher = bus.watch_liveliness(self.inbox.wake)
            self.subscribe(bus)
            bus.declare_liveliness(self.role, self.id)
            code = self._wait_for_peers()
            if code == EXIT_OK:
                code = self._run(bus)
            self.finish(bus, code)
        self._write_report(code)
        if code != EXIT_OK:
            log.error("%s: exit %d: %s", self.name, code, self.exit_reason)
        return code

    def _open_bus(self, config: Any) -> Bus | None:
        """The session opened on ``config``, or None with the reason logged (exit 2)."""
        bus = Bus(config, ns=self.ns)
        try:
            bus.open()
        except Exception as exc:  # zenoh.ZError: e.g. the listen port is taken
            log.error(
                "%s: cannot open the Zenoh session (listen %s, connect %s): %s",
                self.name,
                self.opts.listen,
                self.opts.connect,
                exc,
            )
            return None
        return bus

    def _go_realtime(self, priority: int) -> None:
        from firmware_py.realtime import try_realtime

        # Before zenoh.open: threads created afterwards (Zenoh's runtimes) inherit the policy.
        info = try_realtime(priority=priority, timer_slack_ns=1000)
        if "reason" in info:
            log.warning(
                "%s: SCHED_FIFO %d not applied (%s): running %s",
                self.name,
                priority,
                info["reason"],
                info.get("sched", "as before"),
            )
        else:
            log.info("%s: running SCHED_FIFO priority %d", self.name, priority)

    def _run(self, bus: Bus) -> int:
        if self.opts.mode == "lockstep":
            return self.run_lockstep(bus)
        clock = clock_ns(self.opts.clock)
        t0_ns = self.opts.t0_ns
        if self.opts.t0_from_stdin:
            t0_ns = self._read_t0()
            if t0_ns is None:
                return self._stopped_or(EXIT_TIMEOUT, "no t0 on stdin")
        assert t0_ns is not None
        return self.run_realtime(bus, t0_ns, clock)

    def finish(self, bus: Bus, code: int) -> None:
        """Last words before the session closes (agents: the final health message)."""

    def _stopped_or(self, code: int, reason: str) -> int:
        if self.stop.is_set():
            self.exit_reason = f"stopped by {self.stop.signal_name or 'request'}"
            return EXIT_STOPPED
        self.exit_reason = reason
        return code

    def _lockstep_wait_verdict(
        self, k: int, t: float, waiting: Iterable[Any], started: float, what: str
    ) -> int | None:
        """After a quiet lockstep wait: how it ends, or None to keep waiting.

        EXIT_OK if the plant left (the run is over, not an error of these agents);
        EXIT_PEER_GONE if a neighbour or the leader that one of ``waiting`` (agents that
        have sensed step k) still waits for went away; EXIT_TIMEOUT past ``step_timeout``.
        The one check of a single agent process and of an agent host.
        """
        if self.gone("plant", 0):
            self.plant_left = True
            code = self._stopped_or(EXIT_OK, f"the plant left at step {k}")
            log.info("%s: %s", self.name, self.exit_reason)
            return code
        gone: set[int] = set()
        for a in waiting:
            if a.sensed:
                gone |= {j for j, ok in a.arrived.items() if not ok and self.gone("agent", j)}
                if not a.ref_ok and self.gone("leader", 0):
                    gone.add(0)
        if gone:
            return self._stopped_or(
                EXIT_PEER_GONE,
                f"step {k}: {_names(sorted(gone))} went away while {self.name} waited for {what}",
            )
        if time.monotonic() - started > self.opts.step_timeout:
            return self._stopped_or(
                EXIT_TIMEOUT,
                f"step {k} (t = {t:.3f} s): waited {self.opts.step_timeout:g} s for {what}",
            )
        return None

    def _wait_for_peers(self) -> int:
        needed = self.peers() + list(self.opts.wait_for)
        assert self.watcher is not None
        deadline = time.monotonic() + self.opts.startup_timeout

        def missing(alive: set[tuple[str, int]]) -> list[str]:
            out = []
            for role, ident in needed:
                if ident is None:
                    if not any(r == role for r, _ in alive):
                        out.append(role)
                elif (role, ident) not in alive:
                    out.append(f"{role} {ident}" if role == "agent" else role)
            return out

        while True:
            lacking = missing(self.watcher.alive())
            if not lacking:
                return EXIT_OK
            if self.stop.is_set() or time.monotonic() >= deadline:
                return self._stopped_or(
                    EXIT_TIMEOUT,
                    f"start-up: waited {self.opts.startup_timeout:g} s for the liveliness of "
                    f"{', '.join(lacking)} (ns {self.ns!r}; are they running and connected?)",
                )
            self.watcher.wait_until(lambda alive: not missing(alive), _WAIT_SLICE_S)

    def _read_t0(self) -> int | None:
        deadline = time.monotonic() + self.opts.startup_timeout
        buf = b""
        fd = sys.stdin.fileno()
        while not self.stop.is_set() and time.monotonic() < deadline:
            ready, _, _ = select.select([fd], [], [], _WAIT_SLICE_S)
            if not ready:
                continue
            chunk = os.read(fd, 64)
            if not chunk:
                return None
            buf += chunk
            if b"\n" in buf:
                line = buf.split(b"\n", 1)[0].strip()
                try:
                    return int(line)
                except ValueError:
                    log.error("%s: t0 on stdin must be integer ns, got %r", self.name, line)
                    return None
        return None

    def gone(self, role: str, ident: int) -> bool:
        assert self.watcher is not None
        return not self.watcher.is_alive(role, ident)

    def start_realtime(
        self, t0_ns: int, offset_ns: int, clock: Callable[[], int]
    ) -> tuple[FixedStepLoop, int, int]:
        """The loop, the first swarm step to run and its deadline (joins late starts on grid)."""
        loop = FixedStepLoop(self.dt, spin_s=0.0, clock=clock, disable_gc=True)
        start = t0_ns + offset_ns
        now = clock()
        k0 = 0
        if now > start:
            k0 = (now - start) // loop.period_ns + 1
            log.warning(
                "%s: started %.3f s after t0: joining at step %d",
                self.name,
                (now - start) / 1e9,
                k0,
            )
        self.loop = loop
        return loop, k0, start + k0 * loop.period_ns

    def _write_report(self, code: int) -> None:
        if self.opts.out is None:
            return
        from .common import out_dir, write_json

        d = out_dir(self.opts.out)
        data = self.report()
        data["exit_code"] = code
        write_json(d / report_name(self.role, self.id), data)


# -- plant --------------------------------------------------------------------------------------


class PlantProcess(_Part):
    """The plant (1) of every agent: meas out, cmds in, RK4 exactly as ``sitl.simulator``."""

    role = "plant"

    def __init__(self, sc: Scenario, opts: ProcessOptions) -> None:
        super().__init__(sc, opts, 0)
        self.ids = sc.agent_ids
        self.index = {i: q for q, i in enumerate(self.ids)}
        self.plant = Plant(
            [sc.models[i] for i in self.ids], [sc.agent_spec(i).x0 for i in self.ids]
        )
        self.leader = sc.leader()
        self.decoder = Decoder(sc.n, sc.m)
        self.seq = SeqCounter()
        n, m, steps, N = sc.n, sc.m, self.steps, len(self.ids)
        # The trace streams to OUT/trace/ one chunk at a time, from a writer thread, and the
        # metrics are computed from the stream: the plant's memory is one chunk (and the RMS
        # window), not the run (an hour reserved 1.15 GB up front). Without --out, in memory.
        folder = opts.out / "trace" if opts.out is not None else None
        self.tracer = TraceWriter(
            folder,
            self.ids,
            n,
            m,
            self.dt,
            steps + 1,
            max(1, round(opts.trace_chunk_s / self.dt)),
            metrics=metrics_stream(sc, self.ids),
            fills={"d_hat": np.nan},
            threaded=folder is not None,
        )
        self.last_row = -1  # the last row whose state is recorded
        self.steps_done = 0
        self.ref = [0.0] * (m * (n + 1))
        self.u = [[0.0] * m for _ in self.ids]
        self.last_cmd_step = [-1] * N
        self.diverged = False
        self.counters.update({"cmd_stale": 0, "cmd_duplicate": 0, "cmd_late_steps": 0})
        # Realtime: the vehicle's own hold when its agent's cmds stop (sitl/failsafe.py).
        self.failsafe = scenario_failsafe(sc)
        self.wall_s = 0.0
        self.publishers: dict[int, Any] = {}
        self.cmd_slots: list[int] = []  # inbox slot of each agent's cmd key (ids order)

    def peers(self) -> list[tuple[str, int | None]]:
        return [("leader", 0), *(("agent", i) for i in self.ids)]

    @property
    def trace(self) -> Trace:
        """The whole trace so far (without --out only: with it, the trace is on disk)."""
        w = self.tracer
        if w.folder is not None:
            raise RuntimeError("the plant's trace streams to disk: Trace.load(OUT/trace.npz)")
        arrays = w.arrays()
        # The chunk not yet handed over.
        for name in arrays:
            arrays[name][w.k0 : w.k0 + w.chunk] = w.buf[name][: w.rows - w.k0]
        return Trace(
            ids=list(self.ids),
            t=np.arange(w.rows) * self.dt,
            n=self.sc.n,
            m=self.sc.m,
            steps_done=self.steps_done,
            **arrays,
        )

    def subscribe(self, bus: Bus) -> None:
        self.cmd_slots = [self.feed(bus, keys.plant_cmd(self.ns, i), "cmd", i) for i in self.ids]
        self.publishers = {i: bus.publisher(keys.plant_meas(self.ns, i)) for i in self.ids}

    # One step's bookkeeping, shared by both modes and identical to sitl.simulator.
    def _record_state(self, k: int) -> None:
        t = k * self.dt
        self.leader.derivatives(t, self.ref)
        buf, r = self.tracer.buf, k - self.tracer.k0
        buf["y0"][r] = self.ref
        x = buf["x"]
        for q in range(len(self.ids)):
            x[r, q] = self.plant.x[q]
        self.last_row = k

    def _publish_meas(self, k: int) -> list[tuple[Any, bytes]]:
        t = k * self.dt
        sent = []
        for q, i in enumerate(self.ids):
            payload = encode_meas(i, self.seq.next(), t, k, self.plant.x[q])
            self.publishers[i].put(payload)
            sent.append((self.publishers[i], payload))
        return sent

    def _integrate(self, k: int) -> bool:
        """Record u, d of step k and advance to k + 1; False once diverged."""
        sc, w, plant, t = self.sc, self.tracer, self.plant, k * self.dt
        n, m = sc.n, sc.m
        r, tu, td = k - w.k0, w.buf["u"], w.buf["d"]
        for q, i in enumerate(self.ids):
            tu[r, q] = self.u[q]
            model = sc.models[i]
            for a in range(m):
                xa = plant.x[q][a * n : (a + 1) * n]
                td[r, q, a] = model.d(xa, t) if m == 1 else model.d(xa, t, a)
        if w.full(k):
            w.flush()  # row k is complete: its state, input and disturbance
        try:
            plant.step(t, self.u, self.dt)
        except (OverflowError, ValueError, ZeroDivisionError):
            self.diverged = True
        if self.diverged or not _bounded(plant.x):
            self.diverged = True
            self.steps_done = k + 1
            log.warning("plant: diverged at step %d (t = %.3f s)", k, t)
            return False
        self.step = k + 1
        return True

    def _take_cmd(self, i: int, payload: bytes, now: float | None = None) -> int | None:
        """Decode agent i's cmd into ``self.u``; returns its step, None if rejected.

        ``now`` (realtime): a cmd whose stamp or step is off the plant's clock by more than
        the stamp window is rejected ("stamp_window"); a far-future step would otherwise
        make every later honest cmd look stale.
        """
        fields = self.decoder.parse_cmd(payload, i)
        if fields is None:
            return None  # counted in decoder.rejected
        if now is not None:
            window = self.opts.stamp_window
            if abs(fields[1] - now) > window or abs(fields[2] * self.dt - now) > window:
                rejected = self.decoder.rejected
                rejected["stamp_window"] = rejected.get("stamp_window", 0) + 1
                return None
        q = self.index[i]
        step = fields[2]
        if step <= self.last_cmd_step[q]:
            self.counters["cmd_stale" if step < self.last_cmd_step[q] else "cmd_duplicate"] += 1
            return None
        self.last_cmd_step[q] = step
        self.u[q][:] = fields[3]
        return step

    def run_lockstep(self, bus: Bus) -> int:
        wall0 = time.perf_counter()
        ids, N = self.ids, len(self.ids)
        for k in range(self.steps + 1):
            self._record_state(k)
            if k == self.steps:
                break
            sent = self._publish_meas(k)
            have = [False] * N
            waiting = N
            started = last_progress = time.monotonic()
            while waiting:
                # Block on the first cmd still missing; take returns whatever else came too.
                items = self.inbox.take(_WAIT_SLICE_S, self.cmd_slots[have.index(False)])
                for _kind, i, payload in items:
                    q = self.index[i]
                    if have[q]:
                        # A re-sent copy (or a replay) of a cmd already used: not data.
                        if self.decoder.parse_cmd(payload, i) is not None:
                            self.counters["resent_ignored"] += 1
                        continue
                    fields = self.decoder.parse_cmd(payload, i)
                    if fields is None:
                        continue
                    if fields[2] != k:
                        s = fields[2]
                        reason = (
                            "resent_ignored"
                            if s == k - 1
                            else "cmd_stale"
                            if s < k
                            else "unexpected_step"
                        )
                        self.counters[reason] += 1
                        continue
                    # Same as sitl.simulator: the validated u (a rejected cmd never gets here,
                    # agents publish zeros for a u that would not validate).
                    self.u[q][:] = fields[3]
                    self.last_cmd_step[q] = k
                    have[q] = True
                    waiting -= 1
                    last_progress = time.monotonic()
                if not waiting:
                    break
                now = time.monotonic()
                # A take returns on every cmd: check the peers only once the wait went quiet
                # (a timeout or a liveliness wake) or ran longer than a slice (a flood).
                if items and now - started <= _WAIT_SLICE_S and not self.stop.is_set():
                    continue
                missing = [i for q, i in enumerate(ids) if not have[q]]
                gone = [i for i in missing if self.gone("agent", i)]
                if gone or self.stop.is_set():
                    return self._stopped_or(
                        EXIT_PEER_GONE,
                        f"step {k}: agent(s) {gone} went away while the plant waited for their cmd",
                    )
                if now - started > self.opts.step_timeout:
                    return self._stopped_or(
                        EXIT_TIMEOUT,
                        f"step {k} (t = {k * self.dt:.3f} s): waited {self.opts.step_timeout:g} s "
                        f"for the cmd of step {k} from agent(s) {missing}",
                    )
                if now - last_progress > self.opts.resend_after:
                    for publisher, payload in sent:
                        publisher.put(payload)
                    self.counters["resends"] += 1
                    last_progress = now
            if not self._integrate(k):
                break
        if not self.diverged:
            self.steps_done = self.steps
        self.wall_s = time.perf_counter() - wall0
        self.exit_reason = "diverged" if self.diverged else "done"
        return EXIT_OK

    def run_realtime(self, bus: Bus, t0_ns: int, clock: Callable[[], int]) -> int:
        loop, k0, start_ns = self.start_realtime(t0_ns, 0, clock)
        self._record_state(0)
        self.step = 0
        wall0 = time.perf_counter()

        def step(k_loop: int, _deadline: float) -> bool:
            return self.realtime_step(k0 + k_loop)

        loop.run(step, stop=self.stop.event, start_ns=start_ns)
        self.wall_s = time.perf_counter() - wall0
        if self.diverged:
            self.exit_reason = "diverged"
            return EXIT_OK
        if self.step < self.steps:
            return self._stopped_or(EXIT_STOPPED, f"stopped at step {self.step}")
        self.steps_done = self.steps
        self.exit_reason = "done"
        return EXIT_OK

    def realtime_step(self, k: int) -> bool:
        """Integrate up to loop step ``k`` and publish its meas; False once done or diverged."""
        k = min(k, self.steps)
        for _kind, i, payload in self.inbox.take():
            cmd_step = self._take_cmd(i, payload, k * self.dt)
            if cmd_step is not None and cmd_step < k - 1:
                self.counters["cmd_late_steps"] += k - 1 - cmd_step
        # Integrate every period since the last one (several after a late wake-up), each
        # with the latest command of each agent held - or, once an agent has been silent
        # for the vehicle's timeout, with the failsafe's brake for *that* period's state.
        # (Computed once before a long catch-up and held, the brake is a high-gain state
        # feedback run open loop: a 170 ms stall of the plant threw a swarm away that way.)
        while self.step < k:
            j = self.step
            for q in self.failsafe.apply(j, self.last_cmd_step, self.plant.x, self.u):
                log.warning(
                    "plant: no cmd from agent %d for %d steps (t = %.3f s): vehicle failsafe "
                    "(brake to rest) until its cmds return",
                    self.ids[q],
                    j - self.last_cmd_step[q],
                    j * self.dt,
                )
            if not self._integrate(j):
                return False
            self._record_state(self.step)
        if k >= self.steps:
            return False
        self._publish_meas(k)
        return True

    def report(self) -> dict[str, Any]:
        out = super().report()
        out["counters"].update(
            {f"rejected_cmd_{k}": v for k, v in self.decoder.rejected.items() if v}
        )
        out["rejected_messages"] = self.decoder.total_rejected()
        out["diverged"] = self.diverged
        out["counters"].update(
            {"failsafe_events": self.failsafe.events, "failsafe_steps": self.failsafe.steps}
        )
        out["wall_s"] = self.wall_s
        out["loop"] = loop_counters(self.loop.stats) if self.loop is not None else {}
        return out

    def finish(self, bus: Bus, code: int) -> None:
        # Whatever the exit, the rows so far reach the disk (a failed run keeps OUT/trace/).
        self.tracer.close(self.last_row, self.steps_done or self.step)
        if self.opts.out is None or code != EXIT_OK:
            return
        from .common import out_dir, write_json

        d = out_dir(self.opts.out)
        self.tracer.consolidate(d / TRACE_NAME)
        assert self.tracer.metrics is not None
        metrics = self.tracer.metrics.result(
            scenario=self.sc.name,
            mode=self.opts.mode,
            steps=self.steps_done,
            diverged=self.diverged,
            extra={"dt": self.dt, "wall_s": self.wall_s, "plant": self.report()},
        )
        write_json(d / "metrics.json", metrics)


# -- leader -------------------------------------------------------------------------------------


class LeaderProcess(_Part):
    """The virtual leader: y0 and its derivatives on ``ns/leader/ref`` once per step."""

    role = "leader"

    def __init__(self, sc: Scenario, opts: ProcessOptions) -> None:
        super().__init__(sc, opts, 0)
        self.reference = sc.leader()
        self.ref = [0.0] * (sc.m * (sc.n + 1))
        self.seq = SeqCounter()
        # The step tick in lockstep: the plant's meas of the first agent.
        self.tick_id = sc.agent_ids[0]
        self.decoder = Decoder(sc.n, sc.m)
        self.publisher: Any = None
        self.listeners = [i for i in sc.agent_ids if sc.b.get(i, 0.0) > 0.0]
        # Lockstep: the last tick (meas step) seen, and the refs of steps tick..step, by step.
        self.tick = -1
        self.tick_at = 0.0
        self.sent: list[bytes] = [b""] * (LEAD_STEPS + 1)

    def peers(self) -> list[tuple[str, int | None]]:
        peers: list[tuple[str, int | None]] = [("agent", i) for i in self.listeners]
        if self.opts.mode == "lockstep":
            peers.append(("plant", 0))
        return peers

    def subscribe(self, bus: Bus) -> None:
        if self.opts.mode == "lockstep":
            self.feed(bus, keys.plant_meas(self.ns, self.tick_id), "meas", self.tick_id)
        self.publisher = bus.publisher(keys.leader_ref(self.ns))

    def _ref(self, k: int) -> bytes:
        t = k * self.dt
        self.reference.derivatives(t, self.ref)
        return encode_ref(self.seq.next(), t, k, self.ref)

    def run_lockstep(self, bus: Bus) -> int:
        # The ref of step k depends on k alone, so the leader runs LEAD_STEPS ahead: on the
        # plant's meas of step k it publishes the ref of step k + 1 (on the first meas, of
        # steps 0 and 1). Agents hold a ref of the next step until they get there, so each
        # step's ref is in before its meas and the leader's hop is off the step's chain.
        self.tick_at = time.monotonic()
        while self.step < self.steps - 1:
            for _kind, i, payload in self.inbox.take(_WAIT_SLICE_S):
                self._on_tick(payload, i)
            if self.step >= self.steps - 1:
                break
            if self.stop.is_set():
                return self._stopped_or(EXIT_STOPPED, "")
            if self.gone("plant", 0):
                self.exit_reason = f"the plant left after step {self.tick}"
                log.info("leader: %s", self.exit_reason)
                return EXIT_OK
            if time.monotonic() - self.tick_at > self.opts.step_timeout:
                return self._stopped_or(
                    EXIT_TIMEOUT,
                    f"waited {self.opts.step_timeout:g} s for the plant's meas of step "
                    f"{self.tick + 1} (the step tick)",
                )
        self._linger()
        self.exit_reason = "done"
        return EXIT_OK

    def _on_tick(self, payload: bytes, sender: int) -> None:
        """The plant's meas of step k: publish the refs up to k + LEAD_STEPS, or re-send."""
        fields = self.decoder.parse_meas(payload, sender)
        if fields is None:
            return  # counted in decoder.rejected
        k = fields[2]
        if k == self.tick + 1:
            self.tick = k
            self.tick_at = time.monotonic()
            last = min(k + LEAD_STEPS, self.steps - 1)
            while self.step < last:
                payload = self._ref(self.step + 1)
                self.publisher.put(payload)
                self.step += 1
                self.sent[self.step % len(self.sent)] = payload
        elif k == self.tick:
            # The plant re-sent the step (some part lacks an input): our refs of steps k
            # and on may be what was lost.
            for s in range(k, self.step + 1):
                self.publisher.put(self.sent[s % len(self.sent)])
            self.counters["resends"] += 1
        else:
            self.counters["unexpected_step"] += 1

    def _linger(self) -> None:
        # Answer re-sends of the last steps until the plant is done (it may have lost a ref).
        deadline = time.monotonic() + self.opts.step_timeout
        while not self.stop.is_set() and not self.gone("plant", 0) and time.monotonic() < deadline:
            for _kind, i, payload in self.inbox.take(_WAIT_SLICE_S):
                self._on_tick(payload, i)

    def ref_every(self) -> int:
        """Realtime: publish the reference every this many steps.

        Every agent that hears the leader predicts its reference to its own time from the
        stamp (Taylor over y0..y0^(n) and the differenced y0^(n+1), firmware_py/consensus.py),
        so over 10 ms the prediction of a smooth reference is exact to far below the
        tracking error, and each listener decodes 10x fewer refs. With compensation "none"
        nothing predicts it: then every ``state_every`` steps, as before.
        """
        every = self.opts.state_every
        comps = {self.sc.controller_params(i).compensation for i in self.listeners}
        if "none" in comps:
            return every
        return max(every, round(REF_PERIOD_S / self.dt))

    def run_realtime(self, bus: Bus, t0_ns: int, clock: Callable[[], int]) -> int:
        loop, k0, start_ns = self.start_realtime(t0_ns, 0, clock)
        every = self.ref_every()
        due = [k0]  # the next step to publish at (a late wake-up that skips it sends the next)

        def step(k_loop: int, _deadline: float) -> bool:
            k = k0 + k_loop
            if k >= self.steps:
                return False
            if k >= due[0]:
                self.publisher.put(self._ref(k))
                due[0] = (k // every + 1) * every
            self.step = k
            return k < self.steps - 1

        loop.run(step, stop=self.stop.event, start_ns=start_ns)
        # The loop ends at the last step (which an overrun may have skipped) or on a stop.
        if self.stop.is_set() and self.step < self.steps - 1:
            return self._stopped_or(EXIT_STOPPED, f"stopped at step {self.step}")
        self.exit_reason = "done"
        return EXIT_OK

    def report(self) -> dict[str, Any]:
        out = super().report()
        out["rejected_messages"] = self.decoder.total_rejected()
        out["loop"] = loop_counters(self.loop.stats) if self.loop is not None else {}
        return out


# -- agent --------------------------------------------------------------------------------------


class AgentProcess(_Part):
    """One agent: ``AgentNode`` (the shared step) between the bus and the firmware."""

    role = "agent"

    def __init__(
        self, sc: Scenario, agent_id: int, opts: ProcessOptions, faults: FaultPlan | None = None
    ) -> None:
        sc.agent_spec(agent_id)  # a clear error for an unknown id
        super().__init__(sc, opts, agent_id)
        self.faults = faults if faults is not None else FaultPlan.from_config(sc.faults, 0)
        self.node = sc.make_node(agent_id, self.faults)
        # The one agent step (bus.agent_step); its counters are this process's.
        self.agent = AgentStep(
            self.node,
            self._put_state,
            self._put_cmd,
            sc.dt,
            sc.state_every,
            self.counters,
            end=sc.steps,
        )
        if opts.mode == "lockstep" and not self.node.meas_channel.passthrough:
            # Every agent waits for its neighbours' states of each step: an agent without
            # its measurement publishes none, and the swarm would wait for it.
            raise ValueError(
                "faults on the plant's measurement links need --mode realtime (or swarm sim)"
            )
        self.neighbours = list(sc.neighbours(agent_id))
        self.hears_leader = self.node.hears_leader
        # Step peeks of raw payloads (lockstep arrivals); their counts are not reported.
        self.peek = CheckedDecoder(sc.n, sc.m)  # the node's checks, so a peek never admits more
        # Lockstep: the seq of each sender's step that counted as arrived (0: the leader), so
        # a replay carrying the current step number does not count as the step's arrival.
        self.peek_seq: dict[int, int] = {}
        self.pub_state: Any = None
        self.pub_cmd: Any = None
        self.pub_health: Any = None
        self.health_seq = SeqCounter()
        self.last_health = -math.inf
        # Lockstep: inbox slots to block on, and a ref of the next step held until then.
        self.meas_slot = self.ref_slot = 0
        self.state_slots: dict[int, int] = {}
        self.ref_ahead: bytes | None = None
        self.plant_left = False

    def peers(self) -> list[tuple[str, int | None]]:
        peers: list[tuple[str, int | None]] = [("plant", 0)]
        peers += [("agent", j) for j in self.neighbours]
        if self.hears_leader:
            peers.append(("leader", 0))
        return peers

    def subscribe(self, bus: Bus) -> None:
        ns, i = self.ns, self.id
        self.meas_slot = self.feed(bus, keys.plant_meas(ns, i), "meas", i)
        self.state_slots = {
            j: self.feed(bus, keys.agent_state(ns, j), "state", j) for j in self.neighbours
        }
        if self.hears_leader:
            self.ref_slot = self.feed(bus, keys.leader_ref(ns), "ref", 0)
        self.pub_state = bus.publisher(keys.agent_state(ns, i))
        self.pub_cmd = bus.publisher(keys.plant_cmd(ns, i))
        self.pub_health = bus.publisher(keys.agent_health(ns, i))

    def _put_state(self, payload: bytes) -> None:
        self.pub_state.put(payload)

    def _put_cmd(self, payload: bytes) -> None:
        self.pub_cmd.put(payload)

    # -- lockstep --------------------------------------------------------------------------

    def run_lockstep(self, bus: Bus) -> int:
        agent, dt = self.agent, self.dt
        arrived = self.arrived = dict.fromkeys(self.neighbours, False)
        meas_slot = self.meas_slot

        def meas_in() -> bool:
            return self.meas_ok

        def inputs_in() -> bool:
            return self.ref_ok and all(arrived.values())

        def meas_where() -> int:
            return meas_slot

        for k in range(self.steps):
            t = k * dt
            self.k, self.t = k, t
            self.meas_ok = False
            self.sensed = False
            for j in arrived:
                arrived[j] = False
            self.ref_ok = not self.hears_leader
            if self.ref_ahead is not None:  # the leader runs a step ahead (LeaderProcess)
                held, self.ref_ahead = self.ref_ahead, None
                self._handle_lockstep((("ref", 0, held),))
            code = self._wait(meas_in, self._missing_meas, meas_where)
            if code != EXIT_OK or self.plant_left:
                return code
            if not agent.publishes_state(k):  # bus.state_every: no neighbour sends this step
                for j in arrived:
                    arrived[j] = True
            agent.sense(k, t)  # the meas of step k is in: it senses at k (no plant faults)
            self.sensed = True
            code = self._wait(inputs_in, self._missing_inputs, self._first_missing)
            if code != EXIT_OK or self.plant_left:
                return code
            agent.act(k, t)
            self.step = k
            self._maybe_health(k)
        self._linger()
        self.exit_reason = "done"
        return EXIT_OK

    def _linger(self) -> None:
        # Answer re-sends of the last step until the plant is done (it may have lost our cmd).
        self.k, self.t = self.steps, self.steps * self.dt
        self.arrived = {}
        self.meas_ok = self.sensed = False
        self.ref_ok = True
        deadline = time.monotonic() + self.opts.step_timeout
        while not self.stop.is_set() and not self.gone("plant", 0) and time.monotonic() < deadline:
            self._handle_lockstep(self.inbox.take(_WAIT_SLICE_S, self.meas_slot))

    def _missing_meas(self) -> str:
        return f"the plant's meas of step {self.k}"

    def _missing_inputs(self) -> str:
        what = []
        late = [j for j, ok in self.arrived.items() if not ok]
        if late:
            what.append(f"the state of step {self.k} from agent(s) {late}")
        if not self.ref_ok:
            what.append(f"the leader's ref of step {self.k}")
        return " and ".join(what)

    def _first_missing(self) -> int:
        """The inbox slot of an input the step still waits for."""
        for j, ok in self.arrived.items():
            if not ok:
                return self.state_slots[j]
        return self.ref_slot

    def _wait(
        self, done: Callable[[], bool], what: Callable[[], str], wait_on: Callable[[], int]
    ) -> int:
        if done():
            return EXIT_OK
        started = time.monotonic()
        while True:
            items = self.inbox.take(_WAIT_SLICE_S, wait_on())
            self._handle_lockstep(items)
            if done():
                return EXIT_OK
            if self.stop.is_set():
                return self._stopped_or(EXIT_STOPPED, "")
            # A take returns on every input: check the peers only once the wait went quiet
            # (a timeout or a liveliness wake) or ran longer than a slice (a flood).
            if items and time.monotonic() - started <= _WAIT_SLICE_S:
                continue
            verdict = self._lockstep_wait_verdict(self.k, self.t, (self,), started, what())
            if verdict is not None:
                return verdict

    def _handle_lockstep(self, items: Iterable[tuple[str, int, bytes]]) -> None:
        node, k, t, peek, c = self.node, self.k, self.t, self.peek, self.counters
        agent = self.agent
        for kind, sender, payload in items:
            if kind == "state":
                fields = peek.parse_state(payload, sender)
                if fields is None:
                    node.receive_state(sender, payload, t)  # rejected and counted there
                    continue
                s = fields[2]
                if s == k:
                    if self.arrived[sender]:
                        c["resent_ignored"] += 1
                        continue
                    if fields[0] <= self.peek_seq.get(sender, -1):
                        node.receive_state(sender, payload, t)  # a replay: rejected there
                        continue
                    self.peek_seq[sender] = fields[0]
                    self.arrived[sender] = True
                    node.receive_state(sender, payload, t)
                elif s == k - 1:
                    c["resent_ignored"] += 1  # a neighbour re-sent its previous step
                elif s < k:
                    node.receive_state(sender, payload, t)  # a replay: the table rejects it
                else:
                    c["unexpected_step"] += 1
            elif kind == "meas":
                fields = peek.parse_meas(payload, sender)
                if fields is None:
                    node.receive_meas(payload, t)  # rejected and counted there
                    continue
                s = fields[2]
                if s == k and not self.meas_ok:
                    self.meas_ok = node.receive_meas(payload, t)
                elif s == k:
                    c["resent_ignored"] += 1
                    if self.sensed and agent.state_step == k:
                        # The plant re-sent the step: our state may be lost.
                        self.pub_state.put(agent.last_state)
                        c["resends"] += 1
                elif s == k - 1 and agent.last_cmd:
                    c["resent_ignored"] += 1
                    if agent.state_step == k - 1:
                        self.pub_state.put(agent.last_state)
                    self.pub_cmd.put(agent.last_cmd)
                    c["resends"] += 1
                elif s < k:
                    node.receive_meas(payload, t)  # a replay: rejected as stale there
                else:
                    c["unexpected_step"] += 1
            else:  # ref
                fields = peek.parse_ref(payload)
                if fields is None:
                    node.receive_ref(payload, t)
                    continue
                s = fields[2]
                if s == k:
                    if self.ref_ok:
                        c["resent_ignored"] += 1
                        continue
                    if fields[0] <= self.peek_seq.get(0, -1):
                        node.receive_ref(payload, t)  # a replay: rejected there
                        continue
                    self.peek_seq[0] = fields[0]
                    self.ref_ok = True
                    node.receive_ref(payload, t)
                elif s == k + 1:
                    # The leader runs a step ahead: used when this agent gets to step k + 1.
                    if self.ref_ahead is None:
                        self.ref_ahead = payload
                    else:
                        c["resent_ignored"] += 1
                elif s == k - 1:
                    c["resent_ignored"] += 1
                elif s < k:
                    node.receive_ref(payload, t)
                else:
                    c["unexpected_step"] += 1

    # -- realtime --------------------------------------------------------------------------

    def run_realtime(self, bus: Bus, t0_ns: int, clock: Callable[[], int]) -> int:
        phase_ns = round(self.opts.phase_s * 1e9)
        loop, k0, start_ns = self.start_realtime(t0_ns, phase_ns, clock)
        node = self.node
        node.set_stamp_window(self.opts.stamp_window)  # one clock: inputs stamped near now
        if k0 > 0:
            # Joining a running swarm (a restart): clean state, then the rejoin trajectory
            # from wherever the vehicle is (firmware_py.agent, docs/controller.md).
            node.controller.reset()

        def step(k_loop: int, _deadline: float) -> bool:
            return self.realtime_step(k0 + k_loop)

        loop.run(step, stop=self.stop.event, start_ns=start_ns)
        # The loop ends at the last step (which an overrun may have skipped) or on a stop.
        if self.stop.is_set() and self.step < self.steps - 1:
            return self._stopped_or(EXIT_STOPPED, f"stopped at step {self.step}")
        self.exit_reason = "done"
        return EXIT_OK

    def realtime_step(self, k: int) -> bool:
        """One period of the real-time loop at loop step ``k``; False after the last step."""
        if k >= self.steps:
            return False
        if k <= self.step:
            return True  # done already: an earlier iteration took a meas of this step
        done = self.agent.step(k, k * self.dt, self.inbox.take())
        if done == NOTHING:
            return True
        if done == END:
            return False
        k = k if done == HELD else done
        self.step = k
        self._maybe_health(k)
        return k < self.steps - 1

    # -- health ----------------------------------------------------------------------------

    def health_counters(self) -> dict[str, int | float]:
        node = self.node
        channels = [*node.channels.values(), node.leader_channel]
        counters: dict[str, Any] = {
            **node.counters(),
            "step": self.step,
            "t": max(self.step, 0) * self.dt,
            "fault_dropped": sum(ch.counters.dropped for ch in channels),
            "inbox_dropped": self.inbox.dropped,
            **self.counters,
        }
        counters["rejected_messages"] = node.rejected_total() + self.counters["unexpected_step"]
        # The measured output (offset removed) and its stamp, for live tracking errors.
        if node.meas_step >= 0:
            counters["meas_t"] = node.meas_stamp
            meas, n = node.controller.meas, self.sc.n
            for a in range(self.sc.m):
                counters[f"y{a}"] = meas[a * n]
        if self.loop is not None:
            counters.update(loop_counters(self.loop.stats))
        return _clean_counters(counters)

    def _maybe_health(self, k: int) -> None:
        now = time.monotonic()
        if now - self.last_health < self.opts.health_period:
            return
        self.last_health = now
        self._publish_health()

    def _publish_health(self) -> None:
        payload = encode_health(
            self.id,
            self.health_seq.next(),
            max(self.step, 0) * self.dt,
            "agent",
            self.health_counters(),
            max(self.step, 0),
        )
        self.pub_health.put(payload)

    def finish(self, bus: Bus, code: int) -> None:
        if self.pub_health is not None:
            self._publish_health()
            time.sleep(0.05)  # let the final health leave before the session closes

    def report(self) -> dict[str, Any]:
        out = super().report()
        out["counters"] = self.health_counters()
        out["rejected_messages"] = out["counters"]["rejected_messages"]
        out["loop"] = loop_counters(self.loop.stats) if self.loop is not None else {}
        out["faults"] = self.faults.counters() if self.faults else {}
        return out


# -- entry points ------------------------------------------------------------------------------


def setup_logging(verbose: bool) -> None:
    logging.basicConfig(
        level=logging.INFO if verbose else logging.WARNING, format="%(name)s: %(message)s"
    )


def run_plant(sc: Scenario, opts: ProcessOptions) -> int:
    return PlantProcess(sc, opts).main()


def run_leader(sc: Scenario, opts: ProcessOptions) -> int:
    return LeaderProcess(sc, opts).main()


def run_agent(
    sc: Scenario, agent_id: int, opts: ProcessOptions, faults: FaultPlan | None = None
) -> int:
    return AgentProcess(sc, agent_id, opts, faults).main()


def read_report(folder: Path, role: str, process_id: int) -> dict[str, Any] | None:
    """A process's final report from ``--out`` (None if it wrote none)."""
    try:
        return json.loads((folder / report_name(role, process_id)).read_text())
    except (OSError, ValueError):
        return None


__all__: Sequence[str] = [
    "ProcessOptions",
    "LockstepInbox",
    "StopFlag",
    "PlantProcess",
    "LeaderProcess",
    "AgentProcess",
    "run_plant",
    "run_leader",
    "run_agent",
    "trace_metrics",
    "options_from_args",
    "add_process_args",
    "read_report",
    "EXIT_OK",
    "EXIT_PEER_GONE",
    "EXIT_TIMEOUT",
    "EXIT_STOPPED",
    "TRACE_NAME",
    "BUS_KEYS",
    "MODES",
    "PARENT_ENV",
]
