"""The operator map in a real browser: Debian's headless chromium driven by Playwright.

Each test serves the app on uvicorn with a stand-in for the bridge (``Feed``: one congested
snapshot published again and again with fresh times) and opens ``/ui``. Without chromium these
tests fail, naming the fix (``make chromium``; ``make test`` runs it); to run the suite without a
browser, deselect them with ``-m 'not browser'``. Playwright is told to use ``/usr/bin/chromium``
and never downloads a browser.
"""

from __future__ import annotations

import dataclasses

import re
import shutil
import threading
import time
from collections.abc import Iterator
from typing import Any
from urllib.parse import urlparse

import httpx
import numpy as np
import pytest

from models.network import RoadNetwork
from models.snapshot import SIGNAL_GREEN, SIGNAL_RED, Snapshot
from service.app import create_app
from test_api_common import ALICE, OPERATOR, OPERATOR_KEY, LiveServer, bundles, default_scenario_dir_settings, network, shipped_dir  # noqa: F401  (fixtures)

pytestmark = pytest.mark.browser


@pytest.fixture
def store() -> None:
    """The memory stores only: the page, not the stores, is under test."""
    return None

STALE_AFTER_S = 1.0


def congested(net: RoadNetwork, seq: int) -> Snapshot:
    """A fixed busy snapshot (the same travel times every time, so routes do not change)."""
    rng = np.random.default_rng(0)
    occupancy = rng.uniform(0, 0.5, net.num_edges)
    speed = net.speed_limit * (1 - occupancy)
    signal = np.where(net.signalised, np.where(np.arange(net.num_edges) % 2 == 0, SIGNAL_GREEN, SIGNAL_RED), -1)
    free = Snapshot.free_flow(net, seq=seq, sim_time=46800.0 + seq)
    return dataclasses.replace(free, occupancy=occupancy, mean_speed=speed, travel_time=net.length / speed, signal_state=signal)


class Feed:
    """Stands in for the bridge: publishes a snapshot every ``period_s`` until stopped."""

    def __init__(self, live: Any, net: RoadNetwork, period_s: float = 0.2) -> None:
        self.live, self.net, self.period_s = live, net, period_s
        self.seq = 0
        self.last_at = time.monotonic()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> "Feed":
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.is_set():
            self.seq += 1
            self.live.publish(congested(self.net, self.seq))
            self.last_at = time.monotonic()
            self._stop.wait(self.period_s)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5)


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    executable = shutil.which("chromium")
    if executable is None:
        pytest.fail("Debian's chromium is not installed: `make chromium` (which `make test` runs) installs it; deselect these tests with -m 'not browser'")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.fail("playwright is not installed: `make test` installs the test extras (pip install -e '.[test]')")
    with sync_playwright() as playwright:
        chromium = playwright.chromium.launch(executable_path=executable, headless=True)
        yield chromium
        chromium.close()


class Node:
    """A served app, its feed, and the network it serves."""

    def __init__(self, url: str, app: Any, feed: Feed) -> None:
        self.url, self.app, self.feed = url, app, feed
        self.network: RoadNetwork = app.state.resources.network


@pytest.fixture
def node(default_scenario_dir_settings: Any) -> Iterator[Node]:
    app = create_app(default_scenario_dir_settings(stale_after_s=STALE_AFTER_S, state_event_interval_s=0.2))
    with LiveServer(app) as server:
        resources = app.state.resources
        feed = Feed(resources.live, resources.network).start()
        try:
            yield Node(server.url, app, feed)
        finally:
            feed.stop()


class MapPage:
    """A page on /ui, with what it did that a test must not see: uncaught errors, calls elsewhere."""

    def __init__(self, browser: Any, node: Node) -> None:
        self.page = browser.new_page(viewport={"width": 1280, "height": 800})
        self.errors: list[str] = []
        self.foreign: list[str] = []
        host = urlparse(node.url).netloc
        self.page.on("pageerror", lambda error: self.errors.append(str(error)))
        self.page.on("request", lambda request: urlparse(request.url).netloc != host and self.foreign.append(request.url))
        self.page.goto(f"{node.url}/ui")
        self.page.wait_for_function("() => { const s = window.edgerouteUI && window.edgerouteUI.stats; return s && s.draws > 0 && s.edgeFrames > 0; }", timeout=15_000)

    def ui(self, expression: str) -> Any:
        return self.page.evaluate(f"() => window.edgerouteUI.{expression}")

    def click_at(self, point: list[float]) -> None:
        sx, sy = self.page.evaluate("p => window.edgerouteUI.project(p)", point)
        box = self.page.locator("#map").bounding_box()
        self.page.mouse.click(box["x"] + sx, box["y"] + sy)

    def route(self) -> dict[str, Any]:
        self.page.wait_for_function("() => { const r = window.edgerouteUI.route; return r && (r.response || r.failed); }", timeout=15_000)
        return self.ui("route")

    def close(self) -> None:
        self.page.close()
        assert not self.errors, f"uncaught errors on the page: {self.errors}"
        assert not self.foreign, f"the page called other origins: {self.foreign}"


@pytest.fixture
def map_page(browser: Any, node: Node) -> Iterator[MapPage]:
    page = MapPage(browser, node)
    yield page
    page.close()


def junction_points(net: RoadNetwork, indices: list[int]) -> list[list[float]]:
    """Junctions in the page's coordinates: lon/lat, or the net's x/y without a geo-reference."""
    xy = net.junction_xy[indices]
    if not net.is_georeferenced:
        return xy.tolist()
    lon, lat = net.xy_to_lonlat(xy[:, 0], xy[:, 1])
    return np.column_stack([lon, lat]).tolist()


# Edges that left paint on the canvas about their first segment's midpoint (within a pixel: a thin
# line on a slant is antialiased to nothing at some pixel centres).
PAINTED_EDGES = """() => {
  const ui = window.edgerouteUI, c = document.getElementById('map'), dpr = window.devicePixelRatio || 1;
  const data = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
  const alpha = (x, y) => (x >= 0 && y >= 0 && x < c.width && y < c.height ? data[(y * c.width + x) * 4 + 3] : 0);
  let painted = 0;
  const { coords, offsets } = ui.network.edges;
  for (let i = 0; i + 1 < offsets.length; i++) {
    const k = 2 * offsets[i];
    const [x0, y0] = ui.project([coords[k], coords[k + 1]]), [x1, y1] = ui.project([coords[k + 2], coords[k + 3]]);
    const px = Math.round((x0 + x1) / 2 * dpr), py = Math.round((y0 + y1) / 2 * dpr);
    let hit = false;
    for (let dx = -1; dx <= 1; dx++) for (let dy = -1; dy <= 1; dy++) hit = hit || alpha(px + dx, py + dy) > 0;
    if (hit) painted++;
  }
  return painted;
}"""


def test_the_page_draws_every_edge_coloured_by_the_live_state(map_page: MapPage, node: Node) -> None:
    stats = map_page.ui("stats")
    assert stats["edges"] == stats["drawnEdges"] == node.network.num_edges
    assert map_page.page.evaluate(PAINTED_EDGES) == node.network.num_edges
    assert map_page.ui("network.edges.ids") == list(node.network.edge_ids)
    assert map_page.page.get_attribute("#state-badge", "data-stale") == "false"
    assert re.fullmatch(r"age \d+\.\d s", map_page.page.inner_text("#state-age"))
    state = map_page.ui("state")
    assert max(state["occupancy_pct"]) >= 40 and SIGNAL_RED in state["signal"]  # the feed's congestion reached the page
    assert map_page.page.locator("#metrics dt").count() >= 5


def test_two_clicks_show_the_route_that_post_v1_routes_gives_for_those_points(map_page: MapPage, node: Node) -> None:
    map_page.page.fill("#api-key", OPERATOR_KEY)
    for point in junction_points(node.network, [0, node.network.num_junctions - 1]):
        map_page.click_at(point)
    shown = map_page.route()
    assert shown.get("response") is not None, map_page.page.inner_text("#route-problem")
    expected = httpx.post(f"{node.url}/v1/routes", json=shown["request"], headers=OPERATOR, timeout=10).json()
    edges = expected["route"]["edges"]
    assert len(edges) > 1
    assert shown["drawnEdges"] == edges
    assert map_page.page.locator("#route-edges li").all_text_contents() == edges
    rows = map_page.page.locator("#candidates tbody tr")
    assert rows.count() == len(expected["candidates"])
    for n, candidate in enumerate(expected["candidates"]):
        cells = rows.nth(n).locator("td").all_inner_texts()
        assert cells[1] == f"{candidate['q_value']:.3f}" and cells[2] == f"{candidate['eta_s']:.1f}" and cells[3] == f"{candidate['route_ideal_time_s']:.1f}"
    model = f"{expected['model']['id']}@{expected['model']['version']}"
    summary = map_page.page.inner_text("#route-summary")
    assert model in summary and "similarity" in summary
    # The metrics panel is read again after a route: its model selections now name the model.
    map_page.page.wait_for_function("m => document.getElementById('metrics').textContent.includes(m)", arg=model, timeout=5_000)


def test_the_stale_badge_turns_on_when_the_bridge_stops_and_off_when_it_is_back(map_page: MapPage, node: Node) -> None:
    badge = "() => document.getElementById('state-badge').dataset.stale"
    node.feed.stop()
    map_page.page.wait_for_function(f"() => ({badge})() === 'true'", timeout=(STALE_AFTER_S + 5) * 1000)
    assert time.monotonic() - node.feed.last_at >= STALE_AFTER_S - 0.05  # stale because the last snapshot aged
    assert map_page.page.inner_text("#state-badge").lower() == "stale"
    assert "old" in map_page.page.inner_text("#state-reason")
    node.feed.start()
    map_page.page.wait_for_function(f"() => ({badge})() === 'false'", timeout=5_000)


def test_a_bad_key_shows_the_problems_detail_not_a_blank_panel(map_page: MapPage, node: Node) -> None:
    bad = "not-a-key-of-this-node-0123456789"
    detail = httpx.get(f"{node.url}/v1/models", headers={"Authorization": f"Bearer {bad}"}).json()["detail"]
    map_page.page.fill("#api-key", bad)
    map_page.page.click("#load-models")
    map_page.page.wait_for_function("d => document.getElementById('models-problem').textContent.includes(d)", arg=detail, timeout=5_000)
    assert detail in map_page.page.inner_text("#models-problem") and "401" in map_page.page.inner_text("#models-problem")
    assert map_page.page.locator("#models").is_hidden()
    for point in junction_points(node.network, [0, node.network.num_junctions - 1]):
        map_page.click_at(point)
    assert map_page.route().get("failed")
    assert detail in map_page.page.inner_text("#route-problem")
    # A vehicle key is a key, but not an operator's: the 403's own detail.
    vehicle_key = ALICE["X-API-Key"]
    forbidden = httpx.get(f"{node.url}/v1/models", headers={"Authorization": f"Bearer {vehicle_key}"}).json()["detail"]
    map_page.page.fill("#api-key", vehicle_key)
    map_page.page.click("#load-models")
    map_page.page.wait_for_function("d => document.getElementById('models-problem').textContent.includes(d)", arg=forbidden, timeout=5_000)
    # The right key clears the problem and lists the shipped model.
    map_page.page.fill("#api-key", OPERATOR_KEY)
    map_page.page.click("#load-models")
    map_page.page.wait_for_selector("#models:not([hidden])")
    assert map_page.page.locator("#models-problem").is_hidden()
    assert "generic@1" in map_page.page.inner_text("#models")
