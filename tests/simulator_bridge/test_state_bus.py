"""The state bus contract, run against both backends, plus Redis specifics on a real redis-server:
round trip, gaps after dropped notifications, and bounded failure when Redis is unreachable."""

from __future__ import annotations

import socket
import threading
import time
import uuid
from collections.abc import Iterator

import numpy as np
import pytest
import redis

from models.errors import RedisUnavailableError
from models.keys import state_channel, state_latest_key, state_seq_key
from models.snapshot import SIGNAL_GREEN, SIGNAL_NONE, Snapshot
from simulator_bridge.redis_client import connect
from simulator_bridge.state_bus import MemoryStateBus, RedisStateBus, StateBus

pytestmark = pytest.mark.redis


def make_snapshot(seq: int, num_edges: int = 6) -> Snapshot:
    rng = np.random.default_rng(seq)
    return Snapshot(
        seq=seq,
        sim_time=28800.0 + seq,
        wall_time=time.time(),
        fingerprint="f" * 64,
        occupancy=rng.random(num_edges),
        vehicle_count=rng.integers(0, 30, num_edges),
        mean_speed=rng.random(num_edges) * 13.9,
        travel_time=rng.random(num_edges) * 60,
        future_usage=rng.integers(0, 50, num_edges),
        signal_state=rng.choice([SIGNAL_NONE, SIGNAL_GREEN], num_edges),
        time_to_green=rng.random(num_edges) * 40,
    )


@pytest.fixture
def redis_client(redis_url: str) -> Iterator[redis.Redis]:
    client = connect(redis_url)
    yield client
    client.close()


@pytest.fixture(params=["memory", "redis"])
def bus(request: pytest.FixtureRequest) -> StateBus:
    if request.param == "memory":
        return MemoryStateBus()
    client = request.getfixturevalue("redis_client")
    # A namespace per test keeps tests from seeing each other's snapshots.
    return RedisStateBus(client, namespace=f"test-{uuid.uuid4().hex[:12]}")


# ---- contract: both backends ----------------------------------------------------------------


def test_empty_bus_has_no_latest_and_times_out(bus: StateBus) -> None:
    assert bus.latest() is None
    with bus.subscribe() as subscription:
        started = time.monotonic()
        assert subscription.next(timeout=0.1) is None
        assert 0.09 <= time.monotonic() - started < 1.0
        assert subscription.gaps_detected == 0


def test_published_snapshot_is_latest(bus: StateBus) -> None:
    first, second = make_snapshot(1), make_snapshot(2)
    bus.publish(first)
    assert bus.latest().equals(first)
    bus.publish(second)
    assert bus.latest().equals(second)


def test_subscriber_first_sees_current_latest_then_each_new_one(bus: StateBus) -> None:
    bus.publish(make_snapshot(1))
    with bus.subscribe() as subscription:
        assert subscription.next(timeout=1.0).seq == 1
        assert subscription.next(timeout=0.05) is None  # nothing new: not the same one again
        for seq in (2, 3, 4):
            published = make_snapshot(seq)
            bus.publish(published)
            assert subscription.next(timeout=1.0).equals(published)
        assert subscription.gaps_detected == 0


def test_slow_reader_gets_newest_and_counts_one_gap(bus: StateBus) -> None:
    with bus.subscribe() as subscription:
        bus.publish(make_snapshot(1))
        assert subscription.next(timeout=1.0).seq == 1
        bus.publish(make_snapshot(2))
        newest = make_snapshot(3)
        bus.publish(newest)  # 2 was replaced before the reader looked
        got = subscription.next(timeout=1.0)
        assert got.equals(newest)
        assert subscription.gaps_detected == 1
        # The notification of 3 may still be queued; it must not yield 3 twice or count again.
        assert subscription.next(timeout=0.1) is None
        assert subscription.gaps_detected == 1


def test_blocked_reader_wakes_on_publish(bus: StateBus) -> None:
    with bus.subscribe() as subscription:
        got: list[Snapshot | None] = []
        reader = threading.Thread(target=lambda: got.append(subscription.next(timeout=5.0)))
        reader.start()
        time.sleep(0.1)
        started = time.monotonic()
        bus.publish(make_snapshot(1))
        reader.join(timeout=5.0)
        assert got and got[0] is not None and got[0].seq == 1
        assert time.monotonic() - started < 1.0


def test_close_unblocks_a_waiting_reader(bus: StateBus) -> None:
    subscription = bus.subscribe()
    got: list[Snapshot | None] = []
    reader = threading.Thread(target=lambda: got.append(subscription.next(timeout=5.0)))
    reader.start()
    time.sleep(0.1)
    started = time.monotonic()
    subscription.close()
    reader.join(timeout=5.0)
    assert not reader.is_alive()
    assert got == [None]
    assert time.monotonic() - started < 2.0
    assert subscription.next(timeout=0.01) is None


def test_snapshots_from_the_bus_are_read_only(bus: StateBus) -> None:
    bus.publish(make_snapshot(1))
    with pytest.raises(ValueError, match="read-only"):
        bus.latest().vehicle_count[0] = 99


def test_every_subscriber_gets_every_snapshot(bus: StateBus) -> None:
    subscriptions = [bus.subscribe() for _ in range(3)]
    for seq in (1, 2):
        bus.publish(make_snapshot(seq))
        assert [s.next(timeout=1.0).seq for s in subscriptions] == [seq, seq, seq]
    for s in subscriptions:
        s.close()


# ---- Redis specifics ------------------------------------------------------------------------


def test_redis_round_trip_through_keys(redis_client: redis.Redis, redis_url: str) -> None:
    namespace = f"test-{uuid.uuid4().hex[:12]}"
    bus = RedisStateBus(redis_client, namespace=namespace)
    snapshot = make_snapshot(41, num_edges=5700)
    bus.publish(snapshot)
    # A separate client sees exactly the wire bytes and the seq key written by the transaction.
    other = connect(redis_url)
    assert other.get(state_latest_key(namespace)) == snapshot.to_bytes()
    assert other.get(state_seq_key(namespace)) == b"41"
    decoded = RedisStateBus(other, namespace=namespace).latest()
    assert decoded.equals(snapshot)
    assert decoded.num_edges == 5700
    other.close()


def test_publish_notifies_with_the_seq(redis_client: redis.Redis) -> None:
    namespace = f"test-{uuid.uuid4().hex[:12]}"
    listener = redis_client.pubsub(ignore_subscribe_messages=True)
    listener.subscribe(state_channel(namespace))
    listener.get_message(timeout=1.0)
    RedisStateBus(redis_client, namespace=namespace).publish(make_snapshot(9))
    message = None
    deadline = time.monotonic() + 2
    while message is None and time.monotonic() < deadline:
        message = listener.get_message(timeout=0.5)
    assert message is not None and message["data"] == b"9"
    listener.close()


def _kill_pubsub_connections(admin: redis.Redis, channel: str) -> None:
    """Drop every subscriber connection of ``channel`` (what a network blip or a server-side
    client-output-buffer eviction does), and wait until the server has none."""
    admin.execute_command("CLIENT", "KILL", "TYPE", "pubsub")
    deadline = time.monotonic() + 2
    while admin.pubsub_numsub(channel)[0][1] != 0:
        if time.monotonic() > deadline:
            pytest.fail("subscriber connection was not dropped")
        time.sleep(0.01)


def test_dropped_notification_is_detected_by_the_next_one(redis_client: redis.Redis, redis_url: str) -> None:
    namespace = f"test-{uuid.uuid4().hex[:12]}"
    publisher = RedisStateBus(redis_client, namespace=namespace)
    subscription = RedisStateBus(connect(redis_url), namespace=namespace).subscribe()
    publisher.publish(make_snapshot(1))
    assert subscription.next(timeout=1.0).seq == 1

    _kill_pubsub_connections(redis_client, publisher.channel)
    publisher.publish(make_snapshot(2))  # nobody is subscribed: this notification is lost

    got: list[Snapshot | None] = []
    reader = threading.Thread(target=lambda: got.append(subscription.next(timeout=5.0)))
    reader.start()
    # The reader reconnects and re-subscribes by itself; publish 3 once it listens again.
    deadline = time.monotonic() + 3
    while redis_client.pubsub_numsub(publisher.channel)[0][1] != 1:
        if time.monotonic() > deadline:
            pytest.fail("subscriber did not re-subscribe after its connection dropped")
        time.sleep(0.01)
    newest = make_snapshot(3)
    publisher.publish(newest)
    reader.join(timeout=5.0)
    assert got and got[0] is not None and got[0].equals(newest)
    assert subscription.gaps_detected == 1
    subscription.close()


def test_lost_last_notification_is_found_when_the_wait_times_out(redis_client: redis.Redis, redis_url: str) -> None:
    namespace = f"test-{uuid.uuid4().hex[:12]}"
    publisher = RedisStateBus(redis_client, namespace=namespace)
    subscription = RedisStateBus(connect(redis_url), namespace=namespace).subscribe()
    publisher.publish(make_snapshot(1))
    assert subscription.next(timeout=1.0).seq == 1
    _kill_pubsub_connections(redis_client, publisher.channel)
    lost = make_snapshot(2)
    publisher.publish(lost)  # no further publish follows: only re-reading can find it
    got = subscription.next(timeout=0.3)
    assert got is not None and got.equals(lost)
    assert subscription.gaps_detected == 1
    subscription.close()


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]  # closed again when the block ends: nothing listens there


def test_unreachable_redis_fails_fast_with_one_line_error() -> None:
    url = f"redis://127.0.0.1:{_closed_port()}/0"
    started = time.monotonic()
    with pytest.raises(RedisUnavailableError) as info:
        connect(url)
    assert time.monotonic() - started < 3.0
    message = str(info.value)
    assert "\n" not in message
    assert url in message and "redis-server" in message


def test_frozen_redis_fails_within_the_timeouts() -> None:
    """A server that accepts connections but never answers (frozen process) must not hang us."""
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen(8)
        url = f"redis://127.0.0.1:{server.getsockname()[1]}/0"
        started = time.monotonic()
        with pytest.raises(RedisUnavailableError, match="cannot reach Redis"):
            connect(url, socket_timeout=0.2, connect_timeout=0.2, retries=1)
        elapsed = time.monotonic() - started
    # Bound from the redis_client docstring: (retries + 1) * (connect + socket timeout) + backoff.
    assert elapsed < 2 * (0.2 + 0.2) + 0.25 + 0.5


def test_malformed_redis_url_is_a_clear_error() -> None:
    with pytest.raises(RedisUnavailableError, match="bad Redis URL"):
        connect("http://localhost:6379")


def test_redis_password_is_not_echoed() -> None:
    url = f"redis://user:hunter2@127.0.0.1:{_closed_port()}/0"
    with pytest.raises(RedisUnavailableError) as info:
        connect(url)
    assert "hunter2" not in str(info.value)


def test_bus_calls_after_the_server_vanished_raise_redis_unavailable(tmp_path) -> None:
    import shutil
    import subprocess

    port = _closed_port()
    server = subprocess.Popen(
        [shutil.which("redis-server"), "--port", str(port), "--bind", "127.0.0.1", "--save", "", "--dir", str(tmp_path)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 10
        while True:
            try:
                client = connect(f"redis://127.0.0.1:{port}/0")
                break
            except RedisUnavailableError:
                if time.monotonic() > deadline:
                    pytest.fail("throwaway redis-server did not start")
                time.sleep(0.05)
        bus = RedisStateBus(client)
        bus.publish(make_snapshot(1))
    finally:
        server.terminate()
        server.wait(timeout=10)
    started = time.monotonic()
    with pytest.raises(RedisUnavailableError, match="cannot reach Redis"):
        bus.publish(make_snapshot(2))
    with pytest.raises(RedisUnavailableError):
        bus.latest()
    assert time.monotonic() - started < 5.0



class _FailingPubSub:
    """A pub/sub whose SUBSCRIBE fails (``fail_on="subscribe"``) or is never confirmed."""

    def __init__(self, fail_on: str) -> None:
        self.fail_on = fail_on
        self.closed = 0

    def subscribe(self, channel: str) -> None:
        if self.fail_on == "subscribe":
            raise redis.ConnectionError("Connection reset by peer")

    def get_message(self, timeout: float = 0.0) -> None:
        return None

    def close(self) -> None:
        self.closed += 1


@pytest.mark.parametrize("fail_on", ["subscribe", "confirmation"])
def test_a_subscribe_that_fails_gives_its_connection_back(fail_on: str, monkeypatch: pytest.MonkeyPatch) -> None:
    # The caller gets an exception, not a subscription it could close: the connection SUBSCRIBE
    # took must be closed before the error leaves the constructor.
    monkeypatch.setattr("simulator_bridge.state_bus.RedisStateSubscription._SUBSCRIBE_CONFIRM_TIMEOUT_S", 0.05)
    client = redis.Redis(host="127.0.0.1", port=_closed_port())
    pubsub = _FailingPubSub(fail_on)
    monkeypatch.setattr(client, "pubsub", lambda: pubsub)
    bus = RedisStateBus(client, namespace="leak")
    expected = "Connection reset by peer" if fail_on == "subscribe" else "no confirmation of SUBSCRIBE"
    with pytest.raises(RedisUnavailableError, match=expected):
        bus.subscribe()
    assert pubsub.closed == 1
