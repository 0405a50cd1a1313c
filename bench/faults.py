"""Faults under load: what a node answers through a Redis freeze, a Redis restart, a bridge kill, and
a SUMO crash and hang in embedded mode.

Edge node: an AOF Redis, `edgeroute bridge` publishing the default scenario's afternoon at real
time, and `edgeroute serve --workers 2`. Before the faults, 20 driver profiles and 20 trips are
stored; after each fault every one must still be readable. Embedded node: `edgeroute serve` with
its supervised SUMO child, whose process is killed (SIGKILL) and frozen (SIGSTOP).

Throughout, routes arrive at ``--rate`` per second (open loop, 2 s client timeout). Per fault the
report gives the answers by status, the stale share, the slowest answer, and the time from the end
of the fault to the first fresh answer (live state back).

    python bench/faults.py [--rate 80]

Writes bench/faults.json. Goals (issue 17): 0 × 5xx and 0 records lost through the Redis restart and
the bridge kill, live state back within 10 s; in embedded mode, no request delayed by over 1 s.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import httpx

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from reporting import write_json_report  # noqa: E402

from simulator_bridge.fleet import ServiceProcess, edge_node_env, free_port  # noqa: E402
from simulator_bridge.scenario import Scenario  # noqa: E402

SCENARIO = REPO / "scenarios" / "default"
BUNDLES = REPO / "bundles" / "default"
OPERATOR_KEY = "faults-operator-key-0123456789"
VEHICLE_KEY = "faults-vehicle-key-0123456789"
HEADERS = {"X-API-Key": OPERATOR_KEY}
PREFERENCE = {"road_type": "straight", "lanes": "one", "complexity": "simple", "traffic": "low"}


class Load:
    """Routes at ``rate`` per second from a thread of its own; every answer is (time, status, stale, seconds)."""

    def __init__(self, url: str, junctions: list[str], rate: float) -> None:
        self.url, self.junctions, self.rate = url, junctions, rate
        self.answers: list[tuple[float, int, bool | None, float]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=lambda: asyncio.run(self._run()), daemon=True)

    async def _run(self) -> None:
        async with httpx.AsyncClient(base_url=self.url, headers=HEADERS, timeout=2.0, limits=httpx.Limits(max_connections=64)) as client:
            n, started, tasks = 0, time.monotonic(), set()
            while not self._stop.is_set():
                body = {"source": self.junctions[n % len(self.junctions)], "destination": self.junctions[(n * 7 + 3) % len(self.junctions)]}
                if body["source"] != body["destination"]:
                    task = asyncio.create_task(self._one(client, body))
                    tasks.add(task)
                    task.add_done_callback(tasks.discard)
                n += 1
                await asyncio.sleep(max(0.0, started + n / self.rate - time.monotonic()))
            await asyncio.gather(*tasks, return_exceptions=True)

    async def _one(self, client: httpx.AsyncClient, body: dict[str, Any]) -> None:
        sent = time.monotonic()
        try:
            response = await client.post("/v1/routes", json=body)
            stale = response.json().get("snapshot", {}).get("stale") if response.status_code == 200 else None
            self.answers.append((sent, response.status_code, stale, time.monotonic() - sent))
        except httpx.HTTPError:
            self.answers.append((sent, 0, None, time.monotonic() - sent))  # no answer within the client's timeout

    def __enter__(self) -> "Load":
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(10)

    def summary(self, start: float, end: float, fault_end: float) -> dict[str, Any]:
        window = [a for a in self.answers if start <= a[0] < end]
        statuses: dict[str, int] = {}
        for _, status, _, _ in window:
            statuses[str(status)] = statuses.get(str(status), 0) + 1
        fresh_after = [a[0] for a in window if a[0] >= fault_end and a[1] == 200 and a[2] is False]
        return {
            "answers": len(window),
            "by_status": statuses,
            "5xx": sum(v for k, v in statuses.items() if k.startswith("5")),
            "no_answer": statuses.get("0", 0),
            "stale_share": round(sum(1 for a in window if a[2]) / max(1, len(window)), 3),
            "slowest_s": round(max((a[3] for a in window), default=0.0), 3),
            "fresh_again_after_s": round(fresh_after[0] - fault_end, 2) if fresh_after else None,
        }


class Redis:
    """An AOF redis-server on one port across restarts."""

    def __init__(self, workdir: Path) -> None:
        self.port = free_port()
        self.url = f"redis://127.0.0.1:{self.port}/0"
        self.command = [shutil.which("redis-server") or "redis-server", "--port", str(self.port), "--bind", "127.0.0.1",
                        "--dir", str(workdir), "--save", "", "--appendonly", "yes", "--appendfsync", "always"]  # fmt: skip
        self.process: subprocess.Popen[bytes] | None = None

    def start(self) -> None:
        self.process = subprocess.Popen(self.command, stdout=subprocess.DEVNULL)
        for _ in range(200):
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=0.2) as s:
                    s.sendall(b"PING\r\n")
                    if s.recv(16).startswith(b"+PONG"):
                        return
            except OSError:
                time.sleep(0.05)
        raise RuntimeError("redis-server did not start")

    def signal(self, signum: int) -> None:
        assert self.process is not None
        os.kill(self.process.pid, signum)

    def kill(self) -> None:
        if self.process is not None:
            self.process.kill()
            self.process.wait(10)
            self.process = None


def bridge_command(redis_url: str, namespace: str) -> list[str]:
    return [str(Path(sys.executable).with_name("edgeroute")), "bridge", "--scenario", str(SCENARIO), "--period", "afternoon",
            "--redis", redis_url, "--namespace", namespace, "--realtime-factor", "1"]  # fmt: skip


def store_records(client: httpx.Client, junctions: list[str]) -> list[str]:
    vehicles = []
    for n in range(20):
        assert client.put(f"/v1/drivers/fault-driver-{n}/preferences", json=PREFERENCE).status_code == 200
        answer = client.post("/v1/routes", json={"source": junctions[n], "destination": junctions[-1 - n], "vehicle_id": f"fault-car-{n}"})
        assert answer.status_code == 200 and answer.json()["trip"]["registered"], answer.text
        vehicles.append(f"fault-car-{n}")
    return vehicles


def records_lost(client: httpx.Client, vehicles: list[str]) -> int:
    lost = 0
    for n, vehicle in enumerate(vehicles):
        lost += client.get(f"/v1/drivers/fault-driver-{n}/preferences").status_code != 200
        lost += client.get(f"/v1/vehicles/{vehicle}/trip").status_code != 200
    return lost


def edge_faults(rate: float) -> dict[str, Any]:
    junctions = list(Scenario.load(SCENARIO).network.junction_ids)
    workdir = Path(tempfile.mkdtemp(prefix="faults-"))
    redis = Redis(workdir)
    redis.start()
    namespace = f"faults-{uuid.uuid4().hex[:8]}"
    bridge = subprocess.Popen(bridge_command(redis.url, namespace), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    env = edge_node_env(SCENARIO, BUNDLES, redis.url, namespace, vehicle_key=VEHICLE_KEY, operator_key=OPERATOR_KEY, EDGEROUTE_STALE_AFTER_S="3")
    results: dict[str, Any] = {}
    try:
        with ServiceProcess(env, workers=2) as service, httpx.Client(base_url=service.url, headers=HEADERS, timeout=5) as client:
            service.start(ready_timeout_s=120.0)
            vehicles = store_records(client, junctions)
            with Load(service.url, junctions, rate) as load:
                time.sleep(5)
                for name in ("redis_freeze_10s", "redis_restart", "bridge_kill"):
                    start = time.monotonic()
                    time.sleep(5)
                    if name == "redis_freeze_10s":
                        redis.signal(signal.SIGSTOP)
                        time.sleep(10)
                        redis.signal(signal.SIGCONT)
                    elif name == "redis_restart":
                        redis.kill()
                        time.sleep(2)
                        redis.start()
                    else:
                        bridge.kill()
                        bridge.wait(10)
                        time.sleep(2)
                        bridge = subprocess.Popen(bridge_command(redis.url, namespace), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                    fault_end = time.monotonic()
                    time.sleep(20)
                    results[name] = {**load.summary(start, time.monotonic(), fault_end), "records_lost": records_lost(client, vehicles)}
                    print(name, results[name], flush=True)
    finally:
        bridge.kill()
        redis.kill()
        shutil.rmtree(workdir, ignore_errors=True)
    return results


def embedded_faults(rate: float) -> dict[str, Any]:
    junctions = list(Scenario.load(SCENARIO).network.junction_ids)
    env = {"EDGEROUTE_SCENARIO_DIR": str(SCENARIO), "EDGEROUTE_BUNDLES_DIR": str(BUNDLES), "EDGEROUTE_BUILD_SCENARIO": "false",
           "EDGEROUTE_OPERATOR_KEYS": OPERATOR_KEY, "EDGEROUTE_VEHICLE_KEYS": VEHICLE_KEY, "EDGEROUTE_BRIDGE_SPEED": "1",
           "EDGEROUTE_STALE_AFTER_S": "3", "EDGEROUTE_TORCH_THREADS": "1"}  # fmt: skip
    results: dict[str, Any] = {}
    with ServiceProcess(env) as service, httpx.Client(base_url=service.url, headers=HEADERS, timeout=5) as client:
        service.start(ready_timeout_s=180.0)
        vehicles = store_records(client, junctions)
        with Load(service.url, junctions, rate) as load:
            time.sleep(5)
            for name, signum in (("sumo_crash", signal.SIGKILL), ("sumo_hang", signal.SIGSTOP)):
                # The supervised SUMO child (multiprocessing's spawn), not its resource tracker.
                sumo = [p for p in _children(service.process.pid) if "spawn_main" in _cmdline(p)]  # type: ignore[union-attr]
                if not sumo:
                    raise RuntimeError("no SUMO child process found under the service: the fault cannot be injected")
                start = time.monotonic()
                time.sleep(5)
                for pid in sumo:
                    os.kill(pid, signum)
                fault_end = time.monotonic()
                time.sleep(30)
                results[name] = {**load.summary(start, time.monotonic(), fault_end), "records_lost": records_lost(client, vehicles), "sumo_pids": sumo}
                print(name, results[name], flush=True)
    return results


def _children(pid: int) -> list[int]:
    """Child processes of ``pid``, whichever of its threads started them (the supervisor is a thread)."""
    children: list[int] = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            children += [int(p) for p in (task / "children").read_text().split()]
        except OSError:
            continue
    return children


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rate", type=float, default=80.0)
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "faults.json")
    args = parser.parse_args()
    report = {"rate_per_s": args.rate, "edge": edge_faults(args.rate), "embedded": embedded_faults(args.rate)}
    write_json_report(args.out, report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
