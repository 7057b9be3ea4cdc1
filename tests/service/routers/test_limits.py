"""Issue 13 over real HTTP: requests past the limits are 413 naming the field; a dense conflict check
answers the worst conflicts, truncated, in bounded memory; a hostile live vehicle (real MAVLink over
UDP) is listed as invalid with its reason, its forecast is 409, and the conflict of the pair beside it
is still served in every mode."""

from __future__ import annotations

import asyncio
import socket
import threading
import time
import tracemalloc
from collections.abc import Callable, Iterator

import httpx
import pytest

from service.heavy import BusyError, HeavyWork, WorkTimeoutError
from tests.conftest import free_udp_port
from tests.service.bridge.test_bridge import REF, Vehicle, e7
from tests.service.conftest import READ_KEY, WRITE_KEY, Running

TIMEOUT = httpx.Timeout(60.0)
WAIT_S = 60.0


def spot_check(n: int, t_points: int = 2) -> dict[str, object]:
    """n trajectories hovering at one spot (within a few metres): every pair in conflict."""
    t = [float(k) for k in range(t_points)]
    return {"t_s": t, "trajectories": [{"id": f"t{k:04d}", "positions_m": [[0.001 * k, 0.0, 30.0]] * t_points} for k in range(n)]}


def post_check(s: Running, body: dict[str, object], query: str = "") -> httpx.Response:
    return httpx.post(f"{s.base}/v1/conflicts/check{query}", json=body, headers=s.headers(WRITE_KEY), timeout=TIMEOUT)


def test_conflict_check_past_the_limits_is_413_naming_the_field(serve: Callable[..., Running]) -> None:
    s = serve()
    r = post_check(s, spot_check(3000))
    assert r.status_code == 413 and r.json()["detail"].startswith("trajectories: at most 1000"), r.text
    small = serve(max_check_points_per_trajectory=10, max_check_points=100)
    r = post_check(small, spot_check(2, 11))
    assert r.status_code == 413 and r.json()["detail"].startswith("t_s: at most 10 points"), r.text
    r = post_check(small, spot_check(11, 10))
    assert r.status_code == 413 and "trajectories: 11 x 10 = 110 points" in r.json()["detail"], r.text
    assert post_check(small, spot_check(10, 10)).status_code == 200
    spec = httpx.get(f"{s.base}/openapi.json").json()["paths"]["/v1/conflicts/check"]["post"]["responses"]
    assert {"413", "503"} <= set(spec)


def test_dense_conflict_check_is_truncated_worst_first_in_bounded_memory(serve: Callable[..., Running]) -> None:
    s = serve()
    body = spot_check(1000)
    post_check(s, spot_check(50))  # warm-up
    tracemalloc.start()
    try:
        base = tracemalloc.get_traced_memory()[0]
        r = post_check(s, body)  # the server runs in a thread of this process: tracemalloc sees its allocations
        peak_mib = (tracemalloc.get_traced_memory()[1] - base) / 2**20
    finally:
        tracemalloc.stop()
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["truncated"] is True and out["total_at_least"] == 1000 * 999 // 2
    assert len(out["conflicts"]) == 1000
    keys = [(c["t_first_loss_s"], c["h_dist_cpa_m"]) for c in out["conflicts"]]
    assert keys == sorted(keys)
    assert out["conflicts"][0]["h_dist_cpa_m"] == pytest.approx(0.001, abs=1e-6)  # the nearest neighbours first
    assert peak_mib < 200.0, peak_mib  # the unbounded engine: about 1.6 GiB for these 499,500 pairs
    few = post_check(s, body, "?limit=5").json()
    assert [c["a"] + c["b"] for c in few["conflicts"]] == [c["a"] + c["b"] for c in out["conflicts"][:5]] and few["truncated"]
    assert len(post_check(s, body, "?limit=1000000").json()["conflicts"]) == 1000  # capped at max_conflicts
    assert post_check(s, body, "?limit=0").status_code == 422
    sparse = post_check(s, spot_check(3), "?limit=5").json()
    assert (sparse["truncated"], sparse["total_at_least"], len(sparse["conflicts"])) == (False, 3, 3)


def _history(n: int) -> dict[str, object]:
    t = [0.1 * k for k in range(n)]
    pos = [[0.0, 0.0, 30.0]] * n
    return {"t_s": t, "positions_m": pos, "setpoints_m": pos}


def test_batch_forecasts_past_the_limits_are_413(serve: Callable[..., Running]) -> None:
    s = serve(max_batch_output_points=1000, max_batch_history_points=50, max_response_bytes=200_000)
    one = {"vehicle_type": "paper-quadrotor", "history": _history(20), "horizon_s": 30.0, "step_s": 0.1}  # 300 points
    url = f"{s.base}/v1/forecasts/batch"
    r = httpx.post(url, json={"vehicles": [one] * 4}, headers=s.headers(READ_KEY), timeout=TIMEOUT)
    assert r.status_code == 413 and "vehicles: 80 history points in all, at most 50" in r.json()["detail"], r.text
    three = {**one, "history": _history(10)}
    r = httpx.post(url, json={"vehicles": [three] * 4}, headers=s.headers(READ_KEY), timeout=TIMEOUT)
    assert r.status_code == 413 and "vehicles: 1200 forecast points" in r.json()["detail"], r.text
    r = httpx.post(url, json={"vehicles": [three] * 3}, headers=s.headers(READ_KEY), timeout=TIMEOUT)
    assert r.status_code == 413 and "max_response_bytes" in r.json()["detail"], r.text  # 900 points of about 280 bytes
    r = httpx.post(url, json={"vehicles": [three] * 2}, headers=s.headers(READ_KEY), timeout=TIMEOUT)
    assert r.status_code == 200 and len(r.json()["forecasts"]) == 2
    r = httpx.post(f"{s.base}/v1/forecasts", json={**three, "horizon_s": 100.0}, headers=s.headers(READ_KEY), timeout=TIMEOUT)
    assert r.status_code == 413 and r.json()["detail"].startswith("horizon_s: the answer would be"), r.text


def test_heavy_work_times_out_and_holds_its_slot_until_done() -> None:
    release = threading.Event()
    heavy = HeavyWork(max_concurrent=1, timeout_s=0.05)

    def blocked() -> str:
        release.wait(WAIT_S)
        return "done"

    async def scenario() -> None:
        with pytest.raises(WorkTimeoutError, match=r"within 0\.05 s"):
            await heavy.run(blocked, "blocked work")
        with pytest.raises(BusyError):  # the timed-out thread still runs: no second one
            await heavy.run(lambda: "x")
        release.set()
        deadline = time.monotonic() + WAIT_S
        while True:
            try:
                assert await heavy.run(lambda: "again") == "again"
                break
            except BusyError:
                assert time.monotonic() < deadline, "the slot was never released"
                await asyncio.sleep(0.01)

    try:
        asyncio.run(scenario())
    finally:
        release.set()
        heavy.shutdown()
    assert heavy.timeouts == 1 and heavy.busy >= 1


# --- a hostile vehicle over real UDP ------------------------------------------------------------------------------------


@pytest.fixture
def sender() -> Iterator[socket.socket]:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    yield sock
    sock.close()


def test_hostile_live_vehicle_is_invalid_and_the_others_still_conflict(serve: Callable[..., Running], sender: socket.socket) -> None:
    port = free_udp_port()
    s = serve(mavlink=[f"udpin:127.0.0.1:{port}"], live_period_s=0.25, reference=REF)
    positions = {1: (0.0, 0.0, -30.0), 2: (20.0, 0.0, -30.0), 3: (1e38, 0.0, -30.0), 4: (float("nan"), 0.0, -30.0)}
    vehicles = {sysid: Vehicle(sysid) for sysid in positions}
    stop = threading.Event()

    def send() -> None:  # each vehicle from its own system id (one socket: one address, told apart by sysid)
        k = 0
        while not stop.is_set():
            for sysid, v in vehicles.items():
                frames = [v.local(1000 + 100 * k, positions[sysid])]
                if k % 5 == 0:
                    frames += [v.heartbeat(), v.home(e7(REF[0]), e7(REF[1]), round(REF[2] * 1000.0))]
                for f in frames:
                    sender.sendto(f, ("127.0.0.1", port))
            k += 1
            stop.wait(0.1)

    thread = threading.Thread(target=send, daemon=True)
    thread.start()
    h = s.headers(READ_KEY)
    try:
        deadline = time.monotonic() + WAIT_S
        conflicts: list[dict[str, object]] = []
        while time.monotonic() < deadline:
            r = httpx.get(f"{s.base}/v1/conflicts", headers=h, timeout=TIMEOUT)
            assert r.status_code == 200, r.text
            conflicts = r.json()["conflicts"]
            if conflicts:
                break
            time.sleep(0.2)
        assert [(c["a"].split(":")[0], c["b"].split(":")[0]) for c in conflicts] == [("1", "2")], conflicts
        for mode in ("state", "uncertainty"):
            r = httpx.get(f"{s.base}/v1/conflicts?mode={mode}", headers=h, timeout=TIMEOUT)
            assert r.status_code == 200 and len(r.json()["conflicts"]) == 1, (mode, r.text)
        listed = {v["sysid"]: v for v in httpx.get(f"{s.base}/v1/vehicles", headers=h, timeout=TIMEOUT).json()["vehicles"]}
        assert listed[1]["state"] == listed[2]["state"] == "ok" and listed[1]["invalid_reason"] is None
        for sysid in (3, 4):
            if sysid not in listed:  # a bridge that refuses the values outright never lists the vehicle: nothing to serve
                continue
            fc = httpx.get(f"{s.base}/v1/vehicles/{sysid}/forecast", headers=h, timeout=TIMEOUT)
            if listed[sysid]["position_enu_m"] is None:  # the bridge rejected every position: counted, nothing to forecast
                assert sum(listed[sysid]["rejected"].values()) > 0 and listed[sysid]["state"] == "no_position", listed[sysid]
                assert fc.status_code == 409, fc.text
                continue
            assert listed[sysid]["state"] == "invalid" and listed[sysid]["invalid_reason"], listed[sysid]
            one = httpx.get(f"{s.base}/v1/vehicles/{sysid}", headers=h, timeout=TIMEOUT).json()
            assert one["state"] == "invalid"
            assert fc.status_code == 409 and "cannot be forecast" in fc.json()["detail"], fc.text
        assert httpx.get(f"{s.base}/v1/vehicles/1/forecast?horizon_s=10", headers=h, timeout=TIMEOUT).status_code == 200
    finally:
        stop.set()
        thread.join(timeout=5)
