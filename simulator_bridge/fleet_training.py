"""Closed-loop fine-tuning: the route agent learns from trips that its own choices slow down.

An episode is the closed-loop evaluation's demand (``closed_loop.episode_demand``: the period's
background plus a share p of the window's trips, routed), run in one process without a service.
Each routed trip asks the policy at its scheduled departure, drives the chosen candidate
unchanged, and its transition is rewarded when it arrives: the paper's reward of the route with
the *realized* trip time as Ta (scheduled departure to arrival, so the wait to enter a jammed road
counts; a trip not home by the drain limit counts up to it). Sending everyone down one road then
costs the later trips, which is what open-loop training cannot show (docs/closed-loop.md).

Each transition is terminal (a contextual bandit: the TD target is the reward itself), because
the reward already holds what the choice led to. Candidates are the planner's, with its load
charge, and model inputs come from ``models.features.candidate_inputs``, as in serving.
"""

from __future__ import annotations

import json
import math
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from models.atomic_write import write_atomic
from models.bundle import LoadedBundle, TrainingSummary, q_network, save_bundle, utc_now
from models.dqn import DQNAgent, DQNConfig, ReplayBuffer, RouteObservation
from models.features import FeatureBuilder, candidate_inputs
from models.network import RoadNetwork
from models.paths import CandidateGenerator, CandidatePath
from models.qnet import QNetConfig
from models.rewards import RewardWeights, candidate_rewards, route_reward_from_snapshot
from models.snapshot import Snapshot
from models.travel_time import TravelTimeSmoother
from simulator_bridge.closed_loop import ClosedLoopConfig, TripOutcome, TripTracker, episode_demand, trip_time_at_limit, write_demand
from simulator_bridge.errors import TrainConfigError
from simulator_bridge.scenario import Scenario
from simulator_bridge.simulation import Simulation

FLEET_POLICIES = ("model", "greedy", "fastest")

FutureUsage = Literal["all", "routed"]
"""Whose remaining routes a snapshot's ``future_usage`` counts in a fleet episode: every running
vehicle's (SUMO knows them all) or only the routed vehicles' (all that a node knows)."""


@dataclass(frozen=True)
class FleetTrainConfig:
    """One closed-loop fine-tuning run of a generic bundle."""

    period: str = "evening"
    """Scenario period whose demand is driven."""
    scales: tuple[float, ...] = (1.0, 1.3)
    """Demand scales (``closed_loop.scale_trips``); episode i uses scales[i % len]."""
    shares: tuple[float, ...] = (0.3, 0.6, 1.0)
    """Routed shares p; episode i uses shares[(i // len(scales)) % len]."""
    episodes: int = 30
    """Training episodes."""
    seed: int = 6000
    """Episode i drives seed + i; keep clear of the seeds the evaluation uses."""
    window_s: float = 600.0
    """Trips departing this long after the period's reference time are routed or background."""
    drain_s: float = 600.0
    """Simulated time after the window for the trips to arrive."""
    k: int = 4
    """Candidates per request."""
    load_charge_s: float = 0.6
    """The candidate search's load charge (``Settings.load_charge_s``): train on what serving sees."""
    epsilon: float = 0.1
    """ε-greedy exploration over the candidates (the parent already ranks them well)."""
    learning_rate: float = 1e-4
    """Adam step size; small, as this fine-tunes a trained network on noisy realized rewards."""
    batch_size: int = 32
    """Transitions per gradient step."""
    updates_per_episode: int = 120
    """Gradient steps after each episode, on the replay of every episode so far."""
    buffer_size: int = 20_000
    """Replay capacity in transitions (one per routed trip)."""
    version: int | None = None
    """Version number written into the bundle; None: the parent's + 1 (the registry refuses an
    upload whose version it already holds)."""
    save_every: int = 6
    """The bundle and the log are rewritten after every this many episodes, so a stopped run keeps them."""

    def __post_init__(self) -> None:
        if not self.scales or any(not 0 < s <= 10 for s in self.scales):
            raise TrainConfigError(f"FleetTrainConfig.scales must be demand scales in (0, 10], got {self.scales}")
        if not self.shares or any(not 0 < p <= 1 for p in self.shares):
            raise TrainConfigError(f"FleetTrainConfig.shares must be routed shares in (0, 1], got {self.shares}")
        for name in ("episodes", "k", "batch_size", "updates_per_episode", "buffer_size", "save_every"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise TrainConfigError(f"FleetTrainConfig.{name} must be a positive integer, got {value!r}")
        if self.version is not None and (isinstance(self.version, bool) or not isinstance(self.version, int) or self.version < 1):
            raise TrainConfigError(f"FleetTrainConfig.version must be None or a positive integer, got {self.version!r}")
        if not (0 <= self.epsilon <= 1 and self.learning_rate > 0 and self.window_s > 0 and self.drain_s >= 0 and math.isfinite(self.load_charge_s) and self.load_charge_s >= 0):
            raise TrainConfigError("FleetTrainConfig: epsilon must be in [0, 1], learning_rate and window_s > 0, drain_s and load_charge_s >= 0")

    def episode_setting(self, episode: int) -> tuple[float, float, int]:
        """(scale, share, seed) of training episode ``episode`` (0-based)."""
        scale = self.scales[episode % len(self.scales)]
        share = self.shares[(episode // len(self.scales)) % len(self.shares)]
        return scale, share, self.seed + episode


@dataclass
class FleetRequest:
    """One routed trip's request: what the policy saw and what it chose."""

    vehicle_id: str
    scheduled_s: float
    ideal_time: float
    snapshot: Snapshot
    candidates: list[CandidatePath]
    observation: RouteObservation | None
    action: int = 0


Policy = Callable[[FleetRequest], int]
"""Chooses a candidate index for a request."""


@dataclass
class FleetEpisode:
    """What one in-process closed-loop episode gave: every routed trip and the city."""

    scale: float
    share: float
    seed: int
    policy: str
    routed: list[dict] = field(default_factory=list)
    """Per routed trip: vehicle_id, scheduled_s, ideal_time, chosen Ta, trip_time_s (scheduled departure
    to arrival, or to the limit), arrived, duration_s (insertion to arrival, arrived trips)."""
    city_trip_time_s: float = math.nan
    """Mean trip time at the limit of every trip of the window, routed or not."""
    wall_s: float = 0.0

    def summary(self) -> dict[str, float | int | str]:
        durations = [r["duration_s"] for r in self.routed if r["arrived"]]
        return {
            "scale": self.scale,
            "share": self.share,
            "seed": self.seed,
            "policy": self.policy,
            "routed": len(self.routed),
            "arrived": float(np.mean([r["arrived"] for r in self.routed])) if self.routed else math.nan,
            "realized_mean_s": float(np.mean(durations)) if durations else math.nan,
            "trip_time_at_limit_s": float(np.mean([r["trip_time_s"] for r in self.routed])) if self.routed else math.nan,
            "city_trip_time_s": self.city_trip_time_s,
            "wall_s": round(self.wall_s, 1),
        }


def run_fleet_episode(
    scenario: Scenario,
    period: str,
    *,
    scale: float,
    share: float,
    seed: int,
    window_s: float,
    drain_s: float,
    generator: CandidateGenerator,
    features: FeatureBuilder | None,
    weights: RewardWeights,
    k: int,
    policy: Policy,
    policy_name: str,
    on_arrival: Callable[[FleetRequest, float], None] | None = None,
    future_usage: FutureUsage = "all",
) -> FleetEpisode:
    """One episode: route the share ``share`` of the window's trips with ``policy`` at their
    departure; ``on_arrival(request, trip_time_s)`` sees every routed trip once, when it arrives
    or, for one still driving, at the drain limit. ``features`` None skips the model inputs.
    ``future_usage`` "routed" plans on snapshots whose ``future_usage`` counts only the routed
    vehicles' routes (what a node knows), "all" on SUMO's count of every vehicle's."""
    network = scenario.network
    config = ClosedLoopConfig(period=period, shares=(share,), window_s=window_s, drain_s=drain_s)
    demand = episode_demand(scenario, config, scale, seed, share)
    routed_ids = {t.vehicle_id for t in demand.routed}
    started = time.perf_counter()
    pending = list(demand.routed)
    requests: dict[str, FleetRequest] = {}
    outcomes = {
        t.vehicle_id: TripOutcome(t.vehicle_id, t.vehicle_id in routed_ids, t.depart_s)
        for t in demand.trips if demand.window[0] <= t.depart_s < demand.window[1]
    }  # fmt: skip
    end_s = demand.window[1] + drain_s

    def arrived(vehicle_id: str, arrived_s: float) -> None:
        request = requests.get(vehicle_id)
        if request is not None and on_arrival is not None:
            on_arrival(request, arrived_s - request.scheduled_s)

    tracker = TripTracker(outcomes, on_arrived=arrived)
    smoother = TravelTimeSmoother(network)
    with tempfile.TemporaryDirectory(prefix="edgeroute-fleet-train-") as tmp:
        route_file = Path(tmp) / "background.rou.xml"
        write_demand(route_file, [t for t in demand.trips if t.vehicle_id not in routed_ids], rerouting=demand.background_rerouting)
        vtypes = [p for p in scenario.demand_files(period) if p.name.endswith(".add.xml")]
        with Simulation(scenario, period, seed=seed, demand_files=[*vtypes, route_file]) as sim:
            while sim.sim_time < end_s:
                sim.step()
                tracker.after_step()
                now = sim.sim_time
                snapshot = smoother.update(sim.read_snapshot())
                if future_usage == "routed" and pending and pending[0].depart_s <= now:
                    snapshot = replace(snapshot, future_usage=sim.future_usage_of(routed_ids)).freeze()
                while pending and pending[0].depart_s <= now:
                    trip = pending.pop(0)
                    source = int(network.edge_from[network.edge_index[trip.edges[0]]])
                    destination = int(network.edge_to[network.edge_index[trip.edges[-1]]])
                    candidates = generator.candidates(source, destination, snapshot, k=k)
                    ideal_time = generator.ideal_time(source, destination)
                    observation = None
                    if features is not None:
                        masks, valid, candidate_x = candidate_inputs(weights, network, snapshot, candidates, ideal_time, k)
                        observation = RouteObservation(features.build(snapshot, source, destination), masks, valid, candidate_x)
                    request = FleetRequest(trip.vehicle_id, trip.depart_s, ideal_time, snapshot, candidates, observation)
                    request.action = int(policy(request))
                    sim.add_vehicle(trip.vehicle_id, candidates[request.action].edge_ids(network), type_id=trip.type_id)
                    requests[trip.vehicle_id] = request
    outcome = FleetEpisode(scale, share, seed, policy_name)
    for vid, request in requests.items():
        trip = outcomes[vid]
        trip_time = trip_time_at_limit(trip, end_s)
        if trip.arrived_s is None and on_arrival is not None:
            on_arrival(request, trip_time)
        outcome.routed.append(
            {
                "vehicle_id": vid,
                "scheduled_s": request.scheduled_s,
                "ideal_time": request.ideal_time,
                "actual_time": request.candidates[request.action].actual_time,
                "trip_time_s": trip_time,
                "arrived": trip.arrived_s is not None,
                "duration_s": trip.duration_s,
            }
        )
    outcome.city_trip_time_s = float(np.mean([trip_time_at_limit(t, end_s) for t in outcomes.values()])) if outcomes else math.nan
    outcome.wall_s = time.perf_counter() - started
    return outcome


def realized_reward(weights: RewardWeights, scenario: Scenario, request: FleetRequest, trip_time_s: float) -> float:
    """The paper's reward of the chosen route with the realized trip time as Ta."""
    path = request.candidates[request.action]
    breakdown = route_reward_from_snapshot(
        weights, scenario.network, request.snapshot, path.edges, ideal_time=request.ideal_time, actual_time=max(trip_time_s, 1e-3)
    )
    return float(breakdown.total)


def policies(agent: DQNAgent | None, weights: RewardWeights, network: RoadNetwork) -> dict[str, Policy]:
    """The in-process stand-ins of the node's route choices: the model's Q-values (``agent``),
    greedy best-of-K on the immediate reward, and the fastest candidate."""
    chosen: dict[str, Policy] = {
        "greedy": lambda r: int(np.argmax(candidate_rewards(weights, network, r.snapshot, r.candidates, ideal_time=r.ideal_time))),
        "fastest": lambda r: int(np.argmin([p.actual_time for p in r.candidates])),
    }
    if agent is not None:
        chosen["model"] = lambda r: agent.greedy_action(r.observation)  # type: ignore[arg-type]
    return chosen


def fine_tune(scenario: Scenario, parent: LoadedBundle, config: FleetTrainConfig, out_dir: Path, *, bundle_id: str = "generic", log: Callable[[str], None] = print) -> Path:
    """Fine-tune ``parent`` (a generic bundle) in the closed loop; writes ``<out_dir>/<bundle_id>.bundle``
    and ``<bundle_id>.fleet-train.json`` (every episode's summary and the losses)."""
    if parent.manifest.kind != "generic":
        raise TrainConfigError(f"closed-loop fine-tuning starts from a generic bundle, got {parent.manifest.kind} {parent.manifest.id!r}")
    version = parent.manifest.version + 1 if config.version is None else config.version
    if version <= parent.manifest.version:
        raise TrainConfigError(f"the fine-tuned bundle needs a version above its parent's ({parent.manifest.ref}), got {version}")
    out_dir.mkdir(parents=True, exist_ok=True)
    weights = parent.manifest.weights()
    torch.set_num_threads(1)
    dqn = DQNConfig(seed=config.seed, learning_rate=config.learning_rate, batch_size=config.batch_size, buffer_size=config.buffer_size, gamma=0.0, learning_starts=0)
    agent = DQNAgent(dqn, QNetConfig.from_dict(parent.manifest.architecture))
    agent.load_q_weights(q_network(parent).state_dict())
    buffer = ReplayBuffer(config.buffer_size, seed=config.seed)
    rng = np.random.default_rng(config.seed)
    network = scenario.network
    generator = CandidateGenerator(network, load_charge_s=config.load_charge_s)
    features = FeatureBuilder(network)

    def explore(request: FleetRequest) -> int:
        return agent.act(request.observation, config.epsilon, rng)  # type: ignore[arg-type]

    rewards: list[list[float]] = []

    def remember(request: FleetRequest, trip_time_s: float) -> None:
        reward = realized_reward(weights, scenario, request, trip_time_s)
        rewards[-1].append(reward)
        buffer.add(request.observation, request.action, reward, request.observation, True)  # type: ignore[arg-type]

    rows: list[dict] = []
    started = time.perf_counter()
    path = out_dir / f"{bundle_id}.bundle"

    def save() -> None:
        wall = time.perf_counter() - started
        training = TrainingSummary(
            episodes=len(rows),
            # No separate evaluation runs: the mean realized reward of the last episodes' trips.
            best_eval_reward=round(float(np.mean([r for episode in rewards[-config.save_every:] for r in episode] or [0.0])), 6),
            seed=config.seed,
            date=utc_now(),
            scenario=scenario.root.name,
            period=config.period,
            episodes_per_minute=round(len(rows) / (wall / 60.0), 3),
            parent=parent.manifest.ref,
        )
        manifest = parent.manifest.model_copy(update={"version": version, "training": training})
        save_bundle(path, manifest, {k: v.clone() for k, v in agent.q_network.state_dict().items()})
        log_json = {"config": asdict(config), "parent": parent.manifest.ref, "wall_s": round(wall, 1), "episodes": rows}
        write_atomic(out_dir / f"{bundle_id}.fleet-train.json", json.dumps(log_json, indent=1))

    for episode in range(config.episodes):
        scale, share, seed = config.episode_setting(episode)
        rewards.append([])
        result = run_fleet_episode(
            scenario, config.period, scale=scale, share=share, seed=seed, window_s=config.window_s, drain_s=config.drain_s,
            generator=generator, features=features, weights=weights, k=config.k, policy=explore, policy_name="model",
            on_arrival=remember,
        )  # fmt: skip
        losses = [agent.update(buffer.sample(config.batch_size))["loss"] for _ in range(config.updates_per_episode)] if len(buffer) >= config.batch_size else []
        rows.append(
            {**result.summary(), "episode": episode, "mean_reward": float(np.mean(rewards[-1])) if rewards[-1] else math.nan,
             "loss": float(np.mean(losses)) if losses else math.nan, "buffer": len(buffer)}
        )  # fmt: skip
        log(json.dumps(rows[-1]))
        if (episode + 1) % config.save_every == 0 or episode + 1 == config.episodes:
            save()
    return path


def compare(
    scenario: Scenario,
    bundle: LoadedBundle,
    *,
    period: str,
    scales: Sequence[float],
    shares: Sequence[float],
    seeds: Sequence[int],
    window_s: float = 600.0,
    drain_s: float = 600.0,
    load_charge_s: float = 0.6,
    policy_names: Sequence[str] = FLEET_POLICIES,
    future_usage: FutureUsage = "all",
    log: Callable[[str], None] = print,
) -> list[dict]:
    """Every policy on the same in-process episodes: ``model`` (``bundle``'s Q-values) and ``greedy``
    on the load-charged candidates, ``fastest`` on the live state alone (the peer).
    ``future_usage``: whose routes the charge and the model see (``run_fleet_episode``)."""
    network = scenario.network
    weights = bundle.manifest.weights()
    agent = DQNAgent(DQNConfig(), QNetConfig.from_dict(bundle.manifest.architecture))
    agent.load_q_weights(q_network(bundle).state_dict())
    chosen = policies(agent, weights, network)
    charged, plain = CandidateGenerator(network, load_charge_s=load_charge_s), CandidateGenerator(network)
    features = FeatureBuilder(network)
    rows = []
    for scale in scales:
        for share in shares:
            for seed in seeds:
                for name in policy_names:
                    result = run_fleet_episode(
                        scenario, period, scale=scale, share=share, seed=seed, window_s=window_s, drain_s=drain_s,
                        generator=plain if name == "fastest" else charged, features=features if name == "model" else None,
                        weights=weights, k=bundle.manifest.k, policy=chosen[name], policy_name=name, future_usage=future_usage,
                    )  # fmt: skip
                    rows.append(result.summary())
                    log(json.dumps(rows[-1]))
    return rows


HEAVY_ARRIVED_SHARE = 0.9
"""Heavy demand is the largest scale at which at least this share of the fastest path's routed
vehicles still arrive by the drain limit (issue #15's definition)."""


def search_heavy_scale(
    scenario: Scenario,
    period: str,
    *,
    share: float = 0.3,
    seeds: Sequence[int] = (5000, 5001),
    scales: Sequence[float] = tuple(round(1.0 + 0.1 * i, 1) for i in range(11)),
    window_s: float = 600.0,
    drain_s: float = 600.0,
    log: Callable[[str], None] = print,
) -> dict:
    """Raise the demand scale until the fastest path's routed vehicles (share ``share``, in
    process) arrive less than ``HEAVY_ARRIVED_SHARE`` of the time, averaged over ``seeds``; the
    heavy scale is the last one that held. Returns the record ``record_heavy_scale`` stores."""
    network = scenario.network
    generator = CandidateGenerator(network)
    weights = RewardWeights.GENERIC
    fastest = policies(None, weights, network)["fastest"]
    tried: list[dict] = []
    heavy: float | None = None
    for scale in sorted(scales):
        arrived = []
        for seed in seeds:
            result = run_fleet_episode(
                scenario, period, scale=scale, share=share, seed=seed, window_s=window_s, drain_s=drain_s,
                generator=generator, features=None, weights=weights, k=1, policy=fastest, policy_name="fastest",
            )  # fmt: skip
            arrived.append(result.summary()["arrived"])
        tried.append({"scale": scale, "arrived": float(np.mean(arrived))})
        log(json.dumps(tried[-1]))
        if tried[-1]["arrived"] < HEAVY_ARRIVED_SHARE:
            break
        heavy = scale
    if heavy is None:
        raise TrainConfigError(
            f"even scale {min(scales)} leaves under {HEAVY_ARRIVED_SHARE:.0%} of the fastest path's routed vehicles arriving "
            f"in period {period!r}: the calibrated demand already gridlocks; rebuild the scenario or try lower scales"
        )
    return {
        "heavy_scale": heavy, "arrived_at_least": HEAVY_ARRIVED_SHARE, "share": share, "seeds": list(seeds),
        "window_s": window_s, "drain_s": drain_s, "tried": tried, "date": utc_now().isoformat(),
    }  # fmt: skip


def record_heavy_scale(scenario: Scenario, period: str, record: dict) -> None:
    """Store ``record`` as ``periods.<period>.heavy`` in the scenario's scenario.json (atomically)."""
    meta = json.loads((scenario.root / "scenario.json").read_text())
    meta["periods"][period]["heavy"] = record
    write_atomic(scenario.root / "scenario.json", json.dumps(meta, indent=2) + "\n")


def recorded_heavy_scale(scenario: Scenario, period: str) -> float:
    """The heavy scale ``edgeroute fleet heavy`` recorded for ``period``; TrainConfigError when none is."""
    return float(recorded_heavy(scenario, period)["heavy_scale"])


def recorded_heavy(scenario: Scenario, period: str) -> dict:
    """The whole record of ``fleet heavy`` for ``period`` (its scale, and the window and drain it
    was found with); TrainConfigError when there is none."""
    record = scenario.meta.get("periods", {}).get(period, {}).get("heavy")
    if not record:
        raise TrainConfigError(
            f"scenario {scenario.root} has no heavy demand level for period {period!r}: run "
            f"`edgeroute fleet heavy --scenario {scenario.root} --period {period}`, or pass --levels NAME=SCALE,..."
        )
    return record


def summarise_compare(rows: Sequence[dict], baseline: str = "fastest") -> list[dict]:
    """Per (scale, share, policy): the mean over seeds of each episode measure, and for the
    measures over every routed trip (trip time at the limit, the city's) the mean difference from
    ``baseline`` on the same seeds, with a 95% t-interval over the seeds. The realized time is over
    the trips that arrived, which differ between policies, so it gets no difference."""
    from scipy import stats

    measures = ("realized_mean_s", "trip_time_at_limit_s", "city_trip_time_s", "arrived")
    cells: dict[tuple[float, float, str], dict[int, dict]] = {}
    for row in rows:
        cells.setdefault((row["scale"], row["share"], row["policy"]), {})[row["seed"]] = row
    out = []
    for (scale, share, policy), by_seed in sorted(cells.items()):
        base = cells.get((scale, share, baseline), {})
        cell: dict = {"scale": scale, "share": share, "policy": policy, "seeds": sorted(by_seed)}
        for measure in measures:
            cell[measure] = float(np.mean([r[measure] for r in by_seed.values()]))
            diffs = [r[measure] - base[seed][measure] for seed, r in by_seed.items() if seed in base]
            if policy != baseline and diffs and measure in ("trip_time_at_limit_s", "city_trip_time_s"):
                half = float(stats.t.ppf(0.975, len(diffs) - 1) * np.std(diffs, ddof=1) / math.sqrt(len(diffs))) if len(diffs) > 1 else math.nan
                cell[f"{measure}_vs_{baseline}"] = [float(np.mean(diffs)), half]
        out.append(cell)
    return out


def compare_table(cells: Sequence[dict], baseline: str = "fastest") -> str:
    """``summarise_compare``'s cells as a markdown table."""
    lines = [
        f"| scale | p | policy | seeds | realized mean | at limit | city at limit | arrived | at limit vs {baseline} | city vs {baseline} |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in cells:
        def diff(measure: str) -> str:
            value = c.get(f"{measure}_vs_{baseline}")
            return "–" if value is None else f"{value[0]:+.1f} ± {value[1]:.1f} ({100 * value[0] / (c[measure] - value[0]):+.1f} %)"
        lines.append(
            f"| {c['scale']:g} | {c['share']:g} | {c['policy']} | {len(c['seeds'])} | {c['realized_mean_s']:.1f} | {c['trip_time_at_limit_s']:.1f} "
            f"| {c['city_trip_time_s']:.1f} | {100 * c['arrived']:.1f} % | {diff('trip_time_at_limit_s')} | {diff('city_trip_time_s')} |"
        )
    return "\n".join(lines)


__all__ = [
    "FleetEpisode", "FleetRequest", "FleetTrainConfig", "compare", "compare_table", "fine_tune", "realized_reward", "run_fleet_episode",
    "record_heavy_scale", "recorded_heavy_scale", "search_heavy_scale", "summarise_compare",
]
