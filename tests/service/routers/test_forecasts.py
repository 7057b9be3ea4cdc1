"""The forecast routes' response bodies: written by orjson from numpy arrays, they must be what the
ForecastOut schema (the OpenAPI contract) says, value for value."""

from __future__ import annotations

import json

import numpy as np

from service.forecast import Forecast
from service.routers.forecasts import forecast_body, json_response
from service.schemas.responses import BatchForecastOut, ForecastOut


def _forecast(half_width: np.ndarray | None) -> Forecast:
    rng = np.random.default_rng(3)
    t = 1000.0 + np.arange(1, 7, dtype=float)
    pos = rng.normal(0.0, 100.0, (6, 3))
    return Forecast(t, pos, half_width, rng.normal(0.0, 100.0, (6, 3)), "paper-quadrotor@1", 0.9 if half_width is not None else None)


def test_the_body_is_the_schema_value_for_value() -> None:
    fc = _forecast(np.full((6, 3), 0.25))
    got = json.loads(json_response({"forecasts": [forecast_body("paper-quadrotor", fc, 3.5)]}).body)
    expected = ForecastOut(
        vehicle_type="paper-quadrotor",
        model="paper-quadrotor@1",
        t_s=fc.t_s.tolist(),
        positions_m=fc.pos_m.tolist(),
        interval_level=0.9,
        lower_m=(fc.pos_m - 0.25).tolist(),
        upper_m=(fc.pos_m + 0.25).tolist(),
        baseline_tracking_m=fc.setpoint_m.tolist(),
        status="model",
        intent="setpoints",
        latency_ms=3.5,
    )
    assert BatchForecastOut.model_validate(got) == BatchForecastOut(forecasts=[expected])  # every float exact, as pydantic writes them
    assert got == json.loads(BatchForecastOut(forecasts=[expected]).model_dump_json())


def test_no_interval_when_the_model_has_none_or_it_is_not_finite() -> None:
    for hw in (None, np.full((6, 3), np.nan)):
        body = json.loads(json_response(forecast_body("paper-quadrotor", _forecast(hw), 1.0)).body)
        assert body["lower_m"] is None and body["upper_m"] is None and body["interval_level"] is None
        ForecastOut.model_validate(body)


def test_nan_in_a_position_is_written_as_null_like_pydantic() -> None:
    fc = _forecast(None)
    fc.pos_m[2, 1] = np.nan
    body = json.loads(json_response(forecast_body("paper-quadrotor", fc, 1.0)).body)
    assert body["positions_m"][2][1] is None
    reference = ForecastOut.model_construct(**{**body, "positions_m": fc.pos_m.tolist()}).model_dump_json()
    assert json.loads(reference)["positions_m"][2][1] is None
