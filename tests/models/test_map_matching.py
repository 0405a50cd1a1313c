"""Map matching: HMM over candidate edges using position, heading and connectivity."""

from __future__ import annotations

import numpy as np
import pytest

from models.map_matching import MapMatcher, MapMatchingConfig, chain_breaks, point_segment_distance
from models.network import RoadNetwork, classify_road_type


def make_network(junctions: dict[str, tuple[float, float]], edges: list[tuple[str, str, str]]) -> RoadNetwork:
    """A hand-built network of straight edges between junctions, one lane, 50 km/h."""
    jids = tuple(sorted(junctions))
    jindex = {j: i for i, j in enumerate(jids)}
    edges = sorted(edges)
    shapes = tuple(np.array([junctions[a], junctions[b]], dtype=np.float64) for _, a, b in edges)
    n = len(edges)
    return RoadNetwork(
        junction_ids=jids,
        junction_xy=np.array([junctions[j] for j in jids], dtype=np.float64),
        roundabout_junction=np.zeros(len(jids), bool),
        edge_ids=tuple(e for e, _, _ in edges),
        edge_from=np.array([jindex[a] for _, a, _ in edges], np.int32),
        edge_to=np.array([jindex[b] for _, _, b in edges], np.int32),
        lanes=np.ones(n, np.int16),
        length=np.array([float(np.hypot(*(s[-1] - s[0]))) for s in shapes]),
        speed_limit=np.full(n, 13.89),
        road_type=np.array([classify_road_type(s) for s in shapes], np.int8),
        complexity=np.zeros(n, np.int8),
        signalised=np.zeros(n, bool),
        tls_id=("",) * n,
        tls_link_index=np.full(n, -1, np.int32),
        edge_shapes=shapes,
    )


def parallel_roads(offset: float, opposite: bool) -> RoadNetwork:
    """Road A along y=0 (west to east, two edges); road B along y=offset, same or opposite direction."""
    junctions = {"A0": (0.0, 0.0), "A1": (200.0, 0.0), "A2": (400.0, 0.0),
                 "B0": (0.0, offset), "B1": (200.0, offset), "B2": (400.0, offset)}
    b_edges = [("b1", "B1", "B0"), ("b2", "B2", "B1")] if opposite else [("b1", "B0", "B1"), ("b2", "B1", "B2")]
    return make_network(junctions, [("a1", "A0", "A1"), ("a2", "A1", "A2"), *b_edges])


def drift_trace(drift_y: float) -> tuple[np.ndarray, np.ndarray]:
    """10 Hz at 10 m/s along road A, with a 30 m stretch where the position drifts to y=drift_y."""
    x = np.arange(0.5, 399.5, 1.0)
    y = np.where((x > 100) & (x < 130), drift_y, 0.5)
    return x, y


@pytest.mark.parametrize(
    ("offset", "opposite", "drift"),
    [(15.0, False, 9.0), (15.0, True, 9.0), (6.0, True, 4.0)],
    ids=["same-direction-15m", "opposite-direction-15m", "two-way-street-6m"],
)
def test_parallel_roads_match_the_road_driven(offset: float, opposite: bool, drift: float) -> None:
    net = parallel_roads(offset, opposite)
    matcher = MapMatcher(net)
    x, y = drift_trace(drift)
    drifting = (x > 100) & (x < 130)
    # The test means something only if nearest-edge alone would flip to road B in the drift.
    nearest = matcher.candidates(x, y)[0]
    nearest_ids = np.array(net.edge_ids)[nearest[:, 0]]
    assert set(nearest_ids[drifting]) == {"b1"}

    result = matcher.match(x, y)
    ids = np.array(net.edge_ids)[result.edge]
    assert set(ids) == {"a1", "a2"}
    assert (ids[x < 199] == "a1").all() and (ids[x > 201] == "a2").all()
    assert np.allclose(result.distance[drifting], drift)


def test_position_off_the_map_is_unmatched_and_splits_the_trace() -> None:
    net = parallel_roads(15.0, False)
    x = np.array([10.0, 20.0, 30.0, 40.0, 50.0, 60.0])
    y = np.array([0.0, 0.0, 500.0, 15.0, 15.0, 15.0])  # jumps to road B after an off-map fix
    result = MapMatcher(net).match(x, y)
    assert list(result.edge) == [net.edge_index["a1"]] * 2 + [-1] + [net.edge_index["b1"]] * 3
    assert np.isinf(result.distance[2])


def test_trip_break_lets_the_trace_restart_on_another_road() -> None:
    net = parallel_roads(15.0, False)
    x = np.arange(0.0, 100.0, 1.0)
    y = np.where(x < 50, 0.0, 15.0)
    breaks = np.zeros(len(x), bool)
    breaks[50] = True
    result = MapMatcher(net).match(x, y, breaks)
    assert (result.edge[:50] == net.edge_index["a1"]).all()
    assert (result.edge[50:] == net.edge_index["b1"]).all()


def test_chain_breaks_on_trip_change_and_time_gap() -> None:
    t = np.array([0.0, 0.1, 0.2, 9.0, 9.1, 9.2])
    trip = np.array([0, 0, 1, 1, 1, 1])
    assert list(chain_breaks(t, trip, max_gap_s=5.0)) == [True, False, True, True, False, False]


def test_point_segment_distance_by_hand() -> None:
    # Perpendicular foot inside the segment, beyond an end, and a degenerate segment.
    d = point_segment_distance(np.array([5.0, 13.0, 3.0]), np.array([4.0, 4.0, 4.0]),
                               np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.0, 0.0]),
                               np.array([10.0, 10.0, 0.0]), np.array([0.0, 0.0, 0.0]))
    assert d == pytest.approx([4.0, 5.0, 5.0])


def test_transition_log_probabilities() -> None:
    net = parallel_roads(15.0, False)
    cfg = MapMatchingConfig()
    m = MapMatcher(net, cfg)
    a1, a2, b1 = (net.edge_index[e] for e in ("a1", "a2", "b1"))
    got = m.transition_log_prob(np.array([a1, a1, a1, a2]), np.array([a1, a2, b1, a1]))
    assert list(got) == [0.0, cfg.successor_log_prob, cfg.disconnected_log_prob, cfg.disconnected_log_prob]


def test_two_hop_transition() -> None:
    junctions = {"J0": (0.0, 0.0), "J1": (100.0, 0.0), "J2": (102.0, 0.0), "J3": (200.0, 0.0)}
    net = make_network(junctions, [("e0", "J0", "J1"), ("e1", "J1", "J2"), ("e2", "J2", "J3")])
    m = MapMatcher(net)
    got = m.transition_log_prob(np.array([net.edge_index["e0"]]), np.array([net.edge_index["e2"]]))
    assert got[0] == MapMatchingConfig().two_hop_log_prob


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("gps_sigma_m", 0.0, r"MapMatchingConfig.gps_sigma_m must be a finite number > 0 \(it divides the emission term\), got 0.0"),
        ("transition_scale_m", -5.0, r"MapMatchingConfig.transition_scale_m must be a finite number > 0"),
        ("spacing_m", 0.0, r"MapMatchingConfig.spacing_m must be a finite number > 0, got 0.0"),
        ("search_radius_m", float("nan"), r"MapMatchingConfig.search_radius_m must be a finite number > 0, got nan"),
        ("disconnected_log_prob", float("-inf"), r"MapMatchingConfig.disconnected_log_prob must be a finite number <= 0"),
        ("successor_log_prob", 0.5, r"MapMatchingConfig.successor_log_prob must be a finite number <= 0 \(a log-probability\)"),
        ("max_candidates", 0, r"MapMatchingConfig.max_candidates must be a positive integer, got 0"),
    ],
)
def test_config_values_that_would_divide_by_zero_or_decode_wrongly_are_refused(field: str, value: object, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        MapMatchingConfig(**{field: value})  # type: ignore[arg-type]


def test_a_turn_the_network_forbids_is_not_a_successor() -> None:
    # A T junction at J1: from "in" one may go on to "straight" but not turn into "left".
    junctions = {"J0": (0.0, 0.0), "J1": (200.0, 0.0), "J2": (400.0, 0.0), "J3": (200.0, 200.0)}
    net = make_network(junctions, [("in", "J0", "J1"), ("left", "J1", "J3"), ("straight", "J1", "J2")])
    index = {e: i for i, e in enumerate(net.edge_ids)}
    net = net.with_connections([(index["in"], index["straight"])])
    matcher = MapMatcher(net)
    cfg = matcher.config
    lp = matcher.transition_log_prob(np.array([index["in"], index["in"]]), np.array([index["straight"], index["left"]]))
    assert lp[0] == cfg.successor_log_prob
    assert lp[1] == cfg.disconnected_log_prob
