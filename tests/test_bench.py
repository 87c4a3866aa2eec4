"""swarm bench: every key present with a sane type (functional only, no timing thresholds)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from sitl.scenario import from_dict, load
from tools import bench

REPO = Path(__file__).resolve().parents[1]

FLOAT_KEYS = (
    "firmware_step_us_p50",
    "firmware_step_us_p99",
    "firmware_output_step_us_p50",
    "firmware_output_step_us_p99",
    "bus_oneway_us_p50",
    "bus_oneway_us_p99",
    "zenoh_raw_oneway_us_p50",
    "zenoh_raw_oneway_us_p99",
    "bus_overhead_ratio",
    "loop_jitter_us_p50",
    "loop_jitter_us_p99",
    "bare_loop_jitter_us_p99",
    "lockstep_realtime_factor",
    "inproc_realtime_factor",
    "cpu_per_agent",
    "zenoh_bare_process_cpu",
)
INT_KEYS = (
    "firmware_alloc_net_bytes",
    "firmware_alloc_peak_bytes",
    "firmware_output_alloc_net_bytes",
    "firmware_output_alloc_peak_bytes",
    "max_agents_realtime_1khz",
)


def run_bench(*flags: str, timeout: float) -> dict:
    done = subprocess.run(
        [sys.executable, "-m", "tools.cli", "bench", "--json", *flags],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert "bench" in done.stderr  # the progress display goes to stderr, not into the JSON
    return json.loads(done.stdout)


def check_keys(out: dict) -> None:
    for key in FLOAT_KEYS:
        v = out[key]
        assert isinstance(v, int | float) and not isinstance(v, bool), (key, v)
        assert math.isfinite(v) and v >= 0, (key, v)
    for key in INT_KEYS:
        assert isinstance(out[key], int) and not isinstance(out[key], bool), (key, out[key])
    assert out["firmware_alloc_peak_bytes"] >= 0
    assert out["max_agents_realtime_1khz"] >= 0
    assert 0.0 <= out["loop_overrun_fraction"] <= 1.0
    p50, p99 = out["firmware_step_us_p50"], out["firmware_step_us_p99"]
    assert 0 < p50 <= p99
    assert out["bus_oneway_us_p50"] <= out["bus_oneway_us_p99"]
    assert out["bus_overhead_ratio"] == pytest.approx(
        out["bus_oneway_us_p50"] / out["zenoh_raw_oneway_us_p50"]
    )
    # The replays are exact: the recorded controller's outputs came out again.
    assert out["firmware_detail"]["replay_mismatches"] == 0
    assert out["firmware_output_detail"]["replay_mismatches"] == 0
    assert out["loop_detail"]["replay_mismatches"] == 0
    assert out["bus_detail"]["ours"]["lost"] == 0 or out["bus_detail"]["ours"]["count"] > 0
    m = out["machine"]
    assert m["cpu_cores"] >= 1 and m["python"].count(".") == 2 and m["zenoh"][0].isdigit()
    assert len(out["git"]["commit"]) == 40
    assert set(bench.TARGETS) <= set(out["targets"])
    assert all(v in (True, False, None) for v in out["targets"].values())
    runs = out["search_detail"]["runs"]
    assert runs and all(r["agents"] >= 2 for r in runs)
    # Issue 14: CPU of the whole swarm, per layout, and lockstep's cost per agent-step.
    assert out["max_agents_realtime_1khz_per_process"] == out["max_agents_realtime_1khz"]
    for key in (
        "realtime_cpu_cores",
        "realtime_cpu_cores_per_process",
        "realtime_overrun_fraction",
        "realtime_worst_rms_tracking",
        "realtime_busy_loop_cpu_cores_per_process",
        "realtime_busy_loop_overrun_fraction",
        "realtime_busy_loop_worst_rms_tracking",
        "lockstep_realtime_factor_recorded",
        *(f"lockstep_cost_ratio_{n}" for n in bench.COST_RATIO_AGENTS),
    ):
        v = out[key]  # None: the run was too short for a CPU window (--smoke)
        assert v is None or (isinstance(v, int | float) and math.isfinite(v) and v >= 0), key
    assert out["realtime_detail"]["busy_loop"]["busy_loop"] is True
    # The lockstep runs of --smoke are short: on a loaded machine the CPU window can miss
    # them (ratio None), but every size ran, in-process and in lockstep.
    (row8,) = [r for r in out["cost_ratio_detail"] if r["agents"] == 8]
    assert row8["exit_code"] == 0 and row8["inproc_us_per_agent_step"] > 0
    rows = out["scaling_cpu_us_per_agent_step"]
    assert rows and all(r["agents"] >= 2 for r in rows)
    assert any(r.get("inproc_us") for r in rows)


def test_smoke_run_yields_every_key_with_sane_types():
    check_keys(run_bench("--smoke", timeout=180))


@pytest.mark.slow
def test_quick_run_yields_every_key_with_sane_types():
    out = run_bench("--quick", timeout=600)
    check_keys(out)
    assert out["firmware_detail"]["steps"] == 10_000


@pytest.mark.parametrize("n", [2, 3, 4, 5, 8, 13])
def test_ring_plus_chords_scenario_is_valid_and_connected(n):
    sc = from_dict(__import__("tomllib").loads(bench.ring_chords_scenario(n, 1.0)))
    assert sc.agent_ids == list(range(1, n + 1)) and sc.n == 2 and sc.dt == 0.001
    ring = {(min(i, i % n + 1), max(i, i % n + 1)) for i in range(1, n + 1)}
    assert ring <= set(sc.edges)
    if n >= 4:
        assert (1, 1 + n // 2) in sc.edges and 1 + n // 2 in sc.b
    assert 1 in sc.b


def test_ring_scenario_needs_two_agents():
    with pytest.raises(ValueError):
        bench.ring_chords_scenario(1, 1.0)


def test_targets_met_missed_or_not_measured():
    res = {"firmware_step_us_p50": 10.0, "firmware_step_us_p99": 500.0, "bus_overhead_ratio": None}
    res.update(loop_jitter_us_p99=100.0, bare_loop_jitter_us_p99=20.0, max_agents_realtime_1khz=8)
    t = bench.check_targets(res)
    assert t["firmware_step_us_p50"] is True and t["firmware_step_us_p99"] is False
    assert t["bus_overhead_ratio"] is None and t["lockstep_realtime_factor"] is None
    assert t["loop_jitter_us_p99"] is False and t["max_agents_realtime_1khz"] is True


def test_json_safe_turns_non_finite_into_null():
    out = bench._json_safe({"a": float("nan"), "b": [1.0, float("inf")], "c": {"d": 2}})
    assert out == {"a": None, "b": [1.0, None], "c": {"d": 2}}
    json.dumps(out, allow_nan=False)


def test_firmware_replay_reproduces_the_simulator():
    rec = bench.record_agent("paper_case1", bench.FIRMWARE_AGENT, 60)
    assert len(rec.steps) == len(rec.events) == 60
    out = bench.bench_firmware(rec, warmup=20, steps=40, rounds=1)
    assert out["replay_mismatches"] == 0 and out["steps"] == 40
    # Agent 1 of paper case 1: neighbours 2 and 4, and the leader.
    assert rec.steps[-1][2] == (2, 4)
    assert {kind for kind, _s, _p in rec.events[-1][1]} == {"ref", "meas", "state"}
    with pytest.raises(ValueError):
        bench.bench_firmware(rec, warmup=50, steps=40)


def test_builtin_scenario_for_the_firmware_agent_matches_the_issue():
    sc = load("paper_case1")
    assert sc.neighbours(bench.FIRMWARE_AGENT) == {2: 1.0, 4: 1.0}
    assert sc.b[bench.FIRMWARE_AGENT] == 1.0


def test_bus_section_counts_every_sample_and_splits_where_our_time_goes():
    # A real two-process run (Zenoh over loopback), smoke-sized: every timed sample
    # arrived on both paths, and the breakdown covers the same samples as the latency.
    out = bench.bench_bus(bench.SMOKE)
    detail = out["bus_detail"]
    kept = bench.SMOKE.bus_samples
    for path in ("ours", "raw"):
        assert detail[path]["count"] == kept and detail[path]["lost"] == 0, detail[path]
        assert detail[path]["rejected"] == 0
    for part in ("send_ours", "send_raw", "ours_offer"):
        assert detail[part]["count"] == kept and detail[part]["rejected"] == 0, detail[part]
        assert 0 < detail[part]["p50"] <= detail[part]["p99"]
    # Decode + store is part of the one-way time it is split from.
    assert detail["ours_offer"]["p50"] < out["bus_oneway_us_p50"]
