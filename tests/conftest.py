"""Shared test fixtures: a builder of small, valid nuScenes v1.0 table sets."""

from __future__ import annotations

import copy
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

FIXTURES = Path(__file__).parent / "fixtures"
T0 = 1532402927647951  # a real nuScenes timestamp (µs)

Tables = dict[str, list[dict[str, Any]]]


def _tok(*parts: object) -> str:
    import hashlib

    return hashlib.md5("/".join(map(str, parts)).encode()).hexdigest()


def minimal_tables() -> Tables:
    """Two scenes (scene-0061 in mini_train, scene-0103 in mini_val), three samples each.

    Each sample has a LIDAR_TOP and a CAM_FRONT key frame, and one LIDAR_TOP sweep follows it.
    Instances: a car moving +x at 10 m/s through all samples of a scene (attribute
    vehicle.moving), an adult seen once (no neighbours: NaN velocity), and a bicycle rack.
    """
    t: Tables = {k: [] for k in (
        "attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map",
        "sample", "sample_annotation", "sample_data", "scene", "sensor", "visibility")}
    t["attribute"] = [
        {"token": _tok("attr", n), "name": n, "description": n}
        for n in ("vehicle.moving", "vehicle.parked", "pedestrian.standing")
    ]
    t["visibility"] = [
        {"token": str(i), "level": lvl, "description": lvl}
        for i, lvl in enumerate(["v0-40", "v40-60", "v60-80", "v80-100"], start=1)
    ]
    cats = ["vehicle.car", "human.pedestrian.adult", "static_object.bicycle_rack"]
    t["category"] = [{"token": _tok("cat", c), "name": c, "description": c} for c in cats]
    t["log"] = [{"token": _tok("log"), "logfile": "log0", "vehicle": "v0",
                 "date_captured": "2018-07-24", "location": "singapore-onenorth"}]
    t["map"] = [{"token": _tok("map"), "log_tokens": [_tok("log")], "category": "semantic_prior",
                 "filename": "maps/m.png"}]
    t["sensor"] = [
        {"token": _tok("sensor", "LIDAR_TOP"), "channel": "LIDAR_TOP", "modality": "lidar"},
        {"token": _tok("sensor", "CAM_FRONT"), "channel": "CAM_FRONT", "modality": "camera"},
    ]
    t["calibrated_sensor"] = [
        {"token": _tok("cs", "LIDAR_TOP"), "sensor_token": _tok("sensor", "LIDAR_TOP"),
         "translation": [0.94, 0.0, 1.84], "rotation": [0.7071067811865476, 0.0, 0.0,
                                                       0.7071067811865476],
         "camera_intrinsic": []},
        {"token": _tok("cs", "CAM_FRONT"), "sensor_token": _tok("sensor", "CAM_FRONT"),
         "translation": [1.70, 0.016, 1.51],
         "rotation": [0.5, -0.5, 0.5, -0.5],
         "camera_intrinsic": [[1266.4, 0.0, 816.3], [0.0, 1266.4, 491.5], [0.0, 0.0, 1.0]]},
    ]
    for s_i, scene in enumerate(["scene-0061", "scene-0103"]):
        sc = _tok("scene", s_i)
        samples = [_tok("sample", s_i, k) for k in range(3)]
        t["scene"].append({"token": sc, "log_token": _tok("log"), "nbr_samples": 3,
                           "first_sample_token": samples[0], "last_sample_token": samples[-1],
                           "name": scene, "description": f"test scene {s_i}"})
        car = _tok("inst", s_i, "car")
        car_anns = [_tok("ann", s_i, "car", k) for k in range(3)]
        for k, sample in enumerate(samples):
            ts = T0 + s_i * 100_000_000 + 500_000 * k
            t["sample"].append({"token": sample, "timestamp": ts, "scene_token": sc,
                                "prev": samples[k - 1] if k else "",
                                "next": samples[k + 1] if k < 2 else ""})
            for ch, off in (("LIDAR_TOP", 0), ("CAM_FRONT", -12_000)):
                ep = _tok("ep", s_i, k, ch)
                t["ego_pose"].append({"token": ep, "timestamp": ts + off,
                                      "translation": [100.0 + 5.0 * k, 200.0, 0.0],
                                      "rotation": [1.0, 0.0, 0.0, 0.0]})
                is_cam = ch.startswith("CAM")
                t["sample_data"].append({
                    "token": _tok("sd", s_i, k, ch), "sample_token": sample, "ego_pose_token": ep,
                    "calibrated_sensor_token": _tok("cs", ch), "timestamp": ts + off,
                    "fileformat": "jpg" if is_cam else "pcd", "is_key_frame": True,
                    "height": 900 if is_cam else 0, "width": 1600 if is_cam else 0,
                    "filename": f"samples/{ch}/{scene}_{k}.{'jpg' if is_cam else 'pcd.bin'}",
                    "prev": "", "next": ""})
            ep = _tok("ep", s_i, k, "sweep")
            t["ego_pose"].append({"token": ep, "timestamp": ts + 250_000,
                                  "translation": [102.5 + 5.0 * k, 200.0, 0.0],
                                  "rotation": [1.0, 0.0, 0.0, 0.0]})
            t["sample_data"].append({
                "token": _tok("sd", s_i, k, "sweep"), "sample_token": sample,
                "ego_pose_token": ep, "calibrated_sensor_token": _tok("cs", "LIDAR_TOP"),
                "timestamp": ts + 250_000, "fileformat": "pcd", "is_key_frame": False,
                "height": 0, "width": 0, "filename": f"sweeps/LIDAR_TOP/{scene}_{k}.pcd.bin",
                "prev": _tok("sd", s_i, k, "LIDAR_TOP"), "next": ""})
            t["sample_annotation"].append({
                "token": car_anns[k], "sample_token": sample, "instance_token": car,
                "visibility_token": "4", "attribute_tokens": [_tok("attr", "vehicle.moving")],
                "translation": [110.0 + 5.0 * k, 205.0, 1.0], "size": [1.9, 4.5, 1.6],
                "rotation": [1.0, 0.0, 0.0, 0.0],
                "prev": car_anns[k - 1] if k else "", "next": car_anns[k + 1] if k < 2 else "",
                "num_lidar_pts": 120 - 10 * k, "num_radar_pts": 2})
        t["instance"].append({"token": car, "category_token": _tok("cat", "vehicle.car"),
                              "nbr_annotations": 3, "first_annotation_token": car_anns[0],
                              "last_annotation_token": car_anns[-1]})
        for name, cat, pos in (("adult", "human.pedestrian.adult", [104.0, 198.0, 0.9]),
                               ("rack", "static_object.bicycle_rack", [95.0, 210.0, 0.5])):
            inst, ann = _tok("inst", s_i, name), _tok("ann", s_i, name)
            t["instance"].append({"token": inst, "category_token": _tok("cat", cat),
                                  "nbr_annotations": 1, "first_annotation_token": ann,
                                  "last_annotation_token": ann})
            t["sample_annotation"].append({
                "token": ann, "sample_token": samples[1], "instance_token": inst,
                "visibility_token": "2", "attribute_tokens": [], "translation": pos,
                "size": [0.6, 0.7, 1.7], "rotation": [0.0, 0.0, 0.0, 1.0], "prev": "",
                "next": "", "num_lidar_pts": 0 if name == "rack" else 15, "num_radar_pts": 0})
    return t


def write_tables(root: Path, tables: Tables, version: str = "v1.0-mini") -> Path:
    folder = root / version
    folder.mkdir(parents=True, exist_ok=True)
    for name, rows in tables.items():
        (folder / f"{name}.json").write_text(json.dumps(rows, indent=0))
    return root


@pytest.fixture
def nusc_tables() -> Callable[[], Tables]:
    """Factory of fresh copies of :func:`minimal_tables`."""
    base = minimal_tables()
    return lambda: copy.deepcopy(base)
