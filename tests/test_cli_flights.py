"""``trajcast flights list|export`` as a user runs them: real subprocesses on a recorded database.

The database is recorded by a separate interpreter (as the bridge would), so this module does not
import ``service`` itself.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from sim.flight import CSV_COLUMNS, Flight

REPO = Path(__file__).resolve().parents[1]
Run = subprocess.CompletedProcess[str]

_RECORD = textwrap.dedent(
    """
    import sys
    import numpy as np
    from service.bridge.recorder import FlightRecorder

    db, expected = sys.argv[1], sys.argv[2]
    rng = np.random.default_rng(3)
    rows = np.round(rng.uniform(-20.0, 20.0, size=(120, 11)), 4)
    rows[:, 0] = 500.0 + 0.0625 * np.arange(120)
    np.save(expected, rows)
    with FlightRecorder(db) as rec:
        rec.append("sys1", "bebop-like", True, rows)           # flight 1: 120 samples
        rec.append("sys1", "bebop-like", False, rows[:1])      # disarm
        rec.append("sys2", "paper-quadrotor", True, rows[0])   # flight 2: one sample
        rec.append("sys3", "paper-quadrotor", True, rows[:10]) # flight 3: 10 samples, open at close
    """
)


def _ok(proc: Run) -> Run:
    assert proc.returncode == 0, f"exit {proc.returncode}\nstdout: {proc.stdout}\nstderr: {proc.stderr}"
    assert "Traceback" not in proc.stderr
    return proc


def _one_line_error(proc: Run, needle: str) -> None:
    assert proc.returncode == 2, f"exit {proc.returncode}\nstdout: {proc.stdout}\nstderr: {proc.stderr}"
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("trajcast: error: "), lines[0]
    assert needle in lines[0], lines[0]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, np.ndarray]:
    """A database with three flights, and the rows of flight 1 as they were recorded."""
    root = tmp_path_factory.mktemp("cli-flights")
    db, expected = root / "flights.sqlite", root / "expected.npy"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.run([sys.executable, "-c", _RECORD, str(db), str(expected)], capture_output=True, text=True, env=env, timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr
    return db, np.load(expected)


def test_list_table(recorded: tuple[Path, np.ndarray], cli: Callable[..., Run]) -> None:
    db, _ = recorded
    lines = _ok(cli("flights", "list", "--db", str(db))).stdout.splitlines()
    assert lines[0].split()[:3] == ["id", "vehicle", "type"] and len(lines) == 4
    rows = [line.split() for line in lines[1:]]
    assert [r[:3] for r in rows] == [["1", "sys1", "bebop-like"], ["2", "sys2", "paper-quadrotor"], ["3", "sys3", "paper-quadrotor"]]
    assert rows[0][4:9] == ["7.4", "120", "0", "disarm", "yes"]  # duration, samples, dropped, end, exportable
    assert rows[1][5] == "1" and rows[1][8] == "no"
    assert rows[2][7] == "closed"


def test_list_json(recorded: tuple[Path, np.ndarray], cli: Callable[..., Run]) -> None:
    db, rows = recorded
    flights = json.loads(_ok(cli("flights", "list", "--db", str(db), "--json")).stdout)
    assert [f["flight_id"] for f in flights] == [1, 2, 3]
    f1 = flights[0]
    assert (f1["vehicle_uid"], f1["vehicle_type"], f1["n_samples"], f1["end_reason"], f1["exportable"]) == ("sys1", "bebop-like", 120, "disarm", True)
    assert f1["start_t_s"] == rows[0, 0] and f1["end_t_s"] == rows[-1, 0] and f1["duration_s"] == rows[-1, 0] - rows[0, 0]
    assert f1["start_utc"].endswith("Z")
    assert flights[1]["exportable"] is False


def test_export_writes_the_standard_flight_csv(recorded: tuple[Path, np.ndarray], cli: Callable[..., Run], tmp_path: Path) -> None:
    db, rows = recorded
    out = tmp_path / "sub" / "flight1.csv"
    proc = _ok(cli("flights", "export", "1", "--out", str(out), "--db", str(db)))
    assert "wrote flight 1 (sys1, bebop-like, 120 samples" in proc.stdout
    assert out.read_text().splitlines()[0] == ",".join(CSV_COLUMNS)
    f = Flight.from_csv(out)
    expected = rows.copy()
    expected[:, 0] -= rows[0, 0]
    np.testing.assert_array_equal(np.column_stack([f.t_s, f.pos_d_m, f.psi_d_rad, f.pos_m, f.wind_m_s]), expected)


def test_default_db_is_in_the_current_directory_or_the_env_variable(
    recorded: tuple[Path, np.ndarray], cli: Callable[..., Run], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    db, _ = recorded
    monkeypatch.delenv("TRAJCAST_FLIGHTS_DB", raising=False)
    here = tmp_path / "here"
    here.mkdir()
    _one_line_error(cli("flights", "list", cwd=here), "trajcast-flights.sqlite")
    shutil.copy(db, here / "trajcast-flights.sqlite")
    assert "sys1" in _ok(cli("flights", "list", cwd=here)).stdout
    monkeypatch.setenv("TRAJCAST_FLIGHTS_DB", str(tmp_path / "elsewhere.sqlite"))
    _one_line_error(cli("flights", "list", cwd=here), "elsewhere.sqlite")


@pytest.mark.parametrize(
    ("case", "needle"),
    [
        ("unknown id", "no flight 99"),
        ("one sample", "at least 2"),
        ("missing db", "not found"),
        ("not a database", "not a readable SQLite database"),
        ("bad id", "expected a flight id"),
    ],
)
def test_bad_input_gives_one_line_and_exit_2(case: str, needle: str, recorded: tuple[Path, np.ndarray], cli: Callable[..., Run], tmp_path: Path) -> None:
    db, _ = recorded
    out = tmp_path / "x.csv"
    flight_id = {"unknown id": "99", "one sample": "2", "bad id": "one"}.get(case, "1")
    if case == "missing db":
        db = tmp_path / "missing.sqlite"
    elif case == "not a database":
        db = tmp_path / "junk.sqlite"
        db.write_bytes(b"this is not sqlite\n" * 500)
    _one_line_error(cli("flights", "export", flight_id, "--out", str(out), "--db", str(db)), needle)
    assert not out.exists()
    if case in ("missing db", "not a database"):
        _one_line_error(cli("flights", "list", "--db", str(db)), needle)
