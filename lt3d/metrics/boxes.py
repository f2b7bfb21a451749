"""Struct-of-arrays containers for the boxes an evaluation compares."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lt3d.typing import NDArrayBool, NDArrayF64, NDArrayI64


@dataclass(frozen=True)
class EvalBoxes:
    """Boxes in the global frame, in the devkit's list order.

    Attributes:
        sample: (N,) index of the box's sample in the evaluated split (split sample order).
        order: (N,) position of the box in the concatenated reference list (predictions: the
            submission's sample order then list order; GT: sample order then table order).
        index_in_sample: (N,) position within the sample's list.
        cls: (N,) class code, an index into the preset's ``class_names``.
        score: (N,) detection score (NaN for GT).
        xyz: (N, 3) centre, metres.
        wlh: (N, 3) size as nuScenes orders it: width, length, height, metres.
        quat: (N, 4) rotation, (w, x, y, z).
        vel: (N, 2) velocity (vx, vy), m/s, NaN where undefined.
        attr: (N,) attribute code (index into the preset's attributes), -1 for none ('').
        num_pts: (N,) lidar + radar points (GT); -1 for predictions.
        ego_dist: (N,) BEV distance to the ego at the sample's LIDAR_TOP key frame, metres.
    """

    sample: NDArrayI64
    order: NDArrayI64
    index_in_sample: NDArrayI64
    cls: NDArrayI64
    score: NDArrayF64
    xyz: NDArrayF64
    wlh: NDArrayF64
    quat: NDArrayF64
    vel: NDArrayF64
    attr: NDArrayI64
    num_pts: NDArrayI64
    ego_dist: NDArrayF64

    def __len__(self) -> int:
        return int(self.sample.shape[0])

    def subset(self, mask: NDArrayBool | NDArrayI64) -> EvalBoxes:
        """The boxes selected by a boolean mask or an index array."""
        return EvalBoxes(
            sample=self.sample[mask],
            order=self.order[mask],
            index_in_sample=self.index_in_sample[mask],
            cls=self.cls[mask],
            score=self.score[mask],
            xyz=self.xyz[mask],
            wlh=self.wlh[mask],
            quat=self.quat[mask],
            vel=self.vel[mask],
            attr=self.attr[mask],
            num_pts=self.num_pts[mask],
            ego_dist=self.ego_dist[mask],
        )


def ego_distance(xyz: NDArrayF64, ego_xyz: NDArrayF64) -> NDArrayF64:
    """BEV distance of box centres to the ego, as the devkit computes it.

    ``ego_translation = box.translation - ego.translation``, then
    ``sqrt(sum(ego_translation[:2] ** 2))`` (x*x + y*y, then the square root).

    Args:
        xyz: (N, 3) box centres, global frame.
        ego_xyz: (N, 3) ego position of each box's sample, global frame.

    Returns:
        (N,) distances in metres.
    """
    dx = xyz[:, 0] - ego_xyz[:, 0]
    dy = xyz[:, 1] - ego_xyz[:, 1]
    return np.asarray(np.sqrt(dx * dx + dy * dy), dtype=np.float64)


def yaw_of(quat: NDArrayF64) -> NDArrayF64:
    """Yaw of (w, x, y, z) quaternions as the devkit's ``quaternion_yaw`` computes it.

    pyquaternion normalises a quaternion (only when ``|1 - |q|^2| >= 1e-14``) before building the
    rotation matrix; yaw = ``arctan2(R[1, 0], R[0, 0])`` with
    ``R[1, 0] = 2 (x y + w z)`` and ``R[0, 0] = w^2 + x^2 - y^2 - z^2``.

    Args:
        quat: (N, 4) quaternions.

    Returns:
        (N,) yaw in radians.
    """
    q = np.asarray(quat, dtype=np.float64)
    ss = q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1] + q[:, 2] * q[:, 2] + q[:, 3] * q[:, 3]
    norm = np.sqrt(ss)
    renorm = (np.abs(1.0 - ss) >= 1e-14) & (norm > 0)
    q = np.where(renorm[:, None], q / np.where(norm > 0, norm, 1.0)[:, None], q)
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    r10 = 2 * (x * y + w * z)
    r00 = w * w + x * x - y * y - z * z
    return np.asarray(np.arctan2(r10, r00), dtype=np.float64)


def rotation_matrices(quat: NDArrayF64) -> NDArrayF64:
    """(N, 3, 3) rotation matrices of (w, x, y, z) quaternions (normalised first)."""
    q = np.asarray(quat, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    r = np.empty((q.shape[0], 3, 3))
    r[:, 0, 0] = 1 - 2 * (y * y + z * z)
    r[:, 0, 1] = 2 * (x * y - w * z)
    r[:, 0, 2] = 2 * (x * z + w * y)
    r[:, 1, 0] = 2 * (x * y + w * z)
    r[:, 1, 1] = 1 - 2 * (x * x + z * z)
    r[:, 1, 2] = 2 * (y * z - w * x)
    r[:, 2, 0] = 2 * (x * z - w * y)
    r[:, 2, 1] = 2 * (y * z + w * x)
    r[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def points_in_boxes(
    points: NDArrayF64, centre: NDArrayF64, wlh: NDArrayF64, quat: NDArrayF64
) -> NDArrayBool:
    """Whether each point lies inside its paired box (inclusive faces, full 3D).

    The devkit's ``points_in_box`` test: with corners p1 = c0, px = c4, py = c1, pz = c3 of
    ``Box.corners()``, a point is inside iff ``0 <= i.v <= i.i`` for each edge vector i, j, k.

    Args:
        points: (N, 3) points.
        centre: (N, 3) box centres.
        wlh: (N, 3) box sizes (width, length, height).
        quat: (N, 4) box rotations.

    Returns:
        (N,) booleans.
    """
    r = rotation_matrices(quat)
    w, length, h = wlh[:, 0], wlh[:, 1], wlh[:, 2]
    # Box-frame corners c0 = (l, w, h)/2, c4 = (-l, w, h)/2, c1 = (l, -w, h)/2, c3 = (l, w, -h)/2.
    local = {
        "c0": np.stack([length / 2, w / 2, h / 2], axis=1),
        "c4": np.stack([-length / 2, w / 2, h / 2], axis=1),
        "c1": np.stack([length / 2, -w / 2, h / 2], axis=1),
        "c3": np.stack([length / 2, w / 2, -h / 2], axis=1),
    }
    world = {k: np.einsum("nij,nj->ni", r, v) + centre for k, v in local.items()}
    p1 = world["c0"]
    v = points - p1
    inside = np.ones(points.shape[0], dtype=bool)
    for corner in ("c4", "c1", "c3"):
        e = world[corner] - p1
        ev = np.einsum("ni,ni->n", e, v)
        ee = np.einsum("ni,ni->n", e, e)
        inside &= (ev >= 0) & (ev <= ee)
    return inside
