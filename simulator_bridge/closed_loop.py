"""Closed-loop fleet evaluation: routed vehicles that are a share p of all trips, driving in SUMO
against a running ``edgeroute serve``, side by side with SUMO's own rerouting and simple peers.

One episode is (demand level, seed, share p, policy). A trip departing in the window
``[reference, reference + window_s)`` is routed when a hash of the seed and its id falls below p,
so every policy of a seed routes the same trips. ``model``, ``greedy``, ``fastest``, ``shortest``:
a ``Fleet`` vehicle asks the service for the route (``EDGEROUTE_ROUTE_CHOICE``); ``model`` and
``greedy`` drive every pushed re-plan, the others plan once. ``sumo-rerouting``: the trip stays in
SUMO's demand with its rerouting device (``rerouting_period_s``); ``background_rerouting_share``
gives the device to background trips too. Design and measures: docs/closed-loop.md.
Design notes: docs/architecture.md#simulator-bridge-closed-loop
"""

from __future__ import annotations

import hashlib
import json
import math
import tempfile
import time
import uuid
import xml.etree.ElementTree as ET
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import libsumo
import numpy as np

from models.atomic_write import open_atomic, write_atomic
from simulator_bridge.errors import ClosedLoopError, FleetError
from simulator_bridge.fleet import Fleet, ServiceProcess, edge_node_env
from simulator_bridge.redis_client import connect
from simulator_bridge.scenario import Scenario
from simulator_bridge.simulation import Simulation
from simulator_bridge.state_bus import RedisStateBus

SERVICE_POLICIES = ("model", "greedy", "fastest", "shortest")
"""Policies served by ``edgeroute serve`` (the value of its ``EDGEROUTE_ROUTE_CHOICE``)."""
REPLANNING_POLICIES = frozenset({"model", "greedy"})
"""Service policies whose vehicles drive the re-plans the service pushes."""
SUMO_REROUTING = "sumo-rerouting"
POLICIES = (*SERVICE_POLICIES, SUMO_REROUTING)

VEHICLE_KEY = "closed-loop-vehicle-key-0123456789"
OPERATOR_KEY = "closed-loop-operator-key-0123456789"

#: Service settings of an evaluation: the ETA re-plan cooldown is wall time, and the simulation runs
#: many times faster than real time, so the default 15 s would allow about one ETA re-plan a trip.
DEFAULT_SERVICE_ENV = {"EDGEROUTE_REPLAN_COOLDOWN_S": "1", "EDGEROUTE_TORCH_THREADS": "1"}


@dataclass(frozen=True)
class ClosedLoopConfig:
    """What one evaluation runs: every policy at every share, level and seed."""

    period: str = "evening"
    """Scenario period whose demand is driven."""
    levels: Mapping[str, float] = field(default_factory=lambda: {"calibrated": 1.0, "heavy": 1.3})
    """Demand levels: name -> scale of the period's demand (trips copied, see ``scale_trips``)."""
    shares: tuple[float, ...] = (0.1, 0.3, 0.6, 1.0)
    """Routed share p of the window's trips, each in (0, 1]."""
    policies: tuple[str, ...] = POLICIES
    seeds: tuple[int, ...] = (5000,)
    window_s: float = 1200.0
    """Trips departing in [reference, reference + window_s) are evaluated; later ones are dropped."""
    drain_s: float = 600.0
    """Simulated time after the window; a trip not arrived by then counts with the time it had."""
    telemetry_period_s: float = 5.0
    """A fleet vehicle reports on entering an edge and at most this often on one edge."""
    rerouting_period_s: float = 30.0
    """Period of SUMO's rerouting device."""
    background_rerouting_share: float = 0.0
    """Share of background trips that carry SUMO's rerouting device under every policy."""
    service_env: Mapping[str, str] = field(default_factory=dict)
    """Extra settings of the served node (over ``DEFAULT_SERVICE_ENV``)."""

    def __post_init__(self) -> None:
        unknown = [p for p in self.policies if p not in POLICIES]
        if unknown or not self.policies:
            raise ClosedLoopError(f"unknown policy {', '.join(unknown) or '(none given)'}: choose from {', '.join(POLICIES)}")
        bad = [p for p in self.shares if not 0.0 < p <= 1.0]
        if bad or not self.shares:
            raise ClosedLoopError(f"a routed share p must be in (0, 1], got {bad or 'none'}")
        bad_levels = {k: v for k, v in self.levels.items() if not (isinstance(v, (int, float)) and 0 < v <= 10)}
        if bad_levels or not self.levels:
            raise ClosedLoopError(f"a demand level needs a scale in (0, 10], got {bad_levels or 'no level'}")
        if not self.seeds:
            raise ClosedLoopError("give at least one seed")
        if not (self.window_s > 0 and self.drain_s >= 0 and self.telemetry_period_s >= 0 and self.rerouting_period_s > 0):
            raise ClosedLoopError("window_s and rerouting_period_s must be > 0, drain_s and telemetry_period_s >= 0")
        if not 0.0 <= self.background_rerouting_share <= 1.0:
            raise ClosedLoopError(f"background_rerouting_share must be in [0, 1], got {self.background_rerouting_share}")


# ---- demand -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PlannedTrip:
    """One vehicle of the demand: when it departs, its type and the route SUMO's file gives it."""

    vehicle_id: str
    depart_s: float
    type_id: str
    edges: tuple[str, ...]


def unit_hash(*parts: object) -> float:
    """A number in [0, 1) fixed by ``parts``: the same trip gets the same draw under every policy."""
    digest = hashlib.blake2b("\x1f".join(str(p) for p in parts).encode(), digest_size=8).digest()
    return int.from_bytes(digest, "big") / 2.0**64


def read_trips(route_file: Path) -> list[PlannedTrip]:
    """The vehicles of a SUMO route file (``<vehicle>`` with an inline ``<route edges>``)."""
    trips: list[PlannedTrip] = []
    for element in ET.parse(route_file).getroot().iter("vehicle"):
        route = element.find("route")
        if route is None or not route.get("edges"):
            raise ClosedLoopError(f"{route_file}: vehicle {element.get('id')!r} has no inline route; rebuild the scenario")
        trips.append(PlannedTrip(str(element.get("id")), float(element.get("depart", "0")), str(element.get("type", "")), tuple(route.get("edges", "").split())))
    return trips


def scale_trips(trips: Sequence[PlannedTrip], scale: float, seed: int) -> list[PlannedTrip]:
    """``scale`` times the demand: each trip ``floor(scale)`` times, and once more with the
    fractional part as probability (a seeded draw per trip), as SUMO's ``--scale`` does; copies
    depart with their original, under ids ``<id>.copy<n>`` (ids the API accepts as vehicle ids)."""
    whole, fraction = int(math.floor(scale)), scale - math.floor(scale)
    scaled: list[PlannedTrip] = []
    for trip in trips:
        copies = whole + (1 if unit_hash(seed, "scale", trip.vehicle_id) < fraction else 0)
        for n in range(copies):
            scaled.append(trip if n == 0 else PlannedTrip(f"{trip.vehicle_id}.copy{n}", trip.depart_s, trip.type_id, trip.edges))
    scaled.sort(key=lambda t: (t.depart_s, t.vehicle_id))
    return scaled


def write_demand(path: Path, trips: Sequence[PlannedTrip], *, rerouting: set[str]) -> None:
    """A SUMO route file of ``trips``; those in ``rerouting`` carry SUMO's rerouting device."""
    root = ET.Element("routes")
    for trip in trips:
        vehicle = ET.SubElement(root, "vehicle", id=trip.vehicle_id, type=trip.type_id, depart=f"{trip.depart_s:.2f}", departLane="best", departSpeed="max")
        ET.SubElement(vehicle, "route", edges=" ".join(trip.edges))
        if trip.vehicle_id in rerouting:
            ET.SubElement(vehicle, "param", key="has.rerouting.device", value="true")
    write_atomic(path, ET.tostring(root, encoding="unicode"))


@dataclass(frozen=True)
class EpisodeDemand:
    """One episode's trips: background (in SUMO's file) and routed, and who carries the device."""

    trips: list[PlannedTrip]
    """Every trip departing before the window's end."""
    window: tuple[float, float]
    routed: list[PlannedTrip]
    background_rerouting: set[str]


def episode_demand(scenario: Scenario, config: ClosedLoopConfig, scale: float, seed: int, share: float) -> EpisodeDemand:
    route_files = [p for p in scenario.demand_files(config.period) if not p.name.endswith(".add.xml")]
    trips = scale_trips([t for f in route_files for t in read_trips(f)], scale, seed)
    start = scenario.reference_time(config.period)
    window = (start, start + config.window_s)
    trips = [t for t in trips if t.depart_s < window[1]]
    in_window = [t for t in trips if t.depart_s >= window[0]]
    network = scenario.network
    # A trip that ends at the junction it starts from (a loop) has no route to ask for: background.
    routable = [t for t in in_window if network.edge_from[network.edge_index[t.edges[0]]] != network.edge_to[network.edge_index[t.edges[-1]]]]
    routed = [t for t in routable if unit_hash(seed, "routed", t.vehicle_id) < share]
    routed_ids = {t.vehicle_id for t in routed}
    background = {
        t.vehicle_id for t in trips if t.vehicle_id not in routed_ids and unit_hash(seed, "background-rerouting", t.vehicle_id) < config.background_rerouting_share
    }
    return EpisodeDemand(trips, window, routed, background)


# ---- one episode --------------------------------------------------------------------------------


@dataclass
class TripOutcome:
    """What happened to one trip of the window."""

    vehicle_id: str
    routed: bool
    scheduled_s: float
    departed_s: float | None = None
    arrived_s: float | None = None
    served: bool = True
    """False when the service gave a routed trip no route (it never entered the network)."""
    eta_first_s: float | None = None
    """The route's ETA when the trip departed: the service's eta_s, or SUMO's own estimate."""
    eta_last_s: float | None = None
    last_plan_s: float | None = None
    """When the last applied plan was made (simulation time); its ETA is ``eta_last_s``."""
    replans: dict[str, int] = field(default_factory=dict)
    """Applied re-plans by trigger (deviation, eta, behaviour)."""
    pushed: int = 0
    """Plans the service pushed after the first, applied or not."""

    @property
    def duration_s(self) -> float | None:
        return None if self.arrived_s is None or self.departed_s is None else self.arrived_s - self.departed_s


@dataclass
class Episode:
    level: str
    scale: float
    seed: int
    share: float
    policy: str
    end_s: float
    trips: list[TripOutcome]
    teleports: int
    wall_s: float
    failures: list[str] = field(default_factory=list)
    node: dict[str, Any] | None = None
    """What the served node said it runs when it became ready (``/readyz`` checks: its models, its
    route choice, k and load charge); None for SUMO's rerouting, which runs no node."""

    @property
    def key(self) -> tuple[str, int, float, str]:
        return (self.level, self.seed, self.share, self.policy)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "Episode":
        return cls(**{**data, "trips": [TripOutcome(**t) for t in data["trips"]]})


class TripTracker:
    """Departures and arrivals of every trip of the window, read after each step."""

    def __init__(
        self,
        outcomes: dict[str, TripOutcome],
        on_departed: Callable[[str, float], None] | None = None,
        on_arrived: Callable[[str, float], None] | None = None,
    ) -> None:
        self.outcomes = outcomes
        self.on_departed = on_departed
        self.on_arrived = on_arrived
        self.teleports = 0

    def after_step(self) -> None:
        now = float(libsumo.simulation.getTime()) - 1.0  # tripinfo stamps the step in which it happened
        for vid in libsumo.simulation.getDepartedIDList():
            outcome = self.outcomes.get(vid)
            if outcome is not None:
                outcome.departed_s = now
                if self.on_departed is not None:
                    self.on_departed(vid, now)
        for vid in libsumo.simulation.getArrivedIDList():
            outcome = self.outcomes.get(vid)
            if outcome is not None:
                outcome.arrived_s = now
                if self.on_arrived is not None:
                    self.on_arrived(vid, now)
        self.teleports += int(libsumo.simulation.getStartingTeleportNumber())


def _sumo_estimate(vehicle_id: str) -> float | None:
    """SUMO's own travel-time estimate of a departing vehicle's route (its routing engine's weights)."""
    try:
        route = libsumo.vehicle.getRoute(vehicle_id)
        found = libsumo.simulation.findRoute(route[0], route[-1], vType=libsumo.vehicle.getTypeID(vehicle_id))
    except libsumo.TraCIException:
        return None
    return float(found.travelTime) if found.edges else None


def run_episode(
    scenario: Scenario,
    config: ClosedLoopConfig,
    *,
    level: str,
    seed: int,
    share: float,
    policy: str,
    redis_url: str,
    bundles_dir: Path,
    work: Path,
) -> Episode:
    """Drive one episode and return what happened to every trip of its window."""
    scale = float(config.levels[level])
    demand = episode_demand(scenario, config, scale, seed, share)
    routed_ids = {t.vehicle_id for t in demand.routed}
    in_sumo = demand.trips if policy == SUMO_REROUTING else [t for t in demand.trips if t.vehicle_id not in routed_ids]
    rerouting = demand.background_rerouting | (routed_ids if policy == SUMO_REROUTING else set())
    route_file = work / f"{level}-{seed}-{share:g}-{policy}.rou.xml"
    write_demand(route_file, in_sumo, rerouting=rerouting)
    vtypes = [p for p in scenario.demand_files(config.period) if p.name.endswith(".add.xml")]
    extra = ["--device.rerouting.period", repr(config.rerouting_period_s)] if rerouting else []
    end_s = demand.window[1] + config.drain_s
    if end_s > scenario.end_time(config.period):
        raise ClosedLoopError(f"window_s + drain_s run past the {config.period} period's end; shorten them")
    outcomes = {
        t.vehicle_id: TripOutcome(t.vehicle_id, t.vehicle_id in routed_ids, t.depart_s) for t in demand.trips if t.depart_s >= demand.window[0]
    }
    started = time.monotonic()
    failures: list[str] = []
    simulation = Simulation(scenario, config.period, seed=seed, demand_files=[*vtypes, route_file], extra_args=extra)
    if policy == SUMO_REROUTING:

        def estimate(vid: str, _now: float) -> None:
            if vid in routed_ids:
                outcomes[vid].eta_first_s = _sumo_estimate(vid)

        tracker = TripTracker(outcomes, estimate)
        with simulation:
            while simulation.sim_time < end_s:
                simulation.step()
                tracker.after_step()
        return Episode(level, scale, seed, share, policy, end_s, list(outcomes.values()), tracker.teleports, time.monotonic() - started, failures)

    namespace = f"cl-{uuid.uuid4().hex[:10]}"
    settings = {**DEFAULT_SERVICE_ENV, "EDGEROUTE_ROUTE_CHOICE": policy, **dict(config.service_env)}
    if policy not in REPLANNING_POLICIES:
        settings["EDGEROUTE_REPLAN_ETA_MARGIN"] = "10"  # plans once: no ETA re-plans to compute and ignore
    env = edge_node_env(scenario.root, bundles_dir, redis_url, namespace, vehicle_key=VEHICLE_KEY, operator_key=OPERATOR_KEY, **settings)
    bus = RedisStateBus(connect(redis_url), namespace=namespace)
    tracker = TripTracker(outcomes)
    pending = list(demand.routed)  # by departure
    network = scenario.network
    node: dict[str, Any] | None = None
    try:
        with simulation, ServiceProcess(env) as service:
            fleet = Fleet(simulation, service.url, VEHICLE_KEY, bus=bus, telemetry_period_s=config.telemetry_period_s,
                          apply_replans=policy in REPLANNING_POLICIES, sync_state=True)  # fmt: skip
            with fleet:
                service.start(ready_timeout_s=120.0, on_wait=lambda: _warm(fleet, tracker, demand.window[0]))
                ready = service.ready or {}
                node = {k: ready[k] for k in ("models", "planner") if k in ready} or None
                while simulation.sim_time < end_s:
                    while pending and pending[0].depart_s <= simulation.sim_time:
                        trip = pending.pop(0)
                        source = network.junction_ids[network.edge_from[network.edge_index[trip.edges[0]]]]
                        destination = network.junction_ids[network.edge_to[network.edge_index[trip.edges[-1]]]]
                        try:
                            fleet.add(trip.vehicle_id, source, destination, type_id=trip.type_id)
                        except FleetError as exc:
                            outcomes[trip.vehicle_id].served = False
                            failures.append(str(exc)[:300])
                    fleet.step()
                    tracker.after_step()
                _fleet_outcomes(fleet, outcomes)
    finally:
        bus.client.close()
    return Episode(level, scale, seed, share, policy, end_s, list(outcomes.values()), tracker.teleports, time.monotonic() - started, failures, node)


def _warm(fleet: Fleet, tracker: TripTracker, until_s: float) -> None:
    """While the service starts: step (publishing state) up to the window's start, then wait."""
    if fleet.simulation.sim_time < until_s:
        fleet.step()
        tracker.after_step()


def _fleet_outcomes(fleet: Fleet, outcomes: dict[str, TripOutcome]) -> None:
    """ETAs and re-plans of the fleet's vehicles (times come from the tracker)."""
    for vid, vehicle in fleet.vehicles.items():
        outcome = outcomes[vid]
        outcome.eta_first_s = float(vehicle.initial["route"]["eta_s"])
        outcome.eta_last_s, outcome.last_plan_s = outcome.eta_first_s, outcome.departed_s
        outcome.pushed = sum(1 for p in vehicle.plans if int(p["plan_id"]) > int(vehicle.initial["trip"]["plan_id"]))
        outcome.replans = dict(Counter(a.reason for a in vehicle.applied))
        if vehicle.applied:
            last = vehicle.applied[-1]
            message = next(p for p in vehicle.plans if int(p["plan_id"]) == last.plan_id)
            outcome.eta_last_s, outcome.last_plan_s = float(message["route"]["route"]["eta_s"]), last.sim_time


# ---- measures -----------------------------------------------------------------------------------


def _stats(values: Sequence[float]) -> dict[str, float | None]:
    if not values:
        return {"mean": None, "median": None, "p90": None, "n": 0}
    array = np.asarray(values, dtype=float)
    return {"mean": float(array.mean()), "median": float(np.median(array)), "p90": float(np.percentile(array, 90)), "n": int(array.size)}


def _eta_errors(trips: Sequence[TripOutcome], which: str) -> list[float]:
    errors: list[float] = []
    for t in trips:
        if t.arrived_s is None or t.departed_s is None:
            continue
        if which == "first" and t.eta_first_s is not None and t.duration_s:
            errors.append(abs(t.duration_s - t.eta_first_s) / t.duration_s)
        elif which == "last" and t.eta_last_s is not None and t.last_plan_s is not None:
            remaining = t.arrived_s - t.last_plan_s
            if remaining > 0:
                errors.append(abs(remaining - t.eta_last_s) / remaining)
    return errors


def trip_time_at_limit(trip: TripOutcome, end_s: float) -> float:
    """Scheduled departure to arrival, or to the drain limit for a trip that did not arrive (the
    wait to enter the network included: a gridlocked trip counts with all the time it lost)."""
    return (trip.arrived_s if trip.arrived_s is not None else end_s) - trip.scheduled_s


def summarise_episodes(episodes: Sequence[Episode]) -> dict[str, Any]:
    """The measures of one (level, share, policy) over its seeds' episodes, trips pooled."""
    routed = [t for e in episodes for t in e.trips if t.routed]
    everyone = [(t, e.end_s) for e in episodes for t in e.trips]
    arrived = [t for t in routed if t.arrived_s is not None and t.departed_s is not None]
    replans: Counter[str] = Counter()
    for t in routed:
        replans.update(t.replans)
    return {
        "episodes": len(episodes),
        "routed": {
            "trips": len(routed),
            "arrived_share": len(arrived) / len(routed) if routed else None,
            "served_share": sum(t.served for t in routed) / len(routed) if routed else None,
            "realized_s": _stats([t.duration_s for t in arrived if t.duration_s is not None]),
            "trip_time_at_limit_s": _stats([trip_time_at_limit(t, e.end_s) for e in episodes for t in e.trips if t.routed]),
            "depart_delay_s": _stats([t.departed_s - t.scheduled_s for t in routed if t.departed_s is not None]),
            "replans_per_vehicle": {k: v / len(routed) for k, v in sorted(replans.items())} if routed else {},
            "pushed_per_vehicle": sum(t.pushed for t in routed) / len(routed) if routed else None,
            "eta_error_first": _stats(_eta_errors(arrived, "first")),
            "eta_error_last": _stats(_eta_errors(arrived, "last")),
        },
        "city": {
            "trips": len(everyone),
            "arrived_share": sum(t.arrived_s is not None for t, _ in everyone) / len(everyone) if everyone else None,
            "trip_time_at_limit_s": _stats([trip_time_at_limit(t, end) for t, end in everyone]),
        },
        "teleports_per_episode": float(np.mean([e.teleports for e in episodes])) if episodes else None,
        "failures": sum(len(e.failures) for e in episodes),
        "wall_s": float(sum(e.wall_s for e in episodes)),
    }


def paired(mine: Sequence[Episode], theirs: Sequence[Episode], *, routed_only: bool = True) -> dict[str, Any]:
    """Mine minus theirs, trip by trip over the same trips (same seeds), with a 95% interval.

    ``realized_s``: over routed trips that arrived under both. ``trip_time_at_limit_s``: over every
    routed trip (or every trip of the window with ``routed_only=False``), non-arrived at the limit.
    The interval is a t-interval over the seeds' mean differences when there are at least 3 seeds,
    else a normal interval over trips (which ignores that trips of one episode move together).
    """
    by_seed_theirs = {e.seed: e for e in theirs}
    out: dict[str, Any] = {}
    for measure in ("realized_s", "trip_time_at_limit_s"):
        per_seed: list[float] = []
        pooled: list[float] = []
        for episode in mine:
            other = by_seed_theirs.get(episode.seed)
            if other is None:
                continue
            their_trips = {t.vehicle_id: t for t in other.trips}
            diffs: list[float] = []
            for trip in episode.trips:
                peer = their_trips.get(trip.vehicle_id)
                if peer is None or (routed_only and not trip.routed):
                    continue
                if measure == "realized_s":
                    if trip.duration_s is None or peer.duration_s is None:
                        continue
                    diffs.append(trip.duration_s - peer.duration_s)
                else:
                    diffs.append(trip_time_at_limit(trip, episode.end_s) - trip_time_at_limit(peer, other.end_s))
            if diffs:
                per_seed.append(float(np.mean(diffs)))
                pooled += diffs
        out[measure] = _interval(per_seed, pooled)
    return out


def _interval(per_seed: list[float], pooled: list[float]) -> dict[str, Any]:
    from scipy import stats

    if not pooled:
        return {"mean_difference_s": None, "ci95_s": None, "trips": 0, "seeds": 0, "interval_over": None}
    if len(per_seed) >= 3:
        mean = float(np.mean(per_seed))
        half = float(stats.t.ppf(0.975, len(per_seed) - 1) * np.std(per_seed, ddof=1) / math.sqrt(len(per_seed)))
        over = "seeds"
    else:
        mean = float(np.mean(pooled))
        half = float(1.96 * np.std(pooled, ddof=1) / math.sqrt(len(pooled))) if len(pooled) > 1 else math.inf
        over = "trips"
    return {"mean_difference_s": mean, "ci95_s": [mean - half, mean + half], "trips": len(pooled), "seeds": len(per_seed), "interval_over": over}


# ---- the evaluation -----------------------------------------------------------------------------


def evaluate_closed_loop(
    scenario: Scenario,
    config: ClosedLoopConfig,
    out: Path,
    *,
    redis_url: str,
    bundles_dir: Path,
    log: Callable[[str], None] = print,
    resume: bool = False,
) -> dict[str, Any]:
    """Every policy at every share, level and seed; writes report.json, report.md, trips.csv and the
    figure under ``out`` and returns the report. Each episode is journalled to ``episodes.jsonl`` as
    it ends; ``resume`` reuses the journalled ones instead of running them again."""
    scenario.reference_time(config.period)  # a misspelled period fails before anything runs
    out.mkdir(parents=True, exist_ok=True)
    journal = out / "episodes.jsonl"
    done = {e.key: e for e in _read_journal(journal)} if resume else {}
    if not resume:
        journal.unlink(missing_ok=True)
    episodes: list[Episode] = []
    with tempfile.TemporaryDirectory(prefix="edgeroute-closed-loop-") as work:
        for level in config.levels:
            for share in config.shares:
                for seed in config.seeds:
                    for policy in config.policies:
                        episode = done.get((level, seed, share, policy))
                        if episode is None:
                            episode = run_episode(
                                scenario, config, level=level, seed=seed, share=share, policy=policy,
                                redis_url=redis_url, bundles_dir=bundles_dir, work=Path(work),
                            )  # fmt: skip
                            # One line per episode as it ends: an interrupted evaluation keeps what it ran (--resume).
                            with journal.open("a") as fh:
                                fh.write(json.dumps(asdict(episode), separators=(",", ":")) + "\n")
                        episodes.append(episode)
                        log(_episode_line(episode))
    report = build_report(scenario, config, episodes)
    write_report(report, episodes, out)
    return report


def _episode_line(episode: Episode) -> str:
    summary = summarise_episodes([episode])
    routed, city = summary["routed"], summary["city"]
    unserved = f", {len(episode.failures)} routed trips NOT SERVED" if episode.failures else ""
    return (
        f"{episode.level} p={episode.share:g} seed={episode.seed} {episode.policy}: routed {routed['trips']}, "
        f"arrived {routed['arrived_share'] or 0:.1%}, realized mean {routed['realized_s']['mean'] or float('nan'):.1f} s, "
        f"city {city['trip_time_at_limit_s']['mean'] or float('nan'):.1f} s ({episode.wall_s:.0f} s wall){unserved}"
    )


def _read_journal(path: Path) -> list[Episode]:
    if not path.is_file():
        return []
    episodes: list[Episode] = []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        try:
            episodes.append(Episode.from_dict(json.loads(line)))
        except (ValueError, TypeError, KeyError) as exc:  # a line cut short by an interruption
            raise ClosedLoopError(f"{path}:{number} is not an episode ({exc}); delete the line or run without --resume") from None
    return episodes


def build_report(scenario: Scenario, config: ClosedLoopConfig, episodes: Sequence[Episode]) -> dict[str, Any]:
    cells: list[dict[str, Any]] = []
    for level in config.levels:
        for share in config.shares:
            group = {p: [e for e in episodes if e.level == level and e.share == share and e.policy == p] for p in config.policies}
            for policy, mine in group.items():
                cell: dict[str, Any] = {"level": level, "scale": float(config.levels[level]), "share": share, "policy": policy, **summarise_episodes(mine)}
                versus: dict[str, Any] = {}
                for peer in ("fastest", SUMO_REROUTING, "greedy"):
                    if peer != policy and group.get(peer):
                        versus[peer] = {"routed": paired(mine, group[peer]), "city": paired(mine, group[peer], routed_only=False)}
                cell["versus"] = versus
                # What the node ran (models, route choice, load charge), as each episode's node said.
                nodes = [e.node for e in mine if e.node is not None]
                cell["node"] = nodes[0] if nodes else None
                cells.append(cell)
    return {
        "scenario": str(scenario.root),
        "network_fingerprint": scenario.network.fingerprint,
        "config": {**asdict(config), "levels": dict(config.levels), "service_env": {**DEFAULT_SERVICE_ENV, **dict(config.service_env)}},
        "cells": cells,
    }


def write_report(report: dict[str, Any], episodes: Sequence[Episode], out: Path) -> None:
    from simulator_bridge.evaluation.report import json_safe

    write_atomic(out / "report.json", json.dumps(json_safe(report), indent=2) + "\n")
    write_atomic(out / "report.md", render_markdown(report))
    rows = ["level,scale,seed,share,policy,vehicle_id,routed,served,scheduled_s,departed_s,arrived_s,eta_first_s,eta_last_s,last_plan_s,replans,pushed"]
    for e in episodes:
        for t in e.trips:
            cells = [e.level, e.scale, e.seed, e.share, e.policy, t.vehicle_id, int(t.routed), int(t.served), t.scheduled_s, t.departed_s, t.arrived_s,
                     t.eta_first_s, t.eta_last_s, t.last_plan_s, sum(t.replans.values()), t.pushed]  # fmt: skip
            rows.append(",".join("" if c is None else (f"{c:.3f}" if isinstance(c, float) else str(c)) for c in cells))
    write_atomic(out / "trips.csv", "\n".join(rows) + "\n")
    plot_realized_against_share(report, out / "realized_vs_share.png")


def _fmt(value: float | None, spec: str = ".1f") -> str:
    return "–" if value is None or (isinstance(value, float) and not math.isfinite(value)) else format(value, spec)


def _fmt_ci(stats: dict[str, Any] | None) -> str:
    if not stats or stats.get("mean_difference_s") is None:
        return "–"
    low, high = stats["ci95_s"]
    return f"{stats['mean_difference_s']:+.1f} [{low:+.1f}, {high:+.1f}]"


def render_markdown(report: dict[str, Any]) -> str:
    config = report["config"]
    lines = [
        "# Closed-loop fleet evaluation",
        "",
        f"Scenario `{report['scenario']}`, period {config['period']}, seeds {', '.join(str(s) for s in config['seeds'])}; "
        f"window {config['window_s']:g} s from the period's reference time, drain {config['drain_s']:g} s; "
        f"background with SUMO's rerouting device: {config['background_rerouting_share']:.0%}. "
        "Times in seconds. *Realized*: insertion to arrival, routed trips that arrived. *At limit*: scheduled departure to arrival, "
        "a trip not arrived by the drain limit counted up to it. Differences are paired trip by trip over the same trips "
        "(realized: arrived under both), with 95% intervals.",
        "",
    ]
    unserved = sum(cell["failures"] for cell in report["cells"])
    if unserved:
        lines += [f"**{unserved} routed trips were not served** (the node refused their route): they count as not arrived.", ""]
    for level, scale in config["levels"].items():
        lines += [f"## {level} demand (scale {scale:g})", ""]
        lines += [
            "| p | policy | routed | arrived | realized mean | median | p90 | at limit | depart delay | city at limit | city arrived | re-plans/veh | ETA err first med / p90 | last med / p90 | vs fastest (realized) | vs SUMO rerouting (realized) | vs SUMO (city at limit) |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for cell in report["cells"]:
            if cell["level"] != level:
                continue
            r, c = cell["routed"], cell["city"]
            replans = ", ".join(f"{k} {v:.2f}" for k, v in r["replans_per_vehicle"].items()) or "0"
            versus = cell["versus"]
            lines.append(
                f"| {cell['share']:g} | {cell['policy']} | {r['trips']} | {_fmt(r['arrived_share'], '.1%')} | {_fmt(r['realized_s']['mean'])} | "
                f"{_fmt(r['realized_s']['median'])} | {_fmt(r['realized_s']['p90'])} | {_fmt(r['trip_time_at_limit_s']['mean'])} | "
                f"{_fmt(r['depart_delay_s']['mean'])} | {_fmt(c['trip_time_at_limit_s']['mean'])} | {_fmt(c['arrived_share'], '.1%')} | {replans} | "
                f"{_fmt(r['eta_error_first']['median'], '.0%')} / {_fmt(r['eta_error_first']['p90'], '.0%')} | "
                f"{_fmt(r['eta_error_last']['median'], '.0%')} / {_fmt(r['eta_error_last']['p90'], '.0%')} | "
                f"{_fmt_ci(versus.get('fastest', {}).get('routed', {}).get('realized_s'))} | "
                f"{_fmt_ci(versus.get(SUMO_REROUTING, {}).get('routed', {}).get('realized_s'))} | "
                f"{_fmt_ci(versus.get(SUMO_REROUTING, {}).get('city', {}).get('trip_time_at_limit_s'))} |"
            )
        lines.append("")
    return "\n".join(lines)


def plot_realized_against_share(report: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    levels = list(report["config"]["levels"])
    fig, axes = plt.subplots(1, len(levels), figsize=(5 * len(levels), 3.6), squeeze=False)
    for ax, level in zip(axes[0], levels):
        for policy in report["config"]["policies"]:
            cells = sorted((c for c in report["cells"] if c["level"] == level and c["policy"] == policy), key=lambda c: c["share"])
            xs = [c["share"] for c in cells if c["routed"]["realized_s"]["mean"] is not None]
            ys = [c["routed"]["realized_s"]["mean"] for c in cells if c["routed"]["realized_s"]["mean"] is not None]
            ax.plot(xs, ys, marker="o", label=policy)
        ax.set_title(f"{level} demand")
        ax.set_xlabel("routed share p")
        ax.set_ylabel("routed vehicles' mean realized time (s)")
        ax.grid(alpha=0.3)
    axes[0][-1].legend(fontsize=8)
    fig.tight_layout()
    with open_atomic(path) as fh:
        fig.savefig(fh, format="png", dpi=110)
    plt.close(fig)
