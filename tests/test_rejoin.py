"""A reset agent's rejoin trajectory (firmware_py.agent) and a kill-and-restart in-process
(``swarm sim --outage``): kill, vehicle failsafe, a fresh agent, reconvergence."""

from __future__ import annotations

import math
import tracemalloc

import numpy as np
import pytest

from firmware_py.agent import AgentController
from firmware_py.params import ControllerParams
from firmware_py.signals import LeaderSlot, NeighbourSlot
from sitl.leader import LeaderReference
from sitl.models import paper_agent
from tests.helpers import sets

DT = 1e-3


def controller(rejoin_s: float = 2.0) -> AgentController:
    params = ControllerParams.from_mapping(3, {"alpha": [40.0, 30.0, 15.0], "beta_n": 0.5})
    return AgentController(
        1, paper_agent(1), params, {2: 1.0, 4: 1.0}, 1.0, DT, s_d0=0.1, rejoin_s=rejoin_s
    )


def on_leader(t: float) -> tuple[list[NeighbourSlot], LeaderSlot]:
    """Neighbours 2 and 4 exactly on the leader y0 = 2 sin(2t), fresh at ``t``."""
    slots = [NeighbourSlot(2, 1.0, 3), NeighbourSlot(4, 1.0, 3)]
    leader = LeaderSlot(3)
    y = LeaderReference(3, amplitude=2.0, omega=2.0).derivatives(t, leader.y)
    leader.stamp, leader.valid = t, True
    for s in slots:
        s.x[:] = y[:3]
        s.nu[0] = y[3]
        s.stamp, s.valid = t, True
    return slots, leader


def test_a_fresh_controller_runs_the_papers_law_and_a_reset_one_rejoins():
    fresh = controller()
    fresh.meas[:] = [1.0, 0.2, 0.0]
    slots, leader = on_leader(0.0)
    fresh.sense(0.0)
    fresh.act(0.0, slots, leader)
    assert not fresh.rejoining and fresh.rejoins == 0  # t = 0 of a run: the paper's start
    reset = controller()
    reset.reset()
    reset.meas[:] = [1.0, 0.2, 0.0]
    reset.sense(0.0)
    reset.act(0.0, slots, leader)
    assert reset.rejoining and reset.rejoins == 1
    # The law saw zero error at its first step: the offset took all of it (e / D).
    assert reset.laws[0].errors.e == pytest.approx([0.0, 0.0, 0.0], abs=1e-12)
    y = LeaderReference(3, amplitude=2.0, omega=2.0).derivatives(0.0, [0.0] * 4)
    o = reset._rejoin_offset(0, 0.0)
    assert o[:3] == pytest.approx([1.0 - y[0], 0.2 - y[1], 0.0 - y[2]], abs=1e-12)
    assert fresh.u != reset.u
    no_rejoin = controller()
    no_rejoin.reset(rejoin=False)
    off = controller(rejoin_s=0.0)
    off.reset()
    for c in (no_rejoin, off):
        c.meas[:] = [1.0, 0.2, 0.0]
        c.sense(0.0)
        c.act(0.0, slots, leader)
        assert not c.rejoining and c.u == fresh.u


def test_the_offset_is_a_smooth_chain_that_ends_at_zero():
    c = controller(rejoin_s=2.0)
    c.reset()
    c.meas[:] = [1.0, -0.5, 3.0]
    slots, leader = on_leader(1.0)
    c.sense(1.0)
    c.act(1.0, slots, leader)
    h = 1e-5
    for t in (1.0 + h, 1.5, 2.0, 2.9):
        lo = list(c._rejoin_offset(0, t - h))
        hi = list(c._rejoin_offset(0, t + h))
        mid = list(c._rejoin_offset(0, t))
        for k in range(3):  # o^(k+1) is the derivative of o^(k)
            assert (hi[k] - lo[k]) / (2 * h) == pytest.approx(mid[k + 1], rel=1e-5, abs=1e-6)
    assert c._rejoin_offset(0, 3.0) == pytest.approx([0.0] * 4, abs=1e-12)  # o..o^(n) at T
    # After T the law runs on the true state again and publishes it unshifted.
    c.meas[:] = [0.1, 0.2, 0.3]
    c.sense(3.0)
    assert c.state == [0.1, 0.2, 0.3]
    c.act(3.0, *on_leader(3.0))
    assert not c.rejoining


def test_rejoin_s_is_validated():
    for bad in (-1.0, math.inf, math.nan):
        with pytest.raises(ValueError, match="rejoin_s"):
            controller(rejoin_s=bad)


# -- a kill and restart in-process: `swarm sim --outage` (the classes the processes use) ----------

# What tests/test_restart.py runs for real (dt = 2 ms, 8 s); every bus message half a step
# late, so each neighbour's freshest state is the previous step's, as in real time.
SHORT = ["sim.dt=0.002", "sim.duration=8.0", "sim.rms_window=[7.0, 8.0]"]


def sim_with_outage(*flags: str):
    from tools.cli import build_parser
    from tools.sim import simulate

    argv = ["sim", "paper_case1", *sets(SHORT), "--latency", "1ms", "--outage", "3:2.0:3.1"]
    metrics, result = simulate(build_parser().parse_args([*argv, *flags]), quiet=True)
    return metrics, result


def test_a_restarted_agent_reconverges_and_without_the_rejoin_it_does_not():
    rejoined, rejoined_run = sim_with_outage()  # back after 1.1 s, as measured for real
    plain, _ = sim_with_outage("--no-rejoin")
    assert rejoined["outages"] == [{"agent": 3, "t_kill": 2.0, "t_back": 3.1}]
    assert not rejoined["diverged"] and not plain["diverged"]
    q = rejoined["agents"].index(3)
    trace = rejoined_run.trace
    y, y0 = trace.outputs()
    err = np.abs(y[:, q, 0] - y0[:, 0])
    # The vehicle was braked to rest far from the trajectory (error of order 1) ...
    k_back = round(3.1 / 0.002)
    assert err[k_back] > 0.5
    assert np.abs(trace.x[k_back, q, 1:]).max() < 1.0  # rates braked (leader's: up to 4, 8)
    assert rejoined["per_agent"]["3"]["lost_events"] == 0  # a fresh node: nothing lost yet
    # ... and is on it again: measured 1.4e-6 (the paper's law from that error: 0.31).
    assert rejoined["rms_tracking"][q] <= 1e-3
    assert plain["rms_tracking"][q] > 1e-2
    assert rejoined_run.nodes[3].controller.rejoins == 1
    # Its neighbours dropped the edge while it was away.
    for j in ("2", "4"):
        assert rejoined["per_agent"][j]["lost_events"] >= 1


def test_a_rejoining_step_allocates_nothing():
    c = controller(rejoin_s=2.0)
    slots, leader = on_leader(0.0)
    ref = LeaderReference(3, amplitude=2.0, omega=2.0)
    model, x = paper_agent(1), [0.5, -1.0, 2.0]

    def run(k0: int, k1: int) -> None:
        for k in range(k0, k1):
            t = k * DT
            y = ref.derivatives(t, leader.y)
            leader.stamp = t
            for s in slots:
                s.x[0], s.x[1], s.x[2], s.nu[0], s.stamp = y[0], y[1], y[2], y[3], t
            c.meas[0], c.meas[1], c.meas[2] = x
            c.sense(t)
            u = c.act(t, slots, leader)[0]
            xn_dot = model.f(x) + model.g(x) * u + model.d(x, t)
            x[0], x[1], x[2] = x[0] + DT * x[1], x[1] + DT * x[2], x[2] + DT * xn_dot

    run(0, 500)  # warm up, then a reset: the rejoin runs from step 500 to 2500
    c.reset()
    run(500, 700)  # its first steps: the adaptive phases of the fresh gains
    tracemalloc.start()
    try:
        run(700, 701)
        start, _ = tracemalloc.get_traced_memory()
        tracemalloc.reset_peak()
        run(701, 2000)
        end, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert c.rejoining and c.numeric_faults == 0
    assert end - start <= 64
    assert peak - start <= 2048
