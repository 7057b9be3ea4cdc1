"""Hostile and faulty MAVLink input at the bridge (issue 13): validation in the compiled apply pass,
sysid 0, a spoofed home, bounded vehicles, sources and message rate, upkeep that cannot be stopped
by one failure, vehicles read in isolation, and memory given back after vehicles come and go.

Frames are built by pymavlink; most tests feed :meth:`Bridge.ingest` on a fake clock, the last ones
send real UDP datagrams to a started bridge on loopback.
"""

from __future__ import annotations

import logging
import math
import os
import socket
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from service.bridge import tracks as T  # noqa: N812
from service.bridge.bridge import Bridge
from service.bridge.config import BridgeSettings, Limits
from service.bridge.vehicles import MIN_STORE_SLOTS
from service.bridge.view import LinkState, VehicleInfo
from service.metrics import Metrics
from service.settings import ServiceSettings
from tests.service.bridge.test_bridge import FakeClock
from trajcast.errors import BridgeError

REF = (47.397742, 8.545594, 488.0)
ADDR = ("10.0.0.1", 14550)
ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED | mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
INT32_MAX = 2_147_483_647
NAN = math.nan
WAIT_S = 10.0


class Vehicle:
    """One MAVLink system packing frames with pymavlink (ardupilotmega: common plus WIND)."""

    def __init__(self, sysid: int, compid: int = 1) -> None:
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)

    def pack(self, msg: mavlink.MAVLink_message) -> bytes:
        return bytes(msg.pack(self.mav))

    def heartbeat(self) -> bytes:
        return self.pack(self.mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, ARMED, 0, mavlink.MAV_STATE_ACTIVE, 3))

    def home(self, lat_e7: int, lon_e7: int, alt_mm: int, local_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> bytes:
        return self.pack(self.mav.home_position_encode(lat_e7, lon_e7, alt_mm, *local_ned, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0))

    def local(self, t_ms: int, ned: tuple[float, float, float], vel: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> bytes:
        return self.pack(self.mav.local_position_ned_encode(t_ms, *ned, *vel))

    def global_int(self, t_ms: int, lat_e7: int, lon_e7: int, alt_mm: int, rel_mm: int = 0, vel_cm_s: tuple[int, int, int] = (0, 0, 0)) -> bytes:
        return self.pack(self.mav.global_position_int_encode(t_ms, lat_e7, lon_e7, alt_mm, rel_mm, *vel_cm_s, 0))

    def setpoint(self, t_ms: int, ned: tuple[float, float, float], vel: tuple[float, float, float] = (0.0, 0.0, 0.0), mask: int = 0) -> bytes:
        return self.pack(self.mav.position_target_local_ned_encode(t_ms, mavlink.MAV_FRAME_LOCAL_NED, mask, *ned, *vel, 0.0, 0.0, 0.0, 0.0, 0.0))

    def wind_cov(self, t_us: int, ned: tuple[float, float, float], alt_m: float = 500.0) -> bytes:
        return self.pack(self.mav.wind_cov_encode(t_us, *ned, 0.0, 0.0, alt_m, 0.0, 0.0))

    def wind(self, direction_deg: float, speed: float, speed_z: float) -> bytes:
        return self.pack(self.mav.wind_encode(direction_deg, speed, speed_z))

    def attitude(self, t_ms: int, roll: float, pitch: float, yaw: float) -> bytes:
        return self.pack(self.mav.attitude_encode(t_ms, roll, pitch, yaw, 0.0, 0.0, 0.0))


def e7(deg: float) -> int:
    return round(deg * 1e7)


HOME = (e7(REF[0]), e7(REF[1]), round(REF[2] * 1000))


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def wait_until(predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(0.002)


def by_sysid(bridge: Bridge) -> dict[int, VehicleInfo]:
    return {v.sysid: v for v in bridge.vehicles()}


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def bridge(clock: FakeClock) -> Bridge:
    return Bridge(BridgeSettings(reference=REF), clock=clock)


# --- finding 1: one spoofed datagram and the shared frame ---------------------------------------------------------------
def test_spoofed_home_from_sysid_0_or_out_of_range_never_becomes_the_frame_and_upkeep_goes_on(clock: FakeClock) -> None:
    """No reference configured: HEARTBEAT + HOME_POSITION at lat = lon = 2**31 - 1 from sysid 0 and
    from sysid 1, and a 0/0 home from sysid 2, all before the frame is chosen. Reading never fails,
    none of them is a frame, the real vehicle's home is, and upkeep still drops silent vehicles."""
    bridge = Bridge(BridgeSettings(drop_after_s=10.0), clock=clock)
    zero, far, null = Vehicle(0), Vehicle(1), Vehicle(2)
    bridge.ingest([zero.heartbeat(), zero.home(INT32_MAX, INT32_MAX, 0)], [ADDR] * 2)
    assert bridge.vehicles() == [] and bridge.frame is None
    assert bridge.rejected_totals()["bad_sysid"] == 2
    bridge.ingest([far.heartbeat(), far.home(INT32_MAX, INT32_MAX, 0), null.heartbeat(), null.home(0, 0, 0)], [ADDR] * 4)
    infos = by_sysid(bridge)  # answered, no ValueError
    assert infos[1].rejected == {"out_of_range": 1} and infos[2].rejected == {"zero_position": 1}
    assert infos[1].messages == 1 and infos[1].invalid_reason is None  # the heartbeat only
    bridge.upkeep()
    assert bridge.frame is None and bridge.counters.upkeep_errors == 0
    # a real vehicle, from another address, with a real home: its home is the frame
    real = Vehicle(3)
    clock.t_s = 1005.0
    bridge.ingest([real.heartbeat(), real.home(*HOME), real.local(5000, (10.0, 0.0, -20.0))], [("10.0.0.2", 14550)] * 3)
    bridge.upkeep()
    assert bridge.frame is not None
    assert (bridge.frame.lat_deg, bridge.frame.lon_deg, bridge.frame.alt_m) == pytest.approx((HOME[0] * 1e-7, HOME[1] * 1e-7, HOME[2] * 1e-3))
    np.testing.assert_allclose(by_sysid(bridge)[3].position_enu_m, [0.0, 10.0, 20.0], atol=1e-6)
    # the spoofers fall silent: dropped; the real one, still sending, stays
    clock.t_s = 1012.0
    bridge.ingest([real.heartbeat()], [("10.0.0.2", 14550)])
    bridge.upkeep()
    assert sorted(by_sysid(bridge)) == [3] and bridge.counters.vehicles_dropped == 2


def test_a_home_the_frame_refuses_is_passed_over_not_adopted(clock: FakeClock) -> None:
    """Defensive: were an impossible home to reach the store (validation bypassed by writing it
    there), _ensure_frame passes over it and takes the next vehicle's; nothing raises."""
    bridge = Bridge(BridgeSettings(), clock=clock)
    bad, good = Vehicle(1), Vehicle(2)
    bridge.ingest([bad.heartbeat(), bad.home(*HOME)], [("10.0.0.1", 1)] * 2)
    bridge.ingest([good.heartbeat(), good.home(*HOME), good.local(1000, (1.0, 2.0, -3.0))], [("10.0.0.2", 1)] * 3)
    slot = next(t.slot for t in bridge.tracks.by_key.values() if t.sysid == 1)
    bridge.store.latest[slot, T.L_HOME_LAT] = 214.7483647  # what the int32 maximum would have been
    infos = by_sysid(bridge)
    assert bridge.frame is not None and bridge.frame.lat_deg == pytest.approx(REF[0], abs=1e-7)
    assert infos[2].position_enu_m is not None and infos[2].invalid_reason is None


# --- finding 2: one vehicle, one bad value ------------------------------------------------------------------------------
BAD_MESSAGES: list[tuple[str, Callable[[Vehicle], bytes], str]] = [
    ("local x NaN", lambda v: v.local(2000, (NAN, 0.0, -10.0)), "non_finite"),
    ("local vz inf", lambda v: v.local(2000, (0.0, 0.0, -10.0), (0.0, 0.0, math.inf)), "non_finite"),
    ("local 1e38", lambda v: v.local(2000, (1e38, 0.0, -10.0)), "out_of_range"),
    ("local 200 km", lambda v: v.local(2000, (0.0, 200_000.0, -10.0)), "out_of_range"),
    ("local 120 m/s", lambda v: v.local(2000, (0.0, 0.0, -10.0), (100.0, 70.0, 0.0)), "out_of_range"),
    ("local z 20 km down", lambda v: v.local(2000, (0.0, 0.0, 20_000.0)), "out_of_range"),
    ("global -2 km AMSL", lambda v: v.global_int(2000, e7(47.4), e7(8.5), -2_000_000), "out_of_range"),
    ("global 20 km AMSL", lambda v: v.global_int(2000, e7(47.4), e7(8.5), 20_000_000), "out_of_range"),
    ("global lat 91", lambda v: v.global_int(2000, e7(91.0), e7(8.5), 500_000), "out_of_range"),
    ("global lon int32 max", lambda v: v.global_int(2000, e7(47.4), INT32_MAX, 500_000), "out_of_range"),
    ("global 0/0", lambda v: v.global_int(2000, 0, 0, 500_000), "zero_position"),
    ("global 300 m/s", lambda v: v.global_int(2000, e7(47.4), e7(8.5), 500_000, vel_cm_s=(30_000, 0, 0)), "out_of_range"),
    ("setpoint x NaN used", lambda v: v.setpoint(2000, (NAN, 0.0, -10.0)), "non_finite"),
    ("setpoint vx 1e38 used", lambda v: v.setpoint(2000, (0.0, 0.0, -10.0), (1e38, 0.0, 0.0)), "out_of_range"),
    ("wind_cov NaN", lambda v: v.wind_cov(2_000_000, (NAN, 1.0, 0.0)), "non_finite"),
    ("wind_cov 80 m/s", lambda v: v.wind_cov(2_000_000, (80.0, 0.0, 0.0)), "out_of_range"),
    ("wind_cov alt -2 km", lambda v: v.wind_cov(2_000_000, (1.0, 0.0, 0.0), alt_m=-2000.0), "out_of_range"),
    ("wind NaN", lambda v: v.wind(NAN, 5.0, 0.0), "non_finite"),
    ("wind 1e38", lambda v: v.wind(90.0, 1e38, 0.0), "out_of_range"),
    ("attitude inf", lambda v: v.attitude(2000, 0.0, math.inf, 0.0), "non_finite"),
    ("home alt -2 km", lambda v: v.home(HOME[0], HOME[1], -2_000_000), "out_of_range"),
    ("home local NaN", lambda v: v.home(*HOME, local_ned=(NAN, 0.0, 0.0)), "non_finite"),
    ("home 0/0", lambda v: v.home(0, 0, 488_000), "zero_position"),
]


@pytest.mark.parametrize(("case", "make", "reason"), BAD_MESSAGES, ids=[c for c, _, _ in BAD_MESSAGES])
def test_a_bad_value_is_rejected_counted_and_changes_nothing(
    bridge: Bridge, clock: FakeClock, case: str, make: Callable[[Vehicle], bytes], reason: str
) -> None:
    v = Vehicle(4)
    good = [v.heartbeat(), v.home(*HOME), v.local(1000, (5.0, 6.0, -7.0)), v.setpoint(1000, (5.0, 6.0, -9.0)), v.wind_cov(1_000_000, (1.0, 2.0, 0.0))]
    bridge.ingest(good, [ADDR] * len(good), now_s=1000.0)
    before = bridge.vehicles()[0]
    hist_before = bridge.history(before.uid, 5.0, 0.5)
    clock.t_s = 1001.0
    bridge.ingest([make(v)], [ADDR], now_s=1001.0)
    after = bridge.vehicles()[0]
    assert after.rejected == {reason: 1}, case
    assert bridge.rejected_totals()[reason] == 1
    # nothing a reader sees moved: not even its last-message time (it does not look more alive)
    assert after.messages == before.messages and after.data_age_s == pytest.approx(before.data_age_s + 1.0)
    for name in ("position_enu_m", "velocity_enu_m_s", "position_t_s", "setpoint_enu_m", "wind_enu_m_s", "reboots", "out_of_order"):
        assert getattr(after, name) == getattr(before, name), name
    hist_after = bridge.history(after.uid, 5.0, 0.5)
    np.testing.assert_array_equal(hist_after.pos_enu_m, hist_before.pos_enu_m)
    assert np.all(np.isfinite(hist_after.pos_enu_m)) and np.all(np.isfinite(hist_after.wind_enu_m_s))


def test_ignored_setpoint_axes_may_be_nan_and_used_ones_are_checked(bridge: Bridge) -> None:
    """POSITION_TARGET_LOCAL_NED: NaN is legal on the axes type_mask ignores (MAVLink's convention),
    and those keep today's meaning (NaN position, zero velocity); used axes must be valid."""
    v = Vehicle(5)
    x_ignored, z_ignored, vel_ignored = 1, 4, 8 | 16 | 32
    bridge.ingest(
        [
            v.heartbeat(),
            v.home(*HOME),
            v.local(1000, (0.0, 0.0, -5.0)),
            v.setpoint(1000, (NAN, 2.0, NAN), (NAN, NAN, NAN), mask=x_ignored | z_ignored | vel_ignored),
        ],
        [ADDR] * 4,
        now_s=1000.0,
    )
    info = bridge.vehicles()[0]
    assert info.rejected == {}
    sp = np.array(info.setpoint_enu_m)
    assert sp[0] == pytest.approx(2.0) and math.isnan(sp[1]) and math.isnan(sp[2])  # ENU east = NED y; NED x, z ignored
    assert info.setpoint_velocity_enu_m_s == (0.0, 0.0, 0.0)
    bridge.ingest([v.setpoint(1100, (NAN, 2.0, NAN), mask=x_ignored)], [ADDR], now_s=1000.1)  # z used but NaN
    assert bridge.vehicles()[0].rejected == {"non_finite": 1}


def test_a_vehicle_that_sends_only_rejected_messages_never_looks_alive_and_is_dropped(clock: FakeClock) -> None:
    bridge = Bridge(BridgeSettings(reference=REF, drop_after_s=10.0), clock=clock)
    v = Vehicle(6)
    for k in range(15):
        clock.t_s = 1000.0 + k
        bridge.ingest([v.local(1000 * k, (NAN, 0.0, 0.0)), v.global_int(1000 * k, 0, 0, 0)], [ADDR] * 2)
        if k < 10:
            info = bridge.vehicles()[0]
            assert info.link_state is LinkState.NO_HEARTBEAT and info.messages == 0 and info.position_enu_m is None
            assert info.data_age_s == pytest.approx(k)  # from when it was first heard; rejected ones do not refresh it
        bridge.upkeep()
    # dropped 10 s after it first appeared although it kept sending; back as a new track, dropped again
    assert bridge.counters.vehicles_dropped == 1 and len(bridge.vehicles()) == 1


def test_sample_times_from_the_future_are_rejected_and_a_clock_jump_for_good_is_realigned(bridge: Bridge, clock: FakeClock) -> None:
    """One LOCAL_POSITION_NED whose time_boot_ms is 1000 s ahead: rejected (time), the vehicle's clock
    offset untouched. A vehicle whose clock jumps for good is realigned after AHEAD_RESYNC_S, as a
    reboot, and its samples then accepted. A reboot (time going back) is still handled as before."""
    v = Vehicle(7)
    bridge.ingest([v.home(*HOME)], [ADDR], now_s=999.0)
    for k in range(5):
        bridge.ingest([v.local(10_000 + 100 * k, (float(k), 0.0, -5.0))], [ADDR], now_s=1000.0 + 0.1 * k)
    bridge.ingest([v.local(1_010_000, (99.0, 0.0, -5.0))], [ADDR], now_s=1000.5)
    bridge.ingest([v.local(10_500, (5.0, 0.0, -5.0))], [ADDR], now_s=1000.5)
    info = bridge.vehicles()[0]
    assert info.rejected == {"time": 1} and info.reboots == 0
    assert info.position_t_s == pytest.approx(1000.5) and info.position_enu_m[1] == pytest.approx(5.0)
    # the clock jumps 100 s ahead and stays there: rejected for AHEAD_RESYNC_S, then realigned
    t_ms, now, accepted_at = 110_600, 1000.6, None
    while now < 1000.6 + T.AHEAD_RESYNC_S + 1.0:
        bridge.ingest([v.local(t_ms, (6.0, 0.0, -5.0))], [ADDR], now_s=now)
        if accepted_at is None and bridge.vehicles()[0].position_t_s == pytest.approx(now):
            accepted_at = now
        t_ms, now = t_ms + 100, now + 0.1
    info = bridge.vehicles()[0]
    assert accepted_at is not None and accepted_at - 1000.6 == pytest.approx(T.AHEAD_RESYNC_S, abs=0.11)
    assert info.reboots == 1 and abs(info.rejected["time"] - (1 + round(T.AHEAD_RESYNC_S / 0.1))) <= 1
    # a reboot: time_boot_ms back to 0.5 s, accepted and counted as before; placed again by its new home
    bridge.ingest([v.local(500, (7.0, 0.0, -5.0))], [ADDR], now_s=now)
    assert bridge.vehicles()[0].position_enu_m is None
    bridge.ingest([v.home(*HOME)], [ADDR], now_s=now)
    info = bridge.vehicles()[0]
    assert info.reboots == 2 and info.position_t_s == pytest.approx(now) and info.position_enu_m[1] == pytest.approx(7.0)
    h = bridge.history(info.uid, 100.0, 0.1)
    assert np.all(np.diff(h.t_s) > 0) and np.all(np.isfinite(h.pos_enu_m))


# --- isolation: upkeep and reading ------------------------------------------------------------------------------------------
def test_a_failing_upkeep_step_does_not_skip_the_others(clock: FakeClock, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture) -> None:
    """Fault injection: the frame step raises in every upkeep; silent vehicles are still dropped,
    the failure is counted each time and logged once per REJECT_LOG_PERIOD_S."""
    bridge = Bridge(BridgeSettings(drop_after_s=10.0), clock=clock)
    bridge.ingest([Vehicle(1).heartbeat()], [ADDR])

    def broken(s: int | None) -> None:
        raise RuntimeError("injected")

    monkeypatch.setattr(bridge.view, "ensure_frame", broken)
    with caplog.at_level(logging.ERROR, logger="service.bridge.bridge"):
        for k in range(5):
            clock.t_s = 1000.0 + 3.0 * k
            bridge.upkeep()
    assert bridge.vehicles() == [] and bridge.counters.vehicles_dropped == 1
    assert bridge.counters.upkeep_errors == 5
    assert sum("step frame failed" in r.getMessage() for r in caplog.records) == 2  # t = 1000 and 1012


def test_one_vehicle_that_cannot_be_read_does_not_fail_the_list(bridge: Bridge, monkeypatch: pytest.MonkeyPatch) -> None:
    a, b = Vehicle(1), Vehicle(2)
    bridge.ingest([a.heartbeat(), a.home(*HOME), a.local(1000, (1.0, 0.0, -2.0))], [("10.0.0.1", 1)] * 3, now_s=1000.0)
    bridge.ingest([b.heartbeat(), b.home(*HOME), b.local(1000, (2.0, 0.0, -2.0))], [("10.0.0.2", 1)] * 3, now_s=1000.0)
    broken_slot = next(t.slot for t in bridge.tracks.by_key.values() if t.sysid == 2)
    real = bridge.view.positions

    def positions(track: Any) -> Any:  # fault injection for one vehicle
        if track.slot == broken_slot:
            raise FloatingPointError("injected")
        return real(track)

    monkeypatch.setattr(bridge.view, "positions", positions)
    infos = by_sysid(bridge)
    assert infos[1].invalid_reason is None and infos[1].position_enu_m is not None
    assert infos[2].invalid_reason == "FloatingPointError: injected" and infos[2].position_enu_m is None
    assert infos[2].link_state is LinkState.LIVE and infos[2].messages == 3
    assert bridge.vehicle(infos[2].uid).invalid_reason is not None
    with pytest.raises(BridgeError, match="cannot be read"):
        bridge.history(infos[2].uid, 1.0, 0.1)
    assert bridge.history(infos[1].uid, 1.0, 0.1).pos_enu_m.shape == (1, 3)


# --- finding 3: bounds ------------------------------------------------------------------------------------------------------
def test_vehicles_are_bounded_per_source_and_in_total_and_refusals_counted(clock: FakeClock) -> None:
    bridge = Bridge(BridgeSettings(reference=REF, drop_after_s=10.0, max_vehicles=300, max_vehicles_per_source=256), clock=clock)
    one_port = [Vehicle(s, c).heartbeat() for s in range(1, 256) for c in range(1, 33)]  # 8,160 ids from one address
    bridge.ingest(one_port, [ADDR] * len(one_port))
    st = bridge.stats()
    assert st["vehicles"] == 256 and st["bridge"]["vehicles_refused"]["max_per_source"] == 8160 - 256
    assert st["rejected"]["vehicle_refused"] == 8160 - 256
    others = [Vehicle(s).heartbeat() for s in range(1, 101)]
    bridge.ingest(others, [("10.0.0.2", 1)] * 50 + [("10.0.0.3", 1)] * 50)
    st = bridge.stats()
    assert st["vehicles"] == 300 and st["bridge"]["vehicles_refused"]["max_vehicles"] == 56
    # the tracked ones work as usual; once the flood is dropped, new ones are accepted again
    clock.t_s = 1005.0
    keep = Vehicle(1)
    bridge.ingest([keep.heartbeat(), keep.global_int(5000, e7(47.4), e7(8.5), 500_000)], [("10.0.0.2", 1)] * 2)
    clock.t_s = 1011.0
    bridge.upkeep()
    assert [v.uid for v in bridge.vehicles()] == ["1:1@10.0.0.2:1"]
    bridge.ingest([Vehicle(9).heartbeat()], [("10.0.0.9", 1)])
    assert len(bridge.vehicles()) == 2


def test_message_rate_is_limited_per_source(clock: FakeClock) -> None:
    bridge = Bridge(BridgeSettings(reference=REF, rate_per_source_msg_s=100.0, burst_per_source_msgs=50.0), clock=clock)
    loud, quiet = Vehicle(1), Vehicle(2)
    bridge.ingest([loud.heartbeat()] * 80 + [quiet.heartbeat()] * 10, [("10.0.0.1", 1)] * 80 + [("10.0.0.2", 1)] * 10, now_s=1000.0)
    infos = by_sysid(bridge)
    assert (infos[1].messages, infos[2].messages) == (50, 10)
    assert bridge.rejected_totals()["rate_limited"] == 30 and bridge.counters.rate_limited_datagrams == 30
    bridge.ingest([loud.heartbeat()] * 40, [("10.0.0.1", 1)] * 40, now_s=1000.2)  # 0.2 s: 20 more tokens
    assert by_sysid(bridge)[1].messages == 70 and bridge.rejected_totals()["rate_limited"] == 50
    bridge.ingest([loud.heartbeat()] * 50, [("10.0.0.1", 1)] * 50, now_s=1010.0)  # refilled to the burst, not beyond
    assert by_sysid(bridge)[1].messages == 120


def test_source_addresses_are_bounded_and_idle_ones_forgotten(clock: FakeClock) -> None:
    bridge = Bridge(BridgeSettings(reference=REF, drop_after_s=10.0, max_sources=3), clock=clock)
    junk = b"\x00" * 40
    bridge.ingest([junk, junk, junk, Vehicle(4).heartbeat()], [("10.0.0.1", 1), ("10.0.0.2", 1), ("10.0.0.3", 1), ("10.0.0.4", 1)])
    assert bridge.vehicles() == [] and bridge.counters.sources_refused == 1 and bridge.stats()["sources"] == 3
    clock.t_s = 1011.0
    bridge.upkeep()
    assert bridge.stats()["sources"] == 0 and bridge.counters.sources_forgotten == 3
    bridge.ingest([Vehicle(4).heartbeat()], [("10.0.0.4", 1)])
    assert [v.sysid for v in bridge.vehicles()] == [4]


def test_settings_carry_the_limits_to_the_bridge() -> None:
    s = ServiceSettings(
        auth=False,
        mavlink=["udpin:127.0.0.1:0"],
        mavlink_max_vehicles=50,
        mavlink_max_vehicles_per_source=5,
        mavlink_rate_per_source_msg_s=300.0,
        mavlink_alt_min_m=-100.0,
        mavlink_alt_max_m=3000.0,
        mavlink_wind_max_m_s=30.0,
    )
    b = s.bridge_settings()
    assert (b.max_vehicles, b.max_vehicles_per_source, b.rate_per_source_msg_s, b.burst_per_source_msgs) == (50, 5, 300.0, 20_000.0)
    assert (b.limits.alt_min_m, b.limits.alt_max_m, b.limits.wind_max_m_s, b.limits.speed_max_m_s) == (-100.0, 3000.0, 30.0, 100.0)
    with pytest.raises(ValueError, match="mavlink_alt_min_m"):
        ServiceSettings(auth=False, mavlink_alt_min_m=100.0, mavlink_alt_max_m=50.0)
    with pytest.raises(ValueError, match="mavlink_max_vehicles_per_source"):
        ServiceSettings(auth=False, mavlink_max_vehicles=10, mavlink_max_vehicles_per_source=20)
    with pytest.raises(BridgeError, match="max_vehicles_per_source"):
        BridgeSettings(max_vehicles=10, max_vehicles_per_source=11)
    with pytest.raises(BridgeError, match="alt_min_m"):
        Limits(alt_min_m=10.0, alt_max_m=0.0)


def test_metrics_expose_rejections_and_refusals_by_reason(bridge: Bridge) -> None:
    v = Vehicle(1)
    bridge.ingest([v.heartbeat(), v.local(1000, (NAN, 0.0, 0.0)), Vehicle(0).heartbeat()], [ADDR] * 3, now_s=1000.0)
    m = Metrics()
    m.update_bridge(bridge)
    text = m.render().decode()
    assert 'trajcast_mavlink_rejected_total{reason="non_finite"} 1.0' in text
    assert 'trajcast_mavlink_rejected_total{reason="bad_sysid"} 1.0' in text
    assert 'trajcast_mavlink_rejected_total{reason="rate_limited"} 0.0' in text
    assert 'trajcast_vehicles_refused_total{reason="max_per_source"} 0.0' in text


def test_rejections_are_logged_from_upkeep_at_a_bounded_rate(bridge: Bridge, clock: FakeClock, caplog: pytest.LogCaptureFixture) -> None:
    v = Vehicle(3)
    with caplog.at_level(logging.WARNING, logger="service.bridge.bridge"):
        for k in range(40):  # 20 s, 2 NaN positions per 0.5 s upkeep
            clock.t_s = 1000.0 + 0.5 * k
            bridge.ingest([v.local(1000 + k, (NAN, 0.0, 0.0)), v.local(1000 + k, (0.0, 0.0, 1e9))], [ADDR] * 2)
            bridge.upkeep()
    lines = [r.getMessage() for r in caplog.records if "messages rejected since last reported" in r.getMessage()]
    assert len(lines) == 2  # t = 1000 and 1010
    assert "non_finite 1" in lines[0] and "out_of_range 1" in lines[0]
    assert "non_finite 20" in lines[1] and "out_of_range 20" in lines[1]  # t = 1000.5 .. 1010, summed


# --- memory of dropped vehicles -------------------------------------------------------------------------------------------
def test_memory_of_dropped_vehicles_is_released_after_10000_ids_come_and_go(clock: FakeClock) -> None:
    """10 waves of 1,000 vehicles (4 ports x 250 sysids, a new compid each wave), each dropped by
    upkeep before the next: the store returns to its minimum and RSS to about where it started,
    far below what the peak held (without release the store kept its 1,024 slots, ~120 MB)."""
    bridge = Bridge(BridgeSettings(drop_after_s=10.0), clock=clock)
    bridge.ingest([Vehicle(1).heartbeat()], [ADDR])  # kernels loaded, one vehicle come and gone
    clock.t_s += 20.0
    bridge.upkeep()
    before = rss_mb()
    peak_store = 0
    for wave in range(10):
        datagrams = [Vehicle(s, 1 + wave).heartbeat() for _ in range(4) for s in range(1, 251)]
        addresses = [("127.0.0.1", 41_000 + 10 * wave + p) for p in range(4) for _ in range(250)]
        bridge.ingest(datagrams, addresses)
        # read in full once (wave 0), then counted: reading 1,000 vehicles with no shared frame takes ~4 s a time
        assert (len(bridge.vehicles()) if wave == 0 else bridge.vehicle_count()) == 1000
        peak_store = max(peak_store, bridge.store.nbytes)
        clock.t_s += 20.0
        bridge.upkeep()
        assert bridge.vehicles() == [] and bridge.stats()["sources"] == 0
    after = rss_mb()
    assert bridge.counters.vehicles_seen == 10_001 and bridge.store.capacity == MIN_STORE_SLOTS
    assert len(bridge.view._origins) == 0 and len(bridge.tracks._systems) == 0
    assert peak_store > 100 * 2**20
    assert after - before < 60.0, (before, after)
    assert after - before < peak_store / 2**20 / 2, (before, after, peak_store)


def test_compaction_keeps_live_vehicles_intact(clock: FakeClock) -> None:
    """Vehicles in high slots are moved into the holes of dropped ones: their state, rings, caches
    and rejection counts come along, and they keep updating."""
    bridge = Bridge(BridgeSettings(reference=REF, drop_after_s=10.0), clock=clock)
    vs = [Vehicle(s) for s in range(1, 201)]
    bridge.ingest([v.heartbeat() for v in vs], [ADDR] * 200)
    keep = vs[150:]  # the last 50, in slots 150..199
    clock.t_s = 1005.0
    bridge.ingest([d for v in keep for d in (v.home(*HOME), v.local(1000, (0.0, 0.0, -10.0)))], [ADDR] * 100)
    clock.t_s = 1005.1
    bridge.ingest([d for k, v in enumerate(keep) for d in (v.local(1100, (float(k), 1.0, -10.0)), v.local(1200, (NAN, 0.0, 0.0)))], [ADDR] * 100)
    before = {v.sysid: v for v in bridge.vehicles() if v.sysid > 150}
    clock.t_s = 1012.0
    bridge.upkeep()
    assert bridge.store.capacity == MIN_STORE_SLOTS and sorted(t.slot for t in bridge.tracks.by_key.values()) == list(range(50))
    after = by_sysid(bridge)
    assert sorted(after) == sorted(before)
    for sysid, info in after.items():
        assert info.position_enu_m == before[sysid].position_enu_m and info.rejected == {"non_finite": 1}
        assert bridge.history(info.uid, 1.0, 0.1).pos_enu_m.shape == (2, 3)
    v = keep[0]
    bridge.ingest([v.local(1300, (0.0, 2.0, -10.0))], [ADDR])
    np.testing.assert_allclose(by_sysid(bridge)[151].position_enu_m, [2.0, 0.0, 10.0], atol=1e-6)


# --- over real UDP ----------------------------------------------------------------------------------------------------------
def test_started_bridge_over_udp_survives_spoofed_homes_bad_values_and_an_id_flood() -> None:
    """A started bridge (its own receive and upkeep threads): the spoofed homes of finding 1, a NaN
    position, and 8,160 heartbeat-only ids from one port arrive over loopback UDP before a real
    vehicle. The real vehicle's home is the frame, its position is right, at most 256 ids of the
    flood are tracked, and everything rejected is counted."""
    settings = BridgeSettings(listen=[("127.0.0.1", 0)], receivers=1)
    with Bridge(settings) as bridge, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as hostile, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as real_sock:
        target = bridge.listen_addresses[0]
        hostile.bind(("127.0.0.1", 0))
        real_sock.bind(("127.0.0.1", 0))
        zero, far, null, nan = Vehicle(0), Vehicle(1), Vehicle(2), Vehicle(3)
        spoof = [zero.heartbeat(), zero.home(INT32_MAX, INT32_MAX, 0), far.heartbeat(), far.home(INT32_MAX, INT32_MAX, 0)]
        spoof += [null.heartbeat(), null.home(0, 0, 0), nan.heartbeat(), nan.local(1000, (NAN, 0.0, 0.0))]
        flood = [Vehicle(s, c).heartbeat() for s in range(1, 256) for c in range(100, 132)]
        sent = 0
        for k, d in enumerate(spoof + flood):
            hostile.sendto(d, target)
            sent += 1
            if k % 500 == 0:  # paced a little: the point is the bridge's bounds, not the kernel's buffer
                wait_until(lambda n=sent: bridge.counters.datagrams >= n, WAIT_S, "the bridge to read the datagrams")
        wait_until(lambda: bridge.counters.datagrams >= sent, WAIT_S, "the flood to be read")
        real = Vehicle(42)
        for d in (real.heartbeat(), real.home(*HOME), real.local(1000, (3.0, 4.0, -5.0))):
            real_sock.sendto(d, target)
        wait_until(lambda: any(v.sysid == 42 and v.position_enu_m is not None for v in bridge.vehicles()), WAIT_S, "the real vehicle")
        infos = bridge.vehicles()
        st = bridge.stats()
        assert len(infos) == 257 and st["bridge"]["vehicles_refused"]["max_per_source"] == 8160 + 3 - 256
        assert st["rejected"]["bad_sysid"] == 2 and st["rejected"]["out_of_range"] == 1
        assert st["rejected"]["zero_position"] == 1 and st["rejected"]["non_finite"] == 1
        frame = bridge.frame
        assert frame is not None and frame.lat_deg == pytest.approx(REF[0], abs=1e-7)
        real_info = next(v for v in infos if v.sysid == 42)
        want = frame.to_enu_m(HOME[0] * 1e-7, HOME[1] * 1e-7, HOME[2] * 1e-3) + np.array([4.0, 3.0, 5.0])
        np.testing.assert_allclose(real_info.position_enu_m, want, atol=1e-6)
        assert all(v.invalid_reason is None for v in infos) and bridge.counters.upkeep_errors == 0


def test_trajcast_bridge_options_set_the_limits(capsys: pytest.CaptureFixture[str]) -> None:
    from trajcast.cli import build_parser
    from trajcast.cli.live import bridge_settings_from_args

    parser = build_parser()
    default = bridge_settings_from_args(parser.parse_args(["bridge", "--no-record"]))
    assert (default.max_vehicles, default.max_vehicles_per_source, default.rate_per_source_msg_s) == (2000, 256, 20_000.0)
    args = parser.parse_args(["bridge", "--no-record", "--max-vehicles", "10", "--rate-per-source", "500"])
    s = bridge_settings_from_args(args)
    assert (s.max_vehicles, s.max_vehicles_per_source, s.rate_per_source_msg_s, s.burst_per_source_msgs) == (10, 10, 500.0, 500.0)
    with pytest.raises(SystemExit):
        parser.parse_args(["bridge", "--max-vehicles", "0"])
    assert "--max-vehicles: must be in 1..100000" in capsys.readouterr().err
