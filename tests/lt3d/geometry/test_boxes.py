from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from lt3d.geometry import BOX_EDGES, SE3, Boxes3D, box_corners, quat_from_yaw

S = math.sqrt(0.5)


def test_corners_axis_aligned_hand_computed() -> None:
    # Centre (10, 20, 1), length 4 (x), width 2 (y), height 1 (z): half sizes (2, 1, 0.5).
    c = box_corners([[10, 20, 1]], [[4, 2, 1]], [[1, 0, 0, 0]])
    assert c.shape == (1, 8, 3)
    expected = [
        [12, 21, 1.5], [12, 19, 1.5], [12, 19, 0.5], [12, 21, 0.5],  # front face, x = 10 + 2
        [8, 21, 1.5], [8, 19, 1.5], [8, 19, 0.5], [8, 21, 0.5],  # rear face, x = 10 - 2
    ]
    np.testing.assert_allclose(c[0], expected, atol=1e-15)


def test_corners_rotated_90_degrees() -> None:
    # Yaw 90 deg: the box's x axis (length) points along global y.
    c = box_corners([[0, 0, 0]], [[4, 2, 1]], [[S, 0, 0, S]])
    # Corner 0 = R (2, 1, 0.5) = (-1, 2, 0.5).
    np.testing.assert_allclose(c[0, 0], [-1, 2, 0.5], atol=1e-15)
    np.testing.assert_allclose(c[0].max(axis=0), [1, 2, 0.5], atol=1e-15)


def test_edges_are_the_twelve_box_edges() -> None:
    rng = np.random.default_rng(0)
    size = np.array([[4.0, 2.0, 1.0]])
    c = box_corners(rng.normal(size=(1, 3)), size, quat_from_yaw(rng.normal(size=1)))[0]
    lengths = np.linalg.norm(c[BOX_EDGES[:, 0]] - c[BOX_EDGES[:, 1]], axis=1)
    # 4 edges of each extent: face edges alternate width/height, front-to-rear are the length.
    np.testing.assert_allclose(lengths, [2, 1, 2, 1, 2, 1, 2, 1, 4, 4, 4, 4], atol=1e-12)
    assert len({tuple(sorted(e)) for e in BOX_EDGES.tolist()}) == 12


def test_boxes3d_from_columns_subset_transform_empty() -> None:
    cols = {"tx_m": [1.0, 2.0], "ty_m": [0.0, 0.0], "tz_m": [0.0, 0.0], "length_m": [4.0, 1.0],
            "width_m": [2.0, 1.0], "height_m": [1.0, 1.0], "qw": [1.0, S], "qx": [0.0, 0.0],
            "qy": [0.0, 0.0], "qz": [0.0, S]}
    boxes = Boxes3D.from_columns(cols)
    assert len(boxes) == 2
    np.testing.assert_array_equal(boxes.size_lwh_m[0], [4, 2, 1])  # (length, width, height)
    one = boxes.subset(np.array([False, True]))
    assert len(one) == 1 and one.center_m[0, 0] == 2.0
    # Moving the boxes moves their corners: corners(T(b)) = T(corners(b)).
    pose = SE3.from_quat([math.cos(0.2), 0.1, 0.0, math.sin(0.2)], [5.0, -3.0, 1.0])
    np.testing.assert_allclose(
        boxes.transform(pose).corners(), pose.transform_points(boxes.corners()), atol=1e-12)
    assert Boxes3D.empty().corners().shape == (0, 8, 3)
    assert len(Boxes3D.empty().transform(pose)) == 0


@pytest.mark.parametrize(
    ("args", "exception"),
    [
        (([[0, 0]], [[1, 1, 1]], [[1, 0, 0, 0]]), r"center_m: expected shape \(N, 3\)"),
        (([[0, 0, 0]], [[1, 1, 1]], [[1, 0, 0]]), r"quat_wxyz: expected shape \(N, 4\)"),
        (([[0, 0, 0]], [[1, -1, 1]], [[1, 0, 0, 0]]), "sizes >= 0"),
        (([[0, 0, 0]], [[1, 1, 1]], [[0, 0, 0, 0]]), "non-zero"),
        (([[np.nan, 0, 0]], [[1, 1, 1]], [[1, 0, 0, 0]]), "finite"),
        (([[0, 0, 0]], [[1, 1, 1], [1, 1, 1]], [[1, 0, 0, 0]]), "one length"),
    ],
    ids=["centre-shape", "quat-shape", "negative-size", "zero-quat", "nan", "lengths"],
)
def test_boxes3d_rejects(args: tuple[Any, Any, Any], exception: str) -> None:
    with pytest.raises(ValueError, match=exception):
        Boxes3D(*args)


def test_degenerate_box_has_coincident_corners() -> None:
    c = Boxes3D(np.array([[1.0, 2.0, 3.0]]), np.zeros((1, 3)), np.array([[1.0, 0, 0, 0]])).corners()
    np.testing.assert_array_equal(c[0], np.tile([1.0, 2.0, 3.0], (8, 1)))
