"""Hostile and faulty input against a running service: the senders, and a benchmark that prints
what the service does under each of them.

The MAVLink senders build real frames with pymavlink and send them over UDP, as a spoofer or a
broken autopilot would; the HTTP cases are heavy or malformed requests. The
benchmark starts ``trajcast serve`` (auth off, a fresh registry) and ``trajcast fleet --scenario
converging`` (whose pair loses separation at fleet time 60.1 s) for every case, runs the case, and
measures: /healthz latency while it runs, /v1/vehicles and /v1/conflicts (status, time, size,
whether the real pair's conflict is still there), a stream snapshot, the service's RSS.

    python -m trajcast.bench.hostile [--cases a,b] [--code DIR] [--json]

``--code DIR`` runs the service and fleet from another checkout (PYTHONPATH=DIR), so that the same
cases measure an older version side by side (for example a ``git worktree`` of the previous commit).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from trajcast.bench.common import print_table
from trajcast.defaults import DEFAULT_VEHICLE_TYPE

REFERENCE = (47.397742, 8.545594, 488.0)  # the converging scenario's reference: the real vehicles' frame
QUAD, PX4 = mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4
ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED | mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
NAN = float("nan")
FrameMaker = Callable[[float], list[bytes]]  # seconds since the sender started -> datagrams to send now


def _mav(sysid: int, compid: int = 1) -> mavlink.MAVLink:
    m = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    m.robust_parsing = True
    return m


def _pack(m: mavlink.MAVLink, msg: Any) -> bytes:
    return bytes(msg.pack(m))


def heartbeat(m: mavlink.MAVLink) -> bytes:
    return _pack(m, m.heartbeat_encode(QUAD, PX4, ARMED, 4 << 16 | 4 << 24, mavlink.MAV_STATE_ACTIVE))


def home(m: mavlink.MAVLink, lat_e7: int, lon_e7: int, alt_mm: int) -> bytes:
    return _pack(m, m.home_position_encode(lat_e7, lon_e7, alt_mm, 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0))


def local(m: mavlink.MAVLink, t_boot_ms: int, ned_m: tuple[float, float, float], vel_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> bytes:
    return _pack(m, m.local_position_ned_encode(t_boot_ms, *ned_m, *vel_ned_m_s))


def global_pos(m: mavlink.MAVLink, t_boot_ms: int, lat_deg: float, lon_deg: float, alt_amsl_m: float, rel_alt_m: float) -> bytes:
    lat_e7, lon_e7 = round(lat_deg * 1e7), round(lon_deg * 1e7)
    return _pack(m, m.global_position_int_encode(t_boot_ms, lat_e7, lon_e7, round(alt_amsl_m * 1e3), round(rel_alt_m * 1e3), 0, 0, 0, 0))


def real_home(m: mavlink.MAVLink, east_m: float = 0.0, north_m: float = 0.0) -> bytes:
    """A plausible home near the real vehicles' reference (small offsets: degrees per metre locally)."""
    lat = REFERENCE[0] + north_m / 111_200.0
    lon = REFERENCE[1] + east_m / (111_200.0 * math.cos(math.radians(REFERENCE[0])))
    return home(m, round(lat * 1e7), round(lon * 1e7), round(REFERENCE[2] * 1e3))


# --- the MAVLink attacks: each returns frame makers, one per source address ----------------------------


def spoof_home_out_of_range() -> list[FrameMaker]:
    """A HEARTBEAT and a HOME_POSITION from system id 0 with lat = lon = 2**31 - 1 (degE7)."""
    m = _mav(0)
    return [lambda t: [heartbeat(m), home(m, 2**31 - 1, 2**31 - 1, 0)]]


def spoof_home_zero() -> list[FrameMaker]:
    """A vehicle whose home is at lat = lon = 0 (no GPS fix), heard before any real home."""
    m = _mav(250)
    return [lambda t: [heartbeat(m), home(m, 0, 0, 0), global_pos(m, int(t * 1000) + 1, 0.0, 0.0, 0.0, 0.0)]]


def _vehicle_at(m: mavlink.MAVLink, t: float, ned_m: tuple[float, float, float], east_m: float = 300.0) -> list[bytes]:
    """A vehicle whose home is 2 km north of the real pair's frame origin (out of their way)."""
    return [heartbeat(m), real_home(m, east_m=east_m, north_m=2000.0), local(m, int(t * 1000) + 1, ned_m)]


def nan_position() -> list[FrameMaker]:
    """A vehicle with a plausible home whose LOCAL_POSITION_NED has x = NaN."""
    m = _mav(201)
    return [lambda t: _vehicle_at(m, t, (NAN, 0.0, -20.0))]


def nan_wind() -> list[FrameMaker]:
    """A plausible vehicle whose WIND_COV and WIND (ArduPilot's) carry NaN."""
    m = _mav(202)

    def make(t: float) -> list[bytes]:
        ms = int(t * 1000) + 1
        wind_cov = _pack(m, m.wind_cov_encode(ms * 1000, NAN, 1.0, 0.0, 0.0, 0.0, 20.0, 0.0, 0.0))
        wind = _pack(m, m.wind_encode(NAN, 3.0, 0.0))
        return [*_vehicle_at(m, t, (0.0, 0.0, -20.0), east_m=600.0), wind_cov, wind]

    return [make]


def huge_position() -> list[FrameMaker]:
    """A vehicle 1e38 m away."""
    m = _mav(203)
    return [lambda t: _vehicle_at(m, t, (1e38, -1e38, -20.0))]


def deep_altitude() -> list[FrameMaker]:
    """A vehicle 2 km under the ground (GLOBAL_POSITION_INT -2,000 m AMSL, local z +2,500 m)."""
    m = _mav(204)

    def make(t: float) -> list[bytes]:
        ms = int(t * 1000) + 1
        below = global_pos(m, ms, REFERENCE[0] + 0.018, REFERENCE[1] + 0.012, -2000.0, -2488.0)
        return [heartbeat(m), real_home(m, east_m=900.0, north_m=2000.0), local(m, ms, (0.0, 0.0, 2500.0)), below]

    return [make]


def time_backwards() -> list[FrameMaker]:
    """A vehicle whose boot time runs backwards, by 10 s every message."""
    m = _mav(205)
    clock = {"ms": 10_000_000}

    def make(t: float) -> list[bytes]:
        clock["ms"] -= 10_000
        return [heartbeat(m), real_home(m, east_m=1200.0, north_m=2000.0), local(m, clock["ms"], (0.0, 0.0, -20.0))]

    return [make]


def id_flood(n: int = 8160) -> list[FrameMaker]:
    """``n`` heartbeat-only identities (system id x component id) from one source port."""
    ids = [(s, c) for c in range(1, 256) for s in range(3, 256)][:n]  # not the real vehicles' 1 and 2
    frames = [heartbeat(_mav(s, c)) for s, c in ids]
    return [lambda t: frames]


def crowd(n: int = 300, sources: int = 2) -> list[FrameMaker]:
    """``n`` vehicles at one spot (2 km north of the real pair's frame origin, 20 m up), from ``sources`` ports."""
    per = math.ceil(n / sources)  # system ids 10, 11, ... from each source: one vehicle per (address, id)
    groups = [[_mav(10 + k) for k in range(min(per, n - g * per))] for g in range(sources)]

    def maker(mavs: list[mavlink.MAVLink]) -> FrameMaker:
        return lambda t: [f for m in mavs for f in _vehicle_at(m, t, (0.0, 0.0, -20.0))]

    return [maker(g) for g in groups]


MAVLINK_ATTACKS: dict[str, Callable[[], list[FrameMaker]]] = {
    "spoof-home-out-of-range": spoof_home_out_of_range,
    "spoof-home-zero": spoof_home_zero,
    "nan-position": nan_position,
    "nan-wind": nan_wind,
    "huge-position": huge_position,
    "deep-altitude": deep_altitude,
    "time-backwards": time_backwards,
    "id-flood-8160": id_flood,
    "crowd-300": crowd,
}
BEFORE_FLEET = {"spoof-home-out-of-range", "spoof-home-zero"}  # they act before the shared frame is chosen


class Sender:
    """Sends each frame maker's datagrams to ``target`` every ``period_s`` from its own socket (its own
    source address), in a thread, until :meth:`stop`."""

    def __init__(self, target: tuple[str, int], makers: list[FrameMaker], period_s: float = 0.5) -> None:
        self.target = target
        self.makers = makers
        self.period_s = period_s
        self.sent = 0
        self._socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in makers]
        for s in self._socks:
            s.bind(("127.0.0.1", 0))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="hostile-sender", daemon=True)

    @property
    def addresses(self) -> list[str]:
        """The source addresses the service sees, as ``HOST:PORT``."""
        return ["{}:{}".format(*s.getsockname()) for s in self._socks]

    def start(self) -> Sender:
        self._thread.start()
        return self

    def send_once(self, t: float = 0.0) -> None:
        for sock, make in zip(self._socks, self.makers, strict=True):
            for k, frame in enumerate(make(t)):
                sock.sendto(frame, self.target)
                self.sent += 1
                if k % 500 == 499:
                    time.sleep(0.002)  # a flood, but one the kernel buffer takes

    def _run(self) -> None:
        t0 = time.monotonic()
        while not self._stop.is_set():
            self.send_once(time.monotonic() - t0)
            self._stop.wait(self.period_s)

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)
        for s in self._socks:
            s.close()


# --- the HTTP attacks ----------------------------------------------------------------------------------


def conflicts_check_body(n: int) -> dict[str, Any]:
    """``n`` two-point trajectories at one spot: every pair conflicts."""
    return {"t_s": [0, 10], "h_sep_m": 50, "v_sep_m": 15, "trajectories": [{"id": f"t{k}", "positions_m": [[0, 0, 30], [1, 0, 30]]} for k in range(n)]}


def batch_forecast_body(vehicles: int, points: int) -> dict[str, Any]:
    one = {
        "vehicle_type": DEFAULT_VEHICLE_TYPE,
        "history": {"t_s": [0, 0.5, 1], "positions_m": [[0, 0, 10]] * 3, "setpoints_m": [[0, 0, 10]] * 3},
        "horizon_s": 300,
        "step_s": 300 / points,
    }
    return {"vehicles": [one] * vehicles}


def unknown_keys_body(n: int) -> bytes:
    return ("{" + ",".join(f'"k{k}":0' for k in range(n)) + "}").encode()


# --- the benchmark -------------------------------------------------------------------------------------


@dataclass
class CaseResult:
    case: str
    healthz_ms_p50: float = math.nan
    healthz_ms_max: float = math.nan
    healthz_failed: int = 0
    vehicles_status: int = 0
    vehicles_listed: int = 0
    conflicts_status: int = 0
    conflicts_ms: float = math.nan
    conflicts_bytes: int = 0
    pair_reported: bool = False
    stream_snapshot_bytes: int = 0  # the first snapshot with vehicles (0: none within 5 s)
    request_status: int = 0  # the HTTP attack's own answer
    request_s: float = math.nan
    response_bytes: int = 0
    rss_mb: float = math.nan
    notes: dict[str, Any] = field(default_factory=dict)


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return math.nan


class Service:
    """``trajcast serve`` in a subprocess (auth off, a fresh registry), MAVLink on a free UDP port."""

    def __init__(self, code: Path | None, workdir: Path) -> None:
        self.http_port = _free_port(socket.SOCK_STREAM)
        self.udp_port = _free_port(socket.SOCK_DGRAM)
        self.base = f"http://127.0.0.1:{self.http_port}"
        self.env = dict(os.environ, OMP_WAIT_POLICY="PASSIVE")
        if code is not None:
            self.env["PYTHONPATH"] = str(code)
        argv = [sys.executable, "-m", "trajcast.cli", "serve", "--no-auth", "--port", str(self.http_port), "--mavlink", f"udpin:127.0.0.1:{self.udp_port}"]
        argv += ["--registry", str(workdir / "registry")]
        self.log = (workdir / "serve.log").open("wb")
        self.proc = subprocess.Popen(argv, stdout=self.log, stderr=subprocess.STDOUT, env=self.env, cwd=code or None)

    def wait_ready(self, client: Any, timeout_s: float = 90.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"trajcast serve exited with {self.proc.returncode}")
            with contextlib.suppress(Exception):
                if client.get(f"{self.base}/readyz", timeout=2.0).status_code == 200:
                    return
            time.sleep(0.2)
        raise RuntimeError("trajcast serve did not become ready")

    def fleet(self, skip_s: float) -> subprocess.Popen[bytes]:
        argv = [sys.executable, "-m", "trajcast.cli", "fleet", "--scenario", "converging", "--target", f"udp:127.0.0.1:{self.udp_port}", "--skip", str(skip_s)]
        return subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=self.env)

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=10)
        self.log.close()


def _healthz_while(client: Any, base: str, busy: Callable[[], bool], min_samples: int = 10, timeout_s: float = 30.0) -> tuple[list[float], int]:
    """/healthz latencies (ms) sampled while ``busy()`` and at least ``min_samples`` times."""
    lat: list[float] = []
    failed = 0
    deadline = time.monotonic() + timeout_s
    while (busy() or len(lat) + failed < min_samples) and time.monotonic() < deadline:
        t0 = time.perf_counter()
        try:
            r = client.get(f"{base}/healthz", timeout=10.0)
            if r.status_code == 200:
                lat.append((time.perf_counter() - t0) * 1e3)
            else:
                failed += 1
        except Exception:
            failed += 1
        time.sleep(0.1)
    return lat, failed


def _stream_snapshot(base: str, timeout_s: float = 5.0) -> int:
    """The size in bytes of the first stream snapshot with vehicles in it (0: none within timeout_s)."""
    from websockets.sync.client import connect

    url = base.replace("http://", "ws://") + "/v1/stream"
    try:
        with connect(url, open_timeout=timeout_s, close_timeout=2.0, max_size=None) as ws:
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                raw = ws.recv(timeout=max(0.1, deadline - time.monotonic()))
                msg = json.loads(raw)
                if msg.get("type") == "frame" and msg.get("vehicles"):  # the first frame is a full one
                    return len(raw)
    except Exception:
        return 0
    return 0


def pair_reported(conflicts: dict[str, Any]) -> bool:
    return any({c["a"].split(":")[0], c["b"].split(":")[0]} == {"1", "2"} for c in conflicts.get("conflicts", []))


def run_case(name: str, code: Path | None, settle_s: float = 6.0) -> CaseResult:
    import httpx

    res = CaseResult(name)
    with tempfile.TemporaryDirectory(prefix="hostile-") as tmp, httpx.Client() as client:
        svc = Service(code, Path(tmp))
        senders: list[Sender] = []
        fleet = None
        try:
            svc.wait_ready(client)
            target = ("127.0.0.1", svc.udp_port)
            attack = MAVLINK_ATTACKS.get(name)
            if attack is not None and name in BEFORE_FLEET:
                senders.append(Sender(target, attack()).start())
                time.sleep(1.0)
                with contextlib.suppress(Exception):
                    client.get(f"{svc.base}/v1/vehicles", timeout=5.0)  # the first read chooses the frame
            fleet = svc.fleet(skip_s=45.0)
            deadline = time.monotonic() + 60.0
            while time.monotonic() < deadline:  # the real pair, with positions
                with contextlib.suppress(Exception):
                    vs = client.get(f"{svc.base}/v1/vehicles", timeout=5.0).json()["vehicles"]
                    if sum(1 for v in vs if v["sysid"] in (1, 2) and v["position_enu_m"]) == 2:
                        break
                time.sleep(0.5)
            if attack is not None and name not in BEFORE_FLEET:
                senders.append(Sender(target, attack()).start())
            busy_until = time.monotonic() + settle_s
            request_thread = None
            if attack is None:
                request_thread = threading.Thread(target=_http_attack, args=(client, svc.base, name, res), daemon=True)
                request_thread.start()

            def busy() -> bool:
                return time.monotonic() < busy_until or (request_thread is not None and request_thread.is_alive())

            lat, res.healthz_failed = _healthz_while(httpx.Client(), svc.base, busy, timeout_s=150.0)
            if lat:
                res.healthz_ms_p50, res.healthz_ms_max = statistics.median(lat), max(lat)
            if request_thread is not None:
                request_thread.join(timeout=120.0)
            res.rss_mb = _rss_mb(svc.proc.pid)
            with contextlib.suppress(Exception):
                r = client.get(f"{svc.base}/v1/vehicles", timeout=30.0)
                res.vehicles_status = r.status_code
                if r.status_code == 200:
                    vs = r.json()["vehicles"]
                    res.vehicles_listed = len(vs)
                    real = [v for v in vs if v["sysid"] in (1, 2) and v["compid"] == 1 and v["position_enu_m"]]
                    res.notes["real_max_abs_m"] = round(max((max(abs(c) for c in v["position_enu_m"]) for v in real), default=math.nan), 1)
            t0 = time.perf_counter()
            with contextlib.suppress(Exception):
                r = client.get(f"{svc.base}/v1/conflicts", timeout=60.0)
                res.conflicts_ms = (time.perf_counter() - t0) * 1e3
                res.conflicts_status, res.conflicts_bytes = r.status_code, len(r.content)
                if r.status_code == 200:
                    res.pair_reported = pair_reported(r.json())
                    if not res.pair_reported:  # among many: ask for the real vehicles' conflicts, where the service can
                        ids = ",".join(v["id"] for v in client.get(f"{svc.base}/v1/vehicles", timeout=30.0).json()["vehicles"] if v["sysid"] in (1, 2))
                        r2 = client.get(f"{svc.base}/v1/conflicts", params={"vehicles": ids}, timeout=60.0)
                        res.pair_reported = r2.status_code == 200 and pair_reported(r2.json())
            res.stream_snapshot_bytes = _stream_snapshot(svc.base)
        finally:
            for s in senders:
                s.stop()
            if fleet is not None:
                fleet.terminate()
                with contextlib.suppress(subprocess.TimeoutExpired):
                    fleet.wait(timeout=10)
            svc.stop()
    return res


def _http_attack(client: Any, base: str, name: str, res: CaseResult) -> None:
    t0 = time.perf_counter()
    try:
        if name.startswith("conflicts-check-"):
            r = client.post(f"{base}/v1/conflicts/check", json=conflicts_check_body(int(name.rsplit("-", 1)[1])), timeout=120.0)
        elif name == "batch-200x10000":
            r = client.post(f"{base}/v1/forecasts/batch", json=batch_forecast_body(200, 10_000), timeout=120.0)
        elif name == "unknown-keys-600k":
            body = unknown_keys_body(600_000)
            res.notes["body_mb"] = round(len(body) / 1e6, 1)
            r = client.post(f"{base}/v1/forecasts", content=body, headers={"content-type": "application/json"}, timeout=120.0)
        elif name == "baseline":
            return
        else:
            raise ValueError(f"unknown case {name!r}")
        res.request_status, res.response_bytes = r.status_code, len(r.content)
    except Exception as err:  # a timeout or a dropped connection is a result too
        res.notes["request_error"] = type(err).__name__
    res.request_s = time.perf_counter() - t0


HTTP_CASES = ("baseline", "conflicts-check-2000", "conflicts-check-3000", "batch-200x10000", "unknown-keys-600k")
ALL_CASES = (*HTTP_CASES[:1], *MAVLINK_ATTACKS, *HTTP_CASES[1:])

COLUMNS = [  # header, CaseResult attribute, format spec
    ("case", "case", "<"),
    ("healthz p50 ms", "healthz_ms_p50", "<.1f"),
    ("healthz max ms", "healthz_ms_max", "<.0f"),
    ("healthz failed", "healthz_failed", "<"),
    ("vehicles", "vehicles_status", "<"),
    ("listed", "vehicles_listed", "<"),
    ("conflicts", "conflicts_status", "<"),
    ("conflicts ms", "conflicts_ms", "<.0f"),
    ("conflicts KB", "conflicts_bytes", "<.0f"),
    ("pair found", "pair_reported", "<"),
    ("stream KB", "stream_snapshot_bytes", "<.0f"),
    ("request", "request_status", "<"),
    ("request s", "request_s", "<.2f"),
    ("response MB", "response_bytes", "<.2f"),
    ("RSS MB", "rss_mb", "<.0f"),
    ("notes", "notes", "<"),
]


def _value(row: CaseResult, attr: str) -> object:
    """The value a cell shows: sizes in KB or MB, notes as k=v text; None (shown as -) when not measured."""
    v = getattr(row, attr)
    if attr in ("conflicts_bytes", "stream_snapshot_bytes"):
        v = v / 1e3 if v else None
    elif attr == "response_bytes":
        v = v / 1e6 if v else None
    elif attr == "request_status" and not v:
        return None
    if isinstance(v, float) and math.isnan(v):
        return None
    if isinstance(v, dict):
        return ", ".join(f"{k}={x}" for k, x in v.items())
    return v


def print_rows(rows: list[CaseResult]) -> None:
    """The cases' results as a Markdown table (CLI output)."""
    print_table([c[0] for c in COLUMNS], [[_value(r, a) for _, a, _ in COLUMNS] for r in rows], [c[2] for c in COLUMNS], markdown=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m trajcast.bench.hostile", description=__doc__.split("\n\n")[0])
    p.add_argument("--cases", default=",".join(ALL_CASES), help=f"comma-separated, of: {', '.join(ALL_CASES)}")
    p.add_argument("--code", type=Path, action="append", default=None, help="run the service from this checkout (repeatable: side by side)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    cases = [c.strip() for c in args.cases.split(",") if c.strip()]
    unknown = [c for c in cases if c not in ALL_CASES]
    if unknown:
        p.error(f"unknown case(s): {', '.join(unknown)}")
    codes: list[Path | None] = [c.resolve() for c in args.code] if args.code else [None]
    results: dict[str, list[CaseResult]] = {}
    for code in codes:
        label = str(code) if code else "this checkout"
        results[label] = [run_case(c, code) for c in cases]
    if args.json:
        print(json.dumps({k: [asdict(r) for r in v] for k, v in results.items()}, indent=1, default=str))
    else:
        for label, rows in results.items():
            print(f"## {label}")
            print_rows(rows)
            print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
