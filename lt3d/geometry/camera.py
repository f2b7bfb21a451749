"""Pinhole cameras and the projection of 3D boxes to 2D pixel boxes.

The chain is nuScenes': a point in the global frame goes to the ego frame **at the image's
timestamp** (``ego_SE3_global``, the inverse of the camera record's ``ego_*`` pose), then to the
camera frame (``cam_SE3_ego``, the inverse of its ``sensor_*`` extrinsics), then to pixels with the
intrinsics ``K``: ``(u, v) = (K @ p)[:2] / (K @ p)[2]``. Camera frame: x right, y down, z forward
(depth). Pixels: x right, y down; the image is ``[0, W] x [0, H]``.

Two rules turn a box's corners into a 2D box ``(x1, y1, x2, y2)`` (:data:`ProjectionRule`):

* ``"clip"`` (the default): the box's 12 edges are clipped exactly against the near plane
  ``z = near_m``; the endpoints of the parts in front (the vertices of the part of the solid box in
  front of the plane) are projected; the 2D box is their min/max, cut to the image. Boxes
  straddling the camera plane get the right extent. A box with no part in front of the near
  plane, or whose 2D box has no area inside the image, is not valid.
* ``"reference"``: the rule of the reference fusion code (mayechi/lt3d-lf ``make_fine_fusion``):
  only the corners with depth ``> min_depth_m`` (0.5 m there) are projected (``truncate=True``
  truncates their pixel coordinates toward zero, as its ``astype(int)`` does); the 2D box is their
  min/max clamped to ``[0, W] x [0, H]``; it is not valid if no corner is deep enough or the clamped
  box has zero width or height. Corners outside the image are clamped, not dropped, and corners
  behind the camera are dropped, so a box straddling the camera plane gets a wrong extent.

How the projected points are cut to the image (both rules): by default (``hull=False``) their
min/max is clamped to ``[0, W] x [0, H]``. With ``hull=True`` the 2D box is the bounds of the
points' convex hull (the image of the box, for ``clip``) intersected with the image, which is
tighter for a box that leaves the image near one of its corners: the exact 2D extent of the
in-image part. Both agree for boxes inside the image. ``rule="reference", min_depth_m=0,
hull=True`` is the rule of the ``cam_instances`` 2D boxes of mmdetection3d's nuScenes infos
(nuscenes-devkit style: corners with depth > 0, convex hull cut to the image canvas, bounds;
mmdet3d also drops boxes whose centre is not in front of the camera).

Not-valid boxes get NaN coordinates (``Projection2D.valid`` False).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal, NamedTuple

import numpy as np
import numpy.typing as npt

from lt3d.geometry.boxes import BOX_EDGES, Boxes3D
from lt3d.geometry.kernels import candidate_pairs_kernel, project_pairs_kernel
from lt3d.geometry.se3 import SE3, ColumnSource, poses_from_columns
from lt3d.typing import NDArrayBool, NDArrayF64, NDArrayI64

ProjectionRule = Literal["clip", "reference"]

#: Default near plane of the ``clip`` rule, metres.
NEAR_M = 0.1
#: Default minimum corner depth of the ``reference`` rule (mayechi/lt3d-lf), metres.
REFERENCE_MIN_DEPTH_M = 0.5


class Projection2D(NamedTuple):
    """Projected 2D boxes.

    Attributes:
        xyxy: (..., 4) ``(x1, y1, x2, y2)`` pixels; NaN where not valid.
        valid: (...,) whether the box projects to a 2D box with area in the image.
    """

    xyxy: NDArrayF64
    valid: NDArrayBool


def _check_intrinsics(k: NDArrayF64, what: str) -> None:
    if k.shape[-2:] != (3, 3):
        raise ValueError(f"{what}: expected shape (3, 3), got {k.shape[-2:]}")
    if not np.isfinite(k).all():
        raise ValueError(f"{what}: expected finite values, got NaN or inf")
    if not np.array_equal(k[..., 2, :], np.broadcast_to([0.0, 0.0, 1.0], k[..., 2, :].shape)):
        raise ValueError(f"{what}: expected last row [0, 0, 1], got {k[..., 2, :].tolist()}")
    if (k[..., 0, 0] <= 0).any() or (k[..., 1, 1] <= 0).any():
        raise ValueError(f"{what}: expected focal lengths fx, fy > 0")


def _intrinsics_array(value: Any, what: str) -> NDArrayF64:
    """(3, 3) or (C, 3, 3) intrinsics from row-major lists of 9 (or 3x3 nested lists)."""
    a = np.asarray(value)
    if a.dtype == object:  # e.g. a column of lists (one per camera)
        if any(v is None for v in a.ravel()):
            raise ValueError(f"{what}: expected camera intrinsics, got null (not a camera row)")
        a = np.stack([np.asarray(v, dtype=np.float64) for v in a.ravel()])
    a = np.asarray(a, dtype=np.float64)
    if a.shape[-1] == 9:
        a = a.reshape(*a.shape[:-1], 3, 3)
    _check_intrinsics(a, what)
    return a


def _project_cam(points_cam: NDArrayF64, k: NDArrayF64, ok: NDArrayBool) -> NDArrayF64:
    """Pixels of camera-frame points where ``ok`` (else NaN), without division warnings.

    Args:
        points_cam: (P, K, 3) points.
        k: (P, 3, 3) intrinsics.
        ok: (P, K) points to project (their depth must be > 0).

    Returns:
        (P, K, 2) pixels.
    """
    uvw = points_cam @ np.swapaxes(k, -1, -2)
    out = np.full((*points_cam.shape[:-1], 2), np.nan)
    with np.errstate(over="ignore"):  # a depth of ~1e-300 gives inf, clamped to the image later
        np.divide(uvw[..., :2], uvw[..., 2:3], out=out, where=ok[..., None])
    return out


def _minmax(
    uv: NDArrayF64, keep: NDArrayBool
) -> tuple[NDArrayF64, NDArrayF64, NDArrayF64, NDArrayF64]:
    """Min/max over the kept points: (P, K, 2), (P, K) -> x1, y1, x2, y2, each (P,)."""
    u, v = uv[..., 0], uv[..., 1]
    x1 = np.where(keep, u, np.inf).min(axis=1, initial=np.inf)
    y1 = np.where(keep, v, np.inf).min(axis=1, initial=np.inf)
    x2 = np.where(keep, u, -np.inf).max(axis=1, initial=-np.inf)
    y2 = np.where(keep, v, -np.inf).max(axis=1, initial=-np.inf)
    return x1, y1, x2, y2


#: Boxes per chunk of the hull computation (bounds memory to ~ chunk x pairs x 8 bytes x 10).
_HULL_CHUNK = 4096


def _strip_range(
    a: NDArrayF64, b: NDArrayF64, keep: NDArrayBool, lo: float | NDArrayF64, hi: NDArrayF64
) -> tuple[NDArrayF64, NDArrayF64]:
    """Range of coordinate ``a`` over ``hull(points) ∩ {lo <= b <= hi}``, per row.

    The hull cut to the strip is convex; its extreme ``a`` is attained at one of its vertices,
    which are hull vertices inside the strip or crossings of hull edges with the strip's two
    lines. Every point inside the strip and every crossing of a segment between two points with
    those lines lies in the cut hull, and the hull's vertices and edges are among them, so the
    min/max over these candidates is exact.

    Args:
        a: (P, K) the coordinate whose range is wanted.
        b: (P, K) the coordinate the strip bounds.
        keep: (P, K) points that count.
        lo: () or (P,) strip lower bound.
        hi: (P,) strip upper bound.

    Returns:
        (P,) min and max; ``+inf, -inf`` where the cut hull is empty.
    """
    lo_ = np.broadcast_to(np.asarray(lo, dtype=np.float64), hi.shape)[:, None]
    hi_ = hi[:, None]
    inside = keep & (b >= lo_) & (b <= hi_)
    cand_lo = [np.where(inside, a, np.inf).min(axis=1, initial=np.inf)]
    cand_hi = [np.where(inside, a, -np.inf).max(axis=1, initial=-np.inf)]
    i, j = np.triu_indices(a.shape[1], 1)
    ai, aj, bi, bj = a[:, i], a[:, j], b[:, i], b[:, j]
    both = keep[:, i] & keep[:, j]
    # Infinite pixels (a depth of ~1e-300) make NaN candidates, which the min/max skip.
    with np.errstate(invalid="ignore", over="ignore"):
        for line in (lo_, hi_):
            cross = both & ((bi - line) * (bj - line) <= 0) & (bi != bj)
            # Interpolate from the endpoint nearer the line (t <= 1/2): no cancellation when the
            # other endpoint is far away (a corner just in front of the camera).
            t = np.divide(line - bi, bj - bi, out=np.zeros_like(bi), where=cross)
            s = np.divide(line - bj, bi - bj, out=np.zeros_like(bi), where=cross)
            at = np.where(t <= 0.5, ai + t * (aj - ai), aj + s * (ai - aj))
            cand_lo.append(np.where(cross, at, np.inf).min(axis=1, initial=np.inf))
            cand_hi.append(np.where(cross, at, -np.inf).max(axis=1, initial=-np.inf))
    return np.minimum.reduce(cand_lo), np.maximum.reduce(cand_hi)


def _hull_in_image(
    uv: NDArrayF64, keep: NDArrayBool, w: NDArrayF64, h: NDArrayF64
) -> tuple[NDArrayF64, NDArrayF64, NDArrayF64, NDArrayF64]:
    """Bounds of ``convex_hull(kept points) ∩ [0, W] x [0, H]`` (unclamped; empty: inf/-inf)."""
    n = uv.shape[0]
    out = [np.empty(n) for _ in range(4)]
    for s in range(0, n, _HULL_CHUNK):
        sl = slice(s, s + _HULL_CHUNK)
        u, v, k = uv[sl, :, 0], uv[sl, :, 1], keep[sl]
        x1, x2 = _strip_range(u, v, k, 0.0, h[sl])  # x range of the hull within 0 <= y <= H
        y1, y2 = _strip_range(v, u, k, 0.0, w[sl])  # y range of the hull within 0 <= x <= W
        for o, val in zip(out, (x1, y1, x2, y2), strict=True):
            o[sl] = val
    return out[0], out[1], out[2], out[3]


def _to_box(
    uv: NDArrayF64,
    keep: NDArrayBool,
    w: NDArrayF64,
    h: NDArrayF64,
    hull: bool,
) -> tuple[NDArrayF64, NDArrayF64, NDArrayF64, NDArrayF64]:
    """The 2D box of the kept points, cut to the image: min/max, or the hull's bounds."""
    x1, y1, x2, y2 = _minmax(uv, keep)
    if hull:
        # Only boxes reaching outside the image differ from their min/max, and the hull lies in
        # the min/max box: one that misses the image is empty either way.
        crosses = (x1 < 0) | (y1 < 0) | (x2 > w) | (y2 > h)
        meets = (x1 < w) & (x2 > 0) & (y1 < h) & (y2 > 0)
        need = np.nonzero(keep.any(axis=1) & crosses & meets)[0]
        if need.size:
            hx1, hy1, hx2, hy2 = _hull_in_image(uv[need], keep[need], w[need], h[need])
            x1[need], y1[need], x2[need], y2[need] = hx1, hy1, hx2, hy2
    return x1, y1, x2, y2


def project_corners_cam(
    corners_cam: NDArrayF64,
    intrinsics: NDArrayF64,
    width_px: npt.ArrayLike,
    height_px: npt.ArrayLike,
    *,
    rule: ProjectionRule = "clip",
    near_m: float = NEAR_M,
    min_depth_m: float = REFERENCE_MIN_DEPTH_M,
    truncate: bool = False,
    hull: bool = False,
) -> Projection2D:
    """2D boxes of boxes given by their corners in the camera frame (the core of the module).

    Args:
        corners_cam: (P, 8, 3) corners in the camera frame, in :mod:`lt3d.geometry.boxes` order
            (the ``clip`` rule uses the edges :data:`~lt3d.geometry.boxes.BOX_EDGES`).
        intrinsics: (3, 3) or (P, 3, 3) K of each box's camera.
        width_px: () or (P,) image widths.
        height_px: () or (P,) image heights.
        rule: ``"clip"`` or ``"reference"`` (module docstring).
        near_m: near plane of ``clip`` (> 0).
        min_depth_m: minimum corner depth of ``reference`` (strict ``>``, >= 0).
        truncate: truncate projected pixel coordinates toward zero before the min/max.
        hull: cut the convex hull of the projected points to the image and take its bounds,
            instead of clamping their min/max to the image (module docstring).

    Returns:
        (P, 4) boxes and (P,) valid mask.
    """
    c = np.asarray(corners_cam, dtype=np.float64)
    if c.ndim != 3 or c.shape[1:] != (8, 3):
        raise ValueError(f"corners: expected shape (N, 8, 3), got {c.shape}")
    if not np.isfinite(c).all():
        raise ValueError("corners: expected finite values, got NaN or inf")
    p = c.shape[0]
    k = np.broadcast_to(np.asarray(intrinsics, dtype=np.float64), (p, 3, 3))
    w = np.broadcast_to(np.asarray(width_px, dtype=np.float64), (p,))
    h = np.broadcast_to(np.asarray(height_px, dtype=np.float64), (p,))
    if rule == "clip":
        if not near_m > 0:
            raise ValueError(f"near_m: expected > 0, got {near_m}")
        # The part of the solid box in front of the near plane is a convex polyhedron whose
        # vertices are the corners in front and the crossings of the 12 edges with the plane:
        # the endpoints of the edges clipped to z >= near.
        a = c[:, BOX_EDGES[:, 0], :]  # (P, 12, 3)
        b = c[:, BOX_EDGES[:, 1], :]
        za, zb = a[..., 2], b[..., 2]
        cross = (za >= near_m) != (zb >= near_m)
        t = np.divide(near_m - za, zb - za, out=np.zeros_like(za), where=cross)[..., None]
        hits = a + t * (b - a)
        hits[..., 2] = near_m
        points = np.concatenate([c, hits], axis=1)  # (P, 20, 3)
        keep = np.concatenate([c[..., 2] >= near_m, cross], axis=1)
    elif rule == "reference":
        if not min_depth_m >= 0:
            raise ValueError(f"min_depth_m: expected >= 0, got {min_depth_m}")
        points = c
        keep = c[..., 2] > min_depth_m
    else:
        raise ValueError(f"rule: expected 'clip' or 'reference', got {rule!r}")
    uv = _project_cam(points, k, keep)
    if truncate:
        uv = np.trunc(uv)
    x1, y1, x2, y2 = _to_box(uv, keep, w, h, hull)
    x1, x2 = np.clip(x1, 0.0, w), np.clip(x2, 0.0, w)
    y1, y2 = np.clip(y1, 0.0, h), np.clip(y2, 0.0, h)
    # For min/max boxes x1 <= x2 after clamping, so this is the reference's test
    # ``not (x2 - x1 == 0 or y2 - y1 == 0)``; an empty hull cut gives x1 > x2.
    valid = keep.any(axis=1) & (x2 > x1) & (y2 > y1)
    xyxy = np.stack([x1, y1, x2, y2], axis=1)
    xyxy[~valid] = np.nan
    return Projection2D(xyxy, valid)


def _corners_of(boxes: Boxes3D | npt.ArrayLike) -> NDArrayF64:
    if isinstance(boxes, Boxes3D):
        return boxes.corners()
    c = np.asarray(boxes, dtype=np.float64)
    if c.ndim != 3 or c.shape[1:] != (8, 3):
        raise ValueError(f"boxes: expected Boxes3D or corners of shape (N, 8, 3), got {c.shape}")
    return c


@dataclass(frozen=True, eq=False)
class PinholeCamera:
    """A calibrated camera at one image's capture time.

    Attributes:
        intrinsics: (3, 3) K, last row ``[0, 0, 1]``.
        ego_SE3_cam: the camera's extrinsics (the ``sensor_*`` columns).
        global_SE3_ego: the ego pose at the image's timestamp (the ``ego_*`` columns).
        width_px: image width.
        height_px: image height.
        channel: the camera channel, e.g. ``CAM_FRONT`` (informative).
    """

    intrinsics: NDArrayF64
    ego_SE3_cam: SE3
    global_SE3_ego: SE3
    width_px: int
    height_px: int
    channel: str = ""

    def __post_init__(self) -> None:
        k = _intrinsics_array(self.intrinsics, "PinholeCamera.intrinsics")
        if k.shape != (3, 3):
            raise ValueError(f"PinholeCamera.intrinsics: expected shape (3, 3), got {k.shape}")
        k.flags.writeable = False
        object.__setattr__(self, "intrinsics", k)
        for name in ("width_px", "height_px"):
            v = getattr(self, name)
            if int(v) != v or int(v) <= 0:
                raise ValueError(f"PinholeCamera.{name}: expected a positive integer, got {v!r}")
            object.__setattr__(self, name, int(v))

    @classmethod
    def from_sensor_row(cls, row: ColumnSource) -> PinholeCamera:
        """From one row of the ``sensors`` table (e.g. ``table.slice(i, 1).to_pylist()[0]``).

        Uses ``camera_intrinsic`` (row-major list of 9), ``width_px``, ``height_px``, the ``ego_*``
        pose (``global_SE3_ego`` at capture) and the ``sensor_*`` pose (``ego_SE3_sensor``).

        Raises:
            ValueError: not a camera row (null intrinsics or image size) or a bad value.
        """
        channel = str(row["channel"]) if _has(row, "channel") else ""
        k = row["camera_intrinsic"]
        if k is None:
            raise ValueError(f"sensors row {channel!r}: expected camera_intrinsic, got null")
        w, h = row["width_px"], row["height_px"]
        if w is None or h is None:
            raise ValueError(f"sensors row {channel!r}: expected width_px/height_px, got null")
        return cls(
            np.asarray(k, dtype=np.float64).reshape(3, 3),
            SE3.from_columns(row, "sensor"),
            SE3.from_columns(row, "ego"),
            int(w),
            int(h),
            channel,
        )

    @property
    def cam_SE3_global(self) -> SE3:
        """Global frame -> camera frame: ``inv(ego_SE3_cam) o inv(global_SE3_ego)``."""
        return self.ego_SE3_cam.inverse().compose(self.global_SE3_ego.inverse())

    def project_points(self, points_global: npt.ArrayLike) -> tuple[NDArrayF64, NDArrayF64]:
        """Pixels and depths of global-frame points.

        Args:
            points_global: (N, 3) points.

        Returns:
            ``(uv (N, 2), depth_m (N,))``; ``uv`` is NaN where the depth is not > 0.
        """
        p = self.cam_SE3_global.transform_points(np.asarray(points_global, dtype=np.float64))
        if p.ndim != 2:
            raise ValueError(f"points_global: expected shape (N, 3), got {p.shape}")
        uv = _project_cam(p[None], self.intrinsics[None], p[None, :, 2] > 0)[0]
        return uv, p[:, 2].copy()

    def project_boxes(
        self,
        boxes: Boxes3D | npt.ArrayLike,
        *,
        rule: ProjectionRule = "clip",
        near_m: float = NEAR_M,
        min_depth_m: float = REFERENCE_MIN_DEPTH_M,
        truncate: bool = False,
        hull: bool = False,
    ) -> Projection2D:
        """2D boxes of global-frame 3D boxes in this camera (rules: module docstring).

        Args:
            boxes: Boxes3D or (N, 8, 3) corners, global frame.
            rule: ``"clip"`` or ``"reference"``.
            near_m: near plane of ``clip``, metres.
            min_depth_m: minimum corner depth of ``reference``, metres.
            truncate: truncate pixel coordinates toward zero before the min/max.
            hull: take the bounds of the projected points' convex hull cut to the image.

        Returns:
            (N, 4) xyxy pixels (NaN where not valid) and (N,) valid.
        """
        corners = self.cam_SE3_global.transform_points(_corners_of(boxes))
        return project_corners_cam(
            corners,
            self.intrinsics,
            self.width_px,
            self.height_px,
            rule=rule,
            near_m=near_m,
            min_depth_m=min_depth_m,
            truncate=truncate,
            hull=hull,
        )


def _has(row: ColumnSource, key: str) -> bool:
    try:
        row[key]
    except (KeyError, IndexError):
        return False
    return True


@dataclass(frozen=True, eq=False)
class CameraBatch:
    """C cameras as arrays, for projecting many (box, camera) pairs at once.

    Attributes:
        intrinsics: (C, 3, 3) K.
        cam_SE3_global_rotation: (C, 3, 3) rotation of each ``cam_SE3_global``.
        cam_SE3_global_translation: (C, 3) translation of each ``cam_SE3_global``.
        width_px: (C,) image widths.
        height_px: (C,) image heights.
    """

    intrinsics: NDArrayF64
    cam_SE3_global_rotation: NDArrayF64
    cam_SE3_global_translation: NDArrayF64
    width_px: NDArrayI64
    height_px: NDArrayI64

    def __post_init__(self) -> None:
        k = _intrinsics_array(self.intrinsics, "CameraBatch.intrinsics").reshape(-1, 3, 3)
        r = np.asarray(self.cam_SE3_global_rotation, dtype=np.float64)
        t = np.asarray(self.cam_SE3_global_translation, dtype=np.float64)
        w = np.asarray(self.width_px, dtype=np.int64)
        h = np.asarray(self.height_px, dtype=np.int64)
        n = k.shape[0]
        for name, a, shape in (
            ("cam_SE3_global_rotation", r, (n, 3, 3)),
            ("cam_SE3_global_translation", t, (n, 3)),
            ("width_px", w, (n,)),
            ("height_px", h, (n,)),
        ):
            if a.shape != shape:
                raise ValueError(f"CameraBatch.{name}: expected shape {shape}, got {a.shape}")
        if (w <= 0).any() or (h <= 0).any():
            raise ValueError("CameraBatch: expected image sizes > 0")
        for name, a in (
            ("intrinsics", k),
            ("cam_SE3_global_rotation", r),
            ("cam_SE3_global_translation", t),
            ("width_px", w),
            ("height_px", h),
        ):
            object.__setattr__(self, name, a)

    def __len__(self) -> int:
        return int(self.intrinsics.shape[0])

    @classmethod
    def from_cameras(cls, cameras: Sequence[PinholeCamera]) -> CameraBatch:
        """From a list of cameras (one loop per camera)."""
        poses = [c.cam_SE3_global for c in cameras]
        return cls(
            np.array([c.intrinsics for c in cameras]).reshape(-1, 3, 3),
            np.array([p.rotation for p in poses]).reshape(-1, 3, 3),
            np.array([p.translation for p in poses]).reshape(-1, 3),
            np.array([c.width_px for c in cameras], dtype=np.int64),
            np.array([c.height_px for c in cameras], dtype=np.int64),
        )

    @classmethod
    def from_columns(cls, columns: ColumnSource) -> CameraBatch:
        """From camera rows of the ``sensors`` table (``pa.Table`` or ``dict`` of arrays).

        Uses ``camera_intrinsic`` ((C, 9) row-major, or a column of lists), ``width_px``,
        ``height_px``, the ``ego_*`` poses (``global_SE3_ego``) and the ``sensor_*`` poses
        (``ego_SE3_sensor``).

        Raises:
            ValueError: a null intrinsic, image size or pose.
        """
        k = _intrinsics_array(columns["camera_intrinsic"], "camera_intrinsic").reshape(-1, 3, 3)
        r_ge, t_ge = poses_from_columns(columns, "ego")  # global_SE3_ego
        r_ec, t_ec = poses_from_columns(columns, "sensor")  # ego_SE3_cam
        # cam_SE3_global = inv(ego_SE3_cam) o inv(global_SE3_ego):
        # R = R_ec^T R_ge^T, t = R_ec^T (-R_ge^T t_ge) - R_ec^T t_ec.
        r_ce = np.swapaxes(r_ec, 1, 2)
        r_eg = np.swapaxes(r_ge, 1, 2)
        t_eg = -np.einsum("nij,nj->ni", r_eg, t_ge)
        r = r_ce @ r_eg
        t = np.einsum("nij,nj->ni", r_ce, t_eg) - np.einsum("nij,nj->ni", r_ce, t_ec)
        w = np.asarray(columns["width_px"], dtype=np.float64)
        h = np.asarray(columns["height_px"], dtype=np.float64)
        if not (np.isfinite(w).all() and np.isfinite(h).all()):
            raise ValueError("width_px/height_px: expected image sizes, got null")
        return cls(k, r, t, w.astype(np.int64), h.astype(np.int64))

    def project_pairs(
        self,
        corners_global: npt.ArrayLike,
        camera_index: npt.ArrayLike,
        *,
        rule: ProjectionRule = "clip",
        near_m: float = NEAR_M,
        min_depth_m: float = REFERENCE_MIN_DEPTH_M,
        truncate: bool = False,
        hull: bool = False,
    ) -> Projection2D:
        """Project box ``i`` into camera ``camera_index[i]``, for all pairs at once.

        Args:
            corners_global: (P, 8, 3) corners, global frame.
            camera_index: (P,) index of each box's camera in this batch.
            rule: ``"clip"`` or ``"reference"`` (module docstring).
            near_m: near plane of ``clip``, metres.
            min_depth_m: minimum corner depth of ``reference``, metres.
            truncate: truncate pixel coordinates toward zero before the min/max.
            hull: take the bounds of the projected points' convex hull cut to the image.

        Returns:
            (P, 4) xyxy pixels (NaN where not valid) and (P,) valid.
        """
        c = _corners_of(corners_global)
        idx = np.asarray(camera_index, dtype=np.int64)
        if idx.shape != (c.shape[0],):
            raise ValueError(f"camera_index: expected shape ({c.shape[0]},), got {idx.shape}")
        if idx.size and (idx.min() < 0 or idx.max() >= len(self)):
            raise ValueError(f"camera_index: expected values in [0, {len(self)}), got out of range")
        r = self.cam_SE3_global_rotation[idx]
        t = self.cam_SE3_global_translation[idx]
        corners_cam = c @ np.swapaxes(r, 1, 2) + t[:, None, :]
        return project_corners_cam(
            corners_cam,
            self.intrinsics[idx],
            self.width_px[idx],
            self.height_px[idx],
            rule=rule,
            near_m=near_m,
            min_depth_m=min_depth_m,
            truncate=truncate,
            hull=hull,
        )


#: Slack of :func:`candidate_pairs`' sphere tests, metres (far above the rounding of the exact
#: projection, far below any box's size): a pair is dropped only if it misses by more.
CANDIDATE_MARGIN_M = 1e-3


def candidate_pairs(
    batch: CameraBatch,
    center_m: npt.ArrayLike,
    radius_m: npt.ArrayLike,
    cam_start: npt.ArrayLike,
    cam_count: npt.ArrayLike,
    *,
    rule: ProjectionRule = "clip",
    near_m: float = NEAR_M,
    min_depth_m: float = REFERENCE_MIN_DEPTH_M,
) -> tuple[NDArrayI64, NDArrayI64]:
    """The (box, camera) pairs that may project, for boxes each seen by a run of cameras.

    Box ``i`` is paired with the cameras ``cam_start[i] .. cam_start[i] + cam_count[i] - 1`` of
    ``batch``, in that order, less the pairs that certainly do not project under ``rule``: those
    whose bounding sphere (centre ``center_m[i]``, radius ``radius_m[i]``, which must hold the
    box) lies, by more than :data:`CANDIDATE_MARGIN_M`, behind the near plane (``clip``) or the
    minimum depth (``reference``), or beyond one of the four planes through the optical centre and
    an image border. Every point of such a box projects outside the image on that side, so its
    2D box (either rule, clamped or hull, truncated or not) has no area: projecting only the
    returned pairs gives the same valid boxes as projecting all of them.

    Args:
        batch: the cameras.
        center_m: (N, 3) box centres, global frame.
        radius_m: (N,) radius of a sphere around each centre holding the box.
        cam_start: (N,) first camera of each box.
        cam_count: (N,) number of cameras of each box.
        rule: ``"clip"`` or ``"reference"``.
        near_m: near plane of ``clip``.
        min_depth_m: minimum corner depth of ``reference``.

    Returns:
        ``(box, camera)`` index arrays, by box then camera.
    """
    c = np.ascontiguousarray(center_m, dtype=np.float64).reshape(-1, 3)
    n = c.shape[0]
    r = np.ascontiguousarray(radius_m, dtype=np.float64).reshape(n)
    start = np.ascontiguousarray(cam_start, dtype=np.int64).reshape(n)
    count = np.ascontiguousarray(cam_count, dtype=np.int64).reshape(n)
    if n and (start.min() < 0 or (start + count).max() > len(batch) or count.min() < 0):
        raise ValueError(f"cam_start/cam_count: expected runs within [0, {len(batch)})")
    depth = near_m if rule == "clip" else min_depth_m
    total = int(count.sum())
    out_box = np.empty(total, dtype=np.int64)
    out_cam = np.empty(total, dtype=np.int64)
    m = candidate_pairs_kernel(
        c, r, start, count,
        np.ascontiguousarray(batch.cam_SE3_global_rotation),
        np.ascontiguousarray(batch.cam_SE3_global_translation),
        np.ascontiguousarray(batch.intrinsics),
        batch.width_px.astype(np.float64), batch.height_px.astype(np.float64),
        float(depth), CANDIDATE_MARGIN_M, out_box, out_cam,
    )
    return out_box[:m], out_cam[:m]


def project_box_pairs(
    batch: CameraBatch,
    corners_global: NDArrayF64,
    box_index: npt.ArrayLike,
    camera_index: npt.ArrayLike,
    *,
    rule: ProjectionRule = "clip",
    near_m: float = NEAR_M,
    min_depth_m: float = REFERENCE_MIN_DEPTH_M,
    truncate: bool = False,
    hull: bool = False,
) -> Projection2D:
    """``batch.project_pairs(corners_global[box_index], camera_index, ...)``, compiled.

    The same values, bit for bit (:mod:`lt3d.geometry.kernels`; checked once per process
    against :meth:`CameraBatch.project_pairs`, which is used instead where the check fails, and
    for ``hull=True``), without building the gathered corner arrays.

    Args:
        batch: the cameras.
        corners_global: (N, 8, 3) corners, global frame.
        box_index: (P,) box of each pair.
        camera_index: (P,) camera of each pair.
        rule: ``"clip"`` or ``"reference"`` (module docstring).
        near_m: near plane of ``clip``, metres.
        min_depth_m: minimum corner depth of ``reference``, metres.
        truncate: truncate pixel coordinates toward zero before the min/max.
        hull: take the bounds of the projected points' convex hull cut to the image.

    Returns:
        (P, 4) xyxy pixels (NaN where not valid) and (P,) valid.
    """
    c = np.ascontiguousarray(_corners_of(corners_global))
    b = np.ascontiguousarray(box_index, dtype=np.int64).reshape(-1)
    idx = np.ascontiguousarray(camera_index, dtype=np.int64).reshape(-1)
    if b.shape != idx.shape:
        raise ValueError(f"camera_index: expected shape {b.shape}, got {idx.shape}")
    if b.size and (b.min() < 0 or b.max() >= c.shape[0]):
        raise ValueError(f"box_index: expected values in [0, {c.shape[0]}), got out of range")
    if idx.size and (idx.min() < 0 or idx.max() >= len(batch)):
        raise ValueError(f"camera_index: expected values in [0, {len(batch)}), got out of range")
    if hull or not _kernel_agrees():
        return batch.project_pairs(c[b], idx, rule=rule, near_m=near_m,
                                   min_depth_m=min_depth_m, truncate=truncate, hull=hull)
    if not np.isfinite(c).all():
        raise ValueError("corners: expected finite values, got NaN or inf")
    if rule == "clip":
        if not near_m > 0:
            raise ValueError(f"near_m: expected > 0, got {near_m}")
        depth = float(near_m)
    elif rule == "reference":
        if not min_depth_m >= 0:
            raise ValueError(f"min_depth_m: expected >= 0, got {min_depth_m}")
        depth = float(min_depth_m)
    else:
        raise ValueError(f"rule: expected 'clip' or 'reference', got {rule!r}")
    return _kernel_project(batch, c, b, idx, rule == "clip", depth, truncate)


def _kernel_project(
    batch: CameraBatch,
    corners: NDArrayF64,
    box: NDArrayI64,
    cam: NDArrayI64,
    clip: bool,
    depth: float,
    truncate: bool,
) -> Projection2D:
    xyxy = np.empty((box.size, 4))
    valid = np.empty(box.size, dtype=bool)
    project_pairs_kernel(
        corners, box, cam,
        np.ascontiguousarray(batch.cam_SE3_global_rotation),
        np.ascontiguousarray(batch.cam_SE3_global_translation),
        np.ascontiguousarray(batch.intrinsics),
        batch.width_px.astype(np.float64), batch.height_px.astype(np.float64),
        np.ascontiguousarray(BOX_EDGES), clip, depth, bool(truncate), xyxy, valid,
    )
    return Projection2D(xyxy, valid)


_KERNEL_AGREES: list[bool] = []


def _kernel_agrees() -> bool:
    """Whether the compiled projection gives numpy's bits here (checked once per process)."""
    if not _KERNEL_AGREES:
        rng = np.random.default_rng(12345)
        ncam, n = 6, 4000
        yaw = rng.uniform(-np.pi, np.pi, ncam)
        cy, sy = np.cos(yaw), np.sin(yaw)
        # Cameras looking along +-x/+-y (camera z = ground heading), at random positions.
        r = np.zeros((ncam, 3, 3))
        r[:, 0, 0], r[:, 0, 1] = sy, -cy
        r[:, 1, 2] = -1.0
        r[:, 2, 0], r[:, 2, 1] = cy, sy
        t = rng.normal(0.0, 100.0, (ncam, 3))
        k = np.tile(np.eye(3), (ncam, 1, 1))
        k[:, 0, 0] = k[:, 1, 1] = rng.uniform(500.0, 1500.0, ncam)
        k[:, 0, 2], k[:, 1, 2] = 800.0, 450.0
        batch = CameraBatch(k, r, t, np.full(ncam, 1600), np.full(ncam, 900))
        cam = rng.integers(0, ncam, n)
        eye = -np.einsum("nji,nj->ni", r[cam], t[cam])  # the camera centres, global frame
        centre = eye + rng.normal(0.0, 8.0, (n, 3))
        size = rng.uniform(0.3, 12.0, (n, 3))
        yaw_b = rng.uniform(-np.pi, np.pi, n)
        quat = np.column_stack([np.cos(yaw_b / 2), np.zeros(n), np.zeros(n), np.sin(yaw_b / 2)])
        corners = Boxes3D(centre, size, quat).corners()
        box = np.arange(n)
        ok = True
        rules: tuple[tuple[ProjectionRule, bool], ...] = (
            ("clip", False), ("reference", True), ("reference", False))
        for rule, trunc in rules:
            want = batch.project_pairs(corners, cam, rule=rule, truncate=trunc)
            clip = rule == "clip"
            got = _kernel_project(batch, corners, box, cam, clip,
                                  NEAR_M if clip else REFERENCE_MIN_DEPTH_M, trunc)
            ok &= bool(np.array_equal(want.valid, got.valid)) and bool(
                np.array_equal(want.xyxy, got.xyxy, equal_nan=True))
        _KERNEL_AGREES.append(ok)
    return _KERNEL_AGREES[0]


def project_boxes_to_cameras(
    boxes: Boxes3D | npt.ArrayLike,
    cameras: Sequence[PinholeCamera] | CameraBatch,
    *,
    rule: ProjectionRule = "clip",
    near_m: float = NEAR_M,
    min_depth_m: float = REFERENCE_MIN_DEPTH_M,
    truncate: bool = False,
    hull: bool = False,
) -> Projection2D:
    """Project N global-frame boxes into each of C cameras (e.g. the six of a sample) at once.

    Args:
        boxes: Boxes3D or (N, 8, 3) corners, global frame.
        cameras: the C cameras.
        rule: ``"clip"`` or ``"reference"`` (module docstring).
        near_m: near plane of ``clip``, metres.
        min_depth_m: minimum corner depth of ``reference``, metres.
        truncate: truncate pixel coordinates toward zero before the min/max.
        hull: take the bounds of the projected points' convex hull cut to the image.

    Returns:
        (N, C, 4) xyxy pixels (NaN where not valid) and (N, C) valid.
    """
    batch = cameras if isinstance(cameras, CameraBatch) else CameraBatch.from_cameras(cameras)
    c = _corners_of(boxes)
    n, ncam = c.shape[0], len(batch)
    pairs_box = np.repeat(np.arange(n), ncam)
    pairs_cam = np.tile(np.arange(ncam), n)
    proj = batch.project_pairs(
        c[pairs_box],
        pairs_cam,
        rule=rule,
        near_m=near_m,
        min_depth_m=min_depth_m,
        truncate=truncate,
        hull=hull,
    )
    return Projection2D(proj.xyxy.reshape(n, ncam, 4), proj.valid.reshape(n, ncam))


def backproject_pixels(
    uv: npt.ArrayLike, depth_m: npt.ArrayLike, intrinsics: npt.ArrayLike
) -> NDArrayF64:
    """Camera-frame points of pixels at given depths (the inverse of the pinhole projection).

    Args:
        uv: (N, 2) pixels.
        depth_m: (N,) depth (camera z) of each.
        intrinsics: (N, 3, 3) or (3, 3) K of each pixel's camera.

    Returns:
        (N, 3) points ``depth * K^-1 [u, v, 1]`` (z is the depth; NaN depths give NaN points).
    """
    p = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    z = np.asarray(depth_m, dtype=np.float64).reshape(-1)
    k = _intrinsics_array(intrinsics, "intrinsics")
    k = np.broadcast_to(k, (p.shape[0], 3, 3)) if k.ndim == 2 else k.reshape(-1, 3, 3)
    if z.shape[0] != p.shape[0] or k.shape[0] != p.shape[0]:
        raise ValueError(f"uv/depth_m/intrinsics: expected {p.shape[0]} rows each")
    fx, fy, cx, cy, s = k[:, 0, 0], k[:, 1, 1], k[:, 0, 2], k[:, 1, 2], k[:, 0, 1]
    y = (p[:, 1] - cy) / fy
    x = (p[:, 0] - cx - s * y) / fx
    return np.column_stack([x * z, y * z, z])
