"""The intent spread's fit (service/intent_spread.json), for ``trajcast bench intent --write`` and
``trajcast bench missions --write``: one fit over both kinds of simulated traffic.

Forecasts of smooth-turn flights (``trajcast bench intent``'s samples) and of fleet vehicles flying
missions (``trajcast bench missions``'s) are pooled per intent source: declared plan, streamed
setpoints and nothing from both; the mission from the missions only. In each cell (lead time, speed
class, turn class; :class:`service.intent.SpreadTable`) the numbers are the smallest that make the 90 %
interval hold 95 % of the samples east and north together, then 90 % on all three axes: first the
model's own interval scaled down (when alone it holds more), else the spread ``k`` added to it. A
cell with fewer than MIN_CELL samples takes the fit over all of that source's samples at that lead.
"""

from __future__ import annotations

import datetime
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from trajcast.bench.intent import LEVEL, LEVEL_HORIZONTAL, Samples
from trajcast.defaults import DEFAULT_VEHICLE_TYPE

MIN_CELL = 30  # samples a cell needs for its own fit
Raw = dict[
    str, tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]
]  # per source: predicted (S, M, 3), model half-widths (S, M, 3), turn rate (S,)


def fit_table(pools: list[tuple[Samples, Raw]], provenance: dict[str, object]) -> Any:
    """The SpreadTable fitted on every pool that has forecasts of a source (pools share lead times)."""
    from service.intent import MIN_SPEED_M_S, SPEED_EDGES_M_S, TURN_EDGES_RAD_S, IntentSource, SpreadTable

    lead = pools[0][0].lead_s
    n_speed, n_turn = len(SPEED_EDGES_M_S) + 1, len(TURN_EDGES_RAD_S) + 1
    probe = SpreadTable(lead, SPEED_EDGES_M_S, TURN_EDGES_RAD_S, {}, {})
    cells: dict[IntentSource, NDArray[np.float64]] = {}
    for src in IntentSource:
        have = [(s, raw) for s, raw in pools if src.value in raw]
        if not have:
            continue
        err = np.concatenate([np.abs(raw[src.value][0] - s.truth_m) for s, raw in have])  # (S, M, 3)
        hw = np.concatenate([raw[src.value][1] for _, raw in have])
        speed = np.concatenate([s.speed_m_s for s, _ in have])
        turn = np.concatenate([raw[src.value][2] for _, raw in have])
        scale = np.maximum(speed, MIN_SPEED_M_S)
        klass = np.array([probe.cell(float(v), float(w)) for v, w in zip(speed, turn, strict=True)]).reshape(-1, 2)
        out = np.zeros((lead.size, n_speed, n_turn, 4))
        for i in range(n_speed):
            for j in range(n_turn):
                sel = (klass[:, 0] == i) & (klass[:, 1] == j)
                if sel.sum() < MIN_CELL:
                    sel = np.ones(err.shape[0], dtype=bool)
                for m in range(lead.size):
                    out[m, i, j] = fit_cell(err[sel, m], hw[sel, m], scale[sel])
        cells[src] = out
    counts = {src.value: sum(s.truth_m.shape[0] for s, raw in pools if src.value in raw) for src in cells}
    table = SpreadTable(lead, SPEED_EDGES_M_S, TURN_EDGES_RAD_S, cells, {})
    scales = {src: confidence_scales(table, src, [(s, raw) for s, raw in pools if src.value in raw]) for src in cells}
    info = {"what": "trajcast bench intent --write (or missions --write): smooth turns and missions pooled", "date": datetime.date.today().isoformat()}
    info |= {"profile": DEFAULT_VEHICLE_TYPE, "level": LEVEL, "forecasts_per_source": counts, "min_cell": MIN_CELL} | provenance
    return SpreadTable(lead, SPEED_EDGES_M_S, TURN_EDGES_RAD_S, cells, info, scales)


def confidence_scales(table: Any, src: Any, pools: list[tuple[Samples, Raw]]) -> NDArray[np.float64]:
    """(C,) per confidence of service.intent.CONFIDENCES: the factor on the fitted 90 % box that holds
    that share of the samples, all three axes at once, over every lead (the 'higher' quantile), on
    each kind of traffic: the larger of the pools' (an intent at a confidence is a reservation, so it
    must hold on missions and on smooth turns alike, not on their mix), made non-decreasing."""
    from service.intent import CONFIDENCES, intent_half_width_m

    per_pool = []
    for s, raw in pools:
        pred, hw, turn = raw[src.value]
        ratios = []
        for k in range(pred.shape[0]):
            box = intent_half_width_m(hw[k], src, s.lead_s, float(s.speed_m_s[k]), float(turn[k]), table)
            assert box is not None
            ratios.append(np.max(np.abs(pred[k] - s.truth_m[k]) / np.maximum(box, 1e-9), axis=-1))  # (M,)
        per_pool.append(np.quantile(np.concatenate(ratios), CONFIDENCES, method="higher"))
    q = np.max(per_pool, axis=0)
    return np.maximum.accumulate(np.maximum(q, 1e-6))


def fit_cell(err: NDArray[np.float64], hw: NDArray[np.float64], scale: NDArray[np.float64]) -> tuple[float, float, float, float]:
    """(a_h, k_h, a_z, k_z) at one lead from errors and model half-widths (S, 3): east and north
    together to LEVEL_HORIZONTAL, then up so that all three axes are inside together for LEVEL."""
    every = np.ones(err.shape[0], dtype=bool)
    a_h, k_h = _fit_axes(err[:, :2], hw[:, :2], scale, LEVEL_HORIZONTAL, every)
    inside_h = _inside(err[:, :2], hw[:, :2], a_h, k_h * scale)
    a_z, k_z = _fit_axes(err[:, 2:], hw[:, 2:], np.ones(err.shape[0]), LEVEL, inside_h)
    return a_h, k_h, a_z, k_z


def _inside(err: NDArray[np.float64], hw: NDArray[np.float64], a: float, spread: NDArray[np.float64]) -> NDArray[np.bool_]:
    return np.all(err <= np.sqrt((a * hw) ** 2 + (spread**2)[:, None]), axis=1)


def _fit_axes(err: NDArray[np.float64], hw: NDArray[np.float64], scale: NDArray[np.float64], level: float, given: NDArray[np.bool_]) -> tuple[float, float]:
    """(a, k): the model's interval scaled by the smallest a <= 1 if that reaches ``level``, else a = 1
    and the smallest k."""
    if np.mean(given & _inside(err, hw, 1.0, np.zeros(err.shape[0]))) >= level:
        return _smallest(lambda a: given & _inside(err, hw, a, np.zeros(err.shape[0])), level, 1.0), 0.0
    return 1.0, _smallest(lambda k: given & _inside(err, hw, 1.0, k * scale), level, None)


def _smallest(inside: Callable[[float], NDArray[np.bool_]], level: float, upper: float | None) -> float:
    """The smallest x >= 0 whose ``inside(x)`` holds for ``level`` of the samples (bisection: it
    grows with x); within [0, upper] when given, else doubling up to 1e6."""
    if np.mean(inside(0.0)) >= level:
        return 0.0
    lo, hi = 0.0, 1.0 if upper is None else upper
    while upper is None and np.mean(inside(hi)) < level and hi < 1e6:
        hi *= 2.0
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if np.mean(inside(mid)) >= level:
            hi = mid
        else:
            lo = mid
    return hi


def fit_and_write(n_flights: int, n_vehicles: int, flights_seed: int, missions_seed: int) -> Any:
    """Fly the fit halves of both benches, fit the table and store it; returns it."""
    import json

    from service.intent import SPREAD_FILE, spread_table
    from trajcast.bench import intent, missions

    turns = intent.samples(n_flights, flights_seed)
    flown = missions.samples(n_vehicles, missions_seed)
    pools = [(turns, intent.forecast_all(turns, False)), (flown, intent.forecast_all(flown, False))]
    provenance = {
        "smooth_turns": f"{n_flights} flights (seed {flights_seed}), 3 forecasts each: smooth turns at 4 m/s in Dryden wind 0-9 m/s",
        "missions": f"{n_vehicles} fleet vehicles flying random missions (seed {missions_seed}), a forecast every {missions.EVERY_S:g} s",
    }
    table = fit_table(pools, provenance)
    SPREAD_FILE.write_text(json.dumps(table.to_json(), indent=1) + "\n")
    spread_table.cache_clear()
    return table
