"""The camera rows of a ``sensors`` table, checked record by record before any projection.

A fusion that projects boxes needs every camera calibrated: a 3x3 pinhole intrinsic with
finite entries, positive focal lengths and last row ``[0, 0, 1]``; a positive image size; finite
ego and sensor poses with non-zero quaternions. A bad record is an :class:`InputError` naming
the record (``sample_data_token``) and the field, never a silently skipped camera: the LiDAR
boxes would be projected into it all the same.

Which rows are cameras: those whose ``modality`` is ``camera`` where the table has that column
(the store's ``sensors`` table), else those with an intrinsic (hand-made tables without
``modality``, where LIDAR_TOP and radar rows carry no intrinsic).
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from lt3d.errors import InputError
from lt3d.typing import NDArrayBool

POSE_COLUMNS = tuple(f"{p}_{a}" for p in ("ego", "sensor")
                     for a in ("tx_m", "ty_m", "tz_m", "qw", "qx", "qy", "qz"))


def _record(cams: pa.Table, i: int) -> str:
    col = "sample_data_token" if "sample_data_token" in cams.column_names else "sample_token"
    return str(cams.column(col)[i].as_py())


def _floats(column: pa.ChunkedArray) -> np.ndarray:
    return np.asarray(column.cast(pa.float64()).fill_null(np.nan).to_numpy(), dtype=np.float64)


def camera_rows(sensors: pa.Table) -> pa.Table:
    """The camera rows of ``sensors`` (module docstring), each checked.

    Raises:
        InputError: the first bad camera record in table order, with its field: a camera
            without calibration (null ``camera_intrinsic``), a degenerate intrinsic, a missing
            or non-positive image size, a missing or non-finite pose, a zero quaternion.
    """
    if "modality" in sensors.column_names:
        cams = sensors.filter(pc.fill_null(pc.equal(sensors.column("modality"), "camera"),
                                           False))
    else:
        cams = sensors.filter(sensors.column("camera_intrinsic").is_valid())
    n = cams.num_rows
    if n == 0:
        return cams
    checks: list[tuple[str, NDArrayBool, str]] = []
    intr = cams.column("camera_intrinsic")
    no_cal = np.asarray(intr.is_null().to_numpy(zero_copy_only=False), dtype=bool)
    checks.append(("camera_intrinsic", no_cal,
                   "a camera without calibration: expected a 3x3 camera_intrinsic, got null"))
    arr = intr.combine_chunks()
    if arr.null_count:
        arr = pc.if_else(arr.is_null(), pa.scalar([np.nan] * 9, type=arr.type), arr)
    flat = pc.list_flatten(arr)
    k = np.asarray(flat.cast(pa.float64()).fill_null(np.nan).to_numpy(zero_copy_only=False),
                   dtype=np.float64)
    if k.size != 9 * n:
        lengths = pc.list_value_length(intr).to_numpy(zero_copy_only=False)
        bad = np.asarray(lengths != 9, dtype=bool) & ~no_cal
        i = int(np.flatnonzero(bad)[0]) if bad.any() else 0
        raise InputError("expected a 3x3 camera_intrinsic (9 values)", file="sensors",
                         record=_record(cams, i), field="camera_intrinsic")
    k = k.reshape(n, 3, 3)
    finite = np.isfinite(k).all(axis=(1, 2))
    checks.append(("camera_intrinsic", ~no_cal & ~finite,
                   "expected finite camera_intrinsic values, got NaN or inf"))
    last = np.all(k[:, 2, :] == np.array([0.0, 0.0, 1.0]), axis=1)
    checks.append(("camera_intrinsic", ~no_cal & finite & ~last,
                   "expected a pinhole camera_intrinsic (last row [0, 0, 1])"))
    focal = (k[:, 0, 0] > 0) & (k[:, 1, 1] > 0)
    checks.append(("camera_intrinsic", ~no_cal & finite & ~focal,
                   "expected a camera_intrinsic with focal lengths fx, fy > 0"))
    for name in ("width_px", "height_px"):
        v = _floats(cams.column(name))
        checks.append((name, ~(np.isfinite(v) & (v > 0)),
                       f"expected a positive image size {name}, got null or <= 0"))
    for name in POSE_COLUMNS:
        v = _floats(cams.column(name))
        checks.append((name, ~np.isfinite(v), f"expected a finite {name}, got null or NaN"))
    for p in ("ego", "sensor"):
        q = np.column_stack([_floats(cams.column(f"{p}_q{a}")) for a in "wxyz"])
        norm = np.sqrt((q * q).sum(axis=1))
        checks.append((f"{p}_qw", np.isfinite(norm) & (norm == 0),
                       f"expected a non-zero {p} rotation quaternion"))
    first = n
    hit: tuple[str, str] | None = None
    for field, bad, message in checks:
        if bad.any() and int(np.flatnonzero(bad)[0]) < first:
            first = int(np.flatnonzero(bad)[0])
            hit = (field, message)
    if hit is not None:
        raise InputError(hit[1], file="sensors", record=_record(cams, first), field=hit[0])
    return cams
