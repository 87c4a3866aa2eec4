"""Multirotor translational dynamics and the autopilot-like controller (sitl.vehicle_dynamics)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sitl.vehicle_dynamics import (
    GRAVITY,
    STATE_SIZE,
    PositionController,
    VehicleParams,
    WindModel,
    clamp_thrust,
    f,
    hover_state,
    rk4_step,
)

DT = 1.0 / 200.0


def simulate(x: np.ndarray, u_of, seconds: float, params: VehicleParams) -> np.ndarray:
    for k in range(int(round(seconds / DT))):
        x = rk4_step(f, k * DT, x, u_of(x), DT, params)
    return x


def test_hover_is_an_equilibrium() -> None:
    x0 = hover_state(np.array([1.0, 2.0, -3.0]))
    dx = f(0.0, x0, np.zeros(3), VehicleParams())
    assert dx.shape == (STATE_SIZE,)
    assert np.allclose(dx, 0.0)


def test_drag_gives_terminal_velocity_a_over_k() -> None:
    params = VehicleParams(drag_per_s=0.5)
    x = simulate(hover_state(np.zeros(3)), lambda x: np.array([2.0, 0.0, 0.0]), 20.0, params)
    assert x[3] == pytest.approx(2.0 / 0.5, rel=1e-3)
    assert abs(x[5]) < 1e-6  # altitude unaffected


def test_first_order_lag_reaches_63_percent_after_tau() -> None:
    params = VehicleParams(lag_tau_s=0.1)
    x = hover_state(np.zeros(3))
    x = simulate(x, lambda x: np.array([1.0, 0.0, 0.0]), 0.1, params)
    assert x[6] == pytest.approx(1.0 - math.exp(-1.0), rel=1e-3)


def test_tilt_limit_caps_horizontal_thrust() -> None:
    params = VehicleParams(max_tilt_deg=30.0)
    s = clamp_thrust(np.array([50.0, 0.0, 0.0]), params)
    tilt = math.degrees(math.atan2(math.hypot(s[0], s[1]), -s[2]))
    assert tilt == pytest.approx(30.0, abs=1e-9)
    assert -s[2] == pytest.approx(GRAVITY)  # vertical first: altitude is kept


def test_thrust_limits() -> None:
    params = VehicleParams()
    up = clamp_thrust(np.array([0.0, 0.0, -100.0]), params)
    assert -up[2] == pytest.approx(params.max_thrust)
    down = clamp_thrust(np.array([0.0, 0.0, 100.0]), params)
    assert -down[2] == pytest.approx(params.min_thrust)  # a rotor cannot push down
    near_max = clamp_thrust(np.array([30.0, 0.0, -0.9 * params.max_thrust]), params)
    assert np.linalg.norm(near_max) <= params.max_thrust + 1e-9


def test_small_command_passes_through_unclamped() -> None:
    s = clamp_thrust(np.array([1.0, -0.5, 0.2]), VehicleParams())
    assert s == pytest.approx([1.0, -0.5, 0.2 - GRAVITY])


def test_wind_is_deterministic_given_seed_and_has_the_mean() -> None:
    a = WindModel((3.0, -1.0, 0.0), gust_std=1.5, seed=4)
    b = WindModel((3.0, -1.0, 0.0), gust_std=1.5, seed=4)
    c = WindModel((3.0, -1.0, 0.0), gust_std=1.5, seed=5)
    ts = np.arange(0.0, 600.0, 0.5)
    wa = np.array([a.velocity(t) for t in ts])
    assert np.array_equal(wa, np.array([b.velocity(t) for t in ts]))
    assert not np.array_equal(wa, np.array([c.velocity(t) for t in ts]))
    assert wa.mean(axis=0) == pytest.approx([3.0, -1.0, 0.0], abs=0.3)
    assert wa[:, 0].std() == pytest.approx(1.5, rel=0.3)


def test_wind_pushes_a_passive_vehicle_downwind() -> None:
    params = VehicleParams(wind=WindModel((2.0, 0.0, 0.0)))
    x = simulate(hover_state(np.zeros(3)), lambda x: np.zeros(3), 30.0, params)
    assert x[3] == pytest.approx(2.0, rel=1e-3)


def run_controller(ctrl: PositionController, seconds: float, params: VehicleParams) -> np.ndarray:
    x = hover_state(np.zeros(3))
    for k in range(int(round(seconds / DT))):
        u = ctrl.update(x[0:3], x[3:6], DT)
        x = rk4_step(f, k * DT, x, u, DT, params)
    return x


def test_position_setpoint_is_reached() -> None:
    ctrl = PositionController()
    ctrl.set_target(pos=np.array([5.0, -3.0, -4.0]))
    x = run_controller(ctrl, 20.0, VehicleParams())
    assert x[0:3] == pytest.approx([5.0, -3.0, -4.0], abs=0.05)


def test_velocity_only_setpoint_tracks_velocity_despite_drag() -> None:
    ctrl = PositionController()
    ctrl.set_target(vel=np.array([0.0, 2.0, 0.0]))
    x = run_controller(ctrl, 15.0, VehicleParams())
    assert x[3:6] == pytest.approx([0.0, 2.0, 0.0], abs=0.02)


def test_position_hold_rejects_steady_wind() -> None:
    ctrl = PositionController()
    ctrl.set_target(pos=np.zeros(3), vel=np.zeros(3))
    x = run_controller(ctrl, 40.0, VehicleParams(wind=WindModel((4.0, 0.0, 0.0))))
    assert x[0:3] == pytest.approx([0.0, 0.0, 0.0], abs=0.05)


def test_acceleration_only_setpoint_is_open_loop_feed_forward() -> None:
    ctrl = PositionController()
    ctrl.set_target(acc=np.array([1.0, 0.0, 0.0]))
    assert ctrl.update(np.array([9.0, 9.0, 9.0]), np.array([3.0, 0.0, 0.0]), DT) == pytest.approx(
        [1.0, 0.0, 0.0]
    )


def test_speed_limits_bound_the_velocity_setpoint() -> None:
    ctrl = PositionController()
    ctrl.set_target(pos=np.array([1000.0, 0.0, -1000.0]))
    ctrl.update(np.zeros(3), np.zeros(3), DT)
    vsp = ctrl.velocity_setpoint()
    assert math.hypot(vsp[0], vsp[1]) == pytest.approx(ctrl.gains.max_speed_xy)
    assert vsp[2] == pytest.approx(-ctrl.gains.max_speed_up)
    ctrl.set_climb_limit(1.0)
    ctrl.update(np.zeros(3), np.zeros(3), DT)
    assert ctrl.velocity_setpoint()[2] == pytest.approx(-1.0)


def test_rk4_matches_the_analytic_drag_solution() -> None:
    # Coast with hover thrust and drag from v0: v(t) = v0 exp(-k t).
    params = VehicleParams(drag_per_s=0.4)
    x = hover_state(np.zeros(3))
    x[3] = 5.0
    x = simulate(x, lambda x: np.zeros(3), 3.0, params)
    assert x[3] == pytest.approx(5.0 * math.exp(-1.2), rel=1e-8)
    assert x[0] == pytest.approx(5.0 / 0.4 * (1.0 - math.exp(-1.2)), rel=1e-8)
