"""Running the batched kernel: whole flights for datasets, or period by period for live vehicles.

The integrator settings (Delta t = 0.01 s, the paper's controller rate, and the plant substeps) and
everything stateful live here; the equations are in :mod:`sim.dynamics` (reference) and
:mod:`sim.kernel` (batched).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sim import kernel
from sim.dynamics import N_REF, N_STATE, hover_state
from sim.mobility import DesiredTrajectory
from sim.params import VehicleParams
from sim.wind import DrydenWind
from trajcast.errors import ConfigError

DT_S = 0.01  # the paper's controller period
CHUNK_STEPS = 32  # periods per kernel call: keeps the per-call arrays in cache


@dataclass(frozen=True)
class SimConfig:
    dt_s: float = DT_S
    substeps: int = 1

    def __post_init__(self) -> None:
        if not (0.0 < self.dt_s <= 0.1):
            raise ConfigError(f"dt_s must be in (0, 0.1], got {self.dt_s}")
        if not (1 <= self.substeps <= 100):
            raise ConfigError(f"substeps must be in [1, 100], got {self.substeps}")


def latency_steps(params: VehicleParams, dt_s: float) -> int:
    return round(params.setpoint_latency_s / dt_s)


def initial_states(traj: DesiredTrajectory, params: list[VehicleParams]) -> NDArray[np.float64]:
    """(B, 16): each vehicle level at its first setpoint, moving with its first desired velocity."""
    return np.array([hover_state(traj.pos_m[b, 0], traj.yaw_rad[b, 0], p, traj.vel_m_s[b, 0]) for b, p in enumerate(params)])


@dataclass
class FlightResult:
    """What a batch of flights produced: true and measured position and the wind, (B, N, 3)."""

    pos_true_m: NDArray[np.float64]
    pos_measured_m: NDArray[np.float64]
    wind_m_s: NDArray[np.float64]


def fly(
    traj: DesiredTrajectory,
    wind: DrydenWind,
    params: list[VehicleParams],
    rngs: list[np.random.Generator] | None = None,
    config: SimConfig = SimConfig(),
    state0: NDArray[np.float64] | None = None,
) -> FlightResult:
    """Fly B vehicles along their desired trajectories sampled every ``config.dt_s``.

    Each vehicle's position noise is drawn from its own generator in ``rngs`` (needed only when a
    profile has noise), so a vehicle flown alone gives the same flight as in a batch.
    """
    b, n = traj.pos_m.shape[:2]
    if len(params) != b or wind.n_vehicles != b:
        raise ConfigError(f"batch sizes differ: {b} trajectories, {len(params)} profiles, {wind.n_vehicles} winds")
    if n > 1 and not np.isclose(traj.t_s[1] - traj.t_s[0], config.dt_s):
        raise ConfigError(f"trajectory step {traj.t_s[1] - traj.t_s[0]} s differs from the simulator's dt {config.dt_s} s")
    refs = traj.as_refs()
    delays = np.array([latency_steps(p, config.dt_s) for p in params])
    if np.any(delays > 0):  # the controller sees the setpoint issued `delay` periods earlier
        idx = np.clip(np.arange(n)[None, :] - delays[:, None], 0, None)
        refs = np.take_along_axis(refs, idx[:, :, None], axis=1)
    noise = None
    stds = np.array([p.position_noise_std_m for p in params])
    if np.any(stds > 0):
        if rngs is None or len(rngs) != b:
            raise ConfigError("position noise needs one random generator per vehicle")
        noise = np.stack([rng.normal(0.0, std, size=(n, 3)) if std > 0 else np.zeros((n, 3)) for rng, std in zip(rngs, stds, strict=True)])
    state = initial_states(traj, params) if state0 is None else np.array(state0, dtype=float)
    packed = kernel.pack_params(params, config.dt_s)
    pos = np.empty((b, n, 3))
    wnd = np.empty((b, n, 3))
    for k0 in range(0, n, CHUNK_STEPS):
        k1 = min(n, k0 + CHUNK_STEPS)
        chunk_noise = None if noise is None else noise[:, k0:k1]
        pos[:, k0:k1], wnd[:, k0:k1] = kernel.run(
            state, refs[:, k0:k1], packed, wind, traj.t_s[0] + k0 * config.dt_s, config.dt_s, config.substeps, chunk_noise
        )
    measured = pos if noise is None else pos + noise
    return FlightResult(pos, measured, wnd)


class Simulator:
    """B vehicles advanced period by period (for live, real-time use).

    ``step(refs)`` takes each vehicle's current setpoint (B, 11) and applies its latency through a
    delay line; position noise comes from one generator for the whole batch.
    """

    def __init__(
        self,
        params: list[VehicleParams],
        wind: DrydenWind,
        state0: NDArray[np.float64],
        config: SimConfig = SimConfig(),
        seed: int | None = None,
        t0_s: float = 0.0,
    ) -> None:
        self.params = list(params)
        if wind.n_vehicles != len(self.params):  # the compiled kernel indexes the wind by vehicle, unchecked
            raise ConfigError(f"wind: drawn for {wind.n_vehicles} vehicles, the simulation has {len(self.params)}")
        self.wind = wind
        self.config = config
        self.state = np.array(state0, dtype=float).reshape(len(self.params), N_STATE)
        self.t_s = float(t0_s)
        self._packed = kernel.pack_params(self.params, config.dt_s)
        self._delays = np.array([latency_steps(p, config.dt_s) for p in self.params])
        self._line = np.zeros((int(self._delays.max()) + 1, len(self.params), N_REF))
        self._head = -1  # nothing pushed yet
        self._stds = np.array([p.position_noise_std_m for p in self.params])
        self._rng = np.random.default_rng(seed)

    @property
    def n_vehicles(self) -> int:
        return len(self.params)

    def step(self, refs: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Advance one period; returns (measured position, wind), each (B, 3), at the period's start."""
        refs = np.asarray(refs, dtype=float).reshape(self.n_vehicles, N_REF)
        depth = self._line.shape[0]
        if self._head < 0:
            self._line[:] = refs  # before any history, the first setpoint stands for the past
        self._head = (self._head + 1) % depth
        self._line[self._head] = refs
        delayed = self._line[(self._head - self._delays) % depth, np.arange(self.n_vehicles)]
        noise = None
        if np.any(self._stds > 0):
            noise = (self._rng.standard_normal((self.n_vehicles, 3)) * self._stds[:, None])[:, None, :]
        pos, wnd = kernel.run(self.state, delayed[:, None, :], self._packed, self.wind, self.t_s, self.config.dt_s, self.config.substeps, noise)
        self.t_s += self.config.dt_s
        measured = pos[:, 0] if noise is None else pos[:, 0] + noise[:, 0]
        return measured, wnd[:, 0]
