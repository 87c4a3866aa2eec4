"""``swarm demo``: the paper's two cases and the baseline, in-process and over Zenoh.

Runs paper case 1 (full state), case 2 (output feedback, eps = 0.005 and 0.001),
the linear baseline of each, and case 1 again as a Zenoh swarm in lockstep (one
OS process per part), then prints the RMS tables laid out like the paper's
Tables 2 and 3 with the paper's rows beside ours, and the paths of the figures.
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

# (folder, scenario, overrides, label)
SIM_RUNS = [
    ("case1", "paper_case1", [], "Proposed law (19), in-process"),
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


def run(args: argparse.Namespace) -> int:
    from .report import comparison_table

    root = out_dir(args.out)
    t0 = time.monotonic()
    results: dict[str, dict] = {}
    print(
        f"swarm demo: {len(SIM_RUNS)} in-process runs of 15 s each "
        f"({args.jobs} in parallel), then case 1 over Zenoh",
        file=sys.stderr,
    )
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        futures = [pool.submit(_sim, str(root / f), sc, ov) for f, sc, ov, _ in SIM_RUNS]
        for fut in futures:
            folder, metrics = fut.result()
            results[Path(folder).name] = metrics
            print(
                f"  done {Path(folder).name:16s} worst rms_tracking "
                f"{metrics['worst_rms_tracking']!s:>24}  ({time.monotonic() - t0:.0f} s)",
                file=sys.stderr,
            )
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
    case1 = [(labels[k], results[k]) for k in ("case1", "case1_linear")]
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
