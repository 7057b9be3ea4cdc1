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
N_PARAMS = 26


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
    return out


@numba.njit(cache=True, inline="always", error_model="numpy", fastmath={"contract", "arcp"})
def _wrap(a: float) -> float:
    w = a - 2.0 * math.pi * math.floor((a + math.pi) / (2.0 * math.pi))  # [-pi, pi)
    return math.pi if w == -math.pi else w


@numba.njit(cache=True, inline="always", error_model="numpy", fastmath={"contract", "arcp"})
def _wind(b, t, z, omega, sqrt_dw, st_start, st_val, w20, v_ref, amp_k, phasor, out):
    """Dryden wind of vehicle b at time t and altitude z into out[0:3] (see sim.wind).

    phasor[ax, i] holds (sin, cos) of Omega_i t + gamma_i for this t, and sqrt_dw[ax, i] the root
    of dOmega_i; the caller advances the phasor.
    """
    j = 0
    for s in range(1, st_start.shape[1]):
        if st_start[b, s] <= t:
            j = s
    h_ft = min(max(abs(z) / M_PER_FT, H_MIN_FT), H_MAX_FT)
    log_f = math.log(0.177 + 0.000823 * h_ft)
    lv = h_ft * M_PER_FT
    lh = h_ft * math.exp(-1.2 * log_f) * M_PER_FT
    sv = 0.1 * w20[b]
    sh = sv * math.exp(-0.4 * log_f)
    # a_i = sqrt(k dOmega_i Phi(Omega_i)), with the factors that do not depend on i taken out:
    #   horizontal: sigma_h sqrt(2 k L_h / (pi V)) * sqrt(dOmega_i) / sqrt(1 + (L_h Omega_i / V)^2)
    #   vertical:   sigma_v sqrt(k L_v / (pi V)) * sqrt(dOmega_i) sqrt(1 + 3 x) / (1 + x), x = (L_v Omega_i / V)^2
    ch = sh * math.sqrt(2.0 * amp_k * lh / (math.pi * v_ref))
    cv = sv * math.sqrt(amp_k * lv / (math.pi * v_ref))
    kh = (lh / v_ref) ** 2
    kv = (lv / v_ref) ** 2
    n_sin = omega.shape[2]
    for ax in range(2):
        acc = st_val[b, j, ax]
        for i in range(n_sin):
            om = omega[b, ax, i]
            acc += ch * sqrt_dw[ax, i] / math.sqrt(1.0 + kh * om * om) * phasor[ax, i, 0]
        out[ax] = acc
    acc = st_val[b, j, 2]
    for i in range(n_sin):
        om = omega[b, 2, i]
        x = kv * om * om
        acc += cv * sqrt_dw[2, i] * math.sqrt(1.0 + 3.0 * x) / (1.0 + x) * phasor[2, i, 0]
    out[2] = acc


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
        phasor = np.empty((3, n_sin, 2))
        rot = np.empty((3, n_sin, 2))
        sqrt_dw = np.empty((3, n_sin))
        for ax in range(3):
            for i in range(n_sin):
                sqrt_dw[ax, i] = math.sqrt(d_omega[b, ax, i])
                arg = omega[b, ax, i] * t0_s + gamma[b, ax, i]
                phasor[ax, i, 0], phasor[ax, i, 1] = math.sin(arg), math.cos(arg)
                rot[ax, i, 0], rot[ax, i, 1] = math.sin(omega[b, ax, i] * dt_s), math.cos(omega[b, ax, i] * dt_s)
        for k in range(n_steps):
            t = t0_s + k * dt_s
            r = refs[b, k]
            _wind(b, t, s[2], omega, sqrt_dw, st_start, st_val, w20, v_ref, amp_k, phasor, w)
            for ax in range(3):
                for i in range(n_sin):
                    sn, cs = phasor[ax, i, 0], phasor[ax, i, 1]
                    phasor[ax, i, 0] = sn * rot[ax, i, 1] + cs * rot[ax, i, 0]
                    phasor[ax, i, 1] = cs * rot[ax, i, 1] - sn * rot[ax, i, 0]
            for i in range(3):
                out_pos[b, k, i] = s[i]
                out_wind[b, k, i] = w[i]

            # Controller (section II.B).
            for i in range(3):
                pos_meas = s[i] + (noise[b, k, i] if has_noise else 0.0)
                vel_fb = s[3 + i] + p[P_GROUND] * w[i]
                acc[i] = p[P_KP + i] * (r[i] - pos_meas) + p[P_KD + i] * (r[3 + i] - vel_fb) + p[P_FF] * r[6 + i]
            phi, theta, psi = s[6], s[7], s[8]
            # One set of trigonometric values serves the controller and the plant's first substep.
            sphi, cphi = math.sin(phi), math.cos(phi)
            sth, cth = math.sin(theta), math.cos(theta)
            sp, cp = math.sin(psi), math.cos(psi)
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
                    sphi, cphi = math.sin(s[6]), math.cos(s[6])
                    sth, cth = math.sin(s[7]), math.cos(s[7])
                    sp, cp = math.sin(s[8]), math.cos(s[8])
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
