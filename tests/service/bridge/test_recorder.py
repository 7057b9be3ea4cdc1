"""The flight recorder: flights from arm to disarm or a gap, durable commits, kill -9, bad files."""

from __future__ import annotations

import os
import re
import select
import signal
import sqlite3
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from service.bridge.flightdb import APPLICATION_ID, SCHEMA_VERSION, export_flight, list_flights, load_flight
from service.bridge.recorder import FlightRecorder
from sim.flight import CSV_COLUMNS, Flight
from trajcast.errors import RecorderError

REPO = Path(__file__).resolve().parents[3]

DT = 0.03125  # exact in binary: relative t survives the subtraction bit for bit


def _rows(t0: float, n: int, seed: int = 0) -> np.ndarray:
    """(n, 11) samples from ``t0`` every DT s; values with 4 decimals, so the CSV's 9 digits keep them exactly."""
    rng = np.random.default_rng(seed)
    a = np.round(rng.uniform(-50.0, 50.0, size=(n, len(CSV_COLUMNS))), 4)
    a[:, 0] = t0 + DT * np.arange(n)
    return a


def _count(db: Path, sql: str = "SELECT count(*) FROM samples") -> int:
    conn = sqlite3.connect(db)
    try:
        return int(conn.execute(sql).fetchone()[0])
    finally:
        conn.close()


def _wait_for(predicate, timeout_s: float = 10.0) -> float:
    """Seconds until ``predicate()`` is true; fails after ``timeout_s``."""
    t0 = time.monotonic()
    while not predicate():
        if time.monotonic() - t0 > timeout_s:
            pytest.fail(f"condition not met within {timeout_s} s")
        time.sleep(0.01)
    return time.monotonic() - t0


def test_arm_samples_disarm_is_one_flight_that_round_trips_through_the_csv(tmp_path: Path) -> None:
    db = tmp_path / "f.sqlite"
    rows = _rows(1000.0, 200)
    with FlightRecorder(db) as rec:
        rec.append("sys1", "bebop-like", True, rows[:50])
        for r in rows[50:150]:  # one sample per call, the bridge's common case
            rec.append("sys1", "bebop-like", True, r)
        rec.append("sys1", "bebop-like", True, rows[150:])
        rec.append("sys1", "bebop-like", False, _rows(1007.0, 3))  # disarm: ends the flight, not recorded
        rec.flush()
        s = rec.stats
    assert s["rows_appended"] == s["rows_committed"] == 200 and s["flights_started"] == 1 and s["rows_disarmed"] == 3
    [info] = list_flights(db)
    assert (info.vehicle_uid, info.vehicle_type, info.n_samples, info.end_reason) == ("sys1", "bebop-like", 200, "disarm")
    assert info.start_t_s == 1000.0 and info.end_t_s == rows[-1, 0] and info.exportable
    assert info.start_utc.endswith("Z") and info.start_utc[:2] == "20"
    out = tmp_path / "out" / "flight.csv"
    flight = export_flight(db, info.flight_id, out)
    assert out.read_text().splitlines()[0] == ",".join(CSV_COLUMNS)
    back = Flight.from_csv(out)
    table = np.column_stack([back.t_s, back.pos_d_m, back.psi_d_rad, back.pos_m, back.wind_m_s])
    expected = rows.copy()
    expected[:, 0] -= 1000.0
    np.testing.assert_array_equal(table, expected)
    assert flight.meta["vehicle_uid"] == "sys1" and flight.meta["vehicle_type"] == "bebop-like" and flight.t_s[0] == 0.0


def test_a_gap_longer_than_gap_s_splits_the_flight(tmp_path: Path) -> None:
    db = tmp_path / "f.sqlite"
    with FlightRecorder(db, gap_s=2.0) as rec:
        rec.append("v", "quad", True, _rows(10.0, 20))  # 10 .. 10.59
        rec.append("v", "quad", True, _rows(12.0, 20))  # 1.4 s later: same flight
        rec.append("v", "quad", True, _rows(20.0, 10))  # 7.4 s later: a new flight
        batch = np.vstack([_rows(40.0, 5), _rows(50.0, 5)])  # a gap inside one batch too
        rec.append("v", "quad", True, batch)
        for r in np.vstack([_rows(60.0, 3), _rows(62.5, 3)]):  # and between one-sample appends
            rec.append("v", "quad", True, r)
        assert rec.stats["flights_started"] == 6
    infos = list_flights(db)
    assert [i.n_samples for i in infos] == [40, 10, 5, 5, 3, 3]
    assert [i.end_reason for i in infos] == ["gap", "gap", "gap", "gap", "gap", "closed"]
    assert [i.start_t_s for i in infos] == [10.0, 20.0, 40.0, 50.0, 60.0, 62.5]
    assert load_flight(db, infos[1].flight_id).t_s[0] == 0.0


def test_disarmed_samples_are_not_recorded(tmp_path: Path) -> None:
    db = tmp_path / "f.sqlite"
    with FlightRecorder(db) as rec:
        rec.append("v", "quad", False, _rows(0.0, 30))
        rec.append("v", "quad", True, _rows(1.0, 10))
        rec.append("v", "quad", False, _rows(1.5, 30))
        rec.append("v", "quad", False, _rows(3.0, 30))
        rec.append("v", "quad", True, _rows(4.0, 10))  # armed again: a second flight
    infos = list_flights(db)
    assert [(i.n_samples, i.start_t_s, i.end_reason) for i in infos] == [(10, 1.0, "disarm"), (10, 4.0, "closed")]
    assert _count(db) == 20


def test_two_interleaved_vehicles_stay_separate(tmp_path: Path) -> None:
    db = tmp_path / "f.sqlite"
    a, b = _rows(100.0, 60, seed=1), _rows(200.0, 60, seed=2)
    with FlightRecorder(db) as rec:
        for i in range(60):
            rec.append("A", "quad", True, a[i])
            rec.append("B", "bebop-like", True, b[i : i + 1])
    by_uid = {i.vehicle_uid: i for i in list_flights(db)}
    assert set(by_uid) == {"A", "B"} and by_uid["B"].vehicle_type == "bebop-like"
    for uid, rows in (("A", a), ("B", b)):
        f = load_flight(db, by_uid[uid].flight_id)
        np.testing.assert_array_equal(f.pos_m, rows[:, 5:8])
        np.testing.assert_array_equal(f.t_s, rows[:, 0] - rows[0, 0])


def test_non_increasing_t_is_dropped_and_counted(tmp_path: Path) -> None:
    db = tmp_path / "f.sqlite"
    rows = _rows(0.0, 10)
    with FlightRecorder(db) as rec:
        rec.append("v", "quad", True, rows[:5])
        rec.append("v", "quad", True, rows[4])  # duplicate t
        rec.append("v", "quad", True, rows[2])  # from the past
        shuffled = rows[[5, 6, 6, 3, 7, 9, 8]]  # keeps 5, 6, 7, 9; drops 6 (again), 3, 8
        rec.append("v", "quad", True, shuffled)
        bad = rows[9].copy() + np.eye(11)[0]
        bad[6] = np.nan  # non-finite: dropped
        rec.append("v", "quad", True, bad)
        s = rec.stats
    assert s["rows_dropped_non_increasing"] == 5 and s["rows_dropped_non_finite"] == 1 and s["rows_appended"] == 9
    [info] = list_flights(db)
    assert info.n_samples == 9 and info.n_dropped == 6
    f = export_flight(db, info.flight_id, tmp_path / "f.csv")
    np.testing.assert_array_equal(f.t_s, rows[[0, 1, 2, 3, 4, 5, 6, 7, 9], 0])
    assert np.all(np.diff(Flight.from_csv(tmp_path / "f.csv").t_s) > 0)


def test_default_commit_interval_is_under_a_second(tmp_path: Path) -> None:
    """The bridge records with the default interval: commits at least every second."""
    with FlightRecorder(tmp_path / "f.sqlite") as rec:
        assert 0 < rec.commit_interval_s <= 1.0


def test_commits_without_flush_within_the_commit_interval(tmp_path: Path) -> None:
    db = tmp_path / "f.sqlite"
    with FlightRecorder(db, commit_interval_s=0.2) as rec:
        rec.append("v", "quad", True, _rows(0.0, 100))
        _wait_for(lambda: db.exists() and _count(db) == 100, timeout_s=10.0)  # seen by a second connection, no flush
        assert _count(db, "SELECT n_samples FROM flights") == 100  # the flight row is updated in the same commit
        assert rec.stats["commits"] >= 1 and rec.stats["last_commit_s"] is not None
        rec.append("v", "quad", True, _rows(100 * DT, 50))
        _wait_for(lambda: _count(db) == 150, timeout_s=10.0)
        assert list_flights(db)[0].end_reason is None  # still being recorded
        conn = sqlite3.connect(db)
        assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        assert conn.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
        assert conn.execute("PRAGMA application_id").fetchone()[0] == APPLICATION_ID
        conn.close()


def test_append_does_not_wait_for_a_blocked_disk(tmp_path: Path) -> None:
    db = tmp_path / "f.sqlite"
    with FlightRecorder(db, commit_interval_s=0.05) as rec:
        rec.append("v", "quad", True, _rows(0.0, 10))
        rec.flush()
        blocker = sqlite3.connect(db, isolation_level=None)
        blocker.execute("BEGIN IMMEDIATE")  # holds the write lock: the writer thread waits in SQLite's busy handler
        try:
            # not a timing test: the appends must all complete while the lock is still held (if an
            # append waited for the disk it would wait for the ROLLBACK below, which comes later)
            feeder = threading.Thread(target=lambda: [rec.append("v", "quad", True, r) for r in _rows(10 * DT, 3000)])
            feeder.start()
            feeder.join(timeout=30.0)
            assert not feeder.is_alive(), "append blocked while the database was locked"
            time.sleep(0.3)  # several commit intervals, still locked
            assert rec.stats["pending_rows"] == 3000 and rec.stats["rows_committed"] == 10
        finally:
            blocker.execute("ROLLBACK")
            blocker.close()
        rec.flush(timeout_s=20.0)
        assert rec.stats["rows_committed"] == 3010
    assert _count(db) == 3010


def test_concurrent_appends_from_threads(tmp_path: Path) -> None:
    db = tmp_path / "f.sqlite"
    with FlightRecorder(db, commit_interval_s=0.05) as rec:

        def feed(k: int) -> None:
            for i in range(20):
                for r in _rows(i * 50 * DT, 50, seed=k):
                    rec.append(f"v{k}", "quad", True, r)

        threads = [threading.Thread(target=feed, args=(k,)) for k in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        rec.flush()
        assert rec.stats["rows_committed"] == 4000
    assert sorted(i.n_samples for i in list_flights(db)) == [1000] * 4


def test_close_is_idempotent_and_append_after_close_raises(tmp_path: Path) -> None:
    rec = FlightRecorder(tmp_path / "f.sqlite")
    rec.append("v", "quad", True, _rows(0.0, 3))
    rec.close()
    rec.close()
    with pytest.raises(RecorderError, match="closed"):
        rec.append("v", "quad", True, _rows(1.0, 3))
    with FlightRecorder(tmp_path / "g.sqlite") as rec2, pytest.raises(RecorderError, match="shape"):
        rec2.append("v", "quad", True, np.zeros((3, 7)))


def test_reopening_continues_ids_and_one_recorder_at_a_time(tmp_path: Path) -> None:
    db = tmp_path / "f.sqlite"
    with FlightRecorder(db) as rec:
        rec.append("v", "quad", True, _rows(0.0, 5))
        with pytest.raises(RecorderError, match="already being recorded"):
            FlightRecorder(db)
    with FlightRecorder(db) as rec:
        rec.append("v", "quad", True, _rows(0.0, 5))
    assert [i.flight_id for i in list_flights(db)] == [1, 2]


def test_one_sample_flights_are_not_exportable(tmp_path: Path) -> None:
    db = tmp_path / "f.sqlite"
    with FlightRecorder(db) as rec:
        rec.append("v", "quad", True, _rows(0.0, 1))
    [info] = list_flights(db)
    assert info.n_samples == 1 and not info.exportable
    with pytest.raises(RecorderError, match="at least 2"):
        export_flight(db, info.flight_id, tmp_path / "x.csv")
    assert not (tmp_path / "x.csv").exists()
    with pytest.raises(RecorderError, match="no flight 99"):
        load_flight(db, 99)


def test_bad_files_give_recorder_errors(tmp_path: Path) -> None:
    garbage = tmp_path / "garbage.sqlite"
    garbage.write_bytes(os.urandom(8192))
    other = tmp_path / "other.sqlite"
    conn = sqlite3.connect(other)
    conn.execute("CREATE TABLE t (x)")
    conn.commit()
    conn.close()
    for path, needle in ((garbage, "not a readable SQLite database"), (other, "not a trajcast flight database")):
        with pytest.raises(RecorderError, match="not a") as err:
            list_flights(path)
        assert str(path) in str(err.value) and needle in str(err.value)
        with pytest.raises(RecorderError, match="not a"):
            FlightRecorder(path)
    assert garbage.stat().st_size == 8192  # left untouched
    with pytest.raises(RecorderError, match="not found"):
        list_flights(tmp_path / "missing.sqlite")
    # a trajcast database whose pages after the header are destroyed
    db = tmp_path / "f.sqlite"
    with FlightRecorder(db) as rec:
        rec.append("v", "quad", True, _rows(0.0, 3000))
    conn = sqlite3.connect(db)
    conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    conn.close()
    data = bytearray(db.read_bytes())
    data[4096:] = os.urandom(len(data) - 4096)
    db.write_bytes(bytes(data))
    with pytest.raises(RecorderError, match=re.escape(str(db))):
        list_flights(db)


# --- kill -9 ----------------------------------------------------------------------------------------

_CHILD = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from service.bridge.recorder import FlightRecorder

    def report(stats):
        print(stats["rows_committed"], flush=True)

    rec = FlightRecorder(sys.argv[1], commit_interval_s=0.05, max_pending_rows=500_000, on_commit=report)
    rng = np.random.default_rng(0)
    t = 0.0
    while True:
        for v in range(50):  # about 50 000 rows/s
            rows = rng.normal(size=(10, 11))
            rows[:, 0] = t + np.arange(10) * 0.001
            rec.append(f"veh{v}", "quad", True, rows)
        t += 0.01
        time.sleep(0.01)
    """
)


def test_kill_9_keeps_everything_committed(tmp_path: Path) -> None:
    db = tmp_path / "f.sqlite"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen([sys.executable, "-c", _CHILD, str(db)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, cwd=tmp_path)
    reported: list[int] = []
    buf = b""
    try:
        deadline = time.monotonic() + 60.0
        while len(reported) < 10 or reported[-1] < 50_000:  # about a second: WAL checkpoints too
            assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""
            assert time.monotonic() < deadline, f"child reported only {reported}"
            ready, _, _ = select.select([proc.stdout], [], [], 0.5)
            if ready:
                buf += os.read(proc.stdout.fileno(), 65536)
                *lines, buf = buf.split(b"\n")
                reported += [int(x) for x in lines if x.strip()]
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        if proc.poll() is None:
            proc.kill()
        rest, err = proc.communicate(timeout=30)
    assert proc.returncode == -signal.SIGKILL, err.decode()
    reported += [int(x) for x in (buf + rest).split(b"\n") if x.strip()]  # what it printed before it died
    last = reported[-1]
    assert last > 0 and reported == sorted(reported)

    conn = sqlite3.connect(db)
    assert conn.execute("PRAGMA integrity_check").fetchall() == [("ok",)]
    n_rows = conn.execute("SELECT count(*) FROM samples").fetchone()[0]
    assert conn.execute("SELECT sum(n_samples) FROM flights").fetchone()[0] == n_rows  # flights agree with samples
    conn.close()
    assert n_rows >= last, f"{n_rows} rows in the database, the child reported {last} committed"

    infos = list_flights(db)
    assert len(infos) == 50 and all(i.end_reason is None for i in infos)  # killed mid-flight
    best = max(infos, key=lambda i: i.n_samples)
    flight = export_flight(db, best.flight_id, tmp_path / "f.csv")
    assert Flight.from_csv(tmp_path / "f.csv").n_samples == flight.n_samples == best.n_samples
    with FlightRecorder(db):  # the next recorder opens it and closes the flights the killed one left open
        pass
    assert {i.end_reason for i in list_flights(db)} == {"interrupted"}
