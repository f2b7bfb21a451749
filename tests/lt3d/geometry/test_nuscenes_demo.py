"""Real-data check: projecting a real nuScenes sample's GT into its six cameras reproduces the 2D
boxes mmdetection3d recorded for it (``cam_instances``), through lt3d's public API only.

The fixture (conftest.py) converts the info file's matrices to the store's column conventions
(``sensors`` rows, global box columns); cameras are built with ``PinholeCamera.from_sensor_row``.

Which rule made the recorded boxes: mmdet3d's converter (nuscenes-devkit style) keeps the corners
with depth > 0, takes the convex hull of their projections, cuts it to the image canvas and takes
its bounds; boxes whose centre is behind the camera, or of none of the 10 classes, are not
recorded. Observed here: that rule (``rule="reference", min_depth_m=0, hull=True``) and the
default ``clip`` rule with ``hull=True`` reproduce all 84 recorded boxes to 0.052 px; clamping the
corners' min/max instead (``hull=False``) is as good for the 75 boxes fully in view but off by up
to 54 px for boxes leaving the image near one of its corners.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from lt3d.geometry import Boxes3D, PinholeCamera, project_boxes_to_cameras

CAMS = ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK",
        "CAM_BACK_RIGHT")


def _cameras(demo: Any) -> list[PinholeCamera]:
    return [PinholeCamera.from_sensor_row(demo.sensor_rows[ch]) for ch in CAMS]


def _fully_in_view(cam: PinholeCamera, boxes: Boxes3D) -> np.ndarray:
    uv, depth = cam.project_points(boxes.corners().reshape(-1, 3))
    uv = uv.reshape(-1, 8, 2)
    depth = depth.reshape(-1, 8)
    with np.errstate(invalid="ignore"):
        inside = (uv[..., 0] >= 0) & (uv[..., 0] <= cam.width_px) & (uv[..., 1] >= 0) & (
            uv[..., 1] <= cam.height_px)
    return (depth > 0).all(axis=1) & inside.all(axis=1)


def _errors(demo: Any, **rule: Any) -> tuple[np.ndarray, np.ndarray]:
    """Worst-coordinate error of every recorded box, and whether that box is fully in view."""
    boxes = Boxes3D.from_columns(demo.box_columns)
    errs, full = [], []
    for cam in _cameras(demo):
        idx, bbox = demo.recorded[cam.channel]
        proj = cam.project_boxes(boxes.subset(idx), **rule)
        errs.append(np.abs(proj.xyxy - bbox).max(axis=1))  # NaN where not projected
        full.append(_fully_in_view(cam, boxes.subset(idx)))
    return np.concatenate(errs), np.concatenate(full)


def test_fixture_conversion_reproduces_the_recorded_chain(demo_sample: Any) -> None:
    # cam_SE3_global o global_SE3_lidar must be the recorded lidar2cam: checks the store
    # conventions (ego pose at the image timestamp, extrinsics) and SE3.compose.
    for cam in _cameras(demo_sample):
        cam_SE3_lidar = cam.cam_SE3_global.compose(demo_sample.global_SE3_lidar)
        np.testing.assert_allclose(
            cam_SE3_lidar.matrix, demo_sample.lidar2cam[cam.channel], rtol=0, atol=1e-6)
    assert sum(len(v[0]) for v in demo_sample.recorded.values()) == 84


RULES = [
    pytest.param({}, id="clip-default"),
    pytest.param({"hull": True}, id="clip-hull"),
    pytest.param({"rule": "reference"}, id="reference-0.5m"),
    pytest.param({"rule": "reference", "min_depth_m": 0.0, "hull": True}, id="mmdet3d"),
]


@pytest.mark.parametrize("rule", RULES)
def test_fully_in_view_boxes_match_to_1px(demo_sample: Any, rule: dict[str, Any]) -> None:
    err, full = _errors(demo_sample, **rule)
    assert full.sum() == 75  # of 84 recorded boxes
    assert np.isfinite(err[full]).all()
    assert err[full].max() <= 1.0  # observed: 0.052 px
    assert err[full].max() < 0.1


@pytest.mark.parametrize(
    "rule",
    [
        pytest.param({"hull": True}, id="clip-hull"),
        pytest.param({"rule": "reference", "min_depth_m": 0.0, "hull": True}, id="mmdet3d"),
    ],
)
def test_hull_rules_match_every_recorded_box(demo_sample: Any, rule: dict[str, Any]) -> None:
    err, _ = _errors(demo_sample, **rule)
    assert np.isfinite(err).all()
    assert err.max() < 0.1  # observed: 0.052 px over all 84 boxes


def test_clamped_min_max_overestimates_boxes_leaving_the_image(demo_sample: Any) -> None:
    err, full = _errors(demo_sample)  # clip, hull=False
    assert err[~full].max() > 10.0  # observed: 53.9 px (CAM_FRONT_LEFT, a truck at the edge)
    assert err[full].max() < 0.1


def test_recorded_boxes_are_exactly_those_that_project(demo_sample: Any) -> None:
    boxes = Boxes3D.from_columns(demo_sample.box_columns)
    labelled = demo_sample.labels >= 0  # mmdet3d records only its 10 classes
    for cam in _cameras(demo_sample):
        recorded = set(demo_sample.recorded[cam.channel][0].tolist())
        clip = cam.project_boxes(boxes)
        assert set(np.nonzero(clip.valid & labelled)[0].tolist()) == recorded, cam.channel
        # mmdet3d's own rule projects more boxes (ones beside or behind the camera whose corners
        # with depth > 0 hull the image); it drops those with the centre behind the camera.
        mm = cam.project_boxes(boxes, rule="reference", min_depth_m=0.0, hull=True)
        _, depth = cam.project_points(boxes.center_m)
        assert set(np.nonzero(mm.valid & labelled & (depth > 0))[0].tolist()) == recorded


def test_all_cameras_at_once_equals_one_camera_at_a_time(demo_sample: Any) -> None:
    boxes = Boxes3D.from_columns(demo_sample.box_columns)
    cams = _cameras(demo_sample)
    many = project_boxes_to_cameras(boxes, cams, hull=True)
    assert many.xyxy.shape == (len(boxes), 6, 4) and many.valid.shape == (len(boxes), 6)
    for c, cam in enumerate(cams):
        one = cam.project_boxes(boxes, hull=True)
        np.testing.assert_array_equal(many.valid[:, c], one.valid)
        np.testing.assert_allclose(many.xyxy[:, c], one.xyxy, rtol=0, atol=1e-9)
    # Every labelled box seen by some camera is recorded somewhere, and vice versa.
    seen = many.valid.any(axis=1) & (demo_sample.labels >= 0)
    recorded = set().union(*(set(v[0].tolist()) for v in demo_sample.recorded.values()))
    assert set(np.nonzero(seen)[0].tolist()) == recorded
