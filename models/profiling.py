"""Driver profiles: the preference vector p from a history, by one of two named methods.

``ProfilingConfig.method``: ``"route-choice"`` (the default) fits a path-size logit to the routes
the driver chose against their alternatives (models/route_choice.py); ``"normal-share"``, the
paper's rule, always runs too (``DriverProfile.baseline``; its counts feed the live behaviour
estimator). Both come out of :func:`profile_driver`, which the CLI and the trajectory upload call.
The normal-share rule joins each informative traversal with its edge's h (traffic as the driver
entered the edge) and prefers, per attribute, the value whose normal share k/n has the highest
Wilson lower bound (traffic compared within map strata); the confidence is the posterior
probability that it leads every other value.
Design notes: docs/architecture.md#models-profiling
"""

from __future__ import annotations

import io
import math
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from models.atomic_write import write_atomic
from models.behaviour import BehaviourThresholds, Traversals, classify_traversals
from models.errors import TrajectoryError, UnreachableError
from models.network import RoadNetwork
from models.preferences import ATTRIBUTES, TRAFFIC_HIGH_OCCUPANCY, VOCABULARY, PreferenceVector, static_attribute_codes
from models.route_choice import (
    NO_PREFERENCE, UNKNOWN, AlternativesFn, ConditionsLookup, RouteChoiceConfig, build_choices, fit_route_choice,
    trips_from_traversals,
)
from models.trajectory import (
    DEFAULT_CHUNK_ROWS, ParseReport, TrajectoryRecords, check_some_usable, iter_matched_blocks, new_report,
)

TRAFFIC_AT: tuple[str, ...] = ("entry", "mean")
ROUTE_CHOICE = "route-choice"
NORMAL_SHARE = "normal-share"
METHODS: tuple[str, ...] = (ROUTE_CHOICE, NORMAL_SHARE)

#: ``(edge indices, timestamps in s) -> traffic class per pair``: strings "low"/"high"/"unknown",
#: booleans (True = high), or integer codes (0 low, 1 high, -1 unknown).
TrafficLookup = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass(frozen=True)
class ProfilingConfig:
    """Evidence rules of the preference identifier."""

    min_traversals: int = 30
    """An attribute with fewer traversals carrying a known value is "unknown"."""
    min_value_traversals: int = 5
    """A value needs this many traversals to compete; at least two values must qualify."""
    min_confidence: float = 0.9
    """Below this confidence an attribute is "unknown"."""
    wilson_z: float = 1.96
    """z of the Wilson lower bound used to rank values (1.96: 95 % two-sided)."""
    min_traversal_samples: int = 5
    """Traversals with fewer samples (e.g. clipping a junction corner) are not counted at all."""
    count_constrained: bool = False
    """Count constrained (queued) traversals as evidence too; off by default (docs/architecture.md#models-profiling)."""
    priority_min_margin: float = 0.25
    """An attribute is a priority when its preferred value's normal share leads the next by this much."""
    traffic_high_occupancy: float = TRAFFIC_HIGH_OCCUPANCY
    """Occupancy (0-1) from which the records' own occupancy column counts as high traffic."""
    traffic_at: str = "entry"
    """When a traversal's traffic is read: "entry" (first sample / start time) or "mean" (mean over
    the samples / mid time); docs/architecture.md#models-profiling."""
    stratified_attributes: tuple[str, ...] = ("traffic",)
    """Attributes whose values are compared within strata of the map attributes (docs/architecture.md#models-profiling);
    empty: every attribute uses the marginal rule."""
    min_stratum_traversals: int = 3
    """A map stratum counts for a stratified comparison when both values have this many traversals in it."""
    method: str = ROUTE_CHOICE
    """Which method's answer the profile gives: "route-choice" or "normal-share" (module docstring)."""
    route_choice: RouteChoiceConfig = field(default_factory=RouteChoiceConfig)
    """Settings of the route-choice method."""
    min_usable_share: float = 0.5
    """A file with fewer usable rows than this share of its rows is refused (the report lists bad lines)."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.min_usable_share <= 1.0:
            raise ValueError(f"min_usable_share must be in 0..1, got {self.min_usable_share}")
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {', '.join(METHODS)}; got {self.method!r}")
        if self.traffic_at not in TRAFFIC_AT:
            raise ValueError(f"traffic_at must be one of {', '.join(TRAFFIC_AT)}; got {self.traffic_at!r}")
        unknown = [a for a in self.stratified_attributes if a not in ATTRIBUTES[3:]]
        if unknown:
            raise ValueError(f"stratified_attributes {unknown} are not time-varying attributes; only {list(ATTRIBUTES[3:])} "
                             "can be compared within strata of the map attributes")


def wilson_lower_bound(normal: float, total: float, z: float = 1.96) -> float:
    """Lower end of the Wilson score interval for a proportion normal/total (0 when total is 0)."""
    if total <= 0:
        return 0.0
    p = normal / total
    z2 = z * z
    centre = p + z2 / (2 * total)
    spread = z * math.sqrt(p * (1 - p) / total + z2 / (4 * total * total))
    return (centre - spread) / (1 + z2 / total)


def share_greater_probability(normal_a: float, total_a: float, normal_b: float, total_b: float) -> float:
    """P(share_a > share_b) for Beta(k+1, n-k+1) posteriors, by the normal approximation."""
    mean_a, mean_b = (normal_a + 1) / (total_a + 2), (normal_b + 1) / (total_b + 2)
    var_a = mean_a * (1 - mean_a) / (total_a + 3)
    var_b = mean_b * (1 - mean_b) / (total_b + 3)
    z = (mean_a - mean_b) / math.sqrt(var_a + var_b)
    return 0.5 * (1.0 + math.erf(z / math.sqrt(2.0)))


def stratified_greater_probability(normal_a: np.ndarray, total_a: np.ndarray, normal_b: np.ndarray, total_b: np.ndarray,
                                   min_traversals: int = 1) -> tuple[float, float, int]:
    """(P(share_a > share_b), pooled share difference, strata used) over strata of paired counts.

    Per stratum s: Beta(k+1, n-k+1) posterior means m and variances v of both shares (as in
    :func:`share_greater_probability`), d_s = m_a - m_b, var_s = v_a + v_b. Pooled over the strata
    where both values have ``min_traversals`` or more: d = sum(d_s / var_s) / sum(1 / var_s) with
    standard error 1 / sqrt(sum(1 / var_s)); the probability is Phi(d / se). The difference
    returned is the same weighted mean of the raw shares' differences k_a/n_a - k_b/n_b (the
    margin, in the units of the marginal rule's). No usable stratum: (0.5, 0.0, 0).
    """
    k_a, n_a = np.asarray(normal_a, np.float64), np.asarray(total_a, np.float64)
    k_b, n_b = np.asarray(normal_b, np.float64), np.asarray(total_b, np.float64)
    used = (n_a >= max(min_traversals, 1)) & (n_b >= max(min_traversals, 1))
    if not used.any():
        return 0.5, 0.0, 0
    k_a, n_a, k_b, n_b = k_a[used], n_a[used], k_b[used], n_b[used]
    mean_a, mean_b = (k_a + 1) / (n_a + 2), (k_b + 1) / (n_b + 2)
    variance = mean_a * (1 - mean_a) / (n_a + 3) + mean_b * (1 - mean_b) / (n_b + 3)
    weight = 1.0 / variance
    z = float((weight * (mean_a - mean_b)).sum() / weight.sum()) * math.sqrt(float(weight.sum()))
    raw_difference = float((weight * (k_a / n_a - k_b / n_b)).sum() / weight.sum())
    return 0.5 * (1.0 + math.erf(z / math.sqrt(2.0))), raw_difference, int(used.sum())


def _map_strata(attribute_codes: np.ndarray) -> np.ndarray:
    """One stratum id per traversal from its map attribute codes (road type, lanes, complexity)."""
    map_codes = attribute_codes[:, :3].astype(np.int64)
    sizes = [len(VOCABULARY[a]) for a in ATTRIBUTES[:3]]
    return (map_codes[:, 0] * sizes[1] + map_codes[:, 1]) * sizes[2] + map_codes[:, 2]


@dataclass
class DriverProfile:
    """A driver's identified preference vector with the evidence behind it.

    ``preferences`` maps each of ``ATTRIBUTES`` to a vocabulary value, ``"unknown"`` or (route
    choice only) ``"none"``, no preference; ``confidence`` is in [0, 1]; ``counts[attribute][value]``
    holds ``{"traversals": n, "normal": k}`` of the normal-share rule; ``reasons`` says why an
    attribute is unknown; ``constrained_traversals_skipped`` counts the queued traversals left out
    as no evidence. ``method`` names the method behind ``preferences`` and ``trips`` the choices
    it rests on (route choice); ``baseline`` holds the other method's answer when both ran, and
    ``route_choice`` the fit (weights, willingness, trips per attribute, trips left out).
    """

    preferences: dict[str, str]
    confidence: dict[str, float]
    traversals: int
    normal_share: float
    counts: dict[str, dict[str, dict[str, int]]]
    margins: dict[str, float] = field(default_factory=dict)
    priorities: tuple[str, ...] = ()
    reasons: dict[str, str] = field(default_factory=dict)
    records: int = 0
    hours: float = 0.0
    short_traversals_skipped: int = 0
    constrained_traversals_skipped: int = 0
    method: str = NORMAL_SHARE
    trips: int = 0
    baseline: dict[str, Any] | None = None
    route_choice: dict[str, Any] | None = None
    traffic_source: str = "none"
    """Where the traversals' traffic came from: the lookup's ``source_name`` ("lookup" unless it has
    one; the service's own record is "node live state"), "occupancy column" (the records' own), both
    ("lookup and occupancy column": the column where the lookup knew no row), or "none"."""

    @property
    def is_complete(self) -> bool:
        return all(self.preferences.get(a, UNKNOWN) != UNKNOWN for a in ATTRIBUTES)

    def to_preference_vector(self, fallback: Mapping[str, str] | PreferenceVector | None = None) -> PreferenceVector | None:
        """The preference vector for model selection.

        Unknown attributes take ``fallback``'s value when one is given (e.g. the generic model's
        environment vector); with no fallback, an incomplete profile gives None, so the caller
        falls back to the generic model rather than acting on a guess. "No preference" attributes
        become ``indifferent`` (weight 0, so their value, the fallback's or the vocabulary's first,
        does not count); a driver indifferent to everything gives None (the generic model).
        """
        values: dict[str, str] = {}
        indifferent = tuple(a for a in ATTRIBUTES if self.preferences.get(a) == NO_PREFERENCE)
        if len(indifferent) == len(ATTRIBUTES):
            return None
        for attribute in ATTRIBUTES:
            value = self.preferences.get(attribute, UNKNOWN)
            if value in (UNKNOWN, NO_PREFERENCE):
                if fallback is None:
                    if value == UNKNOWN:
                        return None
                    value = VOCABULARY[attribute][0]
                else:
                    value = getattr(fallback, attribute) if isinstance(fallback, PreferenceVector) else fallback[attribute]
            values[attribute] = value
        priorities = tuple(a for a in self.priorities if a not in indifferent)
        return PreferenceVector(**values, priorities=priorities, indifferent=indifferent)

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        data["priorities"] = list(self.priorities)
        return data

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "DriverProfile":
        fields_ = dict(data)
        fields_["priorities"] = tuple(fields_.get("priorities", ()))
        return cls(**fields_)

    def describe(self) -> str:
        """One line per attribute, for the CLI."""
        queued = f" ({self.constrained_traversals_skipped} queued ones not counted)" if self.constrained_traversals_skipped else ""
        lines = [f"{self.traversals} traversals{queued}, {self.normal_share:.0%} normal, {self.hours:.2f} h of driving, "
                 f"traffic from {self.traffic_source}",
                 f"method {self.method}" + (f", from {self.trips} trips with alternatives" if self.method == ROUTE_CHOICE else "")]
        baseline = (self.baseline or {}).get("preferences", {})
        for attribute in ATTRIBUTES:
            value = self.preferences.get(attribute, UNKNOWN)
            why = f" ({self.reasons[attribute]})" if attribute in self.reasons else ""
            beside = f"  [{self.baseline['method']}: {baseline[attribute]}]" if attribute in baseline else ""  # type: ignore[index]
            lines.append(f"{attribute:<11} {value:<9} confidence {self.confidence.get(attribute, 0.0):.2f}{why}{beside}")
        return "\n".join(lines)


class OccupancyLog:
    """Traffic lookup from a log of occupancy: ``occupancy[i, e]`` (0-1) held from ``times[i]`` on.

    A traversal takes the latest log row at or before its time; before the first row it is unknown,
    and so it is when that row is more than ``max_age_s`` older (None: a row holds for ever).
    ``travel_time`` (same shape, s), when given, times the alternatives of the route-choice method
    (:meth:`travel_time_at`); without it they take free-flow times.
    """

    def __init__(self, times: np.ndarray, occupancy: np.ndarray, high_occupancy: float = TRAFFIC_HIGH_OCCUPANCY,
                 travel_time: np.ndarray | None = None, max_age_s: float | None = None, source_name: str = "lookup") -> None:
        if max_age_s is not None and not max_age_s > 0:
            raise ValueError(f"max_age_s must be positive or None, got {max_age_s}")
        self.max_age_s = max_age_s
        self.source_name = source_name
        """What a profile's ``traffic_source`` calls this log."""
        self.times = np.asarray(times, dtype=np.float64)
        self.occupancy = np.asarray(occupancy, dtype=np.float32)
        if self.occupancy.ndim != 2 or self.occupancy.shape[0] != len(self.times):
            raise ValueError(f"occupancy must be (len(times), edges), got {self.occupancy.shape} for {len(self.times)} times")
        if len(self.times) > 1 and (np.diff(self.times) <= 0).any():
            raise ValueError("occupancy log times must increase")
        if travel_time is not None and np.shape(travel_time) != self.occupancy.shape:
            raise ValueError(f"travel_time must have the occupancy's shape {self.occupancy.shape}, got {np.shape(travel_time)}")
        self.travel_time = None if travel_time is None else np.asarray(travel_time, dtype=np.float32)
        self.high_occupancy = high_occupancy

    def save(self, path: str | Path) -> Path:
        """Write the log as .npz (``times``, ``occupancy``, ``high_occupancy``, and when set
        ``travel_time`` and ``max_age_s``), atomically."""
        arrays = {"times": self.times, "occupancy": self.occupancy, "high_occupancy": np.float64(self.high_occupancy)}
        if self.max_age_s is not None:
            arrays["max_age_s"] = np.float64(self.max_age_s)
        if self.travel_time is not None:
            arrays["travel_time"] = self.travel_time
        buffer = io.BytesIO()
        np.savez(buffer, **arrays)
        write_atomic(Path(path), buffer.getvalue())
        return Path(path)

    @classmethod
    def load(cls, path: str | Path, num_edges: int | None = None) -> "OccupancyLog":
        """Read a log written by :meth:`save`; TrajectoryError (with the fix) when it is not one or,
        given ``num_edges``, holds another number of edges than the network."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {k: np.asarray(data[k]) for k in data.files}
        except FileNotFoundError:
            raise TrajectoryError(f"traffic log {path} does not exist") from None
        except (OSError, ValueError) as exc:
            raise TrajectoryError(f"traffic log {path} is not an .npz written by OccupancyLog.save: {exc}") from None
        if "times" not in arrays or "occupancy" not in arrays:
            raise TrajectoryError(f"traffic log {path} lacks {'times' if 'times' not in arrays else 'occupancy'}; "
                                  "write it with OccupancyLog.save")
        if num_edges is not None and (arrays["occupancy"].ndim != 2 or arrays["occupancy"].shape[1] != num_edges):
            raise TrajectoryError(f"traffic log {path} has occupancy of shape {arrays['occupancy'].shape}, but the network "
                                  f"has {num_edges} edges; use a log recorded on this network")
        try:
            scalars = {k: float(arrays[k]) for k in ("high_occupancy", "max_age_s") if k in arrays}
            return cls(arrays["times"], arrays["occupancy"], travel_time=arrays.get("travel_time"), **scalars)
        except ValueError as exc:
            raise TrajectoryError(f"traffic log {path}: {exc}") from None

    def travel_time_at(self, time_s: float) -> np.ndarray | None:
        """(E,) travel times of the log row held at ``time_s``; None without a travel-time log or before it."""
        row = int(self._rows(np.array([time_s], np.float64))[0])
        return None if self.travel_time is None or row < 0 else self.travel_time[row].astype(np.float64)

    def _rows(self, timestamps: np.ndarray) -> np.ndarray:
        """The log row held at each time; -1 before the first row or past ``max_age_s``."""
        row = np.searchsorted(self.times, timestamps, side="right") - 1
        if self.max_age_s is not None and len(self.times):
            row[(row >= 0) & (timestamps - self.times[np.maximum(row, 0)] > self.max_age_s)] = -1
        return row

    def __call__(self, edges: np.ndarray, timestamps: np.ndarray) -> np.ndarray:
        row = self._rows(np.asarray(timestamps, dtype=np.float64))
        codes = np.full(len(row), -1, dtype=np.int8)
        ok = row >= 0
        codes[ok] = self.occupancy[row[ok], np.asarray(edges)[ok]] >= self.high_occupancy
        return codes


def _traffic_codes(values: np.ndarray, expected: int) -> np.ndarray:
    values = np.asarray(values)
    if values.shape != (expected,):
        raise ValueError(f"traffic lookup returned shape {values.shape}, expected ({expected},) - one class per traversal")
    if values.dtype == bool:
        return values.astype(np.int8)
    if values.dtype.kind in "iu":
        if values.size and (values.min() < -1 or values.max() > 1):
            raise ValueError("traffic lookup integer codes must be 0 (low), 1 (high) or -1 (unknown)")
        return values.astype(np.int8)
    if values.dtype.kind in "UO":
        vocab = {"low": 0, "high": 1, UNKNOWN: -1}
        try:
            return np.array([vocab[str(v)] for v in values], dtype=np.int8)
        except KeyError as exc:
            raise ValueError(f"traffic lookup returned {exc.args[0]!r}; use 'low', 'high' or 'unknown'") from None
    raise ValueError(f"traffic lookup returned {values.dtype} values; return 'low'/'high', booleans (high), "
                     "or wrap occupancy in OccupancyLog")


def traversal_attribute_codes(
    traversals: Traversals, network: RoadNetwork, traffic: TrafficLookup | None = None,
    high_occupancy: float = TRAFFIC_HIGH_OCCUPANCY, traffic_at: str = "entry",
) -> np.ndarray:
    """(T, 4) int8 codes of each traversal's environment vector h (``VOCABULARY`` positions; -1 unknown).

    ``traffic_at``: "entry" reads traffic at the traversal's start (lookup) or first sample
    (occupancy column), "mean" at its mid time or as the mean over its samples. The lookup answers
    where it knows the time; the records' occupancy column, where they have one, fills the rest.
    """
    return _attribute_codes(traversals, network, *traffic_codes_by_source(traversals, traffic, high_occupancy, traffic_at))


def _attribute_codes(traversals: Traversals, network: RoadNetwork, column: np.ndarray, looked_up: np.ndarray | None) -> np.ndarray:
    codes = np.empty((len(traversals), len(ATTRIBUTES)), dtype=np.int8)
    codes[:, :3] = static_attribute_codes(network, traversals.edge)
    codes[:, 3] = column if looked_up is None else np.where(looked_up >= 0, looked_up, column)
    return codes


def traffic_codes_by_source(
    traversals: Traversals, traffic: TrafficLookup | None, high_occupancy: float = TRAFFIC_HIGH_OCCUPANCY, traffic_at: str = "entry",
) -> tuple[np.ndarray, np.ndarray | None]:
    """Each traversal's traffic code (1 high, 0 low, -1 unknown) from the records' occupancy column,
    and from the lookup (None without one); see :func:`traversal_attribute_codes`."""
    if traffic_at not in TRAFFIC_AT:
        raise ValueError(f"traffic_at must be one of {', '.join(TRAFFIC_AT)}; got {traffic_at!r}")
    entry = traffic_at == "entry"
    occ = traversals.entry_occupancy if entry and traversals.entry_occupancy is not None else traversals.mean_occupancy
    column = np.where(np.isnan(occ), -1, occ >= high_occupancy).astype(np.int8)
    if traffic is None:
        return column, None
    return column, _traffic_codes(traffic(traversals.edge, traversals.time_start if entry else traversals.time_mid), len(traversals))


def _stratified_choice(attribute_codes: np.ndarray, col: int, normal: np.ndarray, eligible: list[int],
                       config: ProfilingConfig) -> tuple[int, float, float]:
    """(best value, confidence, pooled margin) of one attribute compared within map strata; best -1: no stratum."""
    column = attribute_codes[:, col]
    known = (column >= 0) & (attribute_codes[:, :3] >= 0).all(axis=1)
    strata = _map_strata(attribute_codes)
    stratum_count = int(np.prod([len(VOCABULARY[a]) for a in ATTRIBUTES[:3]]))
    n = np.zeros((len(VOCABULARY[ATTRIBUTES[col]]), stratum_count))
    k = np.zeros_like(n)
    np.add.at(n, (column[known], strata[known]), 1)
    np.add.at(k, (column[known & normal], strata[known & normal]), 1)
    best, best_conf, best_margin, any_used = -1, -1.0, 0.0, False
    for i in eligible:
        pairs = [stratified_greater_probability(k[i], n[i], k[j], n[j], config.min_stratum_traversals)
                 for j in eligible if j != i]
        if all(used == 0 for _, _, used in pairs):
            continue
        any_used = True
        conf = min(p for p, _, used in pairs if used)
        if conf > best_conf:
            best, best_conf, best_margin = i, conf, min(d for _, d, used in pairs if used)
    return (best, best_conf, float(best_margin)) if any_used else (-1, 0.0, 0.0)


def identify_preferences(attribute_codes: np.ndarray, aggressive: np.ndarray, config: ProfilingConfig = ProfilingConfig()) -> DriverProfile:
    """The normal-share rule (docs/architecture.md#models-profiling) on (T, 4) attribute codes and (T,) aggressive labels."""
    attribute_codes = np.asarray(attribute_codes)
    normal = ~np.asarray(aggressive, dtype=bool)
    preferences: dict[str, str] = {}
    confidence: dict[str, float] = {}
    counts: dict[str, dict[str, dict[str, int]]] = {}
    margins: dict[str, float] = {}
    reasons: dict[str, str] = {}
    for col, attribute in enumerate(ATTRIBUTES):
        vocab = VOCABULARY[attribute]
        column = attribute_codes[:, col]
        n = np.bincount(column[column >= 0], minlength=len(vocab))[: len(vocab)]
        k = np.bincount(column[(column >= 0) & normal], minlength=len(vocab))[: len(vocab)]
        counts[attribute] = {v: {"traversals": int(n[i]), "normal": int(k[i])} for i, v in enumerate(vocab)}
        eligible = [i for i in range(len(vocab)) if n[i] >= config.min_value_traversals]
        preferences[attribute], confidence[attribute] = UNKNOWN, 0.0
        if n.sum() < config.min_traversals:
            reasons[attribute] = f"only {int(n.sum())} traversals with a known {attribute}, need {config.min_traversals}"
            continue
        if len(eligible) < 2:
            seen = ", ".join(f"{vocab[i]}: {int(n[i])}" for i in range(len(vocab)))
            reasons[attribute] = f"fewer than two values with {config.min_value_traversals}+ traversals ({seen}); nothing to compare"
            continue
        if attribute in config.stratified_attributes:
            best, conf, margins[attribute] = _stratified_choice(attribute_codes, col, normal, eligible, config)
            if best < 0:
                reasons[attribute] = (f"no map stratum with {config.min_stratum_traversals}+ traversals of two "
                                      f"{attribute} values; nothing to compare")
                continue
        else:
            best = max(eligible, key=lambda i: wilson_lower_bound(k[i], n[i], config.wilson_z))
            others = [i for i in eligible if i != best]
            conf = min(share_greater_probability(k[best], n[best], k[i], n[i]) for i in others)
            margins[attribute] = float(k[best] / n[best] - max(k[i] / n[i] for i in others))
        confidence[attribute] = conf
        if conf < config.min_confidence:
            reasons[attribute] = f"confidence {conf:.2f} below {config.min_confidence:g}"
            continue
        preferences[attribute] = vocab[best]
    priorities = tuple(sorted(
        (a for a in ATTRIBUTES if preferences[a] != UNKNOWN and margins.get(a, 0.0) >= config.priority_min_margin),
        key=lambda a: -margins[a],
    ))
    total = len(normal)
    return DriverProfile(
        preferences=preferences,
        confidence=confidence,
        traversals=int(total),
        normal_share=float(normal.mean()) if total else 0.0,
        counts=counts,
        margins=margins,
        priorities=priorities,
        reasons=reasons,
    )


def route_conditions(network: RoadNetwork, traffic: TrafficLookup | None) -> ConditionsLookup | None:
    """The route-choice method's conditions at a trip's start: travel times (an ``OccupancyLog``'s,
    else free flow) and every edge's traffic class from ``traffic``; None without a traffic source."""
    if traffic is None:
        return None
    edges = np.arange(network.num_edges)
    free_flow = network.free_flow_time.astype(np.float64)

    def lookup(time_s: float) -> tuple[np.ndarray, np.ndarray]:
        codes = _traffic_codes(traffic(edges, np.full(len(edges), time_s)), len(edges))
        times = traffic.travel_time_at(time_s) if isinstance(traffic, OccupancyLog) else None
        return (free_flow if times is None else times), codes

    return lookup


def candidate_alternatives(network: RoadNetwork, k: int) -> AlternativesFn:
    """Alternatives as the planner makes them: ``models.paths`` K candidates from a trip's first
    edge to its last, under the given travel times."""
    from models.paths import CandidateGenerator  # scipy's csgraph; only the route-choice method needs it
    from models.snapshot import Snapshot

    generator = CandidateGenerator(network)
    base = Snapshot.free_flow(network)

    def alternatives(first_edge: int, last_edge: int, edge_time: np.ndarray) -> list[np.ndarray]:
        if first_edge == last_edge:  # a round trip back onto its first edge: no route between to compare
            return []
        base.travel_time = np.asarray(edge_time, np.float32)
        try:
            return [path.edges for path in generator.candidates_between_edges(first_edge, last_edge, base, k)]
        except UnreachableError:
            return []

    return alternatives


def profile_driver(
    records: TrajectoryRecords,
    network: RoadNetwork,
    traffic: TrafficLookup | None = None,
    *,
    thresholds: BehaviourThresholds = BehaviourThresholds(),
    config: ProfilingConfig = ProfilingConfig(),
    alternatives: AlternativesFn | None = None,
) -> DriverProfile:
    """Classify every traversal of matched records and identify the driver's preference vector
    (:func:`profile_traversals`); ``alternatives`` replaces the K-candidate generator (tests)."""
    traversals = classify_traversals(records, network, thresholds)
    return profile_traversals(traversals, records.trip[traversals.start], len(records), network, traffic,
                              config=config, alternatives=alternatives)


def profile_traversals(
    traversals: Traversals,
    trip: np.ndarray,
    records: int,
    network: RoadNetwork,
    traffic: TrafficLookup | None = None,
    *,
    config: ProfilingConfig = ProfilingConfig(),
    alternatives: AlternativesFn | None = None,
) -> DriverProfile:
    """Identify the driver's preference vector from classified traversals.

    ``trip`` is each traversal's trip code and ``records`` the number of records behind them. The
    normal-share rule always runs (its counts serve the live estimator); with
    ``config.method == "route-choice"`` the route-choice fit gives the answer and the rule's answer
    goes to ``baseline``. A ``traffic`` lookup answers where it knows a traversal's time and the
    records' occupancy column fills the rest; one that knows none of them (a log of another day,
    or of another clock) is no source at all, and route choice then has no traffic either.
    """
    column, looked_up = traffic_codes_by_source(traversals, traffic, config.traffic_high_occupancy, config.traffic_at)
    missed = looked_up is not None and not (looked_up >= 0).any()  # a log of another day or clock
    if missed:
        traffic, looked_up = None, None
    from_lookup = looked_up is not None and bool((looked_up >= 0).any())
    from_column = bool((column >= 0).any() if looked_up is None else ((column >= 0) & (looked_up < 0)).any())
    long_enough = traversals.samples >= config.min_traversal_samples
    constrained = long_enough & traversals.constrained & (not config.count_constrained)
    counted = long_enough & ~constrained
    codes = _attribute_codes(traversals, network, column, looked_up)
    profile = identify_preferences(codes[counted], traversals.aggressive[counted], config)
    profile.records = int(records)
    profile.hours = float((traversals.time_end - traversals.time_start).sum() / 3600.0)
    profile.short_traversals_skipped = int((~long_enough).sum())
    profile.constrained_traversals_skipped = int(constrained.sum())
    lookup = getattr(traffic, "source_name", "lookup")
    profile.traffic_source = (f"{lookup} and occupancy column" if from_lookup and from_column else lookup if from_lookup
                              else "occupancy column" if from_column else "none")
    if config.method == NORMAL_SHARE:
        return profile
    settings = config.route_choice
    trips, skipped = trips_from_traversals(traversals.edge, traversals.time_start, traversals.time_end, trip, network, settings)
    choices = build_choices(trips, network, alternatives or candidate_alternatives(network, settings.k),
                            route_conditions(network, traffic))
    choices.skipped.update(skipped)
    fit = fit_route_choice(choices, settings)
    if traffic is None:
        fit.preferences["traffic"], fit.confidence["traffic"] = UNKNOWN, 0.0
        fit.reasons["traffic"] = ("the traffic log holds none of the history's times, so the alternatives have no traffic "
                                  "(give a log of the same clock and day)" if missed else
                                  "no traffic source for the alternatives (give an occupancy log)")
    profile.baseline = {"method": NORMAL_SHARE, "preferences": profile.preferences, "confidence": profile.confidence,
                        "reasons": profile.reasons, "priorities": list(profile.priorities)}
    profile.preferences, profile.confidence, profile.reasons = fit.preferences, fit.confidence, fit.reasons
    profile.priorities = fit.priorities
    profile.method, profile.trips = ROUTE_CHOICE, fit.trips
    profile.route_choice = {"coefficients": fit.coefficients, "willingness": fit.willingness,
                            "informative_trips": fit.informative_trips, "trips_left_out": fit.skipped_trips,
                            "log_likelihood": round(fit.log_likelihood, 4), "null_log_likelihood": round(fit.null_log_likelihood, 4)}
    return profile


def check_usable_share(report: ParseReport, min_share: float) -> None:
    """TrajectoryError, with the first bad lines, when under ``min_share`` of the file's rows are usable."""
    share = report.usable_rows / report.total_rows if report.total_rows else 0.0
    if share < min_share:
        raise TrajectoryError(f"only {share:.2%} of the rows are usable, fewer than the {min_share:.0%} required; "
                              f"fix the file or lower the share ({report.summary()})")


def profile_trajectory_file(
    path: str | Path,
    network: RoadNetwork,
    traffic: TrafficLookup | None = None,
    *,
    thresholds: BehaviourThresholds = BehaviourThresholds(),
    config: ProfilingConfig = ProfilingConfig(),
    chunk_rows: int = DEFAULT_CHUNK_ROWS,
    alternatives: AlternativesFn | None = None,
) -> tuple[DriverProfile, ParseReport]:
    """Read, map-match and profile one driver's trajectory file (what the CLI and service call).

    The file is streamed in blocks of whole trips (``iter_matched_blocks``): only the traversals
    are kept, so memory does not grow with the file's rows. Raises TrajectoryError when under
    ``config.min_usable_share`` of the rows are usable. ``alternatives`` as in :func:`profile_driver`."""
    report = new_report(path)
    parts: list[Traversals] = []
    trips: list[np.ndarray] = []
    rows: list[int] = []
    for block in iter_matched_blocks(path, network, report, chunk_rows=chunk_rows):
        traversals = classify_traversals(block, network, thresholds)
        parts.append(traversals)
        trips.append(block.trip[traversals.start])
        rows.append(len(block))
    check_some_usable(report)
    check_usable_share(report, config.min_usable_share)
    traversals = Traversals.concatenate(parts, rows)
    return profile_traversals(traversals, np.concatenate(trips), report.usable_rows, network, traffic, config=config,
                              alternatives=alternatives), report
