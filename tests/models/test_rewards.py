"""Reward components against numbers worked out by hand (paper Eqs. 3-7)."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from models.network import RoadNetwork
from models.preferences import DPM_V1, PreferenceVector
from models.rewards import (
    RewardBreakdown,
    RewardWeights,
    candidate_rewards,
    edge_satisfaction,
    flow_reward,
    mean_priority_match,
    priority_matches,
    route_reward,
    route_reward_from_snapshot,
    satisfaction_reward,
    satisfied_edge_share,
    time_reward,
    weighted_cosine,
)
from models.snapshot import Snapshot

NETGENERATE = Path(sys.executable).with_name("netgenerate")

# Edge codes (road_type, lanes, complexity, traffic): 0 = straight/one/simple/low.
# Against DPM-V1 = (straight, two, simple, low), weights (2, 2, 1, 1), total 6, priorities road_type, lanes:
PERFECT = [0, 1, 0, 0]  # all match: S_c = 6/6 = 1, S_p = [1, 1] -> mean 1, S_e = 1
ONE_LANE = [0, 0, 0, 0]  # lanes differ: S_c = (2+1+1)/6 = 2/3, S_p = [1, 0] -> 0.5, S_e = 0.5
ONLY_LANES = [1, 1, 1, 1]  # only lanes match: S_c = 2/6 = 1/3, S_p = [0, 1] -> 0.5, S_e = 1/3
PRIORITIES_ONLY = [0, 1, 1, 1]  # road type and lanes match: S_c = 4/6 = 2/3, S_p = [1, 1] -> 1, S_e = 2/3
ROUTE = np.array([PERFECT, ONE_LANE, ONLY_LANES, PRIORITIES_ONLY])
# r_p = (1 + 0.5 + 1/3 + 2/3) / 4 = 2.5 / 4 = 0.625
ERF_HALF = 0.5204998778130465  # erf(0.5)


def test_weighted_cosine_by_hand() -> None:
    # p = (1,0,0,1), h = (1,0,1,0), w = (2,2,1,1): Σwph = 2, Σwp² = 2+1 = 3, Σwh² = 2+1 = 3 -> 2/3
    p, h, w = np.array([1.0, 0, 0, 1]), np.array([1.0, 0, 1, 0]), np.array([2.0, 2, 1, 1])
    assert weighted_cosine(p, h, w) == pytest.approx(2 / 3)
    # Non-binary vectors: p = (1, 2), h = (3, 1), w = (1, 4): Σwph = 3 + 8 = 11,
    # Σwp² = 1 + 16 = 17, Σwh² = 9 + 4 = 13 -> 11 / sqrt(221) = 0.739940...
    assert weighted_cosine(np.array([1.0, 2]), np.array([3.0, 1]), np.array([1.0, 4])) == pytest.approx(11 / math.sqrt(221))
    with pytest.raises(ValueError, match="zero vector"):
        weighted_cosine(np.zeros(2), np.ones(2), np.ones(2))
    with pytest.raises(ValueError, match="non-negative"):
        weighted_cosine(np.ones(2), np.ones(2), np.array([1.0, -1.0]))


def test_priority_matches() -> None:
    # V1 codes (0, 1, 0, 0) vs ONE_LANE (0, 0, 0, 0): road type matches, lanes do not.
    np.testing.assert_array_equal(priority_matches(DPM_V1.codes, np.array(ONE_LANE), ("road_type", "lanes")), [1.0, 0.0])
    np.testing.assert_array_equal(priority_matches(DPM_V1.codes, ROUTE, ("lanes",)), [[1.0], [0.0], [1.0], [1.0]])
    assert priority_matches(DPM_V1.codes, np.array(PERFECT), ()).shape == (0,)
    # No priorities: nothing must match, so mean(S_p) is 1 by definition.
    assert mean_priority_match(np.zeros(0)) == 1.0
    np.testing.assert_array_equal(mean_priority_match(np.zeros((3, 0))), [1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="unknown priorities"):
        priority_matches(DPM_V1.codes, ROUTE, ("colour",))


def test_edge_satisfaction_by_hand() -> None:
    np.testing.assert_allclose(edge_satisfaction(DPM_V1, ROUTE), [1.0, 0.5, 1 / 3, 2 / 3])
    assert satisfaction_reward(DPM_V1, ROUTE) == pytest.approx(0.625)
    # S_e > 0.5 on PERFECT (1) and PRIORITIES_ONLY (2/3); ONE_LANE's 0.5 is not above 0.5 -> 2/4.
    assert satisfied_edge_share(DPM_V1, ROUTE) == pytest.approx(0.5)


def test_satisfaction_without_priorities_is_the_cosine() -> None:
    # All weights 1 (total 4); ONE_LANE matches 3 of 4 -> S_c = 0.75, mean(S_p) = 1 -> S_e = 0.75.
    plain = PreferenceVector("straight", "two", "simple", "low")
    np.testing.assert_allclose(edge_satisfaction(plain, np.array([ONE_LANE, ONLY_LANES])), [0.75, 0.25])


def test_empty_route_has_no_satisfaction() -> None:
    with pytest.raises(ValueError, match="empty route"):
        satisfaction_reward(DPM_V1, np.zeros((0, 4), dtype=np.int64))


def test_time_reward_by_hand() -> None:
    assert time_reward(100.0, 100.0) == 1.0
    # |100 - 150| / 100 = 0.5 -> 1 - erf(0.5) = 0.479500...; arriving early is penalised the same.
    assert time_reward(100.0, 150.0) == pytest.approx(1 - ERF_HALF)
    assert time_reward(100.0, 50.0) == pytest.approx(1 - ERF_HALF)
    # |100 - 300| / 100 = 2 -> 1 - erf(2) = 1 - 0.995322265 = 0.004677735
    assert time_reward(100.0, 300.0) == pytest.approx(0.004677735, abs=1e-9)
    assert time_reward(100.0, float("inf")) == 0.0  # 1 - erf(inf)
    with pytest.raises(ValueError, match="ideal time must be a positive"):
        time_reward(0.0, 10.0)
    with pytest.raises(ValueError, match="ideal time must be a positive"):
        time_reward(float("nan"), 10.0)
    with pytest.raises(ValueError, match="actual time"):
        time_reward(10.0, -1.0)


def test_flow_reward_by_hand() -> None:
    # mean(0.1, 0.2, 0.3, 0.4) = 0.25 -> 0.75
    assert flow_reward(np.array([0.1, 0.2, 0.3, 0.4])) == pytest.approx(0.75)
    # 1.2 is clipped to 1: mean(1, 0) = 0.5 -> 0.5
    assert flow_reward(np.array([1.2, 0.0])) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="at least one edge"):
        flow_reward(np.array([]))
    with pytest.raises(ValueError, match="NaN"):
        flow_reward(np.array([0.1, np.nan]))


def test_reward_weights() -> None:
    assert RewardWeights.GENERIC == RewardWeights(0.0, 0.7, 0.3)
    assert RewardWeights.PREFERENCE == RewardWeights(0.6, 0.3, 0.1)
    assert RewardWeights.from_dict(RewardWeights.PREFERENCE.to_dict()) == RewardWeights.PREFERENCE
    for bad in (-0.1, float("nan"), float("inf"), True, "0.5"):
        with pytest.raises(ValueError, match="reward weight time must be a finite number >= 0"):
            RewardWeights(0.0, bad, 0.3)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="at least one"):
        RewardWeights(0, 0, 0)
    # r must stay in [0, 1] (candidate_features rejects more): weights that do not sum to 1 are refused.
    with pytest.raises(ValueError, match=r"reward weights do not sum to 1: satisfaction 0.6 \+ time 0.3 \+ flow 0.3 = 1.2\d*; divide each by"):
        RewardWeights(0.6, 0.3, 0.3)
    with pytest.raises(ValueError, match="do not sum to 1"):
        RewardWeights.from_dict({"satisfaction": 0.0, "time": 0.5, "flow": 0.3})
    assert RewardWeights(1, 0, 0).satisfaction == 1.0
    assert RewardWeights(0.1, 0.2, 0.7) == RewardWeights(0.1, 0.2, 0.7)  # 0.1 + 0.2 + 0.7 is 1 only to rounding
    with pytest.raises(ValueError, match="exactly the keys"):
        RewardWeights.from_dict({"time": 1.0})


def test_route_reward_preference_by_hand() -> None:
    # r_p = 0.625, r_t = 1 - erf(0.5) = 0.4795001222, r_f = 1 - 0.25 = 0.75
    # r = 0.6 * 0.625 + 0.3 * 0.4795001222 + 0.1 * 0.75 = 0.375 + 0.1438500367 + 0.075 = 0.5938500367
    got = route_reward(
        RewardWeights.PREFERENCE,
        ideal_time=100.0,
        actual_time=150.0,
        occupancy=np.array([0.1, 0.2, 0.3, 0.4]),
        preference=DPM_V1,
        route_edge_codes=ROUTE,
    )
    assert isinstance(got, RewardBreakdown)
    assert got.satisfaction == pytest.approx(0.625)
    assert got.time == pytest.approx(1 - ERF_HALF)
    assert got.flow == pytest.approx(0.75)
    assert got.total == pytest.approx(0.5938500367)


def test_route_reward_generic_by_hand() -> None:
    # r = 0.7 * 0.4795001222 + 0.3 * 0.75 = 0.3356500855 + 0.225 = 0.5606500855; no satisfaction
    got = route_reward(RewardWeights.GENERIC, ideal_time=100.0, actual_time=50.0, occupancy=np.array([0.1, 0.2, 0.3, 0.4]))
    assert got.satisfaction is None
    assert got.total == pytest.approx(0.5606500855)
    assert got.to_dict()["satisfaction"] is None
    with pytest.raises(ValueError, match="no preference vector"):
        route_reward(RewardWeights.PREFERENCE, ideal_time=100.0, actual_time=50.0, occupancy=np.zeros(3))
    with pytest.raises(ValueError, match="route_edge_codes"):
        route_reward(RewardWeights.PREFERENCE, ideal_time=100.0, actual_time=50.0, occupancy=np.zeros(3), preference=DPM_V1)


def test_route_reward_from_snapshot(tmp_path: Path) -> None:
    out = tmp_path / "grid.net.xml"
    subprocess.run(
        [str(NETGENERATE), "--grid", "--grid.number", "3", "--grid.length", "100", "--default.lanenumber", "2", "--no-turnarounds", "-o", str(out)],
        check=True,
        capture_output=True,
    )
    net = RoadNetwork.from_net_xml(out)
    # A 3x3 grid: every road straight, two lanes, simple -> V1 matches all but traffic.
    assert set(net.road_type) == {0} and set(net.lanes) == {2} and set(net.complexity) == {0}
    occupancy = np.zeros(net.num_edges)
    occupancy[1] = 0.5  # high traffic on the route's second edge
    snap = dataclasses.replace(Snapshot.free_flow(net), occupancy=occupancy)
    # Edge 0: S_e = 1. Edge 1: traffic differs, S_c = 5/6, S_p = [1, 1] -> 5/6. r_p = (1 + 5/6) / 2 = 11/12.
    # r_f = 1 - 0.5 / E; r_t = 1 - erf(0.5) with T_i = 100, T_a = 150.
    got = route_reward_from_snapshot(RewardWeights.PREFERENCE, net, snap, np.array([0, 1]), ideal_time=100.0, actual_time=150.0, preference=DPM_V1)
    assert got.satisfaction == pytest.approx(11 / 12)
    assert got.flow == pytest.approx(1 - 0.5 / net.num_edges)
    assert got.total == pytest.approx(0.6 * 11 / 12 + 0.3 * (1 - ERF_HALF) + 0.1 * (1 - 0.5 / net.num_edges))
    with pytest.raises(ValueError, match="route edge indices"):
        route_reward_from_snapshot(RewardWeights.GENERIC, net, snap, np.array([net.num_edges]), ideal_time=1.0, actual_time=1.0)

    # candidate_rewards scores each candidate of a request the same way. The second candidate
    # avoids the busy edge (r_p = 1) and takes Ta = 100 s (r_t = 1); the third is behind a
    # standing queue (Ta = inf, r_t = 0).
    candidates = [
        SimpleNamespace(edges=np.array([0, 1]), actual_time=150.0),
        SimpleNamespace(edges=np.array([0]), actual_time=100.0),
        SimpleNamespace(edges=np.array([0]), actual_time=float("inf")),
    ]
    r_f = 1 - 0.5 / net.num_edges
    totals = candidate_rewards(RewardWeights.PREFERENCE, net, snap, candidates, ideal_time=100.0, preference=DPM_V1)
    assert totals == pytest.approx([got.total, 0.6 + 0.3 + 0.1 * r_f, 0.6 + 0.1 * r_f])
    assert candidate_rewards(RewardWeights.GENERIC, net, snap, candidates[1:2], ideal_time=100.0) == pytest.approx([0.7 + 0.3 * r_f])
    with pytest.raises(ValueError, match="route edge indices"):
        candidate_rewards(RewardWeights.GENERIC, net, snap, [SimpleNamespace(edges=np.array([-1]), actual_time=1.0)], ideal_time=1.0)
    with pytest.raises(ValueError, match="no preference vector"):
        candidate_rewards(RewardWeights.PREFERENCE, net, snap, candidates[:1], ideal_time=100.0)
    # The vectorised pass over all candidates' edges equals scoring each route on its own.
    rng = np.random.default_rng(0)
    busy = dataclasses.replace(snap, occupancy=rng.uniform(0.0, 0.6, net.num_edges))
    routes = [SimpleNamespace(edges=rng.choice(net.num_edges, size=int(n), replace=False), actual_time=float(t))
              for n, t in zip(rng.integers(1, 8, 6), rng.uniform(60.0, 400.0, 6))]  # fmt: skip
    one_by_one = [
        route_reward_from_snapshot(RewardWeights.PREFERENCE, net, busy, r.edges, ideal_time=90.0, actual_time=r.actual_time, preference=DPM_V1).total
        for r in routes
    ]
    assert candidate_rewards(RewardWeights.PREFERENCE, net, busy, routes, ideal_time=90.0, preference=DPM_V1) == pytest.approx(one_by_one, abs=1e-12)
