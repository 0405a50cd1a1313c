"""``edgeroute serve --workers 2`` on Redis: one scrape of either worker reports both workers' counts."""

from __future__ import annotations

import time
import uuid
from pathlib import Path

import httpx
import pytest

from simulator_bridge.fleet import ServiceProcess, edge_node_env
from tests.metrics_text import metric_samples

OPERATOR_KEY = "metrics-operator-key-0123456789"
VEHICLE_KEY = "metrics-vehicle-key-0123456789"


def scrape(url: str) -> str:
    # A connection of its own each time, so the workers take turns answering.
    response = httpx.get(f"{url}/metrics", timeout=10.0)
    assert response.status_code == 200, response.text
    return response.text


def answered(text: str) -> float:
    return sum(metric_samples(text, "edgeroute_http_requests_total", status="200").values())


@pytest.mark.redis
def test_two_workers_count_into_one_scrape(default_scenario_dir: Path, redis_url: str, tmp_path: Path) -> None:
    folder = tmp_path / "metrics"  # the operator's folder: serve clears it, the workers write there
    folder.mkdir()
    (folder / "counter_1.db").write_bytes(b"an earlier run's counts")
    env = edge_node_env(
        default_scenario_dir, tmp_path / "no-bundles", redis_url, f"metrics-{uuid.uuid4().hex[:8]}",
        vehicle_key=VEHICLE_KEY, operator_key=OPERATOR_KEY, PROMETHEUS_MULTIPROC_DIR=str(folder),
    )  # fmt: skip
    with ServiceProcess(env, workers=2) as service:
        service.start(ready_timeout_s=90.0, ready_path="/healthz")
        # Each worker's histogram series exists from its start: both are up once a scrape shows two.
        deadline = time.monotonic() + 90.0
        while len(metric_samples(text := scrape(service.url), "edgeroute_route_latency_seconds_count")) < 2:
            assert time.monotonic() < deadline, f"one worker only, after 90 s:\n{text}\n{service.output()}"
            time.sleep(0.5)
        assert len(metric_samples(text, "edgeroute_route_latency_seconds_count")) == 2
        before = answered(scrape(service.url))
        for _ in range(20):
            assert httpx.get(f"{service.url}/v1/network", timeout=10.0).status_code == 200
        after = scrape(service.url)
        # Whichever worker answered each request and the scrapes, every answer is in the sum:
        # the 20 requests and the scrape that read ``before`` (a scrape is counted once sent).
        assert answered(after) - before == 21
        assert not (folder / "counter_1.db").exists() and len(list(folder.glob("histogram_*.db"))) == 2
