"""The calibrated physics model as a forecaster: the ``physics`` family.

A profile identified by ``trajcast calibrate`` (:mod:`models.sysid`) predicts a flight by flying it:
the batched simulator (:mod:`sim.kernel`) at its 0.01 s period, from the vehicle's estimated state
at the last known row, along the setpoints, in the wind of that row (held). Nothing is learned by
gradient descent; the "weights" are the identified parameters, so the registry stores, verifies and
rebuilds it like any other family.

    window (B, L, 10) raw rows  ->  next_position  ->  (B, 3)
    x (B, N, 10), n_known       ->  rollout_fast   ->  (B, N, 3)

State at the last known row t0 (rows are the model step apart): position p(t0); velocity by the
three-point backward difference of the known positions (two points when only two are known, at rest
with one); roll and pitch from the acceleration of the last three positions through the
controller's own inverse (clipped to the profile's tilt limit); body rates zero; thrust balancing
that acceleration. The setpoints between rows are interpolated linearly, delayed by the profile's
latency (continuously, as in calibration), their velocity the rows' central differences with a
3-row running median (a setpoint jump is a step, not a velocity: :func:`models.sysid.setpoint_refs`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
import torch
from numpy.typing import NDArray
from scipy.ndimage import median_filter

from models.base import POS, POS_D, PSI_D, WIND, OpenLoopModel
from models.sysid import SIM_DT_S, apply, pack, theta_of
from sim import kernel
from sim.params import VehicleParams, load_profile
from sim.wind import DrydenWind
from trajcast.defaults import DEFAULT_VEHICLE_TYPE
from trajcast.errors import ModelError, ProfileError

CHUNK_STEPS = 256  # simulator periods per kernel call: bounds the references held at once
MEDIAN_ROWS = 3


def _default_profile() -> dict[str, Any]:
    return load_profile(DEFAULT_VEHICLE_TYPE).to_dict()


@dataclass(frozen=True)
class PhysicsConfig:
    profile: dict[str, Any] = field(default_factory=_default_profile)  # the base profile (VehicleParams.to_dict()); its free parameters are the weights
    dt_s: float = 0.1
    history_rows: int = 0  # 0: enough rows for the latency and the state estimate

    def __post_init__(self) -> None:
        k = self.dt_s / SIM_DT_S
        if not (self.dt_s > 0 and abs(k - round(k)) < 1e-6 and round(k) >= 1):
            raise ModelError(f"physics model step must be a whole multiple of the simulator's {SIM_DT_S} s, got {self.dt_s}")
        if self.history_rows < 0:
            raise ModelError(f"history_rows must be >= 0, got {self.history_rows}")


class PhysicsModel(OpenLoopModel):
    family: ClassVar[str] = "physics"

    def __init__(self, config: PhysicsConfig) -> None:
        super().__init__()
        self.config = config
        profile = dict(config.profile)
        try:
            self.base = VehicleParams.from_dict(profile, name=str(profile.get("name", "calibrated")))
        except ProfileError as err:
            raise ModelError(f"physics model: {err}") from err
        self.dt_s = config.dt_s
        self.substeps = round(config.dt_s / SIM_DT_S)
        self.register_buffer("theta", torch.tensor(theta_of(self.base), dtype=torch.float64))  # (P,) the identified parameters
        self.history = config.history_rows or self._rows_needed()

    @classmethod
    def from_profile(cls, profile: VehicleParams, dt_s: float = 0.1) -> PhysicsModel:
        return cls(PhysicsConfig(profile.to_dict(), dt_s))

    def _rows_needed(self) -> int:
        return math.ceil(self.base.setpoint_latency_s / self.dt_s) + 3

    def hparams(self) -> dict[str, Any]:
        return dataclasses.asdict(self.config)

    @property
    def profile(self) -> VehicleParams:
        """The base profile with the free parameters of the weights."""
        return apply(self.base, self.theta.tolist())

    # --- prediction -----------------------------------------------------------------------------

    @torch.inference_mode()
    def rollout_fast(self, x: torch.Tensor, n_known: int = 1) -> torch.Tensor:
        """Open loop from the state at row n_known - 1: (B, N, 10) -> (B, N, 3)."""
        xn = x.detach().double().numpy()
        out = simulate_rows(self.profile, xn, n_known, self.dt_s, self.substeps)
        return torch.from_numpy(out).to(x.dtype)


def _row_refs(xn: NDArray[np.float64], origin: NDArray[np.float64], dt_s: float) -> NDArray[np.float64]:
    """(B, N, 11) references at the rows (setpoint relative to origin, velocity, acceleration, yaw, yaw rate)."""
    b, n, _ = xn.shape
    refs = np.zeros((b, n, 11))
    refs[..., 0:3] = xn[..., POS_D] - origin[:, None]
    psi = np.unwrap(xn[..., PSI_D], axis=1)
    refs[..., 9] = psi
    if n > 1:
        vel = np.gradient(refs[..., 0:3], dt_s, axis=1)
        if n >= MEDIAN_ROWS:
            vel = median_filter(vel, size=(1, MEDIAN_ROWS, 1), mode="nearest")
        refs[..., 3:6] = vel
        refs[..., 6:9] = np.gradient(vel, dt_s, axis=1)
        refs[..., 10] = np.gradient(psi, dt_s, axis=1)
    return refs


def _initial_state(xn: NDArray[np.float64], origin: NDArray[np.float64], n_known: int, dt_s: float, params: VehicleParams) -> NDArray[np.float64]:
    """(B, 16) the estimated state at row n_known - 1 (module docstring)."""
    b = xn.shape[0]
    g = params.gravity_m_s2
    k = n_known - 1
    p = xn[:, : k + 1, POS] - origin[:, None]
    vel = np.zeros((b, 3))
    acc = np.zeros((b, 3))
    if k >= 2:
        vel = (3.0 * p[:, k] - 4.0 * p[:, k - 1] + p[:, k - 2]) / (2.0 * dt_s)
        acc = (p[:, k] - 2.0 * p[:, k - 1] + p[:, k - 2]) / dt_s**2
    elif k == 1:
        vel = (p[:, 1] - p[:, 0]) / dt_s
    wind = xn[:, k, WIND]
    psi = xn[:, k, PSI_D]
    a_max = g * math.tan(params.max_tilt_rad)
    horiz = np.linalg.norm(acc[:, :2], axis=1, keepdims=True)
    acc[:, :2] *= np.minimum(1.0, a_max / np.maximum(horiz, 1e-12))
    acc[:, 2] = np.clip(acc[:, 2], -0.9 * g, (params.max_thrust_to_weight - 1.0) * g)
    thrust = np.sqrt(acc[:, 0] ** 2 + acc[:, 1] ** 2 + (acc[:, 2] + g) ** 2)
    s, c = np.sin(psi), np.cos(psi)
    tilt = params.max_tilt_rad
    state = np.zeros((b, 16))
    state[:, 0:3] = p[:, k]
    state[:, 3:6] = vel - wind  # the plant's velocity is relative to the air
    state[:, 6] = np.clip((-s * acc[:, 0] + c * acc[:, 1]) / thrust, -tilt, tilt)
    state[:, 7] = np.clip((-c * acc[:, 0] - s * acc[:, 1]) / thrust, -tilt, tilt)
    state[:, 8] = psi
    state[:, 12] = thrust
    return state


def simulate_rows(params: VehicleParams, xn: NDArray[np.float64], n_known: int, dt_s: float, substeps: int) -> NDArray[np.float64]:
    """The physics rollout on raw rows: xn (B, N, 10) float64, rows dt_s apart -> (B, N, 3)."""
    if n_known < 1:
        raise ModelError(f"open-loop prediction needs at least the initial position (n_known >= 1), got {n_known}")
    b, n, _ = xn.shape
    out = xn[..., POS].copy()
    if n_known >= n:
        return out
    origin = xn[:, 0, POS].copy()  # positions relative to it: the simulator's float64 is then far from its limits anywhere
    refs = _row_refs(xn, origin, dt_s)
    state = _initial_state(xn, origin, n_known, dt_s, params)
    packed = pack(params, theta_of(params)[None])
    packed = np.repeat(packed, b, axis=0)
    wind = DrydenWind.constant(xn[:, n_known - 1, WIND])
    latency_rows = params.setpoint_latency_s / dt_s
    first = (n_known - 1) * substeps  # simulator period of the last known row
    last = (n - 1) * substeps
    for s0 in range(first, last, CHUNK_STEPS):
        s1 = min(last, s0 + CHUNK_STEPS)
        rows = np.arange(s0, s1) / substeps - latency_rows  # fractional row each period's controller sees
        rows = np.clip(rows, 0.0, n - 1)
        i0 = np.minimum(np.floor(rows).astype(np.intp), max(n - 2, 0))
        w = (rows - i0)[None, :, None]
        chunk = refs[:, i0] * (1.0 - w) + refs[:, np.minimum(i0 + 1, n - 1)] * w  # (B, K, 11)
        pos, _ = kernel.run(state, chunk, packed, wind, s0 * SIM_DT_S, SIM_DT_S)
        # pos[:, j] is the position at the start of period s0 + j; rows fall on whole multiples of substeps
        periods = np.arange(s0, s1)
        at_row = periods[(periods % substeps == 0) & (periods // substeps >= n_known)]
        out[:, at_row // substeps] = pos[:, at_row - s0] + origin[:, None]
    out[:, n - 1] = state[:, 0:3] + origin  # the state after the last period is the last row's position
    return out
