"""A lockstep swarm across network namespaces: every agent on its own, joined by veth links.

Topology (all inside namespaces this test creates, removed in ``finally``):
a ``hub`` namespace holds a bridge; the plant and the leader share the ``base``
namespace (10.200.0.1), agent i has its own (10.200.0.10+i); each has one veth
into the bridge. Every process listens on its own address (gossip hands those
to the others) and joins the plant's entry point over TCP. Skipped where
``ip netns`` does not work (not root, no iproute2).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from sitl.scenario import load
from sitl.simulator import InProcessSimulator

REPO = Path(__file__).resolve().parents[1]
WAIT = 120.0
OVERRIDES = ["sim.duration=0.5", "sim.rms_window=[0.25, 0.5]"]
SUBNET = "10.200.0"
ENTRY = f"tcp/{SUBNET}.1:7447"  # a port in our own namespace: free by construction

pytestmark = pytest.mark.netns


def _ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True)


def _netns_unavailable() -> str | None:
    if not sys.platform.startswith("linux"):
        return "network namespaces are Linux-only"
    if os.geteuid() != 0:
        return "needs root for `ip netns add`"
    if shutil.which("ip") is None:
        return "iproute2 (`ip`) is not installed"
    probe = f"swtp{os.getpid()}"
    made = _ip("netns", "add", probe)
    if made.returncode != 0:
        return f"`ip netns add` failed: {made.stderr.strip()}"
    _ip("netns", "del", probe)
    return None


class Namespaces:
    """The hub bridge and one namespace per group of processes; ``close`` removes them all."""

    def __init__(self, tag: str) -> None:
        self.tag = tag
        self.names: list[str] = []
        self.hub = self._add("hub")
        self._run("-n", self.hub, "link", "add", "br0", "type", "bridge")
        self._run("-n", self.hub, "link", "set", "br0", "up")

    def _run(self, *args: str) -> None:
        done = _ip(*args)
        if done.returncode != 0:
            raise RuntimeError(f"ip {' '.join(args)}: {done.stderr.strip()}")

    def _add(self, role: str) -> str:
        name = f"swt{self.tag}{role}"
        self._run("netns", "add", name)
        self.names.append(name)
        self._run("-n", name, "link", "set", "lo", "up")
        return name

    def attach(self, role: str, host: int) -> str:
        """A namespace with address SUBNET.host on a veth into the hub's bridge."""
        name = self._add(role)
        hub_end, ns_end = f"h{role}"[:15], "eth0"
        self._run(
            "-n",
            self.hub,
            "link",
            "add",
            hub_end,
            "type",
            "veth",
            "peer",
            "name",
            ns_end,
            "netns",
            name,
        )
        self._run("-n", self.hub, "link", "set", hub_end, "master", "br0", "up")
        self._run("-n", name, "addr", "add", f"{SUBNET}.{host}/24", "dev", ns_end)
        self._run("-n", name, "link", "set", ns_end, "up")
        return name

    def close(self) -> None:
        for name in reversed(self.names):
            _ip("netns", "del", name)  # takes its veth ends with it


def test_lockstep_swarm_across_network_namespaces(tmp_path):
    reason = _netns_unavailable()
    if reason:
        pytest.skip(reason)
    nets = Namespaces(str(os.getpid() % 100000))
    procs: list[subprocess.Popen] = []
    try:
        base = nets.attach("base", 1)
        agents = {i: nets.attach(f"a{i}", 10 + i) for i in (1, 2, 3, 4)}
        common = [
            "paper_case1",
            *[a for o in OVERRIDES for a in ("--set", o)],
            "--out",
            str(tmp_path),
            "--step-timeout",
            "60",
        ]

        def start(ns: str, role: str, listen: str, *extra: str) -> None:
            argv = [
                "ip",
                "netns",
                "exec",
                ns,
                sys.executable,
                "-m",
                "tools.cli",
                role,
                *common,
                "--listen",
                listen,
                *extra,
            ]
            procs.append(
                subprocess.Popen(
                    argv, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
                )
            )

        start(base, "plant", ENTRY)
        start(base, "leader", f"tcp/{SUBNET}.1:0", "--connect", ENTRY)
        for i, ns in agents.items():
            start(ns, "agent", f"tcp/{SUBNET}.{10 + i}:0", "--connect", ENTRY, "--id", str(i))
        results = []
        for p in procs:
            _, err = p.communicate(timeout=WAIT)
            results.append((p.returncode, err[-800:]))
        assert [rc for rc, _ in results] == [0] * len(procs), results
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
        nets.close()

    got = json.loads((tmp_path / "metrics.json").read_text())
    want = InProcessSimulator(load("paper_case1", OVERRIDES)).run().metrics
    for key in ("rms_tracking", "rms_consensus", "max_abs_u"):
        for a, b in zip(got[key], want[key], strict=True):
            assert a == pytest.approx(b, rel=1e-9, abs=0.0), key
    assert got["steps"] == 500 and not got["diverged"]
    remaining = _ip("netns", "list").stdout
    assert f"swt{os.getpid() % 100000}" not in remaining
