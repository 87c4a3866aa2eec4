"""Metrics from ground truth: the plant's (or the vehicles') true states, never the agents' beliefs.

``compute_metrics`` is the one implementation used by ``swarm sim``, ``swarm run``
and ``swarm report`` (from a recording), so all of them give the same numbers.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

DIVERGENCE_BOUND = 1e6


def graph_matrices(
    ids: Sequence[int], edges: Mapping[tuple[int, int], float], b: Mapping[int, float]
) -> tuple[np.ndarray, np.ndarray]:
    index = {aid: k for k, aid in enumerate(ids)}
    adj = np.zeros((len(ids), len(ids)))
    for (i, j), w in edges.items():
        adj[index[i], index[j]] = adj[index[j], index[i]] = w
    bvec = np.array([b.get(aid, 0.0) for aid in ids])
    return adj, bvec


def consensus_errors(
    y: np.ndarray, y0: np.ndarray, adj: np.ndarray, bvec: np.ndarray
) -> np.ndarray:
    """(15) from true outputs: y (T, N, m), y0 (T, m) -> e (T, N, m)."""
    deg = adj.sum(axis=1) + bvec
    neigh = np.einsum("ij,tjm->tim", adj, y)
    return deg[None, :, None] * y - neigh - bvec[None, :, None] * y0[:, None, :]


def window_mask(t: np.ndarray, window: Sequence[float]) -> np.ndarray:
    """(103): samples with t0 < t <= t1 (10 s < t <= 15 s is samples 10001..15000 at 1 ms)."""
    t0, t1 = float(window[0]), float(window[1])
    eps = 1e-9 * max(1.0, abs(t1))
    return (t > t0 + eps) & (t <= t1 + eps)


def rms(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Root of the mean over the window of the squared (norm over axes) error, per agent."""
    sq = np.sum(values[mask] ** 2, axis=-1)  # (T_w, N)
    if sq.shape[0] == 0:
        return np.full(values.shape[1], np.nan)
    return np.sqrt(np.mean(sq, axis=0))


def compute_metrics(
    *,
    scenario: str,
    mode: str,
    ids: Sequence[int],
    t: np.ndarray,
    y: np.ndarray,
    y0: np.ndarray,
    u: np.ndarray,
    edges: Mapping[tuple[int, int], float],
    b: Mapping[int, float],
    window: Sequence[float],
    steps: int,
    diverged: bool = False,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The metrics.json keys of DESIGN.md from true outputs y (T, N, m) and leader y0 (T, m)."""
    adj, bvec = graph_matrices(ids, edges, b)
    finite = bool(np.all(np.isfinite(y))) and bool(np.all(np.isfinite(u)))
    with np.errstate(all="ignore"):
        tracking = y - y0[:, None, :]
        e = consensus_errors(y, y0, adj, bvec)
        mask = window_mask(t, window)
        rms_tracking = rms(tracking, mask)
        rms_consensus = rms(e, mask)
        big = not finite or float(np.nanmax(np.abs(y))) > DIVERGENCE_BOUND
    diverged = bool(diverged or big or not np.all(np.isfinite(rms_tracking)))
    out: dict[str, Any] = {
        "scenario": scenario,
        "mode": mode,
        "agents": [int(i) for i in ids],
        "window": [float(window[0]), float(window[1])],
        "rms_tracking": [_num(v) for v in rms_tracking],
        "rms_consensus": [_num(v) for v in rms_consensus],
        "max_abs_u": [
            _num(v) for v in np.nanmax(np.abs(u).reshape(u.shape[0], u.shape[1], -1), axis=(0, 2))
        ]
        if u.size
        else [],
        "steps": int(steps),
        "diverged": diverged,
        "worst_rms_tracking": _num(np.nanmax(rms_tracking)) if not diverged else None,
        "worst_rms_consensus": _num(np.nanmax(rms_consensus)) if not diverged else None,
        "window_samples": int(mask.sum()),
    }
    if extra:
        out.update(extra)
    return out


def _num(v: Any) -> float | None:
    """JSON has no NaN/inf: a non-finite metric is null (and ``diverged`` says why)."""
    f = float(v)
    return f if np.isfinite(f) else None


class MetricsStream:
    """``compute_metrics`` of a trace fed in row chunks, holding only the RMS window.

    Every figure is the full-array one, bit for bit: the window's rows are kept and go
    through the very ``rms`` (and ``consensus_errors``) that ``compute_metrics`` applies,
    in the same order; the maxima and the finiteness are exact under any split. The
    memory is the window's outputs (5 s at 1 ms, 4 agents: 0.2 MB), not the run's.
    """

    def __init__(
        self,
        ids: Sequence[int],
        n: int,
        m: int,
        edges: Mapping[tuple[int, int], float],
        b: Mapping[int, float],
        window: Sequence[float],
        offsets: np.ndarray | None = None,
    ) -> None:
        self.ids = [int(i) for i in ids]
        self.n, self.m = n, m
        self.adj, self.bvec = graph_matrices(ids, edges, b)
        self.window = window
        self.offsets = offsets
        self.finite = True
        self.ymax = math.nan
        self.umax: np.ndarray | None = None
        self.u_size = 0
        self.win_y: list[np.ndarray] = []
        self.win_y0: list[np.ndarray] = []
        self.samples = 0

    def feed(self, t: np.ndarray, x: np.ndarray, y0_full: np.ndarray, u: np.ndarray) -> None:
        """Rows of t, x (T, N, m*n), y0 and derivatives (T, m*(n+1)) and u (T, N, m)."""
        y = x[:, :, :: self.n]
        y0 = y0_full[:, :: self.n + 1]
        if self.offsets is not None:
            y = y - self.offsets[None, :, :]
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN chunks: NaN, as a whole
            self.finite = (
                self.finite and bool(np.all(np.isfinite(y))) and bool(np.all(np.isfinite(u)))
            )
            if y.size:
                big = float(np.nanmax(np.abs(y)))
                if not math.isnan(big):
                    self.ymax = big if math.isnan(self.ymax) else max(self.ymax, big)
            if u.size:
                um = np.nanmax(np.abs(u).reshape(u.shape[0], u.shape[1], -1), axis=(0, 2))
                self.umax = um if self.umax is None else np.fmax(self.umax, um)
                self.u_size += u.size
            mask = window_mask(t, self.window)
            if mask.any():
                self.win_y.append(np.array(y[mask]))
                self.win_y0.append(np.array(y0[mask]))
                self.samples += int(mask.sum())

    def result(
        self,
        *,
        scenario: str,
        mode: str,
        steps: int,
        diverged: bool = False,
        extra: Mapping[str, Any] | None = None,
    ) -> dict[str, Any]:
        N, m = len(self.ids), self.m
        y = np.concatenate(self.win_y) if self.win_y else np.zeros((0, N, m))
        y0 = np.concatenate(self.win_y0) if self.win_y0 else np.zeros((0, m))
        every = np.ones(len(y), dtype=bool)
        with np.errstate(all="ignore"):
            rms_tracking = rms(y - y0[:, None, :], every)
            rms_consensus = rms(consensus_errors(y, y0, self.adj, self.bvec), every)
        big = not self.finite or self.ymax > DIVERGENCE_BOUND
        diverged = bool(diverged or big or not np.all(np.isfinite(rms_tracking)))
        out: dict[str, Any] = {
            "scenario": scenario,
            "mode": mode,
            "agents": list(self.ids),
            "window": [float(self.window[0]), float(self.window[1])],
            "rms_tracking": [_num(v) for v in rms_tracking],
            "rms_consensus": [_num(v) for v in rms_consensus],
            "max_abs_u": [_num(v) for v in self.umax]
            if self.u_size and self.umax is not None
            else [],
            "steps": int(steps),
            "diverged": diverged,
            "worst_rms_tracking": _num(np.nanmax(rms_tracking)) if not diverged else None,
            "worst_rms_consensus": _num(np.nanmax(rms_consensus)) if not diverged else None,
            "window_samples": int(self.samples),
        }
        if extra:
            out.update(extra)
        return out
