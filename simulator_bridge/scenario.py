"""Scenario folders: a SUMO network, per-period background demand, and scenario.json.

A scenario folder holds ``network.net.xml``, ``vtypes.add.xml`` (LuST's vehicle mix), one
``<period>.rou.xml`` per period and ``scenario.json`` (counts, build options, fingerprint, demand
and measured occupancy per period). Builders write everything into a hidden temporary folder
next to the target and rename it into place at the end, so a failed build leaves nothing behind.

Two builders:

* ``build_default_scenario``: a small city generated here by code (no download), georeferenced
  around Luxembourg City so lon/lat snapping works. Its layout is chosen so that every value of
  every preference attribute occurs: 1, 2 and 3-lane roads, straight and curved roads (curved ones
  carry explicit arc shapes), simple junctions and complex ones (a roundabout and 5-leg junctions),
  and signalised crossings that queue at peak times.
* ``build_osm_scenario``: an OpenStreetMap extract converted with the LuST options, optionally
  cropped to a lon/lat box, reduced to its largest strongly connected part.
"""

from __future__ import annotations

import contextlib
import dataclasses
import difflib
import json
import logging
import math
import os
import shutil
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Iterator

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from models.errors import NetworkError, ScenarioError
from models.network import RoadNetwork
from simulator_bridge import demand
from simulator_bridge.demand import DemandConfig

PERIODS: dict[str, float] = {"morning": 8 * 3600.0, "afternoon": 13 * 3600.0, "evening": 18 * 3600.0}

SCENARIO_FORMAT = 1
NET_FILE = "network.net.xml"
VTYPES_FILE = "vtypes.add.xml"
META_FILE = "scenario.json"

# The LuST README's conversion: guess signals and roundabouts, join clustered junctions.
OSM_NETCONVERT_OPTIONS: tuple[str, ...] = (
    "--geometry.remove",
    "--roundabouts.guess",
    "--ramps.guess",
    "--junctions.join",
    "--tls.guess-signals",
    "--tls.discard-simple",
    "--tls.join",
    "--no-turnarounds",
    "--keep-edges.by-vclass", "passenger",
)

log = logging.getLogger("edgeroute.scenario")


class Scenario:
    """A built scenario folder: its network file, demand files and metadata."""

    def __init__(self, root: Path, meta: dict, net_file: Path) -> None:
        self.root = root
        self.meta = meta
        self.net_file = net_file

    @classmethod
    def load(cls, root: str | Path) -> "Scenario":
        root = Path(root)
        hint = f"build one with `edgeroute scenario build --default --out {root}`"
        if not root.is_dir():
            raise ScenarioError(f"scenario folder {root} does not exist; {hint}")
        meta_path = root / META_FILE
        if not meta_path.is_file():
            raise ScenarioError(f"{root} is not a scenario folder: it has no {META_FILE}; {hint}")
        try:
            meta = json.loads(meta_path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ScenarioError(f"{meta_path} is corrupt ({exc}); rebuild the scenario") from None
        if not isinstance(meta, dict) or not isinstance(meta.get("periods"), dict) or "net_file" not in meta:
            raise ScenarioError(f"{meta_path} lacks 'net_file' or 'periods'; rebuild the scenario")
        net_file = root / str(meta["net_file"])
        if not net_file.is_file():
            raise ScenarioError(f"scenario {root} has no network file {net_file.name}; rebuild the scenario")
        return cls(root, meta, net_file)

    @cached_property
    def network(self) -> RoadNetwork:
        return RoadNetwork.from_net_xml(self.net_file)

    def _period(self, period: str) -> dict:
        periods = self.meta["periods"]
        if period not in periods:
            close = difflib.get_close_matches(period, list(periods), n=1)
            guess = f" (did you mean {close[0]!r}?)" if close else ""
            raise ScenarioError(f"unknown period {period!r}{guess}; valid periods: {', '.join(periods)}")
        return periods[period]

    def demand_files(self, period: str) -> list[Path]:
        """Files SUMO loads for the period, vehicle types first (as additional or route files)."""
        files = [self.root / name for name in self._period(period)["files"]]
        missing = [p.name for p in files if not p.is_file()]
        if missing:
            raise ScenarioError(f"scenario {self.root} lacks demand file(s) {', '.join(missing)}; rebuild the scenario")
        return files

    def begin_time(self, period: str) -> float:
        """Simulation start: the warm-up begins this many seconds of day before the reference time."""
        return float(self._period(period)["begin"])

    def end_time(self, period: str) -> float:
        return float(self._period(period)["end"])

    def reference_time(self, period: str) -> float:
        return float(self._period(period)["reference"])

    @property
    def fingerprint(self) -> str:
        return str(self.meta.get("fingerprint", ""))


# ---- staging: build in a temp folder, rename at the end ----------------------------------


@contextlib.contextmanager
def _staging(out: Path) -> Iterator[Path]:
    """A fresh temporary folder next to ``out``; on success it replaces ``out``, on failure it vanishes."""
    out = Path(os.path.abspath(out))
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not (out / META_FILE).is_file())):
        raise ScenarioError(f"{out} exists and is not a scenario folder; choose another --out or remove it")
    created: list[Path] = []
    parent = out.parent
    while not parent.exists():
        created.append(parent)
        parent = parent.parent
    out.parent.mkdir(parents=True, exist_ok=True)
    work = out.parent / f".{out.name}.building-{os.getpid()}"
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir()
    try:
        yield work
        if out.exists():
            old = out.parent / f".{out.name}.old-{os.getpid()}"
            out.rename(old)
            work.rename(out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            work.rename(out)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        for folder in created:
            with contextlib.suppress(OSError):
                folder.rmdir()
        raise


# ---- connectivity --------------------------------------------------------------------------


def largest_strong_component(network: RoadNetwork) -> np.ndarray:
    """Boolean mask over edges: both ends lie in the largest strongly connected set of junctions."""
    n = network.num_junctions
    graph = sp.csr_matrix((np.ones(network.num_edges), (network.edge_from, network.edge_to)), shape=(n, n))
    _, labels = connected_components(graph, directed=True, connection="strong")
    biggest = np.bincount(labels).argmax()
    return (labels[network.edge_from] == biggest) & (labels[network.edge_to] == biggest)


def is_strongly_connected(network: RoadNetwork) -> bool:
    n = network.num_junctions
    graph = sp.csr_matrix((np.ones(network.num_edges), (network.edge_from, network.edge_to)), shape=(n, n))
    count, _ = connected_components(graph, directed=True, connection="strong")
    return count == 1


# ---- the default network -------------------------------------------------------------------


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


def _netconvert() -> str:
    return str(demand.SUMO_BIN_DIR / "netconvert")


def build_default_scenario(out: str | Path, *, seed: int = 0, config: DemandConfig = DemandConfig()) -> Scenario:
    """Generate the default city, convert it with netconvert, add demand; returns the loaded scenario."""
    started = time.monotonic()
    layout = DefaultLayout()
    out = Path(out)
    with _staging(out) as work:
        nodes_file, edges_file = work / "default.nod.xml", work / "default.edg.xml"
        write_plain_xml(default_plain_network(layout), layout, nodes_file, edges_file)
        options = ["--proj.utm", "--no-turnarounds.except-deadend", "--tls.default-type", "static", "--no-warnings"]
        demand.run_tool(
            [_netconvert(), "--node-files", str(nodes_file), "--edge-files", str(edges_file), *options, "-o", str(work / NET_FILE)],
            "netconvert (default network)",
        )
        nodes_file.unlink()
        edges_file.unlink()
        tll_file, first_net = work / "default.tll.xml", work / "untimed.net.xml"
        (work / NET_FILE).rename(first_net)
        tll = signal_retiming(first_net, layout.min_green_s)
        ET.indent(tll)
        ET.ElementTree(tll).write(tll_file, encoding="UTF-8", xml_declaration=True)
        demand.run_tool(
            [_netconvert(), "-s", str(first_net), "--tllogic-files", str(tll_file), "--no-warnings", "-o", str(work / NET_FILE)],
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
            "layout": _jsonable(layout.__dict__),
        }
        _finish(work, network, build, seed, config, started)
    return Scenario.load(out)


# ---- OSM import ----------------------------------------------------------------------------


def parse_bbox(text: str) -> tuple[float, float, float, float]:
    """'lon1,lat1,lon2,lat2' to floats; ScenarioError saying what is wrong otherwise."""
    parts = [p.strip() for p in text.split(",")]
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        values = ()
    if len(values) != 4:
        raise ScenarioError(f"--bbox {text!r} must be four numbers lon1,lat1,lon2,lat2 (e.g. 6.08684,49.59742,6.09880,49.60582)")
    return values  # type: ignore[return-value]


def _check_bbox(bbox: tuple[float, float, float, float]) -> None:
    lon1, lat1, lon2, lat2 = bbox
    if not all(math.isfinite(v) for v in bbox):
        raise ScenarioError(f"bbox {bbox} has a non-finite value")
    if not (-180 <= lon1 < lon2 <= 180 and -90 <= lat1 < lat2 <= 90):
        raise ScenarioError(f"bbox {lon1},{lat1},{lon2},{lat2} must be lon1,lat1,lon2,lat2 with lon1 < lon2 and lat1 < lat2 (WGS84 degrees)")


def build_osm_scenario(
    osm: str | Path,
    bbox: tuple[float, float, float, float] | None,
    out: str | Path,
    *,
    seed: int = 0,
    config: DemandConfig = DemandConfig(),
) -> Scenario:
    """Import an OSM extract, crop it to ``bbox`` (lon1,lat1,lon2,lat2; None keeps the whole map),
    keep the largest strongly connected part, add demand; returns the loaded scenario."""
    started = time.monotonic()
    if bbox is None and config.urban_density_factor == DemandConfig().urban_density_factor:
        # The whole map is LuST's own network: its day curve applies as published (demand.py).
        config = dataclasses.replace(config, urban_density_factor=1.0)
    osm = Path(osm)
    if not osm.is_file():
        raise ScenarioError(f"OSM file {osm} does not exist")
    if bbox is not None:
        bbox = tuple(float(v) for v in bbox)  # type: ignore[assignment]
        _check_bbox(bbox)  # type: ignore[arg-type]
    out = Path(out)
    with _staging(out) as work:
        full = work / "imported.net.xml"
        demand.run_tool(
            [_netconvert(), "--osm-files", str(osm), *OSM_NETCONVERT_OPTIONS, "--no-warnings", "-o", str(full)],
            f"netconvert import of {osm}",
        )
        try:
            network = RoadNetwork.from_net_xml(full)
        except NetworkError as exc:
            raise ScenarioError(f"{osm} gives no usable road network: {exc}") from None
        build: dict[str, object] = {
            "source": "osm",
            "osm": str(osm.resolve()),
            "bbox": list(bbox) if bbox else None,
            "seed": seed,
            "netconvert_options": list(OSM_NETCONVERT_OPTIONS),
        }
        current = full
        if bbox is not None:
            current, box_xy = _crop(full, network, bbox, work, osm)
            build["bbox_xy"] = box_xy
            network = RoadNetwork.from_net_xml(current)
        keep = largest_strong_component(network)
        build["edges_removed_for_strong_connectivity"] = int((~keep).sum())
        if not keep.all():
            keep_file = work / "keep-edges.txt"
            keep_file.write_text("\n".join(eid for eid, k in zip(network.edge_ids, keep) if k) + "\n")
            pruned = work / "strong.net.xml"
            demand.run_tool([_netconvert(), "-s", str(current), "--keep-edges.input-file", str(keep_file), "--no-warnings", "-o", str(pruned)],
                            "netconvert (keeping the largest strongly connected part)")
            keep_file.unlink()
            current.unlink()
            current = pruned
            network = RoadNetwork.from_net_xml(current)
            if not is_strongly_connected(network):
                raise ScenarioError(f"could not reduce {osm} to a strongly connected network")
        if full.exists() and full != current:
            full.unlink()
        current.rename(work / NET_FILE)
        network = RoadNetwork.from_net_xml(work / NET_FILE)
        _finish(work, network, build, seed, config, started)
    return Scenario.load(out)


def _crop(full: Path, network: RoadNetwork, bbox: tuple[float, float, float, float], work: Path, osm: Path) -> tuple[Path, list[float]]:
    """Cut the imported net to the box; ScenarioError when no road lies in it."""
    lon1, lat1, lon2, lat2 = bbox
    xs, ys = network.lonlat_to_xy(np.array([lon1, lon2]), np.array([lat1, lat2]))
    x1, x2, y1, y2 = float(xs[0]), float(xs[1]), float(ys[0]), float(ys[1])
    points = np.concatenate([network.junction_xy, *network.edge_shapes])
    inside = (points[:, 0] >= x1) & (points[:, 0] <= x2) & (points[:, 1] >= y1) & (points[:, 1] <= y2)
    if not inside.any():
        (mx1, my1), (mx2, my2) = network.junction_xy.min(axis=0), network.junction_xy.max(axis=0)
        lo_lon, lo_lat = network.xy_to_lonlat(mx1, my1)
        hi_lon, hi_lat = network.xy_to_lonlat(mx2, my2)
        raise ScenarioError(
            f"bbox {lon1},{lat1},{lon2},{lat2} contains no roads of {osm.name}; "
            f"its roads span lon {float(lo_lon):.5f}..{float(hi_lon):.5f}, lat {float(lo_lat):.5f}..{float(hi_lat):.5f}"
        )
    cropped = work / "cropped.net.xml"
    box = f"{x1:.2f},{y1:.2f},{x2:.2f},{y2:.2f}"
    try:
        demand.run_tool(
            [_netconvert(), "-s", str(full), "--keep-edges.in-boundary", box, "--keep-edges.components", "1", "--no-warnings", "-o", str(cropped)],
            "netconvert crop",
        )
        cropped_network = RoadNetwork.from_net_xml(cropped)
    except (ScenarioError, NetworkError) as exc:
        raise ScenarioError(f"bbox {lon1},{lat1},{lon2},{lat2} contains no usable roads of {osm.name} ({exc})") from None
    if cropped_network.num_junctions < 2:
        raise ScenarioError(f"bbox {lon1},{lat1},{lon2},{lat2} contains no usable roads of {osm.name}")
    return cropped, [x1, y1, x2, y2]


# ---- demand and metadata -------------------------------------------------------------------


def _jsonable(value: object) -> object:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value


def _finish(work: Path, network: RoadNetwork, build: dict, seed: int, config: DemandConfig, started: float) -> None:
    """Write vehicle types, per-period routes, measure occupancy, and write scenario.json."""
    profile = demand.load_lust_profile()
    demand.write_vtypes(work / VTYPES_FILE, profile)
    lane_length = float((network.length * network.lanes).sum())
    periods: dict[str, dict] = {}
    delay_factor = config.trip_delay_factor
    for index, (period, reference) in enumerate(PERIODS.items()):
        periods[period] = _build_period(work, network, period, index, reference, lane_length, profile, config, seed, delay_factor)
        # Queues lengthen trips well beyond free flow; the next period's first guess starts from
        # the delay this one measured, which saves calibration runs (each is a SUMO run).
        info = periods[period]["demand"]
        delay_factor = delay_factor * info["mean_trip_duration_s"] / info["first_trip_duration_estimate_s"]
    meta = {
        "format": SCENARIO_FORMAT,
        "net_file": NET_FILE,
        "fingerprint": network.fingerprint,
        "counts": network.summary(),
        "strongly_connected": is_strongly_connected(network),
        "lane_length_m": round(lane_length, 1),
        "demand_scale": lane_length / profile.full_map_lane_length_m * config.urban_density_factor,
        "urban_density_factor": config.urban_density_factor,
        "build": {**build, "demand_config": demand.config_dict(config)},
        "periods": periods,
        "occupancy_definition": (
            "libsumo edge.getLastStepOccupancy (vehicle lengths, without min gaps, over lane length; "
            "a fraction, capped at 1), sampled every "
            f"{config.sample_every_s:g} s for {config.measure_window_s:g} s after the reference time; "
            "mean and percentiles pooled over all (sample, edge) values; high_share: share of those values "
            f">= {demand.TRAFFIC_HIGH_OCCUPANCY:g} (high traffic), edges_ever_high: share of edges reaching it in "
            "some sample; mean_speed_ratio: vehicle-weighted edge mean speed over speed limit; teleports: SUMO's, "
            "from the warm-up's start to the window's end. full_period: one run of the chosen demand from the "
            "warm-up's start to the period's end; running vehicles every measure_window_s from the reference time, "
            "running_growth = running at the end / at the reference - 1 (a sustainable load stays small), the most "
            "vehicles waiting to be inserted after the reference time, teleports over the whole run"
        ),
        "build_seconds": round(time.monotonic() - started, 1),
    }
    (work / META_FILE).write_text(json.dumps(meta, indent=2) + "\n")


#: A calibrated period whose load misses its target by more than this is reported (a warning in
#: the build and in scenario.json).
CALIBRATION_MISS_WARN = 0.10


def calibration_miss(measured_running: float, target_running: float) -> str | None:
    """A one-line warning when the calibrated load misses its target by more than 10 %, else None."""
    if not target_running > 0:
        return None
    miss = measured_running / target_running - 1.0
    if abs(miss) <= CALIBRATION_MISS_WARN + 1e-9:  # 10 % itself is within
        return None
    return (
        f"calibrated demand misses its target by {miss:+.0%}: {measured_running:.0f} vehicles running on average in the "
        f"measuring window against {target_running:.0f} wanted; results on this period run {'lighter' if miss < 0 else 'heavier'} "
        "than the reference load (more calibration rounds or another seed may close the gap)"
    )


def _build_period(
    work: Path,
    network: RoadNetwork,
    period: str,
    index: int,
    reference: float,
    lane_length: float,
    profile: demand.LustProfile,
    config: DemandConfig,
    seed: int,
    trip_delay_factor: float,
) -> dict:
    """Trips, routes and measured occupancy of one period, its insertion rate calibrated to the target load.

    ``trip_delay_factor`` sets the first guess of the mean trip duration (free-flow time times it).
    """
    net_file = work / NET_FILE
    files = [VTYPES_FILE, f"{period}.rou.xml"]
    begin, end = reference - config.warmup_s, reference + config.duration_s
    window = np.arange(reference, reference + config.measure_window_s, config.sample_every_s)
    target_in_window = float(demand.target_running(window, lane_length, profile, config.urban_density_factor).mean())

    def attempt(attempt_index: int, mean_trip_s: float | None) -> tuple[demand.Trips, int, dict]:
        # The same random stream every attempt, so attempts differ by their rate and little else.
        rng = np.random.default_rng([seed, index])
        trips = demand.generate_trips(network, reference, config, profile, rng, mean_trip_s, trip_delay_factor)
        trips_file = work / f"{period}.trips.xml"
        routes_file = work / f"{period}.attempt{attempt_index}.rou.xml"
        demand.write_trips(trips_file, trips, network, period, profile.vtype_distribution_id)
        routed = demand.route_trips(net_file, trips_file, work / VTYPES_FILE, routes_file, seed)
        trips_file.unlink()
        occupancy = demand.measure_occupancy(net_file, [work / VTYPES_FILE, routes_file], begin, reference, config, seed)
        return trips, routed, occupancy

    attempts: list[tuple[demand.Trips, int, dict]] = []
    history: list[tuple[float, float]] = []
    mean_trip_s: float | None = None
    for attempt_index in range(max(1, config.calibration_rounds)):
        trips, routed, occupancy = attempt(attempt_index, mean_trip_s)
        attempts.append((trips, routed, occupancy))
        history.append((trips.mean_trip_s, occupancy["mean_running_in_window"]))
        if abs(history[-1][1] / target_in_window - 1.0) <= config.calibration_tolerance:
            break
        mean_trip_s = demand.next_trip_duration(history, target_in_window)
    best = min(range(len(attempts)), key=lambda k: abs(history[k][1] / target_in_window - 1.0))
    trips, routed, occupancy = attempts[best]
    (work / f"{period}.attempt{best}.rou.xml").rename(work / files[1])
    for k in range(len(attempts)):
        (work / f"{period}.attempt{k}.rou.xml").unlink(missing_ok=True)
    full_period = demand.measure_full_period(net_file, [work / VTYPES_FILE, work / files[1]], begin, reference, end, config, seed)
    first_estimate_s = history[0][0]
    target_at_reference = float(demand.target_running(reference, lane_length, profile, config.urban_density_factor))
    miss = calibration_miss(history[best][1], target_in_window)
    if miss is not None:
        log.warning("%s: %s", period, miss)
    return {
        "reference": reference,
        "begin": begin,
        "end": end,
        "files": files,
        "demand": {
            "trips_generated": int(trips.depart.size),
            "trips_routed": routed,
            "running_full_map_at_reference": float(
                demand.running_vehicles_at(reference, profile.curve_seconds, profile.curve_running)
            ),
            "target_running_at_reference": round(target_at_reference, 1),
            "target_running_in_window": round(target_in_window, 1),
            "first_trip_duration_estimate_s": round(first_estimate_s, 1),
            "calibration_runs": [{"mean_trip_duration_s": round(d, 1), "mean_running_in_window": round(m, 1)} for d, m in history],
            "mean_trip_duration_s": round(trips.mean_trip_s, 1),
            "insertion_rate_at_reference_per_s": round(float(demand.insertion_rate(target_at_reference, trips.mean_trip_s)), 4),
            "calibration_miss": round(history[best][1] / target_in_window - 1.0, 3),
            "calibration_warning": miss,
        },
        "occupancy": occupancy,
        "full_period": full_period,
    }
