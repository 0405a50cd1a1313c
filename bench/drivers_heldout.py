"""Held-out drivers against the profiler (issue 16): drivers made another way than the profiler's own.

Drivers from ``simulator_bridge.route_choice_drivers`` (style from SUMO vehicle types, Krauss
and IDM; routes from SUMO's router on attribute-weighted efforts; a third with no preference)
drive the default scenario on a seed nothing was tuned on. Each history is written as CSV, read
back and profiled with the traffic log of the run (the node's recorded live state). Reported:

* behaviour: per-traversal and per-driver accuracy (the majority label of a driver's counted
  traversals against its style), the share of normal drivers' traversals flagged aggressive,
  also for the SUMO-default normal drivers and per car-following model;
* preferences at 1, 2, 4 and 8 h (prefixes of the same histories), route choice and the
  paper's normal-share rule beside it: correct / unknown / wrong per attribute for drivers with a
  preference, and for no-preference drivers how many attributes came out "none";
* behaviour again on the same histories at half the sample rate and with the headway column
  empty (``behaviour_variants``), since real loggers often give 1 Hz and no leader gap;
* confident wrong answers (confidence >= 0.9 and wrong) of each method;
* the issue's goals, each met or not.

    .venv/bin/python bench/drivers_heldout.py                   # writes bench/drivers_heldout.json
    .venv/bin/python bench/drivers_heldout.py --drivers 6 --hours 1 --out /tmp/quick.json
    .venv/bin/python bench/drivers_heldout.py --hours 1 --sample-hz 10 --out bench/drivers_heldout_10hz.json
    .venv/bin/python bench/drivers_heldout.py --keep /tmp/heldout    # also keep the histories ...
    .venv/bin/python bench/drivers_heldout.py --reuse /tmp/heldout   # ... and profile them again, no SUMO
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from models.behaviour import classify_traversals
from models.preferences import ATTRIBUTES
from models.profiling import NORMAL_SHARE, OccupancyLog, ProfilingConfig, profile_driver, profile_trajectory_file
from models.route_choice import NO_PREFERENCE, UNKNOWN
from models.trajectory import TrajectoryRecords, read_trajectories
from simulator_bridge.drivers import SyntheticDriverConfig, write_history
from simulator_bridge.route_choice_drivers import AGGRESSIVE, NORMAL, SUMO_DEFAULTS, HeldoutConfig, draw_drivers, simulate_heldout_drivers
from simulator_bridge.scenario import Scenario

REPO = Path(__file__).resolve().parents[1]
CONFIDENT = 0.9
MAP_ATTRIBUTES = ATTRIBUTES[:3]


#: Behaviour on degraded copies of the histories: (keep every n-th sample, keep the headway column).
VARIANTS: dict[str, tuple[int, bool]] = {
    "half rate": (2, True), "no headway": (1, False), "half rate, no headway": (2, False),
}


def degrade(records: TrajectoryRecords, every: int, headway: bool) -> TrajectoryRecords:
    """Every ``every``-th sample; without ``headway`` the column is empty (read as no leader)."""
    out = records.take(slice(None, None, every))
    if not headway:
        out.time_headway = np.full(len(out), np.inf)
    return out


def behaviour(histories, drivers, network, every: int = 1, headway: bool = True) -> dict[str, object]:
    """Traversal and driver accuracy of the classifier against each driver's style."""
    min_samples = ProfilingConfig().min_traversal_samples
    per_driver, flagged_normal, flagged_default, by_model = [], [], [], {"Krauss": [], "IDM": []}
    correct_traversals = total_traversals = 0
    for history, driver in zip(histories, drivers):
        t = classify_traversals(degrade(history.records, every, headway), network)
        counted = (t.samples >= min_samples) & ~t.constrained
        flags = t.aggressive[counted]
        truth_aggressive = driver.style == AGGRESSIVE
        correct_traversals += int((flags == truth_aggressive).sum())
        total_traversals += int(len(flags))
        share = float(flags.mean()) if len(flags) else 0.0
        label = AGGRESSIVE if share >= 0.5 else NORMAL
        per_driver.append({"driver": driver.driver_id, "style": driver.style, "model": driver.car_follow_model,
                           "sumo_defaults": driver.vtype == SUMO_DEFAULTS, "traversals": int(len(flags)),
                           "flagged_share": round(share, 4), "label": label})
        by_model[driver.car_follow_model].append(label == driver.style)
        if driver.style == NORMAL:
            flagged_normal.append(flags)
            if driver.vtype == SUMO_DEFAULTS:
                flagged_default.append(flags)
    normal_flags = np.concatenate(flagged_normal) if flagged_normal else np.zeros(0, bool)
    default_flags = np.concatenate(flagged_default) if flagged_default else np.zeros(0, bool)
    return {
        "traversal_accuracy": round(correct_traversals / max(total_traversals, 1), 4),
        "traversals": total_traversals,
        "driver_accuracy": round(float(np.mean([d["label"] == d["style"] for d in per_driver])), 4),
        "drivers_correct": sum(d["label"] == d["style"] for d in per_driver),
        "normal_traversals_flagged": round(float(normal_flags.mean()), 4) if len(normal_flags) else None,
        "sumo_default_traversals_flagged": round(float(default_flags.mean()), 4) if len(default_flags) else None,
        "driver_accuracy_by_model": {m: round(float(np.mean(v)), 4) if v else None for m, v in by_model.items()},
        "per_driver": per_driver,
    }


def grade(answer: str, confidence: float, truth: str | None) -> str:
    """correct / unknown / wrong / confident_wrong of one answer; truth None means no preference."""
    expected = NO_PREFERENCE if truth is None else truth
    if answer == UNKNOWN:
        return "unknown"
    if answer == expected:
        return "correct"
    return "confident_wrong" if confidence >= CONFIDENT else "wrong"


def tally(profiles: list[tuple[dict[str, str], dict[str, float]]], drivers) -> dict[str, object]:
    """Per attribute, grades over preference drivers and over no-preference drivers separately."""
    out: dict[str, object] = {}
    for group, members in (("with_preference", [i for i, d in enumerate(drivers) if d.preferences is not None]),
                           ("no_preference", [i for i, d in enumerate(drivers) if d.preferences is None])):
        table = {}
        for attribute in ATTRIBUTES:
            counts = {"correct": 0, "unknown": 0, "wrong": 0, "confident_wrong": 0}
            for i in members:
                preferences, confidence = profiles[i]
                truth = None if drivers[i].preferences is None else getattr(drivers[i].preferences, attribute)
                counts[grade(preferences[attribute], confidence.get(attribute, 0.0), truth)] += 1
            table[attribute] = counts
        out[group] = {"drivers": len(members), "per_attribute": table}
    return out


def goals(result: dict[str, object], hours: list[float]) -> dict[str, dict[str, object]]:
    """The issue's goals, each with the measured figure and whether it is met."""
    b = result["behaviour"]
    checks: dict[str, dict[str, object]] = {
        "behaviour: per-driver accuracy >= 95 %": {"measured": b["driver_accuracy"], "met": b["driver_accuracy"] >= 0.95},
        "behaviour: normal traversals flagged <= 10 %": {"measured": b["normal_traversals_flagged"],
                                                         "met": b["normal_traversals_flagged"] is not None and b["normal_traversals_flagged"] <= 0.10},
    }
    for name, v in result.get("behaviour_variants", {}).items():
        hz = result["sample_hz"] / VARIANTS[name][0]
        checks[f"behaviour ({name}, {hz:g} Hz): per-driver accuracy >= 95 %"] = {
            "measured": v["driver_accuracy"], "met": v["driver_accuracy"] >= 0.95}
        flagged = v["normal_traversals_flagged"]
        checks[f"behaviour ({name}, {hz:g} Hz): normal traversals flagged <= 10 %"] = {
            "measured": flagged, "met": flagged is not None and flagged <= 0.10}
    by_hours = {entry["hours"]: entry for entry in result["preferences"]}
    for attribute, at, need in [(a, 4.0, 0.9) for a in MAP_ATTRIBUTES] + [("traffic", 8.0, 0.8)]:
        if at not in by_hours:
            checks[f"preferences: {attribute} >= {need:.0%} correct at {at:g} h"] = {"measured": None, "met": False,
                                                                                   "note": f"history shorter than {at:g} h"}
            continue
        counts = by_hours[at]["route_choice"]["with_preference"]["per_attribute"][attribute]
        share = counts["correct"] / max(sum(counts.values()), 1)
        checks[f"preferences: {attribute} >= {need:.0%} correct at {at:g} h"] = {"measured": round(share, 4), "met": share >= need}
    confident_wrong = sum(c["confident_wrong"] for entry in result["preferences"] for g in entry["route_choice"].values()
                          for c in g["per_attribute"].values())
    checks["no confident wrong answers (route choice, every length)"] = {"measured": confident_wrong, "met": confident_wrong == 0}
    last = result["preferences"][-1]["route_choice"]["no_preference"]
    none = sum(c["correct"] for c in last["per_attribute"].values())
    total = sum(sum(c.values()) for c in last["per_attribute"].values())
    checks[f"no-preference drivers reported as such (share of their attributes 'none' at {hours[-1]:g} h)"] = {
        "measured": round(none / max(total, 1), 4), "met": total > 0 and none == total}
    return checks


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenario", type=Path, default=REPO / "scenarios" / "default")
    parser.add_argument("--drivers", type=int, default=18)
    parser.add_argument("--hours", type=float, default=8.0)
    parser.add_argument("--seed", type=int, default=16016, help="seed of the drivers and SUMO (nothing was tuned on it)")
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "drivers_heldout.json")
    parser.add_argument("--sample-hz", type=float, default=2.0, help="SUMO's step and the logging rate (the issue's probe used 10)")
    parser.add_argument("--keep", type=Path, help="also write the histories and traffic log to this folder")
    parser.add_argument("--reuse", type=Path, help="read the histories and log that --keep wrote instead of simulating")
    args = parser.parse_args()

    scenario = Scenario.load(args.scenario)
    network = scenario.network
    config = HeldoutConfig(driving=SyntheticDriverConfig(step_length_s=1.0 / args.sample_hz))
    drivers = draw_drivers(args.drivers, args.seed, config)
    started = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.reuse or args.keep or Path(tmp)
        if args.reuse:
            histories = [SimpleNamespace(records=read_trajectories(folder / f"{d.driver_id}.csv", network)[0]) for d in drivers]
            log = OccupancyLog.load(folder / "traffic.npz", network.num_edges)
        else:
            histories, log = simulate_heldout_drivers(scenario, drivers, args.hours, args.seed, Path(tmp), config, progress=print)
            if args.keep:
                args.keep.mkdir(parents=True, exist_ok=True)
                log.save(args.keep / "traffic.npz")
        simulate_s = time.perf_counter() - started
        records = sum(len(h.records) for h in histories)
        print(f"{'read' if args.reuse else 'simulated'} {len(histories)} drivers x {args.hours} h: {records} records in {simulate_s:.1f} s")
        profile_s, round_trip_ok, full = 0.0, True, []
        for history, driver in zip(histories, drivers):
            csv_path = folder / f"{driver.driver_id}.csv"
            if not args.reuse:
                csv_path, _ = write_history(folder, history, network)
            back, report = read_trajectories(csv_path, network)
            round_trip_ok &= report.bad_count == 0 and len(back) == len(history.records)
            t0 = time.perf_counter()
            profile, _ = profile_trajectory_file(csv_path, network, log)
            profile_s += time.perf_counter() - t0
            full.append(profile)

    hours_grid = [h for h in (1.0, 2.0, 4.0, 8.0) if h <= args.hours + 1e-9]
    preferences = []
    for hours in hours_grid:
        route, baseline, trips = [], [], []
        for history in histories:
            first = int(round(hours * 3600.0 / config.driving.step_length_s))
            p = profile_driver(history.records.take(slice(0, first)), network, log)
            route.append((p.preferences, p.confidence))
            baseline.append((p.baseline["preferences"], p.baseline["confidence"]))
            trips.append(p.trips)
        preferences.append({"hours": hours, "trips_per_driver": {"mean": round(float(np.mean(trips)), 1), "min": int(min(trips))},
                            "route_choice": tally(route, drivers), NORMAL_SHARE: tally(baseline, drivers)})
        print(hours, "h route choice:", json.dumps(preferences[-1]["route_choice"]))
    result: dict[str, object] = {
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count()},
        "scenario": {"root": str(scenario.root), "fingerprint": network.fingerprint, "edges": network.num_edges},
        "seed": args.seed, "drivers": args.drivers, "hours_per_driver": args.hours,
        "sample_hz": 1.0 / config.driving.step_length_s, "periods": list(config.driving.periods),
        "config": {"effort_weight": list(config.effort_weight), "effort_noise": config.effort_noise,
                   "no_preference_share": config.no_preference_share, "aggressive_share": config.aggressive_share},
        "simulate_s": None if args.reuse else round(simulate_s, 1), "histories_reused_from": str(args.reuse) if args.reuse else None, "records": records, "round_trip_ok": bool(round_trip_ok),
        "traffic_log_rows": len(log.times),
        "behaviour": behaviour(histories, drivers, network),
        "behaviour_variants": {name: {k: v for k, v in behaviour(histories, drivers, network, every, headway).items()
                                      if k != "per_driver"} for name, (every, headway) in VARIANTS.items()},
        "preferences": preferences,
        "profiles": {d.driver_id: {"truth": d.truth(), "route_choice": {k: p.to_dict()[k] for k in ("preferences", "confidence", "reasons", "trips")},
                                   "coefficients": (p.route_choice or {}).get("coefficients"), NORMAL_SHARE: p.baseline}
                     for d, p in zip(drivers, full)},
        "profiling": {"records": records, "seconds": round(profile_s, 2), "records_per_s": int(records / max(profile_s, 1e-9))},
    }
    result["goals"] = goals(result, hours_grid)
    partial = args.out.with_name(args.out.name + ".tmp")
    partial.write_text(json.dumps(result, indent=2) + "\n")
    partial.replace(args.out)  # never a half-written result
    print(json.dumps({k: result[k] for k in ("goals", "profiling")}, indent=1))
    print(json.dumps({k: v for k, v in result["behaviour"].items() if k != "per_driver"}, indent=1))
    print(json.dumps(result["behaviour_variants"], indent=1))


if __name__ == "__main__":
    main()
