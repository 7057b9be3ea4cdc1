"""`bench forecast-http` at tiny sizes: a smoke run of every row kind (no timing is asserted)."""

from __future__ import annotations

import pytest

from trajcast.bench.forecast_http import BenchConfig, bench_forecast_http, print_rows, targets

TINY = BenchConfig(
    warmup_s=0.2,
    measure_s=0.5,
    concurrency=(2,),
    batch_vehicles=2,
    batch_concurrency=(1,),
    live_vehicles=6,
    live_repeats=1,
    engine_s=0.02,
    breakdown_s=0.01,
    accuracy_vehicles=3,
)


def test_bench_forecast_http_smoke(capsys: pytest.CaptureFixture[str]) -> None:
    rows = bench_forecast_http(config=TINY)
    cases = {r["case"] for r in rows}
    assert cases == {"http", "in-process", "breakdown", "live cycle", "accuracy"}
    http = [r for r in rows if r["case"] == "http"]
    assert [(r["client"], r["endpoint"]) for r in http] == [
        (client, endpoint) for client in ("httpx", "raw") for endpoint in ("POST /v1/forecasts", "POST /v1/forecasts/batch")
    ]
    for r in http:
        assert r["errors"] == 0 and r["forecasts_per_s"] > 0
        assert r["max_diff_vs_engine_m"] < 1e-6  # the service answers what the engine computes
    live = next(r for r in rows if r["case"] == "live cycle")
    assert live["vehicles"] == live["forecasts"] == 6 and live["cycle_s"] > 0  # every simulated vehicle came through the bridge
    assert set(targets(rows)) == {"http_met", "best_within_p99", "live_met"}
    print_rows(rows)
    assert "where the time goes" in capsys.readouterr().out
