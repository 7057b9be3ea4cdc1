"""System identification: a vehicle type's closed-loop dynamics from its flight logs.

``trajcast calibrate`` fits the parameters of the physics model (:mod:`sim.dynamics`) that a
vehicle's response to its setpoints depends on, by minimising the open-loop simulation error of the
batched simulator (:mod:`sim.kernel`) over whole flights: every candidate parameter set flies every
flight from its first measured position, with only the setpoints (and the flight's mean wind) as
input, and the cost is the squared distance to the measured positions at every sample.

What positions and setpoints identify, and what they cannot (docs/models.md has the figures):

- **Identified**: the position loop per axis group (``kp_pos``, ``kd_pos`` horizontally and
  vertically), the transport delay (``setpoint_latency_s``), how much of the setpoint's velocity the
  controller feeds forward (``velocity_feedforward_gain``), and the roll/pitch loop's bandwidth
  (natural frequency, damping kept at :data:`ATTITUDE_DAMPING`). Delay, feed-forward and attitude
  bandwidth trade against each other (all three make the response later), so the cost has ridges and
  several minima: a global search (scipy's differential evolution, every generation one batched
  simulator call) comes first, then a local least-squares polish.
- **Not identifiable from positions and setpoints**: mass and inertia (the controller multiplies its
  gains by them, so they cancel), linear drag in calm air (it adds to ``kd_pos`` exactly, and changes
  the feed-forward gain: it is absorbed there and left at the base profile's value), thrust and tilt
  limits (they matter only when a flight saturates them; kept from the base profile), the yaw loop
  (there is no yaw in the position data). They are copied from the base profile, and the report
  says so.

Uncertainty: the Gauss-Newton covariance s^2 (J^T J)^-1 at the optimum, inflated by the residuals'
integrated autocorrelation time (neighbouring samples of a flight are far from independent; without
the correction the intervals would be several times too narrow). A parameter whose standard deviation
exceeds half its value is reported as not identified by these flights.

Bad input is refused before any fit: flights shorter than :data:`MIN_DURATION_S`, setpoints that
hardly move (a hover identifies nothing), and a fit no closer than "at the setpoint" is refused after
it rather than reported as good.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numba
import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import median_filter
from scipy.optimize import differential_evolution, least_squares

from sim import kernel
from sim.flight import Flight
from sim.params import VehicleParams
from sim.wind import DrydenWind
from trajcast.errors import CalibrationError

log = logging.getLogger(__name__)

SIM_DT_S = 0.01  # the simulator's (and the paper's controller's) period; flights are resampled to it
ATTITUDE_DAMPING = 0.9  # damping ratio of the roll and pitch loops (paper-quadrotor's)
MIN_DURATION_S = 5.0
MIN_SETPOINT_RANGE_M = 0.2  # the setpoint must travel at least this far (5th to 95th percentile) on some axis
MAX_DELAY_BASELINE_S = 1.5
MAX_RESIDUAL_M = 1e3  # a candidate that flies away costs this much per sample, not infinity
STRESS_FACTOR = 5.0  # the stress test's bound: this times the flight's largest tracking error, plus the floor
STRESS_FLOOR_M = 1.0
SPIKE_SAMPLES = 5  # running median of the setpoint velocity (see setpoint_refs)
INITIAL_VELOCITY_SPAN_S = 0.05


@dataclass(frozen=True)
class FreeParameter:
    """One identified parameter: its name in the report, unit, bounds, and whether it is searched in log space."""

    name: str
    lo: float
    hi: float
    log_scale: bool
    doc: str


FREE: tuple[FreeParameter, ...] = (
    FreeParameter("kp_xy_1_s2", 0.1, 100.0, True, "horizontal position loop, proportional gain"),
    FreeParameter("kd_xy_1_s", 0.1, 100.0, True, "horizontal position loop, derivative gain"),
    FreeParameter("kp_z_1_s2", 0.1, 100.0, True, "vertical position loop, proportional gain"),
    FreeParameter("kd_z_1_s", 0.1, 100.0, True, "vertical position loop, derivative gain"),
    FreeParameter("setpoint_latency_s", 0.0, 1.0, False, "transport delay from setpoint to controller"),
    # at most 60 rad/s: the simulator's semi-implicit Euler at 0.01 s is stable for a damping of 0.9 only
    # below about 87 rad/s (h^2 w^2 < 4 - 4 zeta w h); a fit above that flew its own flight and diverged
    # from any other starting state (measured: bebop-like calibrated to 94.7 rad/s)
    FreeParameter("attitude_bandwidth_rad_s", 3.0, 60.0, True, "roll/pitch loop natural frequency"),
    FreeParameter("velocity_feedforward_gain", 0.0, 1.5, False, "share of the setpoint's velocity fed forward"),
)
FIXED_FROM_BASE = (
    "mass_kg",
    "inertia_kg_m2",
    "drag_coeff_n_s_m",
    "max_thrust_to_weight",
    "max_tilt_rad",
    "kp_att (yaw)",
    "kd_att (yaw)",
    "thrust/torque lags",
)


def apply(base: VehicleParams, theta: Sequence[float], *, name: str | None = None, description: str | None = None) -> VehicleParams:
    """The base profile with the free parameters ``theta`` (in :data:`FREE`'s order, physical units)."""
    kp_xy, kd_xy, kp_z, kd_z, latency, wn, ff = (float(v) for v in theta)
    return dataclasses.replace(
        base,
        name=name or base.name,
        description=description or base.description,
        kp_pos_1_s2=(kp_xy, kp_xy, kp_z),
        kd_pos_1_s=(kd_xy, kd_xy, kd_z),
        kp_att_1_s2=(wn * wn, wn * wn, base.kp_att_1_s2[2]),
        kd_att_1_s=(2.0 * ATTITUDE_DAMPING * wn, 2.0 * ATTITUDE_DAMPING * wn, base.kd_att_1_s[2]),
        setpoint_latency_s=latency,
        velocity_feedforward_gain=ff,
        position_noise_std_m=0.0,
    )


def theta_of(params: VehicleParams) -> NDArray[np.float64]:
    """The free parameters of a profile (inverse of :func:`apply` for profiles it made)."""
    return np.array(
        [
            params.kp_pos_1_s2[0],
            params.kd_pos_1_s[0],
            params.kp_pos_1_s2[2],
            params.kd_pos_1_s[2],
            params.setpoint_latency_s,
            math.sqrt(params.kp_att_1_s2[0]),
            params.velocity_feedforward_gain,
        ]
    )


# --- the batched open-loop simulation ------------------------------------------------------------


def setpoint_refs(t_s: NDArray[np.float64], pos_d_m: NDArray[np.float64], psi_d_rad: NDArray[np.float64]) -> NDArray[np.float64]:
    """(N, 11) simulator references (sim.dynamics layout) of a setpoint series on a uniform grid
    ``t_s``: the setpoint, its velocity and acceleration by central differences, yaw and yaw rate.

    A jump of the setpoint is a step, not a velocity: differencing it gives a spike a few samples
    long (25 m/s in a real Crazyflie star flight) that would saturate the simulated tilt and drop the
    vehicle. A running median over :data:`SPIKE_SAMPLES` samples removes such spikes and leaves
    smooth setpoint velocities as they are."""
    psi = np.unwrap(psi_d_rad)
    refs = np.zeros((t_s.size, 11))
    refs[:, 0:3] = pos_d_m
    refs[:, 9] = psi
    if t_s.size > 1:
        vel = np.gradient(pos_d_m, t_s, axis=0)
        if t_s.size >= SPIKE_SAMPLES:
            vel = median_filter(vel, size=(SPIKE_SAMPLES, 1), mode="nearest")
        refs[:, 3:6] = vel
        refs[:, 6:9] = np.gradient(vel, t_s, axis=0)
        refs[:, 10] = np.gradient(psi, t_s)
    return refs


def delay_refs(refs: NDArray[np.float64], latency_s: NDArray[np.float64], dt_s: float) -> NDArray[np.float64]:
    """(N, 11) references on a grid of step ``dt_s`` -> (B, N, 11) as B controllers see them, each
    ``latency_s[b]`` later: linear interpolation between rows (the delay is continuous), the first
    row held before the start."""
    n = refs.shape[0]
    pos = np.arange(n)[None, :] - np.asarray(latency_s, dtype=float)[:, None] / dt_s  # (B, N) fractional rows
    pos = np.clip(pos, 0.0, n - 1)
    if n == 1:
        return np.broadcast_to(refs, (pos.shape[0], 1, refs.shape[1])).copy()
    i0 = np.minimum(np.floor(pos).astype(np.intp), n - 2)
    out = np.empty((pos.shape[0], n, refs.shape[1]))
    _lerp_rows(np.ascontiguousarray(refs, dtype=float), i0, pos - i0, out)
    return out


@numba.njit(cache=True)
def _lerp_rows(refs: NDArray[np.float64], i0: NDArray[np.intp], w: NDArray[np.float64], out: NDArray[np.float64]) -> None:
    """out[b, k] = refs[i0[b, k]] (1 - w[b, k]) + refs[i0[b, k] + 1] w[b, k]: numpy's arithmetic, the
    same bits (no fast-math), in one pass instead of numpy's gathers and temporaries (measured: 5 to 12
    times faster at a calibration's 84 candidates by 2,000 to 10,000 rows, a third of its time)."""
    for b in range(i0.shape[0]):
        for k in range(i0.shape[1]):
            j, wk = i0[b, k], w[b, k]
            vk = 1.0 - wk
            for c in range(refs.shape[1]):
                out[b, k, c] = refs[j, c] * vk + refs[j + 1, c] * wk


def pack(base: VehicleParams, thetas: NDArray[np.float64]) -> NDArray[np.float64]:
    """(S, P) free parameters -> (S, N_PARAMS) packed simulator parameters at :data:`SIM_DT_S`, the
    latency left out (:func:`delay_refs` applies it). The same numbers as ``kernel.pack_params`` of
    :func:`apply`'s profiles (tests check it), without building S profiles."""
    thetas = np.atleast_2d(thetas)
    out = np.repeat(kernel.pack_params([base], SIM_DT_S), thetas.shape[0], axis=0)
    kp_xy, kd_xy, kp_z, kd_z, _latency, wn, ff = thetas.T
    out[:, kernel.P_KP : kernel.P_KP + 2] = kp_xy[:, None]
    out[:, kernel.P_KP + 2] = kp_z
    out[:, kernel.P_KD : kernel.P_KD + 2] = kd_xy[:, None]
    out[:, kernel.P_KD + 2] = kd_z
    out[:, kernel.P_KPA : kernel.P_KPA + 2] = (wn * wn)[:, None]
    out[:, kernel.P_KDA : kernel.P_KDA + 2] = (2.0 * ATTITUDE_DAMPING * wn)[:, None]
    out[:, kernel.P_FFV] = ff
    return out


def initial_state(pos_m: NDArray[np.float64], psi_rad: float, gravity_m_s2: float, vel_m_s: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
    """(16,) level at ``pos_m``, at rest or moving with ``vel_m_s`` (relative to the air), thrust balancing gravity."""
    s = np.zeros(16)
    s[0:3], s[8], s[12] = pos_m, psi_rad, gravity_m_s2
    if vel_m_s is not None:
        s[3:6] = vel_m_s
    return s


def initial_velocity(flight: Flight, span_s: float = INITIAL_VELOCITY_SPAN_S) -> NDArray[np.float64]:
    """The measured velocity at the flight's start, over its first ``span_s`` (a flight cut from the
    middle of another starts moving), relative to its mean wind."""
    k = max(1, round(span_s / SIM_DT_S))
    if flight.n_samples > 2 * k:  # one-sided second-order difference: exact for a constant acceleration (a start from rest gives 0)
        p0, p1, p2 = flight.pos_m[0], flight.pos_m[k], flight.pos_m[2 * k]
        v = (-3.0 * p0 + 4.0 * p1 - p2) / (2.0 * (flight.t_s[k] - flight.t_s[0]))
    else:
        v = np.zeros(3)
    return v - flight.wind_m_s.mean(axis=0)


def simulate_packed(packed: NDArray[np.float64], latency_s: NDArray[np.float64], refs: NDArray[np.float64], flight: Flight) -> NDArray[np.float64]:
    """Open-loop flights of S packed candidates along one flight's references: (S, N, 3) positions.

    The flight is on :data:`SIM_DT_S`, starts level at its first measured position with its measured
    initial velocity (:func:`initial_velocity`), in its mean wind, held."""
    s = packed.shape[0]
    state0 = initial_state(flight.pos_m[0], float(refs[0, 9]), float(packed[0, kernel.P_G]), initial_velocity(flight))
    state = np.repeat(state0[None], s, axis=0)
    wind = DrydenWind.constant(np.repeat(flight.wind_m_s.mean(axis=0)[None], s, axis=0))
    pos, _ = kernel.run(state, delay_refs(refs, latency_s, SIM_DT_S), packed, wind, float(flight.t_s[0]), SIM_DT_S)
    return pos


def simulate(params: Sequence[VehicleParams], flight: Flight) -> NDArray[np.float64]:
    """Open-loop flights of B profiles along one flight's setpoints (on :data:`SIM_DT_S`): (B, N, 3).
    Each profile's latency is applied continuously (:func:`delay_refs`)."""
    refs = setpoint_refs(flight.t_s, flight.pos_d_m, flight.psi_d_rad)
    undelayed = [dataclasses.replace(p, setpoint_latency_s=0.0) for p in params]
    latency = np.array([p.setpoint_latency_s for p in params])
    return simulate_packed(kernel.pack_params(undelayed, SIM_DT_S), latency, refs, flight)


# --- baselines -----------------------------------------------------------------------------------


def rmse_m(pred: NDArray[np.float64], true: NDArray[np.float64]) -> float:
    return float(np.sqrt(np.mean(np.sum((pred - true) ** 2, axis=-1))))


def delayed_setpoint(flight: Flight, delay_s: float) -> NDArray[np.float64]:
    """The one-parameter baseline: the vehicle is where its setpoint was ``delay_s`` ago, (N, 3)."""
    t = flight.t_s
    return np.column_stack([np.interp(t - delay_s, t, flight.pos_d_m[:, i]) for i in range(3)])


def fit_setpoint_delay(flights: Sequence[Flight], step_s: float = 0.01, max_s: float = MAX_DELAY_BASELINE_S) -> float:
    """The delay that makes :func:`delayed_setpoint` closest to the measured positions over all
    ``flights`` (a grid of ``step_s``): what a user could fit in one line."""
    grid = np.arange(0.0, max_s + step_s / 2, step_s)
    cost = np.zeros(grid.size)
    for f in flights:
        for k, d in enumerate(grid):
            cost[k] += float(np.sum((delayed_setpoint(f, d) - f.pos_m) ** 2))
    return float(grid[int(np.argmin(cost))])


# --- the fit -------------------------------------------------------------------------------------


@dataclass
class FlightFit:
    source: str
    duration_s: float
    tracking_rmse_m: float
    delayed_rmse_m: float
    calibrated_rmse_m: float
    base_rmse_m: float

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass
class Calibration:
    """What :func:`calibrate` found: the profile, each parameter with its uncertainty, and the fit."""

    profile: VehicleParams
    base: VehicleParams
    values: dict[str, float]
    std: dict[str, float]
    identified: dict[str, bool]
    delay_baseline_s: float
    response_lag_s: float  # the delay of the setpoint that best matches the calibrated simulation: the lag all parameters make together
    flights: list[FlightFit]
    rmse_m: float
    tracking_rmse_m: float
    delayed_rmse_m: float
    base_rmse_m: float
    seconds: float
    evaluations: int  # simulated flights (candidate parameter sets x flights)
    autocorrelation_samples: float
    method: str = "differential evolution (scipy, vectorised) then least squares (trf)"
    warnings: list[str] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return {
            "profile": self.profile.to_dict(),
            "base_profile": self.base.name,
            "parameters": {p.name: {"value": self.values[p.name], "std": self.std[p.name], "identified": self.identified[p.name], "doc": p.doc} for p in FREE},
            "fixed_from_base": list(FIXED_FROM_BASE),
            "delay_baseline_s": self.delay_baseline_s,
            "response_lag_s": self.response_lag_s,
            "rmse_m": {"calibrated": self.rmse_m, "tracking": self.tracking_rmse_m, "delayed_setpoint": self.delayed_rmse_m, "base_profile": self.base_rmse_m},
            "flights": [f.to_json() for f in self.flights],
            "seconds": self.seconds,
            "evaluations": self.evaluations,
            "evaluations_per_s": self.evaluations / max(self.seconds, 1e-9),
            "autocorrelation_samples": self.autocorrelation_samples,
            "method": self.method,
            "warnings": list(self.warnings),
        }


def check_flights(flights: Sequence[Flight]) -> None:
    """Refuse flights that cannot identify anything, with the reason in one line."""
    if not flights:
        raise CalibrationError("no flights to calibrate on")
    for f in flights:
        src = f.meta.get("source", "a flight")
        if not (np.all(np.isfinite(f.pos_m)) and np.all(np.isfinite(f.pos_d_m)) and np.all(np.isfinite(f.wind_m_s))):
            raise CalibrationError(f"{src}: positions, setpoints or wind contain NaN or infinite values")
        steps = np.diff(f.t_s)
        if steps.size == 0 or not np.allclose(steps, SIM_DT_S, rtol=1e-6, atol=1e-9):
            raise CalibrationError(f"{src}: not on the simulator's step of {SIM_DT_S} s (resample it first: models.logs.read_flights)")
    total = sum(f.duration_s for f in flights)
    if total < MIN_DURATION_S:
        raise CalibrationError(f"the flights last {total:.1f} s together; calibration needs at least {MIN_DURATION_S:g} s of flight")
    spans = np.array([np.percentile(f.pos_d_m, 95, axis=0) - np.percentile(f.pos_d_m, 5, axis=0) for f in flights])
    widest = float(spans.max())
    if widest < MIN_SETPOINT_RANGE_M:
        raise CalibrationError(
            f"the setpoints hardly move (at most {widest:.3f} m on any axis): a hover identifies nothing; "
            f"calibrate on a flight whose setpoint travels at least {MIN_SETPOINT_RANGE_M:g} m"
        )


class _Problem:
    """The cost of candidate parameter vectors u (the search space: log of the log-scaled ones)."""

    def __init__(self, base: VehicleParams, flights: Sequence[Flight]) -> None:
        self.base = base
        self.flights = list(flights)
        self.refs = [setpoint_refs(f.t_s, f.pos_d_m, f.psi_d_rad) for f in self.flights]
        # the stress test: each flight's second half flown from rest at its midpoint (a forecast starts
        # from an estimated state, not the true one); a candidate that does not fly it stably is refused
        self.stress = [_second_half_from_rest(f) for f in self.flights]
        self.stress_refs = [setpoint_refs(f.t_s, f.pos_d_m, f.psi_d_rad) for f in self.stress]
        self.stress_limit = [STRESS_FACTOR * float(np.abs(f.pos_d_m - f.pos_m).max()) + STRESS_FLOOR_M for f in self.stress]
        self.truth = np.concatenate([f.pos_m.ravel() for f in self.flights])
        self.log_mask = np.array([p.log_scale for p in FREE])
        self.evaluations = 0

    def theta(self, u: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.where(self.log_mask, np.exp(u), u)

    def u(self, theta: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.where(self.log_mask, np.log(theta), theta)

    def bounds(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        lo = np.array([math.log(p.lo) if p.log_scale else p.lo for p in FREE])
        hi = np.array([math.log(p.hi) if p.log_scale else p.hi for p in FREE])
        return lo, hi

    def residuals(self, us: NDArray[np.float64]) -> NDArray[np.float64]:
        """(S, P) candidates -> (S, M) residuals (simulated minus measured, metres, every sample and axis)."""
        thetas = self.theta(np.atleast_2d(us))
        packed = pack(self.base, thetas)
        sims = [simulate_packed(packed, thetas[:, 4], r, f).reshape(len(thetas), -1) for f, r in zip(self.flights, self.refs, strict=True)]
        self.evaluations += 2 * len(thetas) * len(self.flights)
        unstable = np.zeros(len(thetas), dtype=bool)
        with np.errstate(invalid="ignore", over="ignore"):
            for f, r, limit in zip(self.stress, self.stress_refs, self.stress_limit, strict=True):
                stress = simulate_packed(packed, thetas[:, 4], r, f)
                err = np.abs(stress - f.pos_d_m[None]).reshape(len(thetas), -1)
                unstable |= ~np.all(np.isfinite(err), axis=1) | (np.nanmax(np.where(np.isfinite(err), err, np.inf), axis=1) > limit)
            out = np.concatenate(sims, axis=1) - self.truth[None]
        out[unstable] = MAX_RESIDUAL_M
        # a diverging candidate is just a bad one: its residuals are bounded, so costs and Jacobians stay finite
        return np.clip(np.where(np.isfinite(out), out, MAX_RESIDUAL_M), -MAX_RESIDUAL_M, MAX_RESIDUAL_M)

    def cost(self, us_t: NDArray[np.float64]) -> NDArray[np.float64]:
        """differential_evolution's vectorised form: (P, S) -> (S,) mean squared error."""
        return np.mean(self.residuals(np.atleast_2d(us_t.T)) ** 2, axis=1)

    def jacobian(self, u: NDArray[np.float64], step: float = 1e-4) -> NDArray[np.float64]:
        """Forward differences, all perturbed candidates in one batch: (M, P)."""
        _, hi = self.bounds()
        h = step * np.maximum(1.0, np.abs(u))
        h = np.where(u + h > hi, -h, h)  # stay inside the bounds
        cands = np.vstack([u, u + np.diag(h)])
        r = self.residuals(cands)
        return ((r[1:] - r[0]) / h[:, None]).T


def _autocorrelation_time(r: NDArray[np.float64], max_lag: int = 2000) -> float:
    """Integrated autocorrelation time (samples) of a residual series: 1 + 2 sum rho_k up to the
    first negative rho (Geyer's initial positive sequence, simplified)."""
    x = r - r.mean()
    n = x.size
    if n < 4 or not np.any(x):
        return 1.0
    spec = np.fft.rfft(x, 2 * n)
    acf = np.fft.irfft(spec * np.conj(spec))[: min(n, max_lag)]
    acf = acf / acf[0]
    neg = np.flatnonzero(acf < 0)
    stop = int(neg[0]) if neg.size else acf.size
    return float(max(1.0, 1.0 + 2.0 * acf[1:stop].sum()))


def calibrate(
    flights: Sequence[Flight],
    base: VehicleParams,
    *,
    name: str = "calibrated",
    seed: int = 0,
    max_generations: int = 60,
    popsize: int = 12,
) -> Calibration:
    """Identify ``base``'s free parameters (:data:`FREE`) from ``flights`` (on :data:`SIM_DT_S`)."""
    check_flights(flights)
    t_start = time.perf_counter()
    problem = _Problem(base, flights)
    lo, hi = problem.bounds()
    # Global: the cost has ridges (delay vs feed-forward vs attitude bandwidth) and several minima.
    de = differential_evolution(
        problem.cost,
        list(zip(lo, hi, strict=True)),
        vectorized=True,
        updating="deferred",
        popsize=popsize,
        maxiter=max_generations,
        tol=1e-3,
        seed=seed,
        polish=False,
        init="sobol",
    )
    # Local: Gauss-Newton on the residuals from the best candidate (if it fails numerically, the global one stands).
    u_best = de.x
    try:
        ls = least_squares(
            lambda u: problem.residuals(u[None])[0],
            np.clip(de.x, lo + 1e-9, hi - 1e-9),
            jac=problem.jacobian,
            bounds=(lo, hi),
            x_scale="jac",
            max_nfev=60,
        )
        if 2.0 * ls.cost <= np.sum(problem.residuals(de.x[None])[0] ** 2):
            u_best = ls.x
    except (ValueError, np.linalg.LinAlgError) as err:
        log.warning("least-squares polish failed (%s); keeping the global search's optimum", err)
    theta = problem.theta(u_best)
    seconds = time.perf_counter() - t_start

    # Uncertainty in physical units: J_theta = J_u du/dtheta.
    r = problem.residuals(u_best[None])[0]
    j_u = problem.jacobian(u_best)
    j_theta = j_u / np.where(problem.log_mask, theta, 1.0)[None, :]
    m, n_par = r.size, theta.size
    tau = float(np.mean([_autocorrelation_time(np.asarray(ax)) for ax in _per_axis_series(r, flights)]))
    s2 = float(np.sum(r**2) / max(m - n_par, 1))
    warnings: list[str] = []
    try:
        cov = np.linalg.pinv(j_theta.T @ j_theta) * s2 * tau
        std = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    except np.linalg.LinAlgError:
        std = np.full(n_par, math.inf)
    at_bound = np.isclose(u_best, lo, atol=1e-6) | np.isclose(u_best, hi, atol=1e-6)
    theta = np.where(np.abs(theta) < 1e-9, 0.0, theta)  # a bound of 0 reached to rounding is 0
    values = {p.name: float(v) for p, v in zip(FREE, theta, strict=True)}
    stds = {p.name: float(s) for p, s in zip(FREE, std, strict=True)}
    identified = {p.name: bool(np.isfinite(s) and s <= 0.5 * max(abs(v), 1e-3)) for p, v, s in zip(FREE, theta, std, strict=True)}
    for p, hit in zip(FREE, at_bound, strict=True):
        if hit:
            warnings.append(f"{p.name} ended at its search bound ({values[p.name]:.4g}): the flights do not pin it down")
    for p in FREE:
        if not identified[p.name]:
            warnings.append(f"{p.name} is not identified by these flights (std {stds[p.name]:.3g} against {values[p.name]:.4g})")

    description = f"calibrated by trajcast from {len(flights)} flight(s) on {base.name}"
    profile = apply(base, theta, name=name, description=description)
    delay = fit_setpoint_delay(flights)
    fits: list[FlightFit] = []
    base_sims = [simulate([base], f)[0] for f in flights]
    cal_sims = [simulate([profile], f)[0] for f in flights]
    for f, sb, sc in zip(flights, base_sims, cal_sims, strict=True):
        fits.append(
            FlightFit(
                str(f.meta.get("source", "flight")),
                f.duration_s,
                rmse_m(f.pos_d_m, f.pos_m),
                rmse_m(delayed_setpoint(f, delay), f.pos_m),
                rmse_m(sc, f.pos_m),
                rmse_m(sb, f.pos_m) if np.all(np.isfinite(sb)) else math.inf,
            )
        )
    truth = np.concatenate([f.pos_m for f in flights])
    pooled = {
        "cal": rmse_m(np.concatenate(cal_sims), truth),
        "track": rmse_m(np.concatenate([f.pos_d_m for f in flights]), truth),
        "delay": rmse_m(np.concatenate([delayed_setpoint(f, delay) for f in flights]), truth),
    }
    as_flown = [dataclasses.replace(f, pos_m=sc) for f, sc in zip(flights, cal_sims, strict=True)]
    lag = fit_setpoint_delay(as_flown)
    base_all = np.concatenate(base_sims)
    base_rmse = rmse_m(base_all, truth) if np.all(np.isfinite(base_all)) else math.inf
    if not pooled["cal"] < pooled["track"]:
        raise CalibrationError(
            f"the calibrated simulation ({pooled['cal']:.3f} m RMSE) is no closer than 'at the setpoint' ({pooled['track']:.3f} m): "
            "these flights do not identify the vehicle's response"
        )
    log.info("calibrated %s in %.1f s (%d simulated flights): RMSE %.4f m", name, seconds, problem.evaluations, pooled["cal"])
    return Calibration(
        profile=profile,
        base=base,
        values=values,
        std=stds,
        identified=identified,
        delay_baseline_s=delay,
        response_lag_s=lag,
        flights=fits,
        rmse_m=pooled["cal"],
        tracking_rmse_m=pooled["track"],
        delayed_rmse_m=pooled["delay"],
        base_rmse_m=base_rmse,
        seconds=seconds,
        evaluations=problem.evaluations,
        autocorrelation_samples=tau,
        warnings=warnings,
    )


def _second_half_from_rest(f: Flight) -> Flight:
    """The flight's second half, its measured positions held at the midpoint's: flown from rest there."""
    mid = f.n_samples // 2
    sl = slice(mid, f.n_samples)
    held = np.repeat(f.pos_m[mid][None], f.n_samples - mid, axis=0)
    return Flight(f.t_s[sl], f.pos_d_m[sl], f.psi_d_rad[sl], held, f.wind_m_s[sl], {"source": f"{f.meta.get('source', 'flight')} (stress)"})


def _per_axis_series(r: NDArray[np.float64], flights: Sequence[Flight]) -> list[NDArray[np.float64]]:
    """The residual vector split back into one series per flight and axis."""
    out, k = [], 0
    for f in flights:
        block = r[k : k + 3 * f.n_samples].reshape(f.n_samples, 3)
        out.extend(block[:, i] for i in range(3))
        k += 3 * f.n_samples
    return out
