"""``trajcast bench intent``: forecasts by intent source on simulated flights, and the intent spread.

Smooth-turn flights of the paper's dataset (the paper-quadrotor profile, Dryden wind), each forecast
at several moments from 2 s of history at 10 Hz, 60 s ahead, with the shipped model, four ways:
its future setpoints from a declared plan (the desired path every 1 s), from the setpoints streamed
so far only (the last one moved on with its velocity), or from nothing (``service.intent``'s guess
from the motion). Beside them the one-line baselines at the same times: at the last setpoint, and
constant velocity.

With ``--write``, flights of the first seed fit the intent spread (``k`` per source and lead time, so
that all three axes are inside together for 90 % of the flown positions) and store it as
service/intent_spread.json (run ``trajcast bench missions --write`` after it: it adds the mission
rows and widens the others to cover mission traffic too). Flights of another seed are then scored
with the table (without ``--write``, the shipped one): RMSE and the share of flown positions inside
the 90 % interval (all three axes at once, and per axis) at 10, 30 and 60 s, the honest check.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from trajcast.defaults import DEFAULT_VEHICLE_TYPE

HISTORY_S = 2.0
HISTORY_HZ = 10.0
HORIZON_S = 60.0
STEP_S = 1.0
NOW_S = (4.0, 34.0, 64.0)  # forecasts made at these times of each flight
LEADS_REPORTED_S = (10.0, 30.0, 60.0)
LEVEL = 0.9  # the share of flown positions (all three axes at once) inside the interval
LEVEL_HORIZONTAL = 0.95  # east and north together, before up is fitted to bring all three to LEVEL


@dataclass
class Samples:
    inputs: dict[str, list[Any]]  # by intent source value: ForecastInput per sample
    truth_m: NDArray[np.float64]  # (S, M, 3) flown positions at the forecast times
    last_setpoint_m: NDArray[np.float64]  # (S, 3)
    cv_m: NDArray[np.float64]  # (S, M, 3) constant velocity from the last two history samples
    speed_m_s: NDArray[np.float64]  # (S,) horizontal speed over the last second of history
    lead_s: NDArray[np.float64]  # (M,)
    keys: list[tuple[int, float]] = field(default_factory=list)  # per sample: (flight or vehicle index, the time it was made)


def dataset(n_flights: int, seed: int) -> Any:
    """The smooth-turn flights the samples are cut from (sim.dataset.Dataset)."""
    from sim.dataset import generate
    from sim.params import load_profile

    return generate(load_profile(DEFAULT_VEHICLE_TYPE), n_flights, duration_s=max(NOW_S) + HORIZON_S + 0.02, seed=seed)


def samples(n_flights: int, seed: int, ds: Any = None) -> Samples:
    """Forecast inputs and truth at NOW_S of each flight (of ``ds``, else :func:`dataset`'s)."""
    from service.forecast import ForecastInput
    from service.intent import IntentSource, history_velocity_m_s

    ds = dataset(n_flights, seed) if ds is None else ds
    dt = float(ds.metadata["dt_s"])
    lead = STEP_S * np.arange(1, math.floor(HORIZON_S / STEP_S + 1e-9) + 1)
    inputs: dict[str, list[Any]] = {s.value: [] for s in (IntentSource.DECLARED_PLAN, IntentSource.SETPOINTS, IntentSource.NONE)}
    truth, last_sp, cv, speed = [], [], [], []
    keys: list[tuple[int, float]] = []

    def at(t: NDArray[np.float64]) -> NDArray[np.intp]:
        return np.rint(t / dt).astype(np.intp)

    for now in NOW_S:
        t_hist = now - HISTORY_S + np.arange(round(HISTORY_S * HISTORY_HZ) + 1) / HISTORY_HZ
        t_plan = now + np.arange(1.0, HORIZON_S + 1e-9, 1.0)
        ih, ip, io = at(t_hist), at(t_plan), at(now + lead)
        for j in range(n_flights):
            pos, sp = ds.pos_m[j, ih], ds.pos_d_m[j, ih]
            wind, yaw = ds.wind_m_s[j, ih], ds.psi_d_rad[j, ih]
            sp_vel = (ds.pos_d_m[j, ih[-1]] - ds.pos_d_m[j, ih[-1] - 1]) / dt  # what POSITION_TARGET_LOCAL_NED streams
            common = {"wind_m_s": wind, "yaw_sp_rad": yaw, "horizon_s": HORIZON_S, "step_s": STEP_S}
            plan = ForecastInput(t_hist, pos, sp, plan_t_s=t_plan, plan_m=ds.pos_d_m[j, ip], intent=IntentSource.DECLARED_PLAN, **common)
            streamed = ForecastInput(t_hist, pos, sp, setpoint_vel_m_s=sp_vel, intent=IntentSource.SETPOINTS, **common)
            nothing = ForecastInput(t_hist, pos, pos.copy(), intent=IntentSource.NONE, **common)
            for src, inp in ((IntentSource.DECLARED_PLAN, plan), (IntentSource.SETPOINTS, streamed), (IntentSource.NONE, nothing)):
                inputs[src.value].append(inp)
            truth.append(ds.pos_m[j, io])
            keys.append((j, now))
            last_sp.append(sp[-1])
            v = (pos[-1] - pos[-2]) / (t_hist[-1] - t_hist[-2])
            cv.append(pos[-1] + lead[:, None] * v)
            speed.append(float(np.linalg.norm(history_velocity_m_s(t_hist, pos)[:2])))
    return Samples(inputs, np.array(truth), np.array(last_sp), np.array(cv), np.array(speed), lead, keys)


def forecast_all(s: Samples, spread: Any) -> dict[str, tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]]:
    """Per source: predicted positions (S, M, 3), 90 % half-widths (S, M, 3), and the turn rate
    that classes each forecast for the intent spread (S,)."""
    from pathlib import Path

    from models.registry import Registry
    from service.forecast import ForecastEngine
    from service.intent import IntentSource, turn_rate_rad_s

    engine = ForecastEngine(Registry(Path("/nonexistent-trajcast-bench-root")), intent_spread=spread)  # the shipped models only
    spec = engine.resolve_spec(DEFAULT_VEHICLE_TYPE)
    out = {}
    for src, inputs in s.inputs.items():
        fcs = engine.forecast_many(spec, inputs)
        turn = [turn_rate_rad_s(IntentSource(src), i.t_s, i.pos_m, f.t_s, f.setpoint_m) for i, f in zip(inputs, fcs, strict=True)]
        out[src] = (np.array([f.pos_m for f in fcs]), np.array([f.half_width_m for f in fcs]), np.array(turn))
    return out


def score(s: Samples, fc: dict[str, tuple[NDArray[np.float64], NDArray[np.float64]]]) -> dict[str, Any]:
    rows: dict[str, Any] = {}
    idx = [int(np.argmin(np.abs(s.lead_s - h))) for h in LEADS_REPORTED_S]

    def rmse(pred: NDArray[np.float64], m: int) -> float:
        return float(np.sqrt(np.mean(np.sum((pred[:, m] - s.truth_m[:, m]) ** 2, axis=-1))))

    for src, (pred, hw, _) in fc.items():
        inside = np.abs(pred - s.truth_m) <= hw
        rows[src] = {
            f"{h:g}s": {"rmse_m": rmse(pred, m), "coverage_xyz": float(inside[:, m].all(axis=-1).mean()), "coverage_axis": float(inside[:, m].mean())}
            for h, m in zip(LEADS_REPORTED_S, idx, strict=True)
        }
    last = np.repeat(s.last_setpoint_m[:, None], s.lead_s.size, axis=1)
    rows["baseline at the last setpoint"] = {f"{h:g}s": {"rmse_m": rmse(last, m)} for h, m in zip(LEADS_REPORTED_S, idx, strict=True)}
    rows["baseline constant velocity"] = {f"{h:g}s": {"rmse_m": rmse(s.cv_m, m)} for h, m in zip(LEADS_REPORTED_S, idx, strict=True)}
    return rows


DEFAULT_FLIGHTS = 400
FIT_SEED = 11


def run(n_flights: int = DEFAULT_FLIGHTS, fit_seed: int = FIT_SEED, test_seed: int = 12, write: bool = False) -> dict[str, Any]:
    from service.intent import SPREAD_FILE, spread_table

    if write:  # fitted on the first seeds (these flights and the missions bench's) and stored; else the shipped table is scored
        from trajcast.bench.intent_fit import fit_and_write
        from trajcast.bench.missions import DEFAULT_VEHICLES, FIT_SEED

        table = fit_and_write(n_flights, DEFAULT_VEHICLES, fit_seed, FIT_SEED)
    else:
        table = spread_table()
    test = samples(n_flights, test_seed)
    return {
        "flights": n_flights,
        "forecasts_per_source": int(test.truth_m.shape[0]),
        "fit_seed": fit_seed,
        "test_seed": test_seed,
        "written": str(SPREAD_FILE) if write else None,
        "model_interval_only": score(test, forecast_all(test, False)),
        "with_intent_spread": score(test, forecast_all(test, table)),
    }


def print_tables(r: dict[str, Any]) -> None:
    """The two tables of a report (the model's own interval, and with the intent spread): RMSE and coverage per source."""
    for label, key in (("90 % interval: the model's own", "model_interval_only"), ("90 % interval with the intent spread", "with_intent_spread")):
        print(f"\n{label}")
        print(f"{'intent source':32s}" + "".join(f"{'RMSE ' + h:>11s}{'cov xyz':>9s}{'cov axis':>9s}" for h in ("10s", "30s", "60s")))
        for src, row in r[key].items():
            cells = ""
            for h in ("10s", "30s", "60s"):
                c = row[h]
                cov = f"{c['coverage_xyz']:9.2f}{c['coverage_axis']:9.2f}" if "coverage_xyz" in c else " " * 18
                cells += f"{c['rmse_m']:11.2f}{cov}"
            print(f"{src:32s}{cells}")


def print_report(r: dict[str, Any]) -> None:
    print(f"intent sources on {r['forecasts_per_source']} forecasts of {r['flights']} simulated smooth-turn flights (test seed {r['test_seed']})")
    print_tables(r)
    if r["written"]:
        print(f"\nintent spread written to {r['written']}")
