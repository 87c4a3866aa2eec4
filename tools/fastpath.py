"""Realtime fast path of the Zenoh processes: inputs polled from ring channels, not callbacks.

Why: a Python subscriber callback runs on one of Zenoh's threads, which has to take
the GIL for every sample; at 1 kHz per key that cost ~65-90 us of CPU per message
and made the control thread wait for the GIL. A ring channel
(``Bus.subscribe_ring``) is filled by Zenoh in Rust without the GIL, and the loop's
own thread drains every ring once per step with ``try_recv``.

``PolledInbox`` has the interface of ``tools.processes.Inbox`` (``put``, ``take``,
``wake``, ``received``, ``dropped``), so the processes' step code is unchanged.
Within one key the order is kept; across keys a step drains key by key (the realtime
step does not depend on the order between keys).

A ring keeps the newest ``capacity`` samples of its key. Legitimate traffic is one
sample per key per period, so a ring only fills under a flood or after a stall of
``capacity`` periods; a drain that finds its ring full counts one ``dropped`` (some
older samples may have been overwritten), so a flood stays visible in the health
messages as ``inbox_dropped``. The work of one step is bounded by capacity x keys.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from typing import Any

import zenoh

from bus import keys
from bus.transport import Bus

RING_CAPACITY = 256  # samples per key: 0.25 s at 1 kHz
_POLL_S = 0.0005  # take(timeout) re-polls this often while nothing has arrived

Item = tuple[str, int, bytes]


class PolledInbox:
    """Raw messages ``(kind, id, payload)`` from per-key Zenoh ring channels, drained by take."""

    def __init__(self, limit: int = 100_000, capacity: int = RING_CAPACITY) -> None:
        self.limit = limit
        self.capacity = capacity
        self.received = 0
        self.dropped = 0
        self._rings: list[tuple[str, int, Any]] = []
        self._pushed: deque[Item] = deque()  # items handed over by put (rare: tests, tools)
        self._lock = threading.Lock()
        self._put_kind = zenoh.SampleKind.PUT

    def add(self, bus: Bus, key: str, kind: str, ident: int) -> None:
        """Subscribe to ``key``; its samples come out of ``take`` as ``(kind, ident, payload)``."""
        subscriber = bus.subscribe_ring(key, self.capacity)
        self._rings.append((kind, ident, subscriber.try_recv))

    def put(self, kind: str, ident: int, payload: bytes) -> None:
        """Hand over one item from any thread (never blocks; beyond ``limit`` it is dropped)."""
        with self._lock:
            if len(self._pushed) >= self.limit:
                self.dropped += 1
                return
            self._pushed.append((kind, ident, payload))

    def wake(self, *_args: object) -> None:
        """Nothing waits on a condition here (``take`` polls); kept for the Inbox interface."""

    def _drain(self, out: list[Item]) -> None:
        put_kind, capacity = self._put_kind, self.capacity
        for kind, ident, try_recv in self._rings:
            count = 0
            while True:
                sample = try_recv()
                if sample is None:
                    break
                count += 1
                if sample.kind == put_kind:
                    out.append((kind, ident, sample.payload.to_bytes()))
            if count >= capacity:
                self.dropped += 1  # the ring was full: older samples may have been overwritten
        if self._pushed:
            with self._lock:
                out.extend(self._pushed)
                self._pushed.clear()
        self.received += len(out)

    def take(self, timeout: float = 0.0) -> list[Item]:
        """Everything pending, polling up to ``timeout`` s for the first item."""
        out: list[Item] = []
        self._drain(out)
        if out or timeout <= 0.0:
            return out
        deadline = time.monotonic() + timeout
        while not out and time.monotonic() < deadline:
            time.sleep(_POLL_S)
            self._drain(out)
        return out


def decimation_entries(ns: str, agent_ids: list[int], dt: float, every: int) -> dict[str, object]:
    """Zenoh ingress downsampling of a recorder: about every ``every``-th sample per 1 kHz key.

    The rules (one per exact key, since Zenoh keeps one rate state per rule) cover
    ``ns/agent/<i>/state``, ``ns/plant/<i>/meas``, ``ns/plant/<i>/cmd`` and
    ``ns/leader/ref``; health and liveliness pass untouched. Zenoh drops the rest on
    its receive thread, before any Python runs. A sample is kept when ``(every - 0.5)
    * dt`` has passed since the last kept one, so arrival jitter below dt/2 keeps
    exactly every ``every``-th. ``every <= 1``: no rules.
    """
    if every <= 1:
        return {}
    freq = 1.0 / ((every - 0.5) * dt)
    exprs = [keys.leader_ref(ns)]
    for i in agent_ids:
        exprs += [keys.agent_state(ns, i), keys.plant_meas(ns, i), keys.plant_cmd(ns, i)]
    rules = [{"key_expr": e, "freq": freq} for e in exprs]
    return {"downsampling": [{"messages": ["put"], "flows": ["ingress"], "rules": rules}]}
