"""Driver behaviour: label edge traversals aggressive or normal, in bulk and live (paper Sec. IV-B).

A transparent threshold rule over the paper's four behaviour features (longitudinal and lateral
acceleration, time headway, speed): each sample is checked against five published indicators
(harsh acceleration, harsh braking, sharp turn, short headway, speeding; ``BehaviourThresholds``).
A traversal's score is the largest share / min share over the indicators, and it is aggressive
when the score is at least 1, i.e. when any indicator holds for at least its minimum share of the
samples. A traversal with little free movement (under ``min_free_share`` of its samples at
``free_speed_mps`` or faster) is ``uninformative`` unless it is aggressive anyway.
Design notes (thresholds and their sources): docs/architecture.md#models-behaviour
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from models.config_checks import check_numbers
from models.errors import TrajectoryError
from models.network import RoadNetwork
from models.trajectory import TrajectoryRecords

if TYPE_CHECKING:
    from models.profiling import DriverProfile

G = 9.80665  # m/s^2, standard gravity

INDICATORS: tuple[str, ...] = ("harsh_acceleration", "harsh_braking", "sharp_turn", "short_headway", "speeding")


class Behaviour(str, enum.Enum):
    """The two behaviour classes of the paper, plus "no evidence either way" for queued traversals."""

    NORMAL = "normal"
    AGGRESSIVE = "aggressive"
    UNINFORMATIVE = "uninformative"


@dataclass(frozen=True)
class BehaviourThresholds:
    """Thresholds of the aggressive-driving rule; defaults are the published values (docs/architecture.md#models-behaviour)."""

    harsh_acceleration_mps2: float = 0.35 * G
    """A sample accelerating at least this hard is a rapid start (0.35 g, Simons-Morton et al. 2011)."""
    harsh_braking_mps2: float = -0.45 * G
    """A sample decelerating at least this hard (a negative number) is hard braking (-0.45 g, ibid.)."""
    sharp_turn_mps2: float = 0.50 * G
    """A sample with at least this much lateral acceleration, either side, is a sharp turn (0.50 g, ibid.)."""
    short_headway_s: float = 1.0
    """A time headway below this is tailgating (Vogel 2003; half the 2-second rule)."""
    headway_min_speed_mps: float = 5.0
    """Headway counts only at or above this speed: in a creeping queue gap / speed is not a choice."""
    speeding_factor: float = 1.1
    """Speed above this multiple of the edge's speed limit is speeding (the 10 % enforcement margin)."""
    event_min_share: float = 0.05
    """Share of a traversal's samples that an event indicator must hold for to make it aggressive."""
    state_min_share: float = 0.10
    """Share of samples that a state indicator (headway, speeding) must hold for."""
    free_speed_mps: float = 5.0
    """A sample at or above this speed is free movement; the same 5 m/s below which headway is not a choice."""
    min_free_share: float = 0.3
    """A non-aggressive traversal with a smaller share of free samples is uninformative (0 disables the rule).
    Tuned on synthetic seeds 0-1 among 0.3 / 0.5 / 0.7 (docs/trajectories.md): 0.3 removes the queued
    traversals (8 % of them) and with them the wrong traffic answers; 0.5 and 0.7 also drop 19-25 % of
    traversals that were mostly fine, and with them evidence for the map attributes."""

    def __post_init__(self) -> None:
        # A NaN threshold compares False everywhere (the indicator never fires) and a min share of
        # 0 makes the score 0/0 = NaN, which is not >= 1: both would label everyone normal silently.
        checks = (
            ("harsh_acceleration_mps2", lambda v: v > 0, "> 0"),
            ("harsh_braking_mps2", lambda v: v < 0, "< 0 (a deceleration)"),
            ("sharp_turn_mps2", lambda v: v > 0, "> 0 (it is compared with abs(lateral acceleration))"),
            ("short_headway_s", lambda v: v > 0, "> 0"),
            ("headway_min_speed_mps", lambda v: v >= 0, ">= 0"),
            ("speeding_factor", lambda v: v > 0, "> 0"),
            ("event_min_share", lambda v: 0 < v <= 1, "in (0, 1] (the score divides by it)"),
            ("state_min_share", lambda v: 0 < v <= 1, "in (0, 1] (the score divides by it)"),
            ("free_speed_mps", lambda v: v >= 0, ">= 0"),
            ("min_free_share", lambda v: 0 <= v <= 1, "in [0, 1] (0 disables the uninformative label)"),
        )
        check_numbers("BehaviourThresholds", self, checks)

    @property
    def min_shares(self) -> np.ndarray:
        """Minimum share per indicator, in ``INDICATORS`` order."""
        e, s = self.event_min_share, self.state_min_share
        return np.array([e, e, e, s, s])


def sample_indicators(
    longitudinal_acceleration: np.ndarray,
    lateral_acceleration: np.ndarray,
    time_headway: np.ndarray,
    longitudinal_speed: np.ndarray,
    speed_limit: np.ndarray | float,
    thresholds: BehaviourThresholds = BehaviourThresholds(),
) -> np.ndarray:
    """(n, 5) bool: which indicator each sample meets, columns in ``INDICATORS`` order.

    ``time_headway`` is +inf with no leader; ``speed_limit`` NaN means unknown (never speeding).
    """
    acc = np.asarray(longitudinal_acceleration, dtype=np.float64)
    speed = np.asarray(longitudinal_speed, dtype=np.float64)
    limit = np.broadcast_to(np.asarray(speed_limit, dtype=np.float64), speed.shape)
    out = np.empty((len(acc), len(INDICATORS)), dtype=bool)
    out[:, 0] = acc >= thresholds.harsh_acceleration_mps2
    out[:, 1] = acc <= thresholds.harsh_braking_mps2
    out[:, 2] = np.abs(np.asarray(lateral_acceleration, dtype=np.float64)) >= thresholds.sharp_turn_mps2
    out[:, 3] = (np.asarray(time_headway, dtype=np.float64) < thresholds.short_headway_s) & (speed >= thresholds.headway_min_speed_mps)
    with np.errstate(invalid="ignore"):
        out[:, 4] = speed > thresholds.speeding_factor * limit  # NaN limit compares False
    return out


def free_movement_share(longitudinal_speed: np.ndarray, thresholds: BehaviourThresholds = BehaviourThresholds()) -> float:
    """Share of samples moving at ``free_speed_mps`` or faster (0 for no samples)."""
    speed = np.asarray(longitudinal_speed, dtype=np.float64)
    return float((speed >= thresholds.free_speed_mps).mean()) if len(speed) else 0.0


def behaviour_score(indicator_shares: np.ndarray, thresholds: BehaviourThresholds = BehaviourThresholds()) -> np.ndarray:
    """Score max_k share_k / min_share_k over the last axis; aggressive when >= 1."""
    return (np.asarray(indicator_shares, dtype=np.float64) / thresholds.min_shares).max(axis=-1)


@dataclass(frozen=True)
class BehaviourAssessment:
    """One traversal's (or one window's) label, score and per-indicator shares."""

    label: Behaviour
    score: float
    indicator_shares: dict[str, float]
    samples: int
    free_share: float = 1.0
    """Share of the samples at free-movement speed (``BehaviourThresholds.free_speed_mps``)."""

    @property
    def informative(self) -> bool:
        """Whether the traversal had enough free movement to say anything about the driver's style."""
        return self.label is not Behaviour.UNINFORMATIVE


def classify_traversal(
    longitudinal_acceleration: np.ndarray,
    lateral_acceleration: np.ndarray,
    time_headway: np.ndarray,
    longitudinal_speed: np.ndarray,
    speed_limit: float = math.nan,
    thresholds: BehaviourThresholds = BehaviourThresholds(),
) -> BehaviourAssessment:
    """Label one traversal (the samples of one edge, in order) by the rule in the module docstring."""
    flags = sample_indicators(longitudinal_acceleration, lateral_acceleration, time_headway, longitudinal_speed, speed_limit, thresholds)
    if not len(flags):
        raise ValueError("a traversal needs at least one sample")
    shares = flags.mean(axis=0)
    score = float(behaviour_score(shares, thresholds))
    free = free_movement_share(longitudinal_speed, thresholds)
    if score >= 1.0:
        label = Behaviour.AGGRESSIVE
    elif free < thresholds.min_free_share:
        label = Behaviour.UNINFORMATIVE
    else:
        label = Behaviour.NORMAL
    return BehaviourAssessment(
        label=label,
        score=score,
        indicator_shares={name: float(s) for name, s in zip(INDICATORS, shares)},
        samples=len(flags),
        free_share=free,
    )


@dataclass(eq=False)
class Traversals:
    """Edge traversals of a record set: maximal runs of consecutive samples on one edge, one trip,
    without a time gap. Sample rows ``start[i]:stop[i]`` of the records form traversal i.

    ``aggressive`` is score >= 1 whatever the free movement; ``free_share`` and ``constrained``
    (free share below ``BehaviourThresholds.min_free_share``) say whether the traversal had room
    for the driver's style to show. ``labels()`` combines them as ``classify_traversal`` does."""

    start: np.ndarray  # (T,) int64
    stop: np.ndarray  # (T,) int64, exclusive
    edge: np.ndarray  # (T,) int32
    time_start: np.ndarray  # (T,) float64, s
    time_end: np.ndarray  # (T,) float64, s
    indicator_shares: np.ndarray  # (T, 5) float64, INDICATORS order
    score: np.ndarray  # (T,) float64
    aggressive: np.ndarray  # (T,) bool
    mean_occupancy: np.ndarray  # (T,) float64, NaN where the records carry none
    free_share: np.ndarray  # (T,) float64, share of samples at free-movement speed
    constrained: np.ndarray  # (T,) bool, free_share below the thresholds' min_free_share
    entry_occupancy: np.ndarray | None = None  # (T,) float64, occupancy at the first sample (NaN: none)

    def __len__(self) -> int:
        return len(self.start)

    @classmethod
    def concatenate(cls, parts: Sequence["Traversals"], rows: Sequence[int]) -> "Traversals":
        """Join the traversals of consecutive record blocks; ``rows[i]`` is block i's number of rows,
        so that ``start``/``stop`` index the blocks as if they were concatenated."""
        if not parts:
            raise ValueError("concatenate needs at least one part")
        offsets = np.concatenate([[0], np.cumsum(rows[:-1], dtype=np.int64)]).astype(np.int64)
        joined = {}
        for f in dataclasses.fields(cls):
            values = [getattr(p, f.name) for p in parts]
            if f.name in ("start", "stop"):
                values = [v + off for v, off in zip(values, offsets)]
            if any(v is None for v in values):
                joined[f.name] = None
            else:
                joined[f.name] = np.concatenate(values)
        return cls(**joined)

    @property
    def samples(self) -> np.ndarray:
        return self.stop - self.start

    @property
    def time_mid(self) -> np.ndarray:
        return (self.time_start + self.time_end) / 2.0

    @property
    def uninformative(self) -> np.ndarray:
        """Constrained and not aggressive: the ``uninformative`` label."""
        return self.constrained & ~self.aggressive

    def labels(self) -> list[str]:
        return [Behaviour.AGGRESSIVE.value if a else Behaviour.UNINFORMATIVE.value if c else Behaviour.NORMAL.value
                for a, c in zip(self.aggressive, self.constrained)]


def traversal_bounds(records: TrajectoryRecords, max_gap_s: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """(start, stop) row ranges of the traversals; a new one starts on a new edge, trip, or after a gap."""
    n = len(records)
    if n == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    new = np.ones(n, dtype=bool)
    new[1:] = (np.diff(records.edge) != 0) | (np.diff(records.trip) != 0) | (np.diff(records.timestamp) > max_gap_s)
    start = np.flatnonzero(new).astype(np.int64)
    stop = np.append(start[1:], n).astype(np.int64)
    return start, stop


def classify_traversals(
    records: TrajectoryRecords,
    network: RoadNetwork,
    thresholds: BehaviourThresholds = BehaviourThresholds(),
    max_gap_s: float = 2.0,
) -> Traversals:
    """Split matched records into traversals and label each one, vectorised over all samples.

    ``max_gap_s``: a time gap longer than this between consecutive samples on the same edge splits
    the traversal (the driver left and came back, or the logger dropped out).
    """
    if len(records) and (records.edge < 0).any():
        raise TrajectoryError("classify_traversals needs every record on an edge; map-match positions first (read_trajectories does)")
    start, stop = traversal_bounds(records, max_gap_s)
    if not len(start):
        empty = np.zeros(0)
        return Traversals(start, stop, np.zeros(0, np.int32), empty, empty, np.zeros((0, len(INDICATORS))), empty, np.zeros(0, bool),
                          empty, empty, np.zeros(0, bool), empty)
    limit = network.speed_limit[records.edge]
    flags = sample_indicators(records.longitudinal_acceleration, records.lateral_acceleration, records.time_headway,
                              records.longitudinal_speed, limit, thresholds)
    counts = np.add.reduceat(flags.astype(np.int64), start, axis=0)
    size = (stop - start).astype(np.float64)
    shares = counts / size[:, None]
    score = behaviour_score(shares, thresholds)
    free = np.add.reduceat((records.longitudinal_speed >= thresholds.free_speed_mps).astype(np.int64), start) / size
    occ = records.occupancy
    known = ~np.isnan(occ)
    occ_sum = np.add.reduceat(np.where(known, occ, 0.0), start)
    occ_n = np.add.reduceat(known.astype(np.int64), start)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_occ = np.where(occ_n > 0, occ_sum / np.maximum(occ_n, 1), np.nan)
    return Traversals(
        start=start,
        stop=stop,
        edge=records.edge[start].copy(),
        time_start=records.timestamp[start].copy(),
        time_end=records.timestamp[stop - 1].copy(),
        indicator_shares=shares,
        score=score,
        aggressive=score >= 1.0,
        mean_occupancy=mean_occ,
        free_share=free,
        constrained=free < thresholds.min_free_share,
        entry_occupancy=occ[start].astype(np.float64),
    )


# ---- real-time estimate -----------------------------------------------------------------------


@dataclass(frozen=True)
class TelemetrySample:
    """One live sample: the Table II behaviour fields, plus the current edge's speed limit if known."""

    timestamp: float
    longitudinal_acceleration: float
    lateral_acceleration: float
    time_headway: float = math.inf
    longitudinal_speed: float = 0.0
    speed_limit: float = math.nan


def telemetry_from_mapping(data: Mapping[str, object]) -> TelemetrySample:
    """A TelemetrySample from a JSON-like mapping with the Table II names; null headway means no leader."""
    required = ("timestamp", "longitudinal_acceleration", "lateral_acceleration")
    missing = [k for k in required if data.get(k) is None]
    if missing:
        raise TrajectoryError(f"live sample lacks {', '.join(missing)}; send at least {', '.join(required)}")
    values: dict[str, float] = {}
    for name in TelemetrySample.__dataclass_fields__:
        if data.get(name) is None:
            continue
        try:
            values[name] = float(data[name])  # type: ignore[arg-type]
        except (TypeError, ValueError):
            raise TrajectoryError(f"live sample field {name!r} is not a number: {data[name]!r}") from None
    return TelemetrySample(**values)


@dataclass(frozen=True)
class EstimatorConfig:
    """Sliding-window settings of the live behaviour estimate."""

    window_s: float = 30.0
    """Samples older than this (relative to the newest) leave the window."""
    min_window_s: float = 5.0
    """The estimate is ``ready`` only once the window spans this long; before that it says normal."""
    min_expected_normal: float = 0.5
    """``diverges_from`` fires when the profile expects normal driving with at least this probability."""

    def __post_init__(self) -> None:
        checks = (
            ("window_s", lambda v: v > 0, "> 0"),
            ("min_window_s", lambda v: v >= 0, ">= 0"),
            ("min_expected_normal", lambda v: 0 <= v <= 1, "in [0, 1] (a probability)"),
        )
        check_numbers("EstimatorConfig", self, checks)
        # The window never spans more than window_s, so a longer minimum would never be ready.
        if self.min_window_s > self.window_s:
            raise ValueError(
                f"EstimatorConfig.min_window_s ({self.min_window_s!r}) must not exceed window_s ({self.window_s!r}): "
                "the window never spans longer than window_s, so the estimate would never be ready"
            )


@dataclass(frozen=True)
class BehaviourEstimate:
    """The current window's label and score; ``ready`` is false until the window is long enough."""

    label: Behaviour
    score: float
    ready: bool
    samples: int
    window_s: float
    indicator_shares: dict[str, float] = field(default_factory=dict)


class BehaviourEstimator:
    """Classifies a sliding window of live telemetry with the same rule as the traversal classifier.

    Keeps running indicator counts, so each ``update`` is O(1) amortised.
    """

    def __init__(self, thresholds: BehaviourThresholds = BehaviourThresholds(), config: EstimatorConfig = EstimatorConfig()) -> None:
        self.thresholds = thresholds
        self.config = config
        self._window: deque[tuple[float, np.ndarray]] = deque()
        self._counts = np.zeros(len(INDICATORS), dtype=np.int64)
        self._last: BehaviourEstimate = BehaviourEstimate(Behaviour.NORMAL, 0.0, False, 0, 0.0)

    def reset(self) -> None:
        self._window.clear()
        self._counts[:] = 0
        self._last = BehaviourEstimate(Behaviour.NORMAL, 0.0, False, 0, 0.0)

    @property
    def current(self) -> BehaviourEstimate:
        return self._last

    def update(self, sample: TelemetrySample | Mapping[str, float]) -> BehaviourEstimate:
        """Add one sample (in time order) and return the estimate over the window ending at it."""
        if isinstance(sample, Mapping):
            sample = telemetry_from_mapping(sample)
        values = (sample.timestamp, sample.longitudinal_acceleration, sample.lateral_acceleration, sample.longitudinal_speed)
        if not all(math.isfinite(v) for v in values):
            raise TrajectoryError(f"live sample {sample} has a non-finite value; send finite numbers (time_headway may be inf)")
        if self._window and sample.timestamp <= self._window[-1][0]:
            raise TrajectoryError(
                f"live sample at t={sample.timestamp:g} s is not after the previous one (t={self._window[-1][0]:g} s); "
                "send samples in time order, or reset() the estimator for a new trip"
            )
        flags = sample_indicators(
            np.array([sample.longitudinal_acceleration]), np.array([sample.lateral_acceleration]),
            np.array([sample.time_headway]), np.array([sample.longitudinal_speed]), sample.speed_limit, self.thresholds,
        )[0].astype(np.int64)
        self._window.append((sample.timestamp, flags))
        self._counts += flags
        horizon = sample.timestamp - self.config.window_s
        while self._window[0][0] < horizon:
            _, old = self._window.popleft()
            self._counts -= old
        n = len(self._window)
        span = self._window[-1][0] - self._window[0][0]
        shares = self._counts / n
        score = float(behaviour_score(shares, self.thresholds))
        ready = span >= self.config.min_window_s
        label = Behaviour.AGGRESSIVE if ready and score >= 1.0 else Behaviour.NORMAL
        self._last = BehaviourEstimate(label, score, ready, n, span, {k: float(v) for k, v in zip(INDICATORS, shares)})
        return self._last

    def expected_normal_share(self, profile: "DriverProfile", road: Mapping[str, str] | None = None) -> float:
        """How likely the profile says normal driving is, on this road (attribute -> value) or overall.

        On a road, the mean over its known attributes of the profile's normal share for that value
        (Laplace-smoothed counts); without a road, or with no evidence for any of its values, the
        driver's overall normal share.
        """
        if road:
            estimates = []
            for attribute, value in road.items():
                stats = profile.counts.get(attribute, {}).get(value)
                if stats and stats["traversals"] > 0:
                    estimates.append((stats["normal"] + 1.0) / (stats["traversals"] + 2.0))
            if estimates:
                return float(np.mean(estimates))
        return float(profile.normal_share)

    def diverges_from(self, profile: "DriverProfile", road: Mapping[str, str] | None = None) -> bool:
        """True when the driver drives aggressively now where their profile expects normal driving.

        The service re-plans on this: the current road is evidently not one the driver is at ease
        on, whatever the history said.
        """
        estimate = self._last
        if not estimate.ready or estimate.label is not Behaviour.AGGRESSIVE:
            return False
        return self.expected_normal_share(profile, road) >= self.config.min_expected_normal
