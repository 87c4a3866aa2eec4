"""``swarm bench --only ardupilot``: the formation flown on ArduPilot's own SITL.

Runs when ``ARDUPILOT_SITL`` names an ``arducopter`` SITL binary (sitl/ardupilot.py);
otherwise the section reports ``ardupilot_skipped`` with the reason. It starts four
real vehicles at the scenario's homes together with ``swarm run quad_formation
--vehicles ... --arm --takeoff 5`` (a cold start, as a user would), and reports:

* ``ardupilot_ready_s``: from launch until the formation flight started (every vehicle
  connected, EKF position, armed, airborne: the start-up a field team waits for);
* ``ardupilot_rms_formation`` / ``ardupilot_rms_direct``: per agent RMS formation error
  (m) of the consensus flight and of the direct baseline, from the vehicles' reported
  positions; ``ardupilot_worst_rms_formation``, ``ardupilot_worst_ratio_direct``;
* ``ardupilot_cpu_cores``: CPU of the swarm's processes and the vehicles over the run.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]


def bench_ardupilot(tmp: Path, timeout_s: float = 900.0) -> dict[str, Any]:
    import psutil

    from sitl.ardupilot import ArduPilotSitl, stop
    from sitl.scenario import load

    from .vehicles import vehicle_plan

    sitl, why = ArduPilotSitl.from_env()
    if sitl is None:
        return {"ardupilot_skipped": why}
    sc = load("quad_formation")
    plan = vehicle_plan(sc)
    out = tmp / "ardupilot"
    started = time.monotonic()
    vehicles = sitl.start(
        tmp / "arducopter", [plan.vehicles[i].home for i in sc.agent_ids], rt_priority=11
    )
    wall0 = time.time()
    try:
        argv = [sys.executable, "-m", "tools.cli", "run", "quad_formation", "--mode", "realtime"]
        argv += ["--vehicles", ",".join(v.conn for v in vehicles), "--arm", "--takeoff", "5"]
        argv += ["--out", str(out), "--quiet", "--no-record"]
        proc = subprocess.Popen(argv, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        watched = [psutil.Process(v.proc.pid) for v in vehicles] + [psutil.Process(proc.pid)]
        cpu = 0.0
        deadline = started + timeout_s
        while proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.5)
        if proc.poll() is None:
            proc.kill()
        wall = time.monotonic() - started
        for p in watched:
            try:
                times = p.cpu_times()
                cpu += times.user + times.system + times.children_user + times.children_system
            except psutil.Error:
                pass
        _, err = proc.communicate()
    finally:
        stop(vehicles)
    try:
        m = json.loads((out / "metrics.json").read_text())
    except (OSError, ValueError):
        return {"ardupilot_error": err.decode(errors="replace")[-2000:]}
    # Start-up: from launch to the first agent flying the formation (every vehicle up).
    formation_walls = []
    for i in sc.agent_ids:
        try:
            report = json.loads((out / f"agent-{i}.json").read_text())
        except (OSError, ValueError):
            continue
        events = (report.get("vehicle") or {}).get("events") or []
        formation_walls += [e["wall"] for e in events if e.get("event") == "formation"]
    ready_s = min(formation_walls) - wall0 if formation_walls else None
    rms, direct = m["rms_tracking"], m["rms_direct"]
    ratios = [r / d for r, d in zip(rms, direct, strict=True) if r is not None and d]
    return {
        "ardupilot_ready_s": ready_s,
        "ardupilot_rms_formation": rms,
        "ardupilot_rms_direct": direct,
        "ardupilot_worst_rms_formation": max((r for r in rms if r is not None), default=None),
        "ardupilot_worst_ratio_direct": max(ratios, default=None),
        "ardupilot_formation_ok": m.get("formation_ok"),
        "ardupilot_formation_faults": m.get("formation_faults"),
        "ardupilot_cpu_cores": cpu / wall if wall > 0 else None,
        "ardupilot_exit_code": proc.returncode,
    }
