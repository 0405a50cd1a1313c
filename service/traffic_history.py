"""The node's record of its live state over time: the traffic source for profiling uploads.

A driving history says when a driver drove each road; whether traffic was high then is a fact of
the network, not of the file (real GPS logs carry no occupancy column). Every
``interval_s`` of the bridge's clock (a snapshot's ``sim_time``), ``TrafficHistory`` keeps one row
of every edge's occupancy and travel time, for ``horizon_s``; an upload is profiled against it as
an ``OccupancyLog`` (docs/trajectories.md#traffic-for-uploads). A history timed on another clock
finds no row, and the file's own occupancy column, if any, is used instead.
"""

from __future__ import annotations

import threading
from collections import deque

import numpy as np

from models.profiling import OccupancyLog
from models.snapshot import Snapshot


class TrafficHistory:
    """Rows of (time, occupancy, travel time) every ``interval_s``, the last ``horizon_s`` of them."""

    def __init__(self, *, interval_s: float, horizon_s: float) -> None:
        if not interval_s > 0 or not horizon_s >= interval_s:
            raise ValueError(f"need 0 < interval_s <= horizon_s, got {interval_s} and {horizon_s}")
        self.interval_s = float(interval_s)
        self.horizon_s = float(horizon_s)
        self._rows: deque[tuple[float, np.ndarray, np.ndarray]] = deque()
        self._lock = threading.Lock()

    def observe(self, snapshot: Snapshot) -> None:
        """Keep ``snapshot`` as a row when ``interval_s`` has passed since the last one; a clock
        that goes back (a new simulation) starts the record again."""
        time_s = float(snapshot.sim_time)
        with self._lock:
            if self._rows and time_s < self._rows[-1][0]:
                self._rows.clear()
            if self._rows and time_s < self._rows[-1][0] + self.interval_s:
                return
            self._rows.append((time_s, snapshot.occupancy.astype(np.float32), snapshot.travel_time.astype(np.float32)))
            while self._rows[0][0] < time_s - self.horizon_s:
                self._rows.popleft()

    def __len__(self) -> int:
        return len(self._rows)

    def span(self) -> tuple[float, float] | None:
        """(first, last) row time in s, None before the first row."""
        with self._lock:
            return (self._rows[0][0], self._rows[-1][0]) if self._rows else None

    def log(self) -> OccupancyLog | None:
        """The rows as an ``OccupancyLog`` (a row holds for two intervals), None before the first."""
        with self._lock:
            rows = list(self._rows)
        if not rows:
            return None
        return OccupancyLog(
            np.array([t for t, _, _ in rows]), np.stack([o for _, o, _ in rows]),
            travel_time=np.stack([tt for _, _, tt in rows]), max_age_s=2.0 * self.interval_s, source_name="node live state",
        )  # fmt: skip
