"""Per-policy statistics of an evaluation, and the paired comparisons between policies."""

from __future__ import annotations

import math
from typing import Callable

import numpy as np
import scipy.stats

from models.preferences import PreferenceVector
from models.rewards import time_reward
from simulator_bridge.errors import EvaluationError
from simulator_bridge.evaluation.episodes import RequestRecord


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def paired_difference(mine: list[float], theirs: list[float], episodes: list[object]) -> dict[str, object]:
    """Mean of ``mine - theirs`` over paired requests, with a 95 % interval.

    Requests of one episode share its traffic, so they are not independent draws: the episode is
    the unit, and both the mean and the interval are over the episodes' mean differences (Student's
    t; no interval with fewer than two episodes). The point estimate is the interval's centre, so an
    episode with more requests does not pull the mean away from it.
    """
    if not len(mine) == len(theirs) == len(episodes) or not mine:
        raise ValueError(f"need the same number (> 0) of paired rewards and episode labels, got {len(mine)}, {len(theirs)}, {len(episodes)}")
    by_episode: dict[object, list[float]] = {}
    for a, b, episode in zip(mine, theirs, episodes):
        by_episode.setdefault(episode, []).append(a - b)
    means = np.array([np.mean(d) for d in by_episode.values()])
    centre = float(np.mean(means))
    ci95: list[float] | None = None
    if len(means) >= 2:
        half = float(scipy.stats.t.ppf(0.975, len(means) - 1) * np.std(means, ddof=1) / math.sqrt(len(means)))
        ci95 = [centre - half, centre + half]
    return {"mean_difference": centre, "ci95": ci95, "episodes": len(means), "requests": len(mine)}


def _arrived(record: RequestRecord) -> bool:
    return record.realized_time is not None and record.depart_delay is not None


def paired_realized(mine: list[RequestRecord], theirs: list[RequestRecord]) -> dict[str, object]:
    """Realized times of two policies over the requests whose vehicles arrived under both.

    Each policy's own mean covers only the vehicles that arrived before the drain limit, so a policy
    that strands more slow vehicles there looks faster than it drove. Paired on (period, seed,
    request index), the same requests enter both means. ``realized_ratio`` is mine / theirs − 1 of
    the paired means; ``difference`` is ``paired_difference`` of the realized seconds (None without
    pairs). The arrived shares are over each policy's own requests: they say what the pairing left out.
    """
    by_key = {(r.period, r.seed, r.index): r for r in theirs}
    # Per pair: (realized s, depart delay s) under each policy, and the pair's episode.
    mine_t: list[tuple[float, float]] = []
    theirs_t: list[tuple[float, float]] = []
    episodes: list[object] = []
    for a in mine:
        b = by_key.get((a.period, a.seed, a.index))
        if b is None:
            continue
        if (a.source, a.destination) != (b.source, b.destination):
            raise EvaluationError(
                f"request {a.index} of {a.period} seed {a.seed} went {a.source}->{a.destination} under {a.policy} but "
                f"{b.source}->{b.destination} under {b.policy}: the episodes did not replay the same requests"
            )
        if a.realized_time is not None and a.depart_delay is not None and b.realized_time is not None and b.depart_delay is not None:
            mine_t.append((a.realized_time, a.depart_delay))
            theirs_t.append((b.realized_time, b.depart_delay))
            episodes.append((a.period, a.seed))

    def share(records: list[RequestRecord]) -> float:
        return sum(map(_arrived, records)) / len(records) if records else float("nan")

    def mean(values: list[float]) -> float:
        return float(np.mean(values)) if values else float("nan")

    pairs = len(episodes)
    mine_s, theirs_s = [t for t, _ in mine_t], [t for t, _ in theirs_t]
    realized, baseline = mean(mine_s), mean(theirs_s)
    from_request = mean([t + d for t, d in mine_t])
    baseline_from_request = mean([t + d for t, d in theirs_t])
    difference = paired_difference(mine_s, theirs_s, episodes) if pairs else None
    return {
        "pairs": pairs,
        "realized_mean_s": realized,
        "baseline_realized_mean_s": baseline,
        "realized_ratio": realized / baseline - 1.0 if pairs else float("nan"),
        "request_to_arrival_mean_s": from_request,
        "baseline_request_to_arrival_mean_s": baseline_from_request,
        "request_to_arrival_ratio": from_request / baseline_from_request - 1.0 if pairs else float("nan"),
        "arrived_share": share(mine),
        "baseline_arrived_share": share(theirs),
        "difference": difference,
    }


def _versus_greedy(
    records: list[RequestRecord], preferences: dict[str, PreferenceVector], generic: str | None
) -> dict[str, dict[str, object]]:
    """Each learned policy against greedy best-of-K under its own weights, request by request."""
    by_key = {(r.policy, r.seed, r.index): r for r in records}
    pairs: dict[str, tuple[str, Callable[[RequestRecord], float]]] = {}
    if generic is not None:
        pairs[generic] = ("greedy-best-of-k", lambda r: r.reward_generic)
    for name in preferences:
        pairs[name] = (f"greedy-best-of-k[{name}]", lambda r, name=name: r.reward_preference[name])
    out: dict[str, dict[str, object]] = {}
    for name, (baseline, reward) in pairs.items():
        matched = [(r, by_key[(baseline, r.seed, r.index)]) for r in records if r.policy == name and (baseline, r.seed, r.index) in by_key]
        if matched:
            out[name] = {"baseline": baseline} | paired_difference(
                [reward(a) for a, _ in matched], [reward(b) for _, b in matched], [a.seed for a, _ in matched]
            )
            out[name]["other_route_share"] = sum(a.edges != b.edges for a, b in matched) / len(matched)
    return out


SHORTEST = "shortest-distance"


def summarise(
    records: list[RequestRecord], preferences: dict[str, PreferenceVector], *, generic: str | None = "generic"
) -> dict[str, dict[str, object]]:
    """Per policy: the paper's metrics, plus realized travel times.

    ``generic`` names the generic model's policy (its bundle id), the baseline of the "vs generic"
    figures. The realized means of a policy cover its own arrived vehicles and are descriptive;
    ``realized_vs_generic`` and ``realized_vs_shortest`` compare realized times on the requests that
    arrived under both policies (``paired_realized``), and the goals read those.
    """
    out: dict[str, dict[str, object]] = {}
    by_policy: dict[str, list[RequestRecord]] = {}
    for r in records:
        by_policy.setdefault(r.policy, []).append(r)
    for name, rs in by_policy.items():
        diff = [abs(r.actual_time - r.ideal_time) for r in rs]
        delay = [abs(r.actual_time - r.route_ideal_time) for r in rs]
        arrived = [r for r in rs if _arrived(r)]
        realized = [r.realized_time for r in arrived]
        delays = [r.depart_delay for r in arrived]
        planned = [r.actual_time for r in arrived]
        out[name] = {
            "requests": len(rs),
            "mean_reward_generic_weights": float(np.mean([r.reward_generic for r in rs])),
            "mean_time_reward": float(np.mean([time_reward(r.ideal_time, r.actual_time) for r in rs])),
            "time_diff_mean_s": float(np.mean(diff)),
            "time_diff_median_s": _pct(diff, 50),
            "time_diff_p80_s": _pct(diff, 80),
            "route_time_diff_mean_s": float(np.mean(delay)),
            "route_time_diff_median_s": _pct(delay, 50),
            "eta_mean_s": float(np.mean([r.actual_time for r in rs])),
            "length_mean_m": float(np.mean([r.length_m for r in rs])),
            "decision_ms_median": _pct([r.decision_ms for r in rs], 50),
            "decision_ms_p99": _pct([r.decision_ms for r in rs], 99),
            "realized_time_mean_s": float(np.mean(realized)) if realized else float("nan"),
            "realized_time_median_s": _pct(realized, 50),
            "depart_delay_mean_s": float(np.mean(delays)) if delays else float("nan"),
            "delayed_departure_share": float(np.mean([d > 0 for d in delays])) if delays else float("nan"),
            "request_to_arrival_mean_s": float(np.mean(realized) + np.mean(delays)) if realized else float("nan"),
            "arrived_share": len(realized) / len(rs),
            # How far the ETA planned on (Ta) is from what the vehicles then drove, over the arrived ones.
            "realized_over_eta": float(np.sum(realized) / np.sum(planned)) if realized else float("nan"),
            "satisfaction": {p: float(np.mean([r.satisfaction[p] for r in rs])) for p in preferences},
            "satisfied_edge_share": {p: float(np.mean([r.satisfied_share[p] for r in rs])) for p in preferences},
            "mean_reward_preference_weights": {p: float(np.mean([r.reward_preference[p] for r in rs])) for p in preferences},
        }
    # Every policy answers every request, so these ratios of means over all requests compare like with like.
    base = out.get(SHORTEST)
    if base:
        for stats in out.values():
            stats["time_diff_improvement_vs_shortest"] = 1.0 - stats["time_diff_mean_s"] / base["time_diff_mean_s"]  # type: ignore[operator]
            stats["route_time_diff_improvement_vs_shortest"] = 1.0 - stats["route_time_diff_mean_s"] / base["route_time_diff_mean_s"]  # type: ignore[operator]
    generic_stats = out.get(generic) if generic is not None else None
    if generic_stats:
        for stats in out.values():
            stats["satisfaction_improvement_vs_generic"] = {
                p: stats["satisfaction"][p] / generic_stats["satisfaction"][p] - 1.0 for p in preferences  # type: ignore[index]
            }
    # Realized times exist only for the arrived vehicles, which differ between policies: pair them.
    for name, rs in by_policy.items():
        if base and name != SHORTEST:
            out[name]["realized_vs_shortest"] = {"baseline": SHORTEST} | paired_realized(rs, by_policy[SHORTEST])
        if generic_stats and name != generic:
            out[name]["realized_vs_generic"] = {"baseline": generic} | paired_realized(rs, by_policy[generic])  # type: ignore[index]
    for name, comparison in _versus_greedy(records, preferences, generic).items():
        out[name]["vs_greedy"] = comparison
    return out
