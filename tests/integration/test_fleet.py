"""SUMO vehicles driven by the real service: uvicorn in a subprocess, a real redis-server.

This test process runs the one libsumo simulation of the default scenario and is the bridge too
(``Fleet`` publishes a snapshot to the service's Redis state namespace every simulated second).
Each fleet vehicle gets its route from ``POST /v1/routes``, drives exactly that route in SUMO and
streams telemetry over the WebSocket. One vehicle is made to miss a turn; the service must notice
the deviation, push a re-plan that starts on the edge the vehicle is on, and the vehicle must
drive it to its destination.

Helpers here (``serving_env``, ``bundles_for``, ``bridge_tick``) are shared with
``test_redis_restart.py``.
"""

from __future__ import annotations

import uuid
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import httpx
import libsumo
import numpy as np
import pytest
import torch

from models.bundle import BundleManifest, TrainingSummary, save_bundle
from models.features import EDGE_FEATURES, NODE_FEATURES, feature_spec
from models.network import RoadNetwork
from models.qnet import QNetConfig, RouteQNetwork
from models.rewards import RewardWeights
from simulator_bridge.fleet import Fleet, ServiceProcess, edge_node_env
from simulator_bridge.redis_client import connect
from simulator_bridge.scenario import Scenario
from simulator_bridge.simulation import Simulation
from simulator_bridge.state_bus import RedisStateBus
from tests.metrics_text import metric_sample

REPO = Path(__file__).resolve().parents[2]
SHIPPED_BUNDLES = REPO / "bundles" / "default"
VEHICLE_KEY = "fleet-vehicle-key-0123456789"
#: One key per driver: a route for a driver needs a key bound to that driver.
DRIVER_KEYS = {f"driver-{n}": f"fleet-driver-{n}-key-0123456789" for n in range(3)} | {"alice": "fleet-alice-key-0123456789"}
OPERATOR_KEY = "fleet-operator-key-0123456789"
OPERATOR = {"X-API-Key": OPERATOR_KEY}
# The architecture simulator_bridge/training.py trains by default (bench/planner.py uses it too).
TRAINING_ARCHITECTURE = QNetConfig(node_features=len(NODE_FEATURES), edge_features=len(EDGE_FEATURES), hidden_size=32, head_hidden=32)
#: Simulated seconds the fleet may take to bring every vehicle home (routes are 1-3 km).
MAX_TRIP_S = 900.0


def bundle_bytes(network: RoadNetwork, tmp: Path, *, bundle_id: str = "generic", kind: str = "generic", attribute_vector: dict[str, str] | None = None) -> bytes:
    """An untrained bundle of the training architecture for this network (save_bundle's checks)."""
    manifest = BundleManifest(
        format_version=1,
        id=bundle_id,
        version=1,
        kind=kind,  # type: ignore[arg-type]
        attribute_vector=attribute_vector,
        priorities=("road_type",) if attribute_vector else (),
        reward_weights=(RewardWeights.GENERIC if kind == "generic" else RewardWeights.PREFERENCE).to_dict(),
        k=4,
        architecture=TRAINING_ARCHITECTURE.to_dict(),
        feature_spec=feature_spec(),
        network_fingerprint=network.fingerprint,
        training=TrainingSummary(episodes=0, best_eval_reward=0.0, seed=0, date=datetime(2026, 1, 1, tzinfo=timezone.utc)),
    )
    torch.manual_seed(0)
    return save_bundle(tmp / f"{bundle_id}.bundle", manifest, RouteQNetwork(TRAINING_ARCHITECTURE).state_dict()).read_bytes()


def bundles_for(network: RoadNetwork, tmp: Path) -> Path:
    """The shipped bundles when they exist for this network, else a folder with an untrained generic one."""
    shipped = sorted(SHIPPED_BUNDLES.glob("*.bundle"))
    if shipped:
        return SHIPPED_BUNDLES
    folder = tmp / "bundles"
    folder.mkdir()
    (folder / "generic.bundle").write_bytes(bundle_bytes(network, tmp))
    return folder


def serving_env(scenario_dir: Path, bundles_dir: Path, redis_url: str, namespace: str, **extra: str) -> dict[str, str]:
    """Environment of an edge-node ``edgeroute serve`` on this test's Redis and keys."""
    return edge_node_env(
        scenario_dir, bundles_dir, redis_url, namespace, operator_key=OPERATOR_KEY,
        vehicle_key=",".join([VEHICLE_KEY, *(f"{key}={driver}" for driver, key in DRIVER_KEYS.items())]), **extra
    )


def bridge_tick(fleet: Fleet) -> None:
    """One simulated second published to the bus (the service is ready only on fresh state)."""
    fleet.step()


def far_apart_pairs(network: RoadNetwork, count: int) -> list[tuple[str, str]]:
    """``count`` junction pairs, the farthest apart first, each source used once; every junction
    has roads in and out, so the pair has a route both ways."""
    has_out = np.bincount(network.edge_from, minlength=network.num_junctions) > 0
    has_in = np.bincount(network.edge_to, minlength=network.num_junctions) > 0
    usable = np.flatnonzero(has_out & has_in)
    xy = network.junction_xy[usable]
    distance = np.hypot(*(xy[:, None, :] - xy[None, :, :]).transpose(2, 0, 1))
    pairs: list[tuple[str, str]] = []
    used: set[int] = set()
    for flat in np.argsort(-distance, axis=None):
        a, b = (int(usable[i]) for i in np.unravel_index(flat, distance.shape))
        if a in used or b in used:
            continue
        pairs.append((network.junction_ids[a], network.junction_ids[b]))
        used |= {a, b}
        if len(pairs) == count:
            break
    return pairs


@pytest.mark.sumo
@pytest.mark.redis
def test_fleet_drives_service_routes_and_applies_the_deviation_replan(default_scenario_dir: Path, redis_url: str, tmp_path: Path) -> None:
    scenario = Scenario.load(default_scenario_dir)
    network = scenario.network
    namespace = f"fleet-{uuid.uuid4().hex[:8]}"
    bus = RedisStateBus(connect(redis_url), namespace=namespace)
    try:
        drive_the_fleet(default_scenario_dir, network, bus, redis_url, namespace, tmp_path)
    finally:
        bus.client.close()


def drive_the_fleet(default_scenario_dir: Path, network: RoadNetwork, bus: RedisStateBus, redis_url: str, namespace: str, tmp_path: Path) -> None:
    scenario = Scenario.load(default_scenario_dir)
    # ETA re-plans are pushed whenever a snapshot makes a route look slow; they are tested in
    # tests/service. Off here, the only re-plan is the one this test causes.
    env = serving_env(default_scenario_dir, bundles_for(network, tmp_path), redis_url, namespace, EDGEROUTE_REPLAN_ETA_MARGIN="10")
    with Simulation(scenario, "afternoon") as simulation, ServiceProcess(env) as service, Fleet(simulation, service.url, VEHICLE_KEY, bus=bus, sync_state=True) as fleet:
        service.start(ready_timeout_s=30.0, on_wait=lambda: bridge_tick(fleet))
        for _ in range(3):
            fleet.step()  # snapshots the node may not have read yet when the first route is asked for
        for n, (source, destination) in enumerate(far_apart_pairs(network, 3)):
            fleet.add(f"car-{n}", source, destination, driver_id=f"driver-{n}", api_key=DRIVER_KEYS[f"driver-{n}"])
        for vehicle in fleet.vehicles.values():
            snapshot = vehicle.initial["snapshot"]
            assert snapshot["stale"] is False and snapshot["seq"] > 0  # planned on the bridge's live state
            # sync_state: planned on the last snapshot the fleet published, however busy the machine.
            assert snapshot["seq"] == fleet.last_seq
            assert vehicle.initial["route"]["edges"][0] in network.edge_index
        wrong: dict[str, Any] = {}

        def miss_a_turn(fleet: Fleet) -> None:
            car = fleet.vehicles["car-0"]
            if wrong or not car.departed or car.arrived or libsumo.vehicle.getRouteIndex("car-0") < 1:
                return
            detour = fleet.take_wrong_turn("car-0")
            if detour is not None:
                wrong.update(edge=detour, route=tuple(libsumo.vehicle.getRoute("car-0")), plan_id=car.plan_id)

        all_arrived = fleet.run(MAX_TRIP_S, on_step=miss_a_turn)

        assert wrong, "car-0 never had a junction where it could leave its route"
        assert all_arrived, {v.vehicle_id: (v.departed, v.arrived, v.route[-1:]) for v in fleet.vehicles.values()}
        assert set(simulation.arrivals) == set(fleet.vehicles)
        assert fleet.publish_failures == 0 and fleet.published > 0

        car = fleet.vehicles["car-0"]
        deviation = [p for p in car.plans if p["reason"] == "deviation"]
        assert len(deviation) == 1, [(p["plan_id"], p["reason"]) for p in car.plans]
        plan = deviation[0]
        edges = plan["route"]["route"]["edges"]
        assert plan["vehicle_id"] == "car-0" and plan["plan_id"] > wrong["plan_id"]
        assert wrong["edge"] not in car.initial["route"]["edges"]
        # The re-plan starts on the off-route edge the vehicle reported, and the fleet drove it.
        applied = [a for a in car.applied if a.plan_id == plan["plan_id"]]
        assert len(applied) == 1 and applied[0].reason == "deviation"
        assert edges[0] == applied[0].edge and applied[0].edge in wrong["route"] and applied[0].edge not in car.initial["route"]["edges"]
        assert applied[0].sumo_route == tuple(edges)
        assert car.route == edges
        off_route = [a for a in car.acks if not a["on_route"]]
        assert len(off_route) == 1 and off_route[0]["replanned"] and off_route[0]["reason"] == "deviation"
        assert off_route[0]["plan_id"] == plan["plan_id"] and off_route[0]["edge"] == edges[0]

        for vehicle in fleet.vehicles.values():
            assert vehicle.errors == [] and vehicle.rejected == [], (vehicle.vehicle_id, vehicle.errors, vehicle.rejected)
            assert vehicle.telemetry_sent > 10
            # Every route the vehicle drove ends where it was asked to go.
            assert network.junction_ids[int(network.edge_to[network.edge_index[vehicle.route[-1]]])] == vehicle.destination
            if vehicle.vehicle_id != "car-0":
                assert vehicle.plans == [] and all(a["on_route"] for a in vehicle.acks)
                assert vehicle.route == vehicle.initial["route"]["edges"]

        with httpx.Client(base_url=service.url, timeout=10) as client:
            trip = client.get("/v1/vehicles/car-0/trip", headers={"X-API-Key": DRIVER_KEYS["driver-0"]}).json()
            assert trip["plan_id"] == plan["plan_id"] and trip["reason"] == "deviation" and trip["edges"] == edges
            metrics = client.get("/metrics").text
        assert metric_sample(metrics, "edgeroute_replans_total", reason="deviation") == 1
