"""DQN training in SUMO: the generic model first, then preference models fine-tuned from it.

``train`` runs episodes of ``RouteEnv``; every ``eval_every`` episodes it freezes the agent and
runs ``eval_episodes`` greedy episodes on fixed seeds, and keeps the best evaluated weights as a
bundle. A run shorter than ``eval_every`` is evaluated the same way once, after its last episode, so
a bundle's best evaluation reward is always an evaluation's. Curves go to ``curves.csv`` and
``curves.png`` (the paper's Figs. 2 and 4).
"""

from __future__ import annotations

import csv
import io
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from models.atomic_write import write_atomic
from models.bundle import BundleManifest, LoadedBundle, TrainingSummary, save_bundle, utc_now
from models.dqn import DQNAgent, DQNConfig, ReplayBuffer
from models.features import EDGE_FEATURES, NODE_FEATURES, feature_spec
from models.preferences import DPM_V1, DPM_V2, PreferenceVector
from models.qnet import QNetConfig
from models.rewards import RewardWeights
from simulator_bridge.errors import TrainConfigError
from simulator_bridge.figures import save_figure
from simulator_bridge.route_env import EnvConfig, RouteEnv
from simulator_bridge.scenario import Scenario

PREFERENCE_MODELS: dict[str, PreferenceVector] = {"dpm-v1": DPM_V1, "dpm-v2": DPM_V2}
EVAL_SEED_BASE = 1_000_000  # evaluation episodes use seeds no training episode uses


@dataclass(frozen=True)
class TrainConfig:
    """One training run."""

    bundle_id: str
    """Id of the bundle the run writes (e.g. ``generic``, ``dpm-v1``)."""
    weights: RewardWeights
    """ω_p, ω_t, ω_f of the reward."""
    preference: PreferenceVector | None = None
    """The model's attribute vector h_v; required when ω_p > 0."""
    episodes: int = 300
    """Most training episodes; ``time_budget_s`` may stop the run earlier."""
    time_budget_s: float | None = None
    """Stop after the evaluation that follows this much wall time (None: run all episodes)."""
    eval_every: int = 30
    """Episodes between evaluations (the paper freezes the model every 30 episodes)."""
    eval_episodes: int = 5
    """Greedy episodes per evaluation, on fixed seeds so evaluations compare."""
    period: str = "morning"
    """Demand period trained on (the paper trains on the 8:00 morning peak)."""
    seed: int = 0
    """Seeds SUMO, request sampling, exploration, replay and the network initialisation."""
    version: int = 1
    """Version number written into the bundle."""
    env: EnvConfig = field(default_factory=EnvConfig)
    """Episode layout: requests per episode, interval, K."""
    qnet: QNetConfig = field(
        default_factory=lambda: QNetConfig(
            node_features=len(NODE_FEATURES), edge_features=len(EDGE_FEATURES), hidden_size=32, head_hidden=32
        )
    )
    """Architecture for a fresh model (fine-tuning keeps the parent's). Width 32 rather than 64
    makes a DQN update about 3x cheaper on 2 CPU cores, which buys episodes; the default network's
    ~50 junctions do not need more."""

    def __post_init__(self) -> None:
        if not isinstance(self.bundle_id, str) or not self.bundle_id:
            raise TrainConfigError(f"TrainConfig.bundle_id must be a non-empty string, got {self.bundle_id!r}")
        if not isinstance(self.weights, RewardWeights):
            raise TrainConfigError(f"TrainConfig.weights must be RewardWeights, got {type(self.weights).__name__}")
        if self.weights.satisfaction > 0 and self.preference is None:
            raise TrainConfigError("TrainConfig.preference is required when the satisfaction weight ω_p > 0 (r_p needs an attribute vector)")
        for name in ("episodes", "eval_every", "eval_episodes", "version"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise TrainConfigError(f"TrainConfig.{name} must be a positive integer, got {value!r}")
        # Episode seeds are seed * 100_003 + episode and numpy refuses negative seeds.
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise TrainConfigError(f"TrainConfig.seed must be an integer >= 0, got {self.seed!r}")
        budget = self.time_budget_s
        if budget is not None and (isinstance(budget, bool) or not isinstance(budget, (int, float)) or not math.isfinite(budget) or budget <= 0):
            raise TrainConfigError(f"TrainConfig.time_budget_s must be None or a finite number of seconds > 0, got {budget!r}")
        if not isinstance(self.period, str) or not self.period:
            raise TrainConfigError(f"TrainConfig.period must be a non-empty period name (e.g. morning), got {self.period!r}")


@dataclass
class TrainResult:
    bundle_path: Path
    best_eval_reward: float
    episodes: int
    wall_s: float
    episodes_per_minute: float


def _bundle_manifest(
    config: TrainConfig, agent: DQNAgent, scenario: Scenario, episodes: int, best: float, eps_per_min: float, parent: str | None
) -> BundleManifest:
    pref = config.preference
    return BundleManifest(
        format_version=1,
        id=config.bundle_id,
        version=config.version,
        kind="preference" if pref is not None else "generic",
        attribute_vector=None if pref is None else {k: v for k, v in pref.to_dict().items() if k != "priorities"},
        priorities=() if pref is None else tuple(pref.priorities),
        reward_weights=config.weights.to_dict(),
        k=config.env.k,
        architecture=agent.qnet_config.to_dict(),
        feature_spec=feature_spec(),
        network_fingerprint=scenario.network.fingerprint,
        training=TrainingSummary(
            episodes=episodes,
            best_eval_reward=round(best, 6),
            seed=config.seed,
            date=utc_now(),
            scenario=scenario.root.name,
            period=config.period,
            episodes_per_minute=round(eps_per_min, 3),
            parent=parent,
        ),
    )


def run_episode(env: RouteEnv, agent: DQNAgent, *, seed: int, epsilon: float, rng: np.random.Generator) -> dict[str, float]:
    """One episode without learning (evaluation); returns mean reward and its components."""
    obs, _ = env.reset(seed=seed)
    done = False
    while not done:
        action = agent.act(obs, epsilon, rng) if epsilon > 0 else agent.greedy_action(obs)
        obs, _, done, _, _ = env.step(action)
    return episode_means(env)


def evaluation_reward(env: RouteEnv, agent: DQNAgent, episodes: int, rng: np.random.Generator) -> float:
    """Mean reward of ``episodes`` greedy episodes on the fixed evaluation seeds."""
    return float(np.mean([run_episode(env, agent, seed=EVAL_SEED_BASE + i, epsilon=0.0, rng=rng)["reward"] for i in range(episodes)]))


def episode_means(env: RouteEnv) -> dict[str, float]:
    rewards = env.log.rewards
    means = {
        "reward": float(np.mean([r.total for r in rewards])),
        "r_t": float(np.mean([r.time for r in rewards])),
        "r_f": float(np.mean([r.flow for r in rewards])),
    }
    sat = [r.satisfaction for r in rewards if r.satisfaction is not None]
    means["r_p"] = float(np.mean(sat)) if sat else float("nan")
    return means


def train(
    scenario: Scenario,
    config: TrainConfig,
    out_dir: str | Path,
    *,
    dqn: DQNConfig | None = None,
    init_from: LoadedBundle | None = None,
    progress: bool = True,
) -> TrainResult:
    """Train one model and write ``<out_dir>/<id>.bundle``, ``curves.csv`` and ``curves.png``."""
    from tqdm import tqdm

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    dqn = dqn or DQNConfig(seed=config.seed)
    qnet_config = config.qnet
    if init_from is not None:
        qnet_config = QNetConfig.from_dict(init_from.manifest.architecture)
    torch.set_num_threads(1)  # small graphs: threads cost more than they give, and SUMO needs a core
    agent = DQNAgent(dqn, qnet_config)
    if init_from is not None:
        agent.load_q_weights(init_from.state_dict)
    buffer = ReplayBuffer(dqn.buffer_size, seed=config.seed)
    rng = np.random.default_rng(config.seed)
    env = RouteEnv(scenario, config.period, weights=config.weights, preference=config.preference, config=config.env, seed=config.seed)

    bundle_path = out_dir / f"{config.bundle_id}.bundle"
    curve_rows: list[dict[str, float]] = []
    best_eval, best_state, episodes_done = -math.inf, None, 0
    started = time.perf_counter()
    global_step = 0
    bar = tqdm(total=config.episodes, desc=f"train {config.bundle_id}", disable=not progress, unit="ep")
    try:
        for episode in range(1, config.episodes + 1):
            obs, _ = env.reset(seed=config.seed * 100_003 + episode)
            done = False
            losses: list[float] = []
            while not done:
                action = agent.act(obs, agent.epsilon_at(global_step), rng)
                next_obs, reward, done, _, _ = env.step(action)
                buffer.add(obs, action, reward, next_obs, done)
                if agent.train_due(global_step):
                    losses.append(agent.update(buffer.sample(dqn.batch_size))["loss"])
                obs = next_obs
                global_step += 1
            row = {"episode": episode, **episode_means(env), "epsilon": agent.epsilon_at(global_step)}
            row["loss"] = float(np.mean(losses)) if losses else float("nan")
            row["eval_reward"] = float("nan")
            episodes_done = episode
            # A run shorter than eval_every gets its one evaluation after its last episode.
            if episode % config.eval_every == 0 or (best_state is None and episode == config.episodes):
                row["eval_reward"] = evaluation_reward(env, agent, config.eval_episodes, rng)
                if row["eval_reward"] > best_eval:
                    best_eval = row["eval_reward"]
                    best_state = {k: v.clone() for k, v in agent.q_network.state_dict().items()}
            row["wall_s"] = time.perf_counter() - started
            curve_rows.append(row)
            recent = [r["reward"] for r in curve_rows[-30:]]
            bar.update(1)
            bar.set_postfix(mean_reward=f"{np.mean(recent):.3f}", eps=f"{row['epsilon']:.2f}", best_eval=f"{best_eval:.3f}")
            if not math.isnan(row["eval_reward"]):
                # One line per evaluation, also without the bar, so that a long run's log shows its progress.
                tqdm.write(
                    f"{config.bundle_id} episode {episode}: evaluation {row['eval_reward']:.3f} (best {best_eval:.3f}), "
                    f"mean reward of the last {len(recent)} {np.mean(recent):.3f}, {episode / (row['wall_s'] / 60.0):.1f} episodes/min"
                )
            if (
                config.time_budget_s is not None
                and row["wall_s"] > config.time_budget_s
                and not math.isnan(row["eval_reward"])
            ):
                break
    finally:
        bar.close()
        env.close()

    wall = time.perf_counter() - started
    assert best_state is not None  # every run ends on an evaluation (above), and a budget stops only after one
    eps_per_min = episodes_done / (wall / 60.0)
    parent = init_from.manifest.ref if init_from is not None else None
    manifest = _bundle_manifest(config, agent, scenario, episodes_done, best_eval, eps_per_min, parent)
    save_bundle(bundle_path, manifest, best_state)
    write_curves(out_dir / f"{config.bundle_id}.curves.csv", curve_rows)
    plot_curves(
        out_dir / f"{config.bundle_id}.curves.png", curve_rows, title=f"{config.bundle_id}: mean reward per episode", eval_episodes=config.eval_episodes
    )
    write_atomic(
        out_dir / f"{config.bundle_id}.train.json",
        json.dumps(
            {
                "bundle": bundle_path.name,
                "episodes": episodes_done,
                "wall_s": round(wall, 1),
                "episodes_per_minute": round(eps_per_min, 2),
                "best_eval_reward": best_eval,
                "dqn": dqn.to_dict(),
                "env": asdict(config.env),
                "weights": config.weights.to_dict(),
                "period": config.period,
                "seed": config.seed,
            },
            indent=2,
        ),
    )
    return TrainResult(bundle_path, best_eval, episodes_done, wall, eps_per_min)


def write_curves(path: Path, rows: list[dict[str, float]]) -> None:
    columns = ["episode", "reward", "r_p", "r_t", "r_f", "epsilon", "loss", "eval_reward", "wall_s"]
    buffer = io.StringIO(newline="")
    writer = csv.DictWriter(buffer, fieldnames=columns, extrasaction="ignore")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: ("" if isinstance(row.get(k), float) and math.isnan(row[k]) else row.get(k)) for k in columns})
    write_atomic(path, buffer.getvalue())


def plot_curves(path: Path, rows: list[dict[str, float]], *, title: str, eval_episodes: int = 5) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    episodes = np.array([r["episode"] for r in rows])
    rewards = np.array([r["reward"] for r in rows])
    window = max(1, min(30, len(rewards)))
    rolling = np.convolve(rewards, np.ones(window) / window, mode="valid")
    evals = [(r["episode"], r["eval_reward"]) for r in rows if not math.isnan(r["eval_reward"])]
    fig, ax = plt.subplots(figsize=(7, 3.5), dpi=120)
    ax.plot(episodes, rewards, color="tab:blue", alpha=0.3, lw=0.8, label="training episode")
    ax.plot(episodes[window - 1 :], rolling, color="tab:blue", lw=1.8, label=f"training, {window}-episode mean")
    if evals:
        ax.plot(*zip(*evals), "o-", color="tab:red", ms=4, lw=1.2, label=f"evaluation ({eval_episodes} greedy episodes)")
    ax.set_xlabel("episode")
    ax.set_ylabel("mean reward")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
