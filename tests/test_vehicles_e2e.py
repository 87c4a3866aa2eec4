"""End to end: ``swarm run --vehicles`` flies vehicle SITLs started by hand, over real loopback.

Three vehicles (PX4-like and ArduPilot-like) run in this process (``sitl.vehicle.VehicleSim``,
real UDP/TCP sockets); ``swarm run`` starts the leader and one agent process per vehicle,
which arm, take off, fly the formation and land. Failures are injected with SIGKILL:
the leader (every vehicle must hold) and one agent (its vehicle holds through the
autopilot's offboard-loss failsafe, the others keep formation). Hold times are judged in
swarm time from the agents' records, never by the wall clock of a loaded machine.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from bus.frames import SwarmFrame
from firmware_py.realtime import restore_scheduling, try_realtime
from sitl.scenario import load
from sitl.vehicle import VehicleSim
from sitl.vehicle_dynamics import ControllerGains
from tests.helpers import free_endpoint, free_udp_port
from tools.vehicles import (
    FLYING,
    LAW_HOLD,
    MISSION_HOLD,
    formation_errors,
    load_record,
    vehicle_plan,
)

REPO = Path(__file__).resolve().parents[1]
REF = (47.397742, 8.545594, 488.0)
FRAME = SwarmFrame(*REF)
TAKEOFF = 2.0
WAIT = 120.0  # generous bound of a whole run on a loaded machine
# Quicker readiness, climbs and landings than the defaults keep each flight short.
SIM_KW = dict(
    ready_after_s=0.3,
    takeoff_speed=3.0,
    land_speed=1.5,
    land_disarm_s=0.3,
    gust_std=0.3,
    wind_mean_ned=(0.5, 0.3, 0.0),
    gains=ControllerGains(kp_xy=1.5, kp_z=1.5, kv_xy=3.0, kv_z=5.0),
)
OFFSETS = {1: (1.5, 0.0, 0.0), 2: (-0.75, 1.3, 0.0), 3: (-0.75, -1.3, 0.0)}


def scenario_text(duration: float) -> str:
    """Three vehicles, a triangle on a 2 m circle at 2 m; every agent a neighbour of the others."""
    agents = []
    for i, off in OFFSETS.items():
        agents.append(
            f"""
[[agents]]
id = {i}
model = "sitl.models:double_integrator"
model_args = {{ m = 3 }}
offset = [{off[0]}, {off[1]}, {off[2]}]
"""
        )
    return f"""
name = "e2e_triangle"
[sim]
dt = 0.02
duration = {duration}
rms_window = [{duration / 2}, {duration}]
[leader]
kind = "sine"
amplitude = [2.0, 2.0, 0.0]
omega = [0.3, 0.3, 0.3]
phase = [1.5707963267948966, 0.0, 0.0]
offset = [0.0, 0.0, {TAKEOFF}]
[graph]
edges = [[1, 2], [2, 3], [3, 1]]
leader = [[1, 1.0], [3, 1.0]]
[controller]
law = "barrier"
alpha = [1.2, 2.4]
beta_n = 0.85
K = [2.0, 2.0]
K0 = [0.5, 0.5]
omega = [0.2, 0.2]
p = [0.5, 0.5]
a = 5.0
[vehicles]
reference = [{REF[0]}, {REF[1]}, {REF[2]}]
takeoff = {TAKEOFF}
direct_baseline = false
land_timeout = 30.0
fence_min = [-20.0, -20.0, 0.5]
fence_max = [20.0, 20.0, 10.0]
""" + "".join(agents)


@pytest.fixture
def vehicles() -> Iterator[Callable[[list[str]], list[tuple[VehicleSim, str]]]]:
    """Vehicle SITLs started by hand, each at its own home near its formation slot."""
    started: list[VehicleSim] = []

    def _start(kinds: list[str]) -> list[tuple[VehicleSim, str]]:
        # Like the built-in SITLs of swarm run: the physics one SCHED_FIFO level above the
        # agents (best effort), or a loaded machine starves them and every state is stale.
        # Threads inherit the policy of the thread that starts them; this one goes back.
        rt = try_realtime(priority=11)
        try:
            return _start_sims(kinds)
        finally:
            restore_scheduling(rt["previous"])

    def _start_sims(kinds: list[str]) -> list[tuple[VehicleSim, str]]:
        out = []
        for k, (kind, (i, off)) in enumerate(zip(kinds, OFFSETS.items(), strict=True)):
            g = FRAME.to_geodetic(np.array([2.0 + off[0] + 0.5, off[1] - 0.5, 0.0]))
            home = (g.lat_deg, g.lon_deg, REF[2] + 0.1 * k)
            if kind == "px4":
                api = free_udp_port()
                sim = VehicleSim("px4", k, home, api_port=api, sim_port=0, seed=i, **SIM_KW)
                conn = f"udp:127.0.0.1:{api}"
            else:
                sim = VehicleSim("ardupilot", k, home, tcp_port=0, seed=i, **SIM_KW)
                conn = sim.conn
            started.append(sim.start())
            out.append((sim, conn))
        return out

    yield _start
    for sim in started:
        sim.stop()


def swarm_run(tmp_path: Path, conns: list[str], duration: float) -> subprocess.Popen:
    scen = tmp_path / "triangle.toml"
    scen.write_text(scenario_text(duration))
    argv = [
        sys.executable,
        "-m",
        "tools.cli",
        "run",
        str(scen),
        "--vehicles",
        ",".join(conns),
        "--arm",
        "--takeoff",
        str(TAKEOFF),
        "--out",
        str(tmp_path / "out"),
        "--listen",
        free_endpoint(),
        "--no-record",
        "--quiet",
    ]
    return subprocess.Popen(
        argv, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def finish(proc: subprocess.Popen) -> tuple[str, str]:
    try:
        return proc.communicate(timeout=WAIT)
    except subprocess.TimeoutExpired:
        proc.terminate()  # the launcher stops its parts on SIGTERM
        _, err = proc.communicate(timeout=30)
        pytest.fail(f"swarm run did not finish within {WAIT:g} s:\n{err[-2000:]}")


def eventually(cond: Callable[[], bool], timeout: float = WAIT) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.05)
    return cond()


def flying_formation(sims: list[VehicleSim]) -> bool:
    """Every vehicle is streaming consensus setpoints (non-zero acceleration feed-forward)."""
    for sim in sims:
        sp = sim.last_setpoint()
        if sp is None or sp.acc is None or not np.any(np.abs(sp.acc) > 1e-6):
            return False
        if sim.truth().mode not in ("OFFBOARD", "GUIDED"):
            return False
    return True


def pid_of(out: Path, role: str, ident: int) -> int:
    rows = json.loads((out / "processes.json").read_text())
    return next(r["pid"] for r in rows if r["role"] == role and r["id"] == ident)


def records(tmp_path: Path) -> dict[int, dict]:
    out = tmp_path / "out"
    return {i: load_record(out / f"vehicle-{i}.npz") for i in OFFSETS}


def test_px4_and_ardupilot_vehicles_fly_the_formation_and_land(tmp_path, vehicles) -> None:
    pairs = vehicles(["px4", "ardupilot", "px4"])
    proc = swarm_run(tmp_path, [c for _, c in pairs], duration=8.0)
    _, err = finish(proc)
    assert proc.returncode == 0, err[-3000:]
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert metrics["agents"] == [1, 2, 3]
    assert [v["autopilot"] for v in metrics["vehicles"]] == ["px4", "ardupilot", "px4"]
    assert all(v["landed"] is True for v in metrics["vehicles"])
    assert metrics["diverged"] is False and metrics["failed_parts"] == []
    # Converged from ~0.7 m off at take-off to a formation flown in the wind.
    assert all(v is not None and v < 0.3 for v in metrics["rms_tracking"]), metrics
    assert metrics["rms_direct"] == [None, None, None]  # baseline off in this scenario
    for sim, _ in pairs:
        truth = sim.truth()
        assert truth.landed and not truth.armed
        assert sim.counters["setpoints_applied"] > 100
    for rec in records(tmp_path).values():
        assert np.mean(rec["mode"][: int(8.0 / 0.02)] == FLYING) > 0.9


def test_killing_the_leader_makes_every_vehicle_hold(tmp_path, vehicles) -> None:
    pairs = vehicles(["px4", "px4", "ardupilot"])
    sims = [s for s, _ in pairs]
    proc = swarm_run(tmp_path, [c for _, c in pairs], duration=10.0)
    assert eventually(lambda: proc.poll() is not None or flying_formation(sims))
    time.sleep(1.0)  # some formation flight first
    os.kill(pid_of(tmp_path / "out", "leader", 0), signal.SIGKILL)
    _, err = finish(proc)
    assert proc.returncode == 1 and "leader" in err, err[-3000:]
    for i, rec in records(tmp_path).items():
        steps = int(10.0 / 0.02)
        mode, t, ref = rec["mode"][:steps], rec["t"][:steps], rec["ref_stamp"][:steps]
        last_ref = np.nanmax(ref)
        assert last_ref < 9.0, "the leader was killed mid-flight"
        after = (t > last_ref) & (mode != -1)
        held = np.isin(mode, (MISSION_HOLD, LAW_HOLD))
        first_hold = t[after & held].min()
        # The swarm-time delay from the last reference to the hold: leader_timeout + a step.
        assert first_hold - last_ref <= 2.0, (i, first_hold, last_ref)
        assert np.all(held[after & (t >= first_hold)]), f"agent {i} resumed without a leader"
        # Held means stopped: the vehicle's speed at the end of the hold.
        last = np.flatnonzero(after & held)[-1]
        assert np.linalg.norm(rec["vel"][last]) < 0.2
    for sim in sims:
        assert sim.truth().landed  # and the agents still landed them


def test_killing_one_agent_fails_safe_its_vehicle_and_the_others_keep_formation(
    tmp_path, vehicles
) -> None:
    pairs = vehicles(["px4", "px4", "ardupilot"])
    sims = [s for s, _ in pairs]
    proc = swarm_run(tmp_path, [c for _, c in pairs], duration=10.0)
    assert eventually(lambda: proc.poll() is not None or flying_formation(sims))
    time.sleep(1.0)
    os.kill(pid_of(tmp_path / "out", "agent", 2), signal.SIGKILL)
    _, err = finish(proc)
    assert proc.returncode == 1 and "agent 2" in err, err[-3000:]
    # Agent 2's PX4-like vehicle: offboard lost -> Hold (AUTO.LOITER) in the air.
    truth = sims[1].truth()
    assert sims[1].counters["offboard_loss_failsafes"] == 1
    assert truth.mode == "AUTO.LOITER" and truth.armed and not truth.landed
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert metrics["missing_records"] == [2] and metrics["rms_tracking"][1] is None
    sc = load(tmp_path / "triangle.toml")
    plan = vehicle_plan(sc)
    for i in (1, 3):
        rec = load_record(tmp_path / "out" / f"vehicle-{i}.npz")
        steps = sc.steps
        mode, t = rec["mode"][:steps], rec["t"][:steps]
        lost = np.flatnonzero(mode == LAW_HOLD)
        assert not lost.size or lost.size < 10  # dropped the edge, did not hold
        # Formation kept after the loss (the last third of the flight).
        late = t > 2.0 * sc.duration / 3.0
        err_norm = np.linalg.norm(formation_errors(sc, rec, plan.offsets[i])[:steps][late], axis=1)
        assert np.mean(mode[late] == FLYING) > 0.9
        assert float(np.sqrt(np.nanmean(err_norm**2))) < 0.3
        assert metrics["rms_tracking"][i - 1] < 0.3
    for k in (0, 2):
        assert sims[k].truth().landed
