"""What this worker knows of the traffic it routes: the edges its running trips have still to drive.

With ``EDGEROUTE_LOAD_CHARGE_USAGE=trips`` the load charge (``models.paths.load_charge``) counts
these instead of the snapshot's ``future_usage``, which the bridge takes from SUMO for every
running vehicle, background traffic included: a deployed node knows only the routes it handed out.
Each trip counts from its plan until its vehicle reports the last edge, a new plan replaces it, or
``expiry`` after its planned arrival (a vehicle that stopped reporting). With several workers each
counts the trips it planned and the vehicles that report to it.
Design notes: docs/closed-loop.md#what-a-node-knows
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from models.snapshot import Snapshot

#: A trip still counted this long after its planned arrival (twice its ETA, at least this much more).
EXPIRY_MIN_S = 300.0


@dataclass
class _Trip:
    plan_id: int
    edges: np.ndarray  # the plan's edge indices
    position: int  # index of the vehicle's current edge in ``edges``
    expires_at: float


class TripUsage:
    """Per edge, how many of this worker's running trips have it still ahead (their current edge
    excluded, as the snapshot's ``future_usage`` counts)."""

    def __init__(self, num_edges: int, *, clock: Callable[[], float] = time.monotonic) -> None:
        self._counts = np.zeros(num_edges, dtype=np.int32)
        self._trips: dict[str, _Trip] = {}
        self._clock = clock
        self.version = 0
        """Grows with every change, so a caller can tell whether the counts moved."""
        self._planning: tuple[Snapshot, tuple[int, str | None], Snapshot] | None = None  # (live, (version, without), derived)

    def planned(self, vehicle_id: str, plan_id: int, edges: Sequence[int], eta_s: float) -> None:
        """Plan ``plan_id`` (new or re-planned) for ``vehicle_id``: it replaces the vehicle's former one."""
        self.ended(vehicle_id)
        self._expire()
        array = np.asarray(edges, dtype=np.int64)
        now = self._clock()
        trip = _Trip(int(plan_id), array, 0, now + max(2.0 * float(eta_s), float(eta_s) + EXPIRY_MIN_S))
        self._trips[vehicle_id] = trip
        self._add(trip, 1)

    def advanced(self, vehicle_id: str, plan_id: int, position: int) -> None:
        """The vehicle reported the edge at ``position`` of plan ``plan_id``. A sample of an older
        plan is ignored; one of a newer plan (another worker's) ends the count of the former."""
        trip = self._trips.get(vehicle_id)
        if trip is not None and plan_id > trip.plan_id:
            self.ended(vehicle_id)  # a newer plan (another worker's) is the vehicle's trip now
            return
        if trip is None or trip.plan_id != plan_id or position <= trip.position:
            return
        self._add(trip, -1)
        trip.position = min(int(position), len(trip.edges) - 1)
        self._add(trip, 1)

    def ended(self, vehicle_id: str) -> None:
        """The vehicle arrived, or its trip was dropped."""
        trip = self._trips.pop(vehicle_id, None)
        if trip is not None:
            self._add(trip, -1)

    def counts(self) -> np.ndarray:
        """(E,) int32 counts, after dropping trips past their expiry; a copy."""
        self._expire()
        return self._counts.copy()

    def _expire(self) -> None:
        now = self._clock()
        for vehicle_id in [v for v, t in self._trips.items() if t.expires_at < now]:
            self.ended(vehicle_id)

    def __len__(self) -> int:
        return len(self._trips)

    def planning_snapshot(self, live: Snapshot, *, without: str | None = None) -> Snapshot:
        """``live`` with ``future_usage`` replaced by these counts, leaving out the trip of vehicle
        ``without`` (a re-plan must not charge the vehicle for its own route). Frozen; rebuilt only
        when the snapshot, the counts or ``without`` changed since the last call."""
        self._expire()
        without = without if without in self._trips else None  # nothing of its own counted: the shared snapshot
        key = (self.version, without)
        cached = self._planning
        if cached is not None and cached[0] is live and cached[1] == key:
            return cached[2]
        counts = self._counts.copy()
        own = self._trips.get(without) if without is not None else None
        if own is not None:
            np.subtract.at(counts, np.unique(own.edges[own.position + 1 :]), 1)
        derived = dataclasses.replace(live, future_usage=counts).freeze()
        self._planning = (live, key, derived)
        return derived

    def _add(self, trip: _Trip, sign: int) -> None:
        ahead = np.unique(trip.edges[trip.position + 1 :])
        np.add.at(self._counts, ahead, sign)
        self.version += 1
