"""Domain errors to HTTP statuses (service.errors_http): the table over every error class, one request
per kind through the app's own handlers, and real routes raising them."""

from __future__ import annotations

import inspect
import socket
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient
from pymavlink.dialects.v20 import ardupilotmega as mavlink

import service.auth
import service.forecast
import service.heavy
import service.jobs
import service.schemas.stream
import service.stream.hub
import trajcast.errors
from service.app import create_app
from service.errors_http import STATUS_BY_KIND, error_kind, http_status
from service.settings import ServiceSettings
from tests.conftest import free_udp_port
from tests.service.conftest import ADMIN_KEY, READ_KEY, Running
from trajcast.errors import (
    AuthError,
    ForbiddenError,
    NotFoundError,
    StateError,
    StorageError,
    TooLargeError,
    TrajcastError,
    UnavailableError,
)

TIMEOUT = httpx.Timeout(30.0)

# every domain error class of the project and its status: a new class must be added here (and to docs/service.md)
EXPECTED = {
    "TrajcastError": 422,
    "NotFoundError": 404,
    "StateError": 409,
    "TooLargeError": 413,
    "UnavailableError": 503,
    "StorageError": 500,
    "AuthError": 401,
    "ForbiddenError": 403,
    "ProfileError": 422,
    "ScenarioError": 422,
    "DatasetError": 422,
    "ConfigError": 422,
    "FlightLogError": 422,
    "RegistryError": 422,
    "RegistryStorageError": 500,
    "ModelError": 422,
    "CalibrationError": 422,
    "FleetError": 422,
    "BridgeError": 422,
    "UnknownVehicleError": 404,
    "VehicleDataError": 409,
    "RecorderError": 422,
    "FlightDatabaseError": 500,
    "ConflictError": 422,
    "ForecastError": 422,
    "UnknownModelError": 404,
    "OverloadedError": 503,
    "BusyError": 503,
    "WorkTimeoutError": 503,
    "JobStoreError": 500,
    "StreamInputError": 422,
    "HubFullError": 503,
    "JwksUnavailableError": 503,
}
ERROR_MODULES = (trajcast.errors, service.forecast, service.heavy, service.jobs, service.stream.hub, service.schemas.stream, service.auth)


def domain_errors() -> dict[str, type[TrajcastError]]:
    """Every TrajcastError class the project's error modules define, by name."""
    found = {}
    for module in ERROR_MODULES:
        for name, obj in inspect.getmembers(module, inspect.isclass):
            if issubclass(obj, TrajcastError) and obj.__module__ == module.__name__:
                found[name] = obj
    return found


def make(cls: type[TrajcastError], message: str = "it went wrong") -> TrajcastError:
    return cls(message, reason="missing_credentials") if issubclass(cls, AuthError) else cls(message)


def test_every_domain_error_class_has_its_status() -> None:
    classes = domain_errors()
    assert set(classes) == set(EXPECTED), "a domain error class without an entry in EXPECTED (and docs/service.md), or the reverse"
    for name, cls in classes.items():
        status, headers = http_status(make(cls))
        assert status == EXPECTED[name], name
        assert ("Retry-After" in headers) == (status == 503), name
        assert ("WWW-Authenticate" in headers) == (status in (401, 403)), name
    assert http_status(service.auth.JwksUnavailableError("down", reason="jwks_unavailable"))[1] == {"Retry-After": "5"}
    assert http_status(service.forecast.OverloadedError("busy"))[1] == {"Retry-After": "1"}


def test_a_specific_error_takes_the_first_kind_in_its_mro() -> None:
    assert error_kind(trajcast.errors.UnknownVehicleError) is NotFoundError
    assert error_kind(service.auth.JwksUnavailableError) is UnavailableError  # before AuthError among its bases
    assert error_kind(trajcast.errors.BridgeError) is TrajcastError
    assert set(STATUS_BY_KIND) == {TrajcastError, NotFoundError, StateError, TooLargeError, UnavailableError, StorageError, AuthError, ForbiddenError}


def test_a_field_prefixes_the_message() -> None:
    err = trajcast.errors.RegistryError("invalid vehicle type name 'X'")
    assert str(err) == "invalid vehicle type name 'X'"
    assert str(err.in_field("vehicle_type")) == "vehicle_type: invalid vehicle type name 'X'"
    assert str(TooLargeError("at most 3", field="vehicles")) == "vehicles: at most 3"


# --- one request per kind through the app's handlers ---------------------------------------------------------


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    """The real app (its lifespan not started) with a route that raises the kind it is asked for."""
    app = create_app(ServiceSettings(auth=False, registry=tmp_path_factory.mktemp("registry")))
    kinds: dict[str, type[TrajcastError]] = {cls.__name__: cls for cls in STATUS_BY_KIND}

    @app.get("/raise/{kind}")
    async def raise_kind(kind: str) -> None:
        raise make(kinds[kind], "cannot read /srv/trajcast/secret.db")

    yield TestClient(app, base_url="http://127.0.0.1")


@pytest.mark.parametrize("kind", list(STATUS_BY_KIND), ids=lambda k: k.__name__)
def test_each_kind_through_the_app(client: TestClient, kind: type[TrajcastError]) -> None:
    r = client.get(f"/raise/{kind.__name__}")
    assert r.status_code == STATUS_BY_KIND[kind]
    assert r.json() == {"detail": "cannot read <server path>"}  # the body of every error; no server path, no traceback
    assert r.headers.get("Retry-After") == ("1" if kind is UnavailableError else None)
    challenges = {AuthError: 'Bearer realm="trajcast"', ForbiddenError: 'Bearer realm="trajcast", error="insufficient_scope", scope=""'}
    assert r.headers.get("WWW-Authenticate") == challenges.get(kind)


# --- real routes raising them (the others: test_app, test_auth, routers/test_limits) --------------------------


def heartbeat(sysid: int) -> bytes:
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
    armed = mavlink.MAV_MODE_FLAG_SAFETY_ARMED | mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    return bytes(mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, armed, 0, mavlink.MAV_STATE_ACTIVE, 3).pack(mav))


def test_vehicle_routes_unknown_404_and_no_position_409(serve: Callable[..., Running]) -> None:
    port = free_udp_port()
    s = serve(mavlink=[f"udpin:127.0.0.1:{port}"])
    read = s.headers(READ_KEY)
    for vehicle_id in ("nope", "7"):  # UnknownVehicleError from the bridge, or from the route (no such system id)
        r = httpx.get(f"{s.base}/v1/vehicles/{vehicle_id}", headers=read, timeout=TIMEOUT)
        assert r.status_code == 404 and r.json() == {"detail": f"unknown vehicle {vehicle_id!r}"}, r.text
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:  # a vehicle that has sent only its heartbeat
        deadline = time.monotonic() + 10.0
        while not httpx.get(f"{s.base}/v1/vehicles", headers=read, timeout=TIMEOUT).json()["vehicles"]:
            assert time.monotonic() < deadline, "the bridge did not see the heartbeat"
            sock.sendto(heartbeat(9), ("127.0.0.1", port))
            time.sleep(0.1)
    r = httpx.get(f"{s.base}/v1/vehicles/9/forecast", headers=read, timeout=TIMEOUT)
    assert r.status_code == 409 and "no position yet" in r.json()["detail"], r.text
    listed = httpx.get(f"{s.base}/v1/vehicles/9", headers=read, timeout=TIMEOUT).json()
    assert listed["state"] == "no_position" and "neither LOCAL_POSITION_NED nor GLOBAL_POSITION_INT" in listed["no_position_reason"], listed


def test_finetune_names_the_field_422_and_storage_500(serve: Callable[..., Running], tmp_path: Path) -> None:
    broken = tmp_path / "flights.sqlite"
    broken.write_bytes(b"not a database at all" * 100)
    s = serve(flights_db=broken)
    admin = s.headers(ADMIN_KEY)
    r = httpx.post(f"{s.base}/v1/models/Bad Name/finetune?flight_id=1", headers=admin, timeout=TIMEOUT)
    assert r.status_code == 422 and r.json()["detail"].startswith("vehicle_type: invalid vehicle type name"), r.text  # RegistryError
    r = httpx.post(f"{s.base}/v1/models/my-quad/finetune?method=bogus&flight_id=1", headers=admin, timeout=TIMEOUT)
    assert r.status_code == 422 and "method" in r.json()["detail"] and "calibrated" in r.json()["detail"], r.text
    r = httpx.post(f"{s.base}/v1/models/my-quad/finetune?base=nope&flight_id=1", headers=admin, timeout=TIMEOUT)
    assert r.status_code == 404 and r.json()["detail"].startswith("base: no model for vehicle type 'nope'"), r.text  # UnknownModelError
    r = httpx.post(f"{s.base}/v1/models/my-quad/finetune?flight_id=1", headers=admin, timeout=TIMEOUT)
    assert r.status_code == 500, r.text  # FlightDatabaseError: a storage failure, with its message
    assert r.json() == {"detail": "flight_id: <server path> is not a readable SQLite database: file is not a database"}
