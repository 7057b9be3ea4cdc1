"""The plant and the PD cascade: equilibrium, settling, batched kernel against the reference."""

import copy
import dataclasses
import math

import numba
import numpy as np
import pytest

from sim import dynamics, kernel
from sim.dataset import flight_rngs
from sim.frames import wrap_angle_array_rad, wrap_angle_rad
from sim.mobility import DesiredTrajectory, SmoothTurnConfig, smooth_turn
from sim.params import VehicleParams
from sim.simulator import DT_S, SimConfig, Simulator, fly, initial_states, latency_steps
from sim.wind import DrydenConfig, DrydenWind, StaticWindMode, WindModel
from trajcast.errors import ConfigError


def _hold(pos: tuple[float, float, float], n: int, yaw: float = 0.5) -> DesiredTrajectory:
    t = np.arange(n) * DT_S
    p = np.broadcast_to(np.asarray(pos, float), (1, n, 3)).copy()
    z = np.zeros((1, n, 3))
    return DesiredTrajectory(t, p, z, z.copy(), np.full((1, n), yaw), np.zeros((1, n)))


def test_hover_is_an_equilibrium(quad: VehicleParams, bebop: VehicleParams) -> None:
    for p in (quad, bebop):
        s = dynamics.hover_state([3.0, -2.0, 20.0], 0.5, p)
        ref = [3.0, -2.0, 20.0, 0, 0, 0, 0, 0, 0, 0.5, 0]
        cmd = dynamics.PaperPDController().command(s, ref, [0, 0, 0], p)
        assert cmd == pytest.approx([p.gravity_m_s2, 0, 0, 0], abs=1e-12)
        assert dynamics.derivative(s, cmd, [0, 0, 0], p) == pytest.approx([0.0] * 12, abs=1e-12)
    # and the batched kernel holds it for 10 s without drifting
    p = quad.__class__(**{**quad.__dict__, "position_noise_std_m": 0.0})
    res = fly(_hold((3.0, -2.0, 20.0), 1000), DrydenWind.calm(1), [p])
    assert np.max(np.abs(res.pos_true_m - [3.0, -2.0, 20.0])) < 1e-12


@pytest.mark.parametrize("profile", ["quad", "bebop"])
def test_a_step_settles(profile: str, request: pytest.FixtureRequest) -> None:
    p: VehicleParams = request.getfixturevalue(profile)
    n = 800
    traj = _hold((1.0, 1.0, 11.0), n)
    state0 = np.array([dynamics.hover_state([0.0, 0.0, 10.0], 0.5, p)])
    res = fly(traj, DrydenWind.calm(1), [p], flight_rngs(0, 1), state0=state0)
    err = np.linalg.norm(res.pos_true_m[0] - [1.0, 1.0, 11.0], axis=1)
    assert err[0] == pytest.approx(math.sqrt(3))
    assert np.all(err[-100:] < 0.02 * math.sqrt(3)), "settled within 2 % in 7 s"
    overshoot = np.max(res.pos_true_m[0, :, 0]) - 1.0
    assert overshoot < 0.1


def _reference_fly(traj: DesiredTrajectory, wind: DrydenWind, params: list[VehicleParams], rngs: list[np.random.Generator], substeps: int) -> np.ndarray:
    """The per-vehicle reference, with the same latency and noise conventions as sim.simulator.fly."""
    b, n = traj.pos_m.shape[:2]
    refs = traj.as_refs()
    states = initial_states(traj, params)
    out = np.empty((b, n, 3))
    for i in range(b):
        p = params[i]
        d = latency_steps(p, DT_S)
        noise = rngs[i].normal(0.0, p.position_noise_std_m, size=(n, 3)) if p.position_noise_std_m > 0 else np.zeros((n, 3))
        w_i = wind.select(slice(i, i + 1))
        s = list(states[i])
        for k in range(n):
            out[i, k] = s[:3]
            w = w_i.velocity_enu(traj.t_s[k], np.array([s[:3]]))[0]
            s = dynamics.step(s, refs[i, max(k - d, 0)], w, p, DT_S, substeps, noise[k])
    return out + 0.0


@pytest.mark.parametrize("substeps", [1, 3])
def test_batched_kernel_equals_the_reference(quad: VehicleParams, bebop: VehicleParams, table1: VehicleParams, substeps: int) -> None:
    slow = dataclasses.replace(quad, velocity_feedforward_gain=0.4, setpoint_latency_s=0.13)  # a calibrated-looking profile
    params = [quad, bebop, table1, quad, bebop, slow]
    b, n = len(params), 300
    rngs = flight_rngs(7, b)
    traj = smooth_turn(SmoothTurnConfig(), n * DT_S, DT_S, rngs)
    wind = DrydenWind.draw(DrydenConfig(static_mode=StaticWindMode.RANDOM_HEADING), rngs)
    wind = wind.with_static_schedule([0.0, 1.0, 2.0], [(0, 0, 0), (3, -2, 0.5), (-4, 1, 0)])
    batched = fly(traj, wind, params, copy.deepcopy(rngs), SimConfig(substeps=substeps))
    reference = _reference_fly(traj, wind, params, copy.deepcopy(rngs), substeps)
    # paper-table1 runs away; compare it relative to its size
    scale = np.maximum(1.0, np.abs(reference))
    assert np.max(np.abs(batched.pos_true_m - reference) / scale) < 1e-9
    assert np.max(np.abs(batched.pos_true_m[[0, 1, 3, 4, 5]] - reference[[0, 1, 3, 4, 5]])) < 1e-9


def test_a_vehicle_alone_equals_the_same_vehicle_in_a_batch(quad: VehicleParams, bebop: VehicleParams) -> None:
    params = [quad, bebop, quad, bebop]
    rngs = flight_rngs(3, 4)
    traj = smooth_turn(SmoothTurnConfig(), 3.0, DT_S, rngs)
    wind = DrydenWind.draw(DrydenConfig(), rngs)
    batch = fly(traj, wind, params, copy.deepcopy(rngs))
    for i in range(4):
        sl = slice(i, i + 1)
        one = DesiredTrajectory(traj.t_s, traj.pos_m[sl], traj.vel_m_s[sl], traj.acc_m_s2[sl], traj.yaw_rad[sl], traj.yaw_rate_rad_s[sl])
        alone = fly(one, wind.select(slice(i, i + 1)), [params[i]], [copy.deepcopy(rngs[i])])
        np.testing.assert_array_equal(alone.pos_measured_m[0], batch.pos_measured_m[i])


def test_streaming_simulator_matches_whole_flight(quad: VehicleParams, bebop: VehicleParams) -> None:
    rngs = flight_rngs(5, 2)
    traj = smooth_turn(SmoothTurnConfig(), 2.0, DT_S, rngs)
    wind = DrydenWind.draw(DrydenConfig(), rngs)
    nb = bebop.__class__(**{**bebop.__dict__, "position_noise_std_m": 0.0})
    whole = fly(traj, wind, [quad, nb])
    sim = Simulator([quad, nb], wind, initial_states(traj, [quad, nb]))
    refs = traj.as_refs()
    for k in range(traj.t_s.size):
        pos, _ = sim.step(refs[:, k])
        np.testing.assert_allclose(pos, whole.pos_true_m[:, k], atol=1e-9)


def test_simulator_refuses_a_wind_drawn_for_other_vehicles(quad: VehicleParams, bebop: VehicleParams) -> None:
    """The compiled kernel reads the wind by vehicle index without bounds checks: a wind of fewer
    vehicles gave garbage states (NaN from t = 2 s in a 1,000-vehicle fleet built on a 250's wind)."""
    rngs = flight_rngs(5, 2)
    traj = smooth_turn(SmoothTurnConfig(), 2.0, DT_S, rngs)
    wind = DrydenWind.draw(DrydenConfig(), rngs)
    with pytest.raises(ConfigError, match="wind: drawn for 1 vehicles, the simulation has 2"):
        Simulator([quad, bebop], wind.select(slice(0, 1)), initial_states(traj, [quad, bebop]))


def test_yaw_error_is_wrapped(quad: VehicleParams) -> None:
    s = dynamics.hover_state([0, 0, 10], -math.pi + 0.1, quad)
    ref = [0, 0, 10, 0, 0, 0, 0, 0, 0, math.pi - 0.1, 0]
    u4 = dynamics.PaperPDController().command(s, ref, [0, 0, 0], quad)[3]
    assert u4 < 0, "from -pi+0.1 to pi-0.1 the short way is negative"
    assert u4 == pytest.approx(quad.inertia_kg_m2[2] * quad.kp_att_1_s2[2] * -0.2)
    assert wrap_angle_rad(-math.pi) == math.pi
    assert wrap_angle_rad(3 * math.pi) == pytest.approx(math.pi)
    np.testing.assert_allclose(wrap_angle_array_rad([-math.pi, 0.5, 7.0]), [math.pi, 0.5, 7.0 - 2 * math.pi])
    assert kernel._wrap.py_func(-math.pi) == math.pi


def test_kernel_sincos_matches_libm() -> None:
    """The kernel's inline sin/cos (reduction by pi/2, Taylor series) agree with libm to a few ulp
    over the angles a flight can reach, including quadrant edges and large yaw."""
    sincos = numba.njit(kernel._sincos.py_func)
    edges = np.array([k * math.pi / 4 + d for k in range(-16, 17) for d in (-1e-12, 0.0, 1e-12)])
    xs = np.concatenate([np.linspace(-200.0, 200.0, 200_001), edges, [0.0, -0.0, 1e-300, -1e-300]])
    got = np.array([sincos(x) for x in xs])
    assert np.abs(got[:, 0] - np.sin(xs)).max() < 4e-16
    assert np.abs(got[:, 1] - np.cos(xs)).max() < 4e-16


def test_protocols_are_honoured() -> None:
    assert isinstance(dynamics.PaperPDController(), dynamics.Controller)
    for wind in (DrydenWind.calm(2), DrydenWind.constant(np.ones((2, 3))), DrydenWind.draw(DrydenConfig(), flight_rngs(0, 2))):
        assert isinstance(wind, WindModel)
        w = wind.velocity_enu(1.0, np.array([[0, 0, 10.0], [0, 0, 50.0]]))
        assert w.shape == (wind.n_vehicles, 3) and np.all(np.isfinite(w))


def _spectral_radius(p: VehicleParams) -> float:
    s0 = np.array(dynamics.hover_state([0, 0, 10], 0.5, p))
    ref = [0, 0, 10, 0, 0, 0, 0, 0, 0, 0.5, 0]
    jac = np.zeros((16, 16))
    for i in range(16):
        e = np.zeros(16)
        e[i] = 1e-6
        jac[:, i] = (np.array(dynamics.step(list(s0 + e), ref, [0, 0, 0], p, DT_S)) - np.array(dynamics.step(list(s0 - e), ref, [0, 0, 0], p, DT_S))) / 2e-6
    return float(np.max(np.abs(np.linalg.eigvals(jac))))


def test_linearised_cascade_stability_decides_the_gains(quad: VehicleParams, table1: VehicleParams, bebop: VehicleParams) -> None:
    assert _spectral_radius(table1) > 1.005  # Table 1 verbatim: unstable at hover
    assert _spectral_radius(quad) < 0.995
    assert _spectral_radius(bebop) < 0.995
