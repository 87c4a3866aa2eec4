"""Agent hosts (tools.hosts): several agents in one process, mixed with field agents."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from bus import keys
from bus.codec import Decoder
from bus.faults import FaultPlan, cli_faults
from bus.transport import Bus, make_config
from sitl.scenario import load
from sitl.simulator import InProcessSimulator
from tests.helpers import assert_same_numbers, free_endpoint
from tools.hosts import AgentHostProcess, host_name, ids_text, parse_ids
from tools.processes import ProcessOptions
from tools.run import AGENTS_PER_HOST, pack_agents, packing_text

REPO = Path(__file__).resolve().parents[1]
WAIT = 90.0
OVERRIDES = ["sim.duration=0.5", "sim.rms_window=[0.25, 0.5]"]
SHORT = [a for s in OVERRIDES for a in ("--set", s)]
FAULTS = ["--latency", "2ms", "--jitter", "1ms", "--loss", "5%", "--seed", "3"]


# -- pure parts ----------------------------------------------------------------------------------


def test_the_packing_rule_fits_the_machine():
    ids = [1, 2, 3, 4]
    assert pack_agents(ids, cores=2) == [[1, 2, 3, 4]]  # a 2-core laptop: one host
    assert pack_agents(ids, cores=64) == [[1, 2, 3, 4]]  # 4 agents fit one host anywhere
    assert pack_agents(ids, per_process=1) == [[1], [2], [3], [4]]  # the field layout
    assert pack_agents(ids, per_process=3) == [[1, 2], [3, 4]]  # balanced, contiguous
    many = list(range(1, 17))
    assert pack_agents(many, cores=2) == [many]  # more hosts than cores - 1 would not help
    assert pack_agents(many, cores=4) == [many[:8], many[8:]]
    assert len(pack_agents(list(range(1, 65)), cores=4)) == 3
    assert max(map(len, pack_agents(list(range(1, 65)), cores=16))) == AGENTS_PER_HOST
    with pytest.raises(ValueError, match="agents-per-process"):
        pack_agents(ids, per_process=0)
    # With the control period: a host's one thread steps ~2000 agent-steps a second.
    assert pack_agents(ids, dt=0.001) == [[1, 2], [3, 4]]  # paper case 1 at 1 kHz
    assert pack_agents(ids, dt=0.002) == [[1, 2, 3, 4]]
    assert pack_agents(many, dt=0.02) == [many[:8], many[8:]]  # 50 Hz: hosts of 8
    assert pack_agents(ids, dt=0.0001) == [[1], [2], [3], [4]]  # 10 kHz: one per process
    assert pack_agents(ids, per_process=4, dt=0.001) == [ids]  # the flag wins
    assert packing_text([[1, 2, 3, 4]]) == "agents 1-4 in 1 host"
    assert packing_text([[1, 2], [3, 4]]) == "agents 1-4 in 2 hosts (1-2, 3-4)"
    assert packing_text([[1], [2], [3], [4]]) == "agents 1-4 in 4 processes"
    assert ids_text([1, 3, 5]) == "1,3,5" and host_name([3]) == "agent 3"


def test_agent_ids_parse_from_lists_and_repeats_and_bad_ones_are_named():
    assert parse_ids(["1,2", "3"]) == [1, 2, 3]
    assert parse_ids(["4"]) == [4]
    for bad in (["0"], ["1,x"], ["1,1"], [""]):
        with pytest.raises(ValueError, match="--id"):
            parse_ids(bad)
    sc = load("paper_case1", OVERRIDES)
    with pytest.raises(ValueError):
        AgentHostProcess(sc, [1, 1], ProcessOptions())
    with pytest.raises(ValueError):
        AgentHostProcess(sc, [1, 9], ProcessOptions())  # not in the scenario


def test_a_host_routes_each_input_to_the_agents_it_is_an_input_of():
    sc = load("paper_case1", OVERRIDES)
    host = AgentHostProcess(sc, [1, 2, 3], ProcessOptions())
    # Only the states of agents outside the host come from the bus.
    assert host.external == sorted({j for i in (1, 2, 3) for j in sc.neighbours(i)} - {1, 2, 3})
    assert ("state", 1) not in host.routes and ("state", 2) not in host.routes
    for j in host.external:
        want = [i for i in (1, 2, 3) if j in sc.neighbours(i)]
        assert [a.id for a in host.routes[("state", j)]] == want
    assert [a.id for a in host.routes[("meas", 2)]] == [2]
    listeners = [i for i in (1, 2, 3) if sc.b.get(i, 0.0) > 0]
    assert [a.id for a in host.routes.get(("ref", 0), [])] == listeners
    assert ("plant", 0) in host.peers() and ("agent", 1) not in host.peers()


# -- a mixed swarm over real Zenoh ---------------------------------------------------------------


def spawn(role: str, *argv: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "tools.cli", role, *argv],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def test_a_host_a_field_agent_the_recorder_and_a_viewer_make_one_swarm(tmp_path):
    """Agents 1-3 in one host, agent 4 as its own process, the recorder and an outside
    viewer, with link faults: lockstep gives exactly the in-process numbers, and every
    agent is on its own keys (state, health, liveliness) for the viewer and the recorder."""
    entry = free_endpoint()
    sc = load("paper_case1", OVERRIDES)
    seen: Counter[str] = Counter()
    lock = threading.Lock()
    decoder = Decoder(sc.n, sc.m)
    bad: list[str] = []

    def on_state(key: str, payload: bytes) -> None:
        parsed = keys.parse(key)
        ok = parsed is not None and decoder.decode_state(payload, parsed[1]) is not None
        with lock:
            seen[key] += 1
            if not ok:
                bad.append(key)

    def on_health(key: str, payload: bytes) -> None:
        parsed = keys.parse(key)
        ok = parsed is not None and decoder.decode_health(payload, parsed[1]) is not None
        with lock:
            seen[key] += 1
            if not ok:
                bad.append(key)

    alive_seen: set[tuple[str, int]] = set()
    with Bus(make_config(listen=[entry])) as viewer:
        viewer.subscribe(keys.all_agent_states(), on_state)
        viewer.subscribe(keys.all_agent_health(), on_health)
        watcher = viewer.watch_liveliness()
        common = ["paper_case1", *SHORT, "--out", str(tmp_path), "--connect", entry]
        common += ["--step-timeout", "30"]
        procs = [spawn("record", "paper_case1", *SHORT, "--out", str(tmp_path), "--connect", entry)]
        procs.append(spawn("plant", *common, "--wait-for", "recorder"))
        procs.append(spawn("leader", *common))
        procs.append(spawn("agent", *common, "--id", "1,2,3", *FAULTS))
        procs.append(spawn("agent", *common, "--id", "4", *FAULTS))
        try:
            watcher.wait_until(lambda alive: {("agent", i) for i in (1, 2, 3, 4)} <= alive, WAIT)
            alive_seen = set(watcher.alive())
            results = []
            for p in procs[1:]:
                _, err = p.communicate(timeout=WAIT)
                results.append((p.returncode, err))
            # The recorder ends once the plant has left.
            _, rec_err = procs[0].communicate(timeout=WAIT)
        finally:
            for p in procs:
                if p.poll() is None:
                    p.kill()
                    p.wait()
    assert [rc for rc, _ in results] == [0] * 4, [err[-800:] for _, err in results]
    assert procs[0].returncode == 0, rec_err[-800:]
    # Four tokens, from two processes.
    assert {("agent", i) for i in (1, 2, 3, 4)} <= alive_seen
    # The numbers are the in-process simulator's, faults on every link (in memory or not).
    plan = FaultPlan.from_config(cli_faults("2ms", "1ms", "5%"), 3)
    want = InProcessSimulator(load("paper_case1", OVERRIDES), plan).run().metrics
    got = json.loads((tmp_path / "metrics.json").read_text())
    assert_same_numbers(got, want)
    assert got["steps"] == 500 and not got["diverged"]
    hosts = {}
    for i in (1, 2, 3, 4):
        report = json.loads((tmp_path / f"agent-{i}.json").read_text())
        assert report["exit_code"] == 0 and report["step"] == 499, i
        assert report["counters"]["rejected_messages"] == 0
        assert report["faults"], i  # its own incoming links, each counted once
        assert sum(link["dropped"] for link in report["faults"].values()) > 0
        hosts[i] = (report.get("host") or {}).get("pid")
    assert hosts[1] == hosts[2] == hosts[3] is not None and hosts[4] is None
    # Co-hosted links are faulted too: the in-memory link 1 -> 2 dropped some states.
    links_2 = json.loads((tmp_path / "agent-2.json").read_text())["faults"]
    co_hosted = [name for name in links_2 if name.split("->")[0].strip() in ("1", "3")]
    assert co_hosted and any(links_2[name]["dropped"] for name in co_hosted), links_2
    # Every agent's state and health on its own key, for the viewer ...
    with lock:
        assert not bad, bad[:3]
        for i in (1, 2, 3, 4):
            assert seen[keys.agent_state(keys.DEFAULT_NS, i)] == 500, (i, seen)
            assert seen[keys.agent_health(keys.DEFAULT_NS, i)] >= 1
    # ... and for the recorder: the states of all four, step by step.
    from tools.record import read_recording

    rec = read_recording(tmp_path / "run.mcap", sc)
    for q in range(4):
        assert np.isfinite(rec.x_hat[:500, q]).all(), q
