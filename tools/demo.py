"""``swarm demo``: the paper's two cases and the baseline, in-process and over Zenoh.

Runs paper case 1 (full state) with each discretisation of the law (the
implicit sampled-data form, and ``"paper"``: sampled as printed, the default),
case 2 (output feedback, eps = 0.005 and 0.001), the linear baseline of each,
and case 1 again as a Zenoh swarm in lockstep (one OS process per part), then
prints the RMS tables laid out like the paper's Tables 2 and 3 with the paper's
rows beside ours, and the paths of the figures.

The step-size story: case 1 at dt = 1, 2, 5, 10, 20 ms with each discretisation
and the linear baseline (``DT_SWEEP_MS``; the runs above give the 1 ms column),
as a table and ``dt_sweep.png`` (worst RMS against dt, log-log).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from .common import out_dir, write_json
from .report import PAPER_TABLES

# (folder, scenario, overrides, label)
SIM_RUNS = [
    ("case1", "paper_case1", [], "Proposed law (19), sampled as printed (default: paper)"),
    (
        "case1_implicit",
        "paper_case1",
        ["controller.discretisation=implicit"],
        "Proposed law (19), implicit sampled-data form (discretisation = implicit)",
    ),
    ("case1_linear", "paper_case1", ["controller.law=linear"], "Linear baseline, in-process"),
    ("case2_eps0.005", "paper_case2", ["observer.eps=0.005"], "Proposed law (43), eps = 0.005"),
    ("case2_eps0.001", "paper_case2", ["observer.eps=0.001"], "Proposed law (43), eps = 0.001"),
    (
        "case2_linear",
        "paper_case2",
        ["controller.law=linear", "observer.eps=0.001"],
        "Linear baseline + plain HGO, eps = 0.001",
    ),
]

# The dt sweep of case 1: (name, overrides, the SIM_RUNS folder that is its 1 ms run).
DT_SWEEP_MS = (1.0, 2.0, 5.0, 10.0, 20.0)
DT_VARIANTS = (
    ("implicit", ("controller.discretisation=implicit",), "case1_implicit"),
    ("paper (default)", (), "case1"),
    ("linear baseline", ("controller.law=linear",), "case1_linear"),
)


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo",
        help="reproduce the paper's Tables 2 and 3 (in-process and Zenoh)",
        description=__doc__,
    )
    p.add_argument("--out", default="out/demo", help="folder for every run (default out/demo)")
    p.add_argument("--no-zenoh", action="store_true", help="skip the Zenoh lockstep run")
    p.add_argument("--jobs", type=int, default=2, help="in-process runs in parallel (default 2)")
    p.set_defaults(func=run)


def _sim(folder: str, scenario: str, overrides: list[str]) -> tuple[str, dict]:
    """One in-process run with its report and figures (in a worker process)."""
    from .report import load_run, write_report
    from .sim import simulate

    args = argparse.Namespace(
        scenario=scenario,
        overrides=overrides,
        latency=None,
        jitter=None,
        loss=None,
        seed=0,
        jitter_model="uniform",
    )
    metrics, result = simulate(args, quiet=True)
    d = out_dir(folder)
    write_json(d / "metrics.json", metrics)
    result.trace.save(str(d / "trace.npz"))
    rep = write_report(load_run(d))
    metrics["figures"] = [str(f) for f in rep.figures]
    return folder, metrics


def _dt_run(overrides: tuple[str, ...], dt_ms: float) -> dict:
    """Case 1 at one control period, metrics only (in a worker process)."""
    from .sweep import simulate

    return simulate("paper_case1", [*overrides, f"sim.dt={dt_ms / 1e3!r}"])


def run(args: argparse.Namespace) -> int:
    from .report import comparison_table
    from .sweep import plot_dt

    root = out_dir(args.out)
    t0 = time.monotonic()
    results: dict[str, dict] = {}
    print(
        f"swarm demo: {len(SIM_RUNS)} in-process runs of 15 s each and a dt sweep of case 1 "
        f"({args.jobs} in parallel), then case 1 over Zenoh",
        file=sys.stderr,
    )
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        futures = [pool.submit(_sim, str(root / f), sc, ov) for f, sc, ov, _ in SIM_RUNS]
        dt_cells = [(name, ov, dt) for name, ov, _ in DT_VARIANTS for dt in DT_SWEEP_MS[1:]]
        dt_futures = [pool.submit(_dt_run, ov, dt) for _, ov, dt in dt_cells]
        for fut in futures:
            folder, metrics = fut.result()
            results[Path(folder).name] = metrics
            print(
                f"  done {Path(folder).name:16s} worst rms_tracking "
                f"{metrics['worst_rms_tracking']!s:>24}  ({time.monotonic() - t0:.0f} s)",
                file=sys.stderr,
            )
        dt_results: dict[tuple[str, float], dict] = {
            (name, DT_SWEEP_MS[0]): results[folder] for name, _, folder in DT_VARIANTS
        }
        for (name, _, dt), fut in zip(dt_cells, dt_futures, strict=True):
            dt_results[(name, dt)] = fut.result()
        print(f"  done the dt sweep ({time.monotonic() - t0:.0f} s)", file=sys.stderr)
    zenoh_metrics = None
    if not args.no_zenoh:
        zdir = root / "case1_zenoh_lockstep"
        cmd = [
            sys.executable,
            "-m",
            "tools.cli",
            "run",
            "paper_case1",
            "--mode",
            "lockstep",
            "--out",
            str(zdir),
            "--quiet",
        ]
        print(f"  running {' '.join(cmd[2:])}", file=sys.stderr)
        proc = subprocess.run(cmd, check=False)
        if proc.returncode == 0 and (zdir / "metrics.json").exists():
            zenoh_metrics = json.loads((zdir / "metrics.json").read_text())
            results[zdir.name] = zenoh_metrics
        else:
            print(
                f"swarm demo: the Zenoh run failed (exit {proc.returncode}); see {zdir}/logs",
                file=sys.stderr,
            )
    labels = {f: label for f, _, _, label in SIM_RUNS}
    case1 = [(labels[k], results[k]) for k in ("case1", "case1_implicit", "case1_linear")]
    if zenoh_metrics is not None:
        case1.insert(1, ("Proposed law (19), Zenoh lockstep, 1 process per part", zenoh_metrics))
    case2 = [(labels[k], results[k]) for k in ("case2_eps0.005", "case2_eps0.001", "case2_linear")]
    lines = [
        "# swarm demo",
        "",
        "RMS over 10 s < t <= 15 s from the plant's true states, as (103) of the paper.",
        "",
        "## Case 1 (Table 2): all states measured",
        "",
        comparison_table(case1),
        "",
        "## Case 2 (Table 3): output feedback with the cascaded high-gain observer",
        "",
        comparison_table(case2),
        "",
    ]
    dt_md, series = _dt_table(dt_results)
    plot_dt(root / "dt_sweep.png", series, "paper_case1: worst RMS tracking error against dt")
    (root / "dt_sweep.md").write_text(dt_md)
    paper_worst = max(PAPER_TABLES["paper_case1"]["proposed"][0])
    lines += [
        "## Step size: case 1 against the control period dt",
        "",
        f"Worst agent's RMS tracking error. The paper's Table 2 (dt = 1 ms): {paper_worst:.3g}. "
        'implicit: the sampled-data form (docs/controller.md, "Sampled-data form"); '
        "paper: the law sampled as printed (forward Euler, tanh).",
        "",
        dt_md,
        f"Figure: {root / 'dt_sweep.png'}",
        "",
    ]
    if zenoh_metrics is not None:
        a, b = results["case1"], zenoh_metrics
        diff = max(
            abs(x - y) / max(abs(x), 1e-300)
            for key in ("rms_tracking", "rms_consensus")
            for x, y in zip(a[key], b[key], strict=True)
        )
        lines += [f"Zenoh lockstep vs in-process: largest relative difference {diff:.2e}.", ""]
    lines += ["## Figures", ""]
    for key, m in results.items():
        for f in m.get("figures", []):
            lines.append(f"- {key}: {f}")
    text = "\n".join(lines) + "\n"
    (root / "demo.md").write_text(text)
    print(text)
    print(f"wrote {root}/demo.md ({time.monotonic() - t0:.0f} s)")
    return 0


def _dt_table(
    dt_results: dict[tuple[str, float], dict],
) -> tuple[str, list[tuple[str, list[float], list[float | None]]]]:
    """The dt sweep as a Markdown table (a row per variant) and the lines of its figure."""
    head = "| dt | " + " | ".join(f"{dt:g} ms" for dt in DT_SWEEP_MS) + " |"
    rows = [head, "|---|" + "---|" * len(DT_SWEEP_MS)]
    series = []
    for name, _, _ in DT_VARIANTS:
        cells, ys = [], []
        for dt in DT_SWEEP_MS:
            m = dt_results[(name, dt)]
            value = None if m.get("diverged") else m.get("worst_rms_tracking")
            ys.append(value)
            cells.append("diverged" if value is None else f"{value:.2e}")
        rows.append(f"| {name} | " + " | ".join(cells) + " |")
        series.append((name, list(DT_SWEEP_MS), ys))
    return "\n".join(rows) + "\n", series
