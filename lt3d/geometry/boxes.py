"""Oriented 3D boxes: a struct-of-arrays container and their corners.

A box is its geometric centre, its size ``(length, width, height)`` along the box frame's
``(x, y, z)`` axes, and its rotation ``(w, x, y, z)`` (box frame -> the frame of the centre). In
the store these are the columns ``tx_m, ty_m, tz_m, length_m, width_m, height_m, qw, qx, qy, qz``
(av2 order; nuScenes' ``size`` is ``[w, l, h]``).

Corner order (:func:`box_corners`), the one of nuScenes-devkit's ``Box.corners()`` and av2's
``Cuboid``: corners 0-3 are the front face (``+l/2``), 4-7 the rear face (``-l/2``), in the same
order on both faces; in box coordinates, scaled by ``(l/2, w/2, h/2)``::

    0 (+, +, +)   1 (+, -, +)   2 (+, -, -)   3 (+, +, -)
    4 (-, +, +)   5 (-, -, +)   6 (-, -, -)   7 (-, +, -)

          4 ------ 5
         /|       /|        z (up)
        0 ------ 1 |        |  x (front, length)
        | 7 -----|-6        | /
        |/       |/    y <--+
        3 ------ 2

:data:`BOX_EDGES` lists the 12 edges as corner pairs: front face, rear face, then front-to-rear.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from lt3d.geometry.kernels import corners_kernel
from lt3d.geometry.se3 import SE3, ColumnSource, quat_to_rotmat, rotmat_to_quat
from lt3d.typing import NDArrayBool, NDArrayF64, NDArrayI64

#: (8, 3) corner signs in box coordinates (multiply by half the size), in the documented order.
CORNER_SIGNS = np.array(
    [
        [1, 1, 1],
        [1, -1, 1],
        [1, -1, -1],
        [1, 1, -1],
        [-1, 1, 1],
        [-1, -1, 1],
        [-1, -1, -1],
        [-1, 1, -1],
    ],
    dtype=np.float64,
)
CORNER_SIGNS.flags.writeable = False

#: (12, 2) the box edges as pairs of corner indices: front face, rear face, front-to-rear.
BOX_EDGES: NDArrayI64 = np.array(
    [
        [0, 1],
        [1, 2],
        [2, 3],
        [3, 0],  # front face
        [4, 5],
        [5, 6],
        [6, 7],
        [7, 4],  # rear face
        [0, 4],
        [1, 5],
        [2, 6],
        [3, 7],  # front to rear
    ],
    dtype=np.int64,
)
BOX_EDGES.flags.writeable = False


def _array(value: npt.ArrayLike, shape_tail: tuple[int, ...], what: str) -> NDArrayF64:
    a = np.array(value, dtype=np.float64)
    if a.ndim != 1 + len(shape_tail) or a.shape[1:] != shape_tail:
        want = ", ".join(["N", *map(str, shape_tail)])
        raise ValueError(f"{what}: expected shape ({want}), got {a.shape}")
    return a


def box_corners(
    center_m: npt.ArrayLike, size_lwh_m: npt.ArrayLike, quat_wxyz: npt.ArrayLike
) -> NDArrayF64:
    """Corners of oriented boxes, in the documented corner order (module docstring).

    Args:
        center_m: (N, 3) box centres.
        size_lwh_m: (N, 3) sizes (length, width, height), metres.
        quat_wxyz: (N, 4) rotations (box frame -> centre frame), normalised first.

    Returns:
        (N, 8, 3) corners, in the frame of the centres.
    """
    c = _array(center_m, (3,), "center_m")
    s = _array(size_lwh_m, (3,), "size_lwh_m")
    q = _array(quat_wxyz, (4,), "quat_wxyz")
    if not (c.shape[0] == s.shape[0] == q.shape[0]):
        raise ValueError(
            f"box arrays: expected one length N, got {c.shape[0]}, {s.shape[0]}, {q.shape[0]}"
        )
    if c.shape[0] == 0:
        return np.zeros((0, 8, 3))
    r = quat_to_rotmat(q)  # (N, 3, 3)
    if c.shape[0] >= _KERNEL_MIN and _kernel_agrees():
        out = np.empty((c.shape[0], 8, 3))
        corners_kernel(np.ascontiguousarray(r), np.ascontiguousarray(s), np.ascontiguousarray(c),
                       np.ascontiguousarray(CORNER_SIGNS), out)
        return out
    return _corners_numpy(r, s, c)


def _corners_numpy(r: NDArrayF64, s: NDArrayF64, c: NDArrayF64) -> NDArrayF64:
    local = CORNER_SIGNS[None, :, :] * (s[:, None, :] / 2)  # (N, 8, 3)
    return np.asarray(np.einsum("nij,nkj->nki", r, local) + c[:, None, :], dtype=np.float64)


#: Boxes from which :func:`box_corners` uses the compiled loop (the same bits, checked once).
_KERNEL_MIN = 256
_KERNEL_AGREES: list[bool] = []


def _kernel_agrees() -> bool:
    """Whether the compiled corner loop gives numpy's bits here (checked once per process)."""
    if not _KERNEL_AGREES:
        rng = np.random.default_rng(2024)
        n = 4096
        c = rng.normal(0.0, 1000.0, (n, 3))
        s = rng.uniform(0.1, 15.0, (n, 3))
        r = quat_to_rotmat(rng.normal(size=(n, 4)))
        out = np.empty((n, 8, 3))
        corners_kernel(r, s, c, np.ascontiguousarray(CORNER_SIGNS), out)
        _KERNEL_AGREES.append(bool(np.array_equal(out, _corners_numpy(r, s, c))))
    return _KERNEL_AGREES[0]


@dataclass(frozen=True, eq=False)
class Boxes3D:
    """N oriented boxes as arrays.

    Attributes:
        center_m: (N, 3) centres (``tx_m, ty_m, tz_m``).
        size_lwh_m: (N, 3) sizes (``length_m, width_m, height_m``), each >= 0.
        quat_wxyz: (N, 4) rotations (``qw, qx, qy, qz``), non-zero (normalised when used).
    """

    center_m: NDArrayF64
    size_lwh_m: NDArrayF64
    quat_wxyz: NDArrayF64

    def __post_init__(self) -> None:
        c = _array(self.center_m, (3,), "Boxes3D.center_m")
        s = _array(self.size_lwh_m, (3,), "Boxes3D.size_lwh_m")
        q = _array(self.quat_wxyz, (4,), "Boxes3D.quat_wxyz")
        n = c.shape[0]
        if s.shape[0] != n or q.shape[0] != n:
            raise ValueError(
                f"Boxes3D: expected arrays of one length N={n}, got "
                f"size_lwh_m {s.shape[0]}, quat_wxyz {q.shape[0]}"
            )
        for name, a in (("center_m", c), ("size_lwh_m", s), ("quat_wxyz", q)):
            if not np.isfinite(a).all():
                raise ValueError(f"Boxes3D.{name}: expected finite values, got NaN or inf")
        if (s < 0).any():
            raise ValueError("Boxes3D.size_lwh_m: expected sizes >= 0, got a negative size")
        if n and (np.sum(q * q, axis=1) == 0).any():
            raise ValueError("Boxes3D.quat_wxyz: expected non-zero quaternions, got a zero one")
        for name, a in (("center_m", c), ("size_lwh_m", s), ("quat_wxyz", q)):
            a.flags.writeable = False
            object.__setattr__(self, name, a)

    def __len__(self) -> int:
        return int(self.center_m.shape[0])

    @classmethod
    def empty(cls) -> Boxes3D:
        """No boxes."""
        return cls(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 4)))

    @classmethod
    def from_columns(cls, columns: ColumnSource) -> Boxes3D:
        """From the box columns ``tx_m .. qz`` of a table (``pa.Table`` or ``dict`` of arrays)."""

        def col(name: str) -> NDArrayF64:
            return np.asarray(columns[name], dtype=np.float64)

        return cls(
            np.column_stack([col("tx_m"), col("ty_m"), col("tz_m")]).reshape(-1, 3),
            np.column_stack([col("length_m"), col("width_m"), col("height_m")]).reshape(-1, 3),
            np.column_stack([col("qw"), col("qx"), col("qy"), col("qz")]).reshape(-1, 4),
        )

    def subset(self, mask: NDArrayBool | NDArrayI64) -> Boxes3D:
        """The boxes selected by a boolean mask or an index array."""
        return Boxes3D(self.center_m[mask], self.size_lwh_m[mask], self.quat_wxyz[mask])

    def corners(self) -> NDArrayF64:
        """(N, 8, 3) corners in the documented order (module docstring)."""
        return box_corners(self.center_m, self.size_lwh_m, self.quat_wxyz)

    def transform(self, target_SE3_src: SE3) -> Boxes3D:
        """The boxes moved into another frame (centre and rotation; sizes unchanged)."""
        n = len(self)
        if n == 0:
            return self
        r = target_SE3_src.rotation @ quat_to_rotmat(self.quat_wxyz)
        return Boxes3D(
            target_SE3_src.transform_points(self.center_m), self.size_lwh_m, rotmat_to_quat(r)
        )
