"""The cycle-averaged travel times the planner and the training environment plan on, against
numbers worked out by hand."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from models.errors import SnapshotFormatError
from models.snapshot import ARRAY_FIELDS, Snapshot
from models.travel_time import TravelTimeSmoother
from tests.models.test_paths import AB, AC, BD, hand_network

TAU = 90.0
EPS = 0.1  # the prior, in vehicles at the speed limit (AB's and BD's limit: 20 m/s)


def at(network, sim_time: float, speed_ab: float, vehicles_ab: float = 1.0, speed_bd: float = 20.0) -> Snapshot:
    """A snapshot with ``vehicles_ab`` vehicles on AB at ``speed_ab`` and one on BD; SUMO reports an
    empty edge at its speed limit, so ``vehicles_ab=0`` must come with ``speed_ab=20``."""
    snapshot = Snapshot.free_flow(network, sim_time=sim_time)
    speed = network.speed_limit.copy()
    speed[AB], speed[BD] = speed_ab, speed_bd
    count = np.zeros(network.num_edges, dtype=snapshot.vehicle_count.dtype)
    count[AB], count[BD] = vehicles_ab, 1
    return dataclasses.replace(
        snapshot, mean_speed=speed, vehicle_count=count, travel_time=network.length / np.maximum(speed, 1e-3)
    )


def test_the_first_snapshot_starts_the_average_at_its_own_speeds() -> None:
    network = hand_network()
    smoothed = TravelTimeSmoother(network, time_constant_s=TAU).update(at(network, 100.0, speed_ab=10.0))
    # AB: one vehicle at 10 m/s and the 0.1-vehicle prior at 20 m/s: v̄ = (10 + 2) / 1.1 = 10.909 m/s,
    # so 200 m take 18.333 s. BD: one vehicle at its limit, 200 m at 20 m/s.
    assert smoothed.travel_time[AB] == pytest.approx(200 / (12 / 1.1))
    assert smoothed.travel_time[AB] == pytest.approx(18.3333, abs=1e-4)
    assert smoothed.travel_time[BD] == pytest.approx(10.0)
    # Edges nobody drives are at their speed limit: AC, 300 m at 15 m/s.
    assert smoothed.travel_time[AC] == pytest.approx(20.0)


def test_a_red_phase_is_averaged_with_the_green_one_by_simulated_time() -> None:
    network = hand_network()
    smoother = TravelTimeSmoother(network, time_constant_s=TAU)
    smoother.update(at(network, 0.0, speed_ab=20.0))
    # 45 s later the queue of one vehicle on AB stands still: α = 1 - exp(-45/90) = 0.39347;
    # S stays 1.1 vehicles, D = 22 + 0.39347 * (2 - 22) = 14.1306, v̄ = 12.8460 m/s, so AB takes
    # 200 / 12.846 = 15.569 s, not the 200 s SUMO's last step reports (200 m at the 1 m/s floor).
    smoothed = smoother.update(at(network, 45.0, speed_ab=0.0))
    alpha = 1 - math.exp(-45 / 90)
    assert alpha == pytest.approx(0.393469, abs=1e-6)
    assert smoother.averaged_speed[AB] == pytest.approx(14.1306 / 1.1, abs=1e-4)
    assert smoothed.travel_time[AB] == pytest.approx(15.5690, abs=1e-4)
    # Everything else is the live snapshot's, unchanged.
    assert smoothed.mean_speed[AB] == 0.0 and smoothed.sim_time == 45.0


def test_an_empty_edge_keeps_what_its_last_vehicles_drove_and_relaxes_to_its_limit() -> None:
    network = hand_network()
    smoother = TravelTimeSmoother(network, time_constant_s=TAU)
    smoother.update(at(network, 0.0, speed_ab=4.0, vehicles_ab=3.0))
    # Three vehicles crawl at 4 m/s: S = 3.1, D = 12 + 2 = 14, v̄ = 4.516 m/s.
    assert smoother.averaged_speed[AB] == pytest.approx(14 / 3.1)
    # Then AB is empty (SUMO reports 20 m/s) for 90 s = τ: the crawl's weight falls to 3·e⁻¹ = 1.104
    # vehicles against the prior's 0.1, so S = 0.1 + 3e⁻¹ = 1.2036, D = 2 + 12e⁻¹ = 6.4146 and v̄ = 5.329 m/s. An
    # average of the reported speeds would be back at 4 + 16·(1 − e⁻¹) = 14.11 m/s.
    smoother.update(at(network, 90.0, speed_ab=20.0, vehicles_ab=0.0))
    decay = math.exp(-1.0)
    assert smoother.averaged_speed[AB] == pytest.approx((2 + 12 * decay) / (0.1 + 3 * decay))
    assert smoother.averaged_speed[AB] == pytest.approx(5.3293, abs=1e-4)
    # Ten τ later the prior has it: v̄ → 20 m/s.
    smoother.update(at(network, 990.0, speed_ab=20.0, vehicles_ab=0.0))
    assert smoother.averaged_speed[AB] == pytest.approx(20.0, abs=0.02)


def test_more_vehicles_weigh_more() -> None:
    network = hand_network()
    smoother = TravelTimeSmoother(network, time_constant_s=TAU)
    smoother.update(at(network, 0.0, speed_ab=20.0, vehicles_ab=1.0))
    # 90 s later nine vehicles queue at 2 m/s. α = 1 − e⁻¹ = 0.63212:
    # S = 1.1 + α·(9.1 − 1.1) = 6.1570, D = 22 + α·(20 − 22) = 20.7358, v̄ = 3.3678 m/s.
    smoother.update(at(network, 90.0, speed_ab=2.0, vehicles_ab=9.0))
    alpha = 1 - math.exp(-1.0)
    assert smoother.averaged_speed[AB] == pytest.approx((22 + alpha * (20 - 22)) / (1.1 + alpha * 8))
    assert smoother.averaged_speed[AB] == pytest.approx(3.3678, abs=1e-4)


def test_the_average_does_not_depend_on_how_often_snapshots_come() -> None:
    network = hand_network()
    every_second, every_ten = TravelTimeSmoother(network), TravelTimeSmoother(network)
    every_second.update(at(network, 0.0, speed_ab=20.0))
    every_ten.update(at(network, 0.0, speed_ab=20.0))
    for t in range(1, 61):
        every_second.update(at(network, float(t), speed_ab=4.0))
    for t in range(10, 61, 10):
        every_ten.update(at(network, float(t), speed_ab=4.0))
    # One vehicle at a constant 4 m/s since t = 0: S = 1.1 throughout, D(60) = 6 + 16·exp(-60/90)
    # = 14.2150, v̄ = 12.9227 m/s either way.
    expected = (6 + 16 * math.exp(-60 / 90)) / 1.1
    assert every_second.averaged_speed[AB] == pytest.approx(expected)
    assert every_ten.averaged_speed[AB] == pytest.approx(expected)


def test_a_standing_queue_is_floored_and_time_going_back_restarts() -> None:
    network = hand_network()
    smoother = TravelTimeSmoother(network, time_constant_s=TAU)
    smoother.update(at(network, 0.0, speed_ab=0.0, vehicles_ab=50.0))
    # Fifty vehicles stopped since the start: v̄ = 2 / 50.1 = 0.04 m/s, floored at 1 m/s: 200 s.
    assert smoother.update(at(network, 30.0, speed_ab=0.0, vehicles_ab=50.0)).travel_time[AB] == pytest.approx(200.0)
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
    with pytest.raises(ValueError, match="prior_vehicles must be a positive"):
        TravelTimeSmoother(network, prior_vehicles=-1.0)
    other = Snapshot.free_flow(hand_network())
    other = dataclasses.replace(
        other, **{name: getattr(other, name)[:3] for name in ARRAY_FIELDS}
    )
    with pytest.raises(ValueError, match="snapshot has 3 edges but the smoother's network has 6"):
        TravelTimeSmoother(network).update(other)


@pytest.mark.parametrize(
    ("speed_ab", "vehicles_ab", "message"),
    [
        (math.nan, 1.0, r"1 negative or non-finite mean_speed values \(first on edge 'AB': nan\)"),
        # No vehicles at an infinite speed: 0 * inf is NaN in the weighted sum.
        (math.inf, 0.0, r"1 negative or non-finite mean_speed values \(first on edge 'AB': inf\)"),
    ],
)
def test_a_broken_speed_is_refused_and_leaves_the_average_as_it_was(speed_ab: float, vehicles_ab: float, message: str) -> None:
    network = hand_network()
    smoother = TravelTimeSmoother(network, time_constant_s=TAU)
    smoother.update(at(network, 0.0, speed_ab=20.0))
    before = smoother.averaged_speed.copy()
    with pytest.raises(SnapshotFormatError, match=message):
        smoother.update(at(network, 45.0, speed_ab=speed_ab, vehicles_ab=vehicles_ab))
    np.testing.assert_array_equal(smoother.averaged_speed, before)
    # The next good snapshot smooths exactly as if the broken one had never come (as in
    # test_a_red_phase_is_averaged_with_the_green_one_by_simulated_time).
    smoothed = smoother.update(at(network, 45.0, speed_ab=0.0))
    assert np.isfinite(smoothed.travel_time).all()
    assert smoothed.travel_time[AB] == pytest.approx(15.5690, abs=1e-4)


def test_a_broken_sim_time_is_refused_before_it_freezes_the_average() -> None:
    network = hand_network()
    smoother = TravelTimeSmoother(network, time_constant_s=TAU)
    smoother.update(at(network, 0.0, speed_ab=20.0))
    with pytest.raises(SnapshotFormatError, match=r"sim_time nan; the bridge must publish finite simulated seconds"):
        smoother.update(at(network, math.nan, speed_ab=0.0))
    assert smoother.update(at(network, 45.0, speed_ab=0.0)).travel_time[AB] == pytest.approx(15.5690, abs=1e-4)
