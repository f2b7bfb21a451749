from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pytest

from lt3d.errors import InputError
from lt3d.geometry import SE3, quat_from_yaw, rotmat_to_quat, yaw_from_rotmat
from lt3d.io.ingest.nuscenes import ingest_nuscenes
from lt3d.io.store import Store
from lt3d.metrics.gt2d import GT_2D, project_gt_2d, split_gt_2d

K = [100.0, 0.0, 50.0, 0.0, 100.0, 40.0, 0.0, 0.0, 1.0]  # fx = fy = 100, centre (50, 40)
# Camera -> ego: looking forward (camera z = ego x, camera x = -ego y, camera y = -ego z) and
# backward (camera z = -ego x, camera x = ego y, camera y = -ego z).
FRONT = rotmat_to_quat(np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]]))
BACK = rotmat_to_quat(np.array([[0.0, 0, -1], [1, 0, 0], [0, -1, 0]]))


def _pose(prefix: str, q: Any, t: Any) -> dict[str, float]:
    out = {f"{prefix}_t{a}_m": float(v) for a, v in zip("xyz", t, strict=True)}
    out.update({f"{prefix}_q{a}": float(v) for a, v in zip("wxyz", q, strict=True)})
    return out


def _sensor(sample: str, channel: str, q: Any, intrinsic: list[float] | None) -> dict[str, Any]:
    return {"sample_token": sample, "sample_data_token": f"sd-{sample}-{channel}",
            "channel": channel, "camera_intrinsic": intrinsic,
            "width_px": 100 if intrinsic else None, "height_px": 80 if intrinsic else None,
            **_pose("ego", [1, 0, 0, 0], [0, 0, 0]), **_pose("sensor", q, [0, 0, 0])}


def _ann(token: str, sample: str, index: int, raw: str, cls: str | None,
         centre: list[float]) -> dict[str, Any]:
    return {"annotation_token": token, "sample_token": sample, "instance_token": f"i-{token}",
            "table_index": index, "raw_category": raw, "class_nuscenes_lt3d": cls,
            "tx_m": centre[0], "ty_m": centre[1], "tz_m": centre[2], "length_m": 2.0,
            "width_m": 2.0, "height_m": 2.0, "qw": 1.0, "qx": 0.0, "qy": 0.0, "qz": 0.0,
            "visibility_level": "v80-100"}


@pytest.fixture
def tiny() -> tuple[pa.Table, pa.Table]:
    """Sample s1: a front and a back camera (and a LiDAR row), ego at the origin, identity pose.

    a-front: 2 m cube 10 m ahead; a-back: 20 m behind; a-animal: dropped by the taxonomy;
    a-other: in sample s2, not projected when only s1 is asked for.
    """
    sensors = pa.Table.from_pylist([
        _sensor("s1", "LIDAR_TOP", [1, 0, 0, 0], None),
        _sensor("s1", "CAM_FRONT", FRONT, K),
        _sensor("s1", "CAM_BACK", BACK, K),
        _sensor("s2", "CAM_FRONT", FRONT, K),
    ]).cast(pa.schema([
        *[pa.field(n, pa.string()) for n in ("sample_token", "sample_data_token", "channel")],
        pa.field("camera_intrinsic", pa.list_(pa.float64(), 9)),
        pa.field("width_px", pa.int32()), pa.field("height_px", pa.int32()),
        *[pa.field(f"{p}_{c}", pa.float64()) for p in ("ego", "sensor")
          for c in ("tx_m", "ty_m", "tz_m", "qw", "qx", "qy", "qz")],
    ]))
    annotations = pa.Table.from_pylist([
        _ann("a-back", "s1", 2, "human.pedestrian.adult", "adult", [-20.0, 0.0, 0.0]),
        _ann("a-front", "s1", 0, "vehicle.car", "car", [10.0, 0.0, 0.0]),
        _ann("a-animal", "s1", 1, "animal", None, [10.0, 0.0, 0.0]),
        _ann("a-other", "s2", 3, "vehicle.car", "car", [10.0, 0.0, 0.0]),
    ])
    return annotations, sensors


def test_tiny_hand_computed(tiny: tuple[pa.Table, pa.Table]) -> None:
    annotations, sensors = tiny
    out = project_gt_2d(annotations, sensors, sample_tokens=["s1"])
    assert out.schema.equals(GT_2D, check_metadata=True)
    rows = out.to_pylist()
    # Ordered by sample, channel name (CAM_BACK < CAM_FRONT), table_index.
    assert [(r["channel"], r["annotation_token"]) for r in rows] == [
        ("CAM_BACK", "a-back"), ("CAM_FRONT", "a-front")]
    back, front = rows
    # a-front in CAM_FRONT: camera x = -ego y in [-1, 1], y = -ego z in [-1, 1], depth 9..11:
    # u = 50 -/+ 100 / 9, v = 40 -/+ 100 / 9.
    assert [front[c] for c in ("x1_px", "y1_px", "x2_px", "y2_px")] == pytest.approx(
        [50 - 100 / 9, 40 - 100 / 9, 50 + 100 / 9, 40 + 100 / 9], abs=1e-9)
    assert front["depth_m"] == pytest.approx(10.0)
    assert front["class_name"] == "car" and front["sample_data_token"] == "sd-s1-CAM_FRONT"
    assert front["instance_token"] == "i-a-front" and front["visibility_level"] == "v80-100"
    # a-back in CAM_BACK: depth 19..21: 50 -/+ 100 / 19.
    assert [back[c] for c in ("x1_px", "y1_px", "x2_px", "y2_px")] == pytest.approx(
        [50 - 100 / 19, 40 - 100 / 19, 50 + 100 / 19, 40 + 100 / 19], abs=1e-9)
    assert back["depth_m"] == pytest.approx(20.0) and back["class_name"] == "adult"
    # Default samples: every sample with a camera row, in order of appearance.
    assert project_gt_2d(annotations, sensors).column("annotation_token").to_pylist() == [
        "a-back", "a-front", "a-other"]


def test_taxonomy_from_raw_category(tiny: tuple[pa.Table, pa.Table]) -> None:
    annotations, sensors = tiny
    no_class = annotations.drop_columns(["class_nuscenes_lt3d"])
    out = project_gt_2d(no_class, sensors, taxonomy="nuscenes-detection", sample_tokens=["s1"])
    assert out.column("class_name").to_pylist() == ["pedestrian", "car"]


def test_empty_results(tiny: tuple[pa.Table, pa.Table]) -> None:
    annotations, sensors = tiny
    assert project_gt_2d(annotations, sensors, sample_tokens=[]).num_rows == 0
    empty = project_gt_2d(annotations.slice(0, 0), sensors)
    assert empty.num_rows == 0 and empty.schema.equals(GT_2D)
    # A box behind every camera plane: no row.
    behind = project_gt_2d(annotations.slice(0, 1), sensors.slice(1, 1))  # a-back, CAM_FRONT
    assert behind.num_rows == 0


# -- the real sample through the store --------------------------------------------------------
INFO = Path(__file__).parents[2] / "fixtures" / "nuscenes_demo" / (
    "n015-2018-07-24-11-22-45+0800.info.json")
LABELS = ["vehicle.car", "vehicle.truck", "vehicle.trailer", "vehicle.bus.rigid",
          "vehicle.construction", "vehicle.bicycle", "vehicle.motorcycle",
          "human.pedestrian.adult", "movable_object.trafficcone", "movable_object.barrier"]


def _tok(*parts: object) -> str:
    return hashlib.md5("/".join(map(str, parts)).encode()).hexdigest()


def _q(r: np.ndarray) -> list[float]:
    return [float(v) for v in rotmat_to_quat(r)]


def _write_nuscenes_tables(info: dict[str, Any], root: Path) -> None:
    """nuScenes v1.0 tables of the demo sample, with each camera's ego pose at its timestamp.

    Real: tokens of sample and sample_data, timestamps, poses, calibration, the 69 boxes (LiDAR
    frame -> global; the global yaw solved so that its LiDAR-frame yaw is the recorded one, see
    tests/lt3d/geometry/conftest.py). Made up: annotation/instance tokens, and one raw category
    per mmdet3d label (label -1 -> animal, which the detection taxonomy drops).
    """
    e2g, l2e = np.array(info["ego2global"]), np.array(info["lidar_points"]["lidar2ego"])
    g_l = e2g @ l2e
    ts = round(info["timestamp"] * 1e6)
    t: dict[str, list[dict[str, Any]]] = {k: [] for k in (
        "attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map",
        "sample", "sample_annotation", "sample_data", "scene", "sensor", "visibility")}
    t["log"] = [{"token": "log", "logfile": "n015-2018-07-24-11-22-45+0800", "vehicle": "n015",
                 "date_captured": "2018-07-24", "location": "singapore-onenorth"}]
    t["map"] = [{"token": "map", "log_tokens": ["log"], "category": "semantic_prior",
                 "filename": "maps/m.png"}]
    t["scene"] = [{"token": "scene", "log_token": "log", "nbr_samples": 1, "name": "scene-0061",
                   "first_sample_token": info["token"], "last_sample_token": info["token"],
                   "description": "demo"}]
    t["sample"] = [{"token": info["token"], "timestamp": ts, "prev": "", "next": "",
                    "scene_token": "scene"}]
    t["visibility"] = [{"token": "4", "level": "v80-100", "description": "v80-100"}]
    t["category"] = [{"token": _tok(c), "name": c, "description": c} for c in [*LABELS, "animal"]]
    sensors = [("LIDAR_TOP", l2e, e2g, [], info["lidar_points"]["lidar_path"], ts, "sd-lidar")]
    for ch, im in info["images"].items():
        cam2ego = np.array(im["cam2ego"])
        g_e = g_l @ np.linalg.inv(np.array(im["lidar2cam"])) @ np.linalg.inv(cam2ego)
        sensors.append((ch, cam2ego, g_e, im["cam2img"], im["img_path"],
                        round(im["timestamp"] * 1e6), im["sample_data_token"]))
    for ch, ext, pose, k, fname, sts, sd in sensors:
        t["sensor"].append({"token": f"s-{ch}", "channel": ch,
                            "modality": "lidar" if ch == "LIDAR_TOP" else "camera"})
        t["calibrated_sensor"].append({"token": f"cs-{ch}", "sensor_token": f"s-{ch}",
                                       "translation": ext[:3, 3].tolist(),
                                       "rotation": _q(ext[:3, :3]), "camera_intrinsic": k})
        t["ego_pose"].append({"token": f"ep-{ch}", "timestamp": sts,
                              "rotation": _q(pose[:3, :3]), "translation": pose[:3, 3].tolist()})
        t["sample_data"].append({
            "token": sd, "sample_token": info["token"], "ego_pose_token": f"ep-{ch}",
            "calibrated_sensor_token": f"cs-{ch}", "timestamp": sts, "is_key_frame": True,
            "fileformat": "pcd" if ch == "LIDAR_TOP" else "jpg",
            "height": 0 if ch == "LIDAR_TOP" else 900, "width": 0 if ch == "LIDAR_TOP" else 1600,
            "filename": f"samples/{ch}/{fname}", "prev": "", "next": ""})
    m = g_l[:3, :3].T  # lidar_R_global
    for i, inst in enumerate(info["instances"]):
        x, y, z, length, width, height, yaw = inst["bbox_3d"]
        a, b = m[1, 0] * math.cos(yaw) - m[0, 0] * math.sin(yaw), (
            m[1, 1] * math.cos(yaw) - m[0, 1] * math.sin(yaw))
        theta = math.atan2(-a, b)
        rz = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0],
                       [0, 0, 1]])
        if math.cos(theta - float(yaw_from_rotmat(g_l[:3, :3] @ rz))) < 0:
            theta += math.pi
        label = inst["bbox_label_3d"]
        raw = LABELS[label] if label >= 0 else "animal"
        t["instance"].append({"token": f"inst-{i}", "category_token": _tok(raw),
                              "nbr_annotations": 1, "first_annotation_token": f"ann-{i}",
                              "last_annotation_token": f"ann-{i}"})
        t["sample_annotation"].append({
            "token": f"ann-{i}", "sample_token": info["token"], "instance_token": f"inst-{i}",
            "visibility_token": "4", "attribute_tokens": [],
            "translation": SE3.from_matrix(g_l).transform_points([x, y, z]).tolist(),
            "size": [width, length, height], "rotation": quat_from_yaw(theta).tolist(),
            "prev": "", "next": "", "num_lidar_pts": inst["num_lidar_pts"],
            "num_radar_pts": inst["num_radar_pts"]})
    folder = root / "v1.0-mini"
    folder.mkdir(parents=True)
    for name, rows in t.items():
        (folder / f"{name}.json").write_text(json.dumps(rows))


def test_real_sample_reproduces_recorded_2d_boxes(tmp_path: Path) -> None:
    info = json.loads(INFO.read_text())["data_list"][0]
    _write_nuscenes_tables(info, tmp_path / "src")
    res = ingest_nuscenes(tmp_path / "src", "v1.0-mini", tmp_path / "store")
    ds = Store(tmp_path / "store").open_dataset(res.name)
    out = split_gt_2d(ds, "mini_train", taxonomy="nuscenes-detection")
    got = {(r["channel"], int(r["annotation_token"][4:])): r for r in out.to_pylist()}
    # The recorded boxes, matched to their 3D box by the camera-frame centre mmdet3d keeps.
    b = np.array([i["bbox_3d"] for i in info["instances"]])
    recorded = {}
    for ch, insts in info["cam_instances"].items():
        l2c = np.array(info["images"][ch]["lidar2cam"])
        centres = b[:, :3] @ l2c[:3, :3].T + l2c[:3, 3]
        for inst in insts:
            d = np.linalg.norm(centres - np.array(inst["bbox_3d"][:3]), axis=1)
            assert d.min() < 1e-3
            recorded[(ch, int(d.argmin()))] = (inst["bbox"], inst["depth"])
    assert len(recorded) == 84
    # Exactly the recorded (camera, box) pairs, each to 0.1 px (observed 0.052 px) and its
    # centre depth to 1 mm.
    assert set(got) == set(recorded)
    worst = 0.0
    for key, (bbox, depth) in recorded.items():
        row = got[key]
        xyxy = [row["x1_px"], row["y1_px"], row["x2_px"], row["y2_px"]]
        worst = max(worst, float(np.abs(np.subtract(xyxy, bbox)).max()))
        assert row["depth_m"] == pytest.approx(depth, abs=1e-3)
    assert worst < 0.1
    assert {r["class_name"] for r in got.values()} <= {
        "car", "truck", "bus", "construction_vehicle", "bicycle", "motorcycle", "pedestrian",
        "traffic_cone", "barrier"}
    with pytest.raises(InputError, match="split 'val'"):
        split_gt_2d(ds, "val")
