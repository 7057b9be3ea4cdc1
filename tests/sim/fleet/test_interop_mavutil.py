"""`trajcast fleet` against pymavlink's ``mavutil``: what a PX4 SITL gives a plain MAVLink client.

The listener is ``mavutil.mavlink_connection("udpin:127.0.0.1:PORT")`` with MAVSDK's ids (system 245,
component 190), so every COMMAND_ACK check below is the one MAVSDK makes. The expected stream rates
are PX4's defaults for an Onboard link (mavlink_main.cpp, MAVLINK_MODE_ONBOARD, which PX4 SITL uses
on port 14540), measured in wall-clock time with the fleet at --speedup 1.

Most tests share one fleet (module scope) and run in file order: the read-only ones first, then the
ones that change the vehicle's state (each one undoes its change when it can).
"""

from __future__ import annotations

import math
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import pytest
from pymavlink import mavutil

from sim.fleet.scenario import load_scenario

M = mavutil.mavlink
OUR_SYSID, OUR_COMPID = 245, 190  # MAVSDK's defaults as a ground station
VEHICLE = (1, 1)  # the first vehicle: system 1, component 1 (autopilot)
FIRST_HEARTBEAT_TIMEOUT_S = 60.0  # the fleet's start-up (imports, JIT) included
ACK_TIMEOUT_S = 1.0  # MAVSDK gives up on a try after 0.5 s and retries; allow one retry's worth

HOLD = (4 << 16) | (3 << 24)  # PX4 AUTO / LOITER = 50593792
OFFBOARD = 6 << 16  # 393216

# PX4 Onboard defaults (Hz); the test allows +-20 %.
PX4_ONBOARD_RATES_HZ = {
    "HEARTBEAT": 1.0,
    "ATTITUDE": 100.0,
    "GLOBAL_POSITION_INT": 50.0,
    "LOCAL_POSITION_NED": 30.0,
    "POSITION_TARGET_LOCAL_NED": 10.0,
    "SYS_STATUS": 5.0,
    "EXTENDED_SYS_STATE": 5.0,
}
RATE_TOLERANCE = 0.2
REQUIRED_MESSAGES = (
    "HEARTBEAT",
    "SYS_STATUS",
    "ATTITUDE",
    "LOCAL_POSITION_NED",
    "GLOBAL_POSITION_INT",
    "POSITION_TARGET_LOCAL_NED",
    "EXTENDED_SYS_STATE",
    "HOME_POSITION",
    "WIND_COV",
)
NAN = float("nan")


@dataclass
class Link:
    """A mavutil listener on the fleet's target port, and the fleet that sends to it."""

    conn: Any  # mavutil.mavudp
    fleet: Any  # conftest.FleetRun

    def send_command(self, command: int, params: tuple[float, ...], target: tuple[int, int] = VEHICLE) -> None:
        p = (*params, *([0.0] * (7 - len(params))))
        self.conn.mav.command_long_send(target[0], target[1], command, 0, *p)

    def recv(self, mtype: str | list[str], timeout_s: float, where: Callable[[Any], bool] | None = None, source: tuple[int, int] | None = VEHICLE) -> Any:
        """The next message of ``mtype`` (from ``source``, passing ``where``), or None after ``timeout_s``."""
        types = [mtype] if isinstance(mtype, str) else mtype
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            msg = self.conn.recv_match(type=types, blocking=True, timeout=min(left, 0.2))
            if msg is None:
                self.fleet.check_alive()
                continue
            if source is not None and (msg.get_srcSystem(), msg.get_srcComponent()) != source:
                continue
            if where is None or where(msg):
                return msg
        return None

    def expect(
        self, mtype: str | list[str], timeout_s: float, what: str, where: Callable[[Any], bool] | None = None, source: tuple[int, int] | None = VEHICLE
    ) -> Any:
        msg = self.recv(mtype, timeout_s, where, source)
        if msg is None:
            pytest.fail(f"no {what} within {timeout_s:g} s\n{self.fleet.output()}")
        return msg

    def command(self, command: int, params: tuple[float, ...], target: tuple[int, int] = VEHICLE) -> Any:
        """Send COMMAND_LONG and return its COMMAND_ACK, checking the ACK's addressing as MAVSDK does:
        from the target's system and component, to us (target_system/target_component 245/190)."""
        self.send_command(command, params, target)
        ack = self.expect("COMMAND_ACK", ACK_TIMEOUT_S, f"COMMAND_ACK for command {command} from {target}", where=lambda m: m.command == command, source=target)
        assert (ack.target_system, ack.target_component) == (OUR_SYSID, OUR_COMPID), (
            f"COMMAND_ACK for {command} targets {ack.target_system}/{ack.target_component}, not the sender {OUR_SYSID}/{OUR_COMPID}: "
            "MAVSDK ignores an ACK addressed to another system or component"
        )
        return ack

    def drain(self) -> None:
        """Throw away what is already queued, so what follows is fresh."""
        while self.conn.recv_msg() is not None:
            pass

    def collect(self, seconds: float) -> dict[str, list[float]]:
        """Arrival times (monotonic s) per message type from the first vehicle over ``seconds``."""
        self.drain()
        times: dict[str, list[float]] = defaultdict(list)
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            msg = self.conn.recv_match(blocking=True, timeout=0.05)
            if msg is None or (msg.get_srcSystem(), msg.get_srcComponent()) != VEHICLE:
                continue
            times[msg.get_type()].append(time.monotonic())
        self.fleet.check_alive()
        return times


def rate_hz(stamps: list[float]) -> float:
    """Mean rate from arrival times: (n - 1) intervals over the span (0 with fewer than 2)."""
    if len(stamps) < 2 or stamps[-1] <= stamps[0]:
        return 0.0
    return (len(stamps) - 1) / (stamps[-1] - stamps[0])


def heartbeat_where(link: Link, predicate: Callable[[Any], bool], timeout_s: float, what: str) -> Any:
    return link.expect("HEARTBEAT", timeout_s, what, where=predicate)


def open_link(port: int, start_fleet: Callable[..., Any], vehicles: int = 1) -> Link:
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=OUR_SYSID, source_component=OUR_COMPID)
    fleet = start_fleet(port, vehicles=vehicles)
    link = Link(conn, fleet)
    link.expect("HEARTBEAT", FIRST_HEARTBEAT_TIMEOUT_S, "first HEARTBEAT from system 1 component 1")
    return link


@pytest.fixture(scope="module")
def link(start_fleet_module: Callable[..., Any], free_port: Callable[[], int]) -> Iterator[Link]:
    link = open_link(free_port(), start_fleet_module)
    yield link
    link.conn.close()


# --- read-only ---------------------------------------------------------------------------------


def test_heartbeat_identifies_a_px4_quadrotor(link: Link) -> None:
    hb = link.expect("HEARTBEAT", 3.0, "HEARTBEAT")
    assert hb.autopilot == M.MAV_AUTOPILOT_PX4, f"autopilot {hb.autopilot}, expected MAV_AUTOPILOT_PX4 (12)"
    assert hb.type == M.MAV_TYPE_QUADROTOR, f"type {hb.type}, expected MAV_TYPE_QUADROTOR (2)"
    assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, (
        f"base_mode {hb.base_mode:#x} lacks MAV_MODE_FLAG_CUSTOM_MODE_ENABLED: MAVSDK then never decodes custom_mode (flight mode UNKNOWN)"
    )
    assert hb.mavlink_version == 3
    assert hb.get_msgbuf()[0] == 0xFD, "HEARTBEAT is not MAVLink 2 (magic 0xFD)"
    main, sub = (hb.custom_mode >> 16) & 0xFF, (hb.custom_mode >> 24) & 0xFF
    assert mavutil.interpret_px4_mode(hb.base_mode, hb.custom_mode) != "UNKNOWN", (
        f"custom_mode {hb.custom_mode} (main {main}, sub {sub}) has no PX4 mode name in pymavlink/MAVProxy (Auto-Ready 4/1 has none; use Hold 4/3)"
    )
    assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED, "armed at start-up"


def test_streams_every_message_a_client_needs(link: Link) -> None:
    times = link.collect(3.0)
    if "HOME_POSITION" not in times:  # PX4 streams it at 0.5 Hz only: ask for it, as MAVSDK does
        ack = link.command(M.MAV_CMD_REQUEST_MESSAGE, (M.MAVLINK_MSG_ID_HOME_POSITION, NAN, NAN, NAN, NAN, NAN, NAN))
        assert ack.result == M.MAV_RESULT_ACCEPTED, f"REQUEST_MESSAGE(HOME_POSITION) answered {ack.result}"
        if link.recv("HOME_POSITION", 2.0) is not None:
            times["HOME_POSITION"].append(time.monotonic())
    missing = [m for m in REQUIRED_MESSAGES if m not in times]
    assert not missing, f"not received from 1/1: {missing}; received {sorted(times)}"


def test_home_position_and_global_position_agree(link: Link) -> None:
    link.send_command(M.MAV_CMD_REQUEST_MESSAGE, (M.MAVLINK_MSG_ID_HOME_POSITION, NAN, NAN, NAN, NAN, NAN, NAN))
    home = link.expect("HOME_POSITION", 3.0, "HOME_POSITION")
    gpi = link.expect("GLOBAL_POSITION_INT", 1.0, "GLOBAL_POSITION_INT")
    lpn = link.expect("LOCAL_POSITION_NED", 1.0, "LOCAL_POSITION_NED")
    assert (home.latitude, home.longitude) != (0, 0), "home at 0/0"
    assert abs(gpi.lat - home.latitude) < 1000 and abs(gpi.lon - home.longitude) < 1000, (
        f"on the ground the vehicle is at {gpi.lat}/{gpi.lon} degE7, more than ~10 m from home {home.latitude}/{home.longitude}"
    )
    assert abs(gpi.relative_alt) < 500, f"relative_alt {gpi.relative_alt} mm on the ground"
    assert abs(gpi.alt - home.altitude) < 1000, f"alt {gpi.alt} mm vs home altitude {home.altitude} mm"
    assert math.hypot(lpn.x, lpn.y) < 1.0 and abs(lpn.z) < 0.5, f"LOCAL_POSITION_NED {lpn.x:.2f}/{lpn.y:.2f}/{lpn.z:.2f} on the ground"
    assert all(math.isfinite(q) for q in home.q) and abs(math.hypot(*home.q) - 1.0) < 1e-3, f"HOME_POSITION.q {list(home.q)} is not a unit quaternion"


def test_request_message_sends_home_position_once_with_its_stream_stopped(link: Link) -> None:
    """MAV_CMD_REQUEST_MESSAGE(HOME_POSITION) answered on its own: with the 0.5 Hz stream stopped
    (SET_MESSAGE_INTERVAL -1), nothing arrives unasked, and one request brings exactly one. The
    stream is restored (interval 0 = default) for the tests that share this fleet."""
    home_id = M.MAVLINK_MSG_ID_HOME_POSITION
    expected = load_scenario(None, 1, "paper-quadrotor").vehicles[0]  # the module's fleet: one idle vehicle, no scenario
    link.drain()
    ack = link.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, (home_id, -1.0, NAN, NAN, NAN, NAN, 0.0))
    try:
        assert ack.result == M.MAV_RESULT_ACCEPTED, f"SET_MESSAGE_INTERVAL(HOME_POSITION, -1 = stop) answered {ack.result}"
        unasked = link.recv("HOME_POSITION", 2.5)  # the stream's interval is 2 s: it would show in 2.5 s
        assert unasked is None, f"HOME_POSITION still streamed after SET_MESSAGE_INTERVAL -1: {unasked}"
        ack = link.command(M.MAV_CMD_REQUEST_MESSAGE, (home_id, NAN, NAN, NAN, NAN, NAN, NAN))
        assert ack.result == M.MAV_RESULT_ACCEPTED, f"REQUEST_MESSAGE(HOME_POSITION) answered {ack.result}"
        home = link.expect("HOME_POSITION", 2.0, "HOME_POSITION after REQUEST_MESSAGE with its stream stopped")
        again = link.recv("HOME_POSITION", 2.5)
        assert again is None, f"a second HOME_POSITION after one REQUEST_MESSAGE with the stream stopped: {again}"
    finally:
        ack = link.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, (home_id, 0.0, NAN, NAN, NAN, NAN, 0.0))
    assert ack.result == M.MAV_RESULT_ACCEPTED, f"SET_MESSAGE_INTERVAL(HOME_POSITION, 0 = default) answered {ack.result}"
    want = (round(expected.home_lat_deg * 1e7), round(expected.home_lon_deg * 1e7), round(expected.home_alt_m * 1000))
    got = (home.latitude, home.longitude, home.altitude)
    assert all(abs(g - w) <= 1 for g, w in zip(got, want, strict=True)), f"HOME_POSITION lat/lon (degE7)/alt (mm) {got}, the vehicle's home is {want}"
    link.expect("HOME_POSITION", 3.0, "streamed HOME_POSITION again after SET_MESSAGE_INTERVAL 0 (default 0.5 Hz)")


def test_sys_status_reports_healthy_sensors_and_prearm(link: Link) -> None:
    """What MAVSDK's Telemetry.health reads (telemetry_impl.cpp process_sys_status)."""
    st = link.expect("SYS_STATUS", 2.0, "SYS_STATUS")
    need = {
        "3D_GYRO": M.MAV_SYS_STATUS_SENSOR_3D_GYRO,
        "3D_ACCEL": M.MAV_SYS_STATUS_SENSOR_3D_ACCEL,
        "3D_MAG": M.MAV_SYS_STATUS_SENSOR_3D_MAG,
        "GPS": M.MAV_SYS_STATUS_SENSOR_GPS,
        "PREARM_CHECK": M.MAV_SYS_STATUS_PREARM_CHECK,
    }
    bad = [name for name, bit in need.items() if not (st.onboard_control_sensors_present & bit and st.onboard_control_sensors_health & bit)]
    assert not bad, (
        f"SYS_STATUS present {st.onboard_control_sensors_present:#x} health {st.onboard_control_sensors_health:#x}: "
        f"{bad} not present+healthy (MAVSDK health.is_armable / is_global_position_ok / calibration flags stay false)"
    )


def test_stream_rates_match_px4_onboard_defaults(link: Link) -> None:
    times = link.collect(4.0)
    report, bad = [], []
    for name, expected in PX4_ONBOARD_RATES_HZ.items():
        got = rate_hz(times.get(name, []))
        report.append(f"{name} {got:.1f} Hz (PX4 {expected:g})")
        if abs(got - expected) > RATE_TOLERANCE * expected:
            bad.append(name)
    print("\n".join(report))
    assert not bad, f"rates off by more than {RATE_TOLERANCE:.0%}: {bad}\n" + "\n".join(report)


def test_set_message_interval_changes_a_rate_and_is_acked(link: Link) -> None:
    lpn = M.MAVLINK_MSG_ID_LOCAL_POSITION_NED
    ack = link.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, (lpn, 100_000.0, NAN, NAN, NAN, NAN, 0.0))  # 10 Hz
    assert ack.result == M.MAV_RESULT_ACCEPTED, f"SET_MESSAGE_INTERVAL answered {ack.result}"
    try:
        got = rate_hz(link.collect(3.0)["LOCAL_POSITION_NED"])
        assert abs(got - 10.0) <= RATE_TOLERANCE * 10.0, f"LOCAL_POSITION_NED at {got:.1f} Hz after asking for 10 Hz"
    finally:
        ack = link.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, (lpn, 0.0))  # 0: back to the default rate
    assert ack.result == M.MAV_RESULT_ACCEPTED, f"SET_MESSAGE_INTERVAL(interval 0 = default) answered {ack.result}"
    got = rate_hz(link.collect(2.0)["LOCAL_POSITION_NED"])
    assert abs(got - 30.0) <= RATE_TOLERANCE * 30.0, f"LOCAL_POSITION_NED at {got:.1f} Hz after interval 0 (default, PX4 30 Hz)"


def test_request_message_returns_autopilot_version(link: Link) -> None:
    """pymavlink's way: unused params 0 (MAVSDK's NaN way is below)."""
    link.drain()
    ack = link.command(M.MAV_CMD_REQUEST_MESSAGE, (M.MAVLINK_MSG_ID_AUTOPILOT_VERSION,))
    assert ack.result == M.MAV_RESULT_ACCEPTED, f"REQUEST_MESSAGE(AUTOPILOT_VERSION) answered {ack.result}"
    ver = link.expect("AUTOPILOT_VERSION", 1.0, "AUTOPILOT_VERSION after REQUEST_MESSAGE")
    assert ver.capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2, f"capabilities {ver.capabilities:#x} lack MAVLINK2"


def test_commands_with_nan_unused_params_are_accepted(link: Link) -> None:
    """MAVSDK sends NaN for every parameter it does not use (PX4's convention; e.g. takeoff is seven NaNs)."""
    ack = link.command(M.MAV_CMD_REQUEST_MESSAGE, (M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, NAN, NAN, NAN, NAN, NAN, NAN))
    assert ack.result == M.MAV_RESULT_ACCEPTED, f"REQUEST_MESSAGE with NaN params 2-7 answered {ack.result}"
    link.expect("AUTOPILOT_VERSION", 1.0, "AUTOPILOT_VERSION after REQUEST_MESSAGE with NaN params")
    ack = link.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, (M.MAVLINK_MSG_ID_SYS_STATUS, 0.0, NAN, NAN, NAN, NAN, NAN))
    assert ack.result == M.MAV_RESULT_ACCEPTED, f"SET_MESSAGE_INTERVAL with NaN params 3-7 answered {ack.result}"


def test_command_ack_answers_whoever_sent_the_command(link: Link) -> None:
    """A second client (its own socket, system 200 component 42) gets its own ACK, addressed to it,
    and the target keeps receiving the streams."""
    link.drain()
    link.expect("HEARTBEAT", 3.0, "HEARTBEAT")  # any message gives us the vehicle's address
    assert link.conn.clients, "no vehicle address seen"
    host, port = next(iter(link.conn.clients))
    other = mavutil.mavlink_connection(f"udpout:{host}:{port}", source_system=200, source_component=42)
    try:
        other.mav.command_long_send(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, NAN, NAN, NAN, NAN, NAN, NAN)
        deadline = time.monotonic() + ACK_TIMEOUT_S
        ack = None
        while ack is None and time.monotonic() < deadline:
            ack = other.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.1)
        assert ack is not None, f"no COMMAND_ACK came back to the sender's own address within {ACK_TIMEOUT_S} s"
        assert (ack.get_srcSystem(), ack.get_srcComponent()) == VEHICLE, f"ACK from {ack.get_srcSystem()}/{ack.get_srcComponent()}"
        assert (ack.target_system, ack.target_component) == (200, 42), f"ACK targets {ack.target_system}/{ack.target_component}, not the sender 200/42"
        assert ack.command == M.MAV_CMD_REQUEST_MESSAGE and ack.result == M.MAV_RESULT_ACCEPTED
    finally:
        other.close()
    link.drain()
    link.expect("HEARTBEAT", 3.0, "HEARTBEAT at the target after another client sent a command")


# --- changes the vehicle's state -----------------------------------------------------------------


def test_arm_sets_the_safety_armed_flag(link: Link) -> None:
    ack = link.command(M.MAV_CMD_COMPONENT_ARM_DISARM, (1.0, NAN, NAN, NAN, NAN, NAN, NAN))
    assert ack.result == M.MAV_RESULT_ACCEPTED, f"arm answered {ack.result}"
    hb = heartbeat_where(link, lambda m: m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED, 2.5, "HEARTBEAT with MAV_MODE_FLAG_SAFETY_ARMED after arming")
    assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, "CUSTOM_MODE_ENABLED lost when armed"
    ack = link.command(M.MAV_CMD_COMPONENT_ARM_DISARM, (0.0, NAN, NAN, NAN, NAN, NAN, NAN))
    assert ack.result == M.MAV_RESULT_ACCEPTED, f"disarm on the ground answered {ack.result}"
    heartbeat_where(link, lambda m: not m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED, 2.5, "HEARTBEAT without SAFETY_ARMED after disarming")


def test_do_set_mode_hold_is_reflected_in_heartbeat(link: Link) -> None:
    """As MAVSDK's Action.hold() sends it: base mode CUSTOM_MODE_ENABLED, main 4 (AUTO), sub 3 (LOITER)."""
    ack = link.command(M.MAV_CMD_DO_SET_MODE, (float(M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), 4.0, 3.0, NAN, NAN, NAN, NAN))
    assert ack.result == M.MAV_RESULT_ACCEPTED, f"DO_SET_MODE hold answered {ack.result}"
    hb = heartbeat_where(link, lambda m: m.custom_mode == HOLD, 2.5, f"HEARTBEAT with custom_mode {HOLD} (PX4 Hold)")
    assert mavutil.mode_string_v10(hb) == "LOITER"


def test_offboard_needs_setpoints_first(link: Link) -> None:
    """PX4 refuses OFFBOARD (ACK TEMPORARILY_REJECTED) unless setpoints are streaming (>= 2 Hz, within
    COM_OF_LOSS_T), and accepts it once they are."""
    link.drain()
    ack = link.command(M.MAV_CMD_DO_SET_MODE, (float(M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), 6.0, 0.0, NAN, NAN, NAN, NAN))
    refused = (M.MAV_RESULT_TEMPORARILY_REJECTED, M.MAV_RESULT_DENIED)
    assert ack.result in refused, f"OFFBOARD without setpoints answered {ack.result} (PX4: TEMPORARILY_REJECTED)"

    lpn = link.expect("LOCAL_POSITION_NED", 1.0, "LOCAL_POSITION_NED")
    mask = 0b1001_1111_1000  # MAVSDK set_position_ned: use x, y, z and yaw (2552)

    def setpoint() -> None:
        link.conn.mav.set_position_target_local_ned_send(0, 1, 1, M.MAV_FRAME_LOCAL_NED, mask, lpn.x, lpn.y, lpn.z, 0, 0, 0, 0, 0, 0, 0.0, 0.0)

    end = time.monotonic() + 1.0
    while time.monotonic() < end:  # 1 s of setpoints at 20 Hz, as MAVSDK streams them
        setpoint()
        time.sleep(0.05)
    setpoint()
    ack = link.command(M.MAV_CMD_DO_SET_MODE, (float(M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), 6.0, 0.0, NAN, NAN, NAN, NAN))
    try:
        assert ack.result == M.MAV_RESULT_ACCEPTED, f"OFFBOARD with setpoints streaming answered {ack.result}"
        deadline = time.monotonic() + 2.5
        seen = None
        while seen is None and time.monotonic() < deadline:
            setpoint()
            seen = link.recv("HEARTBEAT", 0.05, where=lambda m: m.custom_mode == OFFBOARD)
        assert seen is not None, f"no HEARTBEAT with custom_mode {OFFBOARD} (OFFBOARD) within 2.5 s (MAVSDK stops its setpoints after 3 s)"
    finally:
        link.command(M.MAV_CMD_DO_SET_MODE, (float(M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), 4.0, 3.0, NAN, NAN, NAN, NAN))


# --- a fleet of two, started before its ground station ----------------------------------------------


def test_two_vehicles_and_commands_reach_only_their_target(start_fleet: Callable[..., Any], udp_port: int) -> None:
    """PX4 SITL boots before the ground station; and MAVSDK (like pymavlink's udpin) sends every
    message to every vehicle it has heard from, so a vehicle must ignore commands for another sysid."""
    fleet = start_fleet(udp_port, vehicles=2)
    time.sleep(2.0)  # the fleet sends into a closed port for a while
    fleet.check_alive()
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{udp_port}", source_system=OUR_SYSID, source_component=OUR_COMPID)
    link = Link(conn, fleet)
    try:
        hb1 = link.expect("HEARTBEAT", FIRST_HEARTBEAT_TIMEOUT_S, "HEARTBEAT from system 1", source=(1, 1))
        hb2 = link.expect("HEARTBEAT", 5.0, "HEARTBEAT from system 2 component 1", source=(2, 1))
        assert hb1.autopilot == hb2.autopilot == M.MAV_AUTOPILOT_PX4
        assert len(conn.clients) >= 2, f"both vehicles send from one address {conn.clients}: each needs its own socket"
        ack = link.command(M.MAV_CMD_COMPONENT_ARM_DISARM, (1.0, NAN, NAN, NAN, NAN, NAN, NAN), target=(2, 1))
        assert ack.result == M.MAV_RESULT_ACCEPTED, f"arm of system 2 answered {ack.result}"
        link.expect("HEARTBEAT", 2.5, "system 2 armed", where=lambda m: m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED, source=(2, 1))
        stray = link.recv("COMMAND_ACK", 0.5, source=(1, 1))
        assert stray is None, f"system 1 acknowledged a command for system 2: {stray}"
        hb1 = link.expect("HEARTBEAT", 2.5, "HEARTBEAT from system 1", source=(1, 1))
        assert not hb1.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED, "system 1 armed on a command for system 2"
    finally:
        conn.close()
