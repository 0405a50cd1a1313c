"""The vehicle runtime of one worker: telemetry in, re-plan triggers, plans out through the push hub.

``VehicleRuntime`` runs the re-plan triggers of ``service.replan`` on every telemetry sample and,
in a background task, on every new snapshot for the vehicles streaming from this worker (the ETA
trigger). A fired trigger plans again from the vehicle's current edge, stores the plan as the
vehicle's trip under a new plan id (``TripStore.next_plan_id`` grows across workers) and publishes
it through the push hub, which reaches the vehicle's WebSocket and SSE connections on any worker.

Per-vehicle behaviour estimates live in the worker that receives the telemetry; a vehicle on a
WebSocket stays on one worker, so its window is complete. A vehicle's state is dropped when it
arrives (only its plan id and the fact that it arrived stay) or starts a new trip, and at most
``MAX_VEHICLE_STATES`` are kept (the least recently used that are not streaming go first), so
vehicles that simply stop reporting cannot grow a worker's memory without bound.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections import OrderedDict
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from functools import cached_property
from typing import TYPE_CHECKING, Any

import numpy as np

from models.behaviour import BehaviourEstimator, TelemetrySample
from models.errors import EdgerouteError, RouteQueryError, TrajectoryError
from models.network import RoadNetwork
from models.snapshot import Snapshot
from service import replan
from service.cancellation import raise_if_cancelling
from service.errors import ProblemError
from service.planner import RoutePlan
from service.schemas import XY, LonLat, TelemetryCreate
from service.stores.base import ProfileRecord, TripRecord, TripStore, bounded
from service.trips import effective_preference, junction_location, make_trip, no_trip, plan_message, route_public
from service.usage import TripUsage

if TYPE_CHECKING:  # service.deps imports this module
    from service.deps import Resources

log = logging.getLogger("edgeroute.service.vehicles")


#: A reported position further than this from every road is not on this network.
MAX_SNAP_DISTANCE_M = 100.0
#: Spacing of the points sampled along edge shapes for position look-ups.
LOCATOR_SPACING_M = 5.0
#: A route edge this much further away than the nearest edge still wins (the opposite carriageway
#: of a two-way road is a few metres away and must not read as a deviation).
ROUTE_PREFERENCE_M = 8.0
#: Vehicles whose state (behaviour window, position on the route, profile) one worker keeps; the
#: least recently heard from is dropped beyond it. A state is a few kilobytes (one window of
#: samples), so this bounds it to tens of megabytes, far more vehicles than an edge node serves.
MAX_VEHICLE_STATES = 10_000


class EdgeLocator:
    """Nearest edge to a point, preferring the vehicle's planned edges among near ties."""

    def __init__(self, network: RoadNetwork) -> None:
        self.network = network

    @cached_property
    def _index(self) -> tuple[Any, np.ndarray]:
        from scipy.spatial import cKDTree

        points, owners = [], []
        for edge, shape in enumerate(self.network.edge_shapes):
            for a, b in zip(shape[:-1], shape[1:]):
                steps = max(1, int(math.ceil(float(np.hypot(*(b - a))) / LOCATOR_SPACING_M)))
                t = np.linspace(0.0, 1.0, steps + 1)[:-1, None]
                points.append(a + t * (b - a))
                owners.append(np.full(steps, edge, dtype=np.int64))
            points.append(shape[-1:])
            owners.append(np.array([edge], dtype=np.int64))
        return cKDTree(np.concatenate(points)), np.concatenate(owners)

    def locate(self, x: float, y: float, prefer: set[int] = frozenset()) -> tuple[int, float]:  # type: ignore[assignment]
        tree, owners = self._index
        count = min(32, len(owners))
        dists, idx = tree.query([x, y], k=count)
        dists, edges = np.atleast_1d(dists), owners[np.atleast_1d(idx)]
        best, best_d = int(edges[0]), float(dists[0])
        for d, e in zip(dists.tolist(), edges.tolist()):
            if d > best_d + ROUTE_PREFERENCE_M:
                break
            if e in prefer:
                return int(e), float(d)
        return best, best_d


async def read_trip(trips: TripStore, vehicle_id: str, timeout_s: float) -> TripRecord:
    """The vehicle's stored trip; 404 problem when it has none."""
    trip = await bounded(trips.get(vehicle_id), timeout_s)
    if trip is None:
        raise no_trip(vehicle_id)
    return trip


@dataclass
class _VehicleState:
    """What this worker remembers about a vehicle between telemetry samples of one plan."""

    plan_id: int
    driver_id: str | None = None
    """The trip's driver: a new plan for another driver (the id changed hands) starts afresh."""
    estimator: BehaviourEstimator = field(default_factory=BehaviourEstimator)
    profile: ProfileRecord | None = None
    profile_loaded: bool = False
    diverging: bool = False
    position: int = 0
    last_edge: str | None = None
    last_eta_replan: float = 0.0
    arrived: bool = False
    """The vehicle reached the end of this plan: nothing is left to re-plan until a new one."""


class VehicleRuntime:
    """Telemetry handling, re-plan triggers and the per-snapshot ETA check of this worker."""

    def __init__(self, resources: Callable[[], Resources]) -> None:
        self._resources = resources
        self._states: OrderedDict[str, _VehicleState] = OrderedDict()  # least recently used first
        self._streams: dict[str, int] = {}
        self._locator: EdgeLocator | None = None
        # Per vehicle: the lock and how many tasks hold or wait for it. An idle vehicle needs no
        # lock, so an entry lives only while someone uses it.
        self._locks: dict[str, tuple[asyncio.Lock, list[int]]] = {}
        self._usage: TripUsage | None = None

    @property
    def usage(self) -> TripUsage:
        """The edges this worker's running trips have still ahead (``service.usage``)."""
        if self._usage is None:
            self._usage = TripUsage(self._resources().network.num_edges)
        return self._usage

    def planning_snapshot(self, live: Snapshot, *, vehicle_id: str | None = None) -> Snapshot:
        """The snapshot routes are planned on: ``live``, or with ``EDGEROUTE_LOAD_CHARGE_USAGE=trips``
        ``live`` with this worker's trips (but ``vehicle_id``'s own) as its ``future_usage``."""
        if self._resources().settings.load_charge_usage == "trips":
            return self.usage.planning_snapshot(live, without=vehicle_id)
        return live

    def planned(self, vehicle_id: str, plan_id: int, plan: RoutePlan) -> None:
        """Plan ``plan_id`` became the vehicle's trip: with ``EDGEROUTE_LOAD_CHARGE_USAGE=trips``,
        count its edges from now on (nothing is kept otherwise)."""
        resources = self._resources()
        if resources.settings.load_charge_usage == "trips":
            index = resources.network.edge_index
            self.usage.planned(vehicle_id, plan_id, [index[e] for e in plan.edges], plan.eta_s)

    @property
    def locator(self) -> EdgeLocator:
        if self._locator is None:
            self._locator = EdgeLocator(self._resources().network)
        return self._locator

    def forget(self, vehicle_id: str) -> None:
        """A new trip starts: drop the behaviour window and position of the old one, and its edges."""
        self._states.pop(vehicle_id, None)
        if self._usage is not None:
            self._usage.ended(vehicle_id)

    def stream_opened(self, vehicle_id: str) -> None:
        self._streams[vehicle_id] = self._streams.get(vehicle_id, 0) + 1

    def stream_closed(self, vehicle_id: str) -> None:
        left = self._streams.get(vehicle_id, 0) - 1
        if left > 0:
            self._streams[vehicle_id] = left
        else:
            self._streams.pop(vehicle_id, None)

    @property
    def streaming(self) -> list[str]:
        return sorted(self._streams)

    @property
    def tracked(self) -> list[str]:
        """Vehicles on a trip whose state this worker keeps, least recently used first (arrived ones,
        which keep only their plan id, are left out; all count towards MAX_VEHICLE_STATES)."""
        return [v for v, state in self._states.items() if not state.arrived]

    @property
    def locked(self) -> list[str]:
        """Vehicles with a sample or check in progress or waiting (each holds a lock entry)."""
        return sorted(self._locks)

    @asynccontextmanager
    async def _lock(self, vehicle_id: str) -> AsyncIterator[None]:
        """One sample (or ETA check) of a vehicle at a time."""
        entry = self._locks.get(vehicle_id)
        if entry is None:
            entry = self._locks[vehicle_id] = (asyncio.Lock(), [0])
        lock, users = entry
        users[0] += 1
        try:
            async with lock:
                yield
        finally:
            users[0] -= 1
            # Counted, not lock.locked(): between a release and the next waiter's wake-up the
            # lock reads unlocked, and a new lock made then would let two samples run at once.
            if users[0] == 0:
                del self._locks[vehicle_id]

    async def _trip(self, vehicle_id: str) -> TripRecord:
        resources = self._resources()
        return await read_trip(resources.stores.trips, vehicle_id, 2 * resources.settings.redis_timeout_s)

    def _state(self, vehicle_id: str, trip: TripRecord) -> _VehicleState:
        state = self._states.get(vehicle_id)
        if state is not None:
            self._states.move_to_end(vehicle_id)
        if state is None or state.plan_id != trip.plan_id:
            previous = state
            state = _VehicleState(plan_id=trip.plan_id, driver_id=trip.driver_id)
            if previous is not None and previous.driver_id == state.driver_id:
                # A re-plan continues the same drive: keep the behaviour window and the profile.
                state.estimator, state.profile, state.profile_loaded = previous.estimator, previous.profile, previous.profile_loaded
                state.diverging, state.last_eta_replan = previous.diverging, previous.last_eta_replan
            self._states[vehicle_id] = state
            self._evict()
        return state

    def _evict(self) -> None:
        """Drop the least recently used states beyond ``MAX_VEHICLE_STATES``, never a streaming vehicle's.

        A streaming vehicle's state is where its position on the route is: losing it mid-trip would
        put the ETA check back on the route's first edge.
        """
        excess = len(self._states) - MAX_VEHICLE_STATES
        if excess <= 0:
            return
        idle = [v for v in self._states if v not in self._streams][:excess]
        for vehicle_id in idle:
            del self._states[vehicle_id]

    async def _profile(self, state: _VehicleState, driver_id: str | None) -> ProfileRecord | None:
        if not state.profile_loaded:
            resources = self._resources()
            if driver_id is not None:
                try:
                    state.profile = await bounded(resources.stores.profiles.get(driver_id), 2 * resources.settings.redis_timeout_s)
                except (EdgerouteError, OSError):
                    return None  # try again with the next sample
            state.profile_loaded = True
        return state.profile

    def _current_edge(self, body: TelemetryCreate, trip: dict[str, Any]) -> tuple[str, int | None]:
        network = self._resources().network
        if body.edge is not None:
            if replan.is_internal_edge(body.edge):
                return body.edge, None
            index = network.edge_index.get(body.edge)
            if index is None:
                raise ProblemError(422, f"edge {body.edge!r} is not in this network", slug="unknown-edge")
            return body.edge, index
        position = body.position
        if isinstance(position, LonLat):
            if not network.is_georeferenced:
                raise ProblemError(422, "this network has no geo-reference; send positions as {x, y} in metres", slug="not-georeferenced")
            try:
                x, y = network.lonlat_point_to_xy(position.lon, position.lat)
            except RouteQueryError as exc:
                raise ProblemError(422, f"the position is not on this network: {exc}", slug="off-network") from None
        else:
            assert isinstance(position, XY)
            x, y = position.x, position.y
        prefer = {network.edge_index[e] for e in trip.edges if e in network.edge_index}
        index, distance = self.locator.locate(x, y, prefer)
        if distance > MAX_SNAP_DISTANCE_M:
            raise ProblemError(422, f"the position is {distance:.0f} m from the nearest road of this network", slug="off-network")
        return network.edge_ids[index], index

    async def telemetry(self, vehicle_id: str, body: TelemetryCreate) -> dict[str, Any]:
        """Handle one sample: locate the vehicle, update its behaviour, and re-plan when a trigger fires."""
        async with self._lock(vehicle_id):
            result = await self._telemetry(vehicle_id, body)
            state = self._states.get(vehicle_id)  # a new trip or a release may have dropped it meanwhile
            if result["arrived"] and state is not None:
                # The trip is over: its behaviour window is not needed again, but the plan's state
                # stays, marked arrived, so the ETA check does not re-plan a parked vehicle from its
                # origin (a state rebuilt from scratch would put it back on the route's first edge).
                first_arrival = not state.arrived
                self._states[vehicle_id] = _VehicleState(plan_id=state.plan_id, arrived=True)
                if self._usage is not None:
                    self._usage.ended(vehicle_id)
                if first_arrival:
                    # An arrived trip is kept only a while (a vehicle reconnecting reads its last plan).
                    resources = self._resources()
                    try:
                        await bounded(resources.stores.trips.retire(vehicle_id, resources.settings.arrived_trip_ttl_s), 2 * resources.settings.redis_timeout_s)
                    except (EdgerouteError, OSError) as exc:
                        log.warning("could not shorten the arrived trip of %s: %s", vehicle_id, exc)
            return result

    async def _telemetry(self, vehicle_id: str, body: TelemetryCreate) -> dict[str, Any]:
        resources = self._resources()
        network = resources.network
        trip = await self._trip(vehicle_id)
        state = self._state(vehicle_id, trip)
        edge_id, edge = self._current_edge(body, trip)
        speed_limit = float(network.speed_limit[edge]) if edge is not None else math.nan
        sample = TelemetrySample(
            timestamp=float(body.timestamp if body.timestamp is not None else time.time()),
            longitudinal_acceleration=body.longitudinal_acceleration,
            lateral_acceleration=body.lateral_acceleration,
            time_headway=math.inf if body.time_headway is None else body.time_headway,
            longitudinal_speed=body.speed,
            speed_limit=speed_limit,
        )
        try:
            estimate = state.estimator.update(sample)
        except TrajectoryError:
            # An out-of-order sample (a vehicle clock reset): start a new window rather than refuse.
            state.estimator.reset()
            estimate = state.estimator.update(sample)
        behaviour = {"label": estimate.label.value, "score": estimate.score, "ready": estimate.ready}
        result: dict[str, Any] = {"vehicle_id": vehicle_id, "edge": edge_id, "on_route": True, "arrived": False, "replanned": False, "behaviour": behaviour}
        if edge is None:
            return result  # inside a junction: between two route edges
        state.last_edge = edge_id
        edges: list[str] = list(trip.edges)
        result["arrived"] = edge_id == edges[-1]
        view = resources.live.view()
        reason: replan.ReplanReason | None = None
        if replan.deviated(trip, edge_id):
            result["on_route"] = False
            reason = replan.ReplanReason.DEVIATION
        else:
            position = edges.index(edge_id, state.position) if edge_id in edges[state.position :] else edges.index(edge_id)
            state.position = position
            if self._usage is not None:
                self._usage.advanced(vehicle_id, trip.plan_id, position)
            profile = await self._profile(state, trip.driver_id)
            derived = profile.derived if profile is not None else None
            road = replan.road_attributes(network, view.snapshot, edge)
            diverging = replan.behaviour_diverges(state.estimator, derived, road) if derived else False
            if diverging and not state.diverging and not result["arrived"]:
                reason = replan.ReplanReason.BEHAVIOUR
            state.diverging = diverging
            if reason is None and not result["arrived"] and self._eta_due(trip, state, edges[position:], view):
                reason = replan.ReplanReason.ETA
        if reason is not None:
            keep = edges[state.position :] if reason is replan.ReplanReason.ETA else None
            message = await self._replan(vehicle_id, trip, state, edge, reason, view, unless_slower_than=keep)
            if message is not None:
                result.update(replanned=True, reason=reason.value, plan=message)
        return result

    def _eta_due(self, trip: TripRecord, state: _VehicleState, remaining: list[str], view: Any) -> bool:
        settings = self._resources().settings
        if time.time() - state.last_eta_replan < settings.replan_cooldown_s:
            return False
        planned = replan.planned_remaining_eta(trip, remaining)
        return replan.eta_degraded(remaining, view.snapshot, self._resources().network, settings.replan_eta_margin, planned_eta=planned)

    async def _replan(
        self,
        vehicle_id: str,
        trip: TripRecord,
        state: _VehicleState,
        edge: int,
        reason: replan.ReplanReason,
        view: Any,
        *,
        unless_slower_than: list[str] | None = None,
    ) -> dict[str, Any] | None:
        """Plan from ``edge`` and push it; with ``unless_slower_than`` (the remaining route), only
        when the new route is faster by ``replan_min_gain`` (``replan.faster_enough``)."""
        resources = self._resources()
        network = resources.network
        destination = network.junction(trip.destination)
        profile = await self._profile(state, trip.driver_id)
        try:
            plan = resources.planner.plan_from_edge(
                edge, destination, self.planning_snapshot(view.snapshot, vehicle_id=vehicle_id), resources.watcher.current,
                driver=effective_preference(profile), threshold=resources.settings.similarity_threshold, stale=view.stale,
            )  # fmt: skip
        except EdgerouteError as exc:
            log.warning("re-plan (%s) of vehicle %s failed: %s", reason.value, vehicle_id, exc)
            return None
        if unless_slower_than is not None:
            current_eta, _ = replan.remaining_eta(unless_slower_than, view.snapshot, network)
            if not replan.faster_enough(plan.eta_s, current_eta, resources.settings.replan_min_gain):
                state.last_eta_replan = time.time()  # checked: wait the cooldown before looking again
                return None
        trips = resources.stores.trips
        timeout = 2 * resources.settings.redis_timeout_s
        plan_id = await bounded(trips.next_plan_id(vehicle_id), timeout)
        source = junction_location(network, int(network.edge_from[edge]))
        target = junction_location(network, destination)
        route = route_public(plan, source, target, view, [])
        route["trip"] = {"vehicle_id": vehicle_id, "plan_id": plan_id, "registered": True}
        new_trip = make_trip(vehicle_id, trip.driver_id, destination, plan, plan_id, reason.value, network, int(view.snapshot.seq))
        if not await bounded(trips.put(vehicle_id, new_trip), timeout):
            # A newer plan (another sample's re-plan, or a new route) was stored meanwhile; pushing
            # this one would send the vehicle a plan that is not its trip.
            log.info("re-plan %d (%s) of vehicle %s superseded by a newer plan", plan_id, reason.value, vehicle_id)
            return None
        state.plan_id, state.position = plan_id, 0
        self.planned(vehicle_id, plan_id, plan)
        if reason is replan.ReplanReason.ETA:
            state.last_eta_replan = time.time()
        message = plan_message(vehicle_id, plan_id, reason.value, route)
        await bounded(resources.stores.push.publish(vehicle_id, message), timeout)
        resources.metrics.replanned(reason.value)
        resources.metrics.model_selected(f"{plan.model['id']}@{plan.model['version']}")
        return message

    async def check_eta(self) -> int:
        """The ETA trigger for every vehicle streaming from this worker; returns the re-plans pushed."""
        resources = self._resources()
        view = resources.live.view()
        pushed = 0
        for vehicle_id in self.streaming:
            async with self._lock(vehicle_id):
                try:
                    trip = await bounded(resources.stores.trips.get(vehicle_id), 2 * resources.settings.redis_timeout_s)
                    if trip is None or trip.planned_seq >= int(view.snapshot.seq):
                        continue  # no trip, or planned on this snapshot already (maybe by another worker)
                    state = self._state(vehicle_id, trip)
                    if state.arrived:
                        continue
                    edges = list(trip.edges)
                    current = state.last_edge if state.last_edge in edges else edges[0]
                    position = edges.index(current, min(state.position, len(edges) - 1)) if current in edges[state.position :] else edges.index(current)
                    remaining = edges[position:]
                    if len(remaining) < 2 or not self._eta_due(trip, state, remaining, view):
                        continue
                    if await self._replan(
                        vehicle_id, trip, state, resources.network.edge_index[current], replan.ReplanReason.ETA, view, unless_slower_than=remaining
                    ):
                        pushed += 1
                except (EdgerouteError, OSError) as exc:
                    log.warning("ETA check of vehicle %s skipped: %s", vehicle_id, exc)
        return pushed

    async def run_eta_checks(self, poll_s: float = 0.5) -> None:
        """Background task: run ``check_eta`` once per new snapshot, until cancelled."""
        last_seq = -1
        while True:
            raise_if_cancelling()
            await asyncio.sleep(poll_s)
            live = self._resources().live
            if live.seq == last_seq or live.latest is None:
                continue
            last_seq = live.seq
            try:
                await self.check_eta()
            except asyncio.CancelledError:
                raise
            except Exception:
                log.exception("ETA check failed")
