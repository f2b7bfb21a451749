"""The real nuScenes sample of tests/fixtures/nuscenes_demo, converted to the store's conventions.

The mmdetection3d info file keeps, per camera, ``cam2img`` (K), ``cam2ego`` (ego_SE3_cam) and
``lidar2cam`` (cam_SE3_lidar, which folds in the ego motion between the LiDAR and the image
timestamps), plus ``lidar2ego`` and ``ego2global`` at the LiDAR timestamp. The store keeps, per
camera row, ``global_SE3_ego`` at the image timestamp, which is therefore
``ego2global @ lidar2ego @ inv(lidar2cam) @ inv(cam2ego)``.

The GT boxes are kept in the LiDAR frame as ``[x, y, z_centre, l, w, h, yaw]``, where ``yaw`` is
``yaw_pitch_roll[0]`` of the box rotation in the LiDAR frame: the pitch and roll the vehicle's tilt
adds are dropped. nuScenes boxes are gravity-aligned (yaw only) in the global frame, so the global
rotation is ``Rz(theta)`` with theta the angle whose LiDAR-frame yaw is the recorded one:
with ``M = lidar_R_global``, ``yaw = atan2(M[1] . u, M[0] . u)`` for ``u = (cos theta,
sin theta, 0)``, so ``(M[1] cos yaw - M[0] sin yaw) . u = 0`` (two solutions, theta and
theta + pi; the one closest to the naive ``yaw(global_R_lidar @ Rz(yaw))`` is right). Taking the
naive rotation instead (tilt included twice) moves the projected boxes by up to 25 px.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from lt3d.geometry import SE3, quat_from_yaw, yaw_from_rotmat

INFO = (
    Path(__file__).parents[2] / "fixtures" / "nuscenes_demo"
    / "n015-2018-07-24-11-22-45+0800.info.json"
)
WIDTH, HEIGHT = 1600, 900  # every nuScenes camera image (the fixture's JPEGs are 1600 x 900)


@dataclass(frozen=True)
class DemoSample:
    sample_token: str
    sensor_rows: dict[str, dict[str, Any]]  # channel -> a `sensors` row (store columns)
    box_columns: dict[str, np.ndarray]  # the annotations' box columns, global frame
    labels: np.ndarray  # (N,) mmdet3d 10-class label, -1 for none of them
    global_SE3_lidar: SE3
    lidar2cam: dict[str, np.ndarray]  # channel -> (4, 4) as recorded
    recorded: dict[str, tuple[np.ndarray, np.ndarray]]  # channel -> (box index (R,), bbox (R, 4))
    info: dict[str, Any]


def _pose_columns(prefix: str, pose: SE3) -> dict[str, float]:
    q = pose.quat_wxyz
    t = pose.translation
    return {
        f"{prefix}_tx_m": float(t[0]), f"{prefix}_ty_m": float(t[1]), f"{prefix}_tz_m": float(t[2]),
        f"{prefix}_qw": float(q[0]), f"{prefix}_qx": float(q[1]), f"{prefix}_qy": float(q[2]),
        f"{prefix}_qz": float(q[3]),
    }


def _global_yaw(global_R_lidar: np.ndarray, yaw_lidar: np.ndarray) -> np.ndarray:
    m = global_R_lidar.T  # lidar_R_global
    c, s = np.cos(yaw_lidar), np.sin(yaw_lidar)
    a = m[1, 0] * c - m[0, 0] * s  # (M[1] cos yaw - M[0] sin yaw) . (cos t, sin t, 0) = 0
    b = m[1, 1] * c - m[0, 1] * s
    theta = np.arctan2(-a, b)
    rz = np.zeros((yaw_lidar.shape[0], 3, 3))
    rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1], rz[:, 2, 2] = (
        np.cos(yaw_lidar), -np.sin(yaw_lidar), np.sin(yaw_lidar), np.cos(yaw_lidar), 1.0)
    naive = yaw_from_rotmat(global_R_lidar @ rz)
    return np.where(np.cos(theta - naive) < 0, theta + np.pi, theta)


@pytest.fixture(scope="session")
def demo_sample() -> DemoSample:
    info = json.loads(INFO.read_text())["data_list"][0]
    global_SE3_lidar = SE3.from_matrix(
        np.array(info["ego2global"]) @ np.array(info["lidar_points"]["lidar2ego"]))
    rows: dict[str, dict[str, Any]] = {}
    lidar2cam: dict[str, np.ndarray] = {}
    for ch, im in info["images"].items():
        cam2ego = np.array(im["cam2ego"])
        l2c = np.array(im["lidar2cam"])
        g_e = global_SE3_lidar.matrix @ np.linalg.inv(l2c) @ np.linalg.inv(cam2ego)
        rows[ch] = {
            "channel": ch,
            "sample_token": info["token"],
            "sample_data_token": im["sample_data_token"],
            "timestamp_us": round(im["timestamp"] * 1e6),
            "camera_intrinsic": [float(v) for v in np.array(im["cam2img"]).ravel()],
            "width_px": WIDTH,
            "height_px": HEIGHT,
            **_pose_columns("ego", SE3.from_matrix(g_e)),
            **_pose_columns("sensor", SE3.from_matrix(cam2ego)),
        }
        lidar2cam[ch] = l2c
    b = np.array([i["bbox_3d"] for i in info["instances"]], dtype=np.float64)
    centre = global_SE3_lidar.transform_points(b[:, :3])
    q = quat_from_yaw(_global_yaw(global_SE3_lidar.rotation, b[:, 6]))
    box_columns = {
        "tx_m": centre[:, 0], "ty_m": centre[:, 1], "tz_m": centre[:, 2],
        "length_m": b[:, 3], "width_m": b[:, 4], "height_m": b[:, 5],
        "qw": q[:, 0], "qx": q[:, 1], "qy": q[:, 2], "qz": q[:, 3],
    }
    recorded = {}
    for ch, insts in info["cam_instances"].items():
        # Match each recorded 2D box to its 3D box by the camera-frame centre mmdet3d also keeps
        # (lidar2cam applied to the LiDAR-frame centres reproduces it).
        l2c = lidar2cam[ch]
        cam_centres = b[:, :3] @ l2c[:3, :3].T + l2c[:3, 3]
        rec_centres = np.array([i["bbox_3d"][:3] for i in insts])
        d = np.linalg.norm(rec_centres[:, None, :] - cam_centres[None], axis=2)
        idx = d.argmin(axis=1)
        assert d.min(axis=1).max() < 1e-3, "fixture: a recorded box matches no GT box"
        assert len(set(idx.tolist())) == len(idx), "fixture: two recorded boxes match one GT box"
        recorded[ch] = (idx, np.array([i["bbox"] for i in insts], dtype=np.float64))
    return DemoSample(
        sample_token=info["token"],
        sensor_rows=rows,
        box_columns=box_columns,
        labels=np.array([i["bbox_label_3d"] for i in info["instances"]]),
        global_SE3_lidar=global_SE3_lidar,
        lidar2cam=lidar2cam,
        recorded=recorded,
        info=info,
    )
