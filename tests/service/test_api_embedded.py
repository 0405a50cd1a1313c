"""The real embedded mode, briefly: SUMO runs in a supervised child process of the app and the app
serves on its state, through a crash and a hang of SUMO."""

from __future__ import annotations

import os
import signal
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
        bridge = resources.bridge
        while resources.live.seq < 3:
            if time.monotonic() > deadline:
                pytest.fail(f"the embedded bridge published nothing: {bridge.status}")
            time.sleep(0.1)
        assert bridge.child.pid != os.getpid()  # SUMO runs in a process of its own
        ready = client.get("/readyz")
        assert ready.status_code == 200, ready.text
        junctions = resources.network.junction_ids
        answer = client.post("/v1/routes", json={"source": junctions[0], "destination": junctions[-1]})
        assert answer.status_code == 200, answer.text
        body = answer.json()
        assert body["snapshot"]["seq"] >= 3 and body["snapshot"]["stale"] is False and body["model"]["id"] == "generic"
    # Shutdown stopped SUMO's process and its supervisor.
    assert not bridge.child.is_alive() and not bridge._thread.is_alive()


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
    assert set(threads) == ({"embedded-state", "bridge-supervisor"} if store is None else {"redis-state"})
    assert not [name for name, thread in threads.items() if thread.is_alive()]
    children = [b.child for b in started if getattr(b, "child", None) is not None]  # type: ignore[attr-defined]
    assert not [c for c in children if c.is_alive()]  # SUMO's process is gone too
    assert Simulation._active is None  # and SUMO never ran in this process


@pytest.mark.sumo
def test_a_sumo_crash_or_hang_delays_no_request_and_the_bridge_comes_back(
    default_scenario_dir: Path, shipped_dir: Path, clean_env: pytest.MonkeyPatch
) -> None:
    settings = Settings(
        redis_url=None, vehicle_api_keys={}, operator_api_keys=frozenset(), stale_after_s=2.0,
        scenario_dir=default_scenario_dir, bundles_dir=shipped_dir, bridge=True, bridge_speed=20.0, build_scenario=False,
    )  # fmt: skip
    app = create_app(settings)
    with TestClient(app, client=("127.0.0.1", 40002)) as client:
        resources = app.state.resources
        bridge = resources.bridge
        bridge.hang_after_s = 2.0
        junctions = resources.network.junction_ids
        body = {"source": junctions[0], "destination": junctions[-1]}

        def wait_for_seq_above(seq: int, within_s: float) -> None:
            deadline = time.monotonic() + within_s
            while resources.live.seq <= seq:
                started = time.monotonic()
                answer = client.post("/v1/routes", json=body)
                assert answer.status_code == 200, answer.text
                assert time.monotonic() - started < 1.0  # SUMO's trouble is not the request's
                if time.monotonic() > deadline:
                    pytest.fail(f"the bridge did not come back within {within_s} s: {bridge.status}")
                time.sleep(0.05)

        wait_for_seq_above(2, 60)
        for fault, signum in (("crash", signal.SIGKILL), ("hang", signal.SIGSTOP)):
            child, seq = bridge.child, resources.live.seq
            os.kill(child.pid, signum)  # SIGKILL: a segfault's end; SIGSTOP: SUMO stuck in a step
            deadline = time.monotonic() + 20
            while bridge.child is child and time.monotonic() < deadline:
                assert client.post("/v1/routes", json=body).status_code == 200
                time.sleep(0.05)
            assert bridge.child is not child, f"the {fault} was not noticed"
            ready = client.get("/readyz")
            if ready.status_code == 503:  # while it restarts, /readyz says why
                assert any("bridge" in r for r in ready.json()["reasons"]), ready.json()
            wait_for_seq_above(seq, 60)  # a new SUMO publishes newer snapshots
        assert bridge.restarts == 2
        assert client.get("/readyz").status_code == 200


def test_a_slow_bridge_is_not_taken_for_a_hung_one(tmp_path: Path) -> None:
    from service.bridge_process import SupervisedBridge

    assert SupervisedBridge(tmp_path, "morning", None, speed=20.0).hang_limit_s == 10.0
    assert SupervisedBridge(tmp_path, "morning", None, speed=0.05).hang_limit_s == 60.0  # a snapshot every 20 s
