"""Graph tensors for the Q-network: node and edge features of one snapshot and one request.

Every feature is a fraction, a ratio or a flag, so a model trained on one network reads another
network's features on the same scale (no absolute metres, seconds or vehicle counts). The columns,
in order and with their formulas, are ``EDGE_FEATURES``, ``NODE_FEATURES`` and
``CANDIDATE_FEATURES``; ``feature_spec()`` is what a bundle records and the loader compares. An
edge's capacity is ``length * lanes / 7.5 m``, at least 1; the Q-network appends a ``selected``
edge column per candidate. The request flags (``is_source``, ``is_destination``) sit on every
candidate's end junctions only, so the incremental scorer's base pass stays shared by all requests
on one snapshot; no request feature touches every node.
Design notes: docs/architecture.md#models-features
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import torch

from models.network import ROAD_CURVED, JUNCTION_COMPLEX, RoadNetwork
from models.preferences import TRAFFIC_HIGH_OCCUPANCY, PreferenceVector
from models.rewards import RewardWeights, candidate_rewards
from models.snapshot import Snapshot
from models.travel_time import FREE_FLOW_PRIOR_VEHICLES, TRAVEL_TIME_TIME_CONSTANT_S

FEATURE_SPEC_VERSION = 5
"""5: travel_time is averaged over the vehicles on each edge (an empty edge no longer counts as
free flow), and Ta and Ti include the junctions' free-flow crossing. 4: adds the candidate's immediate reward (``immediate_reward``). 3: adds the per-candidate
features (``CANDIDATE_FEATURES``). 2: travel_time is the cycle-averaged value of
``models.travel_time`` (1 was SUMO's last step)."""

CAR_SPACE_M = 7.5
MAX_LANES = 3
TRAVEL_TIME_RATIO_RANGE = (0.5, 50.0)
LENGTH_RATIO_RANGE = (1.0 / 20.0, 20.0)
FUTURE_USAGE_RATIO_MAX = 4.0
SPEED_RATIO_MAX = 1.5
SIGNAL_WAIT_SCALE_S = 120.0
DEGREE_SCALE = 4.0
DEGREE_MAX = 2.0
CANDIDATE_RATIO_MAX = 3.0

EDGE_FEATURES: tuple[tuple[str, str], ...] = (
    ("occupancy", "occupancy fraction, clipped 0..1"),
    ("vehicle_density", "vehicle_count / capacity (length*lanes/7.5 m, at least 1), clipped 0..1"),
    ("speed_ratio", "mean_speed / speed_limit, clipped 0..1.5"),
    ("travel_time_ratio", "log(clip(travel_time / free_flow_time, 0.5, 50)) / log(50); travel_time averaged over signal cycles, weighted by the vehicles on the edge"),
    ("lanes", "min(lanes, 3) / 3"),
    ("length_ratio", "log(clip(length / network median edge length, 1/20, 20)) / log(20)"),
    ("road_curved", "1 if road_type is curved else 0"),
    ("junction_complex", "1 if complexity is complex else 0"),
    ("future_usage", "log(1 + clip(future_usage / capacity, 0, 4)) / log(5)"),
    ("signal_wait", "time_to_green / 120 s, clipped 0..1"),
    ("signalised", "1 if a traffic light controls the edge's end else 0"),
    ("traffic_high", f"1 if occupancy >= {TRAFFIC_HIGH_OCCUPANCY} else 0"),
)
NODE_FEATURES: tuple[tuple[str, str], ...] = (
    ("in_degree", "incoming edges / 4, clipped 0..2"),
    ("out_degree", "outgoing edges / 4, clipped 0..2"),
    ("signalised", "1 if a traffic light controls an incoming edge else 0"),
    ("roundabout", "1 if the junction is part of a roundabout else 0"),
    ("is_source", "1 at the request's source junction (request-specific)"),
    ("is_destination", "1 at the request's destination junction (request-specific)"),
)
CANDIDATE_FEATURES: tuple[tuple[str, str], ...] = (
    ("time_excess", "min(|Ta - Ti| / Ti, 3) / 3, Ti the request's ideal time, Ta the candidate's estimate"),
    ("free_flow_excess", "min((Ti(route) - Ti) / Ti, 3) / 3, Ti(route) the candidate's free-flow time"),
    ("signal_wait_share", "expected signal wait / Ta, 0..1"),
    ("immediate_reward", "the candidate's reward r = ω_p r_p + ω_t r_t + ω_f r_f under the model's own weights and attribute vector, 0..1"),
)
SELECTED_FEATURE = ("selected", "1 on the candidate path's edges else 0; appended by the Q-network as the last edge column")

EDGE_FEATURE_NAMES: tuple[str, ...] = tuple(name for name, _ in EDGE_FEATURES)
NODE_FEATURE_NAMES: tuple[str, ...] = tuple(name for name, _ in NODE_FEATURES)
CANDIDATE_FEATURE_NAMES: tuple[str, ...] = tuple(name for name, _ in CANDIDATE_FEATURES)
NUM_EDGE_FEATURES = len(EDGE_FEATURES)
NUM_NODE_FEATURES = len(NODE_FEATURES)
NUM_CANDIDATE_FEATURES = len(CANDIDATE_FEATURES)
IMMEDIATE_REWARD_COLUMN = CANDIDATE_FEATURE_NAMES.index("immediate_reward")
# Columns of node_x that depend on the request rather than on the snapshot.
REQUEST_NODE_COLUMNS: tuple[int, ...] = (NODE_FEATURE_NAMES.index("is_source"), NODE_FEATURE_NAMES.index("is_destination"))


def feature_spec() -> dict[str, Any]:
    """The feature layout and normalisation, as recorded in a model bundle's manifest."""
    return {
        "version": FEATURE_SPEC_VERSION,
        "edge": [{"name": n, "normalisation": d} for n, d in EDGE_FEATURES],
        "node": [{"name": n, "normalisation": d} for n, d in NODE_FEATURES],
        "candidate": [{"name": n, "normalisation": d} for n, d in CANDIDATE_FEATURES],
        "selected": {"name": SELECTED_FEATURE[0], "normalisation": SELECTED_FEATURE[1]},
        "request_node_features": [NODE_FEATURE_NAMES[i] for i in REQUEST_NODE_COLUMNS],
        "traffic_high_occupancy": TRAFFIC_HIGH_OCCUPANCY,
        "travel_time_time_constant_s": TRAVEL_TIME_TIME_CONSTANT_S,
        "travel_time_prior_vehicles": FREE_FLOW_PRIOR_VEHICLES,
        "junction_crossing": "Ta and Ti pay each junction's free-flow crossing (RoadNetwork.junction_crossing_s)",
    }


def tensors_equal(a: object, b: object) -> bool:
    """Value equality of two tensors (or two Nones): same shape, dtype and values."""
    if isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor):
        return a.dtype == b.dtype and torch.equal(a, b)
    return a is None and b is None


@dataclass(eq=False)
class GraphFeatures:
    """The graph of one (snapshot, request): junctions as nodes, directed roads as edges.

    ``edge_index[0]`` is each road's start junction and ``edge_index[1]`` its end junction; edge
    order is the RoadNetwork's, so candidate masks index ``edge_attr`` rows directly.
    """

    node_x: torch.Tensor  # (N, NUM_NODE_FEATURES) float32
    edge_index: torch.Tensor  # (2, E) int64
    edge_attr: torch.Tensor  # (E, NUM_EDGE_FEATURES) float32, without the selected indicator

    def __eq__(self, other: object) -> bool:
        # By value: a dataclass's own __eq__ would compare tensors elementwise and fail on truth.
        if not isinstance(other, GraphFeatures):
            return NotImplemented
        return all(tensors_equal(getattr(self, f), getattr(other, f)) for f in ("node_x", "edge_index", "edge_attr"))

    __hash__ = None  # type: ignore[assignment]  # mutable tensors

    @property
    def num_nodes(self) -> int:
        return int(self.node_x.shape[0])

    @property
    def num_edges(self) -> int:
        return int(self.edge_index.shape[1])


class FeatureBuilder:
    """Builds ``GraphFeatures`` for one network; the static columns are computed once."""

    def __init__(self, network: RoadNetwork) -> None:
        self.network = network
        lanes = network.lanes.astype(np.float64)
        length = network.length.astype(np.float64)
        self._capacity = np.maximum(length * np.maximum(lanes, 1.0) / CAR_SPACE_M, 1.0)
        self._free_flow_time = np.maximum(network.free_flow_time, 1e-3)
        self._speed_limit = np.maximum(network.speed_limit, 0.1)
        median_length = float(np.median(length))
        if not median_length > 0:
            raise ValueError("network's median edge length is not positive; check the net file's edge lengths")

        static = np.zeros((network.num_edges, NUM_EDGE_FEATURES), dtype=np.float32)
        col = EDGE_FEATURE_NAMES.index
        static[:, col("lanes")] = np.minimum(lanes, MAX_LANES) / MAX_LANES
        lo, hi = LENGTH_RATIO_RANGE
        static[:, col("length_ratio")] = np.log(np.clip(length / median_length, lo, hi)) / math.log(hi)
        static[:, col("road_curved")] = network.road_type == ROAD_CURVED
        static[:, col("junction_complex")] = network.complexity == JUNCTION_COMPLEX
        static[:, col("signalised")] = network.signalised
        self._static_edge = static

        n = network.num_junctions
        node = np.zeros((n, NUM_NODE_FEATURES), dtype=np.float32)
        in_deg = np.bincount(network.edge_to, minlength=n)
        out_deg = np.bincount(network.edge_from, minlength=n)
        ncol = NODE_FEATURE_NAMES.index
        node[:, ncol("in_degree")] = np.minimum(in_deg / DEGREE_SCALE, DEGREE_MAX)
        node[:, ncol("out_degree")] = np.minimum(out_deg / DEGREE_SCALE, DEGREE_MAX)
        node[:, ncol("signalised")] = np.bincount(network.edge_to, weights=network.signalised.astype(np.float64), minlength=n) > 0
        node[:, ncol("roundabout")] = network.roundabout_junction
        self._static_node = node
        self._source_col, self._destination_col = REQUEST_NODE_COLUMNS
        self.edge_index = torch.from_numpy(np.stack([network.edge_from, network.edge_to]).astype(np.int64))

    def edge_features(self, snapshot: Snapshot) -> np.ndarray:
        """(E, NUM_EDGE_FEATURES) float32 edge features of a snapshot (request-independent)."""
        net = self.network
        if snapshot.num_edges != net.num_edges:
            raise ValueError(
                f"snapshot has {snapshot.num_edges} edges but the network has {net.num_edges}; "
                "use a snapshot published for this network"
            )
        if snapshot.fingerprint and snapshot.fingerprint != net.fingerprint:
            raise ValueError(
                f"snapshot is for network {snapshot.fingerprint[:12]}…, not this one ({net.fingerprint[:12]}…); "
                "use the snapshot stream of the network the model serves"
            )
        for name in ("occupancy", "vehicle_count", "mean_speed", "travel_time", "future_usage", "time_to_green"):
            if np.isnan(getattr(snapshot, name)).any():
                raise ValueError(f"snapshot field {name} contains NaN; the bridge published a broken snapshot")
        out = self._static_edge.copy()
        col = EDGE_FEATURE_NAMES.index
        occupancy = snapshot.occupancy.astype(np.float64)
        out[:, col("occupancy")] = np.clip(occupancy, 0.0, 1.0)
        out[:, col("vehicle_density")] = np.clip(snapshot.vehicle_count / self._capacity, 0.0, 1.0)
        out[:, col("speed_ratio")] = np.clip(snapshot.mean_speed / self._speed_limit, 0.0, SPEED_RATIO_MAX)
        lo, hi = TRAVEL_TIME_RATIO_RANGE
        # travel_time may be +inf on a standing queue; clip maps it to the top of the range.
        out[:, col("travel_time_ratio")] = np.log(np.clip(snapshot.travel_time / self._free_flow_time, lo, hi)) / math.log(hi)
        future = np.clip(snapshot.future_usage / self._capacity, 0.0, FUTURE_USAGE_RATIO_MAX)
        out[:, col("future_usage")] = np.log1p(future) / math.log1p(FUTURE_USAGE_RATIO_MAX)
        out[:, col("signal_wait")] = np.clip(snapshot.time_to_green / SIGNAL_WAIT_SCALE_S, 0.0, 1.0)
        out[:, col("traffic_high")] = occupancy >= TRAFFIC_HIGH_OCCUPANCY
        return out

    def node_features(self, source: int, destination: int) -> np.ndarray:
        """(N, NUM_NODE_FEATURES) float32 node features with the request's flags set."""
        n = self.network.num_junctions
        for name, value in (("source", source), ("destination", destination)):
            if not (isinstance(value, (int, np.integer)) and 0 <= value < n):
                raise ValueError(f"{name} junction index must be an integer in 0..{n - 1}, got {value!r}")
        node = self._static_node.copy()
        node[source, self._source_col] = 1.0
        node[destination, self._destination_col] = 1.0
        return node

    def edge_attr(self, snapshot: Snapshot) -> torch.Tensor:
        """``edge_features`` as a tensor, once per frozen snapshot (``Snapshot.derived``): shared
        by every request on the snapshot, so never written to."""
        return snapshot.derived(("edge_attr", self.network.fingerprint), lambda: torch.from_numpy(self.edge_features(snapshot)))

    def build(self, snapshot: Snapshot, source: int, destination: int) -> GraphFeatures:
        """Graph tensors for a request from ``source`` to ``destination`` (junction indices)."""
        return GraphFeatures(
            node_x=torch.from_numpy(self.node_features(source, destination)),
            edge_index=self.edge_index,
            edge_attr=self.edge_attr(snapshot),
        )


def candidate_masks(candidates: Sequence[Any], num_edges: int, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Selected-path indicators of up to ``k`` candidates: ((k, E) float32 masks, (k,) bool valid).

    Each candidate is a ``CandidatePath`` (its ``.edges``) or an array of edge indices. Fewer than
    ``k`` candidates are padded with all-zero rows marked invalid.
    """
    if k < 1:
        raise ValueError(f"k must be at least 1, got {k}")
    if len(candidates) == 0:
        raise ValueError("no candidate paths to score; the path finder returned none for this request")
    if len(candidates) > k:
        raise ValueError(f"got {len(candidates)} candidate paths but the model scores at most k={k}; pass the first {k}")
    masks = torch.zeros((k, num_edges), dtype=torch.float32)
    valid = torch.zeros(k, dtype=torch.bool)
    for row, candidate in enumerate(candidates):
        edges = np.asarray(getattr(candidate, "edges", candidate), dtype=np.int64).reshape(-1)
        if edges.size == 0:
            raise ValueError(f"candidate {row} has no edges; a path must use at least one road")
        if edges.min() < 0 or edges.max() >= num_edges:
            raise ValueError(f"candidate {row} has edge indices outside 0..{num_edges - 1}")
        masks[row, torch.from_numpy(edges)] = 1.0
        valid[row] = True
    return masks, valid


def candidate_features(candidates: Sequence[Any], ideal_time: float, k: int, immediate_rewards: Sequence[float]) -> torch.Tensor:
    """(k, NUM_CANDIDATE_FEATURES) float32 features of up to ``k`` candidates of one request.

    Each candidate is a ``CandidatePath`` (``actual_time``, ``ideal_time``, ``signal_wait``);
    ``ideal_time`` is the request's Ti (``CandidateGenerator.ideal_time``), the same the reward
    uses. ``immediate_rewards`` are the candidates' rewards under the scoring model's weights
    (``models.rewards.candidate_rewards``). Padding rows (fewer than ``k`` candidates) are zero,
    as in ``candidate_masks``.
    """
    if k < 1:
        raise ValueError(f"k must be at least 1, got {k}")
    if len(candidates) > k:
        raise ValueError(f"got {len(candidates)} candidate paths but the model scores at most k={k}; pass the first {k}")
    if len(immediate_rewards) != len(candidates):
        raise ValueError(
            f"got {len(immediate_rewards)} immediate rewards for {len(candidates)} candidates; "
            "compute one per candidate with models.rewards.candidate_rewards"
        )
    bad = [r for r in immediate_rewards if not (math.isfinite(r) and -1e-9 <= r <= 1.0 + 1e-9)]
    if bad:
        raise ValueError(f"immediate rewards must lie in [0, 1], got {bad}; compute them with models.rewards.candidate_rewards")
    if not (math.isfinite(ideal_time) and ideal_time > 0):
        raise ValueError(
            f"the request's ideal time must be a positive number of seconds, got {ideal_time!r}; "
            "take it from CandidateGenerator.ideal_time(source, destination)"
        )
    # Rows are built as Python lists and converted once: item-by-item tensor writes cost about as
    # much as the rest of a request's candidate features.
    rows = [[0.0] * NUM_CANDIDATE_FEATURES for _ in range(k)]
    for row, path in enumerate(candidates):
        actual, route_ideal, wait = float(path.actual_time), float(path.ideal_time), float(path.signal_wait)
        # CandidateGenerator's Ta is always finite (check_snapshot refuses non-finite travel times,
        # edge_travel_times caps standing queues, signal_wait caps a never-green light at
        # MAX_SIGNAL_WAIT_S); a +inf Ta from elsewhere still gives finite features, clipped to their top.
        if not (actual > 0 and math.isfinite(route_ideal) and math.isfinite(wait)):
            raise ValueError(
                f"candidate {row} has times Ta={actual!r}, Ti(route)={route_ideal!r}, wait={wait!r}; "
                "Ta must be positive and the others finite (build candidates with CandidateGenerator)"
            )
        values = rows[row]
        values[0] = min(abs(actual - ideal_time) / ideal_time, CANDIDATE_RATIO_MAX) / CANDIDATE_RATIO_MAX
        values[1] = min(max(route_ideal - ideal_time, 0.0) / ideal_time, CANDIDATE_RATIO_MAX) / CANDIDATE_RATIO_MAX
        values[2] = min(max(wait / actual, 0.0), 1.0)
        values[IMMEDIATE_REWARD_COLUMN] = float(immediate_rewards[row])
    return torch.tensor(rows, dtype=torch.float32)


def candidate_inputs(
    weights: RewardWeights,
    network: RoadNetwork,
    snapshot: Snapshot,
    candidates: Sequence[Any],
    ideal_time: float,
    k: int,
    preference: PreferenceVector | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A request's per-candidate model inputs: (masks, valid, candidate_x), padded to ``k``.

    The one builder that training, evaluation and serving use: ``candidate_x``'s immediate rewards
    are the candidates' rewards under the scoring model's ``weights`` and ``preference``.

    Shapes:
        masks (k, E) float32, valid (k,) bool, candidate_x (k, NUM_CANDIDATE_FEATURES) float32.
    """
    masks, valid = candidate_masks(candidates, network.num_edges, k)
    rewards = candidate_rewards(weights, network, snapshot, candidates, ideal_time=ideal_time, preference=preference)
    return masks, valid, candidate_features(candidates, ideal_time, k, rewards)
