"""A MAVLink-speaking multirotor SITL that behaves like PX4 or ArduPilot Copter.

It exists to test ``bus.mavlink_adapter`` (and to fly whole swarms on a laptop)
without the real autopilots: translational dynamics from
``sitl.vehicle_dynamics``, an autopilot-like mode machine, MAVLink 2 over real
sockets, paced by the wall clock. Physics, wind and sensor noise are
deterministic given ``seed``.

Transports, mimicking the real SITLs:

* PX4 (``autopilot="px4"``): UDP. PX4 SITL instance i binds its own port
  14580 + i and sends to the offboard-API port 14540 + i on localhost (until a
  packet arrives, after which it answers the sender). So the adapter connects
  with ``udp:127.0.0.1:14540`` (pymavlink then *listens* on 14540, as MAVSDK's
  ``udp://:14540`` does). Ports are overridable (``api_port``, ``sim_port``).
* ArduPilot (``autopilot="ardupilot"``): a TCP server on 5760 + 10 i (SERIAL0 of
  ``sim_vehicle.py -I i``), one client at a time; the adapter connects with
  ``tcp:127.0.0.1:5760``.

System id 1 + i, component 1 (MAV_COMP_ID_AUTOPILOT1).

Behaviour copied from the real autopilots (and where the sim is simpler):

* Ready (EKF origin set, GPS fix) ``ready_after_s`` after start: before that
  arming and position modes are refused and no GLOBAL_POSITION_INT is sent.
* Arming refused when not ready or in a mode that cannot arm (PX4: OFFBOARD
  without a setpoint stream, AUTO.LAND; ArduPilot: LAND, RTL, BRAKE) with
  MAV_RESULT_TEMPORARILY_REJECTED (PX4) / MAV_RESULT_FAILED (ArduPilot), and a
  STATUSTEXT saying why. Disarm in the air is refused unless forced (21196).
  Armed on the ground without taking off for ``auto_disarm_s`` -> disarm
  (COM_DISARM_PRFLT / DISARM_DELAY).
* Take-off: MAV_CMD_NAV_TAKEOFF, armed and landed. PX4: param7 is the AMSL
  altitude (NaN -> 2.5 m above home, MIS_TAKEOFF_ALT), mode AUTO.TAKEOFF, then
  AUTO.LOITER at the top. ArduPilot: GUIDED (or LOITER) only, param7 is metres
  above home, stays in GUIDED holding the take-off point; position targets sent
  during the climb are ignored (the sim is stricter than Copter here).
* Land: PX4 MAV_CMD_NAV_LAND -> AUTO.LAND; ArduPilot LAND mode (DO_SET_MODE or
  MAV_CMD_NAV_LAND). Descends at ``land_speed`` and disarms on touchdown.
* PX4 OFFBOARD: accepted only after setpoints have streamed without a gap of
  more than 0.5 s for ``offboard_min_stream_s`` (1 s in PX4 >= 1.14); setpoints
  count as proof of life in any mode. No setpoint for ``offboard_loss_s``
  (COM_OF_LOSS_T) -> AUTO.LOITER at the present position (COM_OBL_RC_ACT
  "Hold"; the sim has no RC, so no Position-mode fallback).
* ArduPilot GUIDED: SET_POSITION_TARGET_LOCAL_NED is ignored unless in GUIDED,
  armed and airborne (or taking off: ignored). No update for
  ``guided_timeout_s`` (GUID_TIMEOUT, 3 s) while velocity or acceleration
  targets are in use -> those are zeroed and the vehicle holds (at the last
  position target if one was given, else where it stops), still in GUIDED.
* SET_POSITION_TARGET_LOCAL_NED: MAV_FRAME_LOCAL_NED only; position, velocity
  and acceleration groups each honoured or ignored by the type_mask (a group is
  used only if none of its three bits is set); yaw is not simulated; FORCE_SET
  and non-finite used fields are rejected (counted).
* SET_MESSAGE_INTERVAL (-1 off, 0 default, else microseconds) for
  LOCAL_POSITION_NED (default 50 Hz), GLOBAL_POSITION_INT (5 Hz), ATTITUDE
  (10 Hz), EXTENDED_SYS_STATE (1 Hz), GPS_GLOBAL_ORIGIN (off; sent on request
  and once when ready). REQUEST_MESSAGE for those and HOME_POSITION.
* Unknown commands -> MAV_RESULT_UNSUPPORTED; undecodable bytes are counted.
* In non-guided modes without RC (MANUAL, POSCTL, STABILIZE) the sim holds position.

Test conveniences (not in the real SITLs): ``mute_commands`` (never answer these
command ids, to test ACK timeouts), ``announce_origin=False`` (no unsolicited
GPS_GLOBAL_ORIGIN), ``spawn_airborne_m`` (start hovering, armed, in hold).

Run it as a process: ``python -m sitl.vehicle --autopilot px4 --instance 0
--home 47.397742,8.545594,488``; it prints one JSON line with its connection
string when its socket is up and exits cleanly on SIGTERM/SIGINT.
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import select
import signal
import socket
import sys
import threading
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from bus.frames import Geodetic, enu_to_geodetic, geodetic_to_enu, ned_to_enu
from bus.mavlink_adapter import (
    ARDUPILOT_MODES,
    PX4_MODES,
    mode_name,
)
from sitl.vehicle_dynamics import (
    ARDUPILOT_GAINS,
    GRAVITY,
    ControllerGains,
    GuidedTargetShaper,
    PositionController,
    VehicleParams,
    WindModel,
    f,
    f_motors_off,
    hover_state,
    rk4_step,
)

PX4_API_PORT_BASE = 14540
PX4_SIM_PORT_BASE = 14580
ARDUPILOT_TCP_PORT_BASE = 5760
DEFAULT_HOME = (47.397742, 8.545594, 488.0)

FORCE_ARM_MAGIC = 21196
BRAKE_DECEL = 2.5  # m/s^2, for the stopping point of hold modes
_GAP_S = 0.5  # a setpoint stream with a gap longer than this has restarted

# Telemetry defaults, seconds between messages (None: only on request).
_DEFAULT_INTERVALS: dict[int, float | None] = {
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 1.0 / 50.0,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 1.0 / 5.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 1.0 / 10.0,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: None,
    # Readiness, as both autopilots report it: the fix type, and the pre-arm bit.
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
}
_REQUESTABLE = set(_DEFAULT_INTERVALS) | {mavlink.MAVLINK_MSG_ID_HOME_POSITION}

# Modes the sim can fly; others are refused like an unsupported mode.
_SIM_PX4_MODES = frozenset({"MANUAL", "POSCTL", "AUTO.LOITER", "AUTO.LAND", "OFFBOARD"})
_SIM_ARDUPILOT_MODES = frozenset({"STABILIZE", "GUIDED", "LOITER", "LAND", "BRAKE"})

_POS_BITS = 0b111
_VEL_BITS = 0b111 << 3
_ACC_BITS = 0b111 << 6


@dataclass(frozen=True)
class VehicleTruth:
    """Ground truth of the simulated vehicle (local NED about its EKF origin)."""

    time: float
    pos_ned: np.ndarray
    vel_ned: np.ndarray
    armed: bool
    mode: str
    landed: bool
    ready: bool


@dataclass(frozen=True)
class ReceivedSetpoint:
    """The last valid SET_POSITION_TARGET_LOCAL_NED the vehicle got (any mode)."""

    time: float
    type_mask: int
    pos: np.ndarray | None
    vel: np.ndarray | None
    acc: np.ndarray | None


class _Writer:
    """File-like sink for pymavlink's MAVLink object; routes bytes to the live peer."""

    def __init__(self, sim: VehicleSim) -> None:
        self._sim = sim

    def write(self, buf: bytes) -> None:
        self._sim._write(buf)


class VehicleSim:
    """One simulated multirotor with a PX4- or ArduPilot-like MAVLink interface."""

    def __init__(
        self,
        autopilot: str = "px4",
        instance: int = 0,
        home: Sequence[float] = DEFAULT_HOME,
        *,
        origin: Sequence[float] | None = None,
        seed: int = 0,
        params: VehicleParams | None = None,
        gains: ControllerGains | None = None,
        wind_mean_ned: Sequence[float] = (0.0, 0.0, 0.0),
        gust_std: float = 0.0,
        pos_noise_std: float = 0.0,
        physics_hz: float = 200.0,
        ready_after_s: float = 1.0,
        offboard_min_stream_s: float = 1.0,
        offboard_loss_s: float = 1.0,
        guided_timeout_s: float = 3.0,
        auto_disarm_s: float = 10.0,
        takeoff_speed: float = 2.5,
        land_speed: float = 0.7,
        sysid: int | None = None,
        host: str = "127.0.0.1",
        api_port: int | None = None,
        sim_port: int | None = None,
        tcp_port: int | None = None,
        mute_commands: Iterable[int] = (),
        announce_origin: bool = True,
        land_disarm_s: float = 1.0,
        spawn_airborne_m: float | None = None,
    ) -> None:
        if autopilot not in ("px4", "ardupilot"):
            raise ValueError(f"autopilot must be 'px4' or 'ardupilot', got {autopilot!r}")
        if instance < 0:
            raise ValueError("instance must be >= 0")
        self.autopilot = autopilot
        self.instance = instance
        self.home = Geodetic(*map(float, home))
        self.origin = Geodetic(*map(float, origin)) if origin is not None else self.home
        if not (self.home.is_finite() and self.origin.is_finite()):
            raise ValueError("home and origin must be finite")
        self.sysid = sysid if sysid is not None else 1 + instance
        self.compid = mavlink.MAV_COMP_ID_AUTOPILOT1
        if params is None:
            wind = WindModel(tuple(float(w) for w in wind_mean_ned), gust_std, seed)
            params = VehicleParams(wind=wind)
        self.params = params
        self.physics_hz = float(physics_hz)
        self.dt = 1.0 / self.physics_hz
        self.ready_after_s = ready_after_s
        self.offboard_min_stream_s = offboard_min_stream_s
        self.offboard_loss_s = offboard_loss_s
        self.guided_timeout_s = guided_timeout_s
        self.auto_disarm_s = auto_disarm_s
        self.takeoff_speed = takeoff_speed
        self.land_speed = land_speed
        self.mute_commands = frozenset(int(c) for c in mute_commands)
        self.announce_origin = announce_origin
        self.pos_noise_std = pos_noise_std
        self._noise_rng = np.random.default_rng(seed + 7919)

        # Vehicle starts at rest on the ground at home; local NED is about the origin.
        home_ned = _enu_to_ned(geodetic_to_enu(self.home, self.origin))
        self._home_ned = home_ned
        self._ground_d = float(home_ned[2])
        self._x = hover_state(home_ned)
        self._x[6:9] = 0.0
        if gains is None and autopilot == "ardupilot":
            gains = ARDUPILOT_GAINS
        self._ctrl = PositionController(gains)
        # ArduPilot reshapes what it is sent (GuidedTargetShaper); PX4's offboard
        # trajectory setpoint goes to its position controller as it is.
        self._shaper = GuidedTargetShaper() if autopilot == "ardupilot" else None
        self._shaping = False
        self._k = 0
        self._armed = False
        self._landed = True
        self._may_lift = False
        self._armed_landed_since = 0.0
        self._touchdown_since: float | None = None
        self._mode = "AUTO.LOITER" if autopilot == "px4" else "STABILIZE"
        self.land_disarm_s = land_disarm_s
        self._takeoff_d: float | None = None
        self._hold_point: np.ndarray | None = None
        self._land_xy: np.ndarray | None = None
        self._stream_start = -math.inf
        self._last_sp_time = -math.inf
        self._guided_update = -math.inf
        self._guided_timed_out = False
        self._guided_target: tuple = (None, None, None)
        self._last_setpoint: ReceivedSetpoint | None = None
        self._was_ready = False
        self._intervals: dict[int, float | None] = dict(_DEFAULT_INTERVALS)
        self._next_due: dict[int, float] = dict.fromkeys(self._intervals, 0.0)
        self._next_heartbeat = 0.0
        self._noise = np.zeros(3)
        self.counters: collections.Counter[str] = collections.Counter()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        if spawn_airborne_m is not None:
            # Test convenience: hovering, armed, in the autopilot's hold mode.
            self._x = hover_state(home_ned - np.array([0.0, 0.0, spawn_airborne_m]))
            self._armed = True
            self._landed = False
            self._set_mode("AUTO.LOITER" if autopilot == "px4" else "LOITER")

        self._mav = mavlink.MAVLink(_Writer(self), srcSystem=self.sysid, srcComponent=self.compid)
        self._mav.robust_parsing = True
        self._udp: socket.socket | None = None
        self._tcp_server: socket.socket | None = None
        self._tcp_client: socket.socket | None = None
        self._udp_peer: tuple[str, int] | None = None
        if autopilot == "px4":
            self.api_port = PX4_API_PORT_BASE + instance if api_port is None else api_port
            sim_port = PX4_SIM_PORT_BASE + instance if sim_port is None else sim_port
            self._udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._udp.bind((host, sim_port))
            self._udp.setblocking(False)
            self._api_addr = (host, self.api_port)
            self.port = self._udp.getsockname()[1]
            self.conn = f"udp:{host}:{self.api_port}"
        else:
            tcp_port = ARDUPILOT_TCP_PORT_BASE + 10 * instance if tcp_port is None else tcp_port
            self._tcp_server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            self._tcp_server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._tcp_server.bind((host, tcp_port))
            self._tcp_server.listen(1)
            self._tcp_server.setblocking(False)
            self.port = self._tcp_server.getsockname()[1]
            self.conn = f"tcp:{host}:{self.port}"

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> VehicleSim:
        """Run the simulation in a background thread."""
        if self._thread is None:
            self._thread = threading.Thread(
                target=self.run, name=f"vehicle-sim-{self.instance}", daemon=True
            )
            self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the loop and close the sockets."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)
        self.close()

    def close(self) -> None:
        for s in (self._udp, self._tcp_client, self._tcp_server):
            if s is not None:
                try:
                    s.close()
                except OSError:
                    pass

    def __enter__(self) -> VehicleSim:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def run(self, stop: threading.Event | None = None) -> None:
        """Simulate in wall-clock time until ``stop`` (or :meth:`stop`) is set."""
        stop = stop or self._stop
        wall0 = time.monotonic()
        max_lag_steps = int(0.25 * self.physics_hz)
        while not stop.is_set() and not self._stop.is_set():
            due = int((time.monotonic() - wall0) * self.physics_hz)
            if due - self._k > max_lag_steps:
                # Starved of CPU: slip the wall reference rather than fast-forward physics.
                wall0 += (due - self._k) * self.dt
                self.counters["overruns"] += 1
                due = self._k
            while self._k < due:
                self._physics_step()
            self._telemetry()
            wait = wall0 + (self._k + 1) * self.dt - time.monotonic()
            self._poll(max(0.0, wait))

    # ------------------------------------------------------------------ accessors
    @property
    def sim_time(self) -> float:
        return self._k * self.dt

    def truth(self) -> VehicleTruth:
        """A consistent snapshot of the vehicle's true state."""
        with self._lock:
            x = self._x
            return VehicleTruth(
                time=self.sim_time,
                pos_ned=x[0:3].copy(),
                vel_ned=x[3:6].copy(),
                armed=self._armed,
                mode=self._mode,
                landed=self._landed,
                ready=self._ready(),
            )

    def last_setpoint(self) -> ReceivedSetpoint | None:
        return self._last_setpoint

    def message_interval(self, msg_id: int) -> float | None:
        """Current interval (s) of a telemetry message, None if off."""
        return self._intervals.get(msg_id)

    # ------------------------------------------------------------------ physics
    def _ready(self) -> bool:
        return self.sim_time >= self.ready_after_s

    def _physics_step(self) -> None:
        t = self.sim_time
        x = self._x
        self._mode_logic(t)
        if not self._armed:
            x = rk4_step(f_motors_off, t, x, np.zeros(3), self.dt, self.params)
        elif self._landed and not self._may_lift:
            x = x.copy()
            x[6:9] = [0.0, 0.0, -self.params.min_thrust]  # spinning at idle on the ground
        else:
            if self._mode in ("AUTO.LAND", "LAND"):
                self._ctrl.set_target(
                    pos=np.array([self._land_xy[0], self._land_xy[1], x[2]]),
                    vel=np.array([0.0, 0.0, self.land_speed]),
                )
            if self._shaping and self._shaper is not None and self._mode == "GUIDED":
                self._ctrl.set_target(*self._shaper.update(self.dt))
            a_cmd = self._ctrl.update(x[0:3], x[3:6], self.dt)
            x = rk4_step(f, t, x, a_cmd, self.dt, self.params)
        touching = x[2] >= self._ground_d
        if touching:
            x[2] = self._ground_d
            x[3:6] = 0.0  # ground reaction and friction
        with self._lock:
            self._x = x
            self._k += 1
            if touching and not self._landed and x[8] > -GRAVITY + 0.5:
                self._landed = True
            elif self._landed and x[2] < self._ground_d - 0.1:
                self._landed = False
        self._after_step(self.sim_time)

    def _after_step(self, t: float) -> None:
        x = self._x
        if self._armed and self._landed:
            if self._mode in ("AUTO.LAND", "LAND"):
                if self._touchdown_since is None:
                    self._touchdown_since = t
                elif t - self._touchdown_since > self.land_disarm_s:
                    self._disarm("landed")
            elif not self._may_lift and t - self._armed_landed_since > self.auto_disarm_s:
                self._disarm("auto-disarm: no take-off")
        else:
            self._touchdown_since = None
        if self._takeoff_d is not None and x[2] <= self._takeoff_d + 0.1 and abs(x[5]) < 0.3:
            point = np.array([x[0], x[1], self._takeoff_d])
            self._takeoff_d = None
            self._ctrl.set_climb_limit(None)
            if self.autopilot == "px4":
                self._set_mode("AUTO.LOITER", hold_at=point)
            else:
                self._guided_target = (point, None, None)
                self._shaping = False
                self._ctrl.set_target(pos=point, vel=np.zeros(3))
            self._text(mavlink.MAV_SEVERITY_INFO, "Takeoff complete")

    def _mode_logic(self, t: float) -> None:
        if self._mode == "OFFBOARD" and t - self._last_sp_time > self.offboard_loss_s:
            self.counters["offboard_loss_failsafes"] += 1
            self._text(mavlink.MAV_SEVERITY_WARNING, "Failsafe: offboard lost, holding")
            self._set_mode("AUTO.LOITER")
        if (
            self._mode == "GUIDED"
            and not self._guided_timed_out
            and self._takeoff_d is None
            and (self._guided_target[1] is not None or self._guided_target[2] is not None)
            and t - self._guided_update > self.guided_timeout_s
        ):
            self._guided_timed_out = True
            self.counters["guided_timeouts"] += 1
            pos = self._guided_target[0]
            if pos is None:
                pos = self._stopping_point()
            self._shaping = False
            self._ctrl.set_target(pos=pos, vel=np.zeros(3))

    # ------------------------------------------------------------------ modes
    def _set_mode(self, name: str, hold_at: np.ndarray | None = None) -> None:
        x = self._x
        self._mode = name
        self._ctrl.reset()
        self._shaping = False
        if name in ("AUTO.LOITER", "POSCTL", "MANUAL", "LOITER", "BRAKE", "STABILIZE"):
            self._hold_point = self._stopping_point() if hold_at is None else hold_at
            self._ctrl.set_target(pos=self._hold_point, vel=np.zeros(3))
            self._may_lift = False
        elif name in ("AUTO.LAND", "LAND"):
            self._land_xy = x[0:2].copy()
            self._may_lift = False
        elif name == "GUIDED":
            self._hold_point = self._stopping_point()
            self._guided_target = (self._hold_point, None, None)
            self._ctrl.set_target(pos=self._hold_point, vel=np.zeros(3))
            self._guided_timed_out = False
            self._may_lift = False
        elif name == "OFFBOARD":
            sp = self._last_setpoint
            if sp is not None:
                self._ctrl.set_target(sp.pos, sp.vel, sp.acc)
            self._may_lift = True

    def _stopping_point(self) -> np.ndarray:
        """Where the vehicle comes to rest braking at BRAKE_DECEL (PX4 Hold, Copter BRAKE)."""
        x = self._x
        v = x[3:6]
        if self._landed:
            return x[0:3].copy()
        return x[0:3] + v * (np.linalg.norm(v) / (2.0 * BRAKE_DECEL))

    def _arm(self, force: bool) -> tuple[int, str]:
        if self._armed:
            return mavlink.MAV_RESULT_ACCEPTED, ""
        reason = ""
        if not self._ready():
            reason = "no position fix / EKF not ready"
        elif self.autopilot == "px4":
            if self._mode == "AUTO.LAND":
                reason = "mode AUTO.LAND not armable"
            elif self._mode == "OFFBOARD" and not self._stream_ok(self.sim_time):
                reason = "no offboard setpoint stream"
        elif self._mode in ("LAND", "RTL", "BRAKE"):
            reason = f"mode {self._mode} not armable"
        if reason and not force:
            if self.autopilot == "px4":
                self._text(mavlink.MAV_SEVERITY_CRITICAL, f"Arming denied: {reason}")
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED, reason
            self._text(mavlink.MAV_SEVERITY_CRITICAL, f"PreArm: {reason}")
            return mavlink.MAV_RESULT_FAILED, reason
        self._armed = True
        self._armed_landed_since = self.sim_time
        self._ctrl.reset()
        if self._mode == "OFFBOARD":
            self._may_lift = True
        return mavlink.MAV_RESULT_ACCEPTED, ""

    def _disarm(self, why: str) -> None:
        self._armed = False
        self._may_lift = False
        self._takeoff_d = None
        self._text(mavlink.MAV_SEVERITY_INFO, f"Disarmed: {why}")

    def _stream_ok(self, t: float) -> bool:
        return (
            t - self._last_sp_time <= _GAP_S
            and self._last_sp_time - self._stream_start >= self.offboard_min_stream_s
        )

    def _request_mode(self, name: str) -> int:
        px4 = self.autopilot == "px4"
        bad = mavlink.MAV_RESULT_TEMPORARILY_REJECTED if px4 else mavlink.MAV_RESULT_FAILED
        if name not in (_SIM_PX4_MODES if px4 else _SIM_ARDUPILOT_MODES):
            self._text(mavlink.MAV_SEVERITY_WARNING, f"mode not supported by the sim: {name}")
            return mavlink.MAV_RESULT_DENIED if px4 else mavlink.MAV_RESULT_FAILED
        needs_position = name not in ("MANUAL", "STABILIZE", "AUTO.LAND", "LAND")
        if needs_position and not self._ready():
            self._text(mavlink.MAV_SEVERITY_CRITICAL, f"{name} requires a position estimate")
            return bad
        if name == "OFFBOARD" and not self._stream_ok(self.sim_time):
            self._text(mavlink.MAV_SEVERITY_CRITICAL, "Switching to OFFBOARD denied: no setpoints")
            return bad
        if name != self._mode:
            self._takeoff_d = None
            self._ctrl.set_climb_limit(None)
            self._set_mode(name)
        return mavlink.MAV_RESULT_ACCEPTED

    def _takeoff(self, param7: float) -> int:
        px4 = self.autopilot == "px4"
        bad = mavlink.MAV_RESULT_TEMPORARILY_REJECTED if px4 else mavlink.MAV_RESULT_FAILED
        if not self._armed or not self._landed:
            self._text(mavlink.MAV_SEVERITY_WARNING, "Takeoff denied: not armed and landed")
            return bad
        if px4:
            height = 2.5 if not math.isfinite(param7) else param7 - self.home.alt_m
        else:
            if self._mode not in ("GUIDED", "LOITER"):
                self._text(mavlink.MAV_SEVERITY_WARNING, "Takeoff denied: mode has no takeoff")
                return bad
            height = param7
        if not math.isfinite(height) or height <= 0.0:
            return mavlink.MAV_RESULT_DENIED if px4 else mavlink.MAV_RESULT_FAILED
        x = self._x
        self._takeoff_d = self._ground_d - height
        if px4:
            self._mode = "AUTO.TAKEOFF"
        self._ctrl.reset()
        self._ctrl.set_climb_limit(self.takeoff_speed)
        self._ctrl.set_target(pos=np.array([x[0], x[1], self._takeoff_d]), vel=np.zeros(3))
        self._may_lift = True
        return mavlink.MAV_RESULT_ACCEPTED

    # ------------------------------------------------------------------ MAVLink in
    def _poll(self, timeout: float) -> None:
        socks = [s for s in (self._udp, self._tcp_server, self._tcp_client) if s is not None]
        try:
            readable, _, _ = select.select(socks, [], [], timeout)
        except (OSError, ValueError):
            time.sleep(timeout)
            return
        for s in readable:
            if s is self._udp:
                self._read_udp()
            elif s is self._tcp_server:
                self._accept()
            elif s is self._tcp_client:
                self._read_tcp()

    def _read_udp(self) -> None:
        while True:
            try:
                data, addr = self._udp.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return  # e.g. ICMP port unreachable reported on a later call
            self._udp_peer = addr
            self._feed(data)

    def _accept(self) -> None:
        try:
            client, _ = self._tcp_server.accept()
        except OSError:
            return
        if self._tcp_client is not None:
            self._tcp_client.close()
        client.setblocking(False)
        client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._tcp_client = client
        self.counters["tcp_clients"] += 1
        self._heartbeat()  # greet at once rather than up to 1 s later

    def _read_tcp(self) -> None:
        try:
            data = self._tcp_client.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            self._tcp_client.close()
            self._tcp_client = None
            return
        self._feed(data)

    def _feed(self, data: bytes) -> None:
        try:
            msgs = self._mav.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - a hostile byte stream must not stop the vehicle
            self.counters["bad_messages"] += 1
            return
        for msg in msgs:
            if msg.get_type() == "BAD_DATA":
                self.counters["bad_messages"] += 1
                continue
            try:
                self._handle(msg)
            except Exception:  # noqa: BLE001
                self.counters["handler_errors"] += 1

    def _handle(self, msg: mavlink.MAVLink_message) -> None:
        kind = msg.get_type()
        self.counters[f"rx_{kind}"] += 1
        if kind == "COMMAND_LONG":
            if msg.target_system not in (0, self.sysid):
                return
            self._handle_command(msg)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            if msg.target_system not in (0, self.sysid):
                return
            self._handle_setpoint(msg)
        elif kind == "SET_MODE":
            if msg.target_system in (0, self.sysid):
                self._request_mode(self._mode_from(msg.custom_mode))

    def _mode_from(self, custom_mode: int) -> str:
        return mode_name(self.autopilot, custom_mode)

    def _handle_command(self, msg: mavlink.MAVLink_command_long_message) -> None:
        cmd = msg.command
        if cmd in self.mute_commands:
            self.counters["muted_commands"] += 1
            return
        result = mavlink.MAV_RESULT_UNSUPPORTED
        send_after: int | None = None
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            force = int(round(msg.param2)) == FORCE_ARM_MAGIC
            if msg.param1 >= 0.5:
                result, _ = self._arm(force)
            elif self._armed and not self._landed and not force:
                self._text(mavlink.MAV_SEVERITY_CRITICAL, "Disarming denied: in air")
                result = (
                    mavlink.MAV_RESULT_TEMPORARILY_REJECTED
                    if self.autopilot == "px4"
                    else mavlink.MAV_RESULT_FAILED
                )
            else:
                if self._armed:
                    self._disarm("command")
                result = mavlink.MAV_RESULT_ACCEPTED
        elif cmd == mavlink.MAV_CMD_NAV_TAKEOFF:
            result = self._takeoff(msg.param7)
        elif cmd == mavlink.MAV_CMD_NAV_LAND:
            result = self._request_mode("AUTO.LAND" if self.autopilot == "px4" else "LAND")
        elif cmd == mavlink.MAV_CMD_DO_SET_MODE:
            if not int(msg.param1) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                result = mavlink.MAV_RESULT_DENIED
            elif self.autopilot == "px4":
                custom = (int(msg.param2) << 16) | (int(msg.param3) << 24)
                result = self._request_mode(self._mode_from(custom))
            else:
                result = self._request_mode(self._mode_from(int(msg.param2)))
        elif cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._set_interval(int(msg.param1), msg.param2)
        elif cmd == mavlink.MAV_CMD_REQUEST_MESSAGE:
            msg_id = int(msg.param1)
            if msg_id not in _REQUESTABLE:
                result = mavlink.MAV_RESULT_DENIED
            elif (
                msg_id
                in (
                    mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,
                    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                    mavlink.MAVLINK_MSG_ID_HOME_POSITION,
                )
                and not self._ready()
            ):
                result = (
                    mavlink.MAV_RESULT_TEMPORARILY_REJECTED
                    if self.autopilot == "px4"
                    else mavlink.MAV_RESULT_FAILED
                )
            else:
                result = mavlink.MAV_RESULT_ACCEPTED
                send_after = msg_id
        self._mav.command_ack_send(
            cmd,
            result,
            target_system=msg.get_srcSystem(),
            target_component=msg.get_srcComponent(),
        )
        self.counters[f"ack_{result}"] += 1
        if send_after is not None:
            self._send_message(send_after, self.sim_time)

    def _set_interval(self, msg_id: int, interval_us: float) -> int:
        if msg_id not in self._intervals or not math.isfinite(interval_us):
            return mavlink.MAV_RESULT_DENIED
        if interval_us < 0:
            self._intervals[msg_id] = None
        elif interval_us == 0:
            self._intervals[msg_id] = _DEFAULT_INTERVALS[msg_id]
        else:
            self._intervals[msg_id] = max(interval_us * 1e-6, self.dt)
        self._next_due[msg_id] = self.sim_time
        return mavlink.MAV_RESULT_ACCEPTED

    def _handle_setpoint(self, msg: mavlink.MAVLink_set_position_target_local_ned_message) -> None:
        mask = msg.type_mask
        if msg.coordinate_frame != mavlink.MAV_FRAME_LOCAL_NED:
            self.counters["setpoints_rejected_frame"] += 1
            return
        if mask & mavlink.POSITION_TARGET_TYPEMASK_FORCE_SET:
            self.counters["setpoints_rejected_force"] += 1
            return
        pos = None if mask & _POS_BITS else np.array([msg.x, msg.y, msg.z])
        vel = None if mask & _VEL_BITS else np.array([msg.vx, msg.vy, msg.vz])
        acc = None if mask & _ACC_BITS else np.array([msg.afx, msg.afy, msg.afz])
        used = [p for p in (pos, vel, acc) if p is not None]
        if not used or not all(np.all(np.isfinite(p)) for p in used):
            self.counters["setpoints_rejected_invalid"] += 1
            return
        t = self.sim_time
        if t - self._last_sp_time > _GAP_S:
            self._stream_start = t
        self._last_sp_time = t
        self._last_setpoint = ReceivedSetpoint(t, mask, pos, vel, acc)
        self.counters["setpoints_received"] += 1
        if self.autopilot == "px4":
            if self._mode == "OFFBOARD":
                self._ctrl.set_target(pos, vel, acc)
                self.counters["setpoints_applied"] += 1
            else:
                self.counters["setpoints_ignored"] += 1
            return
        if self._mode == "GUIDED" and self._armed and not self._landed and self._takeoff_d is None:
            self._guided_target = (pos, vel, acc)
            self._guided_update = t
            self._guided_timed_out = False
            if self._shaper is not None:
                if not self._shaping:
                    # A new target stream starts from where the vehicle is (init_NE_controller).
                    self._shaper.reset(self._x[0:3], self._x[3:6])
                    self._shaping = True
                self._shaper.set_input(pos, vel, acc)
            else:
                self._ctrl.set_target(pos, vel, acc)
            self.counters["setpoints_applied"] += 1
        else:
            self.counters["setpoints_ignored"] += 1

    # ------------------------------------------------------------------ MAVLink out
    def _write(self, buf: bytes) -> None:
        try:
            if self._udp is not None:
                self._udp.sendto(buf, self._udp_peer or self._api_addr)
            elif self._tcp_client is not None:
                self._tcp_client.sendall(buf)
        except (BlockingIOError, InterruptedError):
            self.counters["tx_dropped"] += 1
        except OSError:
            self.counters["tx_errors"] += 1

    def _text(self, severity: int, text: str) -> None:
        self._mav.statustext_send(severity, text.encode()[:50])

    def _heartbeat(self) -> None:
        px4 = self.autopilot == "px4"
        custom = (PX4_MODES if px4 else ARDUPILOT_MODES)[self._mode]
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self._mode in ("OFFBOARD", "GUIDED", "AUTO.LOITER", "AUTO.TAKEOFF", "AUTO.LAND"):
            base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        if self._armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if not self._ready():
            status = mavlink.MAV_STATE_BOOT
        else:
            status = mavlink.MAV_STATE_ACTIVE if self._armed else mavlink.MAV_STATE_STANDBY
        self._mav.heartbeat_send(
            mavlink.MAV_TYPE_QUADROTOR,
            mavlink.MAV_AUTOPILOT_PX4 if px4 else mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
            base,
            custom,
            status,
        )

    def _telemetry(self) -> None:
        t = self.sim_time
        if t >= self._next_heartbeat:
            self._next_heartbeat = t + 1.0
            self._heartbeat()
        ready = self._ready()
        if ready and not self._was_ready:
            self._was_ready = True
            if self.announce_origin:
                self._send_message(mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, t)
        for msg_id, interval in self._intervals.items():
            if interval is None or t < self._next_due[msg_id]:
                continue
            # Keep the schedule but never burst to catch up.
            self._next_due[msg_id] = max(self._next_due[msg_id] + interval, t)
            self._send_message(msg_id, t)

    def _send_message(self, msg_id: int, t: float) -> None:
        x = self._x
        boot_ms = int(t * 1000.0) & 0xFFFFFFFF
        ready = self._ready()
        if msg_id == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            if self.pos_noise_std > 0.0:
                self._noise = self._noise_rng.normal(0.0, self.pos_noise_std, 3)
            p = x[0:3] + self._noise
            self._mav.local_position_ned_send(boot_ms, *p.tolist(), *x[3:6].tolist())
        elif msg_id == mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT and ready:
            g = enu_to_geodetic(ned_to_enu(x[0:3] + self._noise), self.origin)
            self._mav.global_position_int_send(
                boot_ms,
                int(round(g.lat_deg * 1e7)),
                int(round(g.lon_deg * 1e7)),
                int(round(g.alt_m * 1000.0)),
                int(round((g.alt_m - self.home.alt_m) * 1000.0)),
                *(int(round(c * 100.0)) for c in x[3:6]),
                0,
            )
        elif msg_id == mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN and ready:
            o = self.origin
            self._mav.gps_global_origin_send(
                int(round(o.lat_deg * 1e7)),
                int(round(o.lon_deg * 1e7)),
                int(round(o.alt_m * 1000.0)),
                int(t * 1e6),
            )
        elif msg_id == mavlink.MAVLINK_MSG_ID_HOME_POSITION and ready:
            h = self.home
            self._mav.home_position_send(
                int(round(h.lat_deg * 1e7)),
                int(round(h.lon_deg * 1e7)),
                int(round(h.alt_m * 1000.0)),
                *self._home_ned.tolist(),
                [1.0, 0.0, 0.0, 0.0],
                0.0,
                0.0,
                0.0,
                int(t * 1e6),
            )
        elif msg_id == mavlink.MAVLINK_MSG_ID_ATTITUDE:
            s = x[6:9]
            up = max(-s[2], 1e-6)
            # Yaw is held at 0 (north), so body tilt follows the thrust direction.
            roll = math.atan2(s[1], up)
            pitch = math.atan2(-s[0], up)
            self._mav.attitude_send(boot_ms, roll, pitch, 0.0, 0.0, 0.0, 0.0)
        elif msg_id == mavlink.MAVLINK_MSG_ID_GPS_RAW_INT:
            g = enu_to_geodetic(ned_to_enu(x[0:3]), self.origin)
            self._mav.gps_raw_int_send(
                int(t * 1e6),
                mavlink.GPS_FIX_TYPE_3D_FIX if ready else mavlink.GPS_FIX_TYPE_NO_FIX,
                int(round(g.lat_deg * 1e7)),
                int(round(g.lon_deg * 1e7)),
                int(round(g.alt_m * 1000.0)),
                80,
                120,
                0,
                0,
                12 if ready else 0,
            )
        elif msg_id == mavlink.MAVLINK_MSG_ID_SYS_STATUS:
            prearm = mavlink.MAV_SYS_STATUS_PREARM_CHECK
            self._mav.sys_status_send(
                prearm, prearm, prearm if ready else 0, 200, 12000, -1, -1, 0, 0, 0, 0, 0, 0
            )
        elif msg_id == mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            if self._landed:
                landed = mavlink.MAV_LANDED_STATE_ON_GROUND
            elif self._takeoff_d is not None:
                landed = mavlink.MAV_LANDED_STATE_TAKEOFF
            elif self._mode in ("AUTO.LAND", "LAND"):
                landed = mavlink.MAV_LANDED_STATE_LANDING
            else:
                landed = mavlink.MAV_LANDED_STATE_IN_AIR
            self._mav.extended_sys_state_send(mavlink.MAV_VTOL_STATE_MC, landed)


def _enu_to_ned(v: np.ndarray) -> np.ndarray:
    return np.array([v[1], v[0], -v[2]])


def _triple(text: str) -> tuple[float, float, float]:
    parts = [float(p) for p in text.split(",")]
    if len(parts) != 3 or not all(math.isfinite(p) for p in parts):
        raise argparse.ArgumentTypeError(f"expected three numbers 'a,b,c', got {text!r}")
    return parts[0], parts[1], parts[2]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m sitl.vehicle", description="MAVLink multirotor SITL (PX4/ArduPilot-like)"
    )
    p.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4")
    p.add_argument("--instance", type=int, default=0)
    p.add_argument("--home", type=_triple, default=DEFAULT_HOME, help="lat,lon,alt_amsl")
    p.add_argument("--origin", type=_triple, default=None, help="EKF origin (default: home)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--wind", type=_triple, default=(0.0, 0.0, 0.0), help="mean wind N,E,D m/s")
    p.add_argument("--gust-std", type=float, default=0.0, help="gust std per axis, m/s")
    p.add_argument("--pos-noise-std", type=float, default=0.0)
    p.add_argument("--physics-hz", type=float, default=200.0)
    p.add_argument("--ready-after", type=float, default=1.0, help="seconds until GPS/EKF ready")
    p.add_argument("--offboard-loss", type=float, default=1.0, help="PX4 COM_OF_LOSS_T, s")
    p.add_argument("--guided-timeout", type=float, default=3.0, help="ArduPilot GUID_TIMEOUT, s")
    p.add_argument("--sysid", type=int, default=None)
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--api-port", type=int, default=None, help="PX4: port the sim sends to")
    p.add_argument("--sim-port", type=int, default=None, help="PX4: port the sim binds")
    p.add_argument("--tcp-port", type=int, default=None, help="ArduPilot: TCP server port")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run one vehicle until SIGTERM/SIGINT; prints a JSON line when listening."""
    args = build_parser().parse_args(argv)
    try:
        sim = VehicleSim(
            args.autopilot,
            args.instance,
            args.home,
            origin=args.origin,
            seed=args.seed,
            wind_mean_ned=args.wind,
            gust_std=args.gust_std,
            pos_noise_std=args.pos_noise_std,
            physics_hz=args.physics_hz,
            ready_after_s=args.ready_after,
            offboard_loss_s=args.offboard_loss,
            guided_timeout_s=args.guided_timeout,
            sysid=args.sysid,
            host=args.host,
            api_port=args.api_port,
            sim_port=args.sim_port,
            tcp_port=args.tcp_port,
        )
    except (OSError, ValueError) as exc:
        print(f"vehicle sim: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()

    def _on_signal(signum: int, frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGINT, _on_signal)
    print(
        json.dumps(
            {
                "event": "listening",
                "autopilot": sim.autopilot,
                "instance": sim.instance,
                "sysid": sim.sysid,
                "conn": sim.conn,
                "port": sim.port,
            }
        ),
        flush=True,
    )
    try:
        sim.run(stop)
    finally:
        sim.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
