"""The static road network: junctions (nodes) and directed roads (edges), from a SUMO ``.net.xml``.

Loaded with sumolib, no libsumo; ids are SUMO's and array indices follow the sorted ids, so the same
net always gives the same indices. An edge is *curved* when its summed heading change exceeds
``CURVE_TURN_DEG`` or its sinuosity ``CURVE_SINUOSITY``, and *complex* when its end junction is in a
roundabout or has ``COMPLEX_MIN_LEGS`` legs. Allowed turns are CSR arrays: the next edges of ``a``
are ``conn_to[conn_indptr[a]:conn_indptr[a + 1]]`` (passenger connections; for nets built by hand,
:func:`default_connections`: no U-turns). ``junction_crossing_s`` holds the free-flow seconds on the
internal lanes of the junction at each edge's end. Connections and crossing times are part of the
fingerprint.
Design notes: docs/architecture.md#models-network
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from models.errors import NetworkError, RouteQueryError, UnknownJunctionError

ROAD_STRAIGHT, ROAD_CURVED = 0, 1
JUNCTION_SIMPLE, JUNCTION_COMPLEX = 0, 1

CURVE_TURN_DEG = 30.0
CURVE_SINUOSITY = 1.05
COMPLEX_MIN_LEGS = 5
_MIN_SEGMENT_M = 1.0


def classify_road_type(shape: np.ndarray) -> int:
    """Straight or curved, from an (n, 2) polyline, by the rule in docs/architecture.md#models-network."""
    if len(shape) < 3:
        return ROAD_STRAIGHT
    seg = np.diff(shape, axis=0)
    seg_len = np.hypot(seg[:, 0], seg[:, 1])
    polyline = float(seg_len.sum())
    chord = float(np.hypot(*(shape[-1] - shape[0])))
    if chord > 0 and polyline / chord > CURVE_SINUOSITY:
        return ROAD_CURVED
    seg = seg[seg_len >= _MIN_SEGMENT_M]
    if len(seg) < 2:
        return ROAD_STRAIGHT
    heading = np.arctan2(seg[:, 1], seg[:, 0])
    turn = np.angle(np.exp(1j * np.diff(heading)))
    return ROAD_CURVED if math.degrees(float(np.abs(turn).sum())) > CURVE_TURN_DEG else ROAD_STRAIGHT


def connections_csr(num_edges: int, from_edges: np.ndarray, to_edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(conn_indptr, conn_to) of the transitions from_edges[i] → to_edges[i]: rows sorted, duplicates merged."""
    from_edges = np.asarray(from_edges, dtype=np.int64).reshape(-1)
    to_edges = np.asarray(to_edges, dtype=np.int64).reshape(-1)
    if from_edges.shape != to_edges.shape:
        raise NetworkError(
            f"connections need as many from-edges as to-edges, got {from_edges.size} and {to_edges.size}"
        )
    named = np.concatenate([from_edges, to_edges])
    if named.size and (named.min() < 0 or named.max() >= num_edges):
        raise NetworkError(f"connections name edge indices outside 0..{num_edges - 1}")
    keys = np.unique(from_edges * num_edges + to_edges)
    indptr = np.searchsorted(keys // max(num_edges, 1), np.arange(num_edges + 1)).astype(np.int32)
    return indptr, (keys % max(num_edges, 1)).astype(np.int32)


def default_connections(edge_from: np.ndarray, edge_to: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The turns assumed when a net gives none: every edge leaving the end junction, except
    those going straight back to the start junction (U-turns). As (conn_indptr, conn_to)."""
    edge_from = np.asarray(edge_from, dtype=np.int64)
    edge_to = np.asarray(edge_to, dtype=np.int64)
    num_edges = edge_from.size
    num_junctions = int(max(edge_from.max(initial=-1), edge_to.max(initial=-1))) + 1
    leaving = np.argsort(edge_from, kind="stable")
    leaving_start = np.searchsorted(edge_from[leaving], np.arange(num_junctions + 1))
    first = leaving_start[edge_to]
    counts = leaving_start[edge_to + 1] - first
    from_edges = np.repeat(np.arange(num_edges), counts)
    # Position within each edge's run of successors, then offset into `leaving`.
    within = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    to_edges = leaving[np.repeat(first, counts) + within]
    u_turn = edge_to[to_edges] == edge_from[from_edges]
    return connections_csr(num_edges, from_edges[~u_turn], to_edges[~u_turn])


def _checked_connections(
    indptr: np.ndarray, to: np.ndarray, edge_from: np.ndarray, edge_to: np.ndarray, edge_ids: tuple[str, ...]
) -> tuple[np.ndarray, np.ndarray]:
    """Validated int32 copies of given connection arrays; NetworkError says what is wrong."""
    num_edges = len(edge_ids)
    indptr = np.array(indptr, dtype=np.int64).reshape(-1)
    to = np.array(to, dtype=np.int64).reshape(-1)
    if indptr.size != num_edges + 1 or indptr[0] != 0 or indptr[-1] != to.size or np.any(np.diff(indptr) < 0):
        raise NetworkError(
            f"conn_indptr must be {num_edges + 1} non-decreasing offsets from 0 to len(conn_to)={to.size}; "
            "build the arrays with connections_csr"
        )
    if to.size and (to.min() < 0 or to.max() >= num_edges):
        raise NetworkError(f"conn_to has edge indices outside 0..{num_edges - 1}")
    owner = np.repeat(np.arange(num_edges), np.diff(indptr))
    keys = owner * num_edges + to
    if np.any(np.diff(keys) <= 0):
        raise NetworkError("conn_to must be sorted and unique within each edge's slice; build it with connections_csr")
    broken = np.flatnonzero(edge_to[owner] != edge_from[to])
    if broken.size:
        a, b = int(owner[broken[0]]), int(to[broken[0]])
        raise NetworkError(
            f"connection from edge {edge_ids[a]!r} to edge {edge_ids[b]!r} joins roads that do not meet: "
            "a turn must go from an edge to one leaving that edge's end junction"
        )
    return indptr.astype(np.int32), to.astype(np.int32)


def _passenger_connection(connection) -> bool:
    """Whether a passenger car may use a sumolib connection (the rule of sumolib's getReachable)."""
    return (
        connection.allows("passenger")
        and connection.getFromLane().allows("passenger")
        and connection.getToLane().allows("passenger")
    )


_MAX_INTERNAL_LANES = 4
"""Internal lanes followed per connection: SUMO splits a turn that waits inside the junction in two."""


def _internal_lane_seconds(net, connection) -> float:
    """Free-flow seconds along a sumolib connection's chain of internal lanes (0 without one)."""
    seconds = 0.0
    via = connection.getViaLaneID()
    for _ in range(_MAX_INTERNAL_LANES):
        if not via:
            break
        lane = net.getLane(via)
        seconds += lane.getLength() / max(lane.getSpeed(), 0.1)
        via = next((c.getViaLaneID() for c in lane.getOutgoing() if c.getViaLaneID()), "")
    return seconds


def _checked_crossing(values: np.ndarray | None, num_edges: int) -> np.ndarray:
    if values is None:
        crossing = np.zeros(num_edges, dtype=np.float64)
    else:
        crossing = np.array(values, dtype=np.float64)
        if crossing.shape != (num_edges,):
            raise NetworkError(f"junction_crossing_s must hold one value per edge ({num_edges}), got shape {crossing.shape}")
        if not (np.isfinite(crossing).all() and (crossing >= 0).all()):
            raise NetworkError("junction_crossing_s must be finite, non-negative seconds")
    crossing.setflags(write=False)
    return crossing


@dataclass(frozen=True, eq=False)
class RoadNetwork:
    """Arrays over junctions (N) and directed edges (E); index i of every edge array is edge i.
    The allowed edge-to-edge turns (C of them) are CSR arrays over edges (module docstring)."""

    junction_ids: tuple[str, ...]
    junction_xy: np.ndarray  # (N, 2) float64, metres in the net's frame
    roundabout_junction: np.ndarray  # (N,) bool
    edge_ids: tuple[str, ...]
    edge_from: np.ndarray  # (E,) int32 junction index
    edge_to: np.ndarray  # (E,) int32 junction index
    lanes: np.ndarray  # (E,) int16
    length: np.ndarray  # (E,) float64 metres
    speed_limit: np.ndarray  # (E,) float64 m/s
    road_type: np.ndarray  # (E,) int8, ROAD_STRAIGHT or ROAD_CURVED
    complexity: np.ndarray  # (E,) int8, JUNCTION_SIMPLE or JUNCTION_COMPLEX
    signalised: np.ndarray  # (E,) bool
    tls_id: tuple[str, ...]  # "" where not signalised
    tls_link_index: np.ndarray  # (E,) int32, -1 where not signalised
    edge_shapes: tuple[np.ndarray, ...]  # (n_i, 2) float64 polylines
    proj_parameter: str = ""
    net_offset: tuple[float, float] = (0.0, 0.0)
    source: str = field(default="", compare=False)
    # Allowed edge-to-edge transitions (module docstring). None for both: default_connections.
    conn_indptr: np.ndarray | None = None  # (E + 1,) int32
    conn_to: np.ndarray | None = None  # (C,) int32, sorted and unique within each edge's slice
    # Free-flow seconds through the junction at each edge's end (module docstring). None: zeros.
    junction_crossing_s: np.ndarray | None = None  # (E,) float64

    def __post_init__(self) -> None:
        if (self.conn_indptr is None) != (self.conn_to is None):
            raise NetworkError("give both conn_indptr and conn_to, or neither (for the default turns)")
        if self.conn_indptr is None:
            indptr, to = default_connections(self.edge_from, self.edge_to)
        else:
            indptr, to = _checked_connections(
                self.conn_indptr, self.conn_to, self.edge_from, self.edge_to, self.edge_ids
            )
        indptr.setflags(write=False)
        to.setflags(write=False)
        crossing = _checked_crossing(self.junction_crossing_s, len(self.edge_ids))
        # Frozen dataclass: normalised arrays are stored once, here, before anything can read them.
        object.__setattr__(self, "conn_indptr", indptr)
        object.__setattr__(self, "conn_to", to)
        object.__setattr__(self, "junction_crossing_s", crossing)

    # ---- loading -------------------------------------------------------------------------

    @classmethod
    def from_net_xml(cls, path: str | Path) -> "RoadNetwork":
        """Load a SUMO net; raises NetworkError with the reason when it cannot."""
        import sumolib  # deferred: only loading needs it

        path = Path(path)
        if not path.is_file():
            raise NetworkError(f"net file {path} does not exist")
        try:
            # Internal lanes are read only for the junction crossing times.
            net = sumolib.net.readNet(str(path), withInternal=True, withPrograms=False)
        except Exception as exc:  # sumolib raises bare SAX/IO errors
            raise NetworkError(f"cannot read net file {path}: {exc}") from exc

        edges = sorted(
            (e for e in net.getEdges(withInternal=False) if e.getFunction() == "" and e.allows("passenger")),
            key=lambda e: e.getID(),
        )
        if not edges:
            raise NetworkError(f"net file {path} has no drivable roads")
        node_ids = sorted({e.getFromNode().getID() for e in edges} | {e.getToNode().getID() for e in edges})
        node_index = {nid: i for i, nid in enumerate(node_ids)}
        junction_xy = np.array([net.getNode(nid).getCoord()[:2] for nid in node_ids], dtype=np.float64)

        roundabout_nodes = {nid for r in net.getRoundabouts() for nid in r.getNodes()}
        roundabout = np.array([nid in roundabout_nodes for nid in node_ids], dtype=bool)
        legs: dict[str, set[str]] = {nid: set() for nid in node_ids}
        for e in edges:
            a, b = e.getFromNode().getID(), e.getToNode().getID()
            if a != b:
                legs[a].add(b)
                legs[b].add(a)

        n = len(edges)
        tls_ids: list[str] = []
        tls_index = np.full(n, -1, dtype=np.int32)
        shapes: list[np.ndarray] = []
        for i, e in enumerate(edges):
            shapes.append(np.asarray([p[:2] for p in e.getShape()], dtype=np.float64))
            tls, link = "", -1
            for conns in e.getOutgoing().values():
                for c in conns:
                    if c.getTLSID():
                        tls, link = c.getTLSID(), c.getTLLinkIndex()
                        break
                if tls:
                    break
            tls_ids.append(tls)
            tls_index[i] = link

        edge_position = {e.getID(): i for i, e in enumerate(edges)}
        turn_from: list[int] = []
        turn_to: list[int] = []
        crossing = np.zeros(n, dtype=np.float64)
        for i, e in enumerate(edges):
            crossings: list[float] = []
            for to_edge, conns in e.getOutgoing().items():
                j = edge_position.get(to_edge.getID())
                usable = [c for c in conns if _passenger_connection(c)]
                if j is not None and usable:
                    turn_from.append(i)
                    turn_to.append(j)
                    crossings += [_internal_lane_seconds(net, c) for c in usable]
            crossing[i] = float(np.mean(crossings)) if crossings else 0.0
        conn_indptr, conn_to = connections_csr(n, np.array(turn_from, np.int64), np.array(turn_to, np.int64))

        to_ids = [e.getToNode().getID() for e in edges]
        location = net._location if hasattr(net, "_location") else {}
        offset = tuple(float(v) for v in location.get("netOffset", "0,0").split(","))
        return cls(
            junction_ids=tuple(node_ids),
            junction_xy=junction_xy,
            roundabout_junction=roundabout,
            edge_ids=tuple(e.getID() for e in edges),
            edge_from=np.array([node_index[e.getFromNode().getID()] for e in edges], dtype=np.int32),
            edge_to=np.array([node_index[t] for t in to_ids], dtype=np.int32),
            lanes=np.array([e.getLaneNumber() for e in edges], dtype=np.int16),
            length=np.array([e.getLength() for e in edges], dtype=np.float64),
            speed_limit=np.array([e.getSpeed() for e in edges], dtype=np.float64),
            road_type=np.array([classify_road_type(s) for s in shapes], dtype=np.int8),
            complexity=np.array(
                [
                    JUNCTION_COMPLEX if (t in roundabout_nodes or len(legs[t]) >= COMPLEX_MIN_LEGS) else JUNCTION_SIMPLE
                    for t in to_ids
                ],
                dtype=np.int8,
            ),
            signalised=tls_index >= 0,
            tls_id=tuple(tls_ids),
            tls_link_index=tls_index,
            edge_shapes=tuple(shapes),
            proj_parameter=str(location.get("projParameter", "!")).strip(),
            net_offset=(offset[0], offset[1]) if len(offset) >= 2 else (0.0, 0.0),
            source=str(path),
            conn_indptr=conn_indptr,
            conn_to=conn_to,
            junction_crossing_s=crossing,
        )

    def with_connections(self, transitions: "np.ndarray | list[tuple[int, int]]") -> "RoadNetwork":
        """A copy of this network whose allowed turns are exactly ``transitions`` ((a, b) edge pairs)."""
        pairs = np.asarray(transitions, dtype=np.int64).reshape(-1, 2)
        indptr, to = connections_csr(self.num_edges, pairs[:, 0], pairs[:, 1])
        return dataclasses.replace(self, conn_indptr=indptr, conn_to=to)

    # ---- sizes and look-ups ----------------------------------------------------------------

    @property
    def num_junctions(self) -> int:
        return len(self.junction_ids)

    @property
    def num_edges(self) -> int:
        return len(self.edge_ids)

    @cached_property
    def junction_index(self) -> dict[str, int]:
        return {jid: i for i, jid in enumerate(self.junction_ids)}

    @cached_property
    def edge_index(self) -> dict[str, int]:
        return {eid: i for i, eid in enumerate(self.edge_ids)}

    def junction(self, junction_id: str) -> int:
        """Index of a junction id; UnknownJunctionError otherwise."""
        try:
            return self.junction_index[junction_id]
        except KeyError:
            raise UnknownJunctionError(junction_id) from None

    @property
    def num_connections(self) -> int:
        return int(self.conn_to.size)

    def successors(self, edge: int) -> np.ndarray:
        """Edges a vehicle may drive next after ``edge`` (sorted, read-only)."""
        return self.conn_to[self.conn_indptr[edge] : self.conn_indptr[edge + 1]]

    def allows_turn(self, from_edge: int, to_edge: int) -> bool:
        """Whether a vehicle may drive ``to_edge`` right after ``from_edge``."""
        successors = self.successors(from_edge)
        at = int(np.searchsorted(successors, to_edge))
        return at < successors.size and int(successors[at]) == to_edge

    def turns_allowed(self, from_edges: np.ndarray, to_edges: np.ndarray) -> np.ndarray:
        """Vectorised ``allows_turn`` over paired arrays of edge indices: a bool array."""
        keys = np.asarray(from_edges, dtype=np.int64) * self.num_edges + np.asarray(to_edges, dtype=np.int64)
        known = self._connection_keys
        if known.size == 0:
            return np.zeros(keys.shape, dtype=bool)
        at = np.minimum(np.searchsorted(known, keys), known.size - 1)
        return known[at] == keys

    @cached_property
    def conn_from(self) -> np.ndarray:
        """(C,) int32: the edge each allowed transition leaves, aligned with ``conn_to``."""
        return np.repeat(np.arange(self.num_edges, dtype=np.int32), np.diff(self.conn_indptr))

    @cached_property
    def _connection_keys(self) -> np.ndarray:
        # Row-major CSR with sorted rows: these keys are sorted, so look-ups are binary searches.
        return self.conn_from.astype(np.int64) * self.num_edges + self.conn_to

    @cached_property
    def free_flow_time(self) -> np.ndarray:
        """Seconds to drive each edge at its speed limit (the paper's ideal time per edge)."""
        return self.length / np.maximum(self.speed_limit, 0.1)

    @cached_property
    def fingerprint(self) -> str:
        """SHA-256 of topology and static attributes, rounded so that float noise cannot move it."""
        h = hashlib.sha256()
        for jid, (x, y) in zip(self.junction_ids, np.round(self.junction_xy, 1)):
            h.update(f"J|{jid}|{x:.1f}|{y:.1f}\n".encode())
        for i, eid in enumerate(self.edge_ids):
            h.update(
                (
                    f"E|{eid}|{self.junction_ids[self.edge_from[i]]}|{self.junction_ids[self.edge_to[i]]}"
                    f"|{int(self.lanes[i])}|{self.length[i]:.1f}|{self.speed_limit[i]:.2f}"
                    f"|{int(self.road_type[i])}|{int(self.complexity[i])}|{int(self.signalised[i])}"
                    f"|{self.junction_crossing_s[i]:.1f}\n"
                ).encode()
            )
        for a, b in zip(self.conn_from.tolist(), self.conn_to.tolist()):
            h.update(f"C|{self.edge_ids[a]}|{self.edge_ids[b]}\n".encode())
        return h.hexdigest()

    # ---- geometry --------------------------------------------------------------------------

    @cached_property
    def _kdtree(self):
        from scipy.spatial import cKDTree

        return cKDTree(self.junction_xy)

    @property
    def is_georeferenced(self) -> bool:
        return self.proj_parameter not in ("", "!")

    @cached_property
    def _proj(self):
        if not self.is_georeferenced:
            raise NetworkError("this network has no geo-reference; give points as {x, y} in metres")
        import pyproj

        return pyproj.Proj(self.proj_parameter)

    def lonlat_to_xy(self, lon: float | np.ndarray, lat: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x, y = self._proj(lon, lat)
        return np.asarray(x) + self.net_offset[0], np.asarray(y) + self.net_offset[1]

    def xy_to_lonlat(self, x: float | np.ndarray, y: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        lon, lat = self._proj(np.asarray(x) - self.net_offset[0], np.asarray(y) - self.net_offset[1], inverse=True)
        return np.asarray(lon), np.asarray(lat)

    def lonlat_point_to_xy(self, lon: float, lat: float) -> tuple[float, float]:
        """One WGS84 point in the net's frame, metres; RouteQueryError when it has no place there.

        The net's projection (a UTM zone, usually) has no answer for points far outside its zone:
        pyproj then returns (inf, inf) rather than raising, so a valid lon/lat from the other side
        of the world must be refused here, before it reaches a nearest-neighbour search.
        """
        if not (-180.0 <= lon <= 180.0 and -90.0 <= lat <= 90.0):
            raise RouteQueryError(f"({lon}, {lat}) is not a valid lon/lat pair: lon must be in [-180, 180], lat in [-90, 90]")
        x, y = (float(v) for v in self.lonlat_to_xy(lon, lat))
        if not (math.isfinite(x) and math.isfinite(y)):
            raise RouteQueryError(f"the point (lon {lon}, lat {lat}) is too far from this network for its map projection to place it; give a point near the network")
        return x, y

    def snap_xy(self, x: float, y: float) -> tuple[int, float]:
        """Nearest junction to a point in the net's frame: (junction index, distance in metres)."""
        if not (math.isfinite(x) and math.isfinite(y)):
            raise RouteQueryError(f"point ({x}, {y}) is not finite")
        dist, idx = self._kdtree.query([x, y])
        return int(idx), float(dist)

    def snap_lonlat(self, lon: float, lat: float) -> tuple[int, float]:
        """Nearest junction to a WGS84 point: (junction index, distance in metres)."""
        return self.snap_xy(*self.lonlat_point_to_xy(lon, lat))

    def bounds(self) -> tuple[float, float, float, float]:
        lo, hi = self.junction_xy.min(axis=0), self.junction_xy.max(axis=0)
        return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])

    def summary(self) -> dict[str, object]:
        """Counts used by scenario.json and GET /v1/network."""
        return {
            "junctions": self.num_junctions,
            "edges": self.num_edges,
            "signalised_junctions": int(np.unique(self.edge_to[self.signalised]).size),
            "roundabout_junctions": int(self.roundabout_junction.sum()),
            "lanes": {str(k): int(v) for k, v in zip(*np.unique(self.lanes, return_counts=True))},
            "road_type": {"straight": int((self.road_type == ROAD_STRAIGHT).sum()), "curved": int((self.road_type == ROAD_CURVED).sum())},
            "complexity": {"simple": int((self.complexity == JUNCTION_SIMPLE).sum()), "complex": int((self.complexity == JUNCTION_COMPLEX).sum())},
            "signalised_edges": int(self.signalised.sum()),
            "total_length_m": round(float(self.length.sum()), 1),
        }
