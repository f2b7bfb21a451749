"""Small geometry kernel of the synthetic world: rigid poses, oriented boxes, rays and polygons.

Conventions: quaternions are scalar-first ``(w, x, y, z)`` unit quaternions, as in nuScenes; a pose
named ``target_SE3_src`` maps points of frame ``src`` into frame ``target``
(``p_target = R @ p_src + t``); box sizes are ``(w, l, h)`` in metres as nuScenes stores them, with
the box frame's x axis along the length, y along the width and z up.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lt3d.typing import NDArrayBool, NDArrayF64

# Corner i of a box has x bit (i & 1), y bit (i >> 1 & 1), z bit (i >> 2 & 1): 0 = min, 1 = max.
CORNER_SIGNS = np.array(
    [[(i & 1) * 2 - 1, ((i >> 1) & 1) * 2 - 1, ((i >> 2) & 1) * 2 - 1] for i in range(8)],
    dtype=np.float64,
)
# Faces as corner loops, in the order -x, +x, -y, +y, -z, +z.
FACE_CORNERS = np.array(
    [[0, 2, 6, 4], [1, 3, 7, 5], [0, 1, 5, 4], [2, 3, 7, 6], [0, 1, 3, 2], [4, 5, 7, 6]],
    dtype=np.int64,
)
FACE_NORMALS = np.array(
    [[-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1], [0, 0, 1]], dtype=np.float64
)


def quat_wxyz_to_matrix(q_wxyz: NDArrayF64) -> NDArrayF64:
    """Rotation matrices of unit quaternions.

    Args:
        q_wxyz: (4,) or (N, 4) quaternions, scalar first; they are normalised first.

    Returns:
        (3, 3) or (N, 3, 3) rotation matrices.
    """
    q = np.asarray(q_wxyz, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rot = np.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )
    return rot.reshape((*q.shape[:-1], 3, 3))


def yaw_to_quat_wxyz(yaw_rad: NDArrayF64) -> NDArrayF64:
    """Quaternions of rotations about +z.

    Args:
        yaw_rad: (N,) yaw angles in radians.

    Returns:
        (N, 4) quaternions ``(cos(yaw/2), 0, 0, sin(yaw/2))``.
    """
    half = 0.5 * np.asarray(yaw_rad, dtype=np.float64)
    zeros = np.zeros_like(half)
    return np.stack([np.cos(half), zeros, zeros, np.sin(half)], axis=-1)


def yaw_to_matrix(yaw_rad: NDArrayF64) -> NDArrayF64:
    """Rotation matrices about +z, (N,) -> (N, 3, 3)."""
    yaw = np.asarray(yaw_rad, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    zeros, ones = np.zeros_like(yaw), np.ones_like(yaw)
    return np.stack([c, -s, zeros, s, c, zeros, zeros, zeros, ones], axis=-1).reshape(
        (*yaw.shape, 3, 3)
    )


@dataclass(frozen=True)
class SE3:
    """A rigid transform ``p_target = rotation @ p_src + translation``.

    Attributes:
        rotation: (3, 3) rotation matrix.
        translation: (3,) translation in metres.
    """

    rotation: NDArrayF64
    translation: NDArrayF64

    @staticmethod
    def from_quat(translation_m: list[float], rotation_wxyz: list[float]) -> SE3:
        """The pose of a nuScenes record (``translation``, ``rotation`` as wxyz)."""
        return SE3(
            quat_wxyz_to_matrix(np.asarray(rotation_wxyz, dtype=np.float64)),
            np.asarray(translation_m, dtype=np.float64),
        )

    def compose(self, other: SE3) -> SE3:
        """``self ∘ other``: ``other`` first (``a_SE3_c = a_SE3_b.compose(b_SE3_c)``)."""
        return SE3(
            self.rotation @ other.rotation, self.rotation @ other.translation + self.translation
        )

    def inverse(self) -> SE3:
        """The inverse transform."""
        rot_t = self.rotation.T
        return SE3(rot_t, -rot_t @ self.translation)

    def transform_points(self, points: NDArrayF64) -> NDArrayF64:
        """Apply to (N, 3) points."""
        return points @ self.rotation.T + self.translation


def box_corners(centres: NDArrayF64, rotations: NDArrayF64, half_extents: NDArrayF64) -> NDArrayF64:
    """Corners of oriented boxes.

    Args:
        centres: (N, 3) box centres.
        rotations: (N, 3, 3) box-to-target rotations.
        half_extents: (N, 3) half lengths along the box x, y, z axes.

    Returns:
        (N, 8, 3) corners, ordered as :data:`CORNER_SIGNS`.
    """
    local = CORNER_SIGNS[None, :, :] * half_extents[:, None, :]
    corners: NDArrayF64 = np.einsum("nij,nkj->nki", rotations, local) + centres[:, None, :]
    return corners


def ray_box_entry(
    origins_box: NDArrayF64, dirs_box: NDArrayF64, half_extents: NDArrayF64
) -> NDArrayF64:
    """Ray / axis-aligned box intersection by the slab method.

    Args:
        origins_box: (K, 3) ray origins in the frame of the box they are tested against.
        dirs_box: (K, 3) ray directions in that frame (any non-zero length).
        half_extents: (K, 3) half lengths of the box of each ray.

    Returns:
        (K,) ray parameter of the entry point (in units of the direction's length), ``inf`` where
        the ray misses the box or starts inside it.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dirs_box
        t1 = (-half_extents - origins_box) * inv
        t2 = (half_extents - origins_box) * inv
    t_lo = np.fmin(t1, t2)
    t_hi = np.fmax(t1, t2)
    # A direction component of 0 gives nan (0 * inf) only when the origin lies on a slab face.
    t_lo = np.nan_to_num(t_lo, nan=-np.inf)
    t_hi = np.nan_to_num(t_hi, nan=np.inf)
    # Column by column (the same values as max / min over axis 1, faster on (K, 3) arrays).
    t_enter = np.maximum(np.maximum(t_lo[:, 0], t_lo[:, 1]), t_lo[:, 2])
    t_exit = np.minimum(np.minimum(t_hi[:, 0], t_hi[:, 1]), t_hi[:, 2])
    hit = (t_enter <= t_exit) & (t_enter > 0.0)
    return np.where(hit, t_enter, np.inf)


def points_in_box(
    points: NDArrayF64, centre: NDArrayF64, rotation: NDArrayF64, size_wlh_m: NDArrayF64
) -> NDArrayBool:
    """Which points lie inside (or on the surface of) one oriented box.

    Args:
        points: (N, 3) points in the box's parent frame.
        centre: (3,) box centre.
        rotation: (3, 3) box-to-parent rotation.
        size_wlh_m: (3,) box size as (w, l, h).

    Returns:
        (N,) mask.
    """
    local = (points - centre) @ rotation
    half = 0.5 * np.array([size_wlh_m[1], size_wlh_m[0], size_wlh_m[2]])
    inside: NDArrayBool = np.all(np.abs(local) <= half, axis=1)
    return inside


def clip_polygon(vertices: NDArrayF64, planes: NDArrayF64) -> NDArrayF64:
    """Clip a polygon against half-spaces (Sutherland-Hodgman).

    Args:
        vertices: (K, 3) polygon vertices in order.
        planes: (P, 4) half-spaces ``a*x + b*y + c*z + d >= 0``.

    Returns:
        (K', 3) vertices of the clipped polygon (K' may be 0).
    """
    poly = vertices
    for plane in planes:
        if len(poly) == 0:
            break
        dist = poly @ plane[:3] + plane[3]
        inside = dist >= 0.0
        if inside.all():
            continue
        nxt = np.roll(np.arange(len(poly)), -1)
        d0, d1 = dist, dist[nxt]
        crossing = inside != inside[nxt]
        with np.errstate(divide="ignore", invalid="ignore"):
            frac = np.where(crossing, d0 / (d0 - d1), 0.0)
        cut = poly + frac[:, None] * (poly[nxt] - poly)
        # Output, per edge i -> i+1: vertex i if inside, then the crossing point if it crosses.
        stacked = np.stack([poly, cut], axis=1).reshape(-1, 3)
        keep = np.stack([inside, crossing], axis=1).reshape(-1)
        poly = stacked[keep]
    return poly
