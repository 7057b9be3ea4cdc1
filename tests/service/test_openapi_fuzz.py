"""Schemathesis over the service's own OpenAPI spec, against the real app under uvicorn on loopback.

Every operation of ``/openapi.json`` gets bounded, derandomized (reproducible) Hypothesis runs of
schemathesis-generated requests: valid ones (positive), invalid ones (negative), and, for the three
operations whose bodies have constraints JSON Schema cannot express (equal lengths, increasing
times), valid ones repaired to meet them so that they reach the forecast and conflict engines with
extreme values (consistent). Each generated request is sent twice:

- with an admin API key (schemathesis's OpenAPI auth for the ``APIKeyHeader`` scheme; it then drops
  the random bearer / ``access_token`` credentials it would otherwise generate): no 5xx, the status
  code and content type documented, the body matching the documented schema of that status;
- without any credentials: every protected operation answers 401 with ``WWW-Authenticate`` (the one
  exception: a body that is not JSON at all gets FastAPI's 400 / 422, which it sends before any
  dependency runs), and the same checks hold.

Generating the cases is most of the run time, hence one run sending each case both ways rather
than two runs. The live endpoints run without a MAVLink bridge (empty lists, 404); the fine-tune
endpoint takes a raw body that the spec does not describe, so schemathesis sends none: it must still
answer 4xx, not 5xx. Shrinking is off to keep the run bounded: a failure reports the case as generated.

Below, focused regression tests (plain httpx) for what the run found.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Callable, Iterator
from typing import Any

import httpx
import requests
import schemathesis
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis.strategies import SearchStrategy
from schemathesis import APIOperation, Case, GenerationMode
from schemathesis.checks import not_a_server_error
from schemathesis.core.failures import FailureGroup
from schemathesis.specs.openapi.checks import content_type_conformance, response_schema_conformance, status_code_conformance

from service.auth import ACCESS_TOKEN_QUERY, API_KEY_HEADER
from service.schemas.requests import MIN_STEP_S
from tests.service.conftest import ADMIN_KEY, READ_KEY, Running

# examples per operation and pass; the negative cases cost the most to generate and only reach the validation
EXAMPLES = {"positive": 20, "negative": 10, "consistent": 20}
FUZZ = settings(
    deadline=None,
    derandomize=True,  # the same cases on every run
    database=None,  # and no replay of earlier failures from .hypothesis/
    phases=[Phase.explicit, Phase.generate],  # no shrinking: a bounded number of requests even on failure
    # bounded lists and patterned strings make generation slow-ish and filtered: not a defect of the service
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much, HealthCheck.data_too_large, HealthCheck.large_base_example],
)
CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_schema_conformance]
PUBLIC = {"GET /healthz", "GET /readyz", "GET /metrics"}  # the probes; every other operation needs credentials
CREDENTIAL_HEADERS = ("Authorization", API_KEY_HEADER)
TIMEOUT_S = 30.0


def takes_input(op: APIOperation) -> bool:
    """Whether negative generation has anything to make invalid: parameters, a body or credentials (the probes take nothing)."""
    return any(True for _ in op.iter_parameters()) or bool(list(op.body))


def is_json(body: bytes | str | None) -> bool:
    """Whether a request body is absent or JSON."""
    if body is None:
        return True
    try:
        json.loads(body)
    except ValueError:
        return False
    return True


def send_without_credentials(case: Case, base: str, session: requests.Session) -> None:
    """The same request with no credentials at all: 401 from a protected operation."""
    headers = case.headers.copy()
    for name in CREDENTIAL_HEADERS:
        headers.pop(name, None)
    query = {k: v for k, v in case.query.items() if k != ACCESS_TOKEN_QUERY}
    bare = case.derive(headers=headers, query=query)
    response = bare.call(base_url=base, session=session, timeout=TIMEOUT_S)
    sent = response.request
    assert not any(name in sent.headers for name in CREDENTIAL_HEADERS) and f"{ACCESS_TOKEN_QUERY}=" not in str(sent.url)
    answer = f"{bare.as_curl_command()} -> {response.status_code} {response.text[:300]}"
    if is_json(sent.body):
        assert response.status_code == 401, answer
        assert "www-authenticate" in response.headers, answer  # schemathesis lower-cases the names
    else:  # FastAPI decodes the body before it runs any dependency
        assert response.status_code in (400, 422), answer
    bare.validate_response(response, checks=CHECKS)


KNOWN_TYPES = ("paper-quadrotor", "bebop-like")  # in the registry of a fresh service
MAX_HORIZON_S = 300.0  # ServiceSettings.max_horizon_s, a setting: not in the spec
MAX_OUTPUT_POINTS = 500  # the service allows 10,000; fewer keep the run short


def spaced(times: list[float]) -> list[float]:
    """Sorted, each at least MIN_STEP_S after the one kept before it (as the request models require)."""
    out: list[float] = []
    for t in sorted(set(times)):
        if not out or t - out[-1] >= MIN_STEP_S:
            out.append(t)
    return out


def consistent_forecast(body: dict[str, Any]) -> dict[str, Any]:
    """A generated ForecastRequest made consistent where JSON Schema cannot say it (equal lengths,
    increasing times, one kind of plan, the horizon the service allows) and for a known vehicle type:
    extreme but valid values that reach the forecast engine."""
    h = body["history"]
    body["frame"] = "enu"  # the ENU fields (a generated WGS-84 position is a valid ENU one too)
    for enu, geo in (("positions_m", "positions_geo"), ("setpoints_m", "setpoints_geo")):
        h[enu] = h.get(enu) or [list(p) for p in h.get(geo) or [[0.0, 0.0, 0.0]]]
        h.pop(geo, None)
    t = spaced(h["t_s"])
    n = min(len(t), len(h["positions_m"]), len(h["setpoints_m"]))
    h.update(t_s=t[:n], positions_m=h["positions_m"][:n], setpoints_m=h["setpoints_m"][:n])
    for name in ("wind_m_s", "yaw_setpoints_rad"):
        if h.get(name) is not None:
            h[name] = h[name][:n] if len(h[name]) >= n else None
    body["vehicle_type"] = KNOWN_TYPES[len(body["vehicle_type"]) % 2]
    body["version"] = None
    horizon = min(body.get("horizon_s", 60.0), MAX_HORIZON_S)
    body.update(horizon_s=horizon, step_s=min(max(body.get("step_s", 1.0), horizon / MAX_OUTPUT_POINTS), horizon))
    plan = body.get("plan")
    for w in (plan or {}).get("waypoints") or (plan or {}).get("speed_waypoints") or ():
        w["position_m"] = w.get("position_m") or list(w.pop("position_geo", None) or [0.0, 0.0, 0.0])
        w.pop("position_geo", None)
    if plan is not None:
        if plan.get("waypoints") is not None:
            times = spaced([w["t_s"] for w in plan["waypoints"] if w["t_s"] > t[n - 1]])
            plan.update(waypoints=[dict(w, t_s=tw) for w, tw in zip(plan["waypoints"], times, strict=False)], speed_waypoints=None)
        elif plan.get("speed_waypoints") is None:
            body["plan"] = None
    return body


def consistent_conflict_check(body: dict[str, Any]) -> dict[str, Any]:
    """A generated ConflictCheckRequest with increasing times, equal lengths and unique ids."""
    t = spaced(body["t_s"])
    if len(t) < 2:
        t.append(t[0] + 1.0)
    for k in range(1, len(t)):
        t[k] = max(t[k], t[k - 1] + 0.0011)
    n = len(t)
    body["t_s"] = t
    body["frame"] = "enu"
    for k, tr in enumerate(body["trajectories"]):
        tr["id"] = f"{k}:{tr['id']}"[:128]
        tr["positions_m"] = tr.get("positions_m") or [list(p) for p in tr.pop("positions_geo", None) or [[0.0, 0.0, 0.0]]]
        tr.pop("positions_geo", None)
        for name in ("positions_m", "half_width_m"):
            if tr.get(name) is not None:
                values = tr[name][:n]
                tr[name] = values + [values[-1]] * (n - len(values)) if values else None
        if tr.get("half_width_m") is not None:
            tr["half_width_m"] = [[abs(c) for c in p] for p in tr["half_width_m"]]
    return body


def consistent_batch(body: dict[str, Any]) -> dict[str, Any]:
    body["vehicles"] = [consistent_forecast(v) for v in body["vehicles"][:4]]
    return body


# a third pass for the operations whose bodies have cross-field constraints: valid requests that reach the engines
CONSISTENT = {"POST /v1/forecasts": consistent_forecast, "POST /v1/forecasts/batch": consistent_batch, "POST /v1/conflicts/check": consistent_conflict_check}


def passes(op: APIOperation) -> Iterator[tuple[str, SearchStrategy[Case]]]:
    """(name, strategy) of each generation pass of an operation."""
    yield "positive", op.as_strategy(generation_mode=GenerationMode.POSITIVE)
    if takes_input(op):
        yield "negative", op.as_strategy(generation_mode=GenerationMode.NEGATIVE)
    fix = CONSISTENT.get(op.label)
    if fix is not None:
        yield "consistent", op.as_strategy(generation_mode=GenerationMode.POSITIVE).map(lambda case: repaired(case, fix))


def repaired(case: Case, fix: Callable[[dict[str, Any]], dict[str, Any]]) -> Case:
    case.body = fix(case.body)
    return case


Statuses = Counter[tuple[str, str, int]]  # (operation, pass, status) -> authenticated answers


def operation_test(op: APIOperation, name: str, strategy: SearchStrategy[Case], base: str, session: requests.Session, statuses: Statuses) -> Callable[[], None]:
    """The bounded Hypothesis test of one operation in one pass."""
    protected = op.label not in PUBLIC

    @settings(FUZZ, max_examples=EXAMPLES[name])
    @given(case=strategy)
    def run(case: Case) -> None:
        response = case.call_and_validate(base_url=base, session=session, checks=CHECKS, timeout=TIMEOUT_S)
        if not op.schema.is_security_param_negated(case):  # negative cases may break the credentials on purpose
            assert response.status_code not in (401, 403), f"the admin key was refused: {case.as_curl_command()} -> {response.text[:300]}"
        statuses[(op.label, name, response.status_code)] += 1
        if protected:
            send_without_credentials(case, base, session)

    return run


def test_every_operation_answers_as_documented_with_and_without_credentials(serve: Callable[..., Running]) -> None:
    s = serve()
    config = schemathesis.Config.from_dict({"auth": {"openapi": {"APIKeyHeader": {"api_key": ADMIN_KEY}}}})
    schema = schemathesis.openapi.from_url(f"{s.base}/openapi.json", config=config)
    operations = [result.ok() for result in schema.get_all_operations()]
    secured = {op.label for op in operations if op.definition.raw.get("security")}
    assert {op.label for op in operations} - secured == PUBLIC, "the spec declares security on every operation but the probes"
    session = requests.Session()
    failures: list[str] = []
    statuses: Statuses = Counter()
    runs = 0
    for op in operations:
        for name, strategy in passes(op):
            runs += 1
            try:
                operation_test(op, name, strategy, s.base, session, statuses)()
            except (Exception, FailureGroup) as err:  # a FailureGroup is a BaseExceptionGroup
                failures.append(f"{op.label} [{name}]: {err}")
    assert len(operations) >= 23 and runs == 2 * len(operations), (len(operations), runs)  # every operation, both passes
    assert not failures, "\n\n".join(failures)
    for label in CONSISTENT:  # the repaired requests do reach the engines
        assert statuses[(label, "consistent", 200)] >= EXAMPLES["consistent"] // 2, sorted((k, v) for k, v in statuses.items() if k[1] == "consistent")


# --------------------------------------------------------------------------------------------------
# regressions: what the run found


def test_422_bodies_match_the_documented_schema(serve: Callable[..., Running]) -> None:
    """The spec documented FastAPI's default 422 (``detail``: a list of objects) while the service sends
    ``detail``: a string naming the field, and ``errors``: [{field, message}] (service.app)."""
    s = serve()
    spec = httpx.get(f"{s.base}/openapi.json").json()
    assert "HTTPValidationError" not in spec["components"]["schemas"]
    documented = spec["paths"]["/v1/forecasts"]["post"]["responses"]["422"]["content"]["application/json"]["schema"]
    assert documented == {"$ref": "#/components/schemas/ValidationErrorOut"}
    r = httpx.post(f"{s.base}/v1/forecasts", json={"vehicle_type": "paper-quadrotor"}, headers=s.headers(READ_KEY), timeout=TIMEOUT_S)
    assert r.status_code == 422
    body = r.json()
    assert isinstance(body["detail"], str) and "history" in body["detail"]
    assert body["errors"] == [{"field": "history", "message": "Field required"}]
    r = httpx.get(f"{s.base}/v1/conflicts?horizon_s=-1", headers=s.headers(READ_KEY))
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "horizon_s"


ERRORS = [  # method, path, its template in the spec, status
    ("GET", "/v1/vehicles/1", "/v1/vehicles/{vehicle_id}", 404),  # no bridge
    ("GET", "/v1/models/no-such-type", "/v1/models/{vehicle_type}", 404),
    ("GET", "/v1/jobs/nope", "/v1/jobs/{job_id}", 404),
    ("POST", "/v1/models/my-quad/finetune?flight_id=1", "/v1/models/{vehicle_type}/finetune", 409),  # no flights_db
    ("POST", "/v1/forecasts", "/v1/forecasts", 400),  # a body that is not UTF-8
    ("POST", "/v1/conflicts/check", "/v1/conflicts/check", 401),  # no credentials
    ("POST", "/v1/conflicts/check", "/v1/conflicts/check", 403),  # the read scope only
]


def test_error_statuses_are_documented(serve: Callable[..., Running]) -> None:
    """The spec listed only 200 and 422: the 400 (undecodable body), 401, 403, 404, 409, 413 and 503 that
    the routes send were undocumented."""
    s = serve()
    spec = httpx.get(f"{s.base}/openapi.json").json()
    for method, path, template, status in ERRORS:
        headers = {"content-type": "application/json"}
        if status != 401:
            headers.update(s.headers(READ_KEY if status == 403 else ADMIN_KEY))
        content = b"\xc3\x28" if status == 400 else b'{"t_s": [0, 1], "trajectories": []}' if method == "POST" and "conflicts" in path else None
        r = httpx.request(method, f"{s.base}{path}", headers=headers, content=content, timeout=TIMEOUT_S)
        assert r.status_code == status, (method, path, r.status_code, r.text)
        assert isinstance(r.json()["detail"], str)
        documented = spec["paths"][template][method.lower()]["responses"]
        assert str(status) in documented, (template, status, sorted(documented))
        assert documented[str(status)]["content"]["application/json"]["schema"] == {"$ref": "#/components/schemas/ErrorOut"}


def test_metrics_are_documented_as_text(serve: Callable[..., Running]) -> None:
    """/metrics (Prometheus text format) was documented as application/json."""
    s = serve()
    spec = httpx.get(f"{s.base}/openapi.json").json()
    assert list(spec["paths"]["/metrics"]["get"]["responses"]["200"]["content"]) == ["text/plain"]
    r = httpx.get(f"{s.base}/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
