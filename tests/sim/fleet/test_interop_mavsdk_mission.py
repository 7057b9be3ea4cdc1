"""`trajcast fleet` flown by MAVSDK's mission and action plugins, as a MAVSDK user flies PX4 SITL.

One flight (``--speedup 4``, real sockets on 127.0.0.1, MAVSDK's native core): upload a mission of
three waypoints (a hold, a fly-through, a speed change), download it back and compare, arm, start
it, follow ``mission_progress`` to the end while recording the position, check that the vehicle
came within each waypoint's acceptance radius and holds after the last one, then
``action.goto_location`` to a point 25 m away and check it gets there.

The measured figures (mission time, closest approach to each waypoint, the goto's final error) are
printed (``pytest -s``) and attached to the test report as properties.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.mission import MissionAsync, MissionItem, MissionPlan
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync

from sim.frames import LocalFrame
from tests.sim.fleet.test_interop_mavsdk import Flight, discovered

SPEEDUP = 4.0  # no offboard here (MAVSDK's 20 Hz setpoints are what limits the speed-up elsewhere)
TEST_TIMEOUT_S = 150.0  # wall s, the whole flight
MISSION_TIMEOUT_S = 60.0  # wall s from start_mission to mission finished (~12 s at 4x on a quiet machine)
GOTO_TOLERANCE_M = 0.5
NAV_MC_ALT_RAD_M = 0.8  # PX4's altitude acceptance of a waypoint
# (east, north, up) m from home; speed (NaN: MPC_XY_CRUISE); fly through; acceptance radius m
WAYPOINTS = (
    ((25.0, 0.0, 8.0), math.nan, False, 1.0),
    ((25.0, 25.0, 12.0), 8.0, True, 3.0),
    ((0.0, 25.0, 10.0), math.nan, False, 1.5),
)
GOTO_ENU_M = (25.0, 25.0, 15.0)


@dataclass
class Track:
    """Where the vehicle was, sampled from MAVSDK's telemetry while the mission flew."""

    enu_m: list[tuple[float, float, float]] = field(default_factory=list)
    progress: list[tuple[int, int]] = field(default_factory=list)


async def record(telemetry: TelemetryAsync, mission: MissionAsync, frame: LocalFrame, track: Track, done: asyncio.Event) -> None:
    while not done.is_set():
        p = await telemetry.position()
        if math.isfinite(p.latitude_deg):
            track.enu_m.append(tuple(frame.to_enu_m(p.latitude_deg, p.longitude_deg, p.absolute_altitude_m).tolist()))
        prog = await mission.mission_progress()
        if not track.progress or track.progress[-1] != (prog.current, prog.total):
            track.progress.append((prog.current, prog.total))
        await asyncio.sleep(0.02)


def closest_m(track: Track, point: tuple[float, float, float], alt_radius_m: float) -> tuple[float, float]:
    """The closest the vehicle came to point horizontally while within alt_radius_m of its altitude
    (the acceptance cylinder's axis), and the altitude error there."""
    pts = np.array(track.enu_m)
    dz = np.abs(pts[:, 2] - point[2])
    d = np.where(dz <= alt_radius_m, np.hypot(pts[:, 0] - point[0], pts[:, 1] - point[1]), np.inf)
    k = int(np.argmin(d))
    return float(d[k]), float(dz[k])


async def fly(port: int, start_fleet: Callable[..., Any]) -> dict[str, float]:
    async with discovered(port, start_fleet, SPEEDUP) as (system, fleet):
        f = Flight(fleet)
        telemetry, action, mission = TelemetryAsync(system), ActionAsync(system), MissionAsync(system)
        home = await f.eventually(telemetry.home, lambda h: math.isfinite(h.latitude_deg) and h.latitude_deg != 0.0, 10.0, "home position")
        assert home is not None
        frame = LocalFrame(home.latitude_deg, home.longitude_deg, home.absolute_altitude_m)

        # --- upload, download, compare -----------------------------------------------------------------
        items = []
        for enu, speed, through, radius in WAYPOINTS:
            lat, lon, _ = frame.to_geodetic(np.array(enu))
            items.append(
                MissionItem(
                    latitude_deg=float(lat),
                    longitude_deg=float(lon),
                    relative_altitude_m=enu[2],
                    speed_m_s=speed,
                    is_fly_through=through,
                    acceptance_radius_m=radius,
                    camera_action=MissionItem.CameraAction.NONE,
                    vehicle_action=MissionItem.VehicleAction.NONE,
                )
            )
        await f.call("upload_mission", mission.upload_mission(MissionPlan(items)))
        plan = await f.call("download_mission", mission.download_mission())
        assert len(plan.mission_items) == len(items), f"downloaded {len(plan.mission_items)} items, uploaded {len(items)}"
        for k, (up, down) in enumerate(zip(items, plan.mission_items, strict=True)):
            assert abs(down.latitude_deg - up.latitude_deg) < 1.5e-7 and abs(down.longitude_deg - up.longitude_deg) < 1.5e-7, f"item {k} position"
            assert down.relative_altitude_m == pytest.approx(up.relative_altitude_m), f"item {k} altitude"
            assert down.is_fly_through == up.is_fly_through and down.acceptance_radius_m == pytest.approx(up.acceptance_radius_m), f"item {k}"
            assert (math.isnan(up.speed_m_s) and math.isnan(down.speed_m_s)) or down.speed_m_s == pytest.approx(up.speed_m_s), f"item {k} speed"

        # --- fly it -------------------------------------------------------------------------------------
        await f.call("arm", action.arm())
        track, done = Track(), asyncio.Event()
        recorder = asyncio.create_task(record(telemetry, mission, frame, track, done))
        t0 = time.monotonic()
        await f.call("start_mission", mission.start_mission())
        await f.eventually(telemetry.flight_mode, lambda m: m == FlightMode.MISSION, 5.0, "flight mode MISSION")
        await f.eventually(mission.is_mission_finished, bool, MISSION_TIMEOUT_S, "mission finished (MISSION_CURRENT mission_state COMPLETE)")
        mission_wall_s = time.monotonic() - t0
        await asyncio.sleep(1.0 / SPEEDUP)
        done.set()
        await recorder
        prog = await mission.mission_progress()
        assert (prog.current, prog.total) == (len(items), len(items)), f"mission_progress {prog.current}/{prog.total} at the end"
        seen = [c for c, _ in track.progress]
        assert seen == sorted(seen) and seen[-1] == len(items), f"mission_progress went {track.progress}"
        figures = {"mission_wall_s": mission_wall_s, "mission_fleet_s": mission_wall_s * SPEEDUP}
        for k, (enu, _, _, radius) in enumerate(WAYPOINTS):
            h, v = closest_m(track, enu, NAV_MC_ALT_RAD_M)
            figures[f"wp{k}_closest_h_m"], figures[f"wp{k}_closest_v_m"] = h, v
            assert h <= radius, f"waypoint {k} {enu}: at its altitude (+-{NAV_MC_ALT_RAD_M} m) the vehicle came no closer than {h:.2f} m (radius {radius} m)"
        assert await telemetry.flight_mode() == FlightMode.MISSION and await telemetry.in_air(), "the vehicle holds after the last waypoint"
        last = np.array(track.enu_m[-1])
        assert np.linalg.norm(last - WAYPOINTS[-1][0]) < 1.0, f"holding at {last}, not at the last waypoint {WAYPOINTS[-1][0]}"

        # --- goto -----------------------------------------------------------------------------------------
        lat, lon, alt = frame.to_geodetic(np.array(GOTO_ENU_M))
        t1 = time.monotonic()
        await f.call("goto_location", action.goto_location(float(lat), float(lon), float(alt), math.nan))

        async def error_m() -> float:
            p = await telemetry.position()
            return float(np.linalg.norm(frame.to_enu_m(p.latitude_deg, p.longitude_deg, p.absolute_altitude_m) - GOTO_ENU_M))

        await f.eventually(error_m, lambda e: e < GOTO_TOLERANCE_M, 40.0, f"within {GOTO_TOLERANCE_M} m of the goto target {GOTO_ENU_M}")
        figures["goto_wall_s"] = time.monotonic() - t1
        await asyncio.sleep(1.0 / SPEEDUP)
        figures["goto_error_m"] = await error_m()
        assert figures["goto_error_m"] < GOTO_TOLERANCE_M
        assert await telemetry.flight_mode() == FlightMode.HOLD, "goto_location flies in Hold (PX4)"
        f.log("figures: " + ", ".join(f"{k} {v:.2f}" for k, v in figures.items()))
        assert not f.problems, "\n".join(f.problems)
        return figures


def test_mavsdk_flies_a_mission_and_a_goto(start_fleet: Callable[..., Any], udp_port: int, record_property: Callable[[str, object], None]) -> None:
    figures = asyncio.run(asyncio.wait_for(fly(udp_port, start_fleet), TEST_TIMEOUT_S))
    for name, value in figures.items():
        record_property(name, round(value, 3))
