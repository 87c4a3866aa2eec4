"""Compact msgpack wire format and a strict, never-raising decoder.

Wire: one msgpack array ``[version, kind, sender, seq, stamp, step, *payload]``
  state:  ``[1, "state",  i, seq, stamp, step, x (m*n), nu (m)]``
  ref:    ``[1, "ref",    0, seq, stamp, step, y (m*(n+1))]``
  meas:   ``[1, "meas",   i, seq, stamp, step, x (m*n)]``
  cmd:    ``[1, "cmd",    i, seq, stamp, step, u (m)]``
  health: ``[1, "health", i, seq, stamp, step, role, {name: number}]``
Vectors are float64; ints are accepted where floats are expected (and stored
as floats), bools never are. The decoder checks everything against the dims
(n, m) it was built with and returns None (counting the reason in
``Decoder.rejected``) for anything that is not exactly a valid message.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from typing import Any

import msgpack

from bus import keys
from bus.messages import (
    KIND_CMD,
    KIND_HEALTH,
    KIND_MEAS,
    KIND_REF,
    KIND_STATE,
    LEADER_ID,
    ROLES,
    SCHEMA_VERSION,
    AgentState,
    Health,
    LeaderRef,
    Message,
    PlantCmd,
    PlantMeas,
)

# Rejection reasons, always present in ``Decoder.rejected`` (zero until seen).
REASONS = (
    "malformed",  # not msgpack, trailing bytes, or not an array
    "version",  # unknown schema version
    "kind",  # kind tag does not match what was asked for / the key
    "type",  # a field of the wrong type (bool is not a number)
    "length",  # wrong field count, wrong vector length, oversized payload
    "non_finite",  # NaN or inf anywhere
    "range",  # negative seq/step/sender, |value| > MAX_ABS, unknown role
    "sender_mismatch",  # sender in the payload differs from the key's id
    "key",  # (generic decode only) key is not a message key
)

MAX_PAYLOAD_BYTES = 65536
MAX_ABS = 1e9  # largest accepted magnitude of any vector element
MAX_STAMP = 1e10  # seconds; admits epoch-based swarm clocks, rejects garbage
MAX_COUNTERS = 256
MAX_COUNTER_NAME = 64

_FLOAT = frozenset((float,))
_NUMERIC = frozenset((float, int))
_hypot = math.hypot
_isfinite = math.isfinite
_unpackb = msgpack.unpackb


def _floats(values: object) -> list[float]:
    # msgpack cannot pack numpy scalars: numpy arrays become lists of Python floats. A
    # list that already holds only floats is packed as it is (packing never mutates it).
    if type(values) is list:
        for value in values:
            if type(value) is not float:
                return list(map(float, values))
        return values
    tolist = getattr(values, "tolist", None)
    return list(map(float, tolist() if tolist is not None else values))


# One reused Packer per thread: ``msgpack.packb`` builds a Packer per call (~0.3 us of a
# ~0.9 us state encode), and a Packer's buffer must not be shared across threads. The
# bytes are those of ``packb`` (same default options), checked in tests/test_codec.py.
_local = threading.local()


def _thread_pack() -> Callable[[object], bytes]:
    pack = _local.pack = msgpack.Packer(autoreset=True).pack
    return pack


def _pack(msg: list) -> bytes:
    try:
        pack = _local.pack
    except AttributeError:
        pack = _thread_pack()
    return pack(msg)


def encode_state(
    sender: int,
    seq: int,
    stamp: float,
    step: int,
    x: list[float],
    nu: list[float],
    v: list[float] | None = None,
) -> bytes:
    """Hot-path encoder of an agent state (no dataclass needed); ``v`` is optional."""
    msg = [SCHEMA_VERSION, KIND_STATE, sender, seq, float(stamp), step, _floats(x), _floats(nu)]
    if v:
        msg.append(_floats(v))
    try:
        return _local.pack(msg)
    except AttributeError:
        return _thread_pack()(msg)


def encode_ref(seq: int, stamp: float, step: int, y: list[float], sender: int = LEADER_ID) -> bytes:
    return _pack([SCHEMA_VERSION, KIND_REF, sender, seq, float(stamp), step, _floats(y)])


def encode_meas(sender: int, seq: int, stamp: float, step: int, x: list[float]) -> bytes:
    return _pack([SCHEMA_VERSION, KIND_MEAS, sender, seq, float(stamp), step, _floats(x)])


def encode_cmd(sender: int, seq: int, stamp: float, step: int, u: list[float]) -> bytes:
    return _pack([SCHEMA_VERSION, KIND_CMD, sender, seq, float(stamp), step, _floats(u)])


def encode_health(
    sender: int,
    seq: int,
    stamp: float,
    role: str,
    counters: dict[str, int | float],
    step: int = 0,
) -> bytes:
    clean = {str(k): (v if type(v) is int else float(v)) for k, v in counters.items()}
    return _pack([SCHEMA_VERSION, KIND_HEALTH, sender, seq, float(stamp), step, role, clean])


def encode(msg: Message) -> bytes:
    """Encode any message dataclass to its wire bytes."""
    kind = type(msg)
    if kind is AgentState:
        return encode_state(msg.sender, msg.seq, msg.stamp, msg.step, msg.x, msg.nu, msg.v)
    if kind is LeaderRef:
        return encode_ref(msg.seq, msg.stamp, msg.step, msg.y, msg.sender)
    if kind is PlantMeas:
        return encode_meas(msg.sender, msg.seq, msg.stamp, msg.step, msg.x)
    if kind is PlantCmd:
        return encode_cmd(msg.sender, msg.seq, msg.stamp, msg.step, msg.u)
    if kind is Health:
        return encode_health(msg.sender, msg.seq, msg.stamp, msg.role, msg.counters, msg.step)
    raise TypeError(f"encode: not a bus message: {kind.__name__}")


class Decoder:
    """Strict decoder for one swarm's dims (n, m). Never raises on any payload.

    ``rejected`` maps reason -> count (all of ``REASONS``), ``decoded`` counts
    valid messages. The ``parse_*`` methods return the validated raw fields as
    a tuple, the ``decode_*`` methods a message dataclass, ``decode_*_into``
    write a preallocated slot; all return None/False on rejection. Counters are
    plain ints: one Decoder per writer thread, or guard it with a lock (the
    ``NeighbourTable`` does).
    """

    __slots__ = ("n", "m", "len_x", "len_y", "len_v", "rejected", "decoded")

    def __init__(self, n: int, m: int = 1) -> None:
        if type(n) is not int or type(m) is not int or n < 1 or m < 1:
            raise ValueError(f"Decoder dims must be ints >= 1, got n={n!r}, m={m!r}")
        self.n = n
        self.m = m
        self.len_x = n * m
        self.len_y = (n + 1) * m
        self.len_v = (n + 2) * m  # an agent's leader estimate y0..y0^(n+1)
        self.rejected: dict[str, int] = dict.fromkeys(REASONS, 0)
        self.decoded = 0

    # -- shared checks -----------------------------------------------------

    def _header(self, payload: bytes, kind: str, n_fields: int, n_max: int = 0) -> list | None:
        """Unpack and check ``[version, kind, sender, seq, stamp, step, ...]``."""
        rejected = self.rejected
        try:
            if len(payload) > MAX_PAYLOAD_BYTES:
                rejected["length"] += 1
                return None
            arr = _unpackb(payload)
        except Exception:  # any unpack failure of untrusted bytes is just "malformed"
            rejected["malformed"] += 1
            return None
        if type(arr) is not list:
            rejected["malformed"] += 1
            return None
        if not arr or type(arr[0]) is not int or arr[0] != SCHEMA_VERSION:
            rejected["version"] += 1
            return None
        if len(arr) < 2 or type(arr[1]) is not str or arr[1] != kind:
            rejected["kind"] += 1
            return None
        if len(arr) != n_fields and not n_fields < len(arr) <= n_max:
            rejected["length"] += 1
            return None
        _, _, sender, seq, stamp, step = arr[:6]
        if type(sender) is not int or type(seq) is not int or type(step) is not int:
            rejected["type"] += 1
            return None
        stamp_type = type(stamp)
        if stamp_type is not float and stamp_type is not int:
            rejected["type"] += 1
            return None
        if stamp_type is float and not _isfinite(stamp):
            rejected["non_finite"] += 1
            return None
        if sender < 0 or seq < 0 or step < 0 or not -MAX_STAMP <= stamp <= MAX_STAMP:
            rejected["range"] += 1
            return None
        return arr

    def _sender_ok(self, sender: int, key_sender: int) -> bool:
        if sender != key_sender:
            self.rejected["sender_mismatch"] += 1
            return False
        return True

    def _vector(self, values: object, length: int) -> list[float] | None:
        """The vector as a list of finite floats with |v| <= MAX_ABS, else None (counted)."""
        rejected = self.rejected
        if type(values) is not list:
            rejected["type"] += 1
            return None
        if len(values) != length:
            rejected["length"] += 1
            return None
        types = set(map(type, values))
        if types != _FLOAT:
            if not types <= _NUMERIC:
                rejected["type"] += 1
                return None
            values = list(map(float, values))
        # Fast path: the 2-norm bounds every element and is inf/nan if any element is.
        if _hypot(*values) <= MAX_ABS:
            return values
        if not all(map(_isfinite, values)):
            rejected["non_finite"] += 1
            return None
        if max(map(abs, values)) > MAX_ABS:
            rejected["range"] += 1
            return None
        return values

    # -- agent state -------------------------------------------------------

    def parse_state(
        self, payload: bytes, key_sender: int
    ) -> tuple[int, float, int, list[float], list[float]] | None:
        """Validated ``(seq, stamp, step, x, nu)`` of a state from ``key_sender``, else None."""
        fields = self.parse_state_v(payload, key_sender)
        return None if fields is None else fields[:5]

    def parse_state_v(
        self, payload: bytes, key_sender: int
    ) -> tuple[int, float, int, list[float], list[float], list[float] | None] | None:
        """As ``parse_state`` plus the optional leader estimate ``v`` (None if absent)."""
        # Fast path: a state as ``encode_state`` writes it (float vectors) is accepted in
        # one pass. Anything else takes the field-by-field checks, which accept it (e.g.
        # int elements) or count why not; the fast path accepts only what they accept.
        try:
            arr = _unpackb(payload) if len(payload) <= MAX_PAYLOAD_BYTES else None
        except Exception:  # untrusted bytes: the slow path counts the reason
            arr = None
        if type(arr) is list:
            n_fields = len(arr)
            if n_fields == 9:
                version, kind, sender, seq, stamp, step, x, nu, v = arr
                v_ok = type(v) is list and len(v) == self.len_v
            elif n_fields == 8:
                version, kind, sender, seq, stamp, step, x, nu = arr
                v = None
                v_ok = True
            else:
                v_ok = False
            if (
                v_ok
                and type(version) is int
                and version == SCHEMA_VERSION
                and kind == KIND_STATE
                and type(sender) is int
                and sender == key_sender
                and sender >= 1
                and type(seq) is int
                and seq >= 0
                and type(step) is int
                and step >= 0
                and type(stamp) is float
                and -MAX_STAMP <= stamp <= MAX_STAMP  # False for nan and inf too
                and type(x) is list
                and len(x) == self.len_x
                and type(nu) is list
                and len(nu) == self.m
            ):
                flat = (*x, *nu, *v) if v is not None else (*x, *nu)
                for value in flat:
                    if type(value) is not float:
                        break
                else:
                    # The 2-norm bounds every element, and is nan/inf if any element is.
                    if _hypot(*flat) <= MAX_ABS:
                        self.decoded += 1
                        return seq, stamp, step, x, nu, v
        return self._parse_state_v_checks(payload, key_sender)

    def _parse_state_v_checks(
        self, payload: bytes, key_sender: int
    ) -> tuple[int, float, int, list[float], list[float], list[float] | None] | None:
        arr = self._header(payload, KIND_STATE, 8, 9)
        if arr is None:
            return None
        sender = arr[2]
        if sender < 1:
            self.rejected["range"] += 1
            return None
        if not self._sender_ok(sender, key_sender):
            return None
        x = self._vector(arr[6], self.len_x)
        if x is None:
            return None
        nu = self._vector(arr[7], self.m)
        if nu is None:
            return None
        v = None
        if len(arr) == 9:
            v = self._vector(arr[8], self.len_v)
            if v is None:
                return None
        self.decoded += 1
        return arr[3], float(arr[4]), arr[5], x, nu, v

    def decode_state(self, payload: bytes, key_sender: int) -> AgentState | None:
        fields = self.parse_state_v(payload, key_sender)
        if fields is None:
            return None
        seq, stamp, step, x, nu, v = fields
        return AgentState(key_sender, seq, stamp, step, x, nu, v or [])

    def decode_state_into(
        self, payload: bytes, key_sender: int, slot: Any, received_at: float | None = None
    ) -> bool:
        """Write a valid state into a ``NeighbourSlot``-like ``slot``; untouched if invalid.

        No ordering check here (see ``NeighbourTable.offer``).
        """
        fields = self.parse_state(payload, key_sender)
        if fields is None:
            return False
        seq, stamp, step, x, nu = fields
        slot.x[:] = x
        slot.nu[:] = nu
        slot.stamp = stamp
        slot.step = step
        slot.seq = seq
        if received_at is not None:
            slot.received_at = received_at
        slot.valid = True
        return True

    # -- leader reference --------------------------------------------------

    def parse_ref(
        self, payload: bytes, key_sender: int = LEADER_ID
    ) -> tuple[int, float, int, list[float]] | None:
        """Validated ``(seq, stamp, step, y)`` of a leader reference, else None."""
        fields = self._fast_vector_msg(payload, key_sender, KIND_REF, self.len_y, 0)
        return fields if fields is not None else self._parse_ref_checks(payload, key_sender)

    def _parse_ref_checks(
        self, payload: bytes, key_sender: int
    ) -> tuple[int, float, int, list[float]] | None:
        arr = self._header(payload, KIND_REF, 7)
        if arr is None or not self._sender_ok(arr[2], key_sender):
            return None
        y = self._vector(arr[6], self.len_y)
        if y is None:
            return None
        self.decoded += 1
        return arr[3], float(arr[4]), arr[5], y

    def decode_ref(self, payload: bytes, key_sender: int = LEADER_ID) -> LeaderRef | None:
        fields = self.parse_ref(payload, key_sender)
        if fields is None:
            return None
        seq, stamp, step, y = fields
        return LeaderRef(key_sender, seq=seq, stamp=stamp, step=step, y=y)

    def decode_ref_into(self, payload: bytes, slot: Any, received_at: float | None = None) -> bool:
        """Write a valid reference into a ``LeaderSlot``-like ``slot``; untouched if invalid."""
        fields = self.parse_ref(payload)
        if fields is None:
            return False
        seq, stamp, step, y = fields
        slot.y[:] = y
        slot.stamp = stamp
        slot.step = step
        slot.seq = seq
        if received_at is not None:
            slot.received_at = received_at
        slot.valid = True
        return True

    # -- plant measurement and command ----------------------------------------

    def _fast_vector_msg(
        self, payload: bytes, key_sender: int, kind: str, length: int, min_sender: int
    ) -> tuple[int, float, int, list[float]] | None:
        """``[version, kind, sender, seq, stamp, step, floats]`` as encoded, in one pass.

        None means "not on the fast path", not "rejected": nothing is counted here.
        """
        try:
            arr = _unpackb(payload) if len(payload) <= MAX_PAYLOAD_BYTES else None
        except Exception:  # untrusted bytes: the caller's checks count the reason
            return None
        if type(arr) is not list or len(arr) != 7:
            return None
        version, kind_tag, sender, seq, stamp, step, vector = arr
        if (
            type(version) is int
            and version == SCHEMA_VERSION
            and kind_tag == kind
            and type(sender) is int
            and sender == key_sender
            and sender >= min_sender
            and type(seq) is int
            and seq >= 0
            and type(step) is int
            and step >= 0
            and type(stamp) is float
            and -MAX_STAMP <= stamp <= MAX_STAMP  # False for nan and inf too
            and type(vector) is list
            and len(vector) == length
        ):
            for value in vector:
                if type(value) is not float:
                    return None
            if _hypot(*vector) <= MAX_ABS:
                self.decoded += 1
                return seq, stamp, step, vector
        return None

    def _agent_vector_msg(
        self, payload: bytes, key_sender: int, kind: str, length: int
    ) -> tuple[int, float, int, list[float]] | None:
        fields = self._fast_vector_msg(payload, key_sender, kind, length, 1)
        if fields is not None:
            return fields
        return self._agent_vector_msg_checks(payload, key_sender, kind, length)

    def _agent_vector_msg_checks(
        self, payload: bytes, key_sender: int, kind: str, length: int
    ) -> tuple[int, float, int, list[float]] | None:
        arr = self._header(payload, kind, 7)
        if arr is None:
            return None
        sender = arr[2]
        if sender < 1:
            self.rejected["range"] += 1
            return None
        if not self._sender_ok(sender, key_sender):
            return None
        v = self._vector(arr[6], length)
        if v is None:
            return None
        self.decoded += 1
        return arr[3], float(arr[4]), arr[5], v

    def parse_meas(
        self, payload: bytes, key_sender: int
    ) -> tuple[int, float, int, list[float]] | None:
        """Validated ``(seq, stamp, step, x)`` of a plant measurement for ``key_sender``."""
        return self._agent_vector_msg(payload, key_sender, KIND_MEAS, self.len_x)

    def decode_meas(self, payload: bytes, key_sender: int) -> PlantMeas | None:
        fields = self.parse_meas(payload, key_sender)
        if fields is None:
            return None
        seq, stamp, step, x = fields
        return PlantMeas(key_sender, seq, stamp, step, x)

    def parse_cmd(
        self, payload: bytes, key_sender: int
    ) -> tuple[int, float, int, list[float]] | None:
        """Validated ``(seq, stamp, step, u)`` of agent ``key_sender``'s command."""
        return self._agent_vector_msg(payload, key_sender, KIND_CMD, self.m)

    def decode_cmd(self, payload: bytes, key_sender: int) -> PlantCmd | None:
        fields = self.parse_cmd(payload, key_sender)
        if fields is None:
            return None
        seq, stamp, step, u = fields
        return PlantCmd(key_sender, seq, stamp, step, u)

    # -- health ------------------------------------------------------------------

    def decode_health(self, payload: bytes, key_sender: int) -> Health | None:
        arr = self._header(payload, KIND_HEALTH, 8)
        if arr is None or not self._sender_ok(arr[2], key_sender):
            return None
        rejected = self.rejected
        role, counters = arr[6], arr[7]
        if type(role) is not str or type(counters) is not dict:
            rejected["type"] += 1
            return None
        if role not in ROLES:
            rejected["range"] += 1
            return None
        if len(counters) > MAX_COUNTERS:
            rejected["length"] += 1
            return None
        clean: dict[str, int | float] = {}
        for name, value in counters.items():
            value_type = type(value)
            if type(name) is not str or (value_type is not int and value_type is not float):
                rejected["type"] += 1
                return None
            if len(name) > MAX_COUNTER_NAME:
                rejected["length"] += 1
                return None
            if value_type is float and not _isfinite(value):
                rejected["non_finite"] += 1
                return None
            clean[name] = value
        self.decoded += 1
        return Health(key_sender, arr[3], float(arr[4]), role, clean, arr[5])

    # -- by key ----------------------------------------------------------------

    def decode(self, key: str, payload: bytes) -> Message | None:
        """Decode by key expression (``bus.keys.parse``); None and counted if invalid."""
        parsed = keys.parse(key)
        if parsed is None:
            self.rejected["key"] += 1
            return None
        kind, ident = parsed
        if kind == KIND_STATE:
            return self.decode_state(payload, ident)
        if kind == KIND_REF:
            return self.decode_ref(payload, ident)
        if kind == KIND_MEAS:
            return self.decode_meas(payload, ident)
        if kind == KIND_CMD:
            return self.decode_cmd(payload, ident)
        return self.decode_health(payload, ident)

    def total_rejected(self) -> int:
        return sum(self.rejected.values())


def bench(n: int = 3, m: int = 3, iterations: int = 20000) -> dict[str, float]:
    """Per-message cost in microseconds of the state hot path (for ``swarm bench``)."""
    import time

    from firmware_py.signals import NeighbourSlot

    decoder = Decoder(n, m)
    slot = NeighbourSlot(2, 1.0, n, m)
    x = [0.1 * i for i in range(n * m)]
    nu = [0.2 * i for i in range(m)]
    payload = encode_state(2, 1, 0.5, 1, x, nu)
    clock = time.perf_counter

    def per_call_us(fn: Any) -> float:
        start = clock()
        for _ in range(iterations):
            fn()
        return (clock() - start) / iterations * 1e6

    return {
        "payload_bytes": float(len(payload)),
        "encode_state_us": per_call_us(lambda: encode_state(2, 1, 0.5, 1, x, nu)),
        "decode_state_into_us": per_call_us(lambda: decoder.decode_state_into(payload, 2, slot)),
        "decode_state_us": per_call_us(lambda: decoder.decode_state(payload, 2)),
    }
