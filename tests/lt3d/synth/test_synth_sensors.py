"""LiDAR sweeps, camera images and the GT derived from them (points in boxes, projections)."""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

World = Any  # the tiny_world fixture (conftest.World)


def quat_to_matrix(q: list[float]) -> np.ndarray:
    """Rotation matrix of a wxyz quaternion (written independently of lt3d.synth)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z],
        ]
    )


def _pose(rec: dict) -> tuple[np.ndarray, np.ndarray]:
    return quat_to_matrix(rec["rotation"]), np.asarray(rec["translation"], dtype=np.float64)


def _lidar_points_global(world: World, sd: dict) -> tuple[np.ndarray, np.ndarray]:
    cs = world.index("calibrated_sensor")[sd["calibrated_sensor_token"]]
    ep = world.index("ego_pose")[sd["ego_pose_token"]]
    raw = (world.root / sd["filename"]).read_bytes()
    assert len(raw) % 20 == 0
    pts = np.frombuffer(raw, dtype=np.float32).reshape(-1, 5)
    r_cs, t_cs = _pose(cs)
    r_ep, t_ep = _pose(ep)
    ego = pts[:, :3].astype(np.float64) @ r_cs.T + t_cs
    return ego @ r_ep.T + t_ep, pts


def test_num_lidar_pts_is_the_recount_from_the_sweep(tiny_world: World) -> None:
    sd_by_sample = {
        r["sample_token"]: r for r in tiny_world.tables["sample_data"] if r["fileformat"] == "pcd"
    }
    cache: dict[str, np.ndarray] = {}
    total = 0
    for ann in tiny_world.tables["sample_annotation"]:
        sd = sd_by_sample[ann["sample_token"]]
        if sd["token"] not in cache:
            cache[sd["token"]], _ = _lidar_points_global(tiny_world, sd)
        pts = cache[sd["token"]]
        rot = quat_to_matrix(ann["rotation"])
        local = (pts - np.asarray(ann["translation"])) @ rot
        w, length, h = ann["size"]
        inside = np.all(np.abs(local) <= np.array([length, w, h]) / 2, axis=1)
        assert int(inside.sum()) == ann["num_lidar_pts"], ann["token"]
        total += ann["num_lidar_pts"]
    assert total > 1000


def test_sweeps_look_like_a_32_beam_lidar(tiny_world: World) -> None:
    for sd in tiny_world.tables["sample_data"]:
        if sd["fileformat"] != "pcd":
            continue
        pts_global, pts = _lidar_points_global(tiny_world, sd)
        assert 15_000 < len(pts) < 34_688
        rings = pts[:, 4]
        assert set(np.unique(rings)) <= set(range(32)) and rings.min() == 0
        assert 0 <= pts[:, 3].min() and pts[:, 3].max() <= 255
        dist = np.linalg.norm(pts[:, :3], axis=1)
        assert dist.max() <= 70.5
        # Most returns are from the ground plane (z = 0 in the global frame).
        assert np.mean(np.abs(pts_global[:, 2]) < 0.1) > 0.5
        assert pts_global[:, 2].min() > -0.2


def test_images_are_1600x900_jpegs(tiny_world: World) -> None:
    n = 0
    for sd in tiny_world.tables["sample_data"]:
        if sd["fileformat"] != "jpg":
            continue
        img = cv2.imread(str(tiny_world.root / sd["filename"]), cv2.IMREAD_COLOR)
        assert img is not None and img.shape == (900, 1600, 3)
        assert img.std() > 10  # not a blank frame
        n += 1
    assert n == 6 * len(tiny_world.tables["sample"])


def test_visible_gt_projects_into_an_image(tiny_world: World) -> None:
    """Every fully visible annotation's centre projects inside at least one camera image."""
    cs = tiny_world.index("calibrated_sensor")
    ep = tiny_world.index("ego_pose")
    cams: dict[str, list[dict]] = {}
    for sd in tiny_world.tables["sample_data"]:
        if sd["fileformat"] == "jpg":
            cams.setdefault(sd["sample_token"], []).append(sd)
    checked = 0
    for ann in tiny_world.tables["sample_annotation"]:
        if ann["visibility_token"] != "4":
            continue
        centre = np.asarray(ann["translation"])
        inside_any = False
        for sd in cams[ann["sample_token"]]:
            r_ep, t_ep = _pose(ep[sd["ego_pose_token"]])
            calib = cs[sd["calibrated_sensor_token"]]
            r_cs, t_cs = _pose(calib)
            p_cam = ((centre - t_ep) @ r_ep - t_cs) @ r_cs
            if p_cam[2] <= 0.5:
                continue
            uvw = np.asarray(calib["camera_intrinsic"]) @ p_cam
            u, v = uvw[:2] / uvw[2]
            inside_any |= bool(0 <= u < sd["width"] and 0 <= v < sd["height"])
        assert inside_any, ann["token"]
        checked += 1
    assert checked > 20


def test_visibility_levels_track_points(tiny_world: World) -> None:
    anns = tiny_world.tables["sample_annotation"]
    levels = {a["visibility_token"] for a in anns}
    assert {"1", "4"} <= levels
    pts = np.array([a["num_lidar_pts"] for a in anns])
    vis = np.array([int(a["visibility_token"]) for a in anns])
    assert np.median(pts[vis == 4]) > np.median(pts[vis == 1])


def test_ego_poses_are_level_and_smooth(tiny_world: World) -> None:
    lidar = sorted(
        (r for r in tiny_world.tables["sample_data"] if r["fileformat"] == "pcd"),
        key=lambda r: r["timestamp"],
    )
    ep = tiny_world.index("ego_pose")
    for sd in lidar:
        pose = ep[sd["ego_pose_token"]]
        assert pose["translation"][2] == 0.0
        assert pose["rotation"][1] == 0.0 and pose["rotation"][2] == 0.0
        if sd["next"]:
            nxt = ep[sd["next"]]
            dt = (nxt["timestamp"] - pose["timestamp"]) / 1e6
            speed = np.linalg.norm(np.subtract(nxt["translation"], pose["translation"])) / dt
            assert speed < 16.0
