"""Shared fixtures of the API tests, and tests of the settings and key checks they rely on.

Every API test runs against both store implementations (``store`` is parametrised: the memory
stores, and Redis through the ``redis_url`` fixture, each test in its own namespace). The app runs
without the in-process SUMO bridge; tests feed ``LiveState`` synthetic snapshots instead, so they
stay fast. ``test_api_embedded.py`` starts the real embedded mode once.

A test that needs a part of the app to misbehave (a store that is down or hangs, a planner that
fails) swaps it through FastAPI's dependency overrides, e.g.
``api.app.dependency_overrides[get_trips] = provides(Patched(api.resources.stores.trips, get=hang))``:
the handlers that take that part get the patched one, and the real part stays as it is.
"""

from __future__ import annotations

import io
import json
import os
import socket
import threading
import time
import uuid
import zipfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from fastapi import FastAPI
from fastapi.testclient import TestClient

from models.bundle import BundleManifest, TrainingSummary, save_bundle
from models.features import feature_spec
from models.network import RoadNetwork
from models.qnet import QNetConfig, RouteQNetwork
from models.snapshot import Snapshot
from service.app import create_app
from service.deps import KeyRing
from service.settings import Settings

OPERATOR_KEY = "operator-key-0123456789abcdef"
ALICE_KEY = "vehicle-key-alice-0123456789"
UNBOUND_KEY = "vehicle-key-unbound-012345678"
OPERATOR = {"Authorization": f"Bearer {OPERATOR_KEY}"}
ALICE = {"X-API-Key": ALICE_KEY}
UNBOUND = {"Authorization": f"Bearer {UNBOUND_KEY}"}

ARCH = QNetConfig(hidden_size=8, num_layers=1, head_hidden=8)
PREFERENCE_A = {"road_type": "straight", "lanes": "one", "complexity": "simple", "traffic": "low"}


def network_of(scenario_dir: Path) -> RoadNetwork:
    from simulator_bridge.scenario import Scenario

    return Scenario.load(scenario_dir).network


def bundle_bytes(
    fingerprint: str,
    *,
    bundle_id: str = "generic",
    version: int = 1,
    kind: str = "generic",
    attribute_vector: dict[str, str] | None = None,
    seed: int = 0,
    tmp: Path,
) -> bytes:
    """A valid (untrained) bundle for a network, made by ``save_bundle``."""
    manifest = BundleManifest(
        format_version=1,
        id=bundle_id,
        version=version,
        kind=kind,  # type: ignore[arg-type]
        attribute_vector=attribute_vector,
        priorities=("road_type",) if attribute_vector else (),
        reward_weights={"satisfaction": 0.5, "time": 0.3, "flow": 0.2} if kind == "preference" else {"satisfaction": 0.0, "time": 0.7, "flow": 0.3},
        k=4,
        architecture=ARCH.to_dict(),
        feature_spec=feature_spec(),
        network_fingerprint=fingerprint,
        training=TrainingSummary(episodes=1, best_eval_reward=0.0, seed=seed, date=datetime(2026, 1, 1, tzinfo=timezone.utc)),
    )
    torch.manual_seed(seed)
    path = save_bundle(tmp / f"{bundle_id}-{version}.bundle", manifest, RouteQNetwork(ARCH).state_dict())
    return path.read_bytes()


def replace_member(archive: bytes, name: str, data: bytes) -> bytes:
    """The archive with one member's bytes replaced (for malicious-bundle tests)."""
    out = io.BytesIO()
    with zipfile.ZipFile(io.BytesIO(archive)) as src, zipfile.ZipFile(out, "w") as dst:
        for info in src.infolist():
            dst.writestr(info.filename, data if info.filename == name else src.read(info.filename))
    return out.getvalue()


@dataclass
class Bundles:
    generic_v1: bytes
    generic_v2: bytes
    preference_a: bytes
    other_network: bytes


@pytest.fixture(scope="session")
def network(default_scenario_dir: Path) -> RoadNetwork:
    return network_of(default_scenario_dir)


@pytest.fixture(scope="session")
def bundles(network: RoadNetwork, tmp_path_factory: pytest.TempPathFactory) -> Bundles:
    tmp = tmp_path_factory.mktemp("bundles")
    return Bundles(
        generic_v1=bundle_bytes(network.fingerprint, tmp=tmp),
        generic_v2=bundle_bytes(network.fingerprint, version=2, seed=1, tmp=tmp),
        preference_a=bundle_bytes(network.fingerprint, bundle_id="dpm-a", kind="preference", attribute_vector=PREFERENCE_A, seed=2, tmp=tmp),
        other_network=bundle_bytes("ef" * 32, bundle_id="foreign", tmp=tmp),
    )


@pytest.fixture(scope="session")
def shipped_dir(bundles: Bundles, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A bundles folder as shipped: the generic bundle only."""
    folder = tmp_path_factory.mktemp("shipped")
    (folder / "generic.bundle").write_bytes(bundles.generic_v1)
    return folder


@pytest.fixture(params=["memory", "redis"])
def store(request: pytest.FixtureRequest) -> str | None:
    """None for the memory stores, else the URL of the session's redis-server."""
    if request.param == "memory":
        return None
    return request.getfixturevalue("redis_url")


def make_settings(scenario_dir: Path, bundles_dir: Path, redis_url: str | None, **changes: Any) -> Settings:
    fields: dict[str, Any] = dict(
        redis_url=redis_url,
        scenario_dir=scenario_dir,
        bundles_dir=bundles_dir,
        bridge=False,
        build_scenario=False,
        vehicle_api_keys={ALICE_KEY: "alice", UNBOUND_KEY: ""},
        operator_api_keys=frozenset({OPERATOR_KEY}),
        state_namespace=f"t{uuid.uuid4().hex[:12]}",
        redis_timeout_s=0.5,
        max_body_bytes=16 * 1024,
        max_upload_bytes=2 * 1024 * 1024,
        async_upload_bytes=256 * 1024,
        replan_cooldown_s=0.0,
    )
    fields.update(changes)
    return Settings(**fields)


class Patched:
    """A part of the app (a store, the planner, the watcher) with some attributes replaced; every
    other attribute is the real part's. Served to the handlers with ``provides``."""

    def __init__(self, part: Any, /, **replaced: Any) -> None:
        self._part = part
        self._replaced = replaced

    def __getattr__(self, name: str) -> Any:
        replaced = self.__dict__["_replaced"]
        if name in replaced:
            return replaced[name]
        return getattr(self.__dict__["_part"], name)


def provides(part: Any) -> Callable[[], Any]:
    """A dependency that hands out ``part``: the value for ``app.dependency_overrides[get_x]``."""

    async def provide() -> Any:
        return part

    return provide


class Api:
    """A running app (lifespan entered) with helpers to feed it state."""

    def __init__(self, client: TestClient) -> None:
        self.client = client

    @property
    def app(self) -> FastAPI:
        return self.client.app  # type: ignore[return-value]

    @property
    def resources(self) -> Any:
        return self.client.app.state.resources  # type: ignore[attr-defined]

    @property
    def network(self) -> RoadNetwork:
        return self.resources.network

    def feed(self, snapshot: Snapshot | None = None, *, seq: int | None = None) -> Snapshot:
        """Publish a fresh free-flow snapshot (or the given one) to the live state."""
        if snapshot is None:
            snapshot = Snapshot.free_flow(self.network, seq=(self.resources.live.seq + 1) if seq is None else seq, sim_time=46800.0)
        assert self.resources.live.publish(snapshot)
        return snapshot

    def junctions(self) -> list[str]:
        return list(self.network.junction_ids)

    def wait_for(self, predicate: Any, timeout: float = 3.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return
            time.sleep(0.02)
        pytest.fail("condition not reached within the timeout")


@pytest.fixture
def api_factory(default_scenario_dir: Path, shipped_dir: Path, store: str | None) -> Iterator[Any]:
    """Start apps with this test's store; each is stopped at the end of the test."""
    stack: list[TestClient] = []

    def start(*, bundles_dir: Path | None = None, feed: bool = True, **changes: Any) -> Api:
        settings = make_settings(default_scenario_dir, bundles_dir or shipped_dir, store, **changes)
        client = TestClient(create_app(settings), raise_server_exceptions=False)
        client.__enter__()
        stack.append(client)
        api = Api(client)
        if feed:
            api.feed()
        return api

    yield start
    for client in reversed(stack):
        stop_client(client)


#: Longest wait for an app's shutdown; the app bounds each of its own steps well below it.
CLIENT_EXIT_TIMEOUT_S = 60.0


def pending_tasks_report() -> str:
    """Every unfinished asyncio task of every open event loop, with its stack (for a hung shutdown)."""
    import asyncio
    import gc

    lines: list[str] = []
    for loop in [o for o in gc.get_objects() if isinstance(o, asyncio.AbstractEventLoop)]:
        if loop.is_closed():
            continue
        for task in asyncio.all_tasks(loop):
            out = io.StringIO()
            task.print_stack(file=out)
            lines.append(f"{task!r}\n{out.getvalue()}")
    return "\n".join(lines) or "no unfinished tasks"


def stop_client(client: TestClient) -> None:
    """Leave the app's lifespan; a shutdown that does not end fails the test with the tasks it waits on."""
    done = threading.Event()
    failure: list[BaseException] = []

    def leave() -> None:
        try:
            client.__exit__(None, None, None)
        except BaseException as exc:  # handed to the test's thread below
            failure.append(exc)
        finally:
            done.set()

    threading.Thread(target=leave, name="client-exit", daemon=True).start()
    if not done.wait(CLIENT_EXIT_TIMEOUT_S):
        pytest.fail(f"the app did not shut down within {CLIENT_EXIT_TIMEOUT_S:g} s; unfinished tasks:\n{pending_tasks_report()}")
    if failure:
        raise failure[0]


@pytest.fixture
def default_scenario_dir_settings(default_scenario_dir: Path, shipped_dir: Path, store: str | None) -> Any:
    """Make this test's settings (for apps that a test serves itself, e.g. on uvicorn)."""

    def make(**changes: Any) -> Settings:
        return make_settings(default_scenario_dir, shipped_dir, store, **changes)

    return make


@pytest.fixture
def api(api_factory: Any) -> Api:
    """An app with the shipped generic bundle active and fresh free-flow state."""
    return api_factory()


def assert_problem(response: Any, status: int) -> dict[str, Any]:
    """The response is an RFC 9457 problem with this status and no traceback."""
    assert response.status_code == status, response.text
    assert response.headers["content-type"].startswith("application/problem+json"), response.headers["content-type"]
    body = response.json()
    assert body["status"] == status
    assert body["type"].startswith("/problems/") and body["title"] and body["detail"]
    assert "Traceback" not in response.text
    return body


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LiveServer:
    """uvicorn serving an app on a free loopback port in a thread (for SSE and real HTTP)."""

    def __init__(self, app: Any) -> None:
        import uvicorn

        self.port = free_port()
        self.server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=self.port, log_level="warning", lifespan="on"))
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def __enter__(self) -> "LiveServer":
        self.thread.start()
        deadline = time.monotonic() + 15
        while not self.server.started:
            if time.monotonic() > deadline or not self.thread.is_alive():
                pytest.fail("uvicorn did not start within 15 s")
            time.sleep(0.02)
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.should_exit = True
        self.thread.join(15)


def route_body(api: Api, **changes: Any) -> dict[str, Any]:
    junctions = api.junctions()
    body: dict[str, Any] = {"source": junctions[0], "destination": junctions[-1]}
    body.update(changes)
    return body


def start_trip(api: Api, vehicle_id: str, headers: dict[str, str] = UNBOUND) -> dict[str, Any]:
    response = api.client.post("/v1/routes", json=route_body(api, vehicle_id=vehicle_id), headers=headers)
    assert response.status_code == 200, response.text
    return response.json()


def wrong_turn(net: RoadNetwork, route: dict[str, Any]) -> str:
    """An edge leaving the route's second junction that the route does not take, and not a U-turn."""
    junction = net.junction(route["junctions"][1])
    for edge in np.flatnonzero(net.edge_from == junction).tolist():
        edge_id = net.edge_ids[edge]
        if edge_id not in route["edges"] and net.junction_ids[net.edge_to[edge]] != route["junctions"][0]:
            return edge_id
    raise AssertionError("the route's second junction has no side road; pick another route")


def jsonl(rows: list[dict[str, Any]]) -> bytes:
    return "\n".join(json.dumps(r) for r in rows).encode()


# ---- settings and keys -----------------------------------------------------------------------


@pytest.fixture
def clean_env(monkeypatch: pytest.MonkeyPatch) -> pytest.MonkeyPatch:
    """No service setting from the environment the tests run in (a developer's REDIS_URL or keys)."""
    for name in list(os.environ):
        if name.startswith("EDGEROUTE_") or name == "REDIS_URL":
            monkeypatch.delenv(name)
    return monkeypatch


def test_settings_parse_comma_separated_keys_and_bindings(clean_env: pytest.MonkeyPatch) -> None:
    monkeypatch = clean_env
    monkeypatch.setenv("EDGEROUTE_VEHICLE_KEYS", f"{ALICE_KEY}=alice, {UNBOUND_KEY}")
    monkeypatch.setenv("EDGEROUTE_OPERATOR_KEYS", OPERATOR_KEY)
    monkeypatch.setenv("REDIS_URL", "")
    settings = Settings()
    assert settings.vehicle_api_keys == {ALICE_KEY: "alice", UNBOUND_KEY: ""}
    assert settings.operator_api_keys == {OPERATOR_KEY}
    assert settings.embedded and settings.keys_configured


def test_the_http_parser_and_loop_default_to_uvicorns_choice_and_refuse_unknown_names(clean_env: pytest.MonkeyPatch) -> None:
    assert (Settings().http, Settings().loop) == ("auto", "auto")
    clean_env.setenv("EDGEROUTE_HTTP", "h11")
    clean_env.setenv("EDGEROUTE_LOOP", "asyncio")
    assert (Settings().http, Settings().loop) == ("h11", "asyncio")
    clean_env.setenv("EDGEROUTE_HTTP", "fast")
    with pytest.raises(ValueError, match="httptools"):
        Settings()


def test_each_tuning_default_has_one_value_for_the_service_and_the_modules() -> None:
    import inspect

    from service import planner, replan

    fields = Settings.model_fields
    threshold, margin = fields["similarity_threshold"].default, fields["replan_eta_margin"].default
    assert planner.DEFAULT_SIMILARITY_THRESHOLD == threshold
    for method in (planner.ModelSet.select, planner.Planner.plan, planner.Planner.plan_from_edge):
        assert inspect.signature(method).parameters["threshold"].default == threshold, method.__qualname__
    assert replan.DEFAULT_ETA_MARGIN == margin
    assert inspect.signature(replan.eta_degraded).parameters["margin"].default == margin


def test_settings_refuse_short_keys_and_keys_in_both_roles(clean_env: pytest.MonkeyPatch) -> None:
    with pytest.raises(ValueError, match="too short"):
        Settings(operator_api_keys=frozenset({"short"}))
    with pytest.raises(ValueError, match="both"):
        Settings(operator_api_keys=frozenset({OPERATOR_KEY}), vehicle_api_keys={OPERATOR_KEY: ""})


def test_key_ring_identifies_each_key_and_nothing_else(clean_env: pytest.MonkeyPatch) -> None:
    ring = KeyRing(Settings(vehicle_api_keys={ALICE_KEY: "alice", UNBOUND_KEY: ""}, operator_api_keys=frozenset({OPERATOR_KEY})))
    alice, unbound, operator = ring.identify(ALICE_KEY), ring.identify(UNBOUND_KEY), ring.identify(OPERATOR_KEY)
    assert alice is not None and alice.role == "vehicle" and alice.driver_id == "alice"
    assert alice.may_access_driver("alice") and not alice.may_access_driver("bob")
    assert unbound is not None and unbound.driver_id is None and not unbound.may_access_driver("alice")
    assert operator is not None and operator.is_operator and operator.may_access_driver("anyone")
    assert ring.identify(OPERATOR_KEY + "x") is None and ring.identify("") is None
    assert not ring.open_on_loopback  # keys configured: no anonymous access anywhere
    assert KeyRing(Settings(redis_url=None)).open_on_loopback  # no key in the (cleaned) environment either
