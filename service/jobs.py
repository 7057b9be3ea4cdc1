"""Fine-tune jobs: run off the event loop in one worker thread, one at a time, with their state.

A job fine-tunes a base model on flights (an uploaded file, or flights the bridge recorded) and
saves the result as the next version of the vehicle type. It never activates it: a failed job, or a
finished one, leaves the active model untouched until someone activates the new version.
"""

from __future__ import annotations

import enum
import logging
import tempfile
import threading
import time
import uuid
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

from models import pipeline
from models.registry import Registry
from models.train import get_preset
from service.errors_text import client_text
from sim.flight import Flight
from trajcast.errors import TrajcastError

log = logging.getLogger(__name__)

MAX_JOBS_KEPT = 200


class JobState(enum.StrEnum):
    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"


@dataclass
class Job:
    id: str
    vehicle_type: str
    base: str
    state: JobState = JobState.QUEUED
    progress: float = 0.0  # 0..1, coarse: loading, training, saving
    stage: str = "queued"
    message: str | None = None
    result: str | None = None  # the saved spec
    created_s: float = field(default_factory=time.time)
    started_s: float | None = None
    finished_s: float | None = None


class JobManager:
    def __init__(self, registry: Registry, preset: str = "fast", on_change: Callable[[], None] | None = None) -> None:
        self.registry = registry
        self.preset = preset
        self._jobs: dict[str, Job] = {}
        self._lock = threading.Lock()
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="finetune")
        self._on_change = on_change

    def submit_file(self, vehicle_type: str, base: str, data: bytes, suffix: str) -> Job:
        """A job on an uploaded flight file (.csv, .ulg or .tlog), kept in a temporary file."""
        tmp = tempfile.NamedTemporaryFile(prefix="trajcast-upload-", suffix=suffix, delete=False)  # noqa: SIM115 - removed after the job
        with tmp:
            tmp.write(data)
        path = Path(tmp.name)

        def flights(dt_s: float) -> list[Flight]:
            try:
                return pipeline.read_for_model([path], dt_s)
            finally:
                path.unlink(missing_ok=True)

        return self._submit(vehicle_type, base, flights)

    def submit_flights(self, vehicle_type: str, base: str, load: Callable[[], list[Flight]]) -> Job:
        """A job on flights given by a loader (recorded flights), resampled to the base's step."""
        return self._submit(vehicle_type, base, lambda dt_s: pipeline.at_step(load(), dt_s))

    def _submit(self, vehicle_type: str, base: str, flights: Callable[[float], list[Flight]]) -> Job:
        job = Job(uuid.uuid4().hex[:12], vehicle_type, base)
        with self._lock:
            self._jobs[job.id] = job
            if len(self._jobs) > MAX_JOBS_KEPT:  # forget the oldest finished ones
                for old in sorted(self._jobs.values(), key=lambda j: j.created_s):
                    if old.state in (JobState.SUCCEEDED, JobState.FAILED) and len(self._jobs) > MAX_JOBS_KEPT:
                        del self._jobs[old.id]
        self._pool.submit(self._run, job, flights)
        return job

    def _set(self, job: Job, **changes: object) -> None:
        with self._lock:
            for k, v in changes.items():
                setattr(job, k, v)
        if self._on_change is not None:
            self._on_change()

    def _run(self, job: Job, flights: Callable[[float], list[Flight]]) -> None:
        self._set(job, state=JobState.RUNNING, started_s=time.time(), stage="loading", progress=0.05)
        try:
            base = pipeline.load(self.registry, job.base)
            data = flights(base.dt_s)
            if not data:
                raise TrajcastError("no usable flight segment in the data")
            self._set(job, stage="training", progress=0.2)
            tm = pipeline.finetune(base, data, get_preset(self.preset))
            self._set(job, stage="saving", progress=0.95)
            info = pipeline.save(self.registry, job.vehicle_type, tm)
            self._set(job, state=JobState.SUCCEEDED, result=info.spec, stage="done", progress=1.0, finished_s=time.time())
            log.info("fine-tune job %s: saved %s", job.id, info.spec)
        except TrajcastError as err:
            self._set(job, state=JobState.FAILED, message=client_text(str(err)), stage="failed", finished_s=time.time())
            log.info("fine-tune job %s failed: %s", job.id, err)
        except Exception as err:  # a bug must fail the job, not the worker; the traceback is logged
            log.exception("fine-tune job %s crashed", job.id)
            self._set(job, state=JobState.FAILED, message=f"internal error: {type(err).__name__}", stage="failed", finished_s=time.time())

    def get(self, job_id: str) -> Job | None:
        with self._lock:
            job = self._jobs.get(job_id)
            return None if job is None else Job(**job.__dict__)

    def counts(self) -> dict[str, int]:
        with self._lock:
            out = {s.value: 0 for s in JobState}
            for j in self._jobs.values():
                out[j.state.value] += 1
            return out

    def shutdown(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)
