"""K candidate paths between two junctions, by current travel time, that really differ.

The DQN chooses among K of them (K=4): the fastest allowed path (exact, even where it loops) and
genuine alternatives (via-edge plateaus on the edge-based graph, then a penalty pass). Edge cost,
summed over a path as its Ta (no junction on its last edge; ``eta_s`` is :func:`timed_route`):

    cost(e) = travel(e) + junction(e),   junction(e) = wait(e) + crossing(e)
    travel(e) = min(travel_time(e), length(e) / QUEUE_DISCHARGE_SPEED_MPS)
    wait(e) = time_to_green(e) at a light not green (MAX_SIGNAL_WAIT_S if never green), else 0
    crossing(e) = RoadNetwork.junction_crossing_s[e]

Design notes: docs/architecture.md#models-paths
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from numbers import Integral

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from models.errors import RouteQueryError, SnapshotMismatchError, UnreachableError
from models.network import RoadNetwork
from models.snapshot import SIGNAL_GREEN, SIGNAL_NONE, Snapshot


# ---- cost model --------------------------------------------------------------------------------


def check_snapshot(network: RoadNetwork, snapshot: Snapshot) -> None:
    """Raise unless the snapshot was taken on this network and its times are usable; once per
    frozen snapshot (where it enters: ``TravelTimeSmoother.update``), every call otherwise."""
    snapshot.derived(("checked", network.fingerprint), lambda: _check_snapshot(network, snapshot))


def _check_snapshot(network: RoadNetwork, snapshot: Snapshot) -> None:
    if snapshot.fingerprint != network.fingerprint:
        raise SnapshotMismatchError(
            f"snapshot {snapshot.seq} was taken on network {snapshot.fingerprint[:12]}…, not on this one "
            f"({network.fingerprint[:12]}…): run the bridge on the same scenario as the router"
        )
    if snapshot.num_edges != network.num_edges:
        raise SnapshotMismatchError(
            f"snapshot {snapshot.seq} has {snapshot.num_edges} edges but the network has {network.num_edges}"
        )
    snapshot.check_values(network.edge_ids)


MAX_SIGNAL_WAIT_S = 3600.0
"""What a signal wait of +inf (a light that never turns green, or whose program is unknown) costs.

An hour is far above any real cycle (120 s is a long urban one), so the search avoids the edge
whenever another route exists, yet finite, so Ta, the rewards and the search's arithmetic stay
finite and an edge behind such a light is still offered when it is the only way."""


def signal_wait(network: RoadNetwork, snapshot: Snapshot) -> np.ndarray:
    """Expected seconds waiting at each edge's end: time_to_green where a signal is not green, else 0.

    A time_to_green of +inf counts as ``MAX_SIGNAL_WAIT_S``; finite values are used as they are.
    """
    waiting = network.signalised & (snapshot.signal_state != SIGNAL_GREEN)
    to_green = snapshot.time_to_green.astype(np.float64)
    to_green = np.where(np.isposinf(to_green), MAX_SIGNAL_WAIT_S, to_green)
    return np.where(waiting, to_green, 0.0)


def wait_for_green(snapshot: Snapshot, edge: int, after_s: float) -> float:
    """Seconds a vehicle reaching ``edge``'s stop line ``after_s`` from the snapshot waits for green.

    The light's green window [time_to_red - green_time, time_to_red) repeats every cycle_time
    (a static program's schedule, as the bridge reads it). A light with no known schedule
    (cycle_time 0) charges its ``signal_wait`` whenever the vehicle arrives; an unsignalised edge
    charges nothing.
    """
    if snapshot.signal_state[edge] == SIGNAL_NONE:
        return 0.0
    cycle = float(snapshot.cycle_time[edge])
    to_green = float(snapshot.time_to_green[edge])
    if math.isinf(to_green):
        return MAX_SIGNAL_WAIT_S
    if cycle <= 0.0:
        return to_green if snapshot.signal_state[edge] != SIGNAL_GREEN else 0.0
    green = float(snapshot.green_time[edge])
    if green >= cycle:
        return 0.0
    start = float(snapshot.time_to_red[edge]) - green
    if after_s < start:
        return start - after_s
    into = (after_s - start) % cycle
    return 0.0 if into < green else cycle - into


def timed_route(
    network: RoadNetwork, snapshot: Snapshot, edges: np.ndarray, run: np.ndarray | None = None, queue: np.ndarray | None = None
) -> tuple[float, list[float]]:
    """(ETA, each edge's share) of a route, walking it in time from the snapshot.

    Each edge takes its run to the stop line (``run``, default ``run_times``); there the vehicle
    waits for the green it reaches (``wait_for_green``, at the time it gets there) and for the queue
    ahead to discharge (``queue``, default ``queue_discharge``), then crosses the junction. The last
    edge's junction is not crossed. Pass ``run`` and ``queue`` to walk several routes of one snapshot.
    """
    run = run_times(network, snapshot) if run is None else run
    queue = queue_discharge(network, snapshot) if queue is None else queue
    crossing = network.junction_crossing_s
    clock = 0.0
    shares: list[float] = []
    last = len(edges) - 1
    for i, e in enumerate(edges.tolist()):
        share = float(run[e])
        if i < last:
            share += wait_for_green(snapshot, e, clock + share) + float(queue[e]) + float(crossing[e])
        clock += share
        shares.append(share)
    return clock, shares


QUEUE_DISCHARGE_SPEED_MPS = 1.0
SIGNALISED_RUN_FACTOR = 1.2
"""A signalised edge's run to its stop line takes at most its free-flow time times this: the
snapshot's travel time there includes standing at red, which the green windows charge instead.
Fitted with ``bench/eta.py`` on the LuST crop (docs/eta.md)."""
QUEUE_HEADWAY_S = 2.0
"""Seconds per vehicle per lane for the queue at a light to discharge (a saturation headway)."""
IDEAL_TIME_CACHE_SIZE = 1024
"""Destinations whose free-flow distance field ``CandidateGenerator.ideal_time`` keeps (E floats each)."""


def edge_travel_times(network: RoadNetwork, snapshot: Snapshot) -> np.ndarray:
    """Seconds to drive each edge now, capped for standing queues (module docstring's travel(e))."""
    return np.minimum(snapshot.travel_time.astype(np.float64), network.length / QUEUE_DISCHARGE_SPEED_MPS)


def run_times(network: RoadNetwork, snapshot: Snapshot) -> np.ndarray:
    """Seconds to each edge's stop line for the ETA walk: its travel time, on a signalised edge at
    most free flow × ``SIGNALISED_RUN_FACTOR`` (the light itself is charged by the walk)."""
    travel = edge_travel_times(network, snapshot)
    return np.where(network.signalised, np.minimum(travel, network.free_flow_time * SIGNALISED_RUN_FACTOR), travel)


def queue_discharge(network: RoadNetwork, snapshot: Snapshot) -> np.ndarray:
    """Seconds for the vehicles on each signalised edge to clear its stop line ahead of a newcomer
    (``QUEUE_HEADWAY_S`` per vehicle per lane); 0 on other edges."""
    per_lane = snapshot.vehicle_count.astype(np.float64) / np.maximum(network.lanes, 1)
    return np.where(network.signalised, QUEUE_HEADWAY_S * per_lane, 0.0)


def junction_costs(network: RoadNetwork, snapshot: Snapshot) -> np.ndarray:
    """Seconds to cross the junction at each edge's end now: the signal wait plus the free-flow
    time on its internal lanes (module docstring's junction(e)). A route's last edge does not pay it."""
    return signal_wait(network, snapshot) + network.junction_crossing_s


def edge_costs(network: RoadNetwork, snapshot: Snapshot) -> np.ndarray:
    """Seconds to drive each edge now and cross the junction at its end (module docstring's model)."""
    check_snapshot(network, snapshot)
    return snapshot.derived(("edge_costs", network.fingerprint), lambda: _read_only(edge_travel_times(network, snapshot) + junction_costs(network, snapshot)))


def _read_only(array: np.ndarray) -> np.ndarray:
    # Arrays kept on a snapshot (Snapshot.derived) are shared by every request that reads them.
    array.setflags(write=False)
    return array


def load_charge(network: RoadNetwork, snapshot: Snapshot, load_charge_s: float) -> np.ndarray:
    """Seconds charged on each edge for the running vehicles whose remaining route includes it
    (``future_usage``): ``load_charge_s`` per vehicle per lane.

    The live travel time shows the vehicles on an edge now, not those on their way to it; when
    the service routes a large share of the traffic, most of those are its own earlier answers,
    and planning on the live state alone sends the next vehicle after them (docs/closed-loop.md).
    """
    if load_charge_s == 0.0:
        return np.zeros(network.num_edges)
    return load_charge_s * snapshot.future_usage.astype(np.float64) / np.maximum(network.lanes, 1)


def free_flow_route_time(network: RoadNetwork, edges: np.ndarray) -> float:
    """A route's ideal time Ti: free-flow seconds on its edges and through the junctions between them."""
    edges = np.asarray(edges)
    return float(network.free_flow_time[edges].sum() + network.junction_crossing_s[edges[:-1]].sum())


def shared_length_fraction(edges_a: np.ndarray, edges_b: np.ndarray, edge_length: np.ndarray) -> float:
    """Length of the edges two paths share, as a fraction of the shorter path's length (0 to 1).

    Measured against the shorter path so that the bound is symmetric and a short path cannot hide
    inside a long one.
    """
    shared = np.intersect1d(edges_a, edges_b)
    shorter = min(float(edge_length[edges_a].sum()), float(edge_length[edges_b].sum()))
    if shorter <= 0.0:
        return 1.0 if shared.size else 0.0
    return float(edge_length[shared].sum()) / shorter


# ---- results and settings -------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class CandidatePath:
    """One drivable path with the times the DQN's reward needs. Arrays are read-only."""

    edges: np.ndarray  # int32 edge indices, in driving order
    junctions: np.ndarray  # int32 junction indices, len(edges) + 1
    length_m: float
    ideal_time: float  # Ti: sum of length / speed limit and the junctions' free-flow crossing
    actual_time: float  # Ta: the searches' cost of the path (travel times, the waits lights show now, crossings)
    signal_wait: float  # the signal-wait part of actual_time
    eta_s: float = math.nan  # the ETA told to a driver: the path walked in time (``timed_route``)
    edge_times: tuple[float, ...] = ()  # each edge's share of eta_s, in driving order

    @property
    def source(self) -> int:
        return int(self.junctions[0])

    @property
    def destination(self) -> int:
        return int(self.junctions[-1])

    def edge_ids(self, network: RoadNetwork) -> list[str]:
        """SUMO ids of the edges, in driving order (what a vehicle's route needs)."""
        return [network.edge_ids[e] for e in self.edges]

    def __eq__(self, other: object) -> bool:
        # By value (the same route with the same times), as a dataclass's own __eq__ would compare
        # the arrays elementwise; Gymnasium's determinism check compares the step info holding one.
        if not isinstance(other, CandidatePath):
            return NotImplemented
        return (
            np.array_equal(self.edges, other.edges)
            and np.array_equal(self.junctions, other.junctions)
            and (self.length_m, self.ideal_time, self.actual_time, self.signal_wait)
            == (other.length_m, other.ideal_time, other.actual_time, other.signal_wait)
        )

    def __hash__(self) -> int:
        return hash((self.edges.tobytes(), self.actual_time))  # the arrays are read-only


@dataclass(frozen=True)
class CandidateSettings:
    """How different and how slow alternatives may be, and how hard to look for them."""

    max_overlap: float = 0.7
    """Largest share of a candidate's length that it may have in common with any other candidate
    (against the shorter of the two). 0.7 lets alternatives share the roads near both ends, as
    routing engines' alternatives do; lower values ask for more distinct and fewer paths."""

    max_stretch: float = 1.0
    """A candidate may take at most (1 + max_stretch) times the fastest path's actual time. 1.0
    keeps alternatives up to twice the fastest: a driver's preferences may outweigh some delay,
    but an alternative much slower than that is not one any driver would pick."""

    max_via_nodes: int = 48
    """Plateaus (distinct via-edge paths) examined per query, cheapest first, before the penalty
    pass takes over. Bounds the Python work per query on large maps. (The name predates the
    edge-based search; via-edges are its via-nodes.)"""

    penalty_factor: float = 1.0
    """Each penalty round makes the edges of the paths found so far (1 + penalty_factor) times
    dearer, so the next Dijkstra avoids them where a reasonable detour exists."""

    max_penalty_rounds: int = 6
    """Dijkstra runs the penalty pass may spend when via-edges gave fewer than K paths."""

    load_charge_s: float = 0.0
    """Seconds added to an edge's cost per lane for each running vehicle still to drive it
    (:func:`load_charge`); 0, the default, plans on the live state alone."""

    def __post_init__(self) -> None:
        if not 0.0 < self.max_overlap <= 1.0:
            raise ValueError(f"max_overlap must be in (0, 1], got {self.max_overlap}")
        if not self.max_stretch >= 0.0:
            raise ValueError(f"max_stretch must be >= 0, got {self.max_stretch}")
        if self.max_via_nodes < 0 or self.max_penalty_rounds < 0:
            raise ValueError("max_via_nodes and max_penalty_rounds must be >= 0")
        if not self.penalty_factor > 0.0:
            raise ValueError(f"penalty_factor must be > 0, got {self.penalty_factor}")
        if not (math.isfinite(self.load_charge_s) and self.load_charge_s >= 0.0):
            raise ValueError(f"load_charge_s must be a finite number of seconds >= 0, got {self.load_charge_s}")


# ---- the generator ------------------------------------------------------------------------------


@dataclass
class _Query:
    """One query's per-edge weights, its seeds on both sides and its forward and backward graphs."""

    weight: np.ndarray  # (E,) q(e): cost, or travel time for the edges into the destination
    departing: np.ndarray  # edges leaving the source: the forward seeds
    arriving: np.ndarray  # edges into the destination: the backward seeds
    forward: csr_matrix = field(repr=False)
    backward: csr_matrix = field(repr=False)


class CandidateGenerator:
    """Candidate paths on one road network; build once, query with any snapshot of that network.

    The constructor builds the edge-based search graph's structure (forward and reversed CSR over
    the allowed turns; docs/architecture.md#models-paths) so that a query only fills in arc weights and runs two
    Dijkstras.
    """

    def __init__(
        self,
        network: RoadNetwork,
        *,
        max_overlap: float = CandidateSettings.max_overlap,
        max_stretch: float = CandidateSettings.max_stretch,
        max_via_nodes: int = CandidateSettings.max_via_nodes,
        penalty_factor: float = CandidateSettings.penalty_factor,
        max_penalty_rounds: int = CandidateSettings.max_penalty_rounds,
        load_charge_s: float = CandidateSettings.load_charge_s,
    ) -> None:
        self.network = network
        self.settings = CandidateSettings(
            max_overlap=max_overlap,
            max_stretch=max_stretch,
            max_via_nodes=max_via_nodes,
            penalty_factor=penalty_factor,
            max_penalty_rounds=max_penalty_rounds,
            load_charge_s=load_charge_s,
        )
        n, e = network.num_junctions, network.num_edges
        self._junctions, self._edges = n, e
        self._turn_from = network.conn_from.astype(np.intp)
        self._fwd_indptr, self._fwd_indices = network.conn_indptr, network.conn_to
        bwd_order = np.lexsort((network.conn_from, network.conn_to))
        self._bwd_head = network.conn_to[bwd_order].astype(np.intp)
        self._bwd_indices = network.conn_from[bwd_order]
        self._bwd_indptr = np.searchsorted(self._bwd_head, np.arange(e + 1)).astype(np.int32)
        self._out_order = np.argsort(network.edge_from, kind="stable").astype(np.int32)
        self._out_start = np.searchsorted(network.edge_from[self._out_order], np.arange(n + 1))
        self._in_order = np.argsort(network.edge_to, kind="stable").astype(np.int32)
        self._in_start = np.searchsorted(network.edge_to[self._in_order], np.arange(n + 1))
        self._length = network.length.astype(np.float64)
        self._length_forward = self._forward(self._length[self._turn_from])
        self._free_flow = network.free_flow_time.astype(np.float64)
        # Arc a→b (searched backwards from the destination) costs b's free flow and crossing a's end junction.
        crossing_tail = network.junction_crossing_s[self._bwd_indices]
        self._free_flow_backward = self._backward(np.maximum(self._free_flow[self._bwd_head] + crossing_tail, 1e-9))
        # Free-flow times never change, so one backward search per destination serves every source.
        self._ideal_times_to = functools.lru_cache(maxsize=IDEAL_TIME_CACHE_SIZE)(self._search_ideal_times_to)

    # ---- public queries ----------------------------------------------------------------------

    def candidates(self, source: int, destination: int, snapshot: Snapshot, k: int = 4) -> list[CandidatePath]:
        """Up to k distinct paths that make only allowed turns, sorted by actual time; [0] is the
        fastest such path.

        Fewer than k come back when the network has no more paths within the overlap and stretch
        bounds. Raises RouteQueryError for bad indices or k, UnreachableError when no path exists.
        """
        source, destination = self._check_pair(source, destination)
        paths = self._candidates(self._departing(source), self._arriving(destination), snapshot, k)
        if paths is None:
            raise self._unreachable(source, destination)
        return paths

    def candidates_between_edges(self, first_edge: int, last_edge: int, snapshot: Snapshot, k: int = 4) -> list[CandidatePath]:
        """``candidates`` for a trip that starts by driving ``first_edge`` and ends on ``last_edge``:
        every path begins and ends with them (a driven trip's alternatives; its start and end are given).

        Raises RouteQueryError for bad indices or k, UnreachableError when ``last_edge`` cannot be reached.
        """
        for name, edge in (("first_edge", first_edge), ("last_edge", last_edge)):
            if isinstance(edge, bool) or not isinstance(edge, Integral) or not 0 <= edge < self._edges:
                raise RouteQueryError(f"{name} must be an edge index in 0..{self._edges - 1}, got {edge!r}")
        if first_edge == last_edge:
            raise RouteQueryError("first_edge and last_edge are the same edge; a trip between them has no route to choose")
        paths = self._candidates(np.array([first_edge], np.int32), np.array([last_edge], np.int32), snapshot, k)
        if paths is None:
            ids = self.network.edge_ids
            raise UnreachableError(f"no drivable path from edge {ids[first_edge]!r} to edge {ids[last_edge]!r} that makes only allowed turns")
        return paths

    def _candidates(self, departing: np.ndarray, arriving: np.ndarray, snapshot: Snapshot, k: int) -> list[CandidatePath] | None:
        """The search behind both public queries, from the seed edges on either side; None: unreachable."""
        if isinstance(k, bool) or not isinstance(k, Integral) or k < 1:
            raise RouteQueryError(f"k must be a positive whole number of candidate paths, got {k!r}")
        travel, cost = self._times(snapshot)
        query = self._query(departing, arriving, cost, travel)

        dist_s, pred_s = self._search_forward(query.forward, query.departing)
        arrival = dist_s[query.arriving] + query.weight[query.arriving]
        last = int(query.arriving[int(np.argmin(arrival))]) if arrival.size else -1
        if last < 0 or not np.isfinite(dist_s[last]):
            return None
        cost_limit = float(arrival.min()) * (1.0 + self.settings.max_stretch) + 1e-9
        chosen = _Chosen(self.network.length, self.settings.max_overlap, k)
        pred_s_list = pred_s.tolist()
        # The fastest path is exact and always kept, even where turn rules make it loop.
        p0 = _walk_to_root(pred_s_list, last)
        chosen.offer(self._edge_path(p0))

        if k > 1 and self.settings.max_via_nodes > 0:
            # Nothing dearer than the cost limit can be on an acceptable via-path: stop there.
            dist_t, pred_t, _ = dijkstra(
                query.backward, directed=True, indices=query.arriving, return_predecessors=True,
                limit=cost_limit, min_only=True,
            )  # fmt: skip
            self._offer_via_paths(chosen, query.weight, p0, dist_s, pred_s, pred_s_list, dist_t, pred_t, cost_limit)
        if not chosen.full and self.settings.max_penalty_rounds > 0:
            self._offer_penalty_paths(chosen, query, cost_limit)
        arrays = self._per_snapshot(snapshot)
        paths = [self._evaluate(edges, junctions, travel, snapshot, arrays) for edges, junctions in chosen.paths]
        paths.sort(key=lambda p: p.actual_time)
        return paths

    def ideal_time(self, source: int, destination: int) -> float:
        """The request's Ti: least free-flow seconds from ``source`` to ``destination`` over the
        routes SUMO allows (length / speed limit and the junctions' free-flow crossing; no signal wait).

        Raises RouteQueryError for bad indices, UnreachableError when no path exists.
        """
        source, destination = self._check_pair(source, destination)
        to_destination = self._ideal_times_to(destination)
        departing = self._departing(source)
        best = float((self._free_flow[departing] + to_destination[departing]).min()) if departing.size else math.inf
        if not math.isfinite(best):
            raise self._unreachable(source, destination)
        return best

    def ideal_time_from_edge(self, start_edge: int, destination: int) -> float:
        """``ideal_time`` for a trip that starts by driving ``start_edge`` (a re-plan's start);
        inf when the destination cannot be reached through that edge."""
        if not 0 <= int(start_edge) < self._edges:
            raise RouteQueryError(f"edge index {start_edge} is out of range: the network has {self._edges} edges")
        destination = self._check_junction("destination", destination)
        return float(self._free_flow[start_edge] + self._ideal_times_to(destination)[start_edge])

    def _search_ideal_times_to(self, destination: int) -> np.ndarray:
        """(E,) least free-flow seconds after each edge until ``destination`` (the backward d_t)."""
        arriving = self._arriving(destination)
        if arriving.size == 0:
            return np.full(self._edges, np.inf)
        dist = dijkstra(self._free_flow_backward, directed=True, indices=arriving, min_only=True)
        dist.setflags(write=False)
        return dist

    def fastest_from_edge(self, start_edge: int, destination: int, snapshot: Snapshot) -> CandidatePath:
        """The fastest route that begins by driving ``start_edge`` (a re-plan's start) and then makes
        only allowed turns to ``destination``: the same search and cost model as ``candidates``.

        Raises RouteQueryError for bad indices, UnreachableError when no such route exists.
        """
        if isinstance(start_edge, bool) or not isinstance(start_edge, Integral) or not 0 <= start_edge < self._edges:
            raise RouteQueryError(f"start_edge must be an edge index in 0..{self._edges - 1}, got {start_edge!r}")
        start_edge, destination = int(start_edge), self._check_junction("destination", destination)
        travel, cost = self._times(snapshot)
        net = self.network
        if int(net.edge_to[start_edge]) == destination:
            return self.path_from_edges([start_edge], snapshot)
        query = self._query(np.array([start_edge], np.int32), self._arriving(destination), cost, travel)
        dist, pred = dijkstra(query.forward, directed=True, indices=start_edge, return_predecessors=True)
        arrival = dist[query.arriving] + query.weight[query.arriving]
        arrival[query.arriving == start_edge] = np.inf  # the route continues past the start edge
        if arrival.size == 0 or not np.isfinite(arrival.min()):
            raise UnreachableError(
                f"no drivable path from edge {net.edge_ids[start_edge]!r} to junction {net.junction_ids[destination]!r} "
                "that makes only allowed turns; the destination cannot be reached from where the vehicle is"
            )
        edges, junctions = self._edge_path(_walk_to_root(pred.tolist(), int(query.arriving[int(np.argmin(arrival))])))
        return self._evaluate(edges, junctions, travel, snapshot)

    def shortest_distance(self, source: int, destination: int, snapshot: Snapshot) -> CandidatePath:
        """The shortest path by length that makes only allowed turns (the evaluation baseline),
        with its times in this snapshot."""
        source, destination = self._check_pair(source, destination)
        travel, _ = self._times(snapshot)
        departing, arriving = self._departing(source), self._arriving(destination)
        dist, pred = self._search_forward(self._length_forward, departing)
        arrival = dist[arriving] + self._length[arriving]
        if arrival.size == 0 or not np.isfinite(arrival.min()):
            raise self._unreachable(source, destination)
        edges, junctions = self._edge_path(_walk_to_root(pred.tolist(), int(arriving[int(np.argmin(arrival))])))
        return self._evaluate(edges, junctions, travel, snapshot)

    def path_from_edges(self, edges: Sequence[int], snapshot: Snapshot) -> CandidatePath:
        """Times of a given route (edge indices in driving order) in this snapshot.

        The route must be non-empty, connected, and make only turns the network allows (else
        SUMO could not drive it); it need not be simple, since a driven route may loop.
        """
        network = self.network
        array = np.asarray(edges)
        if array.ndim != 1 or array.size == 0 or not np.issubdtype(array.dtype, np.integer):
            raise RouteQueryError("a route must be a non-empty sequence of edge indices")
        if array.min() < 0 or array.max() >= network.num_edges:
            raise RouteQueryError(
                f"route has edge indices outside 0..{network.num_edges - 1}: "
                f"{array[(array < 0) | (array >= network.num_edges)].tolist()[:5]}"
            )
        array = array.astype(np.int32)
        gaps = np.flatnonzero(network.edge_to[array[:-1]] != network.edge_from[array[1:]])
        if gaps.size:
            i = int(gaps[0])
            raise RouteQueryError(
                f"route is not connected: edge {network.edge_ids[array[i]]!r} (position {i}) ends where "
                f"edge {network.edge_ids[array[i + 1]]!r} does not start"
            )
        forbidden = np.flatnonzero(~network.turns_allowed(array[:-1], array[1:]))
        if forbidden.size:
            i = int(forbidden[0])
            allowed = [network.edge_ids[b] for b in network.successors(int(array[i])).tolist()]
            raise RouteQueryError(
                f"route makes a forbidden turn: the network allows no connection from edge "
                f"{network.edge_ids[array[i]]!r} (position {i}) to edge {network.edge_ids[array[i + 1]]!r}; "
                f"from there a vehicle may only continue on {allowed if allowed else 'no edge (a dead end)'}"
            )
        travel, _ = self._times(snapshot)
        junctions = np.append(network.edge_from[array], network.edge_to[array[-1]])
        return self._evaluate(array, junctions, travel, snapshot)

    # ---- search helpers ---------------------------------------------------------------------

    def _check_junction(self, name: str, value: int) -> int:
        if isinstance(value, bool) or not isinstance(value, Integral):
            raise RouteQueryError(f"{name} must be a junction index (an int; RoadNetwork.junction(id) converts ids), got {value!r}")
        if not 0 <= value < self._junctions:
            raise RouteQueryError(f"{name} junction index {value} is out of range: the network has {self._junctions} junctions")
        return int(value)

    def _check_pair(self, source: int, destination: int) -> tuple[int, int]:
        source = self._check_junction("source", source)
        destination = self._check_junction("destination", destination)
        if source == destination:
            raise RouteQueryError(
                f"source and destination are the same junction ({self.network.junction_ids[source]!r}); "
                "pick two different junctions"
            )
        return int(source), int(destination)

    def _unreachable(self, source: int, destination: int) -> UnreachableError:
        ids = self.network.junction_ids
        return UnreachableError(
            f"no drivable path from junction {ids[source]!r} to junction {ids[destination]!r} that makes only "
            "allowed turns; pick junctions in the same strongly connected part of the network"
        )

    def _departing(self, junction: int) -> np.ndarray:
        return self._out_order[self._out_start[junction] : self._out_start[junction + 1]]

    def _arriving(self, junction: int) -> np.ndarray:
        return self._in_order[self._in_start[junction] : self._in_start[junction + 1]]

    def _query(self, departing: np.ndarray, arriving: np.ndarray, cost: np.ndarray, travel: np.ndarray) -> _Query:
        weight = cost.copy()
        # Arriving at the destination crosses no junction, so its in-edges pay no wait or crossing.
        weight[arriving] = travel[arriving]
        return _Query(
            weight=weight,
            departing=departing,
            arriving=arriving,
            forward=self._forward(weight[self._turn_from]),
            backward=self._backward(weight[self._bwd_head]),
        )

    def _forward(self, arc_weight: np.ndarray) -> csr_matrix:
        return csr_matrix((arc_weight, self._fwd_indices, self._fwd_indptr), shape=(self._edges, self._edges))

    def _backward(self, arc_weight: np.ndarray) -> csr_matrix:
        return csr_matrix((arc_weight, self._bwd_indices, self._bwd_indptr), shape=(self._edges, self._edges))

    @staticmethod
    def _search_forward(graph: csr_matrix, departing: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(d_s, predecessors) of a multi-source Dijkstra from every departing edge at distance 0."""
        if departing.size == 0:
            size = graph.shape[0]
            return np.full(size, np.inf), np.full(size, -9999, dtype=np.int32)
        dist, pred, _ = dijkstra(graph, directed=True, indices=departing, return_predecessors=True, min_only=True)
        return dist, pred

    def _edge_path(self, edges: list[int]) -> tuple[np.ndarray, np.ndarray]:
        """(edges, junctions) of a path given as edge indices."""
        array = np.asarray(edges, dtype=np.int32)
        junctions = np.append(self.network.edge_from[array], self.network.edge_to[array[-1]]).astype(np.int32)
        return array, junctions

    def _offer_via_paths(
        self,
        chosen: "_Chosen",
        weight: np.ndarray,
        p0_list: list[int],
        dist_s: np.ndarray,
        pred_s: np.ndarray,
        pred_s_list: list[int],
        dist_t: np.ndarray,
        pred_t: np.ndarray,
        cost_limit: float,
    ) -> None:
        size = self._edges
        nodes = np.arange(size)
        total = dist_s + weight + dist_t
        has_parent = pred_s >= 0
        has_next = pred_t >= 0
        parent = np.where(has_parent, pred_s, nodes)
        next_hop = np.where(has_next, pred_t, nodes)
        # A plateau arc u→w lies on both trees: w's forward parent is u and u's backward parent is w.
        # Every node of a plateau gives the same s→e→t path, so one per plateau is enough.
        on_plateau = has_parent & (next_hop[parent] == nodes)
        root = _nearest_marked(parent, ~on_plateau)
        p0 = np.asarray(p0_list)
        eligible = (total <= cost_limit) & (root != root[p0[-1]])

        # Exact length shared with the fastest path P0, for every via-edge at once: the head s→e
        # leaves P0 for good after e's nearest P0 ancestor, and the tail e→t joins it at e's first
        # P0 edge. That holds when P0 is also the backward tree's path, which it is barring ties.
        # Both trees have several roots (every departing / arriving edge); one off P0 shares nothing.
        length = self._length
        before = _tree_depth(parent, np.where(has_parent, length[parent], 0.0))  # excludes the edge itself
        after = _tree_depth(next_hop, np.where(has_next, length[next_hop], 0.0))
        if np.array_equal(next_hop[p0[:-1]], p0[1:]) and not has_next[p0[-1]]:
            position = np.full(size, -1, dtype=np.int64)
            position[p0] = np.arange(p0.size)
            on_p0 = position >= 0
            p0_length = float(length[p0].sum())
            leave = _nearest_marked(parent, on_p0)
            join = _nearest_marked(next_hop, on_p0)
            leave_on, join_on = on_p0[leave], on_p0[join]
            shared = np.where(leave_on, before[leave] + length[leave], 0.0) + np.where(
                join_on, p0_length - before[join], 0.0
            )
            via_length = before + length + after
            # Joining P0 at or before the point where the head left it runs part of P0 twice: not simple.
            leave_at = np.where(leave_on, position[leave], -1)
            join_at = np.where(join_on, position[join], p0.size)
            eligible &= (shared <= self.settings.max_overlap * np.minimum(via_length, p0_length) + 1e-9) & (
                join_at > leave_at
            )
        candidates = np.flatnonzero(eligible)
        if candidates.size == 0:
            return
        candidates = candidates[np.argsort(total[candidates], kind="stable")]
        _, first = np.unique(root[candidates], return_index=True)
        via_edges = candidates[np.sort(first)][: self.settings.max_via_nodes]
        pred_t_list = pred_t.tolist()
        for via in via_edges.tolist():
            head = _walk_to_root(pred_s_list, via)
            tail = _walk_to_root(pred_t_list, via)
            tail.reverse()
            path = self._edge_path(head + tail[1:])
            if _is_simple(path[1]):
                chosen.offer(path)
                if chosen.full:
                    return

    def _offer_penalty_paths(self, chosen: "_Chosen", query: _Query, cost_limit: float) -> None:
        factor = np.ones(self._edges)
        growth = 1.0 + self.settings.penalty_factor
        for edges, _ in chosen.paths:
            factor[edges] *= growth
        for _ in range(self.settings.max_penalty_rounds):
            penalised = query.weight * factor
            dist, pred = self._search_forward(self._forward(penalised[self._turn_from]), query.departing)
            arrival = dist[query.arriving] + penalised[query.arriving]
            last = int(query.arriving[int(np.argmin(arrival))])
            edges, junctions = self._edge_path(_walk_to_root(pred.tolist(), last))
            if float(query.weight[edges].sum()) <= cost_limit and _is_simple(junctions):
                chosen.offer((edges, junctions))
                if chosen.full:
                    return
            factor[edges] *= growth

    def _times(self, snapshot: Snapshot) -> tuple[np.ndarray, np.ndarray]:
        """(travel, cost) per edge that the searches and Ta use: the cost model's, plus the
        load charge when ``CandidateSettings.load_charge_s`` is set. Checks the snapshot."""
        check_snapshot(self.network, snapshot)
        return snapshot.derived(("search_times", self.network.fingerprint, self.settings.load_charge_s), lambda: self._compute_times(snapshot))

    def _compute_times(self, snapshot: Snapshot) -> tuple[np.ndarray, np.ndarray]:
        travel = edge_travel_times(self.network, snapshot)
        cost = travel + junction_costs(self.network, snapshot)
        if self.settings.load_charge_s:
            load = load_charge(self.network, snapshot, self.settings.load_charge_s)
            travel, cost = travel + load, cost + load
        return _read_only(travel), _read_only(cost)

    def _per_snapshot(self, snapshot: Snapshot) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(signal wait, run, queue) arrays that every path evaluated on ``snapshot`` reads."""
        net = self.network
        return snapshot.derived(
            ("path_times", net.fingerprint),
            lambda: (_read_only(signal_wait(net, snapshot)), _read_only(run_times(net, snapshot)), _read_only(queue_discharge(net, snapshot))),
        )

    def _evaluate(
        self,
        edges: np.ndarray,
        junctions: np.ndarray,
        travel: np.ndarray,
        snapshot: Snapshot,
        arrays: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    ) -> CandidatePath:
        net = self.network
        wait, run, queue = self._per_snapshot(snapshot) if arrays is None else arrays
        wait_s = float(wait[edges[:-1]].sum())  # the last edge's junction is not crossed
        crossing_s = float(net.junction_crossing_s[edges[:-1]].sum())
        eta_s, shares = timed_route(net, snapshot, edges, run, queue)
        edges = edges.astype(np.int32, copy=True)
        junctions = junctions.astype(np.int32, copy=True)
        edges.setflags(write=False)
        junctions.setflags(write=False)
        return CandidatePath(
            edges=edges,
            junctions=junctions,
            length_m=float(net.length[edges].sum()),
            ideal_time=free_flow_route_time(net, edges),
            actual_time=float(travel[edges].sum()) + wait_s + crossing_s,
            signal_wait=wait_s,
            eta_s=eta_s,
            edge_times=tuple(shares),
        )


def _is_simple(junctions: np.ndarray) -> bool:
    """No junction twice (so no edge twice either)."""
    return np.unique(junctions).size == junctions.size


class _Chosen:
    """The accepted paths of one query, and the distinctness test for new ones."""

    def __init__(self, edge_length: np.ndarray, max_overlap: float, k: int) -> None:
        self.edge_length = edge_length
        self.max_overlap = max_overlap
        self.k = k
        self.paths: list[tuple[np.ndarray, np.ndarray]] = []
        self._masks: list[np.ndarray] = []
        self._lengths: list[float] = []
        self._seen: set[bytes] = set()

    @property
    def full(self) -> bool:
        return len(self.paths) >= self.k

    def offer(self, path: tuple[np.ndarray, np.ndarray]) -> bool:
        edges = path[0]
        signature = edges.tobytes()
        if signature in self._seen:
            return False
        self._seen.add(signature)
        edge_lengths = self.edge_length[edges]
        length = float(edge_lengths.sum())
        for mask, other in zip(self._masks, self._lengths):
            shorter = min(length, other)
            shared = float(edge_lengths[mask[edges]].sum())
            if shared > self.max_overlap * shorter + 1e-9:
                return False
        mask = np.zeros(len(self.edge_length), dtype=bool)
        mask[edges] = True
        self.paths.append(path)
        self._masks.append(mask)
        self._lengths.append(length)
        return True


def _nearest_marked(parent: np.ndarray, marked: np.ndarray) -> np.ndarray:
    """Per junction, the first marked junction on its tree path toward the root (itself included),
    or the root. ``parent`` maps roots to themselves. Pointer jumping: log(depth) numpy steps."""
    pointer = np.where(marked, np.arange(len(parent)), parent)
    while True:
        jumped = pointer[pointer]
        if np.array_equal(jumped, pointer):
            return pointer
        pointer = jumped


def _tree_depth(parent: np.ndarray, step: np.ndarray) -> np.ndarray:
    """Per junction, the sum of ``step`` along its tree path to the root (roots map to themselves
    and have step 0). Pointer doubling: log(depth) numpy steps."""
    depth, pointer = step.copy(), parent.copy()
    while True:
        jumped = pointer[pointer]
        if np.array_equal(jumped, pointer):
            return depth
        depth += depth[pointer]
        pointer = jumped


def _walk_to_root(pred: list[int], end: int) -> list[int]:
    """Edges from a search tree's root to ``end``, in tree order (roots have a negative pred)."""
    path = [end]
    while pred[end] >= 0:
        end = pred[end]
        path.append(end)
    path.reverse()
    return path
