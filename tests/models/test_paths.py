"""Candidate paths: hand-worked times on tiny networks (with and without forbidden turns), and
path properties on real SUMO nets checked against networkx on the line graph and SUMO's own
connection lists."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
from pathlib import Path

import networkx as nx
import numpy as np
import pytest

from models.errors import (
    EdgerouteError,
    NetworkError,
    RouteQueryError,
    SnapshotFormatError,
    SnapshotMismatchError,
    UnknownJunctionError,
    UnreachableError,
)
from models.network import JUNCTION_SIMPLE, ROAD_STRAIGHT, RoadNetwork, default_connections
from models.paths import (
    MAX_SIGNAL_WAIT_S,
    QUEUE_HEADWAY_S,
    SIGNALISED_RUN_FACTOR,
    CandidateGenerator,
    CandidatePath,
    edge_costs,
    load_charge,
    shared_length_fraction,
    signal_wait,
    timed_route,
    wait_for_green,
)
from models.snapshot import SIGNAL_GREEN, SIGNAL_NONE, SIGNAL_RED, Snapshot

BIN = Path(sys.executable).parent

# ---- a hand-built network -------------------------------------------------------------------
#
#        AB (200 m, 20 m/s, light at B)      BD (200 m, 20 m/s)
#   A ===================================> B ------------------> D
#   |  AB2 (400 m, 10 m/s, parallel to AB)                       ^
#   +--> C ------------------------------------------------------+
#     AC (300 m, 15 m/s)            CD (300 m, 15 m/s, light at D)
#   E --EA--> A   (nothing leads to E)

JUNCTIONS = ("A", "B", "C", "D", "E")
EDGES = [  # id, from, to, length m, speed limit m/s, signalised at its end
    ("AB", 0, 1, 200.0, 20.0, True),
    ("BD", 1, 3, 200.0, 20.0, False),
    ("AC", 0, 2, 300.0, 15.0, False),
    ("CD", 2, 3, 300.0, 15.0, True),
    ("AB2", 0, 1, 400.0, 10.0, False),
    ("EA", 4, 0, 100.0, 10.0, False),
]
AB, BD, AC, CD, AB2, EA = range(6)
A, B, C, D, E = range(5)
TRAVEL_TIME = [12.0, 11.0, 25.0, 21.0, 45.0, 10.0]


def hand_network() -> RoadNetwork:
    e = len(EDGES)
    xy = np.array([[0, 0], [200, 0], [0, -300], [400, 0], [-100, 0]], dtype=np.float64)
    return RoadNetwork(
        junction_ids=JUNCTIONS,
        junction_xy=xy,
        roundabout_junction=np.zeros(len(JUNCTIONS), dtype=bool),
        edge_ids=tuple(row[0] for row in EDGES),
        edge_from=np.array([row[1] for row in EDGES], dtype=np.int32),
        edge_to=np.array([row[2] for row in EDGES], dtype=np.int32),
        lanes=np.ones(e, dtype=np.int16),
        length=np.array([row[3] for row in EDGES]),
        speed_limit=np.array([row[4] for row in EDGES]),
        road_type=np.full(e, ROAD_STRAIGHT, dtype=np.int8),
        complexity=np.full(e, JUNCTION_SIMPLE, dtype=np.int8),
        signalised=np.array([row[5] for row in EDGES]),
        tls_id=tuple("tls" if row[5] else "" for row in EDGES),
        tls_link_index=np.array([0 if row[5] else -1 for row in EDGES], dtype=np.int32),
        edge_shapes=tuple(xy[[row[1], row[2]]] for row in EDGES),
    )


def hand_snapshot(
    network: RoadNetwork, *, ab_red_for: float | None = None, cd_red_for: float | None = None, ab_travel: float = 12.0
) -> Snapshot:
    snapshot = Snapshot.free_flow(network)
    travel = np.array(TRAVEL_TIME)
    travel[AB] = ab_travel
    snapshot.travel_time = travel.astype(np.float32)
    state = np.where(network.signalised, SIGNAL_GREEN, SIGNAL_NONE)
    to_green = np.zeros(network.num_edges)
    for edge, red_for in ((AB, ab_red_for), (CD, cd_red_for)):
        if red_for is not None:
            state[edge], to_green[edge] = SIGNAL_RED, red_for
    snapshot.signal_state = state.astype(np.int8)
    snapshot.time_to_green = to_green.astype(np.float32)
    return snapshot


@pytest.fixture(scope="module")
def hand() -> tuple[RoadNetwork, CandidateGenerator]:
    network = hand_network()
    return network, CandidateGenerator(network)


def edge_list(path: CandidatePath) -> list[int]:
    return path.edges.tolist()


def times(path: CandidatePath) -> tuple[float, float, float, float]:
    """(Ta, signal wait, Ti, length) of a path, to compare with hand-worked values."""
    return path.actual_time, path.signal_wait, path.ideal_time, path.length_m


def test_edge_costs_add_time_to_green_where_the_light_is_not_green(hand) -> None:
    network, _ = hand
    snapshot = hand_snapshot(network, ab_red_for=30.0, cd_red_for=100.0)
    np.testing.assert_allclose(signal_wait(network, snapshot), [30, 0, 0, 100, 0, 0])
    np.testing.assert_allclose(edge_costs(network, snapshot), [42, 11, 25, 121, 45, 10])
    green = hand_snapshot(network)
    np.testing.assert_allclose(edge_costs(network, green), TRAVEL_TIME)


def with_window(snapshot: Snapshot, edge: int, *, time_to_red: float, green_time: float, cycle_time: float) -> Snapshot:
    """``snapshot`` with a schedule on ``edge``: green in [time_to_red - green_time, time_to_red), every cycle."""
    for name, value in (("time_to_red", time_to_red), ("green_time", green_time), ("cycle_time", cycle_time)):
        getattr(snapshot, name)[edge] = value
    return snapshot


def test_wait_for_green_follows_the_window_by_hand(hand) -> None:
    network, _ = hand
    # Red for 30 s more, then green for 20 s, in a 60 s cycle: green in [30, 50), [90, 110), ...
    red = with_window(hand_snapshot(network, ab_red_for=30.0), AB, time_to_red=50.0, green_time=20.0, cycle_time=60.0)
    assert [wait_for_green(red, AB, t) for t in (12.0, 30.0, 49.0, 55.0, 100.0)] == [18.0, 0.0, 0.0, 35.0, 0.0]
    # Green for 5 s more: it turned green 15 s ago, so green in [-15, 5), [45, 65), ...
    green = with_window(hand_snapshot(network), AB, time_to_red=5.0, green_time=20.0, cycle_time=60.0)
    assert [wait_for_green(green, AB, t) for t in (0.0, 4.0, 12.0, 50.0)] == [0.0, 0.0, 33.0, 0.0]
    # No schedule (a bridge that sends none): today's red wait, whenever the vehicle arrives.
    assert wait_for_green(hand_snapshot(network, ab_red_for=30.0), AB, 100.0) == 30.0
    always = with_window(hand_snapshot(network), AB, time_to_red=60.0, green_time=60.0, cycle_time=60.0)
    assert wait_for_green(always, AB, 70.0) == 0.0
    assert wait_for_green(hand_snapshot(network, ab_red_for=math.inf), AB, 5.0) == MAX_SIGNAL_WAIT_S
    assert wait_for_green(red, BD, 1.0) == 0.0  # no light


def test_timed_route_waits_for_the_green_it_reaches_by_hand(hand) -> None:
    network, generator = hand
    snapshot = with_window(hand_snapshot(network, ab_red_for=30.0), AB, time_to_red=50.0, green_time=20.0, cycle_time=60.0)
    # A-B-D: 12 s to B's stop line (AB's travel time, within free flow 10 s x 1.2), then 18 s until
    # B's green at 30 s, then 11 s on BD.
    assert timed_route(network, snapshot, np.array([AB, BD])) == (41.0, [30.0, 11.0])
    # A candidate's eta_s is that walk; its Ta stays the searches' cost, with the 30 s B shows now.
    direct = next(p for p in generator.candidates(A, D, snapshot, k=4) if edge_list(p) == [AB, BD])
    assert (direct.eta_s, direct.edge_times) == (41.0, (30.0, 11.0))
    assert (direct.actual_time, direct.signal_wait) == (53.0, 30.0)
    # Four vehicles on AB's one lane discharge at QUEUE_HEADWAY_S (2 s) each: 8 s more at B.
    snapshot.vehicle_count[AB] = 4
    assert timed_route(network, snapshot, np.array([AB, BD]))[0] == 41.0 + 4 * QUEUE_HEADWAY_S
    # A run slower than free flow x SIGNALISED_RUN_FACTOR on a signalised edge is time stood at red.
    slow = with_window(hand_snapshot(network, ab_travel=40.0), AB, time_to_red=60.0, green_time=60.0, cycle_time=60.0)
    assert timed_route(network, slow, np.array([AB, BD]))[0] == pytest.approx(10.0 * SIGNALISED_RUN_FACTOR + 11.0)


def test_fastest_from_edge_starts_by_driving_that_edge_by_hand(hand) -> None:
    network, generator = hand
    # From EA (a vehicle on it): EA then the detour A-C-D (10 + 25 + 21 s), since B's light is red for 100 s.
    snapshot = hand_snapshot(network, ab_red_for=100.0)
    route = generator.fastest_from_edge(EA, D, snapshot)
    assert edge_list(route) == [EA, AC, CD] and route.actual_time == pytest.approx(56.0)
    # Starting on AB, the route must go on along BD whatever B's light shows.
    assert edge_list(generator.fastest_from_edge(AB, D, snapshot)) == [AB, BD]
    assert edge_list(generator.fastest_from_edge(BD, D, snapshot)) == [BD]  # already on the last edge
    with pytest.raises(UnreachableError):
        generator.fastest_from_edge(AB, E, snapshot)
    with pytest.raises(RouteQueryError, match="start_edge"):
        generator.fastest_from_edge(99, D, snapshot)


def test_shared_length_fraction_by_hand(hand) -> None:
    network, _ = hand
    # A-B-D (400 m) and A=B2-D (600 m) share BD, 200 m: 200 / 400.
    assert shared_length_fraction(np.array([AB, BD]), np.array([AB2, BD]), network.length) == pytest.approx(0.5)
    assert shared_length_fraction(np.array([AB, BD]), np.array([AC, CD]), network.length) == 0.0
    assert shared_length_fraction(np.array([AB, BD]), np.array([AB, BD]), network.length) == 1.0


def test_long_red_makes_the_detour_fastest_with_hand_computed_times(hand) -> None:
    network, generator = hand
    paths = generator.candidates(A, D, hand_snapshot(network, ab_red_for=30.0, cd_red_for=100.0), k=4)
    # Only three A→D paths exist: fewer than k come back, no duplicates.
    assert [edge_list(p) for p in paths] == [[AC, CD], [AB, BD], [AB2, BD]]
    detour, direct, parallel = paths
    # Detour: 25 + 21 s; CD's red light is at the destination, which the trip does not cross.
    assert times(detour) == pytest.approx((46, 0, 40, 600))
    # Direct: 12 + 30 (red at B) + 11 s; ideal 200/20 + 200/20.
    assert times(direct) == pytest.approx((53, 30, 20, 400))
    # Parallel road AB2 then BD: 45 + 11 s; ideal 400/10 + 200/20.
    assert times(parallel) == pytest.approx((56, 0, 50, 600))
    assert detour.junctions.tolist() == [A, C, D] and direct.junctions.tolist() == [A, B, D]
    assert (detour.source, detour.destination) == (A, D)
    assert detour.edge_ids(network) == ["AC", "CD"]


def test_load_charge_sends_the_next_vehicle_round_the_edges_others_will_drive_by_hand(hand) -> None:
    network, plain = hand
    snapshot = hand_snapshot(network)
    snapshot.future_usage = np.zeros(network.num_edges, dtype=np.int32)
    snapshot.future_usage[AB] = 20  # twenty running vehicles still to drive AB (1 lane)
    assert edge_list(plain.candidates(A, D, snapshot, k=1)[0]) == [AB, BD]  # 12 + 11 s on the live state
    np.testing.assert_allclose(load_charge(network, snapshot, 1.5), [30, 0, 0, 0, 0, 0])
    charged = CandidateGenerator(network, load_charge_s=1.5)
    paths = charged.candidates(A, D, snapshot, k=4)
    # AB now costs 12 + 20 x 1.5 = 42 s: direct 53 s, detour 25 + 21 = 46 s, parallel 45 + 11 = 56 s.
    assert [edge_list(p) for p in paths] == [[AC, CD], [AB, BD], [AB2, BD]]
    assert [p.actual_time for p in paths] == pytest.approx([46, 53, 56])
    # The charge steers the choice; the ETA stays the walk on the live state.
    direct = plain.path_from_edges([AB, BD], snapshot)
    assert paths[1].eta_s == pytest.approx(direct.eta_s) and direct.actual_time == pytest.approx(23)
    assert charged.path_from_edges([AB, BD], snapshot).actual_time == pytest.approx(53)
    assert edge_list(charged.fastest_from_edge(EA, D, snapshot)) == [EA, AC, CD]
    with pytest.raises(ValueError, match="load_charge_s"):
        CandidateGenerator(network, load_charge_s=-1.0)


def test_short_red_keeps_the_direct_path_fastest(hand) -> None:
    network, generator = hand
    paths = generator.candidates(A, D, hand_snapshot(network, ab_red_for=5.0), k=4)
    assert [edge_list(p) for p in paths] == [[AB, BD], [AC, CD], [AB2, BD]]
    assert paths[0].actual_time == pytest.approx(12 + 5 + 11)
    assert paths[0].signal_wait == pytest.approx(5)


def test_candidates_between_edges_start_and_end_on_them(hand) -> None:
    network, generator = hand
    # From EA (into A) to BD: every path starts with EA and ends with BD, so only AB and AB2 remain
    # between them. EA 10 s + AB 12 s + BD 11 s = 33 s; EA 10 + AB2 45 + BD 11 = 66 s.
    paths = generator.candidates_between_edges(EA, BD, hand_snapshot(network), k=4)
    assert [edge_list(p) for p in paths] == [[EA, AB, BD], [EA, AB2, BD]]
    assert [p.actual_time for p in paths] == pytest.approx([33, 66])
    with pytest.raises(UnreachableError, match="from edge 'BD' to edge 'EA'"):
        generator.candidates_between_edges(BD, EA, hand_snapshot(network))
    with pytest.raises(RouteQueryError, match="last_edge must be an edge index"):
        generator.candidates_between_edges(EA, 99, hand_snapshot(network))
    with pytest.raises(RouteQueryError, match="same edge"):
        generator.candidates_between_edges(AB, AB, hand_snapshot(network))


def test_k_limits_the_count_and_keeps_the_fastest(hand) -> None:
    network, generator = hand
    snapshot = hand_snapshot(network, ab_red_for=30.0)
    assert [edge_list(p) for p in generator.candidates(A, D, snapshot, k=1)] == [[AC, CD]]
    assert [edge_list(p) for p in generator.candidates(A, D, snapshot, k=2)] == [[AC, CD], [AB, BD]]


def test_overlap_bound_rejects_paths_that_share_too_much(hand) -> None:
    network, _ = hand
    # A=B2-D shares half of A-B-D's length; a 0.4 bound leaves it out.
    strict = CandidateGenerator(network, max_overlap=0.4)
    paths = strict.candidates(A, D, hand_snapshot(network, ab_red_for=5.0), k=4)
    assert [edge_list(p) for p in paths] == [[AB, BD], [AC, CD]]


def test_parallel_edges_are_separate_candidates_and_stretch_bounds_them(hand) -> None:
    network, generator = hand
    # AB is jammed (100 s). Detour 46 s is fastest; A=B2-D (45 + 11 = 56 s) is within twice that;
    # A-B-D (100 + 11 = 111 s) is not.
    jammed = hand_snapshot(network, ab_travel=100.0)
    paths = generator.candidates(A, D, jammed, k=4)
    assert [edge_list(p) for p in paths] == [[AC, CD], [AB2, BD]]
    loose = CandidateGenerator(network, max_stretch=2.0)
    assert [edge_list(p) for p in loose.candidates(A, D, jammed, k=4)] == [[AC, CD], [AB2, BD], [AB, BD]]
    tight = CandidateGenerator(network, max_stretch=0.1)
    assert [edge_list(p) for p in tight.candidates(A, D, jammed, k=4)] == [[AC, CD]]


def test_shortest_distance_is_the_minimum_length_path(hand) -> None:
    network, generator = hand
    path = generator.shortest_distance(A, D, hand_snapshot(network, ab_red_for=30.0))
    assert edge_list(path) == [AB, BD]
    assert (path.length_m, path.actual_time, path.ideal_time) == pytest.approx((400, 53, 20))


def test_path_from_edges_evaluates_a_given_route(hand) -> None:
    network, generator = hand
    snapshot = hand_snapshot(network, ab_red_for=30.0, cd_red_for=100.0)
    path = generator.path_from_edges([EA, AB, BD], snapshot)
    assert path.junctions.tolist() == [E, A, B, D]
    assert times(path) == pytest.approx((63, 30, 30, 500))
    assert not path.edges.flags.writeable
    with pytest.raises(RouteQueryError, match="not connected"):
        generator.path_from_edges([AB, CD], snapshot)
    with pytest.raises(RouteQueryError, match="non-empty"):
        generator.path_from_edges([], snapshot)
    with pytest.raises(RouteQueryError, match="outside"):
        generator.path_from_edges([AB, 99], snapshot)


def test_bad_queries_raise_clear_errors(hand) -> None:
    network, generator = hand
    snapshot = hand_snapshot(network)
    with pytest.raises(UnreachableError, match="no drivable path from junction 'A' to junction 'E'"):
        generator.candidates(A, E, snapshot)
    with pytest.raises(UnreachableError):
        generator.shortest_distance(A, E, snapshot)
    with pytest.raises(UnknownJunctionError, match="unknown junction 'nope'"):
        network.junction("nope")
    with pytest.raises(RouteQueryError, match="same junction"):
        generator.candidates(A, A, snapshot)
    for bad in (-1, 5):
        with pytest.raises(RouteQueryError, match="out of range"):
            generator.candidates(A, bad, snapshot)
    with pytest.raises(RouteQueryError, match="junction index"):
        generator.candidates("A", D, snapshot)  # type: ignore[arg-type]
    with pytest.raises(RouteQueryError, match="k must be"):
        generator.candidates(A, D, snapshot, k=0)
    assert issubclass(RouteQueryError, ValueError) and issubclass(RouteQueryError, EdgerouteError)


def test_snapshot_must_belong_to_the_network_and_hold_finite_times(hand) -> None:
    network, generator = hand
    foreign = hand_snapshot(network)
    foreign.fingerprint = "0" * 64
    with pytest.raises(SnapshotMismatchError, match="taken on network"):
        generator.candidates(A, D, foreign)
    broken = hand_snapshot(network)
    broken.travel_time[BD] = np.nan
    with pytest.raises(SnapshotFormatError, match="non-finite travel_time.*'BD'"):
        generator.candidates(A, D, broken)


def test_a_light_that_never_turns_green_is_dear_but_does_not_break_routing(hand) -> None:
    network, generator = hand
    # The bridge publishes +inf time_to_green for a link that never turns green or a light whose
    # program it does not know; one such edge used to make every route request fail.
    snapshot = hand_snapshot(network, ab_red_for=math.inf)
    assert math.isinf(float(snapshot.time_to_green[AB]))
    np.testing.assert_allclose(signal_wait(network, snapshot), [MAX_SIGNAL_WAIT_S, 0, 0, 0, 0, 0])
    costs = edge_costs(network, snapshot)
    assert np.isfinite(costs).all()
    assert costs[AB] == pytest.approx(12 + MAX_SIGNAL_WAIT_S)
    paths = generator.candidates(A, D, snapshot, k=4)
    # A-B-D now costs an hour more: beyond max_stretch of the fastest, so it is no longer offered.
    assert [edge_list(p) for p in paths] == [[AC, CD], [AB2, BD]]
    assert times(paths[0]) == pytest.approx((46, 0, 40, 600))
    assert times(paths[1]) == pytest.approx((56, 0, 50, 600))
    # A route that does cross the light still gets a finite Ta (e.g. a vehicle already on AB).
    through = generator.path_from_edges([AB, BD], snapshot)
    assert times(through) == pytest.approx((12 + MAX_SIGNAL_WAIT_S + 11, MAX_SIGNAL_WAIT_S, 20, 400))
    # +inf on a green light (or an unsignalised edge) costs nothing, like any time_to_green there.
    green = hand_snapshot(network)
    green.time_to_green[BD] = np.inf
    np.testing.assert_allclose(edge_costs(network, green), TRAVEL_TIME)


@pytest.mark.parametrize("bad", [np.nan, -1.0])
def test_time_to_green_that_is_nan_or_negative_is_rejected(hand, bad: float) -> None:
    network, generator = hand
    broken = hand_snapshot(network, ab_red_for=30.0)
    broken.time_to_green[CD] = bad
    with pytest.raises(SnapshotFormatError, match=r"1 negative or NaN time_to_green values \(first on edge 'CD'"):
        generator.candidates(A, D, broken)


def test_settings_are_validated() -> None:
    with pytest.raises(ValueError, match="max_overlap"):
        CandidateGenerator(hand_network(), max_overlap=0.0)
    with pytest.raises(ValueError, match="max_stretch"):
        CandidateGenerator(hand_network(), max_stretch=-1.0)


# ---- forbidden turns, by hand -----------------------------------------------------------------


def line_network(
    junctions: tuple[str, ...],
    xy: list[list[float]],
    edges: list[tuple[str, int, int, float]],
    forbidden: list[tuple[int, int]],
) -> RoadNetwork:
    """Unsignalised 10 m/s roads (id, from, to, length m); the default turns minus ``forbidden``."""
    e = len(edges)
    points = np.array(xy, dtype=np.float64)
    network = RoadNetwork(
        junction_ids=junctions,
        junction_xy=points,
        roundabout_junction=np.zeros(len(junctions), dtype=bool),
        edge_ids=tuple(row[0] for row in edges),
        edge_from=np.array([row[1] for row in edges], dtype=np.int32),
        edge_to=np.array([row[2] for row in edges], dtype=np.int32),
        lanes=np.ones(e, dtype=np.int16),
        length=np.array([row[3] for row in edges]),
        speed_limit=np.full(e, 10.0),
        road_type=np.full(e, ROAD_STRAIGHT, dtype=np.int8),
        complexity=np.full(e, JUNCTION_SIMPLE, dtype=np.int8),
        signalised=np.zeros(e, dtype=bool),
        tls_id=("",) * e,
        tls_link_index=np.full(e, -1, dtype=np.int32),
        edge_shapes=tuple(points[[row[1], row[2]]] for row in edges),
    )
    indptr, to = default_connections(network.edge_from, network.edge_to)
    turns = set(zip(np.repeat(np.arange(e), np.diff(indptr)).tolist(), to.tolist()))
    assert set(forbidden) <= turns, "a forbidden turn must be one the default allows"
    return network.with_connections(sorted(turns - set(forbidden)))


#   A --AB 100 m--> B --BD 100 m--> D      AB → BD is forbidden (a banned left turn), so the
#                   |               ^      only legal way is round by C: AB, BC, CD.
#                   +--BC 100 m--> C +--CD 180 m
TURN_JUNCTIONS = ("A", "B", "C", "D")
TURN_XY = [[0, 0], [100, 0], [100, -100], [200, 0]]
TURN_EDGES = [("AB", 0, 1, 100.0), ("BD", 1, 3, 100.0), ("BC", 1, 2, 100.0), ("CD", 2, 3, 180.0)]
T_AB, T_BD, T_BC, T_CD = range(4)
T_A, T_B, T_C, T_D = range(4)


def test_candidates_take_the_legal_detour_round_a_forbidden_turn() -> None:
    network = line_network(TURN_JUNCTIONS, TURN_XY, TURN_EDGES, forbidden=[(T_AB, T_BD)])
    generator = CandidateGenerator(network)
    snapshot = Snapshot.free_flow(network)
    paths = generator.candidates(T_A, T_D, snapshot, k=4)
    # The junction graph's fastest A-B-D (20 s) needs the banned turn: the one legal path is left.
    assert [edge_list(p) for p in paths] == [[T_AB, T_BC, T_CD]]
    assert times(paths[0]) == pytest.approx((38, 0, 38, 380))
    assert edge_list(generator.shortest_distance(T_A, T_D, snapshot)) == [T_AB, T_BC, T_CD]
    # Without the ban both paths are candidates, the direct one first (10 + 10 s).
    free = line_network(TURN_JUNCTIONS, TURN_XY, TURN_EDGES, forbidden=[])
    paths = CandidateGenerator(free).candidates(T_A, T_D, Snapshot.free_flow(free), k=4)
    assert [edge_list(p) for p in paths] == [[T_AB, T_BD], [T_AB, T_BC, T_CD]]
    assert paths[0].actual_time == pytest.approx(20)


def test_path_from_edges_rejects_a_forbidden_turn() -> None:
    network = line_network(TURN_JUNCTIONS, TURN_XY, TURN_EDGES, forbidden=[(T_AB, T_BD)])
    generator = CandidateGenerator(network)
    snapshot = Snapshot.free_flow(network)
    with pytest.raises(RouteQueryError, match=r"forbidden turn.*from edge 'AB' \(position 0\) to edge 'BD'.*\['BC'\]"):
        generator.path_from_edges([T_AB, T_BD], snapshot)
    assert times(generator.path_from_edges([T_AB, T_BC, T_CD], snapshot)) == pytest.approx((38, 0, 38, 380))
    # CD → DE forbidden leaves CD a dead end, and the error says so.
    T_DE = 4
    dead_end = line_network(
        TURN_JUNCTIONS + ("E",), TURN_XY + [[300, 0]], TURN_EDGES + [("DE", 3, 4, 100.0)], forbidden=[(T_CD, T_DE)]
    )
    with pytest.raises(RouteQueryError, match=r"position 1.*only continue on no edge \(a dead end\)"):
        CandidateGenerator(dead_end).path_from_edges([T_BC, T_CD, T_DE], Snapshot.free_flow(dead_end))


def test_turn_rules_can_make_a_pair_unreachable() -> None:
    network = line_network(TURN_JUNCTIONS, TURN_XY, TURN_EDGES, forbidden=[(T_AB, T_BD), (T_AB, T_BC)])
    generator = CandidateGenerator(network)
    with pytest.raises(UnreachableError, match="from junction 'A' to junction 'D' that makes only allowed turns"):
        generator.candidates(T_A, T_D, Snapshot.free_flow(network))
    with pytest.raises(UnreachableError):
        generator.shortest_distance(T_A, T_D, Snapshot.free_flow(network))
    # B → D is still fine: the rule binds only traffic arriving on AB.
    assert edge_list(generator.candidates(T_B, T_D, Snapshot.free_flow(network), k=1)[0]) == [T_BD]


#   S --SX 100 m--> X --XD 100 m--> D     SX → XD is forbidden: a driver goes round the block
#   |               ^  \                ^   X-Y-Z-X (50 m each) and then straight on to D, so the
#   |            ZX |   XY              |   fastest legal path crosses X twice. S-W-D (450 m) is
#   |               Z <-YZ- Y           |   the simple alternative. All roads 10 m/s.
#   +--SW 200 m--> W ------WD 250 m-----+
LOOP_JUNCTIONS = ("S", "X", "Y", "Z", "D", "W")
LOOP_XY = [[0, 0], [100, 0], [150, -50], [100, -50], [200, 0], [100, -200]]
LOOP_EDGES = [("SX", 0, 1, 100.0), ("XD", 1, 4, 100.0), ("XY", 1, 2, 50.0), ("YZ", 2, 3, 50.0),
              ("ZX", 3, 1, 50.0), ("SW", 0, 5, 200.0), ("WD", 5, 4, 250.0)]  # fmt: skip
L_SX, L_XD, L_XY, L_YZ, L_ZX, L_SW, L_WD = range(7)


def test_fastest_path_may_loop_round_a_block_but_alternatives_are_simple() -> None:
    network = line_network(LOOP_JUNCTIONS, LOOP_XY, LOOP_EDGES, forbidden=[(L_SX, L_XD)])
    generator = CandidateGenerator(network)
    paths = generator.candidates(0, 4, Snapshot.free_flow(network), k=4)
    assert [edge_list(p) for p in paths] == [[L_SX, L_XY, L_YZ, L_ZX, L_XD], [L_SW, L_WD]]
    loop, detour = paths
    assert loop.junctions.tolist() == [0, 1, 2, 3, 1, 4]
    assert times(loop) == pytest.approx((35, 0, 35, 350))  # 10 + 5 + 5 + 5 + 10 s
    assert times(detour) == pytest.approx((45, 0, 45, 450))  # 20 + 25 s


# ---- real SUMO nets --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def grid_network(tmp_path_factory: pytest.TempPathFactory) -> RoadNetwork:
    """A 6x6 grid of 200 m two-lane streets with guessed traffic lights, made by netgenerate."""
    out = tmp_path_factory.mktemp("grid") / "grid.net.xml"
    subprocess.run(
        [str(BIN / "netgenerate"), "--grid", "--grid.number", "6", "--grid.length", "200", "--tls.guess",
         "--default.lanenumber", "2", "--seed", "1", "-o", str(out)],
        check=True, capture_output=True,
    )  # fmt: skip
    return RoadNetwork.from_net_xml(out)


@pytest.fixture(scope="module")
def restricted_grid_network(grid_network: RoadNetwork, tmp_path_factory: pytest.TempPathFactory) -> RoadNetwork:
    """The grid with the turn A0A1 → A1B1 deleted by a connection file, as an OSM restriction would."""
    work = tmp_path_factory.mktemp("restricted")
    connections = work / "delete.con.xml"
    connections.write_text('<connections>\n    <delete from="A0A1" to="A1B1"/>\n</connections>\n')
    out = work / "restricted.net.xml"
    subprocess.run(
        [str(BIN / "netconvert"), "-s", grid_network.source, "--connection-files", str(connections), "--no-warnings",
         "-o", str(out)],
        check=True, capture_output=True,
    )  # fmt: skip
    return RoadNetwork.from_net_xml(out)


@pytest.fixture(scope="module")
def lust_network(lust_osm: Path, tmp_path_factory: pytest.TempPathFactory) -> RoadNetwork:
    """The full LuST map (2,233 junctions, with parallel edges), converted as its README says."""
    out = tmp_path_factory.mktemp("lust") / "full.net.xml"
    subprocess.run(
        [str(BIN / "netconvert"), "--osm-files", str(lust_osm), "--geometry.remove", "--roundabouts.guess",
         "--ramps.guess", "--junctions.join", "--tls.guess-signals", "--tls.discard-simple", "--tls.join",
         "--no-turnarounds", "--no-warnings", "-o", str(out)],
        check=True, capture_output=True,
    )  # fmt: skip
    return RoadNetwork.from_net_xml(out)


def busy_snapshot(network: RoadNetwork, seed: int) -> Snapshot:
    """Travel times 1-3x free flow and half the lights red for up to a minute."""
    rng = np.random.default_rng(seed)
    snapshot = Snapshot.free_flow(network)
    red = network.signalised & (rng.random(network.num_edges) < 0.5)
    snapshot.travel_time = (network.free_flow_time * rng.uniform(1, 3, network.num_edges)).astype(np.float32)
    snapshot.signal_state = np.where(red, SIGNAL_RED, snapshot.signal_state).astype(np.int8)
    snapshot.time_to_green = np.where(red, rng.uniform(0, 60, network.num_edges), 0).astype(np.float32)
    return snapshot


def sumo_transitions(net_file: str | Path) -> set[tuple[str, str]]:
    """Edge-to-edge transitions in the net's own <connection> list, read by sumolib (internal edges left out)."""
    import sumolib

    return {
        (c.attr_from, c.to)
        for c in sumolib.xml.parse_fast(str(net_file), "connection", ["from", "to"])
        if not c.attr_from.startswith(":") and not c.to.startswith(":")
    }


class LineGraphReference:
    """Independent edge-based Dijkstra: networkx's line graph of the junction multigraph (a node
    per edge, an arc per pair of edges meeting at a junction) minus the turns the network forbids.

    An arc a→b costs b's travel time plus a's signal wait and junction crossing (a's end junction), a virtual
    source reaches each edge leaving the source at that edge's travel time, and each edge into the
    destination reaches a virtual target for free: the documented model, written the other way
    round from the generator's (which charges an arc with the edge it leaves).
    """

    def __init__(self, network: RoadNetwork, snapshot: Snapshot) -> None:
        self.network = network
        junctions = nx.MultiDiGraph()
        for e in range(network.num_edges):
            junctions.add_edge(int(network.edge_from[e]), int(network.edge_to[e]), key=e)
        self.graph = nx.line_graph(junctions)
        self.node = {key: (u, v, key) for u, v, key in self.graph.nodes}
        allowed = set(zip(network.conn_from.tolist(), network.conn_to.tolist()))
        every = {(a[2], b[2]) for a, b in self.graph.edges()}
        assert allowed <= every, "an allowed turn joins edges that do not meet"
        self.graph.remove_edges_from([(a, b) for a, b in list(self.graph.edges()) if (a[2], b[2]) not in allowed])
        self.travel = snapshot.travel_time.astype(np.float64)
        self.wait = np.where(network.signalised & (snapshot.signal_state != SIGNAL_GREEN), snapshot.time_to_green, 0.0)
        self.wait = self.wait + network.junction_crossing_s

    def fastest(self, source: int, destination: int, weight: str = "time") -> float:
        """Least cost from source to destination (inf when the turns allow no path)."""
        net = self.network
        by_time = weight == "time"
        entering = self.travel if by_time else net.length
        leaving = self.wait if by_time else np.zeros(net.num_edges)
        graph = self.graph
        for e in np.flatnonzero(net.edge_from == source).tolist():
            graph.add_edge("S", self.node[e])
        for e in np.flatnonzero(net.edge_to == destination).tolist():
            graph.add_edge(self.node[e], "T")

        def cost(a: object, b: object, _: dict) -> float:
            if b == "T":
                return 0.0
            return float(entering[b[2]]) + (0.0 if a == "S" else float(leaving[a[2]]))

        try:
            return float(nx.dijkstra_path_length(graph, "S", "T", weight=cost))
        except nx.NetworkXNoPath:
            return math.inf
        finally:
            graph.remove_nodes_from(["S", "T"])


def check_candidates(
    network: RoadNetwork,
    generator: CandidateGenerator,
    snapshot: Snapshot,
    pairs: np.ndarray,
    sumo_turns: set[tuple[str, str]],
) -> int:
    """Assert every property of the candidates for each pair; return how many candidates came back."""
    total = 0
    reference = LineGraphReference(network, snapshot)
    bound = generator.settings.max_overlap
    for source, destination in pairs.tolist():
        fastest = reference.fastest(source, destination)
        if not math.isfinite(fastest):
            with pytest.raises(UnreachableError):
                generator.candidates(source, destination, snapshot)
            continue
        paths = generator.candidates(source, destination, snapshot, k=4)
        assert 1 <= len(paths) <= 4
        total += len(paths)
        for rank, path in enumerate(paths):
            edges, junctions = path.edges, path.junctions
            assert edges.dtype == np.int32 and junctions.dtype == np.int32
            assert len(junctions) == len(edges) + 1
            assert junctions[0] == source and junctions[-1] == destination
            np.testing.assert_array_equal(network.edge_from[edges], junctions[:-1])
            np.testing.assert_array_equal(network.edge_to[edges], junctions[1:])
            assert network.turns_allowed(edges[:-1], edges[1:]).all(), "candidate makes a turn the network forbids"
            ids = path.edge_ids(network)
            assert set(zip(ids[:-1], ids[1:])) <= sumo_turns, "candidate makes a turn SUMO's net does not connect"
            assert len(set(edges.tolist())) == len(edges), "candidate drives an edge twice"
            if rank > 0:
                assert len(set(junctions.tolist())) == len(junctions), "alternative revisits a junction"
            again = generator.path_from_edges(edges.tolist(), snapshot)
            assert again.actual_time == pytest.approx(path.actual_time)
            # Ti: free flow on the edges and through every junction but the last edge's.
            crossed = network.junction_crossing_s[edges[:-1]].sum()
            assert again.ideal_time == pytest.approx(float(network.free_flow_time[edges].sum() + crossed))
        times = [p.actual_time for p in paths]
        assert times == sorted(times)
        assert paths[0].actual_time == pytest.approx(fastest, rel=1e-9)
        for i, a in enumerate(paths):
            for b in paths[i + 1 :]:
                assert not np.array_equal(a.edges, b.edges), "duplicate candidate"
                assert shared_length_fraction(a.edges, b.edges, network.length) <= bound + 1e-9
                assert b.actual_time <= paths[0].actual_time * (1 + generator.settings.max_stretch) + 1e-6
    return total


def check_shortest_distance(network: RoadNetwork, generator: CandidateGenerator, pairs: np.ndarray) -> None:
    snapshot = Snapshot.free_flow(network)
    reference = LineGraphReference(network, snapshot)
    for source, destination in pairs.tolist():
        expected = reference.fastest(source, destination, weight="length")
        if math.isfinite(expected):
            shortest = generator.shortest_distance(source, destination, snapshot)
            assert shortest.length_m == pytest.approx(expected)
            assert network.turns_allowed(shortest.edges[:-1], shortest.edges[1:]).all()


def random_pairs(network: RoadNetwork, count: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    pairs = rng.integers(0, network.num_junctions, size=(count * 2, 2))
    return pairs[pairs[:, 0] != pairs[:, 1]][:count]


def test_candidates_on_a_sumo_grid(grid_network: RoadNetwork) -> None:
    generator = CandidateGenerator(grid_network)
    pairs = random_pairs(grid_network, 40, seed=1)
    turns = sumo_transitions(grid_network.source)
    for seed in (0, 1):
        found = check_candidates(grid_network, generator, busy_snapshot(grid_network, seed), pairs, turns)
        # A two-way grid is rich in alternatives: most queries must get all four.
        assert found >= 0.8 * 4 * len(pairs)
    check_shortest_distance(grid_network, generator, pairs[:10])


def test_candidates_avoid_a_turn_deleted_from_a_sumo_net(
    grid_network: RoadNetwork, restricted_grid_network: RoadNetwork
) -> None:
    restricted = restricted_grid_network
    banned = (restricted.edge_index["A0A1"], restricted.edge_index["A1B1"])
    assert not restricted.allows_turn(*banned) and grid_network.allows_turn(*banned)
    # Jam A0B0 so that, turns aside, the fastest A0 → B1 path is A0A1 then the banned A1B1.
    snapshot = Snapshot.free_flow(restricted)
    snapshot.travel_time[restricted.edge_index["A0B0"]] = 1000.0
    source, destination = restricted.junction("A0"), restricted.junction("B1")
    on_grid = dataclasses.replace(snapshot, fingerprint=grid_network.fingerprint)
    unrestricted = CandidateGenerator(grid_network).candidates(source, destination, on_grid, k=1)
    assert unrestricted[0].edge_ids(grid_network) == ["A0A1", "A1B1"]
    generator = CandidateGenerator(restricted)
    paths = generator.candidates(source, destination, snapshot, k=4)
    assert paths[0].edge_ids(restricted)[:2] != ["A0A1", "A1B1"]
    turns = sumo_transitions(restricted.source)
    check_candidates(restricted, generator, snapshot, np.array([[source, destination]]), turns)
    check_candidates(restricted, generator, busy_snapshot(restricted, 2), random_pairs(restricted, 20, seed=3), turns)
    with pytest.raises(RouteQueryError, match="forbidden turn"):
        generator.path_from_edges(list(banned), snapshot)


def test_candidates_on_the_full_lust_map(lust_network: RoadNetwork) -> None:
    pair_keys = lust_network.edge_from.astype(np.int64) * lust_network.num_junctions + lust_network.edge_to
    assert len(np.unique(pair_keys)) < lust_network.num_edges, "expected parallel edges, which this test exercises"
    generator = CandidateGenerator(lust_network)
    pairs = random_pairs(lust_network, 25, seed=2)
    snapshot = busy_snapshot(lust_network, 3)
    turns = sumo_transitions(lust_network.source)
    found = check_candidates(lust_network, generator, snapshot, pairs, turns)
    assert found >= 3 * len(pairs) * 0.7
    check_shortest_distance(lust_network, generator, pairs[:5])

    # The map's banned turns that are not U-turns (OSM restrictions): for each a → b, route from a's
    # start to b's end, where the junction graph's direct path is exactly the banned turn.
    net = lust_network
    indptr, to = default_connections(net.edge_from, net.edge_to)
    assumed = set(zip(np.repeat(np.arange(net.num_edges), np.diff(indptr)).tolist(), to.tolist()))
    banned = sorted(assumed - set(zip(net.conn_from.tolist(), net.conn_to.tolist())))
    assert len(banned) >= 3, "expected OSM turn restrictions on the LuST map"
    banned_pairs = np.array([[net.edge_from[a], net.edge_to[b]] for a, b in banned])
    check_candidates(net, generator, snapshot, banned_pairs, turns)
    check_shortest_distance(net, generator, banned_pairs)
    # Some of them can only be made up for by looping round a block: the fastest path then crosses
    # a junction twice (and stays exact, as check_candidates asserted).
    loops = [generator.candidates(int(s), int(d), snapshot, k=1)[0].junctions for s, d in banned_pairs.tolist()]
    assert any(len(set(j.tolist())) < len(j) for j in loops)


def test_junction_crossings_are_paid_at_every_edge_but_the_last(hand) -> None:
    base, _ = hand
    # Crossing A takes 1 s, B 8 s (a slow turn), C 2 s; D is only arrived at.
    crossing = np.zeros(base.num_edges)
    crossing[[EA, AB, AB2, AC]] = [1.0, 8.0, 8.0, 2.0]
    network = dataclasses.replace(base, junction_crossing_s=crossing)
    generator = CandidateGenerator(network)
    snapshot = hand_snapshot(network)
    # A→D over AB, BD: 12 + 11 s driving and B's 8 s: Ta 31 s; AC, CD: 25 + 21 + 2 = 48 s.
    # Ti: 10 + 10 + 8 = 28 s and 20 + 20 + 2 = 42 s.
    paths = generator.candidates(A, D, snapshot, k=2)
    assert [edge_list(p) for p in paths] == [[AB, BD], [AC, CD]]
    assert times(paths[0]) == pytest.approx((31, 0, 28, 400))
    assert times(paths[1]) == pytest.approx((48, 0, 42, 600))
    assert generator.ideal_time(A, D) == pytest.approx(28.0)
    assert generator.ideal_time(E, D) == pytest.approx(10.0 + 1.0 + 28.0)
    assert generator.ideal_time_from_edge(EA, D) == pytest.approx(39.0)
    # Arriving crosses nothing: A→B is AB alone, 12 s, Ti 10 s.
    assert times(generator.candidates(A, B, snapshot, k=1)[0]) == pytest.approx((12, 0, 10, 200))
    # The crossing is part of the junction's cost, beside the signal wait.
    np.testing.assert_allclose(
        edge_costs(network, hand_snapshot(network, ab_red_for=30.0)) - edge_costs(base, hand_snapshot(base)),
        [38.0, 0, 2.0, 0, 8.0, 1.0],
    )
    with pytest.raises(NetworkError, match="junction_crossing_s must hold one value per edge"):
        dataclasses.replace(base, junction_crossing_s=np.zeros(3))
    with pytest.raises(NetworkError, match="finite, non-negative"):
        dataclasses.replace(base, junction_crossing_s=np.full(base.num_edges, -1.0))


def test_ideal_time_is_the_least_free_flow_time_of_any_route_by_hand(hand) -> None:
    network, generator = hand
    # A→D: AB + BD = 200/20 + 200/20 = 20 s beats AC + CD = 40 s and AB2 + BD = 50 s, whatever
    # the live state: Ti ignores traffic and signals.
    assert generator.ideal_time(A, D) == pytest.approx(20.0)
    assert generator.ideal_time(E, D) == pytest.approx(10.0 + 20.0)
    assert generator.ideal_time(A, B) == pytest.approx(10.0)
    # A trip that must start on a given edge: from AC the best is AC + CD = 40 s.
    assert generator.ideal_time_from_edge(AC, D) == pytest.approx(40.0)
    assert generator.ideal_time_from_edge(EA, D) == pytest.approx(30.0)
    assert generator.ideal_time_from_edge(CD, D) == pytest.approx(20.0)
    # The request's Ti is what the fastest free-flow candidate's own Ti is.
    free = Snapshot.free_flow(network)
    assert generator.candidates(A, D, free, k=1)[0].ideal_time == pytest.approx(generator.ideal_time(A, D))
    with pytest.raises(UnreachableError, match="no drivable path"):
        generator.ideal_time(D, A)
    with pytest.raises(UnreachableError):
        generator.ideal_time(A, E)
    with pytest.raises(RouteQueryError, match="same junction"):
        generator.ideal_time(A, A)
    with pytest.raises(RouteQueryError, match="out of range"):
        generator.ideal_time_from_edge(99, D)
    assert math.isinf(generator.ideal_time_from_edge(BD, C))


def test_a_frozen_snapshot_is_checked_once_and_an_unfrozen_one_every_time(grid_network: RoadNetwork, monkeypatch: pytest.MonkeyPatch) -> None:
    import models.paths

    checks: list[int] = []
    real = models.paths._check_snapshot
    monkeypatch.setattr(models.paths, "_check_snapshot", lambda net, snap: (checks.append(1), real(net, snap))[1])
    generator = CandidateGenerator(grid_network)
    loose = Snapshot.free_flow(grid_network)
    for _ in range(2):
        generator.candidates(0, grid_network.num_junctions - 1, loose, 3)
    assert len(checks) >= 2  # every call checks
    checks.clear()
    frozen = Snapshot.free_flow(grid_network).freeze()
    first = generator.candidates(0, grid_network.num_junctions - 1, frozen, 3)
    again = generator.candidates(0, grid_network.num_junctions - 1, frozen, 3)
    assert len(checks) == 1
    assert [p.edges.tolist() for p in first] == [p.edges.tolist() for p in again]
    assert [p.eta_s for p in first] == [p.eta_s for p in generator.candidates(0, grid_network.num_junctions - 1, loose, 3)]
    # A broken frozen snapshot is refused on every call, not cached as checked.
    broken = dataclasses.replace(Snapshot.free_flow(grid_network), fingerprint="0" * 64).freeze()
    for _ in range(2):
        with pytest.raises(SnapshotMismatchError):
            generator.candidates(0, grid_network.num_junctions - 1, broken, 3)
