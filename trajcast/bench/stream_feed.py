"""A synthetic source of live cycles for the stream: N vehicles flying circles over a square that grows
with N (about 250 m × 250 m each), with their forecasts (the circle continued, an interval that
widens), a few conflict alerts, a few vehicles invalid, and optionally some coming and going. Its
cycles are :class:`service.live.cycle.CycleResult` objects, what the live loop publishes into the
stream hub, so that ``trajcast bench stream`` and the web view's scale test feed the hub as a real
deployment would, at sizes no simulated MAVLink fleet reaches on one machine."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from service.bridge.view import LinkState, VehicleInfo
from service.conflicts.alerts import AlertLevel
from service.conflicts.engine import Conflict
from service.forecast import Forecast
from service.live.conflicts import LiveConflict, LiveConflictSet
from service.live.cycle import CycleResult
from service.live.forecasts import LiveSnapshot
from sim.fleet.px4 import LandedState

HORIZON_S = 60  # forecast points, one a second
SPACING_M = 250.0  # the square's side is this times sqrt(N)
MODEL = "paper-quadrotor@1"
ALERT_LEVELS = (AlertLevel.ADVISORY, AlertLevel.CAUTION, AlertLevel.WARNING)


class SyntheticFleet:
    """N vehicles on circles (radius 80-400 m, 4-14 m/s, 30-120 m up, either way round); ``cycle(t_s)``
    is their live cycle at service time t_s. ``alerts`` pairs are in conflict (vehicles 2k, 2k+1),
    every ``invalid_every``-th vehicle cannot be forecast, and with ``churn`` > 0 about that share of
    the vehicles is missing from each cycle (a different share each cycle)."""

    def __init__(self, n: int, seed: int = 0, *, alerts: int = 5, invalid_every: int = 500, churn: float = 0.0) -> None:
        if n < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        rng = np.random.default_rng(seed)
        side = SPACING_M * math.sqrt(n)
        self.n = n
        self.side_m = side
        self.centre_m = rng.uniform(-side / 2, side / 2, (n, 2))
        self.radius_m = rng.uniform(80.0, 400.0, n)
        speed = rng.uniform(4.0, 14.0, n)
        self.omega = speed / self.radius_m * rng.choice([-1.0, 1.0], n)
        self.phase = rng.uniform(0.0, 2 * math.pi, n)
        self.alt_m = rng.uniform(30.0, 120.0, n)
        self.alerts = min(alerts, n // 2)
        self.invalid_every = invalid_every
        self.churn = churn
        self._rng = rng
        self.uids = [f"{i % 255 + 1}:1@10.{i // 65536}.{i // 256 % 256}.{i % 256}:14550" for i in range(n)]

    def positions(self, t_s: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Positions and velocities, (N, *t_s.shape, 3), at the times t_s."""
        t = np.asarray(t_s, dtype=float)
        shape = (-1,) + (1,) * t.ndim
        w, r = self.omega.reshape(shape), self.radius_m.reshape(shape)
        phi = self.phase.reshape(shape) + w * t
        cx, cy = (self.centre_m[:, k].reshape(shape) for k in (0, 1))
        z = np.broadcast_to(self.alt_m.reshape(shape), phi.shape)
        pos = np.stack([cx + r * np.cos(phi), cy + r * np.sin(phi), z], axis=-1)
        vel = np.stack([-r * w * np.sin(phi), r * w * np.cos(phi), np.zeros_like(phi)], axis=-1)
        return pos, vel

    def cycle(self, t_s: float) -> CycleResult:
        """The live cycle at service time t_s."""
        present = np.ones(self.n, dtype=bool) if self.churn <= 0 else self._rng.random(self.n) >= self.churn
        pos, vel = self.positions(np.asarray(t_s, dtype=float))
        horizon = t_s + np.arange(1, HORIZON_S + 1, dtype=float)
        fc_pos, _ = self.positions(horizon)
        dt = horizon - t_s
        half_width = np.stack([0.5 + 0.08 * dt, 0.5 + 0.08 * dt, 0.3 + 0.04 * dt], axis=-1)
        vehicles: list[VehicleInfo] = []
        forecasts: dict[str, Forecast] = {}
        errors: dict[str, str] = {}
        for i in np.flatnonzero(present).tolist():
            uid = self.uids[i]
            p, v = tuple(pos[i].tolist()), tuple(vel[i].tolist())
            vehicles.append(_vehicle(uid, i % 255 + 1, p, v, t_s))
            if self.invalid_every and i % self.invalid_every == self.invalid_every - 1:
                errors[uid] = "forecast: synthetic vehicle left invalid"
            else:
                forecasts[uid] = Forecast(t_s=horizon, pos_m=fc_pos[i], half_width_m=half_width, setpoint_m=fc_pos[i], model=MODEL, level=0.9)
        conflicts = [self._conflict(k, t_s) for k in range(self.alerts) if present[2 * k] and present[2 * k + 1]]
        snap = LiveSnapshot(t_s=t_s, forecasts=forecasts, vehicles=vehicles, errors=errors)
        return CycleResult(snapshot=snap, conflicts=LiveConflictSet(conflicts, len(conflicts), False))

    def _conflict(self, k: int, t_s: float) -> LiveConflict:
        ttl = 5.0 + 7.0 * k + 10.0 * (math.sin(0.05 * t_s + k) + 1.0)
        c = Conflict(2 * k, 2 * k + 1, t_s + ttl, t_s + ttl + 8.0, t_s + ttl + 3.0, 12.0 + k, 3.0, 50.0, 15.0)
        return LiveConflict(self.uids[2 * k], self.uids[2 * k + 1], c, ttl, ALERT_LEVELS[k % len(ALERT_LEVELS)])


def _vehicle(uid: str, sysid: int, pos: tuple[float, ...], vel: tuple[float, ...], t_s: float) -> VehicleInfo:
    return VehicleInfo(
        uid=uid,
        sysid=sysid,
        compid=1,
        address=uid.split("@", 1)[1],
        vehicle_type="paper-quadrotor",
        link_state=LinkState.LIVE,
        armed=True,
        mode="MISSION",
        landed_state=LandedState.IN_AIR,
        mav_type=2,
        autopilot=12,
        position_enu_m=(pos[0], pos[1], pos[2]),
        velocity_enu_m_s=(vel[0], vel[1], vel[2]),
        position_t_s=t_s - 0.02,
        setpoint_enu_m=None,
        setpoint_velocity_enu_m_s=None,
        setpoint_yaw_rad=None,
        wind_enu_m_s=None,
        last_heartbeat_age_s=0.3,
        data_age_s=0.02,
        messages=1000,
        reboots=0,
        out_of_order=0,
        position_source="local",
    )
