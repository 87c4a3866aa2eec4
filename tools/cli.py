"""The ``swarm`` command: launch, record, report, sweep and benchmark a consensus swarm."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

# Subcommand modules; each has add_parser(subparsers) and sets args.func.
COMMANDS = (
    "sim",
    "run",
    "plant",
    "leader",
    "agent",
    "record",
    "view",
    "report",
    "sweep",
    "bench",
    "certs",
    "demo",
    "vehicle",
)


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The parser; with ``only`` just that subcommand is imported (a process started as
    ``swarm agent ...`` then does not pay for pymavlink, matplotlib or cryptography)."""
    parser = argparse.ArgumentParser(prog="swarm", description=__doc__)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    names = COMMANDS if only is None else (only,)
    for name in names:
        try:
            module = importlib.import_module(f"tools.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"tools.{name}":
                continue  # not built yet
            raise
        module.add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from sitl.scenario import ScenarioError

    argv = list(sys.argv[1:] if argv is None else argv)
    first = argv[0] if argv else None
    parser = build_parser(first if first in COMMANDS else None)
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except ScenarioError as exc:
        print(f"swarm: error: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:
        print(f"swarm: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("swarm: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
