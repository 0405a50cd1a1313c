"""prometheus-client's multiprocess mode: every worker's counts in one scrape, and its folder's life."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from service.metrics import MULTIPROC_DIR_ENV, multiprocess_dir
from tests.metrics_text import metric_sample, metric_samples

ROOT = Path(__file__).resolve().parents[2]

# One worker: counts what it is told, then prints its pid and, if asked, its /metrics body.
WORKER = """
import json, os, sys
from service.metrics import Metrics
job = json.loads(sys.argv[1])
metrics = Metrics(lambda: 2.5, lambda: True)
for seconds in job["latencies"]:
    metrics.route_answered(seconds)
for model in job["models"]:
    metrics.model_selected(model)
for reason in job["replans"]:
    metrics.replanned(reason)
for status in job["statuses"]:
    metrics.responded(status)
print(json.dumps({"pid": os.getpid(), "body": metrics.render().decode() if job.get("render") else None}))
"""


def run_worker(folder: Path, **job: object) -> dict:
    env = {**os.environ, MULTIPROC_DIR_ENV: str(folder)}
    job = {"latencies": [], "models": [], "replans": [], "statuses": [], **job}
    done = subprocess.run([sys.executable, "-c", WORKER, json.dumps(job)], env=env, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_a_scrape_in_multiprocess_mode_reports_every_workers_series(tmp_path: Path) -> None:
    first = run_worker(tmp_path, latencies=[0.002, 0.004], models=["generic@1", "generic@1"], replans=["deviation"], statuses=[200, 200, 503])
    second = run_worker(tmp_path, latencies=[0.02], models=["generic@1", "dpm-a@1"], statuses=[200])
    scraper = run_worker(tmp_path, render=True)
    text = scraper["body"]
    a, b, me = str(first["pid"]), str(second["pid"]), str(scraper["pid"])
    assert metric_samples(text, "edgeroute_model_selections_total", model="generic@1") == {a: 2.0, b: 1.0}
    assert metric_samples(text, "edgeroute_model_selections_total", model="dpm-a@1") == {b: 1.0}
    assert metric_samples(text, "edgeroute_replans_total", reason="deviation") == {a: 1.0}
    assert metric_samples(text, "edgeroute_http_requests_total", status="200") == {a: 2.0, b: 1.0}
    assert metric_samples(text, "edgeroute_http_requests_total", status="503") == {a: 1.0}
    assert metric_samples(text, "edgeroute_route_latency_seconds_count") == {a: 2.0, b: 1.0, me: 0.0}
    assert metric_samples(text, "edgeroute_route_latency_seconds_bucket", le="0.005") == {a: 2.0, b: 0.0, me: 0.0}
    assert metric_samples(text, "edgeroute_route_latency_seconds_sum")[a] == pytest.approx(0.006)
    # The state gauges are read when scraped: the scraped worker's own.
    assert metric_samples(text, "edgeroute_state_age_seconds") == {me: 2.5}
    assert metric_sample(text, "edgeroute_state_stale") == 1.0


def test_serve_gives_the_workers_a_fresh_folder_and_removes_it(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(MULTIPROC_DIR_ENV, raising=False)
    with multiprocess_dir() as folder:
        assert os.environ[MULTIPROC_DIR_ENV] == str(folder) and folder.is_dir() and not any(folder.iterdir())
        (folder / "counter_123.db").write_bytes(b"")
    assert MULTIPROC_DIR_ENV not in os.environ and not folder.exists()


def test_an_operators_folder_is_kept_but_cleared_of_an_earlier_runs_files(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(MULTIPROC_DIR_ENV, str(tmp_path))
    (tmp_path / "counter_123.db").write_bytes(b"old counts")
    (tmp_path / "notes.txt").write_text("the operator's")
    with multiprocess_dir() as folder:
        assert folder == tmp_path and os.environ[MULTIPROC_DIR_ENV] == str(tmp_path)
        assert sorted(p.name for p in folder.iterdir()) == ["notes.txt"]
    assert os.environ[MULTIPROC_DIR_ENV] == str(tmp_path) and (tmp_path / "notes.txt").is_file()


def test_serve_with_several_workers_runs_them_in_multiprocess_mode(monkeypatch: pytest.MonkeyPatch) -> None:
    import argparse
    import logging

    import uvicorn

    from service.commands.serve import run_serve

    seen: list[tuple[str | None, bool, int]] = []

    def fake_run(app: object, **options: object) -> None:
        folder = os.environ.get(MULTIPROC_DIR_ENV)
        seen.append((folder, bool(folder) and Path(folder).is_dir(), int(options["workers"])))  # type: ignore[call-overload]

    monkeypatch.delenv(MULTIPROC_DIR_ENV, raising=False)
    monkeypatch.setenv("REDIS_URL", "redis://127.0.0.1:1/0")
    monkeypatch.setattr(uvicorn, "run", fake_run)
    monkeypatch.setattr(logging, "basicConfig", lambda **kwargs: None)  # leave this process's logging as it is
    args = argparse.Namespace(host="127.0.0.1", port=8000, workers=3, log_level="warning")
    assert run_serve(args) == 0
    [(folder, existed, workers)] = seen
    assert folder and existed and workers == 3
    assert MULTIPROC_DIR_ENV not in os.environ and not Path(folder).exists()
