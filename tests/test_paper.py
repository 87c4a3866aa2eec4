"""Acceptance of the firmware against the paper's own numbers (issue 2, "Done when").

Each case is a full 15 s, 1 kHz in-process run of the shipped scenario, exactly
what ``swarm sim sitl/scenarios/paper_case1.toml`` does; the four runs go in
parallel over the cores.
"""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor

import pytest

from bus.faults import FaultPlan, cli_faults
from sitl.scenario import load
from sitl.simulator import InProcessSimulator

PAPER = "controller.discretisation=paper"  # the law sampled as printed (forward Euler, tanh)
IMPLICIT = "controller.discretisation=implicit"  # the sampled-data form (issue 17)
RUNS = {
    "case1": ("paper_case1", (PAPER,)),
    "case1_linear": ("paper_case1", ("controller.law=linear",)),
    "case2_eps0.001": ("paper_case2", (PAPER, "observer.eps=0.001")),
    "case2_eps0.005": ("paper_case2", (PAPER, "observer.eps=0.005")),
    "case1_implicit": ("paper_case1", (IMPLICIT,)),  # the sampled-data form (issue 17)
    "case2_eps0.001_implicit": ("paper_case2", (IMPLICIT, "observer.eps=0.001")),
    "case2_eps0.005_implicit": ("paper_case2", (IMPLICIT, "observer.eps=0.005")),
    # Issue 17 at field rates: 1500 and 750 steps, under a second each.
    "case1_10ms_implicit": ("paper_case1", (IMPLICIT, "sim.dt=0.01")),
    "case1_10ms_paper": ("paper_case1", (PAPER, "sim.dt=0.01")),
    "case1_20ms_implicit": ("paper_case1", (IMPLICIT, "sim.dt=0.02")),
    "case1_20ms_paper": ("paper_case1", (PAPER, "sim.dt=0.02")),
}


def _metrics(name: str) -> dict:
    scenario, overrides = RUNS[name]
    return InProcessSimulator(load(scenario, overrides)).run().metrics


@pytest.fixture(scope="module")
def runs() -> dict[str, dict]:
    with ProcessPoolExecutor(max_workers=2) as pool:
        return dict(zip(RUNS, pool.map(_metrics, RUNS), strict=True))


def test_case1_every_agent_within_2e_5(runs):
    m = runs["case1"]
    assert not m["diverged"]
    assert m["window_samples"] == 5000  # (103): samples 10001..15000
    assert max(m["rms_tracking"]) <= 2e-5, m["rms_tracking"]
    assert max(m["rms_consensus"]) <= 2e-5, m["rms_consensus"]


def test_linear_baseline_is_at_least_100_times_worse(runs):
    proposed, linear = runs["case1"], runs["case1_linear"]
    assert not linear["diverged"]
    assert max(linear["rms_tracking"]) >= 100 * max(proposed["rms_tracking"])


def test_case2_with_eps_0_001_within_2e_3(runs):
    m = runs["case2_eps0.001"]
    assert not m["diverged"]
    assert max(m["rms_tracking"]) <= 2e-3, m["rms_tracking"]


def test_case2_error_bound_shrinks_with_eps(runs):
    coarse, fine = runs["case2_eps0.005"], runs["case2_eps0.001"]
    assert not coarse["diverged"]
    assert max(coarse["rms_tracking"]) > max(fine["rms_tracking"])


def test_case1_sampled_data_form_reaches_the_papers_table_2_at_1_ms(runs):
    """Issue 17: <= 1.4e-6 (Table 2) at the paper's own 1 ms step and gains; "paper" does not."""
    implicit, paper = runs["case1_implicit"], runs["case1"]
    assert not implicit["diverged"]
    assert max(implicit["rms_tracking"]) <= 1.4e-6, implicit["rms_tracking"]
    assert max(paper["rms_tracking"]) > 1.4e-6, paper["rms_tracking"]


def test_case1_sampled_data_form_at_10_and_20_ms(runs):
    """Issue 17 at 100 and 50 Hz with the paper's gains (measured 2.0e-3 and 2.8e-2).

    The issue's targets (<= 1e-3, <= 1e-2) are not met yet (docs/controller.md,
    "Sampled-data form"); what is claimed: two orders of magnitude below the law
    sampled as printed at 10 ms (0.23), and bounded at 20 ms where that diverges.
    """
    implicit, paper = runs["case1_10ms_implicit"], runs["case1_10ms_paper"]
    assert not implicit["diverged"]
    assert max(implicit["rms_tracking"]) <= 3e-3, implicit["rms_tracking"]
    assert paper["diverged"] or max(paper["rms_tracking"]) > 3e-3, paper["rms_tracking"]
    implicit, paper = runs["case1_20ms_implicit"], runs["case1_20ms_paper"]
    assert not implicit["diverged"]
    assert max(implicit["rms_tracking"]) <= 4e-2, implicit["rms_tracking"]
    assert paper["diverged"], paper["rms_tracking"]


def test_case2_sampled_data_form_within_table_3_and_not_worse_at_eps_0_005(runs):
    """Issue 17, output feedback: eps = 0.001 within the paper's 1.4e-3 (measured 1.37e-3,
    1.63e-3 with the full-state stride H = 8 of the implicit chi; "paper" meets it too,
    1.35e-3: there the error is the observer's own), eps = 0.005 not worse than the law
    sampled as printed (1.69e-2 against 1.71e-2)."""
    fine = runs["case2_eps0.001_implicit"]
    assert not fine["diverged"]
    assert max(fine["rms_tracking"]) <= 1.4e-3, fine["rms_tracking"]
    coarse, paper = runs["case2_eps0.005_implicit"], runs["case2_eps0.005"]
    assert not coarse["diverged"]
    assert max(coarse["rms_tracking"]) < max(paper["rms_tracking"]), (
        coarse["rms_tracking"],
        paper["rms_tracking"],
    )


def test_case1_sampled_data_form_with_latency_and_loss_not_worse_than_today():
    """Issue 17: 5 ms latency + 10 % loss (seed 1) at 1 ms, not worse than the 2.3e-5 of
    the law sampled as printed (measured 2.259e-5 against 2.265e-5; 3.06e-5 before the
    implicit chi dropped its stride when no neighbour's input enters the step)."""
    plan = FaultPlan.from_config(cli_faults("5ms", None, "10%"), 1)
    m = InProcessSimulator(load("paper_case1", [IMPLICIT]), plan).run().metrics
    assert not m["diverged"]
    assert max(m["rms_tracking"]) <= 2.3e-5, m["rms_tracking"]
