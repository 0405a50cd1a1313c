"""Scenarios from OpenStreetMap: an extract converted with the LuST options, optionally cropped to
a lon/lat box, reduced to its largest strongly connected part.
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path

import numpy as np

from models.errors import NetworkError, ScenarioError
from models.network import RoadNetwork
from simulator_bridge import calibration
from simulator_bridge.demand import DemandConfig
from simulator_bridge.scenario import (
    NET_FILE,
    Scenario,
    finish_build,
    is_strongly_connected,
    largest_strong_component,
    netconvert,
    staging,
)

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
    with staging(out) as work:
        full = work / "imported.net.xml"
        calibration.run_tool(
            [netconvert(), "--osm-files", str(osm), *OSM_NETCONVERT_OPTIONS, "--no-warnings", "-o", str(full)],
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
            calibration.run_tool([netconvert(), "-s", str(current), "--keep-edges.input-file", str(keep_file), "--no-warnings", "-o", str(pruned)],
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
        finish_build(work, network, build, seed, config, started)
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
        calibration.run_tool(
            [netconvert(), "-s", str(full), "--keep-edges.in-boundary", box, "--keep-edges.components", "1", "--no-warnings", "-o", str(cropped)],
            "netconvert crop",
        )
        cropped_network = RoadNetwork.from_net_xml(cropped)
    except (ScenarioError, NetworkError) as exc:
        raise ScenarioError(f"bbox {lon1},{lat1},{lon2},{lat2} contains no usable roads of {osm.name} ({exc})") from None
    if cropped_network.num_junctions < 2:
        raise ScenarioError(f"bbox {lon1},{lat1},{lon2},{lat2} contains no usable roads of {osm.name}")
    return cropped, [x1, y1, x2, y2]
