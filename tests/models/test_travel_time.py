"""The cycle-averaged travel times the planner and the training environment plan on, against
numbers worked out by hand."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from models.snapshot import Snapshot
from models.travel_time import TravelTimeSmoother
from tests.models.test_paths import AB, BD, hand_network

TAU = 90.0


def at(network, sim_time: float, speed_ab: float, speed_bd: float = 20.0) -> Snapshot:
    snapshot = Snapshot.free_flow(network, sim_time=sim_time)
    speed = network.speed_limit.copy()
    speed[AB], speed[BD] = speed_ab, speed_bd
    return dataclasses.replace(snapshot, mean_speed=speed, travel_time=network.length / np.maximum(speed, 1e-3))


def test_the_first_snapshot_starts_the_average_at_its_own_speeds() -> None:
    network = hand_network()
    smoothed = TravelTimeSmoother(network, time_constant_s=TAU).update(at(network, 100.0, speed_ab=10.0))
    # AB: 200 m at 10 m/s; BD: 200 m at 20 m/s.
    assert smoothed.travel_time[AB] == pytest.approx(20.0)
    assert smoothed.travel_time[BD] == pytest.approx(10.0)


def test_a_red_phase_is_averaged_with_the_green_one_by_simulated_time() -> None:
    network = hand_network()
    smoother = TravelTimeSmoother(network, time_constant_s=TAU)
    smoother.update(at(network, 0.0, speed_ab=20.0))
    # 45 s later the queue on AB stands still (speed 0): α = 1 - exp(-45/90) = 0.39347,
    # v̄ = 20 + 0.39347 * (0 - 20) = 12.131 m/s, so AB takes 200 / 12.131 = 16.487 s, not the
    # 200 s SUMO's last step reports (200 m at the 1 m/s queue floor).
    smoothed = smoother.update(at(network, 45.0, speed_ab=0.0))
    alpha = 1 - math.exp(-45 / 90)
    assert alpha == pytest.approx(0.393469, abs=1e-6)
    assert smoother.averaged_speed[AB] == pytest.approx(12.1306, abs=1e-4)
    assert smoothed.travel_time[AB] == pytest.approx(16.4873, abs=1e-4)
    # Everything else is the live snapshot's, unchanged.
    assert smoothed.mean_speed[AB] == 0.0 and smoothed.sim_time == 45.0


def test_the_average_does_not_depend_on_how_often_snapshots_come() -> None:
    network = hand_network()
    every_second, every_ten = TravelTimeSmoother(network), TravelTimeSmoother(network)
    every_second.update(at(network, 0.0, speed_ab=20.0))
    every_ten.update(at(network, 0.0, speed_ab=20.0))
    for t in range(1, 61):
        every_second.update(at(network, float(t), speed_ab=4.0))
    for t in range(10, 61, 10):
        every_ten.update(at(network, float(t), speed_ab=4.0))
    # A constant speed since t = 0: v̄(60) = 4 + (20 - 4) * exp(-60/90) = 12.2150 either way.
    expected = 4 + 16 * math.exp(-60 / 90)
    assert every_second.averaged_speed[AB] == pytest.approx(expected)
    assert every_ten.averaged_speed[AB] == pytest.approx(expected)


def test_a_standing_queue_is_floored_and_time_going_back_restarts() -> None:
    network = hand_network()
    smoother = TravelTimeSmoother(network, time_constant_s=TAU)
    smoother.update(at(network, 0.0, speed_ab=0.0))
    # Stopped since the start: the average is 0 and the travel time is length / 1 m/s.
    assert smoother.update(at(network, 30.0, speed_ab=0.0)).travel_time[AB] == pytest.approx(200.0)
    # A reloaded simulation goes back in time: the history no longer applies.
    assert smoother.update(at(network, 10.0, speed_ab=20.0)).travel_time[AB] == pytest.approx(10.0)
    smoother.reset()
    assert smoother.averaged_speed is None
    # The same simulated second twice adds nothing.
    smoother.update(at(network, 0.0, speed_ab=20.0))
    assert smoother.update(at(network, 0.0, speed_ab=0.0)).travel_time[AB] == pytest.approx(10.0)


def test_bad_arguments_say_what_is_wrong() -> None:
    network = hand_network()
    with pytest.raises(ValueError, match="time_constant_s must be a positive"):
        TravelTimeSmoother(network, time_constant_s=0.0)
    other = Snapshot.free_flow(hand_network())
    other = dataclasses.replace(
        other, **{name: getattr(other, name)[:3] for name in ("occupancy", "vehicle_count", "mean_speed", "travel_time",
                                                               "future_usage", "signal_state", "time_to_green")}
    )  # fmt: skip
    with pytest.raises(ValueError, match="snapshot has 3 edges but the smoother's network has 6"):
        TravelTimeSmoother(network).update(other)
