"""The evaluation's figures: the paper's route maps and the CDF of |Ta - Ti|."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from models.bundle import LoadedBundle
from models.errors import UnreachableError
from models.features import FeatureBuilder, candidate_masks
from models.network import RoadNetwork
from models.paths import CandidateGenerator, CandidatePath
from models.snapshot import SIGNAL_RED, Snapshot
from simulator_bridge.evaluation.episodes import RequestRecord
from simulator_bridge.evaluation.policies import candidate_x_builder, qnet_of
from simulator_bridge.figures import save_figure
from simulator_bridge.scenario import Scenario

if TYPE_CHECKING:
    import matplotlib.axes


def _draw_roads(ax: "matplotlib.axes.Axes", net: RoadNetwork) -> None:
    """The network in light grey, line width growing with the lanes."""
    for shape, lanes in zip(net.edge_shapes, net.lanes):
        ax.plot(shape[:, 0], shape[:, 1], color="0.8", lw=0.6 + 0.9 * int(lanes), solid_capstyle="round", zorder=1)


def route_map(scenario: Scenario, records: list[RequestRecord], path: Path, names: tuple[str, str] = ("dpm-v1", "dpm-v2")) -> dict[str, object] | None:
    """The paper's Figs. 3/5: the network, and the routes two preference models choose for one pair.

    Picks the request where the two models' routes differ most in their share of two-lane roads.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    net = scenario.network
    by_key: dict[tuple[str, int, int], dict[str, RequestRecord]] = {}
    for r in records:
        if r.policy in names:
            by_key.setdefault((r.period, r.seed, r.index), {})[r.policy] = r
    best, best_score = None, -1.0
    for key, pair in by_key.items():
        if len(pair) == 2 and pair[names[0]].edges != pair[names[1]].edges:
            a, b = (np.asarray(pair[n].edges) for n in names)
            score = abs(float((net.lanes[a] == 2).mean()) - float((net.lanes[b] == 2).mean()))
            if score > best_score:
                best, best_score = pair, score
    if best is None:
        return None
    fig, ax = plt.subplots(figsize=(7, 6), dpi=120)
    _draw_roads(ax, net)
    styles = {names[0]: ("saddlebrown", 5.0), names[1]: ("black", 2.2)}
    for name in names:
        colour, width = styles[name]
        edges = best[name].edges
        for e in edges:
            shape = net.edge_shapes[e]
            ax.plot(shape[:, 0], shape[:, 1], color=colour, lw=width, zorder=2)
        lanes = np.asarray([net.lanes[e] for e in edges])
        ax.plot([], [], color=colour, lw=width, label=f"{name}: {len(edges)} roads, {np.mean(lanes == 2):.0%} two-lane, {np.mean(lanes == 1):.0%} one-lane")
    first = best[names[0]]
    for j, marker in ((first.source, "o"), (first.destination, "s")):
        ax.plot(*net.junction_xy[j], marker, color="tab:red", ms=9, zorder=3)
    ax.set_aspect("equal")
    ax.set_axis_off()
    ax.legend(loc="lower left", fontsize=8)
    ax.set_title(f"Same request, two preference models ({first.period}); line width = lanes")
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
    return {
        "period": first.period,
        "seed": first.seed,
        "source": net.junction_ids[first.source],
        "destination": net.junction_ids[first.destination],
        **{name: [net.edge_ids[e] for e in best[name].edges] for name in names},
    }


SIGNAL_SCENARIOS_S = (120.0, 15.0)
"""Seconds to green of the red light in the paper's two Fig. 3 scenarios (120 s, and under 20 s)."""


def signal_route_map(
    scenario: Scenario, bundle: LoadedBundle, path: Path, *, k: int = 4, tries: int = 400, seed: int = 0
) -> dict[str, object]:
    """The paper's Fig. 3: one request whose direct route crosses a traffic light, planned by the
    model twice on otherwise empty roads: with the light red for another 120 s, and red for 15 s.

    Seeded random requests are tried until one is found where the model leaves the direct route
    for the long red and keeps it for the short one; the result says whether one was found.
    """
    net = scenario.network
    qnet = qnet_of(bundle)
    generator, features = CandidateGenerator(net), FeatureBuilder(net)
    model_candidate_x = candidate_x_builder(bundle)
    free = Snapshot.free_flow(net)

    def choose(snapshot: Snapshot, source: int, destination: int) -> CandidatePath:
        paths = generator.candidates(source, destination, snapshot, k)
        masks, valid = candidate_masks(paths, net.num_edges, k)
        candidate_x = model_candidate_x(net, snapshot, paths, generator.ideal_time(source, destination), k)
        with torch.no_grad():
            q = qnet(features.build(snapshot, source, destination), masks, valid, candidate_x=candidate_x)
        return paths[int(torch.argmax(q[: len(paths)]))]

    def red(edge: int, seconds: float) -> Snapshot:
        state, to_green = free.signal_state.copy(), free.time_to_green.copy()
        state[edge], to_green[edge] = SIGNAL_RED, seconds
        return replace(free, signal_state=state, time_to_green=to_green)

    rng = np.random.default_rng(seed)
    found = None
    for _ in range(tries):
        source, destination = (int(v) for v in rng.choice(net.num_junctions, size=2, replace=False))
        try:
            direct = choose(free, source, destination)
        except UnreachableError:
            continue
        lights = [int(e) for e in direct.edges[:-1] if net.signalised[e]]  # the last edge crosses no junction
        if not lights:
            continue
        light = lights[0]
        long_red, short_red = (choose(red(light, s), source, destination) for s in SIGNAL_SCENARIOS_S)
        if light not in long_red.edges and light in short_red.edges:
            found = (source, destination, light, long_red, short_red)
            break
    if found is None:
        return {"found": False, "tries": tries, "note": f"no request in {tries} where the model avoids a 120 s red and keeps a 15 s one"}
    source, destination, light, long_red, short_red = found

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 5.5), dpi=120)
    for ax, route, seconds, number in zip(axes, (long_red, short_red), SIGNAL_SCENARIOS_S, (1, 2)):
        _draw_roads(ax, net)
        for e in route.edges:
            ax.plot(net.edge_shapes[e][:, 0], net.edge_shapes[e][:, 1], color="tab:blue", lw=3.5, zorder=2)
        ax.plot(*net.junction_xy[int(net.edge_to[light])], "o", color="tab:red", ms=13, mfc="none", mew=2.5, zorder=4)
        for j, marker in ((source, "o"), (destination, "s")):
            ax.plot(*net.junction_xy[j], marker, color="black", ms=8, zorder=3)
        ax.set_title(f"scenario {number}: red for {seconds:.0f} s more; Ta {route.actual_time:.0f} s, {route.length_m:.0f} m", fontsize=9)
        ax.set_aspect("equal")
        ax.set_axis_off()
    fig.suptitle(f"{bundle.manifest.ref}, one request on empty roads: the direct route's light (red circle) red for another 120 s, or 15 s")
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
    return {
        "found": True,
        "source": net.junction_ids[source],
        "destination": net.junction_ids[destination],
        "light_edge": net.edge_ids[light],
        "red_120s": {"edges": long_red.edge_ids(net), "eta_s": long_red.actual_time, "length_m": long_red.length_m},
        "red_15s": {"edges": short_red.edge_ids(net), "eta_s": short_red.actual_time, "length_m": short_red.length_m},
    }


def plot_time_diff_cdf(records: list[RequestRecord], path: Path) -> None:
    """CDF of |Ta - Ti| per policy (the paper mentions it without showing it)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=120)
    for name in dict.fromkeys(r.policy for r in records):
        if name.startswith("greedy-best-of-k["):
            continue
        diff = np.sort([abs(r.actual_time - r.ideal_time) for r in records if r.policy == name])
        ax.plot(diff, np.arange(1, len(diff) + 1) / len(diff), label=name)
    ax.set_xlabel("|Ta - Ti| (s)")
    ax.set_ylabel("share of requests")
    ax.set_xlim(left=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
