"""The live stream behind ``GET /v1/stream`` (WebSocket): one message per live cycle with the vehicles'
states, recent tracks, declared plans, forecasts and the tracked conflict alerts, filtered per client.

Once per cycle :meth:`StreamHub.build` turns the cycle's :class:`~service.live.LiveSnapshot` into a
:class:`StreamFrame`: every vehicle and every alert serialised to JSON once (numbers rounded, NaN and
infinities as null), and the points the area filter looks at gathered in one array. A client's message
is then the frame's pieces that pass its :class:`StreamFilter`, joined (:meth:`StreamFrame.render`,
cached per distinct filter), so that a hundred clients cost one serialisation, not a hundred.

Slow clients: each :class:`StreamClient` holds at most one pending frame (latest wins: a newer frame
replaces an unsent one and counts as ``skipped``) and a short bounded queue of control messages, so a
client that does not read costs the hub one frame reference whatever it falls behind by. The route
(:mod:`service.routers.stream`) sends with a timeout and drops a client whose send times out.

The route code (accept, authentication, the send and receive loops) is in :mod:`service.routers.stream`.

Messages (JSON text; numbers finite, else null; positions to the mm, half-widths to the cm, times to the ms):

- ``{"type": "hello", "auth": "off"|"jwt"|"api-key", "period_s", "version", "track_s", "vehicles", "area_enu_m"}``
  (the last two: the filter from the query);
- ``{"type": "snapshot", "seq", "t_s", "skipped", "reference": {"lat_deg", "lon_deg", "alt_m"} | null,
  "vehicles": [...], "alerts": [...]}``; a vehicle: ``id, sysid, vehicle_type, link_state, mode, armed,
  landed_state, position_enu_m, velocity_enu_m_s, setpoint_enu_m, data_age_s, state`` (ok, invalid: its data cannot be
  forecast; then no forecast) ``, invalid_reason, track_enu_m`` and its times ``track_t_s`` (service clock; about one
  point a second over the last TRACK_S, oldest first), ``plan`` (``{"t_s", "positions_m"}`` or null),
  ``forecast`` (``{"model", "t_s", "positions_m", "half_width_m", "level"}`` or null); an alert: ``a, b,
  level`` (advisory, caution, warning) ``, t_first_loss_s, t_last_loss_s, time_to_loss_s, t_cpa_s,
  h_dist_cpa_m, v_dist_cpa_m, h_sep_m, v_sep_m``;
- ``{"type": "subscribed", "vehicles", "area_enu_m"}``: the filter now in force, after a subscribe;
- ``{"type": "error", "message"}``: a client message was refused (the message names the field).
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from service.bridge.view import VehicleInfo
from service.conflicts.alerts import AlertLevel
from service.conflicts.live import LiveAlerts, LiveConflict
from service.forecast import Forecast
from service.live import DeclaredPlan, LiveSnapshot, PlanStore, VehicleState
from sim.frames import LocalFrame
from trajcast.errors import TrajcastError

log = logging.getLogger(__name__)

TRACK_S = 60.0  # how much of a vehicle's past track the stream shows
TRACK_STEP_S = 1.0  # one track point about every second
# a point is kept when at least this share of a step has passed since the last one (a 1 s cycle that
# runs a little early still adds its point)
_TRACK_STEP_SHARE = 0.9
TRACK_MAX_POINTS = math.ceil(TRACK_S / (TRACK_STEP_S * _TRACK_STEP_SHARE)) + 2  # the deque's hard bound
CONTROL_QUEUE = 16  # control messages (hello, errors, acknowledgements) a client may have unsent
MAX_FILTER_VEHICLES = 10_000
MAX_VEHICLE_ID_CHARS = 128
MAX_CLIENT_MESSAGE_CHARS = 64 * 1024

# decimals of the numbers in a message: mm for positions, cm for interval half-widths, ms for times
POS_DECIMALS = 3
WIDTH_DECIMALS = 2
TIME_DECIMALS = 3


class StreamInputError(TrajcastError):
    """A stream query parameter or client message is invalid; the message names the field."""


class HubFullError(TrajcastError):
    """The hub has as many clients as it may have (the route closes with 1013, try again later)."""


# --------------------------------------------------------------------------------------------- filters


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


# ------------------------------------------------------------------------------------------ numbers


def _num(x: float | None, decimals: int) -> float | None:
    if x is None:
        return None
    x = float(x)
    return round(x, decimals) if math.isfinite(x) else None


def _arr(a: NDArray[np.float64] | Sequence[float] | None, decimals: int) -> Any:
    """Nested lists, rounded; NaN and infinities as None."""
    if a is None:
        return None
    arr = np.asarray(a, dtype=float)
    finite = np.isfinite(arr)
    rounded = np.round(arr, decimals)
    if finite.all():
        return rounded.tolist()
    out = rounded.astype(object)
    out[~finite] = None
    return out.tolist()


def _vec(v: Sequence[float] | None, decimals: int = POS_DECIMALS) -> list[float] | None:
    """A 3-vector, or None unless every component is finite."""
    if v is None:
        return None
    values = [float(c) for c in v]
    if not all(math.isfinite(c) for c in values):
        return None
    return [round(c, decimals) for c in values]


def _dumps(obj: Any) -> str:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False)


def forecast_dict(fc: Forecast) -> dict[str, Any]:
    return {
        "model": fc.model,
        "t_s": _arr(fc.t_s, TIME_DECIMALS),
        "positions_m": _arr(fc.pos_m, POS_DECIMALS),
        "half_width_m": _arr(fc.half_width_m, WIDTH_DECIMALS),
        "level": _num(fc.level, 4),
    }


def plan_dict(plan: DeclaredPlan) -> dict[str, Any]:
    return {"t_s": _arr(plan.t_s, TIME_DECIMALS), "positions_m": _arr(plan.pos_m, POS_DECIMALS)}


def reference_dict(frame: LocalFrame | tuple[float, float, float] | None) -> dict[str, float] | None:
    if frame is None:
        return None
    lat, lon, alt = (frame.lat_deg, frame.lon_deg, frame.alt_m) if isinstance(frame, LocalFrame) else frame
    return {"lat_deg": float(lat), "lon_deg": float(lon), "alt_m": float(alt)}


def vehicle_state_dict(v: VehicleInfo, invalid_reason: str | None = None) -> dict[str, Any]:
    """A vehicle's state in the stream (names as in GET /v1/vehicles), without track, plan and forecast;
    ``invalid_reason``: why the live cycle could not forecast it (the bridge's own reason otherwise)."""
    reason = invalid_reason if invalid_reason is not None else v.invalid_reason
    return {
        "id": v.uid,
        "sysid": v.sysid,
        "vehicle_type": v.vehicle_type,
        "link_state": v.link_state.value,
        "mode": v.mode,
        "armed": v.armed,
        "landed_state": v.landed_state.name.lower(),
        "position_enu_m": _vec(v.position_enu_m),
        "velocity_enu_m_s": _vec(v.velocity_enu_m_s),
        "setpoint_enu_m": _vec(v.setpoint_enu_m),
        "data_age_s": _num(v.data_age_s, TIME_DECIMALS),
        "state": (VehicleState.INVALID if reason is not None else VehicleState.OK).value,
        "invalid_reason": reason,
    }


def vehicle_json(v: VehicleInfo, fc: Forecast | None, track: tuple[str, str], plan_json: str, invalid_reason: str | None = None) -> str:
    """A vehicle of a snapshot message, as JSON; its track (positions, times) and plan are given
    serialised (they change little from one cycle to the next, and are serialised once)."""
    state = _dumps(vehicle_state_dict(v, invalid_reason))
    fc_json = _dumps(forecast_dict(fc)) if fc is not None else "null"
    return f'{state[:-1]},"track_enu_m":{track[0]},"track_t_s":{track[1]},"plan":{plan_json},"forecast":{fc_json}}}'


def alert_dict(c: LiveConflict, level: AlertLevel) -> dict[str, Any]:
    k = c.conflict
    return {
        "a": c.a,
        "b": c.b,
        "level": level.name.lower(),
        "t_first_loss_s": _num(k.t_first_loss_s, TIME_DECIMALS),
        "t_last_loss_s": _num(k.t_last_loss_s, TIME_DECIMALS),
        "time_to_loss_s": _num(c.time_to_loss_s, TIME_DECIMALS),
        "t_cpa_s": _num(k.t_cpa_s, TIME_DECIMALS),
        "h_dist_cpa_m": _num(k.h_dist_cpa_m, WIDTH_DECIMALS),
        "v_dist_cpa_m": _num(k.v_dist_cpa_m, WIDTH_DECIMALS),
        "h_sep_m": _num(k.h_sep_m, WIDTH_DECIMALS),
        "v_sep_m": _num(k.v_sep_m, WIDTH_DECIMALS),
    }


def tracked_alerts(found: Iterable[LiveConflict], alerts: LiveAlerts | None) -> list[tuple[LiveConflict, AlertLevel]]:
    """A cycle's conflicts with the level GET /v1/conflicts reports at the configured minima: the tracked
    one (M of N, hysteresis), the raw one while the pair is not yet tracked; NONE is left out."""
    out = []
    for c in found:
        level = (alerts.reported(c.a, c.b) if alerts is not None else None) or c.alert
        if level > AlertLevel.NONE:
            out.append((c, level))
    return out


# -------------------------------------------------------------------------------------------- frames


@dataclass
class StreamFrame:
    """One cycle, serialised once: the pieces of every client's snapshot message. A vehicle is
    serialised when a filter first needs it (:meth:`prepare` does it for the clients' filters, in the
    worker thread, before the frame is published), then reused by every client."""

    seq: int
    t_s: float | None
    reference: dict[str, float] | None
    ids: tuple[str, ...]
    sysids: tuple[str, ...]
    alert_json: tuple[str, ...]
    alert_pairs: tuple[tuple[int, int], ...]  # indices into ids (-1: not among the cycle's vehicles)
    points_xy: NDArray[np.float64]  # (N, 2) what the area filter looks at: positions and forecast points
    owner: NDArray[np.intp]  # (N,) index of the vehicle of each point
    parts: list[tuple[VehicleInfo, Forecast | None, tuple[str, str], str, str | None]]  # per vehicle: state, forecast, track, plan JSON, invalid reason
    _vehicle_json: list[str | None] = field(default_factory=list, repr=False)
    _bodies: dict[StreamFilter, str] = field(default_factory=dict, repr=False)
    _messages: dict[tuple[StreamFilter, int], str] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        if not self._vehicle_json:
            self._vehicle_json = [None] * len(self.parts)

    def vehicle_json(self, k: int) -> str:
        """Vehicle k as JSON (serialised on first use)."""
        text = self._vehicle_json[k]
        if text is None:
            text = self._vehicle_json[k] = vehicle_json(*self.parts[k])
        return text

    def prepare(self, filters: Iterable[StreamFilter]) -> None:
        """Serialise the vehicles these filters select (the clients' filters, before publishing)."""
        needed = np.zeros(len(self.ids), dtype=bool)
        for flt in set(filters):
            needed |= self.selected(flt)[0]
        for k in np.flatnonzero(needed).tolist():
            self.vehicle_json(k)

    def selected(self, flt: StreamFilter) -> tuple[NDArray[np.bool_], list[int]]:
        """Which vehicles and alerts pass a filter: (vehicle mask, alert indices)."""
        n = len(self.ids)
        keep = np.ones(n, dtype=bool)
        if flt.vehicles is not None:
            keep &= np.fromiter((uid in flt.vehicles or sysid in flt.vehicles for uid, sysid in zip(self.ids, self.sysids, strict=True)), bool, n)
        if flt.area_enu_m is not None:
            x0, y0, x1, y1 = flt.area_enu_m
            xy = self.points_xy
            inside = (xy[:, 0] >= x0) & (xy[:, 0] <= x1) & (xy[:, 1] >= y0) & (xy[:, 1] <= y1)
            in_area = np.zeros(n, dtype=bool)
            in_area[self.owner[inside]] = True
            keep &= in_area
        alerts = [k for k, (i, j) in enumerate(self.alert_pairs) if (i >= 0 and keep[i]) or (j >= 0 and keep[j])]
        return keep, alerts

    def body(self, flt: StreamFilter) -> str:
        """The ``"vehicles": [...], "alerts": [...]`` part for a filter (cached: one per distinct filter)."""
        cached = self._bodies.get(flt)
        if cached is None:
            keep, alerts = self.selected(flt)
            vehicles = ",".join(self.vehicle_json(k) for k in np.flatnonzero(keep).tolist())
            cached = f'"vehicles":[{vehicles}],"alerts":[{",".join(self.alert_json[k] for k in alerts)}]'
            self._bodies[flt] = cached
        return cached

    def render(self, flt: StreamFilter, skipped: int) -> str:
        """A client's snapshot message (JSON text; clients with the same filter and skipped count share it)."""
        key = (flt, skipped)
        text = self._messages.get(key)
        if text is None:
            head = _dumps({"type": "snapshot", "seq": self.seq, "t_s": self.t_s, "skipped": skipped, "reference": self.reference})
            text = self._messages[key] = f"{head[:-1]},{self.body(flt)}}}"
        return text


# ------------------------------------------------------------------------------------------- clients


class StreamClient:
    """One connection's state in the hub: its filter, at most one pending frame, a few control messages."""

    def __init__(self, cid: int, flt: StreamFilter, peer: str = "") -> None:
        self.id = cid
        self.filter = flt
        self.peer = peer
        self.skipped = 0  # frames replaced before they were sent (cumulative)
        self.sent = 0  # messages the connection took (the route counts them)
        self.closed = False
        self._pending: StreamFrame | None = None
        self._control: deque[str] = deque(maxlen=CONTROL_QUEUE)
        self._wake = asyncio.Event()

    @property
    def pending_snapshots(self) -> int:
        """Frames waiting to be sent: 0 or 1, by construction."""
        return 0 if self._pending is None else 1

    @property
    def pending_control(self) -> int:
        return len(self._control)

    def offer(self, frame: StreamFrame) -> None:
        """A new frame: it replaces an unsent one (latest wins), which counts as skipped."""
        if self._pending is not None:
            self.skipped += 1
        self._pending = frame
        self._wake.set()

    def say(self, message: Mapping[str, Any]) -> None:
        """A control message (sent before any pending snapshot; the oldest is lost past CONTROL_QUEUE)."""
        self._control.append(_dumps(message))
        self._wake.set()

    def close(self) -> None:
        self.closed = True
        self._wake.set()

    async def next_message(self) -> str | None:
        """The next message to send (control messages first); None once the client is closed."""
        while True:
            if self.closed:
                return None
            if self._control:
                return self._control.popleft()
            frame = self._pending
            if frame is not None:
                self._pending = None
                return frame.render(self.filter, self.skipped)
            self._wake.clear()
            await self._wake.wait()


# ----------------------------------------------------------------------------------------------- hub


class StreamHub:
    """Stream clients and the per-vehicle tracks; one frame per live cycle (:meth:`publish_cycle`), or
    idle ticks with empty lists when there is no bridge (:meth:`run_idle`).

    :meth:`build` (worker thread or loop) and the rest (event loop) are not called concurrently with
    themselves; tracks are guarded by a lock all the same.
    """

    def __init__(
        self,
        max_clients: int = 100,
        *,
        send_timeout_s: float = 5.0,
        clock: Callable[[], float] = time.monotonic,
        on_clients: Callable[[int], None] | None = None,
    ) -> None:
        if max_clients < 1:
            raise ValueError(f"max_clients must be >= 1, got {max_clients}")
        if not (math.isfinite(send_timeout_s) and send_timeout_s > 0):
            raise ValueError(f"send_timeout_s must be finite and > 0, got {send_timeout_s}")
        self.max_clients = max_clients
        self.send_timeout_s = send_timeout_s
        self.clock = clock
        self._on_clients = on_clients
        self._clients: dict[int, StreamClient] = {}
        self._next_id = 1
        self._seq = 0
        self._tracks: dict[str, deque[tuple[float, float, float, float, str]]] = {}  # uid -> (t, x, y, z, "[x,y,z]")
        self._plan_json: dict[str, tuple[DeclaredPlan, str]] = {}  # uid -> (plan, its JSON): plans change rarely
        self._lock = threading.Lock()
        self.latest: StreamFrame | None = None
        self.closed = False
        self.dropped = 0  # clients dropped for a send timeout

    @property
    def seq(self) -> int:
        """Frames built so far (the ``seq`` of the latest)."""
        return self._seq

    def track(self, uid: str) -> list[tuple[float, float, float, float]]:
        """A vehicle's kept track points, (t_s, x, y, z), oldest first."""
        with self._lock:
            return [p[:4] for p in self._tracks.get(uid, ())]

    # clients

    @property
    def clients(self) -> tuple[StreamClient, ...]:
        return tuple(self._clients.values())

    def register(self, flt: StreamFilter, peer: str = "") -> StreamClient:
        """A new client; it gets the latest frame at once. Raises HubFullError at max_clients."""
        if self.closed:
            raise HubFullError("the stream is shutting down")
        if len(self._clients) >= self.max_clients:
            raise HubFullError(f"too many stream clients ({self.max_clients}); try again later")
        client = StreamClient(self._next_id, flt, peer)
        self._next_id += 1
        self._clients[client.id] = client
        if self.latest is not None:
            client.offer(self.latest)
        self._count_changed()
        return client

    def unregister(self, client: StreamClient) -> None:
        if self._clients.pop(client.id, None) is not None:
            client.close()
            self._count_changed()

    def _count_changed(self) -> None:
        if self._on_clients is not None:
            self._on_clients(len(self._clients))

    # frames

    def _update_tracks(self, snap: LiveSnapshot) -> dict[str, tuple[str, str]]:
        """Add this cycle's positions to the tracks; every vehicle's track as JSON: positions, times."""
        now = snap.t_s if math.isfinite(snap.t_s) else self.clock()
        present = set()
        out: dict[str, tuple[str, str]] = {}
        for v in snap.vehicles:
            present.add(v.uid)
            track = self._tracks.get(v.uid)
            if track is None:
                track = self._tracks[v.uid] = deque(maxlen=TRACK_MAX_POINTS)
            p = v.position_enu_m
            t = v.position_t_s if v.position_t_s is not None and math.isfinite(v.position_t_s) else now
            if p is not None and all(math.isfinite(c) for c in p) and (not track or t - track[-1][0] >= TRACK_STEP_S * _TRACK_STEP_SHARE):
                x, y, z = (round(float(c), POS_DECIMALS) for c in p)
                track.append((t, x, y, z, _dumps([x, y, z])))
            while track and now - track[0][0] > TRACK_S:
                track.popleft()
            out[v.uid] = (f"[{','.join(q[4] for q in track)}]", f"[{','.join(f'{q[0]:.3f}' for q in track)}]")
        for uid in [u for u in self._tracks if u not in present]:
            del self._tracks[uid]
        for uid in [u for u in self._plan_json if u not in present]:
            del self._plan_json[uid]
        return out

    def _plan(self, uid: str, plans: PlanStore | None) -> str:
        plan = plans.get(uid) if plans is not None else None
        if plan is None:
            self._plan_json.pop(uid, None)
            return "null"
        cached = self._plan_json.get(uid)
        if cached is None or cached[0] is not plan:
            cached = self._plan_json[uid] = (plan, _dumps(plan_dict(plan)))
        return cached[1]

    def build(
        self,
        snap: LiveSnapshot,
        alerts: Sequence[tuple[LiveConflict, AlertLevel]] = (),
        plans: PlanStore | None = None,
        reference: LocalFrame | tuple[float, float, float] | None = None,
        *,
        force: bool = False,
    ) -> StreamFrame | None:
        """One cycle's frame. The tracks are updated whether or not anyone listens; the messages are
        only built when there are clients (or ``force``), otherwise None."""
        with self._lock:
            tracks = self._update_tracks(snap)
            self._seq += 1
            if not self._clients and not force:
                return None
            ids: list[str] = []
            sysids: list[str] = []
            parts: list[tuple[VehicleInfo, Forecast | None, tuple[str, str], str, str | None]] = []
            points: list[NDArray[np.float64]] = []
            owners: list[NDArray[np.intp]] = []
            for k, v in enumerate(snap.vehicles):
                reason = snap.errors.get(v.uid)
                fc = snap.forecasts.get(v.uid) if reason is None else None  # an invalid vehicle has no forecast
                parts.append((v, fc, tracks.get(v.uid, ("[]", "[]")), self._plan(v.uid, plans), reason))
                ids.append(v.uid)
                sysids.append(str(v.sysid))
                xy = [np.asarray(v.position_enu_m, dtype=float)[None, :2]] if v.position_enu_m is not None else []
                if fc is not None:
                    xy.append(np.asarray(fc.pos_m, dtype=float)[:, :2])
                if xy:
                    pts = np.concatenate(xy)
                    pts = pts[np.isfinite(pts).all(axis=1)]
                    points.append(pts)
                    owners.append(np.full(len(pts), k, dtype=np.intp))
            index = {uid: k for k, uid in enumerate(ids)}
            frame = StreamFrame(
                seq=self._seq,
                t_s=_num(snap.t_s, TIME_DECIMALS),
                reference=reference_dict(reference),
                ids=tuple(ids),
                sysids=tuple(sysids),
                alert_json=tuple(_dumps(alert_dict(c, level)) for c, level in alerts),
                alert_pairs=tuple((index.get(c.a, -1), index.get(c.b, -1)) for c, _ in alerts),
                points_xy=np.concatenate(points) if points else np.empty((0, 2)),
                owner=np.concatenate(owners) if owners else np.empty(0, dtype=np.intp),
                parts=parts,
            )
        frame.prepare(c.filter for c in list(self._clients.values()))
        return frame

    def publish(self, frame: StreamFrame | None) -> None:
        """Hand a frame to every client (event loop); None (nobody listened at build time) forgets the last."""
        self.latest = frame
        if frame is None:
            return
        for client in self._clients.values():
            client.offer(frame)

    async def publish_cycle(
        self,
        snap: LiveSnapshot,
        found: Iterable[LiveConflict],
        alerts: LiveAlerts | None,
        plans: PlanStore | None,
        reference: LocalFrame | tuple[float, float, float] | None,
    ) -> None:
        """After a live cycle: build its frame in a worker thread, then publish it."""
        levels = tracked_alerts(found, alerts)
        self.publish(await asyncio.to_thread(self.build, snap, levels, plans, reference))

    async def run_idle(self, period_s: float, reference: tuple[float, float, float] | None = None) -> None:
        """Without a bridge: an empty frame every period_s, so that clients see the stream is alive."""
        loop = asyncio.get_running_loop()
        while not self.closed:
            started = loop.time()
            self.publish(self.build(LiveSnapshot(t_s=self.clock()), (), None, reference))
            await asyncio.sleep(max(0.0, period_s - (loop.time() - started)))

    def close(self) -> None:
        """Shutdown: no new clients; every sender ends (its route closes the socket)."""
        self.closed = True
        for client in list(self._clients.values()):
            client.close()
