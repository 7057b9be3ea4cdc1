"""`trajcast fleet` seen by MAVProxy, run non-interactively as a script would run it.

``mavproxy.py --master=udpin:127.0.0.1:PORT --non-interactive --no-state --default-modules=
--cmd="watch HEARTBEAT GLOBAL_POSITION_INT HOME_POSITION"``: MAVProxy then prints what it detects
("Detected vehicle 1:1 on link 0", "online system 1", "Mode LOITER") and every watched message from
its primary vehicle as ``< GLOBAL_POSITION_INT {time_boot_ms : ..., lat : ..., ...}``, which is
what this test parses. For PX4, MAVProxy names the mode from HEARTBEAT.custom_mode alone
(pymavlink's interpret_px4_mode): Hold is "LOITER".
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from pymavlink import mavutil

MAVPROXY = Path(sys.executable).with_name("mavproxy.py")
START_TIMEOUT_S = 120.0  # the fleet's start-up included
PX4_MODE_NAMES = set(mavutil.px4_map)  # what MAVProxy can show (and set) for a PX4 vehicle

FIELD = re.compile(r"(\w+) : ([^,}]+)")


def parse_watched(line: str) -> tuple[str, dict[str, str]] | None:
    """``< TYPE {a : 1, b : 2}`` as (TYPE, {a: "1", b: "2"}); None for any other line."""
    m = re.match(r"^< (\w+) \{(.*)\}\s*$", line)
    if m is None:
        return None
    return m.group(1), dict(FIELD.findall(m.group(2)))


class MavProxyRun:
    def __init__(self, port: int, folder: Path) -> None:
        self.out = folder / "mavproxy.out"
        env = dict(os.environ, PYTHONUNBUFFERED="1", HOME=str(folder))  # HOME: no ~/.mavproxyrc of the user
        cmd = [
            sys.executable,
            str(MAVPROXY),
            f"--master=udpin:127.0.0.1:{port}",
            "--non-interactive",
            "--no-state",
            "--default-modules=",
            "--cmd=watch HEARTBEAT GLOBAL_POSITION_INT HOME_POSITION",
        ]
        with self.out.open("wb") as out:
            self.proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, cwd=folder, env=env)

    def lines(self) -> list[str]:
        return self.out.read_text(errors="replace").splitlines()

    def tail(self, n: int = 40) -> str:
        return "\n".join(self.lines()[-n:])

    def stop(self) -> None:
        """SIGTERM (MAVProxy shuts down cleanly on it, but exits with code 1 by design)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=10.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10.0)


@pytest.fixture
def mavproxy(udp_port: int, tmp_path: Path) -> Iterator[MavProxyRun]:
    if not MAVPROXY.exists():
        pytest.skip(f"MAVProxy is not installed next to {sys.executable}")
    run = MavProxyRun(udp_port, tmp_path)
    yield run
    run.stop()


def wait_for_line(run: MavProxyRun, fleet: Any, pattern: str, timeout_s: float) -> re.Match[str]:
    """The first MAVProxy output line matching ``pattern`` (searched), waiting up to ``timeout_s``."""
    rx = re.compile(pattern)
    deadline = time.monotonic() + timeout_s
    while True:
        for line in run.lines():
            if m := rx.search(line):
                return m
        fleet.check_alive()
        if run.proc.poll() is not None:
            pytest.fail(f"MAVProxy exited with code {run.proc.returncode}:\n{run.tail()}")
        if time.monotonic() > deadline:
            pytest.fail(f"MAVProxy printed no line matching {pattern!r} within {timeout_s:g} s; its output ends:\n{run.tail()}\n{fleet.output()}")
        time.sleep(0.1)


def last_watched(run: MavProxyRun, mtype: str) -> dict[str, str] | None:
    found = None
    for line in run.lines():
        parsed = parse_watched(line)
        if parsed is not None and parsed[0] == mtype:
            found = parsed[1]
    return found


def test_mavproxy_detects_the_vehicles_and_shows_mode_and_position(mavproxy: MavProxyRun, start_fleet: Callable[..., Any], udp_port: int) -> None:
    fleet = start_fleet(udp_port, vehicles=2)  # MAVProxy is listening already

    wait_for_line(mavproxy, fleet, r"Detected vehicle 1:1 on link 0", START_TIMEOUT_S)
    wait_for_line(mavproxy, fleet, r"Detected vehicle 2:1 on link 0", 10.0)
    # MAVProxy's primary vehicle is the first whose autopilot HEARTBEAT arrived: 1 or 2; the watched
    # messages below are that vehicle's
    primary = int(wait_for_line(mavproxy, fleet, r"online system (\d+)", 5.0).group(1))
    assert primary in (1, 2)

    mode = wait_for_line(mavproxy, fleet, r"\bMode (\S+)", 5.0).group(1)
    assert mode in PX4_MODE_NAMES, f"MAVProxy shows mode {mode!r}, not a PX4 mode name {sorted(PX4_MODE_NAMES)}"
    wait_for_line(mavproxy, fleet, r"^< HEARTBEAT \{", 5.0)
    hb = last_watched(mavproxy, "HEARTBEAT")
    assert hb is not None
    assert int(hb["autopilot"]) == mavutil.mavlink.MAV_AUTOPILOT_PX4 and int(hb["type"]) == mavutil.mavlink.MAV_TYPE_QUADROTOR, hb
    assert mavutil.interpret_px4_mode(int(hb["base_mode"]), int(hb["custom_mode"])) == mode, f"mode {mode!r} does not match HEARTBEAT {hb}"

    wait_for_line(mavproxy, fleet, r"^< GLOBAL_POSITION_INT \{", 5.0)
    wait_for_line(mavproxy, fleet, r"^< HOME_POSITION \{", 6.0)  # PX4 streams it at 0.5 Hz; MAVProxy asked for nothing
    gpi, home = last_watched(mavproxy, "GLOBAL_POSITION_INT"), last_watched(mavproxy, "HOME_POSITION")
    assert gpi is not None and home is not None
    lat, lon, rel = int(gpi["lat"]), int(gpi["lon"]), int(gpi["relative_alt"])
    assert (lat, lon) != (0, 0), f"GLOBAL_POSITION_INT at 0/0: {gpi}"
    assert abs(lat - int(home["latitude"])) < 1000 and abs(lon - int(home["longitude"])) < 1000, f"position {gpi} is not near home {home}"
    assert abs(rel) < 500, f"relative_alt {rel} mm on the ground"
