"""`edgeroute evaluate`: every policy answers the same requests, in the paper's test periods.

For each period and seed, each policy runs one episode of ``RouteEnv`` from the same saved SUMO
state with the same seed, SUMO's random generators included, so it meets the same background
traffic and the same requests (the requests are drawn on free-flow times, independent of earlier
choices): two evaluations of the same bundles give the same report. After the last request
the simulation runs on until the routed vehicles arrive, which gives their realized travel time.

Realized travel time is tripinfo's ``duration``: from the vehicle's insertion into the network to
its arrival (``TripTimes.duration_s``). SUMO inserts a routed vehicle only once its first road has
room, and the wait before that is tripinfo's ``departDelay``, reported beside it: a vehicle that
asks the service for a route is already on the road, so that wait belongs to the simulation's
insertion rather than to the route. The realized-time goals also quote the time from the request
to the arrival, delay included. A vehicle still driving at the drain limit has no realized time, and
those are the slow ones, so the realized-time goals compare two policies over the requests whose
vehicles arrived under both (``paired_realized``); each policy's own realized mean is descriptive.

Every record's ideal time is the request's (``RouteRequest.ideal_time``), so |Ta − Ti| measures
how much slower than the best free-flow route each policy's route is expected to be. The route's
own free-flow time is kept too (``route_ideal_time``): |Ta − Ti(route)| is the delay a route meets
(queues and red lights), the other reading of the paper's "time difference". The report gives both.
No policy can beat the fastest path on the request-level difference (it minimises Ta, and Ti is the
same for every route of a request, so |Ta − Ti| is least for it wherever Ta ≥ Ti), so the fastest
path's improvement over shortest distance is the bound on that goal.

Policies: shortest distance, fastest by estimated time (Ta), greedy best-of-K by immediate
reward, the generic model, and each preference model. For each preference model, also greedy
best-of-K under its weights, and the most satisfying of the K candidates (r_p alone), which bounds
the satisfaction gain in the same way as the fastest path bounds the time goal.
"""

from __future__ import annotations

import io
import json
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np
import scipy.stats
import torch

from models.atomic_write import write_atomic
from models.bundle import LoadedBundle
from models.errors import UnreachableError
from models.features import FeatureBuilder, candidate_features, candidate_masks
from models.network import RoadNetwork
from models.paths import CandidateGenerator, CandidatePath
from models.preferences import PreferenceVector, edge_attribute_codes
from models.qnet import QNetConfig, RouteQNetwork
from models.rewards import (
    RewardWeights,
    candidate_rewards,
    route_reward,
    route_reward_from_snapshot,
    satisfaction_reward,
    satisfied_edge_share,
    time_reward,
)
from models.snapshot import SIGNAL_RED, Snapshot
from simulator_bridge.errors import EvaluationError
from simulator_bridge.figures import save_figure
from simulator_bridge.route_env import EnvConfig, RouteEnv, RouteRequest
from simulator_bridge.scenario import Scenario

if TYPE_CHECKING:
    import matplotlib.axes


EVAL_SEED_BASE = 5_000  # disjoint from training (episode seeds) and training-time evaluation seeds
DRAIN_LIMIT_S = 1_800.0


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


def _qnet_of(bundle: LoadedBundle) -> RouteQNetwork:
    net = RouteQNetwork(QNetConfig.from_dict(bundle.manifest.architecture))
    net.load_state_dict(bundle.state_dict)
    return net.eval()


def _bundle_preference(bundle: LoadedBundle) -> PreferenceVector | None:
    return bundle.manifest.preference_vector()


def _candidate_x_builder(bundle: LoadedBundle) -> Callable[[RoadNetwork, Snapshot, list[CandidatePath], float, int], torch.Tensor]:
    """``build(net, snapshot, paths, ideal_time, k)``: the candidate features as the bundle's model
    reads them, with the immediate rewards under its own weights and attribute vector."""
    weights = bundle.manifest.weights()
    preference = _bundle_preference(bundle)

    def build(net: RoadNetwork, snapshot: Snapshot, paths: list[CandidatePath], ideal_time: float, k: int) -> torch.Tensor:
        rewards = candidate_rewards(weights, net, snapshot, paths, ideal_time=ideal_time, preference=preference)
        return candidate_features(paths, ideal_time, k, rewards)

    return build


def model_policy(bundle: LoadedBundle) -> Policy:
    net = _qnet_of(bundle)
    model_candidate_x = _candidate_x_builder(bundle)

    def choose(env: RouteEnv, req: RouteRequest) -> CandidatePath:
        # The env's observation carries rewards under the env's weights; this model reads its own.
        candidate_x = model_candidate_x(env.network, req.snapshot, req.candidates, req.ideal_time, req.observation.masks.shape[0])
        with torch.no_grad():
            q = net(req.observation.graph, req.observation.masks, req.observation.valid, candidate_x=candidate_x)
        return req.candidates[int(torch.argmax(q))]

    return Policy(bundle.manifest.id, choose)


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


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def paired_difference(mine: list[float], theirs: list[float], episodes: list[object]) -> dict[str, object]:
    """Mean of ``mine - theirs`` over paired requests, with a 95 % interval.

    Requests of one episode share its traffic, so they are not independent draws: the episode is
    the unit, and both the mean and the interval are over the episodes' mean differences (Student's
    t; no interval with fewer than two episodes). The point estimate is the interval's centre, so an
    episode with more requests does not pull the mean away from it.
    """
    if not len(mine) == len(theirs) == len(episodes) or not mine:
        raise ValueError(f"need the same number (> 0) of paired rewards and episode labels, got {len(mine)}, {len(theirs)}, {len(episodes)}")
    by_episode: dict[object, list[float]] = {}
    for a, b, episode in zip(mine, theirs, episodes):
        by_episode.setdefault(episode, []).append(a - b)
    means = np.array([np.mean(d) for d in by_episode.values()])
    centre = float(np.mean(means))
    ci95: list[float] | None = None
    if len(means) >= 2:
        half = float(scipy.stats.t.ppf(0.975, len(means) - 1) * np.std(means, ddof=1) / math.sqrt(len(means)))
        ci95 = [centre - half, centre + half]
    return {"mean_difference": centre, "ci95": ci95, "episodes": len(means), "requests": len(mine)}


def _arrived(record: RequestRecord) -> bool:
    return record.realized_time is not None and record.depart_delay is not None


def paired_realized(mine: list[RequestRecord], theirs: list[RequestRecord]) -> dict[str, object]:
    """Realized times of two policies over the requests whose vehicles arrived under both.

    Each policy's own mean covers only the vehicles that arrived before the drain limit, so a policy
    that strands more slow vehicles there looks faster than it drove. Paired on (period, seed,
    request index), the same requests enter both means. ``realized_ratio`` is mine / theirs − 1 of
    the paired means; ``difference`` is ``paired_difference`` of the realized seconds (None without
    pairs). The arrived shares are over each policy's own requests: they say what the pairing left out.
    """
    by_key = {(r.period, r.seed, r.index): r for r in theirs}
    # Per pair: (realized s, depart delay s) under each policy, and the pair's episode.
    mine_t: list[tuple[float, float]] = []
    theirs_t: list[tuple[float, float]] = []
    episodes: list[object] = []
    for a in mine:
        b = by_key.get((a.period, a.seed, a.index))
        if b is None:
            continue
        if (a.source, a.destination) != (b.source, b.destination):
            raise EvaluationError(
                f"request {a.index} of {a.period} seed {a.seed} went {a.source}->{a.destination} under {a.policy} but "
                f"{b.source}->{b.destination} under {b.policy}: the episodes did not replay the same requests"
            )
        if a.realized_time is not None and a.depart_delay is not None and b.realized_time is not None and b.depart_delay is not None:
            mine_t.append((a.realized_time, a.depart_delay))
            theirs_t.append((b.realized_time, b.depart_delay))
            episodes.append((a.period, a.seed))

    def share(records: list[RequestRecord]) -> float:
        return sum(map(_arrived, records)) / len(records) if records else float("nan")

    def mean(values: list[float]) -> float:
        return float(np.mean(values)) if values else float("nan")

    pairs = len(episodes)
    mine_s, theirs_s = [t for t, _ in mine_t], [t for t, _ in theirs_t]
    realized, baseline = mean(mine_s), mean(theirs_s)
    from_request = mean([t + d for t, d in mine_t])
    baseline_from_request = mean([t + d for t, d in theirs_t])
    difference = paired_difference(mine_s, theirs_s, episodes) if pairs else None
    return {
        "pairs": pairs,
        "realized_mean_s": realized,
        "baseline_realized_mean_s": baseline,
        "realized_ratio": realized / baseline - 1.0 if pairs else float("nan"),
        "request_to_arrival_mean_s": from_request,
        "baseline_request_to_arrival_mean_s": baseline_from_request,
        "request_to_arrival_ratio": from_request / baseline_from_request - 1.0 if pairs else float("nan"),
        "arrived_share": share(mine),
        "baseline_arrived_share": share(theirs),
        "difference": difference,
    }


def _versus_greedy(
    records: list[RequestRecord], preferences: dict[str, PreferenceVector], generic: str | None
) -> dict[str, dict[str, object]]:
    """Each learned policy against greedy best-of-K under its own weights, request by request."""
    by_key = {(r.policy, r.seed, r.index): r for r in records}
    pairs: dict[str, tuple[str, Callable[[RequestRecord], float]]] = {}
    if generic is not None:
        pairs[generic] = ("greedy-best-of-k", lambda r: r.reward_generic)
    for name in preferences:
        pairs[name] = (f"greedy-best-of-k[{name}]", lambda r, name=name: r.reward_preference[name])
    out: dict[str, dict[str, object]] = {}
    for name, (baseline, reward) in pairs.items():
        matched = [(r, by_key[(baseline, r.seed, r.index)]) for r in records if r.policy == name and (baseline, r.seed, r.index) in by_key]
        if matched:
            out[name] = {"baseline": baseline} | paired_difference(
                [reward(a) for a, _ in matched], [reward(b) for _, b in matched], [a.seed for a, _ in matched]
            )
            out[name]["other_route_share"] = sum(a.edges != b.edges for a, b in matched) / len(matched)
    return out


SHORTEST = "shortest-distance"


def summarise(
    records: list[RequestRecord], preferences: dict[str, PreferenceVector], *, generic: str | None = "generic"
) -> dict[str, dict[str, object]]:
    """Per policy: the paper's metrics, plus realized travel times.

    ``generic`` names the generic model's policy (its bundle id), the baseline of the "vs generic"
    figures. The realized means of a policy cover its own arrived vehicles and are descriptive;
    ``realized_vs_generic`` and ``realized_vs_shortest`` compare realized times on the requests that
    arrived under both policies (``paired_realized``), and the goals read those.
    """
    out: dict[str, dict[str, object]] = {}
    by_policy: dict[str, list[RequestRecord]] = {}
    for r in records:
        by_policy.setdefault(r.policy, []).append(r)
    for name, rs in by_policy.items():
        diff = [abs(r.actual_time - r.ideal_time) for r in rs]
        delay = [abs(r.actual_time - r.route_ideal_time) for r in rs]
        arrived = [r for r in rs if _arrived(r)]
        realized = [r.realized_time for r in arrived]
        delays = [r.depart_delay for r in arrived]
        planned = [r.actual_time for r in arrived]
        out[name] = {
            "requests": len(rs),
            "mean_reward_generic_weights": float(np.mean([r.reward_generic for r in rs])),
            "mean_time_reward": float(np.mean([time_reward(r.ideal_time, r.actual_time) for r in rs])),
            "time_diff_mean_s": float(np.mean(diff)),
            "time_diff_median_s": _pct(diff, 50),
            "time_diff_p80_s": _pct(diff, 80),
            "route_time_diff_mean_s": float(np.mean(delay)),
            "route_time_diff_median_s": _pct(delay, 50),
            "eta_mean_s": float(np.mean([r.actual_time for r in rs])),
            "length_mean_m": float(np.mean([r.length_m for r in rs])),
            "decision_ms_median": _pct([r.decision_ms for r in rs], 50),
            "decision_ms_p99": _pct([r.decision_ms for r in rs], 99),
            "realized_time_mean_s": float(np.mean(realized)) if realized else float("nan"),
            "realized_time_median_s": _pct(realized, 50),
            "depart_delay_mean_s": float(np.mean(delays)) if delays else float("nan"),
            "delayed_departure_share": float(np.mean([d > 0 for d in delays])) if delays else float("nan"),
            "request_to_arrival_mean_s": float(np.mean(realized) + np.mean(delays)) if realized else float("nan"),
            "arrived_share": len(realized) / len(rs),
            # How far the ETA planned on (Ta) is from what the vehicles then drove, over the arrived ones.
            "realized_over_eta": float(np.sum(realized) / np.sum(planned)) if realized else float("nan"),
            "satisfaction": {p: float(np.mean([r.satisfaction[p] for r in rs])) for p in preferences},
            "satisfied_edge_share": {p: float(np.mean([r.satisfied_share[p] for r in rs])) for p in preferences},
            "mean_reward_preference_weights": {p: float(np.mean([r.reward_preference[p] for r in rs])) for p in preferences},
        }
    # Every policy answers every request, so these ratios of means over all requests compare like with like.
    base = out.get(SHORTEST)
    if base:
        for stats in out.values():
            stats["time_diff_improvement_vs_shortest"] = 1.0 - stats["time_diff_mean_s"] / base["time_diff_mean_s"]  # type: ignore[operator]
            stats["route_time_diff_improvement_vs_shortest"] = 1.0 - stats["route_time_diff_mean_s"] / base["route_time_diff_mean_s"]  # type: ignore[operator]
    generic_stats = out.get(generic) if generic is not None else None
    if generic_stats:
        for stats in out.values():
            stats["satisfaction_improvement_vs_generic"] = {
                p: stats["satisfaction"][p] / generic_stats["satisfaction"][p] - 1.0 for p in preferences  # type: ignore[index]
            }
    # Realized times exist only for the arrived vehicles, which differ between policies: pair them.
    for name, rs in by_policy.items():
        if base and name != SHORTEST:
            out[name]["realized_vs_shortest"] = {"baseline": SHORTEST} | paired_realized(rs, by_policy[SHORTEST])
        if generic_stats and name != generic:
            out[name]["realized_vs_generic"] = {"baseline": generic} | paired_realized(rs, by_policy[generic])  # type: ignore[index]
    for name, comparison in _versus_greedy(records, preferences, generic).items():
        out[name]["vs_greedy"] = comparison
    return out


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
    preferences = {b.manifest.id: pref for b in bundles if (pref := _bundle_preference(b)) is not None}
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
    _write_json(out_dir / "report.json", report)
    write_atomic(out_dir / "report.md", render_markdown(report))
    _write_records(out_dir / "requests.csv", all_records)
    return report


def json_safe(value: object) -> object:
    """``value`` with every non-finite float (a mean over no vehicles, a ratio to 0) as None, recursively.

    ``json.dumps`` writes NaN and Infinity as bare words, which are not JSON, and it never hands
    floats to ``default=``, so they have to be replaced before dumping.
    """
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value


def _write_json(path: Path, doc: object) -> None:
    write_atomic(path, json.dumps(json_safe(doc), indent=2, allow_nan=False))


def _write_records(path: Path, records: list[RequestRecord]) -> None:
    import csv

    prefs = sorted({p for r in records for p in r.satisfaction})
    buffer = io.StringIO(newline="")
    w = csv.writer(buffer)
    w.writerow(
        ["policy", "period", "seed", "index", "vehicle_id", "source", "destination", "ideal_time", "actual_time", "length_m",
         "route_ideal_time", "reward_generic", "decision_ms", "realized_time", "depart_delay"] + [f"satisfaction[{p}]" for p in prefs]
        + [f"reward[{p}]" for p in prefs]
    )  # fmt: skip
    for r in records:
        w.writerow(
            [r.policy, r.period, r.seed, r.index, r.vehicle_id, r.source, r.destination, f"{r.ideal_time:.2f}", f"{r.actual_time:.2f}",
             f"{r.length_m:.1f}", f"{r.route_ideal_time:.2f}", f"{r.reward_generic:.4f}", f"{r.decision_ms:.3f}",
             "" if r.realized_time is None else f"{r.realized_time:.1f}",
             "" if r.depart_delay is None else f"{r.depart_delay:.1f}"] + [f"{r.satisfaction[p]:.4f}" for p in prefs]
            + [f"{r.reward_preference[p]:.4f}" for p in prefs]
        )  # fmt: skip
    write_atomic(path, buffer.getvalue())


#: The paper's satisfaction gains of its preference models over the generic one (Section V-C).
PAPER_SATISFACTION_GAIN = {"dpm-v1": 0.17, "dpm-v2": 0.07}
#: Issue goals: generic vs shortest distance in mean |Ta - Ti|, and realized times of preference models.
TIME_DIFF_GAIN_GOAL = 0.46
REALIZED_WITHIN_OF_GENERIC = 0.10


def goal_checks(report: dict[str, object]) -> list[dict[str, object]]:
    """Each goal of the evaluation, per period: what was measured, the bound, and whether it holds.

    The generic model is the policy ``report["generic_policy"]`` names (its bundle id; "generic" for
    reports written before the key). The realized-time goals read the paired comparisons of
    ``summarise`` (the requests that arrived under both policies), never the policies' own means.
    """
    checks: list[dict[str, object]] = []
    generic_name = report.get("generic_policy", "generic")

    def check(period: str, goal: str, measured: float, bound: str, met: bool) -> None:
        checks.append({"period": period, "goal": goal, "measured": round(float(measured), 4), "bound": bound, "met": bool(met)})

    for period, stats in report["periods"].items():  # type: ignore[union-attr]
        shortest = stats.get(SHORTEST)
        generic = stats.get(generic_name) if generic_name is not None else None
        if shortest and generic:
            gain = generic["time_diff_improvement_vs_shortest"]
            fastest = stats.get("fastest")
            reachable = f" (fastest path, the bound: {fastest['time_diff_improvement_vs_shortest']:.0%})" if fastest else ""
            check(period, "generic: mean |Ta-Ti| better than shortest distance", gain, f">= {TIME_DIFF_GAIN_GOAL:.0%}{reachable}", gain >= TIME_DIFF_GAIN_GOAL)
            gain = generic["route_time_diff_improvement_vs_shortest"]
            check(period, "generic: mean |Ta-Ti(route)| (the route's own delay) better than shortest distance", gain,
                  f">= {TIME_DIFF_GAIN_GOAL:.0%}", gain >= TIME_DIFF_GAIN_GOAL)
            vs = generic.get("realized_vs_shortest")
            if vs:
                check(period, "generic: realized travel time (s) below shortest distance's", vs["realized_mean_s"],
                      f"< {vs['baseline_realized_mean_s']:.1f} ({_paired_realized_note(vs)}; from the request, with the departure delay: "
                      f"{vs['request_to_arrival_mean_s']:.1f} against {vs['baseline_request_to_arrival_mean_s']:.1f})",
                      vs["pairs"] > 0 and vs["realized_mean_s"] < vs["baseline_realized_mean_s"])
        for name, margin in PAPER_SATISFACTION_GAIN.items():
            model = stats.get(name)
            if not (model and generic):
                continue
            gain = model["satisfaction_improvement_vs_generic"][name]
            ceiling = stats.get(f"most-satisfying[{name}]")
            reachable = f"; most satisfying of the K candidates, the bound: {ceiling['satisfaction_improvement_vs_generic'][name]:.0%}" if ceiling else ""
            check(period, f"{name}: satisfaction gain over generic", gain, f">= {margin:.0%} (paper{reachable})", gain >= margin)
            vs = model.get("realized_vs_generic")
            if not vs:
                continue
            budgeted = stats.get(within_budget_name(name, REALIZED_WITHIN_OF_GENERIC))
            budget_vs = budgeted.get("realized_vs_generic") if budgeted else None
            trade = (
                f"; most satisfying candidate within +{REALIZED_WITHIN_OF_GENERIC:.0%} of the fastest Ta: "
                f"{budgeted['satisfaction_improvement_vs_generic'][name]:+.0%} satisfaction, "
                f"{budget_vs['realized_ratio']:+.0%} realized (paired on {budget_vs['pairs']})"
                if budgeted and budget_vs else ""
            )
            check(period, f"{name}: realized travel time against generic", vs["realized_ratio"],
                  f"<= +{REALIZED_WITHIN_OF_GENERIC:.0%} ({_paired_realized_note(vs)}; from the request, with the departure delay: "
                  f"{vs['request_to_arrival_ratio']:+.0%}{trade})",
                  vs["pairs"] > 0 and vs["realized_ratio"] <= REALIZED_WITHIN_OF_GENERIC)
        greedy = stats.get("greedy-best-of-k")
        if generic and greedy:
            check(period, "generic: mean reward (generic weights) at least greedy best-of-K's", generic["mean_reward_generic_weights"],
                  f">= {greedy['mean_reward_generic_weights']:.3f}{_paired_note(generic)}",
                  generic["mean_reward_generic_weights"] >= greedy["mean_reward_generic_weights"])
        for name in PAPER_SATISFACTION_GAIN:
            model, greedy_pref = stats.get(name), stats.get(f"greedy-best-of-k[{name}]")
            if model and greedy_pref:
                mine, greedy_reward = model["mean_reward_preference_weights"][name], greedy_pref["mean_reward_preference_weights"][name]
                check(period, f"{name}: mean reward (its weights) at least greedy best-of-K's under them", mine,
                      f">= {greedy_reward:.3f}{_paired_note(model)}", mine >= greedy_reward)
    return checks


def _paired_realized_note(vs: dict[str, object]) -> str:
    """"paired on the 140 requests that arrived under both (arrived 95% against 97%)"."""
    return f"paired on the {vs['pairs']} requests that arrived under both (arrived {vs['arrived_share']:.0%} against {vs['baseline_arrived_share']:.0%})"


def _paired_note(stats: dict[str, object]) -> str:
    """"; paired difference −0.002, 95 % CI [−0.005, +0.001]" for a goal's bound, when measured."""
    paired = stats.get("vs_greedy")
    if not paired:
        return ""
    note = f"; paired difference {paired['mean_difference']:+.4f}"  # type: ignore[index]
    if paired["ci95"]:  # type: ignore[index]
        low, high = paired["ci95"]  # type: ignore[index]
        note += f", 95 % CI [{low:+.4f}, {high:+.4f}] over {paired['episodes']} episodes"  # type: ignore[index]
    if "other_route_share" in paired:  # type: ignore[operator]
        note += f"; another route than greedy's on {paired['other_route_share']:.1%} of requests"  # type: ignore[index]
    return note


def render_markdown(report: dict[str, object]) -> str:
    lines = [f"# Evaluation on `{report['scenario']}`", "", f"{report['seeds']} seeds x {report['requests_per_episode']} requests per policy and period; bundles: {', '.join(report['bundles'])}.", ""]  # type: ignore[arg-type]
    transferred = report.get("transferred") or {}
    if transferred:
        lines += ["**Transfer:** " + ", ".join(f"{ref} was trained on network {fp[:12]}…" for ref, fp in transferred.items()) + f" (this one: {str(report['fingerprint'])[:12]}…).", ""]  # type: ignore[union-attr]
    lines += [
        "Ti is the request's ideal time (the least free-flow time between its junctions, the reward's Ti); Ti(route) is the",
        "chosen route's own free-flow time, so |Ta − Ti(route)| is the delay it meets. Ta is the estimate planned on;",
        "realized is tripinfo's duration of the routed vehicle, from its insertion into the network to its arrival;",
        "realized / Ta sums both over the vehicles that arrived: how far the ETA planned on is from what they drove.",
        "Depart delay is tripinfo's departDelay, the wait for room on the first road before the insertion (mean over",
        "the arrived vehicles; the share that waited at all in brackets).",
        "",
        "Every policy answers the same requests, so the \"vs shortest (means)\" columns (1 − the policy's mean |Ta − Ti|,",
        "or mean |Ta − Ti(route)|, over shortest distance's) and the satisfaction \"vs generic (means)\" columns compare",
        "means over all requests. Realized times exist only for the vehicles that arrived within the drain limit, and a policy that",
        "strands more slow vehicles would have the lower mean: \"realized mean s\" (and realized / Ta, depart delay) are",
        "each policy's own arrived vehicles, descriptive only, while \"realized vs generic (paired)\" compares the realized",
        "mean with the generic model's over the requests that arrived under both (their number in brackets), as the",
        "realized-time goals do.",
        "",
    ]
    generic_name = report.get("generic_policy", "generic")
    for period, stats in report["periods"].items():  # type: ignore[union-attr]
        prefs = sorted(next(iter(stats.values()))["satisfaction"])
        lines += [f"## {period}", ""]
        head = ("| policy | mean reward (generic ω) | median \\|Ta−Ti\\| s | p80 \\|Ta−Ti\\| s | vs shortest (means) | "
                "median \\|Ta−Ti(route)\\| s | vs shortest (means) | realized mean s | realized vs generic (paired) | realized / Ta | "
                "depart delay s | arrived | decision ms |")
        lines += [head, "|" + "---|" * 13]
        for name, s in stats.items():
            vs = s.get("realized_vs_generic")
            paired = f"{vs['realized_ratio']:+.1%} ({vs['pairs']})" if vs else ("(baseline)" if name == generic_name else "")
            lines.append(
                f"| {name} | {s['mean_reward_generic_weights']:.3f} | {s['time_diff_median_s']:.1f} | {s['time_diff_p80_s']:.1f} | "
                f"{s.get('time_diff_improvement_vs_shortest', float('nan')):+.1%} | {s['route_time_diff_median_s']:.1f} | "
                f"{s.get('route_time_diff_improvement_vs_shortest', float('nan')):+.1%} | {s['realized_time_mean_s']:.1f} | {paired} | "
                f"{s.get('realized_over_eta', float('nan')):.2f} | {s['depart_delay_mean_s']:.1f} ({s['delayed_departure_share']:.0%}) | "
                f"{s['arrived_share']:.0%} | {s['decision_ms_median']:.2f} |"
            )
        if prefs:
            lines += ["", "| policy | " + " | ".join(f"r_p[{p}] | S_e>0.5 [{p}] | vs generic (means) [{p}] | reward [{p}]" for p in prefs) + " |"]
            lines += ["|---|" + "---|---|---|---|" * len(prefs)]
            for name, s in stats.items():
                cells = []
                for p in prefs:
                    imp = s.get("satisfaction_improvement_vs_generic", {}).get(p, float("nan"))
                    reward = s.get("mean_reward_preference_weights", {}).get(p, float("nan"))
                    cells.append(f"{s['satisfaction'][p]:.3f} | {s['satisfied_edge_share'][p]:.1%} | {imp:+.1%} | {reward:.3f}")
                lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines.append("")
    checks = report.get("goals") or goal_checks(report)
    if checks:
        lines += [
            "## Goals",
            "",
            "The realized-time goals are paired: each compares the two policies' realized times over the requests",
            "whose vehicles arrived under both (seed and request index), and the bound gives that number and each policy's",
            "arrived share.",
            "",
            "| period | goal | measured | bound | met |",
            "|---|---|---|---|---|",
        ]
        for c in checks:  # type: ignore[union-attr]
            goal = str(c["goal"]).replace("|", "\\|")
            lines.append(f"| {c['period']} | {goal} | {c['measured']:.4f} | {c['bound']} | {'yes' if c['met'] else '**no**'} |")
        missed = [c for c in checks if not c["met"]]  # type: ignore[union-attr]
        lines += ["", f"{len(checks) - len(missed)} of {len(checks)} met." + (" Not met: " + "; ".join(f"{c['period']} {c['goal']}" for c in missed) + "." if missed else ""), ""]
    return "\n".join(lines)


def _draw_roads(ax: "matplotlib.axes.Axes", net: RoadNetwork) -> None:
    """The network in light grey, line width growing with the lanes."""
    for shape, lanes in zip(net.edge_shapes, net.lanes):
        ax.plot(shape[:, 0], shape[:, 1], color="0.8", lw=0.6 + 0.9 * int(lanes), solid_capstyle="round", zorder=1)


def route_map(scenario: Scenario, records: list[RequestRecord], path: Path, names: tuple[str, str] = ("dpm-v1", "dpm-v2")) -> dict[str, object] | None:
    """The paper's Figs. 3/5: the network, and the routes two preference models choose for one pair.

    Picks the request where the two models' routes differ most in their share of two-lane roads.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    net = scenario.network
    by_key: dict[tuple[str, int, int], dict[str, RequestRecord]] = {}
    for r in records:
        if r.policy in names:
            by_key.setdefault((r.period, r.seed, r.index), {})[r.policy] = r
    best, best_score = None, -1.0
    for key, pair in by_key.items():
        if len(pair) == 2 and pair[names[0]].edges != pair[names[1]].edges:
            a, b = (np.asarray(pair[n].edges) for n in names)
            score = abs(float((net.lanes[a] == 2).mean()) - float((net.lanes[b] == 2).mean()))
            if score > best_score:
                best, best_score = pair, score
    if best is None:
        return None
    fig, ax = plt.subplots(figsize=(7, 6), dpi=120)
    _draw_roads(ax, net)
    styles = {names[0]: ("saddlebrown", 5.0), names[1]: ("black", 2.2)}
    for name in names:
        colour, width = styles[name]
        edges = best[name].edges
        for e in edges:
            shape = net.edge_shapes[e]
            ax.plot(shape[:, 0], shape[:, 1], color=colour, lw=width, zorder=2)
        lanes = np.asarray([net.lanes[e] for e in edges])
        ax.plot([], [], color=colour, lw=width, label=f"{name}: {len(edges)} roads, {np.mean(lanes == 2):.0%} two-lane, {np.mean(lanes == 1):.0%} one-lane")
    first = best[names[0]]
    for j, marker in ((first.source, "o"), (first.destination, "s")):
        ax.plot(*net.junction_xy[j], marker, color="tab:red", ms=9, zorder=3)
    ax.set_aspect("equal")
    ax.set_axis_off()
    ax.legend(loc="lower left", fontsize=8)
    ax.set_title(f"Same request, two preference models ({first.period}); line width = lanes")
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
    return {
        "period": first.period,
        "seed": first.seed,
        "source": net.junction_ids[first.source],
        "destination": net.junction_ids[first.destination],
        **{name: [net.edge_ids[e] for e in best[name].edges] for name in names},
    }


SIGNAL_SCENARIOS_S = (120.0, 15.0)
"""Seconds to green of the red light in the paper's two Fig. 3 scenarios (120 s, and under 20 s)."""


def signal_route_map(
    scenario: Scenario, bundle: LoadedBundle, path: Path, *, k: int = 4, tries: int = 400, seed: int = 0
) -> dict[str, object]:
    """The paper's Fig. 3: one request whose direct route crosses a traffic light, planned by the
    model twice on otherwise empty roads: with the light red for another 120 s, and red for 15 s.

    Seeded random requests are tried until one is found where the model leaves the direct route
    for the long red and keeps it for the short one; the result says whether one was found.
    """
    net = scenario.network
    qnet = _qnet_of(bundle)
    generator, features = CandidateGenerator(net), FeatureBuilder(net)
    model_candidate_x = _candidate_x_builder(bundle)
    free = Snapshot.free_flow(net)

    def choose(snapshot: Snapshot, source: int, destination: int) -> CandidatePath:
        paths = generator.candidates(source, destination, snapshot, k)
        masks, valid = candidate_masks(paths, net.num_edges, k)
        candidate_x = model_candidate_x(net, snapshot, paths, generator.ideal_time(source, destination), k)
        with torch.no_grad():
            q = qnet(features.build(snapshot, source, destination), masks, valid, candidate_x=candidate_x)
        return paths[int(torch.argmax(q[: len(paths)]))]

    def red(edge: int, seconds: float) -> Snapshot:
        state, to_green = free.signal_state.copy(), free.time_to_green.copy()
        state[edge], to_green[edge] = SIGNAL_RED, seconds
        return replace(free, signal_state=state, time_to_green=to_green)

    rng = np.random.default_rng(seed)
    found = None
    for _ in range(tries):
        source, destination = (int(v) for v in rng.choice(net.num_junctions, size=2, replace=False))
        try:
            direct = choose(free, source, destination)
        except UnreachableError:
            continue
        lights = [int(e) for e in direct.edges[:-1] if net.signalised[e]]  # the last edge crosses no junction
        if not lights:
            continue
        light = lights[0]
        long_red, short_red = (choose(red(light, s), source, destination) for s in SIGNAL_SCENARIOS_S)
        if light not in long_red.edges and light in short_red.edges:
            found = (source, destination, light, long_red, short_red)
            break
    if found is None:
        return {"found": False, "tries": tries, "note": f"no request in {tries} where the model avoids a 120 s red and keeps a 15 s one"}
    source, destination, light, long_red, short_red = found

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 5.5), dpi=120)
    for ax, route, seconds, number in zip(axes, (long_red, short_red), SIGNAL_SCENARIOS_S, (1, 2)):
        _draw_roads(ax, net)
        for e in route.edges:
            ax.plot(net.edge_shapes[e][:, 0], net.edge_shapes[e][:, 1], color="tab:blue", lw=3.5, zorder=2)
        ax.plot(*net.junction_xy[int(net.edge_to[light])], "o", color="tab:red", ms=13, mfc="none", mew=2.5, zorder=4)
        for j, marker in ((source, "o"), (destination, "s")):
            ax.plot(*net.junction_xy[j], marker, color="black", ms=8, zorder=3)
        ax.set_title(f"scenario {number}: red for {seconds:.0f} s more; Ta {route.actual_time:.0f} s, {route.length_m:.0f} m", fontsize=9)
        ax.set_aspect("equal")
        ax.set_axis_off()
    fig.suptitle(f"{bundle.manifest.ref}, one request on empty roads: the direct route's light (red circle) red for another 120 s, or 15 s")
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
    return {
        "found": True,
        "source": net.junction_ids[source],
        "destination": net.junction_ids[destination],
        "light_edge": net.edge_ids[light],
        "red_120s": {"edges": long_red.edge_ids(net), "eta_s": long_red.actual_time, "length_m": long_red.length_m},
        "red_15s": {"edges": short_red.edge_ids(net), "eta_s": short_red.actual_time, "length_m": short_red.length_m},
    }


def plot_time_diff_cdf(records: list[RequestRecord], path: Path) -> None:
    """CDF of |Ta - Ti| per policy (the paper mentions it without showing it)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=120)
    for name in dict.fromkeys(r.policy for r in records):
        if name.startswith("greedy-best-of-k["):
            continue
        diff = np.sort([abs(r.actual_time - r.ideal_time) for r in records if r.policy == name])
        ax.plot(diff, np.arange(1, len(diff) + 1) / len(diff), label=name)
    ax.set_xlabel("|Ta - Ti| (s)")
    ax.set_ylabel("share of requests")
    ax.set_xlim(left=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
