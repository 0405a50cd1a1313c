"""The DQN learner of the route agent (paper Sec. IV-C), in the style of CleanRL's ``dqn.py``.

One transition is one route request: the observation is the request's graph and its K candidate
masks, the action the index of the chosen candidate, the reward the paper's r of that route. The
pieces: ``DQNConfig`` (the hyperparameters), ``linear_schedule`` (the ε of ε-greedy),
``ReplayBuffer`` (a seeded ring buffer that stores what a network's transitions share once) and
``DQNAgent`` (Q-network, target network, Adam, ``act`` and ``update``); the SUMO training loop in
``simulator_bridge`` drives them.
Design notes (and a typical loop): docs/architecture.md#models-dqn
"""

from __future__ import annotations

import copy
import math
from dataclasses import asdict, dataclass, fields
from typing import Any, Mapping

import numpy as np
import torch
import torch.nn.functional as F

from models.features import REQUEST_NODE_COLUMNS, GraphFeatures, tensors_equal
from models.qnet import QNetConfig, RouteQNetwork


@dataclass(frozen=True)
class DQNConfig:
    """Hyperparameters of DQN training; recorded in a bundle's training summary by the caller."""

    learning_rate: float = 5e-4
    """Adam step size. Larger than CleanRL's Atari 2.5e-4: the network is small and the targets,
    with a small γ, are close to plain rewards in [0, 1], so they move little between updates."""
    learning_rate_end: float | None = None
    """Adam step size after ``learning_rate_decay_updates`` gradient steps, reached linearly from
    ``learning_rate``; None keeps the step size constant (CleanRL's choice). A falling step size
    lets the Q-values settle on the mean of noisy TD targets instead of following the latest
    batches: the continuation value of a request barely depends on the candidate taken, so what a
    constant step size leaves there is noise."""
    learning_rate_decay_updates: int = 0
    """Gradient steps over which the step size falls to ``learning_rate_end``, then stays there."""
    gamma: float = 0.5
    """Discount γ of the TD target r + γ max_a' Q_target(s', a'). Requests are mostly independent:
    each comes from another driver with its own source and destination, and the chosen route
    changes the next requests' rewards only through one vehicle's share of the congestion. A large
    γ would make every Q-value mostly the value of unrelated future requests (noise the action
    cannot change, and Q-values up to 1/(1-γ) times the reward scale); γ = 0.5 keeps a short
    horizon (about two requests) for that congestion effect and Q-values within [0, 2]."""
    buffer_size: int = 10_000
    """Replay capacity in transitions (about 67 episodes of 150 requests). Each slot holds two
    observations, about 2·(E·(4·F_e + K) + 4·2·N) bytes: ~30 KB for a 300-road network."""
    batch_size: int = 32
    """Transitions per gradient step: the target scores all K candidates of each next observation
    (32·K graph copies, without gradients), the online network only the taken one (32 copies)."""
    learning_starts: int = 500
    """Environment steps of pure collection before the first update, so the first batches are not
    drawn from a handful of transitions."""
    train_frequency: int = 4
    """One gradient step every this many environment steps (CleanRL's and SB3's default): each
    transition is replayed batch_size / 4 = 8 times on average. An update is not cheap: on the
    default scenario it takes about 70 ms on one shared CPU core (``bench/training.py``), against
    about 16 ms for a request's env step, so one update per request would dominate training."""
    target_network_frequency: int = 250
    """Gradient steps between target-network syncs; with ``train_frequency`` 4 that is every
    1,000 requests (about 7 episodes). CleanRL counts environment steps instead; this counts
    updates so that the sync rate does not change with ``train_frequency``."""
    tau: float = 1.0
    """Sync weight: target ← τ·online + (1-τ)·target at each sync; 1.0 is DQN's hard copy."""
    epsilon_start: float = 1.0
    """ε of ε-greedy at step 0: all-random exploration."""
    epsilon_end: float = 0.05
    """ε after the decay; kept above 0 so the replay keeps seeing the other candidates."""
    exploration_steps: int = 7_500
    """Environment steps over which ε falls linearly from start to end (50 episodes of 150)."""
    max_grad_norm: float = 10.0
    """Gradients are clipped to this global L2 norm (SB3's DQN default), which guards the
    first updates, when the TD errors of a fresh network can be large."""
    seed: int = 1
    """Seeds the network initialisation (``torch.manual_seed``); the caller seeds the replay
    buffer and the exploration Generator with it too, so a run repeats exactly."""

    def __post_init__(self) -> None:
        for name in ("buffer_size", "batch_size", "train_frequency", "target_network_frequency"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"DQNConfig.{name} must be a positive integer, got {value!r}")
        for name in ("learning_starts", "exploration_steps", "learning_rate_decay_updates"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"DQNConfig.{name} must be an integer >= 0, got {value!r}")
        if not (isinstance(self.seed, int) and not isinstance(self.seed, bool)):
            raise ValueError(f"DQNConfig.seed must be an integer, got {self.seed!r}")
        checks = (
            ("learning_rate", self.learning_rate > 0, "positive"),
            ("gamma", 0 <= self.gamma < 1, "in [0, 1)"),
            ("tau", 0 < self.tau <= 1, "in (0, 1]"),
            ("epsilon_start", 0 <= self.epsilon_start <= 1, "in [0, 1]"),
            ("epsilon_end", 0 <= self.epsilon_end <= 1, "in [0, 1]"),
            ("max_grad_norm", self.max_grad_norm > 0, "positive"),
        )
        for name, ok, what in checks:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or not ok:
                raise ValueError(f"DQNConfig.{name} must be a finite number {what}, got {value!r}")
        end = self.learning_rate_end
        if end is not None and (isinstance(end, bool) or not isinstance(end, (int, float)) or not math.isfinite(end) or not 0 < end <= self.learning_rate):
            raise ValueError(f"DQNConfig.learning_rate_end must be None or a finite number in (0, learning_rate], got {end!r}")
        if end is not None and self.learning_rate_decay_updates < 1:
            raise ValueError(
                "DQNConfig.learning_rate_end needs learning_rate_decay_updates >= 1 (the gradient steps over which "
                f"the step size falls to it), got {self.learning_rate_decay_updates}; or leave learning_rate_end None"
            )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "DQNConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown DQN config keys {unknown}; known: {sorted(known)}")
        return cls(**dict(data))


def linear_schedule(start: float, end: float, duration: int, t: int) -> float:
    """The value at step t of a line from ``start`` (t = 0) to ``end`` (t >= duration), then flat."""
    if duration <= 0 or t >= duration:
        return float(end)
    return float(start + (end - start) * max(t, 0) / duration)


@dataclass(eq=False)
class RouteObservation:
    """What the agent sees for one route request: the graph and its K candidates.

    ``masks`` is (K, E) with 1 on each candidate's roads (``models.features.candidate_masks``),
    ``valid`` (K,) bool marks the rows that hold a real candidate (the rest are padding), and
    ``candidate_x`` (K, F_c) holds each candidate's own features (``models.features.candidate_features``);
    None only for a network built with ``QNetConfig(candidate_features=0)``.
    """

    graph: GraphFeatures
    masks: torch.Tensor
    valid: torch.Tensor
    candidate_x: torch.Tensor | None = None

    def __post_init__(self) -> None:
        e = self.graph.num_edges
        if self.masks.ndim != 2 or self.masks.shape[1] != e or self.masks.shape[0] < 1:
            raise ValueError(f"masks must be (K, E) = (K, {e}) with K >= 1, got {tuple(self.masks.shape)}")
        if tuple(self.valid.shape) != (self.masks.shape[0],) or self.valid.dtype != torch.bool:
            raise ValueError(f"valid must be a ({self.masks.shape[0]},) bool tensor, got {tuple(self.valid.shape)} {self.valid.dtype}")
        if not bool(self.valid.any()):
            raise ValueError("observation has no valid candidate; a request needs at least one candidate path")
        if self.candidate_x is not None and (self.candidate_x.ndim != 2 or self.candidate_x.shape[0] != self.masks.shape[0]):
            raise ValueError(f"candidate_x must be (K, F_c) with K = {self.masks.shape[0]}, got {tuple(self.candidate_x.shape)}")

    def __eq__(self, other: object) -> bool:
        # By value, as Gymnasium's checks compare observations (a same seed gives an equal one).
        if not isinstance(other, RouteObservation):
            return NotImplemented
        return self.graph == other.graph and all(
            tensors_equal(getattr(self, f), getattr(other, f)) for f in ("masks", "valid", "candidate_x")
        )

    __hash__ = None  # type: ignore[assignment]  # mutable tensors

    @property
    def candidate_width(self) -> int:
        return 0 if self.candidate_x is None else int(self.candidate_x.shape[1])

    @property
    def k(self) -> int:
        return int(self.masks.shape[0])


@dataclass
class ObservationBatch:
    """B observations in the form ``RouteQNetwork.forward_batch`` takes."""

    graphs: list[GraphFeatures]
    masks: torch.Tensor  # (B, K, E) float32
    valid: torch.Tensor  # (B, K) bool
    candidate_x: torch.Tensor | None = None  # (B, K, F_c) float32, None when the observations have none


@dataclass
class ReplayBatch:
    """A sample of transitions; ``indices`` are the buffer slots they came from."""

    observations: ObservationBatch
    actions: torch.Tensor  # (B,) int64
    rewards: torch.Tensor  # (B,) float32
    next_observations: ObservationBatch
    dones: torch.Tensor  # (B,) float32, 1 where the episode terminated after the action
    indices: np.ndarray  # (B,) int64

    def __len__(self) -> int:
        return int(self.actions.shape[0])


class _ObservationSlots:
    """Per-slot storage of the parts of an observation that vary within one network."""

    def __init__(self, capacity: int, num_nodes: int, num_edges: int, edge_features: int, k: int, candidate_features: int) -> None:
        self.request_x = torch.zeros((capacity, num_nodes, len(REQUEST_NODE_COLUMNS)), dtype=torch.float32)
        self.candidate_x = torch.zeros((capacity, k, candidate_features), dtype=torch.float32)
        self.edge_attr = torch.zeros((capacity, num_edges, edge_features), dtype=torch.float32)
        self.masks = torch.zeros((capacity, k, num_edges), dtype=torch.bool)  # 0/1, so bool is exact
        self.valid = torch.zeros((capacity, k), dtype=torch.bool)

    def put(self, slot: int, obs: RouteObservation) -> None:
        self.request_x[slot] = obs.graph.node_x[:, list(REQUEST_NODE_COLUMNS)]
        self.edge_attr[slot] = obs.graph.edge_attr
        self.masks[slot] = obs.masks > 0
        self.valid[slot] = obs.valid
        if obs.candidate_x is not None:
            self.candidate_x[slot] = obs.candidate_x

    def get(self, slots: np.ndarray, static_node_x: torch.Tensor, edge_index: torch.Tensor) -> ObservationBatch:
        index = torch.from_numpy(slots)
        graphs = []
        for slot in slots:
            node_x = static_node_x.clone()
            node_x[:, list(REQUEST_NODE_COLUMNS)] = self.request_x[slot]
            graphs.append(GraphFeatures(node_x=node_x, edge_index=edge_index, edge_attr=self.edge_attr[slot]))
        candidate_x = self.candidate_x[index] if self.candidate_x.shape[2] else None
        return ObservationBatch(graphs=graphs, masks=self.masks[index].to(torch.float32), valid=self.valid[index], candidate_x=candidate_x)

    @property
    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in (self.request_x, self.edge_attr, self.masks, self.valid, self.candidate_x))


class ReplayBuffer:
    """A ring buffer of transitions on one road network, sampled uniformly with a seeded Generator.

    All transitions must share the network: its ``edge_index`` and the snapshot-independent node
    columns are stored once (taken from the first transition, checked on every later one); each
    slot keeps only the request flags of the nodes, the edge features, the masks (as bool) and the
    valid flags of the observation and of the next observation. Storage is allocated on the first
    ``add``; ``nbytes`` reports it.
    """

    def __init__(self, capacity: int, seed: int | np.random.Generator = 0) -> None:
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1:
            raise ValueError(f"replay capacity must be a positive integer, got {capacity!r}")
        self.capacity = capacity
        self.rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        self.position = 0  # the slot the next add writes
        self.size = 0
        self._edge_index: torch.Tensor | None = None
        self._static_node_x: torch.Tensor | None = None
        self._obs: _ObservationSlots | None = None
        self._next: _ObservationSlots | None = None
        self.actions = torch.zeros(capacity, dtype=torch.long)
        self.rewards = torch.zeros(capacity, dtype=torch.float32)
        self.dones = torch.zeros(capacity, dtype=torch.float32)

    def __len__(self) -> int:
        return self.size

    @property
    def nbytes(self) -> int:
        """Bytes held by the slot storage (0 before the first add)."""
        if self._obs is None or self._next is None:
            return 0
        return self._obs.nbytes + self._next.nbytes + sum(t.numel() * t.element_size() for t in (self.actions, self.rewards, self.dones))

    def _static_part(self, node_x: torch.Tensor) -> torch.Tensor:
        static = node_x.detach().to(torch.float32).clone()
        static[:, list(REQUEST_NODE_COLUMNS)] = 0.0
        return static

    def _check_network(self, obs: RouteObservation, which: str) -> None:
        assert self._edge_index is not None and self._static_node_x is not None and self._obs is not None
        graph = obs.graph
        if not (graph.edge_index is self._edge_index or torch.equal(graph.edge_index, self._edge_index)):
            raise ValueError(f"{which} is on another road network than the buffer's first transition; use one buffer per network")
        if graph.node_x.shape != self._static_node_x.shape or not torch.equal(self._static_part(graph.node_x), self._static_node_x):
            raise ValueError(
                f"{which} has other junction features than the buffer's first transition; only the request columns "
                "(is_source, is_destination) may differ between transitions of one network"
            )
        if tuple(graph.edge_attr.shape) != tuple(self._obs.edge_attr.shape[1:]):
            raise ValueError(f"{which} edge_attr has shape {tuple(graph.edge_attr.shape)}, expected {tuple(self._obs.edge_attr.shape[1:])}")
        if obs.k != self._obs.masks.shape[1]:
            raise ValueError(f"{which} has K={obs.k} candidates but the buffer holds K={self._obs.masks.shape[1]}")
        if obs.candidate_width != self._obs.candidate_x.shape[2]:
            raise ValueError(
                f"{which} has {obs.candidate_width} candidate features but the buffer's first transition had "
                f"{self._obs.candidate_x.shape[2]}; build every observation with the same feature spec"
            )
        if not bool(((obs.masks == 0) | (obs.masks == 1)).all()):
            raise ValueError(f"{which} masks must hold only 0 and 1 (build them with models.features.candidate_masks)")

    def add(self, obs: RouteObservation, action: int, reward: float, next_obs: RouteObservation, done: bool) -> None:
        """Store one transition, overwriting the oldest once the buffer is full."""
        if self._obs is None:
            graph = obs.graph
            self._edge_index = graph.edge_index.clone()
            self._static_node_x = self._static_part(graph.node_x)
            args = (self.capacity, graph.num_nodes, graph.num_edges, int(graph.edge_attr.shape[1]), obs.k, obs.candidate_width)
            self._obs, self._next = _ObservationSlots(*args), _ObservationSlots(*args)
        assert self._next is not None
        self._check_network(obs, "observation")
        self._check_network(next_obs, "next observation")
        if isinstance(action, bool) or not isinstance(action, (int, np.integer)) or not 0 <= action < obs.k:
            raise ValueError(f"action must be a candidate index in 0..{obs.k - 1}, got {action!r}")
        if not bool(obs.valid[action]):
            raise ValueError(f"action {action} is a padding row (valid is False); the agent must choose a real candidate")
        if not math.isfinite(float(reward)):
            raise ValueError(f"reward must be a finite number, got {reward!r}")
        slot = self.position
        self._obs.put(slot, obs)
        self._next.put(slot, next_obs)
        self.actions[slot] = int(action)
        self.rewards[slot] = float(reward)
        self.dones[slot] = 1.0 if done else 0.0
        self.position = (self.position + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch_size: int) -> ReplayBatch:
        """``batch_size`` transitions drawn uniformly, with replacement, from the filled slots."""
        if self.size == 0 or self._obs is None or self._next is None:
            raise ValueError("cannot sample from an empty replay buffer; add transitions first (see DQNConfig.learning_starts)")
        if batch_size < 1:
            raise ValueError(f"batch size must be at least 1, got {batch_size}")
        assert self._static_node_x is not None and self._edge_index is not None
        slots = self.rng.integers(0, self.size, size=batch_size)
        index = torch.from_numpy(slots)
        return ReplayBatch(
            observations=self._obs.get(slots, self._static_node_x, self._edge_index),
            actions=self.actions[index],
            rewards=self.rewards[index],
            next_observations=self._next.get(slots, self._static_node_x, self._edge_index),
            dones=self.dones[index],
            indices=slots,
        )


class DQNAgent:
    """The learner: online and target ``RouteQNetwork``, Adam, ε-greedy acting and TD updates.

    ``torch.manual_seed(config.seed)`` is called before the network is built, so two agents with
    the same seed start from the same weights and, fed the same batches, stay identical.
    """

    def __init__(self, config: DQNConfig | None = None, qnet_config: QNetConfig | None = None) -> None:
        self.config = config = config or DQNConfig()
        torch.manual_seed(config.seed)
        self.q_network = RouteQNetwork(qnet_config)
        self.target_network = copy.deepcopy(self.q_network)
        self.target_network.requires_grad_(False)
        self.optimizer = torch.optim.Adam(self.q_network.parameters(), lr=config.learning_rate)
        self.updates = 0

    @property
    def qnet_config(self) -> QNetConfig:
        return self.q_network.config

    def learning_rate_at(self, updates: int) -> float:
        """Adam's step size for the gradient step after ``updates`` earlier ones."""
        c = self.config
        if c.learning_rate_end is None:
            return c.learning_rate
        return linear_schedule(c.learning_rate, c.learning_rate_end, c.learning_rate_decay_updates, updates)

    def epsilon_at(self, step: int) -> float:
        """ε at environment step ``step`` of the linear decay."""
        c = self.config
        return linear_schedule(c.epsilon_start, c.epsilon_end, c.exploration_steps, step)

    def train_due(self, step: int) -> bool:
        """Whether the loop should call ``update`` after environment step ``step`` (0-based)."""
        return step >= self.config.learning_starts and step % self.config.train_frequency == 0

    def act(self, obs: RouteObservation, epsilon: float, rng: np.random.Generator) -> int:
        """ε-greedy candidate index; padding rows (``valid`` False) are never chosen."""
        valid = np.flatnonzero(obs.valid.cpu().numpy())
        # Draw the coin on every call so the Generator advances the same way whatever ε is.
        if rng.random() < epsilon:
            return int(rng.choice(valid))
        return self.greedy_action(obs)

    def greedy_action(self, obs: RouteObservation) -> int:
        """The valid candidate with the highest Q-value."""
        with torch.no_grad():
            q = self.q_network(obs.graph, obs.masks, obs.valid, candidate_x=obs.candidate_x)
        return int(torch.argmax(q))

    def update(self, batch: ReplayBatch) -> dict[str, float]:
        """One gradient step on the TD error of ``batch``; returns loss, mean Q and mean TD target.

        The loss is the mean squared TD error, as in CleanRL's DQN. Huber's robustness to large
        errors is not needed here: rewards lie in [0, 1] and Q-values in [0, 1/(1-γ)], so TD errors
        are bounded, and the squared error makes Q estimate the mean return rather than a
        compromise between mean and median.
        """
        obs, nxt = batch.observations, batch.next_observations
        with torch.no_grad():
            # forward_batch gives -inf at padding rows, so the max runs over valid candidates only.
            target_max = self.target_network.forward_batch(nxt.graphs, nxt.masks, nxt.valid, candidate_x=nxt.candidate_x).max(dim=1).values
            td_target = batch.rewards + self.config.gamma * target_max * (1.0 - batch.dones)
        # Only the taken candidate's value enters the loss, and candidates share nothing in the
        # network, so only its graph copy is scored: B copies instead of B·K through the pass that
        # carries gradients, with the same loss and gradients.
        rows = torch.arange(len(batch), device=obs.masks.device)
        taken_x = None if obs.candidate_x is None else obs.candidate_x[rows, batch.actions][:, None]
        old_val = self.q_network.forward_batch(obs.graphs, obs.masks[rows, batch.actions][:, None], candidate_x=taken_x).squeeze(1)
        loss = F.mse_loss(old_val, td_target)

        self.optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.q_network.parameters(), self.config.max_grad_norm)
        for group in self.optimizer.param_groups:
            group["lr"] = self.learning_rate_at(self.updates)
        self.optimizer.step()
        self.updates += 1

        if self.updates % self.config.target_network_frequency == 0:
            tau = self.config.tau
            with torch.no_grad():
                for target_param, q_param in zip(self.target_network.parameters(), self.q_network.parameters()):
                    target_param.copy_(tau * q_param + (1.0 - tau) * target_param)
        return {"loss": loss.item(), "q_mean": old_val.detach().mean().item(), "td_target_mean": td_target.mean().item()}

    # ---- checkpoints and fine-tuning -----------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume training: both networks, Adam's moments, the update count."""
        return {
            "q_network": self.q_network.state_dict(),
            "target_network": self.target_network.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "updates": self.updates,
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Resume from ``state_dict()`` output of an agent with the same architecture."""
        missing = sorted({"q_network", "target_network", "optimizer", "updates"} - set(state))
        if missing:
            raise ValueError(f"DQN agent state lacks {missing}; pass the output of DQNAgent.state_dict()")
        self.q_network.load_state_dict(state["q_network"])
        self.target_network.load_state_dict(state["target_network"])
        # Optimizer.load_state_dict keeps the given moment tensors as they are; copy them so that
        # this agent and the one the state came from do not step each other's Adam moments.
        self.optimizer.load_state_dict(copy.deepcopy(state["optimizer"]))
        self.updates = int(state["updates"])

    def load_q_weights(self, q_state_dict: Mapping[str, torch.Tensor]) -> None:
        """Start from a trained Q-network (e.g. a generic bundle's weights, to fine-tune a preference model).

        Both networks get the weights; Adam starts afresh, since the old moments belong to
        another reward, and the update count restarts so target syncs follow this run's steps.
        """
        self.q_network.load_state_dict(dict(q_state_dict))
        self.target_network.load_state_dict(self.q_network.state_dict())
        self.optimizer = torch.optim.Adam(self.q_network.parameters(), lr=self.config.learning_rate)
        self.updates = 0
