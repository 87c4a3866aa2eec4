"""Shared CLI helpers: scenario options, fault flags, output folders, tables."""

from __future__ import annotations

import argparse
import json
import socket
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from bus.faults import FaultPlan, cli_faults, cli_plant_faults
from sitl.scenario import Scenario, load


def free_port(host: str = "127.0.0.1", kind: str = "tcp") -> int:
    """A TCP (or UDP) port on ``host`` that was free a moment ago (the one port finder)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock_type = socket.SOCK_DGRAM if kind == "udp" else socket.SOCK_STREAM
    with socket.socket(family, sock_type) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def add_scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="scenario TOML file, or a built-in name (paper_case1)")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a scenario key, TOML value syntax (repeatable), "
        "e.g. --set observer.eps=0.001 --set 'controller.law=\"linear\"'",
    )


def add_fault_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("link faults (applied to every link, on the receiving side)")
    g.add_argument("--latency", help="fixed latency, e.g. 5ms")
    g.add_argument("--jitter", help="extra delay spread, e.g. 1ms")
    g.add_argument("--jitter-model", default="uniform", choices=("uniform", "normal", "pareto"))
    g.add_argument("--loss", help="loss probability, e.g. 10%% or 0.1")
    g.add_argument("--seed", type=int, default=0, help="seed of every random fault decision")
    g = p.add_argument_group(
        "plant link faults (the plant's measurements and the agents' commands)"
    )
    g.add_argument("--meas-latency", help="latency of the plant's measurement of each agent")
    g.add_argument("--meas-loss", help="share of measurements that miss the agent's step, e.g. 4%%")
    g.add_argument("--cmd-latency", help="latency of each agent's command to the plant")
    g.add_argument("--cmd-loss", help="share of commands the plant never gets")


def load_scenario(args: argparse.Namespace) -> Scenario:
    return load(args.scenario, args.overrides)


def fault_plan(sc: Scenario, args: argparse.Namespace) -> FaultPlan:
    tables = list(sc.faults)
    tables += cli_faults(
        getattr(args, "latency", None),
        getattr(args, "jitter", None),
        getattr(args, "loss", None),
        jitter_model=getattr(args, "jitter_model", "uniform"),
    )
    tables += cli_plant_faults(
        getattr(args, "meas_latency", None),
        getattr(args, "meas_loss", None),
        getattr(args, "cmd_latency", None),
        getattr(args, "cmd_loss", None),
    )
    return FaultPlan.from_config(tables, getattr(args, "seed", 0))


def out_dir(path: str | Path) -> Path:
    p = Path(path)
    p.mkdir(parents=True, exist_ok=True)
    return p


def write_json(path: Path, data: Any) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=False) + "\n")
    tmp.replace(path)


def fmt(v: float | None) -> str:
    if v is None:
        return "-"
    if v == 0 or 1e-3 <= abs(v) < 1e4:
        return f"{v:.4g}"
    return f"{v:.3e}"


def metrics_table(metrics: dict[str, Any]) -> str:
    """A plain-text per-agent table of the headline metrics."""
    ids = metrics["agents"]
    rows = [("agent", "rms_tracking", "rms_consensus", "max_abs_u")]
    for k, aid in enumerate(ids):
        rows.append(
            (
                str(aid),
                fmt(metrics["rms_tracking"][k]),
                fmt(metrics["rms_consensus"][k]),
                fmt(metrics["max_abs_u"][k] if metrics["max_abs_u"] else None),
            )
        )
    widths = [max(len(r[c]) for r in rows) for c in range(4)]
    lines = ["  ".join(cell.rjust(w) for cell, w in zip(r, widths, strict=True)) for r in rows]
    head = (
        f"{metrics['scenario']} ({metrics['mode']}): window {metrics['window']}, "
        f"{metrics['steps']} steps, diverged={metrics['diverged']}"
    )
    return "\n".join([head, *lines])


class Progress:
    """A one-line progress display on a TTY, plain periodic lines otherwise."""

    def __init__(self, label: str, stream=None, every_s: float = 2.0) -> None:
        import time

        self.label = label
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty()
        self.every_s = every_s
        self._time = time.monotonic
        self._last = -1e9
        self._t0 = self._time()

    def __call__(self, done: float, total: float, extra: str = "") -> None:
        now = self._time()
        if not self.tty and now - self._last < self.every_s and done < total:
            return
        if self.tty and now - self._last < 0.1 and done < total:
            return
        self._last = now
        frac = done / total if total else 1.0
        bar = "#" * int(frac * 30)
        line = f"{self.label} [{bar:<30}] {100 * frac:5.1f}%  {now - self._t0:6.1f}s {extra}"
        if self.tty:
            self.stream.write("\r" + line[:200])
            self.stream.flush()
        else:
            self.stream.write(line + "\n")

    def done(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


def fail(msg: str, code: int = 2) -> int:
    print(f"swarm: error: {msg}", file=sys.stderr)
    return code


def scenario_facts(sc: Scenario) -> dict[str, Any]:
    """What a report needs to label a run (law, measurement, eps, where the scenario is)."""
    return {
        "scenario_path": str(sc.path),
        "controller_law": sc.controller.get("law", "barrier"),
        "compensation": sc.controller.get("compensation", "default"),
        "measurement": sc.measurement,
        "eps": sc.observer.get("eps") if sc.measurement == "output" else None,
    }


__all__: Sequence[str] = [
    "add_scenario_args",
    "add_fault_args",
    "load_scenario",
    "fault_plan",
    "out_dir",
    "write_json",
    "metrics_table",
    "Progress",
    "fail",
    "fmt",
]
