"""Figures of a run, laid out like the paper's Figures 2-6 (matplotlib, Agg: no display needed).

``run_view`` derives what the figures plot from a ``Trace`` once (outputs with
the formation offset removed, tracking and consensus errors, estimation
errors); ``plot_run`` writes one PNG per quantity and an overview of all
panels; ``plot_comparison`` puts several runs' errors side by side (Figures 3
and 6: one colour per agent, one line style per run).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402

from sitl.metrics import consensus_errors, graph_matrices  # noqa: E402
from sitl.simulator import Trace  # noqa: E402

LOG_FLOOR = 1e-12  # |error| is drawn no lower than this on log axes (exact zeros)
DPI = 120
STYLES = ("-", "--", ":", "-.")
AXIS_NAMES = ("x", "y", "z")


@dataclass
class RunView:
    """What the figures of one run plot, all (T, N, .) over the trace's samples."""

    label: str
    ids: list[int]
    t: np.ndarray
    n: int
    m: int
    y: np.ndarray  # (T, N, m) true outputs, formation offset removed
    y0: np.ndarray  # (T, m)
    tracking: np.ndarray  # (T, N, m) y_i - y0
    consensus: np.ndarray | None  # (T, N, m) e_i of (15), None without the graph
    u: np.ndarray  # (T, N, m)
    d_error: np.ndarray | None  # (T, N, m) d_hat - d, None when d is unknown (recordings)
    x_error: np.ndarray | None  # (T, N, m*n) x_hat - x, None when x_hat is unknown


def run_view(
    trace: Trace,
    label: str = "",
    edges: Mapping[tuple[int, int], float] | None = None,
    b: Mapping[int, float] | None = None,
    offsets: Mapping[int, Sequence[float]] | None = None,
) -> RunView:
    """Derive the plotted quantities; ``offsets`` maps agent id -> formation offset per axis."""
    k = trace.steps_done + 1 if trace.steps_done else len(trace.t)
    n, m = trace.n, trace.m
    off = np.zeros((len(trace.ids), m))
    for q, aid in enumerate(trace.ids):
        if offsets and offsets.get(aid) is not None:
            off[q] = offsets[aid]
    y, y0 = trace.outputs()
    y, y0 = y[:k] - off[None], y0[:k]
    x = trace.x[:k].copy()
    x[:, :, ::n] -= off[None]  # the agents estimate offset-free states
    consensus = None
    if edges is not None and b is not None:
        adj, bvec = graph_matrices(trace.ids, edges, b)
        consensus = consensus_errors(y, y0, adj, bvec)
    d_error = trace.d_hat[:k] - trace.d[:k]
    x_error = trace.x_hat[:k] - x
    u = trace.u[:k].copy()
    if trace.steps_done and k == trace.steps_done + 1:
        # The last sample ends the run: no input, estimate or disturbance is applied after it.
        u[-1] = d_error[-1] = np.nan
    return RunView(
        label=label,
        ids=list(trace.ids),
        t=trace.t[:k],
        n=n,
        m=m,
        y=y,
        y0=y0,
        tracking=y - y0[:, None, :],
        consensus=consensus,
        u=u,
        d_error=d_error if np.isfinite(d_error).any() else None,
        x_error=x_error if np.isfinite(x_error).any() else None,
    )


def _units(view: RunView) -> tuple[str, str]:
    # A 3-axis double integrator is a multirotor's position loop; the paper's agents are abstract.
    if view.m > 1 and view.n == 2:
        return "m", "m/s²"
    return "–", "–"


Y_ERR = "y_i - y_0"
D_ERR = r"\hat{d}_i - d_i"


def _sym(body: str, magnitude: bool = False, norm: bool = False) -> str:
    """Mathtext of ``body``, as |body| (or its norm over axes) when ``magnitude``."""
    if norm:
        return rf"$\|{body}\|$"
    return f"$|{body}|$" if magnitude else f"${body}$"


def _magnitude(v: np.ndarray) -> np.ndarray:
    """(T, N, m) -> (T, N): the value itself for one axis, the norm over axes otherwise."""
    return v[:, :, 0] if v.shape[2] == 1 else np.linalg.norm(v, axis=2)


def _colors(count: int) -> list:
    cmap = plt.get_cmap("tab10")
    return [cmap(q % 10) for q in range(count)]


def _finish(ax: Axes, ylabel: str, title: str, legend: bool = True) -> None:
    ax.set_xlabel("time t [s]")
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.grid(True, alpha=0.3)
    if legend:
        ax.legend(fontsize=8, loc="best", ncols=2)


def _per_agent(
    ax: Axes,
    view: RunView,
    values: np.ndarray,
    style: str = "-",
    log: bool = False,
    suffix: str = "",
) -> None:
    for q, aid in enumerate(view.ids):
        v = values[:, q]
        if log:
            v = np.maximum(np.abs(v), LOG_FLOOR)
        ax.plot(
            view.t, v, style, color=_colors(len(view.ids))[q], lw=1.0, label=f"agent {aid}{suffix}"
        )
    if log:
        ax.set_yscale("log")


def _trajectories(ax: Axes, view: RunView, axis: int = 0) -> None:
    yu, _ = _units(view)
    _per_agent(ax, view, view.y[:, :, axis])
    ax.plot(view.t, view.y0[:, axis], "k--", lw=1.2, label=r"leader $y_0$")
    name = f" ({AXIS_NAMES[axis]})" if view.m > 1 else ""
    _finish(ax, f"output $y_i${name} [{yu}]", f"(a) trajectories{name}")


def _error_panels(
    axes: Sequence[Axes], view: RunView, values: np.ndarray, symbol: str, title: str
) -> None:
    """A linear panel and a log |.| panel (the steady state is orders of magnitude smaller)."""
    yu, _ = _units(view)
    mag = _magnitude(values)
    _per_agent(axes[0], view, mag)
    _finish(axes[0], f"{_sym(symbol, view.m > 1)} [{yu}]", title)
    _per_agent(axes[1], view, mag, log=True)
    _finish(axes[1], f"{_sym(symbol, True)} [{yu}]", f"{title}, log scale", legend=False)


def _grid(
    rows: int, cols: int, width: float, row_height: float, title: str
) -> tuple[plt.Figure, np.ndarray]:
    """A figure of rows x cols axes with fixed margins in inches (a layout engine costs a
    second full draw per figure)."""
    height = row_height * rows + 0.8
    fig, axes = plt.subplots(rows, cols, figsize=(width, height), squeeze=False)
    top, bottom, gap_h, left, right, gap_w = 0.85, 0.5, 0.75, 0.85, 0.2, 0.9
    ax_h = (height - top - bottom - gap_h * (rows - 1)) / rows
    ax_w = (width - left - right - gap_w * (cols - 1)) / cols
    fig.subplots_adjust(
        left=left / width,
        right=1 - right / width,
        bottom=bottom / height,
        top=1 - top / height,
        hspace=gap_h / ax_h,
        wspace=gap_w / ax_w,
    )
    fig.suptitle(title, fontsize=12)
    return fig, axes.ravel()


def _save(fig: plt.Figure, path: Path) -> Path:
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def plot_run(
    view: RunView, out_dir: str | Path, title: str, measurement: str = "full", prefix: str = ""
) -> list[Path]:
    """Write the run's figures into ``out_dir``; returns the PNG paths written.

    ``trajectories``, ``tracking_errors``, ``consensus_errors`` (needs the
    graph), ``disturbance_errors`` (needs d), ``state_errors`` (output
    feedback, needs x_hat), ``control_inputs`` and an ``overview`` of all.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    yu, uu = _units(view)
    written: list[Path] = []

    def figure(name: str, rows: int, cols: int = 1) -> tuple[plt.Figure, np.ndarray]:
        return _grid(rows, cols, 8.0 * cols, 3.2, f"{title}: {name}")

    fig, axes = figure("trajectories", view.m)
    for a in range(view.m):
        _trajectories(axes[a], view, a)
    written.append(_save(fig, out / f"{prefix}trajectories.png"))

    fig, axes = figure("tracking errors", 2)
    _error_panels(axes, view, view.tracking, Y_ERR, "(b) tracking errors")
    written.append(_save(fig, out / f"{prefix}tracking_errors.png"))

    if view.consensus is not None:
        fig, axes = figure("consensus errors", 2)
        _error_panels(axes, view, view.consensus, "e_i", "(c) consensus errors")
        written.append(_save(fig, out / f"{prefix}consensus_errors.png"))

    if view.d_error is not None:
        fig, axes = figure("disturbance estimation errors", 2)
        _error_panels(axes, view, view.d_error, D_ERR, "(d) disturbance estimation errors")
        for ax in axes:
            ax.set_ylabel(ax.get_ylabel().replace(f"[{yu}]", "[–]"))
        written.append(_save(fig, out / f"{prefix}disturbance_errors.png"))

    if view.x_error is not None and measurement == "output":
        # Case 2 measures x_i,1 and x_i,n; the observer's estimates are the ones in between.
        comps = list(range(1, view.n - 1)) or list(range(view.n))
        fig, axes = figure("state estimation errors", 2 * len(comps))
        for r, k in enumerate(comps):
            sym = rf"\hat{{x}}_{{i,{k + 1}}} - x_{{i,{k + 1}}}"
            title_k = f"(d) state estimation errors, $x_{{i,{k + 1}}}$"
            _error_panels(
                axes[2 * r : 2 * r + 2], view, view.x_error[:, :, k :: view.n], sym, title_k
            )
        written.append(_save(fig, out / f"{prefix}state_errors.png"))

    fig, axes = figure("control inputs", view.m)
    for a in range(view.m):
        _per_agent(axes[a], view, view.u[:, :, a])
        name = f" ({AXIS_NAMES[a]})" if view.m > 1 else ""
        _finish(axes[a], f"$u_i${name} [{uu}]", f"(e) control inputs{name}")
    written.append(_save(fig, out / f"{prefix}control_inputs.png"))

    written.append(_overview(view, out / f"{prefix}overview.png", title, measurement))
    return written


def _overview(view: RunView, path: Path, title: str, measurement: str) -> Path:
    """All panels of one run on one page, like Figure 2 (a)-(e) / Figures 4-5 (a)-(f)."""
    _, uu = _units(view)
    panels = ["traj", "track", "track_log"]
    if view.consensus is not None:
        panels += ["cons", "cons_log"]
    if view.x_error is not None and measurement == "output":
        panels.append("x_err")
    if view.d_error is not None:
        panels.append("d_err")
    panels.append("u")
    cols = 2
    rows = (len(panels) + 1) // 2
    fig, flat = _grid(rows, cols, 13.0, 3.0, title)
    yu, _ = _units(view)
    for ax, panel in zip(flat, panels, strict=False):
        if panel == "traj":
            _trajectories(ax, view)
        elif panel in ("track", "track_log"):
            log = panel.endswith("log")
            _per_agent(ax, view, _magnitude(view.tracking), log=log)
            _finish(
                ax,
                f"{_sym(Y_ERR, log or view.m > 1)} [{yu}]",
                "(b) tracking errors" + (", log scale" if log else ""),
                legend=not log,
            )
        elif panel in ("cons", "cons_log"):
            log = panel.endswith("log")
            assert view.consensus is not None
            _per_agent(ax, view, _magnitude(view.consensus), log=log)
            _finish(
                ax,
                f"{_sym('e_i', log or view.m > 1)} [{yu}]",
                "(c) consensus errors" + (", log scale" if log else ""),
                legend=not log,
            )
        elif panel == "x_err":
            assert view.x_error is not None
            mid = view.x_error[:, :, 1 :: view.n] if view.n > 2 else view.x_error
            _per_agent(ax, view, _magnitude(mid), log=True)
            _finish(
                ax,
                _sym(r"\hat{x}_{i,2} - x_{i,2}", True),
                "state estimation error (observer)",
                legend=False,
            )
        elif panel == "d_err":
            assert view.d_error is not None
            _per_agent(ax, view, _magnitude(view.d_error), log=True)
            _finish(
                ax,
                f"{_sym(D_ERR, True)} [–]",
                "disturbance estimation errors, log scale",
                legend=False,
            )
        else:
            _per_agent(ax, view, view.u[:, :, 0])
            _finish(ax, f"$u_i$ [{uu}]", "control inputs", legend=False)
    for ax in flat[len(panels) :]:
        ax.set_visible(False)
    return _save(fig, path)


def plot_comparison(views: Sequence[RunView], path: str | Path, title: str) -> Path:
    """Tracking and consensus errors of several runs (log |.|), like Figures 3 and 6."""
    if not views:
        raise ValueError("plot_comparison needs at least one run")
    with_cons = all(v.consensus is not None for v in views)
    with_x = all(v.x_error is not None for v in views)
    panels = 1 + with_cons + with_x
    fig, flat = _grid(panels, 1, 9.0, 3.4, title)
    yu, _ = _units(views[0])
    for r, view in enumerate(views):
        style = STYLES[r % len(STYLES)]
        suffix = f", {view.label}" if view.label else ""
        _per_agent(flat[0], view, _magnitude(view.tracking), style, log=True, suffix=suffix)
        if with_cons:
            assert view.consensus is not None
            _per_agent(flat[1], view, _magnitude(view.consensus), style, log=True, suffix=suffix)
        if with_x:
            assert view.x_error is not None
            _per_agent(flat[-1], view, _magnitude(view.x_error), style, log=True, suffix=suffix)
    _finish(flat[0], f"{_sym(Y_ERR, True)} [{yu}]", "(a) tracking errors")
    if with_cons:
        _finish(flat[1], f"{_sym('e_i', True)} [{yu}]", "(b) consensus errors", legend=False)
    if with_x:
        _finish(
            flat[-1],
            _sym(r"\hat{x}_i - x_i", True, norm=True),
            "(c) state estimation errors",
            legend=False,
        )
    return _save(fig, Path(path))
