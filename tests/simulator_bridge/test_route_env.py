"""RouteEnv, training and evaluation on the default scenario, with short real SUMO runs."""

from __future__ import annotations

import csv
import json
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from models.bundle import load_bundle
from models.dqn import RouteObservation
from models.features import CANDIDATE_FEATURE_NAMES, IMMEDIATE_REWARD_COLUMN, FeatureBuilder
from models.preferences import DPM_V1
from models.rewards import RewardWeights, route_reward_from_snapshot, time_reward
from models.snapshot import Snapshot
from simulator_bridge.route_env import EnvConfig, RouteEnv, RouteObservationSpace
from simulator_bridge.scenario import Scenario

SMALL = EnvConfig(requests_per_episode=6, request_interval_s=4.0, k=4, max_start_offset_s=30.0)


@pytest.fixture(scope="module")
def scenario(default_scenario_dir: Path) -> Scenario:
    return Scenario.load(default_scenario_dir)


def test_episode_routes_real_vehicles_and_rewards_match_formula(scenario: Scenario) -> None:
    env = RouteEnv(scenario, "morning", weights=RewardWeights.GENERIC, config=SMALL, seed=3)
    try:
        obs, info = env.reset(seed=11)
        reference = scenario.reference_time("morning")
        warmup = SMALL.smoothing_warmup_s
        assert reference + warmup <= info["sim_time"] <= reference + SMALL.max_start_offset_s + warmup + 1
        assert obs.masks.shape == (SMALL.k, scenario.network.num_edges)
        assert obs in env.observation_space and env.action_space.n == SMALL.k
        steps, done = 0, False
        while not done:
            request = env.request
            assert request is not None
            chosen = request.candidates[-1]
            # Ti is the request's: the least free-flow time between its junctions, which no
            # candidate undercuts and the fastest free-flow route attains.
            assert request.ideal_time == pytest.approx(env.paths.ideal_time(request.source, request.destination))
            assert all(c.ideal_time >= request.ideal_time - 1e-9 for c in request.candidates)
            # The snapshot planned on carries travel times averaged over signal cycles.
            raw = env.simulation.read_snapshot()
            assert request.snapshot.travel_time.tolist() != raw.travel_time.tolist()
            expected = route_reward_from_snapshot(
                RewardWeights.GENERIC, env.network, request.snapshot, chosen.edges,
                ideal_time=request.ideal_time, actual_time=chosen.actual_time,
            )  # fmt: skip
            # The head reads each candidate's immediate reward: the one the step pays.
            assert float(request.observation.candidate_x[len(request.candidates) - 1, IMMEDIATE_REWARD_COLUMN]) == pytest.approx(expected.total)
            obs, reward, done, truncated, info = env.step(len(request.candidates) - 1)
            assert obs in env.observation_space
            assert reward == pytest.approx(expected.total)
            assert 0.0 <= reward <= 1.0 and not truncated
            steps += 1
        assert steps == SMALL.requests_per_episode
        env.drain(1800.0)  # the slowest candidates may meet a jam
        routed = [r["vehicle_id"] for r in env.log.routed]
        assert len(routed) == SMALL.requests_per_episode
        # Each routed vehicle really drove its route to the end in SUMO.
        assert set(routed) <= set(env.simulation.arrivals)
        for vid in routed:
            trip = env.simulation.arrivals[vid]
            assert trip.arrived_s > trip.departed_s >= trip.requested_s
        with pytest.raises(ValueError, match="not a valid candidate"):
            env.reset(seed=12)
            env.step(99)
    finally:
        env.close()


def test_reset_reuses_the_process_and_a_seed_repeats_the_requests(scenario: Scenario) -> None:
    env = RouteEnv(scenario, "morning", weights=RewardWeights.GENERIC, config=SMALL, seed=0)
    try:
        env.reset(seed=5)
        simulation = env.simulation
        pairs_a = []
        for _ in range(3):
            pairs_a.append((env.request.source, env.request.destination))
            env.step(0)
        env.reset(seed=5)
        assert env.simulation is simulation  # same handle: libsumo load, not a new process
        pairs_b = []
        for action in (1, 0, 2):  # other choices must not change which requests come
            pairs_b.append((env.request.source, env.request.destination))
            env.step(min(action, len(env.request.candidates) - 1))
        assert pairs_a == pairs_b
    finally:
        env.close()


def test_a_seed_repeats_the_background_traffic_whatever_ran_before(scenario: Scenario) -> None:
    env = RouteEnv(scenario, "morning", weights=RewardWeights.GENERIC, config=SMALL, seed=0)

    def episode(seed: int) -> tuple[list[list[float]], list[float], dict[str, float]]:
        env.reset(seed=seed)
        occupancy, rewards, done = [], [], False
        while not done:
            occupancy.append(env.request.snapshot.occupancy.tolist())
            _, reward, done, _, _ = env.step(0)
            rewards.append(reward)
        env.drain(900.0)
        # Vehicle ids carry the episode number; the trip a request made is what must repeat.
        realized = {vid.rsplit(".", 1)[-1]: trip.arrived_s - trip.requested_s for vid, trip in env.simulation.arrivals.items()}
        return occupancy, rewards, realized

    try:
        first = episode(5)
        other = episode(6)
        again = episode(5)
    finally:
        env.close()
    assert len(first[2]) == SMALL.requests_per_episode
    assert again == first
    assert other[0] != first[0]  # a different seed meets different traffic


def test_training_writes_a_valid_bundle_and_curves(scenario: Scenario, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from models.dqn import DQNConfig
    from simulator_bridge.training import TrainConfig, train

    config = TrainConfig(
        bundle_id="generic", weights=RewardWeights.GENERIC, episodes=3, eval_every=2, eval_episodes=1, seed=7, env=SMALL
    )
    dqn = DQNConfig(seed=7, learning_starts=4, batch_size=4, train_frequency=1, exploration_steps=10)
    result = train(scenario, config, tmp_path, dqn=dqn, progress=False)
    bundle = load_bundle(result.bundle_path, expected_fingerprint=scenario.network.fingerprint)
    assert bundle.manifest.kind == "generic" and bundle.manifest.k == SMALL.k
    assert bundle.manifest.training.episodes == 3 and bundle.manifest.training.seed == 7
    assert bundle.manifest.reward_weights.time == pytest.approx(0.7)
    rows = list(csv.DictReader((tmp_path / "generic.curves.csv").open()))
    assert [int(r["episode"]) for r in rows] == [1, 2, 3]
    assert rows[1]["eval_reward"] != "" and rows[0]["eval_reward"] == ""
    assert (tmp_path / "generic.curves.png").stat().st_size > 1000
    # Without the progress bar, each evaluation still logs a line.
    logged = [line for line in capsys.readouterr().out.splitlines() if line.startswith("generic episode")]
    assert len(logged) == 1 and logged[0].startswith(f"generic episode 2: evaluation {float(rows[1]['eval_reward']):.3f}")

    # Fine-tuning a preference model starts from the generic weights.
    pref_config = TrainConfig(
        bundle_id="dpm-v1", weights=RewardWeights.PREFERENCE, preference=DPM_V1, episodes=1, eval_every=1, eval_episodes=1, seed=7, env=SMALL
    )
    pref = train(scenario, pref_config, tmp_path, dqn=dqn, init_from=bundle, progress=False)
    loaded = load_bundle(pref.bundle_path, expected_fingerprint=scenario.network.fingerprint)
    assert loaded.manifest.kind == "preference"
    assert loaded.manifest.attribute_vector == {"road_type": "straight", "lanes": "two", "complexity": "simple", "traffic": "low"}
    assert loaded.manifest.training.parent == "generic@1"
    assert set(loaded.state_dict) == set(bundle.state_dict)
    assert not all(torch.equal(loaded.state_dict[k], bundle.state_dict[k]) for k in bundle.state_dict)
    train_log = json.loads((tmp_path / "dpm-v1.train.json").read_text())
    assert train_log["weights"] == {"satisfaction": 0.6, "time": 0.3, "flow": 0.1}

    from simulator_bridge.evaluation import evaluate

    report = evaluate(scenario, [bundle, loaded], tmp_path / "eval", periods=("afternoon",), seeds=1, env_config=SMALL, progress=False)
    stats = report["periods"]["afternoon"]
    assert set(stats) >= {"shortest-distance", "fastest", "greedy-best-of-k", "generic", "dpm-v1", "greedy-best-of-k[dpm-v1]", "most-satisfying[dpm-v1]",
                          "most-satisfying-within-10%[dpm-v1]"}
    # The most satisfying candidate's gain is the bound quoted on the satisfaction goal.
    ceiling = stats["most-satisfying[dpm-v1]"]["satisfaction_improvement_vs_generic"]["dpm-v1"]
    bounds = {c["goal"]: c["bound"] for c in report["goals"]}
    assert bounds["dpm-v1: satisfaction gain over generic"] == f">= 17% (paper; most satisfying of the K candidates, the bound: {ceiling:.0%})"
    # The realized-time goal is paired with the generic model's vehicles, and quotes the most
    # satisfying candidate within a 10 % time budget, paired the same way.
    assert report["generic_policy"] == "generic"
    budgeted = stats["most-satisfying-within-10%[dpm-v1]"]
    vs, trade = stats["dpm-v1"]["realized_vs_generic"], budgeted["realized_vs_generic"]
    assert vs["baseline"] == "generic" and 0 < vs["pairs"] <= SMALL.requests_per_episode
    assert bounds["dpm-v1: realized travel time against generic"] == (
        f"<= +10% (paired on the {vs['pairs']} requests that arrived under both (arrived {vs['arrived_share']:.0%} against "
        f"{vs['baseline_arrived_share']:.0%}); from the request, with the departure delay: {vs['request_to_arrival_ratio']:+.0%}; "
        f"most satisfying candidate within +10% of the fastest Ta: {budgeted['satisfaction_improvement_vs_generic']['dpm-v1']:+.0%} "
        f"satisfaction, {trade['realized_ratio']:+.0%} realized (paired on {trade['pairs']}))"
    )
    measured = {c["goal"]: c["measured"] for c in report["goals"]}["dpm-v1: realized travel time against generic"]
    assert measured == pytest.approx(vs["realized_ratio"], abs=1e-4)
    for name, s in stats.items():
        assert s["requests"] == SMALL.requests_per_episode, name
        assert 0.0 <= s["mean_reward_generic_weights"] <= 1.0
        assert s["time_diff_median_s"] <= s["time_diff_p80_s"]
        assert 0.0 <= s["satisfaction"]["dpm-v1"] <= 1.0
    assert stats["shortest-distance"]["time_diff_improvement_vs_shortest"] == 0.0
    # The fastest policy can never have a later ETA than shortest distance on the same request.
    assert stats["fastest"]["eta_mean_s"] <= stats["shortest-distance"]["eta_mean_s"] + 1e-6
    assert (tmp_path / "eval" / "report.md").read_text().startswith("# Evaluation")
    rows = list(csv.DictReader((tmp_path / "eval" / "requests.csv").open()))
    assert len(rows) == len(stats) * SMALL.requests_per_episode
    # Each row names its request, so that rows pair across policies: the same request, the same trip.
    assert [r["index"] for r in rows[: SMALL.requests_per_episode]] == [str(i) for i in range(SMALL.requests_per_episode)]
    trips = {(r["seed"], r["index"]): (r["source"], r["destination"]) for r in rows if r["policy"] == "shortest-distance"}
    assert all(trips[(r["seed"], r["index"])] == (r["source"], r["destination"]) for r in rows)
    # report.json is strict JSON (no NaN), and nothing but the outputs is left in the folder.
    json.loads((tmp_path / "eval" / "report.json").read_text(), parse_constant=lambda c: pytest.fail(f"{c} in report.json"))
    assert not [p.name for p in (tmp_path / "eval").iterdir() if p.name.endswith(".tmp")]
    assert np.isfinite([float(r["realized_time"]) for r in rows if r["realized_time"]]).all()
    # Realized time starts at the insertion; the time from the request adds the wait for it.
    for name, s in stats.items():
        assert s["depart_delay_mean_s"] >= 0.0, name
        assert s["request_to_arrival_mean_s"] == pytest.approx(s["realized_time_mean_s"] + s["depart_delay_mean_s"]), name
    assert all(float(r["depart_delay"]) >= 0.0 for r in rows if r["realized_time"])
    # The preference reward of each row, from its parts: r_generic = 0.7 r_t + 0.3 r_f gives r_f,
    # and r[dpm-v1] = 0.6 r_p + 0.3 r_t + 0.1 r_f.
    for r in rows:
        r_t = time_reward(float(r["ideal_time"]), float(r["actual_time"]))
        r_f = (float(r["reward_generic"]) - 0.7 * r_t) / 0.3
        assert float(r["reward[dpm-v1]"]) == pytest.approx(0.6 * float(r["satisfaction[dpm-v1]"]) + 0.3 * r_t + 0.1 * r_f, abs=2e-3)
    assert stats["dpm-v1"]["mean_reward_preference_weights"]["dpm-v1"] == pytest.approx(
        np.mean([float(r["reward[dpm-v1]"]) for r in rows if r["policy"] == "dpm-v1"]), abs=1e-3
    )
    # The Fig. 3 search ran on the generic model; a 3-episode model need not show the behaviour,
    # but when it does, the 120 s red is avoided and the 15 s one is not.
    signal = report["signal_route_map"]
    if signal["found"]:
        assert signal["light_edge"] not in signal["red_120s"]["edges"] and signal["light_edge"] in signal["red_15s"]["edges"]
        assert (tmp_path / "eval" / "signal_route_map.png").stat().st_size > 5000
    else:
        assert signal["tries"] == 400 and "no request" in signal["note"]


def test_a_seed_makes_a_training_run_repeatable(scenario: Scenario, tmp_path: Path) -> None:
    from models.dqn import DQNConfig
    from simulator_bridge.training import TrainConfig, train

    tiny = EnvConfig(requests_per_episode=4, request_interval_s=4.0, k=4, max_start_offset_s=20.0)
    config = TrainConfig(bundle_id="generic", weights=RewardWeights.GENERIC, episodes=2, eval_every=2, eval_episodes=1, seed=3, env=tiny)
    dqn = DQNConfig(seed=3, learning_starts=2, batch_size=2, train_frequency=1, exploration_steps=6)
    runs = [load_bundle(train(scenario, config, tmp_path / name, dqn=dqn, progress=False).bundle_path) for name in ("a", "b")]
    assert runs[0].manifest.training.best_eval_reward == runs[1].manifest.training.best_eval_reward
    for name, tensor in runs[0].state_dict.items():
        assert torch.equal(tensor, runs[1].state_dict[name]), name
    curves = [(tmp_path / n / "generic.curves.csv").read_text().splitlines() for n in ("a", "b")]
    # Same rewards episode by episode; only the wall-clock column may differ.
    assert [line.rsplit(",", 1)[0] for line in curves[0]] == [line.rsplit(",", 1)[0] for line in curves[1]]


def test_route_map_draws_the_two_models_routes_for_the_same_request(scenario: Scenario, tmp_path: Path) -> None:
    from simulator_bridge.evaluation.episodes import RequestRecord
    from simulator_bridge.evaluation.plots import route_map

    net = scenario.network
    from models.paths import CandidateGenerator
    from models.snapshot import Snapshot

    paths = CandidateGenerator(net).candidates(0, net.num_junctions - 1, Snapshot.free_flow(net), k=2)
    assert len(paths) == 2

    def record(policy: str, path_index: int, index: int) -> RequestRecord:
        p = paths[path_index]
        return RequestRecord(
            policy=policy, period="evening", seed=1, vehicle_id=f"{policy}.{index}", source=p.source, destination=p.destination,
            ideal_time=p.ideal_time, actual_time=p.actual_time, length_m=p.length_m, route_ideal_time=p.ideal_time,
            reward_generic=0.5, decision_ms=1.0,
            edges=tuple(int(e) for e in p.edges), index=index,
        )  # fmt: skip

    # Request 0: both models agree (not drawable); request 1: they differ.
    records = [record("dpm-v1", 0, 0), record("dpm-v2", 0, 0), record("dpm-v1", 0, 1), record("dpm-v2", 1, 1)]
    pair = route_map(scenario, records, tmp_path / "map.png")
    assert pair is not None
    assert pair["dpm-v1"] == [net.edge_ids[e] for e in paths[0].edges]
    assert pair["dpm-v2"] == [net.edge_ids[e] for e in paths[1].edges]
    assert (tmp_path / "map.png").stat().st_size > 5000
    assert route_map(scenario, records[:2], tmp_path / "none.png") is None


def test_the_shipped_generic_model_avoids_a_long_red_and_keeps_a_short_one(scenario: Scenario, tmp_path: Path) -> None:
    """The paper's Fig. 3 with the bundle `make run` serves (bundles/default/generic.bundle)."""
    from simulator_bridge.evaluation.plots import signal_route_map

    shipped = Path(__file__).resolve().parents[2] / "bundles" / "default" / "generic.bundle"
    bundle = load_bundle(shipped, expected_fingerprint=scenario.network.fingerprint)
    signal = signal_route_map(scenario, bundle, tmp_path / "signal.png")
    assert signal["found"], signal
    light = signal["light_edge"]
    assert light not in signal["red_120s"]["edges"] and light in signal["red_15s"]["edges"]
    assert (tmp_path / "signal.png").stat().st_size > 5000


def test_the_observation_space_checks_shapes_and_refuses_to_sample(scenario: Scenario) -> None:
    net = scenario.network
    space = RouteObservationSpace(net.num_junctions, net.num_edges, 4)
    graph = FeatureBuilder(net).build(Snapshot.free_flow(net), source=0, destination=1)
    k, e = 4, net.num_edges
    masks, valid = torch.zeros((k, e)), torch.tensor([True, False, False, False])
    good = RouteObservation(graph, masks, valid, torch.zeros((k, len(CANDIDATE_FEATURE_NAMES))))
    assert good in space
    assert RouteObservation(graph, masks[:3], valid[:3], torch.zeros((3, len(CANDIDATE_FEATURE_NAMES)))) not in space
    assert RouteObservation(graph, masks, valid) not in space  # no candidate features
    assert "not an observation" not in space
    assert space == RouteObservationSpace(net.num_junctions, net.num_edges, 4) != RouteObservationSpace(net.num_junctions, net.num_edges, 5)
    with pytest.raises(NotImplementedError, match="sample the action_space"):
        space.sample()


def test_gymnasiums_env_checker_passes_without_warnings(scenario: Scenario) -> None:
    from gymnasium.utils.env_checker import check_env

    env = RouteEnv(scenario, "morning", weights=RewardWeights.GENERIC, config=replace(SMALL, requests_per_episode=4), seed=3)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            # Spaces, seeded reset and step determinism (same seed and action, equal observation,
            # reward and info), the passive step checks; there is nothing to render.
            check_env(env, skip_render_check=True)
    finally:
        env.close()
    assert [str(w.message) for w in caught] == []
