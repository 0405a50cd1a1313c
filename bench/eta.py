"""How well a route's ETA predicts the trip, for each travel-time estimator, side by side.

The closed loop of ``edgeroute fleet evaluate`` at one routed share, in one process and without a
service: the share p of the window's trips is routed on the fastest candidate of the live (smoothed)
state at its departure and drives it unchanged. Every estimator predicts the same routes from the
same snapshot, so their errors |realized - eta| / realized are paired trip by trip. Realized is
SUMO insertion to arrival, as in the closed-loop report. Also written: each estimator's per-edge
error, split into the time on the edge and the wait at its end, to show where the error is.

    python bench/eta.py --scenario scenarios/bench-lust-crop --seeds 5000 5001 5002 --out bench/eta.json
"""

from __future__ import annotations

import argparse
import json
import pickle
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import libsumo  # noqa: E402

from models.network import RoadNetwork  # noqa: E402
from models.paths import QUEUE_DISCHARGE_SPEED_MPS, CandidateGenerator, edge_travel_times, signal_wait, timed_route  # noqa: E402
from models.snapshot import Snapshot  # noqa: E402
from models.travel_time import TravelTimeSmoother  # noqa: E402
from simulator_bridge.closed_loop import ClosedLoopConfig, episode_demand, write_demand  # noqa: E402
from simulator_bridge.scenario import Scenario  # noqa: E402
from simulator_bridge.simulation import Simulation  # noqa: E402

Estimator = Callable[[RoadNetwork, Snapshot, np.ndarray], float]


def cycle_averaged(network: RoadNetwork, snapshot: Snapshot, edges: np.ndarray) -> float:
    """The estimate before green windows: each edge's averaged travel time, plus the wait every red
    light shows now, whenever the vehicle gets there."""
    travel = np.minimum(snapshot.travel_time.astype(np.float64), network.length / QUEUE_DISCHARGE_SPEED_MPS)
    wait = signal_wait(network, snapshot)
    return float(travel[edges].sum() + wait[edges[:-1]].sum() + network.junction_crossing_s[edges[:-1]].sum())


def green_windows(network: RoadNetwork, snapshot: Snapshot, edges: np.ndarray) -> float:
    """The planner's Ta (``models.paths.timed_route``): the wait of the green window the vehicle
    reaches, the queue ahead of it, and the run to each stop line."""
    return timed_route(network, snapshot, edges, edge_travel_times(network, snapshot))[0]


ESTIMATORS: dict[str, Estimator] = {"cycle_averaged": cycle_averaged, "green_windows": green_windows}


def run_seed(scenario: Scenario, config: ClosedLoopConfig, seed: int, share: float, work: Path, dump: dict | None = None) -> list[dict]:
    network = scenario.network
    demand = episode_demand(scenario, config, 1.0, seed, share)
    routed_ids = {t.vehicle_id for t in demand.routed}
    route_file = work / f"eta-{seed}.rou.xml"
    write_demand(route_file, [t for t in demand.trips if t.vehicle_id not in routed_ids], rerouting=demand.background_rerouting)
    vtypes = [p for p in scenario.demand_files(config.period) if p.name.endswith(".add.xml")]
    generator = CandidateGenerator(network)
    smoother = TravelTimeSmoother(network)
    pending = list(demand.routed)
    probes: dict[str, dict] = {}
    everyone: dict[str, list[tuple[int, float]]] = {}  # vehicle -> (edge, time it entered it)
    end_s = demand.window[1] + config.drain_s
    with Simulation(scenario, config.period, seed=seed, demand_files=[*vtypes, route_file]) as sim:
        while sim.sim_time < end_s:
            sim.step()
            now = sim.sim_time
            snapshot = smoother.update(sim.read_snapshot())
            while pending and pending[0].depart_s <= now:
                trip = pending.pop(0)
                source = int(network.edge_from[network.edge_index[trip.edges[0]]])
                destination = int(network.edge_to[network.edge_index[trip.edges[-1]]])
                route = generator.candidates(source, destination, snapshot, k=1)[0]
                vid = f"probe.{trip.vehicle_id}"
                sim.add_vehicle(vid, route.edge_ids(network), type_id=trip.type_id)
                probes[vid] = {
                    "asked_s": now,
                    "edges": route.edges,
                    "eta": {name: f(network, snapshot, route.edges) for name, f in ESTIMATORS.items()},
                    "snapshot": snapshot,
                }
            for vid in libsumo.vehicle.getIDList():
                index = network.edge_index.get(libsumo.vehicle.getRoadID(vid))
                entered = everyone.setdefault(vid, [])
                if index is not None and (not entered or entered[-1][0] != index):
                    entered.append((index, now - 1.0))
        for vid, times in sim.arrivals.items():
            if vid in probes:
                probes[vid]["departed_s"], probes[vid]["arrived_s"] = times.departed_s, times.arrived_s
    for vid, probe in probes.items():
        probe["entered"] = everyone.get(vid, [])
    if dump is not None:
        dump[seed] = everyone
    return [dict(p, vehicle_id=vid, seed=seed) for vid, p in probes.items()]


def summarise(probes: list[dict]) -> dict:
    arrived = [p for p in probes if "arrived_s" in p]
    out: dict = {"probes": len(probes), "arrived": len(arrived)}
    realized = np.array([p["arrived_s"] - p["departed_s"] for p in arrived])
    for name in ESTIMATORS:
        eta = np.array([p["eta"][name] for p in arrived])
        error = np.abs(realized - eta) / realized
        ratio = realized / eta
        out[name] = {
            "error_median": float(np.median(error)),
            "error_p90": float(np.quantile(error, 0.9)),
            "realized_over_eta_median": float(np.median(ratio)),
            "realized_over_eta_p10": float(np.quantile(ratio, 0.1)),
            "realized_over_eta_p90": float(np.quantile(ratio, 0.9)),
        }
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenario", default="scenarios/bench-lust-crop")
    parser.add_argument("--period", default="evening")
    parser.add_argument("--share", type=float, default=0.3)
    parser.add_argument("--seeds", type=int, nargs="+", default=[5000, 5001, 5002])
    parser.add_argument("--window-s", type=float, default=900.0)
    parser.add_argument("--drain-s", type=float, default=600.0)
    parser.add_argument("--out", type=Path, default=Path("bench/eta.json"))
    parser.add_argument("--dump", type=Path, help="pickle every probe (snapshot, route, per-edge entry times) here")
    args = parser.parse_args()
    scenario = Scenario.load(args.scenario)
    config = ClosedLoopConfig(period=args.period, shares=(args.share,), seeds=tuple(args.seeds), window_s=args.window_s, drain_s=args.drain_s)
    started = time.monotonic()
    probes: list[dict] = []
    traversals: dict[int, dict] | None = {} if args.dump else None
    with tempfile.TemporaryDirectory() as tmp:
        for seed in args.seeds:
            probes += run_seed(scenario, config, seed, args.share, Path(tmp), traversals)
    if args.dump:
        with args.dump.open("wb") as f:
            pickle.dump({"probes": probes, "traversals": traversals}, f)
    report = {
        "command": " ".join(sys.argv),
        "scenario": str(args.scenario),
        "period": args.period,
        "share": args.share,
        "seeds": args.seeds,
        "wall_s": round(time.monotonic() - started, 1),
        **summarise(probes),
    }
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
