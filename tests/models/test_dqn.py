"""DQN learner: batched scoring, TD targets by hand, ε-greedy, replay buffer, learning, repeatability."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from models.dqn import DQNAgent, DQNConfig, ReplayBatch, ReplayBuffer, RouteObservation, linear_schedule
from models.features import (
    EDGE_FEATURE_NAMES,
    NUM_CANDIDATE_FEATURES,
    NUM_EDGE_FEATURES,
    NUM_NODE_FEATURES,
    REQUEST_NODE_COLUMNS,
    FeatureBuilder,
    GraphFeatures,
    candidate_masks,
)
from models.network import JUNCTION_SIMPLE, ROAD_STRAIGHT, RoadNetwork
from models.qnet import QNetConfig, RouteQNetwork
from models.snapshot import Snapshot

K = 4
SMALL_NET = QNetConfig(hidden_size=32, num_layers=2, head_hidden=32)


def grid_network(side: int = 4, spacing: float = 100.0) -> RoadNetwork:
    """A side x side grid of two-way 100 m roads, one lane, 13.9 m/s, no signals."""
    ids = tuple(f"J{r}_{c}" for r in range(side) for c in range(side))
    xy = np.array([[c * spacing, r * spacing] for r in range(side) for c in range(side)], dtype=np.float64)
    pairs: list[tuple[int, int]] = []
    for r in range(side):
        for c in range(side):
            i = r * side + c
            for j in ([i + 1] if c + 1 < side else []) + ([i + side] if r + 1 < side else []):
                pairs += [(i, j), (j, i)]
    e = len(pairs)
    return RoadNetwork(
        junction_ids=ids,
        junction_xy=xy,
        roundabout_junction=np.zeros(len(ids), dtype=bool),
        edge_ids=tuple(f"{ids[a]}-{ids[b]}" for a, b in pairs),
        edge_from=np.array([a for a, _ in pairs], dtype=np.int32),
        edge_to=np.array([b for _, b in pairs], dtype=np.int32),
        lanes=np.ones(e, dtype=np.int16),
        length=np.full(e, spacing),
        speed_limit=np.full(e, 13.9),
        road_type=np.full(e, ROAD_STRAIGHT, dtype=np.int8),
        complexity=np.full(e, JUNCTION_SIMPLE, dtype=np.int8),
        signalised=np.zeros(e, dtype=bool),
        tls_id=("",) * e,
        tls_link_index=np.full(e, -1, dtype=np.int32),
        edge_shapes=tuple(xy[[a, b]] for a, b in pairs),
    )


@pytest.fixture(autouse=True)
def one_torch_thread():
    """These graphs are tiny: a second thread only adds spin-waiting on the shared 2-core machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def builder() -> FeatureBuilder:
    return FeatureBuilder(grid_network())


def bandit_observation(builder: FeatureBuilder, rng: np.random.Generator, num_valid: int = K) -> tuple[RouteObservation, int]:
    """Busy roads with one empty road, and K disjoint 3-road candidates.

    Returns the observation and the candidate that holds the empty road. The marked road has the
    *smaller* feature values (occupancy 0, traffic_high 0), so a network must learn to look for it:
    an untrained one, whose Q tends to grow with its path's feature values, avoids it.
    """
    network = builder.network
    snapshot = Snapshot.free_flow(network)
    occupancy = rng.uniform(0.4, 0.6, network.num_edges)
    roads = rng.permutation(network.num_edges)[: 3 * num_valid].reshape(num_valid, 3)
    marked_candidate = int(rng.integers(num_valid))
    occupancy[roads[marked_candidate, int(rng.integers(3))]] = 0.0
    snapshot.occupancy = occupancy
    source, destination = (int(v) for v in rng.choice(network.num_junctions, 2, replace=False))
    graph = builder.build(snapshot, source, destination)
    masks, valid = candidate_masks(list(roads), network.num_edges, K)
    # The same candidate features for every real candidate: the answer is only in the road features.
    candidate_x = torch.where(valid[:, None], 0.5, 0.0).expand(K, NUM_CANDIDATE_FEATURES).contiguous()
    return RouteObservation(graph=graph, masks=masks, valid=valid, candidate_x=candidate_x), marked_candidate


def net_with_random_head(seed: int) -> RouteQNetwork:
    """A default network whose head's last layer, zero in a fresh network, is random: its Q-values
    then depend on the graph, not only on the immediate reward."""
    torch.manual_seed(seed)
    net = RouteQNetwork()
    with torch.no_grad():
        net.head[-1].weight.normal_(0.0, 0.3)
    return net


def random_graph(gen: torch.Generator, num_nodes: int, num_edges: int) -> GraphFeatures:
    node_x = torch.rand((num_nodes, NUM_NODE_FEATURES), generator=gen)
    node_x[:, list(REQUEST_NODE_COLUMNS)] = 0.0
    node_x[0, REQUEST_NODE_COLUMNS[0]] = 1.0
    node_x[num_nodes - 1, REQUEST_NODE_COLUMNS[1]] = 1.0
    edge_index = torch.randint(0, num_nodes, (2, num_edges), generator=gen)
    return GraphFeatures(node_x=node_x, edge_index=edge_index, edge_attr=torch.rand((num_edges, NUM_EDGE_FEATURES), generator=gen))


def favour_padding_rows(net: RouteQNetwork) -> None:
    """Set the weights so that a path lowers the Q-value: padding rows (no path) then score highest.

    Every path-road embedding becomes 1 and the head weighs the path readout negatively, so a
    choice or a max that looked at padding rows would visibly pick them.
    """
    hidden = net.config.hidden_size
    with torch.no_grad():
        net.path_encoder.weight.zero_()
        net.path_encoder.bias.fill_(1.0)
        net.head[0].weight[:, :hidden] = 0.0
        net.head[0].weight[:, hidden:] = net.head[0].weight[:, hidden:].abs()
        net.head[0].bias.zero_()
        net.head[2].weight.fill_(-1.0)  # a fresh head's last layer is zero


# ---- forward_batch --------------------------------------------------------------------------


def test_forward_batch_equals_per_item_forward() -> None:
    net = net_with_random_head(3)
    gen = torch.Generator().manual_seed(5)
    graphs, masks, valid = [], [], []
    cx = torch.rand((6, K, NUM_CANDIDATE_FEATURES), generator=gen)
    for b in range(6):
        num_nodes = 9 + 2 * b  # graphs of different sizes must not leak into each other
        graphs.append(random_graph(gen, num_nodes, 25))
        m = (torch.rand((K, 25), generator=gen) < 0.25).float()
        v = torch.tensor([True, True, b % 2 == 0, b % 3 == 0])
        m[~v] = 0.0  # padding rows are all-zero, as candidate_masks writes them
        masks.append(m)
        valid.append(v)
    batched = net.forward_batch(graphs, torch.stack(masks), torch.stack(valid), candidate_x=cx)
    one_by_one = torch.stack([net(g, m, v, candidate_x=c) for g, m, v, c in zip(graphs, masks, valid, cx)])
    assert batched.shape == (6, K)
    assert torch.equal(torch.isinf(batched), ~torch.stack(valid))
    finite = torch.stack(valid)
    assert torch.allclose(batched[finite], one_by_one[finite], atol=1e-5, rtol=0)
    # Without a valid mask every row is scored, padding included.
    unmasked = net.forward_batch(graphs, torch.stack(masks), candidate_x=cx)
    assert torch.allclose(unmasked, torch.stack([net(g, m, candidate_x=c) for g, m, c in zip(graphs, masks, cx)]), atol=1e-5, rtol=0)


def test_forward_batch_on_feature_builder_graphs(builder: FeatureBuilder) -> None:
    net = net_with_random_head(0)
    rng = np.random.default_rng(0)
    observations = [bandit_observation(builder, rng, num_valid=3)[0] for _ in range(5)]
    batched = net.forward_batch([o.graph for o in observations], torch.stack([o.masks for o in observations]),
                                torch.stack([o.valid for o in observations]),
                                candidate_x=torch.stack([o.candidate_x for o in observations]))
    for row, obs in zip(batched, observations):
        single = net(obs.graph, obs.masks, obs.valid, candidate_x=obs.candidate_x)
        assert torch.allclose(row[obs.valid], single[obs.valid], atol=1e-5, rtol=0)
        assert bool(torch.isinf(row[~obs.valid]).all())


def test_forward_batch_rejects_mismatched_shapes(builder: FeatureBuilder) -> None:
    net = RouteQNetwork()
    obs, _ = bandit_observation(builder, np.random.default_rng(1))
    with pytest.raises(ValueError, match=r"masks must be \(B, K, E\) with B = len\(graphs\) = 2"):
        net.forward_batch([obs.graph, obs.graph], obs.masks[None])
    with pytest.raises(ValueError, match=r"graph 0 of the batch: masks must be \(K, E\)"):
        net.forward_batch([obs.graph], obs.masks[None, :, :-1])
    with pytest.raises(ValueError, match=r"valid must be \(B, K\) = \(1, 4\)"):
        net.forward_batch([obs.graph], obs.masks[None], obs.valid)


# ---- schedule and config --------------------------------------------------------------------


def test_linear_schedule_by_hand() -> None:
    # From 1.0 to 0.05 over 100 steps: slope -0.0095 per step.
    assert linear_schedule(1.0, 0.05, 100, 0) == 1.0
    assert linear_schedule(1.0, 0.05, 100, 50) == pytest.approx(0.525)
    assert linear_schedule(1.0, 0.05, 100, 99) == pytest.approx(0.0595)
    assert linear_schedule(1.0, 0.05, 100, 100) == 0.05
    assert linear_schedule(1.0, 0.05, 100, 10_000) == 0.05
    assert linear_schedule(0.2, 0.6, 4, 1) == pytest.approx(0.3)  # rising works too
    assert linear_schedule(1.0, 0.05, 0, 0) == 0.05  # no decay: the end value at once


def test_agent_epsilon_and_train_schedule() -> None:
    agent = DQNAgent(DQNConfig(epsilon_start=1.0, epsilon_end=0.1, exploration_steps=10, learning_starts=5, train_frequency=2),
                     SMALL_NET)
    assert [agent.epsilon_at(t) for t in (0, 5, 10, 20)] == pytest.approx([1.0, 0.55, 0.1, 0.1])
    assert [t for t in range(12) if agent.train_due(t)] == [6, 8, 10]


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("gamma", 1.0, r"gamma must be a finite number in \[0, 1\)"),
        ("learning_rate", 0.0, "learning_rate must be a finite number positive"),
        ("batch_size", 0, "batch_size must be a positive integer"),
        ("tau", 0.0, r"tau must be a finite number in \(0, 1\]"),
        ("epsilon_end", 1.5, r"epsilon_end must be a finite number in \[0, 1\]"),
        ("learning_starts", -1, "learning_starts must be an integer >= 0"),
        ("learning_rate_end", 1e-3, r"learning_rate_end must be None or a finite number in \(0, learning_rate\]"),
        ("learning_rate_end", 0.0, r"learning_rate_end must be None or a finite number in \(0, learning_rate\]"),
        ("learning_rate_decay_updates", -1, "learning_rate_decay_updates must be an integer >= 0"),
    ],
)
def test_config_rejects_bad_values(field: str, value: object, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        DQNConfig(**{field: value})


def test_an_annealed_step_size_needs_steps_to_fall_over() -> None:
    with pytest.raises(ValueError, match=r"learning_rate_end needs learning_rate_decay_updates >= 1"):
        DQNConfig(learning_rate=1e-3, learning_rate_end=1e-4)


def test_config_dict_round_trip() -> None:
    config = DQNConfig(gamma=0.3, seed=7)
    assert DQNConfig.from_dict(config.to_dict()) == config
    with pytest.raises(ValueError, match=r"unknown DQN config keys \['gama'\]"):
        DQNConfig.from_dict({"gama": 0.3})


# ---- acting ---------------------------------------------------------------------------------


def test_epsilon_greedy_never_picks_an_invalid_candidate(builder: FeatureBuilder) -> None:
    agent = DQNAgent(DQNConfig(seed=0), SMALL_NET)
    rng = np.random.default_rng(0)
    obs, _ = bandit_observation(builder, rng, num_valid=2)  # rows 2 and 3 are padding
    favour_padding_rows(agent.q_network)  # if the padding rows were looked at, greedy would pick them
    with torch.no_grad():
        unmasked = agent.q_network(obs.graph, obs.masks, candidate_x=obs.candidate_x)
    assert float(unmasked[2:].min()) > float(unmasked[:2].max())
    chosen = {agent.act(obs, epsilon, rng) for epsilon in (0.0, 0.5, 1.0) for _ in range(200)}
    assert chosen <= {0, 1}
    assert chosen == {0, 1}  # random steps reach both valid candidates
    greedy = agent.greedy_action(obs)
    assert greedy == int(torch.argmax(unmasked[:2]))
    assert all(agent.act(obs, 0.0, rng) == greedy for _ in range(20))


def test_observation_without_valid_candidate_is_rejected(builder: FeatureBuilder) -> None:
    obs, _ = bandit_observation(builder, np.random.default_rng(0))
    with pytest.raises(ValueError, match="no valid candidate"):
        RouteObservation(graph=obs.graph, masks=obs.masks, valid=torch.zeros(K, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"valid must be a \(4,\) bool tensor"):
        RouteObservation(graph=obs.graph, masks=obs.masks, valid=torch.ones(K))


# ---- TD target ------------------------------------------------------------------------------


def _one_transition_batch(obs: RouteObservation, action: int, reward: float, next_obs: RouteObservation, done: bool) -> ReplayBatch:
    buffer = ReplayBuffer(1, seed=0)
    buffer.add(obs, action, reward, next_obs, done)
    return buffer.sample(1)


def test_td_target_by_hand_with_stubbed_target_values(builder: FeatureBuilder, monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(2)
    obs, _ = bandit_observation(builder, rng)
    next_obs, _ = bandit_observation(builder, rng, num_valid=3)  # candidate 3 is padding
    agent = DQNAgent(DQNConfig(gamma=0.5, seed=0), SMALL_NET)
    raw_next_q = torch.tensor([[0.2, 0.8, 0.4, 5.0]])  # the padding row holds the largest raw value

    def stub(graphs, masks, valid=None, candidate_x=None):  # the forward_batch contract: -inf at padding rows
        return raw_next_q.masked_fill(~valid, float("-inf"))

    monkeypatch.setattr(agent.target_network, "forward_batch", stub)
    batch = _one_transition_batch(obs, 1, 0.25, next_obs, False)
    # r + γ max over valid = 0.25 + 0.5 * 0.8 = 0.65 (not 0.25 + 0.5 * 5.0).
    assert agent.update(batch)["td_target_mean"] == pytest.approx(0.65)
    # Terminal: no bootstrap, the target is the reward.
    assert agent.update(_one_transition_batch(obs, 1, 0.25, next_obs, True))["td_target_mean"] == pytest.approx(0.25)


def test_td_target_uses_the_real_target_network_over_valid_candidates(builder: FeatureBuilder) -> None:
    rng = np.random.default_rng(4)
    obs, _ = bandit_observation(builder, rng)
    next_obs, _ = bandit_observation(builder, rng, num_valid=2)
    agent = DQNAgent(DQNConfig(gamma=0.3, seed=1), SMALL_NET)
    favour_padding_rows(agent.target_network)
    with torch.no_grad():
        next_q = agent.target_network(next_obs.graph, next_obs.masks, candidate_x=next_obs.candidate_x)
        assert float(next_q[2:].min()) > float(next_q[:2].max())
        expected = 0.7 + 0.3 * float(next_q[:2].max())
    info = agent.update(_one_transition_batch(obs, 0, 0.7, next_obs, False))
    assert info["td_target_mean"] == pytest.approx(expected, abs=1e-6)
    gamma_zero = DQNAgent(DQNConfig(gamma=0.0, seed=1), SMALL_NET)
    assert gamma_zero.update(_one_transition_batch(obs, 0, 0.7, next_obs, False))["td_target_mean"] == pytest.approx(0.7)


def test_update_loss_is_squared_td_error(builder: FeatureBuilder) -> None:
    rng = np.random.default_rng(6)
    obs, _ = bandit_observation(builder, rng)
    agent = DQNAgent(DQNConfig(gamma=0.0, seed=2), SMALL_NET)
    with torch.no_grad():
        q_before = float(agent.q_network(obs.graph, obs.masks, candidate_x=obs.candidate_x)[2])
    info = agent.update(_one_transition_batch(obs, 2, 1.0, obs, True))
    assert info["q_mean"] == pytest.approx(q_before, abs=1e-6)
    assert info["loss"] == pytest.approx((1.0 - q_before) ** 2, abs=1e-6)
    assert agent.updates == 1


def test_an_update_scores_only_the_taken_candidates_and_steps_as_the_full_pass_would(builder: FeatureBuilder) -> None:
    rng = np.random.default_rng(8)
    buffer = ReplayBuffer(8, seed=0)
    for action in (0, 3, 1, 2, 3, 0):
        obs, _ = bandit_observation(builder, rng)
        next_obs, _ = bandit_observation(builder, rng)
        buffer.add(obs, action, float(rng.random()), next_obs, False)
    batch = buffer.sample(6)
    agents = [DQNAgent(DQNConfig(gamma=0.5, seed=3), SMALL_NET) for _ in range(2)]
    for agent in agents:
        torch.manual_seed(5)
        with torch.no_grad():
            agent.q_network.head[-1].weight.normal_(0.0, 0.3)  # Q then depends on the graph, not only the reward column
        agent.target_network.load_state_dict(agent.q_network.state_dict())
    info = agents[0].update(batch)

    # The same step written out over all K candidates, then gathered.
    reference = agents[1]
    with torch.no_grad():
        nxt = batch.next_observations
        target_max = reference.target_network.forward_batch(nxt.graphs, nxt.masks, nxt.valid, candidate_x=nxt.candidate_x).max(dim=1).values
        td_target = batch.rewards + 0.5 * target_max
    obs = batch.observations
    q_all = reference.q_network.forward_batch(obs.graphs, obs.masks, candidate_x=obs.candidate_x)
    loss = torch.nn.functional.mse_loss(q_all.gather(1, batch.actions[:, None]).squeeze(1), td_target)
    reference.optimizer.zero_grad()
    loss.backward()
    torch.nn.utils.clip_grad_norm_(reference.q_network.parameters(), reference.config.max_grad_norm)
    reference.optimizer.step()

    assert info["loss"] == pytest.approx(loss.item(), rel=1e-5)
    for (name, mine), theirs in zip(agents[0].q_network.named_parameters(), reference.q_network.parameters()):
        assert torch.allclose(mine, theirs, atol=1e-6), name


def test_learning_rate_anneals_linearly_over_the_updates(builder: FeatureBuilder) -> None:
    rng = np.random.default_rng(9)
    obs, answer = bandit_observation(builder, rng)
    batch = _one_transition_batch(obs, answer, 1.0, obs, True)
    # 1e-3 falling to 1e-4 over 4 updates: 1e-3, 7.75e-4, 5.5e-4, 3.25e-4, then 1e-4 for good.
    agent = DQNAgent(DQNConfig(learning_rate=1e-3, learning_rate_end=1e-4, learning_rate_decay_updates=4, seed=0), SMALL_NET)
    used = []
    for _ in range(6):
        agent.update(batch)
        used.append(agent.optimizer.param_groups[0]["lr"])
    assert used == pytest.approx([1e-3, 7.75e-4, 5.5e-4, 3.25e-4, 1e-4, 1e-4])
    # Without an end the step size stays what it was (CleanRL's constant schedule).
    constant = DQNAgent(DQNConfig(learning_rate=1e-3, seed=0), SMALL_NET)
    constant.update(batch)
    assert constant.optimizer.param_groups[0]["lr"] == 1e-3 and constant.learning_rate_at(10**6) == 1e-3


def test_target_network_syncs_every_n_updates(builder: FeatureBuilder) -> None:
    rng = np.random.default_rng(7)
    obs, answer = bandit_observation(builder, rng)
    batch = _one_transition_batch(obs, answer, 1.0, obs, True)

    def same(a: torch.nn.Module, b: torch.nn.Module) -> bool:
        return all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))

    hard = DQNAgent(DQNConfig(target_network_frequency=3, seed=0), SMALL_NET)
    assert same(hard.q_network, hard.target_network)
    hard.update(batch)
    hard.update(batch)
    assert not same(hard.q_network, hard.target_network)
    hard.update(batch)
    assert same(hard.q_network, hard.target_network)

    soft = DQNAgent(DQNConfig(target_network_frequency=1, tau=0.25, seed=0), SMALL_NET)
    target_before = {n: p.clone() for n, p in soft.target_network.named_parameters()}
    soft.update(batch)
    for name, param in soft.target_network.named_parameters():
        online = dict(soft.q_network.named_parameters())[name]
        assert torch.allclose(param, 0.25 * online + 0.75 * target_before[name], atol=1e-7)


# ---- replay buffer --------------------------------------------------------------------------


def test_replay_buffer_round_trips_a_transition(builder: FeatureBuilder) -> None:
    rng = np.random.default_rng(8)
    obs, _ = bandit_observation(builder, rng, num_valid=3)
    next_obs, _ = bandit_observation(builder, rng)
    buffer = ReplayBuffer(4, seed=0)
    buffer.add(obs, 2, 0.75, next_obs, False)
    batch = buffer.sample(3)
    assert batch.indices.tolist() == [0, 0, 0]
    for got, want in ((batch.observations, obs), (batch.next_observations, next_obs)):
        assert torch.equal(got.graphs[0].node_x, want.graph.node_x)
        assert torch.equal(got.graphs[0].edge_attr, want.graph.edge_attr)
        assert torch.equal(got.graphs[0].edge_index, want.graph.edge_index)
        assert torch.equal(got.masks[0], want.masks)
        assert torch.equal(got.valid[0], want.valid)
        assert got.candidate_x is not None and torch.equal(got.candidate_x[0], want.candidate_x)
    assert batch.actions.tolist() == [2, 2, 2]
    assert batch.rewards.tolist() == [0.75] * 3
    assert batch.dones.tolist() == [0.0] * 3
    # Per slot: 2 observations x (16 nodes x 2 request flags x 4 B + 48 roads x 12 x 4 B + 4 x 48 masks
    # + 4 valid + 4 candidates x 4 features x 4 B), plus action 8 B + reward 4 B + done 4 B
    # = 2 x (128 + 2304 + 192 + 4 + 64) + 16 = 5400 B.
    assert buffer.nbytes == 4 * 5400


def test_replay_buffer_wraps_around_and_samples_filled_slots_only(builder: FeatureBuilder) -> None:
    rng = np.random.default_rng(9)
    obs, _ = bandit_observation(builder, rng)
    buffer = ReplayBuffer(5, seed=0)
    for i in range(3):
        buffer.add(obs, 0, float(i), obs, False)
    assert len(buffer) == 3 and buffer.position == 3
    sampled = buffer.sample(200)
    assert set(sampled.indices.tolist()) == {0, 1, 2}  # slots 3 and 4 are empty
    assert set(sampled.rewards.tolist()) == {0.0, 1.0, 2.0}
    for i in range(3, 8):
        buffer.add(obs, 0, float(i), obs, False)
    # 8 adds into 5 slots: rewards 5, 6, 7 overwrote 0, 1, 2 in slots 0-2.
    assert len(buffer) == 5 and buffer.position == 3
    assert buffer.rewards.tolist() == [5.0, 6.0, 7.0, 3.0, 4.0]
    assert set(buffer.sample(300).rewards.tolist()) == {3.0, 4.0, 5.0, 6.0, 7.0}


def test_replay_sampling_is_deterministic_with_a_seed(builder: FeatureBuilder) -> None:
    rng = np.random.default_rng(10)
    obs, _ = bandit_observation(builder, rng)

    def draws(seed: int) -> list[int]:
        buffer = ReplayBuffer(50, seed=seed)
        for i in range(50):
            buffer.add(obs, 0, float(i), obs, False)
        return buffer.sample(20).indices.tolist() + buffer.sample(20).indices.tolist()

    assert draws(3) == draws(3)
    assert draws(3) != draws(4)


def test_replay_buffer_rejects_bad_transitions(builder: FeatureBuilder) -> None:
    rng = np.random.default_rng(11)
    obs, _ = bandit_observation(builder, rng, num_valid=3)
    buffer = ReplayBuffer(4, seed=0)
    with pytest.raises(ValueError, match="empty replay buffer"):
        buffer.sample(1)
    with pytest.raises(ValueError, match="action 3 is a padding row"):
        buffer.add(obs, 3, 0.0, obs, False)
    with pytest.raises(ValueError, match=r"action must be a candidate index in 0..3, got 4"):
        buffer.add(obs, 4, 0.0, obs, False)
    with pytest.raises(ValueError, match="reward must be a finite number"):
        buffer.add(obs, 0, float("nan"), obs, False)
    other_net = FeatureBuilder(grid_network(side=3))
    foreign, _ = bandit_observation(other_net, rng)
    with pytest.raises(ValueError, match="another road network"):
        buffer.add(obs, 0, 0.0, foreign, False)
    changed = dataclasses.replace(obs.graph, node_x=obs.graph.node_x.clone())
    changed.node_x[0, 0] += 0.5  # a static junction column, not a request flag
    with pytest.raises(ValueError, match="other junction features"):
        buffer.add(obs, 0, 0.0, RouteObservation(changed, obs.masks, obs.valid, obs.candidate_x), False)
    with pytest.raises(ValueError, match="only 0 and 1"):
        buffer.add(obs, 0, 0.0, RouteObservation(obs.graph, obs.masks * 0.5, obs.valid, obs.candidate_x), False)
    with pytest.raises(ValueError, match="0 candidate features but the buffer's first transition had 4"):
        buffer.add(obs, 0, 0.0, RouteObservation(obs.graph, obs.masks, obs.valid), False)


# ---- learning and repeatability -------------------------------------------------------------


def _bandit_agent(builder: FeatureBuilder, seed: int, transitions: int) -> tuple[DQNAgent, ReplayBuffer]:
    """A fresh agent and a buffer of random-action transitions: reward 1 for the candidate on the empty road."""
    config = DQNConfig(gamma=0.0, learning_rate=3e-3, batch_size=32, target_network_frequency=50, seed=seed)
    agent = DQNAgent(config, SMALL_NET)
    buffer = ReplayBuffer(transitions, seed=seed)
    rng = np.random.default_rng(seed)
    for _ in range(transitions):
        obs, answer = bandit_observation(builder, rng)
        action = agent.act(obs, 1.0, rng)
        buffer.add(obs, action, float(action == answer), obs, True)
    return agent, buffer


def _train_bandit(builder: FeatureBuilder, seed: int, transitions: int, updates: int) -> DQNAgent:
    agent, buffer = _bandit_agent(builder, seed, transitions)
    for _ in range(updates):
        agent.update(buffer.sample(agent.config.batch_size))
    return agent


def test_dqn_learns_a_contextual_bandit(builder: FeatureBuilder) -> None:
    agent, buffer = _bandit_agent(builder, seed=0, transitions=400)
    rng = np.random.default_rng(1234)  # fresh requests the agent has not trained on
    trials = [bandit_observation(builder, rng) for _ in range(200)]
    col = EDGE_FEATURE_NAMES.index("traffic_high")
    assert all(int((obs.graph.edge_attr[:, col] == 0).sum()) == 1 for obs, _ in trials)  # exactly one marked road

    def accuracy() -> float:
        return float(np.mean([agent.greedy_action(obs) == answer for obs, answer in trials]))

    before = accuracy()
    fixed_batch = buffer.sample(64)
    loss_before = agent.update(fixed_batch)["loss"]
    for _ in range(200):
        agent.update(buffer.sample(agent.config.batch_size))
    after = accuracy()
    assert before < 0.6, f"the untrained network already picks the right candidate {before:.0%} of the time"
    assert after > 0.9, f"greedy policy picked the empty-road candidate in {after:.0%} of 200 requests (untrained: {before:.0%})"
    # The TD loss on one fixed replay batch falls (γ = 0: Q regresses onto the 0/1 rewards).
    assert agent.update(fixed_batch)["loss"] < 0.25 * loss_before


def test_same_seed_gives_identical_weights(builder: FeatureBuilder) -> None:
    first = _train_bandit(builder, seed=5, transitions=64, updates=15)
    second = _train_bandit(builder, seed=5, transitions=64, updates=15)
    other = _train_bandit(builder, seed=6, transitions=64, updates=15)
    for name, tensor in first.q_network.state_dict().items():
        assert torch.equal(tensor, second.q_network.state_dict()[name]), name
    assert any(not torch.equal(t, other.q_network.state_dict()[n]) for n, t in first.q_network.state_dict().items())


def test_state_dict_resumes_and_q_weights_start_fine_tuning(builder: FeatureBuilder) -> None:
    rng = np.random.default_rng(12)
    obs, answer = bandit_observation(builder, rng)
    batch = _one_transition_batch(obs, answer, 1.0, obs, True)
    trained = DQNAgent(DQNConfig(seed=0), SMALL_NET)
    for _ in range(3):
        trained.update(batch)

    resumed = DQNAgent(DQNConfig(seed=99), SMALL_NET)
    resumed.load_state_dict(trained.state_dict())
    assert resumed.updates == 3
    trained.update(batch)
    resumed.update(batch)  # identical Adam moments give an identical next step
    for name, tensor in trained.q_network.state_dict().items():
        assert torch.equal(tensor, resumed.q_network.state_dict()[name]), name

    fine_tuned = DQNAgent(DQNConfig(seed=42), SMALL_NET)
    fine_tuned.load_q_weights(trained.q_network.state_dict())
    assert fine_tuned.updates == 0 and not fine_tuned.optimizer.state
    for name, tensor in trained.q_network.state_dict().items():
        assert torch.equal(fine_tuned.q_network.state_dict()[name], tensor)
        assert torch.equal(fine_tuned.target_network.state_dict()[name], tensor)
    with pytest.raises(ValueError, match=r"lacks \['optimizer', 'updates'\]"):
        fine_tuned.load_state_dict({"q_network": {}, "target_network": {}})
