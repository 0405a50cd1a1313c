"""Training: TrainConfig refuses bad fields, and a run shorter than eval_every is still evaluated."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from models.bundle import load_bundle
from models.dqn import DQNAgent, DQNConfig
from models.preferences import DPM_V1
from models.qnet import QNetConfig
from models.rewards import RewardWeights
from simulator_bridge.route_env import EnvConfig, RouteEnv
from simulator_bridge.scenario import Scenario
from simulator_bridge.errors import TrainConfigError
from simulator_bridge.training import EVAL_SEED_BASE, TrainConfig, run_episode, train


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("eval_every", 0, r"TrainConfig.eval_every must be a positive integer, got 0"),
        ("eval_episodes", 0, r"TrainConfig.eval_episodes must be a positive integer, got 0"),
        ("episodes", -3, r"TrainConfig.episodes must be a positive integer, got -3"),
        ("episodes", 2.5, r"TrainConfig.episodes must be a positive integer, got 2.5"),
        ("eval_every", True, r"TrainConfig.eval_every must be a positive integer, got True"),
        ("version", 0, r"TrainConfig.version must be a positive integer, got 0"),
        ("seed", -1, r"TrainConfig.seed must be an integer >= 0, got -1"),
        ("time_budget_s", 0.0, r"TrainConfig.time_budget_s must be None or a finite number of seconds > 0, got 0.0"),
        ("time_budget_s", float("nan"), r"TrainConfig.time_budget_s must be None or a finite number"),
        ("bundle_id", "", r"TrainConfig.bundle_id must be a non-empty string"),
        ("period", "", r"TrainConfig.period must be a non-empty period name"),
    ],
)
def test_train_config_refuses_a_bad_field(field: str, value: Any, message: str) -> None:
    with pytest.raises(TrainConfigError, match=message):
        TrainConfig(**{"bundle_id": "generic", "weights": RewardWeights.GENERIC, field: value})
    # A ValueError too, as DQNConfig's are; and the CLI prints it as one line (EdgerouteError).
    assert issubclass(TrainConfigError, ValueError)


def test_train_config_needs_a_preference_for_a_satisfaction_weight() -> None:
    with pytest.raises(TrainConfigError, match=r"preference is required when the satisfaction weight"):
        TrainConfig(bundle_id="dpm-v1", weights=RewardWeights.PREFERENCE)
    TrainConfig(bundle_id="dpm-v1", weights=RewardWeights.PREFERENCE, preference=DPM_V1)  # accepted
    TrainConfig(bundle_id="generic", weights=RewardWeights.GENERIC, time_budget_s=60)  # an int budget is fine


def test_a_run_shorter_than_eval_every_keeps_a_real_evaluation(default_scenario_dir: Path, tmp_path: Path) -> None:
    scenario = Scenario.load(default_scenario_dir)
    tiny = EnvConfig(requests_per_episode=4, request_interval_s=4.0, k=4, max_start_offset_s=20.0)
    config = TrainConfig(bundle_id="generic", weights=RewardWeights.GENERIC, episodes=1, eval_every=30, eval_episodes=1, seed=3, env=tiny)
    dqn = DQNConfig(seed=3, learning_starts=2, batch_size=2, train_frequency=1, exploration_steps=6)
    result = train(scenario, config, tmp_path, dqn=dqn, progress=False)
    bundle = load_bundle(result.bundle_path)

    # The kept weights, run greedily on the first evaluation seed in a fresh environment, give the
    # reward recorded as the best evaluation: it is an evaluation, not the training episode's mean.
    agent = DQNAgent(dqn, QNetConfig.from_dict(bundle.manifest.architecture))
    agent.load_q_weights(bundle.state_dict)
    env = RouteEnv(scenario, config.period, weights=config.weights, config=tiny, seed=config.seed)
    try:
        expected = run_episode(env, agent, seed=EVAL_SEED_BASE, epsilon=0.0, rng=np.random.default_rng(0))["reward"]
    finally:
        env.close()
    assert result.best_eval_reward == pytest.approx(expected, abs=1e-9)
    assert bundle.manifest.training.best_eval_reward == pytest.approx(expected, abs=1e-6)
    rows = list(csv.DictReader((tmp_path / "generic.curves.csv").open()))
    assert len(rows) == 1 and float(rows[0]["eval_reward"]) == pytest.approx(expected, abs=1e-9)
    assert json.loads((tmp_path / "generic.train.json").read_text())["best_eval_reward"] == pytest.approx(expected, abs=1e-9)
    # Every file written through a temp file of its own: nothing but the outputs is left.
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "generic.bundle", "generic.curves.csv", "generic.curves.png", "generic.train.json"
    ]  # fmt: skip


def test_curves_do_not_share_a_fixed_temp_name(tmp_path: Path) -> None:
    from simulator_bridge.training import plot_curves, write_curves

    # These used to stage in <name>.csv.tmp and <name>.tmp.png.
    for name in ("g.curves.csv.tmp", "g.curves.tmp.png"):
        (tmp_path / name).write_text("someone else's")
    rows = [{"episode": 1, "reward": 0.5, "r_p": float("nan"), "r_t": 0.6, "r_f": 0.7, "epsilon": 1.0, "loss": float("nan"),
             "eval_reward": 0.55, "wall_s": 2.0}]  # fmt: skip
    write_curves(tmp_path / "g.curves.csv", rows)
    plot_curves(tmp_path / "g.curves.png", rows, title="g", eval_episodes=1)
    assert (tmp_path / "g.curves.csv.tmp").read_text() == (tmp_path / "g.curves.tmp.png").read_text() == "someone else's"
    assert (tmp_path / "g.curves.csv").read_text().splitlines()[1] == "1,0.5,,0.6,0.7,1.0,,0.55,2.0"
    assert (tmp_path / "g.curves.png").read_bytes().startswith(b"\x89PNG")
