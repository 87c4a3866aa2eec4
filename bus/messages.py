"""Message schemas carried on the bus (wire format: ``bus.codec``).

Conventions (``firmware_py.signals``): agent ids are ints >= 1, the virtual
leader is node 0; vectors are flat and axis-major. ``stamp`` is the sample time
in swarm time (seconds), ``step`` the sender's step counter k >= 0 and ``seq``
the sender's message sequence number, strictly increasing per key.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass, field

SCHEMA_VERSION = 1
LEADER_ID = 0

# Wire "kind" tags, one per message type.
KIND_STATE = "state"
KIND_REF = "ref"
KIND_MEAS = "meas"
KIND_CMD = "cmd"
KIND_HEALTH = "health"
KINDS = (KIND_STATE, KIND_REF, KIND_MEAS, KIND_CMD, KIND_HEALTH)

ROLES = ("agent", "plant", "leader", "recorder", "viewer")


@dataclass(slots=True)
class AgentState:
    """Agent i's state estimate ``x`` (m*n) and ``nu`` (m) = f_i + g_i u_i(prev) + d_hat_i.

    ``v`` (optional, m*(n+2) or empty): the agent's estimate of the leader's
    reference and its derivatives y0..y0^(n+1) at ``stamp`` (delay compensation, docs/delay.md).
    """

    sender: int
    seq: int
    stamp: float
    step: int
    x: list[float]
    nu: list[float]
    v: list[float] = field(default_factory=list)


@dataclass(slots=True)
class LeaderRef:
    """Leader reference: per axis y0, y0', ..., y0^(n) (m*(n+1)).

    Fields after ``sender`` are keyword-only (``sender`` defaults to the leader, 0).
    """

    sender: int = LEADER_ID
    seq: int = field(kw_only=True)
    stamp: float = field(kw_only=True)
    step: int = field(kw_only=True)
    y: list[float] = field(kw_only=True)


@dataclass(slots=True)
class PlantMeas:
    """The plant's true state ``x`` (m*n) of agent ``sender``."""

    sender: int
    seq: int
    stamp: float
    step: int
    x: list[float]


@dataclass(slots=True)
class PlantCmd:
    """Agent ``sender``'s control input ``u`` (m) for the plant."""

    sender: int
    seq: int
    stamp: float
    step: int
    u: list[float]


@dataclass(slots=True)
class Health:
    """Periodic counters of one process (``role`` in ``ROLES``); ``step`` is its step counter."""

    sender: int
    seq: int
    stamp: float
    role: str
    counters: dict[str, int | float] = field(default_factory=dict)
    step: int = 0


Message = AgentState | LeaderRef | PlantMeas | PlantCmd | Health


class SeqCounter:
    """Per-publisher sequence numbers that keep increasing across process restarts.

    Starts at the wall clock in microseconds, so a restarted process (which
    counts up by one per message, far below 1 MHz) begins above every seq it
    sent before; receivers that drop non-increasing seqs then accept it again.
    Thread-safe (``itertools.count`` is atomic under the GIL).
    """

    __slots__ = ("_count",)

    def __init__(self, start: int | None = None) -> None:
        first = time.time_ns() // 1000 if start is None else int(start)
        self._count = itertools.count(first)

    def next(self) -> int:
        return next(self._count)
