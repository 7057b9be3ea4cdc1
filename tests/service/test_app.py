"""The REST service through real HTTP (uvicorn on loopback): forecasts, auth, bad input, models,
conflict checks, and the live path with a simulated fleet."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.conftest import free_udp_port
from tests.service.conftest import ADMIN_KEY, FLEET_START_S, READ_KEY, WRITE_KEY, Running, start_converging_fleet
from trajcast.errors import BridgeError

TIMEOUT = httpx.Timeout(30.0)


def forecast_body(**changes: object) -> dict[str, object]:
    t = [0.0, 0.5, 1.0]
    body: dict[str, object] = {
        "vehicle_type": "paper-quadrotor",
        "history": {"t_s": t, "positions_m": [[0.0, 0.0, 10.0]] * 3, "setpoints_m": [[0.0, 0.0, 10.0]] * 3},
        "plan": {"waypoints": [{"t_s": 11.0, "position_m": [50.0, 0.0, 10.0]}]},
        "horizon_s": 20.0,
        "step_s": 2.0,
    }
    body.update(changes)
    return body


def test_health_says_whether_auth_is_on(serve: Callable[..., Running]) -> None:
    on = serve()
    assert httpx.get(f"{on.base}/healthz").json()["auth"] == "on"
    off = serve(auth=False, api_keys={})
    health = httpx.get(f"{off.base}/healthz").json()
    assert health["auth"].startswith("OFF")
    assert httpx.get(f"{off.base}/v1/vehicles").status_code == 200  # no credentials needed
    assert httpx.get(f"{on.base}/readyz").status_code == 200


def test_forecast_follows_the_plan_with_intervals_and_the_baseline(serve: Callable[..., Running]) -> None:
    s = serve()
    r = httpx.post(f"{s.base}/v1/forecasts", json=forecast_body(), headers=s.headers(READ_KEY), timeout=TIMEOUT)
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["model"] == "paper-quadrotor@1"
    assert out["t_s"] == pytest.approx([1.0 + 2.0 * k for k in range(1, 11)])
    pos = np.array(out["positions_m"])
    base = np.array(out["baseline_tracking_m"])
    assert pos.shape == base.shape == (10, 3)
    # the plan: from (0, 0, 10) at t = 1 to (50, 0, 10) at t = 11, then held
    np.testing.assert_allclose(base[:, 0], np.clip(5.0 * (np.array(out["t_s"]) - 1.0), 0, 50), atol=1e-6)
    assert abs(pos[-1, 0] - 50.0) < 1.0 and abs(pos[-1, 2] - 10.0) < 0.5  # it gets there, and stays
    assert 10.0 < pos[2, 0] < 30.0  # at t = 7 on its way
    lo, hi = np.array(out["lower_m"]), np.array(out["upper_m"])
    assert out["interval_level"] == pytest.approx(0.9)
    assert np.all(lo <= pos) and np.all(pos <= hi) and np.all(hi - lo > 0)


def test_auth_401_and_403(serve: Callable[..., Running]) -> None:
    s = serve()
    assert httpx.post(f"{s.base}/v1/forecasts", json=forecast_body()).status_code == 401
    r = httpx.get(f"{s.base}/v1/vehicles", headers={"X-API-Key": "not-a-key-0123456789"})
    assert r.status_code == 401 and "WWW-Authenticate" in r.headers
    check = {"t_s": [0.0, 1.0], "trajectories": [{"id": "a", "positions_m": [[0, 0, 0], [1, 0, 0]]}, {"id": "b", "positions_m": [[0, 0, 0], [1, 0, 0]]}]}
    assert httpx.post(f"{s.base}/v1/conflicts/check", json=check, headers=s.headers(READ_KEY)).status_code == 403
    assert httpx.post(f"{s.base}/v1/conflicts/check", json=check, headers=s.headers(WRITE_KEY)).status_code == 200
    r = httpx.post(f"{s.base}/v1/models/paper-quadrotor/activate", json={"version": 1}, headers=s.headers(WRITE_KEY))
    assert r.status_code == 403 and "trajcast.admin" in r.json()["detail"]


@pytest.mark.parametrize(
    ("changes", "status", "field"),
    [
        ({"vehicle_type": "no-such-type"}, 404, "no-such-type"),
        ({"version": 99}, 404, "version 99"),
        ({"horizon_s": 10_000.0}, 422, "horizon_s"),
        ({"step_s": -1.0}, 422, "step_s"),
        ({"history": {"t_s": [0.0, 0.0], "positions_m": [[0, 0, 0]] * 2, "setpoints_m": [[0, 0, 0]] * 2}}, 422, "t_s"),
        ({"history": {"t_s": [0.0, 1.0], "positions_m": [[0, 0, 0]], "setpoints_m": [[0, 0, 0]] * 2}}, 422, "positions_m"),
        ({"history": {"t_s": [0.0], "positions_m": [[0, 0]], "setpoints_m": [[0, 0, 0]]}}, 422, "positions_m"),
        ({"plan": {"waypoints": [{"t_s": 0.5, "position_m": [1, 2, 3]}]}}, 422, "plan"),
        ({"unknown_field": 1}, 422, "unknown_field"),
    ],
)
def test_bad_forecast_requests_name_the_field(serve: Callable[..., Running], changes: dict[str, object], status: int, field: str) -> None:
    s = serve()
    r = httpx.post(f"{s.base}/v1/forecasts", json=forecast_body(**changes), headers=s.headers(), timeout=TIMEOUT)
    assert r.status_code == status, r.text
    assert field in r.json()["detail"]


def test_non_finite_numbers_and_big_bodies_are_refused(serve: Callable[..., Running]) -> None:
    s = serve(max_request_bytes=4096)
    body = json.dumps(forecast_body()).replace("10.0]", "NaN]", 1)
    r = httpx.post(f"{s.base}/v1/forecasts", content=body, headers={**s.headers(), "content-type": "application/json"})
    assert r.status_code == 422 and "positions_m" in r.json()["detail"]
    big = forecast_body(history={"t_s": [float(k) for k in range(300)], "positions_m": [[0.0, 0.0, 10.0]] * 300, "setpoints_m": [[0.0, 0.0, 10.0]] * 300})
    r = httpx.post(f"{s.base}/v1/forecasts", json=big, headers=s.headers())
    assert r.status_code == 413 and "4096" in r.json()["detail"]


def test_batch_forecasts_match_single_ones(serve: Callable[..., Running]) -> None:
    s = serve()
    one = forecast_body()
    other = forecast_body(plan={"speed_waypoints": [{"position_m": [0.0, 40.0, 10.0], "speed_m_s": 4.0}]})
    r = httpx.post(f"{s.base}/v1/forecasts/batch", json={"vehicles": [one, other]}, headers=s.headers(), timeout=TIMEOUT)
    assert r.status_code == 200, r.text
    a, b = r.json()["forecasts"]
    single = httpx.post(f"{s.base}/v1/forecasts", json=one, headers=s.headers(), timeout=TIMEOUT).json()
    np.testing.assert_allclose(a["positions_m"], single["positions_m"], atol=1e-4)
    assert np.array(b["positions_m"])[-1, 1] == pytest.approx(40.0, abs=1.0)  # the speed waypoint, reached at t = 11
    bad = httpx.post(f"{s.base}/v1/forecasts/batch", json={"vehicles": [one, forecast_body(vehicle_type="nope")]}, headers=s.headers())
    assert bad.status_code == 404 and "vehicles[1]" in bad.json()["detail"]


def test_conflict_check_head_on(serve: Callable[..., Running]) -> None:
    s = serve()
    t = [float(k) for k in range(61)]
    a = [[-300.0 + 5.0 * k, 0.0, 30.0] for k in range(61)]
    b = [[300.0 - 5.0 * k, 10.0, 35.0] for k in range(61)]
    far = [[0.0, 5000.0, 30.0]] * 61
    body = {"t_s": t, "trajectories": [{"id": "a", "positions_m": a}, {"id": "b", "positions_m": b}, {"id": "c", "positions_m": far}]}
    r = httpx.post(f"{s.base}/v1/conflicts/check", json=body, headers=s.headers(WRITE_KEY))
    assert r.status_code == 200, r.text
    [c] = r.json()["conflicts"]
    assert (c["a"], c["b"]) == ("a", "b")
    expected = (600.0 - np.sqrt(50.0**2 - 10.0**2)) / 10.0  # closing at 10 m/s, 10 m lateral offset
    assert c["t_first_loss_s"] == pytest.approx(expected, abs=1e-6)
    assert c["t_cpa_s"] == pytest.approx(60.0, abs=1e-6) and c["h_dist_cpa_m"] == pytest.approx(10.0)
    bad = dict(body, trajectories=[{"id": "a", "positions_m": a[:10]}, {"id": "b", "positions_m": b}])
    r = httpx.post(f"{s.base}/v1/conflicts/check", json=bad, headers=s.headers(WRITE_KEY))
    assert r.status_code == 422 and "trajectory 'a'" in r.json()["detail"]
    # time stamps a hair apart would make velocities overflow: refused, naming the field
    tiny = dict(body, t_s=[k * 1e-300 for k in range(61)])
    r = httpx.post(f"{s.base}/v1/conflicts/check", json=tiny, headers=s.headers(WRITE_KEY))
    assert r.status_code == 422 and "t_s" in r.json()["detail"] and "0.001 s" in r.json()["detail"]


def test_models_list_and_activate(serve: Callable[..., Running]) -> None:
    s = serve()
    models = httpx.get(f"{s.base}/v1/models", headers=s.headers(READ_KEY)).json()["models"]
    types = {(m["vehicle_type"], m["version"]) for m in models}
    assert {("paper-quadrotor", 1), ("bebop-like", 1)} <= types
    r = httpx.post(f"{s.base}/v1/models/bebop-like/activate", json={"version": 1}, headers=s.headers(ADMIN_KEY))
    assert r.status_code == 200 and r.json()["active"] is True
    r = httpx.post(f"{s.base}/v1/models/bebop-like/activate", json={"version": 7}, headers=s.headers(ADMIN_KEY))
    assert r.status_code == 404 and "version 7" in r.json()["detail"]
    assert httpx.get(f"{s.base}/v1/models/no-such-type", headers=s.headers(READ_KEY)).status_code == 404


def test_live_vehicles_forecasts_and_conflicts_from_a_fleet(serve: Callable[..., Running], record_property: Callable[[str, object], None]) -> None:
    """The converging pair, fast-forwarded to 40 s of its 60.1 s loss of separation: the service
    sees both vehicles and reports the pair before the loss happens, with a time to loss near the
    truth; a live forecast 10 s ahead matches where the vehicle then is."""
    port = free_udp_port()
    s = serve(mavlink=[f"udpin:127.0.0.1:{port}"], live_period_s=0.5)
    skip_s, loss_s = 40.0, 60.1
    fleet = start_converging_fleet(port, skip_s)
    try:
        deadline = time.monotonic() + FLEET_START_S
        vehicles: list[dict[str, object]] = []
        while time.monotonic() < deadline:
            vehicles = httpx.get(f"{s.base}/v1/vehicles", headers=s.headers(READ_KEY)).json()["vehicles"]
            if len(vehicles) == 2 and all(v["position_enu_m"] for v in vehicles):
                break
            time.sleep(0.2)
        assert len(vehicles) == 2, (vehicles, httpx.get(f"{s.base}/metrics").text[-1500:])
        fleet_t0 = time.monotonic() - 0.5  # roughly when the fleet's clock passed skip_s (it sends at once)
        assert {v["mode"] for v in vehicles} == {"MISSION"}
        fc = httpx.get(f"{s.base}/v1/vehicles/1/forecast?horizon_s=10&step_s=1", headers=s.headers(READ_KEY), timeout=TIMEOUT)
        assert fc.status_code == 200, fc.text
        predicted_10s = np.array(fc.json()["positions_m"])[-1]
        t_fc = fc.json()["t_s"][-1]
        conflict = None
        while time.monotonic() < deadline + 20.0:
            got = httpx.get(f"{s.base}/v1/conflicts", headers=s.headers(READ_KEY)).json()["conflicts"]
            if got:
                conflict = got[0]
                seen_at = time.monotonic()
                break
            time.sleep(0.25)
        assert conflict is not None, "no conflict reported"
        true_remaining = loss_s - skip_s - (seen_at - fleet_t0)
        assert true_remaining > 0, "reported only after the loss of separation"
        timings = {"predicted_time_to_loss_s": conflict["time_to_loss_s"], "true_time_to_loss_s": true_remaining}
        assert abs(conflict["time_to_loss_s"] - true_remaining) < 3.0, (conflict, true_remaining)
        # where vehicle 1 is once the forecast's last time has come (the service clock is this
        # process's time.monotonic: the server runs in a thread of the test)
        while time.monotonic() < t_fc:
            time.sleep(0.05)
        v1 = httpx.get(f"{s.base}/v1/vehicles/1", headers=s.headers(READ_KEY)).json()
        actual = np.array(v1["position_enu_m"])
        assert v1["data_age_s"] < 0.5
        timings["forecast_10s_error_m"] = float(np.linalg.norm(predicted_10s - actual))
        for name, value in timings.items():  # in the junit XML, and printed (pytest -s or -rP)
            record_property(name, round(value, 3))
        print("e2e timings:", {k: round(v, 3) for k, v in timings.items()})
        assert np.linalg.norm(predicted_10s - actual) < 2.0, (predicted_10s, actual)
        for mode in ("state", "uncertainty"):  # straight lines see the head-on pair too; wider minima, earlier loss
            other = httpx.get(f"{s.base}/v1/conflicts?mode={mode}", headers=s.headers(READ_KEY)).json()["conflicts"]
            assert len(other) == 1, (mode, other)
        alerts: list[dict[str, object]] = []  # the tracked alert: raised after M of N cycles found the conflict
        alert_deadline = time.monotonic() + 10.0
        while not alerts and time.monotonic() < alert_deadline:
            alerts = httpx.get(f"{s.base}/v1/conflicts/alerts", headers=s.headers(READ_KEY)).json()["alerts"]
            time.sleep(0.2)
        assert [{a["a"].split(":")[0], a["b"].split(":")[0]} for a in alerts] == [{"1", "2"}], alerts
        assert alerts[0]["level"] in ("advisory", "caution", "warning")
        wider = httpx.get(f"{s.base}/v1/conflicts?mode=uncertainty", headers=s.headers(READ_KEY)).json()["conflicts"][0]
        plain = httpx.get(f"{s.base}/v1/conflicts", headers=s.headers(READ_KEY)).json()["conflicts"][0]
        assert wider["t_first_loss_s"] <= plain["t_first_loss_s"]
        # a declared plan replaces the extrapolated setpoint in the vehicle's live forecast
        now = time.monotonic()
        v2_id = next(v["id"] for v in vehicles if v["sysid"] == 2)
        v2 = httpx.get(f"{s.base}/v1/vehicles/{v2_id}", headers=s.headers(READ_KEY)).json()
        up = [v2["position_enu_m"][0], v2["position_enu_m"][1], 80.0]
        plan = {"waypoints": [{"t_s": now + 15.0, "position_m": up}]}
        assert httpx.put(f"{s.base}/v1/vehicles/{v2_id}/plan", json=plan, headers=s.headers(READ_KEY)).status_code == 403
        r = httpx.put(f"{s.base}/v1/vehicles/{v2_id}/plan", json=plan, headers=s.headers(WRITE_KEY))
        assert r.status_code == 200 and r.json()["waypoints"] == 1
        planned = httpx.get(f"{s.base}/v1/vehicles/{v2_id}/forecast?horizon_s=30&step_s=5", headers=s.headers(READ_KEY), timeout=TIMEOUT).json()
        assert np.array(planned["baseline_tracking_m"])[-1, 2] == pytest.approx(80.0, abs=1e-3)
        assert np.array(planned["positions_m"])[-1, 2] > 70.0
        assert {v["id"]: v["has_plan"] for v in httpx.get(f"{s.base}/v1/vehicles", headers=s.headers(READ_KEY)).json()["vehicles"]}[v2_id] is True
        assert httpx.delete(f"{s.base}/v1/vehicles/{v2_id}/plan", headers=s.headers(WRITE_KEY)).status_code == 204
        assert httpx.delete(f"{s.base}/v1/vehicles/{v2_id}/plan", headers=s.headers(WRITE_KEY)).status_code == 404
    finally:
        fleet.terminate()
        fleet.wait(timeout=10)


def _flight_csv(tmp_path: Path) -> bytes:
    from sim.dataset import generate
    from sim.params import load_profile

    ds = generate(load_profile("bebop-like"), 1, 20.0, seed=3, scenario="paper-field1")
    path = tmp_path / "flight.csv"
    ds.flight(0).to_csv(path)
    return path.read_bytes()


def _wait_job(s: Running, job_id: str, timeout_s: float = 180.0) -> dict[str, object]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        job = httpx.get(f"{s.base}/v1/jobs/{job_id}", headers=s.headers(READ_KEY)).json()
        if job["state"] in ("succeeded", "failed"):
            return job
        time.sleep(0.25)
    raise AssertionError(f"job {job_id} did not finish in {timeout_s} s")


def test_finetune_job_then_activate(serve: Callable[..., Running], tmp_path: Path) -> None:
    s = serve()
    url = f"{s.base}/v1/models/my-quad/finetune?base=paper-quadrotor@1&format=csv"
    csv = {"content-type": "text/csv"}
    bad = httpx.post(url, content=b"t,x\n1,2\n", headers={**s.headers(ADMIN_KEY), **csv})
    assert bad.status_code == 202
    failed = _wait_job(s, bad.json()["id"])
    assert failed["state"] == "failed" and "missing column" in str(failed["message"])
    assert httpx.get(f"{s.base}/v1/models/my-quad", headers=s.headers(READ_KEY)).status_code == 404  # nothing saved
    assert httpx.post(url, content=b"x", headers={**s.headers(WRITE_KEY), **csv}).status_code == 403
    r = httpx.post(url, content=_flight_csv(tmp_path), headers={**s.headers(ADMIN_KEY), "content-type": "application/octet-stream"})
    assert r.status_code == 202, r.text
    job = _wait_job(s, r.json()["id"])
    assert job["state"] == "succeeded", job
    assert job["result"] == "my-quad@1" and job["progress"] == 1.0
    r = httpx.post(f"{s.base}/v1/models/my-quad/activate", json={"version": 1}, headers=s.headers(ADMIN_KEY))
    assert r.status_code == 200 and r.json()["parent"] == "paper-quadrotor@1"
    fc = httpx.post(f"{s.base}/v1/forecasts", json=forecast_body(vehicle_type="my-quad"), headers=s.headers(READ_KEY), timeout=TIMEOUT)
    assert fc.status_code == 200 and fc.json()["model"] == "my-quad@1"
    assert httpx.get(f"{s.base}/v1/jobs/nope", headers=s.headers(READ_KEY)).status_code == 404


def test_finetune_on_a_recorded_flight(serve: Callable[..., Running], tmp_path: Path) -> None:
    """The bridge records the fleet's flights; a fine-tune job runs on one of them by id."""
    port = free_udp_port()
    db = tmp_path / "flights.sqlite"
    s = serve(mavlink=[f"udpin:127.0.0.1:{port}"], flights_db=db)
    fleet = subprocess.run(
        [sys.executable, "-m", "trajcast.cli", "fleet", "--scenario", "converging", "--target", f"udp:127.0.0.1:{port}", "--skip", "30", "--duration", "8"],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert fleet.returncode == 0, fleet.stderr
    from service.bridge.flightdb import list_flights

    deadline = time.monotonic() + 10.0
    flights = []
    while time.monotonic() < deadline:  # the recorder commits every 0.5 s
        flights = [f for f in list_flights(db) if f.n_samples > 100]
        if len(flights) == 2:
            break
        time.sleep(0.2)
    assert len(flights) == 2, flights
    url = f"{s.base}/v1/models/recorded-quad/finetune?base=paper-quadrotor@1&flight_id={flights[0].flight_id}"
    assert httpx.post(f"{s.base}/v1/models/recorded-quad/finetune?flight_id=999", headers=s.headers(ADMIN_KEY)).status_code == 404
    r = httpx.post(url, headers=s.headers(ADMIN_KEY))
    assert r.status_code == 202, r.text
    job = _wait_job(s, r.json()["id"])
    assert job["state"] == "succeeded", job
    assert job["result"] == "recorded-quad@1"


def test_overload_sheds_with_503_instead_of_queueing(serve: Callable[..., Running]) -> None:
    import asyncio

    s = serve(max_concurrent_forecasts=1, batch_wait_s=0.05)

    async def burst() -> list[httpx.Response]:
        async with httpx.AsyncClient(timeout=TIMEOUT) as client:
            return list(await asyncio.gather(*(client.post(f"{s.base}/v1/forecasts", json=forecast_body(), headers=s.headers()) for _ in range(20))))

    responses = asyncio.run(burst())
    codes = [r.status_code for r in responses]
    assert set(codes) <= {200, 503}, codes
    assert 503 in codes and 200 in codes, codes
    shed = next(r for r in responses if r.status_code == 503)
    assert shed.headers.get("retry-after") == "1" and "in flight" in shed.json()["detail"]
    assert httpx.post(f"{s.base}/v1/forecasts", json=forecast_body(), headers=s.headers(), timeout=TIMEOUT).status_code == 200  # and recovers


# --- bridge settings from the service's settings ---------------------------------------------------------------
def test_vehicle_type_settings_become_bridge_rules_in_order(monkeypatch: pytest.MonkeyPatch) -> None:
    """TRAJCAST_VEHICLE_TYPES (by sysid) first, then TRAJCAST_VEHICLE_TYPE_RULES, as the bridge resolves them."""
    from service.bridge.config import TypeRule
    from service.settings import ServiceSettings

    monkeypatch.setenv("TRAJCAST_VEHICLE_TYPES", '{"7": "bebop-like"}')
    monkeypatch.setenv("TRAJCAST_VEHICLE_TYPE_RULES", '["autopilot:ardupilotmega=arducopter", "vendor_id:0x26ac=px4-x500"]')
    monkeypatch.setenv("TRAJCAST_VEHICLE_DROP_AFTER_S", "120")
    monkeypatch.setenv("TRAJCAST_MAVLINK", '["udpin:127.0.0.1:14550"]')
    bs = ServiceSettings(auth=False).bridge_settings()
    assert bs.type_map.rules == (TypeRule("bebop-like", sysid=7), TypeRule("arducopter", autopilot=3), TypeRule("px4-x500", vendor_id=0x26AC))
    assert bs.type_map.needs_autopilot_version
    assert bs.drop_after_s == 120.0
    assert bs.type_map.resolve(7, 2, 3, float("nan"), float("nan")) == "bebop-like"
    assert bs.type_map.resolve(8, 2, 3, float("nan"), float("nan")) == "arducopter"


@pytest.mark.parametrize(
    ("field", "value", "says"),
    [
        ("vehicle_type_rules", ["autopilot:nonsense=x"], "unknown autopilot"),
        ("vehicle_type_rules", ["mav_type:quadrotor=Not A Name"], "invalid vehicle type name"),
        ("vehicle_types", {0: "bebop-like"}, "system id must be in 1..255"),
        ("vehicle_types", {7: "Bad Name"}, "invalid vehicle type name"),
        ("vehicle_drop_after_s", 2.0, "greater than 3"),
    ],
)
def test_bad_vehicle_settings_name_the_field(field: str, value: object, says: str) -> None:
    from pydantic import ValidationError

    from service.settings import ServiceSettings

    with pytest.raises(ValidationError) as info:
        ServiceSettings(auth=False, **{field: value})  # type: ignore[arg-type]
    text = str(info.value)
    assert field in text and says in text


@pytest.mark.parametrize(
    ("options", "settings", "option", "setting"),
    [
        (["--listen", "tcp:1.2.3.4:5"], {"mavlink": ["tcp:1.2.3.4:5"]}, "--listen", "mavlink"),
        (["--vehicle-type", "autopilot:nonsense=x"], {"vehicle_type_rules": ["autopilot:nonsense=x"]}, "--vehicle-type", "vehicle_type_rules"),
        (["--reference", "91,0,0"], {"reference": (91.0, 0.0, 0.0)}, "--reference", "reference"),
        (["--signing", "require"], {"mavlink_signing_mode": "require"}, "--signing", "mavlink_signing_mode"),
        (
            ["--signing", "verify", "--signing-key", "7=hex:abcd"],
            {"mavlink_signing_mode": "verify", "mavlink_signing_keys": {"7": "hex:abcd"}},
            "--signing-key",
            "mavlink_signing_keys",
        ),
        (
            ["--signing", "verify", "--signing-key", "udpin:127.0.0.1:9=passphrase:x"],
            {"mavlink_signing_mode": "verify", "mavlink_signing_keys": {"udpin:127.0.0.1:9": "passphrase:x"}},
            "--signing-key",
            "mavlink_signing_keys",
        ),
    ],
)
def test_trajcast_bridge_and_the_service_refuse_a_bridge_value_alike(options: list[str], settings: dict[str, object], option: str, setting: str) -> None:
    """One constructor, BridgeSettings.from_values, behind both: the same check and text, each naming
    the value as it is given (the option, the setting)."""
    from pydantic import ValidationError

    from service.settings import ServiceSettings
    from trajcast.cli import build_parser
    from trajcast.cli.live import bridge_settings_from_args

    with pytest.raises(BridgeError) as cli:
        bridge_settings_from_args(build_parser().parse_args(["bridge", "--no-record", *options]))
    with pytest.raises(ValidationError) as service:
        ServiceSettings(auth=False, **settings)  # type: ignore[arg-type]
    (error,) = service.value.errors()
    name, _, reason = str(cli.value).partition(": ")
    assert name.startswith(option) and error["loc"] == (setting,) and error["msg"] == f"Value error, {reason}"
