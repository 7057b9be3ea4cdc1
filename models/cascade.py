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

Everything is batched over candidates (B): one call flies B parameter sets along one flight,
``simulate`` (B, P) -> (B, N, 3), a Python loop over time steps only. The fit (:func:`fit`) is
scipy's ``least_squares`` on the open-loop position error, its Jacobian's candidates flown as one
batch.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

from sim.flight import Flight
from trajcast.errors import ModelError

log = logging.getLogger(__name__)

DT_S = 0.01  # the model's integration step (s); flights are resampled to it
G_M_S2 = 9.81
MAX_THRUST_G = 2.5  # thrust command cap, in g
INITIAL_VELOCITY_ROWS = 3  # the initial velocity from the first rows' displacement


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
class Grid:
    """One flight on the model's step: setpoints and measured positions (N, 3), and where it starts."""

    t_s: NDArray[np.float64]  # (N,) from 0, DT_S apart
    sp_m: NDArray[np.float64]  # (N, 3)
    pos_m: NDArray[np.float64]  # (N, 3) measured
    p0_m: NDArray[np.float64]  # (3,)
    v0_m_s: NDArray[np.float64]  # (3,)

    @classmethod
    def of(cls, flight: Flight) -> Grid:
        t = flight.t_s - flight.t_s[0]
        if t.size < 2 * INITIAL_VELOCITY_ROWS or not np.all(np.diff(t) > 0):
            raise ModelError(f"{_name(flight)}: a cascade fit needs a flight of increasing times, at least {2 * INITIAL_VELOCITY_ROWS} rows")
        grid = np.arange(0.0, t[-1] + 1e-9, DT_S)
        sp = np.column_stack([np.interp(grid, t, flight.pos_d_m[:, i]) for i in range(3)])
        pos = np.column_stack([np.interp(grid, t, flight.pos_m[:, i]) for i in range(3)])
        k = INITIAL_VELOCITY_ROWS
        v0 = (flight.pos_m[k] - flight.pos_m[0]) / (t[k] - t[0])
        return cls(grid, sp, pos, flight.pos_m[0].astype(np.float64), v0)


def simulate(theta: NDArray[np.float64], grid: Grid, gains: CascadeGains = CascadeGains()) -> NDArray[np.float64]:
    """Open-loop positions of B parameter sets along one flight: theta (B, P) -> (B, N, 3)."""
    theta = np.atleast_2d(np.asarray(theta, dtype=np.float64))
    b, n = theta.shape[0], grid.t_s.size
    h = DT_S
    # inputs per candidate: the delayed setpoint, its derivative, the step the motors cut at
    lag_t = grid.t_s[None, :] - theta[:, I_LAT, None]  # (B, N)
    sp = np.stack([np.interp(lag_t.ravel(), grid.t_s, grid.sp_m[:, i]).reshape(b, n) for i in range(3)], axis=-1)  # (B, N, 3)
    vsp = np.gradient(sp, h, axis=1)
    z_ground = float(grid.p0_m[2])
    above = sp[..., 2] > z_ground + theta[:, I_CUT, None]  # (B, N)
    last_above = np.where(above.any(axis=1), n - 1 - np.argmax(above[:, ::-1], axis=1), -1)
    cut = last_above + 1  # (B,) from this step on, no thrust

    a_ff = h / (theta[:, I_TFF] + h)  # (B,)
    a_f = h / (theta[:, I_TF] + h)
    wa = theta[:, I_WA]
    kff, cd = theta[:, I_FF], theta[:, I_CD]
    kpvz, kivz, u0 = theta[:, I_KPVZ], theta[:, I_KIVZ], theta[:, I_U0]
    gn = gains

    p = np.repeat(grid.p0_m[None], b, axis=0)  # (B, 3)
    v = np.repeat(grid.v0_m_s[None], b, axis=0)
    att, datt, i_v = np.zeros((b, 2)), np.zeros((b, 2)), np.zeros((b, 2))
    i_zp, i_zv, f = np.zeros(b), np.zeros(b), np.zeros(b)
    vff = np.zeros((b, 3))
    grounded = np.ones(b, dtype=bool)
    out = np.empty((b, n, 3))
    for k in range(n):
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
            p[below, 2] = z_ground
            v[below, 2] = np.maximum(v[below, 2], 0.0)
            v[below, :2] = 0.0
            grounded |= below
    return out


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
        pos = simulate(self.theta[None], grid, self.gains)[0]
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
        parts = [(simulate(thetas, g, gains)[:, 1:] - g.pos_m[None, 1:]).reshape(thetas.shape[0], -1) for g in grids]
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
