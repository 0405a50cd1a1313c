"""The service's external boundaries: each an interface with a Redis and an in-memory implementation.

``open_stores`` picks the backend: in memory when no Redis URL is configured (embedded mode),
on Redis otherwise (an edge node whose workers share one state).
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Literal

from models.keys import profiles_key
from service.errors import StoreUnavailableError
from service.stores.base import BundleRegistry, JobStore, ProfileStore, PushHub, TripStore
from service.stores.memory import (
    DEFAULT_PUSH_QUEUE_SIZE,
    MemoryBundleRegistry,
    MemoryJobStore,
    MemoryProfileStore,
    MemoryPushHub,
    MemoryTripStore,
)

__all__ = ["Stores", "StoreUnavailableError", "open_stores"]


async def _nothing() -> None:
    return None


@dataclass
class Stores:
    """The five stores of one process, opened together and closed together."""

    profiles: ProfileStore
    registry: BundleRegistry
    trips: TripStore
    push: PushHub
    jobs: JobStore
    """Background jobs' states, each expiring (``Settings.job_ttl_s``); nothing of its own to close."""
    backend: Literal["memory", "redis"]
    """Which implementation these are (for /readyz and logs)."""
    _close: Callable[[], Awaitable[None]] = field(default=_nothing, repr=False)
    _ping: Callable[[], Awaitable[None]] = field(default=_nothing, repr=False)
    _durability: Callable[[], Awaitable[str | None]] = field(default=_nothing, repr=False)

    async def durability_warning(self) -> str | None:
        """Why the stores would lose their data on a backend restart, or None (memory stores: the
        process is the store; a Redis that writes an AOF or snapshots, or will not say)."""
        return await self._durability()

    async def ping(self) -> None:
        """Return when the backend answers; StoreUnavailableError when it does not (in bounded time)."""
        await self._ping()

    async def close(self) -> None:
        """Stop the background listeners, end push subscriptions and close connections."""
        await self._close()

    async def __aenter__(self) -> "Stores":
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()


async def open_stores(
    redis_url: str | None,
    *,
    namespace: str,
    timeout_s: float,
    push_queue_size: int = DEFAULT_PUSH_QUEUE_SIZE,
    trip_ttl_s: float = 86_400.0,
) -> Stores:
    """Memory stores when ``redis_url`` is None, else Redis stores under ``namespace`` on that server.

    ``timeout_s`` bounds each Redis connect and each reply (see ``service.stores.redis.connect``).
    StoreUnavailableError, at once, when the server cannot be reached; ValueError for a bad
    namespace (empty, or with ':' or whitespace) or a non-positive timeout.
    """
    profiles_key(namespace)  # validates the namespace in both modes, so a typo fails in tests too
    if not timeout_s > 0:
        raise ValueError(f"store timeout must be positive, got {timeout_s!r}")
    if redis_url is None:
        push = MemoryPushHub(queue_size=push_queue_size)
        return Stores(
            profiles=MemoryProfileStore(), registry=MemoryBundleRegistry(), trips=MemoryTripStore(trip_ttl_s=trip_ttl_s),
            push=push, jobs=MemoryJobStore(), backend="memory", _close=push.close,
        )

    # Imported here so that embedded mode never loads the Redis client.
    from service.stores.redis import (
        RedisBundleRegistry,
        RedisJobStore,
        RedisProfileStore,
        RedisPushHub,
        RedisTripStore,
        RedisBackend,
        connect,
    )

    client = await connect(redis_url, timeout_s=timeout_s)
    backend = RedisBackend(client, namespace)
    redis_push = RedisPushHub(backend, queue_size=push_queue_size)
    try:
        await redis_push.start()
    except BaseException:
        await client.aclose()
        raise

    async def close() -> None:
        try:
            await redis_push.close()
        finally:
            await client.aclose()

    async def ping() -> None:
        await backend.call(client.ping())

    async def durability() -> str | None:
        try:
            config = {**await client.config_get("appendonly"), **await client.config_get("save")}
        except Exception:  # CONFIG is often disabled on managed Redis: no answer is no warning
            return None
        if str(config.get("appendonly", "")).lower() == "no" and not str(config.get("save", "x")).strip():
            return (
                f"{backend.where} keeps its data in memory only (appendonly no, no save points): a restart loses every "
                "uploaded bundle, profile and trip (the shipped bundles are re-seeded); run it with --appendonly yes, "
                "as docker-compose.yml does"
            )
        return None

    return Stores(
        profiles=RedisProfileStore(backend), registry=RedisBundleRegistry(backend), trips=RedisTripStore(backend, trip_ttl_s=trip_ttl_s),
        push=redis_push, jobs=RedisJobStore(backend), backend="redis", _close=close, _ping=ping, _durability=durability,
    )
