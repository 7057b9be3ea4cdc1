"""The MAVLink bridge: tracks equal the simulated truth, frames, liveness, clock alignment, junk,
recording, and the errors it raises.

Most tests feed :meth:`Bridge.ingest` with frames encoded by pymavlink (no sockets, a fake clock);
the end-to-end ones run an in-process simulated fleet (``sim.fleet.stack`` + ``sim.fleet.link``) that
sends real UDP datagrams to a started bridge on loopback.
"""

from __future__ import annotations

import math
import re
import socket
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numba
import numpy as np
import pytest
from numpy.typing import NDArray
from pymavlink.dialects.v10 import common as mavlink1
from pymavlink.dialects.v20 import common as mavlink

from service.bridge.bridge import Bridge
from service.bridge.components import ComponentKind, kind_of, vehicle_mask
from service.bridge.config import BridgeSettings, TypeRule, VehicleTypeMap, mode_name, parse_listen, parse_type_rule
from service.bridge.flightdb import list_flights, load_flight
from service.bridge.view import LinkState, VehicleInfo
from sim.fleet.link import FleetLink
from sim.fleet.px4 import FlightMode, LandedState
from sim.fleet.scenario import home_offsets_enu_m, load_scenario
from sim.fleet.stack import Fleet
from sim.fleet.telemetry import STREAMS, Stream
from sim.frames import LocalFrame, enu_to_ned, ned_to_enu, yaw_ned_to_enu_rad
from trajcast.errors import BridgeError, UnknownVehicleError, VehicleDataError

REF = (47.397742, 8.545594, 488.0)  # PX4 SITL's home; the converging scenario's reference
MISSION_CUSTOM = FlightMode.MISSION.custom_mode
ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED | mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
DISARMED = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
ADDR = ("10.0.0.1", 14550)
WAIT_S = 10.0  # every wait on another thread gives up after this


# --- helpers -------------------------------------------------------------------------------------
class FakeClock:
    """A service clock the test sets by hand."""

    def __init__(self, t_s: float = 1000.0) -> None:
        self.t_s = t_s

    def __call__(self) -> float:
        return self.t_s


class Vehicle:
    """One simulated MAVLink system: packs frames with its own sequence numbers."""

    def __init__(self, sysid: int, compid: int = 1) -> None:
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)

    def pack(self, msg: mavlink.MAVLink_message) -> bytes:
        return bytes(msg.pack(self.mav))

    def heartbeat(self, base_mode: int = ARMED, custom_mode: int = MISSION_CUSTOM) -> bytes:
        return self.pack(self.mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base_mode, custom_mode, mavlink.MAV_STATE_ACTIVE, 3))

    def local(self, t_ms: int, ned: tuple[float, float, float], vel_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> bytes:
        return self.pack(self.mav.local_position_ned_encode(t_ms, *ned, *vel_ned))

    def global_int(
        self, t_ms: int, lat_e7: int, lon_e7: int, alt_mm: int, rel_alt_mm: int = 0, vel_cm_s: tuple[int, int, int] = (0, 0, 0), fix_type: int | None = 3
    ) -> bytes:
        """GLOBAL_POSITION_INT, after a GPS_RAW_INT with ``fix_type`` in the same datagram (None: without)."""
        frame = self.pack(self.mav.global_position_int_encode(t_ms, lat_e7, lon_e7, alt_mm, rel_alt_mm, *vel_cm_s, 0))
        return frame if fix_type is None else self.gps(t_ms, fix_type, lat_e7, lon_e7, alt_mm) + frame

    def gps(self, t_ms: int, fix_type: int, lat_e7: int = 0, lon_e7: int = 0, alt_mm: int = 0) -> bytes:
        return self.pack(self.mav.gps_raw_int_encode(t_ms * 1000, fix_type, lat_e7, lon_e7, alt_mm, 100, 100, 0, 0, 10))

    def origin(self, lat_e7: int, lon_e7: int, alt_mm: int) -> bytes:
        return self.pack(self.mav.gps_global_origin_encode(lat_e7, lon_e7, alt_mm))

    def home(self, lat_e7: int, lon_e7: int, alt_mm: int, local_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> bytes:
        return self.pack(self.mav.home_position_encode(lat_e7, lon_e7, alt_mm, *local_ned, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0))

    def setpoint(
        self, t_ms: int, ned: tuple[float, float, float], vel_ned: tuple[float, float, float] = (0.0, 0.0, 0.0), yaw: float = 0.0, mask: int = 0
    ) -> bytes:
        return self.pack(self.mav.position_target_local_ned_encode(t_ms, mavlink.MAV_FRAME_LOCAL_NED, mask, *ned, *vel_ned, 0.0, 0.0, 0.0, yaw, 0.0))

    def wind(self, t_us: int, ned: tuple[float, float, float]) -> bytes:
        return self.pack(self.mav.wind_cov_encode(t_us, *ned, 0.0, 0.0, 500.0, 0.0, 0.0))

    def landed(self, state: LandedState) -> bytes:
        return self.pack(self.mav.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_MC, int(state)))


def e7(deg: float | NDArray[np.float64]) -> int:
    """Degrees -> MAVLink's 1e-7 degree integers."""
    return round(float(deg) * 1e7)


def geodetic_e7(frame: LocalFrame, enu: tuple[float, float, float]) -> tuple[int, int, int]:
    """A point of the frame as MAVLink sends it: (lat e7, lon e7, alt mm)."""
    lat, lon, alt = frame.to_geodetic(np.array(enu, dtype=float))
    return e7(lat), e7(lon), round(float(alt) * 1000.0)


def enu_of_e7(frame: LocalFrame, lat_e7: int, lon_e7: int, alt_mm: int) -> NDArray[np.float64]:
    """Where the quantised point lies in the frame (what the bridge must compute from it)."""
    return frame.to_enu_m(lat_e7 * 1e-7, lon_e7 * 1e-7, alt_mm * 1e-3)


def homed(bridge: Bridge, sysid: int = 1, address: tuple[str, int] = ADDR) -> Vehicle:
    """A vehicle whose HOME_POSITION is the reference with local (0, 0, 0): its LOCAL_POSITION_NED
    maps to ENU in the shared frame with no offset (to about a millimetre)."""
    v = Vehicle(sysid)
    bridge.ingest([v.home(e7(REF[0]), e7(REF[1]), round(REF[2] * 1000.0))], [address], now_s=900.0)
    return v


def only(bridge: Bridge) -> VehicleInfo:
    infos = bridge.vehicles()
    assert len(infos) == 1, infos
    return infos[0]


def wait_until(predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(0.0005)


def f32(x: float) -> float:
    return float(np.float32(x))


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock(1000.0)


@pytest.fixture
def bridge(clock: FakeClock) -> Bridge:
    """A bridge that is never started (ingest only), on the fake clock, reference = REF."""
    return Bridge(BridgeSettings(reference=REF), clock=clock)


# --- end to end: a simulated fleet over UDP ------------------------------------------------------------
FLEET_S = 32.0  # fleet time flown; vehicle 1 flies east at 5 m/s from t = 25 s
K_LP = STREAMS.index(Stream.LOCAL_POSITION_NED)
K_SP = STREAMS.index(Stream.POSITION_TARGET_LOCAL_NED)
K_WIND = STREAMS.index(Stream.WIND_COV)


@dataclass
class FleetRun:
    bridge: Bridge
    fleet: Fleet
    link: FleetLink
    offsets: NDArray[np.float64]  # (B, 3) homes in the bridge's frame (filled in after the flight)
    homes_e7: list[tuple[int, int, int]]
    reference: tuple[float, float, float]
    # per vehicle, what each message sent last carried (and every LOCAL_POSITION_NED: t_boot_s, pos, vel)
    lp: list[list[tuple[float, NDArray[np.float64], NDArray[np.float64]]]] = field(default_factory=list)
    sp: list[NDArray[np.float64]] = field(default_factory=list)
    wind: list[list[tuple[float, NDArray[np.float64]]]] = field(default_factory=list)


@pytest.fixture(scope="module")
def converging() -> Iterator[FleetRun]:
    """The converging scenario flown for FLEET_S of fleet time, every period's datagrams waited
    for. The bridge's clock is the fleet's clock, so that service time = fleet time (+ < 1 ms:
    time_boot_ms truncates) although the fleet runs several times faster than real time."""
    scenario = load_scenario("converging", None, "paper-quadrotor")
    fleet = Fleet(scenario.vehicles, scenario.wind)
    bridge = Bridge(BridgeSettings(listen=[("127.0.0.1", 0)]), clock=lambda: fleet.t_s)
    bridge.start()
    link = FleetLink(fleet, [bridge.listen_addresses[0]] * fleet.n, bind_host="127.0.0.1")
    homes = [(e7(v.home_lat_deg), e7(v.home_lon_deg), round(v.home_alt_m * 1000.0)) for v in scenario.vehicles]
    run = FleetRun(bridge, fleet, link, np.zeros((fleet.n, 3)), homes, scenario.reference)
    run.lp = [[] for _ in range(fleet.n)]
    run.sp = [np.full(11, np.nan) for _ in range(fleet.n)]
    run.wind = [[] for _ in range(fleet.n)]
    # As sim.fleet.link.run does: numba's worker threads only spin on a 2-vehicle step (here
    # they made the fleet 10x slower next to the bridge's threads). Thread-local, restored after.
    numba_threads = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        while fleet.t_s < FLEET_S - 1e-9:
            fleet.step()
            due = link.next_s <= fleet.t_s + 1e-9  # what send_due is about to send
            t_boot = [link.time_boot_ms(i) * 1e-3 for i in range(fleet.n)]
            for i in range(fleet.n):
                if due[i, K_LP]:
                    run.lp[i].append((t_boot[i], fleet.pos_m[i].copy(), fleet.vel_m_s[i].copy()))
                if due[i, K_SP]:
                    run.sp[i] = fleet.ref[i].copy()
                if due[i, K_WIND]:
                    run.wind[i].append((t_boot[i], fleet.wind_m_s[i].copy()))
            link.send_due()
            sent = link.stats.messages_sent
            wait_until(lambda sent=sent: bridge.decoder_counters()["frames_ok"] >= sent, WAIT_S, f"the bridge to decode {sent} messages")
        # The bridge fixes its frame at the lowest sysid whose HOME_POSITION it holds when the
        # frame is first needed; under load that may be vehicle 2's (sockets race). Measure the
        # truth in whichever frame it chose: the scenario's homes, exact, in that frame.
        bridge.vehicles()
        frame = bridge.frame
        assert frame is not None
        run.offsets = np.array([frame.to_enu_m(v.home_lat_deg, v.home_lon_deg, v.home_alt_m) for v in scenario.vehicles])
        yield run
    finally:
        numba.set_num_threads(numba_threads)
        bridge.stop()
        link.close()


def test_fleet_scenario_frame_is_a_vehicle_home(converging: FleetRun) -> None:
    """No reference configured: the bridge's frame is a vehicle's home as HOME_POSITION carried it
    (quantised); the vehicles' homes keep their separation in it, as in the scenario's frame."""
    r = converging
    frame = r.bridge.frame
    assert frame is not None
    got = (frame.lat_deg, frame.lon_deg, frame.alt_m)
    homes = [(lat_e7 * 1e-7, lon_e7 * 1e-7, alt_mm * 1e-3) for lat_e7, lon_e7, alt_mm in r.homes_e7]
    assert any(got == pytest.approx(h, abs=1e-12) for h in homes), (got, homes)
    # vehicle 1's home is the scenario's reference
    np.testing.assert_allclose(home_offsets_enu_m(load_scenario("converging", None, "paper-quadrotor"))[0], 0.0, atol=1e-6)
    assert homes[0] == pytest.approx(r.reference, abs=1e-7)
    k = next(i for i, h in enumerate(homes) if got == pytest.approx(h, abs=1e-12))
    np.testing.assert_allclose(r.offsets[k], 0.0, atol=0.02)  # quantisation of the home: < 1 cm
    scen = home_offsets_enu_m(load_scenario("converging", None, "paper-quadrotor"))
    np.testing.assert_allclose(r.offsets[1] - r.offsets[0], scen[1] - scen[0], atol=0.05)


def test_fleet_bridge_received_everything(converging: FleetRun) -> None:
    r = converging
    c = r.bridge.decoder_counters()
    assert c["frames_ok"] == r.link.stats.messages_sent > 10_000
    assert r.bridge.counters.datagrams == c["datagrams"] == r.link.stats.datagrams_sent
    assert c["crc_errors"] == c["truncated"] == c["unknown_msgid"] == c["garbage_bytes"] == 0
    assert r.link.stats.send_errors == 0
    assert r.bridge.counters.sysid_conflicts == 0 and r.bridge.counters.vehicles_seen == 2


def test_fleet_bridge_state_equals_the_simulated_truth(converging: FleetRun) -> None:
    r = converging
    fleet = r.fleet
    assert np.all(fleet.mode == int(FlightMode.MISSION)) and np.all(fleet.armed)  # the truth is what we think it is
    infos = {v.sysid: v for v in r.bridge.vehicles()}
    frame = r.bridge.frame
    assert frame is not None
    assert sorted(infos) == [1, 2]
    for i in range(fleet.n):
        info = infos[fleet.vehicles[i].sysid]
        t_boot, pos, vel = r.lp[i][-1]  # the last LOCAL_POSITION_NED sent
        truth = pos + r.offsets[i]
        got = np.array(info.position_enu_m)
        where = f"vehicle {info.sysid}"
        assert np.linalg.norm(got - truth) < 0.01, (where, got, truth)
        # tighter: the home as HOME_POSITION quantises it (1e-7 deg, mm), plus float32 positions
        model = enu_of_e7(frame, *r.homes_e7[i]) + pos
        np.testing.assert_allclose(got, model, rtol=0, atol=2e-4, err_msg=where)
        np.testing.assert_allclose(info.velocity_enu_m_s, vel, rtol=0, atol=1e-5, err_msg=where)
        assert info.position_t_s == pytest.approx(t_boot, abs=2e-3)  # service clock = fleet clock
        assert info.position_t_s > fleet.t_s - 1.5 / 30.0  # the latest sample is at most one 30 Hz period old

        ref = r.sp[i]  # the last POSITION_TARGET_LOCAL_NED sent
        assert np.linalg.norm(np.array(info.setpoint_enu_m) - (ref[:3] + r.offsets[i])) < 0.01, where
        np.testing.assert_allclose(info.setpoint_velocity_enu_m_s, ref[3:6], rtol=0, atol=1e-5, err_msg=where)
        assert info.setpoint_yaw_rad is not None
        assert abs(math.remainder(info.setpoint_yaw_rad - ref[9], 2 * math.pi)) < 1e-6, where
        np.testing.assert_allclose(info.wind_enu_m_s, r.wind[i][-1][1], rtol=1e-6, atol=1e-6, err_msg=where)

        assert info.armed and info.mode == "MISSION" and info.landed_state is LandedState.IN_AIR
        assert info.link_state is LinkState.LIVE and info.last_heartbeat_age_s is not None and info.last_heartbeat_age_s <= 1.0 + 1e-6
        assert (info.mav_type, info.autopilot) == (mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4)
        assert (info.reboots, info.out_of_order, info.position_source, info.vehicle_type) == (0, 0, "local", "paper-quadrotor")
        assert info.address == f"127.0.0.1:{r.link.socks[i].getsockname()[1]}"
        assert info.uid == f"{info.sysid}:1@{info.address}"
    # the two vehicles, 400 m apart at the start, are now converging: 1 west, 2 far east
    assert infos[1].position_enu_m[0] < infos[2].position_enu_m[0] - 200.0


def test_fleet_history_is_a_uniform_grid_following_the_path(converging: FleetRun) -> None:
    r = converging
    infos = {v.sysid: v for v in r.bridge.vehicles()}
    for i, direction in ((0, 1.0), (1, -1.0)):
        info = infos[r.fleet.vehicles[i].sysid]
        h = r.bridge.history(info.uid, 5.0, 0.1)
        assert h.uid == info.uid and h.t_s.shape == (51,) and h.pos_enu_m.shape == (51, 3)
        np.testing.assert_allclose(np.diff(h.t_s), 0.1, rtol=0, atol=1e-9)
        assert h.t_s[-1] == info.position_t_s
        # against the truth, interpolated the same way (service time = boot time + < 1 ms)
        t_true = np.array([s[0] for s in r.lp[i]])
        p_true = np.array([s[1] for s in r.lp[i]]) + r.offsets[i]
        want = np.column_stack([np.interp(h.t_s, t_true, p_true[:, k]) for k in range(3)])
        np.testing.assert_allclose(h.pos_enu_m, want, rtol=0, atol=0.02)
        # the path: flying east (vehicle 1) or west (vehicle 2) at 5 m/s, level
        east = h.pos_enu_m[:, 0] * direction
        assert np.all(np.diff(east) > 0.3) and np.all(np.diff(east) < 0.7)
        assert (east[-1] - east[0]) / 5.0 == pytest.approx(5.0, abs=0.25)
        assert np.ptp(h.pos_enu_m[:, 1]) < 0.5 and np.ptp(h.pos_enu_m[:, 2]) < 0.5
        # the setpoint in force: on the straight line, 5 m/s, at the scenario's altitude
        sp_east = h.setpoint_enu_m[:, 0] * direction
        assert np.all(np.diff(sp_east) >= -1e-9)
        assert (sp_east[-1] - sp_east[0]) / 5.0 == pytest.approx(5.0, abs=0.12)
        # 30 m + 5 m per vehicle in the scenario's frame; in the bridge's, shifted by the home's offset
        z_local = 30.0 + 5.0 * i - home_offsets_enu_m(load_scenario("converging", None, "paper-quadrotor"))[i, 2]
        np.testing.assert_allclose(h.setpoint_enu_m[:, 2], z_local + r.offsets[i, 2], atol=2e-3)
        np.testing.assert_allclose(h.setpoint_vel_enu_m_s, np.tile([5.0 * direction, 0.0, 0.0], (51, 1)), atol=1e-5)
        assert h.wind_known
        w_t = np.array([s[0] for s in r.wind[i]])
        w = np.array([s[1] for s in r.wind[i]])
        want_w = np.column_stack([np.interp(h.t_s, w_t, w[:, k]) for k in range(3)])
        np.testing.assert_allclose(h.wind_enu_m_s, want_w, rtol=0, atol=0.05)


# --- placing vehicles in the shared frame ---------------------------------------------------------------
def test_global_position_only_vehicle_uses_lat_lon_alt(bridge: Bridge) -> None:
    frame = LocalFrame(*REF)
    v = Vehicle(5)
    point = geodetic_e7(frame, (120.0, -35.0, 20.0))
    bridge.ingest([v.heartbeat(), v.global_int(4000, *point, rel_alt_mm=20_000, vel_cm_s=(150, -250, -50))], [ADDR, ADDR], now_s=1000.0)
    info = only(bridge)
    assert info.position_source == "global"
    np.testing.assert_allclose(info.position_enu_m, enu_of_e7(frame, *point), rtol=0, atol=1e-9)
    np.testing.assert_allclose(info.position_enu_m, [120.0, -35.0, 20.0], rtol=0, atol=0.012)  # 1e-7 deg quantisation
    np.testing.assert_allclose(info.velocity_enu_m_s, [-2.5, 1.5, 0.5], atol=1e-12)  # NED cm/s -> ENU m/s
    assert info.position_t_s == 1000.0
    assert info.setpoint_enu_m is None and info.wind_enu_m_s is None
    # a second fix moves it; the history interpolates between them
    point2 = geodetic_e7(frame, (130.0, -35.0, 20.0))
    bridge.ingest([v.global_int(5000, *point2)], [ADDR], now_s=1001.0)
    h = bridge.history(info.uid, 1.0, 0.5)
    np.testing.assert_allclose(h.t_s, [1000.0, 1000.5, 1001.0])
    np.testing.assert_allclose(h.pos_enu_m[:, 0], [120.0, 125.0, 130.0], atol=0.012)
    assert not h.wind_known and np.all(h.wind_enu_m_s == 0.0) and np.all(np.isnan(h.setpoint_enu_m))


def test_without_a_reference_the_first_global_fix_is_the_origin(clock: FakeClock) -> None:
    bridge = Bridge(BridgeSettings(), clock=clock)
    assert bridge.frame is None
    a, b = Vehicle(1), Vehicle(2)
    lat, lon, alt = e7(46.5), e7(6.6), 372_000
    bridge.ingest([a.global_int(1000, lat, lon, alt)], [("10.0.0.1", 1)], now_s=1000.0)
    np.testing.assert_allclose(only(bridge).position_enu_m, [0.0, 0.0, 0.0], atol=1e-9)
    assert bridge.frame is not None and (bridge.frame.lat_deg, bridge.frame.lon_deg, bridge.frame.alt_m) == pytest.approx((46.5, 6.6, 372.0), abs=1e-12)
    north = geodetic_e7(LocalFrame(46.5, 6.6, 372.0), (0.0, 50.0, 3.0))
    bridge.ingest([b.global_int(1000, *north)], [("10.0.0.2", 1)], now_s=1000.0)
    second = bridge.vehicles()[1]
    assert second.sysid == 2 and second.position_source == "global"
    np.testing.assert_allclose(second.position_enu_m, [0.0, 50.0, 3.0], atol=0.012)


def test_home_position_places_the_local_frame(bridge: Bridge) -> None:
    """Home 100 m east of the reference; home's own local NED position is (3, -4, -2), so the local
    origin is home - ENU(3, -4, -2) = home - (-4, 3, 2); LOCAL_POSITION_NED (10, 20, -30) is ENU
    (20, 10, 30) from that origin."""
    frame = LocalFrame(*REF)
    v = Vehicle(3)
    home = geodetic_e7(frame, (100.0, 0.0, 0.0))
    home_enu = enu_of_e7(frame, *home)
    bridge.ingest([v.heartbeat(), v.home(*home, local_ned=(3.0, -4.0, -2.0)), v.local(2000, (10.0, 20.0, -30.0), (1.0, -2.0, 0.5))], [ADDR] * 3, now_s=1000.0)
    info = only(bridge)
    assert info.position_source == "local"
    np.testing.assert_allclose(info.position_enu_m, home_enu + np.array([24.0, 7.0, 28.0]), rtol=0, atol=1e-9)
    np.testing.assert_allclose(info.position_enu_m, [124.0, 7.0, 28.0], rtol=0, atol=0.012)
    np.testing.assert_allclose(info.velocity_enu_m_s, [-2.0, 1.0, -0.5], atol=1e-12)
    # setpoints go through the same origin; ignored axes (type_mask) are NaN / zero / None
    bridge.ingest([v.setpoint(2000, (5.0, 6.0, -7.0), (0.5, 0.25, -1.0), yaw=0.0)], [ADDR], now_s=1000.0)
    info = only(bridge)
    np.testing.assert_allclose(info.setpoint_enu_m, home_enu + np.array([4.0 + 6.0, -3.0 + 5.0, -2.0 + 7.0]), rtol=0, atol=1e-9)
    np.testing.assert_allclose(info.setpoint_velocity_enu_m_s, [0.25, 0.5, 1.0])
    assert info.setpoint_yaw_rad == pytest.approx(math.pi / 2)  # heading north
    bridge.ingest([v.setpoint(2100, (5.0, 6.0, -7.0), (0.5, 0.25, -1.0), yaw=0.0, mask=4 | 8 | 1024)], [ADDR], now_s=1000.1)
    info = only(bridge)
    sp = np.array(info.setpoint_enu_m)
    assert math.isnan(sp[2]) and np.isfinite(sp[:2]).all()  # z (D) ignored
    np.testing.assert_allclose(info.setpoint_velocity_enu_m_s, [0.25, 0.0, 1.0])  # vx (N) ignored -> 0
    assert info.setpoint_yaw_rad is None


def test_before_home_the_origin_is_global_minus_local_of_the_same_moment(bridge: Bridge) -> None:
    frame = LocalFrame(*REF)
    v = Vehicle(4)
    fix = geodetic_e7(frame, (30.0, 40.0, 15.0))
    fix_enu = enu_of_e7(frame, *fix)
    bridge.ingest([v.local(900, (9.0, 9.0, 9.0))], [ADDR], now_s=999.92)  # every message 20 ms late
    assert only(bridge).position_enu_m is None and only(bridge).position_source == "none"  # no origin yet
    bridge.ingest([v.global_int(1000, *fix), v.local(1000, (4.0, 3.0, -5.0))], [ADDR] * 2, now_s=1000.02)
    info = only(bridge)
    assert info.position_source == "local"
    np.testing.assert_allclose(info.position_enu_m, fix_enu, rtol=0, atol=1e-9)
    bridge.ingest([v.local(1100, (14.0, 3.0, -5.0))], [ADDR], now_s=1000.12)  # 10 m further north
    np.testing.assert_allclose(only(bridge).position_enu_m, fix_enu + np.array([0.0, 10.0, 0.0]), rtol=0, atol=1e-9)


# --- liveness ----------------------------------------------------------------------------------------------
def test_liveness_live_stale_dropped_and_back_as_a_new_track(clock: FakeClock) -> None:
    bridge = Bridge(BridgeSettings(stale_after_s=3.0, drop_after_s=60.0), clock=clock)
    v, quiet = Vehicle(1), Vehicle(2)
    bridge.ingest([v.heartbeat(), v.global_int(50_000, e7(47.0), e7(8.0), 500_000)], [("10.0.0.1", 1)] * 2)  # at t = 1000
    bridge.ingest([quiet.global_int(50_000, e7(47.0), e7(8.001), 500_000)], [("10.0.0.2", 1)])
    uid = bridge.vehicles()[0].uid

    def states() -> dict[int, LinkState]:
        got = {i.sysid: i.link_state for i in bridge.vehicles()}
        # the cheap counts (/healthz, /metrics) agree with the vehicles read one by one
        counts = bridge.link_state_counts()
        assert counts == {s: sum(1 for x in got.values() if x is s) for s in LinkState} and bridge.vehicle_count() == len(got)
        return got

    assert states() == {1: LinkState.LIVE, 2: LinkState.NO_HEARTBEAT}
    clock.t_s = 1002.99
    assert states() == {1: LinkState.LIVE, 2: LinkState.NO_HEARTBEAT}
    assert bridge.vehicle(uid).last_heartbeat_age_s == pytest.approx(2.99)
    clock.t_s = 1003.01
    assert states() == {1: LinkState.STALE, 2: LinkState.NO_HEARTBEAT}
    bridge.upkeep()
    assert len(bridge.vehicles()) == 2  # stale is not dropped
    clock.t_s = 1030.0  # a heartbeat makes it live again
    bridge.ingest([v.heartbeat()], [("10.0.0.1", 1)])
    assert states()[1] is LinkState.LIVE and bridge.vehicle(uid).data_age_s == 0.0
    clock.t_s = 1059.9
    bridge.upkeep()
    assert states() == {1: LinkState.STALE, 2: LinkState.NO_HEARTBEAT}  # vehicle 2 silent for 59.9 s: kept
    clock.t_s = 1060.1
    bridge.upkeep()
    assert sorted(states()) == [1] and bridge.counters.vehicles_dropped == 1
    clock.t_s = 1090.1
    bridge.upkeep()
    assert bridge.vehicles() == [] and bridge.counters.vehicles_dropped == 2
    with pytest.raises(BridgeError):
        bridge.vehicle(uid)
    with pytest.raises(BridgeError):
        bridge.history(uid, 1.0, 0.1)
    # it comes back (rebooted: boot time 2 s): a new track with nothing of the old one
    clock.t_s = 1100.0
    bridge.ingest([v.global_int(2000, e7(47.0), e7(8.0), 500_000)], [("10.0.0.1", 1)])
    back = bridge.vehicle(uid)
    assert back.uid == uid and back.messages == 2 and back.reboots == 0 and back.out_of_order == 0
    assert back.link_state is LinkState.NO_HEARTBEAT and not back.armed and back.mode == "unknown"
    assert bridge.history(uid, 60.0, 0.1).t_s.shape == (1,)  # only the new sample
    assert bridge.counters.vehicles_seen == 3


def test_one_sysid_from_two_addresses_is_two_vehicles_and_a_conflict(bridge: Bridge) -> None:
    a, b = Vehicle(1), Vehicle(1)
    bridge.ingest([a.heartbeat(), a.local(1000, (1.0, 0.0, 0.0))], [("10.0.0.1", 5000)] * 2, now_s=1000.0)
    bridge.ingest([b.heartbeat(), b.local(1000, (2.0, 0.0, 0.0))], [("10.0.0.2", 5000)] * 2, now_s=1000.0)
    bridge.ingest([a.heartbeat(), b.heartbeat()], [("10.0.0.1", 5000), ("10.0.0.2", 5000)], now_s=1000.5)  # known ones again
    infos = bridge.vehicles()
    assert [i.sysid for i in infos] == [1, 1]
    assert {i.address for i in infos} == {"10.0.0.1:5000", "10.0.0.2:5000"}
    assert len({i.uid for i in infos}) == 2
    assert bridge.counters.sysid_conflicts == 1 and bridge.counters.vehicles_seen == 2
    assert all(i.messages == 3 for i in infos)
    # a different component of the same system from the same address is not a conflict
    bridge.ingest([Vehicle(1, compid=191).heartbeat()], [("10.0.0.1", 5000)], now_s=1001.0)
    assert len(bridge.vehicles()) == 3 and bridge.counters.sysid_conflicts == 1


# --- clock alignment -------------------------------------------------------------------------------------------
def test_reboot_restarts_the_local_frame_until_a_new_home_places_it_without_a_jump(bridge: Bridge) -> None:
    v = homed(bridge)
    bridge.ingest([v.local(100_000, (0.0, 0.0, -1.0))], [ADDR], now_s=1000.0)
    bridge.ingest([v.local(100_100, (0.0, 0.0, -2.0))], [ADDR], now_s=1000.1)
    # boot time back by 99.6 s: a reboot in the air; its new local frame starts where it is (3 m up)
    bridge.ingest([v.local(500, (0.0, 0.0, 0.0))], [ADDR], now_s=1000.2)
    info = bridge.vehicles()[0]
    assert info.reboots == 1 and info.out_of_order == 0 and bridge.stats()["apply"]["reboots"] == 1
    # the old home placed the old local frame: nothing is placed through it any more
    assert info.position_enu_m is None and info.position_source == "none"
    assert info.position_reason is not None and "HOME_POSITION" in info.position_reason
    with pytest.raises(VehicleDataError):
        bridge.history(info.uid, 10.0, 0.1)
    # the vehicle's new HOME_POSITION: home is 3 m below its new local origin (NED z = +3)
    bridge.ingest([v.home(e7(REF[0]), e7(REF[1]), round(REF[2] * 1000.0), local_ned=(0.0, 0.0, 3.0))], [ADDR], now_s=1000.25)
    bridge.ingest([v.local(600, (0.0, 0.0, -1.0))], [ADDR], now_s=1000.3)
    info = bridge.vehicles()[0]
    assert info.position_enu_m[2] == pytest.approx(4.0) and info.position_t_s == pytest.approx(1000.3, abs=1e-9)
    h = bridge.history(info.uid, 10.0, 0.1)
    np.testing.assert_allclose(h.t_s, [1000.2, 1000.3], atol=1e-9)  # only the new frame's samples
    np.testing.assert_allclose(h.pos_enu_m[:, 2], [3.0, 4.0], atol=1e-6)  # 1, 2 before it: no jump


def test_a_step_back_of_less_than_2_s_is_out_of_order_not_a_reboot(bridge: Bridge) -> None:
    v = homed(bridge)
    bridge.ingest([v.local(10_000, (0.0, 0.0, -1.0))], [ADDR], now_s=1000.0)
    bridge.ingest([v.local(8_100, (0.0, 0.0, -9.0))], [ADDR], now_s=1000.1)  # back by 1.9 s
    info = bridge.vehicles()[0]
    assert (info.reboots, info.out_of_order) == (0, 1) and info.position_enu_m[2] == pytest.approx(1.0)
    bridge.ingest([v.local(7_900, (0.0, 0.0, -5.0))], [ADDR], now_s=1000.2)  # back by 2.1 s: a reboot
    info = bridge.vehicles()[0]
    assert (info.reboots, info.out_of_order) == (1, 1) and info.position_enu_m is None  # placed again by its next home
    homed(bridge)
    info = bridge.vehicles()[0]
    assert (info.reboots, info.out_of_order) == (1, 1) and info.position_enu_m[2] == pytest.approx(5.0)


def test_out_of_order_sample_is_dropped_and_the_ring_stays_time_ordered(bridge: Bridge) -> None:
    v = homed(bridge)
    late = v.local(10_050, (0.0, 0.0, -99.0))  # packed in time order, delivered after its successor
    bridge.ingest([v.local(10_000, (0.0, 0.0, -1.0))], [ADDR], now_s=1000.02)
    bridge.ingest([v.local(10_100, (0.0, 0.0, -2.0)), late], [ADDR] * 2, now_s=1000.12)  # one call, two datagrams
    bridge.ingest([v.local(10_150, (0.0, 0.0, -3.0))], [ADDR], now_s=1000.17)
    bridge.ingest([v.local(10_100, (0.0, 0.0, -98.0))], [ADDR], now_s=1000.2)  # a time seen before: out of order too
    info = bridge.vehicles()[0]
    assert info.out_of_order == 2 and info.reboots == 0 and bridge.stats()["apply"]["out_of_order"] == 2
    assert info.position_enu_m[2] == pytest.approx(3.0, abs=1e-6) and info.position_t_s == pytest.approx(1000.17, abs=1e-9)
    h = bridge.history(info.uid, 10.0, 0.05)
    np.testing.assert_allclose(h.t_s, [1000.02, 1000.07, 1000.12, 1000.17], atol=1e-9)
    np.testing.assert_allclose(h.pos_enu_m[:, 2], [1.0, 1.5, 2.0, 3.0], atol=1e-6)  # never the dropped 99 / 98


def test_service_times_are_receive_times_minus_the_smallest_delay(bridge: Bridge) -> None:
    """The first sample defines the offset (its own delay); a less delayed one lowers it at once;
    more delayed ones only nudge it up (OFFSET_RELAX), so their service times stay near
    t_boot + the smallest delay, earlier than their receive times."""
    v = homed(bridge)
    boot0 = 50.0
    delays = [0.25, 0.23, 0.20, *([0.23] * 20)]  # the third is the least delayed
    times = []
    for k, delay in enumerate(delays):
        t_boot = boot0 + 0.1 * k
        t_recv = 1000.0 + 0.1 * k + delay
        bridge.ingest([v.local(round(t_boot * 1000), (float(k), 0.0, 0.0))], [ADDR], now_s=t_recv)
        t_s = bridge.vehicles()[0].position_t_s
        assert t_s is not None
        times.append((t_boot, t_recv, t_s))
    t_boot, t_recv, t_s = (np.array(c) for c in zip(*times, strict=True))
    assert t_s[0] == pytest.approx(t_recv[0], abs=1e-9)  # offset = its own delay
    assert t_s[1] == pytest.approx(t_recv[1], abs=1e-9)  # smaller delay: taken at once
    assert t_s[2] == pytest.approx(t_recv[2], abs=1e-9)
    smallest = 1000.0 - boot0 + 0.20
    later = t_s[3:] - (t_boot[3:] + smallest)
    assert np.all(later >= -1e-9) and np.all(later < 0.03 * 0.2)  # 1 % per sample of the 0.03 s excess, over 20 samples
    assert np.all(t_s[3:] < t_recv[3:] - 0.02)
    assert np.all(np.diff(t_s) > 0)


# --- robustness -----------------------------------------------------------------------------------------------
def _junk(rng: np.random.Generator, v: Vehicle) -> list[bytes]:
    """Datagrams with no valid frame of a decoded message, one of each kind."""
    lp = bytearray(v.local(1, (7.0, 7.0, 7.0)))
    crc_bad = bytearray(lp)
    crc_bad[12] ^= 0x40  # a payload bit
    unknown = bytearray(lp)
    unknown[7:10] = (0xFE, 0xFF, 0x00)  # msgid 65534: not in the common dialect
    incompat = bytearray(lp)
    incompat[2] = 0x04
    noise = bytearray(rng.integers(0, 256, 600, dtype=np.uint8).tobytes())
    noise[::37] = b"\xfd" * len(noise[::37])  # many start markers
    return [
        bytes(noise),
        bytes(crc_bad),
        bytes(lp[:-5]),
        bytes(lp[:4]),
        bytes(unknown),
        bytes(incompat),
        b"",
        b"\xfe",
        bytes(rng.integers(0, 256, 3000, dtype=np.uint8)),
    ]


def test_junk_between_valid_datagrams_is_skipped_and_counted(bridge: Bridge, rng: np.random.Generator) -> None:
    v = Vehicle(7)
    v1 = mavlink1.MAVLink(None, srcSystem=7, srcComponent=1)
    valid = [
        v.heartbeat(),
        v.home(e7(REF[0]), e7(REF[1]), round(REF[2] * 1000)),  # home at the reference: local = shared frame
        v.local(1000, (1.0, 2.0, -3.0)),
        bytes(rng.integers(0, 256, 50, dtype=np.uint8)) + v.local(1100, (1.5, 2.0, -3.0)),  # garbage, then a valid frame
        v.local(1200, (2.0, 2.0, -3.0)) + v.local(1300, (2.5, 2.0, -3.0)),  # two frames in one datagram
        bytes(v1.heartbeat_encode(2, 12, ARMED, MISSION_CUSTOM, 4, 3).pack(v1)),  # MAVLink 1
        v.local(1400, (3.0, 2.0, -3.0)),
    ]
    not_decoded = v.pack(v.mav.vfr_hud_encode(5.0, 5.0, 90, 50, 1.0, 0.0))
    junk = _junk(rng, v) + _junk(rng, Vehicle(9))
    datagrams: list[bytes] = []
    for k, d in enumerate(valid):
        datagrams += [junk[k % len(junk)], d, junk[(k + 7) % len(junk)]]
    datagrams += [not_decoded, *junk]
    addresses = [ADDR] * len(datagrams)
    addresses[0] = ("10.9.9.9", 1)  # junk from an address that never sends anything valid
    bridge.ingest(datagrams, addresses, now_s=1000.0)
    info = only(bridge)  # no vehicle 9, nothing from 10.9.9.9
    assert info.sysid == 7 and info.messages == 8  # the 8 valid decoded frames, nothing else
    np.testing.assert_allclose(info.position_enu_m, ned_to_enu([3.0, 2.0, -3.0]), atol=1e-6)  # the last valid position
    assert info.armed and info.mode == "MISSION"
    c = bridge.decoder_counters()
    assert (c["frames_ok"], c["decoded"], c["not_decoded"], c["mavlink1"]) == (9, 8, 1, 1)
    assert c["crc_errors"] >= 2 and c["truncated"] >= 2 and c["unknown_msgid"] >= 2 and c["bad_incompat"] >= 2 and c["garbage_bytes"] > 3000
    assert bridge.counters.datagrams == len(datagrams)
    assert bridge.stats()["apply"]["applied"] == 8
    h = bridge.history(info.uid, 1.0, 0.1)
    np.testing.assert_allclose(h.pos_enu_m[:, 0], 2.0, atol=1e-6)  # east = LP y, never the 7 of the corrupted frames


def test_fuzz_random_bytes_and_bit_flips_between_valid_frames_keep_every_valid_one(bridge: Bridge, rng: np.random.Generator) -> None:
    """The decoder's own fuzz test, at the bridge: random bytes (rich in start markers) and damaged
    copies of frames around 300 valid positions; every valid one is applied, in order, none else."""
    v = homed(bridge, sysid=5)
    n = 300
    valid = [v.local(10_000 + 10 * k, (0.1 * k, 2.0, -3.0)) for k in range(n)]
    datagrams = [v.heartbeat()]
    for k, frame in enumerate(valid):
        junk = rng.integers(0, 256, int(rng.integers(0, 80)), dtype=np.uint8)
        junk[rng.random(junk.size) < 0.15] = 0xFD
        damaged = bytearray(valid[(k * 7) % n])
        for at in rng.choice(np.arange(1, len(damaged)), size=int(rng.integers(1, 4)), replace=False):
            damaged[int(at)] ^= 1 << int(rng.integers(0, 8))  # 1-3 bits in distinct bytes: X.25's CRC catches every such error
        parts = [junk.tobytes(), frame, bytes(damaged)]
        if rng.random() < 0.3:
            parts.append(bytes(damaged[: int(rng.integers(1, len(damaged)))]))  # truncated at the end
        datagrams.append(b"".join(parts))
    bridge.ingest(datagrams, [ADDR] * len(datagrams), now_s=1000.0)
    info = only(bridge)
    assert info.messages == n + 2  # heartbeat, home and every valid position
    assert bridge.stats()["apply"]["applied"] == n + 2
    assert bridge.stats()["apply"]["out_of_order"] == 0
    np.testing.assert_allclose(info.position_enu_m, ned_to_enu([0.1 * (n - 1), 2.0, -3.0]), atol=1e-5)
    c = bridge.decoder_counters()
    assert c["crc_errors"] > 0 and c["garbage_bytes"] > 0


def test_started_bridge_survives_junk_over_udp(rng: np.random.Generator) -> None:
    with Bridge(BridgeSettings(listen=[("127.0.0.1", 0)])) as bridge:
        target = bridge.listen_addresses[0]
        v = Vehicle(8)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.bind(("127.0.0.1", 0))
            port = sock.getsockname()[1]
            junk = [*_junk(rng, v), bytes(rng.integers(0, 256, 60_000, dtype=np.uint8))]
            for d in junk:
                sock.sendto(d, target)
            wait_until(lambda: bridge.counters.datagrams >= len(junk), WAIT_S, "the junk to be read")
            assert bridge.vehicles() == []
            c = bridge.decoder_counters()
            assert c["crc_errors"] >= 1 and c["frames_ok"] == 0 and c["datagrams"] == len(junk)
            t_ms = 1000
            sock.sendto(v.heartbeat() + v.global_int(t_ms, e7(47.0), e7(8.0), 500_000), target)
            wait_until(lambda: len(bridge.vehicles()) == 1, WAIT_S, "vehicle 8 after the junk")
            for d in junk:  # more junk, then a new position: the receive thread still runs
                sock.sendto(d, target)
            sock.sendto(v.global_int(t_ms + 100, e7(47.0), e7(8.0), 510_000), target)
            wait_until(lambda: bridge.vehicles()[0].messages == 5, WAIT_S, "the second position of vehicle 8")  # each with its GPS_RAW_INT
        info = only(bridge)
        assert info.sysid == 8 and info.link_state is LinkState.LIVE and info.position_source == "global"
        frame = bridge.frame
        assert frame is not None and frame.alt_m == pytest.approx(500.0)  # the first fix
        assert info.position_enu_m[2] == pytest.approx(10.0, abs=1e-6)
        assert info.address == f"127.0.0.1:{port}"


# --- recording --------------------------------------------------------------------------------------------------
def test_armed_flight_is_recorded_in_the_shared_frame(tmp_path: Path, clock: FakeClock) -> None:
    db = tmp_path / "f.sqlite"
    bridge = Bridge(BridgeSettings(listen=[("127.0.0.1", 0)], record_db=str(db)), clock=clock)
    v = Vehicle(1)
    home = (e7(47.4), e7(8.5), 500_000)
    home_local_ned = (2.0, -1.0, -0.5)  # home is at local (2, -1, -0.5): the local origin is home - ENU(-1, 2, 0.5)
    origin = -ned_to_enu(home_local_ned)
    bridge.start()
    try:
        bridge.ingest([v.heartbeat(ARMED), v.home(*home, local_ned=home_local_ned), v.landed(LandedState.IN_AIR)], [ADDR] * 3, now_s=clock.t_s)

        def sample(k: int) -> tuple[tuple[float, float, float], tuple[float, float, float], float, tuple[float, float, float]]:
            lp = (0.25 * k, -0.5 * k, -10.0 - 0.125 * k)
            sp = (0.25 * k + 1.0, -0.5 * k, -10.0)
            yaw = f32(0.01 * k)
            wind = (0.5 + 0.0625 * k, -0.25, 0.125)
            return lp, sp, yaw, wind

        def send(k: int) -> None:
            t_ms = 5000 + 100 * k
            lp, sp, yaw, wind = sample(k)
            clock.t_s = 1000.0 + 0.1 * k - 0.03  # the setpoint 50 ms before the position, same 0.02 s delay
            bridge.ingest([v.setpoint(t_ms - 50, sp, yaw=yaw)], [ADDR], now_s=clock.t_s)
            clock.t_s = 1000.0 + 0.1 * k + 0.02
            bridge.ingest([v.local(t_ms, lp), v.wind((t_ms) * 1000, wind)], [ADDR] * 2, now_s=clock.t_s)

        for k in range(30):
            send(k)
        bridge.record_now()
        assert bridge.vehicles()[0].armed
        bridge.ingest([v.heartbeat(DISARMED)], [ADDR], now_s=clock.t_s)
        for k in range(30, 40):
            send(k)
        bridge.record_now()
        uid = bridge.vehicles()[0].uid
    finally:
        bridge.stop()
    [info] = list_flights(db)
    assert (info.vehicle_uid, info.vehicle_type, info.n_samples, info.end_reason) == (uid, "paper-quadrotor", 30, "disarm")
    assert info.start_t_s == pytest.approx(1000.02, abs=1e-6) and info.duration_s == pytest.approx(2.9, abs=1e-6)
    flight = load_flight(db, info.flight_id)
    samples = [sample(k) for k in range(30)]
    np.testing.assert_allclose(flight.t_s, 0.1 * np.arange(30), rtol=0, atol=1e-6)
    np.testing.assert_allclose(flight.pos_m, origin + ned_to_enu([s[0] for s in samples]), rtol=0, atol=1e-6)
    np.testing.assert_allclose(flight.pos_d_m, origin + ned_to_enu([s[1] for s in samples]), rtol=0, atol=1e-6)
    np.testing.assert_allclose(flight.psi_d_rad, yaw_ned_to_enu_rad([s[2] for s in samples]), rtol=0, atol=1e-7)
    np.testing.assert_allclose(flight.wind_m_s, ned_to_enu([s[3] for s in samples]), rtol=0, atol=1e-6)


# --- errors ------------------------------------------------------------------------------------------------------
def test_history_errors(bridge: Bridge) -> None:
    with pytest.raises(BridgeError, match="unknown vehicle"):
        bridge.history("1:1@10.0.0.1:14550", 5.0, 0.1)
    v = Vehicle(1)
    bridge.ingest([v.heartbeat(), v.setpoint(1000, (1.0, 2.0, 3.0))], [ADDR] * 2, now_s=1000.0)
    uid = only(bridge).uid
    assert uid == "1:1@10.0.0.1:14550"
    with pytest.raises(BridgeError, match="no position"):
        bridge.history(uid, 5.0, 0.1)
    bridge.ingest([v.local(1000, (1.0, 2.0, 3.0))], [ADDR], now_s=1000.0)
    with pytest.raises(BridgeError, match="no position"):  # a local position, but no origin to place it
        bridge.history(uid, 5.0, 0.1)
    bridge.ingest([v.home(e7(REF[0]), e7(REF[1]), round(REF[2] * 1000.0))], [ADDR], now_s=1000.0)
    assert bridge.history(uid, 5.0, 0.1).t_s.shape == (1,)  # now it works
    for duration, step in [(0.0, 0.1), (-1.0, 0.1), (5.0, 0.0), (5.0, -0.1), (math.nan, 0.1), (5.0, math.nan), (math.inf, 0.1), (100.0, 1e-4)]:
        with pytest.raises(BridgeError, match="history needs"):
            bridge.history(uid, duration, step)


@pytest.mark.parametrize(("stale", "drop"), [(3.0, 3.0), (5.0, 3.0), (0.0, 60.0), (-1.0, 60.0)])
def test_settings_reject_stale_not_below_drop(stale: float, drop: float) -> None:
    with pytest.raises(BridgeError, match="stale_after_s"):
        BridgeSettings(stale_after_s=stale, drop_after_s=drop)


def test_settings_need_a_listen_address() -> None:
    with pytest.raises(BridgeError, match="listen"):
        Bridge(BridgeSettings(listen=[])).start()  # ingest() alone needs none
    for receivers in (0, 17):
        with pytest.raises(BridgeError, match="receivers"):
            BridgeSettings(receivers=receivers)
    s = BridgeSettings()
    assert (s.stale_after_s, s.drop_after_s, s.listen) == (3.0, 60.0, [("0.0.0.0", 14550)])


@pytest.mark.parametrize(
    ("text", "want"), [("udpin:0.0.0.0:14550", ("0.0.0.0", 14550)), ("udp:127.0.0.1:14540", ("127.0.0.1", 14540)), ("udpin:host:0", ("host", 0))]
)
def test_parse_listen_accepts(text: str, want: tuple[str, int]) -> None:
    assert parse_listen(text) == want


@pytest.mark.parametrize(
    "text", ["tcp:x:1", "udpin:host:99999", "udpin:host:65536", "udpin::14550", "udpin:host:", "udpin:host:-1", "udpin:host:1x", "udpin", "14550", ""]
)
def test_parse_listen_rejects(text: str) -> None:
    with pytest.raises(BridgeError, match="udpin:HOST:PORT"):
        parse_listen(text)


# --- found as bugs, fixed ----------------------------------------------------------------------------------
def test_frame_is_the_first_home_even_when_read_before_it_arrives(clock: FakeClock) -> None:
    """BridgeSettings.reference None means 'the first vehicle's home'. A vehicle already flying
    30 m above its home is read (e.g. by the service's poll) before its first HOME_POSITION
    (PX4 streams it at 0.5 Hz): the frame is then fixed 30 m up, for good, and every z is 30 m low."""
    bridge = Bridge(BridgeSettings(), clock=clock)
    v = Vehicle(1)
    lat, lon = e7(REF[0]), e7(REF[1])
    bridge.ingest([v.heartbeat(), v.global_int(1000, lat, lon, 518_000, rel_alt_mm=30_000)], [ADDR] * 2, now_s=1000.0)
    bridge.vehicles()
    bridge.ingest([v.home(lat, lon, 488_000), v.local(1100, (0.0, 0.0, -30.0))], [ADDR] * 2, now_s=1000.1)
    info = only(bridge)
    assert bridge.frame is not None and bridge.frame.alt_m == pytest.approx(488.0)
    assert info.position_enu_m is not None and info.position_enu_m[2] == pytest.approx(30.0, abs=0.01)


def test_armed_vehicle_without_setpoints_is_not_recorded(tmp_path: Path, clock: FakeClock) -> None:
    """By design: a recorded flight is for fine-tuning, which needs setpoints. Samples of a vehicle
    that sends no POSITION_TARGET_LOCAL_NED are dropped and counted, no empty flight is made."""
    db = tmp_path / "f.sqlite"
    bridge = Bridge(BridgeSettings(listen=[("127.0.0.1", 0)], record_db=str(db)), clock=clock)
    v = Vehicle(1)
    bridge.start()
    try:
        bridge.ingest([v.heartbeat(ARMED), v.home(e7(REF[0]), e7(REF[1]), 488_000)], [ADDR] * 2, now_s=clock.t_s)
        for k in range(20):
            clock.t_s = 1000.0 + 0.1 * k
            bridge.ingest([v.local(5000 + 100 * k, (0.5 * k, 0.0, -10.0))], [ADDR], now_s=clock.t_s)
        assert bridge.record_now() == 20
        assert bridge.recorder is not None
        bridge.recorder.flush()
        assert bridge.recorder.stats["rows_dropped_non_finite"] == 20
    finally:
        bridge.stop()
    assert list_flights(db) == []


def test_dropping_a_vehicle_ends_its_recorded_flight(tmp_path: Path, clock: FakeClock) -> None:
    db = tmp_path / "f.sqlite"
    bridge = Bridge(BridgeSettings(listen=[("127.0.0.1", 0)], record_db=str(db)), clock=clock)
    v = Vehicle(1)
    bridge.start()
    try:
        bridge.ingest([v.heartbeat(ARMED), v.home(e7(REF[0]), e7(REF[1]), 488_000)], [ADDR] * 2, now_s=clock.t_s)
        for k in range(10):
            clock.t_s = 1000.0 + 0.1 * k
            bridge.ingest([v.setpoint(5000 + 100 * k, (0.5 * k, 0.0, -10.0)), v.local(5000 + 100 * k, (0.5 * k, 0.0, -10.0))], [ADDR] * 2, now_s=clock.t_s)
        bridge.record_now()
        clock.t_s = 1100.0  # silent for 99 s: dropped
        bridge.upkeep()
        assert bridge.vehicles() == []
        assert bridge.recorder is not None
        bridge.recorder.flush()
        [info] = list_flights(db)
        assert (info.n_samples, info.end_reason) == (10, "ended")
    finally:
        bridge.stop()


# --- vehicle types and requests to the vehicles --------------------------------------------------------------
def autopilot_version(v: Vehicle, vendor_id: int, product_id: int) -> bytes:
    return v.pack(v.mav.autopilot_version_encode(0, 0, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, vendor_id, product_id, 0, [0] * 18))


def test_vehicle_type_rules_match_sysid_heartbeat_and_autopilot_version(clock: FakeClock) -> None:
    texts = ("2=bebop-like", "autopilot:ardupilotmega,mav_type:quadrotor=arducopter", "vendor_id:0x26ac,product_id:17=px4-x500")
    rules = tuple(parse_type_rule(r) for r in texts)
    bridge = Bridge(BridgeSettings(reference=REF, type_map=VehicleTypeMap(rules, "generic-quad")), clock=clock)
    px4, by_sysid, apm, apm_hex = Vehicle(1), Vehicle(2), Vehicle(3), Vehicle(4)
    ardupilot, standby = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, mavlink.MAV_STATE_STANDBY
    apm_hb = apm.pack(apm.mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, ardupilot, DISARMED, 0, standby, 3))
    hex_hb = apm_hex.pack(apm_hex.mav.heartbeat_encode(mavlink.MAV_TYPE_HEXAROTOR, ardupilot, DISARMED, 0, standby, 3))
    bridge.ingest([px4.heartbeat(), by_sysid.heartbeat(), apm_hb, hex_hb], [ADDR] * 4, now_s=1000.0)
    types = {i.sysid: i.vehicle_type for i in bridge.vehicles()}
    assert types == {1: "generic-quad", 2: "bebop-like", 3: "arducopter", 4: "generic-quad"}
    # AUTOPILOT_VERSION arrives: the PX4 vehicle's product now matches; another product does not
    bridge.ingest([autopilot_version(px4, 0x26AC, 0x11), autopilot_version(apm_hex, 0x26AC, 0x12)], [ADDR] * 2, now_s=1000.1)
    types = {i.sysid: i.vehicle_type for i in bridge.vehicles()}
    assert types == {1: "px4-x500", 2: "bebop-like", 3: "arducopter", 4: "generic-quad"}
    assert bridge.settings.type_map.needs_autopilot_version


@pytest.mark.parametrize(
    ("text", "want"),
    [
        ("7=bebop-like", TypeRule("bebop-like", sysid=7)),
        ("sysid:7=bebop-like", TypeRule("bebop-like", sysid=7)),
        ("autopilot:px4,mav_type:MAV_TYPE_QUADROTOR=x", TypeRule("x", autopilot=mavlink.MAV_AUTOPILOT_PX4, mav_type=mavlink.MAV_TYPE_QUADROTOR)),
        ("vendor_id:0x26ac, product_id:17=px4-x500", TypeRule("px4-x500", vendor_id=0x26AC, product_id=17)),
        ("mav_type:13=hexa", TypeRule("hexa", mav_type=13)),
    ],
)
def test_parse_type_rule_accepts(text: str, want: TypeRule) -> None:
    assert parse_type_rule(text) == want


@pytest.mark.parametrize(
    ("text", "names"),
    [
        ("bebop-like", "SYSID=TYPE"),
        ("0=bebop-like", "sysid must be in 1..255"),
        ("x=bebop-like", "sysid must be an integer"),
        ("7=Bebop Like", "invalid vehicle type name"),
        ("7=", "invalid vehicle type name"),
        ("autopilot:nonsense=x", "unknown autopilot 'nonsense'"),
        ("vendor_id:px4=x", "vendor_id must be an integer"),
        ("product_id:65536=x", "product_id must be in 0..65535"),
        ("colour:red=x", "FIELD one of sysid, mav_type, autopilot, vendor_id, product_id"),
        ("sysid:1,sysid:2=x", "sysid given twice"),
    ],
)
def test_parse_type_rule_rejects_naming_the_problem(text: str, names: str) -> None:
    with pytest.raises(BridgeError, match=re.escape(names)):
        parse_type_rule(text)


def test_bridge_asks_each_vehicle_on_its_own_listener_for_streams_and_autopilot_version() -> None:
    """Two listen addresses, one vehicle sending to each. With request_streams and a rule on
    AUTOPILOT_VERSION, the bridge asks every vehicle, from the socket the vehicle is heard on, for
    its streams (the vehicles' own intervals change) and for AUTOPILOT_VERSION, which a fleet
    vehicle sends only when asked: its type resolves by that rule only if the request arrived."""
    scenario = load_scenario("converging", None, "paper-quadrotor")
    fleet = Fleet(scenario.vehicles, scenario.wind)
    rules = (TypeRule("bebop-like", sysid=2), parse_type_rule("vendor_id:0x26ac,product_id:0x11=px4-x500"))
    settings = BridgeSettings(listen=[("127.0.0.1", 0), ("127.0.0.1", 0)], type_map=VehicleTypeMap(rules, "generic-quad"), request_streams=True)
    bridge = Bridge(settings)
    bridge.start()
    try:
        addrs = bridge.listen_addresses
        assert len(addrs) == 2 and addrs[0] != addrs[1]
        link = FleetLink(fleet, addrs, bind_host="127.0.0.1")  # vehicle 1 -> the first, vehicle 2 -> the second
        k_gp = STREAMS.index(Stream.GLOBAL_POSITION_INT)
        k_wind = STREAMS.index(Stream.WIND_COV)
        numba_threads = numba.get_num_threads()
        numba.set_num_threads(1)
        try:

            def settled() -> bool:
                fleet.step()
                link.send_due()
                link.poll(0.005)
                types = {i.sysid: i.vehicle_type for i in bridge.vehicles()}
                rates_set = bool(np.all(link.interval_s[:, k_gp] == pytest.approx(0.1)) and np.all(link.interval_s[:, k_wind] == pytest.approx(0.2)))
                return types == {1: "px4-x500", 2: "bebop-like"} and rates_set

            wait_until(settled, 15.0, "both vehicles typed by their rules and their stream rates set by the bridge")
        finally:
            numba.set_num_threads(numba_threads)
            link.close()
        infos = bridge.vehicles()
        assert sorted(i.sysid for i in infos) == [1, 2]
        assert bridge.counters.sysid_conflicts == 0
    finally:
        bridge.stop()


@pytest.mark.parametrize(
    ("autopilot", "mav_type", "custom_mode", "want"),
    [
        (mavlink.MAV_AUTOPILOT_PX4, mavlink.MAV_TYPE_QUADROTOR, 50593792, "HOLD"),  # the fleet's own names
        (mavlink.MAV_AUTOPILOT_PX4, mavlink.MAV_TYPE_QUADROTOR, 393216, "OFFBOARD"),
        (mavlink.MAV_AUTOPILOT_PX4, mavlink.MAV_TYPE_QUADROTOR, 3 << 16, "POSCTL"),  # a real PX4's other modes
        (mavlink.MAV_AUTOPILOT_PX4, mavlink.MAV_TYPE_QUADROTOR, (4 << 16) | (5 << 24), "RTL"),
        (mavlink.MAV_AUTOPILOT_PX4, mavlink.MAV_TYPE_QUADROTOR, 99 << 16, f"custom:{99 << 16}"),
        (mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, mavlink.MAV_TYPE_QUADROTOR, 4, "GUIDED"),  # ArduCopter
        (mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, mavlink.MAV_TYPE_QUADROTOR, 5, "LOITER"),
        (mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, mavlink.MAV_TYPE_FIXED_WING, 10, "AUTO"),  # ArduPlane's table
        (mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, mavlink.MAV_TYPE_QUADROTOR, 250, "custom:250"),
        (mavlink.MAV_AUTOPILOT_GENERIC, mavlink.MAV_TYPE_QUADROTOR, 4, "custom:4"),
    ],
)
def test_mode_is_named_by_autopilot(clock: FakeClock, autopilot: int, mav_type: int, custom_mode: int, want: str) -> None:
    bridge = Bridge(BridgeSettings(reference=REF), clock=clock)
    v = Vehicle(3)
    hb = v.pack(v.mav.heartbeat_encode(mav_type, autopilot, ARMED, custom_mode, mavlink.MAV_STATE_ACTIVE, 3))
    bridge.ingest([hb], [ADDR], now_s=1000.0)
    assert only(bridge).mode == want
    assert mode_name(float("nan"), float("nan"), float("nan")) == "unknown"


def test_ardupilot_wind_message_is_the_air_velocity_in_the_shared_frame(bridge: Bridge) -> None:
    """ArduPilot publishes WIND (ardupilotmega dialect): the direction the wind comes from,
    atan2(-wind_e, -wind_n) in degrees, the 3-D speed and the down component. Air moving north-east
    at 3 m/s and 0.5 m/s down must read east = north = 3 / sqrt(2), up = -0.5 m/s."""
    from pymavlink.dialects.v20 import ardupilotmega

    apm = ardupilotmega.MAVLink(None, srcSystem=6, srcComponent=1)
    wind_ned = np.array([3.0 / math.sqrt(2.0), 3.0 / math.sqrt(2.0), 0.5])
    direction_deg = math.degrees(math.atan2(-wind_ned[1], -wind_ned[0]))
    frames = [
        bytes(apm.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, ARMED, 5, mavlink.MAV_STATE_ACTIVE, 3).pack(apm)),
        bytes(apm.wind_encode(direction_deg, float(np.linalg.norm(wind_ned)), wind_ned[2]).pack(apm)),
    ]

    def fix(t_ms: int) -> bytes:  # ArduPilot without LOCAL_POSITION_NED: the global position at the reference
        gps = bytes(apm.gps_raw_int_encode(t_ms * 1000, 3, e7(REF[0]), e7(REF[1]), round(REF[2] * 1000), 100, 100, 0, 0, 10).pack(apm))
        return gps + bytes(apm.global_position_int_encode(t_ms, e7(REF[0]), e7(REF[1]), round(REF[2] * 1000), 10_000, 0, 0, 0, 0).pack(apm))

    bridge.ingest([*frames, fix(5000)], [ADDR] * 3, now_s=1000.0)
    bridge.ingest([bytes(apm.wind_encode(direction_deg, float(np.linalg.norm(wind_ned)), wind_ned[2]).pack(apm)), fix(5500)], [ADDR] * 2, now_s=1000.5)
    info = only(bridge)
    assert info.mode == "LOITER" and info.messages == 7  # each position with its GPS_RAW_INT
    np.testing.assert_allclose(info.wind_enu_m_s, ned_to_enu(wind_ned), atol=1e-5)
    h = bridge.history(info.uid, 1.0, 0.5)
    assert h.wind_enu_m_s is not None
    np.testing.assert_allclose(h.wind_enu_m_s[-1], ned_to_enu(wind_ned), atol=1e-5)
    # a repeat received at the same service time is out of order, not a second sample
    bridge.ingest([bytes(apm.wind_encode(0.0, 9.0, 0.0).pack(apm))], [ADDR], now_s=1000.5)
    np.testing.assert_allclose(only(bridge).wind_enu_m_s, ned_to_enu(wind_ned), atol=1e-5)
    assert only(bridge).out_of_order == 1


# --- a frame you can trust: only fixed, sane points anchor a vehicle ----------------------------------


def test_no_fix_means_no_frame_and_no_position_and_the_first_3d_fix_anchors_both(clock: FakeClock) -> None:
    """ArduPilot before a fix: GLOBAL_POSITION_INT at 0/0 (rejected), then a dead-reckoned position
    with GPS_RAW_INT fix_type 1: neither chooses the shared frame nor places the vehicle, which is
    listed with the reason. The first GLOBAL_POSITION_INT after a 3-D fix does both."""
    bridge = Bridge(BridgeSettings(), clock=clock)  # no configured reference
    v = Vehicle(1)
    bridge.ingest([v.heartbeat(), v.global_int(1000, 0, 0, 0, fix_type=0)], [ADDR] * 2, now_s=1000.0)
    info = only(bridge)
    assert info.position_enu_m is None and "lat = lon = 0" in (info.position_reason or "")
    assert bridge.frame is None
    bridge.ingest([v.global_int(1100, e7(47.1), e7(8.1), 400_000, fix_type=1)], [ADDR], now_s=1000.1)
    info = only(bridge)
    assert info.position_enu_m is None and bridge.frame is None
    assert "fix_type 1" in (info.position_reason or "") and "3-D fix" in (info.position_reason or "")
    with pytest.raises(VehicleDataError):
        bridge.history(info.uid, 1.0, 0.1)
    bridge.ingest([v.global_int(1200, e7(REF[0]), e7(REF[1]), round(REF[2] * 1000), rel_alt_mm=0)], [ADDR], now_s=1000.2)  # fix_type 3
    info = only(bridge)
    frame = bridge.frame
    assert frame is not None and (frame.lat_deg, frame.lon_deg) == pytest.approx(REF[:2], abs=1e-7)  # not 47.1, 8.1
    assert info.position_reason is None and info.position_source == "global"
    np.testing.assert_allclose(info.position_enu_m, (0.0, 0.0, 0.0), atol=1e-3)


def test_local_positions_without_an_anchor_wait_for_gps_global_origin_which_places_them_exactly(clock: FakeClock) -> None:
    bridge = Bridge(BridgeSettings(reference=REF), clock=clock)
    v = Vehicle(2)
    bridge.ingest([v.heartbeat(), v.local(1000, (10.0, 20.0, -5.0))], [ADDR] * 2, now_s=1000.0)
    info = only(bridge)
    assert info.position_enu_m is None and "no GPS_RAW_INT received" in (info.position_reason or "")
    # the EKF origin, 100 m north and 50 m east of the reference, 10 m higher
    frame = LocalFrame(*REF)
    lat, lon, alt = geodetic_e7(frame, (50.0, 100.0, 10.0))
    bridge.ingest([v.origin(lat, lon, alt)], [ADDR], now_s=1000.05)
    info = only(bridge)
    expected = enu_of_e7(frame, lat, lon, alt) + ned_to_enu([10.0, 20.0, -5.0])
    np.testing.assert_allclose(info.position_enu_m, expected, atol=1e-6)
    assert info.position_source == "local"


def test_gps_global_origin_wins_over_an_ardupilot_home_whose_local_position_is_zero(clock: FakeClock) -> None:
    """ArduPilot's HOME_POSITION says x = y = z = 0 wherever home is in the local frame; the local
    frame's origin is GPS_GLOBAL_ORIGIN. Home 30 m east of the origin must not shift the vehicle."""
    bridge = Bridge(BridgeSettings(reference=REF), clock=clock)
    frame = LocalFrame(*REF)
    v = Vehicle(3)
    origin = geodetic_e7(frame, (0.0, 0.0, 0.0))
    home = geodetic_e7(frame, (30.0, 0.0, 0.0))
    bridge.ingest([v.heartbeat(), v.home(*home), v.origin(*origin), v.local(1000, (0.0, 0.0, -2.0))], [ADDR] * 4, now_s=1000.0)
    np.testing.assert_allclose(only(bridge).position_enu_m, (0.0, 0.0, 2.0), atol=1e-3)


def test_a_lost_fix_stops_new_global_positions_anchoring_a_vehicle_without_an_origin(clock: FakeClock) -> None:
    bridge = Bridge(BridgeSettings(reference=REF), clock=clock)
    frame = LocalFrame(*REF)
    v = Vehicle(4)
    bridge.ingest([v.heartbeat(), v.global_int(1000, *geodetic_e7(frame, (5.0, 0.0, 0.0)))], [ADDR] * 2, now_s=1000.0)
    assert only(bridge).position_enu_m == pytest.approx((5.0, 0.0, 0.0), abs=1e-2)
    bridge.ingest([v.global_int(1100, *geodetic_e7(frame, (900.0, 0.0, 0.0)), fix_type=0)], [ADDR], now_s=1000.1)  # fix lost: not taken
    info = only(bridge)
    assert info.position_enu_m == pytest.approx((5.0, 0.0, 0.0), abs=1e-2) and info.position_t_s == pytest.approx(1000.0)


# --- vehicles only: what HEARTBEAT says is not a vehicle is a component ---------------------------


def test_ground_stations_companions_and_gimbals_are_components_not_vehicles(bridge: Bridge) -> None:
    vehicle, companion, gimbal, gcs = Vehicle(1), Vehicle(1, 194), Vehicle(1, 154), Vehicle(255, 190)
    invalid = mavlink.MAV_AUTOPILOT_INVALID
    datagrams = [
        vehicle.heartbeat(),
        companion.pack(companion.mav.heartbeat_encode(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, invalid, 0, 0, mavlink.MAV_STATE_ACTIVE, 3)),
        gimbal.pack(gimbal.mav.heartbeat_encode(mavlink.MAV_TYPE_GIMBAL, invalid, 0, 0, mavlink.MAV_STATE_ACTIVE, 3)),
        gcs.pack(gcs.mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, invalid, 0, 0, mavlink.MAV_STATE_ACTIVE, 3)),
    ]
    bridge.ingest(datagrams, [ADDR] * 4, now_s=1000.0)
    assert [v.uid for v in bridge.vehicles()] == [f"1:1@{ADDR[0]}:{ADDR[1]}"]
    assert bridge.vehicle_count() == 1 and bridge.component_count() == 3
    kinds = {(c.sysid, c.compid): (c.kind.value, c.mav_type, c.autopilot) for c in bridge.components()}
    assert kinds == {
        (1, 154): ("gimbal", "MAV_TYPE_GIMBAL", "MAV_AUTOPILOT_INVALID"),
        (1, 194): ("companion", "MAV_TYPE_ONBOARD_CONTROLLER", "MAV_AUTOPILOT_INVALID"),
        (255, 190): ("ground_station", "MAV_TYPE_GCS", "MAV_AUTOPILOT_INVALID"),
    }
    with pytest.raises(UnknownVehicleError, match="not a vehicle: its HEARTBEAT says companion"):
        bridge.vehicle(f"1:194@{ADDR[0]}:{ADDR[1]}")
    assert sum(bridge.link_state_counts().values()) == 1 and bridge.stats()["components"] == 3


def test_component_kind_and_the_vehicle_mask_agree_on_every_type_and_autopilot() -> None:
    types = np.array(sorted(mavlink.enums["MAV_TYPE"]), dtype=float)
    autopilots = np.array(sorted(mavlink.enums["MAV_AUTOPILOT"]), dtype=float)
    t, a = (g.ravel() for g in np.meshgrid(types, autopilots))
    mask = vehicle_mask(t, a)
    kinds = [kind_of(x, y) for x, y in zip(t.tolist(), a.tolist(), strict=True)]
    assert [k is ComponentKind.VEHICLE for k in kinds] == mask.tolist()
    assert kind_of(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA) is ComponentKind.VEHICLE
    assert kind_of(mavlink.MAV_TYPE_SUBMARINE, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA) is ComponentKind.VEHICLE
    assert kind_of(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_INVALID) is ComponentKind.OTHER
    assert kind_of(math.nan, math.nan) is ComponentKind.UNKNOWN and vehicle_mask(np.array([math.nan]), np.array([math.nan]))[0]


def test_power_on_without_fix_then_fix_flight_and_an_in_flight_reboot_track_the_global_position(clock: FakeClock) -> None:
    """ArduPilot's life in one stream: powered on without a fix (0/0, then a 2-D fix), a 3-D fix, a
    flight with its local frame at the EKF origin, then a reboot in the air: its new local frame
    starts where it is, 40 m up. At every moment the bridge's position is the vehicle's own
    GLOBAL_POSITION_INT (within centimetres), or none while nothing trusted places it: never the old
    home under the new local frame (the 40 m jump a stale origin gives)."""
    bridge = Bridge(BridgeSettings(), clock=clock)
    frame_true = LocalFrame(*REF)
    v = Vehicle(1)
    t_ms, now = 1000, 1000.0

    def send(*datagrams: bytes) -> None:
        nonlocal t_ms, now
        bridge.ingest(list(datagrams), [ADDR] * len(datagrams), now_s=now)
        t_ms, now = t_ms + 100, now + 0.1

    for _ in range(5):
        send(v.heartbeat(), v.global_int(t_ms, 0, 0, 0, fix_type=0))
    send(v.global_int(t_ms, e7(REF[0] + 1e-3), e7(REF[1]), 0, fix_type=2))  # a 2-D fix: not trusted
    assert only(bridge).position_enu_m is None and bridge.frame is None
    errors = []
    for k in range(40):  # the flight: east at 2 m/s, climbing to 40 m
        enu = np.array([0.2 * k, 0.0, min(1.0 * k, 40.0)])
        gp = geodetic_e7(frame_true, tuple(enu))
        send(v.global_int(t_ms, *gp, rel_alt_mm=round(enu[2] * 1000)), v.local(t_ms, tuple(enu_to_ned(enu))))
        info = only(bridge)
        frame = bridge.frame
        assert frame is not None and info.position_enu_m is not None
        errors.append(np.linalg.norm(np.asarray(info.position_enu_m) - frame.to_enu_m(gp[0] * 1e-7, gp[1] * 1e-7, gp[2] * 1e-3)))
    # the reboot: time_boot_ms back to 0.5 s, the new local frame's origin where the vehicle is
    reboot_at = np.array([0.2 * 39, 0.0, 40.0])
    t_ms = 500
    for k in range(20):
        enu = reboot_at + np.array([0.2 * k, 0.0, 0.0])
        gp = geodetic_e7(frame_true, tuple(enu))
        send(v.global_int(t_ms, *gp, rel_alt_mm=0), v.local(t_ms, tuple(enu_to_ned(enu - reboot_at))))
        info = only(bridge)
        if info.position_enu_m is not None:
            frame = bridge.frame
            assert frame is not None
            errors.append(np.linalg.norm(np.asarray(info.position_enu_m) - frame.to_enu_m(gp[0] * 1e-7, gp[1] * 1e-7, gp[2] * 1e-3)))
    info = only(bridge)
    assert info.reboots == 1 and info.position_enu_m is not None and info.position_source == "local"
    assert len(errors) >= 55 and max(errors) < 0.05, max(errors)


def test_the_frame_learns_the_geoid_undulation_and_gps_accuracies_from_gps_raw_int(clock: FakeClock) -> None:
    """PX4 sends GPS_RAW_INT's alt_ellipsoid (MAVLink 2 extension): alt_ellipsoid - alt is the
    receiver's geoid undulation, which the frame needs for WGS-84 ellipsoid heights. Without a fix,
    without the extension (0) or with an impossible value, none is taken; the settings' one wins."""
    from service.bridge import tracks

    bridge = Bridge(BridgeSettings(), clock=clock)
    v = Vehicle(3)
    alt_mm = round(REF[2] * 1000)

    def gps(t_ms: int, fix: int, alt_ellipsoid_mm: int, h_acc_mm: int = 0) -> bytes:
        return v.pack(v.mav.gps_raw_int_encode(t_ms * 1000, fix, e7(REF[0]), e7(REF[1]), alt_mm, 100, 100, 0, 0, 10, alt_ellipsoid_mm, h_acc_mm, 900, 150))

    bridge.ingest([v.heartbeat(), gps(900, 1, alt_mm + 47_300)], [ADDR] * 2, now_s=1000.0)  # no fix: not taken
    bridge.ingest([gps(950, 3, alt_mm + 500_000)], [ADDR], now_s=1000.05)  # 500 m: no geoid is that far off
    bridge.ingest([gps(1000, 3, 0), v.global_int(1000, e7(REF[0]), e7(REF[1]), alt_mm, rel_alt_mm=0)], [ADDR] * 2, now_s=1000.1)  # no extension
    assert only(bridge).position_enu_m is not None  # placed: the frame is chosen
    frame = bridge.frame
    assert frame is not None and frame.geoid_undulation_m is None and frame.alt_wgs84_m is None
    bridge.ingest([gps(1100, 3, alt_mm + 47_300, 700)], [ADDR], now_s=1000.2)
    frame = bridge.frame
    assert frame is not None and frame.geoid_undulation_m is None  # learned in upkeep, not on the read path
    bridge.upkeep()
    frame = bridge.frame
    assert frame is not None and frame.geoid_undulation_m == pytest.approx(47.3) and frame.alt_wgs84_m == pytest.approx(REF[2] + 47.3)
    assert frame.geoid_source == "GPS_RAW_INT of 3:1"
    slot = next(iter(bridge.tracks.by_key.values())).slot
    row = bridge.store.latest[slot]
    assert (row[tracks.L_H_ACC_M], row[tracks.L_V_ACC_M], row[tracks.L_VEL_ACC_M_S]) == pytest.approx((0.7, 0.9, 0.15))
    configured = Bridge(BridgeSettings(reference=REF, geoid_undulation_m=46.0), clock=clock)
    configured.ingest([v.heartbeat(), gps(1200, 3, alt_mm + 47_300)], [ADDR] * 2, now_s=1000.3)
    assert configured.frame is not None and configured.frame.geoid_undulation_m == 46.0 and configured.frame.geoid_source == "settings"
    with pytest.raises(BridgeError, match="geoid_undulation_m"):
        BridgeSettings(geoid_undulation_m=200.0)
