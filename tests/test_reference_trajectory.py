"""bus.reference_trajectory: the consensus output integrated into what the vehicle follows."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bus.reference_trajectory import ReferenceLimits, ReferenceTrajectory

WIDE = ReferenceLimits(max_accel_xy=100.0, max_accel_z=100.0, max_speed_xy=100.0,
                       max_speed_up=100.0, max_speed_down=100.0, leash_m=100.0)  # fmt: skip


def test_it_is_the_exact_zero_order_hold_double_integrator() -> None:
    ref = ReferenceTrajectory(WIDE)
    ref.engage(np.array([1.0, 2.0, 3.0]), np.array([0.5, 0.0, -0.5]), t=10.0)
    u = np.array([0.2, -0.4, 0.1])
    ref.advance(u, 10.0)
    ref.advance(np.zeros(3), 10.5)
    # p + v dt + u dt^2 / 2, v + u dt: exact, whatever the step.
    assert ref.p == pytest.approx([1.0 + 0.25 + 0.025, 2.0 - 0.05, 3.0 - 0.25 + 0.0125])
    assert ref.v == pytest.approx([0.6, -0.2, -0.45])


def test_every_target_it_streams_is_consistent() -> None:
    # Position is the integral of velocity, velocity the integral of acceleration: what
    # the autopilot's shaping follows without reshaping it.
    ref = ReferenceTrajectory(WIDE)
    ref.engage(np.zeros(3), np.array([1.0, 0.0, 0.0]), t=0.0)
    ref.advance(np.array([0.0, 0.3, 0.0]), 0.0)
    p1, v1, a1 = ref.at(0.01)
    p2, v2, _ = ref.at(0.02)
    assert (p2 - p1) / 0.01 == pytest.approx((v1 + v2) / 2)
    assert (v2 - v1) / 0.01 == pytest.approx(a1)


def test_acceleration_is_limited_per_plane_like_the_autopilot() -> None:
    ref = ReferenceTrajectory(ReferenceLimits(max_accel_xy=2.5, max_accel_z=1.0))
    ref.engage(np.zeros(3), np.zeros(3), t=0.0)
    ref.advance(np.array([30.0, 40.0, -5.0]), 0.0)
    assert math.hypot(ref.a[0], ref.a[1]) == pytest.approx(2.5)
    assert ref.a[0] / ref.a[1] == pytest.approx(0.75)  # direction kept
    assert ref.a[2] == pytest.approx(-1.0)
    assert ref.flags == {"accel"}


def test_speed_is_limited_and_flagged() -> None:
    ref = ReferenceTrajectory(ReferenceLimits(max_speed_xy=2.0, max_speed_up=1.0))
    ref.engage(np.zeros(3), np.zeros(3), t=0.0)
    for k in range(1, 200):
        ref.advance(np.array([2.0, 0.0, 1.0]), k * 0.02)
    assert math.hypot(ref.v[0], ref.v[1]) == pytest.approx(2.0)
    assert ref.v[2] == pytest.approx(1.0)
    assert "speed" in ref.flags


def test_the_leash_keeps_the_reference_near_a_vehicle_that_cannot_follow() -> None:
    ref = ReferenceTrajectory(ReferenceLimits(leash_m=1.5))
    ref.engage(np.zeros(3), np.zeros(3), t=0.0)
    held = np.zeros(3)  # the vehicle does not move
    for k in range(1, 300):
        ref.advance(np.array([2.0, 0.0, 0.0]), k * 0.02, vehicle_pos=held)
        assert np.linalg.norm(ref.p - held) <= 1.5 + 1e-9
    assert "leash" in ref.flags


def test_the_fence_stops_the_reference_at_its_face() -> None:
    lim = ReferenceLimits(fence_min_enu=(-5.0, -5.0, 1.0), fence_max_enu=(5.0, 5.0, 10.0))
    ref = ReferenceTrajectory(lim)
    ref.engage(np.array([4.9, 0.0, 5.0]), np.array([1.0, 0.0, 0.0]), t=0.0)
    ref.advance(np.array([1.0, 0.0, 0.0]), 0.0)
    ref.advance(np.array([1.0, 0.0, 0.0]), 0.5)
    assert ref.p[0] == pytest.approx(5.0)
    assert ref.v[0] == 0.0 and ref.a[0] == 0.0  # nothing outward at the face
    assert "fence" in ref.flags


@pytest.mark.parametrize(
    "field, value",
    [("max_accel_xy", 0.0), ("max_accel_z", -1.0), ("max_speed_xy", math.nan),
     ("leash_m", math.inf)],
)  # fmt: skip
def test_bad_limits_are_refused_by_name(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=field):
        ReferenceLimits(**{field: value})


def test_half_a_fence_is_refused() -> None:
    with pytest.raises(ValueError, match="fence"):
        ReferenceLimits(fence_min_enu=(0.0, 0.0, 0.0))
