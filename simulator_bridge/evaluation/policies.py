"""The policies an evaluation compares: baselines that choose among the K candidates, and the bundles' models."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from models.bundle import LoadedBundle
from models.features import candidate_features
from models.network import RoadNetwork
from models.paths import CandidatePath
from models.preferences import PreferenceVector
from models.qnet import QNetConfig, RouteQNetwork
from models.rewards import RewardWeights, candidate_rewards
from models.snapshot import Snapshot
from simulator_bridge.route_env import RouteEnv, RouteRequest


@dataclass
class Policy:
    """A named route choice: ``choose(env, request) -> CandidatePath``."""

    name: str
    choose: Callable[[RouteEnv, RouteRequest], CandidatePath]


def shortest_distance_policy() -> Policy:
    return Policy("shortest-distance", lambda env, req: env.paths.shortest_distance(req.source, req.destination, req.snapshot))


def fastest_policy() -> Policy:
    # Candidates are sorted by their estimated time (cycle-averaged travel times plus the live
    # signal waits), so the first is the fastest path.
    return Policy("fastest", lambda env, req: req.candidates[0])


def greedy_reward_policy(
    weights: RewardWeights,
    preference: PreferenceVector | None = None,
    name: str = "greedy-best-of-k",
    time_budget: float | None = None,
) -> Policy:
    """Best of the K candidates by the immediate reward the model is trained on: what learning must beat.
    With ``time_budget``, only the candidates whose Ta is within that fraction of the fastest's compete
    (the fastest always does)."""

    def choose(env: RouteEnv, req: RouteRequest) -> CandidatePath:
        totals = candidate_rewards(weights, env.network, req.snapshot, req.candidates, ideal_time=req.ideal_time, preference=preference)
        if time_budget is not None:
            limit = req.candidates[0].actual_time * (1.0 + time_budget)
            totals = np.where([path.actual_time <= limit for path in req.candidates], totals, -np.inf)
        return req.candidates[int(np.argmax(totals))]

    return Policy(name, choose)


SATISFACTION_ONLY = RewardWeights(satisfaction=1.0, time=0.0, flow=0.0)


def most_satisfying_policy(preference: PreferenceVector, name: str) -> Policy:
    """The candidate with the highest r_p under ``preference``, whatever its time: the most
    satisfaction a policy choosing among the same K candidates can reach on these requests (up to
    the small changes in traffic that each policy's own routed vehicles make)."""
    return greedy_reward_policy(SATISFACTION_ONLY, preference, name=f"most-satisfying[{name}]")


def within_budget_policy(preference: PreferenceVector, name: str, budget: float) -> Policy:
    """The most satisfying candidate among those whose Ta is within ``budget`` of the fastest
    candidate's: what satisfaction a preference model could gain if it had to keep its routes about
    as fast as the generic model's."""
    return greedy_reward_policy(SATISFACTION_ONLY, preference, name=within_budget_name(name, budget), time_budget=budget)


def within_budget_name(name: str, budget: float) -> str:
    return f"most-satisfying-within-{budget:.0%}[{name}]"


def qnet_of(bundle: LoadedBundle) -> RouteQNetwork:
    net = RouteQNetwork(QNetConfig.from_dict(bundle.manifest.architecture))
    net.load_state_dict(bundle.state_dict)
    return net.eval()


def bundle_preference(bundle: LoadedBundle) -> PreferenceVector | None:
    return bundle.manifest.preference_vector()


def candidate_x_builder(bundle: LoadedBundle) -> Callable[[RoadNetwork, Snapshot, list[CandidatePath], float, int], torch.Tensor]:
    """``build(net, snapshot, paths, ideal_time, k)``: the candidate features as the bundle's model
    reads them, with the immediate rewards under its own weights and attribute vector."""
    weights = bundle.manifest.weights()
    preference = bundle_preference(bundle)

    def build(net: RoadNetwork, snapshot: Snapshot, paths: list[CandidatePath], ideal_time: float, k: int) -> torch.Tensor:
        rewards = candidate_rewards(weights, net, snapshot, paths, ideal_time=ideal_time, preference=preference)
        return candidate_features(paths, ideal_time, k, rewards)

    return build


def model_policy(bundle: LoadedBundle) -> Policy:
    net = qnet_of(bundle)
    model_candidate_x = candidate_x_builder(bundle)

    def choose(env: RouteEnv, req: RouteRequest) -> CandidatePath:
        # The env's observation carries rewards under the env's weights; this model reads its own.
        candidate_x = model_candidate_x(env.network, req.snapshot, req.candidates, req.ideal_time, req.observation.masks.shape[0])
        with torch.no_grad():
            q = net(req.observation.graph, req.observation.masks, req.observation.valid, candidate_x=candidate_x)
        return req.candidates[int(torch.argmax(q))]

    return Policy(bundle.manifest.id, choose)
