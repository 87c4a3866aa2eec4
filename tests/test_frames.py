"""Swarm ENU <-> vehicle local NED frames (bus.frames)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from bus.frames import (
    Geodetic,
    SwarmFrame,
    VehicleFrame,
    ecef_to_geodetic,
    enu_to_geodetic,
    enu_to_ned,
    geodetic_to_ecef,
    geodetic_to_enu,
    ned_to_enu,
)

ZURICH = Geodetic(47.397742, 8.545594, 488.0)
finite = st.floats(-1e4, 1e4, allow_nan=False)
vec3 = st.tuples(finite, finite, finite).map(np.array)


def test_ned_enu_swap_axes_and_sign_of_vertical() -> None:
    assert ned_to_enu([1.0, 2.0, 3.0]).tolist() == [2.0, 1.0, -3.0]
    assert enu_to_ned([2.0, 1.0, -3.0]).tolist() == [1.0, 2.0, 3.0]


@given(vec3)
def test_ned_enu_is_an_involution(v: np.ndarray) -> None:
    assert np.array_equal(enu_to_ned(ned_to_enu(v)), v)


def test_ecef_of_known_points() -> None:
    assert geodetic_to_ecef(Geodetic(0.0, 0.0, 0.0)) == pytest.approx([6378137.0, 0.0, 0.0])
    pole = geodetic_to_ecef(Geodetic(90.0, 0.0, 0.0))
    assert pole[2] == pytest.approx(6356752.314245, abs=1e-3)


@given(st.floats(-80.0, 80.0), st.floats(-179.9, 179.9), st.floats(-400.0, 9000.0, allow_nan=False))
def test_geodetic_ecef_round_trip(lat: float, lon: float, alt: float) -> None:
    g = ecef_to_geodetic(geodetic_to_ecef(Geodetic(lat, lon, alt)))
    assert g.lat_deg == pytest.approx(lat, abs=1e-9)
    assert g.lon_deg == pytest.approx(lon, abs=1e-9)
    assert g.alt_m == pytest.approx(alt, abs=1e-3)


def test_enu_of_small_offsets_matches_the_ellipsoid_radii() -> None:
    lat = math.radians(ZURICH.lat_deg)
    e2 = 6.69437999014e-3
    meridian = 6378137.0 * (1 - e2) / (1 - e2 * math.sin(lat) ** 2) ** 1.5
    prime_vertical = 6378137.0 / math.sqrt(1 - e2 * math.sin(lat) ** 2)
    step = math.radians(1e-4)
    north = geodetic_to_enu(Geodetic(ZURICH.lat_deg + 1e-4, ZURICH.lon_deg, ZURICH.alt_m), ZURICH)
    east = geodetic_to_enu(Geodetic(ZURICH.lat_deg, ZURICH.lon_deg + 1e-4, ZURICH.alt_m), ZURICH)
    up = geodetic_to_enu(Geodetic(ZURICH.lat_deg, ZURICH.lon_deg, ZURICH.alt_m + 7.0), ZURICH)
    expected_east = (prime_vertical + ZURICH.alt_m) * math.cos(lat) * step
    assert north == pytest.approx([0.0, (meridian + ZURICH.alt_m) * step, 0.0], abs=1e-3)
    assert east == pytest.approx([expected_east, 0.0, 0.0], abs=1e-3)
    assert up == pytest.approx([0.0, 0.0, 7.0], abs=1e-6)


@given(vec3)
def test_enu_geodetic_round_trip(enu: np.ndarray) -> None:
    back = geodetic_to_enu(enu_to_geodetic(enu, ZURICH), ZURICH)
    assert back == pytest.approx(enu, abs=1e-4)


def test_curvature_drop_is_as_documented() -> None:
    # A point 1 km north at the same altitude is below the tangent plane by ~d^2 / 2R.
    p = enu_to_geodetic(np.array([0.0, 1000.0, 0.0]), ZURICH)
    same_alt = Geodetic(p.lat_deg, p.lon_deg, ZURICH.alt_m)
    drop = -geodetic_to_enu(same_alt, ZURICH)[2]
    assert 0.06 < drop < 0.10


def test_swarm_frame_rejects_bad_reference() -> None:
    with pytest.raises(ValueError):
        SwarmFrame(math.nan, 8.0, 400.0)
    with pytest.raises(ValueError):
        SwarmFrame(89.9, 8.0, 400.0)


def test_two_vehicle_origins_placed_in_one_swarm_frame() -> None:
    swarm = SwarmFrame(ZURICH.lat_deg, ZURICH.lon_deg, ZURICH.alt_m)
    a_origin = enu_to_geodetic(np.array([30.0, -20.0, 2.0]), ZURICH)
    b_origin = enu_to_geodetic(np.array([-15.0, 40.0, -1.0]), ZURICH)
    a = VehicleFrame.from_origin(swarm, a_origin)
    b = VehicleFrame.from_origin(swarm, b_origin)
    # Both 1 m north, 2 m east and 3 m up of their own origin (NED: 1, 2, -3).
    local = np.array([1.0, 2.0, -3.0])
    assert a.position_to_swarm(local) == pytest.approx([32.0, -19.0, 5.0], abs=1e-3)
    assert b.position_to_swarm(local) == pytest.approx([-13.0, 41.0, 2.0], abs=1e-3)


def test_origin_from_global_and_local_equals_origin_from_gps_origin() -> None:
    swarm = SwarmFrame(ZURICH.lat_deg, ZURICH.lon_deg, ZURICH.alt_m)
    origin = enu_to_geodetic(np.array([100.0, 50.0, 3.0]), ZURICH)
    local = np.array([-4.0, 7.0, -2.5])  # NED
    here = enu_to_geodetic(ned_to_enu(local), origin)
    derived = VehicleFrame.from_global_and_local(swarm, here, local)
    direct = VehicleFrame.from_origin(swarm, origin)
    assert np.asarray(derived.origin_enu) == pytest.approx(np.asarray(direct.origin_enu), abs=2e-3)


@given(vec3, vec3)
def test_vehicle_frame_position_round_trip(origin: np.ndarray, p_enu: np.ndarray) -> None:
    vf = VehicleFrame.from_offset(origin)
    assert vf.position_to_swarm(vf.position_to_local(p_enu)) == pytest.approx(p_enu, abs=1e-9)


def test_vectors_are_not_translated() -> None:
    vf = VehicleFrame.from_offset(np.array([100.0, 200.0, 5.0]))
    assert vf.vector_to_swarm([1.0, 2.0, 3.0]).tolist() == [2.0, 1.0, -3.0]
    assert vf.vector_to_local([2.0, 1.0, -3.0]).tolist() == [1.0, 2.0, 3.0]


def test_vehicle_frame_rejects_non_finite_offset() -> None:
    with pytest.raises(ValueError):
        VehicleFrame.from_offset(np.array([0.0, math.inf, 0.0]))
    with pytest.raises(ValueError):
        VehicleFrame.from_offset(np.array([0.0, 1.0]))
