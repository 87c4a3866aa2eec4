"""Pinned numbers: the shipped scenarios give exactly the metrics (and traces) they gave before.

``tests/data/pinned_numbers.json`` holds, for each case, the numbers of ``metrics.json`` that
depend on the dynamics (per agent: rms_tracking, rms_consensus, max_abs_u; steps, diverged;
in-process also every agent's counters and the fault counters) and a SHA-256 of the trace's
true states and applied inputs, as the code gave them before the agent step was unified
(issue 12). A refactoring of the runtime must not move any of them by one bit; a change
that means to (a new law, a fixed bug) updates the file and says why.

In-process: paper cases 1 and 2 and quad_formation in full, and paper case 1 for 2 s with
latency, jitter and loss. Lockstep over Zenoh (real processes): paper cases 1 and 2 for 1 s.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bus.faults import FaultPlan, cli_faults
from sitl.scenario import load
from sitl.simulator import InProcessSimulator, Trace
from tests.helpers import free_endpoint, sets, short, swarm_run, wait_done

PINS = Path(__file__).parent / "data" / "pinned_numbers.json"
PER_AGENT = ("rms_tracking", "rms_consensus", "max_abs_u")
# The pins were taken on the law as the paper prints it; the sampled-data form (issue 17,
# the default since) changes the numbers by design and is checked in test_paper.py.
PAPER = "controller.discretisation=paper"

INPROC: dict[str, tuple[str, tuple[str, ...], tuple[Any, ...] | None]] = {
    "paper_case1": ("paper_case1", (), None),
    "paper_case2": ("paper_case2", (), None),
    "quad_formation": ("quad_formation", (), None),
    "paper_case1_faults": (
        "paper_case1",
        ("sim.duration=2.0", "sim.rms_window=[1.0, 2.0]"),
        (("5ms", "2ms", "10%"), 1),
    ),
}
LOCKSTEP: dict[str, tuple[str, tuple[str, ...]]] = {
    "lockstep_paper_case1": ("paper_case1", tuple(short(1.0))),
    "lockstep_paper_case2": ("paper_case2", tuple(short(1.0))),
}


def trace_digest(trace: Trace) -> str:
    """SHA-256 of the true states and applied inputs over the steps done."""
    rows = trace.steps_done + 1
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(trace.x[:rows]).tobytes())
    h.update(np.ascontiguousarray(trace.u[: trace.steps_done]).tobytes())
    return h.hexdigest()


def pinned_view(metrics: dict[str, Any], trace: Trace, inproc: bool) -> dict[str, Any]:
    view = {key: metrics[key] for key in PER_AGENT}
    view["steps"] = metrics["steps"]
    view["diverged"] = metrics["diverged"]
    view["trace"] = trace_digest(trace)
    if inproc:
        view["per_agent"] = metrics["per_agent"]
        view["faults"] = metrics["faults"]
    # Through JSON, as metrics.json has them (floats round-trip exactly).
    return json.loads(json.dumps(view))


def inproc_case(name: str) -> dict[str, Any]:
    scenario, overrides, faults = INPROC[name]
    sc = load(scenario, [PAPER, *overrides])
    plan = None
    if faults is not None:
        flags, seed = faults
        plan = FaultPlan.from_config(cli_faults(*flags), seed)
    result = InProcessSimulator(sc, plan).run()
    return pinned_view(result.metrics, result.trace, inproc=True)


def lockstep_case(name: str, out: Path, *layout: str) -> dict[str, Any]:
    scenario, overrides = LOCKSTEP[name]
    proc = swarm_run(
        out, "--listen", free_endpoint(), "--no-record", *sets((PAPER, *overrides)), *layout,
        "--quiet",
        scenario=scenario,
    )  # fmt: skip
    _, err = wait_done(proc)
    assert proc.returncode == 0, err
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["mode"] == "lockstep"
    return pinned_view(metrics, Trace.load(str(out / "trace.npz")), inproc=False)


def pins() -> dict[str, Any]:
    return json.loads(PINS.read_text())


@pytest.mark.parametrize("name", list(INPROC))
def test_in_process_numbers_are_pinned(name: str) -> None:
    assert inproc_case(name) == pins()[name]


@pytest.mark.parametrize("name", list(LOCKSTEP))
def test_lockstep_numbers_are_pinned(name: str, tmp_path: Path) -> None:
    # The default layout: every agent in one host (co-hosted states in memory).
    assert lockstep_case(name, tmp_path) == pins()[name]


def test_lockstep_numbers_are_pinned_one_process_per_agent(tmp_path: Path) -> None:
    # The field layout (every state over Zenoh) gives the very same numbers and trace.
    name = "lockstep_paper_case1"
    assert lockstep_case(name, tmp_path, "--agents-per-process", "1") == pins()[name]
