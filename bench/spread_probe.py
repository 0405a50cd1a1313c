"""Scratch probe: does charging edges for the vehicles already routed onto them spread a fleet?

In-process closed loop (as bench/eta.py): the share p of the window's trips is routed at departure
on the fastest path of the live (smoothed) state, with edge costs raised by ``lam`` x headway per
upcoming routed vehicle per lane, and drives it unchanged.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import libsumo  # noqa: E402

from models.paths import QUEUE_HEADWAY_S, CandidateGenerator  # noqa: E402
from models.travel_time import TravelTimeSmoother  # noqa: E402
from simulator_bridge.closed_loop import ClosedLoopConfig, episode_demand, write_demand  # noqa: E402
from simulator_bridge.scenario import Scenario  # noqa: E402
from simulator_bridge.simulation import Simulation  # noqa: E402


def run(scenario: Scenario, config: ClosedLoopConfig, seed: int, share: float, scale: float, lam: float, work: Path, replan_s: float = 0.0) -> dict:
    network = scenario.network
    demand = episode_demand(scenario, config, scale, seed, share)
    routed_ids = {t.vehicle_id for t in demand.routed}
    route_file = work / f"spread-{seed}.rou.xml"
    write_demand(route_file, [t for t in demand.trips if t.vehicle_id not in routed_ids], rerouting=demand.background_rerouting)
    vtypes = [p for p in scenario.demand_files(config.period) if p.name.endswith(".add.xml")]
    generator = CandidateGenerator(network, load_charge_s=lam * QUEUE_HEADWAY_S)
    smoother = TravelTimeSmoother(network)
    pending = list(demand.routed)
    routed: dict[str, float] = {}
    end_s = demand.window[1] + config.drain_s
    window_trips = {t.vehicle_id: t.depart_s for t in demand.trips if demand.window[0] <= t.depart_s < demand.window[1]}
    arrived_at: dict[str, float] = {}
    routed_dest: dict[str, int] = {}
    replans = 0
    with Simulation(scenario, config.period, seed=seed, demand_files=[*vtypes, route_file]) as sim:
        while sim.sim_time < end_s:
            sim.step()
            now = sim.sim_time
            for vid in libsumo.simulation.getArrivedIDList():
                arrived_at[vid] = now
            snapshot = smoother.update(sim.read_snapshot())
            if replan_s and now % replan_s < 1.0:
                replans += replan(sim, network, generator, snapshot, routed_dest, now)
            while pending and pending[0].depart_s <= now:
                trip = pending.pop(0)
                source = int(network.edge_from[network.edge_index[trip.edges[0]]])
                destination = int(network.edge_to[network.edge_index[trip.edges[-1]]])
                route = generator.candidates(source, destination, snapshot, k=1)[0]
                sim.add_vehicle(trip.vehicle_id, route.edge_ids(network), type_id=trip.type_id)
                routed[trip.vehicle_id] = trip.depart_s
                routed_dest[trip.vehicle_id] = destination
        arrivals = dict(sim.arrivals)
    realized = [arrivals[v].arrived_s - arrivals[v].departed_s for v in routed if v in arrivals and arrivals[v].arrived_s is not None]
    at_limit = [(arrivals[v].arrived_s if v in arrivals and arrivals[v].arrived_s is not None else end_s) - d for v, d in routed.items()]
    city = [arrived_at.get(v, end_s) - d for v, d in window_trips.items()]
    return {
        "seed": seed, "share": share, "scale": scale, "lam": lam, "routed": len(routed), "replan_s": replan_s, "replans_per_vehicle": replans / max(len(routed), 1),
        "arrived": len(realized) / max(len(routed), 1), "realized_mean": float(np.mean(realized)),
        "at_limit_mean": float(np.mean(at_limit)), "city_at_limit": float(np.mean(city)),
    }


def replan(sim: Simulation, network, generator: CandidateGenerator, snapshot, destinations: dict[str, int], now: float) -> int:
    """Re-plan every running routed vehicle from its current edge, as the service's ETA trigger
    does: push the new route when its eta_s beats the remaining route's by 10 %."""
    pushed = 0
    running = set(libsumo.vehicle.getIDList())
    for vid, destination in destinations.items():
        if vid not in running:
            continue
        road = libsumo.vehicle.getRoadID(vid)
        edge = network.edge_index.get(road)
        if edge is None or int(network.edge_to[edge]) == destination:
            continue
        route = list(libsumo.vehicle.getRoute(vid))[libsumo.vehicle.getRouteIndex(vid):]
        try:
            current = generator.path_from_edges([network.edge_index[e] for e in route], snapshot)
            new = generator.fastest_from_edge(edge, destination, snapshot)
        except Exception:
            continue
        if new.edges.tolist() != current.edges.tolist() and new.eta_s < current.eta_s * 0.9:
            libsumo.vehicle.setRoute(vid, new.edge_ids(network))
            pushed += 1
    return pushed


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--scenario", default="scenarios/bench-lust-crop")
    parser.add_argument("--share", type=float, default=1.0)
    parser.add_argument("--scale", type=float, default=1.3)
    parser.add_argument("--lams", type=float, nargs="+", default=[0.0, 0.1, 0.3])
    parser.add_argument("--seeds", type=int, nargs="+", default=[5000])
    parser.add_argument("--window-s", type=float, default=600.0)
    parser.add_argument("--replan-s", type=float, default=0.0)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    scenario = Scenario.load(args.scenario)
    config = ClosedLoopConfig(shares=(args.share,), seeds=tuple(args.seeds), window_s=args.window_s, drain_s=600.0)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in args.seeds:
            for lam in args.lams:
                t0 = time.monotonic()
                row = run(scenario, config, seed, args.share, args.scale, lam, Path(tmp), args.replan_s)
                row["wall_s"] = round(time.monotonic() - t0, 1)
                print(json.dumps(row), flush=True)
                rows.append(row)
    if args.out:
        args.out.write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()
