"""Evaluation plumbing on constructed records: paired realized times, strict JSON, atomic files,
the generic policy found by kind, and arguments refused before any simulation starts."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from models.bundle import LoadedBundle, load_bundle
from models.preferences import DPM_V1
from simulator_bridge.errors import EvaluationError
from simulator_bridge.evaluation import evaluate
from simulator_bridge.evaluation.episodes import RequestRecord
from simulator_bridge.evaluation.report import goal_checks, json_safe, render_markdown, write_json, write_records
from simulator_bridge.evaluation.statistics import paired_realized, summarise
from simulator_bridge.scenario import Scenario

REPO = Path(__file__).resolve().parents[2]

GENERIC_GOAL = "generic: realized travel time (s) below shortest distance's"
DPM_GOAL = "dpm-v1: realized travel time against generic"


def record(policy: str, index: int, realized: float | None, delay: float | None = 0.0, *, seed: int = 1, source: int = 0) -> RequestRecord:
    return RequestRecord(
        policy, "evening", seed, f"v{seed}.{index}", source + index, 9, 10.0, 12.0, 100.0, 10.0, 0.5, 1.0,
        satisfaction={"dpm-v1": 0.5}, satisfied_share={"dpm-v1": 0.5}, reward_preference={"dpm-v1": 0.5},
        realized_time=realized, depart_delay=None if realized is None else delay, index=index,
    )  # fmt: skip


def stranding_records(generic: str = "generic") -> list[RequestRecord]:
    """Three requests. Shortest distance and dpm-v1 leave request 2 on the road at the drain limit,
    where the generic model's vehicle arrived after 400 s: the slow one, which their means lose."""
    return [
        record("shortest-distance", 0, 100.0), record("shortest-distance", 1, 120.0, delay=10.0), record("shortest-distance", 2, None),
        record(generic, 0, 90.0), record(generic, 1, 110.0), record(generic, 2, 400.0),
        record("dpm-v1", 0, 95.0), record("dpm-v1", 1, 130.0), record("dpm-v1", 2, None),
    ]  # fmt: skip


@pytest.mark.parametrize("generic", ["generic", "generic-annealed"])
def test_realized_time_goals_compare_the_requests_that_arrived_under_both(generic: str) -> None:
    stats = summarise(stranding_records(generic), {"dpm-v1": DPM_V1}, generic=generic)
    # Each policy's own mean stays, as a description: shortest distance (100 + 120) / 2 = 110 s
    # looks faster than generic's (90 + 110 + 400) / 3 = 200 s only because it lost its slow vehicle.
    assert stats["shortest-distance"]["realized_time_mean_s"] == pytest.approx(110.0)
    assert stats[generic]["realized_time_mean_s"] == pytest.approx(200.0)
    assert stats["dpm-v1"]["realized_time_mean_s"] == pytest.approx(112.5)
    # Paired on requests 0 and 1: generic (90 + 110) / 2 = 100 s against (100 + 120) / 2 = 110 s,
    # from the request 100 s against (100 + 130) / 2 = 115 s; differences -10 and -10 s.
    vs = stats[generic]["realized_vs_shortest"]
    assert vs["baseline"] == "shortest-distance" and vs["pairs"] == 2
    assert (vs["realized_mean_s"], vs["baseline_realized_mean_s"]) == pytest.approx((100.0, 110.0))
    assert (vs["request_to_arrival_mean_s"], vs["baseline_request_to_arrival_mean_s"]) == pytest.approx((100.0, 115.0))
    assert vs["realized_ratio"] == pytest.approx(100.0 / 110.0 - 1.0)
    assert (vs["arrived_share"], vs["baseline_arrived_share"]) == pytest.approx((1.0, 2 / 3))
    assert vs["difference"]["mean_difference"] == pytest.approx(-10.0) and vs["difference"]["ci95"] is None
    # dpm-v1 against generic on the same two: (95 + 130) / 2 = 112.5 s against 100 s, +12.5 %; its
    # own mean (112.5 against 200 s, -44 %) would have passed the +10 % goal.
    dpm = stats["dpm-v1"]["realized_vs_generic"]
    assert dpm["baseline"] == generic and dpm["pairs"] == 2
    assert dpm["realized_ratio"] == pytest.approx(0.125)
    assert "realized_vs_generic" not in stats[generic] and "realized_vs_shortest" not in stats["shortest-distance"]

    checks = {c["goal"]: c for c in goal_checks({"generic_policy": generic, "periods": {"evening": stats}})}
    assert checks[GENERIC_GOAL]["measured"] == pytest.approx(100.0) and checks[GENERIC_GOAL]["met"] is True
    assert checks[GENERIC_GOAL]["bound"] == (
        "< 110.0 (paired on the 2 requests that arrived under both (arrived 100% against 67%); "
        "from the request, with the departure delay: 100.0 against 115.0)"
    )
    assert checks[DPM_GOAL]["measured"] == pytest.approx(0.125) and checks[DPM_GOAL]["met"] is False
    assert checks[DPM_GOAL]["bound"].startswith("<= +10% (paired on the 2 requests that arrived under both (arrived 67% against 100%)")
    # The report's table shows the paired figure beside the own mean, and says which is which.
    text = render_markdown({"scenario": "hand", "seeds": 1, "requests_per_episode": 3, "bundles": [], "generic_policy": generic,
                            "periods": {"evening": stats}, "goals": list(checks.values())})  # fmt: skip
    assert "realized vs generic (paired)" in text and "| +12.5% (2) |" in text and "(baseline)" in text
    assert "vs shortest (means)" in text and "The realized-time goals are paired" in text


def test_a_report_without_its_generic_policy_has_no_generic_goals() -> None:
    # The generic model trained under another id: without the report naming it, nothing is "generic".
    stats = summarise(stranding_records("generic-annealed"), {"dpm-v1": DPM_V1}, generic=None)
    assert "realized_vs_generic" not in stats["dpm-v1"] and "satisfaction_improvement_vs_generic" not in stats["dpm-v1"]
    assert goal_checks({"generic_policy": None, "periods": {"evening": stats}}) == []


def test_paired_realized_with_no_common_arrival_measures_nothing_and_meets_no_goal() -> None:
    mine = [record("generic", 0, None), record("generic", 1, 50.0)]
    theirs = [record("shortest-distance", 0, 60.0), record("shortest-distance", 1, None)]
    vs = paired_realized(mine, theirs)
    assert vs["pairs"] == 0 and math.isnan(vs["realized_mean_s"]) and vs["difference"] is None
    # Unpaired, generic's 50 s would beat shortest distance's 60 s; on no common request it cannot.
    checks = {c["goal"]: c for c in goal_checks({"periods": {"evening": summarise(theirs + mine, {})}})}
    assert checks[GENERIC_GOAL]["met"] is False and math.isnan(checks[GENERIC_GOAL]["measured"])


def test_paired_realized_refuses_requests_that_differ_between_policies() -> None:
    mine = [record("generic", 0, 50.0)]
    theirs = [record("shortest-distance", 0, 60.0, source=3)]
    with pytest.raises(EvaluationError, match=r"request 0 of evening seed 1 went 0->9 under generic but 3->9 under shortest-distance"):
        paired_realized(mine, theirs)


def test_report_json_is_strict_json_with_non_finite_numbers_as_null(tmp_path: Path) -> None:
    doc: dict[str, Any] = {
        "mean": float("nan"), "ratio": float("inf"), "low": -math.inf, "f32": np.float32("nan"), "ok": np.float64(1.5),
        "nested": {"ci95": [float("nan"), 2.0], "pair": (1, float("nan"))}, "count": 3, "name": "x", "none": None,
    }  # fmt: skip
    path = tmp_path / "report.json"
    write_json(path, doc)

    def refuse(constant: str) -> None:
        raise AssertionError(f"{constant} is not JSON")

    loaded = json.loads(path.read_text(), parse_constant=refuse)
    assert loaded == {
        "mean": None, "ratio": None, "low": None, "f32": None, "ok": 1.5,
        "nested": {"ci95": [None, 2.0], "pair": [1, None]}, "count": 3, "name": "x", "none": None,
    }  # fmt: skip
    assert [p.name for p in tmp_path.iterdir()] == ["report.json"]  # no temp file left beside it
    assert json_safe([True, 0]) == [True, 0]  # bools and ints are not floats to map


def test_a_failed_write_leaves_the_previous_report_whole(tmp_path: Path) -> None:
    path = tmp_path / "report.json"
    write_json(path, {"run": 1})
    with pytest.raises(TypeError):
        write_json(path, {"run": 2, "bad": object()})
    assert json.loads(path.read_text()) == {"run": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["report.json"]


def test_requests_csv_carries_the_request_index_for_pairing(tmp_path: Path) -> None:
    path = tmp_path / "requests.csv"
    write_records(path, stranding_records())
    rows = list(csv.DictReader(path.open(newline="")))
    assert [(r["policy"], r["index"]) for r in rows[:4]] == [("shortest-distance", "0"), ("shortest-distance", "1"),
                                                              ("shortest-distance", "2"), ("generic", "0")]  # fmt: skip
    assert rows[2]["realized_time"] == "" and rows[5]["realized_time"] == "400.0"
    assert [p.name for p in tmp_path.iterdir()] == ["requests.csv"]


# ---- evaluate() refuses what it cannot measure, before any SUMO run --------------------------


@pytest.fixture(scope="module")
def scenario(default_scenario_dir: Path) -> Scenario:
    return Scenario.load(default_scenario_dir)


@pytest.fixture(scope="module")
def shipped() -> dict[str, LoadedBundle]:
    return {name: load_bundle(REPO / "bundles" / "default" / f"{name}.bundle") for name in ("generic", "dpm-v1")}


def renamed(bundle: LoadedBundle, new_id: str) -> LoadedBundle:
    return dataclasses.replace(bundle, manifest=bundle.manifest.model_copy(update={"id": new_id}))


@pytest.mark.parametrize(
    ("case", "message"),
    [
        ("same id", r"bundles \['dpm-v1@1', 'dpm-v1@1'\] share the id dpm-v1; give each bundle"),
        ("two generics", r"at most one generic bundle, got \['generic@1', 'generic-b@1'\]"),
        ("baseline name", r"bundle ids \['fastest'\] are also the names of baseline policies"),
        ("no seeds", r"seeds must be an integer >= 1 .* got 0"),
        ("no periods", r"periods is empty"),
        ("period twice", r"name a period twice"),
    ],
)
def test_evaluate_refuses_bad_arguments_before_simulating(
    case: str, message: str, scenario: Scenario, shipped: dict[str, LoadedBundle], tmp_path: Path
) -> None:
    generic, dpm = shipped["generic"], shipped["dpm-v1"]
    bundles, kwargs = [generic, dpm], {}
    if case == "same id":
        bundles = [generic, dpm, dpm]
    elif case == "two generics":
        bundles = [generic, renamed(generic, "generic-b")]
    elif case == "baseline name":
        bundles = [generic, renamed(dpm, "fastest")]
    elif case == "no seeds":
        kwargs = {"seeds": 0}
    elif case == "no periods":
        kwargs = {"periods": ()}
    elif case == "period twice":
        kwargs = {"periods": ("evening", "evening")}
    out = tmp_path / "eval"
    with pytest.raises(EvaluationError, match=message):
        evaluate(scenario, bundles, out, progress=False, **kwargs)
    assert not out.exists()  # refused before writing anything


def test_outputs_do_not_share_a_fixed_temp_name(tmp_path: Path) -> None:
    # The writers used to stage in report.tmp / requests.tmp, so two writers of one folder (or a
    # file of that name) collided there; each write now stages in a fresh temp file of its own.
    for name in ("report.tmp", "requests.tmp"):
        (tmp_path / name).write_text("someone else's")
    write_json(tmp_path / "report.json", {"run": 1})
    write_records(tmp_path / "requests.csv", stranding_records())
    assert (tmp_path / "report.tmp").read_text() == (tmp_path / "requests.tmp").read_text() == "someone else's"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report.json", "report.tmp", "requests.csv", "requests.tmp"]


def test_figures_are_rendered_in_memory_and_written_whole(tmp_path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from simulator_bridge.evaluation.plots import plot_time_diff_cdf
    from simulator_bridge.figures import save_figure

    path = tmp_path / "time_diff_cdf.png"
    plot_time_diff_cdf(stranding_records(), path)
    assert path.read_bytes().startswith(b"\x89PNG\r\n\x1a\n")
    before = path.read_bytes()
    fig, ax = plt.subplots()
    ax.plot([0, 1], [0, 1])
    # A figure that fails while it renders leaves the last good image as it was.
    ax.text(0.5, 0.5, "x").draw = lambda renderer: (_ for _ in ()).throw(RuntimeError("render failed"))  # type: ignore[method-assign]
    with pytest.raises(RuntimeError, match="render failed"):
        save_figure(fig, path)
    plt.close(fig)
    assert path.read_bytes() == before
    with pytest.raises(ValueError, match="no suffix"):
        save_figure(fig, tmp_path / "figure")
    assert [p.name for p in tmp_path.iterdir()] == ["time_diff_cdf.png"]


@pytest.mark.sumo
def test_evaluate_takes_another_networks_bundle_only_behind_the_transfer_flag(default_scenario_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from service.cli import main as cli

    crop_bundle = Path(__file__).resolve().parents[2] / "bundles" / "lust-crop" / "generic.bundle"
    args = ["evaluate", "--scenario", str(default_scenario_dir), "--bundles", str(crop_bundle), "--seeds", "1", "--requests", "3",
            "--periods", "afternoon", "--out", str(tmp_path)]  # fmt: skip
    assert cli(args) == 2
    assert "was trained on network" in capsys.readouterr().err
    assert cli([*args, "--allow-other-network"]) == 0
    report = json.loads((tmp_path / "report.json").read_text())
    assert list(report["transferred"]) == ["generic@2"] and "**Transfer:** generic@2" in (tmp_path / "report.md").read_text()
