"""Prometheus metrics of the routing API, kept by prometheus-client.

Families:

* ``edgeroute_route_latency_seconds`` (histogram): time to answer ``POST /v1/routes``;
* ``edgeroute_model_selections_total{model}`` (counter): routes served per model ``id@version``;
* ``edgeroute_replans_total{reason}`` (counter): pushed re-plans per trigger;
* ``edgeroute_state_age_seconds`` (gauge) and ``edgeroute_state_stale`` (0/1): live state freshness;
* ``edgeroute_http_requests_total{status}`` (counter).

Every series has a ``worker`` label (the process id), so series of several workers never merge.
With ``PROMETHEUS_MULTIPROC_DIR`` set before the process starts (``edgeroute serve --workers N``
sets it), counters and the histogram are kept in files there, in the client's multiprocess mode,
and a scrape of any worker reports the series of every worker. The state gauges are read at
scrape time and are always the scraped worker's own.
"""

from __future__ import annotations

import contextlib
import math
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

from prometheus_client import CollectorRegistry, Counter, Histogram, generate_latest
from prometheus_client.core import GaugeMetricFamily, Metric
from prometheus_client.metrics import disable_created_metrics
from prometheus_client.multiprocess import MultiProcessCollector
from prometheus_client.registry import Collector

#: The environment variable of the client's multiprocess mode: the folder its files go in.
MULTIPROC_DIR_ENV = "PROMETHEUS_MULTIPROC_DIR"

#: Media type of the /metrics body (the text format 0.0.4).
CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"

#: Upper bounds of the route latency buckets, seconds: dense around the latency goals.
ROUTE_LATENCY_BUCKETS: tuple[float, ...] = (0.001, 0.0025, 0.005, 0.0075, 0.01, 0.015, 0.02, 0.03, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5)

# The families are the ones listed above; the client's extra ``*_created`` series are not among them.
disable_created_metrics()


class _StateCollector(Collector):
    """The live-state gauges of this worker, read when scraped so that they are never out of date."""

    def __init__(self, worker: str, state_age: Callable[[], float | None], state_stale: Callable[[], bool]) -> None:
        self._worker = worker
        self._state_age = state_age
        self._state_stale = state_stale

    def collect(self) -> Iterator[Metric]:
        age = self._state_age()
        age_family = GaugeMetricFamily(
            "edgeroute_state_age_seconds",
            "Wall seconds since the live-state snapshot in use was taken (NaN: none yet).",
            labels=["worker"],
        )
        age_family.add_metric([self._worker], math.nan if age is None else age)
        stale_family = GaugeMetricFamily("edgeroute_state_stale", "1 while routes are planned on stale or free-flow state.", labels=["worker"])
        stale_family.add_metric([self._worker], 1.0 if self._state_stale() else 0.0)
        yield age_family
        yield stale_family


class Metrics:
    """This worker's metrics; ``render`` produces the /metrics body.

    Each instance has a registry of its own, so the apps that tests build in one process count
    apart; in multiprocess mode the body comes from the files of every worker instead.
    """

    def __init__(self, state_age: Callable[[], float | None], state_stale: Callable[[], bool]) -> None:
        self.worker = str(os.getpid())
        own = CollectorRegistry(auto_describe=True)
        self._route_latency = Histogram(
            "edgeroute_route_latency_seconds", "Time to answer POST /v1/routes.", ["worker"], buckets=ROUTE_LATENCY_BUCKETS, registry=own
        ).labels(self.worker)
        self._model_selections = Counter("edgeroute_model_selections", "Routes served, per model id@version.", ["worker", "model"], registry=own)
        self._replans = Counter("edgeroute_replans", "Re-plans pushed to vehicles, per trigger.", ["worker", "reason"], registry=own)
        self._http_requests = Counter("edgeroute_http_requests", "HTTP responses, per status code.", ["worker", "status"], registry=own)
        self.multiproc_dir = os.environ.get(MULTIPROC_DIR_ENV) or None
        if self.multiproc_dir is None:
            self._scraped = own
        else:
            self._scraped = CollectorRegistry()
            MultiProcessCollector(self._scraped, path=self.multiproc_dir)
        self._scraped.register(_StateCollector(self.worker, state_age, state_stale))

    def route_answered(self, seconds: float) -> None:
        """One ``POST /v1/routes`` answered in ``seconds``."""
        self._route_latency.observe(seconds)

    def model_selected(self, model_ref: str) -> None:
        """One route served by the model ``id@version``."""
        self._model_selections.labels(self.worker, model_ref).inc()

    def replanned(self, reason: str) -> None:
        """One re-plan pushed to a vehicle, for ``reason``."""
        self._replans.labels(self.worker, reason).inc()

    def responded(self, status: int | str) -> None:
        """One HTTP response with this status code."""
        self._http_requests.labels(self.worker, str(status)).inc()

    def render(self) -> bytes:
        return generate_latest(self._scraped)


@contextlib.contextmanager
def multiprocess_dir() -> Iterator[Path]:
    """``PROMETHEUS_MULTIPROC_DIR`` for the workers started inside: a fresh folder, removed at the end.

    A folder the operator set already is kept, but the client's files from an earlier run are
    removed first (the client requires it: a restarted node would otherwise add up old counts).
    """
    given = os.environ.get(MULTIPROC_DIR_ENV)
    if given:
        folder = Path(given)
        folder.mkdir(parents=True, exist_ok=True)
        for stale in folder.glob("*.db"):
            stale.unlink(missing_ok=True)
        yield folder
        return
    folder = Path(tempfile.mkdtemp(prefix="edgeroute-metrics-"))
    os.environ[MULTIPROC_DIR_ENV] = str(folder)
    try:
        yield folder
    finally:
        os.environ.pop(MULTIPROC_DIR_ENV, None)
        shutil.rmtree(folder, ignore_errors=True)
