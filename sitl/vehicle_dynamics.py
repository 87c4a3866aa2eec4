"""Translational multirotor dynamics and an autopilot-like position controller.

Plant (python-control style, ``f(t, x, u, params) -> dx``), local NED frame:

  state ``x`` (9): position p (3), velocity v (3), specific thrust s (3, m/s^2,
  the thrust force divided by mass, as a vector; hovering: s = (0, 0, -g));
  input ``u`` (3): commanded kinematic acceleration a_cmd (m/s^2).

  p' = v
  v' = s + g e_D - k_drag (v - w(t))          linear drag relative to the air
  s' = (sat(a_cmd - g e_D) - s) / tau          first-order motor/attitude lag

``sat`` clamps the demanded thrust vector the way PX4 does (vertical first):
up-thrust in [min, max], then the horizontal part limited by the tilt angle and by
what is left of the maximum thrust. ``w(t)`` is the wind: a mean plus a seeded sum
of sinusoids (deterministic, continuous, so RK4 sees a smooth function).

Controller (``PositionController``): cascaded P on position -> velocity with
velocity feed-forward, PI on velocity -> acceleration with acceleration
feed-forward, like PX4's MPC and ArduPilot's AC_PosControl. Each of the three
setpoint parts may be absent, mirroring the SET_POSITION_TARGET_LOCAL_NED
type_mask. Ground contact is handled by the caller (it is not smooth).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

GRAVITY = 9.80665
STATE_SIZE = 9
_G_NED = np.array([0.0, 0.0, GRAVITY])


@dataclass(frozen=True)
class WindModel:
    """Mean wind plus gusts as a sum of sinusoids with seeded frequencies and phases.

    ``gust_std``: standard deviation of each gust component (m/s); the spectrum is
    spread over ``n_modes`` frequencies in [0.05, 1.0] Hz.
    """

    mean_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gust_std: float = 0.0
    seed: int = 0
    n_modes: int = 8
    _freqs: np.ndarray = field(init=False, repr=False, compare=False)
    _phases: np.ndarray = field(init=False, repr=False, compare=False)
    _amps: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        rng = np.random.default_rng(self.seed)
        freqs = 2.0 * math.pi * rng.uniform(0.05, 1.0, size=(3, self.n_modes))
        phases = rng.uniform(0.0, 2.0 * math.pi, size=(3, self.n_modes))
        # Equal power per mode: variance of sum = n * A^2 / 2 = gust_std^2.
        amp = self.gust_std * math.sqrt(2.0 / self.n_modes) if self.n_modes else 0.0
        amps = np.full((3, self.n_modes), amp)
        amps[2] *= 0.3  # vertical gusts are weaker near the ground
        object.__setattr__(self, "_freqs", freqs)
        object.__setattr__(self, "_phases", phases)
        object.__setattr__(self, "_amps", amps)

    def velocity(self, t: float) -> np.ndarray:
        """Air velocity (NED, m/s) at time t."""
        gust = np.sum(self._amps * np.sin(self._freqs * t + self._phases), axis=1)
        return np.asarray(self.mean_ned, dtype=float) + gust


@dataclass(frozen=True)
class VehicleParams:
    """Physical limits of a small quadrotor (defaults: a 1.5 kg class X500-like frame)."""

    drag_per_s: float = 0.3
    lag_tau_s: float = 0.08
    max_tilt_deg: float = 35.0
    max_thrust: float = 2.0 * GRAVITY
    min_thrust: float = 0.15 * GRAVITY
    wind: WindModel = field(default_factory=WindModel)


def clamp_thrust(a_cmd: np.ndarray, params: VehicleParams) -> np.ndarray:
    """Specific-thrust vector (NED) for a commanded acceleration, within thrust and tilt limits."""
    demand = np.asarray(a_cmd, dtype=float) - _G_NED
    up = min(max(-demand[2], params.min_thrust), params.max_thrust)
    h = demand[:2]
    h_norm = math.hypot(h[0], h[1])
    h_max = min(
        up * math.tan(math.radians(params.max_tilt_deg)),
        math.sqrt(max(params.max_thrust**2 - up**2, 0.0)),
    )
    if h_norm > h_max:
        h = h * (h_max / h_norm)
    return np.array([h[0], h[1], -up])


def f(t: float, x: np.ndarray, u: np.ndarray, params: VehicleParams) -> np.ndarray:
    """State derivative of the translational dynamics (see module docstring)."""
    v = x[3:6]
    s = x[6:9]
    dx = np.empty(STATE_SIZE)
    dx[0:3] = v
    dx[3:6] = s + _G_NED - params.drag_per_s * (v - params.wind.velocity(t))
    dx[6:9] = (clamp_thrust(u, params) - s) / params.lag_tau_s
    return dx


def f_motors_off(t: float, x: np.ndarray, u: np.ndarray, params: VehicleParams) -> np.ndarray:
    """Dynamics with the motors stopped (disarmed): thrust decays to zero."""
    v = x[3:6]
    s = x[6:9]
    dx = np.empty(STATE_SIZE)
    dx[0:3] = v
    dx[3:6] = s + _G_NED - params.drag_per_s * (v - params.wind.velocity(t))
    dx[6:9] = -s / params.lag_tau_s
    return dx


Dynamics = Callable[[float, np.ndarray, np.ndarray, VehicleParams], np.ndarray]


def rk4_step(
    fun: Dynamics, t: float, x: np.ndarray, u: np.ndarray, dt: float, params: VehicleParams
) -> np.ndarray:
    """One classical Runge-Kutta step with the input held over the step."""
    k1 = fun(t, x, u, params)
    k2 = fun(t + 0.5 * dt, x + 0.5 * dt * k1, u, params)
    k3 = fun(t + 0.5 * dt, x + 0.5 * dt * k2, u, params)
    k4 = fun(t + dt, x + dt * k3, u, params)
    return x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def hover_state(p_ned: np.ndarray) -> np.ndarray:
    """A state at rest at ``p_ned`` with hover thrust."""
    x = np.zeros(STATE_SIZE)
    x[0:3] = p_ned
    x[8] = -GRAVITY
    return x


@dataclass(frozen=True)
class ControllerGains:
    """Position/velocity loop gains and limits (PX4 MPC_* defaults, rounded)."""

    kp_xy: float = 0.95
    kp_z: float = 1.0
    kv_xy: float = 1.8
    kv_z: float = 4.0
    ki_xy: float = 0.4
    ki_z: float = 2.0
    max_speed_xy: float = 12.0
    max_speed_up: float = 3.0
    max_speed_down: float = 1.5
    max_accel_xy: float = 5.0
    max_integral: float = 3.0


# ArduCopter's AC_PosControl defaults (PSC_NE_POS_P 1, PSC_NE_VEL_P 2, PSC_NE_VEL_I 1);
# with GuidedTargetShaper they reproduce the real SITL's recorded responses
# (tests/test_guided_trace.py).
ARDUPILOT_GAINS = ControllerGains(kp_xy=1.0, kv_xy=2.0, ki_xy=1.0)


class PositionController:
    """Cascaded position/velocity controller: setters, ``update``, getters; no I/O."""

    def __init__(self, gains: ControllerGains | None = None) -> None:
        self.gains = gains or ControllerGains()
        self._pos: np.ndarray | None = None
        self._vel: np.ndarray | None = None
        self._acc: np.ndarray | None = None
        self._integral = np.zeros(3)
        self._vel_sp = np.zeros(3)
        self._acc_cmd = np.zeros(3)
        self._up_limit = self.gains.max_speed_up

    def set_target(
        self,
        pos: np.ndarray | None = None,
        vel: np.ndarray | None = None,
        acc: np.ndarray | None = None,
    ) -> None:
        """Set the setpoint; ``None`` parts are ignored (like type_mask bits)."""
        self._pos = None if pos is None else np.array(pos, dtype=float)
        self._vel = None if vel is None else np.array(vel, dtype=float)
        self._acc = None if acc is None else np.array(acc, dtype=float)

    def set_climb_limit(self, max_up: float | None) -> None:
        """Override the climb-speed limit (take-off uses a gentler one); None restores."""
        self._up_limit = self.gains.max_speed_up if max_up is None else max_up

    def reset(self) -> None:
        """Clear the integrator (mode changes, take-off)."""
        self._integral[:] = 0.0

    def target(self) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]:
        return self._pos, self._vel, self._acc

    def update(self, p: np.ndarray, v: np.ndarray, dt: float) -> np.ndarray:
        """Commanded acceleration (NED) for the measured position and velocity."""
        g = self.gains
        acc_ff = self._acc if self._acc is not None else np.zeros(3)
        if self._pos is None and self._vel is None:
            # Acceleration-only setpoint: open loop, as PX4 and ArduPilot do.
            self._acc_cmd = acc_ff.copy()
            return self._acc_cmd
        vel_sp = self._vel.copy() if self._vel is not None else np.zeros(3)
        if self._pos is not None:
            err = self._pos - p
            vel_sp[0:2] += g.kp_xy * err[0:2]
            vel_sp[2] += g.kp_z * err[2]
        h = math.hypot(vel_sp[0], vel_sp[1])
        xy_limited = h > g.max_speed_xy
        if xy_limited:
            vel_sp[0:2] *= g.max_speed_xy / h
        z_limited = not (-self._up_limit <= vel_sp[2] <= g.max_speed_down)
        vel_sp[2] = min(max(vel_sp[2], -self._up_limit), g.max_speed_down)
        self._vel_sp = vel_sp
        verr = vel_sp - v
        kv = np.array([g.kv_xy, g.kv_xy, g.kv_z])
        ki = np.array([g.ki_xy, g.ki_xy, g.ki_z])
        # Anti-windup: no integration on axes whose velocity setpoint hit a speed limit, so
        # take-off and long moves do not wind up the integrator and overshoot.
        free = np.array([not xy_limited, not xy_limited, not z_limited])
        self._integral = np.clip(
            self._integral + free * ki * verr * dt, -g.max_integral, g.max_integral
        )
        acc = acc_ff + kv * verr + self._integral
        h = math.hypot(acc[0], acc[1])
        if h > g.max_accel_xy:
            acc[0:2] *= g.max_accel_xy / h
        self._acc_cmd = acc
        return acc

    def velocity_setpoint(self) -> np.ndarray:
        return self._vel_sp.copy()

    def acceleration_command(self) -> np.ndarray:
        return self._acc_cmd.copy()


def sqrt_controller(error: float, p: float, second_order_limit: float, dt: float) -> float:
    """ArduPilot's square-root controller: linear near zero, constant-deceleration beyond.

    The correction (a rate) that closes ``error`` with gain ``p`` while never asking for
    more than ``second_order_limit`` of its derivative, and never overshooting in ``dt``.
    """
    if second_order_limit <= 0.0:
        correction = error * p
    else:
        linear = second_order_limit / (p * p)
        if error > linear:
            correction = math.sqrt(2.0 * second_order_limit * (error - 0.5 * linear))
        elif error < -linear:
            correction = -math.sqrt(2.0 * second_order_limit * (-error - 0.5 * linear))
        else:
            correction = error * p
    if dt > 0.0:
        bound = abs(error) / dt
        correction = min(max(correction, -bound), bound)
    return correction


def sqrt_controller_accel(
    error: float, rate_cmd: float, rate_state: float, p: float, second_order_limit: float
) -> float:
    """The rate of change of ``sqrt_controller``'s output along the motion (chain rule).

    Added to the velocity correction it brakes an approach before it overshoots
    (ArduPilot's ``sqrt_controller_accel``); zero when moving away from the target.
    """
    if rate_cmd * rate_state <= 0.0:
        return 0.0
    if second_order_limit <= 0.0 or abs(error) <= second_order_limit / (p * p):
        return -p * rate_state
    return -(second_order_limit / abs(rate_cmd)) * rate_state


@dataclass(frozen=True)
class ShapingLimits:
    """ArduCopter GUIDED's kinematic limits (its defaults): WPNAV_ACCEL, WPNAV_ACCEL_Z,
    PSC_JERK_NE, PSC_JERK_U (m/s^2, m/s^3)."""

    accel_xy: float = 2.5
    accel_z: float = 1.0
    jerk_xy: float = 5.0
    jerk_z: float = 5.0


class GuidedTargetShaper:
    """ArduCopter GUIDED's target shaping (AC_PosControl ``input_pos_vel_accel``), per axis.

    ArduPilot does not track the target it is sent: it keeps its own desired position,
    velocity and acceleration and moves them towards the sent ones with jerk- and
    acceleration-limited shaping (``shape_pos_vel_accel``: a square-root controller on
    the position error with gain k_v = jerk / accel, a P on the velocity error, the sent
    acceleration as feed-forward, the result jerk-limited). Between messages it
    integrates the sent velocity and acceleration forward. A consistent target within
    the limits passes through unchanged; an inconsistent or too fast one is reshaped,
    with lag. Setters, ``update(dt)``, getters; no I/O.
    """

    def __init__(self, limits: ShapingLimits | None = None) -> None:
        self.limits = limits or ShapingLimits()
        lim = self.limits
        self._accel = np.array([lim.accel_xy, lim.accel_xy, lim.accel_z])
        self._jerk = np.array([lim.jerk_xy, lim.jerk_xy, lim.jerk_z])
        self._kv = self._jerk / self._accel
        self._in_pos: np.ndarray | None = None
        self._in_vel: np.ndarray | None = None
        self._in_acc: np.ndarray | None = None
        self.pos = np.zeros(3)
        self.vel = np.zeros(3)
        self.acc = np.zeros(3)

    def reset(self, pos: np.ndarray, vel: np.ndarray) -> None:
        """Desired state at the vehicle's (ArduPilot's init_NE/U_controller)."""
        self.pos = np.array(pos, dtype=float)
        self.vel = np.array(vel, dtype=float)
        self.acc = np.zeros(3)

    def set_input(
        self, pos: np.ndarray | None, vel: np.ndarray | None, acc: np.ndarray | None
    ) -> None:
        """A new target; ``None`` parts are absent (type_mask), taken as zero rates."""
        self._in_pos = None if pos is None else np.array(pos, dtype=float)
        self._in_vel = np.zeros(3) if vel is None else np.array(vel, dtype=float)
        self._in_acc = np.zeros(3) if acc is None else np.array(acc, dtype=float)

    def update(self, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Advance by ``dt``; returns the desired (pos, vel, acc) the controller tracks."""
        vel_in, acc_in = self._in_vel, self._in_acc
        if vel_in is None or acc_in is None:
            return self.pos, self.vel, self.acc
        if self._in_pos is not None:
            self._in_pos += vel_in * dt + 0.5 * acc_in * dt * dt
        vel_in += acc_in * dt
        self.pos += self.vel * dt + 0.5 * self.acc * dt * dt
        self.vel += self.acc * dt
        for k in range(3):
            accel, jerk, kv = self._accel[k], self._jerk[k], self._kv[k]
            if self._in_pos is not None:
                error = self._in_pos[k] - self.pos[k]
                correction = sqrt_controller(error, kv, accel, dt)
                closing = self.vel[k] - vel_in[k]
                correction += sqrt_controller_accel(error, correction, closing, kv, accel) / kv
                target = (vel_in[k] + correction - self.vel[k]) * kv
            else:
                target = sqrt_controller(vel_in[k] - self.vel[k], kv, jerk, dt)
            # The feed-forward is added on top of the bounded correction; the total is then
            # held to what the vehicle may do (ArduPilot bounds it again at the lean limit).
            target = min(max(min(max(target, -accel), accel) + acc_in[k], -accel), accel)
            step = min(max(target - self.acc[k], -jerk * dt), jerk * dt)
            self.acc[k] += step
        return self.pos, self.vel, self.acc
