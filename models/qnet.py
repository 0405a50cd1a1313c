"""The GIN-E Q-network: one Q-value per candidate path of a route request (paper Sec. IV-C).

Junction embeddings go through L ``GINEConv`` layers over the forward and reverse arc of every road
(arc features: ``edge_attr``, ``selected``, ``reverse``); a readout per candidate (the graph mean,
and the mean and scaled sum over the candidate's roads) and the candidate's own features
(``candidate_x``) feed an MLP. With ``q_adds_immediate_reward``, Q(s, a) = r(s, a) + the MLP's
output, so the network learns only what follows; the MLP's last layer starts at zero (an untrained
network ranks as greedy best-of-K). ``forward`` scores the K candidates as one batch;
``score_incremental`` gives the same numbers from one ``base_pass`` per snapshot plus each
candidate's L-hop neighbourhood.
Design notes: docs/architecture.md#models-qnet
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any, Mapping, Sequence

import torch
from torch import nn
from torch_geometric.nn import GINEConv

from models.features import (
    CANDIDATE_FEATURE_NAMES,
    EDGE_FEATURE_NAMES,
    FEATURE_SPEC_VERSION,
    IMMEDIATE_REWARD_COLUMN,
    NODE_FEATURE_NAMES,
    NUM_CANDIDATE_FEATURES,
    NUM_EDGE_FEATURES,
    NUM_NODE_FEATURES,
    REQUEST_NODE_COLUMNS,
    GraphFeatures,
)


#: Largest value of each size field of ``QNetConfig`` (far above any trained network's: the
#: shipped ones use 64 and 3 layers), so that an uploaded manifest cannot make the node build a
#: network that takes minutes or gigabytes.
ARCHITECTURE_CAPS = {"node_features": 256, "edge_features": 256, "candidate_features": 64, "hidden_size": 1024, "num_layers": 16, "head_hidden": 4096}


@dataclass(frozen=True)
class QNetConfig:
    """Architecture of ``RouteQNetwork``; recorded in a model bundle's manifest."""


    node_features: int = NUM_NODE_FEATURES
    """Width of ``GraphFeatures.node_x`` (``models.features.NODE_FEATURES``)."""
    edge_features: int = NUM_EDGE_FEATURES
    """Width of ``GraphFeatures.edge_attr`` without the selected indicator (``EDGE_FEATURES``)."""
    candidate_features: int = NUM_CANDIDATE_FEATURES
    """Width of the per-candidate ``candidate_x`` the head reads (``CANDIDATE_FEATURES``); 0 for none."""
    hidden_size: int = 64
    """Width of node embeddings and of the path-edge embedding."""
    num_layers: int = 3
    """Message-passing layers L: how many hops of road context each junction sees."""
    head_hidden: int = 64
    """Hidden width of the MLP that maps the readout to a Q-value."""
    train_eps: bool = True
    """Learn GIN-E's ε (the weight of a node's own embedding against its neighbours' sum)."""
    path_sum_scale: float = 16.0
    """The path-edge sum is divided by this so that typical 5-50 road paths give O(1) inputs."""
    q_adds_immediate_reward: bool = True
    """Q = the candidate's immediate reward (``candidate_x[:, IMMEDIATE_REWARD_COLUMN]``) + the
    MLP's output, which then learns the discounted value of what follows; needs the candidate
    features. False: the MLP's output is the whole Q-value."""

    def __post_init__(self) -> None:
        # The caps come first, before anything is built: a bundle's manifest names these, and a
        # network of 20,000 layers or a 10^6-wide layer costs minutes of CPU even without storage.
        for name in ("node_features", "edge_features", "hidden_size", "num_layers", "head_hidden", "candidate_features"):
            value, cap = getattr(self, name), ARCHITECTURE_CAPS[name]
            low = 0 if name == "candidate_features" else 1
            if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= cap:
                raise ValueError(f"QNetConfig.{name} must be an integer from {low} to {cap}, got {value!r}")
        if not (isinstance(self.path_sum_scale, (int, float)) and self.path_sum_scale > 0):
            raise ValueError(f"QNetConfig.path_sum_scale must be positive, got {self.path_sum_scale!r}")
        if not isinstance(self.q_adds_immediate_reward, bool):
            raise ValueError(f"QNetConfig.q_adds_immediate_reward must be true or false, got {self.q_adds_immediate_reward!r}")
        if self.q_adds_immediate_reward and self.candidate_features <= IMMEDIATE_REWARD_COLUMN:
            raise ValueError(
                f"QNetConfig.q_adds_immediate_reward reads candidate feature column {IMMEDIATE_REWARD_COLUMN} (immediate_reward), "
                f"but candidate_features is {self.candidate_features}; use candidate_features={NUM_CANDIDATE_FEATURES} "
                "or set q_adds_immediate_reward=False"
            )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "QNetConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown Q-network config keys {unknown}; known: {sorted(known)}")
        return cls(**dict(data))


@dataclass
class BasePass:
    """Embeddings of the unmarked graph (no selected path, no request flags) of one snapshot.

    Reusable for every request on the same snapshot; ``score_incremental`` checks that it belongs
    to the graph it is given.
    """

    layers: list[torch.Tensor]  # h_0..h_L, each (N, hidden)
    node_sum: torch.Tensor  # (hidden,) float64, Σ_n h_L[n]
    node_x: torch.Tensor  # (N, Fn) with the request columns zeroed
    edge_attr: torch.Tensor  # (E, Fe)
    edge_index: torch.Tensor  # (2, E)


class RouteQNetwork(nn.Module):
    r"""Scores the K candidate paths of one route request with a GIN-E graph network.

    Args:
        config: the architecture (``QNetConfig``).

    Shapes:
        - **input:** ``graph.node_x`` :math:`(N, F_n)`, ``graph.edge_index`` :math:`(2, E)`,
          ``graph.edge_attr`` :math:`(E, F_e)`, ``masks`` :math:`(K, E)` (1 on a candidate's roads),
          ``valid`` :math:`(K,)` bool *(optional)*, ``candidate_x`` :math:`(K, F_c)`
          (``models.features.candidate_features``; required when ``config.candidate_features > 0``)
        - **output:** Q-values :math:`(K,)`; ``-inf`` where ``valid`` is False
    """

    def __init__(self, config: QNetConfig | None = None) -> None:
        super().__init__()
        self.config = config = config or QNetConfig()
        hidden = config.hidden_size
        self.arc_features = config.edge_features + 2  # + selected + reverse
        self.node_encoder = nn.Linear(config.node_features, hidden)
        self.convs = nn.ModuleList(
            GINEConv(
                nn.Sequential(nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, hidden)),
                train_eps=config.train_eps,
                edge_dim=self.arc_features,
            )
            for _ in range(config.num_layers)
        )
        self.path_encoder = nn.Linear(2 * hidden + config.edge_features, hidden)
        self.head = nn.Sequential(nn.Linear(3 * hidden + config.candidate_features, config.head_hidden), nn.ReLU(), nn.Linear(config.head_hidden, 1))
        if config.q_adds_immediate_reward:
            nn.init.zeros_(self.head[-1].weight)
            nn.init.zeros_(self.head[-1].bias)

    # ---- input checks --------------------------------------------------------------------

    def _check_candidate_x(self, candidate_x: torch.Tensor | None, k: int) -> torch.Tensor:
        """``candidate_x`` checked against the architecture; an empty (k, 0) tensor when it reads none."""
        width = self.config.candidate_features
        if candidate_x is None:
            if width:
                raise ValueError(
                    f"this network reads {width} candidate features ({', '.join(CANDIDATE_FEATURE_NAMES)}) but no "
                    "candidate_x was given; build it with models.features.candidate_features(paths, ideal_time, k, immediate_rewards)"
                )
            return torch.zeros((k, 0))
        if candidate_x.ndim != 2 or tuple(candidate_x.shape) != (k, width):
            raise ValueError(
                f"candidate_x has shape {tuple(candidate_x.shape)} but this network expects (K, F_c) = ({k}, {width}); "
                "build it with models.features.candidate_features for the same K as the masks"
            )
        return candidate_x

    def _check(self, graph: GraphFeatures, masks: torch.Tensor) -> None:
        cfg = self.config
        x, ei, ea = graph.node_x, graph.edge_index, graph.edge_attr
        if x.ndim != 2 or x.shape[1] != cfg.node_features:
            raise ValueError(
                f"node_x has shape {tuple(x.shape)} but this network expects (N, {cfg.node_features}) "
                f"(feature spec v{FEATURE_SPEC_VERSION}: {', '.join(NODE_FEATURE_NAMES)}); "
                "build graphs with models.features.FeatureBuilder of the spec the model was trained with"
            )
        if ei.ndim != 2 or ei.shape[0] != 2 or ei.dtype != torch.long:
            raise ValueError(f"edge_index must be a (2, E) int64 tensor, got {tuple(ei.shape)} {ei.dtype}")
        if ea.ndim != 2 or ea.shape != (ei.shape[1], cfg.edge_features):
            raise ValueError(
                f"edge_attr has shape {tuple(ea.shape)} but this network expects ({ei.shape[1]}, {cfg.edge_features}) "
                f"(feature spec v{FEATURE_SPEC_VERSION}: {', '.join(EDGE_FEATURE_NAMES)}; the selected indicator "
                "is added by the network, not by the caller)"
            )
        if ei.numel() and (int(ei.min()) < 0 or int(ei.max()) >= x.shape[0]):
            raise ValueError(f"edge_index refers to junctions outside 0..{x.shape[0] - 1}")
        if masks.ndim != 2 or masks.shape[1] != ei.shape[1] or masks.shape[0] < 1:
            raise ValueError(
                f"masks must be (K, E) = (K, {ei.shape[1]}) with K >= 1, got {tuple(masks.shape)}; "
                "build them with models.features.candidate_masks"
            )

    # ---- shared pieces -------------------------------------------------------------------

    def _arcs(self, graph: GraphFeatures) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Arc src, dst, road index, and the (2E, Fe + 2) arc features with selected = 0."""
        ei, ea = graph.edge_index, graph.edge_attr
        e = ei.shape[1]
        src = torch.cat([ei[0], ei[1]])
        dst = torch.cat([ei[1], ei[0]])
        road = torch.arange(e, device=ei.device).repeat(2)
        attr = torch.zeros((2 * e, self.arc_features), dtype=ea.dtype, device=ea.device)
        attr[:, : ea.shape[1]] = ea.repeat(2, 1)
        attr[e:, -1] = 1.0
        return src, dst, road, attr

    def _readout(
        self,
        node_sum: torch.Tensor,
        num_nodes: int | torch.Tensor,
        path_k: torch.Tensor,
        h_u: torch.Tensor,
        h_v: torch.Tensor,
        path_attr: torch.Tensor,
        k: int,
        candidate_x: torch.Tensor,
    ) -> torch.Tensor:
        """Q-values from per-candidate node sums (float64) and the embeddings at path roads.

        ``num_nodes`` is one count for all candidates, or a (k, 1) float64 tensor of per-candidate
        counts when the candidates come from graphs of different sizes (``forward_batch``).
        """
        hidden = self.config.hidden_size
        graph_mean = (node_sum / num_nodes).to(path_attr.dtype)
        path_emb = torch.relu(self.path_encoder(torch.cat([h_u, h_v, path_attr], dim=1)))
        path_sum = torch.zeros((k, hidden), dtype=torch.float64, device=node_sum.device)
        path_sum = path_sum.index_add(0, path_k, path_emb.double())
        count = torch.bincount(path_k, minlength=k).clamp(min=1).to(torch.float64)
        path_mean = path_sum / count[:, None]
        readout = torch.cat(
            [
                graph_mean,
                path_mean.to(graph_mean.dtype),
                (path_sum / self.config.path_sum_scale).to(graph_mean.dtype),
                candidate_x.to(graph_mean.dtype),
            ],
            1,
        )
        q = self.head(readout).squeeze(1)
        if self.config.q_adds_immediate_reward:
            q = q + candidate_x[:, IMMEDIATE_REWARD_COLUMN].to(q.dtype)
        return q

    @staticmethod
    def _mask_invalid(q: torch.Tensor, valid: torch.Tensor | None) -> torch.Tensor:
        if valid is None:
            return q
        if valid.shape != q.shape:
            raise ValueError(f"valid must be ({q.shape[0]},) bool, got {tuple(valid.shape)}")
        return q.masked_fill(~valid.to(torch.bool), float("-inf"))

    # ---- full batched pass ---------------------------------------------------------------

    def forward(
        self,
        graph: GraphFeatures,
        masks: torch.Tensor,
        valid: torch.Tensor | None = None,
        *,
        candidate_x: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Q-values of all K candidates in one batched pass over K graph copies."""
        self._check(graph, masks)
        n, e, k = graph.num_nodes, graph.num_edges, masks.shape[0]
        candidate_x = self._check_candidate_x(candidate_x, k)
        src, dst, road, attr = self._arcs(graph)
        offsets = (torch.arange(k, device=src.device) * n)[:, None]
        batch_index = torch.stack([(src[None, :] + offsets).reshape(-1), (dst[None, :] + offsets).reshape(-1)])
        batch_attr = attr.unsqueeze(0).repeat(k, 1, 1)
        batch_attr[:, :, self.config.edge_features] = masks.to(attr.dtype)[:, road]
        batch_attr = batch_attr.reshape(k * 2 * e, self.arc_features)

        h = torch.relu(self.node_encoder(graph.node_x)).repeat(k, 1)
        for conv in self.convs:
            h = torch.relu(conv(h, batch_index, batch_attr))
        node_sum = h.view(k, n, -1).double().sum(dim=1)

        path_k, path_e = torch.nonzero(masks > 0, as_tuple=True)
        h_u = h[path_k * n + graph.edge_index[0, path_e]]
        h_v = h[path_k * n + graph.edge_index[1, path_e]]
        q = self._readout(node_sum, n, path_k, h_u, h_v, graph.edge_attr[path_e], k, candidate_x)
        return self._mask_invalid(q, valid)

    def forward_batch(
        self,
        graphs: Sequence[GraphFeatures],
        masks: torch.Tensor,
        valid: torch.Tensor | None = None,
        *,
        candidate_x: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Q-values of B requests at once: (B, K), row b equal to
        ``forward(graphs[b], masks[b], valid[b], candidate_x=candidate_x[b])``.

        The B·K graph copies become one disjoint graph (each copy's junction ids shifted by the
        junctions before it, as torch_geometric's ``Batch`` does), so replay batches of the DQN
        take one message-passing pass through the same layers instead of B.
        """
        if masks.ndim != 3 or masks.shape[0] != len(graphs) or masks.shape[0] < 1:
            raise ValueError(f"masks must be (B, K, E) with B = len(graphs) = {len(graphs)} >= 1, got {tuple(masks.shape)}")
        b, k, e = masks.shape
        for index, graph in enumerate(graphs):
            try:
                self._check(graph, masks[index])
            except ValueError as exc:
                raise ValueError(f"graph {index} of the batch: {exc}") from None
        if valid is not None and tuple(valid.shape) != (b, k):
            raise ValueError(f"valid must be (B, K) = ({b}, {k}) bool, got {tuple(valid.shape)}")
        if candidate_x is not None and (candidate_x.ndim != 3 or candidate_x.shape[0] != b):
            raise ValueError(f"candidate_x must be (B, K, F_c) with B = {b}, got {tuple(candidate_x.shape)}")
        flat_candidate_x = self._check_candidate_x(None if candidate_x is None else candidate_x.reshape(b * k, -1), b * k)
        device = masks.device
        sizes = torch.tensor([g.num_nodes for g in graphs], dtype=torch.long, device=device)
        # First junction id of every copy (b, k): copies are laid out graph by graph, then candidate by candidate.
        copy_sizes = sizes.repeat_interleave(k)
        copy_start = (torch.cumsum(copy_sizes, 0) - copy_sizes).view(b, k)

        edge_index = torch.stack([g.edge_index for g in graphs])  # (B, 2, E)
        edge_attr = torch.stack([g.edge_attr for g in graphs])  # (B, E, Fe)
        src = torch.cat([edge_index[:, 0], edge_index[:, 1]], dim=1)  # (B, 2E)
        dst = torch.cat([edge_index[:, 1], edge_index[:, 0]], dim=1)
        road = torch.arange(e, device=device).repeat(2)
        batch_index = torch.stack(
            [(src[:, None, :] + copy_start[:, :, None]).reshape(-1), (dst[:, None, :] + copy_start[:, :, None]).reshape(-1)]
        )
        attr = torch.zeros((b, k, 2 * e, self.arc_features), dtype=edge_attr.dtype, device=device)
        attr[:, :, :, : self.config.edge_features] = edge_attr.repeat(1, 2, 1)[:, None]
        attr[:, :, :, self.config.edge_features] = masks.to(edge_attr.dtype)[:, :, road]
        attr[:, :, e:, -1] = 1.0
        attr = attr.reshape(-1, self.arc_features)

        h = torch.cat([torch.relu(self.node_encoder(g.node_x)).repeat(k, 1) for g in graphs])
        for conv in self.convs:
            h = torch.relu(conv(h, batch_index, attr))
        copy_of_node = torch.arange(b * k, device=device).repeat_interleave(copy_sizes)
        node_sum = torch.zeros((b * k, h.shape[1]), dtype=torch.float64, device=device).index_add(0, copy_of_node, h.double())

        path_b, path_c, path_e = torch.nonzero(masks > 0, as_tuple=True)
        start = copy_start[path_b, path_c]
        h_u = h[start + edge_index[path_b, 0, path_e]]
        h_v = h[start + edge_index[path_b, 1, path_e]]
        q = self._readout(
            node_sum,
            copy_sizes.to(torch.float64)[:, None],
            path_b * k + path_c,
            h_u,
            h_v,
            edge_attr[path_b, path_e],
            b * k,
            flat_candidate_x,
        ).view(b, k)
        if valid is None:
            return q
        return q.masked_fill(~valid.to(torch.bool), float("-inf"))

    # ---- incremental scoring -------------------------------------------------------------

    def base_pass(self, graph: GraphFeatures) -> BasePass:
        """Embeddings of the graph with no path selected and the request flags cleared."""
        self._check(graph, torch.zeros((1, graph.num_edges)))
        node_x = graph.node_x.clone()
        node_x[:, list(REQUEST_NODE_COLUMNS)] = 0.0
        src, dst, _, attr = self._arcs(graph)
        arcs = torch.stack([src, dst])
        h = torch.relu(self.node_encoder(node_x))
        layers = [h]
        for conv in self.convs:
            h = torch.relu(conv(h, arcs, attr))
            layers.append(h)
        return BasePass(layers=layers, node_sum=h.double().sum(dim=0), node_x=node_x, edge_attr=graph.edge_attr, edge_index=graph.edge_index)

    def _check_base(self, graph: GraphFeatures, base: BasePass) -> None:
        same_static = graph.node_x.shape == base.node_x.shape
        if same_static:
            static_cols = [c for c in range(graph.node_x.shape[1]) if c not in REQUEST_NODE_COLUMNS]
            same_static = torch.equal(graph.node_x[:, static_cols], base.node_x[:, static_cols])
        if not (
            same_static
            and (graph.edge_index is base.edge_index or torch.equal(graph.edge_index, base.edge_index))
            and (graph.edge_attr is base.edge_attr or torch.equal(graph.edge_attr, base.edge_attr))
        ):
            raise ValueError("this base pass was computed for another snapshot or network; call base_pass(graph) again")

    def score_incremental(
        self,
        graph: GraphFeatures,
        masks: torch.Tensor,
        base: BasePass | None = None,
        valid: torch.Tensor | None = None,
        *,
        candidate_x: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The same Q-values as ``forward``, recomputing only each candidate's L-hop neighbourhood."""
        self._check(graph, masks)
        candidate_x = self._check_candidate_x(candidate_x, masks.shape[0])
        if base is None:
            base = self.base_pass(graph)
        else:
            self._check_base(graph, base)
        n, k = graph.num_nodes, masks.shape[0]
        device = graph.node_x.device
        src, dst, road, attr = self._arcs(graph)
        ei = graph.edge_index

        # Seeds: junctions of each candidate's roads, plus those whose request flags differ from the base.
        path_k, path_e = torch.nonzero(masks > 0, as_tuple=True)
        seed = torch.zeros((k, n), dtype=torch.bool, device=device)
        seed[path_k, ei[0, path_e]] = True
        seed[path_k, ei[1, path_e]] = True
        flagged = (graph.node_x != base.node_x).any(dim=1)
        seed |= flagged[None, :]

        # Layer 0: re-encode the seeds with the request's node features.
        changed = seed
        changed_ids = torch.nonzero(changed.reshape(-1), as_tuple=True)[0]
        changed_h = torch.relu(self.node_encoder(graph.node_x[changed_ids % n]))
        lookup = torch.full((k * n,), -1, dtype=torch.long, device=device)

        for layer, conv in enumerate(self.convs, start=1):
            base_prev = base.layers[layer - 1]
            # Nodes whose layer-l embedding may change: the changed set and its arc neighbours.
            reach = torch.zeros((k, n), dtype=torch.float32, device=device)
            reach.index_add_(1, dst, changed[:, src].to(torch.float32))
            targets = changed | (reach > 0)
            arc_k, arc_i = torch.nonzero(targets[:, dst], as_tuple=True)
            target_ids = torch.nonzero(targets.reshape(-1), as_tuple=True)[0]
            source_flat = arc_k * n + src[arc_i]
            source_ids, source_pos = torch.unique(source_flat, return_inverse=True)

            lookup[changed_ids] = torch.arange(changed_ids.numel(), device=device)
            x_src = self._values_at(source_ids, n, base_prev, changed_h, lookup)
            x_dst = self._values_at(target_ids, n, base_prev, changed_h, lookup)
            lookup[changed_ids] = -1

            lookup[target_ids] = torch.arange(target_ids.numel(), device=device)
            target_pos = lookup[arc_k * n + dst[arc_i]]
            lookup[target_ids] = -1
            arc_attr = attr[arc_i]
            arc_attr[:, self.config.edge_features] = masks.to(attr.dtype)[arc_k, road[arc_i]]
            out = conv(
                (x_src, x_dst),
                torch.stack([source_pos, target_pos]),
                arc_attr,
                size=(source_ids.numel(), target_ids.numel()),
            )
            changed, changed_ids, changed_h = targets, target_ids, torch.relu(out)

        # Graph sum: the base sum with the changed nodes' base embeddings swapped for the new ones.
        base_last = base.layers[-1]
        changed_k = changed_ids // n
        delta = changed_h.double() - base_last[changed_ids % n].double()
        node_sum = base.node_sum[None, :].repeat(k, 1).index_add(0, changed_k, delta)

        lookup[changed_ids] = torch.arange(changed_ids.numel(), device=device)
        h_u = changed_h[lookup[path_k * n + ei[0, path_e]]]
        h_v = changed_h[lookup[path_k * n + ei[1, path_e]]]
        q = self._readout(node_sum, n, path_k, h_u, h_v, graph.edge_attr[path_e], k, candidate_x)
        return self._mask_invalid(q, valid)

    @staticmethod
    def _values_at(
        flat_ids: torch.Tensor, n: int, base_h: torch.Tensor, changed_h: torch.Tensor, lookup: torch.Tensor
    ) -> torch.Tensor:
        """Embeddings at (candidate, node) flat ids: the changed value where there is one, else the base."""
        values = base_h[flat_ids % n]
        if changed_h.numel() == 0:
            return values
        pos = lookup[flat_ids]
        has_new = pos >= 0
        return torch.where(has_new[:, None], changed_h[pos.clamp(min=0)], values)
