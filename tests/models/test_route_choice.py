"""Route-choice profiler: the logit's formulas by hand, its decisions, and known drivers recovered."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from models.network import RoadNetwork
from models.preferences import PreferenceVector
from models.profiling import (
    NORMAL_SHARE, ROUTE_CHOICE, DriverProfile, OccupancyLog, ProfilingConfig, profile_driver, profile_trajectory_file,
)
from models.route_choice import (
    FEATURES,
    NO_PREFERENCE,
    UNKNOWN,
    ChoiceData,
    RouteChoiceConfig,
    decide,
    fit_logit,
    fit_route_choice,
    logit_log_likelihood,
    path_size,
    route_features,
    trips_from_traversals,
)
from models.trajectory import TrajectoryRecords, read_trajectories, write_trajectories

CURVED = FEATURES.index("road_type=curved")


def test_logit_log_likelihood_two_trips_by_hand() -> None:
    # Trip 1: V = (ln 2, 0), route 0 chosen: P = 2 / 3. Trip 2: V = (0, 0), route 1 chosen: P = 1 / 2.
    x = np.array([[[1.0], [0.0]], [[0.0], [0.0]]])
    mask = np.ones((2, 2), bool)
    assert logit_log_likelihood(np.array([math.log(2)]), x, mask, np.array([0, 1])) == pytest.approx(math.log(1 / 3))
    # An unavailable third route does not count; a weight of 2 counts trip 1 twice.
    padded = np.concatenate([x, np.full((2, 1, 1), 9.0)], axis=1)
    padded_mask = np.array([[True, True, False], [True, True, False]])
    assert logit_log_likelihood(np.array([math.log(2)]), padded, padded_mask, np.array([0, 1]), np.array([2.0, 1.0])) == \
        pytest.approx(2 * math.log(2 / 3) + math.log(1 / 2))


def test_fit_logit_recovers_the_share_by_hand() -> None:
    # Three identical choices, route 0 taken twice: e^b / (e^b + 1) = 2 / 3, so b = ln 2.
    x = np.tile(np.array([[[1.0], [0.0]]]), (3, 1, 1))
    beta = fit_logit(x, np.ones((3, 2), bool), np.array([0, 0, 1]))
    assert beta[0] == pytest.approx(math.log(2), abs=1e-6)
    # The ridge term pulls it towards 0: the gradient 2 - 3 p - ridge * b vanishes below ln 2.
    assert 0 < fit_logit(x, np.ones((3, 2), bool), np.array([0, 0, 1]), ridge=1.0)[0] < math.log(2)


def test_path_size_by_hand() -> None:
    # A = edges 0, 1 (1 s + 1 s), B = edges 0, 2 (1 s + 2 s); edge 0 is shared by both.
    times = np.array([1.0, 1.0, 2.0])
    sizes = path_size([np.array([0, 1]), np.array([0, 2])], times)
    assert sizes == pytest.approx([0.5 / 2 + 0.5, (1 / 3) / 2 + 2 / 3])


def test_route_features_by_hand() -> None:
    free_flow = np.array([10.0, 10.0, 30.0])
    current = np.array([10.0, 30.0, 30.0])  # edge 1 is congested: 3x its free-flow time
    codes = np.array([[0, 0, 0, 0], [1, 1, 0, 1], [1, 2, 1, -1]])  # edge 2's traffic unknown
    x = route_features([np.array([0, 1]), np.array([0, 2])], free_flow, current, codes)
    # Free-flow times 20 s and 40 s; current 40 s and 40 s: delays log 2 and 0.
    assert x[:, FEATURES.index("time")] == pytest.approx([0.0, -math.log(40 / 20)])
    assert x[:, FEATURES.index("delay")] == pytest.approx([-math.log(2), 0.0])
    # Path sizes by free-flow time: edge 0 is shared. (5 + 10) / 20 and (5 + 30) / 40.
    assert x[:, FEATURES.index("path_size")] == pytest.approx([math.log(0.75), math.log(35 / 40)])
    assert x[:, CURVED] == pytest.approx([0.5, 0.75])
    assert x[:, FEATURES.index("lanes=two")] == pytest.approx([0.5, 0.0])
    assert x[:, FEATURES.index("lanes=three")] == pytest.approx([0.0, 0.75])
    assert x[:, FEATURES.index("complexity=complex")] == pytest.approx([0.0, 0.75])
    assert (x[:, FEATURES.index("traffic=high")] == 0).all()  # unknown on one alternative: no information


def ladder_network(segments: int = 8, seed: int = 3) -> RoadNetwork:
    """Junctions 0..segments on a line; each neighbour pair joined by a straight and a curved edge
    of random speed limits, so routes differ in time and in their curved share."""
    rng = np.random.default_rng(seed)
    n = 2 * segments
    xy = np.array([[i * 200.0, 0.0] for i in range(segments + 1)])
    start = np.repeat(np.arange(segments), 2).astype(np.int32)
    return RoadNetwork(
        junction_ids=tuple(f"J{i}" for i in range(segments + 1)), junction_xy=xy, roundabout_junction=np.zeros(segments + 1, bool),
        edge_ids=tuple(f"e{i}" for i in range(n)), edge_from=start, edge_to=start + 1, lanes=np.ones(n, np.int16),
        length=np.full(n, 200.0), speed_limit=rng.uniform(9.0, 15.0, n), road_type=np.tile([0, 1], segments).astype(np.int8),
        complexity=np.zeros(n, np.int8), signalised=np.zeros(n, bool), tls_id=("",) * n, tls_link_index=np.full(n, -1, np.int32),
        edge_shapes=tuple(xy[[s, s + 1]] + [0.0, 5.0 * (i % 2)] for i, s in enumerate(start)),
    )


def ladder_middles(source: int, destination: int) -> list[np.ndarray]:
    """Four paths between junctions a < b: all straight, all curved, and the two alternations."""
    segments = np.arange(source, destination)
    return [2 * segments + pattern for pattern in (0, 1, segments % 2, 1 - segments % 2)]


def ladder_alternatives(network: RoadNetwork):
    """The routes from a first to a last edge through the four ``ladder_middles`` between them."""
    def alternatives(first_edge: int, last_edge: int, edge_time: np.ndarray) -> list[np.ndarray]:
        middles = ladder_middles(int(network.edge_to[first_edge]), int(network.edge_from[last_edge]))
        return [np.concatenate([[first_edge], m, [last_edge]]) for m in middles]
    return alternatives


def ladder_history(network: RoadNetwork, curved_weight: float, trips: int, seed: int) -> TrajectoryRecords:
    """A driver choosing among the ladder's routes by a logit: 30 / log-time, ``curved_weight`` per curved share.

    Each trip starts on a random edge of segment a and ends on one of segment b - 1; between them
    it takes one of ``ladder_alternatives``' four paths, which is what the profiler compares."""
    rng = np.random.default_rng(seed)
    edges, trip_index = [], []
    for t in range(trips):
        a = int(rng.integers(0, 4))
        b = int(rng.integers(a + 3, network.num_junctions))
        first, last = 2 * a + int(rng.integers(2)), 2 * (b - 1) + int(rng.integers(2))
        routes = ladder_alternatives(network)(first, last, network.free_flow_time)
        times = np.array([network.free_flow_time[r].sum() for r in routes])
        curved = np.array([network.free_flow_time[r][network.road_type[r] == 1].sum() for r in routes]) / times
        utility = -30.0 * np.log(times / times.min()) + curved_weight * curved + rng.gumbel(size=len(routes))
        for e in routes[int(np.argmax(utility))]:
            edges.extend([e] * 5)
            trip_index.extend([t] * 5)
    total = len(edges)
    return TrajectoryRecords.from_columns(
        timestamp=np.arange(total) * 1.0, longitudinal_position=np.zeros(total), lateral_position=np.zeros(total),
        longitudinal_acceleration=np.zeros(total), lateral_acceleration=np.zeros(total), time_headway=np.full(total, 2.5),
        longitudinal_speed=np.full(total, 10.0), edge=np.array(edges), trip=np.array(trip_index),
        trip_ids=tuple(f"t{i}" for i in range(trips)),
    )


FAST = ProfilingConfig(route_choice=RouteChoiceConfig(bootstrap=60))


@pytest.mark.parametrize(("weight", "expected", "trips"), [(3.0, "curved", 80), (-3.0, "straight", 80), (0.0, NO_PREFERENCE, 300)])
def test_route_choice_recovers_a_known_driver(weight: float, expected: str, trips: int) -> None:
    # "No preference" needs more trips: it must bound the effect below 0.05 log-time, not just fail to see it.
    net = ladder_network()
    records = ladder_history(net, weight, trips=trips, seed=11)
    profile = profile_driver(records, net, config=FAST, alternatives=ladder_alternatives(net))
    assert profile.method == ROUTE_CHOICE and profile.trips == trips
    assert profile.preferences["road_type"] == expected
    assert profile.confidence["road_type"] >= 0.9
    # Lanes and complexity never differ between the ladder's routes: the data cannot tell.
    assert profile.preferences["lanes"] == UNKNOWN and "differing in lanes" in profile.reasons["lanes"]
    assert profile.preferences["traffic"] == UNKNOWN and "no traffic source" in profile.reasons["traffic"]
    assert profile.baseline is not None and profile.baseline["method"] == NORMAL_SHARE
    assert profile.route_choice is not None and profile.route_choice["informative_trips"]["road_type"] > trips / 2
    again = DriverProfile.from_dict(profile.to_dict())
    assert again.preferences == profile.preferences and again.trips == trips


def test_evidence_is_counted_in_trips_not_rows() -> None:
    # The same trips logged with 10x the samples per edge give the same answer and confidence: a
    # row is not a piece of evidence, a trip is. A weak preference from 20 trips stays unsure.
    net = ladder_network()
    records = ladder_history(net, 1.0, trips=20, seed=5)
    dense = records.take(np.repeat(np.arange(len(records)), 10))
    dense.timestamp = np.arange(len(dense)) * 0.1
    once = profile_driver(records, net, config=FAST, alternatives=ladder_alternatives(net))
    tenfold = profile_driver(dense, net, config=FAST, alternatives=ladder_alternatives(net))
    assert once.trips == tenfold.trips == 20
    assert once.confidence == tenfold.confidence and once.preferences == tenfold.preferences
    assert once.preferences["road_type"] != "straight"


def test_too_few_trips_is_unknown_with_the_reason() -> None:
    net = ladder_network()
    profile = profile_driver(ladder_history(net, 3.0, trips=5, seed=1), net, config=FAST, alternatives=ladder_alternatives(net))
    assert all(v == UNKNOWN for v in profile.preferences.values())
    assert "only 5 usable trips" in profile.reasons["road_type"]


def test_traffic_from_an_occupancy_log() -> None:
    # Curved edges are congested (occupancy 0.5) and a low-traffic driver avoids them.
    net = ladder_network()
    log = OccupancyLog(np.array([0.0]), np.where(net.road_type == 1, 0.5, 0.1)[None, :])
    records = ladder_history(net, -3.0, trips=80, seed=11)
    profile = profile_driver(records, net, log, config=FAST, alternatives=ladder_alternatives(net))
    # Road type and traffic coincide on this map, so both weights share the effect; traffic is known now.
    assert "traffic" not in profile.reasons or "no traffic source" not in profile.reasons["traffic"]
    assert profile.route_choice["informative_trips"]["traffic"] == profile.route_choice["informative_trips"]["road_type"]


def test_decide_by_hand() -> None:
    config = RouteChoiceConfig(min_trips=1, min_informative_trips=1)
    informative = {"road_type": 50, "lanes": 50, "complexity": 0, "traffic": 50}
    beta = np.zeros(len(FEATURES))
    beta[0] = 10.0
    beta[CURVED] = 2.0  # willingness 0.2 log-time for curved
    beta[FEATURES.index("lanes=three")] = 0.1  # 0.01
    covariance = np.eye(len(FEATURES)) * 1e-4  # standard errors 0.01 ...
    covariance[FEATURES.index("traffic=high"), FEATURES.index("traffic=high")] = 4.0  # ... but 2 for traffic
    resamples = np.tile(beta, (100, 1))
    resamples[:5, FEATURES.index("traffic=high")] = 3.0
    resamples[5:50, FEATURES.index("traffic=high")] = -3.0  # low strictly ahead in 45 %, tied in 50 %
    preferences, confidence, reasons, priorities = decide(beta, covariance, resamples, informative, 50, config)
    # Road type: bound (2 + 1.28 x 0.01) / 10 > 0.05, so not indifferent; every resample and the
    # normal approximation (z = 200) put curved ahead.
    assert preferences["road_type"] == "curved" and confidence["road_type"] == 1.0
    # Lanes: the largest contrast is three vs two, (0.1 + 1.28 x sqrt(2) x 0.01) / 10 = 0.0118 <= 0.05.
    assert preferences["lanes"] == NO_PREFERENCE and confidence["lanes"] == 0.9
    assert preferences["complexity"] == UNKNOWN and "0 trips had alternatives differing" in reasons["complexity"]
    # Traffic: 1.28 x 2 / 10 = 0.26, so not indifferent either; low and high tie in the full fit and
    # low is ahead in only 45 % of the resamples: unknown.
    assert preferences["traffic"] == UNKNOWN and "0.45 below 0.9" in reasons["traffic"]
    assert priorities == ("road_type",)  # 0.2 >= 0.15


def test_a_negative_time_weight_is_never_no_preference() -> None:
    config = RouteChoiceConfig(min_trips=1, min_informative_trips=1)
    beta = np.zeros(len(FEATURES))
    beta[0] = -1.0
    informative = dict.fromkeys(("road_type", "lanes", "complexity", "traffic"), 9)
    preferences, _, _, _ = decide(beta, np.eye(len(FEATURES)) * 1e-6, np.tile(beta, (20, 1)), informative, 9, config)
    assert NO_PREFERENCE not in preferences.values()


def test_empty_choice_data_is_unknown() -> None:
    fit = fit_route_choice(ChoiceData(np.zeros((0, 1, len(FEATURES))), np.zeros((0, 1), bool), np.zeros(0, np.int64)))
    assert fit.trips == 0 and set(fit.preferences.values()) == {UNKNOWN}


def test_trips_from_traversals_splits_and_checks_routes() -> None:
    net = ladder_network()
    # Trip 0: e0 e0 e2 e4 (connected, repeat collapsed); trip 1: e0 e4 e6 (skips a segment); trip 2: one edge;
    # trip 3 continues trip 2's id after a 400 s gap and is a trip of its own: e2 e4 e6.
    edge = np.array([0, 0, 2, 4, 0, 4, 6, 0, 2, 4, 6])
    trip = np.array([0, 0, 0, 0, 1, 1, 1, 2, 2, 2, 2])
    start = np.array([0, 1, 2, 3, 10, 11, 12, 20, 421, 422, 423], float)
    trips, skipped = trips_from_traversals(edge, start, start + 0.5, trip, net)
    assert [t.edges.tolist() for t in trips] == [[0, 2, 4], [2, 4, 6]]
    assert skipped == {"short": 1, "not_connected": 1}
    assert trips[1].time_start == 421.0


def test_indifferent_attributes_do_not_count_in_the_cosine() -> None:
    driver = PreferenceVector("curved", "one", "simple", "low", indifferent=("lanes", "traffic"))
    assert driver.weights.tolist() == [1.0, 0.0, 1.0, 0.0]
    assert PreferenceVector.from_dict(driver.to_dict()) == driver
    assert "indifferent" not in PreferenceVector("curved", "one", "simple", "low").to_dict()  # old form kept
    profile = DriverProfile(preferences={"road_type": "curved", "lanes": NO_PREFERENCE, "complexity": "simple", "traffic": NO_PREFERENCE},
                            confidence={}, traversals=0, normal_share=0.0, counts={}, method=ROUTE_CHOICE)
    vector = profile.to_preference_vector()
    assert vector is not None and vector.indifferent == ("lanes", "traffic") and vector.road_type == "curved"
    everything = dict.fromkeys(("road_type", "lanes", "complexity", "traffic"), NO_PREFERENCE)
    assert DriverProfile(preferences=everything, confidence={}, traversals=0, normal_share=0.0, counts={}).to_preference_vector() is None


def test_a_round_trip_onto_its_first_edge_has_no_alternative() -> None:
    from models.profiling import candidate_alternatives

    net = ladder_network()
    alternatives = candidate_alternatives(net, 4)
    assert alternatives(0, 0, net.free_flow_time) == []
    routes = alternatives(0, 6, net.free_flow_time)
    assert routes and all(r[0] == 0 and r[-1] == 6 for r in routes)


def test_a_streamed_file_profiles_as_the_whole_history(tmp_path: Path) -> None:
    # The file API reads blocks of whole trips; in chunks of 37 rows every trip spans chunks, and
    # the answer must be the one from all records at once.
    net = ladder_network()
    records = ladder_history(net, 3.0, trips=60, seed=2)
    path = write_trajectories(tmp_path / "ladder.csv", records, net)
    whole, _ = read_trajectories(path, net)
    expected = profile_driver(whole, net, config=FAST, alternatives=ladder_alternatives(net))
    streamed, report = profile_trajectory_file(path, net, config=FAST, chunk_rows=37, alternatives=ladder_alternatives(net))
    assert report.usable_rows == len(records) == streamed.records
    assert streamed.to_dict() == expected.to_dict()
    assert streamed.trips == 60 and streamed.preferences["road_type"] == "curved"


def test_a_traffic_log_of_another_clock_says_so_in_the_reason() -> None:
    net = ladder_network()
    records = ladder_history(net, 3.0, trips=40, seed=4)
    elsewhere = OccupancyLog(np.array([1e9]), np.zeros((1, net.num_edges)))
    profile = profile_driver(records, net, elsewhere, config=FAST, alternatives=ladder_alternatives(net))
    assert profile.preferences["traffic"] == UNKNOWN and "holds none of the history's times" in profile.reasons["traffic"]
    assert profile.traffic_source == "none"  # the ladder's records carry no occupancy either
