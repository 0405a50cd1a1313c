"""Foundation benchmark: snapshot read/publish per step, candidate paths, and simulated-hour wall time.

Writes bench/foundation.json. Run with `make bench` (or `python bench/foundation.py --out ...`).
Medians and percentiles come from one run on this machine; it is shared and noisy, so compare ratios.

Scenarios: the embedded default, the paper-like LuST crop and the full LuST map, built under
scenarios/bench-* from ../shared/data/lust when missing (the full map takes a minute or two).
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from models.snapshot import Snapshot  # noqa: E402
from simulator_bridge.osm_import import build_osm_scenario  # noqa: E402
from simulator_bridge.scenario import Scenario  # noqa: E402
from simulator_bridge.synthetic_city import build_default_scenario  # noqa: E402
from simulator_bridge.simulation import Simulation  # noqa: E402
from simulator_bridge.state_bus import MemoryStateBus, RedisStateBus  # noqa: E402

LUST_OSM = REPO.parent / "shared" / "data" / "lust" / "lust.legacy.scenario.osm"
CROP_BBOX = (6.08684, 49.59742, 6.09880, 49.60582)


def ensure_scenarios() -> dict[str, Scenario]:
    scenarios: dict[str, Scenario] = {}
    default = REPO / "scenarios" / "default"
    scenarios["default"] = Scenario.load(default) if (default / "scenario.json").is_file() else build_default_scenario(default)
    for name, bbox in (("lust-crop", CROP_BBOX), ("lust-full", None)):
        root = REPO / "scenarios" / f"bench-{name}"
        if not (root / "scenario.json").is_file():
            print(f"building {name} ...", flush=True)
            t0 = time.perf_counter()
            build_osm_scenario(LUST_OSM, bbox, root) if bbox else build_osm_scenario(LUST_OSM, None, root)
            print(f"  built in {time.perf_counter() - t0:.0f} s", flush=True)
        scenarios[name] = Scenario.load(root)
    return scenarios


def percentiles(samples_s: list[float]) -> dict[str, float]:
    ms = np.asarray(samples_s) * 1e3
    return {"p50_ms": round(float(np.median(ms)), 3), "p99_ms": round(float(np.percentile(ms, 99)), 3), "n": len(ms)}


class _RedisServer:
    """A throwaway redis-server on a free loopback port."""

    def __enter__(self) -> str:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        self._dir = tempfile.mkdtemp()
        self._proc = subprocess.Popen(
            [shutil.which("redis-server") or "redis-server", "--port", str(port), "--save", "", "--dir", self._dir],
            stdout=subprocess.DEVNULL,
        )
        for _ in range(100):
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.1).close()
                break
            except OSError:
                time.sleep(0.05)
        return f"redis://127.0.0.1:{port}/0"

    def __exit__(self, *exc: object) -> None:
        self._proc.terminate()
        self._proc.wait(10)
        shutil.rmtree(self._dir, ignore_errors=True)


def bench_state(scenario: Scenario, redis_url: str | None, *, warmup_s: float, steps: int) -> tuple[dict[str, object], Snapshot]:
    """Read a snapshot every step after a warm-up, and publish it to the memory and Redis buses."""
    from simulator_bridge.redis_client import connect

    buses = {"memory": MemoryStateBus()}
    if redis_url:
        buses["redis"] = RedisStateBus(connect(redis_url))
    read_s: list[float] = []
    publish_s: dict[str, list[float]] = {k: [] for k in buses}
    sizes: list[int] = []
    with Simulation(scenario, "morning") as sim:
        sim.step(warmup_s)
        vehicles = None
        for _ in range(steps):
            sim.step(1.0)
            t0 = time.perf_counter()
            snap = sim.read_snapshot()
            read_s.append(time.perf_counter() - t0)
            for name, bus in buses.items():
                t0 = time.perf_counter()
                bus.publish(snap)
                publish_s[name].append(time.perf_counter() - t0)
            sizes.append(len(snap.to_bytes()))
            vehicles = int(snap.vehicle_count.sum())
    return {
        "edges": scenario.network.num_edges,
        "vehicles_on_edges_at_end": vehicles,
        "read": percentiles(read_s),
        "publish": {k: percentiles(v) for k, v in publish_s.items()},
        "snapshot_bytes": int(np.median(sizes)),
    }, snap


def bench_sim_hour(scenario: Scenario) -> dict[str, object]:
    """Wall time for one simulated hour of the morning period, reading and publishing every second."""
    bus = MemoryStateBus()
    with Simulation(scenario, "morning") as sim:
        t0 = time.perf_counter()
        for _ in range(3600):
            sim.step(1.0)
            bus.publish(sim.read_snapshot())
        wall = time.perf_counter() - t0
    return {"simulated_s": 3600, "wall_s": round(wall, 2), "realtime_factor": round(3600 / wall, 1)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", default=str(REPO / "bench" / "foundation.json"))
    parser.add_argument("--steps", type=int, default=120, help="snapshot steps timed per scenario")
    parser.add_argument("--queries", type=int, default=500, help="candidate-path queries per scenario")
    args = parser.parse_args()

    from paths import bench_candidates

    scenarios = ensure_scenarios()
    report: dict[str, object] = {
        "machine": {"python": platform.python_version(), "cpus": __import__("os").cpu_count()},
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "scenarios": {n: s.network.summary() for n, s in scenarios.items()},
    }
    live: dict[str, Snapshot] = {}
    report["state"] = {}
    with _RedisServer() as url:
        for name, s in scenarios.items():
            report["state"][name], live[name] = bench_state(s, url, warmup_s=900.0, steps=args.steps)
    # Candidates on the morning peak's live state (8:00), where queues and red lights shape the paths.
    report["candidates_k4"] = {
        name: bench_candidates(s.network, live[name], k=4, queries=args.queries) for name, s in scenarios.items()
    }
    report["sim_hour_crop"] = bench_sim_hour(scenarios["lust-crop"])
    Path(args.out).write_text(json.dumps(report, indent=2))
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
