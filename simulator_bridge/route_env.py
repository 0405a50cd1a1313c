"""The training environment: route requests among a period's background traffic, in SUMO.

Gymnasium's Env API. An episode is ``requests_per_episode`` requests with random source and
destination; observation: the request's graph tensors and K candidate masks; action: a candidate
index; reward: r = ω_p r_p + ω_t r_t + ω_f r_f of the chosen candidate, which SUMO then drives as a
real vehicle. Reset loads a saved warm-up state with SUMO's generators seeded from the episode's
seed, so an episode is a function of its seed. Requests plan on smoothed travel times
(``TravelTimeSmoother``), as the service does. Ti is the request's: the least free-flow time
(junction crossings included, no signal wait) of any allowed route from source to destination, so
r_t = 1 − erf(|Ti − Ta| / Ti) compares every candidate with the same best case.
Design notes: docs/architecture.md#simulator-bridge-route-env
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from models.dqn import RouteObservation
from models.errors import UnreachableError
from models.features import (
    CANDIDATE_FEATURE_NAMES,
    EDGE_FEATURE_NAMES,
    NODE_FEATURE_NAMES,
    FeatureBuilder,
    candidate_inputs,
)
from models.paths import CandidateGenerator, CandidatePath
from models.preferences import PreferenceVector
from models.rewards import RewardBreakdown, RewardWeights, route_reward_from_snapshot
from models.snapshot import Snapshot
from models.travel_time import TravelTimeSmoother
from simulator_bridge.scenario import Scenario
from simulator_bridge.simulation import Simulation


SUMO_SEED_LIMIT = 2**31 - 1  # SUMO reads --seed as a C int


@dataclass(frozen=True)
class EnvConfig:
    """How an episode is laid out."""

    requests_per_episode: int = 150
    """Route requests per episode (the paper's 150 steps)."""
    request_interval_s: float = 4.0
    """Simulated seconds between two requests; routed vehicles keep driving in between."""
    k: int = 4
    """Candidate paths per request (the paper's K)."""
    max_start_offset_s: float = 300.0
    """Each episode starts a seeded random 0..this many seconds after the period's reference time."""
    min_trip_edges: int = 3
    """Requests whose fastest path has fewer edges are redrawn: trivial trips teach nothing."""
    smoothing_warmup_s: float = 120.0
    """Simulated seconds run after the random offset and before the first request, so that the
    averaged travel times have seen more than a signal cycle."""


@dataclass
class RouteRequest:
    vehicle_id: str
    source: int
    destination: int
    ideal_time: float
    """Ti of the request: the least free-flow time from source to destination (module docstring)."""
    snapshot: Snapshot
    candidates: list[CandidatePath]
    observation: RouteObservation
    candidates_s: float = 0.0
    features_s: float = 0.0


@dataclass
class EpisodeLog:
    """What happened in one episode, for curves and evaluation."""

    rewards: list[RewardBreakdown] = field(default_factory=list)
    routed: list[dict[str, Any]] = field(default_factory=list)


class RouteObservationSpace(gym.spaces.Space[RouteObservation]):
    """The observations of one network's RouteEnv: graph tensors of fixed shapes and K candidates.

    Shapes:
        node_x (N, NUM_NODE_FEATURES) float32, edge_index (2, E) int64, edge_attr
        (E, NUM_EDGE_FEATURES) float32, masks (K, E), valid (K,) bool, candidate_x
        (K, NUM_CANDIDATE_FEATURES), for the network's N junctions and E roads.

    An observation is a ``RouteObservation`` (what the Q-network reads), not a flat array, so the
    space checks membership but cannot sample: an observation needs a live SUMO state behind it.
    """

    def __init__(self, num_nodes: int, num_edges: int, k: int) -> None:
        super().__init__(shape=None, dtype=None)
        self.num_nodes, self.num_edges, self.k = int(num_nodes), int(num_edges), int(k)

    def contains(self, x: Any) -> bool:
        if not isinstance(x, RouteObservation) or x.candidate_x is None:
            return False
        g = x.graph
        return (
            tuple(g.node_x.shape) == (self.num_nodes, len(NODE_FEATURE_NAMES))
            and tuple(g.edge_index.shape) == (2, self.num_edges)
            and tuple(g.edge_attr.shape) == (self.num_edges, len(EDGE_FEATURE_NAMES))
            and tuple(x.masks.shape) == (self.k, self.num_edges)
            and tuple(x.valid.shape) == (self.k,)
            and tuple(x.candidate_x.shape) == (self.k, len(CANDIDATE_FEATURE_NAMES))
        )

    def sample(self, mask: Any = None, probability: Any = None) -> RouteObservation:
        raise NotImplementedError(
            "route observations come from SUMO and cannot be sampled; call RouteEnv.reset() or step() "
            "for one, or sample the action_space instead"
        )

    def __eq__(self, other: object) -> bool:
        return isinstance(other, RouteObservationSpace) and (other.num_nodes, other.num_edges, other.k) == (
            self.num_nodes, self.num_edges, self.k,
        )

    def __repr__(self) -> str:
        return f"RouteObservationSpace(num_nodes={self.num_nodes}, num_edges={self.num_edges}, k={self.k})"


class RouteEnv(gym.Env):
    """K-candidate route choice among live SUMO traffic. See the module docstring."""

    metadata = {"render_modes": []}

    def __init__(
        self,
        scenario: Scenario,
        period: str,
        *,
        weights: RewardWeights,
        preference: PreferenceVector | None = None,
        config: EnvConfig = EnvConfig(),
        seed: int = 0,
        sumo_args: tuple[str, ...] = (),
    ) -> None:
        self.scenario = scenario
        self.network = scenario.network
        self.period = period
        self.weights = weights
        self.preference = preference
        self.config = config
        self.simulation = Simulation(scenario, period, seed=seed, extra_args=sumo_args)
        self.features = FeatureBuilder(self.network)
        self.paths = CandidateGenerator(self.network)
        self._free_flow = Snapshot.free_flow(self.network)
        self.travel_times = TravelTimeSmoother(self.network)
        self.action_space = gym.spaces.Discrete(config.k)
        self.observation_space = RouteObservationSpace(self.network.num_junctions, self.network.num_edges, config.k)
        self._rng = np.random.default_rng(seed)
        self._state_file: Path | None = None
        self._tmp = tempfile.TemporaryDirectory(prefix="edgeroute-env-")
        self._episode = 0
        self._served = 0
        self.request: RouteRequest | None = None
        self.log = EpisodeLog()

    # ---- Gymnasium API --------------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[RouteObservation, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self._restore_reference_state(sumo_seed=int(self._rng.integers(0, SUMO_SEED_LIMIT)))
        self._advance_random_offset()
        self._warm_up_travel_times()
        self._episode += 1
        self._served = 0
        self.log = EpisodeLog()
        self.request = self._next_request()
        return self.request.observation, self._info()

    def step(self, action: int) -> tuple[RouteObservation, float, bool, bool, dict[str, Any]]:
        request = self._require_request()
        return self.step_path(self._validate_action(request, int(action)))

    def step_path(self, chosen: CandidatePath) -> tuple[RouteObservation, float, bool, bool, dict[str, Any]]:
        """``step`` with a route given directly: baselines such as shortest distance may pick
        a path outside the K candidates."""
        request = self._require_request()
        reward = self._reward(request, chosen)
        self._insert_vehicle(request, chosen)
        self.log.rewards.append(reward)
        self._served += 1
        terminated = self._served >= self.config.requests_per_episode
        self.simulation.step(self.config.request_interval_s)
        if not terminated:
            self.request = self._next_request()
        info = self._info() | {"reward": reward, "chosen": chosen}
        return self.request.observation, reward.total, terminated, False, info

    def drain(self, limit_s: float, *, chunk_s: float = 10.0) -> None:
        """Run on until every routed vehicle has arrived, or ``limit_s`` passes: realized times."""
        waited = 0.0
        while self.simulation.tracked_vehicles and waited < limit_s:
            self.simulation.step(chunk_s)
            waited += chunk_s

    def close(self) -> None:
        self.simulation.close()
        self._tmp.cleanup()

    # ---- step helpers ---------------------------------------------------------------------------

    def _restore_reference_state(self, *, sumo_seed: int) -> None:
        if self._state_file is None:
            self.simulation.start()
            warmup = self.scenario.reference_time(self.period) - self.simulation.sim_time
            if warmup > 0:
                self.simulation.step(warmup)
            self._state_file = Path(self._tmp.name) / "reference.state.xml.gz"
            self.simulation.save_state(self._state_file)
        # Loaded even right after saving, so that the first episode draws like every other.
        self.simulation.load_state(self._state_file, seed=sumo_seed)

    def _advance_random_offset(self) -> None:
        steps = int(self._rng.integers(0, int(self.config.max_start_offset_s) + 1))
        if steps:
            self.simulation.step(float(steps))

    def _warm_up_travel_times(self) -> None:
        self.travel_times.reset()
        interval = self.config.request_interval_s
        for _ in range(int(self.config.smoothing_warmup_s // interval)):
            self.simulation.step(interval)
            self.travel_times.update(self.simulation.read_snapshot())

    def _next_request(self) -> RouteRequest:
        snapshot = self.travel_times.update(self.simulation.read_snapshot())
        source, destination, ideal_time = self._draw_pair()
        started = time.perf_counter()
        candidates = self.paths.candidates(source, destination, snapshot, k=self.config.k)
        candidates_s = time.perf_counter() - started
        masks, valid, candidate_x = candidate_inputs(self.weights, self.network, snapshot, candidates, ideal_time, self.config.k, self.preference)
        observation = RouteObservation(
            graph=self.features.build(snapshot, source, destination), masks=masks, valid=valid, candidate_x=candidate_x
        )
        features_s = time.perf_counter() - started - candidates_s
        vehicle_id = f"routed.{self._episode}.{self._served}"
        return RouteRequest(vehicle_id, source, destination, ideal_time, snapshot, candidates, observation, candidates_s, features_s)

    def _draw_pair(self) -> tuple[int, int, float]:
        """A random routable (source, destination) and its ideal time, from free-flow times only.

        Checking on the live snapshot would make the drawn requests depend on earlier routing
        choices; on free flow, the same seed gives every policy the same requests.
        """
        n = self.network.num_junctions
        for _ in range(100):
            source, destination = (int(v) for v in self._rng.choice(n, size=2, replace=False))
            try:
                fastest = self.paths.candidates(source, destination, self._free_flow, k=1)[0]
            except UnreachableError:  # cropped maps can hold one-way pockets: draw again
                continue
            if len(fastest.edges) >= self.config.min_trip_edges:
                return source, destination, fastest.ideal_time
        raise RuntimeError("could not draw a routable request in 100 tries; is the network connected?")

    def _validate_action(self, request: RouteRequest, action: int) -> CandidatePath:
        if not 0 <= action < len(request.candidates):
            raise ValueError(f"action {action} is not a valid candidate; this request has {len(request.candidates)}")
        return request.candidates[action]

    def _reward(self, request: RouteRequest, path: CandidatePath) -> RewardBreakdown:
        return route_reward_from_snapshot(
            self.weights,
            self.network,
            request.snapshot,
            path.edges,
            ideal_time=request.ideal_time,
            actual_time=path.actual_time,
            preference=self.preference,
        )

    def _insert_vehicle(self, request: RouteRequest, path: CandidatePath) -> None:
        edge_ids = [self.network.edge_ids[e] for e in path.edges]
        self.simulation.add_vehicle(request.vehicle_id, edge_ids)
        self.log.routed.append(
            {
                "vehicle_id": request.vehicle_id,
                "source": request.source,
                "destination": request.destination,
                "depart": request.snapshot.sim_time,
                "ideal_time": request.ideal_time,
                "actual_time": path.actual_time,
                "length_m": path.length_m,
                "edges": len(path.edges),
            }
        )

    def _require_request(self) -> RouteRequest:
        if self.request is None:
            raise RuntimeError("call reset() before step()")
        return self.request

    def _info(self) -> dict[str, Any]:
        request = self._require_request()
        return {"sim_time": request.snapshot.sim_time, "served": self._served, "candidates": len(request.candidates)}
