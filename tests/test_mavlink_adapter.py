"""VehicleLink (bus.mavlink_adapter) flying the vehicle SITL over real loopback sockets."""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from bus.frames import SwarmFrame, enu_to_geodetic, geodetic_to_enu
from bus.mavlink_adapter import (
    TYPE_MASK_POS_VEL_ACC,
    CommandRejected,
    CommandTimeout,
    LinkLimits,
    Setpoint,
    VehicleLink,
    VehicleLinkError,
    clamp_setpoint,
    consensus_setpoint,
    mode_name,
    parse_connection,
    px4_custom_mode,
    type_mask_for,
)
from sitl.vehicle import VehicleSim
from sitl.vehicle_dynamics import ControllerGains
from tests.helpers import free_udp_port

REF = (47.397742, 8.545594, 488.0)
FRAME = SwarmFrame(*REF)
# Stiffer position loops and quicker landings than the PX4 defaults keep the flights short.
FAST_SIM = dict(
    ready_after_s=0.2,
    offboard_min_stream_s=0.3,
    takeoff_speed=3.0,
    land_speed=1.5,
    land_disarm_s=0.3,
    gains=ControllerGains(kp_xy=1.5, kp_z=1.5, kv_xy=3.0, kv_z=5.0),
)
HEIGHT = 1.0


def eventually(cond: Callable[[], bool], timeout: float = 5.0) -> bool:
    """Functional wait: poll ``cond`` until it holds or a generous timeout passes."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.02)
    return cond()


@pytest.fixture
def make() -> Iterator[Callable[..., tuple[VehicleSim, VehicleLink]]]:
    """Factory of (sim, link) pairs over loopback, all closed at teardown."""
    opened: list[tuple[VehicleSim, VehicleLink]] = []

    def _make(
        autopilot: str = "px4", home=REF, link_kw: dict | None = None, **sim_kw
    ) -> tuple[VehicleSim, VehicleLink]:
        kw = {**FAST_SIM, **sim_kw}
        link_kw = {"prestream_s": 0.4, **(link_kw or {})}
        if autopilot == "px4":
            api = free_udp_port()
            sim = VehicleSim("px4", 0, home, api_port=api, sim_port=0, **kw)
            # The link listens before the sim starts, so its first HEARTBEAT is not lost.
            link = VehicleLink(f"udp:127.0.0.1:{api}", FRAME, **link_kw)
            sim.start()
        else:
            sim = VehicleSim("ardupilot", 0, home, tcp_port=0, **kw).start()
            link = VehicleLink(sim.conn, FRAME, **link_kw)
        opened.append((sim, link))
        return sim, link

    yield _make
    for sim, link in opened:
        link.close()
        sim.stop()


def fly(sim: VehicleSim, link: VehicleLink) -> None:
    """Arm and take off to HEIGHT."""
    link.wait_ready(5.0)
    link.arm()
    link.takeoff(HEIGHT)
    link.wait_until(lambda s: s.pos_enu[2] > HEIGHT - 0.1, 10.0, "take-off altitude")
    assert eventually(lambda: abs(-sim.truth().pos_ned[2] - HEIGHT) < 0.05 and speed(sim) < 0.1)


def hovering(make, autopilot: str, **kw) -> tuple[VehicleSim, VehicleLink]:
    """A vehicle spawned hovering at HEIGHT with the link in control (OFFBOARD / GUIDED).

    Take-off itself is covered by test_arm_and_take_off_reach_the_altitude; spawning
    in the air keeps the other flight tests short.
    """
    sim, link = make(autopilot, spawn_airborne_m=HEIGHT, **kw)
    link.wait_ready(5.0)
    link.start_offboard()
    return sim, link


def while_sim_runs(sim: VehicleSim, seconds: float, send: Callable[[], bool]) -> None:
    """Keep sending for ``seconds`` of simulated time (robust to a loaded machine)."""
    end = sim.truth().time + seconds
    while sim.truth().time < end:
        assert send()
        time.sleep(0.02)


def speed(sim: VehicleSim) -> float:
    return float(np.linalg.norm(sim.truth().vel_ned))


def settles(sim: VehicleSim, timeout: float = 10.0) -> bool:
    """The vehicle comes to rest and stays there (0.3 s later within 3 cm)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if speed(sim) < 0.03:
            here = sim.truth().pos_ned
            time.sleep(0.3)
            if speed(sim) < 0.03 and np.linalg.norm(sim.truth().pos_ned - here) < 0.03:
                return True
        time.sleep(0.05)
    return False


# ---------------------------------------------------------------------- pure parts
def test_type_masks_match_the_autopilot_documentation() -> None:
    assert TYPE_MASK_POS_VEL_ACC == 0x0C00 == 3072  # ArduPilot "pos+vel+accel"
    assert type_mask_for(True, False, False) == 0x0DF8  # "use position"
    assert type_mask_for(False, True, False) == 0x0DC7  # "use velocity"
    assert type_mask_for(True, True, False) == 0x0DC0  # "pos+vel"
    assert type_mask_for(False, False, True) == 0x0C3F  # "use accel"


def test_px4_mode_encoding_and_names() -> None:
    assert px4_custom_mode(6) == 6 << 16
    assert mode_name("px4", (4 << 16) | (3 << 24)) == "AUTO.LOITER"
    assert mode_name("px4", (4 << 16) | (6 << 24)) == "AUTO.LAND"
    assert mode_name("px4", (6 << 16) | (9 << 24)) == "OFFBOARD"  # sub ignored outside AUTO
    assert mode_name("ardupilot", 4) == "GUIDED"
    assert mode_name("ardupilot", 17) == "BRAKE"
    assert mode_name("ardupilot", 999).startswith("UNKNOWN")


def test_consensus_setpoint_integrates_the_commanded_acceleration() -> None:
    sp = consensus_setpoint(np.array([1.0, 2.0, 3.0]), np.array([2.0, 0.0, -1.0]),
                            np.array([1.0, -2.0, 0.0]), 0.1)  # fmt: skip
    assert sp.acc_enu == pytest.approx([1.0, -2.0, 0.0])
    assert sp.vel_enu == pytest.approx([2.1, -0.2, -1.0])
    assert sp.pos_enu == pytest.approx([1.205, 1.99, 2.9])


def test_clamp_setpoint_limits_acceleration_speed_and_fence() -> None:
    limits = LinkLimits(
        max_speed_xy=2.0,
        max_speed_up=1.0,
        max_speed_down=0.5,
        max_accel=1.0,
        fence_min_enu=(-10.0, -10.0, 0.5),
        fence_max_enu=(10.0, 10.0, 20.0),
    )
    sp, flags = clamp_setpoint(
        Setpoint(np.array([3.0, 4.0, 5.0]), np.array([3.0, 4.0, -2.0]), np.array([0.0, 3.0, 4.0])),
        limits,
        None,
    )
    assert flags == {"speed", "accel"}
    assert sp.vel_enu == pytest.approx([1.2, 1.6, -0.5])
    assert sp.acc_enu == pytest.approx([0.0, 0.6, 0.8])
    sp, flags = clamp_setpoint(
        Setpoint(np.array([50.0, 0.0, 0.0]), np.array([1.0, 1.0, -0.2]), np.array([0.5, 0, -0.5])),
        limits,
        None,
    )
    assert flags == {"fence"}
    assert sp.pos_enu == pytest.approx([10.0, 0.0, 0.5])
    assert sp.vel_enu == pytest.approx([0.0, 1.0, 0.0])  # outward parts removed at the faces
    assert sp.acc_enu == pytest.approx([0.0, 0.0, 0.0])
    # Velocity-only setpoints are fenced by where the vehicle is.
    sp, flags = clamp_setpoint(Setpoint(None, np.array([-1.0, 0.0, 0.0])), limits,
                               np.array([-10.2, 0.0, 5.0]))  # fmt: skip
    assert flags == {"fence"} and sp.vel_enu == pytest.approx([0.0, 0.0, 0.0])


def test_limits_are_validated() -> None:
    with pytest.raises(ValueError):
        LinkLimits(max_speed_xy=math.nan)
    with pytest.raises(ValueError):
        LinkLimits(fence_min_enu=(0.0, 0.0, 0.0))
    with pytest.raises(ValueError):
        LinkLimits(fence_min_enu=(0.0, 0.0, 0.0), fence_max_enu=(1.0, -1.0, 1.0))


def test_parse_connection_strings() -> None:
    assert parse_connection("/dev/ttyAMA0:921600") == ("/dev/ttyAMA0", 921600)
    assert parse_connection("serial:/dev/ttyUSB0:57600") == ("/dev/ttyUSB0", 57600)
    assert parse_connection("/dev/ttyACM0", 115200) == ("/dev/ttyACM0", 115200)
    assert parse_connection("udp:127.0.0.1:14540") == ("udp:127.0.0.1:14540", 57600)
    assert parse_connection("tcp:127.0.0.1:5760") == ("tcp:127.0.0.1:5760", 57600)


# ---------------------------------------------------------------------- over MAVLink
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_detects_the_autopilot_and_requests_rates(make, autopilot: str) -> None:
    sim, link = make(autopilot, link_kw={"global_position_hz": 10.0})
    assert link.wait_connected(3.0) == autopilot
    state = link.wait_ready(5.0)
    assert state.pos_enu == pytest.approx([0.0, 0.0, 0.0], abs=1e-3)
    status = link.status()
    assert status.target_system == sim.sysid
    assert status.origin_source == "GPS_GLOBAL_ORIGIN"
    assert status.mode == ("AUTO.LOITER" if autopilot == "px4" else "STABILIZE")
    assert eventually(lambda: sim.message_interval(33) == pytest.approx(0.1))
    assert eventually(lambda: sim.counters["rx_HEARTBEAT"] >= 1)  # the companion's heartbeat
    assert status.counters.get("setpoints_sent", 0) == 0  # nothing streamed unasked


def test_no_autopilot_is_a_clear_error() -> None:
    with VehicleLink(f"udp:127.0.0.1:{free_udp_port()}", FRAME) as link:
        with pytest.raises(VehicleLinkError, match="no HEARTBEAT .* within 0.3 s"):
            link.wait_connected(0.3)
        with pytest.raises(VehicleLinkError, match="no autopilot heard"):
            link.arm()


def test_unopenable_connection_is_a_clear_error() -> None:
    with pytest.raises(VehicleLinkError, match="cannot open MAVLink connection"):
        VehicleLink("/dev/no-such-tty-for-swarm-tests:57600", FRAME)


def test_px4_offboard_needs_a_setpoint_stream_first(make) -> None:
    sim, link = make("px4")
    link.wait_ready(5.0)
    with pytest.raises(CommandRejected, match="SET_MODE OFFBOARD rejected: MAV_RESULT_TEMP"):
        link.set_mode("OFFBOARD")
    link.start_offboard()  # streams a hold first, then asks
    assert sim.truth().mode == "OFFBOARD"
    assert link.status().command_source == "hold"


def test_arm_and_take_off_reach_the_altitude(make) -> None:
    """Both autopilot kinds, flown at the same time (each its own sim and link)."""

    def flight(autopilot: str) -> None:
        sim, link = make(autopilot)
        fly(sim, link)
        assert abs(-sim.truth().pos_ned[2] - HEIGHT) < 0.05
        assert link.status().armed
        assert sim.truth().mode == ("AUTO.LOITER" if autopilot == "px4" else "GUIDED")
        link.land()
        assert eventually(lambda: not sim.truth().armed, 10.0)  # lands and disarms
        assert sim.truth().landed and abs(sim.truth().pos_ned[2]) < 1e-9

    with ThreadPoolExecutor(2) as pool:
        for done in [pool.submit(flight, "px4"), pool.submit(flight, "ardupilot")]:
            done.result()


def test_velocity_only_setpoint_moves_at_that_velocity(make) -> None:
    sim, link = hovering(make, "px4")

    while_sim_runs(sim, 1.5, lambda: link.send_setpoint(None, [1.0, 0.0, 0.0]))  # 1 m/s east
    sp = sim.last_setpoint()
    assert sp.pos is None and sp.acc is None
    assert sp.vel == pytest.approx([0.0, 1.0, 0.0])  # NED: east is y
    assert sim.truth().vel_ned == pytest.approx([0.0, 1.0, 0.0], abs=0.1)
    assert link.state().vel_enu == pytest.approx([1.0, 0.0, 0.0], abs=0.1)


def test_ardupilot_ignores_setpoints_until_guided(make) -> None:
    sim, link = make("ardupilot", spawn_airborne_m=HEIGHT)
    link.wait_ready(5.0)
    assert sim.truth().mode == "LOITER"
    start = sim.truth().pos_ned
    applied = sim.counters["setpoints_applied"]
    while_sim_runs(sim, 1.0, lambda: link.send_setpoint(None, [1.0, 0.0, 0.0]))
    assert sim.counters["setpoints_ignored"] > 5
    assert sim.counters["setpoints_applied"] == applied
    assert np.linalg.norm(sim.truth().pos_ned - start) < 0.2
    link.start_offboard()  # GUIDED
    assert eventually(lambda: link.send_setpoint(None, [1.0, 0.0, 0.0]) and (
        sim.truth().pos_ned[1] - start[1] > 0.5), 5.0)  # fmt: skip
    assert sim.counters["setpoints_applied"] > applied


def test_consensus_acceleration_becomes_feed_forward_setpoints(make) -> None:
    sim, link = hovering(make, "ardupilot")
    u = np.array([0.0, 0.6, 0.0])  # north
    while_sim_runs(sim, 1.5, lambda: link.send_consensus(u))
    sp = sim.last_setpoint()
    truth = sim.truth()
    assert sp.type_mask == TYPE_MASK_POS_VEL_ACC
    assert sp.acc == pytest.approx([0.6, 0.0, 0.0])
    # Position and velocity setpoints ride along with the vehicle: its own loops do not fight.
    assert np.linalg.norm(sp.pos - truth.pos_ned) < 0.2
    assert np.linalg.norm(sp.vel - truth.vel_ned) < 0.2
    assert truth.vel_ned[0] > 0.4  # accelerating north (drag-limited)


def test_two_vehicles_at_different_homes_share_one_swarm_frame(make) -> None:
    home_a = enu_to_geodetic(np.array([20.0, -10.0, 0.0]), FRAME.ref)
    home_b = enu_to_geodetic(np.array([-30.0, 40.0, 1.5]), FRAME.ref)
    origin_b = enu_to_geodetic(np.array([-35.0, 38.0, 1.0]), FRAME.ref)  # EKF origin != home
    home_c = enu_to_geodetic(np.array([5.0, 60.0, -0.5]), FRAME.ref)
    sim_a, link_a = make("px4", home=(home_a.lat_deg, home_a.lon_deg, home_a.alt_m))
    sim_b, link_b = make(
        "ardupilot",
        home=(home_b.lat_deg, home_b.lon_deg, home_b.alt_m),
        origin=(origin_b.lat_deg, origin_b.lon_deg, origin_b.alt_m),
    )
    # No GPS_GLOBAL_ORIGIN at all: the link derives the origin from global - local.
    sim_c, link_c = make(
        "px4",
        home=(home_c.lat_deg, home_c.lon_deg, home_c.alt_m),
        mute_commands=[512],
        announce_origin=False,
    )
    for link, expected in ((link_a, [20.0, -10.0, 0.0]), (link_b, [-30.0, 40.0, 1.5]),
                           (link_c, [5.0, 60.0, -0.5])):  # fmt: skip
        assert link.wait_ready(5.0).pos_enu == pytest.approx(expected, abs=0.02)
    assert link_c.status().origin_source == "GLOBAL_POSITION_INT"
    # The truth agrees: B's local position is its home relative to its origin.
    b_local = sim_b.truth().pos_ned
    assert b_local == pytest.approx([2.0, 5.0, -0.5], abs=0.01)
    assert geodetic_to_enu(home_b, FRAME.ref) == pytest.approx([-30.0, 40.0, 1.5], abs=1e-6)


def test_configured_origin_skips_gps(make) -> None:
    sim, link = make("px4", link_kw={"origin_enu": (100.0, 200.0, 3.0)})
    state = link.wait_ready(5.0)
    assert link.status().origin_source == "configured"
    assert state.pos_enu == pytest.approx([100.0, 200.0, 3.0], abs=1e-3)


def test_geofence_and_speed_clamps_are_applied_and_logged(make, caplog) -> None:
    limits = LinkLimits(
        max_speed_xy=2.0,
        max_accel=1.0,
        fence_min_enu=(-10.0, -10.0, 0.0),
        fence_max_enu=(10.0, 10.0, 20.0),
    )
    sim, link = make("px4", link_kw={"limits": limits})
    link.wait_ready(5.0)
    with caplog.at_level(logging.WARNING, logger="bus.mavlink_adapter"):
        assert link.send_setpoint([50.0, 0.0, 5.0], [5.0, 0.0, 0.0], [4.0, 0.0, 0.0])
        assert eventually(lambda: sim.last_setpoint() is not None)
    sp = sim.last_setpoint()
    assert sp.pos == pytest.approx([0.0, 10.0, -5.0])  # NED, east clamped to the fence
    assert sp.vel == pytest.approx([0.0, 0.0, 0.0])  # no push through the fence
    assert sp.acc == pytest.approx([0.0, 0.0, 0.0])
    counters = link.status().counters
    assert counters["clamped_fence"] >= 1 and counters["clamped_accel"] >= 1
    assert "fence limit" in caplog.text
    assert link.send_setpoint([0.0, 0.0, 5.0], [3.0, 4.0, 0.0], None)
    assert eventually(lambda: sim.last_setpoint().vel[0] == pytest.approx(1.6))
    assert sim.last_setpoint().vel == pytest.approx([1.6, 1.2, 0.0])  # |v_xy| = 2
    assert link.status().counters["clamped_speed"] >= 1


def test_non_finite_and_malformed_inputs_are_refused_counted_and_held(make) -> None:
    sim, link = make("px4")
    here = link.wait_ready(5.0).pos_enu
    assert not link.send_consensus([math.nan, 0.0, 0.0])
    assert not link.send_setpoint([0.0, math.inf, 0.0])
    assert not link.send_consensus([1.0, 2.0])
    assert not link.send_setpoint(None, None, None)
    counters = link.status().counters
    assert counters["non_finite_refused"] == 2
    assert counters["invalid_input"] == 2
    assert link.status().command_source == "hold"
    assert eventually(lambda: sim.counters["setpoints_received"] >= 3)
    sp = sim.last_setpoint()
    assert sp.pos == pytest.approx([here[1], here[0], -here[2]], abs=1e-3)
    assert sp.vel == pytest.approx([0.0, 0.0, 0.0]) and sp.acc == pytest.approx([0, 0, 0])
    assert sim.counters["setpoints_rejected_invalid"] == 0  # nothing bad went on the wire


def test_px4_feed_watchdog_then_offboard_loss_failsafe(make) -> None:
    sim, link = hovering(make, "px4", offboard_loss_s=0.5, link_kw={"feed_timeout_s": 0.3})
    assert link.send_consensus([0.8, 0.0, 0.0])  # once, then the agent goes quiet
    assert eventually(lambda: link.status().counters.get("watchdog_holds", 0) == 1)
    assert link.status().command_source == "hold"
    assert settles(sim)
    assert sim.truth().mode == "OFFBOARD"  # the link's own hold, no autopilot failsafe
    assert sim.last_setpoint().vel == pytest.approx([0.0, 0.0, 0.0])
    # Now the companion dies mid-motion: PX4 leaves OFFBOARD and holds.
    assert eventually(lambda: link.send_setpoint(None, [1.0, 0.0, 0.0]) and speed(sim) > 0.5)
    link.close()
    assert eventually(lambda: sim.truth().mode == "AUTO.LOITER")
    assert sim.counters["offboard_loss_failsafes"] == 1
    assert settles(sim)


def test_ardupilot_guided_timeout_stops_the_vehicle(make) -> None:
    sim, link = hovering(make, "ardupilot", guided_timeout_s=0.3)
    assert eventually(lambda: link.send_setpoint(None, [0.0, 1.0, 0.0]) and speed(sim) > 0.5)
    link.close()
    assert eventually(lambda: sim.counters["guided_timeouts"] == 1)
    assert sim.truth().mode == "GUIDED"  # Copter stays in GUIDED and just stops
    assert settles(sim)


@pytest.mark.parametrize(
    "autopilot, result",
    [("px4", "MAV_RESULT_TEMPORARILY_REJECTED"), ("ardupilot", "MAV_RESULT_FAILED")],
)
def test_rejected_command_says_what_failed(make, autopilot: str, result: str) -> None:
    sim, link = make(autopilot, ready_after_s=60.0)
    link.wait_connected(3.0)
    # The autopilot's own reason (its PreArm / Arming denied text) is appended once heard.
    with pytest.raises(CommandRejected, match=rf"^ARM rejected: {result}( \(.+\))?$") as info:
        link.arm()
    assert info.value.command == 400
    assert link.status().counters["command_rejections"] == 1


def test_missing_ack_times_out_with_the_command_name(make) -> None:
    sim, link = make("px4", mute_commands=[22])
    link.wait_ready(5.0)
    link.arm()
    with pytest.raises(
        CommandTimeout, match="^no COMMAND_ACK for MAV_CMD_NAV_TAKEOFF within 0.6 s$"
    ):
        link.takeoff(2.0, timeout=0.6)
    assert sim.counters["muted_commands"] >= 2  # retransmitted before giving up
    assert link.status().counters["command_timeouts"] == 1


def test_close_stops_the_threads_and_is_idempotent(make) -> None:
    sim, link = make("ardupilot")
    link.wait_connected(3.0)
    threads = [link._rx, link._tx]
    link.close()
    link.close()
    assert not any(t.is_alive() for t in threads)


# --- readiness: a cold start, as a real autopilot gives it ------------------------------------


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_a_vehicle_that_is_not_ready_names_what_is_missing(make, autopilot: str) -> None:
    sim, link = make(autopilot, ready_after_s=60.0)
    with pytest.raises(VehicleLinkError) as info:
        link.wait_ready(2.0)
    text = str(info.value)
    assert text.startswith("vehicle not ready within 2 s: no ")
    # Every stage and where it stands, with the GPS fix type the autopilot reports.
    assert "heartbeat ok" in text and "GPS 3-D fix waiting" in text
    assert "EKF position waiting" in text and "(GPS fix type 1)" in text


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_readiness_is_reported_stage_by_stage(make, autopilot: str) -> None:
    sim, link = make(autopilot, ready_after_s=1.5)
    seen: list[str] = []
    link.wait_ready(20.0, on_progress=lambda stage, _s: seen.append(stage))
    assert seen[0] == "heartbeat" and "EKF position" in seen
    assert seen.index("heartbeat") < seen.index("EKF position")
    assert eventually(lambda: dict(link.readiness())["ready to arm"] is True)
    link.wait_armable(5.0)  # the SYS_STATUS pre-arm bit is set


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_arming_too_early_is_retried_until_the_autopilot_accepts(make, autopilot: str) -> None:
    # The arm comes while the vehicle still refuses (PX4: TEMPORARILY_REJECTED, ArduPilot:
    # FAILED, as the real ones answer before their estimate settles); with retry_s the
    # link keeps asking once a second and arms when the autopilot is ready.
    sim, link = make(autopilot, ready_after_s=2.5)
    link.wait_connected(5.0)
    link.arm(retry_s=15.0)
    assert link.counters["arm_retries"] >= 1
    assert eventually(lambda: sim.truth().armed)


def test_an_arm_refused_for_good_is_not_retried(make) -> None:
    sim, link = make("px4", ready_after_s=60.0)
    link.wait_connected(5.0)
    t0 = time.monotonic()
    with pytest.raises(CommandRejected, match="ARM rejected"):
        link.arm(retry_s=2.0)
    assert time.monotonic() - t0 < 8.0  # gave up at its deadline
    assert link.counters["arm_retries"] >= 1


def test_a_vehicle_clock_slower_than_real_time_is_measured(make) -> None:
    # A SITL starved of CPU runs its physics slower than the wall clock; its tracking of
    # any wall-clock trajectory then lags, and the link says so (status().time_rate).
    sim, link = make("px4")
    link.wait_ready(10.0)
    with link._lock:  # noqa: SLF001 - drive the estimator with a known clock
        link._rate_anchor = None
        for k in range(12):  # 0.5 s of link time, 0.4 s of vehicle time, per sample
            link._track_time_rate(1000.0 + 0.5 * k, 10_000 + 400 * k)
    assert link.status().time_rate == pytest.approx(0.8)
    with link._lock:  # noqa: SLF001 - an autopilot reboot restarts the measurement
        link._track_time_rate(1010.0, 5)
        assert link._rate_anchor == (1010.0, 5)
