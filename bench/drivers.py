"""Profiling throughput: parse + classify + identify one driver-month of 10 Hz history.

A driver-month is taken as 30 days x 1.5 h/day x 36,000 samples/h = 1.62 M records. The script
builds a synthetic grid network in memory (no SUMO), drives a random walk over it with a hidden
preference vector (calm where at most one attribute differs from it, harsh accelerations
elsewhere), writes the history as CSV with edge ids, and times ``read_trajectories`` +
``profile_driver``. A second, smaller run writes positions (x, y with 3 m noise) instead of edge
ids, to time the map matcher and measure its accuracy against the edges actually driven; a
third times the JSON Lines parser.

    .venv/bin/python bench/drivers.py              # full size, writes bench/drivers.json
    .venv/bin/python bench/drivers.py --records 200000 --position-records 50000   # quick look

The goal from issue 4: one driver-month profiled in under a minute.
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

from models.network import RoadNetwork
from models.preferences import ATTRIBUTES, VOCABULARY, static_attribute_codes
from models.profiling import NORMAL_SHARE, OccupancyLog, ProfilingConfig, profile_driver
from models.trajectory import TrajectoryRecords, read_trajectories, write_trajectories
from reporting import write_json_report

SAMPLE_HZ = 10.0
# The random walk shows the preferences in how it is driven, not where: the paper's rule (normal-driving shares).
RULE = ProfilingConfig(method=NORMAL_SHARE)
SPEED_MPS = 10.0


def grid_network(side: int, spacing: float, rng: np.random.Generator) -> RoadNetwork:
    """side x side junctions, two-way straight roads, random lanes / road type / complexity."""
    jids = tuple(f"J{r:02d}_{c:02d}" for r in range(side) for c in range(side))
    xy = np.array([[c * spacing, r * spacing] for r in range(side) for c in range(side)], dtype=np.float64)
    pairs = []
    for r in range(side):
        for c in range(side):
            i = r * side + c
            if c + 1 < side:
                pairs += [(i, i + 1), (i + 1, i)]
            if r + 1 < side:
                pairs += [(i, i + side), (i + side, i)]
    pairs.sort(key=lambda p: f"E{p[0]:04d}_{p[1]:04d}")
    n = len(pairs)
    shapes = []
    for a, b in pairs:
        # Drive on the right: offset each direction 1.6 m from the centre line, as SUMO lanes are.
        d = xy[b] - xy[a]
        normal = np.array([d[1], -d[0]]) / np.hypot(*d) * 1.6
        shapes.append(np.array([xy[a] + normal, xy[b] + normal]))
    return RoadNetwork(
        junction_ids=jids, junction_xy=xy, roundabout_junction=np.zeros(len(jids), bool),
        edge_ids=tuple(f"E{a:04d}_{b:04d}" for a, b in pairs),
        edge_from=np.array([a for a, _ in pairs], np.int32), edge_to=np.array([b for _, b in pairs], np.int32),
        lanes=rng.integers(1, 4, n).astype(np.int16), length=np.full(n, spacing), speed_limit=np.full(n, 13.89),
        road_type=rng.integers(0, 2, n).astype(np.int8), complexity=rng.integers(0, 2, n).astype(np.int8),
        signalised=np.zeros(n, bool), tls_id=("",) * n, tls_link_index=np.full(n, -1, np.int32), edge_shapes=tuple(shapes),
    )


def drive(network: RoadNetwork, truth: dict[str, str], records: int, rng: np.random.Generator, noise_m: float
          ) -> tuple[TrajectoryRecords, OccupancyLog]:
    """A random walk of ``records`` samples; traffic alternates low/high every 30 simulated minutes."""
    per_edge = int(network.length[0] / SPEED_MPS * SAMPLE_HZ)
    traversals = -(-records // per_edge)
    outgoing = [np.flatnonzero(network.edge_from == j) for j in range(network.num_junctions)]
    edges = np.empty(traversals, np.int64)
    e = int(rng.integers(network.num_edges))
    for i in range(traversals):
        edges[i] = e
        options = outgoing[network.edge_to[e]]
        options = options[network.edge_to[options] != network.edge_from[e]]  # no U-turns
        e = int(rng.choice(options))
    t = np.arange(traversals * per_edge) / SAMPLE_HZ
    start_t = t[::per_edge]
    high = (start_t // 1800).astype(int) % 2 == 1
    static = static_attribute_codes(network, edges)
    codes = {"road_type": static[:, 0], "lanes": static[:, 1], "complexity": static[:, 2], "traffic": high.astype(int)}
    mismatches = sum(codes[a] != VOCABULARY[a].index(truth[a]) for a in ATTRIBUTES)
    aggressive = mismatches > 1
    n = traversals * per_edge
    acc = rng.normal(0.0, 0.6, n)
    burst = np.repeat(aggressive, per_edge) & ((np.arange(n) % per_edge) < per_edge // 8)
    acc[burst] = rng.uniform(3.6, 4.5, int(burst.sum()))
    frac = (np.arange(n) % per_edge + 0.5) / per_edge
    edge_per_sample = np.repeat(edges, per_edge)
    a = np.array([s[0] for s in network.edge_shapes])[edge_per_sample]
    b = np.array([s[-1] for s in network.edge_shapes])[edge_per_sample]
    pos = a + (b - a) * frac[:, None] + rng.normal(0.0, noise_m, (n, 2))
    hist = TrajectoryRecords.from_columns(
        timestamp=t, longitudinal_position=frac * network.length[edge_per_sample], lateral_position=rng.normal(0, 0.2, n),
        longitudinal_acceleration=acc, lateral_acceleration=rng.normal(0, 0.3, n),
        time_headway=np.where(rng.random(n) < 0.3, np.inf, rng.uniform(1.5, 4.0, n)),
        longitudinal_speed=np.full(n, SPEED_MPS) + rng.normal(0, 0.5, n), edge=edge_per_sample,
        x=pos[:, 0], y=pos[:, 1],
    ).take(slice(0, records))
    log_times = np.arange(0.0, t[-1] + 1800.0, 1800.0)
    occupancy = np.where(((log_times // 1800).astype(int) % 2 == 1)[:, None], 0.5, 0.1) * np.ones((1, network.num_edges))
    return hist, OccupancyLog(log_times, occupancy)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--records", type=int, default=1_620_000, help="records in the edge-id history (default: one driver-month)")
    parser.add_argument("--position-records", type=int, default=200_000, help="records in the map-matching run")
    parser.add_argument("--jsonl-records", type=int, default=200_000, help="records in the JSON Lines run")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--out", type=Path, default=Path(__file__).with_name("drivers.json"))
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    network = grid_network(12, 100.0, rng)
    truth = {a: str(rng.choice(VOCABULARY[a])) for a in ATTRIBUTES}
    result: dict[str, object] = {
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count()},
        "network": {"edges": network.num_edges, "junctions": network.num_junctions},
        "truth": truth,
    }
    with tempfile.TemporaryDirectory() as tmp:
        history, log = drive(network, truth, args.records, rng, noise_m=0.0)
        path = write_trajectories(Path(tmp) / "driver.csv", history, network)
        t0 = time.perf_counter()
        records, report = read_trajectories(path, network)
        t1 = time.perf_counter()
        profile = profile_driver(records, network, log, config=RULE)
        t2 = time.perf_counter()
        result["edge_ids"] = {
            "records": len(records), "file_mb": round(path.stat().st_size / 1e6, 1), "bad_rows": report.bad_count,
            "parse_s": round(t1 - t0, 2), "profile_s": round(t2 - t1, 2), "total_s": round(t2 - t0, 2),
            "records_per_s": round(len(records) / (t2 - t0)), "traversals": profile.traversals,
            "recovered": profile.preferences, "confidence": {k: round(v, 4) for k, v in profile.confidence.items()},
            "correct_attributes": sum(profile.preferences[a] == truth[a] for a in ATTRIBUTES),
        }
        print(json.dumps(result["edge_ids"], indent=2))

        history, log = drive(network, truth, args.jsonl_records, rng, noise_m=0.0)
        path = write_trajectories(Path(tmp) / "driver.jsonl", history, network)
        t0 = time.perf_counter()
        records, report = read_trajectories(path, network)
        profile = profile_driver(records, network, log, config=RULE)
        t2 = time.perf_counter()
        result["jsonl"] = {
            "records": len(records), "bad_rows": report.bad_count, "total_s": round(t2 - t0, 2),
            "records_per_s": round(len(records) / (t2 - t0)),
            "correct_attributes": sum(profile.preferences[a] == truth[a] for a in ATTRIBUTES),
        }
        print(json.dumps(result["jsonl"], indent=2))

        history, log = drive(network, truth, args.position_records, rng, noise_m=3.0)
        path = write_trajectories(Path(tmp) / "driver_xy.csv", history, network, positions=True)
        t0 = time.perf_counter()
        records, report = read_trajectories(path, network)
        t1 = time.perf_counter()
        profile = profile_driver(records, network, log, config=RULE)
        t2 = time.perf_counter()
        result["positions"] = {
            "records": args.position_records, "noise_m": 3.0, "matched": report.map_matched_rows, "bad_rows": report.bad_count,
            "parse_and_match_s": round(t1 - t0, 2), "profile_s": round(t2 - t1, 2),
            "records_per_s": round(args.position_records / (t2 - t0)),
            "edge_accuracy": round(float((records.edge == history.edge).mean()), 4) if len(records) == len(history) else None,
            "recovered": profile.preferences,
            "correct_attributes": sum(profile.preferences[a] == truth[a] for a in ATTRIBUTES),
        }
        print(json.dumps(result["positions"], indent=2))
    result["command"] = "bench/drivers.py " + " ".join(f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if k != "out")
    write_json_report(args.out, result)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
