"""A PID-cascade closed loop, fitted to flights: the Crazyflie-like physics of a small quadrotor.

The calibrated profile of :mod:`models.sysid` flies the paper's PD position controller; fitted to a
real Crazyflie it reaches only about 0.9x the delayed-setpoint baseline on other flights (0.72x even
fitted on the flight it is scored on), its error mostly in altitude at take-off and landing. The
Crazyflie's own position controller is a cascade, and that structure is what this model flies:

    xy, per axis:  v_cmd = clip(kp (s - p), +-v_max) + k_ff * v_ff      P position, capped, feed-forward
                   tilt  = clip(atan((kp_v e_v + ki_v I_v) / g), +-tilt_max)   PI velocity, I only airborne
                   tilt'' = w^2 (tilt_cmd - tilt) - 2 w tilt'                  attitude, critically damped
                   a     = f sin(tilt) - c_d v
    z:             v_z_cmd = clip(kp_z e_z + ki_z I_z, +-v_z_max)            PI position, capped
                   f_cmd = g (u0 + kp_vz e_vz + ki_vz I_vz), clipped [0, 2.5 g]; f lags it by tau_f
                   a_z   = f cos(tilt_x) cos(tilt_y) - g
    ground:        the vehicle sits at its first height until the thrust lifts it, and stops there
                   again; the motors cut from the last moment the setpoint is motor_cut_height_m
                   above the ground (the landing).

    s = the setpoint delayed by ``setpoint_latency_s``; v_ff its derivative through a low-pass of ``ff_time_constant_s``.

The controller's gains are fixed at the firmware's defaults (:class:`CascadeGains`); what a flight
identifies is the plant and the thrust path (:data:`FREE`). Both z integrators run from the start,
on the ground too: their wind-up is the take-off's lag and overshoot. Fitted on one real flight and
scored on eleven others of other shapes (``trajcast bench cascade``), it is about half the delayed
setpoint's error, where the profile of :mod:`models.sysid` is 0.9x.

Everything is batched (B): :func:`simulate` flies B flights, each with its own parameter set,
setpoints and start, theta (B, P) -> (B, N, 3), a Python loop over time steps only. The fit
(:func:`fit`) is scipy's ``least_squares`` on the open-loop position error, its Jacobian's candidates
flown as one batch along each flight. :class:`CascadeModel` (the ``cascade`` family) serves a fit:
the same simulator, B vehicles with one parameter set, from their state at the last known row.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch
from numpy.typing import NDArray
from scipy.optimize import least_squares

from models.base import POS, POS_D, OpenLoopModel
from sim.flight import Flight
from trajcast.errors import ModelError

log = logging.getLogger(__name__)

DT_S = 0.01  # the model's integration step (s); flights are resampled to it
G_M_S2 = 9.81
MAX_THRUST_G = 2.5  # thrust command cap, in g
INITIAL_VELOCITY_ROWS = 10  # a fitted flight's initial velocity and acceleration from its first 2 x 10 rows (0.2 s: noise)
REST_SPEED_M_S = 0.1  # slower than this at the start counts as at rest
GROUND_SETPOINT_MARGIN_M = 0.01  # on the ground, the setpoint is at or below the vehicle (the Crazyflie's sits 2-5 cm below its marker)
TAKE_OFF_CLIMB_M = 0.1  # and a take-off climbs at least this much above it later


@dataclass(frozen=True)
class CascadeGains:
    """The controller's fixed gains: the Crazyflie firmware's PID cascade defaults (its
    ``position_controller_pid.c``, converted from degrees and thrust counts to SI)."""

    kp_xy_per_s: float = 2.0  # position -> velocity command
    v_max_xy_m_s: float = 1.1  # velocity command cap
    kp_v_xy_m_s2_per_m_s: float = 4.28  # velocity -> tilt (25 deg per m/s, times g)
    ki_v_xy_m_s2_per_m: float = 0.17  # (1 deg per m of integrated error, times g)
    tilt_max_rad: float = 0.384  # 22 deg
    kp_z_per_s: float = 2.0
    ki_z_per_s2: float = 0.5
    v_max_z_m_s: float = 1.1


# the fitted parameters: name, initial value, lower and upper bound
FREE: tuple[tuple[str, float, float, float], ...] = (
    ("setpoint_latency_s", 0.05, 0.0, 0.6),
    ("ff_gain", 0.8, 0.0, 1.5),  # velocity feed-forward, xy
    ("ff_time_constant_s", 0.05, 0.0, 1.0),
    ("attitude_bandwidth_rad_s", 15.0, 3.0, 40.0),
    ("drag_per_s", 0.1, 0.0, 2.0),
    ("kp_vz_per_m_s", 0.7, 0.05, 4.0),  # vertical velocity -> thrust, in g per m/s
    ("ki_vz_per_m", 0.4, 0.0, 4.0),
    ("base_thrust_g", 0.95, 0.0, 1.3),  # the thrust command's constant part, in g
    ("thrust_lag_s", 0.05, 0.005, 0.5),
    ("motor_cut_height_m", 0.05, 0.0, 0.4),
)
NAMES = tuple(f[0] for f in FREE)
X0 = np.array([f[1] for f in FREE])
LOWER = np.array([f[2] for f in FREE])
UPPER = np.array([f[3] for f in FREE])
(I_LAT, I_FF, I_TFF, I_WA, I_CD, I_KPVZ, I_KIVZ, I_U0, I_TF, I_CUT) = range(len(FREE))


def _name(flight: Flight) -> str:
    return str(flight.meta.get("source", "a flight"))


@dataclass(frozen=True)
class Start:
    """Where B flights start: position, velocity and acceleration (B, 3), and whether each sits on
    the ground there (at rest: the thrust builds up from zero, the ground is that height) or flies
    (its controller's integrators and thrust at the equilibrium of that motion; no ground)."""

    pos_m: NDArray[np.float64]
    vel_m_s: NDArray[np.float64]
    acc_m_s2: NDArray[np.float64]
    on_ground: NDArray[np.bool_]  # (B,)


def starts_on_ground(sp_z_m: NDArray[np.float64], z0_m: float, speed_m_s: float) -> bool:
    """The take-off test: at rest, its setpoint at or below it, and a climb commanded later (a
    vehicle hovering at rest in the air has its setpoint where it is and no climb after)."""
    return bool(speed_m_s < REST_SPEED_M_S and sp_z_m[0] <= z0_m + GROUND_SETPOINT_MARGIN_M and sp_z_m.max() > z0_m + TAKE_OFF_CLIMB_M)


@dataclass(frozen=True)
class Grid:
    """One flight on the model's step: setpoints and measured positions (N, 3), and its start."""

    t_s: NDArray[np.float64]  # (N,) from 0, DT_S apart
    sp_m: NDArray[np.float64]  # (N, 3)
    pos_m: NDArray[np.float64]  # (N, 3) measured
    start: Start  # of one flight (B = 1)

    @classmethod
    def of(cls, flight: Flight) -> Grid:
        t = flight.t_s - flight.t_s[0]
        if t.size < 2 * INITIAL_VELOCITY_ROWS + 1 or not np.all(np.diff(t) > 0):
            raise ModelError(f"{_name(flight)}: a cascade fit needs a flight of increasing times, at least {2 * INITIAL_VELOCITY_ROWS + 1} rows")
        grid = np.arange(0.0, t[-1] + 1e-9, DT_S)
        sp = np.column_stack([np.interp(grid, t, flight.pos_d_m[:, i]) for i in range(3)])
        pos = np.column_stack([np.interp(grid, t, flight.pos_m[:, i]) for i in range(3)])
        k = INITIAL_VELOCITY_ROWS
        p0, p1, p2 = flight.pos_m[0], flight.pos_m[k], flight.pos_m[2 * k]
        dt = float(t[k] - t[0])
        v0 = (-3.0 * p0 + 4.0 * p1 - p2) / (2.0 * dt)  # one-sided second order: exact for a constant acceleration
        a0 = (p0 - 2.0 * p1 + p2) / dt**2
        ground = starts_on_ground(sp[:, 2], float(p0[2]), float(np.linalg.norm(v0)))
        if ground:
            v0, a0 = np.zeros(3), np.zeros(3)
        return cls(grid, sp, pos, Start(p0[None].astype(np.float64), v0[None], a0[None], np.array([ground])))


def _delayed(sp_m: NDArray[np.float64], steps: NDArray[np.float64]) -> NDArray[np.float64]:
    """(B, N, 3) setpoints ``steps`` (B,) grid steps earlier, linear between steps, the first held before the start."""
    n = sp_m.shape[1]
    rows = np.clip(np.arange(n)[None, :] - steps[:, None], 0.0, n - 1)  # (B, N)
    i0 = np.minimum(np.floor(rows).astype(np.intp), max(n - 2, 0))
    w = (rows - i0)[..., None]
    i1 = np.minimum(i0 + 1, n - 1)
    take = np.take_along_axis
    return take(sp_m, i0[..., None], axis=1) * (1.0 - w) + take(sp_m, i1[..., None], axis=1) * w


def simulate(theta: NDArray[np.float64], sp_m: NDArray[np.float64], start: Start, k0: int = 0, gains: CascadeGains = CascadeGains()) -> NDArray[np.float64]:
    """Open-loop positions of B flights, each its own parameter set, from grid step ``k0`` on:
    theta (B, P), setpoints (N, 3) shared or (B, N, 3) on the DT_S grid -> (B, N, 3) (rows before k0
    are the start position)."""
    theta = np.atleast_2d(np.asarray(theta, dtype=np.float64))
    b = theta.shape[0]
    sp_m = np.broadcast_to(sp_m, (b, *sp_m.shape[-2:])) if sp_m.ndim == 2 else sp_m
    n = sp_m.shape[1]
    h, gn = DT_S, gains
    # inputs: the delayed setpoint, its derivative, the step the motors cut at (a landing, only where there is a ground)
    sp = _delayed(sp_m, theta[:, I_LAT] / h)
    vsp = np.gradient(sp, h, axis=1) if n > 1 else np.zeros_like(sp)
    on_ground = np.broadcast_to(start.on_ground, (b,))
    z_ground = np.where(on_ground, np.broadcast_to(start.pos_m[:, 2], (b,)), -np.inf)
    above = (sp[..., 2] > z_ground[:, None] + theta[:, I_CUT, None]) & (np.arange(n) >= k0)[None]  # (B, N)
    last_above = np.where(above.any(axis=1), n - 1 - np.argmax(above[:, ::-1], axis=1), k0 - 1)
    cut = np.where(on_ground, last_above + 1, n + 1)  # (B,) from this step on, no thrust

    a_ff = h / (theta[:, I_TFF] + h)  # (B,)
    a_f = h / (theta[:, I_TF] + h)
    wa = theta[:, I_WA]
    kff, cd = theta[:, I_FF], theta[:, I_CD]
    kpvz, kivz, u0 = theta[:, I_KPVZ], theta[:, I_KIVZ], theta[:, I_U0]

    p = np.array(np.broadcast_to(start.pos_m, (b, 3)), dtype=np.float64)
    v = np.array(np.broadcast_to(start.vel_m_s, (b, 3)), dtype=np.float64)
    acc0 = np.broadcast_to(start.acc_m_s2, (b, 3))
    # the equilibrium of the start's motion: thrust and tilt that make its acceleration, the
    # integrators that hold them, the feed-forward settled
    f = np.linalg.norm(acc0 + np.column_stack([cd[:, None] * v[:, :2], np.full(b, G_M_S2)]), axis=1)
    att = np.clip(np.arcsin(np.clip((acc0[:, :2] + cd[:, None] * v[:, :2]) / np.maximum(f, 1e-9)[:, None], -1.0, 1.0)), -gn.tilt_max_rad, gn.tilt_max_rad)
    vff = vsp[:, 0].copy()
    for j in range(k0):  # the feed-forward's low-pass, run over the setpoints before the start
        vff += a_ff[:, None] * (vsp[:, j] - vff)
    i_v = np.zeros((b, 2))  # not the tilt's equilibrium: tracking, the velocity error is the P term's, the slow integrator's mean is about 0
    i_zp = (v[:, 2] - gn.kp_z_per_s * (sp[:, k0, 2] - p[:, 2])) / gn.ki_z_per_s2
    i_zv = np.where(kivz > 1e-9, (f / G_M_S2 - u0) / np.maximum(kivz, 1e-9), 0.0)
    datt = np.zeros((b, 2))
    grounded = on_ground.copy()
    rest = on_ground
    for arr in (v, att, i_v, vff):
        arr[rest] = 0.0
    f[rest], i_zp[rest], i_zv[rest] = 0.0, 0.0, 0.0

    out = np.empty((b, n, 3))
    out[:, :k0] = p[:, None]
    for k in range(k0, n):
        out[:, k] = p
        vff += a_ff[:, None] * (vsp[:, k] - vff)
        # xy: P position (capped) + feed-forward -> PI velocity -> tilt (capped) -> attitude
        vc = np.clip(gn.kp_xy_per_s * (sp[:, k, :2] - p[:, :2]), -gn.v_max_xy_m_s, gn.v_max_xy_m_s) + kff[:, None] * vff[:, :2]
        ev = vc - v[:, :2]
        i_v += np.where(grounded[:, None], 0.0, ev * h)
        tilt_cmd = np.clip(np.arctan((gn.kp_v_xy_m_s2_per_m_s * ev + gn.ki_v_xy_m_s2_per_m * i_v) / G_M_S2), -gn.tilt_max_rad, gn.tilt_max_rad)
        # z: PI position (capped) -> PI velocity -> thrust, lagged
        ez = sp[:, k, 2] - p[:, 2]
        i_zp += ez * h
        evz = np.clip(gn.kp_z_per_s * ez + gn.ki_z_per_s2 * i_zp, -gn.v_max_z_m_s, gn.v_max_z_m_s) - v[:, 2]
        i_zv += evz * h
        f_cmd = np.clip(G_M_S2 * (u0 + kpvz * evz + kivz * i_zv), 0.0, MAX_THRUST_G * G_M_S2)
        f_cmd = np.where(k >= cut, 0.0, f_cmd)
        f += a_f * (f_cmd - f)
        datt += (wa[:, None] ** 2 * (tilt_cmd - att) - 2.0 * wa[:, None] * datt) * h
        att += datt * h
        acc = np.empty((b, 3))
        acc[:, :2] = f[:, None] * np.sin(att) - cd[:, None] * v[:, :2]
        acc[:, 2] = f * np.cos(att[:, 0]) * np.cos(att[:, 1]) - G_M_S2
        grounded &= acc[:, 2] <= 0.0  # lift-off once the thrust exceeds the weight
        acc[grounded] = 0.0
        v[grounded] = 0.0
        v += acc * h
        p += v * h
        below = p[:, 2] < z_ground
        if below.any():  # touch-down: it stops on the ground
            p[below, 2] = z_ground[below]
            v[below, 2] = np.maximum(v[below, 2], 0.0)
            v[below, :2] = 0.0
            grounded |= below
    return out


def simulate_grid(theta: NDArray[np.float64], grid: Grid, gains: CascadeGains = CascadeGains()) -> NDArray[np.float64]:
    """B parameter sets along one flight: theta (B, P) -> (B, N, 3)."""
    return simulate(theta, grid.sp_m, grid.start, 0, gains)


def rmse_m(pred: NDArray[np.float64], true: NDArray[np.float64]) -> float:
    """3-D RMSE over every row but the first (the start is given)."""
    return float(np.sqrt(np.mean(np.sum((pred[1:] - true[1:]) ** 2, axis=-1))))


@dataclass(frozen=True)
class CascadeFit:
    theta: NDArray[np.float64]  # (P,) in FREE's order
    sigma: NDArray[np.float64]  # (P,) 1-sigma from the Gauss-Newton covariance (inf: not identified)
    rmse_m: float  # over the fitted flights
    evaluations: int
    gains: CascadeGains

    def parameters(self) -> dict[str, float]:
        return dict(zip(NAMES, (float(x) for x in self.theta), strict=True))

    def to_json(self) -> dict[str, object]:
        return {
            "fitted": self.parameters(),
            "sigma": dict(zip(NAMES, (float(s) if math.isfinite(s) else None for s in self.sigma), strict=True)),
            "gains": dataclasses.asdict(self.gains),
            "rmse_m": self.rmse_m,
            "evaluations": self.evaluations,
        }

    def predict(self, flight: Flight) -> NDArray[np.float64]:
        """(N, 3) the open-loop positions at the flight's own times."""
        grid = Grid.of(flight)
        pos = simulate_grid(self.theta[None], grid, self.gains)[0]
        t = flight.t_s - flight.t_s[0]
        return np.column_stack([np.interp(t, grid.t_s, pos[:, i]) for i in range(3)])


def fit(flights: Sequence[Flight], gains: CascadeGains = CascadeGains(), starts: int = 1, seed: int = 0, max_nfev: int = 60) -> CascadeFit:
    """Fit FREE to the flights' open-loop position error: ``least_squares`` (trust region, bounded)
    from ``starts`` points (the defaults, then jittered), each Jacobian flown as one batch."""
    from models.sysid import check_flights

    check_flights(flights)  # NaN, a hover, too short, off the 0.01 s step: one line each (CalibrationError)
    grids = [Grid.of(f) for f in flights]
    step = 1e-3 * np.maximum(UPPER - LOWER, 1e-3)
    evaluations = 0

    def residuals(thetas: NDArray[np.float64]) -> NDArray[np.float64]:  # (B, P) -> (B, R)
        nonlocal evaluations
        evaluations += thetas.shape[0]
        parts = [(simulate_grid(thetas, g, gains)[:, 1:] - g.pos_m[None, 1:]).reshape(thetas.shape[0], -1) for g in grids]
        r = np.concatenate(parts, axis=1)
        return np.where(np.isfinite(r), r, 10.0)

    def fun(x: NDArray[np.float64]) -> NDArray[np.float64]:
        return residuals(x[None])[0]

    def jac(x: NDArray[np.float64]) -> NDArray[np.float64]:
        sign = np.where(x + step <= UPPER, 1.0, -1.0)  # step inwards at an upper bound
        cand = np.vstack([x, x + np.diag(step * sign)])
        r = residuals(cand)
        return ((r[1:] - r[0]) / (step * sign)[:, None]).T

    rng = np.random.default_rng(seed)
    best = None
    for s in range(starts):
        x0 = X0 if s == 0 else np.clip(X0 * np.exp(rng.normal(0.0, 0.3, X0.size)), LOWER + 1e-6, UPPER - 1e-6)
        res = least_squares(fun, np.clip(x0, LOWER + 1e-9, UPPER - 1e-9), jac=jac, bounds=(LOWER, UPPER), max_nfev=max_nfev, x_scale="jac")
        log.debug("cascade fit start %d: cost %.4g after %d evaluations", s, res.cost, res.nfev)
        if best is None or res.cost < best.cost:
            best = res
    assert best is not None
    n_res = best.fun.size
    rmse = float(np.sqrt(2.0 * best.cost / (n_res / 3)))
    return CascadeFit(best.x, _sigma(best.x, best.jac, best.fun), rmse, evaluations, gains)


def _sigma(x: NDArray[np.float64], jac: NDArray[np.float64], res: NDArray[np.float64]) -> NDArray[np.float64]:
    """1-sigma of each parameter: the Gauss-Newton covariance of those off their bounds, inflated by
    the residuals' integrated autocorrelation time (they are far from independent at 100 Hz); inf for
    a parameter at a bound or one the flights do not constrain."""
    from models.sysid import _autocorrelation_time

    sigma = np.full(x.size, np.inf)
    inside = (x > LOWER + 1e-6 * (UPPER - LOWER)) & (x < UPPER - 1e-6 * (UPPER - LOWER))
    norms = np.linalg.norm(jac, axis=0)
    inside &= norms > 1e-9 * max(float(norms.max()), 1e-300)  # a step the finite difference does not see (the motor cut)
    if not inside.any():
        return sigma
    j = jac[:, inside]
    dof = max(res.size - int(inside.sum()), 1)
    tau = _autocorrelation_time(res)
    try:
        cov = np.linalg.inv(j.T @ j) * (float(res @ res) / dof) * tau
    except np.linalg.LinAlgError:
        return sigma
    d = np.diag(cov)
    sigma[inside] = np.where(d > 0, np.sqrt(np.abs(d)), np.inf)
    return sigma


# --- the model family: a fitted cascade as a forecaster ------------------------------------------


@dataclass(frozen=True)
class CascadeConfig:
    theta: tuple[float, ...] = tuple(float(x) for x in X0)  # the fitted parameters, in FREE's order
    gains: dict[str, float] = dataclasses.field(default_factory=lambda: dataclasses.asdict(CascadeGains()))
    dt_s: float = 0.1  # the row step; it flies at DT_S between rows

    def __post_init__(self) -> None:
        object.__setattr__(self, "theta", tuple(float(x) for x in self.theta))  # a JSON list rebuilds the same config
        k = self.dt_s / DT_S
        if not (self.dt_s > 0 and abs(k - round(k)) < 1e-6 and round(k) >= 1):
            raise ModelError(f"cascade model step must be a whole multiple of {DT_S} s, got {self.dt_s}")
        theta = np.asarray(self.theta, dtype=float)
        if theta.shape != X0.shape or not np.all(np.isfinite(theta)) or np.any(theta < LOWER - 1e-9) or np.any(theta > UPPER + 1e-9):
            raise ModelError(f"cascade parameters must be {X0.size} finite values within their bounds, got {list(self.theta)}")
        try:
            CascadeGains(**self.gains)
        except TypeError as err:
            raise ModelError(f"bad cascade gains: {err}") from err


class CascadeModel(OpenLoopModel):
    """The ``cascade`` family: a fitted :func:`fit` flown from the vehicle's state at the last known row.

    State at row n_known - 1 (rows dt_s apart): position; velocity and acceleration by backward
    differences of the known positions (at rest with one row); on the ground by
    :func:`starts_on_ground` only when a single row is known (a flight predicted from its first
    sample), else flying, its controller at the equilibrium of that motion. Between rows the
    setpoints are interpolated linearly onto the 0.01 s grid."""

    family: ClassVar[str] = "cascade"

    def __init__(self, config: CascadeConfig) -> None:
        super().__init__()
        self.config = config
        self.dt_s = config.dt_s
        self.substeps = round(config.dt_s / DT_S)
        self.gains = CascadeGains(**config.gains)
        self.register_buffer("theta", torch.tensor(config.theta, dtype=torch.float64))  # (P,) the fitted parameters
        self.history = math.ceil(float(config.theta[I_LAT]) / self.dt_s) + 3

    @classmethod
    def from_fit(cls, fit: CascadeFit, dt_s: float = 0.1) -> CascadeModel:
        return cls(CascadeConfig(tuple(float(x) for x in fit.theta), dataclasses.asdict(fit.gains), dt_s))

    def hparams(self) -> dict[str, Any]:
        return dataclasses.asdict(self.config)

    @torch.inference_mode()
    def rollout_fast(self, x: torch.Tensor, n_known: int = 1) -> torch.Tensor:
        """Open loop from the state at row n_known - 1: (B, N, 10) -> (B, N, 3)."""
        if n_known < 1:
            raise ModelError(f"open-loop prediction needs at least the initial position (n_known >= 1), got {n_known}")
        xn = x.detach().double().numpy()
        b, n, _ = xn.shape
        out = xn[..., POS].copy()
        if n_known >= n:
            return torch.from_numpy(out).to(x.dtype)
        origin = xn[:, 0, POS].copy()  # relative to it: the same motion anywhere
        sp_rows = xn[..., POS_D] - origin[:, None]
        pos_rows = xn[..., POS] - origin[:, None]
        sub = self.substeps
        g = np.arange((n - 1) * sub + 1) / sub  # grid steps in rows
        i0 = np.minimum(np.floor(g).astype(np.intp), max(n - 2, 0))
        w = (g - i0)[None, :, None]
        sp_grid = sp_rows[:, i0] * (1.0 - w) + sp_rows[:, np.minimum(i0 + 1, n - 1)] * w  # (B, G, 3)
        k = n_known - 1
        p = pos_rows[:, : k + 1]
        vel, acc = np.zeros((b, 3)), np.zeros((b, 3))
        if k >= 2:
            vel = (3.0 * p[:, k] - 4.0 * p[:, k - 1] + p[:, k - 2]) / (2.0 * self.dt_s)
            acc = (p[:, k] - 2.0 * p[:, k - 1] + p[:, k - 2]) / self.dt_s**2
        elif k == 1:
            vel = (p[:, 1] - p[:, 0]) / self.dt_s
        ground = np.array([n_known == 1 and starts_on_ground(sp_rows[i, :, 2], float(p[i, k, 2]), 0.0) for i in range(b)], dtype=bool)
        start = Start(p[:, k].copy(), vel, acc, ground)
        theta = np.repeat(self.theta.numpy()[None], b, axis=0)
        flown = simulate(theta, sp_grid, start, k * sub, self.gains)  # (B, G, 3)
        out[:, n_known:] = flown[:, n_known * sub :: sub] + origin[:, None]
        return torch.from_numpy(out).to(x.dtype)
