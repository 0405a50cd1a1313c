"""Small hand-built networks shared by tests in several packages."""

from __future__ import annotations

import numpy as np

from models.network import RoadNetwork, classify_road_type

UTM32 = "+proj=utm +zone=32 +ellps=WGS84 +datum=WGS84 +units=m +no_defs"


def two_edge_network(georeferenced: bool = False) -> RoadNetwork:
    """Two consecutive straight edges along y=0 (e1: 0-200 m, e2: 200-400 m), optionally in UTM 32."""
    junctions = np.array([[0.0, 0.0], [200.0, 0.0], [400.0, 0.0]])
    shapes = (junctions[[0, 1]], junctions[[1, 2]])
    return RoadNetwork(
        junction_ids=("J0", "J1", "J2"),
        junction_xy=junctions,
        roundabout_junction=np.zeros(3, bool),
        edge_ids=("e1", "e2"),
        edge_from=np.array([0, 1], np.int32),
        edge_to=np.array([1, 2], np.int32),
        lanes=np.array([1, 2], np.int16),
        length=np.array([200.0, 200.0]),
        speed_limit=np.array([13.89, 13.89]),
        road_type=np.array([classify_road_type(s) for s in shapes], np.int8),
        complexity=np.zeros(2, np.int8),
        signalised=np.zeros(2, bool),
        tls_id=("", ""),
        tls_link_index=np.full(2, -1, np.int32),
        edge_shapes=shapes,
        proj_parameter=UTM32 if georeferenced else "!",
        net_offset=(-290000.0, -5500000.0) if georeferenced else (0.0, 0.0),
    )
