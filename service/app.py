"""The FastAPI application: ``create_app(settings)`` builds it; the lifespan opens its resources.

Nothing is opened at import or in ``create_app``: the lifespan loads the network, opens the stores
(memory, or Redis with ``REDIS_URL``), starts the live-state feed (the in-process SUMO bridge in
embedded mode, a Redis subscriber on an edge node), seeds an empty registry from the shipped
bundles, and starts the background tasks (registry watcher, per-snapshot ETA checks). All of it is
kept on ``app.state.resources`` (``service.deps.Resources``) and closed at shutdown, the bridge
included (libsumo allows one simulation per process, so it must stop cleanly).

``uvicorn --factory service.app:create_app`` (what ``edgeroute serve --workers N`` runs) calls
``create_app()`` in each worker, which reads ``Settings`` from the environment.
"""

from __future__ import annotations

import asyncio
import functools
import logging
import re
import threading
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from functools import lru_cache
from pathlib import Path
from typing import Any

from fastapi import FastAPI
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from models.errors import EdgerouteError
from models.network import RoadNetwork
from service.bridge_process import SupervisedBridge
from service.deps import KeyRing, Resources
from service.errors import BodyTooLargeError, BundleConflictError, install_error_handlers, problem_response
from service.jobs import JobRunner
from service.live_state import BusFollower, LiveState
from service.mapview import edge_listing
from service.metrics import Metrics
from service.planner import Planner, prefers_incremental
from service.registry_watcher import RegistryWatcher
from service.routers import drivers, models as models_router, ops, routes, ui, vehicles
from service.settings import Settings, load_settings
from service.traffic_history import TrafficHistory
from service.vehicles import VehicleRuntime
from service.stores.base import BundleRecord

log = logging.getLogger("edgeroute.service")

API_VERSION = "1.1.0"

_UPLOAD_PATHS = re.compile(r"^/v1/(models|drivers/[^/]+/trajectories)/?$")


# ---- body limits --------------------------------------------------------------------------------


class BodyLimitMiddleware:
    """413 for bodies over the limit, by Content-Length up front or by counting the bytes as they stream.

    Uploads (``POST /v1/models``, ``POST /v1/drivers/{id}/trajectories``) get ``max_upload_bytes``,
    everything else ``max_body_bytes``. Counting matters for chunked bodies, which have no length,
    and for clients that lie about it. Also counts responses per status for /metrics.
    """

    def __init__(self, app: ASGIApp, *, max_body_bytes: int, max_upload_bytes: int) -> None:
        self.app = app
        self.max_body_bytes = max_body_bytes
        self.max_upload_bytes = max_upload_bytes

    def limit_for(self, scope: Scope) -> int:
        if scope.get("method") == "POST" and _UPLOAD_PATHS.match(scope.get("path", "")):
            return self.max_upload_bytes
        return self.max_body_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = self.limit_for(scope)
        resources = getattr(scope["app"].state, "resources", None) if "app" in scope else None
        started = False

        async def counting_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
                if resources is not None:
                    resources.metrics.responded(message["status"])
            await send(message)

        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    await problem_response(400, "Content-Length is not a number", slug="bad-request")(scope, receive, counting_send)
                    return
                if declared > limit:
                    await BodyLimitMiddleware._too_large(limit, scope, receive, counting_send)
                    return
        received = 0

        async def limited_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    raise BodyTooLargeError(limit)
            return message

        try:
            await self.app(scope, limited_receive, counting_send)
        except BodyTooLargeError:
            if started:
                raise
            await BodyLimitMiddleware._too_large(limit, scope, receive, counting_send)
        except Exception:
            # Starlette's outermost ServerErrorMiddleware answers this one with the 500
            # (service.errors' handler for Exception), outside this middleware, so that response
            # never passes counting_send; it sends nothing once a response has started.
            if not started and resources is not None:
                resources.metrics.responded(500)
            raise

    @staticmethod
    async def _too_large(limit: int, scope: Scope, receive: Receive, send: Send) -> None:
        response = problem_response(
            413, f"the request body is over this endpoint's limit of {limit} bytes", slug="too-large", instance=scope.get("path"), limit_bytes=limit
        )
        await response(scope, receive, send)


class AdmissionMiddleware:
    """At most ``limit`` HTTP requests of this worker in progress; the next get 503 + Retry-After at once.

    Under overload a queue only grows: requests wait until their clients have given up, and the
    worker spends its CPU on answers nobody reads. Shedding the excess at the door keeps the
    admitted ones fast. Probes (/healthz, /readyz, /metrics) and event streams, which stay open
    for as long as their client listens, are not counted.
    """

    def __init__(self, app: ASGIApp, *, limit: int) -> None:
        self.app = app
        self.limit = limit
        self.in_flight = 0

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        path = scope.get("path", "")
        if scope["type"] != "http" or path in _UNCOUNTED_PATHS or path.endswith("/events"):
            await self.app(scope, receive, send)
            return
        if self.in_flight >= self.limit:
            response = problem_response(
                503, f"this node is at its limit of {self.limit} requests in progress; retry in a moment",
                slug="overloaded", instance=path, headers={"Retry-After": "1"},
            )  # fmt: skip
            await response(scope, receive, send)
            return
        self.in_flight += 1
        try:
            await self.app(scope, receive, send)
        finally:
            self.in_flight -= 1


_UNCOUNTED_PATHS = frozenset({"/healthz", "/readyz", "/metrics"})


# ---- resources --------------------------------------------------------------------------------


@lru_cache(maxsize=4)
def _network(net_file: str, mtime_ns: int) -> RoadNetwork:
    # Keyed by modification time: a rebuilt scenario is loaded again, an unchanged one is shared
    # by every app of the process (tests build many).
    return RoadNetwork.from_net_xml(net_file)


def _scenario_net_file(settings: Settings) -> Path:
    from simulator_bridge.scenario import Scenario

    root = settings.scenario_dir
    if not root.exists() and settings.embedded and settings.build_scenario:
        from simulator_bridge.synthetic_city import build_default_scenario

        log.warning("no scenario at %s: building the default scenario there (takes a minute, once)", root)
        build_default_scenario(root)
    return Scenario.load(root).net_file


async def _seed_bundles(resources: Resources) -> None:
    """Load the shipped bundles into an empty registry and activate them."""
    settings = resources.settings
    registry = resources.stores.registry
    if await registry.list():
        return
    files = sorted(Path(settings.bundles_dir).glob("*.bundle"))
    if not files:
        log.warning(
            "no bundles in %s: serving with no active model, so routes answer 503 and /readyz is false "
            "until an operator uploads one (POST /v1/models?activate=true)", settings.bundles_dir,
        )  # fmt: skip
        return
    for path in files:
        try:
            archive = await asyncio.to_thread(path.read_bytes)
            bundle, _ = await asyncio.to_thread(resources.watcher.vet, archive)
            m = bundle.manifest
            record = BundleRecord(bundle_id=m.id, version=m.version, manifest=_manifest_json(bundle), sha256=bundle.sha256, uploaded_at=path.stat().st_mtime)
            try:
                await registry.add(record, archive)
            except BundleConflictError:
                pass  # another worker seeded it first
            if m.id not in await registry.active():
                await resources.watcher.prospective(m.id, m.version)
                await registry.activate(m.id, m.version)
            log.info("shipped bundle %s from %s is active", m.ref, path)
        except (EdgerouteError, OSError) as exc:
            log.error("skipping shipped bundle %s: %s", path, exc)


def _manifest_json(bundle: Any) -> dict[str, Any]:
    import json

    return json.loads(bundle.manifest.model_dump_json())


def _redis_state_subscriber(settings: Settings) -> tuple[Any, Any]:
    """A subscribe() for the Redis state bus that reuses one client, and a close() for it."""
    holder: dict[str, Any] = {}
    lock = threading.Lock()

    def subscribe() -> Any:
        from simulator_bridge.redis_client import connect
        from simulator_bridge.state_bus import RedisStateBus

        with lock:
            if "bus" not in holder:
                client = connect(settings.redis_url or "", socket_timeout=max(1.0, settings.redis_timeout_s), connect_timeout=max(1.0, settings.redis_timeout_s))
                holder["bus"] = RedisStateBus(client, namespace=settings.state_namespace)
            bus = holder["bus"]
        return bus.subscribe()

    def close() -> None:
        bus = holder.pop("bus", None)
        if bus is not None:
            bus.client.close()

    return subscribe, close


async def open_resources(settings: Settings) -> Resources:
    """Everything a worker needs, opened in order; see the module docstring."""
    import torch

    from service.stores import open_stores

    torch.set_num_threads(settings.torch_threads)
    net_file = await asyncio.to_thread(_scenario_net_file, settings)
    network = await asyncio.to_thread(_network, str(net_file), net_file.stat().st_mtime_ns)
    stores = await open_stores(
        settings.redis_url, namespace=settings.state_namespace, timeout_s=settings.redis_timeout_s, push_queue_size=settings.push_queue_size,
        trip_ttl_s=settings.trip_ttl_s,
    )
    resources: Resources | None = None
    try:
        planner = await asyncio.to_thread(
            Planner, network, k=settings.k, incremental=prefers_incremental(network), choice=settings.route_choice,
            load_charge_s=settings.load_charge_s,
        )
        history = (TrafficHistory(interval_s=settings.traffic_history_interval_s, horizon_s=settings.traffic_history_hours * 3600.0)
                   if settings.traffic_history_hours * 3600.0 >= settings.traffic_history_interval_s else None)
        live = LiveState(network, stale_after_s=settings.stale_after_s, history=history)
        # The operator map's edge listing, built now so that no page load waits for it.
        await asyncio.to_thread(edge_listing, network)
        watcher = RegistryWatcher(stores.registry, network, planner, live.snapshot, poll_s=settings.registry_poll_s)
        metrics = Metrics(live.age, lambda: live.stale)
        holder: dict[str, Resources] = {}
        resources = Resources(
            settings=settings,
            network=network,
            planner=planner,
            stores=stores,
            live=live,
            watcher=watcher,
            metrics=metrics,
            keys=KeyRing(settings),
            jobs=JobRunner(lambda: holder["r"]),
            vehicles=VehicleRuntime(lambda: holder["r"]),
            mode="embedded" if settings.embedded else "edge",
        )
        holder["r"] = resources
        watcher.reseed = functools.partial(_seed_bundles, resources)
        if resources.keys.open_on_loopback:
            log.warning("no API keys configured: anonymous requests from this machine (loopback) act as an operator; set EDGEROUTE_VEHICLE_KEYS / EDGEROUTE_OPERATOR_KEYS to open the node to others")
        warning = await stores.durability_warning()
        if warning:
            log.warning(warning)
        _start_state_feed(resources)
        await _seed_bundles(resources)
        await watcher.refresh()
        resources.background.append(asyncio.create_task(watcher.run(), name="registry-watcher"))
        resources.background.append(asyncio.create_task(resources.vehicles.run_eta_checks(), name="eta-checks"))
        log.info(
            "edgeroute %s mode: %s (%d junctions, %d edges), models: %s", resources.mode, net_file, network.num_junctions, network.num_edges, watcher.describe()
        )
        return resources
    except BaseException:
        if resources is None:
            await stores.close()
        else:
            # The state feed's threads (the SUMO bridge, the followers) and the tasks started so
            # far would outlive a failed start; libsumo's one simulation per process would stay taken.
            await close_resources(resources)
        raise


def _start_state_feed(resources: Resources) -> None:
    settings = resources.settings
    if settings.embedded:
        if not settings.bridge:
            log.warning("embedded bridge disabled (EDGEROUTE_BRIDGE=false): routes use free-flow times, marked stale")
            return
        from simulator_bridge.state_bus import MemoryStateBus

        bus = MemoryStateBus()
        bridge = SupervisedBridge(settings.scenario_dir, settings.period, bus, speed=settings.bridge_speed).start()
        resources.bridge = bridge
        resources.background.append(bridge)  # at once, so that a failure from here on still stops it
        resources.background.append(BusFollower(resources.live, bus.subscribe, name="embedded-state").start())
        return
    subscribe, close = _redis_state_subscriber(settings)
    resources.background.append(_Closer(close))
    resources.background.append(BusFollower(resources.live, subscribe, name="redis-state").start())


class _Closer:
    """Adapts a plain close function to the ``stop()`` of background items."""

    def __init__(self, close: Any) -> None:
        self._close = close

    def stop(self) -> None:
        self._close()


#: Longest wait for each shutdown step; a step that hangs is logged and left behind, so a stuck
#: backend cannot keep the process from exiting.
SHUTDOWN_STEP_TIMEOUT_S = 10.0
#: Cancelled asyncio tasks normally end at once; one that does not is stuck in a backend call.
TASK_STOP_TIMEOUT_S = 3.0


async def close_resources(resources: Resources) -> None:
    """Stop background work in the reverse of its start order, then close the stores (each step bounded).

    Things are started after what they depend on, so reversing the order stops, e.g., a bus
    follower before the publisher or Redis client it reads.
    """
    tasks = [b for b in resources.background if isinstance(b, asyncio.Task)]
    for task in tasks:
        task.cancel()
    if tasks:
        _, pending = await asyncio.wait(tasks, timeout=TASK_STOP_TIMEOUT_S)
        if pending:
            # A cancellation can be lost inside a library call (service/cancellation.py); ask again.
            for task in pending:
                task.cancel()
            _, pending = await asyncio.wait(pending, timeout=TASK_STOP_TIMEOUT_S)
        for task in pending:
            log.error("background task %s did not stop within %.0f s of two cancellations; leaving it", task.get_name(), 2 * TASK_STOP_TIMEOUT_S)
    for item in reversed(resources.background):
        if not isinstance(item, asyncio.Task):
            try:
                await asyncio.wait_for(asyncio.to_thread(item.stop), SHUTDOWN_STEP_TIMEOUT_S)
            except Exception:
                log.exception("stopping %s failed", type(item).__name__)
    for name, closing in (("jobs", resources.jobs.close), ("stores", resources.stores.close)):
        try:
            await asyncio.wait_for(closing(), SHUTDOWN_STEP_TIMEOUT_S)
        except asyncio.TimeoutError:
            log.error("closing the %s did not finish within %.0f s", name, SHUTDOWN_STEP_TIMEOUT_S)
        except Exception:
            log.exception("closing the %s failed", name)


@asynccontextmanager
async def lifespan(app: FastAPI) -> AsyncIterator[None]:
    resources = await open_resources(app.state.settings)
    app.state.resources = resources
    try:
        yield
    finally:
        app.state.resources = None
        await close_resources(resources)


def create_app(settings: Settings | None = None) -> FastAPI:
    """The API v1 application (resources open in its lifespan; see the module docstring)."""
    if settings is None:
        settings = load_settings()
    app = FastAPI(
        title="edgeroute",
        version=API_VERSION,
        summary="Personalised, context-aware route planning on edge servers",
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.resources = None
    install_error_handlers(app)
    # Added first, so it runs inside the body limit, whose status counts then include its 503s.
    app.add_middleware(AdmissionMiddleware, limit=settings.max_in_flight)
    app.add_middleware(BodyLimitMiddleware, max_body_bytes=settings.max_body_bytes, max_upload_bytes=settings.max_upload_bytes)
    for module in (routes, drivers, vehicles, models_router, ops, ui):
        app.include_router(module.router)
    app.mount("/ui/static", ui.static_files(), name="ui-static")
    return app
