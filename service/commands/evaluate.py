"""`edgeroute evaluate`: all policies on the same requests, afternoon and evening (simulator_bridge.evaluation)."""

from __future__ import annotations

import argparse
from pathlib import Path

from models.bundle import load_bundle
from models.features import feature_spec
from models.errors import EdgerouteError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("evaluate", help="compare the models with shortest-distance, fastest and greedy baselines")
    p.add_argument("--scenario", required=True, type=Path)
    p.add_argument("--bundles", nargs="+", required=True, type=Path, help="the generic bundle and any preference bundles")
    p.add_argument("--out", type=Path, default=Path("runs/evaluation"))
    p.add_argument("--periods", default="afternoon,evening")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--requests", type=int, default=150, help="requests per episode")
    p.add_argument(
        "--allow-other-network", action="store_true",
        help="accept bundles trained on another road network, to measure transfer (serving still refuses them)",
    )
    p.set_defaults(handler=_run)


def _run(args: argparse.Namespace) -> int:
    from simulator_bridge.evaluation import evaluate
    from simulator_bridge.route_env import EnvConfig
    from simulator_bridge.scenario import Scenario

    scenario = Scenario.load(args.scenario)
    periods = tuple(p.strip() for p in args.periods.split(",") if p.strip())
    for period in periods:
        scenario.begin_time(period)  # a misspelled period fails before any simulation starts
    if args.seeds < 1 or args.requests < 1:
        raise EdgerouteError("--seeds and --requests must be at least 1")
    fingerprint = None if args.allow_other_network else scenario.network.fingerprint
    bundles = [load_bundle(b, expected_fingerprint=fingerprint, expected_feature_spec=feature_spec()) for b in args.bundles]
    kinds = [b.manifest.kind for b in bundles]
    if kinds.count("generic") != 1:
        raise EdgerouteError(f"give exactly one generic bundle (got {kinds.count('generic')})")
    report = evaluate(
        scenario, bundles, args.out, periods=periods, seeds=args.seeds, env_config=EnvConfig(requests_per_episode=args.requests)
    )
    print((args.out / "report.md").read_text())
    print(f"wrote {args.out}/report.json, report.md, requests.csv and plots")
    return 0 if report else 1
