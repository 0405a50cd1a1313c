"""Stores on a Redis server (edge-node mode): several workers and replicas share one state.

``connect`` bounds every call (explicit connect and socket timeouts, a capped-backoff ``Retry`` that
also reconnects after a server restart; see ``simulator_bridge/redis_client.py``); a failure that
remains is raised as ``StoreUnavailableError``. Layout (names in ``models.keys``): profiles and
trips are hashes of JSON strings (a trip is written by a script that keeps the higher plan id), plan
ids HINCRBY counters, each job a string key written with ``SET ... EX``. Every registry change is
one Lua script that makes the change, INCRs the generation and PUBLISHes it, so the three cannot be
separated, and a retried script finds its own work done. Push: each worker PSUBSCRIBEs once and fans
out through ``LocalFanout``; pub/sub is at most once (plan ids let a client notice a loss).
Design notes: docs/architecture.md#service-stores-redis
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
from collections.abc import AsyncIterator, Awaitable
from typing import Any, TypeVar

import redis.asyncio as aioredis
from redis.asyncio.retry import Retry
from redis.backoff import ExponentialBackoff
from redis.exceptions import ConnectionError as RedisConnectionError
from redis.exceptions import RedisError
from redis.exceptions import TimeoutError as RedisTimeoutError

from models.keys import (
    bundle_active_key,
    bundle_archives_key,
    bundle_channel,
    bundle_generation_key,
    bundle_previous_key,
    bundle_records_key,
    bundle_versions_key,
    job_key,
    plan_id_key,
    profiles_key,
    push_channel,
    push_channel_pattern,
    trip_key,
    vehicle_of_push_channel,
    vehicle_owner_key,
)
from service.cancellation import raise_if_cancelling
from service.errors import BundleConflictError, StoreUnavailableError, UnknownBundleError
from service.stores.base import (
    BundleRecord,
    JobRecord,
    ProfileRecord,
    TripRecord,
    VehicleOwner,
    check_id,
    decode_record,
    encode_json,
    ttl_seconds,
)
from service.stores.memory import DEFAULT_PUSH_QUEUE_SIZE, LocalFanoutHub, check_poll

log = logging.getLogger(__name__)

RETRIES = 2
"""New attempts after a connection error or timeout, before a call gives up."""
BACKOFF_BASE_S = 0.02
BACKOFF_CAP_S = 0.25
HEALTH_CHECK_INTERVAL_S = 10
"""A pooled connection idle longer than this is PINGed before use, so a dead one is replaced."""
RECONNECT_CAP_S = 1.0
"""Longest pause between reconnection attempts of the background listeners (watch, push)."""

T = TypeVar("T")

_BACKEND_ERRORS = (RedisError, OSError)  # OSError covers socket errors and the builtin TimeoutError


def describe_url(url: str) -> str:
    """``url`` without its password, for messages and logs."""
    if "@" in url:
        scheme, _, rest = url.partition("://")
        return f"{scheme}://***@{rest.rpartition('@')[2]}"
    return url


def unavailable(where: str, exc: BaseException) -> StoreUnavailableError:
    """The one-line error for a failed call to the Redis at ``where``."""
    text = str(exc).strip()
    reason = text.splitlines()[0] if text else type(exc).__name__
    return StoreUnavailableError(
        f"Redis at {where} is unavailable ({reason}); check that redis-server runs there and that REDIS_URL points at it"
    )


async def connect(url: str, *, timeout_s: float) -> aioredis.Redis:
    """A client for ``url`` whose every call is bounded by ``timeout_s`` per attempt; PINGed once.

    Worst case for one call is about ``(RETRIES + 1) * 2 * timeout_s`` plus the backoff pauses;
    a refused connection (nothing listening) fails within milliseconds.
    """
    if not timeout_s > 0:
        raise ValueError(f"Redis timeout must be positive, got {timeout_s!r}")
    retry = Retry(ExponentialBackoff(cap=BACKOFF_CAP_S, base=BACKOFF_BASE_S), RETRIES)
    try:
        client = aioredis.Redis.from_url(
            url,
            socket_timeout=timeout_s,
            socket_connect_timeout=timeout_s,
            health_check_interval=HEALTH_CHECK_INTERVAL_S,
            retry=retry,
            retry_on_error=[RedisConnectionError, RedisTimeoutError],
        )
    except ValueError as exc:
        raise StoreUnavailableError(f"bad Redis URL {describe_url(url)!r}: {exc}; use redis://HOST:PORT/DB") from None
    try:
        await client.ping()
    except _BACKEND_ERRORS as exc:
        await client.aclose()
        raise unavailable(describe_url(url), exc) from None
    return client


class RedisBackend:
    """A client, its namespace, and the translation of every failure into StoreUnavailableError."""

    def __init__(self, client: aioredis.Redis, namespace: str) -> None:
        self.client = client
        self.namespace = namespace
        kwargs = client.connection_pool.connection_kwargs
        self.where = f"redis://{kwargs.get('host', '?')}:{kwargs.get('port', '?')}/{kwargs.get('db', 0)}"

    async def call(self, awaitable: Awaitable[T]) -> T:
        try:
            return await awaitable
        except _BACKEND_ERRORS as exc:
            raise unavailable(self.where, exc) from None


def _text(value: bytes | str) -> str:
    return value.decode() if isinstance(value, bytes) else value


class RedisProfileStore:
    """Driver profiles in one hash (driver id -> JSON)."""

    def __init__(self, backend: RedisBackend) -> None:
        self._backend = backend
        self._key = profiles_key(backend.namespace)

    async def get(self, driver_id: str) -> ProfileRecord | None:
        text = await self._backend.call(self._backend.client.hget(self._key, check_id(driver_id, "driver id")))
        return None if text is None else decode_record(ProfileRecord, text, f"profile of driver {driver_id!r}")

    async def put(self, driver_id: str, profile: ProfileRecord) -> None:
        check_id(driver_id, "driver id")
        text = encode_json(profile.to_dict(), f"profile of driver {driver_id!r}")
        await self._backend.call(self._backend.client.hset(self._key, driver_id, text))

    async def delete(self, driver_id: str) -> bool:
        removed = await self._backend.call(self._backend.client.hdel(self._key, check_id(driver_id, "driver id")))
        return removed > 0


# KEYS: the trip key. ARGV: trip JSON, its plan id, ttl (s). Returns 1 when stored, 0 when the stored
# trip has a higher plan id (a newer plan won the race).
_PUT_TRIP_LUA = """
local existing = redis.call('GET', KEYS[1])
if existing then
  local ok, stored = pcall(cjson.decode, existing)
  if ok and type(stored) == 'table' and type(stored['plan_id']) == 'number' and stored['plan_id'] > tonumber(ARGV[2]) then
    return 0
  end
end
redis.call('SET', KEYS[1], ARGV[1], 'EX', ARGV[3])
return 1
"""


# KEYS: the vehicle's owner key, its trip key. ARGV: owner JSON, ttl (s), the claimant's key id,
# "1" to replace any other owner held. Returns {1 when this call registered the owner (and deleted
# the vehicle's trip) else 0, owner JSON}; the registration is renewed only for the key that holds it.
_CLAIM_LUA = """
local fresh = 0
if redis.call('SET', KEYS[1], ARGV[1], 'NX', 'EX', ARGV[2]) then
  fresh = 1
  redis.call('DEL', KEYS[2])
elseif ARGV[4] == '1' and redis.call('GET', KEYS[1]) ~= ARGV[1] then
  redis.call('SET', KEYS[1], ARGV[1], 'EX', ARGV[2])
  fresh = 1
  redis.call('DEL', KEYS[2])
end
local held = redis.call('GET', KEYS[1])
local ok, owner = pcall(cjson.decode, held)
if ok and type(owner) == 'table' and owner['key_id'] == ARGV[3] then
  redis.call('EXPIRE', KEYS[1], ARGV[2])
end
return {fresh, held}
"""

# KEYS: the vehicle's owner key. ARGV: ttl (s), a key id. Returns the owner JSON (or nil), renewed
# only when that key holds it: one round trip to check and keep an id.
_OWNER_LUA = """
local held = redis.call('GET', KEYS[1])
if held then
  local ok, owner = pcall(cjson.decode, held)
  if ok and type(owner) == 'table' and owner['key_id'] == ARGV[2] then
    redis.call('EXPIRE', KEYS[1], ARGV[1])
  end
end
return held
"""


class RedisTripStore:
    """A key per vehicle for its trip (JSON), its plan-id counter (INCR) and its owner, each with an
    expiry: ``trip_ttl_s`` after the last plan for the trip and the counter."""

    def __init__(self, backend: RedisBackend, *, trip_ttl_s: float) -> None:
        self._backend = backend
        self._trip_ttl = ttl_seconds(trip_ttl_s)
        self._put_script = backend.client.register_script(_PUT_TRIP_LUA)
        self._claim_script = backend.client.register_script(_CLAIM_LUA)
        self._owner_script = backend.client.register_script(_OWNER_LUA)

    def _trip(self, vehicle_id: str) -> str:
        return trip_key(check_id(vehicle_id, "vehicle id"), self._backend.namespace)

    async def get(self, vehicle_id: str) -> TripRecord | None:
        text = await self._backend.call(self._backend.client.get(self._trip(vehicle_id)))
        return None if text is None else decode_record(TripRecord, text, f"trip of vehicle {vehicle_id!r}")

    async def put(self, vehicle_id: str, trip: TripRecord) -> bool:
        key = self._trip(vehicle_id)
        text = encode_json(trip.to_dict(), f"trip of vehicle {vehicle_id!r}")
        plan_id = trip.plan_id
        # One script: another worker's write cannot land between the comparison and this one.
        stored = await self._backend.call(self._put_script(keys=[key], args=[text, plan_id, self._trip_ttl]))
        if stored != 1 and await self.get(vehicle_id) is None:
            # Refused by a record this version cannot read (it reads as no trip): it is no reference.
            await self._backend.call(self._backend.client.delete(key))
            stored = await self._backend.call(self._put_script(keys=[key], args=[text, plan_id, self._trip_ttl]))
        return stored == 1

    async def delete(self, vehicle_id: str) -> bool:
        return await self._backend.call(self._backend.client.delete(self._trip(vehicle_id))) > 0

    async def next_plan_id(self, vehicle_id: str) -> int:
        key = plan_id_key(check_id(vehicle_id, "vehicle id"), self._backend.namespace)
        pipe = self._backend.client.pipeline(transaction=True)
        pipe.incr(key)
        pipe.expire(key, self._trip_ttl)
        # A retried INCR may skip a number; ids stay strictly increasing, which is the contract.
        plan_id, _ = await self._backend.call(pipe.execute())
        return int(plan_id)

    async def retire(self, vehicle_id: str, ttl_s: float) -> None:
        # EXPIRE ... LT (never lengthen) needs Redis 7.0 or newer.
        await self._backend.call(self._backend.client.expire(self._trip(vehicle_id), ttl_seconds(ttl_s), lt=True))

    async def claim(self, vehicle_id: str, owner: VehicleOwner, ttl_s: float, *, replace: bool = False) -> tuple[VehicleOwner, bool]:
        key = vehicle_owner_key(check_id(vehicle_id, "vehicle id"), self._backend.namespace)
        # One script: the owner, the deletion of a former owner's trip and the renewal land together.
        args = [owner.to_json(), ttl_seconds(ttl_s), owner.key_id, "1" if replace else "0"]
        fresh, text = await self._backend.call(self._claim_script(keys=[key, self._trip(vehicle_id)], args=args))
        return VehicleOwner.from_json(text), fresh == 1

    async def owner(self, vehicle_id: str, ttl_s: float | None, *, renew_for: str | None = None) -> VehicleOwner | None:
        key = vehicle_owner_key(check_id(vehicle_id, "vehicle id"), self._backend.namespace)
        client = self._backend.client
        if ttl_s is None:
            text = await self._backend.call(client.get(key))
        elif renew_for is None:
            text = await self._backend.call(client.getex(key, ex=ttl_seconds(ttl_s)))
        else:
            text = await self._backend.call(self._owner_script(keys=[key], args=[ttl_seconds(ttl_s), renew_for]))
        return None if text is None else VehicleOwner.from_json(text)

    async def release(self, vehicle_id: str) -> bool:
        key = vehicle_owner_key(check_id(vehicle_id, "vehicle id"), self._backend.namespace)
        pipe = self._backend.client.pipeline(transaction=True)
        pipe.delete(key)
        pipe.delete(self._trip(vehicle_id))
        removed, _ = await self._backend.call(pipe.execute())
        return removed > 0


class RedisJobStore:
    """Job records, one string key per job (JSON), each written with its expiry (``SET ... EX``)."""

    def __init__(self, backend: RedisBackend) -> None:
        self._backend = backend

    def _key(self, job_id: str) -> str:
        return job_key(job_id, self._backend.namespace)  # which refuses a bad id

    async def put(self, job_id: str, record: JobRecord, ttl_s: float) -> None:
        key = self._key(job_id)
        lifetime = ttl_seconds(ttl_s)
        text = encode_json(record.to_dict(), f"record of job {job_id!r}")
        # One command: the value and its expiry land together, and a retried SET just writes them again.
        await self._backend.call(self._backend.client.set(key, text, ex=lifetime))

    async def get(self, job_id: str) -> JobRecord | None:
        text = await self._backend.call(self._backend.client.get(self._key(job_id)))
        return None if text is None else decode_record(JobRecord, text, f"record of job {job_id!r}")


# KEYS: records, archives, versions, generation. ARGV: ref, record JSON, archive, version, channel.
# Returns -1 when the identical record is stored already (a retried add), 0 on conflict, else the generation.
_ADD_LUA = """
local existing = redis.call('HGET', KEYS[1], ARGV[1])
if existing then
  if existing == ARGV[2] then return -1 end
  return 0
end
redis.call('HSET', KEYS[1], ARGV[1], ARGV[2])
redis.call('HSET', KEYS[2], ARGV[1], ARGV[3])
redis.call('ZADD', KEYS[3], ARGV[4], ARGV[4])
local generation = redis.call('INCR', KEYS[4])
redis.call('PUBLISH', ARGV[5], generation)
return generation
"""

# KEYS: records, active, previous, generation. ARGV: ref, bundle id, version, channel.
# Returns {status, old active or ''}: status -1 unknown id@version, 0 already active, 1 swapped.
_ACTIVATE_LUA = """
if redis.call('HEXISTS', KEYS[1], ARGV[1]) == 0 then return {-1, ''} end
local old = redis.call('HGET', KEYS[2], ARGV[2])
if old == ARGV[3] then return {0, old} end
redis.call('HSET', KEYS[2], ARGV[2], ARGV[3])
if old then redis.call('HSET', KEYS[3], ARGV[2], old) else redis.call('HDEL', KEYS[3], ARGV[2]) end
local generation = redis.call('INCR', KEYS[4])
redis.call('PUBLISH', ARGV[4], generation)
return {1, old or ''}
"""

# KEYS: active, previous, generation. ARGV: bundle id, channel. Returns 1 when something was active.
_DEACTIVATE_LUA = """
local old = redis.call('HGET', KEYS[1], ARGV[1])
if not old then return 0 end
redis.call('HDEL', KEYS[1], ARGV[1])
redis.call('HSET', KEYS[2], ARGV[1], old)
local generation = redis.call('INCR', KEYS[3])
redis.call('PUBLISH', ARGV[2], generation)
return 1
"""

# KEYS: records, archives, versions, active, previous, generation. ARGV: bundle id, version or '' (all), channel.
# Returns 1 when something was removed.
_DELETE_LUA = """
local versions
if ARGV[2] == '' then
  versions = redis.call('ZRANGE', KEYS[3], 0, -1)
else
  if not redis.call('ZSCORE', KEYS[3], ARGV[2]) then return 0 end
  versions = {ARGV[2]}
end
if #versions == 0 then return 0 end
local active = redis.call('HGET', KEYS[4], ARGV[1])
local previous = redis.call('HGET', KEYS[5], ARGV[1])
for _, version in ipairs(versions) do
  local ref = ARGV[1] .. '@' .. version
  redis.call('HDEL', KEYS[1], ref)
  redis.call('HDEL', KEYS[2], ref)
  redis.call('ZREM', KEYS[3], version)
  if active == version then redis.call('HDEL', KEYS[4], ARGV[1]) end
  if previous == version then redis.call('HDEL', KEYS[5], ARGV[1]) end
end
local generation = redis.call('INCR', KEYS[6])
redis.call('PUBLISH', ARGV[3], generation)
return 1
"""

# KEYS: records, active, versions. ARGV: bundle id. The active version's record, else the newest's.
_CURRENT_LUA = """
local version = redis.call('HGET', KEYS[2], ARGV[1])
if not version then version = redis.call('ZREVRANGE', KEYS[3], 0, 0)[1] end
if not version then return false end
return redis.call('HGET', KEYS[1], ARGV[1] .. '@' .. version)
"""


class RedisBundleRegistry:
    """The bundle registry on Redis; each change is one atomic script (see the module docstring)."""

    def __init__(self, backend: RedisBackend) -> None:
        self._backend = backend
        namespace = backend.namespace
        self._records = bundle_records_key(namespace)
        self._archives = bundle_archives_key(namespace)
        self._active = bundle_active_key(namespace)
        self._previous = bundle_previous_key(namespace)
        self._generation = bundle_generation_key(namespace)
        self._channel = bundle_channel(namespace)
        client = backend.client
        self._add_script = client.register_script(_ADD_LUA)
        self._activate_script = client.register_script(_ACTIVATE_LUA)
        self._deactivate_script = client.register_script(_DEACTIVATE_LUA)
        self._delete_script = client.register_script(_DELETE_LUA)
        self._current_script = client.register_script(_CURRENT_LUA)

    def _versions(self, bundle_id: str) -> str:
        return bundle_versions_key(check_id(bundle_id, "bundle id"), self._backend.namespace)

    async def add(self, record: BundleRecord, archive: bytes) -> None:
        record.check(archive)
        outcome = await self._backend.call(self._add_script(
            keys=[self._records, self._archives, self._versions(record.bundle_id), self._generation],
            args=[record.ref, record.to_json(), bytes(archive), record.version, self._channel],
        ))
        if outcome == 0:
            raise BundleConflictError(
                f"bundle {record.ref} is already in the registry; upload it with a higher version"
            )

    async def list(self) -> list[BundleRecord]:
        stored = await self._backend.call(self._backend.client.hvals(self._records))
        records = [BundleRecord.from_json(text) for text in stored]
        return sorted(records, key=lambda record: (record.bundle_id, record.version))

    async def get(self, bundle_id: str, version: int | None = None) -> BundleRecord | None:
        if version is None:
            text = await self._backend.call(self._current_script(
                keys=[self._records, self._active, self._versions(bundle_id)], args=[bundle_id],
            ))
        else:
            ref = f"{check_id(bundle_id, 'bundle id')}@{int(version)}"
            text = await self._backend.call(self._backend.client.hget(self._records, ref))
        return None if text is None else BundleRecord.from_json(text)

    async def archive(self, bundle_id: str, version: int) -> bytes | None:
        check_id(bundle_id, "bundle id")
        return await self._backend.call(self._backend.client.hget(self._archives, f"{bundle_id}@{int(version)}"))

    async def activate(self, bundle_id: str, version: int) -> int | None:
        status, old = await self._backend.call(self._activate_script(
            keys=[self._records, self._active, self._previous, self._generation],
            args=[f"{check_id(bundle_id, 'bundle id')}@{int(version)}", bundle_id, int(version), self._channel],
        ))
        if status == -1:
            raise UnknownBundleError(bundle_id, version)
        return int(old) if old else None

    async def deactivate(self, bundle_id: str) -> None:
        await self._backend.call(self._deactivate_script(
            keys=[self._active, self._previous, self._generation],
            args=[check_id(bundle_id, "bundle id"), self._channel],
        ))

    async def active(self) -> dict[str, int]:
        stored = await self._backend.call(self._backend.client.hgetall(self._active))
        return {_text(bundle_id): int(version) for bundle_id, version in stored.items()}

    async def previous(self, bundle_id: str) -> int | None:
        version = await self._backend.call(self._backend.client.hget(self._previous, check_id(bundle_id, "bundle id")))
        return None if version is None else int(version)

    async def delete(self, bundle_id: str, version: int | None = None) -> bool:
        removed = await self._backend.call(self._delete_script(
            keys=[self._records, self._archives, self._versions(bundle_id), self._active, self._previous,
                  self._generation],
            args=[bundle_id, "" if version is None else int(version), self._channel],
        ))
        return removed == 1

    async def generation(self) -> int:
        value = await self._backend.call(self._backend.client.get(self._generation))
        return 0 if value is None else int(value)

    async def watch(self, *, poll_s: float = 0.5) -> AsyncIterator[int]:
        check_poll(poll_s)
        last: int | None = None
        pubsub: aioredis.client.PubSub | None = None
        failures = 0
        try:
            while True:
                raise_if_cancelling()
                try:
                    if pubsub is None:
                        pubsub = await self._subscribe()
                    current = await self.generation()
                except (StoreUnavailableError, *_BACKEND_ERRORS) as exc:
                    if failures == 0:
                        log.warning("registry watch lost Redis (%s); retrying", exc)
                    failures += 1
                    pubsub = await _close_quietly(pubsub)
                    await asyncio.sleep(min(RECONNECT_CAP_S, BACKOFF_BASE_S * 2**failures))
                    continue
                if failures:
                    log.info("registry watch reconnected to Redis")
                failures = 0
                if current != last:
                    last = current
                    yield current
                    continue
                try:
                    # Any announcement, or poll_s of silence, sends us back to read the counter;
                    # the announcement's own value is not trusted (one may have been lost).
                    message = await pubsub.get_message(ignore_subscribe_messages=True, timeout=poll_s)
                    while message is not None:
                        message = await pubsub.get_message(ignore_subscribe_messages=True, timeout=0.0)
                except _BACKEND_ERRORS:
                    pubsub = await _close_quietly(pubsub)
        finally:
            await _close_quietly(pubsub)

    async def _subscribe(self) -> aioredis.client.PubSub:
        """A pub/sub connection on the registry channel, returned once the server confirmed it."""
        pubsub = self._backend.client.pubsub()
        try:
            await pubsub.subscribe(self._channel)
            await _confirmed(pubsub, "subscribe", self._backend.client)
        except BaseException:
            await _close_quietly(pubsub)
            raise
        return pubsub


async def _confirmed(pubsub: aioredis.client.PubSub, kind: str, client: aioredis.Redis) -> None:
    """Wait for the server's (p)subscribe confirmation, so later publishes are sure to arrive."""
    timeout = client.connection_pool.connection_kwargs.get("socket_timeout") or 1.0
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    while loop.time() < deadline:
        message = await pubsub.get_message(timeout=max(0.0, deadline - loop.time()))
        if message is not None and message["type"] == kind:
            return
    raise RedisTimeoutError(f"no confirmation of {kind.upper()} within {timeout} s")


CLOSE_WAIT_S = 0.2
"""Longest wait for a pub/sub connection to close; a slower close finishes in the background."""

_closing: set[asyncio.Task[None]] = set()  # strong references, so a close left behind is not collected


async def _close_pubsub(pubsub: aioredis.client.PubSub) -> None:
    with contextlib.suppress(*_BACKEND_ERRORS):
        await pubsub.aclose()


def _closed(task: asyncio.Task[None]) -> None:
    _closing.discard(task)
    if not task.cancelled() and task.exception() is not None:
        log.warning("closing a Redis pub/sub connection failed", exc_info=task.exception())


async def _close_quietly(pubsub: aioredis.client.PubSub | None) -> None:
    """Close a pub/sub connection that may already be broken, waiting at most CLOSE_WAIT_S; returns None.

    The close runs in a task of its own: some redis-py releases wait in ``aclose`` for the socket
    to finish closing, which lasts as long as a frozen server keeps the connection open. Waiting
    for that in a ``finally`` would hold up the cancellation of the watcher (and app shutdown);
    a close that outlasts the bound, or a caller cancelled meanwhile, leaves it to finish alone.
    """
    if pubsub is None:
        return None
    closing = asyncio.ensure_future(_close_pubsub(pubsub))
    _closing.add(closing)
    closing.add_done_callback(_closed)
    done, _ = await asyncio.wait([closing], timeout=CLOSE_WAIT_S)
    if not done:
        log.warning("closing a Redis pub/sub connection took over %.1f s; finishing it in the background", CLOSE_WAIT_S)
    return None


class RedisPushHub(LocalFanoutHub):
    """Push fan-out across workers: PUBLISH per vehicle channel, one PSUBSCRIBE listener per worker.

    ``start`` must be awaited before messages are received (``open_stores`` does it).
    """

    def __init__(self, backend: RedisBackend, *, queue_size: int = DEFAULT_PUSH_QUEUE_SIZE) -> None:
        super().__init__(queue_size=queue_size)
        self._backend = backend
        self._pattern = push_channel_pattern(backend.namespace)
        self._pubsub: aioredis.client.PubSub | None = None
        self._listener: asyncio.Task[None] | None = None
        self.malformed_messages = 0

    async def start(self) -> None:
        """Subscribe to every vehicle's channel of this namespace and start the listener task."""
        if self._listener is not None:
            return
        self._pubsub = await self._backend.call(self._psubscribe())
        self._listener = asyncio.create_task(self._listen(), name=f"push-listener:{self._backend.namespace}")

    async def _psubscribe(self) -> aioredis.client.PubSub:
        pubsub = self._backend.client.pubsub()
        try:
            await pubsub.psubscribe(self._pattern)
            await _confirmed(pubsub, "psubscribe", self._backend.client)
        except BaseException:
            await _close_quietly(pubsub)
            raise
        return pubsub

    async def _listen(self) -> None:
        failures = 0
        while True:
            raise_if_cancelling()
            try:
                if self._pubsub is None:
                    self._pubsub = await self._psubscribe()
                    log.info("push listener resubscribed to %s", self._pattern)
                message = await self._pubsub.get_message(ignore_subscribe_messages=True, timeout=1.0)
            except _BACKEND_ERRORS as exc:
                if failures == 0:
                    log.warning("push listener lost Redis (%s); reconnecting", exc)
                failures += 1
                self._pubsub = await _close_quietly(self._pubsub)
                await asyncio.sleep(min(RECONNECT_CAP_S, BACKOFF_BASE_S * 2**failures))
                continue
            failures = 0
            if message is not None and message["type"] == "pmessage":
                self._dispatch(message["channel"], message["data"])
                # A burst already in the socket buffer would otherwise be dispatched without a
                # pause, filling even a prompt subscriber's queue before it runs once.
                await asyncio.sleep(0)

    def _dispatch(self, channel: bytes | str, data: bytes | str) -> None:
        try:
            vehicle_id = vehicle_of_push_channel(_text(channel), self._backend.namespace)
            decoded = json.loads(data)
        except (ValueError, UnicodeDecodeError) as exc:
            # Someone else published on our channel; one bad message must not stop the listener.
            self.malformed_messages += 1
            log.warning("ignoring malformed push message on %r: %s", channel, exc)
            return
        self._fanout.deliver(vehicle_id, decoded)

    async def publish(self, vehicle_id: str, message: dict[str, Any]) -> None:
        text = encode_json(message, f"push message for vehicle {vehicle_id!r}")
        channel = push_channel(check_id(vehicle_id, "vehicle id"), self._backend.namespace)
        await self._backend.call(self._backend.client.publish(channel, text))

    async def close(self) -> None:
        """Stop the listener, close its connection and end every local subscription."""
        if self._listener is not None:
            self._listener.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._listener
            self._listener = None
        self._pubsub = await _close_quietly(self._pubsub)
        await self._fanout.close_all()
