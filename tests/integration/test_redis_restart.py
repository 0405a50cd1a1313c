"""Redis killed under a running service, then restarted on its append-only file.

The service (``edgeroute serve`` in a subprocess) keeps answering routes while Redis is gone,
from its last snapshot and marked stale, each within a bounded time; once Redis is back and the
bridge (this test's ``Fleet``, with no vehicles) publishes again, routes are fresh again and use
the driver's profile, and the driver profile and the uploaded bundle are still there.
"""

from __future__ import annotations

import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import pytest
from test_fleet import (
    DRIVER_KEYS,
    OPERATOR,
    VEHICLE_KEY,
    bridge_tick,
    bundle_bytes,
    bundles_for,
    far_apart_pairs,
    serving_env,
)

from simulator_bridge.fleet import Fleet, ServiceProcess
from simulator_bridge.redis_client import connect
from simulator_bridge.scenario import Scenario
from simulator_bridge.simulation import Simulation
from simulator_bridge.state_bus import RedisStateBus
from tests.conftest import PersistentRedis

#: The routes below plan for alice, so they need her key.
VEHICLE = {"X-API-Key": DRIVER_KEYS["alice"]}
PREFERENCE = {"road_type": "straight", "lanes": "one", "complexity": "simple", "traffic": "low"}
STALE_AFTER_S = 2.0
REDIS_TIMEOUT_S = 0.25
#: A route must be answered within this while Redis is down: two store calls (profile, trip),
#: each given up after 2 x redis_timeout_s, plus planning, on a loaded 2-core machine.
ROUTE_BOUND_S = 4 * REDIS_TIMEOUT_S + 1.5


def poll_routes(fleet: Fleet, client: httpx.Client, body: dict[str, Any], until: Callable[[dict[str, Any]], bool], *, within_s: float) -> list[dict[str, Any]]:
    """POST the route while the bridge keeps publishing, until an answer satisfies ``until``.

    Every answer must be a 200 within ROUTE_BOUND_S; returns all answers, the last one satisfying.
    """
    answers: list[dict[str, Any]] = []
    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline:
        bridge_tick(fleet)
        started = time.monotonic()
        response = client.post("/v1/routes", json=body, headers=VEHICLE)
        took = time.monotonic() - started
        assert response.status_code == 200, response.text
        assert took < ROUTE_BOUND_S, f"a route took {took:.2f} s"
        answers.append(response.json())
        if until(answers[-1]):
            return answers
        time.sleep(0.1)  # the bridge publishes about 10 snapshots a second meanwhile
    pytest.fail(f"no route answer met the condition within {within_s} s; last: {answers[-1] if answers else None}")


@pytest.mark.sumo
@pytest.mark.redis
def test_routes_survive_a_redis_restart_stale_then_fresh_and_nothing_is_lost(default_scenario_dir: Path, tmp_path: Path) -> None:
    scenario = Scenario.load(default_scenario_dir)
    network = scenario.network
    redis = PersistentRedis(tmp_path / "redis")
    redis.start()
    namespace = f"restart-{uuid.uuid4().hex[:8]}"
    bus = RedisStateBus(connect(redis.url, socket_timeout=REDIS_TIMEOUT_S, connect_timeout=REDIS_TIMEOUT_S), namespace=namespace)
    env = serving_env(
        default_scenario_dir, bundles_for(network, tmp_path), redis.url, namespace,
        EDGEROUTE_STALE_AFTER_S=str(STALE_AFTER_S), EDGEROUTE_REDIS_TIMEOUT_S=str(REDIS_TIMEOUT_S),
    )  # fmt: skip
    preference_bundle = bundle_bytes(network, tmp_path, bundle_id="dpm-restart", kind="preference", attribute_vector=PREFERENCE)
    source, destination = far_apart_pairs(network, 1)[0]
    body = {"source": source, "destination": destination, "driver_id": "alice", "vehicle_id": "car-r"}
    try:
        with (
            Simulation(scenario, "afternoon") as simulation,
            ServiceProcess(env) as service,
            Fleet(simulation, service.url, VEHICLE_KEY, bus=bus) as fleet,
            httpx.Client(base_url=service.url, timeout=10) as client,
        ):
            service.start(ready_timeout_s=30.0, on_wait=lambda: bridge_tick(fleet))
            put = client.put("/v1/drivers/alice/preferences", json={**PREFERENCE, "priorities": ["road_type"]}, headers=OPERATOR)
            assert put.status_code == 200, put.text
            upload = client.post("/v1/models?activate=true", content=preference_bundle, headers={**OPERATOR, "Content-Type": "application/zip"})
            assert upload.status_code == 201 and upload.json()["active"], upload.text
            before = client.get("/v1/models", headers=OPERATOR).json()
            profile_before = client.get("/v1/drivers/alice/preferences", headers=OPERATOR).json()
            # The watcher of this worker serves the new bundle within a second.
            fresh = poll_routes(fleet, client, body, lambda a: a["model"]["id"] == "dpm-restart", within_s=3.0)[-1]
            assert fresh["snapshot"]["stale"] is False and fresh["trip"]["registered"] is True

            redis.kill()
            killed_at = time.monotonic()
            down = poll_routes(fleet, client, body, lambda a: a["snapshot"]["stale"], within_s=STALE_AFTER_S + 6.0)
            assert fleet.publish_failures > 0  # the bridge could not publish: Redis really was gone
            last = down[-1]
            # Served from the last snapshot the worker had, with the generic model (no profile).
            assert last["snapshot"]["seq"] >= fresh["snapshot"]["seq"] and last["route"]["edges"]
            assert last["model"]["kind"] == "generic" and last["trip"]["registered"] is False
            assert any("profile unavailable" in note for note in last["degraded"]), last["degraded"]
            ready = client.get("/readyz")
            assert ready.status_code == 503 and ready.headers["content-type"].startswith("application/problem+json")
            outage_s = time.monotonic() - killed_at

            redis.start()
            failures = fleet.publish_failures
            # A worker that reconnects within stale_after_s of its last snapshot may answer fresh on
            # that one before the next arrives, so wait for a snapshot published after the restart.
            back = poll_routes(
                fleet, client, body,
                lambda a: not a["snapshot"]["stale"] and a["snapshot"]["seq"] > last["snapshot"]["seq"]
                and a["model"]["id"] == "dpm-restart" and a["trip"]["registered"],
                within_s=15.0,
            )[-1]  # fmt: skip
            assert fleet.publish_failures == failures  # every publish since the restart went through
            assert back["snapshot"]["seq"] > last["snapshot"]["seq"] and back["degraded"] == []
            assert client.get("/readyz").status_code == 200
            assert client.get("/v1/models", headers=OPERATOR).json() == before
            assert client.get("/v1/drivers/alice/preferences", headers=OPERATOR).json() == profile_before
            assert outage_s < STALE_AFTER_S + 6.0
    finally:
        bus.client.close()
        redis.kill()
