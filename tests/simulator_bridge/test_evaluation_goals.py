"""The evaluation report's goal table, on a constructed report with numbers worked out by hand."""

from __future__ import annotations

from typing import Any

import pytest

from models.preferences import DPM_V1
from simulator_bridge.evaluation.episodes import RequestRecord
from simulator_bridge.evaluation.report import goal_checks, render_markdown
from simulator_bridge.evaluation.statistics import paired_difference, summarise


def policy(
    reward: float,
    time_gain: float,
    realized: float,
    satisfaction: dict[str, float],
    vs_generic: dict[str, float],
    route_gain: float = 0.0,
    reward_pref: dict[str, float] | None = None,
    depart_delay: float = 0.0,
) -> dict[str, Any]:
    return {
        "depart_delay_mean_s": depart_delay, "delayed_departure_share": 0.5 if depart_delay else 0.0,
        "request_to_arrival_mean_s": realized + depart_delay,
        "mean_reward_generic_weights": reward, "time_diff_improvement_vs_shortest": time_gain, "realized_time_mean_s": realized,
        "route_time_diff_improvement_vs_shortest": route_gain, "route_time_diff_median_s": 1.5,
        "satisfaction": satisfaction, "satisfaction_improvement_vs_generic": vs_generic,
        "time_diff_median_s": 1.0, "time_diff_p80_s": 2.0, "arrived_share": 1.0, "decision_ms_median": 1.0, "satisfied_edge_share": satisfaction,
        "mean_reward_preference_weights": reward_pref or {"dpm-v1": 0.5, "dpm-v2": 0.5},
    }  # fmt: skip


def paired(mine: float, theirs: float, pairs: int, delay: float = 0.0, baseline_delay: float = 0.0, arrived: float = 1.0) -> dict[str, Any]:
    """A ``paired_realized`` result: realized means over ``pairs`` requests that arrived under both."""
    return {
        "pairs": pairs, "realized_mean_s": mine, "baseline_realized_mean_s": theirs, "realized_ratio": mine / theirs - 1.0,
        "request_to_arrival_mean_s": mine + delay, "baseline_request_to_arrival_mean_s": theirs + baseline_delay,
        "request_to_arrival_ratio": (mine + delay) / (theirs + baseline_delay) - 1.0,
        "arrived_share": arrived, "baseline_arrived_share": 1.0, "difference": None,
    }  # fmt: skip


def report() -> dict[str, Any]:
    sat = {"dpm-v1": 0.5, "dpm-v2": 0.7}
    stats = {
            # Insertion waits: 20 s for shortest distance, 10 s generic, none for dpm-v1, 5 s dpm-v2.
            "shortest-distance": policy(0.60, 0.0, 150.0, sat, {"dpm-v1": 0.0, "dpm-v2": 0.0}, depart_delay=20.0),
            "fastest": policy(0.84, 0.55, 138.0, sat, {"dpm-v1": 0.0, "dpm-v2": 0.0}),
            "greedy-best-of-k": policy(0.86, 0.70, 170.0, sat, {"dpm-v1": 0.0, "dpm-v2": 0.0}),
            # 0.50 better in |Ta-Ti| (>= 0.46), 0.40 in the route's own delay (< 0.46), realized
            # 140 s < 150 s, reward 0.85 < greedy's 0.86
            "generic": policy(0.85, 0.50, 140.0, sat, {"dpm-v1": 0.0, "dpm-v2": 0.0}, route_gain=0.40, depart_delay=10.0),
            # satisfaction 0.6 / 0.5 - 1 = +20 % >= 17 %; realized 150 / 140 - 1 = +7.1 % <= 10 %;
            # reward under its weights 0.70 >= greedy[dpm-v1]'s 0.69
            "dpm-v1": policy(0.80, 0.40, 150.0, {"dpm-v1": 0.6, "dpm-v2": 0.7}, {"dpm-v1": 0.20, "dpm-v2": 0.0},
                             reward_pref={"dpm-v1": 0.70, "dpm-v2": 0.60}),
            # satisfaction +5 % < 7 %; realized 160 / 140 - 1 = +14.3 % > 10 %; reward 0.71 < greedy[dpm-v2]'s 0.72
            "dpm-v2": policy(0.80, 0.40, 160.0, {"dpm-v1": 0.5, "dpm-v2": 0.735}, {"dpm-v1": 0.0, "dpm-v2": 0.05},
                             reward_pref={"dpm-v1": 0.55, "dpm-v2": 0.71}, depart_delay=5.0),
            "greedy-best-of-k[dpm-v1]": policy(0.8, 0.4, 150.0, {"dpm-v1": 0.59, "dpm-v2": 0.7}, {"dpm-v1": 0.18, "dpm-v2": 0.0},
                                               reward_pref={"dpm-v1": 0.69, "dpm-v2": 0.60}),
            "greedy-best-of-k[dpm-v2]": policy(0.8, 0.4, 150.0, {"dpm-v1": 0.5, "dpm-v2": 0.74}, {"dpm-v1": 0.0, "dpm-v2": 0.06},
                                               reward_pref={"dpm-v1": 0.55, "dpm-v2": 0.72}),
            # the most satisfying candidate: 0.625 / 0.5 - 1 = +25 % for dpm-v1
            "most-satisfying[dpm-v1]": policy(0.7, 0.3, 170.0, {"dpm-v1": 0.625, "dpm-v2": 0.7}, {"dpm-v1": 0.25, "dpm-v2": 0.0}),
            # the most satisfying candidate within 10 % of the fastest Ta: +3 % for dpm-v2 at 147 / 140 - 1 = +5 %
            "most-satisfying-within-10%[dpm-v2]": policy(0.8, 0.5, 147.0, {"dpm-v1": 0.5, "dpm-v2": 0.721}, {"dpm-v1": 0.0, "dpm-v2": 0.03}),
    }  # fmt: skip
    # The goals read the paired comparisons. Here every vehicle arrived under generic and shortest
    # distance (3 pairs), so the paired means are the policies' own: 140 against 150 s.
    stats["generic"]["realized_vs_shortest"] = paired(140.0, 150.0, 3, delay=10.0, baseline_delay=20.0)
    # dpm-v1 and dpm-v2 arrived 2 of 3: 150 / 140 and 160 / 140 on the 2 pairs.
    stats["dpm-v1"]["realized_vs_generic"] = paired(150.0, 140.0, 2, baseline_delay=10.0, arrived=2 / 3)
    stats["dpm-v2"]["realized_vs_generic"] = paired(160.0, 140.0, 2, delay=5.0, baseline_delay=10.0, arrived=2 / 3)
    stats["most-satisfying-within-10%[dpm-v2]"]["realized_vs_generic"] = paired(147.0, 140.0, 3)
    return {
        "scenario": "hand", "seeds": 1, "requests_per_episode": 3, "bundles": ["generic@1", "dpm-v1@1", "dpm-v2@1"],
        "periods": {"afternoon": stats},
    }  # fmt: skip


def test_goal_checks_on_worked_numbers() -> None:
    checks = {c["goal"]: c for c in goal_checks(report())}
    expected = {
        "generic: mean |Ta-Ti| better than shortest distance": (0.50, True),
        "generic: mean |Ta-Ti(route)| (the route's own delay) better than shortest distance": (0.40, False),
        "generic: realized travel time (s) below shortest distance's": (140.0, True),
        "dpm-v1: satisfaction gain over generic": (0.20, True),
        "dpm-v1: realized travel time against generic": (150.0 / 140.0 - 1.0, True),
        "dpm-v2: satisfaction gain over generic": (0.05, False),
        "dpm-v2: realized travel time against generic": (160.0 / 140.0 - 1.0, False),
        "generic: mean reward (generic weights) at least greedy best-of-K's": (0.85, False),
        "dpm-v1: mean reward (its weights) at least greedy best-of-K's under them": (0.70, True),
        "dpm-v2: mean reward (its weights) at least greedy best-of-K's under them": (0.71, False),
    }
    assert set(checks) == set(expected)
    for goal, (measured, met) in expected.items():
        assert abs(checks[goal]["measured"] - measured) < 1e-4, goal
        assert checks[goal]["met"] is met, goal
    # The fastest path minimises Ta, so its gain is the most any policy can reach: the bound says so.
    assert checks["generic: mean |Ta-Ti| better than shortest distance"]["bound"] == ">= 46% (fastest path, the bound: 55%)"
    # Likewise the most satisfying of the K candidates bounds a preference model's gain; dpm-v2 has no such row.
    assert checks["dpm-v1: satisfaction gain over generic"]["bound"] == ">= 17% (paper; most satisfying of the K candidates, the bound: 25%)"
    assert checks["dpm-v2: satisfaction gain over generic"]["bound"] == ">= 7% (paper)"
    # Realized is tripinfo's duration; the bounds also quote the time from the request, with the
    # insertion wait: generic 140 + 10 = 150 s against shortest distance's 150 + 20 = 170 s, dpm-v1
    # 150 + 0 = 150 s (+0 % against 150 s), dpm-v2 160 + 5 = 165 s (+10 %).
    assert checks["generic: realized travel time (s) below shortest distance's"]["bound"] == (
        "< 150.0 (paired on the 3 requests that arrived under both (arrived 100% against 100%); "
        "from the request, with the departure delay: 150.0 against 170.0)"
    )
    # The realized-time goal quotes what satisfaction a 10 % time budget leaves, where it was measured.
    assert checks["dpm-v2: realized travel time against generic"]["bound"] == (
        "<= +10% (paired on the 2 requests that arrived under both (arrived 67% against 100%); from the request, with the departure delay: +10%; "
        "most satisfying candidate within +10% of the fastest Ta: +3% satisfaction, +5% realized (paired on 3))"
    )
    assert checks["dpm-v1: realized travel time against generic"]["bound"] == (
        "<= +10% (paired on the 2 requests that arrived under both (arrived 67% against 100%); from the request, with the departure delay: +0%)"
    )
    # Without a paired comparison in the report, the bound is greedy's mean alone.
    assert checks["generic: mean reward (generic weights) at least greedy best-of-K's"]["bound"] == ">= 0.860"


def test_paired_difference_on_worked_numbers() -> None:
    # Episode a: differences 0.01, 0.01; b: 0.02; c: 0.03, 0.03, 0.03. Episode means 0.01, 0.02,
    # 0.03: centre 0.02, sd 0.01, se 0.01 / sqrt(3) = 0.0057735, t(0.975, 2) = 4.3027, half-width
    # 0.024841. The point estimate is that centre, not the mean over the six requests
    # ((0.02 + 0.02 + 0.09) / 6 = 0.0216667), which episode c's three requests pull off it.
    mine = [0.51, 0.61, 0.72, 0.83, 0.43, 0.93]
    theirs = [0.50, 0.60, 0.70, 0.80, 0.40, 0.90]
    result = paired_difference(mine, theirs, ["a", "a", "b", "c", "c", "c"])
    assert result["mean_difference"] == pytest.approx(0.02, abs=1e-9)
    assert result["ci95"] == pytest.approx([0.02 - 0.024841, 0.02 + 0.024841], abs=1e-5)
    assert (result["episodes"], result["requests"]) == (3, 6)
    # One episode gives a mean and no interval.
    assert paired_difference([0.5], [0.4], ["a"])["ci95"] is None
    with pytest.raises(ValueError, match="same number"):
        paired_difference([0.5, 0.6], [0.4], ["a", "a"])


def test_summary_pairs_each_model_with_its_greedy_request_by_request() -> None:
    def record(policy: str, seed: int, index: int, generic: float, pref: float, edges: tuple[int, ...] = (0, 1)) -> RequestRecord:
        return RequestRecord(policy, "afternoon", seed, f"v{index}", 0, 1, 10.0, 12.0, 100.0, 10.0, generic, 1.0,
                             satisfaction={"dpm-v1": 0.5}, satisfied_share={"dpm-v1": 0.5},
                             reward_preference={"dpm-v1": pref}, realized_time=12.0, edges=edges, index=index)  # fmt: skip

    records = [
        record("shortest-distance", 1, 0, 0.40, 0.40),
        record("greedy-best-of-k", 1, 0, 0.60, 0.50), record("greedy-best-of-k", 2, 0, 0.70, 0.50),
        record("generic", 1, 0, 0.58, 0.50, edges=(0, 2)), record("generic", 2, 0, 0.66, 0.50),
        record("greedy-best-of-k[dpm-v1]", 1, 0, 0.50, 0.80), record("greedy-best-of-k[dpm-v1]", 2, 0, 0.50, 0.70),
        record("dpm-v1", 1, 0, 0.50, 0.81), record("dpm-v1", 2, 0, 0.50, 0.73),
    ]  # fmt: skip
    stats = summarise(records, {"dpm-v1": DPM_V1})
    # generic: -0.02 and -0.04, mean -0.03; sd 0.0141421, se 0.01, t(0.975, 1) = 12.7062.
    assert stats["generic"]["vs_greedy"]["baseline"] == "greedy-best-of-k"
    assert stats["generic"]["vs_greedy"]["mean_difference"] == pytest.approx(-0.03)
    assert stats["generic"]["vs_greedy"]["ci95"] == pytest.approx([-0.03 - 0.127062, -0.03 + 0.127062], abs=1e-5)
    # It drove another route than greedy's on one request of two.
    assert stats["generic"]["vs_greedy"]["other_route_share"] == 0.5
    # dpm-v1 is paired on its own reward: +0.01 and +0.03.
    assert stats["dpm-v1"]["vs_greedy"]["baseline"] == "greedy-best-of-k[dpm-v1]"
    assert stats["dpm-v1"]["vs_greedy"]["mean_difference"] == pytest.approx(0.02)
    assert stats["dpm-v1"]["vs_greedy"]["other_route_share"] == 0.0
    assert "vs_greedy" not in stats["shortest-distance"]
    report = {"periods": {"afternoon": stats}}
    bound = {c["goal"]: c["bound"] for c in goal_checks(report)}["generic: mean reward (generic weights) at least greedy best-of-K's"]
    assert bound == ">= 0.650; paired difference -0.0300, 95 % CI [-0.1571, +0.0971] over 2 episodes; another route than greedy's on 50.0% of requests"


def test_realized_over_eta_sums_the_arrived_vehicles_only() -> None:
    def record(actual: float, realized: float | None, delay: float | None) -> RequestRecord:
        return RequestRecord("fastest", "evening", 1, "v", 0, 1, 10.0, actual, 100.0, 10.0, 0.5, 1.0, realized_time=realized, depart_delay=delay)

    # (15 + 45) / (10 + 20) = 2.0; the vehicle that never arrived (Ta 100 s) is left out of both sums.
    stats = summarise([record(10.0, 15.0, 0.0), record(20.0, 45.0, 4.0), record(100.0, None, None)], {})
    assert stats["fastest"]["realized_over_eta"] == pytest.approx(2.0)
    assert stats["fastest"]["arrived_share"] == pytest.approx(2 / 3)
    # Insertion waits 0 and 4 s: mean 2 s, one of the two waited; from the request 30 + 2 = 32 s.
    assert stats["fastest"]["depart_delay_mean_s"] == pytest.approx(2.0)
    assert stats["fastest"]["delayed_departure_share"] == pytest.approx(0.5)
    assert stats["fastest"]["request_to_arrival_mean_s"] == pytest.approx(32.0)


def test_report_markdown_lists_the_goals_and_names_the_misses() -> None:
    text = render_markdown(report())
    assert "## Goals" in text and "mean \\|Ta-Ti\\|" in text
    assert "5 of 10 met." in text and "\\|Ta−Ti(route)\\|" in text
    assert "afternoon dpm-v2: satisfaction gain over generic" in text.split("Not met:")[1]
