"""Positions stay float64 to the model's edge: a vehicle 20 km from the reference is forecast as one at it."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from models.registry import Registry
from service.forecast import ForecastEngine, ForecastInput


def test_a_forecast_far_from_the_reference_is_the_same_motion_to_the_micrometre() -> None:
    engine = ForecastEngine(Registry(Path("/nonexistent-trajcast-test-root")))
    spec = engine.resolve_spec("paper-quadrotor")
    t = np.arange(21) * 0.1
    pos = np.column_stack([3.0 * t, 1.0 * t, np.full_like(t, 20.0)]) + 0.123456  # sub-millimetre detail
    sp = pos + np.array([1.5, 0.5, 0.0])
    offset = np.array([20_000.0, -15_000.0, 0.0])
    near = engine.forecast_many(spec, [ForecastInput(t, pos, sp, horizon_s=20.0, step_s=1.0)])[0]
    far = engine.forecast_many(spec, [ForecastInput(t, pos + offset, sp + offset, horizon_s=20.0, step_s=1.0)])[0]
    np.testing.assert_allclose(far.pos_m - offset, near.pos_m, atol=1e-6, rtol=0)  # float32 at 25 km: 2 mm steps
    np.testing.assert_allclose(far.setpoint_m - offset, near.setpoint_m, atol=1e-6, rtol=0)
