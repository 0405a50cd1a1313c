"""Route planning for one request: choose a model, generate candidates, score them, build the answer.

No I/O on the request path: the caller passes the latest snapshot and the active ``ModelSet``
(immutable, swapped in whole); everything here is safe to call from several threads at once. Model
selection: the active preference bundle whose attribute vector is most similar to the driver's p
(``preference_similarity``; the first on ties) serves if the similarity reaches the threshold,
else the generic bundle (``NoActiveModelError`` when none is active). Scoring runs
``score_incremental`` on a cached ``base_pass`` per model and snapshot (``incremental=False``: the
full ``forward``). Re-plans from ``start_edge``: the exact fastest continuation is one Dijkstra on
the edge-based graph, the alternatives come from the start edge's end junction and turn legally.
Design notes: docs/architecture.md#service-planner
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any, Literal

import numpy as np
import torch

from models.bundle import BundleManifest, LoadedBundle, q_network
from models.errors import BundleError, NoActiveModelError, RouteQueryError, UnreachableError
from models.features import (
    NUM_CANDIDATE_FEATURES,
    NUM_EDGE_FEATURES,
    NUM_NODE_FEATURES,
    FeatureBuilder,
    GraphFeatures,
    candidate_inputs,
)
from models.network import RoadNetwork
from models.paths import CandidateGenerator, CandidatePath, check_snapshot, shared_length_fraction
from models.preferences import PreferenceVector, most_similar, preference_similarity
from models.qnet import BasePass, RouteQNetwork
from models.rewards import RewardWeights, candidate_rewards, route_reward_from_snapshot
from models.snapshot import Snapshot
from service.settings import DEFAULT_SIMILARITY_THRESHOLD, RouteChoice  # one default for the service and direct callers

ROUTE_CHOICES: tuple[RouteChoice, ...] = ("model", "greedy", "fastest", "shortest")

MAX_CACHED_MODELS = 8
"""Base passes kept (one per model ref): the active generic and preference models plus a few
recently replaced versions still finishing requests."""

SMOKE_TEST_PAIRS = 3
"""Routable source/destination pairs the smoke test scores before a bundle goes live."""

SMOKE_TEST_MAX_TRIES = 50
"""Random pairs the smoke test may draw while looking for routable ones."""

SMOKE_TEST_TOLERANCE = 1e-4
"""Largest difference allowed between incremental and full Q-values in the smoke test."""

INCREMENTAL_MIN_EDGES = 1_000
"""Networks with at least this many edges score incrementally; smaller ones run the full pass.
Measured by bench/planner.py: plan p50 2.9 ms incremental vs 2.2 ms full on the 158-edge default
city, 15 ms vs 46 ms on the 5,747-edge LuST map."""


def prefers_incremental(network: RoadNetwork) -> bool:
    """Whether incremental scoring pays off on this network (``INCREMENTAL_MIN_EDGES``)."""
    return network.num_edges >= INCREMENTAL_MIN_EDGES

# Candidates asked of the generator per wanted candidate when re-planning from an edge: some of
# them start with a turn the start edge does not allow (typically the U-turn) and are dropped.
_FROM_EDGE_POOL_FACTOR = 2


# ---- models ---------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ActiveModel:
    """One loaded, live bundle: its manifest, its Q-network in eval mode, and its attribute vector
    h_v (None for a generic bundle without one)."""

    ref: str
    manifest: BundleManifest
    qnet: RouteQNetwork
    preference: PreferenceVector | None
    reward_weights: RewardWeights
    """ω the model was trained with; built once here, since every route request reads it."""

    @property
    def kind(self) -> str:
        return self.manifest.kind

    @classmethod
    def from_bundle(cls, bundle: LoadedBundle) -> "ActiveModel":
        """Build the Q-network of a bundle that ``models.bundle.load_bundle_bytes`` accepted."""
        manifest = bundle.manifest
        qnet = q_network(bundle)
        preference = manifest.preference_vector()
        if manifest.reward_weights.satisfaction > 0 and preference is None and manifest.kind == "generic":
            raise BundleError(
                f"generic bundle {manifest.ref} weighs driver satisfaction ({manifest.reward_weights.satisfaction}) "
                "but has no attribute vector, so its reward cannot be computed for drivers without a preference; "
                "train generic bundles with satisfaction weight 0"
            )
        return cls(ref=manifest.ref, manifest=manifest, qnet=qnet, preference=preference, reward_weights=manifest.weights())


@dataclass(frozen=True)
class ModelSet:
    """The active models of this node. Immutable: the registry watcher builds a new one and swaps
    the reference, so a request sees one consistent set from start to end."""

    generic: ActiveModel | None = None
    preference_models: tuple[ActiveModel, ...] = ()

    def __post_init__(self) -> None:
        for model in self.preference_models:
            if model.preference is None:
                raise BundleError(f"preference bundle {model.ref} has no attribute vector to compare drivers with")
        ids = [m.manifest.id for m in self.preference_models]
        repeated = sorted({i for i in ids if ids.count(i) > 1})
        if repeated:
            raise BundleError(f"more than one active version of {repeated}; activate one version per bundle id")

    @property
    def empty(self) -> bool:
        return self.generic is None and not self.preference_models

    @property
    def models(self) -> tuple[ActiveModel, ...]:
        return ((self.generic,) if self.generic is not None else ()) + self.preference_models

    @classmethod
    def from_bundles(cls, bundles: Sequence[LoadedBundle]) -> "ModelSet":
        """The set of the given active bundles: exactly one generic at most, any number of preference ones."""
        models = [ActiveModel.from_bundle(b) for b in bundles]
        generics = [m for m in models if m.kind == "generic"]
        if len(generics) > 1:
            raise BundleError(
                f"more than one generic bundle is active ({', '.join(m.ref for m in generics)}); keep one active"
            )
        return cls(
            generic=generics[0] if generics else None,
            preference_models=tuple(m for m in models if m.kind == "preference"),
        )

    def replaced(self, model: ActiveModel) -> "ModelSet":
        """A new set with ``model`` active: in the generic slot, or in place of the preference model
        of the same bundle id (appended when there is none). This set is left as it is."""
        if model.kind == "generic":
            return ModelSet(generic=model, preference_models=self.preference_models)
        others = tuple(m for m in self.preference_models if m.manifest.id != model.manifest.id)
        if len(others) == len(self.preference_models):
            return ModelSet(generic=self.generic, preference_models=others + (model,))
        return ModelSet(
            generic=self.generic,
            preference_models=tuple(model if m.manifest.id == model.manifest.id else m for m in self.preference_models),
        )

    def without(self, bundle_id: str) -> "ModelSet":
        """A new set with no active version of ``bundle_id``."""
        generic = self.generic if self.generic is None or self.generic.manifest.id != bundle_id else None
        return ModelSet(generic=generic, preference_models=tuple(m for m in self.preference_models if m.manifest.id != bundle_id))

    def select(self, driver: PreferenceVector | None, threshold: float = DEFAULT_SIMILARITY_THRESHOLD) -> tuple[ActiveModel, float | None]:
        """The model for a driver and its similarity to them (module docstring's rule).

        The similarity is None when the generic model serves: it has no attribute vector to
        compare with.
        """
        if not (isinstance(threshold, (int, float)) and math.isfinite(threshold)):
            raise ValueError(f"similarity threshold must be a finite number, got {threshold!r}")
        if self.empty:
            raise NoActiveModelError("no model bundle is active on this node; upload and activate a generic bundle")
        if driver is not None and self.preference_models:
            vectors = [m.preference for m in self.preference_models]
            best = most_similar(driver, vectors)  # type: ignore[arg-type]
            similarity = preference_similarity(driver, vectors[best])  # type: ignore[arg-type]
            if similarity >= threshold:
                return self.preference_models[best], similarity
        if self.generic is None:
            why = "the driver has no preference vector" if driver is None else f"no preference bundle reaches similarity {threshold}"
            raise NoActiveModelError(f"{why} and no generic bundle is active to fall back to; activate a generic bundle")
        return self.generic, None


# ---- the plan -------------------------------------------------------------------------------


@dataclass(frozen=True)
class RoutePlan:
    """The answer to one route request, in plain JSON-able values (``to_dict``)."""

    edges: list[str]
    """SUMO edge ids of the chosen route, in driving order."""
    junctions: list[str]
    """SUMO junction ids along the route (one more than edges)."""
    geometry: list[tuple[float, float]]
    """The route's polyline: (lon, lat) degrees, or (x, y) metres when ``geometry_crs`` is "xy"."""
    length_m: float
    route_ideal_time_s: float
    """The route's free-flow seconds: at the speed limits, with the junctions' free-flow crossing."""
    request_ideal_time_s: float
    """Ti of the request: the least free-flow seconds from the start to the destination over any
    allowed route (``CandidateGenerator.ideal_time``); the reward's time term compares the route's
    Ta (``CandidatePath.actual_time``) with it, as in training."""
    eta_s: float
    """The ETA: the route walked in time on the snapshot (``models.paths.timed_route``)."""
    edge_times: list[float]
    """Seconds each route edge costs in the snapshot planned on (its share of ``eta_s``; the last
    edge crosses no junction). ``service.replan.eta_degraded`` compares the remaining edges' share
    with the live costs."""
    reward: dict[str, float | None]
    """satisfaction (None without a driver preference), time, flow, total."""
    model: dict[str, Any]
    """id, version, kind, similarity (None for the generic model)."""
    candidates: list[dict[str, Any]]
    """Every scored candidate: edges, q_value, eta_s, route_ideal_time_s, length_m, chosen."""
    snapshot: dict[str, Any]
    """seq, sim_time, age_s, stale."""
    geometry_crs: Literal["lonlat", "xy"] = "lonlat"
    """What ``geometry`` holds: "lonlat" on a geo-referenced network, "xy" metres otherwise."""

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        data["geometry"] = [list(p) for p in self.geometry]
        return data


@dataclass(frozen=True, eq=False)
class _BaseEntry:
    """A model's base pass on one snapshot, with the edge features it was computed from."""

    snapshot: Snapshot
    """The snapshot itself, matched by identity: two snapshots of one seq may differ (a planning
    snapshot with the node's own trips as its ``future_usage``, ``service.usage``; a restarted
    bridge counting from 0 again), and holding it keeps its identity unique."""
    qnet: RouteQNetwork
    edge_attr: torch.Tensor
    base: BasePass


class Planner:
    """Plans routes on one road network; build once per node, call ``plan`` from any thread."""

    def __init__(
        self, network: RoadNetwork, *, k: int = 4, incremental: bool = True, choice: RouteChoice = "model", load_charge_s: float = 0.0
    ) -> None:
        """``k``: candidates per request when the request does not say. ``incremental``: score with
        the cached base pass (the service); False runs the full batched ``forward`` per request
        (same Q-values to float precision; benchmarks and checks compare the two). ``choice``:
        how the route is picked among the scored candidates (``Settings.route_choice``).
        ``load_charge_s``: the searches' and Ta's load charge (``Settings.load_charge_s``), for the
        ``model`` and ``greedy`` choices only."""
        if isinstance(k, bool) or not isinstance(k, int) or k < 1:
            raise ValueError(f"k must be a positive number of candidate paths, got {k!r}")
        if choice not in ROUTE_CHOICES:
            raise ValueError(f"route choice must be one of {', '.join(ROUTE_CHOICES)}, got {choice!r}")
        self.network = network
        self.choice = choice
        self.k = k
        self.incremental = incremental
        self.generator = CandidateGenerator(network, load_charge_s=load_charge_s if choice in ("model", "greedy") else 0.0)
        self.features = FeatureBuilder(network)
        self._cache: OrderedDict[str, _BaseEntry] = OrderedDict()
        self._lock = threading.Lock()

    # ---- public ---------------------------------------------------------------------------

    def plan(
        self,
        source: int,
        destination: int,
        snapshot: Snapshot,
        models: ModelSet,
        *,
        driver: PreferenceVector | None = None,
        k: int | None = None,
        start_edge: int | None = None,
        threshold: float = DEFAULT_SIMILARITY_THRESHOLD,
        stale: bool = False,
    ) -> RoutePlan:
        """The best of up to k candidate routes from ``source`` to ``destination`` (junction indices).

        With ``start_edge`` (an edge index: the vehicle's current edge) the route begins with that
        edge; ``source`` must then be its start or end junction. ``stale`` is the caller's verdict
        on the snapshot's freshness, reported back unchanged.

        Raises RouteQueryError (bad indices, same junction, bad k), UnreachableError,
        NoActiveModelError, SnapshotMismatchError.
        """
        k = self.k if k is None else k
        model, similarity = models.select(driver, threshold)
        check_snapshot(self.network, snapshot)
        if start_edge is None:
            paths = self.generator.candidates(source, destination, snapshot, k)
            ideal_time = self.generator.ideal_time(source, destination)
            if self.choice == "shortest":
                shortest = self.generator.shortest_distance(source, destination, snapshot)
                paths = paths if shortest in paths else [*paths, shortest]
        else:
            paths = self.candidates_from_edge(start_edge, destination, snapshot, k, source=source)
            ideal_time = self.generator.ideal_time_from_edge(start_edge, destination)
        q_values = self.score(model, snapshot, paths, ideal_time)
        chosen = self._choose(q_values, paths, model, snapshot, ideal_time, driver)
        return self._plan_answer(paths, q_values, chosen, ideal_time, snapshot, model, similarity, driver, stale)

    def _choose(
        self, q_values: list[float], paths: list[CandidatePath], model: ActiveModel, snapshot: Snapshot, ideal_time: float, driver: PreferenceVector | None
    ) -> int:
        """Index of the chosen candidate under ``self.choice``."""
        if self.choice == "fastest":
            return int(np.argmin([p.actual_time for p in paths]))
        if self.choice == "shortest":
            return int(np.argmin([p.length_m for p in paths]))
        if self.choice == "greedy":
            totals = candidate_rewards(
                model.reward_weights, self.network, snapshot, paths, ideal_time=ideal_time, preference=self._preference(model, driver)
            )
            return int(np.argmax(totals))
        return int(np.argmax(q_values))

    @staticmethod
    def _preference(model: ActiveModel, driver: PreferenceVector | None) -> PreferenceVector | None:
        # Satisfaction needs a preference: the driver's when known (a generic model weighs it 0,
        # so the total is unchanged), else the model's own attribute vector.
        return driver if driver is not None else (model.preference if model.reward_weights.satisfaction > 0 else None)

    def score(self, model: ActiveModel, snapshot: Snapshot, paths: Sequence[CandidatePath], ideal_time: float) -> list[float]:
        """Q-values of candidate paths that share one source and destination (``plan``'s scoring);
        ``ideal_time`` is the request's Ti (``CandidateGenerator.ideal_time``)."""
        masks, _, candidate_x = self.candidate_inputs(model, snapshot, paths, ideal_time)
        node_x = torch.from_numpy(self.features.node_features(paths[0].source, paths[0].destination))
        with torch.inference_mode():
            if not self.incremental:
                edge_attr = self.features.edge_attr(snapshot)
                graph = GraphFeatures(node_x=node_x, edge_index=self.features.edge_index, edge_attr=edge_attr)
                return model.qnet(graph, masks, candidate_x=candidate_x).tolist()
            edge_attr, base = self._base(model, snapshot, paths[0])
            graph = GraphFeatures(node_x=node_x, edge_index=self.features.edge_index, edge_attr=edge_attr)
            return model.qnet.score_incremental(graph, masks, base, candidate_x=candidate_x).tolist()

    def candidate_inputs(
        self, model: ActiveModel, snapshot: Snapshot, paths: Sequence[CandidatePath], ideal_time: float
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(masks, valid, candidate_x) as ``model`` reads them: immediate rewards under its own weights and h_v."""
        return candidate_inputs(model.reward_weights, self.network, snapshot, paths, ideal_time, len(paths), model.preference)

    def plan_from_edge(
        self,
        start_edge: int,
        destination: int,
        snapshot: Snapshot,
        models: ModelSet,
        *,
        driver: PreferenceVector | None = None,
        k: int | None = None,
        threshold: float = DEFAULT_SIMILARITY_THRESHOLD,
        stale: bool = False,
    ) -> RoutePlan:
        """``plan`` for a re-plan: the route starts on ``start_edge`` (the vehicle's current edge)."""
        self._check_edge(start_edge)
        return self.plan(
            int(self.network.edge_from[start_edge]), destination, snapshot, models,
            driver=driver, k=k, start_edge=start_edge, threshold=threshold, stale=stale,
        )  # fmt: skip

    def candidates_from_edge(
        self, start_edge: int, destination: int, snapshot: Snapshot, k: int, *, source: int | None = None
    ) -> list[CandidatePath]:
        """Up to k routes that begin with ``start_edge`` and then make only allowed turns, sorted
        by actual time (Ta, load charge included); [0] is the cheapest such route (module docstring)."""
        net = self.network
        self._check_edge(start_edge)
        start_edge = int(start_edge)
        begin, end = int(net.edge_from[start_edge]), int(net.edge_to[start_edge])
        if source is not None and source not in (begin, end):
            raise RouteQueryError(
                f"source junction {source!r} is neither end of the start edge {net.edge_ids[start_edge]!r} "
                f"(junctions {begin} and {end}); a re-plan starts where the vehicle is"
            )
        if isinstance(destination, bool) or not isinstance(destination, (int, np.integer)):
            raise RouteQueryError(f"destination must be a junction index (RoadNetwork.junction(id) converts ids), got {destination!r}")
        if not 0 <= destination < net.num_junctions:
            raise RouteQueryError(f"destination junction index {destination} is out of range: the network has {net.num_junctions} junctions")
        destination = int(destination)
        if isinstance(k, bool) or not isinstance(k, int) or k < 1:
            raise RouteQueryError(f"k must be a positive whole number of candidate paths, got {k!r}")
        if end == destination:
            return [self.generator.path_from_edges([start_edge], snapshot)]

        fastest = self.generator.fastest_from_edge(start_edge, destination, snapshot).edges[1:]
        accepted: list[np.ndarray] = [fastest]
        if k > 1:
            pool = self.generator.candidates(end, destination, snapshot, _FROM_EDGE_POOL_FACTOR * k)
            max_overlap = self.generator.settings.max_overlap
            for path in pool:
                if len(accepted) >= k:
                    break
                continuation = path.edges
                if not net.allows_turn(start_edge, int(continuation[0])) or start_edge in continuation:
                    continue
                if all(shared_length_fraction(continuation, other, net.length) <= max_overlap + 1e-9 for other in accepted):
                    accepted.append(continuation)
        routes = [self.generator.path_from_edges(np.concatenate([[start_edge], c]).astype(np.int64), snapshot) for c in accepted]
        routes.sort(key=lambda p: p.actual_time)
        return routes

    def smoke_test(self, model: ActiveModel, snapshot: Snapshot) -> None:
        """Score a few random routable requests on this node's network with ``model``, by the
        incremental and the full pass; BundleError says what failed."""
        net = self.network
        prefix = f"bundle {model.ref} failed the smoke inference on this node's network ({net.num_junctions} junctions, {net.num_edges} edges)"
        rng = np.random.default_rng(0)
        checked = 0
        try:
            edge_attr = self.features.edge_attr(snapshot)
            for _ in range(SMOKE_TEST_MAX_TRIES):
                source, destination = (int(v) for v in rng.choice(net.num_junctions, size=2, replace=False))
                try:
                    paths = self.generator.candidates(source, destination, snapshot, self.k)
                except UnreachableError:
                    continue
                graph = GraphFeatures(
                    node_x=torch.from_numpy(self.features.node_features(source, destination)),
                    edge_index=self.features.edge_index,
                    edge_attr=edge_attr,
                )
                masks, valid, candidate_x = self.candidate_inputs(model, snapshot, paths, self.generator.ideal_time(source, destination))
                with torch.inference_mode():
                    full = model.qnet(graph, masks, valid, candidate_x=candidate_x)
                    incremental = model.qnet.score_incremental(graph, masks, valid=valid, candidate_x=candidate_x)
                if full.shape != (len(paths),) or incremental.shape != (len(paths),):
                    raise BundleError(f"{prefix}: Q-values have shape {tuple(full.shape)}, expected ({len(paths)},)")
                if not (bool(torch.isfinite(full).all()) and bool(torch.isfinite(incremental).all())):
                    raise BundleError(f"{prefix}: the Q-values are not finite ({full.tolist()}); the weights are broken")
                gap = float((full - incremental).abs().max())
                if gap > SMOKE_TEST_TOLERANCE:
                    raise BundleError(f"{prefix}: incremental and full Q-values differ by {gap:.3g}")
                checked += 1
                if checked >= SMOKE_TEST_PAIRS:
                    return
        except BundleError:
            raise
        except (ValueError, RuntimeError, IndexError) as exc:
            config = model.qnet.config
            raise BundleError(
                f"{prefix}: {exc} (the model takes {config.node_features} node, {config.edge_features} edge and "
                f"{config.candidate_features} candidate features; this node computes {NUM_NODE_FEATURES}, "
                f"{NUM_EDGE_FEATURES} and {NUM_CANDIDATE_FEATURES})"
            ) from None
        raise BundleError(f"{prefix}: found {checked} routable junction pairs in {SMOKE_TEST_MAX_TRIES} draws; the network is too fragmented to test on")

    # ---- internals ------------------------------------------------------------------------

    def _check_edge(self, edge: int) -> None:
        if isinstance(edge, bool) or not isinstance(edge, (int, np.integer)):
            raise RouteQueryError(f"start_edge must be an edge index (RoadNetwork.edge_index converts ids), got {edge!r}")
        if not 0 <= edge < self.network.num_edges:
            raise RouteQueryError(f"start_edge index {edge} is out of range: the network has {self.network.num_edges} edges")

    def _base(self, model: ActiveModel, snapshot: Snapshot, path: CandidatePath) -> tuple[torch.Tensor, BasePass]:
        """The model's base pass on this snapshot, from the cache or computed now."""
        with self._lock:
            entry = self._cache.get(model.ref)
            if entry is not None and entry.snapshot is snapshot and entry.qnet is model.qnet:
                self._cache.move_to_end(model.ref)
                return entry.edge_attr, entry.base
        edge_attr = self.features.edge_attr(snapshot)
        graph = GraphFeatures(
            node_x=torch.from_numpy(self.features.node_features(path.source, path.destination)),
            edge_index=self.features.edge_index,
            edge_attr=edge_attr,
        )
        with torch.inference_mode():
            base = model.qnet.base_pass(graph)
        fresh = _BaseEntry(snapshot, model.qnet, edge_attr, base)
        with self._lock:
            current = self._cache.get(model.ref)
            # A request on an older snapshot must not evict the base pass of a newer one.
            if current is None or current.qnet is not model.qnet or current.snapshot.wall_time <= snapshot.wall_time:
                self._cache[model.ref] = fresh
                self._cache.move_to_end(model.ref)
                while len(self._cache) > MAX_CACHED_MODELS:
                    self._cache.popitem(last=False)
        return edge_attr, base

    def cached_base_refs(self) -> dict[str, int]:
        """Model ref -> snapshot seq of the base passes held (for tests and metrics)."""
        with self._lock:
            return {ref: int(entry.snapshot.seq) for ref, entry in self._cache.items()}

    def _geometry(self, edges: np.ndarray) -> tuple[list[tuple[float, float]], Literal["lonlat", "xy"]]:
        net = self.network
        points = np.concatenate([net.edge_shapes[e] for e in edges.tolist()])
        keep = np.ones(len(points), dtype=bool)
        keep[1:] = np.any(np.diff(points, axis=0) != 0.0, axis=1)
        points = points[keep]
        if not net.is_georeferenced:
            return [(x, y) for x, y in points.tolist()], "xy"
        lon, lat = net.xy_to_lonlat(points[:, 0], points[:, 1])
        # 7 decimals is 1 cm: finer digits only make the response longer.
        lonlat = np.round(np.stack([lon, lat], axis=1), 7).tolist()
        return [(a, b) for a, b in lonlat], "lonlat"

    def _plan_answer(
        self,
        paths: list[CandidatePath],
        q_values: list[float],
        chosen: int,
        ideal_time: float,
        snapshot: Snapshot,
        model: ActiveModel,
        similarity: float | None,
        driver: PreferenceVector | None,
        stale: bool,
    ) -> RoutePlan:
        net = self.network
        route = paths[chosen]
        preference = self._preference(model, driver)
        reward = route_reward_from_snapshot(
            model.reward_weights, net, snapshot, route.edges,
            ideal_time=ideal_time, actual_time=route.actual_time, preference=preference,
        )  # fmt: skip
        geometry, crs = self._geometry(route.edges)
        return RoutePlan(
            edges=route.edge_ids(net),
            junctions=[net.junction_ids[j] for j in route.junctions.tolist()],
            geometry=geometry,
            length_m=route.length_m,
            route_ideal_time_s=route.ideal_time,
            request_ideal_time_s=ideal_time,
            eta_s=route.eta_s,
            edge_times=list(route.edge_times),
            reward=reward.to_dict(),
            model={"id": model.manifest.id, "version": model.manifest.version, "kind": model.kind, "similarity": similarity},
            candidates=[
                {
                    "edges": path.edge_ids(net),
                    "q_value": float(q),
                    "eta_s": path.eta_s,
                    "route_ideal_time_s": path.ideal_time,
                    "length_m": path.length_m,
                    "chosen": index == chosen,
                }
                for index, (path, q) in enumerate(zip(paths, q_values))
            ],
            snapshot={"seq": int(snapshot.seq), "sim_time": float(snapshot.sim_time), "age_s": snapshot.age(), "stale": bool(stale)},
            geometry_crs=crs,
        )
