"""A small Foxglove WebSocket client for the tests (the protocol, not the SDK).

Speaks the Foxglove WebSocket protocol (subprotocol ``foxglove.sdk.v1`` or
``foxglove.websocket.v1``): reads ``serverInfo`` and ``advertise``, subscribes by channel id
(``{"op": "subscribe", "subscriptions": [{"id", "channelId"}]}``), and takes binary
``messageData`` frames (opcode 1, u32 subscription id, u64 log time, payload). JSON channels
are decoded as JSON; protobuf channels (Foxglove's own schemas) with a minimal reader driven
by the FileDescriptorSet the server advertises, so no protobuf package is needed.
"""

from __future__ import annotations

import base64
import json
import struct
import time
from collections import defaultdict
from typing import Any

from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]


# -- protobuf, the wire format only -----------------------------------------------------------


def _varint(buf: bytes, i: int) -> tuple[int, int]:
    shift = value = 0
    while True:
        b = buf[i]
        i += 1
        value |= (b & 0x7F) << shift
        if not b & 0x80:
            return value, i
        shift += 7


def raw_fields(buf: bytes) -> list[tuple[int, int, Any]]:
    """(field number, wire type, value) of every field: int, bytes or 8/4 raw bytes."""
    out, i = [], 0
    while i < len(buf):
        tag, i = _varint(buf, i)
        num, wt = tag >> 3, tag & 7
        if wt == 0:
            v, i = _varint(buf, i)
        elif wt == 1:
            v, i = buf[i : i + 8], i + 8
        elif wt == 2:
            size, i = _varint(buf, i)
            v, i = buf[i : i + size], i + size
        elif wt == 5:
            v, i = buf[i : i + 4], i + 4
        else:
            raise ValueError(f"wire type {wt}")
        out.append((num, wt, v))
    return out


# FieldDescriptorProto types we decode
_DOUBLE, _FLOAT, _INT64, _UINT64, _INT32, _BOOL, _STRING, _MESSAGE, _BYTES, _UINT32, _ENUM = (
    1,
    2,
    3,
    4,
    5,
    8,
    9,
    11,
    12,
    13,
    14,
)


class Protobuf:
    """Messages of a FileDescriptorSet, decoded into dicts by field name."""

    def __init__(self, descriptor_set: bytes) -> None:
        # full name -> {number: (name, type, type_name, repeated)}
        self.messages: dict[str, dict[int, tuple[str, int, str, bool]]] = {}
        for num, _wt, file_bytes in raw_fields(descriptor_set):
            if num != 1:
                continue
            fields = raw_fields(file_bytes)
            package = next((v.decode() for n, _w, v in fields if n == 2), "")
            for n, _w, v in fields:
                if n == 4:
                    self._message(package, v)

    def _message(self, scope: str, buf: bytes) -> None:
        fields = raw_fields(buf)
        name = next(v.decode() for n, _w, v in fields if n == 1)
        full = f"{scope}.{name}" if scope else name
        table: dict[int, tuple[str, int, str, bool]] = {}
        for n, _w, v in fields:
            if n == 2:
                f = {k: val for k, _ww, val in raw_fields(v)}
                type_name = f.get(6, b"").decode().lstrip(".")
                table[f[3]] = (f[1].decode(), f.get(5, 0), type_name, f.get(4) == 3)
            elif n == 3:
                self._message(full, v)
        self.messages[full] = table

    def decode(self, name: str, buf: bytes) -> dict[str, Any]:
        table = self.messages[name]
        out: dict[str, Any] = {}
        for num, wt, v in raw_fields(buf):
            if num not in table:
                continue
            fname, ftype, type_name, repeated = table[num]
            if ftype == _MESSAGE:
                values = [self.decode(type_name, v)]
            elif ftype == _DOUBLE:
                values = (
                    [struct.unpack("<d", v)[0]]
                    if wt == 1
                    else list(struct.unpack(f"<{len(v) // 8}d", v))
                )
            elif ftype == _FLOAT:
                values = (
                    [struct.unpack("<f", v)[0]]
                    if wt == 5
                    else list(struct.unpack(f"<{len(v) // 4}f", v))
                )
            elif ftype == _STRING:
                values = [v.decode()]
            elif ftype == _BYTES:
                values = [v]
            else:
                values = [v]
            if repeated:
                out.setdefault(fname, []).extend(values)
            else:
                out[fname] = values[-1]
        return out


# -- the client ------------------------------------------------------------------------------


class FoxgloveClient:
    """Connects, learns the channels, subscribes to topics, collects decoded messages."""

    def __init__(self, url: str, timeout: float = 30.0) -> None:
        deadline = time.monotonic() + timeout
        while True:
            try:
                self.ws = connect(url, subprotocols=SUBPROTOCOLS, open_timeout=2.0)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        self.server_info: dict[str, Any] = {}
        self.channels: dict[str, dict[str, Any]] = {}  # topic -> channel
        self._subs: dict[int, dict[str, Any]] = {}  # subscription id -> channel
        self._proto: dict[int, Protobuf] = {}
        self.messages: dict[str, list[tuple[int, Any]]] = defaultdict(list)
        self.raw: dict[str, list[bytes]] = defaultdict(list)
        self._next_sub = 1
        self.closed = False

    def pump(self, seconds: float) -> None:
        """Read frames for ``seconds`` (or until the server closes the connection)."""
        deadline = time.monotonic() + seconds
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return
            try:
                frame = self.ws.recv(timeout=min(left, 0.5))
            except TimeoutError:
                continue
            except ConnectionClosed:
                self.closed = True
                return
            self._handle(frame)

    def _handle(self, frame: str | bytes) -> None:
        if isinstance(frame, str):
            msg = json.loads(frame)
            op = msg.get("op")
            if op == "serverInfo":
                self.server_info = msg
            elif op == "advertise":
                for ch in msg["channels"]:
                    self.channels[ch["topic"]] = ch
            elif op == "unadvertise":
                gone = set(msg["channelIds"])
                self.channels = {t: c for t, c in self.channels.items() if c["id"] not in gone}
            return
        if frame[0] != 1:  # messageData only
            return
        sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
        payload = frame[13:]
        ch = self._subs.get(sub_id)
        if ch is None:
            return
        topic = ch["topic"]
        self.raw[topic].append(payload)
        if ch["encoding"] == "json":
            self.messages[topic].append((log_time, json.loads(payload)))
        elif ch["encoding"] == "protobuf":
            proto = self._proto.get(ch["id"])
            if proto is None:
                proto = self._proto[ch["id"]] = Protobuf(base64.b64decode(ch["schema"]))
            self.messages[topic].append((log_time, proto.decode(ch["schemaName"], payload)))

    def subscribe(self, topics: list[str], timeout: float = 30.0) -> None:
        """Subscribe to every topic (waiting for each to be advertised)."""
        deadline = time.monotonic() + timeout
        while any(t not in self.channels for t in topics) and time.monotonic() < deadline:
            self.pump(0.2)
        missing = [t for t in topics if t not in self.channels]
        assert not missing, f"not advertised: {missing}; have {sorted(self.channels)}"
        subs = []
        for t in topics:
            ch = self.channels[t]
            self._subs[self._next_sub] = ch
            subs.append({"id": self._next_sub, "channelId": ch["id"]})
            self._next_sub += 1
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def close(self) -> None:
        self.ws.close()
