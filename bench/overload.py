"""Goodput under overload, with and without the node's admission control (EDGEROUTE_MAX_IN_FLIGHT).

One edge-node worker on Redis, fed a fixed congested snapshot every second (as bench/service.py).
Its capacity is the throughput of 8 keep-alive clients sending routes back to back. Then an open-loop
load at ``--factor`` times that capacity for ``--seconds``: requests arrive on schedule whether or not
the earlier ones were answered, and each client gives up after ``--client-timeout-s`` (closing its
connection), as a vehicle's would. Goodput is the rate of 200s answered within that timeout.

    python bench/overload.py [--scenario scenarios/bench-lust-crop] [--factor 2] [--seconds 20]

Writes bench/overload.json. The load generator shares the machine's 2 cores with the worker, so the
capacity it measures is the worker's with a client beside it, for both settings alike.
"""

from __future__ import annotations

import argparse
import asyncio
import importlib.util
import sys
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from reporting import write_json_report  # noqa: E402

from simulator_bridge.fleet import ServiceProcess, edge_node_env  # noqa: E402
from simulator_bridge.redis_client import connect  # noqa: E402
from simulator_bridge.scenario import Scenario  # noqa: E402
from simulator_bridge.state_bus import RedisStateBus  # noqa: E402


NO_LIMIT = 100_000  # a max in flight no load here reaches


def _bench_service() -> Any:
    """bench/service.py's helpers (its file name is the service package's, so it is loaded by path)."""
    spec = importlib.util.spec_from_file_location("bench_service", REPO / "bench" / "service.py")
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


async def _open_loop(port: int, requests: list[bytes], rate: float, timeout_s: float, read: Any) -> dict[str, Any]:
    """Send ``requests`` at ``rate`` per second, each on a free connection (a new one when none is)."""
    idle: list[tuple[asyncio.StreamReader, asyncio.StreamWriter]] = []
    outcome: dict[str, Any] = {"ok": 0, "shed_503": 0, "late": 0, "other": 0}
    shed_s: list[float] = []

    async def one(request: bytes) -> None:
        sent = time.perf_counter()
        connection = idle.pop() if idle else await asyncio.open_connection("127.0.0.1", port)
        try:
            status = await asyncio.wait_for(read(*connection, request), timeout_s)
        except (asyncio.TimeoutError, OSError, asyncio.IncompleteReadError):
            outcome["late"] += 1
            connection[1].close()  # the client gave up: the server sees it gone
            return
        outcome["ok" if status == 200 else "shed_503" if status == 503 else "other"] += 1
        if status == 503:
            shed_s.append(time.perf_counter() - sent)
        idle.append(connection)

    started = time.perf_counter()
    tasks = []
    for n, request in enumerate(requests):
        delay = started + n / rate - time.perf_counter()
        if delay > 0:
            await asyncio.sleep(delay)
        tasks.append(asyncio.create_task(one(request)))
    await asyncio.gather(*tasks)
    for _, writer in idle:
        writer.close()
    if shed_s:
        outcome["shed_503_p50_ms"] = round(float(np.median(shed_s)) * 1e3, 1)
        outcome["shed_503_p90_ms"] = round(float(np.percentile(shed_s, 90)) * 1e3, 1)
    return outcome


def run(scenario_dir: Path, bundles_dir: Path, *, max_in_flight: int, factor: float, seconds: float, timeout_s: float, bs: Any, redis_url: str) -> dict[str, Any]:
    network = Scenario.load(scenario_dir).network
    namespace = f"overload-{uuid.uuid4().hex[:8]}"
    bus = RedisStateBus(connect(redis_url), namespace=namespace)
    snapshot = bs.congested_snapshot(network, seed=0)
    snapshot.seq = 0
    publisher = bs.SnapshotPublisher(bus, snapshot)
    publisher.publish_once()
    env = edge_node_env(
        scenario_dir, bundles_dir, redis_url, namespace,
        vehicle_key=bs.VEHICLE_KEY, operator_key=bs.OPERATOR_KEY, EDGEROUTE_MAX_IN_FLIGHT=str(max_in_flight),
    )  # fmt: skip
    service = ServiceProcess(env, workers=1)
    try:
        service.start(ready_timeout_s=120.0, on_wait=publisher.publish_once)
        publisher.start()
        bs.concurrent(service.port, bs.route_bodies(network, 200, seed=99), clients=8)  # warm up
        samples, failures, wall = bs.concurrent(service.port, bs.route_bodies(network, 1500, seed=1), clients=8)
        capacity = len(samples) / wall
        rate = factor * capacity
        bodies = bs.route_bodies(network, int(rate * seconds), seed=2)
        requests = [bs.raw_request(service.port, b) for b in bodies]
        started = time.perf_counter()
        outcome = asyncio.run(_open_loop(service.port, requests, rate, timeout_s, bs._raw_post))
        elapsed = time.perf_counter() - started
    finally:
        publisher.stop()
        service.close()
        bus.client.close()
    goodput = outcome["ok"] / elapsed
    return {
        "max_in_flight": max_in_flight,
        "capacity_routes_per_s": round(capacity, 1),
        "capacity_p50_ms": round(float(np.median(samples)) * 1e3, 2),
        "capacity_failures": failures,
        "offered_routes_per_s": round(rate, 1),
        "seconds": round(elapsed, 1),
        "outcome": outcome,
        "goodput_routes_per_s": round(goodput, 1),
        "goodput_over_capacity": round(goodput / capacity, 3),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenario", type=Path, default=REPO / "scenarios" / "bench-lust-crop")
    parser.add_argument("--bundles", type=Path, default=REPO / "bundles" / "lust-crop")
    parser.add_argument("--factor", type=float, default=2.0)
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--client-timeout-s", type=float, default=1.0)
    parser.add_argument("--pairs", type=int, default=2, help="runs of each setting, in ABBA order")
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "overload.json")
    args = parser.parse_args()
    bs = _bench_service()
    from service.commands.fleet import throwaway_redis

    results = []
    with throwaway_redis() as url:
        # Interleaved and in both orders (ABBA), so that both settings meet the same machine load.
        for limit in [limit for pair in range(args.pairs) for limit in ((8, NO_LIMIT) if pair % 2 == 0 else (NO_LIMIT, 8))]:
            result = run(args.scenario, args.bundles, max_in_flight=limit, factor=args.factor, seconds=args.seconds, timeout_s=args.client_timeout_s, bs=bs, redis_url=url)
            print(result, flush=True)
            results.append(result)
    # The node's capacity is measured the same way in every run (8 clients never exceed the limit);
    # the goal compares the limited runs' goodput with the median capacity over all runs.
    capacity = float(np.median([r["capacity_routes_per_s"] for r in results]))
    limited = [r["goodput_routes_per_s"] for r in results if r["max_in_flight"] == 8]
    unlimited = [r["goodput_routes_per_s"] for r in results if r["max_in_flight"] == NO_LIMIT]
    write_json_report(args.out, {
        "scenario": str(args.scenario), "factor": args.factor, "client_timeout_s": args.client_timeout_s, "runs": results,
        "median_capacity_routes_per_s": round(capacity, 1),
        "median_goodput_over_median_capacity": {"limit 8": round(float(np.median(limited)) / capacity, 3),
                                                 "no limit": round(float(np.median(unlimited)) / capacity, 3)},
        "goal": "at 2x overload, goodput >= 80 % of capacity, and the excess gets a quick 503",
        "server_http": "+".join(name for name in ("httptools", "uvloop") if importlib.util.find_spec(name)) or "h11+asyncio",
        "command": f"bench/overload.py --factor {args.factor:g} --seconds {args.seconds:g} --pairs {args.pairs}",
    })  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
