"""Preference vectors: validation, encoding, edge codes, and model selection by cosine."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from models.errors import EdgerouteError, PreferenceError
from models.network import RoadNetwork
from models.preferences import (
    ATTRIBUTES,
    DPM_V1,
    DPM_V2,
    ENCODED_SIZE,
    TRAFFIC_HIGH_OCCUPANCY,
    PreferenceVector,
    cosine_similarity,
    edge_attribute_codes,
    static_attribute_codes,
    encode_codes,
    most_similar,
    preference_similarity,
)
from models.snapshot import ARRAY_FIELDS, Snapshot

NETGENERATE = Path(sys.executable).with_name("netgenerate")


@pytest.fixture(scope="module")
def grid(tmp_path_factory: pytest.TempPathFactory) -> RoadNetwork:
    out = tmp_path_factory.mktemp("grid") / "grid.net.xml"
    subprocess.run(
        [str(NETGENERATE), "--grid", "--grid.number", "3", "--grid.length", "100", "--no-turnarounds", "-o", str(out)],
        check=True,
        capture_output=True,
    )
    return RoadNetwork.from_net_xml(out)


def test_paper_models() -> None:
    assert DPM_V1.values == ("straight", "two", "simple", "low")
    assert DPM_V2.values == ("straight", "one", "simple", "low")
    assert DPM_V1.priorities == DPM_V2.priorities == ("road_type", "lanes")
    # Prioritised road type and lanes weigh 2, complexity and traffic 1.
    np.testing.assert_array_equal(DPM_V1.weights, [2.0, 2.0, 1.0, 1.0])
    np.testing.assert_array_equal(DPM_V1.element_weights, [2, 2, 2, 2, 2, 1, 1, 1, 1])


def test_unknown_value_lists_valid_ones() -> None:
    with pytest.raises(PreferenceError, match="lanes must be one of one, two, three; got 'four'"):
        PreferenceVector("straight", "four", "simple", "low")
    with pytest.raises(PreferenceError, match="traffic must be one of low, high"):
        PreferenceVector("straight", "one", "simple", "medium")
    assert issubclass(PreferenceError, EdgerouteError)


def test_bad_priorities_are_rejected() -> None:
    with pytest.raises(PreferenceError, match="unknown priority 'speed'"):
        PreferenceVector("straight", "one", "simple", "low", priorities=("speed",))
    with pytest.raises(PreferenceError, match="twice"):
        PreferenceVector("straight", "one", "simple", "low", priorities=("lanes", "lanes"))
    with pytest.raises(PreferenceError, match="the string"):
        PreferenceVector("straight", "one", "simple", "low", priorities="lanes")  # type: ignore[arg-type]


def test_list_priorities_become_a_tuple() -> None:
    p = PreferenceVector("curved", "three", "complex", "high", priorities=["traffic"])  # type: ignore[arg-type]
    assert p.priorities == ("traffic",)
    assert hash(p) == hash(PreferenceVector("curved", "three", "complex", "high", priorities=("traffic",)))


def test_dict_round_trip_and_errors() -> None:
    d = DPM_V1.to_dict()
    assert d == {"road_type": "straight", "lanes": "two", "complexity": "simple", "traffic": "low", "priorities": ["road_type", "lanes"]}
    assert PreferenceVector.from_dict(d) == DPM_V1
    with pytest.raises(PreferenceError, match="lacks traffic"):
        PreferenceVector.from_dict({k: v for k, v in d.items() if k != "traffic"})
    with pytest.raises(PreferenceError, match=r"unknown keys \['colour'\]"):
        PreferenceVector.from_dict({**d, "colour": "red"})
    with pytest.raises(PreferenceError, match="priorities must be a list"):
        PreferenceVector.from_dict({**d, "priorities": 3})
    with pytest.raises(PreferenceError, match="must be an object"):
        PreferenceVector.from_dict(["straight"])  # type: ignore[arg-type]


def test_one_hot_encoding() -> None:
    # Blocks: road_type (straight, curved) | lanes (one, two, three) | complexity | traffic.
    np.testing.assert_array_equal(DPM_V1.encode(), [1, 0, 0, 1, 0, 1, 0, 1, 0])
    np.testing.assert_array_equal(encode_codes(np.array([[1, 2, 1, 1]])), [[0, 1, 0, 0, 1, 0, 1, 0, 1]])
    assert ENCODED_SIZE == 9
    with pytest.raises(ValueError, match="lanes codes must be in 0..2"):
        encode_codes(np.array([0, 3, 0, 0]))
    with pytest.raises(ValueError, match="4 columns"):
        encode_codes(np.array([0, 1, 0]))


def test_edge_attribute_codes(grid: RoadNetwork) -> None:
    e = grid.num_edges
    lanes = np.resize(np.array([1, 2, 3, 4], dtype=np.int16), e)
    net = dataclasses.replace(grid, lanes=lanes)
    snap = Snapshot.free_flow(net)
    occupancy = np.zeros(e)
    occupancy[0] = TRAFFIC_HIGH_OCCUPANCY  # exactly at the threshold counts as high
    occupancy[1] = np.nextafter(np.float32(TRAFFIC_HIGH_OCCUPANCY), np.float32(0))
    occupancy[2] = 0.9
    snap = dataclasses.replace(snap, occupancy=occupancy)
    codes = edge_attribute_codes(net, snap)
    assert codes.shape == (e, len(ATTRIBUTES))
    np.testing.assert_array_equal(codes[:4, 1], [0, 1, 2, 2])  # 4 lanes count as "three"
    np.testing.assert_array_equal(codes[:4, 3], [1, 0, 1, 0])
    np.testing.assert_array_equal(codes[:, 0], net.road_type)
    np.testing.assert_array_equal(codes[:, 2], net.complexity)
    short = dataclasses.replace(snap, **{f: getattr(snap, f)[:-1] for f in ARRAY_FIELDS})
    with pytest.raises(ValueError, match=f"{e - 1} edges but the network has {e}"):
        edge_attribute_codes(net, short)
    # The traffic-free part, for a subset of edges in any order (profiling's traversals).
    picked = np.array([3, 0, 3])
    np.testing.assert_array_equal(static_attribute_codes(net, picked), codes[picked, :3])
    np.testing.assert_array_equal(static_attribute_codes(net), codes[:, :3])


def test_cosine_similarity_by_hand() -> None:
    # plain: a·b = 1, |a| = |b| = sqrt(2) -> 1/2
    assert cosine_similarity(np.array([1.0, 0, 1]), np.array([1.0, 1, 0])) == pytest.approx(0.5)
    # weights (2, 1, 1): Σwab = 2, Σwa² = 3, Σwb² = 3 -> 2/3
    assert cosine_similarity(np.array([1.0, 0, 1]), np.array([1.0, 1, 0]), np.array([2.0, 1, 1])) == pytest.approx(2 / 3)
    with pytest.raises(ValueError, match="zero vector"):
        cosine_similarity(np.zeros(3), np.ones(3))
    with pytest.raises(ValueError, match="same length"):
        cosine_similarity(np.ones(3), np.ones(4))


def test_cosine_similarity_is_clipped_to_its_range() -> None:
    # (0.1, 0.7) with itself: Σa² = 0.49999999999999994 but sqrt(Σa²)² = 0.4999999999999999, so the
    # unclipped quotient is 1.0000000000000002 (and -1.0000000000000002 against its negation).
    a = np.array([0.1, 0.7])
    assert cosine_similarity(a, a) == 1.0
    assert cosine_similarity(a, -a) == -1.0
    # The API's case: a driver's own vector under the paper's priorities (weights 2, 2, 1, 1 sum to
    # 6, and sqrt(6)² rounds below 6) is an exact match, similarity 1, not a hair above.
    assert preference_similarity(DPM_V1, DPM_V1) == 1.0
    assert preference_similarity(DPM_V2, DPM_V2) == 1.0
    # Negative cosines stay negative: a·b = -1, |a| = |b| = sqrt(2) -> -1/2.
    assert cosine_similarity(np.array([1.0, 0, 1]), np.array([-1.0, 1, 0])) == pytest.approx(-0.5)


def test_model_selection_by_similarity() -> None:
    # Driver V1 against model V2: road type matches (w 2), lanes not (w 2), complexity and traffic
    # match (w 1 each) -> (2 + 1 + 1) / 6 = 2/3.
    assert preference_similarity(DPM_V1, DPM_V2) == pytest.approx(4 / 6)
    assert preference_similarity(DPM_V1, DPM_V1) == pytest.approx(1.0)
    # A one-lane driver in heavy traffic is closer to V2 (lanes match, w 2) than to V1.
    driver = PreferenceVector("straight", "one", "simple", "high", priorities=("lanes",))
    assert most_similar(driver, [DPM_V1, DPM_V2]) == 1
    # Ties keep the first model.
    assert most_similar(DPM_V1, [DPM_V1, DPM_V1]) == 0
    with pytest.raises(ValueError, match="no preference models"):
        most_similar(driver, [])
    assert math.isclose(preference_similarity(driver, DPM_V2), (1 + 2 + 1) / 5)
