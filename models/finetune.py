"""Fine-tuning on real flights, gated: the hybrid done properly, today's method to compare, the gate.

``trajcast finetune`` and ``POST /v1/models/{type}/finetune`` run :func:`finetune_gated`:

- ``calibrated`` (the default): calibrate the physics on the flights' training part
  (:mod:`models.sysid`), generate synthetic flights of the calibrated profile that span and exceed
  the real flights' speeds, climb and turn rates and winds, and train the hybrid's learned
  correction (:mod:`models.hybrid`) on the real residuals with the synthetic ones as anchors,
  selected on the held-out real part;
- ``paper``: the paper's hybrid as trajcast did it so far: the base model (``--base``) fine-tuned on
  the flights (models/pipeline.py ``finetune``).

Either way the gate (:mod:`models.gate`) scores the new model against the calibrated physics, the
PID cascade (:mod:`models.cascade`) and the delayed-setpoint and tracking baselines on the held-out part, and what wins is what is returned
to be registered. ``train`` on real flight logs runs the same gate (:func:`train_gated`).
"""

from __future__ import annotations

import enum
import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch

from models import gate, pipeline, sysid
from models.envelope import Envelope
from models.evaluate import calibrate
from models.hybrid import HybridConfig, HybridModel, anchor_flights, envelope, fit_residual, residual_set
from models.pipeline import TrainedModel, at_step, describe_data
from models.setpoint import SetpointConfig, SetpointModel
from models.train import Preset, validation_mse
from sim.flight import Flight
from sim.params import VehicleParams
from trajcast.errors import CalibrationError, ModelError

log = logging.getLogger(__name__)


class Method(enum.Enum):
    CALIBRATED = "calibrated"
    PAPER = "paper"


@dataclass
class GatedResult:
    """What a gated fine-tune or train produced: the model to register (the gate's choice), the gate's
    scores, and every candidate that was built."""

    served: TrainedModel
    gate: gate.GateResult
    candidates: dict[str, TrainedModel]
    seconds: float


def _split(flights_sim: Sequence[Flight], dt_s: float) -> tuple[gate.Holdout, gate.Holdout]:
    """The same split at the simulator's step (calibration) and at the model's (training, scoring)."""
    hold_sim = gate.split(flights_sim, sysid.SIM_DT_S)
    train = at_step(hold_sim.train, dt_s)
    held = [at_step([f], dt_s)[0] for f in hold_sim.held_out]
    whole = all(k == 1 for k in hold_sim.n_known)
    n_known = [1 if whole else min(round(gate.CONTEXT_S / dt_s) + 1, f.n_samples - 1) for f in held]
    return hold_sim, gate.Holdout(train, held, n_known, hold_sim.how)


def _held_out_intervals(tm: TrainedModel, held: Sequence[Flight]) -> None:
    """Prediction intervals calibrated on the held-out part (split-conformal) when there is one.
    Measured on the Crazyflie (docs/models.md): per-axis coverage of the other flights about 0.93;
    calibrated on the whole flights as well (in-sample for the physics' 7 parameters) it was 0.99,
    too wide: the calibration circle's landing is rougher than most flights'."""
    if held:
        tm.calibration = calibrate(tm.model, held)
        tm.metadata["calibration"] = tm.calibration.to_json()
        tm.metadata["calibrated_on"] = "the held-out part of the real flights"


def _setpoint_model(delay_s: float, dt_s: float, held: Sequence[Flight], train: Sequence[Flight], name: str) -> TrainedModel:
    model = SetpointModel(SetpointConfig(delay_s, dt_s))
    data = list(held) or list(train)
    cal = calibrate(model, data)
    meta = pipeline.finite_or_none(
        {
            "family": model.family,
            "hparams": model.hparams(),
            "dt_s": dt_s,
            "history": model.history,
            "frame": "ENU, metres, z up; seconds",
            "preset": "baseline",
            "training": {"seconds": 0.0, "stopped": "finished"},
            "training_data": describe_data(train),
            "parent": None,
            "metrics": {"val_open_loop_mse_m2": validation_mse(model, data, open_loop=True), "val_one_step_mse_m2": None},
            "calibration": cal.to_json(),
            "calibrated_on": "the held-out part of the real flights" if held else "the training flights (in-sample)",
            "delay_baseline_s": delay_s,
            "training_envelope": Envelope.from_flights(train, delay_s).to_json(),
            "baseline": name,
        }
    )
    return TrainedModel(model, meta, cal)


def _physics(
    train_sim: Sequence[Flight], base_profile: VehicleParams, name: str, dt_s: float, seed: int
) -> tuple[TrainedModel | None, sysid.Calibration | None, str]:
    try:
        tm, cal = pipeline.fit_physics(train_sim, base_profile, name=name, dt_s=dt_s, seed=seed)
    except CalibrationError as err:
        log.info("gate: no calibrated physics for %s: %s", name, err)
        return None, None, str(err)
    return tm, cal, ""


def _cascade(train_sim: Sequence[Flight], dt_s: float, seed: int) -> tuple[TrainedModel | None, str]:
    """The PID cascade fitted on the training part, a candidate of every gate (None, and why, when
    the flights cannot fit it or the model step is no whole number of its 0.01 s steps)."""
    try:
        return pipeline.fit_cascade(train_sim, dt_s=dt_s, seed=seed), ""
    except (CalibrationError, ModelError) as err:
        log.info("gate: no cascade: %s", err)
        return None, f"no cascade: {err}"


def _finish(new_name: str, new_tm: TrainedModel, extra: dict[str, TrainedModel], hold: gate.Holdout, delay_s: float, t0: float, note: str) -> GatedResult:
    candidates = {new_name: new_tm, **extra}
    result = gate.judge(new_name, {k: tm.model for k, tm in candidates.items()}, hold, delay_s)
    if note:
        result.extra["note"] = note
    if result.chosen in candidates:
        served = candidates[result.chosen]
    else:  # a baseline won: it serves as a model of its own
        served = _setpoint_model(delay_s if result.chosen == "delayed-setpoint" else 0.0, float(new_tm.dt_s), hold.held_out, hold.train, result.chosen)
        candidates[result.chosen] = served
    seconds = time.perf_counter() - t0
    served.metadata["gate"] = pipeline.finite_or_none({**result.to_json(), "seconds": seconds})
    log.info("gate: %s", result.reason)
    return GatedResult(served, result, candidates, seconds)


def finetune_gated(
    flights_sim: Sequence[Flight],
    *,
    name: str,
    method: Method = Method.CALIBRATED,
    base: TrainedModel | None = None,
    base_profile: VehicleParams,
    preset: Preset,
    dt_s: float = pipeline.PHYSICS_DT_S,
    seed: int = 0,
    progress: bool = False,
) -> GatedResult:
    """Fine-tune on real flights (on the simulator's step, :data:`models.sysid.SIM_DT_S`), gated.
    What is returned records ``base`` as its parent (the calibrated method keeps its profile's
    unidentifiable fields, the paper method its weights)."""
    result = _finetune_gated(
        flights_sim, name=name, method=method, base=base, base_profile=base_profile, preset=preset, dt_s=dt_s, seed=seed, progress=progress
    )
    if base is not None and result.served.metadata.get("parent") is None:
        result.served.metadata["parent"] = base.spec or base.metadata.get("name")
    return result


def _finetune_gated(
    flights_sim: Sequence[Flight],
    *,
    name: str,
    method: Method,
    base: TrainedModel | None,
    base_profile: VehicleParams,
    preset: Preset,
    dt_s: float,
    seed: int,
    progress: bool,
) -> GatedResult:
    t0 = time.perf_counter()
    if method is Method.PAPER:
        if base is None:
            raise ModelError("the paper method fine-tunes a base model: give one")
        dt_s = base.dt_s
    hold_sim, hold = _split(flights_sim, dt_s)
    if not hold.train:
        raise ModelError("no usable flight segment to fine-tune on")
    physics_tm, cal, note = _physics(hold_sim.train, base_profile, name, dt_s, seed)
    delay = cal.delay_baseline_s if cal is not None else sysid.fit_setpoint_delay(hold.train)
    extra: dict[str, TrainedModel] = {}
    if physics_tm is not None:
        _held_out_intervals(physics_tm, hold.held_out)
        physics_tm.metadata["method"] = "calibrate"
        extra["physics"] = physics_tm
    cascade_tm, cascade_note = _cascade(hold_sim.train, dt_s, seed)
    if cascade_tm is not None:
        _held_out_intervals(cascade_tm, hold.held_out)
        cascade_tm.metadata["method"] = "fit"
        extra["cascade"] = cascade_tm
    note = "; ".join(x for x in (note, cascade_note) if x)
    if method is Method.PAPER:
        assert base is not None
        new = pipeline.finetune(base, hold.train, preset, seed=seed, progress=progress, extra={"method": Method.PAPER.value})
        _held_out_intervals(new, hold.held_out)
        return _finish("fine-tuned", new, extra, hold, delay, t0, note)
    if physics_tm is None or cal is None:
        raise CalibrationError(f"the calibrated method needs the physics calibrated on the flights ({note}); --method paper fine-tunes the base model instead")
    new = _hybrid(cal, hold, dt_s, seed)
    new.metadata["delay_baseline_s"] = delay
    if not bool(torch.any(new.model.out.weight != 0)):  # validation kept no correction: the hybrid is the physics
        why = "the learned correction did not lower the held-out error, so it is removed: the calibrated physics serves"
        physics_tm.metadata["residual"] = new.metadata["training"]["residual"]
        others = {k: v for k, v in extra.items() if k != "physics"}
        return _finish("physics", physics_tm, others, hold, delay, t0, "; ".join(x for x in (note, why) if x))
    _held_out_intervals(new, hold.held_out)
    return _finish("physics-residual", new, extra, hold, delay, t0, note)


def _hybrid(cal: sysid.Calibration, hold: gate.Holdout, dt_s: float, seed: int) -> TrainedModel:
    """The calibrated physics with its learned correction, trained on the real residuals and synthetic anchors."""
    t0 = time.perf_counter()
    model = HybridModel(HybridConfig(cal.profile.to_dict(), dt_s))
    env = envelope(hold.train)
    anchors = at_step(anchor_flights(cal.profile, env, seed=seed), dt_s)
    real_set = residual_set(model, hold.train)
    anchor_set = residual_set(model, anchors)
    val_set = residual_set(model, hold.held_out) if hold.held_out else None
    report = fit_residual(model, real_set, anchor_set, val_set, seed=seed)
    model.eval()
    meta = pipeline.finite_or_none(
        {
            "family": model.family,
            "hparams": model.hparams(),
            "dt_s": float(dt_s),
            "history": int(model.history),
            "frame": "ENU, metres, z up; seconds",
            "preset": "calibrated",
            "method": Method.CALIBRATED.value,
            "training": {"seconds": cal.seconds + (time.perf_counter() - t0), "stopped": report.stopped, "residual": report.to_json()},
            "training_data": describe_data(hold.train),
            "parent": None,
            "metrics": {
                "val_one_step_mse_m2": validation_mse(model, hold.held_out, open_loop=False) if hold.held_out else None,
                "val_open_loop_mse_m2": validation_mse(model, hold.held_out, open_loop=True) if hold.held_out else None,
            },
            "envelope": env,
            "training_envelope": Envelope.from_flights(hold.train, cal.delay_baseline_s).to_json(),
            "anchors": {"n_flights": len(anchors), "duration_s": sum(f.duration_s for f in anchors)},
            "system_identification": cal.to_json(),
        }
    )
    return TrainedModel(model, meta, None)


def base_profile_of(tm: TrainedModel) -> VehicleParams:
    """The profile whose unidentifiable fields (mass, limits, yaw loop) a calibration keeps: a physics
    model's own, else the profile a model's training dataset was simulated with when it is a shipped
    one, else paper-quadrotor's."""
    from sim.params import list_profiles, load_profile
    from trajcast.defaults import DEFAULT_VEHICLE_TYPE

    physics = getattr(tm.model, "physics", tm.model)
    if hasattr(physics, "base") and isinstance(physics.base, VehicleParams):
        return physics.profile
    name = (tm.metadata.get("dataset") or {}).get("profile")
    return load_profile(name if name in list_profiles() else DEFAULT_VEHICLE_TYPE)


def train_gated(
    family: str,
    flights_sim: Sequence[Flight],
    preset: Preset,
    *,
    base_profile: VehicleParams,
    hparams: dict[str, Any] | None = None,
    seed: int = 0,
    progress: bool = False,
) -> GatedResult:
    """``trajcast train`` on real flight logs: train on the training part, then the same gate."""
    t0 = time.perf_counter()
    hp = dict(hparams or {})
    dt_s = float(hp.get("dt_s", pipeline.flights_step_s(flights_sim)))
    hold_sim, hold = _split(flights_sim, dt_s)
    hp["dt_s"] = dt_s
    new = pipeline.fit(family, hold.train, preset, hparams=hp, seed=seed, progress=progress)
    _held_out_intervals(new, hold.held_out)
    steps = dt_s / sysid.SIM_DT_S
    if abs(steps - round(steps)) < 1e-6 and round(steps) >= 1:
        physics_tm, cal, note = _physics(hold_sim.train, base_profile, "physics", dt_s, seed)
    else:
        physics_tm, cal, note = None, None, f"no calibrated physics: the model step {dt_s:g} s is not a whole number of simulator periods"
    extra = {}
    if physics_tm is not None:
        _held_out_intervals(physics_tm, hold.held_out)
        extra["physics"] = physics_tm
    if abs(steps - round(steps)) < 1e-6 and round(steps) >= 1:
        cascade_tm, cascade_note = _cascade(hold_sim.train, dt_s, seed)
        if cascade_tm is not None:
            _held_out_intervals(cascade_tm, hold.held_out)
            extra["cascade"] = cascade_tm
        note = "; ".join(x for x in (note, cascade_note) if x)
    delay = cal.delay_baseline_s if cal is not None else sysid.fit_setpoint_delay(hold.train)
    return _finish(new.family, new, extra, hold, delay, t0, note)
