"""Held-out synthetic drivers (issue 16): style from SUMO vehicle types, routes from SUMO's router.

Made without the profiler's rules, to test it on drivers it was not built around. Style: normal or
aggressive for the whole history, through the driver's own vehicle type (Krauss or IDM, parameters
from ``NORMAL_RANGES``/``AGGRESSIVE_RANGES``). Route choice: each trip ``vehicle.rerouteEffort``
minimises the sum of travel time x (1 + w x attributes not matching) x lognormal noise (w = 0: no
preference). Every ``conditions_interval_s`` each edge's occupancy and travel time are logged. The
records are sampled as in ``simulator_bridge.drivers``, whose period loop drives the runs.
Design notes: docs/architecture.md#simulator-bridge-route-choice-drivers
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from xml.sax.saxutils import quoteattr

import libsumo
import numpy as np

from models.preferences import TRAFFIC_HIGH_OCCUPANCY, PreferenceVector, static_attribute_codes
from models.profiling import OccupancyLog
from simulator_bridge.drivers import (
    SyntheticDriverConfig, SyntheticDriverError, SyntheticHistory, _Driver, _Run, check_fleet_settings, drive_periods,
    random_preferences,
)
from simulator_bridge.scenario import Scenario
from simulator_bridge.simulation import Simulation

NORMAL, AGGRESSIVE = "normal", "aggressive"
#: SUMO's passenger-car defaults (accel, decel, tau, sigma, speedFactor).
SUMO_DEFAULTS: dict[str, float] = {"accel": 2.6, "decel": 4.5, "tau": 1.0, "sigma": 0.5, "speedFactor": 1.0}
#: Uniform ranges of the vehicle-type parameters per style class.
NORMAL_RANGES: dict[str, tuple[float, float]] = {
    "accel": (1.8, 2.9), "decel": (3.0, 4.5), "tau": (1.0, 1.8), "sigma": (0.2, 0.6), "speedFactor": (0.85, 1.05)}
AGGRESSIVE_RANGES: dict[str, tuple[float, float]] = {
    "accel": (3.5, 5.0), "decel": (5.5, 8.0), "tau": (0.5, 0.8), "sigma": (0.1, 0.4), "speedFactor": (1.2, 1.4)}


@dataclass(frozen=True)
class HeldoutConfig:
    """How the held-out drivers are drawn and how they choose routes."""

    no_preference_share: float = 1 / 3
    """Share of the drivers with no route preference (effort weight 0)."""
    aggressive_share: float = 0.5
    """Share of the drivers driving in the aggressive style."""
    sumo_default_share: float = 1 / 3
    """Share of the normal drivers that keep SUMO's default parameters exactly."""
    idm_share: float = 0.5
    """Share of the drivers on the IDM car-following model (the others: Krauss)."""
    effort_weight: tuple[float, float] = (0.25, 0.6)
    """Range of w: each attribute not matching the preference makes an edge (1 + w) times dearer."""
    effort_noise: float = 0.15
    """Standard deviation of the log-normal noise on every edge's effort, drawn per trip."""
    effort_time: str = "free-flow"
    """Time base of the efforts: "free-flow" (length / speed limit: what a driver knows of a road
    ahead) or "current" (SUMO's last-step travel time, which reads a queue at a red light as
    length / ~0 m/s)."""
    conditions_interval_s: float = 60.0
    """Interval of the traffic log (occupancy and travel time of every edge)."""
    driving: SyntheticDriverConfig = field(default_factory=SyntheticDriverConfig)
    """Sampling step, periods and trip rules, as for the other synthetic drivers."""


@dataclass
class HeldoutDriver:
    """One held-out driver's hidden truth: style, vehicle type, preference (None: no preference)."""

    driver_id: str
    seed: int
    style: str
    car_follow_model: str
    vtype: dict[str, float]
    preferences: PreferenceVector | None
    effort_weight: float

    def truth(self) -> dict[str, object]:
        return {"driver": self.driver_id, "seed": self.seed, "style": self.style, "car_follow_model": self.car_follow_model,
                "vtype": self.vtype, "effort_weight": self.effort_weight,
                "preferences": None if self.preferences is None else self.preferences.to_dict()}


def draw_drivers(count: int, seed: int, config: HeldoutConfig = HeldoutConfig()) -> list[HeldoutDriver]:
    """``count`` drivers from ``seed``: classes by shares (interleaved, so any count mixes them), parameters at random."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 16]))
    out = []
    for i in range(count):
        driver_seed = int(rng.integers(2**31))
        aggressive = (i % 2 == 1) if config.aggressive_share == 0.5 else bool(rng.random() < config.aggressive_share)
        model = "IDM" if rng.random() < config.idm_share else "Krauss"
        if not aggressive and rng.random() < config.sumo_default_share:
            vtype = dict(SUMO_DEFAULTS)
        else:
            ranges = AGGRESSIVE_RANGES if aggressive else NORMAL_RANGES
            vtype = {k: round(float(rng.uniform(lo, hi)), 3) for k, (lo, hi) in ranges.items()}
        no_preference = (i % 3 == 2) if abs(config.no_preference_share - 1 / 3) < 1e-9 else bool(rng.random() < config.no_preference_share)
        preferences = None if no_preference else random_preferences(rng)
        weight = 0.0 if no_preference else round(float(rng.uniform(*config.effort_weight)), 3)
        out.append(HeldoutDriver(f"heldout{i:02d}", driver_seed, AGGRESSIVE if aggressive else NORMAL, model, vtype, preferences, weight))
    return out


def vtype_file(path: Path, drivers: Sequence[HeldoutDriver], length_m: float) -> Path:
    """Write the drivers' vehicle types as a SUMO additional file (IDM has no sigma)."""
    lines = ["<additional>"]
    for d in drivers:
        params = {k: v for k, v in d.vtype.items() if not (d.car_follow_model == "IDM" and k == "sigma")}
        attrs = " ".join(f"{k}={quoteattr(repr(float(v)))}" for k, v in params.items())
        lines.append(f'    <vType id="heldout.{d.driver_id}" carFollowModel="{d.car_follow_model}" {attrs} '
                     f'speedDev="0" length="{length_m!r}"/>')
    lines.append("</additional>")
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


class ConditionsRecorder:
    """Occupancy and travel time of every edge, every ``interval_s``, on the history clock."""

    def __init__(self, edge_ids: Sequence[str], interval_s: float) -> None:
        self.edge_ids, self.interval_s = list(edge_ids), interval_s
        self.times: list[float] = []
        self.occupancy: list[np.ndarray] = []
        self.travel_time: list[np.ndarray] = []

    def maybe_record(self, clock: float) -> None:
        if self.times and clock - self.times[-1] < self.interval_s:
            return
        self.times.append(clock)
        self.occupancy.append(np.clip([libsumo.edge.getLastStepOccupancy(e) for e in self.edge_ids], 0.0, 1.0))
        self.travel_time.append(np.array([libsumo.edge.getTraveltime(e) for e in self.edge_ids]))

    def log(self) -> OccupancyLog:
        return OccupancyLog(np.array(self.times), np.array(self.occupancy), travel_time=np.array(self.travel_time))


class _EffortRun(_Run):
    """A run where each driver keeps its vehicle type and SUMO routes every trip by efforts."""

    def __init__(self, simulation: Simulation, drivers: Sequence[_Driver], clock_offset: float, config: SyntheticDriverConfig,
                 truth: dict[str, HeldoutDriver], recorder: ConditionsRecorder, heldout: HeldoutConfig) -> None:
        super().__init__(simulation, drivers, clock_offset, "", config)
        self.truth, self.recorder, self.heldout = truth, recorder, heldout
        self.static = static_attribute_codes(self.network)

    def mode_of(self, driver: _Driver, index: int) -> tuple[bool, int]:
        return self.truth[driver.driver_id].style == NORMAL, 0

    def apply_mode(self, driver: _Driver, index: int) -> None:
        driver.applied_index = index  # the style is the vehicle type's, for the whole history

    def after_step(self, now: float) -> None:
        self.recorder.maybe_record(self.clock_offset + now)

    def efforts(self, driver: _Driver) -> np.ndarray:
        """Every edge's effort for this trip: SUMO travel time x (1 + w x mismatches) x noise."""
        spec = self.truth[driver.driver_id]
        ids = self.network.edge_ids
        if self.heldout.effort_time == "current":
            travel = np.array([libsumo.edge.getTraveltime(e) for e in ids])
        else:
            travel = self.network.free_flow_time.astype(np.float64)
        noise = np.exp(self.heldout.effort_noise * driver.rng.standard_normal(len(ids)))
        if spec.preferences is None:
            return travel * noise
        occupancy = np.array([libsumo.edge.getLastStepOccupancy(e) for e in ids])
        codes = np.column_stack([self.static, occupancy >= TRAFFIC_HIGH_OCCUPANCY])
        mismatches = (codes != spec.preferences.codes[None, :]).sum(axis=1)
        return travel * (1.0 + spec.effort_weight * mismatches) * noise

    def start_trip(self, driver: _Driver) -> None:
        network, type_id = self.network, f"heldout.{driver.driver_id}"
        driver.trips += 1
        trip_id = f"{driver.driver_id}.{driver.trips}"
        vehicle = f"synthetic.{trip_id}"
        for _ in range(100):
            origin, destination = (network.edge_ids[int(i)] for i in driver.rng.integers(network.num_edges, size=2))
            if origin == destination:
                continue
            fastest = libsumo.simulation.findRoute(origin, destination, vType=type_id).edges
            if len(fastest) < self.config.min_route_edges:
                continue
            # A whole route, not just its two ends: SUMO routes a two-edge "trip" again by travel
            # time when the vehicle is inserted, which would undo the effort routing below.
            libsumo.route.add(f"route.{vehicle}", list(fastest))
            libsumo.vehicle.add(vehicle, f"route.{vehicle}", typeID=type_id, depart="now", departLane="best", departSpeed="0")
            for edge_id, effort in zip(network.edge_ids, self.efforts(driver)):
                libsumo.vehicle.setEffort(vehicle, edge_id, float(effort))
            libsumo.vehicle.rerouteEffort(vehicle)
            break
        else:
            raise SyntheticDriverError(f"found no route of {self.config.min_route_edges}+ edges in 100 tries")
        driver.vehicle, driver.departed = vehicle, False
        driver.route, driver.modes, driver.applied_index = tuple(libsumo.vehicle.getRoute(vehicle)), {}, -1
        driver.previous_lane = driver.skip_road = None
        driver.trip_ids.append(trip_id)


def simulate_heldout_drivers(
    scenario: Scenario,
    drivers: Sequence[HeldoutDriver],
    hours: float,
    seed: int,
    workdir: Path,
    config: HeldoutConfig = HeldoutConfig(),
    *,
    progress: Callable[[str], None] | None = None,
) -> tuple[list[SyntheticHistory], OccupancyLog]:
    """Drive the held-out drivers ``hours`` each; their histories and the network's traffic log."""
    driving = config.driving
    check_fleet_settings(scenario, len(drivers), hours, driving)
    if config.effort_time not in ("free-flow", "current"):
        raise SyntheticDriverError(f"effort_time must be 'free-flow' or 'current', got {config.effort_time!r}")
    if not math.isfinite(config.effort_noise) or config.effort_noise < 0:
        raise SyntheticDriverError(f"effort_noise must be a non-negative number, got {config.effort_noise}")
    truth = {d.driver_id: d for d in drivers}
    fleet = [_Driver(d.driver_id, d.seed, d.preferences or PreferenceVector("straight", "one", "simple", "low"), driving)
             for d in drivers]
    recorder = ConditionsRecorder(scenario.network.edge_ids, config.conditions_interval_s)
    types = vtype_file(Path(workdir) / "heldout.vtypes.add.xml", drivers, driving.vehicle_length_m)

    def make_run(simulation: Simulation, fleet_: Sequence[_Driver], clock_offset: float, cfg: SyntheticDriverConfig) -> _Run:
        return _EffortRun(simulation, fleet_, clock_offset, cfg, truth, recorder, config)

    drive_periods(scenario, fleet, hours, seed, driving, progress=progress, make_run=make_run, extra_files=[types])
    return [driver.history() for driver in fleet], recorder.log()

