"""``swarm report DIR``: the run's RMS table beside the paper's (Tables 2, 3), and its figures.

Reads DIR/metrics.json and the run's samples: DIR/trace.npz if present, else
the recording DIR/run.mcap (``swarm record``). From the samples it recomputes
the metrics with ``sitl.metrics.compute_metrics`` (the one implementation) and
prints them beside the run's own, with the largest relative difference: they
must agree. Writes DIR/report.md and PNG figures like the paper's Figures 2-6.
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sitl.metrics import compute_metrics
from sitl.scenario import Scenario, ScenarioError, load, parse_set
from sitl.simulator import Trace

from .common import fail, fmt, scenario_facts, write_json

# The paper's Tables 2 and 3 (Zhang et al., Drones 2023, 7, 197): RMS over 10 s < t <= 15 s,
# E_y~1..4 then E_e1..4, for the proposed method and the comparison method [56].
PAPER_TABLES: dict[str, dict[str, Any]] = {
    "paper_case1": {
        "table": "Table 2",
        "proposed": ([4.57e-7, 8.87e-7, 1.36e-6, 1.33e-6], [8.18e-8, 5.72e-7, 5.96e-7, 5.27e-7]),
        "baseline": ([0.0215, 0.0288, 0.0401, 0.0413], [0.0143, 0.0123, 0.0103, 0.0138]),
        "baseline_name": "state feedback-based",
    },
    "paper_case2": {
        "table": "Table 3",
        "proposed": ([0.0014] * 4, [0.0014, 0.0014, 5.74e-7, 5.48e-7]),
        "baseline": ([0.0214, 0.0287, 0.0400, 0.0412], [0.0144, 0.0123, 0.0103, 0.0137]),
        "baseline_name": "high-gain observer-based",
    },
}

PAPER_WINDOW = (10.0, 15.0)

# Metrics compared between the run's metrics.json and the recomputation.
COMPARED = (
    "rms_tracking",
    "rms_consensus",
    "max_abs_u",
    "worst_rms_tracking",
    "worst_rms_consensus",
    "steps",
    "window_samples",
    "diverged",
)
AGREE_REL = 1e-9  # recomputed metrics agree when every relative difference is below this


def controller_law(metrics: Mapping[str, Any]) -> str:
    """The run's law: ``controller_law`` if recorded, else from ``--set controller.law=``."""
    law = metrics.get("controller_law")
    if isinstance(law, str):
        return law
    for expr in metrics.get("overrides") or []:
        try:
            path, value = parse_set(expr)
        except ScenarioError:
            continue
        if path == ["controller", "law"] and isinstance(value, str):
            law = value
    return law if isinstance(law, str) else "barrier"


def paper_rows(scenario: str, law: str = "barrier") -> list[tuple[str, list[float], list[float]]]:
    """The paper's rows for a paper scenario (empty otherwise), the one matching ``law`` first."""
    ref = PAPER_TABLES.get(scenario)
    if ref is None:
        return []
    proposed = (f"Paper {ref['table']}: proposed method", *ref["proposed"])
    baseline = (f"Paper {ref['table']}: method [56] ({ref['baseline_name']})", *ref["baseline"])
    return [baseline, proposed] if law == "linear" else [proposed, baseline]


_SUPERSCRIPT = str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹")


def _cell(v: float | None) -> str:
    """3 significant digits; the paper's ``4.57×10⁻⁷`` outside [1e-3, 1e3)."""
    if v is None or not math.isfinite(v):
        return "–"
    if v == 0 or 1e-3 <= abs(v) < 1e3:
        return f"{v:.3g}"
    mant, exp = f"{v:.2e}".split("e")
    return f"{mant}×10{str(int(exp)).translate(_SUPERSCRIPT)}"


def _table(header_n: int, rows: Sequence[tuple[str, Sequence[Any], Sequence[Any]]]) -> str:
    head = [
        "Method",
        *(f"E_ỹ{k}" for k in range(1, header_n + 1)),
        *(f"E_e{k}" for k in range(1, header_n + 1)),
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for label, ey, ee in rows:
        ey = list(ey) + [None] * (header_n - len(ey))
        ee = list(ee) + [None] * (header_n - len(ee))
        lines.append("| " + " | ".join([label, *map(_cell, ey), *map(_cell, ee)]) + " |")
    return "\n".join(lines)


def run_label(metrics: Mapping[str, Any]) -> str:
    """``barrier, full state, inproc`` style description of a run."""
    parts = [controller_law(metrics)]
    meas = metrics.get("measurement")
    if meas:
        parts.append("output feedback" if meas == "output" else "full state")
    if metrics.get("eps") is not None:
        parts.append(f"ε = {metrics['eps']}")
    if metrics.get("mode"):
        parts.append(str(metrics["mode"]))
    return ", ".join(parts)


def comparison_table(rows: list[tuple[str, dict]]) -> str:
    """Markdown table of several runs' RMS errors with the paper's rows for their scenarios.

    ``rows``: (label, metrics.json dict). Columns E_ỹ1..E_ỹN then E_e1..E_eN
    as in the paper's Tables 2 and 3.
    """
    body: list[tuple[str, Sequence[Any], Sequence[Any]]] = []
    papers: list[tuple[str, list[float], list[float]]] = []
    seen: set[str] = set()
    width = 0
    for label, metrics in rows:
        body.append((label, metrics.get("rms_tracking") or [], metrics.get("rms_consensus") or []))
        width = max(width, len(metrics.get("agents") or []))
        name = str(metrics.get("scenario", ""))
        if name in PAPER_TABLES and name not in seen:
            seen.add(name)
            papers.extend(paper_rows(name))
    return _table(max(width, 4 if papers else 1), [*body, *papers])


def run_table(metrics: Mapping[str, Any]) -> str:
    """The run's row, the paper's rows when it is a paper scenario, and run/paper ratios."""
    law = controller_law(metrics)
    ey, ee = metrics.get("rms_tracking") or [], metrics.get("rms_consensus") or []
    rows: list[tuple[str, Sequence[Any], Sequence[Any]]] = [
        (f"This run ({run_label(metrics)})", ey, ee)
    ]
    paper = paper_rows(str(metrics.get("scenario", "")), law)
    rows.extend(paper)
    if paper and len(ey) == len(paper[0][1]):

        def ratio(a: Sequence[Any], b: Sequence[float]) -> list[float | None]:
            return [None if x is None else x / y for x, y in zip(a, b, strict=True)]

        rows.append(
            (f"Ratio: this run / {paper[0][0]}", ratio(ey, paper[0][1]), ratio(ee, paper[0][2]))
        )
    return _table(max(len(ey), 4 if paper else 1), rows)


# -- recomputing the metrics from the samples ---------------------------------------------


def scenario_for(metrics: Mapping[str, Any], folder: Path, explicit: str | None = None) -> Scenario:
    """The run's scenario: ``explicit``, else the path recorded beside the run, else its name."""
    extra: dict[str, Any] = {}
    record = folder / "record.json"
    if record.exists():
        extra = json.loads(record.read_text())
    overrides = list(metrics.get("overrides") or extra.get("overrides") or [])
    candidates = (
        [explicit]
        if explicit
        else [
            metrics.get("scenario_path"),
            extra.get("scenario_path"),
            metrics.get("scenario"),
            extra.get("scenario"),
        ]
    )
    errors = []
    for cand in candidates:
        if cand:
            try:
                return load(cand, overrides)
            except ScenarioError as exc:
                errors.append(str(exc))
    raise ScenarioError("cannot find the run's scenario (give --scenario): " + "; ".join(errors))


def trace_metrics(trace: Trace, sc: Scenario, metrics: Mapping[str, Any]) -> dict[str, Any]:
    """compute_metrics on a trace, as the run computed them (formation offsets removed)."""
    k = min(len(trace.t), trace.steps_done + 1)
    y, y0 = trace.outputs()
    off = np.array(
        [sc.agent_spec(i).extra.get("offset") or [0.0] * sc.m for i in trace.ids], dtype=float
    )
    window = metrics.get("window") or list(sc.rms_window)
    return compute_metrics(
        scenario=str(metrics.get("scenario", sc.name)),
        mode=str(metrics.get("mode", "recorded")),
        ids=trace.ids,
        t=trace.t[:k],
        y=y[:k] - off[None],
        y0=y0[:k],
        u=trace.u[:k],
        edges=sc.edges,
        b=sc.b,
        window=window,
        steps=trace.steps_done,
    )


def max_relative_difference(given: Mapping[str, Any], recomputed: Mapping[str, Any]) -> float:
    """Largest |a - b| / max(|a|, |b|) over the compared metrics (inf if one is missing)."""
    worst = 0.0
    for key in COMPARED:
        a, b = given.get(key), recomputed.get(key)
        if key not in given:
            continue
        av = a if isinstance(a, list) else [a]
        bv = b if isinstance(b, list) else [b]
        if len(av) != len(bv):
            return math.inf
        for x, y in zip(av, bv, strict=True):
            if x is None or y is None:
                if x is not y:
                    return math.inf
                continue
            x, y = float(x), float(y)
            scale = max(abs(x), abs(y))
            if scale > 0:
                worst = max(worst, abs(x - y) / scale)
    return worst


@dataclass
class RunReport:
    folder: Path
    metrics: dict[str, Any]
    source: str  # "trace.npz", "trace/" (streamed chunks), "run.mcap" or "" (metrics only)
    trace: Trace | None = None
    scenario: Scenario | None = None
    recomputed: dict[str, Any] | None = None
    max_rel_diff: float | None = None
    notes: list[str] = field(default_factory=list)
    figures: list[Path] = field(default_factory=list)
    markdown: Path | None = None


def load_run(folder: str | Path, scenario: str | None = None, align: str = "auto") -> RunReport:
    """Read DIR/metrics.json and the samples (trace.npz, else run.mcap) and recompute."""
    from .record import RECORDING_NAME, load_recording

    d = Path(folder)
    metrics_path = d / "metrics.json"
    metrics: dict[str, Any] = json.loads(metrics_path.read_text()) if metrics_path.exists() else {}
    rep = RunReport(folder=d, metrics=metrics, source="")
    try:
        rep.scenario = scenario_for(metrics, d, scenario)
    except ScenarioError as exc:
        rep.notes.append(str(exc))
    if (d / "trace.npz").exists():
        rep.trace, rep.source = Trace.load(str(d / "trace.npz")), "trace.npz"
    elif (d / "trace" / "index.json").exists():  # streamed, never folded: the run died
        rep.trace, rep.source = Trace.load(str(d / "trace")), "trace/"
        rep.notes.append(
            f"streamed trace {d / 'trace'}: the run did not finish; samples up to "
            f"t = {rep.trace.steps_done * float(rep.trace.t[1] - rep.trace.t[0]):.3f} s "
            f"({rep.trace.steps_done} steps)"
        )
    elif (d / RECORDING_NAME).exists():
        if rep.scenario is None:
            raise ScenarioError(
                f"{d / RECORDING_NAME}: reading it needs the scenario: " + "; ".join(rep.notes)
            )
        rec = load_recording(d / RECORDING_NAME, rep.scenario, align)
        rep.trace, rep.source = rec.trace, RECORDING_NAME
        rep.notes.append(
            f"recording aligned by {rec.align}; messages {rec.counts}; "
            f"rows without a sample {rec.missing}"
        )
    if not metrics and rep.trace is None:
        raise FileNotFoundError(f"{d}: no metrics.json, trace.npz or {RECORDING_NAME}")
    if rep.trace is not None and rep.scenario is not None:
        rep.recomputed = trace_metrics(rep.trace, rep.scenario, metrics)
        if metrics:
            rep.max_rel_diff = max_relative_difference(metrics, rep.recomputed)
        else:  # a bare recording: its recomputed metrics are the run's metrics
            rep.metrics = metrics = dict(rep.recomputed, source=rep.source)
            if rep.scenario.controller.get("law"):
                metrics["controller_law"] = rep.scenario.controller["law"]
            metrics["measurement"] = rep.scenario.measurement
    return rep


def with_scenario_facts(metrics: Mapping[str, Any], sc: Scenario | None) -> dict[str, Any]:
    """``metrics`` plus law, measurement and eps from the scenario where metrics lack them."""
    out = dict(metrics)
    if sc is not None:
        for key, value in scenario_facts(sc).items():
            if value is not None:
                out.setdefault(key, value)
    return out


def figure_title(metrics: Mapping[str, Any]) -> str:
    return f"{metrics.get('scenario', 'run')} ({run_label(metrics)})"


def write_report(rep: RunReport, figures: bool = True) -> RunReport:
    """Write DIR/report.md (and the PNGs); fills ``rep.figures`` and ``rep.markdown``."""
    from .figures import plot_run, run_view

    m, d = with_scenario_facts(rep.metrics, rep.scenario), rep.folder
    if figures and rep.trace is not None:
        sc = rep.scenario
        offsets = {i: sc.agent_spec(i).extra.get("offset") for i in sc.agent_ids} if sc else None
        view = run_view(
            rep.trace, edges=sc.edges if sc else None, b=sc.b if sc else None, offsets=offsets
        )
        measurement = str(m.get("measurement") or (sc.measurement if sc else "full"))
        rep.figures = plot_run(view, d, figure_title(m), measurement)
    window = m.get("window") or ["?", "?"]
    lines = [
        f"# Report: {m.get('scenario', d.name)}",
        "",
        f"Run: {run_label(m)}; {m.get('steps', '?')} steps, diverged = {m.get('diverged')}.",
        f"RMS window {window[0]} s < t ≤ {window[1]} s ({m.get('window_samples', '?')} samples), "
        "from the plant's true states (ground truth), as (103) of the paper.",
        "",
        run_table(m),
        "",
    ]
    if m.get("scenario") in PAPER_TABLES and list(window) != list(PAPER_WINDOW):
        lines += [
            f"**Not comparable with the paper:** its rows are RMS over {PAPER_WINDOW[0]} s "
            f"< t ≤ {PAPER_WINDOW[1]} s, this run's over {window[0]} s < t ≤ {window[1]} s.",
            "",
        ]
    if m.get("scenario") in PAPER_TABLES:
        lines += [
            "The paper's rows are copied from its "
            f"{PAPER_TABLES[m['scenario']]['table']}; the last row divides this run by the "
            "paper row of the same method.",
            "",
        ]
    if m.get("max_abs_u"):
        lines += [
            "Max |u_i|: "
            + ", ".join(
                f"agent {a}: {fmt(v)}"
                for a, v in zip(m.get("agents", []), m["max_abs_u"], strict=False)
            ),
            "",
        ]
    if rep.recomputed is not None and rep.max_rel_diff is not None:
        verdict = "agree" if rep.max_rel_diff <= AGREE_REL else "DISAGREE"
        lines += [
            f"Metrics recomputed from {rep.source}: {verdict} with metrics.json "
            f"(max relative difference {rep.max_rel_diff:.3g}).",
            "",
        ]
    for note in rep.notes:
        lines += [f"Note: {note}", ""]
    if rep.figures:
        lines += ["## Figures", ""]
        lines += [f"![{p.stem}]({p.name})" for p in rep.figures]
        lines.append("")
    rep.markdown = d / "report.md"
    rep.markdown.write_text("\n".join(lines))
    return rep


# -- the subcommand ------------------------------------------------------------------------


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "report",
        help="RMS table beside the paper's and figures of a run folder",
        description=__doc__,
    )
    p.add_argument("dir", help="run folder (metrics.json with trace.npz or run.mcap)")
    p.add_argument(
        "--scenario",
        default=None,
        help="scenario of the run, if metrics.json/record.json do not locate it",
    )
    p.add_argument(
        "--align",
        default="auto",
        choices=("auto", "step", "stamp"),
        help="how to align a recording's samples to the plant's (default auto)",
    )
    p.add_argument("--no-figures", action="store_true", help="only report.md")
    p.add_argument(
        "--check",
        action="store_true",
        help="exit 1 if the recomputed metrics disagree with metrics.json",
    )
    p.set_defaults(func=run)


def _print_metrics(label: str, metrics: Mapping[str, Any]) -> None:
    print(f"{label}:")
    for key in ("rms_tracking", "rms_consensus", "max_abs_u"):
        vals = metrics.get(key) or []
        print(f"  {key:14s} " + "  ".join(f"{fmt(v):>10s}" for v in vals))


def run(args: argparse.Namespace) -> int:
    folder = Path(args.dir)
    if not folder.is_dir():
        return fail(f"{folder}: not a folder")
    try:
        rep = load_run(folder, args.scenario, args.align)
    except FileNotFoundError as exc:
        return fail(str(exc))
    write_report(rep, figures=not args.no_figures)
    if not (folder / "metrics.json").exists() and rep.recomputed is not None:
        write_json(folder / "metrics.json", rep.metrics)
        print(f"wrote {folder / 'metrics.json'} (computed from {rep.source})")
    _print_metrics("metrics.json" if rep.max_rel_diff is not None else "metrics", rep.metrics)
    if rep.recomputed is not None and rep.max_rel_diff is not None:
        _print_metrics(f"recomputed from {rep.source}", rep.recomputed)
        verdict = "agree" if rep.max_rel_diff <= AGREE_REL else "DISAGREE"
        print(f"max relative difference: {rep.max_rel_diff:.3g} ({verdict})")
    for note in rep.notes:
        print(f"note: {note}")
    print(f"wrote {rep.markdown}")
    for p in rep.figures:
        print(f"wrote {p}")
    if args.check and rep.max_rel_diff is not None and rep.max_rel_diff > AGREE_REL:
        return 1
    return 0
