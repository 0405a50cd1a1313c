"""TripUsage: the edges this worker's running trips have still ahead, and the snapshot planned on."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from models.snapshot import Snapshot
from service.usage import EXPIRY_MIN_S, TripUsage
from test_api_common import (  # noqa: F401  (fixtures)
    UNBOUND,
    Api,
    api_factory,
    bundles,
    network,
    shipped_dir,
    start_trip,
    store,
)
from tests.networks import two_edge_network


def test_a_trip_counts_the_edges_ahead_of_its_vehicle_until_it_ends() -> None:
    now = [0.0]
    usage = TripUsage(6, clock=lambda: now[0])
    usage.planned("a", 1, [0, 1, 2, 1], eta_s=100.0)  # a loop: edge 1 counts once
    usage.planned("b", 1, [3, 2], eta_s=50.0)
    assert usage.counts().tolist() == [0, 1, 2, 0, 0, 0]  # the current (first) edge is not ahead
    usage.advanced("a", 1, 2)
    assert usage.counts().tolist() == [0, 1, 1, 0, 0, 0]
    usage.advanced("a", 1, 1)  # a sample from behind changes nothing
    usage.advanced("a", 0, 3)  # nor one of an older plan
    assert usage.counts().tolist() == [0, 1, 1, 0, 0, 0]
    usage.planned("c", 4, [5, 5, 0], eta_s=10.0)
    usage.advanced("c", 6, 1)  # a newer plan, made by another worker: this one's count ends
    assert usage.counts().tolist() == [0, 1, 1, 0, 0, 0] and len(usage) == 2
    usage.planned("a", 2, [2, 4], eta_s=10.0)  # a re-plan replaces the former plan
    assert usage.counts().tolist() == [0, 0, 1, 0, 1, 0]
    usage.ended("b")
    usage.ended("nobody")
    assert usage.counts().tolist() == [0, 0, 0, 0, 1, 0] and len(usage) == 1
    # A vehicle that stopped reporting counts until well after its planned arrival, then not.
    now[0] = 10.0 + EXPIRY_MIN_S - 1
    assert usage.counts()[4] == 1
    now[0] = 10.0 + EXPIRY_MIN_S + 1
    assert usage.counts().sum() == 0 and len(usage) == 0


def test_the_planning_snapshot_is_the_live_one_with_these_counts_but_the_vehicles_own() -> None:
    net = two_edge_network()
    live = Snapshot.free_flow(net, seq=4).freeze()
    usage = TripUsage(net.num_edges)
    usage.planned("a", 1, [0, 1], eta_s=30.0)
    usage.planned("b", 1, [0, 1], eta_s=30.0)
    planned = usage.planning_snapshot(live)
    assert planned.frozen and planned.seq == 4 and planned.future_usage.tolist() == [0, 2]
    assert np.array_equal(planned.travel_time, live.travel_time) and live.future_usage.tolist() == [0, 0]
    assert usage.planning_snapshot(live) is planned  # nothing changed: the same snapshot, its caches kept
    assert usage.planning_snapshot(live, without="a").future_usage.tolist() == [0, 1]
    usage.ended("b")
    assert usage.planning_snapshot(live).future_usage.tolist() == [0, 1]


@pytest.mark.parametrize("store", ["memory"], indirect=True)
def test_with_trips_usage_a_route_is_charged_for_the_nodes_own_trips_only(api_factory: Any) -> None:
    api: Api = api_factory(load_charge_usage="trips")
    runtime = api.resources.vehicles
    first = start_trip(api, "car-1")
    edges = first["route"]["edges"]
    index = [api.network.edge_index[e] for e in edges]
    expected = np.zeros(api.network.num_edges, dtype=np.int64)
    expected[np.unique(index[1:])] = 1
    assert np.array_equal(runtime.usage.counts(), expected)
    assert np.array_equal(runtime.planning_snapshot(api.resources.live.snapshot()).future_usage, expected)
    # Its own route is not charged against it; another vehicle's plan sees it.
    assert runtime.planning_snapshot(api.resources.live.snapshot(), vehicle_id="car-1").future_usage.sum() == 0
    assert api.client.post("/v1/vehicles/car-1/telemetry", json={"edge": edges[-1], "speed": 0.0}, headers=UNBOUND).json()["arrived"]
    assert runtime.usage.counts().sum() == 0  # arrived: nothing ahead
    # The default counts the snapshot's future_usage, as the bridge publishes it, and keeps no trips.
    default: Api = api_factory()
    start_trip(default, "car-2")
    live = default.resources.live.snapshot()
    assert default.resources.vehicles.planning_snapshot(live) is live and len(default.resources.vehicles.usage) == 0
