"""Re-plan triggers: pure checks of a vehicle's trip against its telemetry and the live state.

Checked on every telemetry message and new snapshot; one that fires makes the service plan again
from the vehicle's current edge (``Planner.plan_from_edge``) and push it with a ``ReplanReason``.

* deviation (``deviated``): the vehicle reports an edge off the trip's ``edges`` (junction
  interiors, ids starting with ``":"``, and unknown positions are not deviations);
* ETA (``eta_degraded``): the remaining edges walked in time (``models.paths.timed_route``)
  give ETA > ideal × (1 + margin) and ETA > planned ETA × (1 + margin) (planned: summed ``edge_times``);
* behaviour (``behaviour_diverges``): the live estimate labels a ``ready`` window aggressive where
  the stored profile expects normal driving; the caller re-plans when it turns from False to True.
Design notes: docs/architecture.md#service-replan
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from models.behaviour import BehaviourEstimator
from models.errors import RouteQueryError
from models.network import RoadNetwork
from models.paths import check_snapshot, free_flow_route_time, timed_route
from models.preferences import ATTRIBUTES, VOCABULARY, edge_attribute_codes
from models.profiling import DriverProfile
from models.snapshot import Snapshot
from service.settings import DEFAULT_REPLAN_ETA_MARGIN
from service.stores.base import TripRecord

DEFAULT_ETA_MARGIN = DEFAULT_REPLAN_ETA_MARGIN
"""ETA margin used when the caller gives none: the service's default (``service.settings``)."""


class ReplanReason(str, enum.Enum):
    """Why a plan was pushed; the value is what the push message carries."""

    DEVIATION = "deviation"
    BEHAVIOUR = "behaviour"
    ETA = "eta"


def _trip_edges(trip: TripRecord) -> list[str]:
    if not trip.edges:
        raise RouteQueryError("a trip needs 'edges': the non-empty list of SUMO edge ids of its planned route")
    return list(trip.edges)


def is_internal_edge(edge_id: str) -> bool:
    """SUMO's junction-interior edges (``:J1_0``) lie between two route edges."""
    return edge_id.startswith(":")


def deviated(trip: TripRecord, current_edge: str | None) -> bool:
    """Whether the vehicle is on an edge its planned route does not use (module docstring)."""
    edges = _trip_edges(trip)
    if current_edge is None or is_internal_edge(current_edge):
        return False
    return current_edge not in edges


def remaining_edges(trip: TripRecord, current_edge: str, *, start_at: int = 0) -> list[str]:
    """The trip's edges from ``current_edge`` on (its first occurrence at or after ``start_at``,
    for routes that pass one edge twice); RouteQueryError when the vehicle is off the route."""
    edges = _trip_edges(trip)
    try:
        position = edges.index(current_edge, start_at)
    except ValueError:
        raise RouteQueryError(
            f"edge {current_edge!r} is not on the planned route (from position {start_at}); the vehicle deviated, "
            "so re-plan for deviation instead of checking the ETA"
        ) from None
    return edges[position:]


def planned_remaining_eta(trip: TripRecord, remaining: Sequence[str]) -> float | None:
    """The seconds ``remaining`` (a tail of the trip's edges) cost at plan time, from the trip's
    ``edge_times``; None when the trip carries none."""
    times = trip.edge_times
    if not times:
        return None
    edges = _trip_edges(trip)
    if len(remaining) > len(edges) or list(edges[len(edges) - len(remaining):]) != list(remaining):
        raise RouteQueryError("the remaining edges must be the tail of the trip's route; take them from remaining_edges")
    return float(sum(float(t) for t in times[len(edges) - len(remaining):]))


def remaining_eta(remaining: Sequence[str] | Sequence[int], snapshot: Snapshot, network: RoadNetwork) -> tuple[float, float]:
    """(ETA, ideal time) in seconds of the remaining edges in this snapshot (docs/architecture.md#service-replan)."""
    indices = _edge_indices(remaining, network)
    check_snapshot(network, snapshot)
    eta = timed_route(network, snapshot, indices)[0]
    ideal = free_flow_route_time(network, indices)
    return eta, ideal


def eta_degraded(
    remaining: Sequence[str] | Sequence[int],
    snapshot: Snapshot,
    network: RoadNetwork,
    margin: float = DEFAULT_ETA_MARGIN,
    *,
    planned_eta: float | None = None,
) -> bool:
    """Whether the remaining route's live ETA exceeds its ideal time, and its planned ETA when
    known, by more than ``margin`` (a fraction: 0.25 is 25 %)."""
    if isinstance(margin, bool) or not isinstance(margin, (int, float)) or not math.isfinite(margin) or margin < 0:
        raise ValueError(f"ETA margin must be a finite fraction >= 0 (0.25 = 25 %), got {margin!r}")
    if planned_eta is not None and not (math.isfinite(planned_eta) and planned_eta >= 0):
        raise ValueError(f"planned ETA must be a finite number of seconds >= 0, got {planned_eta!r}")
    eta, ideal = remaining_eta(remaining, snapshot, network)
    if not eta > ideal * (1.0 + margin):
        return False
    return planned_eta is None or eta > planned_eta * (1.0 + margin)


def faster_enough(new_eta_s: float, current_eta_s: float, min_gain: float) -> bool:
    """Whether a re-planned route (``new_eta_s``) saves more than ``min_gain`` (a fraction) of the
    remaining route's ETA on the same snapshot. An ETA re-plan that saves less is not pushed: it
    would send the vehicle onto another road for nothing, and every vehicle that moves changes the
    traffic the others were planned on."""
    if isinstance(min_gain, bool) or not isinstance(min_gain, (int, float)) or not 0 <= min_gain < 1:
        raise ValueError(f"min_gain must be a fraction in [0, 1), got {min_gain!r}")
    return new_eta_s < current_eta_s * (1.0 - min_gain)


def road_attributes(network: RoadNetwork, snapshot: Snapshot, edge: int | str) -> dict[str, str]:
    """The road environment of one edge now (attribute -> value), as the profile's counts name them."""
    index = _edge_indices([edge], network)[0]
    codes = edge_attribute_codes(network, snapshot)[index]
    return {attribute: VOCABULARY[attribute][int(code)] for attribute, code in zip(ATTRIBUTES, codes)}


def behaviour_diverges(
    estimator: BehaviourEstimator,
    profile: DriverProfile | Mapping[str, Any] | None,
    road: Mapping[str, str] | None = None,
) -> bool:
    """Whether the live behaviour diverges from the driver's stored profile on this road (module
    docstring); ``profile`` may be the stored dict (``DriverProfile.to_dict``)."""
    if profile is None:
        return False
    if not isinstance(profile, DriverProfile):
        try:
            profile = DriverProfile.from_dict(profile)
        except TypeError as exc:
            raise ValueError(f"stored driver profile is not a DriverProfile dict: {exc}") from None
    return estimator.diverges_from(profile, road)


def _edge_indices(edges: Sequence[str] | Sequence[int], network: RoadNetwork) -> np.ndarray:
    if len(edges) == 0:
        raise RouteQueryError("the remaining route has no edges")
    out = np.empty(len(edges), dtype=np.int64)
    for i, edge in enumerate(edges):
        if isinstance(edge, str):
            index = network.edge_index.get(edge)
            if index is None:
                raise RouteQueryError(f"edge {edge!r} is not in this network")
        elif isinstance(edge, (int, np.integer)) and not isinstance(edge, bool) and 0 <= edge < network.num_edges:
            index = int(edge)
        else:
            raise RouteQueryError(f"edge {edge!r} is neither an edge id nor an index in 0..{network.num_edges - 1}")
        out[i] = index
    return out
