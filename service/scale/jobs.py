"""Fine-tune jobs of a replicated deployment: queued in Redis, worked by any replica, their records in
Redis (:mod:`service.scale.job_records`) so that ``GET /v1/jobs`` on any replica shows every job as it runs.

The queue is a Redis Stream worked through one consumer group (:mod:`service.scale.job_queue`):
each replica runs one worker task, one job at a time; the training runs in a worker thread, off the
loop, as in the embedded manager (:mod:`service.jobs`), and is :func:`service.finetune_run.run_finetune`.
An entry is a job id and a count, never code. The keys are hash-tagged ``{jobs}``: a Redis Cluster
shares jobs as one Redis does.

Data: an upload (or the recorded flights asked for) is written under ``<registry>/.uploads/<job id>/``
on the registry volume that every replica shares, before the job is queued, and removed once the job
has finished. Not in Redis: a flight log may be as large as the request limit (tens of MB of tlog),
and it would sit in Redis's memory for as long as the job waits; the volume must be shared anyway,
for the model the job saves.

A replica that dies while it runs a job: its worker claims the job's entry anew every third of the
lease (:data:`LEASE_S` unless told); once the entry has been idle for a lease, the next worker that
looks for work (at once when idle: it waits on the stream at most a second) takes it over and runs
the job again from the start (attempt 2, said in the record's message). After :data:`MAX_ATTEMPTS`
the job is marked failed instead. A replica shut down cleanly hands its job back at once (a new
entry that the next free worker takes); its training thread, which cannot be interrupted, stops
before it saves anything, as does one whose renewal failed for longer than the lease (another
replica may run the job by then).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import shutil
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np

from models import pipeline
from models.finetune import Method
from service.finetune_run import FINISHED, Job, JobState, run_finetune
from service.forecast import ForecastEngine
from service.scale.config import ScaleConfig
from service.scale.connection import REDIS_ERRORS, Client, RedisUnavailableError, raise_if_cancelled
from service.scale.job_queue import JobQueue, Taken
from service.scale.job_records import RedisJobRecords
from service.scale.keys import Keys
from sim.flight import Flight
from trajcast.errors import TrajcastError

log = logging.getLogger(__name__)

LEASE_S = 15.0  # a dead replica's job passes on after this
MAX_ATTEMPTS = 3  # runs of one job (a job whose replica dies each time fails after these)
JOB_TIMEOUT_S = 6 * 3600.0  # a fine-tune running longer fails
UPLOADS_DIR = ".uploads"  # in the registry's root: not a vehicle type name, so never listed as one
RETRY_S = 1.0  # wait before polling again after Redis failed
STALE_UPLOAD_S = 2 * 86400.0  # job data folders older than this (their job long finished or lost) are removed
UPLOAD_NAME = "upload"
FLIGHT_GLOB = "flight-*.npz"


def save_flights(flights: list[Flight], folder: Path) -> None:
    """Recorded flights as ``flight-K.npz`` (arrays and the JSON of their meta; no pickle)."""
    for k, f in enumerate(flights):
        meta = json.dumps(f.meta, default=str)
        np.savez(folder / f"flight-{k}.npz", t_s=f.t_s, pos_d_m=f.pos_d_m, psi_d_rad=f.psi_d_rad, pos_m=f.pos_m, wind_m_s=f.wind_m_s, meta=np.array(meta))


def load_flights(folder: Path) -> list[Flight]:
    out = []
    for path in sorted(folder.glob(FLIGHT_GLOB)):
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: np.asarray(z[k], dtype=np.float64) for k in ("t_s", "pos_d_m", "psi_d_rad", "pos_m", "wind_m_s")}
            out.append(Flight(**arrays, meta=json.loads(str(z["meta"]))))
    return out


def job_flights(folder: Path) -> Callable[[float], list[Flight]]:
    """The job's flights at a step, from its folder on the shared volume."""

    def flights(dt_s: float) -> list[Flight]:
        uploads = sorted(folder.glob(f"{UPLOAD_NAME}.*"))
        if uploads:
            return pipeline.read_for_model(uploads, dt_s)
        recorded = load_flights(folder)
        if not recorded:
            raise TrajcastError("the job's data is gone from the shared registry volume")
        return pipeline.at_step(recorded, dt_s)

    return flights


class SharedJobManager:
    """The job manager of a replica (the interface of :class:`service.jobs.JobManager` that the routes use)."""

    def __init__(self, engine: ForecastEngine, client: Client, keys: Keys, cfg: ScaleConfig, preset: str = "fast", lease_s: float = LEASE_S) -> None:
        self.engine = engine
        self.lease_s = lease_s
        self.keys = keys
        self.cfg = cfg
        self.preset = preset
        self.records = RedisJobRecords(client, keys)
        self.uploads = engine.registry.root / UPLOADS_DIR
        self.queue = JobQueue(client, keys, cfg, lease_s)
        self._closed = False

    @property
    def warnings(self) -> list[str]:
        return []

    # --- what the routes call ------------------------------------------------------------------------

    async def submit_file(self, vehicle_type: str, base: str, data: bytes, suffix: str, activate: bool = False, method: Method = Method.CALIBRATED) -> Job:
        """A job on an uploaded flight file, kept on the shared volume until the job ends."""
        job = self._new(vehicle_type, base, activate, method)
        await asyncio.to_thread(self._write, job.id, lambda d: (d / f"{UPLOAD_NAME}{suffix}").write_bytes(data))
        return await self._enqueue(job)

    async def submit_flights(
        self, vehicle_type: str, base: str, load: Callable[[], list[Flight]], activate: bool = False, method: Method = Method.CALIBRATED
    ) -> Job:
        """A job on recorded flights: loaded here (the flight recorder is this replica's), kept on the shared volume."""
        job = self._new(vehicle_type, base, activate, method)
        flights = await asyncio.to_thread(load)  # RecorderError: the route answers with it, nothing queued
        await asyncio.to_thread(self._write, job.id, lambda d: save_flights(flights, d))
        return await self._enqueue(job)

    async def get(self, job_id: str) -> Job | None:
        return await self.records.get(job_id)

    async def list(self, limit: int = 100) -> list[Job]:
        return await self.records.list(limit)

    async def counts(self) -> dict[str, int]:
        return await self.records.counts()

    def shutdown(self) -> None:
        """Stop taking jobs (the worker task is cancelled by its owner); the queue keeps the queued ones for the other replicas."""
        self._closed = True

    # --- submission ----------------------------------------------------------------------------------

    @staticmethod
    def _new(vehicle_type: str, base: str, activate: bool, method: Method) -> Job:
        return Job(uuid.uuid4().hex[:12], vehicle_type, base, activate=activate, method=method.value)

    def _folder(self, job_id: str) -> Path:
        return self.uploads / job_id

    def _write(self, job_id: str, write: Callable[[Path], object]) -> None:
        folder = self._folder(job_id)
        folder.mkdir(parents=True, exist_ok=False)
        write(folder)

    def _forget_data(self, job_id: str) -> None:
        shutil.rmtree(self._folder(job_id), ignore_errors=True)

    async def _enqueue(self, job: Job) -> Job:
        try:
            await self.records.add(job, self.cfg.replica_id)
            await self.queue.ensure_group()
            await self.queue.put(job.id)
        except (*REDIS_ERRORS, RedisUnavailableError) as err:
            await asyncio.to_thread(self._forget_data, job.id)
            with contextlib.suppress(RedisUnavailableError):
                await self.records.put(replace(job, state=JobState.FAILED, stage="failed", message="could not be queued", finished_s=time.time()), None, 0)
            raise err if isinstance(err, RedisUnavailableError) else RedisUnavailableError(f"fine-tune queue: Redis failed: {err}") from err
        return replace(job)

    # --- running -------------------------------------------------------------------------------------

    async def work(self, job_id: str, attempt: int, taken: Taken | None = None) -> None:
        """Run the job whose record is ``job_id`` (run ``attempt``), keeping its queue entry ``taken``
        this worker's while it runs, and acknowledging it once the job needs no more runs."""
        try:
            job = await self.records.get(job_id)
        except RedisUnavailableError:
            log.warning("fine-tune job %s: its record cannot be read; it is taken again after the lease", job_id)
            return  # not acknowledged: a worker reclaims the entry once it has been idle for a lease
        if job is None or job.state in FINISHED:
            log.info("fine-tune job %s: %s, nothing to run", job_id, "no record" if job is None else f"already {job.state.value}")
            await self._done(taken)
            return
        if attempt > MAX_ATTEMPTS:
            message = f"its replica stopped while running it, {MAX_ATTEMPTS} times"
            await self.records.put(replace(job, state=JobState.FAILED, stage="failed", message=message, finished_s=time.time()), None, attempt)
            await asyncio.to_thread(self._forget_data, job_id)
            await self._done(taken)
            return
        job = replace(job, state=JobState.QUEUED, progress=0.0, gate=None, result=None)
        note = f"run again (attempt {attempt}) after the replica running it stopped" if attempt > 1 else None
        job.message = note
        lost = threading.Event()
        loop = asyncio.get_running_loop()
        renew = asyncio.create_task(self._renew(taken, lost)) if taken is not None else None

        def record(**changes: object) -> None:
            if lost.is_set():
                return
            if note is not None and changes.get("message"):
                changes["message"] = f"{note}; {changes['message']}"
            for k, v in changes.items():
                setattr(job, k, v)
            try:
                asyncio.run_coroutine_threadsafe(self.records.put(replace(job), self.cfg.replica_id, attempt), loop).result(timeout=2 * self.cfg.timeout_s + 1)
            except Exception as err:  # the job goes on; only its record lags
                log.error("fine-tune job %s: cannot record its state %s: %s", job_id, job.state.value, err)

        try:
            run = asyncio.to_thread(run_finetune, self.engine, self.preset, job, job_flights(self._folder(job_id)), record, lost.is_set)
            await asyncio.wait_for(run, JOB_TIMEOUT_S)
        except asyncio.CancelledError:
            lost.set()  # this replica is shutting down: the job goes back to the queue, the thread saves nothing
            with contextlib.suppress(RedisUnavailableError, *REDIS_ERRORS):
                await asyncio.shield(self._hand_back(job, taken, attempt))
            raise
        except TimeoutError:
            lost.set()
            message = f"ran longer than {JOB_TIMEOUT_S:g} s"
            await self.records.put(replace(job, state=JobState.FAILED, stage="failed", message=message, finished_s=time.time()), None, attempt)
        finally:
            if renew is not None:
                renew.cancel()
        if lost.is_set() and job.state not in FINISHED:
            return  # another worker may run it now: its entry is not this worker's to acknowledge
        if job.state in FINISHED:
            await asyncio.to_thread(self._forget_data, job_id)
        await self._done(taken)

    async def _done(self, taken: Taken | None) -> None:
        if taken is not None:
            with contextlib.suppress(*REDIS_ERRORS):  # unacknowledged, it is taken again after the lease and found finished
                await self.queue.done(taken.entry_id)

    async def _hand_back(self, job: Job, taken: Taken | None, attempt: int) -> None:
        await self.records.put(replace(job, state=JobState.QUEUED, stage="queued", progress=0.0), None, attempt)
        if taken is not None:
            await self.queue.hand_back(taken)

    async def _renew(self, taken: Taken, lost: threading.Event) -> None:
        """Keep the job's queue entry this worker's while it runs; set ``lost`` once it may have passed on."""
        loop = asyncio.get_running_loop()
        renewed = loop.time()
        while True:
            await asyncio.sleep(self.lease_s / 3)
            try:
                if not await self.queue.renew(taken.entry_id):
                    log.error("fine-tune job %s: its queue entry is another worker's now; this replica stops before saving", taken.job_id)
                    lost.set()
                    return
                renewed = loop.time()
            except REDIS_ERRORS as err:
                raise_if_cancelled()
                if loop.time() - renewed > self.lease_s:
                    log.error("fine-tune job %s: cannot renew its lease for %g s (%s); this replica stops before saving", taken.job_id, self.lease_s, err)
                    lost.set()
                    return

    async def run_worker(self) -> None:
        """This replica's worker, until cancelled (a running job is then handed back): one job at a
        time. Redis failing (a restart) does not end it: it looks again every RETRY_S."""
        while True:
            try:
                await self.queue.ensure_group()
                taken = await self.queue.take()
            except REDIS_ERRORS as err:
                raise_if_cancelled()
                log.warning("fine-tune worker: Redis failed (%s); looking again in %g s", err, RETRY_S)
                self.queue.lost()
                await asyncio.sleep(RETRY_S)
                continue
            if taken is not None:
                log.info("fine-tune job %s: taken (attempt %d)", taken.job_id, taken.attempt)
                try:
                    await self.work(taken.job_id, taken.attempt, taken)
                except (*REDIS_ERRORS, RedisUnavailableError) as err:
                    raise_if_cancelled()
                    log.warning("fine-tune job %s: Redis failed while it ran (%s); it is taken again after the lease", taken.job_id, err)


def clean_stale_uploads(root: Path, max_age_s: float = STALE_UPLOAD_S) -> list[Path]:
    """Remove job data folders older than ``max_age_s`` (a job long finished or lost); what was removed."""
    now = time.time()
    gone: list[Path] = []
    with contextlib.suppress(FileNotFoundError):
        for folder in (root / UPLOADS_DIR).iterdir():
            with contextlib.suppress(OSError):
                if now - folder.stat().st_mtime > max_age_s:
                    shutil.rmtree(folder, ignore_errors=True)
                    gone.append(folder)
    if gone:
        log.info("removed %d stale fine-tune data folder(s) from %s", len(gone), root / UPLOADS_DIR)
    return gone
