"""The one default-size world: category coverage and realism the evaluation relies on.

How long it takes to generate is measured by ``bench/synth_time.py``, not asserted here.
"""

from __future__ import annotations

import json
import tomllib
from importlib import resources
from pathlib import Path

import numpy as np

from lt3d.synth import generate


def test_default_world(tmp_path: Path) -> None:
    summary = generate(tmp_path)  # 10 scenes x 20 samples, seed 0 (its time: bench/synth_time.py)

    taxonomy = tomllib.loads(
        resources.files("lt3d.taxonomy").joinpath("data/nuscenes-lt3d.toml").read_text("utf-8")
    )
    raw_categories = taxonomy["raw_categories"]
    assert summary["version"] == "v1.0-mini"
    assert {k: len(v["scenes"]) for k, v in summary["splits"].items()} == {
        "mini_train": 8,
        "mini_val": 2,
    }
    instances = summary["counts"]["instances_per_category"]
    assert set(instances) == set(raw_categories)
    for name in raw_categories:
        assert instances[name] >= 2, name
        for split in summary["splits"].values():
            assert split["instances_per_category"][name] >= 1, name
    # Long tail: cars dominate, the rare classes stay rare.
    total = sum(instances.values())
    assert instances["vehicle.car"] / total > 0.3
    assert instances["vehicle.car"] > 5 * instances["vehicle.truck"] / 2
    assert instances["vehicle.emergency.ambulance"] < instances["vehicle.bus.rigid"] + 5

    root = tmp_path / summary["version"]
    tables = {
        n: json.loads((root / f"{n}.json").read_text())
        for n in (
            "sample_annotation",
            "instance",
            "category",
            "sample",
            "sample_data",
            "ego_pose",
            "scene",
        )
    }
    category = {c["token"]: c["name"] for c in tables["category"]}
    inst_cat = {i["token"]: category[i["category_token"]] for i in tables["instance"]}
    sample = {s["token"]: s for s in tables["sample"]}
    scene_name = {s["token"]: s["name"] for s in tables["scene"]}
    ego = {e["token"]: e for e in tables["ego_pose"]}
    lidar_pose = {
        sd["sample_token"]: ego[sd["ego_pose_token"]]
        for sd in tables["sample_data"]
        if sd["fileformat"] == "pcd"
    }
    anns = {a["token"]: a for a in tables["sample_annotation"]}
    val_scenes = set(summary["splits"]["mini_val"]["scenes"])
    eval_gt: dict[str, int] = {}
    dists, zero_pts = [], 0
    for a in anns.values():
        name = inst_cat[a["instance_token"]]
        pose = lidar_pose[a["sample_token"]]
        dist = float(np.hypot(*np.subtract(a["translation"][:2], pose["translation"][:2])))
        dists.append(dist)
        zero_pts += a["num_lidar_pts"] == 0
        cls = taxonomy["mapping"].get(name)
        in_val = scene_name[sample[a["sample_token"]]["scene_token"]] in val_scenes
        if cls and in_val and a["num_lidar_pts"] > 0 and dist < taxonomy["class"][cls]["range_m"]:
            eval_gt[cls] = eval_gt.get(cls, 0) + 1
        # Velocities from prev / next positions are realistic for the class.
        if a["next"]:
            nxt = anns[a["next"]]
            dt = (
                sample[nxt["sample_token"]]["timestamp"] - sample[a["sample_token"]]["timestamp"]
            ) / 1e6
            speed = float(np.hypot(*np.subtract(nxt["translation"][:2], a["translation"][:2]))) / dt
            limit = 20.0 if name.startswith("vehicle.") else 6.0
            assert speed < limit, (name, speed)
            if name.startswith("movable_object.") or name == "static_object.bicycle_rack":
                assert speed == 0.0
    # Every LT3D class has evaluable GT in the val split (points > 0, inside its range).
    assert set(eval_gt) == set(taxonomy["classes"]), set(taxonomy["classes"]) - set(eval_gt)
    d = np.asarray(dists)
    assert np.mean(d < 60.0) > 0.9
    assert np.mean((d >= 30.0) & (d < 50.0)) > 0.2
    assert 0 < zero_pts < 0.35 * len(d)
    levels = summary["counts"]["annotations_per_visibility"]
    assert all(levels[k] > 0 for k in "1234") and levels["4"] > levels["1"]
    per_sample = len(anns) / len(sample)
    assert 20 < per_sample < 60  # nuScenes has about 34 annotations per keyframe
