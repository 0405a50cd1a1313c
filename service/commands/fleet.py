"""``edgeroute fleet evaluate``: the closed-loop evaluation (simulator_bridge.closed_loop);
``fleet train`` and ``fleet compare``: closed-loop fine-tuning and its in-process check
(simulator_bridge.fleet_training)."""

from __future__ import annotations

import argparse
import shutil
import socket
import subprocess
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

from models.errors import EdgerouteError

if TYPE_CHECKING:
    from models.bundle import LoadedBundle
    from simulator_bridge.scenario import Scenario


def _levels(text: str) -> dict[str, float]:
    levels: dict[str, float] = {}
    for part in (p.strip() for p in text.split(",") if p.strip()):
        name, sep, value = part.partition("=")
        try:
            levels[name.strip()] = float(value)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{part!r}: give a level as NAME=SCALE, e.g. calibrated=1.0,heavy=1.3") from None
        if not sep or not name.strip():
            raise argparse.ArgumentTypeError(f"{part!r}: give a level as NAME=SCALE, e.g. calibrated=1.0,heavy=1.3")
    return levels


def _floats(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(p) for p in text.split(",") if p.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give comma-separated numbers, e.g. 0.3,1.0") from None


def _seeds(text: str) -> tuple[int, ...]:
    """``5000-5009`` or ``1,2,3``."""
    try:
        if "-" in text:
            first, last = (int(p) for p in text.split("-", 1))
            return tuple(range(first, last + 1))
        return tuple(int(p) for p in text.split(",") if p.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give seeds as FIRST-LAST or a comma-separated list") from None


def register(sub: argparse._SubParsersAction) -> None:
    from simulator_bridge.closed_loop import POLICIES

    fleet = sub.add_parser("fleet", help="closed-loop evaluation: SUMO vehicles driving against a served node")
    commands = fleet.add_subparsers(dest="fleet_command", required=True, metavar="COMMAND")
    p = commands.add_parser("evaluate", help="every policy at routed shares p and demand levels, side by side on the same trips")
    p.add_argument("--scenario", required=True, type=Path)
    p.add_argument("--bundles", required=True, type=Path, help="folder of the bundles the served node activates")
    p.add_argument("--out", type=Path, default=Path("runs/closed-loop"))
    p.add_argument("--period", default="evening")
    p.add_argument("--levels", type=_levels, help="NAME=SCALE,... (default: calibrated=1.0 and the heavy scale `fleet heavy` recorded)")
    p.add_argument("--shares", type=_floats, default=(0.1, 0.3, 0.6, 1.0), help="routed shares p, each in (0, 1]")
    p.add_argument("--policies", default=",".join(POLICIES), help=f"comma-separated, from {', '.join(POLICIES)}")
    p.add_argument("--seeds", type=_seeds, default=(5000,), help="FIRST-LAST or a list (default 5000)")
    p.add_argument("--window-s", type=float, help="trips departing this long from the reference time are evaluated "
                   "(default: the window the recorded heavy level was found with, without --levels; else 1200)")  # fmt: skip
    p.add_argument("--drain-s", type=float, help="simulated time after the window for trips to arrive (default: as --window-s; else 600)")
    p.add_argument("--telemetry-period-s", type=float, default=5.0)
    p.add_argument("--background-rerouting", type=float, default=0.0, help="share of background trips with SUMO's rerouting device")
    p.add_argument("--service-env", action="append", default=[], metavar="NAME=VALUE", help="a setting of the served node (repeatable)")
    p.add_argument("--resume", action="store_true", help="reuse the episodes already journalled in --out/episodes.jsonl")
    p.add_argument("--redis", help="Redis URL for the node and the state bus (default: a throwaway redis-server on loopback)")
    p.set_defaults(handler=_evaluate)

    t = commands.add_parser("train", help="fine-tune a generic bundle in the closed loop, on the trips its choices slow down")
    t.add_argument("--scenario", required=True, type=Path)
    t.add_argument("--bundle", required=True, type=Path, help="the generic bundle to start from")
    t.add_argument("--out", required=True, type=Path, help="folder for generic.bundle and generic.fleet-train.json")
    t.add_argument("--period", default="evening")
    t.add_argument("--episodes", type=int, default=30)
    t.add_argument("--scales", type=_floats, default=(1.0, 1.3), help="demand scales the episodes cycle through")
    t.add_argument("--shares", type=_floats, default=(0.3, 0.6, 1.0), help="routed shares p the episodes cycle through")
    t.add_argument("--seed", type=int, default=6000, help="episode i drives seed + i (keep clear of the evaluation's 5000-5099)")
    t.add_argument("--updates-per-episode", type=int, default=120)
    t.set_defaults(handler=_train)

    h = commands.add_parser("heavy", help="search the heavy demand level (>= 90% of fastest-path vehicles arrive) and record it in scenario.json")
    h.add_argument("--scenario", required=True, type=Path)
    h.add_argument("--period", default="evening")
    h.add_argument("--share", type=float, default=0.3)
    h.add_argument("--seeds", type=_seeds, default=(5000, 5001))
    h.set_defaults(handler=_heavy)

    c = commands.add_parser("compare", help="model, greedy and fastest on the same in-process closed-loop episodes")
    c.add_argument("--scenario", required=True, type=Path)
    c.add_argument("--bundle", required=True, type=Path, help="the generic bundle whose Q-values the model policy uses")
    c.add_argument("--out", required=True, type=Path, help="JSON file of every episode's summary")
    c.add_argument("--period", default="evening")
    c.add_argument("--scales", type=_floats, default=(1.0, 1.3))
    c.add_argument("--shares", type=_floats, default=(0.3, 0.6, 1.0))
    c.add_argument("--seeds", type=_seeds, default=tuple(range(5010, 5016)))
    c.add_argument("--policies", default="model,greedy,fastest", help="comma-separated, from model, greedy, fastest")
    c.add_argument("--load-charge-s", type=float, default=0.6, help="the load charge of model and greedy (0: the live state alone)")
    c.add_argument("--future-usage", choices=("all", "routed"), default="all",
                   help="whose remaining routes the charge and the model see: every vehicle's (SUMO's count) or the routed ones' (what a node knows)")  # fmt: skip
    c.set_defaults(handler=_compare)


@contextmanager
def throwaway_redis() -> Iterator[str]:
    """A redis-server with no persistence on a free loopback port, stopped afterwards."""
    binary = shutil.which("redis-server")
    if binary is None:
        raise EdgerouteError("no redis-server on PATH: install Debian's redis-server (`make redis-server`) or pass --redis URL")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    workdir = tempfile.mkdtemp(prefix="edgeroute-redis-")
    process = subprocess.Popen([binary, "--port", str(port), "--bind", "127.0.0.1", "--save", "", "--dir", workdir], stdout=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                break
            except OSError:
                time.sleep(0.05)
        else:
            raise EdgerouteError(f"redis-server did not start on port {port} within 10 s")
        yield f"redis://127.0.0.1:{port}/0"
    finally:
        process.terminate()
        process.wait(10)
        shutil.rmtree(workdir, ignore_errors=True)


def _evaluate(args: argparse.Namespace) -> int:
    from simulator_bridge.closed_loop import ClosedLoopConfig, evaluate_closed_loop
    from simulator_bridge.scenario import Scenario

    env: dict[str, str] = {}
    for item in args.service_env:
        name, sep, value = item.partition("=")
        if not sep or not name.startswith("EDGEROUTE_"):
            raise EdgerouteError(f"--service-env {item!r}: give EDGEROUTE_NAME=VALUE")
        env[name] = value
    scenario = Scenario.load(args.scenario)
    levels = args.levels
    window_s, drain_s = args.window_s, args.drain_s
    if levels is None:
        from simulator_bridge.fleet_training import recorded_heavy

        # The heavy level holds for the window it was found with: a longer one piles up more traffic.
        record = recorded_heavy(scenario, args.period)
        levels = {"calibrated": 1.0, "heavy": float(record["heavy_scale"])}
        window_s = float(record["window_s"]) if window_s is None else window_s
        drain_s = float(record["drain_s"]) if drain_s is None else drain_s
    config = ClosedLoopConfig(
        period=args.period, levels=levels, shares=args.shares, seeds=args.seeds,
        policies=tuple(p.strip() for p in args.policies.split(",") if p.strip()),
        window_s=1200.0 if window_s is None else window_s, drain_s=600.0 if drain_s is None else drain_s, telemetry_period_s=args.telemetry_period_s,
        background_rerouting_share=args.background_rerouting, service_env=env,
    )  # fmt: skip
    if not args.bundles.is_dir() or not any(args.bundles.glob("*.bundle")):
        raise EdgerouteError(f"--bundles {args.bundles}: no *.bundle files there; give the folder of the scenario's bundles")
    scenario.reference_time(config.period)
    if args.redis:
        evaluate_closed_loop(scenario, config, args.out, redis_url=args.redis, bundles_dir=args.bundles, resume=args.resume)
    else:
        with throwaway_redis() as url:
            evaluate_closed_loop(scenario, config, args.out, redis_url=url, bundles_dir=args.bundles, resume=args.resume)
    print((args.out / "report.md").read_text())
    print(f"wrote {args.out}/report.json, report.md, trips.csv and realized_vs_share.png")
    return 0


def _generic_bundle(path: Path, scenario: "Scenario") -> "LoadedBundle":
    from models.bundle import load_bundle_bytes
    from models.features import feature_spec

    if not path.is_file():
        raise EdgerouteError(f"--bundle {path}: no such file; give a generic .bundle trained on this scenario")
    bundle = load_bundle_bytes(path.read_bytes(), expected_fingerprint=scenario.network.fingerprint, expected_feature_spec=feature_spec())
    if bundle.manifest.kind != "generic":
        raise EdgerouteError(f"--bundle {path}: {bundle.manifest.ref} is a {bundle.manifest.kind} bundle; give the scenario's generic one")
    return bundle


def _train(args: argparse.Namespace) -> int:
    from simulator_bridge.fleet_training import FleetTrainConfig, fine_tune
    from simulator_bridge.scenario import Scenario

    scenario = Scenario.load(args.scenario)
    scenario.reference_time(args.period)
    if (args.out / "generic.bundle").resolve() == args.bundle.resolve():
        raise EdgerouteError(f"--out {args.out}: it holds the parent bundle, which the run would overwrite; give another folder")
    config = FleetTrainConfig(
        period=args.period, scales=args.scales, shares=args.shares, episodes=args.episodes, seed=args.seed,
        updates_per_episode=args.updates_per_episode,
    )  # fmt: skip
    path = fine_tune(scenario, _generic_bundle(args.bundle, scenario), config, args.out)
    print(f"wrote {path} and {args.out}/generic.fleet-train.json")
    return 0


def _compare(args: argparse.Namespace) -> int:
    import json

    from models.atomic_write import write_atomic
    import sys

    from simulator_bridge.fleet_training import FLEET_POLICIES, compare, compare_table, summarise_compare
    from simulator_bridge.scenario import Scenario

    if not (args.load_charge_s >= 0 and args.load_charge_s < float("inf")):
        raise EdgerouteError(f"--load-charge-s {args.load_charge_s}: give a finite number of seconds >= 0")
    if any(not 0 < s <= 10 for s in args.scales) or any(not 0 < p <= 1 for p in args.shares):
        raise EdgerouteError("--scales must be in (0, 10] and --shares in (0, 1]")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    scenario = Scenario.load(args.scenario)
    scenario.reference_time(args.period)
    names = tuple(p.strip() for p in args.policies.split(",") if p.strip())
    if not names or set(names) - set(FLEET_POLICIES):
        raise EdgerouteError(f"--policies {args.policies!r}: choose from {', '.join(FLEET_POLICIES)}")
    bundle = _generic_bundle(args.bundle, scenario)
    rows = compare(scenario, bundle, period=args.period, scales=args.scales, shares=args.shares, seeds=args.seeds, policy_names=names,
        load_charge_s=args.load_charge_s, future_usage=args.future_usage,
    )
    cells = summarise_compare(rows)
    write_atomic(args.out, json.dumps({"command": " ".join(sys.argv), "bundle": str(args.bundle), "cells": cells, "episodes": rows}, indent=1) + "\n")
    print(compare_table(cells))
    print(f"wrote {args.out}")
    return 0


def _heavy(args: argparse.Namespace) -> int:
    from simulator_bridge.fleet_training import record_heavy_scale, search_heavy_scale
    from simulator_bridge.scenario import Scenario

    scenario = Scenario.load(args.scenario)
    scenario.reference_time(args.period)
    if not 0 < args.share <= 1:
        raise EdgerouteError(f"--share {args.share}: a routed share p must be in (0, 1]")
    record = search_heavy_scale(scenario, args.period, share=args.share, seeds=args.seeds)
    record_heavy_scale(scenario, args.period, record)
    print(f"heavy demand for {args.period}: scale {record['heavy_scale']:g}; recorded in {scenario.root / 'scenario.json'}")
    return 0
