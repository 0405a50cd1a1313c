"""Service benchmark: HTTP route latency and throughput of a real ``edgeroute serve`` on loopback.

Writes bench/service.json. Run alone (bounded to about 8 minutes):

    .venv/bin/python bench/service.py [--sequential 300] [--clients 16] [--concurrent 640] [--out bench/service.json]

Per network (the default scenario, and the LuST crop and full map: ``scenarios/bench-lust-crop``
and ``scenarios/bench-lust-full``; without the full-map folder its road network alone is converted
from ../shared/data/lust into a temporary serving folder, as bench/planner.py does) and per
deployment (one worker, two workers; both on a throwaway redis-server):

* ``sequential``: one client, one request at a time (httpx.Client, keep-alive), ``plain``
  requests (source and destination junction ids: the request path alone) and ``trip`` requests
  (also a driver id and a vehicle id: a profile read, a plan id and a trip write on Redis);
  p50/p90/p99/mean of the client-side wall time per request.
* ``sequential_minimal_client``: the same requests, one at a time on one connection, from the
  minimal client of ``concurrent``. httpx spends about a millisecond of CPU per request on the
  client side; this figure is the latency the service itself adds (HTTP parsing included), and
  it is the one the latency goals are judged on (``within_latency_goals`` reports both).
  ``server_cpu_ms_per_request`` is the service's CPU time (all its processes, from /proc) over
  that batch per request: what a request costs on a core of its own, however busy the host.
* ``concurrent``: ``--clients`` keep-alive connections (each reopened every 20 requests), each sending its next request as soon as
  the last one is answered, ``--concurrent`` plain requests in all; routes per second over the
  whole batch, and the latency percentiles. The client is a minimal HTTP/1.1 one on asyncio
  streams (``concurrent``'s docstring says why).

State: a synthetic congested snapshot of the network (bench/paths.py's: travel times 1-3x free
flow, half the lights red), published to the service's Redis namespace once a second with a new
seq, as a bridge would. Every new snapshot costs the first request after it a base pass of the
GIN-E network, so republishing keeps that cost in the figures.

Models: the shipped bundles of bundles/default on the default scenario when they exist; else, and
always on the crop and the full map (bundles must match each network's fingerprint), an untrained
generic bundle of the training architecture. Weights do not change the work an inference does,
so latency does not depend on training.

Honesty notes recorded in the JSON: the machine (CPU count, load average before and after every
run), and that the load generator runs on the same machine as the server, competing with it for
the same cores (on 2 cores, two workers and the client are three busy processes).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import httpx
import numpy as np

REPO = Path(__file__).resolve().parents[1]
BENCH = REPO / "bench"
# This file's name would shadow the ``service`` package: Python puts the script's folder first on
# sys.path. Import the repository's packages with the folder removed, then the bench helpers.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != BENCH]
sys.path.insert(0, str(REPO))

from models.bundle import BundleManifest, TrainingSummary, save_bundle  # noqa: E402
from models.features import feature_spec  # noqa: E402
from models.network import RoadNetwork  # noqa: E402
from models.qnet import RouteQNetwork  # noqa: E402
from models.rewards import RewardWeights  # noqa: E402
from models.snapshot import Snapshot  # noqa: E402
import service.planner  # noqa: E402,F401  (before bench/planner.py, which puts bench/ first on sys.path again)
from simulator_bridge.fleet import ServiceProcess, edge_node_env, free_port  # noqa: E402
from simulator_bridge.redis_client import connect  # noqa: E402
from simulator_bridge.scenario import Scenario  # noqa: E402
from simulator_bridge.state_bus import RedisStateBus  # noqa: E402

sys.path.append(str(BENCH))
from paths import congested_snapshot, routable_pairs  # noqa: E402
from reporting import write_json_report  # noqa: E402
from planner import LUST_OSM, TRAINING_ARCHITECTURE, convert_full_lust, percentiles  # noqa: E402

SCENARIOS = (("default", "scenarios/default"), ("lust-crop", "scenarios/bench-lust-crop"), ("lust-full", "scenarios/bench-lust-full"))
SHIPPED_BUNDLES = REPO / "bundles" / "default"
GOALS = {
    "lust-crop": {"p50_ms": 5.0, "p99_ms": 15.0},
    "lust-full": {"p50_ms": 30.0},
    "throughput_routes_per_s": 300.0,
}
VEHICLE_KEY = "bench-vehicle-key-0123456789"
OPERATOR_KEY = "bench-operator-key-0123456789"
HEADERS = {"X-API-Key": VEHICLE_KEY}
WARMUP_REQUESTS = 30
#: Keep-alive requests per connection in the concurrent batch (then it reconnects; see _concurrent).
REQUESTS_PER_CONNECTION = 20
#: The whole benchmark stops starting new runs after this many seconds (the issue's budget is 8 min).
BUDGET_S = 420.0


def process_tree_cpu_s(pid: int, *, children: bool = True) -> float:
    """User + system CPU seconds of ``pid`` and (``children``) its live descendants (the uvicorn workers), from /proc."""
    ticks = os.sysconf("SC_CLK_TCK")
    descendants: dict[int, list[int]] = {}
    cpu: dict[int, float] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue  # the process ended meanwhile
        descendants.setdefault(int(fields[1]), []).append(int(entry.name))
        cpu[int(entry.name)] = (int(fields[11]) + int(fields[12])) / ticks
    total, stack = 0.0, [pid]
    while stack:
        current = stack.pop()
        total += cpu.get(current, 0.0)
        if children:
            stack.extend(descendants.get(current, []))
    return total


def load_average() -> list[float]:
    return [round(v, 2) for v in os.getloadavg()]


# ---- the pieces a run needs -------------------------------------------------------------------


class ThrowawayRedis:
    """A redis-server on a free loopback port without persistence, for the length of the benchmark."""

    def __init__(self, workdir: Path) -> None:
        binary = shutil.which("redis-server")
        if binary is None:
            raise SystemExit("redis-server is not installed (`make redis-server` installs Debian's)")
        self.port = free_port()
        self.url = f"redis://127.0.0.1:{self.port}/0"
        self.process = subprocess.Popen(
            [binary, "--port", str(self.port), "--bind", "127.0.0.1", "--save", "", "--appendonly", "no", "--dir", str(workdir)],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=0.2):
                    return
            except OSError:
                time.sleep(0.05)
        self.close()
        raise SystemExit("redis-server did not start within 10 s")

    def close(self) -> None:
        self.process.terminate()
        self.process.wait(timeout=10)


def untrained_bundle_dir(network: RoadNetwork, work: Path) -> Path:
    """A folder with one untrained generic bundle of the training architecture for this network."""
    import torch

    folder = work / f"bundles-{network.fingerprint[:12]}"
    folder.mkdir(exist_ok=True)
    manifest = BundleManifest(
        format_version=1, id="bench-generic", version=1, kind="generic", reward_weights=RewardWeights.GENERIC.to_dict(),
        k=4, architecture=TRAINING_ARCHITECTURE.to_dict(), feature_spec=feature_spec(), network_fingerprint=network.fingerprint,
        training=TrainingSummary(episodes=0, best_eval_reward=0.0, seed=0, date=datetime.now(timezone.utc), scenario="bench"),
    )  # fmt: skip
    torch.manual_seed(0)
    save_bundle(folder / "generic.bundle", manifest, RouteQNetwork(TRAINING_ARCHITECTURE).state_dict())
    return folder


def shipped_bundles_match(network: RoadNetwork) -> bool:
    """Whether bundles/default holds bundles, all made for this network."""
    from models.bundle import load_bundle_bytes
    from models.errors import EdgerouteError

    files = sorted(SHIPPED_BUNDLES.glob("*.bundle"))
    if not files:
        return False
    try:
        for path in files:
            load_bundle_bytes(path.read_bytes(), expected_fingerprint=network.fingerprint, expected_feature_spec=feature_spec())
    except (EdgerouteError, OSError):
        return False
    return True


class SnapshotPublisher:
    """Publishes a copy of one snapshot with a new seq and wall time every ``every_s`` seconds."""

    def __init__(self, bus: RedisStateBus, snapshot: Snapshot, every_s: float = 1.0) -> None:
        self.bus = bus
        self.snapshot = snapshot
        self.every_s = every_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bench-bridge", daemon=True)
        self.published = 0

    def publish_once(self) -> None:
        self.snapshot.seq += 1
        self.snapshot.wall_time = time.time()
        self.bus.publish(self.snapshot)
        self.published += 1

    def start(self) -> "SnapshotPublisher":
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.wait(self.every_s):
            self.publish_once()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)


# ---- load -------------------------------------------------------------------------------------


def sequential(url: str, bodies: list[dict[str, Any]]) -> tuple[list[float], int]:
    """Seconds per request, one after the other on one keep-alive connection; and the failures."""
    samples: list[float] = []
    failures = 0
    with httpx.Client(base_url=url, headers=HEADERS, timeout=30) as client:
        for body in bodies:
            started = time.perf_counter()
            # Trips for many drivers go through the operator key, as in raw_request.
            response = client.post("/v1/routes", json=body, headers={"X-API-Key": OPERATOR_KEY} if "driver_id" in body else None)
            elapsed = time.perf_counter() - started
            if response.status_code == 200:
                samples.append(elapsed)
            else:
                failures += 1
    return samples, failures


async def _raw_post(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, request: bytes) -> int:
    """One keep-alive HTTP/1.1 exchange on an open connection; the status code."""
    writer.write(request)
    await writer.drain()
    head = await reader.readuntil(b"\r\n\r\n")
    status = int(head.split(b" ", 2)[1])
    length = 0
    for line in head.split(b"\r\n")[1:]:
        name, _, value = line.partition(b":")
        if name.strip().lower() == b"content-length":
            length = int(value)
    await reader.readexactly(length)
    return status


def raw_request(port: int, body: dict[str, Any]) -> bytes:
    payload = json.dumps(body).encode()
    # Trips for many drivers go through the operator key (a vehicle key plans for its own driver only).
    key = OPERATOR_KEY if "driver_id" in body else VEHICLE_KEY
    return (
        f"POST /v1/routes HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nX-API-Key: {key}\r\n"
        f"Content-Type: application/json\r\nContent-Length: {len(payload)}\r\n\r\n"
    ).encode() + payload


async def _concurrent(port: int, bodies: list[dict[str, Any]], clients: int) -> tuple[list[float], int, float]:
    requests = [raw_request(port, body) for body in bodies]
    samples: list[float] = []
    failures = 0
    next_index = 0

    async def client() -> None:
        nonlocal failures, next_index
        while next_index < len(requests):
            # A fresh connection every REQUESTS_PER_CONNECTION requests: with several workers the
            # kernel hands each accepted connection to one of them, and 16 long-lived connections
            # could all land on the same worker, leaving the other idle for the whole batch.
            reader, writer = await asyncio.open_connection("127.0.0.1", port)
            try:
                for _ in range(REQUESTS_PER_CONNECTION):
                    if next_index >= len(requests):
                        break
                    request = requests[next_index]
                    next_index += 1
                    started = time.perf_counter()
                    status = await _raw_post(reader, writer, request)
                    elapsed = time.perf_counter() - started
                    if status == 200:
                        samples.append(elapsed)
                    else:
                        failures += 1
            finally:
                writer.close()

    started = time.perf_counter()
    await asyncio.gather(*(client() for _ in range(clients)))
    return samples, failures, time.perf_counter() - started


def concurrent(port: int, bodies: list[dict[str, Any]], clients: int) -> tuple[list[float], int, float]:
    """Per-request seconds, failures and the batch's wall time with ``clients`` connections busy.

    A minimal keep-alive HTTP/1.1 client on asyncio streams, requests encoded up front: on a
    2-core machine the load generator shares the cores with the workers, and httpx's per-request
    CPU cost (about a millisecond) would otherwise be a large part of what is measured.
    """
    return asyncio.run(_concurrent(port, bodies, clients))


def route_bodies(network: RoadNetwork, count: int, seed: int, *, trips: bool = False) -> list[dict[str, Any]]:
    pairs = routable_pairs(network, count, np.random.default_rng(seed))
    bodies: list[dict[str, Any]] = []
    for n, (source, destination) in enumerate(pairs):
        body: dict[str, Any] = {"source": network.junction_ids[source], "destination": network.junction_ids[destination]}
        if trips:
            body |= {"driver_id": f"driver-{n % 50}", "vehicle_id": f"bench-car-{n % 200}"}
        bodies.append(body)
    return bodies


# ---- one run ----------------------------------------------------------------------------------


class _NoPublisher:
    """Embedded mode's state comes from its own SUMO child; nothing to publish."""

    published = None

    def publish_once(self) -> None:
        pass

    def start(self) -> None:
        pass

    def stop(self) -> None:
        pass


def embedded_env(scenario_dir: Path, bundles_dir: Path, period: str) -> dict[str, str]:
    """``edgeroute serve`` in embedded mode: memory stores, SUMO in a child process at real time."""
    return {
        "EDGEROUTE_SCENARIO_DIR": str(scenario_dir), "EDGEROUTE_BUNDLES_DIR": str(bundles_dir),
        "EDGEROUTE_BUILD_SCENARIO": "false", "EDGEROUTE_PERIOD": period, "EDGEROUTE_BRIDGE_SPEED": "1",
        "EDGEROUTE_VEHICLE_KEYS": VEHICLE_KEY, "EDGEROUTE_OPERATOR_KEYS": OPERATOR_KEY, "EDGEROUTE_TORCH_THREADS": "1",
        "EDGEROUTE_MAX_IN_FLIGHT": "100000", "EDGEROUTE_BRIDGE": "true",
        "REDIS_URL": "", "EDGEROUTE_REDIS_URL": "",  # a shell's REDIS_URL would make it an edge node
    }  # fmt: skip


def bench_run(
    network: RoadNetwork, scenario_dir: Path, bundles_dir: Path, redis_url: str, *, workers: int, args: argparse.Namespace,
    mode: str = "edge",
) -> dict[str, Any]:
    """One deployment timed. ``edge``: Redis stores, a synthetic congested snapshot published once a
    second; ``embedded``: memory stores and the live state of the node's own SUMO child (whose CPU
    is not the service's: ``server_cpu_ms_per_request`` leaves it out, but it shares the cores)."""
    namespace = f"bench-{uuid.uuid4().hex[:8]}"
    client = connect(redis_url)
    if mode == "embedded":
        publisher: Any = _NoPublisher()
        env = embedded_env(scenario_dir, bundles_dir, args.embedded_period)
    else:
        bus = RedisStateBus(client, namespace=namespace)
        snapshot = congested_snapshot(network, seed=0)
        snapshot.seq = 0
        publisher = SnapshotPublisher(bus, snapshot)
        publisher.publish_once()
        env = edge_node_env(
            scenario_dir, bundles_dir, redis_url, namespace, vehicle_key=VEHICLE_KEY, operator_key=OPERATOR_KEY,
            EDGEROUTE_MAX_IN_FLIGHT="100000",  # raw capacity: bench/overload.py measures the admission limit
        )
    load_before = load_average()
    service = ServiceProcess(env, workers=workers)
    started = time.monotonic()
    try:
        service.start(ready_timeout_s=120.0, on_wait=publisher.publish_once)
        ready_s = time.monotonic() - started
        publisher.start()
        # Warm both workers (connections spread over them) and the first base pass.
        concurrent(service.port, route_bodies(network, WARMUP_REQUESTS * workers, seed=99), clients=2 * workers)
        plain, plain_failures = sequential(service.url, route_bodies(network, args.sequential, seed=1))
        trip, trip_failures = sequential(service.url, route_bodies(network, args.sequential // 2, seed=2, trips=True))
        # The same requests again from the minimal client, one at a time: what the service adds
        # without httpx's own per-request cost (which the httpx figures include). The server's CPU
        # time over this batch, per request, is its cost on a core of its own; waiting for a core
        # taken by someone else does not count in it (it still varies by 10-20 % between runs here).
        children = mode != "embedded"  # embedded: the service is one process; its child is SUMO's bridge
        cpu_before = process_tree_cpu_s(service.process.pid, children=children)
        raw_plain, raw_plain_failures, _ = concurrent(service.port, route_bodies(network, args.sequential, seed=1), clients=1)
        server_cpu_ms = 1000.0 * (process_tree_cpu_s(service.process.pid, children=children) - cpu_before) / max(1, len(raw_plain) + raw_plain_failures)
        raw_trip, raw_trip_failures, _ = concurrent(service.port, route_bodies(network, args.sequential // 2, seed=2, trips=True), clients=1)
        many, many_failures, wall = concurrent(service.port, route_bodies(network, args.concurrent, seed=3), args.clients)
    finally:
        publisher.stop()
        service.close()
        client.close()
    return {
        "mode": mode,
        "workers": workers,
        "stores": "memory" if mode == "embedded" else "redis",
        "service_ready_s": round(ready_s, 1),
        "snapshots_published": publisher.published,
        "sequential": {
            "plain": {"requests": len(plain), "failures": plain_failures, **percentiles(plain)},
            "trip": {"requests": len(trip), "failures": trip_failures, **percentiles(trip)},
        },
        "sequential_minimal_client": {
            "plain": {"requests": len(raw_plain), "failures": raw_plain_failures, **percentiles(raw_plain),
                      "server_cpu_ms_per_request": round(server_cpu_ms, 3)},
            "trip": {"requests": len(raw_trip), "failures": raw_trip_failures, **percentiles(raw_trip)},
        },
        "concurrent": {
            "clients": args.clients,
            "requests": len(many),
            "failures": many_failures,
            "wall_s": round(wall, 3),
            "routes_per_s": round(len(many) / wall, 1),
            **percentiles(many),
        },
        "load_average_before": load_before,
        "load_average_after": load_average(),
    }


def serving_folder_for_full_map(work: Path) -> tuple[Path, str]:
    """A scenario folder with only the full LuST network (the service needs no demand to serve)."""
    folder = work / "lust-full"
    folder.mkdir()
    network = convert_full_lust(folder)
    (folder / "scenario.json").write_text(json.dumps({"format": 1, "net_file": "lust-full.net.xml", "fingerprint": network.fingerprint, "periods": {}}))
    return folder, f"netconvert of {LUST_OSM.name} with OSM_NETCONVERT_OPTIONS into a serving-only folder (scenarios/bench-lust-full does not exist)"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sequential", type=int, default=300, help="plain requests timed one at a time (half as many trip requests)")
    parser.add_argument("--clients", type=int, default=16, help="concurrent clients for the throughput batch")
    parser.add_argument("--concurrent", type=int, default=640, help="requests in the throughput batch")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="deployments to time")
    parser.add_argument("--only", nargs="+", default=None, help="network names to time (default: all that exist)")
    parser.add_argument("--embedded", action="store_true", help="also time embedded mode (one worker, the node's own SUMO) where the scenario has demand")
    parser.add_argument("--embedded-period", default="evening", help="the period embedded mode's SUMO simulates")
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "service.json")
    args = parser.parse_args()
    began = time.monotonic()

    report: dict[str, Any] = {
        "what": "HTTP POST /v1/routes on edgeroute serve (uvicorn, loopback, Redis stores), client-side wall time",
        "goals": GOALS,
        "state": "synthetic congested snapshot (bench/paths.py), republished with a new seq every second",
        "load_generator": "same machine as the server: the sequential runs are timed twice, with httpx.Client and with a minimal asyncio HTTP/1.1 client (one connection, one request at a time); the concurrent batch uses the minimal client. It competes with the workers for the cores",
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "load_average_start": load_average()},
        "networks": {},
        "skipped": {},
    }
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        redis = ThrowawayRedis(work)
        try:
            for name, folder in SCENARIOS:
                if args.only and name not in args.only:
                    continue
                root = REPO / folder
                if (root / "scenario.json").is_file():
                    scenario_dir, source = root, folder
                elif name == "lust-full" and LUST_OSM.is_file():
                    print("lust-full: converting the full LuST network (scenarios/bench-lust-full does not exist) ...", flush=True)
                    scenario_dir, source = serving_folder_for_full_map(work)
                else:
                    report["skipped"][name] = f"{folder} does not exist (bench/foundation.py builds it)"
                    continue
                network = Scenario.load(scenario_dir).network
                if name == "default" and shipped_bundles_match(network):
                    bundles_dir, bundles = SHIPPED_BUNDLES, "shipped bundles/default"
                else:
                    bundles_dir = untrained_bundle_dir(network, work)
                    bundles = "untrained generic bundle of the training architecture (latency does not depend on training)"
                entry: dict[str, Any] = {"source": source, "junctions": network.num_junctions, "edges": network.num_edges, "bundles": bundles, "runs": {}}
                report["networks"][name] = entry
                for workers in args.workers:
                    key = f"{workers}-workers"
                    if time.monotonic() - began > BUDGET_S:
                        entry["runs"][key] = {"skipped": f"the benchmark's {BUDGET_S:g} s budget was used up"}
                        continue
                    print(f"{name}: {network.num_junctions} junctions, {network.num_edges} edges, {workers} worker(s) ...", flush=True)
                    run = bench_run(network, scenario_dir, bundles_dir, redis.url, workers=workers, args=args)
                    entry["runs"][key] = run
                    seq, raw, conc = run["sequential"]["plain"], run["sequential_minimal_client"]["plain"], run["concurrent"]
                    print(
                        f"  sequential p50/p99 httpx {seq['p50_ms']}/{seq['p99_ms']} ms, minimal client {raw['p50_ms']}/{raw['p99_ms']} ms "
                        f"(server CPU {raw['server_cpu_ms_per_request']} ms/request) "
                        f"(trip {run['sequential']['trip']['p50_ms']} ms); "
                        f"{conc['clients']} clients: {conc['routes_per_s']} routes/s, p50/p99 {conc['p50_ms']}/{conc['p99_ms']} ms; "
                        f"load {run['load_average_before'][0]}->{run['load_average_after'][0]}",
                        flush=True,
                    )
                if args.embedded and Scenario.load(scenario_dir).meta.get("periods"):
                    print(f"{name}: embedded mode, {args.embedded_period}, 1 worker ...", flush=True)
                    run = bench_run(network, scenario_dir, bundles_dir, redis.url, workers=1, args=args, mode="embedded")
                    entry["runs"]["embedded-1-worker"] = run
                    raw = run["sequential_minimal_client"]["plain"]
                    print(f"  embedded: minimal client p50/p99 {raw['p50_ms']}/{raw['p99_ms']} ms (server CPU {raw['server_cpu_ms_per_request']} ms/request)", flush=True)
                goals = GOALS.get(name)
                if goals:
                    entry["goals_ms"] = goals
                    entry["within_latency_goals"] = {
                        f"{key} {client}": all(run[block]["plain"][m] <= bound for m, bound in goals.items())
                        for key, run in entry["runs"].items()
                        for client, block in (("httpx", "sequential"), ("minimal client", "sequential_minimal_client"))
                        if block in run
                    }
                entry["within_throughput_goal"] = {
                    key: run["concurrent"]["routes_per_s"] >= GOALS["throughput_routes_per_s"] for key, run in entry["runs"].items() if "concurrent" in run
                }
        finally:
            redis.close()
    report["machine"]["load_average_end"] = load_average()
    report["wall_s"] = round(time.monotonic() - began, 1)
    write_json_report(args.out, report)
    print(f"wrote {args.out} in {report['wall_s']} s")


if __name__ == "__main__":
    main()
