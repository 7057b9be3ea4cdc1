"""Leave-shapes-out on real flights: every model against the one-line baselines (``trajcast bench
real-flights`` prints it, ``trajcast reproduce`` records it).

Leave-shapes-out: fit on one flight (``--train``, default the medium circle; repeatable, e.g. three
flights), test open loop over each other flight of ``../shared/flights/nanobench/``, each model at
its own step. Side by side in one run, per held-out flight:

- tracking: "at the setpoint"; delayed: the setpoint delayed by the one number fitted on the
  training flights;
- served: what ``trajcast finetune`` registers now (the calibrated method and its gate), predicted
  as ``trajcast predict`` does (with the envelope guard), and the share of its positions (all three
  axes) inside its 90 % interval;
- physics: the calibrated physics alone (``trajcast calibrate``);
- paper hybrid: ``paper-quadrotor@1`` fine-tuned on the training flights (``--method paper``,
  ungated: the method as it was);
- sim-only: ``paper-quadrotor@1`` as shipped; real-only: ``trajcast train --no-gate`` on the
  training flights (at their own 0.01 s step, as the issue measured it).

The Mellinger flight is another vehicle type (another controller): it is listed, and left out of the
medians and counts.
"""

from __future__ import annotations

import statistics
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

STEP_S = 0.1
OTHER_TYPE = "mell"  # the flight flown with another controller
KEYS = ("tracking_m", "delayed_m", "served_m", "physics_m", "paper_hybrid_m", "sim_only_m", "real_only_m", "served_coverage", "served_coverage_xyz")
ONE_STEP_KEYS = ("served_one_step_m", "persistence_one_step_m", "constant_velocity_one_step_m")


@dataclass
class FlightRow:
    flight: str
    tracking_m: float
    delayed_m: float
    served_m: float
    physics_m: float
    paper_hybrid_m: float
    sim_only_m: float
    real_only_m: float
    served_coverage: float  # share of coordinates inside the 90 % interval (per axis, as the intervals are)
    served_coverage_xyz: float  # share of positions with all three inside
    served_one_step_m: float  # one step ahead, at the served model's step, beside the two baselines at that step
    persistence_one_step_m: float
    constant_velocity_one_step_m: float

    def to_json(self) -> dict[str, Any]:
        return dict(self.__dict__)


def _rmse(pred: np.ndarray, true: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((pred[1:] - true[1:]) ** 2, axis=-1))))


def leave_shapes_out(folder: Path, train_names: list[str], seed: int = 0) -> dict[str, Any]:
    from models import pipeline, sysid
    from models.base import FlightBatch, Mode, predict_open_loop
    from models.evaluate import evaluate
    from models.finetune import Method, finetune_gated
    from models.logs import read_flights
    from models.predict import predict_flights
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
    profile = load_profile(DEFAULT_VEHICLE_TYPE)
    registry = Registry(Path("/nonexistent-trajcast-bench-root"))  # the shipped models only, read-only
    sim_only = pipeline.load(registry, f"{DEFAULT_VEHICLE_TYPE}@1")

    train_sim = [f for n in train_names for f in read_flights(by_name[n], sysid.SIM_DT_S)]
    t0 = time.perf_counter()
    gated = finetune_gated(train_sim, name="crazyflie", method=Method.CALIBRATED, base=sim_only, base_profile=profile, preset=get_preset("fast"), seed=seed)
    seconds["calibrate_and_finetune"] = time.perf_counter() - t0
    served = gated.served
    physics = gated.candidates.get("physics", served)
    t0 = time.perf_counter()
    paper = pipeline.finetune(sim_only, pipeline.at_step(train_sim, STEP_S), get_preset("fast"), seed=seed)
    seconds["paper_finetune"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    real_only = pipeline.fit("delta-mlp", train_sim, get_preset("fast"), seed=seed)
    seconds["train"] = time.perf_counter() - t0
    delay = gated.gate.delay_s

    rows: list[FlightRow] = []
    for name, path in by_name.items():
        if name in train_names:
            continue

        f = read_flights(path, STEP_S)[0]
        true = f.pos_m
        (sp,) = predict_flights(served, [read_flights(path, served.dt_s)[0]], Mode.OPEN_LOOP)
        if sp.half_width_m is not None:
            hit = np.abs(sp.pos_m - sp.flight.pos_m)[1:] <= sp.half_width_m[1:]
            inside, inside_xyz = float(hit.mean()), float(hit.all(axis=1).mean())
        else:
            inside = inside_xyz = float("nan")
        one = evaluate(served.model, [sp.flight], None, delay)["one-step"]
        errs = {}
        for key, tm in (("physics", physics), ("paper", paper), ("sim", sim_only), ("real", real_only)):
            g = read_flights(path, tm.dt_s)[0]  # each model at its own step
            errs[key] = _rmse(predict_open_loop(tm.model, FlightBatch.from_flights([g]).x)[0].double().numpy(), g.pos_m)
        rows.append(
            FlightRow(
                name,
                _rmse(f.pos_d_m, true),
                _rmse(sysid.delayed_setpoint(f, delay), true),
                _rmse(sp.pos_m, sp.flight.pos_m),
                errs["physics"],
                errs["paper"],
                errs["sim"],
                errs["real"],
                inside,
                inside_xyz,
                one["model"]["rmse_m"],
                one["baselines"]["persistence"]["rmse_m"],
                one["baselines"]["constant-velocity"]["rmse_m"],
            )
        )
    same = [r for r in rows if OTHER_TYPE not in r.flight]
    medians = {k: statistics.median(getattr(r, k) for r in same) for k in (*KEYS, *ONE_STEP_KEYS)}
    return {
        "train": train_names,
        "served": {"spec_family": served.family, "gate": gated.gate.to_json()},
        "delay_baseline_s": delay,
        "response_lag_s": (served.metadata.get("system_identification") or physics.metadata.get("system_identification") or {}).get("response_lag_s"),
        "rows": [r.to_json() for r in rows],
        "medians_same_type": medians,
        "served_vs_delayed": medians["served_m"] / medians["delayed_m"],
        "served_vs_tracking": medians["served_m"] / medians["tracking_m"],
        "served_beats_delayed_on": sum(r.served_m < r.delayed_m for r in same),
        "served_beats_sim_and_real_only_on": sum(r.served_m < min(r.sim_only_m, r.real_only_m) for r in same),
        "served_worse_than_tracking_by_10pct_on": sum(r.served_m > 1.1 * r.tracking_m for r in same),
        "n_same_type": len(same),
        "served_step_s": served.dt_s,
        "seconds": seconds,
    }
