"""The bridge downloads each vehicle's mission over real UDP, and refuses bad ones without harm.

The vehicles here are scripted MAVLink peers (pymavlink over a real socket) so that they can
misbehave: announce 65,535 items, send NaN or out-of-range items, or never answer."""

from __future__ import annotations

import math
import socket
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from service.bridge import missions as M  # noqa: N812
from service.bridge import params as M_PARAMS  # noqa: N812
from service.bridge.bridge import Bridge
from service.bridge.config import BridgeSettings
from service.bridge.missions import MissionState

WAIT_S = 15.0
HOME = (47.3977, 8.5456, 488.0)  # lat, lon deg, alt m AMSL
HOME_E7 = (round(HOME[0] * 1e7), round(HOME[1] * 1e7), round(HOME[2] * 1000))
REL = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT


def waypoint(seq: int, lat: float, lon: float, alt_m: float, command: int = mavlink.MAV_CMD_NAV_WAYPOINT) -> tuple:
    return (seq, REL, command, 0, 1, 0.0, 0.5, 0.0, math.nan, round(lat * 1e7), round(lon * 1e7), alt_m)


MISSION = [
    waypoint(0, 47.3977, 8.5456, 10.0, mavlink.MAV_CMD_NAV_TAKEOFF),
    waypoint(1, 47.3980, 8.5456, 20.0),
    waypoint(2, 47.3980, 8.5462, 20.0),
    waypoint(3, 47.3977, 8.5456, 0.0, mavlink.MAV_CMD_NAV_LAND),
]


class ScriptedVehicle:
    """A MAVLink vehicle on its own socket: heartbeats to the bridge, mission answers as scripted."""

    def __init__(
        self,
        sysid: int,
        target: tuple[str, int],
        items: list[tuple],
        count: int | None = None,
        answer: bool = True,
        params: dict[str, float] | None = None,
        autopilot: int = mavlink.MAV_AUTOPILOT_PX4,
    ) -> None:
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.target = target
        self.items = items
        self.count = len(items) if count is None else count
        self.answer = answer
        self.params = params or {}
        self.autopilot = autopilot
        self.acks: list[int] = []
        self.requests: list[str] = []
        self.current = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def send(self, msg: mavlink.MAVLink_message) -> None:
        self.sock.sendto(bytes(msg.pack(self.mav)), self.target)

    def _run(self) -> None:
        parser = mavlink.MAVLink(None)
        next_hb = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_hb:
                self.send(self.mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, self.autopilot, 0, 0, mavlink.MAV_STATE_STANDBY, 3))
                self.send(self.mav.mission_current_encode(self.current, len(self.items)))
                self.send(self.mav.home_position_encode(*HOME_E7, 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0))
                next_hb = now + 0.2
            try:
                data, addr = self.sock.recvfrom(65536)
            except TimeoutError:
                continue
            for msg in parser.parse_buffer(data) or []:
                self._on(msg.get_type(), msg, addr)

    def _on(self, kind: str, msg: mavlink.MAVLink_message, addr: tuple[str, int]) -> None:
        self.requests.append(kind)
        if kind == "MISSION_ACK":
            self.acks.append(msg.type)
        if kind == "PARAM_REQUEST_READ":
            name = msg.param_id.rstrip("\x00")
            self.requests.append(f"read {name}")
            if name in self.params:
                value = self.mav.param_value_encode(name.encode(), self.params[name], mavlink.MAV_PARAM_TYPE_REAL32, len(self.params), 0)
                self.sock.sendto(bytes(value.pack(self.mav)), addr)
        if not self.answer:
            return
        if kind == "MISSION_REQUEST_LIST":
            self.sock.sendto(bytes(self.mav.mission_count_encode(msg.get_srcSystem(), msg.get_srcComponent(), self.count, 0).pack(self.mav)), addr)
        elif kind == "MISSION_REQUEST_INT" and msg.seq < len(self.items):
            self.sock.sendto(bytes(self.mav.mission_item_int_encode(msg.get_srcSystem(), msg.get_srcComponent(), *self.items[msg.seq], 0).pack(self.mav)), addr)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.sock.close()


@pytest.fixture
def started() -> Iterator[tuple[Bridge, Callable[..., ScriptedVehicle]]]:
    made: list[ScriptedVehicle] = []
    with Bridge(BridgeSettings(listen=[("127.0.0.1", 0)])) as bridge:

        def vehicle(sysid: int, items: list[tuple], **kw: object) -> ScriptedVehicle:
            v = ScriptedVehicle(sysid, bridge.listen_addresses[0], items, **kw)  # type: ignore[arg-type]
            made.append(v)
            return v

        yield bridge, vehicle
        for v in made:
            v.close()


def uid_of(bridge: Bridge, sysid: int) -> str:
    return next(v.uid for v in bridge.vehicles() if v.sysid == sysid)


def wait_for(predicate: Callable[[], bool], what: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def state_of(bridge: Bridge, sysid: int) -> MissionState:
    vehicles = [v for v in bridge.vehicles() if v.sysid == sysid]
    return bridge.mission(vehicles[0].uid).state if vehicles else MissionState.UNKNOWN


def test_a_vehicles_mission_is_downloaded_and_acknowledged(started: tuple[Bridge, Callable[..., ScriptedVehicle]]) -> None:
    bridge, vehicle = started
    v = vehicle(1, MISSION)
    wait_for(lambda: state_of(bridge, 1) is MissionState.KNOWN, "the mission")
    m = bridge.mission(uid_of(bridge, 1))
    assert [(i.seq, i.command, i.frame) for i in m.items] == [(k, c, REL) for k, (_s, _f, c, *_r) in enumerate(MISSION)]
    assert m.items[1].x == pytest.approx(47.3980, abs=1e-7) and m.items[2].y == pytest.approx(8.5462, abs=1e-7) and m.items[2].z == 20.0
    assert m.current_seq == 0 and m.reason is None
    wait_for(lambda: v.acks == [mavlink.MAV_MISSION_ACCEPTED], "the bridge's ACK")
    assert v.requests.count("MISSION_REQUEST_INT") == len(MISSION)
    # placed in the shared frame (the first home): relative altitudes above home's AMSL altitude
    _m, enu = bridge.mission_enu(uid_of(bridge, 1))
    frame = bridge.frame
    assert frame is not None
    expected = [frame.to_enu_m(i.x, i.y, HOME[2] + i.z) for i in m.items]
    np.testing.assert_allclose(enu, expected, atol=1e-6)
    assert enu[1, 1] == pytest.approx(0.0003 * 111_200, rel=0.01) and enu[2, 2] == pytest.approx(20.0, abs=0.01)  # 33 m north, 20 m up


def test_a_changed_mission_is_downloaded_again(started: tuple[Bridge, Callable[..., ScriptedVehicle]]) -> None:
    bridge, vehicle = started
    v = vehicle(1, MISSION[:2])
    wait_for(lambda: state_of(bridge, 1) is MissionState.KNOWN, "the first mission")
    v.items = MISSION
    v.count = len(MISSION)  # MISSION_CURRENT's total now says 4
    wait_for(lambda: len(bridge.mission(uid_of(bridge, 1)).items) == len(MISSION), "the new mission")


@pytest.mark.parametrize(
    ("items", "count", "reason", "ack"),
    [
        (MISSION, 65_535, "65535 items", mavlink.MAV_MISSION_NO_SPACE),
        ([MISSION[0], waypoint(1, 47.398, 8.5456, math.nan)], None, "item 1 (MAV_CMD_NAV_WAYPOINT): not finite", mavlink.MAV_MISSION_INVALID),
        ([MISSION[0], waypoint(1, 95.0, 8.5456, 20.0)], None, "out of the WGS-84 range", mavlink.MAV_MISSION_INVALID),
    ],
    ids=["65535-items", "nan-altitude", "latitude-95"],
)
def test_a_bad_mission_is_refused_with_a_reason_and_the_other_vehicle_is_unaffected(
    started: tuple[Bridge, Callable[..., ScriptedVehicle]], items: list[tuple], count: int | None, reason: str, ack: int
) -> None:
    bridge, vehicle = started
    bad = vehicle(2, items, count=count)
    good = vehicle(3, MISSION)
    wait_for(lambda: state_of(bridge, 2) is MissionState.FAILED and state_of(bridge, 3) is MissionState.KNOWN, "both downloads to end")
    m = bridge.mission(uid_of(bridge, 2))
    assert m.items == () and m.reason is not None and reason in m.reason, m.reason
    wait_for(lambda: ack in bad.acks, "the refusal's ACK")
    assert len(bridge.mission(uid_of(bridge, 3)).items) == len(MISSION) and good.acks == [mavlink.MAV_MISSION_ACCEPTED]


def test_a_vehicle_that_never_answers_fails_after_bounded_retries_and_ingest_goes_on(
    started: tuple[Bridge, Callable[..., ScriptedVehicle]], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(M, "STEP_TIMEOUT_S", 0.3)
    bridge, vehicle = started
    silent = vehicle(4, MISSION, answer=False)
    vehicle(5, MISSION)
    wait_for(lambda: state_of(bridge, 4) is MissionState.FAILED, "the silent vehicle's download to fail")
    m = bridge.mission(uid_of(bridge, 4))
    assert m.reason is not None and "no answer: MISSION_COUNT not received" in m.reason
    assert silent.requests.count("MISSION_REQUEST_LIST") == M.STEP_RETRIES + 1
    before = next(v.messages for v in bridge.vehicles() if v.sysid == 5)
    wait_for(lambda: next(v.messages for v in bridge.vehicles() if v.sysid == 5) > before + 5, "vehicle 5's messages")
    assert state_of(bridge, 5) is MissionState.KNOWN


@pytest.mark.parametrize(
    ("autopilot", "answers", "expected", "asked"),
    [
        (mavlink.MAV_AUTOPILOT_PX4, {"MPC_XY_CRUISE": 7.5, "NAV_ACC_RAD": 2.0}, {"MPC_XY_CRUISE": 7.5, "NAV_ACC_RAD": 2.0}, "MPC_ACC_HOR"),
        (mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, {"WPNAV_SPEED": 1000.0, "WPNAV_RADIUS": 200.0}, {"MPC_XY_CRUISE": 10.0, "NAV_ACC_RAD": 2.0}, "WPNAV_ACCEL"),
    ],
    ids=["px4", "ardupilot-cm"],
)
def test_the_mission_parameters_are_read_by_name_and_unanswered_ones_asked_a_bounded_number_of_times(
    started: tuple[Bridge, Callable[..., ScriptedVehicle]], autopilot: int, answers: dict[str, float], expected: dict[str, float], asked: str
) -> None:
    bridge, vehicle = started
    v = vehicle(6, MISSION, params=answers, autopilot=autopilot)
    wait_for(lambda: any(x.sysid == 6 for x in bridge.vehicles()) and bridge.vehicle_params(uid_of(bridge, 6)) == expected, "the parameters")
    wait_for(lambda: v.requests.count(f"read {asked}") == M_PARAMS.READ_ROUNDS, "the unanswered one's last round")
    time.sleep(1.5 * M_PARAMS.READ_RETRY_S)
    assert v.requests.count(f"read {asked}") == M_PARAMS.READ_ROUNDS  # then no more
