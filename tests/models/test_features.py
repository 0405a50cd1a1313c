"""Feature building: spec, hand-computed values, ranges, scale invariance, candidate masks."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from models.features import (
    EDGE_FEATURE_NAMES,
    FEATURE_SPEC_VERSION,
    IMMEDIATE_REWARD_COLUMN,
    NODE_FEATURE_NAMES,
    NUM_EDGE_FEATURES,
    NUM_NODE_FEATURES,
    REQUEST_NODE_COLUMNS,
    FeatureBuilder,
    candidate_features,
    candidate_masks,
    feature_spec,
)
from models.network import RoadNetwork
from models.snapshot import ARRAY_FIELDS, SIGNAL_RED, Snapshot

NETGENERATE = Path(sys.executable).with_name("netgenerate")
COL = {name: i for i, name in enumerate(EDGE_FEATURE_NAMES)}
NCOL = {name: i for i, name in enumerate(NODE_FEATURE_NAMES)}

# Documented bounds of every column (see models/features.py).
EDGE_BOUNDS = {
    "occupancy": (0, 1),
    "vehicle_density": (0, 1),
    "speed_ratio": (0, 1.5),
    "travel_time_ratio": (math.log(0.5) / math.log(50), 1),
    "lanes": (1 / 3, 1),
    "length_ratio": (-1, 1),
    "road_curved": (0, 1),
    "junction_complex": (0, 1),
    "future_usage": (0, 1),
    "signal_wait": (0, 1),
    "signalised": (0, 1),
    "traffic_high": (0, 1),
}


@pytest.fixture(scope="module")
def grid(tmp_path_factory: pytest.TempPathFactory) -> RoadNetwork:
    """A 4x4 grid, 2 lanes, one traffic light at B1."""
    out = tmp_path_factory.mktemp("grid") / "grid.net.xml"
    subprocess.run(
        [str(NETGENERATE), "--grid", "--grid.number", "4", "--grid.length", "150", "--default.lanenumber", "2",
         "--tls.set", "B1", "--no-turnarounds", "-o", str(out)],
        check=True,
        capture_output=True,
    )
    return RoadNetwork.from_net_xml(out)


def _snapshot(net: RoadNetwork, **arrays: np.ndarray) -> Snapshot:
    return dataclasses.replace(Snapshot.free_flow(net), **arrays)


def _busy_snapshot(net: RoadNetwork, rng: np.random.Generator) -> Snapshot:
    e = net.num_edges
    travel = net.free_flow_time * rng.uniform(0.3, 80, e)
    travel[0] = np.inf  # a standing queue
    return _snapshot(
        net,
        occupancy=rng.uniform(0, 1.1, e),
        vehicle_count=rng.integers(0, 200, e),
        mean_speed=net.speed_limit * rng.uniform(0, 1.3, e),
        travel_time=travel,
        future_usage=rng.integers(0, 500, e),
        signal_state=np.where(net.signalised, SIGNAL_RED, -1),
        time_to_green=np.where(net.signalised, rng.uniform(0, 300, e), 0.0),
    )


def test_spec_matches_tensors(grid: RoadNetwork) -> None:
    spec = feature_spec()
    assert spec["version"] == FEATURE_SPEC_VERSION
    assert [f["name"] for f in spec["edge"]] == list(EDGE_FEATURE_NAMES)
    assert [f["name"] for f in spec["node"]] == list(NODE_FEATURE_NAMES)
    assert all(f["normalisation"] for f in spec["edge"] + spec["node"])
    assert spec["request_node_features"] == ["is_source", "is_destination"]
    g = FeatureBuilder(grid).build(Snapshot.free_flow(grid), 0, 5)
    assert g.edge_attr.shape == (grid.num_edges, len(spec["edge"])) == (grid.num_edges, NUM_EDGE_FEATURES)
    assert g.node_x.shape == (grid.num_junctions, len(spec["node"])) == (grid.num_junctions, NUM_NODE_FEATURES)
    assert g.edge_attr.dtype == g.node_x.dtype == torch.float32
    assert g.edge_index.dtype == torch.long
    np.testing.assert_array_equal(g.edge_index.numpy(), np.stack([grid.edge_from, grid.edge_to]))


def test_values_by_hand(grid: RoadNetwork) -> None:
    e = grid.num_edges
    # Every road 150 m, 2 lanes, 10 m/s: free-flow time 15 s, capacity 150 * 2 / 7.5 = 40 cars.
    net = dataclasses.replace(grid, length=np.full(e, 150.0), lanes=np.full(e, 2, np.int16), speed_limit=np.full(e, 10.0))
    snap = _snapshot(
        net,
        occupancy=np.full(e, 0.45),
        vehicle_count=np.full(e, 10),
        mean_speed=np.full(e, 4.0),
        travel_time=np.full(e, 75.0),
        future_usage=np.full(e, 40),
        time_to_green=np.full(e, 60.0),
    )
    row = FeatureBuilder(net).edge_features(snap)[0]
    assert row[COL["occupancy"]] == pytest.approx(0.45)
    assert row[COL["vehicle_density"]] == pytest.approx(10 / 40)
    assert row[COL["speed_ratio"]] == pytest.approx(0.4)
    assert row[COL["travel_time_ratio"]] == pytest.approx(math.log(75 / 15) / math.log(50))  # 0.4114
    assert row[COL["lanes"]] == pytest.approx(2 / 3)
    assert row[COL["length_ratio"]] == pytest.approx(0.0)  # every road is the median length
    assert row[COL["future_usage"]] == pytest.approx(math.log(2) / math.log(5))  # 40 / 40 = 1 -> log 2 / log 5
    assert row[COL["signal_wait"]] == pytest.approx(0.5)  # 60 s / 120 s
    assert row[COL["traffic_high"]] == 1.0  # 0.45 >= 0.3


def test_free_flow_features(grid: RoadNetwork) -> None:
    attr = FeatureBuilder(grid).edge_features(Snapshot.free_flow(grid))
    for name in ("occupancy", "vehicle_density", "travel_time_ratio", "future_usage", "signal_wait", "traffic_high"):
        np.testing.assert_allclose(attr[:, COL[name]], 0.0, atol=1e-6, err_msg=name)
    np.testing.assert_allclose(attr[:, COL["speed_ratio"]], 1.0, atol=1e-6)
    np.testing.assert_allclose(attr[:, COL["lanes"]], 2 / 3, atol=1e-6)
    np.testing.assert_array_equal(attr[:, COL["signalised"]], grid.signalised)


def test_busy_features_are_finite_and_in_bounds(grid: RoadNetwork) -> None:
    rng = np.random.default_rng(1)
    builder = FeatureBuilder(grid)
    for _ in range(5):
        g = builder.build(_busy_snapshot(grid, rng), 1, 2)
        attr = g.edge_attr.numpy()
        assert np.isfinite(attr).all() and np.isfinite(g.node_x.numpy()).all()
        for name, (lo, hi) in EDGE_BOUNDS.items():
            column = attr[:, COL[name]]
            assert column.min() >= lo - 1e-6 and column.max() <= hi + 1e-6, (name, column.min(), column.max())
        assert attr[0, COL["travel_time_ratio"]] == pytest.approx(1.0)  # the infinite travel time is clipped to 50x
        assert g.node_x.min() >= 0 and g.node_x.max() <= 2


def test_scale_invariance(grid: RoadNetwork) -> None:
    # The same network with every length and speed doubled: twice the capacity, the same free-flow
    # times. With twice the vehicles and the same travel times, every feature must be unchanged.
    big = dataclasses.replace(grid, length=grid.length * 2, speed_limit=grid.speed_limit * 2)
    snap = _busy_snapshot(grid, np.random.default_rng(2))
    big_snap = dataclasses.replace(
        snap,
        fingerprint=big.fingerprint,
        vehicle_count=snap.vehicle_count * 2,
        future_usage=snap.future_usage * 2,
        mean_speed=snap.mean_speed * 2,
    )
    small_attr = FeatureBuilder(grid).edge_features(snap)
    big_attr = FeatureBuilder(big).edge_features(big_snap)
    for name in ("travel_time_ratio", "speed_ratio", "length_ratio"):
        np.testing.assert_allclose(big_attr[:, COL[name]], small_attr[:, COL[name]], atol=1e-6, err_msg=name)
    np.testing.assert_allclose(big_attr, small_attr, atol=1e-6)


def test_node_features(grid: RoadNetwork) -> None:
    builder = FeatureBuilder(grid)
    x = builder.node_features(3, 7)
    src_col, dst_col = REQUEST_NODE_COLUMNS
    assert np.flatnonzero(x[:, src_col]).tolist() == [3]
    assert np.flatnonzero(x[:, dst_col]).tolist() == [7]
    np.testing.assert_allclose(x[:, NCOL["in_degree"]], np.bincount(grid.edge_to, minlength=grid.num_junctions) / 4)
    b1 = grid.junction("B1")
    assert x[b1, NCOL["signalised"]] == 1.0 and x[:, NCOL["signalised"]].sum() == 1.0
    with pytest.raises(ValueError, match="source junction index must be an integer in 0..15"):
        builder.node_features(16, 0)
    with pytest.raises(ValueError, match="destination junction index"):
        builder.node_features(0, -1)


def test_snapshot_mismatches_are_rejected(grid: RoadNetwork) -> None:
    builder = FeatureBuilder(grid)
    snap = Snapshot.free_flow(grid)
    with pytest.raises(ValueError, match="not this one"):
        builder.edge_features(dataclasses.replace(snap, fingerprint="f" * 64))
    with pytest.raises(ValueError, match="occupancy contains NaN"):
        builder.edge_features(dataclasses.replace(snap, occupancy=np.full(grid.num_edges, np.nan)))
    fields = tuple(ARRAY_FIELDS)
    short = dataclasses.replace(snap, **{f: getattr(snap, f)[:3] for f in fields})
    with pytest.raises(ValueError, match="3 edges but the network has"):
        builder.edge_features(short)


def test_candidate_masks() -> None:
    paths = [SimpleNamespace(edges=np.array([0, 2], dtype=np.int32)), np.array([1, 3, 4])]
    masks, valid = candidate_masks(paths, num_edges=6, k=3)
    assert masks.dtype == torch.float32 and masks.shape == (3, 6)
    np.testing.assert_array_equal(masks.numpy(), [[1, 0, 1, 0, 0, 0], [0, 1, 0, 1, 1, 0], [0, 0, 0, 0, 0, 0]])
    assert valid.tolist() == [True, True, False]
    with pytest.raises(ValueError, match="at most k=1"):
        candidate_masks(paths, num_edges=6, k=1)
    with pytest.raises(ValueError, match="outside 0..5"):
        candidate_masks([np.array([6])], num_edges=6, k=2)
    with pytest.raises(ValueError, match="no candidate paths"):
        candidate_masks([], num_edges=6, k=2)
    with pytest.raises(ValueError, match="candidate 0 has no edges"):
        candidate_masks([np.array([], dtype=np.int64)], num_edges=6, k=2)


def test_candidate_features_by_hand() -> None:
    # Request Ti = 100 s.
    # A: Ta 150 s, Ti(route) 110 s, wait 30 s -> |150-100|/100 = 0.5 -> 0.5/3; (110-100)/100 = 0.1 -> 0.1/3; 30/150 = 0.2.
    # B: Ta 500 s (5x Ti: clipped at 3), Ti(route) 100 s, no wait -> 1, 0, 0.
    # C: Ta 90 s (faster than Ti: |Ta - Ti| counts), Ti(route) 95 s -> 0.1/3, 0, 0.
    a = SimpleNamespace(actual_time=150.0, ideal_time=110.0, signal_wait=30.0)
    b = SimpleNamespace(actual_time=500.0, ideal_time=100.0, signal_wait=0.0)
    c = SimpleNamespace(actual_time=90.0, ideal_time=95.0, signal_wait=0.0)
    # The immediate rewards are the caller's, copied into the last column.
    got = candidate_features([a, b, c], ideal_time=100.0, k=4, immediate_rewards=[0.6, 0.2, 0.9])
    want = torch.tensor([[0.5 / 3, 0.1 / 3, 0.2, 0.6], [1.0, 0.0, 0.0, 0.2], [0.1 / 3, 0.0, 0.0, 0.9], [0.0, 0.0, 0.0, 0.0]])
    torch.testing.assert_close(got, want)
    assert feature_spec()["candidate"][0]["name"] == "time_excess"
    assert feature_spec()["candidate"][IMMEDIATE_REWARD_COLUMN]["name"] == "immediate_reward"


def test_candidate_features_reject_bad_times() -> None:
    good = SimpleNamespace(actual_time=150.0, ideal_time=110.0, signal_wait=30.0)
    with pytest.raises(ValueError, match="ideal time must be a positive number of seconds, got 0.0.*CandidateGenerator.ideal_time"):
        candidate_features([good], ideal_time=0.0, k=2, immediate_rewards=[0.5])
    with pytest.raises(ValueError, match="candidate 0 has times Ta=nan"):
        candidate_features([SimpleNamespace(actual_time=float("nan"), ideal_time=1.0, signal_wait=0.0)], ideal_time=1.0, k=2, immediate_rewards=[0.5])
    with pytest.raises(ValueError, match="at most k=1"):
        candidate_features([good, good], ideal_time=100.0, k=1, immediate_rewards=[0.5, 0.5])
    with pytest.raises(ValueError, match="got 1 immediate rewards for 2 candidates.*candidate_rewards"):
        candidate_features([good, good], ideal_time=100.0, k=2, immediate_rewards=[0.5])
    with pytest.raises(ValueError, match=r"immediate rewards must lie in \[0, 1\], got \[1.5\]"):
        candidate_features([good], ideal_time=100.0, k=2, immediate_rewards=[1.5])
