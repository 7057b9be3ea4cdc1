"""Conformance monitoring on simulated vehicles that fly off their declared intent: how long before
they leave is ``predicted_nonconforming`` raised (``trajcast bench intents`` prints these rows).

Fleet vehicles (``sim.fleet``, the paper-quadrotor profile, light Dryden wind) each fly a scripted
path, as ``trajcast fleet`` scenarios do: take off to 30 m, then east at 5 m/s along a declared
corridor (40 m wide, -10..40 m high, from the start of the flight to well past its end). At ``DEVIATE_S`` each one turns
off it: sideways at 0.5 to 5 m/s (5 m/s: a right-angle turn), or climbing at 0.5 to 2 m/s; two
control vehicles stay in the corridor. Every ``CYCLE_S`` (the live cycle's period in the end-to-end
test) the shipped model forecasts each vehicle 60 s ahead from its last 2 s at 10 Hz, with the
setpoints it streamed (the last one moved on with its velocity, as for a live vehicle that declared
no plan) or with none (its setpoints guessed from its motion), and
:class:`service.utm.conformance.ConformanceMonitor` assesses it.

Per vehicle: when it truly left the corridor (first flown position more than ``enter_out_m`` out),
when it was warned (``predicted_nonconforming``) and found ``nonconforming``, the lead (found minus
warned) and the error of the exit time predicted at the warning. For the controls: any warning is a
false alarm.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from trajcast.defaults import DEFAULT_VEHICLE_TYPE

HOME = (47.397742, 8.545594, 488.0)
CRUISE_M_S = 5.0
ALT_M = 30.0
START_S = 20.0  # the path starts (after the take-off)
DEVIATE_S = 45.0
END_S = 110.0
CYCLE_S = 0.5
HISTORY_S, HISTORY_HZ = 2.0, 10.0
HORIZON_S = 60.0
CORRIDOR_HALF_WIDTH_M = 20.0
CORRIDOR_Z_M = (-10.0, 40.0)
# (label, sideways speed m/s, climb m/s); speeds after DEVIATE_S, the eastward speed kept except for the turn
CASES = (
    ("drift 0.5 m/s", 0.5, 0.0),
    ("drift 1 m/s", 1.0, 0.0),
    ("drift 2 m/s", 2.0, 0.0),
    ("drift 3 m/s", 3.0, 0.0),
    ("turn 90 deg", 5.0, 0.0),
    ("climb 0.5 m/s", 0.0, 0.5),
    ("climb 1 m/s", 0.0, 1.0),
    ("climb 2 m/s", 0.0, 2.0),
    ("control", 0.0, 0.0),
    ("control", 0.0, 0.0),
)


def corridor() -> Any:
    from service.utm.declared import DeclaredIntent, DeclaredSource
    from service.utm.volumes import Volume

    w = CORRIDOR_HALF_WIDTH_M
    x_end = CRUISE_M_S * (END_S + HORIZON_S - START_S) + 100.0  # beyond every forecast of a vehicle that stays in it
    poly = np.array([[-50.0, -w], [x_end, -w], [x_end, w], [-50.0, w]])
    return DeclaredIntent(DeclaredSource.OPERATIONAL_INTENT, (Volume(poly, *CORRIDOR_Z_M, 0.0, END_S + 2.0 * HORIZON_S),), 0.0)


def _path(side_m_s: float, climb_m_s: float) -> list[list[float]]:
    x_dev = CRUISE_M_S * (DEVIATE_S - START_S)
    rest = END_S - DEVIATE_S
    along = 0.0 if side_m_s >= CRUISE_M_S else CRUISE_M_S
    return [[START_S, 0.0, 0.0, ALT_M], [DEVIATE_S, x_dev, 0.0, ALT_M], [END_S, x_dev + along * rest, side_m_s * rest, ALT_M + climb_m_s * rest]]


def fly(seed: int = 5) -> dict[str, Any]:
    """The vehicles' flights: t (T,), position (T, B, 3) and reference position and velocity (T, B, 6) at 10 Hz."""
    from sim.fleet.scenario import path_table
    from sim.fleet.stack import Fleet, FleetVehicle
    from sim.params import load_profile
    from sim.wind import DrydenConfig, DrydenWind, StaticWindMode

    profile = load_profile(DEFAULT_VEHICLE_TYPE)
    vehicles = [
        FleetVehicle(k + 1, profile, *HOME, start_s=0.0, mission=path_table(_path(side, climb), 0.0, label), yaw0_rad=0.0)
        for k, (label, side, climb) in enumerate(CASES)
    ]
    rngs = [np.random.default_rng([seed, k]) for k in range(len(vehicles))]
    wind = DrydenWind.draw(DrydenConfig(w20_m_s=2.0, static_mode=StaticWindMode.NONE, static_choices_m_s=()), rngs)
    fleet = Fleet(vehicles, wind, seed=seed)
    every = round(1.0 / (HISTORY_HZ * fleet.dt_s))
    t, pos, ref = [], [], []
    k = 0
    while fleet.t_s < END_S:
        fleet.step()
        k += 1
        if k % every == 0:
            t.append(fleet.t_s)
            pos.append(fleet.pos_m.copy())
            ref.append(fleet.ref[:, 0:6].copy())
    return {"t": np.array(t), "pos": np.array(pos), "ref": np.array(ref)}


def _monitor(flown: dict[str, Any], source: Any, engine: Any, spec: str) -> list[dict[str, Any]]:
    """Every vehicle's cycles with forecasts from ``source`` (setpoints, or none: from the motion only)."""
    from service.forecast import ForecastInput
    from service.intent import IntentSource
    from service.utm.conformance import ConformanceMonitor, ConformanceState
    from service.utm.volumes import signed_distance_m

    t, pos, ref = flown["t"], flown["pos"], flown["ref"]
    intent = corridor()
    monitor = ConformanceMonitor()
    n_hist = round(HISTORY_S * HISTORY_HZ) + 1
    b = len(CASES)
    warned: list[float | None] = [None] * b
    found: list[float | None] = [None] * b
    predicted_at_warning: list[float | None] = [None] * b
    for j in range(int(np.flatnonzero(t >= START_S + 5.0)[0]), int(np.flatnonzero(t <= END_S - 5.0)[-1]), round(CYCLE_S * HISTORY_HZ)):
        now = float(t[j])
        h = slice(j - n_hist + 1, j + 1)
        if source is IntentSource.SETPOINTS:
            inputs = [ForecastInput(t[h], pos[h, i], ref[h, i, 0:3], setpoint_vel_m_s=ref[j, i, 3:6], horizon_s=HORIZON_S, intent=source) for i in range(b)]
        else:
            inputs = [ForecastInput(t[h], pos[h, i], pos[h, i].copy(), horizon_s=HORIZON_S, intent=source) for i in range(b)]
        for i, fc in enumerate(engine.forecast_many(spec, inputs)):
            st = monitor.assess(str(i), intent, now, pos[j, i], now, True, fc)
            if st.state is ConformanceState.PREDICTED_NONCONFORMING and warned[i] is None:
                warned[i], predicted_at_warning[i] = now, st.predicted_exit_s
            if st.state is ConformanceState.NONCONFORMING and found[i] is None:
                found[i] = now
    rows = []
    for i, (label, _side, _climb) in enumerate(CASES):
        out = np.flatnonzero(signed_distance_m(intent.volumes, t, pos[:, i]) > monitor.policy.enter_out_m)
        exit_s = float(t[out[0]]) if out.size else None
        w, f, p = warned[i], found[i], predicted_at_warning[i]
        rows.append(
            {
                "case": label,
                "source": source.value,
                "exit_s": None if exit_s is None else exit_s - DEVIATE_S,
                "warned_s": None if w is None else w - DEVIATE_S,
                "nonconforming_s": None if f is None else f - DEVIATE_S,
                "lead_s": None if w is None or f is None else f - w,
                "predicted_exit_error_s": None if p is None or exit_s is None else p - exit_s,
                "false_alarm": exit_s is None and w is not None,
            }
        )
    return rows


def bench_conformance(quick: bool = False) -> dict[str, Any]:
    """The rows of both sources and their summaries (``quick``: the setpoints source only)."""
    from pathlib import Path

    from models.registry import Registry
    from service.forecast import ForecastEngine
    from service.intent import IntentSource
    from service.utm.conformance import ConformancePolicy

    flown = fly()
    engine = ForecastEngine(Registry(Path("/nonexistent-trajcast-bench-root")))
    spec = engine.resolve_spec(DEFAULT_VEHICLE_TYPE)
    sources = (IntentSource.SETPOINTS,) if quick else (IntentSource.SETPOINTS, IntentSource.NONE)
    rows = [r for src in sources for r in _monitor(flown, src, engine, spec)]
    summary = {}
    for src in sources:
        mine = [r for r in rows if r["source"] == src.value]
        leads = [r["lead_s"] for r in mine if r["lead_s"] is not None]
        summary[src.value] = {
            "median_lead_s": float(np.median(leads)) if leads else math.nan,
            "min_lead_s": float(min(leads)) if leads else math.nan,
            "false_alarms": sum(1 for r in mine if r["false_alarm"]),
            "missed": sum(1 for r in mine if r["exit_s"] is not None and r["lead_s"] is None),
        }
    return {"cycle_s": CYCLE_S, "lookahead_s": ConformancePolicy().lookahead_s, "rows": rows, "summary": summary}


def print_conformance(r: dict[str, Any]) -> None:
    from trajcast.bench.common import print_table

    print(f"\nconformance: vehicles leaving a declared corridor (s after they turn off it; live cycle {r['cycle_s']:g} s, look-ahead {r['lookahead_s']:g} s)")
    headers = ["case", "forecast from", "left", "warned", "nonconforming", "lead", "predicted exit error"]
    specs = ["<", "<", ">.1f", ">.1f", ">.1f", ">.1f", ">+.1f"]
    keys = ("case", "source", "exit_s", "warned_s", "nonconforming_s", "lead_s", "predicted_exit_error_s")
    print_table(headers, [[x[k] for k in keys] for x in r["rows"]], specs)
    for src, s in r["summary"].items():
        print(
            f"{src}: lead median {s['median_lead_s']:.1f} s, least {s['min_lead_s']:.1f} s; "
            f"exits not warned of: {s['missed']}; false alarms (controls warned): {s['false_alarms']}"
        )
