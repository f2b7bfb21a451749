from __future__ import annotations

import math
from typing import Any

import numpy as np
import pyarrow as pa
import pytest

from lt3d.geometry import (
    SE3,
    Boxes3D,
    CameraBatch,
    PinholeCamera,
    project_boxes_to_cameras,
    project_corners_cam,
    quat_from_yaw,
)

# fx = fy = 100, principal point (50, 40), image 100 x 80.
K = np.array([[100.0, 0, 50], [0, 100, 40], [0, 0, 1]])
NAN4 = [math.nan] * 4


@pytest.fixture
def cam() -> PinholeCamera:
    """A camera whose frame is the global frame (x right, y down, z forward)."""
    return PinholeCamera(K, SE3.identity(), SE3.identity(), 100, 80, "TEST")


def _box(centre: list[float], size: list[float]) -> Boxes3D:
    return Boxes3D(np.array([centre], float), np.array([size], float), np.array([[1.0, 0, 0, 0]]))


# Boxes are axis-aligned in the camera frame; size = extents along (x, y, z).
CASES = [
    # x, y in [-1, 1], z in [9, 11]: u = 50 + 100 x / z, extremes at z = 9: 50 -/+ 100/9;
    # v = 40 -/+ 100/9.
    ("in-view", [0, 0, 10], [2, 2, 2], {},
     [350 / 9, 260 / 9, 550 / 9, 460 / 9]),
    ("in-view-reference", [0, 0, 10], [2, 2, 2], {"rule": "reference"},
     [350 / 9, 260 / 9, 550 / 9, 460 / 9]),
    ("in-view-truncated", [0, 0, 10], [2, 2, 2], {"rule": "reference", "truncate": True},
     [38, 28, 61, 51]),
    ("in-view-hull", [0, 0, 10], [2, 2, 2], {"hull": True},
     [350 / 9, 260 / 9, 550 / 9, 460 / 9]),
    ("behind", [0, 0, -10], [2, 2, 2], {}, None),
    ("behind-reference", [0, 0, -10], [2, 2, 2], {"rule": "reference"}, None),
    # z in [-2, 20], straddling the camera plane. Reference: only the corners at z = 20 are
    # projected: u = 50 -/+ 100/20, v = 40 -/+ 5 (wrong: the box reaches the camera). Clip: the
    # four z-edges cut at z = 0.1 give u = 50 -/+ 1000, v = 40 -/+ 1000: the whole image.
    ("straddling-clip", [0, 0, 9], [2, 2, 22], {}, [0, 0, 100, 80]),
    ("straddling-clip-hull", [0, 0, 9], [2, 2, 22], {"hull": True}, [0, 0, 100, 80]),
    ("straddling-reference", [0, 0, 9], [2, 2, 22], {"rule": "reference"}, [45, 35, 55, 45]),
    # x in [19, 21]: u from 50 + 1900/11 = 222.7 to 50 + 2100/9 = 283.3, all right of the image.
    ("outside-right", [20, 0, 10], [2, 2, 2], {}, None),
    ("outside-right-reference", [20, 0, 10], [2, 2, 2], {"rule": "reference"}, None),
    # x in [3.5, 5.5]: u from 50 + 350/11 (x = 3.5, z = 11) to 50 + 550/9 = 111.1 -> 100.
    ("partly-outside", [4.5, 0, 10], [2, 2, 2], {}, [50 + 350 / 11, 260 / 9, 100, 460 / 9]),
    ("partly-outside-reference", [4.5, 0, 10], [2, 2, 2], {"rule": "reference"},
     [50 + 350 / 11, 260 / 9, 100, 460 / 9]),
    # A point-like box: every corner projects to (50, 40): zero width.
    ("degenerate", [0, 0, 10], [0, 0, 0], {}, None),
    ("degenerate-reference", [0, 0, 10], [0, 0, 0], {"rule": "reference"}, None),
    # z in [0.2, 0.4]: in front of the 0.1 m near plane, but no corner deeper than 0.5 m.
    # Clip: u = 50 -/+ 100 * 0.1 / 0.2 = [0, 100], v = 40 -/+ 50 -> [0, 80].
    ("shallow-clip", [0, 0, 0.3], [0.2, 0.2, 0.2], {}, [0, 0, 100, 80]),
    ("shallow-reference", [0, 0, 0.3], [0.2, 0.2, 0.2], {"rule": "reference"}, None),
    ("shallow-reference-0m", [0, 0, 0.3], [0.2, 0.2, 0.2],
     {"rule": "reference", "min_depth_m": 0.0}, [0, 0, 100, 80]),
    # Behind the near plane: z in [0.02, 0.08] < 0.1.
    ("behind-near-plane", [0, 0, 0.05], [0.06, 0.06, 0.06], {}, None),
    ("behind-near-plane-near-0.01", [0, 0, 0.05], [0.06, 0.06, 0.06], {"near_m": 0.01},
     [0, 0, 100, 80]),
]


@pytest.mark.parametrize(("centre", "size", "kwargs", "expected"),
                         [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_project_boxes_cases(
    cam: PinholeCamera, centre: list[float], size: list[float], kwargs: dict[str, Any],
    expected: list[float] | None,
) -> None:
    proj = cam.project_boxes(_box(centre, size), **kwargs)
    assert proj.xyxy.shape == (1, 4) and proj.valid.shape == (1,)
    if expected is None:
        assert not proj.valid[0]
        assert np.isnan(proj.xyxy[0]).all()
    else:
        assert proj.valid[0]
        np.testing.assert_allclose(proj.xyxy[0], expected, rtol=0, atol=1e-9)


def _quad(points: list[tuple[float, float]]) -> np.ndarray:
    """Four image points as 8 'corners' at depth 1 (K = I: pixel = (x, y))."""
    p = np.array([[x, y, 1.0] for x, y in points] * 2)
    return p[None]


HULL_CASES = [
    # Parallelogram A(8,-4) B(14,2) C(12,4) D(6,-2) crossing the image's top-right corner
    # (10, 0). Its sides: y = x - 12 (AB), y = x - 8 (DC). Inside the image, y >= 0 and
    # y <= x - 8 give x in [8, 10] and y in [0, x - 8] <= 2.
    ("band-at-corner", [(8, -4), (14, 2), (12, 4), (6, -2)],
     [6, 0, 10, 4], [8, 0, 10, 2]),
    # Parallelogram between y = x - 14 and y = x - 11: inside the image it needs y >= 0, so
    # x >= 11 > 10: it misses the image, although its clamped min/max does not.
    ("band-missing-corner", [(8, -6), (14, 0), (13, 2), (7, -4)],
     [7, 0, 10, 2], None),
    # A square enclosing the image: both give the image.
    ("enclosing", [(-5, -5), (15, -5), (15, 15), (-5, 15)], [0, 0, 10, 10], [0, 0, 10, 10]),
    # Inside the image: both are the min/max.
    ("inside", [(1, 2), (3, 2), (3, 5), (1, 5)], [1, 2, 3, 5], [1, 2, 3, 5]),
]


@pytest.mark.parametrize(("points", "clamped", "hull"), [c[1:] for c in HULL_CASES],
                         ids=[c[0] for c in HULL_CASES])
@pytest.mark.parametrize("rule", ["clip", "reference"])
def test_hull_cut_to_image(
    points: list[tuple[float, float]], clamped: list[float], hull: list[float] | None, rule: Any
) -> None:
    corners = _quad(points)
    loose = project_corners_cam(corners, np.eye(3), 10, 10, rule=rule)
    np.testing.assert_allclose(loose.xyxy[0], clamped, atol=1e-12)
    tight = project_corners_cam(corners, np.eye(3), 10, 10, rule=rule, hull=True)
    if hull is None:
        assert not tight.valid[0] and np.isnan(tight.xyxy[0]).all()
    else:
        assert tight.valid[0]
        np.testing.assert_allclose(tight.xyxy[0], hull, atol=1e-12)


def test_hull_equals_min_max_for_random_boxes_inside_the_image(cam: PinholeCamera) -> None:
    rng = np.random.default_rng(3)
    n = 200
    centre = np.column_stack([rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), rng.uniform(8, 30, n)])
    boxes = Boxes3D(centre, rng.uniform(0.2, 1.5, (n, 3)), quat_from_yaw(rng.uniform(-3, 3, n)))
    a = cam.project_boxes(boxes)
    b = cam.project_boxes(boxes, hull=True)
    inside = a.valid & (a.xyxy[:, 0] > 0) & (a.xyxy[:, 1] > 0) & (a.xyxy[:, 2] < 100) & (
        a.xyxy[:, 3] < 80)
    assert inside.sum() > 50
    np.testing.assert_array_equal(a.xyxy[inside], b.xyxy[inside])
    # Elsewhere the hull's box is inside the clamped one.
    both = a.valid & b.valid
    assert (b.xyxy[both, :2] >= a.xyxy[both, :2] - 1e-9).all()
    assert (b.xyxy[both, 2:] <= a.xyxy[both, 2:] + 1e-9).all()


def test_clip_contains_reference_for_boxes_in_front(cam: PinholeCamera) -> None:
    # For boxes entirely deeper than 0.5 m both rules use the same points.
    rng = np.random.default_rng(4)
    n = 300
    centre = np.column_stack([rng.uniform(-8, 8, n), rng.uniform(-8, 8, n), rng.uniform(3, 30, n)])
    boxes = Boxes3D(centre, rng.uniform(0.2, 2.0, (n, 3)), quat_from_yaw(rng.uniform(-3, 3, n)))
    a = cam.project_boxes(boxes)
    b = cam.project_boxes(boxes, rule="reference")
    np.testing.assert_array_equal(a.valid, b.valid)
    np.testing.assert_allclose(a.xyxy, b.xyxy, atol=1e-9)


def test_project_points_and_nuscenes_mount() -> None:
    # Camera 1.7 m ahead of the ego origin, 1.5 m up, looking forward (nuScenes' mount
    # quaternion); ego at (100, 50, 0) facing +y (yaw 90 deg).
    row = {
        "channel": "CAM_FRONT", "camera_intrinsic": K.ravel().tolist(), "width_px": 100,
        "height_px": 80,
        "sensor_tx_m": 1.7, "sensor_ty_m": 0.0, "sensor_tz_m": 1.5,
        "sensor_qw": 0.5, "sensor_qx": -0.5, "sensor_qy": 0.5, "sensor_qz": -0.5,
        "ego_tx_m": 100.0, "ego_ty_m": 50.0, "ego_tz_m": 0.0,
        "ego_qw": math.sqrt(0.5), "ego_qx": 0.0, "ego_qy": 0.0, "ego_qz": math.sqrt(0.5),
    }
    cam = PinholeCamera.from_sensor_row(row)
    assert cam.channel == "CAM_FRONT"
    # Ego forward is global +y. 10 m ahead of the camera: global (100, 50 + 1.7 + 10, 1.5)
    # -> camera (0, 0, 10) -> the principal point (50, 40). 1 m to the ego's left (global -x)
    # is camera x = -1: u = 50 - 100 / 10 = 40. 1 m up is camera y = -1: v = 30.
    pts = [[100, 61.7, 1.5], [99, 61.7, 1.5], [100, 61.7, 2.5], [100, 40, 1.5]]
    uv, depth = cam.project_points(pts)
    np.testing.assert_allclose(uv[:3], [[50, 40], [40, 40], [50, 30]], atol=1e-9)
    np.testing.assert_allclose(depth, [10, 10, 10, -11.7], atol=1e-9)
    assert np.isnan(uv[3]).all()  # behind the camera


def test_camera_batch_and_all_cameras(cam: PinholeCamera) -> None:
    rng = np.random.default_rng(5)
    cams = [cam]
    for _ in range(3):
        q = rng.normal(size=4)
        cams.append(PinholeCamera(
            K, SE3.from_quat(q, rng.normal(size=3)),
            SE3.from_quat(quat_from_yaw(rng.uniform(-3, 3)), rng.normal(size=3) * 5), 100, 80))
    n = 40
    boxes = Boxes3D(rng.normal(size=(n, 3)) * 8, rng.uniform(0.5, 3, (n, 3)),
                    quat_from_yaw(rng.uniform(-3, 3, n)))
    many = project_boxes_to_cameras(boxes, cams)
    for c, one_cam in enumerate(cams):
        one = one_cam.project_boxes(boxes)
        np.testing.assert_array_equal(many.valid[:, c], one.valid)
        np.testing.assert_allclose(many.xyxy[:, c], one.xyxy, atol=1e-9)
    assert many.valid.any()
    # CameraBatch from sensors-like columns composes the same poses.
    cols: dict[str, Any] = {"camera_intrinsic": np.tile(K.ravel(), (len(cams), 1)),
                            "width_px": [100] * len(cams), "height_px": [80] * len(cams)}
    for prefix, poses in (("ego", [c.global_SE3_ego for c in cams]),
                          ("sensor", [c.ego_SE3_cam for c in cams])):
        for i, a in enumerate("xyz"):
            cols[f"{prefix}_t{a}_m"] = np.array([p.translation[i] for p in poses])
        for i, a in enumerate("wxyz"):
            cols[f"{prefix}_q{a}"] = np.array([p.quat_wxyz[i] for p in poses])
    batch = CameraBatch.from_columns(cols)
    ref = CameraBatch.from_cameras(cams)
    np.testing.assert_allclose(batch.cam_SE3_global_rotation, ref.cam_SE3_global_rotation,
                               atol=1e-12)
    np.testing.assert_allclose(batch.cam_SE3_global_translation,
                               ref.cam_SE3_global_translation, atol=1e-12)


def test_empty_inputs(cam: PinholeCamera) -> None:
    proj = cam.project_boxes(Boxes3D.empty())
    assert proj.xyxy.shape == (0, 4) and proj.valid.shape == (0,)
    many = project_boxes_to_cameras(Boxes3D.empty(), [cam, cam])
    assert many.xyxy.shape == (0, 2, 4) and many.valid.shape == (0, 2)
    none = project_boxes_to_cameras(_box([0, 0, 10], [1, 1, 1]), [])
    assert none.xyxy.shape == (1, 0, 4)


@pytest.mark.parametrize(
    ("kwargs", "exception"),
    [
        ({"rule": "nearest"}, "rule"),
        ({"near_m": 0.0}, "near_m"),
        ({"rule": "reference", "min_depth_m": -1.0}, "min_depth_m"),
    ],
    ids=["unknown-rule", "near-zero", "negative-depth"],
)
def test_project_boxes_rejects(cam: PinholeCamera, kwargs: dict[str, Any], exception: str) -> None:
    with pytest.raises(ValueError, match=exception):
        cam.project_boxes(_box([0, 0, 10], [1, 1, 1]), **kwargs)


@pytest.mark.parametrize(
    ("k", "w", "exception"),
    [
        (np.eye(2), 100, r"shape \(3, 3\)"),
        (np.array([[100.0, 0, 50], [0, 100, 40], [0, 1, 1]]), 100, "last row"),
        (np.array([[-100.0, 0, 50], [0, 100, 40], [0, 0, 1]]), 100, "focal"),
        (K, 0, "positive integer"),
        (K, 10.5, "positive integer"),
    ],
    ids=["k-shape", "k-last-row", "k-negative-focal", "zero-width", "fractional-width"],
)
def test_pinhole_camera_rejects(k: np.ndarray, w: Any, exception: str) -> None:
    with pytest.raises(ValueError, match=exception):
        PinholeCamera(k, SE3.identity(), SE3.identity(), w, 80)


def test_from_sensor_row_rejects_a_lidar_row() -> None:
    row = {"channel": "LIDAR_TOP", "camera_intrinsic": None, "width_px": None, "height_px": None}
    with pytest.raises(ValueError, match="camera_intrinsic"):
        PinholeCamera.from_sensor_row(row)


def test_corners_input_and_bad_shapes(cam: PinholeCamera) -> None:
    box = _box([0, 0, 10], [2, 2, 2])
    a = cam.project_boxes(box)
    b = cam.project_boxes(box.corners())
    np.testing.assert_array_equal(a.xyxy, b.xyxy)
    with pytest.raises(ValueError, match=r"\(N, 8, 3\)"):
        cam.project_boxes(np.zeros((1, 4, 3)))
    batch = CameraBatch.from_cameras([cam])
    with pytest.raises(ValueError, match="camera_index"):
        batch.project_pairs(box.corners(), [1])


def test_camera_batch_from_an_arrow_table() -> None:
    ones, zeros = [1.0, 1.0], [0.0, 0.0]
    cols: dict[str, Any] = {
        "camera_intrinsic": pa.array([K.ravel().tolist()] * 2, type=pa.list_(pa.float64(), 9)),
        "width_px": pa.array([100, 100], pa.int32()), "height_px": pa.array([80, 80], pa.int32()),
    }
    for p in ("ego", "sensor"):
        cols.update({f"{p}_tx_m": [0.0, 1.0], f"{p}_ty_m": [0.0, 1.0], f"{p}_tz_m": [0.0, 1.0],
                     f"{p}_qw": ones, f"{p}_qx": zeros, f"{p}_qy": zeros, f"{p}_qz": zeros})
    table = pa.table(cols)
    batch = CameraBatch.from_columns(table)
    # Ego at (1, 1, 1), camera at (1, 1, 1) in the ego frame, no rotation: cam_SE3_global
    # translates by -(1 + 1) on each axis.
    np.testing.assert_array_equal(batch.cam_SE3_global_translation, [[0, 0, 0], [-2, -2, -2]])
    np.testing.assert_array_equal(batch.width_px, [100, 100])
    lidar = table.set_column(0, "camera_intrinsic",
                             pa.array([K.ravel().tolist(), None], type=pa.list_(pa.float64(), 9)))
    with pytest.raises(ValueError, match="null"):
        CameraBatch.from_columns(lidar)


@pytest.mark.parametrize("hull", [False, True])
@pytest.mark.parametrize("rule", ["clip", "reference"])
def test_corner_at_depth_almost_zero(rule: Any, hull: bool) -> None:
    # Two corners at depth 1e-300 project to +-1e300 px (no overflow warning); the hull's edges
    # from (-0.4, -+0.4) towards (1e300, -+1e300) have slopes -+1, so inside the 10 x 10 image it
    # spans y in [0, 10] near x = 10: the whole image. (Interpolating from the far endpoint would
    # cancel 1e300 - 1e300 and lose that.)
    c = np.array([[[1, 1, 1e-300], [1, -1, 1e-300], [-1, -1, 5], [-1, 1, 5], [2, 2, 5],
                   [2, -2, 5], [-2, -2, 5], [-2, 2, 5]]], dtype=float)
    proj = project_corners_cam(c, np.eye(3), 10, 10, rule=rule, min_depth_m=0.0, hull=hull)
    assert proj.valid[0]
    np.testing.assert_array_equal(proj.xyxy[0], [0, 0, 10, 10])
