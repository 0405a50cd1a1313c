"""One episode of a policy on ``RouteEnv``: a record per request, with the realized time once the vehicles arrive."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from models.preferences import PreferenceVector, edge_attribute_codes
from models.rewards import RewardWeights, route_reward, route_reward_from_snapshot, satisfaction_reward, satisfied_edge_share
from simulator_bridge.evaluation.policies import Policy
from simulator_bridge.route_env import RouteEnv

EVAL_SEED_BASE = 5_000  # disjoint from training (episode seeds) and training-time evaluation seeds
DRAIN_LIMIT_S = 1_800.0


@dataclass
class RequestRecord:
    policy: str
    period: str
    seed: int
    vehicle_id: str
    source: int
    destination: int
    ideal_time: float
    actual_time: float
    length_m: float
    route_ideal_time: float
    reward_generic: float
    decision_ms: float
    satisfaction: dict[str, float] = field(default_factory=dict)
    satisfied_share: dict[str, float] = field(default_factory=dict)
    reward_preference: dict[str, float] = field(default_factory=dict)  # total reward under ω_pref and each preference
    realized_time: float | None = None  # tripinfo's duration: insertion to arrival
    depart_delay: float | None = None  # tripinfo's departDelay: request to insertion
    edges: tuple[int, ...] = ()
    index: int = 0  # position of the request in its episode: the same request for every policy


def run_policy_episode(
    env: RouteEnv, policy: Policy, *, period: str, seed: int, preferences: dict[str, PreferenceVector]
) -> list[RequestRecord]:
    records: list[RequestRecord] = []
    env.reset(seed=seed)
    done = False
    while not done:
        req = env.request
        assert req is not None
        started = time.perf_counter()
        path = policy.choose(env, req)
        decision_s = time.perf_counter() - started
        generic = route_reward_from_snapshot(
            RewardWeights.GENERIC, env.network, req.snapshot, path.edges, ideal_time=req.ideal_time, actual_time=path.actual_time
        )
        codes = edge_attribute_codes(env.network, req.snapshot)[path.edges]
        record = RequestRecord(
            policy=policy.name,
            period=period,
            seed=seed,
            vehicle_id=req.vehicle_id,
            source=req.source,
            destination=req.destination,
            ideal_time=req.ideal_time,
            actual_time=path.actual_time,
            length_m=path.length_m,
            route_ideal_time=path.ideal_time,
            reward_generic=generic.total,
            decision_ms=(req.candidates_s + req.features_s + decision_s) * 1e3,
            edges=tuple(int(e) for e in path.edges),
            index=len(records),
        )
        for name, pref in preferences.items():
            record.satisfaction[name] = satisfaction_reward(pref, codes)
            record.satisfied_share[name] = satisfied_edge_share(pref, codes)
            record.reward_preference[name] = route_reward(
                RewardWeights.PREFERENCE,
                ideal_time=req.ideal_time,
                actual_time=path.actual_time,
                occupancy=req.snapshot.occupancy,
                preference=pref,
                route_edge_codes=codes,
            ).total
        records.append(record)
        _, _, done, _, _ = env.step_path(path)
    env.drain(DRAIN_LIMIT_S)
    for record in records:
        times = env.simulation.arrivals.get(record.vehicle_id)
        if times is not None:
            record.realized_time, record.depart_delay = times.duration_s, times.depart_delay_s
    return records
