"""Web-facing defaults through real HTTP (uvicorn on loopback): the Host header, the browser Origin on
the stream (a real ``websockets`` client) and on unsafe methods, content types, chunked bodies over the
size limit, JSON keys and depth, and error messages that name no server path. Each test sends what a
hostile page or client would and asserts the answer, then that the service still answers."""

from __future__ import annotations

import http.client
import json
import socket
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from pydantic import ValidationError
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from service.errors_text import client_text
from service.request_guards import HostPolicy, OriginPolicy, host_name, json_shape, normalize_origin
from service.settings import ServiceSettings
from tests.service.conftest import ADMIN_KEY, READ_KEY, Running

RECV_S = 10.0
TIMEOUT = httpx.Timeout(30.0)


def port_of(s: Running) -> int:
    return int(s.base.rsplit(":", 1)[1])


def forecast_body(**changes: object) -> dict[str, Any]:
    body: dict[str, Any] = {
        "vehicle_type": "paper-quadrotor",
        "history": {"t_s": [0.0, 0.5, 1.0], "positions_m": [[0.0, 0.0, 10.0]] * 3, "setpoints_m": [[0.0, 0.0, 10.0]] * 3},
        "horizon_s": 10.0,
        "step_s": 1.0,
    }
    body.update(changes)
    return body


# --- Host ----------------------------------------------------------------------------------------------


def test_a_foreign_host_header_is_refused_with_a_message(serve: Callable[..., Running]) -> None:
    s = serve(auth=False, api_keys={})
    port = port_of(s)
    for host in (f"127.0.0.1:{port}", f"localhost:{port}", f"[::1]:{port}", "LOCALHOST"):
        r = httpx.get(f"{s.base}/healthz", headers={"Host": host})
        assert r.status_code == 200, (host, r.text)
    for host in ("evil.example", f"evil.example:{port}", "127.0.0.1.evil.example", "localhost.evil.example"):
        r = httpx.get(f"{s.base}/v1/vehicles", headers={"Host": host})
        assert r.status_code == 400, (host, r.text)
        assert "TRAJCAST_ALLOWED_HOSTS" in r.json()["detail"] and "evil.example" in r.json()["detail"]
    # a POST that a rebinding page would send does not reach the route either
    r = httpx.post(f"{s.base}/v1/forecasts", json=forecast_body(), headers={"Host": "evil.example"})
    assert r.status_code == 400
    # the WebSocket handshake too (raw: the client libraries set Host from the URL)
    with socket.create_connection(("127.0.0.1", port), timeout=RECV_S) as sock:
        sock.sendall(
            b"GET /v1/stream HTTP/1.1\r\nHost: evil.example\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n"
        )
        head = sock.recv(4096).split(b"\r\n", 1)[0]
    assert b" 101 " not in head and b" 403 " in head, head
    assert httpx.get(f"{s.base}/healthz").status_code == 200


def test_allowed_hosts_add_names_wildcards_and_any(serve: Callable[..., Running]) -> None:
    s = serve(auth=False, api_keys={}, allowed_hosts=["api.example.com", "*.ops.example"])
    assert httpx.get(f"{s.base}/healthz", headers={"Host": "api.example.com"}).status_code == 200
    assert httpx.get(f"{s.base}/healthz", headers={"Host": "a.ops.example:8443"}).status_code == 200
    assert httpx.get(f"{s.base}/healthz", headers={"Host": "ops.example"}).status_code == 400
    assert httpx.get(f"{s.base}/healthz", headers={"Host": "example.com"}).status_code == 400
    assert httpx.get(f"{s.base}/healthz", headers={"Host": "127.0.0.1"}).status_code == 200  # loopback always
    anything = serve(auth=False, api_keys={}, allowed_hosts=["*"])
    assert httpx.get(f"{anything.base}/healthz", headers={"Host": "whatever.example"}).status_code == 200


def test_host_and_origin_parsing() -> None:
    assert host_name("[::1]:8000") == "::1" and host_name("Example.COM.:80") == "example.com" and host_name("::1") == "::1"
    policy = HostPolicy(["localhost", "*.example.com"])
    assert policy.allows("a.b.example.com") and not policy.allows("example.com") and not policy.allows("badexample.com")
    assert normalize_origin("HTTP://Example.com:80") == "http://example.com"
    assert normalize_origin("https://[::1]:8443") == "https://[::1]:8443"
    assert normalize_origin("null") is None and normalize_origin("https://a.example/path") is None and normalize_origin("ftp://a") is None
    same = OriginPolicy([])
    assert same.allows("http://localhost:8000", "ws", "localhost:8000")
    assert same.allows("https://svc.example", "wss", "svc.example:443")
    assert not same.allows("https://localhost:8000", "ws", "localhost:8000")  # another scheme is another origin
    assert not same.allows("http://localhost:8001", "http", "localhost:8000")
    assert not same.allows("null", "http", "localhost:8000")


@pytest.mark.parametrize(
    ("field", "value", "says"),
    [
        ("allowed_origins", ["ops.example.com"], "scheme://host"),
        ("allowed_origins", ["https://ops.example.com/app"], "scheme://host"),
        ("allowed_hosts", ["https://api.example.com"], "without scheme"),
        ("allowed_hosts", [""], "empty"),
        ("max_json_depth", 2, "max_json_depth"),
    ],
)
def test_bad_web_settings_name_the_field(field: str, value: object, says: str) -> None:
    with pytest.raises(ValidationError) as err:
        ServiceSettings(auth=False, **{field: value})  # type: ignore[arg-type]
    assert field in str(err.value) and says in str(err.value)


# --- Origin --------------------------------------------------------------------------------------------


def _first(ws: Any) -> dict[str, Any] | tuple[int, str]:
    """The first message, or (code, reason) of a close without one."""
    try:
        return json.loads(ws.recv(timeout=RECV_S))
    except ConnectionClosed as closed:
        assert closed.rcvd is not None
        return closed.rcvd.code, closed.rcvd.reason


def test_the_stream_refuses_other_origins_also_with_auth_off(serve: Callable[..., Running]) -> None:
    s = serve(auth=False, api_keys={})
    url = f"ws://127.0.0.1:{port_of(s)}/v1/stream"
    for origin in ("http://evil.example", f"https://127.0.0.1:{port_of(s)}", f"http://127.0.0.1:{port_of(s) + 1}", "null"):
        with connect(url, origin=origin) as ws:  # type: ignore[arg-type]
            first = _first(ws)
        assert isinstance(first, tuple), (origin, first)  # closed before any data
        code, reason = first
        assert code == 1008 and "TRAJCAST_ALLOWED_ORIGINS" in reason, (origin, first)
    for origin in (None, f"http://127.0.0.1:{port_of(s)}"):  # no Origin (not a browser), and the service's own page
        with connect(url, origin=origin) as ws:  # type: ignore[arg-type]
            first = _first(ws)
        assert isinstance(first, dict) and first["type"] == "hello", (origin, first)


def test_allowed_origins_and_auth_on(serve: Callable[..., Running]) -> None:
    s = serve(allowed_origins=["https://ops.example"])
    url = f"ws://127.0.0.1:{port_of(s)}/v1/stream?api_key={READ_KEY}"
    with connect(url, origin="https://ops.example") as ws:  # type: ignore[arg-type]
        first = _first(ws)
    assert isinstance(first, dict) and first["type"] == "hello"
    with connect(url, origin="https://evil.example") as ws:  # type: ignore[arg-type]
        first = _first(ws)
    assert isinstance(first, tuple) and first[0] == 1008  # a valid key does not make another site's page welcome
    r = httpx.post(f"{s.base}/v1/forecasts", json=forecast_body(), headers={**s.headers(READ_KEY), "Origin": "https://ops.example"}, timeout=TIMEOUT)
    assert r.status_code == 200, r.text


def test_cross_origin_writes_are_refused_with_auth_off(serve: Callable[..., Running]) -> None:
    """What a foreign page can send without a CORS preflight: a POST with an Origin, text/plain or form
    bodies, or no body at all (a fine-tune of recorded flights)."""
    s = serve(auth=False, api_keys={})
    evil = {"Origin": "http://evil.example"}
    own = {"Origin": s.base}
    finetune = f"{s.base}/v1/models/my-quad/finetune?flight_id=1"
    r = httpx.post(finetune, headers=evil)
    assert r.status_code == 403 and "Origin" in r.json()["detail"], r.text
    assert httpx.post(finetune, headers=own).status_code == 409  # through the guard: no flight database here
    r = httpx.put(f"{s.base}/v1/vehicles/1/plan", json={"waypoints": [{"t_s": 1.0, "position_m": [0, 0, 0]}]}, headers=evil)
    assert r.status_code == 403
    assert httpx.get(f"{s.base}/v1/vehicles", headers=evil).status_code == 200  # reads are the stream's and CORS's business


# --- content types ---------------------------------------------------------------------------------------


def test_json_routes_take_json_only_and_the_upload_its_own_types(serve: Callable[..., Running]) -> None:
    s = serve(auth=False, api_keys={})
    body = json.dumps(forecast_body())
    for ctype in ("text/plain", "text/plain;charset=UTF-8", "application/x-www-form-urlencoded", "multipart/form-data; boundary=x", None):
        headers = {"content-type": ctype} if ctype else {}
        r = httpx.post(f"{s.base}/v1/forecasts", content=body, headers=headers, timeout=TIMEOUT)
        assert r.status_code == 415, (ctype, r.status_code, r.text)
        assert "Content-Type" in r.json()["detail"] and "application/json" in r.json()["detail"]
    for ctype in ("application/json", "application/json; charset=utf-8", "application/forecast+json"):
        r = httpx.post(f"{s.base}/v1/forecasts", content=body, headers={"content-type": ctype}, timeout=TIMEOUT)
        assert r.status_code == 200, (ctype, r.text)
    upload = f"{s.base}/v1/models/my-quad/finetune?format=csv"
    for ctype in ("text/plain", "application/x-www-form-urlencoded", "application/json", None):  # curl --data-binary sends the form type
        r = httpx.post(upload, content=b"t,x\n1,2\n", headers={"content-type": ctype} if ctype else {})
        assert r.status_code == 415 and "application/octet-stream or text/csv" in r.json()["detail"], (ctype, r.text)
    for ctype in ("text/csv", "application/octet-stream"):
        r = httpx.post(upload, content=b"t,x\n1,2\n", headers={"content-type": ctype})
        assert r.status_code == 202, (ctype, r.text)
    spec = httpx.get(f"{s.base}/openapi.json").json()
    assert "415" in spec["paths"]["/v1/forecasts"]["post"]["responses"]
    assert "415" in spec["paths"]["/v1/models/{vehicle_type}/finetune"]["post"]["responses"]


# --- chunked bodies -----------------------------------------------------------------------------------------


def _post_chunked(port: int, path: str, total: int, ctype: str) -> tuple[int, dict[str, Any]]:
    """POST ``total`` bytes as a chunked body (no Content-Length) with http.client; the status and body."""
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=60)
    try:
        conn.putrequest("POST", path)
        conn.putheader("Content-Type", ctype)
        conn.putheader("Transfer-Encoding", "chunked")
        conn.endheaders()
        chunk = b"[" + b"0," * 32767 + b"0"  # 64 KiB
        sent = 0
        try:
            while sent < total:
                conn.send(b"%x\r\n%s\r\n" % (len(chunk), chunk))
                sent += len(chunk)
            conn.send(b"0\r\n\r\n")
        except OSError:  # the server may stop reading once it has answered
            pass
        r = conn.getresponse()
        return r.status, json.loads(r.read())
    finally:
        conn.close()


def test_an_oversized_chunked_body_gets_413(serve: Callable[..., Running]) -> None:
    limit = 1 << 20
    s = serve(auth=False, api_keys={}, max_request_bytes=limit)
    for path, ctype in (
        ("/v1/forecasts", "application/json"),
        ("/v1/conflicts/check", "application/json"),
        ("/v1/models/my-quad/finetune?format=csv", "text/csv"),
    ):
        status, body = _post_chunked(port_of(s), path, 32 * limit, ctype)
        assert status == 413, (path, status, body)
        assert str(limit) in body["detail"], body
    # with Content-Length too, and the service still answers
    r = httpx.post(f"{s.base}/v1/forecasts", content=b" " * (limit + 1), headers={"content-type": "application/json"})
    assert r.status_code == 413
    assert httpx.post(f"{s.base}/v1/forecasts", json=forecast_body(), timeout=TIMEOUT).status_code == 200


# --- JSON keys and depth ---------------------------------------------------------------------------------------


def test_json_keys_and_depth_are_bounded_before_validation(serve: Callable[..., Running]) -> None:
    s = serve(auth=False, api_keys={}, max_json_keys=100_000, max_json_depth=32)
    url = f"{s.base}/v1/forecasts"
    many = forecast_body()
    many.update({f"k{i:06d}": 0 for i in range(150_000)})  # unknown keys: 2 MB, each one a pydantic error before
    r = httpx.post(url, json=many, timeout=TIMEOUT)
    assert r.status_code == 413 and "max_json_keys" in r.json()["detail"], r.text[:300]
    deep: Any = 0.0
    for _ in range(40):
        deep = [deep]
    r = httpx.post(url, json=forecast_body(horizon_s=deep), timeout=TIMEOUT)
    assert r.status_code == 413 and "max_json_depth" in r.json()["detail"], r.text
    r = httpx.post(url, content=b"[" * 200_000 + b"]" * 200_000, headers={"content-type": "application/json"}, timeout=TIMEOUT)
    assert r.status_code == 413 and "max_json_depth" in r.json()["detail"]
    # colons and brackets inside strings are not structure: 30 of each in a trajectory id passes depth 32
    ids = ["[[[[[[[[[[::::::::::{{{{{{{{{{" + '\\"' + "a", "b"]
    check = {"t_s": [0.0, 1.0], "trajectories": [{"id": i, "positions_m": [[0, 0, 0], [1, 0, 0]]} for i in ids]}
    assert httpx.post(f"{s.base}/v1/conflicts/check", json=check, timeout=TIMEOUT).status_code == 200
    # a large valid body within the bounds: 60,000 keys of plan waypoints
    n = 20_000
    plan = {"waypoints": [{"t_s": 2.0 + 0.01 * k, "position_m": [1.0, 0.0, 10.0], "yaw_rad": 0.0} for k in range(n)]}
    r = httpx.post(url, json=forecast_body(plan=plan), timeout=TIMEOUT)
    assert r.status_code == 200, r.text[:300]


def _reference_shape(value: Any, depth: int = 0) -> tuple[int, int]:
    """(keys, depth) of a parsed JSON value, the slow way."""
    if isinstance(value, dict):
        inner = [_reference_shape(v, depth + 1) for v in value.values()]
        return len(value) + sum(k for k, _ in inner), max([depth + 1, *(d for _, d in inner)])
    if isinstance(value, list):
        inner = [_reference_shape(v, depth + 1) for v in value]
        return sum(k for k, _ in inner), max([depth + 1, *(d for _, d in inner)])
    return 0, depth


def test_the_byte_scan_counts_as_a_parser_does() -> None:
    rng = np.random.default_rng(7)
    alphabet = list('ab:[]{}"\\,\n é')

    def text() -> str:
        return "".join(rng.choice(alphabet, size=int(rng.integers(0, 12))))

    def value(level: int) -> Any:
        kind = int(rng.integers(0, 5 if level < 6 else 2))
        if kind == 0:
            return text()
        if kind == 1:
            return float(rng.normal())
        if kind in (2, 3):
            return [value(level + 1) for _ in range(int(rng.integers(0, 4)))]
        return {text(): value(level + 1) for _ in range(int(rng.integers(0, 4)))}

    for _ in range(300):
        doc = value(0)
        raw = json.dumps(doc, ensure_ascii=bool(rng.integers(0, 2))).encode()
        assert json_shape(raw, 0, 0) == _reference_shape(doc), raw  # bounds of 0: counted in full
        keys, depth = _reference_shape(doc)
        assert json_shape(raw, keys, depth) <= (keys, depth)  # within both bounds: no refusal


# --- server paths ---------------------------------------------------------------------------------------------


def test_error_messages_name_no_server_path(serve: Callable[..., Running]) -> None:
    s = serve()
    url = f"{s.base}/v1/models/my-quad/finetune?base=paper-quadrotor@1&format=csv"
    r = httpx.post(url, content=b"t,x\n1,2\n", headers={**s.headers(ADMIN_KEY), "content-type": "text/csv"})
    assert r.status_code == 202, r.text
    deadline = time.monotonic() + 60.0
    job = r.json()
    while job["state"] not in ("succeeded", "failed") and time.monotonic() < deadline:
        time.sleep(0.2)
        job = httpx.get(f"{s.base}/v1/jobs/{job['id']}", headers=s.headers(READ_KEY)).json()
    assert job["state"] == "failed", job
    message = str(job["message"])
    assert "missing column" in message and message.startswith("upload.csv: "), message
    assert tempfile.gettempdir() not in message and "/" not in message.split(":", 1)[0], message


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("/tmp/tmpab12/upload.csv: missing column 't'", "<server path>: missing column 't'"),
        ("/tmp/trajcast-upload-k3j_2.csv:5: not a number", "upload.csv:5: not a number"),
        ("cannot read registry directory /home/u/.local/share/trajcast/models/my-quad: denied", "cannot read registry directory <server path>: denied"),
        ("artifact a@1 (registry, /data/registry/a/1): bad", "artifact a@1 (registry, <server path>): bad"),
        ("GET /v1/jobs/abc: unknown job", "GET /v1/jobs/abc: unknown job"),
        ("vehicle udp:127.0.0.1:14550/1/1, 3/4 and/or 2", "vehicle udp:127.0.0.1:14550/1/1, 3/4 and/or 2"),
    ],
)
def test_client_text_replaces_server_paths(text: str, expected: str) -> None:
    assert client_text(text) == expected


def test_route_errors_name_no_server_path(serve: Callable[..., Running], tmp_path: Path) -> None:
    """A registry error carries the artifact's directory; the client gets the message without it."""
    s = serve()
    artifact = tmp_path / "registry" / "my-quad" / "1"  # the fixture's registry: a version without weights
    artifact.mkdir(parents=True)
    (artifact / "metadata.json").write_text("{", encoding="utf-8")
    r = httpx.post(f"{s.base}/v1/models/my-quad/activate", json={"version": 1}, headers=s.headers(ADMIN_KEY), timeout=TIMEOUT)
    assert r.status_code == 404, r.text
    detail = r.json()["detail"]
    assert "my-quad@1" in detail and "<server path>" in detail and str(tmp_path) not in r.text, detail


# --- the request rules in the OpenAPI schema ---------------------------------------------------------------


def test_the_schema_says_the_rules_json_schema_can_say(serve: Callable[..., Running]) -> None:
    s = serve(max_horizon_s=120.0, max_vehicles_per_request=50)
    schemas = httpx.get(f"{s.base}/openapi.json").json()["components"]["schemas"]
    forecast = schemas["ForecastRequest"]
    assert forecast["properties"]["horizon_s"]["maximum"] == 120.0 and forecast["properties"]["horizon_s"]["exclusiveMinimum"] == 0
    assert forecast["properties"]["step_s"]["maximum"] == 120.0
    assert "step_s`` at most ``horizon_s" in forecast["description"] and "10,000" in forecast["description"]
    assert schemas["BatchForecastRequest"]["properties"]["vehicles"]["maxItems"] == 50
    for name in ("History", "ConflictCheckRequest"):
        t_s = schemas[name]["properties"]["t_s"]
        assert t_s["uniqueItems"] is True and "increasing" in t_s["description"], name
    assert "one entry per time" in schemas["History"]["description"]
    assert [b["required"] for b in schemas["Plan"]["oneOf"]] == [["waypoints"], ["speed_waypoints"]]
    half = schemas["TrajectoryIn"]["properties"]["half_width_m"]["anyOf"][0]["items"]["items"]
    assert half["minimum"] == 0
    # and the service refuses what the schema refuses, naming the field
    both = forecast_body(plan={"waypoints": [{"t_s": 5.0, "position_m": [0, 0, 0]}], "speed_waypoints": [{"position_m": [0, 0, 0], "speed_m_s": 1.0}]})
    r = httpx.post(f"{s.base}/v1/forecasts", json=both, headers=s.headers(READ_KEY), timeout=TIMEOUT)
    assert r.status_code == 422 and "exactly one" in r.json()["detail"]
    r = httpx.post(f"{s.base}/v1/forecasts", json=forecast_body(horizon_s=121.0), headers=s.headers(READ_KEY), timeout=TIMEOUT)
    assert r.status_code == 422 and "horizon_s" in r.json()["detail"]
    negative = {"t_s": [0.0, 1.0], "trajectories": [{"id": i, "positions_m": [[0, 0, 0], [1, 0, 0]], "half_width_m": [[1, 1, -1], [1, 1, 1]]} for i in "ab"]}
    r = httpx.post(f"{s.base}/v1/conflicts/check", json=negative, headers=s.headers(ADMIN_KEY), timeout=TIMEOUT)
    assert r.status_code == 422 and "half_width_m" in r.json()["detail"]
