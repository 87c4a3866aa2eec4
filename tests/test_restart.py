"""Faults in the running swarm: restart of a crashed agent, measurement loss (hold, then zero)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from bus import keys
from bus.agent_node import AgentNode, StalenessPolicy
from bus.codec import Decoder, encode_meas
from bus.messages import SeqCounter
from bus.transport import Bus, make_config
from sitl.scenario import load
from tests.helpers import (
    REPO,
    WAIT,
    free_endpoint,
    pid_of,
    reaped,
    skip_without_fifo,
    wait_for_agents,
)
from tools.supervise import RestartPolicy

# -- the policy ---------------------------------------------------------------------------------


def test_only_crashed_agents_restart_and_a_crash_loop_stops():
    policy = RestartPolicy("on-failure", max_restarts=2)
    assert policy.should_restart("agent", 3, -9)
    assert not policy.should_restart("agent", 3, 0)  # finished, not crashed
    assert not policy.should_restart("plant", 0, 1)  # holds the physics and the trace
    assert not policy.should_restart("leader", 0, 1)
    policy.restarted("agent", 3, 100, 101, -9)
    policy.restarted("agent", 3, 101, 102, -9)
    assert not policy.should_restart("agent", 3, -9)  # 2 of 2 used
    assert policy.should_restart("agent", 1, -9)  # per part
    assert [r.new_pid for r in policy.pending()] == [101, 102]
    policy.back(policy.pending()[0], now=policy.history[0].at_s + 0.75)
    assert policy.summary()[0]["back_after_s"] == pytest.approx(0.75)
    assert not RestartPolicy("no").should_restart("agent", 3, -9)


def test_restart_is_refused_in_lockstep_with_the_reason():
    RestartPolicy("on-failure").check_mode("realtime")
    RestartPolicy("no").check_mode("lockstep")
    with pytest.raises(ValueError, match="needs --mode realtime"):
        RestartPolicy("on-failure").check_mode("lockstep")
    with pytest.raises(ValueError, match="must be one of"):
        RestartPolicy("always")


def test_swarm_run_rejects_restart_in_lockstep(tmp_path):
    done = subprocess.run(
        [sys.executable, "-m", "tools.cli", "run", "paper_case1", "--out", str(tmp_path)]
        + ["--restart", "on-failure", "--no-record", "--listen", free_endpoint()],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=WAIT,
    )
    assert done.returncode == 2
    assert "--restart on-failure needs --mode realtime" in done.stderr


# -- measurement loss in the node (pure) --------------------------------------------------------


def _node(hold: float = 0.05, timeout: float = 0.01) -> AgentNode:
    sc = load("paper_case1")
    policy = StalenessPolicy({"measurement_timeout": timeout, "measurement_hold": hold})
    return AgentNode(sc.make_agent(3), staleness=policy)


def test_lost_measurement_holds_the_last_output_then_zero_then_restarts_clean():
    node, dt, u_of = _node(), 0.001, Decoder(3, 1)
    x = [0.3, 0.1, 0.0]
    k = 0
    for k in range(20):  # normal steps (no neighbours yet: the node brakes, u != 0)
        t = k * dt
        assert node.receive_meas(encode_meas(3, k + 1, t, k, x), t)
        assert node.measurement_fresh(t)
        node.sense(t, k)
        last = u_of.decode_cmd(node.act(t, k), 3).u
    assert last != [0.0]
    outputs, statuses = [], []
    for k in range(20, 120):  # the measurement stops at step 19
        t = k * dt
        if node.measurement_fresh(t):
            node.sense(t, k)
            last = u_of.decode_cmd(node.act(t, k), 3).u
            continue
        outputs.append(u_of.decode_cmd(node.act_without_measurement(t, k), 3).u)
        statuses.append(node.meas_status)
    held = [u for u, s in zip(outputs, statuses, strict=True) if s == "holding"]
    zeros = [u for u, s in zip(outputs, statuses, strict=True) if s == "lost"]
    assert held and all(u == last for u in held)  # the last output, unchanged
    assert zeros and all(u == [0.0] for u in zeros)
    assert statuses == sorted(statuses, key=["holding", "lost"].index)  # hold, then zero
    counters = node.counters()
    assert counters["meas_lost_events"] == 1
    assert counters["meas_hold_steps"] == len(held)
    assert counters["meas_zero_steps"] == len(zeros)
    # Measurements come back: the controller starts over (gains at K0, observers re-set).
    law = node.controller.laws[0]
    law.gain.gain = 123.0
    t = 120 * dt
    assert node.receive_meas(encode_meas(3, 200, t, 120, x), t)
    assert node.measurement_fresh(t)
    assert node.meas_status == "ok"
    assert law.gain.gain == law.gain.k0


def test_stamps_off_the_clock_and_future_seqs_are_rejected_by_reason():
    from bus.codec import encode_ref, encode_state

    sc = load("paper_case1")
    node = AgentNode(sc.make_agent(2))  # hears agents 1 and 3 and the leader
    node.set_stamp_window(0.5)
    now_seq = time.time_ns() // 1000
    t = 100.0
    node.receive_state(1, encode_state(1, now_seq, t - 2.0, 1, [0.0] * 3, [0.0]), t)  # old
    node.receive_state(3, encode_state(3, now_seq, t + 2.0, 1, [0.0] * 3, [0.0]), t)  # ahead
    node.receive_ref(encode_ref(now_seq, t + 0.9, 1, [0.0] * 4), t)
    assert not node.receive_meas(encode_meas(2, now_seq, t - 0.6, 1, [0.0] * 3), t)
    future = now_seq + 3600 * 10**6  # an hour ahead of the wall clock
    node.receive_state(1, encode_state(1, future, t, 1, [0.0] * 3, [0.0]), t)
    node.receive_ref(encode_ref(future, t, 1, [0.0] * 4), t)
    counters = node.counters()
    assert counters["rejected_stamp_window"] == 2
    assert counters["rejected_leader_stamp_window"] == 1
    assert counters["rejected_meas_stamp_window"] == 1
    assert counters["rejected_future_seq"] == 1
    assert counters["rejected_leader_future_seq"] == 1
    assert counters["rejected_messages"] == 6
    assert not any(s.valid for s in node.table.slots) and not node.leader.slot.valid
    # Inside the window and with an honest seq: accepted.
    node.receive_state(1, encode_state(1, now_seq, t - 0.1, 1, [0.0] * 3, [0.0]), t)
    assert node.table.slot(1).valid
    with pytest.raises(ValueError, match="stamp window"):
        node.set_stamp_window(0.0)


# -- real processes -----------------------------------------------------------------------------


def test_a_realtime_agent_whose_measurement_stops_holds_then_outputs_zero(tmp_path):
    """One agent process; this test is its plant (meas, then silence) and its neighbours' tokens."""
    entry = free_endpoint()
    dt = 0.002
    sets = ["sim.dt=0.002", "sim.duration=6.0", "sim.rms_window=[5.0, 6.0]"]
    sets += ["staleness.measurement_hold=0.2"]
    t0_ns = time.monotonic_ns() + 1_000_000_000
    argv = [sys.executable, "-m", "tools.cli", "agent", "paper_case1", "--id", "3"]
    argv += [a for s in sets for a in ("--set", s)]
    argv += ["--mode", "realtime", "--t0", f"{t0_ns / 1e9:.9f}", "--connect", entry]
    argv += ["--out", str(tmp_path), "-v"]
    cmds: list[tuple[int, list[float]]] = []
    lock = threading.Lock()
    decoder = Decoder(3, 1)

    def on_cmd(_key: str, payload: bytes) -> None:
        msg = decoder.decode_cmd(payload, 3)
        if msg is not None:
            with lock:
                cmds.append((msg.step, msg.u))

    period_ns = round(dt * 1e9)
    with Bus(make_config(listen=[entry])) as bus:
        bus.subscribe(keys.plant_cmd("swarm", 3), on_cmd)
        for role, ident in (("plant", 0), ("agent", 2), ("agent", 4)):
            bus.declare_liveliness(role, ident)
        meas = bus.publisher(keys.plant_meas("swarm", 3))
        proc = subprocess.Popen(
            argv, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
        )
        with reaped(proc):
            seq = SeqCounter()
            # Be its plant on the swarm clock until it has answered 50 of them, then go silent.
            k = stop_at = 0
            deadline = time.monotonic() + WAIT
            while time.monotonic() < deadline and proc.poll() is None:
                k = max(k + 1, (time.monotonic_ns() - t0_ns) // period_ns)
                time.sleep(max(0.0, (t0_ns + k * period_ns - time.monotonic_ns()) / 1e9))
                meas.put(encode_meas(3, seq.next(), k * dt, k, [0.3, 0.1, 0.0]))
                with lock:
                    answered = len(cmds)
                if answered >= 50:
                    stop_at = k + 1
                    break
            out, _ = proc.communicate(timeout=WAIT)
    assert proc.returncode == 0, out
    with lock:
        after = [u for step, u in sorted(cmds) if step >= stop_at]
    assert after, "no cmds after the measurement stopped"
    assert after[-1] == [0.0]  # ends at zero ...
    first_zero = after.index([0.0])
    held = after[:first_zero]
    assert len(held) >= 2 and held[-1] != [0.0]
    assert held[-1] == held[-2]  # ... after holding a constant, non-zero output
    report = json.loads((tmp_path / "agent-3.json").read_text())
    counters = report["counters"]
    assert counters["meas_lost_events"] >= 1  # more if this test's own feed stalled on the way
    assert counters["meas_hold_steps"] > 0 and counters["meas_zero_steps"] > 0
    assert "holding the last output" in out and "measurement lost, output zero" in out


def test_a_killed_realtime_agent_is_restarted_and_the_swarm_reconverges(tmp_path):
    skip_without_fifo()
    entry = free_endpoint()
    # dt = 2 ms keeps the 6 processes inside 2 cores (as tests/test_run.py's realtime test).
    sets = ["sim.dt=0.002", "sim.duration=8.0", "sim.rms_window=[7.0, 8.0]"]
    argv = [sys.executable, "-m", "tools.cli", "run", "paper_case1", "--out", str(tmp_path)]
    # Two hosts (agents 1-2 and 3-4): killing agent 3's process kills its host, which
    # restarts both its agents; agents 1 and 2 fly on in theirs.
    argv += ["--mode", "realtime", "--restart", "on-failure", "--no-record", "--quiet"]
    argv += ["--agents-per-process", "2"]
    argv += ["--listen", entry, *(a for s in sets for a in ("--set", s))]
    proc = subprocess.Popen(
        argv, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    with reaped(proc):
        wait_for_agents(entry, min_t=2.0)
        # The plant writes plant.json when it ends: a swarm that diverged by itself (CPU-
        # starved realtime loops) before the kill would not test the restart.
        assert not (tmp_path / "plant.json").exists(), "the swarm ended before the kill"
        victim = pid_of(tmp_path, "agent", 3)
        os.kill(victim, signal.SIGKILL)
        _, err = proc.communicate(timeout=WAIT)
    assert proc.returncode == 0, err
    assert f"agents 3-4 (pid {victim}) was killed by SIGKILL; restarted as pid" in err
    new_pid = pid_of(tmp_path, "agent", 3)
    assert new_pid != victim and pid_of(tmp_path, "agent", 4) == new_pid
    procs = json.loads((tmp_path / "processes.json").read_text())
    assert next(p["restarts"] for p in procs if p["role"] == "agent" and p["id"] == 3) == 1
    assert next(p["restarts"] for p in procs if p["role"] == "agent" and p["id"] == 1) == 0
    got = json.loads((tmp_path / "metrics.json").read_text())
    [restart] = got["restarts"]
    assert (restart["id"], restart["old_pid"], restart["new_pid"]) == (3, victim, new_pid)
    assert restart["back_after_s"] is not None  # measured; reported, not asserted on
    print(f"agent 3 back after {restart['back_after_s']:.2f} s", file=sys.stderr)
    log = (tmp_path / "logs" / "agents-3-4.log").read_text()
    assert "restarting" in log and "joining at step" in log
    assert got["diverged"] is False and got["steps"] == 4000
    # The restarted agent reconverges: it rejoins along a 2 s trajectory (firmware_py.agent),
    # so over [7, 8] s it is back at the swarm's own level (which at dt = 2 ms is still
    # ~1e-2 .. 1e-4 from the initial transient): measured 2.1e-3 for real, 1.4e-6 .. 2e-4
    # emulated (swarm sim --outage). Restarted with the paper's law from where the failsafe left
    # the vehicle (error ~2) it was 0.3 for real and 0.24 .. 1.3 emulated, which fails.
    from sitl.simulator import Trace

    trace = Trace.load(str(tmp_path / "trace.npz"))
    y, y0 = trace.outputs()
    q = got["agents"].index(3)
    after_kill = trace.t >= 2.0
    peak = float(np.max(np.abs(y[after_kill, q, 0] - y0[after_kill, 0])))
    final = got["rms_tracking"][q]
    print(f"agent 3: peak error after the kill {peak:.3g}, final rms {final:.3g}", file=sys.stderr)
    starved = got["per_agent"]["1"]["lost_events"]
    if starved and final > 2e-2:
        # Agent 1 is no neighbour of agent 3: an input it lost is the leader stalling
        # (a CPU-starved machine), which this run then tested instead of the restart.
        pytest.skip(f"agent 1 lost its inputs {starved} times: the leader stalled")
    assert final <= 2e-2
    assert got["per_agent"]["3"]["numeric_faults"] == 0
    assert got["per_agent"]["4"]["numeric_faults"] == 0
    assert got["rms_tracking"][got["agents"].index(4)] <= 2e-2  # restarted with 3, back too
    others = [v for i, v in zip(got["agents"], got["rms_tracking"], strict=True) if i in (1, 2)]
    assert max(others) < peak
