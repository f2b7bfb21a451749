"""MMF on Argoverse 2 (issue 5 item 1): 12 m in 3D, the AV2 class whitelist."""

from __future__ import annotations

from lt3d.fusion.api import fuse
from lt3d.fusion.params import load_preset

from .test_fusion import lidar


def test_preset_is_the_reference_rule() -> None:
    p = load_preset("mmf-av2")
    assert (p.method, p.taxonomy, p.mmf_radius_m, p.mmf_distance) == ("mmf", "av2-lt3d", 12.0,
                                                                      "3d")
    assert len(p.mmf_classes) == 14 and "REGULAR_VEHICLE" not in p.mmf_classes


def test_distance_is_3d_and_unlisted_classes_pass() -> None:
    lid = lidar([
        {"cls": "BUS", "score": 0.9, "x": 10.0},             # camera BUS 11.5 m above: kept
        {"cls": "BUS", "score": 0.8, "x": 40.0},             # camera BUS 12.5 m above: dropped
        {"cls": "DOG", "score": 0.7, "x": 10.0},             # no camera DOG: dropped
        {"cls": "REGULAR_VEHICLE", "score": 0.6, "x": 90.0},  # not filtered: passes
    ])
    cam = lidar([
        {"cls": "BUS", "score": 0.5, "x": 10.0, "z": 11.5},
        {"cls": "BUS", "score": 0.5, "x": 40.0, "z": 12.5},  # 0 m apart in the ground plane
    ])
    res = fuse("mmf-av2", lid, None, cam, None)
    kept = res.detections.to_pylist()
    assert [(d["class_name"], d["score"]) for d in kept] == [("BUS", 0.9),
                                                             ("REGULAR_VEHICLE", 0.6)]
    # the nuScenes rule (8 m in the ground plane) would have kept the second BUS
    prov = res.provenance.to_pylist()
    assert [p["source"] for p in prov] == ["passthrough", "passthrough"]
