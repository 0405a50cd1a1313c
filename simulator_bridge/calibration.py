"""SUMO's side of a scenario's demand: the trip and vehicle-type files, duarouter, and the measuring runs.

The build calibrates each period's insertion rate on these runs (``simulator_bridge.scenario``);
the formulas they feed and the statistics they report are in ``simulator_bridge.demand``.

``measure_occupancy`` runs the period through libsumo for its warm-up plus a short window and
reports the running vehicles, the mean and 90th-percentile edge occupancy, the share of edges in
high traffic (occupancy >= models.preferences.TRAFFIC_HIGH_OCCUPANCY), the mean speed ratio,
queues at signals and roundabout entries, arrivals and SUMO's teleports. libsumo allows one
simulation per process, so the run happens in a child process and the caller's own simulation,
if any, is left alone.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from models.errors import ScenarioError
from models.network import RoadNetwork
from simulator_bridge.demand import DemandConfig, LustProfile, Trips, mean_speed_ratio, occupancy_stats, queue_stats, running_growth

SUMO_BIN_DIR = Path(sys.executable).parent


# ---- files ---------------------------------------------------------------------------------


def _fmt(value: object) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def write_vtypes(path: Path, profile: LustProfile) -> None:
    """The LuST passenger mix as a vTypeDistribution, loadable as an additional or a route file.

    The root is ``routes`` (as in LuST's own vtypes.add.xml): SUMO accepts that root in both roles
    without a warning, so callers may pass the file with ``--additional-files`` or ``-r``.
    """
    root = ET.Element("routes")
    dist = ET.SubElement(root, "vTypeDistribution", id=profile.vtype_distribution_id)
    for vtype in profile.vehicle_types:
        ET.SubElement(dist, "vType", {k: _fmt(v) for k, v in vtype.items()})
    ET.indent(root)
    ET.ElementTree(root).write(path, encoding="UTF-8", xml_declaration=True)


def write_trips(path: Path, trips: Trips, network: RoadNetwork, period: str, vtype: str) -> None:
    root = ET.Element("routes")
    for i, (t, o, d) in enumerate(zip(trips.depart, trips.origin, trips.destination)):
        ET.SubElement(
            root,
            "trip",
            id=f"{period}.{i}",
            type=vtype,
            depart=f"{t:.2f}",
            departLane="best",
            departSpeed="max",
            **{"from": network.edge_ids[o], "to": network.edge_ids[d]},
        )
    ET.indent(root)
    ET.ElementTree(root).write(path, encoding="UTF-8", xml_declaration=True)


def run_tool(args: list[str], what: str) -> subprocess.CompletedProcess:
    """Run a SUMO tool; a failure becomes a ScenarioError quoting the tool's first error line."""
    proc = subprocess.run(args, capture_output=True, text=True)
    if proc.returncode != 0:
        lines = (proc.stderr + proc.stdout).splitlines()
        errors = [ln.strip() for ln in lines if ln.strip().startswith("Error")] or [ln.strip() for ln in lines if ln.strip()]
        detail = errors[0] if errors else f"exit status {proc.returncode}"
        raise ScenarioError(f"{what} failed: {detail}")
    return proc


def route_trips(net_file: Path, trips_file: Path, vtypes_file: Path, routes_file: Path, seed: int) -> int:
    """Route trips with duarouter on free-flow times; returns how many got a route."""
    with tempfile.TemporaryDirectory(dir=routes_file.parent) as tmp:
        run_tool(
            [
                str(SUMO_BIN_DIR / "duarouter"),
                "-n", str(net_file),
                "--route-files", str(trips_file),
                "--additional-files", str(vtypes_file),
                "-o", str(routes_file),
                # The types already live in the vtypes file; writing them again would clash in SUMO.
                "--vtype-output", os.path.join(tmp, "vtypes.xml"),
                "--alternatives-output", os.path.join(tmp, "routes.alt.xml"),
                "--ignore-errors",
                "--no-step-log",
                "--no-warnings",
                "--seed", str(seed),
            ],
            "duarouter",
        )
    return sum(1 for _, el in ET.iterparse(routes_file) if el.tag == "vehicle")


# ---- measurement ---------------------------------------------------------------------------

_CHILD = (
    "import json, sys\n"
    "from simulator_bridge.calibration import measure_in_this_process\n"
    "print(json.dumps(measure_in_this_process(**json.loads(sys.argv[1]))))\n"
)


def measure_occupancy(
    net_file: Path, demand_files: list[Path], begin_s: float, reference_s: float, config: DemandConfig, seed: int
) -> dict[str, object]:
    """Run the period in a child libsumo process and return its occupancy statistics."""
    args = {
        "net_file": str(net_file),
        "demand_files": [str(p) for p in demand_files],
        "begin_s": begin_s,
        "reference_s": reference_s,
        "window_s": config.measure_window_s,
        "sample_every_s": config.sample_every_s,
        "time_to_teleport_s": config.time_to_teleport_s,
        "seed": seed,
    }
    return _run_sumo_child(_CHILD, args, "occupancy measurement")


def _run_sumo_child(script: str, args: dict[str, object], what: str) -> dict[str, object]:
    """Run ``script`` in a child Python (libsumo allows one simulation per process) and return the
    JSON it prints last; ScenarioError with SUMO's last error line when it fails."""
    proc = subprocess.run([sys.executable, "-c", script, json.dumps(args)], capture_output=True, text=True)
    if proc.returncode != 0:
        tail = [ln for ln in proc.stderr.splitlines() if ln.strip()][-1:] or [f"exit status {proc.returncode}"]
        raise ScenarioError(f"{what} in SUMO failed: {tail[0]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def roundabout_entries(network: RoadNetwork) -> np.ndarray:
    """Edge indices that lead from outside a roundabout onto its ring."""
    ring = network.roundabout_junction
    return np.flatnonzero(ring[network.edge_to] & ~ring[network.edge_from])


def measure_in_this_process(
    net_file: str,
    demand_files: list[str],
    begin_s: float,
    reference_s: float,
    window_s: float,
    sample_every_s: float,
    time_to_teleport_s: float,
    seed: int,
) -> dict[str, object]:
    """Simulate from begin to reference + window with libsumo in *this* process and sample occupancy.

    Occupancy of an edge is libsumo's ``edge.getLastStepOccupancy``: the vehicles' lengths (without
    their min gaps; checked against libsumo) over the edge's lane length, capped at 1. Besides the
    occupancy statistics it reports the vehicle-weighted speed ratio, queues (halting vehicles) on
    signal approaches and roundabout entries, SUMO's teleports over the whole run, vehicles that
    arrived in the window and those still waiting to be inserted at its end: a gridlocked network
    shows as few arrivals, a growing insertion backlog and teleports.
    """
    import libsumo

    network = RoadNetwork.from_net_xml(net_file)
    edge_ids = network.edge_ids
    groups = {"signal_approaches": np.flatnonzero(network.signalised), "roundabout_entries": roundabout_entries(network)}
    vtypes, routes = demand_files[0], demand_files[1:]
    libsumo.start(
        [
            "sumo",
            "-n", net_file,
            "--additional-files", vtypes,
            "-r", ",".join(routes),
            "--begin", str(begin_s),
            "--end", str(reference_s + window_s),
            "--seed", str(seed),
            "--time-to-teleport", str(time_to_teleport_s),
            "--no-step-log", "true",
            "--no-warnings", "true",
        ]
    )
    try:
        samples: list[np.ndarray] = []
        halting: list[np.ndarray] = []
        speed_ratios: list[float] = []
        running: list[int] = []
        teleports = 0
        arrived_in_window = 0
        next_sample = reference_s
        t = begin_s
        while t < reference_s + window_s - 1e-9:
            libsumo.simulationStep()
            t = libsumo.simulation.getTime()
            teleports += libsumo.simulation.getStartingTeleportNumber()
            if t > reference_s:
                arrived_in_window += libsumo.simulation.getArrivedNumber()
            if t >= next_sample - 1e-9:
                # SUMO does not cap occupancy: a 5 m car on a 0.5 m edge left by junction joining
                # reads 10. Covered length cannot exceed the edge, so cap at 1.
                occupancy = np.array([libsumo.edge.getLastStepOccupancy(e) for e in edge_ids])
                samples.append(np.clip(occupancy, 0.0, 1.0))
                halting.append(np.array([libsumo.edge.getLastStepHaltingNumber(e) for e in edge_ids], dtype=np.float64))
                counts = np.array([libsumo.edge.getLastStepVehicleNumber(e) for e in edge_ids], dtype=np.float64)
                speeds = np.array([libsumo.edge.getLastStepMeanSpeed(e) for e in edge_ids])
                speed_ratios.append(mean_speed_ratio(counts, speeds, network.speed_limit))
                running.append(libsumo.vehicle.getIDCount())
                next_sample += sample_every_s
        occupancy_samples, halting_samples = np.stack(samples), np.stack(halting)
        stats = occupancy_stats(occupancy_samples)
        return {
            **stats,
            "mean_speed_ratio": float(np.nanmean(speed_ratios)) if np.isfinite(speed_ratios).any() else float("nan"),
            "queues": {
                name: queue_stats(halting_samples[:, edges], occupancy_samples[:, edges]) for name, edges in groups.items()
            },
            "running_at_reference": running[0],
            "running_at_end": running[-1],
            "mean_running_in_window": float(np.mean(running)),
            "teleports": teleports,
            "arrived_in_window": arrived_in_window,
            "waiting_to_insert_at_end": len(libsumo.simulation.getPendingVehicles()),
            "samples": len(samples),
            "window_s": [reference_s, reference_s + window_s],
        }
    finally:
        libsumo.close()


_FULL_PERIOD_CHILD = (
    "import json, sys\n"
    "from simulator_bridge.calibration import full_period_in_this_process\n"
    "print(json.dumps(full_period_in_this_process(**json.loads(sys.argv[1]))))\n"
)


def measure_full_period(
    net_file: Path, demand_files: list[Path], begin_s: float, reference_s: float, end_s: float, config: DemandConfig, seed: int
) -> dict[str, object]:
    """Simulate the whole period in a child libsumo process: does the load plateau or keep growing?

    The calibration window is short, so a queue that grows all hour passes it unseen; this run
    reports the running vehicles every ``checkpoint_s`` from the reference time to the end,
    their growth, the most vehicles waiting to be inserted and SUMO's teleports.
    """
    args = {
        "net_file": str(net_file),
        "demand_files": [str(p) for p in demand_files],
        "begin_s": begin_s,
        "reference_s": reference_s,
        "end_s": end_s,
        "checkpoint_s": config.measure_window_s,
        "time_to_teleport_s": config.time_to_teleport_s,
        "seed": seed,
    }
    return _run_sumo_child(_FULL_PERIOD_CHILD, args, "full-period simulation")


def full_period_in_this_process(
    net_file: str,
    demand_files: list[str],
    begin_s: float,
    reference_s: float,
    end_s: float,
    checkpoint_s: float,
    time_to_teleport_s: float,
    seed: int,
) -> dict[str, object]:
    """The full-period run of ``measure_full_period`` with libsumo in *this* process."""
    import libsumo

    vtypes, routes = demand_files[0], demand_files[1:]
    libsumo.start(
        [
            "sumo", "-n", net_file, "--additional-files", vtypes, "-r", ",".join(routes),
            "--begin", str(begin_s), "--end", str(end_s), "--seed", str(seed),
            "--time-to-teleport", str(time_to_teleport_s), "--no-step-log", "true", "--no-warnings", "true",
        ]
    )
    try:
        checkpoints: list[dict[str, float]] = []
        teleports = 0
        arrived = 0
        most_waiting = 0
        next_checkpoint = reference_s
        t = begin_s
        while t < end_s - 1e-9:
            libsumo.simulationStep()
            t = libsumo.simulation.getTime()
            teleports += libsumo.simulation.getStartingTeleportNumber()
            if t > reference_s:
                arrived += libsumo.simulation.getArrivedNumber()
                most_waiting = max(most_waiting, len(libsumo.simulation.getPendingVehicles()))
            if t >= next_checkpoint - 1e-9 or t >= end_s - 1e-9:
                checkpoints.append({"time": t, "running": libsumo.vehicle.getIDCount(), "waiting_to_insert": len(libsumo.simulation.getPendingVehicles())})
                next_checkpoint += checkpoint_s
        start, last = checkpoints[0]["running"], checkpoints[-1]["running"]
        return {
            "window_s": [reference_s, end_s],
            "checkpoints": checkpoints,
            "running_at_reference": start,
            "running_at_end": last,
            "running_growth": running_growth(start, last) if start > 0 else float("inf"),
            "max_waiting_to_insert": most_waiting,
            "teleports": teleports,
            "arrived_after_reference": arrived,
        }
    finally:
        libsumo.close()
