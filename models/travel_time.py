"""Edge travel times averaged over the last signal cycles, for planning on a live snapshot.

A snapshot's ``travel_time`` is SUMO's last-step value: length / the mean speed of the vehicles on
the edge at that instant. Near a traffic light it swings over each cycle: while the light is red
the queue stands still and the edge looks nearly impassable; a few seconds after green it looks
free. A vehicle routed now reaches that edge later, at some other point of the cycle, so the
instantaneous value is the wrong estimate for it, and choosing the candidate whose edges happen
to look free *now* is a winner's curse: on the shipped evaluation the routes chosen on
instantaneous times took 1.33 times their estimate, and the shortest routes 0.80-0.88 times
(docs/results/default/evaluation, before this module).

``TravelTimeSmoother`` keeps, per edge, an exponential moving average of the mean speed over
simulated time (SUMO's rerouting device averages speeds the same way; its default window is
180 one-second steps) and replaces ``travel_time`` with length / averaged speed:

    α = 1 − exp(−Δt / τ)          Δt: simulated seconds since the previous snapshot
    v̄ ← v̄ + α · (v − v̄)          per edge; an empty edge reports its speed limit
    travel_time = length / max(v̄, QUEUE_DISCHARGE_SPEED_MPS)

Weighting by Δt makes the average independent of how often snapshots arrive (every simulated
second for the service's bus follower, every request interval for the training environment) and
robust to skipped ones. Everything else in the snapshot (occupancy, counts, signal state and time
to green) stays instantaneous: those are facts about now, and the signal wait of the first
light is charged from the live ``time_to_green`` (``models.paths.edge_costs``).

The first snapshot, and the first after simulated time went backwards (a reloaded simulation),
starts the average at its own speeds.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from models.network import RoadNetwork
from models.paths import QUEUE_DISCHARGE_SPEED_MPS
from models.snapshot import Snapshot

TRAVEL_TIME_TIME_CONSTANT_S = 90.0
"""τ of the speed average: about one signal cycle of the shipped scenarios (60-120 s), so a red
phase and a green phase weigh alike, while a jam that builds up shows within a couple of minutes."""


class TravelTimeSmoother:
    """Per-edge moving average of mean speed over simulated time (see the module docstring)."""

    def __init__(self, network: RoadNetwork, *, time_constant_s: float = TRAVEL_TIME_TIME_CONSTANT_S) -> None:
        if not (math.isfinite(time_constant_s) and time_constant_s > 0):
            raise ValueError(f"time_constant_s must be a positive number of seconds, got {time_constant_s!r}")
        self.network = network
        self.time_constant_s = float(time_constant_s)
        self._length = network.length.astype(np.float64)
        self._speed: np.ndarray | None = None
        self._sim_time = -math.inf

    def reset(self) -> None:
        """Forget the history: the next snapshot starts the average afresh."""
        self._speed = None
        self._sim_time = -math.inf

    @property
    def averaged_speed(self) -> np.ndarray | None:
        """The current per-edge average speed (m/s), or None before the first snapshot."""
        return None if self._speed is None else self._speed.copy()

    def update(self, snapshot: Snapshot) -> Snapshot:
        """Fold ``snapshot`` into the average; return it with ``travel_time`` from the average."""
        if snapshot.num_edges != len(self._length):
            raise ValueError(
                f"snapshot has {snapshot.num_edges} edges but the smoother's network has {len(self._length)}; "
                "smooth each network's snapshots with its own TravelTimeSmoother"
            )
        speed = np.maximum(snapshot.mean_speed.astype(np.float64), 0.0)
        dt = float(snapshot.sim_time) - self._sim_time
        if self._speed is None or dt < 0:
            self._speed = speed
        elif dt > 0:
            alpha = 1.0 - math.exp(-dt / self.time_constant_s)
            self._speed = self._speed + alpha * (speed - self._speed)
        self._sim_time = float(snapshot.sim_time)
        travel = self._length / np.maximum(self._speed, QUEUE_DISCHARGE_SPEED_MPS)
        return replace(snapshot, travel_time=travel)
