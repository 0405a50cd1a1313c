"""Closed-loop fine-tuning: the realized reward by hand, the episode cycle, and a short real run
(SUMO) whose transitions are the routed trips and whose bundle serves like its parent."""

from __future__ import annotations

import contextlib

import json
import math
from pathlib import Path

import numpy as np
import pytest

from models.bundle import load_bundle_bytes
from models.features import feature_spec
from models.paths import CandidateGenerator
from models.rewards import RewardWeights, time_reward
from models.snapshot import Snapshot
from service.planner import ModelSet, Planner
from simulator_bridge.errors import TrainConfigError
import simulator_bridge.fleet_training as fleet_training
from simulator_bridge.fleet_training import (
    FleetEpisode,
    FleetRequest,
    FleetTrainConfig,
    compare,
    fine_tune,
    realized_reward,
    record_heavy_scale,
    recorded_heavy_scale,
    search_heavy_scale,
)
from simulator_bridge.scenario import Scenario

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def scenario(default_scenario_dir: Path) -> Scenario:
    return Scenario.load(default_scenario_dir)


def _parent(scenario: Scenario):  # noqa: ANN202
    data = (REPO / "bundles" / "default" / "generic.bundle").read_bytes()
    return load_bundle_bytes(data, expected_fingerprint=scenario.network.fingerprint, expected_feature_spec=feature_spec())


def test_realized_reward_is_the_papers_reward_with_the_trip_time_as_ta(scenario: Scenario) -> None:
    network = scenario.network
    snapshot = Snapshot.free_flow(network)  # no occupancy: the flow term is 1
    generator = CandidateGenerator(network)
    first = 0
    source, destination = int(network.edge_from[first]), int(network.edge_to[network.successors(first)[0]])
    candidates = generator.candidates(source, destination, snapshot, k=2)
    ideal = generator.ideal_time(source, destination)
    request = FleetRequest("v", 0.0, ideal, snapshot, candidates, None, action=0)
    weights = RewardWeights.GENERIC  # 0 / 0.7 / 0.3
    # Arriving in the ideal time: 0.7 x 1 + 0.3 x 1; twice the ideal: 0.7 x (1 - erf(1)) + 0.3.
    assert realized_reward(weights, scenario, request, ideal) == pytest.approx(1.0)
    assert realized_reward(weights, scenario, request, 2 * ideal) == pytest.approx(0.7 * (1 - math.erf(1.0)) + 0.3)
    assert time_reward(ideal, 2 * ideal) == pytest.approx(1 - math.erf(1.0))


def test_episodes_cycle_through_scales_then_shares_on_fresh_seeds() -> None:
    config = FleetTrainConfig(scales=(1.0, 1.3), shares=(0.3, 1.0), seed=6000)
    assert [config.episode_setting(i) for i in range(5)] == [
        (1.0, 0.3, 6000), (1.3, 0.3, 6001), (1.0, 1.0, 6002), (1.3, 1.0, 6003), (1.0, 0.3, 6004),
    ]  # fmt: skip
    for bad in ({"shares": (0.0,)}, {"scales": ()}, {"episodes": 0}, {"epsilon": 2.0}):
        with pytest.raises(TrainConfigError):
            FleetTrainConfig(**bad)  # type: ignore[arg-type]


def test_a_short_run_learns_from_every_routed_trip_and_writes_a_bundle_that_serves(scenario: Scenario, tmp_path: Path) -> None:
    parent = _parent(scenario)
    config = FleetTrainConfig(episodes=2, scales=(1.0,), shares=(0.3,), window_s=60.0, drain_s=300.0, updates_per_episode=3, seed=7)
    path = fine_tune(scenario, parent, config, tmp_path, log=lambda _: None)
    child = load_bundle_bytes(path.read_bytes(), expected_fingerprint=scenario.network.fingerprint, expected_feature_spec=feature_spec())
    assert child.manifest.kind == "generic" and child.manifest.training.parent == parent.manifest.ref
    assert child.manifest.version == parent.manifest.version + 1 and child.manifest.weights() == parent.manifest.weights()
    changed = [k for k in parent.state_dict if not np.allclose(parent.state_dict[k].numpy(), child.state_dict[k].numpy())]
    assert changed  # the updates moved the weights
    log = json.loads((tmp_path / "generic.fleet-train.json").read_text())
    episodes = log["episodes"]
    assert len(episodes) == 2 and all(e["routed"] > 0 for e in episodes)
    # Every routed trip gave one transition, arrived or not.
    assert episodes[-1]["buffer"] == sum(e["routed"] for e in episodes)
    assert 0 < child.manifest.training.best_eval_reward <= 1 and all(0 < e["mean_reward"] <= 1 for e in episodes)
    # A version the registry already holds is refused before anything runs.
    with pytest.raises(TrainConfigError, match="version above its parent"):
        fine_tune(scenario, parent, FleetTrainConfig(version=parent.manifest.version), tmp_path / "again", log=lambda _: None)
    assert all(0 < e["arrived"] <= 1 and e["trip_time_at_limit_s"] > 0 for e in episodes)
    # The child serves like any generic bundle.
    network = scenario.network
    plan = Planner(network, k=4).plan(int(network.edge_from[0]), int(network.edge_to[network.successors(0)[0]]), Snapshot.free_flow(network), ModelSet.from_bundles([child]))
    assert plan.model["id"] == "generic" and plan.model["version"] == child.manifest.version
    # The in-process comparison runs every policy on the same trips.
    rows = compare(scenario, child, period=config.period, scales=[1.0], shares=[0.3], seeds=[7], window_s=60.0, drain_s=300.0, log=lambda _: None)
    assert [r["policy"] for r in rows] == ["model", "greedy", "fastest"]
    assert len({r["routed"] for r in rows}) == 1 and rows[0]["routed"] > 0


def test_heavy_is_the_last_scale_at_which_nine_in_ten_fastest_vehicles_arrive(
    scenario: Scenario, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    arrived_at = {1.0: 1.0, 1.1: 0.95, 1.2: 0.91, 1.3: 0.85, 1.4: 0.99}  # falls below 0.9 at 1.3
    ran: list[float] = []

    def episode(*args: object, scale: float, policy_name: str, **kwargs: object) -> FleetEpisode:
        ran.append(scale)
        assert policy_name == "fastest"
        result = FleetEpisode(scale, 0.3, 0, policy_name)
        result.routed = [{"arrived": True, "duration_s": 1.0, "trip_time_s": 1.0}] * round(100 * arrived_at[scale])
        result.routed += [{"arrived": False, "duration_s": None, "trip_time_s": 9.0}] * (100 - round(100 * arrived_at[scale]))
        return result

    monkeypatch.setattr(fleet_training, "run_fleet_episode", episode)
    record = search_heavy_scale(scenario, "evening", seeds=(1,), scales=(1.0, 1.1, 1.2, 1.3, 1.4), log=lambda _: None)
    assert record["heavy_scale"] == 1.2 and ran == [1.0, 1.1, 1.2, 1.3]  # it stops at the first scale that fails
    assert [t["arrived"] for t in record["tried"]] == pytest.approx([1.0, 0.95, 0.91, 0.85])
    # Recorded in scenario.json (a copy of the scenario here), and read back by the evaluation.
    import shutil

    copy = tmp_path / "scenario"
    shutil.copytree(scenario.root, copy)
    with pytest.raises(TrainConfigError, match="no heavy demand level for period 'evening'"):
        recorded_heavy_scale(Scenario.load(copy), "evening")
    record_heavy_scale(Scenario.load(copy), "evening", record)
    assert recorded_heavy_scale(Scenario.load(copy), "evening") == 1.2
    assert not list(copy.glob("*.tmp*"))
    # `fleet evaluate` without --levels runs the level with the window and drain it was found with.
    import service.commands.fleet as fleet_command
    import simulator_bridge.closed_loop as closed_loop
    from service.cli import main

    configs: list = []
    monkeypatch.setattr(closed_loop, "evaluate_closed_loop", lambda scenario, config, out, **kw: configs.append(config))
    monkeypatch.setattr(fleet_command, "throwaway_redis", contextlib.nullcontext)
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "report.md").write_text("")
    args = ["fleet", "evaluate", "--scenario", str(copy), "--bundles", str(REPO / "bundles" / "default"), "--out", str(tmp_path / "out")]
    assert main(args) == 0 and main([*args, "--window-s", "300"]) == 0
    assert [(c.levels["heavy"], c.window_s, c.drain_s) for c in configs] == [(1.2, 600.0, 600.0), (1.2, 300.0, 600.0)]
    with pytest.raises(TrainConfigError, match="already gridlocks"):
        monkeypatch.setitem(arrived_at, 1.0, 0.5)
        search_heavy_scale(scenario, "evening", seeds=(1,), scales=(1.0, 1.1), log=lambda _: None)


def test_fleet_train_and_compare_refuse_bad_input_in_one_line(scenario: Scenario, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from service.cli import main as cli

    bundles = REPO / "bundles" / "default"
    base = ["--scenario", str(scenario.root)]
    assert cli(["fleet", "compare", *base, "--bundle", str(bundles / "dpm-v1.bundle"), "--out", str(tmp_path / "c.json")]) == 2
    assert cli(["fleet", "compare", *base, "--bundle", str(bundles / "generic.bundle"), "--load-charge-s", "-1", "--out", str(tmp_path / "c.json")]) == 2
    assert cli(["fleet", "compare", *base, "--bundle", str(bundles / "generic.bundle"), "--policies", "oracle", "--out", str(tmp_path / "c.json")]) == 2
    assert cli(["fleet", "train", *base, "--bundle", str(bundles / "generic.bundle"), "--out", str(bundles)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 4 and all(line.startswith("edgeroute: error: ") for line in err), err
    assert "is a preference bundle" in err[0] and "--load-charge-s -1" in err[1] and "choose from" in err[2] and "overwrite" in err[3]
    assert not (tmp_path / "c.json").exists()


def test_an_episode_on_the_routed_vehicles_usage_sees_only_their_routes(scenario: Scenario) -> None:
    from models.paths import CandidateGenerator
    from models.rewards import RewardWeights

    seen: dict[str, list[tuple[str, int]]] = {"all": [], "routed": []}
    for usage in ("all", "routed"):

        def first_candidate(request: FleetRequest, _usage: str = usage) -> int:
            seen[_usage].append((request.vehicle_id, int(request.snapshot.future_usage.sum())))
            return 0

        fleet_training.run_fleet_episode(
            scenario, "evening", scale=1.0, share=0.3, seed=7, window_s=60.0, drain_s=60.0, generator=CandidateGenerator(scenario.network),
            features=None, weights=RewardWeights.GENERIC, k=1, policy=first_candidate, policy_name="fastest", future_usage=usage,  # type: ignore[arg-type]
        )  # fmt: skip
    # The same trips; the first routed vehicle sees no routed vehicle ahead of it, but the background's routes in SUMO's count.
    assert [v for v, _ in seen["all"]] == [v for v, _ in seen["routed"]] and len(seen["all"]) > 1
    assert seen["routed"][0][1] == 0 < seen["all"][0][1]
    assert all(mine <= every for (_, mine), (_, every) in zip(seen["routed"], seen["all"]))
