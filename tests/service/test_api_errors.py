"""Auth, problem+json on every error, body limits (413 with and without a length), readiness, metrics."""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

from models.snapshot import Snapshot
from service.deps import get_planner
from tests.metrics_text import metric_sample
from test_api_common import (  # noqa: F401  (fixtures)
    ALICE,
    OPERATOR,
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
    wrong_turn,
)


def test_missing_key_is_401_and_wrong_role_is_403(api: Api) -> None:
    problem = assert_problem(api.client.post("/v1/routes", json=route_body(api)), 401)
    assert problem["type"] == "/problems/unauthorized"
    assert_problem(api.client.post("/v1/routes", json=route_body(api), headers={"X-API-Key": "not-a-key-0000000000"}), 401)
    assert_problem(api.client.post("/v1/routes", json=route_body(api), headers={"Authorization": "Basic abc"}), 401)
    assert_problem(api.client.delete("/v1/models/generic", headers=ALICE), 403)
    assert api.client.post("/v1/routes", json=route_body(api), headers=OPERATOR).status_code == 200


def test_anonymous_access_only_on_loopback_when_no_keys_are_set(api_factory: Any) -> None:
    api = api_factory(vehicle_api_keys={}, operator_api_keys=frozenset())
    assert_problem(api.client.post("/v1/routes", json=route_body(api)), 401)  # TestClient is not on loopback
    from fastapi.testclient import TestClient

    local = TestClient(api.client.app, client=("127.0.0.1", 40000))
    assert local.post("/v1/routes", json=route_body(api)).status_code == 200


def test_problem_json_for_404_405_422(api: Api) -> None:
    assert_problem(api.client.get("/v1/nothing-here"), 404)
    assert_problem(api.client.delete("/v1/routes", headers=OPERATOR), 405)
    assert_problem(api.client.post("/v1/routes", content=b"{not json", headers={**OPERATOR, "content-type": "application/json"}), 422)
    assert_problem(api.client.post("/v1/routes", json=[], headers=OPERATOR), 422)


def test_unexpected_errors_are_a_generic_500_without_traceback(api: Api) -> None:
    def broken(*args: Any, **kwargs: Any) -> None:
        raise RuntimeError("secret internal detail")

    api.app.dependency_overrides[get_planner] = provides(Patched(api.resources.planner, plan=broken))
    problem = assert_problem(api.client.post("/v1/routes", json=route_body(api), headers=OPERATOR), 500)
    assert "secret" not in problem["detail"]
    assert_problem(api.client.post("/v1/routes", json=route_body(api), headers=OPERATOR), 500)
    # Counted like every other answer, although Starlette sends it outside the app's middleware.
    assert metric_sample(api.client.get("/metrics").text, "edgeroute_http_requests_total", status="500") == 2


def test_bodies_over_the_limit_are_413_with_length_and_chunked(api: Api) -> None:
    limit = api.resources.settings.max_body_bytes
    big = b'{"source": "' + b"x" * (limit + 10) + b'", "destination": "y"}'
    problem = assert_problem(api.client.post("/v1/routes", content=big, headers={**OPERATOR, "content-type": "application/json"}), 413)
    assert problem["limit_bytes"] == limit

    def chunks() -> Iterator[bytes]:
        yield b'{"source": "'
        for _ in range(limit // 1024 + 2):
            yield b"x" * 1024
        yield b'", "destination": "y"}'

    chunked = api.client.post("/v1/routes", content=chunks(), headers={**OPERATOR, "content-type": "application/json"})
    assert "content-length" not in chunked.request.headers
    assert_problem(chunked, 413)
    upload_limit = api.resources.settings.max_upload_bytes

    def upload_chunks() -> Iterator[bytes]:
        for _ in range(upload_limit // 65536 + 2):
            yield b"1" * 65536

    assert_problem(api.client.post("/v1/drivers/alice/trajectories", content=upload_chunks(), headers=ALICE), 413)
    assert_problem(api.client.post("/v1/models", content=upload_chunks(), headers=OPERATOR), 413)
    assert_problem(api.client.get("/v1/drivers/alice/preferences", headers=ALICE), 404)  # nothing was stored


def test_readyz_needs_fresh_state_and_a_model(api_factory: Any) -> None:
    api = api_factory(feed=False, stale_after_s=2.0)
    problem = assert_problem(api.client.get("/readyz"), 503)
    assert problem["ready"] is False and any("no live state" in r for r in problem["reasons"])
    api.feed()
    ready = api.client.get("/readyz")
    assert ready.status_code == 200 and ready.json()["ready"] is True
    settings = api.resources.settings
    assert ready.json()["planner"] == {
        "route_choice": settings.route_choice, "k": settings.k, "load_charge_s": settings.load_charge_s, "load_charge_usage": "snapshot",
    }  # fmt: skip
    old = Snapshot.free_flow(api.network, seq=api.resources.live.seq + 1)
    old.wall_time = time.time() - 10.0
    api.feed(old)
    stale = assert_problem(api.client.get("/readyz"), 503)
    assert any("stale" in r for r in stale["reasons"])
    answer = api.client.post("/v1/routes", json=route_body(api), headers=OPERATOR).json()
    assert answer["snapshot"]["stale"] is True and answer["snapshot"]["age_s"] >= 10.0  # still answered, marked stale
    assert api.client.get("/healthz").json() == {"status": "ok"}


def test_metrics_name_every_family(api: Api) -> None:
    api.client.post("/v1/routes", json=route_body(api), headers=OPERATOR)
    first = start_trip(api, "car-metrics")
    wrong = {"edge": wrong_turn(api.network, first["route"]), "speed": 9.0, "timestamp": 1.0}
    assert api.client.post("/v1/vehicles/car-metrics/telemetry", json=wrong, headers=UNBOUND).json()["reason"] == "deviation"
    response = api.client.get("/metrics")
    assert response.status_code == 200 and response.headers["content-type"].startswith("text/plain")
    text = response.text
    for family in ("edgeroute_route_latency_seconds", "edgeroute_model_selections_total", "edgeroute_replans_total",
                   "edgeroute_state_age_seconds", "edgeroute_state_stale", "edgeroute_http_requests_total"):  # fmt: skip
        assert f"# TYPE {family} " in text, family
    # Samples with their values, not the names alone (which the HELP and TYPE lines carry anyway).
    assert metric_sample(text, "edgeroute_route_latency_seconds_count") == 2
    assert metric_sample(text, "edgeroute_route_latency_seconds_bucket", le="+Inf") == 2
    assert metric_sample(text, "edgeroute_model_selections_total", model="generic@1") == 3  # two routes and the re-plan
    assert metric_sample(text, "edgeroute_replans_total", reason="deviation") == 1
    assert metric_sample(text, "edgeroute_http_requests_total", status="200") == 3  # this scrape is counted once it is sent
    assert metric_sample(text, "edgeroute_state_stale") == 0
    assert 0 <= metric_sample(text, "edgeroute_state_age_seconds") < api.resources.settings.stale_after_s


def test_openapi_documents_every_route(api: Api) -> None:
    paths = api.client.get("/openapi.json").json()["paths"]
    for path in ("/v1/routes", "/v1/drivers/{driver_id}/preferences", "/v1/drivers/{driver_id}/trajectories", "/v1/vehicles/{vehicle_id}/telemetry",
                 "/v1/vehicles/{vehicle_id}/events", "/v1/models", "/v1/models/{bundle_id}/activate", "/v1/network", "/readyz"):  # fmt: skip
        assert path in paths, path


def test_an_unknown_bundle_version_is_a_404_problem() -> None:
    from service.errors import UnknownBundleError, status_of

    assert status_of(UnknownBundleError("generic", 7)) == (404, "not-found")


def test_every_error_of_the_three_error_modules_has_its_status_in_the_one_table() -> None:
    import inspect

    import models.errors
    import service.errors
    import simulator_bridge.errors
    from models.errors import EdgerouteError

    listed = [cls for cls, _, _ in service.errors.EDGEROUTE_ERROR_STATUS]
    defined = [
        cls
        for module in (models.errors, simulator_bridge.errors, service.errors)
        for _, cls in inspect.getmembers(module, inspect.isclass)
        if issubclass(cls, EdgerouteError) and cls is not EdgerouteError and cls.__module__ == module.__name__
    ]
    assert len(defined) >= 20 and len(listed) == len(set(listed))
    assert sorted(c.__name__ for c in defined) == sorted(c.__name__ for c in listed)
