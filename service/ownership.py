"""Who may use a vehicle id: the key that registered it, and operators.

A key registers an id by using it first (a route naming it, a stream opened on it), for itself and
the driver the route was planned for, until ``Settings.vehicle_owner_ttl_s`` after its last use.
Another vehicle key reading it gets the 404 of an unregistered id; claiming it gets 403. A key
listed with vehicle ids (``KEY=DRIVER:V1+V2`` in ``EDGEROUTE_VEHICLE_KEYS``) uses only those, and
no other key may take them. A fresh registration deletes the trip a former owner left under the id.
Design notes: docs/reliability.md#who-may-use-a-vehicle-serviceownershippy
"""

from __future__ import annotations

import asyncio
from typing import Protocol

from models.errors import EdgerouteError
from service.deps import Principal
from service.errors import ProblemError
from service.settings import Settings
from service.stores.base import TripStore, VehicleOwner, bounded
from service.trips import no_trip


#: How often, at most, an open stream renews its vehicle id and checks it is still its key's.
HOLD_CHECK_MAX_S = 10.0


class _Forgetting(Protocol):
    """The per-worker vehicle runtime: what this worker remembers about a vehicle."""

    def forget(self, vehicle_id: str) -> None: ...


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


async def use_vehicle(
    principal: Principal,
    trips: TripStore,
    vehicle_id: str,
    settings: Settings,
    *,
    register: bool,
    driver_id: str | None = None,
    runtime: _Forgetting | None = None,
    renew: bool = True,
) -> VehicleOwner | None:
    """Check that ``principal`` may use ``vehicle_id``; its owner of record (None: unregistered).

    ``register`` (routes and streams) makes the caller the owner of an id nobody holds, for
    ``driver_id`` (a vehicle key's own driver when None), and clears what a former owner left under
    it (the store deletes the trip with the claim; ``runtime`` forgets this worker's state).
    A listed id (``check_listed``) is registered to the key that lists it, whoever claims it.
    Without ``register`` (reading a trip, telemetry, an open stream's check) an id that is not the
    caller's is 404 for vehicle keys, whether another key holds it or nobody does. ``renew=False``
    checks without keeping the id registered any longer (a check per pushed plan). 403 when a claim
    finds another key's vehicle, or the id is not this key's to use; StoreUnavailableError (503)
    when the store does not answer.
    """
    timeout_s = 2 * settings.redis_timeout_s
    ttl_s = settings.vehicle_owner_ttl_s
    listed = check_listed(principal, vehicle_id, settings, read=not register)
    if register:
        if listed is not None:
            claimant = listed
        else:
            claimant = VehicleOwner(key_id=principal.key_id, driver_id=driver_id if principal.is_operator else principal.driver_id)
        # A listed id's owner is its listing's, even one registered before the listing (or its
        # driver) changed: only the listed key and operators get here, so displacing hurts no one.
        owner, fresh = await bounded(trips.claim(vehicle_id, claimant, ttl_s, replace=listed is not None), timeout_s)
        if fresh and runtime is not None:  # the store dropped the former owner's trip with the claim
            runtime.forget(vehicle_id)
        if not principal.owns(owner):
            raise ProblemError(
                403,
                f"vehicle {vehicle_id!r} is registered to another key; use the key that registered it, or another vehicle id",
                slug="forbidden",
            )
        return owner
    # Only the owner's own use keeps the id registered (not an operator's look, not a rival's try).
    keep = renew and not principal.is_operator
    owner = await bounded(trips.owner(vehicle_id, ttl_s if keep else None, renew_for=principal.key_id), timeout_s)
    if owner is None and principal.is_operator:
        return None
    if owner is None or not principal.owns(owner):
        # Another key's vehicle reads as one nobody registered: a key learns nothing of others' ids.
        raise no_trip(vehicle_id)
    return owner


def check_listed(principal: Principal, vehicle_id: str, settings: Settings, *, read: bool = False) -> VehicleOwner | None:
    """The owner the node lists for ``vehicle_id`` (None: not listed). A vehicle key may not use
    it when it is listed for another key, when the key has a list without it, or, with
    ``EDGEROUTE_LISTED_VEHICLES_ONLY``, when it is listed for no key: 403, or for a read
    (``read``) the 404 of an unregistered id, so that reading tells nothing of the listing either."""
    listed = principal.listed_vehicles.get(vehicle_id)
    if principal.is_operator:
        return listed
    if principal.vehicles is not None:
        allowed = vehicle_id in principal.vehicles
    else:
        allowed = listed is None and not settings.listed_vehicles_only
    if not allowed:
        if read:
            raise no_trip(vehicle_id)
        raise ProblemError(
            403,
            f"this vehicle key may not use vehicle id {vehicle_id!r}: EDGEROUTE_VEHICLE_KEYS lists the ids each key may use",
            slug="forbidden",
        )
    return listed


async def hold_vehicle(principal: Principal, trips: TripStore, vehicle_id: str, settings: Settings) -> None:
    """For an open stream: renew the id for its key now and then, and return (by raising the 403
    or 404 problem) once it is no longer that key's. A store that does not answer is tried again."""
    period_s = min(HOLD_CHECK_MAX_S, settings.vehicle_owner_ttl_s / 3)
    while True:
        await asyncio.sleep(period_s)
        try:
            await use_vehicle(principal, trips, vehicle_id, settings, register=False)
        except ProblemError:
            raise
        except EdgerouteError:
            continue


def driver_of_registered(owner: VehicleOwner | None, vehicle_id: str, driver_id: str | None) -> str | None:
    """The driver a route for a registered vehicle is planned for: the one it was registered for.

    409 when the request names another (an operator naming a driver, or a vehicle key whose bound
    driver changed in the node's configuration since it registered the id).
    """
    if owner is None:
        return driver_id
    if driver_id is not None and driver_id != owner.driver_id:
        registered = f"driver {owner.driver_id!r}" if owner.driver_id else "no driver"
        raise ProblemError(409, f"vehicle {vehicle_id!r} is registered for {registered}; plan for that driver or use another vehicle id", slug="conflict")
    return owner.driver_id
