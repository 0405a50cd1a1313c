"""The route planner: model selection by hand-computed similarities, plans on the default scenario
(connected routes, chosen = argmax Q, lon/lat geometry, incremental = full scoring), re-plans from
an edge, the base-pass cache under threads, errors, and the smoke test."""

from __future__ import annotations

import dataclasses
import math
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from models.bundle import BundleManifest, LoadedBundle, TrainingSummary, load_bundle_bytes, save_bundle, utc_now
from models.errors import BundleError, NoActiveModelError, RouteQueryError, SnapshotMismatchError, UnreachableError
from models.features import candidate_features, candidate_masks, feature_spec
from models.network import JUNCTION_SIMPLE, ROAD_STRAIGHT, RoadNetwork
from models.paths import edge_costs
from models.preferences import DPM_V1, DPM_V2, PreferenceVector
from models.qnet import QNetConfig, RouteQNetwork
from models.rewards import RewardWeights, candidate_rewards
from models.snapshot import SIGNAL_RED, Snapshot
from service.planner import ActiveModel, ModelSet, Planner, RoutePlan
from simulator_bridge.scenario import Scenario

# Small but complete (three message-passing layers, like training's default) so tests stay fast.
ARCH = QNetConfig(hidden_size=16, head_hidden=16)
GENERIC_WEIGHTS = {"satisfaction": 0.0, "time": 0.7, "flow": 0.3}
PREFERENCE_WEIGHTS = {"satisfaction": 0.6, "time": 0.3, "flow": 0.1}
LUXEMBOURG = (6.09, 49.60)


def make_bundle(
    tmp_path: Path,
    fingerprint: str,
    bundle_id: str,
    *,
    preference: PreferenceVector | None = None,
    seed: int = 0,
    architecture: QNetConfig = ARCH,
) -> LoadedBundle:
    """A bundle of an untrained network with fixed seed, written and loaded with every check."""
    torch.manual_seed(seed)
    state = RouteQNetwork(architecture).state_dict()
    manifest = BundleManifest(
        format_version=1,
        id=bundle_id,
        version=1,
        kind="generic" if preference is None else "preference",
        attribute_vector=None if preference is None else {k: v for k, v in preference.to_dict().items() if k != "priorities"},
        priorities=() if preference is None else preference.priorities,
        reward_weights=GENERIC_WEIGHTS if preference is None else PREFERENCE_WEIGHTS,
        k=4,
        architecture=architecture.to_dict(),
        feature_spec=feature_spec(),
        network_fingerprint=fingerprint,
        training=TrainingSummary(episodes=0, best_eval_reward=0.0, seed=seed, date=utc_now(), scenario="test"),
    )
    path = save_bundle(tmp_path / f"{bundle_id}.bundle", manifest, state)
    return load_bundle_bytes(path.read_bytes(), expected_fingerprint=fingerprint, expected_feature_spec=feature_spec())


@pytest.fixture(scope="module")
def network(default_scenario_dir: Path) -> RoadNetwork:
    return Scenario.load(default_scenario_dir).network


@pytest.fixture(scope="module")
def bundles(network: RoadNetwork, tmp_path_factory: pytest.TempPathFactory) -> dict[str, LoadedBundle]:
    tmp = tmp_path_factory.mktemp("bundles")
    return {
        "generic": make_bundle(tmp, network.fingerprint, "generic", seed=1),
        "dpm-v1": make_bundle(tmp, network.fingerprint, "dpm-v1", preference=DPM_V1, seed=2),
        "dpm-v2": make_bundle(tmp, network.fingerprint, "dpm-v2", preference=DPM_V2, seed=3),
    }


@pytest.fixture(scope="module")
def models(bundles: dict[str, LoadedBundle]) -> ModelSet:
    return ModelSet.from_bundles(list(bundles.values()))


@pytest.fixture(scope="module")
def planner(network: RoadNetwork) -> Planner:
    return Planner(network, k=4)


def busy_snapshot(network: RoadNetwork, seed: int, seq: int = 1) -> Snapshot:
    """Seeded traffic: occupancy, counts and slow-downs on every edge, and some red lights."""
    rng = np.random.default_rng(seed)
    e = network.num_edges
    snapshot = Snapshot.free_flow(network, seq=seq, sim_time=100.0 * seq)
    factor = rng.uniform(1.0, 3.0, e)
    snapshot.travel_time = (network.free_flow_time * factor).astype(np.float32)
    snapshot.mean_speed = (network.length / snapshot.travel_time).astype(np.float32)
    snapshot.occupancy = rng.uniform(0.0, 0.6, e).astype(np.float32)
    snapshot.vehicle_count = rng.integers(0, 20, e).astype(np.int32)
    snapshot.future_usage = rng.integers(0, 30, e).astype(np.int32)
    red = network.signalised & (rng.random(e) < 0.5)
    snapshot.signal_state = np.where(red, SIGNAL_RED, snapshot.signal_state).astype(np.int8)
    snapshot.time_to_green = np.where(red, rng.uniform(0.0, 60.0, e), 0.0).astype(np.float32)
    return snapshot


def routable_pairs(network: RoadNetwork, count: int, seed: int) -> list[tuple[int, int]]:
    rng = np.random.default_rng(seed)
    return [tuple(int(v) for v in rng.choice(network.num_junctions, 2, replace=False)) for _ in range(count)]


def check_route(network: RoadNetwork, plan: RoutePlan, source: int | None, destination: int) -> None:
    edges = [network.edge_index[e] for e in plan.edges]
    junctions = [network.junction_index[j] for j in plan.junctions]
    assert len(junctions) == len(edges) + 1
    for position, edge in enumerate(edges):
        assert network.edge_from[edge] == junctions[position] and network.edge_to[edge] == junctions[position + 1]
    for a, b in zip(edges, edges[1:]):
        assert network.allows_turn(a, b), f"turn {network.edge_ids[a]} -> {network.edge_ids[b]} is not allowed"
    if source is not None:
        assert junctions[0] == source
    assert junctions[-1] == destination


def full_q_values(planner: Planner, model: ActiveModel, plan: RoutePlan, snapshot: Snapshot, destination: int) -> list[float]:
    """Q-values of the plan's candidates by the full batched pass."""
    network = planner.network
    candidate_edges = [np.array([network.edge_index[e] for e in c["edges"]]) for c in plan.candidates]
    source = network.junction_index[plan.junctions[0]]
    graph = planner.features.build(snapshot, source, destination)
    masks, _ = candidate_masks(candidate_edges, network.num_edges, len(candidate_edges))
    paths = [planner.generator.path_from_edges(edges, snapshot) for edges in candidate_edges]
    ideal_time = planner.generator.ideal_time(source, destination)
    rewards = candidate_rewards(model.reward_weights, network, snapshot, paths, ideal_time=ideal_time, preference=model.preference)
    candidate_x = candidate_features(paths, ideal_time, len(paths), rewards)
    with torch.inference_mode():
        return model.qnet(graph, masks, candidate_x=candidate_x).tolist()


# ---- model selection ------------------------------------------------------------------------


def test_select_picks_the_most_similar_preference_model_with_hand_computed_similarity(models: ModelSet) -> None:
    # DPM_V1 is its own attribute vector: similarity 1.
    model, similarity = models.select(DPM_V1, 0.75)
    assert model.ref == "dpm-v1@1" and similarity == pytest.approx(1.0)
    model, similarity = models.select(DPM_V2, 0.75)
    assert model.ref == "dpm-v2@1" and similarity == pytest.approx(1.0)
    # Prioritised road type and lanes weigh 2, the others 1 (sum 6). This driver differs from
    # dpm-v1 in complexity (1) only -> 5/6; from dpm-v2 in lanes (2) and complexity (1) -> 3/6.
    driver = PreferenceVector("straight", "two", "complex", "low", priorities=("road_type", "lanes"))
    model, similarity = models.select(driver, 0.75)
    assert model.ref == "dpm-v1@1" and similarity == pytest.approx(5 / 6)


def test_select_falls_back_to_generic_below_the_threshold(models: ModelSet) -> None:
    # Curved road type is a prioritised mismatch with both models: dpm-v1 scores (2+1+1)/6 = 4/6.
    driver = PreferenceVector("curved", "two", "simple", "low", priorities=("road_type", "lanes"))
    model, similarity = models.select(driver, 0.75)
    assert model.ref == "generic@1" and similarity is None
    model, similarity = models.select(driver, 0.6)
    assert model.ref == "dpm-v1@1" and similarity == pytest.approx(4 / 6)


def test_select_threshold_is_inclusive_for_unweighted_drivers(models: ModelSet) -> None:
    # No priorities: every attribute weighs 1. One mismatch of four with dpm-v1 gives exactly 3/4.
    driver = PreferenceVector("straight", "two", "complex", "low")
    model, similarity = models.select(driver, 0.75)
    assert model.ref == "dpm-v1@1" and similarity == pytest.approx(0.75)
    model, _ = models.select(driver, 0.76)
    assert model.ref == "generic@1"


def test_select_ties_go_to_the_first_model(bundles: dict[str, LoadedBundle]) -> None:
    # Both models differ from this driver in lanes alone (weight 1 of 4): 3/4 each.
    models = ModelSet.from_bundles([bundles["dpm-v2"], bundles["dpm-v1"], bundles["generic"]])
    driver = PreferenceVector("straight", "three", "simple", "low")
    model, similarity = models.select(driver, 0.5)
    assert model.ref == "dpm-v2@1" and similarity == pytest.approx(0.75)


def test_unknown_driver_gets_the_generic_model(models: ModelSet) -> None:
    model, similarity = models.select(None, 0.75)
    assert model.ref == "generic@1" and model.kind == "generic" and similarity is None


def test_no_active_model_raises(bundles: dict[str, LoadedBundle]) -> None:
    with pytest.raises(NoActiveModelError, match="no model bundle is active"):
        ModelSet().select(DPM_V1, 0.75)
    only_preferences = ModelSet.from_bundles([bundles["dpm-v1"]])
    assert only_preferences.select(DPM_V1, 0.75)[0].ref == "dpm-v1@1"
    with pytest.raises(NoActiveModelError, match="no generic bundle is active"):
        only_preferences.select(None, 0.75)
    with pytest.raises(NoActiveModelError, match="no generic bundle is active"):
        only_preferences.select(DPM_V2, 0.99)


def test_model_set_rejects_two_generics_and_two_versions_of_one_id(bundles: dict[str, LoadedBundle]) -> None:
    with pytest.raises(BundleError, match="more than one generic bundle"):
        ModelSet.from_bundles([bundles["generic"], bundles["generic"]])
    with pytest.raises(BundleError, match="more than one active version"):
        ModelSet.from_bundles([bundles["dpm-v1"], bundles["dpm-v1"]])


def test_replaced_and_without_build_new_sets(bundles: dict[str, LoadedBundle], tmp_path: Path, network: RoadNetwork) -> None:
    models = ModelSet.from_bundles([bundles["generic"], bundles["dpm-v1"], bundles["dpm-v2"]])
    newer = make_bundle(tmp_path, network.fingerprint, "dpm-v1", preference=DPM_V1, seed=9)
    newer = LoadedBundle(manifest=newer.manifest.model_copy(update={"version": 2}), state_dict=newer.state_dict, sha256=newer.sha256)
    swapped = models.replaced(ActiveModel.from_bundle(newer))
    assert [m.ref for m in swapped.models] == ["generic@1", "dpm-v1@2", "dpm-v2@1"]
    assert [m.ref for m in models.models] == ["generic@1", "dpm-v1@1", "dpm-v2@1"]  # unchanged
    assert swapped.select(DPM_V1, 0.75)[0].ref == "dpm-v1@2"
    assert [m.ref for m in swapped.without("dpm-v2").models] == ["generic@1", "dpm-v1@2"]
    assert swapped.without("generic").generic is None
    assert [m.ref for m in ModelSet().replaced(swapped.models[1]).models] == ["dpm-v1@2"]


def test_active_model_is_in_eval_mode_with_the_bundles_weights(bundles: dict[str, LoadedBundle]) -> None:
    model = ActiveModel.from_bundle(bundles["dpm-v1"])
    assert not model.qnet.training
    assert model.preference == PreferenceVector("straight", "two", "simple", "low", priorities=("road_type", "lanes"))
    assert model.reward_weights == RewardWeights.PREFERENCE
    for name, tensor in bundles["dpm-v1"].state_dict.items():
        assert torch.equal(model.qnet.state_dict()[name], tensor)


# ---- plans on the default scenario ----------------------------------------------------------


def test_plan_is_a_connected_route_chosen_by_argmax_q(planner: Planner, models: ModelSet, network: RoadNetwork) -> None:
    snapshot = busy_snapshot(network, seed=1)
    for source, destination in routable_pairs(network, 6, seed=4):
        plan = planner.plan(source, destination, snapshot, models, stale=True)
        check_route(network, plan, source, destination)
        q = [c["q_value"] for c in plan.candidates]
        assert all(math.isfinite(v) for v in q)
        chosen = [i for i, c in enumerate(plan.candidates) if c["chosen"]]
        assert chosen == [int(np.argmax(q))]
        assert plan.candidates[chosen[0]]["edges"] == plan.edges
        assert plan.eta_s == pytest.approx(plan.candidates[chosen[0]]["eta_s"])
        assert sum(plan.edge_times) == pytest.approx(plan.eta_s, rel=1e-9)
        route = np.array([network.edge_index[e] for e in plan.edges])
        # Ti of the route: free flow on its edges and through the junctions between them.
        crossed = float(network.junction_crossing_s[route[:-1]].sum())
        assert crossed > 0
        assert plan.route_ideal_time_s == pytest.approx(float(network.free_flow_time[route].sum()) + crossed)
        assert plan.length_m == pytest.approx(float(network.length[[network.edge_index[e] for e in plan.edges]].sum()))
        assert 1 <= len(plan.candidates) <= 4
        assert all(c["eta_s"] > 0 for c in plan.candidates)
        assert plan.model == {"id": "generic", "version": 1, "kind": "generic", "similarity": None}
        assert plan.snapshot["seq"] == 1 and plan.snapshot["sim_time"] == 100.0 and plan.snapshot["stale"] is True
        assert 0.0 <= plan.snapshot["age_s"] < 60.0


def test_plan_geometry_is_a_lonlat_polyline_in_luxembourg(planner: Planner, models: ModelSet, network: RoadNetwork) -> None:
    source, destination = routable_pairs(network, 1, seed=5)[0]
    plan = planner.plan(source, destination, Snapshot.free_flow(network), models)
    assert plan.geometry_crs == "lonlat"
    shape_points = sum(len(network.edge_shapes[network.edge_index[e]]) for e in plan.edges)
    assert 2 <= len(plan.geometry) <= shape_points
    lon = np.array([p[0] for p in plan.geometry])
    lat = np.array([p[1] for p in plan.geometry])
    assert np.all(np.abs(lon - LUXEMBOURG[0]) < 0.05) and np.all(np.abs(lat - LUXEMBOURG[1]) < 0.05)
    # The polyline starts at the first edge's first shape point and ends at the last edge's last one.
    first = network.edge_shapes[network.edge_index[plan.edges[0]]][0]
    last = network.edge_shapes[network.edge_index[plan.edges[-1]]][-1]
    expected_lon, expected_lat = network.xy_to_lonlat(np.array([first[0], last[0]]), np.array([first[1], last[1]]))
    assert plan.geometry[0] == pytest.approx((expected_lon[0], expected_lat[0]), abs=1e-6)
    assert plan.geometry[-1] == pytest.approx((expected_lon[1], expected_lat[1]), abs=1e-6)
    # Consecutive duplicates are dropped.
    assert all(a != b for a, b in zip(plan.geometry, plan.geometry[1:]))


def test_incremental_scoring_equals_the_full_pass(planner: Planner, models: ModelSet, network: RoadNetwork) -> None:
    for seed, model_driver in ((2, None), (3, DPM_V1), (4, DPM_V2)):
        snapshot = busy_snapshot(network, seed=seed, seq=seed)
        model, _ = models.select(model_driver, 0.75)
        for source, destination in routable_pairs(network, 4, seed=seed):
            plan = planner.plan(source, destination, snapshot, models, driver=model_driver)
            assert plan.model["id"] == model.manifest.id
            q_incremental = [c["q_value"] for c in plan.candidates]
            q_full = full_q_values(planner, model, plan, snapshot, destination)
            np.testing.assert_allclose(q_incremental, q_full, atol=1e-5, rtol=0)
            assert int(np.argmax(q_full)) == [c["chosen"] for c in plan.candidates].index(True)


def test_full_scoring_planner_gives_the_same_plans(planner: Planner, models: ModelSet, network: RoadNetwork) -> None:
    full = Planner(network, incremental=False)
    snapshot = busy_snapshot(network, seed=11, seq=11)
    for source, destination in routable_pairs(network, 4, seed=11):
        a = planner.plan(source, destination, snapshot, models, driver=DPM_V1)
        b = full.plan(source, destination, snapshot, models, driver=DPM_V1)
        assert a.edges == b.edges
        np.testing.assert_allclose([c["q_value"] for c in a.candidates], [c["q_value"] for c in b.candidates], atol=1e-5, rtol=0)
    assert full.cached_base_refs() == {}


def test_reward_components_follow_the_models_weights(planner: Planner, models: ModelSet, network: RoadNetwork) -> None:
    snapshot = busy_snapshot(network, seed=6)
    source, destination = routable_pairs(network, 1, seed=6)[0]
    generic = planner.plan(source, destination, snapshot, models)
    r = generic.reward
    assert r["satisfaction"] is None
    assert r["total"] == pytest.approx(0.7 * r["time"] + 0.3 * r["flow"])
    # Ti is the request's best free-flow time, the same for every candidate.
    best = planner.generator.ideal_time(source, destination)
    assert generic.request_ideal_time_s == pytest.approx(best) and generic.route_ideal_time_s >= best - 1e-9
    # The time term compares Ta, the searches' cost of the route (not the walked eta_s), with Ti.
    route = [network.edge_index[e] for e in generic.edges]
    ta = planner.generator.path_from_edges(route, snapshot).actual_time
    assert r["time"] == pytest.approx(1.0 - math.erf(abs(best - ta) / best))
    assert r["flow"] == pytest.approx(1.0 - float(np.clip(snapshot.occupancy, 0, 1).mean()))
    personal = planner.plan(source, destination, snapshot, models, driver=DPM_V1)
    r = personal.reward
    assert personal.model["id"] == "dpm-v1" and personal.model["similarity"] == pytest.approx(1.0)
    assert 0.0 <= r["satisfaction"] <= 1.0
    assert r["total"] == pytest.approx(0.6 * r["satisfaction"] + 0.3 * r["time"] + 0.1 * r["flow"])


def test_plan_to_dict_is_plain_json(planner: Planner, models: ModelSet, network: RoadNetwork) -> None:
    import json

    plan = planner.plan(0, network.num_junctions - 1, Snapshot.free_flow(network), models)
    data = json.loads(json.dumps(plan.to_dict()))
    assert data["edges"] == plan.edges and data["geometry"][0] == list(plan.geometry[0])
    assert set(data) == {
        "edges", "junctions", "geometry", "geometry_crs", "length_m", "route_ideal_time_s", "request_ideal_time_s", "eta_s", "edge_times",
        "reward", "model", "candidates", "snapshot",
    }  # fmt: skip


# ---- re-plans from an edge ------------------------------------------------------------------


def test_plan_from_edge_begins_with_that_edge_and_turns_legally(planner: Planner, models: ModelSet, network: RoadNetwork) -> None:
    snapshot = busy_snapshot(network, seed=7)
    rng = np.random.default_rng(7)
    generator = planner.generator
    cost = edge_costs(network, snapshot)
    for start_edge in rng.choice(network.num_edges, 8, replace=False).tolist():
        end = int(network.edge_to[start_edge])
        destination = int(rng.choice([j for j in range(network.num_junctions) if j != end]))
        plan = planner.plan_from_edge(start_edge, destination, snapshot, models)
        assert plan.edges[0] == network.edge_ids[start_edge]
        check_route(network, plan, int(network.edge_from[start_edge]), destination)
        for candidate in plan.candidates:
            assert candidate["edges"][0] == network.edge_ids[start_edge]
            assert network.allows_turn(start_edge, network.edge_index[candidate["edges"][1]])
            assert candidate["edges"].count(network.edge_ids[start_edge]) == 1
        # The fastest continuation is at least as slow as the unconstrained fastest from the end
        # junction, and equal to it when that one starts with an allowed turn.
        free = generator.candidates(end, destination, snapshot, 1)[0]
        fastest = min(r.actual_time for r in planner.candidates_from_edge(start_edge, destination, snapshot, 4))
        lower = float(cost[start_edge]) + free.actual_time
        if network.allows_turn(start_edge, int(free.edges[0])) and start_edge not in free.edges:
            assert fastest == pytest.approx(lower, rel=1e-9)
        else:
            assert fastest >= lower - 1e-6


def test_plan_from_edge_to_its_own_end_is_that_edge(planner: Planner, models: ModelSet, network: RoadNetwork) -> None:
    start_edge = 5
    plan = planner.plan_from_edge(start_edge, int(network.edge_to[start_edge]), Snapshot.free_flow(network), models)
    assert plan.edges == [network.edge_ids[start_edge]]
    assert len(plan.candidates) == 1 and plan.candidates[0]["chosen"]


def test_start_edge_needs_a_source_at_one_of_its_ends(planner: Planner, models: ModelSet, network: RoadNetwork) -> None:
    start_edge = 5
    snapshot = Snapshot.free_flow(network)
    destination = next(j for j in range(network.num_junctions) if j not in (network.edge_from[start_edge], network.edge_to[start_edge]))
    ok = planner.plan(int(network.edge_to[start_edge]), destination, snapshot, models, start_edge=start_edge)
    assert ok.edges[0] == network.edge_ids[start_edge]
    with pytest.raises(RouteQueryError, match="neither end of the start edge"):
        planner.plan(destination, int(network.edge_to[start_edge]), snapshot, models, start_edge=start_edge)
    with pytest.raises(RouteQueryError, match="out of range"):
        planner.plan_from_edge(network.num_edges, destination, snapshot, models)


# ---- a hand-made network: forbidden turns, no geo-reference, unreachable pairs -------------------


def square_network(forbidden: tuple[tuple[str, str], ...] = (), u_turns: tuple[tuple[str, str], ...] = ()) -> RoadNetwork:
    """Four junctions on a 100 m square, two-way roads round it, no geo-reference. The default
    turns (no U-turns) less ``forbidden``, plus ``u_turns``.

        D(0,100) ---- C(100,100)
          |              |
        A(0,0)  ----  B(100,0)
    """
    names = ("A", "B", "C", "D")
    xy = np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 100.0], [0.0, 100.0]])
    pairs = [(0, 1), (1, 2), (2, 3), (3, 0)]
    edges = [(f"{names[a]}{names[b]}", a, b) for a, b in pairs] + [(f"{names[b]}{names[a]}", b, a) for a, b in pairs]
    edges.sort()
    e = len(edges)
    network = RoadNetwork(
        junction_ids=names,
        junction_xy=xy,
        roundabout_junction=np.zeros(4, dtype=bool),
        edge_ids=tuple(row[0] for row in edges),
        edge_from=np.array([row[1] for row in edges], dtype=np.int32),
        edge_to=np.array([row[2] for row in edges], dtype=np.int32),
        lanes=np.ones(e, dtype=np.int16),
        length=np.full(e, 100.0),
        speed_limit=np.full(e, 10.0),
        road_type=np.full(e, ROAD_STRAIGHT, dtype=np.int8),
        complexity=np.full(e, JUNCTION_SIMPLE, dtype=np.int8),
        signalised=np.zeros(e, dtype=bool),
        tls_id=("",) * e,
        tls_link_index=np.full(e, -1, dtype=np.int32),
        edge_shapes=tuple(xy[[row[1], row[2]]] for row in edges),
    )
    if not forbidden and not u_turns:
        return network
    index = network.edge_index
    banned = {(index[a], index[b]) for a, b in forbidden}
    turns = [(int(a), int(b)) for a, b in zip(network.conn_from, network.conn_to) if (int(a), int(b)) not in banned]
    turns += [(index[a], index[b]) for a, b in u_turns]
    return network.with_connections(turns)


@pytest.fixture(scope="module")
def square_models(tmp_path_factory: pytest.TempPathFactory) -> ModelSet:
    tmp = tmp_path_factory.mktemp("square")
    return ModelSet.from_bundles([make_bundle(tmp, "00" * 32, "generic", seed=5)])


def test_plan_on_a_network_without_georeference_gives_xy(square_models: ModelSet) -> None:
    network = square_network()
    plan = Planner(network).plan(0, 2, Snapshot.free_flow(network), square_models)
    assert plan.geometry_crs == "xy"
    assert plan.geometry[0] == (0.0, 0.0) and plan.geometry[-1] == (100.0, 100.0)
    assert len(plan.geometry) == 3  # A, the corner, C: the shared corner point appears once


def test_plan_from_edge_takes_the_detour_round_a_forbidden_turn(square_models: ModelSet) -> None:
    # From AB the way to C is BC; forbidding AB -> BC leaves the U-turn BA and then A-D-C.
    network = square_network(forbidden=(("AB", "BC"),), u_turns=(("AB", "BA"),))
    snapshot = Snapshot.free_flow(network)
    plan = Planner(network).plan_from_edge(network.edge_index["AB"], 2, snapshot, square_models)
    assert plan.edges == ["AB", "BA", "AD", "DC"]
    assert plan.eta_s == pytest.approx(40.0)
    assert [c["edges"] for c in plan.candidates] == [["AB", "BA", "AD", "DC"]]


def test_unreachable_and_bad_queries_raise_the_models_errors(square_models: ModelSet, network: RoadNetwork) -> None:
    # Every turn into an edge arriving at C is forbidden: only B and D, its neighbours, reach it.
    into_c = [("AB", "BC"), ("AD", "DC")]
    square = square_network(forbidden=tuple(into_c))
    snapshot = Snapshot.free_flow(square)
    planner = Planner(square)
    with pytest.raises(UnreachableError, match="no drivable path from junction 'A' to junction 'C'"):
        planner.plan(0, 2, snapshot, square_models)
    with pytest.raises(UnreachableError, match="from edge 'AB' to junction 'C'"):
        planner.plan_from_edge(square.edge_index["AB"], 2, snapshot, square_models)
    with pytest.raises(RouteQueryError, match="same junction"):
        planner.plan(1, 1, snapshot, square_models)
    with pytest.raises(RouteQueryError, match="out of range"):
        planner.plan(0, 9, snapshot, square_models)
    with pytest.raises(RouteQueryError, match="k must be"):
        planner.plan(0, 1, snapshot, square_models, k=0)
    with pytest.raises(NoActiveModelError):
        planner.plan(0, 1, snapshot, ModelSet())
    with pytest.raises(SnapshotMismatchError):
        planner.plan(0, 1, Snapshot.free_flow(network), square_models)


# ---- the base-pass cache ----------------------------------------------------------------------


def test_base_pass_is_computed_once_per_model_and_snapshot(
    network: RoadNetwork, bundles: dict[str, LoadedBundle], monkeypatch: pytest.MonkeyPatch
) -> None:
    models = ModelSet.from_bundles(list(bundles.values()))
    planner = Planner(network)
    calls: list[str] = []
    for model in models.models:
        original = model.qnet.base_pass

        def counting(graph: Any, _original: Any = original, _ref: str = model.ref) -> Any:
            calls.append(_ref)
            return _original(graph)

        monkeypatch.setattr(model.qnet, "base_pass", counting)
    first, second = busy_snapshot(network, 8, seq=1), busy_snapshot(network, 9, seq=2)
    pairs = routable_pairs(network, 3, seed=8)
    for source, destination in pairs:
        planner.plan(source, destination, first, models)
    assert calls == ["generic@1"]
    for source, destination in pairs:
        planner.plan(source, destination, first, models, driver=DPM_V1)
    assert calls == ["generic@1", "dpm-v1@1"]
    planner.plan(*pairs[0], second, models)
    assert calls[-1] == "generic@1" and len(calls) == 3
    # One entry per model, for the newest snapshot only.
    assert planner.cached_base_refs() == {"dpm-v1@1": 1, "generic@1": 2}
    # An older snapshot is served but does not push the newer one out.
    planner.plan(*pairs[1], first, models)
    assert planner.cached_base_refs()["generic@1"] == 2


def test_concurrent_plans_match_sequential_ones(planner: Planner, models: ModelSet, network: RoadNetwork) -> None:
    snapshots = [busy_snapshot(network, seed, seq=10 + seed) for seed in range(3)]
    requests = [(s, d, snapshots[i % 3], (None, DPM_V1, DPM_V2)[i % 3]) for i, (s, d) in enumerate(routable_pairs(network, 12, seed=9))]
    expected = [planner.plan(s, d, snap, models, driver=drv) for s, d, snap, drv in requests]
    results: list[list[RoutePlan | BaseException]] = [[] for _ in range(4)]

    def worker(slot: int) -> None:
        for s, d, snap, drv in requests[slot:] + requests[:slot]:
            try:
                results[slot].append(planner.plan(s, d, snap, models, driver=drv))
            except BaseException as exc:  # surfaced below, with the thread's slot
                results[slot].append(exc)

    threads = [threading.Thread(target=worker, args=(slot,)) for slot in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=60)
    for slot, got in enumerate(results):
        assert len(got) == len(requests), f"thread {slot} did not finish"
        order = requests[slot:] + requests[:slot]
        reference = expected[slot:] + expected[:slot]
        for plan, want, request in zip(got, reference, order):
            assert isinstance(plan, RoutePlan), f"thread {slot} failed on {request[:2]}: {plan!r}"
            assert plan.edges == want.edges
            np.testing.assert_allclose([c["q_value"] for c in plan.candidates], [c["q_value"] for c in want.candidates], atol=1e-6)


# ---- smoke test ---------------------------------------------------------------------------------


def test_smoke_test_passes_a_fitting_model(planner: Planner, models: ModelSet, network: RoadNetwork) -> None:
    for model in models.models:
        planner.smoke_test(model, busy_snapshot(network, seed=10))


def test_smoke_test_rejects_a_model_that_does_not_fit_the_feature_widths(
    planner: Planner, network: RoadNetwork, tmp_path: Path
) -> None:
    narrow = QNetConfig(node_features=5, edge_features=12, hidden_size=16, head_hidden=16)
    model = ActiveModel.from_bundle(make_bundle(tmp_path, network.fingerprint, "narrow", architecture=narrow))
    with pytest.raises(BundleError, match=r"narrow@1 failed the smoke inference.*node_x has shape.*takes 5 node"):
        planner.smoke_test(model, Snapshot.free_flow(network))


def test_smoke_test_rejects_a_model_with_non_finite_outputs(planner: Planner, network: RoadNetwork, bundles: dict[str, LoadedBundle]) -> None:
    model = ActiveModel.from_bundle(bundles["generic"])
    with torch.no_grad():
        model.qnet.head[-1].bias.fill_(float("nan"))
    with pytest.raises(BundleError, match="not finite"):
        planner.smoke_test(model, Snapshot.free_flow(network))


def test_generic_bundle_that_weighs_satisfaction_without_a_vector_is_refused(network: RoadNetwork, tmp_path: Path) -> None:
    loaded = make_bundle(tmp_path, network.fingerprint, "generic")
    manifest = loaded.manifest.model_copy(update={"reward_weights": loaded.manifest.reward_weights.model_copy(update={"satisfaction": 0.2, "time": 0.5})})
    with pytest.raises(BundleError, match="weighs driver satisfaction"):
        ActiveModel.from_bundle(LoadedBundle(manifest=manifest, state_dict=loaded.state_dict, sha256=loaded.sha256))


def test_baseline_route_choices_pick_by_eta_length_and_immediate_reward(network: RoadNetwork, models: ModelSet) -> None:
    generic = models.select(None)[0]
    snapshot = busy_snapshot(network, seed=11)
    planners = {choice: Planner(network, k=4, choice=choice) for choice in ("model", "greedy", "fastest", "shortest")}
    shortest_differed = 0
    for source, destination in routable_pairs(network, 12, seed=5):
        plans = {choice: p.plan(source, destination, snapshot, models) for choice, p in planners.items()}
        for choice, plan in plans.items():
            check_route(network, plan, source, destination)
            chosen = [c for c in plan.candidates if c["chosen"]]
            assert len(chosen) == 1 and chosen[0]["edges"] == plan.edges
        model_plan = plans["model"]
        assert model_plan.candidates[int(np.argmax([c["q_value"] for c in model_plan.candidates]))]["chosen"]
        # Candidates come sorted by Ta, the searches' cost: the fastest is the first.
        assert plans["fastest"].candidates[0]["chosen"]
        assert plans["shortest"].length_m == min(c["length_m"] for c in plans["shortest"].candidates)
        shortest = Planner(network).generator.shortest_distance(source, destination, snapshot)
        assert plans["shortest"].length_m == pytest.approx(shortest.length_m)
        greedy = plans["greedy"]
        paths = planners["greedy"].generator.candidates(source, destination, snapshot, 4)
        totals = candidate_rewards(generic.reward_weights, network, snapshot, paths, ideal_time=greedy.request_ideal_time_s)
        assert greedy.edges == paths[int(np.argmax(totals))].edge_ids(network)
        shortest_differed += plans["shortest"].edges != plans["fastest"].edges
    # The choices are not all the same route: on a busy snapshot the shortest is often not the fastest.
    assert shortest_differed > 0
    with pytest.raises(ValueError, match="route choice must be one of"):
        Planner(network, choice="random")  # type: ignore[arg-type]


def test_load_charge_steers_model_and_greedy_but_not_the_fastest_and_shortest_peers(network: RoadNetwork, models: ModelSet) -> None:
    snapshot = busy_snapshot(network, seed=11)
    charge_s = 5.0
    charged = {choice: Planner(network, k=4, choice=choice, load_charge_s=charge_s) for choice in ("model", "greedy", "fastest", "shortest")}
    assert [charged[c].generator.settings.load_charge_s for c in ("model", "greedy", "fastest", "shortest")] == [charge_s, charge_s, 0.0, 0.0]
    plain = Planner(network, k=4, choice="fastest")
    plain_greedy = Planner(network, k=4, choice="greedy")
    load = charge_s * snapshot.future_usage / np.maximum(network.lanes, 1)
    moved = 0
    for source, destination in routable_pairs(network, 12, seed=5):
        assert charged["fastest"].plan(source, destination, snapshot, models).edges == plain.plan(source, destination, snapshot, models).edges
        plan = charged["greedy"].plan(source, destination, snapshot, models)
        edges = [network.edge_index[e] for e in plan.edges]
        unloaded = plain.generator.path_from_edges(edges, snapshot)
        # Ta carries the charge on every edge of the route; the ETA does not.
        chosen = [c for c in plan.candidates if c["chosen"]][0]
        assert chosen["eta_s"] == pytest.approx(unloaded.eta_s)  # the ETA is the walk on the live state
        assert charged["greedy"].generator.path_from_edges(edges, snapshot).actual_time == pytest.approx(unloaded.actual_time + load[edges].sum())
        moved += plan.edges != plain_greedy.plan(source, destination, snapshot, models).edges
    assert moved > 0  # on a busy snapshot the charge changes some of greedy's routes


def test_two_snapshots_of_one_seq_get_their_own_base_pass(network: RoadNetwork, models: ModelSet, monkeypatch: pytest.MonkeyPatch) -> None:
    # A planning snapshot with the node's own trips as its future_usage (service.usage) shares the
    # live snapshot's seq and times; the model must still read its own edge features.
    planner = Planner(network, k=4)
    model = models.generic
    seen: list[torch.Tensor] = []
    original = model.qnet.base_pass

    def counting(graph: Any) -> Any:
        seen.append(graph.edge_attr)
        return original(graph)

    monkeypatch.setattr(model.qnet, "base_pass", counting)
    live = busy_snapshot(network, 12, seq=5).freeze()
    own = dataclasses.replace(live, future_usage=np.zeros(network.num_edges, np.int32)).freeze()
    source, destination = routable_pairs(network, 1, seed=12)[0]
    planner.plan(source, destination, live, models)
    plan = planner.plan(source, destination, own, models)
    planner.plan(source, destination, own, models)  # cached
    assert len(seen) == 2 and seen[1] is planner.features.edge_attr(own) and not torch.equal(seen[0], seen[1])
    expected = full_q_values(planner, model, plan, own, destination)
    assert [c["q_value"] for c in plan.candidates] == pytest.approx(expected, abs=1e-4)
