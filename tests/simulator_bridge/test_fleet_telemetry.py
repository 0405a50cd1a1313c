"""A fleet vehicle's telemetry on worked numbers: lateral acceleration across a junction, headway."""

from __future__ import annotations

import math
from types import SimpleNamespace
from typing import Any

import pytest

import simulator_bridge.fleet as fleet_module
from simulator_bridge.fleet import Fleet, FleetVehicle, telemetry_headway


def vehicle() -> FleetVehicle:
    return FleetVehicle(vehicle_id="car", driver_id=None, source="a", destination="b", route=["e1", "e2"], plan_id=1, initial={})


def test_lateral_acceleration_divides_the_turn_by_the_time_it_took() -> None:
    v = vehicle()
    assert v.observe_heading(0.0, 10.0, 10.0) == 0.0  # nothing to compare with yet
    # 30° in 2 s at 10 m/s: 10 * (π/6) / 2 = 2.618 m/s².
    assert v.observe_heading(30.0, 12.0, 10.0) == pytest.approx(10.0 * math.pi / 6 / 2)
    # Through north: 30° -> 350° is 40° the other way, not 320°; in 1 s at 5 m/s: -3.491 m/s².
    assert v.observe_heading(350.0, 13.0, 5.0) == pytest.approx(-5.0 * math.radians(40.0))
    # A repeated time has no rate; the heading is still taken.
    assert v.observe_heading(10.0, 13.0, 5.0) == 0.0 and v.last_angle == 10.0
    # A U-turn (10° -> 190°, folded to -180°) at 50 m/s in 1 s, -157 m/s², is capped at the schema's 50.
    assert v.observe_heading(190.0, 14.0, 50.0) == -50.0


class FakeVehicleApi:
    """``libsumo.vehicle`` for one car that turns 90° left through a junction's internal lanes."""

    def __init__(self) -> None:
        self.road, self.angle, self.speed = "e1", 0.0, 10.0

    def getRoadID(self, vid: str) -> str:
        return self.road

    def getSpeed(self, vid: str) -> float:
        return self.speed

    def getAngle(self, vid: str) -> float:
        return self.angle

    def getAcceleration(self, vid: str) -> float:
        return 0.0

    def getLeader(self, vid: str, dist: float) -> tuple[str, float]:
        return ("lead", 25.0) if self.road == "e2" else ("", -1.0)


def test_the_first_sample_after_a_junction_turns_only_by_the_last_step(monkeypatch: pytest.MonkeyPatch) -> None:
    api = FakeVehicleApi()
    monkeypatch.setattr(fleet_module, "libsumo", SimpleNamespace(vehicle=api))
    fleet = Fleet.__new__(Fleet)  # no service: only _report's own work is under test
    fleet.simulation = SimpleNamespace(sim_time=0.0)
    sent: list[dict[str, Any]] = []
    monkeypatch.setattr(fleet, "_drain", lambda v: None, raising=False)
    monkeypatch.setattr(fleet, "_apply_pending", lambda v, edge: None, raising=False)
    monkeypatch.setattr(fleet, "_exchange", lambda v, sample: sent.append(dict(sample)), raising=False)
    car = vehicle()
    # t = 10 on e1 heading 0°; t = 11 and 12 inside the junction at 45° and 90°; t = 13 on e2 at 90°.
    for t, road, angle in ((10.0, "e1", 0.0), (11.0, ":j_0", 45.0), (12.0, ":j_0", 90.0), (13.0, "e2", 90.0)):
        fleet.simulation.sim_time, api.road, api.angle = t, road, angle
        fleet._report(car)
    assert [s["edge"] for s in sent] == ["e1", "e2"]  # nothing is reported from inside the junction
    # On e2 the heading has not changed since the junction's last step: no sideways acceleration.
    # Compared with e1's heading, as before, the whole 90° turn over one step: 10 * π/2 = 15.7 m/s².
    assert sent[1]["lateral_acceleration"] == 0.0
    assert car.last_angle == 90.0 and car.last_angle_time == 13.0
    # Headway: no leader on e1 (None); 25 m to the leader at 10 m/s on e2, 2.5 s.
    assert sent[0]["time_headway"] is None and sent[1]["time_headway"] == 2.5


def test_telemetry_headway_is_drivers_time_headway_with_none_for_infinite() -> None:
    assert telemetry_headway(25.0, 10.0) == 2.5
    assert telemetry_headway(-1.0, 10.0) is None  # no leader
    assert telemetry_headway(25.0, 0.05) is None  # standing
    assert telemetry_headway(1e6, 0.2) == 1e4  # within the schema's bound
    assert telemetry_headway(10.0, 3.0) == 3.333
