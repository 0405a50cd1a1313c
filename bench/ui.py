"""UI benchmark: the operator map (``GET /ui``) on the full LuST map in Debian's headless Chromium.

Writes bench/ui.json and the screenshot docs/ui.png. Run alone (the soak dominates its length):

    .venv/bin/python bench/ui.py [--loads 5] [--soak-s 600] [--sample-s 10] [--scenario DIR] [--out bench/ui.json]

The node: ``edgeroute serve`` (one worker, edge mode on a throwaway redis-server) on
``scenarios/bench-lust-full``, or, without that folder, on the full LuST road network converted
into a temporary serving folder (bench/service.py's ``serving_folder_for_full_map``), with an
untrained generic bundle. Its live state is bench/paths.py's congested snapshot with occupancy
added, republished with a new seq every second as a bridge would, so every frame of
``/v1/state/events`` carries the per-edge arrays and makes the page recolour the whole map.

* ``draw``: ``--loads`` cold page loads (a fresh browser context each): milliseconds from the
  navigation's start until every edge is drawn (``edgerouteUI.stats.firstDrawMs``: the page, its
  script, ``/v1/network?edges=true`` fetched and parsed, and the first draw), the first draw's own
  duration, and the network document's size. Goal: under 1 s.
* ``overlay``: one page open for ``--soak-s`` seconds with a route shown; every ``--sample-s``
  the JS heap after a forced garbage collection, the DOM nodes and event listeners (Chrome
  DevTools Protocol ``Performance.getMetrics``), and the frames and redraws the page counted.
  Goals: about one frame a second, and no growth of the heap (its least-squares slope after the
  first minute) or of the DOM.

The browser and the server share this machine's cores (and, on a shared machine, other work's).
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import platform
import shutil
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
BENCH = REPO / "bench"
# bench/service.py would shadow the ``service`` package: Python puts the script's folder first on sys.path.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != BENCH]
sys.path.insert(0, str(REPO))

import service.planner  # noqa: E402,F401  (the package, before bench/ is on sys.path again)
from simulator_bridge.fleet import ServiceProcess, edge_node_env  # noqa: E402
from simulator_bridge.redis_client import connect  # noqa: E402
from simulator_bridge.scenario import Scenario  # noqa: E402
from simulator_bridge.state_bus import RedisStateBus  # noqa: E402


def _bench_service() -> Any:
    """bench/service.py as a module (its name is the package's, so it is loaded by path)."""
    spec = importlib.util.spec_from_file_location("bench_service", BENCH / "service.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


bench_service = _bench_service()
from paths import congested_snapshot, routable_pairs  # noqa: E402  (bench/ is on sys.path again)
from reporting import write_json_report  # noqa: E402

FULL_MAP = REPO / "scenarios" / "bench-lust-full"
DRAW_GOAL_MS = 1000.0
#: A heap that grows by less than this per minute after the first is taken as not growing.
HEAP_SLOPE_GOAL_KB_PER_MIN = 64.0
VIEWPORT = {"width": 1400, "height": 860}
DRAWN = "() => { const s = window.edgerouteUI && window.edgerouteUI.stats; return s && s.firstDrawMs !== null && s.drawnEdges === s.edges; }"


def node_network(work: Path, scenario: Path | None) -> tuple[Path, str]:
    if scenario is not None:
        return scenario, str(scenario)
    if (FULL_MAP / "scenario.json").is_file():
        return FULL_MAP, "scenarios/bench-lust-full"
    print("converting the full LuST network (scenarios/bench-lust-full does not exist) ...", flush=True)
    return bench_service.serving_folder_for_full_map(work)


def live_snapshot(network: Any) -> Any:
    """The congested snapshot, with occupancy in step with its slowdown (up to about a quarter of the lanes covered)."""
    snapshot = congested_snapshot(network, seed=0)
    slowdown = 1.0 - network.free_flow_time / np.maximum(snapshot.travel_time, 1e-6)
    snapshot.occupancy = np.clip(slowdown * 0.4, 0.0, 1.0).astype(np.float32)
    snapshot.seq = 0
    return snapshot


def cold_loads(browser: Any, url: str, loads: int) -> list[dict[str, Any]]:
    results = []
    for _ in range(loads):
        context = browser.new_context(viewport=VIEWPORT)
        page = context.new_page()
        page.goto(f"{url}/ui")
        page.wait_for_function(DRAWN, timeout=60_000)
        stats = page.evaluate("() => window.edgerouteUI.stats")
        resource = page.evaluate(
            "() => { const r = performance.getEntriesByType('resource').find(e => e.name.includes('/v1/network')); "
            "return r ? {fetch_ms: r.duration, bytes: r.decodedBodySize} : null; }"
        )
        document = page.evaluate("() => performance.getEntriesByType('navigation')[0].responseEnd")
        results.append({
            "load_average_1m": bench_service.load_average()[0],
            "edges_drawn": stats["drawnEdges"],
            "page_received_ms_since_navigation": round(document, 1),
            "script_start_ms_since_navigation": round(stats["scriptStartMs"], 1),
            "network_parsed_ms_since_navigation": round(stats["networkParsedMs"], 1),
            "first_draw_ms_since_navigation": round(stats["firstDrawMs"], 1),
            "first_draw_duration_ms": round(stats["firstDrawDurationMs"], 1),
            "network_fetch_ms": round(resource["fetch_ms"], 1) if resource else None,
            "network_bytes": resource["bytes"] if resource else None,
        })  # fmt: skip
        context.close()
    return results


def click_route(page: Any, network: Any, operator_key: str) -> dict[str, Any]:
    """Type the key and click two junctions far apart that a route joins; the route the page shows."""
    page.fill("#api-key", operator_key)
    rng = np.random.default_rng(3)
    pairs = routable_pairs(network, 40, rng)
    source, destination = max(pairs, key=lambda p: float(np.hypot(*(network.junction_xy[p[0]] - network.junction_xy[p[1]]))))
    for junction in (source, destination):
        x, y = network.junction_xy[junction]
        lon, lat = network.xy_to_lonlat(x, y)
        sx, sy = page.evaluate("p => window.edgerouteUI.project(p)", [float(lon), float(lat)])
        box = page.locator("#map").bounding_box()
        page.mouse.click(box["x"] + sx, box["y"] + sy)
    page.wait_for_function("() => { const r = window.edgerouteUI.route; return r && (r.response || r.failed); }", timeout=30_000)
    route = page.evaluate("() => window.edgerouteUI.route")
    return {"shown": route.get("response") is not None, "edges": len(route.get("drawnEdges") or []),
            "candidates": len((route.get("response") or {}).get("candidates", []))}  # fmt: skip


def sample(page: Any, cdp: Any, started: float) -> dict[str, Any]:
    cdp.send("HeapProfiler.collectGarbage")
    metrics = {m["name"]: m["value"] for m in cdp.send("Performance.getMetrics")["metrics"]}
    stats = page.evaluate("() => window.edgerouteUI.stats")
    return {
        "t_s": round(time.monotonic() - started, 1),
        "heap_mb": round(metrics["JSHeapUsedSize"] / 2**20, 3),
        "dom_nodes": int(metrics["Nodes"]),
        "listeners": int(metrics["JSEventListeners"]),
        "frames": stats["frames"],
        "edge_frames": stats["edgeFrames"],
        "draws": stats["draws"],
        "mean_draw_ms": round(stats["sumDrawMs"] / max(1, stats["draws"]), 2),
        "max_draw_ms": round(stats["maxDrawMs"], 1),
    }


def soak(page: Any, seconds: float, every_s: float) -> dict[str, Any]:
    cdp = page.context.new_cdp_session(page)
    cdp.send("Performance.enable")
    started = time.monotonic()
    samples = [sample(page, cdp, started)]
    while time.monotonic() - started < seconds:
        time.sleep(min(every_s, max(0.0, seconds - (time.monotonic() - started))))
        samples.append(sample(page, cdp, started))
        s = samples[-1]
        print(f"  {s['t_s']:6.0f} s: heap {s['heap_mb']:.2f} MB, {s['dom_nodes']} nodes, {s['frames']} frames, draw {s['mean_draw_ms']} ms", flush=True)
    first, last = samples[0], samples[-1]
    after_warmup = [s for s in samples if s["t_s"] >= 60.0] or samples
    slope = 0.0
    if len(after_warmup) >= 3:
        t = np.array([s["t_s"] for s in after_warmup]) / 60.0
        slope = float(np.polyfit(t, [s["heap_mb"] * 1024 for s in after_warmup], 1)[0])
    elapsed = last["t_s"] - first["t_s"]
    frames_per_s = (last["frames"] - first["frames"]) / elapsed if elapsed else 0.0
    return {
        "duration_s": round(elapsed, 1),
        "frames_per_s": round(frames_per_s, 3),
        "edge_frames": last["edge_frames"] - first["edge_frames"],
        "redraws": last["draws"] - first["draws"],
        "mean_draw_ms": last["mean_draw_ms"],
        "max_draw_ms": last["max_draw_ms"],
        "heap_mb_first_last": [first["heap_mb"], last["heap_mb"]],
        "heap_slope_kb_per_min_after_first_minute": round(slope, 2),
        "dom_nodes_first_last": [first["dom_nodes"], last["dom_nodes"]],
        "listeners_first_last": [first["listeners"], last["listeners"]],
        "within_goal": bool(abs(frames_per_s - 1.0) < 0.1 and slope < HEAP_SLOPE_GOAL_KB_PER_MIN and last["dom_nodes"] <= first["dom_nodes"] + 50),
        "samples": samples,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--loads", type=int, default=5, help="cold page loads timed")
    parser.add_argument("--soak-s", type=float, default=600.0, help="seconds the page stays open on the live overlay")
    parser.add_argument("--sample-s", type=float, default=10.0, help="seconds between memory samples")
    parser.add_argument("--scenario", type=Path, default=None, help="serve this scenario folder instead of the full LuST map (for a quick try)")
    parser.add_argument("--screenshot", type=Path, default=REPO / "docs" / "ui.png")
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "ui.json")
    args = parser.parse_args()
    chromium = shutil.which("chromium")
    if chromium is None:
        raise SystemExit("Debian's chromium is not installed (`make chromium` installs it)")
    from playwright.sync_api import sync_playwright

    began = time.monotonic()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        scenario_dir, source = node_network(work, args.scenario)
        network = Scenario.load(scenario_dir).network
        redis = bench_service.ThrowawayRedis(work)
        namespace = f"bench-ui-{uuid.uuid4().hex[:8]}"
        publisher = bench_service.SnapshotPublisher(RedisStateBus(connect(redis.url), namespace=namespace), live_snapshot(network))
        publisher.publish_once()
        env = edge_node_env(
            scenario_dir, bench_service.untrained_bundle_dir(network, work), redis.url, namespace,
            vehicle_key=bench_service.VEHICLE_KEY, operator_key=bench_service.OPERATOR_KEY,
        )  # fmt: skip
        node = ServiceProcess(env, workers=1)
        report: dict[str, Any] = {
            "what": "the operator map (GET /ui) in Debian's headless Chromium, driven by Playwright",
            "network": {"source": source, "junctions": network.num_junctions, "edges": network.num_edges},
            "state": "bench/paths.py's congested snapshot with occupancy, republished with a new seq every second (every frame recolours every edge)",
            "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "load_average_start": bench_service.load_average(), "browser": None},
            "goals": {"draw_ms": DRAW_GOAL_MS, "frames_per_s": 1.0, "heap_slope_kb_per_min": HEAP_SLOPE_GOAL_KB_PER_MIN},
        }
        try:
            node.start(ready_timeout_s=180.0, on_wait=publisher.publish_once)
            publisher.start()
            with sync_playwright() as playwright:
                browser = playwright.chromium.launch(executable_path=chromium, headless=True)
                report["machine"]["browser"] = f"chromium {browser.version}"
                print(f"{network.num_edges} edges: {args.loads} cold loads ...", flush=True)
                loads = cold_loads(browser, node.url, args.loads)
                first_draw = [entry["first_draw_ms_since_navigation"] for entry in loads]
                report["draw"] = {
                    "loads": loads,
                    "median_ms": round(float(np.median(first_draw)), 1),
                    "max_ms": round(float(np.max(first_draw)), 1),
                    "within_goal": bool(np.max(first_draw) < DRAW_GOAL_MS),
                }
                print(f"  first full draw: median {report['draw']['median_ms']} ms, max {report['draw']['max_ms']} ms", flush=True)
                page = browser.new_context(viewport=VIEWPORT).new_page()
                page.goto(f"{node.url}/ui")
                page.wait_for_function(DRAWN, timeout=60_000)
                page.wait_for_function("() => window.edgerouteUI.stats.edgeFrames > 0", timeout=30_000)
                report["route"] = click_route(page, network, bench_service.OPERATOR_KEY)
                page.wait_for_timeout(1500)  # the next frame, so the screenshot shows the live colours
                args.screenshot.parent.mkdir(parents=True, exist_ok=True)
                page.screenshot(path=str(args.screenshot))
                report["screenshot"] = str(args.screenshot.relative_to(REPO)) if args.screenshot.is_relative_to(REPO) else str(args.screenshot)
                print(f"overlay soak: {args.soak_s:g} s ...", flush=True)
                report["overlay"] = soak(page, args.soak_s, args.sample_s)
                browser.close()
        finally:
            publisher.stop()
            node.stop()
            redis.close()
    report["machine"]["load_average_end"] = bench_service.load_average()
    report["wall_s"] = round(time.monotonic() - began, 1)
    write_json_report(args.out, report)
    print(f"wrote {args.out} in {report['wall_s']} s")


if __name__ == "__main__":
    main()
