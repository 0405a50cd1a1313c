"""What the operator map reads: the page and its files, the network's edges, the live-state stream,
and what-if preference vectors on POST /v1/routes. The page itself runs in test_ui_browser.py."""

from __future__ import annotations

import dataclasses

import json
import re
import signal
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from models.snapshot import SIGNAL_RED, Snapshot
from service.app import create_app
from service.routers.ui import WEB_DIR
from test_api_common import ALICE, OPERATOR, PREFERENCE_A, Api, LiveServer, api, api_factory, assert_problem, bundles, default_scenario_dir_settings, network, route_body, shipped_dir  # noqa: F401  (fixtures)



@pytest.fixture
def store() -> None:
    """The memory stores only: the API, not the stores, is under test."""
    return None


def test_the_page_and_its_files_come_from_this_node_only(api: Api) -> None:
    page = api.client.get("/ui")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert "default-src 'self'" in page.headers["content-security-policy"]
    linked = re.findall(r'(?:src|href)="([^"]+)"', page.text)
    assert sorted(linked) == ["ui/static/ui.css", "ui/static/ui.js", "v1/network?edges=true"]  # the last preloaded
    for path, kind in (("ui/static/ui.js", "javascript"), ("ui/static/ui.css", "text/css")):
        served = api.client.get(f"/{path}")
        assert served.status_code == 200 and kind in served.headers["content-type"], path
    for file in WEB_DIR.iterdir():  # no CDN, no tiles: nothing names another origin
        assert not re.search(r"(https?:)?//[a-z0-9.-]+\.[a-z]{2,}", file.read_text()), file.name
    assert_problem(api.client.get("/ui/static/missing.js"), 404)


def test_the_network_lists_every_edge_in_order_with_its_shape(api: Api) -> None:
    body = api.client.get("/v1/network", params={"edges": "true"}).json()
    net, edges = api.network, body["edges"]
    assert edges["ids"] == list(net.edge_ids) and edges["lanes"] == net.lanes.tolist()
    assert edges["signalised"] == net.signalised.tolist() and len(edges["speed_limit"]) == len(edges["length_m"]) == net.num_edges
    assert edges["crs"] == ("lonlat" if net.is_georeferenced else "xy")
    offsets = np.array(edges["offsets"])
    assert offsets[0] == 0 and len(offsets) == net.num_edges + 1 and (np.diff(offsets) >= 2).all()
    points = np.array(edges["coords"]).reshape(-1, 2)
    assert len(points) == offsets[-1]
    first = net.edge_shapes[0]
    if net.is_georeferenced:
        lon, lat = net.xy_to_lonlat(first[:, 0], first[:, 1])
        assert np.allclose(points[: len(first)], np.column_stack([lon, lat]), atol=2e-6)
        lon0, lat0, lon1, lat1 = body["bounds_lonlat"]
        margin = 0.01  # shapes may reach a little past the outermost junctions
        assert (points[:, 0] > lon0 - margin).all() and (points[:, 0] < lon1 + margin).all()
        assert (points[:, 1] > lat0 - margin).all() and (points[:, 1] < lat1 + margin).all()
    else:
        assert np.allclose(points[: len(first)], first, atol=0.01)
    assert api.client.get("/v1/network").json().get("edges") is None


def _frames(url: str, count: int, timeout: float = 10.0) -> list[dict[str, Any]]:
    frames: list[dict[str, Any]] = []
    with httpx.stream("GET", f"{url}/v1/state/events", timeout=timeout) as response:
        assert response.status_code == 200 and response.headers["content-type"].startswith("text/event-stream")
        event = None
        for line in response.iter_lines():
            if line.startswith("event: "):
                event = line.removeprefix("event: ")
            elif line.startswith("data: ") and event == "state":
                frames.append(json.loads(line.removeprefix("data: ")))
                if len(frames) == count:
                    break
    return frames


def test_the_state_stream_sends_edges_when_new_and_turns_stale_when_the_feed_stops(default_scenario_dir_settings: Any) -> None:
    app = create_app(default_scenario_dir_settings(stale_after_s=0.5, state_event_interval_s=0.1))
    with LiveServer(app) as server:
        live, net = app.state.resources.live, app.state.resources.network
        free = Snapshot.free_flow(net, seq=7, sim_time=46800.0)
        occupancy = np.linspace(0, 0.5, net.num_edges)
        signal = np.where(net.signalised, SIGNAL_RED, -1)
        assert live.publish(dataclasses.replace(free, occupancy=occupancy, mean_speed=net.speed_limit / 2, signal_state=signal))
        first, second = _frames(server.url, 2)
        assert first["seq"] == 7 and not first["stale"] and first["live"] and first["reason"] is None
        assert len(first["occupancy_pct"]) == len(first["speed_pct"]) == len(first["signal"]) == net.num_edges
        assert first["occupancy_pct"][0] == 0 and first["occupancy_pct"][-1] == 50
        assert set(first["speed_pct"]) == {50} and first["signal"] == signal.tolist()
        assert "occupancy_pct" not in second  # the same snapshot: only its age and flag
        time.sleep(0.7)  # nothing published since: the state is older than stale_after_s
        (stale,) = _frames(server.url, 1)
        assert stale["stale"] and "old" in stale["reason"]


def test_state_streams_beyond_the_workers_cap_are_refused(api: Api, monkeypatch: pytest.MonkeyPatch) -> None:
    from service.routers import ops

    monkeypatch.setattr(ops, "MAX_STATE_STREAMS", 0)
    refused = api.client.get("/v1/state/events")
    assert_problem(refused, 503)
    assert refused.headers["Retry-After"] == "5" and "live-state streams" in refused.json()["detail"]


def test_an_operator_plans_with_a_what_if_vector_and_no_one_else_does(api_factory: Any, bundles: Any) -> None:
    api: Api = api_factory()
    assert api.client.post("/v1/models?activate=true", content=bundles.preference_a, headers=OPERATOR).status_code == 201
    vector = {**PREFERENCE_A, "priorities": ["road_type"]}
    answer = api.client.post("/v1/routes", json=route_body(api, preferences=vector), headers=OPERATOR)
    assert answer.status_code == 200, answer.text
    assert answer.json()["model"]["id"] == "dpm-a" and answer.json()["model"]["similarity"] == pytest.approx(1.0)
    mismatch = {"road_type": "curved", "lanes": "three", "complexity": "complex", "traffic": "high"}
    assert api.client.post("/v1/routes", json=route_body(api, preferences=mismatch), headers=OPERATOR).json()["model"]["id"] == "generic"
    assert_problem(api.client.post("/v1/routes", json=route_body(api, preferences=vector), headers=ALICE), 403)
    for extra in ({"driver_id": "alice"}, {"vehicle_id": "car-w"}):
        assert_problem(api.client.post("/v1/routes", json=route_body(api, preferences=vector, **extra), headers=OPERATOR), 422)
    twice = {**vector, "priorities": ["lanes", "lanes"]}
    assert_problem(api.client.post("/v1/routes", json=route_body(api, preferences=twice), headers=OPERATOR), 422)


def test_serve_stops_within_its_grace_while_a_state_stream_is_open(default_scenario_dir: Path, shipped_dir: Path) -> None:
    """A page left open must not keep ``edgeroute serve`` from stopping: its stream is cut after the grace."""
    from simulator_bridge.fleet import ServiceProcess

    env = {
        "EDGEROUTE_SCENARIO_DIR": str(default_scenario_dir), "EDGEROUTE_BUNDLES_DIR": str(shipped_dir), "EDGEROUTE_BRIDGE": "false",
        "EDGEROUTE_BUILD_SCENARIO": "false", "EDGEROUTE_SHUTDOWN_GRACE_S": "1", "REDIS_URL": "",
    }  # fmt: skip
    with ServiceProcess(env, log_level="info") as node:
        node.start(ready_timeout_s=120.0, ready_path="/healthz")
        assert _frames(node.url, 1)[0]["live"] is False
        with httpx.stream("GET", f"{node.url}/v1/state/events", timeout=10) as open_stream:
            next(open_stream.iter_lines())
            assert node.process is not None
            node.process.terminate()
            started = time.monotonic()
            code = node.process.wait(timeout=20)
        # uvicorn ends by raising the signal it caught again, after a clean shutdown: -15 is its normal exit.
        assert code in (0, -signal.SIGTERM) and time.monotonic() - started < 15, node.output()
        assert "Application shutdown complete" in node.output()
