"""What a client of the live stream (``GET /v1/stream``) sends, parsed and checked: the connection's
query (``vehicles``, ``area``, ``m_per_px``, ``max_detail``, ``selected``: :func:`filter_from_query`)
and its messages (``subscribe``, ``auth``: :func:`parse_client_message`), both into a
:class:`StreamFilter`, the client's view. A refusal is a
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
MAX_SELECTED = 16  # vehicles a client may have in full detail
DEFAULT_MAX_DETAIL = 100  # a view with at most this many vehicles gets their (decimated) details
MAX_DETAIL_LIMIT = 1000
M_PER_PX_RANGE = (1e-3, 1e5)  # a map's metres per pixel: 1 mm to 100 km


class StreamInputError(TrajcastError):
    """A stream query parameter or client message is invalid; the message names the field."""


@dataclass(frozen=True)
class StreamFilter:
    """What a client wants, its view: vehicles by id (a full id, or a bare system id), and/or an ENU
    box ``(x_min, y_min, x_max, y_max)`` in metres (None: no restriction); the map's metres per pixel
    (None: no zoom, full precision); how many vehicles a view may hold and still get their details;
    the selected vehicles (full detail, wherever they are)."""

    vehicles: frozenset[str] | None = None
    area_enu_m: tuple[float, float, float, float] | None = None
    m_per_px: float | None = None
    max_detail: int = DEFAULT_MAX_DETAIL
    selected: frozenset[str] = frozenset()

    def describe(self) -> dict[str, Any]:
        return {
            "vehicles": sorted(self.vehicles) if self.vehicles is not None else None,
            "area_enu_m": list(self.area_enu_m) if self.area_enu_m is not None else None,
            "m_per_px": self.m_per_px,
            "max_detail": self.max_detail,
            "selected": sorted(self.selected),
        }


def _vehicle_ids(items: Iterable[object], name: str, limit: int = MAX_FILTER_VEHICLES) -> frozenset[str]:
    out: set[str] = set()
    for k, item in enumerate(items):
        if isinstance(item, bool) or not isinstance(item, str | int):
            raise StreamInputError(f"{name}[{k}]: a vehicle id must be a string (or a system id), got {type(item).__name__}")
        text = str(item).strip()
        if not text or len(text) > MAX_VEHICLE_ID_CHARS:
            raise StreamInputError(f"{name}[{k}]: a vehicle id must have 1 to {MAX_VEHICLE_ID_CHARS} characters")
        out.add(text)
        if len(out) > limit:
            raise StreamInputError(f"{name}: at most {limit} vehicles")
    return frozenset(out)


def _number(v: object, name: str) -> float:
    if isinstance(v, bool):
        raise StreamInputError(f"{name}: not a number ({v!r})")
    try:
        x = float(v)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise StreamInputError(f"{name}: not a number ({v!r})") from None
    if not math.isfinite(x):
        raise StreamInputError(f"{name}: must be finite ({v!r})")
    return x


def _m_per_px(v: object, name: str) -> float:
    x = _number(v, name)
    lo, hi = M_PER_PX_RANGE
    if not lo <= x <= hi:
        raise StreamInputError(f"{name}: metres per pixel must be in [{lo:g}, {hi:g}], got {x:g}")
    return x


def _max_detail(v: object, name: str) -> int:
    if isinstance(v, float) and v.is_integer():
        v = int(v)
    if isinstance(v, bool) or not isinstance(v, int | str):
        raise StreamInputError(f"{name}: expected an integer, got {v!r}")
    try:
        n = int(v)
    except ValueError:
        raise StreamInputError(f"{name}: expected an integer, got {v!r}") from None
    if not 0 <= n <= MAX_DETAIL_LIMIT:
        raise StreamInputError(f"{name}: must be in [0, {MAX_DETAIL_LIMIT}], got {n}")
    return n


def _area(values: Sequence[object], name: str) -> tuple[float, float, float, float]:
    if len(values) != 4:
        raise StreamInputError(f"{name}: expected 4 numbers x_min, y_min, x_max, y_max (ENU m), got {len(values)}")
    box = [_number(v, f"{name}[{k}]") for k, v in enumerate(values)]
    x0, y0, x1, y1 = box
    if not (x0 < x1 and y0 < y1):
        raise StreamInputError(f"{name}: need x_min < x_max and y_min < y_max, got {box}")
    return x0, y0, x1, y1


def parse_vehicles_query(values: Sequence[str], name: str = "vehicles", limit: int = MAX_FILTER_VEHICLES) -> frozenset[str] | None:
    """``vehicles=1,2`` (given once or more: the union); None when absent."""
    if not values:
        return None
    items = [part for value in values for part in value.split(",")]
    if not any(part.strip() for part in items):
        raise StreamInputError(f"{name}: empty; list vehicle ids separated by commas, or leave it out")
    return _vehicle_ids([p for p in items if p.strip()], name, limit)


def _single(values: Sequence[str], name: str) -> str | None:
    if not values:
        return None
    if len(values) > 1:
        raise StreamInputError(f"{name}: give it once")
    return values[0]


def parse_area_query(values: Sequence[str]) -> tuple[float, float, float, float] | None:
    """``area=x_min,y_min,x_max,y_max`` (ENU m); None when absent."""
    value = _single(values, "area")
    return None if value is None else _area(value.split(","), "area")


QUERY_PARAMETERS = ("vehicles", "area", "m_per_px", "max_detail", "selected")


def filter_from_query(query: Mapping[str, Sequence[str]]) -> StreamFilter:
    """The view of a connection's query (``{"vehicles": [...], "area": [...], ...}``, all values of
    each name in :data:`QUERY_PARAMETERS`)."""
    m_per_px = _single(query.get("m_per_px", ()), "m_per_px")
    max_detail = _single(query.get("max_detail", ()), "max_detail")
    return StreamFilter(
        parse_vehicles_query(query.get("vehicles", ())),
        parse_area_query(query.get("area", ())),
        None if m_per_px is None else _m_per_px(m_per_px, "m_per_px"),
        DEFAULT_MAX_DETAIL if max_detail is None else _max_detail(max_detail, "max_detail"),
        parse_vehicles_query(query.get("selected", ()), "selected", MAX_SELECTED) or frozenset(),
    )


@dataclass(frozen=True)
class SubscribeMessage:
    filter: StreamFilter


@dataclass(frozen=True)
class AuthMessage:
    token: str


_SUBSCRIBE_FIELDS = ("vehicles", "area_enu_m", "m_per_px", "max_detail", "selected")


def parse_client_message(text: str | None, current: StreamFilter = StreamFilter()) -> SubscribeMessage | AuthMessage:
    """A client's message: ``{"type": "subscribe", "vehicles": [...] | null, "area_enu_m": [4 numbers] | null,
    "m_per_px": number | null, "max_detail": integer, "selected": [...] | null}`` (a field left out keeps
    its current value, null lifts it) or ``{"type": "auth", "token": "..."}``."""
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
    m_per_px = current.m_per_px
    if "m_per_px" in data:
        m_per_px = None if data["m_per_px"] is None else _m_per_px(data["m_per_px"], "m_per_px")
    max_detail = current.max_detail if "max_detail" not in data else _max_detail(data["max_detail"], "max_detail")
    selected = current.selected
    if "selected" in data:
        sel = data["selected"]
        if sel is not None and not isinstance(sel, list):
            raise StreamInputError("selected: expected a list of vehicle ids or null")
        selected = frozenset() if sel is None else _vehicle_ids(sel, "selected", MAX_SELECTED)
    return SubscribeMessage(StreamFilter(vehicles, area, m_per_px, max_detail, selected))
