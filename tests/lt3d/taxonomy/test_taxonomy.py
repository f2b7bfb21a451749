from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import pytest

from lt3d.errors import UnknownName
from lt3d.taxonomy import (
    available_category_maps,
    available_taxonomies,
    category_map_for_version,
    load_category_map,
    load_taxonomy,
    raw_taxonomies,
    validate,
    validate_category_map,
)

NUSC_RAW_23 = 23
LYFT_TABLES = Path(__file__).parents[2] / "fixtures" / "lyft_v1.01" / "v1.01-train"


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


# -- category maps: another dataset's raw categories onto these classes -----------------------
def test_lyft_map_covers_the_real_lyft_categories() -> None:
    """The map's raw categories are exactly the real Lyft v1.01 category table's names."""
    cmap = load_category_map("lyft")
    real = [c["name"] for c in json.loads((LYFT_TABLES / "category.json").read_text())]
    assert len(real) == 9 and sorted(cmap.raw_categories) == sorted(real)
    assert cmap.dataset == "lyft" and cmap.table_versions == ("v1.01-train", "v1.01-test")
    assert sorted(cmap.mappings) == ["nuscenes-detection", "nuscenes-lt3d"]
    assert validate_category_map(cmap) == []
    for name in cmap.mappings:  # every raw category is mapped or dropped (with a reason), once
        tax = load_taxonomy(name, "lyft")
        assert validate(tax) == []
        assert sorted([*tax.mapping, *tax.dropped]) == sorted(real)
        assert all(why for why in tax.dropped.values())


def test_lyft_mapping_facts() -> None:
    lt3d = load_taxonomy("nuscenes-lt3d", "lyft")
    det = load_taxonomy("nuscenes-detection", categories="lyft")
    same = ("car", "truck", "bus", "bicycle", "motorcycle")
    assert all(lt3d.class_of(c) == det.class_of(c) == c for c in same)
    assert lt3d.class_of("pedestrian") == "adult" and det.class_of("pedestrian") == "pedestrian"
    assert lt3d.class_of("emergency_vehicle") == "emergency_vehicle"
    assert det.class_of("emergency_vehicle") is None  # as the official protocol drops them
    for tax in (lt3d, det):
        assert tax.class_of("animal") is None and tax.class_of("other_vehicle") is None
        with pytest.raises(UnknownName, match="unknown raw category"):
            tax.class_of("vehicle.car")  # a nuScenes name is not a Lyft category
        assert tax.dataset == "lyft" and tax.category_map == "lyft"
    # Everything but the raw mapping is the taxonomy's own.
    own = load_taxonomy("nuscenes-lt3d")
    assert own.category_map is None and own.dataset == "nuscenes"
    assert (lt3d.classes, lt3d.eval_order, lt3d.info, lt3d.groups, lt3d.superclasses) == (
        own.classes, own.eval_order, own.info, own.groups, own.superclasses)
    assert load_taxonomy("nuscenes-lt3d", "nuscenes") is own


def test_category_maps_are_not_taxonomies() -> None:
    assert "lyft" in available_category_maps() and "lyft" not in available_taxonomies()
    assert {"nuscenes", "lyft", "av2"} <= set(raw_taxonomies())
    with pytest.raises(UnknownName, match="'lyft' is a category map"):
        load_taxonomy("lyft")
    with pytest.raises(UnknownName, match="maps lyft raw categories to taxonomy 'av2-lt3d'"):
        load_taxonomy("av2-lt3d", "lyft")
    with pytest.raises(UnknownName, match=r"unknown raw taxonomy 'kitti'.*\['nuscenes', 'lyft'\]"):
        load_taxonomy("nuscenes-lt3d", "kitti")
    with pytest.raises(UnknownName, match="unknown category map"):
        load_category_map("nuscenes")


def test_category_map_chosen_by_version() -> None:
    assert category_map_for_version("v1.01-train") == "lyft"
    assert category_map_for_version("v1.01-test") == "lyft"
    for version in ("v1.0-mini", "v1.0-trainval", "v1.0-test", "v9"):
        assert category_map_for_version(version) is None


def test_validate_category_map_reports_problems() -> None:
    cmap = load_category_map("lyft")
    broken = dataclasses.replace(
        cmap,
        mappings={**cmap.mappings, "nuscenes-lt3d": {**cmap.mappings["nuscenes-lt3d"],
                                                      "car": "sedan"}, "kitti": {}},
        dropped={**cmap.dropped, "kitti": {}},
    )
    problems = "\n".join(validate_category_map(broken))
    assert "unknown taxonomy 'kitti'" in problems
    assert "nuscenes-lt3d: mapping to unknown classes: {'car': 'sedan'}" in problems
