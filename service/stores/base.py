"""Interfaces of the service's stores. Each has ``memory.py`` and ``redis.py`` implementations that
pass the same contract tests (tests/service/test_stores.py, parametrised over both).

All methods are async: on Redis they do network I/O with explicit timeouts; the memory versions
keep the same semantics inside one process (embedded mode, tests). Values are typed records (a
trip is a ``TripRecord``), plain JSON-able dicts or bytes, stored as the same JSON by both.

Failures of the backend raise ``StoreUnavailableError`` (Redis down or timing out), so the API can
answer 503 problem+json, or degrade, instead of a 500.

Every method must be called from the event loop that runs the service (the memory versions use
asyncio primitives, which are not thread-safe); from another thread use
``asyncio.run_coroutine_threadsafe``. Values that are not strict JSON (NaN, sets, objects) are
refused with ValueError by both implementations, and callers always get a fresh copy, so mutating
a returned dict never changes what is stored.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import logging
import math
from collections.abc import AsyncIterator, Awaitable
from dataclasses import asdict, dataclass, fields
from typing import Any, Literal, Protocol, TypeVar

from models.keys import job_key
from service.errors import StoreUnavailableError


T = TypeVar("T")

log = logging.getLogger("edgeroute.service.stores")


async def bounded(awaitable: Awaitable[T], timeout_s: float) -> T:
    """Await a store call, giving up after ``timeout_s`` with StoreUnavailableError.

    StoreUnavailableError is what a store raises when its backend fails, so callers handle a
    backend that hangs exactly like one that is down (503, or a degraded answer), and a caller
    that forgets the timeout cannot turn a slow Redis into a 500.
    """
    try:
        return await asyncio.wait_for(awaitable, timeout=timeout_s)
    except TimeoutError:  # asyncio.TimeoutError is TimeoutError since Python 3.11
        raise StoreUnavailableError(f"a store did not answer within {timeout_s:g} s; retry in a moment") from None


def encode_json(value: Any, what: str) -> str:
    """``value`` as compact strict JSON; ValueError naming ``what`` when it is not JSON-able."""
    try:
        return json.dumps(value, allow_nan=False, separators=(",", ":"), ensure_ascii=False)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} is not storable as strict JSON ({exc}); use plain dicts, lists, str, finite numbers") from None


def check_id(value: str, what: str) -> str:
    """``value`` when it is a non-empty string (driver, vehicle or bundle id); ValueError otherwise."""
    if not isinstance(value, str) or not value.strip():
        raise ValueError(f"{what} must be a non-empty string, got {value!r}")
    return value


def check_job_id(job_id: str) -> str:
    """``job_id`` when ``models.keys.job_key`` accepts it (non-empty, no ':' or whitespace), so the
    memory store refuses exactly the ids the Redis one cannot name; ValueError otherwise."""
    job_key(job_id)
    return job_id


def ttl_seconds(ttl_s: float) -> int:
    """The lifetime both backends give an expiring record (a job, a vehicle's owner): ``ttl_s``
    rounded up to whole seconds.

    Redis's ``SET ... EX`` takes whole seconds; rounding up (never down) means a record is never
    gone before ``ttl_s``, and the memory store rounds the same way so both expire alike.
    ValueError unless ``ttl_s`` is a finite number > 0.
    """
    if isinstance(ttl_s, bool) or not isinstance(ttl_s, (int, float)) or not math.isfinite(ttl_s) or ttl_s <= 0:
        raise ValueError(f"a ttl must be a finite number of seconds > 0, got {ttl_s!r}")
    return math.ceil(ttl_s)


def decode_record(cls: Any, text: str | bytes, what: str) -> Any:
    """``cls.from_dict`` of a stored JSON record; None (logged) for one this version cannot read,
    so a broken record reads as a missing one rather than failing every request that touches it."""
    try:
        return cls.from_dict(json.loads(text))
    except (TypeError, ValueError, KeyError, AttributeError) as exc:
        log.warning("ignoring an unreadable stored %s: %s", what, exc)
        return None


def _from_known(cls: type[T], data: dict[str, Any]) -> T:
    # Unknown keys are ignored: a record written by a later version still reads.
    known = {f.name for f in fields(cls)}  # type: ignore[arg-type]
    return cls(**{k: v for k, v in data.items() if k in known})


@dataclass(frozen=True)
class ProfileRecord:
    """A driver's stored profile: the explicit preference vector (``PreferenceVector.to_dict``)
    and/or the one derived from trajectories (``DriverProfile.to_dict``, with its report)."""

    driver_id: str
    explicit: dict[str, Any] | None = None
    derived: dict[str, Any] | None = None
    report: dict[str, Any] | None = None
    updated_at: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "ProfileRecord":
        return _from_known(cls, data)


JobStatus = Literal["pending", "running", "done", "failed"]


@dataclass(frozen=True)
class JobRecord:
    """A background job's whole state: ``report`` and ``profile`` once done, ``error`` once failed."""

    job_id: str
    driver_id: str
    status: JobStatus
    created_at: float
    finished_at: float | None = None
    report: dict[str, Any] | None = None
    profile: dict[str, Any] | None = None
    """The driver's profile after the job (``PreferencesPublic``'s fields)."""
    error: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "JobRecord":
        return _from_known(cls, data)


class ProfileStore(Protocol):
    """Driver profiles: an explicit preference vector and/or one derived from trajectories."""

    async def get(self, driver_id: str) -> ProfileRecord | None: ...

    async def put(self, driver_id: str, profile: ProfileRecord) -> None: ...

    async def delete(self, driver_id: str) -> bool:
        """True when there was a profile to delete."""
        ...


@dataclass(frozen=True)
class BundleRecord:
    """One uploaded bundle: its manifest (as JSON dict), archive bytes and content hash."""

    bundle_id: str
    version: int
    manifest: dict[str, Any]
    sha256: str
    uploaded_at: float

    @property
    def ref(self) -> str:
        return f"{self.bundle_id}@{self.version}"

    def check(self, archive: bytes) -> None:
        """ValueError when the record cannot be stored with ``archive`` (bad id, version,
        timestamp, or an archive whose sha256 is not the record's)."""
        check_id(self.bundle_id, "bundle id")
        if any(c in self.bundle_id for c in ":@ \t\r\n"):
            raise ValueError(f"bundle id {self.bundle_id!r} must not contain ':', '@' or whitespace")
        if isinstance(self.version, bool) or not isinstance(self.version, int) or self.version < 1:
            raise ValueError(f"bundle version must be an integer >= 1, got {self.version!r}")
        if not math.isfinite(self.uploaded_at):
            raise ValueError(f"uploaded_at must be a finite Unix time, got {self.uploaded_at!r}")
        if not isinstance(archive, (bytes, bytearray, memoryview)):
            raise ValueError(f"archive of bundle {self.ref} must be bytes, got {type(archive).__name__}")
        digest = hashlib.sha256(archive).hexdigest()
        if digest != self.sha256:
            raise ValueError(
                f"archive of bundle {self.ref} has sha256 {digest}, but its record says {self.sha256}; "
                "compute the record from the archive being stored"
            )

    def to_json(self) -> str:
        """The record as the JSON string both registries store."""
        return encode_json(
            {"bundle_id": self.bundle_id, "version": self.version, "manifest": self.manifest,
             "sha256": self.sha256, "uploaded_at": self.uploaded_at},
            f"record of bundle {self.ref}",
        )

    @classmethod
    def from_json(cls, text: str | bytes) -> "BundleRecord":
        data = json.loads(text)
        return cls(bundle_id=data["bundle_id"], version=int(data["version"]), manifest=data["manifest"],
                   sha256=data["sha256"], uploaded_at=float(data["uploaded_at"]))


class BundleRegistry(Protocol):
    """Uploaded bundles and which version of each id is active.

    Activation is an atomic swap of the active version of one id; the previous active version is
    kept (``previous``) so it can be restored. ``generation`` grows on every change, so workers can
    poll one number to notice changes (every worker must see a change within 1 s); ``watch``
    yields each new generation as soon as it is announced. Calls that change nothing (activating
    the active version, deactivating an inactive id, deleting what is not there) leave the
    generation as it is.
    """

    async def add(self, record: BundleRecord, archive: bytes) -> None:
        """Store a new bundle version; BundleConflictError if that id@version exists.

        ValueError when ``sha256(archive)`` is not ``record.sha256`` or the record is malformed.
        Adding a record equal in every field (upload time included) to the stored one is a no-op,
        so a write retried after a lost reply does not report a conflict with itself.
        """
        ...

    async def list(self) -> list[BundleRecord]: ...

    async def get(self, bundle_id: str, version: int | None = None) -> BundleRecord | None:
        """A version of an id, or its active version when ``version`` is None (or newest if none active)."""
        ...

    async def archive(self, bundle_id: str, version: int) -> bytes | None: ...

    async def activate(self, bundle_id: str, version: int) -> int | None:
        """Make ``version`` the active one of ``bundle_id``; returns the previous active version.

        The replaced version (None when there was none) becomes ``previous(bundle_id)``, so a
        rollback is ``activate(bundle_id, await previous(bundle_id))``. Activating the active
        version changes nothing and returns it. UnknownBundleError when id@version is not stored.
        """
        ...

    async def deactivate(self, bundle_id: str) -> None:
        """Stop serving ``bundle_id``; its active version becomes ``previous`` (no-op if none active)."""
        ...

    async def active(self) -> dict[str, int]:
        """Active version per bundle id."""
        ...

    async def previous(self, bundle_id: str) -> int | None:
        """The version that was active before the current one (for rollback)."""
        ...

    async def delete(self, bundle_id: str, version: int | None = None) -> bool:
        """Remove one version (or all versions of an id); an active version is deactivated first.

        A deleted version is also forgotten as ``previous``. True when something was removed.
        """
        ...

    async def generation(self) -> int:
        """The change counter: 0 for a registry that never changed, +1 per change."""
        ...

    def watch(self, *, poll_s: float = 0.5) -> AsyncIterator[int]:
        """Async iterator of generations: the current one at once, then each new one.

        Generations announced while the consumer is busy are coalesced (it sees the newest).
        It never raises StoreUnavailableError: while the backend is down it keeps retrying
        and yields again once it can read a changed generation. Redis also polls every
        ``poll_s`` s, in case an announcement was lost with a dropped connection. End it by
        cancelling the consuming task, or wrap it in ``contextlib.aclosing`` when breaking out.
        """
        ...


@dataclass(frozen=True)
class VehicleOwner:
    """Who registered a vehicle id: the key (``Principal.key_id``, a digest, never the key) and
    the driver it planned for. Only that key (or an operator) may use the vehicle's routes."""

    key_id: str
    driver_id: str | None

    def to_json(self) -> str:
        return json.dumps({"key_id": self.key_id, "driver_id": self.driver_id}, separators=(",", ":"))

    @classmethod
    def from_json(cls, text: str | bytes) -> "VehicleOwner":
        data = json.loads(text)
        return cls(key_id=str(data["key_id"]), driver_id=data.get("driver_id"))


@dataclass(frozen=True)
class TripRecord:
    """A vehicle's trip as a TripStore keeps it: its current plan, which re-plans compare against.

    ``destination`` is a junction id, ``edges`` the planned route's edge ids with their
    ``edge_times`` (the ETA walk's per-edge seconds), ``model`` the bundle ref that chose it, and
    ``planned_seq`` the snapshot it was planned on. ValueError names a field that is wrong.
    """

    vehicle_id: str
    plan_id: int
    edges: tuple[str, ...]
    edge_times: tuple[float, ...] = ()
    driver_id: str | None = None
    destination: str = ""
    reason: str = ""
    model: str = ""
    planned_seq: int = 0
    updated_at: float = 0.0

    def __post_init__(self) -> None:
        plan_id = self.plan_id
        if isinstance(plan_id, bool) or not isinstance(plan_id, int) or plan_id < 0:
            raise ValueError(f"trip of vehicle {self.vehicle_id!r} needs an integer plan_id >= 0 (TripStore.next_plan_id), got {plan_id!r}")
        object.__setattr__(self, "edges", tuple(str(e) for e in self.edges))
        object.__setattr__(self, "edge_times", tuple(float(t) for t in self.edge_times))
        if self.edge_times and len(self.edge_times) != len(self.edges):
            raise ValueError(f"trip of vehicle {self.vehicle_id!r} has {len(self.edge_times)} edge_times for {len(self.edges)} edges")

    def to_dict(self) -> dict[str, Any]:
        """The record as plain JSON types (``TripPublic``'s fields, and what the stores write)."""
        data = asdict(self)
        data["edges"], data["edge_times"] = list(self.edges), list(self.edge_times)
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "TripRecord":
        """The record ``to_dict`` wrote; unknown keys are ignored (a record of a later version)."""
        return _from_known(cls, data)


class TripStore(Protocol):
    """A vehicle's current trip: its planned route, plan id, driver and destination; and its owner."""

    async def get(self, vehicle_id: str) -> TripRecord | None: ...

    async def put(self, vehicle_id: str, trip: TripRecord) -> bool:
        """Store ``trip`` unless the stored trip has a higher ``plan_id``; True when stored.

        Plans are made concurrently (two requests, or workers, for one vehicle), and the slower
        writer may hold the older plan id: comparing and writing in one step keeps the newest plan
        the vehicle's trip. An equal plan id replaces (a retried write). ValueError when ``trip``
        is not strict JSON (a NaN edge time).
        """
        ...

    async def delete(self, vehicle_id: str) -> bool: ...

    async def next_plan_id(self, vehicle_id: str) -> int:
        """A strictly increasing plan id per vehicle (survives across workers).

        The counter and each stored trip expire the store's ``trip_ttl_s`` after their last write,
        so a vehicle that stops planning leaves nothing behind; its next trip starts counting anew.
        """
        ...

    async def retire(self, vehicle_id: str, ttl_s: float) -> None:
        """Let the vehicle's trip expire within ``ttl_s`` (its vehicle arrived); never lengthens it."""
        ...

    async def claim(self, vehicle_id: str, owner: VehicleOwner, ttl_s: float, *, replace: bool = False) -> tuple[VehicleOwner, bool]:
        """Make ``owner`` the vehicle's owner unless it has one (with ``replace``, unless it is
        ``owner`` already: a listed vehicle's key displaces any other): (the owner of record,
        whether this call registered it).

        The first claim wins, across workers. A claim that registers the id also deletes the trip
        stored under it (a former owner's), in the same atomic step, so no new owner ever sees it.
        Each claim, and each ``owner`` read given a ttl, keeps the record for ``ttl_s`` more (rounded
        up, see ``ttl_seconds``), so an id that nobody uses for that long is free again. ValueError
        for a bad id or a ttl that is not > 0.
        """
        ...

    async def owner(self, vehicle_id: str, ttl_s: float | None, *, renew_for: str | None = None) -> VehicleOwner | None:
        """The vehicle's owner, or None when it has none; with ``ttl_s``, its lifetime renewed
        (with ``renew_for``, only when that key id holds it), in the same step."""
        ...

    async def release(self, vehicle_id: str) -> bool:
        """Forget the vehicle's owner and trip (the plan-id counter stays); True when it had an owner."""
        ...


class JobStore(Protocol):
    """States of background jobs (trajectory profiling), each kept for a limited time.

    A record is the job's whole state (status, times, and its result or error); each ``put``
    replaces it and starts its lifetime again (``ttl_s``, rounded up to whole seconds, see
    ``ttl_seconds``). Once that has passed ``get`` returns None, as for an id never stored,
    and the record's memory is freed (Redis expires the key; the memory store prunes on put).
    ValueError for a job id that is empty or has ':' or whitespace, or a ttl that is not > 0.
    """

    async def put(self, job_id: str, record: JobRecord, ttl_s: float) -> None: ...

    async def get(self, job_id: str) -> JobRecord | None:
        """The job's record; None once it expired, or when the id is unknown."""
        ...


class PushHub(Protocol):
    """Fan-out of plans to the connections (WebSocket, SSE) of one vehicle, across workers.

    Delivery is at most once (a message published while a worker's link to Redis is down is
    lost); each subscriber has a bounded queue and is dropped, never waited for, when it is full.
    Subscribers share the delivered dicts: they must not mutate them.
    """

    async def publish(self, vehicle_id: str, message: dict[str, Any]) -> None:
        """Deliver ``message`` to every current subscriber of ``vehicle_id`` in every worker."""
        ...

    def subscribe(self, vehicle_id: str) -> "PushSubscription":
        """A new subscription, receiving every message published after this call returns."""
        ...

    def subscriber_count(self, vehicle_id: str | None = None) -> int:
        """Open subscriptions in this process (of one vehicle, or all); closed and dropped ones are gone."""
        ...

    @property
    def dropped_total(self) -> int:
        """How many subscriptions this process dropped for being too slow (for /metrics)."""
        ...


class PushSubscription(Protocol):
    """An async iterator of messages for one vehicle; ``close`` frees it (use ``async with``).

    Iteration ends (StopAsyncIteration) after ``close``, and raises SubscriptionDroppedError once
    the hub dropped this subscriber for being too slow.
    """

    def __aiter__(self) -> AsyncIterator[dict[str, Any]]: ...

    async def close(self) -> None: ...

    async def __aenter__(self) -> "PushSubscription": ...

    async def __aexit__(self, *exc: object) -> None: ...


