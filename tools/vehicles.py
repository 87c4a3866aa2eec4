"""Flying vehicles: the agent over MAVLink, the built-in vehicle SITLs, ``swarm run`` with vehicles.

* ``VehicleAgentProcess`` (``swarm agent SCENARIO --id I --mavlink CONN``): one agent whose
  plant is its own multirotor. Before it joins the swarm it connects (``VehicleLink``),
  waits for the EKF origin, optionally arms and takes off (``--arm --takeoff H``; a vehicle
  already flying is taken over as it is) and enters OFFBOARD/GUIDED holding position. Only
  then does it declare its liveliness, so ``swarm run`` starts the swarm clock once every
  vehicle is in the air. Every step (realtime, ``sim.dt``): the vehicle's freshest
  position/velocity in the swarm frame -> ``AgentNode.set_measurement`` (formation offset
  removed) -> ``sense`` (state published) -> ``step_law`` -> ``send_consensus(u)``, or
  ``hold`` when the law holds (leader or every neighbour lost), when the mission is lost
  (no leader reference for ``staleness.leader_timeout``, checked by every agent, not only
  those with b_i > 0: nobody flies a formation around a leader that is gone) or when the
  vehicle's own state is stale. After ``sim.duration`` it flies the direct baseline
  (``vehicles.direct_baseline``: leader + offset streamed as the setpoint, the same
  vehicle measured the same way), lands (unless ``--no-land``) and exits. SIGTERM stops
  streaming: the autopilot's offboard-loss failsafe then acts (docs/field-guide.md).
  It records what the vehicle reported at every step to ``DIR/vehicle-<i>.npz`` and
  publishes it as ``ns/plant/<i>/meas`` (and u as ``ns/plant/<i>/cmd``) for the recorder.
* ``VehicleLauncher`` (``swarm run SCENARIO`` for a scenario with ``[vehicles]``, or with
  ``--vehicles CONN,...``): starts one vehicle SITL per agent (``swarm vehicle``) unless
  ``--vehicles`` names existing ones, then the recorder, the leader and the agents; no
  plant. A failing part does not stop the others (they are in the air): it is named, the
  flight goes on, metrics.json is written and the exit status is 1. metrics.json:
  ``rms_tracking`` = each agent's RMS 3-D formation error (m) from the vehicle's reported
  positions in ``sim.rms_window``; ``rms_direct`` = the same over the direct-baseline window.

Scenario tables (validated here; every error names the key):

``[vehicles]``: ``reference`` = [lat, lon, alt AMSL] of the swarm frame (required),
``autopilot`` ("px4" | "ardupilot", kind of the built-in SITLs), ``takeoff`` (m above home),
``rate_hz`` (setpoint stream), ``direct_baseline`` (bool), ``direct_settle`` (s),
``land`` (bool), ``wind`` ([N, E, D] m/s), ``gust_std`` (m/s), ``physics_hz``,
``connect_timeout`` (s), ``land_timeout`` (s), the link limits ``max_speed_xy``,
``max_speed_up``, ``max_speed_down``, ``max_accel``, ``fence_min``/``fence_max`` ([E, N, U] m).

Per agent ``vehicle = {...}``: ``autopilot``, ``home`` ([lat, lon, alt]), ``seed``, ``wind``,
``gust_std``, ``conn`` (its connection string when no ``--vehicles`` is given), ``origin_enu``
(configured EKF origin in the swarm frame, no GPS). Per agent ``offset`` = [E, N, U] m.

``[formation]``: ``max_rms`` (m) and ``max_ratio_direct``: acceptance limits reported as
``formation_ok`` in metrics.json. ``abort_error`` (m, default 10), ``abort_after`` (s, 1)
and ``abort_limited`` (s, 5): an agent whose vehicle is farther than ``abort_error`` from
its slot for ``abort_after`` s, or whose law asks for more than the reference's limits at
every step for ``abort_limited`` s, stops flying the formation and holds; metrics.json
names it in ``formation_faults`` and says ``diverged: true``.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import select
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from bus import keys
from bus.codec import encode_cmd, encode_meas
from bus.faults import FaultPlan
from bus.frames import SwarmFrame
from bus.messages import SeqCounter
from bus.neighbours import LeaderTable
from bus.transport import Bus
from sitl.metrics import DIVERGENCE_BOUND, compute_metrics, window_mask
from sitl.scenario import Scenario, ScenarioError

from .common import free_port
from .processes import (
    EXIT_OK,
    EXIT_STOPPED,
    PARENT_ENV,
    AgentProcess,
    ProcessOptions,
    die_with_parent,
)

if TYPE_CHECKING:  # pymavlink is imported where a vehicle is flown: every `swarm agent`
    # process defines the vehicle flags (add_agent_args), few fly one.
    from bus.mavlink_adapter import LinkLimits, VehicleLink
    from bus.reference_trajectory import ReferenceLimits

log = logging.getLogger("swarm.vehicles")

AUTOPILOTS = ("px4", "ardupilot")
EXIT_VEHICLE = 5  # the vehicle could not be connected, armed, taken off or landed
RECORD_NAME = "vehicle-{id}.npz"
STAGE_NAME = "vehicle-{id}.stage"  # the agent's last readiness stage, for swarm run's display
VEHICLE_KEYS = {
    "reference",
    "autopilot",
    "takeoff",
    "rate_hz",
    "direct_baseline",
    "direct_settle",
    "land",
    "wind",
    "gust_std",
    "physics_hz",
    "connect_timeout",
    "land_timeout",
    "max_speed_xy",
    "max_speed_up",
    "max_speed_down",
    "max_accel",
    "max_accel_z",
    "fence_min",
    "fence_max",
    "mapping",
    "feedback",
    "lead",
    "leash",
}
AGENT_VEHICLE_KEYS = {"autopilot", "home", "seed", "wind", "gust_std", "conn", "origin_enu"}
FORMATION_KEYS = {"max_rms", "max_ratio_direct", "abort_error", "abort_after", "abort_limited"}

# What a vehicle did at a step (the ``mode`` column of vehicle-<i>.npz).
FLYING, LAW_HOLD, MISSION_HOLD, STALE_HOLD, DIRECT, FAULT_HOLD = 0, 1, 2, 3, 4, 5
NO_DATA = -1
WARMUP_MAX_S = 1.0  # longest wait for every neighbour's first state before flying anyway
MODE_NAMES = {
    FLYING: "consensus",
    LAW_HOLD: "law hold",
    MISSION_HOLD: "mission hold",
    STALE_HOLD: "vehicle state stale",
    DIRECT: "direct baseline",
    FAULT_HOLD: "formation fault hold",
    NO_DATA: "no data",
}


# -- the scenario's vehicle tables ------------------------------------------------------------


@dataclass(frozen=True)
class VehicleSpec:
    """One agent's vehicle: the kind of its built-in SITL, where it stands, its connection."""

    agent_id: int
    autopilot: str
    home: tuple[float, float, float] | None
    seed: int
    wind: tuple[float, float, float]
    gust_std: float
    conn: str | None = None
    origin_enu: tuple[float, float, float] | None = None


@dataclass(frozen=True)
class VehiclePlan:
    """The ``[vehicles]`` and ``[formation]`` tables and every agent's ``vehicle``, validated."""

    reference: tuple[float, float, float]
    takeoff_m: float
    rate_hz: float
    direct_baseline: bool
    direct_settle_s: float
    land: bool
    physics_hz: float
    connect_timeout_s: float
    land_timeout_s: float
    limits: LinkLimits
    reference_limits: ReferenceLimits
    vehicles: dict[int, VehicleSpec]
    offsets: dict[int, tuple[float, float, float]]
    max_rms: float | None = None
    max_ratio_direct: float | None = None
    raw_limits: dict[str, Any] = field(default_factory=dict)
    mapping: str = "reference"
    feedback: float = 0.0
    lead_s: float = 0.0
    abort_error_m: float = 10.0
    abort_after_s: float = 1.0
    abort_limited_s: float = 5.0

    def frame(self) -> SwarmFrame:
        return SwarmFrame(*self.reference)


def _where_num(where: str, v: Any, positive: bool = False, minimum: float | None = None) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise ScenarioError(f"{where} must be a finite number, got {v!r}")
    if positive and not v > 0:
        raise ScenarioError(f"{where} must be > 0, got {v!r}")
    if minimum is not None and v < minimum:
        raise ScenarioError(f"{where} must be >= {minimum:g}, got {v!r}")
    return float(v)


def _triple(where: str, v: Any) -> tuple[float, float, float]:
    if not isinstance(v, list) or len(v) != 3:
        raise ScenarioError(f"{where} must be a list of 3 numbers, got {v!r}")
    a, b, c = (_where_num(f"{where}[{k}]", x) for k, x in enumerate(v))
    return a, b, c


def _bool(where: str, v: Any) -> bool:
    if not isinstance(v, bool):
        raise ScenarioError(f"{where} must be true or false, got {v!r}")
    return v


def _table(where: str, v: Any) -> dict[str, Any]:
    if not isinstance(v, dict):
        raise ScenarioError(f"{where} must be a table, got {v!r}")
    return v


def _unknown(where: str, table: Mapping[str, Any], known: set[str]) -> None:
    bad = sorted(set(table) - known)
    if bad:
        raise ScenarioError(f"{where}: unknown key(s) {bad}; known: {sorted(known)}")


def has_vehicles(sc: Scenario) -> bool:
    """Whether the scenario flies vehicles (it has a ``[vehicles]`` table)."""
    return "vehicles" in sc.raw


def vehicle_plan(sc: Scenario) -> VehiclePlan:
    """Validate the vehicle tables of a scenario; raises ``ScenarioError`` naming the key."""
    if (sc.n, sc.m) != (2, 3):
        raise ScenarioError(
            f"vehicles: the MAVLink agent flies m = 3 axes of order n = 2 (x = [position, "
            f"velocity] per axis, u = acceleration); this scenario has n = {sc.n}, m = {sc.m}"
        )
    vt = _table("[vehicles]", sc.raw.get("vehicles", {}))
    _unknown("vehicles", vt, VEHICLE_KEYS)
    if "reference" not in vt:
        raise ScenarioError(
            "vehicles.reference = [lat, lon, alt] is required: the origin of the swarm frame"
        )
    reference = _triple("vehicles.reference", vt["reference"])
    try:
        SwarmFrame(*reference)
    except ValueError as exc:
        raise ScenarioError(f"vehicles.reference: {exc}") from exc
    default_ap = vt.get("autopilot", "px4")
    if default_ap not in AUTOPILOTS:
        raise ScenarioError(f"vehicles.autopilot must be one of {AUTOPILOTS}, got {default_ap!r}")
    wind = _triple("vehicles.wind", vt.get("wind", [0.0, 0.0, 0.0]))
    gust = _where_num("vehicles.gust_std", vt.get("gust_std", 0.0), minimum=0.0)
    rate_hz = _where_num("vehicles.rate_hz", vt.get("rate_hz", 1.0 / sc.dt), positive=True)
    if rate_hz < 2.5:
        raise ScenarioError("vehicles.rate_hz must be >= 2.5 (PX4 leaves OFFBOARD below 2 Hz)")
    limit_keys = ("max_speed_xy", "max_speed_up", "max_speed_down", "max_accel")
    limits_kw: dict[str, Any] = {
        k: _where_num(f"vehicles.{k}", vt[k], positive=True) for k in limit_keys if k in vt
    }
    if ("fence_min" in vt) != ("fence_max" in vt):
        raise ScenarioError("vehicles: give both fence_min and fence_max, or neither")
    if "fence_min" in vt:
        limits_kw["fence_min_enu"] = _triple("vehicles.fence_min", vt["fence_min"])
        limits_kw["fence_max_enu"] = _triple("vehicles.fence_max", vt["fence_max"])
    from bus.mavlink_adapter import MAPPINGS, LinkLimits
    from bus.reference_trajectory import ReferenceLimits

    try:
        limits = LinkLimits(**limits_kw)
        reference_limits = ReferenceLimits(
            max_accel_xy=limits.max_accel,
            max_accel_z=_where_num(
                "vehicles.max_accel_z", vt.get("max_accel_z", 1.0), positive=True
            ),
            max_speed_xy=limits.max_speed_xy,
            max_speed_up=limits.max_speed_up,
            max_speed_down=limits.max_speed_down,
            leash_m=_where_num("vehicles.leash", vt.get("leash", 2.0), positive=True),
            fence_min_enu=limits.fence_min_enu,
            fence_max_enu=limits.fence_max_enu,
        )
    except ValueError as exc:
        raise ScenarioError(f"vehicles: {exc}") from exc
    mapping = vt.get("mapping", "reference")
    if mapping not in MAPPINGS:
        raise ScenarioError(f"vehicles.mapping must be one of {MAPPINGS}, got {mapping!r}")
    feedback = _where_num("vehicles.feedback", vt.get("feedback", 0.0), minimum=0.0)
    if feedback > 1.0:
        raise ScenarioError(f"vehicles.feedback must be in [0, 1], got {feedback!r}")
    lead_s = _where_num("vehicles.lead", vt.get("lead", 0.0), minimum=0.0)
    if lead_s > 0.5:
        raise ScenarioError(f"vehicles.lead must be in [0, 0.5] s, got {lead_s!r}")

    specs: dict[int, VehicleSpec] = {}
    offsets: dict[int, tuple[float, float, float]] = {}
    for a in sc.agents:
        where = f"agent {a.id}"
        offsets[a.id] = _triple(f"{where}: offset", a.extra.get("offset", [0.0, 0.0, 0.0]))
        t = _table(f"{where}: vehicle", a.extra.get("vehicle", {}))
        _unknown(f"{where}: vehicle", t, AGENT_VEHICLE_KEYS)
        ap = t.get("autopilot", default_ap)
        if ap not in AUTOPILOTS:
            raise ScenarioError(
                f"{where}: vehicle.autopilot must be one of {AUTOPILOTS}, got {ap!r}"
            )
        seed = t.get("seed", a.id)
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ScenarioError(f"{where}: vehicle.seed must be an int >= 0, got {seed!r}")
        conn = t.get("conn")
        if conn is not None and (not isinstance(conn, str) or not conn):
            raise ScenarioError(f"{where}: vehicle.conn must be a connection string, got {conn!r}")
        home = _triple(f"{where}: vehicle.home", t["home"]) if "home" in t else None
        if home is not None and not (abs(home[0]) <= 89.0 and abs(home[1]) <= 180.0):
            raise ScenarioError(f"{where}: vehicle.home must be [lat, lon, alt], got {home!r}")
        origin = t.get("origin_enu")
        specs[a.id] = VehicleSpec(
            agent_id=a.id,
            autopilot=ap,
            home=home,
            seed=seed,
            wind=_triple(f"{where}: vehicle.wind", t["wind"]) if "wind" in t else wind,
            gust_std=_where_num(f"{where}: vehicle.gust_std", t.get("gust_std", gust), minimum=0),
            conn=conn,
            origin_enu=None if origin is None else _triple(f"{where}: vehicle.origin_enu", origin),
        )

    ft = _table("[formation]", sc.raw.get("formation", {}))
    _unknown("formation", ft, FORMATION_KEYS)
    max_rms = ft.get("max_rms")
    ratio = ft.get("max_ratio_direct")
    abort_error = _where_num("formation.abort_error", ft.get("abort_error", 10.0), positive=True)
    abort_after = _where_num("formation.abort_after", ft.get("abort_after", 1.0), minimum=0.0)
    abort_limited = _where_num(
        "formation.abort_limited", ft.get("abort_limited", 5.0), positive=True
    )
    return VehiclePlan(
        reference=reference,
        takeoff_m=_where_num("vehicles.takeoff", vt.get("takeoff", 5.0), positive=True),
        rate_hz=rate_hz,
        direct_baseline=_bool("vehicles.direct_baseline", vt.get("direct_baseline", True)),
        direct_settle_s=_where_num(
            "vehicles.direct_settle", vt.get("direct_settle", 3.0), minimum=0
        ),
        land=_bool("vehicles.land", vt.get("land", True)),
        physics_hz=_where_num("vehicles.physics_hz", vt.get("physics_hz", 200.0), positive=True),
        connect_timeout_s=_where_num(
            "vehicles.connect_timeout", vt.get("connect_timeout", 120.0), positive=True
        ),
        land_timeout_s=_where_num(
            "vehicles.land_timeout", vt.get("land_timeout", 60.0), positive=True
        ),
        limits=limits,
        reference_limits=reference_limits,
        vehicles=specs,
        offsets=offsets,
        max_rms=None if max_rms is None else _where_num("formation.max_rms", max_rms, True),
        max_ratio_direct=None
        if ratio is None
        else _where_num("formation.max_ratio_direct", ratio, positive=True),
        raw_limits=limits_kw,
        mapping=mapping,
        feedback=feedback,
        lead_s=lead_s,
        abort_error_m=abort_error,
        abort_after_s=abort_after,
        abort_limited_s=abort_limited,
    )


def direct_steps(sc: Scenario, plan: VehiclePlan) -> int:
    """Steps of the direct baseline: the settle time plus a window as long as the RMS window."""
    if not plan.direct_baseline:
        return 0
    w0, w1 = sc.rms_window
    return int(round((plan.direct_settle_s + (w1 - w0)) / sc.dt))


def direct_window(sc: Scenario, plan: VehiclePlan) -> tuple[float, float]:
    t0 = sc.duration + plan.direct_settle_s
    return t0, t0 + (sc.rms_window[1] - sc.rms_window[0])


# -- the agent on a vehicle -------------------------------------------------------------------


@dataclass(frozen=True)
class Flight:
    """How one agent flies its vehicle: where it is, and whether it arms, takes off and lands."""

    conn: str
    arm: bool = False
    takeoff_m: float | None = None  # None: the scenario's vehicles.takeoff
    land: bool = True


class FlightRecord:
    """What the vehicle reported at every step, preallocated (one row per step)."""

    def __init__(self, rows: int) -> None:
        self.t = np.full(rows, np.nan)
        self.stamp = np.full(rows, np.nan)  # swarm time of the vehicle's sample
        self.pos = np.full((rows, 3), np.nan)  # swarm ENU, m
        self.vel = np.full((rows, 3), np.nan)
        self.u = np.full((rows, 3), np.nan)  # commanded acceleration (consensus or baseline)
        self.mode = np.full(rows, NO_DATA, dtype=np.int8)
        self.ref_stamp = np.full(rows, np.nan)  # stamp of the freshest leader reference

    def save(self, path: Path, **meta: Any) -> None:
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez(
            tmp,
            t=self.t,
            stamp=self.stamp,
            pos=self.pos,
            vel=self.vel,
            u=self.u,
            mode=self.mode,
            ref_stamp=self.ref_stamp,
            meta=json.dumps(meta),
        )
        tmp.replace(path)


class VehicleAgentProcess(AgentProcess):
    """One agent flying its own vehicle over MAVLink (see the module docstring)."""

    def __init__(
        self,
        sc: Scenario,
        agent_id: int,
        opts: ProcessOptions,
        flight: Flight,
        faults: FaultPlan | None = None,
    ) -> None:
        if opts.mode != "realtime":
            raise ValueError("vehicles fly in realtime: pass --mode realtime (swarm run does)")
        super().__init__(sc, agent_id, opts, faults)
        self.plan = vehicle_plan(sc)
        self.flight = flight
        self.spec = self.plan.vehicles[agent_id]
        self.offset = list(self.plan.offsets[agent_id])
        self.reference = sc.leader()
        self.mission = LeaderTable(sc.n, sc.m)  # every agent watches the leader's liveness
        self.direct_steps = direct_steps(sc, self.plan)
        self.zero_u = [0.0] * sc.m
        self.record = FlightRecord(self.steps + self.direct_steps)
        self.link: VehicleLink | None = None
        self.autopilot: str | None = None
        self.pub_meas: Any = None
        self.meas_seq = SeqCounter()
        self.cmd_seq = SeqCounter()
        self.t0_ns: int | None = None
        self.clock: Callable[[], int] = time.monotonic_ns
        self.events: list[dict[str, Any]] = []
        self.landed: bool | None = None
        self._mode = NO_DATA
        self._warmed = False
        self.fault: str | None = None  # why the formation was abandoned, if it was
        self._stages: set[str] = set()
        self.max_error = 0.0
        self._ref9 = [0.0] * 9
        self._error_high_since: float | None = None
        self._limited_since: float | None = None
        self.counters.update(
            {
                "warmup_steps": 0,
                "consensus_steps": 0,
                "consensus_refused": 0,
                "law_hold_steps": 0,
                "mission_hold_steps": 0,
                "stale_hold_steps": 0,
                "direct_steps": 0,
                "limited_steps": 0,
                "fault_hold_steps": 0,
                "formation_faults": 0,
            }
        )

    # -- bus ---------------------------------------------------------------------------------

    def peers(self) -> list[tuple[str, int | None]]:
        return [*(("agent", j) for j in self.neighbours), ("leader", 0)]

    def subscribe(self, bus: Bus) -> None:
        put, ns, i = self.inbox.put, self.ns, self.id
        for j in self.neighbours:
            bus.subscribe(keys.agent_state(ns, j), lambda _k, p, j=j: put("state", j, p))
        bus.subscribe(keys.leader_ref(ns), lambda _k, p: put("ref", 0, p))
        self.pub_state = bus.publisher(keys.agent_state(ns, i))
        self.pub_health = bus.publisher(keys.agent_health(ns, i))
        # The vehicle is this agent's plant: what it reports is the recording's ground truth.
        self.pub_meas = bus.publisher(keys.plant_meas(ns, i))
        self.pub_cmd = bus.publisher(keys.plant_cmd(ns, i))

    # -- lifecycle ---------------------------------------------------------------------------

    def main(self) -> int:
        die_with_parent()
        if self.opts.rt_priority:
            # Before the link's threads start, so they inherit it: a starved receive thread
            # is a stale vehicle state.
            self._go_realtime(self.opts.rt_priority)
        with self.stop:
            code = self._prepare()
            if code == EXIT_OK:
                code = super().main()
            else:
                self._write_report(code)
                log.error("%s: exit %d: %s", self.name, code, self.exit_reason)
            if self.link is not None:
                code = self._land_and_close(code)
        return code

    def _event(self, what: str, **info: Any) -> None:
        self.events.append({"event": what, "wall": time.time(), **info})
        log.info("agent %d: %s %s", self.id, what, info or "")

    def _fail(self, reason: str, code: int = EXIT_VEHICLE) -> int:
        self.exit_reason = reason
        self._stage(f"failed: {reason}")
        return code

    def _stage(self, stage: str) -> None:
        """A readiness stage reached: logged once, and written where ``swarm run`` shows it."""
        if stage in self._stages:
            return
        self._stages.add(stage)
        self._event("vehicle", stage=stage)
        if self.opts.out is None:
            return
        from .common import out_dir

        path = out_dir(self.opts.out) / "logs" / STAGE_NAME.format(id=self.id)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(stage + "\n")
        except OSError:
            pass  # progress display only

    def _prepare(self) -> int:
        """Connect, wait for the origin, arm and take off if asked, then OFFBOARD/GUIDED hold."""
        from bus.mavlink_adapter import VehicleLink, VehicleLinkError

        plan, flight = self.plan, self.flight
        try:
            self.link = VehicleLink(
                flight.conn,
                plan.frame(),
                rate_hz=plan.rate_hz,
                limits=plan.limits,
                origin_enu=self.spec.origin_enu,
                name=f"agent{self.id}",
                mapping=plan.mapping,
                feedback=plan.feedback,
                lead_s=plan.lead_s,
                reference_limits=plan.reference_limits,
            )
        except VehicleLinkError as exc:
            return self._fail(str(exc))
        link = self.link
        timeout = plan.connect_timeout_s
        deadline = time.monotonic() + timeout
        try:
            self.autopilot = link.wait_connected(timeout)
            ground = link.wait_ready(
                max(1.0, deadline - time.monotonic()),
                on_progress=lambda stage, _s: self._stage(stage),
            )
            status = link.status()
            flying = status.armed and (status.relative_alt_m or 0.0) > 0.5
            self._event("connected", autopilot=self.autopilot, conn=flight.conn, flying=flying)
            if self.stop.is_set():
                return self._fail("stopped before take-off", EXIT_STOPPED)
            if not flying:
                if not flight.arm:
                    return self._fail(
                        f"vehicle on {flight.conn} is not flying (armed {status.armed}, "
                        f"{status.relative_alt_m} m above home): pass --arm (and --takeoff H) "
                        "to arm and take off, or take off by hand first"
                    )
                height = flight.takeoff_m if flight.takeoff_m is not None else plan.takeoff_m
                z0 = float(ground.pos_enu[2])
                # Arm only once the autopilot says it is ready; a temporary refusal (an
                # estimate still settling) is retried until the connect time-out.
                link.wait_armable(max(1.0, deadline - time.monotonic()))
                self._stage("ready to arm")
                if self.autopilot == "ardupilot":
                    link.set_mode("GUIDED")
                link.arm(retry_s=max(0.0, deadline - time.monotonic()))
                self._stage("armed")
                link.takeoff(height)
                self._event("take-off", height=height)
                link.wait_until(
                    lambda s: (
                        self.stop.is_set()
                        or (s.pos_enu[2] - z0 > height - 0.2 and abs(s.vel_enu[2]) < 0.3)
                    ),
                    timeout + 3.0 * height,
                    f"take-off to {height:g} m",
                )
                if self.stop.is_set():
                    return self._fail("stopped during take-off", EXIT_STOPPED)
                self._stage("airborne")
            link.start_offboard()
            self._event("offboard", mode=link.status().mode)
        except VehicleLinkError as exc:
            return self._fail(f"vehicle on {flight.conn}: {exc}")
        return EXIT_OK

    def _land_and_close(self, code: int) -> int:
        from bus.mavlink_adapter import VehicleLinkError

        link = self.link
        assert link is not None
        try:
            if code == EXIT_STOPPED or not self.flight.land or self.autopilot is None:
                # Stop streaming: the autopilot's offboard-loss failsafe takes over.
                return code
            if not link.status().armed:
                self.landed = True
                return code
            link.land()
            self._event("land")
            deadline = time.monotonic() + self.plan.land_timeout_s
            while link.status().armed and time.monotonic() < deadline:
                if self.stop.is_set():
                    return EXIT_STOPPED
                time.sleep(0.05)
            self.landed = not link.status().armed
            if not self.landed:
                self.exit_reason = (
                    f"not landed (disarmed) {self.plan.land_timeout_s:g} s after LAND"
                )
                code = EXIT_VEHICLE if code == EXIT_OK else code
            else:
                self._event("landed")
        except VehicleLinkError as exc:
            self.exit_reason = f"landing: {exc}"
            code = EXIT_VEHICLE if code == EXIT_OK else code
        finally:
            link.close()
            self._write_report(code)
        return code

    # -- the flight --------------------------------------------------------------------------

    def swarm_now(self) -> float:
        assert self.t0_ns is not None
        return (self.clock() - self.t0_ns) * 1e-9

    def run_realtime(self, bus: Bus, t0_ns: int, clock: Callable[[], int]) -> int:
        self.t0_ns, self.clock = t0_ns, clock
        phase_ns = round(self.opts.phase_s * 1e9)
        loop, k0, start_ns = self.start_realtime(t0_ns, phase_ns, clock)
        self._event("formation", t0_ns=t0_ns, k0=k0)

        def formation_step(k_loop: int, _deadline: float) -> bool:
            k = k0 + k_loop
            if k >= self.steps:
                return False
            self._formation_step(k)
            self._maybe_health(k)
            return k < self.steps - 1

        loop.run(formation_step, stop=self.stop.event, start_ns=start_ns)
        if self.stop.is_set():
            return self._stopped_or(EXIT_STOPPED, f"stopped at step {self.step}")
        if self.direct_steps:
            self._event("direct baseline")
            kd0 = max(self.step + 1, self.steps)
            period = loop.period_ns

            def direct_step(k_loop: int, _deadline: float) -> bool:
                k = kd0 + k_loop
                if k >= self.steps + self.direct_steps:
                    return False
                self._direct_step(k)
                self._maybe_health(k)
                return True

            loop.run(direct_step, stop=self.stop.event, start_ns=start_ns + kd0 * period)
            if self.stop.is_set():
                return self._stopped_or(EXIT_STOPPED, f"stopped at step {self.step}")
        self.exit_reason = "done"
        return EXIT_OK

    def _drain(self, t: float) -> None:
        node = self.node
        for kind, sender, payload in self.inbox.take():
            if kind == "state":
                node.receive_state(sender, payload, t)
            else:
                self.mission.offer(payload, t)
                if self.hears_leader:
                    node.receive_ref(payload, t)
        node.deliver(t)

    def _sample(self, k: int, t: float) -> Any:
        """The vehicle's freshest state, recorded and published; None if it is stale."""
        assert self.link is not None
        s = self.link.state()
        rec = self.record
        rec.t[k] = t
        if s is None:
            return None
        stamp = self.swarm_now() - s.age
        rec.stamp[k] = stamp
        rec.pos[k] = s.pos_enu
        rec.vel[k] = s.vel_enu
        x = s.axis_major()
        self.pub_meas.put(encode_meas(self.id, self.meas_seq.next(), stamp, k, x))
        if s.age > self.node.policy.measurement_hold:
            return None
        return s

    def _set_mode(self, k: int, t: float, mode: int, reason: str = "") -> None:
        self.record.mode[k] = mode
        if mode != self._mode:
            self._event(MODE_NAMES[mode], t=t, step=k, reason=reason)
            self._mode = mode

    def _formation_step(self, k: int) -> None:
        link, node, c = self.link, self.node, self.counters
        assert link is not None
        t = k * self.dt
        self._drain(t)
        mslot = self.mission.slot
        self.record.ref_stamp[k] = mslot.stamp if mslot.valid else np.nan
        s = self._sample(k, t)
        self.step = k
        if s is None:
            c["stale_hold_steps"] += 1
            if node.meas_step >= 0:
                node.controller.hold(t)  # resume from a clean law, as after any hold
            link.hold("vehicle state stale")
            self._set_mode(k, t, STALE_HOLD, "vehicle state stale")
            return
        mission_ok = mslot.valid and t - mslot.stamp <= node.policy.leader_timeout
        # The formation is judged against the leader only while there is one: with the
        # mission lost the vehicles hold, and their distance to where the leader would be
        # says nothing about the formation.
        if self.fault is not None or (mission_ok and self._formation_fault(t, s)):
            # The formation was abandoned: the vehicle holds where it is for the rest of
            # the window instead of being flown into its limits.
            c["fault_hold_steps"] += 1
            link.hold(f"formation fault: {self.fault}")
            u = node.controller.hold(t)
            self._set_mode(k, t, FAULT_HOLD, self.fault or "")
            self.record.u[k] = u
            self.pub_cmd.put(encode_cmd(self.id, self.cmd_seq.next(), t, k, list(u)))
            return
        # What the law flies on: the reference trajectory the vehicle follows, blended with
        # the vehicle's state by vehicles.feedback (bus.reference_trajectory); with
        # mapping = "state" the vehicle's own, with its sample time in swarm time.
        law = link.law_state()
        if law is None:
            law = s
        node.set_measurement(law.axis_major(), t - law.age, k)
        # The one agent step (bus.agent_step): deliver, the measurement policy, sense and the
        # state on the wire (bus.state_every); its cmd comes back to _put_cmd, u goes below.
        if self.agent.sense(k, t) < 0:  # older than staleness.measurement_timeout
            c["stale_hold_steps"] += 1
            link.hold("vehicle state stale")
            self._set_mode(k, t, STALE_HOLD, "vehicle state stale")
            u = node.controller.u
            self.record.u[k] = u
            self.pub_cmd.put(encode_cmd(self.id, self.cmd_seq.next(), t, k, list(u)))
            return
        if not self._warm(t):
            # Start the law only once every input is there: a neighbour appearing in the
            # first steps is a jump in the consensus error that the sliding variable sees.
            u = node.controller.hold(t)
            c["warmup_steps"] += 1
            link.hold("waiting for the first state of every neighbour")
            self._set_mode(k, t, LAW_HOLD, "warm-up")
        elif not mission_ok:
            u = node.controller.hold(t)  # the law's integrators stop with the vehicle
            c["mission_hold_steps"] += 1
            link.hold("no leader reference (mission lost)")
            self._set_mode(k, t, MISSION_HOLD, "no leader reference")
        else:
            holds = node.hold_steps
            faults = node.controller.numeric_faults
            zeroed = c["cmd_invalid_zeroed"]
            self.agent.act(k, t)  # the staleness policy, the law and the one check of u
            u = node.controller.u if c["cmd_invalid_zeroed"] == zeroed else self.zero_u
            if node.hold_steps != holds or node.controller.numeric_faults != faults:
                c["law_hold_steps"] += 1
                link.hold("consensus inputs stale")
                self._set_mode(k, t, LAW_HOLD, "consensus inputs stale")
            elif link.send_consensus(u):
                c["consensus_steps"] += 1
                # The reference flies u within the autopilot's limits: the law's observer
                # integrates what was flown, so a limit is not read as a disturbance.
                applied = link.applied_acceleration()
                if not np.array_equal(applied, u):
                    c["limited_steps"] += 1
                    node.controller.apply_limited(applied)
                    u = node.controller.u
                    if self._limited_since is None:
                        self._limited_since = t
                else:
                    self._limited_since = None
                self._set_mode(k, t, FLYING)
            else:
                c["consensus_refused"] += 1  # the link holds and counts why
                self._set_mode(k, t, LAW_HOLD, "consensus output refused")
        self.record.u[k] = u
        self.pub_cmd.put(encode_cmd(self.id, self.cmd_seq.next(), t, k, list(u)))

    def _formation_fault(self, t: float, s: Any) -> bool:
        """Whether the formation has gone wrong enough to stop flying it (sets ``fault``).

        Out of bounds: the vehicle more than ``formation.abort_error`` from its slot
        (leader + offset) for ``formation.abort_after`` s. On the limits: the law's output
        cut by the reference's limits at every step for ``formation.abort_limited`` s (a
        law that asks for more than the vehicle can do for that long is not converging).
        """
        plan = self.plan
        ref = self._ref9
        self.reference.derivatives(t - s.age, ref)
        err = math.sqrt(
            sum((float(s.pos_enu[a]) - ref[3 * a] - self.offset[a]) ** 2 for a in range(3))
        )
        self.max_error = max(self.max_error, err)
        if err > plan.abort_error_m:
            if self._error_high_since is None:
                self._error_high_since = t
            if t - self._error_high_since >= plan.abort_after_s:
                self.fault = (
                    f"formation error {err:.1f} m > {plan.abort_error_m:g} m for "
                    f"{plan.abort_after_s:g} s at t = {t:.1f} s"
                )
        else:
            self._error_high_since = None
        if self._limited_since is not None and t - self._limited_since >= plan.abort_limited_s:
            self.fault = (
                f"consensus output on the vehicle's limits for {plan.abort_limited_s:g} s "
                f"at t = {t:.1f} s"
            )
        if self.fault is not None:
            self.counters["formation_faults"] += 1
            log.error("agent %d: formation fault: %s; holding", self.id, self.fault)
        return self.fault is not None

    def _put_cmd(self, payload: bytes) -> None:
        """The agent step's cmd: u leaves by the vehicle link; the cmd is published below."""

    def _warm(self, t: float) -> bool:
        """Every neighbour and (if b_i > 0) the leader heard at least once, or 1 s has passed."""
        if self._warmed:
            return True
        slots_ok = all(s.valid for s in self.node.table.slots)
        leader_ok = not self.hears_leader or self.node.leader.slot.valid
        self._warmed = (slots_ok and leader_ok) or t >= WARMUP_MAX_S
        return self._warmed

    def _direct_step(self, k: int) -> None:
        link = self.link
        assert link is not None
        t = k * self.dt
        self._drain(t)
        self._sample(k, t)
        self.step = k
        ref = [0.0] * 9
        # The same lead as the consensus stream: the vehicle's measured response lag.
        self.reference.derivatives(t + self.plan.lead_s, ref)
        off = self.offset
        pos = [ref[3 * a] + off[a] for a in range(3)]
        vel = [ref[3 * a + 1] for a in range(3)]
        acc = [ref[3 * a + 2] for a in range(3)]
        link.send_setpoint(pos, vel, acc)
        self.counters["direct_steps"] += 1
        self.record.u[k] = acc
        self._set_mode(k, t, DIRECT)

    # -- reports -----------------------------------------------------------------------------

    def health_counters(self) -> dict[str, int | float]:
        counters = super().health_counters()
        if self.link is not None:
            status = self.link.status()
            counters["armed"] = int(status.armed)
            counters["link_holds"] = int(status.counters.get("holds", 0))
            counters["setpoints_sent"] = int(status.counters.get("setpoints_sent", 0))
            counters["clamped_accel"] = int(status.counters.get("clamped_accel", 0))
            if status.time_rate is not None:
                counters["vehicle_time_rate"] = round(status.time_rate, 4)
        counters["vehicle_mode_code"] = int(self._mode)
        return counters

    def finish(self, bus: Bus, code: int) -> None:
        super().finish(bus, code)
        if self.opts.out is None:
            return
        from .common import out_dir

        self.record.save(
            out_dir(self.opts.out) / RECORD_NAME.format(id=self.id),
            agent=self.id,
            conn=self.flight.conn,
            autopilot=self.autopilot,
            dt=self.dt,
            steps=self.steps,
            direct_steps=self.direct_steps,
            offset=self.offset,
            formation_fault=self.fault,
        )

    def report(self) -> dict[str, Any]:
        out = super().report()
        out["vehicle"] = {
            "conn": self.flight.conn,
            "autopilot": self.autopilot,
            "landed": self.landed,
            "formation_fault": self.fault,
            "time_rate": None if self.link is None else self.link.status().time_rate,
            "events": self.events,
            "link": dict(self.link.counters) if self.link is not None else {},
        }
        return out


def run_vehicle_agent(sc: Scenario, agent_id: int, opts: ProcessOptions, args: Any) -> int:
    """``swarm agent SCENARIO --id I --mavlink CONN``."""
    from .common import fault_plan

    flight = Flight(
        conn=args.mavlink,
        arm=bool(getattr(args, "arm", False)),
        takeoff_m=getattr(args, "takeoff", None),
        land=not getattr(args, "no_land", False),
    )
    return VehicleAgentProcess(sc, agent_id, opts, flight, fault_plan(sc, args)).main()


def add_agent_args(p: argparse.ArgumentParser) -> None:
    """The vehicle flags of ``swarm agent``."""
    g = p.add_argument_group("vehicle (fly a PX4/ArduPilot multirotor over MAVLink)")
    g.add_argument(
        "--mavlink",
        default=None,
        metavar="CONN",
        help="fly this vehicle: udp:127.0.0.1:14540, tcp:127.0.0.1:5760, /dev/ttyAMA0:921600 "
        "(needs the scenario's [vehicles] table and --mode realtime)",
    )
    _add_flight_args(g)


def _add_flight_args(g: Any) -> None:
    g.add_argument("--arm", action="store_true", help="arm and take off if on the ground")
    g.add_argument(
        "--takeoff",
        type=float,
        default=None,
        metavar="H",
        help="take-off height, m above home (default: the scenario's vehicles.takeoff)",
    )
    g.add_argument("--no-land", action="store_true", help="do not land at the end (keep holding)")


# -- vehicle SITL processes -------------------------------------------------------------------


def home_of(plan: VehiclePlan, spec: VehicleSpec, index: int) -> tuple[float, float, float]:
    """The vehicle's home: its own, else 3 m east of the previous one from the reference."""
    if spec.home is not None:
        return spec.home
    g = plan.frame().to_geodetic(np.array([3.0 * index, 0.0, 0.0]))
    return g.lat_deg, g.lon_deg, plan.reference[2]


def vehicle_argv(sc: Scenario, plan: VehiclePlan, agent_id: int, index: int) -> list[str]:
    """``sitl.vehicle`` flags of one agent's built-in SITL (instance = its index)."""
    spec = plan.vehicles[agent_id]
    home = home_of(plan, spec, index)
    return [
        "--autopilot",
        spec.autopilot,
        "--instance",
        str(index),
        "--home",
        ",".join(f"{v:.9g}" for v in home),
        "--seed",
        str(spec.seed),
        "--wind",
        ",".join(f"{v:g}" for v in spec.wind),
        "--gust-std",
        f"{spec.gust_std:g}",
        "--physics-hz",
        f"{plan.physics_hz:g}",
    ]


@dataclass
class VehicleProc:
    """A built-in vehicle SITL process started by ``swarm run``."""

    agent_id: int
    autopilot: str
    proc: subprocess.Popen
    log_path: Path
    conn: str = ""
    exit_code: int | None = None


def start_vehicles(
    sc: Scenario,
    plan: VehiclePlan,
    overrides: Sequence[str],
    logs: Path,
    rt_priority: int | None = None,
    timeout: float = 20.0,
) -> list[VehicleProc]:
    """One ``swarm vehicle`` per agent on free loopback ports; returns once each is listening."""
    env = dict(os.environ, PYTHONUNBUFFERED="1", **{PARENT_ENV: str(os.getpid())})
    procs: list[VehicleProc] = []
    try:
        for aid in sc.agent_ids:
            spec = plan.vehicles[aid]
            argv = [sys.executable, "-m", "tools.cli", "vehicle", sc.path, "--id", str(aid)]
            for expr in overrides:
                argv += ["--set", expr]
            if rt_priority:
                argv += ["--rt-priority", str(rt_priority)]
            if spec.autopilot == "px4":
                argv += ["--api-port", str(free_port(kind="udp")), "--sim-port", "0"]
            else:
                argv += ["--tcp-port", "0"]
            log_path = logs / f"vehicle-{aid}.log"
            with open(log_path, "wb") as log_file:
                proc = subprocess.Popen(
                    argv,
                    stdin=subprocess.DEVNULL,
                    stdout=subprocess.PIPE,
                    stderr=log_file,
                    env=env,
                    start_new_session=True,
                )
            procs.append(VehicleProc(aid, spec.autopilot, proc, log_path))
        deadline = time.monotonic() + timeout
        for vp in procs:
            vp.conn = _read_listening(vp, deadline)
    except BaseException:
        stop_vehicles(procs)
        raise
    return procs


def _read_listening(vp: VehicleProc, deadline: float) -> str:
    assert vp.proc.stdout is not None
    fd = vp.proc.stdout.fileno()
    buf = b""
    while b"\n" not in buf:
        left = deadline - time.monotonic()
        if left <= 0 or vp.proc.poll() is not None:
            tail = vp.log_path.read_text(errors="replace").strip()[-400:]
            raise RuntimeError(
                f"vehicle SITL of agent {vp.agent_id} did not start ({vp.log_path}): {tail}"
            )
        ready, _, _ = select.select([fd], [], [], min(left, 0.1))
        if ready:
            chunk = os.read(fd, 4096)
            if not chunk:
                continue
            buf += chunk
    line = json.loads(buf.split(b"\n", 1)[0])
    return str(line["conn"])


def stop_vehicles(procs: Sequence[VehicleProc], grace: float = 5.0) -> None:
    for vp in procs:
        if vp.proc.poll() is None:
            _killpg(vp.proc.pid, signal.SIGTERM)
    deadline = time.monotonic() + grace
    for vp in procs:
        try:
            vp.proc.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            _killpg(vp.proc.pid, signal.SIGKILL)
            vp.proc.wait()
        vp.exit_code = vp.proc.returncode
        if vp.proc.stdout is not None:
            vp.proc.stdout.close()


def _killpg(pid: int, sig: int) -> None:
    try:
        os.killpg(pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


# -- metrics ----------------------------------------------------------------------------------


def load_record(path: Path) -> dict[str, Any] | None:
    try:
        with np.load(path) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError, KeyError):
        return None
    data["meta"] = json.loads(str(data.get("meta", "{}")))
    return data


def formation_errors(sc: Scenario, rec: Mapping[str, Any], offset: Sequence[float]) -> np.ndarray:
    """pos - offset - y0 at each sample's own stamp (rows, 3); NaN where there is no sample."""
    leader = sc.leader()
    ref = [0.0] * (sc.m * (sc.n + 1))
    stamps = np.asarray(rec["stamp"], dtype=float)
    y0 = np.full((len(stamps), 3), np.nan)
    for k, s in enumerate(stamps):
        if math.isfinite(s):
            leader.derivatives(float(s), ref)
            y0[k] = ref[0 :: sc.n + 1]
    return np.asarray(rec["pos"], dtype=float) - np.asarray(offset, dtype=float)[None, :] - y0


def _rms(err: np.ndarray, mask: np.ndarray) -> float | None:
    sq = np.sum(err[mask] ** 2, axis=1)
    sq = sq[np.isfinite(sq)]
    if not sq.size:
        return None
    return float(np.sqrt(np.mean(sq)))


def vehicle_metrics(
    sc: Scenario, plan: VehiclePlan, folder: Path, mode: str, extra: Mapping[str, Any]
) -> dict[str, Any]:
    """metrics.json of a vehicle run from the agents' flight records (vehicle-<i>.npz)."""
    ids = sc.agent_ids
    records = {i: load_record(folder / RECORD_NAME.format(id=i)) for i in ids}
    have = [i for i in ids if records[i] is not None]
    steps = sc.steps
    t = np.arange(steps) * sc.dt
    leader = sc.leader()
    ref = [0.0] * (sc.m * (sc.n + 1))
    y0 = np.zeros((steps, 3))
    for k in range(steps):
        leader.derivatives(float(t[k]), ref)
        y0[k] = ref[0 :: sc.n + 1]
    errors = {i: formation_errors(sc, records[i], plan.offsets[i]) for i in have}
    # compute_metrics wants y (T, N, 3) on one grid: y = y0(t_k) + the stamp-exact error.
    y = (
        np.stack([y0 + errors[i][:steps] for i in have], axis=1)
        if have
        else np.zeros((steps, 0, 3))
    )
    u = np.stack([records[i]["u"][:steps] for i in have], axis=1) if have else y
    edges = {e: w for e, w in sc.edges.items() if e[0] in have and e[1] in have}
    b = {i: v for i, v in sc.b.items() if i in have}
    # Rows without a sample (before the first one, a stale vehicle) are left out, not diverged.
    finite_rows = np.all(np.isfinite(y), axis=(1, 2)) if have else np.zeros(steps, bool)
    window = sc.rms_window
    if have and b:
        part = compute_metrics(
            scenario=sc.name,
            mode=mode,
            ids=have,
            t=t[finite_rows],
            y=y[finite_rows],
            y0=y0[finite_rows],
            u=np.nan_to_num(u[finite_rows]),
            edges=edges,
            b=b,
            window=window,
            steps=steps,
        )
    else:
        part = {"rms_consensus": [None] * len(have), "max_abs_u": [None] * len(have)}
    mask = window_mask(t, window)
    rms_tracking = {i: _rms(errors[i][:steps], mask) for i in have}
    window_samples = {
        i: int(np.sum(np.isfinite(errors[i][:steps][mask]).all(axis=1))) for i in have
    }
    d_steps = direct_steps(sc, plan)
    dwin = direct_window(sc, plan)
    rms_direct: dict[int, float | None] = {}
    for i in have:
        rows = len(records[i]["t"])
        td = np.arange(rows) * sc.dt
        dmask = window_mask(td, dwin) & (np.asarray(records[i]["mode"]) == DIRECT)
        rms_direct[i] = _rms(errors[i], dmask) if d_steps else None
    index = {i: k for k, i in enumerate(have)}

    def per_agent(values: Mapping[int, Any] | Sequence[Any]) -> list[Any]:
        if isinstance(values, Mapping):
            return [values.get(i) for i in ids]
        return [values[index[i]] if i in index else None for i in ids]

    modes = {}
    for i in have:
        m = np.asarray(records[i]["mode"][:steps])
        modes[str(i)] = {MODE_NAMES[c]: int(np.sum(m == c)) for c in np.unique(m)}
    tracking = per_agent(rms_tracking)
    big = any(
        np.nanmax(np.abs(errors[i]), initial=0.0) > DIVERGENCE_BOUND for i in have if errors[i].size
    )
    faults = {
        str(i): records[i]["meta"].get("formation_fault")
        for i in have
        if records[i]["meta"].get("formation_fault")
    }
    diverged = bool(big or faults)
    direct = per_agent(rms_direct)
    out: dict[str, Any] = {
        "scenario": sc.name,
        "mode": mode,
        "agents": list(ids),
        "window": [float(window[0]), float(window[1])],
        "rms_tracking": tracking,
        "rms_consensus": per_agent(part["rms_consensus"]),
        "max_abs_u": per_agent(part["max_abs_u"]),
        "steps": steps,
        "diverged": diverged,
        "worst_rms_tracking": max((v for v in tracking if v is not None), default=None),
        "rms_direct": direct,
        "direct_window": list(dwin) if d_steps else None,
        "window_samples": per_agent(window_samples),
        "missing_records": [i for i in ids if i not in have],
        "vehicle_modes": modes,
        "formation_faults": faults,
        "units": "m (3-D formation error from the vehicles' reported positions)",
    }
    out["formation_ok"] = False if faults else formation_ok(plan, tracking, direct)
    out.update(extra)
    return out


def formation_ok(
    plan: VehiclePlan, tracking: Sequence[float | None], direct: Sequence[float | None]
) -> bool | None:
    """The ``[formation]`` acceptance: every agent within max_rms and max_ratio_direct."""
    if plan.max_rms is None and plan.max_ratio_direct is None:
        return None
    if any(v is None for v in tracking):
        return False
    if plan.max_rms is not None and any(v > plan.max_rms for v in tracking):
        return False
    if plan.max_ratio_direct is not None:
        if any(d is None for d in direct):
            return False
        if any(v > plan.max_ratio_direct * d for v, d in zip(tracking, direct, strict=True)):
            return False
    return True
