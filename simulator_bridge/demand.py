"""Background traffic for a scenario: LuST's day curve scaled to the network, as formulas.

The LuST day curve's running vehicles are scaled to the network by lane length
(``scale_to_network``) and by ``DemandConfig.urban_density_factor``; Little's law turns them into
an insertion rate (running vehicles / mean trip duration, ``insertion_rate``), the duration being
calibrated by simulation (``next_trip_duration``); departures are Poisson at that rate
(``departure_times``), on edges chosen by lane length, plus a share of fringe-to-fringe through
trips; duarouter routes them on free-flow times. What runs SUMO is in
``simulator_bridge.calibration``; this module only computes.
Design notes: docs/architecture.md#simulator-bridge-demand
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path
from typing import Callable

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from models.errors import ScenarioError
from models.network import RoadNetwork
from models.preferences import TRAFFIC_HIGH_OCCUPANCY

DATA_DIR = Path(__file__).resolve().parent / "data"
LUST_DEMAND_FILE = DATA_DIR / "demand_profile.json"


# How URBAN_DENSITY_FACTOR was chosen. The LuST README gives no per-district density, so the
# factor is a chosen number, picked on the default city and the LuST crop by its outcome:
# * An urban lane reaches capacity at ~36 vehicles per lane-km (models/preferences.py: 1,800 veh/h
#   at 50 km/h). At a city-centre peak the signal approaches on the arterials run at or past it
#   while side streets still flow; a network-wide average of ~9 per lane-km (a quarter of
#   capacity density, 3x LuST's whole-map 2.9) gives that: at 8:00 and 18:00 the approaches to the
#   central crossing queue (40-50 halting vehicles, occupancy >= 0.3 on ~1% of edge samples) and
#   the vehicle-weighted speed ratio falls below 0.5.
# * Over a full peak hour that load still grows (the default city's running vehicles about
#   double from 8:00 to 9:00; the afternoon holds steady): scenario.json's ``full_period`` records
#   it. Factor 2.5 holds the peaks near steady but barely congests them. The training episodes
#   use the first ~15 minutes after the reference time, where the load is at its target.
# * The whole LuST map is not a city centre: build_osm_scenario uses factor 1 when no bounding box
#   is given, so the full map reproduces LuST's own day curve (4,500 / 3,000 / 4,800 running).
URBAN_DENSITY_FACTOR = 3.0


@dataclass(frozen=True)
class DemandConfig:
    """How background traffic for one period is generated and measured."""

    warmup_s: float = 900.0
    """Seconds simulated before the period's reference time, so the network is loaded by then."""
    duration_s: float = 3600.0
    """Seconds of demand after the reference time; the period ends at reference + duration."""
    fringe_share: float = 0.5
    """Share of trips that enter at a fringe edge and leave at another (through traffic)."""
    trip_delay_factor: float = 2.5
    """First guess of the mean trip duration over its free-flow time, for signals, turns and queues
    (Little's law). Calibration corrects it; 2.5 is what the default city's morning peak measures at
    the urban density (1.9 at LuST's map-wide density), so the first run is close."""
    calibration_trips: int = 500
    """Origin-destination pairs sampled to estimate the mean trip duration."""
    calibration_tolerance: float = 0.08
    """Accept a period's trips when the measured running vehicles are within this fraction of the target."""
    calibration_rounds: int = 4
    """Most simulation runs per period to reach the target; the closest run is kept."""
    measure_window_s: float = 600.0
    """Seconds after the reference time over which occupancy is sampled at build time."""
    sample_every_s: float = 10.0
    """Seconds between occupancy samples in the measurement window."""
    time_to_teleport_s: float = 300.0
    """SUMO's --time-to-teleport: a vehicle stuck this long jumps ahead instead of blocking forever."""
    urban_density_factor: float = URBAN_DENSITY_FACTOR
    """Vehicles per lane-metre here over LuST's whole-map average at the same time of day.

    LuST's day curve counts the vehicles on all 1,532 lane-km of the map, most of them rural
    roads and motorways: at 8:00 that is 4,500 / 1,532 km = 2.9 vehicles per lane-km. Our
    scenarios are city-centre networks (the default city, the paper's 44-junction crop of
    Luxembourg's centre), where the peak load concentrates; at 2.9 per lane-km their peaks barely
    queue (p90 edge occupancy 0.03). The factor multiplies the whole curve, so the afternoon/peak
    ratios stay LuST's (3,000 vs 4,500 and 4,800). See ``URBAN_DENSITY_FACTOR`` for how the value
    was chosen; 1.0 gives LuST's map-wide density.
    """


@dataclass(frozen=True)
class LustProfile:
    """LuST facts from simulator_bridge/data/demand_profile.json: type mix, day curve, map size."""

    vtype_distribution_id: str
    vehicle_types: tuple[dict[str, object], ...]
    curve_seconds: np.ndarray  # seconds of day
    curve_running: np.ndarray  # running vehicles on the whole LuST map
    full_map_lane_length_m: float


@lru_cache(maxsize=1)
def load_lust_profile(path: Path = LUST_DEMAND_FILE) -> LustProfile:
    raw = json.loads(Path(path).read_text())
    dist = raw["vehicle_type_distribution"]
    curve = raw["day_curve"]
    hours = np.asarray(curve["hours"], dtype=np.float64)
    running = np.asarray(curve["running"], dtype=np.float64)
    if hours.shape != running.shape or np.any(np.diff(hours) <= 0):
        raise ValueError(f"{path}: day_curve hours must increase and match running in length")
    return LustProfile(
        vtype_distribution_id=str(dist["id"]),
        vehicle_types=tuple(dict(t) for t in dist["types"]),
        curve_seconds=hours * 3600.0,
        curve_running=running,
        full_map_lane_length_m=float(raw["full_map_lane_length_m"]),
    )


# ---- formulas ------------------------------------------------------------------------------


def running_vehicles_at(seconds_of_day: float | np.ndarray, curve_seconds: np.ndarray, curve_running: np.ndarray) -> np.ndarray:
    """Running vehicles on the full map at a time of day, linear between the curve's points."""
    return np.interp(np.asarray(seconds_of_day, dtype=np.float64) % 86400.0, curve_seconds, curve_running)


def target_running(
    seconds_of_day: float | np.ndarray, lane_length_m: float, profile: "LustProfile", urban_density_factor: float
) -> np.ndarray:
    """Running vehicles wanted on a network of this lane length at these times of day.

    LuST's density per lane-metre, times ``urban_density_factor`` (see ``DemandConfig``).
    """
    if urban_density_factor <= 0:
        raise ValueError("urban_density_factor must be positive")
    level = running_vehicles_at(seconds_of_day, profile.curve_seconds, profile.curve_running)
    return urban_density_factor * scale_to_network(level, lane_length_m, profile.full_map_lane_length_m)


def corrected_trip_duration(mean_trip_s: float, target_running: float, measured_running: float) -> float:
    """Mean trip duration to use next so that a run which gave ``measured`` vehicles gives ``target``.

    Running vehicles = rate x duration; the rate is target / estimate, so the true duration is
    estimate x measured / target, and inserting at target / true duration hits the target.
    """
    if target_running <= 0 or measured_running <= 0:
        raise ValueError("running vehicle counts must be positive")
    return mean_trip_s * measured_running / target_running


def next_trip_duration(history: list[tuple[float, float]], target_running: float) -> float:
    """Next mean trip duration to try, from past (duration used, running vehicles measured) runs.

    Running vehicles fall as the assumed duration rises (the rate is target / duration), but not
    proportionally once queues form, so after two runs we interpolate log(running) against
    log(duration) (a secant step); with one run, or a secant that noise made non-decreasing, we
    use the proportional correction. Steps are limited to a factor of 4.
    """
    last_d, last_m = history[-1]
    step = corrected_trip_duration(last_d, target_running, last_m)
    if len(history) >= 2:
        prev_d, prev_m = history[-2]
        if prev_d != last_d and prev_m > 0 and last_m > 0:
            slope = (np.log(last_m) - np.log(prev_m)) / (np.log(last_d) - np.log(prev_d))
            if slope < 0:
                step = float(np.exp(np.log(last_d) + (np.log(target_running) - np.log(last_m)) / slope))
    return float(np.clip(step, last_d / 4.0, last_d * 4.0))


def scale_to_network(running_full_map: float | np.ndarray, lane_length_m: float, full_map_lane_length_m: float) -> np.ndarray:
    """Running vehicles on a network with the same vehicle density per lane-metre as the full map."""
    if full_map_lane_length_m <= 0:
        raise ValueError("full_map_lane_length_m must be positive")
    return np.asarray(running_full_map, dtype=np.float64) * (lane_length_m / full_map_lane_length_m)


def insertion_rate(running_vehicles: float | np.ndarray, mean_trip_s: float) -> np.ndarray:
    """Vehicles to insert per second so that, in steady state, this many are running (Little's law)."""
    if mean_trip_s <= 0:
        raise ValueError("mean_trip_s must be positive")
    return np.asarray(running_vehicles, dtype=np.float64) / mean_trip_s


def departure_times(
    begin_s: float, end_s: float, rate_per_s: Callable[[np.ndarray], np.ndarray], rng: np.random.Generator, resolution_s: float = 1.0
) -> np.ndarray:
    """Sorted departure times of a Poisson process with time-varying rate on [begin, end).

    The count is Poisson with mean equal to the integrated rate; the times are drawn by inverting
    the cumulative rate, so a rate twice as high gives twice as many departures per second.
    """
    grid = np.arange(begin_s, end_s + resolution_s, resolution_s, dtype=np.float64)
    grid[-1] = min(grid[-1], end_s)
    rate = np.clip(rate_per_s(grid), 0.0, None)
    cumulative = np.concatenate([[0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1]) * np.diff(grid))])
    count = int(rng.poisson(cumulative[-1]))
    draws = np.sort(rng.uniform(0.0, cumulative[-1], size=count))
    times = np.interp(draws, cumulative, grid)
    return np.minimum(times, np.nextafter(end_s, begin_s))


def occupancy_stats(samples: np.ndarray, high_occupancy: float = TRAFFIC_HIGH_OCCUPANCY) -> dict[str, float]:
    """Occupancy statistics of a (sample, edge) array.

    ``mean``, ``p90``, ``p99`` and ``max`` pool all values; ``high_share`` is the share of values at
    or above ``high_occupancy`` (the share of edges in high traffic at an average moment) and
    ``edges_ever_high`` the share of edges that reach it in at least one sample.
    """
    values = np.asarray(samples, dtype=np.float64)
    if values.size == 0:
        raise ValueError("no occupancy samples")
    values = values.reshape(-1, values.shape[-1]) if values.ndim > 1 else values.reshape(1, -1)
    high = values >= high_occupancy
    p90, p99 = np.percentile(values, [90, 99])
    return {
        "mean": float(values.mean()),
        "p90": float(p90),
        "p99": float(p99),
        "max": float(values.max()),
        "high_share": float(high.mean()),
        "edges_ever_high": float(high.any(axis=0).mean()),
    }


def mean_speed_ratio(vehicle_counts: np.ndarray, mean_speeds: np.ndarray, speed_limits: np.ndarray) -> float:
    """Vehicle-weighted mean of edge mean speed over speed limit (1 = free flow, 0 = standstill).

    Each edge counts once per vehicle on it, so empty edges, which SUMO reports at their speed
    limit, do not dilute the ratio. NaN when no vehicle is on any edge.
    """
    counts = np.asarray(vehicle_counts, dtype=np.float64)
    total = counts.sum()
    if total <= 0:
        return float("nan")
    ratio = np.asarray(mean_speeds, dtype=np.float64) / np.asarray(speed_limits, dtype=np.float64)
    return float((counts * ratio).sum() / total)


# ---- origins and destinations --------------------------------------------------------------


def _legs(network: RoadNetwork) -> np.ndarray:
    pairs = {(int(a), int(b)) for a, b in zip(network.edge_from, network.edge_to) if a != b}
    pairs |= {(b, a) for a, b in pairs}
    legs = np.zeros(network.num_junctions, dtype=np.int32)
    for a, _ in pairs:
        legs[a] += 1
    return legs


def fringe_edges(network: RoadNetwork) -> tuple[np.ndarray, np.ndarray]:
    """Edge indices where traffic enters and leaves the network from outside.

    A crop's cut roads end in dead-end junctions (one neighbour), so entries are the edges leaving
    a dead end and exits the edges reaching one. A network without dead ends uses the junctions
    on its convex hull instead.
    """
    legs = _legs(network)
    outer = legs == 1
    if not outer.any():
        from scipy.spatial import ConvexHull

        outer = np.zeros(network.num_junctions, dtype=bool)
        outer[ConvexHull(network.junction_xy).vertices] = True
    entries = np.flatnonzero(outer[network.edge_from])
    exits = np.flatnonzero(outer[network.edge_to])
    return entries, exits


def _junction_travel_times(network: RoadNetwork, sources: np.ndarray) -> np.ndarray:
    """Free-flow seconds from each source junction to every junction (inf where unreachable)."""
    n = network.num_junctions
    # Parallel edges between two junctions: a sparse matrix would sum them, so keep the fastest.
    fastest: dict[tuple[int, int], float] = {}
    for a, b, t in zip(network.edge_from.tolist(), network.edge_to.tolist(), network.free_flow_time.tolist()):
        if t < fastest.get((a, b), np.inf):
            fastest[(a, b)] = t
    rows, cols = zip(*fastest)
    graph = sp.csr_matrix((list(fastest.values()), (rows, cols)), shape=(n, n))
    return dijkstra(graph, directed=True, indices=sources)


@dataclass(frozen=True)
class Trips:
    """Generated trips of one period, sorted by departure time."""

    depart: np.ndarray  # seconds of simulation time
    origin: np.ndarray  # edge index
    destination: np.ndarray  # edge index
    mean_trip_s: float  # estimated mean duration used for the insertion rate


class TripSampler:
    """Draws origin-destination edge pairs: through traffic fringe to fringe, the rest by lane length."""

    def __init__(self, network: RoadNetwork, fringe_share: float) -> None:
        self.network = network
        self.fringe_share = fringe_share
        lane_length = network.length * network.lanes
        self.weights = lane_length / lane_length.sum()
        self.entries, self.exits = fringe_edges(network)
        self.entry_weights = self.weights[self.entries] / self.weights[self.entries].sum()
        self.exit_weights = self.weights[self.exits] / self.weights[self.exits].sum()
        start_junctions = np.unique(network.edge_to)
        self._row = {int(j): i for i, j in enumerate(start_junctions)}
        self._times = _junction_travel_times(network, start_junctions)

    def free_flow_trip_time(self, origin: np.ndarray, destination: np.ndarray) -> np.ndarray:
        """Free-flow seconds of each trip: both end edges plus the fastest path between them."""
        rows = np.array([self._row[int(j)] for j in self.network.edge_to[origin]], dtype=np.int64)
        between = self._times[rows, self.network.edge_from[destination]]
        return self.network.free_flow_time[origin] + between + self.network.free_flow_time[destination]

    def sample(self, count: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        origin = np.empty(count, dtype=np.int64)
        destination = np.empty(count, dtype=np.int64)
        todo = np.arange(count)
        e = self.network
        for _ in range(100):
            if todo.size == 0:
                break
            through = rng.random(todo.size) < self.fringe_share
            o = rng.choice(e.num_edges, size=todo.size, p=self.weights)
            d = rng.choice(e.num_edges, size=todo.size, p=self.weights)
            o[through] = rng.choice(self.entries, size=int(through.sum()), p=self.entry_weights)
            d[through] = rng.choice(self.exits, size=int(through.sum()), p=self.exit_weights)
            # A trip onto its own edge or straight back along the reverse road is not a trip.
            bad = (o == d) | ((e.edge_from[o] == e.edge_to[d]) & (e.edge_to[o] == e.edge_from[d]))
            bad |= ~np.isfinite(self.free_flow_trip_time(o, d))
            origin[todo[~bad]] = o[~bad]
            destination[todo[~bad]] = d[~bad]
            todo = todo[bad]
        if todo.size:
            raise ScenarioError("could not draw valid trips: the network has too few connected roads for traffic")
        return origin, destination


def generate_trips(
    network: RoadNetwork,
    reference_s: float,
    config: DemandConfig,
    profile: LustProfile,
    rng: np.random.Generator,
    mean_trip_s: float | None = None,
    trip_delay_factor: float | None = None,
) -> Trips:
    """Trips for the period starting ``warmup_s`` before ``reference_s`` and ending ``duration_s`` after it.

    ``mean_trip_s`` overrides the estimated mean trip duration (used after a calibration run);
    ``trip_delay_factor`` overrides ``config.trip_delay_factor`` in the estimate (a later period
    starts from the delay an earlier one measured).
    """
    sampler = TripSampler(network, config.fringe_share)
    if mean_trip_s is None:
        calib_o, calib_d = sampler.sample(config.calibration_trips, rng)
        delay = config.trip_delay_factor if trip_delay_factor is None else trip_delay_factor
        mean_trip_s = float(sampler.free_flow_trip_time(calib_o, calib_d).mean()) * delay
    lane_length = float((network.length * network.lanes).sum())

    def rate(t: np.ndarray) -> np.ndarray:
        return insertion_rate(target_running(t, lane_length, profile, config.urban_density_factor), mean_trip_s)

    depart = departure_times(reference_s - config.warmup_s, reference_s + config.duration_s, rate, rng)
    origin, destination = sampler.sample(depart.size, rng)
    return Trips(depart=depart, origin=origin, destination=destination, mean_trip_s=mean_trip_s)


# ---- measured statistics -------------------------------------------------------------------


def queue_stats(halting: np.ndarray, occupancy: np.ndarray) -> dict[str, float]:
    """Queues on a group of approach edges from (sample, edge) arrays of halting vehicles and occupancy.

    ``mean_halting`` is per edge and sample, ``max_halting`` the longest queue seen on one edge,
    ``p90_occupancy`` the group's 90th-percentile occupancy. Zeros for an empty group.
    """
    halting = np.asarray(halting, dtype=np.float64)
    occupancy = np.asarray(occupancy, dtype=np.float64)
    if halting.size == 0:
        return {"edges": 0, "mean_halting": 0.0, "max_halting": 0.0, "p90_occupancy": 0.0}
    return {
        "edges": int(halting.shape[-1]),
        "mean_halting": float(halting.mean()),
        "max_halting": float(halting.max()),
        "p90_occupancy": float(np.percentile(occupancy, 90)),
    }


def running_growth(running_at_reference: float, running_at_end: float) -> float:
    """Relative growth of the running vehicles over the period: 0.3 means 30 % more at the end."""
    if running_at_reference <= 0:
        raise ValueError("running_at_reference must be positive")
    return running_at_end / running_at_reference - 1.0


def config_dict(config: DemandConfig) -> dict[str, float]:
    return asdict(config)
