"""``swarm agent SCENARIO --id I``: one agent's controller as one Zenoh process.

Senses ``ns/plant/<i>/meas``, publishes ``ns/agent/<i>/state``, reads its
neighbours' states (and the leader's ref if b_i > 0), publishes
``ns/plant/<i>/cmd`` and a health message at ~10 Hz (and a final one at exit).
Link faults (--latency/--jitter/--loss) apply here, on the receiving side.
With ``--mavlink CONN`` it flies a PX4/ArduPilot vehicle instead (``tools.vehicles``).
"""

from __future__ import annotations

import argparse

from .processes import add_process_args, cli_main
from .vehicles import add_agent_args


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "agent",
        help="run one agent's controller as one Zenoh process",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_process_args(p)
    p.add_argument("--id", type=int, required=True, help="agent id (>= 1)")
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
