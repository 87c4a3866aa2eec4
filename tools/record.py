"""``swarm record SCENARIO --out DIR``: record every bus message of a swarm to DIR/run.mcap.

The recording is MCAP with one channel per key expression (``ns/agent/3/state``,
``ns/plant/3/meas``, ``ns/leader/ref``, ...), JSON messages and a JSON Schema per
channel, so Foxglove Studio and PlotJuggler open it as it is. ``log_time`` is
the receive time (wall clock, ns since the epoch), ``publish_time`` the
message's stamp (swarm time, ns). Payloads that fail the strict decoder are
counted and kept on ``ns/_rejected`` (raw bytes in base64 and the reason);
liveliness changes go to ``ns/_liveliness``.

``read_recording`` turns a recording back into a ``sitl.simulator.Trace`` (the
plant's true states are the ground truth), so ``swarm report`` can recompute
the run's metrics from it.
"""

from __future__ import annotations

import argparse
import base64
import json
import logging
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
import zenoh

from bus import keys
from bus.codec import REASONS, Decoder
from bus.messages import KIND_CMD, KIND_HEALTH, KIND_MEAS, KIND_REF, KIND_STATE
from bus.transport import Bus, LivelinessWatcher, make_config
from sitl.scenario import Scenario
from sitl.simulator import Trace

from .common import add_scenario_args, load_scenario, out_dir, write_json
from .fastpath import decimation_entries

log = logging.getLogger("swarm.record")

RECORDING_NAME = "run.mcap"
REJECTED_TOPIC = "_rejected"
LIVELINESS_TOPIC = "_liveliness"
METADATA_NAME = "swarm.recording"
COUNTERS_NAME = "swarm.recorder.counters"

_STOP = object()
POLL_S = 0.002  # the writer drains the ring at least this often when there is nothing to do
RING_CAPACITY = 1 << 17  # samples: ~10 s of a 4-agent lockstep swarm's traffic


# -- JSON Schemas -----------------------------------------------------------------------


def _vector(length: int, what: str) -> dict[str, Any]:
    return {
        "type": "array",
        "items": {"type": "number"},
        "minItems": length,
        "maxItems": length,
        "description": what,
    }


def _message_schema(title: str, description: str, payload: dict[str, Any]) -> dict[str, Any]:
    props: dict[str, Any] = {
        "sender": {"type": "integer", "description": "agent id (0: the leader)"},
        "seq": {"type": "integer", "description": "sender's sequence number"},
        "stamp": {"type": "number", "description": "sample time, swarm time base (s)"},
        "step": {"type": "integer", "description": "sender's step counter k"},
    }
    props.update(payload)
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "description": description,
        "type": "object",
        "properties": props,
        "required": list(props),
        "additionalProperties": False,
    }


def message_schemas(n: int, m: int) -> dict[str, tuple[str, dict[str, Any]]]:
    """Schema name and JSON Schema of each message kind, for dims (n, m)."""
    x = _vector(m * n, f"state, axis-major: x[a*{n}+k] is derivative k of axis a")
    return {
        KIND_STATE: (
            "swarm.AgentState",
            _message_schema(
                "AgentState",
                "an agent's published state estimate",
                {"x": x, "nu": _vector(m, "f_i + g_i u_i(prev) + d_hat_i per axis")},
            ),
        ),
        KIND_REF: (
            "swarm.LeaderRef",
            _message_schema(
                "LeaderRef",
                "the virtual leader's reference",
                {"y": _vector(m * (n + 1), f"y[a*{n + 1}+k] is d^k y0/dt^k of axis a")},
            ),
        ),
        KIND_MEAS: (
            "swarm.PlantMeas",
            _message_schema("PlantMeas", "the plant's true state of one agent", {"x": x}),
        ),
        KIND_CMD: (
            "swarm.PlantCmd",
            _message_schema(
                "PlantCmd", "an agent's control input", {"u": _vector(m, "input per axis")}
            ),
        ),
        KIND_HEALTH: (
            "swarm.Health",
            _message_schema(
                "Health",
                "a process's periodic counters",
                {
                    "role": {"type": "string"},
                    "counters": {"type": "object", "additionalProperties": {"type": "number"}},
                },
            ),
        ),
    }


REJECTED_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "Rejected",
    "description": "a payload the strict decoder rejected",
    "type": "object",
    "properties": {
        "key": {"type": "string", "description": "key expression it arrived on"},
        "reason": {"type": "string", "enum": list(REASONS)},
        "size": {"type": "integer", "description": "payload bytes"},
        "payload_base64": {"type": "string", "contentEncoding": "base64"},
    },
    "required": ["key", "reason", "size", "payload_base64"],
}

LIVELINESS_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "Liveliness",
    "description": "a process's liveliness token appeared (alive) or went away",
    "type": "object",
    "properties": {
        "role": {"type": "string"},
        "id": {"type": "integer"},
        "alive": {"type": "boolean"},
    },
    "required": ["role", "id", "alive"],
}


def best_compression() -> Any:
    """zstd, else lz4, else none: whatever the installed mcap package can write."""
    from mcap import writer as mcap_writer

    kinds = mcap_writer.CompressionType
    if getattr(mcap_writer, "zstandard", None) is not None:
        return kinds.ZSTD
    if getattr(mcap_writer, "lz4", None) is not None:
        return kinds.LZ4
    return kinds.NONE


# -- the recorder ------------------------------------------------------------------------


class Recorder:
    """Records every message under ``ns/**`` on ``bus`` to the MCAP file ``path``.

    Zenoh puts every sample into one ring channel (filled in Rust: no Python, no GIL on
    Zenoh's threads); one writer thread drains it, decodes (strict ``Decoder``), converts
    to JSON and writes chunked, compressed MCAP. ``offer(key, payload)`` queues one
    payload from any thread: with ``bus=None`` nothing is subscribed and an in-process
    runtime feeds the recorder that way. Use as a context manager or call ``close()``
    (thread-safe, idempotent), which drains the ring and the queue and writes the summary.

    Why a ring and not a callback (issue 14): a Python callback takes the GIL on Zenoh's
    receive thread for every sample, against the writer thread, so the recorder forced
    short GIL switch intervals and still cost ~1 ms of CPU per lockstep step. The ring's
    order is the arrival order (one channel for every key); ``log_time`` is the time the
    writer took the sample from the ring, within ``POLL_S`` plus its backlog of arrival.
    A ring keeps the newest ``ring_capacity`` samples: a drain that finds it full counts
    ``overflow`` (older samples may have been overwritten).
    """

    def __init__(
        self,
        bus: Bus | None,
        path: Path,
        ns: str = keys.DEFAULT_NS,
        n: int = 1,
        m: int = 1,
        *,
        metadata: dict[str, Any] | None = None,
        record_liveliness: bool = True,
        max_backlog: int = 1_000_000,
        chunk_size: int = 1 << 20,
        ring_capacity: int = RING_CAPACITY,
        clock_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        from mcap.writer import Writer

        self.ns = keys.validate_ns(ns)
        self.path = Path(path)
        self.n, self.m = n, m
        self.decoder = Decoder(n, m)  # used by the writer thread only
        self.max_backlog = max_backlog
        self._clock_ns = clock_ns
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._close_lock = threading.Lock()
        self._closing = False
        self._closed = False
        # offer() and offer_liveliness() may run on any thread: their counters under a lock.
        self._offer_lock = threading.Lock()
        self._ring: Any = None  # Zenoh ring channel on ns/** (None without a bus)
        self.ring_capacity = ring_capacity
        self._ring_stop = threading.Event()
        self.received = 0
        self.overflow = 0  # dropped because the writer fell max_backlog behind
        self.late = 0  # arrived while closing
        self.written = 0
        self.rejected_written = 0
        self.write_errors = 0
        self.last_error = ""
        self.by_kind: dict[str, int] = dict.fromkeys(message_schemas(1, 1), 0)
        self._seen_rejected = dict(self.decoder.rejected)

        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file: IO[bytes] = open(self.path, "wb")  # closed in close()
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=best_compression())
        self._writer.start(profile="", library="swarm-runtime record")
        meta = {
            "ns": self.ns,
            "n": n,
            "m": m,
            "log_time": "wall clock ns (time.time_ns)",
            "publish_time": "message stamp, swarm time ns",
            "monotonic_minus_wall_ns": time.monotonic_ns() - time.time_ns(),
        }
        meta.update(metadata or {})
        self._writer.add_metadata(METADATA_NAME, {k: _meta_str(v) for k, v in meta.items()})
        self._parsers = {
            KIND_REF: (self.decoder.parse_ref, _VECTOR_JSON % "y"),
            KIND_MEAS: (self.decoder.parse_meas, _VECTOR_JSON % "x"),
            KIND_CMD: (self.decoder.parse_cmd, _VECTOR_JSON % "u"),
        }
        self._schemas = message_schemas(n, m)
        self._schema_ids: dict[str, int] = {}
        self._channels: dict[str, tuple[int, str | None, int]] = {}  # key -> (channel, kind, id)

        self.subscription: Any = None
        self.liveliness: LivelinessWatcher | None = None
        if bus is not None:
            self.subscription = self._ring = bus.subscribe_ring(
                keys.everything(self.ns), ring_capacity
            )
            if record_liveliness:
                self.liveliness = bus.watch_liveliness(self.offer_liveliness)
        self._thread = threading.Thread(target=self._write_loop, name="swarm-recorder", daemon=True)
        self._thread.start()

    # -- any thread: queue only ---------------------------------------------------------

    def offer(self, key: str, payload: bytes) -> None:
        """Queue one payload (from any thread; never blocks, never raises)."""
        with self._offer_lock:
            if self._closing:
                self.late += 1
                return
            if self._queue.qsize() >= self.max_backlog:
                self.overflow += 1
                return
            self.received += 1
        self._queue.put((key, payload, self._clock_ns()))

    def offer_liveliness(self, role: str, process_id: int, alive: bool) -> None:
        """A liveliness change (called on Zenoh's thread): queued for the writer."""
        if not self._closing:
            self._queue.put((None, (role, process_id, alive), self._clock_ns()))

    # -- writer thread ----------------------------------------------------------------------

    def _drain_ring(self) -> int:
        """Write everything in the ring now; returns how many samples it held."""
        ring = self._ring
        if ring is None:
            return 0
        try_recv, put = ring.try_recv, zenoh.SampleKind.PUT
        count = 0
        while True:
            try:
                sample = try_recv()
            except Exception:  # the session closed under us: nothing more will come
                break
            if sample is None:
                break
            count += 1
            if sample.kind != put:
                continue
            self._write_one(str(sample.key_expr), sample.payload.to_bytes(), self._clock_ns())
        if count:
            with self._offer_lock:
                self.received += count
                if count >= self.ring_capacity:
                    self.overflow += 1  # the ring was full: older samples may be lost
        return count

    def _write_loop(self) -> None:
        get = self._queue.get
        while True:
            self._drain_ring()
            try:
                item = get(timeout=POLL_S) if self._ring is not None else get()
            except queue.Empty:
                continue
            if item is _STOP:
                self._drain_ring()
                return
            self._write_one(*item)

    def _write_one(self, key: str | None, payload: Any, log_ns: int) -> None:
        try:
            self._write(key, payload, log_ns)
        except Exception as exc:  # a bad write must not stop the recording
            self.write_errors += 1
            self.last_error = repr(exc)
            if self.write_errors == 1:
                log.warning("recorder: write failed: %r", exc)

    def _schema_id(self, name: str, schema: dict[str, Any]) -> int:
        sid = self._schema_ids.get(name)
        if sid is None:
            sid = self._writer.register_schema(name, "jsonschema", json.dumps(schema).encode())
            self._schema_ids[name] = sid
        return sid

    def _channel(self, key: str) -> tuple[int, str | None, int]:
        ch = self._channels.get(key)
        if ch is None:
            parsed = keys.parse(key, self.ns)
            if key == f"{self.ns}/{REJECTED_TOPIC}":
                sid, kind, ident = self._schema_id("swarm.Rejected", REJECTED_SCHEMA), None, -1
            elif key == f"{self.ns}/{LIVELINESS_TOPIC}":
                sid, kind, ident = self._schema_id("swarm.Liveliness", LIVELINESS_SCHEMA), None, -1
            elif parsed is not None:
                kind, ident = parsed
                sid = self._schema_id(*self._schemas[kind])
            else:
                return -1, None, -1  # not a message key: never gets a channel of its own
            cid = self._writer.register_channel(key, "json", sid)
            ch = self._channels[key] = (cid, kind, ident)
        return ch

    def _write(self, key: str | None, payload: Any, log_ns: int) -> None:
        if key is None:
            role, ident, alive = payload
            cid = self._channel(f"{self.ns}/{LIVELINESS_TOPIC}")[0]
            body = {"role": role, "id": ident, "alive": alive}
            self._writer.add_message(cid, log_ns, _json(body), log_ns)
            return
        cid, kind, ident = self._channel(key)
        decoded = self._decode(kind, ident, payload) if kind is not None else None
        if decoded is None:
            self._reject(key, payload, log_ns, "key" if kind is None else None)
            return
        seq, stamp, data = decoded
        self._writer.add_message(cid, log_ns, data, max(int(stamp * 1e9), 0), seq & _U32)
        self.written += 1
        self.by_kind[kind] += 1

    def _decode(self, kind: str, ident: int, payload: bytes) -> tuple[int, float, bytes] | None:
        """``(seq, stamp, JSON bytes)`` of a valid payload, else None (the decoder counts why)."""
        d = self.decoder
        if kind == KIND_HEALTH:
            h = d.decode_health(payload, ident)
            if h is None:
                return None
            body = {
                "sender": ident,
                "seq": h.seq,
                "stamp": h.stamp,
                "step": h.step,
                "role": h.role,
                "counters": h.counters,
            }
            return h.seq, h.stamp, _json(body)
        if kind == KIND_STATE:
            f = d.parse_state(payload, ident)
            if f is None:
                return None
            # Finite floats (the decoder checked) print as valid JSON with repr, faster
            # than json.dumps on this 10 kHz path.
            text = _STATE_JSON % (
                ident,
                f[0],
                f[1],
                f[2],
                ",".join(map(repr, f[3])),
                ",".join(map(repr, f[4])),
            )
            return f[0], f[1], text.encode()
        parse, template = self._parsers[kind]
        f = parse(payload, ident)
        if f is None:
            return None
        text = template % (ident, f[0], f[1], f[2], ",".join(map(repr, f[3])))
        return f[0], f[1], text.encode()

    def _reject(self, key: str, payload: bytes, log_ns: int, reason: str | None) -> None:
        if reason is None:  # the decoder counted it: find which counter moved
            now = self.decoder.rejected
            reason = next((r for r in REASONS if now[r] != self._seen_rejected[r]), "malformed")
            self._seen_rejected = dict(now)
        else:
            self.decoder.rejected[reason] += 1
            self._seen_rejected[reason] += 1
        cid = self._channel(f"{self.ns}/{REJECTED_TOPIC}")[0]
        body = {
            "key": key,
            "reason": reason,
            "size": len(payload),
            "payload_base64": base64.b64encode(payload[:65536]).decode(),
        }
        self._writer.add_message(cid, log_ns, _json(body), log_ns)
        self.rejected_written += 1

    # -- lifecycle -----------------------------------------------------------------------

    @property
    def backlog(self) -> int:
        return self._queue.qsize()

    @property
    def rejected(self) -> dict[str, int]:
        return dict(self.decoder.rejected)

    def counters(self) -> dict[str, Any]:
        return {
            "received": self.received,
            "written": self.written,
            "rejected": self.decoder.total_rejected(),
            "rejected_by_reason": self.rejected,
            "overflow": self.overflow,
            "late": self.late,
            "write_errors": self.write_errors,
            "last_error": self.last_error,
            "by_kind": dict(self.by_kind),
            "channels": sorted(self._channels),
            "backlog": self.backlog,
        }

    def wait_written(self, count: int, timeout: float) -> bool:
        """Block until ``count`` messages (valid + rejected) were written or ``timeout`` s."""
        deadline = time.monotonic() + timeout
        while self.written + self.rejected_written < count:
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.01)
        return True

    def close(self) -> dict[str, Any]:
        """Stop, drain the queue, write the summary and close the file; returns the counters."""
        with self._close_lock:
            if self._closed:
                return self.counters()
            with self._offer_lock:
                self._closing = True
            # The writer drains the ring once more on _STOP, then the subscriptions go.
            self._queue.put(_STOP)
            self._thread.join()
            for entity in (self.subscription, self.liveliness):
                if entity is not None:
                    try:
                        entity.undeclare()
                    except Exception:  # already undeclared or the session is gone
                        pass
            counters = self.counters()
            try:
                self._writer.add_metadata(
                    COUNTERS_NAME, {k: _meta_str(v) for k, v in counters.items()}
                )
                self._writer.finish()
            finally:
                self._file.close()
                self._closed = True
            return counters

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


_U32 = 0xFFFFFFFF
_STATE_JSON = '{"sender":%d,"seq":%d,"stamp":%r,"step":%d,"x":[%s],"nu":[%s]}'
_VECTOR_JSON = '{"sender":%%d,"seq":%%d,"stamp":%%r,"step":%%d,"%s":[%%s]}'
_dumps = json.JSONEncoder(separators=(",", ":"), allow_nan=False).encode


def _json(body: dict[str, Any]) -> bytes:
    return _dumps(body).encode()


def _meta_str(v: Any) -> str:
    return v if isinstance(v, str) else json.dumps(v)


# -- reading a recording back ----------------------------------------------------------------


@dataclass
class Recording:
    """A recording turned back into arrays: the ``Trace`` plus what a Trace has no room for."""

    trace: Trace
    nu: np.ndarray  # (T, N, m) nu_i each agent published, aligned like x_hat
    align: str  # "step" (lockstep) or "stamp" (realtime)
    ns: str
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)  # messages per kind, rejected, ...
    missing: dict[str, int] = field(default_factory=dict)  # trace rows without a sample


def iter_recording(path: str | Path) -> Iterator[tuple[str, int, dict[str, Any]]]:
    """``(topic, log_time, decoded JSON)`` of every message, in file order.

    A recording whose writer was killed has no summary: it is streamed up to
    the first damaged record.
    """
    from mcap.reader import NonSeekingReader, make_reader

    done = 0  # messages yielded before a failure, not to be yielded twice
    with open(path, "rb") as f:
        try:
            reader = make_reader(f)
            if reader.get_summary() is None:
                raise ValueError("no summary")
            for _schema, channel, message in reader.iter_messages(log_time_order=False):
                done += 1
                yield channel.topic, message.log_time, json.loads(message.data)
            return
        except Exception as exc:  # truncated file: fall back to streaming it
            log.warning("%s: %r; reading it as a stream", path, exc)
        f.seek(0)
        try:
            stream = NonSeekingReader(f).iter_messages(log_time_order=False)
            for k, (_schema, channel, message) in enumerate(stream):
                if k >= done:
                    yield channel.topic, message.log_time, json.loads(message.data)
        except Exception as exc:
            log.warning("%s: stopped at a damaged record: %r", path, exc)


def recording_metadata(path: str | Path) -> dict[str, dict[str, str]]:
    from mcap.reader import make_reader

    out: dict[str, dict[str, str]] = {}
    try:
        with open(path, "rb") as f:
            for record in make_reader(f).iter_metadata():
                out[record.name] = dict(record.metadata)
    except Exception as exc:  # no summary (truncated): the metadata is optional
        log.warning("%s: no metadata: %r", path, exc)
    return out


def load_recording(
    path: str | Path, scenario: Scenario, align: str = "auto", ns: str | None = None
) -> Recording:
    """Rebuild the run from a recording (see ``read_recording``) with extras and counts."""
    if align not in ("auto", "step", "stamp"):
        raise ValueError(f"align must be auto, step or stamp, got {align!r}")
    meta = recording_metadata(path)
    ns = ns or meta.get(METADATA_NAME, {}).get("ns")
    ids, n, m = scenario.agent_ids, scenario.n, scenario.m
    index = {aid: q for q, aid in enumerate(ids)}
    # Per source: lists of (step, stamp, vector); meas/state/cmd per agent.
    meas: dict[int, list[tuple[int, float, list[float]]]] = {i: [] for i in ids}
    state: dict[int, list[tuple[int, float, list[float], list[float]]]] = {i: [] for i in ids}
    cmd: dict[int, list[tuple[int, float, list[float]]]] = {i: [] for i in ids}
    ref: list[tuple[int, float, list[float]]] = []
    counts = dict.fromkeys(("meas", "state", "cmd", "ref", "health", "rejected", "other"), 0)
    for topic, _log_time, body in iter_recording(path):
        parsed = keys.parse(topic, ns)
        if parsed is None:
            counts["rejected" if topic.endswith("/" + REJECTED_TOPIC) else "other"] += 1
            continue
        kind, ident = parsed
        counts[kind] += 1
        if kind == KIND_REF:
            ref.append((body["step"], body["stamp"], body["y"]))
        elif ident not in index:
            counts["other"] += 1
        elif kind == KIND_MEAS:
            meas[ident].append((body["step"], body["stamp"], body["x"]))
        elif kind == KIND_STATE:
            state[ident].append((body["step"], body["stamp"], body["x"], body["nu"]))
        elif kind == KIND_CMD:
            cmd[ident].append((body["step"], body["stamp"], body["u"]))

    # The plant's sample times are the trace's rows.
    stamp_of: dict[int, float] = {}
    for i in ids:
        for step, stamp, _x in meas[i]:
            stamp_of.setdefault(step, stamp)
    steps = sorted(stamp_of)
    if not steps:
        raise ValueError(f"{path}: no plant measurements (ns/plant/<id>/meas) for agents {ids}")
    row = {step: r for r, step in enumerate(steps)}
    t = np.array([stamp_of[s] for s in steps])
    T, N = len(steps), len(ids)
    x = np.full((T, N, m * n), np.nan)
    for i in ids:
        for step, _stamp, v in meas[i]:
            x[row[step], index[i]] = v

    if align == "auto":
        samples = [*(s for i in ids for s in state[i]), *(c for i in ids for c in cmd[i]), *ref]
        align = "step" if _lockstep(stamp_of, samples) else "stamp"
    x_hat = np.full((T, N, m * n), np.nan)
    nu = np.full((T, N, m), np.nan)
    u = np.full((T, N, m), np.nan)
    y0 = np.full((T, m * (n + 1)), np.nan)
    for i in ids:
        q = index[i]
        _fill(x_hat[:, q], [(s[0], s[1], s[2]) for s in state[i]], row, t, align)
        _fill(nu[:, q], [(s[0], s[1], s[3]) for s in state[i]], row, t, align)
        _fill(u[:, q], cmd[i], row, t, align)
    _fill(y0, ref, row, t, align)
    missing = {
        "x": int(np.isnan(x[:, :, 0]).sum()),
        "x_hat": int(np.isnan(x_hat[:, :, 0]).sum()),
        "u": int(np.isnan(u[:, :, 0]).sum()),
        "y0": int(np.isnan(y0[:, 0]).sum()),
    }
    # The plant holds zero input until a command arrives (and after the last one in
    # lockstep, as the in-process trace does): a missing command is u = 0.
    u = np.nan_to_num(u, nan=0.0)
    nan = np.full((T, N, m), np.nan)
    trace = Trace(
        ids=list(ids),
        t=t,
        x=x,
        x_hat=x_hat,
        y0=y0,
        u=u,
        d=nan,
        d_hat=nan.copy(),
        n=n,
        m=m,
        steps_done=int(steps[-1]),
    )
    return Recording(
        trace=trace, nu=nu, align=align, ns=ns or "", metadata=meta, counts=counts, missing=missing
    )


def read_recording(path: str | Path, scenario: Scenario, align: str = "auto") -> Trace:
    """The run's ``Trace`` from a recording: t, x from the plant's measurements (ground truth),
    y0 from the leader, x_hat from agent states, u from commands; d, d_hat NaN.

    ``align``: ``"step"`` matches samples to the plant's rows by step (lockstep),
    ``"stamp"`` takes the latest sample stamped at or before each plant sample
    time (realtime), ``"auto"`` picks step when every sample's (step, stamp)
    agrees with the plant's.
    """
    return load_recording(path, scenario, align).trace


def _lockstep(stamp_of: dict[int, float], samples: Iterable[tuple[Any, ...]]) -> bool:
    seen = False
    for sample in samples:
        seen = True
        plant_stamp = stamp_of.get(sample[0])
        if plant_stamp is None or abs(plant_stamp - sample[1]) > 1e-9 * max(1.0, abs(plant_stamp)):
            return False
    return seen


def _fill(
    out: np.ndarray, samples: list[tuple[Any, ...]], row: dict[int, int], t: np.ndarray, align: str
) -> None:
    """Write samples ``(step, stamp, vector)`` into ``out`` (T, len) by step or by stamp."""
    if not samples:
        return
    if align == "step":
        for step, _stamp, v in samples:
            r = row.get(step)
            if r is not None:
                out[r] = v
        return
    samples = sorted(samples, key=lambda s: s[1])
    stamps = np.array([s[1] for s in samples])
    values = np.array([s[2] for s in samples], dtype=float)
    idx = np.searchsorted(stamps, t, side="right") - 1
    ok = idx >= 0
    out[ok] = values[idx[ok]]


# -- the subcommand ----------------------------------------------------------------------------


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "record",
        help="record every bus message of a swarm to DIR/run.mcap",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_scenario_args(p)
    p.add_argument("--out", required=True, help="folder for run.mcap and record.json")
    p.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="EP",
        help="Zenoh endpoint to join, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    p.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="EP",
        help="Zenoh endpoint to listen on (default tcp/127.0.0.1:0)",
    )
    p.add_argument("--ns", default=None, help="key namespace (default: the scenario's, or swarm)")
    p.add_argument(
        "--duration",
        type=float,
        default=None,
        help="stop after S seconds (default: until SIGINT/SIGTERM or the plant leaves)",
    )
    p.add_argument(
        "--linger",
        type=float,
        default=0.5,
        help="seconds to keep recording after the plant's token went away",
    )
    p.add_argument(
        "--decimate",
        type=int,
        default=1,
        metavar="N",
        help="keep about every N-th sample of each per-step key (state, meas, cmd, ref), "
        "dropped inside Zenoh before Python sees it; health and liveliness all kept "
        "(default 1: everything; swarm run uses 10 in realtime)",
    )
    p.add_argument(
        "--secure",
        default=None,
        metavar="DIR",
        help="mutual TLS with the certificates in DIR (`swarm certs DIR`): connect to the hub "
        "(--connect tls/HOST:PORT) as a client with the recorder's certificate, which may "
        "read the whole namespace and publish nothing",
    )
    p.set_defaults(func=run)


def session_config(
    args: argparse.Namespace,
    ns: str,
    agent_ids: list[int],
    extra: dict[str, object],
    role: str = "recorder",
) -> Any:
    """An outside observer's Zenoh config (the recorder's, the viewer's): a peer, or
    (``--secure``) an mTLS client of the hub with that role's read-only certificate."""
    if args.secure is None:
        return make_config(listen=args.listen, connect=args.connect, extra=extra)
    if args.listen:
        # A client that accepted links would be a path around the hub's rules.
        raise ValueError(f"--secure: the {role} connects to the hub only; drop --listen")
    if not args.connect:
        raise ValueError("--secure needs --connect tls/HOST:PORT (the hub)")
    from bus.security import process_name, secure_config_entries

    entries = secure_config_entries(
        Path(args.secure), process_name(role), ns, role, None, agent_ids
    )
    return make_config(mode="client", connect=args.connect, extra={**entries, **extra})


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    sc = load_scenario(args)
    ns = keys.validate_ns(args.ns or sc.bus.get("ns", keys.DEFAULT_NS))
    folder = out_dir(args.out)
    stop = threading.Event()
    why = ["signal"]

    def on_signal(signum: int, _frame: object) -> None:
        why[0] = signal.Signals(signum).name
        stop.set()

    if args.decimate < 1:
        raise ValueError(f"--decimate {args.decimate}: must be an int >= 1")
    meta = {"scenario": sc.name, "scenario_path": sc.path, "overrides": list(args.overrides)}
    # Realtime: the recorder must not compete with the loops for CPU (tools/fastpath.py).
    decimation = decimation_entries(ns, sc.agent_ids, sc.dt, args.decimate)
    meta["decimate"] = args.decimate
    meta["secure"] = args.secure is not None
    try:
        config = session_config(args, ns, list(sc.agent_ids), decimation)
    except FileNotFoundError as exc:  # a certificate: say which, as the other parts do
        print(f"swarm record: error: {exc}", file=sys.stderr)
        return 2
    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with Bus(config, ns=ns) as bus:
            with Recorder(bus, folder / RECORDING_NAME, ns, sc.n, sc.m, metadata=meta) as rec:
                bus.declare_liveliness("recorder", 0)
                print(
                    f"recording {ns}/** to {folder / RECORDING_NAME}", file=sys.stderr, flush=True
                )
                started = time.monotonic()
                plant_seen = False
                assert rec.liveliness is not None
                while not stop.wait(0.05):
                    if args.duration is not None and time.monotonic() - started >= args.duration:
                        why[0] = "duration"
                        break
                    plants = any(role == "plant" for role, _ in rec.liveliness.alive())
                    if plants:
                        plant_seen = True
                    elif plant_seen:
                        why[0] = "plant gone"
                        stop.wait(args.linger)
                        break
                counters = rec.close()
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    summary = {**meta, "ns": ns, "stopped_by": why[0], "recording": RECORDING_NAME, **counters}
    write_json(folder / "record.json", summary)
    print(
        f"recorded {counters['written']} messages on {len(counters['channels'])} channels, "
        f"{counters['rejected']} rejected, {counters['overflow']} dropped "
        f"(stopped by {why[0]}): {folder / RECORDING_NAME}"
    )
    return 0
