"""The evaluation report's goal table, on a constructed report with numbers worked out by hand."""

from __future__ import annotations

from typing import Any

from simulator_bridge.evaluation import goal_checks, render_markdown


def policy(
    reward: float,
    time_gain: float,
    realized: float,
    satisfaction: dict[str, float],
    vs_generic: dict[str, float],
    route_gain: float = 0.0,
    reward_pref: dict[str, float] | None = None,
) -> dict[str, Any]:
    return {
        "mean_reward_generic_weights": reward, "time_diff_improvement_vs_shortest": time_gain, "realized_time_mean_s": realized,
        "route_time_diff_improvement_vs_shortest": route_gain, "route_time_diff_median_s": 1.5,
        "satisfaction": satisfaction, "satisfaction_improvement_vs_generic": vs_generic,
        "time_diff_median_s": 1.0, "time_diff_p80_s": 2.0, "arrived_share": 1.0, "decision_ms_median": 1.0, "satisfied_edge_share": satisfaction,
        "mean_reward_preference_weights": reward_pref or {"dpm-v1": 0.5, "dpm-v2": 0.5},
    }  # fmt: skip


def report() -> dict[str, Any]:
    sat = {"dpm-v1": 0.5, "dpm-v2": 0.7}
    return {
        "scenario": "hand", "seeds": 1, "requests_per_episode": 1, "bundles": ["generic@1", "dpm-v1@1", "dpm-v2@1"],
        "periods": {"afternoon": {
            "shortest-distance": policy(0.60, 0.0, 150.0, sat, {"dpm-v1": 0.0, "dpm-v2": 0.0}),
            "fastest": policy(0.84, 0.55, 138.0, sat, {"dpm-v1": 0.0, "dpm-v2": 0.0}),
            "greedy-best-of-k": policy(0.86, 0.70, 170.0, sat, {"dpm-v1": 0.0, "dpm-v2": 0.0}),
            # 0.50 better in |Ta-Ti| (>= 0.46), 0.40 in the route's own delay (< 0.46), realized
            # 140 s < 150 s, reward 0.85 < greedy's 0.86
            "generic": policy(0.85, 0.50, 140.0, sat, {"dpm-v1": 0.0, "dpm-v2": 0.0}, route_gain=0.40),
            # satisfaction 0.6 / 0.5 - 1 = +20 % >= 17 %; realized 150 / 140 - 1 = +7.1 % <= 10 %;
            # reward under its weights 0.70 >= greedy[dpm-v1]'s 0.69
            "dpm-v1": policy(0.80, 0.40, 150.0, {"dpm-v1": 0.6, "dpm-v2": 0.7}, {"dpm-v1": 0.20, "dpm-v2": 0.0},
                             reward_pref={"dpm-v1": 0.70, "dpm-v2": 0.60}),
            # satisfaction +5 % < 7 %; realized 160 / 140 - 1 = +14.3 % > 10 %; reward 0.71 < greedy[dpm-v2]'s 0.72
            "dpm-v2": policy(0.80, 0.40, 160.0, {"dpm-v1": 0.5, "dpm-v2": 0.735}, {"dpm-v1": 0.0, "dpm-v2": 0.05},
                             reward_pref={"dpm-v1": 0.55, "dpm-v2": 0.71}),
            "greedy-best-of-k[dpm-v1]": policy(0.8, 0.4, 150.0, {"dpm-v1": 0.59, "dpm-v2": 0.7}, {"dpm-v1": 0.18, "dpm-v2": 0.0},
                                               reward_pref={"dpm-v1": 0.69, "dpm-v2": 0.60}),
            "greedy-best-of-k[dpm-v2]": policy(0.8, 0.4, 150.0, {"dpm-v1": 0.5, "dpm-v2": 0.74}, {"dpm-v1": 0.0, "dpm-v2": 0.06},
                                               reward_pref={"dpm-v1": 0.55, "dpm-v2": 0.72}),
        }},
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


def test_report_markdown_lists_the_goals_and_names_the_misses() -> None:
    text = render_markdown(report())
    assert "## Goals" in text and "mean \\|Ta-Ti\\|" in text
    assert "5 of 10 met." in text and "\\|Ta−Ti(route)\\|" in text
    assert "afternoon dpm-v2: satisfaction gain over generic" in text.split("Not met:")[1]
