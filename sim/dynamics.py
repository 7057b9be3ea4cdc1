"""The quadrotor of the paper's section II, one vehicle at a time: the reference implementation.

Plain Python floats and ``math``, readable against the paper, and used by the tests to check the
batched kernel (:mod:`sim.kernel`) to 1e-9. Dynamics are pure functions of (state, command, wind,
params); the integrator is apart from them; there is no I/O here.

State of one vehicle, 16 floats (ENU, z up):

    [0:3]   position x, y, z                      m
    [3:6]   velocity v of eq. (1)                 m/s   (relative to the air: dx/dt = v + w)
    [6:9]   roll phi, pitch theta, yaw psi        rad
    [9:12]  body rates dphi, dtheta, dpsi         rad/s
    [12:16] applied command: U1/m (m/s^2), U2, U3, U4 (N m), after the actuator lags

Reference (setpoint) of one vehicle, 11 floats:

    [0:3] desired position, [3:6] desired velocity, [6:9] desired acceleration,
    [9] desired yaw psi_d (rad), [10] desired yaw rate (rad/s)

Controller (section II.B): a position PD gives the desired accelerations; U1/m = (zdd_d + g) /
(cos phi cos theta); (phi_d, theta_d) from the 2x2 inverse; an attitude PD gives U2..U4. Guards that
are inactive in normal flight keep it finite: |phi_d|, |theta_d| <= max_tilt_rad, zdd_d + g >=
0.05 g, cos phi cos theta >= 0.1; and the motors saturate at U1/m <= max_thrust_to_weight g.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Protocol, runtime_checkable

from sim.frames import wrap_angle_rad
from sim.params import VehicleParams, VelocityFeedback

N_STATE = 16
N_REF = 11
MIN_THRUST_FRACTION_G = 0.05
MIN_COS_TILT = 0.1

State = list[float]
Ref = Sequence[float]
Vec = Sequence[float]


@runtime_checkable
class Controller(Protocol):
    """Maps (state, setpoint, wind, params) of one vehicle to the command [U1/m, U2, U3, U4]."""

    def command(self, state: Vec, ref: Ref, wind_m_s: Vec, params: VehicleParams, pos_noise_m: Vec) -> list[float]: ...


def hover_state(pos_m: Vec, yaw_rad: float, params: VehicleParams, vel_m_s: Vec = (0.0, 0.0, 0.0)) -> State:
    """Level, at rest in the air mass (or moving with ``vel_m_s``), thrust balancing gravity."""
    return [*map(float, pos_m), *map(float, vel_m_s), 0.0, 0.0, float(yaw_rad), 0.0, 0.0, 0.0, params.gravity_m_s2, 0.0, 0.0, 0.0]


class PaperPDController:
    """The cascaded PD controller of section II.B."""

    def command(self, state: Vec, ref: Ref, wind_m_s: Vec, params: VehicleParams, pos_noise_m: Vec = (0.0, 0.0, 0.0)) -> list[float]:
        g = params.gravity_m_s2
        phi, theta, psi = state[6], state[7], state[8]
        dphi, dtheta, dpsi = state[9], state[10], state[11]

        # Position PD -> desired accelerations (m/s^2).
        acc = [0.0, 0.0, 0.0]
        for i in range(3):
            pos_meas = state[i] + pos_noise_m[i]
            vel_fb = state[3 + i] + (wind_m_s[i] if params.velocity_feedback is VelocityFeedback.GROUND else 0.0)
            vel_ref = params.velocity_feedforward_gain * ref[3 + i]
            acc[i] = params.kp_pos_1_s2[i] * (ref[i] - pos_meas) + params.kd_pos_1_s[i] * (vel_ref - vel_fb)
            if params.accel_feedforward:
                acc[i] += ref[6 + i]

        # Thrust per unit mass, U1/m.
        cos_tilt = max(math.cos(phi) * math.cos(theta), MIN_COS_TILT)
        thrust = min(max(acc[2] + g, MIN_THRUST_FRACTION_G * g) / cos_tilt, params.max_thrust_to_weight * g)

        # Desired roll and pitch: [phi_d, theta_d] = (m/U1) M^-1 [xdd_d, ydd_d],
        # M = [[-sin psi, -cos psi], [cos psi, -sin psi]], M^-1 = [[-sin psi, cos psi], [-cos psi, -sin psi]].
        s, c = math.sin(psi), math.cos(psi)
        tilt = params.max_tilt_rad
        phi_d = min(max((-s * acc[0] + c * acc[1]) / thrust, -tilt), tilt)
        theta_d = min(max((-c * acc[0] - s * acc[1]) / thrust, -tilt), tilt)

        # Attitude PD -> torques (N m); desired roll and pitch rates are zero.
        inertia, kp, kd = params.inertia_kg_m2, params.kp_att_1_s2, params.kd_att_1_s
        u2 = inertia[0] * (kp[0] * (phi_d - phi) - kd[0] * dphi)
        u3 = inertia[1] * (kp[1] * (theta_d - theta) - kd[1] * dtheta)
        u4 = inertia[2] * (kp[2] * wrap_angle_rad(ref[9] - psi) + kd[2] * (ref[10] - dpsi))
        return [thrust, u2, u3, u4]


def derivative(state: Vec, command: Vec, wind_m_s: Vec, params: VehicleParams) -> list[float]:
    """d/dt of state[0:12] under the applied command (eq. (1) and the rotational dynamics)."""
    phi, theta, psi = state[6], state[7], state[8]
    thrust = command[0]
    sphi, cphi = math.sin(phi), math.cos(phi)
    sth, cth = math.sin(theta), math.cos(theta)
    spsi, cpsi = math.sin(psi), math.cos(psi)
    m, drag, inertia = params.mass_kg, params.drag_coeff_n_s_m, params.inertia_kg_m2
    ax = -(cphi * sth * cpsi + sphi * spsi) * thrust - drag[0] / m * state[3]
    ay = (-cphi * sth * spsi + sphi * cpsi) * thrust - drag[1] / m * state[4]
    az = -params.gravity_m_s2 + cphi * cth * thrust - drag[2] / m * state[5]
    return [
        state[3] + wind_m_s[0],
        state[4] + wind_m_s[1],
        state[5] + wind_m_s[2],
        ax,
        ay,
        az,
        state[9],
        state[10],
        state[11],
        command[1] / inertia[0],
        command[2] / inertia[1],
        command[3] / inertia[2],
    ]


def lag_gain(time_constant_s: float, dt_s: float) -> float:
    """Exact discrete gain of a first-order lag over dt; 1 (no lag) for a zero time constant."""
    return 1.0 if time_constant_s <= 0.0 else 1.0 - math.exp(-dt_s / time_constant_s)


def step(
    state: Vec,
    ref: Ref,
    wind_m_s: Vec,
    params: VehicleParams,
    dt_s: float,
    substeps: int = 1,
    pos_noise_m: Vec = (0.0, 0.0, 0.0),
    controller: Controller | None = None,
) -> State:
    """Advance one control period: command from the state at t, held over dt; semi-implicit Euler
    in ``substeps`` plant steps; wind held over the period."""
    ctrl = controller if controller is not None else PaperPDController()
    cmd = ctrl.command(state, ref, wind_m_s, params, pos_noise_m)
    out = list(map(float, state))
    k_thrust = lag_gain(params.thrust_time_constant_s, dt_s)
    k_torque = lag_gain(params.torque_time_constant_s, dt_s)
    out[12] += k_thrust * (cmd[0] - out[12])
    for i in range(13, 16):
        out[i] += k_torque * (cmd[i - 12] - out[i])
    applied = out[12:16]
    h = dt_s / substeps
    for _ in range(substeps):
        d = derivative(out, applied, wind_m_s, params)
        for i in range(3):  # velocities first, then positions with the new velocities
            out[3 + i] += h * d[3 + i]
            out[9 + i] += h * d[9 + i]
        for i in range(3):
            out[i] += h * (out[3 + i] + wind_m_s[i])
            out[6 + i] += h * out[9 + i]
    return out
