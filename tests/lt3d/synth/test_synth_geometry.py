"""Geometry kernels of lt3d.synth: poses, rays against boxes, polygons, scan windows."""

from __future__ import annotations

import numpy as np
import pytest

from lt3d.synth.camera import _part_order
from lt3d.synth.catalog import load_catalog
from lt3d.synth.geometry import (
    SE3,
    box_corners,
    clip_polygon,
    points_in_box,
    quat_wxyz_to_matrix,
    ray_box_entry,
    yaw_to_matrix,
    yaw_to_quat_wxyz,
)
from lt3d.synth.lidar import box_beams, box_columns, make_scan_pattern
from lt3d.synth.world import obb_overlap_2d


def test_yaw_quaternion_and_matrix_agree() -> None:
    yaw = np.array([0.0, 0.3, -2.0, np.pi])
    np.testing.assert_allclose(
        quat_wxyz_to_matrix(yaw_to_quat_wxyz(yaw)), yaw_to_matrix(yaw), atol=1e-12
    )
    # 90 degrees about z maps x to y.
    rot = quat_wxyz_to_matrix(np.array([np.sqrt(0.5), 0.0, 0.0, np.sqrt(0.5)]))
    np.testing.assert_allclose(rot @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)


def test_se3_compose_inverse() -> None:
    a = SE3(yaw_to_matrix(np.array([0.4]))[0], np.array([1.0, 2.0, 3.0]))
    b = SE3(yaw_to_matrix(np.array([-1.1]))[0], np.array([-4.0, 0.5, 0.0]))
    p = np.array([[0.3, -0.2, 1.0], [5.0, 6.0, 7.0]])
    np.testing.assert_allclose(
        a.compose(b).transform_points(p), a.transform_points(b.transform_points(p))
    )
    np.testing.assert_allclose(a.inverse().transform_points(a.transform_points(p)), p, atol=1e-12)


@pytest.mark.parametrize(
    ("origin", "direction", "expected"),
    [
        ([-5.0, 0.0, 0.0], [1.0, 0.0, 0.0], 4.0),  # 5 m to the centre, half length 1 m
        ([-5.0, 0.0, 0.0], [-1.0, 0.0, 0.0], np.inf),  # pointing away
        ([-5.0, 3.0, 0.0], [1.0, 0.0, 0.0], np.inf),  # passes beside (half width 2 m)
        ([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], np.inf),  # starts inside
        ([-5.0, 0.0, 0.0], [2.0, 0.0, 0.0], 2.0),  # t in units of the direction's length
        ([-4.0, -4.0, 0.0], [1.0, 1.0, 0.0], 3.0),  # enters through the -x face at (-1, -1)
    ],
)
def test_ray_box_entry(origin: list[float], direction: list[float], expected: float) -> None:
    half = np.array([[1.0, 2.0, 0.5]])
    t = ray_box_entry(np.array([origin]), np.array([direction]), half)
    assert t[0] == pytest.approx(expected)


def test_points_in_box_uses_wlh() -> None:
    centre = np.array([10.0, 0.0, 1.0])
    rot = yaw_to_matrix(np.array([np.pi / 2]))[0]  # length along global y
    pts = np.array([[10.0, 2.2, 1.0], [10.9, 0.0, 1.0], [11.1, 0.0, 1.0], [10.0, 0.0, 2.01]])
    got = points_in_box(pts, centre, rot, np.array([2.0, 4.5, 2.0]))
    assert got.tolist() == [True, True, False, False]


def test_clip_polygon_near_plane() -> None:
    square = np.array([[-1.0, -1.0, -1.0], [1.0, -1.0, -1.0], [1.0, 1.0, 1.0], [-1.0, 1.0, 1.0]])
    clipped = clip_polygon(square, np.array([[0.0, 0.0, 1.0, -0.5]]))  # keep z >= 0.5
    assert len(clipped) == 4
    assert clipped[:, 2].min() == pytest.approx(0.5)
    behind = clip_polygon(square - [0.0, 0.0, 5.0], np.array([[0.0, 0.0, 1.0, -0.5]]))
    assert len(behind) == 0


def test_obb_overlap_2d() -> None:
    def rect(cx: float, cy: float, yaw: float, hl: float, hw: float) -> np.ndarray:
        c, s = np.cos(yaw), np.sin(yaw)
        loc = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
        return loc @ np.array([[c, s], [-s, c]]) + [cx, cy]

    a = np.stack([rect(0, 0, 0, 2, 1)] * 3)
    b = np.stack([rect(3.9, 0, 0, 2, 1), rect(4.1, 0, 0, 2, 1), rect(2.9, 2.9, np.pi / 4, 1, 1)])
    assert obb_overlap_2d(a, b).tolist() == [True, False, False]


def test_scan_windows_contain_every_hitting_ray() -> None:
    """box_columns / box_beams never leave out a ray that hits the box (brute force)."""
    pattern = make_scan_pattern(load_catalog().world)
    rng = np.random.default_rng(0)
    n = 60
    centres = np.stack(
        [rng.uniform(-30, 30, n), rng.uniform(-30, 30, n), rng.uniform(-1.8, 0.5, n)], axis=1
    )
    centres[:, :2] += np.sign(centres[:, :2]) * 2.0  # keep clear of the sensor
    rots = yaw_to_matrix(rng.uniform(-np.pi, np.pi, n))
    half = np.stack(
        [rng.uniform(0.2, 6.0, n), rng.uniform(0.2, 1.5, n), rng.uniform(0.2, 1.8, n)], 1
    )
    corners = box_corners(centres, rots, half)
    first, count = box_columns(corners, pattern)
    beam_first, beam_count = box_beams(corners, pattern)
    dirs = pattern.dirs_lidar
    for i in range(n):
        o_box = (-centres[i]) @ rots[i]
        t = ray_box_entry(
            np.repeat(o_box[None], len(dirs), 0),
            dirs @ rots[i],
            np.repeat(half[i][None], len(dirs), 0),
        )
        hits = np.nonzero(np.isfinite(t))[0]
        cols = hits // pattern.n_beams
        beams = hits % pattern.n_beams
        rel = (cols - first[i]) % pattern.n_columns
        assert np.all(rel < count[i]), i
        assert np.all((beams >= beam_first[i]) & (beams < beam_first[i] + beam_count[i])), i


def test_part_order_stacked_and_side_by_side() -> None:
    # Two parts stacked in z: the one on the camera's side is drawn last.
    offsets = np.array([[0.0, 0.0, 0.25], [0.0, 0.0, 0.75]])
    halves = np.full((2, 3), 0.25)
    assert _part_order(np.array([5.0, 0.0, 2.0]), offsets, halves) == [0, 1]
    assert _part_order(np.array([5.0, 0.0, -2.0]), offsets, halves) == [1, 0]
    side = np.array([[-0.5, 0.0, 0.0], [0.5, 0.0, 0.0]])
    assert _part_order(np.array([-9.0, 1.0, 0.0]), side, halves) == [1, 0]
