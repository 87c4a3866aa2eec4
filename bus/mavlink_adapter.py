"""MAVLink adapter: one agent flies its own PX4 or ArduPilot multirotor.

``VehicleLink`` owns one pymavlink connection (``udp:``, ``udpin:``, ``udpout:``,
``tcp:``, or a serial port ``/dev/ttyAMA0:921600``). A receive thread parses
messages; a streaming thread sends the companion HEARTBEAT (1 Hz,
MAV_TYPE_ONBOARD_CONTROLLER) and SET_POSITION_TARGET_LOCAL_NED at ``rate_hz``.
Everything the agent sees is in the swarm frame (ENU about the scenario
reference, ``bus.frames.SwarmFrame``); conversion to the vehicle's local NED
frame (about its EKF origin) happens here.

Typical use (the agent process)::

    frame = SwarmFrame(47.397742, 8.545594, 488.0)
    with VehicleLink("udp:127.0.0.1:14540", frame) as link:
        link.wait_connected()               # HEARTBEAT -> "px4" or "ardupilot"
        link.wait_ready()                   # EKF origin and a fresh position (cold start: ~42 s)
        link.arm(); link.takeoff(5.0)
        link.wait_until(lambda s: s.pos_enu[2] > 4.5, 20.0, "take-off altitude")
        link.start_offboard()               # PX4: stream, then OFFBOARD; ArduPilot: GUIDED
        while running:
            s = link.law_state()            # the reference the law flies on (swarm frame)
            u = law(s, neighbours)          # commanded acceleration, ENU
            link.send_consensus(u) if inputs_fresh else link.hold("consensus input stale")
        link.land()

How consensus output becomes setpoints (``mapping="reference"``, the default; the
design and its measurements on ArduPilot's own SITL are in docs/field-guide.md,
section 3). Per axis the consensus law treats the vehicle as a double integrator
(paper Remark 1: x = [position, velocity], u = commanded acceleration). Autopilots
follow *trajectories* (ArduPilot GUIDED reshapes anything else with its own jerk-
and acceleration-limited shaping), so ``send_consensus(u)`` integrates u into a
reference trajectory (``bus.reference_trajectory``: the exact zero-order-hold double
integrator, limited to what the autopilot follows, on a leash to the vehicle), and
every streaming tick sends that reference, extrapolated to the send time (+
``lead_s``), as a consistent position + velocity + acceleration target.
``law_state()`` is what the law flies on: the reference, blended with the measured
vehicle by ``feedback`` (0: a cascade, the vehicle's lag outside the law's loop);
``applied_acceleration()`` is the limited u, for the law's disturbance observer.

``mapping="state"`` is the first design, kept to reproduce why it was replaced:
the measured state moved ``tau`` ahead with u (``p + v tau + u tau^2/2``,
``v + u tau``, ``u``). It rides on the vehicle's lagged, noisy measurement and
diverged on real ArduCopter (RMS 13-54 m).

type_mask: 0x0C00 (use position, velocity and acceleration; ignore yaw and yaw
rate). Both PX4 offboard (pos+vel+acc: acceleration and velocity as
feed-forward) and ArduPilot Copter >= 4.1 GUIDED ("pos+vel+accel",
0b110000000000 = 3072) honour it, in MAV_FRAME_LOCAL_NED (about the EKF origin).
With yaw ignored PX4 keeps its heading; on ArduPilot set WP_YAW_BEHAVIOR = 0.

Safety: every setpoint is clamped to ``LinkLimits`` (acceleration norm,
horizontal / climb / descent speed, geofence box in swarm ENU) with a
rate-limited log line; nothing non-finite is ever sent (refused, counted, and
the link holds); ``hold()`` and the feed watchdog (no ``send_consensus`` /
``send_setpoint`` for ``feed_timeout_s``) stream a hold at the vehicle's stopping
point, still in OFFBOARD/GUIDED. If this process dies the autopilot's own
failsafe acts (PX4 COM_OF_LOSS_T -> COM_OBL_RC_ACT; ArduPilot GUID_TIMEOUT).
"""

from __future__ import annotations

import collections
import logging
import math
import os
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

# pymavlink picks MAVLink 1 or 2 from this variable when a dialect is loaded.
os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from bus.frames import Geodetic, SwarmFrame, VehicleFrame, ned_to_enu  # noqa: E402
from bus.reference_trajectory import (  # noqa: E402
    ReferenceLimits,
    ReferenceTrajectory,
    check_limits,
)

log = logging.getLogger(__name__)

# PX4 custom_mode = main_mode << 16 | sub_mode << 24 (px4_custom_mode.h).
PX4_MAIN = {"MANUAL": 1, "ALTCTL": 2, "POSCTL": 3, "AUTO": 4, "ACRO": 5, "OFFBOARD": 6}
PX4_AUTO_SUB = {"READY": 1, "TAKEOFF": 2, "LOITER": 3, "MISSION": 4, "RTL": 5, "LAND": 6}


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """HEARTBEAT custom_mode of a PX4 main/sub mode."""
    return (main << 16) | (sub << 24)


PX4_MODES: dict[str, int] = {
    "MANUAL": px4_custom_mode(1),
    "ALTCTL": px4_custom_mode(2),
    "POSCTL": px4_custom_mode(3),
    "AUTO.TAKEOFF": px4_custom_mode(4, 2),
    "AUTO.LOITER": px4_custom_mode(4, 3),
    "AUTO.MISSION": px4_custom_mode(4, 4),
    "AUTO.RTL": px4_custom_mode(4, 5),
    "AUTO.LAND": px4_custom_mode(4, 6),
    "ACRO": px4_custom_mode(5),
    "OFFBOARD": px4_custom_mode(6),
}
# ArduPilot Copter custom_mode numbers.
ARDUPILOT_MODES: dict[str, int] = {
    "STABILIZE": 0,
    "ACRO": 1,
    "ALT_HOLD": 2,
    "AUTO": 3,
    "GUIDED": 4,
    "LOITER": 5,
    "RTL": 6,
    "CIRCLE": 7,
    "LAND": 9,
    "POSHOLD": 16,
    "BRAKE": 17,
    "SMART_RTL": 21,
}
HOLD_MODE = {"px4": "AUTO.LOITER", "ardupilot": "LOITER"}
# How send_consensus turns u into setpoints: "reference" integrates u into a consistent
# trajectory (bus.reference_trajectory); "state" is the first design (the measured state
# moved ahead with u), kept to show why it was replaced: it oscillates on real autopilots.
MAPPINGS = ("reference", "state")
OFFBOARD_MODE = {"px4": "OFFBOARD", "ardupilot": "GUIDED"}


def mode_name(autopilot: str, custom_mode: int) -> str:
    """Readable name of a HEARTBEAT custom_mode ("AUTO.LOITER", "GUIDED", ...)."""
    if autopilot == "px4":
        main = (custom_mode >> 16) & 0xFF
        sub = (custom_mode >> 24) & 0xFF
        key = px4_custom_mode(main, sub if main == PX4_MAIN["AUTO"] else 0)
        table = PX4_MODES
    else:
        key = custom_mode
        table = ARDUPILOT_MODES
    for name, value in table.items():
        if value == key:
            return name
    return f"UNKNOWN({custom_mode})"


# type_mask: bit set = field ignored.
TYPE_MASK_IGNORE_POS = 0b000000000111
TYPE_MASK_IGNORE_VEL = 0b000000111000
TYPE_MASK_IGNORE_ACC = 0b000111000000
TYPE_MASK_IGNORE_YAW = 0b010000000000
TYPE_MASK_IGNORE_YAW_RATE = 0b100000000000
TYPE_MASK_POS_VEL_ACC = TYPE_MASK_IGNORE_YAW | TYPE_MASK_IGNORE_YAW_RATE  # 0x0C00 = 3072


def type_mask_for(use_pos: bool, use_vel: bool, use_acc: bool) -> int:
    """type_mask using the given parts, yaw and yaw rate ignored."""
    mask = TYPE_MASK_POS_VEL_ACC
    if not use_pos:
        mask |= TYPE_MASK_IGNORE_POS
    if not use_vel:
        mask |= TYPE_MASK_IGNORE_VEL
    if not use_acc:
        mask |= TYPE_MASK_IGNORE_ACC
    return mask


MAV_COMP_ID_ONBOARD_COMPUTER = 191


class VehicleLinkError(RuntimeError):
    """A vehicle operation failed; the message says what and why."""


class CommandRejected(VehicleLinkError):
    """The autopilot answered a command with a result other than ACCEPTED."""

    def __init__(self, label: str, command: int, result: int, reason: str = "") -> None:
        self.command = command
        self.result = result
        why = f" ({reason})" if reason else ""
        super().__init__(f"{label} rejected: {result_name(result)}{why}")


class CommandTimeout(VehicleLinkError):
    """No COMMAND_ACK arrived within the timeout."""

    def __init__(self, command: int, timeout_s: float) -> None:
        self.command = command
        super().__init__(f"no COMMAND_ACK for {command_name(command)} within {timeout_s:g} s")


def result_name(result: int) -> str:
    entry = mavlink.enums["MAV_RESULT"].get(result)
    return entry.name if entry is not None else f"MAV_RESULT({result})"


def command_name(command: int) -> str:
    entry = mavlink.enums["MAV_CMD"].get(command)
    return entry.name if entry is not None else f"MAV_CMD({command})"


@dataclass(frozen=True)
class LinkLimits:
    """What the adapter will ever command, in the swarm frame.

    Speeds in m/s, acceleration norm in m/s^2; the geofence is an axis-aligned box
    in swarm ENU (``None``: no fence).
    """

    max_speed_xy: float = 5.0
    max_speed_up: float = 2.0
    max_speed_down: float = 1.0
    max_accel: float = 3.0
    fence_min_enu: tuple[float, float, float] | None = None
    fence_max_enu: tuple[float, float, float] | None = None

    def __post_init__(self) -> None:
        check_limits(self, ("max_speed_xy", "max_speed_up", "max_speed_down", "max_accel"))


@dataclass(frozen=True)
class VehicleState:
    """The vehicle's position and velocity in the swarm frame.

    ``stamp``: local monotonic time the LOCAL_POSITION_NED arrived; ``age``:
    seconds since then when this snapshot was taken.
    """

    pos_enu: np.ndarray
    vel_enu: np.ndarray
    stamp: float
    age: float

    def axis_major(self) -> list[float]:
        """[p_e, v_e, p_n, v_n, p_u, v_u]: the m = 3, n = 2 state of firmware_py.signals."""
        p, v = self.pos_enu, self.vel_enu
        return [float(p[0]), float(v[0]), float(p[1]), float(v[1]), float(p[2]), float(v[2])]


@dataclass(frozen=True)
class Setpoint:
    """A setpoint in the swarm frame; ``None`` parts are not sent (masked)."""

    pos_enu: np.ndarray | None = None
    vel_enu: np.ndarray | None = None
    acc_enu: np.ndarray | None = None

    def is_finite(self) -> bool:
        return all(
            part is None or bool(np.all(np.isfinite(part)))
            for part in (self.pos_enu, self.vel_enu, self.acc_enu)
        )


@dataclass(frozen=True)
class LinkStatus:
    """What the link knows about the vehicle, and its counters."""

    autopilot: str | None
    target_system: int | None
    mode: str | None
    armed: bool
    heartbeat_age: float
    relative_alt_m: float | None
    origin_source: str | None
    command_source: str
    counters: dict[str, int] = field(default_factory=dict)
    # The vehicle's clock (LOCAL_POSITION_NED time_boot_ms) against ours over the last
    # ~5 s: 1.0 on a real vehicle; below 1 a SITL that cannot keep real time on this
    # machine, whose tracking then lags every wall-clock trajectory. None until known.
    time_rate: float | None = None


def consensus_setpoint(
    pos_enu: np.ndarray, vel_enu: np.ndarray, u_enu: np.ndarray, lookahead_s: float
) -> Setpoint:
    """Setpoint that realises acceleration ``u`` from state (pos, vel), ``lookahead_s`` ahead."""
    tau = lookahead_s
    u = np.asarray(u_enu, dtype=float)
    p = np.asarray(pos_enu, dtype=float)
    v = np.asarray(vel_enu, dtype=float)
    return Setpoint(p + v * tau + 0.5 * u * tau * tau, v + u * tau, u.copy())


def clamp_setpoint(
    sp: Setpoint, limits: LinkLimits, current_pos_enu: np.ndarray | None
) -> tuple[Setpoint, frozenset[str]]:
    """Clamp a setpoint to the limits; returns it and which limits acted.

    Flags: "accel", "speed", "fence". At a fence face (the position setpoint, or
    the vehicle when no position is sent, on or beyond it) the outward components
    of velocity and acceleration are removed so the feed-forward does not push
    through the fence.
    """
    flags: set[str] = set()
    pos = None if sp.pos_enu is None else np.array(sp.pos_enu, dtype=float)
    vel = None if sp.vel_enu is None else np.array(sp.vel_enu, dtype=float)
    acc = None if sp.acc_enu is None else np.array(sp.acc_enu, dtype=float)
    if acc is not None:
        norm = float(np.linalg.norm(acc))
        if norm > limits.max_accel:
            acc *= limits.max_accel / norm
            flags.add("accel")
    if vel is not None:
        h = math.hypot(vel[0], vel[1])
        if h > limits.max_speed_xy:
            vel[0:2] *= limits.max_speed_xy / h
            flags.add("speed")
        if vel[2] > limits.max_speed_up or vel[2] < -limits.max_speed_down:
            vel[2] = min(max(vel[2], -limits.max_speed_down), limits.max_speed_up)
            flags.add("speed")
    if limits.fence_min_enu is not None:
        lo = np.asarray(limits.fence_min_enu, dtype=float)
        hi = np.asarray(limits.fence_max_enu, dtype=float)
        ref = pos if pos is not None else current_pos_enu
        if pos is not None:
            clamped = np.clip(pos, lo, hi)
            if np.any(clamped != pos):
                flags.add("fence")
            pos = clamped
        if ref is not None:
            at_low = np.asarray(ref) <= lo
            at_high = np.asarray(ref) >= hi
            for vec in (vel, acc):
                if vec is None:
                    continue
                outward = (at_low & (vec < 0.0)) | (at_high & (vec > 0.0))
                if np.any(outward):
                    vec[outward] = 0.0
                    flags.add("fence")
    return Setpoint(pos, vel, acc), frozenset(flags)


def parse_connection(conn: str, default_baud: int = 57600) -> tuple[str, int]:
    """Split ``serial:/dev/ttyAMA0:921600`` or ``/dev/ttyAMA0:921600`` into (device, baud)."""
    device = conn[len("serial:") :] if conn.startswith("serial:") else conn
    if device.startswith("/dev/") or device.upper().startswith("COM"):
        head, sep, tail = device.rpartition(":")
        if sep and tail.isdigit():
            return head, int(tail)
        return device, default_baud
    return conn, default_baud


class _RateLimitedLog:
    """At most one log line per key per interval; counts what it swallowed."""

    def __init__(self, logger: logging.Logger, interval_s: float = 2.0) -> None:
        self._logger = logger
        self._interval = interval_s
        self._last: dict[str, float] = {}
        self._suppressed: collections.Counter[str] = collections.Counter()

    def __call__(self, level: int, key: str, msg: str, *args: object) -> None:
        now = time.monotonic()
        if now - self._last.get(key, -math.inf) < self._interval:
            self._suppressed[key] += 1
            return
        n = self._suppressed.pop(key, 0)
        self._last[key] = now
        suffix = f" (+{n} similar)" if n else ""
        self._logger.log(level, msg + suffix, *args)


class VehicleLink:
    """A companion-computer link to one PX4 or ArduPilot multirotor.

    ``conn``: pymavlink connection string; ``frame``: the swarm frame; ``sysid`` /
    ``compid``: this companion's ids (default: the vehicle's system id, component
    191 = MAV_COMP_ID_ONBOARD_COMPUTER); ``target_system``: only talk to this
    vehicle (default: the first autopilot heard); ``rate_hz``: setpoint stream
    rate; ``limits``: clamps; ``feed_timeout_s``: watchdog on the agent's
    commands; ``state_timeout_s``: oldest state a consensus setpoint may be built
    from; ``origin_enu``: configured swarm-ENU position of the vehicle's EKF
    origin (skips GPS_GLOBAL_ORIGIN); ``prestream_s``: how long PX4 gets
    setpoints before OFFBOARD is requested; ``clock``: the swarm time base.
    """

    def __init__(
        self,
        conn: str,
        frame: SwarmFrame,
        *,
        sysid: int | None = None,
        compid: int = MAV_COMP_ID_ONBOARD_COMPUTER,
        target_system: int | None = None,
        rate_hz: float = 30.0,
        limits: LinkLimits | None = None,
        feed_timeout_s: float = 0.5,
        state_timeout_s: float = 0.5,
        origin_enu: Sequence[float] | None = None,
        prestream_s: float = 1.0,
        local_position_hz: float = 50.0,
        global_position_hz: float = 5.0,
        baud: int = 57600,
        clock: Callable[[], float] = time.monotonic,
        name: str | None = None,
        mapping: str = "reference",
        feedback: float = 0.0,
        lead_s: float = 0.0,
        reference_limits: ReferenceLimits | None = None,
    ) -> None:
        if not (math.isfinite(rate_hz) and rate_hz >= 2.5):
            raise ValueError("rate_hz must be >= 2.5 (PX4 leaves OFFBOARD below 2 Hz)")
        if mapping not in MAPPINGS:
            raise ValueError(f"mapping must be one of {', '.join(MAPPINGS)}, got {mapping!r}")
        if not (math.isfinite(feedback) and 0.0 <= feedback <= 1.0):
            raise ValueError(f"feedback must be in [0, 1], got {feedback!r}")
        if not (math.isfinite(lead_s) and 0.0 <= lead_s <= 0.5):
            raise ValueError(f"lead_s must be in [0, 0.5] s, got {lead_s!r}")
        self.mapping = mapping
        self.feedback = float(feedback)
        self.lead_s = float(lead_s)
        self.reference = ReferenceTrajectory(reference_limits)
        self.conn_string = conn
        self.frame = frame
        self.rate_hz = float(rate_hz)
        self.limits = limits or LinkLimits()
        self.feed_timeout_s = feed_timeout_s
        self.state_timeout_s = state_timeout_s
        self.prestream_s = prestream_s
        self._local_position_hz = local_position_hz
        self._global_position_hz = global_position_hz
        self._clock = clock
        self._log = log.getChild(name) if name else log
        self._rlog = _RateLimitedLog(self._log)
        self.counters: collections.Counter[str] = collections.Counter()

        self._sysid = sysid
        self._compid = compid
        self._target_system = target_system
        self._target_component = 1
        self._autopilot: str | None = None
        self._mode: str | None = None
        self._armed = False
        self._last_heartbeat = -math.inf
        self._relative_alt: float | None = None
        self._gps_fix: int | None = None  # GPS_RAW_INT.fix_type, when the autopilot sends it
        self._rate_anchor: tuple[float, int] | None = None
        self._time_rate: float | None = None
        self._prearm_ok: bool | None = None  # SYS_STATUS pre-arm bit, when it is reported
        self._prearm_text = ""  # the autopilot's last "PreArm: ..." STATUSTEXT
        self._home_amsl: float | None = None

        self._vframe: VehicleFrame | None = None
        self._origin_source: str | None = None
        if origin_enu is not None:
            self._vframe = VehicleFrame.from_offset(np.asarray(origin_enu, dtype=float))
            self._origin_source = "configured"
        self._local: tuple[np.ndarray, np.ndarray, float, int] | None = None
        self._last_rate_request = -math.inf
        self._last_origin_request = -math.inf

        self._source = "idle"  # idle | hold | setpoint | consensus
        self._hold_pos: np.ndarray | None = None
        self._user_sp: Setpoint | None = None
        self._u = np.zeros(3)
        self._feed_stamp = -math.inf
        self._last_sent: Setpoint | None = None

        self._lock = threading.RLock()
        self._send_lock = threading.Lock()
        self._cmd_lock = threading.Lock()
        self._ack_cond = threading.Condition()
        self._acks: dict[int, int] = {}
        self._closed = threading.Event()
        self._greet = False

        device, baud = parse_connection(conn, baud)
        try:
            self._mav = mavutil.mavlink_connection(
                device,
                baud=baud,
                source_system=sysid if sysid is not None else 1,
                source_component=compid,
                dialect="ardupilotmega",
                autoreconnect=device.startswith("tcp:"),
            )
        except ImportError as exc:  # pymavlink imports pyserial only for serial ports
            raise VehicleLinkError(
                f"cannot open MAVLink connection {conn!r}: serial ports need pyserial ({exc})"
            ) from exc
        except (OSError, ValueError) as exc:
            raise VehicleLinkError(f"cannot open MAVLink connection {conn!r}: {exc}") from exc
        self._rx = threading.Thread(target=self._rx_loop, name="mavlink-rx", daemon=True)
        self._tx = threading.Thread(target=self._tx_loop, name="mavlink-tx", daemon=True)
        self._rx.start()
        self._tx.start()

    # ------------------------------------------------------------------ lifecycle
    def close(self) -> None:
        """Stop both threads and close the connection (the autopilot's failsafe takes over)."""
        if self._closed.is_set():
            return
        self._closed.set()
        for t in (self._tx, self._rx):
            if t is not threading.current_thread():
                t.join(timeout=2.0)
        try:
            self._mav.close()
        except OSError:
            pass

    def __enter__(self) -> VehicleLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def autopilot(self) -> str | None:
        """ "px4" or "ardupilot" once a HEARTBEAT was heard, else None."""
        return self._autopilot

    def wait_connected(self, timeout: float = 10.0) -> str:
        """Wait for the autopilot's HEARTBEAT; returns "px4" or "ardupilot"."""
        self._wait(lambda: self._autopilot is not None, timeout)
        if self._autopilot is None:
            raise VehicleLinkError(
                f"no HEARTBEAT from a PX4/ArduPilot autopilot on {self.conn_string} "
                f"within {timeout:g} s"
            )
        return self._autopilot

    def readiness(self) -> list[tuple[str, bool | None]]:
        """Each stage a vehicle passes before it can fly, in order, and whether it has.

        ``None``: the autopilot does not report that stage (no GPS_RAW_INT, no pre-arm bit
        in SYS_STATUS); such a stage is shown but never waited for.
        """
        with self._lock:
            need_global = self._origin_source != "configured"
            gps = None if self._gps_fix is None else self._gps_fix >= 3
            position = self._missing_for_position() is None  # what wait_ready waits for
            armed = self._armed
            airborne = armed and (self._relative_alt or 0.0) > 0.5
            return [
                ("heartbeat", self._autopilot is not None),
                ("GPS 3-D fix", True if not need_global and gps is None else gps),
                ("EKF position", position),
                ("ready to arm", self._prearm_ok if not armed else True),
                ("armed", armed),
                ("airborne", airborne),
            ]

    def readiness_text(self) -> str:
        """``heartbeat ok, GPS 3-D fix ok, EKF position waiting, ...`` (for progress lines)."""
        parts = []
        for stage, done in self.readiness():
            parts.append(f"{stage} {'ok' if done else 'n/a' if done is None else 'waiting'}")
        return ", ".join(parts)

    def _missing_for_position(self) -> str | None:
        s = self.state()
        if self._autopilot is None:
            return "HEARTBEAT"
        if self._vframe is None:
            return "EKF origin (GPS_GLOBAL_ORIGIN or GLOBAL_POSITION_INT)"
        if s is None or s.age > self.state_timeout_s:
            return "fresh LOCAL_POSITION_NED"
        if self._origin_source != "configured" and self._home_amsl is None:
            return "GLOBAL_POSITION_INT"
        return None

    def wait_ready(
        self,
        timeout: float = 120.0,
        on_progress: Callable[[str, float], None] | None = None,
    ) -> VehicleState:
        """Wait until the vehicle's origin is known and a fresh position arrived.

        A real autopilot after power-on needs a GPS fix and a converged EKF first
        (ArduCopter SITL: ~42 s from launch); the default covers a cold start.
        ``on_progress(stage, elapsed_s)`` is called as each stage of ``readiness()``
        is reached. On time-out the error names what is missing and the stages.
        """
        t0 = time.monotonic()
        seen: set[str] = set()

        def check() -> bool:
            if on_progress is not None:
                for stage, done in self.readiness():
                    if done and stage not in seen:
                        seen.add(stage)
                        on_progress(stage, time.monotonic() - t0)
            return self._missing_for_position() is None

        self._wait(check, timeout)
        what = self._missing_for_position()
        if what is not None:
            gps = "" if self._gps_fix is None else f" (GPS fix type {self._gps_fix})"
            raise VehicleLinkError(
                f"vehicle not ready within {timeout:g} s: no {what}{gps}; {self.readiness_text()}"
            )
        state = self.state()
        assert state is not None
        return state

    def wait_armable(self, timeout: float) -> None:
        """Wait for the autopilot's pre-arm checks to pass (if it reports them)."""
        self._wait(lambda: self._prearm_ok is not False, timeout)
        if self._prearm_ok is False:
            why = f": {self._prearm_text}" if self._prearm_text else ""
            raise VehicleLinkError(f"pre-arm checks not passed within {timeout:g} s{why}")

    def wait_until(
        self, predicate: Callable[[VehicleState], bool], timeout: float, what: str
    ) -> VehicleState:
        """Wait until ``predicate(state())`` holds; raises VehicleLinkError naming ``what``."""

        def ok() -> bool:
            s = self.state()
            return s is not None and bool(predicate(s))

        self._wait(ok, timeout)
        s = self.state()
        if s is None or not predicate(s):
            raise VehicleLinkError(f"timed out after {timeout:g} s waiting for {what}")
        return s

    def _wait(self, cond: Callable[[], bool], timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while not cond() and time.monotonic() < deadline and not self._closed.is_set():
            time.sleep(0.01)

    # ------------------------------------------------------------------ reading
    def state(self) -> VehicleState | None:
        """Freshest position/velocity in the swarm frame, or None before the origin is known."""
        with self._lock:
            local, vframe = self._local, self._vframe
        if local is None or vframe is None:
            return None
        p_ned, v_ned, stamp, _ = local
        return VehicleState(
            vframe.position_to_swarm(p_ned), ned_to_enu(v_ned), stamp, self._clock() - stamp
        )

    def status(self) -> LinkStatus:
        with self._lock:
            return LinkStatus(
                autopilot=self._autopilot,
                target_system=self._target_system,
                mode=self._mode,
                armed=self._armed,
                heartbeat_age=self._clock() - self._last_heartbeat,
                relative_alt_m=self._relative_alt,
                origin_source=self._origin_source,
                command_source=self._source,
                counters=dict(self.counters),
                time_rate=self._time_rate,
            )

    def last_sent(self) -> Setpoint | None:
        """The last setpoint actually sent (swarm frame, after clamping)."""
        return self._last_sent

    # ------------------------------------------------------------------ commanding
    def send_consensus(self, u_enu: Sequence[float], now: float | None = None) -> bool:
        """Fly the consensus output: commanded acceleration (ENU, m/s^2). False if refused.

        ``now`` (default: ``clock()``) stamps the command for the feed watchdog; it must
        be in the link's ``clock`` time base. The setpoint itself is rebuilt at every
        streaming tick from this u and the freshest vehicle state.
        """
        u = np.asarray(u_enu, dtype=float)
        if u.shape != (3,):
            self.counters["invalid_input"] += 1
            self.hold(f"consensus input has shape {u.shape}, expected (3,)")
            return False
        if not np.all(np.isfinite(u)):
            self.counters["non_finite_refused"] += 1
            self.hold("non-finite consensus input refused")
            return False
        t = self._clock() if now is None else now
        with self._lock:
            self._u = u.copy()
            if self.mapping == "reference":
                ref = self.reference
                measured = self._measured_now(t)
                if not ref.engaged:
                    if measured is None:
                        return False  # nothing to start from; the stream keeps holding
                    ref.engage(measured[0], measured[1], t)
                ref.advance(u, t, None if measured is None else measured[0])
                for flag in ref.flags:
                    self.counters[f"reference_{flag}"] += 1
            self._source = "consensus"
            self._feed_stamp = t
        return True

    def applied_acceleration(self) -> np.ndarray:
        """The acceleration the vehicle is being flown with (ENU): the last consensus u
        after the reference's limits; with ``mapping="state"`` the u as sent."""
        with self._lock:
            if self.mapping == "reference" and self.reference.engaged:
                return self.reference.a.copy()
            return self._u.copy()

    def law_state(self, now: float | None = None) -> VehicleState | None:
        """The state the consensus law flies on (swarm frame), at ``now``.

        With ``mapping="reference"``: the reference trajectory at ``now`` blended with the
        vehicle's measured state, ``x_ref + feedback (x_vehicle - x_ref)``; before the
        reference is engaged (first step, after a hold) the measured state, which is where
        it will start. With ``mapping="state"``: the measured state. None if the vehicle's
        state is unknown.
        """
        if self.mapping == "state":
            return self.state()
        t = self._clock() if now is None else now
        with self._lock:
            measured = self._measured_now(t)
            if measured is None:
                return None
            if self.reference.engaged:
                ref_p, ref_v, _ = self.reference.at(t)
                f = self.feedback
                pos = ref_p + f * (measured[0] - ref_p)
                vel = ref_v + f * (measured[1] - ref_v)
                return VehicleState(pos, vel, t, 0.0)
        return VehicleState(measured[0], measured[1], t, 0.0)

    def _measured_now(self, t: float) -> tuple[np.ndarray, np.ndarray] | None:
        """The freshest measured (pos, vel), moved to ``t`` at constant velocity; None if stale."""
        s = self.state()
        if s is None or s.age > self.state_timeout_s:
            return None
        age = max(0.0, t - s.stamp)
        return s.pos_enu + s.vel_enu * age, s.vel_enu

    def send_setpoint(
        self,
        pos_enu: Sequence[float] | None,
        vel_enu: Sequence[float] | None = None,
        acc_enu: Sequence[float] | None = None,
        now: float | None = None,
    ) -> bool:
        """Stream a raw setpoint (swarm frame); ``None`` parts are masked. False if refused."""
        parts = []
        for part in (pos_enu, vel_enu, acc_enu):
            arr = None if part is None else np.asarray(part, dtype=float)
            if arr is not None and arr.shape != (3,):
                self.counters["invalid_input"] += 1
                self.hold(f"setpoint part has shape {arr.shape}, expected (3,)")
                return False
            parts.append(arr)
        sp = Setpoint(*parts)
        if all(p is None for p in parts):
            self.counters["invalid_input"] += 1
            self.hold("empty setpoint refused")
            return False
        if not sp.is_finite():
            self.counters["non_finite_refused"] += 1
            self.hold("non-finite setpoint refused")
            return False
        with self._lock:
            self._user_sp = sp
            self.reference.disengage()
            self._source = "setpoint"
            self._feed_stamp = self._clock() if now is None else now
        return True

    def hold(self, reason: str = "hold requested") -> None:
        """Stream a hold at the stopping point until the next send_* call."""
        with self._lock:
            self.reference.disengage()  # consensus resumes from where the vehicle is then
            if self._source != "hold":
                self._hold_pos = None  # latched at the next tick from the freshest state
                self._source = "hold"
                self.counters["holds"] += 1
        self._rlog(logging.WARNING, "hold", "holding position: %s", reason)

    def stop_streaming(self) -> None:
        """Stop sending setpoints (the autopilot's offboard-loss failsafe will act)."""
        with self._lock:
            self.reference.disengage()
            self._source = "idle"

    def arm(self, timeout: float = 3.0, retry_s: float = 0.0) -> None:
        """Arm the motors; raises CommandRejected / CommandTimeout saying why not.

        ``retry_s`` > 0: an autopilot that is not ready yet answers TEMPORARILY_REJECTED
        (PX4: "heading estimate not stable") or FAILED (ArduPilot: a pre-arm check); the
        command is then repeated every second for up to ``retry_s`` seconds.
        """
        deadline = time.monotonic() + retry_s
        retryable = (mavlink.MAV_RESULT_TEMPORARILY_REJECTED, mavlink.MAV_RESULT_FAILED)
        while True:
            try:
                self._command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,), "ARM", timeout)
                break
            except CommandRejected as exc:
                if exc.result not in retryable or time.monotonic() + 1.0 > deadline:
                    if self._prearm_text:
                        raise CommandRejected(
                            "ARM", exc.command, exc.result, self._prearm_text
                        ) from exc
                    raise
                self.counters["arm_retries"] += 1
                self._rlog(logging.INFO, "arm-retry", "ARM %s: retrying", result_name(exc.result))
                time.sleep(1.0)
        with self._lock:
            self._armed = True  # confirmed by the next HEARTBEAT

    def disarm(self, force: bool = False, timeout: float = 3.0) -> None:
        """Disarm (autopilots refuse in the air unless ``force``)."""
        p2 = 21196.0 if force else 0.0
        self._command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (0.0, p2), "DISARM", timeout)
        with self._lock:
            self._armed = False

    def set_mode(self, name: str, timeout: float = 3.0) -> None:
        """Switch the autopilot mode by name (``PX4_MODES`` / ``ARDUPILOT_MODES``)."""
        ap = self._require_autopilot()
        flag = float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
        if ap == "px4":
            if name not in PX4_MODES:
                raise VehicleLinkError(f"unknown PX4 mode {name!r}")
            cm = PX4_MODES[name]
            params = (flag, float((cm >> 16) & 0xFF), float((cm >> 24) & 0xFF))
        else:
            if name not in ARDUPILOT_MODES:
                raise VehicleLinkError(f"unknown ArduPilot mode {name!r}")
            params = (flag, float(ARDUPILOT_MODES[name]))
        self._command(mavlink.MAV_CMD_DO_SET_MODE, params, f"SET_MODE {name}", timeout)
        with self._lock:
            self._mode = name  # the next HEARTBEAT confirms; do not wait up to 1 s for it

    def takeoff(self, height_m: float, timeout: float = 3.0) -> None:
        """Take off to ``height_m`` above home (returns on ACK; see ``wait_until``)."""
        if not (math.isfinite(height_m) and height_m > 0.0):
            raise ValueError(f"take-off height must be finite and > 0, got {height_m!r}")
        ap = self._require_autopilot()
        nan = math.nan
        if ap == "px4":
            self._wait(lambda: self._home_amsl is not None, timeout)
            if self._home_amsl is None:
                raise VehicleLinkError("TAKEOFF needs the home altitude: no GLOBAL_POSITION_INT")
            # PX4 reads param7 as an AMSL altitude.
            params = (nan, 0.0, 0.0, nan, nan, nan, self._home_amsl + height_m)
        else:
            if self._mode != "GUIDED":
                self.set_mode("GUIDED", timeout)
            # ArduPilot reads param7 as metres above home.
            params = (0.0, 0.0, 0.0, nan, 0.0, 0.0, height_m)
        self._command(mavlink.MAV_CMD_NAV_TAKEOFF, params, "TAKEOFF", timeout)

    def land(self, timeout: float = 3.0) -> None:
        """Stop streaming and land where the vehicle is."""
        ap = self._require_autopilot()
        self.stop_streaming()
        if ap == "px4":
            nan = math.nan
            self._command(
                mavlink.MAV_CMD_NAV_LAND, (0.0, 0.0, 0.0, nan, nan, nan, nan), "LAND", timeout
            )
        else:
            self.set_mode("LAND", timeout)

    def start_offboard(self, timeout: float = 3.0) -> None:
        """Hand control to this link: PX4 OFFBOARD (setpoints first), ArduPilot GUIDED."""
        ap = self._require_autopilot()
        if self.state() is None:
            raise VehicleLinkError("cannot start offboard: no vehicle position yet")
        if ap == "px4":
            sent = self.counters["setpoints_sent"]
            self.hold("pre-streaming setpoints before OFFBOARD")
            self._wait(lambda: self.counters["setpoints_sent"] > sent, timeout)
            if self.counters["setpoints_sent"] == sent:
                raise VehicleLinkError("cannot start offboard: no setpoint could be streamed")
            # PX4 wants the stream to have lasted prestream_s; margin for tick phase.
            time.sleep(self.prestream_s + 2.0 / self.rate_hz)
            self.set_mode("OFFBOARD", timeout)
        else:
            self.set_mode("GUIDED", timeout)
            self.hold("GUIDED engaged, waiting for the agent")

    def _require_autopilot(self) -> str:
        if self._autopilot is None:
            raise VehicleLinkError(f"no autopilot heard on {self.conn_string} yet")
        return self._autopilot

    def _command(self, command: int, params: Sequence[float], label: str, timeout: float) -> None:
        """COMMAND_LONG with retransmission until COMMAND_ACK or ``timeout``."""
        target = self._target_system
        if target is None:
            raise VehicleLinkError(f"{label}: no autopilot heard on {self.conn_string} yet")
        p = list(params) + [0.0] * (7 - len(params))
        with self._cmd_lock:
            with self._ack_cond:
                self._acks.pop(command, None)
            deadline = time.monotonic() + timeout
            confirmation = 0
            next_send = time.monotonic()
            while True:
                now = time.monotonic()
                if now >= next_send and confirmation < 3:
                    with self._send_lock:
                        self._mav.mav.command_long_send(
                            target, self._target_component, command, confirmation, *p
                        )
                    self.counters["commands_sent"] += 1
                    confirmation += 1
                    next_send = now + min(1.0, timeout / 3.0)
                with self._ack_cond:
                    result = self._acks.get(command)
                    if result is None or result == mavlink.MAV_RESULT_IN_PROGRESS:
                        self._ack_cond.wait(max(0.0, min(deadline, next_send) - now))
                        result = self._acks.get(command)
                if result is not None and result != mavlink.MAV_RESULT_IN_PROGRESS:
                    if result == mavlink.MAV_RESULT_ACCEPTED:
                        return
                    self.counters["command_rejections"] += 1
                    raise CommandRejected(label, command, result)
                if time.monotonic() >= deadline:
                    self.counters["command_timeouts"] += 1
                    raise CommandTimeout(command, timeout)

    # ------------------------------------------------------------------ threads
    def _rx_loop(self) -> None:
        while not self._closed.is_set():
            try:
                msg = self._mav.recv_match(blocking=True, timeout=0.1)
            except Exception as exc:  # noqa: BLE001 - the link must outlive a bad read
                if self._closed.is_set():
                    return
                self.counters["rx_errors"] += 1
                self._rlog(logging.WARNING, "rx", "MAVLink receive error: %s", exc)
                time.sleep(0.1)
                continue
            if msg is None:
                continue
            try:
                self._on_message(msg)
            except Exception as exc:  # noqa: BLE001
                self.counters["rx_handler_errors"] += 1
                self._rlog(logging.WARNING, "rx-h", "bad %s: %s", msg.get_type(), exc)

    def _on_message(self, msg: mavlink.MAVLink_message) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self.counters["rx_bad"] += 1
            return
        self.counters["rx_messages"] += 1
        src = msg.get_srcSystem()
        if kind == "HEARTBEAT":
            self._on_heartbeat(msg)
            return
        if self._target_system is None or src != self._target_system:
            return
        now = self._clock()
        if kind == "LOCAL_POSITION_NED":
            p = np.array([msg.x, msg.y, msg.z], dtype=float)
            v = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
            if not (np.all(np.isfinite(p)) and np.all(np.isfinite(v))):
                self.counters["state_rejected_non_finite"] += 1
                return
            with self._lock:
                self._local = (p, v, now, msg.time_boot_ms)
                self._track_time_rate(now, msg.time_boot_ms)
        elif kind == "GLOBAL_POSITION_INT":
            self._on_global(msg)
        elif kind == "GPS_GLOBAL_ORIGIN":
            origin = Geodetic(msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)
            self._set_origin(origin, "GPS_GLOBAL_ORIGIN")
        elif kind == "COMMAND_ACK":
            with self._ack_cond:
                self._acks[msg.command] = msg.result
                self._ack_cond.notify_all()
            if msg.command in (
                mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                mavlink.MAV_CMD_REQUEST_MESSAGE,
            ) and msg.result not in (mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_IN_PROGRESS):
                self._rlog(
                    logging.INFO,
                    f"ack{msg.command}",
                    "%s: %s",
                    command_name(msg.command),
                    result_name(msg.result),
                )
        elif kind == "STATUSTEXT":
            self.counters["statustext"] += 1
            text = str(msg.text)
            if text.lower().startswith(("prearm", "preflight fail", "arming denied")):
                self._prearm_text = text
            self._log.info("autopilot: %s", text)
        elif kind == "GPS_RAW_INT":
            self._gps_fix = int(msg.fix_type)
        elif kind == "SYS_STATUS":
            bit = mavlink.MAV_SYS_STATUS_PREARM_CHECK
            if msg.onboard_control_sensors_present & bit:
                self._prearm_ok = bool(msg.onboard_control_sensors_health & bit)

    def _track_time_rate(self, now: float, boot_ms: int) -> None:
        """Vehicle seconds per link second over windows of ~5 s (caller holds the lock)."""
        anchor = self._rate_anchor
        if anchor is None or boot_ms < anchor[1]:  # first sample, or the autopilot rebooted
            self._rate_anchor = (now, boot_ms)
            return
        span = now - anchor[0]
        if span >= 5.0:
            self._time_rate = (boot_ms - anchor[1]) * 1e-3 / span
            self._rate_anchor = (now, boot_ms)
            if self._time_rate < 0.95:
                self._rlog(
                    logging.WARNING,
                    "time-rate",
                    "the vehicle's clock runs at %.2fx real time (a SITL starved of CPU?): "
                    "its tracking will lag",
                    self._time_rate,
                )

    def _on_heartbeat(self, msg: mavlink.MAVLink_heartbeat_message) -> None:
        kinds = {
            mavlink.MAV_AUTOPILOT_PX4: "px4",
            mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA: "ardupilot",
        }
        ap = kinds.get(msg.autopilot)
        src = msg.get_srcSystem()
        if ap is None or msg.type in (mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_ONBOARD_CONTROLLER):
            return
        if self._target_system is not None and src != self._target_system:
            return
        with self._lock:
            if self._autopilot is None:
                self._autopilot = ap
                self._target_system = src
                self._target_component = msg.get_srcComponent()
                if self._sysid is None:
                    self._mav.mav.srcSystem = src
                self._log.info("autopilot %s, system %d on %s", ap, src, self.conn_string)
                self._greet = True  # answer at once: a UDP autopilot learns our address
            self._mode = mode_name(ap, msg.custom_mode)
            self._armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            self._last_heartbeat = self._clock()

    def _on_global(self, msg: mavlink.MAVLink_global_position_int_message) -> None:
        g = Geodetic(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3)
        if not g.is_finite():
            self.counters["state_rejected_non_finite"] += 1
            return
        with self._lock:
            self._relative_alt = msg.relative_alt * 1e-3
            self._home_amsl = g.alt_m - self._relative_alt
            local = self._local
            need = self._vframe is None
        if need and local is not None:
            p, v, _, boot_ms = local
            dt = (msg.time_boot_ms - boot_ms) * 1e-3
            if abs(dt) <= 0.1:
                frame = VehicleFrame.from_global_and_local(self.frame, g, p + v * dt)
                with self._lock:
                    if self._vframe is None:
                        self._vframe = frame
                        self._origin_source = "GLOBAL_POSITION_INT"
                self._log.info("origin derived from GLOBAL_POSITION_INT - LOCAL_POSITION_NED")

    def _set_origin(self, origin: Geodetic, source: str) -> None:
        if not origin.is_finite():
            self.counters["state_rejected_non_finite"] += 1
            return
        with self._lock:
            if self._origin_source == "configured":
                return
            frame = VehicleFrame.from_origin(self.frame, origin)
            old = self._vframe
            self._vframe = frame
            self._origin_source = source
        if old is not None:
            moved = float(np.linalg.norm(np.subtract(frame.origin_enu, old.origin_enu)))
            if moved > 0.5:
                self._log.warning("vehicle EKF origin moved by %.1f m", moved)

    def _tx_loop(self) -> None:
        period = 1.0 / self.rate_hz
        next_tick = time.monotonic()
        next_heartbeat = next_tick
        while not self._closed.is_set():
            now_mono = time.monotonic()
            try:
                if now_mono >= next_heartbeat or self._greet:
                    self._greet = False
                    next_heartbeat = now_mono + 1.0
                    with self._send_lock:
                        self._mav.mav.heartbeat_send(
                            mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                            mavlink.MAV_AUTOPILOT_INVALID,
                            0,
                            0,
                            mavlink.MAV_STATE_ACTIVE,
                        )
                if self._autopilot is not None:
                    self._maintain_streams(now_mono)
                    self._stream_tick(period)
            except Exception as exc:  # noqa: BLE001 - keep streaming whatever happens
                self.counters["tx_errors"] += 1
                self._rlog(logging.WARNING, "tx", "MAVLink send error: %s", exc)
            next_tick += period
            delay = next_tick - time.monotonic()
            if delay < -period:
                next_tick = time.monotonic()  # fell behind: do not burst
                delay = 0.0
            self._closed.wait(max(0.0, delay))

    def _background_command(self, command: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        with self._send_lock:
            self._mav.mav.command_long_send(
                self._target_system, self._target_component, command, 0, *p
            )

    def _maintain_streams(self, now_mono: float) -> None:
        """Ask for telemetry rates, and for the origin until known (re-asks if they stop)."""
        with self._lock:
            local = self._local
            have_origin = self._vframe is not None
        stale = local is None or self._clock() - local[2] > 2.0
        first = self._last_rate_request == -math.inf
        if first or (stale and now_mono - self._last_rate_request > 2.0):
            self._last_rate_request = now_mono
            self._background_command(
                mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                float(mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED),
                1e6 / self._local_position_hz,
            )
            self._background_command(
                mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                float(mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT),
                1e6 / self._global_position_hz,
            )
            # Readiness: the GPS fix and the pre-arm state, once a second.
            for msg_id in (mavlink.MAVLINK_MSG_ID_GPS_RAW_INT, mavlink.MAVLINK_MSG_ID_SYS_STATUS):
                self._background_command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, float(msg_id), 1e6)
        if not have_origin and now_mono - self._last_origin_request > 1.0:
            self._last_origin_request = now_mono
            self._background_command(
                mavlink.MAV_CMD_REQUEST_MESSAGE, float(mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)
            )

    def _stream_tick(self, period: float) -> None:
        sp = self._next_setpoint(period)
        if sp is None:
            return
        sp, flags = clamp_setpoint(sp, self.limits, self._current_pos())
        for flag in flags:
            self.counters[f"clamped_{flag}"] += 1
            self._rlog(logging.WARNING, f"clamp-{flag}", "setpoint clamped by the %s limit", flag)
        if not sp.is_finite():
            # Cannot happen from finite inputs, but never put a NaN on the wire.
            self.counters["non_finite_refused"] += 1
            self.hold("non-finite setpoint computed")
            return
        self._send_setpoint_message(sp)

    def _current_pos(self) -> np.ndarray | None:
        s = self.state()
        return None if s is None else s.pos_enu

    def _next_setpoint(self, period: float) -> Setpoint | None:
        now = self._clock()
        with self._lock:
            source = self._source
            if source in ("consensus", "setpoint") and now - self._feed_stamp > self.feed_timeout_s:
                self.counters["watchdog_holds"] += 1
                self._hold_pos = None
                self.reference.disengage()
                self._source = source = "hold"
                self._rlog(
                    logging.WARNING,
                    "watchdog",
                    "no command from the agent for %.2f s: holding",
                    now - self._feed_stamp,
                )
            u = self._u
            user_sp = self._user_sp
        if source == "idle":
            return None
        state = self.state()
        if source == "consensus":
            if state is None or state.age > self.state_timeout_s:
                self.counters["state_stale_holds"] += 1
                self.hold("vehicle state stale: holding instead of flying consensus")
                source = "hold"
            elif self.mapping == "reference":
                with self._lock:
                    if self.reference.engaged:
                        pos, vel, acc = self.reference.at(now + self.lead_s)
                        return Setpoint(pos, vel, acc)
                source = "hold"
            else:
                return consensus_setpoint(state.pos_enu, state.vel_enu, u, state.age + 0.5 * period)
        if source == "setpoint":
            return user_sp
        with self._lock:
            if self._hold_pos is None and state is not None:
                self._hold_pos = self._stopping_point(state)
            hold_pos = self._hold_pos
        if hold_pos is None:
            return None  # no position at all: nothing sound to send; autopilot failsafe acts
        return Setpoint(hold_pos, np.zeros(3), np.zeros(3))

    def _stopping_point(self, state: VehicleState) -> np.ndarray:
        """Where the vehicle comes to rest braking at the reference's acceleration limits.

        Holding at the present position instead asks a fast vehicle to come back to where
        it was, through its own overshoot (the autopilots' own hold modes brake to a
        stopping point too).
        """
        lim = self.reference.limits
        v = state.vel_enu
        p = state.pos_enu.copy()
        h = math.hypot(v[0], v[1])
        p[0:2] += v[0:2] * (h / (2.0 * lim.max_accel_xy))
        p[2] += v[2] * (abs(v[2]) / (2.0 * lim.max_accel_z))
        return p

    def _send_setpoint_message(self, sp: Setpoint) -> None:
        with self._lock:
            vframe = self._vframe
        if vframe is None:
            return
        zero = np.zeros(3)
        pos = vframe.position_to_local(sp.pos_enu) if sp.pos_enu is not None else zero
        vel = vframe.vector_to_local(sp.vel_enu) if sp.vel_enu is not None else zero
        acc = vframe.vector_to_local(sp.acc_enu) if sp.acc_enu is not None else zero
        mask = type_mask_for(sp.pos_enu is not None, sp.vel_enu is not None, sp.acc_enu is not None)
        boot_ms = int(time.monotonic() * 1000.0) & 0xFFFFFFFF
        with self._send_lock:
            self._mav.mav.set_position_target_local_ned_send(
                boot_ms,
                self._target_system,
                self._target_component,
                mavlink.MAV_FRAME_LOCAL_NED,
                mask,
                *pos.tolist(),
                *vel.tolist(),
                *acc.tolist(),
                0.0,
                0.0,
            )
        self._last_sent = sp
        self.counters["setpoints_sent"] += 1
