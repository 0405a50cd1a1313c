"""The one handle to libsumo in this process, and live-state snapshots read from it.

libsumo allows one simulation per process, so one ``Simulation`` owns it (resets use ``reload``).
State is read through libsumo subscriptions, incrementally: only edges that may hold a vehicle
(``_EdgeReader``); tallies change only for vehicles that changed edge (``_VehicleTally``). Fields
per edge: ``occupancy`` (``getLastStepOccupancy``, a 0-1 fraction in SUMO 1.28), ``vehicle_count``,
``mean_speed``, ``travel_time`` (last step), ``future_usage`` (running vehicles whose remaining
route holds the edge), ``signal_state`` ('G', 'g', 's', 'o', 'O' GREEN; 'y', 'Y' YELLOW; 'r', 'R',
'u' RED) and ``time_to_green`` (default phase durations up to the link's first green; infinite if
it never turns green).
Design notes: docs/architecture.md#simulator-bridge-simulation
"""

from __future__ import annotations

import time
from collections.abc import Container, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

import libsumo
import numpy as np

from models.network import RoadNetwork
from models.snapshot import SIGNAL_GREEN, SIGNAL_NONE, SIGNAL_RED, SIGNAL_YELLOW, Snapshot
from simulator_bridge.demand import load_lust_profile

if TYPE_CHECKING:
    from simulator_bridge.scenario import Scenario


class TripTimes(NamedTuple):
    """When a vehicle added through ``Simulation.add_vehicle`` was asked for, entered the network and arrived.

    SUMO inserts a vehicle only where its first edge has room, so on a jammed road it waits off
    the network first. tripinfo reports that wait as ``departDelay`` and the trip as ``duration``,
    from the insertion to the arrival.
    """

    requested_s: float
    departed_s: float
    arrived_s: float

    @property
    def duration_s(self) -> float:
        """tripinfo's ``duration``: the travel time on the network, insertion to arrival."""
        return self.arrived_s - self.departed_s

    @property
    def depart_delay_s(self) -> float:
        """tripinfo's ``departDelay``: how long the vehicle waited to be inserted."""
        return self.departed_s - self.requested_s


EDGE_VARIABLES = (
    libsumo.LAST_STEP_OCCUPANCY,
    libsumo.LAST_STEP_VEHICLE_NUMBER,
    libsumo.LAST_STEP_MEAN_SPEED,
    libsumo.VAR_CURRENT_TRAVELTIME,
)
VEHICLE_VARIABLES = (libsumo.VAR_ROUTE_ID, libsumo.VAR_ROUTE_INDEX)
SIGNAL_VARIABLES = (
    libsumo.TL_RED_YELLOW_GREEN_STATE,
    libsumo.TL_NEXT_SWITCH,
    libsumo.TL_CURRENT_PHASE,
    libsumo.TL_CURRENT_PROGRAM,
)

# Byte value of a state character -> SIGNAL_* (see the module docstring for the grouping).
_SIGNAL_OF_CHAR = np.full(256, SIGNAL_RED, dtype=np.int8)
for _chars, _signal in (("GgsoO", SIGNAL_GREEN), ("yY", SIGNAL_YELLOW), ("rRu", SIGNAL_RED)):
    for _char in _chars:
        _SIGNAL_OF_CHAR[ord(_char)] = _signal

# Why a vehicle whose route was replaced must not reuse a cached route: SUMO names an embedded
# route "!<vehicle id>", so a new vehicle reusing an id would otherwise inherit the old route.
_EMBEDDED_ROUTE_PREFIX = "!"


def signal_codes(state: str) -> np.ndarray:
    """SIGNAL_* code of every link in a red-yellow-green state string."""
    return _SIGNAL_OF_CHAR[np.frombuffer(state.encode("ascii"), dtype=np.uint8)]


def wait_after_phases(states: Sequence[str], durations: Sequence[float], successors: Sequence[int]) -> np.ndarray:
    """Seconds from the end of each phase until each link is next green, under these durations.

    ``states[j]`` is phase j's state string, ``durations[j]`` its length and ``successors[j]``
    the phase that follows it. Returns an array (phases, links); ``inf`` where the link never
    turns green. Entry [j, l] is 0 when the phase after j is green for l.
    """
    return green_schedule(states, durations, successors)[0]


def green_schedule(
    states: Sequence[str], durations: Sequence[float], successors: Sequence[int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A program's green windows, per (phase j, link l), as the snapshot's signal fields need them.

    Returns ``(wait, next_green, green_run, cycle)``: ``wait[j, l]``, seconds from the end of phase j
    until l is next green (``inf`` if never); ``next_green[j, l]``, how long that green lasts;
    ``green_run[j, l]``, the length of the green that phase j is part of (0 where j is not green for
    l); ``cycle[j]``, the seconds until the program is back at phase j. A green that never ends
    (every phase green) lasts one cycle.
    """
    green = np.stack([signal_codes(s) == SIGNAL_GREEN for s in states])  # (P, L)
    phases, links = green.shape
    duration = np.asarray(durations, dtype=np.float64)
    cycle = np.zeros(phases)
    for start in range(phases):
        phase, elapsed = successors[start], duration[start]
        for _ in range(phases - 1):
            if phase == start:
                break
            elapsed += duration[phase]
            phase = successors[phase]
        cycle[start] = elapsed

    def green_from(phase: int, link: int) -> float:
        """Seconds of green from the start of ``phase`` on, while l stays green."""
        total, seen = 0.0, 0
        while green[phase, link] and seen < phases:
            total += duration[phase]
            phase, seen = successors[phase], seen + 1
        return total

    predecessor = {successors[j]: j for j in range(phases)}
    wait = np.full((phases, links), np.inf)
    next_green = np.zeros((phases, links))
    green_run = np.zeros((phases, links))
    for start in range(phases):
        elapsed = 0.0
        phase = successors[start]
        pending = np.ones(links, dtype=bool)
        for _ in range(phases):
            newly = pending & green[phase]
            wait[start, newly] = elapsed
            for link in np.flatnonzero(newly):
                next_green[start, link] = green_from(phase, int(link))
            pending &= ~newly
            if not pending.any():
                break
            elapsed += duration[phase]
            phase = successors[phase]
        for link in np.flatnonzero(green[start]):
            first, seen = start, 0
            while predecessor.get(first) is not None and green[predecessor[first], link] and seen < phases:
                first, seen = predecessor[first], seen + 1
            green_run[start, link] = green_from(first, int(link))
    np.minimum(next_green, cycle[:, None], out=next_green)
    np.minimum(green_run, cycle[:, None], out=green_run)
    return wait, next_green, green_run, cycle


@dataclass
class _RouteEntry:
    """A route as network edge indices (-1 for edges outside the network)."""

    edges: np.ndarray
    # The same, with -1 wherever the edge occurs again later: a suffix of the route then holds
    # each of its edges exactly once, so loops are not counted twice in future usage.
    last_occurrence: np.ndarray


# How many edges behind its current one a vehicle may still occupy with its tail: SUMO counts a
# vehicle's back part in the occupancy of the lanes it still covers (its "partial" lanes).
TAIL_EDGES = 2


class _EdgeReader:
    """Edge values through subscriptions on the edges that can have changed, not on all of them.

    Converting one edge's subscription results to Python costs about a microsecond per value,
    which is 20-30 ms per step on a 5,700-edge map. But an edge without vehicles keeps the same
    values (occupancy 0, count 0, and its empty-road speed and travel time) until a vehicle
    arrives, so only edges that hold a vehicle, or a vehicle's tail, need reading. An edge stays
    subscribed until it is seen empty once; its values then are its empty values, kept as they
    are until a vehicle's route position reaches it again. Edges whose empty values SUMO might
    change without a vehicle on them (lanes with different speed limits, whose first-entry
    travel time differs from the empty one; bidirectional edges, which see the partner's
    vehicles) are always read. After changing a speed limit through libsumo call
    ``Simulation.refresh_edges``.
    """

    def __init__(self, network: RoadNetwork) -> None:
        self.edge_ids = network.edge_ids
        self.lanes = network.lanes
        num_edges = network.num_edges
        self.values = np.zeros((num_edges, len(EDGE_VARIABLES)))
        self.subscribed = np.zeros(num_edges, dtype=bool)
        self.always = np.zeros(num_edges, dtype=bool)

    def load(self) -> None:
        """Read every edge once (after a load); keep subscribed only those that are not empty."""
        for i, edge_id in enumerate(self.edge_ids):
            speeds = {libsumo.lane.getMaxSpeed(f"{edge_id}_{lane}") for lane in range(int(self.lanes[i]))}
            self.always[i] = len(speeds) > 1 or libsumo.edge.getBidiEdge(edge_id) != ""
        self.subscribed[:] = False
        self.read(np.ones(len(self.edge_ids), dtype=bool))

    def read(self, active: np.ndarray) -> np.ndarray:
        """(E, 4) values of EDGE_VARIABLES; ``active`` marks the edges that may hold vehicles."""
        wanted = active | self.always
        for i in np.flatnonzero(wanted & ~self.subscribed):
            # Subscribing computes the values at once, so the result is current.
            libsumo.edge.subscribe(self.edge_ids[i], EDGE_VARIABLES)
        self.subscribed |= wanted
        indices = np.flatnonzero(self.subscribed)
        if len(indices):
            results = libsumo.edge.getAllSubscriptionResults()
            occupancy, count, speed, travel = EDGE_VARIABLES
            ids = self.edge_ids
            self.values[indices] = np.array(
                [(r[occupancy], r[count], r[speed], r[travel]) for r in (results[ids[i]] for i in indices)], dtype=np.float64
            ).reshape(-1, len(EDGE_VARIABLES))
        empty = (self.values[:, 0] == 0) & (self.values[:, 1] == 0)
        for i in np.flatnonzero(self.subscribed & ~wanted & empty):
            libsumo.edge.unsubscribe(self.edge_ids[i])
        self.subscribed &= wanted | ~empty
        return self.values.copy()


class _SignalReader:
    """Signal state and green windows of every signalised edge, vectorised over all lights.

    Each program's ``green_schedule`` tables are flattened into one (rows, 4) array; per read, each
    light contributes only the start of the row for its running (program, phase), so the per-edge
    work is a few fancy-indexing operations however many lights there are.
    """

    def __init__(self, network: RoadNetwork) -> None:
        self.num_edges = network.num_edges
        self.edges = np.flatnonzero(network.signalised)
        self.tls_ids = sorted(set(network.tls_id) - {""})
        position = {tls: p for p, tls in enumerate(self.tls_ids)}
        self.tls_of_edge = np.array([position[network.tls_id[i]] for i in self.edges], dtype=np.intp)
        self.link_of_edge = network.tls_link_index[self.edges].astype(np.intp)

    def load(self) -> None:
        """Cache every program of every light (after a load) and subscribe the lights."""
        self.link_counts = np.array([len(libsumo.trafficlight.getRedYellowGreenState(t)) for t in self.tls_ids], dtype=np.intp)
        self.state_offset = np.concatenate([[0], np.cumsum(self.link_counts)[:-1]]).astype(np.intp)
        self.global_link = self.state_offset[self.tls_of_edge] + self.link_of_edge
        self.refresh_programs()
        for tls in self.tls_ids:
            libsumo.trafficlight.subscribe(tls, SIGNAL_VARIABLES)

    def _add_programs(self, p: int) -> None:
        tls = self.tls_ids[p]
        for logic in libsumo.trafficlight.getAllProgramLogics(tls):
            phases = logic.phases
            if not phases or any(len(phase.state) != self.link_counts[p] for phase in phases):
                continue
            successors = [
                int(phase.next[0]) if len(phase.next) and 0 <= phase.next[0] < len(phases) else (j + 1) % len(phases)
                for j, phase in enumerate(phases)
            ]
            states = [ph.state for ph in phases]
            wait, next_green, green_run, cycle = green_schedule(states, [float(ph.duration) for ph in phases], successors)
            cycles = np.broadcast_to(cycle[:, None], wait.shape).copy()
            # One repeating window describes a link only under a fixed-time program and with one green
            # run per cycle; otherwise publish no schedule (cycle 0: the planner charges time_to_green).
            green = np.stack([signal_codes(state) == SIGNAL_GREEN for state in states])
            runs = (green & ~np.roll(green, 1, axis=0)).sum(axis=0)
            cycles[:, (runs > 1) | (logic.type != 0)] = 0.0
            rows = np.stack([wait, next_green, green_run, cycles], axis=-1).reshape(-1, 4)
            self.row_start[(p, logic.programID)] = (self.table_size, len(phases))
            self.table_parts.append(rows)
            self.table_size += len(rows)

    def refresh_programs(self) -> None:
        """Re-read all programs (after a load, or after a program was changed through libsumo)."""
        never = np.zeros((int(self.link_counts.max(initial=0)), 4))
        never[:, 0] = np.inf  # row 0: a light whose program is unknown never turns green, as far as we know
        self.table_parts: list[np.ndarray] = [never]
        self.table_size = len(never)
        self.row_start: dict[tuple[int, str], tuple[int, int]] = {}  # (light, program) -> (offset, phases)
        for p in range(len(self.tls_ids)):
            self._add_programs(p)
        self.table = np.concatenate(self.table_parts)

    def read(self, now: float) -> dict[str, np.ndarray]:
        """The snapshot's signal arrays (``signal_state`` and the green window fields) at ``now``."""
        e = self.num_edges
        out = {
            "signal_state": np.full(e, SIGNAL_NONE, dtype=np.int8),
            **{name: np.zeros(e, dtype=np.float64) for name in ("time_to_green", "time_to_red", "green_time", "cycle_time")},
        }
        if not self.tls_ids:
            return out
        results = libsumo.trafficlight.getAllSubscriptionResults()
        state_var, switch_var, phase_var, program_var = SIGNAL_VARIABLES
        rows = [results[tls] for tls in self.tls_ids]
        codes = signal_codes("".join(r[state_var] for r in rows))[self.global_link]
        remaining = np.array([r[switch_var] for r in rows], dtype=np.float64) - now
        row = np.zeros(len(rows), dtype=np.intp)
        for p, r in enumerate(rows):
            start = self.row_start.get((p, r[program_var]))
            if start is None:
                # A program set after load, e.g. "online" after setRedYellowGreenState.
                self._add_programs(p)
                self.table = np.concatenate(self.table_parts)
                start = self.row_start.get((p, r[program_var]))
            phase = int(r[phase_var])
            if start is not None and 0 <= phase < start[1]:
                row[p] = start[0] + phase * self.link_counts[p]
        wait, next_green, green_run, cycle = self.table[row[self.tls_of_edge] + self.link_of_edge].T
        left = np.maximum(remaining, 0.0)[self.tls_of_edge]  # rest of the running phase
        green = codes == SIGNAL_GREEN
        to_green = left + wait
        # Green now: the window ends after this phase and the green phases right after it.
        out["time_to_red"][self.edges] = np.where(green, left + np.where(wait == 0.0, next_green, 0.0), to_green + next_green)
        out["time_to_green"][self.edges] = np.where(green, 0.0, to_green)
        time_to_red = out["time_to_red"][self.edges]
        # A green phase that overran its nominal length (an actuated light, setPhaseDuration) must
        # not push the window's start into the future.
        out["green_time"][self.edges] = np.where(green, np.maximum(green_run, time_to_red), next_green)
        out["cycle_time"][self.edges] = cycle
        out["signal_state"][self.edges] = codes
        return out


class _VehicleTally:
    """Per-edge counts over running vehicles, updated only for vehicles whose position changed.

    ``future[e]``: vehicles whose remaining route ``route[index + 1:]`` contains e (once each).
    ``under[e]``: vehicles with e among ``route[index - TAIL_EDGES : index + 1]``, the edges that
    may hold the vehicle or its tail. Most vehicles stay on their edge from one step to the
    next, so only the few that moved on, departed, arrived or were rerouted cost any work.
    """

    def __init__(self, num_edges: int) -> None:
        self.num_edges = num_edges
        self.future = np.zeros(num_edges, dtype=np.int64)
        self.under = np.zeros(num_edges, dtype=np.int64)
        self.state: dict[str, tuple[str, int, _RouteEntry]] = {}
        self.departed: set[str] = set()
        self._previous: dict[str, tuple[str, int, _RouteEntry]] = {}
        self._added: list[np.ndarray] = []
        self._removed: list[np.ndarray] = []
        self._added_under: list[np.ndarray] = []
        self._removed_under: list[np.ndarray] = []
        self._reading = False

    def see(self, vehicle_id: str, route_id: str, route_index: int, entry_of) -> None:
        """Record one running vehicle's position; ``entry_of(route_id, vehicle_id)`` gives its route."""
        if not self._reading:
            self._previous, self.state, self._reading = self.state, {}, True
        old = self._previous.pop(vehicle_id, None)
        if old is not None and old[0] == route_id and old[1] == route_index and vehicle_id not in self.departed:
            self.state[vehicle_id] = old
            return
        if old is not None:
            self._withdraw(old)
        entry = entry_of(route_id, vehicle_id)
        self.state[vehicle_id] = (route_id, route_index, entry)
        self._added.append(entry.last_occurrence[route_index + 1 :])
        self._added_under.append(entry.edges[max(0, route_index - TAIL_EDGES) : route_index + 1])

    def _withdraw(self, old: tuple[str, int, _RouteEntry]) -> None:
        _, route_index, entry = old
        self._removed.append(entry.last_occurrence[route_index + 1 :])
        self._removed_under.append(entry.edges[max(0, route_index - TAIL_EDGES) : route_index + 1])

    def finish(self) -> None:
        """Withdraw vehicles not seen in this read (arrived or removed) and apply all changes."""
        if not self._reading:
            self._previous, self.state = self.state, {}
        for old in self._previous.values():
            self._withdraw(old)
        self._previous, self._reading = {}, False
        self.departed.clear()
        self._apply(self.future, self._added, self._removed)
        self._apply(self.under, self._added_under, self._removed_under)

    def _apply(self, counts: np.ndarray, added: list[np.ndarray], removed: list[np.ndarray]) -> None:
        for parts, sign in ((added, 1), (removed, -1)):
            if parts:
                edges = np.concatenate(parts)
                counts += sign * np.bincount(edges[edges >= 0], minlength=self.num_edges)
            parts.clear()


class Simulation:
    """The one handle to libsumo in this process (libsumo allows a single simulation per process).

    Runs ``scenario``'s demand for ``period`` from its begin to its end time. Use as a context
    manager, or call ``start`` and ``close``.
    """

    _active: "Simulation | None" = None

    def __init__(
        self,
        scenario: "Scenario",
        period: str,
        *,
        step_length: float = 1.0,
        seed: int = 0,
        extra_args: Sequence[str] = (),
        demand_files: Sequence[Path] | None = None,
    ) -> None:
        """``demand_files`` replaces the period's route and additional files (the closed-loop
        evaluation writes its own per run); the period still sets the begin and end times."""
        if not step_length > 0:
            raise ValueError(f"step_length must be positive, got {step_length}")
        self.scenario = scenario
        self.period = period
        # Resolving these now makes a misspelled period fail before SUMO starts.
        self.begin_time = float(scenario.begin_time(period))
        self.end_time = float(scenario.end_time(period))
        self.demand_files: list[Path] = [Path(p) for p in (scenario.demand_files(period) if demand_files is None else demand_files)]
        self.network: RoadNetwork = scenario.network
        self.step_length = float(step_length)
        self.seed = int(seed)
        self.extra_args = tuple(extra_args)
        self.next_seq = 1
        # Vehicles added through add_vehicle: id -> time added, and id -> insertion once SUMO inserts it;
        # then id -> TripTimes in arrivals.
        self._tracked: dict[str, float] = {}
        self._inserted: dict[str, float] = {}
        self.arrivals: dict[str, TripTimes] = {}
        self._started = False
        self._route_cache: dict[str, _RouteEntry] = {}
        self._vehicles = _VehicleTally(self.network.num_edges)
        self._edges = _EdgeReader(self.network)
        self._signals = _SignalReader(self.network)
        self._stepped_since_load = False

    # ---- lifecycle ---------------------------------------------------------------------------

    def sumo_args(self, seed: int | None = None) -> list[str]:
        """SUMO command-line options (without the binary) for this scenario and period."""
        routes = [str(p) for p in self.demand_files if not p.name.endswith(".add.xml")]
        additionals = [str(p) for p in self.demand_files if p.name.endswith(".add.xml")]
        args = [
            "--net-file", str(self.scenario.net_file),
            "--begin", repr(self.begin_time),
            "--end", repr(self.end_time),
            "--step-length", repr(self.step_length),
            "--seed", str(self.seed if seed is None else seed),
            "--no-step-log", "true",
            "--no-warnings", "true",
            "--duration-log.disable", "true",
        ]  # fmt: skip
        if routes:
            args += ["--route-files", ",".join(routes)]
        if additionals:
            args += ["--additional-files", ",".join(additionals)]
        return args + list(self.extra_args)

    def start(self) -> None:
        """Start SUMO in this process; RuntimeError when another simulation already runs here."""
        if self._started:
            return
        if Simulation._active is not None or libsumo.simulation.isLoaded():
            raise RuntimeError(
                "a libsumo simulation is already running in this process (libsumo allows one); "
                "close it first, or use reload() to restart it"
            )
        libsumo.start(["sumo", *self.sumo_args()])
        Simulation._active = self
        self._started = True
        self._after_load()

    def reload(self, seed: int | None = None) -> None:
        """Restart the period at its begin time in the same process (episode reset).

        ``seed`` replaces the SUMO seed for this and later reloads. Sequence numbers keep
        growing across reloads, so bus readers never see one go backwards.
        """
        self._require_started()
        if seed is not None:
            self.seed = int(seed)
        libsumo.load(self.sumo_args())
        self._after_load()

    def save_state(self, path: str | Path) -> None:
        """Write SUMO's full state (vehicles, signals, time) so that ``load_state`` can jump back."""
        self._require_started()
        libsumo.simulation.saveState(str(path))

    def load_state(self, path: str | Path, *, seed: int | None = None) -> None:
        """Jump back to a saved state in the same process: an episode reset without the warm-up.

        SUMO reloads the scenario from the state with its random generators seeded by ``seed``
        (default: this simulation's seed), so a state and a seed always go on the same way.
        Loading the state into the running simulation (``simulation.loadState``) would leave the
        generators where the last run left them, even with ``--save-state.rng``.
        """
        self._require_started()
        libsumo.load([*self.sumo_args(seed), "--load-state", str(path)])
        self._after_load()

    def add_vehicle(self, vehicle_id: str, edge_ids: Sequence[str], *, type_id: str | None = None) -> None:
        """Insert a vehicle now that drives exactly ``edge_ids``; its ``TripTimes`` land in ``arrivals``.

        ``type_id`` defaults to the scenario's vehicle-type distribution, so routed vehicles
        drive like the background traffic.
        """
        self._require_started()
        route_id = f"route.{vehicle_id}"
        libsumo.route.add(route_id, list(edge_ids))
        libsumo.vehicle.add(
            vehicle_id,
            route_id,
            typeID=type_id or load_lust_profile().vtype_distribution_id,
            depart="now",
            departLane="best",
            departSpeed="max",
        )
        self._tracked[vehicle_id] = float(libsumo.simulation.getTime())

    def close(self) -> None:
        """Stop SUMO; the process may then start another Simulation."""
        if not self._started:
            return
        try:
            libsumo.close()
        finally:
            self._started = False
            if Simulation._active is self:
                Simulation._active = None
            self._route_cache.clear()

    def __enter__(self) -> "Simulation":
        self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def _require_started(self) -> None:
        if not self._started:
            raise RuntimeError("the simulation is not running; call start() or use it as a context manager")

    def _after_load(self) -> None:
        # Subscriptions and traffic-light programs belong to one load, so renew them each time;
        # subscribing also refreshes the results, which libsumo would otherwise keep from the
        # previous load until the first step.
        self._route_cache.clear()
        # A load discards every vehicle, so arrivals of the previous run no longer apply.
        self._tracked.clear()
        self._inserted.clear()
        self.arrivals = {}
        self._vehicles = _VehicleTally(self.network.num_edges)
        self._stepped_since_load = False
        self._edges.load()
        self._signals.load()
        self._subscribe_vehicles(libsumo.vehicle.getIDList())

    def refresh_edges(self) -> None:
        """Re-read every edge; call after changing a speed limit or closing a lane through libsumo."""
        self._require_started()
        self._edges.load()

    def refresh_signal_programs(self) -> None:
        """Re-read traffic-light programs; call after changing a program through libsumo."""
        self._require_started()
        self._signals.refresh_programs()

    def _subscribe_vehicles(self, vehicle_ids: Sequence[str]) -> None:
        for vehicle_id in vehicle_ids:
            libsumo.vehicle.subscribe(vehicle_id, VEHICLE_VARIABLES)
            self._route_cache.pop(_EMBEDDED_ROUTE_PREFIX + vehicle_id, None)
            self._vehicles.departed.add(vehicle_id)

    # ---- stepping ----------------------------------------------------------------------------

    @property
    def sim_time(self) -> float:
        self._require_started()
        return float(libsumo.simulation.getTime())

    @property
    def finished(self) -> bool:
        """True once the period's end time is reached."""
        return self.sim_time >= self.end_time - 1e-9

    def step(self, seconds: float = 1.0) -> None:
        """Advance ``seconds`` of simulated time, a whole number of steps."""
        self._require_started()
        steps = round(seconds / self.step_length)
        if steps < 1 or abs(steps * self.step_length - seconds) > 1e-6:
            raise ValueError(f"cannot step {seconds} s: it must be a positive multiple of the step length {self.step_length} s")
        for _ in range(steps):
            libsumo.simulationStep()
            self._stepped_since_load = True
            # Vehicle subscriptions are per vehicle, so each departure must be caught the step it happens.
            departed = libsumo.simulation.getDepartedIDList()
            if departed:
                self._subscribe_vehicles(departed)
            if self._tracked:
                self._record_trips(departed)

    @property
    def tracked_vehicles(self) -> int:
        """Vehicles added through ``add_vehicle`` that have not arrived yet."""
        return len(self._tracked)

    def _record_trips(self, departed: Sequence[str]) -> None:
        # getTime() has already moved on to the next step; tripinfo stamps departures and
        # arrivals with the time of the step in which they happened.
        step_time = float(libsumo.simulation.getTime()) - self.step_length
        for vehicle_id in departed:
            if vehicle_id in self._tracked:
                self._inserted[vehicle_id] = step_time
        for vehicle_id in libsumo.simulation.getArrivedIDList():
            requested = self._tracked.pop(vehicle_id, None)
            if requested is not None:
                departed_s = self._inserted.pop(vehicle_id, requested)
                self.arrivals[vehicle_id] = TripTimes(requested, departed_s, step_time)

    # ---- reading state -------------------------------------------------------------------------

    def read_snapshot(self) -> Snapshot:
        """The live state of every edge after the last step; each call takes the next seq."""
        self._require_started()
        now = float(libsumo.simulation.getTime())
        future_usage, occupied = self._read_vehicles()
        edge_values = self._edges.read(occupied)
        signals = self._signals.read(now)
        snapshot = Snapshot(
            seq=self.next_seq,
            sim_time=now,
            wall_time=time.time(),
            fingerprint=self.network.fingerprint,
            occupancy=np.clip(edge_values[:, 0], 0.0, 1.0),
            vehicle_count=edge_values[:, 1],
            mean_speed=edge_values[:, 2],
            travel_time=edge_values[:, 3],
            future_usage=future_usage,
            **signals,
        )
        self.next_seq += 1
        return snapshot

    def _route_entry(self, route_id: str, vehicle_id: str) -> _RouteEntry:
        entry = self._route_cache.get(route_id)
        if entry is None:
            index = self.network.edge_index
            edges = np.array([index.get(e, -1) for e in libsumo.vehicle.getRoute(vehicle_id)], dtype=np.int64)
            reversed_first = np.unique(edges[::-1], return_index=True)[1]
            keep = len(edges) - 1 - reversed_first
            last = np.full(len(edges), -1, dtype=np.int64)
            last[keep] = edges[keep]
            entry = _RouteEntry(edges=edges, last_occurrence=last)
            self._route_cache[route_id] = entry
        return entry

    def _vehicle_routes(self) -> dict[str, tuple[str, int]]:
        """Route id and route index of every running vehicle."""
        if not self._stepped_since_load:
            # libsumo keeps the previous load's vehicle results until the first step, so ask
            # directly (before the first step there are no or very few running vehicles).
            return {v: (libsumo.vehicle.getRouteID(v), libsumo.vehicle.getRouteIndex(v)) for v in libsumo.vehicle.getIDList()}
        route_var, index_var = VEHICLE_VARIABLES
        return {v: (r[route_var], r[index_var]) for v, r in libsumo.vehicle.getAllSubscriptionResults().items()}

    def future_usage_of(self, vehicle_ids: Container[str]) -> np.ndarray:
        """(E,) int32 ``future_usage`` counting only the running vehicles in ``vehicle_ids``: what a
        node that knows only the routes it gave out would see (call after ``read_snapshot``)."""
        usage = np.zeros(self.network.num_edges, dtype=np.int32)
        for vehicle_id, (route_id, route_index) in self._vehicle_routes().items():
            if vehicle_id in vehicle_ids:
                # As the snapshot counts: each edge still ahead of the vehicle once (not the current one).
                ahead = self._route_entry(route_id, vehicle_id).last_occurrence[route_index + 1 :]
                usage[ahead[ahead >= 0]] += 1
        return usage

    def _read_vehicles(self) -> tuple[np.ndarray, np.ndarray]:
        """Future usage per edge, and which edges may hold a vehicle or a vehicle's tail."""
        tally = self._vehicles
        for vehicle_id, (route_id, route_index) in self._vehicle_routes().items():
            tally.see(vehicle_id, route_id, route_index, self._route_entry)
        tally.finish()
        if len(self._route_cache) > 2 * len(tally.state) + 64:
            # Keep only routes in use, so the cache cannot grow over a long run.
            in_use = {route_id for route_id, _, _ in tally.state.values()}
            self._route_cache = {r: e for r, e in self._route_cache.items() if r in in_use}
        return tally.future.copy(), tally.under > 0
