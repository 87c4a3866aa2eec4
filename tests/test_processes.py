"""tools.processes: the plant, leader and agent processes over real Zenoh on loopback."""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from bus import keys
from bus.codec import Decoder, encode_cmd, encode_meas
from bus.transport import Bus, make_config
from sitl.scenario import load
from sitl.simulator import InProcessSimulator
from tests.helpers import free_endpoint, reaped
from tools.fastpath import PolledInbox
from tools.processes import (
    EXIT_PEER_GONE,
    EXIT_STOPPED,
    EXIT_TIMEOUT,
    AgentProcess,
    PlantProcess,
    ProcessOptions,
    add_process_args,
    options_from_args,
    parse_t0,
    parse_wait_for,
)

REPO = Path(__file__).resolve().parents[1]
WAIT = 60.0  # upper bound on every wait; tests finish as soon as the event happens
SHORT = ["--set", "sim.duration=0.5", "--set", "sim.rms_window=[0.25, 0.5]"]


def parse(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_process_args(p)
    return p.parse_args(argv)


def spawn(role: str, *argv: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "tools.cli", role, *argv],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def finish(procs: list[subprocess.Popen]) -> list[tuple[int, str]]:
    """Wait for every process (killing all if one hangs) -> [(returncode, stderr)]."""
    out = []
    try:
        for p in procs:
            _, err = p.communicate(timeout=WAIT)
            out.append((p.returncode, err))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    return out


# -- pure parts ----------------------------------------------------------------------------------


def test_cli_flags_override_the_bus_table_and_the_entry_point_is_not_dialled_by_itself():
    sc = load(
        "paper_case1",
        [
            'bus.ns="site1/swarm"',
            'bus.listen="tcp/127.0.0.1:7000"',
            'bus.connect=["tcp/127.0.0.1:7000", "tcp/127.0.0.1:7001"]',
            'bus.mode="lockstep"',
        ],
    )
    opts = options_from_args(sc, parse(["paper_case1"]))
    assert opts.ns == "site1/swarm" and opts.mode == "lockstep"
    assert opts.listen == ["tcp/127.0.0.1:7000"]
    assert opts.connect == ["tcp/127.0.0.1:7001"]  # not to itself
    opts = options_from_args(
        sc,
        parse(
            [
                "paper_case1",
                "--ns",
                "other",
                "--connect",
                "tcp/127.0.0.1:7002",
                "--listen",
                "tcp/127.0.0.1:0",
            ]
        ),
    )
    assert opts.ns == "other"
    assert opts.listen == ["tcp/127.0.0.1:0"] and opts.connect == ["tcp/127.0.0.1:7002"]


def test_bad_options_are_rejected_naming_the_culprit():
    with pytest.raises(ValueError, match="lsiten"):
        options_from_args(
            load("paper_case1", ['bus.lsiten="tcp/127.0.0.1:1"']), parse(["paper_case1"])
        )
    with pytest.raises(ValueError, match="--t0"):
        options_from_args(load("paper_case1"), parse(["paper_case1", "--mode", "realtime"]))
    with pytest.raises(ValueError, match="bus.mode"):
        options_from_args(load("paper_case1", ['bus.mode="fast"']), parse(["paper_case1"]))
    with pytest.raises(ValueError, match="role"):
        parse_wait_for("router")
    with pytest.raises(ValueError, match="--t0"):
        parse_t0("soon")
    assert parse_t0("1.5") == (1_500_000_000, False)
    assert parse_t0("-") == (None, True)
    assert parse_wait_for("recorder") == ("recorder", None)
    assert parse_wait_for("agent:3") == ("agent", 3)


# -- real processes ------------------------------------------------------------------------------


def test_lockstep_processes_reproduce_the_in_process_simulator(tmp_path):
    entry = free_endpoint()
    common = ["paper_case1", *SHORT, "--out", str(tmp_path), "--step-timeout", "30"]
    procs = [spawn("plant", *common, "--listen", entry)]
    procs.append(spawn("leader", *common, "--connect", entry))
    procs += [spawn("agent", *common, "--connect", entry, "--id", str(i)) for i in (1, 2, 3, 4)]
    results = finish(procs)
    assert [rc for rc, _ in results] == [0] * 6, [err[-600:] for _, err in results]

    got = json.loads((tmp_path / "metrics.json").read_text())
    want = InProcessSimulator(load("paper_case1", [s for s in SHORT if s != "--set"])).run()
    for key in ("rms_tracking", "rms_consensus", "max_abs_u"):
        for a, b in zip(got[key], want.metrics[key], strict=True):
            assert a == pytest.approx(b, rel=1e-9, abs=0.0), key
    assert got["mode"] == "lockstep" and got["steps"] == 500 and not got["diverged"]
    assert (tmp_path / "trace.npz").exists()
    for i in (1, 2, 3, 4):
        report = json.loads((tmp_path / f"agent-{i}.json").read_text())
        assert report["exit_code"] == 0 and report["step"] == 499
        assert report["counters"]["rejected_messages"] == 0


def test_a_lockstep_step_timeout_says_what_was_missing():
    # Agent 4 is "up" (its liveliness token, held by this test) but never publishes:
    # its neighbours 1 and 3 time out naming its state; the plant (patient) then sees them go.
    entry = free_endpoint()
    common = ["paper_case1", *SHORT, "--resend-after", "0.3", "--connect", entry]
    with Bus(make_config(listen=[entry])) as bus:
        bus.declare_liveliness("agent", 4)
        procs = [spawn("plant", *common, "--step-timeout", "60")]
        procs.append(spawn("leader", *common, "--step-timeout", "60"))
        procs += [spawn("agent", *common, "--step-timeout", "2", "--id", str(i)) for i in (1, 3)]
        procs.append(spawn("agent", *common, "--step-timeout", "60", "--id", "2"))
        (plant_rc, plant_err), _leader, (a1_rc, a1_err), (a3_rc, a3_err), _a2 = finish(procs)
    assert a1_rc == EXIT_TIMEOUT and "the state of step 0 from agent(s) [4]" in a1_err
    assert a3_rc == EXIT_TIMEOUT and "the state of step 0 from agent(s) [4]" in a3_err
    assert plant_rc == EXIT_PEER_GONE and "went away while the plant waited" in plant_err


def test_the_plant_step_timeout_names_the_missing_cmds():
    entry = free_endpoint()
    with Bus(make_config(listen=[entry])) as bus:
        for i in (1, 2, 3, 4):
            bus.declare_liveliness("agent", i)
        bus.declare_liveliness("leader", 0)
        rc, err = finish(
            [spawn("plant", "paper_case1", *SHORT, "--connect", entry, "--step-timeout", "1")]
        )[0]
    assert rc == EXIT_TIMEOUT
    assert "waited 1 s for the cmd of step 0 from agent(s) [1, 2, 3, 4]" in err


def test_start_up_waits_are_bounded_and_name_the_missing_parts():
    rc, err = finish(
        [
            spawn(
                "plant",
                "paper_case1",
                *SHORT,
                "--listen",
                free_endpoint(),
                "--startup-timeout",
                "1",
            )
        ]
    )[0]
    assert rc == EXIT_TIMEOUT
    assert "leader, agent 1, agent 2, agent 3, agent 4" in err


def test_sigterm_stops_a_process_cleanly_and_its_token_goes_away():
    entry = free_endpoint()
    with Bus(make_config(listen=[entry])) as bus:
        watcher = bus.watch_liveliness()
        proc = spawn(
            "leader", "paper_case1", *SHORT, "--connect", entry, "--startup-timeout", "600"
        )
        with reaped(proc):
            assert watcher.wait_alive("leader", 0, WAIT)
            os.kill(proc.pid, signal.SIGTERM)
            _, err = proc.communicate(timeout=WAIT)
        assert proc.returncode == EXIT_STOPPED, err
        assert "stopped by SIGTERM" in err
        assert watcher.wait_gone("leader", 0, WAIT)


def test_a_realtime_agent_step_that_finds_a_meas_of_a_later_step_senses_at_that_step():
    # A loop that wakes after the plant's next period finds the meas of k + 1 at step k.
    # Sensed at k, the observer's phi (integrated to k) meets x_n of k + 1; the step
    # moves to the meas's step instead, and the loop's own iteration for it does nothing.
    sc = load("paper_case1")
    agent = AgentProcess(sc, 3, ProcessOptions(mode="realtime"))
    x = list(sc.agent_spec(3).x0)
    with Bus(make_config(listen=[free_endpoint()])) as bus:
        agent.subscribe(bus)
        cmds = PolledInbox(100)
        cmds.add(bus, keys.plant_cmd(agent.ns, 3), "cmd", 3)
        decoder = Decoder(sc.n, sc.m)

        def published() -> list[int]:  # steps of the cmds this session saw
            return [decoder.parse_cmd(p, 3)[2] for _, _, p in cmds.take(timeout=0.5)]

        agent.inbox.put("meas", 3, encode_meas(3, 1, 4 * sc.dt, 4, x))
        assert agent.realtime_step(4) is True
        assert agent.step == 4 and agent.counters["meas_ahead_steps"] == 0
        assert published() == [4]

        agent.inbox.put("meas", 3, encode_meas(3, 2, 6 * sc.dt, 6, x))
        assert agent.realtime_step(5) is True  # the loop is at 5, the plant already at 6
        assert agent.step == 6 and agent.counters["meas_ahead_steps"] == 1
        assert agent.counters["meas_late_steps"] == 0
        assert published() == [6]

        assert agent.realtime_step(6) is True  # done already: nothing sensed, nothing sent
        assert agent.step == 6 and published() == []

        agent.inbox.put("meas", 3, encode_meas(3, 3, 7 * sc.dt, 7, x))
        assert agent.realtime_step(7) is True
        assert agent.step == 7 and published() == [7]
        assert agent.counters["meas_ahead_steps"] == 1


def test_a_plant_that_wakes_late_brakes_a_silent_vehicle_period_by_period():
    # A stall of the plant itself (170 ms in an hour-long run) leaves it many periods to
    # integrate at once. Past the vehicle timeout each period gets the failsafe's brake for
    # its own state; computed once and held over the catch-up, the brake (a high-gain state
    # feedback run open loop) threw all four vehicles away in that run.
    sc = load("paper_case1")
    plant = PlantProcess(sc, ProcessOptions(mode="realtime"))
    x_run = [-1.1655, 3.2507, 4.6619]  # the state of that run when the plant stalled
    u_run = {1: -16.72, 2: -4.664, 3: -4.138, 4: -2.735}  # its agents' last commands
    timeout = plant.failsafe.timeout_steps
    stall = timeout + 70
    with Bus(make_config(listen=[free_endpoint()])) as bus:
        plant.subscribe(bus)
        for x in plant.plant.x:
            x[:] = x_run
        plant._record_state(0)
        plant.step = 0
        for i, u in u_run.items():
            plant.inbox.put("cmd", i, encode_cmd(i, 1, 0.0, 0, [u]))
        assert plant.realtime_step(1)
        assert plant.realtime_step(1 + stall)  # every period of the stall at once
    assert not plant.diverged and plant.step == 1 + stall
    assert plant.failsafe.events == len(u_run)
    u = plant.trace.u[: 1 + stall, :, 0]
    assert (u[: timeout + 1] == u[0]).all()  # the last command, held up to the timeout
    braking = u[timeout + 2 : 1 + stall]
    assert (np.diff(braking, axis=0) != 0).all()  # then a brake that follows the state
    x = np.array(plant.plant.x)
    assert np.abs(x[:, 1:]).max() < np.abs(np.array(x_run[1:])).max()  # slowed down
