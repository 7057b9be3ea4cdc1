"""Intents drawn from a forecast's tube: the confidence scaling, every slice held by a volume, and the
over-approximation the merging is allowed."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from service.utm.intents import IntentError, buffered_intent, confidence_scale, forecast_intent, forecast_tube, tube_volumes
from service.utm.volumes import contains


def test_for_a_known_intent_source_the_scale_is_the_measured_one() -> None:
    from service.intent import CONFIDENCES, IntentSource, spread_table

    table = spread_table()
    assert table is not None and set(table.confidence_scales) == set(IntentSource)
    for src in IntentSource:
        scales = table.confidence_scales[src]
        assert scales.shape == (len(CONFIDENCES),) and np.all(np.diff(scales) >= 0)
        assert 0.8 < table.confidence_scale(src, 0.9) < 1.25  # the box was fitted to hold 0.9
        measured = [confidence_scale(p, 0.9, src) for p in (0.5, 0.95, 0.99)]
        assert measured[0] < 1.0 < measured[1] < measured[2]
        assert measured[2] == pytest.approx(table.confidence_scale(src, 0.99) / table.confidence_scale(src, 0.9))
    assert confidence_scale(0.99, 0.9, None) == pytest.approx(confidence_scale(0.99, 0.9))  # no source: the Laplace assumption


def curved_forecast(n: int = 60) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t = np.arange(1.0, n + 1.0)
    pos = np.column_stack([40.0 * np.sin(t / 15.0), 40.0 * (1 - np.cos(t / 15.0)), 30.0 + 0.1 * t])
    hw = np.column_stack([1.0 + 0.4 * t, 1.0 + 0.4 * t, 0.5 + 0.1 * t])
    return t, pos, hw


def test_the_scale_is_the_ratio_of_laplace_quantiles_of_the_per_axis_levels() -> None:
    for p in (0.5, 0.9, 0.95, 0.99):
        q, q0 = p ** (1 / 3), 0.9 ** (1 / 3)
        ref = stats.laplace.ppf(0.5 + q / 2) / stats.laplace.ppf(0.5 + q0 / 2)  # the quantile of |e| at q
        assert confidence_scale(p, 0.9) == pytest.approx(ref, rel=1e-9)
    assert confidence_scale(0.9, 0.9) == pytest.approx(1.0)
    with pytest.raises(IntentError) as err:
        confidence_scale(0.9999, 0.9)
    assert err.value.field == "confidence"


def test_every_box_of_the_tube_and_the_straight_path_between_them_is_inside(rng: np.random.Generator) -> None:
    t, pos, hw = curved_forecast()
    it = forecast_intent(0.0, [0.0, 0.0, 30.0], t, pos, hw, 0.9, 0.95)
    tt, pp, hh = forecast_tube(0.0, [0.0, 0.0, 30.0], t, pos, hw, confidence_scale(0.95, 0.9))
    # random points of each box, and along the straight path between consecutive boxes (box interpolated too)
    k = rng.integers(0, tt.size - 1, 5000)
    u = rng.uniform(0.0, 1.0, 5000)[:, None]
    corner = rng.uniform(-1.0, 1.0, (5000, 3))
    at_t = tt[k] + u[:, 0] * (tt[k + 1] - tt[k])
    centre = pp[k] + u * (pp[k + 1] - pp[k])
    half = hh[k] + u * (hh[k + 1] - hh[k])
    assert contains(it.volumes, at_t, centre + corner * half).all()
    assert it.slices == t.size and len(it.volumes) < it.slices
    assert 0.0 <= it.added_share <= 0.25 + 1e-9
    assert it.added_area_m2 >= 0.0 and it.tube_area_m2 > 0.0
    # consecutive volumes meet in time and cover now .. the horizon
    assert it.volumes[0].t_start_s == 0.0 and it.volumes[-1].t_end_s == t[-1]
    assert all(a.t_end_s == b.t_start_s for a, b in zip(it.volumes, it.volumes[1:], strict=False))


def test_a_larger_allowance_merges_into_fewer_volumes_within_it() -> None:
    t, pos, hw = curved_forecast()
    counts = []
    for share in (0.0, 0.25, 1.0, 4.0):
        it = forecast_intent(0.0, [0.0, 0.0, 30.0], t, pos, hw, 0.9, 0.9, share)
        assert it.added_share <= share + 1e-9
        counts.append(len(it.volumes))
    assert counts == sorted(counts, reverse=True) and counts[0] > counts[-1]


def test_higher_confidence_holds_the_lower_ones_intent() -> None:
    t, pos, hw = curved_forecast()
    lo = forecast_intent(0.0, [0.0, 0.0, 30.0], t, pos, hw, 0.9, 0.9)
    hi = forecast_intent(0.0, [0.0, 0.0, 30.0], t, pos, hw, 0.9, 0.99)
    for v in lo.volumes:
        corners = np.array([[x, y, z] for x, y in v.polygon_enu_m for z in (v.z_min_m, v.z_max_m)])
        for when in (v.t_start_s, 0.5 * (v.t_start_s + v.t_end_s), v.t_end_s):
            assert contains(hi.volumes, np.full(len(corners), when), corners).all()


def test_no_interval_no_intent_and_a_bad_tube_is_refused() -> None:
    t, pos, hw = curved_forecast(5)
    with pytest.raises(IntentError, match="interval"):
        forecast_intent(0.0, [0.0, 0.0, 30.0], t, pos, None, None, 0.9)
    with pytest.raises(IntentError, match="increase"):
        tube_volumes(t[::-1], pos, hw)
    fixed = buffered_intent(t, pos, 10.0, 5.0)
    assert all(v.z_max_m - v.z_min_m >= 10.0 for v in fixed.volumes)
