"""``trajcast bench live-intent``: live forecasts of undeclared smooth-turn traffic, end to end, direct
and through MAVProxy, side by side in one run.

Six ``trajcast fleet`` vehicles fly smooth turns (no declared plan, no mission) and send MAVLink over
UDP either straight to a ``trajcast serve`` or to a MAVProxy that routes them on to another (its
``--out``), as a ground station in the middle would. Every few seconds each vehicle's live forecast
10 s ahead is asked for over HTTP; 10 s later the vehicle's position as the service lists it is the
truth. Per path: how many forecasts, their intent sources, the error at 10 s (median, 90th
percentile) beside constant velocity from the listed velocity, and the share of true positions
inside the 90 % interval (all three axes at once). This is the case of issue 16 ("48 forecasts,
median 20 m, inside 0 of 48; through MAVProxy one was 36 m off").
"""

from __future__ import annotations

import contextlib
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from trajcast.bench.scale_probe import REFERENCE, START_S, FleetProcess, ServiceProcess, _stop, free_port
from trajcast.errors import ConfigError

LEAD_S = 10.0
POLL_S = 0.5
ASK_EVERY_S = 3.0
MAVPROXY = Path(sys.executable).with_name("mavproxy.py")


@dataclass
class PathRun:
    name: str
    service: ServiceProcess
    fleet: FleetProcess | None = None
    router: subprocess.Popen[bytes] | None = None
    positions: dict[str, list[tuple[float, list[float], list[float]]]] = field(default_factory=dict)  # id -> (wall, pos, vel)
    forecasts: list[dict[str, Any]] = field(default_factory=list)

    def stop(self) -> None:
        if self.fleet is not None:
            self.fleet.stop()
        if self.router is not None:
            _stop(self.router)
        self.service.stop()


def _start_router(listen_port: int, out_port: int, workdir: Path) -> subprocess.Popen[bytes]:
    if not MAVPROXY.exists():
        raise ConfigError(f"MAVProxy is not installed next to {sys.executable}")
    cmd = [sys.executable, str(MAVPROXY), f"--master=udpin:127.0.0.1:{listen_port}", f"--out=udp:127.0.0.1:{out_port}"]
    cmd += ["--non-interactive", "--no-state", "--default-modules="]
    log = (workdir / "mavproxy.log").open("wb")
    return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, cwd=workdir)


def _start(name: str, vehicles: int, via_mavproxy: bool, workdir: Path, origin: Sequence[float]) -> PathRun:
    folder = workdir / name
    folder.mkdir()
    (folder / "registry").mkdir()
    svc = ServiceProcess(name, {}).start(folder / "registry")
    run = PathRun(name, svc)
    target = svc.udp_port
    if via_mavproxy:
        target = free_port(2)  # socket.SOCK_DGRAM
        run.router = _start_router(target, svc.udp_port, folder)
    run.fleet = FleetProcess(vehicles, origin, [target], folder, 0.0)
    return run


def _poll(run: PathRun, now: float) -> None:
    for v in run.service.get("/v1/vehicles")["vehicles"]:
        if v.get("position_enu_m") is not None and v.get("velocity_enu_m_s") is not None:
            run.positions.setdefault(v["id"], []).append((now, v["position_enu_m"], v["velocity_enu_m_s"]))


def _ask(run: PathRun, now: float) -> None:
    import httpx

    for vid, track in run.positions.items():
        with contextlib.suppress(httpx.HTTPError):
            fc = run.service.get(f"/v1/vehicles/{vid}/forecast?horizon_s={LEAD_S:g}&step_s=1")
            if fc.get("positions_m") and fc.get("lower_m"):
                run.forecasts.append(
                    {
                        "id": vid,
                        "wall": now,
                        "intent": fc["intent"],
                        "pos": fc["positions_m"][-1],
                        "lo": fc["lower_m"][-1],
                        "hi": fc["upper_m"][-1],
                        "at": track[-1],
                    }
                )


def _score(run: PathRun) -> dict[str, Any]:
    errs, cv_errs, inside, intents = [], [], [], {}
    for f in run.forecasts:
        track = run.positions.get(f["id"], [])
        if not track:
            continue
        walls = np.array([w for w, _, _ in track])
        k = int(np.argmin(np.abs(walls - (f["wall"] + LEAD_S))))
        if abs(walls[k] - (f["wall"] + LEAD_S)) > POLL_S:
            continue  # no listing at that time (the run ended)
        truth = np.array(track[k][1])
        _, pos0, vel0 = f["at"]
        errs.append(float(np.linalg.norm(np.array(f["pos"]) - truth)))
        cv_errs.append(float(np.linalg.norm(np.array(pos0) + LEAD_S * np.array(vel0) - truth)))
        inside.append(bool(np.all((np.array(f["lo"]) <= truth) & (truth <= np.array(f["hi"])))))
        intents[f["intent"]] = intents.get(f["intent"], 0) + 1
    if not errs:
        return {"path": run.name, "forecasts": 0}
    return {
        "path": run.name,
        "forecasts": len(errs),
        "intents": intents,
        "median_m": statistics.median(errs),
        "p90_m": float(np.percentile(errs, 90)),
        "max_m": max(errs),
        "cv_median_m": statistics.median(cv_errs),
        "inside_90": float(np.mean(inside)),
    }


def bench_live_intent(vehicles: int = 6, seconds: float = 120.0) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="trajcast-live-intent-") as tmp:
        work = Path(tmp)
        runs = [
            _start("direct", vehicles, False, work, REFERENCE),
            _start("via-mavproxy", vehicles, True, work, (REFERENCE[0] + 0.05, REFERENCE[1], REFERENCE[2])),
        ]
        try:
            deadline = time.monotonic() + START_S
            for r in runs:
                r.service.wait_ready(deadline)
            t_end = time.monotonic() + seconds + LEAD_S
            next_ask = time.monotonic() + 5.0  # a few seconds of track first
            while time.monotonic() < t_end:
                now = time.monotonic()
                for r in runs:
                    _poll(r, now)
                if now >= next_ask and now < t_end - LEAD_S:
                    for r in runs:
                        _ask(r, now)
                    next_ask += ASK_EVERY_S
                time.sleep(max(0.0, POLL_S - (time.monotonic() - now)))
            return {"vehicles": vehicles, "seconds": seconds, "lead_s": LEAD_S, "rows": [_score(r) for r in runs]}
        finally:
            for r in runs:
                r.stop()


def print_report(report: dict[str, Any]) -> None:
    from trajcast.bench.common import print_table

    n, lead, secs = report["vehicles"], report["lead_s"], report["seconds"]
    print(f"live forecasts {lead:g} s ahead of {n} smooth-turn fleet vehicles per path, no declared plan, over {secs:g} s")
    cols = ("path", "forecasts", "intent sources", "median m", "p90 m", "max m", "constant velocity median m", "inside 90 %")
    rows = []
    for r in report["rows"]:
        if not r["forecasts"]:
            rows.append([r["path"], 0, "", float("nan"), float("nan"), float("nan"), float("nan"), float("nan")])
            continue
        intents = ", ".join(f"{k} {v}" for k, v in sorted(r["intents"].items()))
        rows.append([r["path"], r["forecasts"], intents, r["median_m"], r["p90_m"], r["max_m"], r["cv_median_m"], r["inside_90"]])
    print_table(cols, rows, ("<", ">d", "<", ">.1f", ">.1f", ">.1f", ">.1f", ">.2f"))
