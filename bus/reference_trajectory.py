"""The trajectory a vehicle agent flies: the consensus output integrated into a reference.

Why not send the law's acceleration straight to the autopilot. PX4 and ArduPilot both
close their own position -> velocity -> acceleration loops around a *trajectory*: a
position, velocity and acceleration that belong together. ArduPilot's GUIDED
(``input_pos_vel_accel_NE_cm``) moves its internal target towards the one it is sent
with jerk- and acceleration-limited shaping, and integrates velocity and acceleration
between messages; a target that is consistent (position the integral of velocity, the
integral of acceleration) and within its limits is followed as it is. Measured on the
real ArduCopter SITL (docs/field-guide.md, "How the consensus output becomes
setpoints"): a 1 m sine of such targets is tracked with gain 1.00-1.02 and ~90 ms of
lag at 0.5-1 rad/s, but once its acceleration passes ``WPNAV_ACCEL`` (2.5 m/s^2) the
shaping takes over and the lag grows to 300-700 ms.

The first mapping (setpoint = the measured state moved ``tau`` ahead with ``u``) sent a
position that rode on the vehicle's own, lagged, noisy measurement: inconsistent with
its own velocity from one message to the next, so the autopilot's shaping pulled its
target back to where the vehicle *was*, the acceleration feed-forward arrived through
that lag, and the law's high-gain sliding term closed a loop around it. On the real
autopilot it oscillated and grew (RMS 19-54 m, |u| up to 8,300 m/s^2).

Here the agent's plant, as its law sees it, is this reference: the double integrator of
paper Remark 1 (per axis x = [p, v], u = acceleration), integrated exactly under the
zero-order hold the law assumes, limited to what the autopilot will follow
(``ReferenceLimits``), and streamed as consistent pos + vel + acc targets. The vehicle
follows it with its own loops, which reject wind and gusts; what the law is told of the
vehicle is

    x_law = x_ref + feedback * (x_vehicle - x_ref),

so ``feedback = 0`` is a pure cascade (the law's loop contains no vehicle lag at all)
and ``feedback = 1`` is the law flying on the measured vehicle, with the vehicle's
tracking loop inside its own. In between, the autopilot's lag enters the law's loop
scaled by ``feedback``, which is the margin (docs/field-guide.md gives the numbers). A
leash keeps the reference within ``leash_m`` of the vehicle, so a vehicle that cannot
follow (held by a fence, a failsafe, a motor) is never given a target that runs away.

Pure and allocation-light: no I/O, no clock; the caller passes times.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class ReferenceLimits:
    """What the reference may do (swarm ENU; m/s, m/s^2, m).

    Defaults follow the stricter of ArduCopter's GUIDED defaults (``WPNAV_ACCEL`` 2.5 m/s^2,
    ``WPNAV_ACCEL_Z`` 1 m/s^2) and PX4's (``MPC_ACC_HOR`` 3 m/s^2): above them the
    autopilot reshapes the trajectory and adds lag the law does not know about.
    """

    max_accel_xy: float = 2.5
    max_accel_z: float = 1.0
    max_speed_xy: float = 5.0
    max_speed_up: float = 2.0
    max_speed_down: float = 1.0
    leash_m: float = 2.0
    fence_min_enu: tuple[float, float, float] | None = None
    fence_max_enu: tuple[float, float, float] | None = None

    def __post_init__(self) -> None:
        check_limits(
            self,
            ("max_accel_xy", "max_accel_z", "max_speed_xy", "max_speed_up", "max_speed_down",
             "leash_m"),
        )  # fmt: skip


def check_limits(limits: ReferenceLimits | Any, positive: tuple[str, ...]) -> None:
    """Every named field finite and > 0, and the fence box (if any) two 3-vectors, min < max.

    Raises ValueError naming the class and the field: the one check of the link's limits
    (``LinkLimits``) and the reference's (``ReferenceLimits``).
    """
    cls = type(limits).__name__
    for name in positive:
        value = getattr(limits, name)
        if not (math.isfinite(value) and value > 0.0):
            raise ValueError(f"{cls}.{name} must be finite and > 0, got {value!r}")
    lo, hi = limits.fence_min_enu, limits.fence_max_enu
    if (lo is None) != (hi is None):
        raise ValueError("give both fence_min_enu and fence_max_enu, or neither")
    if lo is not None:
        lo_a, hi_a = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
        if lo_a.shape != (3,) or hi_a.shape != (3,) or not np.all(lo_a < hi_a):
            raise ValueError("fence must be two 3-vectors with min < max on every axis")


class ReferenceTrajectory:
    """A double-integrator reference per axis, driven by the consensus output.

    ``engage(p, v, t)`` starts it at the vehicle's state; ``advance(u, t)`` moves it to
    time ``t`` under the input held since the last call and then holds ``u`` (limited);
    ``at(t)`` gives the consistent (p, v, a) target at any later time (for the stream and
    for the law's state). ``flags`` says which limit acted
    in the last ``advance``: "accel", "speed", "fence", "leash".
    """

    def __init__(self, limits: ReferenceLimits | None = None) -> None:
        self.limits = limits or ReferenceLimits()
        self.engaged = False
        self.p = np.zeros(3)
        self.v = np.zeros(3)
        self.a = np.zeros(3)
        self.t = 0.0
        self.flags: frozenset[str] = frozenset()
        lo, hi = self.limits.fence_min_enu, self.limits.fence_max_enu
        self._lo = None if lo is None else np.array(lo, dtype=float)
        self._hi = None if hi is None else np.array(hi, dtype=float)

    def engage(self, pos: np.ndarray, vel: np.ndarray, t: float) -> None:
        """Start at the vehicle's state with zero acceleration (after a hold, at take-over)."""
        self.p[:] = pos
        self.v[:] = vel
        self._limit_speed(set())
        self.a[:] = 0.0
        self.t = t
        self.engaged = True
        self.flags = frozenset()

    def disengage(self) -> None:
        self.engaged = False

    def advance(self, u: np.ndarray, t: float, vehicle_pos: np.ndarray | None = None) -> None:
        """Integrate to ``t`` under the held input, then hold ``u`` (limited) from ``t`` on."""
        flags: set[str] = set()
        dt = t - self.t
        if dt > 0.0:
            # Exact for a double integrator under a zero-order hold.
            self.p += self.v * dt + 0.5 * self.a * dt * dt
            self.v += self.a * dt
            self.t = t
        self._limit_speed(flags)
        self._limit_fence(flags)
        if vehicle_pos is not None:
            gap = self.p - vehicle_pos
            dist = float(np.linalg.norm(gap))
            if dist > self.limits.leash_m:
                # Pull the reference back onto the leash; its velocity stays, so a vehicle
                # that catches up is not given a step.
                self.p[:] = vehicle_pos + gap * (self.limits.leash_m / dist)
                flags.add("leash")
        self.a[:] = u
        h = math.hypot(self.a[0], self.a[1])
        if h > self.limits.max_accel_xy:
            self.a[0:2] *= self.limits.max_accel_xy / h
            flags.add("accel")
        if abs(self.a[2]) > self.limits.max_accel_z:
            self.a[2] = math.copysign(self.limits.max_accel_z, self.a[2])
            flags.add("accel")
        self._fence_outward(self.a, flags)
        self.flags = frozenset(flags)

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The consistent target at ``t`` (>= the last advance), extrapolated under ``a``."""
        tau = max(0.0, t - self.t)
        pos = self.p + self.v * tau + 0.5 * self.a * tau * tau
        return pos, self.v + self.a * tau, self.a.copy()

    # -- limits ------------------------------------------------------------------------------

    def _limit_speed(self, flags: set[str]) -> None:
        lim = self.limits
        h = math.hypot(self.v[0], self.v[1])
        if h > lim.max_speed_xy:
            self.v[0:2] *= lim.max_speed_xy / h
            flags.add("speed")
        if self.v[2] > lim.max_speed_up or self.v[2] < -lim.max_speed_down:
            self.v[2] = min(max(self.v[2], -lim.max_speed_down), lim.max_speed_up)
            flags.add("speed")

    def _limit_fence(self, flags: set[str]) -> None:
        if self._lo is None or self._hi is None:
            return
        clipped = np.clip(self.p, self._lo, self._hi)
        if np.any(clipped != self.p):
            self.p[:] = clipped
            flags.add("fence")
        self._fence_outward(self.v, flags)

    def _fence_outward(self, vec: np.ndarray, flags: set[str]) -> None:
        if self._lo is None or self._hi is None:
            return
        outward = ((self.p <= self._lo) & (vec < 0.0)) | ((self.p >= self._hi) & (vec > 0.0))
        if np.any(outward):
            vec[outward] = 0.0
            flags.add("fence")
