"""``edgeroute bridge``: run SUMO for one demand period and publish live state to the bus."""

from __future__ import annotations

import argparse
import math
import sys


def _positive_seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not (value > 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"{text!r} must be a positive number of seconds")
    return value


def _whole_seconds(text: str) -> float:
    # The bridge steps SUMO in 1 s steps, so a snapshot can only fall on a whole second.
    value = _positive_seconds(text)
    if value != round(value):
        raise argparse.ArgumentTypeError(f"{text!r} must be a whole number of seconds (the simulation step is 1 s)")
    return value


def _realtime_factor(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (value >= 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"{text!r} must be 0 (as fast as possible) or a positive number")
    return value


def _namespace(text: str) -> str:
    from service.errors import SettingsError
    from service.settings import NAMESPACE_RULE, check_state_namespace

    # The service's own rule, so that the bridge cannot publish under a name it would refuse to follow.
    try:
        return check_state_namespace(text)
    except SettingsError:
        raise argparse.ArgumentTypeError(f"{text!r} must be {NAMESPACE_RULE}") from None


def bridge_namespace(args: argparse.Namespace) -> str:
    """--namespace, else the namespace the service follows (EDGEROUTE_STATE_NAMESPACE, else 'default')."""
    from service.settings import state_namespace_setting

    return args.namespace if args.namespace is not None else state_namespace_setting()


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "bridge",
        help="run SUMO with a period's demand and publish live-state snapshots",
        description=(
            "Runs the scenario's demand for PERIOD through libsumo from the period's begin to its end "
            "time and publishes a snapshot of every edge each --publish-every simulated seconds, to "
            "Redis with --redis, else to an in-memory bus (embedded mode)."
        ),
    )
    parser.add_argument("--scenario", required=True, metavar="DIR", help="scenario folder (edgeroute scenario build)")
    parser.add_argument("--period", required=True, metavar="P", help="demand period: morning, afternoon or evening")
    parser.add_argument("--redis", metavar="URL", help="publish to this Redis (redis://host:port/db) instead of in memory")
    parser.add_argument(
        "--namespace",
        type=_namespace,
        metavar="NS",
        help="Redis key namespace to publish under (default: EDGEROUTE_STATE_NAMESPACE, the one the service follows, else 'default')",
    )
    parser.add_argument(
        "--publish-every", type=_whole_seconds, default=1.0, metavar="SECONDS", help="simulated seconds between snapshots (default 1)"
    )
    parser.add_argument("--duration", type=_positive_seconds, metavar="SECONDS", help="stop after this many simulated seconds")
    parser.add_argument("--loop", action="store_true", help="restart the period whenever it ends")
    parser.add_argument(
        "--realtime-factor",
        type=_realtime_factor,
        default=1.0,
        metavar="X",
        help="simulated seconds per wall-clock second (default 1 = real time; 0 = as fast as SUMO runs)",
    )
    parser.add_argument("--seed", type=int, default=0, help="SUMO random seed (default 0)")
    parser.add_argument(
        "--status-every", type=_positive_seconds, default=10.0, metavar="SECONDS", help="wall seconds between status lines (default 10)"
    )
    parser.set_defaults(handler=run_bridge)


def run_bridge(args: argparse.Namespace) -> int:
    # Deferred imports keep `edgeroute --help` fast and free of libsumo.
    from simulator_bridge.publisher import StatePublisher
    from simulator_bridge.redis_client import connect
    from simulator_bridge.scenario import Scenario
    from simulator_bridge.simulation import Simulation
    from simulator_bridge.state_bus import MemoryStateBus, RedisStateBus, StateBus

    namespace = bridge_namespace(args)  # first: a bad setting is reported before SUMO starts
    scenario = Scenario.load(args.scenario)
    simulation = Simulation(scenario, args.period, seed=args.seed)
    bus: StateBus = RedisStateBus(connect(args.redis), namespace=namespace) if args.redis else MemoryStateBus()
    publisher = StatePublisher(
        simulation,
        bus,
        publish_every=args.publish_every,
        report=lambda line: print(line, flush=True),
        report_every=args.status_every,
        realtime_factor=args.realtime_factor,
    )
    where = f"{args.redis} (namespace {namespace})" if args.redis else "the in-memory bus"
    pace = "as fast as possible" if args.realtime_factor == 0 else f"at {args.realtime_factor:g}x real time"
    print(
        f"bridge: {scenario.root} period {args.period}, {scenario.network.num_edges} edges, "
        f"publishing every {args.publish_every:g} s to {where}, {pace}",
        file=sys.stderr,
        flush=True,
    )
    with simulation:
        publisher.run(duration=args.duration, loop=args.loop)
    return 0
