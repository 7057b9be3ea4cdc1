"""``trajcast fleet`` and ``trajcast bench fleet`` as a user runs them: real subprocesses, a real
UDP socket on 127.0.0.1 that the vehicles send to (parsed with pymavlink)."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink

from sim.fleet.link import KEPT_UP_FRACTION
from sim.fleet.scenario import list_scenarios
from sim.fleet.telemetry import DEFAULT_RATES_HZ

REPO = Path(__file__).resolve().parents[1]
Run = subprocess.CompletedProcess[str]
START_TIMEOUT_S = 120.0  # interpreter start, imports and numba's cached kernels, on a busy machine
STOP_TIMEOUT_S = 5.0


def one_line_error(proc: Run, *needles: str) -> str:
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    for needle in needles:
        assert needle in lines[0]
    return lines[0]


class Listener:
    """A ground station's socket on 127.0.0.1: what the vehicles send, parsed."""

    def __init__(self, port: int = 0) -> None:
        """Bound to ``port`` (0: any free one); OSError if that port is taken."""
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
            self.sock.bind(("127.0.0.1", port))
        except OSError:
            self.sock.close()
            raise
        self.sock.settimeout(0.05)
        self.port = int(self.sock.getsockname()[1])
        self.parser = mavlink.MAVLink(None)
        self.heartbeats: dict[int, object] = {}
        self.sources: Counter[int] = Counter()  # messages per source system id
        self.messages = 0

    def drain(self, budget_s: float = 0.2) -> None:
        """Read what arrives for at most budget_s (less when the socket falls quiet for 0.05 s)."""
        end = time.monotonic() + budget_s
        while time.monotonic() < end:
            try:
                data, _ = self.sock.recvfrom(65535)
            except (TimeoutError, BlockingIOError):
                return
            for msg in self.parser.parse_buffer(data) or []:
                self.messages += 1
                self.sources[msg.get_srcSystem()] += 1
                if msg.get_type() == "HEARTBEAT":
                    self.heartbeats.setdefault(msg.get_srcSystem(), msg)

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def listener() -> Iterator[Listener]:
    lst = Listener()
    yield lst
    lst.close()


def consecutive_listeners(n: int, tries: int = 50) -> list[Listener]:
    """``n`` listeners bound to consecutive ports P, P+1, ... (P from the kernel; retried when one of
    the next ports is taken)."""
    for _ in range(tries):
        first = Listener()
        group = [first]
        try:
            if first.port + n - 1 > 65535:
                continue
            for k in range(1, n):
                group.append(Listener(first.port + k))
            return group
        except OSError:
            continue
        finally:
            if len(group) < n:
                for lst in group:
                    lst.close()
    raise RuntimeError(f"no {n} consecutive free UDP ports on 127.0.0.1 in {tries} tries")


@pytest.fixture
def three_listeners() -> Iterator[list[Listener]]:
    group = consecutive_listeners(3)
    yield group
    for lst in group:
        lst.close()


def start(tmp_path: Path, *args: str) -> subprocess.Popen[bytes]:
    """``trajcast ARGS`` in the background, output to files (no pipe to fill up)."""
    env = dict(os.environ, PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1")
    with (tmp_path / "stdout").open("wb") as out, (tmp_path / "stderr").open("wb") as err:
        return subprocess.Popen([sys.executable, "-m", "trajcast.cli", *args], stdout=out, stderr=err, cwd=REPO, env=env)


def output(tmp_path: Path) -> str:
    return "\n".join(f"--- {n} ---\n{(tmp_path / n).read_text(errors='replace')[-3000:]}" for n in ("stdout", "stderr") if (tmp_path / n).exists())


def listen_until(proc: subprocess.Popen[bytes], lst: Listener, done: Callable[[], bool], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while not done():
        if time.monotonic() > deadline:
            return
        if proc.poll() is not None:
            lst.drain(budget_s=1.0)  # what it sent before it exited
            return
        lst.drain()


def stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.kill()
        proc.wait(timeout=STOP_TIMEOUT_S)


# --- bad input ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("target", ["tcp:1.2.3.4:5", "udp:host:notaport", "udp:127.0.0.1:0", "udp:127.0.0.1:70000", "udp::14550", "127.0.0.1:14550"])
def test_a_bad_target_is_one_line_and_exit_2(cli: Callable[..., Run], target: str, tmp_path: Path) -> None:
    line = one_line_error(cli("fleet", "--target", target, "--duration", "1", cwd=tmp_path), "--target", "udp:HOST:PORT")
    assert repr(target) in line


def test_an_unknown_scenario_is_one_line_naming_the_shipped_ones(cli: Callable[..., Run], tmp_path: Path) -> None:
    proc = cli("fleet", "--scenario", "mars", "--target", "udp:127.0.0.1:9", "--duration", "1", cwd=tmp_path)
    one_line_error(proc, "'mars'", *list_scenarios())


@pytest.mark.parametrize("n", ["0", "300", "-1", "two"])
def test_a_bad_vehicle_count_is_one_line_and_exit_2(cli: Callable[..., Run], n: str, tmp_path: Path) -> None:
    one_line_error(cli("fleet", "--vehicles", n, "--target", "udp:127.0.0.1:9", "--duration", "1", cwd=tmp_path), "--vehicles")


def test_a_bad_scenario_file_is_one_line_and_exit_2(cli: Callable[..., Run], tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[[vehicle]]\nsysid = 1\npath = [[0.0, 0.0, 0.0, 10.0]]\n")
    one_line_error(cli("fleet", "--scenario", str(bad), "--target", "udp:127.0.0.1:9", "--duration", "1", cwd=tmp_path), "vehicle[0].path", "2 points")


# --- running ------------------------------------------------------------------------------------------------------


def test_fleet_runs_for_its_duration_and_every_vehicle_sends_heartbeats(listener: Listener, tmp_path: Path) -> None:
    args = ("fleet", "--vehicles", "2", "--target", f"udp:127.0.0.1:{listener.port}", "--duration", "1", "--speedup", "5")
    proc = start(tmp_path, *args)
    try:
        listen_until(proc, listener, lambda: proc.poll() is not None, START_TIMEOUT_S)
        assert proc.poll() is not None, f"still running after {START_TIMEOUT_S} s\n{output(tmp_path)}"
    finally:
        stop(proc)
    listener.drain(budget_s=1.0)
    assert proc.returncode == 0, output(tmp_path)
    assert set(listener.heartbeats) == {1, 2}, f"heartbeats from {sorted(listener.heartbeats)}\n{output(tmp_path)}"
    for hb in listener.heartbeats.values():
        assert hb.type == mavlink.MAV_TYPE_QUADROTOR and hb.autopilot == mavlink.MAV_AUTOPILOT_PX4
        assert hb.get_srcComponent() == 1
    stdout = (tmp_path / "stdout").read_text()
    assert "fleet: 2 vehicle(s)" in stdout and "sysids 1..2" in stdout
    assert "stopped after 1.0 s fleet time" in stdout


def test_port_per_vehicle_sends_system_i_to_port_plus_i_minus_1(three_listeners: list[Listener], tmp_path: Path) -> None:
    """--port-per-vehicle, as three PX4 SITL instances' API ports: system i streams to PORT + i - 1
    only, so each of three ground-station sockets hears exactly one vehicle."""
    port = three_listeners[0].port
    args = ("fleet", "--vehicles", "3", "--port-per-vehicle", "--target", f"udp:127.0.0.1:{port}", "--duration", "2", "--speedup", "5")
    proc = start(tmp_path, *args)
    try:
        deadline = time.monotonic() + START_TIMEOUT_S
        while proc.poll() is None and time.monotonic() < deadline:
            for lst in three_listeners:
                lst.drain(budget_s=0.05)
        assert proc.poll() is not None, f"still running after {START_TIMEOUT_S} s\n{output(tmp_path)}"
    finally:
        stop(proc)
    for lst in three_listeners:
        lst.drain(budget_s=1.0)
    assert proc.returncode == 0, output(tmp_path)
    for sysid, lst in enumerate(three_listeners, start=1):
        assert set(lst.heartbeats) == {sysid}, f"port {lst.port} (PORT + {sysid - 1}): heartbeats from {sorted(lst.heartbeats)}, expected only system {sysid}"
        assert set(lst.sources) == {sysid}, f"port {lst.port}: messages per system {dict(lst.sources)}, expected only system {sysid}"
    assert f"sending to udp:127.0.0.1:{port}..{port + 2}" in (tmp_path / "stdout").read_text(), output(tmp_path)


def test_sigterm_stops_a_running_fleet_with_exit_0(listener: Listener, tmp_path: Path) -> None:
    proc = start(tmp_path, "fleet", "--vehicles", "1", "--target", f"udp:127.0.0.1:{listener.port}")
    try:
        listen_until(proc, listener, lambda: bool(listener.heartbeats), START_TIMEOUT_S)
        assert proc.poll() is None, f"the fleet exited early with {proc.returncode}\n{output(tmp_path)}"
        assert listener.heartbeats, f"no heartbeat within {START_TIMEOUT_S} s\n{output(tmp_path)}"
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        try:
            code = proc.wait(timeout=STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            pytest.fail(f"the fleet did not exit within {STOP_TIMEOUT_S} s of SIGTERM\n{output(tmp_path)}")
        assert time.monotonic() - t0 < STOP_TIMEOUT_S
    finally:
        stop(proc)
    assert code == 0, f"exit code {code} after SIGTERM\n{output(tmp_path)}"
    assert "fleet: stopped after" in (tmp_path / "stdout").read_text()
    assert "Traceback" not in (tmp_path / "stderr").read_text()


def test_a_fleet_that_cannot_keep_up_reports_its_real_pace_and_warns(listener: Listener, cli: Callable[..., Run], tmp_path: Path) -> None:
    """100 vehicles at 100 times real time (about 2 million messages a second: no Python process sends
    that many): the schedule slips, and the real-time factor printed counts the slipped time instead
    of claiming 1.000; a warning on stderr says the fleet did not keep up."""
    args = ("fleet", "--vehicles", "100", "--speedup", "100", "--duration", "3", "--target", f"udp:127.0.0.1:{listener.port}")
    proc = cli(*args, cwd=tmp_path, timeout_s=120.0)
    assert proc.returncode == 0, proc.stderr
    found = re.search(r"stopped after ([0-9.]+) s fleet time in ([0-9.]+) s; real-time factor ([0-9.]+),.*, ([0-9.]+) s slipped", proc.stdout)
    assert found, proc.stdout
    sim_s, wall_s, factor, slipped_s = map(float, found.groups())
    assert sim_s == pytest.approx(3.0)
    assert factor < KEPT_UP_FRACTION, proc.stdout
    assert slipped_s > 0 and wall_s >= slipped_s
    warnings = [line for line in proc.stderr.splitlines() if "did not keep up" in line]
    assert len(warnings) == 1 and f"real-time factor {factor:.3f}" in warnings[0], proc.stderr
    assert "Traceback" not in proc.stderr


# --- the benchmark -------------------------------------------------------------------------------------------------


def test_bench_fleet_json(cli: Callable[..., Run], tmp_path: Path) -> None:
    proc = cli("bench", "fleet", "--vehicles", "5", "--seconds", "1", "--json", cwd=tmp_path, timeout_s=120.0)
    assert proc.returncode == 0, proc.stderr
    rows = json.loads(proc.stdout)["rows"]
    assert len(rows) == 1
    (row,) = rows
    assert row["vehicles"] == 5
    assert row["realtime_factor"] > 0.9, row  # a smoke check of the command, not a timing target
    assert row["expected_msg_per_s"] == 5 * sum(DEFAULT_RATES_HZ.values())
    assert row["fleet_s"] == pytest.approx(1.0, abs=0.02)
    assert row["msg_per_s"] > 0 and row["datagrams_per_s"] > 0


def test_bench_fleet_bad_sizes_are_one_line(cli: Callable[..., Run], tmp_path: Path) -> None:
    one_line_error(cli("bench", "fleet", "--vehicles", "0", "--seconds", "1", cwd=tmp_path), "--vehicles")
    one_line_error(cli("bench", "fleet", "--vehicles", "2", "--seconds", "-1", cwd=tmp_path), "--seconds")


def test_defaults_are_px4_sitls_ground_station_link_and_the_bridges_port() -> None:
    """Without options the vehicles send to 127.0.0.1:14550 (a ground station, or the bridge) and the
    bridge listens on 0.0.0.0:14550 with a 3 s stale / 60 s drop."""
    from trajcast.cli import build_parser
    from trajcast.cli.live import bridge_settings_from_args

    parser = build_parser()
    fleet = parser.parse_args(["fleet"])
    assert fleet.target == ("127.0.0.1", 14550) and not fleet.port_per_vehicle
    bridge = bridge_settings_from_args(parser.parse_args(["bridge", "--no-record"]))
    assert bridge.listen == [("0.0.0.0", 14550)]
    assert (bridge.stale_after_s, bridge.drop_after_s) == (3.0, 60.0)
