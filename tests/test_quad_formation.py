"""The quad formation scenario: its vehicle tables, their validation, its metrics, its flight."""

from __future__ import annotations

import copy
import json
import math
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from bus.faults import FaultPlan
from bus.frames import Geodetic, SwarmFrame
from sitl.scenario import ScenarioError, from_dict, load
from sitl.simulator import InProcessSimulator
from tools.run import parse_vehicles
from tools.vehicle import add_parser as add_vehicle_parser
from tools.vehicle import sim_argv
from tools.vehicles import (
    DIRECT,
    FAULT_HOLD,
    FLYING,
    FlightRecord,
    direct_window,
    formation_ok,
    vehicle_metrics,
    vehicle_plan,
)

REPO = Path(__file__).resolve().parents[1]
SCENARIO = REPO / "sitl" / "scenarios" / "quad_formation.toml"


def raw() -> dict:
    return tomllib.loads(SCENARIO.read_text())


def test_scenario_is_a_quad_formation_in_wind() -> None:
    sc = load("quad_formation")
    plan = vehicle_plan(sc)
    assert len(sc.agent_ids) >= 3 and (sc.n, sc.m) == (2, 3)
    assert sc.dt == pytest.approx(0.02) and plan.rate_hz == pytest.approx(1.0 / sc.dt)
    kinds = {plan.vehicles[i].autopilot for i in sc.agent_ids}
    assert kinds == {"px4", "ardupilot"}
    assert all(plan.vehicles[i].gust_std > 0 for i in sc.agent_ids)
    # Homes (EKF origins) a few metres apart, all different.
    frame = SwarmFrame(*plan.reference)
    homes = [frame.to_enu(Geodetic(*plan.vehicles[i].home)) for i in sc.agent_ids]
    gaps = [np.linalg.norm(a[:2] - b[:2]) for k, a in enumerate(homes) for b in homes[k + 1 :]]
    assert 1.0 < min(gaps) and max(gaps) < 20.0
    # The leader: a circle of radius 5 m at 5 m altitude, 0.25 rad/s.
    ref = [0.0] * 9
    for t in np.linspace(0.0, 25.0, 11):
        sc.leader().derivatives(float(t), ref)
        assert math.hypot(ref[0], ref[3]) == pytest.approx(5.0)
        assert math.hypot(ref[1], ref[4]) == pytest.approx(1.25)
        assert ref[6] == pytest.approx(5.0) and ref[7] == 0.0
    offsets = {plan.offsets[i] for i in sc.agent_ids}
    assert len(offsets) == len(sc.agent_ids)  # one slot each


def test_the_law_converges_on_double_integrators_with_a_disturbance() -> None:
    # The same gains on the ideal plant with a 0.5 m/s^2 gust-like disturbance: converged,
    # and inside the acceleration limit once the take-off transient is over.
    overrides = [
        f"agents.{i}.model_args={{m=3, amplitude=0.5, frequency=0.2, phase={i}}}"
        for i in (1, 2, 3, 4)
    ]
    sc = load("quad_formation", overrides)
    result = InProcessSimulator(sc, FaultPlan()).run()
    assert not result.metrics["diverged"]
    assert max(result.metrics["rms_tracking"]) < 0.1
    k = int(sc.rms_window[0] / sc.dt)
    assert np.linalg.norm(result.trace.u[k:], axis=2).max() < vehicle_plan(sc).limits.max_accel


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda r: r["vehicles"].update(colour="red"), "vehicles: unknown key(s) ['colour']"),
        (lambda r: r["vehicles"].pop("reference"), "vehicles.reference = [lat, lon, alt]"),
        (lambda r: r["vehicles"].update(autopilot="inav"), "vehicles.autopilot must be one of"),
        (lambda r: r["vehicles"].update(takeoff=-1.0), "vehicles.takeoff must be > 0"),
        (lambda r: r["vehicles"].pop("fence_max"), "give both fence_min and fence_max"),
        (lambda r: r["vehicles"].update(max_accel=0.0), "vehicles.max_accel must be > 0"),
        (lambda r: r["vehicles"].update(rate_hz=1.0), "vehicles.rate_hz must be >= 2.5"),
        (lambda r: r["agents"][1]["vehicle"].update(kind=1), "agent 2: vehicle: unknown key(s)"),
        (lambda r: r["agents"][2]["vehicle"].update(autopilot="x"), "agent 3: vehicle.autopilot"),
        (lambda r: r["agents"][0]["vehicle"].update(home=[1.0, 2.0]), "agent 1: vehicle.home"),
        (lambda r: r["agents"][0].update(offset=[1.0, "a", 0.0]), "agent 1: offset[1]"),
        (lambda r: r["formation"].update(max_rsm=0.3), "formation: unknown key(s) ['max_rsm']"),
        (lambda r: r["formation"].update(max_rms=-0.3), "formation.max_rms must be > 0"),
    ],
)
def test_vehicle_tables_are_validated_with_named_errors(edit, message: str) -> None:
    data = copy.deepcopy(raw())
    edit(data)
    sc = from_dict(data, str(SCENARIO))
    with pytest.raises(ScenarioError) as err:
        vehicle_plan(sc)
    assert message in str(err.value)


def test_vehicles_need_three_axes_of_order_two() -> None:
    data = tomllib.loads((REPO / "sitl" / "scenarios" / "paper_case1.toml").read_text())
    data["vehicles"] = {"reference": [47.0, 8.0, 400.0]}
    with pytest.raises(ScenarioError, match="m = 3 axes of order n = 2"):
        vehicle_plan(from_dict(data))


def test_vehicles_flag_needs_one_connection_per_agent() -> None:
    assert parse_vehicles("udp:127.0.0.1:14540, tcp:127.0.0.1:5760", [1, 2]) == [
        "udp:127.0.0.1:14540",
        "tcp:127.0.0.1:5760",
    ]
    with pytest.raises(ValueError, match="1 connection.*for 2 agents"):
        parse_vehicles("udp:127.0.0.1:14540", [1, 2])


def _record(sc, plan, i: int, err: np.ndarray, direct_err: np.ndarray) -> FlightRecord:
    """A flight whose formation error is exactly ``err`` (and ``direct_err`` in the baseline)."""
    steps = sc.steps
    dsteps = len(direct_err)
    rec = FlightRecord(steps + dsteps)
    ref = [0.0] * 9
    for k in range(steps + dsteps):
        t = k * sc.dt
        sc.leader().derivatives(t, ref)
        rec.t[k] = rec.stamp[k] = t
        e = err[k] if k < steps else direct_err[k - steps]
        rec.pos[k] = np.array(ref[0::3]) + np.array(plan.offsets[i]) + e
        rec.vel[k] = 0.0
        rec.u[k] = [0.1 * i, 0.0, 0.0]
        rec.mode[k] = FLYING if k < steps else DIRECT
    return rec


def test_metrics_are_formation_errors_from_the_reported_positions(tmp_path) -> None:
    sc = load("quad_formation", ["sim.duration=4.0", "sim.rms_window=[2.0, 4.0]"])
    plan = vehicle_plan(sc)
    dsteps = int(round((plan.direct_settle_s + 2.0) / sc.dt))
    for i in (1, 2, 3):  # agent 4 has no record (killed)
        err = np.zeros((sc.steps, 3))
        err[:, 0] = 0.1 * i  # a constant east error of 0.1 i m
        err[:, 2] = 0.2
        direct = np.zeros((dsteps, 3))
        direct[:, 1] = 0.05 * i
        _record(sc, plan, i, err, direct).save(tmp_path / f"vehicle-{i}.npz")
    m = vehicle_metrics(sc, plan, tmp_path, "realtime", {"extra": 1})
    assert m["agents"] == [1, 2, 3, 4] and m["missing_records"] == [4]
    for k, i in enumerate((1, 2, 3)):
        assert m["rms_tracking"][k] == pytest.approx(math.hypot(0.1 * i, 0.2))
        assert m["rms_direct"][k] == pytest.approx(0.05 * i)
        assert m["max_abs_u"][k] == pytest.approx(0.1 * i)
    assert m["rms_tracking"][3] is None and m["rms_direct"][3] is None
    assert m["direct_window"] == list(direct_window(sc, plan))
    assert m["formation_ok"] is False and m["extra"] == 1 and m["diverged"] is False


def test_formation_acceptance_limits() -> None:
    plan = vehicle_plan(load("quad_formation"))  # max_rms 0.3, max_ratio_direct 2
    assert formation_ok(plan, [0.1, 0.2], [0.1, 0.1]) is True
    assert formation_ok(plan, [0.1, 0.25], [0.1, 0.1]) is False  # 2.5 x direct
    assert formation_ok(plan, [0.1, 0.35], [0.2, 0.2]) is False  # above 0.3 m
    assert formation_ok(plan, [0.1, None], [0.1, 0.1]) is False


def test_swarm_vehicle_takes_the_vehicle_from_the_scenario() -> None:
    import argparse

    parser = argparse.ArgumentParser()
    add_vehicle_parser(parser.add_subparsers())
    args = parser.parse_args(["vehicle", str(SCENARIO), "--id", "3", "--tcp-port", "0"])
    argv = sim_argv(args)
    from sitl.vehicle import build_parser

    got = build_parser().parse_args(argv)
    assert got.autopilot == "ardupilot" and got.instance == 2 and got.tcp_port == 0
    assert got.home == pytest.approx((47.3977285, 8.5456272, 487.8))
    assert got.wind == (1.5, 1.0, 0.0) and got.gust_std == pytest.approx(0.8)
    # Explicit flags win over the scenario.
    args = parser.parse_args(["vehicle", str(SCENARIO), "--id", "3", "--autopilot", "px4"])
    assert build_parser().parse_args(sim_argv(args)).autopilot == "px4"


def test_swarm_vehicle_process_listens_and_stops_on_sigterm() -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "vehicle", "quad_formation", "--id", "3"]
        + ["--tcp-port", "0"],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = json.loads(proc.stdout.readline())
        assert line["event"] == "listening" and line["autopilot"] == "ardupilot"
        assert line["conn"].startswith("tcp:127.0.0.1:")
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    assert proc.returncode == 0


@pytest.mark.slow
def test_quad_formation_acceptance(tmp_path) -> None:
    """The whole scenario: 4 SITLs in wind, formation <= 0.3 m and <= 2 x the direct baseline."""
    out = tmp_path / "out"
    done = subprocess.run(
        [sys.executable, "-m", "tools.cli", "run", "quad_formation", "--mode", "realtime"]
        + ["--out", str(out), "--quiet", "--no-record"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    m = json.loads((out / "metrics.json").read_text())
    print(json.dumps({k: m[k] for k in ("rms_tracking", "rms_direct", "max_abs_u")}))
    assert all(v["landed"] for v in m["vehicles"])
    for rms, direct in zip(m["rms_tracking"], m["rms_direct"], strict=True):
        assert rms <= 0.3 and rms <= 2.0 * direct
    assert m["formation_ok"] is True


def test_the_first_mapping_diverges_on_ardupilot_and_is_flagged_and_held(tmp_path) -> None:
    """The old setpoint mapping (the measured state moved ahead with u) on ArduPilot.

    It diverged on the real ArduCopter SITL (RMS 19-54 m, |u| to 8,300). Our ArduPilot-like
    SITLs, with GUIDED's target shaping learnt from a real trace (test_guided_trace.py),
    show it too; the formation health check stops the flight and holds the vehicles.
    """
    out = tmp_path / "out"
    overrides = [
        'vehicles.mapping="state"',
        'vehicles.autopilot="ardupilot"',
        "sim.duration=16.0",
        "sim.rms_window=[8.0, 16.0]",
        "vehicles.direct_baseline=false",
    ]
    done = subprocess.run(
        [sys.executable, "-m", "tools.cli", "run", "quad_formation", "--mode", "realtime"]
        + [a for o in overrides for a in ("--set", o)]
        + ["--out", str(out), "--quiet", "--no-record"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    m = json.loads((out / "metrics.json").read_text())
    assert m["diverged"] is True and m["formation_ok"] is False
    assert m["formation_faults"] and max(m["rms_tracking"]) > 1.0, m["rms_tracking"]
    sc = load("quad_formation", overrides)
    for i, why in m["formation_faults"].items():
        assert "formation error" in why or "limits" in why
        rec = np.load(out / f"vehicle-{i}.npz")
        held = rec["mode"][: sc.steps] == FAULT_HOLD
        first = int(np.flatnonzero(held)[0])
        assert np.all(held[first:])  # held to the end of the window, not flown on
        # Braked to a stop near where it was held (no further than it takes to stop from
        # the speeds reached), not flown on towards the fence.
        moved = np.linalg.norm(rec["pos"][first : sc.steps] - rec["pos"][first], axis=1)
        assert moved.max() < 10.0
    assert all(v["landed"] for v in m["vehicles"])
