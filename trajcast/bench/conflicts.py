"""``trajcast bench conflicts``: the conflict engine against plain all-pairs numpy, time and memory.

Traffic (:func:`random_traffic`, seeded): vehicles placed uniformly in a square at a constant
density of 6.25 vehicles/km^2 (10,000 vehicles in 40 km x 40 km; the square shrinks with N), at
30-120 m altitude, 5-15 m/s in random directions, each on a gentle constant-rate turn (|rate| <=
3 deg/s); 60 % fly level, the others climb or descend at up to 1 m/s, held within the altitude band.
Forecasts cover 60 s at 1 s (T = 61). The widened row adds 90 % half-widths growing with lead time,
1 m + 0.25 m/s horizontally and 0.5 m + 0.05 m/s vertically, to every vehicle. Minima 50 m / 15 m.

Rows (one process, one after the other, on the same machine state):

- ``forecast``: :func:`detect` on the forecasts; ``forecast (widened)`` with the half-widths;
- ``forecast all-pairs reference``: :func:`detect_brute_force` (N x N matrices per segment) at
  N <= 1,000 only (N = 100 with ``quick``): O(N^2 T) time, O(N^2) memory; ``same_pairs`` checks
  that it finds the engine's pairs;
- ``state-based`` at N = 5,000 (N = 1,000 with ``quick``): straight lines from the first sample's
  position and velocity, 60 s horizon, beside ``state-based all-pairs reference``
  (:func:`all_pairs_state_based`, BlueSky's way: N x N matrices), with ``speedup`` (reference
  seconds / engine seconds) and ``same_pairs`` (identical pair sets).

``seconds``: the engine rows are the best of REPEATS untraced calls after a warm-up (one with
``quick``), ``peak_mib`` the peak traced by tracemalloc (numpy's buffers included) during one more
call, above what was allocated before it (the inputs are not counted). The references take
seconds: one call, traced, gives both figures. Wall-clock figures on the shared 2-core machine
vary by tens of percent between runs. Measured (best of 3, 2 cores shared): forecast N = 10,000
about 50-75 ms, 19 MiB; state-based N = 5,000 about 17-26 ms against 4.6 s and 3.6 GiB for the
all-pairs reference (~180-270x).

Dense rows (:func:`bench_dense`, ``python -m trajcast.bench.conflicts --dense``): N vehicles hovering
within a few metres of one spot, every pair in conflict (what spoofed vehicles or a hostile
POST /v1/conflicts/check can cause). ``unbounded`` is the unbounded engine: every pair through
:func:`detect` and into the answer; ``bounded`` is :func:`detect_worst` with the service's default
limit (1,000). Each row runs in a fresh interpreter: seconds (engine and JSON), peak RSS above
what the interpreter held before the call, pairs in the answer, total pairs, the answer's bytes.
``live cycle grid``: the grid the live cycle's forecasts are put on (61 samples), what
GET /v1/conflicts and the alerts ran through :func:`detect` before.
"""

from __future__ import annotations

import json
import logging
import resource
import subprocess
import sys
import time
import tracemalloc
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from service.conflicts.engine import Conflict, Detection, detect, detect_state_based, detect_worst
from service.conflicts.reference import all_pairs_state_based, detect_brute_force
from trajcast.bench.common import best_of, print_table

log = logging.getLogger(__name__)

REPEATS = 3
STATE_BASED_N = 5000
BRUTE_FORCE_MAX_N = 1000


@dataclass(frozen=True)
class TrafficConfig:
    density_per_km2: float = 6.25  # 10,000 vehicles in 40 km x 40 km
    z_min_m: float = 30.0
    z_max_m: float = 120.0
    speed_min_m_s: float = 5.0
    speed_max_m_s: float = 15.0
    turn_rate_max_deg_s: float = 3.0
    level_fraction: float = 0.6
    climb_max_m_s: float = 1.0
    horizon_s: float = 60.0
    dt_s: float = 1.0


@dataclass(frozen=True)
class Traffic:
    t_s: np.ndarray  # (T,)
    pos_m: np.ndarray  # (N, T, 3) ENU
    vel_m_s: np.ndarray  # (N, 3) at t_s[0]
    side_m: float


def random_traffic(n: int, seed: int, config: TrafficConfig = TrafficConfig()) -> Traffic:
    """Seeded random traffic: uniform in a square sized for the density, constant-rate turns, clipped climbs."""
    rng = np.random.default_rng(seed)
    side = float(np.sqrt(n / config.density_per_km2) * 1000.0)
    t = np.arange(0.0, config.horizon_s + 0.5 * config.dt_s, config.dt_s)
    x0 = rng.uniform(-side / 2, side / 2, n)
    y0 = rng.uniform(-side / 2, side / 2, n)
    z0 = rng.uniform(config.z_min_m, config.z_max_m, n)
    speed = rng.uniform(config.speed_min_m_s, config.speed_max_m_s, n)
    psi0 = rng.uniform(-np.pi, np.pi, n)
    omega = np.deg2rad(rng.uniform(-config.turn_rate_max_deg_s, config.turn_rate_max_deg_s, n))
    climb = np.where(rng.random(n) < config.level_fraction, 0.0, rng.uniform(-config.climb_max_m_s, config.climb_max_m_s, n))
    psi = psi0[:, None] + omega[:, None] * t[None, :]  # heading from east, counter-clockwise
    turning = (np.abs(omega) > 1e-12)[:, None]
    radius = speed[:, None] / np.where(turning, omega[:, None], 1.0)  # signed turn radius
    sin0, cos0 = np.sin(psi0)[:, None], np.cos(psi0)[:, None]
    x = x0[:, None] + np.where(turning, radius * (np.sin(psi) - sin0), speed[:, None] * cos0 * t)
    y = y0[:, None] + np.where(turning, -radius * (np.cos(psi) - cos0), speed[:, None] * sin0 * t)
    z = np.clip(z0[:, None] + climb[:, None] * t[None, :], config.z_min_m, config.z_max_m)
    pos = np.stack([x, y, z], axis=-1)
    vel = np.stack([speed * np.cos(psi0), speed * np.sin(psi0), climb], axis=-1)
    return Traffic(t, pos, vel, side)


def widening(traffic: Traffic) -> tuple[np.ndarray, np.ndarray]:
    """The bench's 90 % half-widths (N, T): 1 m + 0.25 m/s lead time horizontally, 0.5 m + 0.05 m/s vertically."""
    lead = traffic.t_s - traffic.t_s[0]
    n = traffic.pos_m.shape[0]
    return np.broadcast_to(1.0 + 0.25 * lead, (n, len(lead))), np.broadcast_to(0.5 + 0.05 * lead, (n, len(lead)))


def _traced(fn: Callable[[], list[Conflict]]) -> tuple[list[Conflict], float, float]:
    """One call under tracemalloc: result, seconds, peak MiB above what was allocated before the call."""
    tracemalloc.start()
    try:
        base = tracemalloc.get_traced_memory()[0]
        t0 = time.perf_counter()
        out = fn()
        seconds = time.perf_counter() - t0
        return out, seconds, (tracemalloc.get_traced_memory()[1] - base) / 2**20
    finally:
        tracemalloc.stop()


def _pairs(conflicts: list[Conflict]) -> set[tuple[int, int]]:
    return {(c.i, c.j) for c in conflicts}


def _row(mode: str, n: int, fn: Callable[[], list[Conflict]], repeats: int) -> tuple[dict[str, Any], list[Conflict]]:
    """Timed: best of ``repeats`` untraced calls after a warm-up, then one traced call for the memory.

    ``repeats=0`` (the all-pairs references, seconds per call): one traced call gives both figures
    (tracemalloc's cost per allocation is small beside N x N array operations).
    """
    if repeats:
        found = fn()
        seconds = best_of(fn, repeats)
        _, _, peak = _traced(fn)
    else:
        found, seconds, peak = _traced(fn)
    log.info("%s N=%d: %.4f s, %d pairs, %.1f MiB", mode, n, seconds, len(found), peak)
    return {"mode": mode, "n": n, "seconds": seconds, "pairs": len(found), "peak_mib": peak}, found


def bench_conflicts(sizes: Sequence[int] = (100, 1000, 10000), quick: bool = False, seed: int = 0) -> list[dict[str, Any]]:
    """Rows: mode, n, seconds, pairs, peak_mib; the reference rows add same_pairs, the state-based reference speedup."""
    repeats = 1 if quick else REPEATS
    rows: list[dict[str, Any]] = []
    for n in sizes:
        tr = random_traffic(n, seed)
        wh, wv = widening(tr)
        row, found = _row("forecast", n, lambda tr=tr: detect(tr.t_s, tr.pos_m), repeats)
        rows.append(row)
        row, _ = _row("forecast (widened)", n, lambda tr=tr, wh=wh, wv=wv: detect(tr.t_s, tr.pos_m, widen_h_m=wh, widen_v_m=wv), repeats)
        rows.append(row)
        if n <= (BRUTE_FORCE_MAX_N if not quick else 100):
            row, ref = _row("forecast all-pairs reference", n, lambda tr=tr: detect_brute_force(tr.t_s, tr.pos_m), 0)
            row["same_pairs"] = _pairs(ref) == _pairs(found)
            rows.append(row)
    n = 1000 if quick else STATE_BASED_N
    tr = random_traffic(n, seed)
    horizon = float(tr.t_s[-1] - tr.t_s[0])
    p0 = np.ascontiguousarray(tr.pos_m[:, 0])
    row, found = _row("state-based", n, lambda: detect_state_based(p0, tr.vel_m_s, horizon), repeats)
    rows.append(row)
    ref_row, ref = _row("state-based all-pairs reference", n, lambda: all_pairs_state_based(p0, tr.vel_m_s, horizon), 0)
    ref_row["same_pairs"] = _pairs(ref) == _pairs(found)
    ref_row["speedup"] = ref_row["seconds"] / row["seconds"]
    rows.append(ref_row)
    return rows


def print_rows(rows: list[dict[str, Any]]) -> None:
    """The table of :func:`bench_conflicts` (CLI output)."""
    table = []
    for r in rows:
        check = []
        if "same_pairs" in r:
            check.append("same pairs" if r["same_pairs"] else "DIFFERENT PAIRS")
        if "speedup" in r:
            check.append(f"state-based engine {r['speedup']:,.0f}x faster")
        table.append((r["mode"], r["n"], r["seconds"], r["pairs"], r["peak_mib"], ", ".join(check)))
    print_table(("mode", "N", "seconds", "pairs", "peak MiB", "check"), table, ("<", ">", ">.4f", ">", ">.1f", "<"))
    print(f"traffic: {TrafficConfig().density_per_km2:g} vehicles/km^2 (10,000 in 40 km x 40 km), 30-120 m, 5-15 m/s, 60 s at 1 s; minima 50 m / 15 m")


# ---------------------------------------------------------------------------------------------- dense

DENSE_LIMIT = 1000  # the service's default max_conflicts
DENSE_CASES = (("conflicts/check", 2000, 2), ("conflicts/check", 3000, 2), ("live cycle grid", 300, 61))


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _spot(n: int, t_points: int) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(float(t_points))
    pos = np.zeros((n, t_points, 3))
    pos[:, :, 0] = 0.001 * np.arange(n)[:, None]
    pos[:, :, 2] = 30.0
    return t, pos


def _answer_bytes(conflicts: list[Conflict], now: float) -> int:
    """The JSON answer's size: one ConflictOut object per conflict (ids as the check's "t0000")."""
    out = [
        {
            "a": f"t{c.i:04d}",
            "b": f"t{c.j:04d}",
            "t_first_loss_s": c.t_first_loss_s,
            "time_to_loss_s": max(0.0, c.t_first_loss_s - now),
            "t_cpa_s": c.t_cpa_s,
            "h_dist_cpa_m": c.h_dist_cpa_m,
            "v_dist_cpa_m": c.v_dist_cpa_m,
            "h_sep_m": c.h_sep_m,
            "v_sep_m": c.v_sep_m,
            "alert": "warning",
        }
        for c in conflicts
    ]
    return len(json.dumps({"conflicts": out}, separators=(",", ":")))


def dense_row(case: str, n: int, t_points: int, kind: str) -> dict[str, Any]:
    """One dense row in this process: seconds, the peak RSS above the start (MiB), pairs answered, total, answer bytes."""
    t, pos = _spot(n, t_points)
    base = peak_rss_mib()
    t0 = time.perf_counter()
    det = _as_detection(detect(t, pos)) if kind == "unbounded" else detect_worst(t, pos, limit=DENSE_LIMIT)
    size = _answer_bytes(det.conflicts, float(t[0]))
    seconds = time.perf_counter() - t0
    return {
        "case": case,
        "n": n,
        "kind": kind,
        "seconds": seconds,
        "peak_mib": peak_rss_mib() - base,
        "pairs": len(det.conflicts),
        "total": det.total_at_least,
        "answer_bytes": size,
    }


def bench_dense(cases: Sequence[tuple[str, int, int]] = DENSE_CASES, unbounded: bool = True, timeout_s: float = 900.0) -> list[dict[str, Any]]:
    """Rows: case, n, kind (unbounded, bounded), seconds, peak_mib (RSS above the start), pairs (answered), total, answer_bytes.

    Each row in a fresh interpreter (``--dense-row``), so that its peak RSS is its own."""
    rows: list[dict[str, Any]] = []
    for case, n, t_points in cases:
        for kind in ("unbounded", "bounded") if unbounded else ("bounded",):
            argv = [sys.executable, "-m", "trajcast.bench.conflicts", "--dense-row", case, str(n), str(t_points), kind]
            done = subprocess.run(argv, capture_output=True, text=True, timeout=timeout_s, check=True)
            row = json.loads(done.stdout.strip().splitlines()[-1])
            log.info("dense %s", row)
            rows.append(row)
    return rows


def _as_detection(found: list[Conflict]) -> Detection:
    return Detection(found, len(found), False)


def print_dense(rows: list[dict[str, Any]]) -> None:
    """The table of :func:`bench_dense`."""
    table = [(r["case"], r["n"], r["kind"], r["seconds"], r["peak_mib"], r["pairs"], r["total"], r["answer_bytes"] / 1e6) for r in rows]
    headers = ("case", "N", "kind", "seconds", "peak MiB", "answered", "total", "answer MB")
    print_table(headers, table, ("<", ">", "<", ">.2f", ">.1f", ">", ">", ">.2f"))
    print(f"N vehicles {0.001:g} m apart on a line at one spot, every pair in conflict; bounded: the worst {DENSE_LIMIT}; peak RSS above the start")


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO)
    if sys.argv[1:2] == ["--dense-row"]:
        case, n, t_points, kind = sys.argv[2:6]
        print(json.dumps(dense_row(case, int(n), int(t_points), kind)))
    elif "--dense" in sys.argv[1:]:
        print_dense(bench_dense(unbounded="--bounded-only" not in sys.argv[1:]))
    else:
        print_rows(bench_conflicts(quick="--quick" in sys.argv[1:]))
