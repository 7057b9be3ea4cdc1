"""`trajcast fleet` flown by MAVSDK (the native binding, ``mavsdk`` >= 4: ctypes over MAVSDK's C++ core).

One flight, as a MAVSDK user flies PX4 SITL: connect on ``udpin://0.0.0.0:PORT``, wait for the
autopilot, read telemetry on the ground, arm, take off (PX4's default 2.5 m), fly an offboard
position setpoint, stop offboard (Hold), land, and see the vehicle disarm by itself.

Steps that the rest of the flight depends on fail at once. Checks that it does not depend on (PX4's
Hold after takeoff, health flags, yaw) are collected, and reported together at the end.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import socket
import time
import warnings
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any, TypeVar

import pytest
from mavsdk import Autopilot, MavsdkError, Vehicle
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync, PositionNedYaw
from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, TelemetryAsync

T = TypeVar("T")

SPEEDUP = 2.0  # fleet time per wall time: PX4's takeoff, landing and auto-disarm take half as long
CONNECT_TIMEOUT_S = 60.0  # wall s, including the fleet's start-up
TAKEOFF_ALT_M = 2.5  # PX4 MIS_TAKEOFF_ALT default: MAVSDK's takeoff sends no altitude (all NaN)
SETPOINT_TOLERANCE_M = 0.5
FLIGHT_TIMEOUT_S = 120.0


class Flight:
    """Polling helpers bound to one fleet: every wait has a timeout and notices a dead fleet."""

    def __init__(self, fleet: Any) -> None:
        self.fleet = fleet
        self.problems: list[str] = []
        self.t0 = time.monotonic()

    def log(self, text: str) -> None:
        print(f"[{time.monotonic() - self.t0:6.2f} s] {text}")

    async def eventually(self, get: Callable[[], Awaitable[T]], ok: Callable[[T], bool], timeout_s: float, what: str, soft: bool = False) -> T | None:
        """Poll ``get()`` every 0.1 s until ``ok`` holds; fail (or, if ``soft``, note a problem)
        after ``timeout_s`` wall seconds, quoting the last value."""
        deadline = time.monotonic() + timeout_s
        value: T | None = None
        while True:
            value = await get()
            if ok(value):
                self.log(f"ok: {what}")
                return value
            self.fleet.check_alive()
            if time.monotonic() > deadline:
                message = f"timed out after {timeout_s:g} s: {what}; last value: {describe(value)}"
                if soft:
                    self.problems.append(message)
                    self.log(f"PROBLEM: {message}")
                    return None
                pytest.fail(f"{message}\n{self.fleet.output()}")
            await asyncio.sleep(0.1)

    async def call(self, what: str, coro: Awaitable[T], timeout_s: float = 10.0) -> T:
        """Await a MAVSDK call that may raise (ActionError, OffboardError) and fail with its result."""
        try:
            result = await asyncio.wait_for(coro, timeout_s)
        except MavsdkError as exc:
            pytest.fail(f"{what} failed: {exc!r} (result {getattr(exc, 'result', '?')})\n{self.fleet.output()}")
        except TimeoutError:
            pytest.fail(f"{what} did not return within {timeout_s:g} s\n{self.fleet.output()}")
        self.log(f"{what}: {describe(result)}")
        return result

    def check(self, condition: bool, message: str) -> None:
        if not condition:
            self.problems.append(message)
            self.log(f"PROBLEM: {message}")


def describe(value: Any) -> str:
    if hasattr(value, "__dict__") and not isinstance(value, type):
        return f"{type(value).__name__}({', '.join(f'{k}={describe(v)}' for k, v in vars(value).items())})"
    return repr(value)


def distance_m(pv: Any, north: float, east: float, down: float) -> float:
    p = pv.position
    return math.sqrt((p.north_m - north) ** 2 + (p.east_m - east) ** 2 + (p.down_m - down) ** 2)


@contextlib.asynccontextmanager
async def discovered(port: int, start_fleet: Callable[..., Any], speedup: float) -> AsyncIterator[tuple[Any, Any]]:
    """MAVSDK listening on ``udpin://0.0.0.0:port`` before a one-vehicle fleet starts at ``speedup``;
    (the system it discovers, the fleet). Fails if none is found within CONNECT_TIMEOUT_S."""
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as drone:
        await drone.add_any_connection(f"udpin://0.0.0.0:{port}")  # listening before the fleet starts
        fleet = start_fleet(port, vehicles=1, speedup=speedup)
        system = await drone.first_autopilot(timeout_s=CONNECT_TIMEOUT_S)
        if system is None:
            fleet.check_alive()
            pytest.fail(f"MAVSDK found no autopilot within {CONNECT_TIMEOUT_S:g} s\n{fleet.output()}")
        yield system, fleet


async def fly(port: int, start_fleet: Callable[..., Any]) -> list[str]:
    async with discovered(port, start_fleet, SPEEDUP) as (system, fleet):
        f = Flight(fleet)
        f.log("autopilot discovered")
        assert await system.is_connected()
        assert await system.get_system_id() == 1
        assert await system.has_autopilot()
        assert await system.autopilot_type() == Autopilot.PX4, f"autopilot type {await system.autopilot_type()!r} (HEARTBEAT.autopilot must be 12)"
        assert await system.vehicle_type() == Vehicle.MULTICOPTER, f"vehicle type {await system.vehicle_type()!r} (HEARTBEAT.type 2 = quadrotor)"
        assert 1 in await system.component_ids()

        telemetry, action, offboard = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)

        # --- on the ground ----------------------------------------------------------------------
        home = await f.eventually(
            telemetry.home, lambda h: math.isfinite(h.latitude_deg) and (h.latitude_deg, h.longitude_deg) != (0.0, 0.0), 10.0, "home position"
        )
        pos = await f.eventually(
            telemetry.position,
            lambda p: math.isfinite(p.latitude_deg) and (p.latitude_deg, p.longitude_deg) != (0.0, 0.0),
            10.0,
            "global position (GLOBAL_POSITION_INT)",
        )
        assert home is not None and pos is not None
        assert abs(pos.latitude_deg - home.latitude_deg) < 1e-4 and abs(pos.longitude_deg - home.longitude_deg) < 1e-4, (
            f"on the ground at {pos.latitude_deg:.7f}/{pos.longitude_deg:.7f}, more than ~10 m from home {home.latitude_deg:.7f}/{home.longitude_deg:.7f}"
        )
        assert abs(pos.relative_altitude_m) < 0.3, f"relative altitude {pos.relative_altitude_m:.2f} m on the ground"
        pv = await f.eventually(
            telemetry.position_velocity_ned, lambda pv: all(map(math.isfinite, (pv.position.north_m, pv.position.down_m))), 5.0, "NED position"
        )
        assert pv is not None
        assert abs(pv.position.down_m) < 0.3 and math.hypot(pv.position.north_m, pv.position.east_m) < 1.0, (
            f"NED position on the ground {describe(pv.position)}"
        )
        speed = math.sqrt(pv.velocity.north_m_s**2 + pv.velocity.east_m_s**2 + pv.velocity.down_m_s**2)
        assert speed < 0.3, f"moving on the ground: {describe(pv.velocity)}"
        assert not await telemetry.armed()
        await f.eventually(telemetry.landed_state, lambda s: s == LandedState.ON_GROUND, 5.0, "landed state ON_GROUND before takeoff")
        assert not await telemetry.in_air()
        await f.eventually(telemetry.flight_mode, lambda m: m == FlightMode.HOLD, 3.0, "flight mode HOLD on the ground (PX4's idle mode)", soft=True)
        health = await f.eventually(
            telemetry.health,
            lambda h: h.is_armable and h.is_global_position_ok and h.is_home_position_ok,
            5.0,
            "health: armable, global & home position ok",
            soft=True,
        )
        if health is not None:
            f.check(health.is_local_position_ok, f"health.is_local_position_ok false: {describe(health)}")
            cal = (health.is_gyrometer_calibration_ok, health.is_accelerometer_calibration_ok, health.is_magnetometer_calibration_ok)
            f.check(all(cal), f"sensor calibration flags not all ok: {describe(health)}")

        # --- arm, take off ----------------------------------------------------------------------
        await f.call("arm", action.arm())
        await f.eventually(telemetry.armed, bool, 5.0, "armed")
        await f.call("takeoff", action.takeoff())
        await f.eventually(telemetry.in_air, bool, 10.0, "in air after takeoff")
        await f.eventually(telemetry.position, lambda p: p.relative_altitude_m > TAKEOFF_ALT_M - 0.3, 20.0, f"relative altitude near {TAKEOFF_ALT_M} m")
        await f.eventually(telemetry.flight_mode, lambda m: m == FlightMode.HOLD, 10.0, "flight mode HOLD once the takeoff is done (PX4)", soft=True)
        await asyncio.sleep(1.0 / SPEEDUP)
        pos = await telemetry.position()
        assert 2.0 <= pos.relative_altitude_m <= 3.0, (
            f"relative altitude {pos.relative_altitude_m:.2f} m after takeoff; PX4's default takeoff altitude is {TAKEOFF_ALT_M} m"
        )
        f.check(await telemetry.landed_state() == LandedState.IN_AIR, f"landed state {await telemetry.landed_state()!r} after takeoff, expected IN_AIR")

        # --- offboard ---------------------------------------------------------------------------
        pv = await telemetry.position_velocity_ned()
        target = (pv.position.north_m + 3.0, pv.position.east_m + 2.0, pv.position.down_m - 1.0)
        await f.call("set_position_ned", offboard.set_position_ned(PositionNedYaw(*target, 90.0)))
        await f.call("offboard start", offboard.start())  # right away: MAVSDK drops setpoints after 3 s without OFFBOARD
        await f.eventually(telemetry.flight_mode, lambda m: m == FlightMode.OFFBOARD, 5.0, "flight mode OFFBOARD")
        await f.eventually(
            telemetry.position_velocity_ned, lambda pv: distance_m(pv, *target) < SETPOINT_TOLERANCE_M, 20.0, f"within {SETPOINT_TOLERANCE_M} m of {target}"
        )
        await asyncio.sleep(1.0 / SPEEDUP)
        pv = await telemetry.position_velocity_ned()
        assert distance_m(pv, *target) < SETPOINT_TOLERANCE_M, f"left the setpoint {target}: {describe(pv.position)}"
        assert await offboard.is_active(), "MAVSDK stopped sending setpoints (its watchdog saw no OFFBOARD in HEARTBEAT for 3 s)"
        assert await telemetry.flight_mode() == FlightMode.OFFBOARD
        yaw = (await telemetry.attitude_euler()).yaw_deg
        f.check(abs((yaw - 90.0 + 180.0) % 360.0 - 180.0) < 10.0, f"yaw {yaw:.1f} deg at the setpoint, asked for 90")

        # --- stop offboard, land ----------------------------------------------------------------
        await f.call("offboard stop", offboard.stop())
        await f.eventually(telemetry.flight_mode, lambda m: m == FlightMode.HOLD, 5.0, "flight mode HOLD after Offboard.stop()", soft=True)
        await f.call("land", action.land())
        await f.eventually(telemetry.flight_mode, lambda m: m == FlightMode.LAND, 5.0, "flight mode LAND", soft=True)
        await f.eventually(telemetry.in_air, lambda a: not a, 40.0, "on the ground after land (in_air false)")
        await f.eventually(telemetry.landed_state, lambda s: s == LandedState.ON_GROUND, 5.0, "landed state ON_GROUND after landing")
        pos = await telemetry.position()
        f.check(abs(pos.relative_altitude_m) < 0.3, f"relative altitude {pos.relative_altitude_m:.2f} m after landing")
        await f.eventually(telemetry.armed, lambda a: not a, 15.0, "disarmed by itself after landing (PX4 COM_DISARM_LAND 2 s)")
        assert await system.is_connected()
        f.log("flight done")
        return f.problems


MAVSDK_DEFAULT_PORT = 14540  # MAVSDK's default connection, udpin://0.0.0.0:14540


@pytest.fixture
def mavsdk_port(udp_port: int) -> int:
    """The issue's contract is ``--target udp:127.0.0.1:14540`` against MAVSDK's default connection:
    fly on 14540 itself when nothing holds it (a clean CI machine), else on a free port."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        try:
            sock.bind(("0.0.0.0", MAVSDK_DEFAULT_PORT))
        except OSError:
            warnings.warn(f"port {MAVSDK_DEFAULT_PORT} is in use (a SITL?): MAVSDK flies on {udp_port} instead", stacklevel=1)
            return udp_port
    return MAVSDK_DEFAULT_PORT


def test_mavsdk_flies_a_fleet_vehicle(start_fleet: Callable[..., Any], mavsdk_port: int) -> None:
    problems = asyncio.run(asyncio.wait_for(fly(mavsdk_port, start_fleet), FLIGHT_TIMEOUT_S))
    assert not problems, "the flight worked, but:\n" + "\n".join(problems)


SLOW_MOTION = 0.25
MAVSDK_HEARTBEAT_TIMEOUT_S = 3.0  # mavsdk_impl.hpp DEFAULT_HEARTBEAT_TIMEOUT_S, in wall-clock time


async def watch_connection(port: int, start_fleet: Callable[..., Any], speedup: float, seconds: float) -> list[bool]:
    async with discovered(port, start_fleet, speedup) as (system, fleet):
        states = []
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            states.append(await system.is_connected())
            await asyncio.sleep(0.2)
        fleet.check_alive()
        return states


def test_mavsdk_stays_connected_in_slow_motion(start_fleet: Callable[..., Any], udp_port: int) -> None:
    """MAVSDK drops a system whose HEARTBEATs are more than 3 s apart in wall-clock time, whatever
    the simulation's speed: at --speedup 0.25 the vehicle must still send one at least every ~1 s of
    wall time."""
    states = asyncio.run(asyncio.wait_for(watch_connection(udp_port, start_fleet, SLOW_MOTION, 10.0), 90.0))
    lost = states.count(False)
    assert lost == 0, (
        f"at --speedup {SLOW_MOTION:g} MAVSDK saw the vehicle disconnected in {lost} of {len(states)} samples over 10 s: "
        f"heartbeats are sent every 1 s of fleet time = {1 / SLOW_MOTION:g} s of wall time, over MAVSDK's {MAVSDK_HEARTBEAT_TIMEOUT_S:g} s timeout"
    )
