"""Acceptance of issue 4 (delay robustness): paper case 1 under injected latency, jitter, loss
and a partition, in the in-process simulator (the same AgentNode path as over Zenoh).

The full 15 s runs take a few seconds each; they are started together on a process pool
when the module's first test asks for one, and every test waits only for its own runs.
Numbers measured on the reference machine are in docs/delay.md.
"""

from __future__ import annotations

import math
import multiprocessing
from collections.abc import Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from typing import Any

import pytest

from bus.faults import cli_faults
from tools.sweep import simulate

SCENARIO = "paper_case1"
PAPER = "controller.discretisation=paper"  # the numbers below were measured on it
NO_COMPENSATION = (PAPER, "controller.compensation=none")

# Partition of agent 3 (a ring member that does not hear the leader) from both its
# neighbours: converged by ~8 s, cut off for 10 s, then 10 s to reconverge (the swarm
# reconverges in ~6-7 s after the heal, like the initial transient), RMS over the last 3 s.
PARTITION = (8.0, 18.0)
PARTITION_DURATION = 28.0
PARTITION_WINDOW = (25.0, 28.0)
PARTITION_OVERRIDES = (
    PAPER,
    f"sim.duration={PARTITION_DURATION}",
    f"sim.rms_window=[{PARTITION_WINDOW[0]}, {PARTITION_WINDOW[1]}]",
)
PARTITION_FAULTS = [{"agents": [3], "loss": 1.0, "window": list(PARTITION)}]

# Short runs for determinism: 2 s, all faults random.
SHORT = (PAPER, "sim.duration=2.0", "sim.rms_window=[1.0, 2.0]")
SHORT_FAULTS = cli_faults("5ms", "2ms", "10%")

RUNS: dict[str, tuple[tuple[str, ...], list[dict[str, Any]], int]] = {
    "5ms": ((PAPER,), cli_faults("5ms", None, "10%"), 1),
    "5ms_none": (NO_COMPENSATION, cli_faults("5ms", None, "10%"), 1),
    "10ms": ((PAPER,), cli_faults("10ms", None, "10%"), 1),
    "20ms_jitter": ((PAPER,), cli_faults("20ms", "5ms", "20%"), 1),
    "partition": (PARTITION_OVERRIDES, PARTITION_FAULTS, 1),
    "short_seed1_a": (SHORT, SHORT_FAULTS, 1),
    "short_seed1_b": (SHORT, SHORT_FAULTS, 1),
    "short_seed2": (SHORT, SHORT_FAULTS, 2),
}
# The longest first, so the pool ends with the short ones.
ORDER = ("partition", "5ms", "5ms_none", "10ms", "20ms_jitter", *[k for k in RUNS if "short" in k])


@pytest.fixture(scope="module")
def runs() -> Iterator[dict[str, Future]]:
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=2, mp_context=context) as pool:
        futures = {}
        for name in ORDER:
            overrides, faults, seed = RUNS[name]
            futures[name] = pool.submit(simulate, SCENARIO, overrides, faults, seed)
        yield futures
        for fut in futures.values():
            fut.cancel()


def metrics_of(runs: dict[str, Future], name: str) -> dict[str, Any]:
    return runs[name].result()


def worst(metrics: dict[str, Any]) -> float:
    return max(metrics["rms_tracking"])


def test_5ms_10pct_loss_tracks_and_compensation_matters(runs, record_property) -> None:
    m = metrics_of(runs, "5ms")
    base = metrics_of(runs, "5ms_none")
    record_property("worst_rms_tracking", worst(m))
    record_property("worst_rms_tracking_none", base["worst_rms_tracking"])
    assert not m["diverged"]
    assert worst(m) <= 1e-3, m["rms_tracking"]
    # The paper's law as printed (no compensation) at least 10x worse, or diverged.
    assert base["diverged"] or worst(base) >= 10 * worst(m), (base["rms_tracking"], worst(m))


def test_10ms_10pct_loss_tracks(runs, record_property) -> None:
    m = metrics_of(runs, "10ms")
    record_property("worst_rms_tracking", worst(m))
    assert not m["diverged"]
    assert worst(m) <= 1e-2, m["rms_tracking"]


def test_20ms_5ms_jitter_20pct_loss_does_not_diverge(runs, record_property) -> None:
    m = metrics_of(runs, "20ms_jitter")
    record_property("worst_rms_tracking", m["worst_rms_tracking"])
    assert not m["diverged"], m["rms_tracking"]
    assert all(math.isfinite(v) for v in m["rms_tracking"])


def test_partition_of_one_agent_holds_then_reconverges(runs, record_property) -> None:
    m = metrics_of(runs, "partition")
    record_property("rms_tracking_after_heal", m["rms_tracking"])
    assert not m["diverged"]
    assert m["window"] == list(PARTITION_WINDOW)
    k3 = m["agents"].index(3)
    # Agent 3 is back on the leader 7 s after the heal, and so is the rest of the swarm.
    assert m["rms_tracking"][k3] <= 1e-3, m["rms_tracking"]
    assert worst(m) <= 1e-3, m["rms_tracking"]
    # During the cut agent 3 lost both neighbours (no leader link: it holds) ...
    agent3 = m["per_agent"]["3"]
    assert agent3["lost_events"] >= 2
    assert agent3["hold_steps"] > 0
    # ... for the 10 s minus the 0.25 s neighbour timeout, at 1 ms.
    assert agent3["hold_steps"] == pytest.approx((PARTITION[1] - PARTITION[0] - 0.25) / 1e-3, abs=5)
    # Its neighbours 2 and 4 dropped the edge to it and kept flying on their other inputs.
    for j in ("2", "4"):
        assert m["per_agent"][j]["lost_events"] >= 1
        assert m["per_agent"][j]["hold_steps"] == 0
        assert m["per_agent"][j]["dropped_edge_steps"] > 0
    assert m["per_agent"]["1"]["lost_events"] == 0
    # Every message on agent 3's links inside the window was lost, and none outside it.
    for link in ("2->3", "3->2", "3->4", "4->3"):
        c = m["faults"][link]
        assert c["dropped"] == round((PARTITION[1] - PARTITION[0]) / 1e-3), (link, c)
    assert m["faults"]["1->2"]["dropped"] == 0


def _comparable(metrics: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in metrics.items() if k not in ("wall_s", "realtime_factor")}


def test_same_seed_same_metrics_other_seed_differs(runs) -> None:
    a = metrics_of(runs, "short_seed1_a")
    b = metrics_of(runs, "short_seed1_b")
    c = metrics_of(runs, "short_seed2")
    assert _comparable(a) == _comparable(b)
    assert a["faults"] == b["faults"]
    assert a["rms_tracking"] != c["rms_tracking"]
    assert a["faults"]["1->2"]["dropped"] != c["faults"]["1->2"]["dropped"]


def test_injected_counters_per_link_match_the_configured_loss(runs) -> None:
    m = metrics_of(runs, "5ms")
    links = m["faults"]
    graph = {f"{i}->{j}" for i, j in [(1, 2), (2, 3), (3, 4), (4, 1)]}
    graph |= {f"{j}->{i}" for i, j in [(1, 2), (2, 3), (3, 4), (4, 1)]}
    graph |= {"0->1", "0->2"}  # agents 1 and 2 hear the leader
    assert graph <= set(links)
    steps = m["steps"]
    for name in sorted(graph):
        c = links[name]
        assert c["submitted"] == steps, (name, c)
        rate = c["dropped"] / c["submitted"]
        # 15000 Bernoulli(0.1) draws: sd 0.0025; 0.08..0.12 is 8 sd either side.
        assert 0.08 <= rate <= 0.12, (name, rate)
        in_flight = c["submitted"] - c["dropped"] - c["delivered"]
        assert 0 <= in_flight <= 5, (name, c)  # the last 5 ms of messages are still on the wire
        assert c["mean_delay_s"] == pytest.approx(0.005, abs=1e-12)
        assert c["max_delay_s"] == pytest.approx(0.005, abs=1e-12)
        assert c["duplicated"] == c["reordered"] == c["rejected"] == 0


# -- late measurements in real time: the agent predicts its own state ---------------------------


def _late_measurement_run(late_share: float, seed: int) -> tuple[float, float, int]:
    """Paper case 1 to 12 s where a share of the plant's measurements miss the agent's step:
    ``swarm sim --meas-loss`` (a late measurement is not there when the agent senses; it
    predicts its state, as a realtime agent process does). Returns (worst RMS tracking error
    over 10 s < t <= 12 s, largest one-step change of any u after 10 s, steps predicted).
    """
    import numpy as np

    from tools.cli import build_parser
    from tools.sim import simulate as swarm_sim

    argv = ["sim", SCENARIO, "--set", PAPER, "--set", "sim.duration=12.0"]
    argv += ["--set", "sim.rms_window=[10.0, 12.0]"]
    argv += ["--meas-loss", f"{late_share:%}", "--seed", str(seed)]
    metrics, result = swarm_sim(build_parser().parse_args(argv), quiet=True)
    trace = result.trace
    after = trace.t[1 : trace.steps_done] > 10.0
    du = np.abs(np.diff(trace.u[: trace.steps_done, :, 0], axis=0))[after]
    predicted = sum(a["meas_predicted_steps"] for a in metrics["per_agent"].values())
    return max(metrics["rms_tracking"]), float(du.max()), predicted


@pytest.mark.parametrize("seed", [1, 4, 6])
def test_late_measurements_do_not_kick_the_output(seed: int) -> None:
    # 4% of measurements late (real-time runs on 2 cores: 0.5-1%). Predicting the agent's
    # state with nu (the previous step's u) moved the observer's s_d, its barrier gain hit the
    # cap, and u jumped by up to ~50-90 in one step, where the on-time loop changes it by at
    # most 1.4. Measured max |du|: 5.3, 47.9, 4.2 with the old prediction; 2.1, 2.3, 1.5 now.
    worst, max_du, predicted = _late_measurement_run(0.04, seed)
    # 4 agents x 12000 steps, 4 % late: ~1920 predicted (binomial sd ~43).
    assert 1700 <= predicted <= 2150, predicted
    assert worst <= 2e-4
    assert max_du <= 5.0
