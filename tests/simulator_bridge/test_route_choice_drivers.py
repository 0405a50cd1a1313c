"""Held-out driver draws and their vehicle-type file (the SUMO runs are in bench/drivers_heldout.py)."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

from simulator_bridge.route_choice_drivers import (
    AGGRESSIVE, AGGRESSIVE_RANGES, NORMAL, NORMAL_RANGES, SUMO_DEFAULTS, draw_drivers, vtype_file,
)


def test_draws_mix_the_classes_and_follow_the_seed() -> None:
    drivers = draw_drivers(12, 16016)
    assert [d.style for d in drivers] == [NORMAL, AGGRESSIVE] * 6
    assert sum(d.preferences is None for d in drivers) == 4  # every third driver has no preference
    assert all((d.preferences is None) == (d.effort_weight == 0.0) for d in drivers)
    assert {d.car_follow_model for d in drivers} <= {"Krauss", "IDM"}
    for d in drivers:
        ranges = AGGRESSIVE_RANGES if d.style == AGGRESSIVE else NORMAL_RANGES
        assert d.vtype == SUMO_DEFAULTS or all(lo <= d.vtype[k] <= hi for k, (lo, hi) in ranges.items()), d
    assert [d.truth() for d in draw_drivers(12, 16016)] == [d.truth() for d in drivers]
    assert [d.truth() for d in draw_drivers(12, 5)] != [d.truth() for d in drivers]


def test_vtype_file_is_sumo_xml_with_one_type_per_driver(tmp_path: Path) -> None:
    drivers = draw_drivers(4, 3)
    root = ET.parse(vtype_file(tmp_path / "types.add.xml", drivers, 4.5)).getroot()
    types = {t.get("id"): t for t in root.iter("vType")}
    assert set(types) == {f"heldout.{d.driver_id}" for d in drivers}
    for d in drivers:
        element = types[f"heldout.{d.driver_id}"]
        assert element.get("carFollowModel") == d.car_follow_model and float(element.get("tau")) == d.vtype["tau"]
        assert (element.get("sigma") is None) == (d.car_follow_model == "IDM")  # IDM has no sigma
