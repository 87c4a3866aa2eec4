"""Zenoh transport: the one session config builder, publishers, subscribers, liveliness.

Topology: in peer mode Zenoh (>= 1.9) does not relay between peers, so every
peer must be reachable by every other. Each peer therefore always listens
(loopback on an ephemeral port if no ``listen`` is given) and connects to one
or more entry points; gossip scouting then tells peers about each other and
they mesh. Across machines, give ``listen`` an endpoint on the radio interface.
Multicast scouting is off by default so nothing depends on multicast.

Threading contract: subscriber callbacks run on Zenoh's threads, concurrently
with the control loop and possibly with each other. Every callback is wrapped:
an exception is caught and counted on the ``Subscription`` (``errors``,
``last_error``), never propagated into Zenoh. Callbacks must be short and must
not block (no lockstep waits in a callback). The neighbour/leader tables
(``bus.neighbours``) take their own lock; see there for how readers read.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable, Iterable
from typing import Any

import zenoh

from bus import keys
from bus.messages import KIND_HEALTH, ROLES
from bus.neighbours import LeaderTable, NeighbourTable

log = logging.getLogger(__name__)

MODES = ("peer", "client", "router")
PEER_DEFAULT_LISTEN = "tcp/127.0.0.1:0"

Callback = Callable[[str, bytes], None]
Clock = Callable[[], float]

_log_init_lock = threading.Lock()
_log_initialised = False


def _init_zenoh_log() -> None:
    # Zenoh's Rust logger: errors only unless RUST_LOG says otherwise; once per process.
    global _log_initialised
    with _log_init_lock:
        if not _log_initialised:
            zenoh.init_log_from_env_or("error")
            _log_initialised = True


def make_config(
    mode: str = "peer",
    listen: Iterable[str] = (),
    connect: Iterable[str] = (),
    multicast_scouting: bool = False,
    extra: dict[str, object] | None = None,
) -> zenoh.Config:
    """Build every session's ``zenoh.Config`` (one place for all processes).

    ``extra`` maps json5 key paths (``"transport/link/tls/root_ca_certificate"``)
    to JSON-serialisable values, applied last so they can override anything.
    A peer with no ``listen`` listens on ``tcp/127.0.0.1:0`` (see module doc).
    Raises ``ValueError`` naming the offending key or value.
    """
    if mode not in MODES:
        raise ValueError(f"zenoh mode {mode!r}: must be one of {MODES}")
    listen = [listen] if isinstance(listen, str) else list(listen)
    connect = [connect] if isinstance(connect, str) else list(connect)
    for endpoint in (*listen, *connect):
        if not isinstance(endpoint, str) or "/" not in endpoint:
            raise ValueError(f"zenoh endpoint {endpoint!r}: expected e.g. 'tcp/127.0.0.1:7447'")
    if mode == "peer" and not listen:
        listen = [PEER_DEFAULT_LISTEN]
    entries: list[tuple[str, object]] = [
        ("mode", mode),
        ("listen/endpoints", listen),
        ("connect/endpoints", connect),
        ("scouting/multicast/enabled", bool(multicast_scouting)),
    ]
    entries.extend((extra or {}).items())
    config = zenoh.Config()
    for key, value in entries:
        try:
            config.insert_json5(key, json.dumps(value))
        except (zenoh.ZError, TypeError, ValueError) as exc:
            raise ValueError(f"zenoh config key {key!r} = {value!r}: {exc}") from exc
    return config


class Publisher:
    """A declared Zenoh publisher; ``put`` never raises (failures are counted)."""

    __slots__ = ("key", "latest_value", "sent", "errors", "last_error", "_publisher")

    def __init__(self, publisher: zenoh.Publisher, key: str, latest_value: bool) -> None:
        self._publisher = publisher
        self.key = key
        self.latest_value = latest_value
        self.sent = 0
        self.errors = 0
        self.last_error = ""

    def put(self, payload: bytes) -> bool:
        try:
            self._publisher.put(payload)
        except Exception as exc:  # e.g. session closed during shutdown: count, don't kill the loop
            self.errors += 1
            self.last_error = repr(exc)
            return False
        self.sent += 1
        return True

    def undeclare(self) -> None:
        try:
            self._publisher.undeclare()
        except Exception:  # already undeclared or the session is gone
            pass

    def __enter__(self) -> Publisher:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.undeclare()


class Subscription:
    """A declared subscriber; counts samples delivered and callback exceptions.

    Zenoh may run the callback on several of its threads at once (one per link), so
    the counters are bumped under a lock; read them from any thread.
    """

    __slots__ = ("key", "received", "errors", "last_error", "_subscriber", "_lock")

    def __init__(self, key: str) -> None:
        self.key = key
        self.received = 0
        self.errors = 0
        self.last_error = ""
        self._subscriber: Any = None
        self._lock = threading.Lock()

    def _count(self) -> None:
        with self._lock:
            self.received += 1

    def _failed(self, exc: BaseException) -> None:
        with self._lock:
            self.errors += 1
            self.last_error = repr(exc)
            errors = self.errors
        if errors == 1 or errors % 1000 == 0:
            log.warning("subscriber %s: callback raised (%d): %r", self.key, errors, exc)

    def undeclare(self) -> None:
        try:
            self._subscriber.undeclare()
        except Exception:  # already undeclared or the session is gone
            pass

    def __enter__(self) -> Subscription:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.undeclare()


class LivelinessWatcher:
    """Which processes (``(role, id)``) hold a liveliness token, kept current by Zenoh.

    ``on_change(role, id, alive)`` is called on Zenoh's thread for each change
    (exceptions counted in ``errors``), e.g. to ``NeighbourTable.reset`` a
    neighbour that went away.
    """

    def __init__(self, ns: str, on_change: Callable[[str, int, bool], None] | None = None) -> None:
        self.ns = ns
        self._alive: set[tuple[str, int]] = set()
        self._changed = threading.Condition()
        self._on_change = on_change
        self.errors = 0
        self.ignored = 0  # tokens under ns/alive/** that do not parse
        self._subscriber: Any = None

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            parsed = keys.parse_liveliness(str(sample.key_expr), self.ns)
            if parsed is None:
                with self._changed:
                    self.ignored += 1
                return
            alive = sample.kind == zenoh.SampleKind.PUT
            with self._changed:
                if alive:
                    self._alive.add(parsed)
                else:
                    self._alive.discard(parsed)
                self._changed.notify_all()
            if self._on_change is not None:
                self._on_change(parsed[0], parsed[1], alive)
        except Exception as exc:  # never into Zenoh's thread
            with self._changed:
                self.errors += 1
            log.warning("liveliness watcher: %r", exc)

    def alive(self) -> set[tuple[str, int]]:
        with self._changed:
            return set(self._alive)

    def is_alive(self, role: str, process_id: int) -> bool:
        with self._changed:
            return (role, process_id) in self._alive

    def wait_until(self, predicate: Callable[[set[tuple[str, int]]], bool], timeout: float) -> bool:
        """Block until ``predicate(alive set)`` holds or ``timeout`` seconds passed."""
        with self._changed:
            return self._changed.wait_for(lambda: predicate(self._alive), timeout)

    def wait_alive(self, role: str, process_id: int, timeout: float) -> bool:
        return self.wait_until(lambda alive: (role, process_id) in alive, timeout)

    def wait_gone(self, role: str, process_id: int, timeout: float) -> bool:
        return self.wait_until(lambda alive: (role, process_id) not in alive, timeout)

    def undeclare(self) -> None:
        try:
            self._subscriber.undeclare()
        except Exception:  # already undeclared or the session is gone
            pass

    def __enter__(self) -> LivelinessWatcher:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.undeclare()


def _default_priority(key: str) -> zenoh.Priority:
    parsed = keys.parse(key)
    if parsed is None:
        return zenoh.Priority.DATA
    # Everything in the control path (state, ref, meas, cmd) outranks telemetry.
    return zenoh.Priority.DATA_LOW if parsed[0] == KIND_HEALTH else zenoh.Priority.REAL_TIME


class Bus:
    """One Zenoh session of one process (context manager) with the swarm's conventions.

    ``with Bus(make_config(connect=[...])) as bus:`` opens the session; leaving
    the block undeclares everything and closes it.
    """

    def __init__(self, config: zenoh.Config | None = None, ns: str = keys.DEFAULT_NS) -> None:
        self.ns = keys.validate_ns(ns)
        self._config = config if config is not None else make_config()
        self._session: zenoh.Session | None = None
        self._declared: list[Any] = []  # closed in reverse order on close()

    # -- lifecycle -------------------------------------------------------------

    def open(self) -> Bus:
        if self._session is None:
            _init_zenoh_log()
            self._session = zenoh.open(self._config)
        return self

    def close(self) -> None:
        while self._declared:
            entity = self._declared.pop()
            try:
                entity.undeclare()
            except Exception:  # closing anyway
                pass
        if self._session is not None:
            session, self._session = self._session, None
            session.close()

    def __enter__(self) -> Bus:
        return self.open()

    def __exit__(self, *_exc: object) -> None:
        self.close()

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise RuntimeError("Bus is not open (use `with Bus(...) as bus:` or bus.open())")
        return self._session

    def zid(self) -> str:
        return str(self.session.zid())

    def peers(self) -> list[str]:
        """Zenoh ids of the peers this session is connected to directly."""
        return [str(z) for z in self.session.info.peers_zid()]

    # -- publish ---------------------------------------------------------------

    def publisher(
        self, key: str, latest_value: bool = True, priority: zenoh.Priority | None = None
    ) -> Publisher:
        """Declare a publisher on ``key``.

        ``latest_value=True`` (1 kHz states, refs, meas, cmds, health): drop
        rather than queue under congestion and send without batching, since a
        newer sample supersedes an old one. ``False``: block and batch, for
        data where every sample counts. Priority defaults from the key: the
        control path REAL_TIME, health DATA_LOW, anything else DATA.
        """
        if latest_value:
            congestion, express = zenoh.CongestionControl.DROP, True
        else:
            congestion, express = zenoh.CongestionControl.BLOCK, False
        publisher = self.session.declare_publisher(
            key,
            congestion_control=congestion,
            priority=priority if priority is not None else _default_priority(key),
            express=express,
        )
        wrapped = Publisher(publisher, key, latest_value)
        self._declared.append(wrapped)
        return wrapped

    # -- subscribe -------------------------------------------------------------

    def subscribe(self, key_or_pattern: str, callback: Callback) -> Subscription:
        """Call ``callback(key, payload)`` on Zenoh's thread for each PUT on the pattern."""
        subscription = Subscription(key_or_pattern)
        put = zenoh.SampleKind.PUT

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                if sample.kind != put:
                    return
                subscription._count()
                callback(str(sample.key_expr), sample.payload.to_bytes())
            except Exception as exc:  # never into Zenoh's thread
                subscription._failed(exc)

        subscription._subscriber = self.session.declare_subscriber(key_or_pattern, on_sample)
        self._declared.append(subscription)
        return subscription

    def subscribe_ring(self, key: str, capacity: int) -> zenoh.Subscriber:
        """Samples on ``key`` into a Zenoh ring channel, read with ``try_recv()`` (None if empty).

        Zenoh fills the ring in Rust without taking the GIL (a Python callback
        takes it for every sample); when full, the oldest sample is dropped.
        For realtime loops that drain their inputs once per step.
        """
        if capacity < 1:
            raise ValueError(f"ring capacity must be >= 1, got {capacity}")
        subscriber = self.session.declare_subscriber(key, zenoh.handlers.RingChannel(capacity))
        self._declared.append(subscriber)
        return subscriber

    def _subscribe_payload(self, key: str, on_payload: Callable[[bytes], object]) -> Subscription:
        # Exact-key fast path: the id is known, so skip building the key string.
        subscription = Subscription(key)
        put = zenoh.SampleKind.PUT

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                if sample.kind != put:
                    return
                subscription._count()
                on_payload(sample.payload.to_bytes())
            except Exception as exc:  # never into Zenoh's thread
                subscription._failed(exc)

        subscription._subscriber = self.session.declare_subscriber(key, on_sample)
        self._declared.append(subscription)
        return subscription

    def feed_neighbours(
        self, table: NeighbourTable, clock: Clock = time.monotonic
    ) -> list[Subscription]:
        """Subscribe to each neighbour's state key and offer samples to ``table``.

        ``clock`` gives the swarm time stamped as ``received_at``.
        """
        subscriptions = []
        offer = table.offer
        for agent_id in table.ids:

            def on_payload(payload: bytes, agent_id: int = agent_id) -> None:
                offer(payload, agent_id, clock())

            key = keys.agent_state(self.ns, agent_id)
            subscriptions.append(self._subscribe_payload(key, on_payload))
        return subscriptions

    def feed_leader(self, table: LeaderTable, clock: Clock = time.monotonic) -> Subscription:
        """Subscribe to the leader reference and offer samples to ``table``."""
        offer = table.offer
        return self._subscribe_payload(
            keys.leader_ref(self.ns), lambda payload: offer(payload, clock())
        )

    # -- liveliness ------------------------------------------------------------

    def declare_liveliness(self, role: str, process_id: int) -> zenoh.LivelinessToken:
        """Declare this process's token ``ns/alive/<role>/<id>`` (gone when the session closes)."""
        if role not in ROLES:
            raise ValueError(f"role {role!r}: must be one of {ROLES}")
        token = self.session.liveliness().declare_token(keys.liveliness(self.ns, role, process_id))
        self._declared.append(token)
        return token

    def watch_liveliness(
        self, on_change: Callable[[str, int, bool], None] | None = None
    ) -> LivelinessWatcher:
        """Track every token under ``ns/alive/**``, including those already declared."""
        watcher = LivelinessWatcher(self.ns, on_change)
        watcher._subscriber = self.session.liveliness().declare_subscriber(
            keys.all_liveliness(self.ns), watcher._on_sample, history=True
        )
        self._declared.append(watcher)
        return watcher

    def alive(self, timeout: float = 1.0) -> set[tuple[str, int]]:
        """Query which ``(role, id)`` tokens are alive now (waits up to ``timeout`` s)."""
        found: set[tuple[str, int]] = set()
        replies = self.session.liveliness().get(keys.all_liveliness(self.ns), timeout=timeout)
        for reply in replies:
            sample = reply.ok
            if sample is None:
                continue
            parsed = keys.parse_liveliness(str(sample.key_expr), self.ns)
            if parsed is not None:
                found.add(parsed)
        return found
