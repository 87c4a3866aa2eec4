"""swarm run: the launcher/supervisor over real Zenoh processes on loopback."""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading

import pytest

from bus import keys
from bus.codec import encode_cmd, encode_health, encode_meas, encode_ref, encode_state
from bus.faults import FaultPlan, cli_faults
from bus.transport import Bus, make_config
from sitl.scenario import load
from sitl.simulator import InProcessSimulator
from tests.helpers import (
    REPO,
    WAIT,
    assert_all_gone,
    assert_same_numbers,
    free_endpoint,
    pid_of,
    processes,
    reaped,
    sets,
    short,
    skip_without_fifo,
    swarm_run,
    wait_done,
    wait_for_agents,
)
from tools.cli import build_parser
from tools.run import DEFAULT_LISTEN, split_endpoint


def test_split_endpoint_and_default():
    assert split_endpoint(DEFAULT_LISTEN) == ("tcp", "127.0.0.1", 7447)
    assert split_endpoint("tcp/[::1]:9000") == ("tcp", "::1", 9000)
    with pytest.raises(ValueError, match="PROTO/HOST:PORT"):
        split_endpoint("127.0.0.1:7447")


@pytest.mark.parametrize(
    ("layout", "packing"),
    [(["--agents-per-process", "4"], [[1, 2, 3, 4]]), ([], [[1, 2], [3, 4]])],
    ids=["one-host", "two-hosts (the default at 1 kHz)"],
)
def test_lockstep_run_with_link_faults_equals_the_in_process_simulator(tmp_path, layout, packing):
    # Faults apply in the receiving agent on simulated time: deterministic over Zenoh too,
    # and on the links between co-hosted agents (in memory) exactly as on the bus's.
    overrides = short(1.0)
    faults = ["--latency", "2ms", "--jitter", "1ms", "--loss", "5%", "--seed", "3"]
    proc = swarm_run(
        tmp_path, "--listen", free_endpoint(), *sets(overrides), *faults, *layout, "--quiet"
    )
    out, err = wait_done(proc)
    assert proc.returncode == 0, err
    text = "agents 1-4 in 1 host" if len(packing) == 1 else "agents 1-4 in 2 hosts (1-2, 3-4)"
    assert f"swarm run: {text}" in err

    sc = load("paper_case1", overrides)
    plan = FaultPlan.from_config(cli_faults("2ms", "1ms", "5%"), 3)
    want = InProcessSimulator(sc, plan).run().metrics
    got = json.loads((tmp_path / "metrics.json").read_text())
    assert_same_numbers(got, want)
    assert got["mode"] == "lockstep" and got["agents"] == [1, 2, 3, 4]
    assert got["steps"] == 1000 and got["diverged"] is False
    # Faults really happened, on every agent's incoming links.
    for i in ("1", "2", "3", "4"):
        assert sum(link["dropped"] for link in got["faults"][i].values()) > 0
    procs = processes(tmp_path)
    roles = sorted((p["role"], p["id"]) for p in procs)
    expected = sorted([*(("agent", ids[0]) for ids in packing), ("leader", 0), ("plant", 0)])
    assert [r for r in roles if r[0] != "recorder"] == expected
    assert [p["agents"] for p in procs if p["role"] == "agent"] == packing
    assert [p["agents"] for p in got["processes"] if p["role"] == "agent"] == packing
    assert all(p["exit_code"] == 0 for p in got["processes"])
    for ids in packing:  # one process per host, each agent's report names it
        pids = {json.loads((tmp_path / f"agent-{i}.json").read_text())["host"]["pid"] for i in ids}
        assert pids == {pid_of(tmp_path, "agent", ids[0])}
    for key in ("overruns", "loop_jitter_us_p99", "rejected_messages"):
        assert len(got[key]) == 4, key
    if any(p["role"] == "recorder" for p in procs):
        assert (tmp_path / "run.mcap").stat().st_size > 0
    assert "paper_case1 (lockstep)" in out


@pytest.mark.slow
def test_full_paper_case1_lockstep_equals_swarm_sim(tmp_path):
    """The acceptance check: 15 s, 15000 steps, 6 processes + recorder (~50 s on 2 cores)."""
    proc = swarm_run(tmp_path, "--listen", free_endpoint(), "--quiet")
    _, err = wait_done(proc, timeout=600)
    assert proc.returncode == 0, err
    want = InProcessSimulator(load("paper_case1")).run().metrics
    got = json.loads((tmp_path / "metrics.json").read_text())
    assert got["steps"] == 15000
    assert_same_numbers(got, want)


def test_realtime_swarm_converges(tmp_path):
    skip_without_fifo()
    # dt = 2 ms keeps the 6 processes inside 2 cores with room; the mechanics are those of 1 kHz.
    # 6 s: in real time every neighbour is a step late and enters through its leader estimate
    # (delay compensation), so the transient is slower than in-process: worst rms over
    # [5, 6] 0.06-0.16 in real time, 0.007 in-process; over [3, 4] it was 0.2-0.3 and, in
    # CI runs with 25-30% of the measurements late, up to 1.0-3.6.
    overrides = ["sim.dt=0.002", "sim.duration=6.0", "sim.rms_window=[5.0, 6.0]"]
    proc = swarm_run(
        tmp_path,
        "--mode",
        "realtime",
        "--listen",
        free_endpoint(),
        "--no-record",
        *sets(overrides),
        "--quiet",
    )
    _, err = wait_done(proc)
    assert proc.returncode == 0, err
    got = json.loads((tmp_path / "metrics.json").read_text())
    assert got["mode"] == "realtime" and got["steps"] == 3000
    assert got["diverged"] is False
    # From |y - y0| ~ 1 at t = 0 to well below.
    assert got["worst_rms_tracking"] < 0.5
    for key in ("overruns", "loop_jitter_us_p99", "rejected_messages"):
        assert len(got[key]) == 4 and all(v is not None for v in got[key]), key
    assert all(v >= 0 for v in got["overruns"])


def test_a_killed_agent_stops_the_run_naming_it_and_leaves_no_process(tmp_path):
    entry = free_endpoint()
    proc = swarm_run(tmp_path, "--listen", entry, "--no-record", *sets(short(30.0)), "--quiet")
    with reaped(proc):
        wait_for_agents(entry)
        procs = processes(tmp_path)
        agent3 = pid_of(tmp_path, "agent", 3)
        os.kill(agent3, signal.SIGKILL)
        _, err = wait_done(proc)
    assert proc.returncode != 0
    assert f"agents 3-4 (pid {agent3}) was killed by SIGKILL" in err  # agent 3's host
    assert_all_gone([p["pid"] for p in procs])
    assert not (tmp_path / "metrics.json").exists()  # no metrics from an incomplete run


def test_ctrl_c_stops_every_part(tmp_path):
    entry = free_endpoint()
    proc = swarm_run(tmp_path, "--listen", entry, "--no-record", *sets(short(30.0)), "--quiet")
    with reaped(proc):
        wait_for_agents(entry)
        procs = processes(tmp_path)
        proc.send_signal(signal.SIGINT)
        _, err = wait_done(proc)
    assert proc.returncode == 130, err
    assert "stopping every part" in err
    assert_all_gone([p["pid"] for p in procs])


def _inject(entry: str, stop: threading.Event, sent: list[int]) -> None:
    """Garbage, wrong-sender and NaN messages on every key of the swarm, until ``stop``."""
    nan = math.nan
    ids = [1, 2, 3, 4]
    with Bus(make_config(connect=[entry])) as bus:
        batches = []
        pub = bus.publisher(keys.leader_ref("swarm"))
        batches.append(
            (
                pub,
                [
                    b"\xc1 not msgpack",
                    encode_ref(1, 0.0, 0, [0.0] * 4, sender=5),
                    encode_ref(1, 0.0, 0, [nan] * 4),
                ],
            )
        )
        for i in ids:
            other = 1 + i % 4
            batches.append(
                (
                    bus.publisher(keys.agent_state("swarm", i)),
                    [
                        b"\x93\x01\x02",
                        encode_state(other, 1, 0.0, 0, [0.0] * 3, [0.0]),
                        encode_state(i, 1, 0.0, 0, [nan] * 3, [0.0]),
                    ],
                )
            )
            batches.append(
                (
                    bus.publisher(keys.plant_meas("swarm", i)),
                    [
                        b"garbage",
                        encode_meas(other, 1, 0.0, 0, [0.0] * 3),
                        encode_meas(i, 1, 0.0, 0, [0.0, nan, 0.0]),
                    ],
                )
            )
            batches.append(
                (
                    bus.publisher(keys.plant_cmd("swarm", i)),
                    [
                        b"\xff" * 40,
                        encode_cmd(other, 1, 0.0, 0, [0.0]),
                        encode_cmd(i, 1, 0.0, 0, [nan]),
                    ],
                )
            )
            batches.append(
                (
                    bus.publisher(keys.agent_health("swarm", i)),
                    [b"x", encode_health(other, 1, 0.0, "agent", {"a": 1})],
                )
            )
        while not stop.is_set():
            for publisher, payloads in batches:
                for payload in payloads:
                    publisher.put(payload)
                    sent[0] += 1
            stop.wait(0.01)


def test_malformed_messages_are_counted_and_dropped_and_change_nothing(tmp_path):
    entry = free_endpoint()
    overrides = short(1.5)
    # Two hosts (1-2, 3-4): on the paper's ring every agent has one neighbour in the other
    # host, whose state key it hears over the bus. (A co-hosted neighbour's state comes in
    # memory: what is forged on its key never reaches the listener at all.)
    layout = ["--agents-per-process", "2"]
    proc = swarm_run(
        tmp_path, "--listen", entry, "--no-record", *sets(overrides), *layout, "--quiet"
    )
    stop = threading.Event()
    sent = [0]
    injector = threading.Thread(target=_inject, args=(entry, stop, sent), daemon=True)
    try:
        injector.start()
        _, err = wait_done(proc)
    finally:
        stop.set()
        injector.join(WAIT)
    assert proc.returncode == 0, err
    assert sent[0] > 0
    got = json.loads((tmp_path / "metrics.json").read_text())
    # Every agent and the plant saw and rejected bad input ...
    assert all(n > 0 for n in got["rejected_messages"]), got["rejected_messages"]
    assert got["plant"]["rejected_messages"] > 0
    kinds = ("malformed", "non_finite", "sender_mismatch")
    for i, counters in got["per_agent"].items():
        expected = [f"rejected_{k}" for k in kinds] + [f"rejected_meas_{k}" for k in kinds]
        if i in ("1", "2"):  # the agents that hear the leader
            expected += [f"rejected_leader_{k}" for k in kinds]
        assert all(counters.get(name, 0) > 0 for name in expected), (i, counters)
    plant = got["plant"]["counters"]
    assert all(plant.get(f"rejected_cmd_{k}", 0) > 0 for k in kinds), plant
    # ... and the lockstep numbers are still exactly those of the in-process simulator.
    assert_same_numbers(got, InProcessSimulator(load("paper_case1", overrides)).run().metrics)


def test_a_taken_default_endpoint_falls_back_to_a_free_port(tmp_path):
    _, host, port = split_endpoint(DEFAULT_LISTEN)
    blocker = socket.socket()
    try:
        try:
            blocker.bind((host, port))
            blocker.listen()
        except OSError:
            pass  # taken by someone else: just as good
        proc = swarm_run(tmp_path, "--no-record", *sets(short(0.2)), "--quiet")
        _, err = wait_done(proc)
    finally:
        blocker.close()
    assert proc.returncode == 0, err
    assert f"{DEFAULT_LISTEN} is taken; listening on tcp/127.0.0.1:" in err
    listen = json.loads((tmp_path / "metrics.json").read_text())["listen"]
    assert listen != DEFAULT_LISTEN and listen.startswith("tcp/127.0.0.1:")


def test_the_agent_flags_are_defined_once_and_a_plain_agent_does_not_load_pymavlink():
    argv = ["agent", "paper_case1", "--id", "2", "--mavlink", "udp:127.0.0.1:14540", "--arm"]
    # The whole CLI: `vehicle` no longer adds the agent's flags a second time (a conflict).
    args = build_parser().parse_args(argv)
    assert (args.mavlink, args.arm, args.takeoff, args.no_land) == (
        "udp:127.0.0.1:14540", True, None, False,
    )  # fmt: skip
    probe = (
        "import sys; from tools.cli import build_parser; "
        f"a = build_parser('agent').parse_args({argv!r}); "
        "print(a.mavlink, a.arm, 'pymavlink' in sys.modules)"
    )
    done = subprocess.run(
        [sys.executable, "-c", probe], cwd=REPO, capture_output=True, text=True, timeout=WAIT
    )
    assert done.stdout.split() == ["udp:127.0.0.1:14540", "True", "False"], done.stderr
