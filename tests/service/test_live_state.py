"""LiveState: a broken or foreign snapshot is skipped, and the last good one stays in use."""

from __future__ import annotations

import logging
from dataclasses import replace

import numpy as np
import pytest

from models.snapshot import Snapshot
from service.live_state import LiveState
from service.traffic_history import TrafficHistory
from tests.networks import two_edge_network


def test_a_snapshot_with_nan_speeds_is_skipped_and_the_feed_carries_on() -> None:
    net = two_edge_network()
    state = LiveState(net, stale_after_s=5.0, clock=lambda: 0.0)
    good = Snapshot.free_flow(net, seq=1, sim_time=10.0)
    assert state.publish(good)
    broken = replace(good, seq=2, sim_time=11.0, mean_speed=np.array([np.nan, 10.0], np.float32))

    assert not state.publish(broken)

    assert state.rejected == 1
    assert state.latest is not None and state.latest.seq == 1
    slower = replace(good, seq=3, sim_time=12.0, vehicle_count=np.array([1, 0], np.int32), mean_speed=np.array([5.0, 13.89], np.float32))
    assert state.publish(slower)
    assert state.latest.seq == 3
    assert np.all(np.isfinite(state.latest.travel_time))
    assert state.latest.travel_time[0] > net.free_flow_time[0]  # the average moved towards the slower vehicle


def test_a_snapshot_of_another_network_is_counted_as_rejected() -> None:
    net = two_edge_network()
    state = LiveState(net, stale_after_s=5.0, clock=lambda: 0.0)
    foreign = replace(Snapshot.free_flow(net, seq=1, sim_time=1.0), fingerprint="0" * 64)
    assert not state.publish(foreign)
    assert state.rejected == 1 and state.latest is None



def test_a_broken_snapshot_does_not_silence_the_foreign_network_error(caplog: pytest.LogCaptureFixture) -> None:
    net = two_edge_network()
    state = LiveState(net, stale_after_s=5.0, clock=lambda: 0.0)
    good = Snapshot.free_flow(net, seq=1, sim_time=1.0)
    with caplog.at_level(logging.ERROR, logger="edgeroute.service.state"):
        assert not state.publish(replace(good, occupancy=np.array([np.nan, 0.0], np.float32)))
        assert not state.publish(replace(good, seq=2, fingerprint="0" * 64))
        assert not state.publish(replace(good, seq=3, fingerprint="0" * 64))
    messages = [r.getMessage() for r in caplog.records]
    assert len(messages) == 2  # each reason once
    assert "broken" in messages[0] and "occupancy" in messages[0]
    assert "run the bridge on the same scenario" in messages[1]
    assert state.rejected == 3 and state.latest is None


def test_a_published_snapshot_is_checked_where_it_enters_and_never_per_request(monkeypatch: pytest.MonkeyPatch) -> None:
    import models.paths
    from models.paths import CandidateGenerator

    net = two_edge_network()
    state = LiveState(net, stale_after_s=5.0, clock=lambda: 0.0)
    raw = Snapshot.free_flow(net, seq=1, sim_time=10.0)
    checks: list[int] = []
    real = models.paths._check_snapshot
    monkeypatch.setattr(models.paths, "_check_snapshot", lambda n, s: (checks.append(1), real(n, s))[1])
    assert state.publish(raw) and len(checks) == 1
    latest = state.snapshot()
    assert latest.frozen and latest is not raw and not raw.frozen
    generator = CandidateGenerator(net)
    for _ in range(3):
        generator.candidates(0, net.num_junctions - 1, latest, 2)
        models.paths.edge_costs(net, latest)
    assert len(checks) == 1


def test_the_traffic_history_keeps_a_row_an_interval_for_its_horizon_and_restarts_with_the_clock() -> None:
    net = two_edge_network()
    history = TrafficHistory(interval_s=60.0, horizon_s=180.0)
    state = LiveState(net, stale_after_s=5.0, clock=lambda: 0.0, history=history)
    assert history.log() is None
    for seq, sim_time in enumerate([0.0, 30.0, 60.0, 150.0, 200.0, 260.0], start=1):  # rows at 0, 60, 150, 260
        snapshot = Snapshot.free_flow(net, seq=seq, sim_time=sim_time)
        snapshot.occupancy = np.array([sim_time / 1000.0, 0.5], np.float32)
        assert state.publish(snapshot)
    assert history.span() == (150.0, 260.0)  # 0 and 60 are more than 180 s before 260
    log = history.log()
    assert log is not None and log.times.tolist() == [150.0, 260.0]
    assert log.occupancy[:, 0] == pytest.approx([0.15, 0.26]) and log.travel_time is not None
    assert log.max_age_s == 120.0 and list(log(np.array([1, 1]), np.array([300.0, 381.0]))) == [1, -1]
    assert state.publish(Snapshot.free_flow(net, seq=7, sim_time=5.0))  # a new simulation's clock
    assert history.span() == (5.0, 5.0)
    with pytest.raises(ValueError, match="interval_s"):
        TrafficHistory(interval_s=60.0, horizon_s=30.0)
