"""Neighbour and leader tables: the freshest valid sample per source, in preallocated slots.

Threading contract: ``offer`` runs on Zenoh's callback threads, the control
loop reads the slots on its own thread. Every write (decode, seq check, slot
update, counters) happens under ``table.lock``, and a slot is written only
after the whole message validated, so it is never half-written by a rejected
message. A reader that runs concurrently with ``offer`` must hold the same
lock while it reads (``with table.lock: u = law.update(...)``) or copy a
consistent snapshot with ``copy_to``; single-threaded users (the in-process
simulator, tests) just read ``table.slots``.

Why a lock and not a seqlock: the GIL makes each bytecode atomic but not the
group of field writes, so some guard is needed; an uncontended
``threading.Lock`` costs ~0.1 us, the same as a seqlock's extra reads and
version writes in CPython, and unlike a seqlock it needs no retry loop in the
reader and no "torn read" reasoning. Contention is short: a decode (~4 us) on
the writer side, one step of the law on the reader side.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Iterable

from bus.codec import Decoder
from bus.messages import LEADER_ID
from firmware_py.signals import LeaderSlot, NeighbourSlot

# Reasons the tables add to the decoder's (same dict, ``table.rejected``).
TABLE_REASONS = ("duplicate", "stale_seq", "not_neighbour")


def _copy_neighbour(src: NeighbourSlot, dst: NeighbourSlot) -> None:
    dst.x[:] = src.x
    dst.nu[:] = src.nu
    dst.v[:] = src.v
    dst.v_valid = src.v_valid
    dst.stamp = src.stamp
    dst.step = src.step
    dst.seq = src.seq
    dst.received_at = src.received_at
    dst.valid = src.valid


class NeighbourTable:
    """Freshest valid ``AgentState`` of each neighbour j (weight a_ij) in a ``NeighbourSlot``.

    Only samples with a strictly larger seq than the held one replace it
    (equal: "duplicate", smaller: "stale_seq"); states from ids that are not
    neighbours count as "not_neighbour". ``rejected`` is the decoder's reason
    dict extended with these; ``accepted`` counts samples written.
    """

    def __init__(self, neighbours: dict[int, float], n: int, m: int = 1) -> None:
        for agent_id, weight in neighbours.items():
            if type(agent_id) is not int or agent_id < 1:
                raise ValueError(f"neighbour id {agent_id!r}: must be an int >= 1")
            if not math.isfinite(weight) or weight <= 0:
                raise ValueError(f"neighbour {agent_id} weight {weight!r}: must be finite and > 0")
        self.n = n
        self.m = m
        self.decoder = Decoder(n, m)
        self.slots: list[NeighbourSlot] = [
            NeighbourSlot(agent_id, weight, n, m) for agent_id, weight in sorted(neighbours.items())
        ]
        self._by_id: dict[int, NeighbourSlot] = {s.agent_id: s for s in self.slots}
        self.rejected: dict[str, int] = self.decoder.rejected
        self.rejected.update(dict.fromkeys(TABLE_REASONS, 0))
        self.accepted = 0
        self.lock = threading.Lock()
        self._changed = threading.Condition(self.lock)
        # Threads blocked in wait_for_step (under the lock): offer notifies only then,
        # because Condition.notify_all costs ~2 us of Python even with nobody waiting.
        self._waiting = 0

    @property
    def ids(self) -> list[int]:
        return [s.agent_id for s in self.slots]

    def slot(self, agent_id: int) -> NeighbourSlot:
        """The slot of neighbour ``agent_id`` (KeyError if it is not a neighbour)."""
        return self._by_id[agent_id]

    def offer(self, payload: bytes, key_sender: int, received_at: float) -> bool:
        """Decode a state published on ``agent/<key_sender>/state``; True if it was stored."""
        with self.lock:
            slot = self._by_id.get(key_sender)
            if slot is None:
                self.rejected["not_neighbour"] += 1
                return False
            fields = self.decoder.parse_state_v(payload, key_sender)
            if fields is None:
                return False
            seq, stamp, step, x, nu, v = fields
            if seq <= slot.seq:
                self.rejected["duplicate" if seq == slot.seq else "stale_seq"] += 1
                return False
            slot.x[:] = x
            slot.nu[:] = nu
            if v is not None:
                slot.v[:] = v
            slot.v_valid = v is not None
            slot.stamp = stamp
            slot.step = step
            slot.seq = seq
            slot.received_at = received_at
            slot.valid = True
            self.accepted += 1
            if self._waiting:
                self._changed.notify_all()
            return True

    def reset(self, agent_id: int) -> None:
        """Forget neighbour ``agent_id``'s sample (e.g. its liveliness token went away).

        Its next sample is then accepted whatever its seq, so a restarted
        process that counts seq from 0 again is heard.
        """
        with self.lock:
            slot = self._by_id[agent_id]
            slot.stamp = -math.inf
            slot.step = -1
            slot.seq = -1
            slot.received_at = -math.inf
            slot.valid = False

    def _all_at_step(self, k: int) -> bool:
        return all(s.step >= k for s in self.slots)

    def all_at_step(self, k: int) -> bool:
        """Every neighbour's held sample has step >= k (lockstep gather)."""
        with self.lock:
            return self._all_at_step(k)

    def wait_for_step(self, k: int, timeout: float) -> bool:
        """Block until ``all_at_step(k)`` or ``timeout`` seconds passed; returns which."""
        with self._changed:
            self._waiting += 1
            try:
                return self._changed.wait_for(lambda: self._all_at_step(k), timeout)
            finally:
                self._waiting -= 1

    def missing_at_step(self, k: int) -> list[int]:
        """Ids of neighbours whose held step is still below k."""
        with self.lock:
            return [s.agent_id for s in self.slots if s.step < k]

    def max_age(self, now: float) -> float:
        """Largest sample age over the neighbours (inf if any was never filled, 0 if none)."""
        with self.lock:
            return max((s.age(now) for s in self.slots), default=0.0)

    def copy_to(self, dst: Iterable[NeighbourSlot]) -> None:
        """Copy every slot into ``dst`` (same order and dims) as one consistent snapshot."""
        with self.lock:
            for src, out in zip(self.slots, dst, strict=True):
                _copy_neighbour(src, out)

    def snapshot(self) -> list[NeighbourSlot]:
        """A fresh consistent copy of the slots (allocates; use ``copy_to`` in a loop)."""
        out = [NeighbourSlot(s.agent_id, s.weight, self.n, self.m) for s in self.slots]
        self.copy_to(out)
        return out

    def counters(self) -> dict[str, int]:
        """Accepted and per-reason rejected counts, for health messages."""
        with self.lock:
            return {"accepted": self.accepted, **self.rejected}


class LeaderTable:
    """Freshest valid ``LeaderRef`` in a ``LeaderSlot``; rules and lock as ``NeighbourTable``."""

    def __init__(self, n: int, m: int = 1) -> None:
        self.n = n
        self.m = m
        self.decoder = Decoder(n, m)
        self.slot = LeaderSlot(n, m)
        self.rejected: dict[str, int] = self.decoder.rejected
        self.rejected.update(dict.fromkeys(TABLE_REASONS, 0))
        self.accepted = 0
        self.lock = threading.Lock()
        self._changed = threading.Condition(self.lock)
        self._waiting = 0  # as NeighbourTable._waiting

    def offer(self, payload: bytes, received_at: float, key_sender: int = LEADER_ID) -> bool:
        """Decode a reference published on ``leader/ref``; True if it was stored."""
        with self.lock:
            if key_sender != LEADER_ID:
                self.rejected["not_neighbour"] += 1
                return False
            fields = self.decoder.parse_ref(payload, key_sender)
            if fields is None:
                return False
            seq, stamp, step, y = fields
            slot = self.slot
            if seq <= slot.seq:
                self.rejected["duplicate" if seq == slot.seq else "stale_seq"] += 1
                return False
            slot.y[:] = y
            slot.stamp = stamp
            slot.step = step
            slot.seq = seq
            slot.received_at = received_at
            slot.valid = True
            self.accepted += 1
            if self._waiting:
                self._changed.notify_all()
            return True

    def reset(self) -> None:
        """Forget the held reference (the leader restarted)."""
        with self.lock:
            slot = self.slot
            slot.stamp = -math.inf
            slot.step = -1
            slot.seq = -1
            slot.received_at = -math.inf
            slot.valid = False

    def at_step(self, k: int) -> bool:
        with self.lock:
            return self.slot.step >= k

    def wait_for_step(self, k: int, timeout: float) -> bool:
        """Block until the held reference has step >= k or ``timeout`` passed."""
        with self._changed:
            self._waiting += 1
            try:
                return self._changed.wait_for(lambda: self.slot.step >= k, timeout)
            finally:
                self._waiting -= 1

    def age(self, now: float) -> float:
        with self.lock:
            return self.slot.age(now)

    def copy_to(self, dst: LeaderSlot) -> None:
        """Copy the slot into ``dst`` as one consistent snapshot."""
        with self.lock:
            src = self.slot
            dst.y[:] = src.y
            dst.stamp = src.stamp
            dst.step = src.step
            dst.seq = src.seq
            dst.received_at = src.received_at
            dst.valid = src.valid

    def counters(self) -> dict[str, int]:
        with self.lock:
            return {"accepted": self.accepted, **self.rejected}
