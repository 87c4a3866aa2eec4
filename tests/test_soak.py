"""Soak: paper case 1 in real time for minutes; memory of every process and loop overruns.

Pass criteria (issue 5): resident memory of every process grows by less than 5 MB after
the first minute, overruns <= 1% of the steps. Both runs are long, so both are slow.

Resident memory is sampled as its two parts. *Anonymous* pages (heap, arrays, Zenoh's
buffers) are what a leak grows, and the limit is on them. *File-backed* pages (the code
of python, numpy and zenoh, ~30 MB per process) come and go with the kernel's page
reclaim: on machines running DAMON's proactive reclaim (``kdamond``, action ``pageout``)
cold code pages are evicted and fault back in the next time a rarely used path runs, so
total RSS moves by megabytes either way (the recorder: 69.1 -> 66.5 -> 69.3 MB) with no
allocation at all. Both are in soak.json; the total is reported beside the anonymous part.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import psutil
import pytest

from tests.helpers import (
    free_endpoint,
    processes,
    reaped,
    sets,
    skip_without_fifo,
    swarm_run,
    wait_done,
)

GROWTH_LIMIT_MB = 5.0
OVERRUN_LIMIT = 0.01
SAMPLE_S = 2.0


def soak(tmp_path: Path, duration: float, warmup: float = 60.0) -> dict:
    """Run paper case 1 in real time for ``duration`` s; RSS of every part sampled by psutil."""
    skip_without_fifo()
    overrides = [f"sim.duration={duration}", f"sim.rms_window=[{duration - 5.0}, {duration}]"]
    proc = swarm_run(
        tmp_path, "--mode", "realtime", "--listen", free_endpoint(), "--quiet", *sets(overrides)
    )
    rss: dict[str, list[tuple[float, float, float]]] = {}  # (t, total MB, anonymous MB)
    started = None
    with reaped(proc):
        while proc.poll() is None:
            time.sleep(SAMPLE_S)
            try:
                parts = processes(tmp_path)
            except (OSError, ValueError):
                continue
            started = started or time.monotonic()
            now = time.monotonic() - started
            for p in parts:
                name = f"{p['role']}-{p['id']}"
                try:
                    info = psutil.Process(p["pid"]).memory_info()
                except psutil.Error:
                    continue
                if info.rss == 0:
                    continue  # exited, not yet reaped: no memory to sample
                # Linux: shared = RssFile + RssShmem, so rss - shared is RssAnon.
                anon = info.rss - getattr(info, "shared", 0)
                rss.setdefault(name, []).append((now, info.rss / 2**20, anon / 2**20))
        _, err = wait_done(proc)
    assert proc.returncode == 0, err
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    # Growth while the swarm runs: from the first minute to the end of the simulated time
    # (t counts from processes.json, just before t0 is handed over). After it the plant
    # writes trace.npz, and numpy's zip writer holds a 16 MiB chunk and zlib's buffers:
    # end-of-run export, reported apart, not growth of the running loop.
    growth, growth_total, growth_with_export = {}, {}, {}
    for name, samples in rss.items():
        after = [(total, anon) for t, total, anon in samples if warmup <= t <= duration]
        if len(after) >= 2:
            growth[name] = max(anon for _, anon in after) - after[0][1]
            growth_total[name] = max(total for total, _ in after) - after[0][0]
            end = [anon for t, _, anon in samples if t >= warmup]
            growth_with_export[name] = max(end) - after[0][1]
    overrun_share = {
        str(i): o / metrics["steps"]
        for i, o in zip(metrics["agents"], metrics["overruns"], strict=True)
    }
    plant_loop = metrics["plant"]["loop"]
    overrun_share["plant"] = plant_loop.get("overruns", 0) / max(plant_loop.get("loop_steps", 1), 1)
    report = {
        "duration_s": duration,
        "rss_growth_mb_after_warmup": growth,  # anonymous resident memory
        "rss_total_growth_mb_after_warmup": growth_total,  # + file-backed pages
        "rss_growth_mb_with_export": growth_with_export,
        "rss_last_mb": {n: s[-1][1] for n, s in rss.items()},
        "rss_mb": {  # [t, total, anonymous]
            n: [[round(t, 1), round(total, 2), round(anon, 2)] for t, total, anon in s]
            for n, s in rss.items()
        },
        "overrun_share": overrun_share,
        "worst_rms_tracking": metrics["worst_rms_tracking"],
        "diverged": metrics["diverged"],
    }
    (tmp_path / "soak.json").write_text(json.dumps(report, indent=2))
    print(json.dumps({k: v for k, v in report.items() if k != "rss_mb"}, indent=2), file=sys.stderr)
    return report


def check(report: dict) -> None:
    assert report["rss_growth_mb_after_warmup"], "no memory samples after the first minute"
    for name, mb in report["rss_growth_mb_after_warmup"].items():
        assert mb < GROWTH_LIMIT_MB, (name, mb)
    for name, share in report["overrun_share"].items():
        assert share <= OVERRUN_LIMIT, (name, share)
    assert report["diverged"] is False


@pytest.mark.slow
def test_soak_90_seconds(tmp_path: Path):
    check(soak(tmp_path, 90.0))


@pytest.mark.slow
def test_soak_10_minutes(tmp_path: Path):
    check(soak(tmp_path, 600.0))
