"""Vehicles through the API: telemetry, re-plan triggers, and plans pushed over WebSocket and SSE."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import threading
import time
from typing import Any

import httpx
import numpy as np

from models.behaviour import EstimatorConfig
from models.preferences import ATTRIBUTES
from models.profiling import DriverProfile
from models.snapshot import Snapshot
from service import replan
from service.app import create_app
from service.jobs import store_derived
from service.stores.base import TripRecord
from tests.metrics_text import metric_sample, metric_samples
from test_api_common import (  # noqa: F401  (fixtures)
    ALICE,
    OPERATOR,
    UNBOUND,
    Api,
    LiveServer,
    api,
    api_factory,
    assert_problem,
    bundles,
    default_scenario_dir_settings,
    network,
    route_body,
    shipped_dir,
    start_trip,
    store,
    wrong_turn,
)


def test_telemetry_on_route_does_nothing_and_off_route_replans_with_deviation(api: Api) -> None:
    first = start_trip(api, "car-7")
    route = first["route"]
    on = api.client.post("/v1/vehicles/car-7/telemetry", json={"edge": route["edges"][0], "speed": 9.0, "timestamp": 1.0}, headers=UNBOUND)
    assert on.status_code == 200, on.text
    assert on.json()["on_route"] is True and on.json()["replanned"] is False
    wrong = wrong_turn(api.network, route)
    off = api.client.post("/v1/vehicles/car-7/telemetry", json={"edge": wrong, "speed": 9.0, "timestamp": 2.0}, headers=UNBOUND)
    body = off.json()
    assert off.status_code == 200, off.text
    assert body["on_route"] is False and body["replanned"] is True and body["reason"] == "deviation"
    plan = body["plan"]
    assert plan["plan_id"] == first["trip"]["plan_id"] + 1 and plan["reason"] == "deviation"
    assert plan["route"]["route"]["edges"][0] == wrong  # re-plans start from the current edge
    assert plan["route"]["route"]["junctions"][-1] == route["junctions"][-1]
    trip = api.client.get("/v1/vehicles/car-7/trip", headers=UNBOUND).json()
    assert trip["plan_id"] == plan["plan_id"] and trip["edges"] == plan["route"]["route"]["edges"] and trip["reason"] == "deviation"
    # Back on the new route: no further re-plan.
    again = api.client.post("/v1/vehicles/car-7/telemetry", json={"edge": wrong, "speed": 9.0, "timestamp": 3.0}, headers=UNBOUND).json()
    assert again["on_route"] is True and again["replanned"] is False
    assert metric_sample(api.client.get("/metrics").text, "edgeroute_replans_total", reason="deviation") == 1


def test_telemetry_by_position_is_located_on_the_route(api: Api) -> None:
    route = start_trip(api, "car-8")["route"]
    net = api.network
    shape = net.edge_shapes[net.edge_index[route["edges"][1]]]
    middle = (shape[0] + shape[-1]) / 2
    response = api.client.post("/v1/vehicles/car-8/telemetry", json={"position": {"x": float(middle[0]), "y": float(middle[1])}, "speed": 5.0}, headers=UNBOUND)
    assert response.status_code == 200, response.text
    assert response.json()["edge"] == route["edges"][1] and response.json()["on_route"] is True
    far = {"position": {"x": 1e6, "y": 1e6}, "speed": 5.0}
    assert_problem(api.client.post("/v1/vehicles/car-8/telemetry", json=far, headers=UNBOUND), 422)
    # A valid lon/lat that the net's projection cannot place (pyproj gives inf): 422, not a 500.
    unplaceable = {"position": {"lon": 99.0, "lat": 0.0}, "speed": 5.0}
    problem = assert_problem(api.client.post("/v1/vehicles/car-8/telemetry", json=unplaceable, headers=UNBOUND), 422)
    assert problem["type"] == "/problems/off-network" and "too far from this network" in problem["detail"]
    assert_problem(api.client.post("/v1/vehicles/car-8/telemetry", json={"speed": 1.0}, headers=UNBOUND), 422)
    assert_problem(api.client.post("/v1/vehicles/car-8/telemetry", json={"edge": "nope", "speed": 1.0}, headers=UNBOUND), 422)
    assert_problem(api.client.post("/v1/vehicles/no-trip/telemetry", json={"edge": route["edges"][0]}, headers=UNBOUND), 404)


def test_vehicle_state_is_dropped_on_arrival_and_capped_least_recently_used_first(api: Api, monkeypatch: Any) -> None:
    import service.vehicles as vehicles

    runtime = api.resources.vehicles
    trips = {v: start_trip(api, v)["route"] for v in ("car-a", "car-b", "car-c", "car-d")}

    def report(vehicle: str, edge: str) -> dict[str, Any]:
        response = api.client.post(f"/v1/vehicles/{vehicle}/telemetry", json={"edge": edge, "speed": 8.0}, headers=UNBOUND)
        assert response.status_code == 200, response.text
        return response.json()

    assert report("car-a", trips["car-a"]["edges"][0])["arrived"] is False
    assert runtime.tracked == ["car-a"]
    assert report("car-a", trips["car-a"]["edges"][-1])["arrived"] is True
    assert runtime.tracked == [] and runtime.locked == []  # the trip is over: nothing kept

    monkeypatch.setattr(vehicles, "MAX_VEHICLE_STATES", 2)
    for vehicle in ("car-b", "car-c"):
        report(vehicle, trips[vehicle]["edges"][0])
    report("car-b", trips["car-b"]["edges"][0])  # car-b is now the more recently heard from
    report("car-d", trips["car-d"]["edges"][0])
    assert runtime.tracked == ["car-b", "car-d"]  # car-c, the least recently used, made room
    assert runtime.locked == []


def test_vehicle_locks_serialise_samples_and_leave_nothing_behind(api: Api) -> None:
    runtime = api.resources.vehicles

    async def three_at_once() -> tuple[list[tuple[str, int]], list[str]]:
        order: list[tuple[str, int]] = []

        async def sample(n: int) -> None:
            async with runtime._lock("car-l"):
                order.append(("in", n))
                await asyncio.sleep(0.01)
                order.append(("out", n))

        await asyncio.gather(*(sample(n) for n in range(3)))
        return order, runtime.locked

    order, left = api.client.portal.call(three_at_once)  # type: ignore[union-attr]
    assert [kind for kind, _ in order] == ["in", "out"] * 3  # one at a time
    assert all(order[i][1] == order[i + 1][1] for i in range(0, 6, 2))
    assert left == []


def test_a_replan_superseded_by_a_newer_plan_is_neither_stored_nor_pushed(api: Api, monkeypatch: Any) -> None:
    first = start_trip(api, "car-race")
    trips = api.resources.stores.trips
    real_put = trips.put
    newer = dataclasses.replace(TripRecord.from_dict(api.client.get("/v1/vehicles/car-race/trip", headers=UNBOUND).json()), plan_id=99, reason="initial")

    async def newer_plan_lands_first(vehicle_id: str, trip: TripRecord) -> bool:
        # Another worker's plan for the vehicle is stored between this re-plan's id and its write.
        await real_put(vehicle_id, newer)
        return await real_put(vehicle_id, trip)

    pushed: list[dict[str, Any]] = []

    async def record_push(vehicle_id: str, message: dict[str, Any]) -> None:
        pushed.append(message)

    monkeypatch.setattr(trips, "put", newer_plan_lands_first)
    monkeypatch.setattr(api.resources.stores.push, "publish", record_push)
    wrong = {"edge": wrong_turn(api.network, first["route"]), "speed": 9.0, "timestamp": 2.0}
    body = api.client.post("/v1/vehicles/car-race/telemetry", json=wrong, headers=UNBOUND).json()
    assert body["on_route"] is False and body["replanned"] is False and body["plan"] is None
    assert pushed == []
    assert api.client.get("/v1/vehicles/car-race/trip", headers=UNBOUND).json()["plan_id"] == 99
    assert metric_samples(api.client.get("/metrics").text, "edgeroute_replans_total", reason="deviation") == {}


def test_websocket_carries_telemetry_up_and_the_deviation_plan_down(api: Api) -> None:
    first = start_trip(api, "car-ws")
    wrong = wrong_turn(api.network, first["route"])
    with api.client.websocket_connect("/v1/vehicles/car-ws/stream", headers=UNBOUND) as ws:
        ws.send_text(json.dumps({"edge": first["route"]["edges"][0], "speed": 8.0, "timestamp": 10.0}))
        ack = ws.receive_json()
        assert ack["type"] == "telemetry" and ack["on_route"] is True
        ws.send_text(json.dumps({"edge": wrong, "speed": 8.0, "timestamp": 11.0}))
        received = [ws.receive_json(), ws.receive_json()]
        by_type = {m["type"]: m for m in received}
        assert set(by_type) == {"telemetry", "plan"}
        assert by_type["plan"]["reason"] == "deviation" and by_type["plan"]["plan_id"] == first["trip"]["plan_id"] + 1
        assert by_type["telemetry"]["plan_id"] == by_type["plan"]["plan_id"]
        ws.send_text("not json")
        assert ws.receive_json()["problem"]["status"] == 422
        ws.send_text(json.dumps({"edge": wrong, "speed": -1}))
        assert ws.receive_json()["problem"]["status"] == 422
    # The closed connection freed its subscription and its stream registration.
    api.wait_for(lambda: api.resources.stores.push.subscriber_count("car-ws") == 0 and "car-ws" not in api.resources.vehicles.streaming)


def test_websocket_needs_a_key(api: Api) -> None:
    import pytest
    from starlette.websockets import WebSocketDisconnect

    with pytest.raises(WebSocketDisconnect) as denied:
        with api.client.websocket_connect("/v1/vehicles/car-x/stream") as ws:
            ws.receive_json()
    assert denied.value.code == 1008
    with api.client.websocket_connect(f"/v1/vehicles/car-x/stream?api_key={UNBOUND['Authorization'].split()[1]}") as ws:
        ws.send_text(json.dumps({"edge": "nope"}))
        assert ws.receive_json()["problem"]["status"] == 404  # authenticated; the vehicle simply has no trip


def feed_jam(api: Api, edges: list[str]) -> None:
    """A jam along ``edges`` that has lasted an hour, so the service's cycle-averaged travel times
    (models.travel_time) have caught up with it."""
    later = api.resources.live.snapshot().sim_time + 3600.0
    free = Snapshot.free_flow(api.network, seq=api.resources.live.seq + 1, sim_time=later)
    # Those are averaged over the vehicles on each edge, so the jam has some.
    route = [api.network.edge_index[e] for e in edges]
    speed = np.asarray(free.mean_speed, dtype=np.float64).copy()
    speed[route] /= 5.0
    vehicles = np.asarray(free.vehicle_count).copy()
    vehicles[route] = 20
    api.feed(Snapshot(seq=free.seq, sim_time=free.sim_time, wall_time=time.time(), fingerprint=free.fingerprint,
                      occupancy=free.occupancy, vehicle_count=vehicles, mean_speed=speed,
                      travel_time=api.network.length / speed, future_usage=free.future_usage,
                      signal_state=free.signal_state, time_to_green=free.time_to_green))  # fmt: skip


def test_a_streaming_vehicle_that_arrived_is_not_replanned_by_the_eta_check(api: Api) -> None:
    first = start_trip(api, "car-home")
    edges = first["route"]["edges"]
    with api.client.websocket_connect("/v1/vehicles/car-home/stream", headers=UNBOUND) as ws:
        ws.send_text(json.dumps({"edge": edges[-1], "speed": 0.0, "timestamp": 1.0}))
        assert ws.receive_json()["arrived"] is True
        feed_jam(api, edges)
        api.client.portal.call(api.resources.vehicles.check_eta)  # type: ignore[union-attr]
        trip = api.client.portal.call(api.resources.stores.trips.get, "car-home")  # type: ignore[union-attr]
    assert trip.plan_id == first["trip"]["plan_id"]  # no plan from the origin for a parked vehicle


def test_eta_trigger_on_a_new_snapshot_pushes_a_plan_to_streaming_vehicles(api: Api) -> None:
    first = start_trip(api, "car-eta")
    with api.client.websocket_connect("/v1/vehicles/car-eta/stream", headers=UNBOUND) as ws:
        ws.send_text(json.dumps({"edge": first["route"]["edges"][0], "speed": 8.0, "timestamp": 1.0}))
        assert ws.receive_json()["type"] == "telemetry"
        feed_jam(api, first["route"]["edges"])
        plan = ws.receive_json()
        assert plan["type"] == "plan" and plan["reason"] == "eta" and plan["plan_id"] == first["trip"]["plan_id"] + 1
        assert plan["route"]["route"]["edges"][0] == first["route"]["edges"][0]


def test_sse_delivers_the_deviation_plan(default_scenario_dir_settings: Any) -> None:
    app = create_app(default_scenario_dir_settings())
    with LiveServer(app) as server:
        resources = app.state.resources
        resources.live.publish(Snapshot.free_flow(resources.network, seq=1))
        with httpx.Client(base_url=server.url, headers=UNBOUND, timeout=10) as client:
            junctions = list(resources.network.junction_ids)
            first = client.post("/v1/routes", json={"source": junctions[0], "destination": junctions[-1], "vehicle_id": "car-sse"}).json()
            wrong = wrong_turn(resources.network, first["route"])
            events: list[dict[str, Any]] = []
            connected = threading.Event()

            def listen() -> None:
                with client.stream("GET", "/v1/vehicles/car-sse/events") as response:
                    assert response.headers["content-type"].startswith("text/event-stream")
                    event = None
                    for line in response.iter_lines():
                        if line.startswith(": connected"):
                            connected.set()
                        elif line.startswith("event: "):
                            event = line[7:]
                        elif line.startswith("data: ") and event == "plan":
                            events.append(json.loads(line[6:]))
                            return

            listener = threading.Thread(target=listen, daemon=True)
            listener.start()
            assert connected.wait(10), "the SSE stream did not open"
            deadline = time.monotonic() + 5
            while resources.stores.push.subscriber_count("car-sse") == 0 and time.monotonic() < deadline:
                time.sleep(0.02)
            off = client.post("/v1/vehicles/car-sse/telemetry", json={"edge": wrong, "speed": 7.0})
            assert off.json()["reason"] == "deviation"
            listener.join(10)
            assert events and events[0]["reason"] == "deviation" and events[0]["plan_id"] == first["trip"]["plan_id"] + 1
            deadline = time.monotonic() + 5
            while resources.stores.push.subscriber_count("car-sse") and time.monotonic() < deadline:
                time.sleep(0.05)
            assert resources.stores.push.subscriber_count("car-sse") == 0  # the closed stream freed its subscription


def test_an_sse_response_that_is_never_sent_holds_no_subscription(api: Api) -> None:
    from service.deps import Principal
    from service.routers.vehicles import vehicle_events

    push, runtime = api.resources.stores.push, api.resources.vehicles

    async def open_and_drop() -> tuple[int, bool]:
        # What Starlette does when the client is gone before the response starts: the handler
        # returned, its body iterator is never iterated.
        response = await vehicle_events("car-gone", None, Principal("vehicle"), api.resources.settings, push, runtime, api.resources.stores.trips)  # type: ignore[arg-type]
        del response
        return push.subscriber_count("car-gone"), "car-gone" in runtime.streaming

    assert api.client.portal.call(open_and_drop) == (0, False)  # type: ignore[union-attr]

    async def read_first_chunk_then_close() -> tuple[tuple[int, bool], tuple[int, bool]]:
        response = await vehicle_events("car-gone", None, Principal("vehicle"), api.resources.settings, push, runtime, api.resources.stores.trips)  # type: ignore[arg-type]
        body = response.body_iterator
        assert "connected" in await anext(body)  # type: ignore[call-overload]
        while_open = push.subscriber_count("car-gone"), "car-gone" in runtime.streaming
        await body.aclose()  # type: ignore[attr-defined]
        return while_open, (push.subscriber_count("car-gone"), "car-gone" in runtime.streaming)

    assert api.client.portal.call(read_first_chunk_then_close) == ((1, True), (0, False))  # type: ignore[union-attr]


def test_websocket_answers_a_store_timeout_with_an_error_and_stays_open(api: Api, monkeypatch: Any) -> None:
    first = start_trip(api, "car-slow")
    trips = api.resources.stores.trips
    real_get = trips.get
    calls = {"n": 0}

    async def get_timing_out_once(vehicle_id: str) -> Any:
        calls["n"] += 1
        if calls["n"] == 1:
            raise TimeoutError("the store did not answer")  # what asyncio.wait_for raises (asyncio.TimeoutError)
        return await real_get(vehicle_id)

    monkeypatch.setattr(trips, "get", get_timing_out_once)
    sample = json.dumps({"edge": first["route"]["edges"][0], "speed": 8.0, "timestamp": 10.0})
    with api.client.websocket_connect("/v1/vehicles/car-slow/stream", headers=UNBOUND) as ws:
        ws.send_text(sample)
        error = ws.receive_json()
        assert error["type"] == "error"
        assert error["problem"]["status"] == 503 and error["problem"]["type"].endswith("/store-unavailable")
        assert "retry" in error["problem"]["detail"]
        # The same connection carries the next sample, answered as usual.
        ws.send_text(sample)
        ack = ws.receive_json()
        assert ack["type"] == "telemetry" and ack["on_route"] is True
    assert calls["n"] == 2


def test_a_hanging_trip_store_answers_503_on_telemetry_and_trip(api: Api, monkeypatch: Any) -> None:
    first = start_trip(api, "car-hang")
    trips = api.resources.stores.trips

    async def hang(*args: Any, **kwargs: Any) -> Any:
        await asyncio.Event().wait()  # a Redis that never answers: only the service's bound ends the wait

    sample = {"edge": first["route"]["edges"][0], "speed": 8.0, "timestamp": 1.0}
    # A re-plan whose plan id never comes back: the trip read worked, the write path hangs.
    monkeypatch.setattr(trips, "next_plan_id", hang)
    wrong = {**sample, "edge": wrong_turn(api.network, first["route"]), "timestamp": 2.0}
    replanning = api.client.post("/v1/vehicles/car-hang/telemetry", json=wrong, headers=UNBOUND)
    monkeypatch.setattr(trips, "get", hang)
    telemetry = api.client.post("/v1/vehicles/car-hang/telemetry", json=sample, headers=UNBOUND)
    trip = api.client.get("/v1/vehicles/car-hang/trip", headers=UNBOUND)
    for response in (replanning, telemetry, trip):
        problem = assert_problem(response, 503)
        assert problem["type"] == "/problems/store-unavailable" and "did not answer within 1 s" in problem["detail"], problem
        assert response.headers["retry-after"] == "1"


# ---- behaviour trigger ----------------------------------------------------------------------

#: One sample a second; the estimator judges a window once it spans ``min_window_s``.
SAMPLE_PERIOD_S = 1.0
FULL_WINDOW = int(EstimatorConfig().window_s / SAMPLE_PERIOD_S) + 1


def aggressive_sample(edge: str, timestamp: float, index: int) -> dict[str, Any]:
    """Alternating harsh braking (-5 m/s² <= -0.45 g) and harsh acceleration (+4 m/s² >= 0.35 g),
    tailgating at 0.6 s (< 1 s) while moving at 8 m/s: every indicator but speeding fires."""
    acceleration = -5.0 if index % 2 == 0 else 4.0
    return {"edge": edge, "timestamp": timestamp, "speed": 8.0, "longitudinal_acceleration": acceleration,
            "lateral_acceleration": 0.5, "time_headway": 0.6}  # fmt: skip


def calm_sample(edge: str, timestamp: float, index: int) -> dict[str, Any]:
    """Gentle acceleration, a 2.5 s headway at 8 m/s: no indicator fires."""
    return {"edge": edge, "timestamp": timestamp, "speed": 8.0, "longitudinal_acceleration": 0.3 if index % 2 else -0.3,
            "lateral_acceleration": 0.1, "time_headway": 2.5}  # fmt: skip


def store_profile_normal_on(api: Api, driver_id: str, road: dict[str, str]) -> None:
    """Store a derived profile (as trajectory uploads do) whose evidence says this driver drives
    normally on roads like ``road`` (19 of 20 traversals per value) though aggressively overall
    (25 % normal): only the road-specific evidence makes aggressive driving here a divergence."""
    profile = DriverProfile(
        preferences={a: "unknown" for a in ATTRIBUTES},
        confidence={a: 0.0 for a in ATTRIBUTES},
        traversals=80,
        normal_share=0.25,
        counts={attribute: {value: {"traversals": 20, "normal": 19}} for attribute, value in road.items()},
    )
    api.client.portal.call(store_derived, api.resources.stores.profiles, driver_id, profile.to_dict(), {"source": "test"})  # type: ignore[union-attr]


def drive_over_websocket(ws: Any, make_sample: Any, edge: str, start: float, count: int) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Send ``count`` samples one second apart; return the telemetry acks (one per sample, in
    order) and the plans pushed meanwhile (every plan a replanned ack announces is awaited)."""
    acks: list[dict[str, Any]] = []
    plans: list[dict[str, Any]] = []
    for index in range(count):
        ws.send_text(json.dumps(make_sample(edge, start + index * SAMPLE_PERIOD_S, index)))
        while True:
            message = ws.receive_json()
            assert message["type"] in ("telemetry", "plan"), message
            if message["type"] == "plan":
                plans.append(message)
                continue
            acks.append(message)
            break
    while len(plans) < sum(ack["replanned"] for ack in acks):
        message = ws.receive_json()
        assert message["type"] == "plan", message
        plans.append(message)
    return acks, plans


def test_behaviour_trigger_fires_once_when_driving_turns_aggressive_where_the_profile_expects_normal(api: Api) -> None:
    first = start_trip(api, "car-agg", headers=ALICE)  # the key is bound to driver alice
    edge = first["route"]["edges"][0]
    road = replan.road_attributes(api.network, api.resources.live.view().snapshot, edge)
    store_profile_normal_on(api, "alice", road)
    plan_id = first["trip"]["plan_id"]
    ready_at = int(EstimatorConfig().min_window_s / SAMPLE_PERIOD_S)  # first sample whose window is long enough
    with api.client.websocket_connect("/v1/vehicles/car-agg/stream", headers=ALICE) as ws:
        acks, plans = drive_over_websocket(ws, aggressive_sample, edge, 100.0, FULL_WINDOW)
        assert all(ack["on_route"] for ack in acks)
        assert [ack["behaviour"]["ready"] for ack in acks] == [i >= ready_at for i in range(FULL_WINDOW)]
        assert all(ack["behaviour"]["label"] == "aggressive" for ack in acks[ready_at:])
        # One re-plan, on the sample where the behaviour turned divergent, not one per sample.
        assert [i for i, ack in enumerate(acks) if ack["replanned"]] == [ready_at]
        assert acks[ready_at]["reason"] == "behaviour" and acks[ready_at]["plan_id"] == plan_id + 1
        assert len(plans) == 1
        assert plans[0]["reason"] == "behaviour" and plans[0]["plan_id"] == plan_id + 1
        assert plans[0]["route"]["route"]["edges"][0] == edge  # re-plans start from the current edge
        assert plans[0]["route"]["route"]["junctions"][-1] == first["route"]["junctions"][-1]

        # A full window of calm driving ends the divergence without a re-plan ...
        start = 100.0 + FULL_WINDOW * SAMPLE_PERIOD_S
        acks, plans = drive_over_websocket(ws, calm_sample, edge, start, FULL_WINDOW)
        assert not any(ack["replanned"] for ack in acks) and not plans
        assert acks[-1]["behaviour"] == {"label": "normal", "score": 0.0, "ready": True}

        # ... so that turning aggressive again is a new divergence: one more re-plan, the next plan id.
        acks, plans = drive_over_websocket(ws, aggressive_sample, edge, start + FULL_WINDOW * SAMPLE_PERIOD_S, FULL_WINDOW)
        assert sum(ack["replanned"] for ack in acks) == 1 and len(plans) == 1
        assert plans[0]["reason"] == "behaviour" and plans[0]["plan_id"] == plan_id + 2
    trip = api.client.get("/v1/vehicles/car-agg/trip", headers=ALICE).json()
    assert trip["plan_id"] == plan_id + 2 and trip["reason"] == "behaviour"
    assert metric_sample(api.client.get("/metrics").text, "edgeroute_replans_total", reason="behaviour") == 2


def test_calm_telemetry_never_triggers_a_behaviour_replan(api: Api) -> None:
    first = start_trip(api, "car-calm", headers=ALICE)
    edge = first["route"]["edges"][0]
    store_profile_normal_on(api, "alice", replan.road_attributes(api.network, api.resources.live.view().snapshot, edge))
    for index in range(FULL_WINDOW):
        sample = calm_sample(edge, 100.0 + index * SAMPLE_PERIOD_S, index)
        response = api.client.post("/v1/vehicles/car-calm/telemetry", json=sample, headers=ALICE)
        assert response.status_code == 200, response.text
        body = response.json()
        assert body["on_route"] is True and body["replanned"] is False, body
        assert body["behaviour"]["label"] == "normal"
    assert body["behaviour"]["ready"] is True  # the whole window was judged, and judged normal
    trip = api.client.get("/v1/vehicles/car-calm/trip", headers=ALICE).json()
    assert trip["plan_id"] == first["trip"]["plan_id"] and trip["reason"] == "initial"


def test_a_binary_frame_is_answered_with_a_problem_and_a_client_close_logs_nothing(default_scenario_dir_settings: Any, caplog: Any) -> None:
    import logging

    from websockets.sync.client import connect

    app = create_app(default_scenario_dir_settings())
    with LiveServer(app) as server:
        resources = app.state.resources
        resources.live.publish(Snapshot.free_flow(resources.network, seq=1))
        junctions = list(resources.network.junction_ids)
        with httpx.Client(base_url=server.url, headers=UNBOUND, timeout=10) as client:
            first = client.post("/v1/routes", json={"source": junctions[0], "destination": junctions[-1], "vehicle_id": "car-bin"}).json()
        key = UNBOUND["Authorization"].split()[1]
        with caplog.at_level(logging.ERROR):
            with connect(f"{server.url.replace('http', 'ws')}/v1/vehicles/car-bin/stream?api_key={key}", open_timeout=10) as ws:
                ws.send(b"\x00\x01 not text")
                problem = json.loads(ws.recv(timeout=10))["problem"]
                assert problem["status"] == 422 and "text frame" in problem["detail"]
                ws.send(json.dumps({"edge": first["route"]["edges"][0], "speed": 5.0}))  # the link is still open
                assert json.loads(ws.recv(timeout=10))["type"] == "telemetry"
            deadline = time.monotonic() + 5
            while resources.stores.push.subscriber_count("car-bin") and time.monotonic() < deadline:
                time.sleep(0.05)
        errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
        assert not errors, [r.getMessage() for r in errors]


def test_an_eta_replan_that_saves_too_little_is_not_pushed(api: Api) -> None:
    first = start_trip(api, "car-eta-all")
    every_edge = list(api.network.edge_ids)
    with api.client.websocket_connect("/v1/vehicles/car-eta-all/stream", headers=UNBOUND) as ws:
        ws.send_text(json.dumps({"edge": first["route"]["edges"][0], "speed": 8.0, "timestamp": 1.0}))
        assert ws.receive_json()["type"] == "telemetry"
        # The whole city jams alike: the route is far slower than planned, and so is every other.
        feed_jam(api, every_edge)
        api.wait_for(lambda: "car-eta-all" in api.resources.vehicles.tracked and api.resources.vehicles._states["car-eta-all"].last_eta_replan > 0)
        ws.send_text(json.dumps({"edge": first["route"]["edges"][0], "speed": 1.0, "timestamp": 2.0}))
        ack = ws.receive_json()
        assert ack["type"] == "telemetry" and ack["replanned"] is False  # no plan came before the answer
    trip = api.client.get("/v1/vehicles/car-eta-all/trip", headers=UNBOUND).json()
    assert trip["plan_id"] == first["trip"]["plan_id"] and trip["reason"] == "initial"


def test_a_trip_whose_vehicle_arrived_expires_after_the_arrived_ttl(api_factory: Any) -> None:
    api = api_factory(arrived_trip_ttl_s=1)
    route = start_trip(api, "car-done")["route"]
    for n, edge in enumerate(route["edges"]):
        answer = api.client.post("/v1/vehicles/car-done/telemetry", json={"edge": edge, "speed": 9.0, "timestamp": float(n)}, headers=UNBOUND)
        assert answer.status_code == 200, answer.text
    assert answer.json()["arrived"] is True
    assert api.client.get("/v1/vehicles/car-done/trip", headers=UNBOUND).status_code == 200  # still readable a moment
    time.sleep(1.3)
    assert_problem(api.client.get("/v1/vehicles/car-done/trip", headers=UNBOUND), 404)
