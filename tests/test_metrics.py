"""Ground-truth metrics: (15), the RMS window (103), divergence, JSON safety (sitl.metrics)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from sitl.metrics import (
    DIVERGENCE_BOUND,
    compute_metrics,
    consensus_errors,
    graph_matrices,
    rms,
    window_mask,
)

IDS = [1, 2, 3, 4]
RING = {(1, 2): 1.0, (2, 3): 1.0, (3, 4): 1.0, (1, 4): 1.0}
B = {1: 1.0, 2: 1.0}


def test_window_103_is_samples_10001_to_15000_at_1_ms():
    t = np.arange(15001) * 1e-3  # k = 0..15000, t_k = k dt (accumulated float error and all)
    mask = window_mask(t, [10.0, 15.0])
    idx = np.flatnonzero(mask)
    assert idx[0] == 10001 and idx[-1] == 15000 and idx.size == 5000


def test_window_tolerates_float_steps():
    t = np.cumsum(np.full(15001, 1e-3)) - 1e-3  # summed, not multiplied
    idx = np.flatnonzero(window_mask(t, [10.0, 15.0]))
    assert (idx[0], idx[-1], idx.size) == (10001, 15000, 5000)


def test_rms_of_known_signals():
    t = np.arange(20001) * 1e-3
    mask = window_mask(t, [10.0, 20.0])
    sine = 3.0 * np.sin(2 * np.pi * t)  # whole periods in the window: A / sqrt(2)
    const = np.full_like(t, -0.5)
    values = np.stack([sine, const], axis=1)[:, :, None]  # (T, N=2, m=1)
    assert rms(values, mask) == pytest.approx([3.0 / math.sqrt(2), 0.5], rel=1e-6)


def test_rms_takes_the_norm_over_axes():
    values = np.zeros((10, 1, 2))
    values[:, 0, 0], values[:, 0, 1] = 3.0, 4.0
    assert rms(values, np.ones(10, dtype=bool)) == pytest.approx([5.0])


def test_rms_of_an_empty_window_is_nan():
    out = rms(np.ones((5, 2, 1)), np.zeros(5, dtype=bool))
    assert out.shape == (2,) and np.all(np.isnan(out))


def test_graph_matrices_are_symmetric_with_b_in_id_order():
    adj, bvec = graph_matrices([4, 1, 2, 3], RING, B)
    assert np.array_equal(adj, adj.T) and adj.sum() == 8
    assert adj[1, 2] == 1.0  # ids 1 and 2 are rows 1 and 2 of [4, 1, 2, 3]
    assert list(bvec) == [0.0, 1.0, 1.0, 0.0]


def test_consensus_errors_are_15_by_hand():
    adj, bvec = graph_matrices(IDS, RING, B)
    y = np.array([[[1.0], [2.0], [3.0], [4.0]]])  # (T=1, N=4, m=1)
    y0 = np.array([[0.5]])
    e = consensus_errors(y, y0, adj, bvec)[0, :, 0]
    want = [
        (1 - 2) + (1 - 4) + 1.0 * (1 - 0.5),
        (2 - 1) + (2 - 3) + 1.0 * (2 - 0.5),
        (3 - 2) + (3 - 4),
        (4 - 3) + (4 - 1),
    ]
    assert e == pytest.approx(want)


def run_metrics(y, u=None, **kw):
    T = y.shape[0]
    t = np.arange(T) * 1e-3
    y0 = np.zeros((T, 1))
    u = np.zeros((T, y.shape[1], 1)) if u is None else u
    return compute_metrics(
        scenario="s",
        mode="inproc",
        ids=IDS[: y.shape[1]],
        t=t,
        y=y,
        y0=y0,
        u=u,
        edges=RING,
        b=B,
        window=[0.5, 1.0],
        steps=T - 1,
        **kw,
    )


def test_compute_metrics_has_the_design_keys_in_agents_order():
    T = 1001
    y = np.zeros((T, 4, 1))
    y[:, 2, 0] = 0.1  # agent 3 off by 0.1
    u = np.zeros((T, 4, 1))
    u[5, 3, 0] = -7.0
    m = run_metrics(y, u)
    for key in (
        "scenario",
        "mode",
        "agents",
        "window",
        "rms_tracking",
        "rms_consensus",
        "max_abs_u",
        "steps",
        "diverged",
    ):
        assert key in m
    assert m["agents"] == IDS and m["window"] == [0.5, 1.0] and m["steps"] == 1000
    assert m["rms_tracking"] == pytest.approx([0.0, 0.0, 0.1, 0.0])
    assert m["rms_consensus"] == pytest.approx([0.0, 0.1, 0.2, 0.1])
    assert m["max_abs_u"] == [0.0, 0.0, 0.0, 7.0]
    assert m["diverged"] is False and m["window_samples"] == 500
    assert m["worst_rms_tracking"] == pytest.approx(0.1)
    json.dumps(m, allow_nan=False)


@pytest.mark.parametrize("bad", [math.nan, math.inf, 10 * DIVERGENCE_BOUND])
def test_divergence_is_flagged_and_metrics_stay_json_safe(bad):
    y = np.zeros((1001, 4, 1))
    y[700:, 1, 0] = bad
    m = run_metrics(y)
    assert m["diverged"] is True
    assert m["worst_rms_tracking"] is None and m["worst_rms_consensus"] is None
    if not math.isfinite(bad):
        assert m["rms_tracking"][1] is None  # JSON has no NaN: null
    text = json.dumps(m, allow_nan=False)  # raises on NaN / inf
    assert json.loads(text)["diverged"] is True


def test_a_diverged_flag_from_the_run_is_kept():
    m = run_metrics(np.zeros((1001, 4, 1)), diverged=True)
    assert m["diverged"] is True


def test_extra_keys_are_merged():
    m = run_metrics(np.zeros((1001, 4, 1)), extra={"dt": 0.001})
    assert m["dt"] == 0.001
