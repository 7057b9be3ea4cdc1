"""Durable flight recording: every armed vehicle's samples go into an embedded SQLite database.

The MAVLink bridge hands :meth:`FlightRecorder.append` rows of the standard flight CSV's columns
(:data:`sim.flight.CSV_COLUMNS`: ``t, x_d, y_d, z_d, psi_d, x, y, z, w_x, w_y, w_z``; ``t`` is the
service clock in seconds, positions local ENU metres). ``append`` only copies the rows into an
in-memory buffer (it never touches the disk); a background thread writes the buffer with
``executemany`` and commits at least every ``commit_interval_s``.

A *flight* runs from a vehicle's first armed sample to its disarm, or until the next sample comes
more than ``gap_s`` after the last one (then a new flight starts). Disarmed samples are not
recorded. Within a flight a sample whose ``t`` is not greater than the last recorded one
(duplicate, out of order) or that has a non-finite value is dropped and counted, so a recorded
flight always satisfies the CSV's strictly increasing ``t``.

:func:`list_flights`, :func:`load_flight` and :func:`export_flight` read a database, also while a
recorder writes it (WAL readers see the last commit). ``trajcast flights list|export`` wrap them.

Schema (``PRAGMA application_id`` = :data:`APPLICATION_ID`, ``PRAGMA user_version`` =
:data:`SCHEMA_VERSION`)::

    flights(flight_id INTEGER PRIMARY KEY AUTOINCREMENT, vehicle_uid TEXT, vehicle_type TEXT,
            start_t_s REAL, end_t_s REAL, n_samples INTEGER, n_dropped INTEGER,
            start_utc TEXT, end_utc TEXT NULL, end_reason TEXT NULL)
    samples(flight_id INTEGER, t_s REAL, x_d_m, y_d_m, z_d_m, psi_d_rad, x_m, y_m, z_m,
            w_x_m_s, w_y_m_s, w_z_m_s REAL)    -- index samples_by_flight (flight_id, t_s)

``t_s`` is stored on the service clock; :func:`load_flight` makes it relative to the flight start.
``flights.n_samples`` and ``end_t_s`` are updated in the same transaction as the samples, so they
always agree with the ``samples`` table. ``end_reason`` is NULL while a flight is being recorded;
a recorder that opens a database marks flights left open by a killed recorder ``interrupted``.
One recorder writes a database at a time: it holds an exclusive ``flock`` on ``<db>.lock``.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import sqlite3
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sim.flight import CSV_COLUMNS, Flight
from trajcast.errors import FlightDatabaseError, RecorderError

try:  # POSIX; without it (Windows) the single-writer lock is skipped
    import fcntl
except ImportError:  # pragma: no cover
    fcntl = None  # type: ignore[assignment]

log = logging.getLogger(__name__)

APPLICATION_ID = 0x544A4346  # "TJCF": marks a trajcast flight database
SCHEMA_VERSION = 1
FLIGHTS_DB_ENV = "TRAJCAST_FLIGHTS_DB"
DEFAULT_DB_NAME = "trajcast-flights.sqlite"
N_COLUMNS = len(CSV_COLUMNS)  # 11
SAMPLE_COLUMNS = ("t_s", "x_d_m", "y_d_m", "z_d_m", "psi_d_rad", "x_m", "y_m", "z_m", "w_x_m_s", "w_y_m_s", "w_z_m_s")
END_REASONS = ("disarm", "gap", "ended", "closed", "interrupted")

_SCHEMA = (
    """CREATE TABLE IF NOT EXISTS flights (
        flight_id INTEGER PRIMARY KEY AUTOINCREMENT,
        vehicle_uid TEXT NOT NULL,
        vehicle_type TEXT NOT NULL,
        start_t_s REAL NOT NULL,
        end_t_s REAL NOT NULL,
        n_samples INTEGER NOT NULL DEFAULT 0,
        n_dropped INTEGER NOT NULL DEFAULT 0,
        start_utc TEXT NOT NULL,
        end_utc TEXT,
        end_reason TEXT)""",
    "CREATE INDEX IF NOT EXISTS flights_by_vehicle ON flights (vehicle_uid, flight_id)",
    f"""CREATE TABLE IF NOT EXISTS samples (
        flight_id INTEGER NOT NULL REFERENCES flights (flight_id),
        {", ".join(f"{c} REAL NOT NULL" for c in SAMPLE_COLUMNS)})""",
    "CREATE INDEX IF NOT EXISTS samples_by_flight ON samples (flight_id, t_s)",
    f"PRAGMA application_id = {APPLICATION_ID}",
    f"PRAGMA user_version = {SCHEMA_VERSION}",
)
_INSERT_SAMPLES = f"INSERT INTO samples (flight_id, {', '.join(SAMPLE_COLUMNS)}) VALUES ({', '.join('?' * (N_COLUMNS + 1))})"
_INSERT_FLIGHT = "INSERT INTO flights (vehicle_uid, vehicle_type, start_t_s, end_t_s, start_utc) VALUES (?, ?, ?, ?, ?)"
_UPDATE_FLIGHT = "UPDATE flights SET n_samples = n_samples + ?, end_t_s = ?, n_dropped = n_dropped + ? WHERE flight_id = ?"
_END_FLIGHT = "UPDATE flights SET end_reason = ?, end_utc = ?, n_dropped = n_dropped + ? WHERE flight_id = ?"

# buffer events, in append order: (_START, key, vehicle_uid, vehicle_type, start_t_s, start_utc),
# (_ROWS, key, rows (M, 11) or one row as a list, n_dropped), (_END, key, reason, end_utc, n_dropped)
_START, _ROWS, _END = 0, 1, 2
_ERROR_LOG_EVERY_S = 30.0


def default_db_path() -> Path:
    """``$TRAJCAST_FLIGHTS_DB``, else ``trajcast-flights.sqlite`` in the current directory."""
    return Path(os.environ.get(FLIGHTS_DB_ENV) or DEFAULT_DB_NAME)


def _utc_now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


# --- opening a database ---------------------------------------------------------------------------


def _connect(path: Path, *, create: bool) -> sqlite3.Connection:
    """A connection to a trajcast flight database (``create``: a missing or empty file gets the schema).

    Raises :class:`RecorderError` naming ``path`` when the file is missing (and not ``create``), is
    not an SQLite database, is another application's database, or has a newer schema."""
    if path.is_dir():
        raise FlightDatabaseError(f"flight database {path} is a directory")
    if not create and not path.is_file():
        raise FlightDatabaseError(f"flight database not found: {path}")
    # mode=rw for readers: never create a file; the recorder may (mode=rwc).
    uri = f"{path.resolve().as_uri()}?mode={'rwc' if create else 'rw'}"
    try:
        conn = sqlite3.connect(uri, uri=True, timeout=10.0, isolation_level=None, check_same_thread=False)
    except sqlite3.Error as err:
        raise FlightDatabaseError(f"cannot open flight database {path}: {err}") from err
    try:
        app_id = conn.execute("PRAGMA application_id").fetchone()[0]  # reads the header: garbage fails here
        version = conn.execute("PRAGMA user_version").fetchone()[0]
        if app_id == 0 and version == 0:
            n_objects = conn.execute("SELECT count(*) FROM sqlite_master").fetchone()[0]
            if n_objects or not create:
                what = "another application's SQLite database" if n_objects else "an empty SQLite database"
                raise FlightDatabaseError(f"{path} is not a trajcast flight database ({what})")
        elif app_id != APPLICATION_ID:
            raise FlightDatabaseError(f"{path} is not a trajcast flight database (application_id {app_id:#x})")
        elif version > SCHEMA_VERSION:
            raise FlightDatabaseError(f"{path} has flight database schema {version}, newer than this trajcast's {SCHEMA_VERSION}")
        elif version < 1:
            raise FlightDatabaseError(f"{path} has an unknown flight database schema version {version}")
    except sqlite3.Error as err:
        conn.close()
        raise FlightDatabaseError(f"{path} is not a readable SQLite database: {err}") from err
    except RecorderError:
        conn.close()
        raise
    return conn


def _init_for_writing(conn: sqlite3.Connection, path: Path) -> None:
    try:
        mode = conn.execute("PRAGMA journal_mode = WAL").fetchone()[0]
        if str(mode).lower() != "wal":
            raise RecorderError(f"cannot put flight database {path} in WAL mode (journal_mode stays {mode!r})")
        # synchronous=NORMAL in WAL mode syncs the WAL only at checkpoints, not at each commit. A
        # commit is complete once its frames are written to the WAL file (the OS page cache), so a
        # crash or kill -9 of *this process* loses nothing committed and never corrupts the file;
        # only an OS crash or power loss can roll back the last commits (still never corrupting).
        conn.execute("PRAGMA synchronous = NORMAL")
        conn.execute("PRAGMA cache_size = -32768")  # 32 MiB: the tail pages of ~1000 open flights' index ranges
        conn.execute("BEGIN IMMEDIATE")
        for statement in _SCHEMA:  # not executescript: it would COMMIT first
            conn.execute(statement)
        n = conn.execute("UPDATE flights SET end_reason = 'interrupted' WHERE end_reason IS NULL").rowcount
        conn.execute("COMMIT")
    except sqlite3.Error as err:
        with contextlib.suppress(sqlite3.Error):
            conn.execute("ROLLBACK")
        raise RecorderError(f"cannot initialise flight database {path}: {err}") from err
    if n:
        log.warning("%s: %d flight(s) left open by an earlier recorder marked 'interrupted'", path, n)


def _lock(path: Path) -> int | None:
    """An exclusive flock on ``<db>.lock`` (released by the kernel if the process dies)."""
    if fcntl is None:  # pragma: no cover
        return None
    lock_path = path.with_name(path.name + ".lock")
    try:
        fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as err:
        raise RecorderError(f"cannot create lock file {lock_path}: {err}") from err
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as err:
        os.close(fd)
        raise RecorderError(f"flight database {path} is already being recorded into by another recorder (lock {lock_path})") from err
    return fd


# --- the recorder ---------------------------------------------------------------------------------


@dataclass(slots=True)
class _Vehicle:
    vehicle_type: str
    key: int | None = None  # the open flight's buffer key
    last_t: float = -math.inf  # last recorded t of the open flight
    dropped: int = 0  # dropped samples of the open flight not yet in an event


class FlightRecorder:
    """Records every vehicle's armed flights into the SQLite database at ``path`` (created if missing).

    ``append`` is thread-safe and never blocks on the disk; a daemon thread writes and commits the
    buffer at least every ``commit_interval_s`` seconds. ``gap_s``: a sample more than this after the
    vehicle's previous one starts a new flight. ``max_pending_rows`` bounds the buffer while the disk
    fails or lags (rows beyond it are dropped and counted). ``on_commit`` is called from the writer
    thread after each commit with :attr:`stats` (exceptions it raises are logged).

    Raises :class:`RecorderError` when the file is not a trajcast flight database or another
    recorder already writes it. Use as a context manager, or call :meth:`close`.
    """

    def __init__(
        self,
        path: Path | str,
        *,
        commit_interval_s: float = 0.5,
        gap_s: float = 10.0,
        max_pending_rows: int = 2_000_000,
        on_commit: Callable[[dict[str, Any]], None] | None = None,
    ) -> None:
        if not (commit_interval_s > 0 and math.isfinite(commit_interval_s)):
            raise RecorderError(f"commit_interval_s must be a positive number of seconds, got {commit_interval_s}")
        if not (gap_s > 0 and math.isfinite(gap_s)):
            raise RecorderError(f"gap_s must be a positive number of seconds, got {gap_s}")
        if max_pending_rows < 1:
            raise RecorderError(f"max_pending_rows must be >= 1, got {max_pending_rows}")
        self.path = Path(path)
        self.commit_interval_s = float(commit_interval_s)
        self.gap_s = float(gap_s)
        self.max_pending_rows = int(max_pending_rows)
        self._on_commit = on_commit
        conn = _connect(self.path, create=True)
        try:
            self._lock_fd = _lock(self.path)
        except RecorderError:
            conn.close()
            raise
        try:
            _init_for_writing(conn, self.path)
        except RecorderError:
            conn.close()
            self._unlock()
            raise
        self._conn = conn  # used by the writer thread only from here on

        self._cond = threading.Condition(threading.Lock())
        self._vehicles: dict[str, _Vehicle] = {}
        self._pending: list[tuple[Any, ...]] = []
        self._pending_rows = 0
        self._seq = 0  # events appended
        self._committed_seq = 0  # events committed (all events up to it)
        self._next_key = 0
        self._flight_ids: dict[int, int] = {}  # buffer key -> flight_id, writer thread only
        self._flush_requested = False
        self._stopping = False
        self._closed = False
        self._last_error: str | None = None
        self._backlog_warned = False
        self._stats: dict[str, Any] = {
            "rows_appended": 0,  # accepted for recording (armed, finite, increasing t)
            "rows_committed": 0,
            "commits": 0,
            "flights_started": 0,
            "last_commit_s": None,  # wall-clock time (Unix seconds) of the last commit
            "last_commit_duration_s": None,  # how long the last write + commit took
            "rows_disarmed": 0,  # not recorded: the vehicle was disarmed
            "rows_dropped_non_increasing": 0,
            "rows_dropped_non_finite": 0,
            "rows_dropped_backlog": 0,  # the buffer was full (the disk failed or lagged)
            "write_errors": 0,
        }
        self._thread = threading.Thread(target=self._run, name=f"flight-recorder:{self.path.name}", daemon=True)
        self._thread.start()
        log.info("recording flights into %s (commit every %.3g s, gap %.3g s)", self.path, self.commit_interval_s, self.gap_s)

    # --- ingest -----------------------------------------------------------------------------------

    def append(self, vehicle_uid: str, vehicle_type: str, armed: bool, rows: NDArray[np.float64]) -> None:
        """Buffer samples of one vehicle: ``rows`` (N, 11) or (11,), columns :data:`sim.flight.CSV_COLUMNS`.

        Only armed samples are recorded; ``armed=False`` ends the vehicle's open flight (its rows are
        ignored). A sample more than ``gap_s`` after the previous one starts a new flight. Samples
        with non-increasing ``t`` or a non-finite value are dropped and counted. Copies ``rows``;
        raises :class:`RecorderError` for a wrong shape or after :meth:`close`."""
        if type(rows) is np.ndarray and rows.shape == (N_COLUMNS,):  # the common case: one sample per call
            one: list[float] | None = rows.tolist()  # a copy
            n = 1
        else:
            one = None
            try:
                a = np.array(rows, dtype=np.float64)  # a copy, also for float64 input
            except (TypeError, ValueError) as err:
                raise RecorderError(f"rows for vehicle {vehicle_uid!r} are not numbers: {err}") from err
            if a.ndim == 1:
                a = a.reshape(1, -1)
            if a.ndim != 2 or a.shape[1] != N_COLUMNS:
                raise RecorderError(f"rows for vehicle {vehicle_uid!r} must have shape (N, {N_COLUMNS}) ({','.join(CSV_COLUMNS)}), got {np.shape(rows)}")
            n = a.shape[0]
        with self._cond:
            if self._closed:
                raise RecorderError(f"flight recorder for {self.path} is closed")
            v = self._vehicles.get(vehicle_uid)
            if not armed:
                self._stats["rows_disarmed"] += n
                if v is not None and v.key is not None:
                    self._end(v, "disarm")
                return
            if n == 0:
                return
            if v is None:
                v = self._vehicles[vehicle_uid] = _Vehicle(vehicle_type)
            elif vehicle_type != v.vehicle_type:
                v.vehicle_type = vehicle_type  # the open flight keeps its type; the next one takes the new type
            if one is not None:
                self._append_one(vehicle_uid, v, one)
            elif n == 1:
                self._append_one(vehicle_uid, v, a[0].tolist())
            else:
                self._append_many(vehicle_uid, v, a)

    def _append_one(self, uid: str, v: _Vehicle, row: list[float]) -> None:
        """One sample (a list of 11 floats), without the vectorised bookkeeping."""
        t = row[0]
        if not all(map(math.isfinite, row)):
            self._drop(v, non_finite=1)
            return
        if v.key is not None:
            if t <= v.last_t:
                self._drop(v, non_increasing=1)
                return
            if t - v.last_t > self.gap_s:
                self._end(v, "gap")
        if v.key is None:
            self._start(uid, v, t)
        v.last_t = t
        self._push_rows(v, row, 1)

    def _append_many(self, uid: str, v: _Vehicle, a: NDArray[np.float64]) -> None:
        finite = np.isfinite(a).all(axis=1)
        if not finite.all():
            self._drop(v, non_finite=int(np.count_nonzero(~finite)))
            a = a[finite]
            if a.shape[0] == 0:
                return
        t = a[:, 0]
        prev = v.last_t if v.key is not None else -math.inf
        before = np.empty_like(t)  # the largest t before each sample (this flight's last recorded, then this batch)
        before[0] = prev
        np.maximum(np.maximum.accumulate(t)[:-1], prev, out=before[1:])
        keep = t > before
        n_bad = int(keep.size - np.count_nonzero(keep))
        if n_bad:
            a, t = a[keep], t[keep]
        # a new flight where there is none open, and at each gap > gap_s
        prev_t = np.empty_like(t)
        prev_t[0] = prev
        prev_t[1:] = t[:-1]
        starts = np.flatnonzero(t - prev_t > self.gap_s).tolist()
        if not starts or starts[0] != 0:
            starts.insert(0, 0)
        for i, s in enumerate(starts):
            e = starts[i + 1] if i + 1 < len(starts) else t.size
            if s > 0 or t[0] - prev > self.gap_s:  # a gap, or no open flight (prev is -inf)
                if v.key is not None:
                    self._end(v, "gap")
                self._start(uid, v, float(t[s]))
            if n_bad:
                self._drop(v, non_increasing=n_bad)
                n_bad = 0
            v.last_t = float(t[e - 1])
            self._push_rows(v, a[s:e], e - s)

    def _start(self, uid: str, v: _Vehicle, t: float) -> None:
        self._next_key += 1
        v.key, v.last_t, v.dropped = self._next_key, -math.inf, 0
        self._stats["flights_started"] += 1
        self._pending.append((_START, v.key, uid, v.vehicle_type, t, _utc_now()))
        self._seq += 1

    def _end(self, v: _Vehicle, reason: str) -> None:
        self._pending.append((_END, v.key, reason, _utc_now(), v.dropped))
        self._seq += 1
        v.key, v.last_t, v.dropped = None, -math.inf, 0

    def _drop(self, v: _Vehicle, *, non_finite: int = 0, non_increasing: int = 0) -> None:
        self._stats["rows_dropped_non_finite"] += non_finite
        self._stats["rows_dropped_non_increasing"] += non_increasing
        if v.key is not None:
            v.dropped += non_finite + non_increasing

    def _push_rows(self, v: _Vehicle, rows: NDArray[np.float64] | list[float], m: int) -> None:
        """Buffer ``m`` rows of the open flight: an (m, 11) array, or one row as a list."""
        if self._pending_rows + m > self.max_pending_rows:
            self._stats["rows_dropped_backlog"] += m
            if not self._backlog_warned:
                self._backlog_warned = True
                log.error("%s: %d rows wait for the disk (last error: %s); dropping new rows", self.path, self._pending_rows, self._last_error)
            return
        self._pending.append((_ROWS, v.key, rows, v.dropped))
        v.dropped = 0
        self._seq += 1
        self._pending_rows += m
        self._stats["rows_appended"] += m

    def end_flight(self, vehicle_uid: str) -> None:
        """End the vehicle's open flight, if any (e.g. when the bridge drops the vehicle's link)."""
        with self._cond:
            if self._closed:
                raise RecorderError(f"flight recorder for {self.path} is closed")
            v = self._vehicles.get(vehicle_uid)
            if v is not None and v.key is not None:
                self._end(v, "ended")

    # --- flush, close, stats ----------------------------------------------------------------------

    @property
    def stats(self) -> dict[str, Any]:
        """Counters (a snapshot): rows_appended, rows_committed, commits, flights_started,
        last_commit_s (Unix time of the last commit, None before it), last_commit_duration_s,
        rows_disarmed, rows_dropped_non_increasing, rows_dropped_non_finite, rows_dropped_backlog,
        write_errors, pending_rows, open_flights, last_error (the last write error, kept after the
        writes recover; they are retried every commit interval)."""
        with self._cond:
            s = dict(self._stats)
            s["pending_rows"] = self._pending_rows
            s["open_flights"] = sum(1 for v in self._vehicles.values() if v.key is not None)
            s["last_error"] = self._last_error
        return s

    def flush(self, timeout_s: float = 5.0) -> None:
        """Return once everything appended so far is committed; :class:`RecorderError` after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            target = self._seq
            self._flush_requested = True
            self._cond.notify_all()
            while self._committed_seq < target:
                if not self._thread.is_alive():
                    raise RecorderError(f"flight recorder for {self.path} has stopped; {self._pending_rows} rows not committed")
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise RecorderError(
                        f"flight database {self.path}: {self._pending_rows} rows not committed after {timeout_s:g} s (last error: {self._last_error})"
                    )
                self._cond.wait(remaining)

    def close(self, timeout_s: float = 5.0) -> None:
        """End every open flight (reason ``closed``), commit everything, stop the writer thread and
        close the database. Idempotent. :class:`RecorderError` if rows could not be committed."""
        with self._cond:
            if self._closed:
                return
            self._closed = True
            for v in self._vehicles.values():
                if v.key is not None:
                    self._end(v, "closed")
            self._stopping = True
            self._cond.notify_all()
        self._thread.join(timeout_s)
        lost = self._pending_rows
        if self._thread.is_alive():
            log.error("%s: the writer thread did not stop within %g s", self.path, timeout_s)
            raise RecorderError(f"flight database {self.path}: writer did not finish within {timeout_s:g} s ({lost} rows not committed)")
        self._unlock()
        if lost or self._pending:
            raise RecorderError(f"flight database {self.path}: {lost} rows could not be committed (last error: {self._last_error})")
        log.info("closed %s: %d rows in %d commits", self.path, self._stats["rows_committed"], self._stats["commits"])

    def _unlock(self) -> None:
        fd, self._lock_fd = self._lock_fd, None
        if fd is not None:
            os.close(fd)  # releases the flock

    def __enter__(self) -> FlightRecorder:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self.close()

    # --- the writer thread ------------------------------------------------------------------------

    def _run(self) -> None:
        last_error_log = -math.inf
        failures_while_stopping = 0
        try:
            deadline = time.monotonic() + self.commit_interval_s
            while True:
                with self._cond:
                    while not (self._stopping or self._flush_requested):
                        remaining = deadline - time.monotonic()
                        if remaining <= 0:
                            break
                        self._cond.wait(remaining)
                    self._flush_requested = False
                    stopping = self._stopping
                    events, self._pending = self._pending, []
                    seq = self._seq
                # the next commit is due commit_interval_s after this one started, however long it takes
                deadline = max(time.monotonic(), deadline) + self.commit_interval_s
                ok = True
                if events:
                    try:
                        n_rows = self._write(events)
                    except sqlite3.Error as err:
                        ok = False
                        now = time.monotonic()
                        with self._cond:
                            self._pending[:0] = events  # retried first, in order
                            self._stats["write_errors"] += 1
                            self._last_error = f"{type(err).__name__}: {err}"
                        if now - last_error_log > _ERROR_LOG_EVERY_S:
                            last_error_log = now
                            log.error("%s: write failed, retrying (%s)", self.path, err)
                    else:
                        with self._cond:
                            self._pending_rows -= n_rows
                            self._committed_seq = seq
                            self._stats["rows_committed"] += n_rows
                            self._stats["commits"] += 1
                            self._backlog_warned = False
                            self._cond.notify_all()
                        self._notify()
                else:
                    with self._cond:
                        self._committed_seq = seq
                        self._cond.notify_all()
                if stopping:
                    failures_while_stopping += not ok
                    if ok or failures_while_stopping >= 3:
                        if not ok:
                            log.error("%s: giving up, %d rows not committed", self.path, self._pending_rows)
                        return
        finally:
            with contextlib.suppress(sqlite3.Error):
                self._conn.close()
            with self._cond:
                self._cond.notify_all()

    def _write(self, events: list[tuple[Any, ...]]) -> int:
        """Write ``events`` in one transaction; returns the number of sample rows written."""
        t0 = time.perf_counter()
        conn = self._conn
        ids = self._flight_ids
        new_ids: dict[int, int] = {}
        singles: list[tuple[float, ...]] = []  # (flight_id, 11 values) of one-row events
        chunks: list[NDArray[np.float64]] = []
        chunk_fids: list[int] = []
        chunk_lens: list[int] = []
        updates: dict[int, list[float]] = {}  # flight_id -> [rows, last t, dropped]
        ends: list[tuple[str, str, int, int]] = []
        ended_keys: list[int] = []
        conn.execute("BEGIN IMMEDIATE")
        try:
            for ev in events:
                kind, key = ev[0], ev[1]
                if kind == _START:
                    _, _, uid, vtype, t0_s, utc = ev
                    new_ids[key] = conn.execute(_INSERT_FLIGHT, (uid, vtype, t0_s, t0_s, utc)).lastrowid
                    continue
                fid = new_ids[key] if key in new_ids else ids[key]
                if kind == _ROWS:
                    rows, dropped = ev[2], ev[3]
                    u = updates.get(fid)
                    if u is None:
                        u = updates[fid] = [0, 0.0, 0]
                    u[2] += dropped
                    if type(rows) is list:
                        singles.append((fid, *rows))
                        u[0] += 1
                        u[1] = rows[0]
                    else:
                        chunks.append(rows)
                        chunk_fids.append(fid)
                        chunk_lens.append(rows.shape[0])
                        u[0] += rows.shape[0]
                        u[1] = float(rows[-1, 0])
                else:
                    ends.append((ev[2], ev[3], ev[4], fid))
                    ended_keys.append(key)
            n_rows = len(singles)
            if singles:
                conn.executemany(_INSERT_SAMPLES, singles)
            if chunks:
                table = np.concatenate(chunks) if len(chunks) > 1 else chunks[0]
                fids = np.repeat(np.asarray(chunk_fids, dtype=np.int64), chunk_lens).tolist()
                conn.executemany(_INSERT_SAMPLES, zip(fids, *table.T.tolist(), strict=True))
                n_rows += table.shape[0]
            if updates:
                conn.executemany(_UPDATE_FLIGHT, [(int(n), t, int(d), fid) for fid, (n, t, d) in updates.items() if n])
                dropped_only = [(int(d), fid) for fid, (n, _t, d) in updates.items() if not n and d]
                if dropped_only:
                    conn.executemany("UPDATE flights SET n_dropped = n_dropped + ? WHERE flight_id = ?", dropped_only)
            if ends:
                conn.executemany(_END_FLIGHT, ends)
            conn.execute("COMMIT")
        except BaseException:
            with contextlib.suppress(sqlite3.Error):
                conn.execute("ROLLBACK")
            raise
        ids.update(new_ids)
        for key in ended_keys:
            ids.pop(key, None)
        with self._cond:
            self._stats["last_commit_s"] = time.time()
            self._stats["last_commit_duration_s"] = time.perf_counter() - t0
        return n_rows

    def _notify(self) -> None:
        if self._on_commit is None:
            return
        try:
            self._on_commit(self.stats)
        except Exception:
            log.exception("on_commit callback failed")


# --- reading a database ---------------------------------------------------------------------------


@dataclass(frozen=True)
class FlightInfo:
    """One recorded flight. Times ``*_t_s`` are on the recording service's clock."""

    flight_id: int
    vehicle_uid: str
    vehicle_type: str
    start_t_s: float
    end_t_s: float  # t of the last committed sample
    n_samples: int
    n_dropped: int  # samples dropped (non-increasing t, non-finite values)
    start_utc: str  # wall clock of the first sample, ISO 8601 UTC
    end_utc: str | None
    end_reason: str | None  # one of END_REASONS; None while being recorded

    @property
    def duration_s(self) -> float:
        return self.end_t_s - self.start_t_s

    @property
    def exportable(self) -> bool:
        """A standard flight CSV needs at least 2 samples."""
        return self.n_samples >= 2

    def to_json(self) -> dict[str, Any]:
        return {**asdict(self), "duration_s": self.duration_s, "exportable": self.exportable}


_FLIGHT_FIELDS = "flight_id, vehicle_uid, vehicle_type, start_t_s, end_t_s, n_samples, n_dropped, start_utc, end_utc, end_reason"


def list_flights(path: Path | str) -> list[FlightInfo]:
    """Every flight in the database, by flight_id. :class:`RecorderError` for a missing or invalid file."""
    path = Path(path)
    conn = _connect(path, create=False)
    try:
        rows = conn.execute(f"SELECT {_FLIGHT_FIELDS} FROM flights ORDER BY flight_id").fetchall()
    except sqlite3.Error as err:
        raise FlightDatabaseError(f"cannot read flight database {path}: {err}") from err
    finally:
        conn.close()
    return [FlightInfo(*r) for r in rows]


def load_flight(path: Path | str, flight_id: int) -> Flight:
    """A recorded flight as a :class:`~sim.flight.Flight` with ``t`` relative to its first sample.

    ``meta``: source, flight_id, vehicle_uid, vehicle_type, start_t_s (service clock), start_utc,
    end_reason, n_dropped. :class:`RecorderError` for an unknown flight or one with < 2 samples."""
    path = Path(path)
    conn = _connect(path, create=False)
    try:
        conn.execute("BEGIN")  # one snapshot for the flight row and its samples
        row = conn.execute(f"SELECT {_FLIGHT_FIELDS} FROM flights WHERE flight_id = ?", (int(flight_id),)).fetchone()
        if row is None:
            raise RecorderError(f"no flight {flight_id} in {path}")
        info = FlightInfo(*row)
        data = conn.execute(f"SELECT {', '.join(SAMPLE_COLUMNS)} FROM samples WHERE flight_id = ? ORDER BY t_s", (info.flight_id,)).fetchall()
        conn.execute("COMMIT")
    except sqlite3.Error as err:
        raise RecorderError(f"cannot read flight {flight_id} from {path}: {err}") from err
    finally:
        conn.close()
    if len(data) < 2:
        raise RecorderError(f"flight {flight_id} in {path} has {len(data)} sample(s); a flight needs at least 2")
    a = np.asarray(data, dtype=np.float64)
    t = a[:, 0] - a[0, 0]
    if np.any(np.diff(t) <= 0):  # never written so; a database edited by hand
        raise RecorderError(f"flight {flight_id} in {path}: t does not increase strictly")
    meta = {
        "source": f"{path}#flight={info.flight_id}",
        "flight_id": info.flight_id,
        "vehicle_uid": info.vehicle_uid,
        "vehicle_type": info.vehicle_type,
        "start_t_s": float(a[0, 0]),
        "start_utc": info.start_utc,
        "end_reason": info.end_reason,
        "n_dropped": info.n_dropped,
    }
    return Flight(t, a[:, 1:4].copy(), a[:, 4].copy(), a[:, 5:8].copy(), a[:, 8:11].copy(), meta)


def export_flight(path: Path | str, flight_id: int, out_csv: Path | str) -> Flight:
    """Write a recorded flight as the standard flight CSV (``Flight.to_csv``) and return it.

    The CSV keeps 9 significant digits; samples whose ``t`` would print equal to the previous one's
    (sub-microsecond spacing) are left out, so the file always has strictly increasing ``t``."""
    flight = load_flight(path, flight_id)
    printed = np.array([float(f"{v:.9g}") for v in flight.t_s.tolist()])
    keep = np.ones(printed.size, dtype=bool)
    keep[1:] = printed[1:] > np.maximum.accumulate(printed)[:-1]
    if not keep.all():
        n = int(np.count_nonzero(~keep))
        log.warning("flight %d: %d sample(s) closer than the CSV's 9 significant digits left out", flight_id, n)
        flight = Flight(flight.t_s[keep], flight.pos_d_m[keep], flight.psi_d_rad[keep], flight.pos_m[keep], flight.wind_m_s[keep], flight.meta)
    out = Path(out_csv)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        flight.to_csv(out)
    except OSError as err:
        raise RecorderError(f"cannot write {out}: {err}") from err
    return flight
