"""``swarm vehicle [SCENARIO --id I]``: start one vehicle SITL (PX4- or ArduPilot-like) by hand.

With a scenario and an agent id, the vehicle's kind, home, wind, gusts, seed and physics
rate come from the scenario (``[vehicles]`` and the agent's ``vehicle = {...}``) and the
instance is the agent's index (PX4-like: UDP 14540 + i, ArduPilot-like: TCP 5760 + 10 i);
the flags override any of them. Without a scenario the flags alone describe the vehicle.
Prints one JSON line (``{"event": "listening", "conn": ...}``) when its socket is up and
runs until SIGTERM/SIGINT. ``swarm run`` starts these itself for a vehicle scenario.

The vehicle flags of ``swarm agent`` (``--mavlink CONN``, ``--arm``, ``--takeoff H``,
``--no-land``) are ``tools.vehicles.add_agent_args``, which ``tools.agent`` calls.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "vehicle",
        help="start one vehicle SITL (PX4- or ArduPilot-like MAVLink multirotor)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("scenario", nargs="?", default=None, help="take the vehicle from this scenario")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a scenario key (as in swarm run)",
    )
    p.add_argument("--id", type=int, default=None, help="agent id of the vehicle (with SCENARIO)")
    p.add_argument("--autopilot", choices=("px4", "ardupilot"), default=None)
    p.add_argument("--instance", type=int, default=None, help="SITL instance (ports)")
    p.add_argument("--home", default=None, metavar="LAT,LON,ALT")
    p.add_argument(
        "--origin", default=None, metavar="LAT,LON,ALT", help="EKF origin (default home)"
    )
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--wind", default=None, metavar="N,E,D", help="mean wind, m/s")
    p.add_argument("--gust-std", type=float, default=None, help="gust std per axis, m/s")
    p.add_argument("--physics-hz", type=float, default=None)
    for flag, helptext in (
        ("--ready-after", "seconds until GPS/EKF ready"),
        ("--offboard-loss", "PX4 COM_OF_LOSS_T, s"),
        ("--guided-timeout", "ArduPilot GUID_TIMEOUT, s"),
        ("--pos-noise-std", "position noise std, m"),
    ):
        p.add_argument(flag, type=float, default=None, help=helptext)
    for flag in ("--sysid", "--api-port", "--sim-port", "--tcp-port"):
        p.add_argument(flag, type=int, default=None)
    p.add_argument(
        "--rt-priority",
        type=int,
        default=None,
        metavar="N",
        help="run at SCHED_FIFO priority N (best effort), e.g. above the agents on one machine",
    )
    p.set_defaults(func=run)


def sim_argv(args: argparse.Namespace) -> list[str]:
    """The ``sitl.vehicle`` command line: the scenario's vehicle, then the explicit flags."""
    from sitl.scenario import ScenarioError, load

    argv: list[str] = []
    if args.scenario is not None:
        from .vehicles import vehicle_argv, vehicle_plan

        if args.id is None:
            raise ScenarioError("swarm vehicle SCENARIO needs --id (the agent of the vehicle)")
        sc = load(args.scenario, args.overrides)
        sc.agent_spec(args.id)
        plan = vehicle_plan(sc)
        argv = vehicle_argv(sc, plan, args.id, sc.agent_ids.index(args.id))
    elif args.id is not None:
        raise ScenarioError("--id needs a SCENARIO to take the vehicle from")
    explicit = {
        "--autopilot": args.autopilot,
        "--instance": args.instance,
        "--home": args.home,
        "--origin": args.origin,
        "--seed": args.seed,
        "--wind": args.wind,
        "--gust-std": args.gust_std,
        "--physics-hz": args.physics_hz,
        "--ready-after": args.ready_after,
        "--offboard-loss": args.offboard_loss,
        "--guided-timeout": args.guided_timeout,
        "--pos-noise-std": args.pos_noise_std,
        "--sysid": args.sysid,
        "--api-port": args.api_port,
        "--sim-port": args.sim_port,
        "--tcp-port": args.tcp_port,
    }
    for flag, value in explicit.items():
        if value is not None:
            argv += [flag, str(value)]  # argparse keeps the last of a repeated flag
    return argv


def run(args: argparse.Namespace, argv: Sequence[str] | None = None) -> int:
    from sitl import vehicle

    from .processes import die_with_parent

    die_with_parent()
    if args.rt_priority:
        from firmware_py.realtime import try_realtime

        info = try_realtime(priority=args.rt_priority, timer_slack_ns=1000)
        if "reason" in info:
            print(f"swarm vehicle: SCHED_FIFO not applied ({info['reason']})", file=sys.stderr)
    return vehicle.main(sim_argv(args) if argv is None else argv)
