"""``trajcast bench intents``: operational intents drawn from forecasts, their coverage and their size.

Two kinds of simulated traffic, as in ``trajcast bench intent`` and ``bench missions`` (seeds of
their own): the paper's smooth-turn flights (forecast at 4, 34 and 64 s of each flight, the plan
declared, the streamed setpoints only, or nothing) and fleet vehicles flying random missions
(forecast every 10 s, the mission known, the setpoints only, or nothing). Each forecast (60 s ahead,
1 s step, the shipped model and intent spread) becomes an intent at confidence 0.9, 0.95 and 0.99
(:func:`service.utm.intents.forecast_intent`), and the flown trajectory over those 60 s, every 0.1 s,
is checked against it:

- **coverage**: the share of flown positions inside a volume active at their time;
- **box**: the share of flown positions at the forecast's own times inside the scaled box (the
  tube before any merging: what the confidence scaling alone gives);
- **volumes** per intent, and what the merging added: area (share of the tube's) and space-time (m^3 s);
- **m^3 s**: what the intent reserves (area x height x duration, summed over its volumes), beside a
  **fixed-buffer** intent around the same forecast path (a constant horizontal buffer and a vertical
  one in the ratio of the forecast's mean half-widths, merged the same way) whose buffer is tuned by
  bisection to the same coverage; **last 10 s**: the coverage of each over the last 10 s of the
  horizon (a constant buffer reaches the pooled coverage by covering near leads fully and far ones
  less).

The conformance rows (:mod:`trajcast.bench.conformance`) follow the table.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from trajcast.defaults import DEFAULT_VEHICLE_TYPE

CONFIDENCES = (0.9, 0.95, 0.99)
TRUTH_STEP_S = 0.1
BISECTIONS = 14
FAR_LEAD_S = 50.0  # the last 10 s of the horizon: where a constant buffer is thinnest for the errors
# seeds of neither the intent spread's fit (11, 21) nor its checks (12, 22), where the confidence scaling was chosen
SMOOTH_SEED = 13
MISSION_SEED = 23


@dataclass
class Traffic:
    name: str
    inputs: dict[str, list[Any]]  # by intent source: ForecastInput per sample
    truth_t_s: list[NDArray[np.float64]]  # per sample: flown times in (now, now + horizon]
    truth_m: list[NDArray[np.float64]]  # per sample: flown positions then
    at_steps_m: NDArray[np.float64]  # (S, M, 3) flown positions at the forecast times
    now_s: list[float]  # per sample: when the forecast was made


def smooth_turn_traffic(n_flights: int, seed: int) -> Traffic:
    from trajcast.bench.intent import HORIZON_S, dataset, samples

    ds = dataset(n_flights, seed)
    s = samples(n_flights, seed, ds)
    dt = float(ds.metadata["dt_s"])
    tt, pp = [], []
    for j, now in s.keys:
        t = now + TRUTH_STEP_S * np.arange(1, round(HORIZON_S / TRUTH_STEP_S) + 1)
        tt.append(t)
        pp.append(ds.pos_m[j, np.rint(t / dt).astype(np.intp)])
    return Traffic("smooth turns", s.inputs, tt, pp, s.truth_m, [now for _, now in s.keys])


def mission_traffic(n_vehicles: int, seed: int) -> Traffic:
    from trajcast.bench.missions import HORIZON_S, fly, samples

    flown = fly(n_vehicles, seed)
    s = samples(n_vehicles, seed, flown)
    t_all, pos = flown["t"], flown["pos"]
    tt, pp = [], []
    for i, now in s.keys:
        on = (t_all > now + 1e-9) & (t_all <= now + HORIZON_S + 1e-9)
        tt.append(t_all[on])
        pp.append(pos[on, i])
    return Traffic("missions", s.inputs, tt, pp, s.truth_m, [now for _, now in s.keys])


def _forecasts(inputs: list[Any]) -> list[Any]:
    from pathlib import Path

    from models.registry import Registry
    from service.forecast import ForecastEngine

    engine = ForecastEngine(Registry(Path("/nonexistent-trajcast-bench-root")))  # the shipped models and intent spread
    return engine.forecast_many(engine.resolve_spec(DEFAULT_VEHICLE_TYPE), inputs)


def _coverage(intents: list[Any], tr: Traffic, from_lead_s: float = 0.0) -> float:
    """The share of flown positions inside the intents (those ``from_lead_s`` or more after the forecast's now)."""
    from service.utm.volumes import contains

    hit = total = 0
    for it, t, p, now in zip(intents, tr.truth_t_s, tr.truth_m, tr.now_s, strict=True):
        late = t - now >= from_lead_s - 1e-9
        hit += int(contains(it.volumes, t[late], p[late]).sum())
        total += int(late.sum())
    return hit / max(total, 1)


def _buffered(paths: list[tuple[NDArray[np.float64], NDArray[np.float64]]], h_m: float, ratio: float) -> list[Any]:
    from service.utm.intents import buffered_intent

    return [buffered_intent(t, p, h_m, h_m * ratio) for t, p in paths]


def _tuned_buffer(paths: list[tuple[NDArray[np.float64], NDArray[np.float64]]], ratio: float, target: float, tr: Traffic) -> tuple[float, list[Any]]:
    """The smallest horizontal buffer (m) whose fixed-buffer intents cover ``target`` (bisection)."""
    lo, hi = 0.0, 50.0
    while _coverage(_buffered(paths, hi, ratio), tr) < target and hi < 5000.0:
        lo, hi = hi, hi * 2.0
    for _ in range(BISECTIONS):
        mid = 0.5 * (lo + hi)
        if _coverage(_buffered(paths, mid, ratio), tr) >= target:
            hi = mid
        else:
            lo = mid
    return hi, _buffered(paths, hi, ratio)


def score(tr: Traffic, source: str) -> list[dict[str, Any]]:
    from service.utm.intents import confidence_scale, forecast_intent

    inputs = tr.inputs[source]
    fcs = _forecasts(inputs)
    hw = np.array([f.half_width_m for f in fcs])
    ratio = float(np.mean(hw[..., 2]) / np.mean(hw[..., :2]))
    paths = [(np.concatenate([[inp.t_s[-1]], f.t_s]), np.vstack([inp.pos_m[-1], f.pos_m])) for inp, f in zip(inputs, fcs, strict=True)]
    rows = []
    for p in CONFIDENCES:
        intents = [
            forecast_intent(inp.t_s[-1], inp.pos_m[-1], f.t_s, f.pos_m, f.half_width_m, f.level, p, source=f.intent) for inp, f in zip(inputs, fcs, strict=True)
        ]
        cov = _coverage(intents, tr)
        scale = confidence_scale(p, float(fcs[0].level), fcs[0].intent)
        box = float(np.mean(np.all(np.abs(np.array([f.pos_m for f in fcs]) - tr.at_steps_m) <= scale * hw, axis=-1)))
        buffer_m, fixed = _tuned_buffer(paths, ratio, cov, tr)
        ours, theirs = float(np.mean([it.space_time_m3s for it in intents])), float(np.mean([it.space_time_m3s for it in fixed]))
        rows.append(
            {
                "traffic": tr.name,
                "source": source,
                "forecasts": len(fcs),
                "confidence": p,
                "coverage": cov,
                "box_coverage": box,
                "volumes": float(np.mean([len(it.volumes) for it in intents])),
                "added_area_share": float(np.sum([it.added_area_m2 for it in intents]) / np.sum([it.tube_area_m2 for it in intents])),
                "added_m3s_share": float(np.sum([it.added_m3s for it in intents]) / np.sum([it.tube_m3s for it in intents])),
                "m3s": ours,
                "fixed_h_m": buffer_m,
                "fixed_v_m": buffer_m * ratio,
                "fixed_coverage": _coverage(fixed, tr),
                "coverage_far": _coverage(intents, tr, FAR_LEAD_S),
                "fixed_coverage_far": _coverage(fixed, tr, FAR_LEAD_S),
                "fixed_m3s": theirs,
                "ratio": ours / theirs if theirs > 0 else math.nan,
            }
        )
    return rows


def run(n_flights: int = 20, n_vehicles: int = 8, quick: bool = False) -> dict[str, Any]:
    from trajcast.bench.conformance import bench_conformance

    if quick:
        n_flights, n_vehicles = 6, 4
    rows: list[dict[str, Any]] = []
    smooth = smooth_turn_traffic(n_flights, SMOOTH_SEED)
    for source in ("declared_plan", "setpoints", "none"):
        rows += score(smooth, source)
    missions = mission_traffic(n_vehicles, MISSION_SEED)
    for source in ("mission", "setpoints", "none"):
        rows += score(missions, source)
    return {"flights": n_flights, "vehicles": n_vehicles, "rows": rows, "conformance": bench_conformance(quick=quick)}


def print_report(r: dict[str, Any]) -> None:
    from trajcast.bench.common import print_table
    from trajcast.bench.conformance import print_conformance

    print(f"operational intents from forecasts: {r['flights']} smooth-turn flights, {r['vehicles']} fleet vehicles on missions; 60 s ahead")
    headers = ["traffic", "source", "n", "conf", "coverage", "box", "last 10 s", "volumes", "+area", "+m3s", "intent m3s"]
    headers += ["fixed h/v m", "fixed m3s", "fixed last 10 s", "intent/fixed"]
    specs = ["<", "<", ">d", ">.2f", ">.3f", ">.3f", ">.3f", ">.1f", ">.1%", ">.1%", ">.3g", "<", ">.3g", ">.3f", ">.2f"]
    cells = [
        [
            x["traffic"],
            x["source"],
            x["forecasts"],
            x["confidence"],
            x["coverage"],
            x["box_coverage"],
            x["coverage_far"],
            x["volumes"],
            x["added_area_share"],
            x["added_m3s_share"],
            x["m3s"],
            f"{x['fixed_h_m']:.1f}/{x['fixed_v_m']:.1f}",
            x["fixed_m3s"],
            x["fixed_coverage_far"],
            x["ratio"],
        ]
        for x in r["rows"]
    ]
    print_table(headers, cells, specs)
    print_conformance(r["conformance"])
