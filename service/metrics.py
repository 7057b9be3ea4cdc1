"""Prometheus metrics of one service instance (its own registry: no import-time global state)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest

if TYPE_CHECKING:
    from service.bridge.bridge import Bridge

LATENCY_BUCKETS_S = (0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0)


class Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.forecast_latency = Histogram("trajcast_forecast_latency_seconds", "forecast request latency", ["kind"], buckets=LATENCY_BUCKETS_S, registry=r)
        self.forecasts = Counter("trajcast_forecasts_total", "forecasts computed", ["kind"], registry=r)
        self.rejected = Counter("trajcast_requests_rejected_total", "requests shed or refused", ["reason"], registry=r)
        self.conflicts = Gauge("trajcast_conflicts", "conflicting pairs in the last live cycle", ["alert"], registry=r)
        self.conformance = Gauge("trajcast_conformance_vehicles", "vehicles with a declared intent, by conformance state", ["state"], registry=r)
        self.live_cycle = Histogram("trajcast_live_cycle_seconds", "duration of a live forecast + conflict cycle", buckets=LATENCY_BUCKETS_S, registry=r)
        self.vehicles = Gauge("trajcast_vehicles", "tracked vehicles", ["link_state"], registry=r)
        self.ingest = Gauge("trajcast_ingest_total", "bridge ingest counters (monotonic)", ["counter"], registry=r)
        self.signing = Gauge("trajcast_mavlink_signing_total", "MAVLink 2 signing outcomes (monotonic; dropped_* not applied)", ["outcome"], registry=r)
        self.jobs = Gauge("trajcast_jobs", "fine-tune jobs", ["state"], registry=r)
        self.stream_clients = Gauge("trajcast_stream_clients", "WebSocket stream clients connected", registry=r)
        # bridge-wide, by reason; and per vehicle for the vehicles tracked now (bounded by mavlink_max_vehicles:
        # a dropped vehicle's series goes with it), the same counts as each vehicle's "rejected" in /v1/vehicles
        self.mavlink_rejected = Gauge("trajcast_mavlink_rejected_total", "MAVLink messages rejected at the bridge (monotonic)", ["reason"], registry=r)
        self.vehicle_rejected = Gauge(
            "trajcast_mavlink_vehicle_rejected", "MAVLink messages rejected, per tracked vehicle (monotonic while tracked)", ["vehicle", "reason"], registry=r
        )
        self.vehicles_refused = Gauge("trajcast_vehicles_refused_total", "new MAVLink vehicles refused, per batch (monotonic)", ["reason"], registry=r)

    def update_bridge(self, bridge: Bridge) -> None:
        """The bridge's ingest, rejection and refusal counters into their gauges (at scrape time)."""
        for k, v in bridge.decoder_counters().items():
            self.ingest.labels(k).set(v)
        for reason, n in bridge.rejected_totals().items():
            self.mavlink_rejected.labels(reason).set(n)
        self.vehicle_rejected.clear()
        for uid, counts in bridge.rejected_by_vehicle().items():
            for reason, n in counts.items():
                self.vehicle_rejected.labels(uid, reason).set(n)
        for reason, n in bridge.stats()["bridge"]["vehicles_refused"].items():
            self.vehicles_refused.labels(reason).set(n)

    def render(self) -> bytes:
        return generate_latest(self.registry)
