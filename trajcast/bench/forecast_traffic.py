"""The traffic of ``trajcast bench forecast-http``: forecast requests cut from simulated flights,
and the flown truth they are scored against.

Smooth-turn flights of the paper's dataset (``sim``, the paper-quadrotor profile, Dryden wind with
static wind 0-9 m/s), each moved to its own place in a square at 6.25 vehicles/km^2 (the conflict
bench's density; the model is translation invariant). Each vehicle's request is what a client
would send at t = 4 s of its flight: 2 s of history at 10 Hz (times, positions, setpoints, wind,
yaw setpoints; 21 samples, millimetres), a plan of time-stamped waypoints of its desired path
(every 10 s up to 60 s ahead by default) and ``horizon_s`` 60 at ``step_s`` 1. The flown positions
at the forecast times are kept as the truth.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from trajcast.defaults import DEFAULT_VEHICLE_TYPE

HISTORY_S = 2.0
HISTORY_HZ = 10.0
NOW_S = 4.0  # the request is made at this time of each simulated flight (airborne, turning)
HORIZON_S = 60.0
STEP_S = 1.0
PLAN_EVERY_S = 10.0  # the bench's plan: a waypoint every 10 s up to the horizon
DENSITY_PER_KM2 = 6.25
SIM_CHUNK = 100  # flights simulated at once (64 s at 0.01 s: ~50 MB a chunk)


@dataclass
class Traffic:
    bodies: list[dict[str, Any]]  # POST /v1/forecasts bodies, one per vehicle
    truth_m: NDArray[np.float64]  # (N, M, 3) flown positions at the forecast times
    now_s: float


def fleet_traffic(n: int, seed: int = 0, plan_every_s: float = PLAN_EVERY_S, vehicle_type: str = DEFAULT_VEHICLE_TYPE) -> Traffic:
    """``n`` vehicles' forecast requests at t = NOW_S of simulated smooth-turn flights, and the truth."""
    from sim.dataset import generate
    from sim.params import load_profile

    profile = load_profile(DEFAULT_VEHICLE_TYPE)
    rng = np.random.default_rng(seed)
    side_m = math.sqrt(n / DENSITY_PER_KM2) * 1000.0
    offsets = np.zeros((n, 3))
    offsets[:, :2] = rng.uniform(-side_m / 2, side_m / 2, (n, 2))
    t_hist = NOW_S - HISTORY_S + np.arange(round(HISTORY_S * HISTORY_HZ) + 1) / HISTORY_HZ
    n_plan = math.floor(HORIZON_S / plan_every_s + 1e-9)
    t_plan = NOW_S + plan_every_s * np.arange(1, n_plan + 1)
    t_out = NOW_S + STEP_S * np.arange(1, math.floor(HORIZON_S / STEP_S + 1e-9) + 1)
    bodies: list[dict[str, Any]] = []
    truth = np.empty((n, t_out.size, 3))
    for c0 in range(0, n, SIM_CHUNK):
        k = min(SIM_CHUNK, n - c0)
        ds = generate(profile, k, duration_s=NOW_S + HORIZON_S + 0.02, seed=seed * 1_000_003 + c0 + 1)
        dt = float(ds.metadata["dt_s"])

        def at(t: NDArray[np.float64], dt: float = dt) -> NDArray[np.intp]:
            return np.rint(t / dt).astype(np.intp)

        ih, ip, io = at(t_hist), at(t_plan), at(t_out)
        for j in range(k):
            off = offsets[c0 + j]
            truth[c0 + j] = ds.pos_m[j, io] + off
            plan = ds.pos_d_m[j, ip] + off
            bodies.append(
                {
                    "vehicle_type": vehicle_type,
                    "history": {
                        "t_s": np.round(t_hist, 3).tolist(),
                        "positions_m": np.round(ds.pos_m[j, ih] + off, 3).tolist(),
                        "setpoints_m": np.round(ds.pos_d_m[j, ih] + off, 3).tolist(),
                        "wind_m_s": np.round(ds.wind_m_s[j, ih], 3).tolist(),
                        "yaw_setpoints_rad": np.round(ds.psi_d_rad[j, ih], 4).tolist(),
                    },
                    "plan": {
                        "waypoints": [
                            {"t_s": round(float(t), 3), "position_m": np.round(p, 3).tolist(), "yaw_rad": round(float(y), 4)}
                            for t, p, y in zip(t_plan, plan, ds.psi_d_rad[j, ip], strict=True)
                        ]
                    },
                    "horizon_s": HORIZON_S,
                    "step_s": STEP_S,
                }
            )
    return Traffic(bodies, truth, NOW_S)


def request_inputs(bodies: Sequence[dict[str, Any]]) -> list[Any]:
    """The engine's inputs, parsed from the bodies exactly as the service does."""
    from service.routers.forecasts import to_input
    from service.schemas.requests import ForecastRequest

    return [to_input(ForecastRequest.model_validate(b)) for b in bodies]


def encode(body: Any) -> bytes:
    """A request body as compact JSON bytes."""
    return json.dumps(body, separators=(",", ":")).encode()
