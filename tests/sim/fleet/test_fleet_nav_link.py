"""The fleet's MAVLink navigation and mission messages (sim.fleet.nav_link, sim.fleet.mission_link) in
process: the rig of test_fleet_link (one real UDP socket on 127.0.0.1, pymavlink frames, the fleet
stepped by hand). What each message does to the fleet is checked in its local ENU frame."""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from sim.fleet.mission import MissionState, NavItem, NavKind
from sim.fleet.px4 import FlightMode
from sim.frames import LocalFrame
from sim.params import VehicleParams
from tests.sim.fleet.test_fleet_link import GCS, HEADINGS_DEG, HOMES, SYSIDS, Rig, one_numba_thread, taking_off

NAN = math.nan
IGNORE_POS, IGNORE_VEL, IGNORE_ACC = 0x7, 0x38, 0x1C0


@pytest.fixture(scope="module", autouse=True)
def _one_numba_thread() -> Iterator[None]:
    with one_numba_thread():
        yield


@pytest.fixture
def rig(quad: VehicleParams) -> Iterator[Rig]:
    with taking_off(quad) as r:
        yield r


def setpoint(rig: Rig, i: int, frame: int, mask: int = 0) -> Any:
    # NED-ordered values: position (3, 4, -5), velocity (2, 0, -0.5), acceleration (0.1, 0.2, 0.3)
    return rig.client.mav.set_position_target_local_ned_encode(0, SYSIDS[i], 1, frame, mask, 3.0, 4.0, -5.0, 2.0, 0.0, -0.5, 0.1, 0.2, 0.3, NAN, NAN)


def turned(forward: float, right: float, heading_deg: float) -> np.ndarray:
    """ENU (east, north) of a forward / right vector at a heading."""
    h = math.radians(heading_deg)
    north, east = forward * math.cos(h) - right * math.sin(h), forward * math.sin(h) + right * math.cos(h)
    return np.array([east, north])


NAV_FRAMES = [mavlink.MAV_FRAME_LOCAL_OFFSET_NED, mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED, mavlink.MAV_FRAME_BODY_FRD]


@pytest.mark.parametrize("frame", NAV_FRAMES)
def test_offset_and_body_setpoints_are_turned_and_moved_as_mavlink_defines(rig: Rig, frame: int) -> None:
    rig.pump(100)
    i = 1  # faces 300 deg, on the ground at its home
    f = rig.fleet
    here = f.pos_m[i].copy()
    rig.silent_after(i, setpoint(rig, i, frame))
    assert f.offboard_t_s[i] == pytest.approx(f.t_s) and rig.link.stats.bad_input == 0
    body = frame != mavlink.MAV_FRAME_LOCAL_OFFSET_NED
    offset = frame != mavlink.MAV_FRAME_BODY_NED
    heading = HEADINGS_DEG[i] if body else 0.0  # LOCAL_OFFSET_NED keeps the NED axes
    pos_h = turned(3.0, 4.0, heading) if frame in (mavlink.MAV_FRAME_BODY_OFFSET_NED, mavlink.MAV_FRAME_BODY_FRD) else np.array([4.0, 3.0])
    want_pos = np.array([*pos_h, 5.0]) + (here if offset else 0.0)
    np.testing.assert_allclose(f.offboard[i, 0:3], want_pos, atol=1e-3)
    np.testing.assert_allclose(f.offboard[i, 3:5], turned(2.0, 0.0, heading), atol=1e-5)  # velocity forward
    assert f.offboard[i, 5] == pytest.approx(0.5)
    np.testing.assert_allclose(f.offboard[i, 6:8], turned(0.1, 0.2, heading), atol=1e-5)


def test_a_global_setpoint_becomes_the_local_position(rig: Rig) -> None:
    rig.pump(100)
    i = 0
    lat, lon, _ = LocalFrame(*HOMES[i]).to_geodetic([10.0, 20.0, 0.0])
    mav = rig.client.mav
    x, y = round(float(lat) * 1e7), round(float(lon) * 1e7)
    mask = IGNORE_VEL | IGNORE_ACC
    for frame, alt, up in ((mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 5.0, 5.0), (mavlink.MAV_FRAME_GLOBAL_INT, HOMES[i][2] + 7.0, 7.0)):
        rig.silent_after(i, mav.set_position_target_global_int_encode(0, SYSIDS[i], 1, frame, mask, x, y, alt, 0, 0, 0, 0, 0, 0, NAN, NAN))
        np.testing.assert_allclose(rig.fleet.offboard[i, 0:3], [10.0, 20.0, up], atol=0.02)
    bad = mav.set_position_target_global_int_encode(0, SYSIDS[i], 1, mavlink.MAV_FRAME_GLOBAL_INT, mask, 950_000_000, 0, 10.0, 0, 0, 0, 0, 0, 0, NAN, NAN)
    rig.silent_after(i, bad)
    assert rig.link.stats.bad_input == 1, "a latitude out of range is counted and ignored"


def command_int(rig: Rig, i: int, command: int, frame: int, params: tuple[float, float, float, float], x: int, y: int, z: float) -> Any:
    rig.client.send(rig.link, i, rig.client.mav.command_int_encode(SYSIDS[i], 1, frame, command, 0, 0, *params, x, y, z))
    return rig._ack(command)[0]


def test_do_reposition_in_both_command_forms(rig: Rig) -> None:
    rig.pump(300)  # vehicle 0 took off and holds at 2.5 m
    f, home = rig.fleet, LocalFrame(*HOMES[0])
    lat, lon, _ = home.to_geodetic([15.0, -5.0, 0.0])
    x, y = round(float(lat) * 1e7), round(float(lon) * 1e7)
    change_mode = float(mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE)
    ack = command_int(rig, 0, mavlink.MAV_CMD_DO_REPOSITION, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, (3.0, change_mode, 0.0, math.radians(90.0)), x, y, 6.0)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED and f.mode[0] == FlightMode.HOLD
    np.testing.assert_allclose(f.hold[0], [15.0, -5.0, 6.0], atol=0.01)  # degE7: about a centimetre
    assert f.hold_speed_m_s[0] == 3.0 and f.hold_yaw[0] == pytest.approx(0.0, abs=1e-6), "param4: heading 90 deg (east) in radians, as PX4 reads it"
    ack, _ = rig.command(0, mavlink.MAV_CMD_DO_REPOSITION, -1.0, 0.0, 0.0, NAN, NAN, NAN, HOMES[0][2] + 8.0)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED, "COMMAND_LONG in Hold: NaN keeps the position, param7 is AMSL"
    np.testing.assert_allclose(f.hold[0, 2], 8.0, atol=1e-3)
    assert np.hypot(*(f.hold[0, :2] - f.ref[0, :2])) < 0.5, "NaN latitude and longitude: where it can stop"
    denied = mavlink.MAV_RESULT_DENIED
    assert command_int(rig, 0, mavlink.MAV_CMD_DO_REPOSITION, mavlink.MAV_FRAME_LOCAL_NED, (NAN, 1.0, 0.0, NAN), 10, 10, 5.0).result == denied
    assert command_int(rig, 0, mavlink.MAV_CMD_DO_REPOSITION, mavlink.MAV_FRAME_GLOBAL_INT, (NAN, 1.0, 0.0, NAN), 950_000_000, y, 500.0).result == denied
    ack, _ = rig.command(1, mavlink.MAV_CMD_DO_REPOSITION, -1.0, 1.0, 0.0, NAN, NAN, NAN, NAN)
    assert ack.result == mavlink.MAV_RESULT_DENIED, "on the ground"


def test_upload_download_as_floats_set_current_and_clear(rig: Rig) -> None:
    i, mav = 1, rig.client.mav
    ts = SYSIDS[i]
    lat, lon = HOMES[i][0] + 1e-4, HOMES[i][1] + 1e-4
    rig.client.send(rig.link, i, mav.mission_count_encode(ts, 1, 2))
    for seq, form in enumerate(("MISSION_REQUEST_INT", "MISSION_REQUEST")):  # answered in floats, asked in floats (PX4)
        (req,) = [m for m in rig.serve(0.2) if m.get_type().startswith("MISSION_REQUEST")]
        assert req.get_type() == form and req.seq == seq and req.target_system == GCS[0]
        frame, wp = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_CMD_NAV_WAYPOINT
        item = mav.mission_item_encode(ts, 1, seq, frame, wp, 0, 1, 0.0, 2.0, 0, NAN, lat, lon + seq * 1e-4, 10.0)
        rig.client.send(rig.link, i, item)  # MISSION_ITEM (degrees as floats), as older ground stations send
    (ack,) = [m for m in rig.serve(0.2) if m.get_type() == "MISSION_ACK"]
    assert ack.type == mavlink.MAV_MISSION_ACCEPTED and rig.fleet.missions.count[i] == 2
    rig.client.send(rig.link, i, mav.mission_request_list_encode(ts, 1))
    (count,) = rig.serve(0.2)
    assert count.get_type() == "MISSION_COUNT" and count.count == 2
    rig.client.send(rig.link, i, mav.mission_request_encode(ts, 1, 1))
    (back,) = rig.serve(0.2)
    assert back.get_type() == "MISSION_ITEM" and back.seq == 1
    assert back.x == pytest.approx(lat, abs=1e-5) and back.y == pytest.approx(lon + 1e-4, abs=1e-5)  # degrees in float32
    rig.client.send(rig.link, i, mav.mission_ack_encode(ts, 1, 0))
    rig.client.send(rig.link, i, mav.mission_set_current_encode(ts, 1, 1))
    (current,) = rig.serve(0.2)
    assert current.get_type() == "MISSION_CURRENT" and current.seq == 1 and current.total == 2
    assert current.mission_state == MissionState.NOT_STARTED
    rig.client.send(rig.link, i, mav.mission_clear_all_encode(ts, 1))
    (cleared,) = rig.serve(0.2)
    assert cleared.get_type() == "MISSION_ACK" and cleared.type == mavlink.MAV_MISSION_ACCEPTED
    streamed = [m for m, _ in rig.pump(20) if m.get_type() == "MISSION_CURRENT" and m.get_srcSystem() == ts]
    assert streamed and streamed[0].total == 65535 and streamed[0].mission_state == MissionState.NO_MISSION, "sent at once on the change"


def test_the_new_parameters_read_and_set_and_the_capabilities(rig: Rig) -> None:
    mav = rig.client.mav
    rig.client.send(rig.link, 0, mav.param_request_read_encode(1, 1, b"MPC_XY_CRUISE", -1))
    (value,) = rig.serve(0.2)
    assert value.param_id == "MPC_XY_CRUISE" and value.param_value == 5.0 and value.param_type == mavlink.MAV_PARAM_TYPE_REAL32
    rig.client.send(rig.link, 0, mav.param_set_encode(1, 1, b"RTL_RETURN_ALT", 25.0, mavlink.MAV_PARAM_TYPE_REAL32))
    (value,) = rig.serve(0.2)
    assert value.param_value == 25.0 and rig.fleet.settings["RTL_RETURN_ALT"] == 25.0
    rig.client.send(rig.link, 0, mav.param_set_encode(1, 1, b"MPC_JERK_AUTO", 0.0, mavlink.MAV_PARAM_TYPE_REAL32))
    (value,) = rig.serve(0.2)
    assert value.param_value == 1.0, "clamped into PX4's range (1..80 m/s^3): a zero jerk limit would stop the generator"
    _, replies = rig.command(0, mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    caps = replies[0].capabilities
    assert caps & mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT and caps & mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
    assert not caps & (mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY)


def test_return_mission_start_current_and_speed_commands(rig: Rig) -> None:
    rig.pump(300)
    f = rig.fleet
    accepted, denied = mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_DENIED
    assert rig.command(1, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH)[0].result == denied, "Return on the ground"
    assert rig.command(0, mavlink.MAV_CMD_MISSION_START, 0, 0)[0].result == denied, "no mission"
    f.load_mission(0, [NavItem(NavKind.WAYPOINT, (5.0, 0.0, 4.0)), NavItem(NavKind.WAYPOINT, (5.0, 5.0, 4.0))])
    assert rig.command(0, mavlink.MAV_CMD_MISSION_START, 1, 1)[0].result == accepted
    assert f.mode[0] == FlightMode.MISSION and f.missions.seq[0] == 1, "from item param1"
    assert rig.command(0, mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, 5)[0].result == denied, "not in the mission"
    assert rig.command(0, mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, 0)[0].result == accepted and f.missions.seq[0] == 0
    assert rig.command(0, mavlink.MAV_CMD_DO_CHANGE_SPEED, 7, 3.0, -1)[0].result == denied, "no such speed type"
    assert rig.command(0, mavlink.MAV_CMD_DO_CHANGE_SPEED, 1, 3.0, -1)[0].result == accepted and f.missions.speed_h_m_s[0] == 3.0
    ack, _ = rig.command(0, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH)
    assert ack.result == accepted and f.mode[0] == FlightMode.RTL
    assert any(m.get_type() == "HEARTBEAT" and m.custom_mode == FlightMode.RTL.custom_mode for m, _ in rig.pump(2)), "announced at once"


def test_manual_control_is_scaled_and_only_for_its_target(rig: Rig) -> None:
    f, mav = rig.fleet, rig.client.mav
    rig.silent_after(0, mav.manual_control_encode(SYSIDS[0], 1000, -500, 750, 32767, 0))
    np.testing.assert_allclose(f.manual[0], [1.0, -0.5, 0.75, 0.0])  # INT16_MAX: the axis is unused, centred
    assert f.manual_t_s[0] == pytest.approx(f.t_s)
    rig.silent_after(0, mav.manual_control_encode(SYSIDS[1], 1000, 1000, 1000, 1000, 0))
    np.testing.assert_allclose(f.manual[0], [1.0, -0.5, 0.75, 0.0], err_msg="MANUAL_CONTROL for another vehicle")
    rig.silent_after(0, mav.manual_control_encode(SYSIDS[0], 5000, -5000, -20, 0, 0))
    np.testing.assert_allclose(f.manual[0], [1.0, -1.0, 0.0, 0.0], err_msg="out of range: clipped")
