from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from lt3d.geometry import (
    SE3,
    poses_from_columns,
    quat_from_yaw,
    quat_to_rotmat,
    rotmat_to_quat,
    yaw_from_quat,
    yaw_from_rotmat,
)

S = math.sqrt(0.5)  # cos(45 deg) = sin(45 deg)


def _random_quats(n: int, seed: int = 0) -> np.ndarray:
    q = np.random.default_rng(seed).normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


@pytest.mark.parametrize(
    ("quat", "rotation"),
    [
        ([1, 0, 0, 0], np.eye(3)),
        # 90 deg about z: x -> y, y -> -x.
        ([S, 0, 0, S], [[0, -1, 0], [1, 0, 0], [0, 0, 1]]),
        # 180 deg about x (w = 0: Shepperd's x branch): y -> -y, z -> -z.
        ([0, 1, 0, 0], [[1, 0, 0], [0, -1, 0], [0, 0, -1]]),
        # 180 deg about y and about z (the y and z branches).
        ([0, 0, 1, 0], [[-1, 0, 0], [0, 1, 0], [0, 0, -1]]),
        ([0, 0, 0, 1], [[-1, 0, 0], [0, -1, 0], [0, 0, 1]]),
        # The nuScenes camera mount (w, x, y, z) = (0.5, -0.5, 0.5, -0.5): camera z (optical
        # axis) -> ego x (forward), camera x (right) -> ego -y, camera y (down) -> ego -z.
        ([0.5, -0.5, 0.5, -0.5], [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]),
    ],
    ids=["identity", "z90", "x180", "y180", "z180", "camera-mount"],
)
def test_quaternion_rotation_pairs(quat: list[float], rotation: Any) -> None:
    np.testing.assert_allclose(quat_to_rotmat(quat), rotation, atol=1e-15)
    np.testing.assert_allclose(rotmat_to_quat(rotation), quat, atol=1e-15)


def test_rotmat_to_quat_round_trip_and_canonical_sign() -> None:
    q = _random_quats(1000)
    back = rotmat_to_quat(quat_to_rotmat(q))
    assert (back[:, 0] >= 0).all()
    np.testing.assert_allclose(back, np.where(q[:, :1] < 0, -q, q), atol=1e-12)
    # Non-unit input is normalised first: 2q is the same rotation.
    np.testing.assert_allclose(quat_to_rotmat(2 * q), quat_to_rotmat(q), atol=1e-15)


def test_yaw() -> None:
    yaw = np.array([0.0, 0.3, -2.0, math.pi / 2, 3.0])
    np.testing.assert_allclose(yaw_from_quat(quat_from_yaw(yaw)), yaw, atol=1e-14)
    # quat_from_yaw(0.3) = (cos 0.15, 0, 0, sin 0.15).
    np.testing.assert_allclose(quat_from_yaw(0.3), [math.cos(0.15), 0, 0, math.sin(0.15)])
    # Yaw is the heading of the rotated x axis: a pitch added after the yaw does not change it.
    pitch = quat_to_rotmat([math.cos(0.1), 0, math.sin(0.1), 0])  # 0.2 rad about y
    assert yaw_from_rotmat(quat_to_rotmat(quat_from_yaw(0.7)) @ pitch) == pytest.approx(0.7)


@pytest.mark.parametrize(
    ("quat", "exception"),
    [
        ([0, 0, 0, 0], "non-zero"),
        ([1, 0, 0], r"shape \(\.\.\., 4\)"),
        ([np.nan, 0, 0, 1], "finite"),
    ],
    ids=["zero", "shape", "nan"],
)
def test_bad_quaternions(quat: list[float], exception: str) -> None:
    with pytest.raises(ValueError, match=exception):
        quat_to_rotmat(quat)


def test_transform_compose_inverse_hand_computed() -> None:
    # a_SE3_b: rotate 90 deg about z, then translate by (1, 2, 3).
    a_SE3_b = SE3.from_quat([S, 0, 0, S], [1, 2, 3])
    # (1, 0, 0) -> R (1, 0, 0) + t = (0, 1, 0) + (1, 2, 3) = (1, 3, 3).
    np.testing.assert_allclose(a_SE3_b.transform_points([[1, 0, 0]]), [[1, 3, 3]], atol=1e-15)
    # b_SE3_c: translate by (0, 0, 10). a_SE3_c maps the origin of c to R (0, 0, 10) + t.
    b_SE3_c = SE3(np.eye(3), [0, 0, 10])
    a_SE3_c = a_SE3_b.compose(b_SE3_c)
    np.testing.assert_allclose(a_SE3_c.translation, [1, 2, 13], atol=1e-15)
    np.testing.assert_allclose(a_SE3_c.matrix, a_SE3_b.matrix @ b_SE3_c.matrix, atol=1e-15)
    # inverse: b_SE3_a maps (1, 3, 3) back to (1, 0, 0).
    np.testing.assert_allclose(
        a_SE3_b.inverse().transform_points([[1, 3, 3]]), [[1, 0, 0]], atol=1e-15)


def test_compose_inverse_round_trip_random() -> None:
    rng = np.random.default_rng(1)
    for q in _random_quats(20, seed=2):
        pose = SE3.from_quat(q, rng.normal(size=3) * 100)
        ident = pose.compose(pose.inverse())
        np.testing.assert_allclose(ident.matrix, np.eye(4), atol=1e-12)
        np.testing.assert_allclose(SE3.from_matrix(pose.matrix).matrix, pose.matrix, atol=0)
        np.testing.assert_allclose(np.abs(pose.quat_wxyz), np.abs(q), atol=1e-12)
        pts = rng.normal(size=(5, 3))
        np.testing.assert_allclose(
            pose.inverse().transform_points(pose.transform_points(pts)), pts, atol=1e-12)


def test_se3_is_frozen_and_copies() -> None:
    r = np.eye(3)
    pose = SE3(r, [0, 0, 0])
    r[0, 0] = 5.0  # the caller's array is copied
    assert pose.rotation[0, 0] == 1.0
    with pytest.raises(ValueError, match="read-only"):
        pose.rotation[0, 0] = 2.0


@pytest.mark.parametrize(
    ("matrix", "exception"),
    [
        (np.eye(3), r"shape \(4, 4\)"),
        (np.diag([1.0, 1.0, 1.0, 2.0]), "last row"),
        (np.diag([2.0, 1.0, 1.0, 1.0]), "orthonormal"),
        (np.diag([-1.0, 1.0, 1.0, 1.0]), "det"),
        (np.full((4, 4), np.nan), "last row"),
    ],
    ids=["shape", "last-row", "scaled", "reflection", "nan"],
)
def test_from_matrix_rejects(matrix: np.ndarray, exception: str) -> None:
    with pytest.raises(ValueError, match=exception):
        SE3.from_matrix(matrix)


def test_from_columns_and_poses_from_columns() -> None:
    row = {"ego_tx_m": 1.0, "ego_ty_m": 2.0, "ego_tz_m": 3.0, "ego_qw": S, "ego_qx": 0.0,
           "ego_qy": 0.0, "ego_qz": S}
    pose = SE3.from_columns(row, "ego")
    np.testing.assert_allclose(pose.matrix, SE3.from_quat([S, 0, 0, S], [1, 2, 3]).matrix)
    cols = {k: np.array([v, v]) for k, v in row.items()}
    r, t = poses_from_columns(cols, "ego")
    assert r.shape == (2, 3, 3) and t.shape == (2, 3)
    np.testing.assert_allclose(r[1], pose.rotation)
    cols["ego_tx_m"][0] = np.nan  # a null translation
    with pytest.raises(ValueError, match="finite"):
        poses_from_columns(cols, "ego")
