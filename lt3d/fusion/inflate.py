"""Inflating 2D detections to 3D with the LiDAR points in their frustum (``mmlf-3d``).

For each image (a sample's camera) the sample's key-frame LiDAR points (LiDAR sensor frame) are
taken into the camera frame with the nuScenes chain ``lidar -> ego(t_lidar) -> global ->
ego(t_cam) -> camera`` (one rigid transform per image, :func:`camera_SE3_lidar`); the points
with depth ``> near_m`` whose pixel lies in a 2D box (``x1 <= u <= x2``, ``y1 <= v <= y2``)
are the box's points. With at least ``min_points`` of them, the box's depth is the ``median``
(or ``mean``) of their depths and its 3D centre is the box-centre pixel back-projected at that
depth (:func:`lt3d.geometry.camera.backproject_pixels`); with fewer, the box is not inflated
(NaN centre).

The per-image work is one compiled loop (points sorted by ``u`` once per image, each box reads
the points of its ``u`` range); nothing is built per box in Python.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from lt3d.geometry.camera import backproject_pixels
from lt3d.jit import njit
from lt3d.typing import NDArrayF64, NDArrayI64

#: Codes of the depth statistics (the kernel's ``statistic`` argument).
STATISTICS = ("median", "mean")


class Inflated(NamedTuple):
    """2D boxes inflated to 3D.

    Attributes:
        center_cam: (M, 3) centre in the image's camera frame, NaN where not inflated.
        depth_m: (M,) depth of each box, NaN where not inflated.
        n_points: (M,) LiDAR points inside each box (depth ``> near_m``).
    """

    center_cam: NDArrayF64
    depth_m: NDArrayF64
    n_points: NDArrayI64


def camera_SE3_lidar(
    cam_R_global: NDArrayF64,
    cam_t_global: NDArrayF64,
    global_R_lidar: NDArrayF64,
    global_t_lidar: NDArrayF64,
) -> tuple[NDArrayF64, NDArrayF64]:
    """Per image, ``cam_SE3_global o global_SE3_lidar`` as (G, 3, 3) rotations, (G, 3) shifts."""
    r = cam_R_global @ global_R_lidar
    t = np.einsum("gij,gj->gi", cam_R_global, global_t_lidar) + cam_t_global
    return r, t


@njit(cache=True, nogil=True)
def _inflate_kernel(
    points: NDArrayF64,
    point_start: NDArrayI64,
    image_points: NDArrayI64,
    rot: NDArrayF64,
    shift: NDArrayF64,
    k: NDArrayF64,
    det_start: NDArrayI64,
    xyxy: NDArrayF64,
    near_m: float,
    statistic: int,
    depth_out: NDArrayF64,
    count_out: NDArrayI64,
) -> None:
    n_img = det_start.shape[0] - 1
    for g in range(n_img):
        d0, d1 = det_start[g], det_start[g + 1]
        if d0 == d1:
            continue
        s = image_points[g]
        p0, p1 = point_start[s], point_start[s + 1]
        n = p1 - p0
        u = np.empty(n)
        v = np.empty(n)
        z = np.empty(n)
        m = 0
        for i in range(p0, p1):
            x, y, w = points[i, 0], points[i, 1], points[i, 2]
            zc = rot[g, 2, 0] * x + rot[g, 2, 1] * y + rot[g, 2, 2] * w + shift[g, 2]
            if not zc > near_m:
                continue
            xc = rot[g, 0, 0] * x + rot[g, 0, 1] * y + rot[g, 0, 2] * w + shift[g, 0]
            yc = rot[g, 1, 0] * x + rot[g, 1, 1] * y + rot[g, 1, 2] * w + shift[g, 1]
            pu = k[g, 0, 0] * xc + k[g, 0, 1] * yc + k[g, 0, 2] * zc
            pv = k[g, 1, 0] * xc + k[g, 1, 1] * yc + k[g, 1, 2] * zc
            pw = k[g, 2, 0] * xc + k[g, 2, 1] * yc + k[g, 2, 2] * zc
            u[m] = pu / pw
            v[m] = pv / pw
            z[m] = zc
            m += 1
        order = np.argsort(u[:m], kind="mergesort")
        us = u[:m][order]
        vs = v[:m][order]
        zs = z[:m][order]
        buf = np.empty(m)
        for j in range(d0, d1):
            lo = np.searchsorted(us, xyxy[j, 0], side="left")
            hi = np.searchsorted(us, xyxy[j, 2], side="right")
            c = 0
            for t in range(lo, hi):
                if vs[t] >= xyxy[j, 1] and vs[t] <= xyxy[j, 3]:
                    buf[c] = zs[t]
                    c += 1
            count_out[j] = c
            if c == 0:
                depth_out[j] = np.nan
            elif statistic == 0:
                depth_out[j] = np.median(buf[:c])
            else:
                depth_out[j] = np.mean(buf[:c])


def inflate_boxes(
    points: NDArrayF64,
    point_start: NDArrayI64,
    image_points: NDArrayI64,
    cam_R_lidar: NDArrayF64,
    cam_t_lidar: NDArrayF64,
    intrinsics: NDArrayF64,
    det_image: NDArrayI64,
    det_xyxy: NDArrayF64,
    *,
    near_m: float,
    statistic: str = "median",
    min_points: int = 1,
) -> Inflated:
    """Inflate 2D boxes to 3D (module docstring).

    Args:
        points: (P, 3) the point clouds of every sample, LiDAR sensor frame, concatenated.
        point_start: (S + 1,) offsets of each sample's points in ``points``.
        image_points: (G,) the point cloud (sample) of each image.
        cam_R_lidar: (G, 3, 3) rotation of each image's ``cam_SE3_lidar``.
        cam_t_lidar: (G, 3) its translation.
        intrinsics: (G, 3, 3) each image's K.
        det_image: (M,) image of each 2D box.
        det_xyxy: (M, 4) the 2D boxes, pixels.
        near_m: points must lie deeper than this.
        statistic: ``median`` or ``mean`` of the in-box depths.
        min_points: boxes with fewer points are not inflated.

    Returns:
        Per box, in the given order: centre (camera frame), depth and point count.

    Raises:
        ValueError: an unknown statistic, or arrays of inconsistent shapes.
    """
    if statistic not in STATISTICS:
        raise ValueError(f"statistic: expected one of {list(STATISTICS)}, got {statistic!r}")
    pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    start = np.ascontiguousarray(point_start, dtype=np.int64).reshape(-1)
    img_pts = np.ascontiguousarray(image_points, dtype=np.int64).reshape(-1)
    n_img = img_pts.size
    rot = np.ascontiguousarray(cam_R_lidar, dtype=np.float64).reshape(n_img, 3, 3)
    shift = np.ascontiguousarray(cam_t_lidar, dtype=np.float64).reshape(n_img, 3)
    k = np.ascontiguousarray(intrinsics, dtype=np.float64).reshape(n_img, 3, 3)
    img = np.asarray(det_image, dtype=np.int64).reshape(-1)
    xy = np.asarray(det_xyxy, dtype=np.float64).reshape(-1, 4)
    m = img.size
    if xy.shape[0] != m:
        raise ValueError(f"det_xyxy: expected {m} rows, got {xy.shape[0]}")
    if m and (img.min() < 0 or img.max() >= n_img):
        raise ValueError(f"det_image: expected values in [0, {n_img})")
    if n_img and (img_pts.min() < 0 or img_pts.max() >= start.size - 1):
        raise ValueError(f"image_points: expected values in [0, {start.size - 1})")
    if start.size == 0 or start[-1] != pts.shape[0]:
        raise ValueError("point_start: expected offsets ending at the number of points")
    order = np.argsort(img, kind="stable")
    det_start = np.searchsorted(img[order], np.arange(n_img + 1), side="left").astype(np.int64)
    depth = np.full(m, np.nan)
    count = np.zeros(m, dtype=np.int64)
    if m:
        d_sorted = np.empty(m)
        c_sorted = np.zeros(m, dtype=np.int64)
        _inflate_kernel(pts, start, img_pts, rot, shift, k, det_start,
                        np.ascontiguousarray(xy[order]), float(near_m),
                        STATISTICS.index(statistic), d_sorted, c_sorted)
        depth[order] = d_sorted
        count[order] = c_sorted
    depth = np.where(count >= min_points, depth, np.nan)
    centre_px = np.column_stack([(xy[:, 0] + xy[:, 2]) / 2, (xy[:, 1] + xy[:, 3]) / 2])
    if m:
        center = backproject_pixels(centre_px, depth, k[img])
    else:
        center = np.zeros((0, 3))
    return Inflated(center, depth, count)
