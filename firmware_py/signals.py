"""Input slots the runtime fills and the control laws read.

The laws never talk to a bus: the runtime (``bus.neighbours.NeighbourTable``,
the in-process simulator, the MAVLink adapter) writes the freshest samples into
these preallocated slots and the law reads them. Every list is allocated once,
at construction, and overwritten in place, so a step allocates nothing.

Conventions shared by every part of the project:
  * agent ids are ints >= 1, the virtual leader is node 0;
  * ``m`` is the number of independent axes an agent controls (1 for the paper's
    scalar agents, 3 for a multirotor's x, y, z) and ``n`` the order per axis;
  * vectors are flat, axis-major: ``x[a * n + k]`` is derivative k of axis a.
"""

from __future__ import annotations

import math


class NeighbourSlot:
    """The freshest state a neighbour published (Remark 5, note 7).

    ``x``: its state estimate (m*n); ``nu``: its own estimate of x_{j,n}' per
    axis, ``f_j + g_j u_j(prev) + d_hat_j``; ``v``: its estimate of the leader's
    reference y0..y0^(n+1) (m*(n+2), valid if ``v_valid``); ``stamp``: sample time in swarm
    time; ``step``: its step counter; ``seq``: its message sequence number;
    ``received_at``: swarm time of arrival; ``valid``: has ever been filled.
    """

    __slots__ = (
        "agent_id",
        "weight",
        "n",
        "m",
        "x",
        "nu",
        "v",
        "v_valid",
        "stamp",
        "step",
        "seq",
        "received_at",
        "valid",
    )

    def __init__(self, agent_id: int, weight: float, n: int, m: int = 1) -> None:
        self.agent_id = agent_id
        self.weight = float(weight)
        self.n = n
        self.m = m
        self.x = [0.0] * (n * m)
        self.nu = [0.0] * m
        self.v = [0.0] * ((n + 2) * m)  # its leader estimate y0..y0^(n+1) per axis
        self.v_valid = False
        self.stamp = -math.inf
        self.step = -1
        self.seq = -1
        self.received_at = -math.inf
        self.valid = False

    def age(self, now: float) -> float:
        """Seconds between the sample time and ``now`` (inf if never filled)."""
        return now - self.stamp if self.valid else math.inf


class LeaderSlot:
    """The virtual leader's reference y0 and its derivatives up to n, per axis.

    ``y[a * (n + 1) + k]`` is d^k y0 / dt^k of axis a at ``stamp``.
    """

    __slots__ = ("n", "m", "y", "stamp", "step", "seq", "received_at", "valid")

    def __init__(self, n: int, m: int = 1) -> None:
        self.n = n
        self.m = m
        self.y = [0.0] * ((n + 1) * m)
        self.stamp = -math.inf
        self.step = -1
        self.seq = -1
        self.received_at = -math.inf
        self.valid = False

    def age(self, now: float) -> float:
        return now - self.stamp if self.valid else math.inf
