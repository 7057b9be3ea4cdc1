"""Fine-tune jobs: run off the event loop in one worker thread, one at a time, with their state.

A job fine-tunes a base model on flights (an uploaded file, or flights the bridge recorded) and
saves the result as the next version of the vehicle type. It does not change which version serves
unless it was submitted with ``activate=True``: then, and only once it has succeeded (saved, and the
new version loads), the new version is activated. Without it, before saving a new version of a type
that has no ``active.json`` entry yet, the job writes the entry for the version served so far
(:meth:`service.forecast.ActiveVersions.pin`), since a type without an entry serves its latest
version; a failed job, or a finished one, thus leaves the served model untouched.

The routes call the manager's ``submit_*``, ``get``, ``list`` and ``counts`` as coroutines: the
same calls of a replicated deployment's manager (:mod:`service.scale.jobs`) go to Redis. Here they
are quick local calls. The job's work itself is :func:`service.finetune_run.run_finetune`.

Job records are kept in SQLite (:class:`JobStore`: by default ``jobs.sqlite`` in the registry's
root, WAL, one table), so ``GET /v1/jobs`` and ``/v1/jobs/{id}`` outlive a restart. Jobs that were
queued or running when the process died are marked failed ("interrupted by restart") when the next
process opens the store.

Schema (``PRAGMA application_id`` = :data:`APPLICATION_ID`, ``PRAGMA user_version`` = :data:`SCHEMA_VERSION`)::

    jobs(job_id TEXT PRIMARY KEY, vehicle_type TEXT, base TEXT, activate INTEGER, state TEXT,
         stage TEXT, progress REAL, message TEXT NULL, result TEXT NULL, created_s REAL,
         started_s REAL NULL, finished_s REAL NULL,
         method TEXT, gate TEXT NULL)                   -- index jobs_by_created (created_s)

``method`` is the fine-tune method (models/finetune.py: ``calibrated`` or ``paper``), ``gate`` the
JSON of the gate's verdict: every candidate's held-out error and which one was saved. A schema 1
database (before both) is migrated in place: its jobs read as ``paper``, without a gate.

The gate decides what is saved: the new model when it beats the calibrated physics and the
delayed-setpoint and tracking baselines on held-out real data, else the best of those (the job's
``message`` says why). ``activate`` then activates what was saved.
"""

from __future__ import annotations

import contextlib
import logging
import os
import sqlite3
import tempfile
import threading
import time
import uuid
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import fields, replace
from pathlib import Path
from typing import Protocol

from models import pipeline
from models.finetune import Method
from models.registry import Registry
from service.finetune_run import FINISHED, Flights, Job, JobState, run_finetune
from service.forecast import ForecastEngine
from sim.flight import Flight
from trajcast.errors import StorageError

__all__ = ["FINISHED", "INTERRUPTED", "Job", "JobManager", "JobState", "JobStore", "JobStoreError", "Jobs", "open_job_store"]

try:  # POSIX; without it (Windows) the single-owner lock is skipped
    import fcntl
except ImportError:  # pragma: no cover
    fcntl = None  # type: ignore[assignment]

log = logging.getLogger(__name__)

MAX_JOBS_KEPT = 1000  # finished jobs kept in the store; older ones are forgotten
APPLICATION_ID = 0x544A434A  # "TJCJ": marks a trajcast job database
SCHEMA_VERSION = 2
JOBS_DB_NAME = "jobs.sqlite"
INTERRUPTED = "interrupted by restart"


class JobStoreError(StorageError):
    """The job database cannot be opened, read or written (HTTP 500)."""


_COLUMNS = (
    "job_id",
    "vehicle_type",
    "base",
    "activate",
    "state",
    "stage",
    "progress",
    "message",
    "result",
    "created_s",
    "started_s",
    "finished_s",
    "method",
    "gate",
)
assert len(_COLUMNS) == len(fields(Job))
_SCHEMA = (
    """CREATE TABLE IF NOT EXISTS jobs (
        job_id TEXT PRIMARY KEY,
        vehicle_type TEXT NOT NULL,
        base TEXT NOT NULL,
        activate INTEGER NOT NULL,
        state TEXT NOT NULL,
        stage TEXT NOT NULL,
        progress REAL NOT NULL,
        message TEXT,
        result TEXT,
        created_s REAL NOT NULL,
        started_s REAL,
        finished_s REAL,
        method TEXT NOT NULL DEFAULT 'paper',
        gate TEXT)""",
    "CREATE INDEX IF NOT EXISTS jobs_by_created ON jobs (created_s)",
    f"PRAGMA application_id = {APPLICATION_ID}",
    f"PRAGMA user_version = {SCHEMA_VERSION}",
)
_SELECT = f"SELECT {', '.join(_COLUMNS)} FROM jobs"
_UPSERT = f"INSERT OR REPLACE INTO jobs ({', '.join(_COLUMNS)}) VALUES ({', '.join('?' * len(_COLUMNS))})"
_PRUNE = "DELETE FROM jobs WHERE job_id IN (SELECT job_id FROM jobs WHERE state IN ('succeeded', 'failed') ORDER BY created_s DESC LIMIT -1 OFFSET ?)"


def _row(job: Job) -> tuple[object, ...]:
    activate, state = int(job.activate), job.state.value
    return (
        job.id,
        job.vehicle_type,
        job.base,
        activate,
        state,
        job.stage,
        job.progress,
        job.message,
        job.result,
        job.created_s,
        job.started_s,
        job.finished_s,
        job.method,
        job.gate,
    )


def _job(row: tuple[object, ...]) -> Job:
    jid, vt, base, activate, state, stage, progress, message, result, created, started, finished, method, gate = row
    return Job(
        str(jid),
        str(vt),
        str(base),
        bool(activate),
        JobState(str(state)),
        float(progress),  # type: ignore[arg-type]
        str(stage),
        message,  # type: ignore[arg-type]
        result,  # type: ignore[arg-type]
        float(created),  # type: ignore[arg-type]
        started,  # type: ignore[arg-type]
        finished,  # type: ignore[arg-type]
        str(method),
        gate,  # type: ignore[arg-type]
    )


class JobStore:
    """Job records in an SQLite file (WAL), or in memory when ``path`` is None. Thread-safe.

    Opening a file marks the jobs it holds as queued or running failed (:data:`INTERRUPTED`): the
    process that ran them is gone. It holds an exclusive ``flock`` on ``<db>.lock`` to know that; a
    second process on the same file (the lock is taken) leaves them alone. :class:`JobStoreError`
    naming the file when it cannot be opened or is not a trajcast job database."""

    def __init__(self, path: Path | None) -> None:
        self.path = path
        self.warnings: list[str] = []
        self._lock = threading.Lock()
        self._lock_fd: int | None = None
        if path is None:
            self._conn = sqlite3.connect(":memory:", isolation_level=None, check_same_thread=False)
        else:
            self._conn = self._open(path)
        try:
            self._init()
        except sqlite3.Error as err:
            self.close()
            raise JobStoreError(f"cannot initialise job database {path}: {err}") from err
        except JobStoreError:
            self.close()
            raise

    @staticmethod
    def _open(path: Path) -> sqlite3.Connection:
        if path.is_dir():
            raise JobStoreError(f"job database {path} is a directory")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            return sqlite3.connect(f"{path.resolve().as_uri()}?mode=rwc", uri=True, timeout=10.0, isolation_level=None, check_same_thread=False)
        except (OSError, sqlite3.Error) as err:
            raise JobStoreError(f"cannot open job database {path}: {err}") from err

    def _init(self) -> None:
        conn, path = self._conn, self.path
        app_id = conn.execute("PRAGMA application_id").fetchone()[0]  # reads the header: garbage fails here
        version = conn.execute("PRAGMA user_version").fetchone()[0]
        if app_id == 0 and version == 0:
            if conn.execute("SELECT count(*) FROM sqlite_master").fetchone()[0]:
                raise JobStoreError(f"{path} is not a trajcast job database (another application's SQLite database)")
        elif app_id != APPLICATION_ID:
            raise JobStoreError(f"{path} is not a trajcast job database (application_id {app_id:#x})")
        elif version == 1:  # before fine-tune methods and the gate: add their columns
            conn.execute("BEGIN IMMEDIATE")
            try:
                conn.execute("ALTER TABLE jobs ADD COLUMN method TEXT NOT NULL DEFAULT 'paper'")
                conn.execute("ALTER TABLE jobs ADD COLUMN gate TEXT")
                conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
                conn.execute("COMMIT")
            except BaseException:
                with contextlib.suppress(sqlite3.Error):
                    conn.execute("ROLLBACK")
                raise
            log.info("%s: job database migrated from schema 1 to %d", path, SCHEMA_VERSION)
        elif version != SCHEMA_VERSION:
            raise JobStoreError(f"{path} has job database schema {version}; this trajcast reads {SCHEMA_VERSION}")
        if path is not None:
            mode = conn.execute("PRAGMA journal_mode = WAL").fetchone()[0]
            if str(mode).lower() != "wal":
                raise JobStoreError(f"cannot put job database {path} in WAL mode (journal_mode stays {mode!r})")
            # as the flight recorder: a commit survives a kill of this process; only an OS crash may roll back the last ones
            conn.execute("PRAGMA synchronous = NORMAL")
        conn.execute("BEGIN IMMEDIATE")
        try:
            for statement in _SCHEMA:
                conn.execute(statement)
            n = 0
            if self._own(path):
                n = conn.execute(
                    "UPDATE jobs SET state = 'failed', stage = 'failed', message = ?, finished_s = ? WHERE state IN ('queued', 'running')",
                    (INTERRUPTED, time.time()),
                ).rowcount
            conn.execute("COMMIT")
        except BaseException:
            with contextlib.suppress(sqlite3.Error):
                conn.execute("ROLLBACK")
            raise
        if n:
            log.warning("%s: %d fine-tune job(s) left queued or running by an earlier process marked failed (%s)", path, n, INTERRUPTED)

    def _own(self, path: Path | None) -> bool:
        """Take the store's lock; False if another live process holds it (its jobs are not interrupted)."""
        if path is None or fcntl is None:
            return True
        lock_path = path.with_name(path.name + ".lock")
        try:
            fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as err:
            raise JobStoreError(f"cannot create lock file {lock_path}: {err.strerror or err}") from err
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            log.warning("job database %s is in use by another process (lock %s): its queued or running jobs are left as they are", path, lock_path)
            return False
        self._lock_fd = fd
        return True

    def _run(self, sql: str, params: tuple[object, ...] = ()) -> list[tuple[object, ...]]:
        try:
            with self._lock:
                return self._conn.execute(sql, params).fetchall()
        except sqlite3.Error as err:
            raise JobStoreError(f"job database {self.path or ':memory:'}: {err}") from err

    def put(self, job: Job) -> None:
        self._run(_UPSERT, _row(job))

    def add(self, job: Job) -> None:
        """A new job; the oldest finished ones beyond :data:`MAX_JOBS_KEPT` are forgotten."""
        self.put(job)
        self._run(_PRUNE, (MAX_JOBS_KEPT,))

    def get(self, job_id: str) -> Job | None:
        rows = self._run(f"{_SELECT} WHERE job_id = ?", (job_id,))
        return _job(rows[0]) if rows else None

    def list(self, limit: int = 100) -> list[Job]:
        """The newest ``limit`` jobs, newest first."""
        return [_job(r) for r in self._run(f"{_SELECT} ORDER BY created_s DESC, rowid DESC LIMIT ?", (int(limit),))]

    def counts(self) -> dict[str, int]:
        out = {s.value: 0 for s in JobState}
        for state, n in self._run("SELECT state, count(*) FROM jobs GROUP BY state"):
            if state in out:
                out[str(state)] = int(n)  # type: ignore[call-overload]
        return out

    def close(self) -> None:
        with self._lock, contextlib.suppress(sqlite3.Error):
            self._conn.close()
        if self._lock_fd is not None:
            os.close(self._lock_fd)  # releases the flock
            self._lock_fd = None


def open_job_store(path: Path) -> JobStore:
    """The job store at ``path``; when it cannot be opened, an in-memory one with a warning saying so
    (jobs then run, but their records do not outlive the process): never a failed start."""
    try:
        return JobStore(path)
    except JobStoreError as err:
        message = f"job records are kept in memory only (not across a restart): {err}"
        log.error("%s", message)
        store = JobStore(None)
        store.warnings.append(message)
        return store


class Jobs(Protocol):
    """What the routes and the app use of a job manager: :class:`JobManager`, or a replicated
    deployment's :class:`service.scale.jobs.SharedJobManager`."""

    @property
    def warnings(self) -> list[str]: ...

    async def submit_file(self, vehicle_type: str, base: str, data: bytes, suffix: str, activate: bool = ..., method: Method = ...) -> Job: ...

    async def submit_flights(self, vehicle_type: str, base: str, load: Callable[[], list[Flight]], activate: bool = ..., method: Method = ...) -> Job: ...

    async def get(self, job_id: str) -> Job | None: ...

    async def list(self, limit: int = ...) -> list[Job]: ...

    async def counts(self) -> dict[str, int]: ...

    def shutdown(self) -> None: ...


class JobManager:
    """Runs fine-tune jobs on ``engine``'s registry, one at a time, their records in ``store``."""

    def __init__(self, engine: ForecastEngine, store: JobStore | None = None, preset: str = "fast", on_change: Callable[[], None] | None = None) -> None:
        self.engine = engine
        self.registry: Registry = engine.registry
        self.store = store if store is not None else JobStore(None)
        self.preset = preset
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="finetune")
        self._on_change = on_change
        self._life = threading.Lock()
        self._busy = False  # a job is running
        self._closed = False  # shut down: the store closes when no job runs any more

    @property
    def warnings(self) -> list[str]:
        return list(self.store.warnings)

    async def submit_file(self, vehicle_type: str, base: str, data: bytes, suffix: str, activate: bool = False, method: Method = Method.CALIBRATED) -> Job:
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

        return self._submit(vehicle_type, base, flights, activate, method)

    async def submit_flights(
        self, vehicle_type: str, base: str, load: Callable[[], list[Flight]], activate: bool = False, method: Method = Method.CALIBRATED
    ) -> Job:
        """A job on flights given by a loader (recorded flights), resampled to the simulator's step."""
        return self._submit(vehicle_type, base, lambda dt_s: pipeline.at_step(load(), dt_s), activate, method)

    def _submit(self, vehicle_type: str, base: str, flights: Flights, activate: bool, method: Method) -> Job:
        job = Job(uuid.uuid4().hex[:12], vehicle_type, base, activate=activate, method=method.value)
        self.store.add(job)  # JobStoreError before anything runs: the route answers with it
        self._pool.submit(self._run, job, flights)
        return replace(job)

    def _set(self, job: Job, **changes: object) -> None:
        for k, v in changes.items():
            setattr(job, k, v)
        try:
            self.store.put(job)
        except JobStoreError as err:  # the job goes on; only its record lags
            log.error("fine-tune job %s: cannot record its state %s: %s", job.id, job.state.value, err)
        if self._on_change is not None:
            self._on_change()

    def _run(self, job: Job, flights: Flights) -> None:
        with self._life:
            if self._closed:
                return
            self._busy = True
        try:
            run_finetune(self.engine, self.preset, job, flights, lambda **changes: self._set(job, **changes))
        finally:
            with self._life:
                self._busy = False
                close = self._closed
            if close:
                self.store.close()

    async def get(self, job_id: str) -> Job | None:
        return self.store.get(job_id)

    async def list(self, limit: int = 100) -> list[Job]:
        return self.store.list(limit)

    async def counts(self) -> dict[str, int]:
        return self.store.counts()

    def shutdown(self) -> None:
        """Cancel the queued jobs (their records stay 'queued': the next process marks them interrupted)
        and close the store, at once or, while a job runs (training cannot be interrupted), when it ends."""
        self._pool.shutdown(wait=False, cancel_futures=True)
        with self._life:
            self._closed = True
            busy = self._busy
        if not busy:
            self.store.close()
