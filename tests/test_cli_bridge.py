"""``trajcast bridge`` and ``trajcast bench ingest`` as a user runs them: real subprocesses, real UDP on
127.0.0.1 from ``trajcast fleet`` processes, a real SQLite flight database in tmp_path.

The fleet starts first (it sends to a port nobody listens on yet); once it prints its banner, the
bridge is started on that port, so the bridge hears the vehicles for its whole ``--duration``. Bad
input is refused by processes forked from a warm interpreter (``cli_forked``, tests/conftest.py).
"""

from __future__ import annotations

import contextlib
import json
import re
import signal
import sqlite3
import subprocess
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from sim.flight import CSV_COLUMNS, Flight
from tests.conftest import free_udp_port, start_cli

Run = subprocess.CompletedProcess[str]
START_TIMEOUT_S = 120.0  # an interpreter's start, imports and numba's cached kernels, on a busy 2-core machine
STOP_TIMEOUT_S = 15.0  # the fleet after SIGTERM
BRIDGE_S = 4  # the bridge's --duration in the tests that run it
BENCH_TIMEOUT_S = 600.0  # bench ingest first captures 26 s of fleet traffic (of the largest size asked, 250 at most)
UID = re.compile(r"^(\d+):(\d+)@([\d.]+):(\d+)$")


# --- running processes -------------------------------------------------------------------------------------------


@dataclass
class Proc:
    proc: subprocess.Popen[bytes]
    stdout: Path
    stderr: Path

    def out(self) -> str:
        return self.stdout.read_text(errors="replace")

    def err(self) -> str:
        return self.stderr.read_text(errors="replace")

    def dump(self) -> str:
        return f"--- {self.stdout.name} ---\n{self.out()[-3000:]}\n--- {self.stderr.name} ---\n{self.err()[-3000:]}"


def launch(tmp_path: Path, name: str, *args: str) -> Proc:
    """``trajcast ARGS`` in the background in tmp_path, output to tmp_path/NAME.stdout|stderr."""
    out, err = tmp_path / f"{name}.stdout", tmp_path / f"{name}.stderr"
    return Proc(start_cli(*args, stdout=out, stderr=err, cwd=tmp_path), out, err)


def wait_for_output(p: Proc, needle: str, timeout_s: float = START_TIMEOUT_S) -> None:
    deadline = time.monotonic() + timeout_s
    while needle not in p.out():
        if p.proc.poll() is not None:
            pytest.fail(f"exited with {p.proc.returncode} before printing {needle!r}\n{p.dump()}")
        if time.monotonic() > deadline:
            pytest.fail(f"no {needle!r} within {timeout_s} s\n{p.dump()}")
        time.sleep(0.05)


def wait_exit(p: Proc, timeout_s: float) -> int:
    try:
        return p.proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        pytest.fail(f"still running after {timeout_s} s\n{p.dump()}")


def stop(p: Proc) -> None:
    """SIGTERM, then SIGKILL if it does not exit within STOP_TIMEOUT_S."""
    if p.proc.poll() is None:
        p.proc.terminate()
        try:
            p.proc.wait(timeout=STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            p.proc.kill()
            p.proc.wait(timeout=STOP_TIMEOUT_S)


@contextmanager
def fleets(tmp_path: Path, *arg_lists: tuple[str, ...]) -> Iterator[list[Proc]]:
    """Start one ``trajcast fleet`` per argument list, wait for each one's banner (it is about to
    send), yield them, stop them all at the end."""
    procs: list[Proc] = []
    try:
        for k, args in enumerate(arg_lists):
            procs.append(launch(tmp_path, f"fleet{k}", "fleet", *args))
        for p in procs:
            wait_for_output(p, "fleet: ")
        yield procs
    finally:
        for p in procs:
            stop(p)


def run_bridge(tmp_path: Path, *args: str) -> Proc:
    """``trajcast bridge ARGS --duration BRIDGE_S --status-every 1`` to its end; asserts exit 0."""
    p = launch(tmp_path, "bridge", "bridge", *args, "--duration", str(BRIDGE_S), "--status-every", "1")
    try:
        code = wait_exit(p, START_TIMEOUT_S + BRIDGE_S + 30.0)
    finally:
        if p.proc.poll() is None:
            p.proc.kill()
            p.proc.wait(timeout=STOP_TIMEOUT_S)
    assert code == 0, f"bridge exit {code}\n{p.dump()}"
    assert "Traceback" not in p.err(), p.dump()
    return p


@dataclass(frozen=True)
class Row:
    uid: str
    sysid: int
    address: str
    vehicle_type: str
    link: str
    mode: str
    armed: str
    east_m: float
    north_m: float
    up_m: float


def status_tables(stdout: str) -> list[list[Row]]:
    """Every status table the bridge printed (header, one row per vehicle, "(N vehicles)"), checked
    for consistency with its count line."""
    tables: list[list[Row]] = []
    rows: list[Row] | None = None
    for line in stdout.splitlines():
        if line.split()[:2] == ["vehicle", "type"]:
            rows = []
        elif rows is not None and (m := re.fullmatch(r"\((\d+) vehicles\)", line.strip())):
            assert int(m.group(1)) == len(rows), stdout
            tables.append(rows)
            rows = None
        elif rows is not None:
            f = line.split()
            assert len(f) == 9, line
            uid = UID.match(f[0])
            assert uid, line
            rows.append(Row(f[0], int(uid.group(1)), f"{uid.group(3)}:{uid.group(4)}", f[1], f[2], f[3], f[4], float(f[5]), float(f[6]), float(f[7])))
    assert rows is None, f"an unfinished table\n{stdout}"
    return tables


# --- trajcast bridge: recording a flying pair --------------------------------------------------------------------


def test_bridge_tracks_and_records_the_converging_pair(cli: Callable[..., Run], tmp_path: Path) -> None:
    """converging.toml: both vehicles arm at t = 0, climb, and fly their mission legs from t = 25 s to
    145 s (sysid 1 east at 30 m, sysid 2 west at 35 m), so at t = 30..40 s both are armed and flying."""
    port = free_udp_port()
    db = tmp_path / "f.sqlite"
    with fleets(tmp_path, ("--scenario", "converging", "--target", f"udp:127.0.0.1:{port}", "--skip", "30")) as (fleet,):
        bridge = run_bridge(tmp_path, "--listen", f"udpin:127.0.0.1:{port}", "--db", str(db))
        assert fleet.proc.poll() is None, f"the fleet stopped early\n{fleet.dump()}"
    out = bridge.out()
    assert out.splitlines()[0].startswith(f"bridge: listening on udpin:127.0.0.1:{port}; recording flights: {db}"), out
    assert re.search(r"^bridge: stopped; [1-9]\d* messages, 2 vehicles seen$", out, re.MULTILINE), out
    tables = status_tables(out)
    assert tables, out
    last = tables[-1]
    assert [r.sysid for r in last] == [1, 2], out
    assert len({r.address for r in last}) == 2, out  # each vehicle has its own socket
    for r in last:
        assert (r.vehicle_type, r.link, r.mode, r.armed) == ("paper-quadrotor", "live", "MISSION", "yes"), out
        assert r.up_m > 20.0, out  # flying: sysid 1 at 30 m, sysid 2 at 35 m above sysid 1's home
    assert last[0].east_m < last[1].east_m, out  # still converging: sysid 1 west of sysid 2

    listing = cli("flights", "list", "--db", str(db), "--json", cwd=tmp_path, timeout_s=120.0)
    assert listing.returncode == 0, listing.stderr
    flights = json.loads(listing.stdout)
    by_uid = {f["vehicle_uid"]: f for f in flights}
    assert sorted(by_uid) == sorted(r.uid for r in last), flights  # one flight per vehicle, under its bridge uid
    for f in flights:
        assert f["vehicle_type"] == "paper-quadrotor" and f["end_reason"] == "closed" and f["exportable"], f
        assert f["n_samples"] >= 2 and 0 < f["duration_s"] <= BRIDGE_S + 1, f

    first = by_uid[last[0].uid]  # sysid 1
    csv = tmp_path / "x.csv"
    export = cli("flights", "export", str(first["flight_id"]), "--out", str(csv), "--db", str(db), cwd=tmp_path, timeout_s=120.0)
    assert export.returncode == 0, export.stderr
    assert csv.read_text().splitlines()[0] == ",".join(CSV_COLUMNS)
    flight = Flight.from_csv(csv)
    assert flight.t_s.size == first["n_samples"] and flight.t_s[0] == 0.0
    assert np.all(flight.pos_m[:, 2] > 20.0), flight.pos_m[:, 2]  # airborne throughout
    assert flight.pos_m[-1, 0] > flight.pos_m[0, 0]  # sysid 1 flies east
    assert np.all(np.isfinite(flight.pos_d_m))  # with its setpoints


def _committed(db: Path) -> dict[int, int]:
    """flight_id -> sample rows, as a second connection sees the database now (read-only)."""
    conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=10.0)
    try:
        return dict(conn.execute("SELECT flight_id, count(*) FROM samples GROUP BY flight_id").fetchall())
    finally:
        conn.close()


def test_kill_9_of_the_recording_bridge_keeps_everything_committed(cli: Callable[..., Run], tmp_path: Path) -> None:
    """``trajcast bridge`` records the flying pair; once a second connection sees samples of both
    flights committed, the bridge gets SIGKILL. Every sample seen before is still there, the database
    passes SQLite's integrity check, each flight row agrees with its samples, and the next reader
    lists both flights (left open, so ``interrupted`` once a recorder opens the file) and exports them."""
    port = free_udp_port()
    db = tmp_path / "f.sqlite"
    with fleets(tmp_path, ("--scenario", "converging", "--target", f"udp:127.0.0.1:{port}", "--skip", "30")):
        bridge = launch(tmp_path, "bridge", "bridge", "--listen", f"udpin:127.0.0.1:{port}", "--db", str(db), "--status-every", "60")
        try:
            wait_for_output(bridge, "bridge: listening")
            deadline = time.monotonic() + START_TIMEOUT_S
            before: dict[int, int] = {}
            while not (len(before) == 2 and min(before.values()) >= 20):  # 2 s of both vehicles at 10 Hz
                if time.monotonic() > deadline:
                    pytest.fail(f"no committed samples of two flights within {START_TIMEOUT_S} s: {before}\n{bridge.dump()}")
                if bridge.proc.poll() is not None:
                    pytest.fail(f"the bridge exited with {bridge.proc.returncode}\n{bridge.dump()}")
                time.sleep(0.2)
                if db.exists():
                    with contextlib.suppress(sqlite3.OperationalError):  # tables not created yet
                        before = _committed(db)
            bridge.proc.send_signal(signal.SIGKILL)
            assert wait_exit(bridge, STOP_TIMEOUT_S) == -signal.SIGKILL
        finally:
            if bridge.proc.poll() is None:
                bridge.proc.kill()
                bridge.proc.wait(timeout=STOP_TIMEOUT_S)

    conn = sqlite3.connect(db)
    try:
        assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        n_rows = dict(conn.execute("SELECT flight_id, n_samples FROM flights").fetchall())
    finally:
        conn.close()
    after = _committed(db)
    assert sorted(after) == sorted(before)
    for flight_id, n in before.items():
        assert after[flight_id] >= n, (before, after)  # nothing committed was lost
        assert n_rows[flight_id] == after[flight_id]  # a flight row is updated in the same commit as its samples

    listing = cli("flights", "list", "--db", str(db), "--json", cwd=tmp_path, timeout_s=120.0)
    assert listing.returncode == 0, listing.stderr
    flights = json.loads(listing.stdout)
    assert sorted(f["flight_id"] for f in flights) == sorted(before)
    for f in flights:
        assert f["n_samples"] == after[f["flight_id"]] and f["exportable"], f
        csv = tmp_path / f"{f['flight_id']}.csv"
        export = cli("flights", "export", str(f["flight_id"]), "--out", str(csv), "--db", str(db), cwd=tmp_path, timeout_s=120.0)
        assert export.returncode == 0, export.stderr
        assert Flight.from_csv(csv).t_s.size == after[f["flight_id"]]


# --- trajcast bridge: two listeners ------------------------------------------------------------------------------


def test_bridge_listens_on_two_ports_and_tracks_a_vehicle_from_each(tmp_path: Path) -> None:
    """Two one-vehicle fleets, both sysid 1, one per listen port: two vehicles (told apart by their
    source address), nothing recorded."""
    p1 = free_udp_port()
    p2 = free_udp_port()
    while p2 == p1:
        p2 = free_udp_port()
    with fleets(tmp_path, ("--vehicles", "1", "--target", f"udp:127.0.0.1:{p1}"), ("--vehicles", "1", "--target", f"udp:127.0.0.1:{p2}")) as procs:
        bridge = run_bridge(tmp_path, "--listen", f"udpin:127.0.0.1:{p1}", "--listen", f"udpin:127.0.0.1:{p2}", "--no-record")
        assert all(p.proc.poll() is None for p in procs), "\n".join(p.dump() for p in procs)
    out = bridge.out()
    assert out.splitlines()[0] == f"bridge: listening on udpin:127.0.0.1:{p1}, udpin:127.0.0.1:{p2}; recording flights: off; Ctrl-C to stop", out
    assert re.search(r"^bridge: stopped; [1-9]\d* messages, 2 vehicles seen$", out, re.MULTILINE), out
    last = status_tables(out)[-1]
    assert len(last) == 2 and len({r.uid for r in last}) == 2, out
    assert [r.sysid for r in last] == [1, 1] and len({r.address for r in last}) == 2, out
    for r in last:
        assert (r.vehicle_type, r.link, r.armed) == ("paper-quadrotor", "live", "no"), out  # idle on the ground
    assert not list(tmp_path.glob("*.sqlite*")), sorted(p.name for p in tmp_path.iterdir())  # --no-record


# --- trajcast bridge: bad input ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("args", "needles"),
    [
        pytest.param(("--listen", "tcp:1.2.3.4:5"), ("--listen", "'tcp:1.2.3.4:5'"), id="listen-tcp"),
        pytest.param(("--listen", "udpin:127.0.0.1:99999"), ("--listen", "'udpin:127.0.0.1:99999'"), id="listen-port"),
        pytest.param(("--vehicle-type", "0=bebop-like"), ("--vehicle-type", "sysid must be in 1..255"), id="type-sysid"),
        pytest.param(("--vehicle-type", "autopilot:nonsense=x"), ("--vehicle-type", "unknown autopilot 'nonsense'"), id="type-enum"),
        pytest.param(("--vehicle-type", "7=Not A Name"), ("--vehicle-type", "invalid vehicle type name"), id="type-name"),
        pytest.param(("--drop-after", "2"), ("--drop-after",), id="drop-after-short"),
        pytest.param(("--reference", "91,0,0"), ("--reference", "91,0,0"), id="reference-range"),
        pytest.param(("--reference", "abc"), ("--reference", "'abc'"), id="reference-syntax"),
        pytest.param(("--duration", "0"), ("--duration",), id="duration-zero"),
        pytest.param(("--signing-key", "7=hex:abcd"), ("--signing-key", "keys[7]: hex: the key must be 32 bytes, got 2"), id="signing-key-short"),
        pytest.param(("--signing-key", "7"), ("--signing-key must be SCOPE=KEY",), id="signing-key-syntax"),
        pytest.param(("--signing", "require"), ("--signing: signing mode require needs at least one key",), id="signing-no-key"),
        pytest.param(("--signing", "sometimes"), ("--signing", "invalid choice"), id="signing-mode"),
    ],
)
def test_bridge_bad_input_is_one_line_and_exit_2(cli_forked: Callable[..., Run], tmp_path: Path, args: tuple[str, ...], needles: tuple[str, ...]) -> None:
    full = ["bridge", "--no-record", *args]
    if "--listen" not in args:  # should the input be accepted, listen where nobody else does
        full += ["--listen", "udpin:127.0.0.1:0"]
    if "--duration" not in args:  # ... and end
        full += ["--duration", "1"]
    proc = cli_forked(*full, cwd=tmp_path, timeout_s=120.0)
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr and proc.stdout == "", (proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("trajcast: error: "), lines[0]
    for needle in needles:
        assert needle in lines[0], lines[0]


@pytest.mark.parametrize(
    ("env", "needle"),
    [
        pytest.param("{not json", "$TRAJCAST_MAVLINK_SIGNING_KEYS: not valid JSON", id="json"),
        pytest.param('["7"]', "$TRAJCAST_MAVLINK_SIGNING_KEYS must be a JSON object", id="not-object"),
        pytest.param('{"7": "passphrase:"}', "keys[7]: passphrase: must not be empty", id="empty-passphrase"),
    ],
)
def test_bridge_bad_signing_keys_from_the_environment_are_one_line(
    cli_forked: Callable[..., Run], tmp_path: Path, monkeypatch: pytest.MonkeyPatch, env: str, needle: str
) -> None:
    monkeypatch.setenv("TRAJCAST_MAVLINK_SIGNING_KEYS", env)
    proc = cli_forked("bridge", "--no-record", "--signing", "verify", "--listen", "udpin:127.0.0.1:0", "--duration", "1", cwd=tmp_path, timeout_s=120.0)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, (proc.returncode, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], proc.stderr


# --- trajcast bench ingest ---------------------------------------------------------------------------------------

BENCH_FIELDS = {
    "implementation": str,
    "vehicles": int,
    "offered_msg_per_s": float,
    "sent_msg_per_s": float,
    "received_msg_per_s": float,
    "applied_msg_per_s": float,
    "loss_pct": float,
    "kernel_drops": int,
    "vehicles_tracked": int,
    "receiver_cpu_pct": float,
    "sender_cpu_pct": float,
    "datagrams_per_s": float,
}


def test_bench_ingest_json_has_a_row_per_implementation(cli: Callable[..., Run], tmp_path: Path) -> None:
    proc = cli("bench", "ingest", "--vehicles", "20", "--seconds", "1", "--json", cwd=tmp_path, timeout_s=BENCH_TIMEOUT_S)
    assert proc.returncode == 0, proc.stderr
    rows = json.loads(proc.stdout)["rows"]
    assert [(r["implementation"], r["vehicles"]) for r in rows] == [("bridge", 20), ("pymavlink", 20)], rows
    for r in rows:
        for name, kind in BENCH_FIELDS.items():  # every field the table prints, with its type
            assert isinstance(r[name], kind) or (kind is float and isinstance(r[name], int)), (name, r)
        assert r["offered_msg_per_s"] > 0 and r["sent_msg_per_s"] > 0 and r["datagrams_per_s"] > 0, r
        assert 0 < r["received_msg_per_s"] <= r["sent_msg_per_s"] * 1.001, r
        assert 0 < r["applied_msg_per_s"] <= r["received_msg_per_s"], r  # the bridge applies what it decodes
        assert 0.0 <= r["loss_pct"] <= 100.0, r
        assert r["receiver_cpu_pct"] >= 0 and r["sender_cpu_pct"] >= 0, r
        assert r["kernel_drops"] >= -1, r  # -1: /proc/net/snmp unreadable
    bridge = rows[0]
    assert bridge["vehicles_tracked"] == 20, bridge  # 20 sockets, sysids 1..20
    assert rows[1]["vehicles_tracked"] == 20, rows[1]


@pytest.mark.parametrize(("args", "needle"), [(("--vehicles", "0"), "--vehicles"), (("--seconds", "0"), "--seconds")], ids=["vehicles-0", "seconds-0"])
def test_bench_ingest_bad_sizes_are_one_line(cli_forked: Callable[..., Run], tmp_path: Path, args: tuple[str, ...], needle: str) -> None:
    full = ("bench", "ingest", *args, *(("--seconds", "1") if "--seconds" not in args else ("--vehicles", "2")))
    proc = cli_forked(*full, cwd=tmp_path, timeout_s=120.0)
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr and proc.stdout == "", (proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("trajcast: error: ") and needle in lines[0], lines[0]
