from __future__ import annotations

import dataclasses
import math

import pytest

from lt3d.errors import UnknownName
from lt3d.taxonomy import available_taxonomies, load_taxonomy, validate

NUSC_RAW_23 = 23


@pytest.mark.parametrize("name", ["nuscenes-lt3d", "nuscenes-detection", "av2-lt3d"])
def test_shipped_taxonomies_are_consistent(name: str) -> None:
    tax = load_taxonomy(name)
    assert validate(tax) == []
    for cls in tax.classes:
        chain = tax.ancestors(cls)
        assert chain[-1] == tax.root and len(chain) == 3  # leaf -> superclass -> root
    assert len(set(tax.classes)) == len(tax.classes)


def test_available() -> None:
    assert set(available_taxonomies()) >= {"nuscenes-lt3d", "nuscenes-detection", "av2-lt3d"}
    with pytest.raises(UnknownName, match="unknown taxonomy"):
        load_taxonomy("coco")


def test_nuscenes_lt3d_facts() -> None:
    tax = load_taxonomy("nuscenes-lt3d")
    assert len(tax.classes) == 18 and tax.classes[0] == "car" and tax.classes[-1] == "barrier"
    assert tax.classes[7] == "emergency_vehicle"  # cls_id 7 in the reference 2D files
    assert tax.eval_order[:6] == ("car", "truck", "bus", "trailer", "construction_vehicle",
                                  "emergency_vehicle")
    assert len(tax.raw_categories) == NUSC_RAW_23
    assert tax.class_of("vehicle.bus.bendy") == tax.class_of("vehicle.bus.rigid") == "bus"
    assert tax.class_of("vehicle.emergency.police") == "emergency_vehicle"
    assert tax.class_of("human.pedestrian.wheelchair") is None
    assert tax.class_of("animal") is None and tax.class_of("static_object.bicycle_rack") is None
    with pytest.raises(UnknownName, match="unknown raw category"):
        tax.class_of("vehicle.spaceship")
    assert tax.parent("bicycle") == "vehicle" and tax.parent("stroller") == "pedestrian"
    assert tax.parent("vehicle") == "object" and tax.parent("object") is None
    assert tax.lca_distance("car", "car") == 0
    assert tax.lca_distance("car", "motorcycle") == 1
    assert tax.lca_distance("debris", "traffic_cone") == 1
    assert tax.lca_distance("child", "barrier") == 2 == tax.lca_distance("barrier", "child")
    assert [len(tax.classes_in_group(g)) for g in ("Many", "Medium", "Few")] == [5, 7, 6]
    assert tax.group_of("construction_worker") == "Medium" and tax.group_of("truck") == "Many"
    assert tax.range_m("barrier") == 30.0 and tax.range_m("adult") == 40.0
    assert tax.range_m("emergency_vehicle") == 50.0
    assert math.isclose(tax.info["barrier"].yaw_period_rad, math.pi)
    assert tax.info["car"].yaw_period_rad == 2 * math.pi
    assert tax.info["traffic_cone"].undefined_tp_errors == ("attr_err", "vel_err", "orient_err")
    assert tax.info["debris"].undefined_tp_errors == ()
    assert set(tax.siblings("adult")) == {"adult", "child", "police_officer",
                                         "construction_worker", "stroller", "personal_mobility"}


def test_nuscenes_detection_facts() -> None:
    tax = load_taxonomy("nuscenes-detection")
    assert len(tax.classes) == 10
    for raw in ("human.pedestrian.adult", "human.pedestrian.child",
                "human.pedestrian.construction_worker", "human.pedestrian.police_officer"):
        assert tax.class_of(raw) == "pedestrian"
    for raw in ("human.pedestrian.stroller", "human.pedestrian.personal_mobility",
                "vehicle.emergency.ambulance", "movable_object.debris"):
        assert tax.class_of(raw) is None
    assert tax.group_of("car") is None


def test_av2_groups_from_counts() -> None:
    tax = load_taxonomy("av2-lt3d")
    assert len(tax.classes) == 26
    assert tax.parent("BICYCLE") == "VULNERABLE"  # unlike nuScenes
    assert tax.parent("MESSAGE_BOARD_TRAILER") == "MOVABLE"
    assert tax.class_of("RAILED_VEHICLE") is None
    assert tax.group_of("DOG") is None
    counts = {"REGULAR_VEHICLE": 900_000, "BUS": 50_000, "DOG": 4_999, "STROLLER": 5_000}
    g = tax.with_groups_from_counts(counts)
    assert g.group_of("REGULAR_VEHICLE") == "Many"
    assert g.group_of("BUS") == "Medium"  # 50k is not > 50k
    assert g.group_of("STROLLER") == "Medium" and g.group_of("DOG") == "Few"
    assert g.group_of("WHEELCHAIR") == "Few"  # absent from counts: 0
    assert "computed from train counts" in g.group_source
    with pytest.raises(ValueError, match="train-count-thresholds"):
        load_taxonomy("nuscenes-lt3d").with_groups_from_counts(counts)


def test_validate_reports_problems() -> None:
    tax = load_taxonomy("nuscenes-lt3d")
    broken = dataclasses.replace(
        tax,
        classes=(*tax.classes, "car"),
        mapping={k: v for k, v in tax.mapping.items() if k != "vehicle.car"},
        info={**tax.info, "bus": dataclasses.replace(tax.info["bus"], parent="vehicles")},
    )
    problems = "\n".join(validate(broken))
    assert "duplicate classes ['car']" in problems
    assert "missing ['vehicle.car']" in problems
    assert "undeclared parent 'vehicles'" in problems
