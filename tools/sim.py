"""``swarm sim SCENARIO --out DIR``: the in-process lockstep simulator."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math

from sitl.simulator import InProcessSimulator, Outage
from sitl.tracefile import consolidate

from .common import (
    Progress,
    add_fault_args,
    add_scenario_args,
    fault_plan,
    load_scenario,
    metrics_table,
    out_dir,
    scenario_facts,
    write_json,
)


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sim",
        help="run a scenario in-process (plant, leader, agents, one process)",
        description=__doc__,
    )
    add_scenario_args(p)
    add_fault_args(p)
    g = p.add_argument_group("agent faults")
    g.add_argument(
        "--outage",
        action="append",
        default=[],
        type=Outage.parse,
        metavar="AGENT:T_KILL[:T_BACK]",
        help="kill an agent at T_KILL s and start a fresh one at T_BACK s (repeatable), as "
        "swarm run --restart on-failure does; the plant's failsafe brakes its vehicle",
    )
    g.add_argument(
        "--no-rejoin",
        action="store_true",
        help="a restarted agent starts the law at once (no rejoin trajectory)",
    )
    p.add_argument("--out", default=None, help="folder for metrics.json and trace.npz")
    p.add_argument("--json", action="store_true", help="print metrics.json instead of the table")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    p.set_defaults(func=run)


def simulate(
    args: argparse.Namespace, quiet: bool = False, trace_dir: str | None = None
) -> tuple[dict, object]:
    """Run in-process; the trace streams to ``trace_dir`` (a chunk folder) if given."""
    sc = load_scenario(args)
    plan = fault_plan(sc, args)
    outages = getattr(args, "outage", [])
    sim = InProcessSimulator(sc, plan, outages, rejoin=not getattr(args, "no_rejoin", False))
    progress = None if quiet else Progress(f"sim {sc.name}")
    result = sim.run(progress=progress, trace_dir=trace_dir)
    if progress is not None:
        progress(1, 1)
        progress.done()
    result.metrics.update(scenario_facts(sc))
    result.metrics["overrides"] = list(args.overrides)
    result.metrics["seed"] = getattr(args, "seed", 0)
    if outages:
        result.metrics["outages"] = [
            {**dataclasses.asdict(o), "t_back": o.t_back if o.t_back < math.inf else None}
            for o in outages
        ]
    return result.metrics, result


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    d = out_dir(args.out) if args.out else None
    # The trace streams to DIR/trace/ in 1 s chunks as it runs, and is folded into
    # DIR/trace.npz at the end (sitl/tracefile.py): memory does not grow with duration.
    stream = str(d / "trace") if d is not None else None
    metrics, _result = simulate(args, quiet=args.quiet or args.json, trace_dir=stream)
    if d is not None and stream is not None:
        consolidate(stream, d / "trace.npz")
        write_json(d / "metrics.json", metrics)
    if args.json:
        print(json.dumps(metrics, indent=2))
    else:
        print(metrics_table(metrics))
        if args.out:
            print(f"wrote {args.out}/metrics.json and {args.out}/trace.npz")
    return 0
