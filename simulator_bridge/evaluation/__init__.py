"""`edgeroute evaluate`: every policy answers the same requests, in the paper's test periods.

Each policy runs one ``RouteEnv`` episode per period and seed from the same saved SUMO state and
seed, so it meets the same traffic and requests; the simulation then runs on until the routed
vehicles arrive. Realized travel time is tripinfo's ``duration`` (insertion to arrival,
``departDelay`` beside it); realized-time goals compare two policies over the requests that arrived
under both (``paired_realized``). Records carry the request's ideal time Ti and the route's own
(``route_ideal_time``). Policies: shortest distance, fastest (Ta), greedy best-of-K, the generic
model, and each preference model with its greedy best-of-K and its most satisfying candidate.
Design notes: docs/architecture.md#simulator-bridge-evaluation
"""

from __future__ import annotations

from pathlib import Path

import torch

from models.atomic_write import write_atomic
from models.bundle import LoadedBundle
from models.rewards import RewardWeights
from simulator_bridge.errors import EvaluationError
from simulator_bridge.evaluation.episodes import EVAL_SEED_BASE, RequestRecord, run_policy_episode
from simulator_bridge.evaluation.plots import plot_time_diff_cdf, route_map, signal_route_map
from simulator_bridge.evaluation.policies import (
    bundle_preference,
    fastest_policy,
    greedy_reward_policy,
    model_policy,
    most_satisfying_policy,
    shortest_distance_policy,
    within_budget_policy,
)
from simulator_bridge.evaluation.report import REALIZED_WITHIN_OF_GENERIC, goal_checks, render_markdown, write_json, write_records
from simulator_bridge.evaluation.statistics import summarise
from simulator_bridge.route_env import EnvConfig, RouteEnv
from simulator_bridge.scenario import Scenario


def evaluate(
    scenario: Scenario,
    bundles: list[LoadedBundle],
    out_dir: str | Path,
    *,
    periods: tuple[str, ...] = ("afternoon", "evening"),
    seeds: int = 5,
    env_config: EnvConfig = EnvConfig(),
    progress: bool = True,
) -> dict[str, object]:
    if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1:
        raise EvaluationError(f"seeds must be an integer >= 1 (episodes per policy and period), got {seeds!r}")
    periods = tuple(periods)
    if not periods:
        raise EvaluationError("periods is empty: give at least one demand period to evaluate in (e.g. afternoon)")
    if len(set(periods)) != len(periods):
        raise EvaluationError(f"periods {list(periods)} name a period twice; each is evaluated once")
    ids = [b.manifest.id for b in bundles]
    shared = sorted({i for i in ids if ids.count(i) > 1})
    if shared:
        # Policies, records and goals are keyed by bundle id: two bundles under one id would be merged.
        refs = [b.manifest.ref for b in bundles if b.manifest.id in shared]
        raise EvaluationError(f"bundles {refs} share the id {', '.join(shared)}; give each bundle evaluated together its own id")
    generics = [b for b in bundles if b.manifest.kind == "generic"]
    if len(generics) > 1:
        raise EvaluationError(f"give at most one generic bundle, got {[b.manifest.ref for b in generics]}")
    generic = generics[0].manifest.id if generics else None
    torch.set_num_threads(1)
    preferences = {b.manifest.id: pref for b in bundles if (pref := bundle_preference(b)) is not None}
    policies = [shortest_distance_policy(), fastest_policy(), greedy_reward_policy(RewardWeights.GENERIC)]
    policies += [model_policy(b) for b in bundles]
    policies += [
        greedy_reward_policy(RewardWeights.PREFERENCE, pref, name=f"greedy-best-of-k[{name}]") for name, pref in preferences.items()
    ]
    policies += [most_satisfying_policy(pref, name) for name, pref in preferences.items()]
    policies += [within_budget_policy(pref, name, REALIZED_WITHIN_OF_GENERIC) for name, pref in preferences.items()]
    names = [p.name for p in policies]
    clashing = sorted({n for n in names if names.count(n) > 1})
    if clashing:
        raise EvaluationError(f"bundle ids {clashing} are also the names of baseline policies; rename those bundles")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    report: dict[str, object] = {
        "scenario": scenario.root.name,
        "fingerprint": scenario.network.fingerprint,
        "seeds": seeds,
        "requests_per_episode": env_config.requests_per_episode,
        "bundles": [b.manifest.ref for b in bundles],
        # Bundles trained on another network (evaluated for transfer, ``--allow-other-network``).
        "transferred": {b.manifest.ref: b.manifest.network_fingerprint for b in bundles if b.manifest.network_fingerprint != scenario.network.fingerprint},
        "generic_policy": generic,
        "periods": {},
    }
    all_records: list[RequestRecord] = []
    for period in periods:
        env = RouteEnv(scenario, period, weights=RewardWeights.GENERIC, config=env_config, seed=0)
        records: list[RequestRecord] = []
        try:
            for seed in range(EVAL_SEED_BASE, EVAL_SEED_BASE + seeds):
                for policy in policies:
                    records += run_policy_episode(env, policy, period=period, seed=seed, preferences=preferences)
                if progress:
                    print(f"  {period} seed {seed}: done", flush=True)
        finally:
            env.close()
        report["periods"][period] = summarise(records, preferences, generic=generic)  # type: ignore[index]
        all_records += records
    pair = route_map(scenario, all_records, out_dir / "route_map.png")
    if pair is not None:
        report["route_map"] = pair
    if generics:
        report["signal_route_map"] = signal_route_map(scenario, generics[0], out_dir / "signal_route_map.png", k=env_config.k)
    plot_time_diff_cdf(all_records, out_dir / "time_diff_cdf.png")
    report["goals"] = goal_checks(report)
    write_json(out_dir / "report.json", report)
    write_atomic(out_dir / "report.md", render_markdown(report))
    write_records(out_dir / "requests.csv", all_records)
    return report

