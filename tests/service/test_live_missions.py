"""The rest of a mission as a forecast's setpoints: the PX4-like reference, and the live cycle using it."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from service.bridge.bridge import Bridge
from service.bridge.commands import GCS_COMPID, GCS_SYSID
from service.bridge.config import BridgeSettings
from service.bridge.missions import MissionItem
from service.intent import IntentSource
from service.live.forecasts import forecast_input
from service.live.missions import MISSION_DEFAULTS, mission_params, mission_reference
from sim.frames import LocalFrame
from tests.service.bridge.test_bridge import ADDR, REF, FakeClock, homed

REL = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT


def item(seq: int, command: int = mavlink.MAV_CMD_NAV_WAYPOINT, param1: float = 0.0, param2: float = 0.0) -> MissionItem:
    return MissionItem(seq, REL, command, param1, param2, 0.0, math.nan, 0.0, 0.0, 0.0, True)


SQUARE = [item(0, mavlink.MAV_CMD_NAV_TAKEOFF), item(1), item(2), item(3, mavlink.MAV_CMD_NAV_LAND)]
SQUARE_ENU = np.array([[0.0, 0.0, 20.0], [100.0, 0.0, 20.0], [100.0, 100.0, 20.0], [0.0, 100.0, 0.0]])


def test_the_reference_flies_each_leg_within_the_limits_and_ends_landed() -> None:
    p = mission_params({})
    t, pos = mission_reference(np.zeros(3), 0.0, SQUARE, SQUARE_ENU, 0, p, 200.0)
    v = np.diff(pos, axis=0) / np.diff(t)[:, None]
    assert np.all(np.hypot(v[:, 0], v[:, 1]) <= p["MPC_XY_CRUISE"] + 1e-9)
    assert np.all(v[:, 2] <= p["MPC_TKO_SPEED"] + 1e-9) and np.all(v[:, 2] >= -p["MPC_Z_V_AUTO_DN"] - 1e-9)
    for corner in SQUARE_ENU[1:3]:  # flown through: the reference passes within a sample's travel of each corner
        assert np.min(np.linalg.norm(pos - corner, axis=1)) < p["MPC_XY_CRUISE"] * 0.5 + 1e-6
    np.testing.assert_allclose(pos[-1], SQUARE_ENU[-1], atol=1e-6)  # landed, and held
    takeoff_s = t[np.argmax(pos[:, 2] >= 20.0 - 1e-6)]
    assert takeoff_s == pytest.approx(20.0 / p["MPC_TKO_SPEED"] + p["MPC_TKO_SPEED"] / p["MPC_ACC_HOR"], abs=0.6)


def test_the_vehicles_own_speed_and_a_change_speed_item_are_flown() -> None:
    fast = mission_params({"MPC_XY_CRUISE": 10.0})
    t, pos = mission_reference(np.array([0.0, 0.0, 20.0]), 10.0, SQUARE[1:3], SQUARE_ENU[1:3], 0, fast, 60.0)
    first = t[np.argmax(np.linalg.norm(pos - SQUARE_ENU[1], axis=1) < 1e-6)]
    assert first == pytest.approx(10.0, abs=1.0)  # 100 m at 10 m/s from 10 m/s
    slow = [item(0, mavlink.MAV_CMD_DO_CHANGE_SPEED, 1.0, 2.0), *SQUARE[1:3]]
    t2, pos2 = mission_reference(np.array([0.0, 0.0, 20.0]), 0.0, slow, np.vstack([np.full(3, np.nan), SQUARE_ENU[1:3]]), 0, fast, 60.0)
    assert np.interp(30.0, t2, pos2[:, 0]) == pytest.approx(2.0 * 30.0 - 2.0**2 / (2 * MISSION_DEFAULTS["MPC_ACC_HOR"]), abs=0.5)


def with_mission(points: list[tuple[float, float, float]]) -> tuple[Bridge, Any]:
    """A bridge (fake clock at 1000 s) with one homed vehicle whose mission (waypoints at these ENU
    points, relative altitudes) it has downloaded; the bridge and the test vehicle."""
    bridge = Bridge(BridgeSettings(reference=REF), clock=FakeClock(1000.0))
    v = homed(bridge)  # home = the reference, local (0, 0, 0)
    gcs = (GCS_SYSID, GCS_COMPID)
    frame = LocalFrame(*REF)
    mission = [v.pack(v.mav.mission_count_encode(*gcs, len(points), 0))]
    for seq, enu in enumerate(points):
        lat, lon, _alt = frame.to_geodetic(np.array(enu))
        x, y = round(float(lat) * 1e7), round(float(lon) * 1e7)
        mission.append(v.pack(v.mav.mission_item_int_encode(*gcs, seq, REL, mavlink.MAV_CMD_NAV_WAYPOINT, 0, 1, 0.0, 0.0, 0.0, math.nan, x, y, enu[2], 0)))
    bridge.ingest(mission, [ADDR] * len(mission), now_s=999.0)  # as answers to the bridge's requests
    return bridge, v


def test_a_live_vehicle_in_its_mission_is_forecast_along_the_rest_of_it() -> None:
    bridge, v = with_mission([(100.0, 0.0, 20.0), (100.0, 100.0, 20.0)])
    for k in range(21):  # heading east at 5 m/s, 20 m up, in Mission mode (the test vehicle's heartbeat)
        bridge.ingest([v.heartbeat(), v.local(1000 + 100 * k, (0.0, 0.5 * k, -20.0), (0.0, 5.0, 0.0))], [ADDR] * 2, now_s=1000.0 + 0.1 * k)
    bridge.ingest([v.pack(v.mav.mission_current_encode(0, 2))], [ADDR], now_s=1002.0)
    info = bridge.vehicles()[0]
    assert info.mode == "MISSION" and bridge.mission(info.uid).current_seq == 0
    inp = forecast_input(bridge, info, None, 60.0, 1.0, 0.1)
    assert inp.intent is IntentSource.MISSION and inp.plan_t_s is not None and inp.plan_m is not None
    at = {s: inp.plan_m[int(np.argmin(np.abs(inp.plan_t_s - (1002.0 + s))))] for s in (10.0, 30.0)}
    assert at[10.0][0] == pytest.approx(10.0 + 50.0, abs=2.0) and abs(at[10.0][1]) < 0.5  # still on the first leg
    assert at[30.0][0] == pytest.approx(100.0, abs=0.5) and 40.0 < at[30.0][1] < 70.0  # turned north at the corner


def test_a_speed_change_already_flown_past_still_sets_the_speed() -> None:
    items = [item(0, mavlink.MAV_CMD_DO_CHANGE_SPEED, 1.0, 9.0), item(1), item(2)]
    enu = np.vstack([np.full(3, np.nan), SQUARE_ENU[1:3]])
    t, pos = mission_reference(np.array([50.0, 0.0, 20.0]), 9.0, items, enu, 1, mission_params({}), 30.0)  # current: item 1
    v = np.hypot(*np.diff(pos[:, :2], axis=0).T) / np.diff(t)
    assert v.max() == pytest.approx(9.0, abs=1e-6)  # not MPC_XY_CRUISE's 5 m/s
