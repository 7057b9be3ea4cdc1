"""``trajcast bench real-flights``: every model against the one-line baselines on real Crazyflie flights.

Leave-shapes-out: fit on one flight (``--train``, default the medium circle; repeatable), test open
loop over each other flight of ``../shared/flights/nanobench/``, all at the shipped models' 0.1 s
step. Side by side in one run, per held-out flight:

- tracking: "at the setpoint"; delayed: the setpoint delayed by the one number fitted on the
  training flights;
- physics: ``paper-quadrotor`` calibrated on the training flights (``trajcast calibrate``), and the
  share of positions (all three axes) inside its 90 % interval;
- hybrid: ``paper-quadrotor@1`` fine-tuned on the training flights (``trajcast finetune`` as it is);
- sim-only: ``paper-quadrotor@1`` as shipped; real-only: ``trajcast train`` on the training flights.

The Mellinger flight is another vehicle type (another controller): it is listed, and left out of the
medians.
"""

from __future__ import annotations

import statistics
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from trajcast.bench.common import print_table

STEP_S = 0.1
OTHER_TYPE = "mell"  # the flight flown with another controller


@dataclass
class FlightRow:
    flight: str
    tracking_m: float
    delayed_m: float
    physics_m: float
    hybrid_m: float
    sim_only_m: float
    real_only_m: float
    physics_coverage: float

    def to_json(self) -> dict[str, Any]:
        return dict(self.__dict__)


def _rmse(pred: np.ndarray, true: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((pred[1:] - true[1:]) ** 2, axis=-1))))


def bench_real_flights(folder: Path, train_names: list[str], seed: int = 0) -> dict[str, Any]:
    from models import pipeline, sysid
    from models.base import FlightBatch, Mode, predict_open_loop
    from models.logs import read_flights
    from models.registry import Registry
    from models.train import get_preset
    from sim.params import load_profile
    from trajcast.defaults import DEFAULT_VEHICLE_TYPE
    from trajcast.errors import ModelError

    files = sorted(folder.glob("*.csv"))
    if not files:
        raise ModelError(f"no flight CSVs in {folder}")
    by_name = {f.stem: f for f in files}
    missing = [n for n in train_names if n not in by_name]
    if missing:
        raise ModelError(f"--train {missing[0]!r} is not a flight in {folder}; known: {', '.join(sorted(by_name))}")
    seconds: dict[str, float] = {}

    t0 = time.perf_counter()
    train_sim = [f for n in train_names for f in read_flights(by_name[n], sysid.SIM_DT_S)]
    physics, cal = pipeline.fit_physics(train_sim, load_profile(DEFAULT_VEHICLE_TYPE), name="crazyflie", dt_s=STEP_S, seed=seed)
    seconds["calibrate"] = time.perf_counter() - t0

    registry = Registry(Path("/nonexistent-trajcast-bench-root"))  # the shipped models only, read-only
    sim_only = pipeline.load(registry, f"{DEFAULT_VEHICLE_TYPE}@1")
    train_10 = [f for n in train_names for f in read_flights(by_name[n], STEP_S)]
    t0 = time.perf_counter()
    hybrid = pipeline.finetune(sim_only, train_10, get_preset("fast"), seed=seed)
    seconds["finetune"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    real_only = pipeline.fit("delta-mlp", train_10, get_preset("fast"), hparams={"dt_s": STEP_S}, seed=seed)
    seconds["train"] = time.perf_counter() - t0
    delay = cal.delay_baseline_s

    rows: list[FlightRow] = []
    for name, path in by_name.items():
        if name in train_names:
            continue
        f = read_flights(path, STEP_S)[0]
        x = FlightBatch.from_flights([f]).x
        true = f.pos_m
        preds = {
            key: predict_open_loop(tm.model, x)[0].double().numpy()
            for key, tm in (("physics", physics), ("hybrid", hybrid), ("sim", sim_only), ("real", real_only))
        }
        hw = physics.calibration.half_width_m(Mode.OPEN_LOOP, f.n_samples) if physics.calibration else None
        inside = float(np.mean(np.all(np.abs(preds["physics"] - true)[1:] <= hw[1:], axis=1))) if hw is not None else float("nan")
        rows.append(
            FlightRow(
                name,
                _rmse(f.pos_d_m, true),
                _rmse(sysid.delayed_setpoint(f, delay), true),
                _rmse(preds["physics"], true),
                _rmse(preds["hybrid"], true),
                _rmse(preds["sim"], true),
                _rmse(preds["real"], true),
                inside,
            )
        )
    same_type = [r for r in rows if OTHER_TYPE not in r.flight]

    def median(key: str) -> float:
        return statistics.median(getattr(r, key) for r in same_type)

    medians = {k: median(k) for k in ("tracking_m", "delayed_m", "physics_m", "hybrid_m", "sim_only_m", "real_only_m", "physics_coverage")}
    return {
        "train": train_names,
        "step_s": STEP_S,
        "delay_baseline_s": delay,
        "calibration": {k: cal.values[k] for k in cal.values},
        "response_lag_s": cal.response_lag_s,
        "rows": [r.to_json() for r in rows],
        "medians_same_type": medians,
        "physics_vs_delayed": medians["physics_m"] / medians["delayed_m"],
        "physics_vs_tracking": medians["physics_m"] / medians["tracking_m"],
        "physics_beats_delayed_on": sum(r.physics_m < r.delayed_m for r in same_type),
        "n_same_type": len(same_type),
        "seconds": seconds,
    }


COLUMNS = ("held-out flight", "tracking m", "delayed m", "physics m", "hybrid m", "sim-only m", "real-only m", "physics 90% cover")
SPECS = ("<", ">.3f", ">.3f", ">.3f", ">.3f", ">.3f", ">.3f", ">.2f")


def print_report(report: dict[str, Any]) -> None:
    print(f"fit on {', '.join(report['train'])}; open loop over each other flight at {report['step_s']} s; delayed-setpoint {report['delay_baseline_s']:.2f} s")
    rows = [
        [r["flight"], r["tracking_m"], r["delayed_m"], r["physics_m"], r["hybrid_m"], r["sim_only_m"], r["real_only_m"], r["physics_coverage"]]
        for r in report["rows"]
    ]
    m = report["medians_same_type"]
    rows.append(
        ["median (same vehicle type)", m["tracking_m"], m["delayed_m"], m["physics_m"], m["hybrid_m"], m["sim_only_m"], m["real_only_m"], m["physics_coverage"]]
    )
    print_table(COLUMNS, rows, SPECS)
    print(
        f"physics / delayed {report['physics_vs_delayed']:.2f}, physics / tracking {report['physics_vs_tracking']:.2f}; "
        f"physics beats delayed on {report['physics_beats_delayed_on']} of {report['n_same_type']}"
    )
    s = report["seconds"]
    print(f"calibrate {s['calibrate']:.1f} s, fine-tune {s['finetune']:.1f} s, train {s['train']:.1f} s; response lag {report['response_lag_s']:.2f} s")
