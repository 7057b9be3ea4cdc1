"""The FastAPI application: routers, error shapes, request-size limit, and the service's life cycle
(bridge, models, the live cycle) in one lifespan with clean cancellation on shutdown."""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import time
from collections.abc import AsyncIterator, Callable
from typing import Any

from fastapi import FastAPI
from starlette.types import ASGIApp, Receive, Scope, Send

from models.registry import open_registry
from service.auth import Authenticator
from service.bridge.bridge import Bridge
from service.errors_http import add_error_handlers
from service.forecast import ActiveVersions, ForecastEngine, MicroBatcher
from service.heavy import HeavyWork
from service.jobs import JOBS_DB_NAME, JobManager, open_job_store
from service.live.cycle import CycleResult, LiveCycle
from service.live.plans import PlanStore
from service.metrics import Metrics
from service.request_guards import BodyGuard, HostPolicy, OriginPolicy, TrustedHosts, send_json, service_hosts
from service.routers import components, conflicts, conformance, deployment, forecasts, frame, health, intents, jobs, models, rid, stream, vehicles, web
from service.scale.config import ScaleConfig
from service.scale.connection import RedisUnavailableError, check_reachable, make_client
from service.scale.models_jobs import start_shared_models
from service.scale.node import ScaleNode
from service.scale.shared import SharedIntents, SharedPlans
from service.schemas.requests import schema_with_settings
from service.settings import ServiceSettings
from service.state import Services
from service.stream.hub import StreamHub
from service.utm.conformance import ConformanceMonitor, ConformanceState
from trajcast import __version__
from trajcast.errors import TrajcastError

log = logging.getLogger(__name__)

AUTH_OFF_NOTICE = "AUTH IS OFF: every request is allowed. Use this only for a local demo."


class BodySizeLimit:
    """413 for request bodies over ``limit`` bytes, by Content-Length or while streaming (chunked).

    A body found too long while streaming is answered here, at once, and the route is told that the
    client left: raising instead would not do, since FastAPI turns any error while it reads a JSON
    body into its own 400. Whatever the route then answers or raises is dropped (the 413 went out)."""

    def __init__(self, app: ASGIApp, limit: int) -> None:
        self.app = app
        self.limit = limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or [])
        length = headers.get(b"content-length")
        if length is not None and length.isdigit() and int(length) > self.limit:
            await send_json(send, 413, f"request body larger than {self.limit} bytes")
            return
        seen = 0
        started = refused = False

        async def limited() -> dict[str, Any]:
            nonlocal seen, refused
            if refused:
                return {"type": "http.disconnect"}
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.limit:
                    refused = True
                    if not started:
                        await send_json(send, 413, f"request body larger than {self.limit} bytes")
                    return {"type": "http.disconnect"}
            return message

        async def guarded(message: dict[str, Any]) -> None:
            nonlocal started
            if refused:
                return
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, limited, guarded)
        except Exception:
            if not refused:
                raise
            log.debug("%s %s: body over %d bytes, answered 413", scope.get("method"), scope.get("path"), self.limit, exc_info=True)


def create_app(settings: ServiceSettings, clock: Callable[[], float] | None = None) -> FastAPI:
    """The application; nothing starts until its lifespan does (uvicorn, or a test client)."""
    authenticator = Authenticator(settings.auth_config())  # fails fast on a bad JWKS file

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        registry = open_registry(settings.registry)
        registry.clean_stale_tmp()  # what a killed save left behind (logged)
        active = ActiveVersions(registry.root / "active.json")  # unusable: logged, last good copy, never a failed start
        engine = ForecastEngine(registry, active)
        # marks jobs a dead process left running failed; in a Redis deployment job records live in Redis (service.scale.jobs)
        job_store = open_job_store(settings.jobs_db or registry.root / JOBS_DB_NAME) if settings.redis_url is None else None
        scale_cfg = settings.scale_config() if settings.redis_url is not None else None  # checked with the settings
        services = Services(
            settings=settings,
            engine=engine,
            batcher=MicroBatcher(engine, settings.batch_wait_s, max_pending=settings.max_concurrent_forecasts),
            plans=SharedPlans() if scale_cfg is not None else PlanStore(),
            metrics=Metrics(),
            jobs=JobManager(engine, job_store, preset=settings.finetune_preset),
            heavy=HeavyWork(settings.heavy_max_concurrent, settings.heavy_timeout_s),
        )
        if scale_cfg is not None:
            services.intents = SharedIntents()
        app.state.services = services
        services.stream = StreamHub(settings.stream_max_clients, clock=clock or time.monotonic, on_clients=services.metrics.stream_clients.set)
        if not settings.auth:
            log.warning(AUTH_OFF_NOTICE)
        tasks: list[asyncio.Task[None]] = []
        if settings.mavlink:
            # replicas share one clock: wall-clock seconds (a plan's times mean the same on every replica)
            bridge_clock = clock if clock is not None else time.time if scale_cfg is not None else None
            kwargs = {"clock": bridge_clock} if bridge_clock is not None else {}
            services.bridge = Bridge(settings.bridge_settings(), **kwargs)
            await asyncio.to_thread(services.bridge.start)
            live_kwargs = {"clock": services.bridge.clock} if scale_cfg is not None else {}
            services.live = LiveCycle(
                services.bridge,
                engine,
                services.plans,
                settings.live_horizon_s,
                settings.live_step_s,
                limits=settings.live_limits(),
                minima=settings.minima(),
                max_conflicts=settings.max_conflicts,
                conformance=ConformanceMonitor(services.intents, settings.conformance_policy()),
                **live_kwargs,
            )
            if scale_cfg is not None:
                tasks += await _join_deployment(services, scale_cfg)
            tasks.append(asyncio.create_task(_live_loop(services), name="live-cycle"))
        else:  # no live cycle: the stream ticks on its own, with empty lists
            tasks.append(asyncio.create_task(services.stream.run_idle(settings.live_period_s, settings.reference), name="stream-idle"))
        # load the default type's model now, so that the first request does not pay for it
        with contextlib.suppress(TrajcastError):
            await asyncio.to_thread(engine.model, engine.resolve_spec(settings.default_vehicle_type))
        # What start-up allocated (torch, numba, pydantic, the model: ~260,000 objects) lives as long
        # as the process; frozen out of the collector's reach, a full collection no longer walks it
        # (measured: 88 ms a full collection before, 0 after; such stalls were the forecasts' p99)
        gc.freeze()
        services.ready = True
        try:
            yield
        finally:
            services.ready = False
            services.stream.close()
            await _stop_tasks(tasks)
            if services.scale is not None:
                await services.scale.stop()
            services.jobs.shutdown()
            services.heavy.shutdown()
            if services.bridge is not None:
                await asyncio.to_thread(services.bridge.stop)

    app = FastAPI(
        title="trajcast",
        version=__version__,
        description="Trajectory forecasts and conflict detection for small quadrotors (UTM).",
        lifespan=lifespan,
    )
    app.state.authenticator = authenticator
    app.state.settings = settings

    add_error_handlers(app)  # domain errors by kind (service.errors_http), HTTPException, request validation
    routers = (health, frame, forecasts, vehicles, intents, conformance, components, conflicts, models, jobs, rid, deployment, stream, web)
    for r in (m.router for m in routers):
        app.include_router(r)

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            app.openapi_schema = schema_with_settings(FastAPI.openapi(app), settings.max_horizon_s, settings.max_vehicles_per_request)
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
    # outermost last: the Host, then the body size, then Origin, content type and JSON shape
    origins = OriginPolicy(settings.allowed_origins)
    app.state.origin_policy = origins
    guard = {"spec": app.openapi, "max_json_keys": settings.max_json_keys, "max_json_depth": settings.max_json_depth}
    app.add_middleware(BodyGuard, origins=origins, **guard)
    app.add_middleware(BodySizeLimit, limit=settings.max_request_bytes)
    app.add_middleware(TrustedHosts, policy=HostPolicy(service_hosts(settings.host, settings.allowed_hosts)))
    return app


TASK_STOP_S = 5.0  # a cancelled task's time to end at shutdown, twice at most


async def _stop_tasks(tasks: list[asyncio.Task[None]]) -> None:
    """Cancel the lifespan's tasks and wait for them, each failure logged; a task still running after
    TASK_STOP_S (a client library that turned the cancellation into one of its own errors, which a
    loop then retried) is cancelled again, and after that left behind, logged: shutdown goes on."""
    if not tasks:
        return
    for t in tasks:
        t.cancel()
    done, pending = await asyncio.wait(tasks, timeout=TASK_STOP_S)
    if pending:
        for t in pending:
            t.cancel()
        more, pending = await asyncio.wait(pending, timeout=TASK_STOP_S)
        done |= more
    for t in pending:
        log.warning("task %s did not stop within %g s of being cancelled twice; left behind", t.get_name(), 2 * TASK_STOP_S)
    for t in done:
        if not t.cancelled() and t.exception() is not None:
            log.error("task %s failed", t.get_name(), exc_info=t.exception())


async def _join_deployment(services: Services, cfg: ScaleConfig) -> list[asyncio.Task[None]]:
    """This replica's part in a Redis deployment (service.scale.node); Redis out of reach at start-up is
    logged, not fatal: the replica works alone until it answers."""
    assert services.bridge is not None
    client = make_client(cfg)
    try:
        await check_reachable(client, cfg)
        log.info("replica %s of the deployment at %s (key prefix %s)", cfg.replica_id, cfg.redacted_url, cfg.key_prefix)
    except RedisUnavailableError as err:
        log.warning("%s; this replica works alone until it can", err)
    plans, intents = services.plans, services.intents
    assert isinstance(plans, SharedPlans) and isinstance(intents, SharedIntents)
    services.scale = node = ScaleNode(cfg, client, services.bridge, plans, intents, services.settings.live_period_s)
    tasks = node.start()
    return tasks + await start_shared_models(services, client, node.keys, cfg)  # models and fine-tune jobs


async def _live_loop(services: Services) -> None:
    """Every live_period_s: one live cycle in a worker thread, its result published (to the routes,
    then to the stream) and counted in the metrics; a cycle that fails is logged and the loop goes on.
    Cancelled on shutdown (the lifespan's ``finally``)."""
    live = services.live
    assert live is not None
    period = services.settings.live_period_s
    loop = asyncio.get_running_loop()
    while True:
        started = loop.time()
        try:
            result = await services.scale.cycle(live) if services.scale is not None else await asyncio.to_thread(live.run_once)
            services.last_cycle = result
            _count_cycle(services.metrics, result, loop.time() - started)
            if services.stream is not None:
                await services.stream.publish_cycle(result, services.plans, live.bridge.frame)
        except asyncio.CancelledError:
            raise
        except Exception:  # a cycle that fails must not end the loop; the traceback is for the log
            log.exception("live cycle failed")
        await asyncio.sleep(max(0.0, period - (loop.time() - started)))


def _count_cycle(metrics: Metrics, result: CycleResult, cycle_s: float) -> None:
    """A live cycle in the metrics: how long it took (forecasts, conflicts and, in a deployment, its Redis
    part), its tracked pairs by alert level."""
    snap = result.snapshot
    metrics.live_cycle.observe(cycle_s)
    for level in ("none", "advisory", "caution", "warning"):
        n = sum(1 for p, lv in result.levels.items() if lv.name.lower() == level and p)
        metrics.conflicts.labels(level).set(n)
    for state in ConformanceState:
        metrics.conformance.labels(state.value).set(sum(1 for c in result.conformance.values() if c.state is state))
    log.debug("live cycle: %d forecasts, %d conflicts in %.3f s", len(snap.forecasts), len(result.conflicts.conflicts), snap.duration_s)
