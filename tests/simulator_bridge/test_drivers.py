"""Synthetic SUMO drivers: formulas, driving styles against the classifier's thresholds, a short
simulated history round-tripped through the trajectory format to the right preferences, and the
`edgeroute drivers` commands with their one-line errors."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from models.behaviour import BehaviourThresholds, classify_traversals
from models.preferences import ATTRIBUTES, VOCABULARY
from models.profiling import NORMAL_SHARE, UNKNOWN, OccupancyLog, ProfilingConfig, profile_trajectory_file
from models.trajectory import read_trajectories
from service.cli import main
from simulator_bridge.drivers import (
    AGGRESSIVE,
    CALM,
    SyntheticDriverConfig,
    calm_probability,
    lateral_acceleration,
    load_truth,
    random_preferences,
    time_headway,
)
from simulator_bridge.scenario import Scenario

DRIVERS = 3
HOURS = 1.0
SEED = 11
MAP_ATTRIBUTES = ("road_type", "lanes", "complexity")
STRONG_CONFIDENCE = 0.99


def test_calm_probability_is_the_share_of_matching_attributes() -> None:
    assert calm_probability(np.array([0, 1, 0, 0]), np.array([0, 2, 0, 1])) == 0.5
    assert calm_probability(np.array([1, 2, 1, 1]), np.array([1, 2, 1, 1])) == 1.0
    assert calm_probability(np.array([1, 2, 1, 1]), np.array([0, 0, 0, 0])) == 0.0


def test_lateral_acceleration_is_speed_times_yaw_rate_across_north() -> None:
    # 350° -> 10° is a 20° turn to the right, not 340° to the left: 10 m/s * 0.349 rad / 0.5 s.
    assert lateral_acceleration(10.0, 350.0, 10.0, 0.5) == pytest.approx(6.981317, rel=1e-6)
    assert lateral_acceleration(10.0, 10.0, 350.0, 0.5) == pytest.approx(-6.981317, rel=1e-6)
    assert lateral_acceleration(12.0, 90.0, 90.0, 0.5) == 0.0


def test_time_headway_is_gap_over_speed_and_infinite_without_leader() -> None:
    assert time_headway(20.0, 10.0) == 2.0
    assert time_headway(-1.0, 10.0) == math.inf  # libsumo's "no leader"
    assert time_headway(5.0, 0.0) == math.inf  # standing: gap / speed says nothing


def test_styles_sit_on_either_side_of_the_classifier_thresholds() -> None:
    thresholds = BehaviourThresholds()
    config = SyntheticDriverConfig()
    calm, aggressive = config.calm, config.aggressive
    assert calm.accel < thresholds.harsh_acceleration_mps2 and calm.decel < -thresholds.harsh_braking_mps2
    assert calm.tau > thresholds.short_headway_s and calm.speed_factor <= thresholds.speeding_factor
    assert aggressive.accel > thresholds.harsh_acceleration_mps2 and aggressive.decel > -thresholds.harsh_braking_mps2
    assert aggressive.tau < thresholds.short_headway_s and aggressive.speed_factor > thresholds.speeding_factor
    # Krauss collides when tau is below the step length.
    assert config.step_length_s <= aggressive.tau


def test_random_preferences_cover_the_vocabulary_and_follow_the_seed() -> None:
    drawn = [random_preferences(np.random.default_rng(seed)) for seed in range(40)]
    for attribute in ATTRIBUTES:
        assert {getattr(p, attribute) for p in drawn} == set(VOCABULARY[attribute])
    assert random_preferences(np.random.default_rng(5)) == random_preferences(np.random.default_rng(5))


@pytest.fixture(scope="module")
def simulated(default_scenario_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("drivers") / "histories"
    code = main(["drivers", "simulate", "--scenario", str(default_scenario_dir), "--drivers", str(DRIVERS),
                 "--hours", str(HOURS), "--seed", str(SEED), "--out", str(out)])
    assert code == 0
    return out


@pytest.fixture(scope="module")
def network(default_scenario_dir: Path):
    return Scenario.load(default_scenario_dir).network


@pytest.mark.sumo
def test_simulate_writes_one_history_and_truth_per_driver(simulated: Path, network) -> None:
    names = sorted(p.name for p in simulated.iterdir())
    expected = sorted([f"driver{i:02d}.csv" for i in range(DRIVERS)] + [f"driver{i:02d}.truth.json" for i in range(DRIVERS)])
    assert names == expected  # and no temp files left behind
    for i in range(DRIVERS):
        truth = load_truth(simulated / f"driver{i:02d}.truth.json")
        records, report = read_trajectories(simulated / f"driver{i:02d}.csv", network)
        assert report.bad_count == 0 and len(records) == truth["records"]
        assert set(truth["behaviour_model"]) >= {"calm", "aggressive", "rule"}
        assert truth["seed"] > 0 and truth["driver"] == f"driver{i:02d}"
        # One monotone clock over many trips; every sample on a road, with its edge's occupancy.
        assert np.all(np.diff(records.timestamp) > 0)
        assert len(records.trip_ids) > 3
        assert np.all((records.occupancy >= 0) & (records.occupancy <= 1))
        assert records.longitudinal_speed.max() > 5.0 and np.isfinite(records.time_headway).any()
        traversals = truth["traversals"]
        assert sum(t["samples"] for t in traversals) == len(records)
        assert {t["mode"] for t in traversals} == {CALM, AGGRESSIVE}
        for t in traversals:  # the mode was drawn with P(calm) = matches / 4
            if t["matches"] == 0:
                assert t["mode"] == AGGRESSIVE
            if t["matches"] == 4:
                assert t["mode"] == CALM


@pytest.mark.sumo
def test_history_round_trips_to_the_hidden_preferences(simulated: Path, network) -> None:
    # The map attributes only: traffic is biased towards "high" under congestion, where an
    # aggressive driver has no room to show it (see docs/trajectories.md, synthetic drivers).
    # The identifier calls an attribute known from 0.9 confidence, so about one in ten of those
    # may be wrong by design; the attributes with strong evidence (0.99) must all be right.
    strong = 0
    correct_labels = total_labels = 0
    for i in range(DRIVERS):
        truth = load_truth(simulated / f"driver{i:02d}.truth.json")
        # These drivers show their preference in how they drive, not where (SUMO routes them by
        # time): the paper's normal-share rule is what can recover it.
        profile, _ = profile_trajectory_file(simulated / f"driver{i:02d}.csv", network, config=ProfilingConfig(method=NORMAL_SHARE))
        for attribute in MAP_ATTRIBUTES:
            if profile.preferences[attribute] != UNKNOWN and profile.confidence[attribute] >= STRONG_CONFIDENCE:
                strong += 1
                assert profile.preferences[attribute] == truth["preferences"][attribute], (i, attribute, profile.describe())
        records, _ = read_trajectories(simulated / f"driver{i:02d}.csv", network)
        mode = {(t["trip"], t["start"]): t["mode"] for t in truth["traversals"]}
        traversals = classify_traversals(records, network)
        for start, aggressive in zip(traversals.start, traversals.aggressive):
            key = (records.trip_ids[records.trip[start]], float(records.timestamp[start]))
            total_labels += 1
            correct_labels += (mode[key] == AGGRESSIVE) == bool(aggressive)
    assert strong >= 3, f"only {strong} map attributes identified with confidence {STRONG_CONFIDENCE}"
    assert correct_labels / total_labels >= 0.9


@pytest.mark.sumo
def test_profile_command_prints_preferences_with_confidence(simulated: Path, default_scenario_dir: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    history = simulated / "driver00.csv"
    assert main(["drivers", "profile", "--trajectories", str(history), "--scenario", str(default_scenario_dir), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert set(data["profile"]["preferences"]) == set(ATTRIBUTES)
    assert data["report"]["bad_count"] == 0
    assert main(["drivers", "profile", "--trajectories", str(history), "--scenario", str(default_scenario_dir)]) == 0
    text = capsys.readouterr().out
    for attribute in ATTRIBUTES:
        assert f"\n{attribute}" in text and "confidence" in text


def _one_line_error(capsys: pytest.CaptureFixture[str], code: int, *needles: str) -> None:
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert err.startswith("edgeroute: error:") and "\n" not in err, err
    for needle in needles:
        assert needle in err, err


def test_simulate_fails_cleanly_on_bad_input(tmp_path: Path, default_scenario_dir: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    code = main(["drivers", "simulate", "--scenario", str(tmp_path / "nowhere"), "--drivers", "2", "--hours", "0.1", "--out", str(out)])
    _one_line_error(capsys, code, "does not exist")
    code = main(["drivers", "simulate", "--scenario", str(default_scenario_dir), "--drivers", "0", "--out", str(out)])
    _one_line_error(capsys, code, "--drivers")
    code = main(["drivers", "simulate", "--scenario", str(default_scenario_dir), "--hours", "-1", "--out", str(out)])
    _one_line_error(capsys, code, "--hours")
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    code = main(["drivers", "simulate", "--scenario", str(default_scenario_dir), "--out", str(blocker)])
    _one_line_error(capsys, code, "is a file")
    assert not out.exists()


def test_profile_fails_cleanly_on_bad_files(tmp_path: Path, default_scenario_dir: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    scenario = ["--scenario", str(default_scenario_dir)]
    code = main(["drivers", "profile", "--trajectories", str(tmp_path / "missing.csv"), *scenario])
    _one_line_error(capsys, code, "does not exist")
    no_columns = tmp_path / "no-columns.csv"
    no_columns.write_text("speed,edge\n1.0,J1_5toJ1_4\n")
    code = main(["drivers", "profile", "--trajectories", str(no_columns), *scenario])
    _one_line_error(capsys, code, "timestamp")
    all_bad = tmp_path / "all-bad.csv"
    all_bad.write_text("timestamp,longitudinal_position,lateral_position,longitudinal_acceleration,lateral_acceleration,"
                       "time_headway,longitudinal_speed,edge\n0,0,0,0,0,,fast,J1_5toJ1_4\n1,0,0,0,0,,1,no-such-edge\n")
    code = main(["drivers", "profile", "--trajectories", str(all_bad), *scenario])
    _one_line_error(capsys, code, "no usable rows", "line 2")
    code = main(["drivers", "profile", "--trajectories", str(tmp_path), *scenario])
    _one_line_error(capsys, code)
    code = main(["drivers", "profile", "--trajectories", str(all_bad), "--scenario", str(tmp_path / "nowhere")])
    _one_line_error(capsys, code, "does not exist")


HEADER = ("timestamp,longitudinal_position,lateral_position,longitudinal_acceleration,lateral_acceleration,"
          "time_headway,longitudinal_speed,edge\n")


def test_profile_exits_nonzero_when_few_rows_are_usable(tmp_path: Path, default_scenario_dir: Path, network,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    # 2 usable rows of 10 (20 %): under the default 50 %, refused with the bad lines named.
    mostly_bad = tmp_path / "mostly-bad.csv"
    rows = [f"{t},0,0,0,0,,{'fast' if t >= 2 else 1},J1_5toJ1_4" for t in range(10)]
    mostly_bad.write_text(HEADER + "\n".join(rows) + "\n")
    scenario = ["--scenario", str(default_scenario_dir)]
    code = main(["drivers", "profile", "--trajectories", str(mostly_bad), *scenario])
    _one_line_error(capsys, code, "only 20.00% of the rows are usable", "line 4", "line 5")
    # A lower share lets it through: the profile is all unknown, but it is made.
    assert main(["drivers", "profile", "--trajectories", str(mostly_bad), *scenario, "--min-usable-share", "0.1", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["report"]["usable_rows"] == 2 and data["profile"]["method"] == "route-choice"
    code = main(["drivers", "profile", "--trajectories", str(mostly_bad), *scenario, "--min-usable-share", "2"])
    _one_line_error(capsys, code, "--min-usable-share")
    log = OccupancyLog(np.array([0.0]), np.zeros((1, 3))).save(tmp_path / "three-edges.npz")
    code = main(["drivers", "profile", "--trajectories", str(mostly_bad), *scenario, "--min-usable-share", "0.1", "--traffic-log", str(log)])
    _one_line_error(capsys, code, "has occupancy of shape (1, 3)")
    # A log of this network is a traffic source: traffic is no longer unknown for want of one.
    good = OccupancyLog(np.array([0.0]), np.zeros((1, network.num_edges))).save(tmp_path / "log.npz")
    assert main(["drivers", "profile", "--trajectories", str(mostly_bad), *scenario, "--min-usable-share", "0.1",
                 "--traffic-log", str(good), "--json"]) == 0
    reasons = json.loads(capsys.readouterr().out)["profile"]["reasons"]
    assert "no traffic source" not in reasons["traffic"] and "only 0 usable trips" in reasons["traffic"]


def test_profile_command_starts_without_torch(tmp_path: Path, default_scenario_dir: Path) -> None:
    history = tmp_path / "two-rows.csv"
    history.write_text(HEADER + "0,0,0,0,0,,1,J1_5toJ1_4\n1,1,0,0,0,,1,J1_5toJ1_4\n")
    script = ("import sys; from service.cli import main; "
              f"code = main(['drivers', 'profile', '--trajectories', {str(history)!r}, '--scenario', {str(default_scenario_dir)!r}]); "
              "print('exit', code, 'torch' in sys.modules, 'libsumo' in sys.modules)")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, check=False)
    assert done.stdout.strip().splitlines()[-1] == "exit 0 False False", done.stdout + done.stderr


def test_truth_files_are_written_whole_and_readable_by_others(tmp_path: Path) -> None:
    import stat

    from simulator_bridge.drivers import _write_json_atomic

    path = tmp_path / "driver00.truth.json"
    _write_json_atomic(path, {"format": 1, "seed": 3})
    assert path.read_text() == '{\n "format": 1,\n "seed": 3\n}\n'
    assert stat.S_IMODE(path.stat().st_mode) == 0o644
    with pytest.raises(TypeError):
        _write_json_atomic(path, {"format": 1, "bad": object()})
    assert json.loads(path.read_text()) == {"format": 1, "seed": 3}  # the previous file, whole
    assert [p.name for p in tmp_path.iterdir()] == ["driver00.truth.json"]
