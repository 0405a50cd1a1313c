"""RoadNetwork: loading, derived attributes, fingerprint and snapping."""

from __future__ import annotations

import math
import re
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from models.errors import NetworkError, RouteQueryError, UnknownJunctionError
from models.network import (
    JUNCTION_COMPLEX,
    JUNCTION_SIMPLE,
    ROAD_CURVED,
    ROAD_STRAIGHT,
    RoadNetwork,
    classify_road_type,
)

NETGENERATE = Path(sys.executable).with_name("netgenerate")


@pytest.fixture(scope="module")
def grid_net(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 4x4 grid with 2-lane roads and one traffic light in the middle."""
    out = tmp_path_factory.mktemp("grid") / "grid.net.xml"
    subprocess.run(
        [str(NETGENERATE), "--grid", "--grid.number", "4", "--grid.length", "150", "--default.lanenumber", "2",
         "--tls.set", "B1", "--no-turnarounds", "-o", str(out)],
        check=True, capture_output=True,
    )
    return out


def test_straight_segment_is_straight() -> None:
    assert classify_road_type(np.array([[0.0, 0.0], [50.0, 0.0], [100.0, 0.0]])) == ROAD_STRAIGHT


def test_quarter_circle_is_curved() -> None:
    angles = np.linspace(0, math.pi / 2, 10)
    arc = np.c_[100 * np.cos(angles), 100 * np.sin(angles)]
    assert classify_road_type(arc) == ROAD_CURVED


def test_gentle_kink_under_threshold_stays_straight() -> None:
    # One 10 degree kink: heading change 10 < 30 and sinuosity ~1.004 < 1.05.
    kink = np.array([[0.0, 0.0], [100.0, 0.0], [100 + 100 * math.cos(math.radians(10)), 100 * math.sin(math.radians(10))]])
    assert classify_road_type(kink) == ROAD_STRAIGHT


def test_loads_grid_with_stable_indices(grid_net: Path) -> None:
    net = RoadNetwork.from_net_xml(grid_net)
    assert net.num_junctions == 16
    # 4x4 grid: 24 undirected roads, both directions.
    assert net.num_edges == 48
    assert list(net.edge_ids) == sorted(net.edge_ids)
    assert set(np.unique(net.lanes)) == {2}
    assert np.all(net.road_type == ROAD_STRAIGHT)
    # Four legs at most: every grid edge ends at a simple junction.
    assert np.all(net.complexity == JUNCTION_SIMPLE)
    signalised_ends = {net.junction_ids[j] for j in net.edge_to[net.signalised]}
    assert signalised_ends == {"B1"}
    assert all(net.tls_id[i] == "B1" for i in np.flatnonzero(net.signalised))
    assert np.all(net.tls_link_index[net.signalised] >= 0)
    assert np.all(net.tls_link_index[~net.signalised] == -1)
    np.testing.assert_allclose(net.free_flow_time, net.length / net.speed_limit)


def test_junction_crossing_is_the_mean_free_flow_time_on_the_internal_lanes(grid_net: Path, tmp_path: Path) -> None:
    net = RoadNetwork.from_net_xml(grid_net)
    # Independently, from the XML: every connection leaving a road has a chain of internal lanes
    # (via, then the internal lane's own connection's via), each length / speed.
    root = ET.parse(grid_net).getroot()
    lanes = {lane.get("id"): lane for lane in root.iter("lane")}
    next_via = {f"{c.get('from')}_{c.get('fromLane')}": c.get("via") for c in root.iter("connection") if c.get("from").startswith(":")}
    per_edge: dict[str, list[float]] = {}
    for c in root.iter("connection"):
        if c.get("from").startswith(":") or not c.get("via"):
            continue
        seconds, via = 0.0, c.get("via")
        while via:
            lane = lanes[via]
            seconds += float(lane.get("length")) / float(lane.get("speed"))
            via = next_via.get(via)
        per_edge.setdefault(c.get("from"), []).append(seconds)
    expected = np.array([np.mean(per_edge.get(e, [0.0])) for e in net.edge_ids])
    np.testing.assert_allclose(net.junction_crossing_s, expected)
    # A grid junction's turns take a few seconds on 150 m blocks.
    assert 0.5 < float(np.median(net.junction_crossing_s)) < 10.0
    assert not net.junction_crossing_s.flags.writeable
    # They are static attributes: a net whose internal lanes are slower is another network.
    slower = tmp_path / "slower.net.xml"
    text = grid_net.read_text()
    internal = re.compile(r'(<lane id=":[^"]*"[^>]*speed=")([0-9.]+)(")')
    slower.write_text(internal.sub(lambda m: f"{m.group(1)}{float(m.group(2)) / 2:.2f}{m.group(3)}", text))
    other = RoadNetwork.from_net_xml(slower)
    assert other.fingerprint != net.fingerprint
    assert float(other.junction_crossing_s.sum()) > 1.9 * float(net.junction_crossing_s.sum())


def test_fingerprint_is_stable_and_sensitive(grid_net: Path, tmp_path: Path) -> None:
    a = RoadNetwork.from_net_xml(grid_net)
    b = RoadNetwork.from_net_xml(grid_net)
    assert a.fingerprint == b.fingerprint and len(a.fingerprint) == 64
    other = tmp_path / "other.net.xml"
    # Raise every non-internal speed limit: a static attribute the fingerprint covers.
    other.write_text(grid_net.read_text().replace('speed="13.89"', 'speed="20.00"'))
    assert RoadNetwork.from_net_xml(other).fingerprint != a.fingerprint


def test_snap_xy_returns_nearest_junction(grid_net: Path) -> None:
    net = RoadNetwork.from_net_xml(grid_net)
    target = net.junction("B1")
    x, y = net.junction_xy[target]
    idx, dist = net.snap_xy(x + 10.0, y - 5.0)
    assert idx == target
    assert dist == pytest.approx(math.hypot(10.0, 5.0))
    with pytest.raises(ValueError, match="not finite"):
        net.snap_xy(float("nan"), 0.0)


def test_unknown_junction_has_clear_message(grid_net: Path) -> None:
    net = RoadNetwork.from_net_xml(grid_net)
    with pytest.raises(UnknownJunctionError, match="unknown junction 'nope'"):
        net.junction("nope")


def test_lonlat_without_georeference_is_a_clear_error(grid_net: Path) -> None:
    net = RoadNetwork.from_net_xml(grid_net)
    assert not net.is_georeferenced
    with pytest.raises(NetworkError, match="no geo-reference"):
        net.snap_lonlat(6.09, 49.6)


def test_missing_and_corrupt_net_files(tmp_path: Path) -> None:
    with pytest.raises(NetworkError, match="does not exist"):
        RoadNetwork.from_net_xml(tmp_path / "absent.net.xml")
    corrupt = tmp_path / "corrupt.net.xml"
    corrupt.write_text("<net><edge id='a' from=")
    with pytest.raises(NetworkError, match="cannot read net file"):
        RoadNetwork.from_net_xml(corrupt)


def test_default_scenario_has_every_attribute_value(default_scenario_dir: Path) -> None:
    from simulator_bridge.scenario import Scenario

    net = Scenario.load(default_scenario_dir).network
    assert net.is_georeferenced
    assert set(np.unique(net.road_type)) == {ROAD_STRAIGHT, ROAD_CURVED}
    assert set(np.unique(net.complexity)) == {JUNCTION_SIMPLE, JUNCTION_COMPLEX}
    assert {1, 2, 3} <= set(int(v) for v in np.unique(net.lanes))
    # lon/lat round trip lands on the same junction.
    lon, lat = net.xy_to_lonlat(*net.junction_xy[7])
    idx, dist = net.snap_lonlat(float(lon), float(lat))
    assert idx == 7 and dist < 0.01


def test_lonlat_the_projection_cannot_place_is_a_route_query_error(default_scenario_dir: Path) -> None:
    from simulator_bridge.scenario import Scenario

    net = Scenario.load(default_scenario_dir).network
    # Valid WGS84, but far outside the net's UTM zone: pyproj answers (inf, inf) without raising.
    assert not np.isfinite(net.lonlat_to_xy(99.0, 0.0)[0])
    for snap in (net.snap_lonlat, net.lonlat_point_to_xy):
        with pytest.raises(RouteQueryError, match="too far from this network"):
            snap(99.0, 0.0)
        with pytest.raises(RouteQueryError, match="not a valid lon/lat pair"):
            snap(200.0, 0.0)
    with pytest.raises(RouteQueryError, match="not finite"):
        net.snap_xy(math.inf, math.inf)


# ---- allowed turns --------------------------------------------------------------------------


def sumo_transitions(net_file: Path) -> set[tuple[str, str]]:
    """Edge-to-edge transitions in the net's own <connection> list, read by sumolib (internal edges left out)."""
    import sumolib

    return {
        (c.attr_from, c.to)
        for c in sumolib.xml.parse_fast(str(net_file), "connection", ["from", "to"])
        if not c.attr_from.startswith(":") and not c.to.startswith(":")
    }


def transitions(net: RoadNetwork) -> set[tuple[str, str]]:
    return {(net.edge_ids[a], net.edge_ids[b]) for a, b in zip(net.conn_from.tolist(), net.conn_to.tolist())}


@pytest.fixture(scope="module")
def restricted_grid_net(grid_net: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The grid with the left turn A0A1 → A1B1 deleted by a connection file, as an OSM restriction would."""
    work = tmp_path_factory.mktemp("restricted")
    connections = work / "delete.con.xml"
    connections.write_text('<connections>\n    <delete from="A0A1" to="A1B1"/>\n</connections>\n')
    out = work / "restricted.net.xml"
    subprocess.run(
        [str(NETGENERATE.with_name("netconvert")), "-s", str(grid_net), "--connection-files", str(connections),
         "--no-warnings", "-o", str(out)],
        check=True, capture_output=True,
    )  # fmt: skip
    return out


def test_connections_are_the_nets_own(grid_net: Path) -> None:
    net = RoadNetwork.from_net_xml(grid_net)
    assert transitions(net) == sumo_transitions(grid_net)
    assert net.conn_indptr.dtype == np.int32 and net.conn_to.dtype == np.int32
    assert net.conn_indptr.shape == (net.num_edges + 1,) and net.num_connections == net.conn_to.size
    # --no-turnarounds: no transition goes straight back, and every transition meets at a junction.
    np.testing.assert_array_equal(net.edge_to[net.conn_from], net.edge_from[net.conn_to])
    assert not np.any(net.edge_to[net.conn_to] == net.edge_from[net.conn_from])
    a0a1 = net.edge_index["A0A1"]
    # A0A1 ends at A1 on the grid's left side: straight on to A1A2 or right to A1B1 (A1A0 is the U-turn).
    assert [net.edge_ids[b] for b in net.successors(a0a1)] == sorted(["A1A2", "A1B1"])
    assert net.allows_turn(a0a1, net.edge_index["A1B1"]) and not net.allows_turn(a0a1, net.edge_index["A1A0"])
    onward = np.array([net.edge_index[e] for e in ("A1A2", "A1A0", "A0B0")])
    np.testing.assert_array_equal(net.turns_allowed(np.full(3, a0a1), onward), [True, False, False])


def test_deleted_connection_is_a_forbidden_turn(grid_net: Path, restricted_grid_net: Path) -> None:
    full = RoadNetwork.from_net_xml(grid_net)
    restricted = RoadNetwork.from_net_xml(restricted_grid_net)
    assert transitions(restricted) == sumo_transitions(restricted_grid_net)
    assert transitions(full) - transitions(restricted) == {("A0A1", "A1B1")}
    assert transitions(restricted) <= transitions(full)
    assert not restricted.allows_turn(restricted.edge_index["A0A1"], restricted.edge_index["A1B1"])
    # Same roads, different turns: a different network.
    assert restricted.edge_ids == full.edge_ids and restricted.fingerprint != full.fingerprint


def tiny_network(**connections: np.ndarray) -> RoadNetwork:
    """A ⇄ B → C, with B → C → B's loop closed by CB: edges AB, BA, BC, CB."""
    edges = [("AB", 0, 1), ("BA", 1, 0), ("BC", 1, 2), ("CB", 2, 1)]
    xy = np.array([[0.0, 0.0], [100.0, 0.0], [200.0, 0.0]])
    e = len(edges)
    return RoadNetwork(
        junction_ids=("A", "B", "C"),
        junction_xy=xy,
        roundabout_junction=np.zeros(3, dtype=bool),
        edge_ids=tuple(row[0] for row in edges),
        edge_from=np.array([row[1] for row in edges], dtype=np.int32),
        edge_to=np.array([row[2] for row in edges], dtype=np.int32),
        lanes=np.ones(e, dtype=np.int16),
        length=np.full(e, 100.0),
        speed_limit=np.full(e, 10.0),
        road_type=np.zeros(e, dtype=np.int8),
        complexity=np.zeros(e, dtype=np.int8),
        signalised=np.zeros(e, dtype=bool),
        tls_id=("",) * e,
        tls_link_index=np.full(e, -1, dtype=np.int32),
        edge_shapes=tuple(xy[[row[1], row[2]]] for row in edges),
        **connections,
    )


def test_hand_built_network_defaults_to_every_turn_but_u_turns() -> None:
    net = tiny_network()
    AB, BA, BC, CB = range(4)
    # AB ends at B: BA goes back to A (U-turn), BC is allowed. BA ends at A: only AB leaves A, a
    # U-turn. BC ends at C: only CB, a U-turn. CB ends at B: BA allowed, BC is the U-turn.
    np.testing.assert_array_equal(net.conn_indptr, [0, 1, 1, 1, 2])
    np.testing.assert_array_equal(net.conn_to, [BC, BA])
    assert net.successors(AB).tolist() == [BC] and net.successors(BA).tolist() == []
    assert net.allows_turn(CB, BA) and not net.allows_turn(CB, BC)
    assert not net.conn_to.flags.writeable


def test_with_connections_replaces_the_turns_and_the_fingerprint() -> None:
    net = tiny_network()
    AB, BA, BC, CB = range(4)
    u_turns = net.with_connections([(CB, BC), (AB, BA), (AB, BC), (AB, BC)])  # duplicates merge
    np.testing.assert_array_equal(u_turns.conn_indptr, [0, 2, 2, 2, 3])
    np.testing.assert_array_equal(u_turns.conn_to, [BA, BC, BC])
    assert u_turns.fingerprint != net.fingerprint
    assert tiny_network().fingerprint == net.fingerprint
    assert net.with_connections([]).num_connections == 0


def test_bad_connections_are_clear_errors() -> None:
    AB, BA, BC, CB = range(4)
    with pytest.raises(NetworkError, match="do not meet"):
        tiny_network().with_connections([(AB, CB)])
    with pytest.raises(NetworkError, match="outside"):
        tiny_network().with_connections([(AB, 7)])
    with pytest.raises(NetworkError, match="both conn_indptr and conn_to"):
        tiny_network(conn_indptr=np.zeros(5, dtype=np.int32))
    with pytest.raises(NetworkError, match="sorted and unique"):
        tiny_network(conn_indptr=np.array([0, 2, 2, 2, 2]), conn_to=np.array([BC, BA]))
    with pytest.raises(NetworkError, match="non-decreasing offsets"):
        tiny_network(conn_indptr=np.array([0, 1, 1]), conn_to=np.array([BC]))
