"""The vehicles router's response schema: its states are the bridge's enums, in the OpenAPI spec."""

from __future__ import annotations

import typing

from service.app import create_app
from service.bridge.view import LinkState
from service.schemas.responses import VehicleOut
from service.settings import ServiceSettings
from sim.fleet.px4 import LandedState


def test_schema_states_are_the_bridge_enums() -> None:
    """VehicleOut spells the states as Literals (an enum in OpenAPI); they must stay the enums' names."""
    link = typing.get_args(VehicleOut.model_fields["link_state"].annotation)
    landed = typing.get_args(VehicleOut.model_fields["landed_state"].annotation)
    assert sorted(link) == sorted(s.value for s in LinkState)
    assert sorted(landed) == sorted(s.name.lower() for s in LandedState)


def test_openapi_lists_the_allowed_states() -> None:
    schema = create_app(ServiceSettings(auth=False)).openapi()["components"]["schemas"]["VehicleOut"]["properties"]
    assert sorted(schema["link_state"]["enum"]) == sorted(s.value for s in LinkState)
    assert sorted(schema["landed_state"]["enum"]) == sorted(s.name.lower() for s in LandedState)
    assert "ArduPilot" in schema["mode"]["description"]
