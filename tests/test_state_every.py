"""``bus.state_every`` is modelled in-process: ``swarm sim`` predicts ``swarm run``.

Agents publish their state every N-th step on the wire (lockstep and real time) and in the
in-process simulator, through the one agent step (``bus.agent_step``). Over Zenoh in
lockstep, with real processes, the numbers equal the simulator's bit for bit, and differ
from those of N = 1.
"""

from __future__ import annotations

import json

from sitl.scenario import load
from sitl.simulator import InProcessSimulator, Trace
from tests.helpers import free_endpoint, sets, short, swarm_run, wait_done
from tests.test_pinned_numbers import trace_digest

OVERRIDES = [*short(1.0), "bus.state_every=4"]
NUMBERS = ("rms_tracking", "rms_consensus", "max_abs_u", "steps", "diverged")


def test_sim_with_state_every_4_equals_lockstep_bit_for_bit_and_differs_from_1(tmp_path):
    proc = swarm_run(tmp_path, "--listen", free_endpoint(), "--no-record", *sets(OVERRIDES))
    _, err = wait_done(proc)
    assert proc.returncode == 0, err
    got = json.loads((tmp_path / "metrics.json").read_text())
    sim = InProcessSimulator(load("paper_case1", OVERRIDES)).run()
    want = json.loads(json.dumps(sim.metrics))
    assert got["mode"] == "lockstep"
    assert {k: got[k] for k in NUMBERS} == {k: want[k] for k in NUMBERS}
    assert trace_digest(Trace.load(str(tmp_path / "trace.npz"))) == trace_digest(sim.trace)
    every_step = InProcessSimulator(load("paper_case1", short(1.0))).run().metrics
    assert every_step["rms_tracking"] != want["rms_tracking"]
    assert every_step["rms_consensus"] != want["rms_consensus"]


def test_state_every_is_validated_at_load():
    import pytest

    from sitl.scenario import ScenarioError

    for bad in ("0", "1.5", "true", "1001"):
        with pytest.raises(ScenarioError, match="bus.state_every"):
            load("paper_case1", [f"bus.state_every={bad}"])
