"""The formation on ArduPilot's own SITL: what the field will fly, not our model of it.

Runs only when ``ARDUPILOT_SITL`` names an ``arducopter`` SITL binary (see
sitl/ardupilot.py; ``ARDUPILOT_DEFAULTS`` its copter.parm); skipped with the reason
otherwise, so ``make test`` needs none. Four real vehicles are started once for the
module at the scenario's homes; every test then runs ``swarm run quad_formation
--vehicles ... --arm --takeoff 5`` on them (they land at the end of each run). The first
run waits for the cold EKF start (~42 s). Judged like the issue: every agent's RMS
formation error <= 0.3 m and <= 2x its direct baseline, the direct baseline <= 0.15 m.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from sitl.ardupilot import ArduPilotSitl, ArduPilotVehicle, stop
from sitl.scenario import load
from tools.vehicles import (
    FLYING,
    LAW_HOLD,
    MISSION_HOLD,
    STAGE_NAME,
    load_record,
    vehicle_plan,
)

REPO = Path(__file__).resolve().parents[1]
SITL, WHY = ArduPilotSitl.from_env()
pytestmark = pytest.mark.skipif(SITL is None, reason=WHY)
RUN_TIMEOUT = 600.0


@pytest.fixture(scope="module")
def vehicles(tmp_path_factory) -> Iterator[list[ArduPilotVehicle]]:
    assert SITL is not None
    sc = load("quad_formation")
    plan = vehicle_plan(sc)
    homes = [plan.vehicles[i].home for i in sc.agent_ids]
    started = SITL.start(tmp_path_factory.mktemp("arducopter"), homes, rt_priority=11)
    yield started
    stop(started)


def swarm_run(out: Path, vehicles: list[ArduPilotVehicle], *extra: str) -> subprocess.Popen:
    argv = [sys.executable, "-m", "tools.cli", "run", "quad_formation", "--mode", "realtime"]
    argv += ["--vehicles", ",".join(v.conn for v in vehicles), "--arm", "--takeoff", "5"]
    argv += ["--out", str(out), "--quiet", "--no-record", *extra]
    return subprocess.Popen(argv, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)  # fmt: skip


def finish(proc: subprocess.Popen) -> tuple[str, str]:
    try:
        return proc.communicate(timeout=RUN_TIMEOUT)
    except subprocess.TimeoutExpired:
        proc.terminate()
        _, err = proc.communicate(timeout=60)
        pytest.fail(f"swarm run did not finish within {RUN_TIMEOUT:g} s:\n{err[-3000:]}")


def metrics(out: Path) -> dict:
    m = json.loads((out / "metrics.json").read_text())
    print(json.dumps({k: m.get(k) for k in ("rms_tracking", "rms_direct", "max_abs_u",
                                            "formation_faults")}))  # fmt: skip
    return m


def pid_of(out: Path, role: str, ident: int) -> int:
    rows = json.loads((out / "processes.json").read_text())
    return next(r["pid"] for r in rows if r["role"] == role and r["id"] == ident)


def wait_flying(proc: subprocess.Popen, out: Path, seconds: float) -> None:
    """Until every vehicle is airborne (its agent's readiness stage), then ``seconds`` more."""
    stages = [out / "logs" / STAGE_NAME.format(id=i) for i in load("quad_formation").agent_ids]

    def airborne() -> bool:
        try:
            return all(p.read_text().strip() == "airborne" for p in stages)
        except OSError:
            return False

    deadline = time.monotonic() + RUN_TIMEOUT
    while time.monotonic() < deadline and proc.poll() is None:
        if airborne():
            time.sleep(seconds)
            return
        time.sleep(0.5)
    pytest.fail("the vehicles never all got airborne")


def test_the_formation_flies_on_real_arducopter_within_its_limits(tmp_path, vehicles) -> None:
    out = tmp_path / "out"
    proc = swarm_run(out, vehicles)
    _, err = finish(proc)
    assert proc.returncode == 0, err[-3000:]
    m = metrics(out)
    assert m["diverged"] is False and not m["formation_faults"]
    assert all(v["landed"] for v in m["vehicles"])
    for rms, direct in zip(m["rms_tracking"], m["rms_direct"], strict=True):
        assert rms <= 0.3 and rms <= 2.0 * direct
        assert direct <= 0.15  # the setpoint stream, its feed-forward and the origins are right
    assert m["formation_ok"] is True


def test_with_latency_and_loss_on_the_swarm_links(tmp_path, vehicles) -> None:
    out = tmp_path / "out"
    proc = swarm_run(out, vehicles, "--latency", "5ms", "--loss", "10%", "--seed", "1")
    _, err = finish(proc)
    assert proc.returncode == 0, err[-3000:]
    m = metrics(out)
    assert m["diverged"] is False
    assert all(rms <= 0.5 for rms in m["rms_tracking"])


def test_killing_the_leader_holds_every_real_vehicle_within_2_s(tmp_path, vehicles) -> None:
    out = tmp_path / "out"
    proc = swarm_run(out, vehicles, "--set", "vehicles.direct_baseline=false")
    wait_flying(proc, out, 20.0)
    os.kill(pid_of(out, "leader", 0), signal.SIGKILL)
    _, err = finish(proc)
    assert proc.returncode == 1 and "leader" in err, err[-3000:]
    sc = load("quad_formation")
    for i in sc.agent_ids:
        rec = load_record(out / f"vehicle-{i}.npz")
        steps = sc.steps
        mode, t, ref = rec["mode"][:steps], rec["t"][:steps], rec["ref_stamp"][:steps]
        last_ref = np.nanmax(ref)
        after = (t > last_ref) & (mode != -1)
        held = np.isin(mode, (MISSION_HOLD, LAW_HOLD))
        first_hold = t[after & held].min()
        assert first_hold - last_ref <= 2.0, (i, first_hold, last_ref)
        assert np.all(held[after & (t >= first_hold)])
        last = np.flatnonzero(after & held)[-1]
        assert np.linalg.norm(rec["vel"][last]) < 0.3  # held means stopped


def test_killing_one_agent_leaves_its_vehicle_to_guided_and_the_others_in_formation(
    tmp_path, vehicles
) -> None:
    out = tmp_path / "out"
    proc = swarm_run(out, vehicles, "--set", "vehicles.direct_baseline=false")
    wait_flying(proc, out, 20.0)
    os.kill(pid_of(out, "agent", 2), signal.SIGKILL)
    _, err = finish(proc)
    assert proc.returncode == 1 and "agent 2" in err, err[-3000:]
    m = metrics(out)
    assert m["missing_records"] == [2]
    for k, i in enumerate(m["agents"]):
        if i == 2:
            continue
        rec = load_record(out / f"vehicle-{i}.npz")
        assert np.mean(rec["mode"][: load("quad_formation").steps] == FLYING) > 0.9
        assert m["rms_tracking"][k] <= 0.5
    # Agent 2's vehicle, left without its companion: ArduPilot's GUID_TIMEOUT stops it and
    # it hovers in GUIDED (checked from its own telemetry).
    from bus.frames import SwarmFrame
    from bus.mavlink_adapter import VehicleLink

    plan = vehicle_plan(load("quad_formation"))
    with VehicleLink(vehicles[1].conn, SwarmFrame(*plan.reference)) as link:
        link.wait_ready(30.0)
        s = link.wait_until(lambda s: True, 5.0, "a state")
        status = link.status()
        assert status.mode == "GUIDED" and status.armed
        assert np.linalg.norm(s.vel_enu) < 0.5
        link.land()
        link.wait_until(lambda s: not link.status().armed, 60.0, "landed and disarmed")
