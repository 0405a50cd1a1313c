"""The evaluation's report: its goals, report.md, and the JSON and CSV files it writes."""

from __future__ import annotations

import io
import json
import math
from pathlib import Path

import numpy as np

from models.atomic_write import write_atomic
from simulator_bridge.evaluation.episodes import RequestRecord
from simulator_bridge.evaluation.policies import within_budget_name
from simulator_bridge.evaluation.statistics import SHORTEST


def json_safe(value: object) -> object:
    """``value`` with every non-finite float (a mean over no vehicles, a ratio to 0) as None, recursively.

    ``json.dumps`` writes NaN and Infinity as bare words, which are not JSON, and it never hands
    floats to ``default=``, so they have to be replaced before dumping.
    """
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value


def write_json(path: Path, doc: object) -> None:
    write_atomic(path, json.dumps(json_safe(doc), indent=2, allow_nan=False))


def write_records(path: Path, records: list[RequestRecord]) -> None:
    import csv

    prefs = sorted({p for r in records for p in r.satisfaction})
    buffer = io.StringIO(newline="")
    w = csv.writer(buffer)
    w.writerow(
        ["policy", "period", "seed", "index", "vehicle_id", "source", "destination", "ideal_time", "actual_time", "length_m",
         "route_ideal_time", "reward_generic", "decision_ms", "realized_time", "depart_delay"] + [f"satisfaction[{p}]" for p in prefs]
        + [f"reward[{p}]" for p in prefs]
    )  # fmt: skip
    for r in records:
        w.writerow(
            [r.policy, r.period, r.seed, r.index, r.vehicle_id, r.source, r.destination, f"{r.ideal_time:.2f}", f"{r.actual_time:.2f}",
             f"{r.length_m:.1f}", f"{r.route_ideal_time:.2f}", f"{r.reward_generic:.4f}", f"{r.decision_ms:.3f}",
             "" if r.realized_time is None else f"{r.realized_time:.1f}",
             "" if r.depart_delay is None else f"{r.depart_delay:.1f}"] + [f"{r.satisfaction[p]:.4f}" for p in prefs]
            + [f"{r.reward_preference[p]:.4f}" for p in prefs]
        )  # fmt: skip
    write_atomic(path, buffer.getvalue())


#: The paper's satisfaction gains of its preference models over the generic one (Section V-C).
PAPER_SATISFACTION_GAIN = {"dpm-v1": 0.17, "dpm-v2": 0.07}
#: Issue goals: generic vs shortest distance in mean |Ta - Ti|, and realized times of preference models.
TIME_DIFF_GAIN_GOAL = 0.46
REALIZED_WITHIN_OF_GENERIC = 0.10


def goal_checks(report: dict[str, object]) -> list[dict[str, object]]:
    """Each goal of the evaluation, per period: what was measured, the bound, and whether it holds.

    The generic model is the policy ``report["generic_policy"]`` names (its bundle id; "generic" for
    reports written before the key). The realized-time goals read the paired comparisons of
    ``summarise`` (the requests that arrived under both policies), never the policies' own means.
    """
    checks: list[dict[str, object]] = []
    generic_name = report.get("generic_policy", "generic")

    def check(period: str, goal: str, measured: float, bound: str, met: bool) -> None:
        checks.append({"period": period, "goal": goal, "measured": round(float(measured), 4), "bound": bound, "met": bool(met)})

    for period, stats in report["periods"].items():  # type: ignore[union-attr]
        shortest = stats.get(SHORTEST)
        generic = stats.get(generic_name) if generic_name is not None else None
        if shortest and generic:
            gain = generic["time_diff_improvement_vs_shortest"]
            fastest = stats.get("fastest")
            reachable = f" (fastest path, the bound: {fastest['time_diff_improvement_vs_shortest']:.0%})" if fastest else ""
            check(period, "generic: mean |Ta-Ti| better than shortest distance", gain, f">= {TIME_DIFF_GAIN_GOAL:.0%}{reachable}", gain >= TIME_DIFF_GAIN_GOAL)
            gain = generic["route_time_diff_improvement_vs_shortest"]
            check(period, "generic: mean |Ta-Ti(route)| (the route's own delay) better than shortest distance", gain,
                  f">= {TIME_DIFF_GAIN_GOAL:.0%}", gain >= TIME_DIFF_GAIN_GOAL)
            vs = generic.get("realized_vs_shortest")
            if vs:
                check(period, "generic: realized travel time (s) below shortest distance's", vs["realized_mean_s"],
                      f"< {vs['baseline_realized_mean_s']:.1f} ({_paired_realized_note(vs)}; from the request, with the departure delay: "
                      f"{vs['request_to_arrival_mean_s']:.1f} against {vs['baseline_request_to_arrival_mean_s']:.1f})",
                      vs["pairs"] > 0 and vs["realized_mean_s"] < vs["baseline_realized_mean_s"])
        for name, margin in PAPER_SATISFACTION_GAIN.items():
            model = stats.get(name)
            if not (model and generic):
                continue
            gain = model["satisfaction_improvement_vs_generic"][name]
            ceiling = stats.get(f"most-satisfying[{name}]")
            reachable = f"; most satisfying of the K candidates, the bound: {ceiling['satisfaction_improvement_vs_generic'][name]:.0%}" if ceiling else ""
            check(period, f"{name}: satisfaction gain over generic", gain, f">= {margin:.0%} (paper{reachable})", gain >= margin)
            vs = model.get("realized_vs_generic")
            if not vs:
                continue
            budgeted = stats.get(within_budget_name(name, REALIZED_WITHIN_OF_GENERIC))
            budget_vs = budgeted.get("realized_vs_generic") if budgeted else None
            trade = (
                f"; most satisfying candidate within +{REALIZED_WITHIN_OF_GENERIC:.0%} of the fastest Ta: "
                f"{budgeted['satisfaction_improvement_vs_generic'][name]:+.0%} satisfaction, "
                f"{budget_vs['realized_ratio']:+.0%} realized (paired on {budget_vs['pairs']})"
                if budgeted and budget_vs else ""
            )
            check(period, f"{name}: realized travel time against generic", vs["realized_ratio"],
                  f"<= +{REALIZED_WITHIN_OF_GENERIC:.0%} ({_paired_realized_note(vs)}; from the request, with the departure delay: "
                  f"{vs['request_to_arrival_ratio']:+.0%}{trade})",
                  vs["pairs"] > 0 and vs["realized_ratio"] <= REALIZED_WITHIN_OF_GENERIC)
        greedy = stats.get("greedy-best-of-k")
        if generic and greedy:
            check(period, "generic: mean reward (generic weights) at least greedy best-of-K's", generic["mean_reward_generic_weights"],
                  f">= {greedy['mean_reward_generic_weights']:.3f}{_paired_note(generic)}",
                  generic["mean_reward_generic_weights"] >= greedy["mean_reward_generic_weights"])
        for name in PAPER_SATISFACTION_GAIN:
            model, greedy_pref = stats.get(name), stats.get(f"greedy-best-of-k[{name}]")
            if model and greedy_pref:
                mine, greedy_reward = model["mean_reward_preference_weights"][name], greedy_pref["mean_reward_preference_weights"][name]
                check(period, f"{name}: mean reward (its weights) at least greedy best-of-K's under them", mine,
                      f">= {greedy_reward:.3f}{_paired_note(model)}", mine >= greedy_reward)
    return checks


def _paired_realized_note(vs: dict[str, object]) -> str:
    """"paired on the 140 requests that arrived under both (arrived 95% against 97%)"."""
    return f"paired on the {vs['pairs']} requests that arrived under both (arrived {vs['arrived_share']:.0%} against {vs['baseline_arrived_share']:.0%})"


def _paired_note(stats: dict[str, object]) -> str:
    """"; paired difference −0.002, 95 % CI [−0.005, +0.001]" for a goal's bound, when measured."""
    paired = stats.get("vs_greedy")
    if not paired:
        return ""
    note = f"; paired difference {paired['mean_difference']:+.4f}"  # type: ignore[index]
    if paired["ci95"]:  # type: ignore[index]
        low, high = paired["ci95"]  # type: ignore[index]
        note += f", 95 % CI [{low:+.4f}, {high:+.4f}] over {paired['episodes']} episodes"  # type: ignore[index]
    if "other_route_share" in paired:  # type: ignore[operator]
        note += f"; another route than greedy's on {paired['other_route_share']:.1%} of requests"  # type: ignore[index]
    return note


def render_markdown(report: dict[str, object]) -> str:
    lines = [f"# Evaluation on `{report['scenario']}`", "", f"{report['seeds']} seeds x {report['requests_per_episode']} requests per policy and period; bundles: {', '.join(report['bundles'])}.", ""]  # type: ignore[arg-type]
    transferred = report.get("transferred") or {}
    if transferred:
        lines += ["**Transfer:** " + ", ".join(f"{ref} was trained on network {fp[:12]}…" for ref, fp in transferred.items()) + f" (this one: {str(report['fingerprint'])[:12]}…).", ""]  # type: ignore[union-attr]
    lines += [
        "Ti is the request's ideal time (the least free-flow time between its junctions, the reward's Ti); Ti(route) is the",
        "chosen route's own free-flow time, so |Ta − Ti(route)| is the delay it meets. Ta is the estimate planned on;",
        "realized is tripinfo's duration of the routed vehicle, from its insertion into the network to its arrival;",
        "realized / Ta sums both over the vehicles that arrived: how far the ETA planned on is from what they drove.",
        "Depart delay is tripinfo's departDelay, the wait for room on the first road before the insertion (mean over",
        "the arrived vehicles; the share that waited at all in brackets).",
        "",
        "Every policy answers the same requests, so the \"vs shortest (means)\" columns (1 − the policy's mean |Ta − Ti|,",
        "or mean |Ta − Ti(route)|, over shortest distance's) and the satisfaction \"vs generic (means)\" columns compare",
        "means over all requests. Realized times exist only for the vehicles that arrived within the drain limit, and a policy that",
        "strands more slow vehicles would have the lower mean: \"realized mean s\" (and realized / Ta, depart delay) are",
        "each policy's own arrived vehicles, descriptive only, while \"realized vs generic (paired)\" compares the realized",
        "mean with the generic model's over the requests that arrived under both (their number in brackets), as the",
        "realized-time goals do.",
        "",
    ]
    generic_name = report.get("generic_policy", "generic")
    for period, stats in report["periods"].items():  # type: ignore[union-attr]
        prefs = sorted(next(iter(stats.values()))["satisfaction"])
        lines += [f"## {period}", ""]
        head = ("| policy | mean reward (generic ω) | median \\|Ta−Ti\\| s | p80 \\|Ta−Ti\\| s | vs shortest (means) | "
                "median \\|Ta−Ti(route)\\| s | vs shortest (means) | realized mean s | realized vs generic (paired) | realized / Ta | "
                "depart delay s | arrived | decision ms |")
        lines += [head, "|" + "---|" * 13]
        for name, s in stats.items():
            vs = s.get("realized_vs_generic")
            paired = f"{vs['realized_ratio']:+.1%} ({vs['pairs']})" if vs else ("(baseline)" if name == generic_name else "")
            lines.append(
                f"| {name} | {s['mean_reward_generic_weights']:.3f} | {s['time_diff_median_s']:.1f} | {s['time_diff_p80_s']:.1f} | "
                f"{s.get('time_diff_improvement_vs_shortest', float('nan')):+.1%} | {s['route_time_diff_median_s']:.1f} | "
                f"{s.get('route_time_diff_improvement_vs_shortest', float('nan')):+.1%} | {s['realized_time_mean_s']:.1f} | {paired} | "
                f"{s.get('realized_over_eta', float('nan')):.2f} | {s['depart_delay_mean_s']:.1f} ({s['delayed_departure_share']:.0%}) | "
                f"{s['arrived_share']:.0%} | {s['decision_ms_median']:.2f} |"
            )
        if prefs:
            lines += ["", "| policy | " + " | ".join(f"r_p[{p}] | S_e>0.5 [{p}] | vs generic (means) [{p}] | reward [{p}]" for p in prefs) + " |"]
            lines += ["|---|" + "---|---|---|---|" * len(prefs)]
            for name, s in stats.items():
                cells = []
                for p in prefs:
                    imp = s.get("satisfaction_improvement_vs_generic", {}).get(p, float("nan"))
                    reward = s.get("mean_reward_preference_weights", {}).get(p, float("nan"))
                    cells.append(f"{s['satisfaction'][p]:.3f} | {s['satisfied_edge_share'][p]:.1%} | {imp:+.1%} | {reward:.3f}")
                lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines.append("")
    checks = report.get("goals") or goal_checks(report)
    if checks:
        lines += [
            "## Goals",
            "",
            "The realized-time goals are paired: each compares the two policies' realized times over the requests",
            "whose vehicles arrived under both (seed and request index), and the bound gives that number and each policy's",
            "arrived share.",
            "",
            "| period | goal | measured | bound | met |",
            "|---|---|---|---|---|",
        ]
        for c in checks:  # type: ignore[union-attr]
            goal = str(c["goal"]).replace("|", "\\|")
            lines.append(f"| {c['period']} | {goal} | {c['measured']:.4f} | {c['bound']} | {'yes' if c['met'] else '**no**'} |")
        missed = [c for c in checks if not c["met"]]  # type: ignore[union-attr]
        lines += ["", f"{len(checks) - len(missed)} of {len(checks)} met." + (" Not met: " + "; ".join(f"{c['period']} {c['goal']}" for c in missed) + "." if missed else ""), ""]
    return "\n".join(lines)
