"""The numbers and pieces of the live stream's messages (format in :mod:`service.stream`): rounding
(NaN and infinities as null), a vehicle's state, forecast, plan, WGS-84 position and conformance, an
alert; and what a zoomed-out view needs: positions quantised to a power of two metres
(:func:`quantum`, :func:`quantise`) and polylines decimated to that quantum (:func:`decimate`)."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from service.bridge.view import VehicleInfo
from service.conflicts.alerts import AlertLevel
from service.forecast import Forecast
from service.live.checks import VehicleState
from service.live.conflicts import LiveConflict
from service.live.plans import DeclaredPlan
from service.utm.conformance import ConformanceState, ConformanceStatus
from sim.frames import GeoReference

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


# ------------------------------------------------------------------------------------------ the zoom

QUANTUM_EXPONENTS = (-10, 12)  # quanta from 1/1024 m to 4096 m
COARSE_TIME_DECIMALS = 1  # times of decimated polylines: 0.1 s
COARSE_SPEED_DECIMALS = 1  # velocities and ages in a zoomed-out detail: 0.1 m/s, 0.1 s
HEADING_STEP_DEG = 10  # a point's heading, to what an arrow on a map can show
HEADING_MIN_SPEED_M_S = 0.3  # slower: no heading


def quantum(m_per_px: float | None) -> float | None:
    """The position quantum for a map of ``m_per_px`` metres per pixel: the largest power of two
    metres not above it (a quantum is never more than a pixel), clamped to [1/1024, 4096] m; None
    (no zoom given): None, full precision (mm)."""
    if m_per_px is None:
        return None
    lo, hi = QUANTUM_EXPONENTS
    return 2.0 ** min(max(math.floor(math.log2(m_per_px)), lo), hi)


def quantise(a: NDArray[np.float64] | Sequence[float] | None, q: float | None) -> Any:
    """Nested lists rounded to the quantum q (integers when q >= 1 m; mm when q is None); NaN,
    infinities and values beyond 1e15 as None."""
    if a is None:
        return None
    if q is None:
        return _arr(a, POS_DECIMALS)
    arr = np.asarray(a, dtype=float)
    finite = np.isfinite(arr) & (np.abs(arr) < 1e15)
    steps = np.round(np.where(finite, arr, 0.0) / q)
    values: NDArray[Any] = steps.astype(np.int64) * int(q) if q >= 1 else steps * q
    if finite.all():
        return values.tolist()
    out = values.astype(object)
    out[~finite] = None
    return out.tolist()


def heading_deg(vel: NDArray[np.float64]) -> NDArray[np.float64]:
    """Compass headings (degrees clockwise from north, y) of (N, 3) velocities, in HEADING_STEP_DEG
    steps; NaN when slower than HEADING_MIN_SPEED_M_S or unknown."""
    speed = np.hypot(vel[:, 0], vel[:, 1])
    with np.errstate(invalid="ignore"):
        deg = np.round(np.degrees(np.arctan2(vel[:, 0], vel[:, 1])) / HEADING_STEP_DEG) * HEADING_STEP_DEG % 360
    return np.where(speed >= HEADING_MIN_SPEED_M_S, deg, np.nan)


def decimate(points: NDArray[np.float64], tolerance: float) -> NDArray[np.intp]:
    """The indices of a polyline's points to keep so that none left out is farther than
    ``tolerance`` from the segment that replaces it (Douglas-Peucker; the first and last always kept).
    Rows with a non-finite value are left out."""
    pts = np.asarray(points, dtype=float)
    rows = np.flatnonzero(np.isfinite(pts).all(axis=1))
    n = len(rows)
    if n <= 2:
        return rows
    pts = pts[rows]
    keep = np.zeros(n, dtype=bool)
    keep[0] = keep[-1] = True
    stack = [(0, n - 1)]
    while stack:
        i, j = stack.pop()
        if j - i < 2:
            continue
        a, ab = pts[i], pts[j] - pts[i]
        rel = pts[i + 1 : j] - a
        length2 = float(ab @ ab)
        t = np.clip(rel @ ab / length2, 0.0, 1.0) if length2 > 0 else np.zeros(len(rel))
        d = np.linalg.norm(rel - t[:, None] * ab, axis=1)
        m = int(np.argmax(d))
        if d[m] > tolerance:
            keep[i + 1 + m] = True
            stack += [(i, i + 1 + m), (i + 1 + m, j)]
    return rows[keep]


# ------------------------------------------------------------------------------------- the pieces


def forecast_dict(fc: Forecast, q: float | None = None) -> dict[str, Any]:
    """A forecast; with a quantum q, decimated to it (its horizontal path and half-width) and rounded to it."""
    if q is None:
        return {
            "model": fc.model,
            "t_s": _arr(fc.t_s, TIME_DECIMALS),
            "positions_m": _arr(fc.pos_m, POS_DECIMALS),
            "half_width_m": _arr(fc.half_width_m, WIDTH_DECIMALS),
            "level": _num(fc.level, 4),
        }
    pos = np.asarray(fc.pos_m, dtype=float)
    hw = None if fc.half_width_m is None else np.asarray(fc.half_width_m, dtype=float)
    shape = pos[:, :2] if hw is None else np.column_stack([pos[:, :2], hw[:, :2].max(axis=1)])
    kept = decimate(shape, q)
    return {
        "model": fc.model,
        "t_s": _arr(np.asarray(fc.t_s, dtype=float)[kept], COARSE_TIME_DECIMALS),
        "positions_m": quantise(pos[kept], q),
        "half_width_m": None if hw is None else quantise(hw[kept], q),
        "level": _num(fc.level, 4),
    }


def plan_dict(plan: DeclaredPlan, q: float | None = None) -> dict[str, Any]:
    """A declared plan; with a quantum q, decimated and rounded to it."""
    if q is None:
        return {"t_s": _arr(plan.t_s, TIME_DECIMALS), "positions_m": _arr(plan.pos_m, POS_DECIMALS)}
    kept = decimate(np.asarray(plan.pos_m, dtype=float), q)
    return {"t_s": _arr(np.asarray(plan.t_s, dtype=float)[kept], COARSE_TIME_DECIMALS), "positions_m": quantise(np.asarray(plan.pos_m)[kept], q)}


def track_json(track: Sequence[tuple[float, float, float, float, str]], q: float | None = None) -> tuple[str, str]:
    """A track's (t, x, y, z, "[x,y,z]") points as JSON: positions, times; with a quantum q,
    decimated and rounded to it."""
    if q is None:
        return f"[{','.join(p[4] for p in track)}]", f"[{','.join(f'{p[0]:.3f}' for p in track)}]"
    if not track:
        return "[]", "[]"
    arr = np.array([p[:4] for p in track], dtype=float)
    kept = decimate(arr[:, 1:], q)
    return dumps(quantise(arr[kept, 1:], q)), dumps(_arr(arr[kept, 0], COARSE_TIME_DECIMALS))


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


def vehicle_state_dict(
    v: VehicleInfo, invalid_reason: str | None = None, conformance: ConformanceStatus | None = None, q: float | None = None
) -> dict[str, Any]:
    """A vehicle's state in the stream (names as in GET /v1/vehicles), without track, plan and forecast;
    ``invalid_reason``: why the live cycle could not forecast it (the bridge's own reason otherwise);
    ``conformance``: to its declared intent (GET /v1/conformance's entry), None without one; with a
    quantum q, positions rounded to it, velocity and data age to 0.1."""
    reason = invalid_reason if invalid_reason is not None else v.invalid_reason
    if q is not None:
        vec = None if v.position_enu_m is None or not all(math.isfinite(c) for c in v.position_enu_m) else v.position_enu_m
        sp = None if v.setpoint_enu_m is None or not all(math.isfinite(c) for c in v.setpoint_enu_m) else v.setpoint_enu_m
        coarse = {
            "position_enu_m": quantise(vec, q),
            "velocity_enu_m_s": _vec(v.velocity_enu_m_s, COARSE_SPEED_DECIMALS),
            "setpoint_enu_m": quantise(sp, q),
            "data_age_s": _num(v.data_age_s, COARSE_SPEED_DECIMALS),
        }
    else:
        coarse = {
            "position_enu_m": _vec(v.position_enu_m),
            "velocity_enu_m_s": _vec(v.velocity_enu_m_s),
            "setpoint_enu_m": _vec(v.setpoint_enu_m),
            "data_age_s": _num(v.data_age_s, TIME_DECIMALS),
        }
    return {
        "id": v.uid,
        "sysid": v.sysid,
        "vehicle_type": v.vehicle_type,
        "link_state": v.link_state.value,
        "mode": v.mode,
        "armed": v.armed,
        "landed_state": v.landed_state.name.lower(),
        **coarse,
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


def vehicle_detail_json(
    k: int,
    v: VehicleInfo,
    fc: Forecast | None,
    track: Sequence[tuple[float, float, float, float, str]],
    plan: tuple[DeclaredPlan, str] | None,
    invalid_reason: str | None = None,
    geo: dict[str, Any] | None = None,
    conformance: ConformanceStatus | None = None,
    q: float | None = None,
) -> str:
    """A vehicle's detail, as JSON: its key k, state, WGS-84 position (``geo``: :func:`geo_positions`),
    track, plan (with its JSON in full, serialised once) and forecast; with a quantum q, its numbers
    rounded and its polylines decimated to it."""
    state = dumps({"k": k, **vehicle_state_dict(v, invalid_reason, conformance, q)})
    positions, times = track_json(track, q)
    plan_json = "null" if plan is None else plan[1] if q is None else dumps(plan_dict(plan[0], q))
    fc_json = dumps(forecast_dict(fc, q)) if fc is not None else "null"
    geo_json = dumps(geo) if geo is not None else "null"
    return f'{state[:-1]},"position_geo":{geo_json},"track_enu_m":{positions},"track_t_s":{times},"plan":{plan_json},"forecast":{fc_json}}}'


def alert_id(a: str, b: str | None = None) -> str:
    """An alert's id in the stream: ``"a|b"`` for a pair, ``"conformance|uid"`` for a vehicle off its intent."""
    return f"conformance|{a}" if b is None else f"{a}|{b}"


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
