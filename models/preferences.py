"""Road environment vectors h and driver preference vectors p (paper Sec. IV-B).

Every edge at time t has h = (road type ζ, lanes ψ, complexity ν, traffic κ(t)); p names the
preferred value of each attribute plus the attributes the driver *prioritises* (those that must
match). Vocabularies (a value's code is its position): road_type straight/curved, lanes
one/two/three (three or more), complexity simple/complex, traffic low/high (high from
``TRAFFIC_HIGH_OCCUPANCY``). Each attribute is one-hot encoded, so the weighted cosine is the
weighted share of matching attributes, w_a = ``PRIORITY_WEIGHT`` if prioritised, else ``BASE_WEIGHT``:

    S_c = Σ_a w_a · [p_a = h_a] / Σ_a w_a

Design notes: docs/architecture.md#models-preferences
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from models.errors import PreferenceError
from models.network import RoadNetwork
from models.snapshot import Snapshot


ATTRIBUTES: tuple[str, ...] = ("road_type", "lanes", "complexity", "traffic")

VOCABULARY: dict[str, tuple[str, ...]] = {
    "road_type": ("straight", "curved"),
    "lanes": ("one", "two", "three"),
    "complexity": ("simple", "complex"),
    "traffic": ("low", "high"),
}

# Occupancy (the fraction of the edge's lanes covered by vehicles, without their min gaps, as the
# bridge publishes it) at which an edge's traffic counts as high. A triangular fundamental diagram
# for an urban lane reaches capacity (~1,800 veh/h, 0.5 veh/s, at a free speed of 50 km/h) at
# 0.5 / 13.9 = 0.036 veh/m, an occupancy of 0.036 * 5 m = 0.18 for 5 m cars; a standing queue
# (5 m car + 2.5 m SUMO minGap) reads 5 / 7.5 = 0.67. 0.3 is 0.06 veh/m, about 1.7 times the
# critical density: traffic counts as high only once a road is clearly past capacity and its
# vehicles queue, not at the capacity point itself. (It stays 0.3 because the shipped models'
# feature spec and rewards were trained with it.)
TRAFFIC_HIGH_OCCUPANCY = 0.3

BASE_WEIGHT = 1.0
PRIORITY_WEIGHT = 2.0
# An attribute the driver is indifferent to (a route-choice profile's "no preference") does not count.
INDIFFERENT_WEIGHT = 0.0

# Offsets of each attribute's one-hot block inside the encoded vector.
_BLOCK_START: dict[str, int] = {}
_offset = 0
for _name in ATTRIBUTES:
    _BLOCK_START[_name] = _offset
    _offset += len(VOCABULARY[_name])
ENCODED_SIZE = _offset
del _offset, _name


def _check_value(attribute: str, value: object) -> str:
    valid = VOCABULARY[attribute]
    if not isinstance(value, str) or value not in valid:
        raise PreferenceError(f"{attribute} must be one of {', '.join(valid)}; got {value!r}")
    return value


@dataclass(frozen=True)
class PreferenceVector:
    """A driver's preferred road environment and the attributes that must match.

    The four value fields use ``VOCABULARY``; ``priorities`` is a subset of ``ATTRIBUTES`` (order is
    kept, duplicates are rejected); ``indifferent`` names attributes the driver has no preference
    on (weight ``INDIFFERENT_WEIGHT``: their value does not count), disjoint from ``priorities``.
    Doubles as a model bundle's environment vector h_v.
    """

    road_type: str
    lanes: str
    complexity: str
    traffic: str
    priorities: tuple[str, ...] = field(default=())
    indifferent: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        for name in ATTRIBUTES:
            _check_value(name, getattr(self, name))
        if isinstance(self.priorities, str):
            raise PreferenceError(f"priorities must be a list of attribute names, got the string {self.priorities!r}")
        priorities = tuple(self.priorities)
        for name in priorities:
            if name not in ATTRIBUTES:
                raise PreferenceError(f"unknown priority {name!r}: priorities must be among {', '.join(ATTRIBUTES)}")
        if len(set(priorities)) != len(priorities):
            raise PreferenceError(f"priorities {list(priorities)} name an attribute twice")
        if isinstance(self.indifferent, str):
            raise PreferenceError(f"indifferent must be a list of attribute names, got the string {self.indifferent!r}")
        indifferent = tuple(self.indifferent)
        bad = [a for a in indifferent if a not in ATTRIBUTES or a in priorities or indifferent.count(a) > 1]
        if bad:
            raise PreferenceError(f"indifferent {list(indifferent)}: {bad[0]!r} is unknown, repeated or also a priority")
        if len(indifferent) == len(ATTRIBUTES):
            raise PreferenceError("a preference vector cannot be indifferent to every attribute; use no vector (the generic model)")
        object.__setattr__(self, "priorities", priorities)
        object.__setattr__(self, "indifferent", indifferent)

    @property
    def values(self) -> tuple[str, str, str, str]:
        return (self.road_type, self.lanes, self.complexity, self.traffic)

    @property
    def codes(self) -> np.ndarray:
        """(4,) int64 codes in ``ATTRIBUTES`` order."""
        return np.array([VOCABULARY[a].index(v) for a, v in zip(ATTRIBUTES, self.values)], dtype=np.int64)

    @property
    def weights(self) -> np.ndarray:
        """(4,) float64 per-attribute weights: PRIORITY_WEIGHT for prioritised attributes,
        INDIFFERENT_WEIGHT for indifferent ones, else BASE_WEIGHT."""
        return np.array([PRIORITY_WEIGHT if a in self.priorities else INDIFFERENT_WEIGHT if a in self.indifferent else BASE_WEIGHT
                         for a in ATTRIBUTES])

    @property
    def element_weights(self) -> np.ndarray:
        """(ENCODED_SIZE,) weights of the encoded vector: each attribute's weight over its block."""
        return np.repeat(self.weights, [len(VOCABULARY[a]) for a in ATTRIBUTES])

    def encode(self) -> np.ndarray:
        """(ENCODED_SIZE,) one-hot encoding of the preferred values."""
        return encode_codes(self.codes)

    def to_dict(self) -> dict[str, Any]:
        data: dict[str, Any] = {**{a: v for a, v in zip(ATTRIBUTES, self.values)}, "priorities": list(self.priorities)}
        if self.indifferent:  # only then, so that every vector without it keeps its old form
            data["indifferent"] = list(self.indifferent)
        return data

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "PreferenceVector":
        """Inverse of ``to_dict``; rejects missing or unknown keys by name."""
        if not isinstance(data, Mapping):
            raise PreferenceError(f"a preference vector must be an object with keys {', '.join(ATTRIBUTES)}; got {type(data).__name__}")
        missing = [a for a in ATTRIBUTES if a not in data]
        if missing:
            raise PreferenceError(f"preference vector lacks {', '.join(missing)} (needs {', '.join(ATTRIBUTES)})")
        unknown = sorted(set(data) - set(ATTRIBUTES) - {"priorities", "indifferent"})
        if unknown:
            raise PreferenceError(f"preference vector has unknown keys {unknown}; allowed: {', '.join(ATTRIBUTES)}, priorities, indifferent")
        lists = {key: data.get(key, ()) for key in ("priorities", "indifferent")}
        for key, value in lists.items():
            if not isinstance(value, (list, tuple)):
                raise PreferenceError(f"{key} must be a list of attribute names, got {value!r}")
        return cls(**{a: data[a] for a in ATTRIBUTES}, priorities=tuple(lists["priorities"]), indifferent=tuple(lists["indifferent"]))


# The paper's two driver preference models (Sec. V-B), both prioritising road type and lanes.
DPM_V1 = PreferenceVector("straight", "two", "simple", "low", priorities=("road_type", "lanes"))
DPM_V2 = PreferenceVector("straight", "one", "simple", "low", priorities=("road_type", "lanes"))


def encode_codes(codes: np.ndarray) -> np.ndarray:
    """One-hot encode (4,) or (n, 4) attribute codes to (ENCODED_SIZE,) or (n, ENCODED_SIZE) float64."""
    codes = np.asarray(codes)
    if codes.shape[-1:] != (len(ATTRIBUTES),):
        raise ValueError(f"attribute codes must have {len(ATTRIBUTES)} columns ({', '.join(ATTRIBUTES)}), got shape {codes.shape}")
    rows = codes.reshape(-1, len(ATTRIBUTES))
    out = np.zeros((len(rows), ENCODED_SIZE))
    for col, name in enumerate(ATTRIBUTES):
        size = len(VOCABULARY[name])
        column = rows[:, col]
        if column.size and (column.min() < 0 or column.max() >= size):
            raise ValueError(f"{name} codes must be in 0..{size - 1}, got {column.min()}..{column.max()}")
        out[np.arange(len(rows)), _BLOCK_START[name] + column] = 1.0
    return out.reshape(codes.shape[:-1] + (ENCODED_SIZE,))


def static_attribute_codes(network: RoadNetwork, edges: np.ndarray | None = None) -> np.ndarray:
    """(n, 3) int64 codes of road type, lanes and complexity (``VOCABULARY`` positions) of ``edges``
    (every edge when None): the attributes of h that do not change with the traffic."""
    picked = slice(None) if edges is None else np.asarray(edges, dtype=np.intp)
    return np.column_stack(
        [network.road_type[picked], np.clip(network.lanes[picked], 1, 3) - 1, network.complexity[picked]]
    ).astype(np.int64)


def edge_attribute_codes(network: RoadNetwork, snapshot: Snapshot) -> np.ndarray:
    """(E, 4) int64 codes of every edge's environment vector h at the snapshot's time (read-only;
    once per frozen snapshot)."""
    if snapshot.num_edges != network.num_edges:
        raise ValueError(
            f"snapshot has {snapshot.num_edges} edges but the network has {network.num_edges}; "
            "use a snapshot published for this network"
        )
    return snapshot.derived(("edge_codes", network.fingerprint), lambda: _edge_attribute_codes(network, snapshot))


def _edge_attribute_codes(network: RoadNetwork, snapshot: Snapshot) -> np.ndarray:
    codes = np.empty((network.num_edges, len(ATTRIBUTES)), dtype=np.int64)
    codes[:, :3] = static_attribute_codes(network)
    codes[:, 3] = snapshot.occupancy >= TRAFFIC_HIGH_OCCUPANCY
    codes.setflags(write=False)
    return codes


def cosine_similarity(a: np.ndarray, b: np.ndarray, weights: np.ndarray | None = None) -> float:
    """Weighted cosine Σ w a b / (sqrt(Σ w a²) sqrt(Σ w b²)); plain cosine when weights is None.

    The result is clipped to [-1, 1]: with non-negative weights the exact value lies there
    (Cauchy-Schwarz), but the two rounded square roots can overshoot by an ulp, e.g. a vector with
    itself under weights summing to 6 gives 1.0000000000000002, which the API would report as the
    model similarity. Negative values are possible for vectors with negative components.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"cosine_similarity needs two vectors of the same length, got shapes {a.shape} and {b.shape}")
    w = np.ones_like(a) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != a.shape:
        raise ValueError(f"weights have shape {w.shape}, expected {a.shape}")
    if np.any(w < 0) or not np.all(np.isfinite(w)):
        raise ValueError("cosine weights must be finite and non-negative")
    norm = math.sqrt(float(np.sum(w * a * a))) * math.sqrt(float(np.sum(w * b * b)))
    if norm == 0.0:
        raise ValueError("cosine similarity is undefined for a zero vector")
    return min(1.0, max(-1.0, float(np.sum(w * a * b)) / norm))


def preference_similarity(driver: PreferenceVector, model: PreferenceVector) -> float:
    """How well a model's environment vector h_v fits a driver's preferences p (driver's weights)."""
    return cosine_similarity(driver.encode(), model.encode(), driver.element_weights)


def most_similar(driver: PreferenceVector, models: Sequence[PreferenceVector]) -> int:
    """Index of the model whose h_v is most similar to the driver's p; the first one on ties."""
    if not models:
        raise ValueError("no preference models to choose from")
    scores = [preference_similarity(driver, m) for m in models]
    return int(np.argmax(scores))
