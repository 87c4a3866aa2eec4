"""``swarm view [SCENARIO] --connect EP [--port 8765]``: the running swarm, live in Foxglove.

An outside Zenoh session (like ``swarm record``; with ``--secure`` a client of the hub with
the viewer's own read-only certificate) that serves the swarm to Foxglove at
``ws://127.0.0.1:PORT`` with Foxglove's own SDK (``foxglove-sdk``), at a screen's rate
(``--rate``, default 30 Hz). Open Foxglove, "Open connection", "Foxglove WebSocket",
``ws://127.0.0.1:8765``, and import the layout ``tools/foxglove_layout.json``
(docs/viewer.md describes each panel).

Topics (``ns`` is the swarm's namespace, default ``swarm``):

- the recorder's topics, with the recorder's JSON Schemas (``tools.record``): ``ns/plant/<i>/meas``,
  ``ns/agent/<i>/state``, ``ns/plant/<i>/cmd``, ``ns/leader/ref`` (the latest sample of each
  key once per frame), ``ns/agent/<i>/health`` (every one), ``ns/_rejected``,
  ``ns/_liveliness``: a layout made on a recording works live and the other way round;
- ``ns/_view/scene`` (``foxglove.SceneUpdate``): each agent at its true position (the plant's
  measurement, or the vehicle's reported position: metres, swarm frame), its formation slot
  (leader + offset), the leader, and the communication graph, each link coloured by the
  freshness of the state it carries (green fresh, amber older than half the neighbour
  timeout, red older than the timeout: stale/lost); ``ns/_view/tf`` (``foxglove.FrameTransform``,
  world -> swarm, identity);
- ``ns/_view/agent/<i>`` (JSON): per-agent series at one plant sample: position, slot,
  tracking error y_i - offset_i - y0, consensus error (15), u, nu (f + g u + d_hat, what the
  state carries) and the health figures;
- ``ns/_view/health`` (JSON): one row per agent (alive, holding, overruns, stale links,
  rejected messages, ...) for a Table panel, and the viewer's own counters;
- ``ns/_log`` (``foxglove.Log``): the parts' log lines (``--logs DIR``: ``swarm run`` passes
  its ``logs/``).

Bounded cost: per-step keys other than the plant's measurements are downsampled inside Zenoh
(``--rate`` per key, before any Python runs); the measurements are drained raw from a ring and
only the last few decoded; nothing is built while no client is subscribed. The viewer
publishes nothing on the bus, so a client connecting or leaving changes nothing in the swarm.
Anything the strict decoder rejects is counted (``rejected`` in ``ns/_view/health``) and shown
on ``ns/_rejected``; it never stops the viewer.
"""

from __future__ import annotations

import argparse
import base64
import logging
import math
import os
import signal
import sys
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

import zenoh

from bus import keys
from bus.codec import REASONS, Decoder
from bus.messages import KIND_CMD, KIND_HEALTH, KIND_MEAS, KIND_REF, KIND_STATE
from bus.transport import Bus
from sitl.metrics import graph_matrices
from sitl.scenario import Scenario

from .common import add_scenario_args, load_scenario
from .record import (
    LIVELINESS_SCHEMA,
    LIVELINESS_TOPIC,
    REJECTED_SCHEMA,
    REJECTED_TOPIC,
    session_config,
)
from .record import message_schemas as record_schemas

log = logging.getLogger("swarm.view")

DEFAULT_PORT = 8765
DEFAULT_RATE_HZ = 30.0
FRAME_ID = "swarm"
WORLD_FRAME = "world"
RING_CAPACITY = 1 << 14  # samples; ~4 s of a 4-agent 1 kHz plant's measurements
MEAS_KEEP = 16  # raw measurements kept per agent to find a step every agent has
LANE_M = 0.5  # scene spacing of the agents' lanes when the outputs have fewer than 3 axes
LOG_CHUNK = 1 << 16  # bytes read per log file per poll
LOG_POLL_S = 0.5
LAYOUT_PATH = Path(__file__).with_name("foxglove_layout.json")

_GREEN = (0.1, 0.8, 0.2)
_AMBER = (1.0, 0.65, 0.0)
_RED = (0.95, 0.1, 0.1)
_GREY = (0.5, 0.5, 0.5)


def view_topic(ns: str, what: str) -> str:
    return f"{ns}/_view/{what}"


def freshness_colour(age: float | None, timeout: float) -> tuple[float, float, float]:
    """Green fresh, amber older than half the timeout, red beyond it (or never heard)."""
    if age is None or not math.isfinite(age) or age > timeout:
        return _RED
    return _AMBER if age > 0.5 * timeout else _GREEN


# -- the model: latest samples -> what a frame shows ------------------------------------------


class ViewModel:
    """The latest sample of each key, and the frame built from them (no I/O, no Zenoh).

    ``offer(key, payload)`` takes raw bus payloads (any key under ``ns``); measurements are
    kept raw (the last ``MEAS_KEEP`` per agent) and decoded only when a frame is built, the
    rest are decoded on arrival (they come at the frame rate). ``frame()`` returns the
    frame's time and, per agent, the series at the latest plant step every agent has (or
    each agent's latest, when their steps differ: vehicles).
    """

    def __init__(self, sc: Scenario, ns: str) -> None:
        self.sc, self.ns = sc, ns
        self.ids = list(sc.agent_ids)
        self.index = {aid: q for q, aid in enumerate(self.ids)}
        self.n, self.m = sc.n, sc.m
        self.decoder = Decoder(sc.n, sc.m)
        adj, bvec = graph_matrices(self.ids, sc.edges, sc.b)
        self.adj, self.bvec = adj.tolist(), bvec.tolist()
        self.offsets = {
            i: list(sc.agent_spec(i).extra.get("offset") or [0.0] * sc.m) for i in self.ids
        }
        self.leader_ref = sc.leader()
        self.timeout = float(sc.staleness.get("neighbour_timeout", 0.25))
        self.meas: dict[int, deque[bytes]] = {i: deque(maxlen=MEAS_KEEP) for i in self.ids}
        self.latest: dict[str, tuple[str, int, Any]] = {}  # key -> (kind, id, fields)
        self.state_stamp: dict[int, float] = {}
        self.state_nu: dict[int, list[float]] = {}
        self.cmd_u: dict[int, list[float]] = {}
        self.ref_stamp: float | None = None
        self.ref_wall = 0.0
        self.health: dict[int, dict[str, float]] = {}
        self.health_out: list[tuple[str, dict[str, Any]]] = []  # to forward, in order
        self.rejected_out: list[dict[str, Any]] = []
        self.alive: set[tuple[str, int]] = set()
        self.liveliness_out: list[dict[str, Any]] = []
        self.received = 0
        self.other = 0  # keys that are not swarm messages (ignored, counted)
        self._parsed: dict[str, tuple[str, int] | None] = {}
        self._seen_rejected = dict(self.decoder.rejected)
        self._hold_seen: dict[int, float] = {}

    # -- ingest -----------------------------------------------------------------------------

    def _parse(self, key: str) -> tuple[str, int] | None:
        try:
            return self._parsed[key]
        except KeyError:
            pass
        parsed = keys.parse(key, self.ns)
        if len(self._parsed) < 4096:  # bounded: a flood of odd keys cannot grow it
            self._parsed[key] = parsed
        return parsed

    def offer(self, key: str, payload: bytes, now: float | None = None) -> None:
        """One raw payload from the bus; never raises (bad input is counted and forwarded)."""
        self.received += 1
        parsed = self._parse(key)
        if parsed is None:
            self.other += 1
            return
        kind, ident = parsed
        d = self.decoder
        if kind == KIND_MEAS:
            q = self.meas.get(ident)
            if q is None:
                self.other += 1
            else:
                q.append(payload)  # decoded (and checked) when a frame needs it
            return
        if kind == KIND_HEALTH:
            h = d.decode_health(payload, ident)
            if h is None:
                self._reject(key, payload)
                return
            body = {
                "sender": ident,
                "seq": h.seq,
                "stamp": h.stamp,
                "step": h.step,
                "role": h.role,
                "counters": h.counters,
            }
            self.health[ident] = dict(h.counters)
            self.health_out.append((key, body))
            del self.health_out[:-256]
            return
        parse = {
            KIND_STATE: d.parse_state,
            KIND_REF: d.parse_ref,
            KIND_CMD: d.parse_cmd,
        }[kind]
        f = parse(payload, ident)
        if f is None:
            self._reject(key, payload)
            return
        self.latest[key] = (kind, ident, f)
        if kind == KIND_STATE:
            self.state_stamp[ident] = f[1]
            self.state_nu[ident] = list(f[4])
        elif kind == KIND_CMD:
            self.cmd_u[ident] = list(f[3])
        else:
            self.ref_stamp = f[1]
            self.ref_wall = time.monotonic() if now is None else now

    def _reject(self, key: str, payload: bytes) -> None:
        now = self.decoder.rejected
        reason = next((r for r in REASONS if now[r] != self._seen_rejected[r]), "malformed")
        self._seen_rejected = dict(now)
        self.rejected_out.append(
            {
                "key": key,
                "reason": reason,
                "size": len(payload),
                "payload_base64": base64.b64encode(payload[:4096]).decode(),
            }
        )
        del self.rejected_out[:-64]

    def liveliness(self, role: str, ident: int, alive: bool) -> None:
        if alive:
            self.alive.add((role, ident))
        else:
            self.alive.discard((role, ident))
        self.liveliness_out.append({"role": role, "id": ident, "alive": alive})
        del self.liveliness_out[:-256]

    @property
    def rejected(self) -> int:
        return self.decoder.total_rejected()

    # -- a frame ----------------------------------------------------------------------------

    def _meas_rows(self) -> dict[int, tuple[int, float, list[float]]]:
        """Per agent (step, stamp, x): at the newest step all agents have, else each latest."""
        decoded: dict[int, dict[int, tuple[float, list[float]]]] = {}
        for i, q in self.meas.items():
            rows: dict[int, tuple[float, list[float]]] = {}
            newest: tuple[int, bytes] | None = None
            for payload in list(q):
                f = self.decoder.parse_meas(payload, i)
                if f is None:
                    self._reject(keys.plant_meas(self.ns, i), payload)
                    continue
                rows[f[2]] = (f[1], list(f[3]))
                if newest is None or f[2] >= newest[0]:
                    newest = (f[2], payload)
            q.clear()
            if newest is not None:
                # Keep the newest one, so the next frame can still align on it.
                q.append(newest[1])
                decoded[i] = rows
        if not decoded:
            return {}
        common = set.intersection(*(set(r) for r in decoded.values()))
        if len(decoded) == len(self.ids) and common:
            k = max(common)
            return {i: (k, *decoded[i][k]) for i in decoded}
        return {i: (max(r), *r[max(r)]) for i, r in decoded.items()}

    def frame(self) -> dict[str, Any] | None:
        """The frame: ``t`` and per agent its series (None before any measurement)."""
        rows = self._meas_rows()
        if not rows:
            return self._last_frame
        n, m = self.n, self.m
        t = max(stamp for _k, stamp, _x in rows.values())
        buf = [0.0] * (m * (n + 1))

        def leader_at(at: float) -> list[float]:
            full = self.leader_ref.derivatives(at, buf)
            return [full[a * (n + 1)] for a in range(m)]

        y0 = leader_at(t)
        y = {i: [x[a * n] for a in range(m)] for i, (_k, _s, x) in rows.items()}
        agents: dict[int, dict[str, Any]] = {}
        for i, (step, stamp, _x) in rows.items():
            q = self.index[i]
            off = self.offsets[i]
            y0 = leader_at(stamp)  # each agent against the leader at its own sample time
            track = [y[i][a] - off[a] - y0[a] for a in range(m)]
            # (15) on formation-relative outputs: deg*y_i - sum_j a_ij y_j - b_i y0.
            deg = sum(self.adj[q]) + self.bvec[q]
            cons = []
            for a in range(m):
                acc = deg * (y[i][a] - off[a]) - self.bvec[q] * y0[a]
                for j, w in zip(self.ids, self.adj[q], strict=True):
                    if w and j in y:
                        acc -= w * (y[j][a] - self.offsets[j][a])
                cons.append(acc)
            h = self.health.get(i, {})
            hold = h.get("hold_steps", 0.0)
            holding = hold > self._hold_seen.get(i, hold)
            self._hold_seen[i] = hold
            agents[i] = {
                "id": i,
                "t": stamp,
                "step": step,
                "position": self.scene_point(i, y[i]),
                "slot": self.scene_point(i, [y0[a] + off[a] for a in range(m)]),
                "y": y[i],
                "y0": y0,
                "tracking_error": track,
                "tracking_error_norm": math.sqrt(sum(v * v for v in track)),
                "consensus_error": cons,
                "consensus_error_norm": math.sqrt(sum(v * v for v in cons)),
                "u": self.cmd_u.get(i, [math.nan] * m),
                "nu": self.state_nu.get(i, [math.nan] * m),
                "state_age": _age(t, self.state_stamp.get(i)),
                "holding": holding,
                "health": h,
            }
        self._last_frame = {"t": t, "y0": leader_at(t), "agents": agents}
        return self._last_frame

    _last_frame: dict[str, Any] | None = None

    def scene_point(self, agent_id: int | None, v: list[float]) -> list[float]:
        """Scene coordinates of an output: 3 axes as they are (metres, swarm frame); with
        fewer axes the rest are zero and each agent gets its own lane along y (the leader
        lane 0), so a 1-D swarm reads as tracks side by side."""
        if self.m >= 3:
            return [float(v[0]), float(v[1]), float(v[2])]
        lane = 0.0 if agent_id is None else LANE_M * (self.index[agent_id] + 1)
        if self.m == 2:
            return [float(v[0]), float(v[1]), lane]
        return [float(v[0]), lane, 0.0]

    def health_rows(self, frame: dict[str, Any] | None) -> list[dict[str, Any]]:
        rows = []
        t = frame["t"] if frame else None
        for i in self.ids:
            h = self.health.get(i, {})
            stale = 0
            for j, w in zip(self.ids, self.adj[self.index[i]], strict=True):
                if w and freshness_colour(_age(t, self.state_stamp.get(j)), self.timeout) == _RED:
                    stale += 1
            agent = (frame or {}).get("agents", {}).get(i, {})
            rows.append(
                {
                    "id": i,
                    "alive": ("agent", i) in self.alive,
                    "holding": bool(agent.get("holding", False)),
                    "hold_steps": h.get("hold_steps", 0),
                    "overruns": h.get("overruns", 0),
                    "stale_links": stale,
                    "lost_events": h.get("lost_events", 0),
                    "dropped_edge_steps": h.get("dropped_edge_steps", 0),
                    "rejected_messages": h.get("rejected_messages", 0),
                    "meas_hold_steps": h.get("meas_hold_steps", 0),
                    "step": h.get("step", 0),
                }
            )
        return rows


def _age(t: float | None, stamp: float | None) -> float | None:
    if t is None or stamp is None:
        return None
    return max(0.0, t - stamp)


# -- the scene ---------------------------------------------------------------------------------


def build_scene(model: ViewModel, frame: dict[str, Any], now_ns: int) -> Any:
    """``foxglove.messages.SceneUpdate`` of one frame (agents, slots, leader, graph)."""
    from foxglove.messages import (
        Color,
        KeyValuePair,
        LinePrimitive,
        LinePrimitiveLineType,
        Point3,
        Pose,
        Quaternion,
        SceneEntity,
        SceneUpdate,
        SpherePrimitive,
        TextPrimitive,
        Timestamp,
        Vector3,
    )

    stamp = Timestamp(sec=now_ns // 1_000_000_000, nsec=now_ns % 1_000_000_000)
    identity = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
    big = model.m >= 3  # metres: vehicle-size markers; else small ones on lanes

    def pose(p: list[float]) -> Any:
        return Pose(position=Vector3(x=p[0], y=p[1], z=p[2]), orientation=identity)

    def colour(rgb: tuple[float, float, float], a: float = 1.0) -> Any:
        return Color(r=rgb[0], g=rgb[1], b=rgb[2], a=a)

    size = 0.6 if big else 0.12
    entities = []
    agents = frame["agents"]
    for i, a in agents.items():
        rgb = _AMBER if a["holding"] else (0.2, 0.5, 1.0)
        entities.append(
            SceneEntity(
                timestamp=stamp,
                frame_id=FRAME_ID,
                id=f"agent/{i}",
                spheres=[
                    SpherePrimitive(
                        pose=pose(a["position"]),
                        size=Vector3(x=size, y=size, z=size),
                        color=colour(rgb),
                    )
                ],
                texts=[
                    TextPrimitive(
                        pose=pose([a["position"][0], a["position"][1], a["position"][2] + size]),
                        billboard=True,
                        font_size=14.0,
                        scale_invariant=True,
                        color=colour((1.0, 1.0, 1.0)),
                        text=str(i),
                    )
                ],
                metadata=[
                    KeyValuePair(key="t", value=repr(a["t"])),
                    KeyValuePair(key="step", value=str(a["step"])),
                ],
            )
        )
        entities.append(
            SceneEntity(
                timestamp=stamp,
                frame_id=FRAME_ID,
                id=f"slot/{i}",
                spheres=[
                    SpherePrimitive(
                        pose=pose(a["slot"]),
                        size=Vector3(x=size * 0.6, y=size * 0.6, z=size * 0.6),
                        color=colour((0.6, 0.6, 0.6), 0.5),
                    )
                ],
            )
        )
    leader_fresh = time.monotonic() - model.ref_wall < 1.0
    leader_p = model.scene_point(None, frame["y0"])
    entities.append(
        SceneEntity(
            timestamp=stamp,
            frame_id=FRAME_ID,
            id="leader",
            spheres=[
                SpherePrimitive(
                    pose=pose(leader_p),
                    size=Vector3(x=size * 1.3, y=size * 1.3, z=size * 1.3),
                    color=colour((1.0, 0.2, 0.8) if leader_fresh else _GREY),
                )
            ],
        )
    )
    # The graph: follower links coloured by the age of the state that travels on them.
    points, colours = [], []
    t = frame["t"]
    for q, i in enumerate(model.ids):
        for j, w in zip(model.ids[q + 1 :], model.adj[q][q + 1 :], strict=True):
            if not w or i not in agents or j not in agents:
                continue
            age = max(
                _age(t, model.state_stamp.get(i)) or math.inf,
                _age(t, model.state_stamp.get(j)) or math.inf,
            )
            c = colour(freshness_colour(age, model.timeout))
            for p in (agents[i]["position"], agents[j]["position"]):
                points.append(Point3(x=p[0], y=p[1], z=p[2]))
                colours.append(c)
        if model.bvec[q] and i in agents:
            age = _age(t, model.ref_stamp)
            c = colour(freshness_colour(age, model.timeout), 0.6)
            for p in (leader_p, agents[i]["position"]):
                points.append(Point3(x=p[0], y=p[1], z=p[2]))
                colours.append(c)
    if points:
        entities.append(
            SceneEntity(
                timestamp=stamp,
                frame_id=FRAME_ID,
                id="links",
                lines=[
                    LinePrimitive(
                        type=LinePrimitiveLineType.LineList,
                        pose=pose([0.0, 0.0, 0.0]),
                        thickness=3.0,
                        scale_invariant=True,
                        points=points,
                        colors=colours,
                    )
                ],
            )
        )
    return SceneUpdate(entities=entities)


# -- the viewer: Zenoh in, Foxglove out ----------------------------------------------------------


def downsampling_entries(ns: str, agent_ids: list[int], rate_hz: float) -> dict[str, object]:
    """Zenoh ingress downsampling to ``rate_hz`` per key of state, cmd and ref (not meas:
    a frame aligns every agent on one plant step, so those are drained raw)."""
    exprs = [keys.leader_ref(ns)]
    for i in agent_ids:
        exprs += [keys.agent_state(ns, i), keys.plant_cmd(ns, i), keys.plant_meas(ns, i)]
    rules = [{"key_expr": e, "freq": float(rate_hz)} for e in exprs]
    return {"downsampling": [{"messages": ["put"], "flows": ["ingress"], "rules": rules}]}


class LogTail:
    """New lines of every ``*.log`` in a folder, as they are written."""

    def __init__(self, folder: Path | None) -> None:
        self.folder = folder
        self.offsets: dict[Path, int] = {}
        self.partial: dict[Path, bytes] = {}

    def poll(self) -> list[tuple[str, str]]:
        if self.folder is None:
            return []
        out: list[tuple[str, str]] = []
        try:
            files = sorted(self.folder.glob("*.log"))
        except OSError:
            return out
        for path in files:
            if path.name == "viewer.log":
                continue  # our own lines would echo forever
            try:
                with open(path, "rb") as f:
                    f.seek(self.offsets.get(path, 0))
                    data = f.read(LOG_CHUNK)
                    self.offsets[path] = f.tell()
            except OSError:
                continue
            data = self.partial.pop(path, b"") + data
            lines = data.split(b"\n")
            if lines and lines[-1]:
                self.partial[path] = lines[-1][-LOG_CHUNK:]
            for line in lines[:-1]:
                text = line.decode(errors="replace").rstrip("\r")
                if text.strip():
                    out.append((path.stem, text))
        return out


def _log_level(text: str) -> Any:
    from foxglove.messages import LogLevel

    low = text.lower()
    if "error" in low or "traceback" in low:
        return LogLevel.Error
    if "warning" in low or "warn" in low:
        return LogLevel.Warning
    return LogLevel.Info


class Viewer:
    """Serves a swarm to Foxglove: a Zenoh ring on ``ns/**`` in, a Foxglove server out.

    One thread wakes ``rate_hz`` times a second, drains the ring into a ``ViewModel`` and,
    when a client is subscribed, logs one frame. ``bus=None``: nothing is subscribed and
    payloads are handed in with ``offer`` (tests).
    """

    def __init__(
        self,
        bus: Bus | None,
        sc: Scenario,
        ns: str,
        *,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        rate_hz: float = DEFAULT_RATE_HZ,
        logs: Path | None = None,
    ) -> None:
        import foxglove
        from foxglove.channels import FrameTransformChannel, LogChannel, SceneUpdateChannel

        if not (rate_hz > 0 and math.isfinite(rate_hz)):
            raise ValueError(f"rate {rate_hz!r}: must be a positive number of Hz")
        self.sc, self.ns, self.rate_hz = sc, ns, rate_hz
        self.model = ViewModel(sc, ns)
        self.logs = LogTail(logs)
        self.ctx = foxglove.Context()
        self.server = foxglove.start_server(
            name=f"swarm {sc.name} ({ns})", host=host, port=port, context=self.ctx
        )
        self.port = self.server.port
        ctx = self.ctx
        self.scene = SceneUpdateChannel(view_topic(ns, "scene"), context=ctx)
        self.tf = FrameTransformChannel(view_topic(ns, "tf"), context=ctx)
        self.log_channel = LogChannel(f"{ns}/_log", context=ctx)
        self.health_channel = foxglove.Channel(
            view_topic(ns, "health"), schema=_HEALTH_SCHEMA, context=ctx
        )
        self.series = {
            i: foxglove.Channel(view_topic(ns, f"agent/{i}"), schema=_SERIES_SCHEMA, context=ctx)
            for i in sc.agent_ids
        }
        schemas = record_schemas(sc.n, sc.m)
        self._raw: dict[str, Any] = {}
        self._raw_schemas = schemas
        self.rejected_channel = foxglove.Channel(
            f"{ns}/{REJECTED_TOPIC}", schema=REJECTED_SCHEMA, context=ctx
        )
        self.liveliness_channel = foxglove.Channel(
            f"{ns}/{LIVELINESS_TOPIC}", schema=LIVELINESS_SCHEMA, context=ctx
        )
        for i in sc.agent_ids:  # advertised from the start, so a layout finds them
            for key, kind in (
                (keys.plant_meas(ns, i), KIND_MEAS),
                (keys.agent_state(ns, i), KIND_STATE),
                (keys.plant_cmd(ns, i), KIND_CMD),
                (keys.agent_health(ns, i), KIND_HEALTH),
            ):
                self._raw_channel(key, kind)
        self._raw_channel(keys.leader_ref(ns), KIND_REF)
        self.frames = 0
        self.published = 0
        self.errors = 0
        self.last_error = ""
        self.log_lines = 0
        self._ring: Any = None
        self._watcher: Any = None
        self._stop = threading.Event()
        self._offer_lock = threading.Lock()
        self._offered: list[tuple[str, bytes]] = []
        self._last_log_poll = 0.0
        if bus is not None:
            self._ring = bus.subscribe_ring(keys.everything(ns), RING_CAPACITY)
            self._watcher = bus.watch_liveliness(self.model.liveliness)
        self._thread = threading.Thread(target=self._loop, name="swarm-viewer", daemon=True)
        self._thread.start()

    def _raw_channel(self, key: str, kind: str) -> Any:
        ch = self._raw.get(key)
        if ch is None:
            import foxglove

            name, schema = self._raw_schemas[kind]
            ch = self._raw[key] = foxglove.Channel(
                key,
                schema=foxglove.Schema(
                    name=name, encoding="jsonschema", data=_dumps(schema).encode()
                ),
                message_encoding="json",
                context=self.ctx,
            )
        return ch

    # -- input ------------------------------------------------------------------------------

    def offer(self, key: str, payload: bytes) -> None:
        """Hand one payload over (``bus=None``); taken on the next frame."""
        with self._offer_lock:
            self._offered.append((key, payload))

    def _drain(self) -> None:
        ring, model = self._ring, self.model
        if ring is not None:
            try_recv, put = ring.try_recv, zenoh.SampleKind.PUT
            for _ in range(RING_CAPACITY):
                try:
                    sample = try_recv()
                except Exception:  # the session closed under us
                    break
                if sample is None:
                    break
                if sample.kind == put:
                    model.offer(str(sample.key_expr), sample.payload.to_bytes())
        if self._offered:
            with self._offer_lock:
                items, self._offered = self._offered, []
            for key, payload in items:
                model.offer(key, payload)

    # -- output -----------------------------------------------------------------------------

    def _loop(self) -> None:
        period = 1.0 / self.rate_hz
        nxt = time.monotonic()
        while not self._stop.is_set():
            try:
                self.tick()
            except Exception as exc:  # a bad frame must not stop the viewer
                self.errors += 1
                self.last_error = repr(exc)
                if self.errors == 1:
                    log.warning("viewer: frame failed: %r", exc)
            nxt += period
            delay = nxt - time.monotonic()
            if delay < -period:  # fell behind (a stall): start again from now
                nxt, delay = time.monotonic(), 0.0
            self._stop.wait(max(delay, 0.0))

    def tick(self) -> None:
        """One frame: drain, then log what the subscribed clients see."""
        self._drain()
        model = self.model
        now_ns = time.time_ns()
        frame = model.frame() if self._any_client() else None
        if frame is not None:
            self._publish_frame(frame, now_ns)
        self._forward(now_ns)
        now = time.monotonic()
        if now - self._last_log_poll >= LOG_POLL_S:
            self._last_log_poll = now
            self._publish_logs(now_ns)
        self.frames += 1

    def _any_client(self) -> bool:
        return (
            self.scene.has_sinks()
            or any(ch.has_sinks() for ch in self.series.values())
            or (self.health_channel.has_sinks())
        )

    def _publish_frame(self, frame: dict[str, Any], now_ns: int) -> None:
        from foxglove.messages import FrameTransform, Quaternion, Timestamp, Vector3

        model = self.model
        if self.scene.has_sinks():
            self.scene.log(build_scene(model, frame, now_ns), log_time=now_ns)
            self.tf.log(
                FrameTransform(
                    timestamp=Timestamp(sec=now_ns // 1_000_000_000, nsec=now_ns % 1_000_000_000),
                    parent_frame_id=WORLD_FRAME,
                    child_frame_id=FRAME_ID,
                    translation=Vector3(x=0.0, y=0.0, z=0.0),
                    rotation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0),
                ),
                log_time=now_ns,
            )
            self.published += 2
        for i, a in frame["agents"].items():
            ch = self.series[i]
            if ch.has_sinks():
                ch.log(_json_safe(a), log_time=now_ns)
                self.published += 1
        if self.health_channel.has_sinks():
            body = {
                "t": frame["t"],
                "agents": model.health_rows(frame),
                "viewer": self.counters(),
            }
            self.health_channel.log(_json_safe(body), log_time=now_ns)
            self.published += 1

    def _forward(self, now_ns: int) -> None:
        """The recorder's topics: the latest of each per-step key, every health, rejection and
        liveliness change (what came in since the last frame)."""
        model = self.model
        latest, model.latest = model.latest, {}
        for key, (kind, ident, f) in latest.items():
            ch = self._raw_channel(key, kind)
            if not ch.has_sinks():
                continue
            body: dict[str, Any] = {"sender": ident, "seq": f[0], "stamp": f[1], "step": f[2]}
            if kind == KIND_STATE:
                body["x"], body["nu"] = list(f[3]), list(f[4])
            else:
                body["y" if kind == KIND_REF else "u"] = list(f[3])
            ch.log(body, log_time=now_ns)
            self.published += 1
        for i, q in model.meas.items():
            ch = self._raw[keys.plant_meas(self.ns, i)]
            if q and ch.has_sinks():
                f = model.decoder.parse_meas(q[-1], i)
                if f is not None:
                    ch.log(
                        {"sender": i, "seq": f[0], "stamp": f[1], "step": f[2], "x": list(f[3])},
                        log_time=now_ns,
                    )
                    self.published += 1
        health, model.health_out = model.health_out, []
        for key, body in health:
            if key.startswith(f"{self.ns}/agent/"):
                ch = self._raw_channel(key, KIND_HEALTH)
                if ch.has_sinks():
                    ch.log(_json_safe(body), log_time=now_ns)
                    self.published += 1
        rejected, model.rejected_out = model.rejected_out, []
        for body in rejected:
            self.rejected_channel.log(body, log_time=now_ns)
        changes, model.liveliness_out = model.liveliness_out, []
        for body in changes:
            self.liveliness_channel.log(body, log_time=now_ns)

    def _publish_logs(self, now_ns: int) -> None:
        from foxglove.messages import Log, Timestamp

        lines = self.logs.poll()
        if not lines or not self.log_channel.has_sinks():
            return
        stamp = Timestamp(sec=now_ns // 1_000_000_000, nsec=now_ns % 1_000_000_000)
        for name, text in lines:
            self.log_channel.log(
                Log(timestamp=stamp, level=_log_level(text), message=text, name=name),
                log_time=now_ns,
            )
            self.log_lines += 1

    # -- lifecycle -----------------------------------------------------------------------

    def counters(self) -> dict[str, Any]:
        m = self.model
        return {
            "frames": self.frames,
            "received": m.received,
            "rejected": m.rejected,
            "rejected_by_reason": {k: v for k, v in m.decoder.rejected.items() if v},
            "other_keys": m.other,
            "published": self.published,
            "log_lines": self.log_lines,
            "errors": self.errors,
            "last_error": self.last_error,
            "rate_hz": self.rate_hz,
            "port": self.port,
        }

    def close(self) -> dict[str, Any]:
        self._stop.set()
        self._thread.join(timeout=5.0)
        for entity in (self._ring, self._watcher):
            if entity is not None:
                try:
                    entity.undeclare()
                except Exception:  # already gone with the session
                    pass
        try:
            self.server.stop()
        except Exception:  # stopping twice
            pass
        return self.counters()

    def __enter__(self) -> Viewer:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


def _json_safe(v: Any) -> Any:
    """JSON has no NaN/inf: non-finite numbers become null."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {str(k): _json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_safe(x) for x in v]
    return v


def _dumps(v: Any) -> str:
    import json

    return json.dumps(v, separators=(",", ":"))


_NUMS = {"type": "array", "items": {"type": ["number", "null"]}}
_SERIES_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "swarm.ViewAgent",
    "description": "one agent at one plant sample: where it is, its slot, its errors and inputs",
    "type": "object",
    "properties": {
        "id": {"type": "integer"},
        "t": {"type": "number", "description": "plant sample time, swarm time (s)"},
        "step": {"type": "integer"},
        "position": {**_NUMS, "description": "scene position (x, y, z); metres for vehicles"},
        "slot": {**_NUMS, "description": "formation slot: leader + offset, scene coordinates"},
        "y": {**_NUMS, "description": "output per axis (plant's true state)"},
        "y0": {**_NUMS, "description": "leader's output per axis at t"},
        "tracking_error": {**_NUMS, "description": "y - offset - y0 per axis"},
        "tracking_error_norm": {"type": ["number", "null"]},
        "consensus_error": {**_NUMS, "description": "(15) on offset-free outputs"},
        "consensus_error_norm": {"type": ["number", "null"]},
        "u": {**_NUMS, "description": "latest command per axis"},
        "nu": {**_NUMS, "description": "f + g u(prev) + d_hat per axis, from the state"},
        "state_age": {"type": ["number", "null"], "description": "t - its latest state stamp"},
        "holding": {"type": "boolean"},
        "health": {"type": "object", "additionalProperties": {"type": "number"}},
    },
}
_HEALTH_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "swarm.ViewHealth",
    "description": "one row per agent for a Table panel, and the viewer's own counters",
    "type": "object",
    "properties": {
        "t": {"type": "number"},
        "agents": {"type": "array", "items": {"type": "object"}},
        "viewer": {"type": "object"},
    },
}


# -- the layout -------------------------------------------------------------------------------


def build_layout(ns: str = keys.DEFAULT_NS, agent_ids: tuple[int, ...] = (1, 2, 3, 4)) -> str:
    """The shipped Foxglove layout (``tools/foxglove_layout.json``), made with the SDK's own
    layout types (``foxglove.layouts``): a 3-D panel on the scene, plots of the per-agent
    series, a health table, the log, and the raw measurements (docs/viewer.md)."""
    import foxglove.layouts as fl

    def series(path: str, label: str) -> Any:
        return fl.PlotSeries(value=path, label=label)

    def plot(title: str, field_path: str) -> Any:
        paths = [
            series(f"/{view_topic(ns, f'agent/{i}')}.{field_path}", f"agent {i}") for i in agent_ids
        ]
        return fl.PlotPanel(title=title, config=fl.PlotConfig(paths=paths, show_legend=True))

    scene = fl.ThreeDeePanel(
        title="swarm: agents, slots, leader, links",
        config=fl.ThreeDeeConfig(
            follow_tf=FRAME_ID,
            topics={
                f"/{view_topic(ns, 'scene')}": fl.BaseRendererSceneUpdateTopicSettings(visible=True)
            },
        ),
    )
    plots = fl.SplitContainer(
        direction="column",
        items=[
            fl.SplitItem(content=plot("tracking error |y - offset - y0|", "tracking_error_norm")),
            fl.SplitItem(content=plot("consensus error |e|", "consensus_error_norm")),
            fl.SplitItem(content=plot("u (axis 0)", "u[0]")),
            fl.SplitItem(content=plot("nu = f + g u + d_hat (axis 0)", "nu[0]")),
        ],
    )
    health = fl.TablePanel(
        title="health", config=fl.TableConfig(topic_path=f"/{view_topic(ns, 'health')}.agents")
    )
    logs = fl.LogPanel(title="log", config=fl.LogConfig(topic_to_render=f"/{ns}/_log"))
    raw = fl.RawMessagesPanel(
        title="rejected", config=fl.RawMessagesConfig(topic_path=f"/{ns}/{REJECTED_TOPIC}")
    )
    layout = fl.Layout(
        content=fl.SplitContainer(
            direction="row",
            items=[
                fl.SplitItem(
                    proportion=3,
                    content=fl.SplitContainer(
                        direction="column",
                        items=[
                            fl.SplitItem(proportion=2, content=scene),
                            fl.SplitItem(
                                content=fl.TabContainer(
                                    tabs=[
                                        fl.TabItem(title="health", content=health),
                                        fl.TabItem(title="log", content=logs),
                                        fl.TabItem(title="rejected", content=raw),
                                    ]
                                )
                            ),
                        ],
                    ),
                ),
                fl.SplitItem(proportion=2, content=plots),
            ],
        )
    )
    return layout.to_json()


# -- the subcommand ----------------------------------------------------------------------------


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "view",
        help="serve a running swarm live to Foxglove (ws://127.0.0.1:PORT)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_scenario_args(p)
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
        help="Zenoh endpoint to listen on (default: none)",
    )
    p.add_argument("--ns", default=None, help="key namespace (default: the scenario's, or swarm)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help="WebSocket port (0: any free)")
    p.add_argument("--host", default="127.0.0.1", help="WebSocket address (default 127.0.0.1)")
    p.add_argument(
        "--rate", type=float, default=DEFAULT_RATE_HZ, help="frames per second (default 30)"
    )
    p.add_argument("--logs", default=None, metavar="DIR", help="serve the *.log lines in DIR")
    p.add_argument(
        "--duration",
        type=float,
        default=None,
        help="stop after S seconds (default: until "
        "SIGINT/SIGTERM, or every plant and agent has gone)",
    )
    p.add_argument(
        "--secure",
        default=None,
        metavar="DIR",
        help="mutual TLS with the certificates in DIR (`swarm certs DIR`): connect to the hub "
        "(--connect tls/HOST:PORT) as a client with the viewer's certificate, which may read "
        "the whole namespace and publish nothing",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    sc = load_scenario(args)
    ns = keys.validate_ns(args.ns or sc.bus.get("ns", keys.DEFAULT_NS))
    stop = threading.Event()
    why = ["signal"]

    def on_signal(signum: int, _frame: object) -> None:
        why[0] = signal.Signals(signum).name
        stop.set()

    extra = downsampling_entries(ns, list(sc.agent_ids), args.rate)
    try:
        config = session_config(args, ns, list(sc.agent_ids), extra, role="viewer")
    except FileNotFoundError as exc:
        print(f"swarm view: error: {exc}", file=sys.stderr)
        return 2
    logs = Path(args.logs) if args.logs else None
    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    cpu0 = os.times()
    try:
        with Bus(config, ns=ns) as bus:
            with Viewer(
                bus, sc, ns, host=args.host, port=args.port, rate_hz=args.rate, logs=logs
            ) as viewer:
                bus.declare_liveliness("viewer", 0)
                print(
                    f"swarm view: {ns}/** live at ws://{args.host}:{viewer.port} "
                    f"({args.rate:g} Hz); Foxglove: open connection, Foxglove WebSocket",
                    file=sys.stderr,
                    flush=True,
                )
                started = time.monotonic()
                seen = False
                while not stop.wait(0.1):
                    if args.duration is not None and time.monotonic() - started >= args.duration:
                        why[0] = "duration"
                        break
                    swarm = any(r in ("plant", "agent") for r, _ in viewer.model.alive)
                    seen = seen or swarm
                    if seen and not swarm:
                        why[0] = "swarm gone"
                        stop.wait(0.5)
                        break
                counters = viewer.close()
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    t = os.times()
    cpu = (t.user - cpu0.user) + (t.system - cpu0.system)
    print(
        f"swarm view: {counters['frames']} frames, {counters['published']} messages, "
        f"{counters['rejected']} rejected, {counters['errors']} errors, "
        f"{counters['received']} received, cpu {cpu:.2f} s "
        f"(stopped by {why[0]})",
        file=sys.stderr,
    )
    return 0
