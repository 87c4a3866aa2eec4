"""``swarm agent SCENARIO --id I``: one agent's controller as one Zenoh process.

``--id 1,2,3`` (or ``--id 1 --id 2 --id 3``) hosts several agents in this one process:
one Zenoh session and one fixed-step loop, each agent still on its own keys with its
own liveliness token (``tools.hosts``); co-hosted neighbours exchange states in memory.

Senses ``ns/plant/<i>/meas``, publishes ``ns/agent/<i>/state``, reads its
neighbours' states (and the leader's ref if b_i > 0), publishes
``ns/plant/<i>/cmd`` and a health message at ~10 Hz (and a final one at exit).
Link faults (--latency/--jitter/--loss) apply here, on the receiving side.
With ``--mavlink CONN`` it flies a PX4/ArduPilot vehicle instead (``tools.vehicles``).
"""

from __future__ import annotations

import argparse

from .common import fault_plan, load_scenario
from .hosts import parse_ids, run_agent_host
from .processes import (
    add_process_args,
    log,
    options_from_args,
    run_agent,
    run_leader,
    run_plant,
    setup_logging,
)
from .vehicles import add_agent_args, run_vehicle_agent


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "agent",
        help="run one agent's controller as one Zenoh process",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_process_args(p)
    p.add_argument(
        "--id",
        action="append",
        required=True,
        metavar="I[,J...]",
        help="agent id (>= 1); several (--id 1,2,3 or repeated) host those agents in this one "
        "process: one session, one loop, each on its own keys",
    )
    p.add_argument(
        "--phase",
        type=float,
        default=None,
        help="realtime: seconds after the plant's deadline this agent steps "
        "(default 0.0004, so the meas of the step is in)",
    )
    add_agent_args(p)  # --mavlink CONN and the flight flags: the agent flies its own vehicle
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    return cli_main("agent", args)


def cli_main(role: str, args: argparse.Namespace) -> int:
    """What ``swarm plant|leader|agent`` run (tools/plant.py etc. are thin wrappers)."""
    setup_logging(getattr(args, "verbose", False))
    sc = load_scenario(args)
    opts = options_from_args(sc, args)
    if role == "plant":
        plan = fault_plan(sc, args)
        if any(spec.plant in ("cmd", "both") for spec in plan.specs):
            log.error("plant: faults on the command links are modelled by `swarm sim` only")
            return 2
        return run_plant(sc, opts)
    if role == "leader":
        return run_leader(sc, opts)
    try:
        ids = parse_ids(args.id)
    except ValueError as exc:
        log.error("agent: %s", exc)
        return 2
    if getattr(args, "mavlink", None):
        if len(ids) != 1:
            # A vehicle agent owns its MAVLink link: one vehicle per process.
            log.error("agent: --mavlink flies one vehicle: give one --id, not %s", ids)
            return 2
        args.id = ids[0]
        return run_vehicle_agent(sc, ids[0], opts, args)
    if len(ids) == 1:
        return run_agent(sc, ids[0], opts, fault_plan(sc, args))
    return run_agent_host(sc, ids, opts, fault_plan(sc, args))
