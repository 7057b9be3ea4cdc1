"""Conflicts: GET /v1/conflicts from the live forecasts, POST /v1/conflicts/check for submitted
trajectories. Forecast-based, uncertainty-aware (minima widened by the 90 % intervals) or
state-based (straight lines from the current state, as BlueSky does), chosen by ``mode``. Live
alerts at the service's default minima carry the tracked level (M of N, hysteresis).

Both answer the worst ``limit`` conflicts (capped at max_conflicts and by max_response_bytes), worst
first: the earliest first loss, then the smallest horizontal distance at the closest approach, then
by (a, b) in input order; ``truncated`` and ``total_at_least`` tell what was left out. The detection runs
in a bounded pool of worker threads with a timeout (:mod:`service.heavy`): 503 with Retry-After when
it times out or the pool is busy. A check beyond max_check_trajectories or the point limits is 413
(TooLargeError)."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
from fastapi import APIRouter, HTTPException, Query

from service.conflicts.alerts import AlertLevel, level_for, pair_key
from service.conflicts.engine import Conflict, detect_worst
from service.deps import GeoJSONWanted, ReadPrincipal, ServicesDep, WritePrincipal
from service.heavy import BusyError, WorkTimeoutError
from service.live.conflicts import ConflictMode, LiveConflictSet, Minima, find_live_conflicts
from service.schemas.geojson import GEOJSON_RESPONSES, geojson_response
from service.schemas.requests import ConflictCheckRequest
from service.schemas.responses import AUTH_ERRORS, JSON_BODY_ERRORS, AlertList, AlertOut, ConflictList, ConflictOut, error_responses
from service.settings import ServiceSettings
from service.utm.edge import conflict_request_to_enu
from service.utm.geojson_views import check_conflicts_geojson, live_conflicts_geojson
from trajcast.errors import TooLargeError

router = APIRouter(prefix="/v1/conflicts", tags=["conflicts"], responses=error_responses(*AUTH_ERRORS, 422))


def _out(a: str, b: str, c: Conflict, ttl: float, alert: AlertLevel) -> ConflictOut:
    return ConflictOut(
        a=a,
        b=b,
        t_first_loss_s=c.t_first_loss_s,
        time_to_loss_s=ttl,
        t_cpa_s=c.t_cpa_s,
        h_dist_cpa_m=c.h_dist_cpa_m,
        v_dist_cpa_m=c.v_dist_cpa_m,
        h_sep_m=c.h_sep_m,
        v_sep_m=c.v_sep_m,
        alert=alert.name.lower(),
    )


CONFLICT_OUT_BYTES = 400  # a ConflictOut in JSON, generously (ids of 128 characters, every number long)
HEAVY_ERRORS = error_responses(413, 503)  # limits of the request; the conflict check timed out or every slot is busy
LIMIT_QUERY = Query(None, ge=1, description="at most this many conflicts, the worst first; capped at the service's max_conflicts")
MAX_VEHICLES_QUERY = 100
VEHICLES_QUERY = Query(
    None,
    max_length=2048,  # a URL stays well inside what HTTP servers take
    description="comma-separated vehicle ids or system ids: only the conflicts that involve one of them (applied before limit)",
)


def parse_vehicles(text: str | None) -> frozenset[str] | None:
    """``vehicles`` of GET /v1/conflicts: ids or system ids, comma-separated (HTTPException 422 naming it)."""
    if text is None:
        return None
    items = frozenset(x.strip() for x in text.split(",") if x.strip())
    if not items:
        raise HTTPException(422, detail="vehicles: give at least one vehicle id or system id")
    if len(items) > MAX_VEHICLES_QUERY:
        raise HTTPException(422, detail=f"vehicles: at most {MAX_VEHICLES_QUERY} (got {len(items)})")
    return items


def _cap(services: ServicesDep, limit: int | None) -> int:
    """The number of conflicts an answer may hold: limit, max_conflicts, and what fits max_response_bytes."""
    s = services.settings
    return max(1, min(limit or s.max_conflicts, s.max_conflicts, s.max_response_bytes // CONFLICT_OUT_BYTES))


async def _heavy(services: ServicesDep, fn: Callable[[], ConflictList], what: str) -> ConflictList:
    try:
        return await services.heavy.run(fn, what)
    except (BusyError, WorkTimeoutError):  # 503 with Retry-After
        services.metrics.rejected.labels("overload").inc()
        raise


@router.get(
    "", response_model=ConflictList, responses={**error_responses(503), **GEOJSON_RESPONSES}, summary="pairs of live vehicles whose forecasts lose separation"
)
async def get_conflicts(
    services: ServicesDep,
    _: ReadPrincipal,
    geojson: GeoJSONWanted,
    horizon_s: float = Query(60.0, gt=0, le=600, allow_inf_nan=False),
    h_sep_m: float | None = Query(None, gt=0, le=100_000, allow_inf_nan=False),
    v_sep_m: float | None = Query(None, gt=0, le=100_000, allow_inf_nan=False),
    mode: ConflictMode = ConflictMode.FORECAST,
    limit: int | None = LIMIT_QUERY,
    vehicles: str | None = VEHICLES_QUERY,
) -> Any:
    s = services.settings
    wanted = parse_vehicles(vehicles)
    if services.live is None:
        none = ConflictList(t_now_s=0.0, horizon_s=horizon_s, mode=mode.value, conflicts=[])
        return geojson_response(live_conflicts_geojson(services, None, none)) if geojson else none
    if horizon_s > s.live_horizon_s:
        raise HTTPException(422, detail=f"horizon_s: live forecasts reach {s.live_horizon_s:g} s")
    cycle = services.last_cycle  # the live loop's latest result: one cycle's forecasts, conflicts and levels
    snap = cycle.snapshot
    configured = s.minima()
    # minima given in the query apply to every vehicle; otherwise the configured ones, per vehicle type
    minima = configured if h_sep_m is None and v_sep_m is None else Minima(h_sep_m or s.h_sep_m, v_sep_m or s.v_sep_m)
    tracked = mode is ConflictMode.FORECAST and minima is configured  # the live loop's alert levels are for these
    k = _cap(services, limit)

    involving = None
    if wanted is not None:
        sysid_of = {v.uid: str(v.sysid) for v in snap.vehicles}

        def involving(uid: str) -> bool:
            return uid in wanted or sysid_of.get(uid) in wanted

    def answer(found: LiveConflictSet) -> ConflictList:
        out = []
        for c in found.conflicts:
            level = (cycle.reported(c.a, c.b) if tracked else None) or c.alert
            out.append(_out(c.a, c.b, c.conflict, c.time_to_loss_s, level))
        t_now = snap.t_s if math.isfinite(snap.t_s) else 0.0
        return ConflictList(t_now_s=t_now, horizon_s=horizon_s, mode=mode.value, conflicts=out, truncated=found.truncated, total_at_least=found.total_at_least)

    # the live loop's own answer (forecast mode, its horizon and minima, this cycle): no work again
    cached = cycle.cached(horizon_s, minima, k) if mode is ConflictMode.FORECAST and wanted is None else None

    def work() -> ConflictList:
        return answer(find_live_conflicts(snap, mode, horizon_s, minima, k, involving))

    result = answer(cached) if cached is not None else await _heavy(services, work, "the live conflicts")
    return geojson_response(live_conflicts_geojson(services, snap, result)) if geojson else result


def check_limits(req: ConflictCheckRequest, settings: ServiceSettings) -> None:
    """TooLargeError naming the field when a check asks for more than the settings allow."""
    n, t = len(req.trajectories), len(req.t_s)
    if n > settings.max_check_trajectories:
        raise TooLargeError(f"trajectories: at most {settings.max_check_trajectories} per request (got {n})")
    if t > settings.max_check_points_per_trajectory:
        raise TooLargeError(f"t_s: at most {settings.max_check_points_per_trajectory} points per trajectory (got {t})")
    if n * t > settings.max_check_points:
        raise TooLargeError(f"trajectories: {n} x {t} = {n * t} points, at most {settings.max_check_points} per request")


@router.get("/alerts", response_model=AlertList, summary="the live pairs alerted now: their tracked level (raised M of N, lowered with hysteresis)")
async def get_alerts(services: ServicesDep, _: ReadPrincipal) -> AlertList:
    """The alert of each pair as an operator sees it: raised once M of the last N cycles found a
    conflict, held through a cycle that misses it, lowered after the hysteresis."""
    cycle = services.last_cycle
    found = {pair_key(c.a, c.b): c for c in cycle.conflicts.conflicts}
    out = []
    for (a, b), level in sorted(cycle.levels.items(), key=lambda kv: (-int(kv[1]), kv[0])):
        if level <= AlertLevel.NONE:
            continue
        c = found.get((a, b))
        out.append(AlertOut(a=a, b=b, level=level.name.lower(), conflict=_out(c.a, c.b, c.conflict, c.time_to_loss_s, level) if c else None))
    t_now = cycle.snapshot.t_s if math.isfinite(cycle.snapshot.t_s) else 0.0
    return AlertList(t_now_s=t_now, alerts=out)


@router.post(
    "/check",
    response_model=ConflictList,
    responses={**error_responses(*JSON_BODY_ERRORS, *HEAVY_ERRORS), **GEOJSON_RESPONSES},
    summary="conflicts among submitted trajectories (the worst first, at most limit)",
)
async def check(req: ConflictCheckRequest, services: ServicesDep, _: WritePrincipal, geojson: GeoJSONWanted, limit: int | None = LIMIT_QUERY) -> Any:
    check_limits(req, services.settings)
    k = _cap(services, limit)

    def work() -> ConflictList:
        enu = conflict_request_to_enu(services, req)  # frame wgs84: through the service's reference
        t = np.asarray(req.t_s, dtype=float)
        pos = np.array([tr.positions_m for tr in enu.trajectories], dtype=float)
        widen_h = widen_v = None
        if req.uncertainty:
            hw = np.array([tr.half_width_m if tr.half_width_m is not None else np.zeros((t.size, 3)) for tr in req.trajectories], dtype=float)
            widen_h, widen_v = np.hypot(hw[..., 0], hw[..., 1]), hw[..., 2]
        found = detect_worst(t, pos, req.h_sep_m, req.v_sep_m, widen_h, widen_v, limit=k)
        ids = [tr.id for tr in req.trajectories]
        mode = ConflictMode.UNCERTAINTY if req.uncertainty else ConflictMode.FORECAST
        now = float(t[0])
        conflicts = [_out(ids[c.i], ids[c.j], c, max(0.0, c.t_first_loss_s - now), level_for(c.t_first_loss_s - now)) for c in found.conflicts]
        return ConflictList(
            t_now_s=now,
            horizon_s=float(t[-1] - t[0]),
            mode=mode.value,
            conflicts=conflicts,
            truncated=found.truncated,
            total_at_least=found.total_at_least,
        )

    result = await _heavy(services, work, "the conflict check")
    return geojson_response(check_conflicts_geojson(services, req, result)) if geojson else result
