"""Real ArduCopter SITL vehicles (ArduPilot's own ``arducopter`` binary), for tests and benches.

Our ``sitl.vehicle`` behaves the way we modelled the autopilots; the real ones decide.
This starts ArduPilot's SITL, built by the user (``./waf configure --board sitl &&
./waf copter`` in an ArduPilot checkout gives ``build/sitl/bin/arducopter``), one
process per vehicle, and says how to reach it. Nothing of the project needs it:
tests and the bench section that use it are skipped, with the reason, unless
``ARDUPILOT_SITL`` names the binary.

Environment:

* ``ARDUPILOT_SITL``: the ``arducopter`` binary.
* ``ARDUPILOT_DEFAULTS``: the parameter defaults to load (ArduPilot's
  ``Tools/autotest/default_params/copter.parm``, as ``sim_vehicle.py`` does); default:
  ``copter.parm`` beside the binary, if there is one.
* ``ARDUPILOT_PRELOAD``: optional ``LD_PRELOAD`` for every instance (e.g. a shim that
  binds its sockets to loopback only).

Instance i (0-based) listens for MAVLink on TCP 5760 + 10 i (SERIAL0; it waits for the
first connection before its simulation starts), has system id i + 1 and wipes its
parameters at start (``-w``), so every run begins from the defaults. Measured on a
2-core machine at 1x speed: heartbeat ~1.3 s after the first connection, GPS fix ~9 s,
pre-arm checks pass ~30 s, an EKF position (what GUIDED needs) ~42 s.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

ENV_BINARY = "ARDUPILOT_SITL"
ENV_DEFAULTS = "ARDUPILOT_DEFAULTS"
ENV_PRELOAD = "ARDUPILOT_PRELOAD"
TCP_PORT_BASE = 5760


@dataclass
class ArduPilotVehicle:
    """One running ArduCopter SITL instance."""

    instance: int
    conn: str
    proc: subprocess.Popen
    folder: Path


@dataclass(frozen=True)
class ArduPilotSitl:
    """Where the real SITL is and how to start it."""

    binary: Path
    defaults: Path | None = None
    preload: str | None = None

    @classmethod
    def from_env(cls) -> tuple[ArduPilotSitl | None, str]:
        """The SITL named by the environment, or None and why not (for skip reasons)."""
        raw = os.environ.get(ENV_BINARY)
        if not raw:
            return None, f"{ENV_BINARY} is not set (point it at ArduPilot's arducopter SITL)"
        binary = Path(raw).expanduser()
        if not (binary.is_file() and os.access(binary, os.X_OK)):
            return None, f"{ENV_BINARY}={raw} is not an executable file"
        defaults_env = os.environ.get(ENV_DEFAULTS)
        defaults = (
            Path(defaults_env).expanduser() if defaults_env else binary.with_name("copter.parm")
        )
        if defaults_env and not defaults.is_file():
            return None, f"{ENV_DEFAULTS}={defaults_env} is not a file"
        return cls(binary, defaults if defaults.is_file() else None,
                   os.environ.get(ENV_PRELOAD) or None), ""  # fmt: skip

    def argv(self, instance: int, home: Sequence[float]) -> list[str]:
        """The command line of instance ``instance`` at ``home`` = (lat, lon, alt[, heading])."""
        h = list(home) + [0.0] * (4 - len(home))
        argv = [str(self.binary), "--model", "quad", "--speedup", "1", f"-I{instance}"]
        argv += ["--sysid", str(instance + 1), "-w", "--home", ",".join(f"{v:.7f}" for v in h)]
        if self.defaults is not None:
            argv += ["--defaults", str(self.defaults)]
        return argv

    def start(
        self,
        folder: Path,
        homes: Sequence[Sequence[float]],
        rt_priority: int | None = None,
    ) -> list[ArduPilotVehicle]:
        """Start one vehicle per home, each in its own folder under ``folder``.

        Refuses a taken port (a client there would reach another vehicle). The
        processes get their own session, so a signal to the caller's group leaves them
        to ``stop``. ``rt_priority``: run them SCHED_FIFO at this priority (best effort;
        where that is not allowed they run normally). At 1x speed ArduPilot's SITL is
        paced by the wall clock: starved on a loaded machine its physics falls behind
        real time and its telemetry comes in bursts, so it goes above the agents, like
        the built-in SITLs of ``swarm run``.
        """
        started: list[ArduPilotVehicle] = []
        try:
            for i, home in enumerate(homes):
                port = TCP_PORT_BASE + 10 * i
                if port_in_use(port):
                    raise RuntimeError(f"TCP port {port} is taken: another vehicle is running")
                where = folder / f"v{i}"
                shutil.rmtree(where, ignore_errors=True)
                where.mkdir(parents=True)
                env = dict(os.environ)
                if self.preload:
                    env["LD_PRELOAD"] = self.preload
                with open(where / "sitl.log", "wb") as log:
                    proc = subprocess.Popen(
                        self.argv(i, home),
                        cwd=where,
                        stdin=subprocess.DEVNULL,
                        stdout=log,
                        stderr=subprocess.STDOUT,
                        env=env,
                        start_new_session=True,
                        preexec_fn=None if rt_priority is None else _fifo(rt_priority),
                    )
                started.append(ArduPilotVehicle(i, f"tcp:127.0.0.1:{port}", proc, where))
        except BaseException:
            stop(started)
            raise
        return started


def _fifo(priority: int):  # noqa: ANN202 - a preexec_fn
    def set_fifo() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except (OSError, AttributeError):
            pass  # not allowed here: normal scheduling

    return set_fifo


def port_in_use(port: int, host: str = "127.0.0.1") -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.2)
        return s.connect_ex((host, port)) == 0


def stop(vehicles: Sequence[ArduPilotVehicle], grace: float = 5.0) -> None:
    """SIGTERM (ArduPilot ends cleanly on it), then SIGKILL after ``grace`` seconds."""
    for v in vehicles:
        if v.proc.poll() is None:
            v.proc.send_signal(signal.SIGTERM)
    for v in vehicles:
        try:
            v.proc.wait(timeout=grace)
        except subprocess.TimeoutExpired:
            v.proc.kill()
            v.proc.wait(timeout=grace)
