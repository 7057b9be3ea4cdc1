"""The vehicles router's response schema: its states are the bridge's enums, in the OpenAPI spec."""

from __future__ import annotations

import socket
import time
import typing
from collections.abc import Callable

import httpx
from pymavlink.dialects.v20 import common as mavlink

from service.app import create_app
from service.bridge.components import ComponentKind
from service.bridge.view import LinkState
from service.live.checks import VehicleState
from service.schemas.responses import ComponentOut, VehicleOut
from service.settings import ServiceSettings
from sim.fleet.px4 import LandedState
from tests.conftest import free_udp_port
from tests.service.bridge.test_bridge import REF, Vehicle, e7
from tests.service.conftest import READ_KEY, Running

TIMEOUT = 10.0


def test_schema_states_are_the_bridge_enums() -> None:
    """VehicleOut spells the states as Literals (an enum in OpenAPI); they must stay the enums' names."""
    link = typing.get_args(VehicleOut.model_fields["link_state"].annotation)
    landed = typing.get_args(VehicleOut.model_fields["landed_state"].annotation)
    assert sorted(link) == sorted(s.value for s in LinkState)
    assert sorted(landed) == sorted(s.name.lower() for s in LandedState)
    states = typing.get_args(VehicleOut.model_fields["state"].annotation)
    assert sorted(states) == sorted(s.value for s in VehicleState)
    kinds = typing.get_args(ComponentOut.model_fields["kind"].annotation)
    assert sorted(kinds) == sorted(k.value for k in ComponentKind if k not in (ComponentKind.VEHICLE, ComponentKind.UNKNOWN))


def test_openapi_lists_the_allowed_states() -> None:
    schema = create_app(ServiceSettings(auth=False)).openapi()["components"]["schemas"]["VehicleOut"]["properties"]
    assert sorted(schema["link_state"]["enum"]) == sorted(s.value for s in LinkState)
    assert sorted(schema["landed_state"]["enum"]) == sorted(s.name.lower() for s in LandedState)
    assert "ArduPilot" in schema["mode"]["description"]


def test_a_companion_and_a_ground_station_are_components_and_a_bare_sysid_names_the_vehicle(serve: Callable[..., Running]) -> None:
    """The README's `curl /v1/vehicles/1` on a setup with a companion computer (1:194) and a ground
    station (255): one vehicle, two components, the bare system id answers."""
    port = free_udp_port()
    s = serve(mavlink=[f"udpin:127.0.0.1:{port}"])
    read = s.headers(READ_KEY)
    vehicle, companion, gcs = Vehicle(1), Vehicle(1, 194), Vehicle(255, 190)
    invalid, active = mavlink.MAV_AUTOPILOT_INVALID, mavlink.MAV_STATE_ACTIVE
    frames = [
        vehicle.heartbeat(),
        vehicle.global_int(1000, e7(REF[0]), e7(REF[1]), round(REF[2] * 1000)),
        companion.pack(companion.mav.heartbeat_encode(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, invalid, 0, 0, active, 3)),
        gcs.pack(gcs.mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, invalid, 0, 0, active, 3)),
    ]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        deadline = time.monotonic() + 10.0
        while httpx.get(f"{s.base}/healthz", timeout=TIMEOUT).json()["components"] < 2:
            assert time.monotonic() < deadline, "the bridge did not hear the components"
            for f in frames:
                sock.sendto(f, ("127.0.0.1", port))
            time.sleep(0.1)
    health = httpx.get(f"{s.base}/healthz", timeout=TIMEOUT).json()
    assert (health["vehicles"], health["components"]) == (1, 2)
    listed = httpx.get(f"{s.base}/v1/vehicles", headers=read, timeout=TIMEOUT).json()["vehicles"]
    assert [(v["sysid"], v["compid"], v["state"]) for v in listed] == [(1, 1, "ok")]
    one = httpx.get(f"{s.base}/v1/vehicles/1", headers=read, timeout=TIMEOUT)
    assert one.status_code == 200 and one.json()["compid"] == 1, one.text
    comps = httpx.get(f"{s.base}/v1/components", headers=read, timeout=TIMEOUT).json()["components"]
    assert [(c["sysid"], c["compid"], c["kind"], c["mav_type"]) for c in comps] == [
        (1, 194, "companion", "MAV_TYPE_ONBOARD_CONTROLLER"),
        (255, 190, "ground_station", "MAV_TYPE_GCS"),
    ]
    gone = httpx.get(f"{s.base}/v1/vehicles/{comps[0]['id']}", headers=read, timeout=TIMEOUT)
    assert gone.status_code == 404 and "not a vehicle" in gone.json()["detail"], gone.text
