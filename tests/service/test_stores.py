"""The service stores' contract, run against both backends (memory, and Redis on a real
redis-server), plus what only Redis has: several workers on one server, an unreachable server,
and a server killed with -9 and restarted on its append-only file."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import hashlib
import math
import signal
import time
import uuid
from collections.abc import AsyncIterator, Awaitable, Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from models.keys import job_key, profiles_key, push_channel, push_channel_pattern, vehicle_of_push_channel
from service.stores import Stores, open_stores
from service.errors import BundleConflictError, StoreUnavailableError, SubscriptionDroppedError, UnknownBundleError
from service.stores.base import BundleRecord, BundleRegistry, JobRecord, JobStore, ProfileRecord, TripRecord, VehicleOwner
from service.stores.memory import MemoryJobStore, MemoryTripStore
from service.stores.redis import BACKOFF_CAP_S, RETRIES
from tests.conftest import PersistentRedis, free_port

pytestmark = pytest.mark.anyio

TIMEOUT_S = 0.5
#: A bound far above what the behaviour under test takes (milliseconds) and far below the wait a
#: regression would cause (a poll period or a socket timeout set to an hour or half a minute), so no
#: test depends on how fast a loaded machine schedules it.
GENEROUS_S = 5.0
#: A poll period no test outlasts: a watch using it can only learn of a change from an announcement.
NEVER_S = 3600.0
OpenStores = Callable[..., Awaitable[Stores]]


@pytest.fixture
def anyio_backend() -> str:
    # The stores are built on asyncio primitives (queues, events, redis.asyncio).
    return "asyncio"


def fresh_namespace() -> str:
    return f"test-{uuid.uuid4().hex[:12]}"


@pytest.fixture(params=["memory", pytest.param("redis", marks=pytest.mark.redis)])
async def open_test_stores(request: pytest.FixtureRequest) -> AsyncIterator[OpenStores]:
    """Opens stores of the parametrised backend in a fresh namespace; closes them afterwards."""
    url = None if request.param == "memory" else request.getfixturevalue("redis_url")
    namespace = fresh_namespace()
    opened: list[Stores] = []

    async def open_one(**options: Any) -> Stores:
        stores = await open_stores(url, namespace=namespace, timeout_s=TIMEOUT_S, **options)
        opened.append(stores)
        return stores

    yield open_one
    for stores in opened:
        await stores.close()


@pytest.fixture
async def stores(open_test_stores: OpenStores) -> Stores:
    return await open_test_stores()


def archive_bytes(seed: int, size: int = 50_000) -> bytes:
    # Every byte value, so a backend that mangles binary data (decoding, NUL) is caught.
    return (bytes(range(256)) * (size // 256 + 1))[seed % 256 : seed % 256 + size]


def make_record(bundle_id: str, version: int, archive: bytes, *, uploaded_at: float = 1_700_000_000.0) -> BundleRecord:
    return BundleRecord(
        bundle_id=bundle_id,
        version=version,
        manifest={"id": bundle_id, "version": version, "kind": "preference", "k": 4, "priorities": ["lanes"]},
        sha256=hashlib.sha256(archive).hexdigest(),
        uploaded_at=uploaded_at,
    )


async def add_bundle(registry: BundleRegistry, bundle_id: str, version: int) -> tuple[BundleRecord, bytes]:
    archive = archive_bytes(version)
    record = make_record(bundle_id, version, archive)
    await registry.add(record, archive)
    return record, archive


# ---- profiles and trips -------------------------------------------------------------------------


async def test_profile_round_trip_copy_overwrite_and_delete(stores: Stores) -> None:
    profile = ProfileRecord("driver-1", explicit={"road_type": "straight", "lanes": "two"}, derived={"confidence": [0.8, 0.6]}, updated_at=2.5)
    assert await stores.profiles.get("driver-1") is None

    await stores.profiles.put("driver-1", profile)
    stored = await stores.profiles.get("driver-1")
    assert stored == profile
    stored.derived["confidence"].append(1.0)  # a returned record is the caller's own copy
    assert await stores.profiles.get("driver-1") == profile

    await stores.profiles.put("driver-1", ProfileRecord("driver-1"))
    assert await stores.profiles.get("driver-1") == ProfileRecord("driver-1")
    assert await stores.profiles.get("driver-2") is None

    assert await stores.profiles.delete("driver-1") is True
    assert await stores.profiles.delete("driver-1") is False
    assert await stores.profiles.get("driver-1") is None


async def test_non_json_values_are_refused_and_nothing_is_stored(stores: Stores) -> None:
    with pytest.raises(ValueError, match="profile of driver 'd'.*strict JSON"):
        await stores.profiles.put("d", ProfileRecord("d", derived={"weight": float("nan")}))
    with pytest.raises(ValueError, match="trip of vehicle 'v'"):
        await stores.trips.put("v", TripRecord("v", 1, ("a",), edge_times=(math.nan,)))
    with pytest.raises(ValueError, match="push message"):
        await stores.push.publish("v", {"eta": float("inf")})
    with pytest.raises(ValueError, match="driver id must be a non-empty string"):
        await stores.profiles.put("", ProfileRecord(""))
    assert await stores.profiles.get("d") is None
    assert await stores.trips.get("v") is None


def trip_of(plan_id: int, edge: str, vehicle_id: str = "veh-1") -> TripRecord:
    return TripRecord(vehicle_id, plan_id, (edge,))


async def test_trip_round_trip_and_plan_ids_outlive_trips(stores: Stores) -> None:
    trip = TripRecord("veh-1", 1, ("e1", "e2"), edge_times=(3.5, 4.0), driver_id="driver-1", destination="j9", reason="initial", model="g@1", planned_seq=7, updated_at=1.5)
    await stores.trips.put("veh-1", trip)
    assert await stores.trips.get("veh-1") == trip
    assert [await stores.trips.next_plan_id("veh-1") for _ in range(3)] == [1, 2, 3]
    assert await stores.trips.next_plan_id("veh-2") == 1

    assert await stores.trips.delete("veh-1") is True
    assert await stores.trips.delete("veh-1") is False
    assert await stores.trips.get("veh-1") is None
    assert await stores.trips.next_plan_id("veh-1") == 4


async def test_a_trip_is_never_replaced_by_an_older_plan(stores: Stores) -> None:
    trips = stores.trips
    newer = trip_of(5, "e2")
    assert await trips.put("veh-1", newer) is True
    assert await trips.put("veh-1", trip_of(4, "e1")) is False  # the slower writer's older plan
    assert await trips.get("veh-1") == newer
    again = TripRecord("veh-1", 5, ("e2",), reason="retried")
    assert await trips.put("veh-1", again) is True  # the same plan id: a retried write replaces
    assert await trips.put("veh-1", trip_of(6, "e3")) is True
    assert (await trips.get("veh-1")).plan_id == 6
    for bad in (None, True, "7", 7.5, -1):
        with pytest.raises(ValueError, match="trip of vehicle 'veh-1' needs an integer plan_id"):
            await trips.put("veh-1", TripRecord("veh-1", bad, ("e1",)))  # type: ignore[arg-type]
    assert (await trips.get("veh-1")).plan_id == 6
    # A deleted trip is no reference any more: the vehicle's next trip may carry any id.
    assert await trips.delete("veh-1") is True
    assert await trips.put("veh-1", trip_of(1, "e1")) is True


async def test_concurrent_trip_writes_keep_the_highest_plan(open_test_stores: OpenStores) -> None:
    # Two workers of one node (on Redis; two handles on the one memory store otherwise).
    worker_a = await open_test_stores()
    worker_b = worker_a if worker_a.backend == "memory" else await open_test_stores()
    order = [3, 9, 1, 7, 5, 8, 2, 6, 4]
    outcomes = await asyncio.gather(*(
        (worker_a if n % 2 else worker_b).trips.put("veh-1", trip_of(n, f"e{n}")) for n in order
    ))
    # Whatever order the writes reached the store in, the highest plan is the trip, and was stored.
    assert (await worker_a.trips.get("veh-1")) == trip_of(9, "e9")
    assert (await worker_b.trips.get("veh-1")) == trip_of(9, "e9")
    assert outcomes[order.index(9)] is True


async def test_trips_and_plan_ids_expire_after_their_last_plan_and_an_arrival_shortens_a_trip(open_test_stores: OpenStores) -> None:
    stores = await open_test_stores(trip_ttl_s=2)
    if stores.backend == "memory":
        now = [1_000.0]
        trips: Any = MemoryTripStore(trip_ttl_s=2, clock=lambda: now[0])

        async def elapse(seconds: float) -> None:
            now[0] += seconds
    else:
        trips, elapse = stores.trips, asyncio.sleep  # Redis expires on its own clock
    assert await trips.next_plan_id("veh-1") == 1
    assert await trips.put("veh-1", trip_of(1, "e1")) is True
    assert await trips.put("veh-2", trip_of(1, "e2", "veh-2")) is True
    await trips.retire("veh-2", 1)  # arrived: kept a second
    await trips.retire("veh-1", 3600)  # never lengthens a trip
    await elapse(1.3)
    assert await trips.get("veh-2") is None
    assert (await trips.get("veh-1")).edges == ("e1",)
    await elapse(1.0)
    assert await trips.get("veh-1") is None  # idle past trip_ttl_s: gone, and so is its counter
    assert await trips.next_plan_id("veh-1") == 1


# ---- vehicle owners -----------------------------------------------------------------------------

ALICE_OWNER = VehicleOwner(key_id="a" * 32, driver_id="alice")
OTHER_OWNER = VehicleOwner(key_id="b" * 32, driver_id=None)


async def test_the_first_claim_of_a_vehicle_wins_across_workers(open_test_stores: OpenStores) -> None:
    worker_a = await open_test_stores()
    worker_b = worker_a if worker_a.backend == "memory" else await open_test_stores()
    assert await worker_a.trips.owner("veh-1", DAY_S) is None
    claims = await asyncio.gather(*(
        (worker_a if n % 2 else worker_b).trips.claim("veh-1", ALICE_OWNER if n == 0 else OTHER_OWNER, DAY_S) for n in range(6)
    ))
    # Whoever came first, every claim answers the same owner, one of the claimants, and one claim registered it.
    assert len({owner for owner, _ in claims}) == 1 and claims[0][0] in (ALICE_OWNER, OTHER_OWNER)
    assert sum(fresh for _, fresh in claims) == 1
    assert await worker_b.trips.owner("veh-1", None) == claims[0][0]


async def test_a_claim_that_registers_an_id_deletes_the_former_owners_trip(stores: Stores) -> None:
    trips = stores.trips
    await trips.put("veh-2", TripRecord("veh-2", 4, ("e1",), driver_id="alice"))  # left by a former owner
    assert await trips.claim("veh-2", OTHER_OWNER, DAY_S) == (OTHER_OWNER, True)
    assert await trips.get("veh-2") is None
    await trips.put("veh-2", trip_of(1, "e2", "veh-2"))  # the new owner's first trip; any plan id
    assert await trips.claim("veh-2", OTHER_OWNER, DAY_S) == (OTHER_OWNER, False)
    assert await trips.claim("veh-2", ALICE_OWNER, DAY_S) == (OTHER_OWNER, False)
    assert (await trips.get("veh-2")).edges == ("e2",)  # a claim that registers nothing deletes nothing
    assert await trips.next_plan_id("veh-2") >= 1
    # Released: owner and trip are gone, and the next claim registers the id afresh.
    assert await trips.release("veh-2") is True and await trips.release("veh-2") is False
    assert await trips.owner("veh-2", None) is None and await trips.get("veh-2") is None
    assert await trips.claim("veh-2", ALICE_OWNER, DAY_S) == (ALICE_OWNER, True)


async def test_an_owner_nobody_uses_expires_and_the_id_is_free_again(trips_and_elapse: tuple[Any, Elapse]) -> None:
    trips, elapse = trips_and_elapse
    assert await trips.claim("veh-1", ALICE_OWNER, 1) == (ALICE_OWNER, True)
    assert await trips.claim("veh-9", ALICE_OWNER, 2) == (ALICE_OWNER, True)
    assert await trips.claim("veh-1", OTHER_OWNER, DAY_S) == (ALICE_OWNER, False)  # a rival's try renews nothing
    await elapse(0.6)
    assert await trips.owner("veh-9", 2) == ALICE_OWNER  # a read with a ttl renews the lifetime (2 s from now)
    assert await trips.owner("veh-1", None) == ALICE_OWNER  # a read without one does not
    await elapse(0.8)
    assert await trips.owner("veh-1", None) is None
    assert await trips.claim("veh-1", OTHER_OWNER, DAY_S) == (OTHER_OWNER, True)
    assert await trips.owner("veh-9", None) == ALICE_OWNER  # 1.4 s after its first claim, renewed at 0.6 s
    with pytest.raises(ValueError, match="a ttl must be"):
        await trips.claim("veh-3", ALICE_OWNER, 0)
    with pytest.raises(ValueError):
        await trips.claim("bad id", ALICE_OWNER, DAY_S)


# ---- jobs ---------------------------------------------------------------------------------------

Elapse = Callable[[float], Awaitable[None]]


@pytest.fixture
async def jobs_and_elapse(stores: Stores) -> tuple[JobStore, Elapse]:
    """This backend's job store and a way to let time pass for it: the memory store on a clock the
    test advances, Redis on its own clock (a real wait, as its expiry is the server's)."""
    if stores.backend == "memory":
        now = [1_000.0]

        async def advance(seconds: float) -> None:
            now[0] += seconds

        return MemoryJobStore(clock=lambda: now[0]), advance
    return stores.jobs, asyncio.sleep


@pytest.fixture
async def trips_and_elapse(stores: Stores) -> tuple[Any, Elapse]:
    """This backend's trip store and a way to let time pass for it, as ``jobs_and_elapse``."""
    if stores.backend == "memory":
        now = [1_000.0]

        async def advance(seconds: float) -> None:
            now[0] += seconds

        return MemoryTripStore(clock=lambda: now[0]), advance
    return stores.trips, asyncio.sleep


JOB_ID = "0123456789abcdef0123456789abcdef"
DAY_S = 86_400.0


def job_of(job_id: str, status: str = "pending", created_at: float = 1.0) -> JobRecord:
    return JobRecord(job_id, "alice", status, created_at)  # type: ignore[arg-type]


async def test_job_round_trip_copy_overwrite_and_unknown_ids(stores: Stores) -> None:
    jobs = stores.jobs
    assert await jobs.get(JOB_ID) is None
    pending = JobRecord(JOB_ID, "alice", "pending", 1_700_000_000.5)
    await jobs.put(JOB_ID, pending, DAY_S)
    stored = await jobs.get(JOB_ID)
    assert stored == pending

    done = dataclasses.replace(pending, status="done", report={"total_rows": 3}, profile={"derived": {"records": 3}})
    await jobs.put(JOB_ID, done, DAY_S)
    stored = await jobs.get(JOB_ID)
    stored.report["total_rows"] = 4  # a returned record is the caller's own copy
    assert await jobs.get(JOB_ID) == done
    assert await jobs.get("f" * 32) is None
    # Jobs are not profiles: a driver named like a job id has no job, and the reverse.
    assert await stores.profiles.get(JOB_ID) is None


async def test_job_records_expire_after_their_ttl(jobs_and_elapse: tuple[JobStore, Elapse]) -> None:
    jobs, elapse = jobs_and_elapse
    short, long = "a" * 32, "b" * 32
    await jobs.put(short, job_of(short, "done"), 1)
    await jobs.put(long, job_of(long, "running"), DAY_S)
    assert await jobs.get(short) == job_of(short, "done")
    await elapse(1.2)
    assert await jobs.get(short) is None  # gone, like an id never stored
    assert await jobs.get(long) == job_of(long, "running")
    # A new write of an expired job stores it again, with a lifetime of its own.
    await jobs.put(short, job_of(short, "failed"), DAY_S)
    assert await jobs.get(short) == job_of(short, "failed")


async def test_bad_job_ids_ttls_and_records_are_refused_and_nothing_is_stored(stores: Stores) -> None:
    jobs = stores.jobs
    for bad in ("", "a:b", "a b", "a\tb", "a\n"):
        with pytest.raises(ValueError, match="job id"):
            await jobs.put(bad, job_of(bad), DAY_S)
        with pytest.raises(ValueError, match="job id"):
            await jobs.get(bad)
    for ttl in (0, -1.0, float("nan"), float("inf"), True):
        with pytest.raises(ValueError, match="a ttl must be"):
            await jobs.put(JOB_ID, job_of(JOB_ID), ttl)
    with pytest.raises(ValueError, match=f"record of job '{JOB_ID}'.*strict JSON"):
        await jobs.put(JOB_ID, JobRecord(JOB_ID, "alice", "pending", float("nan")), DAY_S)
    assert await jobs.get(JOB_ID) is None


async def test_memory_job_store_rounds_ttls_up_and_prunes_expired_records_on_put() -> None:
    now = [0.0]
    jobs = MemoryJobStore(clock=lambda: now[0])
    for n in range(50):
        await jobs.put(f"old{n}", job_of(f"old{n}", created_at=n), 1)
    await jobs.put("fraction", job_of("fraction", created_at=-1), 0.2)  # whole seconds, rounded up, as on Redis (EX)
    await jobs.put("kept", job_of("kept", created_at=1), 1)
    await jobs.put("kept", job_of("kept", created_at=2), 10)  # the rewrite's lifetime counts, not the first one's
    now[0] = 0.5
    assert await jobs.get("fraction") == job_of("fraction", created_at=-1)
    now[0] = 1.0
    assert await jobs.get("fraction") is None and await jobs.get("old0") is None
    assert len(jobs) == 52  # hidden at once, freed on the next put
    await jobs.put("new", job_of("new", created_at=3), 1)
    assert len(jobs) == 2
    assert await jobs.get("kept") == job_of("kept", created_at=2) and await jobs.get("new") == job_of("new", created_at=3)
    now[0] = 10.0
    await jobs.put("newer", job_of("newer", created_at=4), 1)
    assert len(jobs) == 1 and await jobs.get("kept") is None


@contextlib.asynccontextmanager
async def redis_and_stores(redis_url: str) -> AsyncIterator[tuple[Any, Stores, str]]:
    """A raw client of the test's redis-server, and stores on a fresh namespace of it."""
    import redis.asyncio as aioredis

    namespace = fresh_namespace()
    client = aioredis.Redis.from_url(redis_url)
    try:
        async with await open_stores(redis_url, namespace=namespace, timeout_s=TIMEOUT_S) as stores:
            yield client, stores, namespace
    finally:
        await client.aclose()


@pytest.mark.redis
async def test_redis_keeps_each_job_in_a_key_of_its_own_with_its_expiry(redis_url: str) -> None:
    async with redis_and_stores(redis_url) as (client, stores, namespace):
        await stores.jobs.put(JOB_ID, job_of(JOB_ID), 3_600.5)
        ttl = await client.ttl(job_key(JOB_ID, namespace))
        assert 3_590 < ttl <= 3_601  # rounded up to whole seconds
        assert await client.exists(profiles_key(namespace)) == 0  # nothing in the profile hash


# ---- bundle registry ----------------------------------------------------------------------------


async def test_bundle_add_conflict_list_get_and_archive(stores: Stores) -> None:
    registry = stores.registry
    assert await registry.list() == []
    assert await registry.get("dpm") is None
    assert await registry.generation() == 0

    first, first_archive = await add_bundle(registry, "dpm", 1)
    second, second_archive = await add_bundle(registry, "dpm", 2)
    generic, _ = await add_bundle(registry, "generic", 1)
    assert await registry.generation() == 3

    other_archive = archive_bytes(99)
    with pytest.raises(BundleConflictError, match="dpm@1 is already in the registry"):
        await registry.add(make_record("dpm", 1, other_archive, uploaded_at=1_800_000_000.0), other_archive)
    # The same record again (a retried write) is no conflict and no change.
    await registry.add(first, first_archive)
    assert await registry.generation() == 3

    assert await registry.list() == [first, second, generic]
    assert await registry.get("dpm", 1) == first
    assert await registry.get("dpm") == second  # nothing active: the newest
    assert await registry.get("dpm", 3) is None
    assert await registry.archive("dpm", 1) == first_archive
    assert await registry.archive("dpm", 2) == second_archive
    assert await registry.archive("dpm", 3) is None
    assert await registry.active() == {}


async def test_bundle_add_refuses_an_archive_that_is_not_the_records(stores: Stores) -> None:
    archive = archive_bytes(1)
    record = make_record("dpm", 1, archive)
    with pytest.raises(ValueError, match="has sha256 .* but its record says"):
        await stores.registry.add(record, archive + b"x")
    with pytest.raises(ValueError, match="version must be an integer >= 1"):
        await stores.registry.add(make_record("dpm", 0, archive), archive)
    with pytest.raises(ValueError, match="must not contain"):
        await stores.registry.add(make_record("dpm@2", 1, archive), archive)
    assert await stores.registry.list() == []
    assert await stores.registry.generation() == 0


async def test_activate_returns_previous_and_rollback_restores_it(stores: Stores) -> None:
    registry = stores.registry
    first, _ = await add_bundle(registry, "dpm", 1)
    second, _ = await add_bundle(registry, "dpm", 2)
    await add_bundle(registry, "generic", 1)

    assert await registry.activate("dpm", 1) is None
    assert await registry.activate("generic", 1) is None
    assert await registry.get("dpm") == first  # the active one, though not the newest
    assert await registry.activate("dpm", 2) == 1
    assert await registry.active() == {"dpm": 2, "generic": 1}
    assert await registry.previous("dpm") == 1
    assert await registry.get("dpm") == second

    # Rollback: activate the previous version; the one rolled back from becomes previous.
    assert await registry.activate("dpm", await registry.previous("dpm")) == 2
    assert await registry.active() == {"dpm": 1, "generic": 1}
    assert await registry.previous("dpm") == 2

    generation = await registry.generation()
    assert await registry.activate("dpm", 1) == 1  # already active: no change
    assert await registry.generation() == generation
    assert await registry.previous("dpm") == 2

    with pytest.raises(UnknownBundleError, match="no bundle dpm@7 in the registry"):
        await registry.activate("dpm", 7)
    assert await registry.active() == {"dpm": 1, "generic": 1}

    await registry.deactivate("dpm")
    assert await registry.active() == {"generic": 1}
    assert await registry.previous("dpm") == 1
    generation = await registry.generation()
    await registry.deactivate("dpm")  # nothing active: no change
    assert await registry.generation() == generation


async def test_delete_active_version_deactivates_it(stores: Stores) -> None:
    registry = stores.registry
    first, _ = await add_bundle(registry, "dpm", 1)
    await add_bundle(registry, "dpm", 2)
    await add_bundle(registry, "generic", 1)
    await registry.activate("dpm", 1)
    await registry.activate("dpm", 2)

    assert await registry.delete("dpm", 2) is True
    assert await registry.active() == {}
    assert await registry.previous("dpm") == 1
    assert await registry.get("dpm", 2) is None
    assert await registry.archive("dpm", 2) is None
    assert await registry.get("dpm") == first
    assert await registry.delete("dpm", 2) is False

    await registry.activate("dpm", 1)
    assert await registry.delete("dpm") is True  # every version of the id
    assert await registry.active() == {}
    assert await registry.previous("dpm") is None
    assert await registry.get("dpm") is None
    assert [record.ref for record in await registry.list()] == ["generic@1"]
    assert await registry.delete("dpm") is False
    # The id can be uploaded again from scratch.
    await add_bundle(registry, "dpm", 1)
    assert await registry.activate("dpm", 1) is None


async def test_generation_grows_on_each_change_and_its_announcement_wakes_a_waiting_watcher(stores: Stores) -> None:
    registry = stores.registry
    # Polling once an hour, the watch can only see a change within the test through its announcement.
    watch = registry.watch(poll_s=NEVER_S)
    try:
        assert await asyncio.wait_for(anext(watch), GENEROUS_S) == 0
        changes: list[Callable[[], Awaitable[object]]] = [
            lambda: add_bundle(registry, "dpm", 1),
            lambda: add_bundle(registry, "dpm", 2),
            lambda: registry.activate("dpm", 1),
            lambda: registry.activate("dpm", 2),
            lambda: registry.deactivate("dpm"),
            lambda: registry.delete("dpm", 1),
            lambda: registry.delete("dpm"),
        ]
        for expected, change in enumerate(changes, start=1):
            waiting = asyncio.create_task(anext(watch))
            await asyncio.sleep(0.1)  # the watcher is now blocked, waiting for news
            assert not waiting.done()
            await change()
            assert await asyncio.wait_for(waiting, GENEROUS_S) == expected
            assert await registry.generation() == expected
    finally:
        await watch.aclose()


# ---- push -----------------------------------------------------------------------------------------


async def receive(subscription: Any, count: int, timeout: float = 2.0) -> list[dict[str, Any]]:
    received: list[dict[str, Any]] = []
    async with asyncio.timeout(timeout):
        async for message in subscription:
            received.append(message)
            if len(received) == count:
                break
    return received


async def test_push_fans_out_to_every_subscriber_of_the_vehicle(stores: Stores) -> None:
    push = stores.push
    async with push.subscribe("veh-1") as first, push.subscribe("veh-1") as second, push.subscribe("veh-2") as other:
        assert push.subscriber_count("veh-1") == 2
        assert push.subscriber_count() == 3
        plans = [{"plan_id": n, "reason": "deviation", "edges": ["e1", f"e{n}"]} for n in (1, 2)]
        for plan in plans:
            await push.publish("veh-1", plan)
        await push.publish("veh-2", {"plan_id": 9})
        assert await receive(first, 2) == plans
        assert await receive(second, 2) == plans
        assert await receive(other, 1) == [{"plan_id": 9}]
    assert push.subscriber_count() == 0


async def test_slow_consumer_is_dropped_without_blocking_the_publisher(open_test_stores: OpenStores) -> None:
    stores = await open_test_stores(push_queue_size=4)
    push = stores.push
    prompt = push.subscribe("veh-1")
    stuck = push.subscribe("veh-1")
    prompt_reader = asyncio.create_task(receive(prompt, 12, timeout=GENEROUS_S))

    async def publish_all() -> None:
        for plan_id in range(1, 13):
            await push.publish("veh-1", {"plan_id": plan_id})
            await asyncio.sleep(0.005)  # a real publisher does I/O between plans; the prompt reader keeps up

    # The stuck subscriber never reads: a publisher that waited for it would never finish.
    await asyncio.wait_for(publish_all(), GENEROUS_S)

    assert [message["plan_id"] for message in await prompt_reader] == list(range(1, 13))
    assert push.dropped_total == 1
    assert push.subscriber_count("veh-1") == 1
    with pytest.raises(SubscriptionDroppedError, match="'veh-1' was dropped: it fell 4 messages behind"):
        await anext(aiter(stuck))
    await stuck.close()  # closing a dropped subscription is harmless
    await prompt.close()
    assert push.subscriber_count() == 0


async def test_closing_a_subscription_frees_it_and_ends_its_reader(stores: Stores) -> None:
    push = stores.push
    tasks_before = asyncio.all_tasks()
    subscription = push.subscribe("veh-1")
    reader = asyncio.create_task(receive(subscription, 1, timeout=5.0))
    await asyncio.sleep(0.05)
    assert not reader.done()
    assert push.subscriber_count("veh-1") == 1

    await subscription.close()
    assert await asyncio.wait_for(reader, 1.0) == []  # iteration ended instead of waiting on
    assert push.subscriber_count() == 0
    assert asyncio.all_tasks() == tasks_before
    await push.publish("veh-1", {"plan_id": 1})  # nobody listens: nothing queued anywhere
    assert push.subscriber_count() == 0

    still_open = push.subscribe("veh-2")
    await stores.close()  # closing the stores ends subscriptions still open, and the Redis listener
    assert await receive(still_open, 1, timeout=1.0) == []
    assert push.subscriber_count() == 0
    assert not [task for task in asyncio.all_tasks() if task.get_name().startswith("push-listener")]


# ---- Redis: several workers, keys, failures ----------------------------------------------------


@pytest.mark.redis
async def test_plan_ids_strictly_increase_across_two_workers(redis_url: str) -> None:
    namespace = fresh_namespace()
    async with await open_stores(redis_url, namespace=namespace, timeout_s=TIMEOUT_S) as worker_a, \
            await open_stores(redis_url, namespace=namespace, timeout_s=TIMEOUT_S) as worker_b:
        sequential = []
        for _ in range(5):
            sequential.append(await worker_a.trips.next_plan_id("veh-1"))
            sequential.append(await worker_b.trips.next_plan_id("veh-1"))
        assert sequential == list(range(1, 11))
        concurrent = await asyncio.gather(*(
            worker.trips.next_plan_id("veh-1") for _ in range(20) for worker in (worker_a, worker_b)
        ))
        assert sorted(concurrent) == list(range(11, 51))


@pytest.mark.redis
async def test_workers_share_pushes_and_registry_changes(redis_url: str) -> None:
    namespace = fresh_namespace()
    async with await open_stores(redis_url, namespace=namespace, timeout_s=TIMEOUT_S) as worker_a, \
            await open_stores(redis_url, namespace=namespace, timeout_s=TIMEOUT_S) as worker_b, \
            await open_stores(redis_url, namespace=fresh_namespace(), timeout_s=TIMEOUT_S) as elsewhere:
        async with worker_b.push.subscribe("veh-1") as on_b, elsewhere.push.subscribe("veh-1") as other_namespace:
            await worker_a.push.publish("veh-1", {"plan_id": 1, "reason": "eta"})
            assert await receive(on_b, 1) == [{"plan_id": 1, "reason": "eta"}]
            with pytest.raises(TimeoutError):
                await receive(other_namespace, 1, timeout=0.2)

        watch = worker_b.registry.watch()
        try:
            assert await asyncio.wait_for(anext(watch), 1.0) == 0
            await add_bundle(worker_a.registry, "generic", 1)
            await worker_a.registry.activate("generic", 1)
            # Two changes may arrive as one: the watcher reports the newest generation.
            seen = await asyncio.wait_for(anext(watch), 1.0)
            if seen == 1:
                seen = await asyncio.wait_for(anext(watch), 1.0)
            assert seen == 2
            assert await worker_b.registry.active() == {"generic": 1}
        finally:
            await watch.aclose()


def test_push_channel_names_round_trip_and_patterns_escape_globs() -> None:
    channel = push_channel("veh:1", "ns")
    assert channel == "edgeroute:ns:push:veh:1"
    assert vehicle_of_push_channel(channel, "ns") == "veh:1"
    assert push_channel_pattern("a*b") == "edgeroute:a\\*b:push:*"
    with pytest.raises(ValueError, match="not a push channel of namespace 'other'"):
        vehicle_of_push_channel(channel, "other")


def test_job_keys_are_one_per_job_in_the_namespace() -> None:
    assert job_key("0123abcd", "ns") == "edgeroute:ns:job:0123abcd"
    assert job_key("0123abcd", "ns") != job_key("0123abcd", "other")
    for bad in ("", "a:b", "a b", "a\n"):
        with pytest.raises(ValueError, match="job id"):
            job_key(bad, "ns")
    with pytest.raises(ValueError, match="bus namespace"):
        job_key("0123abcd", "a:b")


@pytest.mark.redis
async def test_unreachable_redis_fails_fast_with_one_line() -> None:
    url = f"redis://127.0.0.1:{free_port()}/0"  # nothing listens there
    started = time.monotonic()
    with pytest.raises(StoreUnavailableError) as caught:
        await open_stores(url, namespace="test", timeout_s=TIMEOUT_S)
    assert time.monotonic() - started < 3.0
    message = str(caught.value)
    assert "\n" not in message
    assert f"Redis at {url} is unavailable" in message and "REDIS_URL" in message

    with pytest.raises(StoreUnavailableError, match="bad Redis URL 'http://\\*\\*\\*@host:1'"):
        await open_stores("http://user:secret@host:1", namespace="test", timeout_s=TIMEOUT_S)
    with pytest.raises(ValueError, match="bus namespace 'a:b'"):
        await open_stores(None, namespace="a:b", timeout_s=TIMEOUT_S)


@pytest.fixture
def persistent_redis(tmp_path: Path) -> Iterator[PersistentRedis]:
    server = PersistentRedis(tmp_path)
    server.start()
    yield server
    server.kill()


@pytest.mark.redis
async def test_redis_killed_and_restarted_loses_nothing_and_stores_reconnect(persistent_redis: PersistentRedis) -> None:
    async with await open_stores(persistent_redis.url, namespace="restart", timeout_s=TIMEOUT_S) as stores:
        profiles = {f"driver-{n}": ProfileRecord(f"driver-{n}", derived={"preference": {"lanes": "two"}, "confidence": [n / 10]}) for n in range(5)}
        for driver_id, profile in profiles.items():
            await stores.profiles.put(driver_id, profile)
        first, first_archive = await add_bundle(stores.registry, "dpm", 1)
        second, second_archive = await add_bundle(stores.registry, "dpm", 2)
        await stores.registry.activate("dpm", 1)
        await stores.registry.activate("dpm", 2)
        await stores.trips.next_plan_id("veh-1")
        subscription = stores.push.subscribe("veh-1")
        watch = stores.registry.watch(poll_s=0.2)
        assert await asyncio.wait_for(anext(watch), 1.0) == 4
        waiting = asyncio.create_task(anext(watch))

        persistent_redis.kill()
        started = time.monotonic()
        with pytest.raises(StoreUnavailableError, match="is unavailable"):
            await stores.profiles.get("driver-1")
        with pytest.raises(StoreUnavailableError):
            await stores.push.publish("veh-1", {"plan_id": 2})
        assert time.monotonic() - started < 3.0

        persistent_redis.start()
        # The same Stores object, no reopening: the client reconnects by itself.
        for driver_id, profile in profiles.items():
            assert await stores.profiles.get(driver_id) == profile
        assert await stores.registry.list() == [first, second]
        assert await stores.registry.archive("dpm", 1) == first_archive
        assert await stores.registry.archive("dpm", 2) == second_archive
        assert await stores.registry.active() == {"dpm": 2}
        assert await stores.registry.previous("dpm") == 1
        assert await stores.registry.generation() == 4
        assert await stores.trips.next_plan_id("veh-1") == 2
        assert await stores.registry.activate("dpm", 1) == 2  # scripts are loaded again after the restart
        # The watcher rode out the outage and reports the change made after it.
        assert await asyncio.wait_for(waiting, 3.0) == 5
        await watch.aclose()

        # The push listener resubscribes on its own; pub/sub is at most once, so publish until
        # a message gets through (each has its own plan id).
        received: list[dict[str, Any]] = []
        deadline = time.monotonic() + 5.0
        plan_id = 2
        while not received and time.monotonic() < deadline:
            plan_id += 1
            await stores.push.publish("veh-1", {"plan_id": plan_id})
            try:
                received = await receive(subscription, 1, timeout=0.2)
            except TimeoutError:
                pass
        assert received and received[0]["plan_id"] <= plan_id, "push listener did not resubscribe within 5 s"
        await subscription.close()


@pytest.mark.redis
async def test_frozen_redis_times_out_in_bounded_time_then_recovers(persistent_redis: PersistentRedis) -> None:
    async with await open_stores(persistent_redis.url, namespace="frozen", timeout_s=TIMEOUT_S) as stores:
        await stores.profiles.put("driver-1", ProfileRecord("driver-1", explicit={"lanes": "two"}))
        assert persistent_redis.process is not None
        # SIGSTOP keeps the TCP connection open but nothing answers: only timeouts end the wait.
        persistent_redis.process.send_signal(signal.SIGSTOP)
        # service.stores.redis.connect documents its worst case: (RETRIES + 1) attempts of up to
        # two timeouts each, plus the backoff pauses. Only an unbounded wait outlasts three times that.
        worst_s = (RETRIES + 1) * 2 * TIMEOUT_S + RETRIES * BACKOFF_CAP_S
        try:
            started = time.monotonic()
            with pytest.raises(StoreUnavailableError, match="is unavailable"):
                await asyncio.wait_for(stores.profiles.get("driver-1"), 3 * worst_s)
            elapsed = time.monotonic() - started
        finally:
            persistent_redis.process.send_signal(signal.SIGCONT)
        assert elapsed >= TIMEOUT_S  # it did wait on the frozen server (not refused at once)
        assert await stores.profiles.get("driver-1") == ProfileRecord("driver-1", explicit={"lanes": "two"})
        await stores.ping()


async def _run_watch(registry: BundleRegistry, seen: list[int], poll_s: float = NEVER_S) -> None:
    # The way the app's registry watcher consumes it: a background task iterating until cancelled.
    # By default it polls once an hour, so a cancellation that waited for the poll would hang.
    async for generation in registry.watch(poll_s=poll_s):
        seen.append(generation)


async def _until_reported(seen: list[int]) -> None:
    """Wait (up to GENEROUS_S) for the watch to report the current generation: it then waits for news."""
    async with asyncio.timeout(GENEROUS_S):
        while not seen:
            await asyncio.sleep(0.01)


async def _cancel_within(task: asyncio.Task[None], bound_s: float = GENEROUS_S) -> None:
    """Cancel ``task``; fail unless it ends, cancelled, within ``bound_s`` (far below what waiting would take)."""
    task.cancel()
    done, _ = await asyncio.wait([task], timeout=bound_s)
    if not done:
        # Leave nothing running behind the failure; the task ends once the server answers again.
        pytest.fail(f"the watch task was still running {bound_s} s after its cancellation")
    assert task.cancelled()


async def test_a_cancelled_watch_task_ends_promptly(stores: Stores) -> None:
    seen: list[int] = []
    task = asyncio.create_task(_run_watch(stores.registry, seen))
    await _until_reported(seen)
    await asyncio.sleep(0.1)  # blocked waiting for news
    assert seen == [0]
    await _cancel_within(task)


@pytest.mark.redis
async def test_a_cancelled_watch_task_ends_promptly_while_redis_is_frozen(persistent_redis: PersistentRedis) -> None:
    # Socket timeouts of half a minute: a cancellation that waited for the frozen server to answer
    # (or for a read to time out) would take far longer than the bound it is given.
    frozen_timeout_s = 6 * GENEROUS_S
    async with await open_stores(persistent_redis.url, namespace="frozen-watch", timeout_s=frozen_timeout_s) as stores:
        assert persistent_redis.process is not None
        # Polling every 0.2 s: in get_message, then in the read of the generation that the frozen
        # server never answers (just sent, and long waiting).
        for wait_s in (0.1, 0.45, 0.9):
            seen: list[int] = []
            task = asyncio.create_task(_run_watch(stores.registry, seen, poll_s=0.2))
            await _until_reported(seen)  # from here on it polls
            persistent_redis.process.send_signal(signal.SIGSTOP)
            try:
                await asyncio.sleep(wait_s)
                await _cancel_within(task)
            finally:
                persistent_redis.process.send_signal(signal.SIGCONT)
        # The stores still work once the server runs again.
        assert await stores.registry.generation() == 0


@pytest.mark.redis
async def test_a_cancelled_watch_does_not_wait_for_a_pubsub_close_that_blocks(
    redis_url: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    # redis-py releases before 8 awaited the socket's wait_closed() in PubSub.aclose, which can
    # block for as long as the peer does not answer; pyproject allows those releases.
    import redis.asyncio.client

    released = asyncio.Event()
    real_aclose = redis.asyncio.client.PubSub.aclose

    async def blocking_aclose(pubsub: Any) -> None:
        await released.wait()
        await real_aclose(pubsub)

    monkeypatch.setattr(redis.asyncio.client.PubSub, "aclose", blocking_aclose)
    async with await open_stores(redis_url, namespace=fresh_namespace(), timeout_s=TIMEOUT_S) as stores:
        seen: list[int] = []
        task = asyncio.create_task(_run_watch(stores.registry, seen))
        await _until_reported(seen)
        assert seen == [0]
        try:
            await _cancel_within(task)  # the blocked close is never released before the bound
        finally:
            released.set()  # the close left behind finishes now, before the stores close
            await asyncio.sleep(0.05)


@pytest.mark.redis
async def test_a_redis_without_persistence_is_named_at_start_up(redis_url: str, persistent_redis: PersistentRedis) -> None:
    # The session's redis-server runs with --save "" and no AOF; the persistent one writes an AOF.
    volatile = await open_stores(redis_url, namespace=fresh_namespace(), timeout_s=TIMEOUT_S)
    try:
        warning = await volatile.durability_warning()
        assert warning is not None and "a restart loses every uploaded bundle" in warning and "--appendonly yes" in warning
    finally:
        await volatile.close()
    durable = await open_stores(persistent_redis.url, namespace=fresh_namespace(), timeout_s=TIMEOUT_S)
    try:
        assert await durable.durability_warning() is None
    finally:
        await durable.close()
    memory = await open_stores(None, namespace=fresh_namespace(), timeout_s=TIMEOUT_S)
    assert await memory.durability_warning() is None


async def test_an_owner_read_renews_only_for_the_key_that_holds_the_id(trips_and_elapse: tuple[Any, Elapse]) -> None:
    trips, elapse = trips_and_elapse
    await trips.claim("veh-5", ALICE_OWNER, 1)
    await trips.claim("veh-6", ALICE_OWNER, 1)
    assert await trips.owner("veh-5", DAY_S, renew_for=OTHER_OWNER.key_id) == ALICE_OWNER  # a rival's look
    assert await trips.owner("veh-6", DAY_S, renew_for=ALICE_OWNER.key_id) == ALICE_OWNER  # the owner's use
    await elapse(1.3)
    assert await trips.owner("veh-5", None) is None
    assert await trips.owner("veh-6", None) == ALICE_OWNER


async def test_a_stored_record_this_version_cannot_read_is_missing_not_an_error(caplog: pytest.LogCaptureFixture) -> None:
    trips = MemoryTripStore()
    trips._trips.put("veh-1", '{"plan_id": 1, "edges": ["e1"], "edge_times": [1.0, 2.0]}', 60)  # written by hand, broken
    trips._trips.put("veh-2", '{"plan_id": 2}', 60)  # no vehicle id or edges
    assert await trips.get("veh-1") is None and await trips.get("veh-2") is None
    assert "unreadable stored trip of vehicle 'veh-1'" in caplog.text
    await trips.put("veh-1", TripRecord("veh-1", 3, ("e1",)))
    assert (await trips.get("veh-1")).plan_id == 3
    # An unreadable record is no reference for the next write, whatever plan id it claims.
    for broken in ('{"plan_id": 99}', "not json", "[1, 2]", '{"plan_id": "9"}'):
        trips._trips.put("veh-3", broken, 60)
        assert await trips.put("veh-3", TripRecord("veh-3", 1, ("e1",))) is True
        assert (await trips.get("veh-3")).plan_id == 1


@pytest.mark.redis
async def test_redis_overwrites_a_stored_trip_it_cannot_read(redis_url: str) -> None:
    from models.keys import trip_key

    async with redis_and_stores(redis_url) as (client, stores, namespace):
        await client.set(trip_key("veh-1", namespace), '{"plan_id": 99}')
        assert await stores.trips.get("veh-1") is None
        assert await stores.trips.put("veh-1", TripRecord("veh-1", 1, ("e1",))) is True
        assert (await stores.trips.get("veh-1")).plan_id == 1


async def test_a_replacing_claim_displaces_another_owner_and_its_trip_in_one_step(stores: Stores) -> None:
    trips = stores.trips
    assert await trips.claim("veh-9", OTHER_OWNER, DAY_S) == (OTHER_OWNER, True)
    await trips.put("veh-9", trip_of(1, "e1", "veh-9"))
    assert await trips.claim("veh-9", ALICE_OWNER, DAY_S) == (OTHER_OWNER, False)  # without replace the first claim stands
    assert await trips.claim("veh-9", ALICE_OWNER, DAY_S, replace=True) == (ALICE_OWNER, True)
    assert await trips.get("veh-9") is None and await trips.owner("veh-9", None) == ALICE_OWNER
    await trips.put("veh-9", trip_of(2, "e2", "veh-9"))
    # Replacing itself changes nothing: two concurrent claims of the listed key keep the trip.
    claims = await asyncio.gather(*(trips.claim("veh-9", ALICE_OWNER, DAY_S, replace=True) for _ in range(3)))
    assert claims == [(ALICE_OWNER, False)] * 3 and (await trips.get("veh-9")).plan_id == 2
