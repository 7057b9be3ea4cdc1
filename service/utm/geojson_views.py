"""The routes' answers as GeoJSON FeatureCollections (built with :mod:`service.utm.geojson`):
forecasts (the path, its interval tube, the tracking baseline), live vehicles (where each is now and
its track), and conflicts (both paths to the closest point of approach).

ENU answers are placed through the service's reference (:func:`service.utm.edge.edge_frame`; 409
without one), altitudes above the WGS-84 ellipsoid when its geoid undulation is known and AMSL
otherwise, said in each Feature's ``altitude_reference``; an answer already in WGS-84 (``frame=wgs84``)
keeps its own altitude reference. Times are on the service clock (``t_s``); the live objects also
carry them in UTC (``times``), the stateless ones not: their times are the caller's.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from service.bridge.view import VehicleInfo
from service.utm.edge import EdgeFrame, edge_frame, forecast_body_to_geo
from service.utm.geojson import GeoPath, conflict_feature, feature_collection, path_feature, point_feature, rfc3339, tube_feature
from service.utm.reference import Frame, UtcClock, service_reference
from sim.frames import AltitudeReference
from trajcast.errors import BridgeError

if TYPE_CHECKING:
    from service.live.forecasts import LiveSnapshot
    from service.schemas.requests import ConflictCheckRequest
    from service.schemas.responses import ConflictList
    from service.state import Services

TRACK_S = 60.0  # a vehicle's track: its last minute
TRACK_STEP_S = 1.0
FORECAST_KEYS = ("vehicle_type", "model", "status", "intent", "interval_level")
Collection = dict[str, Any]


def service_edge(services: Services) -> EdgeFrame:
    """The service's reference for ENU answers: ellipsoid heights when it can, else AMSL (NoReferenceError 409 without one)."""
    ref = service_reference(services)
    return edge_frame(services, AltitudeReference.WGS84 if ref.geoid_undulation_m is not None else AltitudeReference.AMSL)


def live_clock(services: Services) -> UtcClock:
    return UtcClock(services.bridge.clock if services.bridge is not None else time.monotonic)


def _path(t_s: NDArray[np.float64], geo: NDArray[np.float64], alt_reference: AltitudeReference) -> GeoPath:
    g = np.asarray(geo, dtype=float).reshape(-1, 3)
    return GeoPath(np.asarray(t_s, dtype=float), g[:, 0], g[:, 1], g[:, 2], alt_reference)


def forecast_features(services: Services, body: dict[str, Any], properties: dict[str, Any], clock: UtcClock | None) -> list[dict[str, Any]]:
    """A forecast's answer (ENU or WGS-84) as its path, its interval tube (when it has one) and its baseline."""
    geo = body if body.get("frame") == "wgs84" else forecast_body_to_geo(body, service_edge(services))
    alt = AltitudeReference(geo["alt_reference"])
    t = np.asarray(geo["t_s"], dtype=float)
    props = {k: geo.get(k) for k in FORECAST_KEYS} | properties
    path = _path(t, geo["positions_geo"], alt)
    out = [path_feature(path, props | {"kind": "forecast"}, clock)]
    hw = geo.get("half_width_m")
    if hw is not None and np.all(np.isfinite(np.asarray(hw, dtype=float))):
        hw = np.asarray(hw, dtype=float)
        out.append(tube_feature(path, hw[:, 0], hw[:, 1], hw[:, 2], properties=props | {"kind": "interval"}, clock=clock))
    out.append(path_feature(_path(t, geo["baseline_tracking_geo"], alt), props | {"kind": "baseline_tracking"}, clock))
    return out


def forecasts_geojson(services: Services, bodies: list[dict[str, Any]], live: bool = False) -> Collection:
    """Forecast answers (those of run_forecasts, or one live forecast) as one FeatureCollection;
    each Feature's ``index`` says which forecast of the request it belongs to."""
    clock = live_clock(services) if live else None
    return feature_collection([f for k, body in enumerate(bodies) for f in forecast_features(services, body, {"index": k}, clock)])


def vehicles_geojson(services: Services, vehicles: list[VehicleInfo]) -> Collection:
    """Each placed vehicle: a Point where it is now and a LineString of its last TRACK_S seconds."""
    placed = [v for v in vehicles if v.position_enu_m is not None and v.invalid_reason is None]
    if not placed:
        return feature_collection([])
    edge, clock = service_edge(services), live_clock(services)
    features = []
    for v in placed:
        assert v.position_enu_m is not None and v.position_t_s is not None
        props = {"id": v.uid, "sysid": v.sysid, "vehicle_type": v.vehicle_type, "mode": v.mode, "armed": v.armed, "link_state": v.link_state.value}
        [g] = edge.to_geo(np.array([v.position_enu_m]))
        now = {"kind": "position", "t_s": v.position_t_s, "time": rfc3339(clock, v.position_t_s)}
        features.append(point_feature(g[0], g[1], g[2], edge.alt_reference, props | now))
        try:
            h = services.history(v.uid, TRACK_S, TRACK_STEP_S)
        except BridgeError:  # gone since listed
            h = None
        if h is not None and h.t_s.size > 1:
            features.append(path_feature(_path(h.t_s, edge.to_geo(h.pos_enu_m), edge.alt_reference), props | {"kind": "track"}, clock))
    return feature_collection(features)


def _conflicts(result: ConflictList, paths: dict[str, GeoPath], clock: UtcClock | None) -> Collection:
    features = []
    for c in result.conflicts:
        if c.a in paths and c.b in paths:
            features.append(conflict_feature(paths[c.a], paths[c.b], c.t_cpa_s, c.model_dump() | {"mode": result.mode}, clock))
    return feature_collection(features)


def live_conflicts_geojson(services: Services, snap: LiveSnapshot | None, result: ConflictList) -> Collection:
    """Live conflicts: each vehicle's path from where it was at the cycle (its forecast; in ``state``
    mode the straight line of its velocity) to the closest point of approach."""
    if snap is None or not result.conflicts:
        return feature_collection([])
    edge, clock = service_edge(services), live_clock(services)
    by_id = {v.uid: v for v in snap.vehicles}
    paths: dict[str, GeoPath] = {}
    for uid in {x for c in result.conflicts for x in (c.a, c.b)}:
        v, fc = by_id.get(uid), snap.forecasts.get(uid)
        if v is None or v.position_enu_m is None or fc is None:
            continue
        p0 = np.asarray(v.position_enu_m, dtype=float)
        if result.mode == "state":
            t_end = max(c.t_cpa_s for c in result.conflicts if uid in (c.a, c.b))
            t = np.array([snap.t_s, max(t_end, snap.t_s + 1e-3)])
            pos = np.array([p0, p0 + np.asarray(v.velocity_enu_m_s or (0.0, 0.0, 0.0)) * (t[1] - t[0])])
        else:
            t, pos = np.append(snap.t_s, fc.t_s), np.vstack([p0, fc.pos_m])
        paths[uid] = _path(t, edge.to_geo(pos), edge.alt_reference)
    return _conflicts(result, paths, clock)


def check_conflicts_geojson(services: Services, req: ConflictCheckRequest, result: ConflictList) -> Collection:
    """A conflict check's conflicts, the submitted trajectories drawn to the closest point of approach
    (in the request's own WGS-84 positions, or placed through the service's reference)."""
    if not result.conflicts:
        return feature_collection([])
    t = np.asarray(req.t_s, dtype=float)
    wanted = [tr for tr in req.trajectories if any(tr.id in (c.a, c.b) for c in result.conflicts)]
    if req.frame is Frame.WGS84:
        paths = {tr.id: _path(t, np.asarray(tr.positions_geo), req.alt_reference) for tr in wanted}
    else:
        edge = service_edge(services)
        paths = {tr.id: _path(t, edge.to_geo(np.asarray(tr.positions_m, dtype=float)), edge.alt_reference) for tr in wanted}
    return _conflicts(result, paths, None)
