"""Synthetic SUMO drivers against the behaviour classifier and the preference identifier (issue 4).

20 synthetic drivers with random hidden preference vectors drive the default scenario (all in the
same SUMO runs, over ``SyntheticDriverConfig.periods``: morning, evening, next morning, ... unless
``--periods`` says otherwise) on a seed that nothing was tuned on (tuning used seeds 0-9; this
measures seed 1000 by default). Their histories
are written as CSV, read back with ``read_trajectories`` and profiled; the script reports

* traversal classification accuracy against the ground truth (the mode the driver was in on
  that edge), over the traversals the identifier counts (at least 5 samples and not constrained
  by a queue), with false positive / negative rates and how often each indicator fired per true
  mode; plus the share of constrained (queued) traversals, by true mode and by traffic class;
* the recovered preference per attribute (correct / unknown / wrong) after 0.5, 1, 2, 4 (and 8)
  h of history (prefixes of the same histories), and the same with queued traversals counted as
  evidence (``ProfilingConfig(count_constrained=True, method=NORMAL_SHARE)``, the rule before that fix) and with the
  traffic rule before the current one (mean occupancy over the traversal, marginal shares:
  ``ProfilingConfig(traffic_at="mean", stratified_attributes=(), method=NORMAL_SHARE)``) for comparison;
* profiling throughput (``profile_trajectory_file``: parse + classify + identify) in records/s.

    .venv/bin/python bench/drivers_sumo.py --hours 8        # writes bench/drivers_sumo.json (~5 min)
    .venv/bin/python bench/drivers_sumo.py --hours 1 --drivers 5 --out /tmp/quick.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from models.behaviour import INDICATORS, BehaviourThresholds, classify_traversals
from models.preferences import ATTRIBUTES
from models.profiling import NORMAL_SHARE, ProfilingConfig, profile_driver, profile_trajectory_file
from models.route_choice import NO_PREFERENCE, UNKNOWN
from models.trajectory import read_trajectories
from simulator_bridge.drivers import SyntheticDriverConfig, simulate_drivers, write_history
from simulator_bridge.scenario import Scenario

REPO = Path(__file__).resolve().parents[1]


def classification(histories, network) -> dict[str, object]:
    """Accuracy of the traversal labels against the drivers' modes, over counted traversals."""
    min_samples = ProfilingConfig().min_traversal_samples
    high = ProfilingConfig().traffic_high_occupancy
    predicted, truth, shares, curved = [], [], [], []
    long_total, constrained_total = 0, 0
    constrained_by: dict[str, list[int]] = {"calm": [0, 0], "aggressive": [0, 0], "low_traffic": [0, 0], "high_traffic": [0, 0]}
    old_rule_correct, labelled_correct = [], []
    uninformative_total = 0
    high_counted_per_driver = []
    for history in histories:
        traversals = classify_traversals(history.records, network)
        long_enough = traversals.samples >= min_samples
        counted = long_enough & ~traversals.constrained
        long_total += int(long_enough.sum())
        constrained_total += int((long_enough & traversals.constrained).sum())
        calm_truth = history.calm[traversals.start]
        high_traffic = traversals.entry_occupancy >= high  # the class the identifier uses (traffic_at="entry")
        for key, mask in (("calm", calm_truth), ("aggressive", ~calm_truth), ("low_traffic", ~high_traffic), ("high_traffic", high_traffic)):
            constrained_by[key][0] += int((long_enough & mask & traversals.constrained).sum())
            constrained_by[key][1] += int((long_enough & mask).sum())
        high_counted_per_driver.append(int((counted & high_traffic).sum()))
        # Accuracy were every long traversal counted, queued ones as normal (the rule before the fix).
        old_rule_correct.append((traversals.aggressive == ~calm_truth)[long_enough])
        labelled = long_enough & ~traversals.uninformative  # the classifier said aggressive or normal
        labelled_correct.append((traversals.aggressive == ~calm_truth)[labelled])
        uninformative_total += int((long_enough & traversals.uninformative).sum())
        predicted.append(traversals.aggressive[counted])
        truth.append(~history.calm[traversals.start[counted]])
        shares.append(traversals.indicator_shares[counted])
        curved.append(network.road_type[traversals.edge[counted]] == 1)
    aggressive_predicted = np.concatenate(predicted)
    aggressive_truth = np.concatenate(truth)
    fired = np.concatenate(shares) >= BehaviourThresholds().min_shares
    calm = ~aggressive_truth
    on_curved = np.concatenate(curved)
    return {
        "traversals_long_enough": long_total,
        "constrained_share": round(constrained_total / max(long_total, 1), 4),
        "constrained_share_by": {key: round(c / max(n, 1), 4) for key, (c, n) in constrained_by.items()},
        # The evidence the traffic attribute rests on: counted traversals entered in high traffic.
        "high_traffic_counted_per_driver": {"mean": round(float(np.mean(high_counted_per_driver)), 1),
                                            "min": min(high_counted_per_driver), "max": max(high_counted_per_driver)},
        "uninformative_share": round(uninformative_total / max(long_total, 1), 4),
        "accuracy_over_labelled": round(float(np.concatenate(labelled_correct).mean()), 4),
        "accuracy_counting_constrained_as_normal": round(float(np.concatenate(old_rule_correct).mean()), 4),
        "traversals": int(len(aggressive_truth)),
        "truly_aggressive_share": round(float(aggressive_truth.mean()), 4),
        "accuracy": round(float((aggressive_predicted == aggressive_truth).mean()), 4),
        "calm_labelled_aggressive": round(float(aggressive_predicted[calm].mean()), 4),
        "aggressive_labelled_normal": round(float((~aggressive_predicted[aggressive_truth]).mean()), 4),
        "calm_labelled_aggressive_by_road_type": {
            name: round(float(aggressive_predicted[calm & (on_curved == is_curved)].mean()), 4)
            for name, is_curved in (("straight", False), ("curved", True))
        },
        "indicator_fired_share": {
            "calm": {name: round(float(fired[calm, k].mean()), 4) for k, name in enumerate(INDICATORS)},
            "aggressive": {name: round(float(fired[aggressive_truth, k].mean()), 4) for k, name in enumerate(INDICATORS)},
        },
    }


# These drivers show their preferences in how they drive; SUMO routes them by time. The paper's rule reads the former.
RULE = ProfilingConfig(method=NORMAL_SHARE)


def recovery(histories, network, hours: float, config: ProfilingConfig = RULE) -> dict[str, object]:
    """Correct / unknown / wrong per attribute, profiling each driver's first ``hours`` of samples."""
    tally = {a: {"correct": 0, "unknown": 0, "wrong": 0} for a in ATTRIBUTES}
    for history in histories:
        first = int(round(hours * 3600.0 / history.config.step_length_s))
        profile = profile_driver(history.records.take(slice(0, first)), network, config=config)
        for attribute in ATTRIBUTES:
            got, want = profile.preferences[attribute], getattr(history.preferences, attribute)
            tally[attribute]["correct" if got == want else "unknown" if got == "unknown" else "wrong"] += 1
    drivers = len(histories)
    summary: dict[str, object] = {"hours": hours, "per_attribute": tally}
    for name, attributes in (("all_attributes", ATTRIBUTES), ("map_attributes", ATTRIBUTES[:3])):
        total = drivers * len(attributes)
        summary[name] = {key: round(sum(tally[a][key] for a in attributes) / total, 4) for key in ("correct", "unknown", "wrong")}
    return summary


def route_choice_answers(histories, network) -> dict[str, dict[str, int]]:
    """Per attribute, how often the route-choice method said none / unknown / a value (confident or not)."""
    out = {a: {"none": 0, "unknown": 0, "value": 0, "value_confident": 0} for a in ATTRIBUTES}
    for history in histories:
        profile = profile_driver(history.records, network)
        for a in ATTRIBUTES:
            answer = profile.preferences[a]
            key = "none" if answer == NO_PREFERENCE else "unknown" if answer == UNKNOWN else (
                "value_confident" if profile.confidence[a] >= 0.9 else "value")
            out[a][key] += 1
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenario", type=Path, default=REPO / "scenarios" / "default")
    parser.add_argument("--drivers", type=int, default=20)
    parser.add_argument("--hours", type=float, default=4.0)
    parser.add_argument("--seed", type=int, default=1000, help="measurement seed (tuning used 0-9)")
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "drivers_sumo.json")
    parser.add_argument("--periods", nargs="+", default=list(SyntheticDriverConfig().periods),
                        help="scenario periods the drivers drive in turn (default: SyntheticDriverConfig's)")
    args = parser.parse_args()

    scenario = Scenario.load(args.scenario)
    network = scenario.network
    config = SyntheticDriverConfig(periods=tuple(args.periods))
    started = time.perf_counter()
    histories = simulate_drivers(scenario, args.drivers, args.hours, args.seed, config, progress=print)
    simulate_s = time.perf_counter() - started
    records = sum(len(h.records) for h in histories)
    print(f"simulated {len(histories)} drivers x {args.hours} h: {records} records in {simulate_s:.1f} s")

    with tempfile.TemporaryDirectory() as tmp:
        profile_s = 0.0
        round_trip_ok = True
        for history in histories:
            csv_path, _ = write_history(tmp, history, network)
            back, report = read_trajectories(csv_path, network)
            round_trip_ok &= report.bad_count == 0 and len(back) == len(history.records) and bool(
                np.array_equal(back.edge, history.records.edge))
            t0 = time.perf_counter()
            profile_trajectory_file(csv_path, network)
            profile_s += time.perf_counter() - t0

    hours_grid = [h for h in (0.5, 1.0, 2.0, 4.0, 8.0, 12.0, 16.0, 24.0) if h <= args.hours + 1e-9]
    occupancy = np.concatenate([h.records.occupancy for h in histories])
    result = {
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count()},
        "scenario": {"root": str(scenario.root), "fingerprint": network.fingerprint, "edges": network.num_edges},
        "seed": args.seed,
        "drivers": args.drivers,
        "hours_per_driver": args.hours,
        "sample_hz": 1.0 / config.step_length_s,
        "config": {"calm": vars(config.calm), "aggressive": vars(config.aggressive), "periods": list(config.periods)},
        "simulate_s": round(simulate_s, 1),
        "records": records,
        "logged_hours_mean": round(float(np.mean([h.hours for h in histories])), 3),
        "teleports": sum(int(p["teleports"]) for h in histories for p in h.periods_driven),
        "round_trip_ok": bool(round_trip_ok),
        "occupancy_seen": {"p99": round(float(np.quantile(occupancy, 0.99)), 4), "max": round(float(occupancy.max()), 4),
                           "high_share": round(float((occupancy >= ProfilingConfig().traffic_high_occupancy).mean()), 5)},
        "truth": {h.driver_id: h.preferences.to_dict() for h in histories},
        "classification": classification(histories, network),
        "thresholds": {k: v for k, v in vars(BehaviourThresholds()).items() if k in ("free_speed_mps", "min_free_share")},
        "recovery": [recovery(histories, network, h) for h in hours_grid],
        # The same histories with queued traversals counted as evidence (the rule before that fix).
        "recovery_counting_constrained": [recovery(histories, network, h, ProfilingConfig(count_constrained=True, method=NORMAL_SHARE))
                                          for h in hours_grid],
        # The same histories with the traffic rule before this one: mean occupancy, marginal shares.
        "recovery_mean_traffic_marginal": [recovery(histories, network, h, ProfilingConfig(traffic_at="mean", stratified_attributes=(), method=NORMAL_SHARE))
                                           for h in hours_grid],
        # The route-choice method on the same drivers: their routes carry no preference (SUMO's fastest
        # routes), so the right answer for it is "none" or "unknown", never a value.
        "route_choice_answers": route_choice_answers(histories, network),
        "profiles": {h.driver_id: {"truth": h.preferences.to_dict(), **{k: v for k, v in profile_driver(h.records, network, config=RULE).to_dict().items()
                                                                      if k in ("preferences", "confidence", "reasons", "traversals",
                                                                               "constrained_traversals_skipped")}}
                     for h in histories},
        "profiling": {"records": records, "seconds": round(profile_s, 3), "records_per_s": int(records / profile_s)},
    }
    partial = args.out.with_name(args.out.name + ".tmp")
    partial.write_text(json.dumps(result, indent=2) + "\n")
    partial.replace(args.out)  # never a half-written result
    print(json.dumps({k: result[k] for k in ("classification", "profiling", "occupancy_seen")}, indent=1))
    for name in ("recovery", "recovery_counting_constrained", "recovery_mean_traffic_marginal"):
        for entry in result[name]:  # type: ignore[union-attr]
            print(name, entry["hours"], "h:", {a: "{correct}/{unknown}/{wrong}".format(**t) for a, t in entry["per_attribute"].items()})


if __name__ == "__main__":
    main()
