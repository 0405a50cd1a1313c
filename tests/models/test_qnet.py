"""RouteQNetwork: batched K scoring, incremental scoring equal to the full pass, input errors."""

from __future__ import annotations

import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from models.features import (
    IMMEDIATE_REWARD_COLUMN,
    NUM_CANDIDATE_FEATURES,
    NUM_EDGE_FEATURES,
    NUM_NODE_FEATURES,
    REQUEST_NODE_COLUMNS,
    FeatureBuilder,
    GraphFeatures,
    candidate_masks,
)
from models.network import RoadNetwork
from models.qnet import QNetConfig, RouteQNetwork
from models.snapshot import Snapshot

NETGENERATE = Path(sys.executable).with_name("netgenerate")
TOLERANCE = 1e-5


def _random_graph(num_nodes: int, num_edges: int, gen: torch.Generator, source: int = 0, destination: int = 1) -> GraphFeatures:
    node_x = torch.rand((num_nodes, NUM_NODE_FEATURES), generator=gen)
    node_x[:, list(REQUEST_NODE_COLUMNS)] = 0.0
    node_x[source, REQUEST_NODE_COLUMNS[0]] = 1.0
    node_x[destination, REQUEST_NODE_COLUMNS[1]] = 1.0
    edge_index = torch.randint(0, num_nodes, (2, num_edges), generator=gen)
    edge_attr = torch.rand((num_edges, NUM_EDGE_FEATURES), generator=gen)
    return GraphFeatures(node_x=node_x, edge_index=edge_index, edge_attr=edge_attr)


def _candidate_x(k: int, gen: torch.Generator) -> torch.Tensor:
    return torch.rand((k, NUM_CANDIDATE_FEATURES), generator=gen)


def _with_request(graph: GraphFeatures, source: int, destination: int) -> GraphFeatures:
    node_x = graph.node_x.clone()
    node_x[:, list(REQUEST_NODE_COLUMNS)] = 0.0
    node_x[source, REQUEST_NODE_COLUMNS[0]] = 1.0
    node_x[destination, REQUEST_NODE_COLUMNS[1]] = 1.0
    return GraphFeatures(node_x=node_x, edge_index=graph.edge_index, edge_attr=graph.edge_attr)


def _grid_road_graph(side: int, rng: np.random.Generator) -> tuple[int, np.ndarray]:
    """A jittered road grid: 90% of grid links kept, 46% of those two-way (road-like degree ~2.6)."""
    edges: list[tuple[int, int]] = []
    for r in range(side):
        for c in range(side):
            i = r * side + c
            for j in ([i + 1] if c + 1 < side else []) + ([i + side] if r + 1 < side else []):
                if rng.random() > 0.9:
                    continue
                if rng.random() < 0.46:
                    edges += [(i, j), (j, i)]
                else:
                    edges.append((i, j) if rng.random() < 0.5 else (j, i))
    return side * side, np.array(edges, dtype=np.int64).T


def _candidate_paths(num_nodes: int, edge_index: np.ndarray, k: int, rng: np.random.Generator) -> tuple[int, int, list[np.ndarray]]:
    """k shortest paths under random edge weights between a random reachable pair."""
    lookup = {(int(a), int(b)): i for i, (a, b) in enumerate(edge_index.T)}
    while True:
        source, destination = (int(v) for v in rng.integers(0, num_nodes, 2))
        if source == destination:
            continue
        paths = []
        for _ in range(k):
            weights = rng.uniform(1.0, 3.0, edge_index.shape[1])
            adjacency = csr_matrix((weights, (edge_index[0], edge_index[1])), shape=(num_nodes, num_nodes))
            dist, pred = dijkstra(adjacency, indices=source, return_predecessors=True)
            if not np.isfinite(dist[destination]):
                break
            nodes = [destination]
            while nodes[-1] != source:
                nodes.append(int(pred[nodes[-1]]))
            nodes.reverse()
            paths.append(np.array([lookup[(a, b)] for a, b in zip(nodes[:-1], nodes[1:])]))
        if len(paths) == k:
            return source, destination, paths


def _net(num_layers: int, seed: int) -> RouteQNetwork:
    torch.manual_seed(seed)
    net = RouteQNetwork(QNetConfig(num_layers=num_layers, hidden_size=32, head_hidden=32)).eval()
    # Random, non-zero ε so that the self term matters too; a random last head layer, which a
    # fresh network starts at zero, so that the Q-values are more than the immediate reward.
    with torch.no_grad():
        for conv in net.convs:
            conv.eps.fill_(float(torch.rand(1)) - 0.5)
        net.head[-1].weight.normal_(0.0, 0.3)
        net.head[-1].bias.normal_(0.0, 0.3)
    return net


@pytest.mark.parametrize("num_layers", [2, 3])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_incremental_equals_full_on_random_graphs(num_layers: int, seed: int) -> None:
    gen = torch.Generator().manual_seed(seed)
    net = _net(num_layers, seed)
    # Sparse enough (average degree 2.5) that L hops do not cover the whole graph.
    graph = _random_graph(200, 250, gen, source=3, destination=17)
    masks = (torch.rand((5, 250), generator=gen) < 0.03).float()
    masks[0, :] = 0.0  # a padded candidate: only the request flags differ from the base
    cx = _candidate_x(5, gen)
    with torch.no_grad():
        full = net(graph, masks, candidate_x=cx)
        base = net.base_pass(graph)
        incremental = net.score_incremental(graph, masks, base, candidate_x=cx)
        # The base pass is request-independent: reuse it for another request on the same snapshot.
        other = _with_request(graph, 42, 99)
        full_other = net(other, masks, candidate_x=cx)
        incremental_other = net.score_incremental(other, masks, base, candidate_x=cx)
    assert torch.isfinite(full).all()
    torch.testing.assert_close(incremental, full, atol=TOLERANCE, rtol=0)
    torch.testing.assert_close(incremental_other, full_other, atol=TOLERANCE, rtol=0)
    assert not torch.allclose(full, full_other), "the request flags must change the Q-values"
    assert full[1:].std() > 0, "different candidates must get different Q-values"


def test_incremental_equals_full_on_a_2000_node_road_graph() -> None:
    rng = np.random.default_rng(7)
    num_nodes, edge_index = _grid_road_graph(45, rng)  # 2,025 junctions, ~5,300 roads
    assert num_nodes >= 2000
    source, destination, paths = _candidate_paths(num_nodes, edge_index, 5, rng)
    gen = torch.Generator().manual_seed(7)
    graph = _random_graph(num_nodes, edge_index.shape[1], gen, source, destination)
    graph = GraphFeatures(graph.node_x, torch.from_numpy(edge_index), graph.edge_attr)
    masks, _ = candidate_masks(paths, edge_index.shape[1], 5)
    cx = _candidate_x(5, gen)
    for num_layers in (2, 3):
        net = _net(num_layers, 11)
        with torch.no_grad():
            t0 = time.perf_counter()
            full = net(graph, masks, candidate_x=cx)
            t1 = time.perf_counter()
            base = net.base_pass(graph)
            t2 = time.perf_counter()
            incremental = net.score_incremental(graph, masks, base, candidate_x=cx)
            t3 = time.perf_counter()
        torch.testing.assert_close(incremental, full, atol=TOLERANCE, rtol=0)
        print(
            f"\nL={num_layers} N={num_nodes} E={edge_index.shape[1]} K=5: full {1e3 * (t1 - t0):.1f} ms, "
            f"base pass {1e3 * (t2 - t1):.1f} ms, incremental {1e3 * (t3 - t2):.1f} ms"
        )


def test_batch_equals_one_by_one() -> None:
    gen = torch.Generator().manual_seed(5)
    net = _net(3, 5)
    graph = _random_graph(80, 200, gen)
    masks = (torch.rand((4, 200), generator=gen) < 0.1).float()
    cx = _candidate_x(4, gen)
    with torch.no_grad():
        batch = net(graph, masks, candidate_x=cx)
        alone = torch.cat([net(graph, masks[k : k + 1], candidate_x=cx[k : k + 1]) for k in range(4)])
        incremental_alone = torch.cat([net.score_incremental(graph, masks[k : k + 1], candidate_x=cx[k : k + 1]) for k in range(4)])
    torch.testing.assert_close(batch, alone, atol=TOLERANCE, rtol=0)
    torch.testing.assert_close(incremental_alone, alone, atol=TOLERANCE, rtol=0)


def test_invalid_candidates_get_minus_infinity() -> None:
    gen = torch.Generator().manual_seed(3)
    net = _net(2, 3)
    graph = _random_graph(30, 60, gen)
    masks = torch.zeros((3, 60))
    masks[0, :5] = 1.0
    masks[1, 5:9] = 1.0
    valid = torch.tensor([True, True, False])
    cx = _candidate_x(3, gen)
    with torch.no_grad():
        q = net(graph, masks, valid, candidate_x=cx)
        qi = net.score_incremental(graph, masks, valid=valid, candidate_x=cx)
    assert torch.isfinite(q[:2]).all() and q[2] == float("-inf")
    torch.testing.assert_close(qi, q)


def test_gradients_reach_every_parameter() -> None:
    gen = torch.Generator().manual_seed(4)
    net = _net(2, 4).train()
    graph = _random_graph(40, 100, gen)
    masks = (torch.rand((3, 100), generator=gen) < 0.1).float()
    net(graph, masks, candidate_x=_candidate_x(3, gen)).sum().backward()
    missing = [name for name, p in net.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not missing, missing


def test_end_to_end_with_feature_builder(tmp_path: Path) -> None:
    out = tmp_path / "grid.net.xml"
    subprocess.run(
        [str(NETGENERATE), "--grid", "--grid.number", "6", "--grid.length", "120", "--tls.set", "B2", "--no-turnarounds", "-o", str(out)],
        check=True,
        capture_output=True,
    )
    network = RoadNetwork.from_net_xml(out)
    builder = FeatureBuilder(network)
    rng = np.random.default_rng(0)
    snap = Snapshot.free_flow(network)
    snap.occupancy[:] = rng.uniform(0, 0.6, network.num_edges)
    edge_index = np.stack([network.edge_from, network.edge_to]).astype(np.int64)
    source, destination, paths = _candidate_paths(network.num_junctions, edge_index, 3, rng)
    graph = builder.build(snap, source, destination)
    masks, valid = candidate_masks(paths[:2], network.num_edges, 3)
    cx = _candidate_x(3, torch.Generator().manual_seed(0))
    net = _net(3, 0)
    with torch.no_grad():
        q = net(graph, masks, valid, candidate_x=cx)
        qi = net.score_incremental(graph, masks, net.base_pass(graph), valid, candidate_x=cx)
    torch.testing.assert_close(qi, q, atol=TOLERANCE, rtol=0)
    assert q[2] == float("-inf")


def test_wrong_inputs_say_how_to_fix() -> None:
    gen = torch.Generator().manual_seed(0)
    net = _net(2, 0)
    graph = _random_graph(10, 20, gen)
    masks = torch.zeros((2, 20))
    with pytest.raises(ValueError, match=r"reads 4 candidate features \(time_excess.*immediate_reward\).*models.features.candidate_features"):
        net(graph, masks)
    with pytest.raises(ValueError, match=r"candidate_x has shape \(3, 3\).*\(K, F_c\) = \(2, 4\)"):
        net(graph, masks, candidate_x=torch.zeros((3, 3)))
    with pytest.raises(ValueError, match=r"candidate_x must be \(B, K, F_c\) with B = 1"):
        net.forward_batch([graph], masks[None], candidate_x=torch.zeros((2, 3)))
    narrow = GraphFeatures(graph.node_x, graph.edge_index, graph.edge_attr[:, :-1])
    with pytest.raises(ValueError, match=r"edge_attr has shape \(20, 11\).*expects \(20, 12\).*occupancy, vehicle_density"):
        net(narrow, masks)
    with pytest.raises(ValueError, match=r"node_x has shape \(10, 5\).*FeatureBuilder"):
        net(GraphFeatures(graph.node_x[:, :5], graph.edge_index, graph.edge_attr), masks)
    with pytest.raises(ValueError, match=r"masks must be \(K, E\) = \(K, 20\).*candidate_masks"):
        net(graph, torch.zeros((2, 19)))
    with pytest.raises(ValueError, match="outside 0..9"):
        net(GraphFeatures(graph.node_x, graph.edge_index.clamp(max=10) + 1, graph.edge_attr), masks)
    base = net.base_pass(graph)
    changed = GraphFeatures(graph.node_x, graph.edge_index, graph.edge_attr + 0.1)
    with pytest.raises(ValueError, match="another snapshot.*base_pass"):
        net.score_incremental(changed, masks, base, candidate_x=torch.zeros((2, NUM_CANDIDATE_FEATURES)))


def test_config_round_trip_and_validation() -> None:
    cfg = QNetConfig(hidden_size=16, num_layers=2)
    assert QNetConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="num_layers must be an integer from 1 to 16, got 0"):
        QNetConfig(num_layers=0)
    with pytest.raises(ValueError, match="num_layers must be an integer from 1 to 16, got 20000"):
        QNetConfig(num_layers=20_000)
    with pytest.raises(ValueError, match="hidden_size must be an integer from 1 to 1024"):
        QNetConfig(hidden_size=1_000_000)
    with pytest.raises(ValueError, match="unknown Q-network config keys"):
        QNetConfig.from_dict({"hidden": 3})


def test_candidate_features_steer_the_q_values_and_can_be_left_out() -> None:
    gen = torch.Generator().manual_seed(9)
    net = _net(2, 9)
    graph = _random_graph(30, 60, gen)
    masks = (torch.rand((3, 60), generator=gen) < 0.2).float()
    cx = _candidate_x(3, gen)
    with torch.no_grad():
        q = net(graph, masks, candidate_x=cx)
        q_other = net(graph, masks, candidate_x=cx.flip(0))
    assert not torch.allclose(q, q_other), "the head must read candidate_x"

    torch.manual_seed(0)
    without = RouteQNetwork(QNetConfig(hidden_size=16, head_hidden=16, num_layers=2, candidate_features=0, q_adds_immediate_reward=False)).eval()
    with torch.no_grad():
        plain = without(graph, masks)
        incremental = without.score_incremental(graph, masks)
    torch.testing.assert_close(incremental, plain, atol=TOLERANCE, rtol=0)
    with pytest.raises(ValueError, match="candidate_features must be an integer from 0 to 64"):
        QNetConfig(candidate_features=-1)
    with pytest.raises(ValueError, match="reads candidate feature column 3 .*set q_adds_immediate_reward=False"):
        QNetConfig(candidate_features=0)


def test_q_is_the_immediate_reward_plus_the_head_and_a_fresh_network_is_greedy() -> None:
    gen = torch.Generator().manual_seed(4)
    graph = _random_graph(30, 60, gen)
    masks = (torch.rand((3, 60), generator=gen) < 0.2).float()
    cx = _candidate_x(3, gen)
    immediate = cx[:, IMMEDIATE_REWARD_COLUMN]
    torch.manual_seed(1)
    fresh = RouteQNetwork(QNetConfig(hidden_size=16, head_hidden=16, num_layers=2)).eval()
    with torch.no_grad():
        # The head's last layer starts at zero: Q is the immediate reward, so argmax is greedy's.
        torch.testing.assert_close(fresh(graph, masks, candidate_x=cx), immediate, atol=0, rtol=0)
        trained = _net(2, 6)
        head_only = RouteQNetwork(replace(trained.config, q_adds_immediate_reward=False)).eval()
        head_only.load_state_dict(trained.state_dict())
        torch.testing.assert_close(trained(graph, masks, candidate_x=cx) - head_only(graph, masks, candidate_x=cx), immediate,
                                   atol=1e-6, rtol=0)
        assert not torch.allclose(head_only(graph, masks, candidate_x=cx), torch.zeros(3))
