"""Synthetic driving histories from SUMO: drivers with a hidden preference vector.

Each driver has a ground-truth p (one value per attribute of ``models.preferences.VOCABULARY``,
drawn from its seed). About to enter an edge, it compares the edge's h (traffic from the occupancy
at that moment) with p and drives the edge calmly with probability

    P(calm) = (number of attributes where h matches p) / 4,

else aggressively (a :class:`DrivingStyle` on the vehicle's own type). Every 0.5 s step each driver
on a road logs a record of the paper's Table II fields, its edge, its trip and the edge's occupancy;
trips run back to back between random edges over several periods (the peaks by default), on one
clock, ``86400 * day + SUMO time``. Design notes: docs/architecture.md#simulator-bridge-drivers
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import libsumo
import numpy as np

from models.atomic_write import write_atomic
from models.network import RoadNetwork
from models.preferences import ATTRIBUTES, TRAFFIC_HIGH_OCCUPANCY, VOCABULARY, PreferenceVector
from models.trajectory import TrajectoryRecords, write_trajectories
from simulator_bridge.errors import SyntheticDriverError
from simulator_bridge.scenario import Scenario
from simulator_bridge.simulation import Simulation

SECONDS_PER_DAY = 86400.0
TRUTH_SUFFIX = ".truth.json"
TRUTH_FORMAT = 1
CALM = "calm"
AGGRESSIVE = "aggressive"


@dataclass(frozen=True)
class DrivingStyle:
    """SUMO car-following parameters of one driving mode (Krauss model, per vehicle)."""

    accel: float
    """Maximum acceleration, m/s² (``vehicle.setAccel``); Krauss accelerates at up to this."""
    decel: float
    """Comfortable deceleration, m/s² (``vehicle.setDecel``); the driver plans its braking with it."""
    tau: float
    """Desired time headway, s (``vehicle.setTau``); Krauss keeps a gap of about tau * speed."""
    speed_factor: float
    """Multiple of the speed limit the driver aims at (``vehicle.setSpeedFactor``)."""
    sigma: float
    """Driver imperfection 0-1 (``vehicle.setImperfection``): random dawdling of up to sigma * accel."""


#: Calm: inside every threshold of models.behaviour with a margin (accel < 3.43, decel < 4.41,
#: speed factor <= 1.1, headway > 1 s), so calm traversals do not trip the classifier.
CALM_STYLE = DrivingStyle(accel=2.0, decel=3.0, tau=1.8, speed_factor=0.8, sigma=0.3)
#: Aggressive: past the thresholds: it speeds whenever the road is free (1.35 x the limit),
#: accelerates and brakes hard enough (after sigma's dawdling) to cross 0.35 g / -0.45 g, and
#: follows at half a second.
AGGRESSIVE_STYLE = DrivingStyle(accel=5.5, decel=7.5, tau=0.6, speed_factor=1.35, sigma=0.2)


@dataclass(frozen=True)
class SyntheticDriverConfig:
    """How the synthetic drivers behave and how their histories are sampled."""

    calm: DrivingStyle = CALM_STYLE
    """Driving style on edges the driver is at ease on."""
    aggressive: DrivingStyle = AGGRESSIVE_STYLE
    """Driving style on edges the driver is stressed on."""
    step_length_s: float = 0.5
    """SUMO step and sample interval (2 Hz); the classifier's shares assume a constant rate. It must
    not exceed the aggressive tau: Krauss with tau below the step length collides (SUMO then
    teleports the vehicles)."""
    periods: tuple[str, ...] = ("morning", "evening")
    """Scenario periods driven in turn (one SUMO run each, repeating on following days). The two
    peaks by default: each holds both traffic classes, so every hour of history can show how the
    driver takes low and high traffic; off-peak (the afternoon: occupancy 0.3 on under 1 % of the
    default scenario's edges) adds low-traffic traversals only, of which there are plenty anyway
    (docs/architecture.md#simulator-bridge-drivers)."""
    max_hours_per_run: float = 1.0
    """Driving per period run; the run starts after the period's warm-up, at its reference time."""
    leader_lookahead_m: float = 100.0
    """How far ahead ``getLeader`` looks; headways beyond it are longer than any threshold anyway."""
    min_route_edges: int = 3
    """A trip's route has at least this many edges, so trips are not a single edge long."""
    high_occupancy: float = TRAFFIC_HIGH_OCCUPANCY
    """Occupancy (0-1) from which an edge's traffic counts as high for the mode decision."""
    vehicle_length_m: float = 4.5
    """Length of the drivers' car (the base type is SUMO's default passenger car otherwise)."""


def calm_probability(edge_codes: np.ndarray, preference_codes: np.ndarray) -> float:
    """Share of the attributes on which an edge's codes h equal the driver's preferred codes p."""
    edge_codes = np.asarray(edge_codes)
    preference_codes = np.asarray(preference_codes)
    if edge_codes.shape != preference_codes.shape:
        raise ValueError(f"edge codes {edge_codes.shape} and preference codes {preference_codes.shape} differ in shape")
    return float(np.mean(edge_codes == preference_codes))


def lateral_acceleration(speed_mps: float, heading_before_deg: float, heading_after_deg: float, dt_s: float) -> float:
    """a_lat = v * dθ/dt from two SUMO headings (degrees, either convention), θ wrapped to ±180°."""
    change = (heading_after_deg - heading_before_deg + 180.0) % 360.0 - 180.0
    return speed_mps * math.radians(change) / dt_s


def time_headway(gap_m: float, speed_mps: float) -> float:
    """Gap to the leader over own speed, s; +inf without a leader (gap < 0) or when standing."""
    if gap_m < 0 or speed_mps <= 0.1:
        return math.inf
    return gap_m / speed_mps


def random_preferences(rng: np.random.Generator) -> PreferenceVector:
    """A ground-truth preference vector: each attribute's value uniform over its vocabulary."""
    return PreferenceVector(**{a: VOCABULARY[a][int(rng.integers(len(VOCABULARY[a])))] for a in ATTRIBUTES})


@dataclass
class SyntheticHistory:
    """One synthetic driver's history: the records, the hidden truth, and the mode of every sample.

    ``calm[i]`` is the mode the driver was in for record i; ``traversals`` lists every logged edge
    traversal as ``{"edge", "trip", "start", "end", "mode", "matches", "samples"}``.
    """

    driver_id: str
    seed: int
    preferences: PreferenceVector
    records: TrajectoryRecords
    calm: np.ndarray
    traversals: list[dict[str, object]]
    config: SyntheticDriverConfig
    periods_driven: list[dict[str, object]] = field(default_factory=list)

    @property
    def hours(self) -> float:
        return len(self.records) * self.config.step_length_s / 3600.0

    def truth(self) -> dict[str, object]:
        """The ground-truth JSON saved beside the trajectory file."""
        return {
            "format": TRUTH_FORMAT,
            "driver": self.driver_id,
            "seed": self.seed,
            "preferences": self.preferences.to_dict(),
            "behaviour_model": {
                "rule": "P(calm on an edge) = matching attributes / 4, drawn on entering the edge",
                "attributes": list(ATTRIBUTES),
                "calm": asdict(self.config.calm),
                "aggressive": asdict(self.config.aggressive),
                "high_occupancy": self.config.high_occupancy,
                "step_length_s": self.config.step_length_s,
            },
            "records": len(self.records),
            "hours": round(self.hours, 4),
            "calm_share": float(self.calm.mean()) if len(self.calm) else 0.0,
            "periods": self.periods_driven,
            "traversals": self.traversals,
        }


class _Driver:
    """One synthetic driver during a run: its SUMO vehicle, its mode, and its growing log."""

    def __init__(self, driver_id: str, seed: int, preferences: PreferenceVector, config: SyntheticDriverConfig) -> None:
        self.driver_id = driver_id
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self.preferences = preferences
        self.preference_codes = preferences.codes
        self.config = config
        self.trips = 0
        self.vehicle: str | None = None
        self.departed = False
        self.route: tuple[str, ...] = ()
        self.modes: dict[int, tuple[bool, int]] = {}  # route index -> (calm, matching attributes)
        self.applied_index = -1  # route index whose mode the vehicle drives in now
        self.current_traversal: tuple[int, int] | None = None  # (trip, route index) being logged
        self.previous_angle = 0.0
        self.previous_lane: str | None = None
        self.skip_road: str | None = None  # the edge a teleport put the vehicle on, until it leaves
        self.columns: dict[str, list[float]] = {name: [] for name in (
            "timestamp", "longitudinal_position", "lateral_position", "longitudinal_acceleration",
            "lateral_acceleration", "time_headway", "longitudinal_speed", "occupancy")}
        self.edges: list[int] = []
        self.trip_index: list[int] = []
        self.trip_ids: list[str] = []
        self.calm: list[bool] = []
        self.traversals: list[dict[str, object]] = []
        self.periods_driven: list[dict[str, object]] = []

    def history(self) -> SyntheticHistory:
        columns = {name: np.array(values, dtype=np.float64) for name, values in self.columns.items()}
        records = TrajectoryRecords.from_columns(
            **columns, edge=np.array(self.edges, dtype=np.int32), trip=np.array(self.trip_index, dtype=np.int32),
            trip_ids=self.trip_ids or ("",),
        )
        return SyntheticHistory(self.driver_id, self.seed, self.preferences, records, np.array(self.calm, dtype=bool),
                                self.traversals, self.config, self.periods_driven)


def _edge_codes(network: RoadNetwork, edge: int, occupancy: float, high_occupancy: float) -> np.ndarray:
    return np.array([
        network.road_type[edge],
        min(max(int(network.lanes[edge]), 1), 3) - 1,
        network.complexity[edge],
        int(occupancy >= high_occupancy),
    ])


class _Run:
    """All drivers in one SUMO run of one period, from its reference time for ``seconds``."""

    def __init__(self, simulation: Simulation, drivers: Sequence[_Driver], clock_offset: float, type_id: str,
                 config: SyntheticDriverConfig) -> None:
        self.sim = simulation
        self.network = simulation.network
        self.edge_index = self.network.edge_index
        self.drivers = drivers
        self.clock_offset = clock_offset
        self.type_id = type_id
        self.config = config
        self.dt = simulation.step_length
        self.teleports_of: dict[str, int] = {}

    def start_trip(self, driver: _Driver) -> None:
        network = self.network
        for _ in range(100):
            origin, destination = (network.edge_ids[int(i)] for i in driver.rng.integers(network.num_edges, size=2))
            if origin == destination:
                continue
            route = libsumo.simulation.findRoute(origin, destination, vType=self.type_id).edges
            if len(route) >= self.config.min_route_edges:
                break
        else:
            raise SyntheticDriverError(f"found no route of {self.config.min_route_edges}+ edges in 100 tries; "
                                       "the network is too small or not connected")
        driver.trips += 1
        trip_id = f"{driver.driver_id}.{driver.trips}"
        vehicle = f"synthetic.{trip_id}"
        libsumo.route.add(f"route.{vehicle}", list(route))
        libsumo.vehicle.add(vehicle, f"route.{vehicle}", typeID=self.type_id, depart="now", departLane="best", departSpeed="0")
        driver.vehicle, driver.departed = vehicle, False
        driver.route, driver.modes, driver.applied_index = tuple(route), {}, -1
        driver.previous_lane = driver.skip_road = None
        driver.trip_ids.append(trip_id)
        self.apply_mode(driver, 0)

    def mode_of(self, driver: _Driver, index: int) -> tuple[bool, int]:
        """(calm, matching attributes) of the trip's ``index``-th edge, drawn the first time it is asked."""
        mode = driver.modes.get(index)
        if mode is None:
            edge_id = driver.route[index]
            occupancy = min(max(libsumo.edge.getLastStepOccupancy(edge_id), 0.0), 1.0)
            codes = _edge_codes(self.network, self.edge_index[edge_id], occupancy, self.config.high_occupancy)
            matches = int((codes == driver.preference_codes).sum())
            mode = (bool(driver.rng.random() < calm_probability(codes, driver.preference_codes)), matches)
            driver.modes[index] = mode
        return mode

    def apply_mode(self, driver: _Driver, index: int) -> None:
        """Drive from now on in the mode of the trip's ``index``-th edge."""
        if index == driver.applied_index or index >= len(driver.route):
            return
        calm, _ = self.mode_of(driver, index)
        style = self.config.calm if calm else self.config.aggressive
        vehicle = driver.vehicle
        libsumo.vehicle.setAccel(vehicle, style.accel)
        libsumo.vehicle.setDecel(vehicle, style.decel)
        libsumo.vehicle.setTau(vehicle, style.tau)
        libsumo.vehicle.setSpeedFactor(vehicle, style.speed_factor)
        libsumo.vehicle.setImperfection(vehicle, style.sigma)
        driver.applied_index = index

    def sample(self, driver: _Driver, now: float) -> None:
        vehicle = driver.vehicle
        road = libsumo.vehicle.getRoadID(vehicle)
        if not road:  # teleporting (handled in drive); no position this step
            return
        if road == driver.skip_road:
            return
        driver.skip_road = None
        angle = libsumo.vehicle.getAngle(vehicle)
        speed = libsumo.vehicle.getSpeed(vehicle)
        lane = libsumo.vehicle.getLaneID(vehicle)
        position = libsumo.vehicle.getLanePosition(vehicle)
        if driver.previous_lane is None:  # first sample of a trip: no heading before it
            lateral = 0.0
        else:
            lateral = lateral_acceleration(speed, driver.previous_angle, angle, self.dt)
        driver.previous_angle, driver.previous_lane = angle, lane
        index = libsumo.vehicle.getRouteIndex(vehicle)  # on a junction: the edge just left
        if road.startswith(":"):
            # The next edge's mode applies from the junction on, so its traversal is driven in it.
            self.apply_mode(driver, index + 1)
            return
        calm, matches = self.mode_of(driver, index)
        if driver.applied_index < index:  # crossed the junction within one step, unseen
            self.apply_mode(driver, index)
        edge = self.edge_index[road]
        leader = libsumo.vehicle.getLeader(vehicle, self.config.leader_lookahead_m)
        gap = leader[1] if leader and leader[0] else -1.0
        trip = len(driver.trip_ids) - 1
        timestamp = self.clock_offset + now
        if driver.current_traversal != (trip, index):
            driver.current_traversal = (trip, index)
            driver.traversals.append({
                "edge": road, "trip": driver.trip_ids[trip], "start": timestamp, "end": timestamp,
                "mode": CALM if calm else AGGRESSIVE, "matches": matches, "samples": 0,
            })
        traversal = driver.traversals[-1]
        traversal["end"] = timestamp
        traversal["samples"] = int(traversal["samples"]) + 1  # type: ignore[call-overload]
        columns = driver.columns
        columns["timestamp"].append(timestamp)
        columns["longitudinal_position"].append(position)
        columns["lateral_position"].append(libsumo.vehicle.getLateralLanePosition(vehicle))
        columns["longitudinal_acceleration"].append(libsumo.vehicle.getAcceleration(vehicle))
        columns["lateral_acceleration"].append(lateral)
        columns["time_headway"].append(time_headway(gap, speed))
        columns["longitudinal_speed"].append(speed)
        columns["occupancy"].append(min(max(libsumo.edge.getLastStepOccupancy(road), 0.0), 1.0))
        driver.edges.append(edge)
        driver.trip_index.append(trip)
        driver.calm.append(calm)
        # About to leave the edge within one step: switch to the next edge's mode now. At speed a
        # vehicle can cross a junction's internal lanes within one step, and would otherwise enter
        # the next edge still in this edge's mode (and brake or turn in it there).
        if libsumo.lane.getLength(lane) - position <= speed * self.dt:
            self.apply_mode(driver, index + 1)

    def after_step(self, now: float) -> None:
        """Called once per step before the drivers are sampled (a subclass may log the network)."""

    def drive(self, seconds: float) -> None:
        for driver in self.drivers:
            self.start_trip(driver)
        steps = int(round(seconds / self.dt))
        for _ in range(steps):
            self.sim.step(self.dt)
            now = float(libsumo.simulation.getTime())
            self.after_step(now)
            arrived = set(libsumo.simulation.getArrivedIDList())
            departed = set(libsumo.simulation.getDepartedIDList())
            teleported = set(libsumo.simulation.getEndingTeleportIDList())
            for driver in self.drivers:
                if driver.vehicle in departed:
                    driver.departed = True
                if driver.vehicle in teleported:
                    # SUMO moved a vehicle that was stuck for minutes; a driver cannot jump, so what
                    # follows is logged as a new trip (a new traversal and map-matching trace).
                    self.teleports_of[driver.driver_id] = self.teleports_of.get(driver.driver_id, 0) + 1
                    driver.trips += 1
                    driver.trip_ids.append(f"{driver.driver_id}.{driver.trips}")
                    driver.previous_lane = None
                    # Reinserted at the lane's speed limit, braking at once: not driving, not logged.
                    driver.skip_road = libsumo.vehicle.getRoadID(driver.vehicle)
                if driver.vehicle in arrived:
                    self.start_trip(driver)
                elif driver.departed:
                    self.sample(driver, now)
        for driver in self.drivers:
            if driver.vehicle is not None and driver.vehicle in libsumo.vehicle.getIDList():
                libsumo.vehicle.remove(driver.vehicle)
            driver.vehicle = None


def check_fleet_settings(scenario: Scenario, drivers: int, hours: float, config: SyntheticDriverConfig) -> None:
    """SyntheticDriverError unless there is at least one driver, a positive time and known periods."""
    if drivers < 1:
        raise SyntheticDriverError(f"--drivers must be at least 1, got {drivers}")
    if not (hours > 0 and math.isfinite(hours)):
        raise SyntheticDriverError(f"--hours must be a positive number of hours per driver, got {hours}")
    unknown = [p for p in config.periods if p not in scenario.meta["periods"]]
    if unknown or not config.periods:
        raise SyntheticDriverError(f"periods {unknown or '(none)'} are not in scenario {scenario.root}; "
                                   f"it has {', '.join(scenario.meta['periods'])}")


RunFactory = Callable[[Simulation, Sequence[_Driver], float, SyntheticDriverConfig], "_Run"]


def drive_periods(
    scenario: Scenario,
    fleet: Sequence[_Driver],
    hours: float,
    seed: int,
    config: SyntheticDriverConfig,
    *,
    progress: Callable[[str], None] | None = None,
    make_run: RunFactory | None = None,
    extra_files: Sequence[Path] = (),
) -> None:
    """Drive ``fleet`` for ``hours`` each over ``config.periods`` in turn (one SUMO run per period
    and day); ``make_run`` builds each run's driving loop (default: :class:`_Run` with one shared
    vehicle type), ``extra_files`` are additional files loaded beside the period's demand."""
    remaining = hours * 3600.0
    run = 0
    while remaining > 1e-6:
        period = config.periods[run % len(config.periods)]
        day = run // len(config.periods)
        demand = [*scenario.demand_files(period), *extra_files]
        simulation = Simulation(scenario, period, step_length=config.step_length_s, seed=seed * 1000 + run, demand_files=demand)
        available = simulation.end_time - scenario.reference_time(period)
        seconds = min(remaining, config.max_hours_per_run * 3600.0, available)
        if seconds < config.step_length_s:
            raise SyntheticDriverError(f"period {period} of {scenario.root} has no time left after its warm-up")
        if progress:
            progress(f"day {day} {period}: {len(fleet)} drivers x {seconds / 3600:.2f} h")
        with simulation:
            warmup = scenario.reference_time(period) - simulation.begin_time
            if warmup >= simulation.step_length:
                simulation.step(round(warmup / simulation.step_length) * simulation.step_length)
            start_time = simulation.sim_time
            if make_run is None:
                type_id = "edgeroute_synthetic_driver"
                libsumo.vehicletype.copy("DEFAULT_VEHTYPE", type_id)
                libsumo.vehicletype.setLength(type_id, config.vehicle_length_m)
                run_state = _Run(simulation, fleet, day * SECONDS_PER_DAY, type_id, config)
            else:
                run_state = make_run(simulation, fleet, day * SECONDS_PER_DAY, config)
            run_state.drive(seconds)
            for driver in fleet:
                driver.periods_driven.append({"day": day, "period": period, "start": day * SECONDS_PER_DAY + start_time,
                                              "seconds": seconds, "sumo_seed": simulation.seed,
                                              "teleports": run_state.teleports_of.get(driver.driver_id, 0)})
        remaining -= seconds
        run += 1


def simulate_drivers(
    scenario: Scenario,
    drivers: int,
    hours: float,
    seed: int,
    config: SyntheticDriverConfig = SyntheticDriverConfig(),
    *,
    progress: Callable[[str], None] | None = None,
) -> list[SyntheticHistory]:
    """Simulate ``drivers`` synthetic drivers for ``hours`` of driving each, all in the same runs.

    Driver i is ``driver<NN>`` with its own seed derived from ``seed`` and i, which fixes its
    preference vector and all its random choices; SUMO's seed of each period run is derived from
    ``seed`` too, so the same arguments give the same histories.
    """
    check_fleet_settings(scenario, drivers, hours, config)
    root = np.random.SeedSequence(seed)
    driver_seeds = [int(s.generate_state(1)[0]) for s in root.spawn(drivers)]
    fleet = []
    for i, driver_seed in enumerate(driver_seeds):
        preferences = random_preferences(np.random.default_rng(driver_seed))
        fleet.append(_Driver(f"driver{i:02d}", driver_seed, preferences, config))
    drive_periods(scenario, fleet, hours, seed, config, progress=progress)
    return [driver.history() for driver in fleet]


def _write_json_atomic(path: Path, data: object) -> None:
    write_atomic(path, json.dumps(data, indent=1) + "\n")


def write_history(out_dir: str | Path, history: SyntheticHistory, network: RoadNetwork) -> tuple[Path, Path]:
    """Write ``<out>/<driver>.csv`` (trajectory format) and ``<out>/<driver>.truth.json``, each atomically."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if not len(history.records):
        raise SyntheticDriverError(f"{history.driver_id} logged no samples; simulate more hours")
    csv_path = write_trajectories(out / f"{history.driver_id}.csv", history.records, network)
    truth_path = out / f"{history.driver_id}{TRUTH_SUFFIX}"
    _write_json_atomic(truth_path, history.truth())
    return csv_path, truth_path


def load_truth(path: str | Path) -> dict[str, object]:
    """Read a ``.truth.json`` written by :func:`write_history`."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SyntheticDriverError(f"ground-truth file {path} does not exist") from None
    except (OSError, ValueError) as exc:
        raise SyntheticDriverError(f"cannot read ground-truth file {path}: {exc}") from None
    if not isinstance(data, dict) or data.get("format") != TRUTH_FORMAT or "preferences" not in data:
        raise SyntheticDriverError(f"{path} is not a synthetic-driver ground-truth file (format {TRUTH_FORMAT})")
    return data
