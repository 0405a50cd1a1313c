"""Dependency providers: what a request handler may use, as ``Annotated`` aliases.

Everything lives in one ``Resources`` object made in the app's lifespan (``app.state.resources``);
each provider (``get_trips``, ``get_planner``, ...) hands out one part, and a test swaps a part with
``app.dependency_overrides[get_trips] = ...`` (it reaches only what handlers get through their
parameters). Auth: a key arrives as ``Authorization: Bearer KEY``, ``X-API-Key: KEY`` or, for
streams, ``?api_key=KEY``, and is compared with every configured key by ``hmac.compare_digest``
over SHA-256 digests. No key gives 401, a key of the wrong role 403; with no key configured,
loopback clients are served as an operator (``Settings.anonymous_loopback``), others get 401.
Design notes: docs/architecture.md#service-deps
"""

from __future__ import annotations

import asyncio
import hashlib
import hmac
import ipaddress
from dataclasses import dataclass, field
from collections.abc import Mapping
from types import MappingProxyType
from typing import Annotated, Any, Literal, Protocol

from fastapi import Depends
from starlette.requests import HTTPConnection

from models.network import RoadNetwork
from service.errors import ProblemError
from service.live_state import LiveState
from service.metrics import Metrics
from service.planner import Planner
from service.registry_watcher import RegistryWatcher
from service.jobs import JobRunner
from service.settings import Settings, vehicle_binding
from service.stores import Stores
from service.stores.base import BundleRegistry, ProfileStore, PushHub, TripStore, VehicleOwner
from service.vehicles import VehicleRuntime


Role = Literal["vehicle", "operator"]


#: ``Principal.key_id`` of the anonymous loopback operator (no key configured at all).
ANONYMOUS_KEY_ID = "anonymous"


@dataclass(frozen=True)
class Principal:
    """Who is calling: their role, which key (``key_id``, a digest prefix, never the key itself)
    and, for a vehicle key bound to a driver, that driver's id."""

    role: Role
    driver_id: str | None = None
    anonymous: bool = False
    key_id: str = ANONYMOUS_KEY_ID
    vehicles: frozenset[str] | None = None
    """The vehicle ids this key may use, when the node lists them; None: any id no key lists."""
    listed_vehicles: Mapping[str, VehicleOwner] = field(default_factory=dict, compare=False, repr=False)
    """Every listed vehicle id of the node's keys, with its key and driver (``service.ownership``)."""

    @property
    def is_operator(self) -> bool:
        return self.role == "operator"

    def may_access_driver(self, driver_id: str) -> bool:
        return self.is_operator or (self.driver_id is not None and hmac.compare_digest(self.driver_id, driver_id))

    def owns(self, owner: VehicleOwner) -> bool:
        """True for the key that registered the vehicle; operators may use every vehicle."""
        return self.is_operator or hmac.compare_digest(owner.key_id, self.key_id)


def _digest(key: str) -> bytes:
    return hashlib.sha256(key.encode("utf-8", "surrogatepass")).digest()


def _key_id(digest: bytes) -> str:
    # 16 bytes of SHA-256: names the key in stores and logs without revealing it.
    return digest[:16].hex()


class KeyRing:
    """The configured keys as digests, each with the principal it authenticates."""

    def __init__(self, settings: Settings) -> None:
        entries: list[tuple[bytes, Principal]] = []
        listed: dict[str, VehicleOwner] = {}
        bindings = [(_digest(key), *vehicle_binding(binding)) for key, binding in sorted(settings.vehicle_api_keys.items())]
        for digest, driver, vehicles in bindings:
            listed.update((vehicle_id, VehicleOwner(_key_id(digest), driver)) for vehicle_id in vehicles or ())
        self.listed_vehicles: Mapping[str, VehicleOwner] = MappingProxyType(listed)
        for digest, driver, vehicles in bindings:
            entries.append((digest, Principal("vehicle", driver, key_id=_key_id(digest), vehicles=vehicles, listed_vehicles=self.listed_vehicles)))
        for key in sorted(settings.operator_api_keys):
            digest = _digest(key)
            entries.append((digest, Principal("operator", key_id=_key_id(digest), listed_vehicles=self.listed_vehicles)))
        self._entries = tuple(entries)
        self.anonymous_loopback = settings.anonymous_loopback and not entries

    @property
    def open_on_loopback(self) -> bool:
        return self.anonymous_loopback

    def identify(self, presented: str) -> Principal | None:
        """The principal of a presented key, or None; constant time in the key and its position."""
        digest = _digest(presented)
        found: Principal | None = None
        for known, principal in self._entries:
            # No early exit: every key is compared whatever matched before.
            if hmac.compare_digest(known, digest):
                found = principal
        return found


def _is_loopback(host: str | None) -> bool:
    if not host:
        return False
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def presented_key(connection: HTTPConnection) -> str | None:
    auth = connection.headers.get("authorization")
    if auth:
        scheme, _, value = auth.partition(" ")
        if scheme.lower() == "bearer" and value.strip():
            return value.strip()
    key = connection.headers.get("x-api-key")
    if key:
        return key.strip()
    if connection.scope.get("type") == "websocket" or connection.url.path.endswith("/events"):
        return connection.query_params.get("api_key")
    return None


def authenticate(connection: HTTPConnection, keys: KeyRing) -> Principal:
    """The caller's principal; ProblemError 401 when there is no valid key."""
    key = presented_key(connection)
    if key is None:
        client = connection.client
        if keys.open_on_loopback and _is_loopback(client.host if client else None):
            return Principal("operator", anonymous=True, listed_vehicles=keys.listed_vehicles)
        raise ProblemError(
            401,
            "this endpoint needs an API key: send 'Authorization: Bearer KEY' or 'X-API-Key: KEY'",
            slug="unauthorized",
            headers={"WWW-Authenticate": 'Bearer realm="edgeroute"'},
        )
    principal = keys.identify(key)
    if principal is None:
        raise ProblemError(401, "the API key is not valid on this node", slug="unauthorized", headers={"WWW-Authenticate": 'Bearer realm="edgeroute"'})
    return principal


# ---- resources --------------------------------------------------------------------------------


class Stoppable(Protocol):
    """A background thread's handle (the SUMO bridge, a state follower, a client closer)."""

    def stop(self) -> None: ...


@dataclass
class Resources:
    """Everything the request handlers share, made once per worker by the lifespan."""

    settings: Settings
    network: RoadNetwork
    planner: Planner
    stores: Stores
    live: LiveState
    watcher: RegistryWatcher
    metrics: Metrics
    keys: KeyRing
    jobs: JobRunner
    """Background trajectory profiling."""
    vehicles: VehicleRuntime
    """Telemetry, re-plan triggers and push."""
    mode: Literal["embedded", "edge"]
    bridge: Any = None
    """The embedded mode's ``SupervisedBridge`` (its ``status`` says why it is not publishing)."""
    background: list[asyncio.Task[None] | Stoppable] = field(default_factory=list)
    """Threads and tasks to stop at shutdown (each has ``stop()`` or is an asyncio task)."""


def resources_of(connection: HTTPConnection) -> Resources:
    """The app's resources; 503 while the app is still starting (for handlers outside ``Depends``)."""
    resources = getattr(connection.app.state, "resources", None)
    if resources is None:
        raise ProblemError(503, "the service is still starting; retry in a moment", slug="starting", headers={"Retry-After": "1"})
    return resources


# The providers are ``async def``: none of them blocks, and FastAPI runs a plain ``def`` dependency
# in its thread pool, a hop per dependency per request that costs more than the work it does.


async def get_resources(connection: HTTPConnection) -> Resources:
    return resources_of(connection)


ResourcesDep = Annotated[Resources, Depends(get_resources)]


async def get_settings(resources: ResourcesDep) -> Settings:
    return resources.settings


async def get_network(resources: ResourcesDep) -> RoadNetwork:
    return resources.network


async def get_planner(resources: ResourcesDep) -> Planner:
    return resources.planner


async def get_profiles(resources: ResourcesDep) -> ProfileStore:
    return resources.stores.profiles


async def get_registry(resources: ResourcesDep) -> BundleRegistry:
    return resources.stores.registry


async def get_trips(resources: ResourcesDep) -> TripStore:
    return resources.stores.trips


async def get_push(resources: ResourcesDep) -> PushHub:
    return resources.stores.push


async def get_live_state(resources: ResourcesDep) -> LiveState:
    return resources.live


async def get_watcher(resources: ResourcesDep) -> RegistryWatcher:
    return resources.watcher


async def get_metrics(resources: ResourcesDep) -> Metrics:
    return resources.metrics


async def get_keys(resources: ResourcesDep) -> KeyRing:
    return resources.keys


async def get_jobs(resources: ResourcesDep) -> JobRunner:
    return resources.jobs


async def get_vehicles(resources: ResourcesDep) -> VehicleRuntime:
    return resources.vehicles


KeysDep = Annotated[KeyRing, Depends(get_keys)]


async def require_vehicle(connection: HTTPConnection, keys: KeysDep) -> Principal:
    """A vehicle or an operator key."""
    return authenticate(connection, keys)


async def require_operator(connection: HTTPConnection, keys: KeysDep) -> Principal:
    principal = authenticate(connection, keys)
    if not principal.is_operator:
        raise ProblemError(403, "this endpoint needs an operator key; vehicle keys may not manage models", slug="forbidden")
    return principal


SettingsDep = Annotated[Settings, Depends(get_settings)]
NetworkDep = Annotated[RoadNetwork, Depends(get_network)]
PlannerDep = Annotated[Planner, Depends(get_planner)]
ProfilesDep = Annotated[ProfileStore, Depends(get_profiles)]
RegistryDep = Annotated[BundleRegistry, Depends(get_registry)]
TripsDep = Annotated[TripStore, Depends(get_trips)]
PushDep = Annotated[PushHub, Depends(get_push)]
LiveStateDep = Annotated[LiveState, Depends(get_live_state)]
WatcherDep = Annotated[RegistryWatcher, Depends(get_watcher)]
MetricsDep = Annotated[Metrics, Depends(get_metrics)]
JobsDep = Annotated[JobRunner, Depends(get_jobs)]
VehiclesDep = Annotated[VehicleRuntime, Depends(get_vehicles)]
VehicleAuth = Annotated[Principal, Depends(require_vehicle)]
OperatorAuth = Annotated[Principal, Depends(require_operator)]
