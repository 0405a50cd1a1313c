"""POST /v1/routes through the app, on both store implementations."""

from __future__ import annotations

import asyncio
from typing import Any

import numpy as np

from models.snapshot import Snapshot
from service.deps import get_profiles, get_trips
from service.stores.base import TripRecord
from tests.metrics_text import metric_sample
from test_api_common import (  # noqa: F401  (fixtures)
    ALICE,
    OPERATOR,
    PREFERENCE_A,
    UNBOUND,
    Api,
    Patched,
    api,
    api_factory,
    assert_problem,
    bundles,
    network,
    provides,
    route_body,
    shipped_dir,
    start_trip,
    store,
)


def test_route_between_junction_ids_carries_route_model_candidates_and_snapshot(api: Api) -> None:
    snapshot = api.feed(seq=41)
    response = api.client.post("/v1/routes", json=route_body(api, k=3), headers=UNBOUND)
    assert response.status_code == 200, response.text
    body = response.json()
    route = body["route"]
    junctions = api.junctions()
    assert route["junctions"][0] == junctions[0] and route["junctions"][-1] == junctions[-1]
    assert len(route["junctions"]) == len(route["edges"]) + 1
    # Consecutive edges join up on the network.
    net = api.network
    for a, b in zip(route["edges"], route["edges"][1:]):
        assert net.edge_to[net.edge_index[a]] == net.edge_from[net.edge_index[b]]
    assert route["geometry_crs"] == "lonlat" and len(route["geometry"]) >= 2
    lon0, lat0, lon1, lat1 = api.client.get("/v1/network").json()["bounds_lonlat"]
    assert all(lon0 - 1e-3 <= lon <= lon1 + 1e-3 and lat0 - 1e-3 <= lat <= lat1 + 1e-3 for lon, lat in route["geometry"])
    expected_length = float(sum(net.length[net.edge_index[e]] for e in route["edges"]))
    assert abs(route["length_m"] - expected_length) < 0.5
    assert route["eta_s"] >= route["route_ideal_time_s"] * (1 - 1e-6) > 0  # float32 travel times
    assert body["model"] == {"id": "generic", "version": 1, "kind": "generic", "similarity": None}
    candidates = body["candidates"]
    assert 1 <= len(candidates) <= 3 and sum(c["chosen"] for c in candidates) == 1
    chosen = next(c for c in candidates if c["chosen"])
    assert chosen["edges"] == route["edges"]
    assert chosen["q_value"] == max(c["q_value"] for c in candidates)
    assert all(np.isfinite(c["q_value"]) and c["eta_s"] > 0 for c in candidates)
    assert body["snapshot"]["seq"] == snapshot.seq and body["snapshot"]["stale"] is False
    assert set(body["reward"]) >= {"time", "flow", "total"}
    assert body["trip"] is None and body["degraded"] == []


def test_points_snap_to_the_nearest_junction_and_say_where(api: Api) -> None:
    net = api.network
    target = 5
    x, y = (float(v) for v in net.junction_xy[target])
    lon, lat = (float(v) for v in net.xy_to_lonlat(x + 3.0, y))
    body = {"source": {"lon": lon, "lat": lat}, "destination": {"x": float(net.junction_xy[20][0]) - 4.0, "y": float(net.junction_xy[20][1])}}
    response = api.client.post("/v1/routes", json=body, headers=ALICE)
    assert response.status_code == 200, response.text
    answer = response.json()
    assert answer["source"]["junction"] == net.junction_ids[target]
    assert abs(answer["source"]["distance_m"] - 3.0) < 0.5
    assert answer["source"]["requested"] == {"lon": lon, "lat": lat}
    assert answer["destination"]["junction"] == net.junction_ids[20]
    assert abs(answer["destination"]["distance_m"] - 4.0) < 0.01
    assert answer["route"]["junctions"][0] == net.junction_ids[target]


def test_vehicle_id_registers_the_trip(api: Api) -> None:
    first = api.client.post("/v1/routes", json=route_body(api, vehicle_id="car-1"), headers=UNBOUND).json()
    second = api.client.post("/v1/routes", json=route_body(api, vehicle_id="car-1"), headers=UNBOUND).json()
    assert first["trip"] == {"vehicle_id": "car-1", "plan_id": 1, "registered": True}
    assert second["trip"]["plan_id"] == 2
    trip = api.client.get("/v1/vehicles/car-1/trip", headers=UNBOUND).json()
    assert trip["edges"] == second["route"]["edges"] and trip["plan_id"] == 2 and trip["reason"] == "initial"
    assert len(trip["edge_times"]) == len(trip["edges"]) and trip["destination"] == api.junctions()[-1]
    assert_problem(api.client.get("/v1/vehicles/car-2/trip", headers=UNBOUND), 404)


def test_model_selection_by_driver_preference(api: Api, bundles: Any) -> None:
    upload = api.client.post("/v1/models?activate=true", content=bundles.preference_a, headers=OPERATOR)
    assert upload.status_code == 201, upload.text
    api.client.put("/v1/drivers/alice/preferences", json={**PREFERENCE_A, "priorities": ["road_type"]}, headers=ALICE)
    mismatch = {"road_type": "curved", "lanes": "three", "complexity": "complex", "traffic": "high"}
    api.client.put("/v1/drivers/bob/preferences", json=mismatch, headers=OPERATOR)
    matched = api.client.post("/v1/routes", json=route_body(api), headers=ALICE).json()  # alice's key routes for alice
    assert matched["model"]["id"] == "dpm-a" and abs(matched["model"]["similarity"] - 1.0) < 1e-9
    unmatched = api.client.post("/v1/routes", json=route_body(api, driver_id="bob"), headers=OPERATOR).json()
    assert unmatched["model"]["id"] == "generic" and unmatched["model"]["similarity"] is None
    unknown = api.client.post("/v1/routes", json=route_body(api, driver_id="nobody"), headers=OPERATOR).json()
    assert unknown["model"]["id"] == "generic"
    assert_problem(api.client.post("/v1/routes", json=route_body(api, driver_id="bob"), headers=ALICE), 403)
    metrics = api.client.get("/metrics").text
    assert metric_sample(metrics, "edgeroute_model_selections_total", model="dpm-a@1") == 1
    assert metric_sample(metrics, "edgeroute_model_selections_total", model="generic@1") == 2


def test_free_flow_without_live_state_is_stale_and_congestion_changes_the_eta(api_factory: Any) -> None:
    api = api_factory(feed=False)
    answer = api.client.post("/v1/routes", json=route_body(api), headers=UNBOUND).json()
    assert answer["snapshot"]["stale"] is True and answer["snapshot"]["seq"] == 0
    assert any("free-flow" in d for d in answer["degraded"])
    free = Snapshot.free_flow(api.network, seq=7)
    # A thousand vehicles on every edge at a quarter of its limit: the vehicle-weighted average
    # (models.travel_time) is (1000 · v/4 + 0.1 · v) / 1000.1 = 0.25007 · v.
    crowded = np.full(api.network.num_edges, 1000, dtype=free.vehicle_count.dtype)
    jammed = Snapshot(**{**{f: getattr(free, f) for f in ("seq", "sim_time", "wall_time", "fingerprint", "occupancy", "future_usage", "signal_state", "time_to_green")},
                         "vehicle_count": crowded, "mean_speed": free.mean_speed / 4, "travel_time": free.travel_time * 4})
    api.feed(jammed)
    slow = api.client.post("/v1/routes", json=route_body(api), headers=UNBOUND).json()
    assert slow["snapshot"]["seq"] == 7 and slow["snapshot"]["stale"] is False and slow["degraded"] == []
    # Every edge takes 1 / 0.25007 = 3.9989 times its free-flow time; the junctions' free-flow
    # crossing (the rest of route_ideal_time_s) is paid as it is, plus any signal wait.
    index = api.network.edge_index
    roads = float(api.network.free_flow_time[[index[e] for e in slow["route"]["edges"]]].sum())
    crossings = slow["route"]["route_ideal_time_s"] - roads
    assert crossings >= 0
    assert slow["route"]["eta_s"] >= (1000.1 / 250.1 * roads + crossings) * (1 - 1e-5)


def test_route_errors_are_problems(api: Api) -> None:
    junctions = api.junctions()
    assert_problem(api.client.post("/v1/routes", json={"source": "no-such-junction", "destination": junctions[1]}, headers=UNBOUND), 422)
    assert_problem(api.client.post("/v1/routes", json={"source": junctions[1], "destination": junctions[1]}, headers=UNBOUND), 422)
    for bad in ({"k": 0}, {"k": 9}, {"k": True}, {"k": "3"}, {"k": 3.0}, {"source": {"lon": 200.0, "lat": 0.0}}, {"source": {"x": 1.0}},
                {"extra": True}, {"vehicle_id": "bad id!"}):  # fmt: skip
        problem = assert_problem(api.client.post("/v1/routes", json={**route_body(api), **bad}, headers=UNBOUND), 422)
        assert problem["errors"]
    nan_body = b'{"source": {"x": NaN, "y": 1.0}, "destination": "' + junctions[0].encode() + b'"}'
    assert_problem(api.client.post("/v1/routes", content=nan_body, headers={**UNBOUND, "content-type": "application/json"}), 422)
    # A valid lon/lat that the net's UTM zone cannot place (pyproj gives inf): a clear 422, not a 500.
    for side in ("source", "destination"):
        problem = assert_problem(api.client.post("/v1/routes", json={**route_body(api), side: {"lon": 99.0, "lat": 0.0}}, headers=UNBOUND), 422)
        assert problem["type"] == "/problems/bad-route-query" and "too far from this network" in problem["detail"]
    # A point the projection can place, but 5,555 km away (lat − 50°) or a kilometre off: not on this network.
    lon, lat = api.network.xy_to_lonlat(*(float(v) for v in api.network.junction_xy[0]))
    x0, y0 = (float(v) for v in api.network.junction_xy[0])
    bounds = api.network.bounds()
    for far in ({"lon": float(lon), "lat": float(lat) - 50.0}, {"x": bounds[2] + 1000.0, "y": bounds[3] + 1000.0}):
        problem = assert_problem(api.client.post("/v1/routes", json={**route_body(api), "source": far}, headers=UNBOUND), 422)
        assert problem["type"] == "/problems/off-network" and "not on this node's network" in problem["detail"]
    near = api.client.post("/v1/routes", json={**route_body(api), "source": {"x": x0 + 30.0, "y": y0}}, headers=UNBOUND)
    assert near.status_code == 200 and near.json()["source"]["distance_m"] <= 30.0 + 1e-6


def test_no_active_model_is_503_and_not_ready(api_factory: Any, tmp_path: Any) -> None:
    api = api_factory(bundles_dir=tmp_path)
    problem = assert_problem(api.client.post("/v1/routes", json=route_body(api), headers=UNBOUND), 503)
    assert problem["type"] == "/problems/no-active-model"
    ready = assert_problem(api.client.get("/readyz"), 503)
    assert ready["ready"] is False and any("no generic model" in r for r in ready["reasons"])


def test_store_outage_still_answers_with_the_generic_model(api: Api) -> None:
    from service.errors import StoreUnavailableError

    async def down(*args: Any, **kwargs: Any) -> None:
        raise StoreUnavailableError("redis is down")

    stores = api.resources.stores
    api.app.dependency_overrides[get_profiles] = provides(Patched(stores.profiles, get=down))
    api.app.dependency_overrides[get_trips] = provides(Patched(stores.trips, next_plan_id=down))
    api.resources.live.mark_unreachable("redis is down")
    answer = api.client.post("/v1/routes", json=route_body(api, driver_id="alice", vehicle_id="car-3"), headers=OPERATOR)
    assert answer.status_code == 200, answer.text
    body = answer.json()
    assert body["model"]["id"] == "generic" and body["snapshot"]["stale"] is True
    assert body["trip"] == {"vehicle_id": "car-3", "plan_id": 0, "registered": False}
    assert any("profile" in d for d in body["degraded"]) and any("trip" in d for d in body["degraded"])


def test_a_hanging_store_still_answers_with_the_generic_model(api: Api) -> None:
    import asyncio

    async def hang(*args: Any, **kwargs: Any) -> None:
        await asyncio.Event().wait()  # a Redis that never answers: only the service's bound ends the wait

    stores = api.resources.stores
    api.app.dependency_overrides[get_profiles] = provides(Patched(stores.profiles, get=hang))
    api.app.dependency_overrides[get_trips] = provides(Patched(stores.trips, next_plan_id=hang))
    answer = api.client.post("/v1/routes", json=route_body(api, driver_id="alice", vehicle_id="car-4"), headers=OPERATOR)
    assert answer.status_code == 200, answer.text
    body = answer.json()
    assert body["model"]["id"] == "generic" and body["trip"] == {"vehicle_id": "car-4", "plan_id": 0, "registered": False}
    assert any("profile unavailable (StoreUnavailableError)" in d for d in body["degraded"])
    assert any("trip not registered" in d for d in body["degraded"])


def test_a_route_planned_with_an_older_plan_id_does_not_replace_the_newer_trip(api: Api) -> None:
    # Another request (or worker) stored plan 100 while this one held an older id: that one stays.
    assert start_trip(api, "car-5")["trip"] == {"vehicle_id": "car-5", "plan_id": 1, "registered": True}
    newer = TripRecord("car-5", 100, (api.network.edge_ids[0],), reason="initial")
    assert api.client.portal.call(api.resources.stores.trips.put, "car-5", newer) is True  # type: ignore[union-attr]
    answer = api.client.post("/v1/routes", json=route_body(api, vehicle_id="car-5"), headers=UNBOUND)
    assert answer.status_code == 200, answer.text
    body = answer.json()
    assert body["trip"] == {"vehicle_id": "car-5", "plan_id": 2, "registered": False}
    assert any("a newer plan than 2" in d for d in body["degraded"])
    assert api.client.get("/v1/vehicles/car-5/trip", headers=UNBOUND).json()["plan_id"] == 100


def test_requests_over_the_in_flight_limit_get_a_quick_503_and_probes_still_answer(api_factory: Any) -> None:
    import threading

    api = api_factory(max_in_flight=1)
    entered, release = threading.Event(), threading.Event()

    async def slow_profile(driver_id: str) -> Any:
        entered.set()
        while not release.is_set():
            await asyncio.sleep(0.01)
        return None

    api.app.dependency_overrides[get_profiles] = provides(Patched(api.resources.stores.profiles, get=slow_profile))
    held: list[Any] = []
    first = threading.Thread(target=lambda: held.append(api.client.post("/v1/routes", json=route_body(api), headers=ALICE)))
    first.start()
    try:
        assert entered.wait(10)
        shed = api.client.post("/v1/routes", json=route_body(api), headers=UNBOUND)
        problem = assert_problem(shed, 503)
        assert problem["type"] == "/problems/overloaded" and shed.headers["Retry-After"] == "1"
        assert api.client.get("/healthz").status_code == 200 and api.client.get("/metrics").status_code == 200
    finally:
        release.set()
        first.join(10)
    assert held and held[0].status_code == 200, held
    after = api.client.post("/v1/routes", json=route_body(api), headers=UNBOUND)
    assert after.status_code == 200  # the slot is free again
    assert metric_sample(api.client.get("/metrics").text, "edgeroute_http_requests_total", status="503") == 1


def test_a_route_whose_client_has_gone_is_not_planned(api: Api) -> None:
    from service.errors import ProblemError
    from service.routers.routes import create_route
    from service.schemas import RouteCreate

    class GoneRequest:
        async def is_disconnected(self) -> bool:
            return True

    r = api.resources
    planned: list[int] = []
    planner = Patched(r.planner, plan=lambda *a, **k: planned.append(1))

    async def call() -> Any:
        return await create_route(
            RouteCreate(**route_body(api)), GoneRequest(), None, r.settings, r.network, planner,  # type: ignore[arg-type]
            r.stores.profiles, r.stores.trips, r.live, r.watcher, r.metrics, r.vehicles,
        )  # fmt: skip

    try:
        api.client.portal.call(call)  # type: ignore[union-attr]
    except ProblemError as exc:
        assert exc.status_code == 499 and exc.slug == "client-gone"
    else:
        raise AssertionError("a route whose client has gone was answered")
    assert planned == []
