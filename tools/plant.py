"""``swarm plant SCENARIO``: the plant process (true dynamics of every agent) over Zenoh.

Publishes ``ns/plant/<i>/meas``, takes ``ns/plant/<i>/cmd``; in lockstep it waits for
every command of a step before integrating. With ``--out DIR`` it writes
DIR/trace.npz (the true states, ``sitl.simulator.Trace``) and DIR/metrics.json.
"""

from __future__ import annotations

import argparse

from .agent import cli_main
from .processes import add_process_args


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "plant",
        help="run the plant (agent dynamics) as one Zenoh process",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_process_args(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    return cli_main("plant", args)
