"""The flight database: its schema, opening it safely, and reading recorded flights.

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
always agree with the ``samples`` table. ``end_reason`` is NULL while a flight is being recorded.
The writer is :class:`service.bridge.recorder.FlightRecorder`.
"""

from __future__ import annotations

import logging
import os
import sqlite3
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sim.flight import CSV_TIME_FORMAT, Flight
from trajcast.errors import FlightDatabaseError, RecorderError

log = logging.getLogger(__name__)

APPLICATION_ID = 0x544A4346  # "TJCF": marks a trajcast flight database
SCHEMA_VERSION = 1
FLIGHTS_DB_ENV = "TRAJCAST_FLIGHTS_DB"
DEFAULT_DB_NAME = "trajcast-flights.sqlite"
SAMPLE_COLUMNS = ("t_s", "x_d_m", "y_d_m", "z_d_m", "psi_d_rad", "x_m", "y_m", "z_m", "w_x_m_s", "w_y_m_s", "w_z_m_s")
SCHEMA = (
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


_FLIGHT_FIELDS = "flight_id, vehicle_uid, vehicle_type, start_t_s, end_t_s, n_samples, n_dropped, start_utc, end_utc, end_reason"


def default_db_path() -> Path:
    """``$TRAJCAST_FLIGHTS_DB``, else ``trajcast-flights.sqlite`` in the current directory."""
    return Path(os.environ.get(FLIGHTS_DB_ENV) or DEFAULT_DB_NAME)


def connect(path: Path, *, create: bool) -> sqlite3.Connection:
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


def list_flights(path: Path | str) -> list[FlightInfo]:
    """Every flight in the database, by flight_id. :class:`RecorderError` for a missing or invalid file."""
    path = Path(path)
    conn = connect(path, create=False)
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
    conn = connect(path, create=False)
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

    The CSV writes ``t`` as CSV_TIME_FORMAT (microseconds); samples whose ``t`` would print equal to
    the previous one's (sub-microsecond spacing) are left out, so the file always has strictly
    increasing ``t``."""
    flight = load_flight(path, flight_id)
    printed = np.array([float(CSV_TIME_FORMAT % v) for v in flight.t_s.tolist()])
    keep = np.ones(printed.size, dtype=bool)
    keep[1:] = printed[1:] > np.maximum.accumulate(printed)[:-1]
    if not keep.all():
        n = int(np.count_nonzero(~keep))
        log.warning("flight %d: %d sample(s) closer than the CSV's microsecond times left out", flight_id, n)
        flight = Flight(flight.t_s[keep], flight.pos_d_m[keep], flight.psi_d_rad[keep], flight.pos_m[keep], flight.wind_m_s[keep], flight.meta)
    out = Path(out_csv)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        flight.to_csv(out)
    except OSError as err:
        raise RecorderError(f"cannot write {out}: {err}") from err
    return flight
