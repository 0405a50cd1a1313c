"""What the route and vehicle routers share: where a location snaps, the driver's model input,
the route answer, the trip record and its registration, and the plan message pushed to vehicles.

Routers stay thin and import this module, never each other (as the FastAPI full-stack template's
``crud.py``).
"""

from __future__ import annotations

import logging
import math
import time
from typing import TYPE_CHECKING, Any

from models.errors import EdgerouteError
from models.network import RoadNetwork
from models.errors import PreferenceError
from models.preferences import PreferenceVector
from models.profiling import DriverProfile
from service.errors import ProblemError
from service.live_state import StateView
from service.planner import RoutePlan
from service.schemas import XY, LonLat, RouteCreate
from service.stores.base import ProfileRecord, ProfileStore, TripRecord, TripStore, bounded

if TYPE_CHECKING:  # service.vehicles imports this module
    from service.vehicles import VehicleRuntime

log = logging.getLogger("edgeroute.service.trips")


def no_trip(vehicle_id: str) -> ProblemError:
    """The 404 of a vehicle with no trip (of the caller's)."""
    return ProblemError(404, f"vehicle {vehicle_id!r} has no trip; POST /v1/routes with its vehicle_id first", slug="no-trip")



def resolve_location(network: RoadNetwork, location: str | LonLat | XY, max_snap_m: float = math.inf) -> tuple[int, dict[str, Any]]:
    """Junction index of a location and where it snapped (``SnappedPublic`` fields); 422 when a
    point is more than ``max_snap_m`` from every junction (it is not on this node's network)."""
    if isinstance(location, str):
        index = network.junction(location)
        requested: str | dict[str, float] = location
        distance = 0.0
    elif isinstance(location, LonLat):
        if not network.is_georeferenced:
            raise ProblemError(422, "this network has no geo-reference; give points as {x, y} in metres or as junction ids", slug="not-georeferenced")
        index, distance = network.snap_lonlat(location.lon, location.lat)
        requested = {"lon": location.lon, "lat": location.lat}
    else:
        index, distance = network.snap_xy(location.x, location.y)
        requested = {"x": location.x, "y": location.y}
    if distance > max_snap_m:
        raise ProblemError(
            422,
            f"the point {requested} is {distance:,.0f} m from the nearest junction, more than {max_snap_m:g} m:"
            " it is not on this node's network (GET /v1/network gives its bounds)",
            slug="off-network",
        )
    x, y = (float(v) for v in network.junction_xy[index])
    lon = lat = None
    if network.is_georeferenced:
        lon_a, lat_a = network.xy_to_lonlat(x, y)
        lon, lat = round(float(lon_a), 7), round(float(lat_a), 7)
    return index, {
        "junction": network.junction_ids[index],
        "requested": requested,
        "distance_m": round(float(distance), 2),
        "x": x,
        "y": y,
        "lon": lon,
        "lat": lat,
    }


def junction_location(network: RoadNetwork, index: int) -> dict[str, Any]:
    """``SnappedPublic`` fields of a junction reached by index (re-plans start at an edge's end)."""
    return resolve_location(network, network.junction_ids[index])[1]


def effective_preference(profile: ProfileRecord | None) -> PreferenceVector | None:
    """The vector model selection uses: explicit, else a complete derived profile, else None."""
    if profile is None:
        return None
    try:
        if profile.explicit:
            return PreferenceVector.from_dict(profile.explicit)
        if profile.derived:
            return DriverProfile.from_dict(profile.derived).to_preference_vector()
    except (PreferenceError, TypeError, KeyError, ValueError) as exc:
        log.warning("ignoring an unusable stored profile of %s: %s", profile.driver_id, exc)
    return None


def what_if_preference(is_operator: bool, body: RouteCreate) -> PreferenceVector | None:
    """The vector of an operator's what-if route (``RouteCreate.preferences``), or None without one.

    Operator keys only: a vehicle key plans for its own driver, whose stored profile decides.
    """
    if body.preferences is None:
        return None
    if not is_operator:
        raise ProblemError(403, "only operator keys may plan with a what-if preference vector; leave 'preferences' out", slug="forbidden")
    if body.driver_id is not None or body.vehicle_id is not None:
        raise ProblemError(422, "give 'preferences' alone: a what-if route is planned for no stored driver and registers no vehicle", slug="bad-route-query")
    return PreferenceVector.from_dict(body.preferences.model_dump())


async def load_profile(profiles: ProfileStore, driver_id: str | None, degraded: list[str], timeout_s: float) -> ProfileRecord | None:
    """The driver's stored profile, or None (noted in ``degraded``) when the store is down."""
    if driver_id is None:
        return None
    try:
        return await bounded(profiles.get(driver_id), timeout_s)
    except (EdgerouteError, OSError) as exc:
        degraded.append(f"driver profile unavailable ({type(exc).__name__}); the generic model was used")
        return None


def route_public(
    plan: RoutePlan, source: dict[str, Any], destination: dict[str, Any], view: StateView, degraded: list[str]
) -> dict[str, Any]:
    """The ``RoutePublic`` body of a plan (the snapshot block reports this worker's view of it)."""
    return {
        "source": source,
        "destination": destination,
        "route": {
            "edges": plan.edges,
            "junctions": plan.junctions,
            "geometry": [list(p) for p in plan.geometry],
            "geometry_crs": plan.geometry_crs,
            "length_m": plan.length_m,
            "route_ideal_time_s": plan.route_ideal_time_s,
            "request_ideal_time_s": plan.request_ideal_time_s,
            "eta_s": plan.eta_s,
        },
        "reward": plan.reward,
        "model": {k: plan.model[k] for k in ("id", "version", "kind", "similarity")},
        "candidates": plan.candidates,
        "snapshot": {"seq": int(view.snapshot.seq), "sim_time": float(view.snapshot.sim_time), "age_s": round(view.age_s, 3), "stale": view.stale},
        "degraded": list(degraded),
    }


def make_trip(
    vehicle_id: str, driver_id: str | None, destination: int, plan: RoutePlan, plan_id: int, reason: str, network: RoadNetwork, seq: int
) -> TripRecord:
    """The trip record a TripStore keeps (``service.replan`` reads ``edges`` and ``edge_times``)."""
    return TripRecord(
        vehicle_id=vehicle_id,
        plan_id=plan_id,
        edges=tuple(plan.edges),
        edge_times=tuple(plan.edge_times),
        driver_id=driver_id,
        destination=network.junction_ids[destination],
        reason=reason,
        model=f"{plan.model['id']}@{plan.model['version']}",
        planned_seq=seq,
        updated_at=time.time(),
    )


def plan_message(vehicle_id: str, plan_id: int, reason: str, route: dict[str, Any]) -> dict[str, Any]:
    """A ``PlanPublic`` push message."""
    return {"type": "plan", "vehicle_id": vehicle_id, "plan_id": plan_id, "reason": reason, "created_at": time.time(), "route": route}


async def register_trip(
    trips: TripStore,
    vehicles: VehicleRuntime,
    network: RoadNetwork,
    timeout_s: float,
    vehicle_id: str,
    driver_id: str | None,
    destination: int,
    plan: RoutePlan,
    reason: str,
    view: StateView,
    answer: dict[str, Any],
) -> dict[str, Any]:
    """Store the route as the vehicle's trip; ``registered`` is False when the store is down, or
    when a plan made meanwhile (another request for the vehicle) is its trip already."""
    try:
        plan_id = await bounded(trips.next_plan_id(vehicle_id), timeout_s)
        trip = make_trip(vehicle_id, driver_id, destination, plan, plan_id, reason, network, int(view.snapshot.seq))
        stored = await bounded(trips.put(vehicle_id, trip), timeout_s)
    except (EdgerouteError, OSError) as exc:
        answer["degraded"].append(f"trip not registered: the trip store did not answer ({type(exc).__name__})")
        return {"vehicle_id": vehicle_id, "plan_id": 0, "registered": False}
    if not stored:
        answer["degraded"].append(f"trip not registered: a newer plan than {plan_id} is the vehicle's trip (GET /v1/vehicles/{vehicle_id}/trip)")
        return {"vehicle_id": vehicle_id, "plan_id": plan_id, "registered": False}
    vehicles.forget(vehicle_id)
    vehicles.planned(vehicle_id, plan_id, plan)
    return {"vehicle_id": vehicle_id, "plan_id": plan_id, "registered": True}
