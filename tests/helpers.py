"""What the integration tests share: free endpoints, the ``swarm`` CLI as a subprocess,
waiting on a running swarm, comparing its numbers.

Imported as ``tests.helpers`` (tests/conftest.py puts the repo on ``sys.path``, and a
swarm process that loads a model from ``tests.<module>`` has it there as its cwd).
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

import psutil
import pytest

from bus import keys
from bus.codec import Decoder
from bus.transport import Bus, make_config
from tools.common import free_port

REPO = Path(__file__).resolve().parents[1]
WAIT = 120.0  # upper bound on every wait; tests go on as soon as the event happens
AGENTS = [1, 2, 3, 4]  # paper case 1


def free_endpoint(proto: str = "tcp") -> str:
    """``tcp/127.0.0.1:PORT`` (or ``tls/...``) on a port that was free a moment ago."""
    return f"{proto}/127.0.0.1:{free_port()}"


def free_udp_port() -> int:
    """A UDP port on loopback that was free a moment ago (a PX4-like SITL's API port)."""
    return free_port(kind="udp")


def wait_until(predicate: Callable[[], bool], timeout: float = WAIT) -> bool:
    """Poll ``predicate`` until it holds or ``timeout`` s pass; its last value."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


# -- real-time scheduling -----------------------------------------------------------------------


def fifo_unavailable() -> str | None:
    """Why a child process cannot get SCHED_FIFO here, or None when it can."""
    probe = (
        "from firmware_py.realtime import try_realtime; "
        "print(try_realtime(priority=1).get('reason', ''))"
    )
    done = subprocess.run(
        [sys.executable, "-c", probe], cwd=REPO, capture_output=True, text=True, timeout=WAIT
    )
    reason = done.stdout.strip()
    return f"SCHED_FIFO not available ({reason})" if done.returncode or reason else None


def skip_without_fifo() -> None:
    """Skip a realtime swarm test where SCHED_FIFO is missing.

    Six 1 kHz-class Python processes share 2 cores: without SCHED_FIFO the OS's time
    slicing delays commands by whole milliseconds and the test would measure the machine.
    """
    reason = fifo_unavailable()
    if reason:
        pytest.skip(reason)


# -- the swarm CLI ------------------------------------------------------------------------------


def short(duration: float) -> list[str]:
    """Scenario overrides: run ``duration`` s, RMS over its second half."""
    return [f"sim.duration={duration}", f"sim.rms_window=[{duration / 2}, {duration}]"]


def sets(overrides: Iterable[str]) -> list[str]:
    """``["a=1", "b=2"]`` -> ``["--set", "a=1", "--set", "b=2"]``."""
    return [arg for o in overrides for arg in ("--set", o)]


def swarm(*argv: str, merge_stderr: bool = False) -> subprocess.Popen:
    """``swarm ARGV...`` from the repo, text pipes (stderr into stdout with ``merge_stderr``)."""
    return subprocess.Popen(
        [sys.executable, "-m", "tools.cli", *argv],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT if merge_stderr else subprocess.PIPE,
        text=True,
    )


def swarm_run(out: Path, *argv: str, scenario: str = "paper_case1") -> subprocess.Popen:
    """``swarm run SCENARIO --out OUT ARGV...``."""
    return swarm("run", scenario, "--out", str(out), *argv)


@contextmanager
def reaped(proc: subprocess.Popen) -> Iterator[subprocess.Popen]:
    """``with reaped(proc):`` - ``proc`` is killed and reaped if still running at the end,
    so a failing assertion never leaves a swarm behind."""
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def wait_done(proc: subprocess.Popen, timeout: float = WAIT) -> tuple[str, str]:
    """(stdout, stderr) once ``proc`` exits; killed (and reaped) if it outlives ``timeout``."""
    with reaped(proc):
        return proc.communicate(timeout=timeout)


def processes(out: Path) -> list[dict]:
    """``OUT/processes.json`` of a running (or finished) ``swarm run``."""
    return json.loads((out / "processes.json").read_text())


def pid_of(out: Path, role: str, ident: int) -> int:
    """The pid ``swarm run`` lists for part (role, id) in ``OUT/processes.json`` (an agent:
    the process that hosts it)."""
    return next(
        p["pid"]
        for p in processes(out)
        if p["role"] == role and (ident in p["agents"] if "agents" in p else p["id"] == ident)
    )


def wait_for_agents(
    entry: str,
    ids: Iterable[int] = AGENTS,
    *,
    min_step: int = 0,
    min_t: float = 0.0,
    timeout: float = WAIT,
) -> None:
    """Block until every agent in ``ids`` has said in its health that it is stepping,
    at step >= ``min_step`` and simulated time >= ``min_t`` (a session joins at ``entry``)."""
    want = set(ids)
    seen: set[int] = set()
    done = threading.Event()
    decoder = Decoder(3, 1)  # health messages do not depend on the state dimensions

    def on_health(key: str, payload: bytes) -> None:
        parsed = keys.parse(key)
        msg = decoder.decode_health(payload, parsed[1]) if parsed else None
        if msg is None:
            return
        c = msg.counters
        if c.get("step", 0) >= min_step and float(c.get("t", 0.0)) >= min_t:
            seen.add(msg.sender)
            if seen >= want:
                done.set()

    with Bus(make_config(connect=[entry])) as bus:
        bus.subscribe(keys.all_agent_health(), on_health)
        assert done.wait(timeout), (
            f"agents {sorted(want - seen)} never reached step {min_step}, t = {min_t} s"
        )


# -- what a run must show -----------------------------------------------------------------------


def assert_same_numbers(got: dict, want: dict) -> None:
    """Per-agent rms and max |u| of two metrics dicts agree to rounding (1e-9 relative)."""
    for key in ("rms_tracking", "rms_consensus", "max_abs_u"):
        for a, b in zip(got[key], want[key], strict=True):
            assert a == pytest.approx(b, rel=1e-9, abs=0.0), key


def assert_all_gone(pids: Iterable[int]) -> None:
    """No process in ``pids`` is alive (a zombie waiting for its parent's reap counts as gone)."""
    for pid in pids:
        try:
            status = psutil.Process(pid).status()
        except psutil.NoSuchProcess:
            continue
        assert status == psutil.STATUS_ZOMBIE, f"pid {pid} still alive ({status})"
