"""Pacing of the bridge loop to the wall clock (``StatePublisher(realtime_factor=...)``)."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import pytest

from service.cli import main
from simulator_bridge.publisher import StatePublisher
from simulator_bridge.scenario import Scenario
from simulator_bridge.simulation import Simulation
from simulator_bridge.state_bus import MemoryStateBus


@pytest.fixture(scope="module")
def scenario(default_scenario_dir: Path) -> Scenario:
    return Scenario.load(default_scenario_dir)


def test_factor_20_takes_a_wall_second_for_20_simulated_seconds(scenario: Scenario) -> None:
    with Simulation(scenario, "morning") as sim:
        publisher = StatePublisher(sim, MemoryStateBus(), realtime_factor=20.0)
        started = time.monotonic()
        stats = publisher.run(duration=20)
        elapsed = time.monotonic() - started
    assert stats.snapshots == 20
    # 20 waits of 1/20 s each (every snapshot is followed by its share of wall time).
    assert elapsed >= 0.95
    assert stats.paced_wall_s >= 0.9


def test_factor_0_never_waits(scenario: Scenario) -> None:
    with Simulation(scenario, "morning") as sim:
        stats = StatePublisher(sim, MemoryStateBus(), realtime_factor=0.0).run(duration=20)
    assert stats.snapshots == 20 and stats.paced_wall_s == 0.0


def test_stop_ends_a_paced_wait_at_once(scenario: Scenario) -> None:
    stop = threading.Event()
    with Simulation(scenario, "morning") as sim:
        publisher = StatePublisher(sim, MemoryStateBus(), realtime_factor=0.1)  # 10 s per snapshot
        timer = threading.Timer(0.3, stop.set)
        timer.start()
        started = time.monotonic()
        stats = publisher.run(stop=stop)
        elapsed = time.monotonic() - started
    assert stats.snapshots == 1 and elapsed < 2.0


@pytest.mark.parametrize("factor", [-1.0, float("nan"), float("inf")])
def test_bad_factor_is_refused(scenario: Scenario, factor: float) -> None:
    sim = Simulation(scenario, "morning")
    with pytest.raises(ValueError, match="realtime_factor must be 0"):
        StatePublisher(sim, MemoryStateBus(), realtime_factor=factor)


def test_cli_refuses_a_negative_factor(default_scenario_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exited:
        main(["bridge", "--scenario", str(default_scenario_dir), "--period", "morning", "--realtime-factor", "-1"])
    assert exited.value.code == 2
    assert "must be 0 (as fast as possible) or a positive number" in capsys.readouterr().err


class FlakyBus(MemoryStateBus):
    """A bus that is down (RedisUnavailableError, as the Redis bus raises) for the snapshots whose
    sequence number is in ``down``."""

    def __init__(self, down: range) -> None:
        super().__init__()
        self.down = down

    def publish(self, snapshot: Any) -> None:
        from models.errors import RedisUnavailableError

        if snapshot.seq in self.down:
            raise RedisUnavailableError(f"redis://127.0.0.1:1/0: connection refused (seq {snapshot.seq})")
        super().publish(snapshot)


def test_a_bus_outage_loses_its_snapshots_but_not_the_bridge(scenario: Scenario) -> None:
    bus = FlakyBus(down=range(5, 15))
    with Simulation(scenario, "morning") as sim:
        publisher = StatePublisher(sim, bus, realtime_factor=0.0)
        stats = publisher.run(duration=30)
        assert sim.sim_time == sim.begin_time + 30  # SUMO stepped through the outage
        assert "lost=10" in publisher.status_line()
    assert (stats.snapshots, stats.publish_failures, stats.outages) == (20, 10, 1)
    latest = bus.latest()
    assert latest is not None and latest.seq == 30 and latest.sim_time == sim.begin_time + 30
