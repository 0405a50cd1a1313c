"""Preference identifier on constructed histories with known answers, and its formulas by hand."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest

from models.behaviour import classify_traversals
from models.errors import TrajectoryError
from models.network import RoadNetwork
from models.preferences import VOCABULARY, PreferenceVector
from models.profiling import (
    NORMAL_SHARE,
    UNKNOWN,
    DriverProfile,
    OccupancyLog,
    ProfilingConfig,
    identify_preferences,
    profile_driver,
    profile_trajectory_file,
    share_greater_probability,
    stratified_greater_probability,
    traversal_attribute_codes,
    wilson_lower_bound,
)
from models.trajectory import TrajectoryRecords, write_trajectories

# The constructed histories have no route choice (one chain of edges): they test the paper's rule.
BASELINE = ProfilingConfig(method=NORMAL_SHARE)
PREFERRED = {"road_type": "straight", "lanes": "two", "complexity": "simple", "traffic": "low"}
SAMPLES = 20


def combo_network() -> RoadNetwork:
    """One edge per (road type, lanes, complexity) combination: 2 x 3 x 2 = 12 edges."""
    combos = list(itertools.product(range(2), (1, 2, 3), range(2)))
    n = len(combos)
    xy = np.array([[i * 100.0, 0.0] for i in range(n + 1)])
    return RoadNetwork(
        junction_ids=tuple(f"J{i:02d}" for i in range(n + 1)), junction_xy=xy, roundabout_junction=np.zeros(n + 1, bool),
        edge_ids=tuple(f"e{i:02d}" for i in range(n)), edge_from=np.arange(n, dtype=np.int32),
        edge_to=np.arange(1, n + 1, dtype=np.int32), lanes=np.array([c[1] for c in combos], np.int16),
        length=np.full(n, 100.0), speed_limit=np.full(n, 13.89), road_type=np.array([c[0] for c in combos], np.int8),
        complexity=np.array([c[2] for c in combos], np.int8), signalised=np.zeros(n, bool), tls_id=("",) * n,
        tls_link_index=np.full(n, -1, np.int32), edge_shapes=tuple(xy[[i, i + 1]] for i in range(n)),
    )


def edge_values(net: RoadNetwork, e: int, traffic: str) -> dict[str, str]:
    return {"road_type": VOCABULARY["road_type"][net.road_type[e]], "lanes": VOCABULARY["lanes"][net.lanes[e] - 1],
            "complexity": VOCABULARY["complexity"][net.complexity[e]], "traffic": traffic}


def constructed_history(net: RoadNetwork, repeats: int = 3) -> tuple[TrajectoryRecords, OccupancyLog]:
    """Every edge in low and high traffic, ``repeats`` times; normal iff at most one attribute differs from PREFERRED.

    Traversal j starts at t = 10 j; the occupancy log holds 0.5 (high) or 0.1 (low) from then on.
    """
    plan = [(e, traffic) for _ in range(repeats) for e in range(net.num_edges) for traffic in ("low", "high")]
    acc, edges, occupancy = [], [], np.zeros((len(plan), net.num_edges))
    for j, (e, traffic) in enumerate(plan):
        mismatches = sum(v != PREFERRED[a] for a, v in edge_values(net, e, traffic).items())
        a = np.full(SAMPLES, 0.3)
        if mismatches > 1:
            a[:3] = 4.5  # rapid starts on 15 % of the samples
        acc.append(a)
        edges.append(np.full(SAMPLES, e))
        occupancy[j, :] = 0.5 if traffic == "high" else 0.1
    total = SAMPLES * len(plan)
    t = (np.arange(total) // SAMPLES) * 10.0 + (np.arange(total) % SAMPLES) * 0.1
    records = TrajectoryRecords.from_columns(
        timestamp=t, longitudinal_position=np.zeros(total), lateral_position=np.zeros(total),
        longitudinal_acceleration=np.concatenate(acc), lateral_acceleration=np.zeros(total),
        time_headway=np.full(total, 2.5), longitudinal_speed=np.full(total, 11.0), edge=np.concatenate(edges),
        occupancy=np.repeat(occupancy[:, 0], SAMPLES),
    )
    return records, OccupancyLog(np.arange(len(plan)) * 10.0, occupancy)


def test_wilson_lower_bound_by_hand() -> None:
    # p = 0.8, n = 10: (0.8 + 0.19208 - 1.96 sqrt(0.016 + 0.009604)) / 1.38416 = 0.49016
    assert wilson_lower_bound(8, 10) == pytest.approx(0.49016, abs=1e-5)
    assert wilson_lower_bound(0, 0) == 0.0
    # 3 of 3 ranks below 90 of 100: 0.4385 < 0.8256
    assert wilson_lower_bound(3, 3) == pytest.approx(0.43850, abs=1e-4)
    assert wilson_lower_bound(90, 100) == pytest.approx(0.82564, abs=1e-4)


def test_share_greater_probability_by_hand() -> None:
    # Means 9/12 and 3/12, variances 0.75 * 0.25 / 13 each: z = 0.5 / 0.169842 = 2.94392
    assert share_greater_probability(8, 10, 2, 10) == pytest.approx(0.99838, abs=1e-5)
    assert share_greater_probability(5, 10, 5, 10) == pytest.approx(0.5)


def test_stratified_greater_probability_by_hand() -> None:
    # One stratum is the unstratified comparison: 8/10 against 2/10, raw difference 0.6.
    assert stratified_greater_probability([8], [10], [2], [10]) == pytest.approx((share_greater_probability(8, 10, 2, 10), 0.6, 1))
    # Add a stratum 3/3 against 3/3: means 0.8 both, d = 0, var = 2 * 0.8 * 0.2 / 6 = 0.053333, w = 18.75.
    # The first has d = 0.5, var = 0.028846, w = 34.6667. Pooled d = 17.3333 / 53.4167 = 0.324493,
    # se = 1 / sqrt(53.4167) = 0.136824, z = 2.37161, Phi(z) = 0.991145; raw margin 0.6 * 34.6667 / 53.4167.
    probability, margin, used = stratified_greater_probability([8, 3], [10, 3], [2, 3], [10, 3])
    assert probability == pytest.approx(0.991145, abs=1e-5)
    assert margin == pytest.approx(0.6 * 34.6667 / 53.4167, abs=1e-4) and used == 2
    # A stratum where one side has fewer than min_traversals is left out; none left: no evidence.
    assert stratified_greater_probability([8, 1], [10, 1], [2, 0], [10, 0], min_traversals=3)[2] == 1
    assert stratified_greater_probability([1], [2], [0], [5], min_traversals=3) == (0.5, 0.0, 0)


def confounded_traffic_codes() -> tuple[np.ndarray, np.ndarray]:
    """A driver who prefers low traffic, on a map where high traffic gathers on three-lane roads.

    On three-lane roads (where the driver is calm anyway): low traffic 9 of 10 normal, high 39 of
    60. On one-lane roads: low 120 of 300, high 1 of 10. Within each lane class low traffic is the
    calmer one; pooled over the map, high traffic is (40/70 = 0.571 against 129/310 = 0.416).
    """
    cells = [(2, 0, 10, 9), (2, 1, 60, 39), (0, 0, 300, 120), (0, 1, 10, 1)]  # lanes, traffic, n, normal
    codes, aggressive = [], []
    for lanes, traffic, n, normal in cells:
        block = np.zeros((n, 4), np.int8)
        block[:, 1], block[:, 3] = lanes, traffic
        codes.append(block)
        aggressive.append(np.arange(n) >= normal)
    return np.concatenate(codes), np.concatenate(aggressive)


def test_traffic_is_compared_within_map_strata() -> None:
    codes, aggressive = confounded_traffic_codes()
    marginal = identify_preferences(codes, aggressive, ProfilingConfig(stratified_attributes=()))
    assert marginal.preferences["traffic"] == "high" and marginal.confidence["traffic"] > 0.99  # fooled by the map
    profile = identify_preferences(codes, aggressive)
    assert profile.preferences["traffic"] == "low" and profile.confidence["traffic"] > 0.99
    assert profile.counts["traffic"]["high"] == {"traversals": 70, "normal": 40}  # counts stay marginal
    # Lanes keeps the marginal rule: three lanes 48/70 against one lane 121/310.
    assert profile.preferences["lanes"] == "three"
    # Raw differences 0.9 - 0.65 = 0.25 and 0.4 - 0.1 = 0.3, weighted by 1 / var: var = 10/12 * 2/12 / 13 +
    # 40/62 * 22/62 / 63 = 0.014318 (w 69.84) and 121/302 * 181/302 / 303 + 2/12 * 10/12 / 13 = 0.011476 (w 87.14).
    assert profile.margins["traffic"] == pytest.approx((69.84 * 0.25 + 87.14 * 0.3) / (69.84 + 87.14), abs=1e-4)


def test_stratified_attribute_without_a_shared_stratum_is_unknown() -> None:
    # High traffic only on three-lane roads, low traffic only on one-lane ones: never compared like for like.
    codes, aggressive = confounded_traffic_codes()
    keep = ~(((codes[:, 1] == 2) & (codes[:, 3] == 0)) | ((codes[:, 1] == 0) & (codes[:, 3] == 1)))
    profile = identify_preferences(codes[keep], aggressive[keep])
    assert profile.preferences["traffic"] == UNKNOWN and "no map stratum" in profile.reasons["traffic"]


def test_constructed_history_recovers_the_known_vector() -> None:
    net = combo_network()
    records, log = constructed_history(net)
    profile = profile_driver(records, net, log, config=BASELINE)
    assert profile.preferences == PREFERRED
    assert all(c > 0.99 for c in profile.confidence.values())
    assert profile.traversals == 72 and profile.records == 72 * SAMPLES
    # Counts worked out by hand: straight roads are normal in 5 of 12 (lanes x complexity x traffic)
    # combinations, curved ones only in 1 of 12; two lanes in 4 of 8, one or three lanes in 1 of 8.
    assert profile.counts["road_type"] == {"straight": {"traversals": 36, "normal": 15}, "curved": {"traversals": 36, "normal": 3}}
    assert profile.counts["lanes"]["two"] == {"traversals": 24, "normal": 12}
    assert profile.counts["lanes"]["one"] == {"traversals": 24, "normal": 3}
    assert profile.normal_share == pytest.approx(18 / 72)  # 6 of the 24 combinations, as 15 + 3 above
    assert profile.margins["lanes"] == pytest.approx(0.5 - 0.125)
    assert profile.priorities == ("lanes", "road_type", "complexity", "traffic")
    vector = profile.to_preference_vector()
    assert vector == PreferenceVector("straight", "two", "simple", "low", priorities=profile.priorities)


def test_traffic_from_the_occupancy_column_and_from_string_lookups() -> None:
    net = combo_network()
    records, log = constructed_history(net)
    assert profile_driver(records, net, config=BASELINE).preferences == PREFERRED  # occupancy column, 0.3 boundary
    as_strings = lambda edges, times: np.where(log(edges, times) == 1, "high", "low")  # noqa: E731
    assert profile_driver(records, net, as_strings, config=BASELINE).preferences == PREFERRED
    with pytest.raises(ValueError, match="OccupancyLog"):
        profile_driver(records, net, lambda edges, times: np.full(len(edges), 0.5), config=BASELINE)


def test_traffic_is_the_occupancy_the_driver_entered() -> None:
    # Two traversals of 10 samples: the first enters at 0.1 and a queue builds behind (0.5 for
    # the last 8 samples, mean 0.42); the second enters at 0.4 and clears (0.1 after, mean 0.13).
    net = combo_network()
    occupancy = np.array([0.1, 0.1] + [0.5] * 8 + [0.4] + [0.1] * 9)
    n = len(occupancy)
    records = TrajectoryRecords.from_columns(
        timestamp=np.arange(n) * 0.5, longitudinal_position=np.zeros(n), lateral_position=np.zeros(n),
        longitudinal_acceleration=np.zeros(n), lateral_acceleration=np.zeros(n), time_headway=np.full(n, 2.5),
        longitudinal_speed=np.full(n, 11.0), edge=np.repeat([0, 1], 10), occupancy=occupancy,
    )
    traversals = classify_traversals(records, net)
    assert traversals.entry_occupancy == pytest.approx([0.1, 0.4])
    assert traversals.mean_occupancy == pytest.approx([0.42, 0.13])
    assert traversal_attribute_codes(traversals, net)[:, 3].tolist() == [0, 1]  # entry: low, then high
    assert traversal_attribute_codes(traversals, net, traffic_at="mean")[:, 3].tolist() == [1, 0]
    # A lookup is asked at the traversal's start (entry) or mid time (mean).
    log = OccupancyLog(np.array([0.0, 1.0, 5.0, 5.5]), np.array([[0.1, 0.1], [0.5, 0.5], [0.4, 0.4], [0.1, 0.1]]))
    assert traversal_attribute_codes(traversals, net, log)[:, 3].tolist() == [0, 1]
    assert traversal_attribute_codes(traversals, net, log, traffic_at="mean")[:, 3].tolist() == [1, 0]
    with pytest.raises(ValueError, match="traffic_at must be one of entry, mean"):
        ProfilingConfig(traffic_at="max")
    with pytest.raises(ValueError, match="not time-varying"):
        ProfilingConfig(stratified_attributes=("lanes",))


def queued_traversals(net: RoadNetwork, repeats: int, start_time: float) -> TrajectoryRecords:
    """Every edge ``repeats`` times in a high-traffic queue: 2 m/s, gentle, so no indicator can fire."""
    total = SAMPLES * repeats * net.num_edges
    t = start_time + (np.arange(total) // SAMPLES) * 10.0 + (np.arange(total) % SAMPLES) * 0.1
    return TrajectoryRecords.from_columns(
        timestamp=t, longitudinal_position=np.zeros(total), lateral_position=np.zeros(total),
        longitudinal_acceleration=np.full(total, 0.3), lateral_acceleration=np.zeros(total),
        time_headway=np.full(total, 0.5), longitudinal_speed=np.full(total, 2.0),
        edge=np.tile(np.repeat(np.arange(net.num_edges), SAMPLES), repeats), occupancy=np.full(total, 0.5),
    )


def test_queued_traversals_are_not_evidence_for_high_traffic() -> None:
    # The driver prefers low traffic; in high-traffic queues nobody can drive aggressively, so 60
    # queued traversals look normal. Counted, they make "high" the preferred traffic: 63 of 96
    # high-traffic traversals normal against 15 of 36 low ones.
    net = combo_network()
    records, _ = constructed_history(net)
    history = TrajectoryRecords.concatenate([records, queued_traversals(net, 5, records.timestamp[-1] + 10.0)])
    naive = profile_driver(history, net, config=ProfilingConfig(count_constrained=True, method=NORMAL_SHARE))
    assert naive.counts["traffic"]["high"] == {"traversals": 96, "normal": 63}
    assert naive.preferences["traffic"] == "high"
    profile = profile_driver(history, net, config=BASELINE)
    assert profile.preferences == PREFERRED
    assert profile.constrained_traversals_skipped == 60 and profile.traversals == 72
    assert profile.counts["traffic"]["high"] == {"traversals": 36, "normal": 3}
    assert profile.describe().startswith("72 traversals (60 queued ones not counted)")


def test_no_occupancy_at_all_leaves_traffic_unknown() -> None:
    net = combo_network()
    records, _ = constructed_history(net)
    records.occupancy[:] = np.nan
    profile = profile_driver(records, net, config=BASELINE)
    assert profile.preferences["traffic"] == UNKNOWN and "only 0 traversals" in profile.reasons["traffic"]
    assert profile.preferences["road_type"] == "straight"
    assert profile.to_preference_vector() is None
    filled = profile.to_preference_vector(fallback={"traffic": "high"} | PREFERRED | {"traffic": "high"})
    assert filled is not None and filled.traffic == "high" and filled.road_type == "straight"


def test_exposure_does_not_win() -> None:
    # One-lane roads: 500 traversals, 200 normal. Two-lane: 50 traversals, 45 normal. More normal
    # traversals happen on one-lane roads, but the driver is far calmer on two-lane ones.
    lanes = np.array([0] * 500 + [1] * 50)
    aggressive = np.array([False] * 200 + [True] * 300 + [False] * 45 + [True] * 5)
    codes = np.zeros((550, 4), np.int8)
    codes[:, 1] = lanes
    codes[:, 0] = np.arange(550) % 2  # road type: no signal, alternating
    profile = identify_preferences(codes, aggressive)
    assert profile.preferences["lanes"] == "two"
    assert profile.confidence["lanes"] > 0.999
    assert profile.preferences["road_type"] == UNKNOWN  # equal shares: no confident preference
    assert "confidence" in profile.reasons["road_type"]
    assert profile.preferences["complexity"] == UNKNOWN and "nothing to compare" in profile.reasons["complexity"]


def test_evidence_weighting_prefers_many_over_few() -> None:
    codes = np.zeros((103, 4), np.int8)
    codes[:3, 0] = 1  # curved: 3 of 3 normal; straight: 90 of 100 normal
    aggressive = np.array([False] * 3 + [False] * 90 + [True] * 10)
    profile = identify_preferences(codes, aggressive, ProfilingConfig(min_value_traversals=1, min_confidence=0.0))
    assert profile.preferences["road_type"] == "straight"


def test_thin_history_is_unknown_everywhere() -> None:
    net = combo_network()
    records, log = constructed_history(net)
    short = records.take(np.arange(10 * SAMPLES))
    profile = profile_driver(short, net, log, config=BASELINE)
    assert set(profile.preferences.values()) == {UNKNOWN}
    assert all("only 10 traversals" in profile.reasons[a] for a in profile.preferences)


def test_short_traversals_are_skipped() -> None:
    net = combo_network()
    records, log = constructed_history(net)
    profile = profile_driver(records, net, log, config=ProfilingConfig(min_traversal_samples=SAMPLES + 1, method=NORMAL_SHARE))
    assert profile.traversals == 0 and profile.short_traversals_skipped == 72


def test_profile_round_trips_through_json_and_the_file_api(tmp_path: Path) -> None:
    net = combo_network()
    records, log = constructed_history(net)
    path = write_trajectories(tmp_path / "driver.csv", records, net)
    profile, report = profile_trajectory_file(path, net, log, config=BASELINE)
    assert report.bad_count == 0 and profile.preferences == PREFERRED
    again = DriverProfile.from_dict(json.loads(json.dumps(profile.to_dict())))
    assert again == profile
    assert "road_type   straight" in profile.describe()


def test_occupancy_log_lookup() -> None:
    log = OccupancyLog(np.array([0.0, 60.0]), np.array([[0.1, 0.9], [0.5, 0.2]]))
    got = log(np.array([0, 1, 0, 1, 0]), np.array([-1.0, 10.0, 60.0, 61.0, 1e9]))
    assert list(got) == [-1, 1, 1, 0, 1]
    with pytest.raises(ValueError, match="increase"):
        OccupancyLog(np.array([1.0, 1.0]), np.zeros((2, 2)))
    # With max_age_s a row holds for that long only: at 61 s the row of 60 s, at 200 s none.
    aged = OccupancyLog(np.array([0.0, 60.0]), np.array([[0.1, 0.9], [0.5, 0.2]]), travel_time=np.ones((2, 2)), max_age_s=120.0)
    assert list(aged(np.array([0, 0, 1]), np.array([61.0, 180.0, 200.0]))) == [1, 1, -1]
    assert aged.travel_time_at(180.0) is not None and aged.travel_time_at(181.0) is None


def test_a_lookup_that_knows_no_traversal_leaves_the_occupancy_column_as_the_source() -> None:
    net = combo_network()
    records, log = constructed_history(net)
    assert profile_driver(records, net, log, config=BASELINE).traffic_source == "lookup"
    elsewhere = OccupancyLog(log.times + 1e6, log.occupancy)  # another clock: no row before any traversal
    profile = profile_driver(records, net, elsewhere, config=BASELINE)
    assert profile.traffic_source == "occupancy column" and profile.preferences == PREFERRED
    # A log of the first half only: it answers there, and the column fills the rest.
    half = len(log.times) // 2
    partial = OccupancyLog(log.times[:half], log.occupancy[:half], max_age_s=10.0)
    profile = profile_driver(records, net, partial, config=BASELINE)
    assert profile.traffic_source == "lookup and occupancy column" and profile.preferences == PREFERRED
    records.occupancy[:] = np.nan
    assert profile_driver(records, net, elsewhere, config=BASELINE).traffic_source == "none"
    assert profile_driver(records, net, partial, config=BASELINE).traffic_source == "lookup"


def test_occupancy_log_saves_and_loads(tmp_path: Path) -> None:
    log = OccupancyLog(np.array([0.0, 60.0]), np.array([[0.1, 0.9], [0.5, 0.2]]), travel_time=np.array([[5.0, 9.0], [6.0, 7.0]]))
    again = OccupancyLog.load(log.save(tmp_path / "log.npz"), num_edges=2)
    np.testing.assert_array_equal(again.occupancy, log.occupancy)
    assert again.max_age_s is None and again.high_occupancy == log.high_occupancy
    aged = OccupancyLog.load(OccupancyLog(log.times, log.occupancy, high_occupancy=0.4, max_age_s=90.0).save(tmp_path / "aged.npz"))
    assert aged.max_age_s == 90.0 and aged.high_occupancy == 0.4
    assert again.travel_time_at(61.0).tolist() == [6.0, 7.0] and again.travel_time_at(-1.0) is None
    with pytest.raises(TrajectoryError, match="network has 3 edges"):
        OccupancyLog.load(tmp_path / "log.npz", num_edges=3)
    (tmp_path / "bad.npz").write_text("not a zip")
    with pytest.raises(TrajectoryError, match="not an .npz"):
        OccupancyLog.load(tmp_path / "bad.npz")
    with pytest.raises(TrajectoryError, match="does not exist"):
        OccupancyLog.load(tmp_path / "missing.npz")
