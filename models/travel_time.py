"""Edge travel times averaged over the last signal cycles, for planning on a live snapshot.

SUMO's last-step travel time swings over each signal cycle, and a vehicle routed now reaches the
edge at another point of it, so ``TravelTimeSmoother`` replaces it with length / an exponential
average over simulated time of the speed the edge's vehicles drove (empty edges relax to free flow):

    α = 1 − exp(−Δt / τ);  S ← S + α · (n + ε − S);  D ← D + α · (n · v + ε · v_limit − D)
    travel_time = length / max(D / S, QUEUE_DISCHARGE_SPEED_MPS)   (n vehicles at mean speed v)

ε is ``FREE_FLOW_PRIOR_VEHICLES``. Everything else in a snapshot stays instantaneous; a snapshot
that fails ``Snapshot.check_values`` is refused (``SnapshotFormatError``) before it touches the
average. Design notes: docs/architecture.md#models-travel-time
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

FREE_FLOW_PRIOR_VEHICLES = 0.1
"""ε: the weight, in vehicles, of the speed limit in each edge's average. A tenth of a vehicle: one
vehicle's measurement outweighs it for τ·ln 10 = 2.3τ (about 3.5 minutes) after the vehicle has left."""


class TravelTimeSmoother:
    """Per-edge, vehicle-weighted moving average of speed over simulated time (module docstring)."""

    def __init__(
        self,
        network: RoadNetwork,
        *,
        time_constant_s: float = TRAVEL_TIME_TIME_CONSTANT_S,
        prior_vehicles: float = FREE_FLOW_PRIOR_VEHICLES,
    ) -> None:
        if not (math.isfinite(time_constant_s) and time_constant_s > 0):
            raise ValueError(f"time_constant_s must be a positive number of seconds, got {time_constant_s!r}")
        if not (math.isfinite(prior_vehicles) and prior_vehicles > 0):
            raise ValueError(f"prior_vehicles must be a positive number of vehicles, got {prior_vehicles!r}")
        self.network = network
        self.time_constant_s = float(time_constant_s)
        self.prior_vehicles = float(prior_vehicles)
        self._length = network.length.astype(np.float64)
        self._prior_distance = self.prior_vehicles * network.speed_limit.astype(np.float64)
        self._vehicles: np.ndarray | None = None  # S
        self._distance: np.ndarray | None = None  # D, vehicle-metres per second
        self._sim_time = -math.inf

    def reset(self) -> None:
        """Forget the history: the next snapshot starts the average afresh."""
        self._vehicles = self._distance = None
        self._sim_time = -math.inf

    @property
    def averaged_speed(self) -> np.ndarray | None:
        """The current per-edge average speed v̄ = D / S (m/s), or None before the first snapshot."""
        return None if self._vehicles is None or self._distance is None else self._distance / self._vehicles

    def update(self, snapshot: Snapshot) -> Snapshot:
        """Fold ``snapshot`` into the average; return it with ``travel_time`` from the average,
        frozen: this is where live state enters the planner, the env and the fleet runs."""
        if snapshot.num_edges != len(self._length):
            raise ValueError(
                f"snapshot has {snapshot.num_edges} edges but the smoother's network has {len(self._length)}; "
                "smooth each network's snapshots with its own TravelTimeSmoother"
            )
        # Checked before any state changes: one NaN (or 0 vehicles * inf m/s) folded into the
        # exponential average would stay in it for good, and every later travel time would be NaN.
        snapshot.check_values(self.network.edge_ids)
        count = np.maximum(snapshot.vehicle_count.astype(np.float64), 0.0)
        speed = np.maximum(snapshot.mean_speed.astype(np.float64), 0.0)
        vehicles = count + self.prior_vehicles
        distance = count * speed + self._prior_distance
        dt = float(snapshot.sim_time) - self._sim_time
        if self._vehicles is None or self._distance is None or dt < 0:
            self._vehicles, self._distance = vehicles, distance
        elif dt > 0:
            alpha = 1.0 - math.exp(-dt / self.time_constant_s)
            self._vehicles = self._vehicles + alpha * (vehicles - self._vehicles)
            self._distance = self._distance + alpha * (distance - self._distance)
        self._sim_time = float(snapshot.sim_time)
        travel = self._length / np.maximum(self._distance / self._vehicles, QUEUE_DISCHARGE_SPEED_MPS)
        return replace(snapshot, travel_time=travel).freeze()
