"""The MAVLink vehicle SITL (sitl.vehicle) over real loopback sockets, with raw pymavlink."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

import bus.mavlink_adapter  # noqa: F401 - selects MAVLink 2 before pymavlink loads a dialect
from bus.mavlink_adapter import ARDUPILOT_MODES, PX4_MODES, mode_name
from sitl.vehicle import VehicleSim
from tests.helpers import free_udp_port, reaped

HOME = (47.397742, 8.545594, 488.0)
REPO = Path(__file__).resolve().parents[1]


class Client:
    """A bare MAVLink peer (a GCS-like tool) for poking the sim."""

    def __init__(self, conn: str) -> None:
        self.m = mavutil.mavlink_connection(
            conn, source_system=255, source_component=190, dialect="ardupilotmega"
        )

        self.unread: list = []  # messages read while waiting for another kind
        self.first_heartbeat = None

    def recv(
        self, kind: str, timeout: float = 3.0, where: Callable[[object], bool] | None = None
    ) -> object | None:
        def wanted(msg) -> bool:
            return msg.get_type() == kind and (where is None or where(msg))

        for msg in self.unread:
            if wanted(msg):
                self.unread.remove(msg)
                return msg
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            msg = self.m.recv_match(blocking=True, timeout=0.1)
            if msg is None:
                continue
            if wanted(msg):
                return msg
            if msg.get_type() in ("STATUSTEXT", "COMMAND_ACK", "GPS_GLOBAL_ORIGIN"):
                self.unread.append(msg)
        return None

    def command(self, sysid: int, cmd: int, *params: float, timeout: float = 2.0) -> int | None:
        p = list(params) + [0.0] * (7 - len(params))
        self.m.mav.command_long_send(sysid, 1, cmd, 0, *p)
        ack = self.recv("COMMAND_ACK", timeout, lambda m: m.command == cmd)
        return None if ack is None else ack.result

    def set_mode(self, sim: VehicleSim, name: str) -> int | None:
        flag = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if sim.autopilot == "px4":
            cm = PX4_MODES[name]
            return self.command(
                sim.sysid, mavlink.MAV_CMD_DO_SET_MODE, flag, (cm >> 16) & 0xFF, (cm >> 24) & 0xFF
            )
        return self.command(sim.sysid, mavlink.MAV_CMD_DO_SET_MODE, flag, ARDUPILOT_MODES[name])

    def close(self) -> None:
        self.m.close()


def start(autopilot: str, **kw) -> tuple[VehicleSim, Client]:
    """A sim and a connected client; for PX4 the client binds first so no packet is lost."""
    kw.setdefault("ready_after_s", 0.2)
    if autopilot == "px4":
        api = free_udp_port()
        client = Client(f"udpin:127.0.0.1:{api}")
        sim = VehicleSim("px4", kw.pop("instance", 0), HOME, api_port=api, sim_port=0, **kw)
        sim.start()
    else:
        sim = VehicleSim("ardupilot", kw.pop("instance", 0), HOME, tcp_port=0, **kw).start()
        client = Client(sim.conn)
    client.first_heartbeat = client.recv("HEARTBEAT", 3.0)
    assert client.first_heartbeat is not None
    return sim, client


@pytest.fixture
def open_sims() -> Iterator[list]:
    made: list = []
    yield made
    for sim, client in made:
        client.close()
        sim.stop()


@pytest.fixture(params=["px4", "ardupilot"])
def vehicle(request, open_sims) -> tuple[VehicleSim, Client]:
    pair = start(request.param)
    open_sims.append(pair)
    return pair


def test_heartbeat_names_the_autopilot_and_mode(open_sims) -> None:
    px4 = start("px4", instance=2)
    ardu = start("ardupilot", instance=2)
    open_sims += [px4, ardu]
    hb = px4[1].first_heartbeat
    assert hb.autopilot == mavlink.MAV_AUTOPILOT_PX4
    assert hb.type == mavlink.MAV_TYPE_QUADROTOR
    assert hb.get_srcSystem() == 3  # PX4 SITL: MAV_SYS_ID = 1 + instance
    assert mode_name("px4", hb.custom_mode) == "AUTO.LOITER"
    assert hb.custom_mode == (4 << 16) | (3 << 24)
    hb = ardu[1].first_heartbeat
    assert hb.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert mode_name("ardupilot", hb.custom_mode) == "STABILIZE"
    assert not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED


def test_default_ports_follow_the_real_sitl_conventions() -> None:
    px4 = VehicleSim("px4", instance=7, home=HOME)
    try:
        assert px4.conn == "udp:127.0.0.1:14547"  # the offboard-API port 14540 + i
        assert px4.port == 14587  # PX4's own port 14580 + i
    finally:
        px4.close()
    ardu = VehicleSim("ardupilot", instance=7, home=HOME)
    try:
        assert ardu.conn == "tcp:127.0.0.1:5830"  # SERIAL0 at 5760 + 10 i
    finally:
        ardu.close()


def test_px4_sim_answers_whoever_talks_to_it(open_sims) -> None:
    sim = VehicleSim("px4", 0, HOME, api_port=free_udp_port(), sim_port=0).start()
    client = Client(f"udpout:127.0.0.1:{sim.port}")
    open_sims.append((sim, client))
    client.m.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    assert client.recv("HEARTBEAT", 3.0) is not None


def test_arming_refused_until_ready_with_the_autopilots_result(open_sims) -> None:
    for autopilot, expected in (
        ("px4", mavlink.MAV_RESULT_TEMPORARILY_REJECTED),
        ("ardupilot", mavlink.MAV_RESULT_FAILED),
    ):
        sim, client = start(autopilot, ready_after_s=60.0)
        open_sims.append((sim, client))
        assert client.command(sim.sysid, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == expected
        text = client.recv("STATUSTEXT", 2.0)
        assert text is not None and "EKF" in text.text
        assert not sim.truth().armed


def test_ardupilot_refuses_to_arm_in_land_and_arms_in_guided(open_sims) -> None:
    sim, client = start("ardupilot")
    open_sims.append((sim, client))
    time.sleep(0.3)  # past ready_after_s
    assert client.set_mode(sim, "LAND") == mavlink.MAV_RESULT_ACCEPTED
    arm = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
    assert client.command(sim.sysid, arm, 1) == mavlink.MAV_RESULT_FAILED
    assert client.set_mode(sim, "GUIDED") == mavlink.MAV_RESULT_ACCEPTED
    assert client.command(sim.sysid, arm, 1) == mavlink.MAV_RESULT_ACCEPTED
    assert sim.truth().armed
    # Take-off outside GUIDED/LOITER is refused, like Copter's do_user_takeoff.
    assert client.set_mode(sim, "BRAKE") == mavlink.MAV_RESULT_ACCEPTED
    takeoff = mavlink.MAV_CMD_NAV_TAKEOFF
    assert client.command(sim.sysid, takeoff, 0, 0, 0, 0, 0, 0, 3.0) == mavlink.MAV_RESULT_FAILED


def send_setpoints(client: Client, sim: VehicleSim, seconds: float, rate_hz: float = 20.0) -> None:
    mask = 0x0C00 | 0b111111  # acceleration only (zero): any setpoint is proof of life
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        client.m.mav.set_position_target_local_ned_send(
            0, sim.sysid, 1, mavlink.MAV_FRAME_LOCAL_NED, mask, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0
        )
        time.sleep(1.0 / rate_hz)


def test_px4_refuses_offboard_without_a_setpoint_stream(open_sims) -> None:
    sim, client = start("px4", offboard_min_stream_s=0.3)
    open_sims.append((sim, client))
    time.sleep(0.3)
    assert client.set_mode(sim, "OFFBOARD") == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    # Stream until the vehicle takes OFFBOARD (bounded): on a loaded machine the sim's
    # clock can see fewer setpoints per wall second than were sent.
    for _ in range(10):
        send_setpoints(client, sim, 0.5)
        if client.set_mode(sim, "OFFBOARD") == mavlink.MAV_RESULT_ACCEPTED:
            break
    assert sim.truth().mode == "OFFBOARD"
    # Stream stops -> offboard-loss failsafe to hold (COM_OF_LOSS_T).
    hb = client.recv("HEARTBEAT", 4.0, lambda m: mode_name("px4", m.custom_mode) == "AUTO.LOITER")
    assert hb is not None
    assert sim.counters["offboard_loss_failsafes"] == 1


def test_set_message_interval_is_honoured(vehicle) -> None:
    sim, client = vehicle
    lpn = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
    interval = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
    assert client.command(sim.sysid, interval, lpn, 100000) == mavlink.MAV_RESULT_ACCEPTED
    assert sim.message_interval(lpn) == pytest.approx(0.1)
    assert client.command(sim.sysid, interval, lpn, -1) == mavlink.MAV_RESULT_ACCEPTED
    assert sim.message_interval(lpn) is None
    time.sleep(0.1)  # let in-flight packets land, then nothing more may come
    while client.m.recv_match(type="LOCAL_POSITION_NED", blocking=False) is not None:
        pass
    assert client.recv("LOCAL_POSITION_NED", 0.5) is None
    assert client.command(sim.sysid, interval, lpn, 0) == mavlink.MAV_RESULT_ACCEPTED
    assert client.recv("LOCAL_POSITION_NED", 1.0) is not None
    assert client.command(sim.sysid, interval, 9999, 1000) == mavlink.MAV_RESULT_DENIED


def test_origin_and_global_position_come_from_the_configured_home(open_sims) -> None:
    origin = (47.3970, 8.5450, 487.0)  # EKF origin differs from where the vehicle stands
    sim, client = start("ardupilot", origin=origin)
    open_sims.append((sim, client))
    req = mavlink.MAV_CMD_REQUEST_MESSAGE
    got = client.recv("GPS_GLOBAL_ORIGIN", 2.0)  # announced once when ready
    assert got is not None
    assert client.command(sim.sysid, req, mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN) == 0
    got = client.recv("GPS_GLOBAL_ORIGIN", 2.0)
    assert got.latitude == round(origin[0] * 1e7) and got.longitude == round(origin[1] * 1e7)
    assert got.altitude == round(origin[2] * 1000)
    gpi = client.recv("GLOBAL_POSITION_INT", 2.0)
    assert gpi.lat == pytest.approx(HOME[0] * 1e7, abs=2)
    assert gpi.lon == pytest.approx(HOME[1] * 1e7, abs=2)
    assert gpi.alt == pytest.approx(HOME[2] * 1000, abs=2)
    assert gpi.relative_alt == 0
    lpn = client.recv("LOCAL_POSITION_NED", 2.0)
    assert lpn.x == pytest.approx((HOME[0] - origin[0]) * 111_200, rel=0.01)
    assert lpn.z == pytest.approx(-(HOME[2] - origin[2]), abs=0.01)


def test_origin_request_before_ready_is_rejected(open_sims) -> None:
    sim, client = start("px4", ready_after_s=60.0)
    open_sims.append((sim, client))
    req = mavlink.MAV_CMD_REQUEST_MESSAGE
    result = client.command(sim.sysid, req, mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)
    assert result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED


def test_unknown_and_muted_commands(open_sims) -> None:
    sim, client = start("px4", mute_commands=[mavlink.MAV_CMD_NAV_TAKEOFF])
    open_sims.append((sim, client))
    assert client.command(sim.sysid, mavlink.MAV_CMD_DO_PARACHUTE, 1) == (
        mavlink.MAV_RESULT_UNSUPPORTED
    )
    assert client.command(sim.sysid, mavlink.MAV_CMD_NAV_TAKEOFF, timeout=0.5) is None
    assert sim.counters["muted_commands"] == 1


def test_garbage_is_counted_and_the_vehicle_keeps_answering(open_sims) -> None:
    sim, client = start("ardupilot")
    open_sims.append((sim, client))
    noise = bytes(b for b in range(256) if b not in (0xFD, 0xFE))  # no frame markers
    corrupt = bytearray(client.m.mav.heartbeat_encode(6, 8, 0, 0, 0).pack(client.m.mav))
    corrupt[-1] ^= 0xFF  # bad CRC
    client.m.write(noise + bytes(corrupt) + noise)
    # A bogus length byte can swallow the next frame on a stream, as on a real serial link;
    # the command protocol retransmits, so do the same.
    results = [client.command(sim.sysid, mavlink.MAV_CMD_DO_PARACHUTE, 1, timeout=0.5)]
    while results[-1] is None and len(results) < 5:
        results.append(client.command(sim.sysid, mavlink.MAV_CMD_DO_PARACHUTE, 1, timeout=0.5))
    assert results[-1] == mavlink.MAV_RESULT_UNSUPPORTED
    assert sim.counters["bad_messages"] >= 1
    assert sim.truth().mode == "STABILIZE"


def test_setpoints_with_unsupported_frame_or_nan_are_rejected(open_sims) -> None:
    sim, client = start("px4")
    open_sims.append((sim, client))
    nan = float("nan")
    send = client.m.mav.set_position_target_local_ned_send
    send(0, sim.sysid, 1, mavlink.MAV_FRAME_BODY_NED, 0x0C00, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    send(0, sim.sysid, 1, mavlink.MAV_FRAME_LOCAL_NED, 0x0C00, nan, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    # NaN in a masked (ignored) field is fine.
    pos_only = 0x0DF8
    send(
        0,
        sim.sysid,
        1,
        mavlink.MAV_FRAME_LOCAL_NED,
        pos_only,
        1,
        2,
        3,
        nan,
        nan,
        nan,
        0,
        0,
        0,
        0,
        0,
    )
    deadline = time.monotonic() + 2.0
    while sim.counters["setpoints_received"] < 1 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert sim.counters["setpoints_rejected_frame"] == 1
    assert sim.counters["setpoints_rejected_invalid"] == 1
    sp = sim.last_setpoint()
    assert sp.pos.tolist() == [1.0, 2.0, 3.0] and sp.vel is None and sp.acc is None


def test_px4_takeoff_climbs_to_the_amsl_altitude_then_holds(open_sims) -> None:
    sim, client = start("px4", takeoff_speed=3.0)
    open_sims.append((sim, client))
    time.sleep(0.3)
    assert client.command(sim.sysid, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    nan = float("nan")
    takeoff = mavlink.MAV_CMD_NAV_TAKEOFF
    assert client.command(sim.sysid, takeoff, nan, 0, 0, nan, nan, nan, HOME[2] + 1.5) == 0
    hb = client.recv("HEARTBEAT", 8.0, lambda m: mode_name("px4", m.custom_mode) == "AUTO.LOITER")
    assert hb is not None and hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert -sim.truth().pos_ned[2] == pytest.approx(1.5, abs=0.15)
    # Disarming in the air is refused unless forced.
    arm = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
    assert client.command(sim.sysid, arm, 0) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED


def test_cli_process_reports_its_connection_and_exits_on_sigterm() -> None:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen(
        [sys.executable, "-m", "sitl.vehicle", "--autopilot", "ardupilot", "--tcp-port", "0"]
        + ["--home", "47.4,8.5,500", "--ready-after", "0.1"],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    with reaped(proc):
        line = json.loads(proc.stdout.readline())
        assert line["event"] == "listening" and line["autopilot"] == "ardupilot"
        client = Client(line["conn"])
        try:
            hb = client.recv("HEARTBEAT", 5.0)
            assert hb is not None and hb.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
            gpi = client.recv("GLOBAL_POSITION_INT", 5.0)
            assert gpi.lat == round(47.4 * 1e7)
        finally:
            client.close()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10.0) == 0
