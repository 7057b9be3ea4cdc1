"""From flights to a registered model and back: fit, fine-tune, calibrate, save, load.

A :class:`TrainedModel` is a model plus everything its artifact records: family and hyperparameters,
scaler, time step, training data (hashes, durations), parent version when fine-tuned, validation
metrics, prediction-interval calibration. The registry stores it as a state_dict and JSON metadata;
:func:`load` rebuilds it from those alone.
"""

from __future__ import annotations

import copy
import hashlib
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from models import families, sysid
from models.base import flight_inputs
from models.envelope import Envelope
from models.evaluate import Calibration, calibrate
from models.logs import read_flights, resample
from models.physics import PhysicsModel
from models.registry import ArtifactInfo, Registry
from models.train import Preset, TrainReport, finetune_preset, split_flights, train, validation_mse
from sim.flight import Flight
from sim.params import VehicleParams
from trajcast.errors import ModelError, RegistryError

log = logging.getLogger(__name__)

MAX_LISTED_SOURCES = 20
PHYSICS_DT_S = 0.1  # the step of calibrated physics models: the shipped models' step, what the service forecasts at


@dataclass
class TrainedModel:
    model: nn.Module
    metadata: dict[str, Any]
    calibration: Calibration | None = None
    info: ArtifactInfo | None = None  # set once saved to / loaded from a registry

    @property
    def dt_s(self) -> float:
        return float(self.model.dt_s)

    @property
    def family(self) -> str:
        return str(self.model.family)

    @property
    def spec(self) -> str | None:
        return self.info.spec if self.info else None

    @property
    def envelope(self) -> Envelope | None:
        """What the training flights spanned (models/envelope.py); None for artifacts from before it was recorded."""
        return Envelope.from_json(self.metadata.get("training_envelope"))


# --- training data ------------------------------------------------------------------------------


def flights_step_s(flights: Sequence[Flight]) -> float:
    """The median sampling interval over flights."""
    steps = np.concatenate([np.diff(f.t_s) for f in flights if f.n_samples > 1])
    if steps.size == 0:
        raise ModelError("flights need at least 2 samples to have a time step")
    return float(np.median(steps))


def at_step(flights: Sequence[Flight], dt_s: float) -> list[Flight]:
    """Flights on the model's step: already-uniform flights pass through, others are resampled."""
    out: list[Flight] = []
    for f in flights:
        out.extend(resample(f, dt_s))
    if not out:
        raise ModelError(f"no usable flight segment at a step of {dt_s} s")
    return out


def read_for_model(paths: Sequence[str | Path], dt_s: float) -> list[Flight]:
    """Flight logs (CSV, .ulg, .tlog), resampled to ``dt_s``, gaps split."""
    out: list[Flight] = []
    for p in paths:
        out.extend(read_flights(p, dt_s))
    return out


def describe_data(flights: Sequence[Flight]) -> dict[str, Any]:
    """What the metadata records of training data: hashes of the inputs, durations, sources."""
    h = hashlib.sha256()
    sources: list[str] = []
    for f in flights:
        h.update(np.ascontiguousarray(flight_inputs(f), dtype=np.float64).tobytes())
        src = f.meta.get("source")
        if src and src not in sources:
            sources.append(str(src))
    return {
        "n_flights": len(flights),
        "duration_s": round(float(sum(f.duration_s for f in flights)), 6),
        "n_samples": int(sum(f.n_samples for f in flights)),
        "inputs_sha256": h.hexdigest(),
        "sources": sources[:MAX_LISTED_SOURCES],
        "n_sources": len(sources),
    }


# --- fit / fine-tune ------------------------------------------------------------------------------


def _calibrate(model: nn.Module, flights: Sequence[Flight], preset: Preset, seed: int) -> tuple[Calibration, str]:
    _, val = split_flights(flights, preset.val_fraction, seed)
    if val:
        return calibrate(model, val), "validation split"
    return calibrate(model, flights), "training flights (in-sample: no validation split in this preset)"


def fit(
    family: str,
    flights: Sequence[Flight],
    preset: Preset,
    *,
    hparams: dict[str, Any] | None = None,
    seed: int = 0,
    progress: bool = False,
    extra: dict[str, Any] | None = None,
) -> TrainedModel:
    """Train a new model of ``family`` on ``flights`` at their own step."""
    if families.resolve_family(family) not in families.TRAINABLE:
        raise ModelError(f"{family} models are identified, not trained: use 'trajcast calibrate'")
    dt_s = flights_step_s(flights)
    hp = dict(hparams or {})
    hp.setdefault("dt_s", round(dt_s, 9))
    torch.manual_seed(seed)  # the initial weights too: the same data and seed give the same model
    model = families.build(family, hp)
    data = at_step(flights, model.dt_s)
    report = train(model, data, preset, seed=seed, progress=progress)
    cal, cal_on = _calibrate(model, data, preset, seed)
    meta = _metadata(model, preset, report, data, cal, cal_on, parent=None, extra=extra)
    return TrainedModel(model, meta, cal)


def _identified(
    model: nn.Module, flights: Sequence[Flight], *, preset: str, seconds: float, evaluations: int, delay_s: float, on: str, extra: dict[str, Any]
) -> TrainedModel:
    """A model identified (not trained) on ``flights``, wrapped with its intervals and metrics, both
    in-sample on ``on`` flights."""
    dt_s = float(model.dt_s)
    data = at_step(flights, dt_s)
    intervals = calibrate(model, data)
    meta = finite_or_none(
        {
            "family": model.family,
            "hparams": model.hparams(),
            "dt_s": dt_s,
            "history": int(model.history),
            "frame": "ENU, metres, z up; seconds",
            "preset": preset,
            "training": {"seconds": seconds, "evaluations": evaluations, "stopped": "finished"},
            "training_data": describe_data(data),
            "parent": None,
            "metrics": {
                "val_one_step_mse_m2": validation_mse(model, data, open_loop=False),
                "val_open_loop_mse_m2": validation_mse(model, data, open_loop=True),
                "validated_on": f"the {on} flights (in-sample)",
            },
            "calibration": intervals.to_json(),
            "calibrated_on": f"the {on} flights (in-sample)",
            "delay_baseline_s": delay_s,
            "training_envelope": Envelope.from_flights(data, delay_s).to_json(),
            **extra,
        }
    )
    return TrainedModel(model, meta, intervals)


def fit_cascade(flights: Sequence[Flight], *, dt_s: float = PHYSICS_DT_S, seed: int = 0) -> TrainedModel:
    """Fit the PID cascade (:mod:`models.cascade`) to ``flights`` (on its 0.01 s step) and wrap it as a
    ``cascade`` model stepping at ``dt_s``, its intervals calibrated on the same flights (in-sample;
    a fine-tune recalibrates them on its held-out part)."""
    import time

    from models import cascade

    t0 = time.perf_counter()
    fit = cascade.fit(flights, seed=seed)
    seconds = time.perf_counter() - t0
    model = cascade.CascadeModel.from_fit(fit, dt_s)
    delay = sysid.fit_setpoint_delay(flights)
    return _identified(
        model, flights, preset="fit", seconds=seconds, evaluations=fit.evaluations, delay_s=delay, on="fitted", extra={"cascade_fit": fit.to_json()}
    )


def fit_physics(
    flights: Sequence[Flight],
    base_profile: VehicleParams,
    *,
    name: str,
    dt_s: float = PHYSICS_DT_S,
    seed: int = 0,
    extra: dict[str, Any] | None = None,
) -> tuple[TrainedModel, sysid.Calibration]:
    """Identify ``base_profile``'s dynamics from ``flights`` (on the simulator's step) and wrap the
    calibrated profile as a ``physics`` model stepping at ``dt_s``, its intervals calibrated on the
    same flights (in-sample: the physics has 7 parameters, not thousands)."""
    cal = sysid.calibrate(flights, base_profile, name=name, seed=seed)
    model = PhysicsModel.from_profile(cal.profile, dt_s)
    info = {"system_identification": cal.to_json(), **(extra or {})}
    tm = _identified(
        model, flights, preset="calibrate", seconds=cal.seconds, evaluations=cal.evaluations, delay_s=cal.delay_baseline_s, on="calibration", extra=info
    )
    return tm, cal


def finetune(
    base: TrainedModel,
    flights: Sequence[Flight],
    preset: Preset,
    *,
    seed: int = 0,
    progress: bool = False,
    extra: dict[str, Any] | None = None,
) -> TrainedModel:
    """The hybrid framework: start from ``base``, keep its scaling, train on a little real data."""
    if base.family not in families.TRAINABLE:
        raise ModelError(f"{base.spec or 'the base'} is a {base.family} model: it is identified, not fine-tuned; calibrate it again ('trajcast calibrate')")
    model = copy.deepcopy(base.model)
    data = at_step(flights, model.dt_s)
    ft = finetune_preset(preset)
    report = train(model, data, ft, seed=seed, fit_normalisation=False, progress=progress)
    cal, cal_on = _calibrate(model, data, ft, seed)
    meta = _metadata(model, ft, report, data, cal, cal_on, parent=base.spec or base.metadata.get("name"), extra=extra)
    return TrainedModel(model, meta, cal)


def _metadata(
    model: nn.Module,
    preset: Preset,
    report: TrainReport,
    data: Sequence[Flight],
    cal: Calibration,
    cal_on: str,
    parent: str | None,
    extra: dict[str, Any] | None,
) -> dict[str, Any]:
    scalers = {name: m.to_json() for name, m in model.named_modules() if hasattr(m, "to_json") and name}
    return finite_or_none(
        {
            "family": model.family,
            "hparams": model.hparams(),
            "dt_s": float(model.dt_s),
            "history": int(model.history),
            "scaler": scalers,
            "frame": "ENU, metres, z up; seconds",
            "preset": preset.name,
            "training": report.to_json(),
            "training_data": describe_data(data),
            "parent": parent,
            "metrics": {"val_one_step_mse_m2": report.val_one_step_mse_m2, "val_open_loop_mse_m2": report.val_open_loop_mse_m2},
            "calibration": cal.to_json(),
            "calibrated_on": cal_on,
            "delay_baseline_s": (delay := sysid.fit_setpoint_delay(data)),
            "training_envelope": Envelope.from_flights(data, delay).to_json(),
            **(extra or {}),
        }
    )


def finite_or_none(value: Any) -> Any:
    """JSON has no inf or NaN (an unstable validation rollout gives them): they are stored as null."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: finite_or_none(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [finite_or_none(v) for v in value]
    return value


# --- registry ---------------------------------------------------------------------------------------


def save(registry: Registry, vehicle_type: str, tm: TrainedModel) -> ArtifactInfo:
    info = registry.save(vehicle_type, tm.model.state_dict(), tm.metadata)
    tm.info = info
    log.info("saved %s (%s) to %s", info.spec, tm.family, info.path)
    return info


def load(registry: Registry, spec: str) -> TrainedModel:
    """Rebuild a model from its artifact alone (weights verified by the registry)."""
    state, info = registry.load(spec)
    meta = info.metadata
    try:
        model = families.build(meta["family"], meta["hparams"])
        model.load_state_dict(state, strict=True)
    except (ModelError, KeyError, RuntimeError) as err:
        raise RegistryError(f"artifact {info.spec} does not rebuild a model: {err}") from err
    model.eval()
    cal = Calibration.from_json(meta["calibration"]) if meta.get("calibration") else None
    return TrainedModel(model, dict(meta), cal, info)
