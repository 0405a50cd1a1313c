"""Map matching: which directed edge each position of a trace was driven on.

A hidden Markov model over candidate edges, decoded with Viterbi (after Newson & Krumm, ACM
SIGSPATIAL 2009), so that the answer uses the whole trace instead of the nearest edge alone:

* candidates: the ``max_candidates`` nearest edges within ``search_radius_m`` (a cKDTree of pieces);
* emission (log): ``-0.5 (d / gps_sigma_m)^2 + heading_concentration * (cos(dtheta) - 1)``;
* transition (log): connectivity (same edge, successor, two hops, disconnected) plus
  ``-|route - observed| / transition_scale_m``.

Viterbi runs on samples thinned to about one per ``spacing_m``; every other sample takes the nearer
of its two neighbouring decoded edges. Design notes: docs/architecture.md#models-map-matching
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from models.config_checks import check_numbers
from models.network import RoadNetwork


@dataclass(frozen=True)
class MapMatchingConfig:
    """Hyperparameters of the HMM map matcher."""

    search_radius_m: float = 30.0
    """Edges farther than this from a position are not candidates; a position with none is unmatched."""
    gps_sigma_m: float = 5.0
    """Standard deviation of position error (Newson & Krumm measured 4.07 m for consumer GPS)."""
    heading_concentration: float = 2.0
    """von Mises concentration of the heading term; 2 makes driving against an edge cost 4 log units."""
    successor_log_prob: float = -0.1
    """Log-probability of moving onto an edge that leaves the previous edge's end junction. Near 0:
    following the road is as plausible as staying, so the switch happens where the geometry says,
    and the small cost only breaks ties in favour of staying."""
    two_hop_log_prob: float = -4.0
    """Log-probability of an edge two junctions on (one short edge passed between samples)."""
    disconnected_log_prob: float = -20.0
    """Log-probability of any other change of edge; finite so a gap in the data cannot break decoding."""
    transition_scale_m: float = 5.0
    """Scale (beta) of the route-length term: each metre of route beyond the observed move costs 1/beta."""
    max_candidates: int = 6
    """Candidate edges kept per sample, nearest first."""
    spacing_m: float = 5.0
    """Samples are thinned to about one per this much travel before decoding."""
    min_heading_move_m: float = 3.0
    """The direction of travel counts only when the neighbouring kept samples are this far apart."""
    max_piece_m: float = 10.0
    """Edge polylines are cut into pieces no longer than this for the KD-tree."""
    max_gap_s: float = 5.0
    """A time gap longer than this between consecutive samples starts a new, independent trace."""

    def __post_init__(self) -> None:
        # NaN passes every comparison as False and a 0 divides; either would decode silently wrong.
        checks = (
            ("search_radius_m", lambda v: v > 0, "> 0"),
            ("gps_sigma_m", lambda v: v > 0, "> 0 (it divides the emission term)"),
            ("heading_concentration", lambda v: v >= 0, ">= 0"),
            ("successor_log_prob", lambda v: v <= 0, "<= 0 (a log-probability)"),
            ("two_hop_log_prob", lambda v: v <= 0, "<= 0 (a log-probability)"),
            ("disconnected_log_prob", lambda v: v <= 0, "<= 0 (a log-probability)"),
            ("transition_scale_m", lambda v: v > 0, "> 0 (it divides the route-length term)"),
            ("spacing_m", lambda v: v > 0, "> 0"),
            ("min_heading_move_m", lambda v: v >= 0, ">= 0"),
            ("max_piece_m", lambda v: v > 0, "> 0"),
            ("max_gap_s", lambda v: v > 0, "> 0"),
        )
        check_numbers("MapMatchingConfig", self, checks)
        value = self.max_candidates
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"MapMatchingConfig.max_candidates must be a positive integer, got {value!r}")


@dataclass(eq=False)
class MatchResult:
    """Per-sample edge index (-1 where no road is within the search radius) and distance to it (m)."""

    edge: np.ndarray
    distance: np.ndarray


def chain_breaks(timestamp: np.ndarray, trip: np.ndarray, max_gap_s: float) -> np.ndarray:
    """True where a sample starts a new trace: the first, a new trip, or after a long time gap."""
    n = len(timestamp)
    breaks = np.ones(n, dtype=bool)
    if n > 1:
        breaks[1:] = (np.diff(trip) != 0) | (np.diff(timestamp) > max_gap_s)
    return breaks


def point_segment_distance(
    px: np.ndarray, py: np.ndarray, ax: np.ndarray, ay: np.ndarray, bx: np.ndarray, by: np.ndarray
) -> np.ndarray:
    """Euclidean distance from points p to segments a-b, elementwise (degenerate segments are points)."""
    return _distance_and_along(px, py, ax, ay, bx, by)[0]


class MapMatcher:
    """HMM map matcher over one network; build once (it precomputes the segment index), match many."""

    _cache: "weakref.WeakKeyDictionary[RoadNetwork, dict[MapMatchingConfig, MapMatcher]]" = weakref.WeakKeyDictionary()

    def __init__(self, network: RoadNetwork, config: MapMatchingConfig | None = None) -> None:
        self.network = network
        self.config = config or MapMatchingConfig()
        ax, ay, bx, by, edge, offset, edge_length = [], [], [], [], [], [], []
        for e, shape in enumerate(network.edge_shapes):
            shape = np.asarray(shape, dtype=np.float64)
            if len(shape) < 2:
                continue
            a, b = shape[:-1], shape[1:]
            seg_len = np.hypot(*(b - a).T)
            seg_start = np.concatenate(([0.0], np.cumsum(seg_len)[:-1]))
            pieces = np.maximum(1, np.ceil(seg_len / self.config.max_piece_m)).astype(int)
            # Cut each segment into equal pieces so every piece's half-length bounds the KD-tree slack.
            seg = np.repeat(np.arange(len(a)), pieces)
            first = np.repeat(np.cumsum(pieces) - pieces, pieces)
            k = np.arange(len(seg)) - first
            f0, f1 = k / pieces[seg], (k + 1) / pieces[seg]
            start = a[seg] + (b[seg] - a[seg]) * f0[:, None]
            end = a[seg] + (b[seg] - a[seg]) * f1[:, None]
            ax.append(start[:, 0]); ay.append(start[:, 1]); bx.append(end[:, 0]); by.append(end[:, 1])
            edge.append(np.full(len(seg), e, dtype=np.int32))
            offset.append(seg_start[seg] + seg_len[seg] * f0)
            edge_length.append((e, float(seg_len.sum())))
        self.ax, self.ay = np.concatenate(ax), np.concatenate(ay)
        self.bx, self.by = np.concatenate(bx), np.concatenate(by)
        self.piece_edge = np.concatenate(edge)
        self.piece_offset = np.concatenate(offset)  # metres along the edge where each piece starts
        self.edge_length = np.zeros(network.num_edges)
        for e, length_m in edge_length:
            self.edge_length[e] = length_m
        length = np.hypot(self.bx - self.ax, self.by - self.ay)
        safe = np.where(length > 0, length, 1.0)
        self.ux, self.uy = (self.bx - self.ax) / safe, (self.by - self.ay) / safe
        self.slack = float(length.max()) / 2.0 if len(length) else 0.0
        self.tree = cKDTree(np.column_stack(((self.ax + self.bx) / 2, (self.ay + self.by) / 2)))
        # The turns the network allows, not every edge leaving the junction: a vehicle in the trace
        # drove SUMO's connections, so a forbidden turn (or a U-turn the net leaves out) is no
        # explanation of two consecutive fixes.
        self.two_hop_keys = _two_hop_keys(network.conn_from, network.conn_to, network.num_edges)

    @classmethod
    def for_network(cls, network: RoadNetwork, config: MapMatchingConfig | None = None) -> "MapMatcher":
        """A cached matcher for this network and config (building one indexes every edge)."""
        config = config or MapMatchingConfig()
        per_net = cls._cache.setdefault(network, {})
        if config not in per_net:
            per_net[config] = cls(network, config)
        return per_net[config]

    # ---- candidates ------------------------------------------------------------------------

    def candidates(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Up to K nearest edges within the radius for each point.

        Returns (edge, distance, ux, uy, offset), each (n, K); edge -1 and distance +inf pad missing
        slots; (ux, uy) is the edge's unit direction at its nearest piece and offset the distance
        along the edge of the point's projection onto it.
        """
        cfg = self.config
        n, k = len(x), cfg.max_candidates
        out_edge = np.full((n, k), -1, dtype=np.int32)
        out_dist = np.full((n, k), np.inf)
        out_ux, out_uy, out_offset = np.zeros((n, k)), np.zeros((n, k)), np.zeros((n, k))
        # Sort keys pack (point, edge) above the distance in millimetres; size chunks so they fit 63 bits.
        bits = int(math.ceil(math.log2(cfg.search_radius_m * 1000.0 + 2.0)))
        step = int(max(1, min(20_000, (1 << (62 - bits)) // max(1, self.network.num_edges))))
        for s in range(0, n, step):
            px, py = x[s:s + step], y[s:s + step]
            hits = self.tree.query_ball_point(np.column_stack((px, py)), cfg.search_radius_m + self.slack)
            counts = np.fromiter((len(h) for h in hits), dtype=np.int64, count=len(hits))
            if counts.sum() == 0:
                continue
            point = np.repeat(np.arange(len(hits)), counts)
            piece = np.fromiter((p for h in hits for p in h), dtype=np.int64, count=int(counts.sum()))
            dist, along = _distance_and_along(px[point], py[point], self.ax[piece], self.ay[piece], self.bx[piece], self.by[piece])
            near = dist <= cfg.search_radius_m
            point, piece, dist, along = point[near], piece[near], dist[near], along[near]
            edge = self.piece_edge[piece]
            # Nearest piece per (point, edge), then the K nearest edges per point. One int64 sort
            # key each (distance in millimetres in the low bits) is much faster than lexsort.
            dist_mm = np.round(dist * 1000.0).astype(np.int64)
            order = np.argsort((point * self.network.num_edges + edge) << bits | dist_mm)
            point, piece, dist, edge, along, dist_mm = (a[order] for a in (point, piece, dist, edge, along, dist_mm))
            first = np.ones(len(point), dtype=bool)
            first[1:] = (point[1:] != point[:-1]) | (edge[1:] != edge[:-1])
            point, piece, dist, edge, along, dist_mm = (a[first] for a in (point, piece, dist, edge, along, dist_mm))
            order = np.argsort(point << bits | dist_mm, kind="stable")
            point, piece, dist, edge, along = (a[order] for a in (point, piece, dist, edge, along))
            group_start = np.searchsorted(point, point, side="left")
            rank = np.arange(len(point)) - group_start
            keep = rank < k
            rows, cols = s + point[keep], rank[keep]
            out_edge[rows, cols] = edge[keep]
            out_dist[rows, cols] = dist[keep]
            out_ux[rows, cols] = self.ux[piece[keep]]
            out_uy[rows, cols] = self.uy[piece[keep]]
            out_offset[rows, cols] = self.piece_offset[piece[keep]] + along[keep]
        return out_edge, out_dist, out_ux, out_uy, out_offset

    # ---- decoding --------------------------------------------------------------------------

    def transition_log_prob(
        self,
        prev_edge: np.ndarray,
        next_edge: np.ndarray,
        prev_offset: np.ndarray | None = None,
        next_offset: np.ndarray | None = None,
        observed_m: np.ndarray | None = None,
    ) -> np.ndarray:
        """Log transition probabilities for broadcastable arrays (-1 edges give -inf).

        Without offsets only the connectivity term is returned; with the offsets along the edges of
        both projected points and the observed straight-line move, the route-length term is added.
        """
        cfg = self.config
        prev_edge, next_edge = np.broadcast_arrays(np.asarray(prev_edge), np.asarray(next_edge))
        key = prev_edge.astype(np.int64) * self.network.num_edges + next_edge
        out = np.full(key.shape, cfg.disconnected_log_prob)
        connected = _member(key, self.two_hop_keys)
        out[connected] = cfg.two_hop_log_prob
        successor = self.network.turns_allowed(prev_edge, next_edge) & (prev_edge >= 0) & (next_edge >= 0)
        out[successor] = cfg.successor_log_prob
        same = prev_edge == next_edge
        out[same] = 0.0
        if prev_offset is not None and next_offset is not None and observed_m is not None:
            prev_offset, next_offset, observed_m = np.broadcast_arrays(prev_offset, next_offset, observed_m)
            remaining = self.edge_length[np.maximum(prev_edge, 0)] - prev_offset
            route = np.where(same, next_offset - prev_offset, remaining + next_offset)
            out = out - np.where(same | successor | connected, np.abs(route - observed_m), 0.0) / cfg.transition_scale_m
        out[(prev_edge < 0) | (next_edge < 0)] = -np.inf
        return out

    def match(self, x: np.ndarray, y: np.ndarray, breaks: np.ndarray | None = None) -> MatchResult:
        """Match a trace (x, y in the net's frame, in time order); ``breaks`` marks where new traces start."""
        cfg = self.config
        x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        n = len(x)
        if breaks is None:
            breaks = np.zeros(n, dtype=bool)
        breaks = np.asarray(breaks, dtype=bool).copy()
        if n:
            breaks[0] = True
        cand_edge, cand_dist, cand_ux, cand_uy, cand_offset = self.candidates(x, y)
        has_cand = cand_edge[:, 0] >= 0 if n else np.zeros(0, dtype=bool)
        # A sample with no candidate ends its trace; the next sample with one starts a new trace.
        after_gap = np.zeros(n, dtype=bool)
        if n > 1:
            after_gap[1:] = ~has_cand[:-1]
        breaks |= after_gap
        kept = self._thin(x, y, breaks, has_cand)
        heading_x, heading_y, heading_known = self._headings(x, y, kept, breaks)

        ki = np.flatnonzero(kept)
        cos = heading_x[:, None] * cand_ux[ki] + heading_y[:, None] * cand_uy[ki]
        emission = -0.5 * (cand_dist[ki] / cfg.gps_sigma_m) ** 2
        emission = emission + np.where(heading_known[:, None], cfg.heading_concentration * (cos - 1.0), 0.0)
        emission[cand_edge[ki] < 0] = -np.inf
        ke = cand_edge[ki]
        starts = breaks[ki]
        trans = np.empty((len(ki), cfg.max_candidates, cfg.max_candidates))
        if len(ki) > 1:
            ko = cand_offset[ki]
            moved = np.hypot(np.diff(x[ki]), np.diff(y[ki]))
            trans[1:] = self.transition_log_prob(ke[:-1, :, None], ke[1:, None, :], ko[:-1, :, None], ko[1:, None, :], moved[:, None, None])
        chosen = _viterbi(emission, trans, starts)

        decoded = np.full(n, -1, dtype=np.int32)
        decoded[ki] = ke[np.arange(len(ki)), chosen]
        edge = self._fill_between(decoded, kept, has_cand, breaks, cand_edge, cand_dist)
        distance = np.full(n, np.inf)
        match_slot = cand_edge == edge[:, None]
        found = match_slot.any(axis=1) & (edge >= 0)
        distance[found] = cand_dist[found, match_slot[found].argmax(axis=1)]
        return MatchResult(edge=edge, distance=distance)

    def _thin(self, x: np.ndarray, y: np.ndarray, breaks: np.ndarray, has_cand: np.ndarray) -> np.ndarray:
        """Samples to decode: every trace's first and last, plus about one per ``spacing_m`` travelled."""
        n = len(x)
        step = np.zeros(n)
        if n > 1:
            step[1:] = np.hypot(np.diff(x), np.diff(y))
        step[breaks] = 0.0
        trace = np.cumsum(breaks) - 1
        travelled = np.cumsum(step)
        travelled -= travelled[np.flatnonzero(breaks)][trace]
        bucket = np.floor(travelled / self.config.spacing_m)
        kept = breaks.copy()
        if n > 1:
            kept[1:] |= bucket[1:] != bucket[:-1]
            kept[:-1] |= breaks[1:]  # last sample of each trace
        kept[-1:] = True
        return kept & has_cand

    def _headings(self, x: np.ndarray, y: np.ndarray, kept: np.ndarray, breaks: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Unit direction of travel at each kept sample, from its kept neighbours in the same trace."""
        ki = np.flatnonzero(kept)
        trace = (np.cumsum(breaks) - 1)[ki]
        kx, ky = x[ki], y[ki]
        prev = np.arange(len(ki)) - 1
        nxt = np.arange(len(ki)) + 1
        prev_ok = (prev >= 0) & (trace[np.maximum(prev, 0)] == trace)
        next_ok = (nxt < len(ki)) & (trace[np.minimum(nxt, len(ki) - 1)] == trace)
        px = np.where(prev_ok, kx[np.maximum(prev, 0)], kx)
        py = np.where(prev_ok, ky[np.maximum(prev, 0)], ky)
        nx_ = np.where(next_ok, kx[np.minimum(nxt, len(ki) - 1)], kx)
        ny_ = np.where(next_ok, ky[np.minimum(nxt, len(ki) - 1)], ky)
        dx, dy = nx_ - px, ny_ - py
        move = np.hypot(dx, dy)
        known = move >= self.config.min_heading_move_m
        safe = np.where(known, move, 1.0)
        return np.where(known, dx / safe, 0.0), np.where(known, dy / safe, 0.0), known

    @staticmethod
    def _fill_between(decoded: np.ndarray, kept: np.ndarray, has_cand: np.ndarray, breaks: np.ndarray,
                      cand_edge: np.ndarray, cand_dist: np.ndarray) -> np.ndarray:
        """Give each thinned-out sample the nearer of the decoded edges before and after it."""
        n = len(decoded)
        idx = np.arange(n)
        trace = np.cumsum(breaks) - 1
        last_kept = np.maximum.accumulate(np.where(kept, idx, -1))
        next_kept = np.minimum.accumulate(np.where(kept, idx, n)[::-1])[::-1]
        edge = decoded.copy()
        todo = ~kept & has_cand
        prev_i = last_kept[todo]
        next_i = next_kept[todo]
        rows = np.flatnonzero(todo)
        prev_ok = (prev_i >= 0) & (trace[np.maximum(prev_i, 0)] == trace[rows])
        next_ok = (next_i < n) & (trace[np.minimum(next_i, n - 1)] == trace[rows])
        e_prev = np.where(prev_ok, decoded[np.maximum(prev_i, 0)], -1)
        e_next = np.where(next_ok, decoded[np.minimum(next_i, n - 1)], -1)

        def dist_to(e: np.ndarray) -> np.ndarray:
            hit = cand_edge[rows] == e[:, None]
            return np.where(hit.any(axis=1) & (e >= 0), np.where(hit, cand_dist[rows], np.inf).min(axis=1), np.inf)

        d_prev, d_next = dist_to(e_prev), dist_to(e_next)
        choice = np.where(d_next < d_prev, e_next, e_prev)
        choice = np.where(choice < 0, np.where(e_prev >= 0, e_prev, e_next), choice)
        edge[rows] = choice
        return edge


def _distance_and_along(
    px: np.ndarray, py: np.ndarray, ax: np.ndarray, ay: np.ndarray, bx: np.ndarray, by: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Distance from p to segment a-b and the distance from a of p's projection onto it."""
    dx, dy = bx - ax, by - ay
    length2 = dx * dx + dy * dy
    t = np.where(length2 > 0, ((px - ax) * dx + (py - ay) * dy) / np.where(length2 > 0, length2, 1.0), 0.0)
    t = np.clip(t, 0.0, 1.0)
    return np.hypot(px - (ax + t * dx), py - (ay + t * dy)), t * np.sqrt(length2)


def _viterbi(emission: np.ndarray, transition: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """Most likely candidate slot per step; ``transition[t]`` is (K, K) from step t-1 to t.

    Each ``starts[t]`` begins an independent chain. Plain numpy per step: K is small, so the cost
    is the Python loop, which is why samples are thinned first.
    """
    t_steps, k = emission.shape
    back = np.zeros((t_steps, k), dtype=np.int64)
    chosen = np.zeros(t_steps, dtype=np.int64)
    score = np.full(k, -np.inf)
    chain_start = 0
    for t in range(t_steps):
        if starts[t]:
            if t > 0:
                _backtrack(back, score, chosen, chain_start, t - 1)
            score = emission[t].copy()
            chain_start = t
            continue
        total = score[:, None] + transition[t]
        best = total.argmax(axis=0)
        back[t] = best
        score = total[best, np.arange(k)] + emission[t]
        if not np.isfinite(score).any():
            # Cannot happen with finite transitions, but keep a defined answer if configs make it so.
            score = emission[t].copy()
    if t_steps:
        _backtrack(back, score, chosen, chain_start, t_steps - 1)
    return chosen


def _backtrack(back: np.ndarray, score: np.ndarray, chosen: np.ndarray, start: int, end: int) -> None:
    slot = int(np.argmax(score))
    for t in range(end, start - 1, -1):
        chosen[t] = slot
        slot = int(back[t, slot])


def _member(keys: np.ndarray, sorted_keys: np.ndarray) -> np.ndarray:
    if not len(sorted_keys):
        return np.zeros(keys.shape, dtype=bool)
    pos = np.clip(np.searchsorted(sorted_keys, keys), 0, len(sorted_keys) - 1)
    return sorted_keys[pos] == keys


def _two_hop_keys(succ_from: np.ndarray, succ_to: np.ndarray, num_edges: int) -> np.ndarray:
    from scipy.sparse import csr_matrix

    adj = csr_matrix((np.ones(len(succ_from), dtype=np.int32), (succ_from, succ_to)), shape=(num_edges, num_edges))
    two = (adj @ adj).tocoo()
    return np.unique(two.row.astype(np.int64) * num_edges + two.col)

