"""Schemathesis against a served node, bounded to about a minute: no 5xx, every status and content
type documented (problem+json), 405s that name the allowed methods, responses that match their schemas.

``positive_data_acceptance`` is left out: a schema-valid request may still name a junction that is
not on this network or a vehicle another key holds, which no schema can say, and those get a 4xx.
``/v1/state/events`` is left out: it streams for as long as its client listens, so no call to it
ends (tests/service/test_api_ui.py reads it). ``/readyz`` is left out: the run's own operator calls deactivate and delete models, and a node
without a generic model answers its documented 503 there (tests/service/test_api_routes.py checks it).
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import pytest

from models.snapshot import Snapshot
from service.app import create_app
from test_api_common import LiveServer, OPERATOR_KEY, bundles, default_scenario_dir_settings, network, shipped_dir, store  # noqa: F401

SCHEMATHESIS = Path(sys.executable).with_name("schemathesis")


@pytest.mark.parametrize("store", ["memory"], indirect=True)  # the API, not the stores, is under test
def test_schemathesis_finds_nothing_in_a_bounded_run(default_scenario_dir_settings: Any) -> None:
    if not SCHEMATHESIS.is_file() and shutil.which("schemathesis") is None:
        pytest.fail("schemathesis is not installed: `make test` installs the test extras (pip install -e '.[test]')")
    app = create_app(default_scenario_dir_settings())
    stop = threading.Event()
    with LiveServer(app) as server:
        resources = app.state.resources

        def feed() -> None:  # fresh live state throughout, so that /readyz is 200 as on a running node
            seq = 1
            while not stop.is_set():
                resources.live.publish(Snapshot.free_flow(resources.network, seq=seq, sim_time=46800.0 + seq))
                seq += 1
                stop.wait(1.0)

        feeder = threading.Thread(target=feed, daemon=True)
        feeder.start()
        try:
            run = subprocess.run(
                [str(SCHEMATHESIS if SCHEMATHESIS.is_file() else shutil.which("schemathesis")), "run", f"{server.url}/openapi.json",
                 "--max-examples", "6", "--seed", "1", "--exclude-path", "/readyz", "--exclude-path", "/v1/state/events", "-H", f"Authorization: Bearer {OPERATOR_KEY}",
                 "--checks", "all", "--exclude-checks", "positive_data_acceptance", "--no-color"],
                capture_output=True, text=True, timeout=240,
            )  # fmt: skip
        finally:
            stop.set()
            feeder.join(5)
    # Schemathesis exits 1 on any failure of a check, and names each one in its output.
    assert run.returncode == 0 and "Tested: " in run.stdout, run.stdout[-6000:] + run.stderr[-2000:]
