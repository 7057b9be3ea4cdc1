"""The service under every hostile MAVLink sender of issue 13 at once, beside a real fleet: real
frames built by pymavlink over UDP to a running service (uvicorn, the bridge, the live cycle).

What must hold: the service keeps answering, the shared frame is the real vehicles' (not a
spoofer's), nothing non-finite or absurd is listed, the hostile vehicles are refused or marked
invalid with a reason, the real pair's conflict is still reported and the stream still flows."""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from typing import Any

import httpx
import pytest
from websockets.sync.client import connect

from tests.conftest import free_udp_port
from tests.service.conftest import FLEET_START_S, READ_KEY, Running, start_converging_fleet
from trajcast.bench import hostile as H  # noqa: N812

TIMEOUT = httpx.Timeout(10.0)


def _get(s: Running, path: str, **params: Any) -> httpx.Response:
    return httpx.get(f"{s.base}{path}", params=params, headers=s.headers(READ_KEY), timeout=TIMEOUT)


def _wait(what: str, check: Callable[[], Any], timeout_s: float) -> Any:
    deadline = time.monotonic() + timeout_s
    last: Any = None
    while time.monotonic() < deadline:
        last = check()
        if last:
            return last
        time.sleep(0.25)
    raise AssertionError(f"timed out waiting for {what}: {last}")


def _real(vehicles: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [v for v in vehicles if v["sysid"] in (1, 2) and v["compid"] == 1 and v["position_enu_m"]]


def test_the_fleet_keeps_its_conflict_under_every_hostile_sender(serve: Callable[..., Running]) -> None:
    port = free_udp_port()
    s = serve(mavlink=[f"udpin:127.0.0.1:{port}"], live_period_s=0.5)
    target = ("127.0.0.1", port)
    senders: list[H.Sender] = []
    fleet = None
    try:
        # before the shared frame is chosen: a home out of range from system id 0, a home at 0/0
        senders += [H.Sender(target, make()).start() for make in (H.spoof_home_out_of_range, H.spoof_home_zero)]
        time.sleep(1.0)
        assert _get(s, "/v1/vehicles").status_code == 200  # the first read: no frame from either
        fleet = start_converging_fleet(port, 45.0)
        _wait("the real pair", lambda: len(_real(_get(s, "/v1/vehicles").json()["vehicles"])) == 2, FLEET_START_S)
        late = (H.nan_position, H.nan_wind, H.huge_position, H.deep_altitude, H.time_backwards, H.id_flood, H.crowd)
        by_attack = {make.__name__: H.Sender(target, make()).start() for make in late}
        senders += by_attack.values()
        flood_address = by_attack["id_flood"].addresses[0]
        time.sleep(4.0)

        # still answering
        for path in ("/healthz", "/readyz", "/v1/vehicles"):
            assert _get(s, path).status_code == 200, path
        vehicles = _get(s, "/v1/vehicles").json()["vehicles"]
        by_sysid: dict[int, list[dict[str, Any]]] = {}
        for v in vehicles:
            by_sysid.setdefault(v["sysid"], []).append(v)
        # nothing non-finite or absurd is listed as a position (JSON null is "unknown")
        for v in vehicles:
            for key in ("position_enu_m", "velocity_enu_m_s", "setpoint_enu_m", "wind_enu_m_s"):
                vec = v.get(key)
                if vec is not None:
                    assert all(c is not None and math.isfinite(c) and abs(c) < 1e6 for c in vec), (v["id"], key, vec)
        # the frame is the real vehicles': they are where the scenario flies them (the frame origin is
        # vehicle 1's home; they fly within 700 m of it), and the stream names that reference
        real = _real(vehicles)
        assert len(real) == 2
        assert all(max(abs(c) for c in v["position_enu_m"]) < 1000.0 for v in real), real
        # system id 0 is no vehicle; the 8,160 identities from one port are bounded
        assert 0 not in by_sysid
        assert len(vehicles) <= s.settings.mavlink_max_vehicles
        from_flood = [v for v in vehicles if v["address"] == flood_address]
        assert 0 < len(from_flood) <= s.settings.mavlink_max_vehicles_per_source
        # the vehicles that cannot be forecast are marked, with the reason, and have no forecast
        for name in ("nan_position", "huge_position", "deep_altitude"):  # rejected at the edge, or refused by the live cycle
            (v,) = [v for v in vehicles if v["address"] == by_attack[name].addresses[0]]
            assert v["position_enu_m"] is None or v["state"] == "invalid", (name, v)
            assert (v["state"] == "no_position" and v["no_position_reason"]) or v["invalid_reason"], (name, v)
        metrics = httpx.get(f"{s.base}/metrics", timeout=TIMEOUT).text
        rejected = {
            line.split('reason="')[1].split('"')[0]: float(line.rsplit(" ", 1)[1])
            for line in metrics.splitlines()
            if line.startswith("trajcast_mavlink_rejected_total{")
        }
        assert rejected.get("non_finite", 0) > 0 and rejected.get("out_of_range", 0) > 0, rejected
        assert rejected.get("bad_sysid", 0) > 0, rejected
        # and per vehicle: the NaN vehicle's own count, in its listing and in /metrics
        (nan_vehicle,) = [v for v in vehicles if v["address"] == by_attack["nan_position"].addresses[0]]
        assert nan_vehicle["rejected"].get("non_finite", 0) > 0, nan_vehicle
        per_vehicle = [line for line in metrics.splitlines() if line.startswith("trajcast_mavlink_vehicle_rejected{")]
        assert any(f'vehicle="{nan_vehicle["id"]}"' in line and 'reason="non_finite"' in line for line in per_vehicle), per_vehicle[:5]

        # the real pair's conflict is still reported: among the crowd's own, asked for by vehicle
        ids = ",".join(v["id"] for v in real)
        conflicts = _wait("the real pair's conflict", lambda: H.pair_reported(_get(s, "/v1/conflicts", vehicles=ids).json()), 20.0)
        assert conflicts
        everything = _get(s, "/v1/conflicts").json()
        assert everything["truncated"] is True and len(everything["conflicts"]) <= s.settings.max_conflicts
        # the stream still flows, with the real pair and the real frame
        with connect(s.base.replace("http://", "ws://") + f"/v1/stream?api_key={READ_KEY}&vehicles=1,2", open_timeout=10) as ws:
            snap = _wait("a frame with the pair", lambda: (m := json.loads(ws.recv(timeout=10))).get("type") == "frame" and len(m["vehicles"]) == 2 and m, 20.0)
        ref = snap["reference"]
        assert ref["lat_deg"] == pytest.approx(H.REFERENCE[0], abs=1e-4) and ref["lon_deg"] == pytest.approx(H.REFERENCE[1], abs=1e-4)
    finally:
        for sender in senders:
            sender.stop()
        if fleet is not None:
            fleet.terminate()
            fleet.wait(timeout=10)
