"""A history of real-world size: peak memory and throughput of profiling a ~1 GB trajectory file.

Writes a CSV of edge-id records (the random walk of bench/drivers.py, in parts, with timestamps
running on), then profiles it in a fresh process twice, side by side on the same file:

* ``streamed``: ``profile_trajectory_file``, what the CLI and the service call (blocks of whole
  trips; only traversals are kept);
* ``whole_file``: ``read_trajectories`` + ``profile_driver``, every record held at once; with
  ``--baseline-tree`` it runs the models of another checkout (the code before streaming), which
  is the side-by-side the goal asks for.

Each process reports its peak RSS (``ru_maxrss``) and wall time. Issue 16's goal: a 1 GB history
in at most 1 GB of RSS, at the whole-file reader's records/s or better.

    .venv/bin/python bench/drivers_large.py                 # ~1 GB, writes bench/drivers_large.json
    .venv/bin/python bench/drivers_large.py --target-mb 100 --out /tmp/large.json   # quick look
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from drivers import RULE, drive, grid_network
from models.preferences import ATTRIBUTES, VOCABULARY
from models.profiling import OccupancyLog
from models.trajectory import write_trajectories
from reporting import write_json_report

PART_RECORDS = 1_000_000
GOAL_RSS_MB = 1024.0


def network_and_truth(seed: int):
    rng = np.random.default_rng(seed)
    network = grid_network(12, 100.0, rng)
    truth = {a: str(rng.choice(VOCABULARY[a])) for a in ATTRIBUTES}
    return network, truth, rng


def write_history(path: Path, log_path: Path, target_bytes: int, seed: int) -> int:
    """Append random-walk parts to ``path`` until it holds ``target_bytes``; returns the records."""
    network, truth, rng = network_and_truth(seed)
    records, offset_s, logs = 0, 0.0, []
    with path.open("w", encoding="utf-8") as out:
        while not records or path.stat().st_size < target_bytes:
            history, log = drive(network, truth, PART_RECORDS, rng, noise_m=0.0)
            history.timestamp = history.timestamp + offset_s
            part = write_trajectories(path.with_suffix(".part.csv"), history, network)
            with part.open(encoding="utf-8") as fh:
                header = fh.readline()
                if not records:
                    out.write(header)
                for line in fh:
                    out.write(line)
            out.flush()
            part.unlink()
            logs.append((log.times + offset_s, log.occupancy))
            records += len(history)
            offset_s = float(history.timestamp[-1]) + 3600.0  # an hour between parts: a new chain
    OccupancyLog(np.concatenate([t for t, _ in logs]), np.concatenate([o for _, o in logs])).save(log_path)
    return records


def child(mode: str, path: str, log_path: str, seed: int) -> None:
    """Profile ``path`` one way and print {records, seconds, peak_rss_mb, preferences} as JSON."""
    import resource

    from models.profiling import profile_driver, profile_trajectory_file
    from models.trajectory import read_trajectories

    network, truth, _ = network_and_truth(seed)
    log = OccupancyLog.load(log_path, network.num_edges)
    t0 = time.perf_counter()
    if mode == "streamed":
        profile, report = profile_trajectory_file(path, network, log, config=RULE)
    else:
        records, report = read_trajectories(path, network)
        profile = profile_driver(records, network, log, config=RULE)
    seconds = time.perf_counter() - t0
    print(json.dumps({
        "records": report.usable_rows, "seconds": round(seconds, 2), "records_per_s": round(report.usable_rows / seconds),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1),
        "traversals": profile.traversals, "preferences": profile.preferences,
        "correct_attributes": sum(profile.preferences[a] == truth[a] for a in ATTRIBUTES),
    }))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--target-mb", type=float, default=1000.0, help="size of the history file (default ~1 GB)")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--modes", nargs="+", default=["streamed", "whole_file"], choices=["streamed", "whole_file"])
    parser.add_argument("--baseline-tree", type=Path, help="run whole_file with the models of this checkout (the code before a change)")
    parser.add_argument("--out", type=Path, default=Path(__file__).with_name("drivers_large.json"))
    parser.add_argument("--child", nargs=3, metavar=("MODE", "PATH", "LOG"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args.child[0], args.child[1], args.child[2], args.seed)
        return
    result: dict[str, object] = {"machine": {"python": platform.python_version(), "cpus": os.cpu_count()}}
    with tempfile.TemporaryDirectory() as tmp:
        path, log_path = Path(tmp) / "history.csv", Path(tmp) / "traffic.npz"
        t0 = time.perf_counter()
        records = write_history(path, log_path, int(args.target_mb * 1e6), args.seed)
        result["file"] = {"mb": round(path.stat().st_size / 1e6, 1), "records": records,
                          "write_s": round(time.perf_counter() - t0, 1)}
        print(json.dumps(result["file"]))
        for mode in args.modes:
            env = dict(os.environ)
            if mode == "whole_file" and args.baseline_tree:
                env["PYTHONPATH"] = str(args.baseline_tree.resolve())  # the code before streaming, e.g. a git worktree
            done = subprocess.run([sys.executable, __file__, "--seed", str(args.seed), "--child", mode, str(path), str(log_path)],
                                  capture_output=True, text=True, check=False, env=env)
            if done.returncode != 0:
                raise SystemExit(f"{mode} run failed:\n{done.stderr[-3000:]}")
            result[mode] = json.loads(done.stdout.strip().splitlines()[-1])
            print(mode, json.dumps(result[mode]))
    streamed = result.get("streamed")
    if isinstance(streamed, dict):
        whole = result.get("whole_file")
        goals = {"streamed peak RSS <= 1 GB": {"measured_mb": streamed["peak_rss_mb"], "met": streamed["peak_rss_mb"] <= GOAL_RSS_MB}}
        if isinstance(whole, dict):
            ratio = streamed["records_per_s"] / whole["records_per_s"]
            goals["streamed records/s >= whole-file's (same run)"] = {"ratio": round(ratio, 3), "met": ratio >= 1.0}
            goals["same profile"] = {"met": streamed["preferences"] == whole["preferences"]
                                     and streamed["traversals"] == whole["traversals"]}
        result["goals"] = goals
    if args.baseline_tree:
        result["baseline_tree"] = {"path": str(args.baseline_tree), "commit": subprocess.run(
            ["git", "-C", str(args.baseline_tree), "rev-parse", "HEAD"], capture_output=True, text=True, check=False).stdout.strip()}
    result["command"] = (f"bench/drivers_large.py --target-mb {args.target_mb:g} --seed {args.seed} --modes {' '.join(args.modes)}"
                         + (f" --baseline-tree {args.baseline_tree}" if args.baseline_tree else ""))
    write_json_report(args.out, result)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
