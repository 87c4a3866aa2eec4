"""Restart policy of ``swarm run --restart on-failure``: which crashed part comes back, how often.

Pure bookkeeping (no processes here): ``tools.run.Launcher`` asks ``should_restart``
when a part exits by itself with a non-zero status, starts it again, and records
the restart with ``restarted`` / ``back``. Only agents restart: a new agent process
starts from a clean state (observers re-initialised from its first measurement,
adaptive gains at K0), joins the running swarm at the current step of the swarm
clock and is heard again because its sequence numbers start at the wall clock
(``bus.messages.SeqCounter``). It comes back to the consensus trajectory along a
2 s rejoin trajectory from wherever the failsafe left its vehicle
(``firmware_py.agent``; docs/controller.md, "Restart and rejoin"). The plant holds
the physics (and the trace) and the leader the time base, so their failure still
stops the run. A part that keeps crashing (``max_restarts``) stops the run too,
rather than looping.

Lockstep cannot restart anything: the plant waits for every agent at every step
and a fresh agent cannot produce the state of a step it never sensed, so
``--restart on-failure`` needs ``--mode realtime``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

RESTART_POLICIES = ("no", "on-failure")
RESTARTABLE_ROLES = ("agent",)
DEFAULT_MAX_RESTARTS = 5


@dataclass
class Restart:
    """One restart: who, the pids, how it ended, and how long until it was back."""

    role: str
    id: int
    old_pid: int
    new_pid: int
    exit_code: int | None
    at_s: float  # launcher monotonic clock when the exit was seen
    back_after_s: float | None = None  # until its liveliness token was back

    def as_dict(self) -> dict[str, Any]:
        return {
            "role": self.role,
            "id": self.id,
            "old_pid": self.old_pid,
            "new_pid": self.new_pid,
            "exit_code": self.exit_code,
            "back_after_s": self.back_after_s,
        }


@dataclass
class RestartPolicy:
    """``mode`` "no" or "on-failure"; at most ``max_restarts`` restarts per part."""

    mode: str = "no"
    max_restarts: int = DEFAULT_MAX_RESTARTS
    history: list[Restart] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.mode not in RESTART_POLICIES:
            raise ValueError(f"--restart {self.mode!r}: must be one of {RESTART_POLICIES}")
        if self.max_restarts < 0:
            raise ValueError(f"max_restarts must be >= 0, got {self.max_restarts}")

    @property
    def enabled(self) -> bool:
        return self.mode == "on-failure"

    def check_mode(self, mode: str) -> None:
        """Refuse a combination that cannot work (lockstep), naming why."""
        if self.enabled and mode != "realtime":
            raise ValueError(
                "--restart on-failure needs --mode realtime: in lockstep the plant waits for "
                "every agent at every step, and a restarted agent cannot give the state of a "
                "step it never sensed"
            )

    def count(self, role: str, ident: int) -> int:
        return sum(1 for r in self.history if (r.role, r.id) == (role, ident))

    def should_restart(self, role: str, ident: int, exit_code: int | None) -> bool:
        """A part that exited by itself with a failure: restart it?"""
        if not self.enabled or role not in RESTARTABLE_ROLES:
            return False
        if exit_code == 0:
            return False
        return self.count(role, ident) < self.max_restarts

    def restarted(
        self, role: str, ident: int, old_pid: int, new_pid: int, exit_code: int | None
    ) -> Restart:
        record = Restart(role, ident, old_pid, new_pid, exit_code, time.monotonic())
        self.history.append(record)
        return record

    def pending(self) -> list[Restart]:
        """Restarts whose process is not back (alive on the bus) yet."""
        return [r for r in self.history if r.back_after_s is None]

    def back(self, record: Restart, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        record.back_after_s = now - record.at_s

    def summary(self) -> list[dict[str, Any]]:
        return [r.as_dict() for r in self.history]
