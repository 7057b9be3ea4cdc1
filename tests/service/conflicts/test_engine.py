"""The conflict engine: exact geometry, the brute-force and closed-form references, bad input."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from service.conflicts.engine import Conflict, detect, detect_state_based, detect_state_based_worst, detect_worst
from service.conflicts.reference import all_pairs_state_based, detect_brute_force
from trajcast.bench.conflicts import TrafficConfig, random_traffic
from trajcast.errors import ConflictError

T60 = np.arange(0.0, 61.0, 1.0)  # 60 s at 1 s


def line(p0: tuple[float, float, float], v: tuple[float, float, float], t: np.ndarray = T60) -> np.ndarray:
    """(T, 3) positions p0 + v t."""
    return np.asarray(p0, float)[None, :] + np.asarray(v, float)[None, :] * t[:, None]


def two(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.stack([a, b])


def only(conflicts: list[Conflict]) -> Conflict:
    assert len(conflicts) == 1, conflicts
    return conflicts[0]


# ---------------------------------------------------------------------------------------------
# exact geometry


def test_head_on_first_loss_and_cpa() -> None:
    # 1,000 m apart closing at 20 m/s: loss while |1000 - 20 t| < 50, i.e. (47.5, 52.5); CPA at 50 s, 0 m
    pos = two(line((-500, 0, 50), (10, 0, 0)), line((500, 0, 50), (-10, 0, 0)))
    c = only(detect(T60, pos))
    assert (c.i, c.j) == (0, 1)
    assert c.t_first_loss_s == pytest.approx(47.5, abs=1e-12)
    assert c.t_last_loss_s == pytest.approx(52.5, abs=1e-12)
    assert c.t_cpa_s == pytest.approx(50.0, abs=1e-12)
    assert c.h_dist_cpa_m == pytest.approx(0.0, abs=1e-9)
    assert c.v_dist_cpa_m == 0.0
    assert (c.h_sep_m, c.v_sep_m, c.widen_h_m, c.widen_v_m) == (50.0, 15.0, 0.0, 0.0)


def test_head_on_with_lateral_and_vertical_offset() -> None:
    # 30 m lateral: |1000 - 20 t|^2 + 900 < 2500 -> (48, 52); 10 m vertical keeps the loss
    pos = two(line((-500, 0, 50), (10, 0, 0)), line((500, 30, 60), (-10, 0, 0)))
    c = only(detect(T60, pos))
    assert c.t_first_loss_s == pytest.approx(48.0, abs=1e-9)
    assert c.t_last_loss_s == pytest.approx(52.0, abs=1e-9)
    assert c.t_cpa_s == pytest.approx(50.0, abs=1e-9)
    assert c.h_dist_cpa_m == pytest.approx(30.0, abs=1e-9)
    assert c.v_dist_cpa_m == pytest.approx(10.0, abs=1e-12)


@pytest.mark.parametrize(("offset_m", "conflict"), [(49.0, True), (51.0, False), (50.0, False)])
def test_parallel_pair_horizontal(offset_m: float, conflict: bool) -> None:
    pos = two(line((0, 0, 50), (10, 0, 0)), line((0, offset_m, 50), (10, 0, 0)))
    found = detect(T60, pos)
    assert bool(found) is conflict
    assert bool(detect_brute_force(T60, pos)) is conflict
    if conflict:
        c = only(found)
        assert (c.t_first_loss_s, c.t_last_loss_s) == (0.0, 60.0)  # the whole horizon
        assert c.t_cpa_s == 0.0  # constant distance: the earliest time wins the tie
        assert c.h_dist_cpa_m == offset_m


@pytest.mark.parametrize(("dz_m", "conflict"), [(14.0, True), (16.0, False), (15.0, False), (-14.0, True)])
def test_vertical_separation(dz_m: float, conflict: bool) -> None:
    pos = two(line((0, 0, 50), (10, 0, 0)), line((0, 0, 50 + dz_m), (10, 0, 0)))
    found = detect(T60, pos)
    assert bool(found) is conflict
    if conflict:
        assert only(found).v_dist_cpa_m == abs(dz_m)


def test_crossing_between_samples_is_found() -> None:
    # samples every 10 s; perpendicular tracks at 15 m/s crossing the same point at t = 15 s
    t = np.arange(0.0, 61.0, 10.0)
    pos = two(line((-225, 0, 50), (15, 0, 0), t), line((0, -225, 50), (0, 15, 0), t))
    assert np.all(np.hypot(*(pos[1, :, :2] - pos[0, :, :2]).T) > 100.0)  # no sample is in loss
    c = only(detect(t, pos))
    half = 50.0 / (15.0 * math.sqrt(2.0))  # |d(t)| = 15 sqrt(2) |t - 15|
    assert c.t_first_loss_s == pytest.approx(15.0 - half, abs=1e-9)
    assert c.t_last_loss_s == pytest.approx(15.0 + half, abs=1e-9)
    assert c.t_cpa_s == pytest.approx(15.0, abs=1e-9)
    assert c.h_dist_cpa_m == pytest.approx(0.0, abs=1e-9)


def test_tangent_path_touching_the_boundary_is_not_a_loss() -> None:
    # a hovering vehicle and one passing at exactly 50 m: the distance reaches 50 m at one instant only
    hover = line((0, 0, 50), (0, 0, 0))
    assert detect(T60, two(hover, line((-300, 50, 50), (10, 0, 0)))) == []
    c = only(detect(T60, two(hover, line((-300, 49.9, 50), (10, 0, 0)))))
    assert c.t_cpa_s == pytest.approx(30.0, abs=1e-9)
    assert c.h_dist_cpa_m == pytest.approx(49.9, abs=1e-9)


def test_vertical_distance_touching_15_m_at_one_sample_is_not_a_loss() -> None:
    # same horizontal track; the other descends to exactly 15 m above at t = 30 s, then climbs again
    a = line((0, 0, 50), (5, 0, 0))
    b = a.copy()
    for dz_min, conflict in [(15.0, False), (14.9, True)]:
        b[:, 2] = 50 + dz_min + np.abs(T60 - 30.0) * 0.5
        found = detect(T60, two(a, b))
        assert bool(found) is conflict
        assert bool(detect_brute_force(T60, two(a, b))) is conflict
        if conflict:
            c = only(found)  # dz = dz_min + 0.5 |t - 30| < 15  <=>  |t - 30| < 0.2
            assert c.t_first_loss_s == pytest.approx(29.8, abs=1e-9)
            assert c.t_last_loss_s == pytest.approx(30.2, abs=1e-9)


def test_loss_at_the_first_and_last_samples() -> None:
    # three pairs on tracks 5 km apart, each: a hovering vehicle and a mover
    pos = np.stack(
        [
            line((0, 0, 50), (0, 0, 0)),
            line((10, 0, 50), (2, 0, 0)),  # 10 m away at t = 0 (already in loss), 50 m at t = 20 s
            line((0, 5000, 50), (0, 0, 0)),
            line((1000, 5000, 50), (-16, 0, 0)),  # 40 m at t = 60 s: loss from 59.375 s to the end
            line((0, 10000, 50), (0, 0, 0)),
            line((2000, 10000, 50), (-32.5, 0, 0)),  # exactly 50 m at t = 60 s: no loss within the horizon
        ]
    )
    found = detect(T60, pos)
    assert [c.pair for c in found] == [(0, 1), (2, 3)]
    c01, c23 = found
    assert c01.t_first_loss_s == 0.0 and c01.t_cpa_s == 0.0
    assert c01.t_last_loss_s == pytest.approx(20.0, abs=1e-9)
    assert c23.t_first_loss_s == pytest.approx(59.375, abs=1e-9)
    assert c23.t_last_loss_s == 60.0
    assert c23.t_cpa_s == 60.0
    assert c23.h_dist_cpa_m == pytest.approx(40.0, abs=1e-9)


def test_per_vehicle_minima_take_the_larger() -> None:
    # vehicles 0 and 1 fly 70 m apart, 2 flies 70 m from 1 on the other side (140 m from 0)
    pos = np.stack([line((0, 0, 50), (10, 0, 0)), line((0, 70, 50), (10, 0, 0)), line((0, 140, 50), (10, 0, 0))])
    assert detect(T60, pos, h_sep_m=[50, 50, 50]) == []
    found = detect(T60, pos, h_sep_m=[80, 50, 50])  # 0 is a larger vehicle: 0-1 needs 80 m, 1-2 still 50 m
    assert [(c.i, c.j, c.h_sep_m) for c in found] == [(0, 1, 80.0)]
    found = detect(T60, pos, h_sep_m=[50, 80, 50])  # 1 needs 80 m from everyone
    assert [(c.i, c.j, c.h_sep_m) for c in found] == [(0, 1, 80.0), (1, 2, 80.0)]
    assert detect_brute_force(T60, pos, h_sep_m=[50, 80, 50]) == found
    # vertically: 20 m apart, one vehicle needs 25 m
    pos2 = two(line((0, 0, 50), (10, 0, 0)), line((0, 0, 70), (10, 0, 0)))
    assert detect(T60, pos2) == []
    c = only(detect(T60, pos2, v_sep_m=np.array([15.0, 25.0])))
    assert c.v_sep_m == 25.0


def test_widening_turns_a_near_miss_into_a_conflict() -> None:
    pos = two(line((0, 0, 50), (10, 0, 0)), line((0, 55, 50), (10, 0, 0)))
    assert detect(T60, pos) == []
    w = np.full((2, len(T60)), 3.0)  # 50 + 3 + 3 = 56 > 55
    c = only(detect(T60, pos, widen_h_m=w))
    assert (c.t_first_loss_s, c.h_sep_m, c.widen_h_m) == (0.0, 50.0, 6.0)
    assert detect(T60, pos, widen_h_m=np.full((2, len(T60)), 2.4)) == []
    # vertically: 16 m apart, 0.6 m each way
    pos_v = two(line((0, 0, 50), (10, 0, 0)), line((0, 0, 66), (10, 0, 0)))
    assert detect(T60, pos_v) == []
    c = only(detect(T60, pos_v, widen_v_m=np.full((2, len(T60)), 0.6)))
    assert c.widen_v_m == pytest.approx(1.2)


def test_widening_is_conservative_within_a_segment() -> None:
    # half-widths growing 0.1 m/s from 0: interpolated, 55 m would be lost after t = 25 s; with the
    # larger end per segment (samples every 10 s) the segment [20, 30] is widened by 3 + 3 m from its start
    t = np.arange(0.0, 61.0, 10.0)
    pos = two(line((0, 0, 50), (10, 0, 0), t), line((0, 55, 50), (10, 0, 0), t))
    w = np.tile(0.1 * t, (2, 1))
    c = only(detect(t, pos, widen_h_m=w))
    assert c.t_first_loss_s == 20.0  # <= 25 s, the first loss with interpolated widths
    assert c.widen_h_m == pytest.approx(6.0)
    assert only(detect_brute_force(t, pos, widen_h_m=w)) == c


def test_few_vehicles_and_order() -> None:
    assert detect(T60, np.zeros((0, 61, 3))) == []
    assert detect(T60, line((0, 0, 50), (1, 0, 0))[None]) == []
    assert detect_state_based(np.zeros((1, 3)), np.zeros((1, 3)), 60.0) == []
    # three vehicles at one point: every pair, i < j, sorted
    pos = np.stack([line((0, 0, 50), (1, 0, 0))] * 3)
    assert [(c.i, c.j) for c in detect(T60, pos)] == [(0, 1), (0, 2), (1, 2)]


# ---------------------------------------------------------------------------------------------
# random traffic against the references

DENSE = TrafficConfig(density_per_km2=60.0)  # 250 vehicles in about 2 km x 2 km


def _dense_traffic(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Random traffic with the degenerate cases mixed in: hovering, identical velocities, the same altitude."""
    tr = random_traffic(n, seed, DENSE)
    pos = tr.pos_m.copy()
    rng = np.random.default_rng(seed + 100)
    pos[:10] = pos[:10, :1]  # hovering
    pos[10:20] = pos[20:30] + rng.uniform(-60, 60, (10, 1, 3)) * [1, 1, 0.3]  # the same motion, offset
    pos[30:40, :, 2] = pos[40:50, :, 2]  # the same altitude profile
    return tr.t_s, pos


def _assert_same(found: list[Conflict], ref: list[Conflict], tol: float = 1e-9) -> None:
    assert [c.pair for c in found] == [c.pair for c in ref]
    for a, b in zip(found, ref, strict=True):
        for name in ("t_first_loss_s", "t_last_loss_s", "t_cpa_s", "h_dist_cpa_m", "v_dist_cpa_m", "h_sep_m", "v_sep_m", "widen_h_m", "widen_v_m"):
            assert getattr(a, name) == pytest.approx(getattr(b, name), abs=tol), (a, b, name)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_random_traffic_matches_brute_force(seed: int) -> None:
    t, pos = _dense_traffic(250, seed)
    ref = detect_brute_force(t, pos)
    assert len(ref) > 20  # the test has conflicts to compare
    _assert_same(detect(t, pos), ref)


@pytest.mark.parametrize(("seed", "outlier"), [(4, False), (5, False), (6, True)])
def test_random_traffic_per_vehicle_minima_widening_uneven_steps(seed: int, outlier: bool) -> None:
    t, pos = _dense_traffic(250, seed)
    if outlier:  # one vehicle 500 km away: the broad phase's grid would be too sparse, the k-d tree takes over
        pos[-1] += [500e3, 0, 0]
    rng = np.random.default_rng(seed)
    keep = np.sort(np.r_[0, rng.choice(np.arange(1, 60), 25, replace=False), 60])  # uneven sample times
    t, pos = t[keep], pos[:, keep]
    h = rng.choice([30.0, 50.0, 80.0], len(pos))
    h[7] = 400.0  # one very large minimum: the broad phase's large-box path
    v = rng.choice([10.0, 15.0, 25.0], len(pos))
    lead = t - t[0]
    wh = rng.uniform(0, 1, (len(pos), 1)) * (1 + 0.3 * lead) + rng.uniform(0, 2, (len(pos), len(t)))
    wv = rng.uniform(0, 0.2, (len(pos), 1)) * (1 + lead)
    ref = detect_brute_force(t, pos, h, v, wh, wv)
    assert len(ref) > 20
    assert any(c.i == 7 or c.j == 7 for c in ref)
    for chunk in (1, 4, 15, 60):
        _assert_same(detect(t, pos, h, v, wh, wv, chunk_segments=chunk), ref)


def test_dense_sampling_agrees_with_the_exact_intervals() -> None:
    """An independent check of the per-segment solution: positions interpolated every 5 ms."""
    t, pos = _dense_traffic(60, 7)
    pos = pos[:, :21]  # 20 s
    t = t[:21]
    found = {c.pair: c for c in detect(t, pos)}
    fine = np.arange(0.0, 20.0 + 1e-9, 0.005)
    pf = np.stack([np.stack([np.interp(fine, t, pos[k, :, c]) for c in range(3)], axis=-1) for k in range(len(pos))])
    seen = set()
    for i in range(len(pos)):
        d = pf[i + 1 :] - pf[i]
        h = np.hypot(d[..., 0], d[..., 1])
        loss = (h < 50.0) & (np.abs(d[..., 2]) < 15.0)
        for r in np.flatnonzero(loss.any(axis=1)):
            j = i + 1 + r
            seen.add((i, j))
            c = found[(i, j)]  # every loss seen densely is found
            ts = fine[loss[r]]
            assert c.t_first_loss_s <= ts[0] + 1e-9 and ts[0] - c.t_first_loss_s < 0.005 + 1e-9
            assert c.t_last_loss_s >= ts[-1] - 1e-9 and c.t_last_loss_s - ts[-1] < 0.005 + 1e-9
            assert c.h_dist_cpa_m <= h[r].min() + 1e-9
            assert abs(fine[np.argmin(h[r])] - c.t_cpa_s) < 0.01 or h[r].min() - c.h_dist_cpa_m < 1e-3
    assert len(seen) > 3
    assert set(found) == seen  # and nothing else (no loss here is shorter than 5 ms)


def _random_states(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    p = np.column_stack([rng.uniform(-800, 800, (n, 2)), rng.uniform(30, 120, n)])
    speed, psi = rng.uniform(0, 15, n), rng.uniform(-np.pi, np.pi, n)
    v = np.column_stack([speed * np.cos(psi), speed * np.sin(psi), np.where(rng.random(n) < 0.5, 0.0, rng.uniform(-1, 1, n))])
    v[:10] = 0.0  # hovering
    v[10:20] = v[20:30]  # identical velocities (dv = 0 exactly)
    return p, v


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_state_based_matches_the_classic_cpa_formula(seed: int) -> None:
    p, v = _random_states(300, seed)
    horizon = 60.0
    found = detect_state_based(p, v, horizon)
    assert len(found) > 30
    for c in found:
        dp, dv = p[c.j] - p[c.i], v[c.j] - v[c.i]
        dv2 = dv[0] ** 2 + dv[1] ** 2
        t_cpa = min(max(-(dp[0] * dv[0] + dp[1] * dv[1]) / dv2, 0.0), horizon) if dv2 > 0 else 0.0
        at = dp + dv * t_cpa
        assert c.t_cpa_s == pytest.approx(t_cpa, abs=1e-9)
        assert c.h_dist_cpa_m == pytest.approx(math.hypot(at[0], at[1]), abs=1e-9)
        assert c.v_dist_cpa_m == pytest.approx(abs(at[2]), abs=1e-9)
    ref = all_pairs_state_based(p, v, horizon)
    assert [c.pair for c in found] == [c.pair for c in ref]
    _assert_same(found, ref, tol=1e-9)


def test_state_based_per_vehicle_minima_match_the_reference() -> None:
    p, v = _random_states(300, 9)
    rng = np.random.default_rng(9)
    h, vs = rng.choice([30.0, 50.0, 120.0], 300), rng.choice([10.0, 15.0, 30.0], 300)
    ref = all_pairs_state_based(p, v, 45.0, h, vs)
    assert len(ref) > 30
    _assert_same(detect_state_based(p, v, 45.0, h, vs), ref)


def test_two_sample_forecast_agrees_with_the_independent_closed_form() -> None:
    """The forecast engine's per-segment solver against the BlueSky-style formula of the reference."""
    p, v = _random_states(300, 3)
    horizon = 60.0
    pos = np.stack([p, p + v * horizon], axis=1)
    found = detect(np.array([0.0, horizon]), pos)
    ref = all_pairs_state_based(p, v, horizon)
    assert len(ref) > 30
    _assert_same(found, ref, tol=1e-6)  # velocities recomputed from the ends: rounding only


# ---------------------------------------------------------------------------------------------
# bad input


def _good() -> tuple[np.ndarray, np.ndarray]:
    return T60, np.stack([line((0, 0, 50), (10, 0, 0)), line((0, 40, 50), (10, 0, 0))])


@pytest.mark.parametrize("fn", [detect, detect_brute_force])
def test_bad_forecast_input_names_the_argument(fn: Callable[..., list[Conflict]]) -> None:
    t, pos = _good()
    cases = [
        (dict(t_s=t[:-1]), "pos_m"),
        (dict(pos_m=pos[:, :, :2]), "pos_m"),
        (dict(pos_m=pos[0]), "pos_m"),
        (dict(t_s=t[::-1]), "t_s"),
        (dict(t_s=np.r_[t[:5], t[4:]]), "t_s"),  # a repeated time
        (dict(t_s=t[:1], pos_m=pos[:, :1]), "t_s"),
        (dict(t_s=np.r_[t[:-1], np.inf]), "t_s"),
        (dict(pos_m=np.where(np.arange(61)[None, :, None] == 7, np.nan, pos)), "pos_m"),
        (dict(pos_m="far away"), "pos_m"),
        (dict(h_sep_m=-50.0), "h_sep_m"),
        (dict(h_sep_m=0.0), "h_sep_m"),
        (dict(h_sep_m=[50.0, 50.0, 50.0]), "h_sep_m"),
        (dict(h_sep_m=math.nan), "h_sep_m"),
        (dict(v_sep_m=[15.0, -1.0]), "v_sep_m"),
        (dict(widen_h_m=np.zeros((2, 60))), "widen_h_m"),
        (dict(widen_h_m=np.full((2, 61), -1.0)), "widen_h_m"),
        (dict(widen_v_m=np.full((2, 61), np.inf)), "widen_v_m"),
    ]
    for override, name in cases:
        args = dict(t_s=t, pos_m=pos) | override
        with pytest.raises(ConflictError, match=name):
            fn(**args)
    assert len(fn(t, pos)) == 1  # the good input itself is fine


def test_bad_chunking_and_state_input() -> None:
    t, pos = _good()
    with pytest.raises(ConflictError, match="chunk_segments"):
        detect(t, pos, chunk_segments=0)
    p, v = np.zeros((3, 3)), np.ones((3, 3))
    for fn in (detect_state_based, all_pairs_state_based):
        with pytest.raises(ConflictError, match="vel_m_s"):
            fn(p, v[:2], 60.0)
        with pytest.raises(ConflictError, match="pos_m"):
            fn(p[:, :2], v, 60.0)
        for horizon in (0.0, -5.0, math.nan, math.inf, "soon"):
            with pytest.raises(ConflictError, match="horizon_s"):
                fn(p, v, horizon)
        with pytest.raises(ConflictError, match="h_sep_m"):
            fn(p, v, 60.0, h_sep_m=-1.0)
        with pytest.raises(ConflictError, match="vel_m_s"):
            fn(p, np.full((3, 3), np.nan), 60.0)
        assert len(fn(p, v, 60.0)) == 3


# ---------------------------------------------------------------------------------------------
# the bounded engine: the worst K of detect's conflicts, the same values


def _worst_first(conflicts: list[Conflict]) -> list[Conflict]:
    return sorted(conflicts, key=lambda c: (c.t_first_loss_s, c.h_dist_cpa_m, c.i, c.j))


@pytest.mark.parametrize(("seed", "outlier"), [(4, False), (6, True)])
def test_detect_worst_is_the_worst_k_of_detect(seed: int, outlier: bool) -> None:
    t, pos = _dense_traffic(250, seed)
    if outlier:  # the k-d tree path of the broad phase
        pos[-1] += [500e3, 0, 0]
    rng = np.random.default_rng(seed)
    h = rng.choice([30.0, 50.0, 80.0], len(pos))
    h[7] = 400.0  # the large-box path
    wh = rng.uniform(0, 3, (len(pos), len(t)))
    for args in ((t, pos), (t, pos, h, 15.0, wh, wh * 0.2)):
        ref = _worst_first(detect(*args))
        assert len(ref) > 20
        for limit in (None, 1, 7, len(ref) // 2, len(ref), len(ref) + 5):
            for chunk in (1, 15):
                got = detect_worst(*args, limit=limit, chunk_segments=chunk)
                expected = ref if limit is None else ref[:limit]
                assert got.conflicts == expected, (limit, chunk)  # bit-identical values, worst first
                assert got.truncated == (limit is not None and len(ref) > limit)
                if got.truncated:
                    assert limit is not None and limit < got.total_at_least <= len(ref)
                else:
                    assert got.total_at_least == len(ref)


def test_detect_state_based_worst_is_the_worst_k() -> None:
    p, v = _random_states(2000, 3)
    ref = _worst_first(detect_state_based(p, v, 60.0))
    assert len(ref) > 10
    for limit in (None, 1, 5, len(ref)):
        got = detect_state_based_worst(p, v, 60.0, limit=limit)
        assert got.conflicts == (ref if limit is None else ref[:limit])


def test_detect_worst_at_one_spot_and_bad_limits() -> None:
    n = 400  # 79,800 pairs, every one in loss from the first sample
    pos = np.zeros((n, 3, 3))
    pos[:, :, 0] = 2.0**-6 * np.arange(n)[:, None]  # exact in binary: every neighbour pair exactly as far apart
    t = np.array([0.0, 1.0, 2.0])
    got = detect_worst(t, pos, limit=50)
    assert got.truncated and got.total_at_least == n * (n - 1) // 2 and len(got.conflicts) == 50
    assert [c.h_dist_cpa_m for c in got.conflicts] == [2.0**-6] * 50  # the nearest neighbours first
    assert [(c.i, c.j) for c in got.conflicts[:3]] == [(0, 1), (1, 2), (2, 3)]  # ties by (i, j)
    for bad in (0, -1, 2.5, True):
        with pytest.raises(ConflictError, match="limit"):
            detect_worst(t, pos, limit=bad)  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------------
# the bench, quickly


def test_bench_quick_rows(capsys: pytest.CaptureFixture[str]) -> None:
    from trajcast.bench.conflicts import bench_conflicts, print_rows

    a, b = random_traffic(50, 3), random_traffic(50, 3)
    assert np.array_equal(a.pos_m, b.pos_m)  # seeded
    assert a.side_m == pytest.approx(math.sqrt(50 / 6.25) * 1000.0)
    rows = bench_conflicts(sizes=(100,), quick=True)
    assert [r["mode"] for r in rows] == ["forecast", "forecast (widened)", "forecast all-pairs reference", "state-based", "state-based all-pairs reference"]
    assert all(r["seconds"] > 0 and r["peak_mib"] > 0 for r in rows)
    assert rows[2]["same_pairs"] is True and rows[4]["same_pairs"] is True
    assert rows[3]["n"] == 1000 and rows[4]["speedup"] > 1.0
    assert rows[1]["pairs"] >= rows[0]["pairs"]  # widening only adds conflicts
    print_rows(rows)
    out = capsys.readouterr().out
    assert "state-based all-pairs reference" in out and "same pairs" in out


def test_involving_keeps_only_the_pairs_of_those_vehicles() -> None:
    """GET /v1/conflicts?vehicles=: the worst pairs that involve the given vehicles, the same values
    as detect's for those pairs, even when the other pairs are many more than the limit."""
    t, pos = _dense_traffic(250, 5)
    ref = _worst_first(detect(t, pos))
    mask = np.zeros(len(pos), dtype=bool)
    mask[[3, 40, 41]] = True
    mine = [c for c in ref if mask[c.i] or mask[c.j]]
    assert 0 < len(mine) < len(ref)
    for limit in (None, 1, len(mine)):
        got = detect_worst(t, pos, limit=limit, involving=mask)
        assert got.conflicts == (mine if limit is None else mine[:limit])
    p, v = _random_states(2000, 3)
    ref_state = _worst_first(detect_state_based(p, v, 60.0))
    mask = np.zeros(len(p), dtype=bool)
    mask[sorted({c.i for c in ref_state[:3]})] = True
    got_state = detect_state_based_worst(p, v, 60.0, limit=None, involving=mask)
    assert got_state.conflicts == [c for c in ref_state if mask[c.i] or mask[c.j]]
    with pytest.raises(ConflictError, match="involving"):
        detect_worst(t, pos, limit=None, involving=np.ones(3, dtype=bool))
