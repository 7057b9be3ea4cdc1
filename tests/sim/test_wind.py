"""Dryden wind: spectrum, variance, altitude scaling, schedules."""

import math

import numpy as np
import pytest
from scipy.integrate import quad

from sim.dataset import flight_rngs
from sim.frames import M_PER_FT
from sim.wind import AmplitudeConvention, DrydenConfig, DrydenWind, StaticWindMode, band_widths, intensities_m_s, length_scales_m, psd_horizontal, psd_vertical


def _dense(n: int, z_m: float, convention: AmplitudeConvention, seed: int = 0) -> DrydenWind:
    cfg = DrydenConfig(n_sinusoids=n, static_choices_m_s=(0.0,), amplitude=convention)
    w = DrydenWind.draw(cfg, flight_rngs(seed, 1))
    assert np.all(np.diff(w.omega_rad_s, axis=2) >= 0)
    return w


@pytest.mark.parametrize("z_m", [5.0, 30.0, 200.0])
def test_variance_of_the_sum_matches_the_psd_integral(z_m: float) -> None:
    n = 2000
    wind = _dense(n, z_m, AmplitudeConvention.VARIANCE)
    t = np.arange(0.0, 40000.0, 10.0)
    samples = np.stack([wind.velocity_enu(ti, np.array([[0.0, 0.0, z_m]]))[0] for ti in t])
    # A long, coarse time average: var = sum a_i^2 / 2 for distinct frequencies.
    lh, lv = length_scales_m(z_m)
    sh, sv = intensities_m_s(z_m, 2.0)
    lo, hi = float(wind.omega_rad_s[0, 0, 0]), 1.5
    expect_h = quad(lambda w: psd_horizontal(w, lh, sh), lo, hi)[0]
    lo_v = float(wind.omega_rad_s[0, 2, 0])
    expect_v = quad(lambda w: psd_vertical(w, lv, sv), lo_v, hi)[0]
    a = wind.amplitudes_m_s(np.array([z_m]))[0]
    exact = 0.5 * np.sum(a**2, axis=1)  # the variance of this particular sum
    assert exact[0] == pytest.approx(expect_h, rel=0.02)
    assert exact[2] == pytest.approx(expect_v, rel=0.02)
    assert np.var(samples[:, 0]) == pytest.approx(expect_h, rel=0.1)
    assert np.var(samples[:, 2]) == pytest.approx(expect_v, rel=0.1)


def test_paper_amplitude_gives_half_the_variance() -> None:
    v = _dense(50, 30.0, AmplitudeConvention.VARIANCE)
    p = _dense(50, 30.0, AmplitudeConvention.PAPER)
    ratio = np.sum(p.amplitudes_m_s(np.array([30.0])) ** 2) / np.sum(v.amplitudes_m_s(np.array([30.0])) ** 2)
    assert ratio == pytest.approx(0.5)


def test_length_scales_and_intensities_follow_altitude_in_feet() -> None:
    z = 100.0 * M_PER_FT  # 100 ft
    lh, lv = length_scales_m(z)
    assert lv == pytest.approx(z)
    assert lh == pytest.approx(100.0 / (0.177 + 0.0823) ** 1.2 * M_PER_FT)
    sh, sv = intensities_m_s(z, 2.0)
    assert sv == pytest.approx(0.2)
    assert sh == pytest.approx(0.2 / (0.177 + 0.0823) ** 0.4)
    zs = np.array([5.0, 20.0, 100.0, 250.0])
    lh_s, lv_s = length_scales_m(zs)
    sh_s, _ = intensities_m_s(zs, 2.0)
    assert np.all(np.diff(lh_s) > 0) and np.all(np.diff(lv_s) > 0)
    assert np.all(np.diff(sh_s) < 0), "horizontal intensity falls off with height"
    assert np.all(lh_s > lv_s)


def test_ground_guard_keeps_the_spectrum_finite() -> None:
    for z in (0.0, -0.5, 1e-9):
        lh, lv = length_scales_m(z)
        assert lv == pytest.approx(10.0 * M_PER_FT) and lh > lv
    w = DrydenWind.draw(DrydenConfig(), flight_rngs(0, 2))
    v = w.velocity_enu(3.0, np.array([[0, 0, 0.0], [0, 0, -2.0]]))
    assert np.all(np.isfinite(v))
    assert np.max(np.abs(w.amplitudes_m_s(np.array([0.0, 3.048])) - w.amplitudes_m_s(np.array([3.048, 3.048])))) == 0.0


def test_band_widths_reach_the_band_edge() -> None:
    om = np.array([[0.2, 0.5, 1.0]])
    np.testing.assert_allclose(band_widths(om, 1.5), [[0.3, 0.5, 0.5]])


def test_paper_draws() -> None:
    w = DrydenWind.draw(DrydenConfig(), flight_rngs(11, 300))
    assert w.omega_rad_s.shape == (300, 3, 5)
    assert w.omega_rad_s.min() >= 0.1 and w.omega_rad_s.max() <= 1.5
    assert w.gamma_rad.min() >= -0.5 and w.gamma_rad.max() <= 0.5
    static = w.static_m_s[:, 0]
    assert set(np.unique(static[:, 0])) == set(map(float, range(10)))
    np.testing.assert_array_equal(static[:, 0], static[:, 1])
    assert np.all(static[:, 2] == 0)
    r = DrydenWind.draw(DrydenConfig(static_mode=StaticWindMode.RANDOM_HEADING), flight_rngs(11, 300))
    speeds = np.linalg.norm(r.static_m_s[:, 0, :2], axis=1)
    assert set(np.round(np.unique(speeds), 9)) <= set(map(float, range(10)))


def test_static_schedule_switches_at_the_given_times() -> None:
    w = DrydenWind.calm(1).with_static_schedule([0.0, 3.0, 6.0], [(0, 0, 0), (2, 2, 0), (4, 4, 0)])
    for t, expect in [(-1.0, 0.0), (0.0, 0.0), (2.999, 0.0), (3.0, 2.0), (5.0, 2.0), (6.0, 4.0), (100.0, 4.0)]:
        assert w.velocity_enu(t, np.array([[0, 0, 10.0]]))[0, 0] == expect


def test_turbulence_is_small_beside_the_static_wind() -> None:
    w = DrydenWind.draw(DrydenConfig(static_mode=StaticWindMode.NONE), flight_rngs(2, 50))
    a = w.amplitudes_m_s(np.full(50, 30.0))
    std = np.sqrt(0.5 * np.sum(a**2, axis=2))
    assert np.all(std < 0.35) and np.all(std > 0.0)
    assert math.isclose(float(w.w20_m_s[0]), 2.0)
