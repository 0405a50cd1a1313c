"""Scenario builds (default and LuST crop), demand formulas, and one-line CLI errors."""

from __future__ import annotations

import math
import shutil
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from models.errors import ScenarioError
from service.cli import main
from simulator_bridge import demand
from simulator_bridge.demand import DemandConfig
from simulator_bridge.osm_import import build_osm_scenario, parse_bbox
from simulator_bridge.scenario import PERIODS, Scenario, is_strongly_connected
from simulator_bridge.synthetic_city import build_default_scenario, green_splits
from tests.conftest import LUST_CROP_BBOX

# Demand that is cheap to simulate: used where only the network matters.
QUICK_DEMAND = DemandConfig(warmup_s=60.0, duration_s=120.0, measure_window_s=30.0, calibration_rounds=1)


@pytest.fixture(scope="module")
def default_build(default_scenario_dir: Path) -> Scenario:
    """The default scenario as `make` builds it through the CLI (conftest builds it when missing).

    Rebuilding it here would cost a minute of calibration runs for the same bytes: the build is
    deterministic, which test_default_fingerprint_is_stable_across_builds checks with a quick build.
    """
    return Scenario.load(default_scenario_dir)


@pytest.fixture(scope="module")
def crop_build(tmp_path_factory: pytest.TempPathFactory, lust_osm: Path) -> Scenario:
    return build_osm_scenario(lust_osm, LUST_CROP_BBOX, tmp_path_factory.mktemp("crop") / "crop", seed=0)


def _no_leftovers(parent: Path) -> list[str]:
    return [p.name for p in parent.iterdir() if ".building-" in p.name or ".old-" in p.name] if parent.exists() else []


# ---- formulas, against numbers worked out by hand -----------------------------------------


def test_day_curve_passes_through_lust_levels() -> None:
    profile = demand.load_lust_profile()
    at = lambda h: float(demand.running_vehicles_at(h * 3600.0, profile.curve_seconds, profile.curve_running))  # noqa: E731
    assert at(8.0) == 4500.0 and at(13.0) == 3000.0 and at(18.5) == 4800.0
    assert at(8.25) == pytest.approx(4550.0)  # halfway between 4,500 at 8:00 and 4,600 at 8:30
    assert math.isclose(sum(t["probability"] for t in profile.vehicle_types), 1.0)
    assert [t["id"] for t in profile.vehicle_types] == ["passenger1", "passenger2a", "passenger2b", "passenger3", "passenger4", "passenger5"]


def test_scaling_and_littles_law() -> None:
    # 1 % of the map's lane length gets 1 % of its vehicles.
    assert float(demand.scale_to_network(4500.0, 15_318.674, 1_531_867.4)) == pytest.approx(45.0)
    # 120 vehicles running, trips of 200 s: 0.6 insertions per second.
    assert float(demand.insertion_rate(120.0, 200.0)) == pytest.approx(0.6)
    # Assumed 100 s, got 150 running instead of 120: trips really last 125 s.
    assert demand.corrected_trip_duration(100.0, 120.0, 150.0) == pytest.approx(125.0)
    # Secant in log space: (100 s, 200 running), (200 s, 50 running) -> slope -2; target 100
    # lies a factor 2 above 50, so the duration drops by 2**(1/2): 200 / sqrt(2).
    assert demand.next_trip_duration([(100.0, 200.0), (200.0, 50.0)], 100.0) == pytest.approx(200.0 / math.sqrt(2.0))
    # One run only: the proportional correction.
    assert demand.next_trip_duration([(100.0, 150.0)], 120.0) == pytest.approx(125.0)
    with pytest.raises(ValueError):
        demand.insertion_rate(10.0, 0.0)
    # The urban density factor multiplies LuST's density: 1 % of the map at 8:00, three times as dense.
    profile = demand.load_lust_profile()
    assert float(demand.target_running(8 * 3600.0, 15_318.674, profile, 3.0)) == pytest.approx(135.0)
    assert float(demand.target_running(13 * 3600.0, 15_318.674, profile, 3.0)) == pytest.approx(90.0)
    with pytest.raises(ValueError, match="urban_density_factor"):
        demand.target_running(8 * 3600.0, 15_318.674, profile, 0.0)


def test_departure_times_follow_the_rate() -> None:
    rng = np.random.default_rng(7)
    # Rate 1/s on the first half, 3/s on the second: expect about 500 then 1,500 departures.
    times = demand.departure_times(0.0, 1000.0, lambda t: np.where(t < 500.0, 1.0, 3.0), rng)
    assert np.all(np.diff(times) >= 0) and times.min() >= 0.0 and times.max() < 1000.0
    first, second = int((times < 500.0).sum()), int((times >= 500.0).sum())
    assert 400 < first < 600 and 1350 < second < 1650
    again = demand.departure_times(0.0, 1000.0, lambda t: np.where(t < 500.0, 1.0, 3.0), np.random.default_rng(7))
    assert np.array_equal(times, again)


def test_occupancy_stats_by_hand() -> None:
    samples = np.array([[0.0, 0.1, 0.2, 0.3, 0.4], [0.5, 0.6, 0.7, 0.8, 0.9]])
    stats = demand.occupancy_stats(samples)
    assert stats["mean"] == pytest.approx(0.45)
    assert stats["p90"] == pytest.approx(0.81)  # numpy's linear percentile of 0.0..0.9
    assert stats["max"] == pytest.approx(0.9)
    assert stats["high_share"] == pytest.approx(0.7)  # 0.3 .. 0.9 reach the high-traffic level 0.3
    assert stats["edges_ever_high"] == pytest.approx(1.0)  # every edge reads >= 0.5 in the second sample
    strict = demand.occupancy_stats(samples, high_occupancy=0.65)
    assert strict["high_share"] == pytest.approx(0.3)  # 0.7, 0.8, 0.9
    assert strict["edges_ever_high"] == pytest.approx(0.6)  # edges 2, 3, 4 of 5


def test_speed_ratio_and_queues_by_hand() -> None:
    # Two vehicles at half their limit, one at its limit; the empty edge does not count.
    assert demand.mean_speed_ratio(np.array([2, 0, 1]), np.array([5.0, 13.89, 10.0]), np.array([10.0, 13.89, 10.0])) == pytest.approx(2 / 3)
    assert math.isnan(demand.mean_speed_ratio(np.zeros(3), np.ones(3), np.ones(3)))
    halting = np.array([[0.0, 4.0], [2.0, 6.0]])
    queues = demand.queue_stats(halting, np.array([[0.0, 0.4], [0.1, 0.6]]))
    assert queues == {"edges": 2, "mean_halting": pytest.approx(3.0), "max_halting": 6.0, "p90_occupancy": pytest.approx(0.54)}
    assert demand.queue_stats(np.zeros((2, 0)), np.zeros((2, 0)))["edges"] == 0


def test_green_splits_and_running_growth_by_hand() -> None:
    # 82 s of green, at least 15 s each: 52 s spare split 3:1 -> 39 + 13.
    assert green_splits([3.0, 1.0], 82.0, 15.0) == pytest.approx([54.0, 28.0])
    # Equal weights split evenly; the splits always sum to the green time.
    assert green_splits([2.0, 2.0, 2.0], 60.0, 10.0) == pytest.approx([20.0, 20.0, 20.0])
    with pytest.raises(ValueError, match="do not fit"):
        green_splits([1.0, 1.0], 20.0, 15.0)
    with pytest.raises(ValueError, match="positive"):
        green_splits([1.0, 0.0], 80.0, 15.0)
    # 360 running at the reference time, 450 at the end: 25 % growth.
    assert demand.running_growth(360.0, 450.0) == pytest.approx(0.25)
    with pytest.raises(ValueError):
        demand.running_growth(0.0, 10.0)


# ---- the default scenario ------------------------------------------------------------------


def test_default_counts_and_attributes(default_build: Scenario) -> None:
    counts = default_build.meta["counts"]
    assert 40 <= counts["junctions"] <= 60
    assert 110 <= counts["edges"] <= 170
    assert counts["signalised_junctions"] >= 5
    assert counts["roundabout_junctions"] >= 1
    for lanes in ("1", "2", "3"):
        assert counts["lanes"].get(lanes, 0) > 0, f"no {lanes}-lane road"
    assert counts["road_type"]["straight"] > 0 and counts["road_type"]["curved"] > 0
    assert counts["complexity"]["simple"] > 0 and counts["complexity"]["complex"] > 0
    network = default_build.network
    assert network.summary() == counts
    assert is_strongly_connected(network) and default_build.meta["strongly_connected"]


def test_default_is_georeferenced_around_luxembourg(default_build: Scenario) -> None:
    network = default_build.network
    assert network.is_georeferenced and "utm" in network.proj_parameter
    index, distance = network.snap_lonlat(6.09, 49.60)  # the grid's south-west corner
    assert network.junction_ids[index] == "J0_0" and distance < 1.0


def test_default_fingerprint_is_stable_across_builds(default_build: Scenario, tmp_path: Path) -> None:
    again = build_default_scenario(tmp_path / "again", seed=0, config=QUICK_DEMAND)
    assert again.fingerprint == default_build.fingerprint == default_build.network.fingerprint
    assert len(default_build.fingerprint) == 64


def test_default_periods_and_demand_files(default_build: Scenario) -> None:
    assert set(default_build.meta["periods"]) == set(PERIODS)
    for period, reference in PERIODS.items():
        files = default_build.demand_files(period)
        assert [f.name for f in files] == ["vtypes.add.xml", f"{period}.rou.xml"]
        assert default_build.begin_time(period) == reference - DemandConfig().warmup_s
        assert default_build.end_time(period) == reference + DemandConfig().duration_s
        departs = [float(v.get("depart")) for v in ET.parse(files[1]).getroot().iter("vehicle")]
        assert departs and min(departs) >= default_build.begin_time(period) and max(departs) < default_build.end_time(period)
    vtypes = ET.parse(default_build.demand_files("morning")[0]).getroot()
    probabilities = {t.get("id"): float(t.get("probability")) for t in vtypes.iter("vType")}
    assert probabilities == {"passenger1": 0.4, "passenger2a": 0.2, "passenger2b": 0.2, "passenger3": 0.1, "passenger4": 0.05, "passenger5": 0.05}
    assert sorted(p.name for p in default_build.root.iterdir()) == sorted(
        ["network.net.xml", "scenario.json", "vtypes.add.xml", *(f"{p}.rou.xml" for p in PERIODS)]
    )


def test_default_demand_follows_the_day_curve_and_peaks_congest(default_build: Scenario) -> None:
    periods = default_build.meta["periods"]
    assert default_build.meta["urban_density_factor"] == DemandConfig().urban_density_factor
    assert default_build.meta["build"]["demand_config"]["urban_density_factor"] == DemandConfig().urban_density_factor
    for period, info in periods.items():
        target, measured = info["demand"]["target_running_in_window"], info["occupancy"]["mean_running_in_window"]
        assert abs(measured / target - 1.0) < 0.15, f"{period}: {measured} running, target {target}"
        # Congested, not gridlocked: SUMO teleports (almost) nobody and vehicles keep arriving.
        assert info["occupancy"]["teleports"] <= 2
        assert info["occupancy"]["arrived_in_window"] > 0.5 * measured
    occ = {p: periods[p]["occupancy"] for p in periods}
    for peak in ("morning", "evening"):
        assert occ[peak]["p90"] > occ["afternoon"]["p90"]
        assert occ[peak]["mean"] > occ["afternoon"]["mean"]
        assert occ[peak]["high_share"] > occ["afternoon"]["high_share"]
        # Measured with seed 0 (factor 3): p90 0.060-0.064, 1.8-2.2 % of (sample, edge) values at
        # high traffic, speed ratio 0.35-0.39, queues of 50+ halting vehicles at a signal.
        assert occ[peak]["p90"] > 0.045
        assert occ[peak]["high_share"] > 0.01
        # The preference vector's traffic attribute takes both values in peak snapshots.
        assert 0.0 < occ[peak]["edges_ever_high"] < 1.0
        assert occ[peak]["max"] > 0.5
        assert occ[peak]["mean_speed_ratio"] < 0.5
        assert occ[peak]["queues"]["signal_approaches"]["max_halting"] >= 30


def test_default_signals_are_retimed_by_lanes(default_build: Scenario) -> None:
    root = ET.parse(default_build.net_file).getroot()
    logic = next(t for t in root.iter("tlLogic") if t.get("id") == "J2_2")
    greens = [float(p.get("duration")) for p in logic.iter("phase") if "y" not in p.get("state")]
    # The 3-lane avenue against the 2-lane boulevard: 82 s of green, 15 s each, 52 s split 3:2.
    assert sorted(greens) == [36.0, 46.0]


def test_default_full_period_is_recorded(default_build: Scenario) -> None:
    for period, info in default_build.meta["periods"].items():
        full = info["full_period"]
        assert full["window_s"] == [info["reference"], info["end"]]
        times = [c["time"] for c in full["checkpoints"]]
        assert times[0] == info["reference"] and times[-1] == info["end"] and len(times) == 7
        assert full["running_growth"] == pytest.approx(demand.running_growth(full["running_at_reference"], full["running_at_end"]))
        assert full["arrived_after_reference"] > 0
    # The afternoon load plateaus. The peaks still grow over their hour (seed 0: +100-110 %,
    # 5-8 teleports, up to 20-65 vehicles waiting to enter; see the build report): the bound
    # below guards against a return to the gridlock of the first layout (+200 %, 75 teleports).
    assert default_build.meta["periods"]["afternoon"]["full_period"]["running_growth"] < 0.3
    for peak in ("morning", "evening"):
        full = default_build.meta["periods"][peak]["full_period"]
        assert full["running_growth"] < 1.5 and full["teleports"] < 20 and full["max_waiting_to_insert"] < 100


# ---- the LuST crop -------------------------------------------------------------------------


def test_lust_crop_matches_readme(crop_build: Scenario) -> None:
    counts = crop_build.meta["counts"]
    assert 40 <= counts["junctions"] <= 65
    assert 110 <= counts["edges"] <= 170
    assert counts["signalised_junctions"] >= 5
    assert counts["roundabout_junctions"] >= 1
    assert set(counts["lanes"]) >= {"1", "2", "3"}
    assert is_strongly_connected(crop_build.network)
    assert crop_build.meta["build"]["bbox"] == list(LUST_CROP_BBOX)
    occ = {p: crop_build.meta["periods"][p]["occupancy"] for p in PERIODS}
    for peak in ("morning", "evening"):
        # Measured with seed 0 (factor 3): p90 0.092-0.098 against 0.065, 3.3-3.4 % high traffic.
        assert occ[peak]["p90"] > occ["afternoon"]["p90"]
        assert occ[peak]["high_share"] > 0.015
        assert 0.0 < occ[peak]["edges_ever_high"] < 1.0
        assert occ[peak]["teleports"] <= 8


# ---- errors: one line, non-zero exit, nothing half-written ---------------------------------


def _cli_error(capsys: pytest.CaptureFixture, argv: list[str]) -> str:
    code = main(argv)
    err = capsys.readouterr().err.strip()
    assert code != 0
    assert len(err.splitlines()) == 1, err
    assert err.startswith("edgeroute: error: ")
    return err


def test_cli_missing_scenario_folder(capsys: pytest.CaptureFixture, tmp_path: Path) -> None:
    err = _cli_error(capsys, ["scenario", "info", str(tmp_path / "nowhere")])
    assert "does not exist" in err
    with pytest.raises(ScenarioError, match="does not exist"):
        Scenario.load(tmp_path / "nowhere")


def test_cli_corrupt_net_file(capsys: pytest.CaptureFixture, default_build: Scenario, tmp_path: Path) -> None:
    broken = tmp_path / "broken"
    shutil.copytree(default_build.root, broken)
    text = (broken / "network.net.xml").read_text()
    (broken / "network.net.xml").write_text(text[: len(text) // 2])
    err = _cli_error(capsys, ["scenario", "info", str(broken)])
    assert "cannot read net file" in err


def test_corrupt_scenario_json(tmp_path: Path, default_build: Scenario) -> None:
    broken = tmp_path / "badjson"
    shutil.copytree(default_build.root, broken)
    (broken / "scenario.json").write_text("{not json")
    with pytest.raises(ScenarioError, match="corrupt"):
        Scenario.load(broken)
    (broken / "scenario.json").unlink()
    with pytest.raises(ScenarioError, match="no scenario.json"):
        Scenario.load(broken)


def test_cli_misspelled_period(capsys: pytest.CaptureFixture, default_build: Scenario) -> None:
    err = _cli_error(capsys, ["scenario", "info", str(default_build.root), "--period", "mornin"])
    assert "'morning'" in err and "afternoon" in err and "evening" in err
    with pytest.raises(ScenarioError, match="valid periods"):
        default_build.begin_time("night")


def test_cli_bbox_without_roads(capsys: pytest.CaptureFixture, lust_osm: Path, tmp_path: Path) -> None:
    out = tmp_path / "new" / "empty"
    err = _cli_error(capsys, ["scenario", "build", "--osm", str(lust_osm), "--bbox", "5.0,45.0,5.01,45.01", "--out", str(out)])
    assert "contains no roads" in err
    assert not out.exists() and not (tmp_path / "new").exists()
    assert _no_leftovers(tmp_path) == []


def test_cli_bad_bbox_text_and_corrupt_osm(capsys: pytest.CaptureFixture, tmp_path: Path) -> None:
    out = tmp_path / "s"
    err = _cli_error(capsys, ["scenario", "build", "--osm", str(tmp_path / "x.osm"), "--bbox", "6.0,49.0,6.1", "--out", str(out)])
    assert "four numbers" in err
    assert "only applies to --osm" in _cli_error(capsys, ["scenario", "build", "--default", "--out", str(out), "--bbox", "1,2,3,4"])
    corrupt = tmp_path / "corrupt.osm"
    corrupt.write_text('<osm version="0.6"><node id="1" lat=')
    err = _cli_error(capsys, ["scenario", "build", "--osm", str(corrupt), "--out", str(out)])
    assert "netconvert" in err
    assert not out.exists() and _no_leftovers(tmp_path) == []
    with pytest.raises(ScenarioError, match="lon1 < lon2"):
        build_osm_scenario(corrupt, (6.1, 49.0, 6.0, 49.1), out)
    assert parse_bbox("6.08684, 49.59742,6.09880,49.60582") == LUST_CROP_BBOX


def test_existing_non_scenario_folder_is_not_overwritten(tmp_path: Path) -> None:
    target = tmp_path / "mine"
    target.mkdir()
    (target / "notes.txt").write_text("keep me")
    with pytest.raises(ScenarioError, match="not a scenario folder"):
        build_default_scenario(target, config=QUICK_DEMAND)
    assert (target / "notes.txt").read_text() == "keep me"


def test_a_calibration_that_misses_its_target_by_over_ten_percent_is_named() -> None:
    from simulator_bridge.scenario import calibration_miss

    assert calibration_miss(185.0, 250.0) == (
        "calibrated demand misses its target by -26%: 185 vehicles running on average in the measuring window against "
        "250 wanted; results on this period run lighter than the reference load (more calibration rounds or another "
        "seed may close the gap)"
    )
    assert calibration_miss(226.0, 250.0) is None  # -9.6 %
    assert calibration_miss(275.0, 250.0) is None  # +10 % exactly
    assert "+12%" in (calibration_miss(280.0, 250.0) or "") and "heavier" in (calibration_miss(280.0, 250.0) or "")
    assert calibration_miss(10.0, 0.0) is None
