"""``swarm sweep SCENARIO --latency 0,5,10ms --loss 0,10% --out DIR``: a delay/loss robustness map.

Runs the in-process simulator on every (latency, loss) cell of the grid, for the
baseline scenario and every ``--compare`` variant, in parallel over the CPU
cores, and writes ``DIR/sweep.csv`` (one row per cell and variant),
``DIR/sweep.json`` (the grid, the variants and the command line),
``DIR/sweep.md`` (a Markdown table per variant) and ``DIR/sweep.png`` (a
heatmap per variant of the worst agent's RMS tracking error).

``--dt 0.5,1,2,5,10ms`` sweeps the control period ``sim.dt`` as a third axis
(without it every cell runs at the scenario's own dt). With ``--dt`` and no
``--latency`` / ``--loss``, those default to 0 (the step-size story alone);
with more than one dt the tables and heatmaps are per dt, and ``DIR/sweep_dt.md``
and ``DIR/sweep_dt.png`` (worst RMS against dt, log-log, a line per variant and
latency/loss cell) are written too.

``--compare`` takes variant families: ``compensation=none,default`` is two
variants (``controller.compensation = "none"`` and ``"default"``),
``controller.law=linear`` is one. A key without a dot is ``controller.<key>``.
The baseline (no overrides beyond ``--set``) is always run and named
``default``; a variant that resolves to the same configuration as an earlier
one is run once and listed as its alias.

A diverged cell is a result (``diverged = true``); a cell that raises is
reported with its error and the sweep goes on; the exit status is 1 if any
cell raised.
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import math
import multiprocessing
import os
import shlex
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bus.faults import FaultPlan, cli_faults, parse_duration, parse_fraction
from sitl.scenario import Scenario, ScenarioError, load

from .common import Progress, add_scenario_args, out_dir, write_json

BASELINE = "default"
CSV_COLUMNS = (
    "variant",
    "latency_ms",
    "loss",
    "dt_ms",
    "worst_rms_tracking",
    "worst_rms_consensus",
    "diverged",
    "wall_s",
    "error",
    "jitter_ms",
    "seed",
    "steps",
    "messages",
    "dropped",
    "loss_measured",
    "mean_delay_ms",
    "max_delay_ms",
    "lost_events",
    "hold_steps",
)


@dataclass(frozen=True)
class Variant:
    """One controller configuration of the sweep: a name and its ``--set`` overrides."""

    name: str
    overrides: tuple[str, ...] = ()
    aliases: tuple[str, ...] = field(default=(), compare=False)


@dataclass(frozen=True)
class Cell:
    """One simulation of the grid (picklable: it crosses into a worker process)."""

    variant: str
    scenario: str
    overrides: tuple[str, ...]
    latency_ms: float
    loss: float
    jitter_ms: float
    jitter_model: str
    seed: int
    dt_ms: float = 0.0  # the control period of the cell (in ``overrides`` when swept)


# ---------------------------------------------------------------------------
# Parsing


def split_top_level(text: str) -> list[str]:
    """Split on commas outside brackets and quotes, so ``alpha=[1,2],[3,4]`` is two values."""
    items: list[str] = []
    depth = 0
    quote = ""
    start = 0
    for pos, ch in enumerate(text):
        if quote:
            if ch == quote:
                quote = ""
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            items.append(text[start:pos])
            start = pos + 1
    items.append(text[start:])
    return [item.strip() for item in items]


def parse_latencies(text: str) -> list[float]:
    """``"0,1,2,5ms"`` -> [0, 1, 2, 5] (ms). A unit on the last item applies to bare numbers."""
    return _parse_durations(text, "--latency")


def parse_dts(text: str) -> list[float]:
    """``"0.5,1,2,5,10ms"`` -> [0.5, 1, 2, 5, 10] (ms): control periods, each > 0."""
    values = _parse_durations(text, "--dt")
    for v in values:
        if not v > 0.0:
            raise ValueError(f"--dt: {text!r}: a control period must be > 0, got {v:g} ms")
    return values


def _parse_durations(text: str, flag: str) -> list[float]:
    items = split_top_level(text)
    unit = ""
    last = items[-1] if items else ""
    for suffix in ("ms", "us", "µs", "ns", "s"):
        if last.endswith(suffix) and last[: -len(suffix)].strip():
            unit = suffix
            break
    values = []
    for k, item in enumerate(items):
        if not item:
            raise ValueError(f"{flag}: item {k + 1} of {text!r} is empty")
        spelled = item if not item[-1:].isdigit() and not item.endswith(".") else item + unit
        try:
            values.append(parse_duration(spelled, flag) * 1e3)
        except ValueError as exc:
            raise ValueError(f"{flag}: item {k + 1} ({item!r}) of {text!r}: {_why(exc)}") from exc
    return _ordered(values, flag, text)


def parse_losses(text: str) -> list[float]:
    """``"0,5,10,20%"`` -> [0, 0.05, 0.1, 0.2]. A ``%`` on the last item applies to all."""
    items = split_top_level(text)
    percent = bool(items) and items[-1].endswith("%")
    values = []
    for k, item in enumerate(items):
        if not item:
            raise ValueError(f"--loss: item {k + 1} of {text!r} is empty")
        spelled = item + "%" if percent and not item.endswith("%") else item
        try:
            values.append(parse_fraction(spelled, "--loss"))
        except ValueError as exc:
            raise ValueError(f"--loss: item {k + 1} ({item!r}) of {text!r}: {_why(exc)}") from exc
    return _ordered(values, "--loss", text)


def _why(exc: ValueError) -> str:
    """The parser's reason without its own ``--flag:`` prefix."""
    text = str(exc)
    return text.split(": ", 1)[1] if text.startswith("--") and ": " in text else text


def _ordered(values: list[float], flag: str, text: str) -> list[float]:
    out = sorted(set(values))
    if len(out) != len(values):
        raise ValueError(f"{flag}: {text!r} lists a value twice")
    return out


def parse_compare(families: Sequence[str]) -> list[Variant]:
    """``["compensation=none,default", "controller.law=linear"]`` -> the variants, in order."""
    variants: list[Variant] = []
    for family in families:
        key, eq, values = family.partition("=")
        key = key.strip()
        if not eq or not key or not values.strip():
            raise ValueError(
                f"--compare {family!r}: expected KEY=VALUE[,VALUE...], "
                "e.g. compensation=none,default"
            )
        if "." not in key:
            key = f"controller.{key}"
        for value in split_top_level(values):
            if not value:
                raise ValueError(f"--compare {family!r}: an empty value")
            variants.append(
                Variant(f"{key.removeprefix('controller.')}={value}", (f"{key}={value}",))
            )
    return variants


def _fingerprint(sc: Scenario) -> str:
    """What a run depends on: the scenario with every agent's resolved controller parameters."""
    raw = json.loads(json.dumps(sc.raw, default=str))
    raw.pop("controller", None)
    raw.pop("name", None)
    raw.pop("description", None)
    for agent in raw.get("agents", []):
        if isinstance(agent, dict):
            agent.pop("controller", None)
    params = [repr(sc.controller_params(i)) for i in sc.agent_ids]
    return json.dumps([raw, params], sort_keys=True, default=str)


def resolve_variants(
    scenario: str, base_overrides: Sequence[str], variants: Sequence[Variant]
) -> list[Variant]:
    """Baseline first, then each variant; each is loaded once (errors name it), equals merged."""
    out: list[Variant] = []
    seen: dict[str, int] = {}
    for variant in [Variant(BASELINE), *variants]:
        try:
            sc = load(scenario, [*base_overrides, *variant.overrides])
        except ScenarioError as exc:
            raise ScenarioError(f"variant {variant.name!r}: {exc}") from exc
        key = _fingerprint(sc)
        if key in seen:
            k = seen[key]
            out[k] = Variant(out[k].name, out[k].overrides, (*out[k].aliases, variant.name))
            continue
        seen[key] = len(out)
        out.append(variant)
    return out


# ---------------------------------------------------------------------------
# Running


def simulate(
    scenario: str,
    overrides: Sequence[str] = (),
    faults: Sequence[dict[str, Any]] = (),
    seed: int = 0,
) -> dict[str, Any]:
    """One in-process run: the scenario's own ``[[faults]]`` plus ``faults`` -> its metrics.json.

    A top-level function, so worker processes (the sweep's, the tests') can run it.
    """
    from sitl.simulator import InProcessSimulator

    sc = load(scenario, overrides)
    plan = FaultPlan.from_config([*sc.faults, *faults], seed)
    metrics = InProcessSimulator(sc, plan).run().metrics
    metrics["overrides"] = list(overrides)
    metrics["seed"] = seed
    return metrics


def run_cell(cell: Cell) -> dict[str, Any]:
    """One simulation -> one CSV row. Never raises: an exception becomes ``error``."""
    row: dict[str, Any] = {
        "variant": cell.variant,
        "latency_ms": cell.latency_ms,
        "loss": cell.loss,
        "dt_ms": cell.dt_ms,
        "worst_rms_tracking": None,
        "worst_rms_consensus": None,
        "diverged": None,
        "wall_s": None,
        "error": "",
        "jitter_ms": cell.jitter_ms,
        "seed": cell.seed,
    }
    t0 = time.perf_counter()
    # Lost neighbours are counted in the row; a warning per event from every worker is noise.
    agent_log = logging.getLogger("swarm.agent")
    level = agent_log.level
    agent_log.setLevel(logging.ERROR)
    try:
        metrics = simulate(
            cell.scenario,
            cell.overrides,
            cli_faults(
                cell.latency_ms or None,
                cell.jitter_ms or None,
                cell.loss or None,
                jitter_model=cell.jitter_model,
            ),
            cell.seed,
        )
        row.update(summarise(metrics))
    except Exception as exc:  # a crashing cell is a result of the sweep, not its end
        row["error"] = f"{type(exc).__name__}: {exc}"
        row["traceback"] = traceback.format_exc(limit=6)
    finally:
        agent_log.setLevel(level)
    row["wall_s"] = time.perf_counter() - t0
    return row


def summarise(metrics: dict[str, Any]) -> dict[str, Any]:
    """The sweep's columns from a run's metrics.json, with the injected faults summed over links."""
    links = metrics.get("faults") or {}
    submitted = sum(c["submitted"] for c in links.values())
    delivered = sum(c["delivered"] for c in links.values())
    dropped = sum(c["dropped"] for c in links.values())
    delay_sum = sum(c["mean_delay_s"] * c["delivered"] for c in links.values())
    per_agent = metrics.get("per_agent") or {}
    return {
        "worst_rms_tracking": metrics.get("worst_rms_tracking"),
        "worst_rms_consensus": metrics.get("worst_rms_consensus"),
        "diverged": bool(metrics["diverged"]),
        "steps": metrics.get("steps"),
        "messages": submitted,
        "dropped": dropped,
        "loss_measured": dropped / submitted if submitted else 0.0,
        "mean_delay_ms": 1e3 * delay_sum / delivered if delivered else 0.0,
        "max_delay_ms": 1e3 * max((c["max_delay_s"] for c in links.values()), default=0.0),
        "lost_events": sum(int(c.get("lost_events", 0)) for c in per_agent.values()),
        "hold_steps": sum(int(c.get("hold_steps", 0)) for c in per_agent.values()),
    }


def run_sweep(
    cells: Sequence[Cell],
    jobs: int,
    progress: Callable[[int, int, str], None] | None = None,
) -> list[dict[str, Any]]:
    """Every cell, over ``jobs`` worker processes (1: in this process); rows in ``cells`` order."""
    rows: list[dict[str, Any] | None] = [None] * len(cells)
    total = len(cells)
    t0 = time.monotonic()

    def report(done: int) -> None:
        if progress is None:
            return
        elapsed = time.monotonic() - t0
        eta = elapsed / done * (total - done) if done else math.nan
        progress(done, total, f"{done}/{total} cells, ETA {eta:.0f}s" if done else f"0/{total}")

    report(0)
    if jobs <= 1:
        for k, cell in enumerate(cells):
            rows[k] = run_cell(cell)
            report(k + 1)
        return [r for r in rows if r is not None]
    # spawn: a fresh interpreter per worker, safe whatever threads (Zenoh, plots) the caller has.
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=jobs, mp_context=context) as pool:
        pending: dict[Future, int] = {pool.submit(run_cell, c): k for k, c in enumerate(cells)}
        done = 0
        try:
            while pending:
                finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in finished:
                    k = pending.pop(fut)
                    try:
                        rows[k] = fut.result()
                    except Exception as exc:  # the worker process itself died
                        rows[k] = run_error(cells[k], f"worker failed: {type(exc).__name__}: {exc}")
                    done += 1
                    report(done)
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)
            raise
    return [r for r in rows if r is not None]


def run_error(cell: Cell, message: str) -> dict[str, Any]:
    return {
        "variant": cell.variant,
        "latency_ms": cell.latency_ms,
        "loss": cell.loss,
        "dt_ms": cell.dt_ms,
        "jitter_ms": cell.jitter_ms,
        "seed": cell.seed,
        "error": message,
    }


# ---------------------------------------------------------------------------
# Output


def write_csv(path: Path, rows: Sequence[dict[str, Any]]) -> None:
    with path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=CSV_COLUMNS, extrasaction="ignore")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: _csv_value(row.get(k)) for k in CSV_COLUMNS})


def _csv_value(v: Any) -> Any:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return f"{v:.6g}"
    return v


def cell_label(row: dict[str, Any]) -> str:
    """What a table cell shows: the worst RMS tracking error, ``diverged`` or ``error``."""
    if row.get("error"):
        return "error"
    if row.get("diverged"):
        return "diverged"
    v = row.get("worst_rms_tracking")
    return "-" if v is None else f"{v:.2e}"


def _grid(
    rows: Sequence[dict[str, Any]], variant: str, dt_ms: float | None = None
) -> dict[tuple[float, float], dict]:
    """The (latency, loss) cells of one variant (and one dt, when given)."""
    return {
        (r["latency_ms"], r["loss"]): r
        for r in rows
        if r["variant"] == variant and (dt_ms is None or r.get("dt_ms") == dt_ms)
    }


def _panels(variants: Sequence[str], dts_ms: Sequence[float] | None) -> list[tuple[str, str, Any]]:
    """(title, variant, dt) per table or heatmap: one per variant, or per variant and dt."""
    if not dts_ms or len(dts_ms) < 2:
        return [(name, name, None) for name in variants]
    return [(f"{name}, dt = {dt:g} ms", name, dt) for name in variants for dt in dts_ms]


def markdown_tables(
    rows: Sequence[dict[str, Any]],
    variants: Sequence[str],
    latencies_ms: Sequence[float],
    losses: Sequence[float],
    dts_ms: Sequence[float] | None = None,
) -> str:
    """A Markdown table per variant (and dt): loss down, latency across, worst RMS in cells."""
    parts = []
    for title, name, dt in _panels(variants, dts_ms):
        grid = _grid(rows, name, dt)
        head = "| loss \\ latency | " + " | ".join(f"{lat:g} ms" for lat in latencies_ms) + " |"
        rule = "|---|" + "---|" * len(latencies_ms)
        lines = [f"**{title}**", "", head, rule]
        for loss in losses:
            cells = [
                cell_label(grid.get((lat, loss), {"error": "missing"})) for lat in latencies_ms
            ]
            lines.append(f"| {100 * loss:g}% | " + " | ".join(cells) + " |")
        parts.append("\n".join(lines))
    return "\n\n".join(parts) + "\n"


def _dt_lines(
    variants: Sequence[str], latencies_ms: Sequence[float], losses: Sequence[float]
) -> list[tuple[str, str, float, float]]:
    """(label, variant, latency, loss) per line of the dt table and figure."""
    many = len(latencies_ms) * len(losses) > 1
    return [
        (f"{name} ({lat:g} ms, {100 * loss:g}%)" if many else name, name, lat, loss)
        for name in variants
        for loss in losses
        for lat in latencies_ms
    ]


def dt_table(
    rows: Sequence[dict[str, Any]],
    variants: Sequence[str],
    latencies_ms: Sequence[float],
    losses: Sequence[float],
    dts_ms: Sequence[float],
) -> str:
    """Worst RMS tracking against dt: a row per variant (and latency/loss cell), dt across."""
    by = {(r["variant"], r["latency_ms"], r["loss"], r.get("dt_ms")): r for r in rows}
    head = "| variant \\ dt | " + " | ".join(f"{dt:g} ms" for dt in dts_ms) + " |"
    lines = [head, "|---|" + "---|" * len(dts_ms)]
    for label, name, lat, loss in _dt_lines(variants, latencies_ms, losses):
        cells = [cell_label(by.get((name, lat, loss, dt), {"error": "missing"})) for dt in dts_ms]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot_dt(
    path: Path,
    lines: Sequence[tuple[str, Sequence[float], Sequence[float | None]]],
    title: str = "",
) -> None:
    """Worst RMS tracking against dt, log-log: ``lines`` = (label, dt_ms, value or None).

    None (a diverged or failed cell) is drawn as an x on the top edge.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullFormatter

    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    finite = [v for _, _, ys in lines for v in ys if v is not None and v > 0]
    top = 10.0 ** math.ceil(math.log10(max(finite))) if finite else 1.0
    any_bad = False
    ticks: set[float] = set()
    for k, (label, xs, ys) in enumerate(lines):
        ticks.update(xs)
        ok = [(x, y) for x, y in zip(xs, ys, strict=True) if y is not None and y > 0]
        (line,) = ax.plot(
            [x for x, _ in ok], [y for _, y in ok], marker="o", markersize=4, label=label
        )
        bad = [x for x, y in zip(xs, ys, strict=True) if y is None or not y > 0]
        if bad:  # stacked a little per line, so coinciding ones stay visible
            any_bad = True
            ax.plot(bad, [top * 1.6**k] * len(bad), "x", color=line.get_color(), markersize=8)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xticks(sorted(ticks), [f"{t:g}" for t in sorted(ticks)])
    ax.xaxis.set_minor_formatter(NullFormatter())
    if any_bad:
        ax.plot([], [], "x", color="0.3", label="diverged")
    ax.set_xlabel("control period dt (ms)")
    ax.set_ylabel("worst RMS tracking error")
    ax.grid(True, which="major", alpha=0.4)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def dt_series(
    rows: Sequence[dict[str, Any]],
    variants: Sequence[str],
    latencies_ms: Sequence[float],
    losses: Sequence[float],
    dts_ms: Sequence[float],
) -> list[tuple[str, list[float], list[float | None]]]:
    """The lines of ``plot_dt`` from the sweep's rows (None: diverged or failed)."""
    by = {(r["variant"], r["latency_ms"], r["loss"], r.get("dt_ms")): r for r in rows}
    out = []
    for label, name, lat, loss in _dt_lines(variants, latencies_ms, losses):
        ys: list[float | None] = []
        for dt in dts_ms:
            r = by.get((name, lat, loss, dt)) or {}
            ok = not r.get("error") and not r.get("diverged")
            ys.append(r.get("worst_rms_tracking") if ok else None)
        out.append((label, list(dts_ms), ys))
    return out


def plot_heatmaps(
    path: Path,
    rows: Sequence[dict[str, Any]],
    variants: Sequence[str],
    latencies_ms: Sequence[float],
    losses: Sequence[float],
    title: str = "",
    dts_ms: Sequence[float] | None = None,
) -> None:
    """A heatmap per variant (and dt; log colour of worst RMS tracking), diverged hatched X."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.colors import LogNorm
    from matplotlib.patches import Rectangle
    from matplotlib.ticker import NullFormatter

    values = [
        r["worst_rms_tracking"]
        for r in rows
        if r.get("worst_rms_tracking") and r["worst_rms_tracking"] > 0
    ]
    # Whole decades, so the log colour bar always has labelled major ticks.
    lo = 10.0 ** math.floor(math.log10(min(values))) if values else 1e-6
    hi = 10.0 ** math.ceil(math.log10(max(values))) if values else 1.0
    if hi <= lo:
        hi = lo * 10.0
    norm = LogNorm(vmin=lo, vmax=hi)
    cmap = plt.get_cmap("viridis").with_extremes(bad="white")
    panels = _panels(variants, dts_ms)
    nv = len(panels)
    cols = min(nv, 3)
    nrows = math.ceil(nv / cols)
    # Fixed margins in inches (no layout engine): panels, gaps, labels, colour bar.
    panel_w, panel_h = max(2.6, 0.7 * len(latencies_ms)), max(1.6, 0.45 * len(losses))
    left, right, gap_w = 0.75, 1.25, 0.8
    bottom, top, gap_h = 0.55, 0.6 if title else 0.35, 0.75
    fig_w = left + cols * panel_w + (cols - 1) * gap_w + right
    fig_h = bottom + nrows * panel_h + (nrows - 1) * gap_h + top
    fig, axes = plt.subplots(nrows, cols, figsize=(fig_w, fig_h), squeeze=False)
    fig.subplots_adjust(
        left=left / fig_w,
        right=1.0 - right / fig_w,
        bottom=bottom / fig_h,
        top=1.0 - top / fig_h,
        wspace=gap_w / panel_w,
        hspace=gap_h / panel_h,
    )
    image = None
    for idx, (panel_title, name, dt) in enumerate(panels):
        ax = axes[idx // cols][idx % cols]
        grid = _grid(rows, name, dt)
        z = np.full((len(losses), len(latencies_ms)), np.nan)
        for yi, loss in enumerate(losses):
            for xi, lat in enumerate(latencies_ms):
                r = grid.get((lat, loss))
                if r and not r.get("error") and not r.get("diverged"):
                    v = r.get("worst_rms_tracking")
                    if v is not None and v > 0:
                        z[yi, xi] = v
        image = ax.imshow(z, origin="lower", cmap=cmap, norm=norm, aspect="auto")
        for yi, loss in enumerate(losses):
            for xi, lat in enumerate(latencies_ms):
                r = grid.get((lat, loss)) or {"error": "missing"}
                label = cell_label(r)
                if label in ("diverged", "error"):
                    ax.add_patch(
                        Rectangle(
                            (xi - 0.5, yi - 0.5),
                            1,
                            1,
                            facecolor="0.85",
                            edgecolor="0.4",
                            hatch="xx",
                            linewidth=0,
                        )
                    )
                    label = "X diverged" if label == "diverged" else "error"
                    colour = "black"
                    box = {"facecolor": "white", "edgecolor": "none", "pad": 1.0}
                else:
                    v = z[yi, xi]
                    dark = not np.isnan(v) and norm(v) < 0.55
                    colour = "white" if dark else "black"
                    box = None
                ax.text(xi, yi, label, ha="center", va="center", fontsize=7, color=colour, bbox=box)
        ax.set_xticks(range(len(latencies_ms)), [f"{lat:g}" for lat in latencies_ms])
        ax.set_yticks(range(len(losses)), [f"{100 * loss:g}%" for loss in losses])
        ax.set_xlabel("latency (ms)")
        ax.set_ylabel("loss")
        ax.set_title(panel_title, fontsize=10)
    for idx in range(nv, nrows * cols):
        axes[idx // cols][idx % cols].set_visible(False)
    if image is not None:
        cax = fig.add_axes(
            (
                1.0 - (right - 0.2) / fig_w,
                bottom / fig_h,
                0.15 / fig_w,
                1.0 - (bottom + top) / fig_h,
            )
        )
        bar = fig.colorbar(image, cax=cax)
        bar.set_label("worst RMS tracking error")
        bar.ax.yaxis.set_minor_formatter(NullFormatter())
    if title:
        fig.suptitle(title, fontsize=10)
    fig.savefig(path, dpi=100)
    plt.close(fig)


# ---------------------------------------------------------------------------
# CLI


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sweep",
        help="map worst tracking error over a latency x loss grid, per controller variant",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_scenario_args(p)
    p.add_argument(
        "--latency",
        default=None,
        help="latencies, e.g. 0,1,2,5,10,20ms (default that; 0 with --dt)",
    )
    p.add_argument(
        "--loss", default=None, help="loss rates, e.g. 0,5,10,20%% (default that; 0 with --dt)"
    )
    p.add_argument(
        "--dt",
        default=None,
        help="control periods sim.dt to sweep too, e.g. 0.5,1,2,5,10ms (default: the scenario's)",
    )
    p.add_argument("--jitter", default=None, help="extra delay spread in every cell, e.g. 1ms")
    p.add_argument("--jitter-model", default="uniform", choices=("uniform", "normal", "pareto"))
    p.add_argument("--seed", type=int, default=0, help="seed of every random fault decision")
    p.add_argument(
        "--compare",
        nargs="+",
        default=[],
        metavar="KEY=V1[,V2...]",
        help="variant families, e.g. compensation=none,default controller.law=linear",
    )
    p.add_argument("--out", required=True, help="folder for sweep.csv, sweep.json, sweep.png")
    p.add_argument("--jobs", type=int, default=None, help="worker processes (default: all cores)")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    p.set_defaults(func=run)


DEFAULT_LATENCY = "0,1,2,5,10,20ms"
DEFAULT_LOSS = "0,5,10,20%"


def run(args: argparse.Namespace) -> int:
    swept_dt = args.dt is not None
    latencies = parse_latencies(args.latency or ("0ms" if swept_dt else DEFAULT_LATENCY))
    losses = parse_losses(args.loss or ("0%" if swept_dt else DEFAULT_LOSS))
    dts = parse_dts(args.dt) if swept_dt else [1e3 * load(args.scenario, args.overrides).dt]
    jitter_ms = parse_duration(args.jitter, "--jitter") * 1e3 if args.jitter else 0.0
    jobs = args.jobs if args.jobs is not None else (os.cpu_count() or 1)
    if jobs < 1:
        raise ValueError(f"--jobs must be >= 1, got {jobs}")
    variants = resolve_variants(args.scenario, args.overrides, parse_compare(args.compare))
    cells = [
        Cell(
            v.name,
            args.scenario,
            (*args.overrides, *v.overrides, *((f"sim.dt={dt / 1e3!r}",) if swept_dt else ())),
            lat,
            loss,
            jitter_ms,
            args.jitter_model,
            args.seed,
            dt,
        )
        for v in variants
        for dt in dts
        for loss in losses
        for lat in latencies
    ]
    d = out_dir(args.out)
    progress = None if args.quiet else Progress(f"sweep {Path(args.scenario).stem}")
    rows = run_sweep(cells, min(jobs, len(cells)), progress)
    if progress is not None:
        progress.done()

    names = [v.name for v in variants]
    write_csv(d / "sweep.csv", rows)
    panel_dts = dts if len(dts) > 1 else None
    tables = markdown_tables(rows, names, latencies, losses, panel_dts)
    jitter_note = f", jitter {jitter_ms:g} ms" if jitter_ms else ""
    title = f"{Path(args.scenario).stem}: worst RMS tracking error (seed {args.seed}{jitter_note})"
    written = "sweep.csv, sweep.json, sweep.md and sweep.png"
    if panel_dts:
        by_dt = dt_table(rows, names, latencies, losses, dts)
        (d / "sweep_dt.md").write_text(by_dt)
        plot_dt(d / "sweep_dt.png", dt_series(rows, names, latencies, losses, dts), title)
        grid_of_one = len(latencies) * len(losses) == 1  # the dt table says it all
        tables = f"**worst RMS tracking against dt**\n\n{by_dt}" + (
            "" if grid_of_one else f"\n{tables}"
        )
        written = "sweep.csv, sweep.json, sweep.md, sweep.png, sweep_dt.md and sweep_dt.png"
    (d / "sweep.md").write_text(tables)
    plot_heatmaps(d / "sweep.png", rows, names, latencies, losses, title=title, dts_ms=panel_dts)
    write_json(
        d / "sweep.json",
        {
            "command": shlex.join(["swarm", *sys.argv[1:]]) if sys.argv else "",
            "argv": sys.argv[1:],
            "scenario": args.scenario,
            "overrides": list(args.overrides),
            "latency_ms": latencies,
            "loss": losses,
            "dt_ms": dts,
            "dt_swept": swept_dt,
            "jitter_ms": jitter_ms,
            "jitter_model": args.jitter_model,
            "seed": args.seed,
            "jobs": jobs,
            "variants": [
                {"name": v.name, "overrides": list(v.overrides), "aliases": list(v.aliases)}
                for v in variants
            ],
            "cells": rows,
        },
    )
    print(tables, end="")
    for v in variants:
        if v.aliases:
            print(f"({', '.join(v.aliases)}: the same configuration as {v.name}, run once)")
    errors = [r for r in rows if r.get("error")]
    for r in errors:
        print(
            f"swarm sweep: cell {r['variant']} {r['latency_ms']:g} ms {100 * r['loss']:g}% "
            f"dt {r['dt_ms']:g} ms failed: {r['error']}",
            file=sys.stderr,
        )
    print(f"wrote {d}/{written}")
    return 1 if errors else 0
