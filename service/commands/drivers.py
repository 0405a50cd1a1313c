"""``edgeroute drivers``: synthetic driving histories from SUMO, and driver profiles from histories.

    edgeroute drivers simulate --scenario DIR --drivers N --hours H --seed S --out DIR
    edgeroute drivers profile --trajectories FILE --scenario DIR [--json] [--traffic-log FILE.npz] [--method M]

``simulate`` writes ``<out>/<driver>.csv`` (the trajectory format of docs/trajectories.md) and
``<out>/<driver>.truth.json`` (the hidden preference vector, behaviour model and per-traversal
modes). ``profile`` prints the preference vector p identified from one history, with per-attribute
confidence, using ``models.profiling.profile_trajectory_file`` (the function the service calls).
It exits 2, listing bad lines, when fewer than ``--min-usable-share`` of the rows are usable. The
CLI imports this module alone for ``drivers`` commands, so profiling starts without torch.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from models.errors import EdgerouteError


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("drivers", help="simulate synthetic driving histories, or profile a driver's history")
    sub = parser.add_subparsers(dest="drivers_command", required=True, metavar="SUBCOMMAND")

    simulate = sub.add_parser("simulate", help="drive synthetic drivers with hidden preferences through SUMO")
    simulate.add_argument("--scenario", type=Path, required=True, metavar="DIR", help="scenario folder (edgeroute scenario build)")
    simulate.add_argument("--drivers", type=int, default=20, metavar="N", help="number of drivers, all in the same SUMO runs (default 20)")
    simulate.add_argument("--hours", type=float, default=1.0, metavar="H", help="hours of driving per driver (default 1)")
    simulate.add_argument("--seed", type=int, default=0, metavar="S", help="seed of preferences, trips and SUMO (default 0)")
    simulate.add_argument("--out", type=Path, required=True, metavar="DIR", help="folder for <driver>.csv and <driver>.truth.json")
    simulate.set_defaults(handler=run_simulate)

    profile = sub.add_parser("profile", help="identify a driver's preference vector from a trajectory file")
    profile.add_argument("--trajectories", type=Path, required=True, metavar="FILE", help="CSV or JSON Lines history")
    profile.add_argument("--scenario", type=Path, required=True, metavar="DIR", help="scenario folder whose network the history drove")
    profile.add_argument("--json", action="store_true", help="print the profile and parse report as JSON")
    profile.add_argument("--traffic-log", type=Path, metavar="FILE",
                         help="per-edge occupancy (and travel time) over the history's clock, an .npz of OccupancyLog.save; "
                              "without it, or when it holds none of the history's times, route choice leaves traffic unknown")
    profile.add_argument("--method", choices=("route-choice", "normal-share"), default="route-choice",
                         help="which method's answer the profile gives (default route-choice; the other is shown beside it)")
    profile.add_argument("--min-usable-share", type=float, default=0.5, metavar="S",
                         help="refuse a file with fewer usable rows than this share (default 0.5)")
    profile.set_defaults(handler=run_profile)


def run_simulate(args: argparse.Namespace) -> int:
    from simulator_bridge.drivers import simulate_drivers, write_history
    from simulator_bridge.errors import SyntheticDriverError
    from simulator_bridge.scenario import Scenario

    if args.drivers < 1:
        raise SyntheticDriverError(f"--drivers must be at least 1, got {args.drivers}")
    if not (args.hours > 0 and math.isfinite(args.hours)):
        raise SyntheticDriverError(f"--hours must be a positive number of hours per driver, got {args.hours}")
    if args.out.exists() and not args.out.is_dir():
        raise SyntheticDriverError(f"--out {args.out} is a file; give a folder for the histories")
    scenario = Scenario.load(args.scenario)
    network = scenario.network
    histories = simulate_drivers(scenario, args.drivers, args.hours, args.seed,
                                 progress=lambda line: print(line, file=sys.stderr))
    for history in histories:
        csv_path, _ = write_history(args.out, history, network)
        prefs = history.preferences
        print(f"{csv_path}: {len(history.records)} records, {history.hours:.2f} h, {len(history.traversals)} traversals, "
              f"{history.calm.mean():.0%} calm; truth {prefs.road_type}/{prefs.lanes}/{prefs.complexity}/{prefs.traffic}")
    return 0


def run_profile(args: argparse.Namespace) -> int:
    from models.profiling import OccupancyLog, ProfilingConfig, profile_trajectory_file
    from simulator_bridge.scenario import Scenario

    if not 0.0 <= args.min_usable_share <= 1.0:
        raise EdgerouteError(f"--min-usable-share must be a share between 0 and 1, got {args.min_usable_share}")
    config = ProfilingConfig(method=args.method, min_usable_share=args.min_usable_share)
    scenario = Scenario.load(args.scenario)
    network = scenario.network
    traffic = None if args.traffic_log is None else OccupancyLog.load(args.traffic_log, network.num_edges)
    try:
        profile, report = profile_trajectory_file(args.trajectories, network, traffic, config=config)
    except IsADirectoryError:
        raise EdgerouteError(f"--trajectories {args.trajectories} is a folder; give one driver's CSV or JSON Lines file") from None
    if traffic is not None and "lookup" not in profile.traffic_source:
        span = f"its rows span {traffic.times[0]:g}-{traffic.times[-1]:g} s" if len(traffic.times) else "it has no rows"
        print(f"edgeroute: warning: --traffic-log {args.traffic_log} holds none of the history's times ({span}); "
              f"route choice has no traffic, and the normal-share rule's comes from: {profile.traffic_source}", file=sys.stderr)
    if args.json:
        print(json.dumps({"profile": profile.to_dict(), "report": report.to_dict()}, indent=2))
    else:
        print(report.summary())
        print(profile.describe())
    return 0
