"""In-process stores for embedded mode and tests: the same semantics as the Redis ones, in dicts.

Every method runs to completion without awaiting anything in between, so each call is atomic
with respect to the other tasks of the event loop; no locks are needed. Values are stored as
JSON text and decoded on the way out, exactly as Redis does, so both backends accept and return
the same things.

``LocalFanout`` is the per-process half of push delivery, shared with the Redis hub: it hands a
message to each local subscriber's bounded queue without ever waiting, and drops a subscriber
whose queue is full.
"""

from __future__ import annotations

import asyncio
import heapq
import json
import time
from collections.abc import AsyncIterator, Callable
from typing import Any

from models.keys import vehicle_owner_key
from service.errors import BundleConflictError, SubscriptionDroppedError, UnknownBundleError
from service.stores.base import (
    BundleRecord,
    JobRecord,
    ProfileRecord,
    TripRecord,
    VehicleOwner,
    check_id,
    decode_record,
    check_job_id,
    encode_json,
    ttl_seconds,
)

DEFAULT_PUSH_QUEUE_SIZE = 32
"""Messages a push subscriber may fall behind before it is dropped (plans come seconds apart,
so a consumer this far behind is stuck, not busy)."""


def check_poll(poll_s: float) -> None:
    """ValueError unless ``poll_s`` (a watch's polling period) is positive."""
    if not poll_s > 0:
        raise ValueError(f"poll_s must be positive, got {poll_s!r}")


class MemoryProfileStore:
    """Driver profiles in a dict of JSON strings."""

    def __init__(self) -> None:
        self._profiles: dict[str, str] = {}

    async def get(self, driver_id: str) -> ProfileRecord | None:
        text = self._profiles.get(check_id(driver_id, "driver id"))
        return None if text is None else decode_record(ProfileRecord, text, f"profile of driver {driver_id!r}")

    async def put(self, driver_id: str, profile: ProfileRecord) -> None:
        check_id(driver_id, "driver id")
        self._profiles[driver_id] = encode_json(profile.to_dict(), f"profile of driver {driver_id!r}")

    async def delete(self, driver_id: str) -> bool:
        return self._profiles.pop(check_id(driver_id, "driver id"), None) is not None


class MemoryTripStore:
    """Trips, plan-id counters and owners in ``ExpiringTexts`` (on ``clock``): the same records and
    lifetimes as the Redis store's keys (``trip_ttl_s`` after the last plan)."""

    def __init__(self, *, trip_ttl_s: float = 86_400.0, clock: Callable[[], float] = time.monotonic) -> None:
        self._trip_ttl = ttl_seconds(trip_ttl_s)
        self._owners = ExpiringTexts(clock)
        self._trips = ExpiringTexts(clock)
        self._plan_ids = ExpiringTexts(clock)

    async def get(self, vehicle_id: str) -> TripRecord | None:
        text = self._trips.get(check_id(vehicle_id, "vehicle id"))
        return None if text is None else decode_record(TripRecord, text, f"trip of vehicle {vehicle_id!r}")

    async def put(self, vehicle_id: str, trip: TripRecord) -> bool:
        check_id(vehicle_id, "vehicle id")
        text = encode_json(trip.to_dict(), f"trip of vehicle {vehicle_id!r}")
        plan_id = trip.plan_id
        # No await from the comparison to the write: atomic among the loop's tasks, like the Redis script.
        stored = self._trips.get(vehicle_id)
        current = None if stored is None else decode_record(TripRecord, stored, f"trip of vehicle {vehicle_id!r}")
        if current is not None and current.plan_id > plan_id:  # an unreadable record is no reference
            return False
        self._trips.put(vehicle_id, text, self._trip_ttl)
        return True

    async def delete(self, vehicle_id: str) -> bool:
        return self._trips.pop(check_id(vehicle_id, "vehicle id"))

    async def next_plan_id(self, vehicle_id: str) -> int:
        check_id(vehicle_id, "vehicle id")
        plan_id = int(self._plan_ids.get(vehicle_id) or 0) + 1
        self._plan_ids.put(vehicle_id, str(plan_id), self._trip_ttl)
        return plan_id

    async def retire(self, vehicle_id: str, ttl_s: float) -> None:
        self._trips.shorten(check_id(vehicle_id, "vehicle id"), ttl_seconds(ttl_s))

    async def claim(self, vehicle_id: str, owner: VehicleOwner, ttl_s: float, *, replace: bool = False) -> tuple[VehicleOwner, bool]:
        vehicle_owner_key(vehicle_id)  # refuses exactly the ids the Redis store cannot name
        lifetime = ttl_seconds(ttl_s)
        # No await from the read to the writes: the first claim wins, as with the Redis script.
        text = self._owners.get(vehicle_id)
        fresh = text is None or (replace and text != owner.to_json())
        if fresh:
            text = owner.to_json()
            self._trips.pop(vehicle_id)
        held = VehicleOwner.from_json(text)
        if held.key_id == owner.key_id:  # another key's claim does not keep the id registered
            self._owners.put(vehicle_id, text, lifetime)
        return held, fresh

    async def owner(self, vehicle_id: str, ttl_s: float | None, *, renew_for: str | None = None) -> VehicleOwner | None:
        vehicle_owner_key(vehicle_id)
        text = self._owners.get(vehicle_id)
        if text is None:
            return None
        held = VehicleOwner.from_json(text)
        if ttl_s is not None and (renew_for is None or held.key_id == renew_for):
            self._owners.put(vehicle_id, text, ttl_seconds(ttl_s))
        return held

    async def release(self, vehicle_id: str) -> bool:
        vehicle_owner_key(vehicle_id)
        had = self._owners.pop(vehicle_id)
        self._trips.pop(vehicle_id)
        return had


class ExpiringTexts:
    """Texts by key, each with an expiry on ``clock``, and a heap of expiries for pruning.

    ``get`` hides an expired text at once; ``put`` frees every text that has expired, popping the
    heap only as far as the first one still alive, so a put costs O(log n) however many are kept.
    A replaced or refreshed text leaves its old heap entry behind, which is skipped (its expiry is
    not the text's) when it comes up.
    """

    def __init__(self, clock: Callable[[], float]) -> None:
        self._clock = clock
        self._texts: dict[str, tuple[str, float]] = {}  # key -> (text, expiry on the clock)
        self._expiries: list[tuple[float, str]] = []  # heap of (expiry, key), stale entries included

    def put(self, key: str, text: str, lifetime_s: int) -> None:
        now = self._clock()
        self._prune(now)
        expiry = now + lifetime_s
        self._texts[key] = (text, expiry)
        heapq.heappush(self._expiries, (expiry, key))
        if len(self._expiries) > 2 * len(self._texts) + 64:
            # Renewals leave stale entries behind; rebuilt from the live ones, the heap stays O(n).
            self._expiries = [(e, k) for k, (_, e) in self._texts.items()]
            heapq.heapify(self._expiries)

    def get(self, key: str) -> str | None:
        entry = self._texts.get(key)
        if entry is None or entry[1] <= self._clock():
            return None
        return entry[0]

    def shorten(self, key: str, lifetime_s: int) -> None:
        """Let the text expire ``lifetime_s`` from now unless it expires sooner already."""
        text = self.get(key)
        if text is not None and self._texts[key][1] > self._clock() + lifetime_s:
            self.put(key, text, lifetime_s)

    def pop(self, key: str) -> bool:
        """Remove the text; True when it was there and alive (its heap entry is skipped later)."""
        alive = self.get(key) is not None
        self._texts.pop(key, None)
        return alive

    def __len__(self) -> int:
        return len(self._texts)

    def _prune(self, now: float) -> None:
        while self._expiries and self._expiries[0][0] <= now:
            expiry, key = heapq.heappop(self._expiries)
            entry = self._texts.get(key)
            if entry is not None and entry[1] == expiry:
                del self._texts[key]


class MemoryJobStore:
    """Job records as JSON in ``ExpiringTexts``.

    Times come from ``clock`` (``time.monotonic`` unless a test passes its own), so expiry does
    not follow changes of the wall clock.
    """

    def __init__(self, *, clock: Callable[[], float] = time.monotonic) -> None:
        self._jobs = ExpiringTexts(clock)

    async def put(self, job_id: str, record: JobRecord, ttl_s: float) -> None:
        check_job_id(job_id)
        lifetime = ttl_seconds(ttl_s)
        self._jobs.put(job_id, encode_json(record.to_dict(), f"record of job {job_id!r}"), lifetime)

    async def get(self, job_id: str) -> JobRecord | None:
        text = self._jobs.get(check_job_id(job_id))
        return None if text is None else decode_record(JobRecord, text, f"record of job {job_id!r}")

    def __len__(self) -> int:
        """Records held, the expired ones not yet pruned included (for tests)."""
        return len(self._jobs)


class MemoryBundleRegistry:
    """Bundle versions, active and previous versions, and a generation counter, in dicts.

    See ``service.stores.base.BundleRegistry`` for the semantics of each method.
    """

    def __init__(self) -> None:
        # bundle id -> version -> (record JSON, archive bytes)
        self._versions: dict[str, dict[int, tuple[str, bytes]]] = {}
        self._active: dict[str, int] = {}
        self._previous: dict[str, int] = {}
        self._generation = 0
        # Replaced on every change: a watcher waits on the event current when it last looked.
        self._changed = asyncio.Event()

    def _bump(self) -> None:
        self._generation += 1
        self._changed.set()
        self._changed = asyncio.Event()

    async def add(self, record: BundleRecord, archive: bytes) -> None:
        record.check(archive)
        text = record.to_json()
        versions = self._versions.setdefault(record.bundle_id, {})
        existing = versions.get(record.version)
        if existing is not None:
            if existing[0] == text:
                return
            raise BundleConflictError(
                f"bundle {record.ref} is already in the registry; upload it with a higher version"
            )
        versions[record.version] = (text, bytes(archive))
        self._bump()

    async def list(self) -> list[BundleRecord]:
        return [
            BundleRecord.from_json(self._versions[bundle_id][version][0])
            for bundle_id in sorted(self._versions)
            for version in sorted(self._versions[bundle_id])
        ]

    async def get(self, bundle_id: str, version: int | None = None) -> BundleRecord | None:
        versions = self._versions.get(check_id(bundle_id, "bundle id"))
        if not versions:
            return None
        if version is None:
            version = self._active.get(bundle_id, max(versions))
        entry = versions.get(version)
        return None if entry is None else BundleRecord.from_json(entry[0])

    async def archive(self, bundle_id: str, version: int) -> bytes | None:
        entry = self._versions.get(check_id(bundle_id, "bundle id"), {}).get(version)
        return None if entry is None else entry[1]

    async def activate(self, bundle_id: str, version: int) -> int | None:
        if version not in self._versions.get(check_id(bundle_id, "bundle id"), {}):
            raise UnknownBundleError(bundle_id, version)
        old = self._active.get(bundle_id)
        if old == version:
            return old
        self._active[bundle_id] = version
        _set_or_clear(self._previous, bundle_id, old)
        self._bump()
        return old

    async def deactivate(self, bundle_id: str) -> None:
        old = self._active.pop(check_id(bundle_id, "bundle id"), None)
        if old is not None:
            self._previous[bundle_id] = old
            self._bump()

    async def active(self) -> dict[str, int]:
        return dict(self._active)

    async def previous(self, bundle_id: str) -> int | None:
        return self._previous.get(check_id(bundle_id, "bundle id"))

    async def delete(self, bundle_id: str, version: int | None = None) -> bool:
        versions = self._versions.get(check_id(bundle_id, "bundle id"))
        if not versions or (version is not None and version not in versions):
            return False
        doomed = list(versions) if version is None else [version]
        for gone in doomed:
            del versions[gone]
            for pointer in (self._active, self._previous):
                if pointer.get(bundle_id) == gone:
                    del pointer[bundle_id]
        if not versions:
            del self._versions[bundle_id]
        self._bump()
        return True

    async def generation(self) -> int:
        return self._generation

    async def watch(self, *, poll_s: float = 0.5) -> AsyncIterator[int]:
        check_poll(poll_s)
        last: int | None = None
        while True:
            changed = self._changed
            if self._generation != last:
                last = self._generation
                yield last
                continue
            await changed.wait()


def _set_or_clear(mapping: dict[str, int], key: str, value: int | None) -> None:
    if value is None:
        mapping.pop(key, None)
    else:
        mapping[key] = value


# ---- push -----------------------------------------------------------------------------------------


class _Closed:
    """Queue item that wakes a subscriber blocked on an empty queue when it is closed."""


_CLOSED = _Closed()


class FanoutSubscription:
    """One local subscriber of a vehicle's pushes: a bounded queue filled by ``LocalFanout``."""

    def __init__(self, fanout: "LocalFanout", vehicle_id: str, queue_size: int) -> None:
        self.vehicle_id = vehicle_id
        self._fanout = fanout
        self._queue: asyncio.Queue[dict[str, Any] | _Closed] = asyncio.Queue(maxsize=queue_size)
        self._closed = False
        self._dropped = False

    def _offer(self, message: dict[str, Any]) -> bool:
        """Queue ``message`` unless the queue is full; False means this subscriber must be dropped."""
        try:
            self._queue.put_nowait(message)
        except asyncio.QueueFull:
            self._dropped = True
            return False
        return True

    def __aiter__(self) -> "FanoutSubscription":
        return self

    async def __anext__(self) -> dict[str, Any]:
        # A dropped subscriber learns it at once rather than after reading a backlog of stale plans.
        if self._dropped:
            raise SubscriptionDroppedError(
                f"push subscription of vehicle {self.vehicle_id!r} was dropped: it fell "
                f"{self._queue.maxsize} messages behind; reconnect to receive new plans"
            )
        if self._closed:
            raise StopAsyncIteration
        item = await self._queue.get()
        if isinstance(item, _Closed) or self._closed:
            raise StopAsyncIteration
        return item

    async def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._fanout._remove(self)
        # Wake a reader waiting on an empty queue; a full queue has no reader waiting on it.
        try:
            self._queue.put_nowait(_CLOSED)
        except asyncio.QueueFull:
            pass

    async def __aenter__(self) -> "FanoutSubscription":
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()


class LocalFanout:
    """This process's push subscribers, by vehicle; delivery never blocks the caller."""

    def __init__(self, *, queue_size: int = DEFAULT_PUSH_QUEUE_SIZE) -> None:
        if queue_size < 1:
            raise ValueError(f"push queue size must be at least 1, got {queue_size}")
        self.queue_size = queue_size
        self._subscribers: dict[str, set[FanoutSubscription]] = {}
        self.dropped_total = 0

    def subscribe(self, vehicle_id: str) -> FanoutSubscription:
        subscription = FanoutSubscription(self, check_id(vehicle_id, "vehicle id"), self.queue_size)
        self._subscribers.setdefault(vehicle_id, set()).add(subscription)
        return subscription

    def deliver(self, vehicle_id: str, message: dict[str, Any]) -> int:
        """Hand ``message`` to every subscriber of ``vehicle_id``; returns how many took it."""
        delivered = 0
        for subscription in list(self._subscribers.get(vehicle_id, ())):
            if subscription._offer(message):
                delivered += 1
            else:
                self.dropped_total += 1
                self._remove(subscription)
        return delivered

    def subscriber_count(self, vehicle_id: str | None = None) -> int:
        if vehicle_id is not None:
            return len(self._subscribers.get(vehicle_id, ()))
        return sum(len(group) for group in self._subscribers.values())

    def _remove(self, subscription: FanoutSubscription) -> None:
        group = self._subscribers.get(subscription.vehicle_id)
        if group is None:
            return
        group.discard(subscription)
        if not group:
            del self._subscribers[subscription.vehicle_id]

    async def close_all(self) -> None:
        """End every subscription (at shutdown): their iterators stop."""
        for group in list(self._subscribers.values()):
            for subscription in list(group):
                await subscription.close()


class LocalFanoutHub:
    """What both push hubs share: this worker's subscribers, held in a ``LocalFanout``."""

    def __init__(self, *, queue_size: int = DEFAULT_PUSH_QUEUE_SIZE) -> None:
        self._fanout = LocalFanout(queue_size=queue_size)

    def subscribe(self, vehicle_id: str) -> FanoutSubscription:
        return self._fanout.subscribe(vehicle_id)

    def subscriber_count(self, vehicle_id: str | None = None) -> int:
        return self._fanout.subscriber_count(vehicle_id)

    @property
    def dropped_total(self) -> int:
        return self._fanout.dropped_total


class MemoryPushHub(LocalFanoutHub):
    """Push fan-out inside one process (embedded mode has exactly one worker)."""

    async def publish(self, vehicle_id: str, message: dict[str, Any]) -> None:
        check_id(vehicle_id, "vehicle id")
        # Through JSON like Redis, so a message that would fail there fails here too, and no
        # subscriber shares objects with the publisher.
        decoded = json.loads(encode_json(message, f"push message for vehicle {vehicle_id!r}"))
        self._fanout.deliver(vehicle_id, decoded)

    async def close(self) -> None:
        await self._fanout.close_all()
