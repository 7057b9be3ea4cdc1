"""A real ArduPilot telemetry log replayed into the bridge, byte for byte as it was received.

``../shared/logs/ardupilot/ardusub_00025.tlog`` (Blue Robotics, MIT; see ../shared/logs/README.md):
an ArduSub vehicle (system 1) that never had a GPS fix (GPS_RAW_INT fix_type 0, GLOBAL_POSITION_INT
at 0/0 for all of its 245 s), its companion computer (1:194) and a ground station (255:240) mixed in.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from pymavlink import mavutil

from service.bridge.bridge import Bridge
from service.bridge.components import ComponentKind
from service.bridge.config import BridgeSettings
from service.bridge.view import LinkState

ADDR = ("192.168.2.2", 14550)
BATCH_S = 0.5  # datagrams received within this of each other are ingested together


def replay(bridge: Bridge, path: Path) -> int:
    """Every message of the log as the datagram it came in, at its receive time; returns how many."""
    log = mavutil.mavlink_connection(str(path), dialect="ardupilotmega", robust_parsing=True)
    batch: list[bytes] = []
    t0 = None
    n = 0
    while (msg := log.recv_match()) is not None:
        if msg.get_type() == "BAD_DATA":
            continue
        t = float(msg._timestamp)
        if t0 is not None and t - t0 > BATCH_S:
            bridge.ingest(batch, [ADDR] * len(batch), now_s=t0)
            batch = []
        if not batch:
            t0 = t
        batch.append(bytes(msg.get_msgbuf()))
        n += 1
    if batch and t0 is not None:
        bridge.ingest(batch, [ADDR] * len(batch), now_s=t0)
    return n


@pytest.fixture(scope="module")
def ardusub(shared_logs: Path) -> tuple[Bridge, int]:
    path = shared_logs / "ardupilot" / "ardusub_00025.tlog"
    if not path.is_file():
        pytest.skip(f"{path} is absent")
    clock_t = [0.0]
    bridge = Bridge(BridgeSettings(drop_after_s=1e9), clock=lambda: clock_t[0])
    n = replay(bridge, path)
    clock_t[0] = bridge.store.latest[: bridge.tracks.slots_used, 1].max()  # the last message's receive time
    return bridge, n


def test_only_the_vehicle_is_listed_its_companion_and_ground_station_are_components(ardusub: tuple[Bridge, int]) -> None:
    bridge, n = ardusub
    assert n > 30_000  # the whole log went in
    (vehicle,) = bridge.vehicles()
    assert (vehicle.sysid, vehicle.compid, vehicle.mav_type, vehicle.mode) == (1, 1, 12, "MANUAL")  # MAV_TYPE_SUBMARINE
    assert vehicle.link_state is LinkState.LIVE
    kinds = {(c.sysid, c.compid): c.kind for c in bridge.components()}
    assert kinds == {(1, 194): ComponentKind.COMPANION, (255, 240): ComponentKind.GROUND_STATION}
    assert bridge.stats()["decoder"]["crc_errors"] == 0


def test_a_vehicle_without_a_fix_has_no_frame_and_no_position_and_says_why(ardusub: tuple[Bridge, int]) -> None:
    bridge, _n = ardusub
    (vehicle,) = bridge.vehicles()
    assert bridge.frame is None  # 0/0 never became the shared frame's origin
    assert vehicle.position_enu_m is None and vehicle.position_source == "none"
    assert vehicle.rejected.get("zero_position", 0) >= 700  # its GLOBAL_POSITION_INTs, all at 0/0
    assert vehicle.position_reason is not None and "lat = lon = 0 (no GPS fix)" in vehicle.position_reason
