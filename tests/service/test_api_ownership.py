"""Who may use a vehicle and a driver: every role against every vehicle and driver route.

The routes come from the app itself (the OpenAPI document, and the WebSocket routes, which it
leaves out), so a new route that names a vehicle or a driver fails ``test_every_*_route_is_in_the_matrix``
until it gets a call here, and with it a row of the matrix.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

import httpx
import pytest
from fastapi import FastAPI
from fastapi.routing import APIWebSocketRoute
from starlette.routing import WebSocketRoute
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect as ws_connect

from models.snapshot import Snapshot
from service.app import create_app
from test_api_common import (  # noqa: F401  (fixtures)
    ALICE_KEY,
    OPERATOR,
    UNBOUND_KEY,
    Api,
    LiveServer,
    api_factory,
    assert_problem,
    bundles,
    default_scenario_dir_settings,
    network,
    route_body,
    shipped_dir,
    store,
)

BOB_KEY = "vehicle-key-bob-0123456789abcd"
UNBOUND2_KEY = "vehicle-key-unbound2-01234567"
KEYS = {ALICE_KEY: "alice", BOB_KEY: "bob", UNBOUND_KEY: "", UNBOUND2_KEY: ""}
ROLES: dict[str, dict[str, str]] = {
    "operator": OPERATOR,
    "alice": {"X-API-Key": ALICE_KEY},
    "bob": {"X-API-Key": BOB_KEY},
    "unbound": {"X-API-Key": UNBOUND_KEY},
    "unbound2": {"X-API-Key": UNBOUND2_KEY},
}
#: The vehicle keys that register a vehicle in the matrix: one bound to a driver, one bound to none.
OWNERS = ("alice", "unbound")

Outcome = str  # "allowed" or "denied"
Call = Callable[[Any, dict[str, str], str, str], Outcome]


def _http_outcome(response: httpx.Response) -> Outcome:
    if response.status_code == 403:
        assert_problem(response, 403)
        return "denied"
    assert response.status_code not in (401, 500), response.text
    assert response.status_code < 400, f"{response.request.method} {response.request.url.path}: {response.status_code} {response.text}"
    return "allowed"


def _route(client: Any, headers: dict[str, str], vehicle_id: str, edge: str) -> Outcome:
    junctions = client.junctions
    return _http_outcome(client.http.post("/v1/routes", json={"source": junctions[0], "destination": junctions[-1], "vehicle_id": vehicle_id}, headers=headers))


def _trip(client: Any, headers: dict[str, str], vehicle_id: str, edge: str) -> Outcome:
    return _http_outcome(client.http.get(f"/v1/vehicles/{vehicle_id}/trip", headers=headers))


def _telemetry(client: Any, headers: dict[str, str], vehicle_id: str, edge: str) -> Outcome:
    return _http_outcome(client.http.post(f"/v1/vehicles/{vehicle_id}/telemetry", json={"edge": edge, "speed": 8.0}, headers=headers))


def _events(client: Any, headers: dict[str, str], vehicle_id: str, edge: str) -> Outcome:
    with client.http.stream("GET", f"/v1/vehicles/{vehicle_id}/events", headers=headers) as response:
        if response.status_code != 200:
            response.read()
            return _http_outcome(response)
        first = next(response.iter_lines())
        assert first.startswith("retry:"), first
        return "allowed"


def _stream(client: Any, headers: dict[str, str], vehicle_id: str, edge: str) -> Outcome:
    """Open the WebSocket, send one sample; "denied" when the handshake is refused (closed with 1008)."""
    key = next(iter(headers.values())).removeprefix("Bearer ")
    try:
        with ws_connect(f"{client.ws_url}/v1/vehicles/{vehicle_id}/stream?api_key={key}", open_timeout=10) as ws:
            ws.send(json.dumps({"edge": edge, "speed": 8.0}))
            reply = json.loads(ws.recv(timeout=10))
    except InvalidStatus as exc:
        # A handler that closes before accepting is answered 403 at the handshake by uvicorn.
        assert exc.response.status_code == 403, exc.response.status_code
        return "denied"
    assert reply["type"] == "telemetry" or reply["problem"]["status"] == 404, reply  # 404: no trip yet
    return "allowed"


#: One call per vehicle route; the key is how the app lists it ("WS" for WebSocket routes).
VEHICLE_CALLS: dict[tuple[str, str], Call] = {
    ("POST", "/v1/routes"): _route,
    ("GET", "/v1/vehicles/{vehicle_id}/trip"): _trip,
    ("POST", "/v1/vehicles/{vehicle_id}/telemetry"): _telemetry,
    ("GET", "/v1/vehicles/{vehicle_id}/events"): _events,
    ("WS", "/v1/vehicles/{vehicle_id}/stream"): _stream,
}


def _body_properties(spec: dict[str, Any], operation: dict[str, Any]) -> set[str]:
    content = operation.get("requestBody", {}).get("content", {})
    names: set[str] = set()
    for media in content.values():
        schema = media.get("schema", {})
        ref = schema.get("$ref")
        if ref:
            schema = spec["components"]["schemas"][ref.rsplit("/", 1)[-1]]
        names |= set(schema.get("properties", {}))
    return names


def routes_naming(app: FastAPI, name: str) -> set[tuple[str, str]]:
    """Every (method, path) whose path has ``{name}`` or whose JSON body has a ``name`` field."""
    spec = app.openapi()
    found: set[tuple[str, str]] = set()
    for path, item in spec["paths"].items():
        for method, operation in item.items():
            if f"{{{name}}}" in path or name in _body_properties(spec, operation):
                found.add((method.upper(), path))
    for path in websocket_paths(app.routes):
        if f"{{{name}}}" in path:
            found.add(("WS", path))
    return found


def websocket_paths(routes: list[Any], prefix: str = "") -> list[str]:
    """Paths of the WebSocket routes, also inside included routers (which FastAPI may keep nested)."""
    paths: list[str] = []
    for route in routes:
        nested = getattr(route, "original_router", None)
        if nested is not None:
            context = getattr(route, "include_context", None)
            paths += websocket_paths(nested.routes, prefix + getattr(context, "prefix", ""))
        elif isinstance(route, (WebSocketRoute, APIWebSocketRoute)):
            paths.append(prefix + route.path)
    return paths


class Clients:
    """HTTP (and SSE) and WebSocket clients of one app served by uvicorn."""

    def __init__(self, http: httpx.Client, ws_url: str, junctions: list[str]) -> None:
        self.http, self.ws_url, self.junctions = http, ws_url, junctions


@pytest.fixture
def served(default_scenario_dir_settings: Any) -> Any:
    app = create_app(default_scenario_dir_settings(vehicle_api_keys=KEYS))
    with LiveServer(app) as server:
        resources = app.state.resources
        resources.live.publish(Snapshot.free_flow(resources.network, seq=1, sim_time=46800.0))
        with httpx.Client(base_url=server.url, timeout=10) as http:
            yield app, Clients(http, server.url.replace("http://", "ws://"), list(resources.network.junction_ids))


def test_only_the_registering_key_and_operators_use_a_vehicle(served: Any) -> None:
    app, clients = served
    for owner in OWNERS:
        vehicle = f"car-of-{owner}"
        registered = clients.http.post("/v1/routes", json={"source": clients.junctions[0], "destination": clients.junctions[-1], "vehicle_id": vehicle}, headers=ROLES[owner])
        assert registered.status_code == 200 and registered.json()["trip"]["registered"], registered.text
        edge = registered.json()["route"]["edges"][0]
        for (method, path), call in VEHICLE_CALLS.items():
            for role, headers in ROLES.items():
                expected = "allowed" if role in (owner, "operator") else "denied"
                assert call(clients, headers, vehicle, edge) == expected, f"{role} on {owner}'s vehicle: {method} {path}"
        # The owner's trip is the one it registered: denied calls changed nothing.
        trip = clients.http.get(f"/v1/vehicles/{vehicle}/trip", headers=ROLES[owner]).json()
        assert trip["driver_id"] == (None if owner == "unbound" else owner)


def test_a_stream_opened_first_registers_the_vehicle(served: Any) -> None:
    _, clients = served
    key = ROLES["bob"]["X-API-Key"]
    with ws_connect(f"{clients.ws_url}/v1/vehicles/car-early/stream?api_key={key}", open_timeout=10) as ws:
        ws.send(json.dumps({"edge": "nowhere", "speed": 1.0}))
        assert json.loads(ws.recv(timeout=10))["problem"]["status"] == 404  # registered, but no trip yet
    body = {"source": clients.junctions[0], "destination": clients.junctions[-1], "vehicle_id": "car-early"}
    assert_problem(clients.http.post("/v1/routes", json=body, headers=ROLES["alice"]), 403)
    assert_problem(clients.http.get("/v1/vehicles/car-early/events", headers=ROLES["alice"]), 403)
    mine = clients.http.post("/v1/routes", json=body, headers=ROLES["bob"])
    assert mine.status_code == 200 and mine.json()["trip"]["registered"], mine.text


def test_unbound_keys_plan_for_no_driver_and_bound_keys_for_their_own(api_factory: Any) -> None:
    api: Api = api_factory(vehicle_api_keys=KEYS)
    for role in ("unbound", "bob"):
        other = api.client.post("/v1/routes", json=route_body(api, driver_id="alice"), headers=ROLES[role])
        assert_problem(other, 403)
    assert api.client.post("/v1/routes", json=route_body(api), headers=ROLES["unbound"]).status_code == 200
    assert api.client.post("/v1/routes", json=route_body(api, driver_id="alice"), headers=ROLES["alice"]).status_code == 200
    assert api.client.post("/v1/routes", json=route_body(api, driver_id="alice"), headers=OPERATOR).status_code == 200


def test_an_operator_plans_a_registered_vehicle_for_its_driver_only(api_factory: Any) -> None:
    api: Api = api_factory(vehicle_api_keys=KEYS)
    assert api.client.post("/v1/routes", json=route_body(api, vehicle_id="car-a"), headers=ROLES["alice"]).status_code == 200
    assert_problem(api.client.post("/v1/routes", json=route_body(api, vehicle_id="car-a", driver_id="bob"), headers=OPERATOR), 409)
    again = api.client.post("/v1/routes", json=route_body(api, vehicle_id="car-a"), headers=OPERATOR)
    assert again.status_code == 200 and again.json()["trip"]["registered"]
    assert api.client.get("/v1/vehicles/car-a/trip", headers=ROLES["alice"]).json()["driver_id"] == "alice"


def test_an_unregistered_vehicle_has_no_trip_for_vehicle_keys(api_factory: Any) -> None:
    api: Api = api_factory(vehicle_api_keys=KEYS)
    assert_problem(api.client.get("/v1/vehicles/nobody/trip", headers=ROLES["bob"]), 404)
    assert_problem(api.client.post("/v1/vehicles/nobody/telemetry", json={"edge": "e", "speed": 1.0}, headers=ROLES["bob"]), 404)


# ---- drivers ------------------------------------------------------------------------------------


def _authz(response: httpx.Response) -> Outcome:
    """Whether the key got past the access check (a 404 or 422 after it still counts as allowed)."""
    if response.status_code == 403:
        assert_problem(response, 403)
        return "denied"
    assert response.status_code not in (401,) and response.status_code < 500, response.text
    return "allowed"


PREFERENCES = {"road_type": "straight", "lanes": "two", "complexity": "simple", "traffic": "low"}

DRIVER_CALLS: dict[tuple[str, str], Callable[[Any, dict[str, str], str], Outcome]] = {
    ("POST", "/v1/routes"): lambda api, h, d: _authz(api.client.post("/v1/routes", json=route_body(api, driver_id=d), headers=h)),
    ("PUT", "/v1/drivers/{driver_id}/preferences"): lambda api, h, d: _authz(api.client.put(f"/v1/drivers/{d}/preferences", json=PREFERENCES, headers=h)),
    ("GET", "/v1/drivers/{driver_id}/preferences"): lambda api, h, d: _authz(api.client.get(f"/v1/drivers/{d}/preferences", headers=h)),
    ("DELETE", "/v1/drivers/{driver_id}/preferences"): lambda api, h, d: _authz(api.client.delete(f"/v1/drivers/{d}/preferences", headers=h)),
    ("POST", "/v1/drivers/{driver_id}/trajectories"): lambda api, h, d: _authz(
        api.client.post(f"/v1/drivers/{d}/trajectories", content=b"", headers={**h, "Content-Type": "text/csv"})
    ),
}


def test_only_the_drivers_own_key_and_operators_reach_a_driver(api_factory: Any) -> None:
    api: Api = api_factory(vehicle_api_keys=KEYS)
    for (method, path), call in DRIVER_CALLS.items():
        for role, headers in ROLES.items():
            expected = "allowed" if role in ("alice", "operator") else "denied"
            assert call(api, headers, "alice") == expected, f"{role} on driver alice: {method} {path}"


@pytest.mark.parametrize(("name", "calls"), [("vehicle_id", VEHICLE_CALLS), ("driver_id", DRIVER_CALLS)], ids=["vehicles", "drivers"])
def test_every_route_naming_a_vehicle_or_a_driver_is_in_its_matrix(default_scenario_dir_settings: Any, name: str, calls: dict[Any, Any]) -> None:
    listed = routes_naming(create_app(default_scenario_dir_settings()), name)
    assert listed - set(calls) == set(), f"routes naming a {name} without a row in the access matrix"
    assert set(calls) - listed == set(), "rows of the matrix that name no route of the app"
