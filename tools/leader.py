"""``swarm leader SCENARIO``: the virtual leader's reference on ``ns/leader/ref``.

Lockstep: one reference per step, published when the plant's meas of the step
appears (the step tick). Realtime: one per period on the swarm clock.
"""

from __future__ import annotations

import argparse

from .agent import cli_main
from .processes import add_process_args


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "leader",
        help="run the virtual leader as one Zenoh process",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_process_args(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    return cli_main("leader", args)
