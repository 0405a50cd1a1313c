"""Operations: the network description, the live state's stream, liveness, readiness and Prometheus
metrics (no key needed: none of it names a vehicle or a driver)."""

from __future__ import annotations

import asyncio
from typing import Annotated, Any

from fastapi import APIRouter, Query
from fastapi.responses import JSONResponse, PlainTextResponse, Response, StreamingResponse

from service.deps import MetricsDep, Resources, ResourcesDep
from service.errors import ProblemError, problem_response
from service.mapview import state_events, with_edges
from service.metrics import CONTENT_TYPE
from service.schemas import NetworkPublic

router = APIRouter(tags=["ops"])

MAX_STATE_STREAMS = 16
"""Open ``/v1/state/events`` streams per worker: the stream needs no key and the admission limit
does not count it (it never ends), so the cap keeps strangers from tying up a worker with it."""
_state_streams = 0


@router.get("/v1/network", response_model=NetworkPublic, summary="Describe the road network this node serves")
async def network_info(
    # The whole bundle: besides the network and the settings it reports the worker's mode, which
    # only the bundle holds.
    resources: ResourcesDep,
    junctions: Annotated[bool, Query(description="also list every junction id with its position")] = False,
    edges: Annotated[bool, Query(description="also list every edge with its lanes, speed limit and shape")] = False,
) -> dict[str, Any] | Response:
    network = resources.network
    x0, y0, x1, y1 = network.bounds()
    lonlat = None
    if network.is_georeferenced:
        lon0, lat0 = network.xy_to_lonlat(x0, y0)
        lon1, lat1 = network.xy_to_lonlat(x1, y1)
        lonlat = [round(float(v), 7) for v in (lon0, lat0, lon1, lat1)]
    body: dict[str, Any] = {
        "fingerprint": network.fingerprint,
        "mode": resources.mode,
        "period": resources.settings.period,
        "georeferenced": network.is_georeferenced,
        "bounds_xy": [x0, y0, x1, y1],
        "bounds_lonlat": lonlat,
        "summary": network.summary(),
    }
    if junctions:
        xy = network.junction_xy
        listing = [{"id": jid, "x": float(x), "y": float(y)} for jid, (x, y) in zip(network.junction_ids, xy)]
        if network.is_georeferenced:
            lon, lat = network.xy_to_lonlat(xy[:, 0], xy[:, 1])
            for entry, a, b in zip(listing, lon.tolist(), lat.tolist()):
                entry["lon"], entry["lat"] = round(a, 7), round(b, 7)
        body["junctions"] = listing
    if edges:
        # Prebuilt JSON (service.mapview): the listing is the same on every call.
        return Response(with_edges(body, network), media_type="application/json")
    return body


@router.get(
    "/v1/state/events",
    summary="Server-Sent Events: the live state the node plans on, a frame a second",
    response_class=StreamingResponse,
    responses={200: {"content": {"text/event-stream": {}}}},
)
async def state_stream(
    # The whole bundle: a frame reports the live state and, when it is stale, the bridge's status.
    resources: ResourcesDep,
) -> StreamingResponse:
    """Each ``event: state`` carries the state's age and stale flag and, when the snapshot is new,
    per-edge occupancy, speed over the limit and signal phase in ``/v1/network?edges=true`` order."""

    def bridge_status() -> str | None:
        return resources.bridge.status if resources.bridge is not None else None

    global _state_streams
    if _state_streams >= MAX_STATE_STREAMS:
        raise ProblemError(
            503, f"this worker already serves {MAX_STATE_STREAMS} live-state streams; close one or retry later",
            slug="overloaded", headers={"Retry-After": "5"},
        )  # fmt: skip

    async def counted() -> Any:
        global _state_streams
        _state_streams += 1  # here, not in the handler: a stream that never starts never ends either
        try:
            async for frame in state_events(resources.live, resources.settings.state_event_interval_s, bridge_status):
                yield frame
        finally:
            _state_streams -= 1

    stream = counted()
    return StreamingResponse(stream, media_type="text/event-stream", headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})


@router.get("/healthz", summary="Liveness: the process answers")
async def healthz() -> dict[str, str]:
    return {"status": "ok"}


def readiness(resources: Resources) -> tuple[bool, list[str], dict[str, Any]]:
    """Whether this worker should get traffic, why not, and what it checked."""
    reasons: list[str] = []
    models = resources.watcher.current
    if models.generic is None:
        reasons.append("no generic model is active (POST /v1/models, then activate it)")
    view = resources.live.view()
    if not view.live:
        reasons.append("no live state has arrived (is the bridge running?)")
    elif view.stale:
        why = resources.live.unreachable or f"the newest snapshot is {view.age_s:.1f} s old (limit {resources.live.stale_after_s:g} s)"
        reasons.append(f"live state is stale: {why}")
    bridge_status = resources.bridge.status if resources.bridge is not None else None
    if bridge_status is not None and (not view.live or view.stale):
        reasons.append(bridge_status)
    checks = {
        "models": [m.ref for m in models.models],
        "state": {"seq": int(view.snapshot.seq), "age_s": round(view.age_s, 3), "stale": view.stale, "live": view.live},
        "stores": resources.stores.backend,
        "planner": {
            "route_choice": resources.planner.choice,
            "k": resources.planner.k,
            "load_charge_s": resources.planner.generator.settings.load_charge_s,
            "load_charge_usage": resources.settings.load_charge_usage,
        },
    }
    return not reasons, reasons, checks


@router.get("/readyz", summary="Readiness: a model is active and the live state is fresh", responses={503: {"description": "not ready"}})
async def readyz(
    # The whole bundle: readiness judges the worker as a whole (the models serving, the live state,
    # the stores' backend, which only the bundle holds).
    resources: ResourcesDep,
) -> Response:
    ready, reasons, checks = readiness(resources)
    if ready:
        return JSONResponse({"ready": True, **checks})
    return problem_response(503, "; ".join(reasons), slug="not-ready", instance="/readyz", ready=False, reasons=reasons, **checks)


@router.get("/metrics", response_class=PlainTextResponse, summary="Prometheus metrics of this node's workers")
async def metrics(metrics: MetricsDep) -> PlainTextResponse:
    # In multiprocess mode the body is read from every worker's files: off the event loop.
    body = await asyncio.to_thread(metrics.render) if metrics.multiproc_dir else metrics.render()
    return PlainTextResponse(body, media_type=CONTENT_TYPE)
