"""What a client of the live stream (``GET /v1/stream``) sends, parsed and checked: the connection's
query (``vehicles``, ``area``: :func:`filter_from_query`) and its messages (``subscribe``, ``auth``:
:func:`parse_client_message`), both into a :class:`StreamFilter`. A refusal is a
:class:`StreamInputError` whose message names the field. What the server sends is described in
:mod:`service.stream`."""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from trajcast.errors import TrajcastError

MAX_FILTER_VEHICLES = 10_000
MAX_VEHICLE_ID_CHARS = 128
MAX_CLIENT_MESSAGE_CHARS = 64 * 1024


class StreamInputError(TrajcastError):
    """A stream query parameter or client message is invalid; the message names the field."""


@dataclass(frozen=True)
class StreamFilter:
    """What a client wants: vehicles by id (a full id, or a bare system id), and/or an ENU box
    ``(x_min, y_min, x_max, y_max)`` in metres. None: no restriction."""

    vehicles: frozenset[str] | None = None
    area_enu_m: tuple[float, float, float, float] | None = None

    def describe(self) -> dict[str, Any]:
        return {
            "vehicles": sorted(self.vehicles) if self.vehicles is not None else None,
            "area_enu_m": list(self.area_enu_m) if self.area_enu_m is not None else None,
        }


def _vehicle_ids(items: Iterable[object], name: str) -> frozenset[str]:
    out: set[str] = set()
    for k, item in enumerate(items):
        if isinstance(item, bool) or not isinstance(item, str | int):
            raise StreamInputError(f"{name}[{k}]: a vehicle id must be a string (or a system id), got {type(item).__name__}")
        text = str(item).strip()
        if not text or len(text) > MAX_VEHICLE_ID_CHARS:
            raise StreamInputError(f"{name}[{k}]: a vehicle id must have 1 to {MAX_VEHICLE_ID_CHARS} characters")
        out.add(text)
        if len(out) > MAX_FILTER_VEHICLES:
            raise StreamInputError(f"{name}: at most {MAX_FILTER_VEHICLES} vehicles")
    return frozenset(out)


def _area(values: Sequence[object], name: str) -> tuple[float, float, float, float]:
    if len(values) != 4:
        raise StreamInputError(f"{name}: expected 4 numbers x_min, y_min, x_max, y_max (ENU m), got {len(values)}")
    box: list[float] = []
    for k, v in enumerate(values):
        if isinstance(v, bool):
            raise StreamInputError(f"{name}[{k}]: not a number ({v!r})")
        try:
            x = float(v)  # type: ignore[arg-type]
        except (TypeError, ValueError):
            raise StreamInputError(f"{name}[{k}]: not a number ({v!r})") from None
        if not math.isfinite(x):
            raise StreamInputError(f"{name}[{k}]: must be finite ({v!r})")
        box.append(x)
    x0, y0, x1, y1 = box
    if not (x0 < x1 and y0 < y1):
        raise StreamInputError(f"{name}: need x_min < x_max and y_min < y_max, got {box}")
    return x0, y0, x1, y1


def parse_vehicles_query(values: Sequence[str]) -> frozenset[str] | None:
    """``vehicles=1,2`` (given once or more: the union); None when absent."""
    if not values:
        return None
    items = [part for value in values for part in value.split(",")]
    if not any(part.strip() for part in items):
        raise StreamInputError("vehicles: empty; list vehicle ids separated by commas, or leave it out for every vehicle")
    return _vehicle_ids([p for p in items if p.strip()], "vehicles")


def parse_area_query(values: Sequence[str]) -> tuple[float, float, float, float] | None:
    """``area=x_min,y_min,x_max,y_max`` (ENU m); None when absent."""
    if not values:
        return None
    if len(values) > 1:
        raise StreamInputError("area: give it once")
    return _area(values[0].split(","), "area")


def filter_from_query(query: Mapping[str, Sequence[str]]) -> StreamFilter:
    """The filter of a connection's query (``{"vehicles": [...], "area": [...]}``, all values of each)."""
    return StreamFilter(parse_vehicles_query(query.get("vehicles", ())), parse_area_query(query.get("area", ())))


@dataclass(frozen=True)
class SubscribeMessage:
    filter: StreamFilter


@dataclass(frozen=True)
class AuthMessage:
    token: str


_SUBSCRIBE_FIELDS = ("vehicles", "area_enu_m")


def parse_client_message(text: str | None, current: StreamFilter = StreamFilter()) -> SubscribeMessage | AuthMessage:
    """A client's message: ``{"type": "subscribe", "vehicles": [...] | null, "area_enu_m": [4 numbers] | null}``
    (a field left out keeps its current value, null lifts it) or ``{"type": "auth", "token": "..."}``."""
    if text is None:
        raise StreamInputError("message: binary messages are not accepted; send JSON text")
    if len(text) > MAX_CLIENT_MESSAGE_CHARS:
        raise StreamInputError(f"message: longer than {MAX_CLIENT_MESSAGE_CHARS} characters")
    try:
        data = json.loads(text)
    except ValueError as err:
        raise StreamInputError(f"message: not JSON ({err})") from None
    if not isinstance(data, dict):
        raise StreamInputError("message: expected a JSON object with a 'type'")
    kind = data.get("type")
    if kind == "auth":
        extra = sorted(set(data) - {"type", "token"})
        if extra:
            raise StreamInputError(f"auth: unknown field {extra[0]!r} (expected token)")
        token = data.get("token")
        if not isinstance(token, str) or not token.strip():
            raise StreamInputError("token: expected a non-empty string (a JWT or an API key)")
        return AuthMessage(token.strip())
    if kind != "subscribe":
        raise StreamInputError(f"type: expected 'subscribe' or 'auth', got {kind!r}")
    extra = sorted(set(data) - {"type", *_SUBSCRIBE_FIELDS})
    if extra:
        raise StreamInputError(f"subscribe: unknown field {extra[0]!r} (expected {', '.join(_SUBSCRIBE_FIELDS)})")
    vehicles, area = current.vehicles, current.area_enu_m
    if "vehicles" in data:
        v = data["vehicles"]
        if v is not None and not isinstance(v, list):
            raise StreamInputError("vehicles: expected a list of vehicle ids or null")
        vehicles = None if v is None else _vehicle_ids(v, "vehicles")
    if "area_enu_m" in data:
        a = data["area_enu_m"]
        if a is not None and not isinstance(a, list):
            raise StreamInputError("area_enu_m: expected [x_min, y_min, x_max, y_max] (ENU m) or null")
        area = None if a is None else _area(a, "area_enu_m")
    return SubscribeMessage(StreamFilter(vehicles, area))
