"""A fine-tune job's record (:class:`Job`, :class:`JobState`) and its work (:func:`run_finetune`),
whoever keeps the record: the embedded job manager (:mod:`service.jobs`, SQLite) or the Redis-backed
one of a replicated deployment (:mod:`service.scale.jobs`).

The work: load the base, fine-tune through the gate (models/finetune.py), make the version served so
far explicit (:meth:`service.forecast.ActiveVersions.pin`), save, and activate if the job asks; every
stage is recorded through the caller's ``record``. A job that is run elsewhere by now (``abandoned``
returns True: its replica lost it) stops before it saves anything.
"""

from __future__ import annotations

import enum
import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from models import pipeline
from models.finetune import Method, base_profile_of, finetune_gated
from models.registry import parse_spec
from models.sysid import SIM_DT_S
from models.train import get_preset
from service.errors_text import client_text
from service.forecast import ForecastEngine, UnknownModelError
from sim.flight import Flight
from trajcast.errors import TrajcastError

log = logging.getLogger(__name__)


class JobState(enum.StrEnum):
    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"


FINISHED = (JobState.SUCCEEDED, JobState.FAILED)


@dataclass
class Job:
    id: str
    vehicle_type: str
    base: str
    activate: bool = False  # activate the result once the job has succeeded
    state: JobState = JobState.QUEUED
    progress: float = 0.0  # 0..1, coarse: loading, training, saving
    stage: str = "queued"
    message: str | None = None
    result: str | None = None  # the saved spec
    created_s: float = field(default_factory=time.time)
    started_s: float | None = None
    finished_s: float | None = None
    method: str = Method.CALIBRATED.value
    gate: str | None = None  # JSON: the gate's verdict (models.gate.GateResult.to_json)


Record = Callable[..., None]  # record(**changes): apply the changes to the job and keep them
Flights = Callable[[float], list[Flight]]  # the job's flights at a step (s)


class JobAbandonedError(Exception):
    """The job is no longer this process's to finish (another replica runs it now)."""


def pin_served(engine: ForecastEngine, vehicle_type: str) -> None:
    """Before a new version of the type is saved: make the version served so far explicit, so that
    "no entry: the latest version" does not switch to the new one."""
    active = engine.active
    if active.get(vehicle_type) is not None:
        return
    try:
        spec = engine.resolve_spec(vehicle_type)
    except UnknownModelError:
        return  # a new type: nothing serves yet, its first version will
    name, version = parse_spec(spec)
    assert version is not None
    if active.pin(name, version):  # RegistryError if active.json cannot be written: the job fails, nothing saved
        log.info("pinned %s, served so far, as the active version of %s before saving a new version", spec, name)


def run_finetune(engine: ForecastEngine, preset: str, job: Job, flights: Flights, record: Record, abandoned: Callable[[], bool] = lambda: False) -> None:
    """Run ``job`` to its end (succeeded or failed, recorded); a domain error or a bug fails the job,
    never the caller. Returns early, recording nothing more, once ``abandoned()`` is True."""
    registry = engine.registry

    def check() -> None:
        if abandoned():
            raise JobAbandonedError(job.id)

    record(state=JobState.RUNNING, started_s=time.time(), stage="loading", progress=0.05)
    try:
        base = pipeline.load(registry, job.base)
        data = flights(SIM_DT_S)  # calibration needs the simulator's step; models resample from it
        if not data:
            raise TrajcastError("no usable flight segment in the data")
        check()
        record(stage="training", progress=0.2)
        gated = finetune_gated(data, name=job.vehicle_type, method=Method(job.method), base=base, base_profile=base_profile_of(base), preset=get_preset(preset))
        check()
        record(stage="saving", progress=0.95, gate=json.dumps(gated.gate.to_json()), message=gated.gate.reason)
        pin_served(engine, job.vehicle_type)
        info = pipeline.save(registry, job.vehicle_type, gated.served)
        if job.activate:
            record(stage="activating", result=info.spec, progress=0.98)
            try:
                engine.model(info.spec)  # it must load before it serves
                engine.active.set(info.vehicle_type, info.version)
            except TrajcastError as err:
                raise TrajcastError(f"saved {info.spec} but did not activate it: {err}") from err
            log.info("fine-tune job %s: activated %s", job.id, info.spec)
        record(state=JobState.SUCCEEDED, result=info.spec, stage="done", progress=1.0, finished_s=time.time())
        log.info("fine-tune job %s: saved %s", job.id, info.spec)
    except JobAbandonedError:
        log.warning("fine-tune job %s: abandoned before saving (another replica runs it now)", job.id)
    except TrajcastError as err:
        record(state=JobState.FAILED, message=client_text(str(err)), stage="failed", finished_s=time.time())
        log.info("fine-tune job %s failed: %s", job.id, err)
    except Exception as err:  # a bug must fail the job, not the worker; the traceback is logged
        log.exception("fine-tune job %s crashed", job.id)
        record(state=JobState.FAILED, message=f"internal error: {type(err).__name__}", stage="failed", finished_s=time.time())
