"""Training-step benchmark: where an episode's time goes, and what a DQN update costs.

Writes bench/training.json. Run alone:

    .venv/bin/python bench/training.py [--updates 20] [--out bench/training.json]

For the default scenario, and the LuST crop when scenarios/bench-lust-crop exists, it runs one
training-period episode of ``RouteEnv`` (150 requests, random actions, as the first episodes of
training do) and times each ``env.step`` (SUMO's steps to the next request, the vehicle's
insertion, the snapshot, K candidates, features and rewards). The episode fills a replay buffer,
from which it times, on the same batches and alternating which goes first:

* ``update_ms``: ``DQNAgent.update``, as training calls it. The online network scores only the
  taken candidate of each transition (B graph copies with gradients) and the target network all K
  of the next observation (B·K copies, without gradients).
* ``update_all_k_ms``: the same step with the online pass over all K candidates and the taken
  one gathered afterwards, as the update did before; the loss and gradients are the same.

The episode estimate adds a reset (``reset_ms``: a later one, which reloads the saved state; the
first also runs the warm-up), 150 env steps and 150 / ``train_frequency`` updates; evaluation
episodes (5 every 30) are not counted. The network has the training architecture, with the
head's last layer made random, since a fresh one is zero and its gradients would be atypical.
torch runs on one thread, as in training.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

REPO = Path(__file__).resolve().parents[1]
BENCH = REPO / "bench"
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != BENCH]
sys.path.insert(0, str(REPO))

from models.dqn import DQNAgent, DQNConfig, ReplayBatch, ReplayBuffer  # noqa: E402
from models.rewards import RewardWeights  # noqa: E402
from simulator_bridge.route_env import EnvConfig, RouteEnv  # noqa: E402
from simulator_bridge.scenario import Scenario  # noqa: E402
from simulator_bridge.training import TrainConfig  # noqa: E402

sys.path.append(str(BENCH))
from reporting import write_json_report  # noqa: E402

SCENARIOS = (("default", "scenarios/default"), ("lust-crop", "scenarios/bench-lust-crop"))


def update_all_k(agent: DQNAgent, batch: ReplayBatch) -> float:
    """``DQNAgent.update`` with the online pass over all K candidates (the earlier form)."""
    obs, nxt = batch.observations, batch.next_observations
    with torch.no_grad():
        target_max = agent.target_network.forward_batch(nxt.graphs, nxt.masks, nxt.valid, candidate_x=nxt.candidate_x).max(dim=1).values
        td_target = batch.rewards + agent.config.gamma * target_max * (1.0 - batch.dones)
    q_all = agent.q_network.forward_batch(obs.graphs, obs.masks, candidate_x=obs.candidate_x)
    loss = F.mse_loss(q_all.gather(1, batch.actions[:, None]).squeeze(1), td_target)
    agent.optimizer.zero_grad()
    loss.backward()
    torch.nn.utils.clip_grad_norm_(agent.q_network.parameters(), agent.config.max_grad_norm)
    agent.optimizer.step()
    return loss.item()


def summary_ms(seconds: list[float]) -> dict[str, float]:
    ms = np.asarray(seconds) * 1e3
    return {"p50_ms": round(float(np.median(ms)), 2), "mean_ms": round(float(ms.mean()), 2), "n": int(ms.size)}


def bench_scenario(scenario: Scenario, updates: int) -> dict[str, object]:
    dqn = DQNConfig(seed=0)
    env_config = EnvConfig()
    agent = DQNAgent(dqn, TrainConfig(bundle_id="generic", weights=RewardWeights.GENERIC).qnet)
    torch.manual_seed(0)
    with torch.no_grad():
        agent.q_network.head[-1].weight.normal_(0.0, 0.3)
    agent.target_network.load_state_dict(agent.q_network.state_dict())
    buffer = ReplayBuffer(dqn.buffer_size, seed=0)
    rng = np.random.default_rng(0)
    env = RouteEnv(scenario, "morning", weights=RewardWeights.GENERIC, config=env_config, seed=0)
    try:
        env.reset(seed=1)  # the first reset also runs the period's warm-up and saves the state
        started = time.perf_counter()
        obs, _ = env.reset(seed=2)
        reset_s = time.perf_counter() - started
        step_s: list[float] = []
        done = False
        while not done:
            action = agent.act(obs, 1.0, rng)
            started = time.perf_counter()
            next_obs, reward, done, _, _ = env.step(action)
            step_s.append(time.perf_counter() - started)
            buffer.add(obs, action, reward, next_obs, done)
            obs = next_obs
    finally:
        env.close()

    timed: dict[str, list[float]] = {"update": [], "update_all_k": []}
    for i in range(updates):
        batch = buffer.sample(dqn.batch_size)
        order = (("update", agent.update), ("update_all_k", lambda b: update_all_k(agent, b)))
        for name, step in order if i % 2 == 0 else order[::-1]:
            started = time.perf_counter()
            step(batch)
            timed[name].append(time.perf_counter() - started)
    update, update_all_k_ = summary_ms(timed["update"]), summary_ms(timed["update_all_k"])
    step = summary_ms(step_s)
    updates_per_episode = env_config.requests_per_episode / dqn.train_frequency
    env_s = step["mean_ms"] * env_config.requests_per_episode / 1e3

    def episode(update_ms: float) -> dict[str, float]:
        total = env_s + updates_per_episode * update_ms / 1e3 + reset_s
        return {"seconds": round(total, 2), "episodes_per_minute": round(60.0 / total, 2)}

    return {
        "edges": scenario.network.num_edges,
        "junctions": scenario.network.num_junctions,
        "reset_ms": round(reset_s * 1e3, 1),
        "env_step": step,
        "update": update,
        "update_all_k": update_all_k_,
        "update_speedup": round(update_all_k_["p50_ms"] / update["p50_ms"], 2),
        "episode_estimate": {"now": episode(update["mean_ms"]), "all_k": episode(update_all_k_["mean_ms"])},
        "batch_size": dqn.batch_size,
        "k": env_config.k,
        "train_frequency": dqn.train_frequency,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--updates", type=int, default=20, help="timed updates of each kind per scenario")
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "training.json")
    args = parser.parse_args()
    torch.set_num_threads(1)
    report: dict = {
        "what": "per-request env step and per-batch DQN update time, one training episode of random actions",
        "torch_version": torch.__version__,
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "load_average": list(os.getloadavg())},
        "scenarios": {},
        "skipped": {},
    }
    for name, folder in SCENARIOS:
        root = REPO / folder
        if not (root / "scenario.json").is_file():
            report["skipped"][name] = f"{folder} does not exist (bench/foundation.py builds it)"
            continue
        print(f"{name} ...", flush=True)
        report["scenarios"][name] = result = bench_scenario(Scenario.load(root), args.updates)
        print(
            f"  env step p50 {result['env_step']['p50_ms']} ms; update p50 {result['update']['p50_ms']} ms "
            f"(all-K online pass {result['update_all_k']['p50_ms']} ms, x{result['update_speedup']}); "
            f"episode ~{result['episode_estimate']['now']['seconds']} s",
            flush=True,
        )
    report["machine"]["load_average_after"] = list(os.getloadavg())
    write_json_report(args.out, report)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
