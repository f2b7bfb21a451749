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
        """The boxes selected by a boolean mask or an index array (new arrays)."""
        from lt3d.metrics.kernels import gather_boxes, take_rows

        sel = np.asarray(mask)
        n = len(self)
        if sel.dtype == np.bool_:
            if sel.shape != (n,):
                raise IndexError(f"boolean mask of shape {sel.shape} for {n} boxes")
            idx = np.flatnonzero(sel)
        else:
            idx = sel.astype(np.int64, copy=False).reshape(-1)
            if idx.size and (int(idx.min()) < -n or int(idx.max()) >= n):
                raise IndexError(f"box index out of range for {n} boxes")
            if idx.size and int(idx.min()) < 0:
                idx = np.where(idx < 0, idx + n, idx)
        m = idx.shape[0]
        ints = [np.empty(m, dtype=np.int64) for _ in range(6)]
        out = EvalBoxes(
            sample=ints[0], order=ints[1], index_in_sample=ints[2], cls=ints[3], attr=ints[4],
            num_pts=ints[5], score=np.empty(m), ego_dist=np.empty(m), xyz=np.empty((m, 3)),
            wlh=np.empty((m, 3)), quat=np.empty((m, 4)), vel=np.empty((m, 2)),
        )
        src = (self.sample, self.order, self.index_in_sample, self.cls, self.attr, self.num_pts)
        if all(a.dtype == np.int64 for a in src) and self.quat.shape[1:] == (4,):
            gather_boxes(
                idx, src[0], src[1], src[2], src[3], src[4], src[5], self.score, self.ego_dist,
                self.xyz, self.wlh, self.quat, self.vel, ints[0], ints[1], ints[2], ints[3],
                ints[4], ints[5], out.score, out.ego_dist, out.xyz, out.wlh, out.quat, out.vel,
            )
            return out
        return EvalBoxes(
            sample=take_rows(self.sample, idx),
            order=take_rows(self.order, idx),
            index_in_sample=take_rows(self.index_in_sample, idx),
            cls=take_rows(self.cls, idx),
            score=take_rows(self.score, idx),
            xyz=take_rows(self.xyz, idx),
            wlh=take_rows(self.wlh, idx),
            quat=take_rows(self.quat, idx),
            vel=take_rows(self.vel, idx),
            attr=take_rows(self.attr, idx),
            num_pts=take_rows(self.num_pts, idx),
            ego_dist=take_rows(self.ego_dist, idx),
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
