"""Requests and answers in WGS-84 at the API edge: converted to the service's ENU frame on the way
in and back on the way out, through :class:`sim.frames.GeoReference` (the one place of geodesy).

A request with ``frame: wgs84`` gives [lat_deg, lng_deg, alt_m] in its ``*_geo`` fields, the
altitude per its ``alt_reference``. It is read in the service's reference (:func:`edge_frame`); a
stateless request to a service that has none yet is read in a frame of its own at its first
position, and answered in the same frame, so nothing depends on a reference it does not need.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from service.utm.reference import Frame, NoReferenceError, check_altitude_reference, service_reference
from sim.frames import AltitudeReference, GeoReference

if TYPE_CHECKING:
    from service.schemas.requests import ConflictCheckRequest, ForecastRequest, History, Plan, PlanRequest
    from service.state import Services


@dataclass(frozen=True)
class EdgeFrame:
    """A geodetic reference and how it reads the request's altitudes."""

    ref: GeoReference
    alt_reference: AltitudeReference  # the request's (and its answer's) altitude reference
    own: bool = False  # a frame of the request's own (the service has no reference): its heights are the request's

    @property
    def _read_as(self) -> AltitudeReference:
        return AltitudeReference.AMSL if self.own else self.alt_reference

    def to_enu(self, geo: ArrayLike) -> NDArray[np.float64]:
        """(..., 3) [lat_deg, lng_deg, alt_m] -> (..., 3) ENU m."""
        g = np.asarray(geo, dtype=float)
        return self.ref.to_enu_m(g[..., 0], g[..., 1], g[..., 2], self._read_as)

    def to_geo(self, pos_enu_m: ArrayLike) -> NDArray[np.float64]:
        """(..., 3) ENU m -> (..., 3) [lat_deg, lng_deg, alt_m]; NaN rows stay NaN."""
        lat, lon, alt = self.ref.to_geodetic(np.asarray(pos_enu_m, dtype=float), self._read_as)
        return np.stack([lat, lon, alt], axis=-1)


def edge_frame(services: Services, alt_reference: AltitudeReference, first: Sequence[float] | None = None) -> EdgeFrame:
    """The frame a WGS-84 request is read in: the service's reference (AltitudeReferenceError, 422 on
    ``alt_reference``, when it cannot convert that altitude), else with ``first`` a frame at that point
    of the request's own, else NoReferenceError (409)."""
    try:
        ref = service_reference(services)
    except NoReferenceError:
        if first is None:
            raise
        return EdgeFrame(GeoReference(float(first[0]), float(first[1]), float(first[2])), alt_reference, own=True)
    check_altitude_reference(ref, alt_reference, "alt_reference")
    return EdgeFrame(ref, alt_reference)


def _enu_list(frame: EdgeFrame, geo: Sequence[Sequence[float]]) -> list[list[float]]:
    return frame.to_enu(np.asarray(geo, dtype=float).reshape(-1, 3)).tolist()


def history_to_enu(h: History, frame: EdgeFrame) -> History:
    if h.positions_geo is None or h.setpoints_geo is None:
        return h
    return h.model_copy(
        update={
            "positions_m": _enu_list(frame, h.positions_geo),
            "setpoints_m": _enu_list(frame, h.setpoints_geo),
            "positions_geo": None,
            "setpoints_geo": None,
        }
    )


def _waypoints_to_enu(waypoints: Sequence[Any], frame: EdgeFrame) -> list[Any]:
    geo = [w.position_geo for w in waypoints]
    enu = _enu_list(frame, geo) if geo else []
    return [w.model_copy(update={"position_m": p, "position_geo": None}) for w, p in zip(waypoints, enu, strict=True)]


def plan_to_enu(plan: Plan | None, frame: EdgeFrame) -> Plan | None:
    if plan is None:
        return None
    update = {kind: _waypoints_to_enu(getattr(plan, kind), frame) for kind in ("waypoints", "speed_waypoints") if getattr(plan, kind) is not None}
    return plan.model_copy(update=update)


def forecast_request_to_enu(services: Services, req: ForecastRequest) -> tuple[ForecastRequest, EdgeFrame | None]:
    """The request in the service's ENU frame, and the frame to answer in (None: it was ENU)."""
    if req.frame is Frame.ENU:
        return req, None
    first = req.history.positions_geo[0] if req.history.positions_geo else None
    frame = edge_frame(services, req.alt_reference, first)
    return req.model_copy(update={"history": history_to_enu(req.history, frame), "plan": plan_to_enu(req.plan, frame)}), frame


def plan_request_to_enu(services: Services, req: PlanRequest) -> PlanRequest:
    if req.frame is Frame.ENU:
        return req
    return req.model_copy(update={"waypoints": _waypoints_to_enu(req.waypoints, edge_frame(services, req.alt_reference))})


def conflict_request_to_enu(services: Services, req: ConflictCheckRequest) -> ConflictCheckRequest:
    if req.frame is Frame.ENU:
        return req
    first = next((tr.positions_geo[0] for tr in req.trajectories if tr.positions_geo), None)
    frame = edge_frame(services, req.alt_reference, first)
    trajectories = [tr.model_copy(update={"positions_m": _enu_list(frame, tr.positions_geo or []), "positions_geo": None}) for tr in req.trajectories]
    return req.model_copy(update={"trajectories": trajectories})


def forecast_body_to_geo(body: dict[str, Any], frame: EdgeFrame) -> dict[str, Any]:
    """A forecast's answer (service.routers.forecasts.forecast_body) in WGS-84: positions and the
    tracking baseline as [lat_deg, lng_deg, alt_m]; the interval as half-widths in metres along east,
    north and up (its box, which no latitude-longitude pair can state)."""
    out = dict(body)
    pos = np.asarray(body["positions_m"], dtype=float)
    lower, upper = body.get("lower_m"), body.get("upper_m")
    out["half_width_m"] = None if lower is None or upper is None else (np.asarray(upper, dtype=float) - np.asarray(lower, dtype=float)) / 2.0
    out["positions_geo"] = frame.to_geo(pos)
    out["baseline_tracking_geo"] = frame.to_geo(np.asarray(body["baseline_tracking_m"], dtype=float))
    out.update(positions_m=None, lower_m=None, upper_m=None, baseline_tracking_m=None, frame="wgs84", alt_reference=frame.alt_reference.value)
    return out
