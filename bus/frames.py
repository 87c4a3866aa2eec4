"""Coordinate frames: the swarm's ENU frame and each vehicle's local NED frame.

The swarm frame is East-North-Up about a reference point (lat, lon, alt) named by
the scenario. Each autopilot reports and accepts positions in its own local
North-East-Down frame, whose origin is its EKF origin (usually where it got its
first GPS fix, so every vehicle of a swarm has a different one). A vehicle is
placed in the swarm frame by the swarm-ENU position of its EKF origin, taken from

  1. a configured per-vehicle offset (indoor / motion capture / no GPS),
  2. its GPS_GLOBAL_ORIGIN message, or
  3. its GLOBAL_POSITION_INT minus its LOCAL_POSITION_NED at the same instant.

Geodetic -> ENU is exact (WGS-84 via ECEF), so the origin of each vehicle lands
where it really is. The one approximation is that a vehicle's NED axes are taken
parallel to the swarm's ENU axes: the true tangent planes are tilted against each
other by d / R (d = distance between the vehicle's origin and the swarm
reference, R = 6371 km), so a displacement of length L is rotated by at most
L * d / R: 1.6 mm per 10 m of displacement per km of origin distance. The
autopilots' own projections (PX4: azimuthal equidistant, ArduPilot: equirectangular
about the origin) differ from a tangent plane by less than r^2 / (2R) vertically
(7.8 cm at r = 1 km, 0.8 mm at 100 m). At swarm scale (< 1 km) both are far below
GNSS error. Altitudes are AMSL as the autopilots report them and are used as
ellipsoidal heights: the geoid undulation is the same for every vehicle of a
swarm and cancels.

All functions are pure; vectors are numpy arrays of shape (3,).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

WGS84_A = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)
WGS84_B = WGS84_A * (1.0 - WGS84_F)
WGS84_EP2 = (WGS84_A**2 - WGS84_B**2) / WGS84_B**2


@dataclass(frozen=True)
class Geodetic:
    """A WGS-84 point: latitude and longitude in degrees, altitude in metres (AMSL)."""

    lat_deg: float
    lon_deg: float
    alt_m: float

    def is_finite(self) -> bool:
        return all(math.isfinite(v) for v in (self.lat_deg, self.lon_deg, self.alt_m))


def geodetic_to_ecef(point: Geodetic) -> np.ndarray:
    """Earth-centred, earth-fixed coordinates of a geodetic point, metres."""
    lat = math.radians(point.lat_deg)
    lon = math.radians(point.lon_deg)
    sin_lat = math.sin(lat)
    n = WGS84_A / math.sqrt(1.0 - WGS84_E2 * sin_lat * sin_lat)
    r = (n + point.alt_m) * math.cos(lat)
    return np.array(
        [r * math.cos(lon), r * math.sin(lon), (n * (1.0 - WGS84_E2) + point.alt_m) * sin_lat]
    )


def ecef_to_geodetic(ecef: np.ndarray) -> Geodetic:
    """Inverse of :func:`geodetic_to_ecef` (Bowring's method, sub-millimetre near the surface)."""
    x, y, z = (float(c) for c in ecef)
    p = math.hypot(x, y)
    theta = math.atan2(z * WGS84_A, p * WGS84_B)
    lat = math.atan2(
        z + WGS84_EP2 * WGS84_B * math.sin(theta) ** 3,
        p - WGS84_E2 * WGS84_A * math.cos(theta) ** 3,
    )
    lon = math.atan2(y, x)
    sin_lat = math.sin(lat)
    n = WGS84_A / math.sqrt(1.0 - WGS84_E2 * sin_lat * sin_lat)
    # Near the poles cos(lat) -> 0; use the z-based height there.
    if abs(math.cos(lat)) > 1e-6:
        alt = p / math.cos(lat) - n
    else:
        alt = abs(z) - WGS84_B
    return Geodetic(math.degrees(lat), math.degrees(lon), alt)


def _ecef_to_enu_rotation(ref: Geodetic) -> np.ndarray:
    lat = math.radians(ref.lat_deg)
    lon = math.radians(ref.lon_deg)
    sl, cl = math.sin(lat), math.cos(lat)
    so, co = math.sin(lon), math.cos(lon)
    return np.array(
        [
            [-so, co, 0.0],
            [-sl * co, -sl * so, cl],
            [cl * co, cl * so, sl],
        ]
    )


def geodetic_to_enu(point: Geodetic, ref: Geodetic) -> np.ndarray:
    """East-north-up position of ``point`` in the tangent plane at ``ref``, metres."""
    d = geodetic_to_ecef(point) - geodetic_to_ecef(ref)
    return _ecef_to_enu_rotation(ref) @ d


def enu_to_geodetic(enu: np.ndarray, ref: Geodetic) -> Geodetic:
    """Inverse of :func:`geodetic_to_enu`."""
    d = _ecef_to_enu_rotation(ref).T @ np.asarray(enu, dtype=float)
    return ecef_to_geodetic(geodetic_to_ecef(ref) + d)


def ned_to_enu(v: np.ndarray) -> np.ndarray:
    """Swap a NED vector (position, velocity or acceleration) to ENU."""
    v = np.asarray(v, dtype=float)
    return np.array([v[1], v[0], -v[2]])


def enu_to_ned(v: np.ndarray) -> np.ndarray:
    """Swap an ENU vector to NED (the same permutation: it is its own inverse)."""
    v = np.asarray(v, dtype=float)
    return np.array([v[1], v[0], -v[2]])


class SwarmFrame:
    """The swarm's ENU frame about a scenario reference point."""

    def __init__(self, ref_lat_deg: float, ref_lon_deg: float, ref_alt_m: float) -> None:
        ref = Geodetic(float(ref_lat_deg), float(ref_lon_deg), float(ref_alt_m))
        if not ref.is_finite() or abs(ref.lat_deg) > 89.0:
            raise ValueError(f"swarm reference must be finite and away from the poles: {ref}")
        self.ref = ref

    def to_enu(self, point: Geodetic) -> np.ndarray:
        """Swarm-ENU position of a geodetic point."""
        return geodetic_to_enu(point, self.ref)

    def to_geodetic(self, enu: np.ndarray) -> Geodetic:
        """Geodetic point of a swarm-ENU position."""
        return enu_to_geodetic(enu, self.ref)

    def __repr__(self) -> str:
        r = self.ref
        return f"SwarmFrame({r.lat_deg:.7f}, {r.lon_deg:.7f}, {r.alt_m:.2f})"


@dataclass(frozen=True)
class VehicleFrame:
    """One vehicle's local NED frame, placed in the swarm frame by its origin.

    ``origin_enu``: swarm-ENU position of the vehicle's local-NED origin.
    """

    origin_enu: tuple[float, float, float]

    @classmethod
    def from_offset(cls, origin_enu: np.ndarray) -> VehicleFrame:
        """A configured origin (e.g. motion-capture set-ups without GPS)."""
        o = np.asarray(origin_enu, dtype=float)
        if o.shape != (3,) or not np.all(np.isfinite(o)):
            raise ValueError(f"origin offset must be 3 finite numbers, got {origin_enu!r}")
        return cls((float(o[0]), float(o[1]), float(o[2])))

    @classmethod
    def from_origin(cls, swarm: SwarmFrame, origin: Geodetic) -> VehicleFrame:
        """From the vehicle's EKF origin (GPS_GLOBAL_ORIGIN)."""
        return cls.from_offset(swarm.to_enu(origin))

    @classmethod
    def from_global_and_local(
        cls, swarm: SwarmFrame, position: Geodetic, local_ned: np.ndarray
    ) -> VehicleFrame:
        """From a global position and the local NED position at the same instant."""
        return cls.from_offset(swarm.to_enu(position) - ned_to_enu(local_ned))

    def position_to_swarm(self, p_ned: np.ndarray) -> np.ndarray:
        """Local-NED position -> swarm-ENU position."""
        return np.asarray(self.origin_enu) + ned_to_enu(p_ned)

    def position_to_local(self, p_enu: np.ndarray) -> np.ndarray:
        """Swarm-ENU position -> local-NED position."""
        return enu_to_ned(np.asarray(p_enu, dtype=float) - np.asarray(self.origin_enu))

    @staticmethod
    def vector_to_swarm(v_ned: np.ndarray) -> np.ndarray:
        """Local-NED velocity or acceleration -> swarm ENU (no translation)."""
        return ned_to_enu(v_ned)

    @staticmethod
    def vector_to_local(v_enu: np.ndarray) -> np.ndarray:
        """Swarm-ENU velocity or acceleration -> local NED."""
        return enu_to_ned(v_enu)
