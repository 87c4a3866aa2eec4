"""Streamed traces (sitl/tracefile.py): bounded chunks on disk, metrics from the stream.

- the chunks, folded or read as a folder, are the very trace of the in-memory run, and the
  streamed metrics are compute_metrics' to the bit, whatever the chunk size;
- a plant killed with SIGKILL in a real-time run leaves a trace `swarm report` reads up to
  the kill time less one chunk;
- the plant's memory does not grow with the run's duration.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from sitl.scenario import load
from sitl.simulator import InProcessSimulator, Trace, metrics_stream, trace_metrics
from sitl.tracefile import TraceWriter, consolidate, load_chunks, read_index
from tests.helpers import REPO, WAIT, free_endpoint, pid_of, sets, swarm, swarm_run, wait_done
from tools.report import load_run

FIELDS = ("x", "x_hat", "y0", "u", "d", "d_hat")


def same_trace(a: Trace, b: Trace) -> None:
    assert a.ids == b.ids and (a.n, a.m, a.steps_done) == (b.n, b.m, b.steps_done)
    for name in ("t", *FIELDS):
        assert np.array_equal(getattr(a, name), getattr(b, name), equal_nan=True), name


@pytest.fixture(scope="module")
def short() -> tuple[object, object]:
    sc = load("paper_case1", ["sim.duration=2.5", "sim.rms_window=[1.0, 2.5]"])
    return sc, InProcessSimulator(sc).run()


@pytest.mark.parametrize("chunk", [1, 333, 1000, 10**6])
def test_streamed_metrics_are_compute_metrics_to_the_bit(short, chunk):
    sc, result = short
    tr = result.trace
    ms = metrics_stream(sc, tr.ids)
    w = TraceWriter(None, tr.ids, tr.n, tr.m, sc.dt, len(tr.t), chunk, metrics=ms)
    for k0 in range(0, len(tr.t), w.chunk):
        rows = min(w.chunk, len(tr.t) - k0)
        for name in FIELDS:
            w.buf[name][:rows] = getattr(tr, name)[k0 : k0 + rows]
        w.flush(rows)
    w.close(len(tr.t) - 1, tr.steps_done)
    got = ms.result(scenario=sc.name, mode="inproc", steps=tr.steps_done)
    assert got == trace_metrics(sc, tr, "inproc", False)


def test_a_streamed_simulation_is_the_in_memory_one(short, tmp_path):
    sc, result = short
    streamed = InProcessSimulator(sc).run(trace_dir=str(tmp_path / "trace"), chunk_steps=700)
    assert streamed.trace is None
    drop = ("wall_s", "realtime_factor")
    assert {k: v for k, v in streamed.metrics.items() if k not in drop} == {
        k: v for k, v in result.metrics.items() if k not in drop
    }
    idx = read_index(tmp_path / "trace")
    assert idx["complete"] and [c["rows"] for c in idx["chunks"]] == [700, 700, 700, 401]
    same_trace(Trace.load(str(tmp_path / "trace")), result.trace)
    # Each chunk is plain numpy: np.load opens it.
    with np.load(tmp_path / "trace" / idx["chunks"][1]["file"]) as z:
        assert np.array_equal(z["x"], result.trace.x[700:1400])
    consolidate(tmp_path / "trace", tmp_path / "trace.npz")
    assert not (tmp_path / "trace").exists()
    same_trace(Trace.load(str(tmp_path / "trace.npz")), result.trace)


def test_an_unfinished_folder_reads_up_to_its_last_chunk(short, tmp_path):
    sc, result = short
    tr = result.trace
    w = TraceWriter(tmp_path / "trace", tr.ids, tr.n, tr.m, sc.dt, len(tr.t), 500, threaded=True)
    for k0 in (0, 500):  # two chunks handed over, then the process "dies"
        for name in FIELDS:
            w.buf[name][:] = getattr(tr, name)[k0 : k0 + 500]
        w.flush()
    w._queue.put(None)  # the writer thread drains: what a process leaves when it is killed
    w._thread.join()
    c = load_chunks(tmp_path / "trace")
    assert not c["complete"] and c["rows_written"] == 1000 and c["steps_done"] == 999
    assert np.array_equal(c["x"][:1000], tr.x[:1000]) and np.isnan(c["x"][1000:]).all()


def test_a_plant_killed_mid_run_leaves_a_trace_report_reads(tmp_path):
    """SIGKILL of the plant ~3.5 s into a real-time run: trace up to >= kill time - 1 chunk."""
    chunk_s = 1.0
    proc = swarm_run(
        tmp_path,
        "--mode",
        "realtime",
        "--listen",
        free_endpoint(),
        "--quiet",
        "--no-record",
        *sets(["sim.duration=20"]),
    )
    index = tmp_path / "trace" / "index.json"
    deadline = time.monotonic() + WAIT
    first = None  # when the first chunk (t < 1 s) was on disk: t0 + 1 s + the write
    while time.monotonic() < deadline and proc.poll() is None:
        if index.exists():
            idx = json.loads(index.read_text())
            if first is None and idx["chunks"]:
                first = time.monotonic()
            if first is not None and time.monotonic() - first >= 2.5:
                break
        time.sleep(0.01)
    assert first is not None, wait_done(proc)
    os.kill(pid_of(tmp_path, "plant", 0), signal.SIGKILL)
    # The sim time the plant had reached (less the first chunk's write latency: a lower bound).
    t_kill = time.monotonic() - first + chunk_s
    _, err = wait_done(proc)
    assert proc.returncode != 0  # the launcher saw its plant die
    assert not (tmp_path / "metrics.json").exists() and not (tmp_path / "trace.npz").exists()
    rep = load_run(tmp_path, "paper_case1")
    assert rep.source == "trace/"
    t_last = rep.trace.steps_done * 1e-3
    print(f"killed at t >= {t_kill:.3f} s, trace read up to {t_last:.3f} s")
    assert t_last >= t_kill - chunk_s, (t_last, t_kill)
    assert np.isfinite(rep.trace.x[: rep.trace.steps_done + 1]).all()
    assert np.abs(rep.trace.x[rep.trace.steps_done, :, 0]).max() < 10  # flying, not garbage
    cli = swarm("report", str(tmp_path), "--scenario", "paper_case1", "--no-figures")
    out, err = wait_done(cli)
    assert cli.returncode == 0, err
    assert "did not finish" in out + err


def plant_peak_rss_mb(tmp_path: Path, duration: float) -> float:
    """Peak RSS of a lockstep plant process whose agents are fed in-process (cheap)."""
    code = f"""
import resource, sys
sys.argv = ["x"]
from sitl.scenario import load
from sitl.simulator import InProcessSimulator
sc = load("paper_case1", ["sim.duration={duration}", "sim.rms_window=[1.0, 2.0]"])
InProcessSimulator(sc).run(trace_dir=r"{tmp_path / "trace"}")
print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
"""
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True
    )
    return float(out.stdout.strip().splitlines()[-1])


def test_streaming_memory_does_not_grow_with_duration(tmp_path):
    """In-process, trace streamed: peak RSS of a 5 s and a 40 s run within 3 MB (the whole
    trace of 40 s held in memory would be ~13 MB more: 40k rows of 40 floats)."""
    short_mb = plant_peak_rss_mb(tmp_path / "a", 5.0)
    long_mb = plant_peak_rss_mb(tmp_path / "b", 40.0)
    assert long_mb - short_mb < 3.0, (short_mb, long_mb)
