"""Who may use a vehicle and a driver: every role against every vehicle and driver route.

The routes come from the app itself (the OpenAPI document, and the WebSocket routes, which it
leaves out), so a new route that names a vehicle or a driver fails ``test_every_*_route_is_in_the_matrix``
until it gets a call here, and with it a row of the matrix.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from typing import Any

import httpx
import pytest
from fastapi import FastAPI
from fastapi.routing import APIWebSocketRoute
from pydantic import BaseModel
from starlette.websockets import WebSocketDisconnect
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


def _http_outcome(response: httpx.Response, *, read: bool = False) -> Outcome:
    """"denied" for a 403, and for a read (``read``) the 404 of an id nobody registered."""
    if response.status_code == 403:
        assert_problem(response, 403)
        return "denied"
    if read and response.status_code == 404:
        assert_problem(response, 404)
        assert response.json()["type"].endswith("/no-trip"), response.text
        return "denied"
    assert response.status_code not in (401, 500), response.text
    assert response.status_code < 400, f"{response.request.method} {response.request.url.path}: {response.status_code} {response.text}"
    return "allowed"


def _route(client: Any, headers: dict[str, str], vehicle_id: str, edge: str) -> Outcome:
    junctions = client.junctions
    return _http_outcome(client.http.post("/v1/routes", json={"source": junctions[0], "destination": junctions[-1], "vehicle_id": vehicle_id}, headers=headers))


def _trip(client: Any, headers: dict[str, str], vehicle_id: str, edge: str) -> Outcome:
    return _http_outcome(client.http.get(f"/v1/vehicles/{vehicle_id}/trip", headers=headers), read=True)


def _telemetry(client: Any, headers: dict[str, str], vehicle_id: str, edge: str) -> Outcome:
    return _http_outcome(client.http.post(f"/v1/vehicles/{vehicle_id}/telemetry", json={"edge": edge, "speed": 8.0}, headers=headers), read=True)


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


def _release(client: Any, headers: dict[str, str], vehicle_id: str, edge: str) -> Outcome:
    return _http_outcome(client.http.delete(f"/v1/vehicles/{vehicle_id}", headers=headers))


#: One call per vehicle route, with who may make it: "owner" (the registering key, and operators)
#: or "operator". The key is how the app lists the route ("WS" for WebSocket routes). The matrix
#: makes the calls in this order, so the release, which frees the vehicle, comes last.
VEHICLE_CALLS: dict[tuple[str, str], tuple[Call, str]] = {
    ("POST", "/v1/routes"): (_route, "owner"),
    ("GET", "/v1/vehicles/{vehicle_id}/trip"): (_trip, "owner"),
    ("POST", "/v1/vehicles/{vehicle_id}/telemetry"): (_telemetry, "owner"),
    ("GET", "/v1/vehicles/{vehicle_id}/events"): (_events, "owner"),
    ("WS", "/v1/vehicles/{vehicle_id}/stream"): (_stream, "owner"),
    ("DELETE", "/v1/vehicles/{vehicle_id}"): (_release, "operator"),
}


def _schema_names(spec: dict[str, Any], schema: dict[str, Any], seen: frozenset[str] = frozenset()) -> set[str]:
    """Every property name in a schema, through $ref, anyOf/allOf/oneOf, nested objects and arrays."""
    ref = schema.get("$ref")
    if ref:
        name = ref.rsplit("/", 1)[-1]
        return set() if name in seen else _schema_names(spec, spec["components"]["schemas"][name], seen | {name})
    names = set(schema.get("properties", {}))
    for part in [*schema.get("properties", {}).values(), *schema.get("anyOf", []), *schema.get("allOf", []), *schema.get("oneOf", [])]:
        names |= _schema_names(spec, part, seen)
    if isinstance(schema.get("items"), dict):
        names |= _schema_names(spec, schema["items"], seen)
    return names


def _operation_names(spec: dict[str, Any], operation: dict[str, Any]) -> set[str]:
    """Names an operation takes: its parameters (path, query, header) and its body's properties."""
    names = {p["name"] for p in operation.get("parameters", [])}
    for media in operation.get("requestBody", {}).get("content", {}).values():
        names |= _schema_names(spec, media.get("schema", {}))
    return names


def all_routes(app: FastAPI) -> dict[tuple[str, str], set[str]]:
    """(method, path) of every route, OpenAPI and WebSocket, with the names it takes."""
    spec = app.openapi()
    found = {(m.upper(), path): _operation_names(spec, op) for path, item in spec["paths"].items() for m, op in item.items()}
    for path in websocket_paths(app.routes):
        found[("WS", path)] = set(re.findall(r"{(\w+)}", path))
    return found


def routes_naming(app: FastAPI, name: str) -> set[tuple[str, str]]:
    """Every route that takes ``name`` anywhere: a path or query parameter, or a body field."""
    return {route for route, names in all_routes(app).items() if name in names}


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
        for (method, path), (call, who) in VEHICLE_CALLS.items():
            if who == "operator":
                # The owner's trip is the one it registered: the denied calls changed nothing.
                trip = clients.http.get(f"/v1/vehicles/{vehicle}/trip", headers=ROLES[owner]).json()
                assert trip["driver_id"] == (None if owner == "unbound" else owner)
            for role, headers in sorted(ROLES.items(), key=lambda item: item[0] == "operator"):  # operators last
                expected = "allowed" if role == "operator" or (who == "owner" and role == owner) else "denied"
                assert call(clients, headers, vehicle, edge) == expected, f"{role} on {owner}'s vehicle: {method} {path}"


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


def test_another_keys_vehicle_reads_exactly_as_an_unregistered_one(api_factory: Any) -> None:
    api: Api = api_factory(vehicle_api_keys=KEYS)
    assert api.client.post("/v1/routes", json=route_body(api, vehicle_id="car-a"), headers=ROLES["alice"]).status_code == 200
    for method, path, body in (("GET", "trip", None), ("POST", "telemetry", {"edge": api.network.edge_ids[0], "speed": 1.0})):
        taken = api.client.request(method, f"/v1/vehicles/car-a/{path}", json=body, headers=ROLES["bob"])
        free = api.client.request(method, f"/v1/vehicles/car-z/{path}", json=body, headers=ROLES["bob"])
        assert taken.status_code == free.status_code == 404, (taken.text, free.text)
        assert taken.json()["detail"].replace("car-a", "car-z") == free.json()["detail"]
        assert taken.json()["type"] == free.json()["type"]


LISTED_KEYS = {ALICE_KEY: "alice:car-a1+car-a2", BOB_KEY: "bob", UNBOUND_KEY: ":van-1"}


def test_a_listed_vehicle_is_its_keys_alone(api_factory: Any) -> None:
    api: Api = api_factory(vehicle_api_keys=LISTED_KEYS)
    # Nobody else can take a listed id, used or not, and the answer does not say which; a read is
    # the 404 of an id nobody registered.
    for vehicle in ("car-a1", "car-a2"):
        for role in ("bob", "unbound"):
            assert_problem(api.client.post("/v1/routes", json=route_body(api, vehicle_id=vehicle), headers=ROLES[role]), 403)
            assert_problem(api.client.get(f"/v1/vehicles/{vehicle}/events", headers=ROLES[role]), 403)
            assert_problem(api.client.get(f"/v1/vehicles/{vehicle}/trip", headers=ROLES[role]), 404)
    # A listed key uses only its own ids.
    assert_problem(api.client.post("/v1/routes", json=route_body(api, vehicle_id="car-free"), headers=ROLES["alice"]), 403)
    assert_problem(api.client.post("/v1/routes", json=route_body(api, vehicle_id="van-1"), headers=ROLES["alice"]), 403)
    mine = api.client.post("/v1/routes", json=route_body(api, vehicle_id="car-a1"), headers=ROLES["alice"])
    assert mine.status_code == 200 and mine.json()["trip"]["registered"], mine.text
    # An unlisted key still registers unlisted ids first come, first served.
    assert api.client.post("/v1/routes", json=route_body(api, vehicle_id="car-free"), headers=ROLES["bob"]).status_code == 200
    # An operator planning a listed vehicle registers it to its key and driver, not to itself.
    assert api.client.post("/v1/routes", json=route_body(api, vehicle_id="car-a2"), headers=OPERATOR).status_code == 200
    trip = api.client.get("/v1/vehicles/car-a2/trip", headers=ROLES["alice"])
    assert trip.status_code == 200 and trip.json()["driver_id"] == "alice", trip.text
    assert_problem(api.client.post("/v1/routes", json=route_body(api, vehicle_id="van-1", driver_id="alice"), headers=OPERATOR), 409)


def test_a_listing_overrides_an_owner_registered_before_it(api_factory: Any) -> None:
    from service.stores.base import VehicleOwner

    api: Api = api_factory(vehicle_api_keys=LISTED_KEYS)
    # Bob registered car-a1 before the operator listed it for Alice (the store outlives a restart).
    bob = api.resources.keys.identify(BOB_KEY)
    assert bob is not None
    api.client.portal.call(api.resources.stores.trips.claim, "car-a1", VehicleOwner(bob.key_id, "bob"), 3600.0)  # type: ignore[union-attr]
    assert_problem(api.client.get("/v1/vehicles/car-a1/trip", headers=ROLES["alice"]), 404)  # not hers yet: no trip of hers
    mine = api.client.post("/v1/routes", json=route_body(api, vehicle_id="car-a1"), headers=ROLES["alice"])
    assert mine.status_code == 200 and mine.json()["trip"]["registered"], mine.text
    trip = api.client.get("/v1/vehicles/car-a1/trip", headers=ROLES["alice"]).json()
    assert trip["driver_id"] == "alice" and trip["plan_id"] >= 1
    assert_problem(api.client.get("/v1/vehicles/car-a1/trip", headers=ROLES["bob"]), 404)


def test_with_listed_vehicles_only_no_id_is_first_come(api_factory: Any) -> None:
    api: Api = api_factory(vehicle_api_keys={**LISTED_KEYS, UNBOUND2_KEY: ""}, listed_vehicles_only=True)
    for role in ("bob", "unbound2"):  # keys with no list may use no vehicle
        assert_problem(api.client.post("/v1/routes", json=route_body(api, vehicle_id="car-free"), headers=ROLES[role]), 403)
        assert_problem(api.client.get("/v1/vehicles/car-free/events", headers=ROLES[role]), 403)
        assert_problem(api.client.get("/v1/vehicles/car-a1/trip", headers=ROLES[role]), 404)
        assert api.client.post("/v1/routes", json=route_body(api), headers=ROLES[role]).status_code == 200  # routes without a vehicle
    assert api.client.post("/v1/routes", json=route_body(api, vehicle_id="car-a1"), headers=ROLES["alice"]).json()["trip"]["registered"]
    assert api.client.post("/v1/routes", json=route_body(api, vehicle_id="van-1"), headers=ROLES["unbound"]).json()["trip"]["registered"]


def test_vehicle_key_listings_are_checked_at_start_up() -> None:
    from pydantic import ValidationError

    from service.settings import Settings, vehicle_binding

    assert vehicle_binding("alice:car-1+car-2") == ("alice", frozenset({"car-1", "car-2"}))
    assert vehicle_binding(":car-3") == (None, frozenset({"car-3"}))
    assert vehicle_binding("alice") == ("alice", None) and vehicle_binding("") == (None, None)
    assert Settings(vehicle_api_keys=f"{ALICE_KEY}=alice:car-1+car-2,{BOB_KEY}").vehicle_api_keys[ALICE_KEY] == "alice:car-1+car-2"
    for bad, says in (
        (f"{ALICE_KEY}=alice:car-1,{BOB_KEY}=bob:car-1", "listed for two vehicle keys"),
        (f"{ALICE_KEY}=alice:", "invalid vehicle id ''"),
        (f"{ALICE_KEY}=alice:car 1", "invalid vehicle id 'car 1'"),
        (f"{ALICE_KEY}=al/ice", "invalid driver id 'al/ice'"),
    ):
        with pytest.raises(ValidationError, match=says) as raised:
            Settings(vehicle_api_keys=bad)
        assert ALICE_KEY not in str(raised.value)  # the error never echoes a key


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


#: Routes that name neither a vehicle nor a driver, with where their access is checked. A new route
#: fails ``test_every_route_is_in_an_access_matrix`` until it is put in one of the three.
NEITHER: dict[tuple[str, str], str] = {
    ("GET", "/v1/jobs/{job_id}"): "the job's driver: test_api_drivers.py::test_large_jsonl_upload_answers_with_a_job",
    ("POST", "/v1/models"): "operators only: test_api_models.py",
    ("GET", "/v1/models"): "operators only: test_api_models.py",
    ("GET", "/v1/models/{bundle_id}"): "operators only: test_api_models.py",
    ("DELETE", "/v1/models/{bundle_id}"): "operators only: test_api_models.py",
    ("POST", "/v1/models/{bundle_id}/activate"): "operators only: test_api_models.py",
    ("POST", "/v1/models/{bundle_id}/rollback"): "operators only: test_api_models.py",
    ("POST", "/v1/models/{bundle_id}/deactivate"): "operators only: test_api_models.py",
    ("GET", "/v1/network"): "public",
    ("GET", "/v1/state/events"): "public, as /readyz and /metrics: test_api_ui.py",
    ("GET", "/ui"): "public: the page holds no key, its calls take the key typed into it (test_ui_browser.py)",
    ("GET", "/healthz"): "public",
    ("GET", "/readyz"): "public",
    ("GET", "/metrics"): "public",
}


def test_every_route_is_in_an_access_matrix(default_scenario_dir_settings: Any) -> None:
    routes = all_routes(create_app(default_scenario_dir_settings()))
    vehicle = {r for r, names in routes.items() if "vehicle_id" in names}
    driver = {r for r, names in routes.items() if "driver_id" in names}
    assert vehicle - set(VEHICLE_CALLS) == set(), "routes naming a vehicle_id without a row in the vehicle matrix"
    assert driver - set(DRIVER_CALLS) == set(), "routes naming a driver_id without a row in the driver matrix"
    assert set(routes) - vehicle - driver - set(NEITHER) == set(), "routes in no access matrix: add them to one"
    assert (set(VEHICLE_CALLS) | set(DRIVER_CALLS) | set(NEITHER)) - set(routes) == set(), "rows that name no route of the app"


class _Inner(BaseModel):
    vehicle_id: str


class _Outer(BaseModel):
    inner: _Inner | None = None


def test_the_matrix_finds_a_vehicle_id_in_a_query_a_nested_body_or_an_optional_body() -> None:
    app = FastAPI()

    @app.get("/q")
    async def by_query(vehicle_id: str) -> None: ...

    @app.post("/nested")
    async def nested(body: _Outer) -> None: ...

    @app.post("/optional")
    async def optional(body: _Inner | None = None) -> None: ...

    @app.get("/car/{car}")
    async def other_name(car: str) -> None: ...

    assert routes_naming(app, "vehicle_id") == {("GET", "/q"), ("POST", "/nested"), ("POST", "/optional")}
    assert all_routes(app)[("GET", "/car/{car}")] == {"car"}  # named otherwise: the classification test catches it


def _expire_owner(api: Api, vehicle_id: str) -> None:
    """What a lapsed ``vehicle_owner_ttl_s`` does to the store: the owner record goes, the trip stays."""
    from models.keys import vehicle_owner_key

    trips = api.resources.stores.trips
    if api.resources.stores.backend == "memory":
        trips._owners.pop(vehicle_id)
    else:
        key = vehicle_owner_key(vehicle_id, api.resources.settings.state_namespace)

        async def delete() -> None:
            await trips._backend.client.delete(key)

        api.client.portal.call(delete)  # type: ignore[union-attr]


def test_an_operators_trip_and_a_lapsed_owners_trip_are_no_one_elses(api_factory: Any) -> None:
    api: Api = api_factory(vehicle_api_keys=KEYS)
    # Planned by an operator for an id nobody held: reachable by operators only.
    assert api.client.post("/v1/routes", json=route_body(api, vehicle_id="car-op", driver_id="alice"), headers=OPERATOR).json()["trip"]["registered"]
    with pytest.raises(WebSocketDisconnect) as refused:  # closed before it is accepted
        with api.client.websocket_connect(f"/v1/vehicles/car-op/stream?api_key={UNBOUND_KEY}") as ws:
            ws.receive_json()
    assert refused.value.code == 1008
    assert_problem(api.client.get("/v1/vehicles/car-op/events", headers=ROLES["unbound"]), 403)
    assert api.client.get("/v1/vehicles/car-op/trip", headers=OPERATOR).json()["driver_id"] == "alice"
    # Alice's registration lapses while her trip is still stored: the next key gets the id, not the trip.
    assert api.client.post("/v1/routes", json=route_body(api, vehicle_id="car-a"), headers=ROLES["alice"]).json()["trip"]["registered"]
    _expire_owner(api, "car-a")
    assert api.client.post("/v1/routes", json=route_body(api, vehicle_id="car-a"), headers=ROLES["unbound2"]).json()["trip"]["registered"]
    trip = api.client.get("/v1/vehicles/car-a/trip", headers=ROLES["unbound2"]).json()
    assert trip["driver_id"] is None and trip["plan_id"] > 1  # its own trip, planned for no driver
    assert_problem(api.client.get("/v1/vehicles/car-a/trip", headers=ROLES["alice"]), 404)
    # Lapsed again, then taken by a stream first: the former trip is gone, not handed over.
    _expire_owner(api, "car-a")
    with api.client.websocket_connect(f"/v1/vehicles/car-a/stream?api_key={BOB_KEY}") as ws:
        ws.send_text(json.dumps({"edge": api.network.edge_ids[0], "speed": 1.0}))
        assert ws.receive_json()["problem"]["status"] == 404
    assert_problem(api.client.get("/v1/vehicles/car-a/trip", headers=ROLES["bob"]), 404)


def test_an_open_stream_closes_once_its_vehicle_id_is_released(api_factory: Any, monkeypatch: Any) -> None:
    import service.ownership

    monkeypatch.setattr(service.ownership, "HOLD_CHECK_MAX_S", 0.1)
    api: Api = api_factory(vehicle_api_keys=KEYS)
    assert api.client.post("/v1/routes", json=route_body(api, vehicle_id="car-h"), headers=ROLES["alice"]).status_code == 200
    with api.client.websocket_connect(f"/v1/vehicles/car-h/stream?api_key={ALICE_KEY}") as ws:
        assert api.client.delete("/v1/vehicles/car-h", headers=OPERATOR).status_code == 204
        assert api.client.post("/v1/routes", json=route_body(api, vehicle_id="car-h"), headers=ROLES["bob"]).json()["trip"]["registered"]
        with pytest.raises(WebSocketDisconnect) as closed:
            for _ in range(50):  # bob's plans never reach alice's socket: it closes at the next check
                message = ws.receive_json()
                assert message.get("type") != "plan", message
        assert closed.value.code == 1008
    assert_problem(api.client.delete("/v1/vehicles/nobody", headers=OPERATOR), 404)


def test_a_websocket_vehicle_id_with_a_trailing_newline_is_refused(api_factory: Any) -> None:
    api: Api = api_factory(vehicle_api_keys=KEYS)
    with pytest.raises(WebSocketDisconnect) as closed:
        with api.client.websocket_connect(f"/v1/vehicles/car1%0A/stream?api_key={ALICE_KEY}") as ws:
            ws.receive_json()
    assert closed.value.code == 1008
