"""Behaviour classifier on hand-made traversals, traversal splitting, and the live estimator."""

from __future__ import annotations

import math

import numpy as np
import pytest

from models.behaviour import (
    INDICATORS,
    Behaviour,
    BehaviourEstimator,
    BehaviourThresholds,
    EstimatorConfig,
    G,
    TelemetrySample,
    behaviour_score,
    classify_traversal,
    classify_traversals,
    free_movement_share,
    sample_indicators,
)
from models.errors import TrajectoryError
from models.network import RoadNetwork
from models.profiling import DriverProfile
from models.trajectory import TrajectoryRecords

LIMIT = 13.89  # 50 km/h


def calm(n: int) -> dict[str, np.ndarray]:
    return {
        "longitudinal_acceleration": np.full(n, 0.5),
        "lateral_acceleration": np.full(n, 0.2),
        "time_headway": np.full(n, 2.0),
        "longitudinal_speed": np.full(n, 12.0),
    }


def test_published_thresholds_in_si_units() -> None:
    t = BehaviourThresholds()
    assert t.harsh_acceleration_mps2 == pytest.approx(3.432, abs=1e-3)
    assert t.harsh_braking_mps2 == pytest.approx(-4.413, abs=1e-3)
    assert t.sharp_turn_mps2 == pytest.approx(4.903, abs=1e-3)
    assert list(t.min_shares) == [0.05, 0.05, 0.05, 0.10, 0.10]


def test_calm_traversal_is_normal_with_zero_score() -> None:
    result = classify_traversal(**calm(20), speed_limit=LIMIT)
    assert result.label is Behaviour.NORMAL and result.score == 0.0 and result.samples == 20


@pytest.mark.parametrize(
    ("field", "value", "count", "n", "label", "score"),
    [
        ("longitudinal_acceleration", 4.0, 2, 20, Behaviour.AGGRESSIVE, 2.0),  # 10 % rapid starts / 5 %
        ("longitudinal_acceleration", 4.0, 1, 40, Behaviour.NORMAL, 0.5),  # one 0.1 s spike in 4 s
        ("longitudinal_acceleration", -5.0, 3, 20, Behaviour.AGGRESSIVE, 3.0),  # hard braking 15 %
        ("longitudinal_acceleration", -4.0, 10, 20, Behaviour.NORMAL, 0.0),  # firm but under 0.45 g
        ("lateral_acceleration", -5.5, 1, 20, Behaviour.AGGRESSIVE, 1.0),  # sharp turn, exactly 5 %
        ("time_headway", 0.8, 3, 20, Behaviour.AGGRESSIVE, 1.5),  # tailgating 15 % / 10 %
        ("time_headway", 0.8, 1, 20, Behaviour.NORMAL, 0.5),
        ("longitudinal_speed", 16.0, 2, 20, Behaviour.AGGRESSIVE, 1.0),  # 16 > 1.1 * 13.89 for 10 %
        ("longitudinal_speed", 15.0, 20, 20, Behaviour.NORMAL, 0.0),  # within the 10 % margin
    ],
)
def test_hand_made_traversals(field: str, value: float, count: int, n: int, label: Behaviour, score: float) -> None:
    samples = calm(n)
    samples[field][:count] = value
    result = classify_traversal(**samples, speed_limit=LIMIT)
    assert result.label is label
    assert result.score == pytest.approx(score)


def test_headway_in_a_creeping_queue_and_without_a_leader_is_not_tailgating() -> None:
    samples = calm(10)
    samples["time_headway"][:] = 0.5
    samples["longitudinal_speed"][:] = 2.0  # queue, below headway_min_speed_mps
    queued = classify_traversal(**samples, speed_limit=LIMIT)
    assert queued.score == 0.0 and queued.label is Behaviour.UNINFORMATIVE  # not tailgating, and no evidence
    samples = calm(10)
    samples["time_headway"][:] = math.inf
    assert classify_traversal(**samples, speed_limit=LIMIT).score == 0.0


def queued_aggressive_driver(n: int = 40) -> dict[str, np.ndarray]:
    """An aggressive driver stuck in a queue: stop-and-go at 0-4 m/s, 0.4 s behind the leader.

    Every style indicator is out of reach: speed far under the limit, headway only at creeping
    speed, and the leader caps acceleration at 2.5 m/s² and braking at -3 m/s².
    """
    speed = np.tile([0.0, 1.0, 2.0, 3.0, 4.0, 3.0, 2.0, 1.0], n // 8)
    return {
        "longitudinal_acceleration": np.tile([2.5, 2.0, 2.0, 2.0, -1.0, -2.0, -2.0, -3.0], n // 8),
        "lateral_acceleration": np.full(n, 0.1),
        "time_headway": np.where(speed > 0.1, 0.4, np.inf),
        "longitudinal_speed": speed,
    }


def test_a_queued_aggressive_driver_is_uninformative_not_normal() -> None:
    result = classify_traversal(**queued_aggressive_driver(), speed_limit=LIMIT)
    assert result.score == 0.0 and result.free_share == 0.0
    assert result.label is Behaviour.UNINFORMATIVE and not result.informative


def test_free_movement_share_by_hand() -> None:
    # 5 m/s counts as free (>=), 4.99 does not: 3 of 5 samples.
    assert free_movement_share(np.array([0.0, 4.99, 5.0, 8.0, 12.0])) == pytest.approx(0.6)
    assert free_movement_share(np.zeros(0)) == 0.0


def test_free_movement_boundary_is_30_percent_of_the_samples() -> None:
    samples = calm(20)
    samples["longitudinal_speed"][:14] = 1.0  # 6 of 20 at 12 m/s: exactly the 30 % needed
    assert classify_traversal(**samples, speed_limit=LIMIT).label is Behaviour.NORMAL
    samples["longitudinal_speed"][14] = 1.0  # 5 of 20 free
    assert classify_traversal(**samples, speed_limit=LIMIT).label is Behaviour.UNINFORMATIVE
    # The rule can be switched off.
    assert classify_traversal(**samples, speed_limit=LIMIT, thresholds=BehaviourThresholds(min_free_share=0.0)).label is Behaviour.NORMAL


def test_aggression_in_a_queue_is_still_aggressive() -> None:
    samples = queued_aggressive_driver()
    samples["longitudinal_acceleration"][:4] = -6.0  # hard braking on 10 % of the samples
    result = classify_traversal(**samples, speed_limit=LIMIT)
    assert result.label is Behaviour.AGGRESSIVE and result.score == pytest.approx(2.0) and result.informative


def test_unknown_speed_limit_never_counts_as_speeding() -> None:
    samples = calm(10)
    samples["longitudinal_speed"][:] = 40.0
    assert classify_traversal(**samples).label is Behaviour.NORMAL


def test_sample_indicators_columns() -> None:
    flags = sample_indicators(np.array([3.5, -4.5, 0.0, 0.0, 0.0]), np.array([0.0, 0.0, 0.5 * G, 0.0, 0.0]),
                              np.array([2.0, 2.0, 2.0, 0.9, 2.0]), np.array([10.0, 10.0, 10.0, 10.0, 20.0]), LIMIT)
    assert (flags == np.eye(5, dtype=bool)).all()
    assert INDICATORS[4] == "speeding"


def test_behaviour_score_by_hand() -> None:
    shares = np.array([[0.02, 0.0, 0.0, 0.05, 0.0], [0.0, 0.0, 0.0, 0.0, 0.3]])
    assert behaviour_score(shares) == pytest.approx([0.5, 3.0])


def network(speed_limit: float = LIMIT) -> RoadNetwork:
    shapes = (np.array([[0.0, 0.0], [100.0, 0.0]]), np.array([[100.0, 0.0], [200.0, 0.0]]))
    return RoadNetwork(
        junction_ids=("J0", "J1", "J2"), junction_xy=np.array([[0.0, 0.0], [100.0, 0.0], [200.0, 0.0]]),
        roundabout_junction=np.zeros(3, bool), edge_ids=("e0", "e1"), edge_from=np.array([0, 1], np.int32),
        edge_to=np.array([1, 2], np.int32), lanes=np.array([1, 2], np.int16), length=np.array([100.0, 100.0]),
        speed_limit=np.full(2, speed_limit), road_type=np.zeros(2, np.int8), complexity=np.zeros(2, np.int8),
        signalised=np.zeros(2, bool), tls_id=("", ""), tls_link_index=np.full(2, -1, np.int32), edge_shapes=shapes,
    )


def records_for(edges: list[int], aggressive: list[bool], n: int = 20, gap_after: int | None = None) -> TrajectoryRecords:
    acc = []
    for flag in aggressive:
        a = np.full(n, 0.3)
        if flag:
            a[:4] = 4.0  # 20 % rapid starts
        acc.append(a)
    total = n * len(edges)
    t = np.arange(total) * 0.1
    if gap_after is not None:
        t[gap_after * n:] += 10.0
    return TrajectoryRecords.from_columns(
        timestamp=t, longitudinal_position=np.zeros(total), lateral_position=np.zeros(total),
        longitudinal_acceleration=np.concatenate(acc), lateral_acceleration=np.zeros(total),
        time_headway=np.full(total, np.inf), longitudinal_speed=np.full(total, 10.0),
        edge=np.repeat(edges, n), occupancy=np.full(total, 0.4),
    )


def test_classify_traversals_splits_runs_and_labels_them() -> None:
    records = records_for([0, 1, 1, 0], [False, True, True, False], gap_after=2)
    traversals = classify_traversals(records, network())
    # e1 twice in a row is one traversal unless a time gap splits it: here the gap does.
    assert list(traversals.start) == [0, 20, 40, 60] and list(traversals.stop) == [20, 40, 60, 80]
    assert list(traversals.edge) == [0, 1, 1, 0]
    assert traversals.labels() == ["normal", "aggressive", "aggressive", "normal"]
    assert traversals.score[1] == pytest.approx(4.0)
    assert traversals.mean_occupancy == pytest.approx([0.4] * 4)
    merged = classify_traversals(records_for([0, 1, 1, 0], [False, True, True, False]), network())
    assert list(merged.start) == [0, 20, 60]


def test_classify_traversals_marks_queued_traversals_uninformative() -> None:
    records = records_for([0, 1, 0], [False, False, True])
    records.longitudinal_speed[20:40] = 2.0  # queued on e1: 0.3 m/s² and no indicator, but no room to show style
    records.longitudinal_speed[40:55] = 2.0  # queued on 75 % of the last traversal, where it starts hard
    traversals = classify_traversals(records, network())
    assert traversals.free_share == pytest.approx([1.0, 0.0, 0.25])
    assert list(traversals.constrained) == [False, True, True]
    assert traversals.labels() == ["normal", "uninformative", "aggressive"]
    assert list(traversals.uninformative) == [False, True, False]


def test_classify_traversals_uses_each_edges_speed_limit() -> None:
    records = records_for([0], [False])
    assert classify_traversals(records, network(speed_limit=8.0)).aggressive[0]  # 10 m/s > 1.1 * 8
    assert not classify_traversals(records, network(speed_limit=13.89)).aggressive[0]


def test_classify_traversals_refuses_unmatched_records() -> None:
    records = records_for([0], [False])
    records.edge[3] = -1
    with pytest.raises(TrajectoryError, match="map-match"):
        classify_traversals(records, network())


def feed(estimator: BehaviourEstimator, start: float, seconds: float, acc: float) -> None:
    for i in range(int(seconds * 10)):
        estimator.update(TelemetrySample(start + i * 0.1, acc, 0.1, 2.0, 12.0, LIMIT))


def profile(normal_on_straight: int, total_on_straight: int) -> DriverProfile:
    return DriverProfile(
        preferences={"road_type": "straight", "lanes": "two", "complexity": "simple", "traffic": "low"},
        confidence={}, traversals=200, normal_share=0.5,
        counts={"road_type": {"straight": {"traversals": total_on_straight, "normal": normal_on_straight},
                              "curved": {"traversals": 100, "normal": 10}}},
    )


def test_estimator_follows_a_sliding_window() -> None:
    est = BehaviourEstimator()
    assert not est.update({"timestamp": 0.0, "longitudinal_acceleration": 0.0, "lateral_acceleration": 0.0}).ready
    feed(est, 0.1, 30.0, 0.3)
    assert est.current.ready and est.current.label is Behaviour.NORMAL
    feed(est, 30.1, 3.0, 4.0)  # 3 s of rapid starts: 30 of ~300 samples in the window
    assert est.current.label is Behaviour.AGGRESSIVE
    assert est.current.indicator_shares["harsh_acceleration"] == pytest.approx(30 / est.current.samples)
    assert est.current.window_s == pytest.approx(30.0, abs=0.11)
    feed(est, 33.1, 31.0, 0.3)  # the burst slides out of the window
    assert est.current.label is Behaviour.NORMAL and est.current.score == 0.0


def test_estimator_rejects_out_of_order_and_non_finite_samples() -> None:
    est = BehaviourEstimator()
    est.update(TelemetrySample(5.0, 0.0, 0.0))
    with pytest.raises(TrajectoryError, match="time order"):
        est.update(TelemetrySample(4.0, 0.0, 0.0))
    with pytest.raises(TrajectoryError, match="non-finite"):
        est.update(TelemetrySample(6.0, math.nan, 0.0))
    est.reset()
    assert est.update(TelemetrySample(1.0, 0.0, 0.0)).samples == 1


def test_diverges_when_aggressive_where_the_profile_expects_normal() -> None:
    est = BehaviourEstimator()
    feed(est, 0.0, 10.0, 4.0)
    assert est.current.label is Behaviour.AGGRESSIVE
    calm_on_straight = profile(normal_on_straight=90, total_on_straight=100)
    assert est.expected_normal_share(calm_on_straight, {"road_type": "straight"}) == pytest.approx(91 / 102)
    assert est.diverges_from(calm_on_straight, {"road_type": "straight"})
    # On curved roads this driver is aggressive anyway: no surprise, no re-plan.
    assert est.expected_normal_share(calm_on_straight, {"road_type": "curved"}) == pytest.approx(11 / 102)
    assert not est.diverges_from(calm_on_straight, {"road_type": "curved"})
    # Without road attributes the overall normal share (0.5) decides.
    assert est.diverges_from(calm_on_straight)
    calm_est = BehaviourEstimator()
    feed(calm_est, 0.0, 10.0, 0.3)
    assert not calm_est.diverges_from(calm_on_straight, {"road_type": "straight"})


def test_live_samples_from_json_like_mappings() -> None:
    est = BehaviourEstimator()
    got = est.update({"timestamp": 1.0, "longitudinal_acceleration": 0.2, "lateral_acceleration": 0.0,
                      "time_headway": None, "longitudinal_speed": 9.0, "extra": "ignored"})
    assert got.samples == 1 and got.indicator_shares["short_headway"] == 0.0
    with pytest.raises(TrajectoryError, match="lacks timestamp"):
        est.update({"longitudinal_acceleration": 0.2, "lateral_acceleration": 0.0})
    with pytest.raises(TrajectoryError, match="not a number"):
        est.update({"timestamp": 2.0, "longitudinal_acceleration": "fast", "lateral_acceleration": 0.0})


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        # A zero min share made the score 0/0 = NaN, which is not >= 1: every traversal read normal.
        ("event_min_share", 0.0, r"BehaviourThresholds.event_min_share must be a finite number in \(0, 1\] \(the score divides by it\), got 0.0"),
        ("state_min_share", -0.1, r"BehaviourThresholds.state_min_share must be a finite number in \(0, 1\]"),
        # A NaN threshold compares False everywhere: the indicator would never fire.
        ("harsh_acceleration_mps2", math.nan, r"BehaviourThresholds.harsh_acceleration_mps2 must be a finite number > 0, got nan"),
        ("harsh_braking_mps2", 4.4, r"BehaviourThresholds.harsh_braking_mps2 must be a finite number < 0 \(a deceleration\), got 4.4"),
        ("min_free_share", 1.5, r"BehaviourThresholds.min_free_share must be a finite number in \[0, 1\]"),
        ("speeding_factor", "1.1", r"BehaviourThresholds.speeding_factor must be a finite number > 0, got '1.1'"),
    ],
)
def test_thresholds_that_would_mislabel_silently_are_refused(field: str, value: object, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        BehaviourThresholds(**{field: value})  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"window_s": 0.0}, r"EstimatorConfig.window_s must be a finite number > 0, got 0.0"),
        ({"min_window_s": -1.0}, r"EstimatorConfig.min_window_s must be a finite number >= 0, got -1.0"),
        ({"min_expected_normal": math.nan}, r"EstimatorConfig.min_expected_normal must be a finite number in \[0, 1\] \(a probability\), got nan"),
        ({"window_s": 10.0, "min_window_s": 20.0}, r"min_window_s \(20.0\) must not exceed window_s \(10.0\): .* never be ready"),
    ],
)
def test_estimator_config_is_checked(changes: dict[str, float], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        EstimatorConfig(**changes)
