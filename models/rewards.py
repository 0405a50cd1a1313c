"""The paper's reward (Sec. IV-C, Eqs. 3-7) as pure functions.

    r = ω_p · r_p + ω_t · r_t + ω_f · r_f,   every component in [0, 1]

* Driver satisfaction r_p: for each route edge, S_c is the weighted cosine between the encoded
  preference p and the encoded environment vector h (see ``models.preferences`` for the one-hot
  encoding and the weights), S_p lists 1/0 for each prioritised attribute that does/does not match,
  S_e = min(mean(S_p), S_c), and r_p = mean over the route's edges of S_e. A preference without
  priorities has no attribute that must match, so mean(S_p) is taken as 1 and S_e = S_c.
* Time r_t = 1 − erf(|T_i − T_a| / T_i): 1 when the actual time equals the ideal one, lower for
  both slower and faster (the paper's two cases of Eq. 6 are this one expression).
* Flow r_f = 1 − mean occupancy over all edges of the network.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, ClassVar, Mapping, Sequence

import numpy as np

from models.network import RoadNetwork
from models.preferences import ATTRIBUTES, PreferenceVector, edge_attribute_codes, encode_codes
from models.snapshot import Snapshot

SATISFIED_EDGE_THRESHOLD = 0.5  # the paper's "share of edges with S_e > 0.5" metric


def weighted_cosine(p_enc: np.ndarray, h_enc: np.ndarray, w: np.ndarray) -> float:
    """S_c = Σ w p h / (sqrt(Σ w p²) · sqrt(Σ w h²)) for one encoded preference and one encoded edge."""
    return float(_weighted_cosine_rows(np.asarray(p_enc, dtype=np.float64), np.asarray(h_enc, dtype=np.float64)[None, :], w)[0])


def _weighted_cosine_rows(p_enc: np.ndarray, h_rows: np.ndarray, w: np.ndarray) -> np.ndarray:
    w = np.asarray(w, dtype=np.float64)
    if p_enc.ndim != 1 or h_rows.ndim != 2 or h_rows.shape[1] != p_enc.shape[0] or w.shape != p_enc.shape:
        raise ValueError(
            f"weighted cosine needs p (D,), h (n, D) and w (D,) with one D; got {p_enc.shape}, {h_rows.shape}, {w.shape}"
        )
    if np.any(w < 0) or not np.all(np.isfinite(w)):
        raise ValueError("cosine weights must be finite and non-negative")
    p_norm = math.sqrt(float(np.sum(w * p_enc * p_enc)))
    h_norm = np.sqrt(np.sum(w * h_rows * h_rows, axis=1))
    if p_norm == 0.0 or np.any(h_norm == 0.0):
        raise ValueError("weighted cosine is undefined for a zero vector (or one whose weights are all zero)")
    return (h_rows @ (w * p_enc)) / (p_norm * h_norm)


def priority_matches(p: np.ndarray, h: np.ndarray, priorities: Sequence[str]) -> np.ndarray:
    """S_p: 1.0 where a prioritised attribute of p's codes equals h's, else 0.0.

    ``p`` is (4,) codes, ``h`` is (4,) or (n, 4) codes; the result is (len(priorities),) or
    (n, len(priorities)) in the order of ``priorities``.
    """
    p = np.asarray(p)
    h = np.asarray(h)
    if p.shape != (len(ATTRIBUTES),) or h.shape[-1:] != (len(ATTRIBUTES),):
        raise ValueError(f"priority_matches needs (4,) preference codes and (..., 4) edge codes, got {p.shape} and {h.shape}")
    unknown = [a for a in priorities if a not in ATTRIBUTES]
    if unknown:
        raise ValueError(f"unknown priorities {unknown}; choose among {', '.join(ATTRIBUTES)}")
    cols = [ATTRIBUTES.index(a) for a in priorities]
    return (h[..., cols] == p[cols]).astype(np.float64)


def mean_priority_match(matches: np.ndarray) -> np.ndarray | float:
    """mean(S_p) over the last axis; 1 where there are no priorities (nothing must match)."""
    matches = np.asarray(matches, dtype=np.float64)
    if matches.shape[-1] == 0:
        return np.ones(matches.shape[:-1]) if matches.ndim > 1 else 1.0
    return matches.mean(axis=-1) if matches.ndim > 1 else float(matches.mean())


def edge_satisfaction(p: PreferenceVector, edge_codes: np.ndarray) -> np.ndarray:
    """S_e = min(mean(S_p), S_c) for each row of (n, 4) edge attribute codes: (n,) float64."""
    edge_codes = np.asarray(edge_codes)
    if edge_codes.ndim != 2 or edge_codes.shape[1] != len(ATTRIBUTES):
        raise ValueError(f"edge codes must be (n, {len(ATTRIBUTES)}), got shape {edge_codes.shape}")
    s_c = _weighted_cosine_rows(p.encode(), encode_codes(edge_codes), p.element_weights)
    s_p = mean_priority_match(priority_matches(p.codes, edge_codes, p.priorities))
    return np.minimum(s_p, s_c)


def satisfaction_reward(p: PreferenceVector, route_edge_codes: np.ndarray) -> float:
    """r_p: mean S_e over the route's edges."""
    if len(route_edge_codes) == 0:
        raise ValueError("satisfaction of an empty route is undefined; a route needs at least one edge")
    return float(edge_satisfaction(p, route_edge_codes).mean())


def satisfied_edge_share(p: PreferenceVector, route_edge_codes: np.ndarray, threshold: float = SATISFIED_EDGE_THRESHOLD) -> float:
    """Share of the route's edges with S_e > threshold."""
    if len(route_edge_codes) == 0:
        raise ValueError("an empty route has no edges to count")
    return float((edge_satisfaction(p, route_edge_codes) > threshold).mean())


def time_reward(ideal: float, actual: float) -> float:
    """r_t = 1 − erf(|T_i − T_a| / T_i); 0 for T_a = +inf (a route behind a standing queue), the limit."""
    if not (math.isfinite(ideal) and ideal > 0):
        raise ValueError(f"ideal time must be a positive number of seconds, got {ideal}; a route with no length has no time reward")
    if math.isnan(actual) or actual < 0:
        raise ValueError(f"actual time must be a number of seconds >= 0, got {actual}")
    return 1.0 - math.erf(abs(ideal - actual) / ideal)


def flow_reward(occupancy: np.ndarray) -> float:
    """r_f = 1 − mean occupancy over all edges of the network.

    Occupancies are clipped to [0, 1] first, so the component stays in [0, 1] whatever the
    caller passes (the bridge already clips SUMO's values to 0-1).
    """
    occupancy = np.asarray(occupancy, dtype=np.float64)
    if occupancy.size == 0:
        raise ValueError("flow reward needs the occupancy of at least one edge")
    if not np.all(np.isfinite(occupancy)):
        raise ValueError("occupancy contains NaN or infinite values; check the snapshot")
    return 1.0 - float(np.clip(occupancy, 0.0, 1.0).mean())


@dataclass(frozen=True)
class RewardWeights:
    """Weights ω of the three reward components (Eq. 3): each >= 0, summing to 1."""

    satisfaction: float
    """ω_p, weight of driver satisfaction r_p."""
    time: float
    """ω_t, weight of the time reward r_t."""
    flow: float
    """ω_f, weight of the global flow reward r_f."""

    GENERIC: ClassVar["RewardWeights"]
    PREFERENCE: ClassVar["RewardWeights"]

    def __post_init__(self) -> None:
        for name in ("satisfaction", "time", "flow"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
                raise ValueError(f"reward weight {name} must be a finite number >= 0, got {value!r}")
            object.__setattr__(self, name, float(value))
        total = self.satisfaction + self.time + self.flow
        if total == 0:
            raise ValueError("reward weights are all 0; at least one reward weight must be positive")
        # Every component is in [0, 1], so weights summing to 1 keep r in [0, 1], which the
        # candidate features (models.features.candidate_features) and the bundle loader rely on.
        # math.isclose's default 1e-9 is candidate_features' tolerance on r <= 1.
        if not math.isclose(total, 1.0):
            raise ValueError(
                f"reward weights do not sum to 1: satisfaction {self.satisfaction!r} + time {self.time!r} + "
                f"flow {self.flow!r} = {total!r}; divide each by {total!r} so that they add up to 1"
            )

    def to_dict(self) -> dict[str, float]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "RewardWeights":
        keys = {"satisfaction", "time", "flow"}
        if not isinstance(data, Mapping) or set(data) != keys:
            got = sorted(data) if isinstance(data, Mapping) else type(data).__name__
            raise ValueError(f"reward weights need exactly the keys {sorted(keys)}, got {got}")
        return cls(**{k: data[k] for k in keys})


# The paper's two training steps (Sec. V-A, V-B).
RewardWeights.GENERIC = RewardWeights(satisfaction=0.0, time=0.7, flow=0.3)
RewardWeights.PREFERENCE = RewardWeights(satisfaction=0.6, time=0.3, flow=0.1)


@dataclass
class RewardBreakdown:
    """The reward of one routing decision, by component.

    ``satisfaction`` is None when no preference was given (it cannot be computed then, and its
    weight must be 0).
    """

    satisfaction: float | None
    time: float
    flow: float
    total: float

    def to_dict(self) -> dict[str, float | None]:
        return asdict(self)


def route_reward(
    weights: RewardWeights,
    *,
    ideal_time: float,
    actual_time: float,
    occupancy: np.ndarray,
    preference: PreferenceVector | None = None,
    route_edge_codes: np.ndarray | None = None,
) -> RewardBreakdown:
    """r = ω_p r_p + ω_t r_t + ω_f r_f for one route.

    ``occupancy`` covers all edges of the network; ``route_edge_codes`` are the (n, 4) attribute
    codes of the route's edges, needed with ``preference``.
    """
    satisfaction: float | None = None
    if preference is not None:
        if route_edge_codes is None:
            raise ValueError("a preference needs route_edge_codes: the (n, 4) attribute codes of the route's edges")
        satisfaction = satisfaction_reward(preference, route_edge_codes)
    elif weights.satisfaction > 0:
        raise ValueError(f"satisfaction weight is {weights.satisfaction} but no preference vector was given")
    r_t = time_reward(ideal_time, actual_time)
    r_f = flow_reward(occupancy)
    total = weights.time * r_t + weights.flow * r_f + (weights.satisfaction * satisfaction if satisfaction is not None else 0.0)
    return RewardBreakdown(satisfaction=satisfaction, time=r_t, flow=r_f, total=total)


def route_reward_from_snapshot(
    weights: RewardWeights,
    network: RoadNetwork,
    snapshot: Snapshot,
    route_edges: np.ndarray,
    *,
    ideal_time: float,
    actual_time: float,
    preference: PreferenceVector | None = None,
) -> RewardBreakdown:
    """``route_reward`` with the edge codes and occupancy taken from a snapshot."""
    route_edges = np.asarray(route_edges, dtype=np.int64)
    if route_edges.size and (route_edges.min() < 0 or route_edges.max() >= network.num_edges):
        raise ValueError(f"route edge indices must be in 0..{network.num_edges - 1}")
    codes = edge_attribute_codes(network, snapshot)[route_edges] if preference is not None else None
    return route_reward(
        weights,
        ideal_time=ideal_time,
        actual_time=actual_time,
        occupancy=snapshot.occupancy,
        preference=preference,
        route_edge_codes=codes,
    )


def candidate_rewards(
    weights: RewardWeights,
    network: RoadNetwork,
    snapshot: Snapshot,
    candidates: Sequence[Any],
    *,
    ideal_time: float,
    preference: PreferenceVector | None = None,
) -> list[float]:
    """The total reward r of each candidate (``CandidatePath``: ``edges``, ``actual_time``) of one
    request, as ``route_reward_from_snapshot`` gives it.

    It runs on every scored request, so the shared parts are computed once: r_f (the same for
    every candidate) and S_e over all the candidates' edges in one vectorised pass.
    """
    if preference is None and weights.satisfaction > 0:
        raise ValueError(f"satisfaction weight is {weights.satisfaction} but no preference vector was given")
    routes = [np.asarray(path.edges, dtype=np.int64) for path in candidates]
    for edges in routes:
        if edges.size == 0:
            raise ValueError("satisfaction of an empty route is undefined; a route needs at least one edge")
        if edges.min() < 0 or edges.max() >= network.num_edges:
            raise ValueError(f"route edge indices must be in 0..{network.num_edges - 1}")
    r_f = snapshot.derived(("flow_reward",), lambda: flow_reward(snapshot.occupancy))
    r_p = [0.0] * len(routes)
    if preference is not None and routes:
        all_edges = np.concatenate(routes)
        s_e = edge_satisfaction(preference, edge_attribute_codes(network, snapshot)[all_edges])
        starts = np.cumsum([0] + [len(edges) for edges in routes[:-1]])
        r_p = (np.add.reduceat(s_e, starts) / [len(edges) for edges in routes]).tolist()
    return [
        weights.time * time_reward(ideal_time, float(path.actual_time)) + weights.flow * r_f + weights.satisfaction * satisfaction
        for path, satisfaction in zip(candidates, r_p)
    ]
