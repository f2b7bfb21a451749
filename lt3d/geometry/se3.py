"""Rigid transforms in 3D (SE(3)) and unit quaternions.

Quaternions are **scalar-first** ``(w, x, y, z)`` everywhere in lt3d, as in nuScenes, av2 and the
store's ``*_qw, *_qx, *_qy, *_qz`` columns. A pose named ``target_SE3_src`` maps points expressed in
frame ``src`` into frame ``target``: ``p_target = R @ p_src + t``. So
``a_SE3_b.compose(b_SE3_c)`` is ``a_SE3_c``, and ``a_SE3_b.inverse()`` is ``b_SE3_a``.

In the store, the ``ego_*`` columns of a ``samples`` or ``sensors`` row are ``global_SE3_ego`` and
the ``sensor_*`` columns are ``ego_SE3_sensor`` (:meth:`SE3.from_columns`,
:func:`poses_from_columns`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from lt3d.typing import NDArrayF64

#: Tolerance on ``|R^T R - I|`` (max abs entry) for a matrix accepted as a rotation.
ORTHONORMAL_TOL = 1e-6


class ColumnSource(Protocol):
    """Anything that returns a column (or a value) by name.

    A ``dict`` of arrays, a ``pa.Table``, or one record as a ``dict`` of scalars.
    """

    def __getitem__(self, key: str, /) -> Any:
        """The column (or value) named ``key``."""
        ...


def _as_quat(quat_wxyz: npt.ArrayLike) -> NDArrayF64:
    q = np.asarray(quat_wxyz, dtype=np.float64)
    if q.ndim < 1 or q.shape[-1] != 4:
        raise ValueError(f"quat_wxyz: expected shape (..., 4), got {q.shape}")
    return q


def quat_to_rotmat(quat_wxyz: npt.ArrayLike) -> NDArrayF64:
    """Rotation matrices of quaternions, normalised first.

    Args:
        quat_wxyz: (..., 4) quaternions, scalar first.

    Returns:
        (..., 3, 3) rotation matrices.

    Raises:
        ValueError: wrong shape, a non-finite entry or a zero-norm quaternion.
    """
    q = _as_quat(quat_wxyz)
    if not np.isfinite(q).all():
        raise ValueError("quat_wxyz: expected finite values, got NaN or inf")
    norm = np.sqrt(np.sum(q * q, axis=-1, keepdims=True))
    if (norm == 0).any():
        raise ValueError("quat_wxyz: expected non-zero quaternions, got a zero-norm one")
    q = q / norm
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    r = np.empty((*q.shape[:-1], 3, 3), dtype=np.float64)
    r[..., 0, 0] = 1 - 2 * (y * y + z * z)
    r[..., 0, 1] = 2 * (x * y - w * z)
    r[..., 0, 2] = 2 * (x * z + w * y)
    r[..., 1, 0] = 2 * (x * y + w * z)
    r[..., 1, 1] = 1 - 2 * (x * x + z * z)
    r[..., 1, 2] = 2 * (y * z - w * x)
    r[..., 2, 0] = 2 * (x * z - w * y)
    r[..., 2, 1] = 2 * (y * z + w * x)
    r[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def rotmat_to_quat(rotation: npt.ArrayLike) -> NDArrayF64:
    """Unit quaternions of rotation matrices, with ``w >= 0`` (the canonical sign).

    Shepperd's method: the largest of ``4w^2, 4x^2, 4y^2, 4z^2`` (read off the diagonal) picks the
    formula, so no division is by a small number.

    Args:
        rotation: (..., 3, 3) rotation matrices.

    Returns:
        (..., 4) quaternions ``(w, x, y, z)``.

    Raises:
        ValueError: wrong shape or a non-finite entry.
    """
    m = np.asarray(rotation, dtype=np.float64)
    if m.ndim < 2 or m.shape[-2:] != (3, 3):
        raise ValueError(f"rotation: expected shape (..., 3, 3), got {m.shape}")
    if not np.isfinite(m).all():
        raise ValueError("rotation: expected finite values, got NaN or inf")
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    # 4w^2 = 1 + tr, 4x^2 = 1 + m00 - m11 - m22, ... (one of them is >= 1 for a rotation).
    four_sq = np.stack(
        [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22],
        axis=-1,
    )
    s = 2.0 * np.sqrt(np.maximum(four_sq, 1e-300))  # s = 4 |component|
    sw, sx, sy, sz = s[..., 0], s[..., 1], s[..., 2], s[..., 3]
    cands = np.stack(
        [
            np.stack([sw / 4, (m21 - m12) / sw, (m02 - m20) / sw, (m10 - m01) / sw], axis=-1),
            np.stack([(m21 - m12) / sx, sx / 4, (m01 + m10) / sx, (m02 + m20) / sx], axis=-1),
            np.stack([(m02 - m20) / sy, (m01 + m10) / sy, sy / 4, (m12 + m21) / sy], axis=-1),
            np.stack([(m10 - m01) / sz, (m02 + m20) / sz, (m12 + m21) / sz, sz / 4], axis=-1),
        ],
        axis=-2,
    )  # (..., 4 cases, 4 components)
    pick = np.argmax(four_sq, axis=-1)[..., None, None]
    q = np.take_along_axis(cands, np.broadcast_to(pick, (*pick.shape[:-1], 4)), axis=-2)[..., 0, :]
    q = q / np.sqrt(np.sum(q * q, axis=-1, keepdims=True))
    return np.asarray(np.where(q[..., :1] < 0, -q, q), dtype=np.float64)


def yaw_from_rotmat(rotation: npt.ArrayLike) -> NDArrayF64:
    """Yaw (rotation about z) of rotation matrices: ``atan2(R[1, 0], R[0, 0])``.

    This is the heading of the rotated x axis in the xy plane, which is nuScenes'
    ``quaternion_yaw`` and pyquaternion's ``yaw_pitch_roll[0]`` (z-y-x Euler angles).

    Args:
        rotation: (..., 3, 3) rotation matrices.

    Returns:
        (...,) yaw in radians, in ``[-pi, pi]``.
    """
    m = np.asarray(rotation, dtype=np.float64)
    return np.asarray(np.arctan2(m[..., 1, 0], m[..., 0, 0]), dtype=np.float64)


def yaw_from_quat(quat_wxyz: npt.ArrayLike) -> NDArrayF64:
    """Yaw of quaternions (see :func:`yaw_from_rotmat`).

    Args:
        quat_wxyz: (..., 4) quaternions, scalar first.

    Returns:
        (...,) yaw in radians.
    """
    return yaw_from_rotmat(quat_to_rotmat(quat_wxyz))


def quat_from_yaw(yaw_rad: npt.ArrayLike) -> NDArrayF64:
    """Quaternions of rotations about z by ``yaw_rad``: ``(cos(yaw/2), 0, 0, sin(yaw/2))``.

    Args:
        yaw_rad: (...,) angles in radians.

    Returns:
        (..., 4) quaternions ``(w, x, y, z)``.
    """
    half = np.asarray(yaw_rad, dtype=np.float64) / 2
    zero = np.zeros_like(half)
    return np.stack([np.cos(half), zero, zero, np.sin(half)], axis=-1)


def _check_rotation(r: NDArrayF64, what: str) -> None:
    """Raise unless every (3, 3) matrix of ``r`` is a proper rotation (to ``ORTHONORMAL_TOL``)."""
    if not np.isfinite(r).all():
        raise ValueError(f"{what}: expected finite values, got NaN or inf")
    err = np.abs(np.swapaxes(r, -1, -2) @ r - np.eye(3)).max(initial=0.0)
    if err > ORTHONORMAL_TOL:
        raise ValueError(f"{what}: expected an orthonormal matrix, got |R^T R - I| = {err:.3g}")
    if r.size and (np.linalg.det(r) <= 0).any():
        raise ValueError(f"{what}: expected a proper rotation (det +1), got det <= 0")


@dataclass(frozen=True, eq=False)
class SE3:
    """A rigid transform ``p_target = rotation @ p_src + translation``; name it ``target_SE3_src``.

    Attributes:
        rotation: (3, 3) rotation matrix (validated orthonormal with det +1, to 1e-6).
        translation: (3,) translation, metres.
    """

    rotation: NDArrayF64
    translation: NDArrayF64

    def __post_init__(self) -> None:
        r = np.array(self.rotation, dtype=np.float64)
        t = np.array(self.translation, dtype=np.float64)
        if r.shape != (3, 3):
            raise ValueError(f"SE3.rotation: expected shape (3, 3), got {r.shape}")
        if t.shape != (3,):
            raise ValueError(f"SE3.translation: expected shape (3,), got {t.shape}")
        _check_rotation(r, "SE3.rotation")
        if not np.isfinite(t).all():
            raise ValueError("SE3.translation: expected finite values, got NaN or inf")
        r.flags.writeable = False
        t.flags.writeable = False
        object.__setattr__(self, "rotation", r)
        object.__setattr__(self, "translation", t)

    @classmethod
    def identity(cls) -> SE3:
        """The identity transform."""
        return cls(np.eye(3), np.zeros(3))

    @classmethod
    def from_matrix(cls, matrix: npt.ArrayLike) -> SE3:
        """From a (4, 4) homogeneous matrix ``[[R, t], [0, 0, 0, 1]]``.

        Raises:
            ValueError: not (4, 4), a last row other than ``[0, 0, 0, 1]``, or R not a rotation.
        """
        m = np.asarray(matrix, dtype=np.float64)
        if m.shape != (4, 4):
            raise ValueError(f"SE3 matrix: expected shape (4, 4), got {m.shape}")
        if not np.allclose(m[3], [0.0, 0.0, 0.0, 1.0], rtol=0, atol=1e-9):
            raise ValueError(f"SE3 matrix: expected last row [0, 0, 0, 1], got {m[3].tolist()}")
        return cls(m[:3, :3], m[:3, 3])

    @classmethod
    def from_quat(cls, quat_wxyz: npt.ArrayLike, translation: npt.ArrayLike) -> SE3:
        """From a (4,) quaternion ``(w, x, y, z)`` (normalised first) and a (3,) translation."""
        q = _as_quat(quat_wxyz)
        if q.shape != (4,):
            raise ValueError(f"quat_wxyz: expected shape (4,), got {q.shape}")
        return cls(quat_to_rotmat(q), np.asarray(translation, dtype=np.float64))

    @classmethod
    def from_columns(cls, row: ColumnSource, prefix: str) -> SE3:
        """From one record's pose columns ``<prefix>_tx_m .. <prefix>_tz_m, <prefix>_qw .. _qz``.

        Args:
            row: one record, e.g. ``table.slice(i, 1).to_pylist()[0]`` of ``sensors``.
            prefix: ``"ego"`` (``global_SE3_ego``) or ``"sensor"`` (``ego_SE3_sensor``).
        """
        t = [float(row[f"{prefix}_t{a}_m"]) for a in "xyz"]
        q = [float(row[f"{prefix}_q{a}"]) for a in "wxyz"]
        return cls.from_quat(q, t)

    @property
    def matrix(self) -> NDArrayF64:
        """(4, 4) homogeneous matrix."""
        m = np.eye(4)
        m[:3, :3] = self.rotation
        m[:3, 3] = self.translation
        return m

    @property
    def quat_wxyz(self) -> NDArrayF64:
        """(4,) the rotation as a unit quaternion ``(w, x, y, z)`` with ``w >= 0``."""
        return rotmat_to_quat(self.rotation)

    def compose(self, right: SE3) -> SE3:
        """``self`` after ``right``: ``a_SE3_b.compose(b_SE3_c)`` is ``a_SE3_c``."""
        return SE3(
            self.rotation @ right.rotation, self.rotation @ right.translation + self.translation
        )

    def inverse(self) -> SE3:
        """The inverse transform: ``a_SE3_b.inverse()`` is ``b_SE3_a``."""
        rt = self.rotation.T
        return SE3(rt, -(rt @ self.translation))

    def transform_points(self, points: npt.ArrayLike) -> NDArrayF64:
        """Map points of the source frame into the target frame.

        Args:
            points: (..., 3) points.

        Returns:
            (..., 3) transformed points.
        """
        p = np.asarray(points, dtype=np.float64)
        if p.ndim < 1 or p.shape[-1] != 3:
            raise ValueError(f"points: expected shape (..., 3), got {p.shape}")
        return np.asarray(p @ self.rotation.T + self.translation, dtype=np.float64)


def poses_from_columns(columns: ColumnSource, prefix: str) -> tuple[NDArrayF64, NDArrayF64]:
    """Vectorised poses of many records from their pose columns.

    Args:
        columns: a table (``pa.Table``, ``dict`` of arrays) with the columns
            ``<prefix>_tx_m, <prefix>_ty_m, <prefix>_tz_m, <prefix>_qw, .., <prefix>_qz``.
        prefix: e.g. ``"ego"`` or ``"sensor"``.

    Returns:
        ``(rotation (N, 3, 3), translation (N, 3))`` of the N records' ``target_SE3_src``.

    Raises:
        ValueError: a null/NaN value or a zero-norm quaternion.
    """
    t = np.column_stack([np.asarray(columns[f"{prefix}_t{a}_m"], dtype=np.float64) for a in "xyz"])
    q = np.column_stack([np.asarray(columns[f"{prefix}_q{a}"], dtype=np.float64) for a in "wxyz"])
    if not np.isfinite(t).all():
        raise ValueError(f"{prefix}_t*_m: expected finite translations, got NaN (null) or inf")
    return quat_to_rotmat(q), t
