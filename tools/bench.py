"""``swarm bench [--json] [--quick]``: the runtime's performance figures, measured on this machine.

Sections (keys in docs/performance.md):

* firmware: one agent's ``AgentController`` sense+act, step time and allocations,
  for the full-state law (paper case 1) and the output-feedback law (paper case 2),
  replayed from inputs recorded in the in-process simulator (the replay is exact:
  every replayed u equals the simulator's, which the bench checks);
* bus: one-way latency of an agent state between two processes, ours vs bare Zenoh;
* loop: ``FixedStepLoop`` jitter at 1 kHz with the agent step inside vs sleep only;
* lockstep / in-process real-time factors of paper case 1 (and a profile of the latter);
* the largest ring-plus-chords swarm that runs in real time at 1 kHz, its CPU per agent
  process, and the CPU of a bare Zenoh process with the same message rates;
* ardupilot: quad_formation flown on four real ArduCopter SITL vehicles, when
  ``ARDUPILOT_SITL`` names one (tools/bench_ardupilot.py); skipped with the reason otherwise.

Measurements that need a process of their own run in ``tools.bench_workers``.
"""

from __future__ import annotations

import argparse
import cProfile
import gc
import json
import math
import os
import platform
import pstats
import subprocess
import sys
import tempfile
import threading
import time
import tracemalloc
from array import array
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from firmware_py.signals import LeaderSlot, NeighbourSlot
from sitl.scenario import Scenario, load
from sitl.simulator import InProcessSimulator

from .common import Progress, fmt, free_port

REPO = Path(__file__).resolve().parents[1]
FIRMWARE_AGENT = 1  # paper case 1: neighbours 2 and 4, b = 1


@dataclass(frozen=True)
class Sizes:
    """How long each measurement runs (full, --quick, --smoke)."""

    firmware_warmup: int
    firmware_steps: int
    bus_samples: int
    bus_warmup: int
    loop_seconds: float
    lockstep_duration: float
    inproc_duration: float
    profile_duration: float
    search_seconds: float
    search_max_agents: int
    bare_seconds: float
    realtime_seconds: float = 15.0  # paper case 1 in real time, with and without a busy loop
    # lockstep_cost_ratio_N: (N, simulated seconds) of the ring-plus-chords swarms.
    cost_ratio_runs: tuple[tuple[int, float], ...] = ((8, 3.0), (32, 1.0), (64, 0.5))


FULL = Sizes(1000, 10_000, 5000, 500, 10.0, 15.0, 15.0, 3.0, 10.0, 64, 10.0)
QUICK = Sizes(
    1000, 10_000, 2000, 300, 2.0, 3.0, 3.0, 1.0, 2.0, 8, 3.0, 6.0, ((8, 1.0), (32, 0.4), (64, 0.3))
)
# Seconds-long, for tests of the plumbing; the numbers mean nothing.
SMOKE = Sizes(100, 300, 200, 50, 0.3, 0.2, 0.3, 0.1, 0.5, 2, 0.5, 0.5, ((8, 0.3),))
COST_RATIO_AGENTS = (8, 32, 64)  # every lockstep_cost_ratio_N key (None if not measured)

TARGETS = {
    "firmware_step_us_p50": ("<=", 30.0),
    "firmware_step_us_p99": ("<=", 100.0),
    "firmware_alloc_net_bytes": ("<=", 64),
    "firmware_alloc_peak_bytes": ("<=", 2048),
    "firmware_output_step_us_p50": ("<=", 30.0),
    "firmware_output_step_us_p99": ("<=", 100.0),
    "firmware_output_alloc_net_bytes": ("<=", 64),
    "firmware_output_alloc_peak_bytes": ("<=", 2048),
    "bus_overhead_ratio": ("<=", 1.5),
    "loop_overrun_fraction": ("<=", 0.001),
    "lockstep_realtime_factor": (">=", 2.0),
    "inproc_realtime_factor": (">=", 5.0),
    "max_agents_realtime_1khz": (">=", 8),
    # Issue 14 (its targets are for the final design with agent hosts).
    "realtime_cpu_cores_per_process": ("<=", 1.4),
    "max_agents_realtime_1khz_per_process": (">=", 6),
    "lockstep_cost_ratio_32": ("<=", 4.0),
}


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "bench",
        help="measure step time, allocations, bus latency, loop jitter, real-time factors",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    size = p.add_mutually_exclusive_group()
    size.add_argument("--quick", action="store_true", help="shorter runs (under 3 min)")
    size.add_argument(
        "--smoke", action="store_true", help="seconds-long runs that only test the plumbing"
    )
    p.add_argument(
        "--only",
        action="append",
        default=[],
        choices=SECTION_NAMES,
        help="run only this section (repeatable)",
    )
    p.add_argument(
        "--rt-priority",
        type=int,
        default=10,
        metavar="N",
        help="SCHED_FIFO priority of the loop worker and of swarm run realtime (best "
        "effort; 0: normal scheduling)",
    )
    p.add_argument("--keep", metavar="DIR", help="keep the runs' folders here")
    p.set_defaults(func=run)


# -- machine ----------------------------------------------------------------------------------


def machine_info() -> dict[str, Any]:
    import importlib.metadata as md

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        zenoh_version = md.version("eclipse-zenoh")
    except md.PackageNotFoundError:
        zenoh_version = "unknown"
    return {
        "cpu_model": cpu,
        "cpu_cores": os.cpu_count() or 0,
        "cpus_allowed": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "python": platform.python_version(),
        "zenoh": zenoh_version,
        "kernel": platform.release(),
        "loadavg_start": list(os.getloadavg()),
    }


def git_commit() -> dict[str, Any]:
    def git(*argv: str) -> str:
        try:
            out = subprocess.run(
                ["git", *argv], cwd=REPO, capture_output=True, text=True, timeout=10
            )
        except (OSError, subprocess.TimeoutExpired):
            return ""
        return out.stdout.strip() if out.returncode == 0 else ""

    return {"commit": git("rev-parse", "HEAD") or "unknown", "dirty": bool(git("status", "-s"))}


# -- firmware: record in the simulator, replay the controller alone ---------------------------


@dataclass
class Recording:
    """One agent's inputs and outputs, step by step, from an in-process run."""

    scenario: str
    overrides: list[str]
    agent_id: int
    # Firmware level: (t, meas, active ids, slot fields per neighbour, leader fields, op, u).
    steps: list[tuple]
    # Node level: (t, [(kind, sender, payload), ...]) as the bus would deliver them.
    events: list[tuple[float, list[tuple[str, int, bytes]]]]
    u: list[list[float]]


def _slot_fields(s: NeighbourSlot) -> tuple:
    return (list(s.x), list(s.nu), list(s.v), s.v_valid, s.stamp, s.step, s.seq, s.valid)


def _leader_fields(s: LeaderSlot) -> tuple:
    return (list(s.y), s.stamp, s.step, s.seq, s.valid)


def record_agent(scenario: str, agent_id: int, steps: int) -> Recording:
    """Run ``scenario`` in the in-process simulator for ``steps`` steps, recording agent i."""
    base = load(scenario)
    duration = steps * base.dt
    overrides = [f"sim.duration={duration!r}", f"sim.rms_window=[0.0, {duration!r}]"]
    sc = load(scenario, overrides)
    sim = InProcessSimulator(sc)
    node = sim.nodes[agent_id]
    c = node.controller
    table = node.table
    rec = Recording(scenario, overrides, agent_id, [], [], [])
    pending: list[tuple[str, int, bytes]] = []
    current: dict[str, Any] = {}

    # Instance attributes shadow the methods: the simulator runs unchanged around them.
    orig_ref, orig_meas, orig_state = node.receive_ref, node.receive_meas, node.receive_state
    orig_sense, orig_act, orig_hold = c.sense, c.act, c.hold

    def receive_ref(payload: bytes, now: float) -> None:
        pending.append(("ref", 0, payload))
        orig_ref(payload, now)

    def receive_meas(payload: bytes, now: float) -> bool:
        pending.append(("meas", agent_id, payload))
        return orig_meas(payload, now)

    def receive_state(sender: int, payload: bytes, now: float) -> None:
        pending.append(("state", sender, payload))
        orig_state(sender, payload, now)

    def sense(t: float) -> None:
        current["t"], current["meas"] = t, list(c.meas)
        orig_sense(t)

    def finish(op: str, active: Sequence[NeighbourSlot], u: list[float]) -> None:
        t = current["t"]
        rec.steps.append(
            (
                t,
                current["meas"],
                tuple(s.agent_id for s in active),
                [_slot_fields(s) for s in table.slots],
                _leader_fields(node.leader.slot),
                op,
                list(u),
            )
        )
        rec.events.append((t, list(pending)))
        rec.u.append(list(u))
        pending.clear()

    def act(t: float, slots: Sequence[NeighbourSlot], leader: LeaderSlot) -> list[float]:
        u = orig_act(t, slots, leader)
        finish("act", slots, u)
        return u

    def hold(t: float) -> list[float]:
        u = orig_hold(t)
        finish("hold", (), u)
        return u

    node.receive_ref, node.receive_meas, node.receive_state = (
        receive_ref,
        receive_meas,
        receive_state,
    )
    c.sense, c.act, c.hold = sense, act, hold
    sim.run()
    return rec


def _load_step(rec_step: tuple, meas: list[float], slots: list[NeighbourSlot], leader: LeaderSlot):
    """Write one recorded step's inputs into the controller's buffers (the runtime's job).

    Written so that it allocates nothing itself (no zip, no tuple packing), so the
    tracemalloc figures are the controller's.
    """
    meas[:] = rec_step[1]
    fields = rec_step[3]
    for i in range(len(slots)):
        s = slots[i]
        f = fields[i]
        s.x[:] = f[0]
        s.nu[:] = f[1]
        s.v[:] = f[2]
        s.v_valid = f[3]
        s.stamp = f[4]
        s.step = f[5]
        s.seq = f[6]
        s.valid = f[7]
    lf = rec_step[4]
    leader.y[:] = lf[0]
    leader.stamp = lf[1]
    leader.step = lf[2]
    leader.seq = lf[3]
    leader.valid = lf[4]


def _replayer(rec: Recording) -> tuple[Any, list[NeighbourSlot], LeaderSlot, list[tuple]]:
    """A fresh controller built as the simulator built it, its input slots, and per-step
    (inputs, active slot list) tuples prepared up front so the replay loop allocates nothing."""
    sc = load(rec.scenario, rec.overrides)
    c = sc.make_agent(rec.agent_id)
    slots = [
        NeighbourSlot(j, w, sc.n, sc.m) for j, w in sorted(sc.neighbours(rec.agent_id).items())
    ]
    leader = LeaderSlot(sc.n, sc.m)
    by_id = {s.agent_id: s for s in slots}
    active_lists: dict[tuple[int, ...], list[NeighbourSlot]] = {}
    plan = []
    for st in rec.steps:
        ids = st[2]
        active = active_lists.setdefault(ids, [by_id[j] for j in ids])
        plan.append((st, st[0], active, st[5] == "hold", st[6]))
    return c, slots, leader, plan


def _replay_steps(
    c: Any, slots: list[NeighbourSlot], leader: LeaderSlot, plan: list[tuple]
) -> None:
    meas = c.meas
    for st, t, active, hold, _u in plan:
        _load_step(st, meas, slots, leader)
        c.sense(t)
        if hold:
            c.hold(t)
        else:
            c.act(t, active, leader)


def bench_firmware(rec: Recording, warmup: int, steps: int, rounds: int = 3) -> dict[str, Any]:
    """Step time (perf_counter_ns around sense+act) and tracemalloc over ``steps`` steps.

    Timing: ``rounds`` replays on fresh controllers; each percentile is the best round's
    (the machine is shared: a round another process preempted says little about the code).
    Allocations: a fresh controller, traced from before its warm-up (so free lists are
    filled as in steady state); net is the growth of blocks allocated in firmware_py/ over
    the measured steps, peak the largest traced memory above the start (harness included).
    """
    if warmup + steps > len(rec.steps):
        raise ValueError(f"recording has {len(rec.steps)} steps, need {warmup + steps}")
    clock = time.perf_counter_ns
    round_stats = []
    mismatches = 0
    for _ in range(rounds):
        c, slots, leader, plan = _replayer(rec)
        times = array("q", bytes(8 * steps))
        meas = c.meas
        for i, (st, t, active, hold, u_rec) in enumerate(plan[: warmup + steps]):
            _load_step(st, meas, slots, leader)
            t0 = clock()
            c.sense(t)
            u = c.hold(t) if hold else c.act(t, active, leader)
            t1 = clock()
            if i >= warmup:
                times[i - warmup] = t1 - t0
            if u != u_rec:
                mismatches += 1
        us = np.frombuffer(times, dtype=np.int64).astype(np.float64) / 1e3
        p50, p90, p99 = np.percentile(us, [50.0, 90.0, 99.0])
        round_stats.append(
            {"p50": float(p50), "p90": float(p90), "p99": float(p99), "max": float(us.max())}
        )

    c, slots, leader, plan = _replayer(rec)
    warm, measured = plan[:warmup], plan[warmup : warmup + steps]
    in_firmware = [tracemalloc.Filter(True, "*/firmware_py/*")]
    gc.collect()  # before tracing: a full collection empties the free lists
    tracemalloc.start()
    try:
        _replay_steps(c, slots, leader, warm)
        before = tracemalloc.take_snapshot().filter_traces(in_firmware)
        tracemalloc.reset_peak()
        start = tracemalloc.get_traced_memory()[0]
        _replay_steps(c, slots, leader, measured)
        end, peak = tracemalloc.get_traced_memory()
        after = tracemalloc.take_snapshot().filter_traces(in_firmware)
    finally:
        tracemalloc.stop()
    net_firmware = sum(d.size_diff for d in after.compare_to(before, "filename"))
    return {
        "step_us_p50": min(r["p50"] for r in round_stats),
        "step_us_p99": min(r["p99"] for r in round_stats),
        "alloc_net_bytes": int(net_firmware),
        "alloc_peak_bytes": int(peak - start),
        "alloc_net_bytes_with_harness": int(end - start),
        "timing_rounds": round_stats,
        "steps": steps,
        "warmup_steps": warmup,
        "replay_mismatches": mismatches,
    }


# -- workers ----------------------------------------------------------------------------------


def _worker(*argv: str) -> list[str]:
    return [sys.executable, "-m", "tools.bench_workers", *argv]


def _last_json(text: str, what: str) -> dict[str, Any]:
    for line in reversed(text.strip().splitlines()):
        line = line.strip()
        if line.startswith("{"):
            return json.loads(line)
    raise RuntimeError(f"{what}: no result (output: {text[-500:]!r})")


def _child_env() -> dict[str, str]:
    path = os.environ.get("PYTHONPATH", "")
    return dict(os.environ, PYTHONPATH=f"{REPO}{os.pathsep}{path}" if path else str(REPO))


def bench_bus(sizes: Sizes) -> dict[str, Any]:
    """One-way latency, ours vs bare Zenoh, interleaved between two worker processes."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    common = ["--samples", str(sizes.bus_samples), "--warmup", str(sizes.bus_warmup)]
    timeout = 2 * (sizes.bus_samples + sizes.bus_warmup) / 1000 + 30
    env = _child_env()
    recv = subprocess.Popen(
        _worker("oneway-recv", "--listen", endpoint, *common, "--timeout", str(timeout)),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,
        env=env,
    )
    try:
        assert recv.stdout is not None
        ready = recv.stdout.readline()
        if '"ready"' not in ready:
            raise RuntimeError(f"oneway receiver did not start: {recv.stderr.read()[-500:]}")
        send = subprocess.run(
            _worker("oneway-send", "--connect", endpoint, *common, "--timeout", "30"),
            capture_output=True,
            text=True,
            cwd=REPO,
            env=env,
            timeout=timeout + 30,
        )
        sent = _last_json(send.stdout, f"oneway sender ({send.stderr[-300:]})")
        out, err = recv.communicate(timeout=timeout + 30)
        got = _last_json(out, f"oneway receiver ({err[-300:]})")
    finally:
        if recv.poll() is None:
            recv.kill()
            recv.wait()
    ours, raw = got["ours"], got["raw"]
    ratio = ours["p50"] / raw["p50"] if raw["p50"] and raw["p50"] > 0 else None
    return {
        "bus_oneway_us_p50": ours["p50"],
        "bus_oneway_us_p99": ours["p99"],
        "zenoh_raw_oneway_us_p50": raw["p50"],
        "zenoh_raw_oneway_us_p99": raw["p99"],
        "bus_overhead_ratio": ratio,
        "bus_detail": {
            "ours": ours,
            "raw": raw,
            "payload_bytes": sent.get("payload_bytes"),
            # Where our extra goes: stamp -> put returned at the sender (ours: encode_state
            # + Publisher.put), and NeighbourTable.offer at the receiver (decode + store).
            "send_ours": sent.get("send_ours"),
            "send_raw": sent.get("send_raw"),
            "ours_offer": got.get("ours_offer"),
            "pacing_hz_per_path": 1000,
            "warmup_dropped": sizes.bus_warmup,
        },
    }


def bench_loop(rec: Recording, sizes: Sizes, rt_priority: int, tmp: Path) -> dict[str, Any]:
    """FixedStepLoop at 1 kHz with the recorded agent step inside, and the bare baseline."""
    import pickle

    path = tmp / "loop-recording.pkl"
    with open(path, "wb") as f:
        pickle.dump(
            {
                "scenario": rec.scenario,
                "overrides": rec.overrides,
                "agent_id": rec.agent_id,
                "events": rec.events,
                "u": rec.u,
                "warmup": sizes.firmware_warmup,
            },
            f,
        )
    argv = ["loop", "--recording", str(path), "--seconds", str(sizes.loop_seconds)]
    argv += ["--rt-priority", str(rt_priority)]
    done = subprocess.run(
        _worker(*argv),
        capture_output=True,
        text=True,
        cwd=REPO,
        env=_child_env(),
        timeout=2 * sizes.loop_seconds + 60,
    )
    got = _last_json(done.stdout, f"loop worker ({done.stderr[-300:]})")
    loop, bare = got["loop"], got["bare"]
    return {
        "loop_jitter_us_p50": loop["jitter_us_p50"],
        "loop_jitter_us_p99": loop["jitter_us_p99"],
        "loop_overrun_fraction": loop["overrun_fraction"],
        "bare_loop_jitter_us_p99": bare["jitter_us_p99"],
        "loop_detail": {
            "loop": loop,
            "bare": bare,
            "sched": got.get("sched"),
            "sched_priority": got.get("priority"),
            "sched_reason": got.get("reason"),
            "spin_s": 0.0,
            "replay_mismatches": got.get("replay_mismatches"),
            "target_jitter_p99_us": 2 * bare["jitter_us_p99"] + 50,
        },
    }


# -- real-time factors ------------------------------------------------------------------------


def _window(duration: float) -> list[str]:
    return [
        f"sim.duration={duration!r}",
        f"sim.rms_window=[{duration / 2!r}, {duration!r}]",
    ]


def bench_inproc(sizes: Sizes) -> dict[str, Any]:
    sc = load("paper_case1", _window(sizes.inproc_duration))
    result = InProcessSimulator(sc).run()
    factor = result.metrics.get("realtime_factor")

    sc = load("paper_case1", _window(sizes.profile_duration))
    sim = InProcessSimulator(sc)
    prof = cProfile.Profile()
    prof.enable()
    sim.run()
    prof.disable()
    out = {"inproc_realtime_factor": factor, "inproc_profile": profile_summary(prof)}
    out.update(bench_accuracy(sizes))
    return out


# Issue 17: worst RMS tracking of paper case 1 per control period and discretisation,
# over the paper's window (10 s < t <= 15 s); --smoke runs it for its own few tenths.
ACCURACY_DT_MS = (1, 10)
ACCURACY_FORMS = ("implicit", "paper")


def bench_accuracy(sizes: Sizes) -> dict[str, Any]:
    """``inproc_worst_rms_{dt}ms_{form}``: the step-size story as bench figures (None: diverged)."""
    window = _window(sizes.inproc_duration) if sizes is SMOKE else []
    out: dict[str, Any] = {}
    for dt_ms in ACCURACY_DT_MS:
        for form in ACCURACY_FORMS:
            over = [*window, f"sim.dt={dt_ms / 1e3!r}", f"controller.discretisation={form}"]
            metrics = InProcessSimulator(load("paper_case1", over)).run().metrics
            worst = metrics.get("worst_rms_tracking")
            out[f"inproc_worst_rms_{dt_ms}ms_{form}"] = (
                None if metrics.get("diverged") or worst is None else float(worst)
            )
    return out


def profile_summary(prof: cProfile.Profile, top: int = 15) -> dict[str, Any]:
    """Where the time goes: the top functions by own time and the share per source file."""
    stats = pstats.Stats(prof)
    total = stats.total_tt or 1e-12  # type: ignore[attr-defined]
    rows = []
    by_file: dict[str, float] = {}
    for (file, line, name), (_cc, ncalls, tt, ct, _callers) in stats.stats.items():  # type: ignore[attr-defined]
        short = _short_path(file)
        rows.append((tt, ct, ncalls, f"{short}:{line}({name})"))
        by_file[short] = by_file.get(short, 0.0) + tt
    rows.sort(reverse=True)
    return {
        "total_s": total,
        "top_own_time": [
            {"function": fn, "own_fraction": tt / total, "cum_fraction": ct / total, "calls": nc}
            for tt, ct, nc, fn in rows[:top]
        ],
        "by_file": {f: v / total for f, v in sorted(by_file.items(), key=lambda kv: -kv[1])[:top]},
    }


def _short_path(file: str) -> str:
    p = Path(file)
    try:
        return str(p.relative_to(REPO))
    except ValueError:
        return p.name if file.startswith("/") else file


def swarm_run(
    scenario: str | Path,
    out: Path,
    mode: str,
    overrides: Sequence[str] = (),
    rt_priority: int = 10,
    listen: str | None = None,
    timeout: float = 600.0,
    on_started: Callable[[subprocess.Popen], None] | None = None,
    record: bool = False,
    extra_args: Sequence[str] = (),
) -> tuple[int, dict[str, Any] | None, float, str]:
    """``swarm run SCENARIO --out OUT --mode MODE``: (exit code, metrics, wall s, stderr tail)."""
    argv = [sys.executable, "-m", "tools.cli", "run", str(scenario), "--out", str(out)]
    argv += ["--mode", mode, "--quiet", "--rt-priority", str(rt_priority)]
    if not record:
        argv.append("--no-record")
    argv += list(extra_args)
    for expr in overrides:
        argv += ["--set", expr]
    if listen:
        argv += ["--listen", listen]
    t0 = time.monotonic()
    proc = subprocess.Popen(
        argv,
        cwd=REPO,
        env=_child_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=False,
    )
    try:
        if on_started is not None:
            on_started(proc)
        _, err = proc.communicate(timeout=timeout)
    except BaseException:
        proc.terminate()
        try:
            proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()
        raise
    wall = time.monotonic() - t0
    try:
        metrics = json.loads((out / "metrics.json").read_text())
    except (OSError, ValueError):
        metrics = None
    return proc.returncode, metrics, wall, (err or "")[-600:]


def bench_lockstep(sizes: Sizes, tmp: Path) -> dict[str, Any]:
    out = tmp / "lockstep"
    overrides = _window(sizes.lockstep_duration)
    sc = load("paper_case1", overrides)
    listen = f"tcp/127.0.0.1:{free_port()}"
    sampler = _CpuSampler(out, listen, len(sc.agent_ids), sc.steps, sc)
    code, metrics, wall, err = swarm_run(
        "paper_case1", out, "lockstep", overrides, listen=listen, on_started=sampler.start
    )
    cpu_window = sampler.join()
    if code != 0 or metrics is None:
        raise RuntimeError(f"swarm run lockstep exited {code}: {err}")
    cpu = {
        f"{p['role']}{'' if p['role'] != 'agent' else ' ' + str(p['id'])}": p.get("cpu_s")
        for p in metrics.get("processes", [])
    }
    # The issue-14 target is with recording on (as `swarm run` does by default).
    rec_code, rec_metrics, _rec_wall, _ = swarm_run(
        "paper_case1", tmp / "lockstep-recorded", "lockstep", overrides, record=True
    )
    return {
        "lockstep_realtime_factor": metrics.get("realtime_factor"),
        "lockstep_realtime_factor_recorded": (rec_metrics or {}).get("realtime_factor")
        if rec_code == 0
        else None,
        "lockstep_detail": {
            "sim_s": sizes.lockstep_duration,
            "plant_wall_s": metrics.get("wall_s"),
            "command_wall_s": wall,
            "cpu_s": cpu,
            "max_rms_tracking": max(metrics["rms_tracking"]),
            "cpu_window": cpu_window,
        },
    }


# -- the largest real-time swarm --------------------------------------------------------------


def ring_chords_scenario(n_agents: int, duration: float, dt: float = 0.001) -> str:
    """TOML of N double integrators on a ring plus chords i -> i + N/2, leader at 1 (and N/2+1)."""
    if n_agents < 2:
        raise ValueError("a ring needs at least 2 agents")
    edges: set[tuple[int, int]] = set()
    for i in range(1, n_agents + 1):
        j = i % n_agents + 1
        edges.add((min(i, j), max(i, j)))
    for i in range(1, n_agents // 2 + 1):
        j = i + n_agents // 2
        if j != i and j <= n_agents:
            edges.add((min(i, j), max(i, j)))
    leader = [[1, 1.0]]
    if n_agents >= 4:
        leader.append([1 + n_agents // 2, 1.0])
    lines = [
        f'name = "ring_chords_{n_agents}"',
        f'description = "{n_agents} double integrators: ring plus chords (swarm bench)"',
        "[sim]",
        f"dt = {dt!r}",
        f"duration = {duration!r}",
        f"rms_window = [{duration / 2!r}, {duration!r}]",
        "[leader]",
        'kind = "sine"',
        "amplitude = 1.0",
        "omega = 1.0",
        "[graph]",
        f"edges = {sorted([list(e) for e in edges])}",
        f"leader = {leader}",
        "[controller]",
        "alpha = [16.0, 8.0]",
        "beta_n = 0.5",
    ]
    for i in range(1, n_agents + 1):
        phase = 2 * math.pi * (i - 1) / n_agents
        lines += [
            "[[agents]]",
            f"id = {i}",
            'model = "sitl.models:double_integrator"',
            f"model_args = {{ amplitude = 0.1, phase = {phase:.4f} }}",
            f"x0 = [{0.5 * math.cos(phase):.4f}, 0.0]",
        ]
    return "\n".join(lines) + "\n"


def thread_cpu_s(pid: int) -> dict[str, float]:
    """CPU seconds of a process's threads, summed by thread name with digits stripped
    (Zenoh's runtimes name theirs, e.g. ``rx-0``, ``tx-1``, ``app-2``; Python's is the
    program name)."""
    tick = os.sysconf("SC_CLK_TCK")
    out: dict[str, float] = {}
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for tid in tids:
        try:
            stat = Path(f"/proc/{pid}/task/{tid}/stat").read_text()
        except OSError:
            continue
        name = stat[stat.index("(") + 1 : stat.rindex(")")]
        fields = stat[stat.rindex(")") + 2 :].split()
        cpu = (int(fields[11]) + int(fields[12])) / tick  # utime, stime
        group = "main" if tid == str(pid) else name.rstrip("0123456789-_") or name
        out[group] = out.get(group, 0.0) + cpu
    return out


class _CpuSampler:
    """CPU seconds of the agent processes of a running swarm, between 15 % and 85 % of its
    steps (seen in their health messages), so start-up and teardown are left out."""

    def __init__(self, out: Path, listen: str, n_agents: int, steps: int, sc: Scenario) -> None:
        self.out = out
        self.listen = listen
        self.n_agents = n_agents
        self.steps = steps
        self.sc = sc
        self.result: dict[str, Any] = {}
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    def start(self, proc: subprocess.Popen) -> None:
        self._thread = threading.Thread(target=self._run, args=(proc,), daemon=True)
        self._thread.start()

    def join(self) -> dict[str, Any]:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10)
        return self.result

    def _pids(self) -> dict[str, int]:
        try:
            rows = json.loads((self.out / "processes.json").read_text())
        except (OSError, ValueError):
            return {}
        return {
            (f"agent {r['id']}" if r["role"] == "agent" else r["role"]): int(r["pid"])
            for r in rows
            if r.get("pid", -1) > 0
        }

    def _run(self, proc: subprocess.Popen) -> None:
        import psutil

        from bus import keys
        from bus.codec import Decoder
        from bus.transport import Bus, make_config

        steps_seen: dict[int, int] = {}
        decoder = Decoder(self.sc.n, self.sc.m)
        lock = threading.Lock()

        def on_health(key: str, payload: bytes) -> None:
            parsed = keys.parse(key, keys.DEFAULT_NS)
            if parsed is None:
                return
            with lock:  # Zenoh may call this on two threads at once: the decoder too
                msg = decoder.decode_health(payload, parsed[1])
                if msg is not None and msg.role == "agent":
                    steps_seen[parsed[1]] = int(msg.counters.get("step", -1))

        # Wait for the launcher's endpoint, then watch the agents' health on it.
        deadline = time.monotonic() + 120
        while not self._stop.is_set() and time.monotonic() < deadline:
            if proc.poll() is not None:
                return
            if self._pids():
                break
            time.sleep(0.1)
        marks = (0.15 * self.steps, 0.85 * self.steps)

        def take() -> tuple[float, dict[str, float], dict[str, dict[str, float]]] | None:
            now = time.monotonic()
            cpu: dict[str, float] = {}
            threads: dict[str, dict[str, float]] = {}
            for name, pid in {**self._pids(), "launcher": proc.pid}.items():
                try:
                    ct = psutil.Process(pid).cpu_times()
                except psutil.Error:
                    return None  # a part already ended: the window is over
                cpu[name] = ct.user + ct.system
                threads[name] = thread_cpu_s(pid)
            return now, cpu, threads

        # The first sample at 15 % of the steps; the last at 85 %, or the latest taken
        # while every part still ran (short runs end between two health messages).
        first = last = None
        low_first = low_last = 0
        try:
            with Bus(make_config(connect=[self.listen]), ns=keys.DEFAULT_NS) as bus:
                bus.subscribe(keys.all_agent_health(keys.DEFAULT_NS), on_health)
                while not self._stop.is_set() and proc.poll() is None:
                    with lock:
                        low = min(steps_seen.values()) if len(steps_seen) == self.n_agents else -1
                    if first is None and low >= marks[0]:
                        first = take()
                        low_first = low
                    elif first is not None:
                        sample = take()
                        if sample is None:
                            break
                        last, low_last = sample, low
                        if low >= marks[1]:
                            break
                    time.sleep(0.05)
        except Exception as exc:  # a failed sample must not fail the search
            self.result = {"error": repr(exc)}
            return
        samples = [x for x in (first, last) if x is not None]
        if len(samples) == 2:
            (w0, c0, t0), (w1, c1, t1) = samples
            span = w1 - w0
            rates = {k: (c1[k] - c0[k]) / span for k in c1 if k in c0 and span > 0}
            per_thread = {
                proc: {
                    g: (t1[proc][g] - t0[proc].get(g, 0.0)) / span
                    for g in sorted(t1[proc], key=lambda g: -t1[proc][g])
                    if span > 0
                }
                for proc in t1
                if proc in t0
            }
            agents = [v for k, v in rates.items() if k.startswith("agent")]
            steps = low_last - low_first  # steps every agent made within the window
            self.result = {
                "window_s": span,
                "window_steps": steps,
                # CPU seconds of every process per swarm step, and per agent-step.
                "cpu_ms_per_step": sum(rates.values()) * span / steps * 1e3 if steps > 0 else None,
                "cpu_ms_per_step_by_process": {
                    k: v * span / steps * 1e3 for k, v in rates.items() if steps > 0
                },
                # Per agent, whatever the packing (an agent host's CPU is its agents').
                "cpu_per_agent": sum(agents) / self.n_agents if agents else None,
                "cpu_per_agent_max": max(agents) if agents else None,  # per agent process
                "cpu_plant": rates.get("plant"),
                "cpu_leader": rates.get("leader"),
                "cpu_recorder": rates.get("recorder"),
                "cpu_total": sum(rates.values()),
                "cpu_by_process": rates,
                "cpu_by_thread": per_thread,
            }


def try_swarm_size(n_agents: int, seconds: float, tmp: Path, rt_priority: int) -> dict[str, Any]:
    """Run an N-agent ring-plus-chords swarm in realtime at 1 kHz; did every agent keep up?"""
    folder = tmp / f"ring-{n_agents}"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "scenario.toml"
    path.write_text(ring_chords_scenario(n_agents, seconds))
    sc = load(path)
    listen = f"tcp/127.0.0.1:{free_port()}"
    sampler = _CpuSampler(folder / "run", listen, n_agents, sc.steps, sc)
    code, metrics, wall, err = swarm_run(
        path,
        folder / "run",
        "realtime",
        rt_priority=rt_priority,
        listen=listen,
        timeout=seconds + 60 + 5 * n_agents,
        on_started=sampler.start,
    )
    cpu = sampler.join()
    row: dict[str, Any] = {"agents": n_agents, "exit_code": code, "wall_s": wall}
    if metrics is None:
        row.update(ok=False, reason=f"no metrics.json: {err.strip()[-300:]}")
        return row
    per_agent = metrics.get("per_agent", {})
    fractions = []
    for k, aid in enumerate(metrics["agents"]):
        steps = per_agent.get(str(aid), {}).get("loop_steps") or sc.steps
        fractions.append(metrics["overruns"][k] / max(1, steps))
    worst = max(fractions) if fractions else 1.0
    plant_loop = metrics.get("plant", {}).get("loop", {})
    ok = code == 0 and not metrics.get("diverged", True) and worst <= 0.01
    if cpu.get("cpu_per_agent") is None:
        # Too short for two samples inside the run: whole-process CPU (start-up included).
        agent_cpu = [
            p["cpu_s"] / wall
            for p in metrics.get("processes", [])
            if p.get("role") == "agent" and p.get("cpu_s") is not None and wall > 0
        ]
        cpu = {
            **cpu,
            "cpu_per_agent": sum(agent_cpu) / n_agents if agent_cpu else None,
            "cpu_source": "whole process lifetime / command wall time",
        }
    row.update(
        ok=ok,
        worst_agent_overrun_fraction=worst,
        plant_overruns=plant_loop.get("overruns"),
        diverged=metrics.get("diverged"),
        max_rms_tracking=max(v for v in metrics["rms_tracking"] if v is not None)
        if metrics.get("rms_tracking")
        else None,
        **cpu,
    )
    if code != 0:
        row["reason"] = err.strip()[-300:]
    return row


def search_max_agents(
    sizes: Sizes, tmp: Path, rt_priority: int, progress: Callable[[str], None]
) -> dict[str, Any]:
    """Doubling from 2 until a size fails (or the cap), then bisecting."""
    tried: dict[int, dict[str, Any]] = {}

    def attempt(n: int) -> bool:
        progress(f"realtime swarm of {n} agents")
        tried[n] = try_swarm_size(n, sizes.search_seconds, tmp, rt_priority)
        return bool(tried[n]["ok"])

    best, fail = 0, None
    n = 2
    while n <= sizes.search_max_agents:
        if attempt(n):
            best = n
            n *= 2
        else:
            fail = n
            break
    if fail is None and best < sizes.search_max_agents and best > 0:
        # The cap lies between two doublings: try it too.
        if attempt(sizes.search_max_agents):
            best = sizes.search_max_agents
        else:
            fail = sizes.search_max_agents
    if fail is not None:
        lo, hi = best, fail
        while hi - lo > 1 and lo > 0:
            mid = (lo + hi) // 2
            if attempt(mid):
                lo = mid
            else:
                hi = mid
        best = lo
    at_best = tried.get(best, {})
    return {
        "max_agents_realtime_1khz": best,
        "cpu_per_agent": at_best.get("cpu_per_agent"),
        "search_detail": {
            "seconds_per_run": sizes.search_seconds,
            "cap": sizes.search_max_agents,
            "runs": [tried[k] for k in sorted(tried)],
        },
    }


def bench_bare_zenoh(sizes: Sizes) -> dict[str, Any]:
    """Three bare Zenoh processes in a ring: each puts 1 and receives 2 messages per ms."""
    from tools.bench_workers import state_payload_bytes

    size = 3
    ports = [free_port() for _ in range(size)]
    procs = []
    for i in range(size):
        argv = ["bare-ring", "--index", str(i), "--size", str(size)]
        argv += ["--listen", f"tcp/127.0.0.1:{ports[i]}", "--seconds", str(sizes.bare_seconds)]
        argv += ["--payload-bytes", str(state_payload_bytes(3, 1))]
        if i > 0:
            argv += ["--connect", f"tcp/127.0.0.1:{ports[0]}"]
        procs.append(
            subprocess.Popen(
                _worker(*argv),
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
                cwd=REPO,
                env=_child_env(),
            )
        )
    results = []
    try:
        for p in procs:
            assert p.stdout is not None
            if '"ready"' not in p.stdout.readline():
                raise RuntimeError(f"bare ring worker did not start: {p.stderr.read()[-300:]}")
        time.sleep(1.0)  # the three sessions mesh (gossip) and see each other's subscribers
        t0_ns = time.monotonic_ns() + 200_000_000
        for p in procs:
            assert p.stdin is not None
            p.stdin.write(f"{t0_ns}\n")
            p.stdin.flush()
        for p in procs:
            out, err = p.communicate(timeout=sizes.bare_seconds + 60)
            results.append(_last_json(out, f"bare ring worker ({err[-300:]})"))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    cpus = [r["cpu_fraction"] for r in results if r.get("cpu_fraction") is not None]
    return {
        "zenoh_bare_process_cpu": sum(cpus) / len(cpus) if cpus else None,
        "zenoh_bare_detail": results,
    }


# -- CPU of the whole swarm: paper case 1 in real time, lockstep cost per agent-step -----------


def _busy_loop(seconds: float) -> subprocess.Popen:
    """A busy-loop process at normal priority on the last core (``bench_workers busy-loop``)."""
    cpu = (os.cpu_count() or 1) - 1
    proc = subprocess.Popen(
        _worker("busy-loop", "--seconds", f"{seconds:g}", "--cpu", str(cpu)),
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        cwd=REPO,
        env=_child_env(),
    )
    assert proc.stdout is not None
    proc.stdout.readline()  # {"ready": true}
    return proc


def realtime_cpu_run(
    sizes: Sizes, tmp: Path, rt_priority: int, busy: bool = False
) -> dict[str, Any]:
    """``swarm run paper_case1 --mode realtime`` as a user runs it (recorder on), one process
    per agent: CPU of every process (cores, middle of the run), overruns, worst RMS."""
    name = "realtime-busy" if busy else "realtime"
    out = tmp / name
    # 15 s: the scenario as it is (RMS over the paper's window 10-15 s, comparable with the
    # issue's targets); shorter runs take the second half of the run as the window.
    overrides = [] if sizes.realtime_seconds >= 15.0 else _window(sizes.realtime_seconds)
    sc = load("paper_case1", overrides)
    listen = f"tcp/127.0.0.1:{free_port()}"
    sampler = _CpuSampler(out, listen, len(sc.agent_ids), sc.steps, sc)
    load_start = os.getloadavg()[0]
    spinner = _busy_loop(sizes.realtime_seconds + 120) if busy else None
    try:
        code, metrics, wall, err = swarm_run(
            "paper_case1",
            out,
            "realtime",
            overrides,
            rt_priority=rt_priority,
            listen=listen,
            on_started=sampler.start,
            record=True,
        )
    finally:
        if spinner is not None:
            spinner.terminate()
            spinner.wait(timeout=10)
    cpu = sampler.join()
    row: dict[str, Any] = {"exit_code": code, "wall_s": wall, "loadavg_start": load_start}
    if metrics is None:
        row["reason"] = err.strip()[-300:]
        return row
    per_agent = metrics.get("per_agent", {})
    fractions = [
        metrics["overruns"][k] / max(1, per_agent.get(str(a), {}).get("loop_steps") or sc.steps)
        for k, a in enumerate(metrics["agents"])
    ]
    rms = [v for v in metrics.get("rms_tracking") or [] if v is not None]
    cores = cpu.get("cpu_total")
    if cores is None and metrics.get("wall_s"):
        # No window inside the run (too short, or the sampler started late): whole-process
        # CPU over the plant's loop time, start-up included, so an upper bound.
        total = sum(p.get("cpu_s") or 0.0 for p in metrics.get("processes", []))
        cores = total / float(metrics["wall_s"])
        row["cpu_source"] = "whole process lifetime / plant wall time (upper bound)"
    row.update(
        layout="per_process",
        cpu_cores=cores,
        overrun_fraction=max(fractions) if fractions else None,
        worst_rms_tracking=max(rms) if rms else None,
        diverged=metrics.get("diverged"),
        busy_loop=busy,
        **{k: v for k, v in cpu.items() if k != "cpu_total"},
    )
    return row


def bench_realtime(sizes: Sizes, tmp: Path, rt_priority: int) -> dict[str, Any]:
    quiet = realtime_cpu_run(sizes, tmp, rt_priority)
    busy = realtime_cpu_run(sizes, tmp, rt_priority, busy=True)
    return {
        # Today's only layout is one process per agent; an agent-host layout adds its own key.
        "realtime_cpu_cores": quiet.get("cpu_cores"),
        "realtime_cpu_cores_per_process": quiet.get("cpu_cores"),
        "realtime_overrun_fraction": quiet.get("overrun_fraction"),
        "realtime_worst_rms_tracking": quiet.get("worst_rms_tracking"),
        "realtime_busy_loop_cpu_cores_per_process": busy.get("cpu_cores"),
        "realtime_busy_loop_overrun_fraction": busy.get("overrun_fraction"),
        "realtime_busy_loop_worst_rms_tracking": busy.get("worst_rms_tracking"),
        "realtime_detail": {"quiet": quiet, "busy_loop": busy},
    }


def inproc_cpu_per_agent_step_us(sc: Scenario) -> float:
    """CPU microseconds per agent-step of the in-process simulator (the whole run)."""
    c0 = time.process_time()
    InProcessSimulator(sc).run()
    return (time.process_time() - c0) / (sc.steps * len(sc.agent_ids)) * 1e6


def bench_cost_ratio(sizes: Sizes, tmp: Path) -> dict[str, Any]:
    """``lockstep_cost_ratio_N``: CPU per agent-step of every process of a lockstep swarm
    (ring plus chords, N agents, recorder off) over the in-process simulator's."""
    results: dict[str, Any] = {f"lockstep_cost_ratio_{n}": None for n in COST_RATIO_AGENTS}
    rows = []
    for n_agents, seconds in sizes.cost_ratio_runs:
        folder = tmp / f"cost-{n_agents}"
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / "scenario.toml"
        path.write_text(ring_chords_scenario(n_agents, seconds))
        sc = load(path)
        inproc_us = inproc_cpu_per_agent_step_us(sc)
        listen = f"tcp/127.0.0.1:{free_port()}"
        sampler = _CpuSampler(folder / "run", listen, n_agents, sc.steps, sc)
        code, metrics, wall, err = swarm_run(
            path,
            folder / "run",
            "lockstep",
            listen=listen,
            timeout=300 + 10 * n_agents + 200 * seconds * n_agents,
            on_started=sampler.start,
            extra_args=["--startup-timeout", str(60 + 5 * n_agents)],
        )
        cpu = sampler.join()
        per_step = cpu.get("cpu_ms_per_step")
        lockstep_us = per_step * 1e3 / n_agents if per_step and code == 0 else None
        row = {
            "agents": n_agents,
            "sim_s": seconds,
            "exit_code": code,
            "wall_s": wall,
            "inproc_us_per_agent_step": inproc_us,
            "lockstep_us_per_agent_step": lockstep_us,
            "lockstep_realtime_factor": (metrics or {}).get("realtime_factor"),
            "cpu_ms_per_step_by_process": cpu.get("cpu_ms_per_step_by_process"),
            "window_steps": cpu.get("window_steps"),
        }
        if code != 0:
            row["reason"] = err.strip()[-300:]
        rows.append(row)
        if lockstep_us is not None and inproc_us > 0:
            results[f"lockstep_cost_ratio_{n_agents}"] = lockstep_us / inproc_us
    results["cost_ratio_detail"] = rows
    return results


def scaling_table(results: dict[str, Any]) -> list[dict[str, Any]]:
    """N against CPU microseconds per agent-step: in-process, lockstep, real time (the swarm
    search's runs: every process of the swarm over the steps the agents made)."""
    rows: dict[int, dict[str, Any]] = {}
    for r in results.get("cost_ratio_detail", []):
        rows[r["agents"]] = {
            "agents": r["agents"],
            "inproc_us": r["inproc_us_per_agent_step"],
            "lockstep_us": r["lockstep_us_per_agent_step"],
        }
    for r in results.get("search_detail", {}).get("runs", []):
        per_step = r.get("cpu_ms_per_step")
        if per_step:
            row = rows.setdefault(r["agents"], {"agents": r["agents"]})
            row["realtime_us"] = per_step * 1e3 / r["agents"]
            row["realtime_ok"] = r.get("ok")
    return [rows[n] for n in sorted(rows)]


# -- codec ------------------------------------------------------------------------------------


def bench_codec(repeat: int = 5, number: int = 20_000) -> dict[str, Any]:
    """Per-message microseconds (best of ``repeat``) of the state encode/decode hot path."""
    import timeit

    from bus.codec import Decoder, encode_state
    from tools.bench_workers import state_vectors

    x, nu, v = state_vectors(3, 1)
    payload = encode_state(2, 1, 0.5, 1, x, nu, v)
    decoder = Decoder(3, 1)
    cases = {
        "encode_state_us": lambda: encode_state(2, 1, 0.5, 1, x, nu, v),
        "parse_state_v_us": lambda: decoder.parse_state_v(payload, 2),
    }
    out: dict[str, Any] = {"payload_bytes": len(payload)}
    best = dict.fromkeys(cases, math.inf)
    for _ in range(repeat):  # interleaved, so load changes hit every case alike
        for name, fn in cases.items():
            best[name] = min(best[name], timeit.timeit(fn, number=number) / number * 1e6)
    out.update(best)
    return {"codec_detail": out}


# -- the run ----------------------------------------------------------------------------------

SECTION_NAMES = (
    "firmware",
    "codec",
    "bus",
    "loop",
    "inproc",
    "lockstep",
    "realtime",
    "scaling",
    "swarm",
    "bare",
    "ardupilot",
    "viewer",
)


def collect(
    sizes: Sizes,
    sections: Sequence[str] = SECTION_NAMES,
    rt_priority: int = 10,
    keep: Path | None = None,
    progress: Callable[[float, float, str], None] | None = None,
) -> dict[str, Any]:
    """Run the sections, return the figures as one JSON-safe dict."""
    results: dict[str, Any] = {
        "machine": machine_info(),
        "git": git_commit(),
        "sizes": asdict(sizes),
    }
    started = time.monotonic()
    order = [s for s in SECTION_NAMES if s in sections]
    total = len(order) + 0.0
    done = [0.0]

    def say(text: str) -> None:
        if progress is not None:
            progress(done[0], total, text)

    with tempfile.TemporaryDirectory(prefix="swarm-bench-") as tmp_name:
        tmp = keep if keep is not None else Path(tmp_name)
        tmp.mkdir(parents=True, exist_ok=True)
        rec1 = None
        n_rec = sizes.firmware_warmup + max(sizes.firmware_steps, round(sizes.loop_seconds * 1000))
        for name in order:
            say(name)
            t_section = time.monotonic()
            if name in ("firmware", "loop") and rec1 is None:
                say(f"{name}: recording paper_case1 agent {FIRMWARE_AGENT}")
                rec1 = record_agent("paper_case1", FIRMWARE_AGENT, n_rec)
            if name == "firmware":
                fw = bench_firmware(rec1, sizes.firmware_warmup, sizes.firmware_steps)
                say("firmware: recording paper_case2")
                rec2 = record_agent(
                    "paper_case2", FIRMWARE_AGENT, sizes.firmware_warmup + sizes.firmware_steps
                )
                fw2 = bench_firmware(rec2, sizes.firmware_warmup, sizes.firmware_steps)
                results.update(_prefixed("firmware_", fw))
                results.update(_prefixed("firmware_output_", fw2))
            elif name == "codec":
                results.update(bench_codec(number=2000 if sizes is SMOKE else 20_000))
            elif name == "bus":
                results.update(bench_bus(sizes))
            elif name == "loop":
                results.update(bench_loop(rec1, sizes, rt_priority, tmp))
            elif name == "inproc":
                results.update(bench_inproc(sizes))
            elif name == "lockstep":
                results.update(bench_lockstep(sizes, tmp))
            elif name == "realtime":
                results.update(bench_realtime(sizes, tmp, rt_priority))
            elif name == "scaling":
                results.update(bench_cost_ratio(sizes, tmp))
            elif name == "swarm":
                results.update(
                    search_max_agents(sizes, tmp, rt_priority, lambda text: say(f"swarm: {text}"))
                )
                # One process per agent is the only layout today (agent hosts come next).
                results["max_agents_realtime_1khz_per_process"] = results[
                    "max_agents_realtime_1khz"
                ]
            elif name == "bare":
                results.update(bench_bare_zenoh(sizes))
            elif name == "ardupilot":
                from .bench_ardupilot import bench_ardupilot

                results.update(bench_ardupilot(tmp))
            elif name == "viewer":
                results.update(bench_viewer(sizes, tmp))
            results.setdefault("section_wall_s", {})[name] = time.monotonic() - t_section
            done[0] += 1
    if "cost_ratio_detail" in results or "search_detail" in results:
        results["scaling_cpu_us_per_agent_step"] = scaling_table(results)
    results["machine"]["loadavg_end"] = list(os.getloadavg())
    results["wall_s"] = time.monotonic() - started
    results["targets"] = check_targets(results)
    say("done")
    return results


def bench_viewer(sizes: Sizes, tmp: Path) -> dict[str, Any]:
    """``viewer_cpu_cores``: the CPU of ``swarm view`` at 30 Hz (the issue-16 budget: <= 0.1
    core), measured on ``swarm run paper_case1 --mode realtime --view`` with a Foxglove
    WebSocket client subscribed to every channel (when the ``websockets`` package is there),
    over the steady middle of the run (start-up excluded)."""
    import json as _json
    import socket

    import psutil

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    duration = max(4.0, sizes.realtime_seconds)
    out = tmp / "viewer"
    argv = [sys.executable, "-m", "tools.cli", "run", "paper_case1", "--mode", "realtime"]
    argv += ["--set", f"sim.duration={duration}", "--set", f"sim.rms_window=[0, {duration}]"]
    argv += ["--out", str(out), "--quiet", "--no-record", "--view", str(port)]
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    result: dict[str, Any] = {"viewer_cpu_cores": None, "viewer_client": False}
    frames = [0]
    stop = threading.Event()
    try:
        from websockets.sync.client import connect
    except ImportError:
        connect = None

    def client() -> None:
        deadline = time.monotonic() + 60.0
        while not stop.is_set() and time.monotonic() < deadline:
            try:
                ws = connect(
                    f"ws://127.0.0.1:{port}",
                    subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"],
                    open_timeout=2.0,
                )
                break
            except OSError:
                time.sleep(0.2)
        else:
            return
        result["viewer_client"] = True
        subscribed: set[int] = set()
        try:
            while not stop.is_set():
                try:
                    msg = ws.recv(timeout=0.5)
                except TimeoutError:
                    continue
                if isinstance(msg, str):
                    body = _json.loads(msg)
                    if body.get("op") == "advertise":
                        subs = [
                            {"id": ch["id"], "channelId": ch["id"]}
                            for ch in body["channels"]
                            if ch["id"] not in subscribed
                        ]
                        subscribed.update(ch["id"] for ch in body["channels"])
                        ws.send(_json.dumps({"op": "subscribe", "subscriptions": subs}))
                else:
                    frames[0] += 1
        except Exception:  # the viewer went away at the end of the run
            pass
        finally:
            ws.close()

    thread = threading.Thread(target=client, daemon=True) if connect is not None else None
    if thread is not None:
        thread.start()
    try:
        pid = None
        deadline = time.monotonic() + 90.0
        while pid is None and time.monotonic() < deadline and proc.poll() is None:
            try:
                rows = _json.loads((out / "processes.json").read_text())
                pid = next((r["pid"] for r in rows if r["role"] == "viewer"), None)
            except (OSError, ValueError):
                pass
            time.sleep(0.2)
        if pid is not None:
            viewer = psutil.Process(pid)
            time.sleep(min(3.0, duration / 3))  # start-up: imports, session, first frames
            c0, w0 = viewer.cpu_times(), time.monotonic()
            time.sleep(duration / 2)
            c1, w1 = viewer.cpu_times(), time.monotonic()
            used = (c1.user - c0.user) + (c1.system - c0.system)
            result["viewer_cpu_cores"] = used / (w1 - w0)
            result["viewer_window_s"] = w1 - w0
        proc.wait(timeout=300)
    except psutil.Error:
        pass
    finally:
        stop.set()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if thread is not None:
            thread.join(timeout=5.0)
    result["viewer_frames_received"] = frames[0]
    result["viewer_rate_hz"] = 30.0
    return result


def _prefixed(prefix: str, values: dict[str, Any]) -> dict[str, Any]:
    main = {"step_us_p50", "step_us_p99", "alloc_net_bytes", "alloc_peak_bytes"}
    out = {prefix + k: v for k, v in values.items() if k in main}
    out[prefix + "detail"] = {k: v for k, v in values.items() if k not in main}
    return out


def check_targets(results: dict[str, Any]) -> dict[str, bool | None]:
    """Each issue target: met (True), missed (False), or not measured (None)."""
    out: dict[str, bool | None] = {}
    for key, (op, limit) in TARGETS.items():
        v = results.get(key)
        if v is None or (isinstance(v, float) and math.isnan(v)):
            out[key] = None
        else:
            out[key] = bool(v <= limit if op == "<=" else v >= limit)
    j99, b99 = results.get("loop_jitter_us_p99"), results.get("bare_loop_jitter_us_p99")
    out["loop_jitter_us_p99"] = None if j99 is None or b99 is None else bool(j99 <= 2 * b99 + 50)
    return out


HEADLINE = (
    "firmware_step_us_p50",
    "firmware_step_us_p99",
    "firmware_alloc_net_bytes",
    "firmware_alloc_peak_bytes",
    "firmware_output_step_us_p50",
    "firmware_output_step_us_p99",
    "firmware_output_alloc_net_bytes",
    "firmware_output_alloc_peak_bytes",
    "bus_oneway_us_p50",
    "bus_oneway_us_p99",
    "zenoh_raw_oneway_us_p50",
    "zenoh_raw_oneway_us_p99",
    "bus_overhead_ratio",
    "loop_jitter_us_p50",
    "loop_jitter_us_p99",
    "loop_overrun_fraction",
    "bare_loop_jitter_us_p99",
    "lockstep_realtime_factor",
    "lockstep_realtime_factor_recorded",
    "inproc_realtime_factor",
    "max_agents_realtime_1khz",
    "max_agents_realtime_1khz_per_process",
    "cpu_per_agent",
    "zenoh_bare_process_cpu",
    "realtime_cpu_cores_per_process",
    "realtime_overrun_fraction",
    "realtime_worst_rms_tracking",
    "realtime_busy_loop_cpu_cores_per_process",
    "realtime_busy_loop_overrun_fraction",
    "realtime_busy_loop_worst_rms_tracking",
    "lockstep_cost_ratio_8",
    "lockstep_cost_ratio_32",
    "lockstep_cost_ratio_64",
)


def table(results: dict[str, Any]) -> str:
    targets = results.get("targets", {})
    rows = [("figure", "value", "target", "met")]
    for key in HEADLINE:
        if key not in results:
            continue
        target = TARGETS.get(key)
        if key == "loop_jitter_us_p99" and "bare_loop_jitter_us_p99" in results:
            target_text = "<= 2 x bare + 50"
        else:
            target_text = f"{target[0]} {target[1]:g}" if target else ""
        met = targets.get(key)
        rows.append((key, fmt(results[key]), target_text, "" if met is None else str(met).lower()))
    widths = [max(len(r[c]) for r in rows) for c in range(4)]
    lines = ["  ".join(cell.ljust(w) for cell, w in zip(r, widths, strict=True)) for r in rows]
    m, g = results["machine"], results["git"]
    head = (
        f"{m['cpu_model']}, {m['cpu_cores']} cores, python {m['python']}, zenoh {m['zenoh']}, "
        f"commit {g['commit'][:10]}{' (dirty)' if g['dirty'] else ''}, "
        f"load {m['loadavg_start'][0]:.1f}"
    )
    return "\n".join([head, *lines, f"wall {results['wall_s']:.0f} s"])


def run(args: argparse.Namespace) -> int:
    sizes = SMOKE if args.smoke else QUICK if args.quick else FULL
    sections = args.only or list(SECTION_NAMES)
    progress = Progress("bench")
    keep = Path(args.keep) if args.keep else None
    try:
        results = collect(sizes, sections, args.rt_priority, keep, progress)
    finally:
        progress.done()
    if args.json:
        print(json.dumps(_json_safe(results), indent=2))
    else:
        print(table(results))
    return 0


def _json_safe(v: Any) -> Any:
    """NaN/inf -> None, so the output is strict JSON."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {str(k): _json_safe(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_json_safe(x) for x in v]
    return v
