"""The real embedded mode, briefly: SUMO runs in a thread of the app and the app serves on its state."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import Settings
from test_api_common import bundles, clean_env, make_settings, network, shipped_dir, store  # noqa: F401  (fixtures)


@pytest.mark.sumo
def test_embedded_mode_serves_routes_on_live_sumo_state(default_scenario_dir: Path, shipped_dir: Path, clean_env: pytest.MonkeyPatch) -> None:
    # Embedded (no Redis) and no keys whatever the environment says: the test relies on both.
    settings = Settings(
        redis_url=None, vehicle_api_keys={}, operator_api_keys=frozenset(),
        scenario_dir=default_scenario_dir, bundles_dir=shipped_dir, bridge=True, bridge_speed=20.0, build_scenario=False,
    )  # fmt: skip
    app = create_app(settings)
    local = ("127.0.0.1", 40001)  # no keys configured: anonymous loopback is an operator
    with TestClient(app, client=local) as client:
        resources = app.state.resources
        deadline = time.monotonic() + 60
        while resources.live.seq < 3:
            bridge = next(b for b in resources.background if type(b).__name__ == "EmbeddedBridge")
            if bridge.failed or time.monotonic() > deadline:
                pytest.fail(f"the embedded bridge published nothing: {bridge.failed or 'timeout'}")
            time.sleep(0.1)
        ready = client.get("/readyz")
        assert ready.status_code == 200, ready.text
        junctions = resources.network.junction_ids
        answer = client.post("/v1/routes", json={"source": junctions[0], "destination": junctions[-1]})
        assert answer.status_code == 200, answer.text
        body = answer.json()
        assert body["snapshot"]["seq"] >= 3 and body["snapshot"]["stale"] is False and body["model"]["id"] == "generic"
    # Shutdown stopped SUMO: the process may start another simulation.
    from simulator_bridge.simulation import Simulation

    assert Simulation._active is None
    assert not bridge.running


@pytest.mark.sumo
def test_a_failed_start_stops_the_state_feed_it_had_started(
    default_scenario_dir: Path, shipped_dir: Path, store: str | None, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Memory: the embedded SUMO bridge and its follower; Redis: the state-bus follower thread."""
    import service.app as app_module
    from simulator_bridge.simulation import Simulation

    started: list[object] = []

    async def seeding_fails(resources: object) -> None:
        started.extend(resources.background)  # type: ignore[attr-defined]
        raise RuntimeError("seeding failed")

    monkeypatch.setattr(app_module, "_seed_bundles", seeding_fails)
    settings = make_settings(default_scenario_dir, shipped_dir, store, bridge=True, bridge_speed=20.0)
    with pytest.raises(RuntimeError, match="seeding failed"):
        with TestClient(create_app(settings)):
            pass
    threads = {b._thread.name: b._thread for b in started if hasattr(b, "_thread")}  # type: ignore[attr-defined]
    assert set(threads) == ({"embedded-state", "embedded-bridge"} if store is None else {"redis-state"})
    assert not [name for name, thread in threads.items() if thread.is_alive()]
    assert Simulation._active is None  # SUMO closed: the process may start another simulation
