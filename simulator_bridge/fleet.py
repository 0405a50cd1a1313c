"""SUMO vehicles that drive against a running routing service, as real vehicles would.

Each ``FleetVehicle`` of a ``Fleet`` (a started ``Simulation`` and the service's address) asks for
a route (``POST /v1/routes``), enters libsumo on exactly that route, streams telemetry over
``WS /v1/vehicles/{id}/stream`` every simulated second on a road, and applies every plan the
service pushes (``vehicle.setRoute``). Vehicles and service run in lockstep: after each message the
fleet waits for the acknowledgement and any re-plan it announces, so every run sees the same
events. With a ``bus`` the fleet is the bridge too and publishes every step's snapshot (a failed
publish is counted, and the fleet drives on). ``ServiceProcess`` starts ``edgeroute serve`` on a
free loopback port and waits for ``/readyz``.
Design notes: docs/architecture.md#simulator-bridge-fleet
"""

from __future__ import annotations

import json
import math
import os
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Mapping
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import httpx
import libsumo
from websockets.exceptions import WebSocketException
from websockets.sync.client import ClientConnection, connect

from models.errors import EdgerouteError
from simulator_bridge.drivers import lateral_acceleration, time_headway
from simulator_bridge.errors import FleetError
from simulator_bridge.simulation import Simulation
from simulator_bridge.state_bus import StateBus

#: A wrong turn needs this much road before the junction, so SUMO can still change to a lane
#: that leads into the detour.
DETOUR_MIN_DISTANCE_M = 40.0
#: How far ahead a leader counts for the time headway (SUMO's own look-ahead default is 100 m).
HEADWAY_LOOKAHEAD_M = 100.0
#: The telemetry schema's bounds on lateral acceleration (m/s²) and time headway (s).
LATERAL_LIMIT_MPS2 = 50.0
HEADWAY_LIMIT_S = 1e4


@dataclass(frozen=True)
class AppliedPlan:
    """A pushed plan as the fleet put it into SUMO."""

    plan_id: int
    reason: str
    sim_time: float
    edge: str
    """The edge the vehicle was on when the plan was applied."""
    sumo_route: tuple[str, ...]
    """SUMO's route from the vehicle's edge on, right after ``setRoute``: what it now drives."""


@dataclass
class FleetVehicle:
    """One fleet vehicle: the trip the service planned, and everything the stream brought."""

    vehicle_id: str
    driver_id: str | None
    source: str
    destination: str
    route: list[str]
    """The edges of the plan being driven (the initial route, then each applied re-plan)."""
    plan_id: int
    """Plan id of ``route``; pushed plans with a larger id replace it."""
    initial: dict[str, Any]
    """The ``POST /v1/routes`` answer."""
    connection: ClientConnection | None = None
    plans: list[dict[str, Any]] = field(default_factory=list)
    """Every plan message received over the stream, in arrival order."""
    applied: list[AppliedPlan] = field(default_factory=list)
    rejected: list[tuple[int, str]] = field(default_factory=list)
    """(plan id, why) of pushed plans that could not be applied."""
    errors: list[dict[str, Any]] = field(default_factory=list)
    """Problems the service answered to telemetry (``{"type": "error"}`` messages)."""
    acks: list[dict[str, Any]] = field(default_factory=list)
    """The service's answer to each telemetry message."""
    departed: bool = False
    arrived: bool = False
    last_angle: float | None = None
    """SUMO heading (degrees) at ``last_angle_time``, sampled on internal junction lanes too."""
    last_angle_time: float | None = None
    last_edge: str | None = None
    """The edge of the last telemetry sent, and when (simulation time)."""
    last_report_time: float = -math.inf
    _pending: dict[str, Any] | None = field(default=None, repr=False)

    @property
    def telemetry_sent(self) -> int:
        return len(self.acks) + len(self.errors)

    def observe_heading(self, angle_deg: float, sim_time: float, speed_mps: float) -> float:
        """Record the heading at ``sim_time``; the lateral acceleration since the last one (m/s²).

        0 for the first heading (nothing to compare) and for a repeated time. The turn is divided
        by the time since the heading it is compared with, so a heading from before a junction,
        or from several steps ago, is not turned into one step's swerve.
        """
        before, then = self.last_angle, self.last_angle_time
        self.last_angle, self.last_angle_time = angle_deg, sim_time
        if before is None or then is None or not sim_time > then:
            return 0.0
        lateral = lateral_acceleration(speed_mps, before, angle_deg, sim_time - then)
        # The service accepts |a_lat| <= 50 m/s²; beyond that a sample is a glitch, not driving.
        return max(-LATERAL_LIMIT_MPS2, min(LATERAL_LIMIT_MPS2, lateral))


class Fleet:
    """SUMO vehicles driven by the routing service at ``base_url`` (module docstring).

    ``simulation`` must be started; the fleet steps it. ``api_key`` is a vehicle key.
    ``timeout_s`` bounds every HTTP call and every wait for a WebSocket message.
    """

    def __init__(
        self,
        simulation: Simulation,
        base_url: str,
        api_key: str,
        *,
        bus: StateBus | None = None,
        timeout_s: float = 10.0,
        telemetry_period_s: float = 0.0,
        apply_replans: bool = True,
        sync_state: bool = False,
    ) -> None:
        """``telemetry_period_s``: a vehicle reports when it enters an edge and then at most this
        often (0: every step). ``apply_replans``: False records pushed plans without driving them
        (a navigation app that plans once, at departure). ``sync_state`` (with a bus): before asking
        for a route, wait until the node has read the last snapshot published (its seq in
        ``/readyz``), so that a route is planned on the same state however loaded the machine is."""
        if not timeout_s > 0:
            raise ValueError(f"timeout_s must be positive, got {timeout_s}")
        if not telemetry_period_s >= 0:
            raise ValueError(f"telemetry_period_s must be >= 0, got {telemetry_period_s}")
        self.telemetry_period_s = float(telemetry_period_s)
        self.apply_replans = bool(apply_replans)
        self.sync_state = bool(sync_state)
        self.last_seq: int | None = None
        self.simulation = simulation
        self.base_url = base_url.rstrip("/")
        self.ws_url = "ws" + self.base_url.removeprefix("http")
        self.headers = {"X-API-Key": api_key}
        self.bus = bus
        self.timeout_s = float(timeout_s)
        self.http = httpx.Client(base_url=self.base_url, headers=self.headers, timeout=timeout_s)
        self.vehicles: dict[str, FleetVehicle] = {}
        self._streams = ExitStack()
        self.published = 0
        self.publish_failures = 0
        self.last_publish_error: str | None = None
        if bus is not None:
            # Resume after the seq already on the bus, as StatePublisher does, so readers that
            # outlived an earlier bridge do not discard this one's snapshots as old.
            try:
                previous = bus.latest()
            except EdgerouteError:
                previous = None
            if previous is not None and previous.seq >= simulation.next_seq:
                simulation.next_seq = previous.seq + 1

    # ---- vehicles ----------------------------------------------------------------------------

    def add(
        self,
        vehicle_id: str,
        source: str,
        destination: str,
        *,
        driver_id: str | None = None,
        api_key: str | None = None,
        type_id: str | None = None,
    ) -> FleetVehicle:
        """Ask the service for a route, open the vehicle's stream, and insert it into SUMO.

        ``api_key`` is the vehicle's own key (default: the fleet's). A driver's routes need a key
        bound to that driver: the service plans for no driver on an unbound key. ``type_id``: the
        SUMO vehicle type (default: the scenario's type distribution).
        """
        if vehicle_id in self.vehicles:
            raise FleetError(f"vehicle {vehicle_id!r} is already in the fleet; give each vehicle its own id")
        body: dict[str, Any] = {"source": source, "destination": destination, "vehicle_id": vehicle_id}
        if driver_id is not None:
            body["driver_id"] = driver_id
        headers = self.headers if api_key is None else {"X-API-Key": api_key}
        if self.sync_state:
            self.wait_for_node()
        try:
            response = self.http.post("/v1/routes", json=body, headers=headers)
        except httpx.TransportError as exc:
            raise FleetError(f"POST /v1/routes for {vehicle_id} failed: {type(exc).__name__}: {exc}; is the service running at {self.base_url}?") from exc
        if response.status_code != 200:
            raise FleetError(f"POST /v1/routes for {vehicle_id} answered {response.status_code}: {response.text[:300]}")
        answer = response.json()
        trip = answer.get("trip") or {}
        if not trip.get("registered"):
            raise FleetError(f"the service did not register {vehicle_id}'s trip ({answer.get('degraded')}); re-plans need it")
        vehicle = FleetVehicle(
            vehicle_id=vehicle_id,
            driver_id=driver_id,
            source=source,
            destination=destination,
            route=list(answer["route"]["edges"]),
            plan_id=int(trip["plan_id"]),
            initial=answer,
        )
        # Stream first, so that no plan pushed after the insertion can be missed.
        try:
            vehicle.connection = self._streams.enter_context(
                connect(f"{self.ws_url}/v1/vehicles/{vehicle_id}/stream", additional_headers=headers, open_timeout=self.timeout_s)
            )
        except (OSError, WebSocketException) as exc:
            raise FleetError(f"vehicle {vehicle_id}: its stream did not open ({type(exc).__name__}: {exc})") from exc
        self.simulation.add_vehicle(vehicle_id, vehicle.route, type_id=type_id)
        self.vehicles[vehicle_id] = vehicle
        return vehicle

    def wait_for_node(self, first_poll_s: float = 0.002, max_poll_s: float = 0.05) -> None:
        """Block until the node's live state has reached the last snapshot this fleet published.

        Polls ``/readyz`` (its body carries the state's seq, also when it answers 503) with a
        growing interval, so the wait leaves the cores to the node. It holds for a node of one
        worker, as the closed loop runs: with several, the poll and the route may reach different ones.
        """
        if self.last_seq is None:
            return
        deadline = time.monotonic() + self.timeout_s
        poll_s, seen = first_poll_s, None
        while time.monotonic() < deadline:
            try:
                seen = int(self.http.get("/readyz").json()["state"]["seq"])
            except (httpx.TransportError, ValueError, KeyError, TypeError):
                seen = None  # the node is busy or restarting: try again until the deadline
            if seen is not None and seen >= self.last_seq:
                return
            time.sleep(poll_s)
            poll_s = min(poll_s * 2, max_poll_s)
        raise FleetError(f"the node is on snapshot {seen} after {self.timeout_s:g} s, but the fleet published {self.last_seq}; is it reading the bus?")

    @property
    def all_arrived(self) -> bool:
        return all(v.arrived for v in self.vehicles.values())

    # ---- stepping ----------------------------------------------------------------------------

    def step(self, seconds: float = 1.0) -> None:
        """Advance the simulation, publish its state (with a bus), then let every vehicle report."""
        self.simulation.step(seconds)
        if self.bus is not None:
            try:
                snapshot = self.simulation.read_snapshot()
                self.bus.publish(snapshot)
                self.published += 1
                self.last_seq = snapshot.seq
            except EdgerouteError as exc:
                self.publish_failures += 1
                self.last_publish_error = str(exc)
        running = set(libsumo.vehicle.getIDList())
        for vehicle in self.vehicles.values():
            if vehicle.arrived:
                continue
            if vehicle.vehicle_id in self.simulation.arrivals:
                vehicle.arrived = True
                self._close_stream(vehicle)
            elif vehicle.vehicle_id in running:
                vehicle.departed = True
                self._report(vehicle)

    def run(self, max_sim_s: float, *, on_step: Callable[["Fleet"], None] | None = None) -> bool:
        """Step until every vehicle arrived or ``max_sim_s`` simulated seconds passed; True when all arrived.

        ``on_step`` runs after each step (a test's hook to interfere with the traffic).
        """
        deadline = self.simulation.sim_time + max_sim_s
        while not self.all_arrived and self.simulation.sim_time < deadline and not self.simulation.finished:
            self.step()
            if on_step is not None:
                on_step(self)
        return self.all_arrived

    def _report(self, vehicle: FleetVehicle) -> None:
        vid = vehicle.vehicle_id
        self._drain(vehicle)
        edge = libsumo.vehicle.getRoadID(vid)
        speed = float(libsumo.vehicle.getSpeed(vid))
        # The heading is followed through junctions as well, so the first sample after one compares
        # with the last step inside it rather than with the edge before it.
        lateral = vehicle.observe_heading(float(libsumo.vehicle.getAngle(vid)), self.simulation.sim_time, speed)
        if edge.startswith(":"):
            return  # inside a junction: no edge to report, and SUMO takes new routes only on edges
        self._apply_pending(vehicle, edge)
        now = self.simulation.sim_time
        if edge == vehicle.last_edge and now - vehicle.last_report_time < self.telemetry_period_s:
            return
        vehicle.last_edge, vehicle.last_report_time = edge, now
        leader = libsumo.vehicle.getLeader(vid, HEADWAY_LOOKAHEAD_M)
        sample = {
            "edge": edge,
            "timestamp": self.simulation.sim_time,
            "speed": round(max(0.0, speed), 3),
            "longitudinal_acceleration": round(float(libsumo.vehicle.getAcceleration(vid)), 3),
            "lateral_acceleration": round(lateral, 3),
            "time_headway": telemetry_headway(leader[1] if leader and leader[0] else -1.0, speed),
        }
        ack = self._exchange(vehicle, sample)
        if ack is not None and ack.get("plan_id") is not None:
            # The acknowledgement names the re-plan it caused; wait for the plan itself (it comes
            # through the push hub, possibly after the acknowledgement) so it applies here.
            self._await_plan(vehicle, int(ack["plan_id"]))
            self._apply_pending(vehicle, edge)

    def _exchange(self, vehicle: FleetVehicle, sample: Mapping[str, Any]) -> dict[str, Any] | None:
        """Send one telemetry message; the service's answer to it (None when it was an error)."""
        assert vehicle.connection is not None
        vehicle.connection.send(json.dumps(sample))
        deadline = time.monotonic() + self.timeout_s
        while True:
            message = self._receive(vehicle, deadline)
            if message["type"] == "telemetry":
                vehicle.acks.append(message)
                return message
            if message["type"] == "error":
                vehicle.errors.append(message)
                return None

    def _await_plan(self, vehicle: FleetVehicle, plan_id: int) -> None:
        deadline = time.monotonic() + self.timeout_s
        while not any(int(p["plan_id"]) >= plan_id for p in vehicle.plans):
            self._receive(vehicle, deadline)

    def _receive(self, vehicle: FleetVehicle, deadline: float) -> dict[str, Any]:
        """The next message of the stream (plans are filed on the way); FleetError after ``deadline``."""
        assert vehicle.connection is not None
        try:
            text = vehicle.connection.recv(timeout=max(0.0, deadline - time.monotonic()))
        except TimeoutError:
            raise FleetError(f"vehicle {vehicle.vehicle_id}: the service sent nothing within {self.timeout_s:g} s") from None
        except WebSocketException as exc:
            raise FleetError(f"vehicle {vehicle.vehicle_id}: the stream closed ({exc})") from exc
        message = json.loads(text)
        if message.get("type") == "plan":
            self._file_plan(vehicle, message)
        return message

    def _drain(self, vehicle: FleetVehicle) -> None:
        """File plans the service pushed on its own (e.g. the per-snapshot ETA check)."""
        assert vehicle.connection is not None
        while True:
            try:
                text = vehicle.connection.recv(timeout=0)
            except TimeoutError:
                return
            except WebSocketException as exc:
                raise FleetError(f"vehicle {vehicle.vehicle_id}: the stream closed ({exc})") from exc
            message = json.loads(text)
            if message.get("type") == "plan":
                self._file_plan(vehicle, message)

    @staticmethod
    def _file_plan(vehicle: FleetVehicle, message: dict[str, Any]) -> None:
        vehicle.plans.append(message)
        newest = vehicle._pending["plan_id"] if vehicle._pending is not None else vehicle.plan_id
        if int(message["plan_id"]) > newest:
            vehicle._pending = message

    def _apply_pending(self, vehicle: FleetVehicle, edge: str) -> None:
        """Put the newest pushed plan into SUMO; the vehicle is on ``edge`` (not an internal one)."""
        message, vehicle._pending = vehicle._pending, None
        if message is None:
            return
        if not self.apply_replans:
            vehicle.rejected.append((int(message["plan_id"]), "re-plans are not applied in this fleet"))
            return
        plan_id, edges = int(message["plan_id"]), list(message["route"]["route"]["edges"])
        if edge not in edges:
            # Planned from an edge the vehicle has left; its next telemetry reports the deviation.
            vehicle.rejected.append((plan_id, f"the plan does not pass the vehicle's edge {edge}"))
            vehicle.plan_id = plan_id
            return
        remaining = edges[edges.index(edge) :]
        try:
            libsumo.vehicle.setRoute(vehicle.vehicle_id, remaining)
        except libsumo.TraCIException as exc:
            vehicle.rejected.append((plan_id, f"SUMO refused the route: {exc}"))
            raise FleetError(f"vehicle {vehicle.vehicle_id}: SUMO refused plan {plan_id} ({exc}); the service planned an undrivable route") from exc
        vehicle.plan_id, vehicle.route = plan_id, edges
        # SUMO keeps the edges already driven at the front of the route it reports.
        now_driving = tuple(libsumo.vehicle.getRoute(vehicle.vehicle_id))[int(libsumo.vehicle.getRouteIndex(vehicle.vehicle_id)) :]
        vehicle.applied.append(AppliedPlan(plan_id, str(message["reason"]), self.simulation.sim_time, edge, now_driving))

    # ---- interference ------------------------------------------------------------------------

    def take_wrong_turn(self, vehicle_id: str) -> str | None:
        """Send the vehicle off its planned route at the end of its current edge.

        Picks an edge it may turn into there (no U-turn) that its route does not use, and lets
        SUMO route it from there to its destination, as a driver who missed the turn would go
        on. Returns the detour's first edge, or None when the vehicle cannot turn off here (on a
        junction, on its last edge, too close to the junction, or no other exit).
        """
        if vehicle_id not in libsumo.vehicle.getIDList():
            return None
        edge = libsumo.vehicle.getRoadID(vehicle_id)
        route = list(libsumo.vehicle.getRoute(vehicle_id))
        index = int(libsumo.vehicle.getRouteIndex(vehicle_id))
        if edge.startswith(":") or index >= len(route) - 1:
            return None
        length = float(libsumo.lane.getLength(libsumo.vehicle.getLaneID(vehicle_id)))
        if length - float(libsumo.vehicle.getLanePosition(vehicle_id)) < DETOUR_MIN_DISTANCE_M:
            return None
        exits = set()
        for lane in range(int(libsumo.edge.getLaneNumber(edge))):
            for link in libsumo.lane.getLinks(f"{edge}_{lane}"):
                approached_lane, direction = link[0], link[6]
                if direction not in ("t", "T"):
                    exits.add(approached_lane.rsplit("_", 1)[0])
        for detour in sorted(exits - set(route)):
            onward = libsumo.simulation.findRoute(detour, route[-1]).edges
            if onward:
                libsumo.vehicle.setRoute(vehicle_id, [edge, *onward])
                return detour
        return None

    # ---- shutdown ----------------------------------------------------------------------------

    def _close_stream(self, vehicle: FleetVehicle) -> None:
        if vehicle.connection is not None:
            try:
                vehicle.connection.close()
            finally:
                vehicle.connection = None

    def close(self) -> None:
        """Close every stream and the HTTP client (the simulation stays open: the caller owns it)."""
        for vehicle in self.vehicles.values():
            self._close_stream(vehicle)
        self._streams.close()
        self.http.close()

    def __enter__(self) -> "Fleet":
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


def telemetry_headway(gap_m: float, speed_mps: float) -> float | None:
    """``drivers.time_headway`` as the telemetry API takes it: None for "no leader or standing"
    (its +inf, which JSON cannot carry), capped at the schema's bound, rounded to the ms."""
    headway = time_headway(gap_m, speed_mps)
    return None if math.isinf(headway) else round(min(headway, HEADWAY_LIMIT_S), 3)


# ---- a service to drive against ---------------------------------------------------------------


def free_port() -> int:
    """A TCP port on loopback that nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def edge_node_env(
    scenario_dir: Path, bundles_dir: Path, redis_url: str, namespace: str, *, vehicle_key: str, operator_key: str, **extra: str
) -> dict[str, str]:
    """Environment of an edge-node ``edgeroute serve`` on ``redis_url``, for ``ServiceProcess``."""
    return {
        "REDIS_URL": redis_url,
        "EDGEROUTE_SCENARIO_DIR": str(scenario_dir),
        "EDGEROUTE_BUNDLES_DIR": str(bundles_dir),
        "EDGEROUTE_BUILD_SCENARIO": "false",
        "EDGEROUTE_STATE_NAMESPACE": namespace,
        "EDGEROUTE_VEHICLE_KEYS": vehicle_key,
        "EDGEROUTE_OPERATOR_KEYS": operator_key,
        "EDGEROUTE_TORCH_THREADS": "1",
        **extra,
    }


class ServiceProcess:
    """``edgeroute serve`` in a subprocess on a free loopback port, configured through ``env``.

    ``start`` waits until ``/readyz`` answers 200 (a model is active and the state is fresh;
    with ``ready_path="/healthz"`` only until it answers at all) and raises FleetError with the
    server's log when it exits or is not ready within ``ready_timeout_s``. ``stop`` terminates
    it and waits. Its output goes to a temporary file, so a chatty server never blocks on a full
    pipe.
    """

    def __init__(self, env: Mapping[str, str], *, workers: int = 1, log_level: str = "warning") -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        executable = Path(sys.executable).with_name("edgeroute")
        command = [str(executable)] if executable.is_file() else [sys.executable, "-m", "service.cli"]
        self.command = [*command, "serve", "--host", "127.0.0.1", "--port", str(self.port), "--workers", str(workers), "--log-level", log_level]
        self.env = {**os.environ, **env}
        self.process: subprocess.Popen[bytes] | None = None
        self._log: IO[bytes] | None = None
        self.ready: dict[str, Any] | None = None
        """The body of the answer that found the node ready (``/readyz``: its models and planner)."""

    def start(self, *, ready_timeout_s: float = 30.0, ready_path: str = "/readyz", on_wait: Callable[[], None] | None = None) -> "ServiceProcess":
        """Start and wait for readiness; ``on_wait`` runs between polls (e.g. to publish state)."""
        self._log = tempfile.TemporaryFile()
        self.process = subprocess.Popen(self.command, env=self.env, stdout=self._log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + ready_timeout_s
        last = "no answer"
        with httpx.Client(base_url=self.url, timeout=2.0) as client:
            while time.monotonic() < deadline:
                if self.process.poll() is not None:
                    raise FleetError(f"edgeroute serve exited with {self.process.returncode}:\n{self.output()}")
                if on_wait is not None:
                    on_wait()
                try:
                    response = client.get(ready_path)
                    if response.status_code == 200:
                        self.ready = response.json() if response.headers.get("content-type", "").startswith("application/json") else None
                        return self
                    last = f"{response.status_code} {response.text[:300]}"
                except httpx.TransportError as exc:
                    last = type(exc).__name__
                time.sleep(0.1)
        log = self.output()
        self.stop()
        raise FleetError(f"edgeroute serve was not ready on {ready_path} within {ready_timeout_s:g} s (last: {last}):\n{log}")

    def output(self, limit: int = 8000) -> str:
        """The server's combined stdout and stderr so far (the last ``limit`` characters)."""
        if self._log is None:
            return ""
        self._log.flush()
        self._log.seek(0)
        return self._log.read().decode(errors="replace")[-limit:]

    def stop(self, timeout_s: float = 15.0) -> None:
        """Terminate (SIGTERM: uvicorn shuts down gracefully) and wait; kill if it hangs."""
        if self.process is not None and self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(timeout=5)
        self.process = None

    def close(self) -> None:
        self.stop()
        if self._log is not None:
            self._log.close()
            self._log = None

    def __enter__(self) -> "ServiceProcess":
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
