"""``swarm run SCENARIO --out DIR``: the whole SITL swarm, one OS process per part, supervised.

Starts the recorder (if ``swarm record`` exists), the plant, the leader and every
agent as separate processes (``python -m tools.cli ROLE ...``), each in its own
process group with its log in DIR/logs/. The launcher's own Zenoh session listens
at ``--listen`` (default tcp/127.0.0.1:7447, a free port if that one is taken):
every part connects there and the peers mesh by gossip; outside sessions (e.g.
``swarm record`` on another terminal) join at the same endpoint.

Agents are packed into agent hosts (``tools.hosts``: one process, one Zenoh session and
one loop for several agents) by ``pack_agents``: as many agents per host as one thread
steps in time at the scenario's rate (``agents_per_host``: 2 at 1 kHz, up to
``AGENTS_PER_HOST`` at low rates); ``--agents-per-process N`` packs N per process, 1
being the field layout (one process per agent). The packing is printed at start
("agents 1-4 in 2 hosts (1-2, 3-4)").

Writes DIR/processes.json ([{role, id, pid, restarts, agents}]: an agent process's
``id`` is its first agent, ``agents`` every agent it hosts) once the processes are started
and again when all are up; shows live progress (simulated time, worst current
tracking error, overruns, dropped messages) from the agents' health messages;
stops everything on Ctrl-C or when a part fails (SIGTERM to each process group,
SIGKILL after ``--grace`` seconds), naming the part and its exit status; and
writes DIR/metrics.json: the keys of ``swarm sim`` computed from the plant's
true states (DIR/trace.npz) plus per-agent ``overruns``, ``loop_jitter_us_p99``,
``rejected_messages`` (in ``agents`` order) and ``processes``.

Realtime: once every part is up the launcher picks t0 = now + ``--start-delay``
on the monotonic clock and hands it to each process on its stdin.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import logging
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from bus import keys
from bus.codec import Decoder
from bus.security import HUB_ROLE, secure_config_entries, warn_if_insecure
from bus.transport import Bus, make_config
from sitl.scenario import Scenario

from .common import (
    Progress,
    add_fault_args,
    add_scenario_args,
    fmt,
    free_port,
    load_scenario,
    metrics_table,
    out_dir,
    write_json,
)
from .hosts import host_name, ids_text
from .processes import (
    EXIT_PEER_GONE,
    MODES,
    PARENT_ENV,
    TRACE_NAME,
    TX_QUEUE_KEY,
    StopFlag,
    read_report,
    tx_queue_batches,
)
from .supervise import RESTART_POLICIES, RestartPolicy
from .vehicles import (
    STAGE_NAME,
    VehicleProc,
    _add_flight_args,
    has_vehicles,
    start_vehicles,
    stop_vehicles,
    vehicle_metrics,
    vehicle_plan,
)

log = logging.getLogger("swarm.run")

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
DEFAULT_SECURE_LISTEN = "tls/127.0.0.1:7447"
# A host steps its agents one after the other in one period, in one Python thread. Measured
# on a 2-core VM (paper case 1, 1 kHz, load 1-5): one host of 4 agents used 0.84 core and
# overran 7-10 % of its periods (worst RMS 7e-5..5e-4); two hosts of 2 overran 0.1 %
# (worst 1e-7..4e-6), as one process per agent does. So a host takes about 2000
# agent-steps a second, and at most 8 agents at low rates (vehicles at 50 Hz).
AGENTS_PER_HOST = 8
HOST_AGENT_STEPS_PER_S = 2000.0
_POLL_S = 0.1


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "run",
        help="run a SITL swarm: one process per part over Zenoh",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_scenario_args(p)
    add_fault_args(p)
    p.add_argument("--out", required=True, help="folder for metrics.json, trace.npz, logs/")
    p.add_argument("--mode", choices=MODES, default=None, help="lockstep (default) or realtime")
    p.add_argument(
        "--listen",
        default=None,
        metavar="ENDPOINT",
        help=f"where outside Zenoh sessions join (default {DEFAULT_LISTEN}, or a "
        "free port if it is taken)",
    )
    p.add_argument("--ns", default=None, help="key namespace (default: the scenario's, or swarm)")
    p.add_argument("--no-record", action="store_true", help="do not start the recorder")
    p.add_argument(
        "--view",
        nargs="?",
        type=int,
        const=8765,
        default=None,
        metavar="PORT",
        help="also start `swarm view`: the swarm live in Foxglove at ws://127.0.0.1:PORT "
        "(default 8765; docs/viewer.md)",
    )
    p.add_argument(
        "--record-decimate",
        type=int,
        default=None,
        metavar="N",
        help="the recorder keeps about every N-th sample of each per-step key (swarm record "
        "--decimate; default 10 in realtime, 1 in lockstep); metrics come from the plant's trace",
    )
    p.add_argument(
        "--startup-timeout", type=float, default=60.0, help="seconds for every part to come up"
    )
    p.add_argument(
        "--step-timeout",
        type=float,
        default=10.0,
        help="lockstep: seconds a part waits for one step's messages",
    )
    p.add_argument(
        "--grace",
        type=float,
        default=5.0,
        help="seconds between SIGTERM and SIGKILL when stopping the parts",
    )
    p.add_argument(
        "--rt-priority",
        type=int,
        default=10,
        metavar="N",
        help="realtime: SCHED_FIFO priority of the plant, leader and agents (best effort; 0: "
        "normal scheduling); the recorder stays at normal priority",
    )
    p.add_argument(
        "--start-delay",
        type=float,
        default=0.5,
        help="realtime: seconds from 'everyone is up' to t0",
    )
    p.add_argument(
        "--secure",
        default=None,
        metavar="DIR",
        help="mutual TLS + access control with the certificates in DIR (`swarm certs DIR`): "
        f"the launcher is the hub (a Zenoh router, default {DEFAULT_SECURE_LISTEN}), every "
        "part a client with its own certificate",
    )
    p.add_argument(
        "--restart",
        choices=RESTART_POLICIES,
        default="no",
        help="on-failure: restart an agent that crashed (realtime; it rejoins with a clean "
        "state); no (default): a crash stops the run",
    )
    p.add_argument(
        "--agents-per-process",
        type=int,
        default=None,
        metavar="N",
        help="agents per agent process (an agent host: one session and one loop for N agents);"
        " 1 is the field layout, one process per agent. Default: packed to fit the machine "
        "(as many per host as one thread steps in time at the scenario's rate: 2 at 1 kHz, "
        f"at most {AGENTS_PER_HOST})",
    )
    p.add_argument("--json", action="store_true", help="print metrics.json instead of the table")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    add_run_args(p)
    p.set_defaults(func=run)


# -- endpoints ---------------------------------------------------------------------------------


def split_endpoint(endpoint: str) -> tuple[str, str, int]:
    """``tcp/127.0.0.1:7447`` -> ("tcp", "127.0.0.1", 7447)."""
    proto, sep, rest = endpoint.partition("/")
    host, colon, port = rest.rpartition(":")
    if not sep or not colon or not port.isdigit() or not host:
        raise ValueError(f"--listen {endpoint!r}: expected PROTO/HOST:PORT, e.g. {DEFAULT_LISTEN}")
    return proto, host.strip("[]"), int(port)


def port_is_free(host: str, port: int) -> bool:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def _endpoint(proto: str, host: str, port: int) -> str:
    return f"{proto}/[{host}]:{port}" if ":" in host else f"{proto}/{host}:{port}"


# -- packing -----------------------------------------------------------------------------------


def agents_per_host(dt: float) -> int:
    """How many agents one host steps in time at control period ``dt`` (1 kHz: 2)."""
    return max(1, min(AGENTS_PER_HOST, int(HOST_AGENT_STEPS_PER_S * dt + 1e-9)))


def pack_agents(
    ids: Sequence[int],
    per_process: int | None = None,
    cores: int | None = None,
    dt: float | None = None,
) -> list[list[int]]:
    """The agents of each agent process, in ``ids`` order (contiguous, balanced).

    ``per_process`` N: ceil(len / N) processes. Default with the control period ``dt``:
    ceil(len / ``agents_per_host(dt)``) hosts (1 kHz: hosts of 2; 500 Hz: of 4), since a
    host's one thread must step all its agents every period. Without ``dt``: hosts =
    ceil(len / ``AGENTS_PER_HOST``), at most ``cores - 1`` and at least 1. Fewer processes
    cost less CPU (one interpreter, one session, one set of wake-ups), as long as a
    host's period is not full.
    """
    ids = list(ids)
    if not ids:
        return []
    if per_process is not None:
        if per_process < 1:
            raise ValueError(f"--agents-per-process must be >= 1, got {per_process}")
        hosts = -(-len(ids) // per_process)
    elif dt is not None:
        hosts = -(-len(ids) // agents_per_host(dt))
    else:
        cores = cores if cores is not None else (os.cpu_count() or 1)
        hosts = max(1, min(-(-len(ids) // AGENTS_PER_HOST), cores - 1))
    hosts = min(hosts, len(ids))
    base, extra = divmod(len(ids), hosts)
    out, start = [], 0
    for h in range(hosts):
        size = base + (1 if h < extra else 0)
        out.append(ids[start : start + size])
        start += size
    return out


def packing_text(packs: Sequence[Sequence[int]]) -> str:
    """``[[1, 2, 3, 4]]`` -> "agents 1-4 in 1 host"; one per process -> "... 4 processes"."""
    ids = [i for p in packs for i in p]
    if all(len(p) == 1 for p in packs):
        return f"agents {ids_text(ids)} in {len(packs)} process{'es' if len(packs) > 1 else ''}"
    groups = ", ".join(ids_text(p) for p in packs)
    n = len(packs)
    return f"agents {ids_text(ids)} in {n} host{'s' if n > 1 else ''}" + (
        f" ({groups})" if n > 1 else ""
    )


# -- parts -------------------------------------------------------------------------------------


@dataclass
class Part:
    role: str
    id: int
    argv: list[str]
    log_path: Path
    proc: subprocess.Popen | None = None
    exit_code: int | None = None
    stopped_by_us: bool = False
    cpu_s: float | None = None  # user + system CPU seconds, known once reaped
    log_file: IO[bytes] | None = field(default=None, repr=False)
    restarts: int = 0
    agents: list[int] = field(default_factory=list)  # an agent process: every agent it hosts

    @property
    def name(self) -> str:
        return host_name(self.agents or [self.id]) if self.role == "agent" else self.role

    def tokens(self) -> list[tuple[str, int]]:
        """The liveliness tokens this part declares (a host: one per hosted agent)."""
        if self.role == "agent" and self.agents:
            return [("agent", i) for i in self.agents]
        return [(self.role, self.id)]

    @property
    def pid(self) -> int:
        return self.proc.pid if self.proc is not None else -1

    def describe_exit(self) -> str:
        code = self.exit_code
        if code is None:
            return "still running"
        if code < 0:
            try:
                return f"was killed by {signal.Signals(-code).name}"
            except ValueError:
                return f"was killed by signal {-code}"
        return f"exited with status {code}"

    def log_tail(self, lines: int = 6) -> str:
        try:
            text = self.log_path.read_text(errors="replace").strip().splitlines()
        except OSError:
            return ""
        return "\n".join(f"    {line}" for line in text[-lines:])


def recorder_available() -> bool:
    try:
        return importlib.util.find_spec("tools.record") is not None
    except (ImportError, ValueError):
        return False


class Launcher:
    """Starts, watches and stops the parts of one run (``run`` is the whole lifecycle)."""

    def __init__(self, sc: Scenario, args: argparse.Namespace) -> None:
        self.sc = sc
        self.args = args
        self.out = out_dir(args.out)
        self.logs = out_dir(self.out / "logs")
        self.mode = args.mode or sc.bus.get("mode", "lockstep")
        if self.mode not in MODES:
            raise ValueError(f"mode {self.mode!r}: must be one of {MODES} (--mode or bus.mode)")
        self.ns = keys.validate_ns(args.ns or sc.bus.get("ns", keys.DEFAULT_NS))
        self.parts: list[Part] = []
        # Written by on_health on Zenoh's threads, read on the main thread: only under
        # health_lock (the decoder's counters too). Readers take health_snapshot().
        self.health: dict[int, dict[str, Any]] = {}
        self.health_lock = threading.Lock()
        self.health_decoder = Decoder(sc.n, sc.m)
        self.leader_ref = sc.leader()
        self.stop = StopFlag()
        self.listen = ""
        self.recorder = False
        self.secure = Path(args.secure) if getattr(args, "secure", None) else None
        self.restart_policy = RestartPolicy(getattr(args, "restart", "no") or "no")
        self.restart_policy.check_mode(self.mode)
        self.t0_ns: int | None = None  # realtime: handed again to a restarted part

    # -- command lines -------------------------------------------------------------------------

    def _common_args(self, child_listen: list[str]) -> list[str]:
        a = self.args
        argv = [a.scenario]
        for expr in a.overrides:
            argv += ["--set", expr]
        argv += [
            "--mode",
            self.mode,
            "--ns",
            self.ns,
            "--connect",
            self.listen,
            "--out",
            str(self.out),
            "--startup-timeout",
            str(a.startup_timeout),
            "--step-timeout",
            str(a.step_timeout),
        ]
        for ep in child_listen:
            argv += ["--listen", ep]
        if self.mode == "realtime":
            argv += ["--t0", "-"]
            if a.rt_priority:
                argv += ["--rt-priority", str(a.rt_priority)]
        if self.recorder:
            argv += ["--wait-for", "recorder"]
        if self.secure is not None:
            argv += ["--secure", str(self.secure)]
        return argv

    def _fault_args(self) -> list[str]:
        a, argv = self.args, []
        for flag, value in (("--latency", a.latency), ("--jitter", a.jitter), ("--loss", a.loss)):
            if value is not None:
                argv += [flag, str(value)]
        return argv + ["--jitter-model", a.jitter_model, "--seed", str(a.seed)]

    def build_parts(self) -> None:
        proto, host, _port = split_endpoint(self.listen)
        loopback = host in ("127.0.0.1", "localhost", "::1")
        # Secure parts are clients of the hub and listen nowhere.
        child_listen = [] if loopback or self.secure else [_endpoint(proto, host, 0)]
        py = [sys.executable, "-m", "tools.cli"]
        common = self._common_args(child_listen)
        plant_args = list(common)
        if self.mode == "realtime" and self.args.rt_priority:
            # The plant is the physics clock: it outranks the agents when the CPUs are short.
            k = plant_args.index("--rt-priority")
            plant_args[k + 1] = str(self.args.rt_priority + 1)
        if self.recorder:
            rec = [*py, "record", self.args.scenario]
            for expr in self.args.overrides:
                rec += ["--set", expr]
            rec += ["--out", str(self.out), "--connect", self.listen, "--ns", self.ns]
            rec += ["--decimate", str(self.record_decimate())]
            for ep in child_listen:
                rec += ["--listen", ep]
            if self.secure is not None:
                rec += ["--secure", str(self.secure)]
            self.parts.append(Part("recorder", 0, rec, self.logs / "recorder.log"))
        if getattr(self.args, "view", None) is not None:
            view = [*py, "view", self.args.scenario]
            for expr in self.args.overrides:
                view += ["--set", expr]
            view += ["--connect", self.listen, "--ns", self.ns, "--port", str(self.args.view)]
            view += ["--logs", str(self.logs)]
            if self.secure is not None:
                view += ["--secure", str(self.secure)]
            self.parts.append(Part("viewer", 0, view, self.logs / "viewer.log"))
        self.parts.append(Part("plant", 0, [*py, "plant", *plant_args], self.logs / "plant.log"))
        leader_args = list(common)
        if self.mode == "realtime" and self.args.rt_priority:
            # Below the agents: the reference is smooth and stamped (agents predict it to
            # their own time) and sent every 10 ms, so it costs little RT bandwidth; but as
            # SCHED_OTHER it stalled up to 0.5 s behind other work, and agents then hold.
            k = leader_args.index("--rt-priority")
            leader_args[k + 1] = str(max(1, self.args.rt_priority - 1))
        self.parts.append(
            Part("leader", 0, [*py, "leader", *leader_args], self.logs / "leader.log")
        )
        for ids in self.packing():
            arg = ",".join(map(str, ids))
            argv = [*py, "agent", *common, "--id", arg, *self._fault_args()]
            log_name = (
                f"agent-{ids[0]}.log"
                if len(ids) == 1
                else f"agents-{ids_text(ids).replace(',', '_')}.log"
            )
            self.parts.append(Part("agent", ids[0], argv, self.logs / log_name, agents=ids))

    hosts_agents = True  # False: one process per agent whatever the flag (vehicle agents)

    def packing(self) -> list[list[int]]:
        """The agents of each agent process (``pack_agents``; ``--agents-per-process``)."""
        per = getattr(self.args, "agents_per_process", None)
        if not self.hosts_agents:
            per = 1
        return pack_agents(self.sc.agent_ids, per, dt=self.sc.dt)

    def record_decimate(self) -> int:
        """Realtime: 10, so the recorder's share of CPU stays small; lockstep: every sample."""
        n = self.args.record_decimate
        return n if n is not None else (10 if self.mode == "realtime" else 1)

    # -- lifecycle -----------------------------------------------------------------------------

    def open_bus(self) -> Bus:
        """The launcher's session at --listen (the swarm's entry point)."""
        requested = self.args.listen or self.sc.bus.get("listen")
        if isinstance(requested, list):
            requested = requested[0] if requested else None
        endpoint = requested or (DEFAULT_SECURE_LISTEN if self.secure else DEFAULT_LISTEN)
        proto, host, port = split_endpoint(endpoint)
        if self.secure is not None and proto != "tls":
            raise ValueError(f"--secure needs a tls/HOST:PORT --listen endpoint, not {endpoint!r}")
        if requested is None and not port_is_free(host, port):
            port = free_port(host)
            fallback = _endpoint(proto, host, port)
            print(
                f"swarm run: {endpoint} is taken; listening on {fallback} instead", file=sys.stderr
            )
            endpoint = fallback
        self.listen = endpoint
        bus = Bus(self.hub_config(endpoint), ns=self.ns)
        try:
            bus.open()
        except Exception as exc:  # zenoh.ZError
            raise ValueError(f"cannot listen on {endpoint}: {exc}") from exc
        return bus

    def hub_config(self, endpoint: str) -> Any:
        """Insecure: a peer the parts mesh through. Secure: the hub, a router holding the ACL."""
        if self.secure is None:
            warning = warn_if_insecure([endpoint])
            if warning:
                print(f"swarm run: {warning}", file=sys.stderr)
            return make_config(listen=[endpoint])
        entries = secure_config_entries(
            self.secure, HUB_ROLE, self.ns, HUB_ROLE, None, list(self.sc.agent_ids)
        )
        if self.mode == "lockstep":
            _grant_leader_tick(entries["access_control"], self.ns, self.sc.agent_ids[0])
        # The hub forwards every agent's messages of a step in one burst (from a host: all
        # at once) to each subscriber's link: a TX queue for that burst, as the plant's.
        entries[TX_QUEUE_KEY] = tx_queue_batches(len(self.sc.agent_ids))
        return make_config(mode="router", listen=[endpoint], extra=entries)

    def spawn(self) -> None:
        for part in self.parts:
            self._start(part)
        self.write_processes()

    def _start(self, part: Part) -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1", **{PARENT_ENV: str(os.getpid())})
        stdin = subprocess.PIPE if self.mode == "realtime" else subprocess.DEVNULL
        # A restarted part appends to its log, after the crashed run's last words.
        part.log_file = open(part.log_path, "ab" if part.restarts else "wb")  # noqa: SIM115 - closed in reap()
        boost = None
        if part.restarts and self.mode == "realtime" and self.args.rt_priority:
            # A restart starts while the swarm's realtime parts fill the CPUs: let its start-up
            # (imports, session) run below them but above everything else.
            boost = max(1, self.args.rt_priority - 1)
        part.proc = subprocess.Popen(
            part.argv,
            stdin=stdin if part.role not in ("recorder", "viewer") else subprocess.DEVNULL,
            stdout=part.log_file,
            stderr=subprocess.STDOUT,
            env=env,
            start_new_session=True,
            preexec_fn=(lambda: _try_fifo(boost)) if boost else None,
        )

    def restart(self, part: Part) -> None:
        """Start a crashed part again (``--restart on-failure``); it joins at the current step."""
        old_pid, code, how = part.pid, part.exit_code, part.describe_exit()
        if part.log_file is not None:
            part.log_file.write(f"\n--- swarm run: {how}: restarting\n".encode())
            part.log_file.close()
        part.restarts += 1
        part.exit_code = None
        part.stopped_by_us = False
        self._start(part)
        self.restart_policy.restarted(part.role, part.id, old_pid, part.pid, code)
        print(
            f"swarm run: {part.name} (pid {old_pid}) {how}; restarted as pid "
            f"{part.pid} ({part.restarts}/{self.restart_policy.max_restarts})",
            file=sys.stderr,
        )
        if self.t0_ns is not None:
            self._hand_t0(part, self.t0_ns)
        self.write_processes()

    def write_processes(self) -> None:
        write_json(
            self.out / "processes.json",
            [
                {
                    "role": p.role,
                    "id": p.id,
                    "pid": p.pid,
                    "restarts": p.restarts,
                    **({"agents": p.agents} if p.agents else {}),
                }
                for p in self.parts
            ],
        )

    def poll(self) -> list[Part]:
        """Parts that exited since the last poll (reaped here, with their CPU time)."""
        ended = []
        for part in self.parts:
            if part.exit_code is None and part.proc is not None:
                code = self._reap(part, block=False)
                if code is not None:
                    ended.append(part)
        return ended

    @staticmethod
    def _reap(part: Part, block: bool) -> int | None:
        # wait4 instead of Popen.poll: the same exit status plus the child's CPU time.
        proc = part.proc
        assert proc is not None
        if proc.returncode is None:
            try:
                pid, status, usage = os.wait4(proc.pid, 0 if block else os.WNOHANG)
            except ChildProcessError:  # reaped elsewhere
                proc.wait()
            else:
                if pid == 0:
                    return None
                proc.returncode = os.waitstatus_to_exitcode(status)
                part.cpu_s = usage.ru_utime + usage.ru_stime
        part.exit_code = proc.returncode
        return part.exit_code

    def running(self) -> list[Part]:
        return [p for p in self.parts if p.exit_code is None]

    def stop_all(self, parts: list[Part] | None = None) -> None:
        """SIGTERM every running part's process group, SIGKILL what is left after the grace."""
        targets = [
            p for p in (parts if parts is not None else self.running()) if p.exit_code is None
        ]
        for part in targets:
            part.stopped_by_us = True
            _signal_group(part.pid, signal.SIGTERM)
        deadline = time.monotonic() + self.args.grace
        while any(p.exit_code is None for p in targets) and time.monotonic() < deadline:
            time.sleep(0.05)
            self.poll()
        for part in targets:
            if part.exit_code is None:
                log.warning(
                    "%s (pid %d) ignored SIGTERM for %.1f s: SIGKILL",
                    part.name,
                    part.pid,
                    self.args.grace,
                )
                _signal_group(part.pid, signal.SIGKILL)
        for part in targets:
            if part.proc is not None and part.exit_code is None:
                self._reap(part, block=True)
            # Anything else left in the group (a grandchild) goes too.
            _signal_group(part.pid, signal.SIGKILL)

    def reap(self) -> None:
        for part in self.parts:
            if part.proc is not None and part.exit_code is None:
                self._reap(part, block=True)
            if part.log_file is not None:
                part.log_file.close()
                part.log_file = None

    # -- health and progress -------------------------------------------------------------------

    def on_health(self, key: str, payload: bytes) -> None:
        """An agent's health message (called on Zenoh's threads, possibly two at once)."""
        parsed = keys.parse(key, self.ns)
        if parsed is None:
            return
        with self.health_lock:
            msg = self.health_decoder.decode_health(payload, parsed[1])
            if msg is not None and msg.role == "agent":
                self.health[parsed[1]] = msg.counters

    def health_snapshot(self) -> dict[int, dict[str, Any]]:
        """A copy of the latest health counters per agent, safe to iterate on any thread."""
        with self.health_lock:
            return dict(self.health)

    def startup_text(self) -> str:
        """What the progress line shows while the parts come up ("" shows nothing)."""
        return ""

    def progress_text(self) -> tuple[float, str]:
        sc, n, m = self.sc, self.sc.n, self.sc.m
        health = self.health_snapshot()
        if not health:
            return 0.0, "waiting for health messages"
        t = min(h.get("t", 0.0) for h in health.values())
        ref = [0.0] * (m * (n + 1))
        worst = 0.0
        for h in health.values():
            if "meas_t" not in h:
                continue
            self.leader_ref.derivatives(float(h["meas_t"]), ref)
            err = math.sqrt(sum((h.get(f"y{a}", 0.0) - ref[a * (n + 1)]) ** 2 for a in range(m)))
            worst = max(worst, err)
        overruns = sum(int(h.get("overruns", 0)) for h in health.values())
        dropped = sum(
            int(h.get("rejected_messages", 0))
            + int(h.get("fault_dropped", 0))
            + int(h.get("inbox_dropped", 0))
            for h in health.values()
        )
        return t, (
            f"t={t:6.3f}s  worst |y-y0|={fmt(worst)}  overruns={overruns}  "
            f"dropped={dropped}  ({len(health)}/{len(sc.agent_ids)} agents)"
        )

    # -- the run -------------------------------------------------------------------------------

    def run(self) -> int:
        self.recorder = not self.args.no_record and recorder_available()
        if not self.args.no_record and not self.recorder:
            print(
                "swarm run: warning: no `swarm record` (tools/record.py): not recording",
                file=sys.stderr,
            )
        with self.stop, self.open_bus() as bus:
            bus.subscribe(keys.all_agent_health(self.ns), self.on_health)
            watcher = bus.watch_liveliness()
            self.build_parts()
            if not self.args.json:
                packs = [p.agents for p in self.parts if p.role == "agent"]
                print(f"swarm run: {packing_text(packs)}", file=sys.stderr)
            try:
                self.spawn()
                code = self.supervise(watcher)
            except BaseException:
                self.stop_all()
                raise
            finally:
                self.reap()
        self.write_processes()
        if code == 0:
            return self.finish()
        return code

    def supervise(self, watcher: Any) -> int:
        sc, args = self.sc, self.args
        started = time.monotonic()
        up = False
        plant_done = False
        plant_done_at = 0.0
        progress = None if (args.quiet or args.json) else Progress(f"run {sc.name} ({self.mode})")
        expected = [token for p in self.parts for token in p.tokens()]
        while True:
            self.poll()
            failed = [p for p in self.parts if p.exit_code not in (None, 0) and not p.stopped_by_us]
            if failed and up and not plant_done:
                failed = self._restart_or_keep(failed)
            failed = [p for p in failed if not self.tolerate(p)]
            self._note_back(watcher)
            if failed:
                if progress is not None:
                    progress.done()
                return self.fail(failed)
            if self.stop.is_set():
                if progress is not None:
                    progress.done()
                print(
                    f"swarm run: {self.stop.signal_name or 'interrupted'}: stopping every part",
                    file=sys.stderr,
                )
                self.stop_all()
                return 130
            if not up:
                alive = watcher.alive()
                missing = [
                    p
                    for p in self.parts
                    if p.exit_code is None and any(t not in alive for t in p.tokens())
                ]
                if all(r in alive or self._exited_ok(r) for r in expected) or not missing:
                    up = True
                    self.write_processes()
                    if self.mode == "realtime":
                        self.hand_over_t0()
                elif time.monotonic() - started > args.startup_timeout:
                    names = ", ".join(p.name for p in missing)
                    print(
                        f"swarm run: start-up: {names} not up after {args.startup_timeout:g} s "
                        f"(logs in {self.logs})",
                        file=sys.stderr,
                    )
                    self.stop_all()
                    return 1
            if not plant_done and self.run_complete():
                plant_done, plant_done_at = True, time.monotonic()
            if plant_done:
                rest = self.running()
                if not rest:
                    break
                if time.monotonic() - plant_done_at > args.grace:
                    # The run is complete; whatever still runs (e.g. the recorder) is stopped.
                    self.stop_all(rest)
                    break
            elif progress is not None and up:
                t, text = self.progress_text()
                progress(min(t, sc.duration), sc.duration, text)
            elif progress is not None:
                text = self.startup_text()
                if text:
                    progress(0.0, sc.duration, text)
            time.sleep(_POLL_S)
        if progress is not None:
            t, text = self.progress_text()
            progress(sc.duration, sc.duration, text)
            progress.done()
        late = [
            p
            for p in self.parts
            if p.exit_code not in (0, None) and not p.stopped_by_us and not self.tolerate(p)
        ]
        if late:
            return self.fail(late)
        return 0

    def _restart_or_keep(self, failed: list[Part]) -> list[Part]:
        """Restart what the policy allows; returns the failures that stop the run."""
        policy, keep = self.restart_policy, []
        for part in failed:
            if policy.should_restart(part.role, part.id, part.exit_code):
                self.restart(part)
            else:
                keep.append(part)
        return keep

    def _note_back(self, watcher: Any) -> None:
        pending = self.restart_policy.pending()
        if not pending:
            return
        alive = watcher.alive()
        for record in pending:
            if (record.role, record.id) in alive:
                self.restart_policy.back(record)
                print(
                    f"swarm run: {record.role} {record.id} back after {record.back_after_s:.2f} s",
                    file=sys.stderr,
                )

    def run_complete(self) -> bool:
        """The run's work is done (the plant finished): what still runs is then stopped."""
        return self._part("plant").exit_code == 0

    def tolerate(self, part: Part) -> bool:
        """Whether a part that failed by itself leaves the others running (vehicle runs; a
        viewer, which is only a window on the swarm)."""
        if part.role == "viewer":
            if not getattr(part, "tolerated_note", False):
                part.tolerated_note = True
                print(
                    f"swarm run: viewer (pid {part.pid}) {part.describe_exit()}; the swarm runs on",
                    file=sys.stderr,
                )
            return True
        return False

    def _exited_ok(self, role_id: tuple[str, int]) -> bool:
        return any(role_id in p.tokens() and p.exit_code == 0 for p in self.parts)

    def _part(self, role: str, ident: int = 0) -> Part:
        return next(p for p in self.parts if p.role == role and p.id == ident)

    def hand_over_t0(self) -> None:
        t0_ns = time.monotonic_ns() + round(self.args.start_delay * 1e9)
        self.t0_ns = t0_ns
        for part in self.parts:
            self._hand_t0(part, t0_ns)

    @staticmethod
    def _hand_t0(part: Part, t0_ns: int) -> None:
        if part.proc is not None and part.proc.stdin is not None:
            try:
                part.proc.stdin.write(f"{t0_ns}\n".encode())
                part.proc.stdin.close()
            except OSError:  # it already died; poll() will say so
                pass

    def fail(self, failed: list[Part]) -> int:
        # The cause first: a part that went away by itself, before those that noticed it.
        failed.sort(key=lambda p: p.exit_code == EXIT_PEER_GONE)
        first = failed[0]
        self.stop_all()
        lines = [
            f"swarm run: {first.name} (pid {first.pid}) {first.describe_exit()}; stopped every part"
        ]
        tail = first.log_tail()
        if tail:
            lines.append(f"  last lines of {first.log_path}:\n{tail}")
        for p in failed[1:]:
            lines.append(f"  then {p.name} (pid {p.pid}) {p.describe_exit()}")
        print("\n".join(lines), file=sys.stderr)
        return 1

    def finish(self) -> int:
        sc, args = self.sc, self.args
        trace_path = self.out / TRACE_NAME
        # The plant computed the metrics from its streamed trace (sitl/tracefile.py) and
        # wrote them with the trace; the launcher adds what the other parts know, and never
        # loads the trace (an hour of it is ~1 GB).
        try:
            base = json.loads((self.out / "metrics.json").read_text())
            if not trace_path.exists():
                raise OSError(f"no {trace_path}")
        except (OSError, ValueError) as exc:
            print(f"swarm run: the plant wrote no usable trace/metrics: {exc}", file=sys.stderr)
            return 1
        for key in ("dt", "wall_s", "plant"):
            base.pop(key, None)
        plant = read_report(self.out, "plant", 0) or {}
        agents = {i: read_report(self.out, "agent", i) or {} for i in sc.agent_ids}
        health = self.health_snapshot()
        counters = {i: (r.get("counters") or health.get(i, {})) for i, r in agents.items()}
        loops = {i: r.get("loop") or {} for i, r in agents.items()}
        wall = float(plant.get("wall_s") or 0.0)
        extra = {
            "dt": sc.dt,
            "wall_s": wall,
            "realtime_factor": (base["steps"] * sc.dt) / wall if wall > 0 else None,
            "per_agent": {str(i): counters[i] for i in sc.agent_ids},
            "overruns": [int(loops[i].get("overruns", 0)) for i in sc.agent_ids],
            "loop_jitter_us_p99": [loops[i].get("loop_jitter_us_p99") for i in sc.agent_ids],
            "rejected_messages": [
                int(counters[i].get("rejected_messages", 0)) for i in sc.agent_ids
            ],
            "plant": {
                "counters": plant.get("counters", {}),
                "rejected_messages": plant.get("rejected_messages"),
                "loop": plant.get("loop", {}),
            },
            "processes": [
                {
                    "role": p.role,
                    "id": p.id,
                    "pid": p.pid,
                    "exit_code": p.exit_code,
                    "cpu_s": p.cpu_s,
                    "restarts": p.restarts,
                    **({"agents": p.agents} if p.agents else {}),
                }
                for p in self.parts
            ],
            "restarts": self.restart_policy.summary(),
            "secure": self.secure is not None,
            "faults": {str(i): agents[i].get("faults", {}) for i in sc.agent_ids},
            "recorded": self.recorder,
            "record_decimate": self.record_decimate() if self.recorder else None,
            "listen": self.listen,
            "ns": self.ns,
            "overrides": list(args.overrides),
            "seed": args.seed,
        }
        metrics = {**base, **extra}
        write_json(self.out / "metrics.json", metrics)
        if args.json:
            print(json.dumps(metrics, indent=2))
        else:
            print(metrics_table(metrics))
            print(
                f"overruns {metrics['overruns']}, rejected messages "
                f"{metrics['rejected_messages']}, wall {wall:.1f} s"
            )
            print(f"wrote {self.out}/metrics.json, {trace_path.name}, processes.json, logs/")
        return 0


def _grant_leader_tick(acl: dict[str, Any], ns: str, tick_id: int) -> None:
    """Let the leader read its lockstep step tick (the plant's meas of the first agent).

    ``bus.security.grants`` gives the leader no reads (in realtime it needs none).
    """
    tick = keys.plant_meas(ns, tick_id)
    rules = [
        {
            "id": "leader-tick-sub",
            "permission": "allow",
            "flows": ["ingress"],
            "messages": ["declare_subscriber"],
            "key_exprs": [tick],
        },
        {
            "id": "leader-tick-recv",
            "permission": "allow",
            "flows": ["egress"],
            "messages": ["put"],
            "key_exprs": [tick],
        },
    ]
    acl["rules"].extend(rules)
    policy = next(p for p in acl["policies"] if p["id"] == "leader-policy")
    policy["rules"].extend(r["id"] for r in rules)


def _try_fifo(priority: int) -> None:
    # In the child before exec: best effort, never fails the spawn.
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError):
        pass


def _signal_group(pid: int, sig: int) -> None:
    if pid <= 0:
        return
    try:
        os.killpg(pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


# -- swarm run with vehicles ------------------------------------------------------------------


def add_run_args(p: argparse.ArgumentParser) -> None:
    """The vehicle flags of ``swarm run``."""
    g = p.add_argument_group("vehicles (scenarios with a [vehicles] table)")
    g.add_argument(
        "--vehicles",
        default=None,
        metavar="CONN,...",
        help="fly these running vehicles (one MAVLink connection per agent, in [[agents]] "
        "order) instead of starting the built-in vehicle SITLs",
    )
    _add_flight_args(g)


def uses_vehicles(sc: Scenario, args: argparse.Namespace) -> bool:
    return has_vehicles(sc) or bool(getattr(args, "vehicles", None))


def parse_vehicles(text: str, ids: Sequence[int]) -> list[str]:
    conns = [c.strip() for c in text.split(",") if c.strip()]
    if len(conns) != len(ids):
        raise ValueError(
            f"--vehicles lists {len(conns)} connection(s) for {len(ids)} agents "
            f"(one per agent, in [[agents]] order: {', '.join(map(str, ids))})"
        )
    return conns


class VehicleLauncher(Launcher):
    """``swarm run`` for vehicles: SITLs (or ``--vehicles``), recorder, leader, agents; no plant."""

    hosts_agents = False  # each vehicle agent owns its MAVLink link: one per process

    def __init__(self, sc: Scenario, args: argparse.Namespace) -> None:
        mode = args.mode or sc.bus.get("mode")
        if mode not in (None, "realtime"):
            raise ValueError(f"vehicles fly in realtime: --mode {mode} is not possible")
        args.mode = "realtime"
        super().__init__(sc, args)
        self.plan = vehicle_plan(sc)
        self.builtin = not getattr(args, "vehicles", None)
        self.conns: list[str] = []
        if not self.builtin:
            self.conns = parse_vehicles(args.vehicles, sc.agent_ids)
        elif any(self.plan.vehicles[i].conn for i in sc.agent_ids):
            missing = [i for i in sc.agent_ids if not self.plan.vehicles[i].conn]
            if missing:
                raise ValueError(f"agents {missing} have no vehicle.conn (give all, or none)")
            self.builtin = False
            self.conns = [str(self.plan.vehicles[i].conn) for i in sc.agent_ids]
        self.sims: list[VehicleProc] = []
        self.tolerated: dict[tuple[str, int, int], str] = {}
        # A vehicle agent is up once its vehicle is in the air: a cold EKF start, arming and
        # the climb all come before its liveliness.
        climb_s = 3.0 * (args.takeoff if args.takeoff is not None else self.plan.takeoff_m)
        args.startup_timeout = max(
            args.startup_timeout, self.plan.connect_timeout_s + climb_s + 30.0
        )

    def startup_text(self) -> str:
        stages = []
        for i in self.sc.agent_ids:
            try:
                stage = (self.logs / STAGE_NAME.format(id=i)).read_text().strip()
            except OSError:
                stage = "connecting"
            stages.append(f"{i}: {stage}")
        return "vehicles " + " | ".join(stages)

    def build_parts(self) -> None:
        super().build_parts()
        a = self.args
        self.parts = [p for p in self.parts if p.role != "plant"]
        conn = dict(zip(self.sc.agent_ids, self.conns, strict=True))
        for part in self.parts:
            if part.role != "agent":
                continue
            part.argv += ["--mavlink", conn[part.id]]
            if a.arm or self.builtin:
                part.argv.append("--arm")
            if a.takeoff is not None:
                part.argv += ["--takeoff", str(a.takeoff)]
            if a.no_land:
                part.argv.append("--no-land")

    def run(self) -> int:
        try:
            if self.builtin:
                # The vehicles are the physics: one level above the agents, like the plant.
                rt = self.args.rt_priority + 1 if self.args.rt_priority else None
                self.sims = start_vehicles(self.sc, self.plan, self.args.overrides, self.logs, rt)
                self.conns = [vp.conn for vp in self.sims]
            return super().run()
        finally:
            stop_vehicles(self.sims)

    def write_processes(self) -> None:
        super().write_processes()
        if not self.sims:
            return
        from .common import write_json

        path = self.out / "processes.json"
        rows = json.loads(path.read_text())
        rows += [
            {"role": "vehicle", "id": vp.agent_id, "pid": vp.proc.pid, "conn": vp.conn}
            for vp in self.sims
        ]
        write_json(path, rows)

    def run_complete(self) -> bool:
        # Done when every agent has exited (landed, or failed: its vehicle is in failsafe).
        return all(p.exit_code is not None for p in self.parts if p.role == "agent")

    def tolerate(self, part: Any) -> bool:
        # The others are in the air: a failed part is named, never a reason to stop them.
        key = (part.role, part.id, part.pid)
        if key not in self.tolerated:
            self.tolerated[key] = part.describe_exit()
            print(
                f"swarm run: {part.name} (pid {part.pid}) {part.describe_exit()}; the other "
                "vehicles fly on",
                file=sys.stderr,
            )
        return True

    def finish(self) -> int:
        from .common import fmt, write_json
        from .processes import read_report

        sc = self.sc
        agents = {i: read_report(self.out, "agent", i) or {} for i in sc.agent_ids}
        counters = {i: (r.get("counters") or self.health.get(i, {})) for i, r in agents.items()}
        loops = {i: r.get("loop") or {} for i, r in agents.items()}
        failed = [
            {"role": p.role, "id": p.id, "pid": p.pid, "exit": p.describe_exit()}
            for p in self.parts
            if p.exit_code not in (0, None) and not p.stopped_by_us
        ]
        extra = {
            "dt": sc.dt,
            "vehicles": [
                {
                    "agent": i,
                    "conn": c,
                    "autopilot": (agents[i].get("vehicle") or {}).get("autopilot"),
                    "landed": (agents[i].get("vehicle") or {}).get("landed"),
                    "time_rate": (agents[i].get("vehicle") or {}).get("time_rate"),
                    "exit_code": agents[i].get("exit_code"),
                }
                for i, c in zip(sc.agent_ids, self.conns, strict=True)
            ],
            "builtin_sitl": self.builtin,
            "per_agent": {str(i): counters[i] for i in sc.agent_ids},
            "overruns": [int(loops[i].get("overruns", 0)) for i in sc.agent_ids],
            "loop_jitter_us_p99": [loops[i].get("loop_jitter_us_p99") for i in sc.agent_ids],
            "rejected_messages": [
                int(counters[i].get("rejected_messages", 0)) for i in sc.agent_ids
            ],
            "processes": [
                {"role": p.role, "id": p.id, "pid": p.pid, "exit_code": p.exit_code}
                for p in self.parts
            ],
            "failed_parts": failed,
            "recorded": self.recorder,
            "listen": self.listen,
            "ns": self.ns,
            "overrides": list(self.args.overrides),
        }
        metrics = vehicle_metrics(sc, self.plan, self.out, self.mode, extra)
        write_json(self.out / "metrics.json", metrics)
        if self.args.json:
            print(json.dumps(metrics, indent=2))
        else:
            print(f"{sc.name} (vehicles, {self.mode}): window {metrics['window']}")
            print("agent  rms_tracking  rms_direct  max_abs_u  landed")
            for k, i in enumerate(sc.agent_ids):
                print(
                    f"{i:>5}  {fmt(metrics['rms_tracking'][k]):>12}  "
                    f"{fmt(metrics['rms_direct'][k]):>10}  {fmt(metrics['max_abs_u'][k]):>9}  "
                    f"{extra['vehicles'][k]['landed']}"
                )
            for i, why in metrics["formation_faults"].items():
                print(f"agent {i}: FORMATION FAULT, vehicle held: {why}")
            for v in extra["vehicles"]:
                rate = v.get("time_rate")
                if rate is not None and rate < 0.95:
                    print(
                        f"agent {v['agent']}: its vehicle's clock ran at {rate:.2f}x real time "
                        "(a SITL without enough CPU): its errors measure the machine"
                    )
            if metrics["formation_ok"] is not None:
                print(f"formation_ok: {metrics['formation_ok']}")
            print(f"wrote {self.out}/metrics.json, vehicle-<i>.npz, processes.json, logs/")
        if failed:
            names = ", ".join(f"{f['role']} {f['id']} ({f['exit']})" for f in failed)
            print(f"swarm run: failed during the flight: {names}", file=sys.stderr)
            return 1
        return 0


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    sc = load_scenario(args)
    if uses_vehicles(sc, args):
        return VehicleLauncher(sc, args).run()
    return Launcher(sc, args).run()
