"""A Redis client that fails fast and says why.

redis-py's defaults can block a call forever (no socket timeout) or retry for about a minute; a
live-state bridge must notice quickly that its bus is gone, so ``connect`` sets every bound:
``socket_connect_timeout``, ``socket_timeout``, ``health_check_interval`` (an idle connection is
PINGed before use) and a ``Retry`` with ``ExponentialBackoff`` (cap 0.25 s) and ``retries``
attempts, which also re-subscribes pub/sub after a drop. Worst case for one command is about

    (retries + 1) * (connect_timeout + socket_timeout) + retries * 0.25 seconds

6.5 s with the defaults; milliseconds when nothing listens on the port (refused at once).
Design notes: docs/architecture.md#simulator-bridge-redis-client
"""

from __future__ import annotations

import redis
from redis.backoff import ExponentialBackoff
from redis.retry import Retry

from models.errors import RedisUnavailableError

_BACKOFF_CAP_S = 0.25
_BACKOFF_BASE_S = 0.02
_HEALTH_CHECK_INTERVAL_S = 10


def _describe(url: str) -> str:
    # Never echo a password from the URL into logs or error messages.
    if "@" in url:
        scheme, _, rest = url.partition("://")
        return f"{scheme}://***@{rest.rpartition('@')[2]}"
    return url


def connect(url: str, *, socket_timeout: float = 1.0, connect_timeout: float = 1.0, retries: int = 2) -> redis.Redis:
    """Open a client for ``url`` (``redis://host:port/db``) and check it answers a PING.

    Raises RedisUnavailableError, with the URL and the reason, when the URL is malformed or
    the server cannot be reached within the bounds described in the module docstring.
    """
    if socket_timeout <= 0 or connect_timeout <= 0 or retries < 0:
        raise ValueError("socket_timeout and connect_timeout must be positive and retries non-negative")
    retry = Retry(ExponentialBackoff(cap=_BACKOFF_CAP_S, base=_BACKOFF_BASE_S), retries)
    try:
        client = redis.Redis.from_url(
            url,
            socket_timeout=socket_timeout,
            socket_connect_timeout=connect_timeout,
            health_check_interval=_HEALTH_CHECK_INTERVAL_S,
            retry=retry,
            retry_on_error=[redis.ConnectionError, redis.TimeoutError],
        )
    except ValueError as exc:
        raise RedisUnavailableError(
            f"bad Redis URL {_describe(url)!r}: {exc}; use redis://HOST:PORT/DB"
        ) from exc
    try:
        client.ping()
    except redis.RedisError as exc:
        client.close()
        raise unavailable(url, exc) from exc
    return client


def unavailable(url: str, exc: BaseException) -> RedisUnavailableError:
    """The one-line error for a Redis failure at ``url``, saying how to fix it."""
    reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return RedisUnavailableError(
        f"cannot reach Redis at {_describe(url)} ({reason}); start redis-server there or pass another --redis URL"
    )


def client_url(client: redis.Redis) -> str:
    """A printable address of the server a client talks to (for error messages)."""
    kwargs = client.connection_pool.connection_kwargs
    return f"redis://{kwargs.get('host', '?')}:{kwargs.get('port', '?')}/{kwargs.get('db', 0)}"
