"""The JSON of the live stream's snapshot messages (format in :mod:`service.stream`), built once per
cycle: :class:`FrameBuilder` keeps every vehicle's recent track and the JSON of its declared plan from
one cycle to the next, and turns a cycle into a :class:`StreamFrame`, whose vehicles and alerts are
serialised once (numbers rounded, NaN and infinities as null) with the points the area filter looks at
gathered in one array. A client's message is then the frame's pieces that pass its filter, joined
(:meth:`StreamFrame.render`, cached per distinct filter and skipped count)."""

from __future__ import annotations

import json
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
from service.forecast import Forecast
from service.live.checks import VehicleState
from service.live.conflicts import LiveConflict
from service.live.forecasts import LiveSnapshot
from service.live.plans import DeclaredPlan, PlanStore
from service.schemas.stream import StreamFilter
from service.utm.conformance import ConformanceState, ConformanceStatus
from sim.frames import GeoReference

TRACK_S = 60.0  # how much of a vehicle's past track the stream shows
TRACK_STEP_S = 1.0  # one track point about every second
# a point is kept when at least this share of a step has passed since the last one (a 1 s cycle that
# runs a little early still adds its point)
_TRACK_STEP_SHARE = 0.9
TRACK_MAX_POINTS = math.ceil(TRACK_S / (TRACK_STEP_S * _TRACK_STEP_SHARE)) + 2  # the deque's hard bound

# decimals of the numbers in a message: mm for positions, cm for interval half-widths, ms for times
POS_DECIMALS = 3
WIDTH_DECIMALS = 2
TIME_DECIMALS = 3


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


def dumps(obj: Any) -> str:
    """Compact JSON, NaN and infinities refused (the numbers are made finite or None before)."""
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


def reference_dict(frame: GeoReference | tuple[float, float, float] | None) -> dict[str, float | None] | None:
    """The frame's origin (alt_m: AMSL), with its ellipsoid height when the geoid undulation is known."""
    if frame is None:
        return None
    if isinstance(frame, GeoReference):
        return {"lat_deg": frame.lat_deg, "lon_deg": frame.lon_deg, "alt_m": frame.alt_m, "alt_wgs84_m": frame.alt_wgs84_m}
    lat, lon, alt = frame
    return {"lat_deg": float(lat), "lon_deg": float(lon), "alt_m": float(alt), "alt_wgs84_m": None}


GEO_DECIMALS = 7  # degrees: 1e-7 deg is 1.1 cm, MAVLink's own resolution


def geo_positions(vehicles: Sequence[VehicleInfo], reference: GeoReference | tuple[float, float, float] | None) -> list[dict[str, Any] | None]:
    """Each vehicle's position in WGS-84 (one conversion for all; None without a position or a
    reference): lat_deg, lng_deg, alt_amsl_m, and alt_wgs84_m when the geoid undulation is known."""
    if not isinstance(reference, GeoReference) or not vehicles:
        return [None] * len(vehicles)
    pos = np.array([v.position_enu_m if v.position_enu_m is not None else (np.nan,) * 3 for v in vehicles], dtype=float).reshape(-1, 3)
    lat, lon, alt = reference.to_geodetic(pos)
    n_m = reference.geoid_undulation_m
    out: list[dict[str, Any] | None] = []
    for a, b, c in zip(lat.tolist(), lon.tolist(), alt.tolist(), strict=True):
        if not (math.isfinite(a) and math.isfinite(b) and math.isfinite(c)):
            out.append(None)
            continue
        h = None if n_m is None else round(c + n_m, POS_DECIMALS)
        out.append({"lat_deg": round(a, GEO_DECIMALS), "lng_deg": round(b, GEO_DECIMALS), "alt_amsl_m": round(c, POS_DECIMALS), "alt_wgs84_m": h})
    return out


def vehicle_state_dict(v: VehicleInfo, invalid_reason: str | None = None, conformance: ConformanceStatus | None = None) -> dict[str, Any]:
    """A vehicle's state in the stream (names as in GET /v1/vehicles), without track, plan and forecast;
    ``invalid_reason``: why the live cycle could not forecast it (the bridge's own reason otherwise);
    ``conformance``: to its declared intent (GET /v1/conformance's entry), None without one."""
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
        "conformance": None if conformance is None else _conformance_dict(conformance),
    }


def _conformance_dict(c: ConformanceStatus) -> dict[str, Any]:
    return {k: round(v, TIME_DECIMALS) if isinstance(v, float) else v for k, v in c.as_dict().items() if k != "uid"}


CONFORMANCE_LEVEL = {ConformanceState.PREDICTED_NONCONFORMING: AlertLevel.CAUTION, ConformanceState.NONCONFORMING: AlertLevel.WARNING}


def conformance_alert_dict(c: ConformanceStatus) -> dict[str, Any]:
    """A vehicle not conforming, as an alert of the stream: ``kind "conformance"``, its vehicle, a level
    (caution: predicted, warning: outside now) and its conformance entry."""
    return {"kind": "conformance", "vehicle": c.uid, "level": CONFORMANCE_LEVEL[c.state].name.lower(), **_conformance_dict(c)}


def vehicle_json(
    v: VehicleInfo,
    fc: Forecast | None,
    track: tuple[str, str],
    plan_json: str,
    invalid_reason: str | None = None,
    geo: dict[str, Any] | None = None,
    conformance: ConformanceStatus | None = None,
) -> str:
    """A vehicle of a snapshot message, as JSON; its track (positions, times) and plan are given
    serialised (they change little from one cycle to the next, and are serialised once); ``geo``: its
    position in WGS-84 (:func:`geo_positions`); ``conformance``: to its declared intent."""
    state = dumps(vehicle_state_dict(v, invalid_reason, conformance))
    fc_json = dumps(forecast_dict(fc)) if fc is not None else "null"
    geo_json = dumps(geo) if geo is not None else "null"
    return f'{state[:-1]},"position_geo":{geo_json},"track_enu_m":{track[0]},"track_t_s":{track[1]},"plan":{plan_json},"forecast":{fc_json}}}'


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
    # per vehicle: state, forecast, track, plan JSON, invalid reason, WGS-84 position, conformance
    parts: list[tuple[VehicleInfo, Forecast | None, tuple[str, str], str, str | None, dict[str, Any] | None, ConformanceStatus | None]]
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
            head = dumps({"type": "snapshot", "seq": self.seq, "t_s": self.t_s, "skipped": skipped, "reference": self.reference})
            text = self._messages[key] = f"{head[:-1]},{self.body(flt)}}}"
        return text


class FrameBuilder:
    """The stream's memory from one cycle to the next (every vehicle's track, its plan's JSON, the frame
    count) and the building of a cycle's frame. :meth:`build` runs in a worker thread or the event loop,
    never concurrently with itself; the tracks are guarded by a lock all the same."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self.clock = clock
        self._seq = 0
        self._tracks: dict[str, deque[tuple[float, float, float, float, str]]] = {}  # uid -> (t, x, y, z, "[x,y,z]")
        self._plan_json: dict[str, tuple[DeclaredPlan, str]] = {}  # uid -> (plan, its JSON): plans change rarely
        self._lock = threading.Lock()

    @property
    def seq(self) -> int:
        """Frames built so far (the ``seq`` of the latest)."""
        return self._seq

    def track(self, uid: str) -> list[tuple[float, float, float, float]]:
        """A vehicle's kept track points, (t_s, x, y, z), oldest first."""
        with self._lock:
            return [p[:4] for p in self._tracks.get(uid, ())]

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
                track.append((t, x, y, z, dumps([x, y, z])))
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
            cached = self._plan_json[uid] = (plan, dumps(plan_dict(plan)))
        return cached[1]

    def build(
        self,
        snap: LiveSnapshot,
        alerts: Sequence[tuple[LiveConflict, AlertLevel]] = (),
        plans: PlanStore | None = None,
        reference: GeoReference | tuple[float, float, float] | None = None,
        *,
        serialise: bool = True,
        conformance: Mapping[str, ConformanceStatus] | None = None,
    ) -> StreamFrame | None:
        """One cycle: the tracks updated and the frame counted, always; its frame when ``serialise``, else None
        (nobody listens: no message is built). ``conformance``: the cycle's, by vehicle id; each vehicle
        not conforming adds an alert."""
        with self._lock:
            tracks = self._update_tracks(snap)
            self._seq += 1
            if not serialise:
                return None
            ids: list[str] = []
            sysids: list[str] = []
            parts: list[tuple[VehicleInfo, Forecast | None, tuple[str, str], str, str | None, dict[str, Any] | None, ConformanceStatus | None]] = []
            geo = geo_positions(snap.vehicles, reference)
            conformance = conformance or {}
            points: list[NDArray[np.float64]] = []
            owners: list[NDArray[np.intp]] = []
            for k, v in enumerate(snap.vehicles):
                reason = snap.errors.get(v.uid)
                fc = snap.forecasts.get(v.uid) if reason is None else None  # an invalid vehicle has no forecast
                parts.append((v, fc, tracks.get(v.uid, ("[]", "[]")), self._plan(v.uid, plans), reason, geo[k], conformance.get(v.uid)))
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
            off = [c for c in conformance.values() if c.state is not ConformanceState.CONFORMING]
            return StreamFrame(
                seq=self._seq,
                t_s=_num(snap.t_s, TIME_DECIMALS),
                reference=reference_dict(reference),
                ids=tuple(ids),
                sysids=tuple(sysids),
                alert_json=tuple(dumps(alert_dict(c, level)) for c, level in alerts) + tuple(dumps(conformance_alert_dict(c)) for c in off),
                alert_pairs=tuple((index.get(c.a, -1), index.get(c.b, -1)) for c, _ in alerts) + tuple((index.get(c.uid, -1), -1) for c in off),
                points_xy=np.concatenate(points) if points else np.empty((0, 2)),
                owner=np.concatenate(owners) if owners else np.empty(0, dtype=np.intp),
                parts=parts,
            )
