"""Re-plan triggers with hand-made trips and snapshots: deviation, the ETA margin at its boundaries
(with and without the planned ETA), and behaviour divergence from a stored profile."""

from __future__ import annotations


import numpy as np
import pytest

from models.behaviour import BehaviourEstimator, EstimatorConfig
from models.errors import RouteQueryError
from models.network import JUNCTION_COMPLEX, JUNCTION_SIMPLE, ROAD_CURVED, ROAD_STRAIGHT, RoadNetwork
from models.profiling import DriverProfile
from models.snapshot import SIGNAL_GREEN, SIGNAL_NONE, SIGNAL_RED, Snapshot
from service.stores.base import TripRecord
from service.replan import (
    ReplanReason,
    behaviour_diverges,
    deviated,
    eta_degraded,
    is_internal_edge,
    planned_remaining_eta,
    remaining_edges,
    remaining_eta,
    road_attributes,
)

# A straight road A-B-C-D-E, one way, 10 m/s everywhere: free-flow times 10, 20, 30, 40 s.
JUNCTIONS = ("A", "B", "C", "D", "E")
EDGES = ("AB", "BC", "CD", "DE")
LENGTHS = (100.0, 200.0, 300.0, 400.0)
SIGNALISED = (False, True, False, True)  # BC and DE end at a light


def line_network() -> RoadNetwork:
    xy = np.array([[100.0 * i, 0.0] for i in range(len(JUNCTIONS))])
    e = len(EDGES)
    return RoadNetwork(
        junction_ids=JUNCTIONS,
        junction_xy=xy,
        roundabout_junction=np.zeros(len(JUNCTIONS), dtype=bool),
        edge_ids=EDGES,
        edge_from=np.arange(e, dtype=np.int32),
        edge_to=np.arange(1, e + 1, dtype=np.int32),
        lanes=np.array([1, 2, 3, 1], dtype=np.int16),
        length=np.array(LENGTHS),
        speed_limit=np.full(e, 10.0),
        road_type=np.array([ROAD_STRAIGHT, ROAD_CURVED, ROAD_STRAIGHT, ROAD_STRAIGHT], dtype=np.int8),
        complexity=np.array([JUNCTION_SIMPLE, JUNCTION_COMPLEX, JUNCTION_SIMPLE, JUNCTION_SIMPLE], dtype=np.int8),
        signalised=np.array(SIGNALISED),
        tls_id=tuple("tls" if s else "" for s in SIGNALISED),
        tls_link_index=np.array([0 if s else -1 for s in SIGNALISED], dtype=np.int32),
        edge_shapes=tuple(xy[[i, i + 1]] for i in range(e)),
    )


@pytest.fixture(scope="module")
def network() -> RoadNetwork:
    return line_network()


def snapshot_with(
    network: RoadNetwork, travel: tuple[float, ...], *, red_for: dict[str, float] | None = None, occupancy: tuple[float, ...] | None = None
) -> Snapshot:
    snapshot = Snapshot.free_flow(network, seq=3)
    snapshot.travel_time = np.array(travel, dtype=np.float32)
    snapshot.mean_speed = (network.length / snapshot.travel_time).astype(np.float32)
    state = np.where(network.signalised, SIGNAL_GREEN, SIGNAL_NONE)
    wait = np.zeros(network.num_edges)
    for edge, seconds in (red_for or {}).items():
        state[network.edge_index[edge]] = SIGNAL_RED
        wait[network.edge_index[edge]] = seconds
    snapshot.signal_state = state.astype(np.int8)
    snapshot.time_to_green = wait.astype(np.float32)
    if occupancy is not None:
        snapshot.occupancy = np.array(occupancy, dtype=np.float32)
    return snapshot


TRIP = TripRecord("car", 1, EDGES, edge_times=(10.0, 20.0, 30.0, 40.0))


# ---- deviation ----------------------------------------------------------------------------------


def test_deviation_is_an_edge_off_the_planned_route() -> None:
    assert deviated(TRIP, "BC") is False
    assert deviated(TRIP, "DE") is False
    assert deviated(TRIP, "CX") is True
    assert deviated(TRIP, "BA") is True


def test_junction_interiors_and_unknown_positions_are_not_deviations() -> None:
    assert is_internal_edge(":B_0") and not is_internal_edge("BC")
    assert deviated(TRIP, ":B_0") is False
    assert deviated(TRIP, None) is False


def test_trip_without_edges_is_refused() -> None:
    with pytest.raises(RouteQueryError, match="a trip needs 'edges'"):
        deviated(TripRecord("car", 1, ()), "AB")
    with pytest.raises(ValueError, match="3 edge_times for 4 edges"):
        TripRecord("car", 1, EDGES, edge_times=(1.0, 2.0, 3.0))
    with pytest.raises(ValueError, match="integer plan_id"):
        TripRecord("car", True, EDGES)


def test_remaining_edges_run_from_the_current_edge_on() -> None:
    assert remaining_edges(TRIP, "AB") == ["AB", "BC", "CD", "DE"]
    assert remaining_edges(TRIP, "CD") == ["CD", "DE"]
    looped = TripRecord("car", 1, ("AB", "BC", "CB", "BC", "CD"))
    assert remaining_edges(looped, "BC") == ["BC", "CB", "BC", "CD"]
    assert remaining_edges(looped, "BC", start_at=2) == ["BC", "CD"]
    with pytest.raises(RouteQueryError, match="not on the planned route"):
        remaining_edges(TRIP, "XY")


def test_planned_remaining_eta_sums_the_tail_of_the_plans_edge_times() -> None:
    assert planned_remaining_eta(TRIP, ["CD", "DE"]) == 70.0
    assert planned_remaining_eta(TRIP, list(EDGES)) == 100.0
    assert planned_remaining_eta(TripRecord("car", 1, EDGES), ["DE"]) is None
    with pytest.raises(RouteQueryError, match="tail of the trip's route"):
        planned_remaining_eta(TRIP, ["BC"])


# ---- ETA --------------------------------------------------------------------------------------


def test_remaining_eta_adds_signal_waits_except_at_the_last_edge(network: RoadNetwork) -> None:
    free = snapshot_with(network, (10.0, 20.0, 30.0, 40.0))
    assert remaining_eta(["BC", "CD", "DE"], free, network) == (90.0, 90.0)
    # BC's light is red for 12 s (crossed), DE's for 50 s (the last edge: arriving crosses no junction).
    red = snapshot_with(network, (10.0, 20.0, 30.0, 40.0), red_for={"BC": 12.0, "DE": 50.0})
    assert remaining_eta(["BC", "CD", "DE"], red, network) == (102.0, 90.0)
    assert remaining_eta([1, 2, 3], red, network) == (102.0, 90.0)


def test_eta_margin_boundaries_without_a_planned_eta(network: RoadNetwork) -> None:
    # Ideal of CD + DE is 30 + 40 = 70 s; with margin 0.25 the bound is 87.5 s, and "exceeds" is strict.
    at_bound = snapshot_with(network, (10.0, 20.0, 47.5, 40.0))
    assert eta_degraded(["CD", "DE"], at_bound, network, 0.25) is False
    above = snapshot_with(network, (10.0, 20.0, 48.0, 40.0))
    assert eta_degraded(["CD", "DE"], above, network, 0.25) is True
    assert eta_degraded(["CD", "DE"], above, network, 0.3) is False  # bound 91 s
    # Margin 0: any delay over free flow counts.
    assert eta_degraded(["CD", "DE"], snapshot_with(network, (10.0, 20.0, 30.5, 40.0)), network, 0.0) is True
    assert eta_degraded(["CD", "DE"], snapshot_with(network, (10.0, 20.0, 30.0, 40.0)), network, 0.0) is False


def test_a_red_light_on_the_remaining_route_can_degrade_the_eta(network: RoadNetwork) -> None:
    # BC + CD + DE: ideal 90 s, bound 112.5 s at margin 0.25. A 22.5 s red at BC reaches it, 23 s passes it.
    base = (10.0, 20.0, 30.0, 40.0)
    assert eta_degraded(["BC", "CD", "DE"], snapshot_with(network, base, red_for={"BC": 22.5}), network, 0.25) is False
    assert eta_degraded(["BC", "CD", "DE"], snapshot_with(network, base, red_for={"BC": 23.0}), network, 0.25) is True
    # The same red at the last edge's light is never crossed.
    assert eta_degraded(["BC", "CD", "DE"], snapshot_with(network, base, red_for={"DE": 500.0}), network, 0.25) is False


def test_planned_eta_holds_back_replans_until_it_got_worse_by_the_margin(network: RoadNetwork) -> None:
    # CD + DE now take 60 + 40 = 100 s: above the free-flow bound 87.5 s.
    congested = snapshot_with(network, (10.0, 20.0, 60.0, 40.0))
    assert eta_degraded(["CD", "DE"], congested, network, 0.25) is True
    # Planned at 80 s: bound 100 s, not exceeded; planned at 79 s: bound 98.75 s, exceeded.
    assert eta_degraded(["CD", "DE"], congested, network, 0.25, planned_eta=80.0) is False
    assert eta_degraded(["CD", "DE"], congested, network, 0.25, planned_eta=79.0) is True
    # Worse than planned but still within the free-flow margin: no re-plan.
    mild = snapshot_with(network, (10.0, 20.0, 40.0, 40.0))
    assert eta_degraded(["CD", "DE"], mild, network, 0.25, planned_eta=70.0) is False
    # With the trip's own edge times: CD + DE were planned at 30 + 40 = 70 s.
    remaining = remaining_edges(TRIP, "CD")
    assert eta_degraded(remaining, congested, network, 0.25, planned_eta=planned_remaining_eta(TRIP, remaining)) is True


def test_eta_check_rejects_bad_input(network: RoadNetwork) -> None:
    free = snapshot_with(network, (10.0, 20.0, 30.0, 40.0))
    for margin in (-0.1, float("nan"), float("inf"), True):
        with pytest.raises(ValueError, match="ETA margin"):
            eta_degraded(["CD"], free, network, margin)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="planned ETA"):
        eta_degraded(["CD"], free, network, 0.25, planned_eta=float("nan"))
    with pytest.raises(RouteQueryError, match="no edges"):
        eta_degraded([], free, network, 0.25)
    with pytest.raises(RouteQueryError, match="not in this network"):
        eta_degraded(["ZZ"], free, network, 0.25)
    with pytest.raises(RouteQueryError, match="neither an edge id nor an index"):
        eta_degraded([7], free, network, 0.25)


# ---- behaviour ----------------------------------------------------------------------------------


def profile(normal_share: float, lanes_two: tuple[int, int] | None = None) -> DriverProfile:
    counts = {} if lanes_two is None else {"lanes": {"two": {"traversals": lanes_two[0], "normal": lanes_two[1]}}}
    return DriverProfile(
        preferences={"road_type": "straight", "lanes": "two", "complexity": "simple", "traffic": "low"},
        confidence={}, traversals=200, normal_share=normal_share, counts=counts,
    )  # fmt: skip


def feed(estimator: BehaviourEstimator, seconds: float, acceleration: float, step: float = 0.5) -> None:
    for t in np.arange(0.0, seconds + 1e-9, step):
        estimator.update({"timestamp": float(t), "longitudinal_acceleration": acceleration, "lateral_acceleration": 0.0,
                          "longitudinal_speed": 10.0, "speed_limit": 13.9})  # fmt: skip


def aggressive_estimator(seconds: float = 10.0) -> BehaviourEstimator:
    estimator = BehaviourEstimator()
    feed(estimator, seconds, 5.0)  # 5 m/s^2 is past the 0.35 g (3.43 m/s^2) harsh-acceleration bound
    return estimator


def test_aggressive_driving_diverges_from_a_calm_profile() -> None:
    estimator = aggressive_estimator()
    assert estimator.current.ready
    assert behaviour_diverges(estimator, profile(0.9)) is True
    # min_expected_normal is 0.5: a driver usually aggressive is not diverging.
    assert behaviour_diverges(estimator, profile(0.3)) is False
    assert behaviour_diverges(estimator, profile(EstimatorConfig().min_expected_normal)) is True


def test_calm_or_too_short_windows_and_missing_profiles_do_not_diverge() -> None:
    calm = BehaviourEstimator()
    feed(calm, 10.0, 0.5)
    assert behaviour_diverges(calm, profile(0.9)) is False
    short = aggressive_estimator(seconds=2.0)  # under min_window_s (5 s): not ready
    assert not short.current.ready and behaviour_diverges(short, profile(0.9)) is False
    assert behaviour_diverges(aggressive_estimator(), None) is False


def test_the_profile_on_the_current_road_decides(network: RoadNetwork) -> None:
    estimator = aggressive_estimator()
    # Overall 90 % normal, but on two-lane roads 1 of 10: (1 + 1) / (10 + 2) = 0.17 < 0.5.
    stored = profile(0.9, lanes_two=(10, 1))
    road = road_attributes(network, snapshot_with(network, (10.0, 20.0, 30.0, 40.0)), "BC")
    assert road == {"road_type": "curved", "lanes": "two", "complexity": "complex", "traffic": "low"}
    assert behaviour_diverges(estimator, stored, {"lanes": road["lanes"]}) is False
    assert behaviour_diverges(estimator, stored) is True
    # The stored dict form works as the profile itself does.
    assert behaviour_diverges(estimator, stored.to_dict(), {"lanes": "two"}) is False
    with pytest.raises(ValueError, match="not a DriverProfile dict"):
        behaviour_diverges(estimator, {"normal_share": 0.9})


def test_road_attributes_read_traffic_from_the_snapshot(network: RoadNetwork) -> None:
    busy = snapshot_with(network, (10.0, 20.0, 30.0, 40.0), occupancy=(0.0, 0.0, 0.35, 0.0))
    assert road_attributes(network, busy, "CD") == {"road_type": "straight", "lanes": "three", "complexity": "simple", "traffic": "high"}
    assert road_attributes(network, busy, 0)["lanes"] == "one"


def test_reasons_are_the_push_messages_strings() -> None:
    assert [r.value for r in ReplanReason] == ["deviation", "behaviour", "eta"]
    assert ReplanReason("eta") is ReplanReason.ETA


def test_an_eta_replan_must_save_more_than_the_minimum_gain() -> None:
    from service.replan import faster_enough

    assert faster_enough(89.0, 100.0, 0.1) is True  # saves 11 s of 100
    assert faster_enough(90.0, 100.0, 0.1) is False  # exactly 10 %: not more
    assert faster_enough(100.0, 100.0, 0.0) is False  # the same route saves nothing
    assert faster_enough(99.9, 100.0, 0.0) is True
    for bad in (-0.1, 1.0, True, float("nan")):
        with pytest.raises(ValueError, match="min_gain must be a fraction"):
            faster_enough(50.0, 100.0, bad)  # type: ignore[arg-type]
