"""Preferences from revealed route choice: a path-size logit over route attributes, fitted per driver.

Each trip is a choice between the route driven and the alternatives from the same first to the same
last edge (``models.paths`` candidates at free flow and at that time's travel times). Utility:

    V = b_time * (-log(F / F_min)) + b_delay * (-(log(T / F) - min log(T / F)))
        + b_ps * log(PS) + sum over attribute values v of b_v * share_v

F free-flow time, T travel time, PS the path size, share_v the share of free-flow time on value v
(the first value of each attribute is the reference). Fitted by maximum likelihood with a small
ridge term; b_v / b_time is the value's willingness.
Design notes: docs/architecture.md#models-route-choice
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from statistics import NormalDist

import numpy as np

from models.network import RoadNetwork
from models.paths import QUEUE_DISCHARGE_SPEED_MPS
from models.preferences import ATTRIBUTES, VOCABULARY, static_attribute_codes

UNKNOWN = "unknown"
NO_PREFERENCE = "none"
TIME_FEATURE = "time"
DELAY_FEATURE = "delay"
PATH_SIZE_FEATURE = "path_size"

#: Non-reference values of each attribute: one feature (time share) each, in ATTRIBUTES order.
ATTRIBUTE_FEATURES: tuple[tuple[str, str], ...] = tuple((a, v) for a in ATTRIBUTES for v in VOCABULARY[a][1:])
FEATURES: tuple[str, ...] = (TIME_FEATURE, DELAY_FEATURE, PATH_SIZE_FEATURE) + tuple(f"{a}={v}" for a, v in ATTRIBUTE_FEATURES)
#: Column of the first attribute feature.
ATTRIBUTE_START = 3

#: ``time in s -> (travel time per edge in s (E,), traffic code per edge (E,): 0 low, 1 high, -1 unknown)``.
ConditionsLookup = Callable[[float], tuple[np.ndarray, np.ndarray]]
#: ``(first edge, last edge, travel times (E,)) -> alternative routes (edge arrays from first to last edge)``.
AlternativesFn = Callable[[int, int, np.ndarray], list[np.ndarray]]


@dataclass(frozen=True)
class RouteChoiceConfig:
    """Evidence rules and fit settings of the route-choice profiler."""

    k: int = 4
    """Candidate paths asked for per trip (models.paths), besides the route driven."""
    min_trip_edges: int = 3
    """A trip whose driven route has fewer edges is no route choice and is left out."""
    trip_gap_s: float = 300.0
    """A time gap longer than this inside one trip id starts a new trip (histories without trip ids)."""
    min_trips: int = 15
    """With fewer usable choices every attribute is unknown."""
    min_informative_trips: int = 8
    """An attribute needs this many choices whose alternatives differ in it by ``min_feature_range``."""
    min_feature_range: float = 0.1
    """Least spread of an attribute's time share across a choice set for the choice to inform it."""
    ridge: float = 0.05
    """L2 penalty on the attribute and path-size weights (keeps them finite when a value separates the choices)."""
    time_ridge: float = 0.001
    """L2 penalty on the time and delay weights: small, since log-time differences are small numbers
    (0.01-0.5), but not 0, so that a driver who always takes the fastest route still gets a finite fit."""
    bootstrap: int = 200
    """Bootstrap resamples of the trips for the confidences."""
    seed: int = 0
    """Seed of the bootstrap, so a profile is reproducible."""
    min_confidence: float = 0.9
    """Below this share of resamples agreeing on the preferred value an attribute is unknown."""
    indifference_log_time: float = 0.05
    """An attribute is "no preference" when, at ``indifference_quantile`` confidence, no value is
    worth more than this log-time (0.05: a detour of about 5 %) over another."""
    indifference_quantile: float = 0.9
    """One-sided confidence of that bound (from the fit's covariance; 0.9: 1.28 standard errors)."""
    priority_min_willingness: float = 0.15
    """A known attribute whose preferred value leads the next by this log-time is a priority."""

    def __post_init__(self) -> None:
        if self.k < 1 or self.min_trip_edges < 1 or self.bootstrap < 10:
            raise ValueError("k and min_trip_edges must be >= 1 and bootstrap >= 10")
        if not (0.0 < self.min_confidence <= 1.0 and 0.0 < self.indifference_quantile < 1.0):
            raise ValueError("min_confidence must be in (0, 1] and indifference_quantile in (0, 1)")
        if min(self.ridge, self.time_ridge, self.indifference_log_time) < 0:
            raise ValueError("ridge, time_ridge and indifference_log_time must be >= 0")

    @property
    def penalties(self) -> np.ndarray:
        """(F,) ridge of each weight in ``FEATURES`` order."""
        return np.array([self.time_ridge, self.time_ridge] + [self.ridge] * (len(FEATURES) - 2))


# ---- the logit ----------------------------------------------------------------------------------


def logit_log_likelihood(beta: np.ndarray, x: np.ndarray, mask: np.ndarray, chosen: np.ndarray,
                         weights: np.ndarray | None = None) -> float:
    """Sum over choices n of w_n log P(chosen_n), P_j = exp(x_j b) / sum over available j of exp(x_j b).

    ``x`` (N, J, F) features, ``mask`` (N, J) available alternatives, ``chosen`` (N,) index.
    """
    v = np.where(mask, x @ beta, -np.inf)
    top = v.max(axis=1, keepdims=True)
    log_p = v - top - np.log(np.exp(v - top).sum(axis=1, keepdims=True))
    w = np.ones(len(chosen)) if weights is None else weights
    return float((w * log_p[np.arange(len(chosen)), chosen]).sum())


def _gradient_hessian(beta: np.ndarray, x: np.ndarray, mask: np.ndarray, chosen: np.ndarray,
                      weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    v = np.where(mask, x @ beta, -np.inf)
    p = np.exp(v - v.max(axis=1, keepdims=True))
    p /= p.sum(axis=1, keepdims=True)
    mean = np.einsum("nj,njf->nf", p, x)
    gradient = (weights[:, None] * (x[np.arange(len(chosen)), chosen] - mean)).sum(axis=0)
    centred = x - mean[:, None, :]
    hessian = -np.einsum("n,nj,njf,njg->fg", weights, p, centred, centred)
    return gradient, hessian


def logit_covariance(beta: np.ndarray, x: np.ndarray, mask: np.ndarray, chosen: np.ndarray) -> np.ndarray:
    """Inverse of the information matrix (minus the log-likelihood's Hessian, no ridge) at ``beta``.

    A direction the choices do not inform has (near) zero information and gets a huge variance,
    so it can never pass for a small effect.
    """
    _, hessian = _gradient_hessian(beta, x, mask, chosen, np.ones(len(chosen)))
    return np.linalg.inv(-hessian + 1e-6 * np.eye(len(beta)))


def fit_logit(x: np.ndarray, mask: np.ndarray, chosen: np.ndarray, *, ridge: float | np.ndarray = 0.0,
              weights: np.ndarray | None = None, start: np.ndarray | None = None,
              iterations: int = 50) -> np.ndarray:
    """Weights maximising log-likelihood - sum(ridge/2 b^2) (Newton's method with step halving);
    ``ridge`` is one penalty or one per weight."""
    f = x.shape[2]
    penalty = np.broadcast_to(np.asarray(ridge, np.float64), (f,))
    w = np.ones(len(chosen)) if weights is None else np.asarray(weights, np.float64)
    beta = np.zeros(f) if start is None else np.array(start, np.float64)

    def objective(b: np.ndarray) -> float:
        return logit_log_likelihood(b, x, mask, chosen, w) - 0.5 * float(penalty @ (b * b))

    current = objective(beta)
    for _ in range(iterations):
        gradient, hessian = _gradient_hessian(beta, x, mask, chosen, w)
        gradient -= penalty * beta
        hessian -= np.diag(penalty)
        try:
            step = np.linalg.solve(hessian - 1e-9 * np.eye(f), -gradient)
        except np.linalg.LinAlgError:
            step = gradient
        scale = 1.0
        while scale > 1e-6:
            candidate = beta + scale * step
            value = objective(candidate)
            if value >= current - 1e-12:
                break
            scale /= 2
        else:
            break
        beta, improvement, current = candidate, value - current, value
        if improvement < 1e-10 and float(np.abs(scale * step).max()) < 1e-8:
            break
    return beta


# ---- route attributes ----------------------------------------------------------------------------


def path_size(routes: list[np.ndarray], edge_time: np.ndarray) -> np.ndarray:
    """Path size of each route: sum over its edges of (t_e / T_route) / (routes using e)."""
    use: dict[int, int] = {}
    for route in routes:
        for e in set(route.tolist()):
            use[e] = use.get(e, 0) + 1
    sizes = []
    for route in routes:
        t = edge_time[route]
        total = float(t.sum())
        sizes.append(float(sum(t[i] / use[int(e)] for i, e in enumerate(route))) / total if total > 0 else 1.0)
    return np.array(sizes)


def route_features(routes: list[np.ndarray], free_flow: np.ndarray, edge_time: np.ndarray, edge_codes: np.ndarray) -> np.ndarray:
    """(J, F) features of one choice set in ``FEATURES`` order (module docstring).

    ``free_flow`` and ``edge_time`` are every edge's free-flow and current seconds; ``edge_codes``
    (E, 4) its attribute codes (-1 unknown). A feature with an unknown code on any alternative's
    edge is 0 for the whole set, so that set says nothing about it.
    """
    base = np.array([float(free_flow[r].sum()) for r in routes])
    current = np.array([float(edge_time[r].sum()) for r in routes])
    delay = np.log(current / base)
    out = np.zeros((len(routes), len(FEATURES)))
    out[:, 0] = -np.log(base / base.min())
    out[:, 1] = -(delay - delay.min())
    out[:, 2] = np.log(path_size(routes, free_flow))
    for j, route in enumerate(routes):
        share = free_flow[route] / base[j]
        for f, (attribute, value) in enumerate(ATTRIBUTE_FEATURES):
            out[j, ATTRIBUTE_START + f] = float(share[edge_codes[route, ATTRIBUTES.index(attribute)] == VOCABULARY[attribute].index(value)].sum())
    for col, attribute in enumerate(ATTRIBUTES):
        if any((edge_codes[r, col] < 0).any() for r in routes):
            for f, (a, _) in enumerate(ATTRIBUTE_FEATURES):
                if a == attribute:
                    out[:, ATTRIBUTE_START + f] = 0.0
    return out


# ---- trips ---------------------------------------------------------------------------------------


@dataclass
class Trip:
    """One trip's driven route (edge indices, consecutive repeats collapsed) and its start time."""

    edges: np.ndarray
    time_start: float


def trips_from_traversals(edge: np.ndarray, time_start: np.ndarray, time_end: np.ndarray, trip: np.ndarray,
                          network: RoadNetwork, config: RouteChoiceConfig = RouteChoiceConfig()) -> tuple[list[Trip], dict[str, int]]:
    """Driven routes from traversals in time order (with their trip index), and why others were left out.

    A trip ends at a new trip index or a gap over ``trip_gap_s``; a route that is not connected
    (a map-matching slip or a logger gap) or is shorter than ``min_trip_edges`` is left out.
    """
    skipped = {"short": 0, "not_connected": 0}
    trips: list[Trip] = []
    if not len(edge):
        return trips, skipped
    new = np.ones(len(edge), dtype=bool)
    new[1:] = (np.diff(trip) != 0) | (time_start[1:] - time_end[:-1] > config.trip_gap_s)
    starts = np.flatnonzero(new)
    for a, b in zip(starts, np.append(starts[1:], len(edge))):
        route = edge[a:b]
        route = route[np.append(True, np.diff(route) != 0)]
        if len(route) < config.min_trip_edges:
            skipped["short"] += 1
        elif (network.edge_to[route[:-1]] != network.edge_from[route[1:]]).any():
            skipped["not_connected"] += 1
        else:
            trips.append(Trip(route.astype(np.int32), float(time_start[a])))
    return trips, skipped


@dataclass
class ChoiceData:
    """Padded choice sets: x (N, J, F), mask (N, J), chosen (N,), and the trips left out by reason."""

    x: np.ndarray
    mask: np.ndarray
    chosen: np.ndarray
    skipped: dict[str, int] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.chosen)


def build_choices(trips: list[Trip], network: RoadNetwork, alternatives: AlternativesFn,
                  conditions: ConditionsLookup | None = None) -> ChoiceData:
    """One choice set per trip: the driven route and the alternatives from its first edge to its
    last (the trip had to start and end on those edges), generated under free-flow times and
    under that time's conditions.

    Without ``conditions`` every edge takes its free-flow time and traffic is unknown. Travel
    times are capped at length / ``QUEUE_DISCHARGE_SPEED_MPS`` as the planner caps them: a queue
    at a red light reads as length / ~0 m/s but discharges within a cycle.
    """
    static = static_attribute_codes(network)
    cap = network.length / QUEUE_DISCHARGE_SPEED_MPS
    free_flow = np.maximum(network.free_flow_time.astype(np.float64), 1e-3)
    rows, chosen = [], []
    skipped = {"no_alternative": 0}
    for trip in trips:
        if conditions is None:
            edge_time, traffic = network.free_flow_time.astype(np.float64), np.full(network.num_edges, -1, np.int8)
        else:
            edge_time, traffic = conditions(trip.time_start)
        edge_time = np.clip(np.asarray(edge_time, np.float64), free_flow, np.maximum(cap, free_flow))
        # The trip starts on its first edge and ends on its last whatever the route: the choice is
        # what lies between, so every alternative runs from the first edge to the last.
        # Alternatives under free-flow and under the current times: the routes a driver who plans
        # on typical times and one who sees the traffic of the moment would each have weighed.
        routes = [trip.edges]
        for times in (free_flow,) if conditions is None else (free_flow, edge_time):
            for route in alternatives(int(trip.edges[0]), int(trip.edges[-1]), times):
                route = np.asarray(route, np.int32)
                if not any(len(route) == len(r) and np.array_equal(route, r) for r in routes):
                    routes.append(route)
        if len(routes) < 2:
            skipped["no_alternative"] += 1
            continue
        codes = np.column_stack([static, np.asarray(traffic, np.int8)])
        rows.append(route_features(routes, free_flow, edge_time, codes))
        chosen.append(0)
    j = max((len(r) for r in rows), default=1)
    x = np.zeros((len(rows), j, len(FEATURES)))
    mask = np.zeros((len(rows), j), dtype=bool)
    for n, r in enumerate(rows):
        x[n, : len(r)], mask[n, : len(r)] = r, True
    return ChoiceData(x, mask, np.array(chosen, dtype=np.int64), skipped)


# ---- from weights to preferences -------------------------------------------------------------------


def value_utilities(beta: np.ndarray) -> dict[str, np.ndarray]:
    """Per attribute, the weight of each vocabulary value (reference value 0), from (..., F) weights."""
    beta = np.asarray(beta)
    out: dict[str, np.ndarray] = {}
    for attribute in ATTRIBUTES:
        cols = [ATTRIBUTE_START + f for f, (a, _) in enumerate(ATTRIBUTE_FEATURES) if a == attribute]
        out[attribute] = np.concatenate([np.zeros(beta.shape[:-1] + (1,)), beta[..., cols]], axis=-1)
    return out


def willingness(beta: np.ndarray) -> dict[str, np.ndarray]:
    """Value weights over the time weight: the log-time worth of driving a whole route on each value.

    Where the time weight is not positive (time does not explain the choices) every value's
    willingness is +inf: the trade-off is unbounded, never "no preference".
    """
    beta = np.asarray(beta)
    time_weight = beta[..., 0:1]
    positive = time_weight > 1e-9
    return {a: np.where(positive, u / np.where(positive, time_weight, 1.0), np.inf) for a, u in value_utilities(beta).items()}


def _value_contrast(attribute: str, a: int, b: int, size: int) -> np.ndarray:
    """Weights vector c with c @ beta = utility of value a minus value b of ``attribute``."""
    cols = [None] + [ATTRIBUTE_START + f for f, (x, _) in enumerate(ATTRIBUTE_FEATURES) if x == attribute]
    c = np.zeros(size)
    if cols[a] is not None:
        c[cols[a]] += 1.0
    if cols[b] is not None:
        c[cols[b]] -= 1.0
    return c


def lead_probability(beta: np.ndarray, covariance: np.ndarray, attribute: str, best: int) -> float:
    """Least over the other values of P(value ``best`` has the higher utility), normal approximation."""
    probabilities = []
    for other in range(len(VOCABULARY[attribute])):
        if other != best:
            c = _value_contrast(attribute, best, other, len(beta))
            se = math.sqrt(max(float(c @ covariance @ c), 1e-300))
            probabilities.append(NormalDist().cdf(float(c @ beta) / se))
    return min(probabilities)


def indifference_bound(beta: np.ndarray, covariance: np.ndarray, attribute: str, z: float) -> float:
    """Upper confidence bound (``z`` standard errors) on the most log-time between two values of
    ``attribute``: max over value pairs of (|b_u - b_v| + z se) / b_time; +inf unless b_time > 0."""
    if beta[0] <= 1e-9:
        return math.inf
    cols = [ATTRIBUTE_START + f for f, (a, _) in enumerate(ATTRIBUTE_FEATURES) if a == attribute]
    contrasts = []
    for i, col in enumerate(cols):
        contrasts.append(np.eye(len(beta))[col])  # against the reference value
        contrasts.extend(np.eye(len(beta))[col] - np.eye(len(beta))[other] for other in cols[i + 1:])
    bounds = [abs(float(c @ beta)) + z * math.sqrt(max(float(c @ covariance @ c), 0.0)) for c in contrasts]
    return max(bounds) / float(beta[0])


@dataclass
class RouteChoiceFit:
    """The fitted weights, bootstrap decisions and evidence of one driver's route choices."""

    preferences: dict[str, str]
    confidence: dict[str, float]
    reasons: dict[str, str]
    priorities: tuple[str, ...]
    coefficients: dict[str, float]
    willingness: dict[str, dict[str, float]]
    informative_trips: dict[str, int]
    trips: int
    log_likelihood: float
    null_log_likelihood: float
    skipped_trips: dict[str, int]


def decide(beta: np.ndarray, covariance: np.ndarray, resamples: np.ndarray, informative: dict[str, int], trips: int,
           config: RouteChoiceConfig = RouteChoiceConfig()) -> tuple[dict[str, str], dict[str, float], dict[str, str], tuple[str, ...]]:
    """(preferences, confidence, reasons, priorities) from the full fit, its covariance and (B, F) bootstrap fits.

    Per attribute: unknown when too few choices inform it; "none" (no preference) when the upper
    ``indifference_quantile`` confidence bound on the log-time between any two of its values is
    at most ``indifference_log_time``; else the full fit's best value, with confidence the lesser
    of the share of resamples where it is strictly ahead of every other value and the normal
    approximation's probability that it is (``lead_probability``); unknown below ``min_confidence``.
    """
    preferences, confidence, reasons = {}, {}, {}
    full_utility, boot_utility = value_utilities(beta), value_utilities(resamples)
    z = NormalDist().inv_cdf(config.indifference_quantile)
    leads: dict[str, float] = {}
    for attribute in ATTRIBUTES:
        vocab = VOCABULARY[attribute]
        preferences[attribute], confidence[attribute] = UNKNOWN, 0.0
        if trips < config.min_trips:
            reasons[attribute] = f"only {trips} usable trips with alternatives, need {config.min_trips}"
            continue
        if informative[attribute] < config.min_informative_trips:
            reasons[attribute] = (f"only {informative[attribute]} trips had alternatives differing in {attribute}, "
                                  f"need {config.min_informative_trips}")
            continue
        if indifference_bound(beta, covariance, attribute, z) <= config.indifference_log_time:
            preferences[attribute], confidence[attribute] = NO_PREFERENCE, config.indifference_quantile
            continue
        best = int(np.argmax(full_utility[attribute]))
        others = np.delete(boot_utility[attribute], best, axis=-1).max(axis=-1)
        agree = float((boot_utility[attribute][:, best] > others).mean())  # strictly ahead: a tie is no vote
        agree = min(agree, lead_probability(beta, covariance, attribute, best))
        confidence[attribute] = agree
        if agree < config.min_confidence:
            reasons[attribute] = f"confidence {agree:.2f} below {config.min_confidence:g}"
            continue
        preferences[attribute] = vocab[best]
        ordered = np.sort(full_utility[attribute])
        leads[attribute] = float((ordered[-1] - ordered[-2]) / beta[0]) if beta[0] > 1e-9 else math.inf
    priorities = tuple(sorted((a for a, lead in leads.items() if lead >= config.priority_min_willingness), key=lambda a: -leads[a]))
    return preferences, confidence, reasons, priorities


def fit_route_choice(data: ChoiceData, config: RouteChoiceConfig = RouteChoiceConfig()) -> RouteChoiceFit:
    """Fit the logit on all choices, bootstrap it over trips, and decide every attribute."""
    n = len(data)
    spread = np.where(data.mask[..., None], data.x, np.nan)
    ranges = np.nan_to_num(np.nanmax(spread, axis=1) - np.nanmin(spread, axis=1)) if n else np.zeros((0, len(FEATURES)))
    informative = {a: int((ranges[:, [ATTRIBUTE_START + f for f, (b, _) in enumerate(ATTRIBUTE_FEATURES) if b == a]]
                           >= config.min_feature_range).any(axis=1).sum()) for a in ATTRIBUTES}
    beta = np.zeros(len(FEATURES))
    covariance = np.eye(len(FEATURES)) * 1e6
    resamples = np.zeros((config.bootstrap, len(FEATURES)))
    log_likelihood = null = 0.0
    if n:
        beta = fit_logit(data.x, data.mask, data.chosen, ridge=config.penalties)
        rng = np.random.default_rng(config.seed)
        for b in range(config.bootstrap):
            counts = np.bincount(rng.integers(n, size=n), minlength=n).astype(np.float64)
            resamples[b] = fit_logit(data.x, data.mask, data.chosen, ridge=config.penalties, weights=counts, start=beta)
        covariance = logit_covariance(beta, data.x, data.mask, data.chosen)
        log_likelihood = logit_log_likelihood(beta, data.x, data.mask, data.chosen)
        null = -float(np.log(data.mask.sum(axis=1)).sum())
    preferences, confidence, reasons, priorities = decide(beta, covariance, resamples, informative, n, config)
    will = willingness(beta)
    return RouteChoiceFit(
        preferences=preferences, confidence=confidence, reasons=reasons, priorities=priorities,
        coefficients={name: float(b) for name, b in zip(FEATURES, beta)},
        willingness={a: {v: (round(float(w), 4) if math.isfinite(w) else None) for v, w in zip(VOCABULARY[a], will[a])}  # type: ignore[misc]
                     for a in ATTRIBUTES},
        informative_trips=informative, trips=n, log_likelihood=log_likelihood, null_log_likelihood=null,
        skipped_trips=dict(data.skipped),
    )
