"""Vehicle routes: telemetry (HTTP and WebSocket), the trip, plans pushed over SSE and WebSocket,
and an operator's release of a vehicle id. What they run is ``service.vehicles.VehicleRuntime``;
who may call them, ``service.ownership``.

Slow consumers: each connection reads a bounded subscription; one that falls behind is dropped by
the hub, and a WebSocket send that takes longer than ``push_send_timeout_s`` closes the socket.
Closing either direction ends both tasks and frees the subscription.
"""

from __future__ import annotations

import asyncio
import json
import logging
import re
from typing import Annotated, Any

from fastapi import APIRouter, Path as PathParam, Request, Response, WebSocket, WebSocketDisconnect
from fastapi.responses import StreamingResponse
from pydantic import ValidationError

from models.errors import EdgerouteError
from service.cancellation import raise_if_cancelling
from service.deps import OperatorAuth, PushDep, SettingsDep, TripsDep, VehicleAuth, VehiclesDep, authenticate, resources_of
from service.errors import ProblemError, problem_body, status_of
from service.ownership import hold_vehicle, use_vehicle
from service.schemas import ID_PATTERN, TelemetryCreate, TelemetryPublic, TripPublic
from service.errors import SubscriptionDroppedError
from service.stores.base import bounded
from service.vehicles import VehicleRuntime, read_trip

log = logging.getLogger("edgeroute.service.vehicles")

router = APIRouter(prefix="/v1", tags=["vehicles"])

VehicleIdPath = Annotated[str, PathParam(pattern=ID_PATTERN, description="vehicle id")]

# ---- HTTP -----------------------------------------------------------------------------------


@router.post("/vehicles/{vehicle_id}/telemetry", response_model=TelemetryPublic, summary="Report one telemetry sample")
async def post_telemetry(
    vehicle_id: VehicleIdPath, body: TelemetryCreate, principal: VehicleAuth, vehicles: VehiclesDep, trips: TripsDep, settings: SettingsDep
) -> dict[str, Any]:
    """Runs the re-plan triggers; a re-plan is returned here and pushed to the vehicle's streams."""
    await use_vehicle(principal, trips, vehicle_id, settings, register=False)
    return await vehicles.telemetry(vehicle_id, body)


@router.get("/vehicles/{vehicle_id}/trip", response_model=TripPublic, summary="The vehicle's current trip (its latest plan)")
async def get_trip(vehicle_id: VehicleIdPath, principal: VehicleAuth, trips: TripsDep, settings: SettingsDep) -> dict[str, Any]:
    """The stored trip: destination, route edges and their planned times, plan id and reason.

    A vehicle that reconnects reads this to learn the plan it may have missed.
    """
    await use_vehicle(principal, trips, vehicle_id, settings, register=False)
    return (await read_trip(trips, vehicle_id, 2 * settings.redis_timeout_s)).to_dict()


@router.delete(
    "/vehicles/{vehicle_id}", status_code=204, summary="Release a vehicle id: forget its owner and trip (operators)",
    responses={404: {"description": "the id is not registered"}},
)
async def release_vehicle(vehicle_id: VehicleIdPath, principal: OperatorAuth, trips: TripsDep, settings: SettingsDep, runtime: VehiclesDep) -> Response:
    """The id is free again: the next key to use it registers it. Its open streams close at their next check."""
    if not await bounded(trips.release(vehicle_id), 2 * settings.redis_timeout_s):
        raise ProblemError(404, f"vehicle {vehicle_id!r} is not registered to any key", slug="not-found")
    runtime.forget(vehicle_id)
    return Response(status_code=204)


def _sse(message: dict[str, Any]) -> str:
    data = json.dumps(message, separators=(",", ":"), allow_nan=False)
    return f"id: {message.get('plan_id', '')}\nevent: {message.get('type', 'message')}\ndata: {data}\n\n"


@router.get(
    "/vehicles/{vehicle_id}/events",
    summary="Server-Sent Events: plans pushed to the vehicle",
    response_class=StreamingResponse,
    responses={200: {"content": {"text/event-stream": {}}}},
)
async def vehicle_events(
    vehicle_id: VehicleIdPath,
    request: Request,
    principal: VehicleAuth,
    settings: SettingsDep,
    push: PushDep,
    runtime: VehiclesDep,
    trips: TripsDep,
) -> StreamingResponse:
    """Each plan is one ``event: plan`` whose ``data`` is a PlanPublic; comments keep the stream alive.

    Opening the stream registers an unregistered vehicle id to the key (``service.ownership``).
    """
    await use_vehicle(principal, trips, vehicle_id, settings, register=True, runtime=runtime)
    keepalive = settings.sse_keepalive_s

    async def stream() -> Any:
        # Subscribed here, not in the handler: only a generator that has started runs its
        # finally, and a response that is never sent (a client gone before the first byte) never
        # starts it, so a subscription taken outside would be left open for good.
        subscription = None
        try:
            subscription = push.subscribe(vehicle_id)
            runtime.stream_opened(vehicle_id)
            iterator = subscription.__aiter__()
            # Sent once subscribed: a client that has read it misses no plan published later.
            yield "retry: 2000\n: connected\n\n"
            while True:
                raise_if_cancelling()
                try:
                    message = await asyncio.wait_for(iterator.__anext__(), keepalive)
                except asyncio.TimeoutError:
                    # Each keepalive renews the id for this key and checks it is still the owner.
                    try:
                        await use_vehicle(principal, trips, vehicle_id, settings, register=False)
                    except ProblemError:
                        break
                    except EdgerouteError:
                        pass  # the store did not answer: keep the stream, check at the next keepalive
                    yield ": keepalive\n\n"
                    continue
                except (StopAsyncIteration, SubscriptionDroppedError):
                    break
                try:  # each plan goes only to a stream whose key still holds the id
                    await use_vehicle(principal, trips, vehicle_id, settings, register=False, renew=False)
                except ProblemError:
                    break
                except EdgerouteError:
                    pass  # the store did not answer: the stream was this key's a moment ago
                yield _sse(message)
        finally:
            if subscription is not None:
                # The registration first (no await): a cancellation during the close leaves no count behind.
                runtime.stream_closed(vehicle_id)
                await subscription.close()

    return StreamingResponse(stream(), media_type="text/event-stream", headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})


# ---- WebSocket ------------------------------------------------------------------------------


_VEHICLE_ID_RE = re.compile(ID_PATTERN)


@router.websocket("/vehicles/{vehicle_id}/stream")
async def vehicle_stream(websocket: WebSocket, vehicle_id: str) -> None:
    """Telemetry up (one TelemetryCreate JSON per message), plans down.

    Every message up is answered with ``{"type": "telemetry", ...}`` (TelemetryPublic without
    the plan) or ``{"type": "error", "problem": {...}}``; plans arrive as ``{"type": "plan", ...}``.
    """
    # The whole bundle, read here rather than through dependencies: a missing bundle or a bad key
    # must close the socket with 1008 before it is accepted, not raise, and the connection then
    # uses the settings, the push hub and the vehicle runtime for as long as it is open.
    if not _VEHICLE_ID_RE.fullmatch(vehicle_id):
        await websocket.close(code=1008, reason="bad vehicle id")
        return
    try:
        resources = resources_of(websocket)
        principal = authenticate(websocket, resources.keys)
        await use_vehicle(principal, resources.stores.trips, vehicle_id, resources.settings, register=True, runtime=resources.vehicles)
    except ProblemError as exc:
        await websocket.close(code=1008, reason=str(exc.detail)[:120])
        return
    except EdgerouteError as exc:  # the store did not answer: the owner cannot be checked
        await websocket.close(code=1013, reason=str(exc)[:120])
        return
    await websocket.accept()
    settings = resources.settings
    runtime: VehicleRuntime = resources.vehicles
    send_lock = asyncio.Lock()

    async def send(message: dict[str, Any]) -> None:
        async with send_lock:
            await asyncio.wait_for(websocket.send_text(json.dumps(message, separators=(",", ":"), allow_nan=False)), settings.push_send_timeout_s)

    async def push_down(subscription: Any) -> None:
        try:
            async for message in subscription:
                await send(message)
        except SubscriptionDroppedError:
            await websocket.close(code=1013, reason="too slow: reconnect to receive new plans")

    async def telemetry_up() -> None:
        while True:
            raise_if_cancelling()
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                return
            text = message.get("text")
            if text is None:
                await send({"type": "error", "problem": problem_body(422, "send each telemetry sample as a text frame of JSON, not a binary frame", slug="validation")})
                continue
            if len(text.encode()) > settings.max_body_bytes:
                await send({"type": "error", "problem": problem_body(413, f"message over {settings.max_body_bytes} bytes", slug="too-large")})
                await websocket.close(code=1009)
                return
            try:
                body = TelemetryCreate.model_validate(json.loads(text))
                result = await runtime.telemetry(vehicle_id, body)
            except (json.JSONDecodeError, ValidationError) as exc:
                detail = str(exc).splitlines()[0] if isinstance(exc, json.JSONDecodeError) else "; ".join(
                    f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors()[:3]
                )
                await send({"type": "error", "problem": problem_body(422, detail, slug="validation")})
                continue
            except ProblemError as exc:
                await send({"type": "error", "problem": problem_body(exc.status_code, str(exc.detail), slug=exc.slug)})
                continue
            except EdgerouteError as exc:
                # A store that failed or did not answer in time (StoreUnavailableError, 503) loses
                # this sample, not the link.
                status, slug = status_of(exc)
                await send({"type": "error", "problem": problem_body(status, str(exc), slug=slug)})
                continue
            ack = {k: v for k, v in result.items() if k != "plan"}
            if result.get("plan") is not None:
                ack["plan_id"] = result["plan"]["plan_id"]
            await send({"type": "telemetry", **ack})

    async def keep_owning() -> None:
        try:
            await hold_vehicle(principal, resources.stores.trips, vehicle_id, settings)
        except ProblemError as exc:  # the id is no longer this key's: no more plans for it here
            async with send_lock:
                await websocket.close(code=1008, reason=str(exc.detail)[:120])

    subscription = resources.stores.push.subscribe(vehicle_id)
    runtime.stream_opened(vehicle_id)
    tasks = [asyncio.create_task(push_down(subscription)), asyncio.create_task(telemetry_up()), asyncio.create_task(keep_owning())]
    try:
        done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        for task in done:
            exc = task.exception()
            if exc is not None and not isinstance(exc, (WebSocketDisconnect, asyncio.TimeoutError, RuntimeError)):
                log.error("vehicle stream %s failed", vehicle_id, exc_info=exc)
    finally:
        for task in tasks:
            task.cancel()
        # Free the subscription first (no await inside for the local fan-out), so that even a
        # cancellation of this handler during the rest of the clean-up leaves nothing behind.
        runtime.stream_closed(vehicle_id)
        await subscription.close()
        # wait, not gather: gather replaces a cancellation of this task with its own, which
        # anyio (Starlette's task groups) would then not recognise as the one it sent.
        await asyncio.wait(tasks)
        try:
            await websocket.close()
        except (RuntimeError, WebSocketDisconnect):
            pass  # already closed by the client (Starlette says so with either) or above
