"""The batched simulator kernel: the equations of :mod:`sim.dynamics` for B vehicles at once.

One compiled call advances every vehicle by K control periods (numba, a parallel loop over
vehicles; no Python loop over vehicles). Why compiled: measured on these 2-core machines, numpy's
``sin`` costs about 8.5 ns per element and an elementwise op on 10,000 floats about 6 us, so one
vectorised step at B = 10,000 (about 20 trigonometric evaluations and 200 elementwise ops per
vehicle, the wind included) cannot go below roughly 2 to 3 ms, i.e. at most 3 to 5 million
vehicle-steps/s; the target is 10 million. ``trajcast bench sim`` prints the figures.

Parameters travel as one (B, P) float array, so a batch can mix vehicle types. Layout of state and
reference: see :mod:`sim.dynamics`. The wind is the Dryden model of :mod:`sim.wind`, evaluated at
each vehicle's own altitude every step.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

from sim.dynamics import MIN_COS_TILT, MIN_THRUST_FRACTION_G, N_REF, N_STATE, lag_gain
from sim.frames import M_PER_FT
from sim.params import VehicleParams, VelocityFeedback
from sim.wind import H_MAX_FT, H_MIN_FT, DrydenWind

# Columns of the packed parameter array.
P_G, P_M = 0, 1
P_I = 2  # 3 columns
P_KP, P_KD = 5, 8  # 3 each
P_KPA, P_KDA = 11, 14  # 3 each
P_GROUND, P_FF, P_TILT, P_TMAX = 17, 18, 19, 20
P_DRAG = 21  # 3 columns
P_LAG_T, P_LAG_Q = 24, 25
P_FFV = 26  # velocity feed-forward gain
N_PARAMS = 27


def pack_params(params: list[VehicleParams], dt_s: float) -> NDArray[np.float64]:
    """(B, N_PARAMS) array of the profiles' values; lags become exact discrete gains for dt."""
    out = np.empty((len(params), N_PARAMS))
    for i, p in enumerate(params):  # setup only
        out[i, P_G], out[i, P_M] = p.gravity_m_s2, p.mass_kg
        out[i, P_I : P_I + 3] = p.inertia_kg_m2
        out[i, P_KP : P_KP + 3], out[i, P_KD : P_KD + 3] = p.kp_pos_1_s2, p.kd_pos_1_s
        out[i, P_KPA : P_KPA + 3], out[i, P_KDA : P_KDA + 3] = p.kp_att_1_s2, p.kd_att_1_s
        out[i, P_GROUND] = 1.0 if p.velocity_feedback is VelocityFeedback.GROUND else 0.0
        out[i, P_FF] = 1.0 if p.accel_feedforward else 0.0
        out[i, P_TILT], out[i, P_TMAX] = p.max_tilt_rad, p.max_thrust_to_weight
        out[i, P_DRAG : P_DRAG + 3] = p.drag_coeff_n_s_m
        out[i, P_LAG_T] = lag_gain(p.thrust_time_constant_s, dt_s)
        out[i, P_LAG_Q] = lag_gain(p.torque_time_constant_s, dt_s)
        out[i, P_FFV] = p.velocity_feedforward_gain
    return out


# sin and cos together, inline: the three attitude angles need both every period, and two libm
# calls each cost about as much as the whole wind. The argument is reduced to |r| <= pi/4 by the
# nearest multiple k of pi/2, with pi/2 split in three (the first two with 33 significant bits, so
# k times them is exact for |k| < 2^20), then Taylor series to r^17 and r^16, whose truncation error
# there is below 5e-17. Measured against libm: within 4e-16 over |x| <= 200 rad (tests/sim).
_PIO2_1 = 1.5707963267341256
_PIO2_2 = 6.077100506303966e-11
_PIO2_3 = 2.0222662487959506e-21
_TWO_OVER_PI = 0.6366197723675814
_S3, _S5, _S7, _S9 = -1.0 / 6.0, 1.0 / 120.0, -1.0 / 5040.0, 1.0 / 362880.0
_S11, _S13, _S15, _S17 = -1.0 / 39916800.0, 1.0 / 6227020800.0, -1.0 / 1307674368000.0, 1.0 / 355687428096000.0
_C2, _C4, _C6, _C8 = -0.5, 1.0 / 24.0, -1.0 / 720.0, 1.0 / 40320.0
_C10, _C12, _C14, _C16 = -1.0 / 3628800.0, 1.0 / 479001600.0, -1.0 / 87178291200.0, 1.0 / 20922789888000.0


@numba.njit(cache=True, inline="always", error_model="numpy", fastmath={"contract", "arcp"})
def _sincos(x: float) -> tuple[float, float]:
    k = math.floor(x * _TWO_OVER_PI + 0.5)
    r = ((x - k * _PIO2_1) - k * _PIO2_2) - k * _PIO2_3
    r2 = r * r
    sn = r + r * r2 * (_S3 + r2 * (_S5 + r2 * (_S7 + r2 * (_S9 + r2 * (_S11 + r2 * (_S13 + r2 * (_S15 + r2 * _S17)))))))
    cs = 1.0 + r2 * (_C2 + r2 * (_C4 + r2 * (_C6 + r2 * (_C8 + r2 * (_C10 + r2 * (_C12 + r2 * (_C14 + r2 * _C16)))))))
    q = int(k) & 3
    if q == 0:
        return sn, cs
    if q == 1:
        return cs, -sn
    if q == 2:
        return -sn, -cs
    return -cs, sn


@numba.njit(cache=True, inline="always", error_model="numpy", fastmath={"contract", "arcp"})
def _wrap(a: float) -> float:
    w = a - 2.0 * math.pi * math.floor((a + math.pi) / (2.0 * math.pi))  # [-pi, pi)
    return math.pi if w == -math.pi else w


@numba.njit(cache=True, inline="always", error_model="numpy", fastmath={"contract", "arcp"})
def _wind(b, t, z, om2, sdw, st_start, st_val, w20, v_ref, amp_k, ph_sin, amp, out):
    """Dryden wind of vehicle b at time t and altitude z into out[0:3] (see sim.wind).

    The 3 n sinusoids are flat, axis-major (index ax * n + i): om2 holds Omega^2, sdw the root of
    dOmega, ph_sin the sine of Omega t + gamma for this t (the caller advances it); amp is scratch.
    """
    j = 0
    for s in range(1, st_start.shape[1]):
        if st_start[b, s] <= t:
            j = s
    h_ft = min(max(abs(z) / M_PER_FT, H_MIN_FT), H_MAX_FT)
    # f^-0.4 with f = 0.177 + 0.000823 h: sigma_h / sigma_v = f^-0.4, L_h = h f^-1.2 = h (f^-0.4)^3
    e04 = math.exp(-0.4 * math.log(0.177 + 0.000823 * h_ft))
    lv = h_ft * M_PER_FT
    lh = lv * e04 * e04 * e04
    sv = 0.1 * w20[b]
    sh = sv * e04
    # a_i = sqrt(k dOmega_i Phi(Omega_i)), with the factors that do not depend on i taken out:
    #   horizontal: sigma_h sqrt(2 k L_h / (pi V)) * sqrt(dOmega_i) / sqrt(1 + (L_h Omega_i / V)^2)
    #   vertical:   sigma_v sqrt(k L_v / (pi V)) * sqrt(dOmega_i) sqrt(1 + 3 x) / (1 + x), x = (L_v Omega_i / V)^2
    ch = sh * math.sqrt(2.0 * amp_k * lh / (math.pi * v_ref))
    cv = sv * math.sqrt(amp_k * lv / (math.pi * v_ref))
    kh = (lh / v_ref) ** 2
    kv = (lv / v_ref) ** 2
    n = om2.shape[0] // 3
    # amplitudes first, in loops without a reduction (they vectorise), then the sums in order
    for i in range(2 * n):
        amp[i] = ch * sdw[i] / math.sqrt(1.0 + kh * om2[i])
    for i in range(2 * n, 3 * n):
        x = kv * om2[i]
        amp[i] = cv * sdw[i] * math.sqrt(1.0 + 3.0 * x) / (1.0 + x)
    for ax in range(3):
        acc = st_val[b, j, ax]
        for i in range(ax * n, (ax + 1) * n):
            acc += amp[i] * ph_sin[i]
        out[ax] = acc


@numba.njit(cache=True, parallel=True, error_model="numpy", fastmath={"contract", "arcp"})
def run_steps(state, refs, noise, t0_s, dt_s, substeps, params, omega, d_omega, gamma, st_start, st_val, w20, v_ref, amp_k, out_pos, out_wind):
    """Advance state (B, 16) in place by K = refs.shape[1] periods.

    refs (B, K, 11) setpoints already delayed by each vehicle's latency; noise (B, K, 3) position
    noise, or shape (B, 0, 3) for none; out_pos and out_wind (B, K, 3) receive the true position
    and the wind at the start of each period.
    """
    n_vehicles, n_steps = refs.shape[0], refs.shape[1]
    has_noise = noise.shape[1] > 0
    h = dt_s / substeps
    for b in numba.prange(n_vehicles):
        p = params[b]
        g, m = p[P_G], p[P_M]
        s = state[b]
        w = np.empty(3)
        acc = np.empty(3)
        # The sinusoids advance by rotation: (sin, cos) of Omega t + gamma, exact at t0, then
        # multiplied by the rotation of Omega dt each period (error ~ K * 1e-16).
        n_sin = omega.shape[2]
        n_all = 3 * n_sin
        ph_sin = np.empty(n_all)
        ph_cos = np.empty(n_all)
        rot_sin = np.empty(n_all)
        rot_cos = np.empty(n_all)
        om2 = np.empty(n_all)
        sdw = np.empty(n_all)
        amp = np.empty(n_all)
        for ax in range(3):
            for i in range(n_sin):
                q = ax * n_sin + i
                om = omega[b, ax, i]
                om2[q] = om * om
                sdw[q] = math.sqrt(d_omega[b, ax, i])
                arg = om * t0_s + gamma[b, ax, i]
                ph_sin[q], ph_cos[q] = math.sin(arg), math.cos(arg)
                rot_sin[q], rot_cos[q] = math.sin(om * dt_s), math.cos(om * dt_s)
        for k in range(n_steps):
            t = t0_s + k * dt_s
            r = refs[b, k]
            _wind(b, t, s[2], om2, sdw, st_start, st_val, w20, v_ref, amp_k, ph_sin, amp, w)
            for q in range(n_all):
                sn, cs = ph_sin[q], ph_cos[q]
                ph_sin[q] = sn * rot_cos[q] + cs * rot_sin[q]
                ph_cos[q] = cs * rot_cos[q] - sn * rot_sin[q]
            for i in range(3):
                out_pos[b, k, i] = s[i]
                out_wind[b, k, i] = w[i]

            # Controller (section II.B).
            for i in range(3):
                pos_meas = s[i] + (noise[b, k, i] if has_noise else 0.0)
                vel_fb = s[3 + i] + p[P_GROUND] * w[i]
                acc[i] = p[P_KP + i] * (r[i] - pos_meas) + p[P_KD + i] * (p[P_FFV] * r[3 + i] - vel_fb) + p[P_FF] * r[6 + i]
            phi, theta, psi = s[6], s[7], s[8]
            # One set of trigonometric values serves the controller and the plant's first substep.
            sphi, cphi = _sincos(phi)
            sth, cth = _sincos(theta)
            sp, cp = _sincos(psi)
            cos_tilt = max(cphi * cth, MIN_COS_TILT)
            thrust = min(max(acc[2] + g, MIN_THRUST_FRACTION_G * g) / cos_tilt, p[P_TMAX] * g)
            tilt = p[P_TILT]
            phi_d = min(max((-sp * acc[0] + cp * acc[1]) / thrust, -tilt), tilt)
            theta_d = min(max((-cp * acc[0] - sp * acc[1]) / thrust, -tilt), tilt)
            u2 = p[P_I] * (p[P_KPA] * (phi_d - phi) - p[P_KDA] * s[9])
            u3 = p[P_I + 1] * (p[P_KPA + 1] * (theta_d - theta) - p[P_KDA + 1] * s[10])
            u4 = p[P_I + 2] * (p[P_KPA + 2] * _wrap(r[9] - psi) + p[P_KDA + 2] * (r[10] - s[11]))

            # Actuator lags, then the plant with the command held (semi-implicit Euler).
            s[12] += p[P_LAG_T] * (thrust - s[12])
            s[13] += p[P_LAG_Q] * (u2 - s[13])
            s[14] += p[P_LAG_Q] * (u3 - s[14])
            s[15] += p[P_LAG_Q] * (u4 - s[15])
            for sub in range(substeps):
                if sub > 0:
                    sphi, cphi = _sincos(s[6])
                    sth, cth = _sincos(s[7])
                    sp, cp = _sincos(s[8])
                spsi, cpsi = sp, cp
                f = s[12]
                ax = -(cphi * sth * cpsi + sphi * spsi) * f - p[P_DRAG] / m * s[3]
                ay = (-cphi * sth * spsi + sphi * cpsi) * f - p[P_DRAG + 1] / m * s[4]
                az = -g + cphi * cth * f - p[P_DRAG + 2] / m * s[5]
                s[3] += h * ax
                s[4] += h * ay
                s[5] += h * az
                s[9] += h * s[13] / p[P_I]
                s[10] += h * s[14] / p[P_I + 1]
                s[11] += h * s[15] / p[P_I + 2]
                for i in range(3):
                    s[i] += h * (s[3 + i] + w[i])
                    s[6 + i] += h * s[9 + i]


def run(
    state: NDArray[np.float64],
    refs: NDArray[np.float64],
    params_packed: NDArray[np.float64],
    wind: DrydenWind,
    t0_s: float,
    dt_s: float,
    substeps: int = 1,
    noise: NDArray[np.float64] | None = None,
    out: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Typed front of :func:`run_steps`; returns (true positions, wind), each (B, K, 3), written
    into ``out`` when given (C-contiguous arrays of that shape)."""
    n_vehicles, n_steps = refs.shape[0], refs.shape[1]
    if state.shape != (n_vehicles, N_STATE) or refs.shape[2] != N_REF:
        raise ValueError(f"state {state.shape} / refs {refs.shape} do not match (B, {N_STATE}) / (B, K, {N_REF})")
    if out is None:
        out_pos, out_wind = np.empty((n_vehicles, n_steps, 3)), np.empty((n_vehicles, n_steps, 3))
    else:
        out_pos, out_wind = out
    noise_arr = np.zeros((n_vehicles, 0, 3)) if noise is None else np.ascontiguousarray(noise, dtype=float)
    run_steps(
        state,
        np.ascontiguousarray(refs, dtype=float),
        noise_arr,
        float(t0_s),
        float(dt_s),
        int(substeps),
        params_packed,
        wind.omega_rad_s,
        wind.d_omega_rad_s,
        wind.gamma_rad,
        wind.static_start_s,
        wind.static_m_s,
        wind.w20_m_s,
        float(wind.airspeed_ref_m_s),
        float(wind.amplitude.value),
        out_pos,
        out_wind,
    )
    return out_pos, out_wind
