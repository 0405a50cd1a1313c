"""The state bus: where the bridge publishes live-state snapshots and the service reads them.

``MemoryStateBus`` (embedded mode) and ``RedisStateBus`` (a bridge in its own process or host) keep
only the newest snapshot; a slow reader skips to it and counts the skip. A Redis publish is one
MULTI/EXEC: SET ``state:latest``, SET ``state:seq``, PUBLISH ``state:notify`` (``models.keys``).
Pub/sub is at most once, so a subscriber never trusts a notification for data: on notification n it
GETs the latest value, and counts a gap (``gaps_detected``) when n is more than one past the last
seq it returned or a newer value shows up unannounced (found by polling the seq key).
``StatePublisher`` resumes numbering after the seq already on the bus.
Design notes: docs/architecture.md#simulator-bridge-state-bus
"""

from __future__ import annotations

import threading
import time
from abc import ABC, abstractmethod
from typing import Protocol

import redis

from models.keys import DEFAULT_NAMESPACE, state_channel, state_latest_key, state_seq_key
from models.snapshot import ARRAY_FIELDS, Snapshot
from simulator_bridge.redis_client import client_url, unavailable


class StateSubscription(ABC):
    """A reader's cursor on a bus: each ``next`` returns a snapshot newer than the last one.

    The first ``next`` returns the snapshot already on the bus, if any, at once.
    """

    def __init__(self) -> None:
        self.gaps_detected = 0
        self.last_seq: int | None = None

    @abstractmethod
    def next(self, timeout: float) -> Snapshot | None:
        """The newest snapshot after the last one returned; None when none came within ``timeout`` s."""

    @abstractmethod
    def close(self) -> None:
        """Stop listening; a ``next`` blocked in another thread returns None."""

    def _accept(self, snapshot: Snapshot, *, notified: bool) -> Snapshot:
        """Record ``snapshot`` as seen, counting a gap when snapshots or notifications were missed."""
        if self.last_seq is not None and (snapshot.seq > self.last_seq + 1 or not notified):
            self.gaps_detected += 1
        self.last_seq = snapshot.seq
        return snapshot

    def _is_new(self, seq: int) -> bool:
        return self.last_seq is None or seq > self.last_seq

    def __enter__(self) -> "StateSubscription":
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


class StateBus(Protocol):
    """Where the newest live-state snapshot lives."""

    def publish(self, snapshot: Snapshot) -> None:
        """Make ``snapshot`` the latest and wake every subscriber."""

    def latest(self) -> Snapshot | None:
        """The newest snapshot, or None when nothing has been published."""

    def subscribe(self) -> StateSubscription:
        """A new reader cursor; it sees the current latest snapshot and everything after."""


def _freeze(snapshot: Snapshot) -> Snapshot:
    # Every reader shares the published arrays; read-only arrays stop one reader from
    # corrupting the state another sees (wire-decoded arrays are read-only already).
    for name in ARRAY_FIELDS:
        getattr(snapshot, name).flags.writeable = False
    return snapshot


# ---- in-memory backend --------------------------------------------------------------------


class MemoryStateBus:
    """Thread-safe in-process bus (embedded mode): a latest slot guarded by a condition variable.

    ``publish`` marks the snapshot's arrays read-only, since every reader gets the same object.
    """

    def __init__(self) -> None:
        self._condition = threading.Condition()
        self._latest: Snapshot | None = None

    def publish(self, snapshot: Snapshot) -> None:
        _freeze(snapshot)
        with self._condition:
            self._latest = snapshot
            self._condition.notify_all()

    def latest(self) -> Snapshot | None:
        with self._condition:
            return self._latest

    def subscribe(self) -> "MemoryStateSubscription":
        return MemoryStateSubscription(self)

    def _wake_all(self) -> None:
        with self._condition:
            self._condition.notify_all()


class MemoryStateSubscription(StateSubscription):
    """Cursor on a MemoryStateBus; a gap is a snapshot published and replaced unread."""

    def __init__(self, bus: MemoryStateBus) -> None:
        super().__init__()
        self._bus = bus
        self._closed = False

    def next(self, timeout: float) -> Snapshot | None:
        condition = self._bus._condition
        with condition:
            ready = condition.wait_for(
                lambda: self._closed or (self._bus._latest is not None and self._is_new(self._bus._latest.seq)),
                timeout=max(0.0, timeout),
            )
            if not ready or self._closed:
                return None
            return self._accept(self._bus._latest, notified=True)

    def close(self) -> None:
        self._closed = True
        self._bus._wake_all()


# ---- Redis backend --------------------------------------------------------------------------


class RedisStateBus:
    """Bus on a Redis server: versioned SET of the latest snapshot, then a seq notification.

    ``client`` should come from ``simulator_bridge.redis_client.connect`` so that every call is
    bounded in time; a Redis failure raises RedisUnavailableError.
    """

    def __init__(self, client: redis.Redis, *, namespace: str = DEFAULT_NAMESPACE) -> None:
        self.client = client
        self.namespace = namespace
        self.latest_key = state_latest_key(namespace)
        self.seq_key = state_seq_key(namespace)
        self.channel = state_channel(namespace)

    def publish(self, snapshot: Snapshot) -> None:
        payload = snapshot.to_bytes()
        seq = str(int(snapshot.seq))
        try:
            pipe = self.client.pipeline(transaction=True)
            pipe.set(self.latest_key, payload)
            pipe.set(self.seq_key, seq)
            pipe.publish(self.channel, seq)
            pipe.execute()
        except redis.RedisError as exc:
            raise unavailable(client_url(self.client), exc) from exc

    def latest(self) -> Snapshot | None:
        try:
            payload = self.client.get(self.latest_key)
        except redis.RedisError as exc:
            raise unavailable(client_url(self.client), exc) from exc
        return None if payload is None else Snapshot.from_bytes(payload)

    def latest_seq(self) -> int | None:
        """Seq of the latest snapshot, read from the small seq key (cheap to poll)."""
        try:
            value = self.client.get(self.seq_key)
        except redis.RedisError as exc:
            raise unavailable(client_url(self.client), exc) from exc
        return None if value is None else int(value)

    def subscribe(self) -> "RedisStateSubscription":
        return RedisStateSubscription(self)


class RedisStateSubscription(StateSubscription):
    """Cursor on a RedisStateBus; see the module docstring for how gaps are found."""

    _SUBSCRIBE_CONFIRM_TIMEOUT_S = 5.0
    _CLOSE_POLL_S = 0.1

    def __init__(self, bus: RedisStateBus) -> None:
        super().__init__()
        self._bus = bus
        self._closed = False
        # The pub/sub connection is not thread-safe: only the thread inside next() touches it,
        # and close() from another thread leaves the teardown to that reader.
        self._reading = threading.Lock()
        self._pubsub = bus.client.pubsub()
        try:
            self._pubsub.subscribe(bus.channel)
            # Wait for the server's confirmation so that every publish after subscribe()
            # returns is guaranteed to reach this subscriber.
            deadline = time.monotonic() + self._SUBSCRIBE_CONFIRM_TIMEOUT_S
            while True:
                message = self._pubsub.get_message(timeout=max(0.0, deadline - time.monotonic()))
                if message is not None and message["type"] == "subscribe":
                    break
                if time.monotonic() >= deadline:
                    raise redis.TimeoutError(f"no confirmation of SUBSCRIBE {bus.channel}")
        except redis.RedisError as exc:
            # The caller never gets this object to close(), so the connection SUBSCRIBE took is
            # given back here; otherwise each failed subscribe would hold a socket open.
            self._pubsub.close()
            raise unavailable(client_url(bus.client), exc) from exc

    def _pending_notification(self, timeout: float) -> int | None:
        """Highest seq among the notifications that arrive within ``timeout`` (drains the queue)."""
        highest: int | None = None
        message = self._pubsub.get_message(timeout=timeout)
        while message is not None:
            if message["type"] == "message":
                seq = int(message["data"])
                highest = seq if highest is None else max(highest, seq)
            message = self._pubsub.get_message(timeout=0.0)
        return highest

    def next(self, timeout: float) -> Snapshot | None:
        if self._closed:
            return None
        with self._reading:
            try:
                return self._next(timeout)
            except redis.RedisError as exc:
                raise unavailable(client_url(self._bus.client), exc) from exc
            finally:
                if self._closed:
                    self._pubsub.close()

    def _next(self, timeout: float) -> Snapshot | None:
        deadline = time.monotonic() + max(0.0, timeout)
        if self.last_seq is None:
            snapshot = self._bus.latest()
            if snapshot is not None:
                return self._accept(snapshot, notified=True)
        while not self._closed:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            # Wait in slices so that close() from another thread is noticed promptly.
            notified_seq = self._pending_notification(min(remaining, self._CLOSE_POLL_S))
            if notified_seq is None or not self._is_new(notified_seq):
                continue  # nothing, a subscribe confirmation, or a notification already read past
            snapshot = self._bus.latest()
            if snapshot is None or snapshot.seq < notified_seq:
                continue  # the key was deleted or rewritten by another publisher; wait for the next
            return self._accept(snapshot, notified=True)
        if self._closed:
            return None
        # The wait timed out: a value may have arrived whose notification was lost.
        seq = self._bus.latest_seq()
        if seq is None or not self._is_new(seq):
            return None
        notified_seq = self._pending_notification(0.0)
        snapshot = self._bus.latest()
        if snapshot is None or not self._is_new(snapshot.seq):
            return None
        notified = notified_seq is not None and notified_seq >= snapshot.seq
        return self._accept(snapshot, notified=notified)

    def close(self) -> None:
        self._closed = True
        if self._reading.acquire(blocking=False):
            try:
                self._pubsub.close()
            finally:
                self._reading.release()
