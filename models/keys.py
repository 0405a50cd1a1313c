"""Every Redis key and pub/sub channel name the project uses, in one place.

Pure strings, no Redis import, so the publisher, the service and the tests cannot drift apart.
All names live under ``edgeroute:<namespace>:`` so that several deployments (or test runs)
can share one Redis server without reading each other's state.
"""

from __future__ import annotations

PREFIX = "edgeroute"
DEFAULT_NAMESPACE = "default"


def _check_namespace(namespace: str) -> str:
    # A colon or whitespace would let one namespace's keys alias another's.
    if not namespace or any(c in namespace for c in ": \t\r\n"):
        raise ValueError(f"bus namespace {namespace!r} must be non-empty and contain no ':' or whitespace")
    return namespace


def state_latest_key(namespace: str = DEFAULT_NAMESPACE) -> str:
    """String key holding the wire bytes of the newest live-state snapshot."""
    return f"{PREFIX}:{_check_namespace(namespace)}:state:latest"


def state_seq_key(namespace: str = DEFAULT_NAMESPACE) -> str:
    """String key holding the sequence number of the snapshot in ``state_latest_key``.

    Written in the same transaction as the snapshot, so a reader can poll this small key
    instead of fetching the whole snapshot to learn whether anything is new.
    """
    return f"{PREFIX}:{_check_namespace(namespace)}:state:seq"


def state_channel(namespace: str = DEFAULT_NAMESPACE) -> str:
    """Pub/sub channel on which each publish announces its sequence number (ASCII decimal)."""
    return f"{PREFIX}:{_check_namespace(namespace)}:state:notify"


# ---- service stores (service/stores/redis.py) --------------------------------------------------


def _service_prefix(namespace: str) -> str:
    return f"{PREFIX}:{_check_namespace(namespace)}"


def profiles_key(namespace: str = DEFAULT_NAMESPACE) -> str:
    """Hash: driver id -> that driver's profile as a JSON string."""
    return f"{_service_prefix(namespace)}:profiles"


def _key_part(value: str, what: str) -> str:
    """``value`` as the last part of a key; ValueError when it is empty or has ':' or whitespace."""
    if not isinstance(value, str) or not value or any(c in value for c in ": \t\r\n"):
        raise ValueError(f"{what} {value!r} must be non-empty and contain no ':' or whitespace")
    return value


def job_key(job_id: str, namespace: str = DEFAULT_NAMESPACE) -> str:
    """String key holding one trajectory-profiling job's state as JSON, written with an expiry.

    One key per job, so that each record expires on its own (``SET ... EX``); a hash field cannot.
    """
    return f"{_service_prefix(namespace)}:job:{_key_part(job_id, 'job id')}"


def trip_key(vehicle_id: str, namespace: str = DEFAULT_NAMESPACE) -> str:
    """String key holding a vehicle's current trip as JSON, with an expiry (idle trips go)."""
    return f"{_service_prefix(namespace)}:trip:{_key_part(vehicle_id, 'vehicle id')}"


def plan_id_key(vehicle_id: str, namespace: str = DEFAULT_NAMESPACE) -> str:
    """String key holding the last plan id handed out to a vehicle (INCR), with an expiry.

    Kept apart from the trip so that ending a trip does not reset the counter: a vehicle's plan ids
    grow for as long as it keeps planning within the expiry.
    """
    return f"{_service_prefix(namespace)}:plan_id:{_key_part(vehicle_id, 'vehicle id')}"


def vehicle_owner_key(vehicle_id: str, namespace: str = DEFAULT_NAMESPACE) -> str:
    """String key holding who registered a vehicle id (``VehicleOwner`` JSON), with an expiry.

    One key per vehicle, so that an owner nobody uses expires on its own (``SET NX EX``).
    """
    return f"{_service_prefix(namespace)}:owner:{_key_part(vehicle_id, 'vehicle id')}"


def bundle_records_key(namespace: str = DEFAULT_NAMESPACE) -> str:
    """Hash: ``id@version`` -> the bundle's record (manifest, sha256, upload time) as JSON."""
    return f"{_service_prefix(namespace)}:bundles:records"


def bundle_archives_key(namespace: str = DEFAULT_NAMESPACE) -> str:
    """Hash: ``id@version`` -> the bundle's archive bytes.

    One hash rather than a key per archive, so that every key a registry script touches is
    known before it runs (Redis requires scripts to declare their keys).
    """
    return f"{_service_prefix(namespace)}:bundles:archives"


def bundle_versions_key(bundle_id: str, namespace: str = DEFAULT_NAMESPACE) -> str:
    """Sorted set of one bundle id's versions (member and score are the version number)."""
    if not bundle_id or any(c in bundle_id for c in ": \t\r\n"):
        raise ValueError(f"bundle id {bundle_id!r} must be non-empty and contain no ':' or whitespace")
    return f"{_service_prefix(namespace)}:bundles:versions:{bundle_id}"


def bundle_active_key(namespace: str = DEFAULT_NAMESPACE) -> str:
    """Hash: bundle id -> its active version."""
    return f"{_service_prefix(namespace)}:bundles:active"


def bundle_previous_key(namespace: str = DEFAULT_NAMESPACE) -> str:
    """Hash: bundle id -> the version that was active before the current one (rollback target)."""
    return f"{_service_prefix(namespace)}:bundles:previous"


def bundle_generation_key(namespace: str = DEFAULT_NAMESPACE) -> str:
    """Counter INCR'd in the same script as every registry change (workers poll it)."""
    return f"{_service_prefix(namespace)}:bundles:generation"


def bundle_channel(namespace: str = DEFAULT_NAMESPACE) -> str:
    """Pub/sub channel on which each registry change announces its new generation (ASCII decimal)."""
    return f"{_service_prefix(namespace)}:bundles:notify"


def _push_channel_prefix(namespace: str) -> str:
    return f"{_service_prefix(namespace)}:push:"


def push_channel(vehicle_id: str, namespace: str = DEFAULT_NAMESPACE) -> str:
    """Pub/sub channel carrying the plans pushed to one vehicle (JSON messages)."""
    if not vehicle_id:
        raise ValueError("vehicle id must be non-empty")
    return _push_channel_prefix(namespace) + vehicle_id


def push_channel_pattern(namespace: str = DEFAULT_NAMESPACE) -> str:
    """PSUBSCRIBE pattern matching every vehicle's push channel in ``namespace``.

    Glob characters in the namespace are escaped, so that a namespace such as ``a*`` cannot
    also receive the pushes of namespace ``ab``.
    """
    prefix = _push_channel_prefix(namespace)
    escaped = "".join("\\" + c if c in "*?[]\\" else c for c in prefix)
    return escaped + "*"


def vehicle_of_push_channel(channel: str, namespace: str = DEFAULT_NAMESPACE) -> str:
    """The vehicle id a push channel belongs to (inverse of ``push_channel``)."""
    prefix = _push_channel_prefix(namespace)
    if not channel.startswith(prefix) or len(channel) == len(prefix):
        raise ValueError(f"{channel!r} is not a push channel of namespace {namespace!r}")
    return channel[len(prefix):]
