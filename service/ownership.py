"""Who may use a vehicle id: the key that registered it first, and operators.

A vehicle key registers a vehicle id by using it first (a route with its ``vehicle_id``, or a
stream opened on it); the id then belongs to that key and to the driver the key is bound to, for
``Settings.vehicle_owner_ttl_s`` after its last use. Every vehicle route checks it here: another
vehicle key gets 403, whatever the route. Operators use every vehicle without registering it, but
plan only for the driver a registered vehicle belongs to.
"""

from __future__ import annotations

from service.deps import Principal
from service.errors import ProblemError
from service.settings import Settings
from service.stores.base import TripStore, VehicleOwner, bounded


def _forbidden(vehicle_id: str) -> ProblemError:
    return ProblemError(
        403,
        f"vehicle {vehicle_id!r} is registered to another key; use the key that registered it, or another vehicle id",
        slug="forbidden",
    )


def _no_trip(vehicle_id: str) -> ProblemError:
    return ProblemError(404, f"vehicle {vehicle_id!r} has no trip; POST /v1/routes with its vehicle_id first", slug="no-trip")


def check_driver(principal: Principal, driver_id: str | None) -> str | None:
    """The driver a route is planned for; 403 when the key may not plan for ``driver_id``.

    A bound vehicle key plans for its own driver (the default); an unbound one only for no driver,
    since a route names the driver's model and similarity, and so their preferences.
    """
    if principal.is_operator:
        return driver_id
    if principal.driver_id is None:
        if driver_id is not None:
            raise ProblemError(403, f"this vehicle key is bound to no driver and may not plan for {driver_id!r}; leave driver_id out", slug="forbidden")
        return None
    if driver_id is not None and not principal.may_access_driver(driver_id):
        raise ProblemError(403, f"this vehicle key belongs to another driver than {driver_id!r}", slug="forbidden")
    return principal.driver_id


async def use_vehicle(principal: Principal, trips: TripStore, vehicle_id: str, settings: Settings, *, register: bool) -> VehicleOwner | None:
    """Check that ``principal`` may use ``vehicle_id``; its owner of record (None: unregistered).

    ``register`` makes a vehicle key the owner of an id nobody holds (routes and streams do;
    reading a trip or sending telemetry does not, since both need a trip first: 404 until then).
    403 for another key's vehicle; 503 (StoreUnavailableError) when the store does not answer.
    """
    timeout_s = 2 * settings.redis_timeout_s
    ttl_s = settings.vehicle_owner_ttl_s
    if register and not principal.is_operator:
        owner: VehicleOwner | None = await bounded(trips.claim(vehicle_id, principal.as_owner(), ttl_s), timeout_s)
    else:
        owner = await bounded(trips.owner(vehicle_id, ttl_s), timeout_s)
    if owner is None:
        if principal.is_operator or register:
            return None
        raise _no_trip(vehicle_id)
    if not principal.owns(owner):
        raise _forbidden(vehicle_id)
    return owner


def driver_of_registered(owner: VehicleOwner | None, vehicle_id: str, driver_id: str | None, principal: Principal) -> str | None:
    """The driver of a route for a registered vehicle: its owner's; 409 when an operator names another."""
    if owner is None:
        return driver_id
    if driver_id is not None and driver_id != owner.driver_id:
        raise ProblemError(
            409,
            f"vehicle {vehicle_id!r} is registered for {'driver ' + repr(owner.driver_id) if owner.driver_id else 'no driver'};"
            f" plan for that driver or use another vehicle id",
            slug="conflict",
        )
    return owner.driver_id if principal.is_operator else driver_id

