"""The bridge downloads a real vehicle's mission end to end: a ground station uploads a mission to a
`trajcast fleet` vehicle over UDP; the service (through uvicorn) hears the vehicle's MISSION_CURRENT
change, downloads the mission itself with the mission protocol, lists it at /v1/vehicles/{id}/mission
in WGS-84 and ENU, and once the vehicle flies it, forecasts it along the rest of its mission."""

from __future__ import annotations

import socket
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from sim.frames import LocalFrame
from tests.conftest import free_udp_port
from tests.service.conftest import FLEET_START_S, READ_KEY, Running
from tests.sim.conftest import FleetStarter
from tests.sim.fleet.test_interop_mavlink_missions import HOME, REL, Gcs

TIMEOUT = httpx.Timeout(30.0)
SPEEDUP = 2.0
LEGS_ENU_M = [(0.0, 0.0, 15.0), (120.0, 0.0, 15.0), (120.0, 120.0, 20.0), (0.0, 120.0, 20.0)]


@pytest.fixture
def fleets(tmp_path: Path) -> Iterator[FleetStarter]:
    starter = FleetStarter(tmp_path)
    yield starter
    starter.close()


def mission_items(g: Gcs) -> list[mavlink.MAVLink_mission_item_int_message]:
    frame = LocalFrame(*HOME)
    items = []
    for seq, (e, n, up) in enumerate(LEGS_ENU_M):
        lat, lon, _ = frame.to_geodetic([e, n, 0.0])
        command = mavlink.MAV_CMD_NAV_TAKEOFF if seq == 0 else mavlink.MAV_CMD_NAV_WAYPOINT
        items.append(
            g.mav.mission_item_int_encode(
                1, 1, seq, REL, command, int(seq == 0), 1, 0.0, 2.0, 0.0, float("nan"), round(float(lat) * 1e7), round(float(lon) * 1e7), up
            )
        )
    return items


def test_the_service_downloads_a_fleet_vehicles_mission_and_forecasts_along_it(serve: Callable[..., Running], fleets: FleetStarter) -> None:
    port = free_udp_port()
    s = serve(mavlink=[f"udpin:127.0.0.1:{port}"], live_period_s=0.5)
    read = s.headers(READ_KEY)
    fleet = fleets(port, vehicles=1, speedup=SPEEDUP)

    def vehicle() -> dict | None:
        listed = httpx.get(f"{s.base}/v1/vehicles", headers=read, timeout=TIMEOUT).json()["vehicles"]
        return listed[0] if listed and listed[0]["position_enu_m"] else None

    deadline = time.monotonic() + FLEET_START_S
    while (v := vehicle()) is None:
        fleet.check_alive()
        assert time.monotonic() < deadline, f"the service did not hear the fleet\n{fleet.output()}"
        time.sleep(0.2)
    first = httpx.get(f"{s.base}/v1/vehicles/{v['id']}/mission", headers=read, timeout=TIMEOUT).json()
    assert first["items"] == [] and first["state"] in ("known", "downloading", "unknown")
    host, vport = v["address"].rsplit(":", 1)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:  # a second ground station, of its own
        sock.bind(("127.0.0.1", 0))
        g = Gcs(sock, fleet)
        g.addr[1] = (host, int(vport))
        ack = g.upload(1, mission_items(g))
        assert ack.type == mavlink.MAV_MISSION_ACCEPTED, ack
        deadline = time.monotonic() + 20.0
        while True:
            m = httpx.get(f"{s.base}/v1/vehicles/{v['id']}/mission", headers=read, timeout=TIMEOUT).json()
            if m["state"] == "known" and len(m["items"]) == len(LEGS_ENU_M):
                break
            assert time.monotonic() < deadline, f"the service did not download the mission: {m}"
            time.sleep(0.2)
        assert [it["command"] for it in m["items"]] == ["MAV_CMD_NAV_TAKEOFF"] + ["MAV_CMD_NAV_WAYPOINT"] * 3
        assert all(it["frame"] == "MAV_FRAME_GLOBAL_RELATIVE_ALT_INT" and it["alt_reference"] == "above_home" for it in m["items"])
        home = np.array(v["position_enu_m"]) * [1.0, 1.0, 0.0]  # the vehicle stands at its home
        for it, want in zip(m["items"][1:], LEGS_ENU_M[1:], strict=True):
            np.testing.assert_allclose(it["position_enu_m"], home + want, atol=0.05)
        # arm and start the mission, as the ground station would
        g.send(1, g.mav.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
        g.expect(1, "COMMAND_ACK", where=lambda a: a.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM)
        g.send(1, g.mav.command_long_encode(1, 1, mavlink.MAV_CMD_MISSION_START, 0, 0, 0, 0, 0, 0, 0, 0))
        start = g.expect(1, "COMMAND_ACK", where=lambda a: a.command == mavlink.MAV_CMD_MISSION_START)
        assert start.result == mavlink.MAV_RESULT_ACCEPTED, start
    deadline = time.monotonic() + 60.0
    while True:
        r = httpx.get(f"{s.base}/v1/vehicles/{v['id']}/forecast", params={"horizon_s": 60.0, "step_s": 1.0}, headers=read, timeout=TIMEOUT)
        if r.status_code == 200 and r.json()["intent"] == "mission" and vehicle() is not None and vehicle()["mode"] == "MISSION":
            break
        assert time.monotonic() < deadline, f"no mission forecast: {r.status_code} {r.text[:300]}"
        time.sleep(0.5)
    path = np.array(r.json()["positions_m"])
    corner = home + LEGS_ENU_M[2]  # the forecast heads for the mission's far corner, not for where it is
    assert np.min(np.linalg.norm(path - corner, axis=1)) < 30.0, (path[::10].round(1).tolist(), corner)
