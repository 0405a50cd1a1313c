"""Planner benchmark: in-process route-plan latency (no HTTP), incremental vs full Q scoring.

Writes bench/planner.json. Run alone:

    .venv/bin/python bench/planner.py [--queries 300] [--net NAME=PATH.net.xml ...] [--out bench/planner.json]

Networks: the embedded default scenario, and the LuST crop and full map when their scenario
folders exist (scenarios/bench-lust-crop, scenarios/bench-lust-full; bench/foundation.py builds
them). Without the full-map folder, its road network alone is converted from
../shared/data/lust with the scenario builder's netconvert options (a few seconds; the demand,
which takes the scenario build minutes, is not needed here). ``--net`` adds any other net file. The model is an untrained RouteQNetwork of the default
training architecture (QNetConfig(hidden_size=32, head_hidden=32), three GIN-E layers; seed 0) as a
generic bundle: weights do not change the work an inference does. A preference bundle's immediate
rewards also score driver satisfaction over the candidates' edges, about 0.12 ms more per request
on the crop (36 against 154 us for the candidate features, measured in-process).

Each network is timed on one synthetic congested snapshot (bench/paths.py's: travel times 1-3x
free flow, half the lights red): the service plans many requests per snapshot, so the base pass is
computed once (``base_pass_ms``, paid by the first request after each new snapshot) and the
steady-state requests are timed. Reported per scoring mode ("incremental": the service's
``Planner``; "full": ``Planner(incremental=False)``, one batched forward over K graph copies, with nothing cached
between requests):

* ``plan_ms``: the whole ``Planner.plan`` call (selection, K candidates, features, Q-values,
  reward, geometry);
* ``scoring_ms``: the Q-value part alone (``Planner.score``);
* ``replan_ms`` (incremental only): ``Planner.plan_from_edge`` from a random edge.

torch runs with ``torch.set_num_threads(1)``: the service serves several requests at once on the
machine's cores, so one request must not spread over all of them; this also makes the numbers
steadier on a shared machine. The issue's goals (p50 <= 5 ms and p99 <= 15 ms on the crop,
p50 <= 30 ms on the full map) are for HTTP latency; in-process numbers must be well under them.
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
BENCH = REPO / "bench"
# bench/service.py would shadow the ``service`` package: Python puts the script's folder first on
# sys.path. Import the repository's packages with the folder removed, then the bench helpers.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != BENCH]
sys.path.insert(0, str(REPO))

from models.bundle import BundleManifest, TrainingSummary, load_bundle_bytes, save_bundle, utc_now  # noqa: E402
from models.features import EDGE_FEATURES, NODE_FEATURES, feature_spec  # noqa: E402
from models.network import RoadNetwork  # noqa: E402
from models.qnet import QNetConfig, RouteQNetwork  # noqa: E402
from models.rewards import RewardWeights  # noqa: E402
from service.planner import ModelSet, Planner  # noqa: E402
from simulator_bridge.osm_import import OSM_NETCONVERT_OPTIONS  # noqa: E402
from simulator_bridge.scenario import Scenario  # noqa: E402
from simulator_bridge import calibration  # noqa: E402

sys.path.append(str(BENCH))
from paths import congested_snapshot, largest_turn_component, routable_pairs  # noqa: E402
from reporting import write_json_report  # noqa: E402

# The architecture simulator_bridge/training.py trains by default.
TRAINING_ARCHITECTURE = QNetConfig(node_features=len(NODE_FEATURES), edge_features=len(EDGE_FEATURES), hidden_size=32, head_hidden=32)
WARMUP_QUERIES = 20
SCENARIOS = (("default", "scenarios/default"), ("lust-crop", "scenarios/bench-lust-crop"), ("lust-full", "scenarios/bench-lust-full"))
LUST_OSM = REPO.parent / "shared" / "data" / "lust" / "lust.legacy.scenario.osm"
GOALS_MS = {"lust-crop": {"p50_ms": 5.0, "p99_ms": 15.0}, "lust-full": {"p50_ms": 30.0}}


def percentiles(samples_s: list[float]) -> dict[str, float]:
    ms = np.asarray(samples_s) * 1e3
    return {
        "p50_ms": round(float(np.percentile(ms, 50)), 3),
        "p90_ms": round(float(np.percentile(ms, 90)), 3),
        "p99_ms": round(float(np.percentile(ms, 99)), 3),
        "mean_ms": round(float(ms.mean()), 3),
    }


def convert_full_lust(work: Path) -> RoadNetwork:
    """The full LuST road network, converted as simulator_bridge.scenario builds it."""
    out = work / "lust-full.net.xml"
    subprocess.run(
        [str(calibration.SUMO_BIN_DIR / "netconvert"), "--osm-files", str(LUST_OSM), *OSM_NETCONVERT_OPTIONS, "--no-warnings", "-o", str(out)],
        check=True, capture_output=True,
    )  # fmt: skip
    return RoadNetwork.from_net_xml(out)


def untrained_models(network: RoadNetwork, work: Path) -> ModelSet:
    """A generic bundle of the training architecture, seed 0, through save/load with every check."""
    torch.manual_seed(0)
    manifest = BundleManifest(
        format_version=1, id="bench-generic", version=1, kind="generic", reward_weights=RewardWeights.GENERIC.to_dict(),
        k=4, architecture=TRAINING_ARCHITECTURE.to_dict(), feature_spec=feature_spec(),
        network_fingerprint=network.fingerprint,
        training=TrainingSummary(episodes=0, best_eval_reward=0.0, seed=0, date=utc_now(), scenario="bench"),
    )  # fmt: skip
    path = save_bundle(work / "bench-generic.bundle", manifest, RouteQNetwork(TRAINING_ARCHITECTURE).state_dict())
    bundle = load_bundle_bytes(path.read_bytes(), expected_fingerprint=network.fingerprint, expected_feature_spec=feature_spec())
    return ModelSet.from_bundles([bundle])


def time_interleaved(calls: dict[str, Callable[..., object]], arguments: list[tuple]) -> dict[str, list[float]]:
    """Seconds per call of each named callable on the same arguments, alternating between them
    request by request so that a shared machine's load changes hit every mode alike."""
    for args in arguments[:WARMUP_QUERIES]:
        for call in calls.values():
            call(*args)
    samples: dict[str, list[float]] = {name: [] for name in calls}
    for args in arguments[WARMUP_QUERIES:]:
        for name, call in calls.items():
            started = time.perf_counter()
            call(*args)
            samples[name].append(time.perf_counter() - started)
    return samples


def bench_network(name: str, network: RoadNetwork, *, queries: int, k: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    snapshot = congested_snapshot(network, seed=seed)
    snapshot.seq = 1
    pairs = routable_pairs(network, queries + WARMUP_QUERIES, rng)
    with tempfile.TemporaryDirectory() as work:
        models = untrained_models(network, Path(work))
    model = models.generic
    assert model is not None

    started = time.perf_counter()
    planners = {"incremental": Planner(network, k=k), "full": Planner(network, k=k, incremental=False)}
    setup_s = time.perf_counter() - started

    base_samples = []
    for _ in range(5):
        graph = planners["incremental"].features.build(snapshot, *pairs[0])
        started = time.perf_counter()
        with torch.inference_mode():
            model.qnet.base_pass(graph)
        base_samples.append(time.perf_counter() - started)

    report: dict = {
        "junctions": network.num_junctions,
        "edges": network.num_edges,
        "k": k,
        "queries": queries,
        "planner_setup_s": round(setup_s, 3),
        "base_pass_ms": percentiles(base_samples)["p50_ms"],
    }
    generator = planners["incremental"].generator
    candidates = {pair: generator.candidates(*pair, snapshot, k) for pair in pairs}
    ideal = {pair: generator.ideal_time(*pair) for pair in pairs}
    plan = time_interleaved({mode: (lambda s, d, p=p: p.plan(s, d, snapshot, models)) for mode, p in planners.items()}, pairs)
    score = time_interleaved(
        {mode: (lambda s, d, p=p: p.score(model, snapshot, candidates[(s, d)], ideal[(s, d)])) for mode, p in planners.items()}, pairs
    )
    for mode in planners:
        report[mode] = {"plan_ms": percentiles(plan[mode]), "scoring_ms": percentiles(score[mode])}

    # Agreement of the two modes on the benchmark's own requests.
    gaps, same_choice = [], 0
    for pair in pairs[:50]:
        a = planners["incremental"].score(model, snapshot, candidates[pair], ideal[pair])
        b = planners["full"].score(model, snapshot, candidates[pair], ideal[pair])
        gaps.append(float(np.max(np.abs(np.subtract(a, b)))))
        same_choice += int(np.argmax(a) == np.argmax(b))
    report["incremental_vs_full"] = {"max_abs_q_gap": float(max(gaps)), "same_choice_share": same_choice / len(gaps)}

    # Start edges where every benchmark destination is reachable by allowed turns.
    starts = rng.choice(largest_turn_component(network), queries + WARMUP_QUERIES)
    replans = [(edge, d) for edge, (_, d) in zip(starts.tolist(), pairs) if int(network.edge_to[edge]) != d]
    incremental = planners["incremental"]

    def replan(edge: int, destination: int) -> None:
        incremental.plan_from_edge(edge, destination, snapshot, models)

    report["incremental"]["replan_ms"] = percentiles(time_interleaved({"replan": replan}, replans)["replan"])
    report["speedup_plan_p50"] = round(report["full"]["plan_ms"]["p50_ms"] / report["incremental"]["plan_ms"]["p50_ms"], 2)
    report["speedup_scoring_p50"] = round(report["full"]["scoring_ms"]["p50_ms"] / report["incremental"]["scoring_ms"]["p50_ms"], 2)
    if name in GOALS_MS:
        measured = report["incremental"]["plan_ms"]
        report["goals_ms"] = GOALS_MS[name]
        report["within_goals"] = all(measured[key] <= bound for key, bound in GOALS_MS[name].items())
    return report


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--queries", type=int, default=300, help="timed requests per network and mode (after 20 warm-up ones)")
    parser.add_argument("--k", type=int, default=4, help="candidate paths per request")
    parser.add_argument("--net", action="append", default=[], metavar="NAME=PATH", help="also time this .net.xml")
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "planner.json")
    args = parser.parse_args()

    torch.set_num_threads(1)
    networks: dict[str, RoadNetwork] = {}
    sources: dict[str, str] = {}
    skipped: dict[str, str] = {}
    for name, folder in SCENARIOS:
        root = REPO / folder
        if (root / "scenario.json").is_file():
            networks[name], sources[name] = Scenario.load(root).network, folder
        elif name == "lust-full" and LUST_OSM.is_file():
            with tempfile.TemporaryDirectory() as work:
                networks[name] = convert_full_lust(Path(work))
            sources[name] = f"netconvert of {LUST_OSM.name} with OSM_NETCONVERT_OPTIONS ({folder} does not exist)"
        else:
            skipped[name] = f"{folder} does not exist (bench/foundation.py builds it)"
    for item in args.net:
        name, _, path = item.partition("=")
        if not path:
            parser.error(f"--net takes NAME=PATH, got {item!r}")
        networks[name], sources[name] = RoadNetwork.from_net_xml(path), path

    report: dict = {
        "what": "in-process Planner.plan latency (no HTTP), untrained model of the training architecture",
        "architecture": TRAINING_ARCHITECTURE.to_dict(),
        "torch_threads": torch.get_num_threads(),
        "torch_version": torch.__version__,
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "load_average": list(os.getloadavg())},
        "networks": {},
        "skipped": skipped,
    }
    for name, network in networks.items():
        print(f"{name}: {network.num_junctions} junctions, {network.num_edges} edges ...", flush=True)
        report["networks"][name] = result = {"source": sources[name], **bench_network(name, network, queries=args.queries, k=args.k)}
        print(
            f"  plan p50/p99 incremental {result['incremental']['plan_ms']['p50_ms']}/{result['incremental']['plan_ms']['p99_ms']} ms, "
            f"full {result['full']['plan_ms']['p50_ms']}/{result['full']['plan_ms']['p99_ms']} ms; "
            f"scoring p50 {result['incremental']['scoring_ms']['p50_ms']} vs {result['full']['scoring_ms']['p50_ms']} ms",
            flush=True,
        )
    report["machine"]["load_average_after"] = list(os.getloadavg())
    write_json_report(args.out, report)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
