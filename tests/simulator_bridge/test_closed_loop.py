"""The closed-loop evaluation: its demand is the same for every policy, bad input gets one line,
and a short real run (SUMO, a served node on Redis) writes a complete report with re-plans applied."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from service.cli import main as cli
from simulator_bridge.errors import ClosedLoopError
from simulator_bridge.closed_loop import (
    POLICIES,
    ClosedLoopConfig,
    Episode,
    PlannedTrip,
    TripOutcome,
    episode_demand,
    evaluate_closed_loop,
    paired,
    read_trips,
    scale_trips,
    summarise_episodes,
    trip_time_at_limit,
)
from simulator_bridge.scenario import Scenario

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def scenario(default_scenario_dir: Path) -> Scenario:
    return Scenario.load(default_scenario_dir)


def test_scaling_copies_each_trip_by_the_whole_part_and_draws_the_fraction_per_trip() -> None:
    trips = [PlannedTrip(f"v{n}", float(n), "car", ("a", "b")) for n in range(2000)]
    assert scale_trips(trips, 1.0, seed=1) == trips
    doubled = scale_trips(trips, 2.0, seed=1)
    assert len(doubled) == 4000 and {t.vehicle_id for t in doubled} >= {"v7", "v7.copy1"}
    from service.schemas import ID_PATTERN

    assert all(re.fullmatch(ID_PATTERN, t.vehicle_id) for t in doubled)  # the service takes them as vehicle ids
    heavy = scale_trips(trips, 1.3, seed=1)
    assert 2450 < len(heavy) < 2750  # 2000 + Binomial(2000, 0.3)
    assert heavy == scale_trips(trips, 1.3, seed=1) and heavy != scale_trips(trips, 1.3, seed=2)
    assert [t.depart_s for t in heavy] == sorted(t.depart_s for t in heavy)


def test_every_policy_of_a_seed_routes_the_same_trips_of_the_window(scenario: Scenario) -> None:
    config = ClosedLoopConfig(window_s=300.0, drain_s=60.0)
    demand = episode_demand(scenario, config, 1.0, seed=7, share=0.3)
    start, end = demand.window
    assert start == scenario.reference_time("evening") and end == start + 300.0
    assert all(t.depart_s < end for t in demand.trips)
    in_window = [t for t in demand.trips if t.depart_s >= start]
    assert 0.2 < len(demand.routed) / len(in_window) < 0.4
    assert all(start <= t.depart_s < end for t in demand.routed)
    again = episode_demand(scenario, config, 1.0, seed=7, share=0.3)
    assert again.routed == demand.routed  # the draw depends on the seed and the trip, not on the run
    more = episode_demand(scenario, config, 1.0, seed=7, share=0.6)
    assert {t.vehicle_id for t in demand.routed} <= {t.vehicle_id for t in more.routed}  # shares nest
    everyone = episode_demand(scenario, config, 1.0, seed=7, share=1.0)
    net = scenario.network
    loops = [t for t in in_window if net.edge_from[net.edge_index[t.edges[0]]] == net.edge_to[net.edge_index[t.edges[-1]]]]
    assert everyone.routed == [t for t in in_window if t not in loops]  # a loop has no route to ask for
    assert everyone.background_rerouting == set()
    with_apps = episode_demand(scenario, ClosedLoopConfig(window_s=300.0, background_rerouting_share=0.5), 1.0, seed=7, share=0.3)
    assert not with_apps.background_rerouting & {t.vehicle_id for t in with_apps.routed}
    assert 0.4 < len(with_apps.background_rerouting) / (len(with_apps.trips) - len(with_apps.routed)) < 0.6
    trips = read_trips(next(p for p in scenario.demand_files("evening") if p.name.endswith(".rou.xml")))
    assert trips and all(t.edges and t.type_id for t in trips)


def test_bad_settings_get_one_line_that_says_what_to_change(scenario: Scenario, capsys: pytest.CaptureFixture[str]) -> None:
    for changes, message in (
        ({"policies": ("model", "dijkstra")}, "unknown policy dijkstra: choose from"),
        ({"shares": (0.0, 0.5)}, "must be in (0, 1]"),
        ({"shares": (1.5,)}, "must be in (0, 1]"),
        ({"levels": {}}, "demand level"),
        ({"levels": {"heavy": -1.0}}, "demand level"),
        ({"background_rerouting_share": 2.0}, "background_rerouting_share"),
    ):
        with pytest.raises(ClosedLoopError, match=message.replace("(", r"\(").replace(")", r"\)")):
            ClosedLoopConfig(**changes)  # type: ignore[arg-type]
    args = ["fleet", "evaluate", "--scenario", str(scenario.root), "--bundles", str(REPO / "bundles" / "default")]
    assert cli([*args, "--levels", "calibrated=1.0", "--shares", "0.3,1.2"]) == 2
    assert cli([*args, "--levels", "calibrated=1.0", "--policies", "model,oracle"]) == 2
    assert cli(args) == 2  # no --levels, and the scenario has no heavy level recorded
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("edgeroute: error: ") for line in err), err
    assert "must be in (0, 1]" in err[0] and "unknown policy oracle" in err[1]
    assert "no heavy demand level for period 'evening'" in err[2] and "edgeroute fleet heavy" in err[2]


def _trip(vid: str, routed: bool, departed: float | None, arrived: float | None, scheduled: float = 0.0) -> TripOutcome:
    return TripOutcome(vid, routed, scheduled, departed_s=departed, arrived_s=arrived, eta_first_s=100.0)


def test_measures_count_trips_that_never_arrived_at_the_limit_and_pair_trip_by_trip() -> None:
    mine = Episode("calibrated", 1.0, 1, 0.5, "model", 1000.0,
                   [_trip("a", True, 10.0, 110.0), _trip("b", True, 20.0, None), _trip("c", False, 5.0, 65.0)], 0, 1.0)  # fmt: skip
    theirs = Episode("calibrated", 1.0, 1, 0.5, "fastest", 1000.0,
                     [_trip("a", True, 10.0, 130.0), _trip("b", True, 20.0, 220.0), _trip("c", False, 5.0, 95.0)], 0, 1.0)  # fmt: skip
    assert trip_time_at_limit(mine.trips[1], mine.end_s) == 1000.0  # scheduled at 0, still driving at the limit
    summary = summarise_episodes([mine])
    assert summary["routed"]["trips"] == 2 and summary["routed"]["arrived_share"] == 0.5
    assert summary["routed"]["realized_s"]["mean"] == 100.0
    assert summary["routed"]["eta_error_first"]["median"] == 0.0  # eta 100 s, drove 100 s
    assert summary["city"]["trips"] == 3 and summary["city"]["trip_time_at_limit_s"]["mean"] == pytest.approx((110 + 1000 + 65) / 3)
    versus = paired([mine], [theirs])
    assert versus["realized_s"]["mean_difference_s"] == -20.0 and versus["realized_s"]["trips"] == 1  # only "a" arrived under both
    assert versus["trip_time_at_limit_s"]["mean_difference_s"] == pytest.approx(((110 - 130) + (1000 - 220)) / 2)
    city = paired([mine], [theirs], routed_only=False)
    assert city["trip_time_at_limit_s"]["trips"] == 3


@pytest.mark.sumo
@pytest.mark.redis
def test_a_short_closed_loop_run_applies_replans_and_writes_a_complete_report(
    scenario: Scenario, redis_url: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # A tiny ETA margin makes the node re-plan streaming vehicles, so applied re-plans are certain.
    config = ClosedLoopConfig(
        levels={"calibrated": 1.0}, shares=(0.1,), policies=("model", "fastest", "sumo-rerouting"), seeds=(3,),
        window_s=90.0, drain_s=300.0, service_env={"EDGEROUTE_REPLAN_ETA_MARGIN": "0.01", "EDGEROUTE_REPLAN_COOLDOWN_S": "0"},
    )  # fmt: skip
    report = evaluate_closed_loop(scenario, config, tmp_path, redis_url=redis_url, bundles_dir=REPO / "bundles" / "default", log=lambda _: None)
    for name in ("report.json", "report.md", "trips.csv", "realized_vs_share.png"):
        assert (tmp_path / name).stat().st_size > 0, name
    assert json.loads((tmp_path / "report.json").read_text())["cells"] == json.loads(json.dumps(report["cells"]))
    cells = {c["policy"]: c for c in report["cells"]}
    assert set(cells) == {"model", "fastest", "sumo-rerouting"}
    routed = {p: c["routed"]["trips"] for p, c in cells.items()}
    assert len(set(routed.values())) == 1 and routed["model"] > 0  # the same trips under every policy
    for policy, cell in cells.items():
        assert cell["routed"]["arrived_share"] > 0.5, policy
        assert cell["routed"]["realized_s"]["mean"] > 0 and cell["city"]["trip_time_at_limit_s"]["mean"] > 0
        assert cell["routed"]["eta_error_first"]["n"] > 0, policy  # SUMO's own estimate too
    assert sum(cells["model"]["routed"]["replans_per_vehicle"].values()) > 0  # re-plans were driven
    assert cells["fastest"]["routed"]["replans_per_vehicle"] == {}  # it plans once
    assert cells["model"]["versus"]["fastest"]["routed"]["realized_s"]["trips"] > 0
    assert "sumo-rerouting" in cells["model"]["versus"] and set(POLICIES) >= set(cells)
    assert "| 0.1 | model |" in (tmp_path / "report.md").read_text() and "not served" not in (tmp_path / "report.md").read_text()
    assert all(c["failures"] == 0 and c["routed"]["served_share"] == 1.0 for c in report["cells"])
    # The report says what each node ran; SUMO's rerouting runs none.
    assert cells["model"]["node"]["planner"]["route_choice"] == "model" and cells["fastest"]["node"]["planner"]["load_charge_s"] == 0.0
    assert cells["model"]["node"]["planner"]["load_charge_s"] > 0 and cells["model"]["node"]["models"] and cells["sumo-rerouting"]["node"] is None
    # Resumed: every episode comes from the journal, none runs again, and the report is the same.
    import simulator_bridge.closed_loop as closed_loop

    def must_not_run(*args: object, **kwargs: object) -> None:
        raise AssertionError("a journalled episode ran again")

    monkeypatch.setattr(closed_loop, "run_episode", must_not_run)
    again = evaluate_closed_loop(scenario, config, tmp_path, redis_url=redis_url, bundles_dir=REPO / "bundles" / "default", log=lambda _: None, resume=True)
    assert json.loads(json.dumps(again["cells"])) == json.loads(json.dumps(report["cells"]))
