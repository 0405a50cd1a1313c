"""Live state read from a real libsumo run of the default scenario, checked against libsumo's
own per-object getters; reload; the bridge loop; and the `edgeroute bridge` command."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import libsumo
import numpy as np
import pytest

from models.errors import ScenarioError
from models.keys import DEFAULT_NAMESPACE
from models.paths import wait_for_green
from models.snapshot import SIGNAL_GREEN, SIGNAL_NONE, SIGNAL_RED, SIGNAL_YELLOW, Snapshot
from simulator_bridge.publisher import StatePublisher
from simulator_bridge.redis_client import connect
from simulator_bridge.scenario import Scenario
from simulator_bridge.simulation import Simulation, green_schedule, signal_codes, wait_after_phases
from simulator_bridge.state_bus import MemoryStateBus, RedisStateBus

pytestmark = pytest.mark.sumo

REPO = Path(__file__).resolve().parents[2]

# Written out here rather than imported, so the test does not share the code's table.
EXPECTED_SIGNAL = {
    "G": SIGNAL_GREEN, "g": SIGNAL_GREEN, "s": SIGNAL_GREEN, "o": SIGNAL_GREEN, "O": SIGNAL_GREEN,
    "y": SIGNAL_YELLOW, "Y": SIGNAL_YELLOW,
    "r": SIGNAL_RED, "R": SIGNAL_RED, "u": SIGNAL_RED,
}  # fmt: skip


@pytest.fixture(scope="module")
def scenario(default_scenario_dir: Path) -> Scenario:
    return Scenario.load(default_scenario_dir)


def expected_from_getters(scenario: Scenario) -> dict[str, np.ndarray]:
    """Every snapshot field recomputed with one libsumo getter call per edge, vehicle and light."""
    network = scenario.network
    edges = network.edge_ids
    future: Counter[str] = Counter()
    for vehicle in libsumo.vehicle.getIDList():
        route = libsumo.vehicle.getRoute(vehicle)
        future.update(set(route[libsumo.vehicle.getRouteIndex(vehicle) + 1 :]))
    signal = np.full(len(edges), SIGNAL_NONE, dtype=np.int8)
    for i in np.flatnonzero(network.signalised):
        state = libsumo.trafficlight.getRedYellowGreenState(network.tls_id[i])
        signal[i] = EXPECTED_SIGNAL[state[network.tls_link_index[i]]]
    return {
        "occupancy": np.clip([libsumo.edge.getLastStepOccupancy(e) for e in edges], 0, 1).astype(np.float32),
        "vehicle_count": np.array([libsumo.edge.getLastStepVehicleNumber(e) for e in edges], dtype=np.int32),
        "mean_speed": np.array([libsumo.edge.getLastStepMeanSpeed(e) for e in edges], dtype=np.float32),
        "travel_time": np.array([libsumo.edge.getTraveltime(e) for e in edges], dtype=np.float32),
        "future_usage": np.array([future[e] for e in edges], dtype=np.int32),
        "signal_state": signal,
    }


def assert_matches_getters(snapshot: Snapshot, scenario: Scenario) -> None:
    expected = expected_from_getters(scenario)
    for name, values in expected.items():
        np.testing.assert_array_equal(getattr(snapshot, name).astype(values.dtype), values, err_msg=name)
    assert snapshot.fingerprint == scenario.network.fingerprint
    assert snapshot.sim_time == libsumo.simulation.getTime()


def _route_between(start: str, end: str) -> list[str]:
    return list(libsumo.simulation.findRoute(start, end).edges)


def add_looping_vehicle(scenario: Scenario) -> str:
    """A vehicle on an empty edge whose route drives the same stretch twice (start -> far -> start
    -> far), so its remaining route holds repeated edges that must count once."""
    network = scenario.network
    counts = {e: libsumo.edge.getLastStepVehicleNumber(e) for e in network.edge_ids}
    for start in (e for e in network.edge_ids if counts[e] == 0):
        for far in network.edge_ids[::7]:
            out, back = _route_between(start, far), _route_between(far, start)
            if len(out) >= 4 and len(back) >= 4:
                libsumo.route.add("probe-loop-route", out + back[1:] + out[1:])
                libsumo.vehicle.add("probe-loop", "probe-loop-route", depart="now")
                return "probe-loop"
    pytest.fail("the default scenario has no empty edge with a round trip of 4+ edges")


def reroute_one_running_vehicle(scenario: Scenario) -> tuple[str, str]:
    """Send a running vehicle somewhere else; returns (vehicle, its old route id)."""
    for vehicle in libsumo.vehicle.getIDList():
        here = libsumo.vehicle.getRoadID(vehicle)
        if here not in scenario.network.edge_index:
            continue  # inside a junction
        old_route = libsumo.vehicle.getRouteID(vehicle)
        for target in scenario.network.edge_ids[::5]:
            if target not in libsumo.vehicle.getRoute(vehicle) and len(_route_between(here, target)) >= 3:
                libsumo.vehicle.changeTarget(vehicle, target)
                return vehicle, old_route
    pytest.fail("found no running vehicle that can be sent to another edge")


def test_snapshot_agrees_with_libsumo_getters(scenario: Scenario) -> None:
    with Simulation(scenario, "morning") as sim:
        sim.step(150)
        looping = add_looping_vehicle(scenario)
        rerouted, old_route = reroute_one_running_vehicle(scenario)
        sim.step(40)
        if looping not in libsumo.vehicle.getIDList():
            pytest.fail("the looping probe vehicle did not depart within 40 s")
        index = libsumo.vehicle.getRouteIndex(looping)
        remaining = libsumo.vehicle.getRoute(looping)[index + 1 :]
        assert len(remaining) > len(set(remaining)), "probe must still have repeated edges ahead"
        assert libsumo.vehicle.getRouteID(rerouted) != old_route

        snapshot = sim.read_snapshot()
        assert snapshot.seq == 1 and snapshot.sim_time == scenario.begin_time("morning") + 190
        assert_matches_getters(snapshot, scenario)
        # The run is busy enough for the comparison to mean something.
        assert snapshot.vehicle_count.sum() > 50 and snapshot.future_usage.sum() > 100
        assert snapshot.occupancy.max() > 0.05
        signalised = scenario.network.signalised
        assert set(np.unique(snapshot.signal_state[signalised])) >= {SIGNAL_RED, SIGNAL_GREEN}
        assert (snapshot.time_to_green[~signalised] == 0).all()
        assert (snapshot.time_to_green[snapshot.signal_state == SIGNAL_GREEN] == 0).all()
        assert sim.read_snapshot().seq == 2
        # Reads are incremental (only moved vehicles and occupied edges are re-read), so check
        # again after steps of different lengths, with the probe vehicles moving on and arriving.
        for seconds in (1, 1, 3, 7, 20, 40):
            sim.step(seconds)
            assert_matches_getters(sim.read_snapshot(), scenario)
        # The usage of some vehicles only: all of them is the snapshot's count, one is its route ahead.
        every = sim.read_snapshot().future_usage
        running = list(libsumo.vehicle.getIDList())
        assert np.array_equal(sim.future_usage_of(set(running)), every) and sim.future_usage_of(set()).sum() == 0
        one = running[0]
        ahead = libsumo.vehicle.getRoute(one)[libsumo.vehicle.getRouteIndex(one) + 1 :]
        expected = np.zeros(scenario.network.num_edges, dtype=np.int64)
        expected[[scenario.network.edge_index[e] for e in set(ahead)]] = 1
        assert np.array_equal(sim.future_usage_of({one}), expected)


def test_time_to_green_matches_when_the_light_turns_green(scenario: Scenario) -> None:
    """Watch each red or yellow link until it turns green. The state read after the step to
    T + 1 is the first one of a phase that begins at T, hence the extra step."""
    with Simulation(scenario, "morning") as sim:
        for tls in set(scenario.network.tls_id) - {""}:
            assert {logic.type for logic in libsumo.trafficlight.getAllProgramLogics(tls)} == {0}, (
                "this check assumes fixed-time (static) programs"
            )
        sim.step(100)
        snapshot = sim.read_snapshot()
        waiting = np.flatnonzero((snapshot.signal_state != SIGNAL_NONE) & (snapshot.signal_state != SIGNAL_GREEN))
        assert len(waiting) > 0
        predicted = {int(i): snapshot.sim_time + float(snapshot.time_to_green[i]) + sim.step_length for i in waiting}
        observed: dict[int, float] = {}
        network = scenario.network
        deadline = max(predicted.values()) + 5
        while len(observed) < len(waiting) and sim.sim_time < deadline:
            sim.step(1)
            for i in waiting:
                state = libsumo.trafficlight.getRedYellowGreenState(network.tls_id[i])
                if int(i) not in observed and EXPECTED_SIGNAL[state[network.tls_link_index[i]]] == SIGNAL_GREEN:
                    observed[int(i)] = sim.sim_time
        assert observed == pytest.approx(predicted, abs=1e-6)


def test_green_windows_predict_every_light_for_two_cycles(scenario: Scenario) -> None:
    """Each signalised edge's window [time_to_red - green_time, time_to_red), repeated every
    cycle_time, says when its link is green, second by second for two cycles ahead."""
    with Simulation(scenario, "morning") as sim:
        sim.step(100)
        snapshot = sim.read_snapshot()
        network = scenario.network
        edges = np.flatnonzero(network.signalised)
        assert (snapshot.cycle_time[edges] > 0).all() and (snapshot.cycle_time[~network.signalised] == 0).all()
        horizon = int(2 * snapshot.cycle_time[edges].max())
        mismatches, checked = [], 0
        for ahead in range(1, horizon + 1):
            sim.step(1)
            for i in edges:
                state = libsumo.trafficlight.getRedYellowGreenState(network.tls_id[i])
                green = EXPECTED_SIGNAL[state[network.tls_link_index[i]]] == SIGNAL_GREEN
                # The state read after the step to T + 1 is the one of the phase running at T.
                predicted = wait_for_green(snapshot, int(i), ahead - 1 + 0.5) == 0.0
                checked += 1
                if green != predicted:
                    mismatches.append((network.edge_ids[i], ahead))
        # A link green in two separate phases of one cycle has only its first window described.
        assert checked > 1000 and len(mismatches) <= 0.02 * checked, mismatches[:10]


def test_reload_restarts_the_period_in_the_same_process(scenario: Scenario) -> None:
    with Simulation(scenario, "morning", seed=3) as sim:
        sim.step(60)
        first = sim.read_snapshot()
        sim.reload()
        assert sim.sim_time == scenario.begin_time("morning")
        assert libsumo.vehicle.getIDList() == ()
        assert Simulation._active is sim and libsumo.simulation.isLoaded()
        sim.step(60)
        again = sim.read_snapshot()
        assert again.seq == first.seq + 1  # numbering survives the reload
        # Same seed, same demand: the restarted run is the same run.
        for name in ("occupancy", "vehicle_count", "mean_speed", "future_usage", "signal_state", "time_to_green"):
            np.testing.assert_array_equal(getattr(again, name), getattr(first, name), err_msg=name)
        assert_matches_getters(again, scenario)
        sim.reload(seed=4)
        assert sim.seed == 4 and sim.sim_time == scenario.begin_time("morning")


def test_trip_times_are_what_sumo_tripinfo_reports(scenario: Scenario, tmp_path: Path) -> None:
    """Twelve vehicles asked for at once on one road: SUMO inserts them one by one as room opens,
    so most wait; ``arrivals`` must say what tripinfo says, departDelay and duration included."""
    import xml.etree.ElementTree as ET

    tripinfo = tmp_path / "tripinfo.xml"
    first_road = scenario.network.edge_ids[0]
    with Simulation(scenario, "morning", extra_args=("--tripinfo-output", str(tripinfo))) as sim:
        asked_at = sim.sim_time
        for n in range(12):
            sim.add_vehicle(f"probe.{n}", [first_road])
        for _ in range(600):
            sim.step(1.0)
            if sim.tracked_vehicles == 0:
                break
        trips = dict(sim.arrivals)
    assert set(trips) == {f"probe.{n}" for n in range(12)}
    reported = {e.get("id"): e for e in ET.parse(tripinfo).getroot().iter("tripinfo") if e.get("id", "").startswith("probe.")}
    assert set(reported) == set(trips)
    for vehicle_id, trip in trips.items():
        info = reported[vehicle_id]
        assert trip.requested_s == asked_at
        assert trip.departed_s == pytest.approx(float(info.get("depart")))
        assert trip.arrived_s == pytest.approx(float(info.get("arrival")))
        assert trip.duration_s == pytest.approx(float(info.get("duration")))
        assert trip.depart_delay_s == pytest.approx(float(info.get("departDelay")))
    assert sum(trip.depart_delay_s > 0 for trip in trips.values()) >= 6  # the case under test: most waited


def test_one_simulation_per_process(scenario: Scenario) -> None:
    with Simulation(scenario, "morning") as sim:
        with pytest.raises(RuntimeError, match="already running"):
            Simulation(scenario, "morning").start()
        sim.step(60)
    with Simulation(scenario, "afternoon") as sim:  # the slot is free again after close
        assert sim.sim_time == scenario.begin_time("afternoon")
        # Read before any step: nothing of the closed run's vehicles may leak in.
        fresh = sim.read_snapshot()
        assert fresh.future_usage.sum() == 0 and fresh.vehicle_count.sum() == 0
        assert_matches_getters(fresh, scenario)


def test_bad_arguments_fail_before_sumo_starts(scenario: Scenario) -> None:
    with pytest.raises(ScenarioError, match="did you mean 'morning'"):
        Simulation(scenario, "mornin")
    assert not libsumo.simulation.isLoaded()
    with Simulation(scenario, "morning") as sim:
        with pytest.raises(ValueError, match="multiple of the step length"):
            sim.step(0.5)
    with pytest.raises(RuntimeError, match="not running"):
        sim.read_snapshot()


def test_signal_codes_group_sumo_state_characters() -> None:
    assert signal_codes("GgsoOyYrRu").tolist() == [2, 2, 2, 2, 2, 1, 1, 0, 0, 0]


def test_wait_after_phases_worked_by_hand() -> None:
    # Phases: 0 "Gr" 30 s, 1 "yr" 3 s, 2 "rG" 20 s, 3 "ry" 3 s, in order.
    wait = wait_after_phases(["Gr", "yr", "rG", "ry"], [30, 3, 20, 3], [1, 2, 3, 0])
    # Link 0 is green in phase 0 only: after phase 0 it waits 3 + 20 + 3; after 1, 20 + 3;
    # after 2, 3; after 3, nothing. Link 1 is green in phase 2 only.
    np.testing.assert_array_equal(wait, [[26, 3], [23, 0], [3, 36], [0, 33]])
    never = wait_after_phases(["Gr", "yr"], [10, 2], [1, 0])
    assert never[:, 1].tolist() == [np.inf, np.inf]
    # A `next` jump: phase 0 goes straight to phase 2, skipping phase 1's 99 s.
    jump = wait_after_phases(["rr", "rr", "rG"], [5, 99, 7], [2, 2, 0])
    assert jump[:, 1].tolist() == [0, 0, 5]


def test_green_schedule_worked_by_hand() -> None:
    # Link 0 green in phases 0-1 (10 + 20 s), link 1 in phase 3 (15 s); cycle 10 + 20 + 3 + 15 = 48 s.
    wait, next_green, green_run, cycle = green_schedule(["Gr", "Gr", "yr", "rG"], [10, 20, 3, 15], [1, 2, 3, 0])
    assert cycle.tolist() == [48, 48, 48, 48]
    # After phase 0 link 0 stays green (wait 0) for phase 1's 20 s; after phase 3 it is green for 30 s.
    np.testing.assert_array_equal(wait[:, 0], [0, 18, 15, 0])
    np.testing.assert_array_equal(next_green[:, 0], [20, 30, 30, 30])
    # Phases 0 and 1 are both part of the same 30 s green; phases 2 and 3 are not green for link 0.
    np.testing.assert_array_equal(green_run[:, 0], [30, 30, 0, 0])
    np.testing.assert_array_equal(wait[:, 1], [23, 3, 0, 33])
    np.testing.assert_array_equal(green_run[:, 1], [0, 0, 0, 15])
    always = green_schedule(["G", "G"], [5, 5], [1, 0])
    assert always[1].tolist() == [[10], [10]] and always[2].tolist() == [[10], [10]]


# ---- the bridge loop ---------------------------------------------------------------------------


def test_bridge_publishes_snapshots_that_match_getters_through_redis(scenario: Scenario, redis_url: str) -> None:
    bus = RedisStateBus(connect(redis_url), namespace="test-bridge")
    reader_bus = RedisStateBus(connect(redis_url), namespace="test-bridge")
    subscription = reader_bus.subscribe()
    seen: list[int] = []
    done = threading.Event()

    def read_all() -> None:
        while not done.is_set():
            got = subscription.next(timeout=0.2)
            if got is not None:
                seen.append(got.seq)

    reader = threading.Thread(target=read_all)
    reader.start()
    try:
        with Simulation(scenario, "morning") as sim:
            stats = StatePublisher(sim, bus, publish_every=2).run(duration=200)
            assert stats.snapshots == 100 and stats.simulated_s == 200
            latest = reader_bus.latest()
            # The last published snapshot is the current state, so the getters must agree with it.
            assert latest.seq == 100 and latest.sim_time == scenario.begin_time("morning") + 200
            assert_matches_getters(latest, scenario)
            deadline = time.monotonic() + 3
            while (not seen or seen[-1] != 100) and time.monotonic() < deadline:
                time.sleep(0.01)
    finally:
        done.set()
        reader.join(timeout=5)
        subscription.close()
    assert seen and seen[-1] == 100 and seen == sorted(set(seen))
    # Every jump over an unread snapshot is counted as a gap.
    jumps = sum(1 for before, after in zip(seen, seen[1:]) if after > before + 1)
    assert jumps <= subscription.gaps_detected


def test_publisher_loops_over_a_short_period_and_resumes_numbering(scenario: Scenario) -> None:
    bus = MemoryStateBus()
    sim = Simulation(scenario, "morning")
    sim.end_time = sim.begin_time + 20  # a 20 s period makes the loop cheap to exercise
    with sim:
        earlier = sim.read_snapshot()
        earlier.seq = 500  # as if an earlier bridge had published up to 500
        bus.publish(earlier)
        lines: list[str] = []
        publisher = StatePublisher(sim, bus, report=lines.append, report_every=1e9)
        stats = publisher.run(duration=50, loop=True)
        assert (stats.snapshots, stats.reloads) == (50, 2)
        assert sim.sim_time == sim.begin_time + 10
        assert bus.latest().seq == 550
        assert lines and "seq=550" in lines[-1] and "reloads=2" in lines[-1]
        # Without loop the run ends with the period: 10 more snapshots (stats accumulate).
        assert publisher.run().snapshots == 50 + 10 and sim.finished


def test_publisher_stops_when_asked(scenario: Scenario) -> None:
    stop = threading.Event()
    with Simulation(scenario, "morning") as sim:
        timer = threading.Timer(0.3, stop.set)
        timer.start()
        started = time.monotonic()
        stats = StatePublisher(sim, MemoryStateBus()).run(stop=stop)
        assert time.monotonic() - started < 3
        assert 0 < stats.snapshots < 4500


# ---- the command -------------------------------------------------------------------------------


def _cli(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    from service.cli import main

    code = main(args)
    return code, capsys.readouterr().err


def test_cli_misspelled_period_is_a_one_line_error(default_scenario_dir: Path, capsys) -> None:
    code, err = _cli(["bridge", "--scenario", str(default_scenario_dir), "--period", "evenin"], capsys)
    assert code == 2
    assert err.count("\n") == 1 and "unknown period 'evenin'" in err and "evening" in err
    assert not libsumo.simulation.isLoaded()


def test_cli_missing_scenario_folder_is_a_one_line_error(tmp_path: Path, capsys) -> None:
    code, err = _cli(["bridge", "--scenario", str(tmp_path / "nowhere"), "--period", "morning"], capsys)
    assert code == 2
    assert err.count("\n") == 1 and "does not exist" in err


def test_cli_unreachable_redis_is_a_one_line_error(default_scenario_dir: Path, capsys) -> None:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    started = time.monotonic()
    code, err = _cli(
        ["bridge", "--scenario", str(default_scenario_dir), "--period", "morning", "--redis", f"redis://127.0.0.1:{port}/0"],
        capsys,
    )
    assert code == 2 and err.count("\n") == 1 and "cannot reach Redis" in err
    assert time.monotonic() - started < 5


def test_cli_bridge_publishes_to_redis(default_scenario_dir: Path, redis_url: str) -> None:
    # A separate process: the command owns its process's libsumo, as in production.
    result = subprocess.run(
        [sys.executable, "-m", "service.cli", "bridge", "--scenario", str(default_scenario_dir), "--period", "morning",
         "--redis", redis_url, "--duration", "30", "--publish-every", "3", "--realtime-factor", "0"],
        cwd=REPO, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "seq=10" in result.stdout and "published=10" in result.stdout
    assert "as fast as possible" in result.stderr
    latest = RedisStateBus(connect(redis_url), namespace=DEFAULT_NAMESPACE).latest()
    scenario = Scenario.load(default_scenario_dir)
    assert latest.seq == 10 and latest.sim_time == scenario.begin_time("morning") + 30
    assert latest.fingerprint == scenario.network.fingerprint


def test_cli_train_with_a_bad_learning_rate_end_is_a_one_line_error(default_scenario_dir: Path, tmp_path: Path, capsys) -> None:
    code, err = _cli(["train", "generic", "--scenario", str(default_scenario_dir), "--out", str(tmp_path), "--learning-rate-end", "1.0"], capsys)
    assert code == 2
    assert err.count("\n") == 1 and "--learning-rate-end" in err and "(0, learning_rate]" in err
    assert not any(tmp_path.iterdir())  # refused before any training wrote a file
