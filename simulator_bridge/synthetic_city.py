"""The default scenario: a small city generated here by code (no download).

It is georeferenced around Luxembourg City so lon/lat snapping works. Its layout is chosen so that
every value of every preference attribute occurs: 1, 2 and 3-lane roads, straight and curved roads
(curved ones carry explicit arc shapes), simple junctions and complex ones (a roundabout and 5-leg
junctions), and signalised crossings that queue at peak times.
"""

from __future__ import annotations

import math
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

from models.errors import ScenarioError
from models.network import RoadNetwork
from simulator_bridge import calibration
from simulator_bridge.demand import DemandConfig
from simulator_bridge.scenario import NET_FILE, Scenario, finish_build, is_strongly_connected, jsonable, netconvert, staging


@dataclass(frozen=True)
class DefaultLayout:
    """Geometry of the generated default city: a street grid with arterials, a roundabout and diagonals."""

    origin_lon: float = 6.09
    """Longitude of the grid's south-west corner (Luxembourg City)."""
    origin_lat: float = 49.60
    """Latitude of the grid's south-west corner."""
    columns: int = 7
    """Grid junctions west to east."""
    rows: int = 6
    """Grid junctions south to north."""
    spacing_x_m: float = 220.0
    """Distance between grid columns."""
    spacing_y_m: float = 200.0
    """Distance between grid rows."""
    avenue_row: int = 2
    """Row of the 3-lane, 60 km/h avenue that continues out of the area to the west and east."""
    boulevard_row: int = 4
    """Row of a 2-lane, 50 km/h boulevard."""
    boulevard_column: int = 2
    """Column of the 2-lane, 50 km/h boulevard that continues out of the area to the south and north."""
    roundabout_at: tuple[int, int] = (4, 3)
    """Grid position replaced by a four-arm roundabout."""
    roundabout_radius_m: float = 35.0
    """Radius of the roundabout's ring."""
    diagonals: tuple[tuple[tuple[int, int], tuple[int, int]], ...] = (((0, 3), (1, 4)), ((5, 4), (6, 5)))
    """Curved diagonal roads across a block; each gives its end junctions a fifth leg (complex)."""
    signals: tuple[tuple[int, int], ...] = ((0, 2), (1, 2), (2, 2), (3, 2), (4, 2), (5, 2), (6, 2), (2, 1), (2, 3), (2, 4))
    """Grid junctions controlled by traffic lights: the crossings of the avenue and boulevards.

    Every crossing of the 3-lane avenue is signalised: at a priority junction its peak traffic
    leaves no gaps for the side streets, whose queues then grow for the whole peak hour."""
    min_green_s: float = 15.0
    """Shortest green phase after retiming (``green_splits``); the rest of the cycle's green time
    goes to the phases in proportion to the lanes they serve."""
    stub_length_m: float = 250.0
    """Length of the roads that lead out of the area (traffic enters and leaves through them)."""
    bulge: float = 0.15
    """Curved roads bow sideways by this fraction of their chord (62 degrees of heading change)."""

    def grid_id(self, i: int, j: int) -> str:
        return f"J{i}_{j}"


_EARTH_RADIUS_M = 6_371_008.8


def _lonlat(layout: DefaultLayout, x: float, y: float) -> tuple[float, float]:
    """Local metres east/north of the layout's origin to lon/lat (equirectangular, fine at 2 km)."""
    lat0 = math.radians(layout.origin_lat)
    return (
        layout.origin_lon + math.degrees(x / (_EARTH_RADIUS_M * math.cos(lat0))),
        layout.origin_lat + math.degrees(y / _EARTH_RADIUS_M),
    )


def _arc(a: tuple[float, float], b: tuple[float, float], bulge: float, points: int = 9) -> list[tuple[float, float]]:
    """A parabolic bow from a to b, offset to the left of a->b by bulge x chord at the middle."""
    ax, ay = a
    bx, by = b
    dx, dy = bx - ax, by - ay
    nx, ny = -dy, dx  # left normal, length = chord
    out = []
    for k in range(points):
        s = k / (points - 1)
        h = 4.0 * bulge * s * (1.0 - s)
        out.append((ax + s * dx + h * nx, ay + s * dy + h * ny))
    return out


@dataclass
class PlainNetwork:
    """Plain-XML content of a generated network: nodes in local metres, edges, one roundabout."""

    nodes: dict[str, tuple[float, float, str]] = field(default_factory=dict)  # id -> x, y, type
    edges: list[dict[str, object]] = field(default_factory=list)
    roundabout: tuple[list[str], list[str]] = field(default_factory=lambda: ([], []))


def default_plain_network(layout: DefaultLayout = DefaultLayout()) -> PlainNetwork:
    """Nodes and edges of the default city, in local metres (converted to lon/lat when written)."""
    plain = PlainNetwork()
    sx, sy = layout.spacing_x_m, layout.spacing_y_m
    ri, rj = layout.roundabout_at
    signals = set(layout.signals)
    for i in range(layout.columns):
        for j in range(layout.rows):
            if (i, j) != (ri, rj):
                kind = "traffic_light" if (i, j) in signals else "priority"
                plain.nodes[layout.grid_id(i, j)] = (i * sx, j * sy, kind)

    # The roundabout: four ring junctions replacing one grid junction, driven anticlockwise.
    cx, cy, r = ri * sx, rj * sy, layout.roundabout_radius_m
    ring = {"E": 0.0, "N": 90.0, "W": 180.0, "S": 270.0}
    for name, angle in ring.items():
        plain.nodes[f"RA_{name}"] = (cx + r * math.cos(math.radians(angle)), cy + r * math.sin(math.radians(angle)), "priority")

    last_col, last_row = layout.columns - 1, layout.rows - 1
    stubs = {
        "OUT_W": ((-layout.stub_length_m, layout.avenue_row * sy), layout.grid_id(0, layout.avenue_row)),
        "OUT_E": ((last_col * sx + layout.stub_length_m, layout.avenue_row * sy), layout.grid_id(last_col, layout.avenue_row)),
        "OUT_S": ((layout.boulevard_column * sx, -layout.stub_length_m), layout.grid_id(layout.boulevard_column, 0)),
        "OUT_N": ((layout.boulevard_column * sx, last_row * sy + layout.stub_length_m), layout.grid_id(layout.boulevard_column, last_row)),
    }
    for name, ((x, y), _) in stubs.items():
        plain.nodes[name] = (x, y, "priority")

    def road_class(lanes: int, outer: bool) -> tuple[int, float]:
        if lanes == 3:
            return 3, 16.67
        if lanes == 2:
            return 2, 13.89
        return 1, 13.89 if outer else 8.33

    def add_two_way(a: str, b: str, lanes: int, speed: float, bulge: float = 0.0) -> None:
        pa, pb = plain.nodes[a][:2], plain.nodes[b][:2]
        shape = _arc(pa, pb, bulge) if bulge else None
        for frm, to, pts in ((a, b, shape), (b, a, shape[::-1] if shape else None)):
            edge: dict[str, object] = {"id": f"{frm}to{to}", "from": frm, "to": to, "numLanes": lanes, "speed": speed, "priority": lanes}
            if pts:
                edge["shape"] = pts
            plain.edges.append(edge)

    replaced = {  # grid neighbour of the roundabout -> ring junction it connects to
        (ri - 1, rj): "RA_W", (ri + 1, rj): "RA_E", (ri, rj - 1): "RA_S", (ri, rj + 1): "RA_N",
    }

    def endpoint(i: int, j: int, other: tuple[int, int]) -> str:
        return replaced[other] if (i, j) == (ri, rj) else layout.grid_id(i, j)

    for j in range(layout.rows):
        for i in range(last_col):
            lanes = 3 if j == layout.avenue_row else 2 if j == layout.boulevard_row else 1
            lanes, speed = road_class(lanes, j in (0, last_row))
            a, b = endpoint(i, j, (i + 1, j)), endpoint(i + 1, j, (i, j))
            # The northern edge of town follows a hillside: its roads bow north.
            add_two_way(a, b, lanes, speed, layout.bulge if j == last_row else 0.0)
    for i in range(layout.columns):
        for j in range(last_row):
            lanes, speed = road_class(2 if i == layout.boulevard_column else 1, i in (0, last_col))
            a, b = endpoint(i, j, (i, j + 1)), endpoint(i, j + 1, (i, j))
            # The western edge follows a river: its roads bow west (left of a northbound chord).
            add_two_way(a, b, lanes, speed, layout.bulge if i == 0 else 0.0)
    for (i1, j1), (i2, j2) in layout.diagonals:
        add_two_way(layout.grid_id(i1, j1), layout.grid_id(i2, j2), 1, 8.33, layout.bulge)
    for name, (_, grid) in stubs.items():
        lanes = 3 if name in ("OUT_W", "OUT_E") else 2
        lanes, speed = road_class(lanes, True)
        add_two_way(name, grid, lanes, speed)

    order = ["RA_E", "RA_N", "RA_W", "RA_S"]
    ring_edges = []
    for k, frm in enumerate(order):
        to = order[(k + 1) % 4]
        a0 = math.radians(90.0 * k)
        pts = [(cx + r * math.cos(a0 + s * math.pi / 2 / 6), cy + r * math.sin(a0 + s * math.pi / 2 / 6)) for s in range(7)]
        edge_id = f"{frm}to{to}"
        plain.edges.append({"id": edge_id, "from": frm, "to": to, "numLanes": 1, "speed": 8.33, "priority": 2, "shape": pts})
        ring_edges.append(edge_id)
    plain.roundabout = (order, ring_edges)
    return plain


def write_plain_xml(plain: PlainNetwork, layout: DefaultLayout, nodes_file: Path, edges_file: Path) -> None:
    """Plain-XML nodes and edges with lon/lat coordinates (netconvert projects them with --proj.utm)."""

    def geo(x: float, y: float) -> str:
        lon, lat = _lonlat(layout, x, y)
        return f"{lon:.8f},{lat:.8f}"

    nodes = ET.Element("nodes")
    for node_id, (x, y, kind) in sorted(plain.nodes.items()):
        lon, lat = geo(x, y).split(",")
        ET.SubElement(nodes, "node", id=node_id, x=lon, y=lat, type=kind)
    edges = ET.Element("edges")
    for e in plain.edges:
        attrs = {k: str(v) for k, v in e.items() if k != "shape"}
        if "shape" in e:
            attrs["shape"] = " ".join(geo(x, y) for x, y in e["shape"])  # type: ignore[union-attr]
        ET.SubElement(edges, "edge", attrs)
    ring_nodes, ring_edges = plain.roundabout
    ET.SubElement(edges, "roundabout", nodes=" ".join(ring_nodes), edges=" ".join(ring_edges))
    for root, path in ((nodes, nodes_file), (edges, edges_file)):
        ET.indent(root)
        ET.ElementTree(root).write(path, encoding="UTF-8", xml_declaration=True)


def green_splits(weights: list[float], green_total_s: float, min_green_s: float) -> list[float]:
    """Green seconds per phase: each gets ``min_green_s`` plus a share of the remaining green time
    proportional to its weight; they sum to ``green_total_s``.

    netconvert splits a static cycle evenly between its phases, so a 1-lane side street gets as
    much green as a 3-lane avenue and the avenue's queue grows all peak long.
    """
    if not weights or any(w <= 0 for w in weights):
        raise ValueError("green_splits needs at least one phase and positive weights")
    spare = green_total_s - min_green_s * len(weights)
    if spare < 0:
        raise ValueError(f"{len(weights)} phases of at least {min_green_s:g} s do not fit in {green_total_s:g} s of green")
    total_weight = float(sum(weights))
    return [min_green_s + spare * w / total_weight for w in weights]


def signal_retiming(net_file: Path, min_green_s: float) -> ET.Element:
    """Static programs of ``net_file`` with green time split by ``green_splits``, as a tllogic file.

    A phase's weight is the lane count of the widest road that has green in it; yellow and
    all-red phases keep their durations, so the cycle length stays netconvert's.
    """
    root = ET.parse(net_file).getroot()
    lanes_of_edge = {e.get("id"): len(e.findall("lane")) for e in root.iter("edge") if e.get("function") != "internal"}
    link_edge: dict[tuple[str, int], str] = {}
    for conn in root.iter("connection"):
        if conn.get("tl") is not None:
            link_edge[(str(conn.get("tl")), int(str(conn.get("linkIndex"))))] = str(conn.get("from"))
    out = ET.Element("tlLogics")
    for logic in root.iter("tlLogic"):
        tls = str(logic.get("id"))
        phases = logic.findall("phase")
        green = [k for k, ph in enumerate(phases) if "y" not in ph.get("state", "").lower() and any(c in "Gg" for c in ph.get("state", ""))]
        weights = [
            float(max(lanes_of_edge[link_edge[(tls, i)]] for i, c in enumerate(str(phases[k].get("state"))) if c in "Gg"))
            for k in green
        ]
        splits = green_splits(weights, sum(float(str(phases[k].get("duration"))) for k in green), min_green_s)
        new_logic = ET.SubElement(out, "tlLogic", {k: str(v) for k, v in logic.attrib.items()})
        for k, ph in enumerate(phases):
            attrs = {a: str(v) for a, v in ph.attrib.items()}
            if k in green:
                attrs["duration"] = f"{splits[green.index(k)]:.0f}"
            ET.SubElement(new_logic, "phase", attrs)
    return out


def build_default_scenario(out: str | Path, *, seed: int = 0, config: DemandConfig = DemandConfig()) -> Scenario:
    """Generate the default city, convert it with netconvert, add demand; returns the loaded scenario."""
    started = time.monotonic()
    layout = DefaultLayout()
    out = Path(out)
    with staging(out) as work:
        nodes_file, edges_file = work / "default.nod.xml", work / "default.edg.xml"
        write_plain_xml(default_plain_network(layout), layout, nodes_file, edges_file)
        options = ["--proj.utm", "--no-turnarounds.except-deadend", "--tls.default-type", "static", "--no-warnings"]
        calibration.run_tool(
            [netconvert(), "--node-files", str(nodes_file), "--edge-files", str(edges_file), *options, "-o", str(work / NET_FILE)],
            "netconvert (default network)",
        )
        nodes_file.unlink()
        edges_file.unlink()
        tll_file, first_net = work / "default.tll.xml", work / "untimed.net.xml"
        (work / NET_FILE).rename(first_net)
        tll = signal_retiming(first_net, layout.min_green_s)
        ET.indent(tll)
        ET.ElementTree(tll).write(tll_file, encoding="UTF-8", xml_declaration=True)
        calibration.run_tool(
            [netconvert(), "-s", str(first_net), "--tllogic-files", str(tll_file), "--no-warnings", "-o", str(work / NET_FILE)],
            "netconvert (retiming the default network's signals)",
        )
        first_net.unlink()
        tll_file.unlink()
        network = RoadNetwork.from_net_xml(work / NET_FILE)
        if not is_strongly_connected(network):
            raise ScenarioError("the generated default network is not strongly connected; the layout in DefaultLayout is broken")
        build = {
            "source": "default",
            "seed": seed,
            "netconvert_options": options,
            "signal_retiming": f"green_splits, min green {layout.min_green_s:g} s, via netconvert --tllogic-files",
            "layout": jsonable(layout.__dict__),
        }
        finish_build(work, network, build, seed, config, started)
    return Scenario.load(out)
