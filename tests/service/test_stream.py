"""GET /v1/stream: the message building and the filters on hand-made live snapshots, the hub's bounded
per-client slot, and the real stream over uvicorn with a real WebSocket client (``websockets``): auth,
idle ticks without a bridge, a simulated fleet (states, tracks, forecasts, the converging pair's alert,
filters, subscribe, each client's picture rebuilt from full then delta frames), and slow clients
(latest wins, skipped counted, converging again, dropped on a send timeout). What views take from a
frame and the deltas between frames are tested in tests/service/stream/test_views.py."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import jwt
import numpy as np
import pytest
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import rsa
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

from service.bridge.view import LinkState, VehicleInfo
from service.conflicts.alerts import AlertLevel
from service.conflicts.engine import Conflict
from service.forecast import Forecast
from service.live.conflicts import LiveConflict
from service.live.cycle import tracked_alerts
from service.live.forecasts import LiveSnapshot
from service.live.plans import DeclaredPlan, PlanStore
from service.schemas.stream import AuthMessage, StreamFilter, StreamInputError, SubscribeMessage, filter_from_query, parse_client_message
from service.stream.frames import TRACK_MAX_POINTS, TRACK_S, StreamFrame
from service.stream.hub import CONTROL_QUEUE, HubFullError, StreamHub
from service.stream.mirror import StreamMirror
from service.stream.views import message_for
from sim.fleet.px4 import LandedState
from sim.frames import GeoReference
from tests.conftest import free_udp_port
from tests.service.conftest import FLEET_START_S, READ_KEY, WRITE_KEY, Running, start_converging_fleet

RECV_S = 10.0  # every receive waits at most this long
AUDIENCE = "trajcast-api"


# ------------------------------------------------------------------------------------------ helpers


def vehicle(uid: str, sysid: int, pos: tuple[float, float, float] | None, **changes: Any) -> VehicleInfo:
    values: dict[str, Any] = {
        "uid": uid,
        "sysid": sysid,
        "compid": 1,
        "address": "127.0.0.1:5000",
        "vehicle_type": "paper-quadrotor",
        "link_state": LinkState.LIVE,
        "armed": True,
        "mode": "MISSION",
        "landed_state": LandedState.IN_AIR,
        "mav_type": 2,
        "autopilot": 12,
        "position_enu_m": pos,
        "velocity_enu_m_s": (1.0, 0.0, 0.0) if pos is not None else None,
        "position_t_s": 100.0 if pos is not None else None,
        "setpoint_enu_m": (float("nan"), 0.0, 0.0),
        "setpoint_velocity_enu_m_s": None,
        "setpoint_yaw_rad": None,
        "wind_enu_m_s": None,
        "last_heartbeat_age_s": 0.1,
        "data_age_s": 0.0123456,
        "messages": 10,
        "reboots": 0,
        "out_of_order": 0,
        "position_source": "local",
    }
    values.update(changes)
    return VehicleInfo(**values)


def forecast(start: tuple[float, float, float], vel: tuple[float, float, float], t0: float = 100.0, n: int = 5) -> Forecast:
    t = t0 + np.arange(1, n + 1, dtype=float)
    pos = np.array(start) + np.outer(t - t0, vel)
    return Forecast(t_s=t, pos_m=pos, half_width_m=np.full((n, 3), 0.123456), setpoint_m=pos.copy(), model="paper-quadrotor@1", level=0.9)


def conflict(a: str, b: str, ttl: float, alert: AlertLevel) -> LiveConflict:
    c = Conflict(0, 1, 100.0 + ttl, 100.0 + ttl + 5.0, 100.0 + ttl + 2.0, 12.3456, 0.5, 50.0, 15.0)
    return LiveConflict(a, b, c, ttl, alert)


def hand_made_snapshot() -> LiveSnapshot:
    """Three vehicles: A at the origin flying east, B at (1000, 0) flying west (its forecast reaches
    x = 995), C without a position; A and B in conflict."""
    a = vehicle("1:1@127.0.0.1:5001", 1, (0.0, 0.0, 10.00049))
    b = vehicle("2:1@127.0.0.1:5002", 2, (1000.0, 0.0, 10.0), setpoint_enu_m=(990.0, 0.0, 10.0))
    c = vehicle("3:1@127.0.0.1:5003", 3, None, link_state=LinkState.NO_HEARTBEAT)
    fa = forecast((0.0, 0.0, 10.0), (1.0, 0.0, 0.0))
    fa.pos_m[2, 1] = np.nan  # a model gone wrong must not put NaN in the message
    fb = forecast((1000.0, 0.0, 10.0), (-1.0, 0.0, 0.0))
    return LiveSnapshot(t_s=100.0, forecasts={a.uid: fa, b.uid: fb}, vehicles=[a, b, c])


def strict_json(text: str) -> dict[str, Any]:
    def no_constant(name: str) -> None:
        raise AssertionError(f"{name} in a stream message")

    return json.loads(text, parse_constant=no_constant)


def full_frame(frame: StreamFrame, flt: StreamFilter = StreamFilter(), skipped: int = 0) -> dict[str, Any]:
    """The frame message a new client with this view gets."""
    return strict_json(message_for(frame, flt, None, skipped)[0])


def view_of(frame: StreamFrame, flt: StreamFilter = StreamFilter()) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """What a new client with this view holds after its first frame: each vehicle (its identity and
    position, merged with its detail when it has one), in the cycle's order, and the alerts."""
    mirror = StreamMirror()
    mirror.apply(full_frame(frame, flt))
    vehicles = [{**{k: v for k, v in m.items() if k != "detail"}, **(m["detail"] or {})} for m in mirror.vehicles.values()]
    return vehicles, list(mirror.alerts.values())


def ws_url(s: Running, query: str = "") -> str:
    return s.base.replace("http://", "ws://") + "/v1/stream" + (f"?{query}" if query else "")


def recv(ws: ClientConnection, timeout: float = RECV_S) -> dict[str, Any]:
    return strict_json(str(ws.recv(timeout=timeout)))


def next_of(ws: ClientConnection, kind: str, timeout: float = RECV_S, limit: int = 2000) -> dict[str, Any]:
    """The next message of a type (others are read and passed over)."""
    for _ in range(limit):
        message = recv(ws, timeout)
        if message["type"] == kind:
            return message
    raise AssertionError(f"no {kind!r} message in {limit} messages")


def next_frame(ws: ClientConnection, mirror: StreamMirror, timeout: float = RECV_S) -> dict[str, Any]:
    """The next frame message, applied to the client's mirror."""
    msg = next_of(ws, "frame", timeout)
    mirror.apply(msg)
    return msg


def closed_with(ws: ClientConnection, timeout: float = RECV_S) -> tuple[int | None, str]:
    """Read until the server closes; its close code and reason."""
    for _ in range(1000):
        try:
            ws.recv(timeout=timeout)
        except ConnectionClosed as err:
            return (err.rcvd.code, err.rcvd.reason) if err.rcvd is not None else (None, "")
    raise AssertionError("the server did not close the connection")


def hub_of(s: Running) -> StreamHub:
    hub = s.server.config.app.state.services.stream
    assert isinstance(hub, StreamHub)
    return hub


def wait_until(condition: Callable[[], bool], timeout_s: float, what: str, step_s: float = 0.05) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(step_s)


@contextlib.contextmanager
def converging_fleet(port: int) -> Iterator[None]:
    """The converging pair, fast-forwarded to 40 s (loss of separation at 60.1 s), sending to port."""
    proc = start_converging_fleet(port, 40.0)
    try:
        yield
    finally:
        proc.terminate()
        proc.wait(timeout=10)


# ----------------------------------------------------------------------------- filters and messages


def test_query_and_subscribe_parsing_names_the_field() -> None:
    flt = filter_from_query({"vehicles": ["1, 2:1@127.0.0.1:5", "3"], "area": ["-10,-20.5,10,20"]})
    assert flt == StreamFilter(frozenset({"1", "2:1@127.0.0.1:5", "3"}), (-10.0, -20.5, 10.0, 20.0))
    assert filter_from_query({}) == StreamFilter()
    view = filter_from_query({"m_per_px": ["2.5"], "max_detail": ["7"], "selected": ["1,4:1@x"]})
    assert (view.m_per_px, view.max_detail, view.selected) == (2.5, 7, frozenset({"1", "4:1@x"}))
    for query, field in [
        ({"vehicles": [""]}, "vehicles"),
        ({"vehicles": [",,"]}, "vehicles"),
        ({"area": ["1,2,3"]}, "area"),
        ({"area": ["0,0,nan,1"]}, "area"),
        ({"area": ["0,0,x,1"]}, "area"),
        ({"area": ["5,0,1,1"]}, "area"),
        ({"area": ["0,0,1,1", "0,0,2,2"]}, "area"),
        ({"m_per_px": ["0"]}, "m_per_px"),
        ({"m_per_px": ["inf"]}, "m_per_px"),
        ({"m_per_px": ["1", "2"]}, "m_per_px"),
        ({"max_detail": ["-1"]}, "max_detail"),
        ({"max_detail": ["1.5"]}, "max_detail"),
        ({"selected": [",".join(str(k) for k in range(17))]}, "selected"),
    ]:
        with pytest.raises(StreamInputError, match=f"^{field}"):
            filter_from_query(query)

    current = StreamFilter(frozenset({"1"}), (0.0, 0.0, 1.0, 1.0))
    msg = parse_client_message('{"type": "subscribe", "vehicles": ["2", 3]}', current)
    assert isinstance(msg, SubscribeMessage) and msg.filter == StreamFilter(frozenset({"2", "3"}), current.area_enu_m)  # area kept
    msg = parse_client_message('{"type": "subscribe", "vehicles": null, "area_enu_m": null}', current)
    assert isinstance(msg, SubscribeMessage) and msg.filter == StreamFilter()
    msg = parse_client_message('{"type": "subscribe", "m_per_px": 0.5, "max_detail": 3, "selected": ["2"]}', current)
    assert isinstance(msg, SubscribeMessage) and msg.filter == StreamFilter(current.vehicles, current.area_enu_m, 0.5, 3, frozenset({"2"}))
    msg = parse_client_message('{"type": "subscribe", "m_per_px": null, "selected": null}', msg.filter)
    assert isinstance(msg, SubscribeMessage) and (msg.filter.m_per_px, msg.filter.max_detail, msg.filter.selected) == (None, 3, frozenset())
    assert parse_client_message('{"type": "auth", "token": " k "}') == AuthMessage("k")
    for text, field in [
        ("not json", "message"),
        ("[1]", "message"),
        (None, "message"),
        ('{"type": "subscrib"}', "type"),
        ('{"type": "subscribe", "area": [0, 0, 1, 1]}', "subscribe: unknown field 'area'"),
        ('{"type": "subscribe", "area_enu_m": [0, 0, 1]}', "area_enu_m"),
        ('{"type": "subscribe", "area_enu_m": "0,0,1,1"}', "area_enu_m"),
        ('{"type": "subscribe", "area_enu_m": [0, 0, true, 1]}', r"area_enu_m\[2\]"),
        ('{"type": "subscribe", "vehicles": "1"}', "vehicles"),
        ('{"type": "subscribe", "vehicles": [{"id": 1}]}', r"vehicles\[0\]"),
        ('{"type": "auth", "token": ""}', "token"),
        ('{"type": "subscribe", "m_per_px": -1}', "m_per_px"),
        ('{"type": "subscribe", "m_per_px": "near"}', "m_per_px"),
        ('{"type": "subscribe", "max_detail": 1001}', "max_detail"),
        ('{"type": "subscribe", "max_detail": true}', "max_detail"),
        ('{"type": "subscribe", "selected": "1"}', "selected"),
        ('{"type": "subscribe", "selected": [[1]]}', r"selected\[0\]"),
    ]:
        with pytest.raises(StreamInputError, match=f"^{field}"):
            parse_client_message(text)


def test_snapshot_message_from_a_hand_made_cycle() -> None:
    snap = hand_made_snapshot()
    a, b, c = (v.uid for v in snap.vehicles)
    plans = PlanStore()
    plans.put(b, DeclaredPlan(np.array([110.0, 120.0]), np.array([[900.0, 0.0, 10.0], [800.0, 0.0, 20.0]]), None))
    found = [conflict(a, b, 12.0, AlertLevel.WARNING), conflict(a, c, 70.0, AlertLevel.NONE)]
    hub = StreamHub()
    reference = GeoReference(47.397742, 8.545594, 488.0)
    frame = hub.build(snap, tracked_alerts(found, {}), plans, reference, force=True)
    assert frame is not None
    msg = full_frame(frame, skipped=3)
    assert {k: msg[k] for k in ("type", "seq", "t_s", "skipped", "full", "q_m")} == {
        "type": "frame",
        "seq": 1,
        "t_s": 100.0,
        "skipped": 3,
        "full": True,
        "q_m": None,
    }
    assert msg["reference"] == {"lat_deg": 47.397742, "lon_deg": 8.545594, "alt_m": 488.0, "alt_wgs84_m": None}
    assert [row[1:] for row in msg["vehicles"]] == [[a, 1, "live", "ok"], [b, 2, "live", "ok"], [c, 3, "no_heartbeat", "ok"]]
    keys = [row[0] for row in msg["vehicles"]]
    assert msg["positions"] == [[keys[0], 0.0, 0.0, 10.0, 90], [keys[1], 1000.0, 0.0, 10.0, 90], [keys[2], None, None, None, None]]  # mm; heading east
    assert (msg["removed"], msg["details_removed"], msg["alerts_removed"]) == ([], [], [])
    va, vb, vc = msg["details"]  # no zoom, three vehicles: every one in full
    assert [va["k"], vb["k"], vc["k"]] == keys
    expected_keys = {"k", "id", "sysid", "vehicle_type", "link_state", "mode", "armed", "landed_state", "position_enu_m", "velocity_enu_m_s", "setpoint_enu_m"}
    assert expected_keys | {"data_age_s", "state", "invalid_reason", "position_geo", "track_enu_m", "track_t_s", "plan", "forecast", "conformance"} == set(va)
    lat, lon, _ = reference.to_geodetic([0.0, 0.0, 10.0])
    assert va["position_geo"] == {"lat_deg": round(float(lat), 7), "lng_deg": round(float(lon), 7), "alt_amsl_m": 498.0, "alt_wgs84_m": None}
    assert (va["id"], va["sysid"], va["link_state"], va["mode"], va["armed"], va["landed_state"]) == (a, 1, "live", "MISSION", True, "in_air")
    assert va["position_enu_m"] == [0.0, 0.0, 10.0]  # mm
    assert va["setpoint_enu_m"] is None  # not finite
    assert vb["setpoint_enu_m"] == [990.0, 0.0, 10.0]
    assert va["data_age_s"] == 0.012
    assert va["track_enu_m"] == [[0.0, 0.0, 10.0]]
    assert len(va["track_t_s"]) == 1 and va["track_t_s"][0] <= 100.0  # when the position was measured
    assert va["plan"] is None
    assert vb["plan"] == {"t_s": [110.0, 120.0], "positions_m": [[900.0, 0.0, 10.0], [800.0, 0.0, 20.0]]}
    fa = va["forecast"]
    assert fa["model"] == "paper-quadrotor@1" and fa["level"] == 0.9
    assert fa["t_s"] == [101.0, 102.0, 103.0, 104.0, 105.0]  # absolute, on the service clock
    assert fa["positions_m"][2] == [3.0, None, 10.0]  # NaN -> null
    assert fa["half_width_m"][0] == [0.12, 0.12, 0.12]  # cm
    assert (vc["link_state"], vc["position_enu_m"], vc["velocity_enu_m_s"], vc["forecast"], vc["track_enu_m"]) == ("no_heartbeat", None, None, None, [])
    assert vc["position_geo"] is None
    # the raw NONE pair is left out; the warning is there with its geometry
    [alert] = msg["alerts"]
    assert alert == {
        "id": f"{a}|{b}",
        "a": a,
        "b": b,
        "level": "warning",
        "t_first_loss_s": 112.0,
        "t_last_loss_s": 117.0,
        "time_to_loss_s": 12.0,
        "t_cpa_s": 114.0,
        "h_dist_cpa_m": 12.35,
        "v_dist_cpa_m": 0.5,
        "h_sep_m": 50.0,
        "v_sep_m": 15.0,
    }
    # no clients: tracks go on, no message is built
    assert StreamHub().build(snap) is None


def test_an_invalid_vehicle_is_shown_with_its_reason_and_no_forecast() -> None:
    """A vehicle the live cycle could not forecast (or the bridge judged) is in the message, state invalid, reason given."""
    snap = hand_made_snapshot()
    a, b, c = (v.uid for v in snap.vehicles)
    hostile = vehicle("4:1@127.0.0.1:5004", 4, (float("nan"), 1e38, 10.0))
    judged = vehicle("5:1@127.0.0.1:5005", 5, (0.0, 0.0, 10.0), invalid_reason="LOCAL_POSITION_NED.x: not finite")
    snap.vehicles += [hostile, judged]
    snap.errors[hostile.uid] = "position_enu_m: non-finite value"
    snap.errors[b] = "forecast: moves faster than 150 m/s"  # its forecast is left out although the snapshot has one
    frame = StreamHub().build(snap, (), None, None, force=True)
    assert frame is not None
    got = {v["id"]: v for v in view_of(frame)[0]}
    assert (got[a]["state"], got[a]["invalid_reason"]) == ("ok", None) and got[a]["forecast"] is not None
    assert (got[b]["state"], got[b]["invalid_reason"], got[b]["forecast"]) == ("invalid", "forecast: moves faster than 150 m/s", None)
    assert (got[hostile.uid]["state"], got[hostile.uid]["position_enu_m"]) == ("invalid", None)
    assert got[hostile.uid]["invalid_reason"] == "position_enu_m: non-finite value"
    assert (got[judged.uid]["state"], got[judged.uid]["invalid_reason"]) == ("invalid", "LOCAL_POSITION_NED.x: not finite")
    assert got[c]["state"] == "ok"


def test_tracked_level_wins_over_the_raw_one() -> None:
    levels = {("x", "y"): AlertLevel.CAUTION, ("x", "z"): AlertLevel.NONE}
    found = [conflict("x", "y", 5.0, AlertLevel.WARNING), conflict("x", "z", 20.0, AlertLevel.CAUTION), conflict("y", "z", 90.0, AlertLevel.NONE)]
    got = [(c.a, c.b, level) for c, level in tracked_alerts(found, levels)]
    assert got == [("x", "y", AlertLevel.CAUTION), ("x", "z", AlertLevel.CAUTION)]  # not tracked yet: the raw level


def test_filters_by_vehicle_and_by_area() -> None:
    snap = hand_made_snapshot()
    a, b, c = (v.uid for v in snap.vehicles)
    hub = StreamHub()
    frame = hub.build(snap, [(conflict(a, b, 10.0, AlertLevel.WARNING), AlertLevel.WARNING)], force=True)
    assert frame is not None

    def ids(flt: StreamFilter) -> tuple[list[str], list[tuple[str, str]]]:
        vehicles, alerts = view_of(frame, flt)
        return [v["id"] for v in vehicles], [(x["a"], x["b"]) for x in alerts]

    assert ids(StreamFilter()) == ([a, b, c], [(a, b)])
    assert ids(StreamFilter(vehicles=frozenset({"1"}))) == ([a], [(a, b)])  # a bare system id; the alert involves it
    assert ids(StreamFilter(vehicles=frozenset({c, "99"}))) == ([c], [])  # a full id
    assert ids(StreamFilter(vehicles=frozenset())) == ([], [])
    assert ids(StreamFilter(area_enu_m=(-1.0, -1.0, 1.0, 1.0))) == ([a], [(a, b)])  # its position
    assert ids(StreamFilter(area_enu_m=(4.5, -1.0, 6.0, 1.0))) == ([a], [(a, b)])  # its forecast's last point, x = 5
    assert ids(StreamFilter(area_enu_m=(994.0, -1.0, 996.0, 1.0))) == ([b], [(a, b)])  # B's forecast's last point
    assert ids(StreamFilter(area_enu_m=(5000.0, 5000.0, 6000.0, 6000.0))) == ([], [])  # C, without a position, is never in an area
    assert ids(StreamFilter(frozenset({"2"}), (-1.0, -1.0, 1.0, 1.0))) == ([], [])  # both filters apply
    # a vehicle's detail is serialised when some client's view needs it, and the clients' messages are
    # built in the worker thread before publishing
    only_a, only_b = hub.register(StreamFilter(vehicles=frozenset({"1"}))), hub.register(StreamFilter(area_enu_m=(994.0, -1.0, 996.0, 1.0)))
    frame = hub.build(snap)
    assert frame is not None and sorted(i for i, _ in frame._details) == [0, 1]
    built = {key[1] for key in frame.cache if key[0] == "message"}
    assert built == {only_a.filter, only_b.filter}


def test_tracks_keep_about_the_last_minute_at_one_hertz() -> None:
    hub = StreamHub()
    uid = "1:1@127.0.0.1:5001"
    lengths = []
    for k in range(300):  # 150 s of cycles every 0.5 s
        t = 1000.0 + 0.5 * k
        snap = LiveSnapshot(t_s=t, vehicles=[vehicle(uid, 1, (float(k), 0.0, 10.0), position_t_s=t - 0.05)])
        hub.build(snap)
        lengths.append(len(hub.track(uid)))
    track = hub.track(uid)
    times = [p[0] for p in track]
    assert max(lengths) <= TRACK_MAX_POINTS
    assert 55 <= len(track) <= 62, len(track)  # one point a second over 60 s
    assert times == sorted(times)  # oldest first
    assert times[-1] - times[0] <= TRACK_S
    assert all(0.9 <= d <= 1.1 for d in np.diff(times))
    assert track[-1][1] == 299.0 or track[-1][1] == 298.0
    frame = hub.build(LiveSnapshot(t_s=t, vehicles=[vehicle(uid, 1, (299.0, 0.0, 10.0), position_t_s=t - 0.05)]), force=True)
    assert frame is not None
    [v] = view_of(frame)[0]
    assert len(v["track_t_s"]) == len(v["track_enu_m"]) == len(hub.track(uid))
    assert v["track_t_s"] == [round(p[0], 3) for p in hub.track(uid)]  # the times of the positions
    hub.build(LiveSnapshot(t_s=2000.0, vehicles=[]))  # the vehicle is gone: so is its track
    assert hub.track(uid) == []


def test_a_client_that_does_not_read_holds_one_frame_and_counts_what_it_missed() -> None:
    async def run() -> None:
        hub = StreamHub(max_clients=2)
        snap = hand_made_snapshot()
        client = hub.register(StreamFilter(vehicles=frozenset({"2"})))
        other = hub.register(StreamFilter())
        with pytest.raises(HubFullError, match="too many"):
            hub.register(StreamFilter())
        for _ in range(50):
            hub.publish(hub.build(snap))
            assert client.pending_snapshots == 1
        for k in range(CONTROL_QUEUE + 10):
            client.say({"type": "error", "message": f"m{k}"})
        assert client.pending_control == CONTROL_QUEUE  # bounded too: the oldest went
        assert client.skipped == 49
        for _ in range(CONTROL_QUEUE):
            assert json.loads(await client.next_message() or "")["type"] == "error"
        msg = strict_json(await client.next_message() or "")
        assert (msg["seq"], msg["skipped"], msg["full"], [v[2] for v in msg["vehicles"]]) == (50, 49, True, [2])
        assert client.pending_snapshots == 0
        waiting = asyncio.ensure_future(client.next_message())
        await asyncio.sleep(0.01)
        assert not waiting.done()
        hub.publish(hub.build(snap))
        delta = strict_json(await asyncio.wait_for(waiting, RECV_S))
        assert (delta["seq"], delta["full"]) == (51, False)
        assert delta["vehicles"] == delta["positions"] == delta["removed"] == []  # the same cycle again: nothing moved
        hub.unregister(client)
        assert hub.clients == (other,)
        assert await client.next_message() is None  # closed: its sender ends
        hub.close()
        assert await other.next_message() is None
        with pytest.raises(HubFullError):
            hub.register(StreamFilter())

    asyncio.run(run())


# ------------------------------------------------------------------------------------------ auth


def _jwks(tmp_path: Path) -> tuple[Path, Callable[..., str]]:
    private = rsa.generate_private_key(public_exponent=65537, key_size=2048)
    jwk = jwt.algorithms.RSAAlgorithm.to_jwk(private.public_key(), as_dict=True)
    jwk.update(kid="k1", use="sig", alg="RS256")
    path = tmp_path / "jwks.json"
    path.write_text(json.dumps({"keys": [jwk]}))
    pem = private.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())

    def token(scope: str = "trajcast.read") -> str:
        now = int(time.time())
        return jwt.encode({"sub": "pilot-7", "aud": AUDIENCE, "exp": now + 300, "scope": scope}, pem, algorithm="RS256", headers={"kid": "k1"})

    return path, token


def test_stream_authentication(serve: Callable[..., Running], tmp_path: Path) -> None:
    jwks_file, token = _jwks(tmp_path)
    s = serve(jwks_file=jwks_file, jwt_audience=AUDIENCE)
    forged = token().rsplit(".", 1)[0] + "." + token("trajcast.admin").rsplit(".", 1)[1]  # another token's signature
    refused = [
        ("", None, "missing credentials"),  # nothing within the wait
        ("", {"type": "subscribe", "vehicles": ["1"]}, "first message must be"),
        ("", {"type": "auth", "token": "not-a-key-0123456789"}, "invalid API key"),
        ("api_key=not-a-key-0123456789", None, "invalid API key"),
        (f"access_token={forged}", None, "bad signature"),
        (f"access_token={token(scope='trajcast.other')}", None, "missing scope trajcast.read"),
        (f"api_key={READ_KEY}&access_token={token()}", None, "not both"),
    ]
    for query, first, reason in refused:
        with connect(ws_url(s, query)) as ws:
            if first is not None:
                ws.send(json.dumps(first))
            code, why = closed_with(ws)
        assert code == 1008, (query, code, why)
        assert reason in why, (query, why)
    accepted: list[tuple[str, dict[str, Any] | None, dict[str, str] | None, str]] = [
        (f"api_key={READ_KEY}", None, None, "api-key"),
        ("", {"type": "auth", "token": WRITE_KEY}, None, "api-key"),  # an API key in the first message
        ("", None, {"X-API-Key": READ_KEY}, "api-key"),
        (f"access_token={token()}", None, None, "jwt"),
        ("", {"type": "auth", "token": token("trajcast.admin")}, None, "jwt"),
    ]
    for query, first, headers, method in accepted:
        with connect(ws_url(s, query), additional_headers=headers) as ws:
            if first is not None:
                ws.send(json.dumps(first))
            hello = recv(ws)
            assert hello["type"] == "hello" and hello["auth"] == method, (query, hello)
            assert next_of(ws, "frame")["vehicles"] == []
    # bad filters: closed, the reason naming the parameter
    bad = [("vehicles=", "vehicles"), ("area=1,2,3", "area"), ("area=0,0,1,1&area=0,0,2,2", "area"), ("m_per_px=-2", "m_per_px"), ("selected=", "selected")]
    for query, field in bad:
        with connect(ws_url(s, f"{query}&api_key={READ_KEY}")) as ws:
            code, why = closed_with(ws)
        assert code == 1008 and why.startswith(field), (query, code, why)


def test_auth_off_no_bridge_snapshots_every_second_and_the_client_cap(serve: Callable[..., Running]) -> None:
    s = serve(auth=False, api_keys={}, stream_max_clients=2)
    with connect(ws_url(s)) as ws, connect(ws_url(s)) as second:
        hello = recv(ws)
        view = {"vehicles": None, "area_enu_m": None, "m_per_px": None, "max_detail": 100, "selected": []}
        assert hello == {"type": "hello", "auth": "off", "period_s": 1.0, "version": hello["version"], "track_s": TRACK_S, **view}
        assert recv(second)["type"] == "hello"
        with connect(ws_url(s)) as third:
            code, why = closed_with(third)
        assert code == 1013 and "too many" in why
        snaps = [next_of(ws, "frame") for _ in range(4)]
        seqs, times = [m["seq"] for m in snaps], [m["t_s"] for m in snaps]
        assert all(b > a for a, b in itertools.pairwise(seqs)), seqs
        assert all(0.5 < b - a < 2.5 for a, b in itertools.pairwise(times)), times  # about once a second
        assert all(m["vehicles"] == [] and m["alerts"] == [] and m["skipped"] == 0 and m["reference"] is None for m in snaps)
        assert [m["full"] for m in snaps] == [True, False, False, False]
        assert "trajcast_stream_clients 2.0" in httpx.get(f"{s.base}/metrics").text
        # a bad subscribe: an error naming the field, and the stream goes on
        ws.send(json.dumps({"type": "subscribe", "area_enu_m": [0, 0, 1]}))
        assert "area_enu_m" in next_of(ws, "error")["message"]
        ws.send("{")
        assert next_of(ws, "error")["message"].startswith("message: not JSON")
        assert next_of(ws, "frame")["seq"] > seqs[-1]
    wait_until(lambda: not hub_of(s).clients, 10.0, "the hub to forget closed clients")  # disconnects clean up
    with connect(ws_url(s)) as ws:
        assert recv(ws)["type"] == "hello"
        s.server.should_exit = True  # shutdown with a client connected: it is told, and the server stops
        code, _ = closed_with(ws)
    assert code == 1012  # service restart (uvicorn's close on shutdown)


# ------------------------------------------------------------------------------------------ fleet


def detailed(mirror: StreamMirror) -> list[dict[str, Any]]:
    """A client's vehicles that have their detail, by system id."""
    return sorted((v["detail"] for v in mirror.vehicles.values() if v["detail"] is not None), key=lambda d: d["sysid"])


def test_live_fleet_in_the_stream(serve: Callable[..., Running]) -> None:
    """The converging pair in the stream: states, tracks, forecasts, the alert; filters by vehicle and
    area, subscribe; each client's picture rebuilt from its frames, full then deltas; then slow
    clients (one fleet for both: it takes 20 s and more to start)."""
    port = free_udp_port()
    s = serve(mavlink=[f"udpin:127.0.0.1:{port}"], live_period_s=0.5)
    with contextlib.ExitStack() as stack:
        # max_queue=None: these clients read their socket whatever the test reads (never slow)
        everything, only_1, far = (
            stack.enter_context(connect(ws_url(s, f"api_key={READ_KEY}{q}"), max_queue=None)) for q in ("", "&vehicles=1", "&area=100000,100000,100100,100100")
        )
        mirrors = {ws: StreamMirror() for ws in (everything, only_1, far)}
        assert recv(everything)["period_s"] == 0.5
        assert recv(only_1)["vehicles"] == ["1"]
        assert recv(far)["area_enu_m"] == [100000.0, 100000.0, 100100.0, 100100.0]
        stack.enter_context(converging_fleet(port))
        deadline = time.monotonic() + FLEET_START_S
        mirror = mirrors[everything]
        msg: dict[str, Any] = {}
        while time.monotonic() < deadline:
            msg = next_frame(everything, mirror)
            if len(mirror.vehicles) == 2 and all(v["position_enu_m"] and v["detail"]["forecast"] for v in mirror.vehicles.values()):
                break
        else:
            raise AssertionError(f"no frame with both vehicles and their forecasts: {msg}")
        assert msg["reference"] is not None and msg["full"] is False  # the first came before the fleet
        v1, v2 = detailed(mirror)
        assert (v1["sysid"], v2["sysid"], v1["mode"], v1["link_state"], v1["vehicle_type"]) == (1, 2, "MISSION", "live", "paper-quadrotor")
        fc = v1["forecast"]
        assert fc["model"] == "paper-quadrotor@1" and len(fc["t_s"]) == len(fc["positions_m"]) == 60
        assert fc["t_s"][0] > msg["t_s"] and fc["t_s"][-1] == pytest.approx(msg["t_s"] + 60.0, abs=1.5)
        assert fc["level"] == 0.9 and len(fc["half_width_m"]) == 60
        first_track = len(v1["track_enu_m"])
        # the converging pair's alert, and tracks growing meanwhile
        while time.monotonic() < deadline + 20.0 and not mirror.alerts:
            msg = next_frame(everything, mirror)
        assert mirror.alerts, "no alert in the stream"
        [alert] = mirror.alerts.values()
        assert {alert["a"], alert["b"]} == {v1["id"], v2["id"]} and alert["id"] == f"{alert['a']}|{alert['b']}"
        assert alert["level"] in ("advisory", "caution", "warning")
        assert 0.0 < alert["time_to_loss_s"] < 60.0 and alert["t_first_loss_s"] > msg["t_s"]
        assert (alert["h_sep_m"], alert["v_sep_m"]) == (50.0, 15.0)
        rest = httpx.get(f"{s.base}/v1/conflicts", headers=s.headers(READ_KEY)).json()["conflicts"]
        assert [(c["a"], c["b"]) for c in rest] == [(alert["a"], alert["b"])]
        for _ in range(4):
            msg = next_frame(everything, mirror)
            assert msg["vehicles"] == [] and len(msg["positions"]) == 2  # the identities unchanged, the positions moved
        d1 = detailed(mirror)[0]
        assert len(d1["track_enu_m"]) > first_track
        assert np.linalg.norm(np.array(d1["track_enu_m"][-1]) - np.array(d1["position_enu_m"])) < 15.0
        # the mirror holds what a new client gets in full
        with connect(ws_url(s, f"api_key={READ_KEY}"), max_queue=None) as fresh:
            fresh_mirror = StreamMirror()
            assert next_frame(fresh, fresh_mirror)["full"] is True
            for _ in range(20):  # the two at the same frame
                if fresh_mirror.seq == mirror.seq:
                    break
                next_frame(*((fresh, fresh_mirror) if (fresh_mirror.seq or 0) < (mirror.seq or 0) else (everything, mirror)))
            assert fresh_mirror.seq == mirror.seq and fresh_mirror.state() == mirror.state()

        # the filtered clients: vehicle 1 (and its alert) only; nothing far away
        m1 = mirrors[only_1]
        seen_1 = [next_frame(only_1, m1) for _ in range(6)]
        while not m1.alerts and time.monotonic() < deadline + 40.0:
            seen_1.append(next_frame(only_1, m1))
        assert all(row[2] == 1 for m in seen_1 for row in m["vehicles"])
        assert [d["sysid"] for d in detailed(m1)] == [1] and next(iter(m1.alerts.values()))["a"] in (v1["id"], v2["id"])
        for _ in range(6):
            m = next_frame(far, mirrors[far])
            assert m["vehicles"] == m["positions"] == m["alerts"] == []
        # subscribe: vehicle 2 anywhere, zoomed out
        far.send(json.dumps({"type": "subscribe", "vehicles": ["2"], "area_enu_m": None, "m_per_px": 5.0}))
        view = {"type": "subscribed", "vehicles": ["2"], "area_enu_m": None, "m_per_px": 5.0, "max_detail": 100, "selected": []}
        assert next_of(far, "subscribed") == view
        m = next_frame(far, mirrors[far])
        assert m["q_m"] == 4.0 and [row[2] for row in m["vehicles"]] == [2]
        [d2] = detailed(mirrors[far])
        assert d2["forecast"] is not None and 2 <= len(d2["forecast"]["positions_m"]) < 60  # decimated to the zoom
        assert all(c % 4 == 0 for p in d2["forecast"]["positions_m"] for c in p)  # quantised: multiples of 4 m
        # a bad one: an error naming the field, the filter unchanged, the stream goes on
        far.send(json.dumps({"type": "subscribe", "area_enu_m": [1, 2]}))
        error = next_of(far, "error")
        assert error["message"].startswith("area_enu_m")
        for _ in range(2):
            next_frame(far, mirrors[far])
            assert [v["sysid"] for v in mirrors[far].vehicles.values()] == [2]
        for ws in (everything, only_1, far):
            ws.close()
        slow_clients_skip_then_get_dropped(s, v1["id"])


def _plan(n: int, shift_m: float) -> dict[str, Any]:
    """A long declared plan, in the past (the forecasts ignore it)."""
    return {"waypoints": [{"t_s": -30_000.0 + k, "position_m": [k % 1000 + 0.123 + shift_m, -(k % 777) - 0.456, 50.0 + k % 13]} for k in range(n)]}


def slow_clients_skip_then_get_dropped(s: Running, v1_id: str) -> None:
    """A client that does not read: its slot holds one frame, ``skipped`` counts what it missed, its
    next frame brings it to the current picture, and after a send blocked for the hub's timeout it
    is dropped. Vehicle 1's long declared plan changes all the while (in the past: the forecasts
    ignore it), so that every frame carries it and the socket buffers fill in seconds, not minutes."""
    n = 20_000
    plans = [_plan(n, 0.0), _plan(n, 0.5)]
    url_plan = f"{s.base}/v1/vehicles/{v1_id}/plan"
    assert httpx.put(url_plan, json=plans[0], headers=s.headers(WRITE_KEY), timeout=30.0).status_code == 200
    stop = threading.Event()

    def change_the_plan() -> None:
        with httpx.Client(headers=s.headers(WRITE_KEY), timeout=30.0) as http:
            for k in itertools.count(1):
                if stop.is_set():
                    return
                http.put(url_plan, json=plans[k % 2])
                time.sleep(0.2)

    changer = threading.Thread(target=change_the_plan, daemon=True)
    changer.start()
    hub = hub_of(s)
    url = ws_url(s, f"api_key={READ_KEY}")
    # max_queue=1: the client stops reading its socket once one message waits; no compression, so
    # that the frames' bytes are what fills the buffers
    # close_timeout: the client does not wait long for a close frame behind data it will not read
    options: dict[str, Any] = {"max_queue": 1, "compression": None, "max_size": None, "close_timeout": 1.0}
    try:
        with connect(url, **options) as slow, connect(url, **options) as stalled:
            assert recv(slow)["type"] == recv(stalled)["type"] == "hello"
            peers = {f"{ws.socket.getsockname()[0]}:{ws.socket.getsockname()[1]}": ws for ws in (slow, stalled)}
            wait_until(lambda: {c.peer for c in hub.clients} >= set(peers), 10.0, "both clients in the hub")
            mine = {c.peer: c for c in hub.clients if c.peer in peers}
            slow_c = mine[next(p for p, ws in peers.items() if ws is slow)]
            stalled_c = mine[next(p for p, ws in peers.items() if ws is stalled)]

            def skipping() -> bool:
                assert slow_c.pending_snapshots <= 1 and stalled_c.pending_snapshots <= 1  # never more than one frame held
                return slow_c.skipped > 0

            wait_until(skipping, 60.0, "the slow client to skip a frame")
            # it reads again: what was buffered, then a frame that says what it missed
            mirror = StreamMirror()
            msgs = [next_frame(slow, mirror)]
            while msgs[-1]["skipped"] == 0:
                assert len(msgs) < 200, "no frame reported skipped > 0"
                msgs.append(next_frame(slow, mirror))
            assert msgs[0]["full"] is True and not any(m["full"] for m in msgs[1:])
            assert len(msgs) >= 2 and msgs[-1]["seq"] - msgs[-2]["seq"] > 1  # the skipped ones are not sent later
            # its picture is the current one, as a new client gets it
            for _ in range(100):  # a frame read while it is still the hub's latest
                frame = hub.latest
                if frame is not None and frame.seq == mirror.seq:
                    break
                next_frame(slow, mirror)
            assert frame is not None and frame.seq == mirror.seq
            expected = StreamMirror()
            expected.apply(full_frame(frame))
            assert mirror.state() == expected.state()
            plan = mirror.by_id()[v1_id]["detail"]["plan"]
            assert len(plan["t_s"]) == n
            # the other never reads again: dropped after a send blocked for send_timeout_s, removed from the hub
            wait_until(lambda: stalled_c not in hub.clients, 60.0, "the stalled client to be dropped")
            assert hub.dropped >= 1 and stalled_c.closed
            # it gets what the kernel had taken, then the connection ends without a close frame: aborted,
            # what the server still buffered is lost (a polite close would have waited for it to read all)
            received = 1  # hello
            with pytest.raises(ConnectionClosed) as info:
                for _ in range(stalled_c.sent + 1):
                    stalled.recv(timeout=RECV_S)
                    received += 1
            assert info.value.rcvd is None
            assert received < stalled_c.sent, (received, stalled_c.sent)
            # the slow one, reading again, is still served
            assert next_of(slow, "frame")["seq"] > msgs[-1]["seq"]
            assert slow_c in hub.clients
    finally:
        stop.set()
        changer.join(timeout=40)
    wait_until(lambda: not hub.clients, 10.0, "the hub to forget closed clients")
