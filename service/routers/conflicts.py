"""Conflicts: GET /v1/conflicts from the live forecasts, POST /v1/conflicts/check for submitted
trajectories. Forecast-based, uncertainty-aware (minima widened by the 90 % intervals) or
state-based (straight lines from the current state, as BlueSky does), chosen by ``mode``. Live
alerts at the service's default minima carry the tracked level (M of N, hysteresis)."""

from __future__ import annotations

import math

import numpy as np
from fastapi import APIRouter, HTTPException, Query

from service.conflicts.alerts import AlertLevel, level_for
from service.conflicts.engine import Conflict, detect
from service.conflicts.live import ConflictMode, LiveConflict, Minima, live_conflicts
from service.deps import ReadPrincipal, ServicesDep, WritePrincipal
from service.schemas.requests import ConflictCheckRequest
from service.schemas.responses import AUTH_ERRORS, JSON_BODY_ERRORS, ConflictList, ConflictOut, error_responses
from trajcast.errors import TrajcastError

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


@router.get("", response_model=ConflictList, summary="pairs of live vehicles whose forecasts lose separation")
async def get_conflicts(
    services: ServicesDep,
    _: ReadPrincipal,
    horizon_s: float = Query(60.0, gt=0, le=600, allow_inf_nan=False),
    h_sep_m: float | None = Query(None, gt=0, le=100_000, allow_inf_nan=False),
    v_sep_m: float | None = Query(None, gt=0, le=100_000, allow_inf_nan=False),
    mode: ConflictMode = ConflictMode.FORECAST,
) -> ConflictList:
    s = services.settings
    if services.live is None:
        return ConflictList(t_now_s=0.0, horizon_s=horizon_s, mode=mode.value, conflicts=[])
    if horizon_s > s.live_horizon_s:
        raise HTTPException(422, detail=f"horizon_s: live forecasts reach {s.live_horizon_s:g} s")
    snap = services.live.snapshot
    configured = s.minima()
    # minima given in the query apply to every vehicle; otherwise the configured ones, per vehicle type
    minima = configured if h_sep_m is None and v_sep_m is None else Minima(h_sep_m or s.h_sep_m, v_sep_m or s.v_sep_m)
    try:
        found: list[LiveConflict] = live_conflicts(snap, mode, horizon_s, minima)
    except TrajcastError as err:
        raise HTTPException(422, detail=str(err)) from err
    tracked = mode is ConflictMode.FORECAST and minima is configured  # the live loop's alert levels are for these
    out = []
    for c in found:
        level = (services.alerts.reported(c.a, c.b) if tracked else None) or c.alert
        out.append(_out(c.a, c.b, c.conflict, c.time_to_loss_s, level))
    return ConflictList(t_now_s=snap.t_s if math.isfinite(snap.t_s) else 0.0, horizon_s=horizon_s, mode=mode.value, conflicts=out)


@router.post("/check", response_model=ConflictList, responses=error_responses(*JSON_BODY_ERRORS), summary="conflicts among submitted trajectories")
async def check(req: ConflictCheckRequest, _: WritePrincipal) -> ConflictList:
    t = np.asarray(req.t_s, dtype=float)
    pos = np.array([tr.positions_m for tr in req.trajectories], dtype=float)
    widen_h = widen_v = None
    if req.uncertainty:
        hw = np.array([tr.half_width_m if tr.half_width_m is not None else np.zeros((t.size, 3)) for tr in req.trajectories], dtype=float)
        widen_h, widen_v = np.hypot(hw[..., 0], hw[..., 1]), hw[..., 2]
    try:
        found = detect(t, pos, req.h_sep_m, req.v_sep_m, widen_h, widen_v)
    except TrajcastError as err:
        raise HTTPException(422, detail=str(err)) from err
    ids = [tr.id for tr in req.trajectories]
    mode = ConflictMode.UNCERTAINTY if req.uncertainty else ConflictMode.FORECAST
    now = float(t[0])
    conflicts = [_out(ids[c.i], ids[c.j], c, max(0.0, c.t_first_loss_s - now), level_for(c.t_first_loss_s - now)) for c in found]
    return ConflictList(t_now_s=now, horizon_s=float(t[-1] - t[0]), mode=mode.value, conflicts=conflicts)
