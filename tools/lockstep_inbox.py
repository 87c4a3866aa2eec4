"""Lockstep inputs of the Zenoh processes: per-key ring channels, waited on with ``recv``.

Why: with a Python subscriber callback, Zenoh's receive thread takes the GIL for
every sample, runs the callback, and wakes the process's thread through a
``threading.Condition``: two hand-offs with the GIL bouncing between threads. A
Zenoh ring channel is filled in Rust without the GIL, and ``recv()`` blocks in
Rust with the GIL released, so the receive thread wakes the waiting thread
directly. Measured here (2 processes ping-ponging one 120 B message, loaded
2-core box): ~30-45 us of CPU per round trip and process against ~45-65 us with
the callback and Condition, and a shorter round trip.

Every take drains every ring first, so no sample waits in its ring for more
than a step: a late copy is still seen as the previous step's (``resent_ignored``)
rather than fed, as an old replay, through the fault channels, whose random
draws would then differ from the in-process simulator's.

Lockstep always knows which input it waits for (the meas; then the first
neighbour state or ref still missing; the first cmd still missing), so
``take(timeout, wait_on=slot)`` drains every ring without blocking and, if
nothing was there, blocks on that slot's ring and drains that ring. Samples
of the other keys wait in their rings until the next take. Within one key the
order is kept; across keys a take returns them ring by ring (the lockstep steps
only depend on the order within a key).

``recv()`` has no timeout. The bound comes from a watchdog thread (one wake-up
every ``WATCH_S``): once a wait has passed its timeout, it puts an empty
*session-local* sample, tagged with this inbox's random token as attachment, on
the key being waited for; ``wake()`` (a liveliness change) does the same at
once. Such a sample never leaves the process and is not data: ``take`` drops it
(counted in ``wakeups``). An empty payload without the token is passed on like
any other payload, so the decoders reject and count it.

A ring keeps the newest ``capacity`` samples of its key; lockstep traffic is one
or two samples per key and step, so a full ring means a flood: a drain that
finds its ring full counts one ``dropped`` (older samples may be lost; the
stall recovery re-sends what a step still needs).
"""

from __future__ import annotations

import os
import threading
import time
from collections import deque
from typing import Any

import zenoh

from bus.transport import Bus

RING_CAPACITY = 256  # samples per key
WATCH_S = 0.05  # the watchdog's period: a wait ends at most this long after its timeout

Item = tuple[str, int, bytes]


class LockstepInbox:
    """Raw messages ``(kind, id, payload)`` from per-key ring channels, for lockstep waits.

    The interface of ``tools.processes.Inbox`` (``put``, ``take``, ``wake``,
    ``received``, ``dropped``), with ``take`` told which slot to block on.
    """

    def __init__(self, limit: int = 100_000, capacity: int = RING_CAPACITY) -> None:
        self.limit = limit
        self.capacity = capacity
        self.received = 0
        self.dropped = 0
        self.wakeups = 0
        self._rings: list[tuple[str, int, Any, str]] = []  # (kind, ident, subscriber, key)
        self._session: zenoh.Session | None = None  # the watchdog runs while it is open
        self._sessions: list[zenoh.Session] = []  # per slot: a host may feed from several
        self._token = os.urandom(16)
        self._put_kind = zenoh.SampleKind.PUT
        self._local = zenoh.Locality.SESSION_LOCAL
        # (deadline, key, session) while the process's thread blocks in recv; read by other
        # threads.
        self._waiting: tuple[float, str, Any] | None = None
        self._watchdog: threading.Thread | None = None
        self._pushed: deque[Item] = deque()  # items handed over by put (tests, tools)
        self._lock = threading.Lock()
        self._pushed_event = threading.Event()  # what a take with no rings waits on

    def add(self, bus: Bus, key: str, kind: str, ident: int) -> int:
        """Subscribe to ``key``; returns its slot (for ``take(wait_on=...)``)."""
        if self._session is None:
            self._session = bus.session
        subscriber = bus.subscribe_ring(key, self.capacity)
        self._rings.append((kind, ident, subscriber, key))
        self._sessions.append(bus.session)  # a wake must come from the ring's own session
        return len(self._rings) - 1

    def put(self, kind: str, ident: int, payload: bytes) -> None:
        """Hand over one item from any thread (never blocks; beyond ``limit`` it is dropped)."""
        with self._lock:
            if len(self._pushed) >= self.limit:
                self.dropped += 1
                return
            self._pushed.append((kind, ident, payload))
        self._pushed_event.set()
        self.wake()

    def wake(self, *_args: object) -> None:
        """End a blocked ``take`` now (e.g. a liveliness change); a no-op if none is blocked."""
        waiting = self._waiting
        if waiting is not None:
            self._wake_key(waiting[1], waiting[2])

    def _wake_key(self, key: str, session: Any) -> None:
        if session is None:
            return
        try:
            session.put(key, b"", attachment=self._token, allowed_destination=self._local)
        except Exception:  # the session is closing: nothing waits any more
            pass

    def _is_wake(self, sample: Any) -> bool:
        """Whether an empty sample is this inbox's own wake (counted), not data."""
        attachment = sample.attachment
        if attachment is not None and attachment.to_bytes() == self._token:
            self.wakeups += 1
            return True
        return False

    def _keep(self, kind: str, ident: int, sample: Any, out: list[Item]) -> None:
        if sample.kind == self._put_kind:
            payload = sample.payload.to_bytes()
            if payload or not self._is_wake(sample):
                out.append((kind, ident, payload))

    def _drain_ring(self, ring: tuple[str, int, Any, str], out: list[Item], count: int = 0) -> None:
        kind, ident, subscriber, _key = ring
        try_recv, put_kind = subscriber.try_recv, self._put_kind
        while (sample := try_recv()) is not None:
            count += 1
            if sample.kind == put_kind:
                payload = sample.payload.to_bytes()
                if payload or not self._is_wake(sample):
                    out.append((kind, ident, payload))
        if count >= self.capacity:
            self.dropped += 1  # the ring was full: older samples may have been overwritten

    def _drain(self, out: list[Item]) -> None:
        for ring in self._rings:
            self._drain_ring(ring, out)
        self._take_pushed(out)

    def _take_pushed(self, out: list[Item]) -> None:
        if self._pushed:
            with self._lock:
                out.extend(self._pushed)
                self._pushed.clear()
                self._pushed_event.clear()

    def take(self, timeout: float = 0.0, wait_on: int = 0) -> list[Item]:
        """Everything pending; if nothing is, block up to ``timeout`` s on slot ``wait_on``."""
        out: list[Item] = []
        self._drain(out)
        if not out and timeout > 0.0:
            if self._rings:
                self._block(wait_on, timeout, out)
            elif self._pushed_event.wait(timeout):  # nothing subscribed: only put brings items
                self._drain(out)
        self.received += len(out)
        return out

    def _block(self, slot: int, timeout: float, out: list[Item]) -> None:
        ring = self._rings[slot]
        kind, ident, subscriber, key = ring
        if self._watchdog is None:
            self._watchdog = threading.Thread(
                target=self._watch, name="lockstep-watchdog", daemon=True
            )
            self._watchdog.start()
        self._waiting = (time.monotonic() + timeout, key, self._sessions[slot])
        if self._pushed:  # put before _waiting was set: its wake went nowhere
            self._waiting = None
            self._drain(out)
            return
        try:
            sample = subscriber.recv()  # GIL released until a sample (or a wake) arrives
        finally:
            self._waiting = None
        self._keep(kind, ident, sample, out)
        # Only this ring again: the others were empty a moment ago, and the next take
        # drains them before it blocks (one try_recv per ring and take fewer).
        self._drain_ring(ring, out, count=1)  # with the sample recv took
        self._take_pushed(out)

    def _watch(self) -> None:
        session = self._session
        while session is not None and not session.is_closed():
            time.sleep(WATCH_S)
            waiting = self._waiting
            if waiting is not None and time.monotonic() >= waiting[0]:
                self._wake_key(waiting[1], waiting[2])
