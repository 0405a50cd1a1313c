"""``POST /v1/routes``: snap the endpoints, pick the driver's model, score K candidates, answer.

The request path does no I/O it could avoid: the snapshot and the models are in memory. The only
store calls are the driver's profile (skipped, with generic model, when the store does not answer
within ``2 × redis_timeout_s``) and, with a ``vehicle_id``, registering the trip (reported as not
registered when the store is down; the route is still returned).
"""

from __future__ import annotations

import time
from typing import Any

from fastapi import APIRouter, Request

from models.errors import EdgerouteError
from service.deps import (
    LiveStateDep,
    MetricsDep,
    NetworkDep,
    PlannerDep,
    ProfilesDep,
    SettingsDep,
    TripsDep,
    VehicleAuth,
    VehiclesDep,
    WatcherDep,
)
from service.errors import ProblemError
from service.ownership import check_driver, driver_of_registered, use_vehicle
from service.schemas import RouteCreate, RoutePublic
from service.trips import effective_preference, load_profile, register_trip, resolve_location, route_public, what_if_preference

router = APIRouter(prefix="/v1", tags=["routes"])


# ---- the endpoint -------------------------------------------------------------------------------


@router.post("/routes", response_model=RoutePublic, summary="Plan a route")
async def create_route(
    body: RouteCreate,
    request: Request,
    principal: VehicleAuth,
    settings: SettingsDep,
    network: NetworkDep,
    planner: PlannerDep,
    profiles: ProfilesDep,
    trips: TripsDep,
    live: LiveStateDep,
    watcher: WatcherDep,
    metrics: MetricsDep,
    vehicles: VehiclesDep,
) -> dict[str, Any]:
    """Plan a route from ``source`` to ``destination`` for a driver (optional) on the live state.

    A vehicle key bound to a driver plans for that driver (``driver_id`` defaults to it and may not
    name anyone else); an unbound one plans for no driver. A ``vehicle_id`` is registered to the
    key that names it first (``service.ownership``); another key naming it gets 403.
    """
    started = time.perf_counter()
    if await request.is_disconnected():
        # Its client gave up while it waited (an overloaded node): planning it would only take the
        # CPU from requests whose clients still wait. Nobody reads this answer.
        raise ProblemError(499, "the client closed the connection before its route was planned", slug="client-gone")
    what_if = what_if_preference(principal.is_operator, body)
    driver_id = check_driver(principal, body.driver_id)
    source, source_info = resolve_location(network, body.source, settings.max_snap_distance_m)
    destination, destination_info = resolve_location(network, body.destination, settings.max_snap_distance_m)
    degraded: list[str] = []
    timeout = 2 * settings.redis_timeout_s
    # The trip is registered only when the vehicle id is this key's; None: no vehicle, or its owner
    # could not be checked (the route is still answered, and nothing is stored or pushed).
    trip_of: str | None = None
    if body.vehicle_id is not None:
        try:
            owner = await use_vehicle(principal, trips, body.vehicle_id, settings, register=True, driver_id=driver_id, runtime=vehicles)
        except (EdgerouteError, OSError) as exc:
            degraded.append(f"trip not registered: the trip store did not answer ({type(exc).__name__})")
        else:
            driver_id = driver_of_registered(owner, body.vehicle_id, driver_id)
            trip_of = body.vehicle_id
    profile = await load_profile(profiles, driver_id, degraded, timeout)
    preference = what_if or effective_preference(profile)
    view = live.view()
    if not view.live:
        degraded.append("no live state yet: free-flow travel times")
    # Inline on the event loop: a few milliseconds of CPU, less than a hop to a thread would cost.
    plan = planner.plan(
        source, destination, vehicles.planning_snapshot(view.snapshot, vehicle_id=trip_of), watcher.current,
        driver=preference, k=body.k, threshold=settings.similarity_threshold, stale=view.stale,
    )  # fmt: skip
    answer = route_public(plan, source_info, destination_info, view, degraded)
    if trip_of is not None:
        answer["trip"] = await register_trip(trips, vehicles, network, timeout, trip_of, driver_id, destination, plan, "initial", view, answer)
    elif body.vehicle_id is not None:
        answer["trip"] = {"vehicle_id": body.vehicle_id, "plan_id": 0, "registered": False}
    metrics.model_selected(f"{plan.model['id']}@{plan.model['version']}")
    metrics.route_answered(time.perf_counter() - started)
    return answer
