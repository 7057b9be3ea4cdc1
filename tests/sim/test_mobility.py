"""Smooth-turn random mobility and the analytic field-test paths."""

import itertools

import numpy as np
import pytest

from sim.dataset import flight_rngs
from sim.mobility import DesiredTrajectory, SmoothTurnConfig, field_trajectory_1, field_trajectory_2, smooth_turn
from trajcast.errors import ConfigError

DT = 0.01


@pytest.fixture(scope="module")
def paths() -> tuple[SmoothTurnConfig, DesiredTrajectory]:
    cfg = SmoothTurnConfig()
    return cfg, smooth_turn(cfg, 120.0, DT, flight_rngs(21, 40))


def test_constant_horizontal_speed(paths: tuple[SmoothTurnConfig, DesiredTrajectory]) -> None:
    cfg, tr = paths
    speed = np.linalg.norm(tr.vel_m_s[:, :, :2], axis=2)
    np.testing.assert_allclose(speed, cfg.speed_m_s, rtol=1e-12)


def test_velocity_and_acceleration_are_consistent_with_positions(paths: tuple[SmoothTurnConfig, DesiredTrajectory]) -> None:
    cfg, tr = paths
    # Trapezoidal integration of the analytic derivatives reproduces the samples; the velocity is
    # continuous, so the position check holds everywhere; the acceleration jumps at turn changes.
    dpos = np.diff(tr.pos_m, axis=1)
    vel_int = 0.5 * DT * (tr.vel_m_s[:, 1:] + tr.vel_m_s[:, :-1])
    err_h = np.abs(dpos - vel_int)[:, :, :2]
    assert err_h.max() < 0.5 * DT * DT * cfg.speed_m_s**2 / cfg.recovery_radius_m
    err_z = np.abs(dpos - vel_int)[:, :, 2]
    assert err_z.max() <= DT * cfg.max_climb_rate_m_s + 1e-12
    assert np.percentile(err_z, 99) < 1e-12
    dvel = np.diff(tr.vel_m_s[:, :, :2], axis=1)
    acc_int = 0.5 * DT * (tr.acc_m_s2[:, 1:, :2] + tr.acc_m_s2[:, :-1, :2])
    assert np.percentile(np.abs(dvel - acc_int), 95) < 1e-6
    assert np.max(np.abs(dvel - acc_int)) < DT * cfg.speed_m_s**2 / cfg.recovery_radius_m


def test_curvature_is_piecewise_constant_gaussian_with_exponential_durations(paths: tuple[SmoothTurnConfig, DesiredTrajectory]) -> None:
    cfg, tr = paths
    v, a = tr.vel_m_s[:, :, :2], tr.acc_m_s2[:, :, :2]
    kappa = (v[..., 0] * a[..., 1] - v[..., 1] * a[..., 0]) / cfg.speed_m_s**3
    assert np.abs(kappa).max() <= 1.0 / cfg.recovery_radius_m + 1e-12
    drawn, durations = [], []
    for row in kappa:
        change = np.nonzero(np.abs(np.diff(row)) > 1e-12)[0] + 1
        bounds = np.concatenate([[0], change, [row.size]])
        for s, e in itertools.pairwise(bounds):
            if abs(abs(row[s]) - 1.0 / cfg.recovery_radius_m) > 1e-9:  # leave out recovery turns
                drawn.append(row[s])
                if s > 0 and e < row.size:
                    durations.append((e - s) * DT)
    drawn = np.asarray(drawn)
    assert drawn.size > 1000
    assert abs(np.mean(drawn)) < 0.1 * cfg.curvature_std_1_m
    assert np.std(drawn) == pytest.approx(cfg.curvature_std_1_m, rel=0.1)
    # Exponential: mean close to the configured one (cuts at the region's edge shorten a few),
    # and the coefficient of variation near 1.
    d = np.asarray(durations)
    assert np.mean(d) == pytest.approx(cfg.mean_turn_duration_s, rel=0.2)
    assert np.std(d) / np.mean(d) == pytest.approx(1.0, rel=0.2)


def test_paths_stay_inside_the_region() -> None:
    cfg = SmoothTurnConfig(region_min_m=(-40.0, -30.0, 5.0), region_max_m=(40.0, 30.0, 15.0), speed_m_s=6.0, mean_turn_duration_s=4.0, curvature_std_1_m=0.01)
    tr = smooth_turn(cfg, 300.0, DT, flight_rngs(4, 30))
    lo, hi = np.asarray(cfg.region_min_m), np.asarray(cfg.region_max_m)
    assert np.all(tr.pos_m >= lo - 1e-9) and np.all(tr.pos_m <= hi + 1e-9)
    # and they use the region: not trapped in a corner
    assert np.ptp(tr.pos_m[:, :, 0]) > 0.8 * (hi[0] - lo[0])
    assert np.all(tr.yaw_rad == 0.5)


def test_deterministic_per_generator() -> None:
    a = smooth_turn(SmoothTurnConfig(), 5.0, DT, flight_rngs(9, 3))
    b = smooth_turn(SmoothTurnConfig(), 5.0, DT, flight_rngs(9, 3)[1:2])
    np.testing.assert_array_equal(a.pos_m[1], b.pos_m[0])


def test_region_too_small_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="horizontal region must be wider"):
        SmoothTurnConfig(region_min_m=(0, 0, 0), region_max_m=(10, 10, 10))
    with pytest.raises(ConfigError, match="speed_m_s"):
        SmoothTurnConfig(speed_m_s=float("nan"))


@pytest.mark.parametrize("path", [field_trajectory_1, field_trajectory_2])
def test_field_paths_have_analytic_derivatives(path) -> None:
    t = np.arange(0.0, 100.0, DT)
    tr = path(t)
    np.testing.assert_allclose(np.gradient(tr.pos_m[0], DT, axis=0)[1:-1], tr.vel_m_s[0, 1:-1], atol=1e-5)
    np.testing.assert_allclose(np.gradient(tr.vel_m_s[0], DT, axis=0)[1:-1], tr.acc_m_s2[0, 1:-1], atol=1e-5)
    assert np.all(tr.yaw_rad == 0.0)


def test_field_trajectory_1_is_the_papers_rose() -> None:
    t = np.array([0.0, 10.0])
    tr = field_trajectory_1(t)
    rho = 0.8 * np.cos(5 * 0.041 * 10.0)
    np.testing.assert_allclose(tr.pos_m[0, 1], [rho * np.cos(0.41), rho * np.sin(0.41), 1.2])
    np.testing.assert_allclose(field_trajectory_2(t).pos_m[0, 0], [np.sin(0.5), np.cos(0.6), 1.0])
